//! Stereo localisation datasets over gRPC: the typed request and result of the
//! `localization-dataset` job kind, converted to and from the core's, and the dataset's
//! archive streamed (`LocalizationService.GetDatasetArchive`).

use std::pin::Pin;

use futures::{Stream, StreamExt};
use tonic::{Request, Response, Status};

use super::{GrpcApi, pb, status};
use crate::service::UrsaError;
use crate::service::capture::{CaptureOutput, CapturedView};
use crate::service::localization::{
    CameraSpec, CuboidSpec, LightingSpec, LocalizationDatasetRequest, LocalizationDatasetResult,
    PictureFormat, RejectionCounts, SampleBackend, Spread,
};

fn vec3(v: Option<pb::Vec3>) -> Option<[f64; 3]> {
    v.map(|v| [v.x, v.y, v.z])
}

fn vec3_to_pb(v: [f64; 3]) -> pb::Vec3 {
    pb::Vec3 {
        x: v[0],
        y: v[1],
        z: v[2],
    }
}

fn cuboid_to_pb(c: CuboidSpec) -> pb::Cuboid {
    pb::Cuboid {
        min_mm: Some(vec3_to_pb(c.min_mm)),
        max_mm: Some(vec3_to_pb(c.max_mm)),
    }
}

/// The core's request; a missing pose vector is refused naming its field.
pub(in crate::grpc) fn request_from_pb(
    r: pb::LocalizationDatasetRequest,
) -> Result<LocalizationDatasetRequest, UrsaError> {
    let pb::LocalizationDatasetRequest {
        name,
        robot,
        tools,
        cameras,
        near_mm,
        far_mm,
        table_z_mm,
        cuboid,
        samples,
        seed,
        backgrounds_image_set_id,
        distractors,
        lighting,
        noise,
        format,
        backend,
    } = r;
    let defaults: LocalizationDatasetRequest =
        serde_json::from_str("{}").expect("every field has a default");
    let cameras = if cameras.is_empty() {
        None
    } else {
        Some(
            cameras
                .into_iter()
                .enumerate()
                .map(|(i, c)| {
                    let need = |v: Option<pb::Vec3>, name: &str| {
                        vec3(v).ok_or_else(|| {
                            UrsaError::invalid(format!("cameras[{i}].{name}"), "is required")
                        })
                    };
                    Ok(CameraSpec {
                        name: c.name,
                        width: c.width,
                        height: c.height,
                        fx: c.fx,
                        fy: c.fy,
                        cx: c.cx,
                        cy: c.cy,
                        position_mm: need(c.position_mm, "position_mm")?,
                        look_at_mm: need(c.look_at_mm, "look_at_mm")?,
                        up: vec3(c.up).unwrap_or([0.0, 0.0, 1.0]),
                    })
                })
                .collect::<Result<Vec<_>, UrsaError>>()?,
        )
    };
    let cuboid = cuboid
        .map(|c| {
            Ok::<_, UrsaError>(CuboidSpec {
                min_mm: vec3(c.min_mm)
                    .ok_or_else(|| UrsaError::invalid("cuboid.min_mm", "is required"))?,
                max_mm: vec3(c.max_mm)
                    .ok_or_else(|| UrsaError::invalid("cuboid.max_mm", "is required"))?,
            })
        })
        .transpose()?;
    let l = lighting.unwrap_or_default();
    let d = LightingSpec::default();
    let format = match pb::PictureFormat::try_from(format) {
        Ok(pb::PictureFormat::Unspecified | pb::PictureFormat::Jpeg) => PictureFormat::Jpeg,
        Ok(pb::PictureFormat::Png) => PictureFormat::Png,
        Err(_) => {
            return Err(UrsaError::invalid(
                "format",
                format!("unknown format {format}"),
            ));
        }
    };
    let backend = match pb::LocalizationBackend::try_from(backend) {
        Ok(pb::LocalizationBackend::Unspecified | pb::LocalizationBackend::Simulated) => {
            SampleBackend::Simulated
        }
        Ok(pb::LocalizationBackend::Cell) => SampleBackend::Cell,
        Err(_) => {
            return Err(UrsaError::invalid(
                "backend",
                format!("unknown backend {backend}"),
            ));
        }
    };
    Ok(LocalizationDatasetRequest {
        backend,
        name,
        robot: robot.unwrap_or(defaults.robot),
        tools: if tools.is_empty() {
            defaults.tools
        } else {
            tools
        },
        cameras,
        depth_range_mm: [
            near_mm.unwrap_or(defaults.depth_range_mm[0]),
            far_mm.unwrap_or(defaults.depth_range_mm[1]),
        ],
        table_z_mm: table_z_mm.unwrap_or(0.0),
        cuboid,
        samples: samples.map_or(defaults.samples, |s| s.min(usize::MAX as u64) as usize),
        seed,
        backgrounds_image_set_id,
        distractors: distractors.map_or(defaults.distractors, |d| d as usize),
        lighting: LightingSpec {
            gain: [
                l.gain_low.unwrap_or(d.gain[0]),
                l.gain_high.unwrap_or(d.gain[1]),
            ],
            temperature_k: [
                l.temperature_low_k.unwrap_or(d.temperature_k[0]),
                l.temperature_high_k.unwrap_or(d.temperature_k[1]),
            ],
            highlight: l.highlight.unwrap_or(d.highlight),
        },
        noise: noise.unwrap_or(defaults.noise),
        format,
    })
}

