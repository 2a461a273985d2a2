//! Graph degree linkage (GDL; Zhang, Wang, Zhao and Tang, ECCV 2012): agglomerative
//! clustering on a k-nearest-neighbour graph, merging the two clusters of highest affinity.
//! It is JULE's merging rule (thesis section 4.3.3.1, eq. 4.5 and 4.6) without the
//! representation learning between merges, and most of JULE's gain: on UMist it lifts the
//! NMI of one network's features from about 0.75 (ward) to about 0.88 (issue 18).
//!
//! Written here because it is a thesis algorithm and no crate has it. The steps:
//! - the `K_s`-NN graph over the rows (squared Euclidean distances by row blocks, the same
//!   kernel as K-means), weights `W(i, j) = exp(-d(i, j)^2 / sigma^2)` for `j` among the
//!   neighbours of `i`, `sigma^2` the mean squared distance of the graph's edges (eq. 4.5);
//! - initial clusters: each row with its nearest neighbour, clusters sharing rows merged (the
//!   components of the 1-NN graph; JULE.torch does the same), or single rows when that
//!   leaves fewer clusters than asked;
//! - the affinity of clusters a and b (eq. 4.6):
//!   `A(a, b) = sum_{j in b} in_a(j) out_a(j) / |a|^2 + sum_{i in a} in_b(i) out_b(i) / |b|^2`,
//!   where `in_a(j)` sums the weights of the edges from a into j and `out_a(j)` those from j
//!   into a; the pair of highest affinity merges, until `k` clusters remain;
//! - after a merge only the affinities of the new cluster change, and they are updated from
//!   per-row degree tables (the original paper's incremental update), not recomputed;
//! - when no two clusters are linked any more (all affinities zero) but more than `k`
//!   remain, the rest is merged by ward linkage on the clusters' centroids, and counted.

use std::cmp::Ordering;
use std::collections::{BTreeMap, BinaryHeap, HashMap};

use ndarray::{Array2, ArrayView2, s};
use rayon::prelude::*;

use super::ClusterError;
use super::agglomerative::{AgglomerativeParams, Linkage};
use super::dense::{row_norms_sq, sq_distances_into};
use crate::work::{Cost, Interrupted, Stop};

/// Neighbours of the graph by default (JULE's and the thesis' `K_s`).
pub const DEFAULT_NEIGHBOURS: usize = 20;

/// Rows of one block of the neighbour search.
const BLOCK: usize = 256;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GdlParams {
    pub k: usize,
    /// `K_s`: neighbours of each row in the graph.
    pub neighbours: usize,
}

/// What a GDL run did besides its labels.
#[derive(Debug, Clone, PartialEq)]
pub struct GdlOutcome {
    pub labels: Vec<usize>,
    /// Clusters after the initialisation (before the first affinity merge).
    pub initial_clusters: usize,
    /// Merges made by the centroid fallback because no clusters were linked any more.
    pub fallback_merges: usize,
}

/// The `neighbours` nearest rows of each row (itself excluded), nearest first, with their
/// squared distances; ties go to the lower index, so the graph does not depend on threads.
#[derive(Debug, Clone, PartialEq)]
pub struct KnnGraph {
    pub neighbours: usize,
    pub index: Vec<u32>,
    pub sq_dist: Vec<f64>,
}

impl KnnGraph {
    pub fn of(&self, i: usize) -> (&[u32], &[f64]) {
        let r = i * self.neighbours..(i + 1) * self.neighbours;
        (&self.index[r.clone()], &self.sq_dist[r])
    }
}

/// The neighbours of a block of rows: their indices and squared distances, row after row.
type Neighbours = (Vec<u32>, Vec<f64>);

