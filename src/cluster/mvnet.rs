//! Deep multi-view clustering (DMVC, thesis section 4.3.3.2) with JULE: the views are the
//! features of several networks for the same pictures.
//!
//! - **MVnet**: an MLP `d_j-160-160` per view, their outputs side by side, an output MLP
//!   `160 M-160-160`. Each view's MLP is pretrained by JULE on its own view; the output MLP
//!   by JULE on the views' (frozen) embeddings side by side; then JULE runs over the whole
//!   MVnet (fine-tuning), its initial clusters found in the initialised MVnet's embedding.
//! - **MVnet_fix**: the clusters of the output MLP's pretraining, without fine-tuning.
//! - **CC** (concatenate and cluster): JULE on the views' unit rows side by side.
//! - **Views** (not in the thesis): each view's MLP pretrained by JULE as for MVnet, then the
//!   merging rule alone ([`super::gdl`]) on the views' embeddings side by side, with no
//!   output MLP. Measured on UMist, training an MLP over good inputs (the output MLP over the
//!   learned views, or CC over the features) gained nothing over the merging rule on the
//!   same inputs: the network learns to keep apart the many small clusters of the early
//!   periods, some of which should merge later (README, issue 18). This variant keeps what
//!   the per-view training learned and skips that step.
//!
//! Every stage is a [`JuleRun`], so each is checkpointed and resumed period by period like a
//! single-view run; a finished stage leaves a [`StageResult`] (its clusters and weights)
//! that the later stages build on.

use ndarray::{Array2, ArrayView2, Axis, concatenate};
use serde::{Deserialize, Serialize};

use super::ClusterError;
use super::gdl::GdlParams;
use super::jule::{
    HIDDEN, JuleOutcome, JuleParams, JuleRun, OUTPUT, PeriodReport, cluster_afresh, embed_with,
    network_inputs, unit_rows,
};
use super::network::{Mlp, Net, Snapshot};
use crate::work::{Cost, Stop};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Variant {
    MvNet,
    MvNetFix,
    Cc,
    Views,
}

impl Variant {
    pub const NAMES: [&'static str; 4] = ["mvnet", "mvnet-fix", "cc", "views"];

    pub fn name(self) -> &'static str {
        match self {
            Variant::MvNet => "mvnet",
            Variant::MvNetFix => "mvnet-fix",
            Variant::Cc => "cc",
            Variant::Views => "views",
        }
    }

    pub fn parse(name: &str) -> Option<Variant> {
        match name {
            "mvnet" => Some(Variant::MvNet),
            "mvnet-fix" => Some(Variant::MvNetFix),
            "cc" => Some(Variant::Cc),
            "views" => Some(Variant::Views),
            _ => None,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct DmvcParams {
    /// JULE's parameters for every stage (each stage's seed derived from `jule.seed`); the
    /// retraining, when asked, applies to the last stage.
    pub jule: JuleParams,
    pub variant: Variant,
}

/// One JULE run of a DMVC run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    /// Pretraining view `j`'s MLP.
    View(usize),
    /// Pretraining the output MLP on the views' embeddings.
    Output,
    /// JULE over the whole MVnet.
    FineTune,
    /// JULE on the concatenated views (CC).
    Concatenated,
}

impl Stage {
    /// The checkpoint key of the stage.
    pub fn key(self) -> String {
        match self {
            Stage::View(j) => format!("view-{j}"),
            Stage::Output => "output".into(),
            Stage::FineTune => "fine-tune".into(),
            Stage::Concatenated => "concatenated".into(),
        }
    }
}

/// What a finished stage leaves to the next ones.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageResult {
    pub labels: Vec<usize>,
    pub dims: Vec<Vec<usize>>,
    pub network: Snapshot,
}

impl StageResult {
    pub fn of(out: &JuleOutcome) -> StageResult {
        StageResult {
            labels: out.labels.clone(),
            dims: out.dims.clone(),
            network: out.network.clone(),
        }
    }
}

impl DmvcParams {
    pub fn check(&self, views: &[(usize, usize)]) -> Result<(), ClusterError> {
        if views.len() < 2 {
            return Err(ClusterError::param(
                "models",
                "at least two (one view per model)",
                views.len(),
            ));
        }
        let n = views[0].0;
        if views.iter().any(|v| v.0 != n) {
            return Err(ClusterError::Training(
                "views of different row counts".into(),
            ));
        }
        self.jule.check(n)
    }

    /// The stages of the run, in order.
    pub fn stages(&self, views: usize) -> Vec<Stage> {
        match self.variant {
            Variant::Cc => vec![Stage::Concatenated],
            Variant::Views => (0..views).map(Stage::View).collect(),
            Variant::MvNetFix => (0..views).map(Stage::View).chain([Stage::Output]).collect(),
            Variant::MvNet => (0..views)
                .map(Stage::View)
                .chain([Stage::Output, Stage::FineTune])
                .collect(),
        }
    }

