//! Clustering algorithms of the thesis, free of I/O.
//!
//! Every algorithm follows the same shape (borrowed from linfa): a parameter struct with
//! documented defaults, a `check` that turns it into validated parameters, and a `fit` that
//! takes a dense row-major data matrix and returns a small result type. Nothing here knows about
//! HTTP, gRPC or the database: the service layer in `crate::service` calls these functions.
//!
//! - [`kmeans`]: Lloyd's K-means with k-means++ seeding and restarts (thesis section 2.2).
//! - [`weights`]: Gap-Ratio (eq. 2.8-2.14) and coefficient-of-variation (eq. 2.6) feature
//!   weights and the weighted feature map of eq. 2.15.
//! - [`agglomerative`]: hierarchical clustering (ward, average, complete, single) with the
//!   nearest-neighbour-chain algorithm, on features or on a precomputed distance matrix.
//! - [`dense`]: the matrix-product kernels both of them use for squared distances.
//! - [`projection`]: the principal plane of an embedding, to draw it.

pub mod agglomerative;
pub mod dense;
pub mod dispatch;
pub mod ensemble;
pub mod gdl;
pub mod jule;
pub mod kmeans;
pub mod mvnet;
pub mod network;
pub mod projection;
pub mod weights;

use thiserror::Error;

/// Why a clustering could not run. Each variant is one rule on the input, so that callers can
/// name the offending field.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ClusterError {
    #[error("the data has no rows")]
    EmptyData,
    #[error("the data has no columns")]
    NoFeatures,
    #[error("k must be between 1 and the number of items ({n_items}), got {k}")]
    InvalidK { k: usize, n_items: usize },
    #[error("value at row {row}, column {col} is not finite")]
    NonFinite { row: usize, col: usize },
    #[error("{name} must be {rule}, got {value}")]
    InvalidParam {
        name: &'static str,
        rule: &'static str,
        value: String,
    },
    #[error(
        "value at row {row}, column {col} is {value:e}, beyond the largest accepted magnitude {MAX_ABS_VALUE:e}"
    )]
    TooLarge { row: usize, col: usize, value: f64 },
    #[error("the distance matrix must be square and symmetric with a zero diagonal: {0}")]
    InvalidDistances(String),
    #[error("network training failed: {0}")]
    Training(String),
    #[error("interrupted: {0:?}")]
    Interrupted(crate::work::Interrupted),
}

impl From<crate::work::Interrupted> for ClusterError {
    fn from(i: crate::work::Interrupted) -> Self {
        ClusterError::Interrupted(i)
    }
}

/// Largest magnitude of a feature value. Squared distances, variances and inertias sum
/// squares of differences over rows and columns; below 1e100 they stay far inside `f64`
/// (4e200 per squared difference, times up to 1e100 terms). Every algorithm checks it
/// through [`check_data`], so data near the overflow limit is refused the same way by all of
/// them instead of giving a panic in one and a non-finite inertia in another. (Single
/// precision K-means rescales its working copy by a power of two, see `kmeans`.)
pub const MAX_ABS_VALUE: f64 = 1e100;

impl ClusterError {
    pub(crate) fn param(name: &'static str, rule: &'static str, value: impl ToString) -> Self {
        ClusterError::InvalidParam {
            name,
            rule,
            value: value.to_string(),
        }
    }
}

/// Checks the rules every feature matrix must satisfy: non-empty, finite, at most
/// [`MAX_ABS_VALUE`] in magnitude, and `k` in range.
pub fn check_data(data: ndarray::ArrayView2<f64>, k: usize) -> Result<(), ClusterError> {
    let (n, d) = data.dim();
    if n == 0 {
        return Err(ClusterError::EmptyData);
    }
    if d == 0 {
        return Err(ClusterError::NoFeatures);
    }
    if k < 1 || k > n {
        return Err(ClusterError::InvalidK { k, n_items: n });
    }
    if let Some(((row, col), &value)) = data
        .indexed_iter()
        .find(|(_, v)| !(v.is_finite() && v.abs() <= MAX_ABS_VALUE))
    {
        return Err(if value.is_finite() {
            ClusterError::TooLarge { row, col, value }
        } else {
            ClusterError::NonFinite { row, col }
        });
    }
    Ok(())
}
