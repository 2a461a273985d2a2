//! JULE, joint unsupervised learning of deep representations and image clusters (Yang, Parikh
//! and Batra, CVPR 2016; thesis section 4.3.3.1), over feature vectors: an MLP `d-160-160`
//! learns an embedding while the clusters are merged in it, period after period.
//!
//! - Initial clusters: the components of the 1-NN graph of the (L2-normalised) features.
//! - A period: `epochs` epochs of SGD on the weighted triplet loss (eq. 4.7)
//!   `max(0, gamma |z_a - z_p|^2 - |z_a - z_n|^2 + margin)` over triplets of each mini-batch,
//!   then the clusters are merged on the `K_s`-NN graph of the new embedding by the merging
//!   rule of [`super::gdl`] (eq. 4.5, 4.6, 4.8, incremental affinities) down to
//!   `max(floor((1 - eta) K), K*)` clusters. When no clusters are linked any more, the rest
//!   is merged by ward on the centroids and counted ([`PeriodReport::fallback_merges`]).
//! - Optionally a last period trains on the final clusters and re-derives them from the
//!   1-NN clusters of the retrained embedding ("retrain").
//!
//! Where the thesis is silent this follows JULE.torch (jwyang/JULE.torch, `train.lua`): the
//! embedding is L2-normalised (`nn.Normalize(2)`); triplets are formed inside each mini-batch,
//! every positive pair with up to 20 distinct negatives; SGD with momentum 0.9, weight decay
//! 5e-5 and the learning rate `lr (1 + 1e-4 t)^-0.75` over all steps `t` (the momentum
//! undamped, see [`MomentumSgd`]). Gamma is the paper's 2, not JULE.torch's `gamma_tr` of 1
//! (see [`JuleParams::defaults`]).
//!
//! Negatives: JULE.torch draws them from any other cluster of the batch; the thesis text
//! draws them from the `K_c` most affine clusters. The first is the default because it works:
//! on UMist the second was clearly worse in the issue-18 prototype (NMI 0.83-0.84 against
//! 0.91-0.95), the small MLP over-fitting 575 samples and pushing apart clusters that should
//! merge later. Both are offered ([`Negatives`]).
//!
//! A run is resumable: [`JuleState`] (labels, weights, optimiser velocities, step count) is
//! what a job checkpoints after each period; each period's random draws are seeded by the
//! seed and the period's number, so a resumed run continues exactly as an uninterrupted one.

use std::collections::BTreeMap;
use std::time::Instant;

use candle_core::{Device, Tensor};
use candle_nn::Optimizer;
use ndarray::{Array2, ArrayView2};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::ClusterError;
use super::gdl::{GdlParams, cluster_affinities, initial_clusters, knn_graph_until};
use super::network::{Mlp, MomentumSgd, Net, SgdConfig, Snapshot, normalize_rows};
use crate::work::{Cost, Stop};

/// Width of the hidden and the output layer (the thesis' and JULE's `d-160-160`).
pub const HIDDEN: usize = 160;
pub const OUTPUT: usize = 160;
/// SGD as JULE.torch: momentum, weight decay (the L2 regularisation), learning-rate decay.
const MOMENTUM: f64 = 0.9;
const WEIGHT_DECAY: f64 = 5e-5;
const LR_GAMMA: f64 = 1e-4;
const LR_POWER: f64 = 0.75;
/// Distinct negatives per positive pair (JULE.torch's `num_nsampling`).
const NEGATIVES_PER_PAIR: usize = 20;

/// Where the negatives of a triplet come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Negatives {
    /// Any other cluster of the mini-batch (JULE.torch; the default).
    AnyCluster,
    /// The `K_c` most affine clusters of the anchor's (the thesis' text).
    MostAffine,
}

impl Negatives {
    pub const NAMES: [&'static str; 2] = ["any", "affine"];

    pub fn name(self) -> &'static str {
        match self {
            Negatives::AnyCluster => "any",
            Negatives::MostAffine => "affine",
        }
    }

