//! Persistence behind a trait, so that the service core never names a database.
//!
//! [`Store`] is what the core needs. [`sqlite::SqliteStore`] is the embedded default (one
//! process, one file); [`postgres::PgStore`] serves replicated deployments (any number of API
//! and worker processes over one database). One implementation per database is simpler than
//! sqlx's `Any` driver (stack-notes); what they share is the row readers of `rows`, and one
//! conformance suite (tests/store_conformance.rs) checks both. [`open`] picks one from a URL.
//!
//! Architecture invariant: every method is one transaction, so a failure leaves nothing
//! half-written.

pub mod blobs;
mod pool_wait;
pub mod postgres;
mod postgres_jobs;
mod postgres_tokens;
mod rows;
pub mod s3;
pub mod sqlite;
mod sqlite_jobs;
mod sqlite_tokens;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use async_trait::async_trait;

use crate::model::{
    ApiToken, ClusteringRun, Dataset, DatasetMeta, ImageRecord, ImageSetMeta, Job, JobEvent,
    JobKind, Page, PageRequest, RunStatus, SortingSession, ViewScorerInfo,
};

/// Where the records live: `--database-url`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Location {
    /// An SQLite file (the embedded default: `DATA_DIR/ursa.db`, or `sqlite://PATH`).
    Sqlite(PathBuf),
    /// A PostgreSQL database (`postgres://` or `postgresql://` URL).
    Postgres(String),
}

impl Location {
    /// The store named by `url`, or the data dir's SQLite file when there is none.
    pub fn parse(url: Option<&str>, data_dir: &Path) -> Result<Location, String> {
        let Some(url) = url.filter(|u| !u.is_empty()) else {
            return Ok(Location::Sqlite(data_dir.join("ursa.db")));
        };
        if url.starts_with("postgres://") || url.starts_with("postgresql://") {
            Ok(Location::Postgres(url.to_string()))
        } else if let Some(path) = url.strip_prefix("sqlite://") {
            if path.is_empty() {
                return Err("sqlite:// needs a file path (sqlite:///var/lib/ursa/ursa.db)".into());
            }
            Ok(Location::Sqlite(PathBuf::from(path)))
        } else {
            Err(format!(
                "unknown database URL '{}': expected postgres://... or sqlite://PATH",
                redacted(url)
            ))
        }
    }

    /// What logs may show: the file, or the URL without its password.
    pub fn display(&self) -> String {
        match self {
            Location::Sqlite(p) => p.display().to_string(),
            Location::Postgres(url) => redacted(url),
        }
    }
}

/// `url` with any password replaced by `***`.
fn redacted(url: &str) -> String {
    let Some((scheme, rest)) = url.split_once("://") else {
        return url.to_string();
    };
    match rest.split_once('@') {
        Some((user, host)) if user.contains(':') => {
            let name = user.split(':').next().unwrap_or_default();
            format!("{scheme}://{name}:***@{host}")
        }
        _ => url.to_string(),
    }
}

/// Opens (and migrates) the store at `location`.
pub async fn open(location: &Location) -> Result<Arc<dyn Store>, StoreError> {
    Ok(match location {
        Location::Sqlite(path) => {
            if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(dir)?;
            }
            Arc::new(sqlite::SqliteStore::open(path).await?)
        }
        Location::Postgres(url) => Arc::new(postgres::PgStore::open(url, 16).await?),
    })
}

/// Which runs a listing shows: all, or those of one dataset or image set.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RunFilter {
    pub dataset_id: Option<String>,
    pub image_set_id: Option<String>,
}

/// Failure of the storage layer. Not the client's fault: it maps to 500/UNAVAILABLE.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("database error: {0}")]
    Database(#[from] sqlx::Error),
    #[error("migration failed: {0}")]
    Migration(#[from] sqlx::migrate::MigrateError),
    #[error("stored data is corrupt: {0}")]
    Corrupt(String),
    #[error("storage I/O failed: {0}")]
    Io(#[from] std::io::Error),
}

/// A connection pool as `/metrics` reports it.
#[derive(Debug, Clone, PartialEq)]
pub struct PoolState {
    pub pool: &'static str,
    pub idle: u32,
    pub open: u32,
    /// Seconds a connection took to acquire when asked for one (a sample of the wait a
    /// request meets; `None` when none came within a second).
    pub acquire_seconds: Option<f64>,
}

/// What a worker learns when it renews its lease.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LeaseState {
    /// The worker still holds the job (false: the lease ran out and another worker took it).
    pub held: bool,
    pub cancel_requested: bool,
}

/// Which jobs a listing shows.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct JobFilter {
    pub status: Option<RunStatus>,
    pub kind: Option<JobKind>,
}

