//! K-means: k-means++ seeding, Lloyd iterations, `n_init` restarts keeping the lowest inertia.
//!
//! The procedure follows scikit-learn's `KMeans(algorithm="lloyd")` step for step (greedy
//! k-means++ with `2 + ln k` local trials, tolerance relative to the mean feature variance,
//! strict convergence when labels stop changing, relocation of empty clusters to the farthest
//! points) so that results are comparable with the thesis, which used scikit-learn. The
//! distances of the assignment step are one matrix product per block of rows
//! ([`super::dense`]); blocks run in parallel.

use ndarray::{Array1, Array2, ArrayView2, Axis, s};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::ClusterError;
use super::dense::{ROW_BLOCK, row_norms_sq, sq_distances_into};

/// Parameters of [`KMeansParams::fit`]. Defaults are scikit-learn's.
#[derive(Debug, Clone, PartialEq)]
pub struct KMeansParams {
    /// Number of clusters, 1 <= k <= number of items.
    pub k: usize,
    /// Independent k-means++ restarts; the run with the lowest inertia is kept. Default 10.
    pub n_init: usize,
    /// Maximum Lloyd iterations per restart. Default 300.
    pub max_iter: usize,
    /// Convergence threshold on the summed squared centre shift, relative to the mean variance
    /// of the features. Default 1e-4.
    pub tol: f64,
    /// Seed of the random generator: equal seeds give equal results. Default 0.
    pub seed: u64,
}

/// A fitted K-means model.
#[derive(Debug, Clone)]
pub struct KMeans {
    /// `k x n_features` cluster centres.
    pub centroids: Array2<f64>,
    /// Cluster of each row, in `0..k`.
    pub labels: Vec<usize>,
    /// Sum of squared distances of the rows to their centre.
    pub inertia: f64,
    /// Lloyd iterations of the kept restart.
    pub n_iter: usize,
}

impl KMeansParams {
    pub const DEFAULT_N_INIT: usize = 10;
    pub const DEFAULT_MAX_ITER: usize = 300;
    pub const DEFAULT_TOL: f64 = 1e-4;

    pub fn new(k: usize) -> Self {
        KMeansParams {
            k,
            n_init: Self::DEFAULT_N_INIT,
            max_iter: Self::DEFAULT_MAX_ITER,
            tol: Self::DEFAULT_TOL,
            seed: 0,
        }
    }

    /// Checks the parameters against the data. Only checked parameters reach the algorithm.
    pub fn check(&self, data: ArrayView2<f64>) -> Result<(), ClusterError> {
        super::check_data(data, self.k)?;
        if self.n_init < 1 {
            return Err(ClusterError::param("n_init", "at least 1", self.n_init));
        }
        if self.max_iter < 1 {
            return Err(ClusterError::param("max_iter", "at least 1", self.max_iter));
        }
        if !(self.tol.is_finite() && self.tol >= 0.0) {
            return Err(ClusterError::param("tol", "finite and >= 0", self.tol));
        }
        Ok(())
    }

    /// Fits K-means to the rows of `data`.
    pub fn fit(&self, data: ArrayView2<f64>) -> Result<KMeans, ClusterError> {
        self.check(data)?;
        let norms = row_norms_sq(data);
        let tol = self.tol * mean_variance(data);
        let mut best: Option<KMeans> = None;
        for init in 0..self.n_init {
            // One generator per restart, derived from the seed: restarts are independent of
            // each other and of the thread count.
            let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
            rng.set_stream(init as u64);
            let centers = kmeans_plus_plus(data, &norms, self.k, &mut rng);
            let run = lloyd(data, &norms, centers, self.max_iter, tol);
            if best.as_ref().is_none_or(|b| run.inertia < b.inertia) {
                best = Some(run);
            }
        }
        Ok(best.expect("n_init >= 1"))
    }
}

/// Mean over features of the (population) variance.
fn mean_variance(data: ArrayView2<f64>) -> f64 {
    data.var_axis(Axis(0), 0.0).mean().unwrap_or(0.0)
}

