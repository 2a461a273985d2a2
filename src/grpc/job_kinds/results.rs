//! Each kind's result, typed, as a `Job` and the final status event show it.

use super::super::vocabulary::ROBOT;
use super::super::{feature_summary_to_pb, metrics_to_pb, pb};
use super::{grid_to_pb, pipeline_to_pb};
use crate::model::ViewScorerInfo;
use crate::service::evaluation::{EvaluationReport, EvaluationRow};
use crate::service::job_records::{
    ClusteringResult, FeaturesResult, JobResult, SortingResult, SweepResult, TrajectoryResult,
    ViewScorerResult, ViewScoresResult,
};
use crate::service::view_selection::{
    Comparison, FoldReport, PictureScore, SelectionReport, SelectorRow,
};
use crate::trajopt::sweep::SweepRow;
use crate::trajopt::{CostModel, LearnParams, Update};
use pb::job_result::Kind as R;

pub(in crate::grpc) fn result_to_pb(r: JobResult) -> pb::JobResult {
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
                .map(super::super::trajectories::iteration_to_pb)
                .collect();
            R::Trajectory(pb::TrajectoryResult {
                robot: ROBOT.value(Some(&robot)),
                params: Some(learn_params_to_pb(params)),
                outcome: Some(super::super::trajectories::outcome_of_job_to_pb(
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
        JobResult::LocalizationDataset(r) => {
            R::LocalizationDataset(crate::grpc::localization::result_to_pb(*r))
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

pub(super) fn sweep_row_to_pb(r: SweepRow) -> pb::SweepRow {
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

pub(in crate::grpc) fn view_scorer_info_to_pb(s: ViewScorerInfo) -> pb::ViewScorer {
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

pub(super) fn selector_row_to_pb(r: SelectorRow) -> pb::SelectorRow {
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
