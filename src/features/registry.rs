//! The model repository: a directory with one folder per model, like an inference server's.
//!
//! ```text
//! models/
//!   efficientnet-lite0/
//!     config.json     (see `config`)
//!     model.onnx
//!   my-resnet/
//!     config.json
//!     model.onnx
//! ```
//! The folder name is the model's name in requests. Folders are read once at start-up; a
//! folder with a bad config is listed with its error instead of hiding the others. Sessions
//! are created on first use, so start-up stays fast and listing works without ONNX Runtime.
//!
//! Each model is identified for caching by its name and the SHA-256 of its ONNX file
//! ([`ModelInfo::cache_key`]): replacing the file under the same name invalidates old features.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use serde::Serialize;

use super::FeatureError;
use super::config::ModelConfig;
use super::onnx::{LoadedModel, OnnxRuntime};
use crate::store::blobs::sha256_hex;

/// What `GET /v1/models` shows of a model.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct ModelInfo {
    pub name: String,
    pub description: String,
    /// "ready" (config valid, runtime loaded), "unavailable" (no ONNX Runtime) or "invalid".
    pub status: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Object>)]
    pub config: Option<ModelConfig>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sha256: Option<String>,
    pub file_bytes: u64,
}

impl ModelInfo {
    /// Name, the start of the file digest and a digest of the preprocessing (input size,
    /// crop, resize filter, normalisation, layout): features cached under one key came from
    /// exactly this network fed exactly this way, so changing a model's `crop_fraction`
    /// (or anything else of its input) never mixes old and new features.
    pub fn cache_key(&self) -> String {
        let digest = self.sha256.as_deref().unwrap_or("");
        let input = self
            .config
            .as_ref()
            .and_then(|c| serde_json::to_string(&c.input).ok())
            .unwrap_or_default();
        let preprocessing = sha256_hex(input.as_bytes());
        format!(
            "{}@{}/{}",
            self.name,
            &digest[..digest.len().min(16)],
            &preprocessing[..8]
        )
    }
}

struct Entry {
    info: ModelInfo,
    file: PathBuf,
    loaded: Mutex<Option<Arc<LoadedModel>>>,
}

/// The models of a directory and the runtime that runs them.
pub struct ModelRegistry {
    dir: PathBuf,
    runtime: Result<Arc<OnnxRuntime>, String>,
    threads: usize,
    entries: BTreeMap<String, Entry>,
}

fn sha256_file(path: &Path) -> std::io::Result<(String, u64)> {
    let bytes = std::fs::read(path)?;
    Ok((sha256_hex(&bytes), bytes.len() as u64))
}

fn read_entry(folder: &Path, name: &str, runtime_ok: bool) -> Entry {
    let invalid = |error: String| Entry {
        info: ModelInfo {
            name: name.to_string(),
            description: String::new(),
            status: "invalid".into(),
            error: Some(error),
            config: None,
            sha256: None,
            file_bytes: 0,
        },
        file: PathBuf::new(),
        loaded: Mutex::new(None),
    };
    let config_path = folder.join("config.json");
    let config: ModelConfig = match std::fs::read(&config_path)
        .map_err(|e| e.to_string())
        .and_then(|b| serde_json::from_slice(&b).map_err(|e| e.to_string()))
    {
        Ok(c) => c,
        Err(e) => return invalid(format!("{}: {e}", config_path.display())),
    };
    if let Err(e) = config.check() {
        return invalid(format!("{}: {e}", config_path.display()));
    }
    let file = folder.join(&config.file);
    let (sha256, file_bytes) = match sha256_file(&file) {
        Ok(d) => d,
        Err(e) => return invalid(format!("{}: {e}", file.display())),
    };
    Entry {
        info: ModelInfo {
            name: name.to_string(),
            description: config.description.clone(),
            status: if runtime_ok { "ready" } else { "unavailable" }.into(),
            error: None,
            config: Some(config),
            sha256: Some(sha256),
            file_bytes,
        },
        file,
        loaded: Mutex::new(None),
    }
}

