//! Lloyd iterations (Hamerly's bounds, blocked over centres) and the exact inertia.

use ndarray::{Array1, Array2, ArrayView2, Axis};
use rayon::prelude::*;

use super::{LloydRun, sq_dist};
use crate::cluster::dense::{
    ROW_BLOCK, Real, add_rows_by_label, dot, labelled_sq_dist_sum, nearest_two_rows,
    neg_two_dots_into, row_norms_sq, sq_distances_into,
};
use crate::work::{Interrupted, Stop};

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
pub(super) fn cluster_means<T: Real>(data: ArrayView2<T>, labels: &[usize], k: usize) -> Array2<T> {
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
pub(super) fn lloyd_plain<T: Real>(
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
        .par_chunks(rows_per_block(k))
        .map_init(Vec::new, |scratch: &mut Vec<T>, chunk| {
            let mut dots = block_of(scratch, chunk.len(), k);
            // `points` is ascending: a chunk without gaps is a slice of the data, no copy.
            let (first, last) = (chunk[0], chunk[chunk.len() - 1]);
            if last - first + 1 == chunk.len() {
                let rows = data.slice(ndarray::s![first..=last, ..]);
                neg_two_dots_into(rows, centers, dots.view_mut());
            } else {
                let rows = data.select(Axis(0), chunk);
                neg_two_dots_into(rows.view(), centers, dots.view_mut());
            }
            let dots = dots.into_slice().expect("standard layout");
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
        .flatten_iter()
        .collect()
}

/// Products held at once by one block of [`assign_two`] or [`half_separation`]: rows times
/// centres. Blocks of [`ROW_BLOCK`] rows, fewer where `k` is large: at k = 50,000 a block of
/// 256 rows was 51 MB, allocated, page-faulted and unmapped once per block; that kernel work
/// slowed every other thread of the server (measured beside the load benchmark's hostile
/// mix) and the block no longer fitted any cache.
const BLOCK_VALUES: usize = 1 << 20;

fn rows_per_block(k: usize) -> usize {
    (BLOCK_VALUES / k.max(1)).clamp(1, ROW_BLOCK)
}

/// A `rows x k` block in `scratch`, which is kept from block to block (the product
/// overwrites it, so stale values do not matter).
fn block_of<T: Real>(scratch: &mut Vec<T>, rows: usize, k: usize) -> ndarray::ArrayViewMut2<'_, T> {
    if scratch.len() < rows * k {
        scratch.resize(rows * k, T::zero());
    }
    ndarray::ArrayViewMut2::from_shape((rows, k), &mut scratch[..rows * k])
        .expect("the slice holds rows x k values")
}

/// Half the distance from each centre to its nearest other centre: a point closer than that
/// to its centre cannot be closer to any other.
///
/// Computed for blocks of [`CENTRE_BLOCK`] centres at a time, so that memory stays
/// `CENTRE_BLOCK x k` per thread instead of `k x k` (20 GB at k = 50,000).
fn half_separation<T: Real>(centers: ArrayView2<T>, c_norms: &[T]) -> Vec<T> {
    let k = centers.nrows();
    let block = rows_per_block(k).min(CENTRE_BLOCK);
    (0..k)
        .step_by(block)
        .collect::<Vec<_>>()
        .into_par_iter()
        .map_init(Vec::new, |scratch: &mut Vec<T>, start| {
            let end = (start + block).min(k);
            let mut d = block_of(scratch, end - start, k);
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
        .flatten_iter()
        .collect()
}

/// Centres per block of [`half_separation`].
pub(super) const CENTRE_BLOCK: usize = 256;

/// Lloyd iterations from `centers` until labels stop changing, the centre shift falls under
/// `tol`, or `max_iter` is reached, with the stopping rules of scikit-learn.
///
/// Hamerly's algorithm (2010, "Making k-means even faster") gives the same assignments as
/// plain Lloyd while skipping most distance computations: bounds kept per point move with the
/// centres, and only points whose bounds overlap are compared with all centres.
pub(super) fn lloyd<T: Real>(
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
