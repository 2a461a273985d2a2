//! Semantic view selection over HTTP: training scorers (the `view-scorer` job kind), listing
//! them, and scoring candidate poses with one.

use std::sync::Arc;

use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::routing::{get, post};
use axum::{Json, Router};
use serde_json::json;

use super::{ApiResult, HttpState, body_bytes, parse_json};
use crate::service::jobs::JobSpec;
use crate::service::view_selection::{ViewScoreAnswer, ViewScoreRequest, ViewScorerRequest};

pub(super) fn routes() -> Router<Arc<HttpState>> {
    Router::new()
        .route(
            "/v1/view-scorers",
            get(list_view_scorers).post(create_view_scorer),
        )
        .route("/v1/view-scorers/{name}", get(get_view_scorer))
        .route("/v1/view-scores", post(score_views))
}

/// Queues the cross-validated training; answers the job (202), whose result names the scorer.
async fn create_view_scorer(
    State(s): State<Arc<HttpState>>,
    body: Result<Bytes, BytesRejection>,
) -> ApiResult<(StatusCode, Json<serde_json::Value>)> {
    let request: ViewScorerRequest = parse_json(&body_bytes(&s, body)?)?;
    let job = s.ursa.submit_job(JobSpec::ViewScorer(request)).await?;
    Ok((StatusCode::ACCEPTED, Json(json!(job))))
}

async fn list_view_scorers(State(s): State<Arc<HttpState>>) -> ApiResult<Json<serde_json::Value>> {
    Ok(Json(json!({"scorers": s.ursa.list_view_scorers().await?})))
}

async fn get_view_scorer(
    State(s): State<Arc<HttpState>>,
    Path(name): Path<String>,
) -> ApiResult<Json<serde_json::Value>> {
    Ok(Json(json!(s.ursa.get_view_scorer(&name).await?)))
}

async fn score_views(
    State(s): State<Arc<HttpState>>,
    body: Result<Bytes, BytesRejection>,
) -> ApiResult<Json<ViewScoreAnswer>> {
    let request: ViewScoreRequest = parse_json(&body_bytes(&s, body)?)?;
    Ok(Json(s.ursa.score_views(request).await?))
}
