//! The gRPC face (tonic): the `ursa.v1` services plus `grpc.health.v1` and server reflection.
//! Handlers destructure the request (no `..`, so a new proto field fails to compile until it
//! is handled), call the same [`Ursa`] methods as HTTP, and convert back. Errors map to status
//! codes once, in [`status`].

pub mod pb {
    #![allow(clippy::all, missing_docs)]
    tonic::include_proto!("ursa.v1");

    /// Encoded descriptors of `proto/`, served by reflection so `grpcurl` needs no proto files.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        include_bytes!(concat!(env!("OUT_DIR"), "/ursa_descriptor.bin"));
}

pub mod auth;
mod clustering;
pub mod images;
mod job_kinds;
mod jobs;
mod localization;
mod models;
pub mod observe;
mod sorting;
mod trajectories;

pub use trajectories::request_from_pb as trajectory_request_from_pb;
mod views;
mod vocabulary;

use tonic::{Request, Response, Status};

use crate::metrics::Scores;
use crate::model::{DatasetMeta, FeatureSummary};
use crate::service::{NewDataset, Ursa, UrsaError, page_request, parse_csv};
use pb::clustering_service_server::ClusteringServiceServer;
use pb::dataset_service_server::{DatasetService, DatasetServiceServer};
use pb::image_set_service_server::ImageSetServiceServer;
use pb::job_service_server::JobServiceServer;
use pb::localization_service_server::LocalizationServiceServer;
use pb::model_service_server::ModelServiceServer;
use pb::sorting_service_server::SortingServiceServer;
use pb::trajectory_service_server::TrajectoryServiceServer;
use pb::view_service_server::ViewServiceServer;

/// Maps a core error to a gRPC status, exhaustively.
#[deny(clippy::wildcard_enum_match_arm)]
pub fn status(e: UrsaError) -> Status {
    match e {
        UrsaError::InvalidArgument { .. } => Status::invalid_argument(e.to_string()),
        UrsaError::NotFound { .. } => Status::not_found(e.to_string()),
        UrsaError::TooLarge { .. } | UrsaError::ResourceExhausted { .. } => {
            Status::resource_exhausted(e.to_string())
        }
        UrsaError::DeadlineExceeded { .. } => Status::deadline_exceeded(e.to_string()),
        UrsaError::Unavailable(_) => Status::unavailable(e.to_string()),
        UrsaError::Cancelled => Status::cancelled(e.to_string()),
        UrsaError::Unauthenticated(_) => Status::unauthenticated(e.to_string()),
        UrsaError::PermissionDenied(_) => Status::permission_denied(e.to_string()),
        UrsaError::Aborted(_) => Status::aborted(e.to_string()),
        UrsaError::Internal(detail) => {
            tracing::error!(%detail, "internal error");
            Status::internal("internal error, see the server log")
        }
    }
}

/// tonic answers a request message over the size limit with OUT_OF_RANGE; the API's code
/// for "too large" is RESOURCE_EXHAUSTED, as for every other limit. (Streams' later messages
/// are read by the handlers, which map the same error through [`stream_status`].) The
/// response is trailers-only there, so the code is in its headers.
pub fn too_large_is_resource_exhausted(
    mut response: tonic::codegen::http::Response<tonic::body::Body>,
) -> tonic::codegen::http::Response<tonic::body::Body> {
    let headers = response.headers_mut();
    let oversized = headers.get("grpc-status").is_some_and(|v| v == "11")
        && headers
            .get("grpc-message")
            .and_then(|m| m.to_str().ok())
            .is_some_and(|m| {
                m.contains("message%20length%20too%20large")
                    || m.contains("message length too large")
            });
    if oversized {
        headers.insert(
            "grpc-status",
            tonic::codegen::http::HeaderValue::from_static("8"),
        );
    }
    response
}

/// A stream's read error, with an oversized message as RESOURCE_EXHAUSTED.
pub fn stream_status(s: Status) -> Status {
    if s.code() == tonic::Code::OutOfRange && s.message().contains("message length too large") {
        Status::resource_exhausted(s.message().to_string())
    } else {
        s
    }
}

/// The deadline a client sent (`grpc-timeout`: digits and a unit of H, M, S, m, u or n).
pub fn client_deadline<T>(request: &Request<T>) -> Option<std::time::Duration> {
    use std::time::Duration;
    let text = request.metadata().get("grpc-timeout")?.to_str().ok()?;
    let (digits, unit) = text.split_at(text.len().checked_sub(1)?);
    let value: u64 = digits.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(value.saturating_mul(3600)),
        "M" => Duration::from_secs(value.saturating_mul(60)),
        "S" => Duration::from_secs(value),
        "m" => Duration::from_millis(value),
        "u" => Duration::from_micros(value),
        "n" => Duration::from_nanos(value),
        _ => return None,
    })
}

/// The ursa services, ready to add to a tonic router.
pub struct Services {
    pub datasets: DatasetServiceServer<GrpcApi>,
    pub clusterings: ClusteringServiceServer<GrpcApi>,
    pub image_sets: ImageSetServiceServer<GrpcApi>,
    pub models: ModelServiceServer<GrpcApi>,
    pub jobs: JobServiceServer<GrpcApi>,
    pub sorting: SortingServiceServer<GrpcApi>,
    pub trajectories: TrajectoryServiceServer<GrpcApi>,
    pub views: ViewServiceServer<GrpcApi>,
    pub localization: LocalizationServiceServer<GrpcApi>,
}

