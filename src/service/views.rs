//! Camera-pose requests (thesis section 6.3.2): checked, then computed by [`crate::views`].

use serde::{Deserialize, Serialize};

use super::UrsaError;
use nalgebra::Matrix4;
use rayon::prelude::*;

use crate::robot::inverse_kinematics;
use crate::views::{CameraPose, Intrinsics, camera_pose, radius};

/// Most candidate poses in one request.
pub const MAX_CANDIDATES: usize = 10_000;
/// Most candidates when each needs an inverse-kinematics search.
pub const MAX_REACHABILITY_CANDIDATES: usize = 1_000;

/// The body of `POST /v1/camera-poses`.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CameraPosesRequest {
    pub center_m: [f64; 3],
    pub size_m: [f64; 3],
    #[schema(value_type = Object)]
    pub intrinsics: Intrinsics,
    pub candidates: Vec<Candidate>,
    /// A simulated arm (iiwa14, ur10, irb140) whose base frame is the world frame: poses
    /// its flange (= the camera) cannot take within the joint limits are marked unreachable.
    #[serde(default)]
    pub robot: Option<String>,
}

#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Candidate {
    pub theta_deg: f64,
    pub phi_deg: f64,
}

/// Candidates on the upper half-sphere, finite, not too many.
pub fn check_candidates(candidates: &[Candidate]) -> Result<(), UrsaError> {
    if candidates.is_empty() || candidates.len() > MAX_CANDIDATES {
        return Err(UrsaError::invalid(
            "candidates",
            format!("must hold 1 to {MAX_CANDIDATES} poses"),
        ));
    }
    for (i, c) in candidates.iter().enumerate() {
        if !c.theta_deg.is_finite() || c.theta_deg.abs() > 720.0 {
            return Err(UrsaError::invalid(
                format!("candidates[{i}].theta_deg"),
                "must be a finite angle in [-720, 720] degrees",
            ));
        }
        if !(c.phi_deg.is_finite() && (0.0..=90.0).contains(&c.phi_deg)) {
            return Err(UrsaError::invalid(
                format!("candidates[{i}].phi_deg"),
                "must be in [0, 90] degrees (the upper half-sphere)",
            ));
        }
    }
    Ok(())
}

impl super::Ursa {
    /// Camera poses of a request, computed on the blocking pool: with a robot each candidate
    /// needs an inverse-kinematics search (about 2 s for 1,000), which must not stall the
    /// async executor.
    pub async fn camera_poses(
        &self,
        request: CameraPosesRequest,
    ) -> Result<CameraPoses, UrsaError> {
        tokio::task::spawn_blocking(move || request.compute())
            .await
            .map_err(|e| UrsaError::Internal(format!("camera poses task failed: {e}")))?
    }
}

#[derive(Debug, Clone, Serialize, PartialEq, utoipa::ToSchema)]
pub struct CameraPoses {
    pub radius_m: f64,
    #[schema(value_type = Vec<Object>)]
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
        check_candidates(&self.candidates)?;
        let arm = match &self.robot {
            None => None,
            Some(name) => Some(super::trajectories::arm_named(name)?),
        };
        if arm.is_some() && self.candidates.len() > MAX_REACHABILITY_CANDIDATES {
            return Err(UrsaError::invalid(
                "candidates",
                format!("at most {MAX_REACHABILITY_CANDIDATES} poses with a robot"),
            ));
        }
        let r = radius(self.size_m, k);
        let poses = self
            .candidates
            .par_iter()
            .map(|c| {
                let mut pose = camera_pose(self.center_m, r, c.theta_deg, c.phi_deg);
                if let Some(arm) = &arm {
                    let m = Matrix4::from_fn(|i, j| pose.matrix[i][j]);
                    pose.reachable = Some(inverse_kinematics(arm, &m, 8).is_some());
                }
                pose
            })
            .collect();
        Ok(CameraPoses { radius_m: r, poses })
    }
}
