//! Clustering requests: parameters with their defaults, checked against the dataset and turned
//! into a [`cluster::dispatch::Algorithm`](crate::cluster::dispatch::Algorithm).

use serde::{Deserialize, Serialize};

use super::UrsaError;
use crate::cluster::agglomerative::Linkage;
use crate::cluster::dispatch::Algorithm;
use crate::cluster::gdl;
use crate::cluster::jule::{JuleParams, Negatives};
use crate::cluster::kmeans::{KMeansParams, Precision};
use crate::cluster::mvnet::{DmvcParams, Variant};
use crate::cluster::weights::WeightKind;
use crate::model::{JuleResolved, ResolvedParams};

/// The body of `POST /v1/clusterings`.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ClusterRequest {
    /// A numeric dataset to cluster ...
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dataset_id: Option<String>,
    /// ... or an image set, through the features of `features.model`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image_set_id: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub features: Option<FeatureRequest>,
    pub algorithm: String,
    pub k: i64,
    #[serde(default)]
    pub params: ClusterParams,
}

/// Which network's features represent the pictures of an image set.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct FeatureRequest {
    /// A model of the registry (`GET /v1/models`) ...
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<String>,
    /// ... or several, for `mvec` (one view per model).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub models: Vec<String>,
}

impl FeatureRequest {
    pub fn single(model: &str) -> FeatureRequest {
        FeatureRequest {
            model: Some(model.to_string()),
            models: Vec::new(),
        }
    }

    /// The models named, `model` first.
    pub fn names(&self) -> Vec<&str> {
        self.model
            .iter()
            .chain(&self.models)
            .map(|m| m.trim())
            .filter(|m| !m.is_empty())
            .collect()
    }
}

/// What a clustering request clusters, once checked.
#[derive(Debug, Clone, PartialEq)]
pub enum Source<'a> {
    Dataset(&'a str),
    ImageSet { id: &'a str, models: Vec<&'a str> },
}

/// Optional parameters; which ones apply depends on the algorithm (see README).
#[derive(Debug, Clone, Default, Deserialize, Serialize, PartialEq, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ClusterParams {
    pub n_init: Option<u64>,
    pub max_iter: Option<u64>,
    pub tol: Option<f64>,
    pub seed: Option<u64>,
    pub exponent: Option<f64>,
    pub linkage: Option<String>,
    pub standardize: Option<bool>,
    /// "single" (default) or "double": precision of the K-means distance computations.
    pub precision: Option<String>,
    /// mvec: what the views are: "models" (default), "pictures" (of each object_id), "all".
    pub views: Option<String>,
    /// mvec over pictures: random draws of one picture per object (default 1000).
    pub draws: Option<u64>,
    /// gdl, jule: neighbours of each row in the graph (default 20, at most the rows less one).
    #[serde(default)]
    pub neighbours: Option<u64>,
    /// jule: the unfolding rate in (0, 1) (default 0.9; the thesis uses 0.2 on faces).
    #[serde(default)]
    pub eta: Option<f64>,
    /// jule: training epochs per period (default 20).
    #[serde(default)]
    pub epochs: Option<u64>,
    /// jule: mini-batch size (default 100).
    #[serde(default)]
    pub batch: Option<u64>,
    /// jule: SGD learning rate (default 0.01).
    #[serde(default)]
    pub learning_rate: Option<f64>,
    /// jule: weight of the positive pair in the triplet loss (default 1).
    #[serde(default)]
    pub gamma: Option<f64>,
    /// jule: the triplet loss' margin (default 0.2).
    #[serde(default)]
    pub margin: Option<f64>,
    /// jule: where negatives come from: "any" other cluster (default) or the "affine" ones.
    #[serde(default)]
    pub negatives: Option<String>,
    /// jule: `K_c`, the affine clusters of "affine" negatives (default 5).
    #[serde(default)]
    pub affine_clusters: Option<u64>,
    /// jule: retrain on the final clusters and re-derive them (default false).
    #[serde(default)]
    pub retrain: Option<bool>,
    /// dmvc: "mvnet" (default), "mvnet-fix" (no fine-tuning), "cc" (concatenate and
    /// cluster) or "views" (the merging rule over the JULE-trained views, no output MLP).
    #[serde(default)]
    pub variant: Option<String>,
}

