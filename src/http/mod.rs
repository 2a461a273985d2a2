//! The HTTP face (axum): JSON and CSV in, JSON out. Each handler converts the request, calls
//! one method of [`Ursa`], and converts the answer; errors map to status codes in one place,
//! [`ApiError`]. Every `/v1` route is registered through `utoipa_axum`'s `routes!`, which
//! puts it in the OpenAPI document as it puts it in the router ([`openapi`]); a test checks
//! that no route is added any other way.

pub(crate) mod auth;
mod datasets;
mod images;
mod jobs;
mod localization;
pub(crate) mod observe;
pub mod openapi;
pub mod origin;
mod sorting;
mod tokens;
mod trajectories;
mod views;

use std::sync::Arc;

use axum::Json;
use axum::Router;
use axum::body::Bytes;
use axum::extract::rejection::{BytesRejection, QueryRejection};
use axum::extract::{DefaultBodyLimit, Query, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

pub(crate) use images::{picture_url, thumbnail_url};

use crate::service::{Readiness, Ursa, UrsaError};

/// Shared state of the handlers.
#[derive(Clone)]
pub struct HttpState {
    pub ursa: Ursa,
    pub max_body_bytes: usize,
    /// Whether the dashboard's cookies are `Secure` (the listener speaks TLS).
    pub secure_cookies: bool,
}

/// How the HTTP face is set up, besides the core it serves.
#[derive(Debug, Clone, Default)]
pub struct HttpOptions {
    pub max_body_bytes: usize,
    /// The web origins allowed besides the server's own ([`origin`]).
    pub origins: origin::Origins,
    pub secure_cookies: bool,
}

/// The whole HTTP API as a router (tests drive it with `oneshot`, `serve` binds it), with
/// no other origin allowed ([`origin`]).
pub fn router(ursa: Ursa, max_body_bytes: usize) -> Router {
    router_with(
        ursa,
        &HttpOptions {
            max_body_bytes,
            ..Default::default()
        },
    )
}

/// The API with the web origins allowed besides the server's own: CORS for them, and
/// writes from any other page refused.
pub fn router_with(ursa: Ursa, options: &HttpOptions) -> Router {
    let guard = options.origins.clone();
    let app = routes(ursa, options).layer(axum::middleware::from_fn(move |req, next| {
        origin::refuse_foreign_writes(guard.clone(), req, next)
    }));
    match options.origins.cors() {
        Some(cors) => app.layer(cors),
        None => app,
    }
}

/// The routes of an `ursa worker` process: health, readiness and metrics (nothing that
/// reads or writes data, so no token), observed like the API's.
pub fn health_router(ursa: Ursa) -> Router {
    let state = Arc::new(HttpState {
        ursa,
        max_body_bytes: 0,
        secure_cookies: false,
    });
    let (routes, _) = OpenApiRouter::new()
        .routes(routes!(healthz))
        .routes(routes!(readyz))
        .routes(routes!(metrics))
        .split_for_parts();
    routes
        .route_layer(axum::middleware::from_fn(observe::tag_route))
        .fallback(|| async { ApiError(UrsaError::not_found("route", "")).into_response() })
        .layer(axum::middleware::from_fn(observe::observe))
        .with_state(state)
}

/// The documented API: every route with its OpenAPI operation, before state and layers.
pub(crate) fn api() -> OpenApiRouter<Arc<HttpState>> {
    OpenApiRouter::with_openapi(openapi::base())
        .routes(routes!(healthz))
        .routes(routes!(readyz))
        .routes(routes!(metrics))
        .merge(datasets::routes())
        .merge(images::routes())
        .merge(jobs::routes())
        .merge(localization::routes())
        .merge(sorting::routes())
        .merge(tokens::routes())
        .merge(trajectories::routes())
        .merge(views::routes())
}

fn routes(ursa: Ursa, options: &HttpOptions) -> Router {
    let state = Arc::new(HttpState {
        ursa,
        max_body_bytes: options.max_body_bytes,
        secure_cookies: options.secure_cookies,
    });
    let (api, mut document) = api().split_for_parts();
    openapi::amend(&mut document);
    api.merge(openapi::routes(document))
        .merge(crate::web::routes())
        .route_layer(axum::middleware::from_fn(observe::tag_route))
        .fallback(|| async { ApiError(UrsaError::not_found("route", "")).into_response() })
        .method_not_allowed_fallback(|method: axum::http::Method| async move {
            error_response(
                StatusCode::METHOD_NOT_ALLOWED,
                "method_not_allowed",
                None,
                format!("{method} is not allowed on this route"),
            )
        })
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            auth::require_token,
        ))
        .layer(axum::middleware::from_fn(limit_uri))
        .layer(DefaultBodyLimit::max(options.max_body_bytes))
        .layer(axum::middleware::from_fn(observe::observe))
        .layer(tower_http::trace::TraceLayer::new_for_http().make_span_with(observe::request_span))
        .layer(tower_http::request_id::PropagateRequestIdLayer::x_request_id())
        .layer(tower_http::request_id::SetRequestIdLayer::x_request_id(
            tower_http::request_id::MakeRequestUuid,
        ))
        .with_state(state)
}

