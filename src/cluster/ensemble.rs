//! Multi-view ensemble clustering (MVEC, thesis sections 4.2.4 and 5.4.2).
//!
//! Several partitions of the same objects (one per feature extractor, or one per random draw
//! of a picture of each object, or both) are summarised by their co-association matrix
//! (eq. 5.1): `A[p][q]` is the fraction of partitions that put objects p and q together.
//! The consensus is average-linkage agglomerative clustering with `1 - A` as the distance
//! (eq. 5.2), the choice of the thesis.
//!
//! Draws are independent and seeded one by one (draw `t` uses `seed + t`), and the
//! co-association is a sum of integer counts, so the result is the same for the same seed
//! whatever the number of threads.

use ndarray::Array2;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;

use super::ClusterError;
use super::agglomerative::{AgglomerativeParams, Linkage};

/// Counts of how often each pair of `n` objects shared a cluster, over `partitions`.
#[derive(Debug, Clone, PartialEq)]
pub struct CoAssociation {
    n: usize,
    /// Upper triangle, row-major, diagonal excluded.
    together: Vec<u32>,
    partitions: u32,
}

impl CoAssociation {
    pub fn new(n: usize) -> Self {
        CoAssociation {
            n,
            together: vec![0; n * n.saturating_sub(1) / 2],
            partitions: 0,
        }
    }

    pub fn n(&self) -> usize {
        self.n
    }

    pub fn partitions(&self) -> u32 {
        self.partitions
    }

    fn index(&self, p: usize, q: usize) -> usize {
        let (p, q) = if p < q { (p, q) } else { (q, p) };
        p * (2 * self.n - p - 1) / 2 + (q - p - 1)
    }

    /// Adds one partition: `labels[i]` is the cluster of object i.
    pub fn add(&mut self, labels: &[usize]) {
        assert_eq!(labels.len(), self.n, "a partition labels every object");
        for p in 0..self.n {
            for q in p + 1..self.n {
                if labels[p] == labels[q] {
                    let i = self.index(p, q);
                    self.together[i] += 1;
                }
            }
        }
        self.partitions += 1;
    }

    /// Sums two accumulators over the same objects.
    pub fn merge(mut self, other: CoAssociation) -> CoAssociation {
        assert_eq!(self.n, other.n);
        for (a, b) in self.together.iter_mut().zip(&other.together) {
            *a += b;
        }
        self.partitions += other.partitions;
        self
    }

    /// `A[p][q]` of eq. 5.1 (1 on the diagonal).
    pub fn get(&self, p: usize, q: usize) -> f64 {
        if p == q {
            return 1.0;
        }
        self.together[self.index(p, q)] as f64 / self.partitions.max(1) as f64
    }

    pub fn matrix(&self) -> Array2<f64> {
        Array2::from_shape_fn((self.n, self.n), |(p, q)| self.get(p, q))
    }

    /// The consensus partition into `k` clusters (eq. 5.2).
    pub fn consensus(&self, k: usize) -> Result<Vec<usize>, ClusterError> {
        let distances = Array2::from_shape_fn((self.n, self.n), |(p, q)| 1.0 - self.get(p, q));
        AgglomerativeParams {
            k,
            linkage: Linkage::Average,
        }
        .fit_precomputed(distances)
    }
}

/// How sure the consensus is about each object: the mean co-association with its bin mates
/// minus the mean co-association with the members of the next-best bin, in [-1, 1] (1: it
/// was always with its mates and never with anyone else). An object alone in its bin counts
/// its mates' term as 1.
pub fn confidences(a: &CoAssociation, labels: &[usize]) -> Vec<f64> {
    let k = labels.iter().copied().max().map_or(0, |m| m + 1);
    (0..a.n())
        .map(|p| {
            let mut sum = vec![0.0; k];
            let mut count = vec![0usize; k];
            for q in (0..a.n()).filter(|&q| q != p) {
                sum[labels[q]] += a.get(p, q);
                count[labels[q]] += 1;
            }
            let mean = |c: usize| {
                if count[c] == 0 {
                    None
                } else {
                    Some(sum[c] / count[c] as f64)
                }
            };
            let own = mean(labels[p]).unwrap_or(1.0);
            let other = (0..k)
                .filter(|&c| c != labels[p])
                .filter_map(mean)
                .fold(0.0, f64::max);
            own - other
        })
        .collect()
}

