//! Simulated serial arms (thesis chapter 7): standard Denavit-Hartenberg kinematics of real
//! robots and a black-box backend, `reset() -> x0`, `step(u) -> (x_next, reading)`, that the
//! learner drives without ever seeing the model. Pure: no I/O.
//!
//! Units, as in the thesis: joint angles and commands in degrees, distances in millimetres.
//!
//! DH tables (standard convention, `T_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)`):
//! - UR10 and ABB IRB 140: the DH models of robotics-toolbox-python (`models/DH/UR10.py`,
//!   `models/DH/IRB140.py`), values as checked in `shared/docs/stack-notes.md`.
//! - KUKA LBR iiwa 14 R820: derived from the toolbox's URDF (`models.LBR`; link offsets 0.36,
//!   0.42, 0.40 and 0.126 m along the chain, axes alternating, two lateral offsets of
//!   0.4362 mm): d = (0.36, 0, 0.42, 0, 0.40, 0, 0.126), a = (-0.4362, 0, 0.4362, 0, 0, 0, 0)
//!   mm, alpha = (-90, 90, 90, -90, -90, 90, 0) degrees; limits +-170 / +-120 alternating,
//!   +-175 on joint 7. At q = 0 the arm stands straight up, flange at 1.306 m (singular).
//!
//! All three are checked against robotics-toolbox-python in tests/reference_fixtures.rs
//! (fixtures from scripts/make_robot_fixtures.py): flange positions agree to 1e-4 mm.

use nalgebra::{Matrix4, Vector3};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};

mod ik;
mod laser;
pub use ik::inverse_kinematics;
pub use laser::{LaserPointerSim, LaserSetup};

/// One row of a standard DH table (metres, radians).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DhRow {
    pub a: f64,
    pub d: f64,
    pub alpha: f64,
}

impl DhRow {
    /// The link's transform at joint angle `q_deg`: `Rz(q) Tz(d) Tx(a) Rx(alpha)`.
    #[rustfmt::skip]
    pub fn transform(&self, q_deg: f64) -> Matrix4<f64> {
        let (st, ct) = q_deg.to_radians().sin_cos();
        let (sa, ca) = self.alpha.sin_cos();
        Matrix4::new(
            ct, -st * ca,  st * sa, self.a * ct,
            st,  ct * ca, -ct * sa, self.a * st,
            0.0,      sa,       ca,      self.d,
            0.0,     0.0,      0.0,         1.0,
        )
    }
}

/// A serial arm: DH rows and joint limits in degrees.
#[derive(Debug, Clone, PartialEq)]
pub struct Arm {
    pub name: &'static str,
    pub dh: Vec<DhRow>,
    pub limits_deg: Vec<(f64, f64)>,
}

const HALF_PI: f64 = std::f64::consts::FRAC_PI_2;

fn rows(a: &[f64], d: &[f64], alpha: &[f64]) -> Vec<DhRow> {
    a.iter()
        .zip(d)
        .zip(alpha)
        .map(|((&a, &d), &alpha)| DhRow { a, d, alpha })
        .collect()
}

