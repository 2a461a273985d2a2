//! Helpers shared by the integration tests: a core over a fresh database in a temp dir.

#![allow(dead_code)]

use std::sync::Arc;

use ursa::features::ModelRegistry;
use ursa::features::onnx::{OnnxRuntime, find_library};
use ursa::service::{DatasetLimits, ImageLimits, Limits, Ursa};
use ursa::store::blobs::DiskBlobStore;
use ursa::store::sqlite::SqliteStore;

pub struct TestCore {
    pub ursa: Ursa,
    pub store: Arc<SqliteStore>,
    pub _dir: tempfile::TempDir,
    /// Where the blob store keeps image bytes.
    pub blob_dir: std::path::PathBuf,
}

/// The models provisioned by `make models` in the repository's `var/`, or None (and a
/// message) when they are not there.
pub fn provisioned_models() -> Option<Arc<ModelRegistry>> {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let Some(lib) = find_library(&root.join("var/onnxruntime")) else {
        eprintln!("skipping: ONNX Runtime is not provisioned in var/onnxruntime (make models)");
        return None;
    };
    let runtime = OnnxRuntime::load(&lib).expect("the provisioned ONNX Runtime loads");
    let registry = ModelRegistry::open(&root.join("var/models"), Ok(runtime), 2);
    if registry.info("efficientnet-lite0").is_err() {
        eprintln!("skipping: models are not provisioned in var/models (make models)");
        return None;
    }
    Some(Arc::new(registry))
}

pub async fn core() -> TestCore {
    let dir = tempfile::tempdir().unwrap();
    let store = Arc::new(
        SqliteStore::open(&dir.path().join("ursa.db"))
            .await
            .unwrap(),
    );
    let blobs = Arc::new(DiskBlobStore::new(dir.path().join("blobs")));
    let limits = Limits {
        dataset: DatasetLimits {
            max_values: 1_000_000,
        },
        image: ImageLimits {
            max_bytes: 1 << 20,
            max_pixels: 4_000_000,
        },
        max_concurrent_jobs: 2,
    };
    let ursa = Ursa::new(store.clone(), blobs, limits);
    TestCore {
        blob_dir: dir.path().join("blobs"),
        ursa,
        store,
        _dir: dir,
    }
}

/// Path of a file under ../shared/datasets, or None (and a message) when it is absent.
pub fn shared_dataset(rel: &str) -> Option<std::path::PathBuf> {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/datasets")
        .join(rel);
    if p.exists() {
        Some(p)
    } else {
        eprintln!(
            "skipping: {} is absent (the shared datasets are not on this machine)",
            p.display()
        );
        None
    }
}
