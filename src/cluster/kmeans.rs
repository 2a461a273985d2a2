//! K-means: k-means++ seeding, Lloyd iterations, `n_init` restarts keeping the lowest inertia.
//!
//! The procedure follows scikit-learn's `KMeans(algorithm="lloyd")` step for step (greedy
//! k-means++ with `2 + ln k` local trials, tolerance relative to the mean feature variance,
//! strict convergence when labels stop changing, relocation of empty clusters to the farthest
//! points) so that results are comparable with the thesis, which used scikit-learn. The
//! distances are matrix products per block of rows ([`super::dense`]); blocks run in parallel.
//!
//! Three things make it fast without changing what it computes:
//! - the restarts are seeded in lockstep, so one pass over the data measures the candidates of
//!   all of them ([`kmeans_plus_plus_batch`]);
//! - Lloyd iterations keep Hamerly's bounds and skip points that cannot change cluster;
//! - distances are computed in single precision by default ([`Precision`]) on centred data;
//!   the centroids and the inertia reported are recomputed in double precision from the data.

use ndarray::{Array1, Array2, ArrayView2, Axis};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::ClusterError;
use super::dense::{
    ROW_BLOCK, Real, add_rows_by_label, dot, labelled_sq_dist_sum, nearest_two_rows,
    neg_two_dots_into, row_norms_sq, simd_kernel, sq_distances_into,
};
use crate::work::{Cost, Interrupted, Stop};

/// Floating-point precision of the distance computations (the data and the results stay in
/// double precision).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Precision {
    /// `f32` products on mean-centred data: twice the arithmetic rate and half the memory
    /// traffic. Assignments can differ from `f64` only between centres whose distances agree
    /// to about seven digits, which changes the inertia by far less than a restart does.
    #[default]
    Single,
    /// `f64` everywhere, for bit-for-bit comparisons with a double-precision reference.
    Double,
}

impl Precision {
    pub fn parse(name: &str) -> Option<Precision> {
        match name {
            "single" | "f32" => Some(Precision::Single),
            "double" | "f64" => Some(Precision::Double),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Precision::Single => "single",
            Precision::Double => "double",
        }
    }
}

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
    /// Precision of the distance computations. Default single.
    pub precision: Precision,
}