impl ModelRegistry {
    /// Reads every model folder of `dir` (a missing directory is an empty registry).
    /// `runtime` is the loaded ONNX Runtime or why it is not available.
    pub fn open(dir: &Path, runtime: Result<Arc<OnnxRuntime>, String>, threads: usize) -> Self {
        let mut entries = BTreeMap::new();
        let runtime_ok = runtime.is_ok();
        if let Ok(listing) = std::fs::read_dir(dir) {
            for item in listing.flatten() {
                let path = item.path();
                let Some(name) = path
                    .file_name()
                    .and_then(|n| n.to_str())
                    .map(str::to_string)
                else {
                    continue;
                };
                if path.is_dir() && !name.starts_with('.') {
                    entries.insert(name.clone(), read_entry(&path, &name, runtime_ok));
                }
            }
        }
        ModelRegistry {
            dir: dir.to_path_buf(),
            runtime,
            threads,
            entries,
        }
    }

    /// A registry with no models and no runtime (tests, numeric-only deployments).
    pub fn empty() -> Self {
        ModelRegistry {
            dir: PathBuf::new(),
            runtime: Err("no model registry configured".into()),
            threads: 1,
            entries: BTreeMap::new(),
        }
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Why extraction is unavailable, or None when the runtime is loaded.
    pub fn runtime_error(&self) -> Option<&str> {
        self.runtime.as_ref().err().map(String::as_str)
    }

    pub fn list(&self) -> Vec<ModelInfo> {
        self.entries.values().map(|e| e.info.clone()).collect()
    }

    pub fn info(&self, name: &str) -> Result<&ModelInfo, FeatureError> {
        self.entries
            .get(name)
            .map(|e| &e.info)
            .ok_or_else(|| FeatureError::UnknownModel(name.to_string()))
    }

    /// The model, with its session created on first use.
    pub fn load(&self, name: &str) -> Result<Arc<LoadedModel>, FeatureError> {
        let entry = self
            .entries
            .get(name)
            .ok_or_else(|| FeatureError::UnknownModel(name.to_string()))?;
        let config = entry
            .info
            .config
            .clone()
            .ok_or_else(|| FeatureError::Model {
                model: name.to_string(),
                message: entry.info.error.clone().unwrap_or_default(),
            })?;
        let runtime = self
            .runtime
            .as_ref()
            .map_err(|e| FeatureError::RuntimeUnavailable(e.clone()))?;
        let mut slot = entry.loaded.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(model) = slot.as_ref() {
            return Ok(model.clone());
        }
        let model = Arc::new(LoadedModel::new(
            runtime,
            name,
            config,
            &entry.file,
            self.threads,
        )?);
        tracing::info!(model = name, file = %entry.file.display(), "model loaded");
        *slot = Some(model.clone());
        Ok(model)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_folders_are_listed_with_their_error_and_good_ones_are_hashed() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir(dir.path().join("broken")).unwrap();
        std::fs::write(dir.path().join("broken/config.json"), "{").unwrap();
        let good = dir.path().join("good");
        std::fs::create_dir(&good).unwrap();
        std::fs::write(
            good.join("config.json"),
            r#"{"input":{"layout":"nchw","width":8,"height":8,"channel_order":"rgb",
                "mean":[0,0,0],"std":[1,1,1]},"outputs":{"features":"f"}}"#,
        )
        .unwrap();
        std::fs::write(good.join("model.onnx"), b"not really onnx").unwrap();
        let reg = ModelRegistry::open(dir.path(), Err("no runtime".into()), 1);
        let list = reg.list();
        assert_eq!(list.len(), 2);
        assert_eq!(list[0].name, "broken");
        assert_eq!(list[0].status, "invalid");
        assert!(list[0].error.as_ref().unwrap().contains("config.json"));
        assert_eq!(list[1].status, "unavailable");
        assert_eq!(list[1].file_bytes, 15);
        assert!(list[1].cache_key().starts_with("good@"));
        assert_eq!(list[1].cache_key().len(), "good@".len() + 16 + 1 + 8);
        // Another preprocessing of the same file is another key.
        let mut cropped = list[1].clone();
        if let Some(c) = cropped.config.as_mut() {
            c.input.resize.crop_fraction = 0.875;
        }
        assert_ne!(cropped.cache_key(), list[1].cache_key());
        assert_eq!(
            cropped.cache_key()[..cropped.cache_key().len() - 8],
            list[1].cache_key()[..list[1].cache_key().len() - 8]
        );
        assert!(matches!(
            reg.load("good"),
            Err(FeatureError::RuntimeUnavailable(_))
        ));
        assert!(matches!(
            reg.load("nope"),
            Err(FeatureError::UnknownModel(_))
        ));
    }
}
