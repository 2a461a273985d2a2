//! Deep clustering in the service: JULE's periods run one by one on the compute pool, with a
//! checkpoint after each (a job restarted after a crash resumes from its last period instead
//! of starting over), progress per period, and what the run learned (the network and the
//! embedding of the rows) kept in the blob store for `/embedding` and `/assign`.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Instant;

use ndarray::{Array2, ArrayView2};

use super::clusterings::{ClusterRequest, Source};
use super::job_records::PeriodEvent;
use super::{ComputePermit, JobContext, Ursa, UrsaError, elapsed_ms};
use crate::cluster::dispatch::{MergeReport, Outcome};
use crate::cluster::jule::{JuleOutcome, JuleParams, JuleRun, JuleState};
use crate::cluster::mvnet::{DmvcParams, StageResult, Variant};
use crate::cluster::network::Snapshot;
use crate::metrics::{self, Scores};
use crate::model::{ClusteringRun, LearnedNetwork, RunStatus, new_id, now_rfc3339};
use crate::store::blobs::sha256_hex;

/// The checkpoint key of a JULE run within its job.
const CHECKPOINT: &str = "jule/state";

/// A trained network as stored: layer widths and weights.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct StoredNetwork {
    pub dims: Vec<Vec<usize>>,
    pub weights: Snapshot,
}

fn matrix(n: usize, dim: usize, data: &[f64]) -> Result<ArrayView2<'_, f64>, UrsaError> {
    ArrayView2::from_shape((n, dim), data)
        .map_err(|e| UrsaError::Internal(format!("feature matrix: {e}")))
}

/// `rows x cols` little-endian f32 as a NumPy `.npy` file (format 1.0: magic, header length,
/// a Python dict literal padded to 64 bytes, the values in C order).
pub fn npy_f32(values: &Array2<f64>) -> Vec<u8> {
    let (rows, cols) = values.dim();
    let mut header =
        format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({rows}, {cols}), }}");
    let unpadded = 10 + header.len() + 1;
    header.push_str(&" ".repeat(unpadded.next_multiple_of(64) - unpadded));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + rows * cols * 4);
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in values {
        out.extend_from_slice(&(*v as f32).to_le_bytes());
    }
    out
}

/// The values of an `.npy` file written by [`npy_f32`] with `cols` columns.
pub fn npy_f32_values(bytes: &[u8], cols: usize) -> Result<Array2<f64>, UrsaError> {
    let bad = || UrsaError::Internal("a stored embedding is not an npy file of f32".into());
    if bytes.len() < 10 || &bytes[..8] != b"\x93NUMPY\x01\x00" {
        return Err(bad());
    }
    let header = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    let body = bytes.get(10 + header..).ok_or_else(bad)?;
    if cols == 0 || body.len() % (4 * cols) != 0 {
        return Err(bad());
    }
    let values: Vec<f64> = body
        .chunks_exact(4)
        .map(|c| f64::from(f32::from_le_bytes([c[0], c[1], c[2], c[3]])))
        .collect();
    Array2::from_shape_vec((values.len() / cols, cols), values).map_err(|_| bad())
}

/// Builds a stage's [`JuleRun`] on the blocking pool, fresh or from a checkpointed state.
type MakeRun = Box<dyn FnOnce(Option<JuleState>) -> Result<JuleRun, UrsaError> + Send>;

/// Which part of the job's progress a JULE run is: stage `index` of `of`, named `what`.
struct Part<'a> {
    key: &'a str,
    what: &'a str,
    index: usize,
    of: usize,
}

impl Ursa {
    /// Runs JULE on `n x dim` features period by period under `permit`.
    pub(super) async fn run_jule(
        &self,
        permit: &ComputePermit<'_>,
        params: JuleParams,
        (n, dim): (usize, usize),
        data: Arc<Vec<f64>>,
        ctx: &JobContext,
    ) -> Result<Outcome, UrsaError> {
        let make: MakeRun =
            Box::new(move |state| Ok(JuleRun::new(&params, matrix(n, dim, &data)?, state)?));
        let part = Part {
            key: CHECKPOINT,
            what: "jule",
            index: 0,
            of: 1,
        };
        Ok(Outcome::of_jule(
            self.drive_jule(permit, ctx, part, make).await?,
        ))
    }

