//! Numeric datasets and clustering runs over HTTP.

use std::sync::Arc;

use axum::Json;
use axum::body::Bytes;
use axum::extract::rejection::{BytesRejection, QueryRejection};
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::{ApiResult, HttpState, ListQuery, body_bytes, content_type, parse_json, query};
use crate::model::{ClusteringRun, DatasetMeta};
use crate::service::assign::{AssignAnswer, AssignRequest};
use crate::service::{ClusterRequest, NewDataset, UrsaError, page_request, parse_csv};
use crate::store::RunFilter;

pub(super) fn routes() -> OpenApiRouter<Arc<HttpState>> {
    OpenApiRouter::new()
        .routes(routes!(list_datasets, create_dataset))
        .routes(routes!(get_dataset, delete_dataset))
        .routes(routes!(list_clusterings, create_clustering))
        .routes(routes!(get_clustering))
        .routes(routes!(assign_to_clustering))
        .routes(routes!(clustering_embedding))
}

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
struct UploadQuery {
    /// The dataset's name (a JSON body's `name` wins).
    name: Option<String>,
}

/// Uploads a numeric dataset: a JSON body, or CSV (a header row; a `label` or `object_id`
/// column is taken as such, the other columns are features).
#[utoipa::path(
    post, path = "/v1/datasets", tag = "datasets", params(UploadQuery),
    request_body(content(
        (NewDataset = "application/json"),
        (String = "text/csv"),
    )),
    responses(
        (status = 201, description = "stored", body = DatasetMeta),
        super::ErrorAnswers,
    )
)]
async fn create_dataset(
    State(s): State<Arc<HttpState>>,
    q: Result<Query<UploadQuery>, QueryRejection>,
    headers: HeaderMap,
    body: Result<Bytes, BytesRejection>,
) -> ApiResult<(StatusCode, Json<DatasetMeta>)> {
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
    Ok((
        StatusCode::CREATED,
        Json(s.ursa.create_dataset(upload).await?),
    ))
}

/// A page of datasets, newest first.
#[derive(Debug, Serialize, ToSchema)]
pub(super) struct DatasetList {
    datasets: Vec<DatasetMeta>,
    #[serde(skip_serializing_if = "Option::is_none")]
    next_page_token: Option<String>,
}

#[utoipa::path(
    get, path = "/v1/datasets", tag = "datasets", params(ListQuery),
    responses(
        (status = 200, description = "the answer", body = DatasetList),
        super::ErrorAnswers,
    )
)]
async fn list_datasets(
    State(s): State<Arc<HttpState>>,
    q: Result<Query<ListQuery>, QueryRejection>,
) -> ApiResult<Json<DatasetList>> {
    let q = query(q)?;
    let page = s
        .ursa
        .list_datasets(page_request(q.page_size, q.page_token.as_deref())?)
        .await?;
    Ok(Json(DatasetList {
        datasets: page.items,
        next_page_token: page.next_page_token,
    }))
}

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
struct GetDatasetQuery {
    /// Also send the rows, labels and object ids.
    #[serde(default)]
    include_data: bool,
}

/// A dataset's description, and with `include_data` its rows.
#[derive(Debug, Serialize, ToSchema)]
pub(super) struct DatasetView {
    #[serde(flatten)]
    meta: DatasetMeta,
    #[serde(skip_serializing_if = "Option::is_none")]
    features: Option<Vec<Vec<f64>>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    labels: Option<Vec<String>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    object_ids: Option<Vec<String>>,
}

#[utoipa::path(
    get, path = "/v1/datasets/{id}", tag = "datasets", params(("id" = String, Path), GetDatasetQuery),
    responses(
        (status = 200, description = "the answer", body = DatasetView),
        super::ErrorAnswers,
    )
)]
async fn get_dataset(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
    q: Result<Query<GetDatasetQuery>, QueryRejection>,
) -> ApiResult<Json<DatasetView>> {
    let q = query(q)?;
    if !q.include_data {
        return Ok(Json(DatasetView {
            meta: s.ursa.get_dataset_meta(&id).await?,
            features: None,
            labels: None,
            object_ids: None,
        }));
    }
    let d = s.ursa.get_dataset(&id).await?;
    let rows = d
        .features
        .chunks(d.meta.n_features.max(1))
        .map(<[f64]>::to_vec);
    Ok(Json(DatasetView {
        features: Some(rows.collect()),
        labels: d.labels,
        object_ids: d.object_ids,
        meta: d.meta,
    }))
}

