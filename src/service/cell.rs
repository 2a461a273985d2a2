//! A backend driven by someone else: commands go out on one channel and the states and
//! readings come back on another. The gRPC `Drive` session connects these to a real cell's
//! stream; the learner, running on a thread of its own, cannot tell it from the simulator.
//! (It lives in the service layer because it speaks tokio; `robot` stays free of it.)
//!
//! A session is admitted by [`Ursa::start_drive`]: at most `max_drive_sessions` at once
//! (each holds a thread while the cell moves), and a cell that does not answer (or a client
//! that does not read) within the idle timeout ends its session. Sessions never run on
//! tokio's blocking pool, so idle cells cannot starve uploads and clusterings of it.

use std::sync::Arc;
use std::time::Duration;

use futures::{Stream, StreamExt};
use tokio::sync::mpsc;

use super::trajectories::{LearnerSettings, learn_with_backend};
use super::{Ursa, UrsaError};
use crate::robot::{Backend, BackendError};
use crate::trajopt::{IterationReport, LearnOutcome};

/// What a Drive session sends its client, in order: commands for the cell interleaved with
/// the learner's iterations, then one outcome, after which the stream ends.
#[derive(Debug)]
pub enum DriveOutput {
    Command(CellCommand),
    Iteration(IterationReport),
    Finished(Result<LearnOutcome, UrsaError>),
}

/// Limits of Drive sessions.
#[derive(Debug, Clone, Copy)]
pub struct DriveLimits {
    pub max_sessions: usize,
    /// Longest wait for the cell's answer (or for the client to take a command).
    pub idle: Duration,
}

impl Default for DriveLimits {
    fn default() -> Self {
        DriveLimits {
            max_sessions: 64,
            idle: Duration::from_secs(60),
        }
    }
}

/// Joints assumed when a session's cost is estimated before the cell said how many it has.
const MAX_CELL_JOINTS: usize = 12;

impl Ursa {
    /// Starts learning against a cell: checks the settings, admits the session (count and
    /// memory), and runs the learner on a thread of its own. `answers` are the cell's
    /// answers as the transport decoded them (its end ends the session); the stream
    /// returned is everything to send back, ending after the outcome.
    pub fn start_drive<A>(
        &self,
        settings: LearnerSettings,
        answers: A,
    ) -> Result<impl Stream<Item = DriveOutput> + Send + use<A>, UrsaError>
    where
        A: Stream<Item = CellReport> + Send + 'static,
    {
        let params = settings.learn_params(0, 0.1)?;
        self.limits.budget.admit(
            "a Drive session",
            params.cost(MAX_CELL_JOINTS),
            |_| "fewer samples or a shorter horizon".to_string(),
            None,
        )?;
        let limits = self.limits.drive;
        let permit = self
            .drive_sessions
            .clone()
            .try_acquire_owned()
            .map_err(|_| UrsaError::ResourceExhausted {
                what: "a Drive session".into(),
                needed: "one more session".into(),
                limit: format!("{} sessions at once", limits.max_sessions),
                flag: "--max-drive-sessions",
                hint: "retry when a session ends".into(),
            })?;
        let handle = tokio::runtime::Handle::current();
        let (command_tx, command_rx) = mpsc::channel::<CellCommand>(1);
        let (report_tx, report_rx) = mpsc::channel::<CellReport>(1);
        let (event_tx, event_rx) = mpsc::channel::<DriveOutput>(16);
        std::thread::Builder::new()
            .name("ursa-drive".into())
            .spawn(move || {
                let _permit = permit;
                let mut backend = ChannelBackend::new(command_tx, report_rx)
                    .with_idle_timeout(handle.clone(), limits.idle);
                let progress = event_tx.clone();
                let result = learn_with_backend(&settings, &mut backend, &mut |it| {
                    progress
                        .blocking_send(DriveOutput::Iteration(it.clone()))
                        .is_ok()
                });
                let _ = event_tx.blocking_send(DriveOutput::Finished(result));
            })
            .map_err(|e| UrsaError::Unavailable(format!("cannot start a Drive session: {e}")))?;
        // The cell's answers in to the learner; the end of the client's stream drops the
        // sender, which the learner sees as the cell gone.
        tokio::spawn(async move {
            let mut answers = std::pin::pin!(answers);
            while let Some(answer) = answers.next().await {
                if report_tx.send(answer).await.is_err() {
                    break;
                }
            }
        });
        // Commands and events merged in the order they happen, until the outcome.
        let channels = Some((command_rx, event_rx));
        Ok(futures::stream::unfold(channels, |channels| async move {
            let (mut commands, mut events) = channels?;
            let out = tokio::select! {
                Some(c) = commands.recv() => DriveOutput::Command(c),
                event = events.recv() => event?,
            };
            let rest = match out {
                DriveOutput::Finished(_) => None,
                _ => Some((commands, events)),
            };
            Some((out, rest))
        }))
    }

