//! Clustering of small problems (a few dozen pictures) from one precomputed distance matrix of
//! the whole picture set.
//!
//! The scores need 1e5-1e7 problems; computing each problem's distances from 1,280-d features
//! would cost more than the clustering itself, so the squared Euclidean distances of all
//! pictures are computed once (a matrix product) and each problem gathers its submatrix. The
//! clusterers below work on that submatrix in scratch buffers reused across problems, and
//! stop as soon as the problem's `k` clusters exist. They are written here rather than
//! reusing [`crate::cluster`] because that code is built for one large problem (a dendrogram,
//! allocation per call, features rather than distances); the merge rule itself is shared
//! ([`Linkage::update`]) and the tests check both give the same partitions.

use ndarray::ArrayView2;
use rand::Rng;

use crate::cluster::agglomerative::Linkage;
use crate::cluster::dense::{row_norms_sq, sq_distances_into};

/// Squared Euclidean distances between all pictures, `f32`, row-major `n x n`.
#[derive(Debug, Clone, PartialEq)]
pub struct PairDistances {
    n: usize,
    data: Vec<f32>,
}

impl PairDistances {
    /// From features (one row per picture), in blocks of rows so that memory stays at the
    /// matrix itself.
    pub fn from_features(features: ArrayView2<f32>) -> PairDistances {
        let n = features.nrows();
        let mut data = vec![0f32; n * n];
        const BLOCK: usize = 512;
        let norms = row_norms_sq(features).to_vec();
        let chunks: Vec<(usize, &mut [f32])> = data
            .chunks_mut(BLOCK * n.max(1))
            .enumerate()
            .map(|(b, c)| (b * BLOCK, c))
            .collect();
        use rayon::prelude::*;
        chunks.into_par_iter().for_each(|(start, out)| {
            let rows = out.len() / n.max(1);
            let block = features.slice(ndarray::s![start..start + rows, ..]);
            let out2 = ndarray::ArrayViewMut2::from_shape((rows, n), &mut *out)
                .expect("a block of whole rows");
            sq_distances_into(block, &norms[start..start + rows], features, &norms, out2);
            for r in 0..rows {
                out[r * n + start + r] = 0.0;
            }
        });
        PairDistances { n, data }
    }

    pub fn len(&self) -> usize {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    pub fn get(&self, i: usize, j: usize) -> f32 {
        self.data[i * self.n + j]
    }
}

/// How a problem is clustered.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SmallMethod {
    /// Agglomerative clustering cut at `k` clusters (ward on squared distances, the other
    /// linkages on distances).
    Linkage(Linkage),
    /// K-means (k-means++ seeding, Lloyd) written on distances only: the squared distance
    /// of a point to a cluster's mean is `mean_l d(i,l) - sum_{l,m} d(l,m) / (2 |C|^2)`,
    /// which holds exactly for squared Euclidean distances.
    KMeans { n_init: usize },
}

impl SmallMethod {
    pub fn parse(name: &str) -> Option<SmallMethod> {
        match name {
            "kmeans" => Some(SmallMethod::KMeans { n_init: 3 }),
            other => Linkage::parse(other).map(SmallMethod::Linkage),
        }
    }

    pub fn name(&self) -> &'static str {
        match self {
            SmallMethod::Linkage(l) => l.name(),
            SmallMethod::KMeans { .. } => "kmeans",
        }
    }
}

/// Buffers one thread reuses for every problem it clusters.
#[derive(Debug, Default)]
pub struct Scratch {
    d: Vec<f64>,
    size: Vec<f64>,
    alive: Vec<usize>,
    parent: Vec<usize>,
    nn: Vec<usize>,
    nn_d: Vec<f64>,
    code: Vec<usize>,
    best: Vec<usize>,
    within: Vec<f64>,
    to_cluster: Vec<f64>,
    seeds: Vec<usize>,
    closest: Vec<f64>,
}

