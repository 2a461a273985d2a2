//! The sorting evaluation of thesis chapter 5 on an image set whose pictures carry
//! `condition`, `label` (class) and `object_id` metadata (the tool dataset's layout
//! `conditionC/CLASS/IJ.jpg` uploaded by `ursa eval sorting`):
//!
//! - Table 5.2: `problems` sampled problems per condition, each one random picture per
//!   object, clustered by ward agglomerative and K-means into as many bins as classes; mean
//!   NMI and purity.
//! - Table 5.4: MVEC over the pictures of each object (`draws` draws, ward per draw,
//!   average-linkage consensus), repeated for `repeats` seeds; mean NMI and purity.
//! - Beside it, the `dmvc` sorting of a session over all the models (deep multi-view
//!   clustering of every picture, each object in the bin of most of its pictures), for
//!   `repeats` seeds, once per `dmvc` entry (a session's `variant` and `retrain`).
//!
//! Runs as the `evaluation` job kind (its report is the job's result) and from the CLI.

use std::collections::BTreeMap;
use std::time::Instant;

use ndarray::ArrayView2;
use serde::{Deserialize, Serialize};

use super::clusterings::dmvc_variant;
use super::features::SetFeatures;
use super::{
    ClusterParams, ClusterRequest, FeatureRequest, JobContext, Ursa, UrsaError, elapsed_ms,
};
use crate::cluster::agglomerative::Linkage;
use crate::cluster::dispatch::Algorithm;
use crate::cluster::kmeans::KMeansParams;
use crate::cluster::mvnet::Variant;
use crate::eval::sampled_problems;
use crate::metrics;
use crate::model::ImageRecord;
use crate::sorting::{SortMethod, SortProblem, decide_by_pictures, sort_objects};

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct EvaluationRequest {
    pub image_set_id: String,
    /// Default: every ready model.
    #[serde(default)]
    pub models: Option<Vec<String>>,
    #[serde(default = "default_problems")]
    pub problems: u64,
    #[serde(default = "default_draws")]
    pub draws: u64,
    #[serde(default = "default_repeats")]
    pub repeats: u64,
    #[serde(default)]
    pub seed: u64,
    /// The dmvc sessions reported on each condition, by their `variant` and `retrain`.
    /// Unset: one, a session's defaults (`mvnet`, no retraining); `[]`: none.
    #[serde(default)]
    pub dmvc: Option<Vec<DmvcRun>>,
}

/// One dmvc configuration of an evaluation: the `variant` and `retrain` fields of a dmvc
/// sorting session (unset: the session's defaults).
#[derive(Debug, Clone, Default, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct DmvcRun {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub variant: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub retrain: Option<bool>,
}

impl DmvcRun {
    /// From the name the evaluation commands and the report use: a variant, `-retrain`
    /// appended for the retraining (`views-retrain`; thesis "MVnet-retrain").
    pub fn from_label(label: &str) -> DmvcRun {
        let (variant, retrain) = match label.strip_suffix("-retrain") {
            Some(base) => (base, true),
            None => (label, false),
        };
        DmvcRun {
            variant: Some(variant.to_string()),
            retrain: Some(retrain),
        }
    }
}

/// The name of a resolved configuration, as [`DmvcRun::from_label`] reads it.
pub fn dmvc_label(variant: Variant, retrain: bool) -> String {
    if retrain {
        format!("{}-retrain", variant.name())
    } else {
        variant.name().to_string()
    }
}

/// Most sampled problems and MVEC repeats of one evaluation, and most dmvc configurations
/// (every variant with and without retraining).
pub const MAX_PROBLEMS: u64 = 1_000_000;
pub const MAX_REPEATS: u64 = 1_000;
pub const MAX_DMVC_RUNS: usize = 2 * Variant::NAMES.len();

impl EvaluationRequest {
    /// Every parameter at its default.
    pub fn new(image_set_id: String) -> EvaluationRequest {
        EvaluationRequest {
            image_set_id,
            models: None,
            problems: default_problems(),
            draws: default_draws(),
            repeats: default_repeats(),
            seed: 0,
            dmvc: None,
        }
    }

    /// The dmvc configurations to report (the default one when `dmvc` is unset).
    pub fn dmvc_runs(&self) -> Vec<DmvcRun> {
        self.dmvc
            .clone()
            .unwrap_or_else(|| vec![DmvcRun::default()])
    }

