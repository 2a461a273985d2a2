//! Job workers: claim queued jobs from the store, run them through the core, keep their lease
//! alive, write their progress, and record how they ended.
//!
//! Each process runs a few worker loops. A worker holds a job under a lease (`owner`, expiry)
//! that a heartbeat renews every second; the heartbeat also brings back
//! cancellation requests and writes the latest progress. If the process dies, the lease runs
//! out and any worker sharing the database claims the job again; on a clean shutdown the
//! worker gives the job back to the queue at once. Jobs are therefore resumed, never lost,
//! and their work is written to be idempotent (see `service::jobs`).
//!
//! This is deliberately not a cluster: several ursa replicas over one database share the
//! queue through the leases and nothing else.

use std::sync::Arc;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use tokio::sync::watch;
use tokio::task::JoinHandle;

use crate::model::{Job, RunStatus};
use crate::service::{JobContext, Ursa, UrsaError};

/// How the workers of a process behave.
#[derive(Debug, Clone)]
pub struct WorkerConfig {
    /// Worker loops in this process (jobs running at once); 0 for an API-only replica.
    pub workers: usize,
    pub lease: Duration,
    /// Attempts of a job before it ends `failed` (attempts handed back on shutdown do not
    /// count; see [`crate::store::JobStore::claim_job`]).
    pub max_attempts: u32,
    /// Wait between looks at an empty queue (new jobs of this process wake workers at once).
    pub poll: Duration,
    /// Identifies this process in leases.
    pub owner: String,
    /// Workers a shardable job (view scores, trajectory sweep) is split across: its own and
    /// `shards - 1` child jobs that any worker leases (1: not split).
    pub shards: usize,
}

impl Default for WorkerConfig {
    fn default() -> Self {
        WorkerConfig {
            workers: 1,
            lease: Duration::from_secs(30),
            max_attempts: 3,
            poll: Duration::from_secs(1),
            owner: format!("ursa-{}-{}", std::process::id(), crate::model::new_id()),
            shards: 1,
        }
    }
}

fn now_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}

/// Starts the worker loops; they stop (giving running jobs back) when `shutdown` turns true.
pub fn spawn_workers(
    ursa: Ursa,
    config: WorkerConfig,
    shutdown: watch::Receiver<bool>,
) -> Vec<JoinHandle<()>> {
    (0..config.workers)
        .map(|i| {
            let worker = Worker {
                ursa: ursa.clone(),
                owner: format!("{}/{i}", config.owner),
                config: config.clone(),
            };
            tokio::spawn(worker.run(shutdown.clone()))
        })
        .collect()
}

struct Worker {
    ursa: Ursa,
    owner: String,
    config: WorkerConfig,
}

/// How a job's execution ended, from the worker's point of view.
enum Outcome {
    /// The result (none for a child of a sharded job), or the error.
    Done(Result<Option<serde_json::Value>, UrsaError>),
    /// The process is stopping: give the job back.
    ShutDown,
}

impl Worker {
    async fn run(self, mut shutdown: watch::Receiver<bool>) {
        let wake = self.ursa.job_wake().clone();
        while !*shutdown.borrow() {
            let lease_ms = self.config.lease.as_millis() as i64;
            let claimed = self
                .ursa
                .store()
                .claim_job(
                    &self.owner,
                    now_ms(),
                    now_ms() + lease_ms,
                    self.config.max_attempts,
                )
                .await;
            match claimed {
                Ok(Some(job)) => self.run_job(job, &mut shutdown).await,
                Ok(None) => {
                    tokio::select! {
                        _ = tokio::time::sleep(self.config.poll) => {}
                        _ = wake.notified() => {}
                        _ = shutdown.changed() => {}
                    }
                }
                Err(e) => {
                    tracing::warn!(error = %e, "cannot claim jobs; retrying");
                    tokio::time::sleep(self.config.poll).await;
                }
            }
        }
    }

    /// Runs a claimed job in its span, which names the request that queued it, and records
    /// its queue wait (first claim), duration and end in the metrics.
    async fn run_job(&self, job: Job, shutdown: &mut watch::Receiver<bool>) {
        use tracing::Instrument;
        let kind = job.kind.as_str();
        if job.attempts == 1
            && let Ok(created) = humantime::parse_rfc3339_weak(&job.created_at)
        {
            let wait = std::time::SystemTime::now()
                .duration_since(created)
                .unwrap_or_default();
            ::metrics::histogram!(crate::telemetry::JOB_QUEUE_WAIT, "kind" => kind)
                .record(wait.as_secs_f64());
        }
        let span = tracing::info_span!(
            "job",
            id = %job.id,
            kind,
            request_id = job.request_id.as_deref().unwrap_or("-"),
        );
        let started = std::time::Instant::now();
        let ended = self.run_claimed(job, shutdown).instrument(span).await;
        ::metrics::histogram!(crate::telemetry::JOB_DURATION, "kind" => kind)
            .record(started.elapsed().as_secs_f64());
        ::metrics::counter!(crate::telemetry::JOBS_ENDED, "kind" => kind, "status" => ended)
            .increment(1);
    }

