//! Agglomerative (hierarchical) clustering with the nearest-neighbour-chain algorithm.
//!
//! Written here rather than taken from a crate because it is a thesis algorithm on the hot
//! path (chapters 3 to 6 cluster thousands of small problems and large feature sets with it)
//! and the crates on crates.io either hold only a condensed matrix with generic dispatch per
//! element (`kodama`) or lack the ward formula on squared distances that keeps this exact.
//!
//! NN-chain (Murtagh 1983; Müllner 2011, "Modern hierarchical, agglomerative clustering
//! algorithms", section 3) follows nearest neighbours until two clusters are each other's
//! nearest, merges them, and keeps the rest of the chain, which stays valid for the
//! *reducible* linkages implemented here (ward, average, complete, single). Distances of the
//! merged cluster follow the Lance-Williams formulas. Time is O(n^2) after the O(n^2 d) distance
//! matrix, memory one `n x n` matrix of doubles (800 MB at n = 10,000).
//!
//! The output is a dendrogram in SciPy's `linkage` format (merges sorted by height, new
//! clusters numbered `n, n+1, ...`), so results can be compared with SciPy and scikit-learn
//! directly: on data without ties the labels of [`Dendrogram::cut`] are theirs up to a
//! renaming of the clusters.

use ndarray::{Array2, ArrayView2};

use super::ClusterError;
#[cfg(test)]
use super::dense::pairwise_sq_distances;
use super::dense::{first_min, mirror_upper_triangle, pairwise_sq_distances_until, simd_kernel};
use crate::work::{Cost, Interrupted, Stop};

/// How the distance between two clusters is derived from the distances between their members.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Linkage {
    /// Minimum increase of the within-cluster variance (Ward 1963); Euclidean distances only.
    #[default]
    Ward,
    /// Mean of all pairwise distances (UPGMA).
    Average,
    /// Largest pairwise distance.
    Complete,
    /// Smallest pairwise distance.
    Single,
}

impl Linkage {
    pub fn parse(name: &str) -> Option<Linkage> {
        match name {
            "ward" => Some(Linkage::Ward),
            "average" => Some(Linkage::Average),
            "complete" => Some(Linkage::Complete),
            "single" => Some(Linkage::Single),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Linkage::Ward => "ward",
            Linkage::Average => "average",
            Linkage::Complete => "complete",
            Linkage::Single => "single",
        }
    }

    /// Lance-Williams update: distance from cluster `k` to the union of `i` and `j`.
    /// For ward the arguments are squared distances.
    #[inline(always)]
    pub fn update(self, d_ki: f64, d_kj: f64, d_ij: f64, n_i: f64, n_j: f64, n_k: f64) -> f64 {
        match self {
            Linkage::Ward => {
                ((n_i + n_k) * d_ki + (n_j + n_k) * d_kj - n_k * d_ij) / (n_i + n_j + n_k)
            }
            Linkage::Average => (n_i * d_ki + n_j * d_kj) / (n_i + n_j),
            Linkage::Complete => d_ki.max(d_kj),
            Linkage::Single => d_ki.min(d_kj),
        }
    }
}

/// One merge of the dendrogram, as a row of SciPy's linkage matrix.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Merge {
    /// Smaller id of the two merged clusters (`< n` for a leaf, `n + i` for the i-th merge).
    pub left: usize,
    pub right: usize,
    /// Linkage distance between the two clusters.
    pub height: f64,
    /// Number of leaves under the new cluster.
    pub size: usize,
}

/// A full hierarchy of `n_leaves` items: `n_leaves - 1` merges sorted by height.
#[derive(Debug, Clone)]
pub struct Dendrogram {
    pub n_leaves: usize,
    pub merges: Vec<Merge>,
}

/// Parameters of agglomerative clustering cut into `k` clusters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AgglomerativeParams {
    pub k: usize,
    pub linkage: Linkage,
}

impl AgglomerativeParams {
    pub fn new(k: usize) -> Self {
        AgglomerativeParams {
            k,
            linkage: Linkage::Ward,
        }
    }