    pub fn parse(name: &str) -> Option<Negatives> {
        match name {
            "any" => Some(Negatives::AnyCluster),
            "affine" => Some(Negatives::MostAffine),
            _ => None,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct JuleParams {
    /// `K*`, the clusters wanted.
    pub k: usize,
    /// `K_s` (kappa): neighbours of each row in the graph.
    pub neighbours: usize,
    /// The unfolding rate: each period merges down to `max(floor((1 - eta) K), K*)`.
    pub eta: f64,
    /// Training epochs per period.
    pub epochs: usize,
    pub batch: usize,
    pub learning_rate: f64,
    /// Weight of the positive pair in the triplet loss.
    pub gamma: f64,
    pub margin: f64,
    pub negatives: Negatives,
    /// `K_c`: the affine clusters negatives come from with [`Negatives::MostAffine`].
    pub affine_clusters: usize,
    pub retrain: bool,
    pub seed: u64,
}

impl JuleParams {
    /// The paper's defaults (kappa = 20, K_c = 5, gamma = 2, margin 0.2, eta = 0.9, learning
    /// rate 0.01, batch 100, 20 epochs per period). JULE.torch's `gamma_tr` is 1, but with
    /// the undamped momentum of [`MomentumSgd`] the paper's 2 is better on each of UMist's
    /// three default models over 20 seeds (README).
    pub fn defaults(k: usize, seed: u64) -> JuleParams {
        JuleParams {
            k,
            neighbours: 20,
            eta: 0.9,
            epochs: 20,
            batch: 100,
            learning_rate: 0.01,
            gamma: 2.0,
            margin: 0.2,
            negatives: Negatives::AnyCluster,
            affine_clusters: 5,
            retrain: false,
            seed,
        }
    }

    pub fn check(&self, n: usize) -> Result<(), ClusterError> {
        if self.k < 2 || self.k > n {
            return Err(ClusterError::InvalidK {
                k: self.k,
                n_items: n,
            });
        }
        let rule = |ok: bool, name, rule, value: String| {
            if ok {
                Ok(())
            } else {
                Err(ClusterError::InvalidParam { name, rule, value })
            }
        };
        rule(
            self.neighbours >= 1 && self.neighbours < n,
            "neighbours",
            "at least 1 and below the number of items",
            self.neighbours.to_string(),
        )?;
        rule(
            self.eta > 0.0 && self.eta < 1.0,
            "eta",
            "in (0, 1)",
            self.eta.to_string(),
        )?;
        rule(
            (1..=1000).contains(&self.epochs),
            "epochs",
            "1 to 1000",
            self.epochs.to_string(),
        )?;
        rule(
            (2..=10_000).contains(&self.batch),
            "batch",
            "2 to 10000",
            self.batch.to_string(),
        )?;
        rule(
            self.learning_rate > 0.0 && self.learning_rate <= 10.0,
            "learning_rate",
            "in (0, 10]",
            self.learning_rate.to_string(),
        )?;
        rule(
            self.gamma > 0.0 && self.gamma <= 100.0,
            "gamma",
            "in (0, 100]",
            self.gamma.to_string(),
        )?;
        rule(
            (0.0..=4.0).contains(&self.margin),
            "margin",
            "in [0, 4] (squared distances on the unit sphere are at most 4)",
            self.margin.to_string(),
        )?;
        rule(
            (1..=1000).contains(&self.affine_clusters),
            "affine_clusters",
            "1 to 1000",
            self.affine_clusters.to_string(),
        )
    }

    /// The number of clusters after a period that starts with `clusters` (eq. 4.8's rule).
    /// Written `K - ceil(eta K)` as JULE.torch does, which is `floor((1 - eta) K)` without
    /// the rounding of `1 - eta` (0.1 * 2000 is 199.99... in floating point).
    pub fn next_clusters(&self, clusters: usize) -> usize {
        let merges = ((self.eta * clusters as f64) - 1e-9).ceil().max(1.0) as usize;
        clusters.saturating_sub(merges).max(self.k)
    }

    /// Periods of a run from `initial` clusters (at most n / 2: every 1-NN cluster holds two
    /// rows or more).
    pub fn periods(&self, initial: usize) -> usize {
        let mut clusters = initial;
        let mut periods = 0;
        while clusters > self.k {
            clusters = self.next_clusters(clusters);
            periods += 1;
        }
        periods + usize::from(self.retrain)
    }

    /// Peak memory (the inputs in two precisions, the embedding, one batch's activations
    /// and triplets, the neighbour graph) and the arithmetic of training and of the graphs.
    pub fn cost(&self, n: usize, d: usize) -> Cost {
        let periods = self.periods(n / 2).max(1) as f64;
        let (nf, df, b) = (n as f64, d as f64, self.batch.min(n) as f64);
        let weights = df * HIDDEN as f64 + (HIDDEN * OUTPUT) as f64;
        let train =
            self.epochs as f64 * (6.0 * nf * weights + (nf / b) * 6.0 * b * b * OUTPUT as f64);
        let memory = Cost::values(nf * df, 12)
            .plus(Cost::values(nf * OUTPUT as f64, 12))
            .plus(Cost::values(
                3.0 * weights + b * b * NEGATIVES_PER_PAIR as f64,
                8,
            ));
        let graph = GdlParams::cost(n, OUTPUT, self.neighbours);
        memory
            .plus(graph)
            .plus(Cost::flops(periods * (train + 2.0 * nf * weights)))
            .plus(Cost::flops((periods - 1.0) * 2.0 * nf * nf * OUTPUT as f64))
    }

    /// Runs JULE to the end.
    pub fn fit_until(&self, x: ArrayView2<f64>, stop: &Stop) -> Result<JuleOutcome, ClusterError> {
        let mut run = JuleRun::new(self, x, None)?;
        while !run.merged() {
            run.period(stop)?;
        }
        run.finish(stop)
    }
}

/// What one period did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PeriodReport {
    pub period: usize,
    pub clusters_before: usize,
    pub clusters_after: usize,
    /// Mean triplet loss over the period's steps, and the triplets it trained on.
    pub mean_loss: f64,
    pub triplets: u64,
    pub fallback_merges: usize,
    pub train_ms: f64,
    pub graph_ms: f64,
    pub merge_ms: f64,
}

/// Everything a run needs to go on after a restart.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JuleState {
    /// The current clusters, `0..clusters` in the order of each cluster's first row.
    pub labels: Vec<usize>,
    pub clusters: usize,
    pub initial_clusters: usize,
    /// Periods done.
    pub period: usize,
    /// SGD steps done (the learning-rate schedule runs over all of them).
    pub steps: u64,
    pub network: Snapshot,
    pub velocity: Snapshot,
    /// With [`Negatives::MostAffine`]: each cluster's `K_c` most affine clusters.
    pub affine: Vec<Vec<usize>>,
    pub history: Vec<PeriodReport>,
}

/// The result of a run.
#[derive(Debug, Clone)]
pub struct JuleOutcome {
    pub labels: Vec<usize>,
    /// The learned embedding of every row (unit vectors of [`OUTPUT`] values).
    pub embedding: Array2<f64>,
    /// The trained network: the layer widths of each of its MLPs, and the weights.
    pub dims: Vec<Vec<usize>>,
    pub network: Snapshot,
    pub initial_clusters: usize,
    pub fallback_merges: usize,
    pub history: Vec<PeriodReport>,
}

/// A run in progress: the network and optimiser on candle, the inputs, the state.
pub struct JuleRun {
    params: JuleParams,
    inputs: Vec<Tensor>,
    net: Net,
    optimiser: MomentumSgd,
    state: JuleState,
}

/// Rows scaled to the unit sphere, the space of the initial graph (JULE.torch's `renorm`).
pub fn unit_rows(x: ArrayView2<f64>) -> Array2<f64> {
    let mut out = x.to_owned();
    for mut row in out.rows_mut() {
        let norm = row.dot(&row).sqrt();
        if norm > 0.0 {
            row /= norm;
        }
    }
    out
}

/// What the network sees: the unit rows scaled to a mean square of one per feature, the
/// geometry of the initial graph at the scale Xavier's initialisation expects.
pub fn network_inputs(unit: ArrayView2<f64>) -> Result<Tensor, ClusterError> {
    let (n, d) = unit.dim();
    let scale = (d as f64).sqrt();
    let values: Vec<f32> = unit.iter().map(|v| (v * scale) as f32).collect();
    Ok(Tensor::from_vec(values, (n, d), &Device::Cpu)?)
}

fn embedding(net: &Net, inputs: &[Tensor]) -> Result<Array2<f64>, ClusterError> {
    let z = normalize_rows(&net.forward(inputs, None)?)?;
    let (n, o) = z.dims2()?;
    let values = z.flatten_all()?.to_vec1::<f32>()?;
    Array2::from_shape_vec((n, o), values.into_iter().map(f64::from).collect())
        .map_err(|e| ClusterError::Training(e.to_string()))
}

/// The embedding of the rows of `x` by a trained network (layer widths `dims`, weights
/// `network`): how newcomers enter a JULE run's learned space.
pub fn embed_with(
    dims: &[usize],
    network: &Snapshot,
    x: ArrayView2<f64>,
) -> Result<Array2<f64>, ClusterError> {
    if dims.first() != Some(&x.ncols()) {
        return Err(ClusterError::Training(format!(
            "a network for {:?} inputs given rows of {}",
            dims.first(),
            x.ncols()
        )));
    }
    let mlp = Mlp::xavier(dims, 0)?;
    network.restore(&mlp.vars())?;
    embedding(&Net::single(mlp), &[network_inputs(unit_rows(x).view())?])
}

/// Labels `0..m` in the order of each cluster's first row.
fn renamed(labels: &[usize]) -> (Vec<usize>, usize) {
    let mut names: BTreeMap<usize, usize> = BTreeMap::new();
    let mut out = Vec::with_capacity(labels.len());
    for &l in labels {
        let next = names.len();
        out.push(*names.entry(l).or_insert(next));
    }
    (out, names.len())
}

impl JuleRun {
    /// Starts a run on the rows of `x` (initial clusters from the features, a fresh
    /// `d-160-160` MLP), or resumes one from `state`.
    pub fn new(
        params: &JuleParams,
        x: ArrayView2<f64>,
        state: Option<JuleState>,
    ) -> Result<JuleRun, ClusterError> {
        let (n, d) = x.dim();
        params.check(n)?;
        super::check_data(x, params.k)?;
        let unit = unit_rows(x);
        let inputs = vec![network_inputs(unit.view())?];
        let net = Net::single(Mlp::xavier(&[d, HIDDEN, OUTPUT], params.seed)?);
        JuleRun::start(params, inputs, net, unit.view(), state)
    }

