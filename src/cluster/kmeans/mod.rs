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
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

mod lloyd;
mod seeding;

pub use lloyd::{assign, exact_inertia};
pub use seeding::{kmeans_plus_plus, kmeans_plus_plus_batch, kmeans_plus_plus_batch_until};

use super::ClusterError;
use super::dense::{ROW_BLOCK, Real, row_norms_sq};
use crate::work::{Cost, Interrupted, Stop};
use lloyd::{CENTRE_BLOCK, cluster_means, lloyd};
use seeding::SEEDING_BATCH_VALUES;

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

fn sq_dist<T: Real>(a: ndarray::ArrayView1<T>, b: ndarray::ArrayView1<T>) -> T {
    a.iter().zip(b).map(|(&x, &y)| (x - y) * (x - y)).sum()
}

#[cfg(test)]
mod tests {
    use super::lloyd::lloyd_plain;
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
