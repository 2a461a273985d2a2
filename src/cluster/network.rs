//! The small fully connected networks of deep clustering (JULE's `d-160-160` MLP and MVnet's
//! parts), on candle: the forward pass is written here, gradients come from candle's
//! autodiff and the optimiser is candle-nn's [`Optimizer`] trait.
//!
//! Weights and the optimiser's state can be taken out as plain vectors ([`Snapshot`]) and put
//! back, so a job checkpoints them after each period and a restarted server resumes.

use candle_core::{DType, Device, Tensor, Var, backprop::GradStore};
use candle_nn::Optimizer;
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use super::ClusterError;

impl From<candle_core::Error> for ClusterError {
    fn from(e: candle_core::Error) -> Self {
        ClusterError::Training(e.to_string())
    }
}

/// One dense layer, `y = x w + b`, `w` of shape (inputs, outputs).
#[derive(Debug, Clone)]
struct Dense {
    w: Var,
    b: Var,
}

/// A multi-layer perceptron: dense layers with a ReLU between them and none after the last.
#[derive(Debug, Clone)]
pub struct Mlp {
    dims: Vec<usize>,
    layers: Vec<Dense>,
}

impl Mlp {
    /// Xavier (Glorot) normal initialisation, as the thesis describes it: weights drawn from
    /// N(0, 2 / (fan_in + fan_out)), biases zero. Seeded, so a run is reproducible. (The
    /// normal form is the thesis' text; Glorot and Bengio's paper and Keras' default draw
    /// the same variance uniformly. Measured both ways, neither JULE nor MVnet gained from
    /// the uniform form beyond a seed's spread: README.)
    pub fn xavier(dims: &[usize], seed: u64) -> Result<Mlp, ClusterError> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut layers = Vec::with_capacity(dims.len().saturating_sub(1));
        for pair in dims.windows(2) {
            let (fan_in, fan_out) = (pair[0], pair[1]);
            let std = (2.0 / (fan_in + fan_out) as f64).sqrt();
            let normal =
                Normal::new(0.0, std).map_err(|e| ClusterError::Training(e.to_string()))?;
            let w: Vec<f32> = (0..fan_in * fan_out)
                .map(|_| normal.sample(&mut rng) as f32)
                .collect();
            layers.push(Dense {
                w: Var::from_vec(w, (fan_in, fan_out), &Device::Cpu)?,
                b: Var::zeros(fan_out, DType::F32, &Device::Cpu)?,
            });
        }
        Ok(Mlp {
            dims: dims.to_vec(),
            layers,
        })
    }

    pub fn dims(&self) -> &[usize] {
        &self.dims
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor, ClusterError> {
        let mut h = x.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            h = h
                .matmul(layer.w.as_tensor())?
                .broadcast_add(layer.b.as_tensor())?;
            if i + 1 < self.layers.len() {
                h = h.relu()?;
            }
        }
        Ok(h)
    }

    /// The trainable tensors, in a fixed order (the order of a [`Snapshot`]).
    pub fn vars(&self) -> Vec<Var> {
        self.layers
            .iter()
            .flat_map(|l| [l.w.clone(), l.b.clone()])
            .collect()
    }
}

/// What JULE trains: one MLP over one view's rows, or MVnet (thesis Figure 4.6: an MLP per
/// view, their L2-normalised outputs side by side, an output MLP over them).
#[derive(Debug, Clone)]
pub struct Net {
    views: Vec<Mlp>,
    out: Option<Mlp>,
}

impl Net {
    pub fn single(mlp: Mlp) -> Net {
        Net {
            views: vec![mlp],
            out: None,
        }
    }

    pub fn mvnet(views: Vec<Mlp>, out: Mlp) -> Net {
        Net {
            views,
            out: Some(out),
        }
    }

    /// The (unnormalised) output for the rows `rows` of each view's inputs, or all rows.
    pub fn forward(
        &self,
        inputs: &[Tensor],
        rows: Option<&Tensor>,
    ) -> Result<Tensor, ClusterError> {
        let mut parts = Vec::with_capacity(self.views.len());
        for (mlp, x) in self.views.iter().zip(inputs) {
            let x = match rows {
                Some(r) => x.index_select(r, 0)?,
                None => x.clone(),
            };
            parts.push(mlp.forward(&x)?);
        }
        match &self.out {
            None => parts
                .pop()
                .ok_or_else(|| ClusterError::Training("a network without layers".into())),
            Some(out) => {
                // Each view's output on the unit sphere, scaled as JULE's inputs are (a mean
                // square of one per value), then side by side.
                let mut scaled = Vec::with_capacity(parts.len());
                for z in &parts {
                    let width = z.dims2()?.1 as f64;
                    scaled.push((normalize_rows(z)? * width.sqrt())?);
                }
                out.forward(&Tensor::cat(&scaled, 1)?)
            }
        }
    }

