//! Sorting sessions and MVEC clusterings: the request rules (always), and real decisions on
//! generated objects seen in several pictures (when `make models` provisioned var/).

use crate::common;

use ursa::model::ImageMetadata;
use ursa::service::{ClusterRequest, FeatureRequest, SortRequest, UrsaError};

/// Object ids for `common::objects` pictures: per kind, pictures 3j..3j+3 show object j.
fn metadata(labels: &[String]) -> Vec<ImageMetadata> {
    labels
        .iter()
        .enumerate()
        .map(|(i, l)| ImageMetadata {
            object_id: Some(format!("{l}-{}", (i % 9) / 3)),
            label: Some(l.clone()),
            ..Default::default()
        })
        .collect()
}

fn request(set: &str, bins: i64, method: &str) -> SortRequest {
    SortRequest {
        image_set_id: set.into(),
        bins,
        method: Some(method.into()),
        models: Some(vec!["efficientnet-lite0".into()]),
        draws: Some(200),
        seed: Some(4),
        variant: None,
        retrain: None,
    }
}

fn field_of(e: UrsaError) -> String {
    match e {
        UrsaError::InvalidArgument { field, .. } => field,
        other => panic!("expected a user error, got {other}"),
    }
}

#[tokio::test]
async fn invalid_sessions_are_rejected_naming_the_field() {
    let t = common::core().await;
    let (files, labels) = common::objects(3, 2);
    let mut meta = metadata(&labels);
    let set = t
        .ursa
        .create_image_set(None, files.clone(), Some(meta.clone()))
        .await
        .unwrap();
    // No model is registered in this core.
    assert_eq!(
        field_of(
            t.ursa
                .create_sorting_session(request(&set.id, 3, "mvec-pictures"))
                .await
                .unwrap_err()
        ),
        "models[0]"
    );
    let mut r = request(&set.id, 0, "mvec-pictures");
    assert_eq!(
        field_of(t.ursa.create_sorting_session(r.clone()).await.unwrap_err()),
        "bins"
    );
    r.bins = 3;
    r.method = Some("vote".into());
    assert_eq!(
        field_of(t.ursa.create_sorting_session(r.clone()).await.unwrap_err()),
        "method"
    );
    r.method = None;
    r.draws = Some(0);
    assert_eq!(
        field_of(t.ursa.create_sorting_session(r).await.unwrap_err()),
        "draws"
    );
    // Pictures without an object.
    meta[4].object_id = None;
    let unnamed = t
        .ursa
        .create_image_set(None, files, Some(meta))
        .await
        .unwrap();
    if let Some(models) = common::provisioned_models() {
        let ursa = t.ursa.clone().with_models(models);
        let e = ursa
            .create_sorting_session(request(&unnamed.id, 3, "mvec-pictures"))
            .await
            .unwrap_err();
        assert!(format!("{e}").contains("object_id"), "{e}");
        assert_eq!(field_of(e), "image_set_id");
        let e = ursa
            .create_sorting_session(request(&set.id, 4, "mvec-pictures"))
            .await
            .unwrap_err();
        assert!(format!("{e}").contains("number of objects (3)"), "{e}");
    }
    let sessions = t
        .ursa
        .list_sorting_sessions(None, ursa::service::page_request(None, None).unwrap())
        .await
        .unwrap();
    assert!(sessions.items.is_empty(), "nothing stored");
}

/// A core with the provisioned networks and a set of nine generated objects of three kinds,
/// each seen in three pictures (the core, which holds the database, comes along); none
/// without `make models`.
async fn table() -> Option<(
    common::TestCore,
    ursa::service::Ursa,
    ursa::model::ImageSetMeta,
)> {
    let models = common::provisioned_models()?;
    let t = common::core().await;
    let ursa = t.ursa.clone().with_models(models);
    let (files, labels) = common::objects(9, 5);
    let set = ursa
        .create_image_set(Some("table".into()), files, Some(metadata(&labels)))
        .await
        .unwrap();
    Some((t, ursa, set))
}

