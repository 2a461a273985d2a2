//! The sorting evaluation of thesis chapter 5 on an image set whose pictures carry
//! `condition`, `label` (class) and `object_id` metadata (the tool dataset's layout
//! `conditionC/CLASS/IJ.jpg` uploaded by `ursa eval sorting`):
//!
//! - Table 5.2: `problems` sampled problems per condition, each one random picture per
//!   object, clustered by ward agglomerative and K-means into as many bins as classes; mean
//!   NMI and purity.
//! - Table 5.4: MVEC over the pictures of each object (`draws` draws, ward per draw,
//!   average-linkage consensus), repeated for `repeats` seeds; mean NMI and purity.
//!
//! Runs as the `evaluation` job kind (its report is the job's result) and from the CLI.

use std::collections::BTreeMap;
use std::time::Instant;

use ndarray::ArrayView2;
use serde::{Deserialize, Serialize};

use super::{JobContext, Ursa, UrsaError, elapsed_ms};
use crate::cluster::agglomerative::Linkage;
use crate::cluster::dispatch::Algorithm;
use crate::cluster::kmeans::KMeansParams;
use crate::eval::sampled_problems;
use crate::metrics;
use crate::model::ImageRecord;
use crate::sorting::{SortMethod, SortProblem, sort_objects};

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
}

/// Most sampled problems and MVEC repeats of one evaluation.
pub const MAX_PROBLEMS: u64 = 1_000_000;
pub const MAX_REPEATS: u64 = 1_000;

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
    /// `single-picture` (Table 5.2) or `mvec-pictures` (Table 5.4).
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
        let total = (conditions.len() * models.len()).max(1);
        for (ci, c) in conditions.iter().enumerate() {
            for (mi, model) in models.iter().enumerate() {
                let t = Instant::now();
                let f = self
                    .features_with_progress(&c.images, model, &JobContext::detached())
                    .await?;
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
                let done = ci * models.len() + mi + 1;
                ctx.report(
                    done as f64 / total as f64,
                    format!("{} / {model} done", c.name),
                );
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
