//! `ursa bench pages`: the dashboard's budgets (issue 19), measured on a server of this
//! binary over real data: the tool pictures of condition 1 sorted into 7 bins and
//! clustered, and the 7,200 pictures of COIL-100 as one set. For each page it prints the
//! bytes of a first load (the HTML and the assets it links: stylesheet, script, icon; the
//! thumbnails apart) and the time to the last byte of the HTML over loopback (median and
//! p95 of `--repeat` warm requests: an upper bound of the server's time), against the
//! budgets: 300 KB per first load, 50 ms for the pages over the 28-object session, 200 ms
//! for the first page of the 7,200-picture set.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, bail};
use comfy_table::Table;
use serde_json::{Value, json};

#[derive(Debug, Clone, clap::Args)]
pub struct PagesBench {
    /// The shared folder (datasets/tools/conditions1 and datasets/coil-100/Images).
    #[arg(long, default_value = "../shared")]
    pub shared: PathBuf,
    /// The model registry (the sorting and the clustering need features).
    #[arg(long, default_value = "var/models")]
    pub models_dir: PathBuf,
    /// Where `make models` put ONNX Runtime's library.
    #[arg(long, default_value = "var/onnxruntime")]
    pub onnxruntime_dir: PathBuf,
    /// Timed requests per page (after one warm-up).
    #[arg(long, default_value_t = 30)]
    pub repeat: usize,
}

/// First-load budget of every page (HTML + stylesheet + script + icon).
const BYTES_BUDGET: usize = 300 * 1024;
/// Time budgets (ms): pages over the 28-object session, the 7,200-picture set's first page.
const SESSION_MS: f64 = 50.0;
const LARGE_SET_MS: f64 = 200.0;
/// Pictures per upload request of the large set.
const UPLOAD_CHUNK: usize = 600;

/// The JSON of a successful answer; a failed one is an error with its status and body.
pub(crate) async fn answer(r: reqwest::RequestBuilder) -> anyhow::Result<Value> {
    let r = r.send().await?;
    let status = r.status();
    let body: Value = r.json().await.unwrap_or(Value::Null);
    if !status.is_success() {
        bail!("{status}: {body}");
    }
    Ok(body)
}

/// One page's figures.
struct Measured {
    page: String,
    html: usize,
    assets: usize,
    pictures: usize,
    median_ms: f64,
    p95_ms: f64,
    budget_ms: Option<f64>,
}

/// The URLs a page links as `href="..."` or `src="..."` on this site.
fn linked(html: &str, attribute: &str) -> Vec<String> {
    let key = format!("{attribute}=\"");
    html.match_indices(&key)
        .filter_map(|(i, _)| {
            let rest = &html[i + key.len()..];
            rest.find('"').map(|end| rest[..end].replace("&amp;", "&"))
        })
        .filter(|u| u.starts_with('/') && !u.starts_with("//"))
        .collect()
}

