//! Feature weights for weighted K-means (thesis chapter 2).
//!
//! - Gap-Ratio weights (eq. 2.8 to 2.14): for each feature, sort the values, take the gaps
//!   between consecutive values, and divide the largest gap by the mean of the other gaps. A
//!   feature whose values split into well separated groups gets a large ratio.
//! - Coefficient-of-variation weights (eq. 2.6): `sigma_j / |mu_j|`.
//!
//! Both are computed on the raw data, normalised to sum to one, and applied after z-score
//! normalisation (eq. 2.4) through the feature map `x_ij -> sqrt(w_j^p) x_ij` (eq. 2.15), so
//! that plain K-means on the mapped data is the weighted K-means of eq. 2.7.
//!
//! Limit cases get defined values instead of NaN (documented on each function).

use ndarray::{Array1, Array2, ArrayView2, Axis};

/// Which statistic weighs the features.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WeightKind {
    GapRatio,
    CoefficientOfVariation,
}

/// Gap ratio of each column (eq. 2.13), before normalisation.
///
/// Defined cases: fewer than 3 rows leave no "other gaps" to average, so every ratio is 1 (no
/// feature preferred); a constant column has ratio 0 (it cannot separate anything); a column
/// whose other gaps are all zero (two distinct values) has an infinite ratio, handled by
/// [`normalise`].
pub fn gap_ratios(data: ArrayView2<f64>) -> Array1<f64> {
    let m = data.nrows();
    data.columns()
        .into_iter()
        .map(|col| {
            if m < 3 {
                return 1.0;
            }
            let mut v = col.to_vec();
            v.sort_by(f64::total_cmp);
            let gaps: Vec<f64> = v.windows(2).map(|w| w[1] - w[0]).collect();
            // First index of the largest gap (eq. 2.10); ties keep the first, as argmax does.
            let (_, largest) =
                gaps.iter()
                    .enumerate()
                    .fold(
                        (0, f64::NEG_INFINITY),
                        |acc, (i, &g)| if g > acc.1 { (i, g) } else { acc },
                    );
            if largest == 0.0 {
                return 0.0;
            }
            let mean_other = (gaps.iter().sum::<f64>() - largest) / (m as f64 - 2.0);
            if mean_other <= 0.0 {
                f64::INFINITY
            } else {
                largest / mean_other
            }
        })
        .collect()
}

/// Coefficient of variation `sigma_j / |mu_j|` of each column (population standard deviation).
///
/// Defined cases: a constant column has 0; a non-constant column with zero mean has an
/// infinite coefficient, handled by [`normalise`].
pub fn coefficients_of_variation(data: ArrayView2<f64>) -> Array1<f64> {
    let mean = data.mean_axis(Axis(0)).expect("non-empty data");
    let std = data.std_axis(Axis(0), 0.0);
    mean.iter()
        .zip(&std)
        .map(|(&mu, &sd)| {
            if sd == 0.0 {
                0.0
            } else if mu == 0.0 {
                f64::INFINITY
            } else {
                sd / mu.abs()
            }
        })
        .collect()
}

/// Scales non-negative scores to weights summing to one (eq. 2.14).
///
/// Infinite scores are the limit of the formula: they share the whole weight equally and the
/// finite ones get zero. All-zero scores (every column constant) give equal weights.
pub fn normalise(scores: &Array1<f64>) -> Array1<f64> {
    let n = scores.len() as f64;
    let infinite = scores.iter().filter(|v| v.is_infinite()).count();
    if infinite > 0 {
        return scores.mapv(|v| {
            if v.is_infinite() {
                1.0 / infinite as f64
            } else {
                0.0
            }
        });
    }
    let total: f64 = scores.sum();
    if total <= 0.0 {
        return Array1::from_elem(scores.len(), 1.0 / n);
    }
    scores / total
}

/// Normalised feature weights of `kind`, computed on the raw data.
pub fn feature_weights(data: ArrayView2<f64>, kind: WeightKind) -> Array1<f64> {
    let scores = match kind {
        WeightKind::GapRatio => gap_ratios(data),
        WeightKind::CoefficientOfVariation => coefficients_of_variation(data),
    };
    normalise(&scores)
}