    /// Drives one JULE run to its end, a period per call to the blocking pool, with a
    /// checkpoint and a progress report after each period.
    async fn drive_jule(
        &self,
        permit: &ComputePermit<'_>,
        ctx: &JobContext,
        part: Part<'_>,
        make: MakeRun,
    ) -> Result<JuleOutcome, UrsaError> {
        let stop = ctx.interrupt();
        let state: Option<JuleState> = self.checkpoint_of(ctx, part.key).await?;
        if let Some(s) = &state {
            tracing::info!(job = %ctx.job_id, stage = part.what, period = s.period, clusters = s.clusters, "jule resumes from its checkpoint");
        }
        // The run is built once (its inputs prepared, its network restored) and goes back
        // and forth between the blocking pool and this task, a period per trip.
        let mut run = permit.run("jule", move || make(state)).await??;
        // A run resumed from the checkpoint of its last period is merged already: it goes on
        // to `finish` without training again or repeating that period's event.
        while !run.merged() {
            if let Err(why) = stop.check() {
                return Err(crate::cluster::ClusterError::from(why).into());
            }
            let stop = stop.clone();
            let (back, next, periods, epochs) = permit
                .run("jule", move || -> Result<_, UrsaError> {
                    run.period(&stop)?;
                    let (periods, epochs) = run.plan();
                    let next = run.state().clone();
                    Ok((run, next, periods, epochs))
                })
                .await??;
            run = back;
            if let Some(h) = next.history.last() {
                let event = PeriodEvent {
                    stage: part.what.to_string(),
                    periods,
                    epochs,
                    report: h.clone(),
                };
                ctx.log(serde_json::json!({ "jule_period": event }));
                let within = next.period as f64 / periods.max(1) as f64;
                ctx.report(
                    (part.index as f64 + within.min(1.0)) / part.of.max(1) as f64,
                    format!(
                        "{} period {}: {} -> {} clusters, mean loss {:.4} over {} triplets, \
                         {epochs} epochs ({:.0} ms training)",
                        part.what,
                        h.period + 1,
                        h.clusters_before,
                        h.clusters_after,
                        h.mean_loss,
                        h.triplets,
                        h.train_ms
                    ),
                );
            }
            self.save_checkpoint_of(ctx, part.key, &next).await?;
        }
        permit
            .run("jule", move || -> Result<JuleOutcome, UrsaError> {
                Ok(run.finish(&stop)?)
            })
            .await?
    }

