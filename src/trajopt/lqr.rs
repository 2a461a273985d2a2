//! The controller updates of section 7.2.3 on a fitted model: the backward pass (eq. 7.15,
//! 7.16), the second-order update under the KL bound (eq. 7.29 to 7.34, appendix F) with its
//! dual search on eta, and the gradient of the first-order update (eq. 7.19 to 7.28).
//!
//! Everything is in absolute coordinates: a quadratic is `x^T M x / 2 + v^T x`. Costs sit on
//! the states `s_1 .. s_T` (the sensor is read after each command), so `model.costs[t]` is a
//! function of `s_{t+1}`.

use nalgebra::{DMatrix, DVector, SymmetricEigen};

use super::fit::{Linear, Quadratic};

/// One time step of the time-varying linear-Gaussian controller (eq. 7.7):
/// `u_t ~ N(K s_t + k, sigma)`.
#[derive(Debug, Clone, PartialEq)]
pub struct Gain {
    pub big_k: DMatrix<f64>,
    pub k: DVector<f64>,
    pub sigma: DMatrix<f64>,
}

pub type Controller = Vec<Gain>;

/// Fitted local model of one iteration.
pub struct Model {
    pub dynamics: Vec<Linear>,
    pub costs: Vec<Quadratic>,
    pub s0_mean: DVector<f64>,
    pub s0_cov: DMatrix<f64>,
}

impl Model {
    fn horizon(&self) -> usize {
        self.dynamics.len()
    }
    fn state_dim(&self) -> usize {
        self.s0_mean.len()
    }
}

/// `Q(s, u)` of eq. 7.15 in absolute form from the value function after the step.
fn q_from_value(
    dynamics: &Linear,
    vxx: &DMatrix<f64>,
    vx: &DVector<f64>,
) -> (DMatrix<f64>, DVector<f64>) {
    let f = &dynamics.f;
    let qm = f.transpose() * vxx * f;
    let qv = f.transpose() * (vxx * &dynamics.offset + vx);
    (qm, qv)
}

/// The blocks of a joint (s, u) quadratic.
struct Blocks {
    ss: DMatrix<f64>,
    su: DMatrix<f64>,
    uu: DMatrix<f64>,
    s: DVector<f64>,
    u: DVector<f64>,
}

fn split(qm: &DMatrix<f64>, qv: &DVector<f64>, ns: usize) -> Blocks {
    let m = qm.nrows() - ns;
    Blocks {
        ss: qm.view((0, 0), (ns, ns)).into_owned(),
        su: qm.view((0, ns), (ns, m)).into_owned(),
        uu: qm.view((ns, ns), (m, m)).into_owned(),
        s: qv.rows(0, ns).into_owned(),
        u: qv.rows(ns, m).into_owned(),
    }
}

fn symmetrise(m: DMatrix<f64>) -> DMatrix<f64> {
    (&m + m.transpose()) * 0.5
}

/// The cost of `s_t` divided by `eta`, added to the value function at `t`.
fn add_cost(vxx: &mut DMatrix<f64>, vx: &mut DVector<f64>, cost: &Quadratic, scale: f64) {
    *vxx += &cost.h * scale;
    *vx += cost.linear() * scale;
}

/// What the updates need of the old controller, per step: its precision, log-determinant
/// and the quadratic `-log old(u | s) = (u - K s - k)^T P (u - K s - k) / 2 + const` in
/// `(s, u)`. Computed once per update instead of at every step of the dual search.
struct OldPolicy<'a> {
    gains: &'a Controller,
    prec: Vec<DMatrix<f64>>,
    log_det: Vec<f64>,
    neg_log: Vec<(DMatrix<f64>, DVector<f64>)>,
}

