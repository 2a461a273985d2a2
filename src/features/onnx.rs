//! ONNX Runtime: the shared library and batched feature extraction.
//!
//! The library is loaded dynamically (`ort`'s `load-dynamic`) from a path given at start-up,
//! normally the `libonnxruntime.so.1.x` of the PyPI `onnxruntime` wheel that `make` copies
//! under the data dir; nothing is downloaded. ONNX Runtime allows one environment per process,
//! so the loaded runtime is a process-wide singleton ([`OnnxRuntime::load`]).
//!
//! Extraction works batch by batch: the pictures of a batch are decoded and resized in
//! parallel (rayon), then run through the network in one call that uses every core (ONNX
//! Runtime's intra-op pool).

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Instant;

use ort::environment::Environment;
use ort::session::Session;
use ort::session::builder::GraphOptimizationLevel;
use ort::value::TensorRef;
use rayon::prelude::*;

use super::FeatureError;
use super::config::{Layout, ModelConfig};
use super::preprocess::preprocess_into;

/// The loaded ONNX Runtime.
pub struct OnnxRuntime {
    env: Environment,
    pub library: PathBuf,
}

static RUNTIME: OnceLock<Result<Arc<OnnxRuntime>, String>> = OnceLock::new();

impl std::fmt::Debug for OnnxRuntime {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OnnxRuntime")
            .field("library", &self.library)
            .finish()
    }
}

/// The ONNX Runtime library in `dir`: the `libonnxruntime.so*` with the highest version (the
/// wheel ships only versioned names such as `libonnxruntime.so.1.32.0`).
pub fn find_library(dir: &Path) -> Option<PathBuf> {
    let mut found: Vec<PathBuf> = std::fs::read_dir(dir)
        .ok()?
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("libonnxruntime.so") || n == "libonnxruntime.dylib")
        })
        .collect();
    // Compare versions numerically: 1.9 < 1.10.
    found.sort_by_key(|p| {
        p.to_string_lossy()
            .split('.')
            .map(|part| part.parse::<u64>().unwrap_or(0))
            .collect::<Vec<_>>()
    });
    found.pop()
}

impl OnnxRuntime {
    /// Loads the library once per process. A second call returns the first result (ONNX
    /// Runtime cannot be loaded twice), whatever path it names.
    pub fn load(library: &Path) -> Result<Arc<OnnxRuntime>, String> {
        RUNTIME
            .get_or_init(|| {
                if !library.is_file() {
                    return Err(format!("{} does not exist", library.display()));
                }
                let builder = ort::init_from(library)
                    .map_err(|e| format!("cannot load {}: {e}", library.display()))?;
                let env = builder
                    .with_name("ursa")
                    .build()
                    .map_err(|e| format!("cannot start ONNX Runtime: {e}"))?;
                Ok(Arc::new(OnnxRuntime {
                    env,
                    library: library.to_path_buf(),
                }))
            })
            .clone()
    }

    /// A session for `model_file`, with `threads` intra-op threads.
    pub fn session(&self, model_file: &Path, threads: usize) -> Result<Session, String> {
        let fail = |e: ort::Error| e.to_string();
        Session::builder(&self.env)
            .map_err(fail)?
            .with_optimization_level(GraphOptimizationLevel::All)
            .map_err(|e| e.to_string())?
            .with_intra_threads(threads.max(1))
            .map_err(|e| e.to_string())?
            .commit_from_file(model_file)
            .map_err(fail)
    }
}

/// A model ready to run: its config and a session. `Session::run` needs `&mut`, and one run
/// already uses every core, so one session behind a mutex is the right amount.
pub struct LoadedModel {
    pub name: String,
    pub config: ModelConfig,
    session: Mutex<Session>,
    /// The feature length the network produces, read from its output shape or the first run.
    pub feature_dim: OnceLock<usize>,
}

/// Features of a batch of pictures, row-major `n x dim`, with the logits when the model has
/// them and where the time went.
#[derive(Debug, Clone, Default)]
pub struct Extraction {
    pub features: Vec<f32>,
    pub dim: usize,
    pub logits: Option<Vec<f32>>,
    pub n_classes: usize,
    pub preprocess_ms: f64,
    pub inference_ms: f64,
}

/// One picture to extract: a name for error messages and its encoded bytes.
pub struct Picture<'a> {
    pub name: &'a str,
    pub bytes: &'a [u8],
}

fn model_error(model: &str, message: impl Into<String>) -> FeatureError {
    FeatureError::Model {
        model: model.into(),
        message: message.into(),
    }
}

