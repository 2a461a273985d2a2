//! Helpers shared by the integration tests: a core over a fresh database in a temp dir.

#![allow(dead_code)]

use std::sync::Arc;

use ursa::features::ModelRegistry;
use ursa::features::onnx::{OnnxRuntime, find_library};
use ursa::service::{DatasetLimits, ImageLimits, Limits, UploadedImage, Ursa};
use ursa::store::Store;

pub struct TestCore {
    pub ursa: Ursa,
    pub store: Arc<dyn Store>,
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

/// GETs `url` and reads its answer as JSON.
pub async fn get_json(url: &str) -> serde_json::Value {
    reqwest::get(url).await.unwrap().json().await.unwrap()
}

/// POSTs `body` as JSON to `url`; the answer must be a success, and is returned.
pub async fn post_json(url: &str, body: &serde_json::Value) -> serde_json::Value {
    success(url, reqwest::Client::new().post(url).json(body)).await
}

/// Posts a multipart form to `url`; its JSON answer, which must be a success.
pub async fn post_form(url: &str, form: reqwest::multipart::Form) -> serde_json::Value {
    success(url, reqwest::Client::new().post(url).multipart(form)).await
}

/// Sends `request` (to `url`); its JSON answer, which must be a success.
async fn success(url: &str, request: reqwest::RequestBuilder) -> serde_json::Value {
    let r = request.send().await.unwrap();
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

/// Which store the integration tests run on: SQLite in the test's data dir (the default), or
/// a fresh PostgreSQL database per data dir when `URSA_TEST_STORE=postgres` (the second pass
/// of the test command, `scripts/test-replicated.sh`).
pub fn test_database_url(dir: &std::path::Path) -> Option<String> {
    if std::env::var("URSA_TEST_STORE").as_deref() != Ok("postgres") {
        return None;
    }
    Some(postgres_database(dir).expect("URSA_TEST_STORE=postgres needs a PostgreSQL server"))
}

/// Where the integration tests keep picture bytes: the data dir (default), or a prefix of the
/// bucket `URSA_TEST_BLOB_URL` names (`s3://ursa-test`, on a local S3 server), one per data
/// dir.
pub fn test_blob_url(dir: &std::path::Path) -> Option<String> {
    let base = std::env::var("URSA_TEST_BLOB_URL").ok()?;
    let key = ursa::store::blobs::sha256_hex(dir.to_string_lossy().as_bytes());
    Some(format!("{}/{}", base.trim_end_matches('/'), &key[..20]))
}

/// The PostgreSQL server of the tests: `URSA_TEST_POSTGRES`, or the machine's service.
pub fn postgres_admin_url() -> String {
    std::env::var("URSA_TEST_POSTGRES")
        .unwrap_or_else(|_| "postgres://postgres@127.0.0.1:5432/postgres".into())
}

/// The URL of an empty PostgreSQL database for the data dir `dir` (the same database each
/// time for one dir, as a restarted server reopens its file), created with `psql`; None
/// when no server answers.
pub fn postgres_database(dir: &std::path::Path) -> Option<String> {
    let admin = postgres_admin_url();
    let key = ursa::store::blobs::sha256_hex(dir.to_string_lossy().as_bytes());
    let name = format!("ursa_t_{}", &key[..20]);
    let created = std::process::Command::new("psql")
        .arg(&admin)
        .args(["-qAt", "-v", "ON_ERROR_STOP=1", "-c"])
        .arg(format!(
            "SELECT 1 FROM pg_database WHERE datname = '{name}'"
        ))
        .output()
        .ok()
        .filter(|o| o.status.success())?;
    if String::from_utf8_lossy(&created.stdout).trim() != "1" {
        let made = std::process::Command::new("psql")
            .arg(&admin)
            .args(["-q", "-v", "ON_ERROR_STOP=1", "-c"])
            .arg(format!("CREATE DATABASE {name}"))
            .output()
            .ok()?;
        let err = String::from_utf8_lossy(&made.stderr);
        if !made.status.success() && !err.contains("already exists") {
            return None;
        }
    }
    let (base, _) = admin.rsplit_once('/')?;
    Some(format!("{base}/{name}"))
}

/// [`postgres_database`], or None after saying why (a skip, or a failure under
/// [`REQUIRE_FIXTURES`]) when no server answers.
pub fn postgres_or_skip(dir: &std::path::Path) -> Option<String> {
    let url = postgres_database(dir);
    if url.is_none() {
        skip(&format!(
            "no PostgreSQL server answers at {}",
            postgres_admin_url()
        ));
    }
    url
}

/// Drops the database of `url` (made by [`postgres_database`]), closing its connections.
pub fn drop_postgres_database(url: &str) {
    let Some((_, name)) = url.rsplit_once('/') else {
        return;
    };
    let _ = std::process::Command::new("psql")
        .arg(postgres_admin_url())
        .args(["-q", "-c"])
        .arg(format!("DROP DATABASE IF EXISTS {name} WITH (FORCE)"))
        .output();
}

/// The store a server with `config` uses, opened beside it (a second process, or the same
/// one after a restart).
pub async fn open_store(config: &ursa::server::ServeConfig) -> Arc<dyn Store> {
    let location =
        ursa::store::Location::parse(config.database_url.as_deref(), &config.data_dir).unwrap();
    ursa::store::open(&location).await.unwrap()
}

pub async fn core() -> TestCore {
    let dir = tempfile::tempdir().unwrap();
    let location =
        ursa::store::Location::parse(test_database_url(dir.path()).as_deref(), dir.path()).unwrap();
    let store = ursa::store::open(&location).await.unwrap();
    let blobs = ursa::store::blobs::open(test_blob_url(dir.path()).as_deref(), dir.path()).unwrap();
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
    let kind = ursa::model::JobKind::parse(kind).expect("a job kind");
    ursa::model::Job::queued(id.into(), kind, params, None, None)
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
    c.database_url = test_database_url(dir);
    c.blob_url = test_blob_url(dir);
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

/// A local S3-compatible server (`moto_server`, from PyPI's `moto[server]`) on a free
/// loopback port, stopped when dropped; None (a skip, or a failure under
/// [`REQUIRE_FIXTURES`]) when moto is not installed.
pub struct LocalS3 {
    pub endpoint: String,
    child: std::process::Child,
}

impl LocalS3 {
    pub async fn start() -> Option<LocalS3> {
        if !tool(
            "python3",
            &["-c", "import moto.server"],
            "moto[server] is not installed (make python-deps): no local S3",
        ) {
            return None;
        }
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let child = std::process::Command::new("python3")
            .args([
                "-m",
                "moto.server",
                "-H",
                "127.0.0.1",
                "-p",
                &port.to_string(),
            ])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .expect("moto_server starts");
        let s3 = LocalS3 {
            endpoint: format!("http://127.0.0.1:{port}"),
            child,
        };
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
        while reqwest::get(&s3.endpoint).await.is_err() {
            assert!(
                std::time::Instant::now() < deadline,
                "moto_server answers within 30 s"
            );
            tokio::time::sleep(std::time::Duration::from_millis(100)).await;
        }
        Some(s3)
    }

    /// Creates the bucket `name` and returns it.
    pub async fn bucket(&self, name: &str) -> String {
        let r = reqwest::Client::new()
            .put(format!("{}/{name}", self.endpoint))
            .send()
            .await
            .unwrap();
        assert!(r.status().is_success(), "bucket {name}: {}", r.status());
        name.to_string()
    }

    /// The `object_store` settings that point an S3 client here.
    pub fn settings(&self) -> Vec<(&'static str, &str)> {
        vec![
            ("aws_endpoint", self.endpoint.as_str()),
            ("aws_allow_http", "true"),
            ("aws_access_key_id", "test"),
            ("aws_secret_access_key", "test"),
            ("aws_region", "us-east-1"),
        ]
    }
}

impl Drop for LocalS3 {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
