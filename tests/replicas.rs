//! ursa as replicas (issue 21): API processes that run no jobs (`ursa serve --no-workers`)
//! and worker processes (`ursa worker`), all over one PostgreSQL database and one S3 bucket.
//! Jobs queued through one API replica run on the workers and are seen from the other; a
//! worker killed with SIGKILL mid-job loses only its lease: another worker takes the job over
//! and finishes it.

use crate::common;

use std::time::{Duration, Instant};

use serde_json::{Value, json};

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// An `ursa` process of the cluster, killed when dropped.
struct Process {
    child: std::process::Child,
    http: String,
}

impl Drop for Process {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

struct Cluster {
    database_url: String,
    blob_url: String,
    s3: common::LocalS3,
    dir: tempfile::TempDir,
}

impl Cluster {
    /// `ursa serve --no-workers` or `ursa worker`, on free ports, over the shared stores.
    async fn spawn(&self, command: &str) -> Process {
        let http_port = free_port();
        let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_ursa"));
        cmd.arg(command)
            .args(["--http-addr", &format!("127.0.0.1:{http_port}")])
            .args(["--grpc-addr", &format!("127.0.0.1:{}", free_port())])
            .args(["--database-url", &self.database_url])
            .args(["--blob-url", &self.blob_url])
            .args(["--job-lease-secs", "2"])
            .arg("--data-dir")
            .arg(self.dir.path().join(format!("{command}-{http_port}")))
            .env("AWS_ENDPOINT_URL", &self.s3.endpoint)
            .env("AWS_ALLOW_HTTP", "true")
            .env("AWS_ACCESS_KEY_ID", "test")
            .env("AWS_SECRET_ACCESS_KEY", "test")
            .env("AWS_REGION", "us-east-1")
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null());
        // The provisioned models, when there are (`make models`): features jobs need them.
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        cmd.arg("--models-dir").arg(root.join("var/models"));
        if let Some(lib) = ursa::features::onnx::find_library(&root.join("var/onnxruntime")) {
            cmd.arg("--onnxruntime-lib").arg(lib);
        }
        if command == "serve" {
            cmd.arg("--no-workers");
        } else {
            cmd.args(["--job-shards", "3"]);
        }
        let process = Process {
            child: cmd.spawn().unwrap(),
            http: format!("http://127.0.0.1:{http_port}"),
        };
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            if let Ok(r) = reqwest::get(format!("{}/readyz", process.http)).await
                && r.status().is_success()
            {
                return process;
            }
            assert!(Instant::now() < deadline, "{command} is ready within 60 s");
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }
}

/// Uploads `pictures` (name, bytes) as a new image set through `http`; returns the set.
async fn upload(http: &str, pictures: impl Iterator<Item = (String, Vec<u8>)>) -> Value {
    let form = pictures.fold(reqwest::multipart::Form::new(), |form, (name, bytes)| {
        form.part(
            "image",
            reqwest::multipart::Part::bytes(bytes).file_name(name),
        )
    });
    common::post_form(&format!("{http}/v1/image-sets"), form).await
}

/// The events of job `id`, as the API shows them (JSON lines of its SSE stream, read once).
async fn events(http: &str, id: &str) -> Vec<Value> {
    let text = reqwest::get(format!("{http}/v1/jobs/{id}/events"))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    text.lines()
        .filter_map(|l| l.strip_prefix("data:"))
        .filter_map(|d| serde_json::from_str(d.trim()).ok())
        .collect()
}

/// Monte Carlo problems of the sharded view-score job (pieces of 100,000).
const VIEW_PROBLEMS: u64 = 1_200_000;

