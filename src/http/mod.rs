//! The HTTP face (axum): JSON and CSV in, JSON out. Each handler converts the request, calls
//! one method of [`Ursa`], and converts the answer; errors map to status codes in one place,
//! [`ApiError`].

mod jobs;
pub mod origin;
mod sorting;
mod trajectories;
mod views;

use std::sync::Arc;

use axum::body::Bytes;
use axum::extract::multipart::{Multipart, MultipartRejection};
use axum::extract::rejection::{BytesRejection, QueryRejection};
use axum::extract::{DefaultBodyLimit, Path, Query, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use serde::Deserialize;
use serde::de::DeserializeOwned;
use serde_json::json;

use crate::model::ImageMetadata;
use crate::service::{
    ClusterRequest, NewDataset, UploadedImage, Ursa, UrsaError, page_request, parse_csv,
    parse_metadata,
};
use crate::store::RunFilter;

/// Shared state of the handlers.
#[derive(Clone)]
pub struct HttpState {
    pub ursa: Ursa,
    pub max_body_bytes: usize,
}

/// The whole HTTP API as a router (tests drive it with `oneshot`, `serve` binds it), with
/// no other origin allowed ([`origin`]).
pub fn router(ursa: Ursa, max_body_bytes: usize) -> Router {
    router_with(ursa, max_body_bytes, &origin::Origins::default())
}

/// The API with the web origins allowed besides the server's own: CORS for them, and
/// writes from any other page refused.
pub fn router_with(ursa: Ursa, max_body_bytes: usize, origins: &origin::Origins) -> Router {
    let guard = origins.clone();
    let app = routes(ursa, max_body_bytes).layer(axum::middleware::from_fn(move |req, next| {
        origin::refuse_foreign_writes(guard.clone(), req, next)
    }));
    match origins.cors() {
        Some(cors) => app.layer(cors),
        None => app,
    }
}

fn routes(ursa: Ursa, max_body_bytes: usize) -> Router {
    let state = Arc::new(HttpState {
        ursa,
        max_body_bytes,
    });
    Router::new()
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/v1/datasets", get(list_datasets).post(create_dataset))
        .route("/v1/datasets/{id}", get(get_dataset).delete(delete_dataset))
        .route(
            "/v1/clusterings",
            get(list_clusterings).post(create_clustering),
        )
        .route("/v1/clusterings/{id}", get(get_clustering))
        .route(
            "/v1/clusterings/{id}/assign",
            axum::routing::post(assign_to_clustering),
        )
        .route("/v1/clusterings/{id}/embedding", get(clustering_embedding))
        .route(
            "/v1/image-sets",
            get(list_image_sets).post(create_image_set),
        )
        .route(
            "/v1/image-sets/{id}",
            get(get_image_set).delete(delete_image_set),
        )
        .route(
            "/v1/image-sets/{id}/images",
            axum::routing::post(add_images),
        )
        .route(
            "/v1/image-sets/{id}/images/{image_id}",
            get(get_image_bytes),
        )
        .route(
            "/v1/image-sets/{id}/images/{image_id}/thumbnail",
            get(get_thumbnail),
        )
        .merge(jobs::routes())
        .merge(sorting::routes())
        .merge(trajectories::routes())
        .merge(views::routes())
        .route("/v1/camera-poses", axum::routing::post(camera_poses))
        .route("/v1/models", get(list_models))
        .route("/v1/models/{name}", get(get_model))
        .fallback(|| async { ApiError(UrsaError::not_found("route", "")).into_response() })
        .method_not_allowed_fallback(|method: axum::http::Method| async move {
            error_response(
                StatusCode::METHOD_NOT_ALLOWED,
                "method_not_allowed",
                None,
                format!("{method} is not allowed on this route"),
            )
        })
        .layer(axum::middleware::from_fn(limit_uri))
        .layer(DefaultBodyLimit::max(max_body_bytes))
        .layer(tower_http::trace::TraceLayer::new_for_http())
        .with_state(state)
}

/// An error on its way to the client: status code plus `{"error": {code, field?, message}}`.
pub struct ApiError(pub UrsaError);

impl From<UrsaError> for ApiError {
    fn from(e: UrsaError) -> Self {
        ApiError(e)
    }
}

impl IntoResponse for ApiError {
    #[deny(clippy::wildcard_enum_match_arm)]
    fn into_response(self) -> Response {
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
        error_response(status, code, field, message)
    }
}

/// The error body every route answers with: `{"error": {code, field?, message}}`.
fn error_response(
    status: StatusCode,
    code: &str,
    field: Option<String>,
    message: String,
) -> Response {
    let body = json!({"error": {"code": code, "field": field, "message": message}});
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

async fn healthz() -> Json<serde_json::Value> {
    Json(json!({"status": "ok"}))
}

async fn readyz(State(s): State<Arc<HttpState>>) -> ApiResult<Json<serde_json::Value>> {
    let load = s.ursa.ready().await?;
    Ok(Json(json!({"status": "ready", "load": load})))
}

#[derive(Debug, Deserialize)]
struct UploadQuery {
    name: Option<String>,
}

async fn create_dataset(
    State(s): State<Arc<HttpState>>,
    q: Result<Query<UploadQuery>, QueryRejection>,
    headers: HeaderMap,
    body: Result<Bytes, BytesRejection>,
) -> ApiResult<(StatusCode, Json<serde_json::Value>)> {
    let q = query(q)?;
    let bytes = body_bytes(&s, body)?;
    let ctype = content_type(&headers);
    let upload: NewDataset = if ctype.starts_with("text/csv") {
        parse_csv(&bytes, q.name)?
    } else if ctype.starts_with("application/json") {
        let mut upload: NewDataset = parse_json(&bytes)?;
        upload.name = upload.name.or(q.name);
        upload
    } else {
        return Err(UrsaError::invalid(
            "content-type",
            format!("'{ctype}' is not supported: send application/json or text/csv"),
        )
        .into());
    };
    let meta = s.ursa.create_dataset(upload).await?;
    Ok((
        StatusCode::CREATED,
        Json(serde_json::to_value(meta).expect("meta serialises")),
    ))
}

#[derive(Debug, Deserialize)]
struct ListQuery {
    page_size: Option<usize>,
    page_token: Option<String>,
    dataset_id: Option<String>,
    image_set_id: Option<String>,
}

async fn list_datasets(
    State(s): State<Arc<HttpState>>,
    q: Result<Query<ListQuery>, QueryRejection>,
) -> ApiResult<Json<serde_json::Value>> {
    let q = query(q)?;
    let page = s
        .ursa
        .list_datasets(page_request(q.page_size, q.page_token.as_deref())?)
        .await?;
    Ok(Json(
        json!({"datasets": page.items, "next_page_token": page.next_page_token}),
    ))
}

#[derive(Debug, Deserialize)]
struct GetDatasetQuery {
    #[serde(default)]
    include_data: bool,
}

async fn get_dataset(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
    q: Result<Query<GetDatasetQuery>, QueryRejection>,
) -> ApiResult<Json<serde_json::Value>> {
    let q = query(q)?;
    if !q.include_data {
        return Ok(Json(
            serde_json::to_value(s.ursa.get_dataset_meta(&id).await?).expect("meta serialises"),
        ));
    }
    let d = s.ursa.get_dataset(&id).await?;
    let mut body = serde_json::to_value(&d.meta).expect("meta serialises");
    let rows: Vec<&[f64]> = d.features.chunks(d.meta.n_features).collect();
    body["features"] = json!(rows);
    body["labels"] = json!(d.labels);
    body["object_ids"] = json!(d.object_ids);
    Ok(Json(body))
}

async fn delete_dataset(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
) -> ApiResult<StatusCode> {
    s.ursa.delete_dataset(&id).await?;
    Ok(StatusCode::NO_CONTENT)
}

async fn create_clustering(
    State(s): State<Arc<HttpState>>,
    body: Result<Bytes, BytesRejection>,
) -> ApiResult<(StatusCode, Json<serde_json::Value>)> {
    let request: ClusterRequest = parse_json(&body_bytes(&s, body)?)?;
    let run = s.ursa.create_clustering(request).await?;
    Ok((
        StatusCode::CREATED,
        Json(serde_json::to_value(run).expect("run serialises")),
    ))
}

async fn get_clustering(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
) -> ApiResult<Json<serde_json::Value>> {
    Ok(Json(
        serde_json::to_value(s.ursa.get_clustering(&id).await?).expect("run serialises"),
    ))
}

async fn list_clusterings(
    State(s): State<Arc<HttpState>>,
    q: Result<Query<ListQuery>, QueryRejection>,
) -> ApiResult<Json<serde_json::Value>> {
    let q = query(q)?;
    let page = page_request(q.page_size, q.page_token.as_deref())?;
    let page = s
        .ursa
        .list_clusterings(
            RunFilter {
                dataset_id: q.dataset_id,
                image_set_id: q.image_set_id,
            },
            page,
        )
        .await?;
    Ok(Json(
        json!({"clusterings": page.items, "next_page_token": page.next_page_token}),
    ))
}

/// The parts of an image upload: `image` files (in order), an optional `name`, an optional
/// `metadata` JSON array aligned with the images.
struct ImageUpload {
    name: Option<String>,
    files: Vec<UploadedImage>,
    metadata: Option<Vec<ImageMetadata>>,
}

async fn read_image_upload(
    state: &HttpState,
    form: Result<Multipart, MultipartRejection>,
) -> ApiResult<ImageUpload> {
    let mut form = form.map_err(|e| ApiError(UrsaError::invalid("content-type", e.body_text())))?;
    let mut upload = ImageUpload {
        name: None,
        files: Vec::new(),
        metadata: None,
    };
    let part_error = |e: axum::extract::multipart::MultipartError| {
        if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
            ApiError(UrsaError::TooLarge {
                limit: state.max_body_bytes,
            })
        } else {
            ApiError(UrsaError::invalid("multipart", e.body_text()))
        }
    };
    while let Some(field) = form.next_field().await.map_err(part_error)? {
        match field.name().unwrap_or("") {
            "image" => {
                let file_name = field
                    .file_name()
                    .map(str::to_string)
                    .unwrap_or_else(|| format!("image-{}", upload.files.len()));
                let bytes = field.bytes().await.map_err(part_error)?.to_vec();
                upload.files.push(UploadedImage { file_name, bytes });
            }
            "name" => upload.name = Some(field.text().await.map_err(part_error)?),
            "metadata" => {
                upload.metadata = Some(parse_metadata(&field.text().await.map_err(part_error)?)?)
            }
            other => {
                return Err(UrsaError::invalid(
                    "multipart",
                    format!("unknown part '{other}': expected image, name or metadata"),
                )
                .into());
            }
        }
    }
    Ok(upload)
}

async fn create_image_set(
    State(s): State<Arc<HttpState>>,
    form: Result<Multipart, MultipartRejection>,
) -> ApiResult<(StatusCode, Json<serde_json::Value>)> {
    let ImageUpload {
        name,
        files,
        metadata,
    } = read_image_upload(&s, form).await?;
    let meta = s.ursa.create_image_set(name, files, metadata).await?;
    Ok((
        StatusCode::CREATED,
        Json(serde_json::to_value(meta).expect("meta serialises")),
    ))
}

async fn add_images(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
    form: Result<Multipart, MultipartRejection>,
) -> ApiResult<Json<serde_json::Value>> {
    let ImageUpload {
        name,
        files,
        metadata,
    } = read_image_upload(&s, form).await?;
    let meta = s.ursa.add_images(&id, name, files, metadata).await?;
    Ok(Json(serde_json::to_value(meta).expect("meta serialises")))
}

async fn list_image_sets(
    State(s): State<Arc<HttpState>>,
    q: Result<Query<ListQuery>, QueryRejection>,
) -> ApiResult<Json<serde_json::Value>> {
    let q = query(q)?;
    let page = s
        .ursa
        .list_image_sets(page_request(q.page_size, q.page_token.as_deref())?)
        .await?;
    Ok(Json(
        json!({"image_sets": page.items, "next_page_token": page.next_page_token}),
    ))
}

async fn get_image_set(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
) -> ApiResult<Json<serde_json::Value>> {
    Ok(Json(
        serde_json::to_value(s.ursa.get_image_set(&id).await?).expect("set serialises"),
    ))
}

async fn delete_image_set(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
) -> ApiResult<StatusCode> {
    s.ursa.delete_image_set(&id).await?;
    Ok(StatusCode::NO_CONTENT)
}

async fn get_image_bytes(
    State(s): State<Arc<HttpState>>,
    Path((id, image_id)): Path<(String, String)>,
) -> ApiResult<Response> {
    let (record, bytes) = s.ursa.image_bytes(&id, &image_id).await?;
    let ctype = if record.format == "png" {
        "image/png"
    } else {
        "image/jpeg"
    };
    Ok((
        [
            (header::CONTENT_TYPE, ctype),
            (header::X_CONTENT_TYPE_OPTIONS, "nosniff"),
        ],
        bytes,
    )
        .into_response())
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ThumbnailQuery {
    size: Option<u32>,
}

/// A picture's thumbnail (`?size=N`, the side of the square it fits). Its tag names its
/// content and size, so browsers keep it and revalidate with `If-None-Match`.
async fn get_thumbnail(
    State(s): State<Arc<HttpState>>,
    Path((id, image_id)): Path<(String, String)>,
    q: Result<Query<ThumbnailQuery>, QueryRejection>,
    headers: HeaderMap,
) -> ApiResult<Response> {
    let q = query(q)?;
    let t = s.ursa.thumbnail(&id, &image_id, q.size).await?;
    let cache = [
        (header::ETAG, t.etag.clone()),
        (header::CACHE_CONTROL, "private, max-age=86400".to_string()),
    ];
    let seen = headers
        .get(header::IF_NONE_MATCH)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.split(',').any(|tag| tag.trim() == t.etag));
    if seen {
        return Ok((StatusCode::NOT_MODIFIED, cache).into_response());
    }
    Ok((
        cache,
        [
            (header::CONTENT_TYPE, t.content_type),
            (header::X_CONTENT_TYPE_OPTIONS, "nosniff"),
        ],
        t.bytes.as_ref().clone(),
    )
        .into_response())
}

async fn list_models(State(s): State<Arc<HttpState>>) -> Json<serde_json::Value> {
    Json(json!({
        "models": s.ursa.list_models(),
        "runtime_error": s.ursa.models_runtime_error(),
    }))
}

async fn get_model(
    State(s): State<Arc<HttpState>>,
    Path(name): Path<String>,
) -> ApiResult<Json<serde_json::Value>> {
    Ok(Json(
        serde_json::to_value(s.ursa.get_model(&name)?).expect("model info serialises"),
    ))
}

async fn assign_to_clustering(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
    body: Result<Bytes, BytesRejection>,
) -> ApiResult<Json<crate::service::assign::AssignAnswer>> {
    let request = parse_json(&body_bytes(&s, body)?)?;
    Ok(Json(s.ursa.assign_to_clustering(&id, request).await?))
}

#[derive(Debug, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
enum EmbeddingFormat {
    #[default]
    Json,
    Npy,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct EmbeddingQuery {
    #[serde(default)]
    format: EmbeddingFormat,
}

/// A deep clustering run's embedding: JSON rows, or `?format=npy` for NumPy's `np.load`.
async fn clustering_embedding(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
    q: Result<Query<EmbeddingQuery>, QueryRejection>,
) -> ApiResult<axum::response::Response> {
    let q = query(q)?;
    let (npy, values) = s.ursa.clustering_embedding(&id).await?;
    Ok(match q.format {
        EmbeddingFormat::Npy => (
            [
                (header::CONTENT_TYPE, "application/octet-stream".to_string()),
                (
                    header::CONTENT_DISPOSITION,
                    format!("attachment; filename=\"{id}-embedding.npy\""),
                ),
            ],
            npy,
        )
            .into_response(),
        EmbeddingFormat::Json => {
            let rows: Vec<Vec<f64>> = values.rows().into_iter().map(|r| r.to_vec()).collect();
            Json(json!({
                "clustering_id": id,
                "rows": values.nrows(),
                "cols": values.ncols(),
                "values": rows,
            }))
            .into_response()
        }
    })
}

async fn camera_poses(
    State(s): State<Arc<HttpState>>,
    body: Result<Bytes, BytesRejection>,
) -> ApiResult<Json<serde_json::Value>> {
    let request: crate::service::views::CameraPosesRequest = parse_json(&body_bytes(&s, body)?)?;
    Ok(Json(json!(s.ursa.camera_poses(request).await?)))
}
