//! Trajectory-learning requests (thesis chapter 7): checked into a simulated robot and the
//! learner's hyperparameters, and run as the `trajectory` job kind, each iteration logged as
//! a job event as it completes.

use serde::{Deserialize, Serialize};
use serde_json::json;

use super::job_records::{SweepResult, TrajectoryResult};
use super::{JobContext, UrsaError};
use crate::model::{JobKind, RunStatus};
use crate::robot::{Arm, Backend, LaserPointerSim, LaserSetup, PositioningSim, SimSettings};
use crate::trajopt::sweep::{Grid, SweepRow, sweep_rows};
use crate::trajopt::{CostModel, IterationReport, LearnParams, Update, learn};

/// The simulated arm of that name; another name is refused, naming `robot`.
pub fn arm_named(name: &str) -> Result<Arm, UrsaError> {
    Arm::by_name(name).ok_or_else(|| {
        UrsaError::invalid(
            "robot",
            format!(
                "unknown robot '{name}', expected one of {}",
                Arm::NAMES.join(", ")
            ),
        )
    })
}

/// The body of `POST /v1/trajectory-jobs`.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TrajectoryRequest {
    /// iiwa14, ur10 or irb140.
    pub robot: String,
    pub task: Task,
    /// quadratic-regression (default) or state-augmented (the baseline of section 7.3.4).
    #[serde(default)]
    pub cost_model: Option<String>,
    /// second-order (default) or first-order.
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

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq, utoipa::ToSchema)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum Task {
    // Lists rather than arrays, so that a list of the wrong length is refused by `plan`,
    // naming `task.target_mm`, the same on both faces (serde names only `task` inside an
    // internally tagged enum).
    Positioning {
        target_mm: Vec<f64>,
        /// Start joint angles, degrees (default all 0).
        #[serde(default)]
        start_deg: Option<Vec<f64>>,
    },
    /// Section 7.5.2: the unknown set-up is drawn from `setup_seed`; the target is
    /// `target_offset_mm` (horizontal, vertical) on the wall from the start dot; the camera
    /// resolves `pixel_mm` per pixel.
    LaserPointer {
        #[serde(default)]
        setup_seed: Option<u64>,
        #[serde(default)]
        target_offset_mm: Option<Vec<f64>>,
        #[serde(default)]
        pixel_mm: Option<f64>,
        #[serde(default)]
        start_deg: Option<Vec<f64>>,
    },
}

#[derive(Debug, Clone, Default, Deserialize, Serialize, PartialEq, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TrajectoryParams {
    pub sigma_ini: Option<f64>,
    pub v: Option<f64>,
    pub alpha: Option<f64>,
    pub epsilon_ini: Option<f64>,
    pub horizon: Option<u64>,
    pub tolerance_mm: Option<f64>,
    /// Earlier batches reused by the regressions (default 0).
    pub reuse_batches: Option<u64>,
    /// One cost model for all time steps (default true), or one per step (false).
    pub pooled_cost: Option<bool>,
}

#[derive(Debug, Clone, Copy, Default, Deserialize, Serialize, PartialEq, utoipa::ToSchema)]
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
    pub goal: Goal,
    pub start_deg: Vec<f64>,
    pub learn: LearnParams,
    pub sim: SimSettings,
}

/// What the simulated sensor measures.
pub enum Goal {
    Positioning { target_mm: [f64; 3] },
    LaserPointer(LaserSetup),
}

impl TrajectoryPlan {
    /// The simulated backend of the plan.
    pub fn backend(&self) -> Box<dyn Backend> {
        let (arm, start) = (self.arm.clone(), self.start_deg.clone());
        match &self.goal {
            Goal::Positioning { target_mm } => {
                Box::new(PositioningSim::new(arm, *target_mm, start, self.sim))
            }
            Goal::LaserPointer(setup) => {
                Box::new(LaserPointerSim::new(arm, setup.clone(), start, self.sim))
            }
        }
    }
}

fn check_start(arm: &Arm, start_deg: Option<Vec<f64>>) -> Result<Vec<f64>, UrsaError> {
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
    Ok(start_deg)
}

