//! Learned view scorers: predict the rescaled individual score s(I) of a candidate pose of a
//! scene never seen, from the CNN features of the scene's reference view and the pose's
//! angles (thesis section 6.4.3).
//!
//! - [`KnnScorer`]: non-parametric. The training scenes whose reference views look most like
//!   the query's (cosine similarity of centred features) lend their scores, each read at the
//!   candidate pose through a Gaussian kernel over the angle between poses. It transfers
//!   "which relative rotations were good for objects that looked like this".
//! - [`MlpScorer`]: the SV-net of figure 6.5 with a frozen backbone: features through a first
//!   fully connected block, concatenated with an encoding of the angles, a second block, a
//!   sigmoid. Trained with Adam on the squared error. Written by hand (ndarray products and
//!   the backward pass of three layers) because a deep-learning crate would be the largest
//!   dependency of ursa for a network of three layers.
//! - [`EnsembleScorer`]: the kNN and the mean of a few networks, each side's predictions
//!   standardised over the request's candidates and averaged. The two make different
//!   mistakes (the neighbours copy the profiles of look-alike objects, the networks
//!   generalise over all of them), so the mean ranks candidates better than either alone
//!   where both are about as good.

use ndarray::{Array1, Array2, Axis, s};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

/// One training scene: its reference view's features and its views' angles and scores.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainingScene {
    /// Category code: the automatic choice of neighbours validates across categories.
    pub category: usize,
    pub reference: Vec<f32>,
    /// `(theta_deg, phi_deg, scaled score)` of each view.
    pub views: Vec<(f64, f64, f64)>,
    /// The raw score s(I) of each view (same order).
    pub raw: Vec<f64>,
}

/// A trained scorer of either kind, as persisted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum ViewScorer {
    Knn(KnnScorer),
    Mlp(MlpScorer),
    Ensemble(EnsembleScorer),
}

impl ViewScorer {
    pub fn kind(&self) -> &'static str {
        match self {
            ViewScorer::Knn(_) => "knn",
            ViewScorer::Mlp(_) => "mlp",
            ViewScorer::Ensemble(_) => "ensemble",
        }
    }

    /// Feature length the scorer expects.
    pub fn dim(&self) -> usize {
        match self {
            ViewScorer::Knn(k) => k.mean.len(),
            ViewScorer::Mlp(m) => m.mean.len(),
            ViewScorer::Ensemble(e) => e.knn.mean.len(),
        }
    }

    /// Predicted scores of `candidates` (`(theta_deg, phi_deg)`) for the scene whose
    /// reference view has `reference` features.
    pub fn predict(&self, reference: &[f32], candidates: &[(f64, f64)]) -> Vec<f64> {
        match self {
            ViewScorer::Knn(k) => k.predict(reference, candidates),
            ViewScorer::Mlp(m) => m.predict(reference, candidates),
            ViewScorer::Ensemble(e) => e.predict(reference, candidates),
        }
    }
}

/// The kNN and a few networks together. The networks differ only in their seeds; their
/// mean prediction is steadier than any one of them (a single network's headroom moved
/// between 34% and 45% over the fold splits of COIL-100). Each side's predictions are
/// standardised over the candidates of the request (the kNN predicts raw scores, the
/// networks per-scene rescaled ones, so their scales differ), then the two are averaged.
/// The score is therefore relative: it ranks the candidates of one request, and a lone
/// candidate scores 0.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnsembleScorer {
    pub knn: KnnScorer,
    pub networks: Vec<MlpScorer>,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnsembleParams {
    /// Networks beside the kNN, trained with the MLP parameters from seeds `seed`,
    /// `seed + 1`, ...
    pub networks: usize,
}

impl Default for EnsembleParams {
    fn default() -> Self {
        EnsembleParams { networks: 3 }
    }
}

impl EnsembleScorer {
    /// Fits the networks the kNN is not given (`networks[0]` may be passed in already
    /// trained, with `mlp.seed`), in parallel.
    pub fn fit(
        scenes: &[TrainingScene],
        knn: KnnScorer,
        first_network: Option<MlpScorer>,
        mlp: MlpParams,
        params: EnsembleParams,
    ) -> EnsembleScorer {
        use rayon::prelude::*;
        let have = usize::from(first_network.is_some());
        let rest: Vec<MlpScorer> = (have..params.networks.max(1))
            .into_par_iter()
            .map(|i| {
                let seed = mlp.seed.wrapping_add(i as u64);
                MlpScorer::fit(scenes, MlpParams { seed, ..mlp })
            })
            .collect();
        EnsembleScorer {
            knn,
            networks: first_network.into_iter().chain(rest).collect(),
        }
    }

