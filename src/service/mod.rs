//! The service core: every operation of the API, once. The HTTP and gRPC handlers convert
//! their wire types, call a method of [`Ursa`], and convert the result back; no rule lives
//! in a handler.
//!
//! CPU-heavy work (the clustering itself) runs on the blocking pool, never on the async
//! executor, so that a long clustering does not stall other requests.

pub mod assign;
pub mod auth;
pub mod budget;
pub mod capture;
pub mod cell;
pub mod clusterings;
pub mod datasets;
pub mod deep;
pub mod error;
pub mod evaluation;
pub mod features;
pub mod gauges;
pub mod images;
pub mod job_records;
pub mod jobs;
pub mod localization;
pub mod localization_export;
pub mod localization_request;
mod paging;
pub mod request_context;
pub mod review;
pub mod shards;
pub mod sorting;
pub mod thumbnails;
pub mod trajectories;
pub mod view_selection;
pub mod views;

use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;
use std::time::Instant;

use ndarray::ArrayView2;

pub use budget::Budget;
pub use clusterings::{ClusterParams, ClusterRequest, FeatureRequest, Source};
pub use datasets::{DatasetLimits, NewDataset, parse_csv};
pub use error::UrsaError;
pub use images::{ImageLimits, NameRule, UploadMetadata, UploadedImage, parse_metadata};
pub use jobs::{JobContext, JobSpec};
pub use sorting::SortRequest;
pub use trajectories::TrajectoryRequest;

use crate::cluster::dispatch::{Algorithm, cluster_until};
use crate::features::ModelRegistry;
use crate::metrics::{self, Scores};
use crate::model::{
    ClusteringRun, FeatureSummary, ImageRecord, ImageSet, ImageSetMeta, Page, PageRequest,
    RunStatus, new_id, now_rfc3339,
};
use crate::store::blobs::BlobStore;
use crate::store::{RunFilter, Store};
pub use paging::{DEFAULT_PAGE_SIZE, MAX_PAGE_SIZE, page_request};

/// A turn on the compute slots, given back when dropped.
pub(crate) struct ComputePermit<'a> {
    _heavy: Option<tokio::sync::SemaphorePermit<'a>>,
    _slot: tokio::sync::SemaphorePermit<'a>,
}

impl ComputePermit<'_> {
    /// Runs `f` on the blocking pool under this permit. Heavy work runs its parallel loops
    /// on the background pool ([`budget::background_pool`], lower OS priority), so that light
    /// requests take the cores from it whenever they need them instead of queueing behind it.
    pub(crate) async fn run<R: Send + 'static>(
        &self,
        what: &str,
        f: impl FnOnce() -> R + Send + 'static,
    ) -> Result<R, UrsaError> {
        let heavy = self._heavy.is_some();
        tokio::task::spawn_blocking(move || match heavy {
            true => budget::background_pool().install(f),
            false => f(),
        })
        .await
        .map_err(|e| UrsaError::Internal(format!("{what} task failed: {e}")))
    }
}

/// Requests waiting for a compute slot beyond which the process reports itself not ready.
pub const MAX_COMPUTE_WAITING: usize = 32;

/// What `/readyz` reports of the process' load.
#[derive(Debug, Clone, serde::Serialize, utoipa::ToSchema)]
pub struct Readiness {
    pub compute_slots: usize,
    pub compute_busy: usize,
    pub compute_waiting: usize,
    pub drive_sessions: usize,
    pub max_drive_sessions: usize,
}