fn check_target(arm: &Arm, target_mm: &[f64]) -> Result<[f64; 3], UrsaError> {
    let Ok(target_mm) = <[f64; 3]>::try_from(target_mm) else {
        return Err(UrsaError::invalid(
            "task.target_mm",
            "must be three numbers (mm)",
        ));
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
    Ok(target_mm)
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

/// The learner's part of a request: everything but the robot and the task. It is the
/// whole request of a gRPC `Drive` session, where the client's cell is the backend. Its
/// fields repeat those of [`TrajectoryRequest`] on purpose: `#[serde(flatten)]` would turn
/// off `deny_unknown_fields`, and a misspelt hyperparameter must be refused, not ignored.
#[derive(Debug, Clone, Default, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LearnerSettings {
    #[serde(default)]
    pub cost_model: Option<String>,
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
}

impl LearnerSettings {
    /// Checked hyperparameters; errors name the request's fields.
    pub fn learn_params(
        &self,
        seed: u64,
        default_tolerance: f64,
    ) -> Result<LearnParams, UrsaError> {
        let cost_model = match self.cost_model.as_deref() {
            None | Some("quadratic-regression") => CostModel::QuadraticRegression,
            Some("state-augmented") => CostModel::StateAugmented,
            Some(other) => {
                return Err(UrsaError::invalid(
                    "cost_model",
                    format!(
                        "unknown cost model '{other}', expected quadratic-regression or state-augmented"
                    ),
                ));
            }
        };
        let update = match self.update.as_deref() {
            None | Some("second-order") => Update::SecondOrder,
            Some("first-order") => Update::FirstOrder,
            Some(other) => {
                return Err(UrsaError::invalid(
                    "update",
                    format!("unknown update '{other}', expected first-order or second-order"),
                ));
            }
        };
        let horizon = self.params.horizon.unwrap_or(1);
        if !(1..=50).contains(&horizon) {
            return Err(UrsaError::invalid("params.horizon", "must be 1 to 50"));
        }
        let reuse_batches = self.params.reuse_batches.unwrap_or(0);
        if reuse_batches > 20 {
            return Err(UrsaError::invalid(
                "params.reuse_batches",
                "must be 0 to 20",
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
        Ok(LearnParams {
            samples: samples as usize,
            max_iterations: max_iterations as usize,
            sigma_ini: within(
                p.sigma_ini.unwrap_or(d.sigma_ini),
                0.0,
                360.0,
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
                p.tolerance_mm.unwrap_or(default_tolerance),
                0.0,
                1e4,
                "params.tolerance_mm",
            )?,
            ridge: d.ridge,
            horizon: horizon as usize,
            cost_model,
            update,
            reuse_batches: reuse_batches as usize,
            pooled_cost: p.pooled_cost.unwrap_or(d.pooled_cost),
            seed,
        })
    }
}

impl TrajectoryRequest {
    fn learner(&self) -> LearnerSettings {
        LearnerSettings {
            cost_model: self.cost_model.clone(),
            update: self.update.clone(),
            samples: self.samples,
            max_iterations: self.max_iterations,
            seed: self.seed,
            params: self.params.clone(),
        }
    }

    pub fn plan(&self) -> Result<TrajectoryPlan, UrsaError> {
        let arm = arm_named(&self.robot)?;
        let seed = self.seed.unwrap_or_else(super::fresh_seed);
        let (goal, start_deg, default_tolerance) = match &self.task {
            Task::Positioning {
                target_mm,
                start_deg,
            } => (
                Goal::Positioning {
                    target_mm: check_target(&arm, target_mm)?,
                },
                check_start(&arm, start_deg.clone())?,
                LearnParams::default().tolerance_mm,
            ),
            Task::LaserPointer {
                setup_seed,
                target_offset_mm,
                pixel_mm,
                start_deg,
            } => {
                let start = check_start(&arm, start_deg.clone())?;
                let pixel = within(pixel_mm.unwrap_or(2.0), 0.0, 100.0, "task.pixel_mm")?;
                let offset = match target_offset_mm.as_deref() {
                    None => [300.0, -200.0],
                    Some(&[h, v]) => [h, v],
                    Some(_) => {
                        return Err(UrsaError::invalid(
                            "task.target_offset_mm",
                            "must be two numbers (mm) when given",
                        ));
                    }
                };
                if offset.iter().any(|v| !v.is_finite() || v.abs() > 2000.0) {
                    return Err(UrsaError::invalid(
                        "task.target_offset_mm",
                        "must be two finite offsets of at most 2000 mm on the wall",
                    ));
                }
                let setup =
                    LaserSetup::draw(&arm, &start, setup_seed.unwrap_or(seed), offset, pixel)
                        .map_err(|e| UrsaError::invalid("task", e))?;
                // Converged within the camera's resolution: one pixel.
                (Goal::LaserPointer(setup), start, pixel)
            }
        };
        let learn = self.learner().learn_params(seed, default_tolerance)?;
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
            seed: seed.wrapping_add(1),
            ..Default::default()
        };
        Ok(TrajectoryPlan {
            arm,
            goal,
            start_deg,
            learn,
            sim,
        })
    }
}

/// Learns against a backend the caller drives (the gRPC `Drive` session), blocking; each
/// iteration goes to `on_iteration`, which stops the learning when it answers false.
pub fn learn_with_backend(
    settings: &LearnerSettings,
    backend: &mut dyn Backend,
    on_iteration: &mut dyn FnMut(&crate::trajopt::IterationReport) -> bool,
) -> Result<crate::trajopt::LearnOutcome, UrsaError> {
    let seed = settings.seed.unwrap_or_else(super::fresh_seed);
    let params = settings.learn_params(seed, LearnParams::default().tolerance_mm)?;
    learn(backend, &params, on_iteration).map_err(UrsaError::from)
}

/// Runs a planned learning job on the simulator (blocking; call from the blocking pool),
/// logging each iteration to `ctx` and stopping when it asks.
pub fn run_trajectory(
    request: &TrajectoryRequest,
    ctx: &JobContext,
) -> Result<TrajectoryResult, UrsaError> {
    let plan = request.plan()?;
    let mut sim = plan.backend();
    let max = plan.learn.max_iterations as f64;
    let out = learn(sim.as_mut(), &plan.learn, &mut |it| {
        ctx.log(json!({"iteration": it}));
        ctx.report(
            (it.iteration + 1) as f64 / max,
            format!("iteration {}: {:.4} mm", it.iteration, it.distance_mm),
        );
        !ctx.should_stop()
    })
    .map_err(UrsaError::from)?;
    if ctx.should_stop() && !out.converged {
        return Err(UrsaError::Cancelled);
    }
    Ok(TrajectoryResult {
        robot: plan.arm.name.to_string(),
        params: plan.learn,
        iterations: out.iterations,
        outcome: TrajectoryOutcome {
            seed: plan.learn.seed,
            commands_deg: out.commands_deg,
            final_command_deg: out.final_command_deg,
            final_distance_mm: out.final_distance_mm,
            converged: out.converged,
        },
    })
}

/// A trajectory job as `GET /v1/trajectory-jobs/{id}` and gRPC `GetTrajectory` show it.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct TrajectoryJobView {
    pub id: String,
    pub status: RunStatus,
    pub progress: f64,
    pub attempts: u32,
    pub request: TrajectoryRequest,
    /// The current attempt's iterations (all of them once finished).
    #[schema(value_type = Vec<Object>)]
    pub iterations: Vec<IterationReport>,
    /// What learning ended with, once the job finished.
    #[serde(flatten, skip_serializing_if = "Option::is_none")]
    pub outcome: Option<TrajectoryOutcome>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    pub created_at: String,
}

/// A trajectory sweep as `GET /v1/trajectory-sweeps/{id}` shows it.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct SweepJobView {
    pub id: String,
    pub status: RunStatus,
    pub progress: f64,
    pub attempts: u32,
    pub request: SweepRequest,
    /// The current attempt's finished combinations (all of them once finished).
    #[schema(value_type = Vec<Object>)]
    pub rows: Vec<SweepRow>,
    /// What only a finished sweep has.
    #[serde(flatten, skip_serializing_if = "Option::is_none")]
    pub finished: Option<SweepFinished>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    pub created_at: String,
}

/// The grid as it ran, the seed and the wall time of a finished sweep.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct SweepFinished {
    #[schema(value_type = Object)]
    pub grid: Grid,
    pub seed: u64,
    pub wall_s: f64,
}