    /// Clusters the rows of `data` (Euclidean distances) into `k` clusters.
    pub fn fit(&self, data: ArrayView2<f64>) -> Result<Vec<usize>, ClusterError> {
        self.fit_until(data, &Stop::never())
    }

    /// [`AgglomerativeParams::fit`], checking `stop` while the distances are computed and
    /// every few merges of the chain.
    pub fn fit_until(
        &self,
        data: ArrayView2<f64>,
        stop: &Stop,
    ) -> Result<Vec<usize>, ClusterError> {
        super::check_data(data, self.k)?;
        Ok(linkage_from_features_until(data, self.linkage, stop)?.cut(self.k))
    }

    /// Peak memory and arithmetic of a fit on `n` rows of `d` features: the `n x n` working
    /// matrix dominates (8 n^2 bytes: 320 GB at n = 200,000).
    pub fn cost(n: usize, d: usize) -> Cost {
        let (n, d) = (n as f64, d as f64);
        Cost::values(n * n, 8)
            .plus(Cost::values(n * 8.0, 8))
            .plus(Cost::flops(n * n * d + 3.0 * n * n))
    }

    /// Clusters `n` items given their `n x n` distance matrix into `k` clusters.
    pub fn fit_precomputed(&self, distances: Array2<f64>) -> Result<Vec<usize>, ClusterError> {
        let n = distances.nrows();
        if n == 0 {
            return Err(ClusterError::EmptyData);
        }
        if self.k < 1 || self.k > n {
            return Err(ClusterError::InvalidK {
                k: self.k,
                n_items: n,
            });
        }
        Ok(linkage_from_distances(distances, self.linkage)?.cut(self.k))
    }
}

/// Dendrogram of the rows of `data` under Euclidean distances. `data` must be non-empty and
/// finite (see [`super::check_data`]).
pub fn linkage_from_features(data: ArrayView2<f64>, linkage: Linkage) -> Dendrogram {
    match linkage_from_features_until(data, linkage, &Stop::never()) {
        Ok(d) => d,
        Err(_) => unreachable!("Stop::never() does not interrupt"),
    }
}

/// [`linkage_from_features`], interrupted by `stop`.
pub fn linkage_from_features_until(
    data: ArrayView2<f64>,
    linkage: Linkage,
    stop: &Stop,
) -> Result<Dendrogram, Interrupted> {
    let mut d = pairwise_sq_distances_until(data, stop)?;
    if linkage != Linkage::Ward {
        d.mapv_inplace(f64::sqrt);
    }
    nn_chain(d, linkage, stop)
}

/// Dendrogram from a precomputed distance matrix (for example `1 - A` of a co-association
/// matrix). The matrix must be square, finite, non-negative and symmetric with a zero diagonal;
/// for ward the distances are taken as Euclidean.
pub fn linkage_from_distances(
    mut d: Array2<f64>,
    linkage: Linkage,
) -> Result<Dendrogram, ClusterError> {
    check_distances(d.view())?;
    if !d.is_standard_layout() {
        d = d.as_standard_layout().into_owned();
    }
    // Exactly symmetric (the check allows rounding): the chain's rows replay merges on the
    // assumption that both copies of a distance are equal.
    mirror_upper_triangle(&mut d);
    if linkage == Linkage::Ward {
        d.mapv_inplace(|v| v * v);
    }
    nn_chain(d, linkage, &Stop::never())
        .map_err(|_| ClusterError::Interrupted(Interrupted::Cancelled))
}

fn check_distances(d: ArrayView2<f64>) -> Result<(), ClusterError> {
    let n = d.nrows();
    if d.ncols() != n {
        return Err(ClusterError::InvalidDistances(format!(
            "shape {} x {}",
            n,
            d.ncols()
        )));
    }
    for i in 0..n {
        if d[(i, i)] != 0.0 {
            return Err(ClusterError::InvalidDistances(format!(
                "d[{i}][{i}] = {}",
                d[(i, i)]
            )));
        }
        for j in 0..i {
            let (a, b) = (d[(i, j)], d[(j, i)]);
            if !a.is_finite() || a < 0.0 {
                return Err(ClusterError::InvalidDistances(format!("d[{i}][{j}] = {a}")));
            }
            if (a - b).abs() > 1e-9 * a.abs().max(1.0) {
                return Err(ClusterError::InvalidDistances(format!(
                    "d[{i}][{j}] = {a} but d[{j}][{i}] = {b}"
                )));
            }
        }
    }
    Ok(())
}