    /// Every trainable tensor: the views' MLPs in order, then the output MLP's.
    pub fn vars(&self) -> Vec<Var> {
        self.views
            .iter()
            .chain(&self.out)
            .flat_map(Mlp::vars)
            .collect()
    }

    /// The layer widths of each MLP, in the order of [`Net::vars`].
    pub fn dims(&self) -> Vec<Vec<usize>> {
        self.views
            .iter()
            .chain(&self.out)
            .map(|m| m.dims().to_vec())
            .collect()
    }
}

/// Rows of the unit sphere: `z / |z|` (JULE.torch's `nn.Normalize(2)` after the network).
pub fn normalize_rows(z: &Tensor) -> Result<Tensor, ClusterError> {
    let norm = (z.sqr()?.sum_keepdim(1)? + 1e-12)?.sqrt()?;
    Ok(z.broadcast_div(&norm)?)
}

/// The values of some tensors (weights, or an optimiser's velocities) as plain vectors, base64
/// in JSON so that a checkpoint of a 1280-160-160 network stays about 1 MB.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Snapshot {
    pub tensors: Vec<SavedTensor>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SavedTensor {
    pub shape: Vec<usize>,
    #[serde(with = "f32_base64")]
    pub values: Vec<f32>,
}

impl Snapshot {
    pub fn of(vars: &[Var]) -> Result<Snapshot, ClusterError> {
        let tensors = vars
            .iter()
            .map(|v| {
                Ok(SavedTensor {
                    shape: v.dims().to_vec(),
                    values: v.as_tensor().flatten_all()?.to_vec1::<f32>()?,
                })
            })
            .collect::<Result<_, ClusterError>>()?;
        Ok(Snapshot { tensors })
    }

    /// Writes the values back into `vars`, which must have the same shapes.
    pub fn restore(&self, vars: &[Var]) -> Result<(), ClusterError> {
        if vars.len() != self.tensors.len() {
            return Err(ClusterError::Training(format!(
                "snapshot of {} tensors for {} variables",
                self.tensors.len(),
                vars.len()
            )));
        }
        for (var, saved) in vars.iter().zip(&self.tensors) {
            if var.dims() != saved.shape.as_slice() {
                return Err(ClusterError::Training(format!(
                    "snapshot shape {:?} for a variable of shape {:?}",
                    saved.shape,
                    var.dims()
                )));
            }
            var.set(&Tensor::from_slice(
                &saved.values,
                saved.shape.as_slice(),
                &Device::Cpu,
            )?)?;
        }
        Ok(())
    }
}

