//! Evaluation protocols of the thesis, as pure functions over in-memory data.
//!
//! [`table_2_2`] is the protocol of thesis Table 2.2: for each of K-means, GR, GR^2, CV and
//! CV^2 K-means, the mean purity and NMI over many seeds of scikit-learn-default K-means
//! (k-means++, `n_init = 10`) on z-scored data, weights computed on the raw data.

use ndarray::ArrayView2;
use rayon::prelude::*;

use crate::cluster::ClusterError;
use crate::cluster::dispatch::{Algorithm, cluster};
use crate::cluster::ensemble::one_picture_per_object;
use crate::cluster::kmeans::KMeansParams;
use crate::cluster::weights::WeightKind;
use crate::metrics;

/// One row of Table 2.2: a method and its mean scores.
#[derive(Debug, Clone, serde::Serialize)]
pub struct MethodScore {
    pub method: &'static str,
    pub purity: f64,
    pub nmi: f64,
}

/// The five methods of Table 2.2 for `k` clusters and a seed.
pub fn table_2_2_methods(k: usize, seed: u64) -> Vec<(&'static str, Algorithm)> {
    let params = KMeansParams {
        seed,
        ..KMeansParams::new(k)
    };
    let weighted = |kind, exponent| Algorithm::WeightedKMeans {
        params: params.clone(),
        kind,
        exponent,
    };
    vec![
        (
            "K-means",
            Algorithm::KMeans {
                params: params.clone(),
                standardize: true,
            },
        ),
        ("GR K-means", weighted(WeightKind::GapRatio, 1.0)),
        ("GR^2 K-means", weighted(WeightKind::GapRatio, 2.0)),
        (
            "CV K-means",
            weighted(WeightKind::CoefficientOfVariation, 1.0),
        ),
        (
            "CV^2 K-means",
            weighted(WeightKind::CoefficientOfVariation, 2.0),
        ),
    ]
}

/// Mean purity and NMI of each method over `seeds` seeds (0..seeds), seeds run in parallel.
pub fn table_2_2(
    data: ArrayView2<f64>,
    labels: &[usize],
    k: usize,
    seeds: u64,
) -> Result<Vec<MethodScore>, ClusterError> {
    let per_seed: Vec<Vec<(f64, f64)>> = (0..seeds)
        .into_par_iter()
        .map(|seed| {
            table_2_2_methods(k, seed)
                .iter()
                .map(|(_, algo)| {
                    let out = cluster(algo, data)?;
                    Ok((
                        metrics::purity(labels, &out.labels),
                        metrics::nmi(labels, &out.labels),
                    ))
                })
                .collect::<Result<Vec<_>, ClusterError>>()
        })
        .collect::<Result<_, _>>()?;
    let n = seeds.max(1) as f64;
    Ok(table_2_2_methods(k, 0)
        .iter()
        .enumerate()
        .map(|(m, (method, _))| MethodScore {
            method,
            purity: per_seed.iter().map(|s| s[m].0).sum::<f64>() / n,
            nmi: per_seed.iter().map(|s| s[m].1).sum::<f64>() / n,
        })
        .collect())
}

/// Published figures for one method of Table 2.2: (purity, NMI) in the thesis (1000 runs) and
/// with scikit-learn's K-means over 200 seeds (from `shared/datasets/README.md`). These are
/// references to compare with, never used to compute anything.
pub struct Reference {
    pub thesis: (f64, f64),
    pub sklearn: (f64, f64),
}

/// The reference rows for `"iris"` or `"wine"`, in the order of [`table_2_2_methods`].
pub fn table_2_2_reference(dataset: &str) -> Vec<Reference> {
    let r = |thesis, sklearn| Reference { thesis, sklearn };
    match dataset {
        "iris" => vec![
            r((0.83, 0.65), (0.831, 0.657)),
            r((0.88, 0.72), (0.900, 0.777)),
            r((0.96, 0.86), (0.960, 0.864)),
            r((0.96, 0.85), (0.959, 0.861)),
            r((0.96, 0.87), (0.960, 0.864)),
        ],
        "wine" => vec![
            r((0.97, 0.88), (0.966, 0.876)),
            r((0.95, 0.84), (0.927, 0.762)),
            r((0.86, 0.63), (0.900, 0.712)),
            r((0.93, 0.79), (0.930, 0.786)),
            r((0.87, 0.67), (0.927, 0.767)),
        ],
        _ => Vec::new(),
    }
}

/// Thesis Table 5.2 protocol: a sorting problem takes one random picture of every object;
/// `problems` such problems are clustered into `k` groups and the mean NMI and purity
/// returned. `objects[i]` is the physical object of picture `i` and `labels[i]` its class.
/// Problem `p` draws its pictures from seed `seed + p`, so runs are reproducible; problems
/// run in parallel.
pub fn sampled_problems(
    features: ArrayView2<f64>,
    labels: &[usize],
    objects: &[usize],
    problems: u64,
    seed: u64,
    algorithm: impl Fn(u64) -> Algorithm + Sync,
) -> Result<MeanScores, ClusterError> {
    let mut by_object: std::collections::BTreeMap<usize, Vec<usize>> = Default::default();
    for (i, &o) in objects.iter().enumerate() {
        by_object.entry(o).or_default().push(i);
    }
    let groups: Vec<Vec<usize>> = by_object.into_values().collect();
    let scores: Vec<(f64, f64)> = (0..problems)
        .into_par_iter()
        .map(|p| {
            let picked = one_picture_per_object(&groups, seed.wrapping_add(p));
            let x = features.select(ndarray::Axis(0), &picked);
            let truth: Vec<usize> = picked.iter().map(|&i| labels[i]).collect();
            let out = cluster(&algorithm(seed.wrapping_add(p)), x.view())?;
            Ok((
                metrics::nmi(&truth, &out.labels),
                metrics::purity(&truth, &out.labels),
            ))
        })
        .collect::<Result<_, ClusterError>>()?;
    let n = problems.max(1) as f64;
    Ok(MeanScores {
        nmi: scores.iter().map(|s| s.0).sum::<f64>() / n,
        purity: scores.iter().map(|s| s.1).sum::<f64>() / n,
        problems,
    })
}

/// Mean scores over sampled problems.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct MeanScores {
    pub nmi: f64,
    pub purity: f64,
    pub problems: u64,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cluster::agglomerative::Linkage;

    #[test]
    fn sampled_problems_take_one_picture_per_object() {
        // Two classes, two objects each, two pictures per object; the pictures of class 1 are
        // far from class 0, so every sampled problem is solved exactly.
        let x = ndarray::array![
            [0.0, 0.0],
            [0.1, 0.0],
            [0.0, 0.2],
            [0.2, 0.1],
            [9.0, 9.0],
            [9.1, 9.0],
            [9.0, 9.2],
            [9.2, 9.1]
        ];
        let labels = [0, 0, 0, 0, 1, 1, 1, 1];
        let objects = [0, 0, 1, 1, 2, 2, 3, 3];
        let ward = |_| Algorithm::Agglomerative {
            k: 2,
            linkage: Linkage::Ward,
            standardize: false,
        };
        let s = sampled_problems(x.view(), &labels, &objects, 20, 5, ward).unwrap();
        assert_eq!((s.nmi, s.purity, s.problems), (1.0, 1.0, 20));
    }
}
