//! Model-free trajectory learning (thesis chapter 7): a time-varying linear-Gaussian
//! controller (eq. 7.7) improved from sampled rollouts of a black-box [`Backend`]. Pure: the
//! backend is passed in.
//!
//! One iteration:
//!
//! 1. N rollouts of T commands `u_t ~ N(K_t s_t + k_t, Sigma_t)`; after each command the
//!    sensor reading d gives the cost `l(d) = d^2 + v ln(d^2 + alpha)` (eq. 7.35).
//! 2. The local model ([`fit`]): linear dynamics `s_{t+1} ~ F_t [s_t; u_t] + f_t` and the
//!    cost of each state `s_{t+1}`, either regressed as a quadratic on the measured state
//!    (the thesis's method, figure 7.2d) or, for the baseline of section 7.3.4, taken from
//!    the distance appended to the state (figure 7.2c).
//! 3. The update ([`lqr`]): second order under `KL(new || old) <= epsilon` (eq. 7.29 to
//!    7.34) with the dual search on eta, or first order (eq. 7.19 to 7.28) with a
//!    super-SAB-like adaptation of the exploration variances.
//! 4. Each Sigma_t's eigenvalues are clipped to `[1e-6, sigma_ini^2]`; one extra rollout of
//!    the mean controller measures the distance reached.
//! 5. When the mean sample cost gets worse than the last accepted batch, the previous
//!    controller is restored and the step shrunk (epsilon / 10, or the first-order
//!    variances halved). The thesis keeps the worse controller; the prototype measurements
//!    in the issue showed that restoring converges where keeping does not.
//!
//! Why the cost of `s_{t+1}` and not of `(s_t, u_t)`: the sensor is read at the state the
//! command leads to, so the cost is a function of that state alone; a quadratic in
//! `(s_t, u_t)` would have `(2n + 1)(2n + 2) / 2` coefficients (120 for 7 joints) to fit from
//! N = 40 samples, a quadratic in `s_{t+1}` has 36, and the dynamics (15 coefficients per
//! output) carry it back to `(s_t, u_t)`. With joint-position control, `s_{t+1}` is the
//! command, so this is the "regress the cost on u only" for T = 1.
//!
//! Units, as in the thesis: degrees and millimetres. `alpha = 1e-7` mm^2 makes the log term
//! resolve about 0.1 mm; in metres it would have to be 1e-13.

pub mod fit;
pub mod lqr;
pub mod sweep;

use nalgebra::{DMatrix, DVector};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::robot::{Backend, BackendError};
use fit::Quadratic;
use lqr::{Controller, Gain, Model};

/// How the cost's quadratic model is obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum CostModel {
    /// Quadratic regression of the measured cost on the state (section 7.2.2.2).
    #[default]
    QuadraticRegression,
    /// The distance appended to the state, the cost differentiated analytically through
    /// the linearised dynamics of the distance (section 7.3.4, figure 7.2c).
    StateAugmented,
}

/// How the controller is improved.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Update {
    /// Gradient step of eq. 7.20 bounded by the exploration standard deviations, which grow
    /// by 1.2 while a gradient component keeps its sign and halve when it flips.
    FirstOrder,
    /// Eq. 7.29, 7.30 under the KL bound (7.31).
    #[default]
    SecondOrder,
}

