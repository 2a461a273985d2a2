//! Localisation datasets captured by a real cell (thesis chapter 8, issue 22): the samples'
//! configurations are drawn by the plan as for the simulator, the cell is asked to move to
//! each one and sends its cameras' pictures back over gRPC (`LocalizationService.Capture`,
//! the streaming pattern of the trajectory `Drive` session), and the core labels them from
//! the joints the robot reached and removes the robot as for rendered pictures.
//!
//! The rendezvous: a `localization-dataset` job with `backend: cell` is queued as any job;
//! when a worker of this process runs it, it waits for its cell ([`Ursa::wait_for_cell`]);
//! the cell's stream names the job ([`Ursa::attach_cell`]) and is handed to it. The job sends
//! one command per sample and reads one answer per camera; chunks are stored as the
//! simulated job stores them, so the job reports progress, can be cancelled, and resumes
//! after a crash. When the cell's stream breaks (or the cell answers wrongly) the chunk in
//! progress is dropped, the job waits for the cell to come back, and captures that chunk
//! again from its first sample: nothing half-written, nothing captured twice in the set.
//! (The job and the cell's stream must meet in one process: `ursa serve`, which runs the
//! API and the workers together. A worker-only process cannot take a cell's stream.)

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use futures::{Stream, StreamExt};
use image::RgbImage;
use tokio::sync::{mpsc, oneshot};

use super::images::UploadedImage;
use super::jobs::{JobContext, JobSpec};
use super::localization::{
    ChunkRecord, LocalizationDatasetRequest, LocalizationDatasetResult, PictureFormat,
    SampleBackend, gather, made_of,
};
use super::{Ursa, UrsaError};
use crate::model::ImageMetadata;
use crate::stereo::Plan;
use crate::stereo::generate::Shots;

/// What a cell's stream receives, in order: `Started`, one `Shoot` per sample, then the end
/// (`Finished` with the dataset, or `Refused` when this stream's answers were wrong; the
/// job then waits for the cell to connect again).
#[derive(Debug)]
pub enum CaptureOutput {
    Started {
        job_id: String,
        samples: u64,
        /// The sample the job goes on from (its chunk's first: a resumed job starts there).
        next_sample: u64,
        cameras: Vec<String>,
    },
    Shoot(ShootCommand),
    Refused(UrsaError),
    Finished(Result<LocalizationDatasetResult, UrsaError>),
}

/// Move to `joints_deg` holding `tool` and take every camera's four pictures.
#[derive(Debug, Clone, PartialEq)]
pub struct ShootCommand {
    pub sample_id: u64,
    pub tool: String,
    pub joints_deg: Vec<f64>,
}

/// One camera's four pictures of a sample (encoded: JPEG or PNG) and the joints the robot
/// reached, as the cell sends them.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CapturedView {
    pub sample_id: u64,
    pub camera: String,
    pub joints_deg: Vec<f64>,
    pub robot_tool: Vec<u8>,
    pub robot: Vec<u8>,
    pub background: Vec<u8>,
    pub robot_background: Vec<u8>,
}

/// A cell's stream as the job holds it.
pub(crate) struct CellLink {
    out: mpsc::Sender<CaptureOutput>,
    views: mpsc::Receiver<CapturedView>,
}

impl CellLink {
    /// Ends the stream with the dataset (or the job's error).
    pub(crate) async fn finish(self, result: Result<LocalizationDatasetResult, UrsaError>) {
        let _ = self.out.send(CaptureOutput::Finished(result)).await;
    }
}

/// Jobs of this process waiting for their cell, by job id.
#[derive(Default)]
pub(crate) struct CaptureCells {
    waiting: Mutex<HashMap<String, oneshot::Sender<CellLink>>>,
}

/// Removes a job's wait when the wait ends, however it ends.
struct Waiting<'a> {
    cells: &'a CaptureCells,
    job_id: &'a str,
}

impl Drop for Waiting<'_> {
    fn drop(&mut self) {
        if let Ok(mut waiting) = self.cells.waiting.lock() {
            waiting.remove(self.job_id);
        }
    }
}

/// Longest wait for a cell (at the start, and after its stream broke), in idle timeouts.
const WAIT_IN_IDLES: u32 = 5;
/// Streams a job takes from its cell in all before it gives up (broken or wrong ones).
pub(crate) const MAX_CELL_STREAMS: usize = 20;
/// How far the reached joints may be from the commanded ones, degrees.
const JOINT_TOLERANCE_DEG: f64 = 0.5;

/// Why a chunk's capture stopped.
pub(crate) enum CaptureFault {
    /// The stream is gone or silent: wait for the cell to connect again.
    Lost(String),
    /// The cell's answer was wrong: tell it, and wait for it to connect again.
    Wrong(UrsaError),
    /// The job cannot go on (cancelled, the store failed).
    Job(UrsaError),
}

