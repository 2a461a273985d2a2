//! `ursa eval view-selection`: semantic view selection on COIL-100 (thesis Tables 6.2 and
//! 6.3 with the data we have), through the `view-scorer` job of the core.
//!
//! COIL-100 becomes a multi-view set as issue 6 prescribes: a scene is an object at a
//! starting turntable angle of 0, 120 or 240 degrees; its reference view is the picture at
//! that angle and its candidate views are the 24 rotations of 0 to 115 degrees relative to
//! it (phi fixed at 0), so that two scenes of one object never share a picture. Categories
//! are the objects; folds hold out whole categories.

use std::path::PathBuf;

use anyhow::Context;
use comfy_table::Table;

use super::image_eval::{Item, ensure_set, open_core, read_labels, run_job_here};
use crate::model::View;
use crate::service::view_selection::{Comparison, SelectionReport};

#[derive(Debug, Clone, clap::Args)]
pub struct ViewEvalArgs {
    /// The shared datasets folder (COIL-100 is read from it).
    #[arg(long, default_value = "../shared/datasets")]
    pub shared: PathBuf,
    /// Data dir of the evaluation's own store (features cached there).
    #[arg(long, default_value = "var/eval")]
    pub data_dir: PathBuf,
    /// The model registry (one folder per model).
    #[arg(long, default_value = "var/models")]
    pub models_dir: PathBuf,
    /// Folder holding the ONNX Runtime library.
    #[arg(long, default_value = "var/onnxruntime")]
    pub onnxruntime_dir: PathBuf,
    /// Feature extractor of the scores and the scorers.
    #[arg(long, default_value = "efficientnet-lite0")]
    pub model: String,
    /// Second pipeline of the evaluation, MODEL+ALGORITHM.
    #[arg(long, default_value = "efficientnet-lite0+kmeans")]
    pub second_pipeline: String,
    /// Monte Carlo problems per score computation.
    #[arg(long, default_value_t = 200_000)]
    pub problems: u64,
    /// Problems per fold for the evaluation.
    #[arg(long, default_value_t = 10_000)]
    pub evaluation_problems: u64,
    /// Cross-validation folds over the objects.
    #[arg(long, default_value_t = 5)]
    pub folds: usize,
    /// Seed of the folds, problems and Monte Carlo draws.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Name the trained scorer is stored under (in the evaluation's store).
    #[arg(long, default_value = "coil-100")]
    pub name: String,
    /// Neighbouring scenes of the kNN scorer (0: chosen by validation on the training
    /// categories).
    #[arg(long, default_value_t = 0)]
    pub knn_neighbours: usize,
    /// Training epochs of the MLP scorer.
    #[arg(long, default_value_t = 30)]
    pub mlp_epochs: usize,
    /// Write the full report (every fold) here as JSON.
    #[arg(long)]
    pub report: Option<PathBuf>,
}

/// COIL-100 as scenes: `Images/i.png` is object i / 72 at turntable angle (i mod 72) x 5.
fn coil_scenes(root: &std::path::Path) -> anyhow::Result<Vec<Item>> {
    let labels = read_labels(&root.join("true_labels.txt"))?;
    Ok(labels
        .into_iter()
        .enumerate()
        .map(|(i, label)| {
            let angle = (i % 72) as f64 * 5.0;
            let offset = (angle / 120.0).floor() * 120.0;
            Item {
                path: root.join("Images").join(format!("{i}.png")),
                object: label.clone(),
                scene: Some(format!("{label}@{offset}")),
                view: Some(View::Angles {
                    theta_deg: angle - offset,
                    phi_deg: 0.0,
                    object_azimuth_deg: Some(angle),
                }),
                label,
                condition: None,
            }
        })
        .collect())
}

