//! `"algorithm": "jule"` through the service: on well-separated groups that are not convex
//! JULE finds them where ward cannot; the run keeps its network and embedding (downloadable,
//! and used to assign newcomers); a job stopped mid-run resumes from its last period's
//! checkpoint and ends as an uninterrupted run; bad parameters name their field and store
//! nothing.

use crate::common;

use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use serde_json::json;
use ursa::service::{ClusterParams, ClusterRequest, JobContext, NewDataset, UrsaError};

/// Two interleaved half-moons, a ring and the blob inside it, drawn near the pole of a
/// sphere in 16 dimensions (the plane at height 8, turned by a random rotation): JULE
/// compares rows by direction, as it does CNN features, and sees the same shapes.
fn moons_and_ring(per: usize, seed: u64) -> NewDataset {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let pi = std::f64::consts::PI;
    let mut plane = Vec::new();
    let mut labels = Vec::new();
    for i in 0..per {
        let t = pi * i as f64 / per as f64;
        let mut j = || rng.random_range(-0.05..0.05);
        plane.push([t.cos() + j(), t.sin() + j()]);
        labels.push(json!("upper"));
        plane.push([1.0 - t.cos() + j(), 0.5 - t.sin() + j()]);
        labels.push(json!("lower"));
        let r = 1.5 + j();
        plane.push([5.0 + r * (2.0 * t).cos(), r * (2.0 * t).sin()]);
        labels.push(json!("ring"));
        plane.push([5.0 + 4.0 * j(), 4.0 * j()]);
        labels.push(json!("blob"));
    }
    let dim = 16;
    let normal = Normal::new(0.0, 1.0).unwrap();
    let mut frame: Vec<Vec<f64>> = Vec::new();
    while frame.len() < 3 {
        let mut v: Vec<f64> = (0..dim).map(|_| normal.sample(&mut rng)).collect();
        for u in &frame {
            let dot: f64 = v.iter().zip(u).map(|(a, b)| a * b).sum();
            v.iter_mut().zip(u).for_each(|(a, b)| *a -= dot * b);
        }
        let norm = v.iter().map(|a| a * a).sum::<f64>().sqrt();
        frame.push(v.into_iter().map(|a| a / norm).collect());
    }
    let features = plane
        .iter()
        .map(|p| {
            let coords = [p[0] - 2.5, p[1], 8.0];
            (0..dim)
                .map(|k| coords.iter().zip(&frame).map(|(c, u)| c * u[k]).sum())
                .collect()
        })
        .collect();
    NewDataset {
        name: Some("moons and ring on a sphere".into()),
        features,
        labels: Some(labels),
        feature_names: None,
        object_ids: None,
    }
}