impl<'a> OldPolicy<'a> {
    /// None when some covariance is not positive definite.
    fn new(gains: &'a Controller, ns: usize) -> Option<Self> {
        let (mut prec, mut log_dets, mut neg_log) = (Vec::new(), Vec::new(), Vec::new());
        for g in gains {
            let p = g.sigma.clone().cholesky()?.inverse();
            let m = g.k.len();
            let kp = g.big_k.transpose() * &p;
            let mut quad = DMatrix::zeros(ns + m, ns + m);
            quad.view_mut((0, 0), (ns, ns)).copy_from(&(&kp * &g.big_k));
            quad.view_mut((0, ns), (ns, m)).copy_from(&(-&kp));
            quad.view_mut((ns, 0), (m, ns))
                .copy_from(&(-kp.transpose()));
            quad.view_mut((ns, ns), (m, m)).copy_from(&p);
            let mut lin = DVector::zeros(ns + m);
            lin.rows_mut(0, ns).copy_from(&(&kp * &g.k));
            lin.rows_mut(ns, m).copy_from(&(-&p * &g.k));
            log_dets.push(log_det(&g.sigma)?);
            prec.push(p);
            neg_log.push((quad, lin));
        }
        Some(OldPolicy {
            gains,
            prec,
            log_det: log_dets,
            neg_log,
        })
    }
}

/// Second-order update for multiplier `eta` (eq. 7.29, 7.30 on the modified cost 7.32):
/// the controller minimising `E[cost] / eta - E[log old]`; None when some `Quu` is not
/// positive definite (eta too small).
fn second_order_pass(model: &Model, old: &OldPolicy, eta: f64) -> Option<Controller> {
    let ns = model.state_dim();
    let horizon = model.horizon();
    let mut vxx = &model.costs[horizon - 1].h / eta;
    let mut vx = model.costs[horizon - 1].linear() / eta;
    let mut new = old.gains.clone();
    for t in (0..horizon).rev() {
        let (mut qm, mut qv) = q_from_value(&model.dynamics[t], &vxx, &vx);
        let (quad, lin) = &old.neg_log[t];
        qm += quad;
        qv += lin;
        let b = split(&symmetrise(qm), &qv, ns);
        let chol = b.uu.clone().cholesky()?;
        let sigma = chol.inverse();
        let big_k = -&sigma * b.su.transpose();
        let k = -&sigma * &b.u;
        vxx = symmetrise(&b.ss + &b.su * &big_k);
        vx = &b.s + &b.su * &k;
        if t > 0 {
            add_cost(&mut vxx, &mut vx, &model.costs[t - 1], 1.0 / eta);
        }
        new[t] = Gain { big_k, k, sigma };
    }
    Some(new)
}

fn log_det(m: &DMatrix<f64>) -> Option<f64> {
    let l = m.clone().cholesky()?.l();
    Some(2.0 * l.diagonal().iter().map(|d| d.ln()).sum::<f64>())
}

/// The state distributions `N(mu_t, cov_t)`, t = 0..T, under `controller` and the model.
/// `step` sees each step's state distribution before the move.
fn propagate(
    model: &Model,
    controller: &Controller,
    mut step: impl FnMut(usize, &DVector<f64>, &DMatrix<f64>),
) -> (DVector<f64>, DMatrix<f64>) {
    let ns = model.state_dim();
    let (mut mu, mut cov) = (model.s0_mean.clone(), model.s0_cov.clone());
    for (t, (g, dynamics)) in controller.iter().zip(&model.dynamics).enumerate() {
        step(t, &mu, &cov);
        let m = g.k.len();
        // Joint (s, u) under the controller, then through the dynamics.
        let mu_u = &g.big_k * &mu + &g.k;
        let su = &cov * g.big_k.transpose();
        let uu = &g.big_k * &su + &g.sigma;
        let mut joint = DMatrix::zeros(ns + m, ns + m);
        joint.view_mut((0, 0), (ns, ns)).copy_from(&cov);
        joint.view_mut((0, ns), (ns, m)).copy_from(&su);
        joint.view_mut((ns, 0), (m, ns)).copy_from(&su.transpose());
        joint.view_mut((ns, ns), (m, m)).copy_from(&uu);
        let mut mean = DVector::zeros(ns + m);
        mean.rows_mut(0, ns).copy_from(&mu);
        mean.rows_mut(ns, m).copy_from(&mu_u);
        mu = &dynamics.f * mean + &dynamics.offset;
        cov = symmetrise(&dynamics.f * joint * dynamics.f.transpose() + &dynamics.noise);
        if t + 1 == model.horizon() {
            step(t + 1, &mu, &cov);
        }
    }
    (mu, cov)
}

