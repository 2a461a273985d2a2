//! Stereo localisation datasets (thesis chapter 8) in the core: the `localization-dataset`
//! job that makes the samples into an image set, its labels and result (the request and its
//! checks: [`super::localization_request`]; the export: [`super::localization_export`]).
//!
//! The job is resumable: samples are made in chunks (rendered, or captured by a cell:
//! [`super::capture`]); a chunk's labels are saved as the checkpoint `chunk/K`, then its
//! pictures appended to the set in one transaction. A resumed job counts the set's pictures
//! to know the chunks done, and makes the others again (a rendered sample is a function of
//! the seed and its index; a captured one is captured again).

use image::RgbImage;
use serde::{Deserialize, Serialize};

use super::images::UploadedImage;
use super::jobs::JobContext;
use super::{Ursa, UrsaError};
use crate::model::ImageMetadata;
use crate::stereo::generate::PictureKind;
use crate::stereo::{Camera, Plan, Rejections, Sample, baseline};

pub use super::localization_request::{
    CameraSpec, CuboidSpec, LightingSpec, LocalizationDatasetRequest, MAX_SAMPLES, PictureFormat,
    SampleBackend,
};

/// Samples made (in parallel) and stored together.
pub(crate) const CHUNK: usize = 16;
/// Backgrounds read from an image set, at most.
const MAX_BACKDROPS: usize = 32;

/// One camera's labels of a sample.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct CameraLabel {
    pub camera: String,
    /// The tool tip in the camera's frame (x right, y down, z forward), mm.
    pub tip_mm: [f64; 3],
    pub axis: [f64; 3],
    /// The tip's pixel coordinates (pixel `(i, j)` spans `[i, i + 1) x [j, j + 1)`).
    pub pixel: [f64; 2],
    /// File names of the sample's pictures of this camera, by kind.
    pub pictures: std::collections::BTreeMap<String, String>,
}

/// A sample's labels: one line of `labels.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct SampleLabel {
    pub sample_id: u64,
    pub tool: String,
    pub joints_deg: Vec<f64>,
    /// The tool tip in the robot base frame, mm.
    pub tip_mm: [f64; 3],
    /// The tool's axis (towards the tip) in the base frame.
    pub axis: [f64; 3],
    pub cameras: Vec<CameraLabel>,
}

/// What a chunk of samples left behind besides its pictures (the checkpoint `chunk/K`).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub(crate) struct ChunkRecord {
    labels: Vec<SampleLabel>,
    rejections: Rejections,
    mask_iou: Vec<f64>,
    removal_error: Vec<f64>,
    /// Triangulation errors from the labels' pixels, mm.
    labels_mm: Vec<f64>,
    /// Triangulation errors from the detector's pixels (none: nothing detected), mm.
    detector_mm: Vec<Option<f64>>,
}

/// A summary of values: mean, median and the worst (all 0 when `n` is 0).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct Spread {
    pub n: usize,
    pub mean: f64,
    pub median: f64,
    /// The least (for IoU) or the greatest (for errors).
    pub worst: f64,
}

fn spread(values: &[f64], worst_is_low: bool) -> Spread {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 {
        // Zeros, not NaN: JSON has no NaN (it would be written null and not read back).
        return Spread {
            n,
            mean: 0.0,
            median: 0.0,
            worst: 0.0,
        };
    }
    Spread {
        n,
        mean: v.iter().sum::<f64>() / n as f64,
        median: v[n / 2],
        worst: if worst_is_low { v[0] } else { v[n - 1] },
    }
}

/// How many draws each sampling rule rejected.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct RejectionCounts {
    pub draws: u64,
    pub kept: u64,
    pub outside_cuboid: u64,
    pub table: u64,
    pub self_collision: u64,
    pub tool_hidden: u64,
    pub arm_behind_tool: u64,
}

impl From<Rejections> for RejectionCounts {
    fn from(r: Rejections) -> Self {
        RejectionCounts {
            draws: r.draws(),
            kept: r.kept,
            outside_cuboid: r.outside_cuboid,
            table: r.table,
            self_collision: r.self_collision,
            tool_hidden: r.tool_hidden,
            arm_behind_tool: r.arm_behind_tool,
        }
    }
}