    /// Starts a run of a given network over its inputs (one tensor per view, rows from
    /// [`network_inputs`]) with the initial clusters found in the network's own embedding
    /// (MVnet's fine-tuning), or resumes one from `state`.
    pub fn with_network(
        params: &JuleParams,
        inputs: Vec<Tensor>,
        net: Net,
        state: Option<JuleState>,
    ) -> Result<JuleRun, ClusterError> {
        let n = inputs.first().map_or(Ok(0), |t| t.dims2().map(|d| d.0))?;
        params.check(n)?;
        let space = embedding(&net, &inputs)?;
        JuleRun::start(params, inputs, net, space.view(), state)
    }

    fn start(
        params: &JuleParams,
        inputs: Vec<Tensor>,
        net: Net,
        space: ArrayView2<f64>,
        state: Option<JuleState>,
    ) -> Result<JuleRun, ClusterError> {
        let n = space.nrows();
        let optimiser = MomentumSgd::new(
            net.vars(),
            SgdConfig {
                learning_rate: params.learning_rate,
                momentum: MOMENTUM,
                weight_decay: WEIGHT_DECAY,
            },
        )?;
        let state = match state {
            Some(state) => {
                if state.labels.len() != n {
                    return Err(ClusterError::Training(format!(
                        "a checkpoint of {} rows for {n} rows",
                        state.labels.len()
                    )));
                }
                state.network.restore(&net.vars())?;
                state.velocity.restore(optimiser.velocity())?;
                state
            }
            None => {
                let graph = knn_graph_until(space, params.neighbours, &Stop::never())?;
                let (first, count) = initial_clusters(&graph);
                let first: Vec<usize> = first.iter().map(|&l| l as usize).collect();
                // Too few 1-NN clusters for k (tiny inputs): start from single rows.
                let (labels, clusters) = if count >= params.k {
                    renamed(&first)
                } else {
                    ((0..n).collect(), n)
                };
                let affine = match params.negatives {
                    Negatives::AnyCluster => Vec::new(),
                    Negatives::MostAffine => {
                        most_affine(&graph, &labels, clusters, params.affine_clusters)
                    }
                };
                JuleState {
                    labels,
                    clusters,
                    initial_clusters: clusters,
                    period: 0,
                    steps: 0,
                    network: Snapshot::of(&net.vars())?,
                    velocity: Snapshot::of(optimiser.velocity())?,
                    affine,
                    history: Vec::new(),
                }
            }
        };
        Ok(JuleRun {
            params: params.clone(),
            inputs,
            net,
            optimiser,
            state,
        })
    }

