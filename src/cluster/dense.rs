//! Dense kernels: squared Euclidean distances as a matrix product.
//!
//! `|x - c|^2 = |x|^2 + |c|^2 - 2 x.c`: the cross term is one matrix product, which the
//! `matrixmultiply` kernels (behind `ndarray::linalg::general_mat_mul`) run at a good fraction
//! of the machine's peak. Rows are processed in blocks in parallel with rayon, each block with a
//! single-threaded product, so that parallelism is controlled in one place.

use ndarray::{Array1, Array2, ArrayView2, ArrayViewMut2, Axis, s};
use rayon::prelude::*;

/// Rows per block: large enough for an efficient product, small enough for the cache and for
/// load balancing over the cores.
pub const ROW_BLOCK: usize = 256;

/// Squared L2 norm of each row.
pub fn row_norms_sq(x: ArrayView2<f64>) -> Array1<f64> {
    x.rows().into_iter().map(|r| r.dot(&r)).collect()
}

/// Writes `|x_i - c_j|^2` for the rows of `x` and `c` into `out` (`x.nrows() x c.nrows()`),
/// clamped at zero (the expansion can go slightly negative through rounding).
pub fn sq_distances_into(
    x: ArrayView2<f64>,
    x_norms: &[f64],
    c: ArrayView2<f64>,
    c_norms: &[f64],
    mut out: ArrayViewMut2<f64>,
) {
    ndarray::linalg::general_mat_mul(-2.0, &x, &c.t(), 0.0, &mut out);
    for (mut row, &xn) in out.rows_mut().into_iter().zip(x_norms) {
        for (v, &cn) in row.iter_mut().zip(c_norms) {
            *v = (*v + xn + cn).max(0.0);
        }
    }
}

/// Full symmetric matrix of squared distances between the rows of `x`, with an exact zero
/// diagonal. Memory is `n^2` doubles; the agglomerative module needs all of it anyway.
pub fn pairwise_sq_distances(x: ArrayView2<f64>) -> Array2<f64> {
    let n = x.nrows();
    let norms = row_norms_sq(x);
    let mut out = Array2::<f64>::zeros((n, n));
    out.axis_chunks_iter_mut(Axis(0), ROW_BLOCK)
        .into_par_iter()
        .enumerate()
        .for_each(|(b, block)| {
            let start = b * ROW_BLOCK;
            let rows = x.slice(s![start..start + block.nrows(), ..]);
            sq_distances_into(
                rows,
                &norms.as_slice().unwrap()[start..],
                x,
                norms.as_slice().unwrap(),
                block,
            );
        });
    // The product is not exactly symmetric in floating point; make it so (lower := upper) so
    // that the linkage never sees d(i, j) != d(j, i).
    for i in 0..n {
        out[(i, i)] = 0.0;
        for j in 0..i {
            out[(i, j)] = out[(j, i)];
        }
    }
    out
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
