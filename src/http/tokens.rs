//! API tokens over HTTP (scope `admin`): list, create (the answer holds the token, once),
//! revoke.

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
use crate::model::ApiToken;
use crate::service::auth::{NewToken, NewTokenRequest};

pub(super) fn routes() -> OpenApiRouter<Arc<HttpState>> {
    OpenApiRouter::new()
        .routes(routes!(list_tokens, create_token))
        .routes(routes!(revoke_token))
}

/// The API tokens, without their secrets.
#[derive(Debug, Serialize, ToSchema)]
pub(super) struct TokenList {
    tokens: Vec<ApiToken>,
}

#[utoipa::path(
    get, path = "/v1/tokens", tag = "tokens",
    responses(
        (status = 200, description = "the answer", body = TokenList),
        super::ErrorAnswers,
    )
)]
async fn list_tokens(State(s): State<Arc<HttpState>>) -> ApiResult<Json<TokenList>> {
    Ok(Json(TokenList {
        tokens: s.ursa.list_tokens().await?,
    }))
}

/// Makes a token: the answer is the only time its secret is shown.
#[utoipa::path(
    post, path = "/v1/tokens", tag = "tokens", request_body = NewTokenRequest,
    responses(
        (status = 201, description = "created", body = NewToken),
        super::ErrorAnswers,
    )
)]
async fn create_token(
    State(s): State<Arc<HttpState>>,
    body: Result<Bytes, BytesRejection>,
) -> ApiResult<(StatusCode, Json<NewToken>)> {
    let request: NewTokenRequest = parse_json(&body_bytes(&s, body)?)?;
    Ok((
        StatusCode::CREATED,
        Json(s.ursa.create_token(request).await?),
    ))
}

#[utoipa::path(
    delete, path = "/v1/tokens/{id}", tag = "tokens", params(("id" = String, Path)),
    responses(
        (status = 204, description = "revoked"),
        super::ErrorAnswers,
    )
)]
async fn revoke_token(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
) -> ApiResult<StatusCode> {
    s.ursa.revoke_token(&id).await?;
    Ok(StatusCode::NO_CONTENT)
}