pub async fn view_selection(a: ViewEvalArgs, json: bool) -> anyhow::Result<()> {
    let root = a.shared.join("coil-100");
    if !root.join("true_labels.txt").exists() {
        anyhow::bail!("{} not found: COIL-100 is needed", root.display());
    }
    let ursa = open_core(&a.data_dir, &a.models_dir, &a.onnxruntime_dir).await?;
    let items = coil_scenes(&root)?;
    let set = ensure_set(&ursa, "eval:coil-100-scenes", &items).await?;
    let (model2, algorithm2) = a
        .second_pipeline
        .split_once('+')
        .context("--second-pipeline is MODEL+ALGORITHM")?;
    let params = serde_json::json!({
        "name": a.name,
        "image_set_id": set,
        "pipeline": {"model": a.model, "algorithm": "ward"},
        "evaluation_pipelines": [
            {"model": a.model, "algorithm": "ward"},
            {"model": model2, "algorithm": algorithm2},
        ],
        "problems": a.problems,
        "evaluation_problems": a.evaluation_problems,
        "folds": a.folds,
        "shape": {"max_categories": 15, "max_objects_per_category": 1, "max_scenes_per_object": 3},
        "seed": a.seed,
        "knn": {"neighbours": a.knn_neighbours},
        "mlp": {"epochs": a.mlp_epochs},
    });
    let result = run_job_here(&ursa, "view-scorer", params).await?;
    let report: SelectionReport = serde_json::from_value(result["report"].clone())?;
    if let Some(path) = &a.report {
        std::fs::write(path, serde_json::to_string_pretty(&result)?)?;
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    print_tables(&report);
    Ok(())
}

fn print_tables(report: &SelectionReport) {
    let mut pipelines: Vec<&str> = Vec::new();
    for r in &report.summary {
        if !pipelines.contains(&r.pipeline.as_str()) {
            pipelines.push(&r.pipeline);
        }
    }
    let mut table = Table::new();
    table.load_preset(comfy_table::presets::UTF8_BORDERS_ONLY);
    table.set_header(vec!["pipeline", "selector", "FM", "NMI", "PUR"]);
    for p in &pipelines {
        for sel in [
            "FIXED", "RAND", "OPT_glob", "OPT_ind", "knn", "mlp", "ensemble",
        ] {
            let cell = |metric: &str| {
                report
                    .summary
                    .iter()
                    .find(|r| r.pipeline == *p && r.selector == sel && r.metric == metric)
                    .map_or(String::new(), |r| format!("{:.4} ± {:.4}", r.mean, r.ci95))
            };
            table.add_row(vec![
                p.to_string(),
                sel.to_string(),
                cell("fm"),
                cell("nmi"),
                cell("purity"),
            ]);
        }
    }
    println!("{table}");
    let mut diffs = Table::new();
    diffs.load_preset(comfy_table::presets::UTF8_BORDERS_ONLY);
    diffs.set_header(vec!["scorer - baseline", "pipeline", "FM", "NMI", "PUR"]);
    let find = |c: &Comparison, metric: &str| {
        report
            .comparisons
            .iter()
            .find(|d| {
                d.scorer == c.scorer
                    && d.baseline == c.baseline
                    && d.pipeline == c.pipeline
                    && d.metric == metric
            })
            .map_or(String::new(), |d| {
                format!("{:+.4} ± {:.4}", d.difference, d.ci95)
            })
    };
    for c in report.comparisons.iter().filter(|c| c.metric == "fm") {
        diffs.add_row(vec![
            format!("{} - {}", c.scorer, c.baseline),
            c.pipeline.clone(),
            find(c, "fm"),
            find(c, "nmi"),
            find(c, "purity"),
        ]);
    }
    println!("{diffs}");
    for h in report
        .headroom_recovered
        .iter()
        .filter(|h| h.metric != "purity")
    {
        println!(
            "{} recovers {:.0}% of the OPT_ind - RAND headroom in {} under {}",
            h.selector,
            100.0 * h.mean,
            h.metric,
            h.pipeline
        );
    }
    println!(
        "default scorer (the kNN unless another kind beats it in FM under the first pipeline beyond the 95% interval): {}",
        report.winner
    );
}
