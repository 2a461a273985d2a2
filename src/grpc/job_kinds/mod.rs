//! The typed parameters, results and events of jobs (`job_kinds.proto`) to and from the
//! core's [`JobSpec`], [`JobResult`] and [`EventData`]. Conversions only: the checks are the
//! core's (`Ursa::submit_job`), which names the field under the kind's message.

mod events;
mod results;

pub(super) use events::event_to_pb;
pub(super) use results::{result_to_pb, view_scorer_info_to_pb};

use super::vocabulary::{DMVC_VARIANT, PIPELINE_ALGORITHM, SCORER_KIND};
use super::{non_empty, pb};
use crate::model::JobKind;
use crate::semantic::problems::ProblemShape;
use crate::semantic::scorers::{EnsembleParams, KnnParams, MlpParams};
use crate::service::UrsaError;
use crate::service::evaluation::{DmvcRun, EvaluationRequest};
use crate::service::jobs::{FeaturesJob, JobSpec};
use crate::service::trajectories::SweepRequest;
use crate::service::view_selection::{
    PipelineSpec, ReferenceView, ViewScorerRequest, ViewScoresRequest,
};
use crate::trajopt::sweep::Grid;
use pb::job_params::Kind as P;

/// The case of a job's parameters: its kind, and the prefix of its fields' names in errors.
pub(super) fn kind_of(p: &P) -> (JobKind, &'static str) {
    match p {
        P::Features(_) => (JobKind::Features, "params.features."),
        P::Clustering(_) => (JobKind::Clustering, "params.clustering."),
        P::Sorting(_) => (JobKind::Sorting, "params.sorting."),
        P::Evaluation(_) => (JobKind::Evaluation, "params.evaluation."),
        P::Trajectory(_) => (JobKind::Trajectory, "params.trajectory."),
        P::TrajectorySweep(_) => (JobKind::TrajectorySweep, "params.trajectory_sweep."),
        P::ViewScores(_) => (JobKind::ViewScores, "params.view_scores."),
        P::ViewScorer(_) => (JobKind::ViewScorer, "params.view_scorer."),
        P::LocalizationDataset(_) => (JobKind::LocalizationDataset, "params.localization_dataset."),
    }
}

pub(super) fn kind_to_pb(kind: JobKind) -> pb::JobKind {
    match kind {
        JobKind::Features => pb::JobKind::Features,
        JobKind::Clustering => pb::JobKind::Clustering,
        JobKind::Sorting => pb::JobKind::Sorting,
        JobKind::Evaluation => pb::JobKind::Evaluation,
        JobKind::Trajectory => pb::JobKind::Trajectory,
        JobKind::TrajectorySweep => pb::JobKind::TrajectorySweep,
        JobKind::ViewScores => pb::JobKind::ViewScores,
        JobKind::ViewScorer => pb::JobKind::ViewScorer,
        JobKind::LocalizationDataset => pb::JobKind::LocalizationDataset,
    }
}

/// The core's kind of a proto kind; None for unspecified.
pub(super) fn kind_from_pb(kind: pb::JobKind) -> Option<JobKind> {
    Some(match kind {
        pb::JobKind::Unspecified => return None,
        pb::JobKind::Features => JobKind::Features,
        pb::JobKind::Clustering => JobKind::Clustering,
        pb::JobKind::Sorting => JobKind::Sorting,
        pb::JobKind::Evaluation => JobKind::Evaluation,
        pb::JobKind::Trajectory => JobKind::Trajectory,
        pb::JobKind::TrajectorySweep => JobKind::TrajectorySweep,
        pb::JobKind::ViewScores => JobKind::ViewScores,
        pb::JobKind::ViewScorer => JobKind::ViewScorer,
        pb::JobKind::LocalizationDataset => JobKind::LocalizationDataset,
    })
}

/// A job's parameters as the core takes them; errors name the field within the kind's
/// message (the caller prefixes it with [`kind_of`]'s prefix).
pub(super) fn spec_from_pb(p: P) -> Result<JobSpec, UrsaError> {
    Ok(match p {
        P::Features(pb::FeaturesJob {
            image_set_id,
            model,
        }) => JobSpec::Features(FeaturesJob {
            image_set_id,
            model,
        }),
        P::Clustering(r) => JobSpec::Clustering(super::clustering::request_from_pb(r)?),
        P::Sorting(r) => JobSpec::Sorting(super::sorting::request_from_pb(r)?),
        P::Evaluation(r) => JobSpec::Evaluation(evaluation_from_pb(r)?),
        P::Trajectory(r) => JobSpec::Trajectory(super::trajectories::request_from_pb(r)?),
        P::TrajectorySweep(pb::TrajectorySweepRequest { request, grid }) => {
            JobSpec::TrajectorySweep(SweepRequest {
                request: super::trajectories::request_from_pb(request.unwrap_or_default())
                    .map_err(|e| e.prefixed("request."))?,
                grid: grid.map(grid_from_pb).unwrap_or_default(),
            })
        }
        P::ViewScores(r) => JobSpec::ViewScores(view_scores_from_pb(r)?),
        P::ViewScorer(r) => JobSpec::ViewScorer(view_scorer_from_pb(r)?),
        P::LocalizationDataset(r) => {
            JobSpec::LocalizationDataset(super::localization::request_from_pb(r)?)
        }
    })
}

