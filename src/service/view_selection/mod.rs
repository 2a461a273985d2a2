//! Semantic view selection in the core (thesis chapter 6): the `view-scores` job (s(I) and
//! S(I) of every picture of a set), the `view-scorer` job (cross-validated training of the
//! learned scorers, the winner stored under a name), and scoring candidate poses with a
//! stored scorer (`POST /v1/view-scores`, gRPC `ViewService.Score`).
//!
//! A set qualifies when every picture has a `label` (category) and a `view`; `object_id`
//! defaults to the label (one object per category, as COIL-100) and `scene` to the object.
//! The science is in [`crate::semantic`]; this module loads features, builds the distance
//! matrices, runs the Monte Carlo in chunks on the blocking pool, checkpoints every group of
//! chunks (a resumed job continues where it was) and persists the result.

mod choice;
mod requests;

pub use crate::semantic::validation::{Comparison, FoldReport, SelectionReport, SelectorRow};
pub use choice::{ViewChoice, half_sphere_grid, scene_of};
pub use requests::*;

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Instant;

use ndarray::Array2;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};
use serde_json::json;

use super::job_records::{ViewScorerResult, ViewScoresResult};
use super::jobs::JobContext;
use super::shards::Pieces;
use super::views::{Candidate, check_candidates};
use super::{LoadedScorer, UploadedImage, Ursa, UrsaError};
use crate::model::{ImageRecord, ViewScorerInfo, now_rfc3339};
use crate::semantic::ViewCatalog;
use crate::semantic::problems::ProblemShape;
use crate::semantic::scorers::ViewScorer;
use crate::semantic::scores::{ScoreSetup, ScoreSums, ViewScores, score_chunks};
use crate::semantic::selection::{Estimate, METRICS, Pipeline, Selector, evaluate_selectors};
use crate::semantic::small::{PairDistances, SmallMethod};
use crate::semantic::validation::{
    LEARNED, SelectorId, fit, fit_every_kind, predict_pictures, row, scorer_facts, summarize,
    training_scenes,
};
use requests::{catalog_of, ranked};

/// A view-scorer job is not sharded: its Monte Carlo stages always come back whole.
fn not_shared() -> UrsaError {
    UrsaError::Internal("a view-scorer job's scores were left to other workers".into())
}

/// Problems per chunk (one random stream each) and chunks per checkpoint.
const CHUNK_PROBLEMS: u64 = 2_000;
const CHUNKS_PER_CHECKPOINT: u64 = 50;
/// Most Monte Carlo problems one job may ask for (the thesis solved 3e7).
pub const MAX_PROBLEMS: u64 = 100_000_000;

/// Features and pairwise distances of one model over a set.
struct ModelData {
    features: Arc<Array2<f32>>,
    distances: Arc<PairDistances>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PictureScore {
    pub image_id: String,
    pub individual: Option<f64>,
    pub global: Option<f64>,
    pub individual_scaled: Option<f64>,
    pub global_scaled: Option<f64>,
    pub problems: u64,
}

impl Ursa {
    /// The features of `images` under `model` as `f32` and their distance matrix.
    async fn model_data(
        &self,
        images: &[ImageRecord],
        model: &str,
        ctx: &JobContext,
    ) -> Result<ModelData, UrsaError> {
        let f = self.features_with_progress(images, model, ctx).await?;
        let features =
            Array2::from_shape_vec((f.n, f.dim), f.data.iter().map(|&v| v as f32).collect())
                .map_err(|e| UrsaError::Internal(format!("feature matrix: {e}")))?;
        let features = Arc::new(features);
        let for_distances = features.clone();
        let permit = self.compute_permit().await?;
        let distances = permit
            .run("distance", move || {
                PairDistances::from_features(for_distances.view())
            })
            .await?;
        Ok(ModelData {
            features,
            distances: Arc::new(distances),
        })
    }