    /// The dmvc configurations to run over `models`: none with fewer than two models (dmvc
    /// has one view per model), which is refused when the request asked for some.
    pub fn dmvc_for(&self, models: &[String]) -> Result<Vec<DmvcRun>, UrsaError> {
        if models.len() >= 2 {
            return Ok(self.dmvc_runs());
        }
        match &self.dmvc {
            Some(runs) if !runs.is_empty() => Err(UrsaError::invalid(
                "dmvc",
                format!(
                    "dmvc needs two models or more (one view per model), the evaluation has {}",
                    models.len()
                ),
            )),
            _ => Ok(Vec::new()),
        }
    }

    /// Checks the counts, naming the field.
    pub fn check(&self) -> Result<(), UrsaError> {
        if !(1..=MAX_PROBLEMS).contains(&self.problems) {
            return Err(UrsaError::invalid(
                "problems",
                format!("must be 1 to {MAX_PROBLEMS}"),
            ));
        }
        if !(1..=super::sorting::MAX_DRAWS).contains(&self.draws) {
            return Err(UrsaError::invalid(
                "draws",
                format!("must be 1 to {}", super::sorting::MAX_DRAWS),
            ));
        }
        if !(1..=MAX_REPEATS).contains(&self.repeats) {
            return Err(UrsaError::invalid(
                "repeats",
                format!("must be 1 to {MAX_REPEATS}"),
            ));
        }
        let runs = self.dmvc_runs();
        if runs.len() > MAX_DMVC_RUNS {
            return Err(UrsaError::invalid(
                "dmvc",
                format!("at most {MAX_DMVC_RUNS} configurations, got {}", runs.len()),
            ));
        }
        for (i, run) in runs.iter().enumerate() {
            dmvc_variant(run.variant.as_deref(), &format!("dmvc[{i}].variant"))?;
        }
        // Named models are known now; every ready model, when the job runs.
        if let Some(models) = &self.models {
            self.dmvc_for(models)?;
        }
        Ok(())
    }
}

fn default_problems() -> u64 {
    1000
}
fn default_draws() -> u64 {
    super::sorting::DEFAULT_DRAWS
}
fn default_repeats() -> u64 {
    5
}

/// One line of the report.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvaluationRow {
    pub condition: String,
    pub model: String,
    /// `single-picture` (Table 5.2), `mvec-pictures` (Table 5.4) or `dmvc-pictures` (a
    /// `dmvc` session over every model: `model` names them joined by `+`, `algorithm` is
    /// `dmvc` and the configuration, e.g. `dmvc views-retrain`).
    pub protocol: String,
    pub algorithm: String,
    pub nmi: f64,
    pub purity: f64,
    /// Sampled problems (single picture) or MVEC repeats.
    pub runs: u64,
    /// Wall time of this line, features excluded (they come from the cache), and per run.
    pub ms: f64,
    pub ms_per_run: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvaluationReport {
    pub rows: Vec<EvaluationRow>,
    pub n_objects: BTreeMap<String, usize>,
    pub features_ms: f64,
}

/// Pictures of one condition grouped by object, with the object classes.
struct Condition {
    name: String,
    images: Vec<ImageRecord>,
    objects: Vec<Vec<usize>>,
    /// Class code of each picture and of each object.
    picture_classes: Vec<usize>,
    object_of_picture: Vec<usize>,
    object_classes: Vec<usize>,
}

fn conditions(images: Vec<ImageRecord>) -> Result<Vec<Condition>, UrsaError> {
    let mut by: BTreeMap<String, Vec<ImageRecord>> = BTreeMap::new();
    for im in images {
        let c = im
            .metadata
            .condition
            .clone()
            .unwrap_or_else(|| "all".into());
        by.entry(c).or_default().push(im);
    }
    by.into_iter()
        .map(|(name, images)| {
            let missing = images
                .iter()
                .position(|im| im.metadata.object_id.is_none() || im.metadata.label.is_none());
            if let Some(i) = missing {
                return Err(UrsaError::invalid(
                    "image_set_id",
                    format!(
                        "picture {} has no object_id or no label",
                        images[i].file_name
                    ),
                ));
            }
            let objects_named: Vec<String> = images
                .iter()
                .map(|im| im.metadata.object_id.clone().unwrap_or_default())
                .collect();
            let object_of_picture = metrics::encode(&objects_named);
            let classes: Vec<String> = images
                .iter()
                .map(|im| im.metadata.label.clone().unwrap_or_default())
                .collect();
            let picture_classes = metrics::encode(&classes);
            let n_objects = object_of_picture.iter().max().map_or(0, |m| m + 1);
            let mut objects = vec![Vec::new(); n_objects];
            let mut object_classes = vec![0; n_objects];
            for (i, &o) in object_of_picture.iter().enumerate() {
                objects[o].push(i);
                object_classes[o] = picture_classes[i];
            }
            Ok(Condition {
                name,
                images,
                objects,
                picture_classes,
                object_of_picture,
                object_classes,
            })
        })
        .collect()
}

