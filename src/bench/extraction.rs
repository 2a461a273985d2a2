//! `ursa bench extraction`: images/s of feature extraction through ursa vs the `onnxruntime`
//! Python package, same model file, same preprocessing, same batch size and the same number
//! of inference threads, on the same pictures in one run. Both sides are timed end to end
//! (file read and decode to feature vectors) after one warm-up batch, and the features of the
//! two sides are compared so that the speed is not bought with a different computation.

use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

use anyhow::{Context, bail};
use comfy_table::Table;
use serde::Deserialize;

use crate::features::ModelRegistry;
use crate::features::onnx::{OnnxRuntime, Picture, find_library};
use crate::service::features::EXTRACTION_BATCH;

#[derive(Debug, Clone, clap::Args)]
pub struct ExtractionBench {
    /// Models to measure.
    #[arg(long, value_delimiter = ',', default_value = "efficientnet-lite0")]
    pub models: Vec<String>,
    /// Folder of pictures (JPEG/PNG); the first `--n` in name order are used.
    #[arg(long, default_value = "../shared/datasets/tools/conditions1")]
    pub images: PathBuf,
    /// Pictures timed: the folder's first n in name order.
    #[arg(long, default_value_t = 112)]
    pub n: usize,
    /// Inference threads on both sides (default: every core).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Pictures per inference batch, on both sides.
    #[arg(long, default_value_t = EXTRACTION_BATCH)]
    pub batch: usize,
    /// The model registry (one folder per model).
    #[arg(long, default_value = "var/models")]
    pub models_dir: PathBuf,
    /// Folder holding the ONNX Runtime library.
    #[arg(long, default_value = "var/onnxruntime")]
    pub onnxruntime_dir: PathBuf,
    /// Python interpreter with onnxruntime, numpy and Pillow (`make python-deps`).
    #[arg(long, default_value = "python3")]
    pub python: String,
}

#[derive(Debug, Deserialize)]
struct Reference {
    seconds: f64,
    n: usize,
    version: String,
}

/// Image files under `dir` (recursively), sorted, at most `n`.
fn pictures(dir: &std::path::Path, n: usize) -> anyhow::Result<Vec<PathBuf>> {
    let mut found = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).with_context(|| format!("read {}", d.display()))? {
            let p = e?.path();
            if p.is_dir() {
                stack.push(p);
            } else if matches!(
                p.extension()
                    .and_then(|x| x.to_str())
                    .map(str::to_ascii_lowercase)
                    .as_deref(),
                Some("jpg" | "jpeg" | "png")
            ) {
                found.push(p);
            }
        }
    }
    found.sort();
    found.truncate(n);
    if found.is_empty() {
        bail!("no JPEG or PNG pictures under {}", dir.display());
    }
    Ok(found)
}

pub fn run_extraction(b: &ExtractionBench) -> anyhow::Result<()> {
    let threads = b
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let lib = find_library(&b.onnxruntime_dir).with_context(|| {
        format!(
            "no ONNX Runtime in {} (make models)",
            b.onnxruntime_dir.display()
        )
    })?;
    let runtime = OnnxRuntime::load(&lib).map_err(anyhow::Error::msg)?;
    let registry = ModelRegistry::open(&b.models_dir, Ok(runtime), threads);
    let files = pictures(&b.images, b.n)?;
    let list = tempfile::NamedTempFile::new()?;
    std::fs::write(
        list.path(),
        files
            .iter()
            .map(|f| format!("{}\n", f.display()))
            .collect::<String>(),
    )?;
    let mut table = Table::new();
    table.load_preset(comfy_table::presets::UTF8_BORDERS_ONLY);
    table.set_header(vec![
        "model",
        "images",
        "ursa img/s",
        "onnxruntime (Python) img/s",
        "ratio",
        "max |Δ feature|",
        "max relative L2 Δ",
    ]);
    let mut version = String::new();
    for name in &b.models {
        let model = registry.load(name)?;
        // Warm-up batch, as on the Python side.
        let warm: Vec<Vec<u8>> = files
            .iter()
            .take(b.batch)
            .map(std::fs::read)
            .collect::<Result<_, _>>()?;
        let warm_pics: Vec<Picture> = warm
            .iter()
            .map(|bytes| Picture {
                name: "warm-up",
                bytes,
            })
            .collect();
        model.extract(&warm_pics, b.batch, &mut |_| true)?;

        let t = Instant::now();
        let names: Vec<String> = files.iter().map(|f| f.display().to_string()).collect();
        let bytes: Vec<Vec<u8>> = files.iter().map(std::fs::read).collect::<Result<_, _>>()?;
        let pics: Vec<Picture> = names
            .iter()
            .zip(&bytes)
            .map(|(name, bytes)| Picture { name, bytes })
            .collect();
        let ours = model.extract(&pics, b.batch, &mut |_| true)?;
        let ursa_s = t.elapsed().as_secs_f64();

        let features_out = tempfile::NamedTempFile::new()?;
        let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("benches/extract_reference.py");
        let out = Command::new(&b.python)
            .arg(&script)
            .arg("--model-dir")
            .arg(b.models_dir.join(name))
            .arg("--files")
            .arg(list.path())
            .args([
                "--threads",
                &threads.to_string(),
                "--batch",
                &b.batch.to_string(),
            ])
            .arg("--features-out")
            .arg(features_out.path())
            .output()
            .with_context(|| format!("cannot run {} (make python-deps)", b.python))?;
        if !out.status.success() {
            bail!("reference failed: {}", String::from_utf8_lossy(&out.stderr));
        }
        let r: Reference = serde_json::from_slice(&out.stdout).with_context(|| {
            format!("reference output: {}", String::from_utf8_lossy(&out.stdout))
        })?;
        version = r.version.clone();
        let theirs: Vec<f32> = std::fs::read(features_out.path())?
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect();
        if theirs.len() != ours.features.len() {
            bail!(
                "the reference returned {} values, ursa {}",
                theirs.len(),
                ours.features.len()
            );
        }
        let max_delta = ours
            .features
            .iter()
            .zip(&theirs)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        // Per picture, |ours - theirs| / |theirs| (L2): resizers and JPEG decoders differ in
        // rounding, so features agree closely but not bit for bit.
        let dim = ours.dim.max(1);
        let max_relative = ours
            .features
            .chunks(dim)
            .zip(theirs.chunks(dim))
            .map(|(a, b)| {
                let diff: f32 = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum();
                let norm: f32 = b.iter().map(|y| y * y).sum();
                (diff / norm.max(1e-12)).sqrt()
            })
            .fold(0f32, f32::max);
        let (ours_rate, theirs_rate) = (files.len() as f64 / ursa_s, r.n as f64 / r.seconds);
        table.add_row(vec![
            name.clone(),
            files.len().to_string(),
            format!("{ours_rate:.1}"),
            format!("{theirs_rate:.1}"),
            format!("{:.2}x", ours_rate / theirs_rate),
            format!("{max_delta:.3}"),
            format!("{:.2}%", 100.0 * max_relative),
        ]);
        tracing::info!(model = %name, preprocess_ms = ours.preprocess_ms, inference_ms = ours.inference_ms, "ursa side");
    }
    println!(
        "Feature extraction, end to end (read, decode, crop, resize, normalise, infer), {threads} inference threads, batch {}, onnxruntime {version} on both sides; pictures from {}",
        b.batch,
        b.images.display()
    );
    println!("{table}");
    Ok(())
}