/// Hyperparameters (thesis names; units: degrees and millimetres).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LearnParams {
    /// Rollouts per iteration (N).
    pub samples: usize,
    pub max_iterations: usize,
    /// Time steps (T).
    pub horizon: usize,
    /// Initial exploration standard deviation of every joint, degrees.
    pub sigma_ini: f64,
    /// Weight of the log term of the cost (eq. 7.35).
    pub v: f64,
    /// Offset of the log term, mm^2: 1e-7 resolves about 0.1 mm.
    pub alpha: f64,
    /// Initial KL bound per time step (nats); the bound of the trajectory is T times this.
    pub epsilon_ini: f64,
    /// Stop once the mean controller's last reading is this small, mm.
    pub tolerance_mm: f64,
    /// Relative ridge of the cost regression.
    pub ridge: f64,
    pub cost_model: CostModel,
    pub update: Update,
    /// Earlier batches also used by the regressions (0: only the current batch).
    pub reuse_batches: usize,
    /// One quadratic cost model of the reached state for every time step, fitted on the
    /// states of all steps (T x N samples); false: one model per step from its N samples,
    /// as in section 7.2.2.2. The sensor maps a state to the same reading at every step,
    /// so one function serves them all, and with T x N samples its 36 coefficients (7
    /// joints) are far better determined: T = 3 reaches 0.1 mm on 200 of 200 seeds instead
    /// of 165 (README, trajectory learning). Only the quadratic regression has it: the
    /// state-augmented baseline expands l(d) around each step's own distance.
    #[serde(default = "pooled_by_default")]
    pub pooled_cost: bool,
    pub seed: u64,
}

fn pooled_by_default() -> bool {
    true
}

impl LearnParams {
    /// Peak memory and arithmetic of learning on an arm of `joints` joints: the batches
    /// alive at once (the current one, the accepted one, the reused ones) and the design
    /// matrices of the regressions over them.
    pub fn cost(&self, joints: usize) -> crate::work::Cost {
        use crate::work::Cost;
        let ns = joints as f64 + 1.0;
        let (n, t) = (self.samples as f64, self.horizon as f64);
        let batches = self.reuse_batches as f64 + 2.0;
        // Each vector of a rollout: its values and an allocation of about 64 bytes.
        let per_rollout = (2.0 * t + 1.0) * (ns * 8.0 + 64.0) + t * 8.0;
        let rollouts = Cost::values(n * batches, 1).times(per_rollout);
        let rows = n * (self.reuse_batches as f64 + 1.0) * if self.pooled_cost { t } else { 1.0 };
        let features = (ns + 1.0) * (ns + 2.0) / 2.0;
        let regression = Cost::values(2.0 * rows * features, 8)
            .plus(Cost::flops(rows * features * features * t));
        // The least work: one iteration's rollouts and regressions; the report of every
        // iteration is kept.
        rollouts
            .plus(regression)
            .plus(Cost::flops(n * t * ns * ns * 4.0))
            .plus(Cost::values(self.max_iterations as f64 * 128.0, 1))
    }
}

impl Default for LearnParams {
    fn default() -> Self {
        LearnParams {
            samples: 40,
            max_iterations: 16,
            horizon: 1,
            sigma_ini: 1.0,
            v: 0.1,
            alpha: 1e-7,
            epsilon_ini: 1e3,
            tolerance_mm: 0.1,
            ridge: 1e-5,
            cost_model: CostModel::QuadraticRegression,
            update: Update::SecondOrder,
            reuse_batches: 0,
            pooled_cost: true,
            seed: 0,
        }
    }
}

/// One iteration, as persisted and streamed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IterationReport {
    pub iteration: usize,
    /// Last reading of the mean controller after the update, mm.
    pub distance_mm: f64,
    /// Mean cost of this iteration's samples (sum over the horizon).
    pub cost: f64,
    /// Lagrange multiplier of the KL bound (second order); 1 / step size (first order).
    pub eta: f64,
    pub kl: f64,
    pub epsilon: f64,
    /// Rollouts so far (samples plus the mean-controller checks).
    pub samples: usize,
    /// False when the samples were worse than the last accepted batch and the previous
    /// controller was restored.
    pub accepted: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LearnOutcome {
    pub iterations: Vec<IterationReport>,
    /// The mean controller's commands along the horizon, degrees (the last is the pose).
    pub commands_deg: Vec<Vec<f64>>,
    pub final_command_deg: Vec<f64>,
    pub final_distance_mm: f64,
    pub converged: bool,
}