impl Arm {
    pub const NAMES: [&'static str; 3] = ["iiwa14", "ur10", "irb140"];

    pub fn by_name(name: &str) -> Option<Arm> {
        Some(match name {
            "iiwa14" => Arm::iiwa14(),
            "ur10" => Arm::ur10(),
            "irb140" => Arm::irb140(),
            _ => return None,
        })
    }

    pub fn iiwa14() -> Arm {
        let limits = [170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 175.0];
        Arm {
            name: "iiwa14",
            dh: rows(
                // The URDF's two 0.4362 mm lateral offsets (joints 1 and 3): without them the
                // flange is up to 0.8 mm off the toolbox's model.
                &[-0.0004362, 0.0, 0.0004362, 0.0, 0.0, 0.0, 0.0],
                &[0.36, 0.0, 0.42, 0.0, 0.40, 0.0, 0.126],
                &[-HALF_PI, HALF_PI, HALF_PI, -HALF_PI, -HALF_PI, HALF_PI, 0.0],
            ),
            limits_deg: limits.iter().map(|&l| (-l, l)).collect(),
        }
    }

    pub fn ur10() -> Arm {
        Arm {
            name: "ur10",
            dh: rows(
                &[0.0, -0.612, -0.5723, 0.0, 0.0, 0.0],
                &[0.1273, 0.0, 0.0, 0.163941, 0.1157, 0.0922],
                &[HALF_PI, 0.0, 0.0, HALF_PI, -HALF_PI, 0.0],
            ),
            limits_deg: vec![(-360.0, 360.0); 6],
        }
    }

    pub fn irb140() -> Arm {
        Arm {
            name: "irb140",
            dh: rows(
                &[0.07, 0.36, 0.0, 0.0, 0.0, 0.0],
                &[0.352, 0.0, 0.0, 0.38, 0.0, 0.065],
                &[-HALF_PI, 0.0, -HALF_PI, HALF_PI, -HALF_PI, 0.0],
            ),
            // ABB datasheet ranges.
            limits_deg: vec![
                (-180.0, 180.0),
                (-90.0, 110.0),
                (-230.0, 50.0),
                (-200.0, 200.0),
                (-115.0, 115.0),
                (-400.0, 400.0),
            ],
        }
    }

    pub fn joints(&self) -> usize {
        self.dh.len()
    }

    /// Base-to-flange transform at joint angles `q_deg`.
    pub fn fk(&self, q_deg: &[f64]) -> Matrix4<f64> {
        let mut t = Matrix4::identity();
        for (row, q) in self.dh.iter().zip(q_deg) {
            t *= row.transform(*q);
        }
        t
    }

    /// Flange position in millimetres.
    pub fn position_mm(&self, q_deg: &[f64]) -> Vector3<f64> {
        let t = self.fk(q_deg);
        Vector3::new(t[(0, 3)], t[(1, 3)], t[(2, 3)]) * 1000.0
    }

    /// Largest distance from the base the flange can reach (sum of the link lengths), in mm:
    /// a quick bound for rejecting targets no configuration can reach.
    pub fn reach_mm(&self) -> f64 {
        self.dh.iter().map(|r| r.a.hypot(r.d)).sum::<f64>() * 1000.0
    }

    pub fn clamp(&self, q_deg: &mut [f64]) {
        for (q, (lo, hi)) in q_deg.iter_mut().zip(&self.limits_deg) {
            *q = q.clamp(*lo, *hi);
        }
    }
}

/// What the learner can do with a robot: nothing else is visible to it. A simulator
/// implements it here; a real cell implements it over gRPC (`TrajectoryService.Drive`).
/// Errors are the backend's (a cell that went away): they end the learning.
pub trait Backend: Send {
    /// Puts the robot at its start state and returns it (joint angles, degrees).
    fn reset(&mut self) -> Result<Vec<f64>, BackendError>;
    /// Sends a command (target joint angles, degrees); returns the next state and the sensor
    /// reading (a distance to the target, mm).
    fn step(&mut self, u: &[f64]) -> Result<(Vec<f64>, f64), BackendError>;
}

/// Why a backend could not carry out a command (the simulators never fail; a real cell can).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BackendError {
    /// The cell closed its side.
    #[error("the cell went away")]
    Gone,
    /// The cell did not answer within its time.
    #[error("the cell did not answer within {seconds} s")]
    Silent { seconds: u64 },
    /// The cell's answer cannot be used (non-finite values, a changing number of joints).
    #[error("{0}")]
    BadAnswer(String),
}

/// Noise and motion settings of the simulator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimSettings {
    /// Fraction of the way to the commanded joints covered in one step (1: joint-position
    /// control reaches its target; below 1, a first-order lag).
    pub lag_gain: f64,
    /// Largest joint motion in one step, degrees.
    pub max_step_deg: f64,
    pub motion_noise_deg: f64,
    pub sensor_noise_mm: f64,
    pub seed: u64,
}

impl Default for SimSettings {
    fn default() -> Self {
        SimSettings {
            lag_gain: 1.0,
            max_step_deg: 180.0,
            motion_noise_deg: 0.0,
            sensor_noise_mm: 0.0,
            seed: 0,
        }
    }
}

/// The joint-position-controlled arm shared by the simulated tasks: the point-to-point move
/// to the commanded joints (velocity-limited, first-order lag, motion noise, joint limits).
pub struct ArmMotion {
    pub arm: Arm,
    start_deg: Vec<f64>,
    state: Vec<f64>,
    settings: SimSettings,
    rng: rand_chacha::ChaCha8Rng,
}