    /// Monte Carlo sums over `problems` problems, in groups of chunks that are the pieces of
    /// the job ([`super::shards`]): a group stored under `stage` by an earlier run of the job,
    /// or by another worker of a sharded job, is read back, not recomputed. The groups are
    /// added in their order, so the sums are the same whoever computed them. None for a
    /// child job, whose share is done.
    #[allow(clippy::too_many_arguments)]
    async fn score_sums(
        &self,
        ctx: &JobContext,
        stage: &str,
        catalog: Arc<ViewCatalog>,
        distances: Arc<PairDistances>,
        method: SmallMethod,
        shape: ProblemShape,
        problems: u64,
        seed: u64,
    ) -> Result<Option<ScoreSums>, UrsaError> {
        let chunks = problems.div_ceil(CHUNK_PROBLEMS);
        let groups = chunks.div_ceil(CHUNKS_PER_CHECKPOINT);
        let started = Instant::now();
        let n_pictures = catalog.n_pictures;
        let compute = |g: usize| {
            let (catalog, distances) = (catalog.clone(), distances.clone());
            async move {
                let first = g as u64 * CHUNKS_PER_CHECKPOINT;
                let last = ((g as u64 + 1) * CHUNKS_PER_CHECKPOINT).min(chunks);
                let permit = self.compute_permit().await?;
                permit
                    .run("score", move || {
                        let setup = ScoreSetup {
                            catalog: &catalog,
                            distances: &distances,
                            method,
                            shape,
                            seed,
                        };
                        score_chunks(&setup, first..last, CHUNK_PROBLEMS, problems)
                    })
                    .await
            }
        };
        let solved = std::sync::atomic::AtomicU64::new(0);
        let seen = |_: usize, sums: &ScoreSums, known: usize| {
            let total = solved.fetch_add(sums.problems, std::sync::atomic::Ordering::Relaxed)
                + sums.problems;
            ctx.report(
                known as f64 / groups as f64,
                format!(
                    "{stage}: {total} problems ({:.0} problems/s)",
                    total as f64 / started.elapsed().as_secs_f64().max(1e-9)
                ),
            );
        };
        Ok(
            match self
                .pieces(ctx, stage, groups as usize, compute, seen)
                .await?
            {
                Pieces::All(parts) => {
                    let mut total = ScoreSums::zeros(n_pictures);
                    for part in &parts {
                        total.add(part);
                    }
                    Some(total)
                }
                Pieces::LeftToOthers => None,
            },
        )
    }

    /// The `view-scores` job: s(I) and S(I) of every picture of the set; None for a child
    /// job of a sharded one, whose share of the Monte Carlo is done.
    pub async fn compute_view_scores(
        &self,
        request: &ViewScoresRequest,
        ctx: &JobContext,
    ) -> Result<Option<ViewScoresResult>, UrsaError> {
        request.check()?;
        let images = self.get_image_set(&request.image_set_id).await?.images;
        let catalog = Arc::new(catalog_of(&images, ReferenceView::default())?);
        let method = request.pipeline.method("pipeline")?;
        let data = self
            .model_data(&images, &request.pipeline.model, ctx)
            .await?;
        let started = Instant::now();
        let sums = self
            .score_sums(
                ctx,
                "scores",
                catalog.clone(),
                data.distances.clone(),
                method,
                request.shape,
                request.problems,
                request.seed.unwrap_or(0),
            )
            .await?;
        let Some(sums) = sums else {
            return Ok(None);
        };
        let seconds = started.elapsed().as_secs_f64();
        let scores = ViewScores::from_sums(&catalog, &sums);
        let pictures: Vec<PictureScore> = images
            .iter()
            .enumerate()
            .map(|(i, im)| PictureScore {
                image_id: im.id.clone(),
                individual: scores.individual[i],
                global: scores.global[i],
                individual_scaled: scores.individual_scaled[i],
                global_scaled: scores.global_scaled[i],
                problems: scores.count[i],
            })
            .collect();
        Ok(Some(ViewScoresResult {
            image_set_id: request.image_set_id.clone(),
            pipeline: request.pipeline.clone(),
            problems: sums.problems,
            mean_problem_size: sums.pictures as f64 / sums.problems.max(1) as f64,
            problems_per_s: sums.problems as f64 / seconds.max(1e-9),
            seed: request.seed.unwrap_or(0),
            pictures,
        }))
    }

