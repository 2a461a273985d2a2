//! Cross-validated evaluation of the learned view scorers (thesis 6.4, Tables 6.2/6.3): the
//! training scenes of a fold, fitting each scorer kind, their predictions, the report types,
//! the mean over folds and the rule that picks the kind to ship. Pure: the core's
//! `view-scorer` job runs the folds and stores the result.

use ndarray::Array2;
use serde::{Deserialize, Serialize};
use serde_json::json;

use super::ViewCatalog;
use super::scorers::{
    EnsembleParams, EnsembleScorer, KnnParams, KnnScorer, MlpParams, MlpScorer, TrainingScene,
    ViewScorer,
};
use super::scores::ViewScores;
use super::selection::{Estimate, METRICS};

/// The hyperparameters of the three scorer kinds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScorerParams {
    pub knn: KnnParams,
    pub mlp: MlpParams,
    pub ensemble: EnsembleParams,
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
pub const LEARNED: [&str; 3] = ["knn", "mlp", "ensemble"];

/// The view selectors of an evaluation table, in its order: the four baselines, then one
/// per learned scorer kind (`Learned(i)` is [`LEARNED`]`[i]`, as [`fit_every_kind`] fits
/// them). Named, so that rows and comparisons say which selector they are about instead
/// of an index.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SelectorId {
    Fixed,
    Rand,
    OptGlob,
    OptInd,
    Learned(usize),
}

impl SelectorId {
    pub const ALL: [SelectorId; 7] = [
        SelectorId::Fixed,
        SelectorId::Rand,
        SelectorId::OptGlob,
        SelectorId::OptInd,
        SelectorId::Learned(0),
        SelectorId::Learned(1),
        SelectorId::Learned(2),
    ];

    pub fn name(self) -> &'static str {
        match self {
            SelectorId::Fixed => "FIXED",
            SelectorId::Rand => "RAND",
            SelectorId::OptGlob => "OPT_glob",
            SelectorId::OptInd => "OPT_ind",
            SelectorId::Learned(i) => LEARNED[i],
        }
    }

    /// Its position in [`SelectorId::ALL`], which is where its results are.
    pub fn position(self) -> usize {
        match self {
            SelectorId::Fixed => 0,
            SelectorId::Rand => 1,
            SelectorId::OptGlob => 2,
            SelectorId::OptInd => 3,
            SelectorId::Learned(i) => 4 + i,
        }
    }

    /// The baselines a learned kind is compared with: FIXED and RAND, and for the later kinds
    /// also the kNN, the simplest, which the winner rule of [`summarize`] needs.
    pub fn baselines(learned: usize) -> impl Iterator<Item = SelectorId> {
        [SelectorId::Fixed, SelectorId::Rand]
            .into_iter()
            .chain((learned > 0).then_some(SelectorId::Learned(0)))
    }
}

pub fn row(selector: &str, pipeline: &str, metric: &str, e: Estimate) -> SelectorRow {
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
pub fn scorer_facts(scorer: &ViewScorer) -> serde_json::Value {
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
pub fn training_scenes(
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
pub fn fit(kind: &str, scenes: &[TrainingScene], request: ScorerParams) -> ViewScorer {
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
pub fn fit_every_kind(scenes: &[TrainingScene], request: ScorerParams) -> Vec<ViewScorer> {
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
pub fn predict_pictures(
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
/// the first of `pipelines`, the labels of the evaluated pipelines in their order).
pub fn summarize(folds: Vec<FoldReport>, pipelines: &[String]) -> SelectionReport {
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
    for kind in LEARNED {
        for p in pipelines {
            for metric in METRICS {
                let (l, rand, opt) = (
                    find(kind, p, metric),
                    find("RAND", p, metric),
                    find("OPT_ind", p, metric),
                );
                headroom.push(SelectorRow {
                    selector: kind.into(),
                    pipeline: p.clone(),
                    metric: metric.into(),
                    mean: (l - rand) / (opt - rand),
                    // Intervals of a ratio are not estimated.
                    ci95: 0.0,
                    n: 0,
                });
            }
        }
    }
    let winner = choose_winner(&summary, &comparisons, &pipelines[0]);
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
pub fn choose_winner(
    summary: &[SelectorRow],
    comparisons: &[Comparison],
    first: &str,
) -> &'static str {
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

    #[test]
    fn selectors_are_named_and_placed_once() {
        let names: Vec<&str> = SelectorId::ALL.iter().map(|s| s.name()).collect();
        assert_eq!(
            names,
            [
                "FIXED", "RAND", "OPT_glob", "OPT_ind", "knn", "mlp", "ensemble"
            ]
        );
        for (i, s) in SelectorId::ALL.iter().enumerate() {
            assert_eq!(s.position(), i);
        }
        let of = |l| {
            SelectorId::baselines(l)
                .map(SelectorId::name)
                .collect::<Vec<_>>()
        };
        assert_eq!(of(0), ["FIXED", "RAND"]);
        assert_eq!(of(2), ["FIXED", "RAND", "knn"]);
    }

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