impl Ursa {
    pub async fn evaluate_sorting(
        &self,
        r: &EvaluationRequest,
        ctx: &JobContext,
    ) -> Result<EvaluationReport, UrsaError> {
        r.check()?;
        let models = r
            .models
            .clone()
            .unwrap_or_else(|| self.default_models(SortMethod::MvecModels));
        self.check_models(&models, "models")?;
        let images = self.get_image_set(&r.image_set_id).await?.images;
        let conditions = conditions(images)?;
        let mut rows = Vec::new();
        let mut features_ms = 0.0;
        let dmvc_runs = r.dmvc_for(&models)?;
        let steps = models.len() + dmvc_runs.len();
        let total = (conditions.len() * steps).max(1);
        for (ci, c) in conditions.iter().enumerate() {
            let mut views = Vec::with_capacity(models.len());
            for (mi, model) in models.iter().enumerate() {
                let t = Instant::now();
                // Shared with the condition's dmvc row below, not copied. Muted, not
                // detached: the extraction stops between chunks when the job is cancelled,
                // and only the evaluation reports its progress.
                let f = std::sync::Arc::new(
                    self.features_with_progress(&c.images, model, &ctx.muted())
                        .await?,
                );
                features_ms += elapsed_ms(t);
                if ctx.should_stop() {
                    return Err(UrsaError::Cancelled);
                }
                let permit = self.compute_permit().await?;
                let (name, model_name) = (c.name.clone(), model.clone());
                let objects = c.objects.clone();
                let (pc, op, oc) = (
                    c.picture_classes.clone(),
                    c.object_of_picture.clone(),
                    c.object_classes.clone(),
                );
                let r2 = r.clone();
                let stop = ctx.interrupt();
                views.push(f.clone());
                let new_rows = permit
                    .run("evaluation", move || {
                        evaluate_condition(
                            &name,
                            &model_name,
                            &f.data,
                            f.n,
                            f.dim,
                            &objects,
                            &pc,
                            &op,
                            &oc,
                            &r2,
                            &stop,
                        )
                    })
                    .await??;
                rows.extend(new_rows);
                let done = ci * steps + mi + 1;
                ctx.report(
                    done as f64 / total as f64,
                    format!("{} / {model} done", c.name),
                );
            }
            for (di, config) in dmvc_runs.iter().enumerate() {
                let row = self
                    .evaluate_dmvc(c, &models, views.clone(), config, r, ctx)
                    .await?;
                let done = ci * steps + models.len() + di + 1;
                ctx.report(
                    done as f64 / total as f64,
                    format!("{} / {} done", c.name, row.algorithm),
                );
                rows.push(row);
            }
        }
        Ok(EvaluationReport {
            rows,
            n_objects: conditions
                .iter()
                .map(|c| (c.name.clone(), c.objects.len()))
                .collect(),
            features_ms,
        })
    }
}

