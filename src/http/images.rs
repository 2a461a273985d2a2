//! Image sets, their pictures and thumbnails, and the feature models, over HTTP.

use std::sync::Arc;

use axum::Json;
use axum::extract::multipart::{Multipart, MultipartRejection};
use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::{ApiError, ApiResult, HttpState, ListQuery, query};
use crate::features::registry::ModelInfo;
use crate::model::{ImageSet, ImageSetMeta};
use crate::service::{
    NameRule, UploadMetadata, UploadedImage, UrsaError, page_request, parse_metadata,
};

pub(super) fn routes() -> OpenApiRouter<Arc<HttpState>> {
    OpenApiRouter::new()
        .routes(routes!(list_image_sets, create_image_set))
        .routes(routes!(get_image_set, delete_image_set))
        .routes(routes!(add_images))
        .routes(routes!(get_image_bytes))
        .routes(routes!(get_thumbnail))
        .routes(routes!(list_models))
        .routes(routes!(get_model))
}

/// The address of a picture as uploaded (the route of `get_image_bytes`).
pub(crate) fn picture_url(set_id: &str, image_id: &str) -> String {
    format!("/v1/image-sets/{set_id}/images/{image_id}")
}

/// The address of a picture's thumbnail (the route of `get_thumbnail`), of the server's
/// default side or of `size` pixels.
pub(crate) fn thumbnail_url(set_id: &str, image_id: &str, size: Option<u32>) -> String {
    let picture = picture_url(set_id, image_id);
    match size {
        Some(side) => format!("{picture}/thumbnail?size={side}"),
        None => format!("{picture}/thumbnail"),
    }
}

/// The parts of an image upload, in a `multipart/form-data` body.
#[derive(ToSchema)]
#[allow(dead_code)] // describes the form for the OpenAPI document; read by `read_image_upload`
pub(super) struct ImageUploadForm {
    /// The pictures (PNG or JPEG), one part each, in order.
    #[schema(value_type = Vec<String>, format = Binary)]
    image: Vec<Vec<u8>>,
    /// The set's name.
    name: Option<String>,
    /// A JSON array aligned with the pictures: `object_id`, `view`, `scene`, `condition`,
    /// `label` of each.
    metadata: Option<String>,
    /// `true`: each picture's `label` is the folder in its file name (`CLASS/IJ.jpg`),
    /// where `metadata` gives none.
    label_from_dir: Option<bool>,
    /// N: each picture's `object_id` is its folder, `-` and the first N characters of its
    /// file stem, where `metadata` gives none (0: none).
    #[schema(maximum = 255)]
    object_from_name: Option<u32>,
}

/// The parts of an image upload: `image` files (in order), an optional `name`, an optional
/// `metadata` JSON array aligned with the images.
pub(super) struct ImageUpload {
    pub name: Option<String>,
    pub files: Vec<UploadedImage>,
    pub metadata: UploadMetadata,
}

pub(super) async fn read_image_upload(
    state: &HttpState,
    form: Result<Multipart, MultipartRejection>,
) -> ApiResult<ImageUpload> {
    let mut form = form.map_err(|e| ApiError(UrsaError::invalid("content-type", e.body_text())))?;
    let mut upload = ImageUpload {
        name: None,
        files: Vec::new(),
        metadata: UploadMetadata::default(),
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
                let text = field.text().await.map_err(part_error)?;
                upload.metadata.given = Some(parse_metadata(&text)?)
            }
            "label_from_dir" => {
                let text = field.text().await.map_err(part_error)?;
                upload.metadata.from_names.label_from_dir = NameRule::parse_label_from_dir(&text)?
            }
            "object_from_name" => {
                let text = field.text().await.map_err(part_error)?;
                upload.metadata.from_names.object_from_name =
                    NameRule::parse_object_from_name(&text)?
            }
            other => {
                return Err(UrsaError::invalid(
                    "multipart",
                    format!(
                        "unknown part '{other}': expected image, name, metadata, \
                         label_from_dir or object_from_name"
                    ),
                )
                .into());
            }
        }
    }
    Ok(upload)
}

/// Uploads pictures as a new image set.
#[utoipa::path(
    post, path = "/v1/image-sets", tag = "image-sets",
    request_body(content = ImageUploadForm, content_type = "multipart/form-data"),
    responses(
        (status = 201, description = "created", body = ImageSetMeta),
        super::ErrorAnswers,
    )
)]
async fn create_image_set(
    State(s): State<Arc<HttpState>>,
    form: Result<Multipart, MultipartRejection>,
) -> ApiResult<(StatusCode, Json<ImageSetMeta>)> {
    let ImageUpload {
        name,
        files,
        metadata,
    } = read_image_upload(&s, form).await?;
    let meta = s.ursa.create_image_set(name, files, metadata).await?;
    Ok((StatusCode::CREATED, Json(meta)))
}

