//! Client commands for image sets, sorting sessions and jobs: a folder of pictures uploaded
//! with its metadata, a sorting read as bins, a job watched with a progress bar. Each is one
//! or a few calls of the HTTP API; the rules stay in the server.

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, bail};
use clap::Subcommand;
use serde_json::{Value, json};

use super::client::{items, print_table, send, text};

#[derive(Debug, Subcommand)]
pub enum ImagesCommand {
    /// Upload every JPEG and PNG under a folder (sorted by path) as one image set.
    Upload {
        /// The folder (searched recursively).
        dir: PathBuf,
        /// Image set name (default: the folder's name).
        #[arg(long)]
        name: Option<String>,
        /// Each picture's `label` is the name of the folder holding it (`CLASS/IJ.jpg`).
        #[arg(long)]
        label_from_dir: bool,
        /// Each picture's `object_id` is its folder's name, `-`, and the first N characters
        /// of its file name (the tools' `CLASS/IJ.jpg`: object I of CLASS with N = 1).
        #[arg(long, value_name = "N")]
        object_from_name: Option<usize>,
        /// A CSV of metadata: a `file` column (path relative to DIR) and any of `object_id`,
        /// `label`, `condition`, `scene`; its values win over the two options above.
        #[arg(long, value_name = "CSV")]
        metadata: Option<PathBuf>,
    },
    /// List the image sets.
    List,
    /// Show an image set and its pictures.
    Show {
        /// The image set's id.
        id: String,
    },
    /// Delete an image set (its pictures' blobs stay while other sets use them).
    Delete {
        /// The image set's id.
        id: String,
    },
}

#[derive(Debug, clap::Args)]
pub struct SortArgs {
    /// The image set (every picture needs an `object_id`).
    #[arg(long)]
    pub image_set: String,
    /// Number of bins.
    #[arg(long)]
    pub bins: i64,
    /// single-view, mvec-pictures (the server's default), mvec-models, mvec-all or dmvc.
    #[arg(long)]
    pub method: Option<String>,
    /// Models to use (default: the method's).
    #[arg(long, value_delimiter = ',')]
    pub models: Option<Vec<String>>,
    /// Seed of the picture draws (the server draws one when omitted; the session shows it).
    #[arg(long)]
    pub seed: Option<u64>,
    /// dmvc only: mvnet (the server's default), mvnet-fix, cc or views.
    #[arg(long)]
    pub variant: Option<String>,
    /// dmvc only: JULE's final retraining on the found clusters.
    #[arg(long)]
    pub retrain: bool,
}

#[derive(Debug, Subcommand)]
pub enum JobsCommand {
    /// List the jobs, newest first.
    List {
        /// Only jobs of this kind (features, clustering, sorting, ...).
        #[arg(long)]
        kind: Option<String>,
    },
    /// Show a job (its result once finished).
    Show {
        /// The job's id.
        id: String,
    },
    /// Follow a job with a progress bar until it ends; prints its result.
    Watch {
        /// The job's id.
        id: String,
        /// Seconds between two looks at the job.
        #[arg(long, default_value_t = 0.5)]
        every: f64,
    },
    /// Ask a job to stop.
    Cancel {
        /// The job's id.
        id: String,
    },
}

/// The file at `path` as an `image` part of an upload, named by its path from the folder
/// above `dir` (`DIR/CLASS/IJ.jpg`, as a browser names the files of a chosen folder): the
/// server reads labels and object ids from these names when asked ([`upload_form`]).
pub(crate) fn picture_part(dir: &Path, path: &Path) -> anyhow::Result<reqwest::multipart::Part> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let top = dir.parent().unwrap_or(Path::new(""));
    let file_name = path
        .strip_prefix(top)
        .unwrap_or(path)
        .components()
        .map(|c| c.as_os_str().to_string_lossy())
        .collect::<Vec<_>>()
        .join("/");
    Ok(reqwest::multipart::Part::bytes(bytes).file_name(file_name))
}

/// An upload of `files` (under `dir`): the pictures, the naming rule the server applies
/// (`label_from_dir`, `object_from_name`; the rule lives in the core, written once), and
/// the metadata of a CSV, which wins over what the names say.
pub(crate) fn upload_form(
    dir: &Path,
    files: &[PathBuf],
    label_from_dir: bool,
    object_from_name: Option<usize>,
    csv: Option<&std::collections::HashMap<String, Value>>,
) -> anyhow::Result<reqwest::multipart::Form> {
    let mut form = reqwest::multipart::Form::new();
    for path in files {
        form = form.part("image", picture_part(dir, path)?);
    }
    if label_from_dir {
        form = form.text("label_from_dir", "true");
    }
    if let Some(n) = object_from_name {
        form = form.text("object_from_name", n.to_string());
    }
    if let Some(csv) = csv {
        let meta = files
            .iter()
            .map(|path| {
                let relative = path.strip_prefix(dir).unwrap_or(path).to_string_lossy();
                csv.get(relative.as_ref())
                    .cloned()
                    .unwrap_or_else(|| json!({}))
            })
            .collect();
        form = form.text("metadata", Value::Array(meta).to_string());
    }
    Ok(form)
}

