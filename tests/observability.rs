//! What an operator sees: `/metrics` moves as requests are made on both faces (gRPC by the
//! status clients got, not HTTP's 200), with real histogram buckets, job and feature
//! counters; every response carries a request id, which the job it queued keeps; and the
//! log of a real `ursa serve` has the request id on every line of a request, one access
//! line per request, JSON when asked, and no colour codes when redirected.

mod common;

use std::io::{BufRead, BufReader};

use serde_json::{Value, json};
use ursa::grpc::pb::job_service_client::JobServiceClient;
use ursa::grpc::pb::{GetJobRequest, ListJobsRequest};

/// The value of the sample `name{labels}` (labels in any order), 0 when absent.
fn sample(text: &str, name: &str, labels: &[(&str, &str)]) -> f64 {
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .filter_map(|l| l.rsplit_once(' '))
        .filter(|(series, _)| {
            let (n, rest) = series.split_once('{').unwrap_or((series, "}"));
            n == name
                && labels
                    .iter()
                    .all(|(k, v)| rest.contains(&format!("{k}=\"{v}\"")))
        })
        .map(|(_, v)| v.parse::<f64>().unwrap())
        .sum()
}

async fn metrics(http: &str) -> String {
    let r = reqwest::get(format!("{http}/metrics")).await.unwrap();
    assert_eq!(r.status(), 200);
    assert!(
        r.headers()["content-type"]
            .to_str()
            .unwrap()
            .starts_with("text/plain")
    );
    r.text().await.unwrap()
}

