//! Background jobs in the core: what kinds exist and how their parameters are checked, the
//! operations of the API (create, get, list, cancel, watch), and how a claimed job is
//! executed. The worker loop that claims jobs is in [`crate::worker`].
//!
//! Kinds:
//! - `features`: `{"image_set_id", "model"}`: extract (and cache) the features of a set.
//!   Resumable: each chunk of pictures is cached as soon as it is computed, so a job resumed
//!   after a restart only extracts what is still missing.
//! - `clustering`: the body of `POST /v1/clusterings`; the result names the run.
//! - `sorting`: the body of `POST /v1/sorting-sessions`; the result names the session.
//! - `trajectory`: the body of `POST /v1/trajectory-jobs`; one `log` event per learning
//!   iteration, the result holds them all with the final command.
//! - `evaluation`: the chapter 5 protocols on an image set ([`super::evaluation`]); the
//!   result is the report.
//! - `view-scores`: the semantic view scores s(I), S(I) of a set's pictures
//!   ([`super::view_selection`]); resumable (Monte Carlo chunks are checkpointed).
//! - `view-scorer`: cross-validated training of a view scorer, stored under its name.

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use futures::Stream;
use serde::Deserialize;
use serde_json::json;

use super::evaluation::EvaluationRequest;
use super::trajectories::SweepRequest;
use super::view_selection::{ViewScorerRequest, ViewScoresRequest};
use super::{ClusterRequest, SortRequest, TrajectoryRequest, Ursa, UrsaError, parse_json};
use crate::model::{Job, JobEvent, Page, PageRequest, RunStatus, new_id, now_rfc3339};
use crate::store::JobFilter;

/// The job kinds accepted by `POST /v1/jobs`.
pub const JOB_KINDS: [&str; 8] = [
    "features",
    "clustering",
    "sorting",
    "evaluation",
    "trajectory",
    "trajectory-sweep",
    "view-scores",
    "view-scorer",
];

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FeaturesJob {
    pub image_set_id: String,
    pub model: String,
}

/// A job's parameters, checked.
#[derive(Debug, Clone)]
pub enum JobSpec {
    Features(FeaturesJob),
    Clustering(ClusterRequest),
    Sorting(SortRequest),
    Evaluation(EvaluationRequest),
    Trajectory(TrajectoryRequest),
    TrajectorySweep(SweepRequest),
    ViewScores(ViewScoresRequest),
    ViewScorer(ViewScorerRequest),
}

impl JobSpec {
    /// Parses `params` for `kind`; errors name the field (`kind`, `params.model`, ...).
    pub fn parse(kind: &str, params: &serde_json::Value) -> Result<JobSpec, UrsaError> {
        let bytes = params.to_string();
        match kind {
            "features" => Ok(JobSpec::Features(parse_json(
                bytes.as_bytes(),
                "params",
                "params.",
            )?)),
            "clustering" => {
                let r: ClusterRequest = parse_json(bytes.as_bytes(), "params", "params.")?;
                r.check_shape().map_err(|e| e.prefixed("params."))?;
                Ok(JobSpec::Clustering(r))
            }
            "sorting" => Ok(JobSpec::Sorting(parse_json(
                bytes.as_bytes(),
                "params",
                "params.",
            )?)),
            "evaluation" => {
                let r: EvaluationRequest = parse_json(bytes.as_bytes(), "params", "params.")?;
                r.check().map_err(|e| e.prefixed("params."))?;
                Ok(JobSpec::Evaluation(r))
            }
            "trajectory" => {
                // Trajectory requests are posted whole to /v1/trajectory-jobs: no prefix.
                let r: TrajectoryRequest = parse_json(bytes.as_bytes(), "body", "")?;
                r.plan()?;
                Ok(JobSpec::Trajectory(r))
            }
            "trajectory-sweep" => {
                let r: SweepRequest = parse_json(bytes.as_bytes(), "body", "")?;
                r.check()?;
                Ok(JobSpec::TrajectorySweep(r))
            }
            "view-scores" => {
                let r: ViewScoresRequest = parse_json(bytes.as_bytes(), "params", "params.")?;
                r.check().map_err(|e| e.prefixed("params."))?;
                Ok(JobSpec::ViewScores(r))
            }
            "view-scorer" => {
                let r: ViewScorerRequest = parse_json(bytes.as_bytes(), "params", "params.")?;
                r.check().map_err(|e| e.prefixed("params."))?;
                Ok(JobSpec::ViewScorer(r))
            }
            other => Err(UrsaError::invalid(
                "kind",
                format!(
                    "unknown job kind '{other}', expected one of {}",
                    JOB_KINDS.join(", ")
                ),
            )),
        }
    }
}

