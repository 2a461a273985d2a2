//! External clustering metrics: compare a clustering with ground-truth classes.
//!
//! - NMI with arithmetic normalisation, `MI / ((H(U) + H(V)) / 2)`, as scikit-learn's
//!   `normalized_mutual_info_score` (natural logarithms; the ratio does not depend on the base).
//! - Purity (eq. 3.2): each cluster votes for its majority class.
//! - Fowlkes-Mallows index (eq. 6.8) and its per-sample local form (eq. 6.9).
//! - Adjusted Rand index (Hubert and Arabie 1985).
//! - `MIX_beta = beta NMI + (1 - beta) PUR` (eq. 4.9).
//!
//! Labels are dense integer codes; [`encode`] turns arbitrary labels into codes.

use std::collections::{BTreeMap, HashMap};
use std::hash::Hash;

/// Maps labels of any hashable type to codes `0..m` in order of first appearance.
pub fn encode<T: Hash + Eq + Clone>(labels: &[T]) -> Vec<usize> {
    let mut codes = HashMap::new();
    labels
        .iter()
        .map(|l| {
            let next = codes.len();
            *codes.entry(l.clone()).or_insert(next)
        })
        .collect()
}

/// Contingency table `n_ij = |class i ∩ cluster j|` with its marginals.
struct Contingency {
    /// Ordered, so that sums over the cells (and so the scores) are bit-for-bit repeatable.
    cells: BTreeMap<(usize, usize), usize>,
    class_sizes: Vec<usize>,
    cluster_sizes: Vec<usize>,
    n: usize,
}

impl Contingency {
    fn new(truth: &[usize], pred: &[usize]) -> Self {
        assert_eq!(truth.len(), pred.len(), "label vectors differ in length");
        let classes = truth.iter().max().map_or(0, |m| m + 1);
        let clusters = pred.iter().max().map_or(0, |m| m + 1);
        let mut cells = BTreeMap::new();
        let mut class_sizes = vec![0; classes];
        let mut cluster_sizes = vec![0; clusters];
        for (&t, &p) in truth.iter().zip(pred) {
            *cells.entry((t, p)).or_insert(0) += 1;
            class_sizes[t] += 1;
            cluster_sizes[p] += 1;
        }
        Contingency {
            cells,
            class_sizes,
            cluster_sizes,
            n: truth.len(),
        }
    }
}

fn entropy(sizes: &[usize], n: usize) -> f64 {
    let n = n as f64;
    sizes
        .iter()
        .filter(|&&s| s > 0)
        .map(|&s| {
            let p = s as f64 / n;
            -p * p.ln()
        })
        .sum()
}

fn pairs(x: usize) -> f64 {
    (x as f64) * (x as f64 - 1.0) / 2.0
}

/// Normalized mutual information (arithmetic mean normalisation). 1 when both labelings have
/// a single group (a perfect match), 0 when the mutual information is zero otherwise.
pub fn nmi(truth: &[usize], pred: &[usize]) -> f64 {
    let c = Contingency::new(truth, pred);
    let n_classes = c.class_sizes.iter().filter(|&&s| s > 0).count();
    let n_clusters = c.cluster_sizes.iter().filter(|&&s| s > 0).count();
    if n_classes == n_clusters && n_classes <= 1 {
        return 1.0;
    }
    let n = c.n as f64;
    let mi: f64 = c
        .cells
        .iter()
        .map(|(&(i, j), &nij)| {
            let nij = nij as f64;
            let (a, b) = (c.class_sizes[i] as f64, c.cluster_sizes[j] as f64);
            nij / n * (n * nij / (a * b)).ln()
        })
        .sum();
    if mi <= 0.0 {
        return 0.0;
    }
    let h = (entropy(&c.class_sizes, c.n) + entropy(&c.cluster_sizes, c.n)) / 2.0;
    (mi / h).min(1.0)
}

