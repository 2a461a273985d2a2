//! `ursa bench trajectory`: the trajectory issue's measurements on the simulated arms —
//! iterations to 1 mm and 0.1 mm per (cost model, update, N, T, batch reuse) over seeds,
//! wall time per iteration, and the time of a Table 7.1 sweep (81 combinations).

use std::time::Instant;

use comfy_table::Table;

use crate::robot::{Arm, Backend, PositioningSim, SimSettings};
use crate::trajopt::sweep::{Grid, sweep};
use crate::trajopt::{CostModel, LearnParams, Update, learn};

#[derive(Debug, Clone, clap::Args)]
pub struct TrajectoryBench {
    /// Seeds per combination.
    #[arg(long, default_value_t = 10)]
    pub seeds: u64,
    /// Rollouts per iteration, comma-separated list.
    #[arg(long, default_value = "40", value_delimiter = ',')]
    pub samples: Vec<usize>,
    /// Time steps of the trajectory, comma-separated list.
    #[arg(long, default_value = "1", value_delimiter = ',')]
    pub horizons: Vec<usize>,
    /// quadratic-regression and/or state-augmented.
    #[arg(long, default_value = "quadratic-regression", value_delimiter = ',')]
    pub cost_models: Vec<String>,
    /// first-order and/or second-order.
    #[arg(long, default_value = "second-order", value_delimiter = ',')]
    pub updates: Vec<String>,
    /// Earlier batches reused, comma-separated list.
    #[arg(long, default_value = "0", value_delimiter = ',')]
    pub reuse: Vec<usize>,
    /// Most learning iterations of one run.
    #[arg(long, default_value_t = 16)]
    pub max_iterations: usize,
    /// The simulated arm: iiwa14, ur10 or irb140.
    #[arg(long, default_value = "iiwa14")]
    pub robot: String,
    /// Target in mm (default the acceptance target of the robot).
    #[arg(long, value_delimiter = ',')]
    pub target: Option<Vec<f64>>,
    /// Also time the Table 7.1 sweep (81 combinations, one seed each).
    #[arg(long)]
    pub sweep: bool,
}

fn parse<T: serde::de::DeserializeOwned>(name: &str) -> anyhow::Result<T> {
    serde_json::from_value(serde_json::Value::String(name.into()))
        .map_err(|_| anyhow::anyhow!("unknown value '{name}'"))
}

/// The acceptance targets: the thesis's for the iiwa, reachable ones for the others.
fn default_target(robot: &str) -> [f64; 3] {
    match robot {
        "ur10" => [-800.0, -300.0, 300.0],
        "irb140" => [400.0, 100.0, 300.0],
        _ => [500.0, 500.0, 500.0],
    }
}

/// First iteration (1-based) whose mean controller is within `mm`.
fn iterations_to(distances: &[f64], mm: f64) -> Option<usize> {
    distances.iter().position(|&d| d <= mm).map(|i| i + 1)
}

fn summary(hits: &[Option<usize>]) -> String {
    let mut got: Vec<usize> = hits.iter().flatten().copied().collect();
    got.sort_unstable();
    let median = if got.is_empty() {
        "-".to_string()
    } else {
        got[got.len() / 2].to_string()
    };
    format!("{}/{} (median {median})", got.len(), hits.len())
}

pub fn run_trajectory(b: &TrajectoryBench) -> anyhow::Result<()> {
    let arm = Arm::by_name(&b.robot).ok_or_else(|| anyhow::anyhow!("unknown robot"))?;
    let target = match &b.target {
        Some(t) if t.len() == 3 => [t[0], t[1], t[2]],
        Some(_) => anyhow::bail!("--target needs three numbers"),
        None => default_target(&b.robot),
    };
    let make = || -> Box<dyn Backend> {
        Box::new(PositioningSim::new(
            arm.clone(),
            target,
            vec![0.0; arm.joints()],
            SimSettings::default(),
        ))
    };
    let mut table = Table::new();
    table.load_preset(comfy_table::presets::UTF8_BORDERS_ONLY);
    table.set_header(vec![
        "cost model",
        "update",
        "N",
        "T",
        "reuse",
        "reached 1 mm",
        "reached 0.1 mm",
        "ms / iteration",
    ]);
    for cost_model in &b.cost_models {
        for update in &b.updates {
            for &horizon in &b.horizons {
                for &samples in &b.samples {
                    for &reuse in &b.reuse {
                        let base = LearnParams {
                            samples,
                            horizon,
                            reuse_batches: reuse,
                            max_iterations: b.max_iterations,
                            cost_model: parse::<CostModel>(cost_model)?,
                            update: parse::<Update>(update)?,
                            ..Default::default()
                        };
                        let (mut to_1, mut to_01) = (Vec::new(), Vec::new());
                        let (mut ms, mut its) = (0.0, 0);
                        for seed in 0..b.seeds {
                            let p = LearnParams { seed, ..base };
                            let mut sim = make();
                            let t = Instant::now();
                            let out = learn(sim.as_mut(), &p, &mut |_| true);
                            ms += t.elapsed().as_secs_f64() * 1e3;
                            let d: Vec<f64> = match out {
                                Ok(o) => o.iterations.iter().map(|i| i.distance_mm).collect(),
                                Err(_) => Vec::new(),
                            };
                            its += d.len();
                            to_1.push(iterations_to(&d, 1.0));
                            to_01.push(iterations_to(&d, 0.1));
                        }
                        table.add_row(vec![
                            cost_model.clone(),
                            update.clone(),
                            samples.to_string(),
                            horizon.to_string(),
                            reuse.to_string(),
                            summary(&to_1),
                            summary(&to_01),
                            format!("{:.3}", ms / its.max(1) as f64),
                        ]);
                    }
                }
            }
        }
    }
    println!(
        "{} positioning from q = 0 to {target:?} mm, {} seeds, at most {} iterations \
         (sigma_ini 1, v 0.1, alpha 1e-7, epsilon_ini 1e3 per step)",
        arm.name, b.seeds, b.max_iterations
    );
    println!("{table}");
    if b.sweep {
        let grid = Grid::default();
        let base = LearnParams::default();
        let t = Instant::now();
        let rows = sweep(&grid, &base, &make, &|| false, &|_| {}).map_err(anyhow::Error::msg)?;
        let converged = rows.iter().filter(|r| r.converged > 0).count();
        // Table 7.1's layout: iterations to 0.1 mm where reached, else the distance left.
        let mut t71 = Table::new();
        t71.load_preset(comfy_table::presets::UTF8_BORDERS_ONLY);
        let mut header = vec!["sigma_ini".to_string(), "v".into(), "epsilon_ini".into()];
        header.extend(grid.alpha.iter().map(|a| format!("alpha {a:e}")));
        t71.set_header(header);
        for chunk in rows.chunks(grid.alpha.len()) {
            let mut line = vec![
                chunk[0].sigma_ini.to_string(),
                chunk[0].v.to_string(),
                chunk[0].epsilon_ini.to_string(),
            ];
            line.extend(chunk.iter().map(|r| match r.median_iterations {
                Some(i) => format!("{i} it"),
                None => format!("{:.2} mm", r.median_final_mm),
            }));
            t71.add_row(line);
        }
        println!("{t71}");
        println!(
            "Table 7.1 sweep: {} combinations in {:.2} s on {} threads, {converged} reached 0.1 mm within 16 iterations",
            rows.len(),
            t.elapsed().as_secs_f64(),
            rayon::current_num_threads()
        );
    }
    Ok(())
}