/// Greedy k-means++ (Arthur and Vassilvitskii 2007, with scikit-learn's `2 + ln k` candidate
/// trials per centre): each new centre is the best, by resulting potential, of a few points
/// drawn with probability proportional to their squared distance to the chosen centres. The
/// distances of all trials to all points are one blocked matrix product per centre.
///
/// No triangle-inequality pruning here: it was tried (grouping points by closest centre, after
/// Raff 2021) and pruned nothing on 256- and 1280-dimensional data, where a group's radius is
/// larger than half the distance between centres, while its per-point products ran 3x slower
/// than the blocked product.
pub fn kmeans_plus_plus(
    data: ArrayView2<f64>,
    norms: &Array1<f64>,
    k: usize,
    rng: &mut ChaCha8Rng,
) -> Array2<f64> {
    let (n, d) = data.dim();
    let trials = 2 + (k as f64).ln() as usize;
    let mut centers = Array2::<f64>::zeros((k, d));
    let first = rng.random_range(0..n);
    centers.row_mut(0).assign(&data.row(first));
    let mut closest: Vec<f64> = distances_to(data, norms, data.slice(s![first..first + 1, ..]))
        .column(0)
        .to_vec();
    let mut potential: f64 = closest.iter().sum();
    for c in 1..k {
        let cumulative = cumsum(&closest);
        let candidates: Vec<usize> = (0..trials)
            .map(|_| {
                let target = rng.random::<f64>() * potential;
                cumulative.partition_point(|&v| v < target).min(n - 1)
            })
            .collect();
        let cand_rows = data.select(Axis(0), &candidates);
        let dist = distances_to(data, norms, cand_rows.view());
        let (best_trial, best_pot) = (0..trials)
            .map(|t| {
                let pot: f64 = dist
                    .column(t)
                    .iter()
                    .zip(&closest)
                    .map(|(&a, &b)| a.min(b))
                    .sum();
                (t, pot)
            })
            .fold(
                (0, f64::INFINITY),
                |acc, x| if x.1 < acc.1 { x } else { acc },
            );
        for (cl, &dv) in closest.iter_mut().zip(dist.column(best_trial)) {
            *cl = cl.min(dv);
        }
        potential = best_pot;
        centers.row_mut(c).assign(&cand_rows.row(best_trial));
    }
    centers
}

fn sq_dist(a: ndarray::ArrayView1<f64>, b: ndarray::ArrayView1<f64>) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

fn cumsum(values: &[f64]) -> Vec<f64> {
    let mut acc = 0.0;
    values
        .iter()
        .map(|v| {
            acc += v;
            acc
        })
        .collect()
}

/// `n x m` squared distances from every row of `data` to every row of `points`.
fn distances_to(
    data: ArrayView2<f64>,
    norms: &Array1<f64>,
    points: ArrayView2<f64>,
) -> Array2<f64> {
    let p_norms = row_norms_sq(points);
    let mut out = Array2::<f64>::zeros((data.nrows(), points.nrows()));
    let norms = norms.as_slice().expect("contiguous norms");
    out.axis_chunks_iter_mut(Axis(0), ROW_BLOCK)
        .into_par_iter()
        .enumerate()
        .for_each(|(b, block)| {
            let start = b * ROW_BLOCK;
            let rows = data.slice(s![start..start + block.nrows(), ..]);
            sq_distances_into(
                rows,
                &norms[start..],
                points,
                p_norms.as_slice().unwrap(),
                block,
            );
        });
    out
}

