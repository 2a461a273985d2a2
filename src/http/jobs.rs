//! Background jobs over HTTP: create, list, get, cancel, and watch with Server-Sent Events.
//!
//! `GET /v1/jobs/{id}/events` replays the job's event log after `Last-Event-ID` (or
//! `?after=`) and then streams new events; each SSE event's id is its sequence number, so a
//! client that reconnects with the standard `Last-Event-ID` header misses nothing. The stream
//! ends after the job's final status event.

use std::convert::Infallible;
use std::sync::Arc;

use axum::body::Bytes;
use axum::extract::rejection::{BytesRejection, QueryRejection};
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::routing::{get, post};
use axum::{Json, Router};
use futures::{Stream, StreamExt};
use serde::Deserialize;
use serde_json::json;

use super::{ApiResult, HttpState, body_bytes, parse_json, query};
use crate::model::{JobKind, RunStatus};
use crate::service::{UrsaError, page_request};
use crate::store::JobFilter;

pub(super) fn routes() -> Router<Arc<HttpState>> {
    Router::new()
        .route("/v1/jobs", get(list_jobs).post(create_job))
        .route("/v1/jobs/{id}", get(get_job))
        .route("/v1/jobs/{id}/cancel", post(cancel_job))
        .route("/v1/jobs/{id}/events", get(job_events))
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct NewJob {
    kind: String,
    #[serde(default)]
    params: serde_json::Value,
}

async fn create_job(
    State(s): State<Arc<HttpState>>,
    body: Result<Bytes, BytesRejection>,
) -> ApiResult<(StatusCode, Json<serde_json::Value>)> {
    let NewJob { kind, params } = parse_json(&body_bytes(&s, body)?)?;
    let job = s.ursa.create_job(&kind, params).await?;
    Ok((StatusCode::ACCEPTED, Json(json!(job))))
}

#[derive(Debug, Deserialize)]
struct JobQuery {
    page_size: Option<usize>,
    page_token: Option<String>,
    status: Option<String>,
    kind: Option<String>,
}

async fn list_jobs(
    State(s): State<Arc<HttpState>>,
    q: Result<Query<JobQuery>, QueryRejection>,
) -> ApiResult<Json<serde_json::Value>> {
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
    Ok(Json(
        json!({"jobs": page.items, "next_page_token": page.next_page_token}),
    ))
}

async fn get_job(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
) -> ApiResult<Json<serde_json::Value>> {
    Ok(Json(json!(s.ursa.get_job(&id).await?)))
}

async fn cancel_job(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
) -> ApiResult<Json<serde_json::Value>> {
    Ok(Json(json!(s.ursa.cancel_job(&id).await?)))
}

#[derive(Debug, Deserialize)]
pub(super) struct EventsQuery {
    after: Option<u64>,
}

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
