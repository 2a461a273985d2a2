//! schemathesis (PyPI) fuzzes a live server from its own `/openapi.json`: no 5xx answer, and
//! no answer that contradicts the document (status code, content type, headers, body
//! schema), with a bounded number of examples per operation and a fixed seed. The server
//! first holds one resource of each kind (a dataset, a clustering, an image set, finished
//! trajectory and sweep jobs, a sorting session when the models are provisioned), whose ids
//! are given to schemathesis, so that the 200 answers are checked too, not only the 404s.

use crate::common;

use serde_json::{Value, json};

async fn image_set(http: &str, name: &str) -> Value {
    let mut form = reqwest::multipart::Form::new().text("name", name.to_string());
    let mut metadata = vec![];
    for i in 0..6u8 {
        let img = image::RgbImage::from_fn(40, 30, |x, y| {
            image::Rgb([
                i * 40,
                (x * 6) as u8,
                if i < 3 { 30 } else { 220 } ^ (y as u8),
            ])
        });
        let part = reqwest::multipart::Part::bytes(common::png(img)).file_name(format!("{i}.png"));
        form = form.part("image", part);
        metadata.push(
            json!({"object_id": format!("o{}", i / 2), "label": if i < 3 { "a" } else { "b" }}),
        );
    }
    form = form.text("metadata", json!(metadata).to_string());
    let r = reqwest::Client::new()
        .post(format!("{http}/v1/image-sets"))
        .multipart(form)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 201);
    let meta: Value = r.json().await.unwrap();
    reqwest::get(format!(
        "{http}/v1/image-sets/{}",
        meta["id"].as_str().unwrap()
    ))
    .await
    .unwrap()
    .json()
    .await
    .unwrap()
}

/// One `[[operations]]` block of schemathesis' configuration: these operations (by name,
/// `METHOD /path`) take these path parameters. (Names, not path and method filters: the
/// filters of one block are alternatives, so `GET` would match every GET.)
fn block(operations: &[&str], params: &[(&str, &str)]) -> String {
    let names: Vec<String> = operations.iter().map(|o| format!("\"{o}\"")).collect();
    let params: Vec<String> = params
        .iter()
        .map(|(k, v)| format!("\"path.{k}\" = \"{v}\""))
        .collect();
    format!(
        "[[operations]]\ninclude-name = [{}]\nparameters = {{ {} }}\n\n",
        names.join(", "),
        params.join(", ")
    )
}

