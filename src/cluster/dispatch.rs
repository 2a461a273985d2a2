//! One entry point for every clustering of a feature matrix: [`Algorithm`] says which, and
//! [`cluster`] runs it. The service and the evaluation harness both go through here, so a
//! request over HTTP, over gRPC or from `ursa eval` runs exactly the same code.

use ndarray::{Array1, Array2, ArrayView2};

use super::ClusterError;
use super::agglomerative::{AgglomerativeParams, Linkage};
use super::gdl::GdlParams;
use super::jule::{JuleOutcome, JuleParams};
use super::kmeans::KMeansParams;
use super::weights::{WeightKind, feature_weights, standardize, weighted_feature_map};
use crate::work::{Cost, Stop};

/// A fully specified clustering algorithm with its parameters.
#[derive(Debug, Clone, PartialEq)]
pub enum Algorithm {
    /// K-means on the features, z-scored first when `standardize` is set.
    KMeans {
        params: KMeansParams,
        standardize: bool,
    },
    /// Weighted K-means (eq. 2.7): weights of `kind` on the raw data, then z-score and the
    /// feature map of eq. 2.15 with `exponent`.
    WeightedKMeans {
        params: KMeansParams,
        kind: WeightKind,
        exponent: f64,
    },
    /// Agglomerative clustering into `k` clusters.
    Agglomerative {
        k: usize,
        linkage: Linkage,
        standardize: bool,
    },
    /// Graph degree linkage on the neighbour graph of the rows (JULE's merging rule).
    Gdl(GdlParams),
    /// JULE: the merging rule with an MLP's embedding learned between merges.
    Jule(JuleParams),
}

impl Algorithm {
    /// The name used in requests and stored runs.
    pub fn name(&self) -> &'static str {
        match self {
            Algorithm::KMeans { .. } => "kmeans",
            Algorithm::WeightedKMeans {
                kind: WeightKind::GapRatio,
                ..
            } => "gr-kmeans",
            Algorithm::WeightedKMeans {
                kind: WeightKind::CoefficientOfVariation,
                ..
            } => "cv-kmeans",
            Algorithm::Agglomerative { .. } => "agglomerative",
            Algorithm::Gdl(_) => "gdl",
            Algorithm::Jule(_) => "jule",
        }
    }

    /// Peak memory and least arithmetic of clustering `n` rows of `d` features, including
    /// the standardised or mapped copy of the data some algorithms make.
    pub fn cost(&self, n: usize, d: usize) -> Cost {
        let copy = Cost::values(n as f64 * d as f64, 8);
        match self {
            Algorithm::KMeans {
                params,
                standardize,
            } => {
                let c = params.cost(n, d);
                if *standardize { c.plus(copy) } else { c }
            }
            Algorithm::WeightedKMeans { params, .. } => params.cost(n, d).plus(copy),
            Algorithm::Agglomerative { standardize, .. } => {
                let c = AgglomerativeParams::cost(n, d);
                if *standardize { c.plus(copy) } else { c }
            }
            Algorithm::Gdl(p) => GdlParams::cost(n, d, p.neighbours),
            Algorithm::Jule(p) => p.cost(n, d),
        }
    }

    pub fn k(&self) -> usize {
        match self {
            Algorithm::KMeans { params, .. } | Algorithm::WeightedKMeans { params, .. } => params.k,
            Algorithm::Agglomerative { k, .. } => *k,
            Algorithm::Gdl(p) => p.k,
            Algorithm::Jule(p) => p.k,
        }
    }
}

/// What a clustering produced. Fields that an algorithm does not produce are `None`.
#[derive(Debug, Clone)]
pub struct Outcome {
    pub labels: Vec<usize>,
    /// Feature weights (weighted K-means only), summing to one.
    pub weights: Option<Array1<f64>>,
    /// Cluster centres in the space the algorithm worked in (K-means family).
    pub centroids: Option<Array2<f64>>,
    /// Sum of squared distances to the centres in that space (K-means family).
    pub inertia: Option<f64>,
    /// Lloyd iterations of the kept restart (K-means family).
    pub n_iter: Option<usize>,
    /// How the merging went (gdl and jule).
    pub merging: Option<MergeReport>,
    /// JULE's learned embedding and network.
    pub learned: Option<Box<JuleOutcome>>,
}

