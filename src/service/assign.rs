//! New pictures (or rows) into the bins a clustering learned: `POST /v1/clusterings/{id}/assign`.
//! A cell learns its bins from a first batch, then sorts newcomers one by one.
//!
//! Every run is a partition of its data, so the rule is the same for every algorithm: the
//! centroid of each cluster is the mean of its members' features (those the run clustered:
//! the set's pictures through the run's model, or the dataset's rows), and a newcomer goes
//! to the nearest centroid. For K-means on raw features that is K-means' own rule; for
//! agglomerative runs it is the nearest-centroid classifier of their partition. The
//! confidence is `(d2 - d1) / (d2 + d1)` with `d1`, `d2` the distances to the nearest and the
//! second nearest centroid: 1 for a newcomer on a centroid far from the others, 0 halfway.
//! Graph runs (gdl, jule), whose clusters need not be convex, use the same rule made local:
//! the mean distance to each cluster's few nearest members instead of its centroid; a jule
//! run in the space it learned (its network embeds its rows and the newcomers).
//!
//! An assignment is a synchronous request like a clustering: its cost (the features of the
//! run's rows and the newcomers, and the distances between them) is admitted into the
//! budget from the run's record before anything is loaded, and the work stops at the
//! request's deadline.

use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::{JobContext, Ursa, UrsaError};
use crate::cluster::ClusterError;
use crate::model::ClusteringRun;
use crate::work::{Cost, Interrupted, Stop};

/// What to assign: pictures already uploaded (any set; for runs of an image set), or rows
/// (for runs of a dataset).
#[derive(Debug, Clone, Default, PartialEq, Deserialize, Serialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct AssignRequest {
    #[serde(default)]
    pub image_ids: Vec<String>,
    #[serde(default)]
    pub rows: Vec<Vec<f64>>,
}

/// Most newcomers of one request.
pub const MAX_ASSIGN: usize = 10_000;

