//! gRPC face of the sorting sessions (`SortingService.Sort` for robot cells).

use tonic::{Request, Response, Status};

use super::vocabulary::{DMVC_VARIANT, SORT_METHOD};
use super::{GrpcApi, feature_summary_to_pb, metrics_to_pb, non_empty, pb, status};
use crate::model::{BinSummary, ObjectDecision, SortingSession};
use crate::service::{SortRequest, UrsaError, page_request};
use pb::sorting_service_server::SortingService;

/// A sort request as the core takes it; a method this version does not know is refused.
pub(super) fn request_from_pb(r: pb::SortRequest) -> Result<SortRequest, UrsaError> {
    let pb::SortRequest {
        image_set_id,
        bins,
        method,
        models,
        draws,
        seed,
        variant,
        retrain,
    } = r;
    Ok(SortRequest {
        image_set_id,
        bins: i64::from(bins),
        method: SORT_METHOD.name(method, "method")?.map(str::to_string),
        models: non_empty(models),
        draws,
        seed,
        variant: DMVC_VARIANT.name(variant, "variant")?.map(str::to_string),
        retrain,
    })
}

/// [`request_from_pb`] back (a stored job's parameters).
pub(super) fn request_to_pb(r: SortRequest) -> pb::SortRequest {
    let SortRequest {
        image_set_id,
        bins,
        method,
        models,
        draws,
        seed,
        variant,
        retrain,
    } = r;
    pb::SortRequest {
        image_set_id,
        bins: u32::try_from(bins).unwrap_or(0),
        method: SORT_METHOD.value(method.as_deref()),
        models: models.unwrap_or_default(),
        draws,
        seed,
        variant: DMVC_VARIANT.value(variant.as_deref()),
        retrain,
    }
}

fn session_to_pb(s: SortingSession) -> pb::SortingSession {
    let SortingSession {
        id,
        image_set_id,
        method,
        n_bins,
        params,
        objects,
        bins,
        metrics,
        features,
        partitions,
        timings_ms,
        created_at,
        clustering_id,
    } = s;
    pb::SortingSession {
        clustering_id: clustering_id.unwrap_or_default(),
        id,
        image_set_id,
        method: SORT_METHOD.value(Some(&method)),
        n_bins: n_bins as u32,
        params: Some(super::clustering::resolved_to_pb(params)),
        objects: objects
            .into_iter()
            .map(
                |ObjectDecision {
                     object_id,
                     bin,
                     confidence,
                     ambiguous,
                     n_pictures,
                     label,
                 }| pb::ObjectDecision {
                    object_id,
                    bin: bin as u32,
                    confidence,
                    ambiguous,
                    n_pictures: n_pictures as u32,
                    label: label.unwrap_or_default(),
                },
            )
            .collect(),
        bins: bins
            .into_iter()
            .map(
                |BinSummary {
                     bin,
                     medoid_image_id,
                     object_ids,
                     majority_label,
                 }| pb::BinSummary {
                    bin: bin as u32,
                    medoid_image_id,
                    object_ids,
                    majority_label: majority_label.unwrap_or_default(),
                },
            )
            .collect(),
        metrics: metrics.map(metrics_to_pb),
        features: features.into_iter().map(feature_summary_to_pb).collect(),
        partitions,
        timings_ms: timings_ms.into_iter().collect(),
        created_at,
    }
}

#[tonic::async_trait]
impl SortingService for GrpcApi {
    async fn sort(
        &self,
        request: Request<pb::SortRequest>,
    ) -> Result<Response<pb::SortingSession>, Status> {
        let deadline = super::client_deadline(&request);
        let request = request_from_pb(request.into_inner()).map_err(status)?;
        let session = self
            .ursa
            .create_sorting_session_within(request, deadline)
            .await
            .map_err(status)?;
        Ok(Response::new(session_to_pb(session)))
    }

    async fn get_sorting_session(
        &self,
        request: Request<pb::GetSortingSessionRequest>,
    ) -> Result<Response<pb::SortingSession>, Status> {
        let pb::GetSortingSessionRequest { id } = request.into_inner();
        let session = self.ursa.get_sorting_session(&id).await.map_err(status)?;
        Ok(Response::new(session_to_pb(session)))
    }

    async fn list_sorting_sessions(
        &self,
        request: Request<pb::ListSortingSessionsRequest>,
    ) -> Result<Response<pb::ListSortingSessionsResponse>, Status> {
        let pb::ListSortingSessionsRequest {
            image_set_id,
            page_size,
            page_token,
        } = request.into_inner();
        let page = page_request(Some(page_size as usize), Some(&page_token)).map_err(status)?;
        let set = non_empty(image_set_id);
        let page = self
            .ursa
            .list_sorting_sessions(set.as_deref(), page)
            .await
            .map_err(status)?;
        Ok(Response::new(pb::ListSortingSessionsResponse {
            sorting_sessions: page.items.into_iter().map(session_to_pb).collect(),
            next_page_token: page.next_page_token.unwrap_or_default(),
        }))
    }
}
