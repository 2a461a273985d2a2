//! Trajectory-learning requests (thesis chapter 7): checked into a simulated robot and the
//! learner's hyperparameters, and run as the `trajectory` job kind, each iteration logged as
//! a job event as it completes.

use serde::{Deserialize, Serialize};
use serde_json::json;

use super::{JobContext, UrsaError};
use crate::robot::{Arm, PositioningSim, SimSettings};
use crate::trajopt::{LearnParams, learn_positioning};

/// The body of `POST /v1/trajectory-jobs`.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TrajectoryRequest {
    /// iiwa14, ur10 or irb140.
    pub robot: String,
    pub task: Task,
    /// quadratic-regression (the only one built yet).
    #[serde(default)]
    pub cost_model: Option<String>,
    /// second-order (the only one built yet).
    #[serde(default)]
    pub update: Option<String>,
    #[serde(default)]
    pub samples: Option<u64>,
    #[serde(default)]
    pub max_iterations: Option<u64>,
    #[serde(default)]
    pub seed: Option<u64>,
    #[serde(default)]
    pub params: TrajectoryParams,
    /// Simulator noise: motion (degrees) and sensor (mm) standard deviations.
    #[serde(default)]
    pub noise: Option<Noise>,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum Task {
    Positioning {
        target_mm: [f64; 3],
        /// Start joint angles, degrees (default all 0).
        #[serde(default)]
        start_deg: Option<Vec<f64>>,
    },
    LaserPointer {},
}

#[derive(Debug, Clone, Default, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TrajectoryParams {
    pub sigma_ini: Option<f64>,
    pub v: Option<f64>,
    pub alpha: Option<f64>,
    pub epsilon_ini: Option<f64>,
    pub horizon: Option<u64>,
    pub tolerance_mm: Option<f64>,
}

#[derive(Debug, Clone, Copy, Default, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Noise {
    #[serde(default)]
    pub motion_deg: f64,
    #[serde(default)]
    pub sensor_mm: f64,
}

/// A checked request.
pub struct TrajectoryPlan {
    pub arm: Arm,
    pub target_mm: [f64; 3],
    pub start_deg: Vec<f64>,
    pub learn: LearnParams,
    pub sim: SimSettings,
}

fn within(value: f64, lo: f64, hi: f64, field: &str) -> Result<f64, UrsaError> {
    if value.is_finite() && value > lo && value <= hi {
        Ok(value)
    } else {
        Err(UrsaError::invalid(
            field,
            format!("must be a number in ({lo}, {hi}], got {value}"),
        ))
    }
}

impl TrajectoryRequest {
    pub fn plan(&self) -> Result<TrajectoryPlan, UrsaError> {
        let arm = Arm::by_name(&self.robot).ok_or_else(|| {
            UrsaError::invalid(
                "robot",
                format!(
                    "unknown robot '{}', expected one of {}",
                    self.robot,
                    Arm::NAMES.join(", ")
                ),
            )
        })?;
        match self.cost_model.as_deref() {
            None | Some("quadratic-regression") => {}
            Some("state-augmented") => {
                return Err(UrsaError::invalid(
                    "cost_model",
                    "the state-augmented baseline is not built yet",
                ));
            }
            Some(other) => {
                return Err(UrsaError::invalid(
                    "cost_model",
                    format!("unknown cost model '{other}'"),
                ));
            }
        }
        match self.update.as_deref() {
            None | Some("second-order") => {}
            Some("first-order") => {
                return Err(UrsaError::invalid(
                    "update",
                    "the first-order update is not built yet",
                ));
            }
            Some(other) => {
                return Err(UrsaError::invalid(
                    "update",
                    format!("unknown update '{other}'"),
                ));
            }
        }
        let (target_mm, start_deg) = match &self.task {
            Task::Positioning {
                target_mm,
                start_deg,
            } => (*target_mm, start_deg.clone()),
            Task::LaserPointer {} => {
                return Err(UrsaError::invalid(
                    "task.kind",
                    "the laser-pointer task is not built yet",
                ));
            }
        };
        if target_mm.iter().any(|v| !v.is_finite()) {
            return Err(UrsaError::invalid(
                "task.target_mm",
                "must be three finite numbers (mm)",
            ));
        }
        let reach = arm.reach_mm();
        let norm = target_mm.iter().map(|v| v * v).sum::<f64>().sqrt();
        if norm > reach {
            return Err(UrsaError::invalid(
                "task.target_mm",
                format!(
                    "unreachable: {norm:.0} mm from the base, the {} reaches at most {reach:.0} mm",
                    arm.name
                ),
            ));
        }
        let start_deg = start_deg.unwrap_or_else(|| vec![0.0; arm.joints()]);
        if start_deg.len() != arm.joints() || start_deg.iter().any(|v| !v.is_finite()) {
            return Err(UrsaError::invalid(
                "task.start_deg",
                format!("must be {} finite joint angles in degrees", arm.joints()),
            ));
        }
        for (j, (q, (lo, hi))) in start_deg.iter().zip(&arm.limits_deg).enumerate() {
            if q < lo || q > hi {
                return Err(UrsaError::invalid(
                    format!("task.start_deg[{j}]"),
                    format!("{q} is outside the joint's limits [{lo}, {hi}]"),
                ));
            }
        }
        let horizon = self.params.horizon.unwrap_or(1);
        if horizon < 1 {
            return Err(UrsaError::invalid("params.horizon", "must be at least 1"));
        }
        if horizon > 1 {
            return Err(UrsaError::invalid(
                "params.horizon",
                "only horizon 1 is built yet",
            ));
        }
        let samples = self.samples.unwrap_or(40);
        if !(2..=10_000).contains(&samples) {
            return Err(UrsaError::invalid("samples", "must be 2 to 10000"));
        }
        let max_iterations = self.max_iterations.unwrap_or(16);
        if !(1..=1_000).contains(&max_iterations) {
            return Err(UrsaError::invalid("max_iterations", "must be 1 to 1000"));
        }
        let d = LearnParams::default();
        let p = &self.params;
        let learn = LearnParams {
            samples: samples as usize,
            max_iterations: max_iterations as usize,
            sigma_ini: within(
                p.sigma_ini.unwrap_or(d.sigma_ini),
                0.0,
                90.0,
                "params.sigma_ini",
            )?,
            v: within(p.v.unwrap_or(d.v), -1e-300, 1e6, "params.v")?.max(0.0),
            alpha: within(p.alpha.unwrap_or(d.alpha), 0.0, 1e6, "params.alpha")?,
            epsilon_ini: within(
                p.epsilon_ini.unwrap_or(d.epsilon_ini),
                0.0,
                1e9,
                "params.epsilon_ini",
            )?,
            tolerance_mm: within(
                p.tolerance_mm.unwrap_or(d.tolerance_mm),
                0.0,
                1e4,
                "params.tolerance_mm",
            )?,
            ridge: d.ridge,
            seed: self.seed.unwrap_or_else(|| rand::random::<u32>() as u64),
        };
        let noise = self.noise.unwrap_or_default();
        for (v, field) in [
            (noise.motion_deg, "noise.motion_deg"),
            (noise.sensor_mm, "noise.sensor_mm"),
        ] {
            if !(v.is_finite() && (0.0..=100.0).contains(&v)) {
                return Err(UrsaError::invalid(field, "must be 0 to 100"));
            }
        }
        let sim = SimSettings {
            motion_noise_deg: noise.motion_deg,
            sensor_noise_mm: noise.sensor_mm,
            seed: learn.seed.wrapping_add(1),
            ..Default::default()
        };
        Ok(TrajectoryPlan {
            arm,
            target_mm,
            start_deg,
            learn,
            sim,
        })
    }
}