/// A fitted K-means model.
#[derive(Debug, Clone)]
pub struct KMeans {
    /// `k x n_features` cluster centres: the means of their clusters.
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
            precision: Precision::default(),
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
        self.fit_until(data, &Stop::never())
    }

    /// [`KMeansParams::fit`], checking `stop` between seeding steps and Lloyd iterations.
    pub fn fit_until(&self, data: ArrayView2<f64>, stop: &Stop) -> Result<KMeans, ClusterError> {
        self.check(data)?;
        let best = self
            .runs(data, None, stop)?
            .into_iter()
            .reduce(|best, run| {
                if run.inertia < best.inertia {
                    run
                } else {
                    best
                }
            })
            .ok_or(ClusterError::param("n_init", "at least 1", 0))?;
        Ok(best)
    }

    /// Peak memory and arithmetic of a fit on `n` rows of `d` features (an upper bound on
    /// memory; the arithmetic of the seeding and of one Lloyd iteration per restart, the
    /// least the fit will do).
    pub fn cost(&self, n: usize, d: usize) -> Cost {
        let (n, d, k, r) = (n as f64, d as f64, self.k as f64, self.n_init as f64);
        let t = match self.precision {
            Precision::Single => 4,
            Precision::Double => 8,
        };
        let trials = 2.0 + k.ln().max(0.0).floor();
        let threads = rayon::current_num_threads() as f64;
        // The centred copy in f64 and the working copy, norms, every restart's centres.
        let data = Cost::values(n * d, 8)
            .plus(Cost::values(n * d + n, t))
            .plus(Cost::values(r * k * d, t));
        // Seeding: closest distances of a group of restarts and one step's candidates
        // (bounded by SEEDING_BATCH_VALUES), cumulative sums.
        let group = (SEEDING_BATCH_VALUES as f64 / (n * trials).max(1.0))
            .floor()
            .clamp(1.0, r);
        let seeding = Cost::values(n * group * (1.0 + trials) + n, t)
            .plus(Cost::values(
                (n * group * trials).min(SEEDING_BATCH_VALUES as f64),
                t,
            ))
            .plus(Cost::flops(2.0 * n * d * k * trials * r));
        // Lloyd: labels, bounds, moved rows, per-thread products of a row block and of a
        // block of centres, sums in f64; labels of every restart are kept to the end.
        let lloyd = Cost::values(n * 3.0, 8)
            .plus(Cost::values(n * 2.0, t))
            .plus(Cost::values(
                threads * (ROW_BLOCK as f64 + CENTRE_BLOCK as f64) * k,
                t,
            ))
            .plus(Cost::values(k * d * 2.0, 8))
            .plus(Cost::flops(2.0 * n * d * k * r + 2.0 * k * k * d * r));
        let results = Cost::values(r * (n + k * d), 8);
        data.plus(results).plus(seeding.then(lloyd))
    }

    /// The k-means++ centres every restart of [`KMeansParams::fit`] starts Lloyd from, in the
    /// data's coordinates (exact data rows up to the rounding of the working precision).
    /// With [`KMeansParams::fit_from`] this lets another implementation be compared from the
    /// very same starts, which isolates the Lloyd iterations from the luck of the seeding.
    pub fn initial_centers(&self, data: ArrayView2<f64>) -> Result<Vec<Array2<f64>>, ClusterError> {
        self.check(data)?;
        let mean = data.mean_axis(Axis(0)).expect("non-empty data");
        let centred = &data - &mean;
        let scale = working_scale(centred.view());
        let never = Stop::never();
        let seeds: Vec<Array2<f64>> = match self.precision {
            Precision::Single => {
                let work = centred.mapv(|v| (v * scale) as f32);
                self.seeds(work.view(), &row_norms_sq(work.view()), &never)?
                    .into_iter()
                    .map(|c| c.mapv(|v| f64::from(v) / scale))
                    .collect()
            }
            Precision::Double => {
                let work = centred.mapv(|v| v * scale);
                self.seeds(work.view(), &row_norms_sq(work.view()), &never)?
                    .into_iter()
                    .map(|c| c.mapv(|v| v / scale))
                    .collect()
            }
        };
        Ok(seeds.into_iter().map(|c| c + &mean).collect())
    }

    /// Lloyd iterations from each of `starts` (`k x n_features` each), one model per start;
    /// `n_init` and `seed` are not used.
    pub fn fit_from(
        &self,
        data: ArrayView2<f64>,
        starts: &[Array2<f64>],
    ) -> Result<Vec<KMeans>, ClusterError> {
        self.check(data)?;
        if starts.is_empty() {
            return Err(ClusterError::param("starts", "at least one", 0));
        }
        if let Some(bad) = starts.iter().find(|c| c.dim() != (self.k, data.ncols())) {
            return Err(ClusterError::param(
                "starts",
                "k x n_features each",
                format!("{} x {}", bad.nrows(), bad.ncols()),
            ));
        }
        if starts.iter().any(|c| c.iter().any(|v| !v.is_finite())) {
            return Err(ClusterError::param(
                "starts",
                "finite",
                "a non-finite value",
            ));
        }
        self.runs(data, Some(starts), &Stop::never())
    }

    /// Every restart, from `starts` or else from k-means++, with centroids and inertia in
    /// double precision. Centring first: distances do not change under translation, and it
    /// keeps the expansion |x|^2 + |c|^2 - 2 x.c from cancelling catastrophically in single
    /// precision.
    ///
    /// The working copy is also scaled by a power of two so that its largest magnitude is
    /// near one: exact (only the exponent changes), invisible to the assignments, and it
    /// keeps squared distances of data near [`super::MAX_ABS_VALUE`] from overflowing `f32`
    /// (and of tiny data from underflowing it).
    fn runs(
        &self,
        data: ArrayView2<f64>,
        starts: Option<&[Array2<f64>]>,
        stop: &Stop,
    ) -> Result<Vec<KMeans>, ClusterError> {
        let Some(mean) = data.mean_axis(Axis(0)) else {
            return Err(ClusterError::EmptyData);
        };
        let centred = &data - &mean;
        let scale = working_scale(centred.view());
        let starts: Option<Vec<Array2<f64>>> =
            starts.map(|s| s.iter().map(|c| (c - &mean) * scale).collect());
        let runs = match self.precision {
            Precision::Single => {
                let starts = starts.map(|s| s.iter().map(|c| c.mapv(|v| v as f32)).collect());
                self.restarts(centred.mapv(|v| (v * scale) as f32).view(), starts, stop)?
            }
            Precision::Double => self.restarts(centred.mapv(|v| v * scale).view(), starts, stop)?,
        };
        Ok(runs
            .into_iter()
            .map(|(labels, n_iter)| {
                let centroids = cluster_means(data, &labels, self.k);
                let inertia = exact_inertia(data, centroids.view(), &labels);
                KMeans {
                    centroids,
                    labels,
                    inertia,
                    n_iter,
                }
            })
            .collect())
    }

    /// The k-means++ centres of every restart, computed in `T` on centred data.
    fn seeds<T: Real>(
        &self,
        data: ArrayView2<T>,
        norms: &Array1<T>,
        stop: &Stop,
    ) -> Result<Vec<Array2<T>>, Interrupted> {
        // One generator per restart, derived from the seed: restarts are independent of each
        // other and of the thread count.
        let mut rngs: Vec<ChaCha8Rng> = (0..self.n_init)
            .map(|init| {
                let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
                rng.set_stream(init as u64);
                rng
            })
            .collect();
        kmeans_plus_plus_batch_until(data, norms, self.k, &mut rngs, stop)
    }

    /// Labels and iteration counts of every restart, computed in `T`, from `starts` or else
    /// from k-means++.
    fn restarts<T: Real>(
        &self,
        data: ArrayView2<T>,
        starts: Option<Vec<Array2<T>>>,
        stop: &Stop,
    ) -> Result<Vec<(Vec<usize>, usize)>, Interrupted> {
        // The kernels read rows as slices; a copy only if the caller's layout is not row-major.
        let data = data.as_standard_layout();
        let data = data.view();
        let norms = row_norms_sq(data);
        let tol = T::of(self.tol * mean_variance(data));
        let starts = match starts {
            Some(s) => s,
            None => self.seeds(data, &norms, stop)?,
        };
        starts
            .into_iter()
            .map(|centers| {
                let run = lloyd(data, &norms, centers, self.max_iter, tol, stop)?;
                Ok((run.labels, run.n_iter))
            })
            .collect()
    }
}

