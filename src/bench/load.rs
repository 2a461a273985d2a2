//! `ursa bench load`: a server of this binary on loopback, driven by well-behaved clients
//! (uploads, clusterings, reads) and SSE watchers, first alone ("calm"), then beside a
//! hostile mix (requests over the budgets, slow-header and slow-body clients, idle
//! connections, idle Drive sessions). It prints per phase the well-behaved clients' errors
//! and latency percentiles, the ratio of the two phases' p99, the process' peak memory, and
//! whether every record created was readable afterwards.
//!
//! Everything targets 127.0.0.1 (the server is started here, on free ports) and every loop
//! is bounded by the phase's duration.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use comfy_table::Table;
use rand::{Rng, SeedableRng};
use serde_json::{Value, json};
use tokio::io::AsyncWriteExt;
use tokio::sync::Mutex;

#[derive(Debug, Clone, clap::Args)]
pub struct LoadBench {
    /// Seconds of each phase (calm, then hostile).
    #[arg(long, default_value_t = 60)]
    pub seconds: u64,
    /// Well-behaved clients.
    #[arg(long, default_value_t = 32)]
    pub clients: usize,
    /// SSE watchers, each streaming job histories to their end, again and again.
    #[arg(long, default_value_t = 200)]
    pub watchers: usize,
    /// The server's `--max-request-memory` (bytes).
    #[arg(long, default_value_t = 2_000_000_000)]
    pub max_request_memory: u64,
    /// Parts of the hostile mix to run (to see what each costs): over-budget (requests
    /// over the budgets), slow (slow headers and bodies), idle (idle connections), drive
    /// (idle Drive sessions), or none (the second phase as calm as the first: what the
    /// database grown by the first phase costs alone).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "over-budget,slow,idle,drive"
    )]
    pub hostile: Vec<HostilePart>,
}

/// A part of the hostile mix.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum HostilePart {
    None,
    OverBudget,
    Slow,
    Idle,
    Drive,
}

/// Latencies of one kind of request, and its errors.
#[derive(Default)]
struct Series {
    ms: Vec<f64>,
    errors: usize,
}

impl Series {
    fn percentile(&self, p: f64) -> f64 {
        if self.ms.is_empty() {
            return f64::NAN;
        }
        let mut v = self.ms.clone();
        v.sort_by(f64::total_cmp);
        v[((v.len() - 1) as f64 * p).round() as usize]
    }
}

#[derive(Default)]
struct Tally {
    reads: Series,
    writes: Series,
    sse_streams: usize,
    sse_errors: usize,
    hostile_requests: usize,
    hostile_refused: usize,
    datasets: Vec<String>,
    runs: Vec<String>,
}

