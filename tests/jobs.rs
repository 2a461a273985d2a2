//! Background jobs end to end on a running server: queue, claim, progress, SSE, cancellation,
//! and resumption of a job whose worker died (its lease ran out).

use crate::common;

use std::time::{Duration, SystemTime, UNIX_EPOCH};

use serde_json::{Value, json};
use ursa::model::RunStatus;
use ursa::server::ServeConfig;

use common::Running;

fn config(dir: &std::path::Path) -> ServeConfig {
    let mut c = common::serve_config(dir);
    c.job_lease_secs = 2;
    c
}

async fn start(dir: &std::path::Path) -> Running {
    common::start_server(&config(dir)).await
}

async fn post(url: &str, body: Value) -> (u16, Value) {
    let r = reqwest::Client::new()
        .post(url)
        .json(&body)
        .send()
        .await
        .unwrap();
    (r.status().as_u16(), r.json().await.unwrap())
}

/// The SSE stream of a job, read to its end, as (id, event, data) triples.
async fn sse(url: &str, last_event_id: Option<u64>) -> Vec<(u64, String, Value)> {
    let mut req = reqwest::Client::new().get(url);
    if let Some(id) = last_event_id {
        req = req.header("Last-Event-ID", id.to_string());
    }
    let text = tokio::time::timeout(Duration::from_secs(60), async {
        req.send().await.unwrap().text().await.unwrap()
    })
    .await
    .expect("the event stream ends when the job ends");
    text.split("\n\n")
        .filter(|block| block.contains("data:"))
        .map(|block| {
            let field = |name: &str| {
                block
                    .lines()
                    .find_map(|l| l.strip_prefix(name).map(|v| v.trim().to_string()))
                    .unwrap_or_default()
            };
            (
                field("id:").parse().unwrap(),
                field("event:"),
                serde_json::from_str(&field("data:")).unwrap(),
            )
        })
        .collect()
}

async fn dataset(http: &str) -> String {
    let (code, ds) = post(
        &format!("{http}/v1/datasets"),
        json!({"name": "pts", "features": [[0, 0], [0, 1], [9, 9], [9, 8]], "labels": ["a", "a", "b", "b"]}),
    )
    .await;
    assert_eq!(code, 201);
    ds["id"].as_str().unwrap().to_string()
}

#[tokio::test]
async fn a_clustering_job_runs_in_the_background_and_streams_its_events() {
    let dir = tempfile::tempdir().unwrap();
    let s = start(dir.path()).await;
    let id = dataset(&s.http).await;
    let (code, job) = post(
        &format!("{}/v1/jobs", s.http),
        json!({"kind": "clustering", "params": {"dataset_id": id, "algorithm": "kmeans", "k": 2, "params": {"seed": 1}}}),
    )
    .await;
    assert_eq!(code, 202, "{job}");
    assert_eq!(job["status"], "queued");
    let job_id = job["id"].as_str().unwrap();
    let events = sse(&format!("{}/v1/jobs/{job_id}/events", s.http), None).await;
    let statuses: Vec<&str> = events
        .iter()
        .filter(|e| e.1 == "status")
        .map(|e| e.2["data"]["status"].as_str().unwrap())
        .collect();
    assert_eq!(statuses, ["queued", "running", "finished"]);
    let ids: Vec<u64> = events.iter().map(|e| e.0).collect();
    assert!(ids.windows(2).all(|w| w[1] == w[0] + 1), "{ids:?}");
    // Resuming after the second event replays exactly the rest.
    let rest = sse(&format!("{}/v1/jobs/{job_id}/events", s.http), Some(2)).await;
    assert_eq!(rest.len(), events.len() - 2);
    let done = common::get_json(&format!("{}/v1/jobs/{job_id}", s.http)).await;
    assert_eq!(done["status"], "finished");
    assert_eq!(done["progress"], 1.0);
    let run = common::get_json(&format!(
        "{}/v1/clusterings/{}",
        s.http,
        done["result"]["clustering_id"].as_str().unwrap()
    ))
    .await;
    assert_eq!(run["metrics"]["nmi"], 1.0);
    s.shutdown().await;
}

