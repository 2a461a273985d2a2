//! What jobs produce, typed: each kind's result ([`JobResult`]) and the data of the events
//! of a job's log ([`EventData`]). The store keeps both as JSON (these types are what it
//! holds); the faces read them through these types, so that the gRPC face can say in its
//! messages what they hold.

use serde::{Deserialize, Serialize};

use super::UrsaError;
use super::evaluation::EvaluationReport;
use super::trajectories::TrajectoryOutcome;
use super::view_selection::{PictureScore, PipelineSpec, SelectionReport, SelectorRow};
use crate::cluster::jule::PeriodReport;
use crate::metrics::Scores;
use crate::model::{FeatureSummary, JobEvent, JobKind, RunStatus, ViewScorerInfo};
use crate::trajopt::sweep::{Grid, SweepRow};
use crate::trajopt::{IterationReport, LearnParams};

/// The result of a `features` job.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FeaturesResult {
    pub image_set_id: String,
    pub model: String,
    pub features: FeatureSummary,
}

/// The result of a `clustering` job: the stored run it made.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ClusteringResult {
    pub clustering_id: String,
    #[serde(default)]
    pub metrics: Option<Scores>,
    #[serde(default)]
    pub features: Option<FeatureSummary>,
}

/// The result of a `sorting` job: the stored session it made.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SortingResult {
    pub sorting_session_id: String,
    #[serde(default)]
    pub metrics: Option<Scores>,
}

/// The result of a `trajectory` job.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrajectoryResult {
    pub robot: String,
    /// The learner's parameters, defaults resolved: exactly what ran.
    pub params: LearnParams,
    pub iterations: Vec<IterationReport>,
    #[serde(flatten)]
    pub outcome: TrajectoryOutcome,
}

/// The result of a `trajectory-sweep` job: one row per grid combination.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SweepResult {
    pub robot: String,
    pub seed: u64,
    pub params: LearnParams,
    pub grid: Grid,
    pub rows: Vec<SweepRow>,
    pub wall_s: f64,
}

/// The result of a `view-scores` job: the semantic view scores of every picture.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ViewScoresResult {
    pub image_set_id: String,
    pub pipeline: PipelineSpec,
    pub problems: u64,
    pub mean_problem_size: f64,
    pub problems_per_s: f64,
    pub seed: u64,
    pub pictures: Vec<PictureScore>,
}

/// The result of a `view-scorer` job: the stored scorer and its cross-validation.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ViewScorerResult {
    pub scorer: ViewScorerInfo,
    pub report: SelectionReport,
}

/// A finished job's result, one variant per [`JobKind`].
#[derive(Debug, Clone)]
pub enum JobResult {
    Features(FeaturesResult),
    Clustering(ClusteringResult),
    Sorting(SortingResult),
    Evaluation(EvaluationReport),
    Trajectory(Box<TrajectoryResult>),
    TrajectorySweep(SweepResult),
    ViewScores(ViewScoresResult),
    ViewScorer(Box<ViewScorerResult>),
    LocalizationDataset(Box<super::localization::LocalizationDatasetResult>),
}

impl JobResult {
    pub fn kind(&self) -> JobKind {
        match self {
            JobResult::Features(_) => JobKind::Features,
            JobResult::Clustering(_) => JobKind::Clustering,
            JobResult::Sorting(_) => JobKind::Sorting,
            JobResult::Evaluation(_) => JobKind::Evaluation,
            JobResult::Trajectory(_) => JobKind::Trajectory,
            JobResult::TrajectorySweep(_) => JobKind::TrajectorySweep,
            JobResult::ViewScores(_) => JobKind::ViewScores,
            JobResult::ViewScorer(_) => JobKind::ViewScorer,
            JobResult::LocalizationDataset(_) => JobKind::LocalizationDataset,
        }
    }

    /// The result as the store keeps it.
    pub fn to_json(&self) -> Result<serde_json::Value, UrsaError> {
        let value = match self {
            JobResult::Features(r) => serde_json::to_value(r),
            JobResult::Clustering(r) => serde_json::to_value(r),
            JobResult::Sorting(r) => serde_json::to_value(r),
            JobResult::Evaluation(r) => serde_json::to_value(r),
            JobResult::Trajectory(r) => serde_json::to_value(r),
            JobResult::TrajectorySweep(r) => serde_json::to_value(r),
            JobResult::ViewScores(r) => serde_json::to_value(r),
            JobResult::ViewScorer(r) => serde_json::to_value(r),
            JobResult::LocalizationDataset(r) => serde_json::to_value(r),
        };
        value.map_err(|e| UrsaError::Internal(format!("job result: {e}")))
    }