async fn measure(
    http: &reqwest::Client,
    base: &str,
    page: &str,
    repeat: usize,
    budget_ms: Option<f64>,
) -> anyhow::Result<Measured> {
    let get = |url: String| async move {
        let r = http.get(url).send().await?;
        if !r.status().is_success() {
            bail!("{}: {}", r.url().clone(), r.status());
        }
        Ok::<_, anyhow::Error>(r.bytes().await?)
    };
    let html = String::from_utf8(get(format!("{base}{page}")).await?.to_vec())?;
    // Assets: the stylesheet, script and icon in the head; pictures: every `src` of an img.
    let mut assets = 0;
    for url in linked(&html, "href")
        .iter()
        .filter(|u| u.starts_with("/assets/"))
    {
        assets += get(format!("{base}{url}")).await?.len();
    }
    for url in linked(&html, "src")
        .iter()
        .filter(|u| u.starts_with("/assets/"))
    {
        assets += get(format!("{base}{url}")).await?.len();
    }
    let mut pictures = 0;
    for url in linked(&html, "src")
        .iter()
        .filter(|u| u.starts_with("/v1/"))
    {
        pictures += get(format!("{base}{url}")).await?.len();
    }
    let mut times = Vec::with_capacity(repeat);
    for _ in 0..repeat.max(1) {
        let t = Instant::now();
        get(format!("{base}{page}")).await?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    let at = |q: f64| times[((times.len() - 1) as f64 * q).round() as usize];
    Ok(Measured {
        page: page.to_string(),
        html: html.len(),
        assets,
        pictures,
        median_ms: at(0.5),
        p95_ms: at(0.95),
        budget_ms,
    })
}

pub async fn run_pages(b: &PagesBench) -> anyhow::Result<()> {
    let tools_dir = b.shared.join("datasets/tools/conditions1");
    let coil_dir = b.shared.join("datasets/coil-100/Images");
    for d in [&tools_dir, &coil_dir] {
        if !d.is_dir() {
            bail!("{} is missing (--shared)", d.display());
        }
    }
    let dir = tempfile::tempdir()?;
    let mut config = crate::server::ServeConfig::defaults();
    config.http_addr = "127.0.0.1:0".parse()?;
    config.grpc_addr = "127.0.0.1:0".parse()?;
    config.data_dir = dir.path().to_path_buf();
    config.models_dir = Some(b.models_dir.clone());
    config.onnxruntime_lib = crate::features::onnx::find_library(&b.onnxruntime_dir);
    let server = crate::server::Server::bind(&config).await?;
    let base = format!("http://{}", server.http.local_addr()?);
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let handle = tokio::spawn(server.run(async move {
        let _ = stop_rx.await;
    }));
    let http = reqwest::Client::new();

    // The tool pictures, labelled as the CLI's `--label-from-dir --object-from-name 1`.
    let files = crate::cli::resources::pictures(&tools_dir)?;
    let form = crate::cli::resources::upload_form(&tools_dir, &files, true, Some(1), None)?;
    let tools = answer(http.post(format!("{base}/v1/image-sets")).multipart(form)).await?;
    let tools = tools["id"].as_str().context("set id")?.to_string();
    let session = answer(
        http.post(format!("{base}/v1/sorting-sessions"))
            .json(&json!({"image_set_id": tools, "bins": 7, "seed": 1})),
    )
    .await?;
    let clustering = answer(http.post(format!("{base}/v1/clusterings")).json(&json!({
        "image_set_id": tools, "algorithm": "agglomerative", "k": 7,
        "features": {"model": "efficientnet-lite0"}
    })))
    .await?;
    // COIL-100: 7,200 pictures in one set, uploaded in chunks.
    let coil = crate::cli::resources::pictures(&coil_dir)?;
    let started = Instant::now();
    let mut large = String::new();
    for chunk in coil.chunks(UPLOAD_CHUNK) {
        let url = if large.is_empty() {
            format!("{base}/v1/image-sets")
        } else {
            format!("{base}/v1/image-sets/{large}/images")
        };
        let set = answer(http.post(url).multipart(crate::cli::resources::upload_form(
            &coil_dir, chunk, false, None, None,
        )?))
        .await?;
        large = set["id"].as_str().context("set id")?.to_string();
    }
    eprintln!(
        "set-up: {} tool pictures sorted and clustered, {} COIL-100 pictures uploaded in {:.1} s",
        files.len(),
        coil.len(),
        started.elapsed().as_secs_f64()
    );

    let session_id = session["id"].as_str().context("session id")?;
    let clustering_id = clustering["id"].as_str().context("clustering id")?;
    let pages: Vec<(String, Option<f64>)> = vec![
        ("/".into(), None),
        ("/image-sets".into(), None),
        (format!("/image-sets/{tools}"), Some(SESSION_MS)),
        (format!("/sorting-sessions/{session_id}"), Some(SESSION_MS)),
        (format!("/clusterings/{clustering_id}"), Some(SESSION_MS)),
        ("/jobs".into(), None),
        ("/models".into(), None),
        ("/view-scorers".into(), None),
        (format!("/image-sets/{large}"), Some(LARGE_SET_MS)),
    ];
    let mut table = Table::new();
    table.load_preset(comfy_table::presets::UTF8_BORDERS_ONLY);
    table.set_header(vec![
        "page",
        "HTML KB",
        "assets KB",
        "first load KB",
        "pictures KB",
        "median ms",
        "p95 ms",
        "budget",
        "within",
    ]);
    let mut all_within = true;
    for (page, budget_ms) in pages {
        let m = measure(&http, &base, &page, b.repeat, budget_ms).await?;
        let total = m.html + m.assets;
        let within = total <= BYTES_BUDGET && m.budget_ms.is_none_or(|ms| m.median_ms <= ms);
        all_within &= within;
        let short = if m.page.len() > 32 {
            format!("{}…", &m.page[..32])
        } else {
            m.page.clone()
        };
        table.add_row(vec![
            short,
            format!("{:.1}", m.html as f64 / 1024.0),
            format!("{:.1}", m.assets as f64 / 1024.0),
            format!("{:.1}", total as f64 / 1024.0),
            format!("{:.1}", m.pictures as f64 / 1024.0),
            format!("{:.1}", m.median_ms),
            format!("{:.1}", m.p95_ms),
            match m.budget_ms {
                Some(ms) => format!("300 KB, {ms:.0} ms"),
                None => "300 KB".into(),
            },
            if within { "yes" } else { "NO" }.into(),
        ]);
    }
    println!("{table}");
    println!(
        "{}",
        if all_within {
            "every page within its budgets"
        } else {
            "some page is over its budget"
        }
    );
    let _ = stop_tx.send(());
    handle.await??;
    Ok(())
}