#[tokio::test]
async fn bad_jobs_are_refused_naming_the_field_and_a_failed_job_says_why() {
    let dir = tempfile::tempdir().unwrap();
    let s = start(dir.path()).await;
    let url = format!("{}/v1/jobs", s.http);
    let (code, e) = post(&url, json!({"kind": "teleport", "params": {}})).await;
    assert_eq!((code, e["error"]["field"].as_str()), (400, Some("kind")));
    let (code, e) = post(
        &url,
        json!({"kind": "clustering", "params": {"dataset_id": "x", "algorithm": "kmeans", "k": 0}}),
    )
    .await;
    assert_eq!(
        (code, e["error"]["field"].as_str()),
        (400, Some("params.k"))
    );
    let (code, e) = post(
        &url,
        json!({"kind": "features", "params": {"image_set_id": "nope", "model": "m"}}),
    )
    .await;
    assert_eq!(code, 404, "{e}");
    // A clustering of a dataset that does not exist is refused at once.
    let (code, e) = post(&url, json!({"kind": "clustering", "params": {"dataset_id": "gone", "algorithm": "kmeans", "k": 2}})).await;
    assert_eq!(code, 404, "{e}");
    // One whose dataset is deleted while it waits fails, saying why. A long job holds the
    // only worker meanwhile.
    let (code, busy) = post(
        &format!("{}/v1/trajectory-jobs", s.http),
        json!({"robot": "iiwa14", "task": {"kind": "positioning", "target_mm": [500, 500, 500]},
               "samples": 2000, "max_iterations": 1000, "params": {"tolerance_mm": 1e-9, "horizon": 10}}),
    )
    .await;
    assert_eq!(code, 202, "{busy}");
    let id = dataset(&s.http).await;
    let (code, job) = post(
        &url,
        json!({"kind": "clustering", "params": {"dataset_id": id, "algorithm": "kmeans", "k": 2}}),
    )
    .await;
    assert_eq!(code, 202);
    let deleted = reqwest::Client::new()
        .delete(format!("{}/v1/datasets/{id}", s.http))
        .send()
        .await
        .unwrap();
    assert_eq!(deleted.status().as_u16(), 204);
    let (code, _) = post(
        &format!("{url}/{}/cancel", busy["id"].as_str().unwrap()),
        json!({}),
    )
    .await;
    assert_eq!(code, 200);
    let events = sse(
        &format!("{url}/{}/events", job["id"].as_str().unwrap()),
        None,
    )
    .await;
    let last = &events.last().unwrap().2["data"];
    assert_eq!(last["status"], "failed");
    assert!(
        last["error"].as_str().unwrap().contains("not found"),
        "{last}"
    );
    s.shutdown().await;
}

fn now_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_millis() as i64
}

#[tokio::test]
async fn a_job_whose_worker_died_is_resumed_and_a_queued_job_cancels_at_once() {
    let dir = tempfile::tempdir().unwrap();
    // A first "process" queues two jobs; a worker claims one and dies (its lease expires).
    let s = start(dir.path()).await;
    let id = dataset(&s.http).await;
    s.shutdown().await;
    let store = common::open_store(&config(dir.path())).await;
    let params = json!({"dataset_id": id, "algorithm": "agglomerative", "k": 2});
    let job = |id: &str| common::queued_job(id, "clustering", params.clone());
    store.insert_job(&job("crashed")).await.unwrap();
    store.insert_job(&job("unwanted")).await.unwrap();
    let claimed = store
        .claim_job("dead-worker", now_ms(), now_ms() - 1, 3)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(
        (claimed.id.as_str(), claimed.status),
        ("crashed", RunStatus::Running)
    );
    let cancelled = store.request_cancel("unwanted").await.unwrap().unwrap();
    assert_eq!(cancelled.status, RunStatus::Cancelled);
    store.close().await;

    // The next process resumes the crashed job and never runs the cancelled one.
    let s = start(dir.path()).await;
    let events = sse(&format!("{}/v1/jobs/crashed/events", s.http), None).await;
    let last = &events.last().unwrap().2["data"];
    assert_eq!(last["status"], "finished", "{events:?}");
    let done = common::get_json(&format!("{}/v1/jobs/crashed", s.http)).await;
    assert_eq!(done["attempts"], 2);
    let unwanted = common::get_json(&format!("{}/v1/jobs/unwanted", s.http)).await;
    assert_eq!(unwanted["status"], "cancelled");
    assert!(unwanted.get("result").is_none());
    s.shutdown().await;
}

/// Uploads `n` distinct generated pictures as a new set; returns its id.
async fn picture_set(http: &str, n: u32) -> String {
    picture_set_with(http, n, reqwest::multipart::Form::new()).await
}

