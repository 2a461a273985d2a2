//! gRPC face of semantic view selection: robot cells score candidate poses.

use tonic::{Request, Response, Status};

use super::{GrpcApi, pb, status};
use crate::service::view_selection::Reference;
use crate::service::views::Candidate;
use pb::view_service_server::ViewService;

#[tonic::async_trait]
impl ViewService for GrpcApi {
    async fn score(
        &self,
        request: Request<pb::ScoreViewsRequest>,
    ) -> Result<Response<pb::ScoreViewsResponse>, Status> {
        let pb::ScoreViewsRequest {
            scorer,
            reference,
            candidates,
        } = request.into_inner();
        use pb::score_views_request::Reference as Given;
        let (image_id, image) = match reference {
            Some(Given::ReferenceImageId(id)) => (Some(id), None),
            Some(Given::ReferenceImage(bytes)) => (None, Some(bytes)),
            None => (None, None),
        };
        let reference = Reference::one_of(image_id, image).map_err(status)?;
        let candidates: Vec<Candidate> = candidates
            .into_iter()
            .map(|c| Candidate {
                theta_deg: c.theta_deg,
                phi_deg: c.phi_deg,
            })
            .collect();
        let answer = self
            .ursa
            .score_views_of(&scorer, reference, &candidates)
            .await
            .map_err(status)?;
        Ok(Response::new(pb::ScoreViewsResponse {
            scorer: answer.scorer,
            kind: answer.kind,
            model: answer.model,
            scores: answer
                .scores
                .into_iter()
                .map(|s| pb::ScoredView {
                    theta_deg: s.theta_deg,
                    phi_deg: s.phi_deg,
                    score: s.score,
                    rank: s.rank as u32,
                })
                .collect(),
        }))
    }

    async fn list_scorers(
        &self,
        _request: Request<pb::ListViewScorersRequest>,
    ) -> Result<Response<pb::ListViewScorersResponse>, Status> {
        let scorers = self
            .ursa
            .list_view_scorers()
            .await
            .map_err(status)?
            .into_iter()
            .map(super::job_kinds::view_scorer_info_to_pb)
            .collect();
        Ok(Response::new(pb::ListViewScorersResponse { scorers }))
    }
}