    /// Runs a claimed job to its end; answers how it ended (`finished`, `failed`,
    /// `cancelled`, or `released` when the process stops first).
    async fn run_claimed(&self, job: Job, shutdown: &mut watch::Receiver<bool>) -> &'static str {
        tracing::info!(id = %job.id, kind = %job.kind, attempt = job.attempts, "job started");
        // A child of a sharded job works on its parent's pieces (checkpoints of the parent).
        let (ctx, channels) = JobContext::new(job.parent_id.as_deref().unwrap_or(&job.id));
        let ctx = ctx.with_sharing(crate::service::shards::Sharing {
            owner_job: job.id.clone(),
            owner: self.owner.clone(),
            helper: job.parent_id.is_some(),
            shards: self.config.shards.max(1),
        });
        let (done, done_rx) = tokio::sync::oneshot::channel::<()>();
        let heartbeat = tokio::spawn(heartbeat(
            done_rx,
            self.ursa.clone(),
            job.id.clone(),
            self.owner.clone(),
            self.config.lease,
            ctx.clone(),
            channels,
        ));
        let outcome = {
            let work = async {
                if job.parent_id.is_some() {
                    // A child has no result of its own: the parent's is the job's.
                    self.ursa.help_job(&job, &ctx).await?;
                    return Ok(None);
                }
                let result = self.ursa.execute_job(&job, &ctx).await?;
                result.to_json().map(Some)
            };
            tokio::pin!(work);
            tokio::select! {
                r = &mut work => Outcome::Done(r),
                _ = async { let _ = shutdown.wait_for(|&s| s).await; } => {
                    // Let the work stop at its next check, then hand the job back.
                    ctx.stop();
                    let _ = work.await;
                    Outcome::ShutDown
                }
            }
        };
        // The work's buffers are dropped by now: give their pages back.
        crate::service::budget::return_freed_memory();
        // The heartbeat writes what the work logged last, then stops: the final status event
        // comes after every logged event.
        let _ = done.send(());
        let _ = heartbeat.await;
        let store = self.ursa.store();
        let ended = match &outcome {
            Outcome::ShutDown => "released",
            Outcome::Done(Ok(_)) => "finished",
            Outcome::Done(Err(UrsaError::Cancelled)) => "cancelled",
            Outcome::Done(Err(_)) => "failed",
        };
        let recorded = match outcome {
            Outcome::ShutDown => store.release_job(&job.id, &self.owner).await,
            Outcome::Done(Ok(result)) => {
                store
                    .finish_job(
                        &job.id,
                        &self.owner,
                        RunStatus::Finished,
                        result.as_ref(),
                        None,
                    )
                    .await
            }
            Outcome::Done(Err(UrsaError::Cancelled)) => {
                store
                    .finish_job(&job.id, &self.owner, RunStatus::Cancelled, None, None)
                    .await
            }
            Outcome::Done(Err(e)) => {
                let message = match &e {
                    UrsaError::Internal(detail) => {
                        tracing::error!(id = %job.id, %detail, "job failed");
                        "internal error, see the server log".to_string()
                    }
                    other => other.to_string(),
                };
                store
                    .finish_job(
                        &job.id,
                        &self.owner,
                        RunStatus::Failed,
                        None,
                        Some(&message),
                    )
                    .await
            }
        };
        match recorded {
            Ok(true) => tracing::info!(id = %job.id, "job ended"),
            Ok(false) => tracing::warn!(id = %job.id, "job was taken over by another worker"),
            Err(e) => tracing::error!(id = %job.id, error = %e, "cannot record the end of a job"),
        }
        ended
    }
}

/// Renews the lease (every second, at most a third of its length), writes the latest progress, and stops the
/// work when cancellation is requested or the lease is lost.
async fn heartbeat(
    mut done: tokio::sync::oneshot::Receiver<()>,
    ursa: Ursa,
    id: String,
    owner: String,
    lease: Duration,
    ctx: JobContext,
    channels: crate::service::jobs::JobChannels,
) {
    let crate::service::jobs::JobChannels {
        mut progress,
        mut log,
    } = channels;
    let store: Arc<dyn crate::store::Store> = ursa.store().clone();
    // Renewal also brings cancellation requests back, so it runs often (a cheap UPDATE).
    let mut renew = tokio::time::interval((lease / 3).min(Duration::from_secs(1)));
    renew.tick().await;
    // The progress last written: the one reported after it is written when the work ends,
    // so a finished job does not keep an earlier step's message.
    let mut written: Option<(f64, String)> = None;
    loop {
        tokio::select! {
            _ = renew.tick() => {
                match store.renew_lease(&id, &owner, now_ms() + lease.as_millis() as i64).await {
                    Ok(state) if !state.held || state.cancel_requested => ctx.stop(),
                    Ok(_) => {}
                    Err(e) => tracing::warn!(%id, error = %e, "lease renewal failed"),
                }
            }
            _ = &mut done => {
                while let Ok(data) = log.try_recv() {
                    if let Err(e) = store.job_log(&id, &owner, &data).await {
                        tracing::warn!(%id, error = %e, "cannot record a job event");
                    }
                }
                let last = progress.borrow().clone();
                if !last.1.is_empty()
                    && written.as_ref() != Some(&last)
                    && let Err(e) = store.job_progress(&id, &owner, last.0, &last.1).await
                {
                    tracing::warn!(%id, error = %e, "cannot record progress");
                }
                return;
            }
            Some(data) = log.recv() => {
                if let Err(e) = store.job_log(&id, &owner, &data).await {
                    tracing::warn!(%id, error = %e, "cannot record a job event");
                }
            }
            changed = progress.changed() => {
                if changed.is_err() {
                    return;
                }
                let (fraction, message) = progress.borrow_and_update().clone();
                if let Err(e) = store.job_progress(&id, &owner, fraction, &message).await {
                    tracing::warn!(%id, error = %e, "cannot record progress");
                }
                written = Some((fraction, message));
                // At most a few progress writes per second, whatever the work reports.
                tokio::time::sleep(Duration::from_millis(250)).await;
            }
        }
    }
}
