//! Camera poses and semantic view selection over HTTP: training scorers (the `view-scorer`
//! job kind), listing them, and scoring candidate poses with one.

use std::sync::Arc;

use axum::Json;
use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use serde::Serialize;
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::{ApiResult, HttpState, body_bytes, parse_json};
use crate::model::{Job, ViewScorerInfo};
use crate::service::jobs::JobSpec;
use crate::service::view_selection::{ViewScoreAnswer, ViewScoreRequest, ViewScorerRequest};
use crate::service::views::{CameraPoses, CameraPosesRequest};

pub(super) fn routes() -> OpenApiRouter<Arc<HttpState>> {
    OpenApiRouter::new()
        .routes(routes!(list_view_scorers, create_view_scorer))
        .routes(routes!(get_view_scorer))
        .routes(routes!(score_views))
        .routes(routes!(camera_poses))
}

/// Queues the cross-validated training of a view scorer; answers the job, whose result
/// names the scorer.
#[utoipa::path(
    post, path = "/v1/view-scorers", tag = "views", request_body = ViewScorerRequest,
    responses(
        (status = 202, description = "queued", body = Job),
        super::ErrorAnswers,
    )
)]
async fn create_view_scorer(
    State(s): State<Arc<HttpState>>,
    body: Result<Bytes, BytesRejection>,
) -> ApiResult<(StatusCode, Json<Job>)> {
    let request: ViewScorerRequest = parse_json(&body_bytes(&s, body)?)?;
    let job = s.ursa.submit_job(JobSpec::ViewScorer(request)).await?;
    Ok((StatusCode::ACCEPTED, Json(job)))
}

/// The trained view scorers.
#[derive(Debug, Serialize, ToSchema)]
pub(super) struct ScorerList {
    scorers: Vec<ViewScorerInfo>,
}

#[utoipa::path(
    get, path = "/v1/view-scorers", tag = "views",
    responses(
        (status = 200, description = "the answer", body = ScorerList),
    )
)]
async fn list_view_scorers(State(s): State<Arc<HttpState>>) -> ApiResult<Json<ScorerList>> {
    Ok(Json(ScorerList {
        scorers: s.ursa.list_view_scorers().await?,
    }))
}

#[utoipa::path(
    get, path = "/v1/view-scorers/{name}", tag = "views", params(("name" = String, Path)),
    responses(
        (status = 200, description = "the answer", body = ViewScorerInfo),
        super::ErrorAnswers,
    )
)]
async fn get_view_scorer(
    State(s): State<Arc<HttpState>>,
    Path(name): Path<String>,
) -> ApiResult<Json<ViewScorerInfo>> {
    Ok(Json(s.ursa.get_view_scorer(&name).await?))
}

/// Scores candidate camera poses for a reference picture with a trained scorer.
#[utoipa::path(
    post, path = "/v1/view-scores", tag = "views", request_body = ViewScoreRequest,
    responses(
        (status = 200, description = "the answer", body = ViewScoreAnswer),
        super::ErrorAnswers,
    )
)]
async fn score_views(
    State(s): State<Arc<HttpState>>,
    body: Result<Bytes, BytesRejection>,
) -> ApiResult<Json<ViewScoreAnswer>> {
    let request: ViewScoreRequest = parse_json(&body_bytes(&s, body)?)?;
    Ok(Json(s.ursa.score_views(request).await?))
}

/// Camera poses on the half-sphere around an object, and with a robot whether its flange
/// can reach them.
#[utoipa::path(
    post, path = "/v1/camera-poses", tag = "views", request_body = CameraPosesRequest,
    responses(
        (status = 200, description = "the answer", body = CameraPoses),
        super::ErrorAnswers,
    )
)]
async fn camera_poses(
    State(s): State<Arc<HttpState>>,
    body: Result<Bytes, BytesRejection>,
) -> ApiResult<Json<CameraPoses>> {
    let request: CameraPosesRequest = parse_json(&body_bytes(&s, body)?)?;
    Ok(Json(s.ursa.camera_poses(request).await?))
}
