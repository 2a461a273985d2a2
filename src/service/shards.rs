//! Sharded jobs: the pieces of a long job computed by several workers at once.
//!
//! A shardable job (`view-scores`, `trajectory-sweep`, `features`) is a list of pieces that do
//! not depend on each other: groups of Monte Carlo problems, cells of a sweep grid, runs of
//! pictures to extract (whose features the feature cache keeps; the piece only says "done"). Each piece is stored
//! as a checkpoint of the job once computed, so the job's result is assembled from them in
//! their order, whoever computed them: identical to the single-process run with the same seed.
//! With `--job-shards N` the worker that claims such a job queues N - 1 child jobs (`parent_id`
//! names the job) that any worker leases like any job. Every worker of the job (the parent's
//! and the children's) walks the pieces: it takes a piece nobody holds (`claim_piece`), computes
//! it and stores it. A claim holds while the claimer's job runs under its lease, so the pieces
//! of a worker that dies (SIGKILL) go back to the others when its lease runs out; a stored piece
//! is read, never computed again, and counted once. A child leaves when no piece is left to
//! take; the parent waits for the pieces the others hold, reports their progress as its own,
//! and assembles the result.
//!
//! Deliberately not a scheduler: the queue, the leases and the checkpoints already shared by
//! every replica are the whole mechanism.

use std::future::Future;
use std::time::Duration;

use serde::Serialize;
use serde::de::DeserializeOwned;

use super::jobs::JobContext;
use super::{Ursa, UrsaError};
use crate::model::Job;

/// How a worker's job takes part in sharded work.
#[derive(Debug, Clone)]
pub struct Sharing {
    /// The job the worker holds (the parent itself, or one of its children).
    pub owner_job: String,
    /// The worker's lease owner.
    pub owner: String,
    /// A child: it leaves the pieces others hold to them.
    pub helper: bool,
    /// Workers a shardable job is split across (the parent and `shards - 1` children).
    pub shards: usize,
}

/// What a walk over the pieces gave.
pub enum Pieces<T> {
    /// Every piece, in order.
    All(Vec<T>),
    /// A child's share is done; the rest is others' (the parent assembles the result).
    LeftToOthers,
}

impl<T> Pieces<T> {
    /// The pieces, for work that is never shared with children.
    pub fn all(self) -> Result<Vec<T>, UrsaError> {
        match self {
            Pieces::All(v) => Ok(v),
            Pieces::LeftToOthers => Err(UrsaError::Internal(
                "a child job ran work that is not sharded".into(),
            )),
        }
    }
}

/// Pictures per piece of a sharded features job.
const PICTURES_PER_PIECE: usize = 256;

/// How often a parent looks for the pieces other workers hold.
const WAIT: Duration = Duration::from_millis(250);

fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}

impl Ursa {
    /// Queues the children of a sharded job (once: a resumed parent finds them), when its
    /// worker shares work.
    pub(crate) async fn shard(&self, job: &Job, ctx: &JobContext) -> Result<(), UrsaError> {
        let Some(sharing) = ctx.sharing() else {
            return Ok(());
        };
        if sharing.helper || sharing.shards < 2 {
            return Ok(());
        }
        for s in 1..sharing.shards {
            let id = format!("{}-shard-{s}", job.id);
            if self.store.get_job(&id).await?.is_some() {
                continue;
            }
            let child = Job::queued(
                id,
                job.kind,
                job.params.clone(),
                job.request_id.clone(),
                Some(job.id.clone()),
            );
            self.store.insert_job(&child).await?;
        }
        self.job_wake().notify_waiters();
        Ok(())
    }