/// Why learning stopped before its end.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LearnError {
    #[error("the horizon must be at least 1 and the samples at least 2")]
    Settings,
    /// The backend could not carry out a command.
    #[error(transparent)]
    Backend(#[from] BackendError),
    /// The models fitted to an iteration's samples admit no update (too few distinct
    /// samples, or a degenerate cell): the data's fault, not a bug.
    #[error("{0}")]
    Numerical(&'static str),
}

/// The cost of eq. 7.35.
pub fn cost(d_mm: f64, v: f64, alpha: f64) -> f64 {
    d_mm * d_mm + v * (d_mm * d_mm + alpha).ln()
}

/// First and second derivatives of eq. 7.35 in d.
fn cost_derivatives(d: f64, v: f64, alpha: f64) -> (f64, f64) {
    let q = d * d + alpha;
    (
        2.0 * d + 2.0 * v * d / q,
        2.0 + 2.0 * v * (alpha - d * d) / (q * q),
    )
}

/// One rollout: states `s_0..s_T`, commands `u_0..u_{T-1}`, readings after each command.
#[derive(Debug, Clone)]
struct Rollout {
    states: Vec<DVector<f64>>,
    commands: Vec<DVector<f64>>,
    readings: Vec<f64>,
}

/// What the learner knows about the task besides the backend.
struct Setting<'a> {
    p: &'a LearnParams,
    /// Reading at the start pose, the distance entry of `s_0` in the augmented state.
    start_reading: f64,
}

impl Setting<'_> {
    fn state(&self, x: &[f64], reading: f64) -> DVector<f64> {
        let mut s: Vec<f64> = x.to_vec();
        if self.p.cost_model == CostModel::StateAugmented {
            s.push(reading);
        }
        DVector::from_vec(s)
    }

    /// Runs `controller`, with exploration noise when `rng` is given.
    fn rollout(
        &self,
        backend: &mut dyn Backend,
        controller: &Controller,
        mut rng: Option<&mut rand_chacha::ChaCha8Rng>,
    ) -> Result<Rollout, LearnError> {
        let x0 = backend.reset()?;
        let mut s = self.state(&x0, self.start_reading);
        let mut out = Rollout {
            states: vec![s.clone()],
            commands: Vec::new(),
            readings: Vec::new(),
        };
        for g in controller {
            let mut u = &g.big_k * &s + &g.k;
            if let Some(rng) = rng.as_deref_mut() {
                let l = g
                    .sigma
                    .clone()
                    .cholesky()
                    .ok_or(LearnError::Numerical(
                        "a covariance is not positive definite",
                    ))?
                    .l();
                let e = DVector::from_fn(u.len(), |_, _| StandardNormal.sample(&mut *rng));
                u += l * e;
            }
            let (x, d) = backend.step(u.as_slice())?;
            s = self.state(&x, d);
            out.states.push(s.clone());
            out.commands.push(u);
            out.readings.push(d);
        }
        Ok(out)
    }

    fn total_cost(&self, r: &Rollout) -> f64 {
        r.readings
            .iter()
            .map(|&d| cost(d, self.p.v, self.p.alpha))
            .sum()
    }

    /// The local model from the rollouts (section 7.2.2.2).
    fn fit(&self, data: &[&Rollout]) -> Option<Model> {
        let horizon = self.p.horizon;
        let mut dynamics = Vec::with_capacity(horizon);
        let mut costs = Vec::with_capacity(horizon);
        let pooled = (self.p.pooled_cost
            && horizon > 1
            && self.p.cost_model == CostModel::QuadraticRegression)
            .then(|| {
                let (states, readings): (Vec<DVector<f64>>, Vec<f64>) = data
                    .iter()
                    .flat_map(|r| {
                        r.states[1..]
                            .iter()
                            .cloned()
                            .zip(r.readings.iter().copied())
                    })
                    .unzip();
                self.state_cost(&states, &readings)
            });
        for t in 0..horizon {
            let inputs: Vec<DVector<f64>> = data
                .iter()
                .map(|r| {
                    let mut v = r.states[t].as_slice().to_vec();
                    v.extend_from_slice(r.commands[t].as_slice());
                    DVector::from_vec(v)
                })
                .collect();
            let next: Vec<DVector<f64>> = data.iter().map(|r| r.states[t + 1].clone()).collect();
            dynamics.push(fit::fit_linear(&inputs, &next, 1e-8));
            match &pooled {
                Some(cost) => costs.push(cost.clone()?),
                None => {
                    let readings: Vec<f64> = data.iter().map(|r| r.readings[t]).collect();
                    costs.push(self.state_cost(&next, &readings)?);
                }
            }
        }
        let starts: Vec<DVector<f64>> = data.iter().map(|r| r.states[0].clone()).collect();
        let (s0_mean, s0_cov) = fit::mean_and_covariance(&starts);
        Some(Model {
            dynamics,
            costs,
            s0_mean,
            s0_cov,
        })
    }

    /// The quadratic model of the cost of reaching `states` (with their `readings`).
    fn state_cost(&self, states: &[DVector<f64>], readings: &[f64]) -> Option<Quadratic> {
        let p = self.p;
        match p.cost_model {
            CostModel::QuadraticRegression => {
                let costs: Vec<f64> = readings.iter().map(|&d| cost(d, p.v, p.alpha)).collect();
                fit::fit_cost(states, &costs, p.ridge)
            }
            CostModel::StateAugmented => {
                // l(d) to second order around the batch's mean distance, d being the last
                // state entry: the only cost model this baseline has.
                let dim = states[0].len();
                let at = fit::mean(states);
                let (d1, d2) = cost_derivatives(at[dim - 1], p.v, p.alpha);
                let mut q = Quadratic::zero(dim, at);
                q.g[dim - 1] = d1;
                q.h[(dim - 1, dim - 1)] = d2;
                Some(q)
            }
        }
    }
}