/// The NN-chain loop on a full symmetric working matrix (consumed); see [`ChainMatrix`] for
/// how the matrix is kept.
fn nn_chain(d: Array2<f64>, linkage: Linkage, stop: &Stop) -> Result<Dendrogram, Interrupted> {
    let n = d.nrows();
    let mut m = ChainMatrix::new(d);
    let mut chain: Vec<usize> = Vec::with_capacity(n);
    let mut raw: Vec<(usize, usize, f64)> = Vec::with_capacity(n.saturating_sub(1));
    for merge in 1..n {
        if merge % 256 == 0 {
            stop.check()?;
        }
        if chain.is_empty() {
            chain.push(m.first_live());
        }
        let (a, b, dist) = loop {
            let a = *chain.last().expect("chain is not empty");
            let prev = chain.len().checked_sub(2).map(|p| chain[p]);
            let (b, best) = m.nearest(a, prev, linkage);
            if Some(b) == prev {
                chain.truncate(chain.len() - 2);
                break (a, b, best);
            }
            chain.push(b);
        };
        let height = if linkage == Linkage::Ward {
            dist.max(0.0).sqrt()
        } else {
            dist
        };
        raw.push((a, b, height));
        m.merge(a, b, dist, linkage);
    }
    Ok(Dendrogram::from_unsorted(n, raw))
}

/// The working matrix of the NN-chain: distances between the current clusters ("slots";
/// slot `s` starts as leaf `s` and the union of a merge lives on in one of the two slots),
/// row-major `n x n`, with `+inf` on the diagonal and towards retired slots.
///
/// Two things keep it fast on large matrices (800 MB at n = 10,000):
/// - A merge writes the new distances into the row of the surviving slot only, never into
///   its column: each column write is a cache miss one row (`8 n` bytes) away from the last,
///   and these writes were two thirds of the loop's time at n = 10,000. A row misses the
///   merges since it was last read (`synced`) and replays them when it is next read
///   ([`ChainMatrix::refresh`]), which costs no cache misses. (Copying the entries from the
///   newer rows instead, an earlier version, was a cache miss per entry and most of the
///   loop's time.)
/// - Rows are scanned and updated whole, contiguously and vectorised, rather than through a
///   list of active slots; retired slots read as `+inf`. (Compacting the matrix to the live
///   slots once half or three quarters were retired was tried: the copies cost more than the
///   shorter scans saved, 0.56-0.72 s against 0.49 s for the loop at n = 10,000.)
struct ChainMatrix {
    dm: Vec<f64>,
    width: usize,
    alive: Vec<bool>,
    size: Vec<f64>,
    /// Row `k` holds the current distances as of the first `synced[k]` merges.
    synced: Vec<usize>,
    /// Every merge so far, in order.
    events: Vec<MergeEvent>,
    /// No slot below this one is alive.
    first_live: usize,
}

/// Merges to replay on a row above which the row is first fetched whole: the replay reads
/// it at random places, each a cache miss, while a sequential fetch streams it into cache.
const PREFETCH_ABOVE: usize = 32;

/// Asks the processor to bring `row` into the L2 cache, one prefetch per cache line, so that
/// the replay's scattered reads wait for one streamed fetch rather than a miss each.
fn prefetch_row(row: &[f64]) {
    #[cfg(target_arch = "x86_64")]
    for line in row.chunks(8) {
        // SAFETY: a prefetch has no architectural effect; the pointer is valid anyway.
        unsafe {
            std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T1 }>(
                line.as_ptr().cast(),
            )
        };
    }
}

/// One merge, as [`ChainMatrix::refresh`] replays it.
struct MergeEvent {
    /// Slot `a` was merged into slot `b` at distance `dist`, with `n_a` and `n_b` members.
    a: usize,
    b: usize,
    dist: f64,
    n_a: f64,
    n_b: f64,
}