/// A stored job's parameters, as [`spec_from_pb`] takes them.
pub(super) fn spec_to_pb(s: JobSpec) -> P {
    match s {
        JobSpec::Features(FeaturesJob {
            image_set_id,
            model,
        }) => P::Features(pb::FeaturesJob {
            image_set_id,
            model,
        }),
        JobSpec::Clustering(r) => P::Clustering(super::clustering::request_to_pb(r)),
        JobSpec::Sorting(r) => P::Sorting(super::sorting::request_to_pb(r)),
        JobSpec::Evaluation(r) => P::Evaluation(evaluation_to_pb(r)),
        JobSpec::Trajectory(r) => P::Trajectory(super::trajectories::request_to_pb(r)),
        JobSpec::TrajectorySweep(SweepRequest { request, grid }) => {
            P::TrajectorySweep(pb::TrajectorySweepRequest {
                request: Some(super::trajectories::request_to_pb(request)),
                grid: Some(grid_to_pb(grid)),
            })
        }
        JobSpec::ViewScores(r) => P::ViewScores(view_scores_to_pb(r)),
        JobSpec::ViewScorer(r) => P::ViewScorer(view_scorer_to_pb(r)),
        JobSpec::LocalizationDataset(r) => {
            P::LocalizationDataset(super::localization::request_to_pb(r))
        }
    }
}

fn evaluation_from_pb(r: pb::EvaluationRequest) -> Result<EvaluationRequest, UrsaError> {
    let pb::EvaluationRequest {
        image_set_id,
        models,
        problems,
        draws,
        repeats,
        seed,
        dmvc,
    } = r;
    let d = EvaluationRequest::new(image_set_id);
    let dmvc = match dmvc {
        None => None,
        Some(pb::DmvcRuns { runs }) => Some(
            runs.into_iter()
                .enumerate()
                .map(|(i, pb::DmvcRun { variant, retrain })| {
                    Ok(DmvcRun {
                        variant: DMVC_VARIANT
                            .name(variant, &format!("dmvc.runs[{i}].variant"))?
                            .map(str::to_string),
                        retrain,
                    })
                })
                .collect::<Result<Vec<_>, UrsaError>>()?,
        ),
    };
    Ok(EvaluationRequest {
        models: non_empty(models),
        problems: problems.unwrap_or(d.problems),
        draws: draws.unwrap_or(d.draws),
        repeats: repeats.unwrap_or(d.repeats),
        seed,
        dmvc,
        ..d
    })
}

fn evaluation_to_pb(r: EvaluationRequest) -> pb::EvaluationRequest {
    let EvaluationRequest {
        image_set_id,
        models,
        problems,
        draws,
        repeats,
        seed,
        dmvc,
    } = r;
    pb::EvaluationRequest {
        image_set_id,
        models: models.unwrap_or_default(),
        problems: Some(problems),
        draws: Some(draws),
        repeats: Some(repeats),
        seed,
        dmvc: dmvc.map(|runs| pb::DmvcRuns {
            runs: runs
                .into_iter()
                .map(|DmvcRun { variant, retrain }| pb::DmvcRun {
                    variant: DMVC_VARIANT.value(variant.as_deref()),
                    retrain,
                })
                .collect(),
        }),
    }
}

fn grid_from_pb(g: pb::SweepGrid) -> Grid {
    let pb::SweepGrid {
        sigma_ini,
        v,
        epsilon_ini,
        alpha,
        seeds,
    } = g;
    // An empty list keeps Table 7.1's values for that hyperparameter.
    let d = Grid::default();
    let or = |v: Vec<f64>, default: Vec<f64>| if v.is_empty() { default } else { v };
    Grid {
        sigma_ini: or(sigma_ini, d.sigma_ini),
        v: or(v, d.v),
        epsilon_ini: or(epsilon_ini, d.epsilon_ini),
        alpha: or(alpha, d.alpha),
        seeds: if seeds == 0 { d.seeds } else { seeds },
    }
}

