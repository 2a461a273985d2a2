//! The typed parameters, results and events of jobs (`job_kinds.proto`) to and from the
//! core's [`JobSpec`], [`JobResult`] and [`EventData`]. Conversions only: the checks are the
//! core's (`Ursa::submit_job`), which names the field under the kind's message.

use super::vocabulary::{PIPELINE_ALGORITHM, ROBOT, SCORER_KIND};
use super::{feature_summary_to_pb, metrics_to_pb, non_empty, pb};
use crate::model::{JobEvent, JobKind, ViewScorerInfo};
use crate::semantic::problems::ProblemShape;
use crate::semantic::scorers::{EnsembleParams, KnnParams, MlpParams};
use crate::service::UrsaError;
use crate::service::evaluation::{EvaluationReport, EvaluationRequest, EvaluationRow};
use crate::service::job_records::{
    ClusteringResult, EventData, FeaturesResult, JobResult, SortingResult, StatusChange,
    SweepResult, TrajectoryResult, ViewScorerResult, ViewScoresResult,
};
use crate::service::jobs::{FeaturesJob, JobSpec};
use crate::service::trajectories::SweepRequest;
use crate::service::view_selection::{
    Comparison, FoldReport, PictureScore, PipelineSpec, ReferenceView, SelectionReport,
    SelectorRow, ViewScorerRequest, ViewScoresRequest,
};
use crate::trajopt::sweep::{Grid, SweepRow};
use crate::trajopt::{CostModel, LearnParams, Update};
use pb::job_params::Kind as P;
use pb::job_result::Kind as R;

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
        P::Evaluation(r) => JobSpec::Evaluation(evaluation_from_pb(r)),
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
    }
}

fn evaluation_from_pb(r: pb::EvaluationRequest) -> EvaluationRequest {
    let pb::EvaluationRequest {
        image_set_id,
        models,
        problems,
        draws,
        repeats,
        seed,
    } = r;
    let d = EvaluationRequest::new(image_set_id);
    EvaluationRequest {
        models: non_empty(models),
        problems: problems.unwrap_or(d.problems),
        draws: draws.unwrap_or(d.draws),
        repeats: repeats.unwrap_or(d.repeats),
        seed,
        ..d
    }
}