/// The algorithm names accepted in requests.
pub const ALGORITHMS: [&str; 8] = [
    "kmeans",
    "gr-kmeans",
    "cv-kmeans",
    "agglomerative",
    "gdl",
    "jule",
    "mvec",
    "dmvc",
];

/// The algorithms that combine several models' features.
const MULTI_VIEW: [&str; 2] = ["mvec", "dmvc"];

/// The parameters of jule besides `neighbours` and `seed`.
const JULE_PARAMS: [&str; 9] = [
    "eta",
    "epochs",
    "batch",
    "learning_rate",
    "gamma",
    "margin",
    "negatives",
    "affine_clusters",
    "retrain",
];

fn positive(value: Option<u64>, default: usize, field: &str) -> Result<usize, UrsaError> {
    match value {
        None => Ok(default),
        Some(0) => Err(UrsaError::invalid(field, "must be at least 1")),
        Some(v) if v > 100_000 => Err(UrsaError::invalid(field, "must be at most 100000")),
        Some(v) => Ok(v as usize),
    }
}

/// Rejects parameters that the algorithm would silently ignore.
pub(super) fn reject_unused(
    params: &ClusterParams,
    algorithm: &str,
    allowed: &[&str],
) -> Result<(), UrsaError> {
    let given = [
        ("n_init", params.n_init.is_some()),
        ("max_iter", params.max_iter.is_some()),
        ("tol", params.tol.is_some()),
        ("seed", params.seed.is_some()),
        ("exponent", params.exponent.is_some()),
        ("linkage", params.linkage.is_some()),
        ("standardize", params.standardize.is_some()),
        ("precision", params.precision.is_some()),
        ("views", params.views.is_some()),
        ("draws", params.draws.is_some()),
        ("neighbours", params.neighbours.is_some()),
        ("eta", params.eta.is_some()),
        ("epochs", params.epochs.is_some()),
        ("batch", params.batch.is_some()),
        ("learning_rate", params.learning_rate.is_some()),
        ("gamma", params.gamma.is_some()),
        ("margin", params.margin.is_some()),
        ("negatives", params.negatives.is_some()),
        ("affine_clusters", params.affine_clusters.is_some()),
        ("retrain", params.retrain.is_some()),
        ("variant", params.variant.is_some()),
    ];
    match given
        .iter()
        .find(|(name, set)| *set && !allowed.contains(name))
    {
        Some((name, _)) => Err(UrsaError::invalid(
            format!("params.{name}"),
            format!("is not a parameter of {algorithm}"),
        )),
        None => Ok(()),
    }
}

/// The graph's neighbours: the default shrinks to fit a small dataset, a given number must
/// be below the number of items.
fn graph_neighbours(given: Option<u64>, n_items: usize) -> Result<usize, UrsaError> {
    match given {
        None => Ok(gdl::DEFAULT_NEIGHBOURS
            .min(n_items.saturating_sub(1))
            .max(1)),
        Some(v) if v == 0 || v as usize >= n_items => Err(UrsaError::invalid(
            "params.neighbours",
            format!(
                "must be 1 to {} (the items less one)",
                n_items.saturating_sub(1)
            ),
        )),
        Some(v) => Ok(v as usize),
    }
}

/// JULE's parameters with their defaults, checked ([`JuleParams::check`] owns the ranges).
fn jule_params(p: &ClusterParams, k: usize, n_items: usize) -> Result<JuleParams, UrsaError> {
    let d = JuleParams::defaults(k, p.seed.unwrap_or_else(super::fresh_seed));
    let count =
        |v: Option<u64>, default: usize| v.map_or(default, |v| v.min(u32::MAX as u64) as usize);
    let negatives = match p.negatives.as_deref() {
        None => d.negatives,
        Some(name) => Negatives::parse(name).ok_or_else(|| {
            UrsaError::invalid(
                "params.negatives",
                format!(
                    "unknown scheme '{name}', expected {}",
                    Negatives::NAMES.join(" or ")
                ),
            )
        })?,
    };
    let params = JuleParams {
        k,
        neighbours: graph_neighbours(p.neighbours, n_items)?,
        eta: p.eta.unwrap_or(d.eta),
        epochs: count(p.epochs, d.epochs),
        batch: count(p.batch, d.batch),
        learning_rate: p.learning_rate.unwrap_or(d.learning_rate),
        gamma: p.gamma.unwrap_or(d.gamma),
        margin: p.margin.unwrap_or(d.margin),
        negatives,
        affine_clusters: count(p.affine_clusters, d.affine_clusters),
        retrain: p.retrain.unwrap_or(d.retrain),
        seed: d.seed,
    };
    params.check(n_items)?;
    Ok(params)
}