/// The state of the first-order update: exploration standard deviations per step and
/// joint, and the gradient signs of the last update.
struct FirstOrderState {
    std: Vec<DVector<f64>>,
    signs: Vec<DVector<f64>>,
}

/// Learns a controller that brings the sensor reading to zero.
/// `on_iteration` sees each iteration and stops the learning when it answers false.
pub fn learn(
    backend: &mut dyn Backend,
    p: &LearnParams,
    on_iteration: &mut dyn FnMut(&IterationReport) -> bool,
) -> Result<LearnOutcome, LearnError> {
    if p.horizon == 0 || p.samples < 2 {
        return Err(LearnError::Settings);
    }
    let x0 = backend.reset()?;
    let m = x0.len();
    let start_reading = backend.step(&x0)?.1;
    let setting = Setting { p, start_reading };
    let ns = setting.state(&x0, 0.0).len();
    let variance = p.sigma_ini * p.sigma_ini;
    // Initial mean command: stay where you are (the thesis's "no move").
    let mut controller: Controller = (0..p.horizon)
        .map(|_| Gain {
            big_k: DMatrix::zeros(m, ns),
            k: DVector::from_vec(x0.clone()),
            sigma: DMatrix::identity(m, m) * variance,
        })
        .collect();
    let mut first_order = FirstOrderState {
        std: vec![DVector::from_element(m, p.sigma_ini); p.horizon],
        signs: vec![DVector::zeros(m); p.horizon],
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(p.seed);
    let epsilon_max = p.epsilon_ini * p.horizon as f64;
    let mut epsilon = epsilon_max;
    // The last accepted controller with its mean cost and batch; earlier batches for reuse.
    let mut accepted_base: Option<(Controller, f64, Vec<Rollout>)> = None;
    // Only the batches the regressions reuse are kept: all of them grew without bound
    // (1.3 GB after 14 s at 2,000 samples and horizon 10).
    let mut history: std::collections::VecDeque<Vec<Rollout>> =
        std::collections::VecDeque::with_capacity(p.reuse_batches + 1);
    let mut iterations = Vec::new();
    let mut rollouts = 1;
    let mut distance = start_reading;
    let mut mean_commands: Vec<Vec<f64>> = vec![x0.clone(); p.horizon];
    let mut pending: Option<(f64, f64)> = None;
    for iteration in 0..p.max_iterations {
        let batch: Vec<Rollout> = (0..p.samples)
            .map(|_| setting.rollout(backend, &controller, Some(&mut rng)))
            .collect::<Result<_, _>>()?;
        rollouts += batch.len();
        let mean_cost =
            batch.iter().map(|r| setting.total_cost(r)).sum::<f64>() / batch.len() as f64;
        let accepted = !matches!(&accepted_base, Some((_, c, _)) if mean_cost > *c);
        if accepted {
            if let Some((predicted, base_cost)) = pending.take() {
                epsilon = adapted_epsilon(epsilon, predicted, base_cost - mean_cost, epsilon_max);
            }
            accepted_base = Some((controller.clone(), mean_cost, batch.clone()));
        } else {
            // Back to the last accepted controller, with a smaller step. For the first-order
            // update its bar becomes this batch's cost: the bar is a noisy estimate, and its
            // small steps stalled behind one lucky batch. (The second-order update converges
            // more often with the strict bar: 50/46 of 50 seeds at T = 1, 45/38 at T = 3.)
            if let (Some(base), Update::FirstOrder) = (accepted_base.as_mut(), p.update) {
                base.1 = mean_cost;
            }
            epsilon *= 0.1;
            for s in first_order.std.iter_mut() {
                *s *= 0.5;
            }
        }
        let (base, _, base_batch) = accepted_base.as_ref().expect("set above");
        let mut data: Vec<&Rollout> = base_batch.iter().collect();
        for earlier in history.iter().rev().take(p.reuse_batches) {
            data.extend(earlier.iter());
        }
        let model = setting
            .fit(&data)
            .ok_or(LearnError::Numerical("the cost regression is singular"))?;
        let (next, eta, kl) = match p.update {
            Update::SecondOrder => {
                let (c, eta, kl) = lqr::second_order_update(&model, base, epsilon).ok_or(
                    LearnError::Numerical("no multiplier makes the update positive definite"),
                )?;
                let clipped = c
                    .into_iter()
                    .map(|g| Gain {
                        sigma: lqr::clip_eigenvalues(&g.sigma, 1e-6, variance),
                        ..g
                    })
                    .collect();
                (clipped, eta, kl)
            }
            Update::FirstOrder => {
                let nominal: Vec<DVector<f64>> = (0..p.horizon)
                    .map(|t| fit::mean(base_batch.iter().map(|r| &r.states[t])))
                    .collect();
                let (c, step) = first_order_update(&model, base, &nominal, &mut first_order);
                let kl = lqr::trajectory_kl(&model, &c, base).unwrap_or(f64::NAN);
                (c, 1.0 / step.max(1e-300), kl)
            }
        };
        // The improvement the model predicts, checked against the next batch.
        let base_cost = accepted_base.as_ref().map_or(0.0, |b| b.1);
        let predicted = lqr::expected_cost(&model, base) - lqr::expected_cost(&model, &next);
        pending = Some((predicted, base_cost));
        if p.reuse_batches > 0 {
            if history.len() == p.reuse_batches {
                history.pop_front();
            }
            history.push_back(batch);
        }
        controller = next;
        let mean_run = setting.rollout(backend, &controller, None)?;
        rollouts += 1;
        distance = *mean_run.readings.last().expect("horizon >= 1");
        mean_commands = mean_run
            .commands
            .iter()
            .map(|u| u.as_slice().to_vec())
            .collect();
        let report = IterationReport {
            iteration,
            distance_mm: distance,
            cost: mean_cost,
            eta,
            kl: if kl.is_finite() { kl } else { 0.0 },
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
        final_command_deg: mean_commands.last().cloned().unwrap_or_default(),
        commands_deg: mean_commands,
        final_distance_mm: distance,
        converged: distance <= p.tolerance_mm,
    })
}

/// After an accepted step, the KL bound follows how well the model predicted the
/// improvement (the step adjustment of Levine and Abbeel 2014, as in GPS): scaled by
/// `predicted / (2 (predicted - actual))`, within [0.1, 5] and at most its initial value.
/// The thesis only ever decreases epsilon; near the target, where the log term of the cost
/// makes the quadratic model poor, shrinking it on a bad prediction (before the samples
/// get worse) is what let T = 3 converge (README, trajectory learning).
fn adapted_epsilon(epsilon: f64, predicted: f64, actual: f64, max: f64) -> f64 {
    if !(predicted.is_finite() && actual.is_finite()) || predicted <= 0.0 {
        return epsilon;
    }
    let mult = predicted / (2.0 * (predicted - actual).max(1e-4 * predicted));
    (epsilon * mult.clamp(0.1, 5.0)).min(max)
}

/// Eq. 7.25 to 7.28: `K += P`, `k += p - P s_bar`. The thesis's first-order method is "similar
/// to super-SAB": each command's step follows its own adaptive size, which grows by 1.2
/// while its gradient component keeps its sign and halves when the sign flips, and the
/// exploration standard deviation is that size. So here `p_j = -std_j sign(grad_j)` (an
/// Rprop step: the plain `-eps grad` of eq. 7.20 crawled, the joints' lever arms differing
/// by orders of magnitude), and `P = -eps Q_us` with the eps that keeps `|eps grad_j| <=
/// std_j`. Returns the controller and the smallest eps.
fn first_order_update(
    model: &Model,
    base: &Controller,
    nominal: &[DVector<f64>],
    state: &mut FirstOrderState,
) -> (Controller, f64) {
    let grads = lqr::first_order_gradients(model, base, nominal);
    let mut next = base.clone();
    let mut smallest = f64::INFINITY;
    for (t, (grad, q_us)) in grads.iter().enumerate() {
        let signs = grad.map(f64::signum);
        for j in 0..grad.len() {
            let same = signs[j] * state.signs[t][j] > 0.0;
            let factor = if same { 1.2 } else { 0.5 };
            state.std[t][j] = (state.std[t][j] * factor).clamp(1e-3, 45.0);
        }
        state.signs[t] = signs.clone();
        let eps = (0..grad.len())
            .filter(|&j| grad[j] != 0.0)
            .map(|j| state.std[t][j] / grad[j].abs())
            .fold(f64::INFINITY, f64::min);
        let eps = if eps.is_finite() { eps } else { 0.0 };
        smallest = smallest.min(eps);
        let big_p = q_us * (-eps);
        let small_p = -signs.component_mul(&state.std[t]);
        let g = &mut next[t];
        g.k += small_p - &big_p * &nominal[t];
        g.big_k += big_p;
        g.sigma = DMatrix::from_diagonal(&state.std[t].map(|s| s * s));
    }
    (next, smallest)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cost_derivatives_match_finite_differences() {
        let (v, alpha) = (0.1, 1e-3);
        for d in [0.01, 0.3, 5.0] {
            let h = 1e-6 * d;
            let (d1, d2) = cost_derivatives(d, v, alpha);
            let fd1 = (cost(d + h, v, alpha) - cost(d - h, v, alpha)) / (2.0 * h);
            let (a, b) = (
                cost_derivatives(d + h, v, alpha).0,
                cost_derivatives(d - h, v, alpha).0,
            );
            assert!(
                (d1 - fd1).abs() < 1e-5 * d1.abs().max(1.0),
                "{d}: {d1} vs {fd1}"
            );
            assert!((d2 - (a - b) / (2.0 * h)).abs() < 1e-4 * d2.abs().max(1.0));
        }
    }
}