/// The result of a `localization-dataset` job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct LocalizationDatasetResult {
    /// The image set holding the pictures (metadata `sample_id`, `camera`, `kind`).
    pub image_set_id: String,
    pub samples: usize,
    pub pictures: usize,
    pub cameras: Vec<String>,
    /// The volume the tool tip was sampled in.
    pub cuboid: CuboidSpec,
    pub rejections: RejectionCounts,
    /// The robot mask against the renderer's, per camera and sample (none for a cell: no
    /// ground truth there).
    pub mask_iou: Option<Spread>,
    /// Mean absolute difference of each robot-free picture from the scene rendered without
    /// the arm, grey levels (none for a cell).
    pub removal_error: Option<Spread>,
    /// Baseline: the tip triangulated from the labels' pixels (the labels' consistency), mm.
    pub triangulation_labels_mm: Spread,
    /// Baseline: the tip triangulated from a background-difference detector on the
    /// robot-free pictures, mm (`n`: samples where both cameras detected it).
    pub triangulation_detector_mm: Spread,
}

/// File name of a picture in the set and in the export.
fn picture_name(sample: usize, camera: &str, kind: PictureKind, format: PictureFormat) -> String {
    let ext = match format {
        PictureFormat::Jpeg => "jpg",
        PictureFormat::Png => "png",
    };
    format!("s{sample:06}_{camera}_{}.{ext}", kind.as_str())
}

fn encode(im: &RgbImage, format: PictureFormat) -> Result<Vec<u8>, UrsaError> {
    let mut out = std::io::Cursor::new(Vec::new());
    let done = match format {
        PictureFormat::Jpeg => {
            let encoder = jpeg_encoder::Encoder::new(out.get_mut(), 95);
            let (w, h) = (im.width(), im.height());
            return match (u16::try_from(w), u16::try_from(h)) {
                (Ok(w), Ok(h)) => encoder
                    .encode(im.as_raw(), w, h, jpeg_encoder::ColorType::Rgb)
                    .map(|()| out.into_inner())
                    .map_err(|e| UrsaError::Internal(format!("encoding a picture: {e}"))),
                _ => Err(UrsaError::Internal(format!(
                    "{w} x {h}: too large for JPEG"
                ))),
            };
        }
        PictureFormat::Png => {
            use image::ImageEncoder;
            image::codecs::png::PngEncoder::new_with_quality(
                &mut out,
                image::codecs::png::CompressionType::Fast,
                image::codecs::png::FilterType::Adaptive,
            )
            .write_image(
                im.as_raw(),
                im.width(),
                im.height(),
                image::ExtendedColorType::Rgb8,
            )
        }
    };
    done.map_err(|e| UrsaError::Internal(format!("encoding a picture: {e}")))?;
    Ok(out.into_inner())
}

/// A made sample's pictures (encoded, with their metadata) and its chunk record share.
pub(crate) struct Made {
    files: Vec<(UploadedImage, ImageMetadata)>,
    record: ChunkRecord,
}

fn make(
    plan: &Plan,
    index: usize,
    backdrops: &[RgbImage],
    format: PictureFormat,
) -> Result<Made, UrsaError> {
    let sample: Sample = plan.sample(index, backdrops).map_err(
        |crate::stereo::StereoError::Invalid { message, .. }| UrsaError::Internal(message),
    )?;
    made_of(plan, &sample, format)
}