pub fn services(ursa: Ursa, max_message_bytes: usize) -> Services {
    let api = GrpcApi { ursa };
    Services {
        datasets: DatasetServiceServer::new(api.clone())
            .max_decoding_message_size(max_message_bytes),
        clusterings: ClusteringServiceServer::new(api.clone())
            .max_decoding_message_size(max_message_bytes),
        image_sets: ImageSetServiceServer::new(api.clone())
            .max_decoding_message_size(max_message_bytes),
        models: ModelServiceServer::new(api.clone()),
        jobs: JobServiceServer::new(api.clone()).max_decoding_message_size(max_message_bytes),
        sorting: SortingServiceServer::new(api.clone())
            .max_decoding_message_size(max_message_bytes),
        trajectories: TrajectoryServiceServer::new(api.clone())
            .max_decoding_message_size(max_message_bytes),
        views: ViewServiceServer::new(api.clone()).max_decoding_message_size(max_message_bytes),
        localization: LocalizationServiceServer::new(api),
    }
}

#[derive(Clone)]
pub struct GrpcApi {
    ursa: Ursa,
}

fn dataset_to_pb(m: DatasetMeta) -> pb::Dataset {
    let DatasetMeta {
        id,
        name,
        n_items,
        n_features,
        feature_names,
        has_labels,
        created_at,
    } = m;
    pb::Dataset {
        id,
        name,
        n_items: n_items as u64,
        n_features: n_features as u64,
        feature_names,
        has_labels,
        created_at,
    }
}

pub(crate) fn feature_summary_to_pb(f: FeatureSummary) -> pb::FeatureSummary {
    let FeatureSummary {
        model,
        model_key,
        dim,
        n_cached,
        n_extracted,
        images_per_s,
    } = f;
    pb::FeatureSummary {
        model,
        model_key,
        dim: dim as u32,
        n_cached: n_cached as u32,
        n_extracted: n_extracted as u32,
        images_per_s,
    }
}

/// Proto3 fields are never absent: an empty string or list means "not given".
pub(crate) fn non_empty<T: Default + PartialEq>(v: T) -> Option<T> {
    (v != T::default()).then_some(v)
}

pub(crate) fn metrics_to_pb(s: Scores) -> pb::Metrics {
    let Scores {
        nmi,
        purity,
        fmi,
        ari,
    } = s;
    pb::Metrics {
        nmi,
        purity,
        fmi,
        ari,
    }
}

#[tonic::async_trait]
impl DatasetService for GrpcApi {
    async fn create_dataset(
        &self,
        request: Request<pb::CreateDatasetRequest>,
    ) -> Result<Response<pb::Dataset>, Status> {
        let pb::CreateDatasetRequest {
            name,
            features,
            labels,
            feature_names,
            object_ids,
            csv,
        } = request.into_inner();
        let name = if name.is_empty() { None } else { Some(name) };
        // The message carries both forms side by side (HTTP tells them apart by content
        // type): a CSV with features as well is ambiguous, not a CSV. (A `oneof` in the
        // typed API will make this unrepresentable.)
        let upload = if !csv.is_empty() {
            if !(features.is_empty()
                && labels.is_empty()
                && feature_names.is_empty()
                && object_ids.is_empty())
            {
                return Err(status(UrsaError::invalid(
                    "csv",
                    "give either csv or features (with labels, feature_names, object_ids), not both",
                )));
            }
            parse_csv(&csv, name).map_err(status)?
        } else {
            NewDataset {
                name,
                features: features.into_iter().map(|r| r.values).collect(),
                labels: non_empty(labels)
                    .map(|l| l.into_iter().map(serde_json::Value::String).collect()),
                feature_names: non_empty(feature_names),
                object_ids: non_empty(object_ids),
            }
        };
        let meta = self.ursa.create_dataset(upload).await.map_err(status)?;
        Ok(Response::new(dataset_to_pb(meta)))
    }

    async fn get_dataset(
        &self,
        request: Request<pb::GetDatasetRequest>,
    ) -> Result<Response<pb::GetDatasetResponse>, Status> {
        let pb::GetDatasetRequest { id, include_data } = request.into_inner();
        if !include_data {
            let meta = self.ursa.get_dataset_meta(&id).await.map_err(status)?;
            return Ok(Response::new(pb::GetDatasetResponse {
                dataset: Some(dataset_to_pb(meta)),
                ..Default::default()
            }));
        }
        let d = self.ursa.get_dataset(&id).await.map_err(status)?;
        let features = d
            .features
            .chunks(d.meta.n_features)
            .map(|r| pb::Row { values: r.to_vec() })
            .collect();
        Ok(Response::new(pb::GetDatasetResponse {
            features,
            labels: d.labels.unwrap_or_default(),
            object_ids: d.object_ids.unwrap_or_default(),
            dataset: Some(dataset_to_pb(d.meta)),
        }))
    }

    async fn list_datasets(
        &self,
        request: Request<pb::ListDatasetsRequest>,
    ) -> Result<Response<pb::ListDatasetsResponse>, Status> {
        let pb::ListDatasetsRequest {
            page_size,
            page_token,
        } = request.into_inner();
        let page = page_request(Some(page_size as usize), Some(&page_token)).map_err(status)?;
        let page = self.ursa.list_datasets(page).await.map_err(status)?;
        Ok(Response::new(pb::ListDatasetsResponse {
            datasets: page.items.into_iter().map(dataset_to_pb).collect(),
            next_page_token: page.next_page_token.unwrap_or_default(),
        }))
    }

    async fn delete_dataset(
        &self,
        request: Request<pb::DeleteDatasetRequest>,
    ) -> Result<Response<pb::DeleteDatasetResponse>, Status> {
        let pb::DeleteDatasetRequest { id } = request.into_inner();
        self.ursa.delete_dataset(&id).await.map_err(status)?;
        Ok(Response::new(pb::DeleteDatasetResponse {}))
    }
}