/// Mean over features of the (population) variance.
fn mean_variance<T: Real>(data: ArrayView2<T>) -> f64 {
    let n = data.nrows() as f64;
    let d = data.ncols();
    let mut sum = vec![0.0f64; d];
    let mut sum_sq = vec![0.0f64; d];
    for row in data.rows() {
        for ((s, q), &v) in sum.iter_mut().zip(&mut sum_sq).zip(row) {
            let v = v.f64();
            *s += v;
            *q += v * v;
        }
    }
    let total: f64 = sum
        .iter()
        .zip(&sum_sq)
        .map(|(s, q)| (q / n - (s / n) * (s / n)).max(0.0))
        .sum();
    total / d.max(1) as f64
}

/// The result of Lloyd iterations in the working precision.
struct LloydRun<T> {
    labels: Vec<usize>,
    #[cfg_attr(not(test), allow(dead_code))]
    centers: Array2<T>,
    n_iter: usize,
}

/// Greedy k-means++ (Arthur and Vassilvitskii 2007, with scikit-learn's `2 + ln k` candidate
/// trials per centre): each new centre is the best, by resulting potential, of a few points
/// drawn with probability proportional to their squared distance to the chosen centres.
pub fn kmeans_plus_plus<T: Real>(
    data: ArrayView2<T>,
    norms: &Array1<T>,
    k: usize,
    rng: &mut ChaCha8Rng,
) -> Array2<T> {
    kmeans_plus_plus_batch(data, norms, k, std::slice::from_mut(rng))
        .pop()
        .unwrap_or_else(|| Array2::zeros((0, data.ncols())))
}

/// Largest distance matrix one batched seeding step may hold (rows x candidates), in values.
const SEEDING_BATCH_VALUES: usize = 32 << 20;

/// Data rows per product in seeding: larger than [`ROW_BLOCK`] because the other side (the
/// candidates) is narrow, and the product runs faster on tall blocks.
const SEEDING_ROW_BLOCK: usize = 1024;

/// k-means++ for several restarts at once, one generator each; the result for each generator
/// is exactly what [`kmeans_plus_plus`] alone would give.
///
/// Seeding is bound by the products: each step measures a handful of candidates per restart
/// against every row (10 restarts x 6 trials = 60 columns on 256-d data). Running the
/// restarts in lockstep makes that one product with 60 columns per step instead of ten with
/// six, which `gemm` runs far closer to its peak. (Triangle-inequality pruning of points,
/// after Raff 2021, was tried and pruned nothing on 256- and 1280-dimensional data, where a
/// cluster's radius exceeds half the distance between centres.)
///
/// Layouts, point-major so that the loops over restarts and candidates are contiguous:
/// `closest[x * r + i]` is row x's squared distance to restart i's nearest centre, and the
/// candidates of a step are numbered `t * r + i` (trial t of restart i).
pub fn kmeans_plus_plus_batch<T: Real>(
    data: ArrayView2<T>,
    norms: &Array1<T>,
    k: usize,
    rngs: &mut [ChaCha8Rng],
) -> Vec<Array2<T>> {
    match kmeans_plus_plus_batch_until(data, norms, k, rngs, &Stop::never()) {
        Ok(centers) => centers,
        Err(_) => unreachable!("Stop::never() does not interrupt"),
    }
}

