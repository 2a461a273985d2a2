//! Stereo localisation datasets over HTTP: a typed front door to the `localization-dataset`
//! job kind, and the dataset's export archive.

use std::sync::Arc;

use axum::Json;
use axum::body::{Body, Bytes};
use axum::extract::rejection::BytesRejection;
use axum::extract::{Path, State};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use futures::StreamExt;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::trajectories::Queued;
use super::{ApiResult, HttpState, body_bytes, parse_json};
use crate::model::Job;
use crate::service::jobs::JobSpec;
use crate::service::localization::LocalizationDatasetRequest;

pub(super) fn routes() -> OpenApiRouter<Arc<HttpState>> {
    OpenApiRouter::new()
        .routes(routes!(create_localization_dataset))
        .routes(routes!(get_localization_dataset))
        .routes(routes!(export_localization_dataset))
}

/// Queues the generation of a stereo localisation dataset (thesis chapter 8): the simulated
/// robot holds a tool in front of two cameras; each sample's pictures (with and without the
/// robot, the backgrounds, the robot-free picture) go to an image set, labelled with the tool
/// tip's position. Progress and events as for any job (`/v1/jobs/{id}/events`).
#[utoipa::path(
    post, path = "/v1/localization-datasets", tag = "localization",
    request_body = LocalizationDatasetRequest,
    responses(
        (status = 202, description = "queued", body = Queued),
        super::ErrorAnswers,
    )
)]
async fn create_localization_dataset(
    State(s): State<Arc<HttpState>>,
    body: Result<Bytes, BytesRejection>,
) -> ApiResult<(StatusCode, Json<Queued>)> {
    let request: LocalizationDatasetRequest = parse_json(&body_bytes(&s, body)?)?;
    let job = s
        .ursa
        .submit_job(JobSpec::LocalizationDataset(request))
        .await?;
    Ok((StatusCode::ACCEPTED, Json(Queued::of(&job))))
}

/// The dataset's job: its progress while it runs, then its result (the image set, the
/// rejection counts of the sampling rules, the robot removal's and the baselines' figures).
#[utoipa::path(
    get, path = "/v1/localization-datasets/{id}", tag = "localization",
    params(("id" = String, Path)),
    responses(
        (status = 200, description = "the answer", body = Job),
        super::ErrorAnswers,
    )
)]
async fn get_localization_dataset(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
) -> ApiResult<Json<Job>> {
    Ok(Json(s.ursa.get_localization_dataset(&id).await?))
}

/// A finished dataset as one tar archive: `labels.jsonl` (one line per sample: the tip in the
/// base frame and in each camera's, its pixels, the pictures' names), `dataset.json` (request
/// and result) and `pictures/`. Streamed.
#[utoipa::path(
    get, path = "/v1/localization-datasets/{id}/export", tag = "localization",
    params(("id" = String, Path)),
    responses(
        (status = 200, description = "the archive", content_type = "application/x-tar", body = Vec<u8>),
        super::ErrorAnswers,
    )
)]
async fn export_localization_dataset(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
) -> ApiResult<Response> {
    let stream = s.ursa.export_localization_dataset(&id).await?;
    // An error after the first bytes can only cut the archive short (the status is sent):
    // the client sees a truncated tar, and the server logs why.
    let body = Body::from_stream(stream.map(|chunk| {
        chunk.map_err(|e| {
            tracing::error!(error = %e, "localization export cut short");
            std::io::Error::other(e.to_string())
        })
    }));
    let disposition = format!("attachment; filename=\"localization-{id}.tar\"");
    Ok((
        [
            (header::CONTENT_TYPE, "application/x-tar".to_string()),
            (header::CONTENT_DISPOSITION, disposition),
        ],
        body,
    )
        .into_response())
}
