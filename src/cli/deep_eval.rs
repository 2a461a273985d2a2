//! `ursa eval deep-clustering`: thesis Appendix E's layout for deep clustering on COIL-100 and
//! UMist, through the same core as the service (the feature cache of `eval images`): per
//! model agglomerative (ward), the merging rule alone (gdl) and JULE over several seeds, NMI
//! and purity with the thesis' figures beside them, where the time of JULE goes (training,
//! neighbour graphs, merging), and Figure 4.8's check: K-means on JULE's learned embedding
//! against K-means on the raw features; over all the models MVEC, then DMVC's CC,
//! MVnet_fix, MVnet and MVnet-retrain.

use std::time::Instant;

use anyhow::{Context, bail};
use comfy_table::Table;

use super::image_eval::{Item, ensure_set, numbered, open_core, tool_conditions, tools_row_name};
use crate::cluster::kmeans::KMeansParams;
use crate::metrics::{self, Scores};
use crate::service::evaluation::DmvcRun;
use crate::service::{ClusterParams, ClusterRequest, FeatureRequest, Ursa};

#[derive(Debug, Clone, clap::Args)]
pub struct DeepEvalArgs {
    /// Datasets to run: umist, coil-100, tools (each condition's pictures, eta 0.9).
    #[arg(long, value_delimiter = ',', default_value = "umist,coil-100")]
    pub datasets: Vec<String>,
    /// Models of the per-model rows; DMVC uses them all.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "efficientnet-lite0,efficientnet-lite1,efficientnet-lite2"
    )]
    pub models: Vec<String>,
    /// JULE runs (seeds 0, 1, ...) averaged per model.
    #[arg(long, default_value_t = 5)]
    pub seeds: u64,
    /// JULE's training epochs per period (the paper's 20 by default).
    #[arg(long)]
    pub epochs: Option<u64>,
    /// JULE's other parameters, when not the paper's defaults.
    #[arg(long)]
    pub gamma: Option<f64>,
    /// JULE's SGD learning rate (default 0.01).
    #[arg(long)]
    pub learning_rate: Option<f64>,
    /// JULE's triplet margin (default 0.2).
    #[arg(long)]
    pub margin: Option<f64>,
    /// Where JULE's negatives come from: any (default) or affine.
    #[arg(long)]
    pub negatives: Option<String>,
    /// DMVC variants over all the models: mvnet, mvnet-fix, cc, views, and any of them
    /// with `-retrain` (JULE's final retraining, thesis MVnet-retrain); none: `--variants ''`.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "cc,mvnet-fix,mvnet,mvnet-retrain,views,views-retrain"
    )]
    pub variants: Vec<String>,
    /// Only the DMVC rows (no per-model runs): `ursa bench deep-clustering`.
    #[arg(long)]
    pub only_dmvc: bool,
    /// The shared datasets folder.
    #[arg(long, default_value = "../shared/datasets")]
    pub shared: std::path::PathBuf,
    /// Data dir of the evaluation's own store (features cached there).
    #[arg(long, default_value = "var/eval")]
    pub data_dir: std::path::PathBuf,
    /// The model registry (one folder per model).
    #[arg(long, default_value = "var/models")]
    pub models_dir: std::path::PathBuf,
    /// Folder holding the ONNX Runtime library.
    #[arg(long, default_value = "var/onnxruntime")]
    pub onnxruntime_dir: std::path::PathBuf,
}

/// The unfolding rate the thesis uses: 0.2 on faces, 0.9 elsewhere.
fn eta_of(dataset: &str) -> f64 {
    if dataset == "umist" { 0.2 } else { 0.9 }
}

/// Thesis Appendix E (Table E.3 COIL-100, E.4 UMist), NMI over its ten networks.
fn thesis(dataset: &str, algorithm: &str) -> &'static str {
    match (dataset, algorithm) {
        ("umist", "agglomerative") => "0.68-0.78 (one network)",
        ("umist", "jule") => "0.84-0.95 (one network)",
        ("umist", "dmvc mvnet") => "0.966 (MVnet)",
        ("umist", "dmvc mvnet-retrain") => "0.984 (MVnet-retrain)",
        ("umist", "dmvc mvnet-fix") => "MVnet_fix (Table E.4)",
        ("umist", "dmvc cc") => "CC (Table E.4)",
        ("coil-100", "agglomerative") => "0.93-0.97 (one network)",
        ("coil-100", "jule") => "0.979-0.996 (one network)",
        ("coil-100", "dmvc mvnet") => "0.995 (MVnet)",
        ("coil-100", "dmvc mvnet-retrain") => "0.996 (MVnet-retrain)",
        _ => "",
    }
}

#[derive(serde::Serialize)]
struct Row {
    dataset: String,
    model: String,
    algorithm: String,
    nmi: f64,
    nmi_std: f64,
    purity: f64,
    runs: u64,
    seconds_per_run: f64,
    /// Where JULE's time went, seconds per run: training, graphs, merging.
    split: Option<[f64; 3]>,
}