/// [`kmeans_plus_plus_batch`], checking `stop` before each new centre.
pub fn kmeans_plus_plus_batch_until<T: Real>(
    data: ArrayView2<T>,
    norms: &Array1<T>,
    k: usize,
    rngs: &mut [ChaCha8Rng],
    stop: &Stop,
) -> Result<Vec<Array2<T>>, Interrupted> {
    let (n, d) = data.dim();
    let trials = 2 + (k as f64).ln() as usize;
    let per_group = (SEEDING_BATCH_VALUES / (n * trials).max(1)).max(1);
    let mut out = Vec::with_capacity(rngs.len());
    for group in rngs.chunks_mut(per_group) {
        let r = group.len();
        let mut centers = vec![Array2::<T>::zeros((k, d)); r];
        let firsts: Vec<usize> = group.iter_mut().map(|rng| rng.random_range(0..n)).collect();
        let mut closest = distances_to(data, norms, data.select(Axis(0), &firsts).view());
        for (i, &f) in firsts.iter().enumerate() {
            centers[i].row_mut(0).assign(&data.row(f));
        }
        let mut potential: Vec<T> = (0..r)
            .map(|i| {
                closest
                    .column(i)
                    .iter()
                    .copied()
                    .fold(T::zero(), |a, v| a + v)
            })
            .collect();
        let mut candidates = vec![0usize; r * trials];
        for c in 1..k {
            stop.check()?;
            for (i, rng) in group.iter_mut().enumerate() {
                let cumulative = cumsum(closest.column(i).iter().copied());
                for t in 0..trials {
                    let target = T::of(rng.random::<f64>()) * potential[i];
                    candidates[t * r + i] = cumulative.partition_point(|&v| v < target).min(n - 1);
                }
            }
            let dist = distances_to(data, norms, data.select(Axis(0), &candidates).view());
            let pots = candidate_potentials(
                dist.as_slice().expect("standard layout"),
                closest.as_slice().expect("standard layout"),
                r,
                trials,
            );
            let mut chosen = vec![0usize; r];
            for i in 0..r {
                let (best, best_pot) =
                    (0..trials)
                        .map(|t| (t, pots[t * r + i]))
                        .fold(
                            (0, T::infinity()),
                            |acc, x| if x.1 < acc.1 { x } else { acc },
                        );
                chosen[i] = best * r + i;
                potential[i] = best_pot;
                centers[i]
                    .row_mut(c)
                    .assign(&data.row(candidates[chosen[i]]));
            }
            lower_closest(
                closest.as_slice_mut().expect("standard layout"),
                dist.as_slice().expect("standard layout"),
                dist.ncols(),
                &chosen,
            );
        }
        out.extend(centers);
    }
    Ok(out)
}

/// The power of two that brings the largest magnitude of `data` near one (1 for all-zero
/// data): see [`KMeansParams::fit`]'s working copy.
fn working_scale(data: ArrayView2<f64>) -> f64 {
    let max = data.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    if max > 0.0 && max.is_finite() {
        // 2^-e with 2^e the power of two nearest max; clamped so the factor itself is finite.
        (-max.log2().round()).clamp(-1000.0, 1000.0).exp2()
    } else {
        1.0
    }
}

simd_kernel! {
    /// Potential of every candidate: `sum_x min(dist[x, j], closest[x, restart of j])`,
    /// summed over the rows in index order (as a lone seeding does, so that both choose
    /// identically) and vectorised across candidates.
    fn candidate_potentials<T: Real>(dist: &[T], closest: &[T], r: usize, trials: usize) -> Vec<T> {
        let width = r * trials;
        let mut pots = vec![T::zero(); width];
        for (row, cl) in dist.chunks_exact(width).zip(closest.chunks_exact(r)) {
            for (pot, dv) in pots.chunks_exact_mut(r).zip(row.chunks_exact(r)) {
                for ((p, &dv), &c) in pot.iter_mut().zip(dv).zip(cl) {
                    *p += if dv < c { dv } else { c };
                }
            }
        }
        pots
    }
}

simd_kernel! {
    /// `closest[x, i] = min(closest[x, i], dist[x, chosen[i]])` for every row x and restart i
    /// (`closest` is `n x r`, `dist` is `n x width`, both row-major).
    fn lower_closest<T: Real>(closest: &mut [T], dist: &[T], width: usize, chosen: &[usize]) {
        let r = chosen.len();
        if r == 0 || width == 0 {
            return;
        }
        for (cl, row) in closest.chunks_exact_mut(r).zip(dist.chunks_exact(width)) {
            for (c, &j) in cl.iter_mut().zip(chosen) {
                let v = row[j];
                *c = if v < *c { v } else { *c };
            }
        }
    }
}

fn sq_dist<T: Real>(a: ndarray::ArrayView1<T>, b: ndarray::ArrayView1<T>) -> T {
    a.iter().zip(b).map(|(&x, &y)| (x - y) * (x - y)).sum()
}

