//! Running the service: configuration, the two listeners, and graceful shutdown.
//!
//! HTTP and gRPC listen on two ports (simpler than multiplexing one port, which makes unknown
//! REST paths answer 200 with a gRPC status). On SIGINT/SIGTERM both stop accepting, in-flight
//! requests finish, then the database pools close: nothing is left half-written because every
//! store write is one transaction.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use tokio::net::TcpListener;
use tokio::sync::watch;

mod listeners;
mod tls;

use listeners::counted_connections;
pub use listeners::{ConnectionLimits, serve_http};

use crate::features::ModelRegistry;
use crate::features::onnx::{OnnxRuntime, find_library};
use crate::grpc::pb::clustering_service_server::ClusteringServiceServer;
use crate::grpc::pb::dataset_service_server::DatasetServiceServer;
use crate::grpc::pb::image_set_service_server::ImageSetServiceServer;
use crate::grpc::pb::job_service_server::JobServiceServer;
use crate::grpc::pb::localization_service_server::LocalizationServiceServer;
use crate::grpc::pb::model_service_server::ModelServiceServer;
use crate::grpc::pb::sorting_service_server::SortingServiceServer;
use crate::grpc::pb::trajectory_service_server::TrajectoryServiceServer;
use crate::grpc::pb::view_service_server::ViewServiceServer;
use crate::grpc::{self, GrpcApi};
use crate::service::auth::AuthPolicy;
use crate::service::{DatasetLimits, ImageLimits, Limits, Ursa};
use crate::store::{Location, Store};

