//! Helpers shared by the integration tests: a core over a fresh database in a temp dir.

#![allow(dead_code)]

use std::sync::Arc;

use ursa::features::ModelRegistry;
use ursa::features::onnx::{OnnxRuntime, find_library};
use ursa::service::{DatasetLimits, ImageLimits, Limits, UploadedImage, Ursa};
use ursa::store::blobs::DiskBlobStore;
use ursa::store::sqlite::SqliteStore;

pub struct TestCore {
    pub ursa: Ursa,
    pub store: Arc<SqliteStore>,
    pub _dir: tempfile::TempDir,
    /// Where the blob store keeps image bytes.
    pub blob_dir: std::path::PathBuf,
}

/// Set (to anything but `0`) by `.ci/run`: a test that needs `../shared` or the provisioned
/// models fails instead of skipping, so CI cannot pass by running nothing.
pub const REQUIRE_FIXTURES: &str = "URSA_REQUIRE_FIXTURES";

/// Says why a test does not run: a failure under [`REQUIRE_FIXTURES`], a skip otherwise.
pub fn skip(why: &str) {
    if std::env::var(REQUIRE_FIXTURES).is_ok_and(|v| v != "0") {
        panic!("{why}, and {REQUIRE_FIXTURES} is set: this test must run");
    }
    eprintln!("skipping: {why}");
}

/// Whether `program args` runs and succeeds: a tool a test needs is installed. When it is
/// not, says so ([`skip`]: a failure under [`REQUIRE_FIXTURES`]) with `why`.
pub fn tool(program: &str, args: &[&str], why: &str) -> bool {
    let found = std::process::Command::new(program)
        .args(args)
        .output()
        .is_ok_and(|o| o.status.success());
    if !found {
        skip(why);
    }
    found
}

/// POSTs `body` as JSON to `url`; the answer must be a success, and is returned.
pub async fn post_json(url: &str, body: &serde_json::Value) -> serde_json::Value {
    let r = reqwest::Client::new()
        .post(url)
        .json(body)
        .send()
        .await
        .unwrap();
    let status = r.status();
    let v: serde_json::Value = r.json().await.unwrap();
    assert!(status.is_success(), "{url}: {status} {v}");
    v
}

/// Waits (at most 60 s) until the job `id` of the server at `http` has `status`, and
/// returns it; another final status fails the test.
pub async fn job_reaches(http: &str, id: &str, status: &str) -> serde_json::Value {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    loop {
        let job: serde_json::Value = reqwest::get(format!("{http}/v1/jobs/{id}"))
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        let now = job["status"].as_str().unwrap_or("");
        if now == status {
            return job;
        }
        assert!(
            !["finished", "failed", "cancelled"].contains(&now),
            "job {id} ended {now}, not {status}: {}",
            job["error"]
        );
        assert!(
            std::time::Instant::now() < deadline,
            "job {id} is still {now}, not {status}"
        );
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    }
}

/// The models provisioned by `make models` in the repository's `var/`, or None (and a
/// message, or a failure under [`REQUIRE_FIXTURES`]) when they are not there.
pub fn provisioned_models() -> Option<Arc<ModelRegistry>> {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let Some(lib) = find_library(&root.join("var/onnxruntime")) else {
        skip("ONNX Runtime is not provisioned in var/onnxruntime (make models)");
        return None;
    };
    let runtime = OnnxRuntime::load(&lib).expect("the provisioned ONNX Runtime loads");
    let registry = ModelRegistry::open(&root.join("var/models"), Ok(runtime), 2);
    if registry.info("efficientnet-lite0").is_err() {
        skip("models are not provisioned in var/models (make models)");
        return None;
    }
    Some(Arc::new(registry))
}

pub async fn core() -> TestCore {
    let dir = tempfile::tempdir().unwrap();
    let store = Arc::new(
        SqliteStore::open(&dir.path().join("ursa.db"))
            .await
            .unwrap(),
    );
    let blobs = Arc::new(DiskBlobStore::new(dir.path().join("blobs")));
    let limits = Limits {
        dataset: DatasetLimits {
            max_values: 1_000_000,
        },
        image: ImageLimits {
            max_bytes: 1 << 20,
            max_pixels: 4_000_000,
            max_upload_bytes: 64 << 20,
            max_decoded_bytes: 64 << 20,
        },
        max_concurrent_jobs: 2,
        budget: ursa::service::Budget {
            max_request_memory: 256 << 20,
            request_deadline: std::time::Duration::from_secs(30),
            refusal_delay: std::time::Duration::ZERO,
        },
        drive: Default::default(),
    };
    let ursa = Ursa::new(store.clone(), blobs, limits);
    TestCore {
        blob_dir: dir.path().join("blobs"),
        ursa,
        store,
        _dir: dir,
    }
}

/// A queued job of `kind` with `params`, as the store takes it.
pub fn queued_job(id: &str, kind: &str, params: serde_json::Value) -> ursa::model::Job {
    ursa::model::Job {
        id: id.into(),
        kind: ursa::model::JobKind::parse(kind).expect("a job kind"),
        status: ursa::model::RunStatus::Queued,
        params,
        result: None,
        error: None,
        progress: 0.0,
        message: String::new(),
        cancel_requested: false,
        attempts: 0,
        created_at: ursa::model::now_rfc3339(),
        started_at: None,
        finished_at: None,
        request_id: None,
    }
}

