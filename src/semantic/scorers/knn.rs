//! The kNN scorer: neighbours by reference-view similarity, their scores read at the
//! candidate pose through a Gaussian kernel; the automatic choice of its parameters.

use ndarray::Array2;
use serde::{Deserialize, Serialize};

use super::*;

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