/// Settings of `ursa serve`; each flag also reads an environment variable.
#[derive(Debug, Clone, clap::Args)]
pub struct ServeConfig {
    /// Address of the HTTP API.
    #[arg(long, env = "URSA_HTTP_ADDR", default_value = "127.0.0.1:8080")]
    pub http_addr: SocketAddr,
    /// Address of the gRPC API.
    #[arg(long, env = "URSA_GRPC_ADDR", default_value = "127.0.0.1:50051")]
    pub grpc_addr: SocketAddr,
    /// Directory of the SQLite database and the picture blobs (created if missing), unless
    /// `--database-url` and `--blob-url` put them elsewhere; also where the models are
    /// looked for by default.
    #[arg(long, env = "URSA_DATA_DIR", default_value = "./var")]
    pub data_dir: PathBuf,
    /// The database: `postgres://user:password@host/db` for replicas sharing one store, or
    /// `sqlite://PATH`; default: the SQLite file DATA_DIR/ursa.db.
    #[arg(long, env = "URSA_DATABASE_URL", hide_env_values = true)]
    pub database_url: Option<String>,
    /// Where picture bytes are kept: `s3://bucket/prefix` (credentials, region and endpoint
    /// from the AWS environment variables) or `file:///a/folder`; default: DATA_DIR/blobs.
    #[arg(long, env = "URSA_BLOB_URL")]
    pub blob_url: Option<String>,
    /// Workers a long job is split across: a features or view-scores job or a trajectory sweep claimed
    /// by this process queues N - 1 child jobs that any worker leases, and the pieces of its
    /// work go to whoever takes them first (the result is the same as with 1). Set it to the
    /// number of worker processes.
    #[arg(long, env = "URSA_JOB_SHARDS", default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=64))]
    pub job_shards: u16,
    /// Run no background jobs in this process (an API replica; `ursa worker` processes run
    /// them).
    #[arg(long, env = "URSA_NO_WORKERS")]
    pub no_workers: bool,
    /// A web origin (`https://dash.example:8443`) whose pages may call the HTTP API, or `*`
    /// for any; repeatable or comma-separated. None by default: then only pages served by
    /// ursa itself may write, and other pages' writes are refused.
    #[arg(long = "cors-origin", env = "URSA_CORS_ORIGINS", value_delimiter = ',')]
    pub cors_origins: Vec<String>,
    /// Largest accepted request body (HTTP) or message (gRPC), in bytes.
    #[arg(long, env = "URSA_MAX_BODY_BYTES", default_value_t = 64 * 1024 * 1024)]
    pub max_body_bytes: usize,
    /// Largest number of feature values (rows x columns) in one dataset.
    #[arg(long, env = "URSA_MAX_DATASET_VALUES", default_value_t = 20_000_000)]
    pub max_dataset_values: usize,
    /// Clusterings computed at the same time (each uses all cores); more requests queue.
    #[arg(long, env = "URSA_MAX_CONCURRENT_JOBS", default_value_t = 2)]
    pub max_concurrent_jobs: usize,
    /// Largest accepted image file, in bytes.
    #[arg(long, env = "URSA_MAX_IMAGE_BYTES", default_value_t = 32 * 1024 * 1024)]
    pub max_image_bytes: usize,
    /// Largest accepted image, in pixels (width x height, read from the header).
    #[arg(long, env = "URSA_MAX_IMAGE_PIXELS", default_value_t = 40_000_000)]
    pub max_image_pixels: u64,
    /// The model registry: one folder per model (config.json + model.onnx).
    /// Default: DATA_DIR/models.
    #[arg(long, env = "URSA_MODELS_DIR")]
    pub models_dir: Option<PathBuf>,
    /// The ONNX Runtime shared library (`libonnxruntime.so.1.x` from the `onnxruntime`
    /// wheel). Default: `ORT_DYLIB_PATH`, else the newest `libonnxruntime.so*` in
    /// DATA_DIR/onnxruntime. Without it the server runs, minus feature extraction.
    #[arg(long, env = "URSA_ONNXRUNTIME_LIB")]
    pub onnxruntime_lib: Option<PathBuf>,
    /// Background jobs run at once by this process (each may use every core).
    #[arg(long, env = "URSA_JOB_WORKERS", default_value_t = 1)]
    pub job_workers: usize,
    /// Lease of a claimed job, in seconds: how long after a crash another process resumes it.
    #[arg(long, env = "URSA_JOB_LEASE_SECS", default_value_t = 30)]
    pub job_lease_secs: u64,
    /// Peak memory of one request's computation, e.g. `6GB` or `512MiB` (default: a quarter
    /// of the machine's or container's memory). Larger requests are refused with 413 /
    /// RESOURCE_EXHAUSTED before anything is allocated.
    #[arg(long, env = "URSA_MAX_REQUEST_MEMORY", value_parser = parse_bytes)]
    pub max_request_memory: Option<u64>,
    /// Deadline of a synchronous request (a gRPC client's shorter deadline wins); work past
    /// it stops and answers 504 / DEADLINE_EXCEEDED. Background jobs have none.
    #[arg(long, env = "URSA_REQUEST_DEADLINE", default_value = "30s", value_parser = humantime::parse_duration)]
    pub request_deadline: std::time::Duration,
    /// How long a synchronous request refused for the budget (413 / RESOURCE_EXHAUSTED, 504
    /// / DEADLINE_EXCEEDED) waits before its answer, so that a client retrying over-budget
    /// work back to back cannot take the server's time from the others. 0 turns it off.
    #[arg(long, env = "URSA_REFUSAL_DELAY", default_value = "250ms", value_parser = humantime::parse_duration)]
    pub refusal_delay: std::time::Duration,
    /// Attempts of a background job; a job whose attempts all ended with the process dying
    /// (or losing its lease) ends `failed` instead of being claimed again.
    #[arg(long, env = "URSA_JOB_MAX_ATTEMPTS", default_value_t = 3)]
    pub job_max_attempts: u32,
    /// Drive sessions (real cells driving the learner) at once.
    #[arg(long, env = "URSA_MAX_DRIVE_SESSIONS", default_value_t = 64)]
    pub max_drive_sessions: usize,
    /// A Drive session ends when its cell does not answer within this time.
    #[arg(long, env = "URSA_DRIVE_IDLE_TIMEOUT", default_value = "60s", value_parser = humantime::parse_duration)]
    pub drive_idle_timeout: std::time::Duration,
    /// Open connections at once, on each of the two listeners; more are closed on arrival.
    #[arg(long, env = "URSA_MAX_CONNECTIONS", default_value_t = 1024)]
    pub max_connections: usize,
    /// How long a client may take to send a request's headers, and to send each part of
    /// its body; slower connections are closed.
    #[arg(long, env = "URSA_CLIENT_TIMEOUT", default_value = "10s", value_parser = humantime::parse_duration)]
    pub client_timeout: std::time::Duration,
    /// Threads of one inference call (default: every core).
    #[arg(long, env = "URSA_INFERENCE_THREADS")]
    pub inference_threads: Option<usize>,
    /// Serve without authentication even off loopback. Without it, ursa with no token
    /// serves only when both listeners are on loopback, and refuses to start otherwise.
    #[arg(long, env = "URSA_INSECURE_NO_AUTH")]
    pub insecure_no_auth: bool,
    /// A PEM certificate chain: both listeners speak TLS with it (with `--tls-key`).
    #[arg(long, env = "URSA_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// The PEM private key of `--tls-cert`.
    #[arg(long, env = "URSA_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
}