#[tokio::test]
async fn objects_go_to_bins_with_confidence_medoids_and_metrics() {
    let Some((_core, ursa, set)) = table().await else {
        return;
    };
    let images = ursa.get_image_set(&set.id).await.unwrap().images;
    for method in ["single-view", "mvec-pictures", "mvec-models", "mvec-all"] {
        let mut r = request(&set.id, 3, method);
        if method.starts_with("mvec-models") || method == "mvec-all" {
            r.models = Some(vec![
                "efficientnet-lite0".into(),
                "efficientnet-lite1".into(),
            ]);
        }
        let s = ursa.create_sorting_session(r).await.unwrap();
        assert_eq!(s.objects.len(), 9, "{method}");
        assert_eq!(s.bins.len(), 3);
        assert!(
            s.objects
                .iter()
                .all(|o| o.n_pictures == 3 && (-1.0..=1.0).contains(&o.confidence))
        );
        let m = s.metrics.as_ref().expect("every object is labelled");
        assert!(m.nmi > 0.9, "{method}: NMI {}", m.nmi);
        for b in &s.bins {
            // The medoid is a picture of one of the bin's objects.
            let medoid = images.iter().find(|im| im.id == b.medoid_image_id).unwrap();
            assert!(
                b.object_ids
                    .contains(medoid.metadata.object_id.as_ref().unwrap())
            );
            // The bin's majority label is the most frequent among its objects.
            let labels: Vec<&str> = s
                .objects
                .iter()
                .filter(|o| o.bin == b.bin)
                .filter_map(|o| o.label.as_deref())
                .collect();
            let count = |l: &str| labels.iter().filter(|&&x| x == l).count();
            let top = b.majority_label.as_deref().expect("labelled objects");
            assert!(labels.iter().all(|&l| count(l) <= count(top)), "{b:?}");
        }
        let expected_partitions = match method {
            "single-view" => 1,
            "mvec-pictures" => 200,
            "mvec-models" => 2,
            _ => 400,
        };
        assert_eq!(s.partitions, expected_partitions, "{method}");
        let stored = ursa.get_sorting_session(&s.id).await.unwrap();
        let bins =
            |s: &ursa::model::SortingSession| s.objects.iter().map(|o| o.bin).collect::<Vec<_>>();
        assert_eq!(bins(&stored), bins(&s));
        assert_eq!(stored.bins, s.bins);
    }
    // The same seed gives the same decision.
    let a = ursa
        .create_sorting_session(request(&set.id, 3, "mvec-pictures"))
        .await
        .unwrap();
    let b = ursa
        .create_sorting_session(request(&set.id, 3, "mvec-pictures"))
        .await
        .unwrap();
    assert_eq!(a.objects, b.objects);

    // MVEC as a clustering algorithm: one assignment per picture.
    let run = ursa
        .create_clustering(ClusterRequest {
            dataset_id: None,
            image_set_id: Some(set.id.clone()),
            features: Some(FeatureRequest {
                model: None,
                models: vec!["efficientnet-lite0".into(), "efficientnet-lite1".into()],
            }),
            algorithm: "mvec".into(),
            k: 3,
            params: Default::default(),
        })
        .await
        .unwrap();
    assert_eq!(run.assignments.len(), 27);
    assert_eq!(run.params.partitions, Some(2));
    assert!(run.metrics.unwrap().nmi > 0.9);
}

/// The seeds [`assert_well_sorted_over_seeds`] checks, 0 to 4.
const SEEDS_CHECKED: u64 = 5;