/// KL(new || old) of the trajectory distributions under the model (eq. 7.33, 7.34): the
/// state distribution is propagated forward under `new` and the dynamics, and at each step
/// the expected KL between the two Gaussian policies is taken in closed form.
pub fn trajectory_kl(model: &Model, new: &Controller, old: &Controller) -> Option<f64> {
    policy_kl(model, new, &OldPolicy::new(old, model.state_dim())?)
}

fn policy_kl(model: &Model, new: &Controller, old: &OldPolicy) -> Option<f64> {
    let mut kl = 0.0;
    let mut ok = true;
    propagate(model, new, |t, mu, cov| {
        if t == model.horizon() {
            return;
        }
        let (n, o) = (&new[t], &old.gains[t]);
        let m = n.k.len() as f64;
        let Some(ld_new) = log_det(&n.sigma) else {
            ok = false;
            return;
        };
        let prec_old = &old.prec[t];
        let d = &n.big_k - &o.big_k;
        let e = &d * mu + (&n.k - &o.k);
        let step = (prec_old * &n.sigma).trace() - m + old.log_det[t] - ld_new
            + (e.transpose() * prec_old * &e)[(0, 0)]
            + (d.transpose() * prec_old * &d * cov).trace();
        kl += 0.5 * step.max(0.0);
    });
    ok.then_some(kl)
}

/// The model's expected cost of `controller` (up to the constant of the quadratics), for
/// comparing the predicted with the measured improvement.
pub fn expected_cost(model: &Model, controller: &Controller) -> f64 {
    let mut total = 0.0;
    propagate(model, controller, |t, mu, cov| {
        if t == 0 {
            return;
        }
        let q = &model.costs[t - 1];
        let r = mu - &q.at;
        total +=
            0.5 * (&q.h * cov).trace() + 0.5 * (r.transpose() * &q.h * &r)[(0, 0)] + q.g.dot(&r);
    });
    total
}

/// The dual search of section 7.2.3.4: the smallest eta (log-bisection) whose update
/// keeps the KL within `epsilon`; eta below the bracket's floor make some `Quu` indefinite,
/// which is how "raise eta until Quu is positive definite" falls out of the search.
/// Returns the controller, eta and its KL.
pub fn second_order_update(
    model: &Model,
    old: &Controller,
    epsilon: f64,
) -> Option<(Controller, f64, f64)> {
    let old = OldPolicy::new(old, model.state_dim())?;
    let attempt = |log_eta: f64| -> Option<(Controller, f64)> {
        let new = second_order_pass(model, &old, log_eta.exp())?;
        let kl = policy_kl(model, &new, &old)?;
        kl.is_finite().then_some((new, kl))
    };
    let (mut lo, mut hi) = (1e-12f64.ln(), 1e24f64.ln());
    if let Some((c, kl)) = attempt(lo).filter(|(_, kl)| *kl <= epsilon) {
        return Some((c, lo.exp(), kl));
    }
    let mut best = attempt(hi)?;
    for _ in 0..80 {
        let mid = 0.5 * (lo + hi);
        match attempt(mid) {
            Some((c, kl)) if kl <= epsilon => {
                hi = mid;
                best = (c, kl);
            }
            _ => lo = mid,
        }
        if hi - lo < 1e-6 {
            break;
        }
    }
    Some((best.0, hi.exp(), best.1))
}