/// Kills (SIGKILL) the worker holding job `id` once the job's piece `checkpoint` is stored;
/// the killed worker's owner name.
async fn kill_holder_mid_job(
    cluster: &Cluster,
    workers: &mut Vec<Process>,
    database_url: &str,
    id: &str,
    checkpoint: &str,
) -> String {
    let location = ursa::store::Location::parse(Some(database_url), cluster.dir.path()).unwrap();
    let store = ursa::store::open(&location).await.unwrap();
    // Who holds it, from the database (the API's event stream follows the job to its end).
    let deadline = Instant::now() + Duration::from_secs(120);
    let owner = loop {
        let claim = store
            .job_events(id, 0, 100)
            .await
            .unwrap()
            .into_iter()
            .find(|e| e.data["status"] == "running");
        if let Some(claim) = claim {
            break claim.data["worker"].as_str().unwrap().to_string();
        }
        assert!(Instant::now() < deadline, "job {id} is claimed");
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    // Some pieces done (by any worker) before the kill.
    while store
        .load_checkpoint(id, checkpoint)
        .await
        .unwrap()
        .is_none()
    {
        assert!(Instant::now() < deadline, "pieces of {id} are computed");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    // Owners are `ursa-PID-...`: the process to kill.
    let pid: u32 = owner.split('-').nth(1).unwrap().parse().unwrap();
    let victim = workers
        .iter()
        .position(|w| w.child.id() == pid)
        .expect("a worker holds the job");
    let mut killed = workers.remove(victim);
    killed.child.kill().unwrap(); // SIGKILL
    killed.child.wait().unwrap();
    store.close().await;
    owner
}

/// The checks of a sharded job `id` that finished after its first worker (`killed`) was
/// killed: the second claim says the first attempt was lost and is another worker's; its two
/// children were leased by the workers and finished without a result; its pieces were
/// computed by more than one worker process.
async fn check_children_and_pieces(
    database_url: &str,
    cluster: &Cluster,
    id: &str,
    killed: String,
) {
    let location = ursa::store::Location::parse(Some(database_url), cluster.dir.path()).unwrap();
    let store = ursa::store::open(&location).await.unwrap();
    let resumed = store
        .job_events(id, 0, 1000)
        .await
        .unwrap()
        .into_iter()
        .find(|e| e.data["previous_attempt"] == "lost")
        .expect("the second claim says the first attempt was lost");
    assert_ne!(resumed.data["worker"].as_str(), Some(killed.as_str()));
    let children = || async {
        store
            .list_jobs(
                &Default::default(),
                &ursa::model::PageRequest {
                    limit: 100,
                    after: None,
                },
            )
            .await
            .unwrap()
            .items
            .into_iter()
            .filter(|j| j.parent_id.as_deref() == Some(id))
            .collect::<Vec<ursa::model::Job>>()
    };
    // A child still running when the parent ends finds nothing left and finishes on its own.
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let children = children().await;
        assert_eq!(children.len(), 2, "{children:?}");
        if children
            .iter()
            .all(|c| c.status == ursa::model::RunStatus::Finished)
        {
            assert!(children.iter().all(|c| c.result.is_none()), "{children:?}");
            break;
        }
        assert!(
            Instant::now() < deadline,
            "the children finish: {children:?}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let out = std::process::Command::new("psql")
        .arg(database_url)
        .args(["-qAt", "-c"])
        .arg(format!(
            "SELECT count(DISTINCT split_part(owner, '/', 1)) FROM job_pieces WHERE job_id = '{id}'"
        ))
        .output()
        .unwrap();
    let processes: u32 = String::from_utf8_lossy(&out.stdout).trim().parse().unwrap();
    assert!(
        processes >= 2,
        "pieces of {id} computed by {processes} process(es)"
    );
    store.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn api_and_worker_replicas_share_postgres_and_s3_and_survive_a_killed_worker() {
    let dir = tempfile::tempdir().unwrap();
    let Some(database_url) = common::postgres_or_skip(dir.path()) else {
        return;
    };
    let Some(s3) = common::LocalS3::start().await else {
        return;
    };
    let bucket = s3.bucket("replicas").await;
    let cluster = Cluster {
        database_url: database_url.clone(),
        blob_url: format!("s3://{bucket}/ursa"),
        s3,
        dir,
    };
    let api = [cluster.spawn("serve").await, cluster.spawn("serve").await];
    let mut workers = Vec::new();
    for _ in 0..3 {
        workers.push(cluster.spawn("worker").await);
    }

    // Pictures uploaded through one replica are served by the other (blobs in the bucket).
    let (files, _) = common::objects(2, 3);
    let set = upload(
        &api[0].http,
        files.iter().map(|f| (f.file_name.clone(), f.bytes.clone())),
    )
    .await;
    let set_id = set["id"].as_str().expect("an image set").to_string();
    let images = common::get_json(&format!("{}/v1/image-sets/{set_id}", api[1].http)).await;
    let first = images["images"][0]["id"].as_str().unwrap().to_string();
    let bytes = reqwest::get(format!(
        "{}/v1/image-sets/{set_id}/images/{first}",
        api[1].http
    ))
    .await
    .unwrap();
    assert!(bytes.status().is_success());
    assert_eq!(bytes.bytes().await.unwrap().as_ref(), &files[0].bytes[..]);

    // Jobs queued through both replicas run on the workers, none on the API replicas.
    let mut ids = Vec::new();
    for i in 0..6 {
        let body = json!({
            "robot": "irb140",
            "task": {"kind": "positioning", "target_mm": [400, 100, 300]},
            "seed": i,
            "max_iterations": 20,
        });
        let job =
            common::post_json(&format!("{}/v1/trajectory-jobs", api[i % 2].http), &body).await;
        ids.push(job["id"].as_str().unwrap().to_string());
    }
    for id in &ids {
        common::job_reaches(&api[1].http, id, "finished").await;
    }
    let mut by_worker = std::collections::BTreeSet::new();
    for id in &ids {
        let evs = events(&api[0].http, id).await;
        let claims: Vec<&Value> = evs
            .iter()
            .filter(|e| e["data"]["status"] == "running")
            .collect();
        assert_eq!(claims.len(), 1, "claimed once: {evs:?}");
        let worker = claims[0]["data"]["worker"].as_str().unwrap().to_string();
        by_worker.insert(worker.split('/').next().unwrap().to_string());
    }
    assert!(!by_worker.is_empty());

    // A features job over 600 pictures, split across the workers in runs of 256: every
    // picture extracted once, the summary counting them all, two children without result.
    if common::provisioned_models().is_some() {
        let pictures = (0..600u32).map(|i| {
            let img = image::RgbImage::from_fn(32, 32, |x, y| {
                image::Rgb([
                    (x * 8) as u8,
                    (i % 256) as u8,
                    (y * 4 + (i / 256) * 100) as u8,
                ])
            });
            (format!("{i}.png"), common::png(img))
        });
        let many = upload(&api[1].http, pictures).await;
        let job = common::post_json(
            &format!("{}/v1/jobs", api[0].http),
            &json!({"kind": "features", "params": {"image_set_id": many["id"], "model": "efficientnet-lite0"}}),
        )
        .await;
        let id = job["id"].as_str().unwrap();
        let done = common::job_reaches(&api[0].http, id, "finished").await;
        let features = &done["result"]["features"];
        assert_eq!(
            (
                features["n_extracted"].as_u64(),
                features["n_cached"].as_u64()
            ),
            (Some(600), Some(0)),
            "{done}"
        );
        let children = common::get_json(&format!("{}/v1/jobs?kind=features", api[1].http)).await;
        let children: Vec<&Value> = children["jobs"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|j| j["parent_id"] == id)
            .collect();
        assert_eq!(children.len(), 2, "{children:?}");
        // A child still queued or running when the parent ends finds nothing left to do
        // and finishes on its own, without a result.
        for child in children {
            let child = child["id"].as_str().unwrap();
            let done = common::job_reaches(&api[1].http, child, "finished").await;
            assert!(done.get("result").is_none(), "{done}");
        }
    }

    // A view-score Monte Carlo split across the workers, queued through one API replica and
    // watched through the other; the parent's worker killed in the middle, a new worker
    // started: the scores equal one process's for the same seed.
    if common::provisioned_models().is_some() {
        let (form, _) = ursa::bench::scale_out::multi_view_form();
        let views = common::post_form(&format!("{}/v1/image-sets", api[0].http), form).await;
        let request = json!({"kind": "view-scores", "params": {
            "image_set_id": views["id"], "problems": VIEW_PROBLEMS, "seed": 5}});
        let job = common::post_json(&format!("{}/v1/jobs", api[0].http), &request).await;
        let id = job["id"].as_str().unwrap().to_string();
        let killed =
            kill_holder_mid_job(&cluster, &mut workers, &database_url, &id, "scores/1").await;
        workers.push(cluster.spawn("worker").await);
        let done = common::job_reaches(&api[1].http, &id, "finished").await;
        assert_eq!(done["attempts"], 2, "the parent was resumed once: {done}");
        check_children_and_pieces(&database_url, &cluster, &id, killed).await;

        // The same job in one process (SQLite, not sharded), the same pictures and seed.
        let alone = tempfile::tempdir().unwrap();
        let mut config = common::serve_config(alone.path());
        config.database_url = None;
        config.blob_url = None;
        let single = common::start_server(&config).await;
        let (form, _) = ursa::bench::scale_out::multi_view_form();
        let set = common::post_form(&format!("{}/v1/image-sets", single.http), form).await;
        let mut request = request.clone();
        request["params"]["image_set_id"] = set["id"].clone();
        let job = common::post_json(&format!("{}/v1/jobs", single.http), &request).await;
        let reference =
            common::job_reaches(&single.http, job["id"].as_str().unwrap(), "finished").await;
        single.shutdown().await;
        let scores = |job: &Value| -> Vec<(Value, Value, Value)> {
            job["result"]["pictures"]
                .as_array()
                .unwrap()
                .iter()
                .map(|p| {
                    (
                        p["individual"].clone(),
                        p["global"].clone(),
                        p["problems"].clone(),
                    )
                })
                .collect()
        };
        assert_eq!(scores(&done).len(), 288);
        assert_eq!(
            scores(&done),
            scores(&reference),
            "sharded and single-process scores agree"
        );
        assert_eq!(done["result"]["problems"], VIEW_PROBLEMS);
    }

    // A sweep split across the three workers (`--job-shards 3`: the parent and two child
    // jobs), long enough to kill the parent's worker in the middle of it.
    let body = json!({
        "request": {"robot": "irb140", "task": {"kind": "positioning", "target_mm": [400, 100, 300]}, "seed": 11},
        "grid": {"sigma_ini": [1, 2, 3, 5, 10], "v": [0.02, 0.05, 0.1, 0.2], "epsilon_ini": [1000], "alpha": [1e-7], "seeds": 100}
    });
    let sweep = common::post_json(&format!("{}/v1/trajectory-sweeps", api[0].http), &body).await;
    let sweep_id = sweep["id"].as_str().unwrap().to_string();
    let killed =
        kill_holder_mid_job(&cluster, &mut workers, &database_url, &sweep_id, "sweep/1").await;
    let done = common::job_reaches(&api[1].http, &sweep_id, "finished").await;
    assert_eq!(done["attempts"], 2, "the parent was resumed once: {done}");
    check_children_and_pieces(&database_url, &cluster, &sweep_id, killed).await;

    // The same sweep in one process (SQLite, not sharded) gives the same rows: each cell
    // computed once, whoever computed it, none lost to the killed worker, none counted twice.
    let view = common::get_json(&format!("{}/v1/trajectory-sweeps/{sweep_id}", api[0].http)).await;
    let alone = tempfile::tempdir().unwrap();
    let mut config = common::serve_config(alone.path());
    config.database_url = None;
    config.blob_url = None;
    let single = common::start_server(&config).await;
    let reference =
        common::post_json(&format!("{}/v1/trajectory-sweeps", single.http), &body).await;
    let reference_id = reference["id"].as_str().unwrap();
    let deadline = Instant::now() + Duration::from_secs(120);
    let reference_view = loop {
        let v = common::get_json(&format!(
            "{}/v1/trajectory-sweeps/{reference_id}",
            single.http
        ))
        .await;
        if v["status"] == "finished" {
            break v;
        }
        assert!(
            Instant::now() < deadline,
            "the single-process sweep finishes"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    single.shutdown().await;
    let rows = view["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 20, "{view}");
    assert_eq!(
        view["rows"], reference_view["rows"],
        "sharded and single-process rows agree"
    );
    for row in rows {
        assert_eq!(row["seeds"], 100, "{row}");
    }
    // Nothing left queued or running: every job and child ended.
    let all = common::get_json(&format!("{}/v1/jobs?page_size=200", api[0].http)).await;
    let open: Vec<&Value> = all["jobs"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|j| j["status"] != "finished")
        .collect();
    assert!(open.is_empty(), "jobs not finished: {open:?}");
    drop(workers);
    drop(api);
    common::drop_postgres_database(&database_url);
}
