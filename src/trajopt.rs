//! Model-free trajectory learning (thesis chapter 7): a linear-Gaussian controller improved
//! from sampled rollouts of a black-box [`Backend`], with the second-order update under a KL
//! constraint (eq. 7.29 to 7.34, appendix F). Pure: the backend is passed in.
//!
//! What is built: horizon T = 1 (the positioning default), where the controller is a Gaussian
//! over the command, `u ~ N(k, Sigma)`. Per iteration:
//!
//! 1. N rollouts `u_i = k + L e_i` (`Sigma = L L^T`), cost `l(d) = d^2 + v ln(d^2 + alpha)`
//!    (eq. 7.35) of the sensor reading d (mm).
//! 2. Quadratic regression of the cost (section 7.2.2.2) on the command only (with position
//!    control the state after the step is the command), in whitened coordinates
//!    `z = L^-1 (u - k)`, on the standardised cost, with a ridge relative to the features'
//!    scale (1e-3): with N = 40 and 7 joints the full quadratic has 36 coefficients, and an
//!    absolute ridge would stop working once the samples' spread shrinks.
//! 3. The update minimising the expected cost subject to `KL(new || old) <= epsilon`: with
//!    the Lagrange multiplier eta the new Gaussian is `Sigma' = (C/eta + Sigma^-1)^-1`,
//!    `k' = k - Sigma' g / eta` (GPS's `traj_opt_lqr_python` in one step). In the eigenbasis
//!    of the whitened Hessian the KL is a closed-form, decreasing function of eta, so the
//!    dual search is a bisection, and "raise eta until Quu is positive definite" is the lower
//!    end of its bracket, `eta > -lambda_min`.
//! 4. Sigma's eigenvalues are clipped to `[1e-6, sigma_ini^2]`; one extra rollout of the mean
//!    command measures the distance reached.
//! 5. When the mean sample cost gets worse, the previous controller is restored and epsilon
//!    divided by 10 (the thesis keeps the worse controller; the prototype measurements in the
//!    issue showed that restoring converges where keeping does not).
//!
//! Not built yet: T > 1 (time-varying gains from regressed dynamics), the first-order update,
//! the state-augmented baseline, reuse of earlier batches.

use nalgebra::{DMatrix, DVector, SymmetricEigen};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::robot::Backend;

/// Hyperparameters (thesis names; units: degrees and millimetres).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LearnParams {
    /// Rollouts per iteration (N).
    pub samples: usize,
    pub max_iterations: usize,
    /// Initial exploration standard deviation of every joint, degrees.
    pub sigma_ini: f64,
    /// Weight of the log term of the cost (eq. 7.35).
    pub v: f64,
    /// Offset of the log term, mm^2: 1e-7 resolves about 0.1 mm.
    pub alpha: f64,
    /// Initial KL bound (nats).
    pub epsilon_ini: f64,
    /// Stop once the mean command is this close, mm.
    pub tolerance_mm: f64,
    /// Relative ridge of the cost regression.
    pub ridge: f64,
    pub seed: u64,
}

impl Default for LearnParams {
    fn default() -> Self {
        LearnParams {
            samples: 40,
            max_iterations: 16,
            sigma_ini: 1.0,
            v: 0.1,
            alpha: 1e-7,
            epsilon_ini: 1e3,
            tolerance_mm: 0.1,
            ridge: 1e-3,
            seed: 0,
        }
    }
}

/// One iteration, as persisted and streamed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IterationReport {
    pub iteration: usize,
    /// Distance reached by the mean command after the update, mm.
    pub distance_mm: f64,
    /// Mean cost of this iteration's samples.
    pub cost: f64,
    pub eta: f64,
    pub kl: f64,
    pub epsilon: f64,
    /// Rollouts so far (samples plus the mean-command checks).
    pub samples: usize,
    /// False when the samples were worse than the previous iteration's and the previous
    /// controller was restored.
    pub accepted: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LearnOutcome {
    pub iterations: Vec<IterationReport>,
    pub final_command_deg: Vec<f64>,
    pub final_distance_mm: f64,
    pub converged: bool,
}

/// The cost of eq. 7.35.
pub fn cost(d_mm: f64, v: f64, alpha: f64) -> f64 {
    d_mm * d_mm + v * (d_mm * d_mm + alpha).ln()
}

