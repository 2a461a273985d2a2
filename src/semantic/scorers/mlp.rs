//! The SV-net (figure 6.5) with a frozen backbone: three layers, trained with Adam.

use ndarray::{Array1, Array2, Axis, s};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use super::*;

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
pub(crate) const ANGLE_INPUTS: usize = 4 * ANGLE_HARMONICS;

pub(crate) fn encode_angles(theta_deg: f64, phi_deg: f64, out: &mut [f32]) {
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
pub(crate) fn scenes_per_batch(batch: usize, pairs: usize, scenes: usize) -> usize {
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
        let Some((sse, [(gw1, gb1), (gw2, gb2), (gw3, gb3)])) =
            self.gradients(refs, scenes, batch, rng)
        else {
            return 0.0;
        };
        let p = self.params;
        adam[0].step(&mut self.w1, &gw1, &gb1, &p, t);
        adam[1].step(&mut self.w2, &gw2, &gb2, &p, t);
        adam[2].step(&mut self.w3, &gw3, &gb3, &p, t);
        sse
    }

    /// The batch's summed squared error and the gradients of its mean (the MSE) with
    /// respect to each layer's weights and bias, dropout drawn from `rng`; None for a batch
    /// without views. The backward pass is written by hand (see the module's doc); the
    /// finite-difference test below checks it.
    #[allow(clippy::type_complexity)]
    fn gradients(
        &self,
        refs: &Array2<f32>,
        scenes: &[TrainingScene],
        batch: &[usize],
        rng: &mut ChaCha8Rng,
    ) -> Option<(f64, [(Array2<f32>, Array1<f32>); 3])> {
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
            return None;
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
        Some((sse, [(gw1, gb1), (gw2, gb2), (gw3, gb3)]))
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

    /// The hand-written backward pass against central differences of the loss over a few
    /// weights of every layer (dropout off, so the loss is a function of the weights).
    #[test]
    fn gradients_match_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let dim = 6;
        let scenes: Vec<TrainingScene> = (0..4)
            .map(|i| TrainingScene {
                category: i % 2,
                reference: (0..dim).map(|_| rng.random_range(-1.0..1.0)).collect(),
                views: (0..5)
                    .map(|v| (v as f64 * 40.0, 10.0 * i as f64, rng.random_range(0.1..0.9)))
                    .collect(),
                raw: vec![0.5; 5],
            })
            .collect();
        let params = MlpParams {
            dropout: 0.0,
            ..MlpParams::default()
        };
        let refs = Array2::from_shape_fn((scenes.len(), dim), |(i, j)| scenes[i].reference[j]);
        let mut net = MlpScorer {
            params,
            mean: vec![0.0; dim],
            scale: vec![1.0; dim],
            w1: Layer::init(dim, params.hidden_features, &mut rng),
            w2: Layer::init(
                params.hidden_features + ANGLE_INPUTS,
                params.hidden_joint,
                &mut rng,
            ),
            w3: Layer::init(params.hidden_joint, 1, &mut rng),
            train_mse: f64::NAN,
        };
        let batch = [0, 1, 2, 3];
        let pairs: usize = scenes.iter().map(|s| s.views.len()).sum();
        let (_, grads) = net
            .gradients(&refs, &scenes, &batch, &mut rng)
            .expect("views");
        let loss = |net: &MlpScorer, rng: &mut ChaCha8Rng| {
            net.gradients(&refs, &scenes, &batch, rng).unwrap().0 / pairs as f64
        };
        fn layer(net: &mut MlpScorer, which: usize) -> &mut Layer {
            match which {
                0 => &mut net.w1,
                1 => &mut net.w2,
                _ => &mut net.w3,
            }
        }
        let eps = 1e-2f32;
        let mut checked = 0;
        for (which, (gw, _)) in grads.iter().enumerate() {
            for i in [0usize, 7, 13] {
                let k = i % layer(&mut net, which).weights.len();
                let analytic = gw.as_standard_layout().as_slice().unwrap()[k] as f64;
                layer(&mut net, which).weights[k] += eps;
                let up = loss(&net, &mut rng);
                layer(&mut net, which).weights[k] -= 2.0 * eps;
                let down = loss(&net, &mut rng);
                layer(&mut net, which).weights[k] += eps;
                let numeric = (up - down) / (2.0 * eps as f64);
                let scale = analytic.abs().max(numeric.abs()).max(1e-4);
                assert!(
                    (analytic - numeric).abs() / scale < 0.05,
                    "layer {which} weight {k}: analytic {analytic}, numeric {numeric}"
                );
                checked += 1;
            }
        }
        assert_eq!(checked, 9);
    }
}
