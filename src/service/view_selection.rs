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

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Instant;

use base64::Engine;
use ndarray::Array2;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};
use serde_json::json;

use super::jobs::JobContext;
use super::views::{Candidate, MAX_CANDIDATES};
use super::{LoadedScorer, UploadedImage, Ursa, UrsaError};
use crate::model::{ImageRecord, View, ViewScorerInfo, now_rfc3339};
use crate::semantic::problems::ProblemShape;
use crate::semantic::scorers::{
    EnsembleParams, EnsembleScorer, KnnParams, KnnScorer, MlpParams, MlpScorer, TrainingScene,
    ViewScorer,
};
use crate::semantic::scores::{ScoreSetup, ScoreSums, ViewScores, score_chunks};
use crate::semantic::selection::{Estimate, METRICS, Pipeline, Selector, evaluate_selectors};
use crate::semantic::small::{PairDistances, SmallMethod};
use crate::semantic::{CatalogError, PictureInfo, ViewCatalog};

/// Problems per chunk (one random stream each) and chunks per checkpoint.
const CHUNK_PROBLEMS: u64 = 2_000;
const CHUNKS_PER_CHECKPOINT: u64 = 50;
/// Most Monte Carlo problems one job may ask for (the thesis solved 3e7).
pub const MAX_PROBLEMS: u64 = 100_000_000;

fn default_model() -> String {
    "efficientnet-lite0".into()
}
fn default_algorithm() -> String {
    "ward".into()
}
fn default_problems() -> u64 {
    200_000
}
fn default_folds() -> usize {
    5
}
fn default_evaluation_problems() -> u64 {
    10_000
}
fn default_scorer() -> String {
    "auto".into()
}

/// A clustering pipeline: feature extractor and algorithm (`ward`, `average`, `complete`,
/// `single`, `kmeans`).
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineSpec {
    #[serde(default = "default_model")]
    pub model: String,
    #[serde(default = "default_algorithm")]
    pub algorithm: String,
}

impl Default for PipelineSpec {
    fn default() -> Self {
        PipelineSpec {
            model: default_model(),
            algorithm: default_algorithm(),
        }
    }
}

impl PipelineSpec {
    fn method(&self, field: &str) -> Result<SmallMethod, UrsaError> {
        SmallMethod::parse(&self.algorithm).ok_or_else(|| {
            UrsaError::invalid(
                format!("{field}.algorithm"),
                "must be one of ward, average, complete, single, kmeans",
            )
        })
    }

    pub fn label(&self) -> String {
        format!("{}+{}", self.model, self.algorithm)
    }
}

/// Pose of the scenes' reference views.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReferenceView {
    pub theta_deg: f64,
    pub phi_deg: f64,
}

/// Parameters of the `view-scores` job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewScoresRequest {
    pub image_set_id: String,
    #[serde(default)]
    pub pipeline: PipelineSpec,
    #[serde(default = "default_problems")]
    pub problems: u64,
    #[serde(default)]
    pub shape: ProblemShape,
    #[serde(default)]
    pub seed: Option<u64>,
}

/// Parameters of the `view-scorer` job (`POST /v1/view-scorers`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewScorerRequest {
    pub name: String,
    pub image_set_id: String,
    /// The pipeline the scores are computed with (and whose features the scorer reads).
    #[serde(default)]
    pub pipeline: PipelineSpec,
    /// Monte Carlo problems for each score computation (per fold and for the final scorer).
    #[serde(default = "default_problems")]
    pub problems: u64,
    #[serde(default)]
    pub shape: ProblemShape,
    #[serde(default)]
    pub reference_view: ReferenceView,
    /// Cross-validation folds over the categories.
    #[serde(default = "default_folds")]
    pub folds: usize,
    /// Problems drawn from the held-out categories of each fold.
    #[serde(default = "default_evaluation_problems")]
    pub evaluation_problems: u64,
    /// Pipelines of the evaluation; default: the scoring pipeline and K-means on its features.
    #[serde(default)]
    pub evaluation_pipelines: Vec<PipelineSpec>,
    /// `auto` (the kind that wins the cross-validation), `knn`, `mlp` or `ensemble` (the kNN
    /// and `ensemble.networks` networks, their standardised predictions averaged).
    #[serde(default = "default_scorer")]
    pub scorer: String,
    #[serde(default)]
    pub knn: KnnParams,
    #[serde(default)]
    pub mlp: MlpParams,
    #[serde(default)]
    pub ensemble: EnsembleParams,
    #[serde(default)]
    pub seed: Option<u64>,
}

