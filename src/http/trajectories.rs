//! Trajectory-learning jobs over HTTP: a typed front door to the `trajectory` and
//! `trajectory-sweep` job kinds.

use std::convert::Infallible;
use std::sync::Arc;

use axum::Json;
use axum::body::Bytes;
use axum::extract::rejection::{BytesRejection, QueryRejection};
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, StatusCode};
use axum::response::sse::{Event, Sse};
use futures::Stream;
use serde::Serialize;
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::jobs::{EventsQuery, events_of};
use super::{ApiResult, HttpState, body_bytes, parse_json};
use crate::model::{JobKind, RunStatus};
use crate::service::TrajectoryRequest;
use crate::service::jobs::JobSpec;
use crate::service::trajectories::{SweepJobView, SweepRequest, TrajectoryJobView};

pub(super) fn routes() -> OpenApiRouter<Arc<HttpState>> {
    OpenApiRouter::new()
        .routes(routes!(create_trajectory_job))
        .routes(routes!(get_trajectory_job, cancel_trajectory_job))
        .routes(routes!(trajectory_events))
        .routes(routes!(create_sweep_job))
        .routes(routes!(get_sweep_job, cancel_sweep_job))
        .routes(routes!(sweep_events))
}

/// A queued job: its id (the path of its resource) and status.
#[derive(Debug, Serialize, ToSchema)]
pub(super) struct Queued {
    id: String,
    status: RunStatus,
}

impl Queued {
    pub(super) fn of(job: &crate::model::Job) -> Queued {
        Queued {
            id: job.id.clone(),
            status: job.status,
        }
    }
}

/// Queues a trajectory-learning job (thesis chapter 7) against the simulated arm.
#[utoipa::path(
    post, path = "/v1/trajectory-jobs", tag = "trajectories", request_body = TrajectoryRequest,
    responses(
        (status = 202, description = "queued", body = Queued),
        super::ErrorAnswers,
    )
)]
async fn create_trajectory_job(
    State(s): State<Arc<HttpState>>,
    body: Result<Bytes, BytesRejection>,
) -> ApiResult<(StatusCode, Json<Queued>)> {
    let request: TrajectoryRequest = parse_json(&body_bytes(&s, body)?)?;
    let job = s.ursa.submit_job(JobSpec::Trajectory(request)).await?;
    let queued = Queued {
        id: job.id,
        status: job.status,
    };
    Ok((StatusCode::ACCEPTED, Json(queued)))
}

#[utoipa::path(
    get, path = "/v1/trajectory-jobs/{id}", tag = "trajectories", params(("id" = String, Path)),
    responses(
        (status = 200, description = "the answer", body = TrajectoryJobView),
        super::ErrorAnswers,
    )
)]
async fn get_trajectory_job(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
) -> ApiResult<Json<TrajectoryJobView>> {
    Ok(Json(s.ursa.get_trajectory_job(&id).await?))
}

/// Cancels a trajectory job (at its next iteration when running).
#[utoipa::path(
    delete, path = "/v1/trajectory-jobs/{id}", tag = "trajectories", params(("id" = String, Path)),
    responses(
        (status = 200, description = "the answer", body = TrajectoryJobView),
        super::ErrorAnswers,
    )
)]
async fn cancel_trajectory_job(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
) -> ApiResult<Json<TrajectoryJobView>> {
    Ok(Json(s.ursa.cancel_trajectory_job(&id).await?))
}

/// A trajectory job's events over SSE (an `iteration` event per learning iteration).
#[utoipa::path(
    get, path = "/v1/trajectory-jobs/{id}/events", tag = "trajectories",
    params(("id" = String, Path), EventsQuery,
        ("Last-Event-ID" = Option<String>, Header, description = "the last event id seen")),
    responses(
        (status = 200, description = "the answer", content_type = "text/event-stream", body = super::openapi::SseEvent),
        super::ErrorAnswers,
    )
)]
async fn trajectory_events(
    state: State<Arc<HttpState>>,
    id: Path<String>,
    headers: HeaderMap,
    q: Result<Query<EventsQuery>, QueryRejection>,
) -> ApiResult<Sse<impl Stream<Item = Result<Event, Infallible>>>> {
    events_of(state, id, headers, q, Some(JobKind::Trajectory)).await
}

/// Queues a sweep: the request learned at every combination of the grid (Table 7.1).
#[utoipa::path(
    post, path = "/v1/trajectory-sweeps", tag = "trajectories", request_body = SweepRequest,
    responses(
        (status = 202, description = "queued", body = Queued),
        super::ErrorAnswers,
    )
)]
async fn create_sweep_job(
    State(s): State<Arc<HttpState>>,
    body: Result<Bytes, BytesRejection>,
) -> ApiResult<(StatusCode, Json<Queued>)> {
    let request: SweepRequest = parse_json(&body_bytes(&s, body)?)?;
    let job = s.ursa.submit_job(JobSpec::TrajectorySweep(request)).await?;
    let queued = Queued {
        id: job.id,
        status: job.status,
    };
    Ok((StatusCode::ACCEPTED, Json(queued)))
}

#[utoipa::path(
    get, path = "/v1/trajectory-sweeps/{id}", tag = "trajectories", params(("id" = String, Path)),
    responses(
        (status = 200, description = "the answer", body = SweepJobView),
        super::ErrorAnswers,
    )
)]
async fn get_sweep_job(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
) -> ApiResult<Json<SweepJobView>> {
    Ok(Json(s.ursa.get_sweep_job(&id).await?))
}

#[utoipa::path(
    delete, path = "/v1/trajectory-sweeps/{id}", tag = "trajectories", params(("id" = String, Path)),
    responses(
        (status = 200, description = "the answer", body = SweepJobView),
        super::ErrorAnswers,
    )
)]
async fn cancel_sweep_job(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
) -> ApiResult<Json<SweepJobView>> {
    Ok(Json(s.ursa.cancel_sweep_job(&id).await?))
}

/// A sweep's events over SSE (a `row` event per finished combination).
#[utoipa::path(
    get, path = "/v1/trajectory-sweeps/{id}/events", tag = "trajectories",
    params(("id" = String, Path), EventsQuery,
        ("Last-Event-ID" = Option<String>, Header, description = "the last event id seen")),
    responses(
        (status = 200, description = "the answer", content_type = "text/event-stream", body = super::openapi::SseEvent),
        super::ErrorAnswers,
    )
)]
async fn sweep_events(
    state: State<Arc<HttpState>>,
    id: Path<String>,
    headers: HeaderMap,
    q: Result<Query<EventsQuery>, QueryRejection>,
) -> ApiResult<Sse<impl Stream<Item = Result<Event, Infallible>>>> {
    events_of(state, id, headers, q, Some(JobKind::TrajectorySweep)).await
}