    /// Reads back a stored result of a job of `kind`.
    pub fn from_json(kind: JobKind, value: &serde_json::Value) -> Result<JobResult, UrsaError> {
        fn read<T: serde::de::DeserializeOwned>(
            kind: JobKind,
            value: &serde_json::Value,
        ) -> Result<T, UrsaError> {
            T::deserialize(value)
                .map_err(|e| UrsaError::Internal(format!("stored result of a {kind} job: {e}")))
        }
        Ok(match kind {
            JobKind::Features => JobResult::Features(read(kind, value)?),
            JobKind::Clustering => JobResult::Clustering(read(kind, value)?),
            JobKind::Sorting => JobResult::Sorting(read(kind, value)?),
            JobKind::Evaluation => JobResult::Evaluation(read(kind, value)?),
            JobKind::Trajectory => JobResult::Trajectory(Box::new(read(kind, value)?)),
            JobKind::TrajectorySweep => JobResult::TrajectorySweep(read(kind, value)?),
            JobKind::ViewScores => JobResult::ViewScores(read(kind, value)?),
            JobKind::ViewScorer => JobResult::ViewScorer(Box::new(read(kind, value)?)),
            JobKind::LocalizationDataset => {
                JobResult::LocalizationDataset(Box::new(read(kind, value)?))
            }
        })
    }
}

/// A change of a job's status, as its event records it.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct StatusChange {
    /// The attempt that starts (running events).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub attempt: Option<u32>,
    /// The worker that claimed it (running events).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub worker: Option<String>,
    /// How the previous attempt ended, when it did not end by itself (`lost`: the process
    /// died or lost its lease).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub previous_attempt: Option<String>,
    /// Why the status changed, when something else than the work decided it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    /// Why it failed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

/// What one event of a job's log says.
#[derive(Debug, Clone)]
pub enum EventData {
    Status {
        status: RunStatus,
        change: StatusChange,
        /// The result, on the finished event.
        result: Option<Box<JobResult>>,
    },
    Progress {
        progress: f64,
        message: String,
    },
    /// A line of the log (`cancellation requested`).
    Note(String),
    /// One learning iteration of a trajectory job.
    Iteration(IterationReport),
    /// One finished combination of a sweep.
    SweepRow(SweepRow),
    /// One cross-validation fold of a view-scorer job.
    ScorerFold {
        fold: usize,
        rows: Vec<SelectorRow>,
    },
    /// The server is stopping; the watcher should reconnect.
    Shutdown(String),
    /// A finished period of a deep-clustering run.
    JulePeriod(PeriodEvent),
}

/// A finished JULE period of a clustering job, as its log records it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PeriodEvent {
    /// `jule`, or `dmvc` and the stage.
    pub stage: String,
    /// Periods the stage plans, and the epochs of each.
    pub periods: usize,
    pub epochs: usize,
    pub report: PeriodReport,
}

impl EventData {
    /// Reads an event of a job of `kind`.
    pub fn of(kind: JobKind, event: &JobEvent) -> Result<EventData, UrsaError> {
        let corrupt = |e: serde_json::Error| {
            UrsaError::Internal(format!("event {} of a {kind} job: {e}", event.seq))
        };
        let d = &event.data;
        let text = |key: &str| d.get(key).and_then(|v| v.as_str()).map(str::to_string);
        Ok(match event.kind.as_str() {
            "status" => {
                let status = text("status")
                    .as_deref()
                    .and_then(RunStatus::parse)
                    .ok_or_else(|| {
                        UrsaError::Internal(format!("event {}: no status", event.seq))
                    })?;
                let change = StatusChange::deserialize(d).map_err(corrupt)?;
                let result = d
                    .get("result")
                    .filter(|r| !r.is_null())
                    .map(|r| JobResult::from_json(kind, r).map(Box::new))
                    .transpose()?;
                EventData::Status {
                    status,
                    change,
                    result,
                }
            }
            "progress" => EventData::Progress {
                progress: d.get("progress").and_then(|v| v.as_f64()).unwrap_or(0.0),
                message: text("message").unwrap_or_default(),
            },
            "shutdown" => EventData::Shutdown(text("reason").unwrap_or_default()),
            _ => {
                if let Some(it) = d.get("iteration") {
                    EventData::Iteration(IterationReport::deserialize(it).map_err(corrupt)?)
                } else if let Some(p) = d.get("jule_period") {
                    EventData::JulePeriod(PeriodEvent::deserialize(p).map_err(corrupt)?)
                } else if let Some(row) = d.get("row") {
                    EventData::SweepRow(SweepRow::deserialize(row).map_err(corrupt)?)
                } else if let (Some(fold), Some(rows)) = (d.get("fold"), d.get("rows")) {
                    EventData::ScorerFold {
                        fold: fold.as_u64().unwrap_or(0) as usize,
                        rows: Vec::deserialize(rows).map_err(corrupt)?,
                    }
                } else {
                    EventData::Note(text("message").unwrap_or_else(|| d.to_string()))
                }
            }
        })
    }
}