    /// JULE's parameters for `stage`: its own seed, and no retraining but in the last (in
    /// every view with [`Variant::Views`], whose views are all last).
    fn stage_params(&self, stage: Stage, views: usize) -> JuleParams {
        let stages = self.stages(views);
        let index = stages.iter().position(|s| *s == stage).unwrap_or(0);
        let last = index + 1 == stages.len() || self.variant == Variant::Views;
        JuleParams {
            seed: self.jule.seed.wrapping_add(index as u64),
            retrain: self.jule.retrain && last,
            ..self.jule.clone()
        }
    }

    /// Memory and arithmetic: every stage's JULE, the widest input the concatenation.
    pub fn cost(&self, views: &[(usize, usize)]) -> Cost {
        let n = views.first().map_or(0, |v| v.0);
        let total: usize = views.iter().map(|v| v.1).sum();
        let mut cost = Cost::values(0.0, 8);
        for stage in self.stages(views.len()) {
            let d = match stage {
                Stage::View(j) => views[j].1,
                Stage::Output => OUTPUT * views.len(),
                Stage::FineTune => total + OUTPUT * views.len(),
                Stage::Concatenated => total,
            };
            cost = cost.then(self.jule.cost(n, d));
        }
        if self.variant == Variant::Views {
            cost = cost.then(GdlParams::cost(
                n,
                OUTPUT * views.len(),
                self.jule.neighbours,
            ));
        }
        cost
    }

    /// The [`JuleRun`] of `stage` (resumed from `state` when given), the earlier stages'
    /// results in `done` (one per stage before it, in order).
    pub fn stage_run(
        &self,
        stage: Stage,
        views: &[ArrayView2<f64>],
        done: &[StageResult],
        state: Option<super::jule::JuleState>,
    ) -> Result<JuleRun, ClusterError> {
        let p = self.stage_params(stage, views.len());
        let m = views.len();
        match stage {
            Stage::View(j) => JuleRun::new(&p, views[j], state),
            Stage::Output => JuleRun::new(&p, self.view_embeddings(views, done)?.view(), state),
            Stage::Concatenated => {
                let units: Vec<Array2<f64>> = views.iter().map(|v| unit_rows(*v)).collect();
                let parts: Vec<ArrayView2<f64>> = units.iter().map(|u| u.view()).collect();
                let joined = concatenate(Axis(1), &parts)
                    .map_err(|e| ClusterError::Training(e.to_string()))?;
                JuleRun::new(&p, joined.view(), state)
            }
            Stage::FineTune => {
                if done.len() < m + 1 {
                    return Err(ClusterError::Training(
                        "fine-tuning before pretraining".into(),
                    ));
                }
                let mut mlps = Vec::with_capacity(m);
                for (j, view) in views.iter().enumerate() {
                    let mlp = Mlp::xavier(&[view.ncols(), HIDDEN, OUTPUT], 0)?;
                    done[j].network.restore(&mlp.vars())?;
                    mlps.push(mlp);
                }
                let out = Mlp::xavier(&[OUTPUT * m, HIDDEN, OUTPUT], 0)?;
                done[m].network.restore(&out.vars())?;
                let inputs = views
                    .iter()
                    .map(|v| network_inputs(unit_rows(*v).view()))
                    .collect::<Result<Vec<_>, _>>()?;
                JuleRun::with_network(&p, inputs, Net::mvnet(mlps, out), state)
            }
        }
    }

    /// The pretrained views' embeddings side by side (the output MLP's input).
    fn view_embeddings(
        &self,
        views: &[ArrayView2<f64>],
        done: &[StageResult],
    ) -> Result<Array2<f64>, ClusterError> {
        let mut parts = Vec::with_capacity(views.len());
        for (j, view) in views.iter().enumerate() {
            let r = done
                .get(j)
                .ok_or_else(|| ClusterError::Training("output before the views".into()))?;
            let [dims] = r.dims.as_slice() else {
                return Err(ClusterError::Training("a view of several MLPs".into()));
            };
            parts.push(embed_with(dims, &r.network, *view)?);
        }
        let views: Vec<ArrayView2<f64>> = parts.iter().map(|p| p.view()).collect();
        concatenate(Axis(1), &views).map_err(|e| ClusterError::Training(e.to_string()))
    }