pub(super) fn grid_to_pb(g: Grid) -> pb::SweepGrid {
    let Grid {
        sigma_ini,
        v,
        epsilon_ini,
        alpha,
        seeds,
    } = g;
    pb::SweepGrid {
        sigma_ini,
        v,
        epsilon_ini,
        alpha,
        seeds,
    }
}

fn pipeline_from_pb(p: Option<pb::ViewPipeline>, field: &str) -> Result<PipelineSpec, UrsaError> {
    let d = PipelineSpec::default();
    let Some(pb::ViewPipeline { model, algorithm }) = p else {
        return Ok(d);
    };
    Ok(PipelineSpec {
        model: non_empty(model).unwrap_or(d.model),
        algorithm: PIPELINE_ALGORITHM
            .name(algorithm, &format!("{field}.algorithm"))?
            .map_or(d.algorithm, str::to_string),
    })
}

pub(super) fn pipeline_to_pb(p: PipelineSpec) -> pb::ViewPipeline {
    let PipelineSpec { model, algorithm } = p;
    pb::ViewPipeline {
        model,
        algorithm: PIPELINE_ALGORITHM.value(Some(&algorithm)),
    }
}

/// Counts the core keeps as `usize`.
fn count(v: u64, field: &str) -> Result<usize, UrsaError> {
    usize::try_from(v).map_err(|_| UrsaError::invalid(field, "too large"))
}

fn shape_from_pb(s: Option<pb::ProblemShape>) -> Result<ProblemShape, UrsaError> {
    let d = ProblemShape::default();
    let Some(pb::ProblemShape {
        min_categories,
        max_categories,
        max_objects_per_category,
        max_scenes_per_object,
    }) = s
    else {
        return Ok(d);
    };
    let or = |v: Option<u64>, default: usize, field: &str| {
        v.map_or(Ok(default), |v| count(v, &format!("shape.{field}")))
    };
    Ok(ProblemShape {
        min_categories: or(min_categories, d.min_categories, "min_categories")?,
        max_categories: or(max_categories, d.max_categories, "max_categories")?,
        max_objects_per_category: or(
            max_objects_per_category,
            d.max_objects_per_category,
            "max_objects_per_category",
        )?,
        max_scenes_per_object: or(
            max_scenes_per_object,
            d.max_scenes_per_object,
            "max_scenes_per_object",
        )?,
    })
}

fn shape_to_pb(s: ProblemShape) -> pb::ProblemShape {
    let ProblemShape {
        min_categories,
        max_categories,
        max_objects_per_category,
        max_scenes_per_object,
    } = s;
    pb::ProblemShape {
        min_categories: Some(min_categories as u64),
        max_categories: Some(max_categories as u64),
        max_objects_per_category: Some(max_objects_per_category as u64),
        max_scenes_per_object: Some(max_scenes_per_object as u64),
    }
}

fn view_scores_from_pb(r: pb::ViewScoresRequest) -> Result<ViewScoresRequest, UrsaError> {
    let pb::ViewScoresRequest {
        image_set_id,
        pipeline,
        problems,
        shape,
        seed,
    } = r;
    let d = ViewScoresRequest::new(image_set_id);
    Ok(ViewScoresRequest {
        pipeline: pipeline_from_pb(pipeline, "pipeline")?,
        problems: problems.unwrap_or(d.problems),
        shape: shape_from_pb(shape)?,
        seed,
        ..d
    })
}

fn view_scores_to_pb(r: ViewScoresRequest) -> pb::ViewScoresRequest {
    let ViewScoresRequest {
        image_set_id,
        pipeline,
        problems,
        shape,
        seed,
    } = r;
    pb::ViewScoresRequest {
        image_set_id,
        pipeline: Some(pipeline_to_pb(pipeline)),
        problems: Some(problems),
        shape: Some(shape_to_pb(shape)),
        seed,
    }
}

