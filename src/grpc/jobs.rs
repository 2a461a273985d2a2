//! gRPC face of the background jobs; `WatchJob` streams the same events as the SSE endpoint.

use std::pin::Pin;

use futures::{Stream, StreamExt};
use tonic::{Request, Response, Status};

use super::{GrpcApi, non_empty, pb, status};
use crate::model::{Job, JobEvent, RunStatus};
use crate::service::cell::{CellCommand, DriveEvent};
use crate::service::trajectories::{LearnerSettings, TrajectoryParams};
use crate::service::{UrsaError, page_request};
use crate::store::JobFilter;
use crate::trajopt::{IterationReport, LearnOutcome};
use pb::job_service_server::JobService;

fn job_to_pb(j: Job) -> pb::Job {
    let Job {
        id,
        kind,
        status,
        params,
        result,
        error,
        progress,
        message,
        cancel_requested,
        attempts,
        created_at,
        started_at,
        finished_at,
    } = j;
    pb::Job {
        id,
        kind,
        status: status.as_str().to_string(),
        params_json: params.to_string(),
        result_json: result.map(|r| r.to_string()).unwrap_or_default(),
        error: error.unwrap_or_default(),
        progress,
        message,
        cancel_requested,
        attempts,
        created_at,
        started_at: started_at.unwrap_or_default(),
        finished_at: finished_at.unwrap_or_default(),
    }
}

fn event_to_pb(e: JobEvent) -> pb::JobEvent {
    let JobEvent {
        seq,
        at,
        kind,
        data,
    } = e;
    pb::JobEvent {
        seq,
        at,
        kind,
        data_json: data.to_string(),
    }
}

type EventStream = Pin<Box<dyn Stream<Item = Result<pb::JobEvent, Status>> + Send + 'static>>;

#[tonic::async_trait]
impl JobService for GrpcApi {
    async fn create_job(
        &self,
        request: Request<pb::CreateJobRequest>,
    ) -> Result<Response<pb::Job>, Status> {
        let pb::CreateJobRequest { kind, params_json } = request.into_inner();
        let params = if params_json.trim().is_empty() {
            serde_json::Value::Object(Default::default())
        } else {
            serde_json::from_str(&params_json)
                .map_err(|e| status(UrsaError::invalid("params_json", e.to_string())))?
        };
        let job = self.ursa.create_job(&kind, params).await.map_err(status)?;
        Ok(Response::new(job_to_pb(job)))
    }

    async fn get_job(
        &self,
        request: Request<pb::GetJobRequest>,
    ) -> Result<Response<pb::Job>, Status> {
        let pb::GetJobRequest { id } = request.into_inner();
        let job = self.ursa.get_job(&id).await.map_err(status)?;
        Ok(Response::new(job_to_pb(job)))
    }

    async fn list_jobs(
        &self,
        request: Request<pb::ListJobsRequest>,
    ) -> Result<Response<pb::ListJobsResponse>, Status> {
        let pb::ListJobsRequest {
            status: wanted,
            kind,
            page_size,
            page_token,
        } = request.into_inner();
        let wanted = non_empty(wanted)
            .map(|name| {
                RunStatus::parse(&name)
                    .ok_or_else(|| UrsaError::invalid("status", format!("unknown status '{name}'")))
            })
            .transpose()
            .map_err(status)?;
        let page = page_request(Some(page_size as usize), Some(&page_token)).map_err(status)?;
        let filter = JobFilter {
            status: wanted,
            kind: non_empty(kind),
        };
        let page = self.ursa.list_jobs(filter, page).await.map_err(status)?;
        Ok(Response::new(pb::ListJobsResponse {
            jobs: page.items.into_iter().map(job_to_pb).collect(),
            next_page_token: page.next_page_token.unwrap_or_default(),
        }))
    }

    async fn cancel_job(
        &self,
        request: Request<pb::CancelJobRequest>,
    ) -> Result<Response<pb::Job>, Status> {
        let pb::CancelJobRequest { id } = request.into_inner();
        let job = self.ursa.cancel_job(&id).await.map_err(status)?;
        Ok(Response::new(job_to_pb(job)))
    }

    type WatchJobStream = EventStream;

    async fn watch_job(
        &self,
        request: Request<pb::WatchJobRequest>,
    ) -> Result<Response<Self::WatchJobStream>, Status> {
        let pb::WatchJobRequest { id, after_seq } = request.into_inner();
        let events = self.ursa.watch_job(&id, after_seq).await.map_err(status)?;
        let stream = events.map(|e| e.map(event_to_pb).map_err(status));
        Ok(Response::new(Box::pin(stream)))
    }
}

fn trajectory_to_pb(view: serde_json::Value) -> pb::TrajectoryJob {
    pb::TrajectoryJob {
        id: view["id"].as_str().unwrap_or_default().to_string(),
        state: view["state"].as_str().unwrap_or_default().to_string(),
        view_json: view.to_string(),
    }
}