/// Nearest centre of every row and the squared distance to it.
pub fn assign(
    data: ArrayView2<f64>,
    norms: &Array1<f64>,
    centers: ArrayView2<f64>,
) -> (Vec<usize>, Vec<f64>) {
    let k = centers.nrows();
    let c_norms = row_norms_sq(centers);
    let norms = norms.as_slice().expect("contiguous norms");
    let blocks: Vec<(Vec<usize>, Vec<f64>)> = data
        .axis_chunks_iter(Axis(0), ROW_BLOCK)
        .into_par_iter()
        .enumerate()
        .map(|(b, rows)| {
            let start = b * ROW_BLOCK;
            let mut dist = Array2::<f64>::zeros((rows.nrows(), k));
            sq_distances_into(
                rows,
                &norms[start..],
                centers,
                c_norms.as_slice().unwrap(),
                dist.view_mut(),
            );
            dist.rows()
                .into_iter()
                .map(|r| {
                    r.iter()
                        .enumerate()
                        .fold(
                            (0, f64::INFINITY),
                            |acc, (j, &v)| if v < acc.1 { (j, v) } else { acc },
                        )
                })
                .unzip()
        })
        .collect();
    let mut labels = Vec::with_capacity(data.nrows());
    let mut mins = Vec::with_capacity(data.nrows());
    for (l, m) in blocks {
        labels.extend(l);
        mins.extend(m);
    }
    (labels, mins)
}

/// Per-cluster sums of rows and counts, reduced over row blocks in parallel.
fn cluster_sums(data: ArrayView2<f64>, labels: &[usize], k: usize) -> (Array2<f64>, Vec<usize>) {
    let d = data.ncols();
    data.axis_chunks_iter(Axis(0), ROW_BLOCK * 4)
        .into_par_iter()
        .enumerate()
        .map(|(b, rows)| {
            let mut sums = Array2::<f64>::zeros((k, d));
            let mut counts = vec![0usize; k];
            let start = b * ROW_BLOCK * 4;
            for (i, row) in rows.rows().into_iter().enumerate() {
                let l = labels[start + i];
                counts[l] += 1;
                sums.row_mut(l).scaled_add(1.0, &row);
            }
            (sums, counts)
        })
        .reduce(
            || (Array2::<f64>::zeros((k, d)), vec![0usize; k]),
            |(mut sa, mut ca), (sb, cb)| {
                sa += &sb;
                ca.iter_mut().zip(cb).for_each(|(a, b)| *a += b);
                (sa, ca)
            },
        )
}

/// New centres as cluster means; an empty cluster takes the row farthest from its centre (and
/// that row leaves its old cluster), as scikit-learn does.
fn update_centers(
    data: ArrayView2<f64>,
    labels: &[usize],
    dists: impl FnOnce() -> Vec<f64>,
    k: usize,
) -> Array2<f64> {
    let (mut sums, mut counts) = cluster_sums(data, labels, k);
    let empty: Vec<usize> = (0..k).filter(|&j| counts[j] == 0).collect();
    if !empty.is_empty() {
        let dists = dists();
        let mut far: Vec<usize> = (0..data.nrows()).collect();
        far.sort_by(|&a, &b| dists[b].total_cmp(&dists[a]));
        for (&j, &i) in empty.iter().zip(&far) {
            let old = labels[i];
            if counts[old] > 1 {
                sums.row_mut(old).scaled_add(-1.0, &data.row(i));
                counts[old] -= 1;
            }
            sums.row_mut(j).assign(&data.row(i));
            counts[j] = 1;
        }
    }
    for (mut row, &c) in sums.rows_mut().into_iter().zip(&counts) {
        if c > 0 {
            row /= c as f64;
        }
    }
    sums
}