/// The pictures under `dir`, sorted by path.
pub(crate) fn pictures(dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for entry in
            std::fs::read_dir(&d).with_context(|| format!("cannot read {}", d.display()))?
        {
            let path = entry?.path();
            if path.is_dir() {
                todo.push(path);
            } else if path
                .extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "jpg" | "jpeg" | "png"))
            {
                out.push(path);
            }
        }
    }
    out.sort();
    Ok(out)
}

/// The metadata CSV as rows keyed by their `file` column.
fn metadata_csv(path: &Path) -> anyhow::Result<std::collections::HashMap<String, Value>> {
    let mut reader =
        csv::Reader::from_path(path).with_context(|| format!("cannot read {}", path.display()))?;
    let headers = reader.headers()?.clone();
    let file_col = headers
        .iter()
        .position(|h| h == "file")
        .context("the metadata CSV needs a `file` column")?;
    let mut rows = std::collections::HashMap::new();
    for record in reader.records() {
        let record = record?;
        let mut meta = serde_json::Map::new();
        for (i, h) in headers.iter().enumerate() {
            if i != file_col && matches!(h, "object_id" | "label" | "condition" | "scene") {
                meta.insert(h.to_string(), json!(record.get(i).unwrap_or("")));
            }
        }
        rows.insert(
            record.get(file_col).unwrap_or("").to_string(),
            Value::Object(meta),
        );
    }
    Ok(rows)
}

pub async fn images(server: &str, json_out: bool, cmd: ImagesCommand) -> anyhow::Result<()> {
    let http = super::http_client();
    let body = match cmd {
        ImagesCommand::Upload {
            dir,
            name,
            label_from_dir,
            object_from_name,
            metadata,
        } => {
            let files = pictures(&dir)?;
            if files.is_empty() {
                bail!("no .jpg, .jpeg or .png file under {}", dir.display());
            }
            let csv = metadata.as_deref().map(metadata_csv).transpose()?;
            let name = name.unwrap_or_else(|| {
                dir.file_name()
                    .map_or("pictures".into(), |n| n.to_string_lossy().to_string())
            });
            let form = upload_form(&dir, &files, label_from_dir, object_from_name, csv.as_ref())?
                .text("name", name);
            send(http.post(format!("{server}/v1/image-sets")).multipart(form)).await?
        }
        ImagesCommand::List => send(http.get(format!("{server}/v1/image-sets"))).await?,
        ImagesCommand::Show { id } => {
            send(http.get(format!("{server}/v1/image-sets/{id}"))).await?
        }
        ImagesCommand::Delete { id } => {
            send(http.delete(format!("{server}/v1/image-sets/{id}"))).await?;
            json!({"deleted": id})
        }
    };
    if json_out {
        println!("{}", serde_json::to_string_pretty(&body)?);
        return Ok(());
    }
    if let Some(deleted) = body["deleted"].as_str() {
        println!("deleted {deleted}");
        return Ok(());
    }
    let sets = items(&body, "image_sets");
    let rows = sets
        .iter()
        .map(|s| {
            vec![
                text(s, "id"),
                text(s, "name"),
                s["n_images"].to_string(),
                text(s, "created_at"),
            ]
        })
        .collect();
    print_table(&["id", "name", "pictures", "created"], rows);
    if let Some(images) = body["images"].as_array() {
        let rows = images
            .iter()
            .map(|im| {
                let field = |k: &str| text(im, k);
                vec![
                    field("id"),
                    field("file_name"),
                    format!("{}x{}", im["width"], im["height"]),
                    field("object_id"),
                    field("label"),
                    field("condition"),
                ]
            })
            .collect();
        print_table(
            &["image id", "file", "size", "object", "label", "condition"],
            rows,
        );
    }
    Ok(())
}

