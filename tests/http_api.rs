//! The HTTP API end to end through the router (no socket), over a real SQLite store.

use crate::common;

use axum::body::Body;
use axum::http::{Request, StatusCode};
use http_body_util::BodyExt;
use serde_json::{Value, json};
use tower::ServiceExt;

const LIMIT: usize = 1 << 20;

async fn call(
    app: &axum::Router,
    method: &str,
    uri: &str,
    ctype: &str,
    body: impl Into<Body>,
) -> (StatusCode, Value) {
    let req = Request::builder()
        .method(method)
        .uri(uri)
        .header("content-type", ctype)
        .body(body.into())
        .unwrap();
    let resp = app.clone().oneshot(req).await.unwrap();
    let status = resp.status();
    let bytes = resp.into_body().collect().await.unwrap().to_bytes();
    let v = if bytes.is_empty() {
        Value::Null
    } else {
        serde_json::from_slice(&bytes)
            .unwrap_or(Value::String(String::from_utf8_lossy(&bytes).into()))
    };
    (status, v)
}

async fn post_json(app: &axum::Router, uri: &str, body: Value) -> (StatusCode, Value) {
    call(app, "POST", uri, "application/json", body.to_string()).await
}

async fn get(app: &axum::Router, uri: &str) -> (StatusCode, Value) {
    call(app, "GET", uri, "application/json", Body::empty()).await
}

/// Three well separated groups on feature 0, noise on feature 1.
fn three_groups() -> Value {
    let mut features = vec![];
    let mut labels = vec![];
    for g in 0..3 {
        for i in 0..10 {
            features.push(vec![
                g as f64 * 10.0 + (i as f64) * 0.1,
                100.0 + (i * 7 % 5) as f64 * 0.5,
            ]);
            labels.push(format!("g{g}"));
        }
    }
    json!({"name": "groups", "features": features, "labels": labels})
}

async fn count_rows(core: &common::TestCore) -> (usize, usize) {
    use ursa::model::PageRequest;
    let page = PageRequest {
        limit: 500,
        after: None,
    };
    (
        core.store.list_datasets(&page).await.unwrap().items.len(),
        core.store
            .list_runs(&Default::default(), &page)
            .await
            .unwrap()
            .items
            .len(),
    )
}

#[tokio::test]
async fn health_and_readiness() {
    let core = common::core().await;
    let app = ursa::http::router(core.ursa.clone(), LIMIT);
    assert_eq!(get(&app, "/healthz").await.0, StatusCode::OK);
    let (s, body) = get(&app, "/readyz").await;
    assert_eq!(s, StatusCode::OK, "{body}");
    let (s, body) = get(&app, "/nope").await;
    assert_eq!(s, StatusCode::NOT_FOUND);
    assert_eq!(body["error"]["code"], "not_found");
    // Every error of every route is the documented body, a wrong method's too.
    let (s, body) = call(&app, "PUT", "/v1/datasets", "text/csv", "a\n1\n").await;
    assert_eq!(s, StatusCode::METHOD_NOT_ALLOWED);
    assert_eq!(body["error"]["code"], "method_not_allowed", "{body}");
}

#[tokio::test]
async fn upload_cluster_and_list() {
    let core = common::core().await;
    let app = ursa::http::router(core.ursa.clone(), LIMIT);
    let (s, ds) = post_json(&app, "/v1/datasets", three_groups()).await;
    assert_eq!(s, StatusCode::CREATED, "{ds}");
    assert_eq!(
        (ds["n_items"].as_u64(), ds["n_features"].as_u64()),
        (Some(30), Some(2))
    );
    let id = ds["id"].as_str().unwrap();

    for (algorithm, params) in [
        ("kmeans", json!({"seed": 1})),
        ("gr-kmeans", json!({"exponent": 2, "seed": 1})),
        ("cv-kmeans", json!({})),
        ("agglomerative", json!({"linkage": "average"})),
    ] {
        let (s, run) = post_json(
            &app,
            "/v1/clusterings",
            json!({"dataset_id": id, "algorithm": algorithm, "k": 3, "params": params}),
        )
        .await;
        assert_eq!(s, StatusCode::CREATED, "{algorithm}: {run}");
        assert_eq!(run["assignments"].as_array().unwrap().len(), 30);
        assert!(
            (run["metrics"]["nmi"].as_f64().unwrap() - 1.0).abs() < 1e-9,
            "{algorithm}: {run}"
        );
        assert!(run["timings_ms"]["total"].as_f64().is_some());
        let (s, again) = get(
            &app,
            &format!("/v1/clusterings/{}", run["id"].as_str().unwrap()),
        )
        .await;
        assert_eq!(s, StatusCode::OK);
        assert_eq!(again, run, "stored run equals the answer");
    }
    let (_, gr) = get(&app, "/v1/clusterings?page_size=1").await;
    assert_eq!(gr["clusterings"].as_array().unwrap().len(), 1);
    let token = gr["next_page_token"]
        .as_str()
        .expect("more pages")
        .to_string();
    let (_, rest) = get(
        &app,
        &format!("/v1/clusterings?page_size=10&page_token={token}&dataset_id={id}"),
    )
    .await;
    assert_eq!(rest["clusterings"].as_array().unwrap().len(), 3);
    assert!(rest["next_page_token"].is_null());

    // The weighted run reports weights that favour the informative feature.
    let (_, all) = get(&app, "/v1/clusterings").await;
    let gr = all["clusterings"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["algorithm"] == "gr-kmeans")
        .unwrap();
    let w = gr["weights"].as_array().unwrap();
    assert!(w[0].as_f64().unwrap() > w[1].as_f64().unwrap());
    assert_eq!(gr["params"]["seed"], 1);

    let (s, _) = call(
        &app,
        "DELETE",
        &format!("/v1/datasets/{id}"),
        "application/json",
        Body::empty(),
    )
    .await;
    assert_eq!(s, StatusCode::NO_CONTENT);
    assert_eq!(
        count_rows(&core).await,
        (0, 0),
        "runs go with their dataset"
    );
}