/// The end of a finished trajectory job, as its result stores it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct TrajectoryOutcome {
    /// The seed the job learned with (pinned at creation).
    pub seed: u64,
    /// The mean controller's commands along the horizon, degrees.
    pub commands_deg: Vec<Vec<f64>>,
    pub final_command_deg: Vec<f64>,
    pub final_distance_mm: f64,
    pub converged: bool,
}

/// The body of `POST /v1/trajectory-sweeps`: a trajectory request whose four
/// hyperparameters are replaced by every combination of the grid (Table 7.1 by default).
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SweepRequest {
    pub request: TrajectoryRequest,
    #[serde(default)]
    #[schema(value_type = Object)]
    pub grid: Grid,
}

impl SweepRequest {
    /// The request must be valid, the grid's values within the request's own ranges.
    pub fn check(&self) -> Result<TrajectoryPlan, UrsaError> {
        let plan = self.request.plan()?;
        let g = &self.grid;
        for (values, field, lo, hi) in [
            (&g.sigma_ini, "grid.sigma_ini", 0.0, 360.0),
            (&g.v, "grid.v", -1e-300, 1e6),
            (&g.epsilon_ini, "grid.epsilon_ini", 0.0, 1e9),
            (&g.alpha, "grid.alpha", 0.0, 1e6),
        ] {
            if values.is_empty() {
                return Err(UrsaError::invalid(field, "needs at least one value"));
            }
            for (i, &v) in values.iter().enumerate() {
                within(v, lo, hi, &format!("{field}[{i}]"))?;
            }
        }
        let runs = g.sigma_ini.len() * g.v.len() * g.epsilon_ini.len() * g.alpha.len();
        if !(1..=100).contains(&g.seeds) || runs as u64 * g.seeds > 20_000 {
            return Err(UrsaError::invalid(
                "grid.seeds",
                format!("1 to 100 seeds and at most 20000 runs ({runs} combinations)"),
            ));
        }
        Ok(plan)
    }
}