/// What the graph merging of a gdl or jule run did besides its labels.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MergeReport {
    /// Clusters after the 1-NN initialisation.
    pub initial_clusters: usize,
    /// Merges made by nearest centroids because no clusters were linked any more.
    pub fallback_merges: usize,
    /// JULE's periods (empty for gdl).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub periods: Vec<super::jule::PeriodReport>,
}

impl MergeReport {
    pub fn of_jule(out: &JuleOutcome) -> MergeReport {
        MergeReport {
            initial_clusters: out.initial_clusters,
            fallback_merges: out.fallback_merges,
            periods: out.history.clone(),
        }
    }
}

impl Outcome {
    /// The outcome of a JULE run.
    pub fn of_jule(out: JuleOutcome) -> Outcome {
        Outcome {
            labels: out.labels.clone(),
            weights: None,
            centroids: None,
            inertia: None,
            n_iter: None,
            merging: Some(MergeReport::of_jule(&out)),
            learned: Some(Box::new(out)),
        }
    }
}

/// The largest exponent of the feature weights: beyond it `w^p` over- or underflows for
/// ordinary weights.
pub const MAX_EXPONENT: f64 = 100.0;

/// The exponent of weighted K-means: finite, in (0, [`MAX_EXPONENT`]]. The one rule, which
/// requests are checked against before any work.
pub fn check_exponent(exponent: f64) -> Result<(), ClusterError> {
    if exponent.is_finite() && exponent > 0.0 && exponent <= MAX_EXPONENT {
        Ok(())
    } else {
        Err(ClusterError::param("exponent", "in (0, 100]", exponent))
    }
}

/// Runs `algorithm` on the rows of `data`.
pub fn cluster(algorithm: &Algorithm, data: ArrayView2<f64>) -> Result<Outcome, ClusterError> {
    cluster_until(algorithm, data, &Stop::never())
}

/// [`cluster`], stopping with [`ClusterError::Interrupted`] once `stop` is set.
pub fn cluster_until(
    algorithm: &Algorithm,
    data: ArrayView2<f64>,
    stop: &Stop,
) -> Result<Outcome, ClusterError> {
    super::check_data(data, algorithm.k())?;
    match algorithm {
        Algorithm::KMeans {
            params,
            standardize: z,
        } => {
            let fitted = if *z {
                params.fit_until(standardize(data).view(), stop)?
            } else {
                params.fit_until(data, stop)?
            };
            Ok(kmeans_outcome(fitted, None))
        }
        Algorithm::WeightedKMeans {
            params,
            kind,
            exponent,
        } => {
            check_exponent(*exponent)?;
            let weights = feature_weights(data, *kind);
            let mapped = weighted_feature_map(data, &weights, *exponent);
            Ok(kmeans_outcome(
                params.fit_until(mapped.view(), stop)?,
                Some(weights),
            ))
        }
        Algorithm::Agglomerative {
            k,
            linkage,
            standardize: z,
        } => {
            let params = AgglomerativeParams {
                k: *k,
                linkage: *linkage,
            };
            let labels = if *z {
                params.fit_until(standardize(data).view(), stop)?
            } else {
                params.fit_until(data, stop)?
            };
            Ok(Outcome {
                labels,
                weights: None,
                centroids: None,
                inertia: None,
                n_iter: None,
                merging: None,
                learned: None,
            })
        }
        Algorithm::Gdl(p) => {
            let out = p.fit_until(data, stop)?;
            Ok(Outcome {
                labels: out.labels,
                weights: None,
                centroids: None,
                inertia: None,
                n_iter: None,
                merging: Some(MergeReport {
                    initial_clusters: out.initial_clusters,
                    fallback_merges: out.fallback_merges,
                    periods: Vec::new(),
                }),
                learned: None,
            })
        }
        Algorithm::Jule(p) => Ok(Outcome::of_jule(p.fit_until(data, stop)?)),
    }
}

fn kmeans_outcome(fitted: super::kmeans::KMeans, weights: Option<Array1<f64>>) -> Outcome {
    Outcome {
        labels: fitted.labels,
        weights,
        centroids: Some(fitted.centroids),
        inertia: Some(fitted.inertia),
        n_iter: Some(fitted.n_iter),
        merging: None,
        learned: None,
    }
}
