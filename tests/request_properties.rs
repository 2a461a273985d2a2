//! Property: random valid-looking requests to every POST endpoint never panic and never
//! answer 500. Each request is a valid template with seeded mutations (numbers made
//! extreme, strings long or empty, fields dropped, added or retyped); every answer must be
//! a success or the documented JSON error with its code, and the core must stay usable.

use crate::common;

use axum::body::Body;
use axum::http::Request;
use http_body_util::BodyExt;
use rand::{Rng, SeedableRng};
use serde_json::{Value, json};
use tower::ServiceExt;

async fn post(app: &axum::Router, uri: &str, body: String) -> (u16, Value) {
    let req = Request::builder()
        .method("POST")
        .uri(uri)
        .header("content-type", "application/json")
        .body(Body::from(body))
        .unwrap();
    let resp = app.clone().oneshot(req).await.unwrap();
    let status = resp.status().as_u16();
    let bytes = resp.into_body().collect().await.unwrap().to_bytes();
    (
        status,
        serde_json::from_slice(&bytes).unwrap_or(Value::Null),
    )
}

/// A value of a random kind that looks like something a client might send.
fn odd_value(rng: &mut impl Rng) -> Value {
    match rng.random_range(0..12) {
        0 => json!(0),
        1 => json!(-1),
        2 => json!(1e308),
        3 => json!(-1e308),
        4 => json!(u64::MAX),
        5 => json!(i64::MIN),
        6 => json!(1_000_000_000_000u64),
        7 => json!(""),
        8 => json!("x".repeat(rng.random_range(1..20_000))),
        9 => json!(null),
        10 => json!([1, 2, 3]),
        _ => json!({"nested": {"deeper": [0.5]}}),
    }
}

/// Mutates `v` in place: each leaf is replaced with probability `p`, object fields are
/// dropped or added now and then.
fn mutate(v: &mut Value, rng: &mut impl Rng, p: f64) {
    match v {
        Value::Object(map) => {
            let keys: Vec<String> = map.keys().cloned().collect();
            for k in keys {
                if rng.random_bool(p / 3.0) {
                    map.remove(&k);
                } else if let Some(child) = map.get_mut(&k) {
                    mutate(child, rng, p);
                }
            }
            if rng.random_bool(p / 4.0) {
                map.insert("unexpected".into(), odd_value(rng));
            }
        }
        Value::Array(items) => {
            if rng.random_bool(p / 4.0) {
                items.clear();
            }
            for item in items.iter_mut() {
                mutate(item, rng, p);
            }
        }
        leaf => {
            if rng.random_bool(p) {
                *leaf = odd_value(rng);
            }
        }
    }
}