#[tokio::test]
async fn csv_upload_and_same_seed_reproduces() {
    let core = common::core().await;
    let app = ursa::http::router(core.ursa.clone(), LIMIT);
    let csv = "a,b,label\n0,0,x\n0.1,0.2,x\n5,5,y\n5.1,4.9,y\n9,0,z\n9.2,0.1,z\n";
    let (s, ds) = call(&app, "POST", "/v1/datasets?name=tiny", "text/csv", csv).await;
    assert_eq!(s, StatusCode::CREATED, "{ds}");
    assert_eq!(ds["name"], "tiny");
    assert_eq!(ds["feature_names"], json!(["a", "b"]));
    let req = json!({"dataset_id": ds["id"], "algorithm": "kmeans", "k": 3, "params": {"seed": 9, "n_init": 3}});
    let (_, a) = post_json(&app, "/v1/clusterings", req.clone()).await;
    let (_, b) = post_json(&app, "/v1/clusterings", req).await;
    assert_eq!(a["assignments"], b["assignments"]);
    assert_eq!(a["inertia"], b["inertia"]);
    assert_ne!(a["id"], b["id"]);
    let (s, full) = get(
        &app,
        &format!(
            "/v1/datasets/{}?include_data=true",
            ds["id"].as_str().unwrap()
        ),
    )
    .await;
    assert_eq!(s, StatusCode::OK);
    assert_eq!(full["features"][2], json!([5.0, 5.0]));
    assert_eq!(full["labels"][4], "z");
}