impl ChainMatrix {
    fn new(d: Array2<f64>) -> Self {
        let n = d.nrows();
        let d = if d.is_standard_layout() {
            d
        } else {
            d.as_standard_layout().into_owned()
        };
        let (mut dm, _) = d.into_raw_vec_and_offset();
        for i in 0..n {
            // A cluster is never its own neighbour.
            dm[i * n + i] = f64::INFINITY;
        }
        ChainMatrix {
            dm,
            width: n,
            alive: vec![true; n],
            size: vec![1.0; n],
            synced: vec![0; n],
            events: Vec::with_capacity(n.saturating_sub(1)),
            first_live: 0,
        }
    }

    fn first_live(&mut self) -> usize {
        while !self.alive[self.first_live] {
            self.first_live += 1;
        }
        self.first_live
    }

    /// Brings row `k` up to date by replaying on it the merges since it was last synced: each
    /// merge of `a` into `b` sets `row[b]` by the same Lance-Williams formula, from the same
    /// values, as the merge set the new row `b` (so the result is bit for bit the entry of row
    /// `b`), and `row[a] = +inf`. Reading `row b`'s entry instead would be a cache miss per
    /// merge (rows lie `8 width` bytes apart); the replay touches row `k` only, which the scan
    /// that follows reads anyway.
    fn refresh(&mut self, k: usize, linkage: Linkage) {
        let since = self.synced[k];
        let w = self.width;
        let n_k = self.size[k];
        let row = &mut self.dm[k * w..(k + 1) * w];
        let stale = &self.events[since..];
        if stale.len() > PREFETCH_ABOVE {
            prefetch_row(row);
        }
        for e in stale {
            row[e.b] = linkage.update(row[e.a], row[e.b], e.dist, e.n_a, e.n_b, n_k);
            row[e.a] = f64::INFINITY;
        }
        self.synced[k] = self.events.len();
    }

    /// Nearest slot to `a` and its distance. Ties go to `prev` (the chain's previous element),
    /// which is what guarantees termination, and otherwise to the lowest slot.
    fn nearest(&mut self, a: usize, prev: Option<usize>, linkage: Linkage) -> (usize, f64) {
        self.refresh(a, linkage);
        let w = self.width;
        let row = &self.dm[a * w..(a + 1) * w];
        let (b, best) = first_min(row);
        match prev {
            Some(p) if row[p] <= best => (p, row[p]),
            _ => (b, best),
        }
    }

    /// Merges `a` into `b` at distance `dist`: the union lives on in slot `b`.
    fn merge(&mut self, a: usize, b: usize, dist: f64, linkage: Linkage) {
        self.refresh(a, linkage);
        self.refresh(b, linkage);
        let w = self.width;
        let (n_a, n_b) = (self.size[a], self.size[b]);
        let (row_a, row_b) = if a < b {
            let (lo, hi) = self.dm.split_at_mut(b * w);
            (&lo[a * w..(a + 1) * w], &mut hi[..w])
        } else {
            let (lo, hi) = self.dm.split_at_mut(a * w);
            (&hi[..w], &mut lo[b * w..(b + 1) * w])
        };
        lance_williams_rows(linkage, row_a, row_b, &self.size, dist, n_a, n_b);
        row_b[a] = f64::INFINITY;
        row_b[b] = f64::INFINITY;
        self.alive[a] = false;
        self.size[b] += n_a;
        self.events.push(MergeEvent {
            a,
            b,
            dist,
            n_a,
            n_b,
        });
        // Row `b` was written whole: it is current, this merge included.
        self.synced[b] = self.events.len();
    }
}