/// Purity (eq. 3.2): the fraction of items in the majority class of their cluster.
pub fn purity(truth: &[usize], pred: &[usize]) -> f64 {
    let c = Contingency::new(truth, pred);
    if c.n == 0 {
        return 1.0;
    }
    let mut best = vec![0usize; c.cluster_sizes.len()];
    for (&(_, j), &nij) in &c.cells {
        best[j] = best[j].max(nij);
    }
    best.iter().sum::<usize>() as f64 / c.n as f64
}

/// Fowlkes-Mallows index (eq. 6.8) over pairs of items: `TP / sqrt((TP+FP)(TP+FN))`; 0 when
/// there is no true-positive pair, as scikit-learn.
pub fn fowlkes_mallows(truth: &[usize], pred: &[usize]) -> f64 {
    let c = Contingency::new(truth, pred);
    let tp: f64 = c.cells.values().map(|&v| pairs(v)).sum();
    if tp == 0.0 {
        return 0.0;
    }
    let pred_pairs: f64 = c.cluster_sizes.iter().map(|&v| pairs(v)).sum();
    let true_pairs: f64 = c.class_sizes.iter().map(|&v| pairs(v)).sum();
    (tp / pred_pairs).sqrt() * (tp / true_pairs).sqrt()
}

/// Local Fowlkes-Mallows score of each item (eq. 6.9): the index restricted to the pairs that
/// contain the item. An item alone in its class and its cluster scores 1; alone in only one of
/// them, 0.
pub fn fowlkes_mallows_local(truth: &[usize], pred: &[usize]) -> Vec<f64> {
    let c = Contingency::new(truth, pred);
    truth
        .iter()
        .zip(pred)
        .map(|(&t, &p)| local_fm(c.cells[&(t, p)], c.cluster_sizes[p], c.class_sizes[t]))
        .collect()
}

/// Eq. 6.9 for one item from the sizes of its cell, its cluster and its class (the item
/// included).
fn local_fm(cell: usize, cluster: usize, class: usize) -> f64 {
    let tp = (cell - 1) as f64;
    let in_cluster = (cluster - 1) as f64;
    let in_class = (class - 1) as f64;
    if in_cluster == 0.0 && in_class == 0.0 {
        1.0
    } else if tp == 0.0 {
        0.0
    } else {
        tp / (in_cluster * in_class).sqrt()
    }
}

/// Global (eq. 6.8) and local (eq. 6.9) Fowlkes-Mallows at once, for codes below `classes`
/// and `clusters`, with a dense contingency table in `cells` (reused by the caller): the
/// same values as [`fowlkes_mallows`] and [`fowlkes_mallows_local`] without their hash map
/// and allocations, for the view scores' hot loop (millions of small problems).
pub fn fowlkes_mallows_dense(
    truth: &[usize],
    pred: &[usize],
    (classes, clusters): (usize, usize),
    cells: &mut Vec<usize>,
    local: &mut Vec<f64>,
) -> f64 {
    let width = clusters + 1;
    cells.clear();
    // Rows 0..classes: cells; row `classes`: cluster sizes; column `clusters`: class sizes.
    cells.resize((classes + 1) * width, 0);
    for (&t, &p) in truth.iter().zip(pred) {
        cells[t * width + p] += 1;
        cells[t * width + clusters] += 1;
        cells[classes * width + p] += 1;
    }
    local.clear();
    local.extend(truth.iter().zip(pred).map(|(&t, &p)| {
        local_fm(
            cells[t * width + p],
            cells[classes * width + p],
            cells[t * width + clusters],
        )
    }));
    let (mut tp, mut pred_pairs, mut true_pairs) = (0.0, 0.0, 0.0);
    for t in 0..classes {
        for p in 0..clusters {
            tp += pairs(cells[t * width + p]);
        }
        true_pairs += pairs(cells[t * width + clusters]);
    }
    for p in 0..clusters {
        pred_pairs += pairs(cells[classes * width + p]);
    }
    if tp == 0.0 {
        0.0
    } else {
        (tp / pred_pairs).sqrt() * (tp / true_pairs).sqrt()
    }
}