#[tokio::test(flavor = "multi_thread")]
async fn metrics_move_with_requests_and_jobs_keep_their_request_id() {
    let dir = tempfile::tempdir().unwrap();
    let s = common::start_server(&common::serve_config(dir.path())).await;
    let http = s.http.clone();
    let before = metrics(&http).await;
    let jobs_ok = [("method", "GET"), ("route", "/v1/jobs"), ("status", "200")];
    let missing = [("route", "/v1/jobs/{id}"), ("status", "404")];

    // HTTP: three listings, one job that does not exist, one unknown route.
    for _ in 0..3 {
        let r = reqwest::get(format!("{http}/v1/jobs")).await.unwrap();
        assert_eq!(r.status(), 200);
        let id = r.headers()["x-request-id"].to_str().unwrap();
        assert_eq!(id.len(), 36, "a UUID: {id}");
    }
    assert_eq!(
        reqwest::get(format!("{http}/v1/jobs/none"))
            .await
            .unwrap()
            .status(),
        404
    );
    assert_eq!(
        reqwest::get(format!("{http}/no/such/route"))
            .await
            .unwrap()
            .status(),
        404
    );
    // gRPC: two listings and a NOT_FOUND, which HTTP/2 carries with status 200.
    let mut jobs = JobServiceClient::connect(s.grpc.clone()).await.unwrap();
    for _ in 0..2 {
        jobs.list_jobs(ListJobsRequest::default()).await.unwrap();
    }
    let mut req = tonic::Request::new(GetJobRequest { id: "none".into() });
    req.metadata_mut()
        .insert("x-request-id", "grpc-call-7".parse().unwrap());
    let e = jobs.get_job(req).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::NotFound);
    assert_eq!(e.metadata().get("x-request-id").unwrap(), "grpc-call-7");

    // A job queued by a request that names its id: the id comes back and the job keeps it.
    let client = reqwest::Client::new();
    let r = client
        .post(format!("{http}/v1/trajectory-jobs"))
        .header("x-request-id", "cell-3-req-42")
        .json(&json!({"robot": "iiwa14", "task": {"kind": "positioning", "target_mm": [500, 500, 500]},
                      "samples": 20, "max_iterations": 2, "seed": 1, "params": {"horizon": 1}}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 202);
    assert_eq!(r.headers()["x-request-id"], "cell-3-req-42");
    let job: Value = r.json().await.unwrap();
    let id = job["id"].as_str().unwrap().to_string();
    let done = common::job_reaches(&http, &id, "finished").await;
    assert_eq!(done["request_id"], "cell-3-req-42");
    let grpc_job = jobs
        .get_job(GetJobRequest { id: id.clone() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(grpc_job.request_id, "cell-3-req-42");

    let after = metrics(&http).await;
    let delta = |name: &str, labels: &[(&str, &str)]| {
        sample(&after, name, labels) - sample(&before, name, labels)
    };
    assert_eq!(delta("ursa_http_requests_total", &jobs_ok), 3.0, "{after}");
    assert_eq!(delta("ursa_http_requests_total", &missing), 1.0);
    assert_eq!(
        delta(
            "ursa_http_requests_total",
            &[("route", "unmatched"), ("status", "404")]
        ),
        1.0
    );
    // A histogram with buckets: every listing took under 30 s, and the count is theirs.
    let bucket = [("method", "GET"), ("route", "/v1/jobs"), ("le", "30")];
    assert_eq!(
        delta("ursa_http_request_duration_seconds_bucket", &bucket),
        3.0
    );
    assert_eq!(
        delta("ursa_http_request_duration_seconds_count", &jobs_ok[..2]),
        3.0
    );
    assert!(after.contains("le=\"0.005\""), "fine buckets");
    let grpc = |method: &str, code: &str| {
        delta(
            "ursa_grpc_requests_total",
            &[
                ("service", "ursa.v1.JobService"),
                ("method", method),
                ("code", code),
            ],
        )
    };
    assert_eq!(grpc("ListJobs", "Ok"), 2.0, "{after}");
    assert!(
        grpc("GetJob", "NotFound") == 1.0,
        "the status read from the answer: {after}"
    );
    assert_eq!(grpc("GetJob", "Ok"), 1.0);
    // The job: ended once, its duration and queue wait observed, the gauge from the store.
    let trajectory = [("kind", "trajectory"), ("status", "finished")];
    assert_eq!(delta("ursa_jobs_ended_total", &trajectory), 1.0);
    assert_eq!(sample(&after, "ursa_jobs", &trajectory), 1.0);
    assert_eq!(
        delta("ursa_job_duration_seconds_count", &[("kind", "trajectory")]),
        1.0
    );
    assert_eq!(
        delta(
            "ursa_job_queue_wait_seconds_count",
            &[("kind", "trajectory")]
        ),
        1.0
    );
    assert!(sample(&after, "process_resident_memory_bytes", &[]) > 1e6);
    assert!(after.contains("ursa_store_pool_connections{"));
    for pool in ["writer", "reader"] {
        let wait = sample(&after, "ursa_store_pool_acquire_seconds", &[("pool", pool)]);
        assert!(wait > 0.0 && wait < 1.0, "{pool}: {wait}");
    }
    // Every store call's wait for its connection, in a histogram per pool: the requests
    // above read (listings) and wrote (the job).
    for pool in ["writer", "reader"] {
        let waits = delta("ursa_store_pool_wait_seconds_count", &[("pool", pool)]);
        assert!(waits >= 1.0, "{pool}: {waits} waits recorded");
        assert!(
            after.contains(&format!(
                "ursa_store_pool_wait_seconds_bucket{{pool=\"{pool}\",le=\"0.0001\"}}"
            )),
            "real buckets for {pool}"
        );
    }
    s.shutdown().await;
}

#[tokio::test(flavor = "multi_thread")]
async fn feature_extraction_is_counted_with_its_cache() {
    if common::provisioned_models().is_none() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let s = common::start_server(&common::serve_config(dir.path())).await;
    let http = s.http.clone();
    let (files, _) = common::objects(2, 5);
    let n = files.len() as f64;
    let mut form = reqwest::multipart::Form::new();
    for f in files {
        form = form.part(
            "image",
            reqwest::multipart::Part::bytes(f.bytes).file_name(f.file_name),
        );
    }
    let set: Value = reqwest::Client::new()
        .post(format!("{http}/v1/image-sets"))
        .multipart(form)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let before = metrics(&http).await;
    let cluster = json!({"image_set_id": set["id"], "algorithm": "kmeans", "k": 3,
                         "features": {"model": "efficientnet-lite0"}});
    for _ in 0..2 {
        common::post_json(&format!("{http}/v1/clusterings"), &cluster).await;
    }
    let after = metrics(&http).await;
    let delta = |name: &str, labels: &[(&str, &str)]| {
        sample(&after, name, labels) - sample(&before, name, labels)
    };
    let model = [("model", "efficientnet-lite0")];
    assert_eq!(delta("ursa_feature_pictures_total", &model), n, "{after}");
    assert!(delta("ursa_feature_extraction_seconds_sum", &model) > 0.0);
    // The first clustering missed the cache for every picture, the second hit it.
    assert_eq!(
        delta("ursa_feature_cache_lookups_total", &[("result", "miss")]),
        n
    );
    assert_eq!(
        delta("ursa_feature_cache_lookups_total", &[("result", "hit")]),
        n
    );
    s.shutdown().await;
}

/// `ursa serve` as a process, its log (stderr) read line by line.
struct Process {
    child: std::process::Child,
    lines: std::sync::mpsc::Receiver<String>,
    http: String,
}

impl Process {
    fn start(dir: &std::path::Path, json_logs: bool) -> Process {
        let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_ursa"));
        cmd.args([
            "serve",
            "--http-addr",
            "127.0.0.1:0",
            "--grpc-addr",
            "127.0.0.1:0",
        ])
        .arg("--data-dir")
        .arg(dir)
        .env_remove("RUST_LOG")
        .stderr(std::process::Stdio::piped());
        if json_logs {
            cmd.args(["--log-format", "json"]);
        }
        let mut child = cmd.spawn().unwrap();
        let stderr = child.stderr.take().unwrap();
        let (tx, lines) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        let mut p = Process {
            child,
            lines,
            http: String::new(),
        };
        let listening = p.until(|l| l.contains("ursa listening"));
        let addr = listening
            .split("http")
            .find_map(|part| {
                let rest = part.trim_start_matches(['"', ':', '=', ' ']);
                rest.starts_with("127.0.0.1:").then(|| {
                    rest.chars()
                        .take_while(|c| c.is_ascii_digit() || *c == '.' || *c == ':')
                        .collect::<String>()
                })
            })
            .unwrap_or_else(|| panic!("no address in {listening}"));
        p.http = format!("http://{addr}");
        p
    }

    /// The next line that satisfies `want` (every line before it is dropped).
    fn until(&mut self, want: impl Fn(&str) -> bool) -> String {
        loop {
            let line = self
                .lines
                .recv_timeout(std::time::Duration::from_secs(30))
                .expect("the log line within 30 s");
            if want(&line) {
                return line;
            }
        }
    }
}

impl Drop for Process {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn log_lines_carry_the_request_id_as_json_and_without_colours() {
    let dir = tempfile::tempdir().unwrap();
    let mut p = Process::start(dir.path(), true);
    let client = reqwest::Client::new();
    let r = client
        .post(format!("{}/v1/trajectory-jobs", p.http))
        .header("x-request-id", "trace-me-1")
        .json(&json!({"robot": "iiwa14", "task": {"kind": "positioning", "target_mm": [500, 500, 500]},
                      "samples": 20, "max_iterations": 2, "seed": 1, "params": {"horizon": 1}}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 202);
    // One access line for the request, in JSON, under its request id.
    let line = p.until(|l| l.contains("ursa::access"));
    let access: Value = serde_json::from_str(&line).unwrap_or_else(|e| panic!("{e}: {line}"));
    assert_eq!(access["span"]["request_id"], "trace-me-1", "{line}");
    assert_eq!(access["fields"]["route"], "/v1/trajectory-jobs");
    assert_eq!(access["fields"]["status"], 202);
    assert!(access["fields"]["bytes"].as_u64().unwrap() > 0);
    assert!(access["fields"]["ms"].is_string() || access["fields"]["ms"].is_number());
    // The worker's lines of the job it queued carry the same request id.
    let started = p.until(|l| l.contains("job started"));
    let started: Value = serde_json::from_str(&started).unwrap();
    assert_eq!(started["span"]["request_id"], "trace-me-1", "{started}");
    assert_eq!(started["span"]["kind"], "trajectory");
    drop(p);

    // The text log, redirected to a pipe: no ANSI colour codes.
    let mut p = Process::start(dir.path(), false);
    reqwest::get(format!("{}/v1/jobs", p.http)).await.unwrap();
    let line = p.until(|l| l.contains("ursa::access"));
    assert!(
        !line.contains('\u{1b}'),
        "colour codes in a redirected log: {line:?}"
    );
    assert!(line.contains("request_id="), "{line}");
}

/// Every metric the Grafana dashboard and the alert rules of `deploy/` query is one ursa
/// exports (a renamed metric would leave a panel silently empty).
#[test]
fn the_deploy_dashboards_query_metrics_that_exist() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let names = std::fs::read_to_string(root.join("src/telemetry.rs")).unwrap();
    for file in [
        "deploy/grafana/ursa-dashboard.json",
        "deploy/prometheus/ursa-alerts.yml",
    ] {
        let text = std::fs::read_to_string(root.join(file)).unwrap();
        if file.ends_with(".json") {
            let _: Value = serde_json::from_str(&text).expect("the dashboard is JSON");
        }
        let mut found = 0;
        for (i, _) in text.match_indices("ursa_") {
            let name: String = text[i..]
                .chars()
                .take_while(|c| c.is_ascii_lowercase() || *c == '_')
                .collect();
            if name == "ursa_" || name.starts_with("ursa_overview") {
                continue;
            }
            let base = ["_bucket", "_sum", "_count"]
                .iter()
                .find_map(|s| name.strip_suffix(s))
                .unwrap_or(&name);
            assert!(
                names.contains(&format!("\"{base}\"")),
                "{file}: {name} is not exported"
            );
            found += 1;
        }
        assert!(found > 3, "{file}");
    }
}
