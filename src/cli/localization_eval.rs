//! `ursa eval localization`: the baselines of thesis chapter 8 on a dataset the simulated
//! robot generates here (the `localization-dataset` job of the core): the classical ones
//! (triangulation from the labels' pixels and from a background-difference detector, in the
//! job's result) and the end-to-end one, a ridge regressor from the two pictures' CNN
//! features (a model of the registry) to the tip's position, trained on the first samples
//! and tested on the last ones, from the robot-with-tool and from the robot-free pictures,
//! against the number of training samples.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, bail};
use comfy_table::Table;
use nalgebra::DMatrix;
use serde_json::json;

use super::image_eval::{open_core, run_job_here};
use crate::model::{ImageRecord, JobKind, PageRequest};
use crate::service::Ursa;
use crate::service::localization::LocalizationDatasetResult;
use crate::stereo::regress::{Ridge, distances};
use crate::store::JobFilter;

#[derive(Debug, Clone, clap::Args)]
pub struct LocalizationEvalArgs {
    /// Data dir of the evaluation's own store (the dataset and the features cached there).
    #[arg(long, default_value = "var/eval-localization")]
    pub data_dir: PathBuf,
    /// The model registry (one folder per model).
    #[arg(long, default_value = "var/models")]
    pub models_dir: PathBuf,
    /// Folder holding the ONNX Runtime library.
    #[arg(long, default_value = "var/onnxruntime")]
    pub onnxruntime_dir: PathBuf,
    /// Samples of the dataset (the thesis's: 3,000).
    #[arg(long, default_value_t = 3000)]
    pub samples: usize,
    /// Seed of the dataset (its configurations, scenes and noise).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Feature extractor of the end-to-end regressor.
    #[arg(long, default_value = "efficientnet-lite0")]
    pub model: String,
    /// Samples held out for testing (the last ones).
    #[arg(long, default_value_t = 600)]
    pub test: usize,
    /// Training sizes, from the first samples.
    #[arg(long, value_delimiter = ',', default_value = "100,300,1000,2400")]
    pub train: Vec<usize>,
}

/// The dataset's job: one finished with these parameters in the store, or a new one.
async fn dataset(ursa: &Ursa, params: &serde_json::Value) -> anyhow::Result<String> {
    let filter = JobFilter {
        kind: Some(JobKind::LocalizationDataset),
        ..Default::default()
    };
    let page = ursa
        .list_jobs(
            filter,
            PageRequest {
                limit: 100,
                after: None,
            },
        )
        .await?;
    for job in page.items {
        let same = job.params.get("samples") == params.get("samples")
            && job.params.get("seed") == params.get("seed");
        if same && job.result.is_some() {
            return Ok(job.id);
        }
    }
    run_job_here(ursa, "localization-dataset", params.clone()).await?;
    let page = ursa
        .list_jobs(
            JobFilter {
                kind: Some(JobKind::LocalizationDataset),
                ..Default::default()
            },
            PageRequest {
                limit: 1,
                after: None,
            },
        )
        .await?;
    Ok(page.items.first().context("the dataset job")?.id.clone())
}

/// Features of each sample's pictures of `kind`, the cameras' side by side: `samples x 2d`.
async fn features(
    ursa: &Ursa,
    pictures: &BTreeMap<(u64, String, String), ImageRecord>,
    cameras: &[String],
    samples: usize,
    kind: &str,
    model: &str,
) -> anyhow::Result<DMatrix<f64>> {
    let mut records = Vec::new();
    for s in 0..samples as u64 {
        for c in cameras {
            let key = (s, c.clone(), kind.to_string());
            records.push(
                pictures
                    .get(&key)
                    .context("a picture of every sample")?
                    .clone(),
            );
        }
    }
    let f = ursa.features_of(&records, model).await?;
    let per = cameras.len() * f.dim;
    Ok(DMatrix::from_row_slice(samples, per, &f.data))
}