    /// The `view-scorer` job: cross-validate the scorer kinds by category, train the chosen
    /// kind on every category, store it under `name`.
    pub async fn train_view_scorer(
        &self,
        request: &ViewScorerRequest,
        ctx: &JobContext,
    ) -> Result<ViewScorerResult, UrsaError> {
        request.check()?;
        let seed = request.seed.unwrap_or(0);
        let images = self.get_image_set(&request.image_set_id).await?.images;
        let catalog = Arc::new(catalog_of(&images, request.reference_view)?);
        if catalog.n_categories() < request.folds {
            return Err(UrsaError::invalid(
                "folds",
                format!("the set has only {} categories", catalog.n_categories()),
            ));
        }
        let method = request.pipeline.method("pipeline")?;
        let pipelines = request.pipelines();
        let mut models: BTreeMap<String, ModelData> = BTreeMap::new();
        for m in std::iter::once(&request.pipeline.model).chain(pipelines.iter().map(|p| &p.model))
        {
            if !models.contains_key(m) {
                let d = self.model_data(&images, m, ctx).await?;
                models.insert(m.clone(), d);
            }
        }
        let main = &models[&request.pipeline.model];
        let started = Instant::now();

        // Folds of categories, seeded.
        let mut order: Vec<usize> = (0..catalog.n_categories()).collect();
        order.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(seed));
        let fold_of: Vec<usize> = {
            let mut f = vec![0; order.len()];
            for (pos, &c) in order.iter().enumerate() {
                f[c] = pos % request.folds;
            }
            f
        };
        let mut folds = Vec::new();
        for fold in 0..request.folds {
            let train = Arc::new(catalog.restricted(|c| fold_of[c] != fold));
            let test = Arc::new(catalog.restricted(|c| fold_of[c] == fold));
            let stage_seed = seed.wrapping_add(1 + fold as u64);
            let train_sums = self
                .score_sums(
                    ctx,
                    &format!("fold{fold}/train"),
                    train.clone(),
                    main.distances.clone(),
                    method,
                    request.shape,
                    request.problems,
                    stage_seed,
                )
                .await?
                .ok_or_else(not_shared)?;
            let oracle_sums = self
                .score_sums(
                    ctx,
                    &format!("fold{fold}/oracle"),
                    test.clone(),
                    main.distances.clone(),
                    method,
                    request.shape,
                    request.problems,
                    stage_seed ^ 0x5eed,
                )
                .await?
                .ok_or_else(not_shared)?;
            let report = self
                .evaluate_fold(
                    request,
                    fold,
                    &train,
                    &test,
                    &train_sums,
                    &oracle_sums,
                    &models,
                    &pipelines,
                    stage_seed,
                )
                .await?;
            ctx.log(json!({"fold": fold, "rows": report.rows}));
            folds.push(report);
        }
        let report = summarize(
            folds,
            &request
                .pipelines()
                .iter()
                .map(PipelineSpec::label)
                .collect::<Vec<_>>(),
        );
        let kind = if request.scorer == "auto" {
            report.winner.clone()
        } else {
            request.scorer.clone()
        };

        // The stored scorer: scores over every category, trained on every scene.
        let all_sums = self
            .score_sums(
                ctx,
                "final",
                catalog.clone(),
                main.distances.clone(),
                method,
                request.shape,
                request.problems,
                seed,
            )
            .await?
            .ok_or_else(not_shared)?;
        let (features, cat, req) = (main.features.clone(), catalog.clone(), request.clone());
        let kind_for_fit = kind.clone();
        let scorer = tokio::task::spawn_blocking(move || {
            let scenes = training_scenes(&cat, &ViewScores::from_sums(&cat, &all_sums), &features);
            fit(&kind_for_fit, &scenes, req.scorer_params())
        })
        .await
        .map_err(|e| UrsaError::Internal(format!("training task failed: {e}")))?;
        let info = ViewScorerInfo {
            name: request.name.clone(),
            kind: kind.clone(),
            model: request.pipeline.model.clone(),
            summary: json!({
                "image_set_id": request.image_set_id,
                "pipeline": request.pipeline,
                "reference_view": request.reference_view,
                "dim": scorer.dim(),
                "n_categories": catalog.n_categories(),
                "n_scenes": catalog.scenes.len(),
                "problems": request.problems,
                "shape": request.shape,
                "seed": seed,
                "job_id": ctx.job_id,
                "evaluation": {
                    "summary": report.summary,
                    "comparisons": report.comparisons,
                    "headroom_recovered": report.headroom_recovered,
                    "winner": report.winner,
                },
                "seconds": started.elapsed().as_secs_f64(),
            }),
            created_at: now_rfc3339(),
        };
        let text = serde_json::to_string(&scorer)
            .map_err(|e| UrsaError::Internal(format!("scorer: {e}")))?;
        self.store.put_view_scorer(&info, &text).await?;
        Ok(ViewScorerResult {
            scorer: info,
            report,
        })
    }