fn cumsum<T: Real>(values: impl Iterator<Item = T>) -> Vec<T> {
    let mut acc = T::zero();
    values
        .map(|v| {
            acc += v;
            acc
        })
        .collect()
}

/// `n x m` squared distances from every row of `data` to every row of `points`, row-major:
/// each data row's distances to the points are contiguous.
fn distances_to<T: Real>(
    data: ArrayView2<T>,
    norms: &Array1<T>,
    points: ArrayView2<T>,
) -> Array2<T> {
    let p_norms = row_norms_sq(points);
    let p_norms = p_norms.as_slice().expect("contiguous");
    let mut out = Array2::<T>::zeros((data.nrows(), points.nrows()));
    let norms = norms.as_slice().expect("contiguous norms");
    out.axis_chunks_iter_mut(Axis(0), SEEDING_ROW_BLOCK)
        .into_par_iter()
        .enumerate()
        .for_each(|(b, block)| {
            let start = b * SEEDING_ROW_BLOCK;
            let rows = data.slice(ndarray::s![start..start + block.nrows(), ..]);
            sq_distances_into(rows, &norms[start..], points, p_norms, block);
        });
    out
}

/// Nearest centre of every row and the squared distance to it.
pub fn assign<T: Real>(
    data: ArrayView2<T>,
    norms: &Array1<T>,
    centers: ArrayView2<T>,
) -> (Vec<usize>, Vec<T>) {
    let all: Vec<usize> = (0..data.nrows()).collect();
    let c_norms = row_norms_sq(centers);
    assign_two(
        data,
        norms,
        centers,
        c_norms.as_slice().expect("contiguous"),
        &all,
    )
    .into_iter()
    .map(|(_, label, b)| (label, b.upper * b.upper))
    .unzip()
}

/// Per-cluster sums of the rows and counts of a labelling. The sums are kept in `f64`
/// whatever the working precision, so that Lloyd can update them by the rows that changed
/// cluster (usually a few percent after the first iterations, see [`lloyd`]) instead of
/// summing all rows again, with a drift far below one rounding of `f32`.
#[derive(Clone)]
struct ClusterSums {
    sums: Array2<f64>,
    counts: Vec<usize>,
}

impl ClusterSums {
    /// Sums from scratch, reduced over row blocks in parallel.
    fn of<T: Real>(data: ArrayView2<T>, labels: &[usize], k: usize) -> Self {
        let d = data.ncols();
        let block = ROW_BLOCK * 4;
        let (sums, counts) = data
            .axis_chunks_iter(Axis(0), block)
            .into_par_iter()
            .enumerate()
            .map(|(b, rows)| {
                let mut sums = Array2::<f64>::zeros((k, d));
                let mut counts = vec![0usize; k];
                let start = b * block;
                let rows = rows.as_standard_layout();
                add_rows_by_label(
                    rows.as_slice().expect("standard layout"),
                    &labels[start..start + rows.nrows()],
                    sums.as_slice_mut().expect("standard layout"),
                    &mut counts,
                );
                (sums, counts)
            })
            .reduce(
                || (Array2::<f64>::zeros((k, d)), vec![0usize; k]),
                |(mut sa, mut ca), (sb, cb)| {
                    sa += &sb;
                    ca.iter_mut().zip(cb).for_each(|(a, b)| *a += b);
                    (sa, ca)
                },
            );
        ClusterSums { sums, counts }
    }

    /// Moves one row from cluster `from` to cluster `to`.
    fn move_row<T: Real>(&mut self, row: ndarray::ArrayView1<T>, from: usize, to: usize) {
        self.counts[from] -= 1;
        self.counts[to] += 1;
        let d = self.sums.ncols();
        let sums = self.sums.as_slice_mut().expect("standard layout");
        for (j, &v) in row.iter().enumerate() {
            sums[from * d + j] -= v.f64();
            sums[to * d + j] += v.f64();
        }
    }

    /// The means, in `T` (an empty cluster keeps a zero centre).
    fn means<T: Real>(&self) -> Array2<T> {
        let mut out = Array2::<T>::zeros(self.sums.dim());
        for ((mut o, s), &c) in out
            .rows_mut()
            .into_iter()
            .zip(self.sums.rows())
            .zip(&self.counts)
        {
            if c > 0 {
                let c = c as f64;
                o.zip_mut_with(&s, |o, &s| *o = T::of(s / c));
            }
        }
        out
    }
}

/// Means of the clusters (an empty cluster keeps a zero centre).
fn cluster_means<T: Real>(data: ArrayView2<T>, labels: &[usize], k: usize) -> Array2<T> {
    ClusterSums::of(data, labels, k).means()
}

