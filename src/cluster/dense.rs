//! Dense kernels: squared Euclidean distances as a matrix product.
//!
//! `|x - c|^2 = |x|^2 + |c|^2 - 2 x.c`: the cross term is one matrix product. The products run
//! on the `gemm` crate (the kernels behind faer), which uses AVX-512 where the processor has it:
//! measured here on 2048^3 doubles, 32 GFLOP/s on one core against about half that for
//! `matrixmultiply`, ndarray's default. Rows are processed in blocks in parallel with rayon,
//! each block with a single-threaded product, so that parallelism is controlled in one place.

use ndarray::{Array1, Array2, ArrayView2, ArrayViewMut2, Axis, s};
use rayon::prelude::*;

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
    for (mut row, &xn) in out.rows_mut().into_iter().zip(x_norms) {
        for (v, &cn) in row.iter_mut().zip(c_norms) {
            *v = (*v + xn + cn).max(T::zero());
        }
    }
}

/// Full symmetric matrix of squared distances between the rows of `x`, with an exact zero
/// diagonal. Memory is `n^2` doubles; the agglomerative module needs all of it anyway.
///
/// Only the blocks on and above the diagonal are computed (half the products); the lower
/// triangle is then mirrored tile by tile, which also makes the matrix exactly symmetric.
pub fn pairwise_sq_distances(x: ArrayView2<f64>) -> Array2<f64> {
    let n = x.nrows();
    let norms = row_norms_sq(x);
    let norms = norms.as_slice().expect("contiguous norms");
    let mut out = Array2::<f64>::zeros((n, n));
    out.axis_chunks_iter_mut(Axis(0), ROW_BLOCK)
        .into_par_iter()
        .enumerate()
        .for_each(|(b, mut block)| {
            let start = b * ROW_BLOCK;
            let rows = x.slice(s![start..start + block.nrows(), ..]);
            // Touch the lower part of these rows now, so that its first-touch page faults
            // happen here in parallel rather than in the serial mirror pass below.
            block.slice_mut(s![.., ..start]).fill(0.0);
            let upper = block.slice_mut(s![.., start..]);
            sq_distances_into(
                rows,
                &norms[start..],
                x.slice(s![start.., ..]),
                &norms[start..],
                upper,
            );
        });
    mirror_upper_triangle(&mut out);
    out
}

/// Copies the upper triangle onto the lower one and zeroes the diagonal, in square tiles so
/// that both the reads and the writes stay in cache.
fn mirror_upper_triangle(m: &mut Array2<f64>) {
    const TILE: usize = 64;
    let n = m.nrows();
    let data = m.as_slice_mut().expect("standard layout");
    for ti in (0..n).step_by(TILE) {
        for tj in (0..=ti).step_by(TILE) {
            for i in ti..(ti + TILE).min(n) {
                for j in tj..(tj + TILE).min(i) {
                    data[i * n + j] = data[j * n + i];
                }
            }
        }
    }
    for i in 0..n {
        data[i * n + i] = 0.0;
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
}