    /// What [`Variant::Views`] adds after its stages (`done`, one per view): the merging
    /// rule on the views' embeddings side by side, each on the unit sphere, so each view
    /// weighs the same. The outcome's embedding is that space (unit rows), its network the
    /// views' MLPs in order, its history the one merging step.
    pub fn fuse_views(
        &self,
        views: &[ArrayView2<f64>],
        done: &[StageResult],
        stop: &Stop,
    ) -> Result<JuleOutcome, ClusterError> {
        let space = unit_rows(self.view_embeddings(views, done)?.view());
        let merged = cluster_afresh(space.view(), self.jule.k, self.jule.neighbours, stop)?;
        let mut tensors = Vec::new();
        for r in &done[..views.len()] {
            tensors.extend(r.network.tensors.iter().cloned());
        }
        Ok(JuleOutcome {
            fallback_merges: merged.fallback_merges,
            initial_clusters: merged.initial_clusters,
            history: vec![PeriodReport {
                period: 0,
                clusters_before: merged.initial_clusters,
                clusters_after: merged.clusters,
                mean_loss: 0.0,
                triplets: 0,
                fallback_merges: merged.fallback_merges,
                train_ms: 0.0,
                graph_ms: merged.graph_ms,
                merge_ms: merged.merge_ms,
            }],
            labels: merged.labels,
            embedding: space,
            dims: done[..views.len()]
                .iter()
                .flat_map(|r| r.dims.iter().cloned())
                .collect(),
            network: Snapshot { tensors },
        })
    }

    /// Runs every stage to the end (no checkpoints: the evaluation harness and tests).
    pub fn fit_until(
        &self,
        views: &[ArrayView2<f64>],
        stop: &Stop,
    ) -> Result<JuleOutcome, ClusterError> {
        let dims: Vec<(usize, usize)> = views.iter().map(|v| v.dim()).collect();
        self.check(&dims)?;
        let stages = self.stages(views.len());
        let mut done = Vec::new();
        let mut last = None;
        for stage in stages {
            let mut run = self.stage_run(stage, views, &done, None)?;
            while !run.merged() {
                run.period(stop)?;
            }
            let out = run.finish(stop)?;
            done.push(StageResult::of(&out));
            last = Some(out);
        }
        if self.variant == Variant::Views {
            return self.fuse_views(views, &done, stop);
        }
        last.ok_or_else(|| ClusterError::Training("no stage".into()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::Scores;
    use rand::{Rng, SeedableRng};

    /// Two views of four groups: each view alone confuses two pairs of groups (it sees them
    /// in the same place), together they tell all four apart.
    fn two_views(per: usize, seed: u64) -> (Array2<f64>, Array2<f64>, Vec<usize>) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let (n, d) = (4 * per, 12);
        let mut a = Array2::zeros((n, d));
        let mut b = Array2::zeros((n, d));
        let mut truth = Vec::with_capacity(n);
        for i in 0..n {
            let g = i % 4;
            truth.push(g);
            // View a: groups {0, 1} and {2, 3} together; view b: {0, 2} and {1, 3}.
            let (ca, cb) = (g / 2, g % 2);
            for k in 0..d {
                a[[i, k]] = 1.0 + rng.random_range(-0.3..0.3);
                b[[i, k]] = 1.0 + rng.random_range(-0.3..0.3);
            }
            a[[i, ca]] += 4.0;
            b[[i, 6 + cb]] += 4.0;
        }
        (a, b, truth)
    }

    fn params(variant: Variant) -> DmvcParams {
        DmvcParams {
            jule: JuleParams {
                neighbours: 8,
                eta: 0.5,
                epochs: 2,
                ..JuleParams::defaults(4, 3)
            },
            variant,
        }
    }

    #[test]
    fn the_views_together_tell_apart_what_each_confuses() {
        let (a, b, truth) = two_views(40, 1);
        for variant in [
            Variant::MvNet,
            Variant::MvNetFix,
            Variant::Cc,
            Variant::Views,
        ] {
            let out = params(variant)
                .fit_until(&[a.view(), b.view()], &Stop::never())
                .unwrap();
            let nmi = Scores::compute(&truth, &out.labels).nmi;
            assert!(nmi > 0.9, "{variant:?}: {nmi}");
            let widths = match variant {
                Variant::Cc => vec![vec![24, 160, 160]],
                Variant::MvNetFix => vec![vec![320, 160, 160]],
                Variant::MvNet => vec![vec![12, 160, 160], vec![12, 160, 160], vec![320, 160, 160]],
                Variant::Views => vec![vec![12, 160, 160], vec![12, 160, 160]],
            };
            assert_eq!(out.dims, widths, "{variant:?}");
        }
    }

    #[test]
    fn one_view_is_refused() {
        let (a, _, _) = two_views(10, 2);
        let e = params(Variant::MvNet).fit_until(&[a.view()], &Stop::never());
        assert!(matches!(
            e,
            Err(ClusterError::InvalidParam { name: "models", .. })
        ));
    }
}
