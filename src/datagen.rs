//! Synthetic data for tests, benchmarks and examples: isotropic Gaussian blobs, like
//! scikit-learn's `make_blobs`, generated from a seed.

use ndarray::Array2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// `n` points in `d` dimensions around `centers` random centres drawn uniformly in
/// `[-10, 10]^d`, with standard deviation `spread`. Returns the points and their blob index.
pub fn blobs(
    n: usize,
    d: usize,
    centers: usize,
    spread: f64,
    seed: u64,
) -> (Array2<f64>, Vec<usize>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let c = Array2::from_shape_fn((centers, d), |_| rng.random_range(-10.0..10.0));
    let labels: Vec<usize> = (0..n).map(|i| i % centers).collect();
    let x = Array2::from_shape_fn((n, d), |(i, j)| {
        let z: f64 = rng.sample(StandardNormal);
        c[(labels[i], j)] + spread * z
    });
    (x, labels)
}