/// The neighbour graph of the rows of `x`, by blocks of rows in parallel.
pub fn knn_graph_until(
    x: ArrayView2<f64>,
    neighbours: usize,
    stop: &Stop,
) -> Result<KnnGraph, Interrupted> {
    let n = x.nrows();
    let norms = row_norms_sq(x);
    let norms = norms.as_slice().unwrap_or(&[]);
    let blocks: Vec<Result<Neighbours, Interrupted>> = (0..n.div_ceil(BLOCK))
        .into_par_iter()
        .map(|b| {
            stop.check()?;
            let r0 = b * BLOCK;
            let h = BLOCK.min(n - r0);
            let mut d = Array2::<f64>::zeros((h, n));
            sq_distances_into(
                x.slice(s![r0..r0 + h, ..]),
                &norms[r0..r0 + h],
                x,
                norms,
                d.view_mut(),
            );
            let mut index = Vec::with_capacity(h * neighbours);
            let mut dist = Vec::with_capacity(h * neighbours);
            let mut order: Vec<u32> = Vec::with_capacity(n);
            for (a, row) in d.rows().into_iter().enumerate() {
                let me = (r0 + a) as u32;
                order.clear();
                order.extend((0..n as u32).filter(|&j| j != me));
                let by = |&p: &u32, &q: &u32| {
                    row[p as usize].total_cmp(&row[q as usize]).then(p.cmp(&q))
                };
                if neighbours < order.len() {
                    order.select_nth_unstable_by(neighbours, by);
                    order.truncate(neighbours);
                }
                order.sort_unstable_by(by);
                index.extend_from_slice(&order);
                dist.extend(order.iter().map(|&j| row[j as usize]));
            }
            Ok((index, dist))
        })
        .collect();
    let mut graph = KnnGraph {
        neighbours,
        index: Vec::with_capacity(n * neighbours),
        sq_dist: Vec::with_capacity(n * neighbours),
    };
    for block in blocks {
        let (index, dist) = block?;
        graph.index.extend(index);
        graph.sq_dist.extend(dist);
    }
    Ok(graph)
}

/// A candidate merge in the heap: highest affinity first, then the lower cluster ids, so the
/// order is total and the run deterministic.
struct Candidate {
    affinity: f64,
    a: u32,
    b: u32,
    versions: (u32, u32),
}