impl From<UrsaError> for CaptureFault {
    fn from(e: UrsaError) -> Self {
        CaptureFault::Job(e)
    }
}

impl Ursa {
    /// `LocalizationService.Capture`: hands a cell's stream to the job it names, once a
    /// worker of this process runs that job. `views` are the cell's answers as the transport
    /// decoded them; the stream returned is everything to send back.
    pub async fn attach_cell<V>(
        &self,
        job_id: &str,
        views: V,
    ) -> Result<impl Stream<Item = CaptureOutput> + Send + use<V>, UrsaError>
    where
        V: Stream<Item = CapturedView> + Send + 'static,
    {
        let job = self.get_job(job_id).await?;
        let cell_backed = matches!(
            JobSpec::from_json(job.kind, &job.params),
            Ok(JobSpec::LocalizationDataset(LocalizationDatasetRequest {
                backend: SampleBackend::Cell,
                ..
            }))
        );
        if !cell_backed {
            return Err(UrsaError::invalid(
                "job_id",
                format!("job {job_id} is not a localization-dataset job with backend \"cell\""),
            ));
        }
        if job.status.is_terminal() {
            return Err(UrsaError::invalid(
                "job_id",
                format!("job {job_id} is {}", job.status.as_str()),
            ));
        }
        // The job may not have been claimed yet: wait for it as long as a cell's answer.
        let deadline = Instant::now() + self.limits.drive.idle;
        let handover = loop {
            let taken = self
                .capture_cells
                .waiting
                .lock()
                .map_err(|_| UrsaError::Internal("capture registry poisoned".into()))?
                .remove(job_id);
            if let Some(tx) = taken {
                break tx;
            }
            if Instant::now() >= deadline {
                return Err(UrsaError::Unavailable(format!(
                    "job {job_id} is not waiting for a cell in this process: a cell connects to \
                     the `ursa serve` process whose worker runs the job (it may be queued \
                     behind others, or another cell is connected to it)"
                )));
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        };
        let (out_tx, out_rx) = mpsc::channel::<CaptureOutput>(4);
        let (views_tx, views_rx) = mpsc::channel::<CapturedView>(4);
        handover
            .send(CellLink {
                out: out_tx,
                views: views_rx,
            })
            .map_err(|_| UrsaError::Unavailable(format!("job {job_id} stopped waiting")))?;
        tokio::spawn(async move {
            let mut views = std::pin::pin!(views);
            while let Some(view) = views.next().await {
                if views_tx.send(view).await.is_err() {
                    break;
                }
            }
        });
        Ok(tokio_stream::wrappers::ReceiverStream::new(out_rx))
    }

    /// Waits (cancellably, at most [`WAIT_IN_IDLES`] idle timeouts) for the job's cell, and
    /// tells it where the job stands.
    pub(crate) async fn wait_for_cell(
        &self,
        ctx: &JobContext,
        plan: &Plan,
        samples: usize,
        next_sample: usize,
    ) -> Result<CellLink, UrsaError> {
        let (tx, rx) = oneshot::channel();
        {
            let mut waiting = self
                .capture_cells
                .waiting
                .lock()
                .map_err(|_| UrsaError::Internal("capture registry poisoned".into()))?;
            waiting.insert(ctx.job_id.clone(), tx);
        }
        let _waiting = Waiting {
            cells: &self.capture_cells,
            job_id: &ctx.job_id,
        };
        ctx.report(
            next_sample as f64 / samples as f64,
            format!(
                "{next_sample}/{samples} samples; waiting for the cell (LocalizationService.Capture, job_id {})",
                ctx.job_id
            ),
        );
        let limit = self.limits.drive.idle * WAIT_IN_IDLES;
        let link = match within(ctx, limit, rx).await? {
            Some(Ok(link)) => link,
            Some(Err(_)) => {
                return Err(UrsaError::Internal("the capture wait was dropped".into()));
            }
            None => {
                return Err(UrsaError::Unavailable(format!(
                    "no cell connected to job {} within {} s",
                    ctx.job_id,
                    limit.as_secs()
                )));
            }
        };
        let started = CaptureOutput::Started {
            job_id: ctx.job_id.clone(),
            samples: samples as u64,
            next_sample: next_sample as u64,
            cameras: plan.cameras.iter().map(|c| c.name.clone()).collect(),
        };
        // A cell gone already is found out by the first command.
        let _ = link.out.send(started).await;
        Ok(link)
    }

    /// Captures sample `index`: the command out, every camera's answer back, the pictures
    /// decoded and checked against the rig.
    pub(crate) async fn capture_sample(
        &self,
        plan: &std::sync::Arc<Plan>,
        index: usize,
        link: &mut CellLink,
        ctx: &JobContext,
    ) -> Result<crate::stereo::Sample, CaptureFault> {
        let idle = self.limits.drive.idle;
        let p = plan.clone();
        let config = tokio::task::spawn_blocking(move || p.configuration(index))
            .await
            .map_err(|e| UrsaError::Internal(format!("sample {index}: {e}")))?
            .map_err(|crate::stereo::StereoError::Invalid { message, .. }| {
                UrsaError::Internal(message)
            })?;
        let command = ShootCommand {
            sample_id: index as u64,
            tool: plan.tools[config.tool].name.to_string(),
            joints_deg: config.joints_deg.clone(),
        };
        match within(ctx, idle, link.out.send(CaptureOutput::Shoot(command))).await? {
            Some(Ok(())) => {}
            Some(Err(_)) => return Err(CaptureFault::Lost("the cell's stream ended".into())),
            None => {
                return Err(CaptureFault::Lost(
                    "the cell did not read its command".into(),
                ));
            }
        }
        let mut views: Vec<Option<CapturedView>> = vec![None; plan.cameras.len()];
        for _ in 0..plan.cameras.len() {
            let view = match within(ctx, idle, link.views.recv()).await? {
                Some(Some(view)) => view,
                Some(None) => return Err(CaptureFault::Lost("the cell's stream ended".into())),
                None => {
                    return Err(CaptureFault::Lost(format!(
                        "the cell sent no pictures of sample {index} within {} s",
                        idle.as_secs()
                    )));
                }
            };
            let wrong = |field: &str, message: String| {
                CaptureFault::Wrong(UrsaError::invalid(format!("sample.{field}"), message))
            };
            if view.sample_id != index as u64 {
                return Err(wrong(
                    "sample_id",
                    format!(
                        "pictures of sample {} when {index} was asked",
                        view.sample_id
                    ),
                ));
            }
            let Some(k) = plan.cameras.iter().position(|c| c.name == view.camera) else {
                return Err(wrong(
                    "camera",
                    format!("no camera {:?} in the rig", view.camera),
                ));
            };
            if views[k].is_some() {
                return Err(wrong(
                    "camera",
                    format!("camera {:?} twice for sample {index}", view.camera),
                ));
            }
            let reached = &view.joints_deg;
            let off = reached.len() != config.joints_deg.len()
                || reached
                    .iter()
                    .zip(&config.joints_deg)
                    .any(|(r, q)| !r.is_finite() || (r - q).abs() > JOINT_TOLERANCE_DEG);
            if off {
                return Err(wrong(
                    "joints_deg",
                    format!(
                        "the reached joints {reached:?} are not within {JOINT_TOLERANCE_DEG} degrees of the commanded {:?}",
                        config.joints_deg
                    ),
                ));
            }
            views[k] = Some(view);
        }
        let views: Vec<CapturedView> = views.into_iter().flatten().collect();
        let p = plan.clone();
        let sample = tokio::task::spawn_blocking(move || assemble(&p, &config, views))
            .await
            .map_err(|e| UrsaError::Internal(format!("sample {index}: {e}")))?
            .map_err(CaptureFault::Wrong)?;
        Ok(sample)
    }
}

/// `work`'s output, or none when it takes longer than `idle`; a cancelled job stops waiting
/// within a fifth of a second (a cell may take seconds per sample, or minutes to connect).
async fn within<T>(
    ctx: &JobContext,
    idle: Duration,
    work: impl std::future::Future<Output = T>,
) -> Result<Option<T>, UrsaError> {
    let deadline = Instant::now() + idle;
    let mut work = std::pin::pin!(work);
    loop {
        if ctx.should_stop() {
            return Err(UrsaError::Cancelled);
        }
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Ok(None);
        }
        if let Ok(out) = tokio::time::timeout(left.min(Duration::from_millis(200)), &mut work).await
        {
            return Ok(Some(out));
        }
    }
}

