//! Trajectory-learning jobs over HTTP: a typed front door to the `trajectory` job kind.

use std::sync::Arc;

use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::routing::get;
use axum::{Json, Router};
use serde_json::json;

use super::{ApiResult, HttpState, body_bytes, parse_json};
use crate::model::JobKind;
use crate::service::TrajectoryRequest;
use crate::service::jobs::JobSpec;
use crate::service::trajectories::{SweepJobView, SweepRequest, TrajectoryJobView};

pub(super) fn routes() -> Router<Arc<HttpState>> {
    Router::new()
        .route(
            "/v1/trajectory-jobs",
            axum::routing::post(create_trajectory_job),
        )
        .route(
            "/v1/trajectory-jobs/{id}",
            get(get_trajectory_job).delete(cancel_trajectory_job),
        )
        .route(
            "/v1/trajectory-jobs/{id}/events",
            get(|state, id, headers, q| async move {
                super::jobs::events_of(state, id, headers, q, Some(JobKind::Trajectory)).await
            }),
        )
        .route(
            "/v1/trajectory-sweeps",
            axum::routing::post(create_sweep_job),
        )
        .route(
            "/v1/trajectory-sweeps/{id}",
            get(get_sweep_job).delete(cancel_sweep_job),
        )
        .route(
            "/v1/trajectory-sweeps/{id}/events",
            get(|state, id, headers, q| async move {
                super::jobs::events_of(state, id, headers, q, Some(JobKind::TrajectorySweep)).await
            }),
        )
}

async fn create_sweep_job(
    State(s): State<Arc<HttpState>>,
    body: Result<Bytes, BytesRejection>,
) -> ApiResult<(StatusCode, Json<serde_json::Value>)> {
    let request: SweepRequest = parse_json(&body_bytes(&s, body)?)?;
    let job = s.ursa.submit_job(JobSpec::TrajectorySweep(request)).await?;
    Ok((
        StatusCode::ACCEPTED,
        Json(json!({"id": job.id, "status": job.status})),
    ))
}

async fn get_sweep_job(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
) -> ApiResult<Json<SweepJobView>> {
    Ok(Json(s.ursa.get_sweep_job(&id).await?))
}

async fn cancel_sweep_job(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
) -> ApiResult<Json<SweepJobView>> {
    Ok(Json(s.ursa.cancel_sweep_job(&id).await?))
}

async fn create_trajectory_job(
    State(s): State<Arc<HttpState>>,
    body: Result<Bytes, BytesRejection>,
) -> ApiResult<(StatusCode, Json<serde_json::Value>)> {
    let request: TrajectoryRequest = parse_json(&body_bytes(&s, body)?)?;
    let job = s.ursa.submit_job(JobSpec::Trajectory(request)).await?;
    Ok((
        StatusCode::ACCEPTED,
        Json(json!({"id": job.id, "status": job.status})),
    ))
}

async fn get_trajectory_job(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
) -> ApiResult<Json<TrajectoryJobView>> {
    Ok(Json(s.ursa.get_trajectory_job(&id).await?))
}

async fn cancel_trajectory_job(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
) -> ApiResult<Json<TrajectoryJobView>> {
    Ok(Json(s.ursa.cancel_trajectory_job(&id).await?))
}