    /// The periods this run makes in all (from its initial clusters) and its epochs per
    /// period.
    pub fn plan(&self) -> (usize, usize) {
        (
            self.params.periods(self.state.initial_clusters),
            self.params.epochs,
        )
    }

    /// The state to checkpoint.
    pub fn state(&self) -> &JuleState {
        &self.state
    }

    /// Whether the clusters are down to `k` (only [`JuleRun::finish`] is left).
    pub fn merged(&self) -> bool {
        self.state.clusters <= self.params.k
    }

    /// The random stream of period `p`, independent of how the run got there.
    fn rng(&self, period: usize) -> ChaCha8Rng {
        ChaCha8Rng::seed_from_u64(
            self.params
                .seed
                .wrapping_add((period as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15)),
        )
    }

    /// Trains `epochs` epochs on the current clusters; returns the mean loss and triplets.
    fn train(&mut self, rng: &mut ChaCha8Rng, stop: &Stop) -> Result<(f64, u64), ClusterError> {
        let n = self.state.labels.len();
        let p = self.params.clone();
        let mut order: Vec<u32> = (0..n as u32).collect();
        let (mut loss_sum, mut triplets) = (0.0, 0u64);
        for _ in 0..p.epochs {
            stop.check()?;
            order.shuffle(rng);
            for chunk in order.chunks(p.batch) {
                let step = self.state.steps;
                self.state.steps += 1;
                let (pos, neg) = batch_triplets(
                    chunk,
                    &self.state.labels,
                    p.negatives,
                    &self.state.affine,
                    rng,
                );
                if pos.is_empty() {
                    continue;
                }
                let lr = p.learning_rate * (1.0 + LR_GAMMA * step as f64).powf(-LR_POWER);
                self.optimiser.set_learning_rate(lr);
                let b = chunk.len();
                let rows = Tensor::from_slice(chunk, b, &Device::Cpu)?;
                let z = normalize_rows(&self.net.forward(&self.inputs, Some(&rows))?)?;
                // Squared distances of unit vectors: 2 - 2 z_a . z_b, all pairs of the batch.
                let d = z.matmul(&z.t()?)?.affine(-2.0, 2.0)?.flatten_all()?;
                let count = pos.len();
                let d_pos = d.index_select(&Tensor::from_vec(pos, count, &Device::Cpu)?, 0)?;
                let d_neg = d.index_select(&Tensor::from_vec(neg, count, &Device::Cpu)?, 0)?;
                let loss = ((d_pos * p.gamma)? - d_neg)?
                    .affine(1.0, p.margin)?
                    .relu()?
                    .mean_all()?;
                self.optimiser.backward_step(&loss)?;
                loss_sum += loss.to_scalar::<f32>()? as f64 * count as f64;
                triplets += count as u64;
            }
        }
        let mean = if triplets > 0 {
            loss_sum / triplets as f64
        } else {
            0.0
        };
        Ok((mean, triplets))
    }