/// Z-score normalisation (eq. 2.4) with population standard deviation, as scikit-learn's
/// `StandardScaler`. A constant column becomes all zeros.
pub fn standardize(data: ArrayView2<f64>) -> Array2<f64> {
    let mean = data.mean_axis(Axis(0)).expect("non-empty data");
    let std = data
        .std_axis(Axis(0), 0.0)
        .mapv(|s| if s > 0.0 { s } else { 1.0 });
    (&data - &mean) / &std
}

/// The feature map of eq. 2.15 with exponent `p` (eq. 2.7): z-score, then scale column `j` by
/// `sqrt(w_j^p)`.
pub fn weighted_feature_map(
    data: ArrayView2<f64>,
    weights: &Array1<f64>,
    exponent: f64,
) -> Array2<f64> {
    let scale = weights.mapv(|w| w.powf(exponent).sqrt());
    standardize(data) * &scale
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::array;

    #[test]
    fn gap_ratio_by_hand() {
        // Sorted values 0, 1, 2, 10: gaps 1, 1, 8; largest 8, mean of the others 1.
        let x = array![[0.0], [10.0], [1.0], [2.0]];
        assert_eq!(gap_ratios(x.view())[0], 8.0);
    }

    #[test]
    fn separated_feature_gets_the_larger_weight() {
        let x = array![[0.0, 1.0], [0.1, 2.0], [0.2, 3.0], [5.0, 4.0], [5.1, 5.0]];
        let w = feature_weights(x.view(), WeightKind::GapRatio);
        assert!((w.sum() - 1.0).abs() < 1e-12);
        assert!(w[0] > w[1]);
    }

    #[test]
    fn constant_column_gets_zero_weight_and_no_nan() {
        let x = array![[1.0, 3.0], [1.0, 4.0], [1.0, 9.0]];
        for kind in [WeightKind::GapRatio, WeightKind::CoefficientOfVariation] {
            let w = feature_weights(x.view(), kind);
            assert_eq!(w[0], 0.0);
            assert_eq!(w[1], 1.0);
            assert!(
                weighted_feature_map(x.view(), &w, 2.0)
                    .iter()
                    .all(|v| v.is_finite())
            );
        }
    }

    #[test]
    fn all_constant_gives_equal_weights() {
        let x = array![[1.0, 2.0], [1.0, 2.0], [1.0, 2.0]];
        assert_eq!(
            feature_weights(x.view(), WeightKind::GapRatio),
            array![0.5, 0.5]
        );
    }

    #[test]
    fn fewer_than_three_rows_gives_equal_weights() {
        let x = array![[1.0, 2.0], [3.0, 7.0]];
        assert_eq!(
            feature_weights(x.view(), WeightKind::GapRatio),
            array![0.5, 0.5]
        );
    }

    #[test]
    fn two_valued_feature_takes_the_weight() {
        // Column 0 has values {0, 1}: all gaps but one are zero, an infinite ratio.
        let x = array![[0.0, 1.0], [0.0, 2.5], [1.0, 3.0], [1.0, 7.0]];
        assert_eq!(
            feature_weights(x.view(), WeightKind::GapRatio),
            array![1.0, 0.0]
        );
    }

    #[test]
    fn coefficient_of_variation_by_hand() {
        // mean 2, population std sqrt(2/3)
        let x = array![[1.0], [2.0], [3.0]];
        let cv = coefficients_of_variation(x.view());
        assert!((cv[0] - (2.0f64 / 3.0).sqrt() / 2.0).abs() < 1e-12);
    }

    #[test]
    fn zero_mean_column_gets_the_weight() {
        let x = array![[-1.0, 1.0], [1.0, 2.0], [0.0, 3.0]];
        assert_eq!(
            feature_weights(x.view(), WeightKind::CoefficientOfVariation),
            array![1.0, 0.0]
        );
    }
}