/// Clusters `pictures` into `k` groups; labels `0..k` into `labels`.
pub fn cluster_small<R: Rng>(
    distances: &PairDistances,
    pictures: &[usize],
    k: usize,
    method: SmallMethod,
    rng: &mut R,
    s: &mut Scratch,
    labels: &mut Vec<usize>,
) {
    let m = pictures.len();
    labels.clear();
    if k <= 1 || m <= k {
        labels.extend((0..m).map(|i| if k <= 1 { 0 } else { i }));
        return;
    }
    let squared = !matches!(
        method,
        SmallMethod::Linkage(Linkage::Average | Linkage::Complete | Linkage::Single)
    );
    s.d.clear();
    s.d.resize(m * m, 0.0);
    for (a, &pa) in pictures.iter().enumerate() {
        let row = pa * distances.n;
        for (b, &pb) in pictures.iter().enumerate().skip(a + 1) {
            let v = distances.data[row + pb] as f64;
            let v = if squared { v } else { v.sqrt() };
            s.d[a * m + b] = v;
            s.d[b * m + a] = v;
        }
    }
    match method {
        SmallMethod::Linkage(linkage) => linkage_cut(m, k, linkage, s, labels),
        SmallMethod::KMeans { n_init } => kmeans(m, k, n_init.max(1), rng, s, labels),
    }
}

/// Agglomeration with a nearest-neighbour cache: after a merge only the rows whose nearest
/// neighbour took part are rescanned (all four linkages are reducible, so no other row's
/// nearest neighbour can come closer).
fn linkage_cut(m: usize, k: usize, linkage: Linkage, s: &mut Scratch, labels: &mut Vec<usize>) {
    s.size.clear();
    s.size.resize(m, 1.0);
    s.alive.clear();
    s.alive.extend(0..m);
    s.parent.clear();
    s.parent.extend(0..m);
    s.nn.clear();
    s.nn.resize(m, 0);
    s.nn_d.clear();
    s.nn_d.resize(m, f64::INFINITY);
    for i in 0..m {
        rescan(i, m, s);
    }
    for _ in 0..m - k {
        let mut a = s.alive[0];
        for &i in &s.alive[1..] {
            if s.nn_d[i] < s.nn_d[a] {
                a = i;
            }
        }
        let b = s.nn[a];
        let (a, b) = (a.min(b), a.max(b));
        let d_ab = s.d[a * m + b];
        let (n_a, n_b) = (s.size[a], s.size[b]);
        s.alive.retain(|&i| i != b);
        s.parent[b] = a;
        for idx in 0..s.alive.len() {
            let l = s.alive[idx];
            if l == a {
                continue;
            }
            let v = linkage.update(s.d[l * m + a], s.d[l * m + b], d_ab, n_a, n_b, s.size[l]);
            s.d[l * m + a] = v;
            s.d[a * m + l] = v;
        }
        s.size[a] = n_a + n_b;
        for idx in 0..s.alive.len() {
            let l = s.alive[idx];
            if l == a || s.nn[l] == a || s.nn[l] == b {
                rescan(l, m, s);
            } else if s.d[l * m + a] < s.nn_d[l] {
                s.nn[l] = a;
                s.nn_d[l] = s.d[l * m + a];
            }
        }
    }
    s.code.clear();
    s.code.resize(m, usize::MAX);
    let mut next = 0;
    for i in 0..m {
        let mut r = i;
        while s.parent[r] != r {
            r = s.parent[r];
        }
        if s.code[r] == usize::MAX {
            s.code[r] = next;
            next += 1;
        }
        labels.push(s.code[r]);
    }
}

fn rescan(i: usize, m: usize, s: &mut Scratch) {
    let mut best = (usize::MAX, f64::INFINITY);
    for &j in &s.alive {
        if j != i && s.d[i * m + j] < best.1 {
            best = (j, s.d[i * m + j]);
        }
    }
    // A lone row (nothing else alive) keeps an infinite distance and is never picked.
    s.nn[i] = if best.0 == usize::MAX { i } else { best.0 };
    s.nn_d[i] = best.1;
}