/// A trajectory or view-selection request without a seed gets one now, stored with the job,
/// so that a job rerun after a restart computes exactly what it would have computed.
fn pin_seed(kind: &str, mut params: serde_json::Value) -> serde_json::Value {
    let request = match kind {
        "trajectory" | "view-scores" | "view-scorer" => Some(&mut params),
        "trajectory-sweep" => params.get_mut("request"),
        _ => None,
    };
    if let Some(serde_json::Value::Object(r)) = request
        && r.get("seed").is_none_or(|s| s.is_null())
    {
        r.insert("seed".into(), json!(rand::random::<u32>()));
    }
    params
}

/// What running work sees of its job: where to report progress and whether to stop.
/// Cheap to clone; safe to use from blocking code.
#[derive(Clone)]
pub struct JobContext {
    pub job_id: String,
    stop: Arc<AtomicBool>,
    /// A synchronous request's deadline (jobs have none).
    deadline: Option<super::budget::Deadline>,
    progress: Arc<tokio::sync::watch::Sender<(f64, String)>>,
    /// Structured events that must all be kept (one per learning iteration), unthrottled.
    log: tokio::sync::mpsc::UnboundedSender<serde_json::Value>,
}

/// The worker's ends of a [`JobContext`]'s channels.
pub struct JobChannels {
    pub progress: tokio::sync::watch::Receiver<(f64, String)>,
    pub log: tokio::sync::mpsc::UnboundedReceiver<serde_json::Value>,
}

impl JobContext {
    pub fn new(job_id: &str) -> (JobContext, JobChannels) {
        let (tx, rx) = tokio::sync::watch::channel((0.0, String::new()));
        let (log_tx, log_rx) = tokio::sync::mpsc::unbounded_channel();
        (
            JobContext {
                job_id: job_id.to_string(),
                stop: Arc::new(AtomicBool::new(false)),
                deadline: None,
                progress: Arc::new(tx),
                log: log_tx,
            },
            JobChannels {
                progress: rx,
                log: log_rx,
            },
        )
    }

    /// Records a structured event in the job's log (every one is kept).
    pub fn log(&self, data: serde_json::Value) {
        let _ = self.log.send(data);
    }

    /// A context that nobody watches and that never stops by itself (local tools, tests).
    pub fn detached() -> JobContext {
        JobContext::new("").0
    }

    /// A synchronous request's context: nobody watches it, and it stops at `deadline`.
    pub fn with_deadline(deadline: super::budget::Deadline) -> JobContext {
        JobContext {
            deadline: Some(deadline),
            ..JobContext::detached()
        }
    }

    /// The request's deadline, if it has one.
    pub fn deadline(&self) -> Option<&super::budget::Deadline> {
        self.deadline.as_ref()
    }

    /// The handle the pure modules poll ([`crate::work::Stop`]): set by cancellation and by
    /// the deadline.
    pub fn interrupt(&self) -> crate::work::Stop {
        crate::work::Stop::new(self.stop.clone(), self.deadline.map(|d| d.at))
    }

    /// `e` explained by the deadline when the deadline stopped the work.
    pub fn explain(&self, e: UrsaError) -> UrsaError {
        match &self.deadline {
            Some(d) => d.explain(e),
            None => e,
        }
    }

    /// Records progress; the worker writes the latest value to the store periodically.
    pub fn report(&self, fraction: f64, message: impl Into<String>) {
        let _ = self
            .progress
            .send((fraction.clamp(0.0, 1.0), message.into()));
    }

    /// True once cancellation was requested (or the worker lost its lease or is stopping).
    pub fn should_stop(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
            || self
                .deadline
                .is_some_and(|d| std::time::Instant::now() >= d.at)
    }