    /// A `dmvc` clustering of an image set over several models' features (thesis 4.3.3.2):
    /// the stages of [`DmvcParams`], each a JULE run checkpointed per period; a finished
    /// stage's result is checkpointed too, so a restarted job skips it. Returns the stored
    /// run and the learned embedding of its pictures (for a sorting session's decisions).
    pub(super) async fn dmvc_clustering(
        &self,
        request: ClusterRequest,
        ctx: &JobContext,
    ) -> Result<(ClusteringRun, Array2<f64>), UrsaError> {
        let started = Instant::now();
        let (set_id, models) = match request.source()? {
            Source::ImageSet { id, models } => (
                id.to_string(),
                models.into_iter().map(str::to_string).collect::<Vec<_>>(),
            ),
            Source::Dataset(_) => {
                return Err(UrsaError::invalid(
                    "algorithm",
                    "dmvc clusters image sets: give image_set_id and features.models",
                ));
            }
        };
        self.check_models(&models, "features.models")?;
        let n_known = self.get_image_set_meta(&set_id).await?.n_images;
        let (params, resolved) = request.resolve_dmvc(n_known, &models)?;
        let declared = models
            .iter()
            .map(|m| Ok((n_known, self.declared_dim(m)?)))
            .collect::<Result<Vec<_>, UrsaError>>()?;
        self.admit_dmvc(&params, &declared, ctx)?;
        let images = self.pictures_of(&set_id).await?;
        let mut views = Vec::with_capacity(models.len());
        let mut summaries = Vec::with_capacity(models.len());
        let mut extract_ms = 0.0;
        for m in &models {
            let f = self.features_with_progress(&images, m, ctx).await?;
            extract_ms += f.extract_ms;
            views.push(((f.n, f.dim), f.data));
            summaries.push(f.summary);
        }
        let shapes: Vec<(usize, usize)> = views.iter().map(|v| v.0).collect();
        if shapes != declared {
            request.resolve_dmvc(shapes[0].0, &models)?;
            self.admit_dmvc(&params, &shapes, ctx)?;
        }
        let views = Arc::new(views);
        let permit = self.compute_permit_for(params.cost(&shapes)).await?;
        let t = Instant::now();
        let stages = params.stages(models.len());
        let mut done: Vec<StageResult> = Vec::new();
        let mut last = None;
        // Where the time goes: each stage, and training / graphs / merging over all stages.
        let (mut stage_ms, mut phase_ms) = (Vec::new(), [0.0; 3]);
        for (index, stage) in stages.iter().copied().enumerate() {
            let result_key = format!("dmvc/{}/result", stage.key());
            // The last stage's result is not kept: its own checkpoint finishes it quickly.
            if index + 1 < stages.len()
                && let Some(r) = self.checkpoint_of::<StageResult>(ctx, &result_key).await?
            {
                done.push(r);
                continue;
            }
            let (p, v, d) = (params.clone(), views.clone(), Arc::new(done.clone()));
            let make: MakeRun = Box::new(move |state| {
                let mats = v
                    .iter()
                    .map(|((n, dim), data)| matrix(*n, *dim, data))
                    .collect::<Result<Vec<_>, _>>()?;
                Ok(p.stage_run(stage, &mats, &d, state)?)
            });
            let key = format!("dmvc/{}/state", stage.key());
            let what = format!("dmvc {}", stage.key());
            let part = Part {
                key: &key,
                what: &what,
                index,
                of: stages.len(),
            };
            let stage_started = Instant::now();
            let out = self.drive_jule(&permit, ctx, part, make).await?;
            stage_ms.push((format!("stage {}", stage.key()), elapsed_ms(stage_started)));
            for h in &out.history {
                phase_ms[0] += h.train_ms;
                phase_ms[1] += h.graph_ms;
                phase_ms[2] += h.merge_ms;
            }
            let result = StageResult::of(&out);
            self.save_checkpoint_of(ctx, &result_key, &result).await?;
            done.push(result);
            last = Some(out);
        }
        if params.variant == Variant::Views {
            let (p, v, d, stop) = (params.clone(), views.clone(), done.clone(), ctx.interrupt());
            let fused = permit
                .run("dmvc views", move || -> Result<JuleOutcome, UrsaError> {
                    let mats = v
                        .iter()
                        .map(|((n, dim), data)| matrix(*n, *dim, data))
                        .collect::<Result<Vec<_>, _>>()?;
                    Ok(p.fuse_views(&mats, &d, &stop)?)
                })
                .await??;
            phase_ms[1] += fused.history.iter().map(|h| h.graph_ms).sum::<f64>();
            phase_ms[2] += fused.history.iter().map(|h| h.merge_ms).sum::<f64>();
            last = Some(fused);
        }
        drop(permit);
        let out = last.ok_or_else(|| UrsaError::Internal("dmvc ran no stage".into()))?;
        let cluster_ms = elapsed_ms(t);
        let scores = super::features::image_labels(&images)
            .map(|l| Scores::compute(&metrics::encode(&l), &out.labels));
        let learned = self.keep_learned(&out).await?;
        let mut timings_ms = BTreeMap::from([
            ("features".to_string(), extract_ms),
            ("cluster".to_string(), cluster_ms),
            ("train".to_string(), phase_ms[0]),
            ("graph".to_string(), phase_ms[1]),
            ("merge".to_string(), phase_ms[2]),
            ("total".to_string(), elapsed_ms(started)),
        ]);
        timings_ms.extend(stage_ms);
        let merging = MergeReport::of_jule(&out);
        let run = ClusteringRun {
            id: new_id(),
            dataset_id: None,
            image_set_id: Some(set_id),
            features: summaries.into_iter().next(),
            algorithm: "dmvc".into(),
            k: params.jule.k,
            status: RunStatus::Finished,
            params: resolved,
            assignments: out.labels,
            metrics: scores,
            weights: None,
            centroids: None,
            inertia: None,
            n_iter: None,
            merging: Some(merging),
            learned: Some(learned),
            timings_ms,
            created_at: now_rfc3339(),
        };
        self.store.insert_run(&run).await?;
        tracing::info!(id = %run.id, variant = params.variant.name(), k = run.k, ms = run.timings_ms["total"], "dmvc clustering finished");
        Ok((run, out.embedding))
    }

    fn admit_dmvc(
        &self,
        params: &DmvcParams,
        views: &[(usize, usize)],
        ctx: &JobContext,
    ) -> Result<(), UrsaError> {
        let n = views.first().map_or(0, |v| v.0);
        self.limits.budget.admit(
            &format!(
                "dmvc clustering of {n} pictures over {} models",
                views.len()
            ),
            params.cost(views),
            |limit| {
                let most = super::budget::largest_fitting(limit, |m| {
                    let shrunk: Vec<(usize, usize)> = views.iter().map(|v| (m, v.1)).collect();
                    params.cost(&shrunk)
                });
                format!("at most {most} pictures fit one dmvc request; cluster a sample")
            },
            ctx.deadline(),
        )
    }

