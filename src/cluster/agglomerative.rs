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
use super::dense::pairwise_sq_distances;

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
        super::check_data(data, self.k)?;
        Ok(linkage_from_features(data, self.linkage).cut(self.k))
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
    let mut d = pairwise_sq_distances(data);
    if linkage != Linkage::Ward {
        d.mapv_inplace(f64::sqrt);
    }
    nn_chain(d, linkage)
}

/// Dendrogram from a precomputed distance matrix (for example `1 - A` of a co-association
/// matrix). The matrix must be square, finite, non-negative and symmetric with a zero diagonal;
/// for ward the distances are taken as Euclidean.
pub fn linkage_from_distances(
    mut d: Array2<f64>,
    linkage: Linkage,
) -> Result<Dendrogram, ClusterError> {
    check_distances(d.view())?;
    if linkage == Linkage::Ward {
        d.mapv_inplace(|v| v * v);
    }
    Ok(nn_chain(d, linkage))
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

/// The NN-chain loop on a full symmetric working matrix (consumed). Only active clusters
/// are scanned and updated (a sorted index list), so the work shrinks as clusters merge: about
/// `n^2 / 2` reads and writes in total besides the chain walks.
///
/// A merge writes the new distances into the row of the surviving slot only, never into its
/// column: on a large matrix each column write is a cache miss one row (`8 n` bytes) away from
/// the last, and these writes were two thirds of the loop's time at n = 10,000. The entries
/// the skipped column writes would have changed are read back from the new row when their own
/// row is next needed; see [`LazyRows`].
fn nn_chain(mut d: Array2<f64>, linkage: Linkage) -> Dendrogram {
    let n = d.nrows();
    let dm = d.as_slice_mut().expect("standard layout");
    for i in 0..n {
        // A cluster is never its own neighbour.
        dm[i * n + i] = f64::INFINITY;
    }
    let mut rows = LazyRows::new(n);
    let mut size = vec![1usize; n];
    let mut active: Vec<usize> = (0..n).collect();
    let mut chain: Vec<usize> = Vec::with_capacity(n);
    let mut raw: Vec<(usize, usize, f64)> = Vec::with_capacity(n.saturating_sub(1));
    for _ in 1..n {
        if chain.is_empty() {
            chain.push(active[0]);
        }
        let (a, b, dist) = loop {
            let a = *chain.last().expect("chain is not empty");
            let prev = chain.len().checked_sub(2).map(|p| chain[p]);
            rows.refresh(dm, n, a);
            let row = &dm[a * n..(a + 1) * n];
            // Start from the previous element so that ties keep the chain going back, which
            // is what guarantees termination.
            let (mut b, mut best) = prev.map_or((usize::MAX, f64::INFINITY), |p| (p, row[p]));
            for &j in &active {
                let v = row[j];
                if v < best {
                    best = v;
                    b = j;
                }
            }
            if Some(b) == prev {
                chain.truncate(chain.len() - 2);
                break (a, b, best);
            }
            chain.push(b);
        };
        // The union lives on in slot `b`; slot `a` is retired.
        rows.refresh(dm, n, b);
        let (n_a, n_b) = (size[a] as f64, size[b] as f64);
        for &k in &active {
            if k != a && k != b {
                dm[b * n + k] =
                    linkage.update(dm[a * n + k], dm[b * n + k], dist, n_a, n_b, size[k] as f64);
            }
        }
        rows.merged(a, b);
        let pos = active.binary_search(&a).expect("a is active");
        active.remove(pos);
        size[b] += size[a];
        let height = if linkage == Linkage::Ward {
            dist.max(0.0).sqrt()
        } else {
            dist
        };
        raw.push((a, b, height));
    }
    Dendrogram::from_unsorted(n, raw)
}

/// Which entries of the working matrix are current when merges write rows only.
///
/// Slot `s` was last (re)created by merge number `born[s]` (0 for a leaf); at that moment its
/// whole row was written, against every cluster then active. So the distance between two
/// active slots is right in the row of the younger one, and an entry `(k, j)` of the older row
/// `k` is stale exactly when `j` was born after `k`'s row was last brought up to date. Before a
/// row is read, [`LazyRows::refresh`] copies those entries over from the younger rows (a
/// strided read each, the cost the column writes used to pay, but only for rows that are read
/// again and only once per merge since their last refresh). The log of births keeps that
/// lookup proportional to the merges since then.
struct LazyRows {
    /// Merge that created the slot's current cluster.
    born: Vec<usize>,
    /// Row `k` is current for every `j` with `born[j] <= synced[k]`.
    synced: Vec<usize>,
    alive: Vec<bool>,
    /// `(merge, slot)` in merge order; entries whose slot died or was reborn are skipped and
    /// dropped from time to time.
    births: Vec<(usize, usize)>,
    live_births: usize,
    merges: usize,
}

impl LazyRows {
    fn new(n: usize) -> Self {
        LazyRows {
            born: vec![0; n],
            synced: vec![0; n],
            alive: vec![true; n],
            births: Vec::new(),
            live_births: 0,
            merges: 0,
        }
    }

    /// Brings row `k` of the `n x n` matrix `dm` up to date.
    fn refresh(&mut self, dm: &mut [f64], n: usize, k: usize) {
        let since = self.synced[k];
        let start = self.births.partition_point(|&(t, _)| t <= since);
        for &(t, j) in &self.births[start..] {
            if self.alive[j] && self.born[j] == t {
                dm[k * n + j] = dm[j * n + k];
            }
        }
        self.synced[k] = self.merges;
    }

    /// Records that `a` and `b` merged into slot `b`, whose row (refreshed before) now holds
    /// the distances of the union.
    fn merged(&mut self, a: usize, b: usize) {
        self.merges += 1;
        for slot in [a, b] {
            if self.born[slot] > 0 {
                self.live_births -= 1;
            }
        }
        self.alive[a] = false;
        self.born[b] = self.merges;
        self.synced[b] = self.merges;
        self.births.push((self.merges, b));
        self.live_births += 1;
        if self.births.len() > 2 * self.live_births + 64 {
            let (alive, born) = (&self.alive, &self.born);
            self.births.retain(|&(t, j)| alive[j] && born[j] == t);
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
        // Enough points for many rounds of lazy row refreshes and births-log compaction.
        let (x, _) = crate::datagen::blobs(300, 4, 6, 2.0, 7);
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
