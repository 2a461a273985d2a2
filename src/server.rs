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
use tokio_stream::StreamExt;
use tokio_stream::wrappers::TcpListenerStream;

use crate::features::ModelRegistry;
use crate::features::onnx::{OnnxRuntime, find_library};
use crate::grpc::pb::clustering_service_server::ClusteringServiceServer;
use crate::grpc::pb::dataset_service_server::DatasetServiceServer;
use crate::grpc::pb::image_set_service_server::ImageSetServiceServer;
use crate::grpc::pb::job_service_server::JobServiceServer;
use crate::grpc::pb::model_service_server::ModelServiceServer;
use crate::grpc::pb::sorting_service_server::SortingServiceServer;
use crate::grpc::pb::trajectory_service_server::TrajectoryServiceServer;
use crate::grpc::pb::view_service_server::ViewServiceServer;
use crate::grpc::{self, GrpcApi};
use crate::service::{DatasetLimits, ImageLimits, Limits, Ursa};
use crate::store::blobs::DiskBlobStore;
use crate::store::sqlite::SqliteStore;

/// Settings of `ursa serve`; each flag also reads an environment variable.
#[derive(Debug, Clone, clap::Args)]
pub struct ServeConfig {
    /// Address of the HTTP API.
    #[arg(long, env = "URSA_HTTP_ADDR", default_value = "127.0.0.1:8080")]
    pub http_addr: SocketAddr,
    /// Address of the gRPC API.
    #[arg(long, env = "URSA_GRPC_ADDR", default_value = "127.0.0.1:50051")]
    pub grpc_addr: SocketAddr,
    /// Directory of the SQLite database (created if missing).
    #[arg(long, env = "URSA_DATA_DIR", default_value = "./var")]
    pub data_dir: PathBuf,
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
    pub store: Arc<SqliteStore>,
    pub max_body_bytes: usize,
    pub origins: crate::http::origin::Origins,
    pub workers: crate::worker::WorkerConfig,
    pub connections: ConnectionLimits,
}

/// How the listeners treat slow and idle clients.
#[derive(Debug, Clone, Copy)]
pub struct ConnectionLimits {
    /// Open connections at once, on each listener.
    pub max_connections: usize,
    /// Longest wait for a request's headers, and for each part of its body.
    pub client_timeout: Duration,
}

impl Default for ConnectionLimits {
    fn default() -> Self {
        ConnectionLimits {
            max_connections: 1024,
            client_timeout: Duration::from_secs(10),
        }
    }
}

/// Serves `app` on `listener` until `stop` turns true, then lets open connections finish
/// (for at most [`DRAIN`]).
///
/// axum's own `serve` has no header-read timeout and no connection limit: 100 clients that
/// send their headers one byte at a time, or 3,000 that connect and say nothing, kept their
/// connections forever. This loop is hyper's server with those settings; connections past
/// the limit are closed on arrival.
pub async fn serve_http(
    listener: TcpListener,
    app: axum::Router,
    mut stop: watch::Receiver<bool>,
    limits: ConnectionLimits,
) {
    use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
    use hyper_util::server::conn::auto;
    use hyper_util::service::TowerToHyperService;
    let graceful = hyper_util::server::graceful::GracefulShutdown::new();
    let slots = Arc::new(tokio::sync::Semaphore::new(limits.max_connections.max(1)));
    let mut builder = auto::Builder::new(TokioExecutor::new());
    builder
        .http1()
        .timer(TokioTimer::new())
        .header_read_timeout(limits.client_timeout);
    builder
        .http2()
        .timer(TokioTimer::new())
        .keep_alive_interval(Some(Duration::from_secs(30)))
        .keep_alive_timeout(limits.client_timeout)
        .max_concurrent_streams(256);
    loop {
        let stream = tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok((stream, _)) => stream,
                Err(e) => {
                    // Out of file descriptors, for example: wait instead of spinning.
                    tracing::warn!(error = %e, "cannot accept a connection");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            _ = async { let _ = stop.wait_for(|&s| s).await; } => break,
        };
        let Ok(slot) = slots.clone().try_acquire_owned() else {
            tracing::warn!(
                limit = limits.max_connections,
                "connection limit reached; closing a new connection"
            );
            drop(stream);
            continue;
        };
        let _ = stream.set_nodelay(true);
        let connection = builder
            .serve_connection_with_upgrades(
                TokioIo::new(stream),
                TowerToHyperService::new(app.clone()),
            )
            .into_owned();
        let connection = graceful.watch(connection);
        tokio::spawn(async move {
            let _slot = slot;
            let _ = connection.await;
        });
    }
    drop(listener);
    tokio::select! {
        _ = graceful.shutdown() => {}
        _ = tokio::time::sleep(DRAIN) => tracing::warn!("HTTP connections still open after {DRAIN:?}; closing them"),
    }
}

/// The gRPC listener's connections, each holding one of `max` slots until it closes;
/// connections past the limit are closed on arrival (tonic's server has no such limit).
fn counted_connections(
    listener: TcpListener,
    max: usize,
    first_byte_within: Duration,
) -> impl tokio_stream::Stream<Item = std::io::Result<Counted>> {
    let slots = Arc::new(tokio::sync::Semaphore::new(max.max(1)));
    TcpListenerStream::new(listener).filter_map(move |conn| {
        let stream = match conn {
            Ok(stream) => stream,
            Err(e) => return Some(Err(e)),
        };
        let Ok(slot) = slots.clone().try_acquire_owned() else {
            tracing::warn!(
                limit = max,
                "gRPC connection limit reached; closing a new connection"
            );
            return None;
        };
        // No Nagle delay: a Drive session is a ping-pong of small messages, one round trip
        // per robot command (40 ms each with Nagle and delayed ACKs).
        let _ = stream.set_nodelay(true);
        Some(Ok(Counted {
            stream,
            _slot: slot,
            first_byte: Some(Box::pin(tokio::time::sleep(first_byte_within))),
        }))
    })
}