    /// The embedding of every row, unit vectors.
    pub fn embed(&self) -> Result<Array2<f64>, ClusterError> {
        embedding(&self.net, &self.inputs)
    }

    /// One period: training on the current clusters, then merging in the new embedding.
    pub fn period(&mut self, stop: &Stop) -> Result<&PeriodReport, ClusterError> {
        let period = self.state.period;
        let mut rng = self.rng(period);
        let t = Instant::now();
        let (mean_loss, triplets) = self.train(&mut rng, stop)?;
        let train_ms = t.elapsed().as_secs_f64() * 1e3;
        let t = Instant::now();
        let z = self.embed()?;
        let graph = knn_graph_until(z.view(), self.params.neighbours, stop)?;
        let graph_ms = t.elapsed().as_secs_f64() * 1e3;
        let t = Instant::now();
        let before = self.state.clusters;
        let target = self.params.next_clusters(before);
        let merged = GdlParams {
            k: target,
            neighbours: self.params.neighbours,
        }
        .merge_from(z.view(), &graph, Some(&self.state.labels), stop)?;
        let (labels, clusters) = renamed(&merged.labels);
        if self.params.negatives == Negatives::MostAffine {
            self.state.affine = most_affine(&graph, &labels, clusters, self.params.affine_clusters);
        }
        let merge_ms = t.elapsed().as_secs_f64() * 1e3;
        self.state.labels = labels;
        self.state.clusters = clusters;
        self.state.period += 1;
        self.state.network = Snapshot::of(&self.net.vars())?;
        self.state.velocity = Snapshot::of(self.optimiser.velocity())?;
        self.state.history.push(PeriodReport {
            period,
            clusters_before: before,
            clusters_after: clusters,
            mean_loss,
            triplets,
            fallback_merges: merged.fallback_merges,
            train_ms,
            graph_ms,
            merge_ms,
        });
        Ok(self.state.history.last().expect("just pushed"))
    }

