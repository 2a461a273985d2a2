//! `ursa bench trajectory`: wall time per learning iteration on the simulated iiwa (the
//! acceptance setting of the trajectory issue), over several seeds.

use std::time::Instant;

use comfy_table::Table;

use crate::robot::{Arm, PositioningSim, SimSettings};
use crate::trajopt::{LearnParams, learn_positioning};

#[derive(Debug, Clone, clap::Args)]
pub struct TrajectoryBench {
    #[arg(long, default_value_t = 10)]
    pub seeds: u64,
    #[arg(long, default_value_t = 40)]
    pub samples: usize,
}

pub fn run_trajectory(b: &TrajectoryBench) -> anyhow::Result<()> {
    let mut table = Table::new();
    table.load_preset(comfy_table::presets::UTF8_BORDERS_ONLY);
    table.set_header(vec![
        "seed",
        "iterations",
        "final mm",
        "converged",
        "ms per iteration",
    ]);
    let (mut total_ms, mut total_it) = (0.0, 0usize);
    for seed in 0..b.seeds {
        let mut sim = PositioningSim::new(
            Arm::iiwa14(),
            [500.0, 500.0, 500.0],
            vec![0.0; 7],
            SimSettings::default(),
        );
        let p = LearnParams {
            seed,
            samples: b.samples,
            ..Default::default()
        };
        let t = Instant::now();
        let out = learn_positioning(&mut sim, &p, &mut |_| true).map_err(anyhow::Error::msg)?;
        let ms = t.elapsed().as_secs_f64() * 1e3;
        total_ms += ms;
        total_it += out.iterations.len();
        table.add_row(vec![
            seed.to_string(),
            out.iterations.len().to_string(),
            format!("{:.4}", out.final_distance_mm),
            out.converged.to_string(),
            format!("{:.3}", ms / out.iterations.len().max(1) as f64),
        ]);
    }
    println!(
        "iiwa14 positioning, start q = 0, target [500, 500, 500] mm, N = {}, T = 1, second-order update",
        b.samples
    );
    println!("{table}");
    println!(
        "mean {:.3} ms per iteration ({} rollouts each)",
        total_ms / total_it.max(1) as f64,
        b.samples + 1
    );
    Ok(())
}
