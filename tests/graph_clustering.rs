//! `"algorithm": "gdl"` through the service: on groups that are not convex (two interleaved
//! half-moons, a ring around a blob) the neighbour graph finds them where ward on the raw
//! coordinates cannot, and the run says what it used.

use crate::common;

use rand::{Rng, SeedableRng};
use serde_json::json;
use ursa::service::{ClusterParams, ClusterRequest, NewDataset, UrsaError};

fn moons_and_ring(per: usize, seed: u64) -> NewDataset {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut features = Vec::new();
    let mut labels = Vec::new();
    let pi = std::f64::consts::PI;
    for i in 0..per {
        let t = pi * i as f64 / per as f64;
        let mut j = || rng.random_range(-0.05..0.05);
        features.push(vec![t.cos() + j(), t.sin() + j()]);
        labels.push(json!("upper"));
        features.push(vec![1.0 - t.cos() + j(), 0.5 - t.sin() + j()]);
        labels.push(json!("lower"));
        let r = 1.5 + j();
        features.push(vec![6.0 + r * (2.0 * t).cos(), r * (2.0 * t).sin()]);
        labels.push(json!("ring"));
        features.push(vec![6.0 + 4.0 * j(), 4.0 * j()]);
        labels.push(json!("blob"));
    }
    NewDataset {
        name: Some("moons and ring".into()),
        features,
        labels: Some(labels),
        feature_names: None,
        object_ids: None,
    }
}

fn request(id: &str, algorithm: &str, params: ClusterParams) -> ClusterRequest {
    ClusterRequest {
        dataset_id: Some(id.into()),
        image_set_id: None,
        features: None,
        algorithm: algorithm.into(),
        k: 4,
        params,
    }
}

#[tokio::test]
async fn gdl_follows_non_convex_groups_that_ward_cuts() {
    let t = common::core().await;
    let ds = t.ursa.create_dataset(moons_and_ring(120, 5)).await.unwrap();
    let gdl = t
        .ursa
        .create_clustering(request(&ds.id, "gdl", ClusterParams::default()))
        .await
        .unwrap();
    let ward = t
        .ursa
        .create_clustering(request(&ds.id, "agglomerative", ClusterParams::default()))
        .await
        .unwrap();
    let (g, w) = (gdl.metrics.unwrap().nmi, ward.metrics.unwrap().nmi);
    assert!(g > 0.99, "gdl NMI {g}");
    assert!(w < 0.9, "ward NMI {w}");
    assert_eq!(gdl.params.neighbours, Some(20));
    assert_eq!(gdl.algorithm, "gdl");
    // The same request gives the same partition (no seed: the algorithm is deterministic).
    let again = t
        .ursa
        .create_clustering(request(&ds.id, "gdl", ClusterParams::default()))
        .await
        .unwrap();
    assert_eq!(again.assignments, gdl.assignments);
}

#[tokio::test]
async fn gdl_refuses_what_does_not_fit_naming_the_field() {
    let t = common::core().await;
    let ds = t.ursa.create_dataset(moons_and_ring(5, 1)).await.unwrap();
    let field = |e: UrsaError| match e {
        UrsaError::InvalidArgument { field, .. } => field,
        other => panic!("{other}"),
    };
    let with = |neighbours: Option<u64>, seed: Option<u64>| ClusterParams {
        neighbours,
        seed,
        ..Default::default()
    };
    for bad in [Some(0), Some(20)] {
        let e = t
            .ursa
            .create_clustering(request(&ds.id, "gdl", with(bad, None)))
            .await
            .unwrap_err();
        assert_eq!(field(e), "params.neighbours");
    }
    let e = t
        .ursa
        .create_clustering(request(&ds.id, "gdl", with(None, Some(3))))
        .await
        .unwrap_err();
    assert_eq!(field(e), "params.seed");
    // A small dataset: the default graph shrinks to the rows less one.
    let run = t
        .ursa
        .create_clustering(request(&ds.id, "gdl", with(None, None)))
        .await
        .unwrap();
    assert_eq!(run.params.neighbours, Some(19));
    let e = t
        .ursa
        .create_clustering(request(&ds.id, "kmeans", with(Some(5), None)))
        .await
        .unwrap_err();
    assert_eq!(field(e), "params.neighbours");
}

/// Newcomers into learned bins: rows near each group go to that group's cluster, sure of
/// it; a row halfway is not; bad requests name their field.
#[tokio::test]
async fn newcomers_go_to_the_nearest_learned_cluster() {
    use ursa::service::assign::AssignRequest;
    let t = common::core().await;
    let blobs = NewDataset {
        name: Some("two blobs".into()),
        features: (0..40)
            .map(|i| {
                let g = (i % 2) as f64 * 10.0;
                vec![
                    g + (i as f64 * 0.37).sin() * 0.3,
                    g + (i as f64 * 0.71).cos() * 0.3,
                ]
            })
            .collect(),
        labels: None,
        feature_names: None,
        object_ids: None,
    };
    let ds = t.ursa.create_dataset(blobs).await.unwrap();
    let run = t
        .ursa
        .create_clustering(ClusterRequest {
            k: 2,
            ..request(&ds.id, "gdl", ClusterParams::default())
        })
        .await
        .unwrap();
    let rows = vec![vec![0.2, -0.1], vec![9.8, 10.3], vec![5.0, 5.0]];
    let answer = t
        .ursa
        .assign_to_clustering(
            &run.id,
            AssignRequest {
                rows,
                ..Default::default()
            },
        )
        .await
        .unwrap();
    let a = &answer.assignments;
    assert_eq!(a[0].cluster, run.assignments[0]);
    assert_eq!(a[1].cluster, run.assignments[1]);
    assert!(a[0].confidence > 0.9 && a[1].confidence > 0.9, "{a:?}");
    assert!(a[2].confidence < 0.1, "halfway: {:?}", a[2]);
    assert_eq!((a[0].item.as_str(), a[2].item.as_str()), ("0", "2"));
    let field = |e: UrsaError| match e {
        UrsaError::InvalidArgument { field, .. } => field,
        other => panic!("{other}"),
    };
    let assign = |r: AssignRequest| t.ursa.assign_to_clustering(&run.id, r);
    let e = assign(AssignRequest::default()).await.unwrap_err();
    assert_eq!(field(e), "image_ids");
    let e = assign(AssignRequest {
        rows: vec![vec![1.0, 2.0], vec![1.0]],
        ..Default::default()
    })
    .await
    .unwrap_err();
    assert_eq!(field(e), "rows[1]");
    let e = assign(AssignRequest {
        rows: vec![vec![1.0, f64::NAN]],
        ..Default::default()
    })
    .await
    .unwrap_err();
    assert_eq!(field(e), "rows[0][1]");
    let e = assign(AssignRequest {
        image_ids: vec!["x".into()],
        ..Default::default()
    })
    .await
    .unwrap_err();
    assert_eq!(field(e), "rows");
    let e = t
        .ursa
        .assign_to_clustering(
            "nope",
            AssignRequest {
                rows: vec![vec![0.0, 0.0]],
                ..Default::default()
            },
        )
        .await
        .unwrap_err();
    assert!(matches!(e, UrsaError::NotFound { .. }));
}