/// Each bad request gets a 4xx naming the field, and nothing is stored.
#[tokio::test]
async fn bad_input_is_rejected_and_nothing_is_stored() {
    let core = common::core().await;
    let app = ursa::http::router(core.ursa.clone(), 4096);
    let bad_uploads: Vec<(&str, String, &str)> = vec![
        (
            "application/json",
            json!({"features": []}).to_string(),
            "features",
        ),
        (
            "application/json",
            json!({"features": [[1.0, 2.0], [3.0]]}).to_string(),
            "features[1]",
        ),
        (
            "application/json",
            json!({"features": [[1.0], [2.0]], "labels": ["a"]}).to_string(),
            "labels",
        ),
        (
            "application/json",
            r#"{"features": [[1.0], [NaN]]}"#.to_string(),
            "features[1][0]",
        ),
        (
            "application/json",
            r#"{"features": [[1.0], [1e999]]}"#.to_string(),
            "features[1][0]",
        ),
        (
            "application/json",
            r#"{"features": [[1.0], ["x"]]}"#.to_string(),
            "features[1][0]",
        ),
        (
            "application/json",
            r#"{"features": [[1.0]], "colour": 1}"#.to_string(),
            "colour",
        ),
        ("application/json", "{not json".to_string(), "body"),
        ("text/csv", "a,b\n1,2\n3\n".to_string(), "csv"),
        ("text/csv", "a,b\n1,inf\n".to_string(), "features[0][1]"),
        ("text/csv", "a,b\n1,hello\n".to_string(), "csv"),
        ("application/xml", "<a/>".to_string(), "content-type"),
    ];
    for (ctype, body, field) in bad_uploads {
        let (s, e) = call(&app, "POST", "/v1/datasets", ctype, body.clone()).await;
        assert_eq!(s, StatusCode::BAD_REQUEST, "{body}: {e}");
        assert_eq!(e["error"]["code"], "invalid_argument");
        let got = e["error"]["field"].as_str().unwrap();
        assert!(
            got == field || got.starts_with(field),
            "{body}: field {got}, expected {field} ({e})"
        );
    }
    let big = json!({"features": vec![vec![1.0; 100]; 100]}).to_string();
    let (s, e) = call(&app, "POST", "/v1/datasets", "application/json", big).await;
    assert_eq!(s, StatusCode::PAYLOAD_TOO_LARGE, "{e}");
    assert_eq!(count_rows(&core).await, (0, 0));

    let (_, ds) = post_json(
        &app,
        "/v1/datasets",
        json!({"features": [[0.0], [1.0], [2.0]]}),
    )
    .await;
    let id = ds["id"].as_str().unwrap();
    let bad_runs = [
        (
            json!({"dataset_id": id, "algorithm": "kmeans", "k": 0}),
            "k",
        ),
        (
            json!({"dataset_id": id, "algorithm": "kmeans", "k": 4}),
            "k",
        ),
        (
            json!({"dataset_id": id, "algorithm": "kmeans", "k": -2}),
            "k",
        ),
        (
            json!({"dataset_id": id, "algorithm": "magic", "k": 2}),
            "algorithm",
        ),
        (
            json!({"dataset_id": id, "algorithm": "kmeans", "k": 2, "params": {"exponent": 2}}),
            "params.exponent",
        ),
        (
            json!({"dataset_id": id, "algorithm": "gr-kmeans", "k": 2, "params": {"exponent": -1}}),
            "params.exponent",
        ),
        (
            json!({"dataset_id": id, "algorithm": "agglomerative", "k": 2, "params": {"linkage": "x"}}),
            "params.linkage",
        ),
        (
            json!({"dataset_id": id, "algorithm": "kmeans", "k": 2, "params": {"bogus": 1}}),
            "params",
        ),
        (json!({"dataset_id": id, "algorithm": "kmeans"}), "body"),
        (
            json!({"dataset_id": "", "algorithm": "kmeans", "k": 1}),
            "dataset_id",
        ),
    ];
    for (body, field) in bad_runs {
        let (s, e) = post_json(&app, "/v1/clusterings", body.clone()).await;
        assert_eq!(s, StatusCode::BAD_REQUEST, "{body}: {e}");
        let got = e["error"]["field"].as_str().unwrap();
        assert!(
            got.starts_with(field),
            "{body}: field {got}, expected {field}"
        );
    }
    let (s, _) = post_json(
        &app,
        "/v1/clusterings",
        json!({"dataset_id": "missing", "algorithm": "kmeans", "k": 1}),
    )
    .await;
    assert_eq!(s, StatusCode::NOT_FOUND);
    // Both faces call it page_size (gRPC's ListJobs test checks the same field).
    let (s, e) = get(&app, "/v1/clusterings?page_size=501").await;
    assert_eq!(
        (s, e["error"]["field"].as_str()),
        (StatusCode::BAD_REQUEST, Some("page_size")),
        "{e}"
    );
    let (s, e) = get(&app, "/v1/clusterings?page_size=many").await;
    assert_eq!(
        (s, e["error"]["field"].as_str()),
        (StatusCode::BAD_REQUEST, Some("query")),
        "{e}"
    );
    let (s, e) = get(&app, "/v1/clusterings?page_token=zz").await;
    assert_eq!(
        (s, e["error"]["field"].as_str()),
        (StatusCode::BAD_REQUEST, Some("page_token"))
    );
    assert_eq!(count_rows(&core).await, (1, 0), "no run was stored");
}

