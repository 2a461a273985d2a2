//! `ursa bench scale-out` (issue 21): one sharded `view-scores` job run by 1, 2 and 3 worker
//! processes (`ursa worker --job-shards N`) over one PostgreSQL database and one blob folder,
//! queued through an API process (`ursa serve --no-workers`); its wall time and problems per
//! second for each N, and the results compared (the same seed gives the same scores, whoever
//! computed which piece). Then the coordination's cost: how many job claims (claim and
//! finish) and piece claims per second the database sustains, from several claimers with
//! their own connection pools as separate processes have; and from these, the projection of
//! what N machines give.
//!
//! Each worker runs its pieces on `--threads-per-worker` threads (`RAYON_NUM_THREADS`, as
//! the Kubernetes manifest sets it from the CPU limit), so that N workers on this machine
//! stand for N machines of that size until the cores run out.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use serde_json::{Value, json};

use super::pages::answer;
use crate::model::{Job, JobKind, RunStatus};

#[derive(Debug, Clone, clap::Args)]
pub struct ScaleOutBench {
    /// A PostgreSQL server's admin URL: the benchmark creates its own database there and
    /// drops it at the end.
    #[arg(long, default_value = "postgres://postgres@127.0.0.1:5432/postgres")]
    pub postgres: String,
    /// Worker process counts to run the job with, in order.
    #[arg(long, value_delimiter = ',', default_value = "1,2,3")]
    pub workers: Vec<usize>,
    /// Threads of each worker (its `RAYON_NUM_THREADS`).
    #[arg(long, default_value_t = 1)]
    pub threads_per_worker: usize,
    /// Monte Carlo problems of the view-score job (pieces of 100,000).
    #[arg(long, default_value_t = 2_000_000)]
    pub problems: u64,
    /// Jobs claimed and finished in the claims measurement (and pieces claimed).
    #[arg(long, default_value_t = 2_000)]
    pub claims: usize,
    /// Concurrent claimers in the claims measurement.
    #[arg(long, default_value_t = 4)]
    pub claimers: usize,
    /// Folder of the converted models (the job's features: efficientnet-lite0).
    #[arg(long, default_value = "var/models")]
    pub models_dir: PathBuf,
    /// ONNX Runtime's shared library (default: the one `make models` put under var/).
    #[arg(long)]
    pub onnxruntime_lib: Option<PathBuf>,
}

/// An `ursa` process of the benchmark, killed when dropped.
struct Process {
    child: std::process::Child,
    http: String,
}

impl Drop for Process {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

struct Setup<'a> {
    bench: &'a ScaleOutBench,
    database_url: String,
    blob_url: String,
    dir: PathBuf,
    onnxruntime: Option<PathBuf>,
}

fn free_port() -> anyhow::Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

impl Setup<'_> {
    /// `ursa serve --no-workers` or `ursa worker --job-shards shards`, ready.
    async fn spawn(&self, command: &str, shards: usize) -> anyhow::Result<Process> {
        let port = free_port()?;
        let mut cmd = std::process::Command::new(std::env::current_exe()?);
        cmd.arg(command)
            .args(["--http-addr", &format!("127.0.0.1:{port}")])
            .args(["--grpc-addr", &format!("127.0.0.1:{}", free_port()?)])
            .args(["--database-url", &self.database_url])
            .args(["--blob-url", &self.blob_url])
            .arg("--data-dir")
            .arg(self.dir.join(format!("{command}-{port}")))
            .arg("--models-dir")
            .arg(&self.bench.models_dir)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null());
        if let Some(lib) = &self.onnxruntime {
            cmd.arg("--onnxruntime-lib").arg(lib);
        }
        if command == "serve" {
            cmd.arg("--no-workers");
        } else {
            cmd.args(["--job-shards", &shards.to_string()]).env(
                "RAYON_NUM_THREADS",
                self.bench.threads_per_worker.to_string(),
            );
        }
        let process = Process {
            child: cmd.spawn().context("cannot start ursa")?,
            http: format!("http://127.0.0.1:{port}"),
        };
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            if let Ok(r) = reqwest::get(format!("{}/readyz", process.http)).await
                && r.status().is_success()
            {
                return Ok(process);
            }
            if Instant::now() > deadline {
                bail!("{command} was not ready within 60 s");
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }
}

