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

mod ensemble;
mod knn;
mod mlp;

pub use ensemble::{EnsembleParams, EnsembleScorer};
pub use knn::{
    BANDWIDTH_CHOICES, KnnParams, KnnScorer, NEIGHBOUR_CHOICES, TEMPERATURE_CHOICES, ValidationRow,
};
pub(crate) use mlp::{ANGLE_INPUTS, encode_angles, scenes_per_batch};
pub use mlp::{Layer, MlpParams, MlpScorer};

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

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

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