fn evaluation_to_pb(r: EvaluationRequest) -> pb::EvaluationRequest {
    let EvaluationRequest {
        image_set_id,
        models,
        problems,
        draws,
        repeats,
        seed,
    } = r;
    pb::EvaluationRequest {
        image_set_id,
        models: models.unwrap_or_default(),
        problems: Some(problems),
        draws: Some(draws),
        repeats: Some(repeats),
        seed,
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

fn grid_to_pb(g: Grid) -> pb::SweepGrid {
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

fn pipeline_to_pb(p: PipelineSpec) -> pb::ViewPipeline {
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

pub(super) fn result_to_pb(r: JobResult) -> pb::JobResult {
    let kind = match r {
        JobResult::Features(FeaturesResult {
            image_set_id,
            model,
            features,
        }) => R::Features(pb::FeaturesResult {
            image_set_id,
            model,
            features: Some(feature_summary_to_pb(features)),
        }),
        JobResult::Clustering(ClusteringResult {
            clustering_id,
            metrics,
            features,
        }) => R::Clustering(pb::ClusteringResult {
            clustering_id,
            metrics: metrics.map(metrics_to_pb),
            features: features.map(feature_summary_to_pb),
        }),
        JobResult::Sorting(SortingResult {
            sorting_session_id,
            metrics,
        }) => R::Sorting(pb::SortingResult {
            sorting_session_id,
            metrics: metrics.map(metrics_to_pb),
        }),
        JobResult::Evaluation(r) => R::Evaluation(evaluation_report_to_pb(r)),
        JobResult::Trajectory(r) => {
            let TrajectoryResult {
                robot,
                params,
                iterations,
                outcome,
            } = *r;
            let seed = outcome.seed;
            let iterations = iterations
                .into_iter()
                .map(super::trajectories::iteration_to_pb)
                .collect();
            R::Trajectory(pb::TrajectoryResult {
                robot: ROBOT.value(Some(&robot)),
                params: Some(learn_params_to_pb(params)),
                outcome: Some(super::trajectories::outcome_of_job_to_pb(
                    iterations, outcome,
                )),
                seed,
            })
        }
        JobResult::TrajectorySweep(SweepResult {
            robot,
            seed,
            params,
            grid,
            rows,
            wall_s,
        }) => R::TrajectorySweep(pb::SweepResult {
            robot: ROBOT.value(Some(&robot)),
            seed,
            params: Some(learn_params_to_pb(params)),
            grid: Some(grid_to_pb(grid)),
            rows: rows.into_iter().map(sweep_row_to_pb).collect(),
            wall_s,
        }),
        JobResult::ViewScores(ViewScoresResult {
            image_set_id,
            pipeline,
            problems,
            mean_problem_size,
            problems_per_s,
            seed,
            pictures,
        }) => R::ViewScores(pb::ViewScoresResult {
            image_set_id,
            pipeline: Some(pipeline_to_pb(pipeline)),
            problems,
            mean_problem_size,
            problems_per_s,
            seed,
            pictures: pictures
                .into_iter()
                .map(
                    |PictureScore {
                         image_id,
                         individual,
                         global,
                         individual_scaled,
                         global_scaled,
                         problems,
                     }| pb::PictureScore {
                        image_id,
                        individual,
                        global,
                        individual_scaled,
                        global_scaled,
                        problems,
                    },
                )
                .collect(),
        }),
        JobResult::ViewScorer(r) => {
            let ViewScorerResult { scorer, report } = *r;
            R::ViewScorer(pb::ViewScorerResult {
                scorer: Some(view_scorer_info_to_pb(scorer)),
                report: Some(selection_report_to_pb(report)),
            })
        }
    };
    pb::JobResult { kind: Some(kind) }
}

fn evaluation_report_to_pb(r: EvaluationReport) -> pb::EvaluationReport {
    let EvaluationReport {
        rows,
        n_objects,
        features_ms,
    } = r;
    pb::EvaluationReport {
        rows: rows
            .into_iter()
            .map(
                |EvaluationRow {
                     condition,
                     model,
                     protocol,
                     algorithm,
                     nmi,
                     purity,
                     runs,
                     ms,
                     ms_per_run,
                 }| pb::EvaluationRow {
                    condition,
                    model,
                    protocol,
                    algorithm,
                    nmi,
                    purity,
                    runs,
                    ms,
                    ms_per_run,
                },
            )
            .collect(),
        n_objects: n_objects.into_iter().map(|(k, v)| (k, v as u64)).collect(),
        features_ms,
    }
}

fn learn_params_to_pb(p: LearnParams) -> pb::ResolvedLearnerParams {
    let LearnParams {
        samples,
        max_iterations,
        horizon,
        sigma_ini,
        v,
        alpha,
        epsilon_ini,
        tolerance_mm,
        ridge,
        cost_model,
        update,
        reuse_batches,
        pooled_cost,
        seed,
    } = p;
    pb::ResolvedLearnerParams {
        samples: samples as u64,
        max_iterations: max_iterations as u64,
        horizon: horizon as u64,
        sigma_ini,
        v,
        alpha,
        epsilon_ini,
        tolerance_mm,
        ridge,
        cost_model: match cost_model {
            CostModel::QuadraticRegression => pb::CostModel::QuadraticRegression,
            CostModel::StateAugmented => pb::CostModel::StateAugmented,
        }
        .into(),
        update: match update {
            Update::SecondOrder => pb::PolicyUpdate::SecondOrder,
            Update::FirstOrder => pb::PolicyUpdate::FirstOrder,
        }
        .into(),
        reuse_batches: reuse_batches as u64,
        pooled_cost,
        seed,
    }
}

fn sweep_row_to_pb(r: SweepRow) -> pb::SweepRow {
    let SweepRow {
        sigma_ini,
        v,
        epsilon_ini,
        alpha,
        converged,
        seeds,
        failed,
        median_iterations,
        median_final_mm,
    } = r;
    pb::SweepRow {
        sigma_ini,
        v,
        epsilon_ini,
        alpha,
        converged,
        seeds,
        failed,
        median_iterations,
        median_final_mm,
    }
}

pub(super) fn view_scorer_info_to_pb(s: ViewScorerInfo) -> pb::ViewScorer {
    let ViewScorerInfo {
        name,
        kind,
        model,
        summary,
        created_at,
    } = s;
    pb::ViewScorer {
        name,
        kind,
        model,
        summary_json: summary.to_string(),
        created_at,
    }
}

fn selector_row_to_pb(r: SelectorRow) -> pb::SelectorRow {
    let SelectorRow {
        selector,
        pipeline,
        metric,
        mean,
        ci95,
        n,
    } = r;
    pb::SelectorRow {
        selector,
        pipeline,
        metric,
        mean,
        ci95,
        n: n as u64,
    }
}

fn comparison_to_pb(c: Comparison) -> pb::Comparison {
    let Comparison {
        scorer,
        baseline,
        pipeline,
        metric,
        difference,
        ci95,
    } = c;
    pb::Comparison {
        scorer,
        baseline,
        pipeline,
        metric,
        difference,
        ci95,
    }
}

fn selection_report_to_pb(r: SelectionReport) -> pb::SelectionReport {
    let SelectionReport {
        folds,
        summary,
        comparisons,
        headroom_recovered,
        winner,
    } = r;
    let rows = |rows: Vec<SelectorRow>| rows.into_iter().map(selector_row_to_pb).collect();
    pb::SelectionReport {
        folds: folds
            .into_iter()
            .map(
                |FoldReport {
                     fold,
                     test_categories,
                     scorers,
                     rows: fold_rows,
                     comparisons,
                 }| pb::FoldReport {
                    fold: fold as u64,
                    test_categories,
                    rows: rows(fold_rows),
                    comparisons: comparisons.into_iter().map(comparison_to_pb).collect(),
                    scorers_json: scorers.to_string(),
                },
            )
            .collect(),
        summary: rows(summary),
        comparisons: comparisons.into_iter().map(comparison_to_pb).collect(),
        headroom_recovered: rows(headroom_recovered),
        winner,
    }
}

/// An event of a job of `kind`, typed.
pub(super) fn event_to_pb(kind: JobKind, e: JobEvent) -> Result<pb::JobEvent, UrsaError> {
    use pb::job_event::Data;
    let data = match EventData::of(kind, &e)? {
        EventData::Status {
            status,
            change,
            result,
        } => {
            let StatusChange {
                attempt,
                worker,
                previous_attempt,
                reason,
                error,
            } = change;
            Data::Status(pb::StatusChange {
                status: super::jobs::status_to_pb(status).into(),
                attempt,
                worker: worker.unwrap_or_default(),
                previous_attempt: previous_attempt.unwrap_or_default(),
                reason: reason.unwrap_or_default(),
                error: error.unwrap_or_default(),
                result: result.map(|r| result_to_pb(*r)),
            })
        }
        EventData::Progress { progress, message } => {
            Data::Progress(pb::Progress { progress, message })
        }
        EventData::Note(note) => Data::Note(note),
        EventData::Iteration(it) => Data::Iteration(super::trajectories::iteration_to_pb(it)),
        EventData::SweepRow(row) => Data::SweepRow(sweep_row_to_pb(row)),
        EventData::ScorerFold { fold, rows } => Data::ScorerFold(pb::ScorerFold {
            fold: fold as u64,
            rows: rows.into_iter().map(selector_row_to_pb).collect(),
        }),
        EventData::Shutdown(reason) => Data::Shutdown(reason),
    };
    Ok(pb::JobEvent {
        seq: e.seq,
        at: e.at,
        data: Some(data),
    })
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