/// The core, cheap to clone: transports hold one each.
#[derive(Clone)]
pub struct Ursa {
    store: Arc<dyn Store>,
    blobs: Arc<dyn BlobStore>,
    models: Arc<ModelRegistry>,
    limits: Limits,
    /// Wakes idle job workers of this process when a job is queued (by this process, or by
    /// another where the store announces it).
    job_wake: Arc<tokio::sync::Notify>,
    /// Clusterings running at once. Each one already uses every core (rayon), so more would
    /// only add memory (a copy of the data and a distance matrix each), not throughput.
    compute: Arc<tokio::sync::Semaphore>,
    /// The share of the compute slots heavy work may hold: all but one (at least one).
    heavy: Arc<tokio::sync::Semaphore>,
    /// Requests waiting for a compute slot now (readiness reports saturation).
    compute_waiting: Arc<std::sync::atomic::AtomicUsize>,
    /// Turns true when the process begins to shut down: watch streams end with a final
    /// event instead of holding the shutdown until their clients leave.
    stopping: Arc<tokio::sync::watch::Sender<bool>>,
    /// Drive sessions: one permit each.
    drive_sessions: Arc<tokio::sync::Semaphore>,
    /// Cell-backed dataset jobs waiting for their cell's stream.
    capture_cells: Arc<capture::CaptureCells>,
    /// Parsed view scorers by name with the `created_at` they were stored with: a kNN
    /// scorer is tens of megabytes, too much to read and parse on every scoring request.
    view_scorers: Arc<std::sync::Mutex<HashMap<String, LoadedScorer>>>,
    /// Rows and columns of datasets by id ([`Ursa::dataset_shape`]).
    dataset_shapes: Arc<std::sync::Mutex<HashMap<String, (usize, usize)>>>,
    /// Thumbnails by content and size ([`Ursa::thumbnail`]).
    thumbnails: Arc<std::sync::Mutex<thumbnails::ThumbnailCache>>,
    /// When requests need a token ([`auth`]).
    auth: auth::AuthPolicy,
}

/// A view scorer parsed from the store, and which stored version it is.
#[derive(Clone)]
pub(crate) struct LoadedScorer {
    pub created_at: String,
    pub scorer: Arc<crate::semantic::scorers::ViewScorer>,
}

/// Longest accepted resource name, in characters.
pub const MAX_NAME_CHARS: usize = 200;

/// The name of a new resource, `default` when none is given; 1 to [`MAX_NAME_CHARS`]
/// characters, not blank.
pub fn resource_name(name: Option<String>, default: &str) -> Result<String, UrsaError> {
    let name = name.unwrap_or_else(|| default.to_string());
    if name.trim().is_empty() || name.chars().count() > MAX_NAME_CHARS {
        return Err(UrsaError::invalid(
            "name",
            format!("must be 1 to {MAX_NAME_CHARS} characters"),
        ));
    }
    Ok(name)
}

/// Parses JSON, naming the offending field in the error: `root` for the document itself (or
/// a syntax error), otherwise `prefix` followed by the path inside it (`features[2][0]`,
/// `metadata[0].view`).
pub fn parse_json<T: serde::de::DeserializeOwned>(
    bytes: &[u8],
    root: &str,
    prefix: &str,
) -> Result<T, UrsaError> {
    let de = &mut serde_json::Deserializer::from_slice(bytes);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        let field = if path == "." || path == "?" {
            root.to_string()
        } else {
            format!("{prefix}{path}")
        };
        UrsaError::invalid(field, e.into_inner().to_string())
    })
}

/// A seed for a request without one. Drawn below 2^32 so that JSON clients that read
/// numbers as doubles get it back exactly.
pub fn fresh_seed() -> u64 {
    u64::from(rand::random::<u32>())
}

/// The core's limits.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    pub dataset: DatasetLimits,
    pub image: ImageLimits,
    /// Clusterings computed at the same time; later requests wait their turn.
    pub max_concurrent_jobs: usize,
    /// Memory and time of one request.
    pub budget: Budget,
    /// Drive sessions (a real cell as the learner's backend).
    pub drive: cell::DriveLimits,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            dataset: DatasetLimits {
                max_values: 20_000_000,
            },
            image: ImageLimits::default(),
            max_concurrent_jobs: 2,
            budget: Budget::default(),
            drive: cell::DriveLimits::default(),
        }
    }
}

/// What a clustering runs on.
struct ClusteringInput {
    data: Vec<f64>,
    n: usize,
    dim: usize,
    labels: Option<Vec<String>>,
    features: Option<FeatureSummary>,
    extract_ms: Option<f64>,
}

pub(crate) fn elapsed_ms(since: Instant) -> f64 {
    since.elapsed().as_secs_f64() * 1e3
}

