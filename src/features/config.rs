//! `config.json` of a model folder: what the network expects and which output is the feature
//! vector. Modelled on an inference server's model configuration, reduced to what image
//! feature extraction needs.
//!
//! ```json
//! {
//!   "description": "EfficientNet-Lite0 (ImageNet)",
//!   "file": "model.onnx",
//!   "input": {"name": "input", "layout": "nchw", "width": 224, "height": 224,
//!             "channel_order": "rgb", "mean": [127, 127, 127], "std": [128, 128, 128],
//!             "resize": {"crop_fraction": 0.875, "filter": "catmull-rom"}},
//!   "outputs": {"features": "features", "logits": "logits"},
//!   "feature_dim": 1280
//! }
//! ```
//! A pixel value `x` in 0..=255 becomes `(x - mean[c]) / std[c]`; `crop_fraction` is the side of
//! the centred square crop as a fraction of the shorter image side (1 keeps the whole shorter
//! side), and the crop is then resized to `width x height`.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// Folder name by default; a config may not rename its model (ignored if present).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    #[serde(default)]
    pub description: String,
    /// The ONNX file inside the folder.
    #[serde(default = "default_file")]
    pub file: String,
    pub input: InputSpec,
    pub outputs: OutputSpec,
    /// Length of the feature vector, checked against the model's output when known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub feature_dim: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub n_classes: Option<usize>,
}

fn default_file() -> String {
    "model.onnx".into()
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Layout {
    /// Batch, channel, height, width (PyTorch exports).
    Nchw,
    /// Batch, height, width, channel (Keras / TensorFlow exports).
    Nhwc,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ChannelOrder {
    Rgb,
    /// Caffe-style networks (Keras ResNet50 / VGG "caffe" preprocessing).
    Bgr,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Filter {
    Nearest,
    Bilinear,
    /// Bicubic with a = -0.5, what PIL calls BICUBIC.
    CatmullRom,
    Lanczos3,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResizeSpec {
    #[serde(default = "one")]
    pub crop_fraction: f32,
    #[serde(default = "default_filter")]
    pub filter: Filter,
}

fn one() -> f32 {
    1.0
}

fn default_filter() -> Filter {
    Filter::CatmullRom
}

impl Default for ResizeSpec {
    fn default() -> Self {
        ResizeSpec {
            crop_fraction: 1.0,
            filter: Filter::CatmullRom,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InputSpec {
    #[serde(default = "default_input_name")]
    pub name: String,
    pub layout: Layout,
    pub width: u32,
    pub height: u32,
    pub channel_order: ChannelOrder,
    pub mean: [f32; 3],
    pub std: [f32; 3],
    #[serde(default)]
    pub resize: ResizeSpec,
}

fn default_input_name() -> String {
    "input".into()
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OutputSpec {
    /// The output used as the feature vector (the layer before the classifier).
    pub features: String,
    /// Class scores, when the network has a classifier.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub logits: Option<String>,
}

/// Largest accepted input side: far above any ImageNet network, low enough that a typo cannot
/// make one batch allocate gigabytes.
pub const MAX_INPUT_SIDE: u32 = 2048;

impl ModelConfig {
    /// Checks the values serde cannot: sizes, the crop, a usable std.
    pub fn check(&self) -> Result<(), String> {
        let i = &self.input;
        if i.width == 0 || i.height == 0 || i.width > MAX_INPUT_SIDE || i.height > MAX_INPUT_SIDE {
            return Err(format!(
                "input.width and input.height must be 1 to {MAX_INPUT_SIDE}"
            ));
        }
        let crop = i.resize.crop_fraction;
        if !(crop > 0.0 && crop <= 1.0) {
            return Err("input.resize.crop_fraction must be in (0, 1]".into());
        }
        if i.std.iter().any(|s| !(s.is_finite() && *s != 0.0))
            || i.mean.iter().any(|m| !m.is_finite())
        {
            return Err("input.mean must be finite and input.std finite and non-zero".into());
        }
        if self.file.contains('/') || self.file.contains("..") {
            return Err("file must be a file name inside the model folder".into());
        }
        Ok(())
    }

    /// Values per image of the input tensor.
    pub fn input_len(&self) -> usize {
        3 * self.input.width as usize * self.input.height as usize
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_documented_example_and_rejects_bad_values() {
        let text = r#"{"description":"x","input":{"layout":"nhwc","width":224,"height":224,
            "channel_order":"bgr","mean":[103.9,116.8,123.7],"std":[1,1,1]},
            "outputs":{"features":"avg_pool"}}"#;
        let mut c: ModelConfig = serde_json::from_str(text).unwrap();
        assert_eq!(c.file, "model.onnx");
        assert_eq!(c.input.resize, ResizeSpec::default());
        assert!(c.check().is_ok());
        assert_eq!(c.input_len(), 3 * 224 * 224);
        c.input.std[1] = 0.0;
        assert!(c.check().is_err());
        c.input.std[1] = 1.0;
        c.input.resize.crop_fraction = 1.5;
        assert!(c.check().is_err());
        c.input.resize.crop_fraction = 1.0;
        c.file = "../elsewhere.onnx".into();
        assert!(c.check().is_err());
    }
}