/// Learning runs (combinations x seeds) per piece of a sweep job, at least.
const SWEEP_RUNS_PER_PIECE: u64 = 16;

impl super::Ursa {
    /// Runs a sweep in pieces of a few combinations ([`super::shards`]: the pieces of a
    /// sharded sweep are computed by several workers), one log event per combination as this
    /// worker learns it. None for a child job, whose share is done.
    pub async fn run_sweep(
        &self,
        request: &SweepRequest,
        ctx: &JobContext,
    ) -> Result<Option<SweepResult>, UrsaError> {
        let plan = std::sync::Arc::new(request.check()?);
        let combinations = std::sync::Arc::new(request.grid.combinations(&plan.learn));
        let total = combinations.len();
        let seeds = request.grid.seeds;
        // Enough runs per piece to keep a worker's cores busy (its combinations and their
        // seeds run in parallel); a function of the request only, so that every worker of a
        // sharded sweep cuts the same pieces.
        let per_piece = SWEEP_RUNS_PER_PIECE.div_ceil(seeds.max(1)).max(1) as usize;
        let n_pieces = total.div_ceil(per_piece);
        let started = std::time::Instant::now();
        let compute = |i: usize| {
            let (plan, combinations, ctx) = (plan.clone(), combinations.clone(), ctx.clone());
            async move {
                let permit = self.compute_permit().await?;
                let stop = ctx.clone();
                let cells = i * per_piece..((i + 1) * per_piece).min(total);
                permit
                    .run("sweep", move || {
                        sweep_rows(
                            &combinations[cells],
                            seeds,
                            plan.learn.seed,
                            &|| plan.backend(),
                            &|| stop.should_stop(),
                        )
                    })
                    .await?
                    .map_err(|e| {
                        if ctx.should_stop() {
                            UrsaError::Cancelled
                        } else {
                            UrsaError::Internal(format!("sweep: {e}"))
                        }
                    })
            }
        };
        let rows_known = std::sync::atomic::AtomicUsize::new(0);
        let seen = |_: usize, rows: &Vec<SweepRow>, _: usize| {
            for row in rows {
                ctx.log(json!({"row": row}));
            }
            let known =
                rows_known.fetch_add(rows.len(), std::sync::atomic::Ordering::Relaxed) + rows.len();
            ctx.report(
                known as f64 / total as f64,
                format!("{known}/{total} combinations"),
            );
        };
        let rows: Vec<SweepRow> = match self.pieces(ctx, "sweep", n_pieces, compute, seen).await? {
            super::shards::Pieces::All(pieces) => pieces.into_iter().flatten().collect(),
            super::shards::Pieces::LeftToOthers => return Ok(None),
        };
        Ok(Some(SweepResult {
            robot: plan.arm.name.to_string(),
            seed: plan.learn.seed,
            params: plan.learn,
            grid: request.grid.clone(),
            rows,
            wall_s: started.elapsed().as_secs_f64(),
        }))
    }
}

impl super::Ursa {
    /// A trajectory job as both faces show it: its status, the iterations of its current
    /// attempt so far (from the event log while it runs), and the outcome once finished.
    pub async fn get_trajectory_job(&self, id: &str) -> Result<TrajectoryJobView, UrsaError> {
        let (job, request, result, running) = self
            .learning_job::<TrajectoryRequest, TrajectoryResult, IterationReport>(
                id,
                JobKind::Trajectory,
                "iteration",
            )
            .await?;
        let (iterations, outcome) = match result {
            Some(r) => (r.iterations, Some(r.outcome)),
            None => (running, None),
        };
        Ok(TrajectoryJobView {
            id: job.id,
            status: job.status,
            progress: job.progress,
            attempts: job.attempts,
            request,
            iterations,
            outcome,
            error: job.error,
            created_at: job.created_at,
        })
    }