/// The sample from the cell's pictures (in the rig's camera order): decoded within the
/// camera's size, labelled from the first camera's reached joints.
fn assemble(
    plan: &Plan,
    config: &crate::stereo::generate::Configuration,
    views: Vec<CapturedView>,
) -> Result<crate::stereo::Sample, UrsaError> {
    let reached = views
        .first()
        .map(|v| v.joints_deg.clone())
        .unwrap_or_default();
    let mut shots = Vec::with_capacity(views.len());
    for (view, cam) in views.into_iter().zip(&plan.cameras) {
        let decode = |bytes: &[u8], kind: &str| -> Result<RgbImage, UrsaError> {
            let field = format!("sample.{kind}");
            let mut reader = image::ImageReader::new(std::io::Cursor::new(bytes))
                .with_guessed_format()
                .map_err(|e| UrsaError::invalid(field.as_str(), e.to_string()))?;
            let mut limits = image::Limits::default();
            limits.max_image_width = Some(cam.width);
            limits.max_image_height = Some(cam.height);
            reader.limits(limits);
            let im = reader
                .decode()
                .map_err(|e| {
                    UrsaError::invalid(field.as_str(), format!("camera {}: {e}", cam.name))
                })?
                .to_rgb8();
            if im.dimensions() != (cam.width, cam.height) {
                return Err(UrsaError::invalid(
                    field,
                    format!(
                        "camera {} takes {} x {} pictures, not {} x {}",
                        cam.name,
                        cam.width,
                        cam.height,
                        im.width(),
                        im.height()
                    ),
                ));
            }
            Ok(im)
        };
        shots.push(Shots {
            robot_tool: decode(&view.robot_tool, "robot_tool")?,
            robot: decode(&view.robot, "robot")?,
            background: decode(&view.background, "background")?,
            robot_background: decode(&view.robot_background, "robot_background")?,
        });
    }
    Ok(plan.assemble(config, &reached, shots))
}