/// The quality of `dmvc` sessions on the generated table, over seeds 0-4: JULE's networks
/// on 27 pictures are seed-dependent (one object of the 9 in the wrong bin is NMI 0.73), so
/// one seed's NMI would test the seed, not the method. The mean must pass 0.8, and most
/// seeds must sort every object right. `first_nmi` is that of the session already made for
/// `r` (its seed one of those); the other seeds' sessions are made (and stored) here.
async fn assert_well_sorted_over_seeds(
    ursa: &ursa::service::Ursa,
    r: &SortRequest,
    first_nmi: f64,
) {
    let first = r.seed.expect("the request's seed");
    assert!(
        first < SEEDS_CHECKED,
        "seed {first} is not among those checked"
    );
    let mut nmis = vec![first_nmi];
    for seed in (0..SEEDS_CHECKED).filter(|&s| s != first) {
        let mut r = r.clone();
        r.seed = Some(seed);
        let s = ursa.create_sorting_session(r).await.unwrap();
        nmis.push(s.metrics.expect("every object is labelled").nmi);
    }
    let mean = nmis.iter().sum::<f64>() / nmis.len() as f64;
    let perfect = nmis.iter().filter(|&&v| v > 0.999).count();
    assert!(mean > 0.8 && perfect >= 3, "NMI per seed {nmis:?}");
}

#[tokio::test]
async fn dmvc_sessions_decide_objects_by_their_pictures_and_keep_their_run() {
    let Some((_core, ursa, set)) = table().await else {
        return;
    };
    let two = vec!["efficientnet-lite0".into(), "efficientnet-lite1".into()];
    // One model is not multi-view; the session's own field is named.
    let e = ursa
        .create_sorting_session(request(&set.id, 3, "dmvc"))
        .await
        .unwrap_err();
    assert_eq!(field_of(e), "models");
    let mut r = request(&set.id, 1, "dmvc");
    r.models = Some(two.clone());
    assert_eq!(
        field_of(ursa.create_sorting_session(r.clone()).await.unwrap_err()),
        "bins",
        "JULE needs two clusters or more"
    );
    r.bins = 3;
    let s = ursa.create_sorting_session(r.clone()).await.unwrap();
    assert_eq!(s.method, "dmvc");
    assert_eq!((s.objects.len(), s.bins.len(), s.partitions), (9, 3, 1));
    assert!(
        s.objects
            .iter()
            .all(|o| o.n_pictures == 3 && (0.0..=1.0).contains(&o.confidence))
    );
    let m = s.metrics.as_ref().expect("every object is labelled");
    assert_well_sorted_over_seeds(&ursa, &r, m.nmi).await;
    // The run behind it is stored, with its network: newcomers can be assigned.
    let run = ursa
        .get_clustering(
            s.clustering_id
                .as_deref()
                .expect("a dmvc session names its run"),
        )
        .await
        .unwrap();
    assert_eq!((run.algorithm.as_str(), run.k), ("dmvc", 3));
    assert!(run.learned.is_some());
    // Each object went where most of its pictures went.
    let images = ursa.get_image_set(&set.id).await.unwrap().images;
    for o in &s.objects {
        let mut votes = [0usize; 3];
        for (im, &label) in images.iter().zip(&run.assignments) {
            if im.metadata.object_id.as_deref() == Some(o.object_id.as_str()) {
                votes[label] += 1;
            }
        }
        assert_eq!(votes[o.bin], *votes.iter().max().unwrap(), "{o:?}");
    }
    // The same seed, the same decisions.
    let again = ursa.create_sorting_session(r).await.unwrap();
    assert_eq!(again.objects, s.objects);
    let stored = ursa.get_sorting_session(&s.id).await.unwrap();
    assert_eq!(stored.clustering_id, s.clustering_id);
}