fn psql(url: &str, sql: &str) -> anyhow::Result<String> {
    let out = std::process::Command::new("psql")
        .arg(url)
        .args(["-qAt", "-c", sql])
        .output()
        .context("psql is needed to create the benchmark's database")?;
    if !out.status.success() {
        bail!("psql: {}", String::from_utf8_lossy(&out.stderr).trim());
    }
    Ok(String::from_utf8_lossy(&out.stdout).trim().to_string())
}

/// An upload of multi-view pictures with COIL-like metadata (a `label`, a `scene` and a
/// `view` each): 12 categories, one object each, 3 scenes of 8 views; colour and shape by
/// category, brightness and size by view. Also the multi-process test's.
pub fn multi_view_form() -> (reqwest::multipart::Form, usize) {
    let mut form = reqwest::multipart::Form::new();
    let mut meta = Vec::new();
    for c in 0..12u32 {
        for s in 0..3u32 {
            for v in 0..8u32 {
                let (r, g, b) = ((c * 53) % 256, (c * 97 + 60) % 256, (c * 31 + 120) % 256);
                let radius = 8.0 + v as f32 + s as f32;
                let img = image::RgbImage::from_fn(64, 64, |x, y| {
                    let (dx, dy) = (x as f32 - 32.0, y as f32 - 32.0);
                    let inside = if c % 2 == 0 {
                        dx * dx + dy * dy < radius * radius
                    } else {
                        dx.abs().max(dy.abs()) < radius
                    };
                    if inside {
                        let k = 1.0 - v as f32 / 12.0;
                        image::Rgb([
                            (r as f32 * k) as u8,
                            (g as f32 * k) as u8,
                            (b as f32 * k) as u8,
                        ])
                    } else {
                        image::Rgb([20 + s as u8 * 10, 20, 30])
                    }
                });
                let mut bytes = std::io::Cursor::new(Vec::new());
                img.write_to(&mut bytes, image::ImageFormat::Png)
                    .expect("a PNG encodes in memory");
                form = form.part(
                    "image",
                    reqwest::multipart::Part::bytes(bytes.into_inner())
                        .file_name(format!("c{c}-s{s}-v{v}.png")),
                );
                meta.push(json!({
                    "label": format!("c{c}"),
                    "scene": format!("c{c}-s{s}"),
                    "view": {"theta_deg": v as f64 * 10.0, "phi_deg": 20.0},
                }));
            }
        }
    }
    let n = meta.len();
    (form.text("metadata", Value::Array(meta).to_string()), n)
}

/// Waits for job `id` to end; its record.
async fn finished(http: &str, id: &str) -> anyhow::Result<Value> {
    loop {
        let job = answer(reqwest::Client::new().get(format!("{http}/v1/jobs/{id}"))).await?;
        match job["status"].as_str() {
            Some("finished") => return Ok(job),
            Some("failed") | Some("cancelled") => bail!("job {id} ended: {job}"),
            _ => tokio::time::sleep(Duration::from_millis(20)).await,
        }
    }
}