impl ServeConfig {
    /// Every setting at its default (environment variables included), as `ursa serve` with
    /// no flags would have them.
    pub fn defaults() -> ServeConfig {
        #[derive(clap::Parser)]
        struct Args {
            #[command(flatten)]
            serve: ServeConfig,
        }
        <Args as clap::Parser>::parse_from(["ursa"]).serve
    }

    /// Both listeners' TLS, when `--tls-cert` and `--tls-key` are given.
    fn tls(&self) -> anyhow::Result<Option<tls::Tls>> {
        match (&self.tls_cert, &self.tls_key) {
            (Some(cert), Some(key)) => Ok(Some(tls::Tls::load(cert, key)?)),
            (None, None) => Ok(None),
            _ => anyhow::bail!("--tls-cert and --tls-key go together"),
        }
    }

    fn connection_limits(&self) -> ConnectionLimits {
        ConnectionLimits {
            max_connections: self.max_connections,
            client_timeout: self.client_timeout,
        }
    }

    /// How this process's job workers behave (none with `--no-workers`).
    pub fn worker_config(&self) -> crate::worker::WorkerConfig {
        crate::worker::WorkerConfig {
            workers: if self.no_workers {
                0
            } else {
                self.job_workers.max(1)
            },
            lease: std::time::Duration::from_secs(self.job_lease_secs.max(1)),
            max_attempts: self.job_max_attempts.max(1),
            shards: usize::from(self.job_shards),
            ..Default::default()
        }
    }

    /// The ONNX Runtime library to load, by the precedence documented on the flag.
    pub fn onnxruntime_library(&self) -> Option<PathBuf> {
        self.onnxruntime_lib
            .clone()
            .or_else(|| std::env::var_os("ORT_DYLIB_PATH").map(PathBuf::from))
            .or_else(|| find_library(&self.data_dir.join("onnxruntime")))
    }

    /// Loads ONNX Runtime and reads the model registry (see [`open_model_registry`]).
    pub fn model_registry(&self) -> ModelRegistry {
        let dir = self
            .models_dir
            .clone()
            .unwrap_or_else(|| self.data_dir.join("models"));
        open_model_registry(
            &dir,
            self.onnxruntime_library(),
            &self.data_dir.join("onnxruntime"),
            self.inference_threads,
        )
    }
}

/// Loads ONNX Runtime from `library` and reads the models of `dir`. A missing runtime is
/// logged loudly (naming `default_lib_dir`, where `make models` puts it) and leaves the
/// registry listing its models as unavailable; everything else keeps working.
pub fn open_model_registry(
    dir: &std::path::Path,
    library: Option<PathBuf>,
    default_lib_dir: &std::path::Path,
    threads: Option<usize>,
) -> ModelRegistry {
    let runtime = match library {
        None => Err(format!(
            "no ONNX Runtime library: pass --onnxruntime-lib (or URSA_ONNXRUNTIME_LIB), or run \
             `make models` to put the onnxruntime wheel's library in {}",
            default_lib_dir.display()
        )),
        Some(path) => OnnxRuntime::load(&path),
    };
    match &runtime {
        Ok(rt) => tracing::info!(library = %rt.library.display(), "ONNX Runtime loaded"),
        Err(e) => {
            tracing::warn!("feature extraction disabled: {e}; numeric clustering is unaffected")
        }
    }
    let threads =
        threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let registry = ModelRegistry::open(dir, runtime, threads);
    for m in registry.list() {
        match &m.error {
            None => tracing::info!(model = %m.name, status = %m.status, "model registered"),
            Some(e) => tracing::warn!(model = %m.name, error = %e, "model folder is invalid"),
        }
    }
    if registry.list().is_empty() {
        tracing::warn!(dir = %dir.display(), "model registry is empty (run `make models`)");
    }
    registry
}