/// The body of every error answer.
#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorBody {
    error: ErrorDetail,
}

#[derive(Debug, Serialize, ToSchema)]
struct ErrorDetail {
    /// `invalid_argument`, `not_found`, `too_large`, `resource_exhausted`, ...
    code: String,
    /// The request field at fault (`k`, `features[2][0]`, `body`), for user errors.
    field: Option<String>,
    message: String,
}

/// The error answers of every operation, described once for the document: a refusal
/// (4xx, naming the field to fix) or a failure of the server (5xx).
#[derive(utoipa::IntoResponses)]
#[allow(dead_code)] // describes `ApiError`'s answers; `ApiError::into_response` writes them
pub(crate) enum ErrorAnswers {
    /// refused: `error.code` says why, `error.field` names the field to fix
    #[response(status = "4XX")]
    Refused(ErrorBody),
    /// the server failed or is overloaded; see `error.message`
    #[response(status = "5XX")]
    Failed(ErrorBody),
}

/// The query of every list: the page (`page_size` up to 1,000, `page_token` from the
/// previous page) and, where the resource has them, filters.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub(crate) struct ListQuery {
    page_size: Option<usize>,
    page_token: Option<String>,
    /// Only runs of this dataset (clusterings).
    dataset_id: Option<String>,
    /// Only runs of this image set (clusterings).
    image_set_id: Option<String>,
}

/// An error on its way to the client: status code plus `{"error": {code, field?, message}}`.
pub struct ApiError(pub UrsaError);

impl From<UrsaError> for ApiError {
    fn from(e: UrsaError) -> Self {
        ApiError(e)
    }
}

/// What an error answers: status, code, the field at fault, and the message a client may
/// see (an internal error's detail goes to the log, not to the client).
pub(crate) struct Answer {
    pub status: StatusCode,
    pub code: &'static str,
    pub field: Option<String>,
    pub message: String,
}