    #[allow(clippy::too_many_arguments)]
    async fn evaluate_fold(
        &self,
        request: &ViewScorerRequest,
        fold: usize,
        train: &Arc<ViewCatalog>,
        test: &Arc<ViewCatalog>,
        train_sums: &ScoreSums,
        oracle_sums: &ScoreSums,
        models: &BTreeMap<String, ModelData>,
        pipelines: &[PipelineSpec],
        seed: u64,
    ) -> Result<FoldReport, UrsaError> {
        let main = &models[&request.pipeline.model];
        let (train, test) = (train.clone(), test.clone());
        let (train_scores, oracle) = (
            ViewScores::from_sums(&train, train_sums),
            ViewScores::from_sums(&test, oracle_sums),
        );
        let features = main.features.clone();
        let evaluated: Vec<(Arc<PairDistances>, SmallMethod, String)> = pipelines
            .iter()
            .map(|p| {
                Ok((
                    models[&p.model].distances.clone(),
                    p.method("evaluation_pipelines")?,
                    p.label(),
                ))
            })
            .collect::<Result<_, UrsaError>>()?;
        let req = request.clone();
        let permit = self.compute_permit().await?;
        permit
            .run("scorer evaluation", move || {
                let scenes = training_scenes(&train, &train_scores, &features);
                let fitted = fit_every_kind(&scenes, req.scorer_params());
                let predicted: Vec<Vec<Option<f64>>> = fitted
                    .iter()
                    .map(|scorer| predict_pictures(scorer, &test, &features))
                    .collect();
                let scorers = json!(fitted.iter().map(scorer_facts).collect::<Vec<_>>());
                let selectors = SelectorId::ALL.map(|s| match s {
                    SelectorId::Fixed => Selector::Fixed,
                    SelectorId::Rand => Selector::Random,
                    SelectorId::OptGlob => Selector::Best(&oracle.global),
                    SelectorId::OptInd => Selector::Best(&oracle.individual),
                    SelectorId::Learned(i) => Selector::Best(&predicted[i]),
                });
                let pipes: Vec<Pipeline> = evaluated
                    .iter()
                    .map(|(d, m, _)| Pipeline {
                        distances: d,
                        method: *m,
                    })
                    .collect();
                let out = evaluate_selectors(
                    &test,
                    &req.shape,
                    &selectors,
                    &pipes,
                    req.evaluation_problems,
                    seed,
                );
                let mut rows = Vec::new();
                let mut comparisons = Vec::new();
                for s in SelectorId::ALL {
                    for (pi, (_, _, label)) in evaluated.iter().enumerate() {
                        for (mi, metric) in METRICS.iter().enumerate() {
                            let e = Estimate::of(&out[s.position()][pi].values[mi]);
                            rows.push(row(s.name(), label, metric, e));
                        }
                    }
                }
                for li in 0..LEARNED.len() {
                    let scorer = SelectorId::Learned(li);
                    for baseline in SelectorId::baselines(li) {
                        for (pi, (_, _, label)) in evaluated.iter().enumerate() {
                            for (mi, metric) in METRICS.iter().enumerate() {
                                let d = Estimate::of_difference(
                                    &out[scorer.position()][pi].values[mi],
                                    &out[baseline.position()][pi].values[mi],
                                );
                                comparisons.push(Comparison {
                                    scorer: scorer.name().to_string(),
                                    baseline: baseline.name().to_string(),
                                    pipeline: label.clone(),
                                    metric: metric.to_string(),
                                    difference: d.mean,
                                    ci95: d.ci95,
                                });
                            }
                        }
                    }
                }
                FoldReport {
                    fold,
                    test_categories: test.category_names.clone(),
                    scorers,
                    rows,
                    comparisons,
                }
            })
            .await
    }