impl PartialEq for Candidate {
    fn eq(&self, other: &Self) -> bool {
        self.cmp(other) == Ordering::Equal
    }
}
impl Eq for Candidate {}
impl PartialOrd for Candidate {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Candidate {
    fn cmp(&self, other: &Self) -> Ordering {
        self.affinity
            .total_cmp(&other.affinity)
            .then_with(|| other.a.cmp(&self.a))
            .then_with(|| other.b.cmp(&self.b))
    }
}

/// One row's degrees towards the clusters it is linked with: (cluster, in, out).
type Degrees = Vec<(u32, f64, f64)>;

fn add(deg: &mut Degrees, cluster: u32, w_in: f64, w_out: f64) {
    match deg.iter_mut().find(|e| e.0 == cluster) {
        Some(e) => {
            e.1 += w_in;
            e.2 += w_out;
        }
        None => deg.push((cluster, w_in, w_out)),
    }
}

/// Union-find root with path halving.
fn root(parent: &mut [usize], mut i: usize) -> usize {
    while parent[i] != i {
        parent[i] = parent[parent[i]];
        i = parent[i];
    }
    i
}

/// The edge weights of eq. 4.5, `exp(-d^2 / sigma^2)`, `sigma^2` the mean squared distance
/// of the graph's edges.
fn edge_weights(graph: &KnnGraph) -> Vec<f64> {
    let mean = graph.sq_dist.iter().sum::<f64>() / graph.sq_dist.len().max(1) as f64;
    let sigma2 = if mean > 0.0 { mean } else { 1.0 };
    graph.sq_dist.iter().map(|d| (-d / sigma2).exp()).collect()
}

/// JULE's initial clusters: the components of the 1-NN graph (each row with its nearest
/// neighbour, clusters sharing rows merged), as a cluster id per row (the component's first
/// row) and their count.
pub fn initial_clusters(graph: &KnnGraph) -> (Vec<u32>, usize) {
    let n = graph.index.len() / graph.neighbours.max(1);
    let mut parent: Vec<usize> = (0..n).collect();
    for i in 0..n {
        let j = graph.of(i).0[0] as usize;
        let (ri, rj) = (root(&mut parent, i), root(&mut parent, j));
        if ri != rj {
            parent[ri.max(rj)] = ri.min(rj);
        }
    }
    let label: Vec<u32> = (0..n).map(|i| root(&mut parent, i) as u32).collect();
    let count = label
        .iter()
        .enumerate()
        .filter(|&(i, &l)| l as usize == i)
        .count();
    (label, count)
}

/// The affinity (eq. 4.6) of every pair of linked clusters of `labels` on `graph`, as
/// `(a, b, A(a, b))` with `a < b` by label; pairs not linked are absent (affinity 0).
pub fn cluster_affinities(graph: &KnnGraph, labels: &[usize]) -> Vec<(usize, usize, f64)> {
    let n = labels.len();
    let kk = graph.neighbours;
    let weight = edge_weights(graph);
    let mut size: HashMap<usize, f64> = HashMap::new();
    for &l in labels {
        *size.entry(l).or_default() += 1.0;
    }
    // in_c(j) and out_c(j) for the clusters c linked with j.
    let mut deg: Vec<BTreeMap<usize, (f64, f64)>> = vec![BTreeMap::new(); n];
    for i in 0..n {
        for (e, &j) in graph.of(i).0.iter().enumerate() {
            let w = weight[i * kk + e];
            deg[j as usize].entry(labels[i]).or_default().0 += w;
            deg[i].entry(labels[j as usize]).or_default().1 += w;
        }
    }
    let mut directed: BTreeMap<(usize, usize), f64> = BTreeMap::new();
    for (j, table) in deg.iter().enumerate() {
        let d = labels[j];
        for (&c, &(w_in, w_out)) in table {
            if c != d && w_in * w_out > 0.0 {
                *directed.entry((c, d)).or_insert(0.0) += w_in * w_out;
            }
        }
    }
    let mut pairs: Vec<(usize, usize)> = directed
        .keys()
        .map(|&(c, d)| (c.min(d), c.max(d)))
        .collect();
    pairs.sort_unstable();
    pairs.dedup();
    pairs
        .into_iter()
        .map(|(a, b)| {
            let ab = directed.get(&(a, b)).copied().unwrap_or(0.0);
            let ba = directed.get(&(b, a)).copied().unwrap_or(0.0);
            (a, b, ab / size[&a].powi(2) + ba / size[&b].powi(2))
        })
        .collect()
}

impl GdlParams {
    /// Peak memory (a block of distances per thread, the graph in both directions, the
    /// degree tables) and the arithmetic of the neighbour search, which dominates.
    pub fn cost(n: usize, d: usize, neighbours: usize) -> Cost {
        let (n, d, k) = (n as f64, d as f64, neighbours as f64);
        let threads = rayon::current_num_threads() as f64;
        Cost::values(threads * BLOCK as f64 * n + 6.0 * n * k, 8).plus(Cost::flops(2.0 * n * n * d))
    }

    pub fn check(&self, n: usize) -> Result<(), ClusterError> {
        if self.k == 0 || self.k > n {
            return Err(ClusterError::InvalidK {
                k: self.k,
                n_items: n,
            });
        }
        if self.neighbours == 0 || self.neighbours >= n {
            return Err(ClusterError::param(
                "neighbours",
                "at least 1 and below the number of items",
                self.neighbours,
            ));
        }
        Ok(())
    }

    pub fn fit_until(&self, x: ArrayView2<f64>, stop: &Stop) -> Result<GdlOutcome, ClusterError> {
        let n = x.nrows();
        self.check(n)?;
        let graph = knn_graph_until(x, self.neighbours, stop)?;
        self.merge(x, &graph, stop)
    }

    /// The merging on a given graph, from the 1-NN initial clusters.
    pub fn merge(
        &self,
        x: ArrayView2<f64>,
        graph: &KnnGraph,
        stop: &Stop,
    ) -> Result<GdlOutcome, ClusterError> {
        self.merge_from(x, graph, None, stop)
    }

