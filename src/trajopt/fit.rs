//! The two regressions of section 7.2.2.2 from sampled rollouts: linear dynamics
//! `s_{t+1} ~ F [s_t; u_t] + f` and a quadratic model of the cost around the samples.
//!
//! Both standardise their inputs first. The samples' spread shrinks by orders of magnitude
//! while the controller converges (from degrees to thousandths of a degree), so a ridge in
//! raw units would be far too strong early or far too weak late; on standardised (for the
//! cost: whitened) inputs one relative ridge works throughout.

use nalgebra::{DMatrix, DVector, SymmetricEigen};

/// Linear-Gaussian dynamics of one time step: `s' = f + F [s; u] + w`, `w ~ N(0, noise)`.
#[derive(Debug, Clone)]
pub struct Linear {
    pub f: DMatrix<f64>,
    pub offset: DVector<f64>,
    pub noise: DMatrix<f64>,
}

/// A quadratic `c(s) ~ c0 + g^T (s - at) + (s - at)^T h (s - at) / 2`.
#[derive(Debug, Clone)]
pub struct Quadratic {
    pub h: DMatrix<f64>,
    pub g: DVector<f64>,
    pub at: DVector<f64>,
}

impl Quadratic {
    pub fn zero(dim: usize, at: DVector<f64>) -> Self {
        Quadratic {
            h: DMatrix::zeros(dim, dim),
            g: DVector::zeros(dim),
            at,
        }
    }

    /// The gradient at the origin, for the absolute form `s^T h s / 2 + linear^T s`.
    pub fn linear(&self) -> DVector<f64> {
        &self.g - &self.h * &self.at
    }
}

/// The mean of some vectors (at least one).
pub fn mean<'a>(rows: impl IntoIterator<Item = &'a DVector<f64>>) -> DVector<f64> {
    let mut rows = rows.into_iter();
    let first = rows.next().expect("at least one row").clone();
    let (sum, n) = rows.fold((first, 1usize), |(sum, n), r| (sum + r, n + 1));
    sum / n as f64
}

/// Mean and (biased) covariance of some vectors (at least one).
pub fn mean_and_covariance(rows: &[DVector<f64>]) -> (DVector<f64>, DMatrix<f64>) {
    let m = mean(rows);
    let mut cov = DMatrix::zeros(m.len(), m.len());
    for s in rows {
        let r = s - &m;
        cov += &r * r.transpose();
    }
    (m, cov / rows.len() as f64)
}

/// Ridge regression of `outputs` on `inputs` (one row each): per-column standardised
/// inputs, the ridge `ridge * n` on them; columns without spread get a zero coefficient.
pub fn fit_linear(inputs: &[DVector<f64>], outputs: &[DVector<f64>], ridge: f64) -> Linear {
    let n = inputs.len();
    let (p, q) = (inputs[0].len(), outputs[0].len());
    let (mx, my) = (mean(inputs), mean(outputs));
    let scale: Vec<f64> = (0..p)
        .map(|j| {
            let var = inputs.iter().map(|r| (r[j] - mx[j]).powi(2)).sum::<f64>() / n as f64;
            var.sqrt()
        })
        .collect();
    let spread = scale.iter().copied().fold(0.0, f64::max);
    let used: Vec<usize> = (0..p)
        .filter(|&j| scale[j] > 1e-12 * spread.max(1e-300))
        .collect();
    let mut f = DMatrix::zeros(q, p);
    if !used.is_empty() {
        let x = DMatrix::from_fn(n, used.len(), |i, c| {
            let j = used[c];
            (inputs[i][j] - mx[j]) / scale[j]
        });
        let y = DMatrix::from_fn(n, q, |i, c| outputs[i][c] - my[c]);
        let mut gram = x.transpose() * &x;
        for c in 0..used.len() {
            gram[(c, c)] += ridge * n as f64;
        }
        if let Some(chol) = gram.cholesky() {
            let beta = chol.solve(&(x.transpose() * y));
            for (c, &j) in used.iter().enumerate() {
                for o in 0..q {
                    f[(o, j)] = beta[(c, o)] / scale[j];
                }
            }
        }
    }
    let offset = &my - &f * &mx;
    let mut noise = DMatrix::zeros(q, q);
    for (x, y) in inputs.iter().zip(outputs) {
        let r = y - (&f * x + &offset);
        noise += &r * r.transpose();
    }
    Linear {
        f,
        offset,
        noise: noise / n as f64,
    }
}

/// Quadratic regression of `costs` on the points (section 7.2.2.2), in whitened coordinates
/// `z = A (s - mean)` on the standardised cost, with a ridge relative to the features'
/// scale; directions without spread (fewer samples than dimensions, a deterministic start)
/// are left out and get zero curvature. Returns None when the normal equations are singular.
pub fn fit_cost(points: &[DVector<f64>], costs: &[f64], ridge: f64) -> Option<Quadratic> {
    let n = points.len();
    let dim = points[0].len();
    let (m, cov) = mean_and_covariance(points);
    let eig = SymmetricEigen::new(cov);
    let top = eig.eigenvalues.iter().copied().fold(0.0, f64::max);
    let kept: Vec<usize> = (0..dim)
        .filter(|&j| eig.eigenvalues[j] > 1e-12 * top && eig.eigenvalues[j] > 1e-300)
        .collect();
    if kept.is_empty() {
        return Some(Quadratic::zero(dim, m));
    }
    // Rows of `a` are the kept eigenvectors divided by their standard deviations.
    let a = DMatrix::from_fn(kept.len(), dim, |r, c| {
        eig.eigenvectors[(c, kept[r])] / eig.eigenvalues[kept[r]].sqrt()
    });
    let z = DMatrix::from_fn(n, kept.len(), |i, r| (a.row(r) * (&points[i] - &m))[(0, 0)]);
    let (g, h) = fit_whitened_quadratic(&z, costs, ridge)?;
    Some(Quadratic {
        h: a.transpose() * h * &a,
        g: a.transpose() * g,
        at: m,
    })
}

