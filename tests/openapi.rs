//! The API described: `/openapi.json` is OpenAPI 3.1, names every route the router serves
//! and nothing it does not, and `/docs` works offline.

use crate::common;

use axum::body::Body;
use axum::http::{Request, StatusCode};
use http_body_util::BodyExt;
use serde_json::Value;
use tower::ServiceExt;

async fn send(app: &axum::Router, method: &str, uri: &str) -> (StatusCode, Vec<u8>) {
    let req = Request::builder()
        .method(method)
        .uri(uri)
        .header("content-type", "application/json")
        .body(Body::from(if method == "POST" { "{}" } else { "" }))
        .unwrap();
    let resp = app.clone().oneshot(req).await.unwrap();
    let status = resp.status();
    (
        status,
        resp.into_body()
            .collect()
            .await
            .unwrap()
            .to_bytes()
            .to_vec(),
    )
}

async fn document(app: &axum::Router) -> Value {
    let (status, body) = send(app, "GET", "/openapi.json").await;
    assert_eq!(status, StatusCode::OK);
    serde_json::from_slice(&body).unwrap()
}

#[tokio::test]
async fn every_documented_operation_is_served() {
    let c = common::core().await;
    let app = ursa::http::router(c.ursa.clone(), 1 << 20);
    let doc = document(&app).await;
    assert!(
        doc["openapi"].as_str().unwrap().starts_with("3.1"),
        "{}",
        doc["openapi"]
    );
    let paths = doc["paths"].as_object().unwrap();
    let mut operations = 0;
    for (path, item) in paths {
        let uri = path
            .split('/')
            .map(|seg| if seg.starts_with('{') { "none" } else { seg })
            .collect::<Vec<_>>()
            .join("/");
        for method in item.as_object().unwrap().keys() {
            let method = method.to_uppercase();
            if !["GET", "POST", "PUT", "DELETE", "PATCH"].contains(&method.as_str()) {
                continue;
            }
            let op = &item[method.to_lowercase()];
            assert!(
                op["responses"].as_object().is_some_and(|r| !r.is_empty()),
                "{method} {path} documents no response"
            );
            let (status, body) = send(&app, &method, &uri).await;
            let text = String::from_utf8_lossy(&body);
            assert_ne!(
                status,
                StatusCode::METHOD_NOT_ALLOWED,
                "{method} {path}: {text}"
            );
            assert!(
                !text.contains("no such route"),
                "{method} {path} is documented but not routed: {text}"
            );
            operations += 1;
        }
    }
    // Every /v1 resource family is there (a regression guard against a router that is
    // merged without its documentation).
    for prefix in [
        "/v1/datasets",
        "/v1/clusterings",
        "/v1/image-sets",
        "/v1/jobs",
        "/v1/sorting-sessions",
        "/v1/trajectory-jobs",
        "/v1/trajectory-sweeps",
        "/v1/view-scorers",
        "/v1/view-scores",
        "/v1/camera-poses",
        "/v1/models",
        "/healthz",
        "/readyz",
    ] {
        assert!(
            paths.keys().any(|p| p.starts_with(prefix)),
            "{prefix} is not documented"
        );
    }
    assert!(operations >= 38, "only {operations} operations documented");
}

/// No route can be added to the router without its documentation: the HTTP face registers
/// routes only through `utoipa_axum`'s `routes!`, which documents them, so plain axum
/// `.route(...)` and `axum::routing` do not appear in `src/http`.
#[test]
fn routes_are_only_added_through_the_documenting_macro() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src/http");
    let mut offenders = vec![];
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_none_or(|e| e != "rs") {
            continue;
        }
        let text = std::fs::read_to_string(&path).unwrap();
        for (i, line) in text.lines().enumerate() {
            let code = line.trim_start();
            if code.starts_with("//") {
                continue;
            }
            if code.contains(".route(") || code.contains("routing::") || code.contains(".nest(") {
                offenders.push(format!("{}:{}: {code}", path.display(), i + 1));
            }
        }
    }
    assert!(
        offenders.is_empty(),
        "undocumented routes:\n{}",
        offenders.join("\n")
    );
}

#[tokio::test]
async fn the_reference_pages_are_served_from_the_binary() {
    let c = common::core().await;
    let app = ursa::http::router(c.ursa.clone(), 1 << 20);
    let (status, body) = send(&app, "GET", "/docs/").await;
    assert_eq!(status, StatusCode::OK);
    let html = String::from_utf8_lossy(&body);
    assert!(html.contains("swagger-ui"), "{html}");
    assert!(
        !html.contains("://"),
        "the page loads something from elsewhere: {html}"
    );
    for asset in ["/docs/swagger-ui.css", "/docs/swagger-ui-bundle.js"] {
        let (status, body) = send(&app, "GET", asset).await;
        assert_eq!(status, StatusCode::OK, "{asset}");
        assert!(body.len() > 1000, "{asset}");
    }
    let (status, body) = send(&app, "GET", "/docs/swagger-initializer.js").await;
    assert_eq!(status, StatusCode::OK);
    assert!(String::from_utf8_lossy(&body).contains("/openapi.json"));
}

/// The document validates as OpenAPI 3.1 with `openapi-spec-validator` (PyPI), an
/// implementation independent of the one that wrote it.
#[tokio::test]
async fn the_document_validates_as_openapi_3_1() {
    if !common::tool(
        "python3",
        &["-c", "import openapi_spec_validator"],
        "openapi-spec-validator is not installed (make python-deps)",
    ) {
        return;
    }
    let c = common::core().await;
    let app = ursa::http::router(c.ursa.clone(), 1 << 20);
    let doc = document(&app).await;
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("openapi.json");
    std::fs::write(&file, doc.to_string()).unwrap();
    let out = std::process::Command::new("python3")
        .args([
            "-c",
            "import json, sys\n\
             from openapi_spec_validator import validate\n\
             from openapi_spec_validator import OpenAPIV31SpecValidator\n\
             validate(json.load(open(sys.argv[1])), cls=OpenAPIV31SpecValidator)\n\
             print('valid')",
        ])
        .arg(&file)
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success() && text.contains("valid"), "{text}");
}