/// Best of `n_init` k-means runs (lowest inertia) on the squared distances in `s.d`.
fn kmeans<R: Rng>(
    m: usize,
    k: usize,
    n_init: usize,
    rng: &mut R,
    s: &mut Scratch,
    labels: &mut Vec<usize>,
) {
    let mut best_inertia = f64::INFINITY;
    s.best.clear();
    for _ in 0..n_init {
        seed_plus_plus(m, k, rng, s);
        // Start: each point to its nearest seed.
        s.code.clear();
        for i in 0..m {
            let c = (0..k)
                .min_by(|&a, &b| s.d[i * m + s.seeds[a]].total_cmp(&s.d[i * m + s.seeds[b]]))
                .unwrap_or(0);
            s.code.push(c);
        }
        let mut inertia = f64::INFINITY;
        for _ in 0..100 {
            let (changed, value) = lloyd_step(m, k, s);
            inertia = value;
            if !changed {
                break;
            }
        }
        if inertia < best_inertia {
            best_inertia = inertia;
            s.best.clone_from(&s.code);
        }
    }
    labels.extend_from_slice(&s.best);
}

/// k-means++ seeding: the first seed uniform, each next one with probability proportional
/// to the squared distance to the closest seed so far.
fn seed_plus_plus<R: Rng>(m: usize, k: usize, rng: &mut R, s: &mut Scratch) {
    s.seeds.clear();
    s.seeds.push(rng.random_range(0..m));
    s.closest.clear();
    s.closest.extend((0..m).map(|i| s.d[i * m + s.seeds[0]]));
    while s.seeds.len() < k {
        let total: f64 = s.closest.iter().sum();
        let next = if total > 0.0 {
            let mut target = rng.random::<f64>() * total;
            let mut pick = m - 1;
            for (i, &c) in s.closest.iter().enumerate() {
                if target < c {
                    pick = i;
                    break;
                }
                target -= c;
            }
            pick
        } else {
            // All points coincide with the seeds: any unused point.
            (0..m).find(|i| !s.seeds.contains(i)).unwrap_or(0)
        };
        s.seeds.push(next);
        for i in 0..m {
            s.closest[i] = s.closest[i].min(s.d[i * m + next]);
        }
    }
}

/// One assignment step against the current clusters' means; returns (changed, inertia).
/// An emptied cluster takes the point farthest from its own mean.
fn lloyd_step(m: usize, k: usize, s: &mut Scratch) -> (bool, f64) {
    s.size.clear();
    s.size.resize(k, 0.0);
    s.within.clear();
    s.within.resize(k, 0.0);
    for i in 0..m {
        s.size[s.code[i]] += 1.0;
        for j in i + 1..m {
            if s.code[i] == s.code[j] {
                s.within[s.code[i]] += s.d[i * m + j];
            }
        }
    }
    // within[c] = sum over ordered pairs / (2 |C|^2) = unordered sum / |C|^2.
    for c in 0..k {
        if s.size[c] > 0.0 {
            s.within[c] /= s.size[c] * s.size[c];
        }
    }
    let mut changed = false;
    let mut inertia = 0.0;
    s.parent.clear();
    s.to_cluster.clear();
    for i in 0..m {
        s.to_cluster.clear();
        s.to_cluster.resize(k, 0.0);
        for j in 0..m {
            s.to_cluster[s.code[j]] += s.d[i * m + j];
        }
        let mut best = (s.code[i], f64::INFINITY);
        for c in 0..k {
            if s.size[c] > 0.0 {
                let v = s.to_cluster[c] / s.size[c] - s.within[c];
                if v < best.1 {
                    best = (c, v);
                }
            }
        }
        inertia += best.1.max(0.0);
        s.parent.push(best.0);
    }
    for i in 0..m {
        if s.parent[i] != s.code[i] {
            changed = true;
        }
    }
    std::mem::swap(&mut s.code, &mut s.parent);
    // Refill empty clusters with the point farthest from its cluster (rare on tiny problems
    // with k-means++ seeds, but a partition must have k groups).
    for c in 0..k {
        if !s.code.contains(&c) {
            let far = (0..m)
                .max_by(|&a, &b| own_cost(a, m, s).total_cmp(&own_cost(b, m, s)))
                .unwrap_or(0);
            s.code[far] = c;
            changed = true;
        }
    }
    (changed, inertia)
}