/// What a client refused for an assignment's deadline can do: there is no assignment job.
const ASSIGN_DEADLINE_HINT: &str = "assign fewer newcomers per request";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct Assigned {
    /// The picture's id, or the row's position in the request.
    pub item: String,
    pub cluster: usize,
    pub confidence: f64,
    /// Euclidean distance to the cluster's centroid (graph runs: the mean distance to the
    /// cluster's nearest members).
    pub distance: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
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
        self.assign_to_clustering_within(id, request, None).await
    }

    /// [`Ursa::assign_to_clustering`] within the client's deadline when it gave one (gRPC),
    /// else within the server's.
    pub async fn assign_to_clustering_within(
        &self,
        id: &str,
        request: AssignRequest,
        client_deadline: Option<std::time::Duration>,
    ) -> Result<AssignAnswer, UrsaError> {
        let deadline = self
            .limits
            .budget
            .deadline(client_deadline)
            .with_hint(ASSIGN_DEADLINE_HINT);
        let ctx = JobContext::with_deadline(deadline);
        let result = self.assign_with(id, request, &ctx).await;
        self.settle(&ctx, result).await
    }

    async fn assign_with(
        &self,
        id: &str,
        request: AssignRequest,
        ctx: &JobContext,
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
        self.admit_assignment(&run, given, rows.first().map(Vec::len), ctx)?;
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
                let own = self.features_with_progress(&images, &model, ctx).await?;
                let mut records = Vec::with_capacity(image_ids.len());
                for (i, image_id) in image_ids.iter().enumerate() {
                    records.push(self.store.get_image(image_id).await?.ok_or_else(|| {
                        UrsaError::invalid(
                            format!("image_ids[{i}]"),
                            format!("no picture {image_id}"),
                        )
                    })?);
                }
                let new = self.features_with_progress(&records, &model, ctx).await?;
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
        // A deep clustering run assigns in the space it learned: its rows and the newcomers
        // both through its network.
        let (data, dim, newcomers) = match self.learned_network(&run).await? {
            None => (data, dim, newcomers),
            Some(net) => {
                let [dims] = net.dims.as_slice() else {
                    return Err(UrsaError::invalid(
                        "clustering",
                        "a dmvc run has no one feature space to assign in",
                    ));
                };
                let dims = dims.clone();
                let rows = data.len() / dim.max(1);
                let (m, out) = (newcomers.len() / dim.max(1), dims.last().copied());
                let embed = move |values: Vec<f64>, count: usize| -> Result<Vec<f64>, UrsaError> {
                    let x = ndarray::ArrayView2::from_shape((count, dim), &values)
                        .map_err(|e| UrsaError::Internal(format!("features: {e}")))?;
                    Ok(crate::cluster::jule::embed_with(&dims, &net.weights, x)?
                        .into_raw_vec_and_offset()
                        .0)
                };
                let (data, newcomers) = self
                    .compute_permit()
                    .await?
                    .run("embedding", move || {
                        Ok::<_, UrsaError>((embed(data, rows)?, embed(newcomers, m)?))
                    })
                    .await??;
                (data, out.unwrap_or(0), newcomers)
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
        // Graph clusterings (gdl, jule) need not be convex: their newcomers follow the
        // neighbour graph, as their rows did. O(n d + m k d) or O(m n d) arithmetic: on the
        // compute pool, not the async executor.
        let neighbours = run.params.neighbours.filter(|_| run.merging.is_some());
        let stop = ctx.interrupt();
        let nearest = self
            .compute_permit()
            .await?
            .run("assignment", move || match neighbours {
                Some(kk) => nearest_members(&data, &labels, k, dim, &newcomers, kk, &stop),
                None => nearest_centroids(&data, &labels, k, dim, &newcomers, &stop),
            })
            .await?
            .map_err(|why| UrsaError::from(ClusterError::from(why)))?;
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

    /// Admits assigning `m` newcomers to `run` into the budget, from the run's record alone:
    /// its rows, its features' width (`row_width` for the rows of a dataset run, which must
    /// be the dataset's) and the space it assigns in.
    fn admit_assignment(
        &self,
        run: &ClusteringRun,
        m: usize,
        row_width: Option<usize>,
        ctx: &JobContext,
    ) -> Result<(), UrsaError> {
        let n = run.assignments.len();
        let features = run
            .features
            .as_ref()
            .map(|f| f.dim)
            .or(row_width)
            .unwrap_or(0);
        let space = Space {
            features,
            network: run.learned.as_ref().map(|l| l.dims.clone()),
            graph: run.merging.is_some(),
            k: run.k,
        };
        self.limits.budget.admit(
            &format!("assigning {m} newcomers to a clustering of {n} items"),
            space.cost(n, m),
            |limit| {
                let most = super::budget::largest_fitting(limit, |m| space.cost(n, m));
                format!("at most {most} newcomers fit one request to this clustering")
            },
            ctx.deadline(),
        )
    }
}

/// The space an assignment works in, as the run's record describes it.
struct Space {
    /// Width of the features (the run's model's, or the dataset's).
    features: usize,
    /// A learned network's layer widths, input first, per MLP (the last one's output is
    /// the space).
    network: Option<Vec<Vec<usize>>>,
    /// A graph run (gdl, jule): newcomers compared with every row, not with centroids.
    graph: bool,
    k: usize,
}

impl Space {
    /// Assigning `m` newcomers to a run of `n` rows: both sets of features (and their
    /// embeddings through a learned network) alive at once, one row's distances at a time
    /// for a graph run; the network's forward passes, then the distances (and one sort of
    /// `n` per newcomer for a graph run, or the centroids for the others).
    fn cost(&self, n: usize, m: usize) -> Cost {
        let (n, m, rows) = (n as f64, m as f64, (n + m) as f64);
        let mut cost = Cost::values(rows * self.features as f64, 8);
        let mut width = self.features as f64;
        if let Some(mlps) = &self.network {
            let weights: f64 = mlps
                .iter()
                .flat_map(|dims| dims.windows(2))
                .map(|w| (w[0] * w[1]) as f64)
                .sum();
            width = mlps.last().and_then(|d| d.last()).copied().unwrap_or(0) as f64;
            cost = cost
                .plus(Cost::values(rows * width, 8))
                .plus(Cost::flops(2.0 * rows * weights));
        }
        let distances = if self.graph {
            Cost::values(n, 16).plus(Cost::flops(m * n * (3.0 * width + n.max(2.0).log2())))
        } else {
            Cost::values(self.k as f64 * width, 8)
                .plus(Cost::flops(n * width + 3.0 * m * self.k as f64 * width))
        };
        cost.plus(distances)
    }
}

/// For each row of `newcomers`: the cluster whose `m` nearest members (`m` a quarter of the
/// graph's `kk` neighbours, at least one) are nearest on average, that mean distance, and the
/// confidence `(s2 - s1) / (s2 + s1)` against the second such cluster: the centroid rule made
/// local, so that clusters need not be convex, and 0 for a newcomer halfway between two.
fn nearest_members(
    data: &[f64],
    labels: &[usize],
    k: usize,
    dim: usize,
    newcomers: &[f64],
    kk: usize,
    stop: &Stop,
) -> Result<Vec<(usize, f64, f64)>, Interrupted> {
    let m = (kk / 4).max(1);
    let mut size = vec![0usize; k];
    for &c in labels {
        size[c] += 1;
    }
    let (started, total) = (Instant::now(), newcomers.len() / dim.max(1));
    newcomers
        .chunks_exact(dim)
        .enumerate()
        .map(|(i, x)| {
            // Each newcomer is a pass over every row: the pace is checked between them.
            stop.check_pace(started, i, total)?;
            let mut near: Vec<(f64, usize)> = data
                .chunks_exact(dim)
                .zip(labels)
                .map(|(row, &c)| {
                    let sq: f64 = row.iter().zip(x).map(|(a, b)| (a - b) * (a - b)).sum();
                    (sq.sqrt(), c)
                })
                .collect();
            near.sort_unstable_by(|p, q| p.0.total_cmp(&q.0).then(p.1.cmp(&q.1)));
            let (mut sum, mut taken) = (vec![0.0; k], vec![0usize; k]);
            for &(d, c) in &near {
                if taken[c] < m {
                    sum[c] += d;
                    taken[c] += 1;
                }
            }
            let mut mean: Vec<(f64, usize)> = (0..k)
                .filter(|&c| size[c] > 0)
                .map(|c| (sum[c] / taken[c] as f64, c))
                .collect();
            mean.sort_unstable_by(|p, q| p.0.total_cmp(&q.0).then(p.1.cmp(&q.1)));
            let (s1, cluster) = mean[0];
            let s2 = mean.get(1).map_or(s1, |p| p.0);
            let confidence = if s1 + s2 > 0.0 {
                (s2 - s1) / (s2 + s1)
            } else {
                0.0
            };
            Ok((cluster, s1, confidence))
        })
        .collect()
}

/// For each row of `newcomers`: the nearest centroid of the partition `labels` of `data`
/// (rows of `dim` values), its distance, and the confidence `(d2 - d1) / (d2 + d1)`.
fn nearest_centroids(
    data: &[f64],
    labels: &[usize],
    k: usize,
    dim: usize,
    newcomers: &[f64],
    stop: &Stop,
) -> Result<Vec<(usize, f64, f64)>, Interrupted> {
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
    let (started, total) = (Instant::now(), newcomers.len() / dim.max(1));
    newcomers
        .chunks_exact(dim)
        .enumerate()
        .map(|(i, x)| {
            stop.check_pace(started, i, total)?;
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
            Ok((cluster, d1, confidence))
        })
        .collect()
}