pub async fn sort(server: &str, json_out: bool, a: SortArgs) -> anyhow::Result<()> {
    let mut request = json!({"image_set_id": a.image_set, "bins": a.bins});
    if let Some(m) = a.method {
        request["method"] = json!(m);
    }
    if let Some(models) = a.models {
        request["models"] = json!(models);
    }
    if let Some(seed) = a.seed {
        request["seed"] = json!(seed);
    }
    if let Some(variant) = a.variant {
        request["variant"] = json!(variant);
    }
    if a.retrain {
        request["retrain"] = json!(true);
    }
    let body = send(
        super::http_client()
            .post(format!("{server}/v1/sorting-sessions"))
            .json(&request),
    )
    .await?;
    if json_out {
        println!("{}", serde_json::to_string_pretty(&body)?);
        return Ok(());
    }
    let objects = body["objects"].as_array().cloned().unwrap_or_default();
    let rows = body["bins"]
        .as_array()
        .into_iter()
        .flatten()
        .map(|b| {
            let members: Vec<String> = objects
                .iter()
                .filter(|o| o["bin"] == b["bin"])
                .map(|o| {
                    let flag = if o["ambiguous"].as_bool() == Some(true) {
                        " ?"
                    } else {
                        ""
                    };
                    format!(
                        "{} ({:.2}){flag}",
                        o["object_id"].as_str().unwrap_or(""),
                        o["confidence"].as_f64().unwrap_or(0.0)
                    )
                })
                .collect();
            vec![
                b["bin"].to_string(),
                text(b, "majority_label"),
                members.join(", "),
                format!(
                    "{server}{}",
                    b["medoid_thumbnail_url"].as_str().unwrap_or("")
                ),
            ]
        })
        .collect();
    println!(
        "sorting session {} ({}, {} bins); confidence in parentheses, ? marks an ambiguous object",
        body["id"].as_str().unwrap_or(""),
        body["method"].as_str().unwrap_or(""),
        body["n_bins"]
    );
    print_table(
        &["bin", "majority label", "objects", "medoid thumbnail"],
        rows,
    );
    if let Some(m) = body.get("metrics").filter(|m| !m.is_null()) {
        println!(
            "against the labels: NMI {:.3}, purity {:.3}",
            m["nmi"].as_f64().unwrap_or(f64::NAN),
            m["purity"].as_f64().unwrap_or(f64::NAN)
        );
    }
    Ok(())
}

/// Whether a job status is final.
pub(super) fn ended(status: &str) -> bool {
    matches!(status, "finished" | "failed" | "cancelled")
}

pub async fn jobs(server: &str, json_out: bool, cmd: JobsCommand) -> anyhow::Result<()> {
    let http = super::http_client();
    let body = match cmd {
        JobsCommand::List { kind } => {
            let mut req = http.get(format!("{server}/v1/jobs"));
            if let Some(kind) = kind {
                req = req.query(&[("kind", kind)]);
            }
            send(req).await?
        }
        JobsCommand::Show { id } => send(http.get(format!("{server}/v1/jobs/{id}"))).await?,
        JobsCommand::Cancel { id } => {
            send(http.post(format!("{server}/v1/jobs/{id}/cancel"))).await?
        }
        JobsCommand::Watch { id, every } => {
            if !(every.is_finite() && every > 0.0) {
                bail!("--every must be a positive number of seconds");
            }
            let bar = indicatif::ProgressBar::new(1000);
            bar.set_style(
                indicatif::ProgressStyle::with_template(
                    "{spinner} [{elapsed_precise}] {bar:40} {percent:>3}% {msg}",
                )
                .context("progress template")?,
            );
            let job = loop {
                let job = send(http.get(format!("{server}/v1/jobs/{id}"))).await?;
                let status = text(&job, "status");
                bar.set_position(
                    (job["progress"].as_f64().unwrap_or(0.0).clamp(0.0, 1.0) * 1000.0) as u64,
                );
                bar.set_message(format!(
                    "{status}: {}",
                    job["message"].as_str().unwrap_or("")
                ));
                if ended(&status) {
                    break job;
                }
                tokio::time::sleep(Duration::from_secs_f64(every)).await;
            };
            bar.finish();
            job
        }
    };
    if json_out {
        println!("{}", serde_json::to_string_pretty(&body)?);
        return Ok(());
    }
    let jobs = items(&body, "jobs");
    let rows = jobs
        .iter()
        .map(|j| {
            vec![
                text(j, "id"),
                text(j, "kind"),
                text(j, "status"),
                format!("{:.0}%", j["progress"].as_f64().unwrap_or(0.0) * 100.0),
                text(j, "message"),
                text(j, "created_at"),
            ]
        })
        .collect();
    print_table(
        &["id", "kind", "status", "progress", "message", "created"],
        rows,
    );
    if jobs.len() == 1 {
        if let Some(error) = body["error"].as_str() {
            println!("error: {error}");
        }
        if let Some(result) = body.get("result").filter(|r| !r.is_null()) {
            println!("{}", serde_json::to_string_pretty(result)?);
        }
    }
    Ok(())
}
