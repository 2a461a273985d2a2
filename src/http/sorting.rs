//! Sorting sessions over HTTP: which bin each object goes to.

use std::sync::Arc;

use axum::Json;
use axum::body::Bytes;
use axum::extract::rejection::{BytesRejection, QueryRejection};
use axum::extract::{Path, Query, State};
use axum::http::StatusCode;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::{ApiResult, HttpState, body_bytes, parse_json, query};
use crate::model::{BinSummary, SortingSession};
use crate::service::{SortRequest, page_request};

pub(super) fn routes() -> OpenApiRouter<Arc<HttpState>> {
    OpenApiRouter::new()
        .routes(routes!(list_sessions, create_session))
        .routes(routes!(get_session))
}

/// A sorting session as the API shows it: each bin's medoid also as the paths of its
/// picture and thumbnail, so a page or a person can open them.
#[derive(Debug, Serialize, ToSchema)]
pub(crate) struct SessionView {
    #[serde(flatten)]
    session: SortingSession,
    /// The bins again, with their medoids' addresses.
    #[serde(rename = "bins")]
    bin_views: Vec<BinView>,
}

#[derive(Debug, Serialize, ToSchema)]
pub(crate) struct BinView {
    #[serde(flatten)]
    bin: BinSummary,
    /// The medoid picture as uploaded.
    medoid_url: String,
    /// Its thumbnail (`?size=` to choose the side).
    medoid_thumbnail_url: String,
}

impl SessionView {
    pub(crate) fn of(mut session: SortingSession) -> SessionView {
        let bins = std::mem::take(&mut session.bins);
        let bin_views = bins
            .into_iter()
            .map(|bin| BinView {
                medoid_url: super::picture_url(&session.image_set_id, &bin.medoid_image_id),
                medoid_thumbnail_url: super::thumbnail_url(
                    &session.image_set_id,
                    &bin.medoid_image_id,
                    None,
                ),
                bin,
            })
            .collect();
        SessionView { session, bin_views }
    }
}

/// Sorts the objects of an image set into bins (MVEC over their pictures by default).
#[utoipa::path(
    post, path = "/v1/sorting-sessions", tag = "sorting", request_body = SortRequest,
    responses(
        (status = 201, description = "created", body = SessionView),
        super::ErrorAnswers,
    )
)]
async fn create_session(
    State(s): State<Arc<HttpState>>,
    body: Result<Bytes, BytesRejection>,
) -> ApiResult<(StatusCode, Json<SessionView>)> {
    let request: SortRequest = parse_json(&body_bytes(&s, body)?)?;
    let session = s.ursa.create_sorting_session(request).await?;
    Ok((StatusCode::CREATED, Json(SessionView::of(session))))
}

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
struct SessionQuery {
    page_size: Option<usize>,
    page_token: Option<String>,
    /// Only sessions of this image set.
    image_set_id: Option<String>,
}

/// A page of sorting sessions, newest first.
#[derive(Debug, Serialize, ToSchema)]
pub(super) struct SessionList {
    sorting_sessions: Vec<SessionView>,
    #[serde(skip_serializing_if = "Option::is_none")]
    next_page_token: Option<String>,
}

#[utoipa::path(
    get, path = "/v1/sorting-sessions", tag = "sorting", params(SessionQuery),
    responses(
        (status = 200, description = "the answer", body = SessionList),
        super::ErrorAnswers,
    )
)]
async fn list_sessions(
    State(s): State<Arc<HttpState>>,
    q: Result<Query<SessionQuery>, QueryRejection>,
) -> ApiResult<Json<SessionList>> {
    let q = query(q)?;
    let page = page_request(q.page_size, q.page_token.as_deref())?;
    let page = s
        .ursa
        .list_sorting_sessions(q.image_set_id.as_deref(), page)
        .await?;
    Ok(Json(SessionList {
        sorting_sessions: page.items.into_iter().map(SessionView::of).collect(),
        next_page_token: page.next_page_token,
    }))
}

#[utoipa::path(
    get, path = "/v1/sorting-sessions/{id}", tag = "sorting", params(("id" = String, Path)),
    responses(
        (status = 200, description = "the answer", body = SessionView),
        super::ErrorAnswers,
    )
)]
async fn get_session(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
) -> ApiResult<Json<SessionView>> {
    Ok(Json(SessionView::of(
        s.ursa.get_sorting_session(&id).await?,
    )))
}