/// Adds pictures to an image set (its `name` part, if any, renames it).
#[utoipa::path(
    post, path = "/v1/image-sets/{id}/images", tag = "image-sets", params(("id" = String, Path)),
    request_body(content = ImageUploadForm, content_type = "multipart/form-data"),
    responses(
        (status = 200, description = "the answer", body = ImageSetMeta),
        super::ErrorAnswers,
    )
)]
async fn add_images(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
    form: Result<Multipart, MultipartRejection>,
) -> ApiResult<Json<ImageSetMeta>> {
    let ImageUpload {
        name,
        files,
        metadata,
    } = read_image_upload(&s, form).await?;
    Ok(Json(s.ursa.add_images(&id, name, files, metadata).await?))
}

/// A page of image sets, newest first.
#[derive(Debug, Serialize, ToSchema)]
pub(super) struct ImageSetList {
    image_sets: Vec<ImageSetMeta>,
    #[serde(skip_serializing_if = "Option::is_none")]
    next_page_token: Option<String>,
}

#[utoipa::path(
    get, path = "/v1/image-sets", tag = "image-sets", params(ListQuery),
    responses(
        (status = 200, description = "the answer", body = ImageSetList),
        super::ErrorAnswers,
    )
)]
async fn list_image_sets(
    State(s): State<Arc<HttpState>>,
    q: Result<Query<ListQuery>, QueryRejection>,
) -> ApiResult<Json<ImageSetList>> {
    let q = query(q)?;
    let page = s
        .ursa
        .list_image_sets(page_request(q.page_size, q.page_token.as_deref())?)
        .await?;
    Ok(Json(ImageSetList {
        image_sets: page.items,
        next_page_token: page.next_page_token,
    }))
}

/// An image set with the records of all its pictures.
#[utoipa::path(
    get, path = "/v1/image-sets/{id}", tag = "image-sets", params(("id" = String, Path)),
    responses(
        (status = 200, description = "the answer", body = ImageSet),
        super::ErrorAnswers,
    )
)]
async fn get_image_set(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
) -> ApiResult<Json<ImageSet>> {
    Ok(Json(s.ursa.get_image_set(&id).await?))
}

#[utoipa::path(
    delete, path = "/v1/image-sets/{id}", tag = "image-sets", params(("id" = String, Path)),
    responses(
        (status = 204, description = "deleted with its pictures"),
        super::ErrorAnswers,
    )
)]
async fn delete_image_set(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
) -> ApiResult<StatusCode> {
    s.ursa.delete_image_set(&id).await?;
    Ok(StatusCode::NO_CONTENT)
}

/// A picture as it was uploaded.
#[utoipa::path(
    get, path = "/v1/image-sets/{id}/images/{image_id}", tag = "image-sets",
    params(("id" = String, Path), ("image_id" = String, Path)),
    responses(
        (status = 200, description = "the answer", content(
            (Vec<u8> = "image/png"),
            (Vec<u8> = "image/jpeg"),
        )),
        super::ErrorAnswers,
    )
)]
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

#[derive(Debug, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct ThumbnailQuery {
    /// Side of the square the thumbnail fits, 16 to 1024 pixels (default 256).
    size: Option<u32>,
}

/// A picture's thumbnail (`?size=N`). Its tag names its content and size, so browsers keep
/// it and revalidate with `If-None-Match`.
#[utoipa::path(
    get, path = "/v1/image-sets/{id}/images/{image_id}/thumbnail", tag = "image-sets",
    params(("id" = String, Path), ("image_id" = String, Path), ThumbnailQuery),
    responses(
        (status = 200, description = "the answer", content(
            (Vec<u8> = "image/jpeg"),
            (Vec<u8> = "image/png"),
        )),
        (status = 304, description = "the tag sent in If-None-Match is current"),
        super::ErrorAnswers,
    )
)]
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

/// The feature models of the registry, and why none can run if ONNX Runtime is missing.
#[derive(Debug, Serialize, ToSchema)]
pub(super) struct ModelList {
    models: Vec<ModelInfo>,
    runtime_error: Option<String>,
}

#[utoipa::path(
    get, path = "/v1/models", tag = "models",
    responses((status = 200, description = "the answer", body = ModelList))
)]
async fn list_models(State(s): State<Arc<HttpState>>) -> Json<ModelList> {
    Json(ModelList {
        models: s.ursa.list_models(),
        runtime_error: s.ursa.models_runtime_error(),
    })
}

#[utoipa::path(
    get, path = "/v1/models/{name}", tag = "models", params(("name" = String, Path)),
    responses(
        (status = 200, description = "the answer", body = ModelInfo),
        super::ErrorAnswers,
    )
)]
async fn get_model(
    State(s): State<Arc<HttpState>>,
    Path(name): Path<String>,
) -> ApiResult<Json<ModelInfo>> {
    Ok(Json(s.ursa.get_model(&name)?))
}
