//! New pictures (or rows) into the bins a clustering learned: `POST /v1/clusterings/{id}/assign`.
//! A cell learns its bins from a first batch, then sorts newcomers one by one.
//!
//! Every run is a partition of its data, so the rule is the same for every algorithm: the
//! centroid of each cluster is the mean of its members' features (those the run clustered:
//! the set's pictures through the run's model, or the dataset's rows), and a newcomer goes
//! to the nearest centroid. For K-means on raw features that is K-means' own rule; for
//! agglomerative and gdl runs it is the nearest-centroid classifier of their partition. The
//! confidence is `(d2 - d1) / (d2 + d1)` with `d1`, `d2` the distances to the nearest and the
//! second nearest centroid: 1 for a newcomer on a centroid far from the others, 0 halfway.

use serde::{Deserialize, Serialize};

use super::{JobContext, Ursa, UrsaError};

/// What to assign: pictures already uploaded (any set; for runs of an image set), or rows
/// (for runs of a dataset).
#[derive(Debug, Clone, Default, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct AssignRequest {
    #[serde(default)]
    pub image_ids: Vec<String>,
    #[serde(default)]
    pub rows: Vec<Vec<f64>>,
}

/// Most newcomers of one request.
pub const MAX_ASSIGN: usize = 10_000;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Assigned {
    /// The picture's id, or the row's position in the request.
    pub item: String,
    pub cluster: usize,
    pub confidence: f64,
    /// Euclidean distance to the cluster's centroid.
    pub distance: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AssignAnswer {
    pub clustering_id: String,
    pub assignments: Vec<Assigned>,
}

impl Ursa {
    pub async fn assign_to_clustering(
        &self,
        id: &str,
        request: AssignRequest,
    ) -> Result<AssignAnswer, UrsaError> {
        let AssignRequest { image_ids, rows } = request;
        let given = image_ids.len() + rows.len();
        if given == 0 || given > MAX_ASSIGN || (!image_ids.is_empty() && !rows.is_empty()) {
            return Err(UrsaError::invalid(
                "image_ids",
                format!("give 1 to {MAX_ASSIGN} image_ids or rows, not both"),
            ));
        }
        let run = self.get_clustering(id).await?;
        let ctx = JobContext::detached();
        // The run's own data, and the newcomers in the same space.
        let (data, dim, newcomers, names) = match (&run.image_set_id, &run.dataset_id) {
            (Some(set), _) => {
                if image_ids.is_empty() {
                    return Err(UrsaError::invalid(
                        "image_ids",
                        "a clustering of an image set assigns pictures (image_ids)",
                    ));
                }
                if run.algorithm == "mvec" {
                    return Err(UrsaError::invalid(
                        "clustering",
                        "an mvec run has no one feature space to assign in",
                    ));
                }
                let Some(model) = run.features.as_ref().map(|f| f.model.clone()) else {
                    return Err(UrsaError::Internal(format!("run {id} has no features")));
                };
                let images = self.get_image_set(set).await?.images;
                let own = self.features_with_progress(&images, &model, &ctx).await?;
                let mut records = Vec::with_capacity(image_ids.len());
                for (i, image_id) in image_ids.iter().enumerate() {
                    records.push(self.store.get_image(image_id).await?.ok_or_else(|| {
                        UrsaError::invalid(
                            format!("image_ids[{i}]"),
                            format!("no picture {image_id}"),
                        )
                    })?);
                }
                let new = self.features_with_progress(&records, &model, &ctx).await?;
                (own.data, own.dim, new.data, image_ids)
            }
            (None, Some(dataset)) => {
                if rows.is_empty() {
                    return Err(UrsaError::invalid(
                        "rows",
                        "a clustering of a dataset assigns rows",
                    ));
                }
                let d = self.get_dataset(dataset).await?;
                let dim = d.meta.n_features;
                let mut flat = Vec::with_capacity(rows.len() * dim);
                for (i, row) in rows.iter().enumerate() {
                    if row.len() != dim {
                        return Err(UrsaError::invalid(
                            format!("rows[{i}]"),
                            format!("needs {dim} values, as the dataset's rows"),
                        ));
                    }
                    if let Some(j) = row.iter().position(|v| !v.is_finite()) {
                        return Err(UrsaError::invalid(
                            format!("rows[{i}][{j}]"),
                            "must be finite",
                        ));
                    }
                    flat.extend_from_slice(row);
                }
                let names = (0..rows.len()).map(|i| i.to_string()).collect();
                (d.features, dim, flat, names)
            }
            (None, None) => {
                return Err(UrsaError::Internal(format!("run {id} clustered nothing")));
            }
        };
        if data.len() != run.assignments.len() * dim || run.assignments.is_empty() {
            return Err(UrsaError::Internal(format!(
                "run {id}: {} assignments for {} values of dimension {dim}",
                run.assignments.len(),
                data.len()
            )));
        }
        let (k, labels) = (run.k, run.assignments);
        if labels.iter().any(|&c| c >= k) {
            return Err(UrsaError::Internal(format!(
                "run {id}: a label beyond k = {k}"
            )));
        }
        // O(n d + m k d) arithmetic: on the compute pool, not the async executor.
        let nearest = self
            .compute_permit()
            .await?
            .run("assignment", move || {
                nearest_centroids(&data, &labels, k, dim, &newcomers)
            })
            .await?;
        let assignments = nearest
            .into_iter()
            .zip(names)
            .map(|((cluster, distance, confidence), item)| Assigned {
                item,
                cluster,
                confidence,
                distance,
            })
            .collect();
        Ok(AssignAnswer {
            clustering_id: run.id,
            assignments,
        })
    }
}

/// For each row of `newcomers`: the nearest centroid of the partition `labels` of `data`
/// (rows of `dim` values), its distance, and the confidence `(d2 - d1) / (d2 + d1)`.
fn nearest_centroids(
    data: &[f64],
    labels: &[usize],
    k: usize,
    dim: usize,
    newcomers: &[f64],
) -> Vec<(usize, f64, f64)> {
    let mut centroids = vec![0.0; k * dim];
    let mut counts = vec![0usize; k];
    for (row, &c) in data.chunks_exact(dim).zip(labels) {
        counts[c] += 1;
        for (acc, v) in centroids[c * dim..(c + 1) * dim].iter_mut().zip(row) {
            *acc += v;
        }
    }
    for (c, &n) in counts.iter().enumerate() {
        for v in &mut centroids[c * dim..(c + 1) * dim] {
            *v /= n.max(1) as f64;
        }
    }
    newcomers
        .chunks_exact(dim)
        .map(|x| {
            let mut best = (f64::INFINITY, 0usize);
            let mut second = f64::INFINITY;
            for c in (0..k).filter(|&c| counts[c] > 0) {
                let sq: f64 = centroids[c * dim..(c + 1) * dim]
                    .iter()
                    .zip(x)
                    .map(|(a, b)| (a - b) * (a - b))
                    .sum();
                let d = sq.sqrt();
                if d < best.0 {
                    second = best.0;
                    best = (d, c);
                } else if d < second {
                    second = d;
                }
            }
            let (d1, cluster) = best;
            let d2 = if second.is_finite() { second } else { d1 };
            let confidence = if d1 + d2 > 0.0 {
                (d2 - d1) / (d2 + d1)
            } else {
                0.0
            };
            (cluster, d1, confidence)
        })
        .collect()
}
