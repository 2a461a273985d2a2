//! ursa's algorithms against scikit-learn and SciPy on fixtures made by
//! `scripts/make_fixtures.py` (see that script for how to regenerate them).

use ndarray::Array2;
use serde_json::Value;
use ursa::cluster::agglomerative::{Linkage, linkage_from_features};
use ursa::cluster::kmeans::KMeansParams;
use ursa::metrics;

fn fixture(name: &str) -> Vec<Value> {
    let path = format!("{}/tests/fixtures/{name}.json", env!("CARGO_MANIFEST_DIR"));
    let v: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    v["cases"].as_array().unwrap().clone()
}

fn usizes(v: &Value) -> Vec<usize> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap() as usize)
        .collect()
}

fn matrix(v: &Value) -> Array2<f64> {
    let rows: Vec<Vec<f64>> = serde_json::from_value(v.clone()).unwrap();
    let (n, d) = (rows.len(), rows[0].len());
    Array2::from_shape_vec((n, d), rows.into_iter().flatten().collect()).unwrap()
}

#[test]
fn metrics_equal_scikit_learn() {
    for case in fixture("metrics") {
        let (t, p) = (usizes(&case["truth"]), usizes(&case["pred"]));
        let close = |a: f64, key: &str| {
            let b = case[key].as_f64().unwrap();
            assert!(
                (a - b).abs() < 1e-10,
                "{key}: ursa {a} vs sklearn {b} (n = {})",
                t.len()
            );
        };
        close(metrics::nmi(&t, &p), "nmi");
        close(metrics::fowlkes_mallows(&t, &p), "fmi");
        close(metrics::adjusted_rand(&t, &p), "ari");
        close(metrics::purity(&t, &p), "purity");
    }
}

#[test]
fn agglomerative_equals_scipy_and_scikit_learn() {
    for case in fixture("agglomerative") {
        let x = matrix(&case["x"]);
        for (name, expected) in case["linkages"].as_object().unwrap() {
            let linkage = Linkage::parse(name).unwrap();
            let dendrogram = linkage_from_features(x.view(), linkage);
            let z = matrix(&expected["z"]);
            for (i, m) in dendrogram.merges.iter().enumerate() {
                assert!(
                    (m.height - z[(i, 2)]).abs() < 1e-8 * z[(i, 2)].max(1.0),
                    "{name} merge {i} height"
                );
                assert_eq!(m.size, z[(i, 3)] as usize, "{name} merge {i} size");
            }
            for (k, labels) in expected["labels"].as_object().unwrap() {
                let ours = dendrogram.cut(k.parse().unwrap());
                let theirs = usizes(labels);
                assert_eq!(
                    metrics::adjusted_rand(&theirs, &ours),
                    1.0,
                    "{name}, k = {k}"
                );
            }
        }
    }
}

#[test]
fn kmeans_reaches_scikit_learn_inertia() {
    for case in fixture("kmeans") {
        let x = matrix(&case["x"]);
        let k = case["k"].as_u64().unwrap() as usize;
        let sk = case["sklearn_inertia"].as_f64().unwrap();
        let ours = KMeansParams {
            seed: 7,
            ..KMeansParams::new(k)
        }
        .fit(x.view())
        .unwrap();
        assert!(
            ours.inertia <= sk * 1.001,
            "k = {k}: ursa {} vs sklearn {sk}",
            ours.inertia
        );
    }
}

/// ursa's DH kinematics against robotics-toolbox-python (scripts/make_robot_fixtures.py):
/// the toolbox's DH models of the UR10 and IRB 140 (flange pose) and its URDF model of the
/// iiwa 14 R820 (flange position), 25 joint vectors each.
#[test]
fn forward_kinematics_equal_robotics_toolbox() {
    let path = format!(
        "{}/tests/fixtures/robot_fk.json",
        env!("CARGO_MANIFEST_DIR")
    );
    let all: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    for (name, cases) in all["arms"].as_object().unwrap() {
        let arm = ursa::robot::Arm::by_name(name).unwrap();
        for case in cases.as_array().unwrap() {
            let q: Vec<f64> = serde_json::from_value(case["q_deg"].clone()).unwrap();
            let expect: Vec<f64> = serde_json::from_value(case["position_mm"].clone()).unwrap();
            let got = arm.position_mm(&q);
            for k in 0..3 {
                assert!(
                    (got[k] - expect[k]).abs() < 1e-4,
                    "{name} {q:?}: {got} vs {expect:?}"
                );
            }
            if let Some(rotation) = case.get("rotation") {
                let r: Vec<Vec<f64>> = serde_json::from_value(rotation.clone()).unwrap();
                let t = arm.fk(&q);
                for (i, row) in r.iter().enumerate() {
                    for (j, v) in row.iter().enumerate() {
                        assert!((t[(i, j)] - v).abs() < 1e-9, "{name} {q:?} R[{i}][{j}]");
                    }
                }
            }
        }
    }
}