impl Ursa {
    /// A core over `store` (records) and `blobs` (image bytes).
    pub fn new(store: Arc<dyn Store>, blobs: Arc<dyn BlobStore>, limits: Limits) -> Ursa {
        let compute = Arc::new(tokio::sync::Semaphore::new(
            limits.max_concurrent_jobs.max(1),
        ));
        // Where the database announces other processes' job changes, those wake this
        // process's workers too.
        let job_wake = store
            .job_signal()
            .unwrap_or_else(|| Arc::new(tokio::sync::Notify::new()));
        Ursa {
            store,
            blobs,
            models: Arc::new(ModelRegistry::empty()),
            limits,
            job_wake,
            compute,
            heavy: Arc::new(tokio::sync::Semaphore::new(
                limits.max_concurrent_jobs.saturating_sub(1).max(1),
            )),
            compute_waiting: Default::default(),
            stopping: Arc::new(tokio::sync::watch::channel(false).0),
            drive_sessions: cell::drive_semaphore(limits.drive),
            capture_cells: Default::default(),
            view_scorers: Default::default(),
            dataset_shapes: Default::default(),
            thumbnails: Default::default(),
            auth: auth::AuthPolicy::default(),
        }
    }

    /// The same core with `policy` deciding when requests need a token.
    pub fn with_auth(mut self, policy: auth::AuthPolicy) -> Ursa {
        self.auth = policy;
        self
    }

    /// The same core with the networks of `models` for image features.
    pub fn with_models(mut self, models: Arc<ModelRegistry>) -> Ursa {
        self.models = models;
        self
    }

    /// The store, for the job workers ([`crate::worker`]).
    pub(crate) fn store(&self) -> &Arc<dyn Store> {
        &self.store
    }

    /// Notified when a job is queued.
    pub(crate) fn job_wake(&self) -> &Arc<tokio::sync::Notify> {
        &self.job_wake
    }