/// Plain Lloyd iterations from `centers` until labels stop changing, the centre shift falls
/// under `tol`, or `max_iter` is reached: the reference that [`lloyd`] must reproduce.
#[cfg(test)]
fn lloyd_plain(
    data: ArrayView2<f64>,
    norms: &Array1<f64>,
    mut centers: Array2<f64>,
    max_iter: usize,
    tol: f64,
) -> KMeans {
    let k = centers.nrows();
    let mut labels_old: Vec<usize> = Vec::new();
    let mut labels = Vec::new();
    let mut strict = false;
    let mut n_iter = 0;
    for it in 0..max_iter {
        n_iter = it + 1;
        let (l, dists) = assign(data, norms, centers.view());
        labels = l;
        let new_centers = update_centers(data, &labels, || dists, k);
        let shift: f64 = (&new_centers - &centers).mapv(|v| v * v).sum();
        centers = new_centers;
        if labels == labels_old {
            strict = true;
            break;
        }
        if shift <= tol {
            break;
        }
        labels_old.clone_from(&labels);
    }
    if !strict {
        labels = assign(data, norms, centers.view()).0;
    }
    let inertia = exact_inertia(data, centers.view(), &labels);
    KMeans {
        centroids: centers,
        labels,
        inertia,
        n_iter,
    }
}

/// Bounds of Hamerly's algorithm for one point: an upper bound on the distance to its
/// centre and a lower bound on the distance to every other centre (not squared).
#[derive(Clone, Copy)]
struct Bounds {
    upper: f64,
    lower: f64,
}

/// Nearest and second-nearest centre of each of `points`, with their distances, by blocked
/// matrix products over the gathered rows.
fn assign_two(
    data: ArrayView2<f64>,
    norms: &Array1<f64>,
    centers: ArrayView2<f64>,
    c_norms: &[f64],
    points: &[usize],
) -> Vec<(usize, usize, Bounds)> {
    let k = centers.nrows();
    points
        .par_chunks(ROW_BLOCK)
        .flat_map_iter(|chunk| {
            let rows = data.select(Axis(0), chunk);
            let row_norms: Vec<f64> = chunk.iter().map(|&x| norms[x]).collect();
            let mut dist = Array2::<f64>::zeros((chunk.len(), k));
            sq_distances_into(rows.view(), &row_norms, centers, c_norms, dist.view_mut());
            let out: Vec<(usize, usize, Bounds)> = chunk
                .iter()
                .zip(dist.rows())
                .map(|(&x, r)| {
                    let (mut best, mut bd, mut second) = (0, f64::INFINITY, f64::INFINITY);
                    for (j, &v) in r.iter().enumerate() {
                        if v < bd {
                            second = bd;
                            bd = v;
                            best = j;
                        } else if v < second {
                            second = v;
                        }
                    }
                    (
                        x,
                        best,
                        Bounds {
                            upper: bd.sqrt(),
                            lower: second.sqrt(),
                        },
                    )
                })
                .collect();
            out
        })
        .collect()
}

/// Half the distance from each centre to its nearest other centre: a point closer than that
/// to its centre cannot be closer to any other.
fn half_separation(centers: ArrayView2<f64>) -> Vec<f64> {
    let k = centers.nrows();
    (0..k)
        .into_par_iter()
        .map(|j| {
            let nearest = (0..k)
                .filter(|&i| i != j)
                .map(|i| sq_dist(centers.row(i), centers.row(j)))
                .fold(f64::INFINITY, f64::min);
            0.5 * nearest.sqrt()
        })
        .collect()
}