/// A clustering of the set over the features of `models` (one, or several for the
/// multi-view algorithms).
fn request(
    set: &str,
    models: &[String],
    algorithm: &str,
    k: usize,
    params: ClusterParams,
) -> ClusterRequest {
    let features = match models {
        [one] => FeatureRequest::single(one),
        many => FeatureRequest {
            model: None,
            models: many.to_vec(),
        },
    };
    ClusterRequest {
        dataset_id: None,
        image_set_id: Some(set.into()),
        features: Some(features),
        algorithm: algorithm.into(),
        k: k as i64,
        params,
    }
}

fn mean_std(v: &[f64]) -> (f64, f64) {
    let m = v.iter().sum::<f64>() / v.len().max(1) as f64;
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len().max(1) as f64;
    (m, var.sqrt())
}

async fn dataset_rows(
    ursa: &Ursa,
    dataset: &str,
    items: &[Item],
    a: &DeepEvalArgs,
) -> anyhow::Result<Vec<Row>> {
    let set = ensure_set(ursa, &format!("eval:{dataset}"), items).await?;
    let truth = metrics::encode(&items.iter().map(|i| i.label.clone()).collect::<Vec<_>>());
    let k = truth.iter().max().map_or(0, |m| m + 1);
    let mut rows = Vec::new();
    for model in a.models.iter().filter(|_| !a.only_dmvc) {
        let one = std::slice::from_ref(model);
        for algorithm in ["agglomerative", "gdl"] {
            let t = Instant::now();
            let run = ursa
                .create_clustering(request(&set, one, algorithm, k, Default::default()))
                .await?;
            let m = run.metrics.context("labels are present")?;
            rows.push(Row {
                dataset: dataset.into(),
                model: model.clone(),
                algorithm: algorithm.into(),
                nmi: m.nmi,
                nmi_std: 0.0,
                purity: m.purity,
                runs: 1,
                seconds_per_run: t.elapsed().as_secs_f64(),
                split: None,
            });
        }
        let (mut nmi, mut purity, mut kmeans_learned) = (Vec::new(), Vec::new(), Vec::new());
        let (mut seconds, mut split) = (0.0, [0.0; 3]);
        for seed in 0..a.seeds {
            let params = ClusterParams {
                seed: Some(seed),
                eta: Some(eta_of(dataset)),
                epochs: a.epochs,
                gamma: a.gamma,
                learning_rate: a.learning_rate,
                margin: a.margin,
                negatives: a.negatives.clone(),
                ..Default::default()
            };
            let t = Instant::now();
            let run = ursa
                .create_clustering(request(&set, one, "jule", k, params))
                .await?;
            seconds += t.elapsed().as_secs_f64();
            let m = run.metrics.context("labels are present")?;
            nmi.push(m.nmi);
            purity.push(m.purity);
            for p in run.merging.iter().flat_map(|r| &r.periods) {
                split[0] += p.train_ms / 1e3;
                split[1] += p.graph_ms / 1e3;
                split[2] += p.merge_ms / 1e3;
            }
            // Figure 4.8: K-means on the learned embedding.
            let (_, embedding) = ursa.clustering_embedding(&run.id).await?;
            let km = KMeansParams {
                seed,
                ..KMeansParams::new(k)
            }
            .fit(embedding.view())?;
            kmeans_learned.push(Scores::compute(&truth, &km.labels).nmi);
        }
        let runs = a.seeds.max(1) as f64;
        let (m, s) = mean_std(&nmi);
        rows.push(Row {
            dataset: dataset.into(),
            model: model.clone(),
            algorithm: "jule".into(),
            nmi: m,
            nmi_std: s,
            purity: mean_std(&purity).0,
            runs: a.seeds,
            seconds_per_run: seconds / runs,
            split: Some(split.map(|v| v / runs)),
        });
        // K-means on the raw features, and on the learned embedding.
        let raw = ursa
            .create_clustering(request(
                &set,
                one,
                "kmeans",
                k,
                ClusterParams {
                    seed: Some(0),
                    ..Default::default()
                },
            ))
            .await?
            .metrics
            .context("labels are present")?;
        for (name, value, std) in [
            ("kmeans (raw features)", raw.nmi, 0.0),
            (
                "kmeans (jule embedding)",
                mean_std(&kmeans_learned).0,
                mean_std(&kmeans_learned).1,
            ),
        ] {
            rows.push(Row {
                dataset: dataset.into(),
                model: model.clone(),
                algorithm: name.into(),
                nmi: value,
                nmi_std: std,
                purity: f64::NAN,
                runs: if std > 0.0 { a.seeds } else { 1 },
                seconds_per_run: f64::NAN,
                split: None,
            });
        }
    }
    if a.models.len() > 1 {
        // MVEC over the models (thesis 4.2, MVEC_agg): Appendix E's ensemble baseline.
        let r = request(
            &set,
            &a.models,
            "mvec",
            k,
            ClusterParams {
                seed: Some(0),
                views: Some("models".into()),
                ..Default::default()
            },
        );
        let t = Instant::now();
        let run = ursa.create_clustering(r).await?;
        let m = run.metrics.context("labels are present")?;
        rows.push(Row {
            dataset: dataset.into(),
            model: "all models".into(),
            algorithm: "mvec".into(),
            nmi: m.nmi,
            nmi_std: 0.0,
            purity: m.purity,
            runs: 1,
            seconds_per_run: t.elapsed().as_secs_f64(),
            split: None,
        });
        for name in a.variants.iter().filter(|v| !v.is_empty()) {
            // `mvnet-retrain` is mvnet with JULE's final retraining (thesis MVnet-retrain).
            let DmvcRun { variant, retrain } = DmvcRun::from_label(name);
            let (mut nmi, mut purity, mut seconds, mut split) =
                (Vec::new(), Vec::new(), 0.0, [0.0; 3]);
            for seed in 0..a.seeds {
                let r = request(
                    &set,
                    &a.models,
                    "dmvc",
                    k,
                    ClusterParams {
                        seed: Some(seed),
                        eta: Some(eta_of(dataset)),
                        epochs: a.epochs,
                        gamma: a.gamma,
                        learning_rate: a.learning_rate,
                        margin: a.margin,
                        negatives: a.negatives.clone(),
                        variant: variant.clone(),
                        retrain,
                        ..Default::default()
                    },
                );
                let t = Instant::now();
                let run = ursa.create_clustering(r).await?;
                seconds += t.elapsed().as_secs_f64();
                let m = run.metrics.context("labels are present")?;
                nmi.push(m.nmi);
                purity.push(m.purity);
                for (i, phase) in ["train", "graph", "merge"].iter().enumerate() {
                    split[i] += run.timings_ms.get(*phase).copied().unwrap_or(0.0) / 1e3;
                }
                if seed == 0 {
                    let stages: Vec<String> = run
                        .timings_ms
                        .iter()
                        .filter(|(name, _)| name.starts_with("stage "))
                        .map(|(name, ms)| format!("{} {:.1} s", &name[6..], ms / 1e3))
                        .collect();
                    tracing::info!(dataset, variant = %name, stages = %stages.join(", "), "dmvc stages");
                }
            }
            let runs = a.seeds.max(1) as f64;
            let (m, s) = mean_std(&nmi);
            rows.push(Row {
                dataset: dataset.into(),
                model: "all models".into(),
                algorithm: format!("dmvc {name}"),
                nmi: m,
                nmi_std: s,
                purity: mean_std(&purity).0,
                runs: a.seeds,
                seconds_per_run: seconds / runs,
                split: Some(split.map(|v| v / runs)),
            });
        }
    }
    Ok(rows)
}