#[utoipa::path(
    delete, path = "/v1/datasets/{id}", tag = "datasets", params(("id" = String, Path)),
    responses(
        (status = 204, description = "deleted with its runs"),
        super::ErrorAnswers,
    )
)]
async fn delete_dataset(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
) -> ApiResult<StatusCode> {
    s.ursa.delete_dataset(&id).await?;
    Ok(StatusCode::NO_CONTENT)
}

/// Clusters a dataset or an image set (its features through `features.model(s)`), within
/// the request's budget; long runs belong in a `clustering` job.
#[utoipa::path(
    post, path = "/v1/clusterings", tag = "clusterings", request_body = ClusterRequest,
    responses(
        (status = 201, description = "created", body = ClusteringRun),
        super::ErrorAnswers,
    )
)]
async fn create_clustering(
    State(s): State<Arc<HttpState>>,
    body: Result<Bytes, BytesRejection>,
) -> ApiResult<(StatusCode, Json<ClusteringRun>)> {
    let request: ClusterRequest = parse_json(&body_bytes(&s, body)?)?;
    Ok((
        StatusCode::CREATED,
        Json(s.ursa.create_clustering(request).await?),
    ))
}

#[utoipa::path(
    get, path = "/v1/clusterings/{id}", tag = "clusterings", params(("id" = String, Path)),
    responses(
        (status = 200, description = "the answer", body = ClusteringRun),
        super::ErrorAnswers,
    )
)]
async fn get_clustering(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
) -> ApiResult<Json<ClusteringRun>> {
    Ok(Json(s.ursa.get_clustering(&id).await?))
}

/// A page of clustering runs, newest first.
#[derive(Debug, Serialize, ToSchema)]
pub(super) struct ClusteringList {
    clusterings: Vec<ClusteringRun>,
    #[serde(skip_serializing_if = "Option::is_none")]
    next_page_token: Option<String>,
}

#[utoipa::path(
    get, path = "/v1/clusterings", tag = "clusterings", params(ListQuery),
    responses(
        (status = 200, description = "the answer", body = ClusteringList),
        super::ErrorAnswers,
    )
)]
async fn list_clusterings(
    State(s): State<Arc<HttpState>>,
    q: Result<Query<ListQuery>, QueryRejection>,
) -> ApiResult<Json<ClusteringList>> {
    let q = query(q)?;
    let page = page_request(q.page_size, q.page_token.as_deref())?;
    let filter = RunFilter {
        dataset_id: q.dataset_id,
        image_set_id: q.image_set_id,
    };
    let page = s.ursa.list_clusterings(filter, page).await?;
    Ok(Json(ClusteringList {
        clusterings: page.items,
        next_page_token: page.next_page_token,
    }))
}

/// Assigns new pictures or rows to the bins of a finished run (nearest centroid or
/// medoid in the run's feature space).
#[utoipa::path(
    post, path = "/v1/clusterings/{id}/assign", tag = "clusterings",
    params(("id" = String, Path)), request_body = AssignRequest,
    responses(
        (status = 200, description = "the answer", body = AssignAnswer),
        super::ErrorAnswers,
    )
)]
async fn assign_to_clustering(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
    body: Result<Bytes, BytesRejection>,
) -> ApiResult<Json<AssignAnswer>> {
    let request = parse_json(&body_bytes(&s, body)?)?;
    Ok(Json(s.ursa.assign_to_clustering(&id, request).await?))
}

#[derive(Debug, Default, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
enum EmbeddingFormat {
    #[default]
    Json,
    Npy,
}

#[derive(Debug, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct EmbeddingQuery {
    /// `json` (default) or `npy` (NumPy's `np.load`).
    #[serde(default)]
    #[param(inline)]
    format: EmbeddingFormat,
}

/// A deep clustering run's learned embedding as JSON rows.
#[derive(Debug, Serialize, ToSchema)]
pub(super) struct Embedding {
    clustering_id: String,
    rows: usize,
    cols: usize,
    values: Vec<Vec<f64>>,
}

/// A deep clustering run's embedding: JSON rows, or `?format=npy` for NumPy's `np.load`.
#[utoipa::path(
    get, path = "/v1/clusterings/{id}/embedding", tag = "clusterings",
    params(("id" = String, Path), EmbeddingQuery),
    responses(
        (status = 200, description = "the answer", content(
            (Embedding = "application/json"),
            (Vec<u8> = "application/octet-stream"),
        )),
        super::ErrorAnswers,
    )
)]
async fn clustering_embedding(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
    q: Result<Query<EmbeddingQuery>, QueryRejection>,
) -> ApiResult<Response> {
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
        EmbeddingFormat::Json => Json(Embedding {
            rows: values.nrows(),
            cols: values.ncols(),
            values: values.rows().into_iter().map(|r| r.to_vec()).collect(),
            clustering_id: id,
        })
        .into_response(),
    })
}