fn view_scorer_from_pb(r: pb::ViewScorerRequest) -> Result<ViewScorerRequest, UrsaError> {
    let pb::ViewScorerRequest {
        name,
        image_set_id,
        pipeline,
        problems,
        shape,
        reference_view,
        folds,
        evaluation_problems,
        evaluation_pipelines,
        scorer,
        knn,
        mlp,
        ensemble,
        seed,
    } = r;
    let d = ViewScorerRequest::new(name, image_set_id);
    let knn = match knn {
        None => d.knn,
        Some(pb::KnnParams {
            neighbours,
            bandwidth_deg,
            temperature,
        }) => KnnParams {
            neighbours: neighbours.map_or(Ok(d.knn.neighbours), |v| count(v, "knn.neighbours"))?,
            bandwidth_deg: bandwidth_deg.unwrap_or(d.knn.bandwidth_deg),
            temperature: temperature.or(d.knn.temperature),
        },
    };
    let mlp = match mlp {
        None => d.mlp,
        Some(pb::MlpParams {
            hidden_features,
            hidden_joint,
            dropout,
            epochs,
            batch,
            learning_rate,
            weight_decay,
            seed,
        }) => {
            let m = d.mlp;
            let or = |v: Option<u64>, default: usize, field: &str| {
                v.map_or(Ok(default), |v| count(v, &format!("mlp.{field}")))
            };
            MlpParams {
                hidden_features: or(hidden_features, m.hidden_features, "hidden_features")?,
                hidden_joint: or(hidden_joint, m.hidden_joint, "hidden_joint")?,
                dropout: dropout.unwrap_or(m.dropout),
                epochs: or(epochs, m.epochs, "epochs")?,
                batch: or(batch, m.batch, "batch")?,
                learning_rate: learning_rate.unwrap_or(m.learning_rate),
                weight_decay: weight_decay.unwrap_or(m.weight_decay),
                seed: seed.unwrap_or(m.seed),
            }
        }
    };
    let ensemble = match ensemble {
        None => d.ensemble,
        Some(pb::EnsembleParams { networks }) => EnsembleParams {
            networks: networks
                .map_or(Ok(d.ensemble.networks), |v| count(v, "ensemble.networks"))?,
        },
    };
    Ok(ViewScorerRequest {
        pipeline: pipeline_from_pb(pipeline, "pipeline")?,
        problems: problems.unwrap_or(d.problems),
        shape: shape_from_pb(shape)?,
        reference_view: reference_view.map_or(
            d.reference_view,
            |pb::ReferenceView { theta_deg, phi_deg }| ReferenceView { theta_deg, phi_deg },
        ),
        folds: folds.map_or(Ok(d.folds), |v| count(v, "folds"))?,
        evaluation_problems: evaluation_problems.unwrap_or(d.evaluation_problems),
        evaluation_pipelines: evaluation_pipelines
            .into_iter()
            .enumerate()
            .map(|(i, p)| pipeline_from_pb(Some(p), &format!("evaluation_pipelines[{i}]")))
            .collect::<Result<_, _>>()?,
        scorer: SCORER_KIND
            .name(scorer, "scorer")?
            .map_or(d.scorer.clone(), str::to_string),
        knn,
        mlp,
        ensemble,
        seed,
        ..d
    })
}