    /// The optional retraining, then the outcome. Call once [`JuleRun::merged`].
    pub fn finish(mut self, stop: &Stop) -> Result<JuleOutcome, ClusterError> {
        if !self.merged() {
            return Err(ClusterError::Training(format!(
                "finish with {} clusters left for k = {}",
                self.state.clusters, self.params.k
            )));
        }
        if self.params.retrain {
            let period = self.state.period;
            let mut rng = self.rng(period);
            let t = Instant::now();
            let (mean_loss, triplets) = self.train(&mut rng, stop)?;
            let train_ms = t.elapsed().as_secs_f64() * 1e3;
            let t = Instant::now();
            let z = self.embed()?;
            let embed_ms = t.elapsed().as_secs_f64() * 1e3;
            let again = cluster_afresh(z.view(), self.params.k, self.params.neighbours, stop)?;
            self.state.history.push(PeriodReport {
                period,
                clusters_before: self.state.clusters,
                clusters_after: again.clusters,
                mean_loss,
                triplets,
                fallback_merges: again.fallback_merges,
                train_ms,
                graph_ms: embed_ms + again.graph_ms,
                merge_ms: again.merge_ms,
            });
            self.state.labels = again.labels;
            self.state.clusters = again.clusters;
            self.state.period += 1;
        }
        let embedding = self.embed()?;
        Ok(JuleOutcome {
            fallback_merges: self.state.history.iter().map(|h| h.fallback_merges).sum(),
            labels: self.state.labels,
            embedding,
            dims: self.net.dims(),
            network: Snapshot::of(&self.net.vars())?,
            initial_clusters: self.state.initial_clusters,
            history: self.state.history,
        })
    }
}

/// Clusters found afresh in a space: its `neighbours`-NN graph, the 1-NN initial clusters,
/// then the merging rule down to `k`.
pub struct Afresh {
    /// Labels `0..clusters` in the order of each cluster's first row.
    pub labels: Vec<usize>,
    pub clusters: usize,
    pub initial_clusters: usize,
    pub fallback_merges: usize,
    pub graph_ms: f64,
    pub merge_ms: f64,
}

/// How JULE's retraining ends, and DMVC's `views` variant ([`super::mvnet`]).
pub fn cluster_afresh(
    space: ArrayView2<f64>,
    k: usize,
    neighbours: usize,
    stop: &Stop,
) -> Result<Afresh, ClusterError> {
    let t = Instant::now();
    let graph = knn_graph_until(space, neighbours, stop)?;
    let graph_ms = t.elapsed().as_secs_f64() * 1e3;
    let t = Instant::now();
    let merged = GdlParams { k, neighbours }.merge_from(space, &graph, None, stop)?;
    let (labels, clusters) = renamed(&merged.labels);
    Ok(Afresh {
        labels,
        clusters,
        initial_clusters: merged.initial_clusters,
        fallback_merges: merged.fallback_merges,
        graph_ms,
        merge_ms: t.elapsed().as_secs_f64() * 1e3,
    })
}

/// Each cluster's `k_c` most affine clusters on `graph` (highest affinity first, ties by
/// label).
fn most_affine(
    graph: &super::gdl::KnnGraph,
    labels: &[usize],
    clusters: usize,
    k_c: usize,
) -> Vec<Vec<usize>> {
    let mut by: Vec<Vec<(f64, usize)>> = vec![Vec::new(); clusters];
    for (a, b, affinity) in cluster_affinities(graph, labels) {
        by[a].push((affinity, b));
        by[b].push((affinity, a));
    }
    by.into_iter()
        .map(|mut v| {
            v.sort_by(|p, q| q.0.total_cmp(&p.0).then(p.1.cmp(&q.1)));
            v.into_iter().take(k_c).map(|(_, c)| c).collect()
        })
        .collect()
}

/// The triplets of one mini-batch, as positions in the batch's flattened `b x b` distance
/// matrix: `(a * b + p, a * b + n)` for anchor `a`, positive `p`, negative `n`. Every pair of
/// rows of a cluster (anchor before positive, as JULE.torch) with up to
/// [`NEGATIVES_PER_PAIR`] distinct negatives, and no more than the other clusters of the
/// batch less one.
fn batch_triplets(
    chunk: &[u32],
    labels: &[usize],
    negatives: Negatives,
    affine: &[Vec<usize>],
    rng: &mut ChaCha8Rng,
) -> (Vec<u32>, Vec<u32>) {
    let b = chunk.len();
    let mut groups: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    for (pos, &row) in chunk.iter().enumerate() {
        groups.entry(labels[row as usize]).or_default().push(pos);
    }
    let (mut ap, mut an) = (Vec::new(), Vec::new());
    if groups.len() < 2 {
        return (ap, an);
    }
    let per_pair = NEGATIVES_PER_PAIR.min(groups.len() - 1);
    let mut candidates: Vec<usize> = Vec::with_capacity(b);
    for (&label, members) in &groups {
        if members.len() < 2 {
            continue;
        }
        candidates.clear();
        match negatives {
            Negatives::AnyCluster => {
                candidates.extend((0..b).filter(|&pos| labels[chunk[pos] as usize] != label))
            }
            Negatives::MostAffine => {
                for c in affine.get(label).into_iter().flatten() {
                    if let Some(rows) = groups.get(c) {
                        candidates.extend(rows);
                    }
                }
            }
        }
        if candidates.is_empty() {
            continue;
        }
        let take = per_pair.min(candidates.len());
        for (i, &a) in members.iter().enumerate() {
            for &p in &members[i + 1..] {
                // `take` distinct negatives: a partial Fisher-Yates shuffle.
                for t in 0..take {
                    let r = rng.random_range(t..candidates.len());
                    candidates.swap(t, r);
                }
                for &n in &candidates[..take] {
                    ap.push((a * b + p) as u32);
                    an.push((a * b + n) as u32);
                }
            }
        }
    }
    (ap, an)
}

#[cfg(test)]
mod tests;