mod f32_base64 {
    use base64::Engine;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(values: &[f32], s: S) -> Result<S::Ok, S::Error> {
        let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        s.serialize_str(&base64::engine::general_purpose::STANDARD.encode(bytes))
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f32>, D::Error> {
        let text = String::deserialize(d)?;
        let bytes = base64::engine::general_purpose::STANDARD
            .decode(text)
            .map_err(serde::de::Error::custom)?;
        if bytes.len() % 4 != 0 {
            return Err(serde::de::Error::custom("not a whole number of f32"));
        }
        Ok(bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }
}

/// Stochastic gradient descent with momentum and weight decay, undamped as PyTorch's `SGD`:
/// `v = mu v + g + lambda w`, `w -= lr v`. (torch7's `optim.sgd`, which JULE.torch used,
/// damps the gradient by `1 - mu`, a tenth of the step at `mu` = 0.9: on UMist that training
/// was too weak for the learned space to beat the merging rule alone; see the README.)
/// candle-nn's own `SGD` has no momentum, so this implements candle-nn's [`Optimizer`] trait
/// over candle tensors.
#[derive(Debug)]
pub struct MomentumSgd {
    vars: Vec<Var>,
    velocity: Vec<Var>,
    config: SgdConfig,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SgdConfig {
    pub learning_rate: f64,
    pub momentum: f64,
    pub weight_decay: f64,
}

impl Optimizer for MomentumSgd {
    type Config = SgdConfig;

    fn new(vars: Vec<Var>, config: SgdConfig) -> candle_core::Result<Self> {
        let velocity = vars
            .iter()
            .map(|v| Var::zeros(v.shape(), v.dtype(), v.device()))
            .collect::<candle_core::Result<_>>()?;
        Ok(MomentumSgd {
            vars,
            velocity,
            config,
        })
    }

    fn step(&mut self, grads: &GradStore) -> candle_core::Result<()> {
        let SgdConfig {
            learning_rate,
            momentum,
            weight_decay,
        } = self.config;
        // One pass over plain slices per tensor, instead of seven candle ops that each make
        // a full pass and an allocation (the README gives the measured difference).
        let (mu, wd, lr) = (momentum as f32, weight_decay as f32, learning_rate as f32);
        for (var, velocity) in self.vars.iter().zip(&self.velocity) {
            let Some(g) = grads.get(var) else { continue };
            let g = g.flatten_all()?.to_vec1::<f32>()?;
            let mut w = var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
            let mut v = velocity.as_tensor().flatten_all()?.to_vec1::<f32>()?;
            for ((w, v), g) in w.iter_mut().zip(v.iter_mut()).zip(&g) {
                *v = mu * *v + g + wd * *w;
                *w -= lr * *v;
            }
            let shape = var.shape().clone();
            var.set(&Tensor::from_vec(w, shape.clone(), var.device())?)?;
            velocity.set(&Tensor::from_vec(v, shape, var.device())?)?;
        }
        Ok(())
    }

    fn learning_rate(&self) -> f64 {
        self.config.learning_rate
    }

    fn set_learning_rate(&mut self, lr: f64) {
        self.config.learning_rate = lr;
    }
}

impl MomentumSgd {
    pub fn velocity(&self) -> &[Var] {
        &self.velocity
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn snapshots_round_trip_through_json() {
        let mlp = Mlp::xavier(&[5, 4, 3], 7).unwrap();
        let snap = Snapshot::of(&mlp.vars()).unwrap();
        let text = serde_json::to_string(&snap).unwrap();
        let back: Snapshot = serde_json::from_str(&text).unwrap();
        assert_eq!(back, snap);
        let other = Mlp::xavier(&[5, 4, 3], 8).unwrap();
        assert_ne!(Snapshot::of(&other.vars()).unwrap(), snap);
        back.restore(&other.vars()).unwrap();
        assert_eq!(Snapshot::of(&other.vars()).unwrap(), snap);
        let wrong = Mlp::xavier(&[5, 2, 3], 8).unwrap();
        assert!(back.restore(&wrong.vars()).is_err());
    }

    #[test]
    fn xavier_weights_have_the_glorot_variance() {
        let mlp = Mlp::xavier(&[400, 200], 1).unwrap();
        let w = Snapshot::of(&mlp.vars()).unwrap().tensors[0].values.clone();
        let var = w.iter().map(|v| (*v as f64).powi(2)).sum::<f64>() / w.len() as f64;
        let expected = 2.0 / 600.0;
        assert!((var / expected - 1.0).abs() < 0.05, "{var} vs {expected}");
    }

    /// The gradient candle computes through the network matches finite differences.
    #[test]
    fn gradients_match_finite_differences() {
        let mlp = Mlp::xavier(&[3, 4, 2], 3).unwrap();
        let x = Tensor::from_vec(
            vec![0.5f32, -1.0, 2.0, 1.5, 0.25, -0.75],
            (2, 3),
            &Device::Cpu,
        )
        .unwrap();
        let loss = |m: &Mlp| -> f64 {
            let z = normalize_rows(&m.forward(&x).unwrap()).unwrap();
            z.sum_all().unwrap().to_scalar::<f32>().unwrap() as f64
        };
        let z = normalize_rows(&mlp.forward(&x).unwrap()).unwrap();
        let grads = z.sum_all().unwrap().backward().unwrap();
        let w = &mlp.vars()[0];
        let g = grads.get(w).unwrap().flatten_all().unwrap();
        let g = g.to_vec1::<f32>().unwrap();
        let base = Snapshot::of(&mlp.vars()).unwrap();
        let h = 1e-2f32;
        for i in [0usize, 5, 11] {
            let mut plus = base.clone();
            plus.tensors[0].values[i] += h;
            plus.restore(&mlp.vars()).unwrap();
            let up = loss(&mlp);
            let mut minus = base.clone();
            minus.tensors[0].values[i] -= h;
            minus.restore(&mlp.vars()).unwrap();
            let down = loss(&mlp);
            let numeric = (up - down) / (2.0 * h as f64);
            assert!(
                (numeric - g[i] as f64).abs() < 2e-3,
                "weight {i}: numeric {numeric}, autodiff {}",
                g[i]
            );
        }
    }

    #[test]
    fn momentum_sgd_descends_a_quadratic() {
        let w = Var::from_vec(vec![3.0f32, -2.0], 2, &Device::Cpu).unwrap();
        let mut opt = MomentumSgd::new(
            vec![w.clone()],
            SgdConfig {
                learning_rate: 0.1,
                momentum: 0.9,
                weight_decay: 0.0,
            },
        )
        .unwrap();
        for _ in 0..300 {
            let loss = w.as_tensor().sqr().unwrap().sum_all().unwrap();
            opt.backward_step(&loss).unwrap();
        }
        let v = w.as_tensor().to_vec1::<f32>().unwrap();
        assert!(v.iter().all(|x| x.abs() < 1e-3), "{v:?}");
    }
}