/// The job's side of its cell: the stream it holds now (if any), and how many it took.
pub(crate) struct CellSession {
    link: Option<CellLink>,
    streams: usize,
    samples: usize,
}

impl CellSession {
    pub(crate) fn new(samples: usize) -> CellSession {
        CellSession {
            link: None,
            streams: 0,
            samples,
        }
    }

    /// Ends the cell's stream with the dataset.
    pub(crate) async fn finish(mut self, result: &LocalizationDatasetResult) {
        if let Some(link) = self.link.take() {
            link.finish(Ok(result.clone())).await;
        }
    }
}

impl Drop for CellSession {
    /// A job that stops early (cancelled, failed) ends its cell's stream with a reason.
    fn drop(&mut self) {
        if let Some(link) = self.link.take() {
            let _ = link
                .out
                .try_send(CaptureOutput::Finished(Err(UrsaError::Unavailable(
                    "the job stopped before the dataset was complete: see its status".into(),
                ))));
        }
    }
}

impl Ursa {
    /// The chunk `range` captured by the cell: every sample of it over one stream (waiting
    /// for the cell, and starting the chunk again, when a stream breaks or answers wrongly).
    pub(crate) async fn capture_chunk(
        &self,
        plan: &std::sync::Arc<Plan>,
        range: std::ops::Range<usize>,
        format: PictureFormat,
        ctx: &JobContext,
        session: &mut CellSession,
    ) -> Result<(Vec<(UploadedImage, ImageMetadata)>, ChunkRecord), UrsaError> {
        loop {
            if session.link.is_none() {
                if session.streams >= MAX_CELL_STREAMS {
                    return Err(UrsaError::Unavailable(format!(
                        "the cell's stream broke or answered wrongly {MAX_CELL_STREAMS} times"
                    )));
                }
                let link = self
                    .wait_for_cell(ctx, plan, session.samples, range.start)
                    .await?;
                session.link = Some(link);
                session.streams += 1;
            }
            let Some(link) = session.link.as_mut() else {
                continue;
            };
            let mut made = Vec::with_capacity(range.len());
            let mut fault = None;
            for index in range.clone() {
                if ctx.should_stop() {
                    return Err(UrsaError::Cancelled);
                }
                match self.capture_sample(plan, index, link, ctx).await {
                    Ok(sample) => {
                        let p = plan.clone();
                        let m = tokio::task::spawn_blocking(move || made_of(&p, &sample, format))
                            .await
                            .map_err(|e| UrsaError::Internal(format!("sample {index}: {e}")))??;
                        made.push(m);
                    }
                    Err(f) => {
                        fault = Some(f);
                        break;
                    }
                }
            }
            let Some(fault) = fault else {
                return Ok(gather(made));
            };
            // The chunk's captures are dropped: it starts again over the next stream.
            let reason = match fault {
                // The session keeps the stream: dropping it ends the stream with a reason.
                CaptureFault::Job(e) => return Err(e),
                CaptureFault::Wrong(e) => {
                    let reason = e.to_string();
                    if let Some(link) = session.link.take() {
                        let _ = link.out.send(CaptureOutput::Refused(e)).await;
                    }
                    reason
                }
                CaptureFault::Lost(reason) => {
                    session.link = None;
                    reason
                }
            };
            tracing::warn!(job = %ctx.job_id, chunk_start = range.start, %reason, "cell stream dropped");
            ctx.log(serde_json::json!({
                "cell_stream": "dropped",
                "reason": reason,
                "chunk_start": range.start,
            }));
        }
    }
}