/// The dmvc variant a request names (`mvnet` when it names none); an unknown name is
/// refused naming `field`. Clusterings, sorting sessions and evaluations all ask here.
pub fn dmvc_variant(name: Option<&str>, field: &str) -> Result<Variant, UrsaError> {
    match name {
        None => Ok(Variant::MvNet),
        Some(name) => Variant::parse(name).ok_or_else(|| {
            UrsaError::invalid(
                field,
                format!(
                    "unknown variant '{name}', expected {}",
                    Variant::NAMES.join(", ")
                ),
            )
        }),
    }
}

impl ClusterRequest {
    /// The parameters of a `dmvc` clustering of `n_items` pictures over `models`, and what
    /// to persist.
    pub fn resolve_dmvc(
        &self,
        n_items: usize,
        models: &[String],
    ) -> Result<(DmvcParams, ResolvedParams), UrsaError> {
        self.check_shape()?;
        if models.len() < 2 {
            return Err(UrsaError::invalid(
                "features.models",
                "dmvc needs two models or more (one view per model); jule clusters one",
            ));
        }
        let k = self.k as usize;
        if k > n_items {
            return Err(UrsaError::invalid(
                "k",
                format!("must be at most the number of pictures ({n_items}), got {k}"),
            ));
        }
        let p = &self.params;
        let mut allowed = vec!["neighbours", "seed", "variant"];
        allowed.extend(JULE_PARAMS);
        reject_unused(p, "dmvc", &allowed)?;
        let variant = dmvc_variant(p.variant.as_deref(), "params.variant")?;
        let jule = jule_params(p, k, n_items)?;
        let resolved = ResolvedParams {
            neighbours: Some(jule.neighbours),
            seed: Some(jule.seed),
            models: models.to_vec(),
            jule: Some(JuleResolved {
                variant: Some(variant.name().to_string()),
                ..JuleResolved::of(&jule)
            }),
            ..Default::default()
        };
        Ok((DmvcParams { jule, variant }, resolved))
    }

    /// Checks everything that does not need the dataset.
    pub fn check_shape(&self) -> Result<(), UrsaError> {
        self.source()?;
        if !ALGORITHMS.contains(&self.algorithm.as_str()) {
            return Err(UrsaError::invalid(
                "algorithm",
                format!(
                    "unknown algorithm '{}', expected one of {}",
                    self.algorithm,
                    ALGORITHMS.join(", ")
                ),
            ));
        }
        if self.k < 1 {
            return Err(UrsaError::invalid(
                "k",
                format!("must be at least 1, got {}", self.k),
            ));
        }
        Ok(())
    }

