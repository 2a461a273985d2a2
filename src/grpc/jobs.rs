//! gRPC face of the background jobs; `WatchJob` streams the same events as the SSE endpoint.

use std::pin::Pin;

use futures::{Stream, StreamExt};
use tonic::{Request, Response, Status};

use super::{GrpcApi, pb, status};
use crate::model::{Job, JobEvent, RunStatus};
use crate::service::{UrsaError, page_request};
use crate::store::JobFilter;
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
        kind: kind_to_pb(&kind).into(),
        status: status_to_pb(status).into(),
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

pub(super) fn event_to_pb(e: JobEvent) -> pb::JobEvent {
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

pub(super) type EventStream =
    Pin<Box<dyn Stream<Item = Result<pb::JobEvent, Status>> + Send + 'static>>;

#[tonic::async_trait]
impl JobService for GrpcApi {
    async fn create_job(
        &self,
        request: Request<pb::CreateJobRequest>,
    ) -> Result<Response<pb::Job>, Status> {
        let pb::CreateJobRequest { kind, params_json } = request.into_inner();
        let kind = kind_from_pb(kind)
            .ok_or_else(|| UrsaError::invalid("kind", format!("unknown job kind {kind}")))
            .map_err(status)?;
        let params = if params_json.trim().is_empty() {
            serde_json::Value::Object(Default::default())
        } else {
            serde_json::from_str(&params_json)
                .map_err(|e| status(UrsaError::invalid("params_json", e.to_string())))?
        };
        let job = self.ursa.create_job(kind, params).await.map_err(status)?;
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
        let wanted = match pb::JobStatus::try_from(wanted) {
            Ok(pb::JobStatus::Unspecified) => None,
            Ok(known) => Some(status_from_pb(known)),
            Err(_) => {
                return Err(status(UrsaError::invalid(
                    "status",
                    format!("unknown status {wanted}"),
                )));
            }
        };
        let kind = match pb::JobKind::try_from(kind) {
            Ok(pb::JobKind::Unspecified) => None,
            Ok(_) => kind_from_pb(kind),
            Err(_) => {
                return Err(status(UrsaError::invalid(
                    "kind",
                    format!("unknown job kind {kind}"),
                )));
            }
        };
        let page = page_request(Some(page_size as usize), Some(&page_token)).map_err(status)?;
        let filter = JobFilter {
            status: wanted,
            kind: kind.map(str::to_string),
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
        let events = self
            .ursa
            .watch_job(&id, None, after_seq)
            .await
            .map_err(status)?;
        let stream = events.map(|e| e.map(event_to_pb).map_err(status));
        Ok(Response::new(Box::pin(stream)))
    }
}

/// The job kinds of the proto and their names in the core, in one table (a test checks it
/// against [`JOB_KINDS`]).
const KINDS: [(pb::JobKind, &str); 8] = [
    (pb::JobKind::Features, "features"),
    (pb::JobKind::Clustering, "clustering"),
    (pb::JobKind::Sorting, "sorting"),
    (pb::JobKind::Evaluation, "evaluation"),
    (pb::JobKind::Trajectory, "trajectory"),
    (pb::JobKind::TrajectorySweep, "trajectory-sweep"),
    (pb::JobKind::ViewScores, "view-scores"),
    (pb::JobKind::ViewScorer, "view-scorer"),
];

fn kind_to_pb(kind: &str) -> pb::JobKind {
    KINDS
        .iter()
        .find(|(_, name)| *name == kind)
        .map_or(pb::JobKind::Unspecified, |(k, _)| *k)
}

/// The core's name of a proto job kind; None for unspecified or unknown values.
fn kind_from_pb(kind: i32) -> Option<&'static str> {
    KINDS
        .iter()
        .find(|(k, _)| *k as i32 == kind)
        .map(|(_, name)| *name)
}

pub(super) fn status_to_pb(s: RunStatus) -> pb::JobStatus {
    match s {
        RunStatus::Queued => pb::JobStatus::Queued,
        RunStatus::Running => pb::JobStatus::Running,
        RunStatus::Finished => pb::JobStatus::Finished,
        RunStatus::Failed => pb::JobStatus::Failed,
        RunStatus::Cancelled => pb::JobStatus::Cancelled,
        RunStatus::Interrupted => pb::JobStatus::Interrupted,
    }
}

fn status_from_pb(s: pb::JobStatus) -> RunStatus {
    match s {
        // Unspecified is filtered out by the callers; queued is the nearest meaning.
        pb::JobStatus::Unspecified | pb::JobStatus::Queued => RunStatus::Queued,
        pb::JobStatus::Running => RunStatus::Running,
        pb::JobStatus::Finished => RunStatus::Finished,
        pb::JobStatus::Failed => RunStatus::Failed,
        pb::JobStatus::Cancelled => RunStatus::Cancelled,
        pb::JobStatus::Interrupted => RunStatus::Interrupted,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::jobs::JOB_KINDS;

    #[test]
    fn every_core_job_kind_has_its_proto_kind_and_back() {
        for name in JOB_KINDS {
            let kind = kind_to_pb(name);
            assert_ne!(kind, pb::JobKind::Unspecified, "{name}");
            assert_eq!(kind_from_pb(kind as i32), Some(name));
        }
        assert_eq!(kind_from_pb(0), None);
        assert_eq!(kind_from_pb(99), None);
    }
}
