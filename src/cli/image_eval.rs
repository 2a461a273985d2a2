//! `ursa eval images`: the thesis' image clustering experiments on the real datasets, run
//! through the same core as the service (uploads, feature cache, clustering runs) over a data
//! dir of its own (`var/eval` by default), so a second run reuses the extracted features.
//!
//! - COIL-100 and UMist (thesis Appendix B): each model x {K-means, ward}, last-layer features,
//!   k = number of classes; NMI and purity of one run each (K-means with `n_init = 10`).
//! - Tools, conditions 1 to 3: the `evaluation` job (thesis Table 5.2, one random picture
//!   per object, `problems` sampled problems per condition; Table 5.4, MVEC over the pictures
//!   of each object), k = 7.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, bail};
use comfy_table::Table;

use crate::model::{ImageMetadata, PageRequest, View};
use crate::service::evaluation::{DmvcRun, EvaluationReport};
use crate::service::{ClusterRequest, FeatureRequest, Limits, UploadedImage, Ursa};
use crate::store::blobs::DiskBlobStore;
use crate::store::sqlite::SqliteStore;

#[derive(Debug, Clone, clap::Args)]
pub struct ImageEvalArgs {
    /// Datasets to run: coil-100, umist, tools.
    #[arg(long, value_delimiter = ',', default_value = "umist,tools,coil-100")]
    pub datasets: Vec<String>,
    /// Models whose features are clustered, comma-separated.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "efficientnet-lite0,efficientnet-lite1,efficientnet-lite2"
    )]
    pub models: Vec<String>,
    /// Folder of the shared datasets.
    #[arg(long, default_value = "../shared/datasets")]
    pub shared: PathBuf,
    /// A sorting dataset laid out as `conditionC/CLASS/IJ.jpg` (object I of CLASS, picture
    /// J) to evaluate as "tools"; default: SHARED/tools.
    #[arg(long)]
    pub tools: Option<PathBuf>,
    /// Data dir of the evaluation's own store (uploads and feature cache).
    #[arg(long, default_value = "var/eval")]
    pub data_dir: PathBuf,
    /// The model registry (one folder per model).
    #[arg(long, default_value = "var/models")]
    pub models_dir: PathBuf,
    /// Folder holding the ONNX Runtime library.
    #[arg(long, default_value = "var/onnxruntime")]
    pub onnxruntime_dir: PathBuf,
    /// Sampled problems per tool condition (thesis: 1000).
    #[arg(long, default_value_t = 1000)]
    pub problems: u64,
    /// MVEC draws of one picture per object (thesis: 1000).
    #[arg(long, default_value_t = 1000)]
    pub draws: u64,
    /// MVEC runs (seeds) averaged per condition and model.
    #[arg(long, default_value_t = 5)]
    pub repeats: u64,
    /// Seed of the sampled problems and MVEC draws.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// The dmvc sessions reported on each tool condition: mvnet, mvnet-fix, cc, views, and
    /// any of them with `-retrain`; none: `--dmvc ''`.
    #[arg(long, value_delimiter = ',', default_value = "mvnet")]
    pub dmvc: Vec<String>,
}

/// One picture of a dataset: file, class, physical object (and, for view selection, the
/// scene and the camera pose).
pub(crate) struct Item {
    pub path: PathBuf,
    pub label: String,
    pub object: String,
    pub condition: Option<String>,
    pub scene: Option<String>,
    pub view: Option<View>,
}

pub(crate) fn read_labels(path: &Path) -> anyhow::Result<Vec<String>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("read {}", path.display()))?;
    Ok(text
        .lines()
        .map(|l| l.trim().to_string())
        .filter(|l| !l.is_empty())
        .collect())
}

