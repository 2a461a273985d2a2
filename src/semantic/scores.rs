//! The semantic view scores of section 6.4.2 by Monte Carlo: draw random problems, one random
//! view per scene, cluster each with the pipeline, and average per picture its local
//! Fowlkes-Mallows index (the individual score s(I), eq. 6.10-6.11) and the problem's global
//! index (the global score S(I)) over the problems that contain it.
//!
//! Problems come in chunks; chunk `c` draws from its own random stream of the seed, so the
//! result does not depend on the number of threads, and a job can store finished chunks and
//! resume with the next one.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::ViewCatalog;
use super::problems::{Problem, ProblemShape, random_views, sample_problem};
use super::small::{PairDistances, Scratch, SmallMethod, cluster_small};
use crate::metrics::fowlkes_mallows_dense;

/// Running sums per picture of the full set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScoreSums {
    pub individual: Vec<f64>,
    pub global: Vec<f64>,
    pub count: Vec<u64>,
    pub problems: u64,
    /// Sum of the problems' sizes (pictures), for the mean size.
    pub pictures: u64,
}

impl ScoreSums {
    pub fn zeros(n: usize) -> ScoreSums {
        ScoreSums {
            individual: vec![0.0; n],
            global: vec![0.0; n],
            count: vec![0; n],
            problems: 0,
            pictures: 0,
        }
    }

    pub fn add(&mut self, other: &ScoreSums) {
        for (a, b) in self.individual.iter_mut().zip(&other.individual) {
            *a += b;
        }
        for (a, b) in self.global.iter_mut().zip(&other.global) {
            *a += b;
        }
        for (a, b) in self.count.iter_mut().zip(&other.count) {
            *a += b;
        }
        self.problems += other.problems;
        self.pictures += other.pictures;
    }
}

/// Where the problems come from and how they are clustered.
#[derive(Debug, Clone, Copy)]
pub struct ScoreSetup<'a> {
    pub catalog: &'a ViewCatalog,
    pub distances: &'a PairDistances,
    pub method: SmallMethod,
    pub shape: ProblemShape,
    pub seed: u64,
}

/// The random stream of chunk `chunk` of a seed (also used by the evaluations).
pub fn chunk_rng(seed: u64, chunk: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(chunk);
    rng
}

/// Sums of chunk `chunk` (`problems` problems), on the calling thread.
pub fn score_chunk(setup: &ScoreSetup, chunk: u64, problems: u64) -> ScoreSums {
    let mut sums = ScoreSums::zeros(setup.catalog.n_pictures);
    let mut rng = chunk_rng(setup.seed, chunk);
    let mut problem = Problem::default();
    let mut pictures = Vec::new();
    let mut labels = Vec::new();
    let mut scratch = Scratch::default();
    let (mut cells, mut local) = (Vec::new(), Vec::new());
    for _ in 0..problems {
        sample_problem(setup.catalog, &setup.shape, &mut rng, &mut problem);
        random_views(setup.catalog, &problem, &mut rng, &mut pictures);
        cluster_small(
            setup.distances,
            &pictures,
            problem.k,
            setup.method,
            &mut rng,
            &mut scratch,
            &mut labels,
        );
        let global = fowlkes_mallows_dense(
            &problem.truth,
            &labels,
            (problem.k, problem.k.max(pictures.len())),
            &mut cells,
            &mut local,
        );
        for (&p, &l) in pictures.iter().zip(&local) {
            sums.individual[p] += l;
            sums.global[p] += global;
            sums.count[p] += 1;
        }
        sums.problems += 1;
        sums.pictures += pictures.len() as u64;
    }
    sums
}

/// Sums of chunks `chunks` in parallel, out of `total` problems cut into chunks of
/// `per_chunk`: the last chunk of `total` holds the remainder, so any range of chunks adds
/// up to exactly the problems it covers.
///
/// The chunks are solved in parallel but added in their order, not in rayon's reduction
/// tree, whose shape follows work stealing: floating-point addition is not associative, and
/// the same problems must give the same scores bit for bit whatever the threads, in one
/// process or sharded over several.
pub fn score_chunks(
    setup: &ScoreSetup,
    chunks: std::ops::Range<u64>,
    per_chunk: u64,
    total: u64,
) -> ScoreSums {
    let parts: Vec<ScoreSums> = chunks
        .into_par_iter()
        .map(|c| score_chunk(setup, c, per_chunk.min(total.saturating_sub(c * per_chunk))))
        .collect();
    let mut sums = ScoreSums::zeros(setup.catalog.n_pictures);
    for part in &parts {
        sums.add(part);
    }
    sums
}

