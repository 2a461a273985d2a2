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
//! - `localization-dataset`: the body of `POST /v1/localization-datasets`: stereo pictures
//!   of the simulated robot holding a tool, labelled ([`super::localization`]); resumable.

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use futures::Stream;
use serde::{Deserialize, Serialize};
use serde_json::json;

use super::evaluation::EvaluationRequest;
use super::job_records::{ClusteringResult, FeaturesResult, JobResult, SortingResult};
use super::localization::LocalizationDatasetRequest;
use super::trajectories::SweepRequest;
use super::view_selection::{ViewScorerRequest, ViewScoresRequest};
use super::{ClusterRequest, SortRequest, TrajectoryRequest, Ursa, UrsaError, parse_json};
use crate::model::{Job, JobEvent, JobKind, Page, PageRequest, new_id, now_rfc3339};
use crate::store::JobFilter;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FeaturesJob {
    pub image_set_id: String,
    pub model: String,
}

/// A job's parameters, one variant per [`JobKind`] (as mini-redis's `Command`): it owns the
/// parsing and checks of its parameters, its admission and, in [`Ursa::execute_job`], its
/// execution. Both faces build one and hand it to [`Ursa::submit_job`].
#[derive(Debug, Clone, PartialEq)]
pub enum JobSpec {
    Features(FeaturesJob),
    Clustering(ClusterRequest),
    Sorting(SortRequest),
    Evaluation(EvaluationRequest),
    Trajectory(TrajectoryRequest),
    TrajectorySweep(SweepRequest),
    ViewScores(ViewScoresRequest),
    ViewScorer(ViewScorerRequest),
    LocalizationDataset(LocalizationDatasetRequest),
}

impl JobSpec {
    pub fn kind(&self) -> JobKind {
        match self {
            JobSpec::Features(_) => JobKind::Features,
            JobSpec::Clustering(_) => JobKind::Clustering,
            JobSpec::Sorting(_) => JobKind::Sorting,
            JobSpec::Evaluation(_) => JobKind::Evaluation,
            JobSpec::Trajectory(_) => JobKind::Trajectory,
            JobSpec::TrajectorySweep(_) => JobKind::TrajectorySweep,
            JobSpec::ViewScores(_) => JobKind::ViewScores,
            JobSpec::ViewScorer(_) => JobKind::ViewScorer,
            JobSpec::LocalizationDataset(_) => JobKind::LocalizationDataset,
        }
    }

    /// Reads the JSON parameters of `kind` (the `params` of `POST /v1/jobs`, and what the
    /// store holds), unchecked; errors name the field under `params`.
    pub fn from_json(kind: JobKind, params: &serde_json::Value) -> Result<JobSpec, UrsaError> {
        let bytes = params.to_string();
        let b = bytes.as_bytes();
        let (root, prefix) = ("params", "params.");
        Ok(match kind {
            JobKind::Features => JobSpec::Features(parse_json(b, root, prefix)?),
            JobKind::Clustering => JobSpec::Clustering(parse_json(b, root, prefix)?),
            JobKind::Sorting => JobSpec::Sorting(parse_json(b, root, prefix)?),
            JobKind::Evaluation => JobSpec::Evaluation(parse_json(b, root, prefix)?),
            JobKind::Trajectory => JobSpec::Trajectory(parse_json(b, root, prefix)?),
            JobKind::TrajectorySweep => JobSpec::TrajectorySweep(parse_json(b, root, prefix)?),
            JobKind::ViewScores => JobSpec::ViewScores(parse_json(b, root, prefix)?),
            JobKind::ViewScorer => JobSpec::ViewScorer(parse_json(b, root, prefix)?),
            JobKind::LocalizationDataset => {
                JobSpec::LocalizationDataset(parse_json(b, root, prefix)?)
            }
        })
    }

