//! The resources ursa keeps, as plain data shared by the core, the store and the transports.
//!
//! These structs are also the JSON bodies of the HTTP API (a deliberate choice: the resource
//! *is* its representation, so a field added here appears in the API, and gRPC converts from
//! the same struct). Request types with validation live in [`crate::service`].

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::metrics::Scores;

/// Summary of a numeric dataset, without its data.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct DatasetMeta {
    pub id: String,
    pub name: String,
    pub n_items: usize,
    pub n_features: usize,
    pub feature_names: Vec<String>,
    pub has_labels: bool,
    pub created_at: String,
}

/// A dataset with its data: `features` is row-major, `n_items x n_features`.
#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    pub meta: DatasetMeta,
    pub features: Vec<f64>,
    pub labels: Option<Vec<String>>,
    pub object_ids: Option<Vec<String>>,
}

/// Life cycle of a run, as experiment trackers name it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum RunStatus {
    Queued,
    Running,
    Finished,
    Failed,
    Cancelled,
    Interrupted,
}

impl RunStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            RunStatus::Queued => "queued",
            RunStatus::Running => "running",
            RunStatus::Finished => "finished",
            RunStatus::Failed => "failed",
            RunStatus::Cancelled => "cancelled",
            RunStatus::Interrupted => "interrupted",
        }
    }

    pub const ALL: [RunStatus; 6] = [
        RunStatus::Queued,
        RunStatus::Running,
        RunStatus::Finished,
        RunStatus::Failed,
        RunStatus::Cancelled,
        RunStatus::Interrupted,
    ];

    pub fn parse(s: &str) -> Option<RunStatus> {
        RunStatus::ALL.into_iter().find(|st| st.as_str() == s)
    }
}

/// What a background job does; the one table of the kinds' names (the parameters and the
/// execution of each kind are [`crate::service::jobs::JobSpec`]'s).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "kebab-case")]
pub enum JobKind {
    Features,
    Clustering,
    Sorting,
    Evaluation,
    Trajectory,
    TrajectorySweep,
    ViewScores,
    ViewScorer,
    LocalizationDataset,
}

impl JobKind {
    pub const ALL: [JobKind; 9] = [
        JobKind::Features,
        JobKind::Clustering,
        JobKind::Sorting,
        JobKind::Evaluation,
        JobKind::Trajectory,
        JobKind::TrajectorySweep,
        JobKind::ViewScores,
        JobKind::ViewScorer,
        JobKind::LocalizationDataset,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            JobKind::Features => "features",
            JobKind::Clustering => "clustering",
            JobKind::Sorting => "sorting",
            JobKind::Evaluation => "evaluation",
            JobKind::Trajectory => "trajectory",
            JobKind::TrajectorySweep => "trajectory-sweep",
            JobKind::ViewScores => "view-scores",
            JobKind::ViewScorer => "view-scorer",
            JobKind::LocalizationDataset => "localization-dataset",
        }
    }

    pub fn parse(s: &str) -> Option<JobKind> {
        JobKind::ALL.into_iter().find(|k| k.as_str() == s)
    }

    /// The names, for error messages: `features, clustering, ...`.
    pub fn names() -> String {
        JobKind::ALL.map(JobKind::as_str).join(", ")
    }
}

impl std::fmt::Display for JobKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The parameters a run or sorting session used, defaults and seed resolved: exactly what
/// ran. Which are set depends on the algorithm (K-means and its variants: `n_init`,
/// `max_iter`, `tol`, `seed`, `precision`, and `standardize` or `exponent`; agglomerative:
/// `linkage`, `standardize`; MVEC: `views`, `models`, `draws`, `seed`, `consensus`,
/// `partitions`; GDL: `neighbours`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ResolvedParams {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub n_init: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_iter: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tol: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// K-means distance precision: single or double.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub precision: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub standardize: Option<bool>,
    /// Gap-Ratio weights' exponent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub exponent: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub linkage: Option<String>,
    /// MVEC: what the views are (models, pictures, all).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub views: Option<String>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub models: Vec<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub draws: Option<u64>,
    /// MVEC: how the partitions are combined.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub consensus: Option<String>,
    /// MVEC: partitions in the ensemble.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub partitions: Option<usize>,
    /// GDL, JULE: neighbours of each picture or row in the graph.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub neighbours: Option<usize>,
    /// JULE's training and merging parameters.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub jule: Option<JuleResolved>,
}

/// The parameters of a JULE run besides `neighbours` and `seed`, defaults filled in.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct JuleResolved {
    pub eta: f64,
    pub epochs: usize,
    pub batch: usize,
    pub learning_rate: f64,
    pub gamma: f64,
    pub margin: f64,
    pub negatives: String,
    pub affine_clusters: usize,
    pub retrain: bool,
    /// dmvc: mvnet, mvnet-fix, cc or views.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub variant: Option<String>,
}