/// The scores of the pictures of a catalog: raw means and the per-scene rescaling to
/// [0, 1] that the learned scorers are trained on (some objects are harder than others).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ViewScores {
    /// s(I), `None` for pictures that no problem contained.
    pub individual: Vec<Option<f64>>,
    /// S(I).
    pub global: Vec<Option<f64>>,
    pub individual_scaled: Vec<Option<f64>>,
    pub global_scaled: Vec<Option<f64>>,
    pub count: Vec<u64>,
}

impl ViewScores {
    pub fn from_sums(catalog: &ViewCatalog, sums: &ScoreSums) -> ViewScores {
        let mean = |v: &[f64]| -> Vec<Option<f64>> {
            v.iter()
                .zip(&sums.count)
                .map(|(&s, &c)| (c > 0).then(|| s / c as f64))
                .collect()
        };
        let individual = mean(&sums.individual);
        let global = mean(&sums.global);
        ViewScores {
            individual_scaled: scaled_per_scene(catalog, &individual),
            global_scaled: scaled_per_scene(catalog, &global),
            individual,
            global,
            count: sums.count.clone(),
        }
    }
}

/// Min-max rescaling within each scene; a scene whose views all score the same gets 1.
fn scaled_per_scene(catalog: &ViewCatalog, raw: &[Option<f64>]) -> Vec<Option<f64>> {
    let mut out = vec![None; raw.len()];
    for scene in &catalog.scenes {
        let values = scene.pictures.iter().filter_map(|&p| raw[p]);
        let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
        for &p in &scene.pictures {
            out[p] = raw[p].map(|v| if hi > lo { (v - lo) / (hi - lo) } else { 1.0 });
        }
    }
    out
}

#[cfg(test)]
pub(crate) mod tests {
    use super::super::tests::grid;
    use super::*;
    use crate::cluster::agglomerative::Linkage;

    /// Categories on a line, views of each scene spread around it: view 0 of every scene
    /// sits on its category's centre, later views further out towards the other categories.
    pub(crate) fn toy() -> (ViewCatalog, PairDistances) {
        let pictures = grid(6, 1, 3, 6);
        let catalog = ViewCatalog::new(&pictures, (0.0, 0.0)).unwrap();
        let mut rng = chunk_rng(9, 0);
        let features = ndarray::Array2::from_shape_fn((pictures.len(), 4), |(i, j)| {
            let c = (i / 18) as f32;
            let v = (i % 6) as f32;
            let noise: f32 = rand::Rng::random_range(&mut rng, -0.3..0.3);
            if j == 0 {
                4.0 * c + noise
            } else {
                0.9 * v * noise.signum() + noise
            }
        });
        let distances = PairDistances::from_features(features.view());
        (catalog, distances)
    }

    #[test]
    fn good_views_score_higher_and_the_result_does_not_depend_on_threads() {
        let (catalog, distances) = toy();
        let setup = ScoreSetup {
            catalog: &catalog,
            distances: &distances,
            method: SmallMethod::Linkage(Linkage::Ward),
            shape: ProblemShape::default(),
            seed: 4,
        };
        let sums = score_chunks(&setup, 0..8, 500, 4000);
        let mut serial = ScoreSums::zeros(catalog.n_pictures);
        for c in 0..8 {
            serial.add(&score_chunk(&setup, c, 500));
        }
        assert_eq!(sums.count, serial.count);
        assert_eq!(sums.problems, 4000);
        // Bit for bit, whatever the threads: chunks are added in their order.
        assert_eq!(sums.individual, serial.individual);
        assert_eq!(sums.global, serial.global);
        let one_thread = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap()
            .install(|| score_chunks(&setup, 0..8, 500, 4000));
        assert_eq!(one_thread, sums);
        // A total that is no multiple of the chunk: the last chunk holds the remainder.
        assert_eq!(score_chunks(&setup, 0..3, 2000, 4500).problems, 4500);
        let scores = ViewScores::from_sums(&catalog, &sums);
        let mean_of_view = |v: usize| {
            let vals: Vec<f64> = (0..catalog.n_pictures)
                .filter(|p| p % 6 == v)
                .filter_map(|p| scores.individual[p])
                .collect();
            vals.iter().sum::<f64>() / vals.len() as f64
        };
        assert!(
            mean_of_view(0) > mean_of_view(5) + 0.05,
            "{} vs {}",
            mean_of_view(0),
            mean_of_view(5)
        );
        for scene in &catalog.scenes {
            let s: Vec<f64> = scene
                .pictures
                .iter()
                .filter_map(|&p| scores.individual_scaled[p])
                .collect();
            assert!(s.iter().all(|v| (0.0..=1.0).contains(v)));
            assert!(s.contains(&1.0));
        }
    }
}