    /// Drive sessions running now.
    pub fn drive_sessions(&self) -> usize {
        self.limits.drive.max_sessions - self.drive_sessions.available_permits()
    }
}

/// The semaphore of Drive sessions.
pub(crate) fn drive_semaphore(limits: DriveLimits) -> Arc<tokio::sync::Semaphore> {
    Arc::new(tokio::sync::Semaphore::new(limits.max_sessions))
}

/// What the cell is asked to do.
#[derive(Debug, Clone, PartialEq)]
pub enum CellCommand {
    Reset,
    Step(Vec<f64>),
}

/// The cell's answer: joint angles (degrees) and the sensor reading.
pub type CellReport = (Vec<f64>, f64);

pub struct ChannelBackend {
    commands: mpsc::Sender<CellCommand>,
    reports: mpsc::Receiver<CellReport>,
    joints: Option<usize>,
    /// The runtime that times the waits, and how long one may last.
    idle: Option<(tokio::runtime::Handle, Duration)>,
}

impl ChannelBackend {
    pub fn new(commands: mpsc::Sender<CellCommand>, reports: mpsc::Receiver<CellReport>) -> Self {
        ChannelBackend {
            commands,
            reports,
            joints: None,
            idle: None,
        }
    }

    /// Gives up on a cell that does not answer within `idle` (from a thread outside the
    /// runtime of `handle`).
    pub fn with_idle_timeout(mut self, handle: tokio::runtime::Handle, idle: Duration) -> Self {
        self.idle = Some((handle, idle));
        self
    }

    /// Sends a command and waits for the answer (blocking: not on an async thread).
    fn exchange(&mut self, command: CellCommand) -> Result<CellReport, BackendError> {
        let (joints, reading) = match &self.idle {
            None => {
                self.commands
                    .blocking_send(command)
                    .map_err(|_| BackendError::Gone)?;
                self.reports.blocking_recv().ok_or(BackendError::Gone)?
            }
            Some((handle, idle)) => {
                let idle = *idle;
                let late = |_| BackendError::Silent {
                    seconds: idle.as_secs(),
                };
                let (commands, reports) = (&self.commands, &mut self.reports);
                handle.block_on(async {
                    tokio::time::timeout(idle, commands.send(command))
                        .await
                        .map_err(late)?
                        .map_err(|_| BackendError::Gone)?;
                    tokio::time::timeout(idle, reports.recv())
                        .await
                        .map_err(late)?
                        .ok_or(BackendError::Gone)
                })?
            }
        };
        if joints.is_empty() || joints.iter().any(|q| !q.is_finite()) || !reading.is_finite() {
            return Err(BackendError::BadAnswer(
                "the cell sent non-finite or empty values".into(),
            ));
        }
        match self.joints {
            Some(n) if n != joints.len() => {
                return Err(BackendError::BadAnswer(format!(
                    "the cell sent {} joints after {n}",
                    joints.len()
                )));
            }
            _ => self.joints = Some(joints.len()),
        }
        Ok((joints, reading))
    }
}

impl Backend for ChannelBackend {
    fn reset(&mut self) -> Result<Vec<f64>, BackendError> {
        Ok(self.exchange(CellCommand::Reset)?.0)
    }

    fn step(&mut self, u: &[f64]) -> Result<(Vec<f64>, f64), BackendError> {
        self.exchange(CellCommand::Step(u.to_vec()))
    }
}