/// `folder/i.png` for every line i of `true_labels.txt`; each picture is its own object's
/// view (COIL: turntable angles, UMist: head poses).
pub(crate) fn numbered(root: &Path, folder: &str) -> anyhow::Result<Vec<Item>> {
    let labels = read_labels(&root.join("true_labels.txt"))?;
    Ok(labels
        .into_iter()
        .enumerate()
        .map(|(i, label)| Item {
            path: root.join(folder).join(format!("{i}.png")),
            object: label.clone(),
            label,
            condition: None,
            scene: None,
            view: None,
        })
        .collect())
}

/// COIL-100's features under `model`, in picture order, as a clustering-bench case with
/// k = 100; extracted through the evaluation's own store (default dirs of `eval images`).
pub(crate) async fn coil_100_features(
    shared: &Path,
    model: &str,
) -> anyhow::Result<crate::bench::Case> {
    let defaults = ["var/eval", "var/models", "var/onnxruntime"].map(Path::new);
    let ursa = open_core(defaults[0], defaults[1], defaults[2]).await?;
    let items = numbered(&shared.join("coil-100"), "Images")?;
    let set = ensure_set(&ursa, "eval:coil-100", &items).await?;
    let images = ursa.get_image_set(&set).await?.images;
    let f = ursa.features_of(&images, model).await?;
    Ok(crate::bench::Case {
        name: format!("COIL-100 {model} {}x{}", f.n, f.dim),
        data: ndarray::Array2::from_shape_vec((f.n, f.dim), f.data)?,
        k: 100,
    })
}

/// Every `condition*` folder of a sorting dataset (the shared copy has 1 to 3), in name
/// order: the folder's name and its pictures.
pub(crate) fn tool_conditions(root: &Path) -> anyhow::Result<Vec<(String, Vec<Item>)>> {
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(root)
        .with_context(|| format!("read {}", root.display()))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.is_dir()
                && p.file_name()
                    .is_some_and(|n| n.to_string_lossy().starts_with("condition"))
        })
        .collect();
    dirs.sort();
    dirs.iter()
        .map(|dir| {
            let name = dir.file_name().unwrap_or_default().to_string_lossy();
            Ok((name.to_string(), tool_condition(dir)?))
        })
        .collect()
}

/// How a tool condition is named in the evaluation tables: `condition1` is `tools-1`.
pub(crate) fn tools_row_name(condition: &str) -> String {
    let number = condition
        .trim_start_matches("conditions")
        .trim_start_matches("condition");
    format!("tools-{number}")
}

/// `DIR/CLASS/IJ.jpg` of one condition folder: object I of CLASS, picture J.
fn tool_condition(dir: &Path) -> anyhow::Result<Vec<Item>> {
    let condition = dir
        .file_name()
        .unwrap_or_default()
        .to_string_lossy()
        .to_string();
    let mut items = Vec::new();
    let mut classes: Vec<_> = std::fs::read_dir(dir)
        .with_context(|| format!("read {}", dir.display()))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.is_dir())
        .collect();
    classes.sort();
    for class_dir in classes {
        let class = class_dir.file_name().unwrap().to_string_lossy().to_string();
        let mut files: Vec<_> = std::fs::read_dir(&class_dir)?
            .flatten()
            .map(|e| e.path())
            .collect();
        files.sort();
        for path in files {
            let stem = path.file_stem().unwrap().to_string_lossy().to_string();
            let object = format!("{class}-{}", &stem[..stem.len().saturating_sub(1)]);
            items.push(Item {
                path,
                label: class.clone(),
                object,
                condition: Some(condition.clone()),
                scene: None,
                view: None,
            });
        }
    }
    Ok(items)
}

fn metadata_of(it: &Item) -> ImageMetadata {
    ImageMetadata {
        object_id: Some(it.object.clone()),
        label: Some(it.label.clone()),
        condition: it.condition.clone(),
        scene: it.scene.clone(),
        view: it.view.clone(),
        ..ImageMetadata::default()
    }
}