    /// The parameters as the store keeps them (and [`JobSpec::from_json`] reads them back).
    pub fn to_json(&self) -> Result<serde_json::Value, UrsaError> {
        let value = match self {
            JobSpec::Features(r) => serde_json::to_value(r),
            JobSpec::Clustering(r) => serde_json::to_value(r),
            JobSpec::Sorting(r) => serde_json::to_value(r),
            JobSpec::Evaluation(r) => serde_json::to_value(r),
            JobSpec::Trajectory(r) => serde_json::to_value(r),
            JobSpec::TrajectorySweep(r) => serde_json::to_value(r),
            JobSpec::ViewScores(r) => serde_json::to_value(r),
            JobSpec::ViewScorer(r) => serde_json::to_value(r),
            JobSpec::LocalizationDataset(r) => serde_json::to_value(r),
        };
        value.map_err(|e| UrsaError::Internal(format!("job parameters: {e}")))
    }

    /// The checks that need nothing but the parameters; errors name the field from the
    /// parameters' root.
    pub fn check(&self) -> Result<(), UrsaError> {
        match self {
            JobSpec::Features(_) | JobSpec::Sorting(_) => Ok(()),
            JobSpec::Clustering(r) => r.check_shape(),
            JobSpec::Evaluation(r) => r.check(),
            JobSpec::Trajectory(r) => r.plan().map(drop),
            JobSpec::TrajectorySweep(r) => r.check().map(drop),
            JobSpec::ViewScores(r) => r.check(),
            JobSpec::ViewScorer(r) => r.check(),
            JobSpec::LocalizationDataset(r) => r.plan().map(drop),
        }
    }