#[tokio::test]
async fn dmvc_sessions_run_the_variant_asked_for_and_no_other_method_takes_one() {
    let Some((_core, ursa, set)) = table().await else {
        return;
    };
    let mut r = request(&set.id, 3, "dmvc");
    r.models = Some(vec![
        "efficientnet-lite0".into(),
        "efficientnet-lite1".into(),
    ]);
    r.variant = Some("views".into());
    r.retrain = Some(true);
    let s = ursa.create_sorting_session(r.clone()).await.unwrap();
    let jule = s
        .params
        .jule
        .as_ref()
        .expect("a dmvc session shows JULE's parameters");
    assert_eq!(
        (jule.variant.as_deref(), jule.retrain),
        (Some("views"), true)
    );
    let run = ursa
        .get_clustering(s.clustering_id.as_deref().unwrap())
        .await
        .unwrap();
    assert_eq!(
        run.params.jule.as_ref(),
        Some(jule),
        "the run is what the session says"
    );
    assert_eq!(
        run.learned.as_ref().unwrap().dims.len(),
        2,
        "two views, no output MLP"
    );
    let m = s.metrics.as_ref().expect("every object is labelled");
    assert_well_sorted_over_seeds(&ursa, &r, m.nmi).await;
    // Unset, the run's defaults: MVnet without retraining.
    r.variant = None;
    r.retrain = None;
    let plain = ursa.create_sorting_session(r.clone()).await.unwrap();
    let jule = plain.params.jule.as_ref().unwrap();
    assert_eq!(
        (jule.variant.as_deref(), jule.retrain),
        (Some("mvnet"), false)
    );
    // An unknown variant names the session's field; other methods refuse both fields.
    r.variant = Some("late".into());
    assert_eq!(
        field_of(ursa.create_sorting_session(r).await.unwrap_err()),
        "variant"
    );
    let mut other = request(&set.id, 3, "mvec-pictures");
    other.variant = Some("views".into());
    assert_eq!(
        field_of(ursa.create_sorting_session(other).await.unwrap_err()),
        "variant"
    );
    let mut other = request(&set.id, 3, "single-view");
    other.retrain = Some(false);
    assert_eq!(
        field_of(ursa.create_sorting_session(other).await.unwrap_err()),
        "retrain"
    );
    let sessions = ursa
        .list_sorting_sessions(
            Some(&set.id),
            ursa::model::PageRequest {
                limit: 10,
                after: None,
            },
        )
        .await
        .unwrap();
    assert_eq!(
        sessions.items.len(),
        1 + SEEDS_CHECKED as usize,
        "nothing stored for the refused requests"
    );
}

#[tokio::test]
async fn dmvc_views_merges_the_trained_views_side_by_side() {
    let Some((_core, ursa, set)) = table().await else {
        return;
    };
    let cluster = |variant: &str, seed: u64| ClusterRequest {
        dataset_id: None,
        image_set_id: Some(set.id.clone()),
        features: Some(FeatureRequest {
            model: None,
            models: vec!["efficientnet-lite0".into(), "efficientnet-lite1".into()],
        }),
        algorithm: "dmvc".into(),
        k: 3,
        params: ursa::service::ClusterParams {
            variant: Some(variant.into()),
            seed: Some(seed),
            epochs: Some(3),
            ..Default::default()
        },
    };
    let run = ursa.create_clustering(cluster("views", 1)).await.unwrap();
    let resolved = run.params.jule.as_ref().expect("a dmvc run's parameters");
    assert_eq!(resolved.variant.as_deref(), Some("views"));
    let m = run.metrics.as_ref().expect("every picture is labelled");
    assert!(m.nmi > 0.8, "NMI {}", m.nmi);
    // Its network is the two views' MLPs, no output MLP; its space the two embeddings.
    let learned = run.learned.as_ref().expect("a deep run keeps its network");
    assert_eq!(
        learned.dims,
        vec![vec![1280, 160, 160], vec![1280, 160, 160]]
    );
    let (_, space) = ursa.clustering_embedding(&run.id).await.unwrap();
    assert_eq!(space.dim(), (run.assignments.len(), 320));
    for row in space.rows() {
        assert!((row.dot(&row) - 1.0).abs() < 1e-4, "unit rows");
    }
    // The run's report is that merging step: no training.
    let merging = run.merging.as_ref().unwrap();
    assert_eq!(merging.periods.len(), 1);
    assert_eq!(merging.periods[0].triplets, 0);
    assert!(run.timings_ms.contains_key("stage view-1"));
    // The same seed, the same run; an unknown variant names the field.
    let again = ursa.create_clustering(cluster("views", 1)).await.unwrap();
    assert_eq!(again.assignments, run.assignments);
    let e = ursa
        .create_clustering(cluster("late", 1))
        .await
        .unwrap_err();
    assert_eq!(field_of(e), "params.variant");
}

