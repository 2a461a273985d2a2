//! gRPC face of the model registry.

use tonic::{Request, Response, Status};

use super::{GrpcApi, pb, status};
use crate::features::ModelInfo;
use pb::model_service_server::ModelService;

fn model_to_pb(m: ModelInfo) -> pb::Model {
    let ModelInfo {
        name,
        description,
        status,
        error,
        config,
        sha256,
        file_bytes,
    } = m;
    pb::Model {
        name,
        description,
        status,
        error: error.unwrap_or_default(),
        config_json: config
            .map(|c| serde_json::to_string(&c).expect("config serialises"))
            .unwrap_or_default(),
        sha256: sha256.unwrap_or_default(),
        file_bytes,
    }
}

#[tonic::async_trait]
impl ModelService for GrpcApi {
    async fn list_models(
        &self,
        _request: Request<pb::ListModelsRequest>,
    ) -> Result<Response<pb::ListModelsResponse>, Status> {
        let models = self
            .ursa
            .list_models()
            .into_iter()
            .map(model_to_pb)
            .collect();
        Ok(Response::new(pb::ListModelsResponse { models }))
    }

    async fn get_model(
        &self,
        request: Request<pb::GetModelRequest>,
    ) -> Result<Response<pb::Model>, Status> {
        let pb::GetModelRequest { name } = request.into_inner();
        let model = self.ursa.get_model(&name).map_err(status)?;
        Ok(Response::new(model_to_pb(model)))
    }
}
