//! Background jobs over HTTP: create, list, get, cancel, and watch with Server-Sent Events.
//!
//! `GET /v1/jobs/{id}/events` replays the job's event log after `Last-Event-ID` (or
//! `?after=`) and then streams new events; each SSE event's id is its sequence number, so a
//! client that reconnects with the standard `Last-Event-ID` header misses nothing. The stream
//! ends after the job's final status event.

use std::convert::Infallible;
use std::sync::Arc;

use axum::Json;
use axum::body::Bytes;
use axum::extract::rejection::{BytesRejection, QueryRejection};
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use futures::{Stream, StreamExt};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::{ApiResult, HttpState, body_bytes, parse_json, query};
use crate::model::{Job, JobKind, RunStatus};
use crate::service::{UrsaError, page_request};
use crate::store::JobFilter;

pub(super) fn routes() -> OpenApiRouter<Arc<HttpState>> {
    OpenApiRouter::new()
        .routes(routes!(list_jobs, create_job))
        .routes(routes!(get_job))
        .routes(routes!(cancel_job))
        .routes(routes!(job_events))
}

/// A job to queue: its kind and the parameters that kind takes (the body of the kind's own
/// route, e.g. a `ClusterRequest` for `clustering`).
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
struct NewJob {
    /// features, clustering, sorting, evaluation, trajectory, trajectory-sweep,
    /// view-scores or view-scorer.
    kind: String,
    #[serde(default)]
    #[schema(value_type = Object)]
    params: serde_json::Value,
}

/// Queues a job; it runs when a worker slot is free. Watch it with `GET /v1/jobs/{id}/events`.
#[utoipa::path(
    post, path = "/v1/jobs", tag = "jobs", request_body = NewJob,
    responses(
        (status = 202, description = "queued", body = Job),
        super::ErrorAnswers,
    )
)]
async fn create_job(
    State(s): State<Arc<HttpState>>,
    body: Result<Bytes, BytesRejection>,
) -> ApiResult<(StatusCode, Json<Job>)> {
    let NewJob { kind, params } = parse_json(&body_bytes(&s, body)?)?;
    let job = s.ursa.create_job(&kind, params).await?;
    Ok((StatusCode::ACCEPTED, Json(job)))
}

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
struct JobQuery {
    page_size: Option<usize>,
    page_token: Option<String>,
    /// queued, running, finished, failed, cancelled or interrupted.
    status: Option<String>,
    /// Only jobs of this kind.
    kind: Option<String>,
}

/// A page of jobs, newest first.
#[derive(Debug, Serialize, ToSchema)]
pub(super) struct JobList {
    jobs: Vec<Job>,
    #[serde(skip_serializing_if = "Option::is_none")]
    next_page_token: Option<String>,
}

#[utoipa::path(
    get, path = "/v1/jobs", tag = "jobs", params(JobQuery),
    responses(
        (status = 200, description = "the answer", body = JobList),
        super::ErrorAnswers,
    )
)]
async fn list_jobs(
    State(s): State<Arc<HttpState>>,
    q: Result<Query<JobQuery>, QueryRejection>,
) -> ApiResult<Json<JobList>> {
    let q = query(q)?;
    let status = q
        .status
        .as_deref()
        .map(|name| {
            RunStatus::parse(name)
                .ok_or_else(|| UrsaError::invalid("status", format!("unknown status '{name}'")))
        })
        .transpose()?;
    let page = page_request(q.page_size, q.page_token.as_deref())?;
    let kind = q
        .kind
        .as_deref()
        .map(|name| {
            JobKind::parse(name).ok_or_else(|| {
                UrsaError::invalid(
                    "kind",
                    format!(
                        "unknown job kind '{name}', expected one of {}",
                        JobKind::names()
                    ),
                )
            })
        })
        .transpose()?;
    let filter = JobFilter { status, kind };
    let page = s.ursa.list_jobs(filter, page).await?;
    Ok(Json(JobList {
        jobs: page.items,
        next_page_token: page.next_page_token,
    }))
}

#[utoipa::path(
    get, path = "/v1/jobs/{id}", tag = "jobs", params(("id" = String, Path)),
    responses(
        (status = 200, description = "the answer", body = Job),
        super::ErrorAnswers,
    )
)]
async fn get_job(State(s): State<Arc<HttpState>>, Path(id): Path<String>) -> ApiResult<Json<Job>> {
    Ok(Json(s.ursa.get_job(&id).await?))
}

/// Asks a job to stop: a queued job is cancelled at once, a running one at its next
/// checkpoint.
#[utoipa::path(
    post, path = "/v1/jobs/{id}/cancel", tag = "jobs", params(("id" = String, Path)),
    responses(
        (status = 200, description = "the answer", body = Job),
        super::ErrorAnswers,
    )
)]
async fn cancel_job(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
) -> ApiResult<Json<Job>> {
    Ok(Json(s.ursa.cancel_job(&id).await?))
}

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub(super) struct EventsQuery {
    /// Replay the events after this sequence number (the `Last-Event-ID` header wins).
    after: Option<u64>,
}

/// The job's events as Server-Sent Events: the log after `Last-Event-ID` (or `?after=`),
/// then new ones as they happen, until the final status event. Each event's `data` is a
/// `JobEvent`.
#[utoipa::path(
    get, path = "/v1/jobs/{id}/events", tag = "jobs",
    params(("id" = String, Path), EventsQuery,
        ("Last-Event-ID" = Option<String>, Header, description = "the last event id seen")),
    responses(
        (status = 200, description = "the answer", content_type = "text/event-stream", body = super::openapi::SseEvent),
        super::ErrorAnswers,
    )
)]
pub(super) async fn job_events(
    state: State<Arc<HttpState>>,
    id: Path<String>,
    headers: HeaderMap,
    q: Result<Query<EventsQuery>, QueryRejection>,
) -> ApiResult<Sse<impl Stream<Item = Result<Event, Infallible>>>> {
    events_of(state, id, headers, q, None).await
}

/// The events of a job over SSE; with `kind`, only of a job of that kind.
pub(super) async fn events_of(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
    headers: HeaderMap,
    q: Result<Query<EventsQuery>, QueryRejection>,
    kind: Option<JobKind>,
) -> ApiResult<Sse<impl Stream<Item = Result<Event, Infallible>>>> {
    let q = query(q)?;
    let after = match headers.get("last-event-id") {
        Some(v) => v
            .to_str()
            .ok()
            .and_then(|v| v.trim().parse::<u64>().ok())
            .ok_or_else(|| UrsaError::invalid("Last-Event-ID", "must be an event id"))?,
        None => q.after.unwrap_or(0),
    };
    let (_, events) = s.ursa.watch_job(&id, kind, after).await?;
    let stream = events.map(|item| {
        Ok(match item {
            Ok(e) => Event::default()
                .id(e.seq.to_string())
                .event(e.kind.clone())
                .json_data(&e)
                .unwrap_or_else(|_| Event::default().comment("unserialisable event")),
            Err(e) => Event::default().event("error").data(e.to_string()),
        })
    });
    Ok(Sse::new(stream).keep_alive(KeepAlive::default()))
}