/// Squared distance of point `i` to the mean of its cluster.
fn own_cost(i: usize, m: usize, s: &Scratch) -> f64 {
    let c = s.code[i];
    let (mut sum, mut n, mut within) = (0.0, 0.0, 0.0);
    for j in 0..m {
        if s.code[j] == c {
            sum += s.d[i * m + j];
            n += 1.0;
            for l in j + 1..m {
                if s.code[l] == c {
                    within += s.d[j * m + l];
                }
            }
        }
    }
    sum / n - within / (n * n)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cluster::agglomerative::AgglomerativeParams;
    use crate::metrics::adjusted_rand;
    use rand::SeedableRng;

    fn blobs(seed: u64, n: usize, k: usize, d: usize) -> (ndarray::Array2<f32>, Vec<usize>) {
        let (x, y) = crate::datagen::blobs(n, d, k, 1.5, seed);
        (x.mapv(|v| v as f32), y)
    }

    #[test]
    fn linkages_match_the_general_implementation() {
        let (x, _) = blobs(3, 60, 4, 8);
        let dist = PairDistances::from_features(x.view());
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let mut s = Scratch::default();
        let mut labels = Vec::new();
        for linkage in [
            Linkage::Ward,
            Linkage::Average,
            Linkage::Complete,
            Linkage::Single,
        ] {
            for trial in 0..20 {
                let pictures: Vec<usize> =
                    rand::seq::index::sample(&mut rng, 60, 10 + trial).into_vec();
                let k = 2 + trial % 4;
                cluster_small(
                    &dist,
                    &pictures,
                    k,
                    SmallMethod::Linkage(linkage),
                    &mut rng,
                    &mut s,
                    &mut labels,
                );
                let sub = x.select(ndarray::Axis(0), &pictures).mapv(|v| v as f64);
                let mut p = AgglomerativeParams::new(k);
                p.linkage = linkage;
                let expected = p.fit(sub.view()).unwrap();
                assert_eq!(
                    adjusted_rand(&expected, &labels),
                    1.0,
                    "{linkage:?} trial {trial}"
                );
            }
        }
    }

    #[test]
    fn kmeans_on_distances_finds_separated_blobs() {
        let (x, y) = blobs(5, 80, 5, 6);
        let dist = PairDistances::from_features(x.view());
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut s = Scratch::default();
        let mut labels = Vec::new();
        let pictures: Vec<usize> = (0..80).collect();
        cluster_small(
            &dist,
            &pictures,
            5,
            SmallMethod::KMeans { n_init: 5 },
            &mut rng,
            &mut s,
            &mut labels,
        );
        assert!(adjusted_rand(&y, &labels) > 0.95);
        // Its inertia equals the one computed from the features.
        let mut inertia = 0.0;
        for c in 0..5 {
            let members: Vec<usize> = (0..80).filter(|&i| labels[i] == c).collect();
            let sub = x.select(ndarray::Axis(0), &members).mapv(|v| v as f64);
            let mean = sub.mean_axis(ndarray::Axis(0)).unwrap();
            inertia += sub
                .rows()
                .into_iter()
                .map(|r| (&r - &mean).mapv(|v| v * v).sum())
                .sum::<f64>();
        }
        let from_distances = (0..80).map(|i| own_cost(i, 80, &s)).sum::<f64>();
        // `s` holds the last run's codes; recompute on the kept best.
        s.code.clone_from(&labels);
        let kept = (0..80).map(|i| own_cost(i, 80, &s)).sum::<f64>();
        assert!(
            (kept - inertia).abs() < 1e-3 * inertia,
            "{kept} vs {inertia} ({from_distances})"
        );
    }

    #[test]
    fn degenerate_problems_do_not_panic() {
        let x = ndarray::Array2::<f32>::zeros((6, 3));
        let dist = PairDistances::from_features(x.view());
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut s = Scratch::default();
        let mut labels = Vec::new();
        for method in [
            SmallMethod::Linkage(Linkage::Ward),
            SmallMethod::KMeans { n_init: 2 },
        ] {
            for k in [1, 2, 5, 6, 9] {
                cluster_small(
                    &dist,
                    &[0, 1, 2, 3, 4, 5],
                    k,
                    method,
                    &mut rng,
                    &mut s,
                    &mut labels,
                );
                assert_eq!(labels.len(), 6);
            }
        }
    }
}
