//! gRPC face of trajectory learning: typed jobs on the simulator (`StartTrajectory`, ...)
//! and `Drive`, the bidirectional stream through which a real cell is the backend.

use std::pin::Pin;

use futures::{Stream, StreamExt};
use tonic::{Request, Response, Status};

use super::jobs::{EventStream, status_to_pb};
use super::vocabulary::{COST_MODEL, POLICY_UPDATE, ROBOT};
use super::{GrpcApi, non_empty, pb, status};
use crate::model::JobKind;
use crate::service::UrsaError;
use crate::service::cell::{CellCommand, DriveOutput};
use crate::service::jobs::JobSpec;
use crate::service::trajectories::{
    LearnerSettings, Noise, Task, TrajectoryJobView, TrajectoryOutcome, TrajectoryParams,
    TrajectoryRequest,
};
use crate::trajopt::{IterationReport, LearnOutcome};

#[tonic::async_trait]
impl pb::trajectory_service_server::TrajectoryService for GrpcApi {
    async fn start_trajectory(
        &self,
        request: Request<pb::StartTrajectoryRequest>,
    ) -> Result<Response<pb::TrajectoryJob>, Status> {
        let pb::StartTrajectoryRequest { request } = request.into_inner();
        let request = request_from_pb(request.unwrap_or_default()).map_err(status)?;
        let job = self
            .ursa
            .submit_job(JobSpec::Trajectory(request))
            .await
            .map_err(status)?;
        let view = self
            .ursa
            .get_trajectory_job(&job.id)
            .await
            .map_err(status)?;
        Ok(Response::new(view_to_pb(view)))
    }

    async fn get_trajectory(
        &self,
        request: Request<pb::GetJobRequest>,
    ) -> Result<Response<pb::TrajectoryJob>, Status> {
        let pb::GetJobRequest { id } = request.into_inner();
        let view = self.ursa.get_trajectory_job(&id).await.map_err(status)?;
        Ok(Response::new(view_to_pb(view)))
    }

    async fn cancel_trajectory(
        &self,
        request: Request<pb::CancelJobRequest>,
    ) -> Result<Response<pb::TrajectoryJob>, Status> {
        let pb::CancelJobRequest { id } = request.into_inner();
        let view = self.ursa.cancel_trajectory_job(&id).await.map_err(status)?;
        Ok(Response::new(view_to_pb(view)))
    }

    type WatchTrajectoryStream = EventStream;

    async fn watch_trajectory(
        &self,
        request: Request<pb::WatchJobRequest>,
    ) -> Result<Response<Self::WatchTrajectoryStream>, Status> {
        let pb::WatchJobRequest { id, after_seq } = request.into_inner();
        let events = super::jobs::watch(&self.ursa, &id, Some(JobKind::Trajectory), after_seq);
        Ok(Response::new(events.await?))
    }

    type DriveStream = Pin<Box<dyn Stream<Item = Result<pb::DriveMessage, Status>> + Send>>;

    async fn drive(
        &self,
        request: Request<tonic::Streaming<pb::CellMessage>>,
    ) -> Result<Response<Self::DriveStream>, Status> {
        let mut incoming = request.into_inner();
        let settings = match incoming.message().await?.and_then(|m| m.message) {
            Some(pb::cell_message::Message::Start(settings)) => {
                settings_from_pb(settings).map_err(status)?
            }
            _ => {
                return Err(status(UrsaError::invalid(
                    "start",
                    "the stream must begin with the learner's settings",
                )));
            }
        };
        // The cell's states in (a stream error ends them); everything else is ignored.
        let answers = incoming
            .take_while(|m| std::future::ready(m.is_ok()))
            .filter_map(|m| {
                std::future::ready(match m.ok().and_then(|m| m.message) {
                    Some(pb::cell_message::Message::State(s)) => Some((s.joints_deg, s.reading)),
                    _ => None,
                })
            });
        let outputs = self.ursa.start_drive(settings, answers).map_err(status)?;
        let messages = outputs.map(|out| {
            let message = match out {
                DriveOutput::Command(CellCommand::Reset) => {
                    pb::drive_message::Message::Command(pb::CellCommand {
                        reset: true,
                        command_deg: Vec::new(),
                    })
                }
                DriveOutput::Command(CellCommand::Step(u)) => {
                    pb::drive_message::Message::Command(pb::CellCommand {
                        reset: false,
                        command_deg: u,
                    })
                }
                DriveOutput::Iteration(it) => {
                    pb::drive_message::Message::Iteration(iteration_to_pb(it))
                }
                DriveOutput::Finished(result) => {
                    pb::drive_message::Message::Outcome(outcome_to_pb(result.map_err(status)?))
                }
            };
            Ok(pb::DriveMessage {
                message: Some(message),
            })
        });
        Ok(Response::new(Box::pin(messages)))
    }
}