    /// A value checkpointed under `key` by an earlier attempt of the job; one that does not
    /// parse (another version's) is ignored, and that part runs again.
    async fn checkpoint_of<T: serde::de::DeserializeOwned>(
        &self,
        ctx: &JobContext,
        key: &str,
    ) -> Result<Option<T>, UrsaError> {
        if ctx.job_id.is_empty() {
            return Ok(None);
        }
        let text = self.store.load_checkpoint(&ctx.job_id, key).await?;
        Ok(text.and_then(|t| serde_json::from_str(&t).ok()))
    }

    async fn save_checkpoint_of<T: serde::Serialize>(
        &self,
        ctx: &JobContext,
        key: &str,
        value: &T,
    ) -> Result<(), UrsaError> {
        if ctx.job_id.is_empty() {
            return Ok(());
        }
        let text = serde_json::to_string(value)
            .map_err(|e| UrsaError::Internal(format!("checkpoint: {e}")))?;
        self.store.save_checkpoint(&ctx.job_id, key, &text).await?;
        Ok(())
    }

    /// Keeps a run's network and embedding in the blob store.
    pub(super) async fn keep_learned(
        &self,
        out: &JuleOutcome,
    ) -> Result<LearnedNetwork, UrsaError> {
        let network = serde_json::to_vec(&StoredNetwork {
            dims: out.dims.clone(),
            weights: out.network.clone(),
        })
        .map_err(|e| UrsaError::Internal(format!("network: {e}")))?;
        let embedding = npy_f32(&out.embedding);
        let (network_sha256, embedding_sha256) = (sha256_hex(&network), sha256_hex(&embedding));
        for (sha, bytes) in [(&network_sha256, &network), (&embedding_sha256, &embedding)] {
            self.blobs
                .put(sha, bytes)
                .await
                .map_err(|e| UrsaError::Internal(format!("blob store: {e}")))?;
        }
        Ok(LearnedNetwork {
            dims: out.dims.clone(),
            network_sha256,
            embedding_sha256,
            embedding_dim: out.embedding.ncols(),
        })
    }

    /// The network a run learned, or None for runs that learned none.
    pub(super) async fn learned_network(
        &self,
        run: &ClusteringRun,
    ) -> Result<Option<StoredNetwork>, UrsaError> {
        let Some(learned) = &run.learned else {
            return Ok(None);
        };
        let bytes = self.blob(&learned.network_sha256, &run.id).await?;
        serde_json::from_slice(&bytes)
            .map(Some)
            .map_err(|e| UrsaError::Internal(format!("the network of run {}: {e}", run.id)))
    }

    /// `GET /v1/clusterings/{id}/embedding`: the learned embedding of a deep clustering run's
    /// rows, as an `.npy` file's bytes and as a matrix.
    pub async fn clustering_embedding(
        &self,
        id: &str,
    ) -> Result<(Vec<u8>, Array2<f64>), UrsaError> {
        let run = self.get_clustering(id).await?;
        let Some(learned) = &run.learned else {
            return Err(UrsaError::invalid(
                "clustering",
                format!(
                    "run {id} ({}) learned no embedding: only deep clustering (jule) runs have one",
                    run.algorithm
                ),
            ));
        };
        let bytes = self.blob(&learned.embedding_sha256, id).await?;
        let values = npy_f32_values(&bytes, learned.embedding_dim)?;
        Ok((bytes, values))
    }

    async fn blob(&self, sha256: &str, run: &str) -> Result<Vec<u8>, UrsaError> {
        self.blobs
            .get(sha256)
            .await
            .map_err(|e| UrsaError::Internal(format!("blob store: {e}")))?
            .ok_or_else(|| UrsaError::Internal(format!("run {run}: blob {sha256} is missing")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn npy_files_have_an_aligned_header_and_read_back() {
        let m = Array2::from_shape_fn((3, 5), |(i, j)| (i * 5 + j) as f64 * 0.5);
        let bytes = npy_f32(&m);
        let header = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
        assert_eq!((10 + header) % 64, 0);
        assert_eq!(bytes[10 + header - 1], b'\n');
        assert!(
            std::str::from_utf8(&bytes[10..10 + header])
                .unwrap()
                .contains("'shape': (3, 5)")
        );
        assert_eq!(npy_f32_values(&bytes, 5).unwrap(), m);
    }
}