/// The image set named `name` holding `items`, uploaded unless a set of that name, size and
/// metadata is already in the evaluation store (a set stored before the metadata gained a
/// field is uploaded again; the features cache keeps the pictures' features).
pub(crate) async fn ensure_set(ursa: &Ursa, name: &str, items: &[Item]) -> anyhow::Result<String> {
    let mut page = PageRequest {
        limit: 500,
        after: None,
    };
    loop {
        let listed = ursa.list_image_sets(page.clone()).await?;
        for s in listed
            .items
            .iter()
            .filter(|s| s.name == name && s.n_images == items.len())
        {
            let stored = ursa.get_image_set(&s.id).await?.images;
            if stored
                .iter()
                .zip(items)
                .all(|(im, it)| im.metadata == metadata_of(it))
            {
                return Ok(s.id.clone());
            }
        }
        match listed.next_page_token {
            Some(t) => page.after = Some(t.parse()?),
            None => break,
        }
    }
    let started = Instant::now();
    let mut id: Option<String> = None;
    for chunk in items.chunks(500) {
        let files = chunk
            .iter()
            .map(|it| {
                Ok(UploadedImage {
                    file_name: it.path.file_name().unwrap().to_string_lossy().to_string(),
                    bytes: std::fs::read(&it.path)
                        .with_context(|| format!("read {}", it.path.display()))?,
                })
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        let metadata = chunk.iter().map(metadata_of).collect();
        id = Some(match &id {
            None => {
                ursa.create_image_set(Some(name.into()), files, Some(metadata))
                    .await?
                    .id
            }
            Some(id) => ursa.add_images(id, None, files, Some(metadata)).await?.id,
        });
    }
    tracing::info!(
        set = name,
        n = items.len(),
        seconds = started.elapsed().as_secs_f64(),
        "uploaded"
    );
    id.context("empty dataset")
}

/// Published figures to print beside ours (`shared/datasets/README.md`, thesis App. B and
/// Table 5.2): best CNN of the thesis per dataset and algorithm, (NMI, purity).
fn thesis_reference(dataset: &str, algorithm: &str) -> &'static str {
    match (dataset, algorithm) {
        ("coil-100", "agglomerative") => "0.967 / 0.940 (ResNet50)",
        ("coil-100", "kmeans") => "0.957 / 0.926 (ResNet50)",
        ("umist", "agglomerative") => "0.760 / 0.647 (InceptionV3)",
        ("umist", "kmeans") => "~0.66-0.70 NMI",
        // Table E.4: JULE on one network's features (GDL is its merging rule alone).
        ("umist", "gdl") => "JULE 0.84-0.95 NMI",
        ("coil-100", "gdl") => "JULE 0.979-0.996 NMI",
        ("tools-1", "agglomerative") => "0.86 / 0.85 (Xception)",
        ("tools-2", "agglomerative") => "0.90 / 0.90 (Xception)",
        ("tools-3", "agglomerative") => "0.84 / 0.85 (Xception)",
        ("tools-1", "kmeans") => "0.84 / 0.83 (Xception)",
        ("tools-2", "kmeans") => "0.87 / 0.86 (Xception)",
        ("tools-3", "kmeans") => "0.82 / 0.82 (Xception)",
        ("tools-1", "mvec-pictures (agg)") => "0.95 / 0.96 (Table 5.4, Xception)",
        ("tools-2", "mvec-pictures (agg)") => "1.00 / 1.00 (Table 5.4, Xception)",
        ("tools-3", "mvec-pictures (agg)") => "0.95 / 0.96 (Table 5.4, Xception)",
        _ => "",
    }
}

#[derive(serde::Serialize)]
struct Row {
    dataset: String,
    model: String,
    algorithm: String,
    nmi: f64,
    purity: f64,
    /// Sampled problems averaged (tools), 1 for a single run.
    runs: u64,
    /// Throughput of the feature extraction, when it ran now (not from the cache).
    images_per_s: Option<f64>,
    /// Wall time of one run with cached features (tools protocols).
    ms_per_run: Option<f64>,
}

fn request(set: &str, model: &str, algorithm: &str, k: usize, seed: u64) -> ClusterRequest {
    let mut r = ClusterRequest {
        dataset_id: None,
        image_set_id: Some(set.into()),
        features: Some(FeatureRequest::single(model)),
        algorithm: algorithm.into(),
        k: k as i64,
        params: Default::default(),
    };
    if algorithm == "kmeans" {
        r.params.seed = Some(seed);
    }
    r
}

async fn whole_set(
    ursa: &Ursa,
    dataset: &str,
    set: &str,
    items: &[Item],
    a: &ImageEvalArgs,
) -> anyhow::Result<Vec<Row>> {
    let k = {
        let mut l: Vec<&str> = items.iter().map(|i| i.label.as_str()).collect();
        l.sort();
        l.dedup();
        l.len()
    };
    let mut rows = Vec::new();
    for model in &a.models {
        for algorithm in ["kmeans", "agglomerative", "gdl"] {
            let run = ursa
                .create_clustering(request(set, model, algorithm, k, a.seed))
                .await?;
            let m = run.metrics.context("labels are present")?;
            rows.push(Row {
                dataset: dataset.into(),
                model: model.clone(),
                algorithm: algorithm.to_string(),
                nmi: m.nmi,
                purity: m.purity,
                runs: 1,
                images_per_s: run.features.and_then(|f| f.images_per_s),
                ms_per_run: None,
            });
        }
    }
    // MVEC over the models (thesis Figure 4.5): ward per model, average-linkage consensus.
    if a.models.len() > 1 {
        let mut r = request(set, &a.models[0], "mvec", k, a.seed);
        r.features = Some(FeatureRequest {
            model: None,
            models: a.models.clone(),
        });
        let t = Instant::now();
        let run = ursa.create_clustering(r).await?;
        let m = run.metrics.context("labels are present")?;
        rows.push(Row {
            dataset: dataset.into(),
            model: "mvec over all models".into(),
            algorithm: "mvec-models (agg)".into(),
            nmi: m.nmi,
            purity: m.purity,
            runs: 1,
            images_per_s: None,
            ms_per_run: Some(t.elapsed().as_secs_f64() * 1e3),
        });
    }
    Ok(rows)
}

/// The chapter 5 protocols on the tool dataset, as an `evaluation` job run by a worker of
/// this process (so the report is stored like any job's).
async fn tools(ursa: &Ursa, set: &str, a: &ImageEvalArgs) -> anyhow::Result<Vec<Row>> {
    let dmvc: Vec<DmvcRun> = a
        .dmvc
        .iter()
        .filter(|v| !v.is_empty())
        .map(|v| DmvcRun::from_label(v))
        .collect();
    let params = serde_json::json!({
        "image_set_id": set,
        "models": a.models,
        "problems": a.problems,
        "draws": a.draws,
        "repeats": a.repeats,
        "seed": a.seed,
        "dmvc": dmvc,
    });
    let report: EvaluationReport =
        serde_json::from_value(run_job_here(ursa, "evaluation", params).await?)?;
    tracing::info!(objects = ?report.n_objects, features_ms = report.features_ms, "evaluation stored");
    Ok(report
        .rows
        .into_iter()
        .map(|r| Row {
            dataset: tools_row_name(&r.condition),
            model: r.model,
            algorithm: if r.protocol == "mvec-pictures" {
                "mvec-pictures (agg)".to_string()
            } else {
                r.algorithm
            },
            nmi: r.nmi,
            purity: r.purity,
            runs: r.runs,
            images_per_s: None,
            ms_per_run: Some(r.ms_per_run),
        })
        .collect())
}

/// Runs a job of `kind` through workers of this process (so its result is stored like any
/// job's), logging its events; answers the job's result.
pub(crate) async fn run_job_here(
    ursa: &Ursa,
    kind: &str,
    params: serde_json::Value,
) -> anyhow::Result<serde_json::Value> {
    let job = ursa.create_job(kind, params).await?;
    let (stop, shutdown) = tokio::sync::watch::channel(false);
    let workers = crate::worker::spawn_workers(ursa.clone(), Default::default(), shutdown);
    let mut events = Box::pin(ursa.watch_job(&job.id, None, 0).await?.1);
    while let Some(e) = futures::StreamExt::next(&mut events).await {
        let e = e?;
        tracing::info!(kind = %e.kind, data = %e.data, "{kind} job");
    }
    let _ = stop.send(true);
    for w in workers {
        let _ = w.await;
    }
    let job = ursa.get_job(&job.id).await?;
    job.result.with_context(|| {
        format!(
            "{kind} job {}: {}",
            job.status.as_str(),
            job.error.unwrap_or_default()
        )
    })
}

/// A core over the evaluation's own data dir, with the model registry.
pub(crate) async fn open_core(
    data_dir: &Path,
    models_dir: &Path,
    onnxruntime_dir: &Path,
) -> anyhow::Result<Ursa> {
    std::fs::create_dir_all(data_dir)?;
    let store = Arc::new(SqliteStore::open(&data_dir.join("ursa.db")).await?);
    let blobs = Arc::new(DiskBlobStore::new(data_dir.join("blobs")));
    let library = crate::features::onnx::find_library(onnxruntime_dir);
    let registry = crate::server::open_model_registry(models_dir, library, onnxruntime_dir, None);
    if let Some(e) = registry.runtime_error() {
        bail!("{e}");
    }
    // A local evaluation is not a client's request: no deadline (a COIL-100 clustering
    // whose 7,200 pictures still need their features takes minutes), the memory budget kept.
    let mut limits = Limits::default();
    limits.budget.request_deadline = std::time::Duration::from_secs(24 * 3600);
    Ok(Ursa::new(store, blobs, limits).with_models(Arc::new(registry)))
}

pub async fn images(a: ImageEvalArgs, json: bool) -> anyhow::Result<()> {
    let ursa = open_core(&a.data_dir, &a.models_dir, &a.onnxruntime_dir).await?;
    let mut rows = Vec::new();
    for dataset in &a.datasets {
        let started = Instant::now();
        match dataset.as_str() {
            "coil-100" | "umist" => {
                let root = a.shared.join(dataset);
                let items = numbered(&root, if dataset == "umist" { "raw" } else { "Images" })?;
                let set = ensure_set(&ursa, &format!("eval:{dataset}"), &items).await?;
                rows.extend(whole_set(&ursa, dataset, &set, &items, &a).await?);
            }
            "tools" => {
                let root = a.tools.clone().unwrap_or_else(|| a.shared.join("tools"));
                let items: Vec<Item> = tool_conditions(&root)?
                    .into_iter()
                    .flat_map(|(_, items)| items)
                    .collect();
                let set = ensure_set(&ursa, &format!("eval:{}", root.display()), &items).await?;
                rows.extend(tools(&ursa, &set, &a).await?);
            }
            other => bail!("unknown dataset {other}: expected coil-100, umist or tools"),
        }
        tracing::info!(
            dataset,
            seconds = started.elapsed().as_secs_f64(),
            "evaluated"
        );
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
        "extraction img/s",
        "ms per run",
        "thesis NMI / PUR",
    ]);
    for r in &rows {
        table.add_row(vec![
            r.dataset.clone(),
            r.model.clone(),
            r.algorithm.to_string(),
            format!("{:.3}", r.nmi),
            format!("{:.3}", r.purity),
            r.runs.to_string(),
            r.images_per_s
                .map_or("cached".into(), |v| format!("{v:.1}")),
            r.ms_per_run.map_or(String::new(), |v| format!("{v:.0}")),
            thesis_reference(&r.dataset, &r.algorithm).to_string(),
        ]);
    }
    println!(
        "Image clustering, last-layer (global-pooled) features; tools: mean over sampled problems, one random picture per object"
    );
    println!("{table}");
    Ok(())
}