    /// What to cluster: exactly one of `dataset_id` and `image_set_id`, the latter with
    /// `features.model`.
    pub fn source(&self) -> Result<Source<'_>, UrsaError> {
        fn given(v: &Option<String>) -> Option<&str> {
            v.as_deref().filter(|s| !s.trim().is_empty())
        }
        match (given(&self.dataset_id), given(&self.image_set_id)) {
            (Some(_), Some(_)) => Err(UrsaError::invalid(
                "image_set_id",
                "give either dataset_id or image_set_id, not both",
            )),
            (None, None) => Err(UrsaError::invalid(
                "dataset_id",
                "dataset_id or image_set_id is required",
            )),
            (Some(id), None) => match self.features {
                Some(_) => Err(UrsaError::invalid(
                    "features",
                    "applies to image sets only; a dataset already holds features",
                )),
                None => Ok(Source::Dataset(id)),
            },
            (None, Some(id)) => match self.features.as_ref().map(FeatureRequest::names) {
                Some(models)
                    if models.len() > 1 && !MULTI_VIEW.contains(&self.algorithm.as_str()) =>
                {
                    Err(UrsaError::invalid(
                        "features.models",
                        "only mvec and dmvc combine several models",
                    ))
                }
                Some(models) if !models.is_empty() => Ok(Source::ImageSet { id, models }),
                _ => Err(UrsaError::invalid(
                    "features.model",
                    "is required to cluster an image set (see GET /v1/models)",
                )),
            },
        }
    }

    /// The algorithm to run on a dataset of `n_items`, and the resolved parameters to persist
    /// (every default filled in, the seed included).
    pub fn resolve(&self, n_items: usize) -> Result<(Algorithm, ResolvedParams), UrsaError> {
        self.check_shape()?;
        let k = self.k as usize;
        if k > n_items {
            return Err(UrsaError::invalid(
                "k",
                format!("must be at most the number of items ({n_items}), got {k}"),
            ));
        }
        let p = &self.params;
        let kmeans_params = || -> Result<KMeansParams, UrsaError> {
            let tol = p.tol.unwrap_or(KMeansParams::DEFAULT_TOL);
            if !(tol.is_finite() && tol >= 0.0) {
                return Err(UrsaError::invalid(
                    "params.tol",
                    "must be a finite number >= 0",
                ));
            }
            let precision = match p.precision.as_deref() {
                None => Precision::default(),
                Some(name) => Precision::parse(name).ok_or_else(|| {
                    UrsaError::invalid(
                        "params.precision",
                        format!("unknown precision '{name}', expected single or double"),
                    )
                })?,
            };
            Ok(KMeansParams {
                k,
                precision,
                n_init: positive(p.n_init, KMeansParams::DEFAULT_N_INIT, "params.n_init")?,
                max_iter: positive(
                    p.max_iter,
                    KMeansParams::DEFAULT_MAX_ITER,
                    "params.max_iter",
                )?,
                tol,
                seed: p.seed.unwrap_or_else(super::fresh_seed),
            })
        };
        let kmeans_resolved = |kp: &KMeansParams| ResolvedParams {
            n_init: Some(kp.n_init),
            max_iter: Some(kp.max_iter),
            tol: Some(kp.tol),
            seed: Some(kp.seed),
            precision: Some(kp.precision.name().to_string()),
            ..Default::default()
        };
        let algorithm = self.algorithm.as_str();
        match algorithm {
            "kmeans" => {
                reject_unused(
                    p,
                    algorithm,
                    &[
                        "n_init",
                        "max_iter",
                        "tol",
                        "seed",
                        "standardize",
                        "precision",
                    ],
                )?;
                let params = kmeans_params()?;
                let standardize = p.standardize.unwrap_or(false);
                let resolved = ResolvedParams {
                    standardize: Some(standardize),
                    ..kmeans_resolved(&params)
                };
                Ok((
                    Algorithm::KMeans {
                        params,
                        standardize,
                    },
                    resolved,
                ))
            }
            "gr-kmeans" | "cv-kmeans" => {
                reject_unused(
                    p,
                    algorithm,
                    &["n_init", "max_iter", "tol", "seed", "exponent", "precision"],
                )?;
                let params = kmeans_params()?;
                let exponent = p.exponent.unwrap_or(1.0);
                crate::cluster::dispatch::check_exponent(exponent)?;
                let kind = if algorithm == "gr-kmeans" {
                    WeightKind::GapRatio
                } else {
                    WeightKind::CoefficientOfVariation
                };
                let resolved = ResolvedParams {
                    exponent: Some(exponent),
                    ..kmeans_resolved(&params)
                };
                Ok((
                    Algorithm::WeightedKMeans {
                        params,
                        kind,
                        exponent,
                    },
                    resolved,
                ))
            }
            "agglomerative" => {
                reject_unused(p, algorithm, &["linkage", "standardize"])?;
                let name = p.linkage.as_deref().unwrap_or("ward");
                let linkage = Linkage::parse(name).ok_or_else(|| {
                    UrsaError::invalid(
                        "params.linkage",
                        format!(
                            "unknown linkage '{name}', expected ward, average, complete or single"
                        ),
                    )
                })?;
                let standardize = p.standardize.unwrap_or(false);
                let resolved = ResolvedParams {
                    linkage: Some(linkage.name().to_string()),
                    standardize: Some(standardize),
                    ..Default::default()
                };
                Ok((
                    Algorithm::Agglomerative {
                        k,
                        linkage,
                        standardize,
                    },
                    resolved,
                ))
            }
            "gdl" => {
                reject_unused(p, algorithm, &["neighbours"])?;
                let neighbours = graph_neighbours(p.neighbours, n_items)?;
                let resolved = ResolvedParams {
                    neighbours: Some(neighbours),
                    ..Default::default()
                };
                Ok((Algorithm::Gdl(gdl::GdlParams { k, neighbours }), resolved))
            }
            "jule" => {
                let mut allowed = vec!["neighbours", "seed"];
                allowed.extend(JULE_PARAMS);
                reject_unused(p, algorithm, &allowed)?;
                let params = jule_params(p, k, n_items)?;
                let resolved = ResolvedParams {
                    neighbours: Some(params.neighbours),
                    seed: Some(params.seed),
                    jule: Some(JuleResolved::of(&params)),
                    ..Default::default()
                };
                Ok((Algorithm::Jule(params), resolved))
            }
            "mvec" | "dmvc" => Err(UrsaError::invalid(
                "algorithm",
                format!("{algorithm} clusters image sets: give image_set_id and features.models"),
            )),
            _ => unreachable!("check_shape accepted only known algorithms"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request(algorithm: &str, k: i64, params: ClusterParams) -> ClusterRequest {
        ClusterRequest {
            dataset_id: Some("d".into()),
            image_set_id: None,
            features: None,
            algorithm: algorithm.into(),
            k,
            params,
        }
    }

    fn field(r: Result<(Algorithm, ResolvedParams), UrsaError>) -> String {
        match r.unwrap_err() {
            UrsaError::InvalidArgument { field, .. } => field,
            e => panic!("{e}"),
        }
    }

    #[test]
    fn defaults_are_resolved_and_seed_persisted() {
        let (algo, resolved) = request("gr-kmeans", 3, ClusterParams::default())
            .resolve(10)
            .unwrap();
        assert_eq!(algo.name(), "gr-kmeans");
        assert_eq!(resolved.n_init, Some(10));
        assert_eq!(resolved.exponent, Some(1.0));
        assert!(resolved.seed.is_some());
    }

    #[test]
    fn rules_name_their_field() {
        assert_eq!(
            field(request("nope", 3, Default::default()).resolve(10)),
            "algorithm"
        );
        assert_eq!(
            field(request("kmeans", 0, Default::default()).resolve(10)),
            "k"
        );
        assert_eq!(
            field(request("kmeans", 11, Default::default()).resolve(10)),
            "k"
        );
        let p = ClusterParams {
            exponent: Some(2.0),
            ..Default::default()
        };
        assert_eq!(
            field(request("kmeans", 2, p).resolve(10)),
            "params.exponent"
        );
        let p = ClusterParams {
            linkage: Some("centroid".into()),
            ..Default::default()
        };
        assert_eq!(
            field(request("agglomerative", 2, p).resolve(10)),
            "params.linkage"
        );
        let p = ClusterParams {
            n_init: Some(0),
            ..Default::default()
        };
        assert_eq!(
            field(request("cv-kmeans", 2, p).resolve(10)),
            "params.n_init"
        );
        let p = ClusterParams {
            tol: Some(f64::NAN),
            ..Default::default()
        };
        assert_eq!(field(request("kmeans", 2, p).resolve(10)), "params.tol");
    }

    #[test]
    fn exactly_one_source_and_a_model_for_image_sets() {
        let mut r = request("kmeans", 2, Default::default());
        assert_eq!(r.source().unwrap(), Source::Dataset("d"));
        r.image_set_id = Some("s".into());
        assert_eq!(field(r.resolve(10)), "image_set_id");
        r.dataset_id = None;
        assert_eq!(field(r.resolve(10)), "features.model");
        r.features = Some(FeatureRequest::single("m"));
        assert_eq!(
            r.source().unwrap(),
            Source::ImageSet {
                id: "s",
                models: vec!["m"]
            }
        );
        r.image_set_id = None;
        assert_eq!(field(r.resolve(10)), "dataset_id");
        r.dataset_id = Some("d".into());
        assert_eq!(field(r.resolve(10)), "features");
    }
}
