//! The ensemble scorer: the kNN and the mean of a few networks, standardised and averaged.

use serde::{Deserialize, Serialize};

use super::*;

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
