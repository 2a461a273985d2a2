//! Camera-pose requests (thesis section 6.3.2): checked, then computed by [`crate::views`].

use serde::{Deserialize, Serialize};

use super::UrsaError;
use crate::views::{CameraPose, Intrinsics, camera_pose, radius};

/// Most candidate poses in one request.
pub const MAX_CANDIDATES: usize = 10_000;

/// The body of `POST /v1/camera-poses`.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CameraPosesRequest {
    pub center_m: [f64; 3],
    pub size_m: [f64; 3],
    pub intrinsics: Intrinsics,
    pub candidates: Vec<Candidate>,
    /// Reachability by a simulated arm: not built yet (rejected when given).
    #[serde(default)]
    pub robot: Option<String>,
}

#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Candidate {
    pub theta_deg: f64,
    pub phi_deg: f64,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct CameraPoses {
    pub radius_m: f64,
    pub poses: Vec<CameraPose>,
}

impl CameraPosesRequest {
    pub fn compute(&self) -> Result<CameraPoses, UrsaError> {
        if self.center_m.iter().any(|v| !v.is_finite()) {
            return Err(UrsaError::invalid(
                "center_m",
                "must be three finite numbers (m)",
            ));
        }
        if self.size_m.iter().any(|v| !(v.is_finite() && *v >= 0.0))
            || self.size_m.iter().all(|v| *v == 0.0)
        {
            return Err(UrsaError::invalid(
                "size_m",
                "must be three finite sizes >= 0 (m), not all 0",
            ));
        }
        let k = &self.intrinsics;
        for (v, name) in [
            (k.fx, "fx"),
            (k.fy, "fy"),
            (k.width, "width"),
            (k.height, "height"),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(UrsaError::invalid(
                    format!("intrinsics.{name}"),
                    "must be a finite number > 0",
                ));
            }
        }
        if !(k.cx.is_finite() && k.cy.is_finite()) {
            return Err(UrsaError::invalid(
                "intrinsics.cx",
                "cx and cy must be finite",
            ));
        }
        if self.candidates.is_empty() || self.candidates.len() > MAX_CANDIDATES {
            return Err(UrsaError::invalid(
                "candidates",
                format!("must hold 1 to {MAX_CANDIDATES} poses"),
            ));
        }
        for (i, c) in self.candidates.iter().enumerate() {
            if !c.theta_deg.is_finite() {
                return Err(UrsaError::invalid(
                    format!("candidates[{i}].theta_deg"),
                    "must be finite",
                ));
            }
            if !(c.phi_deg.is_finite() && (0.0..=90.0).contains(&c.phi_deg)) {
                return Err(UrsaError::invalid(
                    format!("candidates[{i}].phi_deg"),
                    "must be 0 to 90 degrees (the upper half-sphere)",
                ));
            }
        }
        if self.robot.is_some() {
            return Err(UrsaError::invalid(
                "robot",
                "reachability checks are not built yet",
            ));
        }
        let r = radius(self.size_m, k);
        Ok(CameraPoses {
            radius_m: r,
            poses: self
                .candidates
                .iter()
                .map(|c| camera_pose(self.center_m, r, c.theta_deg, c.phi_deg))
                .collect(),
        })
    }
}