#[tokio::test]
async fn the_evaluation_reports_dmvc_sessions_beside_mvec_pictures() {
    let Some((_core, ursa, set)) = table().await else {
        return;
    };
    let two: Vec<String> = vec!["efficientnet-lite0".into(), "efficientnet-lite1".into()];
    let mut r = ursa::service::evaluation::EvaluationRequest::new(set.id.clone());
    r.models = Some(two.clone());
    (r.problems, r.draws, r.repeats, r.seed) = (5, 50, 1, 4);
    let report = ursa
        .evaluate_sorting(&r, &ursa::service::JobContext::detached())
        .await
        .unwrap();
    let protocols: Vec<(&str, &str)> = report
        .rows
        .iter()
        .map(|row| (row.protocol.as_str(), row.model.as_str()))
        .collect();
    assert_eq!(
        protocols,
        [
            ("single-picture", "efficientnet-lite0"),
            ("single-picture", "efficientnet-lite0"),
            ("mvec-pictures", "efficientnet-lite0"),
            ("single-picture", "efficientnet-lite1"),
            ("single-picture", "efficientnet-lite1"),
            ("mvec-pictures", "efficientnet-lite1"),
            ("dmvc-pictures", "efficientnet-lite0+efficientnet-lite1"),
        ]
    );
    // The row is what a dmvc session with the same seed and models decides.
    let dmvc = report.rows.last().unwrap();
    let mut session = request(&set.id, 3, "dmvc");
    session.models = Some(two);
    let s = ursa.create_sorting_session(session).await.unwrap();
    let m = s.metrics.expect("every object is labelled");
    assert!((dmvc.nmi - m.nmi).abs() < 1e-9, "{} vs {}", dmvc.nmi, m.nmi);
    assert!((dmvc.purity - m.purity).abs() < 1e-9);
    assert_eq!(dmvc.algorithm, "dmvc mvnet");
}

/// Jobs stored (one page holds them all here).
async fn job_count(ursa: &ursa::service::Ursa) -> usize {
    ursa.list_jobs(Default::default(), Default::default())
        .await
        .unwrap()
        .items
        .len()
}