/// A TCP connection that gives its slot back when it is dropped, and fails when its client
/// sends nothing within the client timeout (so that silent connections cannot keep every slot:
/// HTTP/2 pings only start once the client has spoken).
struct Counted {
    stream: tokio::net::TcpStream,
    _slot: tokio::sync::OwnedSemaphorePermit,
    /// Until the first byte arrives: when the client must have sent it.
    first_byte: Option<std::pin::Pin<Box<tokio::time::Sleep>>>,
}

impl tonic::transport::server::Connected for Counted {
    type ConnectInfo = tonic::transport::server::TcpConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.stream.connect_info()
    }
}

impl tokio::io::AsyncRead for Counted {
    fn poll_read(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        buf: &mut tokio::io::ReadBuf<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        let this = self.get_mut();
        let before = buf.filled().len();
        let read = std::pin::Pin::new(&mut this.stream).poll_read(cx, buf);
        if let Some(deadline) = &mut this.first_byte {
            if buf.filled().len() > before {
                this.first_byte = None;
            } else if read.is_pending()
                && std::future::Future::poll(deadline.as_mut(), cx).is_ready()
            {
                return std::task::Poll::Ready(Err(std::io::Error::new(
                    std::io::ErrorKind::TimedOut,
                    "the client sent nothing within the client timeout",
                )));
            }
        }
        read
    }
}

impl tokio::io::AsyncWrite for Counted {
    fn poll_write(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        buf: &[u8],
    ) -> std::task::Poll<std::io::Result<usize>> {
        std::pin::Pin::new(&mut self.get_mut().stream).poll_write(cx, buf)
    }

    fn poll_write_vectored(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        bufs: &[std::io::IoSlice<'_>],
    ) -> std::task::Poll<std::io::Result<usize>> {
        std::pin::Pin::new(&mut self.get_mut().stream).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.stream.is_write_vectored()
    }

    fn poll_flush(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut self.get_mut().stream).poll_flush(cx)
    }

    fn poll_shutdown(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut self.get_mut().stream).poll_shutdown(cx)
    }
}

/// Longest wait for open connections at shutdown.
const DRAIN: Duration = Duration::from_secs(20);

impl Server {
    /// Creates the data directory, opens and migrates the database, binds both addresses.
    pub async fn bind(config: &ServeConfig) -> anyhow::Result<Server> {
        let origins = crate::http::origin::Origins::parse(&config.cors_origins)
            .map_err(anyhow::Error::msg)?;
        std::fs::create_dir_all(&config.data_dir)
            .with_context(|| format!("cannot create data dir {}", config.data_dir.display()))?;
        let db = config.data_dir.join("ursa.db");
        let store = Arc::new(
            SqliteStore::open(&db)
                .await
                .with_context(|| format!("cannot open {}", db.display()))?,
        );
        let blobs = Arc::new(DiskBlobStore::new(config.data_dir.join("blobs")));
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
        let ursa = Ursa::new(store.clone(), blobs, limits).with_models(models);
        let http = TcpListener::bind(config.http_addr)
            .await
            .with_context(|| format!("cannot bind HTTP {}", config.http_addr))?;
        let grpc = TcpListener::bind(config.grpc_addr)
            .await
            .with_context(|| format!("cannot bind gRPC {}", config.grpc_addr))?;
        tracing::info!(database = %db.display(), "store ready");
        Ok(Server {
            http,
            grpc,
            ursa,
            store,
            max_body_bytes: config.max_body_bytes,
            origins,
            workers: crate::worker::WorkerConfig {
                workers: config.job_workers,
                lease: std::time::Duration::from_secs(config.job_lease_secs.max(1)),
                max_attempts: config.job_max_attempts.max(1),
                ..Default::default()
            },
            connections: ConnectionLimits {
                max_connections: config.max_connections,
                client_timeout: config.client_timeout,
            },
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
        tracing::info!(http = %self.http.local_addr()?, grpc = %self.grpc.local_addr()?, "ursa listening");

        let app = crate::http::router_with(self.ursa.clone(), self.max_body_bytes, &self.origins)
            .layer(tower_http::timeout::RequestBodyTimeoutLayer::new(
                self.connections.client_timeout,
            ));
        let http = serve_http(self.http, app, stop_rx.clone(), self.connections);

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
        } = grpc::services(self.ursa.clone(), self.max_body_bytes);
        let grpc = tonic::transport::Server::builder()
            // Dead peers and idle connections are found by pings, not kept forever.
            .http2_keepalive_interval(Some(Duration::from_secs(30)))
            .http2_keepalive_timeout(Some(self.connections.client_timeout))
            .tcp_keepalive(Some(Duration::from_secs(60)))
            .max_concurrent_streams(Some(256))
            .layer(tower::util::MapResponseLayer::new(
                grpc::too_large_is_resource_exhausted,
            ))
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
