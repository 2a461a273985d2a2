//! The principal plane of an embedding: each row's coordinates on the two directions of
//! largest variance, to show a deep clustering's learned space as a 2-D scatter (Figure 4.8
//! style). PCA by the symmetric eigendecomposition of the covariance (nalgebra): the
//! embeddings shown are narrow (tens to a few hundred dimensions), so the `dim x dim`
//! covariance is small whatever the number of rows.

use nalgebra::{DMatrix, SymmetricEigen};
use ndarray::ArrayView2;

/// Most dimensions projected (the covariance is `dim x dim`).
pub const MAX_DIM: usize = 2048;

/// Each row's `[x, y]` on the first two principal axes, signs fixed so that the largest
/// loading of each axis is positive (the same embedding always draws the same way). Rows
/// of one dimension lie on the x axis; non-finite values count as 0; `None` when the
/// embedding is wider than [`MAX_DIM`].
pub fn principal_plane(rows: ArrayView2<f64>) -> Option<Vec<[f64; 2]>> {
    let (n, d) = rows.dim();
    if d > MAX_DIM {
        return None;
    }
    if n == 0 || d == 0 {
        return Some(vec![[0.0, 0.0]; n]);
    }
    let value = |i: usize, j: usize| {
        let v = rows[[i, j]];
        if v.is_finite() { v } else { 0.0 }
    };
    let mean: Vec<f64> = (0..d)
        .map(|j| (0..n).map(|i| value(i, j)).sum::<f64>() / n as f64)
        .collect();
    let centred = DMatrix::from_fn(n, d, |i, j| value(i, j) - mean[j]);
    let covariance = centred.transpose() * &centred / n as f64;
    let eigen = SymmetricEigen::new(covariance);
    let mut order: Vec<usize> = (0..d).collect();
    order.sort_by(|&a, &b| eigen.eigenvalues[b].total_cmp(&eigen.eigenvalues[a]));
    let axis = |k: usize| -> Vec<f64> {
        let Some(&c) = order.get(k) else {
            return vec![0.0; d];
        };
        let v: Vec<f64> = eigen.eigenvectors.column(c).iter().copied().collect();
        let largest = v
            .iter()
            .copied()
            .max_by(|a, b| a.abs().total_cmp(&b.abs()))
            .unwrap_or(0.0);
        let sign = if largest < 0.0 { -1.0 } else { 1.0 };
        v.into_iter().map(|x| x * sign).collect()
    };
    let (ax, ay) = (axis(0), axis(1));
    Some(
        (0..n)
            .map(|i| {
                let row = centred.row(i);
                let dot = |a: &[f64]| row.iter().zip(a).map(|(x, y)| x * y).sum::<f64>();
                [dot(&ax), dot(&ay)]
            })
            .collect(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::Array2;

    #[test]
    fn points_on_a_tilted_plane_keep_their_distances() {
        // Points on a plane tilted in 5-d space: the projection keeps every distance.
        let u = [0.6, 0.0, 0.8, 0.0, 0.0];
        let v = [0.0, 0.6, 0.0, 0.0, 0.8];
        let coords = [(0.0, 0.0), (3.0, 1.0), (-2.0, 4.0), (1.0, -5.0), (6.0, 2.0)];
        let rows = Array2::from_shape_fn((coords.len(), 5), |(i, j)| {
            1.0 + coords[i].0 * u[j] + coords[i].1 * v[j]
        });
        let p = principal_plane(rows.view()).unwrap();
        for a in 0..coords.len() {
            for b in 0..coords.len() {
                let want = ((coords[a].0 - coords[b].0).powi(2)
                    + (coords[a].1 - coords[b].1).powi(2))
                .sqrt();
                let got = ((p[a][0] - p[b][0]).powi(2) + (p[a][1] - p[b][1]).powi(2)).sqrt();
                assert!((want - got).abs() < 1e-9, "{a}-{b}: {want} vs {got}");
            }
        }
        // The first axis carries the most variance.
        let var = |k: usize| p.iter().map(|q| q[k] * q[k]).sum::<f64>();
        assert!(var(0) >= var(1));
    }

    #[test]
    fn degenerate_embeddings_draw_without_failing() {
        let one_dim = Array2::from_shape_fn((4, 1), |(i, _)| i as f64);
        let p = principal_plane(one_dim.view()).unwrap();
        assert!(p.iter().all(|q| q[1] == 0.0));
        let constant = Array2::from_elem((3, 4), 2.0);
        assert!(
            principal_plane(constant.view())
                .unwrap()
                .iter()
                .all(|q| q == &[0.0, 0.0])
        );
        let mut odd = Array2::from_elem((3, 2), 1.0);
        odd[[1, 1]] = f64::NAN;
        assert!(
            principal_plane(odd.view())
                .unwrap()
                .iter()
                .flatten()
                .all(|v| v.is_finite())
        );
        assert!(
            principal_plane(Array2::zeros((0, 3)).view())
                .unwrap()
                .is_empty()
        );
        assert!(principal_plane(Array2::zeros((1, MAX_DIM + 1)).view()).is_none());
    }
}