/// Lloyd iterations from `centers` until labels stop changing, the centre shift falls under
/// `tol`, or `max_iter` is reached, with the stopping rules of scikit-learn.
///
/// Hamerly's algorithm (2010, "Making k-means even faster") gives the same assignments as
/// plain Lloyd while skipping most distance computations: bounds kept per point move with the
/// centres, and only points whose bounds overlap are compared with all centres.
fn lloyd(
    data: ArrayView2<f64>,
    norms: &Array1<f64>,
    mut centers: Array2<f64>,
    max_iter: usize,
    tol: f64,
) -> KMeans {
    let (n, k) = (data.nrows(), centers.nrows());
    let mut labels = vec![0usize; n];
    let mut bounds = vec![
        Bounds {
            upper: f64::INFINITY,
            lower: 0.0
        };
        n
    ];
    let mut labels_old: Vec<usize> = Vec::new();
    let mut strict = false;
    let mut n_iter = 0;
    for it in 0..max_iter {
        n_iter = it + 1;
        let c_norms = row_norms_sq(centers.view());
        let c_norms = c_norms.as_slice().expect("contiguous");
        let half = half_separation(centers.view());
        // Points whose bounds cannot rule out a change of centre, after tightening the upper
        // bound to the exact distance.
        let unsure: Vec<usize> = bounds
            .par_iter_mut()
            .enumerate()
            .with_min_len(1024)
            .filter_map(|(x, b)| {
                let a = labels[x];
                let m = half[a].max(b.lower);
                if b.upper <= m {
                    return None;
                }
                if b.upper.is_infinite() {
                    return Some(x); // first iteration: no bounds yet
                }
                b.upper = (norms[x] + c_norms[a] - 2.0 * data.row(x).dot(&centers.row(a)))
                    .max(0.0)
                    .sqrt();
                (b.upper > m).then_some(x)
            })
            .collect();
        for (x, label, b) in assign_two(data, norms, centers.view(), c_norms, &unsure) {
            labels[x] = label;
            bounds[x] = b;
        }
        let exact_dists = || {
            let all: Vec<usize> = (0..n).collect();
            assign_two(data, norms, centers.view(), c_norms, &all)
                .into_iter()
                .map(|(_, _, b)| b.upper * b.upper)
                .collect()
        };
        let new_centers = update_centers(data, &labels, exact_dists, k);
        let moves: Vec<f64> = (0..k)
            .map(|j| sq_dist(new_centers.row(j), centers.row(j)).sqrt())
            .collect();
        let shift: f64 = moves.iter().map(|m| m * m).sum();
        centers = new_centers;
        let (first, second) = two_largest(&moves);
        bounds
            .par_iter_mut()
            .zip(labels.par_iter())
            .for_each(|(b, &a)| {
                b.upper += moves[a];
                b.lower -= if moves[a] == first.0 && a == first.1 {
                    second
                } else {
                    first.0
                };
            });
        if labels == labels_old {
            strict = true;
            break;
        }
        if shift <= tol {
            break;
        }
        labels_old.clone_from(&labels);
    }
    if !strict {
        labels = assign(data, norms, centers.view()).0;
    }
    let inertia = exact_inertia(data, centers.view(), &labels);
    KMeans {
        centroids: centers,
        labels,
        inertia,
        n_iter,
    }
}

/// The largest value with its index, and the second largest value.
fn two_largest(values: &[f64]) -> ((f64, usize), f64) {
    let mut first = (f64::NEG_INFINITY, usize::MAX);
    let mut second = f64::NEG_INFINITY;
    for (i, &v) in values.iter().enumerate() {
        if v > first.0 {
            second = first.0;
            first = (v, i);
        } else if v > second {
            second = v;
        }
    }
    (first, second.max(0.0))
}