    pub fn stop(&self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

/// Wait between polls of a watched job's event log.
const WATCH_POLL: Duration = Duration::from_millis(200);

impl Ursa {
    pub async fn create_job(
        &self,
        kind: &str,
        params: serde_json::Value,
    ) -> Result<Job, UrsaError> {
        match JobSpec::parse(kind, &params)? {
            JobSpec::Features(f) => {
                self.get_image_set_meta(&f.image_set_id).await?;
                self.known_model(&f.model, "params.model")?;
            }
            JobSpec::Sorting(r) => {
                self.get_image_set_meta(&r.image_set_id).await?;
            }
            JobSpec::Evaluation(r) => {
                self.get_image_set_meta(&r.image_set_id).await?;
            }
            JobSpec::ViewScores(r) => {
                self.get_image_set_meta(&r.image_set_id).await?;
                self.known_model(&r.pipeline.model, "params.pipeline.model")?;
            }
            JobSpec::ViewScorer(r) => {
                self.get_image_set_meta(&r.image_set_id).await?;
                self.known_model(&r.pipeline.model, "params.pipeline.model")?;
                for (i, p) in r.evaluation_pipelines.iter().enumerate() {
                    self.known_model(&p.model, &format!("params.evaluation_pipelines[{i}].model"))?;
                }
            }
            JobSpec::Clustering(r) => {
                // A job has no deadline, but it has the memory budget: refused now, not
                // failed later. (Image sets are checked when their features are known.)
                if let Some(id) = r.dataset_id.as_deref() {
                    let meta = self
                        .get_dataset_meta(id)
                        .await
                        .map_err(|e| e.prefixed("params."))?;
                    let (algorithm, _) =
                        r.resolve(meta.n_items).map_err(|e| e.prefixed("params."))?;
                    self.admit_clustering(
                        &algorithm,
                        meta.n_items,
                        meta.n_features,
                        &JobContext::detached(),
                    )?;
                }
            }
            JobSpec::Trajectory(r) => {
                let plan = r.plan()?;
                self.admit_learning(&plan, 1)?;
            }
            JobSpec::TrajectorySweep(r) => {
                let plan = r.check()?;
                self.admit_learning(&plan, rayon::current_num_threads())?;
            }
        }
        let params = pin_seed(kind, params);
        let job = Job {
            id: new_id(),
            kind: kind.to_string(),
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
        };
        self.store.insert_job(&job).await?;
        self.job_wake.notify_one();
        tracing::info!(id = %job.id, kind, "job queued");
        Ok(job)
    }

    /// Rejects a model name the registry does not know, naming `field`.
    fn known_model(&self, model: &str, field: &str) -> Result<(), UrsaError> {
        self.models
            .info(model)
            .map(|_| ())
            .map_err(|e| match UrsaError::from(e) {
                UrsaError::InvalidArgument { message, .. } => UrsaError::invalid(field, message),
                other => other,
            })
    }

    pub async fn get_job(&self, id: &str) -> Result<Job, UrsaError> {
        self.store
            .get_job(id)
            .await?
            .ok_or_else(|| UrsaError::not_found("job", id))
    }

    pub async fn list_jobs(
        &self,
        filter: JobFilter,
        page: PageRequest,
    ) -> Result<Page<Job>, UrsaError> {
        Ok(self.store.list_jobs(&filter, &page).await?)
    }

    /// Cancels a queued job, or asks the worker of a running one to stop. Idempotent; a job
    /// that already ended is returned unchanged.
    pub async fn cancel_job(&self, id: &str) -> Result<Job, UrsaError> {
        self.store
            .request_cancel(id)
            .await?
            .ok_or_else(|| UrsaError::not_found("job", id))
    }

    /// Events of a job after `after_seq`, then new ones as they happen; the stream ends after
    /// the job's final status event. Both SSE and gRPC watchers use it. With `kind`, a job of
    /// another kind is not found (the trajectory routes stream trajectory jobs only).
    pub async fn watch_job(
        &self,
        id: &str,
        kind: Option<&'static str>,
        after_seq: u64,
    ) -> Result<impl Stream<Item = Result<JobEvent, UrsaError>> + Send + use<>, UrsaError> {
        let job = self.get_job(id).await?;
        if let Some(kind) = kind
            && job.kind != kind
        {
            return Err(UrsaError::not_found(kind, id));
        }
        struct State {
            ursa: Ursa,
            id: String,
            after: u64,
            buffer: VecDeque<JobEvent>,
            done: bool,
        }
        let state = State {
            ursa: self.clone(),
            id: id.to_string(),
            after: after_seq,
            buffer: VecDeque::new(),
            done: false,
        };
        let stopping = self.stopping.subscribe();
        Ok(futures::stream::unfold(state, move |mut s| {
            let mut stopping = stopping.clone();
            async move {
                loop {
                    if let Some(event) = s.buffer.pop_front() {
                        s.after = event.seq;
                        return Some((Ok(event), s));
                    }
                    if s.done {
                        return None;
                    }
                    // Read the status before the events: if it is final now, the events read
                    // next include its final event, and the stream can end after them.
                    let terminal = match s.ursa.store.get_job(&s.id).await {
                        Ok(Some(job)) => job.status.is_terminal(),
                        Ok(None) => true,
                        Err(e) => {
                            s.done = true;
                            return Some((Err(e.into()), s));
                        }
                    };
                    match s.ursa.store.job_events(&s.id, s.after, 256).await {
                        Ok(events) => s.buffer.extend(events),
                        Err(e) => {
                            s.done = true;
                            return Some((Err(e.into()), s));
                        }
                    }
                    if terminal {
                        s.done = true;
                    } else if s.buffer.is_empty() {
                        tokio::select! {
                            _ = tokio::time::sleep(WATCH_POLL) => {}
                            _ = async { let _ = stopping.wait_for(|&stop| stop).await; } => {
                                // The server is stopping: a final event, then the end of the
                                // stream, so that shutdown does not wait for the watcher.
                                s.done = true;
                                let event = JobEvent {
                                    seq: s.after,
                                    at: now_rfc3339(),
                                    kind: "shutdown".into(),
                                    data: json!({
                                        "reason": "the server is shutting down; reconnect (with Last-Event-ID) to resume watching"
                                    }),
                                };
                                return Some((Ok(event), s));
                            }
                        }
                    }
                }
            }
        }))
    }

    /// Runs a claimed job to its result. Errors are the job's failure message.
    pub async fn execute_job(
        &self,
        job: &Job,
        ctx: &JobContext,
    ) -> Result<serde_json::Value, UrsaError> {
        match JobSpec::parse(&job.kind, &job.params)? {
            JobSpec::Features(f) => {
                let images = self.get_image_set(&f.image_set_id).await?.images;
                let out = self.features_with_progress(&images, &f.model, ctx).await?;
                Ok(json!({
                    "image_set_id": f.image_set_id,
                    "model": f.model,
                    "features": out.summary,
                }))
            }
            JobSpec::Clustering(request) => {
                ctx.report(0.0, "clustering");
                let run = self.create_clustering_with(request, ctx).await?;
                Ok(
                    json!({"clustering_id": run.id, "metrics": run.metrics, "features": run.features}),
                )
            }
            JobSpec::Sorting(request) => {
                let session = self.create_sorting_session_with(request, ctx).await?;
                Ok(json!({"sorting_session_id": session.id, "metrics": session.metrics}))
            }
            JobSpec::Evaluation(request) => Ok(json!(self.evaluate_sorting(&request, ctx).await?)),
            JobSpec::Trajectory(request) => {
                let ctx = ctx.clone();
                let permit = self.compute_permit().await?;
                permit
                    .run("trajectory", move || {
                        super::trajectories::run_trajectory(&request, &ctx)
                    })
                    .await?
            }
            JobSpec::TrajectorySweep(request) => {
                let ctx = ctx.clone();
                let permit = self.compute_permit().await?;
                permit
                    .run("sweep", move || {
                        super::trajectories::run_sweep(&request, &ctx)
                    })
                    .await?
            }
            JobSpec::ViewScores(request) => self.compute_view_scores(&request, ctx).await,
            JobSpec::ViewScorer(request) => self.train_view_scorer(&request, ctx).await,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parameters_are_checked_per_kind_and_errors_name_the_field() {
        let field = |kind: &str, params: serde_json::Value| match JobSpec::parse(kind, &params) {
            Err(UrsaError::InvalidArgument { field, .. }) => field,
            Err(e) => panic!("{e}"),
            Ok(_) => "ok".into(),
        };
        assert_eq!(field("nope", json!({})), "kind");
        assert_eq!(field("features", json!({"image_set_id": "s"})), "params");
        assert_eq!(
            field("features", json!({"image_set_id": "s", "model": 3})),
            "params.model"
        );
        assert_eq!(
            field("features", json!({"image_set_id": "s", "model": "m"})),
            "ok"
        );
        assert_eq!(
            field(
                "clustering",
                json!({"dataset_id": "d", "algorithm": "kmeans", "k": 0})
            ),
            "params.k"
        );
    }

    #[test]
    fn a_context_carries_progress_and_the_stop_flag() {
        let (ctx, rx) = JobContext::new("j");
        ctx.report(1.5, "almost");
        assert_eq!(*rx.progress.borrow(), (1.0, "almost".to_string()));
        assert!(!ctx.should_stop());
        ctx.clone().stop();
        assert!(ctx.should_stop());
    }
}