/// Bound listeners and the opened core, ready to serve.
pub struct Server {
    pub http: TcpListener,
    pub grpc: TcpListener,
    pub ursa: Ursa,
    pub store: Arc<dyn Store>,
    pub max_body_bytes: usize,
    pub origins: crate::http::origin::Origins,
    pub workers: crate::worker::WorkerConfig,
    pub connections: ConnectionLimits,
    /// Both listeners' TLS, when configured.
    pub tls: Option<tls::Tls>,
}

impl Server {
    /// Creates the data directory, opens and migrates the database, binds both addresses.
    pub async fn bind(config: &ServeConfig) -> anyhow::Result<Server> {
        // The metrics recorder, before anything is counted.
        crate::telemetry::handle();
        let origins = crate::http::origin::Origins::parse(&config.cors_origins)
            .map_err(anyhow::Error::msg)?;
        let tls = config.tls()?;
        let (ursa, store) = open_core(config, true).await?;
        let http = TcpListener::bind(config.http_addr)
            .await
            .with_context(|| format!("cannot bind HTTP {}", config.http_addr))?;
        let grpc = TcpListener::bind(config.grpc_addr)
            .await
            .with_context(|| format!("cannot bind gRPC {}", config.grpc_addr))?;
        Ok(Server {
            http,
            grpc,
            ursa,
            store,
            max_body_bytes: config.max_body_bytes,
            origins,
            workers: config.worker_config(),
            connections: config.connection_limits(),
            tls,
        })
    }

    /// Serves until `shutdown` resolves, then drains requests and closes the store.
    pub async fn run(
        self,
        shutdown: impl std::future::Future<Output = ()> + Send + 'static,
    ) -> anyhow::Result<()> {
        let (stop_tx, stop_rx) = watch::channel(false);
        let stopped = |mut rx: watch::Receiver<bool>| async move {
            let _ = rx.wait_for(|&s| s).await;
        };
        tracing::info!(http = %self.http.local_addr()?, grpc = %self.grpc.local_addr()?, tls = self.tls.is_some(), "ursa listening");

        let app = crate::http::router_with(
            self.ursa.clone(),
            &crate::http::HttpOptions {
                max_body_bytes: self.max_body_bytes,
                origins: self.origins.clone(),
                secure_cookies: self.tls.is_some(),
            },
        )
        .layer(tower_http::timeout::RequestBodyTimeoutLayer::new(
            self.connections.client_timeout,
        ));
        let http = serve_http(
            self.http,
            app,
            stop_rx.clone(),
            self.connections,
            self.tls.as_ref().map(tls::Tls::acceptor),
        );

        let (health_reporter, health) = tonic_health::server::health_reporter();
        health_reporter
            .set_serving::<DatasetServiceServer<GrpcApi>>()
            .await;
        health_reporter
            .set_serving::<ClusteringServiceServer<GrpcApi>>()
            .await;
        health_reporter
            .set_serving::<ImageSetServiceServer<GrpcApi>>()
            .await;
        health_reporter
            .set_serving::<ModelServiceServer<GrpcApi>>()
            .await;
        health_reporter
            .set_serving::<JobServiceServer<GrpcApi>>()
            .await;
        health_reporter
            .set_serving::<SortingServiceServer<GrpcApi>>()
            .await;
        health_reporter
            .set_serving::<TrajectoryServiceServer<GrpcApi>>()
            .await;
        health_reporter
            .set_serving::<ViewServiceServer<GrpcApi>>()
            .await;
        health_reporter
            .set_serving::<LocalizationServiceServer<GrpcApi>>()
            .await;
        // Both reflection protocols: grpcurl speaks v1, Python's grpcio-reflection v1alpha.
        let reflection_builder = || {
            tonic_reflection::server::Builder::configure()
                .register_encoded_file_descriptor_set(grpc::pb::FILE_DESCRIPTOR_SET)
                .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        };
        let reflection = reflection_builder().build_v1()?;
        let reflection_v1alpha = reflection_builder().build_v1alpha()?;
        let grpc::Services {
            datasets,
            clusterings,
            image_sets,
            models,
            jobs,
            sorting,
            trajectories,
            views,
            localization,
        } = grpc::services(self.ursa.clone(), self.max_body_bytes);
        let mut builder = tonic::transport::Server::builder();
        if let Some(tls) = &self.tls {
            builder = builder.tls_config(tls.grpc())?;
        }
        let grpc = builder
            // Dead peers and idle connections are found by pings, not kept forever.
            .http2_keepalive_interval(Some(Duration::from_secs(30)))
            .http2_keepalive_timeout(Some(self.connections.client_timeout))
            .tcp_keepalive(Some(Duration::from_secs(60)))
            .max_concurrent_streams(Some(256))
            // Outermost first: every call is counted and logged under its request id, with
            // the status clients get.
            .layer(grpc::observe::ObserveLayer)
            .layer(tower::util::MapResponseLayer::new(
                grpc::too_large_is_resource_exhausted,
            ))
            .layer(grpc::auth::AuthLayer {
                ursa: self.ursa.clone(),
            })
            .add_service(health)
            .add_service(reflection)
            .add_service(reflection_v1alpha)
            .add_service(datasets)
            .add_service(clusterings)
            .add_service(image_sets)
            .add_service(models)
            .add_service(jobs)
            .add_service(sorting)
            .add_service(trajectories)
            .add_service(views)
            .add_service(localization)
            .serve_with_incoming_shutdown(
                // No Nagle delay: a Drive session is a ping-pong of small messages, one
                // round trip per robot command (40 ms each with Nagle and delayed ACKs).
                counted_connections(
                    self.grpc,
                    self.connections.max_connections,
                    self.connections.client_timeout,
                ),
                stopped(stop_rx.clone()),
            );

        let workers =
            crate::worker::spawn_workers(self.ursa.clone(), self.workers, stop_rx.clone());
        let stopping = self.ursa.clone();
        tokio::spawn(async move {
            shutdown.await;
            tracing::info!("shutting down: finishing in-flight requests");
            stopping.begin_shutdown();
            let _ = stop_tx.send(true);
        });
        let ((), g) = tokio::join!(http, grpc);
        // Workers hand their running jobs back to the queue before the store closes.
        for w in workers {
            let _ = w.await;
        }
        g.context("gRPC server failed")?;
        self.store.close().await;
        tracing::info!("ursa stopped");
        Ok(())
    }
}