/// Runs a planned learning job on the simulator (blocking; call from the blocking pool),
/// logging each iteration to `ctx` and stopping when it asks.
pub fn run_trajectory(
    request: &TrajectoryRequest,
    ctx: &JobContext,
) -> Result<serde_json::Value, UrsaError> {
    let plan = request.plan()?;
    let mut sim = PositioningSim::new(
        plan.arm.clone(),
        plan.target_mm,
        plan.start_deg.clone(),
        plan.sim,
    );
    let max = plan.learn.max_iterations as f64;
    let out = learn_positioning(&mut sim, &plan.learn, &mut |it| {
        ctx.log(json!({"iteration": it}));
        ctx.report(
            (it.iteration + 1) as f64 / max,
            format!("iteration {}: {:.4} mm", it.iteration, it.distance_mm),
        );
        !ctx.should_stop()
    })
    .map_err(|e| UrsaError::Internal(format!("trajectory learning: {e}")))?;
    if ctx.should_stop() && !out.converged {
        return Err(UrsaError::Cancelled);
    }
    Ok(json!({
        "robot": plan.arm.name,
        "seed": plan.learn.seed,
        "params": plan.learn,
        "iterations": out.iterations,
        "final_command_deg": out.final_command_deg,
        "final_distance_mm": out.final_distance_mm,
        "converged": out.converged,
    }))
}

impl super::Ursa {
    /// A trajectory job as `GET /v1/trajectory-jobs/{id}` shows it: its state, the
    /// iterations done so far (from the event log while it runs), and the final command.
    pub async fn get_trajectory_job(&self, id: &str) -> Result<serde_json::Value, UrsaError> {
        let job = self.get_job(id).await?;
        if job.kind != "trajectory" {
            return Err(UrsaError::not_found("trajectory job", id));
        }
        let iterations: Vec<serde_json::Value> = match &job.result {
            Some(r) => r["iterations"].as_array().cloned().unwrap_or_default(),
            None => self
                .store
                .job_events(id, 0, 100_000)
                .await?
                .into_iter()
                .filter(|e| e.kind == "log")
                .filter_map(|e| e.data.get("iteration").cloned())
                .collect(),
        };
        let mut view = json!({
            "id": job.id,
            "state": job.status,
            "progress": job.progress,
            "attempts": job.attempts,
            "request": job.params,
            "iterations": iterations,
            "created_at": job.created_at,
        });
        if let Some(r) = &job.result {
            for key in [
                "final_command_deg",
                "final_distance_mm",
                "converged",
                "seed",
            ] {
                view[key] = r[key].clone();
            }
        }
        if let Some(e) = &job.error {
            view["error"] = json!(e);
        }
        Ok(view)
    }
}