    /// A request that draws random numbers and has no seed gets one now, stored with the
    /// job, so that a job rerun after a restart computes exactly what it would have.
    fn pin_seed(&mut self) {
        let seed = match self {
            JobSpec::Trajectory(r) => &mut r.seed,
            JobSpec::TrajectorySweep(r) => &mut r.request.seed,
            JobSpec::ViewScores(r) => &mut r.seed,
            JobSpec::ViewScorer(r) => &mut r.seed,
            JobSpec::LocalizationDataset(r) => &mut r.seed,
            JobSpec::Features(_)
            | JobSpec::Clustering(_)
            | JobSpec::Sorting(_)
            | JobSpec::Evaluation(_) => return,
        };
        if seed.is_none() {
            *seed = Some(super::fresh_seed());
        }
    }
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
    /// How the worker takes part in sharded work (none outside workers).
    sharing: Option<super::shards::Sharing>,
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
                sharing: None,
            },
            JobChannels {
                progress: rx,
                log: log_rx,
            },
        )
    }

    /// The same context, with the worker's part in sharded work.
    pub fn with_sharing(mut self, sharing: super::shards::Sharing) -> JobContext {
        self.sharing = Some(sharing);
        self
    }

    pub(crate) fn sharing(&self) -> Option<&super::shards::Sharing> {
        self.sharing.as_ref()
    }

    /// The same stop and deadline, with progress and logs going nowhere: for a part of the
    /// work whose own reports would mislead (the caller reports the whole).
    pub fn muted(&self) -> JobContext {
        JobContext {
            progress: Arc::new(tokio::sync::watch::channel((0.0, String::new())).0),
            log: tokio::sync::mpsc::unbounded_channel().0,
            ..self.clone()
        }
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
    /// `POST /v1/jobs` and gRPC `CreateJob` with JSON parameters: `kind` by name, errors
    /// named under `params`.
    pub async fn create_job(
        &self,
        kind: &str,
        params: serde_json::Value,
    ) -> Result<Job, UrsaError> {
        let kind = JobKind::parse(kind).ok_or_else(|| {
            UrsaError::invalid(
                "kind",
                format!(
                    "unknown job kind '{kind}', expected one of {}",
                    JobKind::names()
                ),
            )
        })?;
        let spec = JobSpec::from_json(kind, &params)?;
        self.submit_job(spec)
            .await
            .map_err(|e| e.prefixed("params."))
    }

    /// Queues a job: checks its parameters, admits it (what it names exists, it fits the
    /// budget), pins its seed and stores it. Errors name the field from the parameters'
    /// root (`model`, `grid.seeds`). The one way a job is created.
    pub async fn submit_job(&self, mut spec: JobSpec) -> Result<Job, UrsaError> {
        spec.check()?;
        self.admit_job(&spec).await?;
        spec.pin_seed();
        let job = Job::queued(
            new_id(),
            spec.kind(),
            spec.to_json()?,
            super::request_context::current(),
            None,
        );
        self.store.insert_job(&job).await?;
        self.job_wake.notify_one();
        tracing::info!(id = %job.id, kind = %job.kind, "job queued");
        Ok(job)
    }

    /// What a job names exists, and its memory fits the budget: refused now, not failed
    /// later.
    async fn admit_job(&self, spec: &JobSpec) -> Result<(), UrsaError> {
        match spec {
            JobSpec::Features(f) => {
                self.get_image_set_meta(&f.image_set_id).await?;
                self.known_model(&f.model, "model")?;
            }
            JobSpec::Sorting(r) => {
                self.get_image_set_meta(&r.image_set_id).await?;
            }
            JobSpec::Evaluation(r) => {
                self.get_image_set_meta(&r.image_set_id).await?;
            }
            JobSpec::ViewScores(r) => {
                self.get_image_set_meta(&r.image_set_id).await?;
                self.known_model(&r.pipeline.model, "pipeline.model")?;
            }
            JobSpec::ViewScorer(r) => {
                self.get_image_set_meta(&r.image_set_id).await?;
                self.known_model(&r.pipeline.model, "pipeline.model")?;
                for (i, p) in r.evaluation_pipelines.iter().enumerate() {
                    self.known_model(&p.model, &format!("evaluation_pipelines[{i}].model"))?;
                }
            }
            JobSpec::Clustering(r) => {
                // A job has no deadline, but it has the memory budget. (Image sets are
                // checked when their features are known.)
                if let Some(id) = r.dataset_id.as_deref() {
                    let (n, d) = self.dataset_shape(id).await?;
                    let (algorithm, _) = r.resolve(n)?;
                    self.admit_clustering(&algorithm, n, d, &JobContext::detached())?;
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
            JobSpec::LocalizationDataset(r) => self.admit_localization(r).await?,
        }
        Ok(())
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
    /// the job's final status event, with the job's kind (which says how to read the events'
    /// data). Both SSE and gRPC watchers use it. With `kind`, a job of another kind is not
    /// found (the trajectory routes stream trajectory jobs only).
    pub async fn watch_job(
        &self,
        id: &str,
        kind: Option<JobKind>,
        after_seq: u64,
    ) -> Result<
        (
            JobKind,
            impl Stream<Item = Result<JobEvent, UrsaError>> + Send + use<>,
        ),
        UrsaError,
    > {
        let job = self.get_job(id).await?;
        if let Some(kind) = kind
            && job.kind != kind
        {
            return Err(UrsaError::not_found(kind.as_str(), id));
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
        let appended = self.store.job_events_signal();
        let events = futures::stream::unfold(state, move |mut s| {
            let mut stopping = stopping.clone();
            let appended = appended.clone();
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
                            // Another process appended an event (PostgreSQL's NOTIFY).
                            _ = async {
                                match &appended {
                                    Some(n) => n.notified().await,
                                    None => std::future::pending().await,
                                }
                            } => {}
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
        });
        Ok((job.kind, events))
    }

    /// Runs a claimed job to its result. Errors are the job's failure message.
    /// The work of a child of a sharded job ([`super::shards`]): its share of its parent's
    /// pieces, stored as the parent's checkpoints. It has no result of its own.
    pub async fn help_job(&self, job: &Job, ctx: &JobContext) -> Result<(), UrsaError> {
        match JobSpec::from_json(job.kind, &job.params)? {
            JobSpec::Features(f) => {
                let images = self.get_image_set(&f.image_set_id).await?.images;
                self.share_features(&images, &f.model, ctx).await.map(drop)
            }
            JobSpec::TrajectorySweep(request) => self.run_sweep(&request, ctx).await.map(drop),
            JobSpec::ViewScores(request) => self.compute_view_scores(&request, ctx).await.map(drop),
            other => Err(UrsaError::Internal(format!(
                "a {} job has no pieces to share",
                other.kind()
            ))),
        }
    }

    pub async fn execute_job(&self, job: &Job, ctx: &JobContext) -> Result<JobResult, UrsaError> {
        Ok(match JobSpec::from_json(job.kind, &job.params)? {
            JobSpec::Features(f) => {
                let images = self.get_image_set(&f.image_set_id).await?.images;
                let out = if ctx.sharing().is_some_and(|s| s.shards > 1) {
                    self.shard(job, ctx).await?;
                    let before = self.cached_count(&images, &f.model).await?;
                    if !self.share_features(&images, &f.model, ctx).await? {
                        return Err(UrsaError::Internal("the parent left its features".into()));
                    }
                    // Every picture's features are cached by now: this assembles them, and
                    // the summary counts what the job's workers extracted.
                    let mut out = self.features_with_progress(&images, &f.model, ctx).await?;
                    out.summary.n_extracted = images.len() - before;
                    out.summary.n_cached = before;
                    out.summary.images_per_s = None;
                    out
                } else {
                    self.features_with_progress(&images, &f.model, ctx).await?
                };
                JobResult::Features(FeaturesResult {
                    image_set_id: f.image_set_id,
                    model: f.model,
                    features: out.summary,
                })
            }
            JobSpec::Clustering(request) => {
                ctx.report(0.0, "clustering");
                let run = self.create_clustering_with(request, ctx).await?;
                JobResult::Clustering(ClusteringResult {
                    clustering_id: run.id,
                    metrics: run.metrics,
                    features: run.features,
                })
            }
            JobSpec::Sorting(request) => {
                let session = self.create_sorting_session_with(request, ctx).await?;
                JobResult::Sorting(SortingResult {
                    sorting_session_id: session.id,
                    metrics: session.metrics,
                })
            }
            JobSpec::Evaluation(request) => {
                JobResult::Evaluation(self.evaluate_sorting(&request, ctx).await?)
            }
            JobSpec::Trajectory(request) => {
                let ctx = ctx.clone();
                let permit = self.compute_permit().await?;
                let result = permit
                    .run("trajectory", move || {
                        super::trajectories::run_trajectory(&request, &ctx)
                    })
                    .await??;
                JobResult::Trajectory(Box::new(result))
            }
            JobSpec::TrajectorySweep(request) => {
                self.shard(job, ctx).await?;
                JobResult::TrajectorySweep(
                    self.run_sweep(&request, ctx)
                        .await?
                        .ok_or_else(|| UrsaError::Internal("the parent left its sweep".into()))?,
                )
            }
            JobSpec::ViewScores(request) => {
                self.shard(job, ctx).await?;
                JobResult::ViewScores(
                    self.compute_view_scores(&request, ctx)
                        .await?
                        .ok_or_else(|| {
                            UrsaError::Internal("the parent left its view scores".into())
                        })?,
                )
            }
            JobSpec::LocalizationDataset(request) => JobResult::LocalizationDataset(Box::new(
                self.generate_localization_dataset(&request, ctx).await?,
            )),
            JobSpec::ViewScorer(request) => {
                JobResult::ViewScorer(Box::new(self.train_view_scorer(&request, ctx).await?))
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parameters_are_checked_per_kind_and_errors_name_the_field() {
        let parse = |kind: &str, params: &serde_json::Value| {
            let kind = JobKind::parse(kind).ok_or_else(|| UrsaError::invalid("kind", "?"))?;
            let spec = JobSpec::from_json(kind, params)?;
            spec.check().map_err(|e| e.prefixed("params."))
        };
        let field = |kind: &str, params: serde_json::Value| match parse(kind, &params) {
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