/// Opens the store and the blobs, loads the models and builds the core with the configured
/// limits; with `serving`, also decides when requests need a token.
async fn open_core(config: &ServeConfig, serving: bool) -> anyhow::Result<(Ursa, Arc<dyn Store>)> {
    std::fs::create_dir_all(&config.data_dir)
        .with_context(|| format!("cannot create data dir {}", config.data_dir.display()))?;
    let location = Location::parse(config.database_url.as_deref(), &config.data_dir)
        .map_err(anyhow::Error::msg)?;
    let store = crate::store::open(&location)
        .await
        .with_context(|| format!("cannot open the database {}", location.display()))?;
    let blobs = crate::store::blobs::open(config.blob_url.as_deref(), &config.data_dir)
        .map_err(anyhow::Error::msg)?;
    let max_request_memory = config
        .max_request_memory
        .unwrap_or_else(crate::service::budget::default_request_memory);
    let limits = Limits {
        dataset: DatasetLimits {
            max_values: config.max_dataset_values,
        },
        image: ImageLimits {
            max_bytes: config.max_image_bytes,
            max_pixels: config.max_image_pixels,
            max_upload_bytes: config.max_body_bytes,
            max_decoded_bytes: max_request_memory / rayon::current_num_threads().max(1) as u64,
        },
        max_concurrent_jobs: config.max_concurrent_jobs,
        drive: crate::service::cell::DriveLimits {
            max_sessions: config.max_drive_sessions.max(1),
            idle: config.drive_idle_timeout,
        },
        budget: crate::service::Budget {
            max_request_memory,
            request_deadline: config.request_deadline,
            refusal_delay: config.refusal_delay,
        },
    };
    let models = Arc::new(config.model_registry());
    let mut ursa = Ursa::new(store.clone(), blobs, limits).with_models(models);
    if serving {
        ursa = ursa.with_auth(auth_policy(config, store.has_tokens().await?)?);
    }
    tracing::info!(
        database = %location.display(),
        blobs = config.blob_url.as_deref().unwrap_or("data dir"),
        "store ready"
    );
    Ok((ursa, store))
}

