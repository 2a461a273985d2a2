//! `"algorithm": "gdl"` through the service: on groups that are not convex (two interleaved
//! half-moons, a ring around a blob) the neighbour graph finds them where ward on the raw
//! coordinates cannot, and the run says what it used.

mod common;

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