/// Persistence of background jobs and their event logs. Every write that changes a job's
/// state also appends its event, in the same transaction.
#[async_trait]
pub trait JobStore: Send + Sync + 'static {
    /// Inserts a queued job and its first event.
    async fn insert_job(&self, job: &Job) -> Result<(), StoreError>;
    async fn get_job(&self, id: &str) -> Result<Option<Job>, StoreError>;
    async fn list_jobs(
        &self,
        filter: &JobFilter,
        page: &PageRequest,
    ) -> Result<Page<Job>, StoreError>;
    /// Claims the oldest job that is queued, or running under a lease that ran out before
    /// `now_ms` (its worker died), for `owner` until `expires_ms`. Jobs whose cancellation
    /// was requested while their worker was gone are marked cancelled instead, and jobs
    /// that already had `max_attempts` attempts lost this way end `failed`. A claim after a
    /// lost attempt says so in its status event (`previous_attempt: "lost"`).
    async fn claim_job(
        &self,
        owner: &str,
        now_ms: i64,
        expires_ms: i64,
        max_attempts: u32,
    ) -> Result<Option<Job>, StoreError>;
    async fn renew_lease(
        &self,
        id: &str,
        owner: &str,
        expires_ms: i64,
    ) -> Result<LeaseState, StoreError>;
    /// Records progress (and a `progress` event) if `owner` still holds the job.
    async fn job_progress(
        &self,
        id: &str,
        owner: &str,
        progress: f64,
        message: &str,
    ) -> Result<bool, StoreError>;
    /// Appends a `log` event (structured data, e.g. one learning iteration) to a job held by
    /// `owner`.
    async fn job_log(
        &self,
        id: &str,
        owner: &str,
        data: &serde_json::Value,
    ) -> Result<bool, StoreError>;
    /// Ends a job held by `owner`: finished with a result, failed with an error, or cancelled.
    async fn finish_job(
        &self,
        id: &str,
        owner: &str,
        status: RunStatus,
        result: Option<&serde_json::Value>,
        error: Option<&str>,
    ) -> Result<bool, StoreError>;
    /// Gives a job held by `owner` back to the queue (its worker is shutting down), so that
    /// the next worker to start resumes it without waiting for the lease to run out.
    async fn release_job(&self, id: &str, owner: &str) -> Result<bool, StoreError>;
    /// Cancels a queued job at once, or flags a running one for its worker. None: no such job.
    async fn request_cancel(&self, id: &str) -> Result<Option<Job>, StoreError>;
    /// Claims piece `key` of job `job_id` for the job `owner_job` held by `owner`, unless
    /// another live claim holds it: one whose job is still running under the same owner with
    /// its lease unexpired at `now_ms` (a claimer's own claim is no obstacle). True when the
    /// piece is now this claimer's.
    async fn claim_piece(
        &self,
        job_id: &str,
        key: &str,
        owner_job: &str,
        owner: &str,
        now_ms: i64,
    ) -> Result<bool, StoreError>;
    /// How many jobs there are of each kind and status (those with none are left out).
    async fn count_jobs(&self) -> Result<Vec<(JobKind, RunStatus, u64)>, StoreError>;

    /// Events after `after_seq`, oldest first, at most `limit`.
    async fn job_events(
        &self,
        id: &str,
        after_seq: u64,
        limit: usize,
    ) -> Result<Vec<JobEvent>, StoreError>;
}

/// API tokens: the token's public id, name and scope, and the SHA-256 of its secret (never
/// the secret itself).
#[async_trait]
pub trait TokenStore: Send + Sync + 'static {
    async fn insert_token(&self, token: &ApiToken, secret_sha256: &str) -> Result<(), StoreError>;
    /// The token `id` and the SHA-256 of its secret.
    async fn get_token(&self, id: &str) -> Result<Option<(ApiToken, String)>, StoreError>;
    /// Every token, oldest first.
    async fn list_tokens(&self) -> Result<Vec<ApiToken>, StoreError>;
    async fn delete_token(&self, id: &str) -> Result<bool, StoreError>;
    /// Whether any token exists (then every request needs one).
    async fn has_tokens(&self) -> Result<bool, StoreError>;
}