/// For the first-order update: at each step the gradient of `Q_t` in `u` at the nominal
/// `(s_t, u_t)` (eq. 7.19 with dx = 0) and `Q_us` (7.27), with the value function of the
/// current controller (a policy-evaluation backward pass: no minimisation).
pub fn first_order_gradients(
    model: &Model,
    current: &Controller,
    nominal_states: &[DVector<f64>],
) -> Vec<(DVector<f64>, DMatrix<f64>)> {
    let ns = model.state_dim();
    let horizon = model.horizon();
    let mut vxx = model.costs[horizon - 1].h.clone();
    let mut vx = model.costs[horizon - 1].linear();
    let mut out = vec![(DVector::zeros(0), DMatrix::zeros(0, 0)); horizon];
    for t in (0..horizon).rev() {
        let (qm, qv) = q_from_value(&model.dynamics[t], &vxx, &vx);
        let b = split(&symmetrise(qm), &qv, ns);
        let g = &current[t];
        let s = &nominal_states[t];
        let u = &g.big_k * s + &g.k;
        let grad = &b.uu * &u + b.su.transpose() * s + &b.u;
        let (kk, k) = (&g.big_k, &g.k);
        vxx = symmetrise(
            &b.ss + &b.su * kk + kk.transpose() * b.su.transpose() + kk.transpose() * &b.uu * kk,
        );
        vx = &b.s + &b.su * k + kk.transpose() * &b.u + kk.transpose() * &b.uu * k;
        if t > 0 {
            add_cost(&mut vxx, &mut vx, &model.costs[t - 1], 1.0);
        }
        out[t] = (grad, b.su.transpose());
    }
    out
}

/// Eigenvalues of a covariance clipped to `[lo, hi]`.
pub fn clip_eigenvalues(m: &DMatrix<f64>, lo: f64, hi: f64) -> DMatrix<f64> {
    let e = SymmetricEigen::new(symmetrise(m.clone()));
    let d = e.eigenvalues.map(|x| x.clamp(lo, hi));
    &e.eigenvectors * DMatrix::from_diagonal(&d) * e.eigenvectors.transpose()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One step, identity dynamics, cost (s1 - 3)^2 on a scalar: the unconstrained update
    /// moves the mean to 3; the KL bound holds the step back; a large epsilon lets it go.
    fn toy() -> (Model, Controller) {
        let model = Model {
            dynamics: vec![Linear {
                f: DMatrix::from_row_slice(1, 2, &[0.0, 1.0]),
                offset: DVector::zeros(1),
                noise: DMatrix::zeros(1, 1),
            }],
            costs: vec![Quadratic {
                h: DMatrix::from_element(1, 1, 2.0),
                g: DVector::from_element(1, -6.0),
                at: DVector::zeros(1),
            }],
            s0_mean: DVector::zeros(1),
            s0_cov: DMatrix::zeros(1, 1),
        };
        let old = vec![Gain {
            big_k: DMatrix::zeros(1, 1),
            k: DVector::zeros(1),
            sigma: DMatrix::identity(1, 1),
        }];
        (model, old)
    }

    #[test]
    fn the_kl_bound_is_met_and_limits_the_step() {
        let (model, old) = toy();
        let (small, _, kl) = second_order_update(&model, &old, 0.1).unwrap();
        assert!((kl - 0.1).abs() < 1e-4, "{kl}");
        let (large, eta, _) = second_order_update(&model, &old, 1e6).unwrap();
        assert!(small.first().unwrap().k[0] < large[0].k[0]);
        assert!(
            (large[0].k[0] - 3.0).abs() < 1e-3,
            "{} at eta {eta}",
            large[0].k[0]
        );
    }

    #[test]
    fn the_kl_of_a_controller_with_itself_is_zero_and_the_gradient_points_uphill() {
        let (model, old) = toy();
        assert!(trajectory_kl(&model, &old, &old).unwrap().abs() < 1e-12);
        let grads = first_order_gradients(&model, &old, &[DVector::zeros(1)]);
        assert!((grads[0].0[0] + 6.0).abs() < 1e-12, "{}", grads[0].0);
    }

    #[test]
    fn an_indefinite_cost_is_handled_by_raising_eta() {
        let (mut model, old) = toy();
        model.costs[0].h[(0, 0)] = -4.0;
        let (new, eta, kl) = second_order_update(&model, &old, 0.5).unwrap();
        assert!(eta > 4.0, "eta {eta} must exceed the negative curvature");
        assert!(new[0].sigma[(0, 0)] > 0.0 && kl <= 0.5 + 1e-9);
    }
}