    pub fn predict(&self, reference: &[f32], candidates: &[(f64, f64)]) -> Vec<f64> {
        let neighbours = standardised(self.knn.predict(reference, candidates));
        let mut networks = vec![0.0; candidates.len()];
        for net in &self.networks {
            for (sum, y) in networks.iter_mut().zip(net.predict(reference, candidates)) {
                *sum += y;
            }
        }
        let networks = standardised(networks);
        neighbours
            .iter()
            .zip(&networks)
            .map(|(a, b)| 0.5 * (a + b))
            .collect()
    }
}

/// `(x - mean) / standard deviation`; all zeros when the values are equal.
fn standardised(mut x: Vec<f64>) -> Vec<f64> {
    let n = x.len().max(1) as f64;
    let mean = x.iter().sum::<f64>() / n;
    let sd = (x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
    let scale = if sd > 1e-12 { 1.0 / sd } else { 0.0 };
    x.iter_mut().for_each(|v| *v = (*v - mean) * scale);
    x
}

/// Unit vector of a pose on the sphere (theta azimuth, phi elevation).
fn direction(theta_deg: f64, phi_deg: f64) -> [f64; 3] {
    let (st, ct) = theta_deg.to_radians().sin_cos();
    let (sp, cp) = phi_deg.to_radians().sin_cos();
    [cp * ct, cp * st, sp]
}

/// Angle between two poses, degrees.
fn angle_between(a: (f64, f64), b: (f64, f64)) -> f64 {
    let (u, v) = (direction(a.0, a.1), direction(b.0, b.1));
    let dot = (u[0] * v[0] + u[1] * v[1] + u[2] * v[2]).clamp(-1.0, 1.0);
    dot.acos().to_degrees()
}

fn mean_of(rows: &[&[f32]]) -> Vec<f32> {
    let d = rows.first().map_or(0, |r| r.len());
    let mut m = vec![0f32; d];
    for r in rows {
        for (a, b) in m.iter_mut().zip(r.iter()) {
            *a += b;
        }
    }
    m.iter_mut().for_each(|v| *v /= rows.len().max(1) as f32);
    m
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Centred and L2-normalised.
fn unit_centred(x: &[f32], mean: &[f32]) -> Vec<f32> {
    let c: Vec<f32> = x.iter().zip(mean).map(|(a, b)| a - b).collect();
    let norm = c.iter().map(|v| v * v).sum::<f32>().sqrt();
    if norm > 0.0 {
        c.iter().map(|v| v / norm).collect()
    } else {
        c
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct KnnParams {
    /// Neighbouring scenes consulted; 0 chooses among [`NEIGHBOUR_CHOICES`] by
    /// leave-one-category-out validation on the training scenes.
    pub neighbours: usize,
    /// Width of the kernel over poses, degrees; 0 chooses among [`BANDWIDTH_CHOICES`] with
    /// the neighbours.
    pub bandwidth_deg: f64,
    /// Neighbours weigh `exp(cosine similarity / temperature)` relative to the closest; 0
    /// weighs them equally; `None` chooses among [`TEMPERATURE_CHOICES`] with the rest.
    pub temperature: Option<f64>,
}

impl Default for KnnParams {
    fn default() -> Self {
        KnnParams {
            neighbours: 0,
            bandwidth_deg: 0.0,
            temperature: None,
        }
    }
}

/// Neighbour counts the automatic choice tries.
pub const NEIGHBOUR_CHOICES: [usize; 7] = [1, 2, 3, 5, 8, 13, 21];
/// Kernel widths (degrees) the automatic choice tries.
pub const BANDWIDTH_CHOICES: [f64; 4] = [2.0, 5.0, 10.0, 20.0];
/// Similarity temperatures the automatic choice tries (0: equal weights). Cosine
/// similarities of neighbours differ by a few hundredths, hence the scale.
pub const TEMPERATURE_CHOICES: [f64; 5] = [0.0, 0.01, 0.02, 0.05, 0.1];

/// One combination tried by the automatic choice and the mean raw score of its picks.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ValidationRow {
    pub neighbours: usize,
    pub bandwidth_deg: f64,
    pub temperature: f64,
    pub mean_score: f64,
}

/// Normalised weights `exp((sim - max sim) / temperature)`; equal at temperature 0.
fn blend_weights(neighbours: &[(f32, usize)], temperature: f64) -> Vec<f64> {
    let top = neighbours
        .iter()
        .map(|n| n.0)
        .fold(f32::NEG_INFINITY, f32::max) as f64;
    let w: Vec<f64> = neighbours
        .iter()
        .map(|&(sim, _)| {
            if temperature > 0.0 {
                ((sim as f64 - top) / temperature).exp()
            } else {
                1.0
            }
        })
        .collect();
    let total: f64 = w.iter().sum();
    w.into_iter()
        .map(|v| v / total.max(f64::MIN_POSITIVE))
        .collect()
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KnnScorer {
    /// With the neighbour count in use (the chosen one when it was automatic).
    pub params: KnnParams,
    /// Every combination the automatic choice tried.
    #[serde(default)]
    pub validation: Vec<ValidationRow>,
    pub mean: Vec<f32>,
    /// Centred unit reference features of the training scenes.
    #[serde(with = "packed_rows")]
    pub references: Vec<Vec<f32>>,
    /// `(theta_deg, phi_deg, raw score)` of each training scene's views.
    pub views: Vec<Vec<(f64, f64, f64)>>,
}

impl KnnScorer {
    pub fn fit(scenes: &[TrainingScene], params: KnnParams) -> KnnScorer {
        let rows: Vec<&[f32]> = scenes.iter().map(|s| s.reference.as_slice()).collect();
        let mean = mean_of(&rows);
        let mut scorer = KnnScorer {
            params,
            validation: Vec::new(),
            references: rows.iter().map(|r| unit_centred(r, &mean)).collect(),
            // Raw scores, not the per-scene rescaled ones: averaged over neighbours, a scene
            // whose views all cluster equally well should add a flat profile, not its
            // Monte Carlo noise stretched to [0, 1].
            views: scenes
                .iter()
                .map(|s| {
                    s.views
                        .iter()
                        .zip(&s.raw)
                        .map(|(v, &r)| (v.0, v.1, r))
                        .collect()
                })
                .collect(),
            mean,
        };
        scorer.choose_by_validation(scenes);
        scorer
    }

    /// Fills the parameters left to validation (neighbours 0, bandwidth 0, temperature
    /// `None`) with the combination whose picks score best when every training scene is
    /// predicted from the scenes of the other categories; every combination tried is kept in
    /// `validation`. Ties go to the earlier choice (fewer neighbours, narrower kernel,
    /// uniform weights).
    fn choose_by_validation(&mut self, scenes: &[TrainingScene]) {
        let p = self.params;
        let ks: Vec<usize> = if p.neighbours == 0 {
            NEIGHBOUR_CHOICES.to_vec()
        } else {
            vec![p.neighbours]
        };
        let hs: Vec<f64> = if p.bandwidth_deg == 0.0 {
            BANDWIDTH_CHOICES.to_vec()
        } else {
            vec![p.bandwidth_deg]
        };
        let ts: Vec<f64> = match p.temperature {
            None => TEMPERATURE_CHOICES.to_vec(),
            Some(t) => vec![t],
        };
        if ks.len() * hs.len() * ts.len() == 1 {
            return;
        }
        let mut best: Option<ValidationRow> = None;
        let sims = self.similarities();
        for &h in &hs {
            self.params.bandwidth_deg = h;
            for row in self.validate(scenes, &sims, &ks, &ts) {
                if best.is_none_or(|b| row.mean_score > b.mean_score) {
                    best = Some(row);
                }
                self.validation.push(row);
            }
        }
        if let Some(b) = best {
            self.params.neighbours = b.neighbours;
            self.params.bandwidth_deg = b.bandwidth_deg;
            self.params.temperature = Some(b.temperature);
        }
    }

    /// Mean raw score of the view each (neighbours, temperature) choice picks, at the
    /// current bandwidth, each training scene predicted from the other categories' scenes.
    fn validate(
        &self,
        scenes: &[TrainingScene],
        similarities: &Array2<f32>,
        ks: &[usize],
        ts: &[f64],
    ) -> Vec<ValidationRow> {
        let max_k = ks.iter().copied().max().unwrap_or(1);
        let mut totals = vec![0.0; ks.len() * ts.len()];
        let mut counted = 0usize;
        for (i, scene) in scenes.iter().enumerate() {
            let mut sims: Vec<(f32, usize)> = (0..scenes.len())
                .filter(|&j| scenes[j].category != scene.category)
                .map(|j| (similarities[[i, j]], j))
                .collect();
            if sims.is_empty() {
                continue;
            }
            // The closest max_k, in order (a partial selection first: with every view of
            // every object as a scene there are thousands of candidates).
            let keep = max_k.min(sims.len());
            sims.select_nth_unstable_by(keep - 1, |a, b| b.0.total_cmp(&a.0));
            sims.truncate(keep);
            sims.sort_by(|a, b| b.0.total_cmp(&a.0));
            counted += 1;
            // profile[n][v]: neighbour n's score at this scene's view v (computed once).
            let profile: Vec<Vec<f64>> = sims
                .iter()
                .map(|&(_, j)| {
                    scene
                        .views
                        .iter()
                        .map(|&(t, p, _)| self.score_at(j, (t, p)))
                        .collect()
                })
                .collect();
            for (ki, &k) in ks.iter().enumerate() {
                for (ti, &t) in ts.iter().enumerate() {
                    let neighbours = &sims[..k.min(sims.len())];
                    let w = blend_weights(neighbours, t);
                    let predicted: Vec<f64> = (0..scene.views.len())
                        .map(|v| w.iter().enumerate().map(|(n, w)| w * profile[n][v]).sum())
                        .collect();
                    let pick = (0..predicted.len())
                        .max_by(|&a, &b| predicted[a].total_cmp(&predicted[b]).then(b.cmp(&a)))
                        .unwrap_or(0);
                    totals[ki * ts.len() + ti] += scene.raw.get(pick).copied().unwrap_or(0.0);
                }
            }
        }
        let mut rows = Vec::new();
        for (ki, &k) in ks.iter().enumerate() {
            for (ti, &t) in ts.iter().enumerate() {
                rows.push(ValidationRow {
                    neighbours: k,
                    bandwidth_deg: self.params.bandwidth_deg,
                    temperature: t,
                    mean_score: totals[ki * ts.len() + ti] / counted.max(1) as f64,
                });
            }
        }
        rows
    }

    /// Cosine similarities of every pair of training scenes, by one matrix product (the
    /// validation reads each pair once per kernel width; thousands of scenes when every view
    /// of an object serves as a reference).
    fn similarities(&self) -> Array2<f32> {
        let mut r = Array2::<f32>::zeros((self.references.len(), self.mean.len()));
        for (mut row, reference) in r.rows_mut().into_iter().zip(&self.references) {
            row.assign(&ndarray::ArrayView1::from(reference.as_slice()));
        }
        r.dot(&r.t())
    }

    pub fn predict(&self, reference: &[f32], candidates: &[(f64, f64)]) -> Vec<f64> {
        let q = unit_centred(reference, &self.mean);
        let mut sims: Vec<(f32, usize)> = self
            .references
            .iter()
            .enumerate()
            .map(|(i, r)| (dot(r, &q), i))
            .collect();
        let k = self.params.neighbours.clamp(1, sims.len().max(1));
        if sims.is_empty() {
            return vec![0.0; candidates.len()];
        }
        sims.select_nth_unstable_by(k - 1, |a, b| b.0.total_cmp(&a.0));
        let neighbours = &sims[..k];
        candidates
            .iter()
            .map(|&c| self.blend(neighbours, c))
            .collect()
    }

    /// The neighbours' scores at pose `c`, blended with [`blend_weights`].
    fn blend(&self, neighbours: &[(f32, usize)], c: (f64, f64)) -> f64 {
        let w = blend_weights(neighbours, self.params.temperature.unwrap_or(0.0));
        neighbours
            .iter()
            .zip(w)
            .map(|(&(_, i), w)| w * self.score_at(i, c))
            .sum()
    }

    /// Training scene `i`'s score at pose `c`: kernel-weighted mean over its views, or its
    /// nearest view's score when every weight underflows.
    fn score_at(&self, i: usize, c: (f64, f64)) -> f64 {
        let h = self.params.bandwidth_deg.max(1e-9);
        let (mut num, mut den) = (0.0, 0.0);
        let mut nearest = (f64::INFINITY, 0.0);
        for &(t, p, score) in &self.views[i] {
            let a = angle_between(c, (t, p));
            let w = (-0.5 * (a / h).powi(2)).exp();
            num += w * score;
            den += w;
            if a < nearest.0 {
                nearest = (a, score);
            }
        }
        if den > 1e-12 { num / den } else { nearest.1 }
    }
}

/// Serde form of a kNN scorer's reference features: the rows' little-endian `f32` bytes in
/// one base64 string. Trained on turned scenes, the COIL-100 scorer holds 7,200 rows of
/// 1,280 features: 125 MB as JSON numbers, 49 MB packed and read without parsing 9 million
/// numbers. Scorers stored as nested arrays (before the packing) still load.
mod packed_rows {
    use base64::Engine;
    use base64::engine::general_purpose::STANDARD;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    #[derive(Serialize, Deserialize)]
    struct Packed {
        rows: usize,
        dim: usize,
        f32_le_base64: String,
    }

    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Stored {
        Packed(Packed),
        Nested(Vec<Vec<f32>>),
    }

    pub fn serialize<S: Serializer>(rows: &[Vec<f32>], s: S) -> Result<S::Ok, S::Error> {
        let dim = rows.first().map_or(0, Vec::len);
        if rows.iter().any(|r| r.len() != dim) {
            return Err(serde::ser::Error::custom(
                "reference rows of unequal length",
            ));
        }
        let bytes: Vec<u8> = rows
            .iter()
            .flatten()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        Packed {
            rows: rows.len(),
            dim,
            f32_le_base64: STANDARD.encode(bytes),
        }
        .serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<Vec<f32>>, D::Error> {
        let packed = match Stored::deserialize(d)? {
            Stored::Nested(rows) => return Ok(rows),
            Stored::Packed(p) => p,
        };
        let bytes = STANDARD
            .decode(packed.f32_le_base64.as_bytes())
            .map_err(serde::de::Error::custom)?;
        if bytes.len() != packed.rows.saturating_mul(packed.dim).saturating_mul(4) {
            return Err(serde::de::Error::custom(format!(
                "{} bytes for {} rows of {} features",
                bytes.len(),
                packed.rows,
                packed.dim
            )));
        }
        let values: Vec<f32> = bytes
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        Ok(values
            .chunks(packed.dim.max(1))
            .take(packed.rows)
            .map(<[f32]>::to_vec)
            .collect())
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MlpParams {
    pub hidden_features: usize,
    pub hidden_joint: usize,
    pub dropout: f64,
    pub epochs: usize,
    /// (Scene, view) pairs per minibatch, rounded to whole scenes: a minibatch holds every
    /// view of the scenes in it (see [`MlpScorer::train_step`]).
    pub batch: usize,
    pub learning_rate: f64,
    pub weight_decay: f64,
    pub seed: u64,
}

impl Default for MlpParams {
    fn default() -> Self {
        MlpParams {
            hidden_features: 64,
            hidden_joint: 32,
            dropout: 0.3,
            epochs: 30,
            batch: 64,
            learning_rate: 1e-3,
            weight_decay: 1e-4,
            seed: 0,
        }
    }
}

/// Harmonics of the angles fed beside the features (the thesis feeds the raw angles; sines
/// and cosines make 0 and 360 degrees the same pose).
const ANGLE_HARMONICS: usize = 3;
const ANGLE_INPUTS: usize = 4 * ANGLE_HARMONICS;

fn encode_angles(theta_deg: f64, phi_deg: f64, out: &mut [f32]) {
    let (t, p) = (theta_deg.to_radians(), phi_deg.to_radians());
    for h in 0..ANGLE_HARMONICS {
        let f = (h + 1) as f64;
        out[4 * h] = (f * t).cos() as f32;
        out[4 * h + 1] = (f * t).sin() as f32;
        out[4 * h + 2] = (f * p).cos() as f32;
        out[4 * h + 3] = (f * p).sin() as f32;
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MlpScorer {
    pub params: MlpParams,
    pub mean: Vec<f32>,
    pub scale: Vec<f32>,
    /// Layers as (rows, cols, row-major weights, bias).
    pub w1: Layer,
    pub w2: Layer,
    pub w3: Layer,
    /// Mean squared error on the training pairs after the last epoch.
    pub train_mse: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Layer {
    pub inputs: usize,
    pub outputs: usize,
    pub weights: Vec<f32>,
    pub bias: Vec<f32>,
}

impl Layer {
    fn init(inputs: usize, outputs: usize, rng: &mut ChaCha8Rng) -> Layer {
        let s = (2.0 / inputs as f64).sqrt();
        Layer {
            inputs,
            outputs,
            weights: (0..inputs * outputs)
                .map(|_| (rng.sample::<f64, _>(StandardNormal) * s) as f32)
                .collect(),
            bias: vec![0.0; outputs],
        }
    }

    fn matrix(&self) -> Array2<f32> {
        Array2::from_shape_vec((self.inputs, self.outputs), self.weights.clone())
            .expect("layer shape")
    }

    fn forward(&self, x: &Array2<f32>) -> Array2<f32> {
        x.dot(&self.matrix()) + &Array1::from(self.bias.clone())
    }
}

/// Adam state of one layer.
struct Adam {
    m_w: Vec<f32>,
    v_w: Vec<f32>,
    m_b: Vec<f32>,
    v_b: Vec<f32>,
}

/// Moments below this are set to zero. The moments of a dead unit's weights decay by 0.9 and
/// 0.999 per step and would otherwise spend thousands of steps as subnormal numbers, whose
/// arithmetic is some hundred times slower (30 epochs on 4,608 generated scenes took 145 s;
/// 11.4 s with the floor and the update written to vectorise).
const MOMENT_FLOOR: f32 = 1e-30;

impl Adam {
    fn new(l: &Layer) -> Adam {
        Adam {
            m_w: vec![0.0; l.weights.len()],
            v_w: vec![0.0; l.weights.len()],
            m_b: vec![0.0; l.bias.len()],
            v_b: vec![0.0; l.bias.len()],
        }
    }

    fn step(&mut self, l: &mut Layer, gw: &Array2<f32>, gb: &Array1<f32>, p: &MlpParams, t: i32) {
        let wd = p.weight_decay as f32;
        // Products of transposes may come out column-major; the weights are row-major.
        let gw = gw.as_standard_layout();
        let gb = gb.as_standard_layout();
        let (gw, gb) = (gw.as_slice(), gb.as_slice());
        let (Some(gw), Some(gb)) = (gw, gb) else {
            unreachable!("standard layout is contiguous")
        };
        adam_update(&mut l.weights, gw, &mut self.m_w, &mut self.v_w, wd, p, t);
        adam_update(&mut l.bias, gb, &mut self.m_b, &mut self.v_b, 0.0, p, t);
    }
}

/// One Adam update of `weights` (with L2 weight decay `wd` added to the gradient), written
/// over equal-length slices so that it vectorises.
fn adam_update(
    weights: &mut [f32],
    grad: &[f32],
    m: &mut [f32],
    v: &mut [f32],
    wd: f32,
    p: &MlpParams,
    t: i32,
) {
    let (b1, b2, eps) = (0.9f32, 0.999f32, 1e-8f32);
    let lr = p.learning_rate as f32;
    let (c1, c2) = (1.0 - b1.powi(t), 1.0 - b2.powi(t));
    let n = weights.len();
    let (grad, m, v) = (&grad[..n], &mut m[..n], &mut v[..n]);
    for i in 0..n {
        let g = grad[i] + wd * weights[i];
        let mi = b1 * m[i] + (1.0 - b1) * g;
        let vi = b2 * v[i] + (1.0 - b2) * g * g;
        m[i] = if mi.abs() < MOMENT_FLOOR { 0.0 } else { mi };
        v[i] = if vi < MOMENT_FLOOR { 0.0 } else { vi };
        weights[i] -= lr * (m[i] / c1) / ((v[i] / c2).sqrt() + eps);
    }
}

/// The second block's input: each row of the first block's output beside the encoding of
/// its pose.
fn joint_input(hidden: &Array2<f32>, angles: &[(f64, f64)]) -> Array2<f32> {
    let h = hidden.ncols();
    let mut joint = Array2::<f32>::zeros((hidden.nrows(), h + ANGLE_INPUTS));
    joint.slice_mut(s![.., ..h]).assign(hidden);
    for (r, &(theta, phi)) in angles.iter().enumerate() {
        let mut row = joint.row_mut(r);
        let slice = row.as_slice_mut().expect("row-major");
        encode_angles(theta, phi, &mut slice[h..]);
    }
    joint
}

/// Scenes per minibatch: `batch` pairs at the scenes' mean number of views, at least one.
fn scenes_per_batch(batch: usize, pairs: usize, scenes: usize) -> usize {
    let views_per_scene = pairs as f64 / scenes.max(1) as f64;
    ((batch as f64 / views_per_scene.max(1.0)).round() as usize).max(1)
}

fn relu(x: &mut Array2<f32>) {
    x.mapv_inplace(|v| v.max(0.0));
}

fn sigmoid(v: f32) -> f32 {
    1.0 / (1.0 + (-v).exp())
}

impl MlpScorer {
    pub fn fit(scenes: &[TrainingScene], params: MlpParams) -> MlpScorer {
        let mut rng = ChaCha8Rng::seed_from_u64(params.seed);
        let d = scenes.first().map_or(0, |s| s.reference.len());
        let rows: Vec<&[f32]> = scenes.iter().map(|s| s.reference.as_slice()).collect();
        let mean = mean_of(&rows);
        let mut scale = vec![0f32; d];
        for r in &rows {
            for j in 0..d {
                scale[j] += (r[j] - mean[j]).powi(2);
            }
        }
        scale
            .iter_mut()
            .for_each(|v| *v = 1.0 / ((*v / rows.len().max(1) as f32).sqrt() + 1e-6));
        let refs = Array2::from_shape_fn((scenes.len(), d), |(i, j)| {
            (scenes[i].reference[j] - mean[j]) * scale[j]
        });
        let mut net = MlpScorer {
            params,
            mean,
            scale,
            w1: Layer::init(d, params.hidden_features, &mut rng),
            w2: Layer::init(
                params.hidden_features + ANGLE_INPUTS,
                params.hidden_joint,
                &mut rng,
            ),
            w3: Layer::init(params.hidden_joint, 1, &mut rng),
            train_mse: f64::NAN,
        };
        let pairs: usize = scenes.iter().map(|s| s.views.len()).sum();
        let per_batch = scenes_per_batch(params.batch, pairs, scenes.len());
        let mut adam = [Adam::new(&net.w1), Adam::new(&net.w2), Adam::new(&net.w3)];
        let mut order: Vec<usize> = (0..scenes.len()).collect();
        let mut t = 0;
        for _ in 0..params.epochs {
            order.shuffle(&mut rng);
            let mut sse = 0.0;
            for batch in order.chunks(per_batch) {
                t += 1;
                sse += net.train_step(&refs, scenes, batch, &mut adam, t, &mut rng);
            }
            net.train_mse = sse / pairs.max(1) as f64;
        }
        net
    }

    /// One minibatch of whole scenes (every view of each): forward with dropout, backward,
    /// Adam. Returns the batch's squared error.
    ///
    /// The first block reads only the reference view, so it runs once per scene and its
    /// output is repeated for the scene's views; its gradient sums over them. With every
    /// azimuth of an object as a reference (turned scenes) this is what keeps training in
    /// seconds: the 1,280 x 64 first block would otherwise run once per (scene, view) pair.
    fn train_step(
        &mut self,
        refs: &Array2<f32>,
        scenes: &[TrainingScene],
        batch: &[usize],
        adam: &mut [Adam; 3],
        t: i32,
        rng: &mut ChaCha8Rng,
    ) -> f64 {
        let h1n = self.params.hidden_features;
        // Pair r belongs to the batch's scene owner[r].
        let mut owner = Vec::new();
        let mut angles = Vec::new();
        let mut targets = Vec::new();
        for (k, &i) in batch.iter().enumerate() {
            for &(theta, phi, y) in &scenes[i].views {
                owner.push(k);
                angles.push((theta, phi));
                targets.push(y as f32);
            }
        }
        let b = owner.len();
        if b == 0 {
            return 0.0;
        }
        let x = refs.select(Axis(0), batch);
        let mut a1 = self.w1.forward(&x);
        relu(&mut a1);
        let keep = 1.0 - self.params.dropout as f32;
        let mask = Array2::from_shape_fn((b, h1n), |_| {
            if rng.random::<f32>() < keep {
                1.0 / keep
            } else {
                0.0
            }
        });
        let a1_pairs = &a1.select(Axis(0), &owner) * &mask;
        let joint = joint_input(&a1_pairs, &angles);
        let mut a2 = self.w2.forward(&joint);
        relu(&mut a2);
        let z3 = self.w3.forward(&a2);
        let y = z3.mapv(sigmoid);
        // d(MSE)/dz3 = 2 (y - target) y (1 - y) / b
        let mut sse = 0.0;
        let g3 = Array2::from_shape_fn((b, 1), |(r, _)| {
            let e = y[(r, 0)] - targets[r];
            sse += (e * e) as f64;
            2.0 * e * y[(r, 0)] * (1.0 - y[(r, 0)]) / b as f32
        });
        let gw3 = a2.t().dot(&g3);
        let gb3 = g3.sum_axis(Axis(0));
        let mut g2 = g3.dot(&self.w3.matrix().t());
        g2.zip_mut_with(&a2, |g, &a| {
            if a <= 0.0 {
                *g = 0.0
            }
        });
        let gw2 = joint.t().dot(&g2);
        let gb2 = g2.sum_axis(Axis(0));
        let g1_pairs = &g2
            .dot(&self.w2.matrix().t())
            .slice(s![.., ..h1n])
            .to_owned()
            * &mask;
        let mut g1 = Array2::<f32>::zeros((batch.len(), h1n));
        for (r, &k) in owner.iter().enumerate() {
            let mut row = g1.row_mut(k);
            row += &g1_pairs.row(r);
        }
        g1.zip_mut_with(&a1, |g, &a| {
            if a <= 0.0 {
                *g = 0.0
            }
        });
        let gw1 = x.t().dot(&g1);
        let gb1 = g1.sum_axis(Axis(0));
        let p = self.params;
        adam[0].step(&mut self.w1, &gw1, &gb1, &p, t);
        adam[1].step(&mut self.w2, &gw2, &gb2, &p, t);
        adam[2].step(&mut self.w3, &gw3, &gb3, &p, t);
        sse
    }

    pub fn predict(&self, reference: &[f32], candidates: &[(f64, f64)]) -> Vec<f64> {
        let x: Array1<f32> = reference
            .iter()
            .zip(&self.mean)
            .zip(&self.scale)
            .map(|((v, m), s)| (v - m) * s)
            .collect();
        let x = x.insert_axis(Axis(0));
        let mut a1 = self.w1.forward(&x);
        relu(&mut a1);
        let a1 = a1
            .broadcast((candidates.len(), a1.ncols()))
            .expect("one row broadcasts")
            .to_owned();
        let joint = joint_input(&a1, candidates);
        let mut a2 = self.w2.forward(&joint);
        relu(&mut a2);
        let z3 = self.w3.forward(&a2);
        z3.column(0).iter().map(|&v| sigmoid(v) as f64).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Scenes of two looks: look A scores well near theta 0, look B near theta 90.
    fn scenes(n: usize, seed: u64) -> Vec<TrainingScene> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|i| {
                let a = i % 2 == 0;
                let reference: Vec<f32> = (0..16)
                    .map(|j| {
                        let base = if (j < 8) == a { 1.0 } else { 0.0 };
                        base + rng.random_range(-0.3..0.3)
                    })
                    .collect();
                let best = if a { 0.0 } else { 90.0 };
                let views: Vec<(f64, f64, f64)> = (0..24)
                    .map(|v| {
                        let t = 5.0 * v as f64;
                        (t, 0.0, (-((t - best) / 30.0).powi(2)).exp())
                    })
                    .collect();
                let raw = views.iter().map(|v| 0.5 + 0.4 * v.2).collect();
                TrainingScene {
                    category: i % 2,
                    reference,
                    views,
                    raw,
                }
            })
            .collect()
    }

    fn best_pose(scorer: &ViewScorer, s: &TrainingScene) -> f64 {
        let cands: Vec<(f64, f64)> = s.views.iter().map(|v| (v.0, v.1)).collect();
        let p = scorer.predict(&s.reference, &cands);
        let i = (0..p.len()).max_by(|&a, &b| p[a].total_cmp(&p[b])).unwrap();
        cands[i].0
    }

    #[test]
    fn both_scorers_transfer_the_good_rotation_to_unseen_scenes() {
        let train = scenes(40, 1);
        let test = scenes(10, 2);
        let knn_fit = KnnScorer::fit(&train, KnnParams::default());
        let mlp_fit = MlpScorer::fit(
            &train,
            MlpParams {
                epochs: 60,
                ..Default::default()
            },
        );
        let (knn, mlp) = (
            ViewScorer::Knn(knn_fit.clone()),
            ViewScorer::Mlp(mlp_fit.clone()),
        );
        let ensemble = ViewScorer::Ensemble(EnsembleScorer::fit(
            &train,
            knn_fit,
            Some(mlp_fit),
            MlpParams {
                epochs: 60,
                ..Default::default()
            },
            EnsembleParams { networks: 2 },
        ));
        for scorer in [&knn, &mlp, &ensemble] {
            for (i, s) in test.iter().enumerate() {
                let expected = if i % 2 == 0 { 0.0 } else { 90.0 };
                let got = best_pose(scorer, s);
                assert!(
                    (got - expected).abs() <= 15.0,
                    "{} scene {i}: {got}",
                    scorer.kind()
                );
            }
        }
        let json = serde_json::to_string(&mlp).unwrap();
        let back: ViewScorer = serde_json::from_str(&json).unwrap();
        assert_eq!(
            back.predict(&test[0].reference, &[(0.0, 0.0)]),
            mlp.predict(&test[0].reference, &[(0.0, 0.0)])
        );
    }

    #[test]
    fn knn_scorers_store_their_references_packed_and_read_the_old_nested_form() {
        let knn = ViewScorer::Knn(KnnScorer::fit(&scenes(12, 3), KnnParams::default()));
        let json = serde_json::to_value(&knn).unwrap();
        assert!(json["references"]["f32_le_base64"].is_string(), "{json}");
        let back: ViewScorer = serde_json::from_value(json.clone()).unwrap();
        assert_eq!(back, knn, "bit-exact round trip");

        let ViewScorer::Knn(k) = &knn else {
            unreachable!()
        };
        let mut nested = json.clone();
        nested["references"] = serde_json::to_value(&k.references).unwrap();
        assert_eq!(serde_json::from_value::<ViewScorer>(nested).unwrap(), knn);

        let mut short = json;
        short["references"]["rows"] = serde_json::json!(13);
        assert!(serde_json::from_value::<ViewScorer>(short).is_err());
    }

    #[test]
    fn standardised_predictions_have_zero_mean_and_unit_spread() {
        let z = standardised(vec![1.0, 2.0, 3.0, 6.0]);
        assert!(z.iter().sum::<f64>().abs() < 1e-12);
        let var = z.iter().map(|v| v * v).sum::<f64>() / 4.0;
        assert!((var - 1.0).abs() < 1e-12);
        assert!(z[3] > z[2] && z[2] > z[1] && z[1] > z[0], "order kept");
        assert_eq!(standardised(vec![0.7; 3]), vec![0.0; 3], "equal values");
        assert_eq!(standardised(vec![0.7]), vec![0.0], "a lone candidate");
        assert!(standardised(Vec::new()).is_empty());
    }

    #[test]
    fn angles_between_poses() {
        assert!((angle_between((0.0, 0.0), (90.0, 0.0)) - 90.0).abs() < 1e-9);
        assert!(
            (angle_between((10.0, 90.0), (200.0, 90.0))).abs() < 1e-6,
            "the pole is one pose"
        );
        assert!((angle_between((350.0, 0.0), (10.0, 0.0)) - 20.0).abs() < 1e-9);
    }
}