simd_kernel! {
    /// Lance-Williams update of a whole row: `row_b[k] = update(row_a[k], row_b[k], ...)` for
    /// every slot `k` (retired slots hold `+inf` in both rows and keep it under every
    /// linkage). One loop per linkage, so that each vectorises.
    fn lance_williams_rows(
        linkage: Linkage,
        row_a: &[f64],
        row_b: &mut [f64],
        size: &[f64],
        d_ab: f64,
        n_a: f64,
        n_b: f64,
    ) {
        let rows = row_b.iter_mut().zip(row_a).zip(size);
        match linkage {
            Linkage::Ward => rows.for_each(|((b, &a), &n_k)| {
                *b = Linkage::Ward.update(a, *b, d_ab, n_a, n_b, n_k);
            }),
            Linkage::Average => rows.for_each(|((b, &a), &n_k)| {
                *b = Linkage::Average.update(a, *b, d_ab, n_a, n_b, n_k);
            }),
            Linkage::Complete => rows.for_each(|((b, &a), &n_k)| {
                *b = Linkage::Complete.update(a, *b, d_ab, n_a, n_b, n_k);
            }),
            Linkage::Single => rows.for_each(|((b, &a), &n_k)| {
                *b = Linkage::Single.update(a, *b, d_ab, n_a, n_b, n_k);
            }),
        }
    }
}

/// Union-find over cluster ids `0..2n-1` (leaves then merges), as SciPy's `label` step.
struct ClusterIds {
    parent: Vec<usize>,
    next: usize,
}

impl ClusterIds {
    fn new(n: usize) -> Self {
        ClusterIds {
            parent: (0..2 * n.max(1) - 1).collect(),
            next: n,
        }
    }
    fn find(&mut self, mut x: usize) -> usize {
        let mut root = x;
        while self.parent[root] != root {
            root = self.parent[root];
        }
        while self.parent[x] != root {
            let up = self.parent[x];
            self.parent[x] = root;
            x = up;
        }
        root
    }
    fn union(&mut self, a: usize, b: usize) -> usize {
        let id = self.next;
        self.parent[a] = id;
        self.parent[b] = id;
        self.next += 1;
        id
    }
}

impl Dendrogram {
    /// Sorts raw merges of leaf representatives by height (stable, as SciPy) and renames the
    /// clusters to SciPy's ids.
    fn from_unsorted(n: usize, mut raw: Vec<(usize, usize, f64)>) -> Dendrogram {
        raw.sort_by(|x, y| x.2.total_cmp(&y.2));
        let mut ids = ClusterIds::new(n);
        let mut sizes = vec![1usize; 2 * n.max(1) - 1];
        let merges = raw
            .into_iter()
            .map(|(a, b, height)| {
                let (ra, rb) = (ids.find(a), ids.find(b));
                let id = ids.union(ra, rb);
                sizes[id] = sizes[ra] + sizes[rb];
                Merge {
                    left: ra.min(rb),
                    right: ra.max(rb),
                    height,
                    size: sizes[id],
                }
            })
            .collect();
        Dendrogram {
            n_leaves: n,
            merges,
        }
    }