#[tokio::test]
async fn the_evaluation_reports_the_dmvc_configurations_asked_for() {
    use serde_json::json;
    use ursa::service::evaluation::{DmvcRun, EvaluationRequest, MAX_DMVC_RUNS};
    let Some((_core, ursa, set)) = table().await else {
        return;
    };
    let two: Vec<String> = vec!["efficientnet-lite0".into(), "efficientnet-lite1".into()];
    let mut r = EvaluationRequest::new(set.id.clone());
    r.models = Some(two.clone());
    (r.problems, r.draws, r.repeats, r.seed) = (2, 20, 1, 6);
    r.dmvc = Some(vec![
        DmvcRun::from_label("views-retrain"),
        DmvcRun::default(),
    ]);
    let report = ursa
        .evaluate_sorting(&r, &ursa::service::JobContext::detached())
        .await
        .unwrap();
    let dmvc: Vec<_> = report
        .rows
        .iter()
        .filter(|row| row.protocol == "dmvc-pictures")
        .collect();
    let names: Vec<&str> = dmvc.iter().map(|row| row.algorithm.as_str()).collect();
    assert_eq!(names, ["dmvc views-retrain", "dmvc mvnet"]);
    // Each row is what a session with that variant and retraining decides.
    for (row, (variant, retrain)) in dmvc.iter().zip([(Some("views"), Some(true)), (None, None)]) {
        let mut session = request(&set.id, 3, "dmvc");
        session.models = Some(two.clone());
        session.seed = Some(6);
        session.variant = variant.map(str::to_string);
        session.retrain = retrain;
        let s = ursa.create_sorting_session(session).await.unwrap();
        let m = s.metrics.expect("every object is labelled");
        assert!(
            (row.nmi - m.nmi).abs() < 1e-9,
            "{}: {} vs {}",
            row.algorithm,
            row.nmi,
            m.nmi
        );
    }
    // No dmvc rows when none are asked for.
    r.dmvc = Some(Vec::new());
    let report = ursa
        .evaluate_sorting(&r, &ursa::service::JobContext::detached())
        .await
        .unwrap();
    assert!(
        report
            .rows
            .iter()
            .all(|row| row.protocol != "dmvc-pictures")
    );
    // An unknown variant and too many configurations are refused when the job is
    // created, naming the field, and no job is stored.
    let before = job_count(&ursa).await;
    for (dmvc, field) in [
        (json!([{}, {"variant": "late"}]), "params.dmvc[1].variant"),
        (json!(vec![json!({}); MAX_DMVC_RUNS + 1]), "params.dmvc"),
        (json!([{"variant": "views", "epochs": 3}]), "params.dmvc"),
    ] {
        let e = ursa
            .create_job(
                "evaluation",
                json!({"image_set_id": set.id, "models": two, "dmvc": dmvc}),
            )
            .await
            .unwrap_err();
        assert!(field_of(e).starts_with(field), "{field}");
    }
    // dmvc asked for over one model.
    let e = ursa
        .create_job(
            "evaluation",
            json!({"image_set_id": set.id, "models": ["efficientnet-lite0"], "dmvc": [{}]}),
        )
        .await
        .unwrap_err();
    assert_eq!(field_of(e), "params.dmvc");
    let after = job_count(&ursa).await;
    assert_eq!(before, after);
}

#[tokio::test]
async fn a_session_over_http_links_each_bin_to_its_medoid_picture_and_thumbnail() {
    use http_body_util::BodyExt;
    use tower::ServiceExt;
    let Some((_core, ursa, set)) = table().await else {
        return;
    };
    let s = ursa
        .create_sorting_session(request(&set.id, 3, "mvec-pictures"))
        .await
        .unwrap();
    let app = ursa::http::router(ursa.clone(), 4 << 20);
    let get = |uri: String| {
        let app = app.clone();
        async move {
            let req = axum::http::Request::builder()
                .uri(uri)
                .body(axum::body::Body::empty())
                .unwrap();
            let resp = app.oneshot(req).await.unwrap();
            let status = resp.status();
            let ctype = resp.headers().get("content-type").cloned();
            let bytes = resp.into_body().collect().await.unwrap().to_bytes();
            (status, ctype, bytes)
        }
    };
    let (status, _, body) = get(format!("/v1/sorting-sessions/{}", s.id)).await;
    assert_eq!(status, 200);
    let v: serde_json::Value = serde_json::from_slice(&body).unwrap();
    for (bin, b) in v["bins"].as_array().unwrap().iter().zip(&s.bins) {
        let picture = format!("/v1/image-sets/{}/images/{}", set.id, b.medoid_image_id);
        assert_eq!(bin["medoid_url"], picture.as_str());
        assert_eq!(bin["majority_label"].as_str(), b.majority_label.as_deref());
        let (status, ctype, _) = get(bin["medoid_thumbnail_url"].as_str().unwrap().into()).await;
        assert_eq!(
            (status.as_u16(), ctype.unwrap().to_str().unwrap()),
            (200, "image/jpeg")
        );
    }
}
