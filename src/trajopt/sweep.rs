//! Hyperparameter sweeps like thesis Table 7.1: every combination of a grid of
//! (sigma_ini, v, alpha, epsilon_ini) learnt on fresh backends, in parallel, one row each.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::{LearnParams, learn};
use crate::robot::Backend;

/// The values tried for each hyperparameter; defaults are Table 7.1's (81 combinations).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Grid {
    pub sigma_ini: Vec<f64>,
    pub v: Vec<f64>,
    pub epsilon_ini: Vec<f64>,
    pub alpha: Vec<f64>,
    /// Seeds per combination (the thesis ran one).
    pub seeds: u64,
}

impl Default for Grid {
    fn default() -> Self {
        Grid {
            sigma_ini: vec![1.0, 10.0, 100.0],
            v: vec![0.1, 1.0, 10.0],
            epsilon_ini: vec![1e2, 1e3, 1e4],
            alpha: vec![1e-3, 1e-5, 1e-7],
            seeds: 1,
        }
    }
}

impl Grid {
    /// Every combination, in the order of the table (sigma_ini, v, epsilon_ini, alpha).
    pub fn combinations(&self, base: &LearnParams) -> Vec<LearnParams> {
        let mut out = Vec::new();
        for &sigma_ini in &self.sigma_ini {
            for &v in &self.v {
                for &epsilon_ini in &self.epsilon_ini {
                    for &alpha in &self.alpha {
                        out.push(LearnParams {
                            sigma_ini,
                            v,
                            epsilon_ini,
                            alpha,
                            ..*base
                        });
                    }
                }
            }
        }
        out
    }
}

/// One combination's result over its seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SweepRow {
    pub sigma_ini: f64,
    pub v: f64,
    pub epsilon_ini: f64,
    pub alpha: f64,
    /// Seeds that reached the tolerance within the iteration budget.
    pub converged: u64,
    pub seeds: u64,
    /// Seeds whose learning stopped on an error (no positive definite update).
    pub failed: u64,
    /// Median iterations of the converged seeds (the table's underlined numbers).
    pub median_iterations: Option<f64>,
    /// Median final distance, mm (the table's other numbers).
    pub median_final_mm: f64,
}

fn median(mut v: Vec<f64>) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    })
}

/// Runs the grid; `backend` builds a fresh simulator per run, `stop` is polled between
/// runs and `done` told of each finished row (any thread).
pub fn sweep(
    grid: &Grid,
    base: &LearnParams,
    backend: &(dyn Fn() -> Box<dyn Backend> + Sync),
    stop: &(dyn Fn() -> bool + Sync),
    done: &(dyn Fn(&SweepRow) + Sync),
) -> Result<Vec<SweepRow>, String> {
    grid.combinations(base)
        .into_par_iter()
        .map(|p| {
            let row = sweep_row(&p, grid.seeds, base.seed, backend, stop)?;
            done(&row);
            Ok(row)
        })
        .collect()
}

/// The rows of `cells` (combinations of a grid), learnt in parallel, in their order: a piece
/// of a sweep job.
pub fn sweep_rows(
    cells: &[LearnParams],
    seeds: u64,
    base_seed: u64,
    backend: &(dyn Fn() -> Box<dyn Backend> + Sync),
    stop: &(dyn Fn() -> bool + Sync),
) -> Result<Vec<SweepRow>, String> {
    cells
        .par_iter()
        .map(|p| sweep_row(p, seeds, base_seed, backend, stop))
        .collect()
}

/// One combination `p` learnt with `seeds` seeds from `base_seed` on, in parallel: the row
/// of [`sweep`] for it.
pub fn sweep_row(
    p: &LearnParams,
    seeds: u64,
    base_seed: u64,
    backend: &(dyn Fn() -> Box<dyn Backend> + Sync),
    stop: &(dyn Fn() -> bool + Sync),
) -> Result<SweepRow, String> {
    let seeds = seeds.max(1);
    // Each seed's outcome, in seed order whatever thread ran it.
    let outcomes: Vec<Option<(f64, Option<f64>)>> = (0..seeds)
        .into_par_iter()
        .map(|s| {
            if stop() {
                return Err("stopped".to_string());
            }
            let params = LearnParams {
                seed: base_seed.wrapping_add(s),
                ..*p
            };
            let mut sim = backend();
            // A combination that breaks the learner (say sigma_ini = 100 on a joint range
            // of 340 degrees) is a result of the sweep, not its failure.
            Ok(match learn(sim.as_mut(), &params, &mut |_| !stop()) {
                Ok(out) => Some((
                    out.final_distance_mm,
                    out.converged.then_some(out.iterations.len() as f64),
                )),
                Err(_) => None,
            })
        })
        .collect::<Result<_, String>>()?;
    if stop() {
        return Err("stopped".to_string());
    }
    let finals: Vec<f64> = outcomes.iter().flatten().map(|o| o.0).collect();
    let iterations: Vec<f64> = outcomes.iter().flatten().filter_map(|o| o.1).collect();
    Ok(SweepRow {
        sigma_ini: p.sigma_ini,
        v: p.v,
        epsilon_ini: p.epsilon_ini,
        alpha: p.alpha,
        converged: iterations.len() as u64,
        seeds,
        failed: outcomes.iter().filter(|o| o.is_none()).count() as u64,
        median_iterations: median(iterations),
        median_final_mm: median(finals).unwrap_or(f64::NAN),
    })
}
