//! Protobuf request messages as a gRPC client may send them, decoded by prost and passed to
//! the core's checks: dataset rows, image uploads with their metadata, trajectory and job
//! requests. The first byte picks the message.
#![no_main]

use libfuzzer_sys::fuzz_target;
use prost::Message;
use ursa::grpc::pb;
use ursa::service::images::{ImageLimits, check_images};
use ursa::service::jobs::{JOB_KINDS, JobSpec};
use ursa::service::{DatasetLimits, NewDataset, UploadedImage};

fuzz_target!(|data: &[u8]| {
    let Some((&which, bytes)) = data.split_first() else {
        return;
    };
    match which % 4 {
        0 => {
            if let Ok(m) = pb::CreateDatasetRequest::decode(bytes) {
                let upload = NewDataset {
                    name: Some(m.name),
                    features: m.features.into_iter().map(|r| r.values).collect(),
                    labels: None,
                    feature_names: None,
                    object_ids: None,
                };
                let _ = upload.validate(DatasetLimits { max_values: 100_000 });
            }
        }
        1 => {
            if let Ok(pb::UploadImagesRequest {
                part: Some(pb::upload_images_request::Part::Image(image)),
            }) = pb::UploadImagesRequest::decode(bytes)
            {
                let metadata = image.metadata.map(ursa::grpc::images::metadata_from_pb);
                let limits = ImageLimits {
                    max_bytes: 1 << 20,
                    max_pixels: 1 << 20,
                    max_upload_bytes: 1 << 21,
                    max_decoded_bytes: 16 << 20,
                };
                let files = vec![UploadedImage {
                    file_name: image.file_name,
                    bytes: image.data,
                }];
                let _ = check_images("set", files, metadata.map(|m| vec![m]), limits);
            }
        }
        2 => {
            if let Ok(m) = pb::StartTrajectoryRequest::decode(bytes)
                && let Ok(r) =
                    ursa::grpc::trajectory_request_from_pb(m.request.unwrap_or_default())
            {
                let _ = JobSpec::parse("trajectory", &serde_json::json!(r));
            }
        }
        _ => {
            // JobKind numbers the kinds from 1 in the order of JOB_KINDS.
            if let Ok(m) = pb::CreateJobRequest::decode(bytes)
                && let Some(kind) = JOB_KINDS.get((m.kind as usize).wrapping_sub(1))
                && let Ok(v) = serde_json::from_str::<serde_json::Value>(&m.params_json)
            {
                let _ = JobSpec::parse(kind, &v);
            }
        }
    }
});