#[tokio::test]
async fn camera_poses_around_an_object() {
    let core = common::core().await;
    let app = ursa::http::router(core.ursa.clone(), 1 << 20);
    let body = json!({
        "center_m": [0.5, 0.0, 0.1],
        "size_m": [0.3, 0.4, 0.0],
        "intrinsics": {"fx": 600, "fy": 600, "cx": 320, "cy": 240, "width": 640, "height": 480},
        "candidates": [{"theta_deg": 0, "phi_deg": 45}, {"theta_deg": 90, "phi_deg": 90}]
    });
    let (status, out) = post_json(&app, "/v1/camera-poses", body.clone()).await;
    assert_eq!(status, StatusCode::OK, "{out}");
    let r = out["radius_m"].as_f64().unwrap();
    assert!((0.5 * 600.0 / r - 0.7 * 480.0).abs() < 1e-9);
    let top = &out["poses"][1];
    assert!((top["position_m"][2].as_f64().unwrap() - (0.1 + r)).abs() < 1e-9);
    assert_eq!(top["matrix"].as_array().unwrap().len(), 4);
    assert!(top.get("reachable").is_none(), "no robot, no reachability");
    // With the IRB 140 at the origin: an object 0.5 m in front is reachable from above,
    // one 3 m away is not.
    let mut with_robot = body.clone();
    with_robot["robot"] = json!("irb140");
    with_robot["size_m"] = json!([0.1, 0.1, 0.0]);
    let (status, out) = post_json(&app, "/v1/camera-poses", with_robot.clone()).await;
    assert_eq!(status, StatusCode::OK, "{out}");
    assert_eq!(out["poses"][1]["reachable"], true, "{out}");
    with_robot["center_m"] = json!([3.0, 0.0, 0.1]);
    let (_, out) = post_json(&app, "/v1/camera-poses", with_robot.clone()).await;
    assert_eq!(out["poses"][0]["reachable"], false, "{out}");
    assert_eq!(out["poses"][1]["reachable"], false, "{out}");
    with_robot["robot"] = json!("c3po");
    let (status, e) = post_json(&app, "/v1/camera-poses", with_robot).await;
    assert_eq!(status, StatusCode::BAD_REQUEST);
    assert_eq!(e["error"]["field"], "robot");
    let mut bad = body;
    bad["candidates"][1]["phi_deg"] = json!(120);
    let (status, e) = post_json(&app, "/v1/camera-poses", bad).await;
    assert_eq!(status, StatusCode::BAD_REQUEST);
    assert_eq!(e["error"]["field"], "candidates[1].phi_deg");
}

/// A request as a browser sends it from a page of `origin` to the host `host`.
async fn from_page(
    app: &axum::Router,
    method: &str,
    uri: &str,
    origin: &str,
    body: Value,
) -> (StatusCode, axum::http::HeaderMap) {
    let req = Request::builder()
        .method(method)
        .uri(uri)
        .header("host", "127.0.0.1:8080")
        .header("origin", origin)
        .header("content-type", "application/json")
        .header("access-control-request-method", "POST")
        .body(Body::from(body.to_string()))
        .unwrap();
    let resp = app.clone().oneshot(req).await.unwrap();
    (resp.status(), resp.headers().clone())
}

#[tokio::test]
async fn pages_of_other_origins_cannot_write_unless_allowed() {
    let core = common::core().await;
    let app = ursa::http::router(core.ursa.clone(), LIMIT);
    // Another site's page: the write is refused and nothing is stored.
    let (s, _) = from_page(
        &app,
        "POST",
        "/v1/datasets",
        "http://evil.example",
        three_groups(),
    )
    .await;
    assert_eq!(s, StatusCode::FORBIDDEN);
    let (s, _) = from_page(&app, "POST", "/v1/datasets", "null", three_groups()).await;
    assert_eq!(s, StatusCode::FORBIDDEN, "a sandboxed page");
    assert_eq!(count_rows(&core).await, (0, 0));
    // It may still read (CORS keeps the answer from its script), and no CORS header invites it.
    let (s, headers) = from_page(
        &app,
        "GET",
        "/v1/datasets",
        "http://evil.example",
        json!({}),
    )
    .await;
    assert_eq!(s, StatusCode::OK);
    assert!(headers.get("access-control-allow-origin").is_none());
    // The server's own pages, and clients that are not browsers, write.
    let (s, _) = from_page(
        &app,
        "POST",
        "/v1/datasets",
        "http://127.0.0.1:8080",
        three_groups(),
    )
    .await;
    assert_eq!(s, StatusCode::CREATED);
    let (s, _) = post_json(&app, "/v1/datasets", three_groups()).await;
    assert_eq!(s, StatusCode::CREATED);
    // --cors-origin: that origin writes and gets CORS answers (preflight included); others not.
    let origins = ursa::http::origin::Origins::parse(&["https://dash.lab".into()]).unwrap();
    let app = ursa::http::router_with(
        core.ursa.clone(),
        &ursa::http::HttpOptions {
            max_body_bytes: LIMIT,
            origins,
            secure_cookies: false,
        },
    );
    let (s, headers) = from_page(
        &app,
        "OPTIONS",
        "/v1/datasets",
        "https://dash.lab",
        json!({}),
    )
    .await;
    assert!(s.is_success(), "{s}");
    assert_eq!(headers["access-control-allow-origin"], "https://dash.lab");
    let (s, _) = from_page(
        &app,
        "POST",
        "/v1/datasets",
        "https://dash.lab",
        three_groups(),
    )
    .await;
    assert_eq!(s, StatusCode::CREATED);
    let (s, _) = from_page(
        &app,
        "DELETE",
        "/v1/datasets/x",
        "http://evil.example",
        json!({}),
    )
    .await;
    assert_eq!(s, StatusCode::FORBIDDEN);
    assert_eq!(count_rows(&core).await.0, 3);
}