/// [`picture_set`] with the parts of `form` before the pictures (their metadata).
async fn picture_set_with(http: &str, n: u32, form: reqwest::multipart::Form) -> String {
    let form = (0..n).fold(form, |form, i| {
        let img = image::RgbImage::from_fn(32, 32, |x, y| {
            image::Rgb([(x * 8) as u8, (y * 8) as u8, (i % 256) as u8])
        });
        let mut bytes = std::io::Cursor::new(Vec::new());
        img.write_to(&mut bytes, image::ImageFormat::Png).unwrap();
        form.part(
            "image",
            reqwest::multipart::Part::bytes(bytes.into_inner()).file_name(format!("{i}.png")),
        )
    });
    let set: Value = reqwest::Client::new()
        .post(format!("{http}/v1/image-sets"))
        .multipart(form)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    set["id"].as_str().unwrap().to_string()
}

/// Runs a features job of `params` to its end: the job as created, and its events.
async fn features_job(http: &str, params: &Value) -> (Value, Vec<(u64, String, Value)>) {
    let (code, job) = post(
        &format!("{http}/v1/jobs"),
        json!({"kind": "features", "params": params}),
    )
    .await;
    assert_eq!(code, 202, "{job}");
    let url = format!("{http}/v1/jobs/{}/events", job["id"].as_str().unwrap());
    let events = sse(&url, None).await;
    (job, events)
}