pub async fn localization(a: LocalizationEvalArgs, json_out: bool) -> anyhow::Result<()> {
    if a.test == 0 || a.test >= a.samples {
        bail!("--test must be between 1 and the samples minus one");
    }
    let ursa = open_core(&a.data_dir, &a.models_dir, &a.onnxruntime_dir).await?;
    let params = json!({"samples": a.samples, "seed": a.seed,
                        "tools": ["screwdriver", "chisel", "marker"]});
    let id = dataset(&ursa, &params).await?;
    let (result, labels): (LocalizationDatasetResult, _) = ursa.localization_labels(&id).await?;
    let set = ursa.get_image_set(&result.image_set_id).await?;
    let mut pictures = BTreeMap::new();
    for im in set.images {
        if let (Some(s), Some(c), Some(k)) = (
            im.metadata.sample_id,
            im.metadata.camera.clone(),
            im.metadata.kind.clone(),
        ) {
            pictures.insert((s, c, k), im);
        }
    }
    let n = a.samples;
    let y = DMatrix::from_fn(n, 3, |i, j| labels[i].tip_mm[j]);
    let test = n - a.test..n;
    let lambdas = [1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0];
    let mut rows = Vec::new();
    for kind in ["robot-tool", "robot-free"] {
        let x = features(&ursa, &pictures, &result.cameras, n, kind, &a.model).await?;
        let (xt, yt) = (
            x.rows(test.start, a.test).into_owned(),
            y.rows(test.start, a.test).into_owned(),
        );
        for &m in a.train.iter().filter(|&&m| m >= 5 && m <= test.start) {
            let r = Ridge::fit_tuned(
                &x.rows(0, m).into_owned(),
                &y.rows(0, m).into_owned(),
                &lambdas,
            )
            .context("the ridge system")?;
            let mut d = distances(&r.predict(&xt), &yt);
            d.sort_by(f64::total_cmp);
            let mean = d.iter().sum::<f64>() / d.len() as f64;
            rows.push(
                json!({"pictures": kind, "train": m, "test": a.test, "lambda": r.lambda,
                             "mean_mm": mean, "median_mm": d[d.len() / 2]}),
            );
        }
    }
    // What always predicting the training mean gives: the scale the errors compare to.
    let centre = y.rows(0, test.start).row_mean();
    let spread: f64 = (test.start..n)
        .map(|i| (y.row(i) - &centre).norm())
        .sum::<f64>()
        / a.test as f64;
    let report = json!({"dataset": id, "model": a.model, "cuboid": result.cuboid,
        "triangulation_labels_mm": result.triangulation_labels_mm,
        "triangulation_detector_mm": result.triangulation_detector_mm,
        "mean_predictor_mm": spread, "regressor": rows});
    if json_out {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    let mut t = Table::new();
    t.set_header([
        "method",
        "pictures",
        "training samples",
        "mean error (mm)",
        "median (mm)",
    ]);
    let s = &result.triangulation_labels_mm;
    t.add_row([
        "triangulation, label pixels".into(),
        "-".into(),
        "-".into(),
        format!("{:.2e}", s.mean),
        format!("{:.2e}", s.median),
    ]);
    let s = &result.triangulation_detector_mm;
    t.add_row([
        "triangulation, detector".into(),
        "robot-free".into(),
        "-".into(),
        format!("{:.2}", s.mean),
        format!("{:.2}", s.median),
    ]);
    for r in &rows {
        t.add_row([
            format!("ridge on {} features", a.model),
            r["pictures"].as_str().unwrap_or("").to_string(),
            r["train"].to_string(),
            format!("{:.1}", r["mean_mm"].as_f64().unwrap_or(f64::NAN)),
            format!("{:.1}", r["median_mm"].as_f64().unwrap_or(f64::NAN)),
        ]);
    }
    t.add_row([
        "training mean (no pictures)".into(),
        "-".into(),
        test.start.to_string(),
        format!("{spread:.1}"),
        "-".into(),
    ]);
    println!("{t}");
    Ok(())
}