    pub async fn list_view_scorers(&self) -> Result<Vec<ViewScorerInfo>, UrsaError> {
        Ok(self.store.list_view_scorers().await?)
    }

    pub async fn get_view_scorer(&self, name: &str) -> Result<ViewScorerInfo, UrsaError> {
        self.store
            .get_view_scorer_info(name)
            .await?
            .ok_or_else(|| UrsaError::no_view_scorer(name))
    }

    /// The scorer `name` parsed, from the in-process cache when the stored version is the
    /// cached one (a scorer replaced under the same name is read again).
    async fn loaded_view_scorer(
        &self,
        name: &str,
    ) -> Result<(ViewScorerInfo, Arc<ViewScorer>), UrsaError> {
        let info = self.get_view_scorer(name).await?;
        let cached = self
            .view_scorers
            .lock()
            .expect("scorer cache")
            .get(name)
            .cloned();
        if let Some(c) = cached.filter(|c| c.created_at == info.created_at) {
            return Ok((info, c.scorer));
        }
        let (info, text) = self
            .store
            .get_view_scorer(name)
            .await?
            .ok_or_else(|| UrsaError::no_view_scorer(name))?;
        let scorer: ViewScorer = tokio::task::spawn_blocking(move || serde_json::from_str(&text))
            .await
            .map_err(|e| UrsaError::Internal(format!("parse task failed: {e}")))?
            .map_err(|e| UrsaError::Internal(format!("stored view scorer {}: {e}", info.name)))?;
        let scorer = Arc::new(scorer);
        self.view_scorers.lock().expect("scorer cache").insert(
            name.to_string(),
            LoadedScorer {
                created_at: info.created_at.clone(),
                scorer: scorer.clone(),
            },
        );
        Ok((info, scorer))
    }

    /// Scores candidate poses for the scene seen in the reference picture.
    pub async fn score_views(
        &self,
        request: ViewScoreRequest,
    ) -> Result<ViewScoreAnswer, UrsaError> {
        let reference = request.reference()?;
        self.score_views_of(&request.scorer, reference, &request.candidates)
            .await
    }

    /// [`Ursa::score_views`] with the reference already decoded (gRPC sends bytes).
    pub async fn score_views_of(
        &self,
        scorer_name: &str,
        reference: Reference,
        candidates: &[Candidate],
    ) -> Result<ViewScoreAnswer, UrsaError> {
        check_candidates(candidates)?;
        let (info, scorer) = self.loaded_view_scorer(scorer_name).await?;
        let features = match reference {
            Reference::ImageId(id) => {
                let record = self
                    .store
                    .get_image(&id)
                    .await?
                    .ok_or_else(|| UrsaError::not_found("image", &id))?;
                let f = self
                    .features_of(std::slice::from_ref(&record), &info.model)
                    .await?;
                f.data.iter().map(|&v| v as f32).collect::<Vec<f32>>()
            }
            Reference::Bytes(bytes) => {
                self.features_of_upload(
                    UploadedImage {
                        file_name: "reference".into(),
                        bytes,
                    },
                    &info.model,
                    "reference_image",
                )
                .await?
            }
        };
        if features.len() != scorer.dim() {
            return Err(UrsaError::Unavailable(format!(
                "model {} now gives {} features, the scorer was trained on {}: retrain it",
                info.model,
                features.len(),
                scorer.dim()
            )));
        }
        let poses: Vec<(f64, f64)> = candidates
            .iter()
            .map(|c| (c.theta_deg, c.phi_deg))
            .collect();
        let scores = scorer.predict(&features, &poses);
        Ok(ViewScoreAnswer {
            scorer: info.name,
            kind: info.kind,
            model: info.model,
            scores: ranked(candidates, &scores),
        })
    }
}