#[tokio::test]
async fn cancelling_a_running_features_job_stops_it_and_keeps_what_was_cached() {
    if common::provisioned_models().is_none() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let s = start(dir.path()).await;
    let set_id = picture_set(&s.http, 256).await;
    let params = json!({"image_set_id": set_id, "model": "efficientnet-lite2"});
    let (_, job) = post(
        &format!("{}/v1/jobs", s.http),
        json!({"kind": "features", "params": params}),
    )
    .await;
    let url = format!("{}/v1/jobs/{}", s.http, job["id"].as_str().unwrap());
    // Wait for the first chunk, then cancel.
    let deadline = std::time::Instant::now() + Duration::from_secs(60);
    while common::get_json(&url).await["progress"].as_f64().unwrap() == 0.0 {
        assert!(std::time::Instant::now() < deadline, "no progress");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let (code, asked) = post(&format!("{url}/cancel"), json!({})).await;
    assert_eq!(code, 200);
    assert_eq!(asked["cancel_requested"], true);
    let events = sse(&format!("{url}/events"), None).await;
    assert_eq!(
        events.last().unwrap().2["data"]["status"],
        "cancelled",
        "{events:?}"
    );
    // The chunks done before the cancellation stay cached: a new job extracts only the rest.
    let (again, events) = features_job(&s.http, &params).await;
    let summary = &events.last().unwrap().2["data"]["result"]["features"];
    let (cached, extracted) = (
        summary["n_cached"].as_u64().unwrap(),
        summary["n_extracted"].as_u64().unwrap(),
    );
    assert!(
        (64..256).contains(&cached) && cached + extracted == 256,
        "{summary}"
    );
    // Its progress goes on from what was cached and never falls (issue 16, finding 12).
    let progress: Vec<f64> = events
        .iter()
        .filter(|e| e.1 == "progress")
        .map(|e| e.2["data"]["progress"].as_f64().unwrap())
        .collect();
    assert!(
        progress[0] > cached as f64 / 256.0 - 1e-9,
        "{progress:?} {cached}"
    );
    assert!(progress.windows(2).all(|w| w[0] <= w[1]), "{progress:?}");
    // A finished job's message is its last step's, not an earlier chunk's (the worker writes
    // the last report when the work ends; the race that lost it is timing-dependent and
    // not forced here).
    let finished = common::get_json(&format!(
        "{}/v1/jobs/{}",
        s.http,
        again["id"].as_str().unwrap()
    ))
    .await;
    assert!(
        finished["message"]
            .as_str()
            .unwrap()
            .starts_with("256/256 pictures"),
        "{finished}"
    );
    s.shutdown().await;
}

/// An evaluation job cancelled while it extracts the features of its first model stops
/// between extraction chunks, not after the model's last picture (it extracted with a
/// context that did not see the cancellation).
#[tokio::test]
async fn a_cancelled_evaluation_stops_extracting_at_once() {
    if common::provisioned_models().is_none() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let s = start(dir.path()).await;
    // 256 pictures of one condition: 128 objects of two pictures, in 4 classes.
    let metadata: Vec<Value> = (0..256)
        .map(|i| json!({"object_id": format!("o{}", i / 2), "label": format!("c{}", i / 2 % 4)}))
        .collect();
    let form = reqwest::multipart::Form::new().text("metadata", Value::from(metadata).to_string());
    let set_id = picture_set_with(&s.http, 256, form).await;
    let model = "efficientnet-lite2";
    let (code, job) = post(
        &format!("{}/v1/jobs", s.http),
        json!({"kind": "evaluation", "params": {"image_set_id": set_id, "models": [model],
               "problems": 2, "draws": 2, "repeats": 1}}),
    )
    .await;
    assert_eq!(code, 202, "{job}");
    let url = format!("{}/v1/jobs/{}", s.http, job["id"].as_str().unwrap());
    let deadline = std::time::Instant::now() + Duration::from_secs(60);
    while common::get_json(&url).await["status"] != "running" {
        assert!(
            std::time::Instant::now() < deadline,
            "the job did not start"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let (code, _) = post(&format!("{url}/cancel"), json!({})).await;
    assert_eq!(code, 200);
    let events = sse(&format!("{url}/events"), None).await;
    assert_eq!(events.last().unwrap().2["data"]["status"], "cancelled");
    // What it had extracted stays cached; the rest was never extracted.
    let params = json!({"image_set_id": set_id, "model": model});
    let (_, events) = features_job(&s.http, &params).await;
    let summary = &events.last().unwrap().2["data"]["result"]["features"];
    let cached = summary["n_cached"].as_u64().unwrap();
    assert!(
        cached < 256,
        "the cancelled evaluation extracted all: {summary}"
    );
    s.shutdown().await;
}

#[tokio::test]
async fn a_features_job_reports_progress_and_fills_the_cache() {
    if common::provisioned_models().is_none() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let s = start(dir.path()).await;
    // 70 distinct pictures: more than one extraction chunk, so progress is reported twice.
    let set_id = picture_set(&s.http, 70).await;
    let set_id = set_id.as_str();
    let (code, job) = post(
        &format!("{}/v1/jobs", s.http),
        json!({"kind": "features", "params": {"image_set_id": set_id, "model": "efficientnet-lite0"}}),
    )
    .await;
    assert_eq!(code, 202, "{job}");
    let events = sse(
        &format!("{}/v1/jobs/{}/events", s.http, job["id"].as_str().unwrap()),
        None,
    )
    .await;
    assert!(events.iter().any(|e| e.1 == "progress"), "{events:?}");
    let last = &events.last().unwrap().2["data"];
    assert_eq!(last["status"], "finished", "{last}");
    assert_eq!(last["result"]["features"]["n_extracted"], 70);
    // Clustering the set now runs no inference.
    let (code, run) = post(
        &format!("{}/v1/clusterings", s.http),
        json!({"image_set_id": set_id, "features": {"model": "efficientnet-lite0"}, "algorithm": "kmeans", "k": 3}),
    )
    .await;
    assert_eq!(code, 201, "{run}");
    assert_eq!(run["features"]["n_cached"], 70);
    s.shutdown().await;
}

#[tokio::test]
async fn a_trajectory_job_learns_a_positioning_and_logs_every_iteration() {
    let dir = tempfile::tempdir().unwrap();
    let s = start(dir.path()).await;
    let url = format!("{}/v1/trajectory-jobs", s.http);
    let body = json!({
        "robot": "iiwa14",
        "task": {"kind": "positioning", "target_mm": [500, 500, 500]},
        "update": "second-order",
        "samples": 40,
        "max_iterations": 16,
        "seed": 2,
        "params": {"sigma_ini": 1.0, "v": 0.1, "alpha": 1e-7, "horizon": 1, "tolerance_mm": 0.1}
    });
    let (code, job) = post(&url, body).await;
    assert_eq!(code, 202, "{job}");
    let id = job["id"].as_str().unwrap();
    let events = sse(&format!("{url}/{id}/events"), None).await;
    let logged: Vec<&Value> = events
        .iter()
        .filter(|e| e.1 == "log")
        .map(|e| &e.2["data"]["iteration"])
        .collect();
    let view = common::get_json(&format!("{url}/{id}")).await;
    assert_eq!(view["status"], "finished", "{view}");
    assert_eq!(view["converged"], true, "{view}");
    let iterations = view["iterations"].as_array().unwrap();
    assert_eq!(iterations.len(), logged.len(), "one event per iteration");
    assert!(view["final_distance_mm"].as_f64().unwrap() <= 0.1);
    assert_eq!(view["final_command_deg"].as_array().unwrap().len(), 7);
    assert!(
        iterations
            .iter()
            .all(|it| it["distance_mm"].is_number() && it["eta"].is_number())
    );
    // The routes of another kind do not show it (gRPC's WatchTrajectory agrees).
    let r = reqwest::get(format!("{}/v1/trajectory-sweeps/{id}/events", s.http))
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 404);
    // The generic listing shows it too.
    let all = common::get_json(&format!("{}/v1/jobs?kind=trajectory", s.http)).await;
    assert_eq!(all["jobs"].as_array().unwrap().len(), 1);

    // Bad requests name their field.
    for (patch, field) in [
        (json!({"robot": "r2d2"}), "robot"),
        (
            json!({"task": {"kind": "positioning", "target_mm": [5000, 0, 0]}}),
            "task.target_mm",
        ),
        (json!({"samples": 1}), "samples"),
        (json!({"params": {"horizon": 0}}), "params.horizon"),
        (json!({"params": {"sigma_ini": 1e9}}), "params.sigma_ini"),
        (json!({"update": "third-order"}), "update"),
        (json!({"cost_model": "oracle"}), "cost_model"),
        (json!({"params": {"horizon": 51}}), "params.horizon"),
        (json!({"params": {"alpha": -1}}), "params.alpha"),
        (
            json!({"params": {"epsilon_ini": "inf"}}),
            "params.epsilon_ini",
        ),
        (
            json!({"task": {"kind": "positioning", "target_mm": [1e308, 1e308, 0]}}),
            "task.target_mm",
        ),
        (
            json!({"task": {"kind": "laser-pointer", "pixel_mm": 0}}),
            "task.pixel_mm",
        ),
        (
            json!({"task": {"kind": "laser-pointer", "target_offset_mm": [1e9, 0]}}),
            "task.target_offset_mm",
        ),
    ] {
        let mut body = json!({"robot": "ur10", "task": {"kind": "positioning", "target_mm": [-800, -300, 300]}});
        for (k, v) in patch.as_object().unwrap() {
            body[k] = v.clone();
        }
        let (code, e) = post(&url, body).await;
        assert_eq!(
            (code, e["error"]["field"].as_str()),
            (400, Some(field)),
            "{e}"
        );
    }
    let (code, e) = post(
        &url,
        json!({"robot": "ur10", "task": {"kind": "positioning", "target_mm": [1, "x", 3]}}),
    )
    .await;
    assert_eq!(code, 400, "{e}");
    s.shutdown().await;
}

#[tokio::test]
async fn a_laser_pointer_job_and_a_sweep_run_as_jobs() {
    let dir = tempfile::tempdir().unwrap();
    let s = start(dir.path()).await;
    // Laser pointer on an unknown set-up: done within the camera's resolution (2 mm).
    let url = format!("{}/v1/trajectory-jobs", s.http);
    let (code, job) = post(
        &url,
        json!({"robot": "iiwa14", "task": {"kind": "laser-pointer", "setup_seed": 1}, "seed": 1,
               "max_iterations": 30, "cost_model": "quadratic-regression"}),
    )
    .await;
    assert_eq!(code, 202, "{job}");
    let id = job["id"].as_str().unwrap();
    sse(&format!("{url}/{id}/events"), None).await;
    let view = common::get_json(&format!("{url}/{id}")).await;
    assert_eq!(view["converged"], true, "{view}");
    assert!(view["final_distance_mm"].as_f64().unwrap() <= 2.0, "{view}");

    // A small grid, two seeds per combination; the seed is pinned at creation.
    let url = format!("{}/v1/trajectory-sweeps", s.http);
    let body = json!({
        "request": {"robot": "irb140", "task": {"kind": "positioning", "target_mm": [400, 100, 300]}},
        "grid": {"sigma_ini": [1, 10], "v": [0.1], "epsilon_ini": [1000], "alpha": [1e-7], "seeds": 2}
    });
    let (code, job) = post(&url, body).await;
    assert_eq!(code, 202, "{job}");
    let id = job["id"].as_str().unwrap();
    let events = sse(&format!("{url}/{id}/events"), None).await;
    assert_eq!(events.iter().filter(|e| e.1 == "log").count(), 2);
    let view = common::get_json(&format!("{url}/{id}")).await;
    assert_eq!(view["status"], "finished", "{view}");
    assert!(view["request"]["request"]["seed"].is_number(), "{view}");
    let rows = view["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    assert_eq!(rows[0]["sigma_ini"], 1.0);
    assert_eq!(rows[0]["converged"], 2, "{view}");
    // Bad grids name their field.
    for (grid, field) in [
        (json!({"v": []}), "grid.v"),
        (json!({"alpha": [0.0]}), "grid.alpha[0]"),
        (json!({"seeds": 0}), "grid.seeds"),
    ] {
        let (code, e) = post(
            &url,
            json!({"request": {"robot": "irb140", "task": {"kind": "positioning", "target_mm": [400, 100, 300]}}, "grid": grid}),
        )
        .await;
        assert_eq!(
            (code, e["error"]["field"].as_str()),
            (400, Some(field)),
            "{e}"
        );
    }
    s.shutdown().await;
}