/// A sample's encoded pictures, labels and checks, however it was made.
pub(crate) fn made_of(
    plan: &Plan,
    sample: &Sample,
    format: PictureFormat,
) -> Result<Made, UrsaError> {
    let index = sample.index;
    let mut files = Vec::new();
    let mut cameras = Vec::new();
    for view in &sample.views {
        let mut pictures = std::collections::BTreeMap::new();
        for (kind, im) in &view.pictures {
            let name = picture_name(index, &view.camera, *kind, format);
            pictures.insert(kind.as_str().to_string(), name.clone());
            files.push((
                UploadedImage {
                    file_name: name,
                    bytes: encode(im, format)?,
                },
                ImageMetadata {
                    sample_id: Some(index as u64),
                    camera: Some(view.camera.clone()),
                    kind: Some(kind.as_str().to_string()),
                    ..ImageMetadata::default()
                },
            ));
        }
        cameras.push(CameraLabel {
            camera: view.camera.clone(),
            tip_mm: view.tip_camera_mm,
            axis: view.axis_camera,
            pixel: view.pixel,
            pictures,
        });
    }
    // The classical baselines, on the pictures as made.
    let p: Vec<_> = plan.cameras.iter().map(Camera::projection_matrix).collect();
    let truth = nalgebra::Vector3::from(sample.tip_mm);
    let pixels: Vec<[f64; 2]> = sample.views.iter().map(|v| v.pixel).collect();
    let labels_mm = baseline::triangulate(&p, &pixels).map_or(f64::NAN, |x| (x - truth).norm());
    let detected: Option<Vec<[f64; 2]>> = (0..sample.views.len())
        .map(|k| {
            baseline::detect_tip(
                sample.picture(k, PictureKind::RobotFree),
                sample.picture(k, PictureKind::Background),
                &sample.views[k].robot_mask,
                (5.0 * plan.noise).clamp(12.0, 250.0) as u8,
            )
        })
        .collect();
    let detector_mm = detected
        .and_then(|uv| baseline::triangulate(&p, &uv))
        .map(|x| (x - truth).norm());
    let record = ChunkRecord {
        labels: vec![SampleLabel {
            sample_id: index as u64,
            tool: sample.tool.clone(),
            joints_deg: sample.joints_deg.clone(),
            tip_mm: sample.tip_mm,
            axis: sample.axis,
            cameras,
        }],
        rejections: sample.rejections,
        // NaN without a renderer's truth (a cell's samples): left out.
        mask_iou: sample
            .views
            .iter()
            .map(|v| v.mask_iou)
            .filter(|v| v.is_finite())
            .collect(),
        removal_error: sample
            .views
            .iter()
            .map(|v| v.removal_error)
            .filter(|v| v.is_finite())
            .collect(),
        labels_mm: vec![labels_mm],
        detector_mm: vec![detector_mm],
    };
    Ok(Made { files, record })
}

impl ChunkRecord {
    fn add(&mut self, o: ChunkRecord) {
        self.labels.extend(o.labels);
        self.rejections.add(&o.rejections);
        self.mask_iou.extend(o.mask_iou);
        self.removal_error.extend(o.removal_error);
        self.labels_mm.extend(o.labels_mm);
        self.detector_mm.extend(o.detector_mm);
    }
}

/// Pictures stored per sample.
fn pictures_per_sample(plan: &Plan) -> usize {
    plan.cameras.len() * 5
}

impl Ursa {
    /// What a dataset request names exists, and its memory fits the budget.
    pub(crate) async fn admit_localization(
        &self,
        request: &LocalizationDatasetRequest,
    ) -> Result<(), UrsaError> {
        // The plan itself was checked by `JobSpec::check` just before.
        if let Some(id) = &request.backgrounds_image_set_id {
            let set = self.get_image_set_meta(id).await.map_err(|e| match e {
                UrsaError::NotFound { .. } => {
                    UrsaError::invalid("backgrounds_image_set_id", format!("no image set {id}"))
                }
                other => other,
            })?;
            if set.n_images == 0 {
                return Err(UrsaError::invalid(
                    "backgrounds_image_set_id",
                    "the image set has no images",
                ));
            }
        }
        let bytes = request.memory_bytes(rayon::current_num_threads());
        let limit = self.limits.budget.max_request_memory;
        if bytes > limit {
            return Err(UrsaError::invalid(
                "cameras",
                format!(
                    "making {CHUNK} samples at once needs about {} MB, over the budget of {} MB: smaller pictures",
                    bytes >> 20,
                    limit >> 20
                ),
            ));
        }
        Ok(())
    }