fn check_common(
    pipeline: &PipelineSpec,
    problems: u64,
    shape: &ProblemShape,
) -> Result<(), UrsaError> {
    pipeline.method("pipeline")?;
    if !(1..=MAX_PROBLEMS).contains(&problems) {
        return Err(UrsaError::invalid(
            "problems",
            format!("must be in 1..={MAX_PROBLEMS}"),
        ));
    }
    shape
        .check()
        .map_err(|(field, why)| UrsaError::invalid(format!("shape.{field}"), why))
}

impl ViewScoresRequest {
    pub fn check(&self) -> Result<(), UrsaError> {
        check_common(&self.pipeline, self.problems, &self.shape)
    }
}

impl ViewScorerRequest {
    pub fn check(&self) -> Result<(), UrsaError> {
        super::resource_name(Some(self.name.clone()), "")?;
        check_common(&self.pipeline, self.problems, &self.shape)?;
        if !(2..=20).contains(&self.folds) {
            return Err(UrsaError::invalid("folds", "must be in 2..=20"));
        }
        if !(100..=10_000_000).contains(&self.evaluation_problems) {
            return Err(UrsaError::invalid(
                "evaluation_problems",
                "must be in 100..=10000000",
            ));
        }
        for (i, p) in self.evaluation_pipelines.iter().enumerate() {
            p.method(&format!("evaluation_pipelines[{i}]"))?;
        }
        if self.scorer != "auto" && !LEARNED.contains(&self.scorer.as_str()) {
            return Err(UrsaError::invalid(
                "scorer",
                "must be auto, knn, mlp or ensemble",
            ));
        }
        let r = self.reference_view;
        if !(r.theta_deg.is_finite() && r.phi_deg.is_finite()) {
            return Err(UrsaError::invalid(
                "reference_view",
                "angles must be finite",
            ));
        }
        let k = self.knn;
        if k.temperature.is_some_and(|t| !(t.is_finite() && t >= 0.0)) {
            return Err(UrsaError::invalid(
                "knn.temperature",
                "must be a finite number >= 0 (0: equal weights; absent: chosen by validation)",
            ));
        }
        if k.neighbours > 10_000 {
            return Err(UrsaError::invalid(
                "knn.neighbours",
                "must be in 0..=10000 (0: chosen by validation)",
            ));
        }
        if !(k.bandwidth_deg.is_finite() && (0.0..=360.0).contains(&k.bandwidth_deg)) {
            return Err(UrsaError::invalid(
                "knn.bandwidth_deg",
                "must be in [0, 360] (0: chosen by validation)",
            ));
        }
        let m = self.mlp;
        let bad = |f: &str, why: &str| Err(UrsaError::invalid(format!("mlp.{f}"), why));
        if !(1..=4096).contains(&m.hidden_features) {
            return bad("hidden_features", "must be in 1..=4096");
        }
        if !(1..=4096).contains(&m.hidden_joint) {
            return bad("hidden_joint", "must be in 1..=4096");
        }
        if !(0.0..0.95).contains(&m.dropout) {
            return bad("dropout", "must be in [0, 0.95)");
        }
        if !(1..=2000).contains(&m.epochs) {
            return bad("epochs", "must be in 1..=2000");
        }
        if !(1..=65_536).contains(&m.batch) {
            return bad("batch", "must be in 1..=65536");
        }
        if !(m.learning_rate.is_finite() && m.learning_rate > 0.0 && m.learning_rate < 1.0) {
            return bad("learning_rate", "must be in (0, 1)");
        }
        if !(m.weight_decay.is_finite() && (0.0..1.0).contains(&m.weight_decay)) {
            return bad("weight_decay", "must be in [0, 1)");
        }
        if !(1..=16).contains(&self.ensemble.networks) {
            return Err(UrsaError::invalid("ensemble.networks", "must be in 1..=16"));
        }
        Ok(())
    }