#[tokio::test]
async fn mutated_requests_never_panic_or_answer_500() {
    let t = common::core().await;
    let app = ursa::http::router(t.ursa.clone(), 1 << 20);
    let (code, d) = post(
        &app,
        "/v1/datasets",
        json!({"name": "d", "features": (0..30).map(|i| vec![(i % 3) as f64 * 10.0 + i as f64 * 0.01, 1.0, (i * 7 % 5) as f64]).collect::<Vec<_>>(), "labels": (0..30).map(|i| format!("g{}", i % 3)).collect::<Vec<_>>()}).to_string(),
    )
    .await;
    assert_eq!(code, 201);
    let id = d["id"].as_str().unwrap().to_string();
    let templates: Vec<(&str, Value)> = vec![
        (
            "/v1/datasets",
            json!({"name": "n", "features": [[1, 2], [3, 4]], "labels": ["a", "b"], "feature_names": ["x", "y"], "object_ids": ["o1", "o2"]}),
        ),
        (
            "/v1/clusterings",
            json!({"dataset_id": id, "algorithm": "kmeans", "k": 3, "params": {"n_init": 2, "max_iter": 50, "tol": 1e-4, "seed": 1, "precision": "double"}}),
        ),
        (
            "/v1/clusterings",
            json!({"dataset_id": id, "algorithm": "gr-kmeans", "k": 3, "params": {"exponent": 2, "seed": 1}}),
        ),
        (
            "/v1/clusterings",
            json!({"dataset_id": id, "algorithm": "agglomerative", "k": 2, "params": {"linkage": "average", "standardize": true}}),
        ),
        (
            "/v1/clusterings",
            json!({"dataset_id": id, "algorithm": "gdl", "k": 2, "params": {"neighbours": 3}}),
        ),
        (
            "/v1/jobs",
            json!({"kind": "clustering", "params": {"dataset_id": id, "algorithm": "kmeans", "k": 2}}),
        ),
        (
            "/v1/jobs",
            json!({"kind": "evaluation", "params": {"image_set_id": "s", "problems": 10, "draws": 10, "repeats": 2}}),
        ),
        (
            "/v1/jobs",
            json!({"kind": "view-scores", "params": {"image_set_id": "s", "pipeline": {"model": "m", "algorithm": "ward"}}}),
        ),
        (
            "/v1/trajectory-jobs",
            json!({"robot": "iiwa14", "task": {"kind": "positioning", "target_mm": [500, 500, 500], "start_deg": [0, 0, 0, 0, 0, 0, 0]}, "samples": 40, "max_iterations": 5, "seed": 1, "params": {"sigma_ini": 1, "v": 0.1, "alpha": 1e-7, "epsilon_ini": 1000, "horizon": 2, "tolerance_mm": 0.1, "reuse_batches": 1}, "noise": {"motion_deg": 0.01, "sensor_mm": 0.1}}),
        ),
        (
            "/v1/trajectory-jobs",
            json!({"robot": "ur10", "task": {"kind": "laser-pointer", "setup_seed": 3, "target_offset_mm": [300, -200], "pixel_mm": 2}}),
        ),
        (
            "/v1/trajectory-sweeps",
            json!({"request": {"robot": "irb140", "task": {"kind": "positioning", "target_mm": [400, 100, 300]}}, "grid": {"sigma_ini": [1, 10], "v": [0.1], "epsilon_ini": [100], "alpha": [1e-7], "seeds": 1}}),
        ),
        (
            "/v1/sorting-sessions",
            json!({"image_set_id": "s", "bins": 3, "method": "mvec-pictures", "draws": 10, "seed": 1}),
        ),
        (
            "/v1/camera-poses",
            json!({"center_m": [0.6, 0, 0.2], "size_m": [0.1, 0.1, 0.1], "intrinsics": {"fx": 500, "fy": 500, "cx": 320, "cy": 240, "width": 640, "height": 480}, "candidates": [{"theta_deg": 10, "phi_deg": 30}, {"theta_deg": 200, "phi_deg": 60}]}),
        ),
        (
            "/v1/view-scores",
            json!({"scorer": "none", "center_m": [0, 0, 0], "theta_deg": 0, "phi_deg": 30}),
        ),
    ];
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(16);
    let mut answered = std::collections::BTreeMap::<u16, usize>::new();
    for (uri, template) in &templates {
        for i in 0..60 {
            let mut body = template.clone();
            // Light mutations (mostly valid requests that do work) and heavy ones.
            mutate(&mut body, &mut rng, if i % 2 == 0 { 0.04 } else { 0.25 });
            let text = body.to_string();
            let (code, answer) = post(&app, uri, text.clone()).await;
            *answered.entry(code).or_default() += 1;
            assert!(code != 500, "{uri} {text}: {answer}");
            assert!(
                (200..300).contains(&code) || answer["error"]["code"].is_string(),
                "{uri} {code}: {answer}"
            );
        }
    }
    eprintln!("answers by status: {answered:?}");
    // Still serving.
    let (code, _) = post(
        &app,
        "/v1/clusterings",
        json!({"dataset_id": id, "algorithm": "kmeans", "k": 3, "params": {"n_init": 1}})
            .to_string(),
    )
    .await;
    assert_eq!(code, 201);
}