/// New centres as cluster means; an empty cluster takes the row farthest from its centre (and
/// that row leaves its old cluster), as scikit-learn does. The relocation changes the centres
/// only: `sums` stays the sums of `labels`.
fn update_centers<T: Real>(
    data: ArrayView2<T>,
    labels: &[usize],
    sums: &ClusterSums,
    dists: impl FnOnce() -> Vec<T>,
) -> Array2<T> {
    let k = sums.counts.len();
    let empty: Vec<usize> = (0..k).filter(|&j| sums.counts[j] == 0).collect();
    if empty.is_empty() {
        return sums.means();
    }
    let mut sums = sums.clone();
    let dists = dists();
    let mut far: Vec<usize> = (0..data.nrows()).collect();
    far.sort_by(|&a, &b| {
        dists[b]
            .partial_cmp(&dists[a])
            .unwrap_or(std::cmp::Ordering::Equal)
    });
    for (&j, &i) in empty.iter().zip(&far) {
        let old = labels[i];
        if sums.counts[old] > 1 {
            sums.move_row(data.row(i), old, j);
        } else {
            // The row is its cluster's only member: the cluster keeps it and the empty one
            // takes a copy (as scikit-learn does).
            sums.sums
                .row_mut(j)
                .zip_mut_with(&data.row(i), |s, &v| *s = v.f64());
            sums.counts[j] = 1;
        }
    }
    sums.means()
}