fn quick(seed: u64) -> ClusterParams {
    ClusterParams {
        seed: Some(seed),
        eta: Some(0.5),
        epochs: Some(3),
        neighbours: Some(10),
        ..Default::default()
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
async fn jule_finds_non_convex_groups_keeps_its_network_and_assigns_newcomers() {
    let t = common::core().await;
    let data = moons_and_ring(100, 3);
    let first_rows: Vec<Vec<f64>> = data.features[..12].to_vec();
    let ds = t.ursa.create_dataset(data).await.unwrap();
    let jule = t
        .ursa
        .create_clustering(request(&ds.id, "jule", quick(1)))
        .await
        .unwrap();
    let ward = t
        .ursa
        .create_clustering(request(&ds.id, "agglomerative", ClusterParams::default()))
        .await
        .unwrap();
    let nmi = |r: &ursa::model::ClusteringRun| r.metrics.as_ref().unwrap().nmi;
    assert!(nmi(&jule) > 0.95, "jule {}", nmi(&jule));
    assert!(nmi(&ward) < 0.85, "ward {}", nmi(&ward));
    // What ran, and how the merging went.
    let resolved = jule.params.jule.as_ref().unwrap();
    assert_eq!(
        (resolved.eta, resolved.epochs, resolved.batch),
        (0.5, 3, 100)
    );
    assert_eq!(resolved.negatives, "any");
    assert_eq!(jule.params.neighbours, Some(10));
    let merging = jule.merging.as_ref().unwrap();
    assert!(merging.initial_clusters > 4);
    assert_eq!(merging.periods.last().unwrap().clusters_after, 4);
    // The embedding, as stored: unit rows of the output width.
    let learned = jule.learned.as_ref().unwrap();
    assert_eq!(learned.dims, vec![vec![16, 160, 160]]);
    let (npy, embedding) = t.ursa.clustering_embedding(&jule.id).await.unwrap();
    assert_eq!(embedding.dim(), (400, 160));
    assert_eq!(&npy[..6], b"\x93NUMPY");
    for row in embedding.rows() {
        assert!((row.dot(&row) - 1.0).abs() < 1e-3);
    }
    // Newcomers through the network: the run's own first rows land in their clusters.
    let answer = t
        .ursa
        .assign_to_clustering(
            &jule.id,
            ursa::service::assign::AssignRequest {
                image_ids: vec![],
                rows: first_rows,
            },
        )
        .await
        .unwrap();
    let agree = answer
        .assignments
        .iter()
        .enumerate()
        .filter(|(i, a)| a.cluster == jule.assignments[*i])
        .count();
    assert!(agree >= 11, "{agree} of 12 assigned to their own cluster");
    // The review draws the embedding on its principal plane: one point per row, and the
    // learned clusters apart on it (a row is nearer its own cluster's rows on average).
    let review = t.ursa.review_clustering(&jule.id).await.unwrap();
    let plane = review.embedding_plane.as_ref().expect("a deep run's plane");
    assert_eq!(plane.len(), 400);
    let (mut within, mut between) = ((0.0, 0), (0.0, 0));
    for a in 0..plane.len() {
        for b in a + 1..plane.len() {
            let d = (plane[a][0] - plane[b][0]).hypot(plane[a][1] - plane[b][1]);
            let acc = if jule.assignments[a] == jule.assignments[b] {
                &mut within
            } else {
                &mut between
            };
            *acc = (acc.0 + d, acc.1 + 1);
        }
    }
    let mean = |(sum, n): (f64, usize)| sum / n as f64;
    assert!(mean(within) < 0.7 * mean(between), "{within:?} {between:?}");
    assert!(
        t.ursa
            .review_clustering(&ward.id)
            .await
            .unwrap()
            .embedding_plane
            .is_none()
    );
    // The same scatter on the run's page, and none on ward's.
    let app = ursa::http::router(t.ursa.clone(), 1 << 20);
    for (id, circles) in [(&jule.id, 400), (&ward.id, 0)] {
        let r = tower::ServiceExt::oneshot(
            app.clone(),
            axum::http::Request::get(format!("/clusterings/{id}"))
                .body(axum::body::Body::empty())
                .unwrap(),
        )
        .await
        .unwrap();
        assert_eq!(r.status(), 200);
        let html = axum::body::to_bytes(r.into_body(), 1 << 24).await.unwrap();
        let html = String::from_utf8_lossy(&html);
        assert_eq!(html.matches("<circle").count(), circles, "{id}");
        assert_eq!(html.contains("chart scatter"), circles > 0);
    }
    // Only deep runs have an embedding.
    match t.ursa.clustering_embedding(&ward.id).await {
        Err(UrsaError::InvalidArgument { field, .. }) => assert_eq!(field, "clustering"),
        other => panic!("{other:?}"),
    }
    assert!(matches!(
        t.ursa.clustering_embedding("nope").await,
        Err(UrsaError::NotFound { .. })
    ));
}

#[tokio::test]
async fn a_stopped_jule_job_resumes_from_its_checkpoint() {
    let t = common::core().await;
    let ds = t.ursa.create_dataset(moons_and_ring(60, 4)).await.unwrap();
    let whole = t
        .ursa
        .create_clustering(request(&ds.id, "jule", quick(9)))
        .await
        .unwrap();
    let job = t
        .ursa
        .create_job(
            "clustering",
            serde_json::to_value(request(&ds.id, "jule", quick(9))).unwrap(),
        )
        .await
        .unwrap();
    // Stop the first attempt once its first period is reported, as a crash would.
    let (ctx, mut channels) = JobContext::new(&job.id);
    let stopper = {
        let ctx = ctx.clone();
        tokio::spawn(async move {
            if channels.progress.changed().await.is_ok() {
                ctx.stop();
            }
        })
    };
    let first = t
        .ursa
        .create_clustering_with(request(&ds.id, "jule", quick(9)), &ctx)
        .await;
    stopper.await.unwrap();
    assert!(matches!(first, Err(UrsaError::Cancelled)), "{first:?}");
    let saved = t
        .store
        .load_checkpoint(&job.id, "jule/state")
        .await
        .unwrap()
        .expect("a checkpoint after the first period");
    let state: serde_json::Value = serde_json::from_str(&saved).unwrap();
    let done = state["period"].as_u64().unwrap();
    assert!(done >= 1 && done < whole.merging.as_ref().unwrap().periods.len() as u64);
    // The next attempt goes on from there and ends as the uninterrupted run.
    let (ctx, mut channels) = JobContext::new(&job.id);
    let resumed = t
        .ursa
        .create_clustering_with(request(&ds.id, "jule", quick(9)), &ctx)
        .await
        .unwrap();
    assert_eq!(resumed.assignments, whole.assignments);
    // Each period the resumed attempt ran was logged as a typed event, in order.
    let mut logged = Vec::new();
    while let Ok(entry) = channels.log.try_recv() {
        if let Some(p) = entry.get("jule_period") {
            let p: ursa::service::job_records::PeriodEvent =
                serde_json::from_value(p.clone()).unwrap();
            assert_eq!(p.stage, "jule");
            logged.push(p.report.period as u64);
        }
    }
    let all = whole.merging.as_ref().unwrap().periods.len() as u64;
    assert_eq!(logged, (done..all).collect::<Vec<_>>());
    let periods = |r: &ursa::model::ClusteringRun| {
        r.merging
            .as_ref()
            .unwrap()
            .periods
            .iter()
            .map(|p| (p.clusters_before, p.clusters_after, p.triplets))
            .collect::<Vec<_>>()
    };
    assert_eq!(periods(&resumed), periods(&whole));
    // An attempt that starts from the checkpoint of the last period (a crash between that
    // checkpoint and the job's end) trains nothing and logs no period a second time.
    let (ctx, mut channels) = JobContext::new(&job.id);
    let again = t
        .ursa
        .create_clustering_with(request(&ds.id, "jule", quick(9)), &ctx)
        .await
        .unwrap();
    assert_eq!(again.assignments, whole.assignments);
    assert_eq!(periods(&again), periods(&whole));
    while let Ok(entry) = channels.log.try_recv() {
        assert!(
            entry.get("jule_period").is_none(),
            "a period logged again: {entry}"
        );
    }
}

#[tokio::test]
async fn bad_jule_parameters_name_their_field_and_store_nothing() {
    let t = common::core().await;
    let ds = t.ursa.create_dataset(moons_and_ring(10, 5)).await.unwrap();
    let cases: Vec<(ClusterRequest, &str)> = vec![
        (
            ClusterRequest {
                k: 1,
                ..request(&ds.id, "jule", ClusterParams::default())
            },
            "k",
        ),
        (
            ClusterRequest {
                k: 41,
                ..request(&ds.id, "jule", ClusterParams::default())
            },
            "k",
        ),
        (
            request(
                &ds.id,
                "jule",
                ClusterParams {
                    eta: Some(1.0),
                    ..Default::default()
                },
            ),
            "params.eta",
        ),
        (
            request(
                &ds.id,
                "jule",
                ClusterParams {
                    eta: Some(0.0),
                    ..Default::default()
                },
            ),
            "params.eta",
        ),
        (
            request(
                &ds.id,
                "jule",
                ClusterParams {
                    neighbours: Some(40),
                    ..Default::default()
                },
            ),
            "params.neighbours",
        ),
        (
            request(
                &ds.id,
                "jule",
                ClusterParams {
                    negatives: Some("closest".into()),
                    ..Default::default()
                },
            ),
            "params.negatives",
        ),
        (
            request(
                &ds.id,
                "jule",
                ClusterParams {
                    margin: Some(-1.0),
                    ..Default::default()
                },
            ),
            "params.margin",
        ),
        (
            request(
                &ds.id,
                "jule",
                ClusterParams {
                    n_init: Some(3),
                    ..Default::default()
                },
            ),
            "params.n_init",
        ),
        (
            request(
                &ds.id,
                "kmeans",
                ClusterParams {
                    eta: Some(0.5),
                    ..Default::default()
                },
            ),
            "params.eta",
        ),
    ];
    for (r, field) in cases {
        match t.ursa.create_clustering(r.clone()).await {
            Err(UrsaError::InvalidArgument { field: f, .. }) => assert_eq!(f, field, "{r:?}"),
            other => panic!("{r:?}: {other:?}"),
        }
    }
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