    fn pipelines(&self) -> Vec<PipelineSpec> {
        if self.evaluation_pipelines.is_empty() {
            vec![
                self.pipeline.clone(),
                PipelineSpec {
                    model: self.pipeline.model.clone(),
                    algorithm: "kmeans".into(),
                },
            ]
        } else {
            self.evaluation_pipelines.clone()
        }
    }
}

/// The body of `POST /v1/view-scores`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewScoreRequest {
    pub scorer: String,
    #[serde(default)]
    pub reference_image_id: Option<String>,
    #[serde(default)]
    pub reference_image_base64: Option<String>,
    pub candidates: Vec<Candidate>,
}

/// Where the reference picture of a scoring request comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum Reference {
    /// A stored picture of any set.
    ImageId(String),
    /// Encoded bytes; `field` names them in errors.
    Bytes { bytes: Vec<u8>, field: &'static str },
}

impl ViewScoreRequest {
    /// Exactly one of the two reference fields, decoded.
    pub fn reference(&self) -> Result<Reference, UrsaError> {
        match (&self.reference_image_id, &self.reference_image_base64) {
            (Some(id), None) => Ok(Reference::ImageId(id.clone())),
            (None, Some(b64)) => {
                let bytes = base64::engine::general_purpose::STANDARD
                    .decode(b64.trim())
                    .map_err(|e| {
                        UrsaError::invalid("reference_image_base64", format!("not base64: {e}"))
                    })?;
                Ok(Reference::Bytes {
                    bytes,
                    field: "reference_image_base64",
                })
            }
            _ => Err(UrsaError::invalid(
                "reference_image_id",
                "give exactly one of reference_image_id and reference_image_base64",
            )),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScoredPose {
    pub theta_deg: f64,
    pub phi_deg: f64,
    pub score: f64,
    /// 1 for the best candidate.
    pub rank: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ViewScoreAnswer {
    pub scorer: String,
    pub kind: String,
    pub model: String,
    pub scores: Vec<ScoredPose>,
}

/// Candidates on the upper half-sphere, finite, not too many.
pub fn check_candidates(candidates: &[Candidate]) -> Result<(), UrsaError> {
    if candidates.is_empty() || candidates.len() > MAX_CANDIDATES {
        return Err(UrsaError::invalid(
            "candidates",
            format!("must hold 1 to {MAX_CANDIDATES} poses"),
        ));
    }
    for (i, c) in candidates.iter().enumerate() {
        if !c.theta_deg.is_finite() || c.theta_deg.abs() > 720.0 {
            return Err(UrsaError::invalid(
                format!("candidates[{i}].theta_deg"),
                "must be a finite angle in [-720, 720] degrees",
            ));
        }
        if !(c.phi_deg.is_finite() && (0.0..=90.0).contains(&c.phi_deg)) {
            return Err(UrsaError::invalid(
                format!("candidates[{i}].phi_deg"),
                "must be in [0, 90] degrees (the upper half-sphere)",
            ));
        }
    }
    Ok(())
}

/// Ranks 1..n by decreasing score (ties: the earlier candidate first).
fn ranked(candidates: &[Candidate], scores: &[f64]) -> Vec<ScoredPose> {
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]).then(a.cmp(&b)));
    let mut rank = vec![0; scores.len()];
    for (r, &i) in order.iter().enumerate() {
        rank[i] = r + 1;
    }
    candidates
        .iter()
        .zip(scores)
        .zip(rank)
        .map(|((c, &score), rank)| ScoredPose {
            theta_deg: c.theta_deg,
            phi_deg: c.phi_deg,
            score,
            rank,
        })
        .collect()
}

/// The hierarchy of a set from its pictures' metadata; errors name the picture's field.
fn catalog_of(images: &[ImageRecord], reference: ReferenceView) -> Result<ViewCatalog, UrsaError> {
    let mut pictures = Vec::with_capacity(images.len());
    for (i, im) in images.iter().enumerate() {
        let m = &im.metadata;
        let label = m.label.clone().ok_or_else(|| {
            UrsaError::invalid(
                format!("metadata[{i}].label"),
                "view selection needs every picture's category",
            )
        })?;
        let Some(View::Angles {
            theta_deg,
            phi_deg,
            object_azimuth_deg,
        }) = m.view
        else {
            return Err(UrsaError::invalid(
                format!("metadata[{i}].view"),
                "view selection needs every picture's pose as {\"theta_deg\", \"phi_deg\"}",
            ));
        };
        let object = m.object_id.clone().unwrap_or_else(|| label.clone());
        pictures.push(PictureInfo {
            scene: m.scene.clone().unwrap_or_else(|| object.clone()),
            object,
            category: label,
            theta_deg,
            phi_deg,
            object_azimuth_deg,
        });
    }
    ViewCatalog::new(&pictures, (reference.theta_deg, reference.phi_deg)).map_err(
        |CatalogError::Invalid { field, message }| {
            UrsaError::invalid(format!("metadata.{field}"), message)
        },
    )
}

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

/// One row of an evaluation table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SelectorRow {
    pub selector: String,
    pub pipeline: String,
    pub metric: String,
    pub mean: f64,
    pub ci95: f64,
    pub n: usize,
}