/// A Gaussian over the command.
#[derive(Debug, Clone, PartialEq)]
struct Controller {
    k: DVector<f64>,
    sigma: DMatrix<f64>,
}

/// The whitened quadratic model `c ~ c0 + g^T z + z^T H z / 2` of the cost.
struct Quadratic {
    g: DVector<f64>,
    h: DMatrix<f64>,
}

/// Ridge regression of `costs` on a full quadratic in the rows of `z` (n x dim).
fn fit_quadratic(z: &DMatrix<f64>, costs: &[f64], ridge: f64) -> Option<Quadratic> {
    let (n, dim) = z.shape();
    let mean = costs.iter().sum::<f64>() / n as f64;
    let std = (costs.iter().map(|c| (c - mean).powi(2)).sum::<f64>() / n as f64).sqrt();
    let scale = if std > 0.0 { std } else { 1.0 };
    let pairs: Vec<(usize, usize)> = (0..dim)
        .flat_map(|j| (j..dim).map(move |l| (j, l)))
        .collect();
    let p = 1 + dim + pairs.len();
    let phi = DMatrix::from_fn(n, p, |i, c| match c {
        0 => 1.0,
        c if c <= dim => z[(i, c - 1)],
        c => {
            let (j, l) = pairs[c - 1 - dim];
            z[(i, j)] * z[(i, l)]
        }
    });
    let y = DVector::from_iterator(n, costs.iter().map(|c| (c - mean) / scale));
    let mut gram = phi.transpose() * &phi;
    let lambda = ridge * gram.trace() / p as f64;
    for c in 1..p {
        gram[(c, c)] += lambda;
    }
    let beta = gram.cholesky()?.solve(&(phi.transpose() * y));
    let g = DVector::from_fn(dim, |j, _| beta[1 + j] * scale);
    let mut h = DMatrix::zeros(dim, dim);
    for (i, &(j, l)) in pairs.iter().enumerate() {
        let b = beta[1 + dim + i] * scale;
        if j == l {
            h[(j, j)] = 2.0 * b;
        } else {
            h[(j, l)] = b;
            h[(l, j)] = b;
        }
    }
    Some(Quadratic { g, h })
}

/// KL(new || old) in the whitened eigenbasis for multiplier `eta` (old = N(0, I)).
fn kl_at(eta: f64, lambda: &DVector<f64>, g: &DVector<f64>) -> f64 {
    lambda
        .iter()
        .zip(g.iter())
        .map(|(&l, &gi)| {
            let r = 1.0 + l / eta; // eigenvalue of the new precision
            0.5 * (1.0 / r - 1.0 + r.ln()) + 0.5 * (gi / (l + eta)).powi(2)
        })
        .sum()
}

