//! Sorting sessions over HTTP: which bin each object goes to.

use std::sync::Arc;

use axum::body::Bytes;
use axum::extract::rejection::{BytesRejection, QueryRejection};
use axum::extract::{Path, Query, State};
use axum::http::StatusCode;
use axum::routing::get;
use axum::{Json, Router};
use serde::Deserialize;
use serde_json::json;

use super::{ApiResult, HttpState, body_bytes, parse_json, query};
use crate::model::SortingSession;
use crate::service::{SortRequest, page_request};

pub(super) fn routes() -> Router<Arc<HttpState>> {
    Router::new()
        .route(
            "/v1/sorting-sessions",
            get(list_sessions).post(create_session),
        )
        .route("/v1/sorting-sessions/{id}", get(get_session))
}

async fn create_session(
    State(s): State<Arc<HttpState>>,
    body: Result<Bytes, BytesRejection>,
) -> ApiResult<(StatusCode, Json<serde_json::Value>)> {
    let request: SortRequest = parse_json(&body_bytes(&s, body)?)?;
    let session = s.ursa.create_sorting_session(request).await?;
    Ok((StatusCode::CREATED, Json(session_json(&session))))
}

/// A session as JSON, each bin's medoid also as the paths of its picture and thumbnail, so
/// a page or a person can open them.
fn session_json(session: &SortingSession) -> serde_json::Value {
    let mut v = json!(session);
    if let Some(bins) = v["bins"].as_array_mut() {
        for b in bins {
            let id = b["medoid_image_id"].as_str().unwrap_or_default();
            let picture = format!("/v1/image-sets/{}/images/{id}", session.image_set_id);
            b["medoid_thumbnail_url"] = json!(format!("{picture}/thumbnail"));
            b["medoid_url"] = json!(picture);
        }
    }
    v
}

#[derive(Debug, Deserialize)]
struct SessionQuery {
    page_size: Option<usize>,
    page_token: Option<String>,
    image_set_id: Option<String>,
}

async fn list_sessions(
    State(s): State<Arc<HttpState>>,
    q: Result<Query<SessionQuery>, QueryRejection>,
) -> ApiResult<Json<serde_json::Value>> {
    let q = query(q)?;
    let page = page_request(q.page_size, q.page_token.as_deref())?;
    let page = s
        .ursa
        .list_sorting_sessions(q.image_set_id.as_deref(), page)
        .await?;
    let sessions: Vec<serde_json::Value> = page.items.iter().map(session_json).collect();
    Ok(Json(
        json!({"sorting_sessions": sessions, "next_page_token": page.next_page_token}),
    ))
}

async fn get_session(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
) -> ApiResult<Json<serde_json::Value>> {
    Ok(Json(session_json(&s.ursa.get_sorting_session(&id).await?)))
}