/// Ridge regression of `costs` on a full quadratic in the rows of `z` (n x dim): the
/// gradient and Hessian at z = 0.
pub fn fit_whitened_quadratic(
    z: &DMatrix<f64>,
    costs: &[f64],
    ridge: f64,
) -> Option<(DVector<f64>, DMatrix<f64>)> {
    let (n, dim) = z.shape();
    let mean = costs.iter().sum::<f64>() / n as f64;
    let std = (costs.iter().map(|c| (c - mean).powi(2)).sum::<f64>() / n as f64).sqrt();
    let scale = if std > 0.0 { std } else { 1.0 };
    let pairs: Vec<(usize, usize)> = (0..dim)
        .flat_map(|j| (j..dim).map(move |l| (j, l)))
        .collect();
    let p = 1 + dim + pairs.len();
    let phi = DMatrix::from_fn(n, p, |i, c| match c {
        0 => 1.0,
        c if c <= dim => z[(i, c - 1)],
        c => {
            let (j, l) = pairs[c - 1 - dim];
            z[(i, j)] * z[(i, l)]
        }
    });
    let y = DVector::from_iterator(n, costs.iter().map(|c| (c - mean) / scale));
    let mut gram = phi.transpose() * &phi;
    let lambda = ridge * gram.trace() / p as f64;
    for c in 1..p {
        gram[(c, c)] += lambda;
    }
    let beta = gram.cholesky()?.solve(&(phi.transpose() * y));
    let g = DVector::from_fn(dim, |j, _| beta[1 + j] * scale);
    let mut h = DMatrix::zeros(dim, dim);
    for (i, &(j, l)) in pairs.iter().enumerate() {
        let b = beta[1 + dim + i] * scale;
        if j == l {
            h[(j, j)] = 2.0 * b;
        } else {
            h[(j, l)] = b;
            h[(l, j)] = b;
        }
    }
    Some((g, h))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};

    #[test]
    fn the_whitened_regression_recovers_a_quadratic() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let z = DMatrix::from_fn(60, 3, |_, _| StandardNormal.sample(&mut rng));
        let costs: Vec<f64> = (0..60)
            .map(|i| {
                let (a, b, c) = (z[(i, 0)], z[(i, 1)], z[(i, 2)]);
                3.0 + a - 2.0 * b + 0.5 * (2.0 * a * a + 4.0 * b * b + c * c) + a * c
            })
            .collect();
        let (g, h) = fit_whitened_quadratic(&z, &costs, 1e-9).unwrap();
        assert!(
            (g[0] - 1.0).abs() < 1e-5 && (g[1] + 2.0).abs() < 1e-5,
            "{g}"
        );
        assert!((h[(0, 0)] - 2.0).abs() < 1e-5 && (h[(1, 1)] - 4.0).abs() < 1e-5);
        assert!((h[(0, 2)] - 1.0).abs() < 1e-5 && (h[(2, 0)] - 1.0).abs() < 1e-5);
    }

    #[test]
    fn the_cost_fit_works_in_raw_units_far_from_the_origin() {
        // A narrow cloud around (100, -50) degrees, spreads 1e-3 and 1e-2.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let points: Vec<DVector<f64>> = (0..40)
            .map(|_| {
                let a: f64 = StandardNormal.sample(&mut rng);
                let b: f64 = StandardNormal.sample(&mut rng);
                DVector::from_vec(vec![100.0 + 1e-3 * a, -50.0 + 1e-2 * b])
            })
            .collect();
        let cost = |s: &DVector<f64>| {
            let (x, y) = (s[0] - 100.0, s[1] + 50.0);
            5.0 * x + 3.0 * x * x + x * y + 0.5 * y * y
        };
        let costs: Vec<f64> = points.iter().map(cost).collect();
        let q = fit_cost(&points, &costs, 1e-9).unwrap();
        let at_origin = q.linear() + &q.h * DVector::from_vec(vec![100.0, -50.0]);
        assert!((at_origin[0] - 5.0).abs() < 1e-3, "{at_origin}");
        assert!((q.h[(0, 0)] - 6.0).abs() < 1e-2 && (q.h[(0, 1)] - 1.0).abs() < 1e-2);
    }

    #[test]
    fn the_dynamics_fit_recovers_a_linear_map_and_ignores_constant_inputs() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let inputs: Vec<DVector<f64>> = (0..30)
            .map(|_| {
                let a: f64 = StandardNormal.sample(&mut rng);
                let b: f64 = StandardNormal.sample(&mut rng);
                DVector::from_vec(vec![7.0, a, b])
            })
            .collect();
        let outputs: Vec<DVector<f64>> = inputs
            .iter()
            .map(|x| DVector::from_vec(vec![1.0 + 2.0 * x[1] - x[2]]))
            .collect();
        let lin = fit_linear(&inputs, &outputs, 1e-9);
        assert_eq!(lin.f[(0, 0)], 0.0);
        assert!((lin.f[(0, 1)] - 2.0).abs() < 1e-6 && (lin.f[(0, 2)] + 1.0).abs() < 1e-6);
        assert!((lin.offset[0] - 1.0).abs() < 1e-6 && lin.noise[(0, 0)] < 1e-12);
    }
}
