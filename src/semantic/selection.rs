//! Evaluation of view selectors (thesis Tables 6.2 and 6.3): draw problems, let each selector
//! choose one view per scene, cluster the chosen pictures with each pipeline and score the
//! partition (FM, NMI, purity) against the categories. Every selector sees the same problems
//! (paired comparison), so differences between selectors get their own, tighter intervals.

use rand::Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::ViewCatalog;
use super::problems::{Problem, ProblemShape, sample_problem};
use super::scores::chunk_rng;
use super::small::{PairDistances, Scratch, SmallMethod, cluster_small};
use crate::metrics::{fowlkes_mallows, nmi, purity};

/// How a selector picks a scene's view.
#[derive(Debug, Clone, Copy)]
pub enum Selector<'a> {
    /// The scene's reference view (FIXED; TOP in the thesis).
    Fixed,
    /// Uniformly at random (RAND).
    Random,
    /// The view with the highest value of a per-picture score (OPT_ind with s(I), OPT_glob
    /// with S(I), a learned scorer with its predictions). Pictures without a value lose.
    Best(&'a [Option<f64>]),
}

/// A clustering pipeline: the pictures' distances under one feature extractor and a method.
#[derive(Debug, Clone, Copy)]
pub struct Pipeline<'a> {
    pub distances: &'a PairDistances,
    pub method: SmallMethod,
}

pub const METRICS: [&str; 3] = ["fm", "nmi", "purity"];

/// Per problem values of one (selector, pipeline): `values[metric][problem]`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Outcomes {
    pub values: [Vec<f64>; 3],
}

/// Mean and 95% normal interval half-width.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Estimate {
    pub mean: f64,
    pub ci95: f64,
    pub n: usize,
}

impl Estimate {
    pub fn of(v: &[f64]) -> Estimate {
        let n = v.len();
        let mean = v.iter().sum::<f64>() / n.max(1) as f64;
        let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n.max(2) - 1) as f64;
        Estimate {
            mean,
            ci95: 1.96 * (var / n.max(1) as f64).sqrt(),
            n,
        }
    }

    /// Of the paired differences `a - b`.
    pub fn of_difference(a: &[f64], b: &[f64]) -> Estimate {
        let d: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - y).collect();
        Estimate::of(&d)
    }
}

fn choose<R: Rng>(
    catalog: &ViewCatalog,
    problem: &Problem,
    selector: Selector,
    rng: &mut R,
    out: &mut Vec<usize>,
) {
    out.clear();
    for &s in &problem.scenes {
        let scene = &catalog.scenes[s];
        let pick = match selector {
            Selector::Fixed => scene.reference.unwrap_or(scene.pictures[0]),
            Selector::Random => scene.pictures[rng.random_range(0..scene.pictures.len())],
            Selector::Best(score) => *scene
                .pictures
                .iter()
                .max_by(|&&a, &&b| {
                    let (x, y) = (score[a].unwrap_or(f64::MIN), score[b].unwrap_or(f64::MIN));
                    x.total_cmp(&y).then(b.cmp(&a))
                })
                .expect("a scene has pictures"),
        };
        out.push(pick);
    }
}

/// `outcomes[selector][pipeline]` over `problems` problems drawn from `catalog`.
pub fn evaluate_selectors(
    catalog: &ViewCatalog,
    shape: &ProblemShape,
    selectors: &[Selector],
    pipelines: &[Pipeline],
    problems: u64,
    seed: u64,
) -> Vec<Vec<Outcomes>> {
    const CHUNK: u64 = 250;
    let chunks = problems.div_ceil(CHUNK);
    let parts: Vec<Vec<Vec<Outcomes>>> = (0..chunks)
        .into_par_iter()
        .map(|c| {
            let n = CHUNK.min(problems - c * CHUNK);
            evaluate_chunk(catalog, shape, selectors, pipelines, n, seed, c)
        })
        .collect();
    let mut out = no_outcomes(selectors, pipelines);
    for part in parts {
        for (o, p) in out.iter_mut().zip(part) {
            for (oo, pp) in o.iter_mut().zip(p) {
                for m in 0..3 {
                    oo.values[m].extend_from_slice(&pp.values[m]);
                }
            }
        }
    }
    out
}

