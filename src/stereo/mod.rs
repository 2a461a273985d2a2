//! Stereo localisation datasets labelled by the robot (thesis chapter 8): a fixed rig of two
//! pinhole cameras, the volume both see, a tool held at the flange whose tip the robot's own
//! precision labels, configurations sampled under the chapter's rules, pictures rendered with
//! the robot and without it, robot removal, and the classical baselines. Pure: no I/O.
//!
//! - [`camera`]: pinhole cameras, their views as half-spaces, the largest common cuboid;
//! - [`scene`]: the arm as capsules, tool models, collision and occlusion tests;
//! - [`render`]: capsules drawn with a depth buffer, lighting, backdrops, noise;
//! - [`removal`]: the robot's mask and its replacement by background pixels;
//! - [`generate`]: one sample from a plan and its index (seedable, so resumable);
//! - [`baseline`]: triangulation and a background-difference tip detector;
//! - [`regress`]: the end-to-end baseline's ridge regressor.

pub mod baseline;
pub mod camera;
pub mod generate;
pub mod regress;
pub mod removal;
pub mod render;
pub mod scene;

pub use camera::{Camera, Cuboid};
pub use generate::{Plan, Rejections, Sample, SampleView};
pub use scene::ToolModel;

/// What a plan's parts can reject, naming the request's field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StereoError {
    #[error("{field}: {message}")]
    Invalid { field: String, message: String },
}

impl StereoError {
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        StereoError::Invalid {
            field: field.into(),
            message: message.into(),
        }
    }
}