    /// Waits for a turn on the compute slots for work of unknown cost (feature extraction,
    /// view selection): counted as heavy.
    async fn compute_permit(&self) -> Result<ComputePermit<'_>, UrsaError> {
        self.compute_slot(true).await
    }

    /// Waits for a compute slot for work of `cost`. Heavy work (more than
    /// [`budget::HEAVY_SECONDS`] even at the optimistic rate) may hold all slots but one,
    /// so that small requests always find one: two requests of 30 s each held both slots,
    /// and every small clustering behind them waited for its deadline.
    async fn compute_permit_for(
        &self,
        cost: crate::work::Cost,
    ) -> Result<ComputePermit<'_>, UrsaError> {
        self.compute_slot(budget::optimistic_seconds(cost) > budget::HEAVY_SECONDS)
            .await
    }

    async fn compute_slot(&self, heavy: bool) -> Result<ComputePermit<'_>, UrsaError> {
        use std::sync::atomic::Ordering;
        let closed = |_| UrsaError::Unavailable("shutting down".into());
        self.compute_waiting.fetch_add(1, Ordering::Relaxed);
        // The heavy share first, then a slot: a heavy request waiting for its share does not
        // hold a slot meanwhile.
        let heavy_share = match heavy {
            true => Some(self.heavy.acquire().await),
            false => None,
        };
        let slot = self.compute.acquire().await;
        self.compute_waiting.fetch_sub(1, Ordering::Relaxed);
        Ok(ComputePermit {
            _heavy: heavy_share.transpose().map_err(closed)?,
            _slot: slot.map_err(closed)?,
        })
    }

    /// Ready when the store answers and the process is not saturated: every Drive session
    /// slot taken, or more requests waiting for compute than [`MAX_COMPUTE_WAITING`], make
    /// a load balancer send new work elsewhere (`/healthz` stays 200: the process is alive).
    pub async fn ready(&self) -> Result<Readiness, UrsaError> {
        self.store
            .ready()
            .await
            .map_err(|e| UrsaError::Unavailable(e.to_string()))?;
        let r = Readiness {
            compute_slots: self.limits.max_concurrent_jobs.max(1),
            compute_busy: self.limits.max_concurrent_jobs.max(1) - self.compute.available_permits(),
            compute_waiting: self
                .compute_waiting
                .load(std::sync::atomic::Ordering::Relaxed),
            drive_sessions: self.drive_sessions(),
            max_drive_sessions: self.limits.drive.max_sessions,
        };
        if r.drive_sessions >= r.max_drive_sessions {
            return Err(UrsaError::Unavailable(format!(
                "saturated: all {} Drive sessions are taken",
                r.max_drive_sessions
            )));
        }
        if r.compute_waiting > MAX_COMPUTE_WAITING {
            return Err(UrsaError::Unavailable(format!(
                "saturated: {} requests are waiting for the {} compute slots",
                r.compute_waiting, r.compute_slots
            )));
        }
        Ok(r)
    }

    /// The data a clustering request names, as a row-major matrix with its labels.
    async fn clustering_input(
        &self,
        source: &Source<'_>,
        ctx: &JobContext,
    ) -> Result<ClusteringInput, UrsaError> {
        match *source {
            Source::Dataset(id) => {
                let d = self.get_dataset(id).await?;
                Ok(ClusteringInput {
                    n: d.meta.n_items,
                    dim: d.meta.n_features,
                    data: d.features,
                    labels: d.labels,
                    features: None,
                    extract_ms: None,
                })
            }
            Source::ImageSet { id, ref models } => {
                let model = models[0];
                let images = self.pictures_of(id).await?;
                let f = self.features_with_progress(&images, model, ctx).await?;
                Ok(ClusteringInput {
                    n: f.n,
                    dim: f.dim,
                    data: f.data,
                    labels: features::image_labels(&images),
                    features: Some(f.summary),
                    extract_ms: Some(f.extract_ms),
                })
            }
        }
    }

    /// Clusters a stored dataset, or an image set through a model's features, persists the
    /// run and returns it.
    pub async fn create_clustering(
        &self,
        request: ClusterRequest,
    ) -> Result<ClusteringRun, UrsaError> {
        self.create_clustering_within(request, None).await
    }

    /// [`Ursa::create_clustering`] within the client's deadline when it gave one (gRPC),
    /// else within the server's.
    pub async fn create_clustering_within(
        &self,
        request: ClusterRequest,
        client_deadline: Option<std::time::Duration>,
    ) -> Result<ClusteringRun, UrsaError> {
        let ctx = JobContext::with_deadline(self.limits.budget.deadline(client_deadline));
        let result = self.create_clustering_with(request, &ctx).await;
        self.settle(&ctx, result).await
    }

    /// How a synchronous request under `ctx`'s deadline ends: its answer, or its error
    /// explained by the deadline and, when it refuses the request for the budget, answered
    /// after the refusal delay.
    pub(crate) async fn settle<T>(
        &self,
        ctx: &JobContext,
        result: Result<T, UrsaError>,
    ) -> Result<T, UrsaError> {
        match result {
            Ok(answer) => Ok(answer),
            Err(e) => Err(self.limits.budget.penalise(ctx.explain(e)).await),
        }
    }

    /// Begins the shutdown: open watch streams send their final event and end.
    pub fn begin_shutdown(&self) {
        self.stopping.send_replace(true);
    }

    /// The limits on uploaded pictures.
    pub fn image_limits(&self) -> ImageLimits {
        self.limits.image
    }

    /// The budgets of this core.
    pub fn budget(&self) -> &Budget {
        &self.limits.budget
    }

    /// [`Ursa::create_clustering`] reporting the feature extraction's progress to `ctx` and
    /// stopping when it asks.
    pub async fn create_clustering_with(
        &self,
        request: ClusterRequest,
        ctx: &JobContext,
    ) -> Result<ClusteringRun, UrsaError> {
        let started = Instant::now();
        request.check_shape()?;
        if request.algorithm == "mvec" && request.image_set_id.is_some() {
            return self.mvec_clustering(request, ctx).await;
        }
        if request.algorithm == "dmvc" && request.image_set_id.is_some() {
            return Ok(self.dmvc_clustering(request, ctx).await?.0);
        }
        let source = request.source()?;
        // Parameters are checked before any feature extraction, so a typo costs nothing.
        let (n_known, is_image_set) = match source {
            Source::Dataset(id) => (self.dataset_shape(id).await?.0, false),
            Source::ImageSet { id, ref models } => {
                self.models.info(models[0])?;
                (self.get_image_set_meta(id).await?.n_images, true)
            }
        };
        let (algorithm, params) = request.resolve(n_known)?;
        let dim_known = match source {
            Source::Dataset(id) => self.dataset_shape(id).await?.1,
            // Before extraction only the model's declared width is known; checked again on
            // the real one.
            Source::ImageSet { ref models, .. } => self.declared_dim(models[0])?,
        };
        self.admit_clustering(&algorithm, n_known, dim_known, ctx)?;
        let mut input = self.clustering_input(&source, ctx).await?;
        if input.n != n_known || input.dim != dim_known {
            // Images were added meanwhile: check k and the budget against what is clustered.
            request.resolve(input.n)?;
            self.admit_clustering(&algorithm, input.n, input.dim, ctx)?;
        }
        let load_ms = elapsed_ms(started) - input.extract_ms.unwrap_or(0.0);
        let permit = self
            .compute_permit_for(algorithm.cost(input.n, input.dim))
            .await?;

        let labels = input.labels.take();
        let (mut outcome, cluster_ms, scores, metrics_ms) = match &algorithm {
            Algorithm::Jule(p) => {
                let t = Instant::now();
                let data = Arc::new(std::mem::take(&mut input.data));
                let outcome = self
                    .run_jule(&permit, p.clone(), (input.n, input.dim), data, ctx)
                    .await?;
                let cluster_ms = elapsed_ms(t);
                let t = Instant::now();
                let scores = labels
                    .as_ref()
                    .map(|l| Scores::compute(&metrics::encode(l), &outcome.labels));
                (outcome, cluster_ms, scores, elapsed_ms(t))
            }
            _ => {
                let stop = ctx.interrupt();
                let (n, dim, data) = (input.n, input.dim, std::mem::take(&mut input.data));
                permit
                    .run("clustering", move || {
                        let t = Instant::now();
                        let data = ArrayView2::from_shape((n, dim), &data)
                            .map_err(|e| UrsaError::Internal(format!("feature matrix: {e}")))?;
                        let outcome = cluster_until(&algorithm, data, &stop)?;
                        let cluster_ms = elapsed_ms(t);
                        let t = Instant::now();
                        let scores = labels
                            .as_ref()
                            .map(|l| Scores::compute(&metrics::encode(l), &outcome.labels));
                        Ok::<_, UrsaError>((outcome, cluster_ms, scores, elapsed_ms(t)))
                    })
                    .await??
            }
        };
        let learned = match outcome.learned.take() {
            Some(out) => Some(self.keep_learned(&out).await?),
            None => None,
        };

        let mut timings_ms = BTreeMap::from([
            ("load".to_string(), load_ms),
            ("cluster".to_string(), cluster_ms),
            ("metrics".to_string(), metrics_ms),
            ("total".to_string(), elapsed_ms(started)),
        ]);
        if let Some(ms) = input.extract_ms {
            timings_ms.insert("features".to_string(), ms);
        }
        let (dataset_id, image_set_id) = match (source, is_image_set) {
            (Source::Dataset(id), _) => (Some(id.to_string()), None),
            (Source::ImageSet { id, .. }, _) => (None, Some(id.to_string())),
        };
        let run = ClusteringRun {
            id: new_id(),
            dataset_id,
            image_set_id,
            features: input.features,
            algorithm: request.algorithm.clone(),
            k: request.k as usize,
            status: RunStatus::Finished,
            params,
            assignments: outcome.labels,
            metrics: scores,
            weights: outcome.weights.map(|w| w.to_vec()),
            centroids: outcome
                .centroids
                .map(|c| c.rows().into_iter().map(|r| r.to_vec()).collect()),
            inertia: outcome.inertia,
            n_iter: outcome.n_iter,
            merging: outcome.merging,
            learned,
            timings_ms,
            created_at: now_rfc3339(),
        };
        self.store.insert_run(&run).await?;
        tracing::info!(id = %run.id, algorithm = %run.algorithm, k = run.k, ms = run.timings_ms["total"], "clustering finished");
        Ok(run)
    }
    /// Admits clustering `n` items of `dim` features with `algorithm` into the budget.
    pub(crate) fn admit_clustering(
        &self,
        algorithm: &Algorithm,
        n: usize,
        dim: usize,
        ctx: &JobContext,
    ) -> Result<(), UrsaError> {
        let name = algorithm.name();
        self.limits.budget.admit(
            &format!("{name} clustering of {n} x {dim}"),
            algorithm.cost(n, dim),
            |limit| {
                let most = budget::largest_fitting(limit, |m| algorithm.cost(m, dim));
                format!(
                    "at most {most} items of {dim} features fit one {name} request; \
                     cluster a sample, or use kmeans, whose memory grows linearly"
                )
            },
            ctx.deadline(),
        )
    }

    /// Admits trajectory learning of `plan`, `parallel` learners at once (a sweep's).
    pub(crate) fn admit_learning(
        &self,
        plan: &trajectories::TrajectoryPlan,
        parallel: usize,
    ) -> Result<(), UrsaError> {
        let joints = plan.arm.joints();
        let cost = plan.learn.cost(joints).times(parallel as f64);
        self.limits.budget.admit(
            &format!(
                "trajectory learning with {} samples over horizon {}",
                plan.learn.samples, plan.learn.horizon
            ),
            cost,
            |limit| {
                let most = budget::largest_fitting(limit, |n| {
                    let mut p = plan.learn;
                    p.samples = n;
                    p.cost(joints).times(parallel as f64)
                });
                format!("at most {most} samples fit at this horizon")
            },
            None,
        )
    }

    /// The picture limits with each decode's pixel buffer capped so that the decodes running
    /// at once (one per thread of the compute pool, whatever the number of uploads) stay
    /// within the request memory budget together.
    fn decode_limits(&self) -> ImageLimits {
        let mut limits = self.limits.image;
        let threads = rayon::current_num_threads().max(1) as u64;
        let share = self.limits.budget.max_request_memory / threads;
        limits.max_decoded_bytes = limits.max_decoded_bytes.min(share);
        limits
    }

    /// Checks every picture, stores the bytes (content-addressed, so a retry after a failure
    /// stores nothing twice), then the records in one transaction.
    async fn checked_images(
        &self,
        set_id: &str,
        files: Vec<UploadedImage>,
        metadata: UploadMetadata,
    ) -> Result<Vec<ImageRecord>, UrsaError> {
        let (id, limits) = (set_id.to_string(), self.decode_limits());
        let checked =
            tokio::task::spawn_blocking(move || images::check_images(&id, files, metadata, limits))
                .await
                .map_err(|e| UrsaError::Internal(format!("image check failed: {e}")))??;
        for im in &checked {
            self.blobs
                .put(&im.record.sha256, &im.bytes)
                .await
                .map_err(|e| UrsaError::Internal(format!("blob store: {e}")))?;
        }
        Ok(checked.into_iter().map(|c| c.record).collect())
    }

    pub async fn create_image_set(
        &self,
        name: Option<String>,
        files: Vec<UploadedImage>,
        metadata: impl Into<UploadMetadata>,
    ) -> Result<ImageSetMeta, UrsaError> {
        let name = resource_name(name, "images")?;
        let id = new_id();
        let records = self.checked_images(&id, files, metadata.into()).await?;
        self.insert_image_set(id, name, records).await
    }

    /// A set with no pictures yet, that work fills (a localisation dataset's).
    pub(crate) async fn create_empty_image_set(
        &self,
        name: Option<String>,
    ) -> Result<ImageSetMeta, UrsaError> {
        let name = resource_name(name, "images")?;
        self.insert_image_set(new_id(), name, Vec::new()).await
    }

    async fn insert_image_set(
        &self,
        id: String,
        name: String,
        records: Vec<ImageRecord>,
    ) -> Result<ImageSetMeta, UrsaError> {
        let meta = ImageSetMeta {
            id,
            name,
            n_images: records.len(),
            created_at: now_rfc3339(),
        };
        self.store.insert_image_set(&meta, &records).await?;
        tracing::info!(id = %meta.id, n_images = meta.n_images, "image set created");
        Ok(meta)
    }

    pub async fn add_images(
        &self,
        set_id: &str,
        name: Option<String>,
        files: Vec<UploadedImage>,
        metadata: impl Into<UploadMetadata>,
    ) -> Result<ImageSetMeta, UrsaError> {
        if name.is_some() {
            return Err(UrsaError::invalid(
                "name",
                "cannot be changed when adding images",
            ));
        }
        self.get_image_set_meta(set_id).await?;
        let records = self.checked_images(set_id, files, metadata.into()).await?;
        self.store
            .append_images(set_id, &records)
            .await?
            .ok_or_else(|| UrsaError::not_found("image set", set_id))?;
        self.get_image_set_meta(set_id).await
    }

    pub async fn get_image_set_meta(&self, id: &str) -> Result<ImageSetMeta, UrsaError> {
        self.store
            .get_image_set(id)
            .await?
            .ok_or_else(|| UrsaError::not_found("image set", id))
    }

    pub async fn get_image_set(&self, id: &str) -> Result<ImageSet, UrsaError> {
        let meta = self.get_image_set_meta(id).await?;
        let images = self.store.list_images(id).await?;
        Ok(ImageSet { meta, images })
    }

    /// The pictures of a set that work needs pictures of: an empty set is refused, naming
    /// `image_set_id`.
    pub(crate) async fn pictures_of(&self, id: &str) -> Result<Vec<ImageRecord>, UrsaError> {
        let images = self.get_image_set(id).await?.images;
        if images.is_empty() {
            return Err(UrsaError::invalid(
                "image_set_id",
                "the image set has no images",
            ));
        }
        Ok(images)
    }

    pub async fn list_image_sets(
        &self,
        page: PageRequest,
    ) -> Result<Page<ImageSetMeta>, UrsaError> {
        Ok(self.store.list_image_sets(&page).await?)
    }

    pub async fn delete_image_set(&self, id: &str) -> Result<(), UrsaError> {
        if self.store.delete_image_set(id).await? {
            Ok(())
        } else {
            Err(UrsaError::not_found("image set", id))
        }
    }

    /// The stored bytes of an image of a set.
    /// Picture `image_id` of set `set_id`.
    pub async fn image_record(
        &self,
        set_id: &str,
        image_id: &str,
    ) -> Result<ImageRecord, UrsaError> {
        self.store
            .get_image(image_id)
            .await?
            .filter(|im| im.image_set_id == set_id)
            .ok_or_else(|| UrsaError::not_found("image", image_id))
    }

    pub async fn image_bytes(
        &self,
        set_id: &str,
        image_id: &str,
    ) -> Result<(ImageRecord, Vec<u8>), UrsaError> {
        let record = self.image_record(set_id, image_id).await?;
        let bytes = self.picture_bytes(&record).await?;
        Ok((record, bytes))
    }

    /// The stored bytes of a picture.
    pub(crate) async fn picture_bytes(&self, record: &ImageRecord) -> Result<Vec<u8>, UrsaError> {
        self.blobs
            .get(&record.sha256)
            .await
            .map_err(|e| UrsaError::Internal(format!("blob store: {e}")))?
            .ok_or_else(|| UrsaError::Internal(format!("blob {} is missing", record.sha256)))
    }

    pub async fn get_clustering(&self, id: &str) -> Result<ClusteringRun, UrsaError> {
        self.store
            .get_run(id)
            .await?
            .ok_or_else(|| UrsaError::not_found("clustering", id))
    }

    pub async fn list_clusterings(
        &self,
        filter: RunFilter,
        page: PageRequest,
    ) -> Result<Page<ClusteringRun>, UrsaError> {
        Ok(self.store.list_runs(&filter, &page).await?)
    }
}