    /// Renders the dataset's samples into its image set, chunk by chunk (resuming after the
    /// chunks already stored), and sums up the labels' checks and the baselines.
    pub(crate) async fn generate_localization_dataset(
        &self,
        request: &LocalizationDatasetRequest,
        ctx: &JobContext,
    ) -> Result<LocalizationDatasetResult, UrsaError> {
        let plan = std::sync::Arc::new(request.plan()?);
        let backdrops = std::sync::Arc::new(self.backdrops(request).await?);
        let set_id = match self.store.load_checkpoint(&ctx.job_id, "image_set").await? {
            Some(id) => id,
            None => {
                let name = request
                    .name
                    .clone()
                    .unwrap_or_else(|| format!("localization-{}", ctx.job_id));
                let meta = self.create_empty_image_set(Some(name)).await?;
                self.store
                    .save_checkpoint(&ctx.job_id, "image_set", &meta.id)
                    .await?;
                meta.id
            }
        };
        let per_sample = pictures_per_sample(&plan);
        let n = request.samples;
        let chunks = n.div_ceil(CHUNK);
        let mut total = ChunkRecord::default();
        let mut cell: Option<super::capture::CellSession> = None;
        let stored = self.get_image_set_meta(&set_id).await?.n_images;
        // Chunks whose pictures are all stored (the last one may hold fewer samples).
        let done_chunks = (0..chunks)
            .take_while(|k| ((k + 1) * CHUNK).min(n) * per_sample <= stored)
            .count();
        for k in 0..chunks {
            if ctx.should_stop() {
                return Err(UrsaError::Cancelled);
            }
            let range = k * CHUNK..((k + 1) * CHUNK).min(n);
            let key = format!("chunk/{k}");
            let (plan, backdrops) = (plan.clone(), backdrops.clone());
            let format = request.format;
            let record = if k < done_chunks {
                match self.store.load_checkpoint(&ctx.job_id, &key).await? {
                    Some(text) => serde_json::from_str(&text)
                        .map_err(|e| UrsaError::Internal(format!("checkpoint {key}: {e}")))?,
                    None if request.backend == SampleBackend::Cell => {
                        return Err(UrsaError::Internal(format!(
                            "{key}: pictures stored without their labels"
                        )));
                    }
                    None => {
                        // Stored before its labels were (by an older version, which saved
                        // the labels second): the labels made again, no pictures.
                        let record = tokio::task::spawn_blocking(move || {
                            chunk(&plan, range, &backdrops, format).map(|(_, r)| r)
                        })
                        .await
                        .map_err(|e| UrsaError::Internal(format!("samples: {e}")))??;
                        self.save_chunk(&ctx.job_id, &key, &record).await?;
                        record
                    }
                }
            } else {
                let (files, record) = match request.backend {
                    SampleBackend::Simulated => {
                        tokio::task::spawn_blocking(move || chunk(&plan, range, &backdrops, format))
                            .await
                            .map_err(|e| UrsaError::Internal(format!("samples: {e}")))??
                    }
                    SampleBackend::Cell => {
                        let cell = cell.get_or_insert_with(|| super::capture::CellSession::new(n));
                        self.capture_chunk(&plan, range, format, ctx, cell).await?
                    }
                };
                let (files, metadata): (Vec<_>, Vec<_>) = files.into_iter().unzip();
                // The labels first: a chunk whose pictures are stored always has them (a
                // cell's cannot be made again). Labels without pictures are overwritten
                // when the chunk is made again after a crash.
                self.save_chunk(&ctx.job_id, &key, &record).await?;
                self.add_images(&set_id, None, files, Some(metadata))
                    .await?;
                record
            };
            total.add(record);
            let made = ((k + 1) * CHUNK).min(n);
            ctx.report(made as f64 / n as f64, format!("{made}/{n} samples"));
        }
        let c = plan.cuboid;
        let result = LocalizationDatasetResult {
            image_set_id: set_id,
            samples: n,
            pictures: n * per_sample,
            cameras: plan.cameras.iter().map(|c| c.name.clone()).collect(),
            cuboid: CuboidSpec {
                min_mm: c.min_mm,
                max_mm: c.max_mm,
            },
            rejections: total.rejections.into(),
            mask_iou: (!total.mask_iou.is_empty()).then(|| spread(&total.mask_iou, true)),
            removal_error: (!total.removal_error.is_empty())
                .then(|| spread(&total.removal_error, false)),
            triangulation_labels_mm: spread(&total.labels_mm, false),
            triangulation_detector_mm: spread(
                &total
                    .detector_mm
                    .iter()
                    .flatten()
                    .copied()
                    .collect::<Vec<_>>(),
                false,
            ),
        };
        if let Some(cell) = cell {
            cell.finish(&result).await;
        }
        Ok(result)
    }

