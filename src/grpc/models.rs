//! gRPC face of the model registry.

use tonic::{Request, Response, Status};

use super::{GrpcApi, pb, status};
use crate::features::ModelInfo;
use crate::features::config::{
    ChannelOrder, Filter, InputSpec, Layout, ModelConfig, OutputSpec, ResizeSpec,
};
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
        config: config.map(config_to_pb),
        sha256: sha256.unwrap_or_default(),
        file_bytes,
    }
}

fn config_to_pb(c: ModelConfig) -> pb::ModelConfig {
    let ModelConfig {
        name: _,
        description,
        file,
        input,
        outputs,
        feature_dim,
        n_classes,
    } = c;
    let InputSpec {
        name,
        layout,
        width,
        height,
        channel_order,
        mean,
        std,
        resize: ResizeSpec {
            crop_fraction,
            filter,
        },
    } = input;
    let OutputSpec { features, logits } = outputs;
    let layout = match layout {
        Layout::Nchw => pb::TensorLayout::Nchw,
        Layout::Nhwc => pb::TensorLayout::Nhwc,
    };
    let channel_order = match channel_order {
        ChannelOrder::Rgb => pb::ChannelOrder::Rgb,
        ChannelOrder::Bgr => pb::ChannelOrder::Bgr,
    };
    let filter = match filter {
        Filter::Nearest => pb::ResizeFilter::Nearest,
        Filter::Bilinear => pb::ResizeFilter::Bilinear,
        Filter::CatmullRom => pb::ResizeFilter::CatmullRom,
        Filter::Lanczos3 => pb::ResizeFilter::Lanczos3,
    };
    pb::ModelConfig {
        description,
        file,
        input: Some(pb::ModelInput {
            name,
            layout: layout.into(),
            width,
            height,
            channel_order: channel_order.into(),
            mean: mean.to_vec(),
            std: std.to_vec(),
            crop_fraction,
            filter: filter.into(),
        }),
        outputs: Some(pb::ModelOutputs { features, logits }),
        feature_dim: feature_dim.map(|d| d as u64),
        n_classes: n_classes.map(|n| n as u64),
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