impl JuleResolved {
    pub fn of(p: &crate::cluster::jule::JuleParams) -> JuleResolved {
        JuleResolved {
            eta: p.eta,
            epochs: p.epochs,
            batch: p.batch,
            learning_rate: p.learning_rate,
            gamma: p.gamma,
            margin: p.margin,
            negatives: p.negatives.name().to_string(),
            affine_clusters: p.affine_clusters,
            retrain: p.retrain,
            variant: None,
        }
    }
}

/// A persisted clustering run: parameters (defaults and seed resolved), result and timings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct ClusteringRun {
    pub id: String,
    /// What was clustered: a numeric dataset, or an image set through a model's features.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub dataset_id: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub image_set_id: Option<String>,
    /// How the features of an image set were obtained.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub features: Option<FeatureSummary>,
    pub algorithm: String,
    pub k: usize,
    pub status: RunStatus,
    /// The resolved parameters, exactly what ran.
    pub params: ResolvedParams,
    pub assignments: Vec<usize>,
    /// Present when the dataset has labels.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    #[schema(value_type = Option<Object>)]
    pub metrics: Option<Scores>,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub weights: Option<Vec<f64>>,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub centroids: Option<Vec<Vec<f64>>>,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub inertia: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub n_iter: Option<usize>,
    /// How the graph merging went (gdl, jule).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    #[schema(value_type = Option<Object>)]
    pub merging: Option<crate::cluster::dispatch::MergeReport>,
    /// The network a jule run learned and its embedding of the rows, in the blob store.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub learned: Option<LearnedNetwork>,
    /// Wall time of each phase in milliseconds (`load`, `cluster`, `metrics`, `total`).
    pub timings_ms: BTreeMap<String, f64>,
    pub created_at: String,
}

/// Where a deep clustering run keeps what it learned: blobs named by their SHA-256.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct LearnedNetwork {
    /// The layer widths of each MLP of the network, input first (one MLP for jule; one
    /// per model and the output MLP for dmvc's MVnet).
    pub dims: Vec<Vec<usize>>,
    /// The weights ([`crate::cluster::network::Snapshot`] as JSON).
    pub network_sha256: String,
    /// The embedding of every row, `rows x dim` little-endian f32 in an `.npy` file.
    pub embedding_sha256: String,
    pub embedding_dim: usize,
}

/// The features behind a clustering of an image set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct FeatureSummary {
    pub model: String,
    /// Model name and start of the ONNX file's SHA-256: exactly which network.
    pub model_key: String,
    pub dim: usize,
    /// Pictures whose features came from the cache, and those run through the network now.
    pub n_cached: usize,
    pub n_extracted: usize,
    /// Throughput of this extraction, decode to features (absent when all were cached).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub images_per_s: Option<f64>,
}

/// A page of a listing, newest first, with the token of the next page.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Page<T> {
    pub items: Vec<T>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub next_page_token: Option<String>,
}

/// Which page to list: at most `limit` items older than `after` (an opaque token).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct PageRequest {
    pub limit: usize,
    pub after: Option<i64>,
}

/// Current time as RFC 3339 with milliseconds, UTC.
pub fn now_rfc3339() -> String {
    humantime::format_rfc3339_millis(std::time::SystemTime::now()).to_string()
}

/// A fresh opaque id.
pub fn new_id() -> String {
    uuid::Uuid::new_v4().simple().to_string()
}

/// Summary of an image set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct ImageSetMeta {
    pub id: String,
    pub name: String,
    pub n_images: usize,
    pub created_at: String,
}

/// The camera view of a picture: an index into a set of views, or angles on the half-sphere.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(untagged)]
pub enum View {
    Index(u32),
    Angles {
        theta_deg: f64,
        phi_deg: f64,
        /// The view's azimuth in its object's own frame, common to every scene of the
        /// object (a turntable's angle), when it is known. With it, scorer training can use
        /// every picture of an object as a reference view (`ViewCatalog::training_layouts`).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        object_azimuth_deg: Option<f64>,
    },
}

/// What is known about one picture besides its pixels (all optional).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ImageMetadata {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub object_id: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub view: Option<View>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scene: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub condition: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub label: Option<String>,
    /// The sample of a stereo localisation dataset the picture belongs to (its labels are
    /// the dataset's `labels.jsonl` line of that sample).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sample_id: Option<u64>,
    /// The camera of the rig that took it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera: Option<String>,
    /// What it shows: `robot-tool`, `robot`, `background`, `robot-background`, `robot-free`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kind: Option<String>,
}

/// One stored picture: where its bytes are (`sha256` in the blob store) and what it shows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct ImageRecord {
    pub id: String,
    pub image_set_id: String,
    /// Order in the set, from 0.
    pub position: usize,
    pub file_name: String,
    pub sha256: String,
    pub format: String,
    pub width: u32,
    pub height: u32,
    pub bytes: usize,
    #[serde(flatten)]
    pub metadata: ImageMetadata,
}

/// An image set with its pictures, in order.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct ImageSet {
    #[serde(flatten)]
    pub meta: ImageSetMeta,
    pub images: Vec<ImageRecord>,
}

