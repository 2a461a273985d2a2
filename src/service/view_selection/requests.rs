//! The requests of view selection (`view-scores` and `view-scorer` jobs, scoring candidate
//! poses) with their checks, the answer of a scoring, and the catalog of a set's pictures.

use base64::Engine;
use serde::{Deserialize, Serialize};

use super::MAX_PROBLEMS;
use crate::model::{ImageRecord, View};
use crate::semantic::problems::ProblemShape;
use crate::semantic::scorers::{EnsembleParams, KnnParams, MlpParams};
use crate::semantic::small::SmallMethod;
use crate::semantic::validation::{LEARNED, ScorerParams};
use crate::semantic::{CatalogError, PictureInfo, ViewCatalog};
use crate::service::UrsaError;
use crate::service::views::Candidate;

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
#[derive(
    Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize, utoipa::ToSchema,
)]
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
    pub(super) fn method(&self, field: &str) -> Result<SmallMethod, UrsaError> {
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
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, utoipa::ToSchema)]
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
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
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
    #[schema(value_type = Object)]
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
    #[schema(value_type = Object)]
    pub knn: KnnParams,
    #[serde(default)]
    #[schema(value_type = Object)]
    pub mlp: MlpParams,
    #[serde(default)]
    #[schema(value_type = Object)]
    pub ensemble: EnsembleParams,
    #[serde(default)]
    pub seed: Option<u64>,
}

impl ViewScoresRequest {
    /// Every parameter at its default.
    pub fn new(image_set_id: String) -> ViewScoresRequest {
        ViewScoresRequest {
            image_set_id,
            pipeline: PipelineSpec::default(),
            problems: default_problems(),
            shape: ProblemShape::default(),
            seed: None,
        }
    }
}

impl ViewScorerRequest {
    /// Every parameter at its default.
    pub fn new(name: String, image_set_id: String) -> ViewScorerRequest {
        ViewScorerRequest {
            name,
            image_set_id,
            pipeline: PipelineSpec::default(),
            problems: default_problems(),
            shape: ProblemShape::default(),
            reference_view: ReferenceView::default(),
            folds: default_folds(),
            evaluation_problems: default_evaluation_problems(),
            evaluation_pipelines: Vec::new(),
            scorer: default_scorer(),
            knn: KnnParams::default(),
            mlp: MlpParams::default(),
            ensemble: EnsembleParams::default(),
            seed: None,
        }
    }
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
        crate::service::resource_name(Some(self.name.clone()), "")?;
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

    /// The hyperparameters of the three scorer kinds.
    pub fn scorer_params(&self) -> ScorerParams {
        ScorerParams {
            knn: self.knn,
            mlp: self.mlp,
            ensemble: self.ensemble,
        }
    }

    pub(super) fn pipelines(&self) -> Vec<PipelineSpec> {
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
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ViewScoreRequest {
    pub scorer: String,
    #[serde(default)]
    pub reference_image_id: Option<String>,
    /// The encoded picture (PNG, JPEG) in base64, as protobuf's JSON mapping writes bytes:
    /// the same name as gRPC's `reference_image`.
    #[serde(default)]
    pub reference_image: Option<String>,
    pub candidates: Vec<Candidate>,
}

/// Where the reference picture of a scoring request comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum Reference {
    /// A stored picture of any set.
    ImageId(String),
    /// Encoded bytes (`reference_image` in errors).
    Bytes(Vec<u8>),
}

impl Reference {
    /// Exactly one of a stored picture and encoded bytes: the rule of both faces.
    pub fn one_of(image_id: Option<String>, image: Option<Vec<u8>>) -> Result<Self, UrsaError> {
        match (image_id, image) {
            (Some(id), None) => Ok(Reference::ImageId(id)),
            (None, Some(bytes)) => Ok(Reference::Bytes(bytes)),
            _ => Err(UrsaError::invalid(
                "reference_image_id",
                "give exactly one of reference_image_id and reference_image",
            )),
        }
    }
}

impl ViewScoreRequest {
    /// The reference, its base64 decoded.
    pub fn reference(&self) -> Result<Reference, UrsaError> {
        let bytes = self
            .reference_image
            .as_deref()
            .map(|b64| {
                base64::engine::general_purpose::STANDARD
                    .decode(b64.trim())
                    .map_err(|e| UrsaError::invalid("reference_image", format!("not base64: {e}")))
            })
            .transpose()?;
        Reference::one_of(self.reference_image_id.clone(), bytes)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct ScoredPose {
    pub theta_deg: f64,
    pub phi_deg: f64,
    pub score: f64,
    /// 1 for the best candidate.
    pub rank: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct ViewScoreAnswer {
    pub scorer: String,
    pub kind: String,
    pub model: String,
    pub scores: Vec<ScoredPose>,
}

/// Ranks 1..n by decreasing score (ties: the earlier candidate first).
pub(super) fn ranked(candidates: &[Candidate], scores: &[f64]) -> Vec<ScoredPose> {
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
pub(super) fn catalog_of(
    images: &[ImageRecord],
    reference: ReferenceView,
) -> Result<ViewCatalog, UrsaError> {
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
            scene: super::choice::scene_of(m).unwrap_or_else(|| object.clone()),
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
