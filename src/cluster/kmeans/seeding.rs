//! k-means++ seeding, the restarts in lockstep ([`kmeans_plus_plus_batch`]).

use ndarray::{Array1, Array2, ArrayView2, Axis};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::cluster::dense::{Real, row_norms_sq, simd_kernel, sq_distances_into};
use crate::work::{Interrupted, Stop};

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
pub(super) const SEEDING_BATCH_VALUES: usize = 32 << 20;

/// Data rows per product in seeding: larger than [`crate::cluster::dense::ROW_BLOCK`] because the other side (the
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
        // Every step's distances in the same matrix: a fresh one per step (n x r x trials,
        // megabytes) was allocated and page-faulted 50,000 times at k = 50,000.
        let mut dist = Array2::<T>::zeros((n, r * trials));
        let started = std::time::Instant::now();
        for c in 1..k {
            // Every step costs the same: seeding that cannot finish before the deadline
            // stops after a fifth of a second, not at the deadline.
            stop.check_pace(started, c - 1, k - 1)?;
            for (i, rng) in group.iter_mut().enumerate() {
                let cumulative = cumsum(closest.column(i).iter().copied());
                for t in 0..trials {
                    let target = T::of(rng.random::<f64>()) * potential[i];
                    candidates[t * r + i] = cumulative.partition_point(|&v| v < target).min(n - 1);
                }
            }
            distances_into(
                data,
                norms,
                data.select(Axis(0), &candidates).view(),
                dist.view_mut(),
            );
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
    let mut out = Array2::<T>::zeros((data.nrows(), points.nrows()));
    distances_into(data, norms, points, out.view_mut());
    out
}

/// [`distances_to`] into `out` (`data.nrows() x points.nrows()`).
fn distances_into<T: Real>(
    data: ArrayView2<T>,
    norms: &Array1<T>,
    points: ArrayView2<T>,
    mut out: ndarray::ArrayViewMut2<T>,
) {
    let p_norms = row_norms_sq(points);
    let p_norms = p_norms.as_slice().expect("contiguous");
    let norms = norms.as_slice().expect("contiguous norms");
    out.axis_chunks_iter_mut(Axis(0), SEEDING_ROW_BLOCK)
        .into_par_iter()
        .enumerate()
        .for_each(|(b, block)| {
            let start = b * SEEDING_ROW_BLOCK;
            let rows = data.slice(ndarray::s![start..start + block.nrows(), ..]);
            sq_distances_into(rows, &norms[start..], points, p_norms, block);
        });
}