/// The learner's settings of a `Drive` session; enum values this version does not know are
/// refused naming their field.
fn settings_from_pb(s: pb::LearnerSettings) -> Result<LearnerSettings, UrsaError> {
    let pb::LearnerSettings {
        cost_model,
        update,
        samples,
        max_iterations,
        seed,
        params,
    } = s;
    let cost_model = COST_MODEL.name(cost_model, "start.cost_model")?;
    let update = POLICY_UPDATE.name(update, "start.update")?;
    let pb::LearnerParams {
        sigma_ini,
        v,
        alpha,
        epsilon_ini,
        horizon,
        tolerance_mm,
        reuse_batches,
        pooled_cost,
    } = params.unwrap_or_default();
    Ok(LearnerSettings {
        cost_model: cost_model.map(str::to_string),
        update: update.map(str::to_string),
        samples,
        max_iterations,
        seed,
        params: TrajectoryParams {
            sigma_ini,
            v,
            alpha,
            epsilon_ini,
            horizon,
            tolerance_mm,
            reuse_batches,
            pooled_cost,
        },
    })
}

pub(super) fn iteration_to_pb(it: IterationReport) -> pb::LearningIteration {
    let IterationReport {
        iteration,
        distance_mm,
        cost,
        eta,
        kl,
        epsilon,
        samples,
        accepted,
    } = it;
    pb::LearningIteration {
        iteration: iteration as u64,
        distance_mm,
        cost,
        eta,
        kl,
        epsilon,
        samples: samples as u64,
        accepted,
    }
}

/// The end of a `Drive` session's learning, as a job's outcome shows it.
fn outcome_to_pb(out: LearnOutcome) -> pb::LearningOutcome {
    let LearnOutcome {
        iterations,
        commands_deg,
        final_command_deg,
        final_distance_mm,
        converged,
    } = out;
    outcome_of_job_to_pb(
        iterations.into_iter().map(iteration_to_pb).collect(),
        TrajectoryOutcome {
            seed: 0,
            commands_deg,
            final_command_deg,
            final_distance_mm,
            converged,
        },
    )
}

fn view_to_pb(v: TrajectoryJobView) -> pb::TrajectoryJob {
    let TrajectoryJobView {
        id,
        status,
        progress,
        attempts,
        request,
        iterations,
        outcome,
        error,
        created_at,
    } = v;
    let iterations: Vec<pb::LearningIteration> =
        iterations.into_iter().map(iteration_to_pb).collect();
    let seed = outcome.as_ref().map(|o| o.seed);
    let outcome = outcome.map(|o| outcome_of_job_to_pb(iterations.clone(), o));
    pb::TrajectoryJob {
        id,
        status: status_to_pb(status).into(),
        progress,
        attempts,
        request: Some(request_to_pb(request)),
        iterations,
        outcome,
        seed,
        error: error.unwrap_or_default(),
        created_at,
    }
}