pub(in crate::grpc) fn request_to_pb(
    r: LocalizationDatasetRequest,
) -> pb::LocalizationDatasetRequest {
    let LocalizationDatasetRequest {
        name,
        robot,
        tools,
        cameras,
        depth_range_mm,
        table_z_mm,
        cuboid,
        samples,
        seed,
        backgrounds_image_set_id,
        distractors,
        lighting,
        noise,
        format,
        backend,
    } = r;
    pb::LocalizationDatasetRequest {
        name,
        robot: Some(robot),
        tools,
        cameras: cameras
            .unwrap_or_default()
            .into_iter()
            .map(|c| pb::CameraSpec {
                name: c.name,
                width: c.width,
                height: c.height,
                fx: c.fx,
                fy: c.fy,
                cx: c.cx,
                cy: c.cy,
                position_mm: Some(vec3_to_pb(c.position_mm)),
                look_at_mm: Some(vec3_to_pb(c.look_at_mm)),
                up: Some(vec3_to_pb(c.up)),
            })
            .collect(),
        near_mm: Some(depth_range_mm[0]),
        far_mm: Some(depth_range_mm[1]),
        table_z_mm: Some(table_z_mm),
        cuboid: cuboid.map(cuboid_to_pb),
        samples: Some(samples as u64),
        seed,
        backgrounds_image_set_id,
        distractors: Some(distractors.min(u32::MAX as usize) as u32),
        lighting: Some(pb::LightingSpec {
            gain_low: Some(lighting.gain[0]),
            gain_high: Some(lighting.gain[1]),
            temperature_low_k: Some(lighting.temperature_k[0]),
            temperature_high_k: Some(lighting.temperature_k[1]),
            highlight: Some(lighting.highlight),
        }),
        noise: Some(noise),
        format: match format {
            PictureFormat::Jpeg => pb::PictureFormat::Jpeg,
            PictureFormat::Png => pb::PictureFormat::Png,
        } as i32,
        backend: match backend {
            SampleBackend::Simulated => pb::LocalizationBackend::Simulated,
            SampleBackend::Cell => pb::LocalizationBackend::Cell,
        } as i32,
    }
}

fn spread_to_pb(s: Spread) -> pb::Spread {
    pb::Spread {
        n: s.n as u64,
        mean: s.mean,
        median: s.median,
        worst: s.worst,
    }
}

pub(in crate::grpc) fn result_to_pb(r: LocalizationDatasetResult) -> pb::LocalizationDatasetResult {
    let LocalizationDatasetResult {
        image_set_id,
        samples,
        pictures,
        cameras,
        cuboid,
        rejections,
        mask_iou,
        removal_error,
        triangulation_labels_mm,
        triangulation_detector_mm,
    } = r;
    let RejectionCounts {
        draws,
        kept,
        outside_cuboid,
        table,
        self_collision,
        tool_hidden,
        arm_behind_tool,
    } = rejections;
    pb::LocalizationDatasetResult {
        image_set_id,
        samples: samples as u64,
        pictures: pictures as u64,
        cameras,
        cuboid: Some(cuboid_to_pb(cuboid)),
        rejections: Some(pb::RejectionCounts {
            draws,
            kept,
            outside_cuboid,
            table,
            self_collision,
            tool_hidden,
            arm_behind_tool,
        }),
        mask_iou: mask_iou.map(spread_to_pb),
        removal_error: removal_error.map(spread_to_pb),
        triangulation_labels_mm: Some(spread_to_pb(triangulation_labels_mm)),
        triangulation_detector_mm: Some(spread_to_pb(triangulation_detector_mm)),
    }
}