/// Peak resident memory of this process so far, bytes (`VmHWM`).
fn peak_rss() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let kb: u64 = status
        .lines()
        .find(|l| l.starts_with("VmHWM:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()?;
    Some(kb * 1024)
}

fn small_csv(rng: &mut impl Rng) -> String {
    let mut csv = String::from("a,b,c,d\n");
    for i in 0..200 {
        let c = (i % 3) as f64 * 5.0;
        csv.push_str(&format!(
            "{},{},{},{}\n",
            c + rng.random::<f64>(),
            c + rng.random::<f64>(),
            rng.random::<f64>(),
            rng.random::<f64>()
        ));
    }
    csv
}

async fn timed(series: &mut Series, request: reqwest::RequestBuilder, ok: u16) -> Option<Value> {
    let t = Instant::now();
    let answer = request.send().await;
    let out = match answer {
        Ok(r) if r.status().as_u16() == ok => r.json::<Value>().await.ok(),
        _ => None,
    };
    series.ms.push(t.elapsed().as_secs_f64() * 1e3);
    if out.is_none() {
        series.errors += 1;
    }
    out
}

/// One well-behaved client: reads of what exists, uploads, small clusterings.
async fn client(base: String, seed: u64, until: Instant, tally: Arc<Mutex<Tally>>) {
    let http = reqwest::Client::new();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let (mut reads, mut writes) = (Series::default(), Series::default());
    let (mut datasets, mut runs) = (Vec::new(), Vec::new());
    let known = { tally.lock().await.datasets.clone() };
    while Instant::now() < until {
        let roll: f64 = rng.random();
        let pool: &Vec<String> = if datasets.is_empty() {
            &known
        } else {
            &datasets
        };
        if roll < 0.5 && !pool.is_empty() {
            let id = &pool[rng.random_range(0..pool.len())];
            let url = match rng.random_range(0..3) {
                0 => format!("{base}/v1/datasets/{id}"),
                1 => format!("{base}/v1/clusterings?dataset_id={id}&page_size=10"),
                _ => format!("{base}/v1/datasets?page_size=20"),
            };
            timed(&mut reads, http.get(url), 200).await;
        } else if roll < 0.75 {
            let body = small_csv(&mut rng);
            let request = http
                .post(format!("{base}/v1/datasets?name=load"))
                .header("content-type", "text/csv")
                .body(body);
            if let Some(d) = timed(&mut writes, request, 201).await
                && let Some(id) = d["id"].as_str()
            {
                datasets.push(id.to_string());
            }
        } else if !pool.is_empty() {
            let id = pool[rng.random_range(0..pool.len())].clone();
            let body = json!({"dataset_id": id, "algorithm": "kmeans", "k": 3, "params": {"n_init": 1, "seed": 1}});
            let request = http.post(format!("{base}/v1/clusterings")).json(&body);
            if let Some(r) = timed(&mut writes, request, 201).await
                && let Some(id) = r["id"].as_str()
            {
                runs.push(id.to_string());
            }
        }
    }
    let mut t = tally.lock().await;
    t.reads.ms.extend(reads.ms);
    t.reads.errors += reads.errors;
    t.writes.ms.extend(writes.ms);
    t.writes.errors += writes.errors;
    t.datasets.extend(datasets);
    t.runs.extend(runs);
}

/// One SSE watcher: streams a finished job's events to their end, again and again.
async fn watcher(
    base: String,
    jobs: Arc<Vec<String>>,
    seed: u64,
    until: Instant,
    tally: Arc<Mutex<Tally>>,
) {
    let http = reqwest::Client::new();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let (mut streams, mut errors) = (0, 0);
    while Instant::now() < until && !jobs.is_empty() {
        let id = &jobs[rng.random_range(0..jobs.len())];
        let left = until.saturating_duration_since(Instant::now());
        let read = tokio::time::timeout(left + Duration::from_secs(5), async {
            let r = http
                .get(format!("{base}/v1/jobs/{id}/events"))
                .send()
                .await?;
            r.text().await
        })
        .await;
        match read {
            Ok(Ok(text)) if text.contains("event: status") => streams += 1,
            _ => errors += 1,
        }
        tokio::time::sleep(Duration::from_millis(rng.random_range(50..250))).await;
    }
    let mut t = tally.lock().await;
    t.sse_streams += streams;
    t.sse_errors += errors;
}

/// The hostile mix, until `stop`: over-budget requests, slow and idle connections, idle
/// Drive sessions.
async fn hostile(
    base: String,
    grpc: String,
    huge: String,
    parts: Vec<HostilePart>,
    stop: Arc<AtomicBool>,
    tally: Arc<Mutex<Tally>>,
) {
    let addr = base.trim_start_matches("http://").to_string();
    let mut tasks = Vec::new();
    let runs = |part| if parts.contains(&part) { 1 } else { 0 };
    // Requests over the memory and time budgets, back to back.
    for i in 0..4 * runs(HostilePart::OverBudget) {
        let (base, huge, stop, tally) = (base.clone(), huge.clone(), stop.clone(), tally.clone());
        tasks.push(tokio::spawn(async move {
            let http = reqwest::Client::new();
            while !stop.load(Ordering::Relaxed) {
                let body = if i % 2 == 0 {
                    json!({"dataset_id": huge, "algorithm": "agglomerative", "k": 2})
                } else {
                    json!({"dataset_id": huge, "algorithm": "kmeans", "k": 50_000})
                };
                let r = http
                    .post(format!("{base}/v1/clusterings"))
                    .json(&body)
                    .send()
                    .await;
                let mut t = tally.lock().await;
                t.hostile_requests += 1;
                if r.is_ok_and(|r| matches!(r.status().as_u16(), 413 | 504)) {
                    t.hostile_refused += 1;
                }
            }
        }));
    }
    // Slow-header clients (a byte every 500 ms) and slow bodies, reconnecting when dropped.
    for i in 0..70 * runs(HostilePart::Slow) {
        let (addr, stop) = (addr.clone(), stop.clone());
        tasks.push(tokio::spawn(async move {
            while !stop.load(Ordering::Relaxed) {
                let Ok(mut conn) = tokio::net::TcpStream::connect(&addr).await else {
                    tokio::time::sleep(Duration::from_millis(200)).await;
                    continue;
                };
                let head: &[u8] = if i < 50 {
                    b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa"
                } else {
                    b"POST /v1/datasets HTTP/1.1\r\nHost: x\r\nContent-Type: text/csv\r\nContent-Length: 1000000\r\n\r\na,b\n"
                };
                let (first, rest) = if i < 50 { (&head[..0], head) } else { (head, &head[..0]) };
                if conn.write_all(first).await.is_err() {
                    continue;
                }
                let mut dribble = rest.iter().chain(std::iter::repeat(&b'1'));
                while !stop.load(Ordering::Relaxed) {
                    let byte = [*dribble.next().unwrap_or(&b'1')];
                    if conn.write_all(&byte).await.is_err() {
                        break;
                    }
                    tokio::time::sleep(Duration::from_millis(500)).await;
                }
            }
        }));
    }
    // Idle connections, reopened when the server closes them.
    for _ in 0..500 * runs(HostilePart::Idle) {
        let (addr, stop) = (addr.clone(), stop.clone());
        tasks.push(tokio::spawn(async move {
            while !stop.load(Ordering::Relaxed) {
                match tokio::net::TcpStream::connect(&addr).await {
                    Ok(conn) => {
                        let mut buf = [0u8; 64];
                        let _ = tokio::time::timeout(Duration::from_secs(5), conn.readable()).await;
                        let _ = conn.try_read(&mut buf);
                    }
                    Err(_) => tokio::time::sleep(Duration::from_millis(200)).await,
                }
            }
        }));
    }
    // Idle Drive sessions: settings, then silence.
    for _ in 0..32 * runs(HostilePart::Drive) {
        let (grpc, stop) = (grpc.clone(), stop.clone());
        tasks.push(tokio::spawn(async move {
            use crate::grpc::pb::trajectory_service_client::TrajectoryServiceClient;
            use crate::grpc::pb::{CellMessage, cell_message};
            while !stop.load(Ordering::Relaxed) {
                let Ok(mut client) = TrajectoryServiceClient::connect(grpc.clone()).await else {
                    tokio::time::sleep(Duration::from_millis(500)).await;
                    continue;
                };
                let (tx, rx) = tokio::sync::mpsc::channel(1);
                let _ = tx
                    .send(CellMessage {
                        message: Some(cell_message::Message::Start(Default::default())),
                    })
                    .await;
                if let Ok(r) = client
                    .drive(tokio_stream::wrappers::ReceiverStream::new(rx))
                    .await
                {
                    let mut s = r.into_inner();
                    while let Ok(Some(_)) = s.message().await {}
                }
                drop(tx);
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
        }));
    }
    while !stop.load(Ordering::Relaxed) {
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    for t in tasks {
        t.abort();
    }
}

async fn phase(
    name: &str,
    b: &LoadBench,
    base: &str,
    jobs: Arc<Vec<String>>,
    seed_datasets: &[String],
    hostile_mix: Option<(String, String)>,
) -> Tally {
    let tally = Arc::new(Mutex::new(Tally {
        datasets: seed_datasets.to_vec(),
        ..Default::default()
    }));
    let until = Instant::now() + Duration::from_secs(b.seconds);
    let stop = Arc::new(AtomicBool::new(false));
    let hostile_task = hostile_mix.map(|(grpc, huge)| {
        tokio::spawn(hostile(
            base.to_string(),
            grpc,
            huge,
            b.hostile.clone(),
            stop.clone(),
            tally.clone(),
        ))
    });
    let mut tasks = Vec::new();
    for i in 0..b.clients {
        tasks.push(tokio::spawn(client(
            base.to_string(),
            i as u64,
            until,
            tally.clone(),
        )));
    }
    for i in 0..b.watchers {
        tasks.push(tokio::spawn(watcher(
            base.to_string(),
            jobs.clone(),
            1000 + i as u64,
            until,
            tally.clone(),
        )));
    }
    for t in tasks {
        let _ = t.await;
    }
    stop.store(true, Ordering::Relaxed);
    if let Some(h) = hostile_task {
        let _ = h.await;
    }
    eprintln!("{name} phase done");
    // Aborted hostile tasks may still hold the tally for a moment: take its contents.
    let mut t = std::mem::take(&mut *tally.lock().await);
    t.datasets
        .drain(..seed_datasets.len().min(t.datasets.len()));
    t
}

/// Runs the benchmark and prints its table.
pub async fn run_load(b: &LoadBench) -> anyhow::Result<()> {
    let dir = tempfile::tempdir()?;
    let mut config = crate::server::ServeConfig::defaults();
    config.http_addr = "127.0.0.1:0".parse()?;
    config.grpc_addr = "127.0.0.1:0".parse()?;
    config.data_dir = dir.path().to_path_buf();
    config.max_request_memory = Some(b.max_request_memory);
    config.models_dir = Some(dir.path().join("models"));
    let server = crate::server::Server::bind(&config).await?;
    let base = format!("http://{}", server.http.local_addr()?);
    let grpc = format!("http://{}", server.grpc.local_addr()?);
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let handle = tokio::spawn(server.run(async move {
        let _ = stop_rx.await;
    }));
    let http = reqwest::Client::new();

    // Set-up: datasets to read and cluster, finished jobs to watch, one huge dataset.
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let mut seed_datasets = Vec::new();
    for _ in 0..8 {
        let d: Value = http
            .post(format!("{base}/v1/datasets?name=seed"))
            .header("content-type", "text/csv")
            .body(small_csv(&mut rng))
            .send()
            .await?
            .json()
            .await?;
        seed_datasets.push(d["id"].as_str().context("dataset id")?.to_string());
    }
    let mut jobs = Vec::new();
    for id in &seed_datasets {
        let j: Value = http
            .post(format!("{base}/v1/jobs"))
            .json(&json!({"kind": "clustering", "params": {"dataset_id": id, "algorithm": "kmeans", "k": 3}}))
            .send()
            .await?
            .json()
            .await?;
        jobs.push(j["id"].as_str().context("job id")?.to_string());
    }
    for id in &jobs {
        // Wait for the end of each (its event stream ends with it).
        http.get(format!("{base}/v1/jobs/{id}/events"))
            .send()
            .await?
            .text()
            .await?;
    }
    let mut huge = String::from("x,y\n");
    for i in 0..100_000 {
        huge.push_str(&format!("{},{}\n", (i * 7919) % 1000, i % 17));
    }
    let huge: Value = http
        .post(format!("{base}/v1/datasets?name=huge"))
        .header("content-type", "text/csv")
        .body(huge)
        .send()
        .await?
        .json()
        .await?;
    let huge = huge["id"].as_str().context("huge id")?.to_string();
    let jobs = Arc::new(jobs);

    let calm = phase("calm", b, &base, jobs.clone(), &seed_datasets, None).await;
    let rss_calm = peak_rss();
    let hostile_t = phase(
        "hostile",
        b,
        &base,
        jobs.clone(),
        &seed_datasets,
        Some((grpc, huge)),
    )
    .await;
    let rss = peak_rss();

    // Every record the clients created is readable.
    let mut unreadable = 0;
    let mut checked = 0;
    for t in [&calm, &hostile_t] {
        for id in &t.datasets {
            checked += 1;
            if !http
                .get(format!("{base}/v1/datasets/{id}"))
                .send()
                .await
                .is_ok_and(|r| r.status().is_success())
            {
                unreadable += 1;
            }
        }
        for id in &t.runs {
            checked += 1;
            if !http
                .get(format!("{base}/v1/clusterings/{id}"))
                .send()
                .await
                .is_ok_and(|r| r.status().is_success())
            {
                unreadable += 1;
            }
        }
    }
    let alive = http
        .get(format!("{base}/healthz"))
        .send()
        .await
        .is_ok_and(|r| r.status().is_success());
    let _ = stop_tx.send(());
    let _ = tokio::time::timeout(Duration::from_secs(30), handle).await;

    let mut table = Table::new();
    table.set_header(vec![
        "phase",
        "reads",
        "read p50 ms",
        "read p99 ms",
        "writes",
        "write p50 ms",
        "write p99 ms",
        "errors",
        "SSE streams (errors)",
        "hostile requests (refused)",
    ]);
    for (name, t) in [("calm", &calm), ("hostile", &hostile_t)] {
        table.add_row(vec![
            name.to_string(),
            t.reads.ms.len().to_string(),
            format!("{:.1}", t.reads.percentile(0.5)),
            format!("{:.1}", t.reads.percentile(0.99)),
            t.writes.ms.len().to_string(),
            format!("{:.1}", t.writes.percentile(0.5)),
            format!("{:.1}", t.writes.percentile(0.99)),
            (t.reads.errors + t.writes.errors).to_string(),
            format!("{} ({})", t.sse_streams, t.sse_errors),
            format!("{} ({})", t.hostile_requests, t.hostile_refused),
        ]);
    }
    println!("{table}");
    println!(
        "p99 hostile / calm: reads {:.2}x, writes {:.2}x",
        hostile_t.reads.percentile(0.99) / calm.reads.percentile(0.99),
        hostile_t.writes.percentile(0.99) / calm.writes.percentile(0.99)
    );
    let gb = |b: Option<u64>| b.map_or("?".into(), |b| format!("{:.2} GB", b as f64 / 1e9));
    println!(
        "peak memory of the process (server and clients): {} after the calm phase, {} at the end; request budget {:.2} GB",
        gb(rss_calm),
        gb(rss),
        b.max_request_memory as f64 / 1e9
    );
    println!(
        "process alive: {alive}; records created and read back: {} of {checked}",
        checked - unreadable
    );
    Ok(())
}