impl ApiError {
    /// The one mapping of core errors to answers, for the API and the dashboard's pages.
    #[deny(clippy::wildcard_enum_match_arm)]
    pub(crate) fn answer(&self) -> Answer {
        let (status, code, field, message) = match &self.0 {
            UrsaError::InvalidArgument { field, message } => (
                StatusCode::BAD_REQUEST,
                "invalid_argument",
                Some(field.clone()),
                message.clone(),
            ),
            UrsaError::NotFound {
                resource: "route", ..
            } => (
                StatusCode::NOT_FOUND,
                "not_found",
                None,
                "no such route".to_string(),
            ),
            UrsaError::NotFound { .. } => {
                (StatusCode::NOT_FOUND, "not_found", None, self.0.to_string())
            }
            UrsaError::TooLarge { .. } => (
                StatusCode::PAYLOAD_TOO_LARGE,
                "too_large",
                None,
                self.0.to_string(),
            ),
            UrsaError::ResourceExhausted { .. } => (
                StatusCode::PAYLOAD_TOO_LARGE,
                "resource_exhausted",
                None,
                self.0.to_string(),
            ),
            UrsaError::DeadlineExceeded { .. } => (
                StatusCode::GATEWAY_TIMEOUT,
                "deadline_exceeded",
                None,
                self.0.to_string(),
            ),
            UrsaError::Cancelled => (StatusCode::CONFLICT, "cancelled", None, self.0.to_string()),
            UrsaError::Unauthenticated(_) => (
                StatusCode::UNAUTHORIZED,
                "unauthenticated",
                None,
                self.0.to_string(),
            ),
            UrsaError::PermissionDenied(_) => (
                StatusCode::FORBIDDEN,
                "permission_denied",
                None,
                self.0.to_string(),
            ),
            UrsaError::Aborted(_) => (
                StatusCode::UNPROCESSABLE_ENTITY,
                "aborted",
                None,
                self.0.to_string(),
            ),
            UrsaError::Unavailable(_) => (
                StatusCode::SERVICE_UNAVAILABLE,
                "unavailable",
                None,
                self.0.to_string(),
            ),
            UrsaError::Internal(detail) => {
                tracing::error!(%detail, "internal error");
                (
                    StatusCode::INTERNAL_SERVER_ERROR,
                    "internal",
                    None,
                    "internal error, see the server log".to_string(),
                )
            }
        };
        Answer {
            status,
            code,
            field,
            message,
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let a = self.answer();
        error_response(a.status, a.code, a.field, a.message)
    }
}

/// The error body every route answers with: `{"error": {code, field?, message}}`.
fn error_response(
    status: StatusCode,
    code: &str,
    field: Option<String>,
    message: String,
) -> Response {
    let body = ErrorBody {
        error: ErrorDetail {
            code: code.to_string(),
            field,
            message,
        },
    };
    (status, Json(body)).into_response()
}

type ApiResult<T> = Result<T, ApiError>;

/// Longest request target (path and query) the API takes. Every route's parameters fit in a
/// few hundred bytes; data goes in bodies, which have their own limit.
pub const MAX_URI_BYTES: usize = 8 << 10;

/// Refuses a request target over [`MAX_URI_BYTES`] with 414 and the usual error body. (Past
/// 64 KiB hyper itself refuses the request line with a bare 414 before any handler runs; that
/// limit is compiled into hyper and cannot carry a body.)
async fn limit_uri(req: axum::extract::Request, next: axum::middleware::Next) -> Response {
    let len = req.uri().path_and_query().map_or(0, |p| p.as_str().len());
    if len > MAX_URI_BYTES {
        return error_response(
            StatusCode::URI_TOO_LONG,
            "uri_too_long",
            Some("uri".into()),
            format!(
                "the request target has {len} bytes, more than the limit of {MAX_URI_BYTES}; \
                 send data in the body"
            ),
        );
    }
    next.run(req).await
}

/// Reads the body, mapping "too large" to 413 with the configured limit.
fn body_bytes(state: &HttpState, body: Result<Bytes, BytesRejection>) -> ApiResult<Bytes> {
    body.map_err(|e| match e {
        BytesRejection::FailedToBufferBody(_) if e.status() == StatusCode::PAYLOAD_TOO_LARGE => {
            ApiError(UrsaError::TooLarge {
                limit: state.max_body_bytes,
            })
        }
        other => ApiError(UrsaError::invalid("body", other.body_text())),
    })
}

/// Parses a JSON body; errors name the field (`features[2][0]`, `k`) or `body`.
fn parse_json<T: DeserializeOwned>(bytes: &[u8]) -> ApiResult<T> {
    Ok(crate::service::parse_json(bytes, "body", "")?)
}

/// Query-string errors as JSON 400s like every other rule (axum's own answer is plain text).
fn query<T>(q: Result<Query<T>, QueryRejection>) -> ApiResult<T> {
    q.map(|Query(v)| v)
        .map_err(|e| ApiError(UrsaError::invalid("query", e.body_text())))
}

fn content_type(headers: &HeaderMap) -> &str {
    headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("application/json")
}

/// What `/healthz` answers: the process is up.
#[derive(Debug, Serialize, ToSchema)]
struct Health {
    status: &'static str,
}

#[utoipa::path(get, path = "/healthz", tag = "health", responses((status = 200, description = "the answer", body = Health)))]
async fn healthz() -> Json<Health> {
    Json(Health { status: "ok" })
}

/// What `/readyz` answers when the store answers and compute is not saturated.
#[derive(Debug, Serialize, ToSchema)]
struct Ready {
    status: &'static str,
    load: Readiness,
}

#[utoipa::path(
    get, path = "/readyz", tag = "health",
    responses(
        (status = 200, description = "the answer", body = Ready),
        (status = 503, description = "not ready", body = ErrorBody),
    )
)]
async fn readyz(State(s): State<Arc<HttpState>>) -> ApiResult<Json<Ready>> {
    let load = s.ursa.ready().await?;
    Ok(Json(Ready {
        status: "ready",
        load,
    }))
}

/// The Prometheus metrics of this process, in the text exposition format (open, as health
/// is: it holds counts and timings, no data).
#[utoipa::path(
    get, path = "/metrics", tag = "health",
    responses((status = 200, description = "Prometheus text format", body = String, content_type = "text/plain")),
)]
async fn metrics(State(s): State<Arc<HttpState>>) -> Response {
    s.ursa.record_gauges().await;
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        crate::telemetry::render(),
    )
        .into_response()
}