#[tokio::test(flavor = "multi_thread")]
async fn schemathesis_finds_no_server_error_and_no_answer_against_the_document() {
    if !common::tool(
        "schemathesis",
        &["--version"],
        "schemathesis is not installed (make python-deps)",
    ) {
        return;
    }
    let models = common::provisioned_models().is_some();
    let dir = tempfile::tempdir().unwrap();
    let mut config = common::serve_config(dir.path());
    config.max_body_bytes = 1 << 20;
    // Authentication off: the fuzzer makes tokens through `POST /v1/tokens`, and the first
    // one would close every other operation to it (401s: documented, but nothing tested).
    config.insecure_no_auth = true;
    let s = common::start_server(&config).await;
    let http = s.http.clone();

    // One resource of each kind to read, and a second one of those that can be deleted.
    let rows: Vec<Vec<f64>> = (0..12)
        .map(|i| vec![(i / 4) as f64 * 5.0 + i as f64 * 0.1, 1.0])
        .collect();
    let dataset = |name: &str| json!({"name": name, "features": rows, "labels": (0..12).map(|i| format!("g{}", i / 4)).collect::<Vec<_>>()});
    let d1 = common::post_json(&format!("{http}/v1/datasets"), &dataset("read")).await;
    let d2 = common::post_json(&format!("{http}/v1/datasets"), &dataset("delete")).await;
    let (d1, d2) = (d1["id"].as_str().unwrap(), d2["id"].as_str().unwrap());
    let run = common::post_json(
        &format!("{http}/v1/clusterings"),
        &json!({"dataset_id": d1, "algorithm": "kmeans", "k": 3}),
    )
    .await;
    let i1 = image_set(&http, "read").await;
    let i2 = image_set(&http, "delete").await;
    let image = i1["images"][0]["id"].as_str().unwrap();
    let (i1, i2) = (i1["id"].as_str().unwrap(), i2["id"].as_str().unwrap());
    let trajectory = json!({
        "robot": "iiwa14", "task": {"kind": "positioning", "target_mm": [500, 500, 500]},
        "samples": 20, "max_iterations": 3, "seed": 1, "params": {"horizon": 1}
    });
    let t = common::post_json(&format!("{http}/v1/trajectory-jobs"), &trajectory.clone()).await;
    let sweep = json!({"request": trajectory, "grid": {"sigma_ini": [1.0], "v": [0.1], "epsilon_ini": [0.1], "alpha": [1e-7], "seeds": 1}});
    let w = common::post_json(&format!("{http}/v1/trajectory-sweeps"), &sweep).await;
    let (t, w) = (t["id"].as_str().unwrap(), w["id"].as_str().unwrap());
    common::job_reaches(&http, t, "finished").await;
    common::job_reaches(&http, w, "finished").await;

    let c = run["id"].as_str().unwrap();
    let mut toml = String::new();
    toml += &block(&["GET /v1/datasets/{id}"], &[("id", d1)]);
    toml += &block(&["DELETE /v1/datasets/{id}"], &[("id", d2)]);
    toml += &block(
        &[
            "GET /v1/clusterings/{id}",
            "POST /v1/clusterings/{id}/assign",
            "GET /v1/clusterings/{id}/embedding",
        ],
        &[("id", c)],
    );
    toml += &block(
        &[
            "GET /v1/image-sets/{id}",
            "POST /v1/image-sets/{id}/images",
            "GET /v1/image-sets/{id}/images/{image_id}",
            "GET /v1/image-sets/{id}/images/{image_id}/thumbnail",
        ],
        &[("id", i1), ("image_id", image)],
    );
    toml += &block(&["DELETE /v1/image-sets/{id}"], &[("id", i2)]);
    toml += &block(
        &[
            "GET /v1/jobs/{id}",
            "POST /v1/jobs/{id}/cancel",
            "GET /v1/jobs/{id}/events",
        ],
        &[("id", t)],
    );
    toml += &block(
        &[
            "GET /v1/trajectory-jobs/{id}",
            "DELETE /v1/trajectory-jobs/{id}",
            "GET /v1/trajectory-jobs/{id}/events",
        ],
        &[("id", t)],
    );
    toml += &block(
        &[
            "GET /v1/trajectory-sweeps/{id}",
            "DELETE /v1/trajectory-sweeps/{id}",
            "GET /v1/trajectory-sweeps/{id}/events",
        ],
        &[("id", w)],
    );
    toml += &block(
        &["GET /v1/models/{name}"],
        &[("name", "efficientnet-lite0")],
    );
    if models {
        let session = common::post_json(
            &format!("{http}/v1/sorting-sessions"),
            &json!({"image_set_id": i1, "bins": 2, "method": "single-view"}),
        )
        .await;
        let id = session["id"].as_str().unwrap();
        toml += &block(&["GET /v1/sorting-sessions/{id}"], &[("id", id)]);
    }
    let config_file = dir.path().join("schemathesis.toml");
    std::fs::write(&config_file, &toml).unwrap();

    let schema = format!("{http}/openapi.json");
    let report = dir.path().join("report");
    let out = tokio::task::spawn_blocking(move || {
        std::process::Command::new("schemathesis")
            .arg("--config-file")
            .arg(&config_file)
            .args(["run", &schema])
            .args([
                "--checks",
                "not_a_server_error,status_code_conformance,content_type_conformance,\
                 response_headers_conformance,response_schema_conformance",
            ])
            .args(["--phases", "examples,coverage,fuzzing"])
            // One worker: with two, schemathesis' threads parse Python source at once
            // (hypothesis describing its lambdas), and CPython 3.11's AST constructor keeps
            // its recursion depth per interpreter, not per thread, so it sometimes fails
            // with "AST constructor recursion depth mismatch" (see CPython gh-106905): a crash
            // of the tool reported as an error of whichever operation it was fuzzing.
            .args([
                "--max-examples",
                "25",
                "--seed",
                "20261217",
                "--workers",
                "1",
            ])
            .args(["--request-timeout", "30"])
            .arg("--report-dir")
            .arg(&report)
            .env("NO_COLOR", "1")
            .output()
            .unwrap()
    })
    .await
    .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    eprintln!("{toml}\n{text}");
    assert!(out.status.success(), "schemathesis found problems:\n{text}");
    assert!(text.contains("passed"), "{text}");
    s.shutdown().await;
}