/// An empty `outcomes[selector][pipeline]`.
fn no_outcomes(selectors: &[Selector], pipelines: &[Pipeline]) -> Vec<Vec<Outcomes>> {
    vec![vec![Outcomes::default(); pipelines.len()]; selectors.len()]
}

fn evaluate_chunk(
    catalog: &ViewCatalog,
    shape: &ProblemShape,
    selectors: &[Selector],
    pipelines: &[Pipeline],
    problems: u64,
    seed: u64,
    chunk: u64,
) -> Vec<Vec<Outcomes>> {
    let mut rng = chunk_rng(seed, chunk);
    let mut out = no_outcomes(selectors, pipelines);
    let mut problem = Problem::default();
    let (mut pictures, mut labels, mut scratch) = (Vec::new(), Vec::new(), Scratch::default());
    for _ in 0..problems {
        sample_problem(catalog, shape, &mut rng, &mut problem);
        // Every selector's clustering draws (k-means seeds) from the same stream state.
        let problem_seed: u64 = rng.random();
        for (si, &selector) in selectors.iter().enumerate() {
            choose(catalog, &problem, selector, &mut rng, &mut pictures);
            for (pi, pipeline) in pipelines.iter().enumerate() {
                let mut cluster_rng = chunk_rng(problem_seed, pi as u64);
                cluster_small(
                    pipeline.distances,
                    &pictures,
                    problem.k,
                    pipeline.method,
                    &mut cluster_rng,
                    &mut scratch,
                    &mut labels,
                );
                let o = &mut out[si][pi];
                o.values[0].push(fowlkes_mallows(&problem.truth, &labels));
                o.values[1].push(nmi(&problem.truth, &labels));
                o.values[2].push(purity(&problem.truth, &labels));
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cluster::agglomerative::Linkage;
    use crate::semantic::scores::{ScoreSetup, ViewScores, score_chunks};

    #[test]
    fn the_oracle_beats_random_and_random_matches_itself() {
        let (catalog, distances) = crate::semantic::scores::tests::toy();
        let shape = ProblemShape::default();
        let setup = ScoreSetup {
            catalog: &catalog,
            distances: &distances,
            method: SmallMethod::Linkage(Linkage::Ward),
            shape,
            seed: 1,
        };
        let scores = ViewScores::from_sums(&catalog, &score_chunks(&setup, 0..4, 1000, 4000));
        let pipelines = [
            Pipeline {
                distances: &distances,
                method: SmallMethod::Linkage(Linkage::Ward),
            },
            Pipeline {
                distances: &distances,
                method: SmallMethod::KMeans { n_init: 2 },
            },
        ];
        let selectors = [
            Selector::Fixed,
            Selector::Random,
            Selector::Best(&scores.individual),
        ];
        let out = evaluate_selectors(&catalog, &shape, &selectors, &pipelines, 600, 3);
        assert_eq!(out[0][0].values[0].len(), 600);
        let (fixed_all, random_all, best_all) = (&out[0], &out[1], &out[2]);
        for ((fixed, random), best) in fixed_all.iter().zip(random_all).zip(best_all) {
            let d = Estimate::of_difference(&best.values[0], &random.values[0]);
            let fixed = Estimate::of(&fixed.values[0]);
            let random = Estimate::of(&random.values[0]);
            let best = Estimate::of(&best.values[0]);
            assert!(best.mean > random.mean + random.ci95, "{best:?} {random:?}");
            // View 0 is the toy's best view: FIXED is an oracle here too.
            assert!(fixed.mean >= best.mean - 0.02, "{fixed:?} {best:?}");
            assert!(d.mean > d.ci95);
        }
        let again = evaluate_selectors(&catalog, &shape, &selectors, &pipelines, 600, 3);
        assert!(again == out, "seeded evaluations repeat exactly");
    }
}