/// Largest chunk of the archive in one message (clients decode 4 MiB by default; the
/// labels of a large dataset come as one archive member of several MiB).
const ARCHIVE_CHUNK: usize = 1 << 20;

type ArchiveStream = Pin<Box<dyn Stream<Item = Result<pb::ArchiveChunk, Status>> + Send>>;

type CaptureStream = Pin<Box<dyn Stream<Item = Result<pb::CaptureInstruction, Status>> + Send>>;

fn view_from_pb(v: pb::CapturedView) -> CapturedView {
    let pb::CapturedView {
        sample_id,
        camera,
        joints_deg,
        robot_tool,
        robot,
        background,
        robot_background,
    } = v;
    CapturedView {
        sample_id,
        camera,
        joints_deg,
        robot_tool,
        robot,
        background,
        robot_background,
    }
}

/// One message for the cell, or the status that ends its stream.
fn output_to_pb(out: CaptureOutput) -> Result<pb::CaptureInstruction, Status> {
    use pb::capture_instruction::Instruction;
    let instruction = match out {
        CaptureOutput::Started {
            job_id,
            samples,
            next_sample,
            cameras,
        } => Instruction::Started(pb::CaptureStarted {
            job_id,
            samples,
            next_sample,
            cameras,
        }),
        CaptureOutput::Shoot(c) => Instruction::Shoot(pb::ShootSample {
            sample_id: c.sample_id,
            tool: c.tool,
            joints_deg: c.joints_deg,
        }),
        CaptureOutput::Finished(Ok(result)) => Instruction::Finished(result_to_pb(result)),
        CaptureOutput::Finished(Err(e)) | CaptureOutput::Refused(e) => return Err(status(e)),
    };
    Ok(pb::CaptureInstruction {
        instruction: Some(instruction),
    })
}

#[tonic::async_trait]
impl pb::localization_service_server::LocalizationService for GrpcApi {
    type GetDatasetArchiveStream = ArchiveStream;
    type CaptureStream = CaptureStream;

    async fn capture(
        &self,
        request: Request<tonic::Streaming<pb::CaptureMessage>>,
    ) -> Result<Response<CaptureStream>, Status> {
        use pb::capture_message::Message;
        let mut messages = request.into_inner();
        let job_id = match messages.message().await? {
            Some(pb::CaptureMessage {
                message: Some(Message::Hello(pb::CaptureHello { job_id })),
            }) => job_id,
            _ => {
                return Err(status(UrsaError::invalid(
                    "hello",
                    "the first message names the job (CaptureHello)",
                )));
            }
        };
        // The cell's answers until its stream ends or breaks, or a message is not a view.
        let views = futures::stream::unfold(messages, |mut messages| async move {
            match messages.message().await {
                Ok(Some(pb::CaptureMessage {
                    message: Some(Message::View(v)),
                })) => Some((view_from_pb(v), messages)),
                _ => None,
            }
        });
        let outputs = self
            .ursa
            .attach_cell(&job_id, views)
            .await
            .map_err(status)?;
        // Nothing follows an error status: the stream ends with it.
        let instructions = outputs.map(output_to_pb).scan(false, |ended, item| {
            let out = if *ended { None } else { Some(item) };
            if let Some(Err(_)) = &out {
                *ended = true;
            }
            futures::future::ready(out)
        });
        Ok(Response::new(Box::pin(instructions)))
    }

    async fn get_dataset_archive(
        &self,
        request: Request<pb::GetDatasetArchiveRequest>,
    ) -> Result<Response<ArchiveStream>, Status> {
        let pb::GetDatasetArchiveRequest { id } = request.into_inner();
        let archive = self
            .ursa
            .export_localization_dataset(&id)
            .await
            .map_err(status)?;
        let chunks = archive.flat_map(|part| {
            let messages: Vec<Result<pb::ArchiveChunk, Status>> = match part {
                Ok(bytes) => bytes
                    .chunks(ARCHIVE_CHUNK)
                    .map(|c| Ok(pb::ArchiveChunk { data: c.to_vec() }))
                    .collect(),
                Err(e) => vec![Err(status(e))],
            };
            futures::stream::iter(messages)
        });
        Ok(Response::new(Box::pin(chunks)))
    }
}