/// A finished job's outcome with its iterations.
pub(super) fn outcome_of_job_to_pb(
    iterations: Vec<pb::LearningIteration>,
    o: TrajectoryOutcome,
) -> pb::LearningOutcome {
    let TrajectoryOutcome {
        seed: _,
        commands_deg,
        final_command_deg,
        final_distance_mm,
        converged,
    } = o;
    pb::LearningOutcome {
        iterations,
        commands_deg: commands_deg
            .into_iter()
            .map(|deg| pb::JointAngles { deg })
            .collect(),
        final_command_deg,
        final_distance_mm,
        converged,
    }
}

/// A typed trajectory request as the core takes it; enum values this version does not know
/// and lists of the wrong length are refused naming the field (as the HTTP body names it).
pub fn request_from_pb(r: pb::TrajectoryRequest) -> Result<TrajectoryRequest, UrsaError> {
    let pb::TrajectoryRequest {
        robot,
        task,
        learner,
        noise,
    } = r;
    let robot = ROBOT.required(robot, "robot")?;
    let start = |deg: Vec<f64>| (!deg.is_empty()).then_some(deg);
    let task = match task {
        Some(pb::trajectory_request::Task::Positioning(p)) => Task::Positioning {
            target_mm: p.target_mm,
            start_deg: start(p.start_deg),
        },
        Some(pb::trajectory_request::Task::LaserPointer(l)) => Task::LaserPointer {
            setup_seed: l.setup_seed,
            target_offset_mm: non_empty(l.target_offset_mm),
            pixel_mm: l.pixel_mm,
            start_deg: start(l.start_deg),
        },
        None => return Err(UrsaError::invalid("task", "needs a task")),
    };
    let LearnerSettings {
        cost_model,
        update,
        samples,
        max_iterations,
        seed,
        params,
    } = settings_from_pb(learner.unwrap_or_default())?;
    Ok(TrajectoryRequest {
        robot: robot.into(),
        task,
        cost_model,
        update,
        samples,
        max_iterations,
        seed,
        params,
        noise: noise.map(|n| Noise {
            motion_deg: n.motion_deg,
            sensor_mm: n.sensor_mm,
        }),
    })
}

/// [`request_from_pb`] back (a stored job's request).
pub(super) fn request_to_pb(r: TrajectoryRequest) -> pb::TrajectoryRequest {
    let TrajectoryRequest {
        robot,
        task,
        cost_model,
        update,
        samples,
        max_iterations,
        seed,
        params,
        noise,
    } = r;
    let robot = ROBOT.value(Some(&robot));
    let task = match task {
        Task::Positioning {
            target_mm,
            start_deg,
        } => pb::trajectory_request::Task::Positioning(pb::PositioningTask {
            target_mm,
            start_deg: start_deg.unwrap_or_default(),
        }),
        Task::LaserPointer {
            setup_seed,
            target_offset_mm,
            pixel_mm,
            start_deg,
        } => pb::trajectory_request::Task::LaserPointer(pb::LaserPointerTask {
            setup_seed,
            target_offset_mm: target_offset_mm.unwrap_or_default(),
            pixel_mm,
            start_deg: start_deg.unwrap_or_default(),
        }),
    };
    let cost_model = COST_MODEL.value(cost_model.as_deref());
    let update = POLICY_UPDATE.value(update.as_deref());
    let TrajectoryParams {
        sigma_ini,
        v,
        alpha,
        epsilon_ini,
        horizon,
        tolerance_mm,
        reuse_batches,
        pooled_cost,
    } = params;
    pb::TrajectoryRequest {
        robot,
        task: Some(task),
        learner: Some(pb::LearnerSettings {
            cost_model,
            update,
            samples,
            max_iterations,
            seed,
            params: Some(pb::LearnerParams {
                sigma_ini,
                v,
                alpha,
                epsilon_ini,
                horizon,
                tolerance_mm,
                reuse_batches,
                pooled_cost,
            }),
        }),
        noise: noise.map(|n| pb::SimulatorNoise {
            motion_deg: n.motion_deg,
            sensor_mm: n.sensor_mm,
        }),
    }
}