impl ArmMotion {
    pub fn new(arm: Arm, start_deg: Vec<f64>, settings: SimSettings) -> Self {
        ArmMotion {
            state: start_deg.clone(),
            arm,
            start_deg,
            rng: rand_chacha::ChaCha8Rng::seed_from_u64(settings.seed),
            settings,
        }
    }

    fn noise(&mut self, std: f64) -> f64 {
        if std > 0.0 {
            Normal::new(0.0, std).map_or(0.0, |n| n.sample(&mut self.rng))
        } else {
            0.0
        }
    }

    fn reset(&mut self) -> Vec<f64> {
        self.state = self.start_deg.clone();
        self.state.clone()
    }

    fn step(&mut self, u: &[f64]) -> Vec<f64> {
        let s = self.settings;
        let mut next: Vec<f64> = self
            .state
            .iter()
            .zip(u)
            .map(|(&x, &target)| {
                let delta = ((target - x) * s.lag_gain).clamp(-s.max_step_deg, s.max_step_deg);
                x + delta
            })
            .collect();
        for q in next.iter_mut() {
            *q += self.noise(s.motion_noise_deg);
        }
        self.arm.clamp(&mut next);
        self.state = next.clone();
        next
    }

    fn sensor_noise(&mut self) -> f64 {
        let std = self.settings.sensor_noise_mm;
        self.noise(std)
    }
}

/// Cartesian positioning on a simulated arm: the sensor is a laser tracker giving the
/// distance from the flange to the target.
pub struct PositioningSim {
    motion: ArmMotion,
    target_mm: Vector3<f64>,
}

impl PositioningSim {
    pub fn new(arm: Arm, target_mm: [f64; 3], start_deg: Vec<f64>, settings: SimSettings) -> Self {
        PositioningSim {
            motion: ArmMotion::new(arm, start_deg, settings),
            target_mm: Vector3::from(target_mm),
        }
    }
}

impl Backend for PositioningSim {
    fn reset(&mut self) -> Result<Vec<f64>, BackendError> {
        Ok(self.motion.reset())
    }

    fn step(&mut self, u: &[f64]) -> Result<(Vec<f64>, f64), BackendError> {
        let next = self.motion.step(u);
        let d = (self.motion.arm.position_mm(&next) - self.target_mm).norm();
        let reading = (d + self.motion.sensor_noise()).max(0.0);
        Ok((next, reading))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_poses_match_the_dh_tables_by_hand() {
        // iiwa straight up: 0.36 + 0.42 + 0.40 + 0.126 m.
        let p = Arm::iiwa14().position_mm(&[0.0; 7]);
        assert!((p - Vector3::new(0.0, 0.0, 1306.0)).norm() < 1e-9, "{p}");
        // UR10 at zero: x = a2 + a3, y = -(d4 + d6), z = d1 - d5.
        let p = Arm::ur10().position_mm(&[0.0; 6]);
        let expect = Vector3::new(-1184.3, -256.141, 11.6);
        assert!((p - expect).norm() < 1e-9, "{p}");
        // IRB 140 at zero (this table has no joint offsets): the upper arm is horizontal,
        // x = a1 + a2, and the forearm and flange point down, z = d1 - d4 - d6.
        let p = Arm::irb140().position_mm(&[0.0; 6]);
        assert!(
            (p - Vector3::new(430.0, 0.0, 352.0 - 380.0 - 65.0)).norm() < 1e-9,
            "{p}"
        );
    }

    #[test]
    fn the_iiwa_start_is_1072_mm_from_the_acceptance_target() {
        let mut sim = PositioningSim::new(
            Arm::iiwa14(),
            [500.0, 500.0, 500.0],
            vec![0.0; 7],
            SimSettings::default(),
        );
        let x0 = sim.reset().unwrap();
        let (x1, d) = sim.step(&x0).unwrap();
        assert_eq!(x1, x0);
        assert!((d - 1072.2).abs() < 0.1, "{d}");
        // Commands beyond the limits are clamped.
        let (x2, _) = sim.step(&[500.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]).unwrap();
        assert_eq!(x2[0], 170.0);
    }
}