/// A learned scorer against a baseline: paired difference of one metric.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Comparison {
    pub scorer: String,
    pub baseline: String,
    pub pipeline: String,
    pub metric: String,
    pub difference: f64,
    pub ci95: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FoldReport {
    pub fold: usize,
    pub test_categories: Vec<String>,
    /// What each learned scorer ended up with (the kNN's chosen neighbours and kernel, the
    /// network's training error).
    pub scorers: serde_json::Value,
    pub rows: Vec<SelectorRow>,
    pub comparisons: Vec<Comparison>,
}

/// Cross-validated evaluation of the view selectors (Tables 6.2/6.3 style).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SelectionReport {
    pub folds: Vec<FoldReport>,
    /// Mean over folds; `ci95` combines the folds' intervals (independent problems).
    pub summary: Vec<SelectorRow>,
    pub comparisons: Vec<Comparison>,
    /// (learned - RAND) / (OPT_ind - RAND) per learned kind, pipeline and metric.
    pub headroom_recovered: Vec<SelectorRow>,
    pub winner: String,
}

/// The learned scorer kinds, in the order of the selectors after the four baselines.
const LEARNED: [&str; 3] = ["knn", "mlp", "ensemble"];
const SELECTORS: [&str; 7] = [
    "FIXED", "RAND", "OPT_glob", "OPT_ind", "knn", "mlp", "ensemble",
];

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

    /// Monte Carlo sums over `problems` problems, in checkpointed groups of chunks: a group
    /// stored under `stage` by an earlier run of the same job is read back, not recomputed.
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
    ) -> Result<ScoreSums, UrsaError> {
        let chunks = problems.div_ceil(CHUNK_PROBLEMS);
        let groups = chunks.div_ceil(CHUNKS_PER_CHECKPOINT);
        let mut total = ScoreSums::zeros(catalog.n_pictures);
        let started = Instant::now();
        for g in 0..groups {
            if ctx.should_stop() {
                return Err(UrsaError::Cancelled);
            }
            let key = format!("{stage}/{g}");
            let stored = if ctx.job_id.is_empty() {
                None
            } else {
                self.store.load_checkpoint(&ctx.job_id, &key).await?
            };
            let sums = match stored.and_then(|t| serde_json::from_str::<ScoreSums>(&t).ok()) {
                Some(s) => s,
                None => {
                    let (catalog, distances) = (catalog.clone(), distances.clone());
                    let first = g * CHUNKS_PER_CHECKPOINT;
                    let last = ((g + 1) * CHUNKS_PER_CHECKPOINT).min(chunks);
                    let permit = self.compute_permit().await?;
                    let sums = permit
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
                        .await?;
                    if !ctx.job_id.is_empty() {
                        let text = serde_json::to_string(&sums)
                            .map_err(|e| UrsaError::Internal(format!("checkpoint: {e}")))?;
                        self.store.save_checkpoint(&ctx.job_id, &key, &text).await?;
                    }
                    sums
                }
            };
            total.add(&sums);
            ctx.report(
                (g + 1) as f64 / groups as f64,
                format!(
                    "{stage}: {} problems ({:.0} problems/s)",
                    total.problems,
                    total.problems as f64 / started.elapsed().as_secs_f64().max(1e-9)
                ),
            );
        }
        Ok(total)
    }

    /// The `view-scores` job: s(I) and S(I) of every picture of the set.
    pub async fn compute_view_scores(
        &self,
        request: &ViewScoresRequest,
        ctx: &JobContext,
    ) -> Result<serde_json::Value, UrsaError> {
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
        Ok(json!({
            "image_set_id": request.image_set_id,
            "pipeline": request.pipeline,
            "problems": sums.problems,
            "mean_problem_size": sums.pictures as f64 / sums.problems.max(1) as f64,
            "problems_per_s": sums.problems as f64 / seconds.max(1e-9),
            "seed": request.seed.unwrap_or(0),
            "pictures": pictures,
        }))
    }

    /// The `view-scorer` job: cross-validate the scorer kinds by category, train the chosen
    /// kind on every category, store it under `name`.
    pub async fn train_view_scorer(
        &self,
        request: &ViewScorerRequest,
        ctx: &JobContext,
    ) -> Result<serde_json::Value, UrsaError> {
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
                .await?;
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
                .await?;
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
        let report = summarize(folds, request);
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
            .await?;
        let (features, cat, req) = (main.features.clone(), catalog.clone(), request.clone());
        let kind_for_fit = kind.clone();
        let scorer = tokio::task::spawn_blocking(move || {
            let scenes = training_scenes(&cat, &ViewScores::from_sums(&cat, &all_sums), &features);
            fit(&kind_for_fit, &scenes, &req)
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
        Ok(json!({"scorer": info, "report": report}))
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
                let fitted = fit_every_kind(&scenes, &req);
                let predicted: Vec<Vec<Option<f64>>> = fitted
                    .iter()
                    .map(|scorer| predict_pictures(scorer, &test, &features))
                    .collect();
                let scorers = json!(fitted.iter().map(scorer_facts).collect::<Vec<_>>());
                let selectors = [
                    Selector::Fixed,
                    Selector::Random,
                    Selector::Best(&oracle.global),
                    Selector::Best(&oracle.individual),
                    Selector::Best(&predicted[0]),
                    Selector::Best(&predicted[1]),
                    Selector::Best(&predicted[2]),
                ];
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
                for (si, name) in SELECTORS.iter().enumerate() {
                    for (pi, (_, _, label)) in evaluated.iter().enumerate() {
                        for (mi, metric) in METRICS.iter().enumerate() {
                            let e = Estimate::of(&out[si][pi].values[mi]);
                            rows.push(row(name, label, metric, e));
                        }
                    }
                }
                for (li, kind) in LEARNED.iter().enumerate() {
                    // FIXED and RAND; the later kinds also against the kNN, the simplest, which
                    // the winner rule of `summarize` needs.
                    let baselines = (0..2).chain((li > 0).then_some(4));
                    for bi in baselines {
                        let baseline = SELECTORS[bi];
                        for (pi, (_, _, label)) in evaluated.iter().enumerate() {
                            for (mi, metric) in METRICS.iter().enumerate() {
                                let d = Estimate::of_difference(
                                    &out[4 + li][pi].values[mi],
                                    &out[bi][pi].values[mi],
                                );
                                comparisons.push(Comparison {
                                    scorer: kind.to_string(),
                                    baseline: baseline.to_string(),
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
            .ok_or_else(|| UrsaError::not_found("view scorer", name))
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
            .ok_or_else(|| UrsaError::not_found("view scorer", name))?;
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
            Reference::Bytes { bytes, field } => {
                self.features_of_upload(
                    UploadedImage {
                        file_name: "reference".into(),
                        bytes,
                    },
                    &info.model,
                    field,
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

fn row(selector: &str, pipeline: &str, metric: &str, e: Estimate) -> SelectorRow {
    SelectorRow {
        selector: selector.into(),
        pipeline: pipeline.into(),
        metric: metric.into(),
        mean: e.mean,
        ci95: e.ci95,
        n: e.n,
    }
}

/// The parameters a trained scorer ended up with, for the report.
fn scorer_facts(scorer: &ViewScorer) -> serde_json::Value {
    let knn =
        |k: &KnnScorer| json!({"kind": "knn", "params": k.params, "validation": k.validation});
    let mlp = |m: &MlpScorer| json!({"kind": "mlp", "params": m.params, "train_mse": m.train_mse});
    match scorer {
        ViewScorer::Knn(k) => knn(k),
        ViewScorer::Mlp(m) => mlp(m),
        ViewScorer::Ensemble(e) => {
            json!({
                "kind": "ensemble",
                "knn": knn(&e.knn),
                "networks": e.networks.iter().map(mlp).collect::<Vec<_>>(),
            })
        }
    }
}

/// Training scenes of the scenes that have a reference view, with the turned copies of the
/// objects whose azimuths are known ([`ViewCatalog::training_layouts`]).
fn training_scenes(
    catalog: &ViewCatalog,
    scores: &ViewScores,
    features: &Array2<f32>,
) -> Vec<TrainingScene> {
    catalog
        .training_layouts()
        .into_iter()
        .filter_map(|l| {
            let (views, raw): (Vec<(f64, f64, f64)>, Vec<f64>) = l
                .views
                .iter()
                .filter_map(|v| {
                    let (theta, phi) = v.pose;
                    Some((
                        (theta, phi, scores.individual_scaled[v.picture]?),
                        scores.individual[v.picture]?,
                    ))
                })
                .unzip();
            (!views.is_empty()).then(|| TrainingScene {
                category: catalog.scenes[l.scene].category,
                reference: features.row(l.reference).to_vec(),
                views,
                raw,
            })
        })
        .collect()
}

/// Fits a scorer of `kind` (one of [`LEARNED`]) on `scenes` ([`training_scenes`]).
fn fit(kind: &str, scenes: &[TrainingScene], request: &ViewScorerRequest) -> ViewScorer {
    let knn = || KnnScorer::fit(scenes, request.knn);
    match kind {
        "mlp" => ViewScorer::Mlp(MlpScorer::fit(scenes, request.mlp)),
        "ensemble" => ViewScorer::Ensemble(EnsembleScorer::fit(
            scenes,
            knn(),
            None,
            request.mlp,
            request.ensemble,
        )),
        _ => ViewScorer::Knn(knn()),
    }
}

/// One scorer of every kind of [`LEARNED`], in its order; the ensemble is made of the other
/// two (and its further networks) rather than fitted again.
fn fit_every_kind(scenes: &[TrainingScene], request: &ViewScorerRequest) -> Vec<ViewScorer> {
    let knn = KnnScorer::fit(scenes, request.knn);
    let mlp = MlpScorer::fit(scenes, request.mlp);
    vec![
        ViewScorer::Knn(knn.clone()),
        ViewScorer::Mlp(mlp.clone()),
        ViewScorer::Ensemble(EnsembleScorer::fit(
            scenes,
            knn,
            Some(mlp),
            request.mlp,
            request.ensemble,
        )),
    ]
}

/// A scorer's predictions for every picture of the catalog's scenes (`None` elsewhere and
/// for scenes without a reference view).
fn predict_pictures(
    scorer: &ViewScorer,
    catalog: &ViewCatalog,
    features: &Array2<f32>,
) -> Vec<Option<f64>> {
    let mut out = vec![None; catalog.n_pictures];
    for s in &catalog.scenes {
        let Some(r) = s.reference else { continue };
        let poses: Vec<(f64, f64)> = s.pictures.iter().map(|&p| catalog.angles[p]).collect();
        let reference = features.row(r).to_vec();
        for (&p, v) in s.pictures.iter().zip(scorer.predict(&reference, &poses)) {
            out[p] = Some(v);
        }
    }
    out
}

/// Mean over folds, comparisons, headroom, and the winning kind (the better mean FM under
/// the first pipeline).
fn summarize(folds: Vec<FoldReport>, request: &ViewScorerRequest) -> SelectionReport {
    let n = folds.len() as f64;
    let combine = |rows: Vec<&SelectorRow>| -> (f64, f64, usize) {
        let mean = rows.iter().map(|r| r.mean).sum::<f64>() / n;
        let ci = rows.iter().map(|r| r.ci95 * r.ci95).sum::<f64>().sqrt() / n;
        (mean, ci, rows.iter().map(|r| r.n).sum())
    };
    let mut summary = Vec::new();
    for (i, r) in folds[0].rows.iter().enumerate() {
        let (mean, ci95, count) = combine(folds.iter().map(|f| &f.rows[i]).collect());
        summary.push(SelectorRow {
            mean,
            ci95,
            n: count,
            ..r.clone()
        });
    }
    let mut comparisons = Vec::new();
    for (i, c) in folds[0].comparisons.iter().enumerate() {
        let all: Vec<&Comparison> = folds.iter().map(|f| &f.comparisons[i]).collect();
        comparisons.push(Comparison {
            difference: all.iter().map(|c| c.difference).sum::<f64>() / n,
            ci95: all.iter().map(|c| c.ci95 * c.ci95).sum::<f64>().sqrt() / n,
            ..c.clone()
        });
    }
    let find = |sel: &str, pipe: &str, metric: &str| {
        summary
            .iter()
            .find(|r| r.selector == sel && r.pipeline == pipe && r.metric == metric)
            .map_or(f64::NAN, |r| r.mean)
    };
    let mut headroom = Vec::new();
    let pipelines = request.pipelines();
    for kind in LEARNED {
        for p in &pipelines {
            for metric in METRICS {
                let (l, rand, opt) = (
                    find(kind, &p.label(), metric),
                    find("RAND", &p.label(), metric),
                    find("OPT_ind", &p.label(), metric),
                );
                headroom.push(SelectorRow {
                    selector: kind.into(),
                    pipeline: p.label(),
                    metric: metric.into(),
                    mean: (l - rand) / (opt - rand),
                    // Intervals of a ratio are not estimated.
                    ci95: 0.0,
                    n: 0,
                });
            }
        }
    }
    let first = pipelines[0].label();
    let winner = choose_winner(&summary, &comparisons, &first);
    SelectionReport {
        folds,
        summary,
        comparisons,
        headroom_recovered: headroom,
        winner: winner.into(),
    }
}

/// The kind a `view-scorer` job ships: the kNN, unless another kind beats it in FM under
/// pipeline `first` by more than the 95% interval of their paired difference; then the best
/// such kind. A kind that wins by noise is not worth its complexity, and the networks of a
/// small set can tie the kNN in the folds and still be far worse when trained once on
/// everything.
fn choose_winner(summary: &[SelectorRow], comparisons: &[Comparison], first: &str) -> &'static str {
    let fm = |kind: &str| {
        summary
            .iter()
            .find(|r| r.selector == kind && r.pipeline == first && r.metric == "fm")
            .map_or(f64::NAN, |r| r.mean)
    };
    let clearly_better = |kind: &str| {
        comparisons.iter().any(|c| {
            c.scorer == kind
                && c.baseline == "knn"
                && c.pipeline == first
                && c.metric == "fm"
                && c.difference - c.ci95 > 0.0
        })
    };
    LEARNED
        .iter()
        .copied()
        .filter(|&kind| kind == "knn" || clearly_better(kind))
        .reduce(|best, kind| if fm(kind) > fm(best) { kind } else { best })
        .unwrap_or("knn")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fm_row(selector: &str, mean: f64) -> SelectorRow {
        SelectorRow {
            selector: selector.into(),
            pipeline: "p".into(),
            metric: "fm".into(),
            mean,
            ci95: 0.001,
            n: 100,
        }
    }

    fn against_knn(scorer: &str, difference: f64, ci95: f64) -> Comparison {
        Comparison {
            scorer: scorer.into(),
            baseline: "knn".into(),
            pipeline: "p".into(),
            metric: "fm".into(),
            difference,
            ci95,
        }
    }

    #[test]
    fn the_knn_ships_unless_another_kind_is_clearly_better() {
        let summary = [
            fm_row("knn", 0.90),
            fm_row("mlp", 0.91),
            fm_row("ensemble", 0.92),
        ];
        // Both ahead by less than their intervals: the kNN.
        let tied = [
            against_knn("mlp", 0.01, 0.02),
            against_knn("ensemble", 0.02, 0.03),
        ];
        assert_eq!(choose_winner(&summary, &tied, "p"), "knn");
        // Both clearly ahead: the better one.
        let ahead = [
            against_knn("mlp", 0.01, 0.002),
            against_knn("ensemble", 0.02, 0.002),
        ];
        assert_eq!(choose_winner(&summary, &ahead, "p"), "ensemble");
        // Only the network clearly ahead: the network, though the ensemble's mean is higher.
        let one = [
            against_knn("mlp", 0.01, 0.002),
            against_knn("ensemble", 0.02, 0.03),
        ];
        assert_eq!(choose_winner(&summary, &one, "p"), "mlp");
        // Another pipeline's comparisons do not count.
        assert_eq!(choose_winner(&summary, &ahead, "q"), "knn");
    }
}