impl LoadedModel {
    pub fn new(
        runtime: &OnnxRuntime,
        name: &str,
        config: ModelConfig,
        file: &Path,
        threads: usize,
    ) -> Result<LoadedModel, FeatureError> {
        let session = runtime
            .session(file, threads)
            .map_err(|e| model_error(name, e))?;
        let input = session
            .inputs()
            .iter()
            .find(|i| i.name() == config.input.name)
            .ok_or_else(|| {
                model_error(name, format!("has no input named '{}'", config.input.name))
            })?;
        check_input_shape(name, &config, input.dtype().tensor_shape().map(|s| &s[..]))?;
        let feature_dim = OnceLock::new();
        let output_names: Vec<String> = session
            .outputs()
            .iter()
            .map(|o| o.name().to_string())
            .collect();
        for wanted in std::iter::once(&config.outputs.features).chain(config.outputs.logits.iter())
        {
            if !output_names.contains(wanted) {
                return Err(model_error(
                    name,
                    format!(
                        "has no output named '{wanted}' (outputs: {})",
                        output_names.join(", ")
                    ),
                ));
            }
        }
        if let Some(out) = session
            .outputs()
            .iter()
            .find(|o| o.name() == config.outputs.features)
            && let Some(shape) = out.dtype().tensor_shape()
            && let Some(&last) = shape.last()
            && last > 0
        {
            let _ = feature_dim.set(last as usize);
        }
        Ok(LoadedModel {
            name: name.to_string(),
            config,
            session: Mutex::new(session),
            feature_dim,
        })
    }

    /// Features of `pictures`, `batch` at a time; `keep_going` is called after each batch
    /// with the number done so far and stops the work when it answers false.
    pub fn extract(
        &self,
        pictures: &[Picture<'_>],
        batch: usize,
        keep_going: &mut dyn FnMut(usize) -> bool,
    ) -> Result<Extraction, FeatureError> {
        let per_image = self.config.input_len();
        let batch = batch.max(1);
        let mut out = Extraction::default();
        let mut input = vec![0f32; per_image * batch.min(pictures.len().max(1))];
        let mut done = 0;
        for chunk in pictures.chunks(batch) {
            let t = Instant::now();
            let buf = &mut input[..per_image * chunk.len()];
            buf.par_chunks_mut(per_image)
                .zip(chunk.par_iter())
                .try_for_each(|(slot, pic)| {
                    preprocess_into(pic.bytes, &self.config.input, slot).map_err(|message| {
                        FeatureError::Image {
                            name: pic.name.to_string(),
                            message,
                        }
                    })
                })?;
            out.preprocess_ms += t.elapsed().as_secs_f64() * 1e3;
            let t = Instant::now();
            self.run_batch(buf, chunk.len(), &mut out)?;
            out.inference_ms += t.elapsed().as_secs_f64() * 1e3;
            done += chunk.len();
            if !keep_going(done) {
                return Err(FeatureError::Cancelled);
            }
        }
        Ok(out)
    }

    fn run_batch(&self, input: &[f32], n: usize, out: &mut Extraction) -> Result<(), FeatureError> {
        let spec = &self.config.input;
        let (h, w) = (spec.height as usize, spec.width as usize);
        let shape = match spec.layout {
            Layout::Nchw => [n, 3, h, w],
            Layout::Nhwc => [n, h, w, 3],
        };
        let tensor = TensorRef::from_array_view((shape, input))
            .map_err(|e| FeatureError::Inference(e.to_string()))?;
        let mut session = self.session.lock().unwrap_or_else(|p| p.into_inner());
        let outputs = session
            .run(ort::inputs![spec.name.as_str() => tensor])
            .map_err(|e| FeatureError::Inference(e.to_string()))?;
        let rows = |name: &str| -> Result<(usize, Vec<f32>), FeatureError> {
            let value = outputs
                .get(name)
                .ok_or_else(|| FeatureError::Inference(format!("output '{name}' missing")))?;
            let (shape, data) = value
                .try_extract_tensor::<f32>()
                .map_err(|e| FeatureError::Inference(format!("output '{name}': {e}")))?;
            let dim = data.len().checked_div(n).unwrap_or(0);
            if shape.first().copied() != Some(n as i64) || dim * n != data.len() {
                return Err(FeatureError::Inference(format!(
                    "output '{name}' has shape {:?} for a batch of {n}",
                    &shape[..]
                )));
            }
            Ok((dim, data.to_vec()))
        };
        let (dim, features) = rows(&self.config.outputs.features)?;
        let expected = *self.feature_dim.get_or_init(|| dim);
        if dim != expected || self.config.feature_dim.is_some_and(|d| d != dim) {
            return Err(model_error(
                &self.name,
                format!("feature output has {dim} values per image, expected {expected}"),
            ));
        }
        out.dim = dim;
        out.features.extend_from_slice(&features);
        if let Some(name) = &self.config.outputs.logits {
            let (classes, logits) = rows(name)?;
            out.n_classes = classes;
            out.logits
                .get_or_insert_with(Vec::new)
                .extend_from_slice(&logits);
        }
        Ok(())
    }
}

/// The model's declared input shape must agree with the config (dynamic dimensions are -1).
fn check_input_shape(
    name: &str,
    config: &ModelConfig,
    shape: Option<&[i64]>,
) -> Result<(), FeatureError> {
    let Some(shape) = shape else {
        return Err(model_error(name, "input is not a tensor"));
    };
    let (h, w) = (config.input.height as i64, config.input.width as i64);
    let expected = match config.input.layout {
        Layout::Nchw => [-1, 3, h, w],
        Layout::Nhwc => [-1, h, w, 3],
    };
    let fits = shape.len() == 4
        && shape
            .iter()
            .zip(expected)
            .skip(1)
            .all(|(&got, want)| got == want || got < 0);
    if fits {
        Ok(())
    } else {
        Err(model_error(
            name,
            format!("input shape {shape:?} does not match the config ({expected:?}, batch first)"),
        ))
    }
}