/// `ursa worker`: runs background jobs from the shared store and nothing else, with one
/// HTTP listener (`--http-addr`) for `/healthz`, `/readyz` and `/metrics`. Stops on
/// `shutdown`, giving its running jobs back to the queue.
pub async fn run_worker(
    config: &ServeConfig,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    crate::telemetry::handle();
    let tls = config.tls()?;
    let (ursa, store) = open_core(config, false).await?;
    let http = TcpListener::bind(config.http_addr)
        .await
        .with_context(|| format!("cannot bind HTTP {}", config.http_addr))?;
    let mut workers = config.worker_config();
    workers.workers = config.job_workers.max(1);
    tracing::info!(health = %http.local_addr()?, workers = workers.workers, "ursa worker running");
    let (stop_tx, stop_rx) = watch::channel(false);
    let health = serve_http(
        http,
        crate::http::health_router(ursa.clone()),
        stop_rx.clone(),
        config.connection_limits(),
        tls.as_ref().map(tls::Tls::acceptor),
    );
    let handles = crate::worker::spawn_workers(ursa.clone(), workers, stop_rx);
    tokio::spawn(async move {
        shutdown.await;
        tracing::info!("worker shutting down: handing running jobs back");
        ursa.begin_shutdown();
        let _ = stop_tx.send(true);
    });
    health.await;
    for w in handles {
        let _ = w.await;
    }
    store.close().await;
    tracing::info!("ursa worker stopped");
    Ok(())
}

/// When requests need a token, from the listeners' addresses and whether tokens exist:
/// secure by default, so listeners off loopback with no token refuse to start (in one
/// line saying what to do) unless `--insecure-no-auth` says otherwise.
pub fn auth_policy(config: &ServeConfig, has_tokens: bool) -> anyhow::Result<AuthPolicy> {
    let loopback = config.http_addr.ip().is_loopback() && config.grpc_addr.ip().is_loopback();
    if config.insecure_no_auth {
        tracing::warn!(
            "--insecure-no-auth: anyone who reaches the listeners may read, write and delete everything"
        );
        return Ok(AuthPolicy::Off);
    }
    if loopback {
        if !has_tokens {
            tracing::info!("no API token: serving without authentication on loopback only");
        }
        return Ok(AuthPolicy::WhenTokensExist);
    }
    if !has_tokens {
        anyhow::bail!(
            "refusing to serve {} / {} off loopback without authentication: create a token \
             (`ursa tokens create --scope admin --name me --data-dir {}`) or pass --insecure-no-auth",
            config.http_addr,
            config.grpc_addr,
            config.data_dir.display()
        );
    }
    Ok(AuthPolicy::Always)
}

/// Parses a byte count: a number with an optional unit (`B`, `KB`, `MB`, `GB`, `TB` in
/// powers of 1000, `KiB`, `MiB`, `GiB`, `TiB` in powers of 1024).
pub fn parse_bytes(text: &str) -> Result<u64, String> {
    let t = text.trim();
    let split = t
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(t.len());
    let (number, unit) = t.split_at(split);
    let number: f64 = number
        .parse()
        .map_err(|_| format!("'{text}' is not a byte count such as 6GB or 512MiB"))?;
    let factor: f64 = match unit.trim().to_ascii_lowercase().as_str() {
        "" | "b" => 1.0,
        "kb" => 1e3,
        "mb" => 1e6,
        "gb" => 1e9,
        "tb" => 1e12,
        "kib" => 1024.0,
        "mib" => 1024.0 * 1024.0,
        "gib" => 1024.0 * 1024.0 * 1024.0,
        "tib" => 1024.0 * 1024.0 * 1024.0 * 1024.0,
        other => return Err(format!("unknown unit '{other}' in '{text}'")),
    };
    let bytes = number * factor;
    if (1.0..1.8e19).contains(&bytes) {
        Ok(bytes as u64)
    } else {
        Err(format!("'{text}' is out of range"))
    }
}

/// Resolves on SIGINT (Ctrl-C) or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! { _ = ctrl_c => {}, _ = term => {} }
}