/// The settings of `ursa serve` with their defaults, on free loopback ports, over `dir`, with
/// the models provisioned by `make models` when they are there.
pub fn serve_config(dir: &std::path::Path) -> ursa::server::ServeConfig {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut c = ursa::server::ServeConfig::defaults();
    c.http_addr = "127.0.0.1:0".parse().unwrap();
    c.grpc_addr = "127.0.0.1:0".parse().unwrap();
    c.data_dir = dir.to_path_buf();
    c.max_body_bytes = 1 << 24;
    c.max_dataset_values = 1_000_000;
    c.max_image_bytes = 1 << 22;
    c.max_image_pixels = 1 << 22;
    c.models_dir = Some(root.join("var/models"));
    c.onnxruntime_lib = ursa::features::onnx::find_library(&root.join("var/onnxruntime"));
    c.inference_threads = Some(2);
    c
}

/// Path of a file under ../shared/datasets, or None (and a message) when it is absent.
pub fn shared_dataset(rel: &str) -> Option<std::path::PathBuf> {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/datasets")
        .join(rel);
    if p.exists() {
        Some(p)
    } else {
        skip(&format!(
            "{} is absent (the shared datasets are not on this machine)",
            p.display()
        ));
        None
    }
}

pub fn png(img: image::RgbImage) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

/// Three kinds of object on a grey table, each drawn at a random place, size and rotation:
/// red discs, green bars, blue rings. Returns the pictures and their labels.
pub fn objects(per_kind: usize, seed: u64) -> (Vec<UploadedImage>, Vec<String>) {
    use rand::{Rng, SeedableRng};
    use std::f32::consts::PI;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut files = Vec::new();
    let mut labels = Vec::new();
    for kind in ["disc", "bar", "ring"] {
        for i in 0..per_kind {
            let (cx, cy) = (
                rng.random_range(40.0..88.0f32),
                rng.random_range(40.0..88.0f32),
            );
            let r = rng.random_range(18.0..30.0f32);
            let angle = rng.random_range(0.0..PI);
            let img = image::RgbImage::from_fn(128, 128, |x, y| {
                let (dx, dy) = (x as f32 - cx, y as f32 - cy);
                let d = (dx * dx + dy * dy).sqrt();
                let along = dx * angle.cos() + dy * angle.sin();
                let across = -dx * angle.sin() + dy * angle.cos();
                let inside = match kind {
                    "disc" => d < r,
                    "bar" => along.abs() < r * 1.5 && across.abs() < r * 0.35,
                    _ => d < r && d > r * 0.6,
                };
                match (inside, kind) {
                    (true, "disc") => image::Rgb([210, 30, 30]),
                    (true, "bar") => image::Rgb([30, 170, 40]),
                    (true, _) => image::Rgb([40, 60, 200]),
                    (false, _) => image::Rgb([120, 120, 120]),
                }
            });
            files.push(UploadedImage {
                file_name: format!("{kind}-{i}.png"),
                bytes: png(img),
            });
            labels.push(kind.to_string());
        }
    }
    (files, labels)
}

/// A server started by a test on free loopback ports; `shutdown` stops it as SIGTERM would.
pub struct Running {
    pub http: String,
    pub grpc: String,
    /// The data directory, when the server owns a temporary one.
    pub dir: Option<tempfile::TempDir>,
    stop: tokio::sync::oneshot::Sender<()>,
    handle: tokio::task::JoinHandle<anyhow::Result<()>>,
}

/// Binds and runs `ursa serve` with `config` in this test's runtime.
pub async fn start_server(config: &ursa::server::ServeConfig) -> Running {
    let server = ursa::server::Server::bind(config).await.unwrap();
    let http = format!("http://{}", server.http.local_addr().unwrap());
    let grpc = format!("http://{}", server.grpc.local_addr().unwrap());
    let (stop, rx) = tokio::sync::oneshot::channel::<()>();
    let handle = tokio::spawn(server.run(async move {
        let _ = rx.await;
    }));
    Running {
        http,
        grpc,
        dir: None,
        stop,
        handle,
    }
}

impl Running {
    /// Stops the server (graceful shutdown) and returns how long that took.
    pub async fn shutdown(self) -> std::time::Duration {
        let t = std::time::Instant::now();
        self.stop.send(()).unwrap();
        tokio::time::timeout(std::time::Duration::from_secs(30), self.handle)
            .await
            .expect("the server stops within 30 s")
            .unwrap()
            .unwrap();
        t.elapsed()
    }

    /// `host:port` of the HTTP listener.
    pub fn addr(&self) -> String {
        self.http.trim_start_matches("http://").to_string()
    }

    /// The data directory of a server that owns a temporary one.
    pub fn data_dir(&self) -> &std::path::Path {
        self.dir.as_ref().expect("a temporary data dir").path()
    }
}