    async fn save_chunk(
        &self,
        job: &str,
        key: &str,
        record: &ChunkRecord,
    ) -> Result<(), UrsaError> {
        let text = serde_json::to_string(record)
            .map_err(|e| UrsaError::Internal(format!("checkpoint {key}: {e}")))?;
        self.store.save_checkpoint(job, key, &text).await?;
        Ok(())
    }

    /// The backgrounds of a request, decoded (at most [`MAX_BACKDROPS`] of the set's pictures).
    async fn backdrops(
        &self,
        request: &LocalizationDatasetRequest,
    ) -> Result<Vec<RgbImage>, UrsaError> {
        let Some(id) = &request.backgrounds_image_set_id else {
            return Ok(Vec::new());
        };
        let images = self.pictures_of(id).await?;
        let mut out = Vec::new();
        for im in images.iter().take(MAX_BACKDROPS) {
            let bytes = self.picture_bytes(im).await?;
            // Checked when uploaded (size, pixel count): decoding it is bounded.
            let decoded = tokio::task::spawn_blocking(move || image::load_from_memory(&bytes))
                .await
                .map_err(|e| UrsaError::Internal(format!("background: {e}")))?
                .map_err(|e| {
                    UrsaError::invalid("backgrounds_image_set_id", format!("{}: {e}", im.file_name))
                })?;
            out.push(decoded.to_rgb8());
        }
        Ok(out)
    }

    /// The labels of a finished dataset's samples, in order (its `labels.jsonl`).
    pub async fn localization_labels(
        &self,
        id: &str,
    ) -> Result<(LocalizationDatasetResult, Vec<SampleLabel>), UrsaError> {
        let job = self.get_localization_dataset(id).await?;
        let result: LocalizationDatasetResult = match &job.result {
            Some(r) => serde_json::from_value(r.clone())
                .map_err(|e| UrsaError::Internal(format!("dataset {id}: {e}")))?,
            None => {
                return Err(UrsaError::invalid(
                    "id",
                    format!(
                        "dataset {id} is {}: its export is ready once it has finished",
                        job.status.as_str()
                    ),
                ));
            }
        };
        let mut labels = Vec::with_capacity(result.samples);
        for k in 0..result.samples.div_ceil(CHUNK) {
            let key = format!("chunk/{k}");
            let text =
                self.store.load_checkpoint(id, &key).await?.ok_or_else(|| {
                    UrsaError::Internal(format!("dataset {id}: {key} is missing"))
                })?;
            let record: ChunkRecord = serde_json::from_str(&text)
                .map_err(|e| UrsaError::Internal(format!("dataset {id}, {key}: {e}")))?;
            labels.extend(record.labels);
        }
        Ok((result, labels))
    }
}

/// The samples of `range`, made in parallel, in order.
fn chunk(
    plan: &Plan,
    range: std::ops::Range<usize>,
    backdrops: &[RgbImage],
    format: PictureFormat,
) -> Result<(Vec<(UploadedImage, ImageMetadata)>, ChunkRecord), UrsaError> {
    use rayon::prelude::*;
    let made: Vec<Made> = range
        .into_par_iter()
        .map(|i| make(plan, i, backdrops, format))
        .collect::<Result<_, _>>()?;
    Ok(gather(made))
}

/// A chunk's pictures and record from its samples, in order.
pub(crate) fn gather(made: Vec<Made>) -> (Vec<(UploadedImage, ImageMetadata)>, ChunkRecord) {
    let mut files = Vec::new();
    let mut record = ChunkRecord::default();
    for m in made {
        files.extend(m.files);
        record.add(m.record);
    }
    (files, record)
}