/// The eta whose update has KL closest to `epsilon` from below (bisection on log eta).
fn dual_search(lambda: &DVector<f64>, g: &DVector<f64>, epsilon: f64) -> f64 {
    let lambda_min = lambda.iter().copied().fold(f64::INFINITY, f64::min);
    // Below this eta the new precision is not positive definite.
    let floor = if lambda_min < 0.0 {
        -lambda_min * (1.0 + 1e-9) + 1e-12
    } else {
        1e-12
    };
    let (mut lo, mut hi) = (floor.ln(), (floor.max(1.0) * 1e20).ln());
    if kl_at(lo.exp(), lambda, g) <= epsilon {
        return lo.exp();
    }
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if kl_at(mid.exp(), lambda, g) > epsilon {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    hi.exp()
}

/// The KL-constrained second-order update of `c` from whitened samples; returns the new
/// controller, eta and the KL.
fn second_order_update(
    c: &Controller,
    z: &DMatrix<f64>,
    costs: &[f64],
    epsilon: f64,
    p: &LearnParams,
) -> Option<(Controller, f64, f64)> {
    let q = fit_quadratic(z, costs, p.ridge)?;
    let eig = SymmetricEigen::new(q.h.clone());
    let g_eig = eig.eigenvectors.transpose() * &q.g;
    let eta = dual_search(&eig.eigenvalues, &g_eig, epsilon);
    let kl = kl_at(eta, &eig.eigenvalues, &g_eig);
    // New mean and covariance in whitened coordinates, then back through L.
    let dim = q.g.len();
    let shift = DVector::from_fn(dim, |j, _| -g_eig[j] / (eig.eigenvalues[j] + eta));
    let cov = DVector::from_fn(dim, |j, _| 1.0 / (1.0 + eig.eigenvalues[j] / eta));
    let v = &eig.eigenvectors;
    let dz = v * shift;
    let sigma_z = v * DMatrix::from_diagonal(&cov) * v.transpose();
    let l = c.sigma.clone().cholesky()?.l();
    let k = &c.k + &l * dz;
    let sigma = &l * sigma_z * l.transpose();
    Some((
        Controller {
            k,
            sigma: clip_eigenvalues(sigma, 1e-6, p.sigma_ini * p.sigma_ini),
        },
        eta,
        kl,
    ))
}

fn clip_eigenvalues(m: DMatrix<f64>, lo: f64, hi: f64) -> DMatrix<f64> {
    let sym = (&m + m.transpose()) * 0.5;
    let e = SymmetricEigen::new(sym);
    let d = e.eigenvalues.map(|x| x.clamp(lo, hi));
    &e.eigenvectors * DMatrix::from_diagonal(&d) * e.eigenvectors.transpose()
}

/// Samples `n` commands from `c`: the commands and their whitened coordinates.
fn sample(
    c: &Controller,
    n: usize,
    rng: &mut rand_chacha::ChaCha8Rng,
) -> Option<(Vec<Vec<f64>>, DMatrix<f64>)> {
    let dim = c.k.len();
    let l = c.sigma.clone().cholesky()?.l();
    let z = DMatrix::from_fn(n, dim, |_, _| StandardNormal.sample(rng));
    let commands = (0..n)
        .map(|i| {
            let u = &c.k + &l * z.row(i).transpose();
            u.iter().copied().collect()
        })
        .collect();
    Some((commands, z))
}

/// Learns a command that brings the sensor reading to zero (positioning, T = 1).
/// `on_iteration` sees each iteration and stops the learning when it answers false.
pub fn learn_positioning(
    backend: &mut dyn Backend,
    p: &LearnParams,
    on_iteration: &mut dyn FnMut(&IterationReport) -> bool,
) -> Result<LearnOutcome, String> {
    let x0 = backend.reset();
    let dim = x0.len();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(p.seed);
    let mut controller = Controller {
        k: DVector::from_vec(x0.clone()),
        sigma: DMatrix::identity(dim, dim) * (p.sigma_ini * p.sigma_ini),
    };
    let rollout = |backend: &mut dyn Backend, u: &[f64]| {
        backend.reset();
        backend.step(u).1
    };
    let mut epsilon = p.epsilon_ini;
    let mut previous: Option<(Controller, f64, DMatrix<f64>, Vec<f64>)> = None;
    let mut iterations = Vec::new();
    let mut rollouts = 0;
    let mut distance = rollout(backend, &x0);
    for iteration in 0..p.max_iterations {
        let (commands, z) = sample(&controller, p.samples, &mut rng)
            .ok_or("covariance is not positive definite")?;
        let costs: Vec<f64> = commands
            .iter()
            .map(|u| cost(rollout(backend, u), p.v, p.alpha))
            .collect();
        rollouts += commands.len();
        let mean_cost = costs.iter().sum::<f64>() / costs.len() as f64;
        // Worse than the last batch: back to the last controller and its batch, smaller step.
        let (base, base_z, base_costs, accepted) = match &previous {
            Some((prev, prev_cost, prev_z, prev_costs)) if mean_cost > *prev_cost => {
                epsilon *= 0.1;
                (prev.clone(), prev_z.clone(), prev_costs.clone(), false)
            }
            _ => {
                previous = Some((controller.clone(), mean_cost, z.clone(), costs.clone()));
                (controller.clone(), z, costs, true)
            }
        };
        let (next, eta, kl) = second_order_update(&base, &base_z, &base_costs, epsilon, p)
            .ok_or("the cost regression is singular")?;
        controller = next;
        let command: Vec<f64> = controller.k.iter().copied().collect();
        distance = rollout(backend, &command);
        rollouts += 1;
        let report = IterationReport {
            iteration,
            distance_mm: distance,
            cost: mean_cost,
            eta,
            kl,
            epsilon,
            samples: rollouts,
            accepted,
        };
        let keep_going = on_iteration(&report);
        iterations.push(report);
        if distance <= p.tolerance_mm || !keep_going {
            break;
        }
    }
    Ok(LearnOutcome {
        iterations,
        final_command_deg: controller.k.iter().copied().collect(),
        final_distance_mm: distance,
        converged: distance <= p.tolerance_mm,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_kl_falls_with_eta_and_the_search_meets_the_bound() {
        let lambda = DVector::from_vec(vec![-0.5, 2.0, 10.0]);
        let g = DVector::from_vec(vec![1.0, -3.0, 0.5]);
        let eta = dual_search(&lambda, &g, 0.1);
        assert!(eta > 0.5, "above -lambda_min: {eta}");
        assert!((kl_at(eta, &lambda, &g) - 0.1).abs() < 1e-6);
        assert!(kl_at(eta * 2.0, &lambda, &g) < kl_at(eta, &lambda, &g));
    }

    #[test]
    fn the_regression_recovers_a_quadratic() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let z = DMatrix::from_fn(60, 3, |_, _| StandardNormal.sample(&mut rng));
        let costs: Vec<f64> = (0..60)
            .map(|i| {
                let (a, b, c) = (z[(i, 0)], z[(i, 1)], z[(i, 2)]);
                3.0 + a - 2.0 * b + 0.5 * (2.0 * a * a + 4.0 * b * b + c * c) + a * c
            })
            .collect();
        let q = fit_quadratic(&z, &costs, 1e-9).unwrap();
        assert!(
            (q.g[0] - 1.0).abs() < 1e-5 && (q.g[1] + 2.0).abs() < 1e-5,
            "{}",
            q.g
        );
        assert!((q.h[(0, 0)] - 2.0).abs() < 1e-5 && (q.h[(1, 1)] - 4.0).abs() < 1e-5);
        assert!((q.h[(0, 2)] - 1.0).abs() < 1e-5 && (q.h[(2, 0)] - 1.0).abs() < 1e-5);
    }
}

#[cfg(test)]
mod acceptance {
    use super::*;
    use crate::robot::{Arm, PositioningSim, SimSettings};

    /// The acceptance setting: iiwa, start q = 0 (singular, 1072 mm away), target
    /// [500, 500, 500] mm, N = 40, second-order update, sigma_ini = 1, v = 0.1, alpha = 1e-7,
    /// T = 1: 0.1 mm within 16 iterations for at least 9 of 10 seeds.
    #[test]
    fn iiwa_positioning_reaches_a_tenth_of_a_millimetre() {
        let mut reached = 0;
        let mut iterations = Vec::new();
        for seed in 0..10 {
            let mut sim = PositioningSim::new(
                Arm::iiwa14(),
                [500.0, 500.0, 500.0],
                vec![0.0; 7],
                SimSettings::default(),
            );
            let p = LearnParams {
                seed,
                ..Default::default()
            };
            let out = learn_positioning(&mut sim, &p, &mut |_| true).unwrap();
            if out.converged {
                reached += 1;
                iterations.push(out.iterations.len());
            }
            eprintln!(
                "seed {seed}: {:.4} mm after {} iterations",
                out.final_distance_mm,
                out.iterations.len()
            );
        }
        eprintln!("reached 0.1 mm: {reached}/10, iterations {iterations:?}");
        assert!(reached >= 9, "{reached}/10 seeds reached 0.1 mm");
    }
}

#[cfg(test)]
mod other_arms {
    use super::*;
    use crate::robot::{Arm, PositioningSim, SimSettings};

    /// UR10 and IRB 140 with reachable targets, from their zero poses, same settings.
    #[test]
    fn ur10_and_irb140_reach_their_targets() {
        for (arm, target) in [
            (Arm::ur10(), [-800.0, -300.0, 300.0]),
            (Arm::irb140(), [400.0, 100.0, 300.0]),
        ] {
            let mut reached = 0;
            for seed in 0..5 {
                let start = vec![0.0; arm.joints()];
                let mut sim =
                    PositioningSim::new(arm.clone(), target, start, SimSettings::default());
                let out = learn_positioning(
                    &mut sim,
                    &LearnParams {
                        seed,
                        ..Default::default()
                    },
                    &mut |_| true,
                )
                .unwrap();
                eprintln!(
                    "{} seed {seed}: {:.4} mm after {} iterations",
                    arm.name,
                    out.final_distance_mm,
                    out.iterations.len()
                );
                reached += out.converged as usize;
            }
            assert!(reached >= 4, "{}: {reached}/5", arm.name);
        }
    }
}
