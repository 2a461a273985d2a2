//! CNN features of pictures (thesis chapter 3): the model registry, the preprocessing a network
//! expects, and inference through ONNX Runtime.
//!
//! - [`config`]: the `config.json` of a model folder (input size, crop, channel order,
//!   mean/std, which output is the feature vector). Pure data.
//! - [`preprocess`]: bytes of a JPEG/PNG to the network's input tensor, as the config says.
//!   Pure: decoding, centre crop and resizing, no I/O.
//! - [`registry`]: the model repository directory, one folder per model.
//! - [`thumbnail`]: small JPEG versions of pictures for pages. Pure.
//! - [`onnx`]: the ONNX Runtime library (loaded at start-up from the `onnxruntime` wheel,
//!   never downloaded) and batched extraction with one session per model.
//!
//! The service layer ([`crate::service`]) adds the feature cache and the clustering of image
//! sets on top; nothing here touches the database.

pub mod config;
pub mod onnx;
pub mod preprocess;
pub mod registry;
pub mod thumbnail;

pub use config::ModelConfig;
pub use onnx::{Extraction, OnnxRuntime};
pub use registry::{ModelInfo, ModelRegistry};

/// Why features could not be computed.
#[derive(Debug, thiserror::Error)]
pub enum FeatureError {
    /// The model registry has no such model.
    #[error("unknown model '{0}'")]
    UnknownModel(String),
    /// ONNX Runtime was not loaded at start-up (library missing or unusable).
    #[error("feature extraction is unavailable: {0}")]
    RuntimeUnavailable(String),
    /// A picture could not be decoded (it was checked on upload, so the blob changed).
    #[error("image {name}: {message}")]
    Image { name: String, message: String },
    /// The model or its config is unusable.
    #[error("model {model}: {message}")]
    Model { model: String, message: String },
    /// ONNX Runtime failed while running the model.
    #[error("inference failed: {0}")]
    Inference(String),
    #[error("cancelled")]
    Cancelled,
}
