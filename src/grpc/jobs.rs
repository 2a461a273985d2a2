//! gRPC face of the background jobs; `WatchJob` streams the same events as the SSE endpoint.

use std::pin::Pin;

use futures::{Stream, StreamExt};
use tonic::{Request, Response, Status};

use super::{GrpcApi, non_empty, pb, status};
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
        let events = self
            .ursa
            .watch_job(&id, None, after_seq)
            .await
            .map_err(status)?;
        let stream = events.map(|e| e.map(event_to_pb).map_err(status));
        Ok(Response::new(Box::pin(stream)))
    }
}
