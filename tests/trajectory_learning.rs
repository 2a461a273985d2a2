//! The trajectory issue's acceptance runs on the simulated arms (thesis chapter 7): real
//! learning from the black-box simulators, outcomes counted over seeds.

use ursa::robot::{Arm, Backend, LaserPointerSim, LaserSetup, PositioningSim, SimSettings};
use ursa::trajopt::{CostModel, LearnOutcome, LearnParams, Update, learn};

fn positioning(arm: Arm, target: [f64; 3], p: LearnParams) -> LearnOutcome {
    let start = vec![0.0; arm.joints()];
    let mut sim = PositioningSim::new(arm, target, start, SimSettings::default());
    learn(&mut sim, &p, &mut |_| true).expect("learning runs")
}

/// Seeds 0..n of the iiwa acceptance setting (start q = 0, 1072 mm from [500, 500, 500]).
fn iiwa_converged(n: u64, p: LearnParams) -> (usize, Vec<usize>) {
    let mut iterations = Vec::new();
    for seed in 0..n {
        let out = positioning(
            Arm::iiwa14(),
            [500.0, 500.0, 500.0],
            LearnParams { seed, ..p },
        );
        eprintln!(
            "T={} N={} {:?}/{:?} reuse {} seed {seed}: {:.4} mm after {} iterations",
            p.horizon,
            p.samples,
            p.cost_model,
            p.update,
            p.reuse_batches,
            out.final_distance_mm,
            out.iterations.len()
        );
        if out.converged {
            iterations.push(out.iterations.len());
        }
    }
    (iterations.len(), iterations)
}

#[test]
fn iiwa_reaches_a_tenth_of_a_millimetre_with_horizons_one_and_three() {
    // N = 40, second order, sigma_ini 1, v 0.1, alpha 1e-7, at most 16 iterations.
    let (t1, _) = iiwa_converged(10, LearnParams::default());
    assert!(t1 >= 9, "T = 1: {t1}/10 seeds reached 0.1 mm");
    // The "8 of 10" for T = 3 on seeds 0..9 (10/10 with the cost pooled over the
    // time steps; 6/10 with one cost model per step), and T = 5 held to the same bar.
    for horizon in [3, 5] {
        let (n, _) = iiwa_converged(
            10,
            LearnParams {
                horizon,
                ..Default::default()
            },
        );
        assert!(n >= 8, "T = {horizon}: {n}/10 seeds reached 0.1 mm");
    }
}

#[test]
fn ur10_and_irb140_reach_their_targets() {
    for (arm, target) in [
        (Arm::ur10(), [-800.0, -300.0, 300.0]),
        (Arm::irb140(), [400.0, 100.0, 300.0]),
    ] {
        let name = arm.name;
        let reached = (0..5)
            .filter(|&seed| {
                positioning(
                    arm.clone(),
                    target,
                    LearnParams {
                        seed,
                        ..Default::default()
                    },
                )
                .converged
            })
            .count();
        assert!(reached >= 4, "{name}: {reached}/5");
    }
}

#[test]
fn quadratic_regression_beats_the_state_augmented_baseline() {
    let p = LearnParams {
        max_iterations: 24,
        ..Default::default()
    };
    let (quadratic, _) = iiwa_converged(5, p);
    let (augmented, _) = iiwa_converged(
        5,
        LearnParams {
            cost_model: CostModel::StateAugmented,
            ..p
        },
    );
    assert!(
        quadratic == 5 && augmented < quadratic,
        "{quadratic} vs {augmented}"
    );
    // The baseline does learn: it gets far closer than the 1072 mm start.
    let out = positioning(
        Arm::iiwa14(),
        [500.0, 500.0, 500.0],
        LearnParams {
            cost_model: CostModel::StateAugmented,
            ..p
        },
    );
    assert!(out.final_distance_mm < 50.0, "{}", out.final_distance_mm);
}

#[test]
fn reusing_earlier_batches_rescues_twenty_samples() {
    let p = LearnParams {
        samples: 20,
        max_iterations: 30,
        ..Default::default()
    };
    let (alone, _) = iiwa_converged(5, p);
    let (reused, _) = iiwa_converged(
        5,
        LearnParams {
            reuse_batches: 2,
            ..p
        },
    );
    assert!(reused >= 4 && reused > alone, "reuse {reused} vs {alone}");
}

#[test]
fn the_first_order_update_makes_progress() {
    let out = positioning(
        Arm::irb140(),
        [400.0, 100.0, 300.0],
        LearnParams {
            update: Update::FirstOrder,
            max_iterations: 30,
            ..Default::default()
        },
    );
    let first = out.iterations[0].distance_mm;
    eprintln!("first order: {first:.1} -> {:.3} mm", out.final_distance_mm);
    assert!(out.final_distance_mm < 0.5 * first);
}

#[test]
fn the_laser_pointer_reaches_its_target_within_a_pixel() {
    let arm = Arm::iiwa14();
    let start = vec![0.0; 7];
    let mut reached = 0;
    for seed in 0..5 {
        let setup = LaserSetup::draw(&arm, &start, seed, [300.0, -200.0], 2.0).unwrap();
        let mut sim =
            LaserPointerSim::new(arm.clone(), setup, start.clone(), SimSettings::default());
        let start_reading = {
            let x0 = sim.reset().unwrap();
            sim.step(&x0).unwrap().1
        };
        let p = LearnParams {
            seed,
            tolerance_mm: 2.0,
            max_iterations: 30,
            ..Default::default()
        };
        let out = learn(&mut sim, &p, &mut |_| true).unwrap();
        eprintln!(
            "laser set-up {seed}: {start_reading} -> {} mm after {} iterations",
            out.final_distance_mm,
            out.iterations.len()
        );
        reached += out.converged as usize;
    }
    assert!(reached >= 4, "{reached}/5 set-ups within one pixel");
}