    /// The merging on a given graph from `start` (a label per row) when given, else from the
    /// 1-NN initial clusters: JULE merges its current clusters on each period's new graph.
    pub fn merge_from(
        &self,
        x: ArrayView2<f64>,
        graph: &KnnGraph,
        start: Option<&[usize]>,
        stop: &Stop,
    ) -> Result<GdlOutcome, ClusterError> {
        let n = x.nrows();
        let kk = graph.neighbours;
        let weight = edge_weights(graph);
        // In-links of each row: (source, weight).
        let mut incoming: Vec<Vec<(u32, f64)>> = vec![Vec::new(); n];
        for i in 0..n {
            for (e, &j) in graph.of(i).0.iter().enumerate() {
                incoming[j as usize].push((i as u32, weight[i * kk + e]));
            }
        }
        // A cluster's id is its first row.
        let (mut label, mut count) = match start {
            Some(start) => {
                let mut first: HashMap<usize, u32> = HashMap::new();
                let label: Vec<u32> = start
                    .iter()
                    .enumerate()
                    .map(|(i, &l)| *first.entry(l).or_insert(i as u32))
                    .collect();
                (label, first.len())
            }
            None => initial_clusters(graph),
        };
        if start.is_none() && count < self.k {
            label = (0..n as u32).collect();
            count = n;
        }
        let initial_clusters = count;
        let mut members: Vec<Vec<u32>> = vec![Vec::new(); n];
        for (i, &l) in label.iter().enumerate() {
            members[l as usize].push(i as u32);
        }
        let mut version = vec![0u32; n];
        // Degree tables: deg[j] holds in_c(j) and out_c(j) for the clusters c linked with j.
        let mut deg: Vec<Degrees> = vec![Vec::new(); n];
        for j in 0..n {
            for &(i, w) in &incoming[j] {
                add(&mut deg[j], label[i as usize], w, 0.0);
            }
            for (e, &k) in graph.of(j).0.iter().enumerate() {
                add(&mut deg[j], label[k as usize], 0.0, weight[j * kk + e]);
            }
        }
        // D(c -> d) = sum_{j in d} in_c(j) out_c(j); A(c, d) = D(c->d)/|c|^2 + D(d->c)/|d|^2.
        let mut directed: HashMap<(u32, u32), f64> = HashMap::new();
        for j in 0..n {
            let d = label[j];
            for &(c, w_in, w_out) in &deg[j] {
                if c != d && w_in * w_out > 0.0 {
                    *directed.entry((c, d)).or_insert(0.0) += w_in * w_out;
                }
            }
        }
        let size = |members: &[Vec<u32>], c: u32| members[c as usize].len() as f64;
        let mut heap = BinaryHeap::new();
        let mut pairs: Vec<(u32, u32)> = directed
            .keys()
            .map(|&(c, d)| (c.min(d), c.max(d)))
            .collect();
        pairs.sort_unstable();
        pairs.dedup();
        for (a, b) in pairs {
            let ab = directed.get(&(a, b)).copied().unwrap_or(0.0);
            let ba = directed.get(&(b, a)).copied().unwrap_or(0.0);
            let affinity = ab / size(&members, a).powi(2) + ba / size(&members, b).powi(2);
            heap.push(Candidate {
                affinity,
                a,
                b,
                versions: (0, 0),
            });
        }
        drop(directed);
        let mut seen = vec![u32::MAX; n];
        let mut merges = 0u32;
        while count > self.k {
            let Some(best) = heap.pop() else { break };
            let (a, b) = (best.a, best.b);
            if members[a as usize].is_empty()
                || members[b as usize].is_empty()
                || best.versions != (version[a as usize], version[b as usize])
            {
                continue;
            }
            merges += 1;
            if merges.is_multiple_of(256) {
                stop.check()?;
            }
            // b into a.
            let moved = std::mem::take(&mut members[b as usize]);
            for &m in &moved {
                label[m as usize] = a;
            }
            members[a as usize].extend(moved);
            version[a as usize] += 1;
            count -= 1;
            // Rows linked with the new cluster: fold their degrees towards b into a.
            let mut touched = Vec::new();
            for &m in &members[a as usize] {
                let m = m as usize;
                let linked = incoming[m]
                    .iter()
                    .map(|&(i, _)| i)
                    .chain(graph.of(m).0.iter().copied());
                for p in linked {
                    if seen[p as usize] != merges {
                        seen[p as usize] = merges;
                        touched.push(p);
                    }
                }
            }
            for &p in &touched {
                let table = &mut deg[p as usize];
                if let Some(at) = table.iter().position(|e| e.0 == b) {
                    let (_, w_in, w_out) = table.swap_remove(at);
                    add(table, a, w_in, w_out);
                }
            }
            // The new cluster's affinities, from the tables.
            let mut towards: HashMap<u32, (f64, f64)> = HashMap::new();
            for &p in &touched {
                let d = label[p as usize];
                if d == a {
                    continue;
                }
                if let Some(&(_, w_in, w_out)) = deg[p as usize].iter().find(|e| e.0 == a) {
                    towards.entry(d).or_default().0 += w_in * w_out;
                }
            }
            for &m in &members[a as usize] {
                for &(d, w_in, w_out) in &deg[m as usize] {
                    if d != a {
                        towards.entry(d).or_default().1 += w_in * w_out;
                    }
                }
            }
            let mut updated: Vec<(u32, (f64, f64))> = towards.into_iter().collect();
            updated.sort_unstable_by_key(|&(d, _)| d);
            for (d, (from_a, to_a)) in updated {
                let affinity =
                    from_a / size(&members, a).powi(2) + to_a / size(&members, d).powi(2);
                if affinity > 0.0 {
                    let (lo, hi) = (a.min(d), a.max(d));
                    heap.push(Candidate {
                        affinity,
                        a: lo,
                        b: hi,
                        versions: (version[lo as usize], version[hi as usize]),
                    });
                }
            }
        }
        // No links left but too many clusters: ward on the centroids.
        let mut fallback_merges = 0;
        let alive: Vec<u32> = (0..n as u32)
            .filter(|&c| !members[c as usize].is_empty())
            .collect();
        if alive.len() > self.k {
            fallback_merges = alive.len() - self.k;
            let mut centroids = Array2::<f64>::zeros((alive.len(), x.ncols()));
            for (r, &c) in alive.iter().enumerate() {
                let mut row = centroids.row_mut(r);
                for &m in &members[c as usize] {
                    row += &x.row(m as usize);
                }
                row /= members[c as usize].len() as f64;
            }
            let groups = AgglomerativeParams {
                k: self.k,
                linkage: Linkage::Ward,
            }
            .fit_until(centroids.view(), stop)?;
            for (r, &c) in alive.iter().enumerate() {
                for &m in &members[c as usize] {
                    label[m as usize] = groups[r] as u32;
                }
            }
        }
        // Labels 0..k in the order of each cluster's first row.
        let mut renamed: HashMap<u32, usize> = HashMap::new();
        let labels = label
            .iter()
            .map(|l| {
                let next = renamed.len();
                *renamed.entry(*l).or_insert(next)
            })
            .collect();
        Ok(GdlOutcome {
            labels,
            initial_clusters,
            fallback_merges,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::Scores;
    use rand::{Rng, SeedableRng};

    /// Two interleaved half-moons and a ring around a blob: groups that are not convex,
    /// which ward on the raw coordinates cuts wrongly and a neighbour graph follows.
    fn moons_and_rings(per: usize, seed: u64) -> (Array2<f64>, Vec<usize>) {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let mut rows = Vec::new();
        let mut truth = Vec::new();
        for i in 0..per {
            let t = std::f64::consts::PI * i as f64 / per as f64;
            let jitter = |rng: &mut rand::rngs::StdRng| rng.random_range(-0.05..0.05);
            rows.push([t.cos() + jitter(&mut rng), t.sin() + jitter(&mut rng)]);
            truth.push(0);
            rows.push([
                1.0 - t.cos() + jitter(&mut rng),
                0.5 - t.sin() + jitter(&mut rng),
            ]);
            truth.push(1);
        }
        for i in 0..per {
            let t = 2.0 * std::f64::consts::PI * i as f64 / per as f64;
            let r = 1.5 + rng.random_range(-0.05..0.05);
            rows.push([6.0 + r * t.cos(), r * t.sin()]);
            truth.push(2);
            rows.push([
                6.0 + rng.random_range(-0.2..0.2),
                rng.random_range(-0.2..0.2),
            ]);
            truth.push(3);
        }
        let flat: Vec<f64> = rows.iter().flatten().copied().collect();
        (
            Array2::from_shape_vec((rows.len(), 2), flat).unwrap(),
            truth,
        )
    }

    #[test]
    fn the_graph_follows_groups_that_ward_cuts_wrongly() {
        let (x, truth) = moons_and_rings(150, 1);
        let gdl = GdlParams {
            k: 4,
            neighbours: 10,
        }
        .fit_until(x.view(), &Stop::never())
        .unwrap();
        let ward = AgglomerativeParams {
            k: 4,
            linkage: Linkage::Ward,
        }
        .fit_until(x.view(), &Stop::never())
        .unwrap();
        let g = Scores::compute(&truth, &gdl.labels).nmi;
        let w = Scores::compute(&truth, &ward).nmi;
        assert!(g > 0.99, "gdl {g}");
        assert!(w < 0.85, "ward {w}");
        assert!(gdl.initial_clusters > 4 && gdl.initial_clusters < 600);
        assert_eq!(gdl.fallback_merges, 0);
    }

    #[test]
    fn the_result_does_not_depend_on_the_thread_count() {
        let (x, _) = moons_and_rings(100, 2);
        let params = GdlParams {
            k: 4,
            neighbours: 8,
        };
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap()
            .install(|| params.fit_until(x.view(), &Stop::never()).unwrap());
        let many = params.fit_until(x.view(), &Stop::never()).unwrap();
        assert_eq!(one, many);
    }

    #[test]
    fn groups_with_no_link_between_them_are_merged_by_their_centroids() {
        // Six tight far-apart groups of five, k = 2 and 3 neighbours: the graph has six
        // components, so GDL stops at six and the fallback merges the rest.
        let mut rows = Vec::new();
        for g in 0..6 {
            let centre = if g < 3 {
                g as f64 * 10.0
            } else {
                1000.0 + g as f64 * 10.0
            };
            for i in 0..5 {
                rows.extend([centre + i as f64 * 0.01, 0.0]);
            }
        }
        let x = Array2::from_shape_vec((30, 2), rows).unwrap();
        let out = GdlParams {
            k: 2,
            neighbours: 3,
        }
        .fit_until(x.view(), &Stop::never())
        .unwrap();
        assert_eq!(out.fallback_merges, 4);
        assert!(out.labels[..15].iter().all(|&l| l == out.labels[0]));
        assert!(out.labels[15..].iter().all(|&l| l == out.labels[15]));
        assert_ne!(out.labels[0], out.labels[15]);
    }

    #[test]
    fn bad_parameters_are_refused() {
        let x = Array2::<f64>::zeros((5, 2));
        let fit = |k, neighbours| GdlParams { k, neighbours }.fit_until(x.view(), &Stop::never());
        assert!(matches!(fit(0, 2), Err(ClusterError::InvalidK { .. })));
        assert!(matches!(fit(6, 2), Err(ClusterError::InvalidK { .. })));
        assert!(matches!(fit(2, 5), Err(ClusterError::InvalidParam { .. })));
        // Identical rows: every distance 0, still a partition into k.
        let out = fit(2, 2).unwrap();
        assert_eq!(out.labels.iter().max(), Some(&1));
    }
}