impl Ursa {
    /// The `dmvc` sorting of a session (thesis 4.3.3.2 then a majority of each object's
    /// pictures, [`decide_by_pictures`]) over every model at once, `repeats` seeds: the
    /// parameters a session with `config`'s variant and retraining resolves to, the same rules.
    async fn evaluate_dmvc(
        &self,
        c: &Condition,
        models: &[String],
        views: Vec<std::sync::Arc<SetFeatures>>,
        config: &DmvcRun,
        r: &EvaluationRequest,
        ctx: &JobContext,
    ) -> Result<EvaluationRow, UrsaError> {
        let k = c.object_classes.iter().max().map_or(0, |m| m + 1);
        let request = ClusterRequest {
            dataset_id: None,
            image_set_id: Some(r.image_set_id.clone()),
            features: Some(FeatureRequest {
                model: None,
                models: models.to_vec(),
            }),
            algorithm: "dmvc".into(),
            k: k as i64,
            params: ClusterParams {
                seed: Some(r.seed),
                variant: config.variant.clone(),
                retrain: config.retrain,
                ..Default::default()
            },
        };
        let (params, _) = request.resolve_dmvc(c.images.len(), models)?;
        let dims: Vec<(usize, usize)> = views.iter().map(|v| (v.n, v.dim)).collect();
        let cost = params.cost(&dims).times(r.repeats as f64);
        let permit = self.compute_permit_for(cost).await?;
        let (objects, classes, repeats, seed) = (
            c.objects.clone(),
            c.object_classes.clone(),
            r.repeats,
            r.seed,
        );
        let stop = ctx.interrupt();
        let t = Instant::now();
        let algorithm = format!("dmvc {}", dmvc_label(params.variant, params.jule.retrain));
        let (nmi, purity) = permit
            .run("evaluation", move || {
                let x = views
                    .iter()
                    .map(|v| {
                        ArrayView2::from_shape((v.n, v.dim), &v.data[..])
                            .map_err(|e| UrsaError::Internal(format!("feature matrix: {e}")))
                    })
                    .collect::<Result<Vec<_>, _>>()?;
                let (mut nmi, mut purity) = (0.0, 0.0);
                for rep in 0..repeats {
                    let mut p = params.clone();
                    p.jule.seed = seed.wrapping_add(rep.wrapping_mul(1_000_003));
                    let run = p.fit_until(&x, &stop)?;
                    let out = decide_by_pictures(&run.labels, &objects, k, run.embedding.view())?;
                    nmi += metrics::nmi(&classes, &out.bins);
                    purity += metrics::purity(&classes, &out.bins);
                }
                Ok::<_, UrsaError>((nmi / repeats as f64, purity / repeats as f64))
            })
            .await??;
        let ms = elapsed_ms(t);
        Ok(EvaluationRow {
            condition: c.name.clone(),
            model: models.join("+"),
            protocol: "dmvc-pictures".into(),
            algorithm,
            nmi,
            purity,
            runs: repeats,
            ms,
            ms_per_run: ms / repeats.max(1) as f64,
        })
    }
}

#[allow(clippy::too_many_arguments)]
fn evaluate_condition(
    condition: &str,
    model: &str,
    data: &[f64],
    n: usize,
    dim: usize,
    objects: &[Vec<usize>],
    picture_classes: &[usize],
    object_of_picture: &[usize],
    object_classes: &[usize],
    r: &EvaluationRequest,
    stop: &crate::work::Stop,
) -> Result<Vec<EvaluationRow>, UrsaError> {
    let x = ArrayView2::from_shape((n, dim), data)
        .map_err(|e| UrsaError::Internal(format!("feature matrix: {e}")))?;
    let k = object_classes.iter().max().map_or(0, |m| m + 1);
    let row = |protocol: &str, algorithm: &str, nmi, purity, runs, ms| EvaluationRow {
        condition: condition.into(),
        model: model.into(),
        protocol: protocol.into(),
        algorithm: algorithm.into(),
        nmi,
        purity,
        runs,
        ms,
        ms_per_run: ms / runs.max(1) as f64,
    };
    let mut rows = Vec::new();
    for algorithm in ["agglomerative", "kmeans"] {
        let t = Instant::now();
        let algo = |seed: u64| match algorithm {
            "kmeans" => Algorithm::KMeans {
                params: KMeansParams {
                    seed,
                    ..KMeansParams::new(k)
                },
                standardize: false,
            },
            _ => Algorithm::Agglomerative {
                k,
                linkage: Linkage::Ward,
                standardize: false,
            },
        };
        let s = sampled_problems(
            x,
            picture_classes,
            object_of_picture,
            r.problems,
            r.seed,
            algo,
        )?;
        rows.push(row(
            "single-picture",
            algorithm,
            s.nmi,
            s.purity,
            s.problems,
            elapsed_ms(t),
        ));
    }
    let t = Instant::now();
    let (mut nmi, mut purity) = (0.0, 0.0);
    for rep in 0..r.repeats {
        let problem = SortProblem {
            views: vec![x],
            objects: objects.to_vec(),
            bins: k,
            method: SortMethod::MvecPictures,
            draws: r.draws,
            seed: r.seed.wrapping_add(rep.wrapping_mul(1_000_003)),
            linkage: Linkage::Ward,
            stop: stop.clone(),
        };
        let out = sort_objects(&problem)?;
        nmi += metrics::nmi(object_classes, &out.bins);
        purity += metrics::purity(object_classes, &out.bins);
    }
    let reps = r.repeats as f64;
    rows.push(row(
        "mvec-pictures",
        "agglomerative",
        nmi / reps,
        purity / reps,
        r.repeats,
        elapsed_ms(t),
    ));
    Ok(rows)
}