/// Inertia computed directly as sums of squared differences (the product expansion used for
/// the assignment loses digits when points sit close to their centre).
pub fn exact_inertia(data: ArrayView2<f64>, centers: ArrayView2<f64>, labels: &[usize]) -> f64 {
    data.axis_chunks_iter(Axis(0), ROW_BLOCK)
        .into_par_iter()
        .enumerate()
        .map(|(b, rows)| {
            rows.rows()
                .into_iter()
                .enumerate()
                .map(|(i, r)| {
                    let c = centers.row(labels[b * ROW_BLOCK + i]);
                    r.iter().zip(c).map(|(a, b)| (a - b) * (a - b)).sum::<f64>()
                })
                .sum::<f64>()
        })
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::datagen::blobs;

    #[test]
    fn separates_well_separated_blobs() {
        let (x, truth) = blobs(300, 5, 3, 0.3, 7);
        let model = KMeansParams {
            seed: 1,
            ..KMeansParams::new(3)
        }
        .fit(x.view())
        .unwrap();
        let ari = crate::metrics::adjusted_rand(&truth, &model.labels);
        assert!(ari > 0.99, "ari {ari}");
    }

    #[test]
    fn same_seed_same_result() {
        let (x, _) = blobs(200, 4, 5, 1.5, 3);
        let p = KMeansParams {
            seed: 42,
            ..KMeansParams::new(5)
        };
        let a = p.fit(x.view()).unwrap();
        let b = p.fit(x.view()).unwrap();
        assert_eq!(a.labels, b.labels);
        assert_eq!(a.inertia, b.inertia);
    }

    #[test]
    fn more_restarts_never_increase_inertia() {
        let (x, _) = blobs(200, 4, 6, 2.0, 5);
        let one = KMeansParams {
            n_init: 1,
            seed: 3,
            ..KMeansParams::new(6)
        }
        .fit(x.view())
        .unwrap();
        let ten = KMeansParams {
            n_init: 10,
            seed: 3,
            ..KMeansParams::new(6)
        }
        .fit(x.view())
        .unwrap();
        assert!(ten.inertia <= one.inertia + 1e-9);
    }

    #[test]
    fn k_equal_n_gives_zero_inertia() {
        let (x, _) = blobs(12, 3, 2, 1.0, 9);
        let m = KMeansParams::new(12).fit(x.view()).unwrap();
        assert!(m.inertia < 1e-9);
        let mut l = m.labels.clone();
        l.sort();
        l.dedup();
        assert_eq!(l.len(), 12);
    }

    #[test]
    fn duplicate_points_do_not_break_seeding() {
        let x = Array2::<f64>::ones((10, 3));
        let m = KMeansParams::new(3).fit(x.view()).unwrap();
        assert_eq!(m.labels.len(), 10);
        assert!(m.inertia.abs() < 1e-12);
        assert!(m.centroids.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn k_zero_is_rejected() {
        let x = Array2::<f64>::ones((4, 2));
        assert!(matches!(
            KMeansParams::new(0).fit(x.view()),
            Err(ClusterError::InvalidK { .. })
        ));
    }

    #[test]
    fn nan_is_rejected() {
        let mut x = Array2::<f64>::ones((4, 2));
        x[(2, 1)] = f64::NAN;
        assert_eq!(
            KMeansParams::new(2).fit(x.view()).unwrap_err(),
            ClusterError::NonFinite { row: 2, col: 1 }
        );
    }

    #[test]
    fn hamerly_equals_plain_lloyd() {
        for (n, d, k, spread, seed) in [
            (500, 4, 6, 3.0, 1u64),
            (2000, 20, 25, 6.0, 2),
            (300, 2, 3, 0.5, 3),
        ] {
            let (x, _) = blobs(n, d, k, spread, seed);
            let norms = row_norms_sq(x.view());
            let init = kmeans_plus_plus(x.view(), &norms, k, &mut ChaCha8Rng::seed_from_u64(seed));
            let tol = 1e-4 * mean_variance(x.view());
            let fast = lloyd(x.view(), &norms, init.clone(), 300, tol);
            let plain = lloyd_plain(x.view(), &norms, init, 300, tol);
            assert_eq!(fast.labels, plain.labels);
            assert_eq!(fast.n_iter, plain.n_iter);
            assert!((fast.inertia - plain.inertia).abs() <= 1e-9 * plain.inertia.max(1.0));
        }
    }

    #[test]
    fn lloyd_step_matches_naive_assignment() {
        let (x, _) = blobs(500, 7, 4, 2.0, 11);
        let norms = row_norms_sq(x.view());
        let centers = x.slice(s![0..4, ..]).to_owned();
        let (labels, _) = assign(x.view(), &norms, centers.view());
        for (i, row) in x.rows().into_iter().enumerate() {
            let naive = (0..4)
                .min_by(|&a, &b| {
                    let da: f64 = (&row - &centers.row(a)).mapv(|v| v * v).sum();
                    let db: f64 = (&row - &centers.row(b)).mapv(|v| v * v).sum();
                    da.total_cmp(&db)
                })
                .unwrap();
            assert_eq!(labels[i], naive);
        }
    }
}