    /// The `n` pieces of `stage` of the job of `ctx`, each computed by `compute` unless stored
    /// already or held by another worker of the job. `seen` hears of every piece as this
    /// worker learns it (computed, read, or finished by another), for progress and logs. Work
    /// outside a job computes every piece here, in order.
    pub(crate) async fn pieces<T, F, Fut>(
        &self,
        ctx: &JobContext,
        stage: &str,
        n: usize,
        compute: F,
        seen: impl Fn(usize, &T, usize),
    ) -> Result<Pieces<T>, UrsaError>
    where
        T: Serialize + DeserializeOwned,
        F: Fn(usize) -> Fut,
        Fut: Future<Output = Result<T, UrsaError>>,
    {
        let Some(sharing) = ctx.sharing().cloned() else {
            let mut all = Vec::with_capacity(n);
            for i in 0..n {
                if ctx.should_stop() {
                    return Err(UrsaError::Cancelled);
                }
                let piece = compute(i).await?;
                seen(i, &piece, i + 1);
                all.push(piece);
            }
            return Ok(Pieces::All(all));
        };
        let job = ctx.job_id.clone();
        let mut found: Vec<Option<T>> = (0..n).map(|_| None).collect();
        let mut known = 0;
        loop {
            let mut held_by_others = false;
            for (i, slot) in found.iter_mut().enumerate() {
                if slot.is_some() {
                    continue;
                }
                if ctx.should_stop() {
                    return Err(UrsaError::Cancelled);
                }
                if sharing.helper && self.parent_is_over(&job).await? {
                    return Ok(Pieces::LeftToOthers);
                }
                let key = format!("{stage}/{i}");
                let piece = match self.stored_piece::<T>(&job, &key).await? {
                    Some(p) => p,
                    None => {
                        let mine = self
                            .store
                            .claim_piece(&job, &key, &sharing.owner_job, &sharing.owner, now_ms())
                            .await?;
                        if !mine {
                            held_by_others = true;
                            continue;
                        }
                        // Stored between the look and the claim: read, not computed again.
                        match self.stored_piece::<T>(&job, &key).await? {
                            Some(p) => p,
                            None => {
                                let p = compute(i).await?;
                                let text = serde_json::to_string(&p).map_err(|e| {
                                    UrsaError::Internal(format!("piece {key}: {e}"))
                                })?;
                                self.store.save_checkpoint(&job, &key, &text).await?;
                                p
                            }
                        }
                    }
                };
                known += 1;
                seen(i, &piece, known);
                *slot = Some(piece);
            }
            if !held_by_others {
                break;
            }
            if sharing.helper {
                return Ok(Pieces::LeftToOthers);
            }
            // The parent waits for the pieces the others hold (or for their claims to lapse,
            // when their worker died, and then takes them).
            tokio::time::sleep(WAIT).await;
        }
        Ok(Pieces::All(found.into_iter().flatten().collect()))
    }

    /// The features job's share of extraction: the set's pictures in runs of
    /// [`PICTURES_PER_PIECE`], each extracted into the feature cache by whichever worker of
    /// the job takes it. True when every run is done (the parent), false for a child whose
    /// share is done.
    pub(crate) async fn share_features(
        &self,
        images: &[crate::model::ImageRecord],
        model: &str,
        ctx: &JobContext,
    ) -> Result<bool, UrsaError> {
        let runs: Vec<&[crate::model::ImageRecord]> = images.chunks(PICTURES_PER_PIECE).collect();
        let n = runs.len();
        let compute = |i: usize| {
            let (run, quiet) = (runs[i], ctx.muted());
            async move {
                self.features_with_progress(run, model, &quiet).await?;
                Ok(())
            }
        };
        let seen = |_: usize, _: &(), known: usize| {
            let pictures = (known * PICTURES_PER_PIECE).min(images.len());
            ctx.report(
                known as f64 / n as f64,
                format!("about {pictures}/{} pictures through {model}", images.len()),
            );
        };
        Ok(
            match self.pieces(ctx, "features", n, compute, seen).await? {
                Pieces::All(_) => true,
                Pieces::LeftToOthers => false,
            },
        )
    }

    /// How many of `images` have cached features of `model` now.
    pub(crate) async fn cached_count(
        &self,
        images: &[crate::model::ImageRecord],
        model: &str,
    ) -> Result<usize, UrsaError> {
        let key = self.models.info(model)?.cache_key();
        let hashes: Vec<String> = images.iter().map(|im| im.sha256.clone()).collect();
        let cached = self.store.cached_features(&key, &hashes).await?;
        Ok(images
            .iter()
            .filter(|im| cached.contains_key(&im.sha256))
            .count())
    }

    async fn stored_piece<T: DeserializeOwned>(
        &self,
        job: &str,
        key: &str,
    ) -> Result<Option<T>, UrsaError> {
        let Some(text) = self.store.load_checkpoint(job, key).await? else {
            return Ok(None);
        };
        // A piece that no longer decodes (written by another version) is computed again.
        Ok(serde_json::from_str(&text).ok())
    }

    /// Whether the parent `id` ended (or is gone): its children have nothing left to do.
    async fn parent_is_over(&self, id: &str) -> Result<bool, UrsaError> {
        Ok(self
            .store
            .get_job(id)
            .await?
            .is_none_or(|j| j.status.is_terminal()))
    }
}