    /// Flat clustering into `k` clusters (1 <= k <= n): the first `n - k` merges. Clusters are
    /// numbered in order of their smallest item.
    pub fn cut(&self, k: usize) -> Vec<usize> {
        let n = self.n_leaves;
        let mut ids = ClusterIds::new(n);
        for m in self.merges.iter().take(n.saturating_sub(k)) {
            let (a, b) = (ids.find(m.left), ids.find(m.right));
            ids.union(a, b);
        }
        let mut label_of_root = std::collections::HashMap::new();
        (0..n)
            .map(|i| {
                let root = ids.find(i);
                let next = label_of_root.len();
                *label_of_root.entry(root).or_insert(next)
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::array;

    /// The textbook algorithm: merge the globally closest pair, update by Lance-Williams,
    /// repeat. O(n^3), written independently of the NN-chain and its lazy rows.
    fn naive_heights(x: ArrayView2<f64>, linkage: Linkage) -> Vec<f64> {
        let mut d = pairwise_sq_distances(x);
        if linkage != Linkage::Ward {
            d.mapv_inplace(f64::sqrt);
        }
        let n = x.nrows();
        let mut size = vec![1.0; n];
        let mut alive = vec![true; n];
        let mut heights = Vec::new();
        for _ in 1..n {
            let mut best = (f64::INFINITY, 0, 0);
            for i in (0..n).filter(|&i| alive[i]) {
                for j in (i + 1..n).filter(|&j| alive[j]) {
                    if d[(i, j)] < best.0 {
                        best = (d[(i, j)], i, j);
                    }
                }
            }
            let (dist, a, b) = best;
            for k in (0..n).filter(|&k| alive[k] && k != a && k != b) {
                let v = linkage.update(d[(a, k)], d[(b, k)], dist, size[a], size[b], size[k]);
                d[(b, k)] = v;
                d[(k, b)] = v;
            }
            alive[a] = false;
            size[b] += size[a];
            heights.push(if linkage == Linkage::Ward {
                dist.sqrt()
            } else {
                dist
            });
        }
        heights.sort_by(f64::total_cmp);
        heights
    }

    #[test]
    fn nn_chain_equals_the_naive_algorithm() {
        // Enough points for many rounds of lazy row refreshes and two compactions of the
        // working matrix (600 -> 300 -> 150 slots).
        let (x, _) = crate::datagen::blobs(600, 4, 6, 2.0, 7);
        for linkage in [
            Linkage::Ward,
            Linkage::Average,
            Linkage::Complete,
            Linkage::Single,
        ] {
            let ours = linkage_from_features(x.view(), linkage);
            let naive = naive_heights(x.view(), linkage);
            assert_eq!(ours.merges.len(), naive.len());
            for (m, h) in ours.merges.iter().zip(&naive) {
                assert!(
                    (m.height - h).abs() <= 1e-9 * h.max(1.0),
                    "{linkage:?}: {} vs {h}",
                    m.height
                );
            }
        }
    }

    #[test]
    fn single_point_has_no_merges() {
        let x = array![[1.0, 2.0]];
        let d = linkage_from_features(x.view(), Linkage::Ward);
        assert!(d.merges.is_empty());
        assert_eq!(d.cut(1), vec![0]);
    }

    #[test]
    fn ward_heights_by_hand() {
        // Points 0, 1 and 10 on a line: merge {0,1} at distance 1, then ward distance between
        // {0,1} and {10}: sqrt(2 * 1 * 2 / 3) * |10 - 0.5| = 9.5 * sqrt(4/3).
        let x = array![[0.0], [1.0], [10.0]];
        let d = linkage_from_features(x.view(), Linkage::Ward);
        assert_eq!((d.merges[0].left, d.merges[0].right), (0, 1));
        assert!((d.merges[0].height - 1.0).abs() < 1e-12);
        assert_eq!(
            (d.merges[1].left, d.merges[1].right, d.merges[1].size),
            (2, 3, 3)
        );
        assert!((d.merges[1].height - 9.5 * (4.0f64 / 3.0).sqrt()).abs() < 1e-9);
        assert_eq!(d.cut(2), vec![0, 0, 1]);
    }

    #[test]
    fn linkages_by_hand() {
        let x = array![[0.0], [1.0], [3.0], [7.0]];
        let top = |l| linkage_from_features(x.view(), l).merges[2].height;
        assert!((top(Linkage::Single) - 4.0).abs() < 1e-12);
        assert!((top(Linkage::Complete) - 7.0).abs() < 1e-12);
        // average: {0,1,3} vs {7}: (7 + 6 + 4) / 3
        assert!((top(Linkage::Average) - 17.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn precomputed_matches_features() {
        let x = array![[0.0, 0.0], [0.0, 1.0], [5.0, 5.0], [5.0, 6.5], [9.0, 0.0]];
        let sq = pairwise_sq_distances(x.view());
        for l in [
            Linkage::Ward,
            Linkage::Average,
            Linkage::Complete,
            Linkage::Single,
        ] {
            let a = linkage_from_features(x.view(), l);
            let b = linkage_from_distances(sq.mapv(f64::sqrt), l).unwrap();
            for (ma, mb) in a.merges.iter().zip(&b.merges) {
                assert_eq!((ma.left, ma.right), (mb.left, mb.right));
                assert!((ma.height - mb.height).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn asymmetric_distances_rejected() {
        let d = array![[0.0, 1.0], [2.0, 0.0]];
        assert!(linkage_from_distances(d, Linkage::Average).is_err());
    }

    #[test]
    fn duplicates_terminate() {
        let x = Array2::<f64>::zeros((50, 3));
        let d = linkage_from_features(x.view(), Linkage::Ward);
        assert_eq!(d.merges.len(), 49);
        assert_eq!(d.cut(1), vec![0; 50]);
    }
}
