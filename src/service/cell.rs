//! A backend driven by someone else: commands go out on one channel and the states and
//! readings come back on another. The gRPC `Drive` session connects these to a real cell's
//! stream; the learner, running on a blocking thread, cannot tell it from the simulator.
//! (It lives in the service layer because it speaks tokio; `robot` stays free of it.)

use tokio::sync::mpsc;

use crate::robot::Backend;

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
}

impl ChannelBackend {
    pub fn new(commands: mpsc::Sender<CellCommand>, reports: mpsc::Receiver<CellReport>) -> Self {
        ChannelBackend {
            commands,
            reports,
            joints: None,
        }
    }

    /// Sends a command and waits for the answer (blocking: not on an async thread).
    fn exchange(&mut self, command: CellCommand) -> Result<CellReport, String> {
        self.commands
            .blocking_send(command)
            .map_err(|_| "the cell went away".to_string())?;
        let (joints, reading) = self
            .reports
            .blocking_recv()
            .ok_or_else(|| "the cell went away".to_string())?;
        if joints.is_empty() || joints.iter().any(|q| !q.is_finite()) || !reading.is_finite() {
            return Err("the cell sent non-finite or empty values".into());
        }
        match self.joints {
            Some(n) if n != joints.len() => {
                return Err(format!("the cell sent {} joints after {n}", joints.len()));
            }
            _ => self.joints = Some(joints.len()),
        }
        Ok((joints, reading))
    }
}

impl Backend for ChannelBackend {
    fn reset(&mut self) -> Result<Vec<f64>, String> {
        Ok(self.exchange(CellCommand::Reset)?.0)
    }

    fn step(&mut self, u: &[f64]) -> Result<(Vec<f64>, f64), String> {
        self.exchange(CellCommand::Step(u.to_vec()))
    }
}
