//! gRPC face of the background jobs; `WatchJob` streams the same events as the SSE endpoint.

use std::pin::Pin;

use futures::{Stream, StreamExt};
use tonic::{Request, Response, Status};

use super::job_kinds::{
    event_to_pb, kind_from_pb, kind_of, kind_to_pb, result_to_pb, spec_from_pb, spec_to_pb,
};
use super::{GrpcApi, pb, status};
use crate::model::{Job, JobKind, RunStatus};
use crate::service::job_records::JobResult;
use crate::service::jobs::JobSpec;
use crate::service::{UrsaError, page_request};
use crate::store::JobFilter;
use pb::job_service_server::JobService;

/// A job with its typed parameters and result (both read back from the store's JSON).
fn job_to_pb(j: Job) -> Result<pb::Job, UrsaError> {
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
        request_id,
        parent_id,
    } = j;
    let params = spec_to_pb(JobSpec::from_json(kind, &params)?);
    let result = result
        .map(|r| JobResult::from_json(kind, &r))
        .transpose()?
        .map(result_to_pb);
    Ok(pb::Job {
        id,
        kind: kind_to_pb(kind).into(),
        status: status_to_pb(status).into(),
        params: Some(pb::JobParams { kind: Some(params) }),
        result,
        error: error.unwrap_or_default(),
        progress,
        message,
        cancel_requested,
        attempts,
        created_at,
        started_at: started_at.unwrap_or_default(),
        finished_at: finished_at.unwrap_or_default(),
        request_id: request_id.unwrap_or_default(),
        parent_id: parent_id.unwrap_or_default(),
    })
}

/// The typed events of job `id` of `kind` after `after_seq`, until it ends.
pub(super) async fn watch(
    ursa: &crate::service::Ursa,
    id: &str,
    kind: Option<JobKind>,
    after_seq: u64,
) -> Result<EventStream, Status> {
    let (job_kind, events) = ursa.watch_job(id, kind, after_seq).await.map_err(status)?;
    let stream = events.map(move |e| e.and_then(|e| event_to_pb(job_kind, e)).map_err(status));
    Ok(Box::pin(stream))
}

pub(super) type EventStream =
    Pin<Box<dyn Stream<Item = Result<pb::JobEvent, Status>> + Send + 'static>>;

#[tonic::async_trait]
impl JobService for GrpcApi {
    async fn create_job(
        &self,
        request: Request<pb::CreateJobRequest>,
    ) -> Result<Response<pb::Job>, Status> {
        let pb::CreateJobRequest { params } = request.into_inner();
        let Some(params) = params.and_then(|p| p.kind) else {
            return Err(status(UrsaError::invalid(
                "params",
                format!(
                    "needs the parameters of one job kind ({})",
                    JobKind::names()
                ),
            )));
        };
        let (_, prefix) = kind_of(&params);
        let job = async { self.ursa.submit_job(spec_from_pb(params)?).await }
            .await
            .map_err(|e| status(e.prefixed(prefix)))?;
        Ok(Response::new(job_to_pb(job).map_err(status)?))
    }

    async fn get_job(
        &self,
        request: Request<pb::GetJobRequest>,
    ) -> Result<Response<pb::Job>, Status> {
        let pb::GetJobRequest { id } = request.into_inner();
        let job = self.ursa.get_job(&id).await.map_err(status)?;
        Ok(Response::new(job_to_pb(job).map_err(status)?))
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
            Ok(known) => kind_from_pb(known),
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
            kind,
        };
        let page = self.ursa.list_jobs(filter, page).await.map_err(status)?;
        Ok(Response::new(pb::ListJobsResponse {
            jobs: page
                .items
                .into_iter()
                .map(job_to_pb)
                .collect::<Result<_, _>>()
                .map_err(status)?,
            next_page_token: page.next_page_token.unwrap_or_default(),
        }))
    }

    async fn cancel_job(
        &self,
        request: Request<pb::CancelJobRequest>,
    ) -> Result<Response<pb::Job>, Status> {
        let pb::CancelJobRequest { id } = request.into_inner();
        let job = self.ursa.cancel_job(&id).await.map_err(status)?;
        Ok(Response::new(job_to_pb(job).map_err(status)?))
    }

    type WatchJobStream = EventStream;

    async fn watch_job(
        &self,
        request: Request<pb::WatchJobRequest>,
    ) -> Result<Response<Self::WatchJobStream>, Status> {
        let pb::WatchJobRequest { id, after_seq } = request.into_inner();
        Ok(Response::new(
            watch(&self.ursa, &id, None, after_seq).await?,
        ))
    }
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
