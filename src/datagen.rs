//! Synthetic data for tests, benchmarks and examples: isotropic Gaussian blobs, like
//! scikit-learn's `make_blobs`, generated from a seed, and hostile image files.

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

/// A well-formed 1 x 1 PNG whose header then claims `width x height` pixels (with a valid
/// checksum) and holds no matching pixel data: what a decompression bomb looks like to a
/// server that trusts headers.
pub fn png_declaring_size(width: u32, height: u32) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    image::RgbImage::new(1, 1)
        .write_to(&mut out, image::ImageFormat::Png)
        .expect("encode to memory");
    let mut bytes = out.into_inner();
    // IHDR: length at 8..12, type at 12..16, width and height at 16..24, CRC over 12..29.
    bytes[16..20].copy_from_slice(&width.to_be_bytes());
    bytes[20..24].copy_from_slice(&height.to_be_bytes());
    let crc = png_crc32(&bytes[12..29]);
    bytes[29..33].copy_from_slice(&crc.to_be_bytes());
    bytes
}

/// CRC-32 (ISO 3309) as PNG chunks use it.
fn png_crc32(data: &[u8]) -> u32 {
    let mut crc = 0xFFFF_FFFFu32;
    for &b in data {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}