    /// Cancels a trajectory job (queued: at once; running: at its next iteration) and
    /// returns its view; a job of another kind is not found.
    pub async fn cancel_trajectory_job(&self, id: &str) -> Result<TrajectoryJobView, UrsaError> {
        self.get_trajectory_job(id).await?;
        self.cancel_job(id).await?;
        self.get_trajectory_job(id).await
    }

    /// [`Ursa::cancel_trajectory_job`] for sweeps.
    pub async fn cancel_sweep_job(&self, id: &str) -> Result<SweepJobView, UrsaError> {
        self.get_sweep_job(id).await?;
        self.cancel_job(id).await?;
        self.get_sweep_job(id).await
    }

    /// A sweep as both faces show it: the rows finished so far (from the event log while it
    /// runs), and all rows with the grid, seed and wall time once finished.
    pub async fn get_sweep_job(&self, id: &str) -> Result<SweepJobView, UrsaError> {
        let (job, request, result, running) = self
            .learning_job::<SweepRequest, SweepResult, SweepRow>(
                id,
                JobKind::TrajectorySweep,
                "row",
            )
            .await?;
        let (rows, finished) = match result {
            Some(r) => {
                let finished = SweepFinished {
                    grid: r.grid,
                    seed: r.seed,
                    wall_s: r.wall_s,
                };
                (r.rows, Some(finished))
            }
            None => (running, None),
        };
        Ok(SweepJobView {
            id: job.id,
            status: job.status,
            progress: job.progress,
            attempts: job.attempts,
            request,
            rows,
            finished,
            error: job.error,
            created_at: job.created_at,
        })
    }

    /// [`Ursa::learning_job_snapshot`] read back typed: the job, its request, its result once
    /// finished, and while it runs the `event` entries of its current attempt.
    async fn learning_job<Req, Res, Entry>(
        &self,
        id: &str,
        kind: JobKind,
        event: &str,
    ) -> Result<(crate::model::Job, Req, Option<Res>, Vec<Entry>), UrsaError>
    where
        Req: serde::de::DeserializeOwned,
        Res: serde::de::DeserializeOwned,
        Entry: serde::de::DeserializeOwned,
    {
        let (job, entries) = self.learning_job_snapshot(id, kind, event).await?;
        let corrupt = |what: &str, e: serde_json::Error| {
            UrsaError::Internal(format!("{kind} job {id}: stored {what}: {e}"))
        };
        let request = Req::deserialize(&job.params).map_err(|e| corrupt("request", e))?;
        let result = job
            .result
            .as_ref()
            .map(Res::deserialize)
            .transpose()
            .map_err(|e| corrupt("result", e))?;
        let running = entries
            .into_iter()
            .map(serde_json::from_value)
            .collect::<Result<_, _>>()
            .map_err(|e| corrupt(event, e))?;
        Ok((job, request, result, running))
    }

    /// One consistent snapshot of a learning job of `kind`: the job, and while it runs the
    /// `event` entries its current attempt logged. The log is read first and the job after;
    /// when the job's status is not the log's last (a worker claimed or ended it between the
    /// two reads) both are read again, so a queued job never shows an iteration and a job
    /// never shows another attempt's.
    async fn learning_job_snapshot(
        &self,
        id: &str,
        kind: JobKind,
        event: &str,
    ) -> Result<(crate::model::Job, Vec<serde_json::Value>), UrsaError> {
        let mut tries = 0;
        loop {
            tries += 1;
            let events = self.store.job_events(id, 0, 100_000).await?;
            let job = self.get_job(id).await?;
            if job.kind != kind {
                return Err(UrsaError::not_found(kind.as_str(), id));
            }
            if job.result.is_some() || job.status != RunStatus::Running {
                return Ok((job, Vec::new()));
            }
            let last_status = events.iter().rev().find(|e| e.kind == "status");
            let agrees = last_status.is_some_and(|e| e.data["status"] == job.status.as_str());
            if !agrees && tries < 3 {
                continue;
            }
            let start = events
                .iter()
                .rposition(|e| e.kind == "status" && e.data["status"] == "running")
                .map_or(events.len(), |i| i + 1);
            let entries = events[start..]
                .iter()
                .filter(|e| e.kind == "log")
                .filter_map(|e| e.data.get(event).cloned())
                .collect();
            return Ok((job, entries));
        }
    }
}