/// Plain Lloyd iterations from `centers` until labels stop changing, the centre shift falls
/// under `tol`, or `max_iter` is reached: the reference that [`lloyd`] must reproduce.
#[cfg(test)]
fn lloyd_plain<T: Real>(
    data: ArrayView2<T>,
    norms: &Array1<T>,
    mut centers: Array2<T>,
    max_iter: usize,
    tol: T,
) -> LloydRun<T> {
    let k = centers.nrows();
    let mut labels_old: Vec<usize> = Vec::new();
    let mut labels = Vec::new();
    let mut strict = false;
    let mut n_iter = 0;
    for it in 0..max_iter {
        n_iter = it + 1;
        let (l, dists) = assign(data, norms, centers.view());
        labels = l;
        let sums = ClusterSums::of(data, &labels, k);
        let new_centers = update_centers(data, &labels, &sums, || dists);
        let shift: T = (&new_centers - &centers).mapv(|v| v * v).sum();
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
    LloydRun {
        labels,
        centers,
        n_iter,
    }
}

/// Bounds of Hamerly's algorithm for one point: an upper bound on the distance to its
/// centre and a lower bound on the distance to every other centre (not squared).
#[derive(Clone, Copy)]
struct Bounds<T> {
    upper: T,
    lower: T,
}

/// Nearest and second-nearest centre of each of `points` (ascending row indices), with their
/// distances, by blocked matrix products over the rows.
fn assign_two<T: Real>(
    data: ArrayView2<T>,
    norms: &Array1<T>,
    centers: ArrayView2<T>,
    c_norms: &[T],
    points: &[usize],
) -> Vec<(usize, usize, Bounds<T>)> {
    let k = centers.nrows();
    points
        .par_chunks(ROW_BLOCK)
        .flat_map_iter(|chunk| {
            let mut dots = Array2::<T>::zeros((chunk.len(), k));
            // `points` is ascending: a chunk without gaps is a slice of the data, no copy.
            let (first, last) = (chunk[0], chunk[chunk.len() - 1]);
            if last - first + 1 == chunk.len() {
                let rows = data.slice(ndarray::s![first..=last, ..]);
                neg_two_dots_into(rows, centers, dots.view_mut());
            } else {
                let rows = data.select(Axis(0), chunk);
                neg_two_dots_into(rows.view(), centers, dots.view_mut());
            }
            let dots = dots.as_slice().expect("standard layout");
            let x_norms: Vec<T> = chunk.iter().map(|&x| norms[x]).collect();
            let mut nearest = Vec::with_capacity(chunk.len());
            nearest_two_rows(dots, &x_norms, c_norms, &mut nearest);
            chunk
                .iter()
                .zip(nearest)
                .map(|(&x, (best, bd, second))| {
                    let bounds = Bounds {
                        upper: bd.sqrt(),
                        lower: second.sqrt(),
                    };
                    (x, best, bounds)
                })
                .collect::<Vec<_>>()
        })
        .collect()
}

/// Half the distance from each centre to its nearest other centre: a point closer than that
/// to its centre cannot be closer to any other.
///
/// Computed for blocks of [`CENTRE_BLOCK`] centres at a time, so that memory stays
/// `CENTRE_BLOCK x k` per thread instead of `k x k` (20 GB at k = 50,000).
fn half_separation<T: Real>(centers: ArrayView2<T>, c_norms: &[T]) -> Vec<T> {
    let k = centers.nrows();
    (0..k)
        .step_by(CENTRE_BLOCK)
        .collect::<Vec<_>>()
        .into_par_iter()
        .flat_map_iter(|start| {
            let end = (start + CENTRE_BLOCK).min(k);
            let mut d = Array2::<T>::zeros((end - start, k));
            sq_distances_into(
                centers.slice(ndarray::s![start..end, ..]),
                &c_norms[start..end],
                centers,
                c_norms,
                d.view_mut(),
            );
            d.rows()
                .into_iter()
                .enumerate()
                .map(|(r, row)| {
                    let j = start + r;
                    let nearest = row
                        .iter()
                        .enumerate()
                        .filter(|&(i, _)| i != j)
                        .fold(T::infinity(), |m, (_, &v)| m.min(v));
                    T::of(0.5) * nearest.sqrt()
                })
                .collect::<Vec<_>>()
        })
        .collect()
}

/// Centres per block of [`half_separation`].
const CENTRE_BLOCK: usize = 256;

/// Lloyd iterations from `centers` until labels stop changing, the centre shift falls under
/// `tol`, or `max_iter` is reached, with the stopping rules of scikit-learn.
///
/// Hamerly's algorithm (2010, "Making k-means even faster") gives the same assignments as
/// plain Lloyd while skipping most distance computations: bounds kept per point move with the
/// centres, and only points whose bounds overlap are compared with all centres.
fn lloyd<T: Real>(
    data: ArrayView2<T>,
    norms: &Array1<T>,
    mut centers: Array2<T>,
    max_iter: usize,
    tol: T,
    stop: &Stop,
) -> Result<LloydRun<T>, Interrupted> {
    let (n, k) = (data.nrows(), centers.nrows());
    if !centers.is_standard_layout() {
        centers = centers.as_standard_layout().into_owned();
    }
    let mut labels = vec![0usize; n];
    let mut bounds = vec![
        Bounds {
            upper: T::infinity(),
            lower: T::zero()
        };
        n
    ];
    let mut sums: Option<ClusterSums> = None;
    let mut labels_old: Vec<usize> = Vec::new();
    let mut strict = false;
    let mut n_iter = 0;
    for it in 0..max_iter {
        stop.check()?;
        n_iter = it + 1;
        let c_norms = row_norms_sq(centers.view());
        let c_norms = c_norms.as_slice().expect("contiguous");
        let half = half_separation(centers.view(), c_norms);
        let (data_rows, center_rows) = (
            data.as_slice().expect("standard layout"),
            centers.as_slice().expect("standard layout"),
        );
        let d = data.ncols();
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
                let dot = dot(
                    &data_rows[x * d..(x + 1) * d],
                    &center_rows[a * d..(a + 1) * d],
                );
                b.upper = (norms[x] + c_norms[a] - T::of(2.0) * dot)
                    .max(T::zero())
                    .sqrt();
                (b.upper > m).then_some(x)
            })
            .collect();
        let mut moved = Vec::new();
        for (x, label, b) in assign_two(data, norms, centers.view(), c_norms, &unsure) {
            if labels[x] != label {
                moved.push((x, labels[x], label));
            }
            labels[x] = label;
            bounds[x] = b;
        }
        // Summing all rows again costs a pass over the data; updating by the moved rows costs
        // two row operations each, cheaper while fewer than about a quarter moved.
        match sums.as_mut() {
            Some(sums) if moved.len() < n / 4 => {
                for &(x, from, to) in &moved {
                    sums.move_row(data.row(x), from, to);
                }
            }
            _ => sums = Some(ClusterSums::of(data, &labels, k)),
        }
        let exact_dists = || assign(data, norms, centers.view()).1;
        let new_centers = update_centers(
            data,
            &labels,
            sums.as_ref().expect("set above"),
            exact_dists,
        );
        let moves: Vec<T> = (0..k)
            .map(|j| sq_dist(new_centers.row(j), centers.row(j)).sqrt())
            .collect();
        let shift: T = moves.iter().map(|&m| m * m).sum();
        centers = new_centers;
        let (first, second) = two_largest(&moves);
        bounds
            .par_iter_mut()
            .zip(labels.par_iter())
            .for_each(|(b, &a)| {
                b.upper += moves[a];
                b.lower -= if a == first.1 { second } else { first.0 };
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
    Ok(LloydRun {
        labels,
        centers,
        n_iter,
    })
}

/// The largest value with its index, and the second largest value.
fn two_largest<T: Real>(values: &[T]) -> ((T, usize), T) {
    let mut first = (T::neg_infinity(), usize::MAX);
    let mut second = T::neg_infinity();
    for (i, &v) in values.iter().enumerate() {
        if v > first.0 {
            second = first.0;
            first = (v, i);
        } else if v > second {
            second = v;
        }
    }
    (first, second.max(T::zero()))
}

/// Inertia computed directly as sums of squared differences (the product expansion used for
/// the assignment loses digits when points sit close to their centre).
pub fn exact_inertia(data: ArrayView2<f64>, centers: ArrayView2<f64>, labels: &[usize]) -> f64 {
    let centers = centers.as_standard_layout();
    data.axis_chunks_iter(Axis(0), ROW_BLOCK)
        .into_par_iter()
        .enumerate()
        .map(|(b, rows)| {
            let start = b * ROW_BLOCK;
            let rows = rows.as_standard_layout();
            labelled_sq_dist_sum(
                rows.as_slice().expect("standard layout"),
                centers.as_slice().expect("standard layout"),
                &labels[start..start + rows.nrows()],
            )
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
    fn fit_is_the_best_run_from_its_own_initial_centers() {
        let (x, _) = blobs(400, 6, 8, 2.0, 5);
        for precision in [Precision::Single, Precision::Double] {
            let p = KMeansParams {
                seed: 3,
                n_init: 4,
                precision,
                ..KMeansParams::new(8)
            };
            let starts = p.initial_centers(x.view()).unwrap();
            assert_eq!(starts.len(), 4);
            // k-means++ picks data points.
            for c in starts[0].rows() {
                let nearest = x
                    .rows()
                    .into_iter()
                    .map(|r| sq_dist(r, c))
                    .fold(f64::INFINITY, f64::min);
                assert!(
                    nearest < 1e-9,
                    "{precision:?}: start {nearest} from the data"
                );
            }
            let runs = p.fit_from(x.view(), &starts).unwrap();
            let best = runs.iter().map(|r| r.inertia).fold(f64::INFINITY, f64::min);
            let fitted = p.fit(x.view()).unwrap();
            assert_eq!(best, fitted.inertia, "{precision:?}");
        }
    }

    #[test]
    fn fit_from_rejects_malformed_starts() {
        let (x, _) = blobs(50, 3, 2, 1.0, 1);
        let p = KMeansParams::new(2);
        let wrong = vec![Array2::<f64>::zeros((3, 3))];
        assert!(p.fit_from(x.view(), &wrong).is_err());
        assert!(p.fit_from(x.view(), &[]).is_err());
        let mut nan = Array2::<f64>::zeros((2, 3));
        nan[(0, 0)] = f64::NAN;
        assert!(p.fit_from(x.view(), &[nan]).is_err());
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
    fn batched_seeding_equals_lone_seedings() {
        let (x, _) = blobs(700, 6, 9, 2.0, 5);
        let norms = row_norms_sq(x.view());
        let mut rngs: Vec<ChaCha8Rng> =
            (0..4).map(|i| ChaCha8Rng::seed_from_u64(100 + i)).collect();
        let batch = kmeans_plus_plus_batch(x.view(), &norms, 9, &mut rngs);
        for (i, centers) in batch.iter().enumerate() {
            let lone = kmeans_plus_plus(
                x.view(),
                &norms,
                9,
                &mut ChaCha8Rng::seed_from_u64(100 + i as u64),
            );
            assert_eq!(centers, &lone, "restart {i}");
        }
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
            let fast = lloyd(x.view(), &norms, init.clone(), 300, tol, &Stop::never()).unwrap();
            let plain = lloyd_plain(x.view(), &norms, init, 300, tol);
            assert_eq!(fast.labels, plain.labels);
            assert_eq!(fast.n_iter, plain.n_iter);
            // Equal up to the rounding of the sums, which Lloyd updates by the moved rows.
            let gap = (&fast.centers - &plain.centers).mapv(f64::abs);
            assert!(gap.iter().all(|&g| g < 1e-12), "centres differ by {gap}");
        }
    }

    #[test]
    fn lloyd_step_matches_naive_assignment() {
        let (x, _) = blobs(500, 7, 4, 2.0, 11);
        let norms = row_norms_sq(x.view());
        let centers = x.slice(ndarray::s![0..4, ..]).to_owned();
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

    #[test]
    fn single_and_double_precision_agree() {
        // A large offset would wreck the single-precision expansion without centring.
        let (mut x, truth) = blobs(1500, 12, 8, 1.0, 21);
        x += 1.0e4;
        let run = |precision| {
            KMeansParams {
                seed: 5,
                precision,
                ..KMeansParams::new(8)
            }
            .fit(x.view())
            .unwrap()
        };
        let (single, double) = (run(Precision::Single), run(Precision::Double));
        assert!(
            (single.inertia - double.inertia).abs() <= 1e-6 * double.inertia,
            "{} vs {}",
            single.inertia,
            double.inertia
        );
        assert_eq!(crate::metrics::adjusted_rand(&truth, &single.labels), 1.0);
        assert_eq!(Precision::parse(single_name()), Some(Precision::Single));
    }

    fn single_name() -> &'static str {
        Precision::Single.name()
    }
}