#[async_trait]
pub trait Store: JobStore + TokenStore + Send + Sync + 'static {
    /// Succeeds when the database answers and its schema is current.
    async fn ready(&self) -> Result<(), StoreError>;

    /// Closes the connections, waiting for those in use (graceful shutdown).
    async fn close(&self);

    /// Woken when another process changes a job (a new one, one handed back), where the
    /// database can tell; `None` when only this process writes (then the core's own wake-up
    /// and the workers' poll suffice).
    fn job_signal(&self) -> Option<Arc<tokio::sync::Notify>> {
        None
    }

    /// Woken when any process appends an event to a job's log, where the database can tell:
    /// the watchers of jobs (SSE, gRPC streams) read the log at once instead of at their
    /// next poll. `None`: the watchers poll.
    fn job_events_signal(&self) -> Option<Arc<tokio::sync::Notify>> {
        None
    }

    /// Each connection pool's connections and how long taking one takes now, for the
    /// metrics.
    async fn pool_state(&self) -> Vec<PoolState>;

    async fn insert_dataset(&self, dataset: &Dataset) -> Result<(), StoreError>;
    async fn get_dataset(&self, id: &str) -> Result<Option<Dataset>, StoreError>;
    async fn get_dataset_meta(&self, id: &str) -> Result<Option<DatasetMeta>, StoreError>;
    async fn list_datasets(&self, page: &PageRequest) -> Result<Page<DatasetMeta>, StoreError>;
    /// Deletes the dataset and its runs; false if there was none.
    async fn delete_dataset(&self, id: &str) -> Result<bool, StoreError>;

    async fn insert_run(&self, run: &ClusteringRun) -> Result<(), StoreError>;
    async fn get_run(&self, id: &str) -> Result<Option<ClusteringRun>, StoreError>;
    /// Inserts a new set with its first images, in one transaction.
    async fn insert_image_set(
        &self,
        set: &ImageSetMeta,
        images: &[ImageRecord],
    ) -> Result<(), StoreError>;
    /// Appends images and updates the count, in one transaction; the images' positions are
    /// set to continue the set's. Returns the new count, or None if the set does not exist.
    async fn append_images(
        &self,
        set_id: &str,
        images: &[ImageRecord],
    ) -> Result<Option<usize>, StoreError>;
    async fn get_image_set(&self, id: &str) -> Result<Option<ImageSetMeta>, StoreError>;
    async fn list_image_sets(&self, page: &PageRequest) -> Result<Page<ImageSetMeta>, StoreError>;
    /// The images of a set in position order.
    async fn list_images(&self, set_id: &str) -> Result<Vec<ImageRecord>, StoreError>;
    /// At most `limit` images of a set from position `start` on, in position order (a page of
    /// a contact sheet: a large set's records are not all read).
    async fn list_images_range(
        &self,
        set_id: &str,
        start: usize,
        limit: usize,
    ) -> Result<Vec<ImageRecord>, StoreError>;
    /// How many distinct `object_id`s the set's images name.
    async fn count_objects(&self, set_id: &str) -> Result<u64, StoreError>;
    /// One picture of any set, by its id.
    async fn get_image(&self, id: &str) -> Result<Option<ImageRecord>, StoreError>;
    /// Deletes the set and its image records (blobs stay: other sets may share them).
    async fn delete_image_set(&self, id: &str) -> Result<bool, StoreError>;

    async fn list_runs(
        &self,
        filter: &RunFilter,
        page: &PageRequest,
    ) -> Result<Page<ClusteringRun>, StoreError>;

    async fn insert_sorting_session(&self, s: &SortingSession) -> Result<(), StoreError>;
    async fn get_sorting_session(&self, id: &str) -> Result<Option<SortingSession>, StoreError>;
    async fn list_sorting_sessions(
        &self,
        image_set_id: Option<&str>,
        page: &PageRequest,
    ) -> Result<Page<SortingSession>, StoreError>;

    /// Stores a trained view scorer, replacing any of the same name.
    async fn put_view_scorer(&self, info: &ViewScorerInfo, scorer: &str) -> Result<(), StoreError>;
    /// The scorer named `name` and its serialized model.
    async fn get_view_scorer(
        &self,
        name: &str,
    ) -> Result<Option<(ViewScorerInfo, String)>, StoreError>;
    /// The scorer named `name` without its model (cheap: the model can be large).
    async fn get_view_scorer_info(&self, name: &str) -> Result<Option<ViewScorerInfo>, StoreError>;
    async fn list_view_scorers(&self) -> Result<Vec<ViewScorerInfo>, StoreError>;

    /// A finished piece of a job's work (JSON), kept until the job is deleted.
    async fn save_checkpoint(&self, job_id: &str, key: &str, value: &str)
    -> Result<(), StoreError>;
    async fn load_checkpoint(&self, job_id: &str, key: &str) -> Result<Option<String>, StoreError>;

    /// Cached feature vectors of `model_key` for those of `hashes` that have one.
    async fn cached_features(
        &self,
        model_key: &str,
        hashes: &[String],
    ) -> Result<HashMap<String, Vec<f32>>, StoreError>;
    /// Stores feature vectors (`(sha256, vector)`), replacing any under the same key.
    async fn cache_features(
        &self,
        model_key: &str,
        features: &[(String, Vec<f32>)],
    ) -> Result<(), StoreError>;
}