/// Adjusted Rand index: the Rand index corrected for chance, 1 for identical partitions.
pub fn adjusted_rand(truth: &[usize], pred: &[usize]) -> f64 {
    let c = Contingency::new(truth, pred);
    let index: f64 = c.cells.values().map(|&v| pairs(v)).sum();
    let a: f64 = c.class_sizes.iter().map(|&v| pairs(v)).sum();
    let b: f64 = c.cluster_sizes.iter().map(|&v| pairs(v)).sum();
    let total = pairs(c.n);
    if total == 0.0 {
        return 1.0;
    }
    let expected = a * b / total;
    let max = (a + b) / 2.0;
    if max == expected {
        return 1.0;
    }
    (index - expected) / (max - expected)
}

/// `MIX_beta` (eq. 4.9), the thesis's combined criterion.
pub fn mix(beta: f64, nmi: f64, purity: f64) -> f64 {
    beta * nmi + (1.0 - beta) * purity
}

/// All global metrics of one clustering.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Scores {
    pub nmi: f64,
    pub purity: f64,
    pub fmi: f64,
    pub ari: f64,
}

impl Scores {
    pub fn compute(truth: &[usize], pred: &[usize]) -> Scores {
        Scores {
            nmi: nmi(truth, pred),
            purity: purity(truth, pred),
            fmi: fowlkes_mallows(truth, pred),
            ari: adjusted_rand(truth, pred),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identical_partitions_score_one() {
        let a = [0, 0, 1, 1, 2, 2];
        let b = [2, 2, 0, 0, 1, 1];
        let s = Scores::compute(&a, &b);
        for v in [s.nmi, s.purity, s.fmi, s.ari] {
            assert!((v - 1.0).abs() < 1e-12, "{s:?}");
        }
        assert!(fowlkes_mallows_local(&a, &b).iter().all(|&v| v == 1.0));
    }

    #[test]
    fn purity_by_hand() {
        // clusters {0,0,1} and {1,1,1}: majorities 2 and 3 of 6.
        assert!((purity(&[0, 0, 1, 1, 1, 1], &[0, 0, 0, 1, 1, 1]) - 5.0 / 6.0).abs() < 1e-12);
    }

    #[test]
    fn fmi_by_hand() {
        // truth {a,a,b}, pred {x,x,x}: TP = 1, pred pairs 3, true pairs 1 -> sqrt(1/3).
        assert!((fowlkes_mallows(&[0, 0, 1], &[0, 0, 0]) - (1.0f64 / 3.0).sqrt()).abs() < 1e-12);
        let local = fowlkes_mallows_local(&[0, 0, 1], &[0, 0, 0]);
        assert!((local[0] - 1.0 / 2f64.sqrt()).abs() < 1e-12);
        assert_eq!(local[2], 0.0);
    }

    #[test]
    fn single_cluster_limit_cases() {
        assert_eq!(nmi(&[0, 0, 0], &[0, 0, 0]), 1.0);
        assert_eq!(nmi(&[0, 1, 2], &[0, 0, 0]), 0.0);
    }

    #[test]
    fn encode_is_first_appearance() {
        assert_eq!(encode(&["b", "a", "b", "c"]), vec![0, 1, 0, 2]);
    }

    #[test]
    fn dense_fowlkes_mallows_equals_the_general_one() {
        let truth = [0, 0, 1, 1, 2, 2, 2, 0, 3];
        for pred in [
            [0, 0, 1, 1, 2, 2, 2, 0, 3],
            [0, 1, 0, 1, 2, 2, 0, 0, 1],
            [0; 9],
        ] {
            let (mut cells, mut local) = (Vec::new(), Vec::new());
            let g = fowlkes_mallows_dense(&truth, &pred, (4, 4), &mut cells, &mut local);
            assert!((g - fowlkes_mallows(&truth, &pred)).abs() < 1e-12);
            assert_eq!(local, fowlkes_mallows_local(&truth, &pred));
        }
    }

    #[test]
    fn mix_interpolates() {
        assert_eq!(mix(0.25, 1.0, 0.0), 0.25);
    }
}
