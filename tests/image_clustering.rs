//! Clustering image sets through CNN features: the request rules, the feature cache, and a
//! real network separating generated pictures. The network tests run when `make models` has
//! provisioned var/ (they skip with a message otherwise).

use crate::common;

use ursa::service::{ClusterRequest, FeatureRequest, UrsaError};

fn metadata(labels: &[String]) -> Vec<ursa::model::ImageMetadata> {
    labels
        .iter()
        .map(|l| ursa::model::ImageMetadata {
            label: Some(l.clone()),
            ..Default::default()
        })
        .collect()
}

fn request(set: &str, model: &str, algorithm: &str, k: i64) -> ClusterRequest {
    ClusterRequest {
        dataset_id: None,
        image_set_id: Some(set.into()),
        features: Some(FeatureRequest::single(model)),
        algorithm: algorithm.into(),
        k,
        params: Default::default(),
    }
}

fn field_of(e: UrsaError) -> String {
    match e {
        UrsaError::InvalidArgument { field, .. } => field,
        other => panic!("expected a user error, got {other}"),
    }
}

#[tokio::test]
async fn without_models_requests_are_refused_with_the_field_and_nothing_is_stored() {
    let t = common::core().await;
    let (files, labels) = common::objects(2, 1);
    let set = t
        .ursa
        .create_image_set(Some("s".into()), files, Some(metadata(&labels)))
        .await
        .unwrap();
    let e = t
        .ursa
        .create_clustering(request(&set.id, "no-such-model", "kmeans", 2))
        .await
        .unwrap_err();
    assert_eq!(field_of(e), "features.model");
    let mut r = request(&set.id, "x", "kmeans", 2);
    r.features = None;
    assert_eq!(
        field_of(t.ursa.create_clustering(r).await.unwrap_err()),
        "features.model"
    );
    let e = t
        .ursa
        .create_clustering(request("missing-set", "x", "kmeans", 2))
        .await
        .unwrap_err();
    assert!(matches!(
        e,
        UrsaError::InvalidArgument { .. } | UrsaError::NotFound { .. }
    ));
    let runs = t
        .ursa
        .list_clusterings(
            Default::default(),
            ursa::service::page_request(None, None).unwrap(),
        )
        .await
        .unwrap();
    assert!(runs.items.is_empty());
}

#[tokio::test]
async fn a_real_network_separates_the_objects_and_the_cache_skips_inference() {
    let Some(models) = common::provisioned_models() else {
        return;
    };
    let t = common::core().await;
    let ursa = t.ursa.clone().with_models(models);
    let (files, labels) = common::objects(6, 7);
    let set = ursa
        .create_image_set(Some("shapes".into()), files, Some(metadata(&labels)))
        .await
        .unwrap();

    let first = ursa
        .create_clustering(request(&set.id, "efficientnet-lite0", "agglomerative", 3))
        .await
        .unwrap();
    let f = first.features.as_ref().unwrap();
    assert_eq!((f.dim, f.n_cached, f.n_extracted), (1280, 0, 18));
    assert!(f.images_per_s.unwrap() > 0.0);
    let nmi = first.metrics.as_ref().unwrap().nmi;
    assert!(nmi > 0.9, "NMI {nmi} on three clearly different objects");
    assert_eq!(first.image_set_id.as_deref(), Some(set.id.as_str()));
    // The set's own pictures, assigned as newcomers, land in their clusters (the features
    // come from the cache).
    let images = ursa.get_image_set(&set.id).await.unwrap().images;
    let answer = ursa
        .assign_to_clustering(
            &first.id,
            ursa::service::assign::AssignRequest {
                image_ids: images.iter().map(|i| i.id.clone()).collect(),
                ..Default::default()
            },
        )
        .await
        .unwrap();
    let agree = answer
        .assignments
        .iter()
        .zip(&first.assignments)
        .filter(|(a, c)| a.cluster == **c)
        .count();
    assert!(agree >= 17, "{agree} of 18 pictures back in their cluster");

    // Same set again, other algorithm: every vector comes from the cache.
    let second = ursa
        .create_clustering(request(&set.id, "efficientnet-lite0", "kmeans", 3))
        .await
        .unwrap();
    let f = second.features.as_ref().unwrap();
    assert_eq!((f.n_cached, f.n_extracted), (18, 0));
    assert!(f.images_per_s.is_none());
    assert_eq!(second.assignments.len(), 18);

    // The run is persisted with its source and features.
    let stored = ursa.get_clustering(&second.id).await.unwrap();
    assert_eq!(stored.assignments, second.assignments);
    assert_eq!(stored.features, second.features);
    assert_eq!(stored.image_set_id, second.image_set_id);
    assert_eq!(stored.metrics, second.metrics);
    let filter = ursa::store::RunFilter {
        image_set_id: Some(set.id.clone()),
        dataset_id: None,
    };
    let listed = ursa
        .list_clusterings(filter, ursa::service::page_request(None, None).unwrap())
        .await
        .unwrap();
    assert_eq!(listed.items.len(), 2);
}

/// Acceptance on real faces (issue 18): UMist, 575 pictures of 20 people, through the
/// default Lite0 features (whole centred square). The graph's merging rule alone must find
/// the people far better than ward does: the thesis' JULE level (0.84-0.95 for single
/// networks), the issue asking >= 0.86 on each model.
#[tokio::test]
async fn gdl_finds_the_people_of_umist() {
    let Some(models) = common::provisioned_models() else {
        return;
    };
    let Some(root) = common::shared_dataset("umist") else {
        return;
    };
    let labels: Vec<String> = std::fs::read_to_string(root.join("true_labels.txt"))
        .unwrap()
        .lines()
        .map(|l| l.trim().to_string())
        .filter(|l| !l.is_empty())
        .collect();
    let files = (0..labels.len())
        .map(|i| ursa::service::UploadedImage {
            file_name: format!("{i}.png"),
            bytes: std::fs::read(root.join("raw").join(format!("{i}.png"))).unwrap(),
        })
        .collect();
    let t = common::core().await;
    let ursa = t.ursa.clone().with_models(models);
    let set = ursa
        .create_image_set(Some("umist".into()), files, Some(metadata(&labels)))
        .await
        .unwrap();
    let nmi = |algorithm: &str| {
        let ursa = ursa.clone();
        let r = request(&set.id, "efficientnet-lite0", algorithm, 20);
        async move {
            ursa.create_clustering_within(r, Some(std::time::Duration::from_secs(600)))
                .await
                .unwrap()
                .metrics
                .unwrap()
                .nmi
        }
    };
    let (gdl, ward) = (nmi("gdl").await, nmi("agglomerative").await);
    assert!(gdl >= 0.86, "gdl NMI {gdl}");
    assert!(gdl > ward + 0.1, "gdl {gdl} against ward {ward}");
}
