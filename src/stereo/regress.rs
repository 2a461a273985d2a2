//! The end-to-end baseline of chapter 8: a regressor from the two pictures' CNN features to
//! the tool tip's 3D position. Ridge regression on standardised features, solved in its dual
//! form (`n` training samples, thousands of feature dimensions: an `n x n` system), the
//! penalty chosen on a held-out fifth of the training samples.
//!
//! Written here, not taken from a crate: it is twenty lines of linear algebra on nalgebra,
//! which ursa already uses, and linfa's ridge would bring a BLAS build for one solve.

use nalgebra::{DMatrix, DVector};

/// A fitted regressor.
#[derive(Debug, Clone)]
pub struct Ridge {
    mean: DVector<f64>,
    scale: DVector<f64>,
    target_mean: DVector<f64>,
    /// Primal weights, `dim x outputs`.
    weights: DMatrix<f64>,
    pub lambda: f64,
}

fn standardise(x: &DMatrix<f64>) -> (DVector<f64>, DVector<f64>) {
    let n = x.nrows() as f64;
    let mean = DVector::from_iterator(x.ncols(), x.column_iter().map(|c| c.sum() / n));
    let scale = DVector::from_iterator(
        x.ncols(),
        x.column_iter().zip(mean.iter()).map(|(c, m)| {
            let var = c.iter().map(|v| (v - m).powi(2)).sum::<f64>() / n;
            if var > 1e-12 { var.sqrt() } else { 1.0 }
        }),
    );
    (mean, scale)
}

impl Ridge {
    /// Fits `y` (`n x outputs`) from `x` (`n x dim`) with penalty `lambda` (relative to the
    /// mean squared norm of the standardised rows).
    pub fn fit(x: &DMatrix<f64>, y: &DMatrix<f64>, lambda: f64) -> Option<Ridge> {
        let (mean, scale) = standardise(x);
        let mut z = x.clone();
        for (mut col, (m, s)) in z.column_iter_mut().zip(mean.iter().zip(scale.iter())) {
            col.add_scalar_mut(-m);
            col /= *s;
        }
        let n = x.nrows() as f64;
        let target_mean = DVector::from_iterator(y.ncols(), y.column_iter().map(|c| c.sum() / n));
        let mut yc = y.clone();
        for (mut col, m) in yc.column_iter_mut().zip(target_mean.iter()) {
            col.add_scalar_mut(-m);
        }
        // Dual: alpha = (Z Z^T + l I)^-1 Y, weights = Z^T alpha.
        let mut k = &z * z.transpose();
        let l = lambda * k.trace() / n;
        for i in 0..k.nrows() {
            k[(i, i)] += l.max(1e-9);
        }
        let alpha = k.cholesky()?.solve(&yc);
        Some(Ridge {
            weights: z.transpose() * alpha,
            mean,
            scale,
            target_mean,
            lambda,
        })
    }

    /// Fits with the penalty among `lambdas` that predicts a held-out fifth of the samples
    /// best, refitted on them all.
    pub fn fit_tuned(x: &DMatrix<f64>, y: &DMatrix<f64>, lambdas: &[f64]) -> Option<Ridge> {
        let n = x.nrows();
        let held = (n / 5).max(1);
        if n < 5 {
            return Ridge::fit(x, y, lambdas.first().copied().unwrap_or(1.0));
        }
        let (xt, yt) = (
            x.rows(0, n - held).into_owned(),
            y.rows(0, n - held).into_owned(),
        );
        let (xv, yv) = (
            x.rows(n - held, held).into_owned(),
            y.rows(n - held, held).into_owned(),
        );
        let best = lambdas
            .iter()
            .filter_map(|&l| {
                let r = Ridge::fit(&xt, &yt, l)?;
                Some((l, mean_distance(&r.predict(&xv), &yv)))
            })
            .min_by(|a, b| a.1.total_cmp(&b.1))?
            .0;
        Ridge::fit(x, y, best)
    }

    pub fn predict(&self, x: &DMatrix<f64>) -> DMatrix<f64> {
        let mut z = x.clone();
        for (mut col, (m, s)) in z
            .column_iter_mut()
            .zip(self.mean.iter().zip(self.scale.iter()))
        {
            col.add_scalar_mut(-m);
            col /= *s;
        }
        let mut out = z * &self.weights;
        for (mut col, m) in out.column_iter_mut().zip(self.target_mean.iter()) {
            col.add_scalar_mut(*m);
        }
        out
    }
}

/// Mean Euclidean distance between the rows of two matrices.
pub fn mean_distance(a: &DMatrix<f64>, b: &DMatrix<f64>) -> f64 {
    distances(a, b).iter().sum::<f64>() / a.nrows().max(1) as f64
}

/// Euclidean distance between corresponding rows.
pub fn distances(a: &DMatrix<f64>, b: &DMatrix<f64>) -> Vec<f64> {
    (0..a.nrows())
        .map(|i| (a.row(i) - b.row(i)).norm())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ridge_recovers_a_linear_map_and_tunes_its_penalty() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let (n, d) = (200, 50);
        let x = DMatrix::from_fn(n, d, |_, _| rng.random_range(-1.0..1.0));
        let w = DMatrix::from_fn(d, 3, |_, _| rng.random_range(-5.0..5.0));
        let y = &x * &w + DMatrix::from_fn(n, 3, |_, _| rng.random_range(-0.01..0.01));
        let r = Ridge::fit_tuned(&x, &y, &[1e-6, 1e-3, 1.0, 100.0]).unwrap();
        assert!(r.lambda <= 1e-3, "{}", r.lambda);
        let xt = DMatrix::from_fn(50, d, |_, _| rng.random_range(-1.0..1.0));
        let err = mean_distance(&r.predict(&xt), &(&xt * &w));
        assert!(err < 0.1, "{err}");
    }
}