fn view_scorer_to_pb(r: ViewScorerRequest) -> pb::ViewScorerRequest {
    let ViewScorerRequest {
        name,
        image_set_id,
        pipeline,
        problems,
        shape,
        reference_view,
        folds,
        evaluation_problems,
        evaluation_pipelines,
        scorer,
        knn,
        mlp,
        ensemble,
        seed,
    } = r;
    let KnnParams {
        neighbours,
        bandwidth_deg,
        temperature,
    } = knn;
    let MlpParams {
        hidden_features,
        hidden_joint,
        dropout,
        epochs,
        batch,
        learning_rate,
        weight_decay,
        seed: mlp_seed,
    } = mlp;
    let ReferenceView { theta_deg, phi_deg } = reference_view;
    pb::ViewScorerRequest {
        name,
        image_set_id,
        pipeline: Some(pipeline_to_pb(pipeline)),
        problems: Some(problems),
        shape: Some(shape_to_pb(shape)),
        reference_view: Some(pb::ReferenceView { theta_deg, phi_deg }),
        folds: Some(folds as u64),
        evaluation_problems: Some(evaluation_problems),
        evaluation_pipelines: evaluation_pipelines
            .into_iter()
            .map(pipeline_to_pb)
            .collect(),
        scorer: SCORER_KIND.value(Some(&scorer)),
        knn: Some(pb::KnnParams {
            neighbours: Some(neighbours as u64),
            bandwidth_deg: Some(bandwidth_deg),
            temperature,
        }),
        mlp: Some(pb::MlpParams {
            hidden_features: Some(hidden_features as u64),
            hidden_joint: Some(hidden_joint as u64),
            dropout: Some(dropout),
            epochs: Some(epochs as u64),
            batch: Some(batch as u64),
            learning_rate: Some(learning_rate),
            weight_decay: Some(weight_decay),
            seed: Some(mlp_seed),
        }),
        ensemble: Some(pb::EnsembleParams {
            networks: Some(ensemble.networks as u64),
        }),
        seed,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_core_job_kind_has_its_proto_kind_and_back() {
        for kind in JobKind::ALL {
            assert_eq!(kind_from_pb(kind_to_pb(kind)), Some(kind));
        }
        assert_eq!(kind_from_pb(pb::JobKind::Unspecified), None);
    }

    /// Every kind's parameters survive core -> proto -> core unchanged: a job shown over
    /// gRPC can be submitted again as it is.
    #[test]
    fn parameters_round_trip_through_the_proto() {
        let specs = [
            (JobKind::Features, r#"{"image_set_id": "s", "model": "m"}"#),
            (
                JobKind::Clustering,
                r#"{"dataset_id": "d", "algorithm": "agglomerative", "k": 3,
                    "params": {"linkage": "average", "standardize": true}}"#,
            ),
            (
                JobKind::Sorting,
                r#"{"image_set_id": "s", "bins": 4, "method": "mvec-models", "seed": 7}"#,
            ),
            (
                JobKind::Evaluation,
                r#"{"image_set_id": "s", "problems": 10}"#,
            ),
            (
                JobKind::Trajectory,
                r#"{"robot": "ur10", "task": {"kind": "positioning", "target_mm": [400, 100, 300]},
                    "cost_model": "state-augmented", "seed": 3}"#,
            ),
            (
                JobKind::TrajectorySweep,
                r#"{"request": {"robot": "iiwa14", "task": {"kind": "laser-pointer"}},
                    "grid": {"sigma_ini": [1.0], "v": [1.0], "epsilon_ini": [10.0],
                             "alpha": [0.001], "seeds": 2}}"#,
            ),
            (
                JobKind::ViewScores,
                r#"{"image_set_id": "s", "pipeline": {"model": "m", "algorithm": "kmeans"},
                    "problems": 50, "seed": 1}"#,
            ),
            (
                JobKind::LocalizationDataset,
                r#"{"name": "d", "robot": "ur10", "tools": ["marker", "chisel"], "samples": 7,
                    "cameras": [{"name": "a", "width": 320, "height": 240, "fx": 300, "fy": 300,
                                 "position_mm": [1500, -300, 900], "look_at_mm": [500, 0, 300]},
                                {"name": "b", "width": 320, "height": 240, "fx": 300, "fy": 310,
                                 "cx": 150, "cy": 120, "position_mm": [1500, 300, 900],
                                 "look_at_mm": [500, 0, 300], "up": [0, 0, 1]}],
                    "cuboid": {"min_mm": [400, -100, 100], "max_mm": [600, 100, 300]},
                    "depth_range_mm": [500, 2000], "table_z_mm": -5, "seed": 4,
                    "distractors": 3, "noise": 2.5, "format": "png",
                    "lighting": {"gain": [0.9, 1.1], "temperature_k": [4000, 6000], "highlight": false}}"#,
            ),
            (
                JobKind::ViewScorer,
                r#"{"name": "n", "image_set_id": "s", "scorer": "ensemble", "folds": 3,
                    "knn": {"neighbours": 5, "bandwidth_deg": 10, "temperature": 0.02},
                    "evaluation_pipelines": [{"model": "m", "algorithm": "single"}]}"#,
            ),
        ];
        for (kind, json) in specs {
            let value: serde_json::Value = serde_json::from_str(json).unwrap();
            let spec = JobSpec::from_json(kind, &value).unwrap();
            let p = spec_to_pb(spec.clone());
            assert_eq!(kind_of(&p).0, kind);
            let back = spec_from_pb(p).unwrap();
            assert_eq!(back, spec, "{kind}");
        }
    }

    #[test]
    fn unknown_enum_values_name_their_field() {
        let field = |p: P| match spec_from_pb(p) {
            Err(UrsaError::InvalidArgument { field, .. }) => field,
            other => panic!("{other:?}"),
        };
        let clustering = pb::CreateClusteringRequest {
            dataset_id: "d".into(),
            algorithm: 99,
            k: 2,
            ..Default::default()
        };
        assert_eq!(field(P::Clustering(clustering)), "algorithm");
        let scorer = pb::ViewScorerRequest {
            name: "n".into(),
            image_set_id: "s".into(),
            evaluation_pipelines: vec![pb::ViewPipeline {
                model: "m".into(),
                algorithm: 42,
            }],
            ..Default::default()
        };
        assert_eq!(
            field(P::ViewScorer(scorer)),
            "evaluation_pipelines[0].algorithm"
        );
        let sweep = pb::TrajectorySweepRequest::default();
        assert_eq!(field(P::TrajectorySweep(sweep)), "request.robot");
    }
}