/// One picture of every object, uniformly at random, from `seed`: `pictures[o]` lists the
/// pictures of object o. Draw t of [`picture_draws`] is `one_picture_per_object(_, seed + t)`,
/// and the sampled problems of the Table 5.2 protocol are drawn the same way.
pub fn one_picture_per_object(pictures: &[Vec<usize>], seed: u64) -> Vec<usize> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    pictures
        .iter()
        .map(|p| p[rng.random_range(0..p.len())])
        .collect()
}

/// The co-association of the partitions of `draws` draws, draw `t` taking one picture of
/// every object uniformly at random (seeded by `seed + t`) and handing the chosen picture
/// indices to `partitions` (which also gets the draw's seed), which clusters them once per
/// view. `pictures[o]` lists the pictures of object o. Draws run in parallel.
pub fn picture_draws<F>(
    pictures: &[Vec<usize>],
    draws: u64,
    seed: u64,
    partitions: F,
) -> Result<CoAssociation, ClusterError>
where
    F: Fn(&[usize], u64) -> Result<Vec<Vec<usize>>, ClusterError> + Sync,
{
    if pictures.iter().any(|p| p.is_empty()) {
        return Err(ClusterError::EmptyData);
    }
    let n = pictures.len();
    (0..draws)
        .into_par_iter()
        .try_fold(
            || CoAssociation::new(n),
            |mut acc, t| {
                let draw_seed = seed.wrapping_add(t);
                let picked = one_picture_per_object(pictures, draw_seed);
                for labels in partitions(&picked, draw_seed)? {
                    acc.add(&labels);
                }
                Ok(acc)
            },
        )
        .try_reduce(|| CoAssociation::new(n), |a, b| Ok(a.merge(b)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn co_association_counts_pairs_and_the_consensus_follows_the_majority() {
        let mut a = CoAssociation::new(4);
        a.add(&[0, 0, 1, 1]);
        a.add(&[0, 0, 1, 1]);
        a.add(&[0, 1, 1, 0]);
        assert_eq!(a.partitions(), 3);
        assert!((a.get(0, 1) - 2.0 / 3.0).abs() < 1e-12);
        assert!((a.get(1, 2) - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!(a.get(2, 2), 1.0);
        assert_eq!(a.get(3, 0), a.get(0, 3));
        let labels = a.consensus(2).unwrap();
        assert_eq!(labels[0], labels[1]);
        assert_eq!(labels[2], labels[3]);
        assert_ne!(labels[0], labels[2]);
        let conf = confidences(&a, &labels);
        // Object 0: with 1 two times in three, with {2, 3} on average one time in six.
        assert!(
            (conf[0] - (2.0 / 3.0 - 1.0 / 6.0)).abs() < 1e-12,
            "{conf:?}"
        );
    }

    #[test]
    fn draws_are_reproducible_whatever_the_thread_count() {
        // Object o has pictures 3o..3o+3; the partition groups objects by the parity of the
        // chosen picture, so it depends on the draw.
        let pictures: Vec<Vec<usize>> = (0..6).map(|o| (3 * o..3 * o + 3).collect()).collect();
        let by_parity =
            |picked: &[usize], _seed: u64| Ok(vec![picked.iter().map(|p| p % 2).collect()]);
        let run = |threads| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| picture_draws(&pictures, 500, 11, by_parity).unwrap())
        };
        let one = run(1);
        assert_eq!(one.partitions(), 500);
        assert_eq!(one, run(3));
        assert_ne!(one, picture_draws(&pictures, 500, 12, by_parity).unwrap());
    }
}