/// A background job: long work with progress, cancellation and a lease (see `jobs`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct Job {
    pub id: String,
    pub kind: JobKind,
    pub status: RunStatus,
    /// The request, write-once.
    pub params: serde_json::Value,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub result: Option<serde_json::Value>,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub error: Option<String>,
    /// Fraction done, 0 to 1, and what is happening.
    pub progress: f64,
    pub message: String,
    pub cancel_requested: bool,
    /// Times a worker claimed it (more than 1: it was resumed after a lost lease).
    pub attempts: u32,
    pub created_at: String,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub started_at: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub finished_at: Option<String>,
    /// The `x-request-id` of the request that queued it: its worker logs under it.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub request_id: Option<String>,
    /// The job this one helps: a child of a sharded job computes pieces of its parent's
    /// work, and has no result of its own.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub parent_id: Option<String>,
}

impl Job {
    /// A new queued job: nothing run yet.
    pub fn queued(
        id: String,
        kind: JobKind,
        params: serde_json::Value,
        request_id: Option<String>,
        parent_id: Option<String>,
    ) -> Job {
        Job {
            id,
            kind,
            status: RunStatus::Queued,
            params,
            result: None,
            error: None,
            progress: 0.0,
            message: String::new(),
            cancel_requested: false,
            attempts: 0,
            created_at: now_rfc3339(),
            started_at: None,
            finished_at: None,
            request_id,
            parent_id,
        }
    }
}

/// One entry of a job's append-only event log; `seq` is the resume point of watchers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct JobEvent {
    pub seq: u64,
    pub at: String,
    /// `status`, `progress` or `log`.
    pub kind: String,
    pub data: serde_json::Value,
}

impl RunStatus {
    /// Finished, failed or cancelled: nothing more will happen.
    pub fn is_terminal(self) -> bool {
        matches!(
            self,
            RunStatus::Finished | RunStatus::Failed | RunStatus::Cancelled
        )
    }
}

/// A trained view scorer as listed (`GET /v1/view-scorers`); the scorer itself (weights or
/// reference scenes) is stored beside it and loaded only to score.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct ViewScorerInfo {
    pub name: String,
    /// knn or mlp.
    pub kind: String,
    /// The feature extractor whose features of the reference view the scorer reads.
    pub model: String,
    /// Training set, parameters, the cross-validated evaluation, the job that trained it.
    pub summary: serde_json::Value,
    pub created_at: String,
}

/// A sorting decision for the objects of an image set: which bin each object goes to.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct SortingSession {
    pub id: String,
    pub image_set_id: String,
    /// single-view, mvec-pictures, mvec-models, mvec-all or dmvc.
    pub method: String,
    pub n_bins: usize,
    /// The resolved parameters (models, draws, seed), exactly what ran.
    pub params: ResolvedParams,
    pub objects: Vec<ObjectDecision>,
    // Skipped when empty (a session always has bins) so that the HTTP face can flatten a
    // session and send its own `bins`, with the medoids' addresses, in their place.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub bins: Vec<BinSummary>,
    /// Against the objects' labels, when every object has one.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    #[schema(value_type = Option<Object>)]
    pub metrics: Option<Scores>,
    pub features: Vec<FeatureSummary>,
    /// Partitions behind the consensus (1 for single-view and dmvc).
    pub partitions: u32,
    pub timings_ms: BTreeMap<String, f64>,
    pub created_at: String,
    /// The deep clustering run a dmvc session made (its network assigns newcomers).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub clustering_id: Option<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct ObjectDecision {
    pub object_id: String,
    pub bin: usize,
    /// Mean co-association with its bin mates minus that with the next-best bin (MVEC), the
    /// share of its pictures in its bin minus that in the next-best bin (dmvc), or the
    /// silhouette (single view, and dmvc objects seen once); in [-1, 1].
    pub confidence: f64,
    pub ambiguous: bool,
    pub n_pictures: usize,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub label: Option<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct BinSummary {
    pub bin: usize,
    /// The bin's representative picture (its medoid in the first model's features).
    pub medoid_image_id: String,
    pub object_ids: Vec<String>,
    /// The label most of the bin's labelled objects carry (ties to the first in
    /// alphabetical order); none when none of them has a label.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub majority_label: Option<String>,
}

/// What a token lets its holder do; each scope includes the ones before it.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize, utoipa::ToSchema,
)]
#[serde(rename_all = "lowercase")]
pub enum Scope {
    /// Read everything.
    Read,
    /// Also create and run: uploads, clusterings, sorting, jobs and their cancellation.
    Write,
    /// Also delete, and manage tokens.
    Admin,
}

impl Scope {
    pub fn as_str(self) -> &'static str {
        match self {
            Scope::Read => "read",
            Scope::Write => "write",
            Scope::Admin => "admin",
        }
    }

    pub fn parse(text: &str) -> Option<Scope> {
        match text {
            "read" => Some(Scope::Read),
            "write" => Some(Scope::Write),
            "admin" => Some(Scope::Admin),
            _ => None,
        }
    }
}

/// An API token as listed: never its secret.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct ApiToken {
    /// The token's public part (`ursa_<id>_<secret>`).
    pub id: String,
    pub name: String,
    pub scope: Scope,
    pub created_at: String,
}