/// Waits until no job is queued or running (the children of a sharded job end a moment
/// after their parent).
async fn all_ended(http: &str) -> anyhow::Result<()> {
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let jobs =
            answer(reqwest::Client::new().get(format!("{http}/v1/jobs?page_size=200"))).await?;
        let busy = jobs["jobs"]
            .as_array()
            .into_iter()
            .flatten()
            .any(|j| matches!(j["status"].as_str(), Some("queued") | Some("running")));
        if !busy {
            return Ok(());
        }
        if Instant::now() > deadline {
            bail!("jobs still running a minute after the parent finished");
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

struct Run {
    workers: usize,
    seconds: f64,
    pieces_by: usize,
    scores: Value,
}

/// Job claims (claim, then finish) and piece claims per second, from `claimers` stores
/// with their own pools.
async fn claims_per_second(
    database_url: &str,
    dir: &std::path::Path,
    jobs: usize,
    claimers: usize,
) -> anyhow::Result<(f64, f64)> {
    let location =
        crate::store::Location::parse(Some(database_url), dir).map_err(|e| anyhow::anyhow!(e))?;
    let mut stores = Vec::new();
    for _ in 0..claimers.max(1) {
        stores.push(crate::store::open(&location).await?);
    }
    for i in 0..jobs {
        let job = Job::queued(
            format!("claims-{i}"),
            JobKind::Trajectory,
            json!({}),
            None,
            None,
        );
        stores[0].insert_job(&job).await?;
    }
    let now = || {
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_millis() as i64)
    };
    let started = Instant::now();
    let mut tasks = Vec::new();
    for (k, store) in stores.iter().enumerate() {
        let store = store.clone();
        tasks.push(tokio::spawn(async move {
            let owner = format!("claimer-{k}");
            let mut n = 0usize;
            while let Some(job) = store.claim_job(&owner, now(), now() + 600_000, 3).await? {
                store
                    .finish_job(&job.id, &owner, RunStatus::Finished, Some(&json!({})), None)
                    .await?;
                n += 1;
            }
            Ok::<usize, anyhow::Error>(n)
        }));
    }
    let mut claimed = 0;
    for t in tasks {
        claimed += t.await??;
    }
    let job_rate = claimed as f64 / started.elapsed().as_secs_f64();
    if claimed != jobs {
        bail!("{claimed} claims for {jobs} jobs");
    }

    // Pieces: each claimer holds a running job and claims its share of the keys of the
    // first claimer's job (the pieces of one sharded job).
    let mut holders = Vec::new();
    for (k, store) in stores.iter().enumerate() {
        let id = format!("claims-holder-{k}");
        store
            .insert_job(&Job::queued(id, JobKind::Trajectory, json!({}), None, None))
            .await?;
        let owner = format!("holder-{k}");
        let held = store
            .claim_job(&owner, now(), now() + 600_000, 3)
            .await?
            .context("a queued job to hold")?;
        holders.push((store.clone(), held.id, owner));
    }
    let parent = holders[0].1.clone();
    let per = jobs.div_ceil(holders.len());
    let started = Instant::now();
    let mut tasks = Vec::new();
    for (k, (store, job, owner)) in holders.into_iter().enumerate() {
        let parent = parent.clone();
        tasks.push(tokio::spawn(async move {
            let mut n = 0usize;
            for i in k * per..(k + 1) * per {
                if store
                    .claim_piece(&parent, &format!("p/{i}"), &job, &owner, now())
                    .await?
                {
                    n += 1;
                }
            }
            Ok::<usize, anyhow::Error>(n)
        }));
    }
    let mut pieces = 0;
    for t in tasks {
        pieces += t.await??;
    }
    let piece_rate = pieces as f64 / started.elapsed().as_secs_f64();
    for s in stores {
        s.close().await;
    }
    Ok((job_rate, piece_rate))
}

pub async fn run_scale_out(b: &ScaleOutBench) -> anyhow::Result<()> {
    if b.workers.is_empty() || b.workers.contains(&0) {
        bail!("--workers: worker counts of at least 1");
    }
    if !b.models_dir.join("efficientnet-lite0").is_dir() {
        bail!(
            "{} has no efficientnet-lite0 (make models)",
            b.models_dir.display()
        );
    }
    let work = tempfile::tempdir()?;
    let name = format!("ursa_bench_scale_out_{}", std::process::id());
    psql(
        &b.postgres,
        &format!("DROP DATABASE IF EXISTS {name} WITH (FORCE)"),
    )?;
    psql(&b.postgres, &format!("CREATE DATABASE {name}"))?;
    let database_url = match b.postgres.rsplit_once('/') {
        Some((server, _)) => format!("{server}/{name}"),
        None => bail!("--postgres: a URL ending in /DATABASE"),
    };
    let blobs = work.path().join("blobs");
    std::fs::create_dir_all(&blobs)?;
    let setup = Setup {
        bench: b,
        database_url: database_url.clone(),
        blob_url: format!("file://{}", blobs.display()),
        dir: work.path().to_path_buf(),
        onnxruntime: b.onnxruntime_lib.clone().or_else(|| {
            crate::features::onnx::find_library(std::path::Path::new("var/onnxruntime"))
        }),
    };
    let outcome = measure(&setup, b).await;
    let _ = psql(
        &b.postgres,
        &format!("DROP DATABASE IF EXISTS {name} WITH (FORCE)"),
    );
    outcome
}

async fn measure(setup: &Setup<'_>, b: &ScaleOutBench) -> anyhow::Result<()> {
    let api = setup.spawn("serve", 1).await?;
    let http = reqwest::Client::new();
    let (form, n_pictures) = multi_view_form();
    let set = answer(
        http.post(format!("{}/v1/image-sets", api.http))
            .multipart(form),
    )
    .await?;
    let set_id = set["id"].as_str().context("image set id")?.to_string();
    // The features once, before any timed run: every run then reads them from the cache.
    {
        let worker = setup.spawn("worker", 1).await?;
        let job = answer(http.post(format!("{}/v1/jobs", api.http)).json(&json!({
            "kind": "features",
            "params": {"image_set_id": set_id, "model": "efficientnet-lite0"}
        })))
        .await?;
        finished(&api.http, job["id"].as_str().context("job id")?).await?;
        drop(worker);
    }
    eprintln!(
        "set-up: {n_pictures} pictures (12 categories x 3 scenes x 8 views) uploaded, \
         their features cached"
    );

    let mut runs: Vec<Run> = Vec::new();
    for &n in &b.workers {
        let mut workers = Vec::new();
        for _ in 0..n {
            workers.push(setup.spawn("worker", n).await?);
        }
        let started = Instant::now();
        let job = answer(http.post(format!("{}/v1/jobs", api.http)).json(&json!({
            "kind": "view-scores",
            "params": {"image_set_id": set_id, "problems": b.problems, "seed": 7}
        })))
        .await?;
        let id = job["id"].as_str().context("job id")?.to_string();
        let done = finished(&api.http, &id).await?;
        let seconds = started.elapsed().as_secs_f64();
        all_ended(&api.http).await?;
        let by = psql(
            &setup.database_url,
            &format!(
                "SELECT count(DISTINCT split_part(owner, '/', 1)) FROM job_pieces \
                 WHERE job_id = '{id}'"
            ),
        )?;
        drop(workers);
        let scores = done["result"]["pictures"].clone();
        if !scores.is_array() {
            bail!("the job's result has no scores: {done}");
        }
        eprintln!(
            "{n} worker(s): {seconds:.1} s, {:.0} problems/s",
            b.problems as f64 / seconds
        );
        runs.push(Run {
            workers: n,
            seconds,
            pieces_by: by.parse().unwrap_or(0),
            scores,
        });
    }
    drop(api);

    let (job_rate, piece_rate) =
        claims_per_second(&setup.database_url, &setup.dir, b.claims, b.claimers).await?;

    let base = runs[0].seconds * runs[0].workers as f64;
    let pieces = b.problems.div_ceil(100_000);
    println!(
        "\nSharded view-score job: {} problems in {pieces} pieces over {n_pictures} pictures, \
         {} thread(s) per worker, {} cores here",
        b.problems,
        b.threads_per_worker,
        std::thread::available_parallelism().map_or(1, |n| n.get())
    );
    let mut table = comfy_table::Table::new();
    table.set_header([
        "workers",
        "wall (s)",
        "problems/s",
        "speed-up",
        "pieces computed by",
        "scores = first run",
    ]);
    for r in &runs {
        table.add_row([
            r.workers.to_string(),
            format!("{:.1}", r.seconds),
            format!("{:.0}", b.problems as f64 / r.seconds),
            format!("{:.2}", runs[0].seconds / r.seconds),
            format!("{} process(es)", r.pieces_by),
            if r.scores == runs[0].scores {
                "identical"
            } else {
                "DIFFERENT"
            }
            .into(),
        ]);
    }
    println!("{table}");
    println!(
        "Coordination (PostgreSQL, {} claimers with their own pools): {job_rate:.0} job \
         claims/s (claim + finish), {piece_rate:.0} piece claims/s",
        b.claimers
    );
    // A piece costs one piece claim, one checkpoint and one progress write: about three
    // round trips, so the database's piece claims bound the pieces the cluster finishes.
    let piece_seconds = base / pieces as f64;
    println!(
        "Projection: one piece takes {piece_seconds:.2} s on one worker of {} thread(s); N such \
         workers finish N / {piece_seconds:.2} pieces/s, so the database's {piece_rate:.0} \
         piece claims/s (a third of it, counting the checkpoint and progress writes of each \
         piece) stay ahead up to about {:.0} workers.",
        b.threads_per_worker,
        piece_rate / 3.0 * piece_seconds
    );
    if runs.iter().any(|r| r.scores != runs[0].scores) {
        bail!("the scores depend on the number of workers");
    }
    Ok(())
}
