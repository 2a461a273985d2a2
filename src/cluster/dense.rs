//! Dense kernels: squared Euclidean distances as a matrix product.
//!
//! `|x - c|^2 = |x|^2 + |c|^2 - 2 x.c`: the cross term is one matrix product. The products run
//! on the `gemm` crate (the kernels behind faer), which uses AVX-512 where the processor has it:
//! measured here on 2048^3 doubles, 32 GFLOP/s on one core against about half that for
//! `matrixmultiply`, ndarray's default. Rows are processed in blocks in parallel with rayon,
//! each block with a single-threaded product, so that parallelism is controlled in one place.

use ndarray::{Array1, Array2, ArrayView2, ArrayViewMut2, s};
use rayon::prelude::*;

/// Defines a generic kernel compiled three times, for AVX-512, for AVX2 with FMA and for
/// baseline x86-64, and picks one at run time. The crate is built for baseline x86-64 (SSE2),
/// so without this the element loops around the products (adding norms, finding the nearest
/// centres) run in SSE2 or scalar code: a profile of Lloyd's iterations had them at a third
/// of the time, next to a quarter in the products. The body is inlined into each version
/// (`#[inline(always)]`), so everything it calls is compiled for that version's features.
macro_rules! simd_kernel {
    ($(#[$attr:meta])* $vis:vis fn $name:ident$(<$t:ident: $bound:ident>)?($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$attr])*
        $vis fn $name$(<$t: $bound>)?($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            fn body$(<$t: $bound>)?($($arg: $ty),*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx512dq,avx2,fma")]
                fn v4$(<$t: $bound>)?($($arg: $ty),*) $(-> $ret)? {
                    body($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                fn v3$(<$t: $bound>)?($($arg: $ty),*) $(-> $ret)? {
                    body($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx512vl")
                    && std::arch::is_x86_feature_detected!("avx512dq")
                {
                    // SAFETY: the features `v4` is compiled for were detected at run time.
                    return unsafe { v4($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                {
                    // SAFETY: as above, for `v3`.
                    return unsafe { v3($($arg),*) };
                }
            }
            body($($arg),*)
        }
    };
}
pub(crate) use simd_kernel;

/// The floating-point types the kernels run in: `f64`, and `f32` where twice the speed is worth
/// seven fewer digits (K-means assignments; see [`super::kmeans::Precision`]).
pub trait Real:
    num_traits::Float
    + ndarray::LinalgScalar
    + ndarray::ScalarOperand
    + std::iter::Sum
    + std::ops::AddAssign
    + std::ops::SubAssign
    + std::ops::DivAssign
    + std::fmt::Debug
    + Send
    + Sync
    + 'static
{
    fn of(v: f64) -> Self;
    fn f64(self) -> f64;
}

impl Real for f64 {
    fn of(v: f64) -> Self {
        v
    }
    fn f64(self) -> f64 {
        self
    }
}

impl Real for f32 {
    fn of(v: f64) -> Self {
        v as f32
    }
    fn f64(self) -> f64 {
        self as f64
    }
}

/// Rows per block: large enough for an efficient product, small enough for the cache and for
/// load balancing over the cores.
pub const ROW_BLOCK: usize = 256;

/// Squared L2 norm of each row.
pub fn row_norms_sq<T: Real>(x: ArrayView2<T>) -> Array1<T> {
    x.rows().into_iter().map(|r| r.dot(&r)).collect()
}

/// Writes `|x_i - c_j|^2` for the rows of `x` and `c` into `out` (`x.nrows() x c.nrows()`),
/// clamped at zero (the expansion can go slightly negative through rounding).
pub fn sq_distances_into<T: Real>(
    x: ArrayView2<T>,
    x_norms: &[T],
    c: ArrayView2<T>,
    c_norms: &[T],
    mut out: ArrayViewMut2<T>,
) {
    neg_two_dots_into(x, c, out.view_mut());
    let width = out.ncols();
    if let Some(out) = out.as_slice_mut() {
        return add_norms(out, width, x_norms, c_norms);
    }
    for (mut row, xn) in out.rows_mut().into_iter().zip(x_norms.chunks(1)) {
        match row.as_slice_mut() {
            Some(row) => add_norms(row, width, xn, c_norms),
            None => row
                .iter_mut()
                .zip(c_norms)
                .for_each(|(v, &cn)| *v = clamped_sum(*v, xn[0], cn)),
        }
    }
}

simd_kernel! {
    /// `out[i * width + j] = max(out[i * width + j] + x_norms[i] + c_norms[j], 0)`.
    fn add_norms<T: Real>(out: &mut [T], width: usize, x_norms: &[T], c_norms: &[T]) {
        for (row, &xn) in out.chunks_exact_mut(width).zip(x_norms) {
            for (v, &cn) in row.iter_mut().zip(c_norms) {
                *v = clamped_sum(*v, xn, cn);
            }
        }
    }
}

/// `max(dot + x_norm + c_norm, 0)`, written as a select so that it vectorises.
#[inline(always)]
fn clamped_sum<T: Real>(neg_two_dot: T, x_norm: T, c_norm: T) -> T {
    let v = neg_two_dot + x_norm + c_norm;
    if v > T::zero() { v } else { T::zero() }
}

/// Writes `-2 x_i . c_j` into `out` (`x.nrows() x c.nrows()`): the cross term of the squared
/// distances, one matrix product.
///
/// Layout matters for speed: with `out` row-major (the `c` index contiguous) and `c` the smaller
/// side, `gemm` ran 1.3-2x faster here than the other way round (e.g. 1,024 x 60 x 256 in f32:
/// 145 against 70-90 GFLOP/s on one core), so callers put the many data rows in `x`.
pub fn neg_two_dots_into<T: Real>(x: ArrayView2<T>, c: ArrayView2<T>, mut out: ArrayViewMut2<T>) {
    let (m, p, d) = (x.nrows(), c.nrows(), x.ncols());
    assert_eq!(out.dim(), (m, p), "output shape");
    assert_eq!(c.ncols(), d, "inner dimensions");
    if m == 0 || p == 0 {
        return;
    }
    // SAFETY: the pointers and strides come from live ndarray views whose shapes were checked
    // above, `out` is borrowed mutably and cannot alias `x` or `c`, and `read_dst = false`
    // means the uninitialised-or-not content of `out` is never read.
    unsafe {
        gemm::gemm(
            m,
            p,
            d,
            out.as_mut_ptr(),
            out.stride_of(ndarray::Axis(1)),
            out.stride_of(ndarray::Axis(0)),
            false,
            x.as_ptr(),
            x.stride_of(ndarray::Axis(1)),
            x.stride_of(ndarray::Axis(0)),
            c.as_ptr(),
            c.stride_of(ndarray::Axis(0)),
            c.stride_of(ndarray::Axis(1)),
            T::zero(),
            T::of(-2.0),
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// Lanes of the vectorised reductions: 16 `f32` fill one AVX-512 register.
const LANES: usize = 16;

simd_kernel! {
    /// [`nearest_two`] of every row of `neg_two_dots` (`x_norms.len()` rows of `c_norms.len()`),
    /// appended to `out`.
    pub fn nearest_two_rows<T: Real>(
        neg_two_dots: &[T],
        x_norms: &[T],
        c_norms: &[T],
        out: &mut Vec<(usize, T, T)>,
    ) {
        let k = c_norms.len();
        for (row, &xn) in neg_two_dots.chunks_exact(k).zip(x_norms) {
            out.push(nearest_two(row, xn, c_norms));
        }
    }
}

simd_kernel! {
    /// Adds every row of `rows` (row-major, `sums.len() / counts.len()` columns) to the row of
    /// `sums` its label names, in `f64`, and counts the rows per label.
    pub fn add_rows_by_label<T: Real>(
        rows: &[T],
        labels: &[usize],
        sums: &mut [f64],
        counts: &mut [usize],
    ) {
        let d = sums.len() / counts.len().max(1);
        for (row, &l) in rows.chunks_exact(d.max(1)).zip(labels) {
            counts[l] += 1;
            for (s, &v) in sums[l * d..(l + 1) * d].iter_mut().zip(row) {
                *s += v.f64();
            }
        }
    }
}

simd_kernel! {
    /// `sum_i |rows_i - centers_(labels_i)|^2`, rows and centres row-major with equal widths,
    /// as sums of squared differences (exact, unlike the product expansion).
    pub fn labelled_sq_dist_sum<T: Real>(rows: &[T], centers: &[T], labels: &[usize]) -> T {
        let d = if labels.is_empty() { 1 } else { rows.len() / labels.len() };
        let mut total = T::zero();
        for (row, &l) in rows.chunks_exact(d.max(1)).zip(labels) {
            total += sq_dist(row, &centers[l * d..(l + 1) * d]);
        }
        total
    }
}

simd_kernel! {
    /// `a . b` in `LANES` partial sums, so that it vectorises.
    pub fn dot<T: Real>(a: &[T], b: &[T]) -> T {
        let mut acc = [T::zero(); LANES];
        let full = a.len() / LANES * LANES;
        for (ca, cb) in a[..full].chunks_exact(LANES).zip(b[..full].chunks_exact(LANES)) {
            for lane in 0..LANES {
                acc[lane] += ca[lane] * cb[lane];
            }
        }
        let mut total = T::zero();
        for (&x, &y) in a[full..].iter().zip(&b[full..]) {
            total += x * y;
        }
        acc.iter().fold(total, |s, &v| s + v)
    }
}

/// `|a - b|^2` in `LANES` partial sums, so that it vectorises.
#[inline(always)]
fn sq_dist<T: Real>(a: &[T], b: &[T]) -> T {
    let mut acc = [T::zero(); LANES];
    let full = a.len() / LANES * LANES;
    for (ca, cb) in a[..full]
        .chunks_exact(LANES)
        .zip(b[..full].chunks_exact(LANES))
    {
        for lane in 0..LANES {
            let t = ca[lane] - cb[lane];
            acc[lane] += t * t;
        }
    }
    let mut total = T::zero();
    for (&x, &y) in a[full..].iter().zip(&b[full..]) {
        total += (x - y) * (x - y);
    }
    acc.iter().fold(total, |s, &v| s + v)
}

simd_kernel! {
    /// The smallest value of a non-empty slice and the first index that holds it, in `LANES`
    /// independent lanes so that it vectorises.
    pub fn first_min<T: Real>(values: &[T]) -> (usize, T) {
        let mut best = [T::infinity(); LANES];
        let mut arg = [usize::MAX; LANES];
        let full = values.len() / LANES * LANES;
        for (chunk, vals) in values[..full].chunks_exact(LANES).enumerate() {
            for lane in 0..LANES {
                let better = vals[lane] < best[lane];
                best[lane] = if better { vals[lane] } else { best[lane] };
                arg[lane] = if better { chunk * LANES + lane } else { arg[lane] };
            }
        }
        for (j, &v) in values.iter().enumerate().skip(full) {
            let lane = j - full;
            if v < best[lane] {
                best[lane] = v;
                arg[lane] = j;
            }
        }
        let mut winner = 0;
        for lane in 1..LANES {
            if best[lane] < best[winner] || (best[lane] == best[winner] && arg[lane] < arg[winner])
            {
                winner = lane;
            }
        }
        if arg[winner] == usize::MAX {
            // Every value is +inf (or the slice is empty): the first index, as a scan would.
            return (0, values.first().copied().unwrap_or(T::infinity()));
        }
        (arg[winner], best[winner])
    }
}

/// Index of the nearest centre, squared distance to it and to the second nearest, for one
/// row of cross terms `-2 x.c_j` (`neg_two_dots`), the row's squared norm and the centres'.
/// Equal to the sequential scan `if v < best { second = best; best = v } else if v < second`
/// (the first index wins ties), but kept in `LANES` independent lanes so that it vectorises.
#[inline(always)]
fn nearest_two<T: Real>(neg_two_dots: &[T], x_norm: T, c_norms: &[T]) -> (usize, T, T) {
    let mut best = [T::infinity(); LANES];
    let mut second = [T::infinity(); LANES];
    let mut arg = [0u32; LANES];
    let mut update = |lane: usize, j: usize, v: T| {
        let better = v < best[lane];
        second[lane] = if better {
            best[lane]
        } else if v < second[lane] {
            v
        } else {
            second[lane]
        };
        arg[lane] = if better { j as u32 } else { arg[lane] };
        best[lane] = if better { v } else { best[lane] };
    };
    let full = neg_two_dots.len() / LANES * LANES;
    for (chunk, (dots, norms)) in neg_two_dots[..full]
        .chunks_exact(LANES)
        .zip(c_norms[..full].chunks_exact(LANES))
        .enumerate()
    {
        for lane in 0..LANES {
            let v = clamped_sum(dots[lane], x_norm, norms[lane]);
            update(lane, chunk * LANES + lane, v);
        }
    }
    for j in full..neg_two_dots.len() {
        update(
            j - full,
            j,
            clamped_sum(neg_two_dots[j], x_norm, c_norms[j]),
        );
    }
    // Across lanes: the smallest value, the first index among lanes that hold it, and the
    // smallest of everything else.
    let mut winner = 0;
    for lane in 1..LANES {
        if best[lane] < best[winner] || (best[lane] == best[winner] && arg[lane] < arg[winner]) {
            winner = lane;
        }
    }
    let mut runner_up = T::infinity();
    for lane in 0..LANES {
        runner_up = runner_up.min(second[lane]);
        if lane != winner {
            runner_up = runner_up.min(best[lane]);
        }
    }
    (arg[winner] as usize, best[winner], runner_up)
}

/// Full symmetric matrix of squared distances between the rows of `x`, with an exact zero
/// diagonal. Memory is `n^2` doubles; the agglomerative module needs all of it anyway.
///
/// Only the tiles on and above the diagonal are computed (half the products), each into a
/// scratch tile that stays in cache and is written twice from there, as itself and
/// transposed: the matrix comes out exactly symmetric, and each entry is written to memory
/// once. (A separate mirror pass reads the upper triangle back and writes the lower one
/// again: for 10,000 x 256 the tiles took 0.47 to 0.51 s against 0.52 to 0.70 s for row
/// blocks plus the mirror, in six paired runs.)
pub fn pairwise_sq_distances(x: ArrayView2<f64>) -> Array2<f64> {
    match pairwise_sq_distances_until(x, &crate::work::Stop::never()) {
        Ok(d) => d,
        Err(_) => unreachable!("Stop::never() does not interrupt"),
    }
}

/// [`pairwise_sq_distances`], abandoned (remaining tiles skipped) once `stop` is set.
pub fn pairwise_sq_distances_until(
    x: ArrayView2<f64>,
    stop: &crate::work::Stop,
) -> Result<Array2<f64>, crate::work::Interrupted> {
    const TILE: usize = 256;
    let n = x.nrows();
    let norms = row_norms_sq(x);
    let norms = norms.as_slice().expect("contiguous norms");
    let mut out = Array2::<f64>::zeros((n, n));
    let tiles = n.div_ceil(TILE);
    let pairs: Vec<(usize, usize)> = (0..tiles)
        .flat_map(|i| (i..tiles).map(move |j| (i, j)))
        .collect();
    let matrix = SharedRows(out.as_mut_ptr());
    pairs.into_par_iter().for_each_init(
        || Array2::<f64>::zeros((TILE, TILE)),
        |scratch, (ti, tj)| {
            if stop.is_set() {
                return;
            }
            let (r0, c0) = (ti * TILE, tj * TILE);
            let (h, w) = (TILE.min(n - r0), TILE.min(n - c0));
            let mut tile = scratch.slice_mut(s![..h, ..w]);
            sq_distances_into(
                x.slice(s![r0..r0 + h, ..]),
                &norms[r0..r0 + h],
                x.slice(s![c0..c0 + w, ..]),
                &norms[c0..c0 + w],
                tile.view_mut(),
            );
            let diagonal = ti == tj;
            // SAFETY: every offset below is (i, j) with i, j < n, inside `out`, which outlives
            // the loop. This task alone writes the tile pair (ti, tj) and (tj, ti): the pairs
            // are distinct, and a diagonal tile writes (i, j) and (j, i) for j > i only, so
            // no entry is written by two tasks, and no task reads `out`.
            for a in 0..h {
                let from = if diagonal { a + 1 } else { 0 };
                let row = unsafe { matrix.row((r0 + a) * n + c0 + from, w - from) };
                for (o, &v) in row.iter_mut().zip(tile.row(a).iter().skip(from)) {
                    *o = v;
                }
            }
            for b in 0..w {
                let to = if diagonal { b } else { h };
                let row = unsafe { matrix.row((c0 + b) * n + r0, to) };
                for (a, o) in row.iter_mut().enumerate() {
                    *o = tile[(a, b)];
                }
            }
        },
    );
    stop.check()?;
    Ok(out)
}

/// Copies the upper triangle onto the lower one and zeroes the diagonal, in square tiles so
/// that both the reads and the writes stay in cache, one band of tile rows per task.
pub(crate) fn mirror_upper_triangle(m: &mut Array2<f64>) {
    const TILE: usize = 64;
    let n = m.nrows();
    assert_eq!(m.ncols(), n, "square matrix");
    let data = m.as_slice_mut().expect("standard layout");
    let matrix = SharedRows(data.as_mut_ptr());
    (0..n.div_ceil(TILE)).into_par_iter().for_each(|band| {
        let ti = band * TILE;
        for tj in (0..=ti).step_by(TILE) {
            for i in ti..(ti + TILE).min(n) {
                for j in tj..(tj + TILE).min(i) {
                    // SAFETY: both indices are below n * n, inside `data`, which outlives the
                    // loop. This task writes only entries (i, j) with j < i of its own band of
                    // rows and reads only entries (j, i) with j < i, which lie strictly above
                    // the diagonal, where no task writes: no entry is written by one task and
                    // read or written by another.
                    unsafe { *matrix.at(i * n + j) = *matrix.at(j * n + i) };
                }
            }
        }
    });
    for i in 0..n {
        data[i * n + i] = 0.0;
    }
}

/// A square matrix shared between the tasks of [`pairwise_sq_distances`] and
/// [`mirror_upper_triangle`] (see the safety notes there for why their accesses do not
/// overlap).
struct SharedRows(*mut f64);

// SAFETY: the pointer is only dereferenced under the disjointness argument above.
unsafe impl Sync for SharedRows {}

impl SharedRows {
    /// Pointer to element `i` (a method, so that closures capture the whole `Sync` wrapper).
    fn at(&self, i: usize) -> *mut f64 {
        self.0.wrapping_add(i)
    }

    /// The `len` elements from `i` on, as a slice.
    ///
    /// # Safety
    /// They must lie inside the matrix, and no other task may access them while the slice
    /// lives.
    #[allow(clippy::mut_from_ref)]
    unsafe fn row(&self, i: usize, len: usize) -> &mut [f64] {
        // SAFETY: the caller's contract.
        unsafe { std::slice::from_raw_parts_mut(self.at(i), len) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::array;

    #[test]
    fn distances_match_direct_computation() {
        let x = array![[0.0, 0.0], [3.0, 4.0], [1.0, 1.0]];
        let d = pairwise_sq_distances(x.view());
        assert_eq!(d[(0, 1)], 25.0);
        assert_eq!(d[(1, 0)], 25.0);
        assert!((d[(1, 2)] - 13.0).abs() < 1e-12);
        assert_eq!(d[(2, 2)], 0.0);
    }

    #[test]
    fn tiled_distances_are_exact_symmetric_and_match_direct_sums() {
        // 600 rows: two full tiles and a partial one, so every tile shape occurs.
        let x = crate::datagen::blobs(600, 7, 5, 3.0, 1).0;
        let d = pairwise_sq_distances(x.view());
        for i in 0..600 {
            assert_eq!(d[(i, i)], 0.0);
            for j in 0..i {
                assert_eq!(d[(i, j)], d[(j, i)], "({i}, {j})");
                let direct: f64 = x
                    .row(i)
                    .iter()
                    .zip(x.row(j))
                    .map(|(a, b)| (a - b) * (a - b))
                    .sum();
                assert!((d[(i, j)] - direct).abs() <= 1e-9 * direct.max(1.0));
            }
        }
    }
}