#[tonic::async_trait]
impl pb::trajectory_service_server::TrajectoryService for GrpcApi {
    async fn start_trajectory(
        &self,
        request: Request<pb::StartTrajectoryRequest>,
    ) -> Result<Response<pb::TrajectoryJob>, Status> {
        let pb::StartTrajectoryRequest { request_json } = request.into_inner();
        let body: serde_json::Value = serde_json::from_str(&request_json)
            .map_err(|e| status(UrsaError::invalid("request_json", e.to_string())))?;
        let job = self
            .ursa
            .create_job("trajectory", body)
            .await
            .map_err(status)?;
        let view = self
            .ursa
            .get_trajectory_job(&job.id)
            .await
            .map_err(status)?;
        Ok(Response::new(trajectory_to_pb(view)))
    }

    async fn get_trajectory(
        &self,
        request: Request<pb::GetJobRequest>,
    ) -> Result<Response<pb::TrajectoryJob>, Status> {
        let pb::GetJobRequest { id } = request.into_inner();
        let view = self.ursa.get_trajectory_job(&id).await.map_err(status)?;
        Ok(Response::new(trajectory_to_pb(view)))
    }

    async fn cancel_trajectory(
        &self,
        request: Request<pb::CancelJobRequest>,
    ) -> Result<Response<pb::TrajectoryJob>, Status> {
        let pb::CancelJobRequest { id } = request.into_inner();
        self.ursa.get_trajectory_job(&id).await.map_err(status)?;
        self.ursa.cancel_job(&id).await.map_err(status)?;
        let view = self.ursa.get_trajectory_job(&id).await.map_err(status)?;
        Ok(Response::new(trajectory_to_pb(view)))
    }

    type WatchTrajectoryStream = EventStream;

    async fn watch_trajectory(
        &self,
        request: Request<pb::WatchJobRequest>,
    ) -> Result<Response<Self::WatchTrajectoryStream>, Status> {
        let pb::WatchJobRequest { id, after_seq } = request.into_inner();
        self.ursa.get_trajectory_job(&id).await.map_err(status)?;
        let events = self.ursa.watch_job(&id, after_seq).await.map_err(status)?;
        Ok(Response::new(Box::pin(
            events.map(|e| e.map(event_to_pb).map_err(status)),
        )))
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
        let crate::service::cell::DriveSession {
            mut commands,
            reports,
            mut events,
        } = self.ursa.start_drive(settings).map_err(status)?;
        let (out_tx, out_rx) = tokio::sync::mpsc::channel(16);
        // The cell's answers in to the learner; a closed stream ends the learning.
        tokio::spawn(async move {
            while let Ok(Some(m)) = incoming.message().await {
                if let Some(pb::cell_message::Message::State(s)) = m.message
                    && reports.send((s.joints_deg, s.reading)).await.is_err()
                {
                    break;
                }
            }
        });
        // The learner's commands and reports out to the cell, until its outcome.
        tokio::spawn(async move {
            loop {
                let message = tokio::select! {
                    Some(c) = commands.recv() => {
                        let command = match c {
                            CellCommand::Reset => pb::CellCommand {
                                reset: true,
                                command_deg: Vec::new(),
                            },
                            CellCommand::Step(u) => pb::CellCommand {
                                reset: false,
                                command_deg: u,
                            },
                        };
                        Ok(pb::DriveMessage {
                            message: Some(pb::drive_message::Message::Command(command)),
                        })
                    }
                    event = events.recv() => match event {
                        Some(DriveEvent::Iteration(it)) => Ok(pb::DriveMessage {
                            message: Some(pb::drive_message::Message::Iteration(
                                iteration_to_pb(it),
                            )),
                        }),
                        Some(DriveEvent::Finished(result)) => {
                            let last = result.map_err(status).map(|out| pb::DriveMessage {
                                message: Some(pb::drive_message::Message::Outcome(
                                    outcome_to_pb(out),
                                )),
                            });
                            let _ = out_tx.send(last).await;
                            break;
                        }
                        None => break,
                    },
                };
                if out_tx.send(message).await.is_err() {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(out_rx),
        )))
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
    let cost_model = match pb::CostModel::try_from(cost_model) {
        Ok(pb::CostModel::Unspecified) => None,
        Ok(pb::CostModel::QuadraticRegression) => Some("quadratic-regression"),
        Ok(pb::CostModel::StateAugmented) => Some("state-augmented"),
        Err(_) => {
            return Err(UrsaError::invalid(
                "start.cost_model",
                format!("unknown cost model {cost_model}"),
            ));
        }
    };
    let update = match pb::PolicyUpdate::try_from(update) {
        Ok(pb::PolicyUpdate::Unspecified) => None,
        Ok(pb::PolicyUpdate::SecondOrder) => Some("second-order"),
        Ok(pb::PolicyUpdate::FirstOrder) => Some("first-order"),
        Err(_) => {
            return Err(UrsaError::invalid(
                "start.update",
                format!("unknown update {update}"),
            ));
        }
    };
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

pub(super) fn outcome_to_pb(out: LearnOutcome) -> pb::LearningOutcome {
    let LearnOutcome {
        iterations,
        commands_deg,
        final_command_deg,
        final_distance_mm,
        converged,
    } = out;
    pb::LearningOutcome {
        iterations: iterations.into_iter().map(iteration_to_pb).collect(),
        commands_deg: commands_deg
            .into_iter()
            .map(|deg| pb::JointAngles { deg })
            .collect(),
        final_command_deg,
        final_distance_mm,
        converged,
    }
}