pub async fn deep_clustering(a: DeepEvalArgs, json: bool) -> anyhow::Result<()> {
    let ursa = open_core(&a.data_dir, &a.models_dir, &a.onnxruntime_dir).await?;
    let mut rows = Vec::new();
    for dataset in &a.datasets {
        let folder = match dataset.as_str() {
            "umist" => "raw",
            "coil-100" => "Images",
            "tools" => {
                // Each condition's pictures clustered as a dataset of its own, k = classes.
                for (name, items) in tool_conditions(&a.shared.join("tools"))? {
                    rows.extend(dataset_rows(&ursa, &tools_row_name(&name), &items, &a).await?);
                }
                continue;
            }
            other => bail!("unknown dataset {other}: expected umist, coil-100 or tools"),
        };
        let items = numbered(&a.shared.join(dataset), folder)?;
        rows.extend(dataset_rows(&ursa, dataset, &items, &a).await?);
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    let mut table = Table::new();
    table.load_preset(comfy_table::presets::UTF8_BORDERS_ONLY);
    table.set_header(vec![
        "dataset",
        "model",
        "algorithm",
        "NMI",
        "PUR",
        "runs",
        "s per run",
        "train / graph / merge s",
        "thesis NMI",
    ]);
    for r in &rows {
        table.add_row(vec![
            r.dataset.clone(),
            r.model.clone(),
            r.algorithm.clone(),
            if r.runs > 1 {
                format!("{:.3} ± {:.3}", r.nmi, r.nmi_std)
            } else {
                format!("{:.3}", r.nmi)
            },
            if r.purity.is_nan() {
                String::new()
            } else {
                format!("{:.3}", r.purity)
            },
            r.runs.to_string(),
            if r.seconds_per_run.is_nan() {
                String::new()
            } else {
                format!("{:.2}", r.seconds_per_run)
            },
            r.split.map_or(String::new(), |s| {
                format!("{:.2} / {:.2} / {:.2}", s[0], s[1], s[2])
            }),
            thesis(&r.dataset, &r.algorithm).to_string(),
        ]);
    }
    println!(
        "Deep clustering (thesis Appendix E layout): last-layer features, JULE eta 0.2 on UMist, 0.9 on COIL-100 and the tools"
    );
    println!("{table}");
    Ok(())
}
