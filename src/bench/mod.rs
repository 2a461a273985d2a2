//! Benchmarks that run ursa and the reference implementation on the same data in one run and
//! print the ratio. The reference is `benches/reference.py` (scikit-learn `KMeans`, SciPy
//! `ward`), fed the exact same matrix through a temporary file.

pub mod extraction;
pub mod load;
pub mod localization;
pub mod pages;
pub mod scale_out;
pub mod scorer_training;
pub mod trajectory;
pub mod view_scores;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{Context, bail};
use comfy_table::Table;
use ndarray::Array2;
use serde::Deserialize;

use crate::cluster::agglomerative::{Linkage, linkage_from_features};
use crate::cluster::kmeans::KMeansParams;
use crate::datagen::blobs;
use crate::metrics::adjusted_rand;

#[derive(Debug, Clone, clap::Args)]
pub struct ClusteringBench {
    /// `quick` (small, for a smoke run) or `full` (the sizes of the issue).
    #[arg(long, default_value = "full")]
    pub preset: String,
    /// Python interpreter with numpy, scipy and scikit-learn.
    #[arg(long, default_value = "python3")]
    pub python: String,
    /// K-means restarts on both sides.
    #[arg(long, default_value_t = 10)]
    pub n_init: usize,
    /// K-means runs per side with different seeds; times and inertias are their means, so
    /// that the quality comparison is not one lucky or unlucky seeding.
    #[arg(long, default_value_t = 3)]
    pub seeds: u64,
    /// Also cluster a real feature matrix: a raw little-endian f64 file of `rows x cols`,
    /// given as `PATH:ROWS:COLS:K`.
    #[arg(long)]
    pub features: Option<String>,
    /// Also cluster COIL-100's CNN features under this model (the real-data case),
    /// extracted through the core into the evaluation's store (`var/eval`, shared with
    /// `ursa eval images`, so a second run reads them from the cache).
    #[arg(long)]
    pub coil_100_model: Option<String>,
    /// Folder of the shared datasets (for `--coil-100-model`).
    #[arg(long, default_value = "../shared/datasets")]
    pub shared: PathBuf,
}

/// One matrix both sides cluster into `k` groups.
pub struct Case {
    pub name: String,
    pub data: Array2<f64>,
    pub k: usize,
}

#[derive(Debug, Deserialize)]
struct Reference {
    seconds: f64,
    inertia: Option<f64>,
    /// One inertia per start (`kmeans-from`).
    #[serde(default)]
    inertias: Vec<f64>,
    n_iter: Option<usize>,
    version: String,
}

fn cases(b: &ClusteringBench) -> anyhow::Result<Vec<Case>> {
    let sizes: &[(usize, usize, usize)] = match b.preset.as_str() {
        "quick" => &[(2_000, 64, 20)],
        "full" => &[(10_000, 256, 100), (7_200, 1_280, 100)],
        other => bail!("unknown preset '{other}', expected quick or full"),
    };
    let mut out: Vec<Case> = sizes
        .iter()
        .map(|&(n, d, k)| Case {
            name: format!("blobs {n}x{d}"),
            data: blobs(n, d, k, 6.0, 42).0,
            k,
        })
        .collect();
    if let Some(spec) = &b.features {
        let parts: Vec<&str> = spec.split(':').collect();
        let [path, rows, cols, k] = parts[..] else {
            bail!("--features must be PATH:ROWS:COLS:K")
        };
        let (rows, cols, k): (usize, usize, usize) = (rows.parse()?, cols.parse()?, k.parse()?);
        let bytes = std::fs::read(path).with_context(|| format!("cannot read {path}"))?;
        let values: Vec<f64> = bytes
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
            .collect();
        out.push(Case {
            name: format!("features {rows}x{cols}"),
            data: Array2::from_shape_vec((rows, cols), values)?,
            k,
        });
    }
    Ok(out)
}

fn write_matrix(x: &Array2<f64>, path: &Path) -> anyhow::Result<()> {
    let bytes: Vec<u8> = x.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(path, bytes)?;
    Ok(())
}

fn reference_script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/reference.py")
}

fn run_reference(
    b: &ClusteringBench,
    algo: &str,
    data: &Path,
    x: &Array2<f64>,
    k: usize,
    labels_out: &Path,
    extra: &[&std::ffi::OsStr],
) -> anyhow::Result<Reference> {
    let out = Command::new(&b.python)
        .arg(reference_script())
        .args([
            "--algo",
            algo,
            "--k",
            &k.to_string(),
            "--n-init",
            &b.n_init.to_string(),
        ])
        .args([
            "--rows",
            &x.nrows().to_string(),
            "--cols",
            &x.ncols().to_string(),
        ])
        .arg("--data")
        .arg(data)
        .arg("--labels-out")
        .arg(labels_out)
        .args(extra)
        .output()
        .with_context(|| format!("cannot run {}", b.python))?;
    if !out.status.success() {
        bail!("reference failed: {}", String::from_utf8_lossy(&out.stderr));
    }
    serde_json::from_slice(&out.stdout).context("reference printed no JSON")
}

fn read_labels(path: &Path) -> anyhow::Result<Vec<usize>> {
    Ok(std::fs::read_to_string(path)?
        .split_whitespace()
        .map(|s| s.parse())
        .collect::<Result<_, _>>()?)
}

/// Full K-means with `n_init` k-means++ restarts on both sides, `--seeds` runs each: times and
/// inertias are means over the runs, so seeding luck averages out.
fn kmeans_restarts_row(
    b: &ClusteringBench,
    case: &Case,
    data_path: &Path,
    labels_path: &Path,
) -> anyhow::Result<Vec<String>> {
    let seeds = b.seeds.max(1);
    let seeds_arg = seeds.to_string();
    let reference = run_reference(
        b,
        "kmeans",
        data_path,
        &case.data,
        case.k,
        labels_path,
        &["--seeds".as_ref(), seeds_arg.as_ref()],
    )?;
    let t = Instant::now();
    let runs = (0..seeds)
        .map(|seed| {
            KMeansParams {
                n_init: b.n_init,
                seed,
                ..KMeansParams::new(case.k)
            }
            .fit(case.data.view())
        })
        .collect::<Result<Vec<_>, _>>()?;
    let ours_s = t.elapsed().as_secs_f64() / seeds as f64;
    let ours_inertia = runs.iter().map(|r| r.inertia).sum::<f64>() / seeds as f64;
    let mut iters: Vec<usize> = runs.iter().map(|r| r.n_iter).collect();
    iters.sort_unstable();
    let ref_inertia = reference.inertia.unwrap_or(f64::NAN);
    Ok(vec![
        case.name.clone(),
        format!("kmeans k={} n_init={}", case.k, b.n_init),
        format!("{ours_s:.2}"),
        format!("{:.2}", reference.seconds),
        format!("{:.1}x", reference.seconds / ours_s),
        format!(
            "mean inertia {:+.3}% vs sklearn {}",
            100.0 * (ours_inertia - ref_inertia) / ref_inertia,
            reference.version
        ),
        format!(
            "{} / {}",
            iters[iters.len() / 2],
            reference.n_iter.map_or("-".into(), |n| n.to_string())
        ),
    ])
}

/// Lloyd alone from identical starts: ursa's k-means++ centres (seed 0) are handed to
/// scikit-learn as `init`, one fit per start. Equal algorithms must then reach equal
/// inertias, which shows the quality bar (0.1%) without the spread between seedings.
fn kmeans_same_starts_row(
    b: &ClusteringBench,
    case: &Case,
    dir: &Path,
    labels_path: &Path,
) -> anyhow::Result<Vec<String>> {
    let params = KMeansParams {
        n_init: b.n_init,
        ..KMeansParams::new(case.k)
    };
    let starts = params.initial_centers(case.data.view())?;
    let starts_path = dir.join("starts.f64");
    let flat: Vec<u8> = starts
        .iter()
        .flat_map(|c| c.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<_>>())
        .collect();
    std::fs::write(&starts_path, flat)?;
    let data_path = dir.join("x.f64");
    let reference = run_reference(
        b,
        "kmeans-from",
        &data_path,
        &case.data,
        case.k,
        labels_path,
        &["--starts".as_ref(), starts_path.as_os_str()],
    )?;
    let t = Instant::now();
    let ours = params.fit_from(case.data.view(), &starts)?;
    let ours_s = t.elapsed().as_secs_f64();
    if reference.inertias.len() != ours.len() {
        bail!(
            "reference returned {} inertias for {} starts",
            reference.inertias.len(),
            ours.len()
        );
    }
    let gaps: Vec<f64> = ours
        .iter()
        .zip(&reference.inertias)
        .map(|(o, &r)| (o.inertia - r) / r)
        .collect();
    let worst = gaps
        .iter()
        .copied()
        .fold(0.0f64, |a, g| if g.abs() > a.abs() { g } else { a });
    let identical = gaps.iter().filter(|g| g.abs() < 1e-9).count();
    let ours_best = ours.iter().map(|r| r.inertia).fold(f64::INFINITY, f64::min);
    let ref_best = reference
        .inertias
        .iter()
        .copied()
        .fold(f64::INFINITY, f64::min);
    let mut iters: Vec<usize> = ours.iter().map(|r| r.n_iter).collect();
    iters.sort_unstable();
    Ok(vec![
        case.name.clone(),
        format!("Lloyd from the same {} starts", ours.len()),
        format!("{ours_s:.2}"),
        format!("{:.2}", reference.seconds),
        format!("{:.1}x", reference.seconds / ours_s),
        format!(
            "best {:+.4}%, worst start {:+.4}%, {identical}/{} equal",
            100.0 * (ours_best - ref_best) / ref_best,
            100.0 * worst,
            ours.len()
        ),
        format!(
            "{} / {}",
            iters[iters.len() / 2],
            reference.n_iter.map_or("-".into(), |n| n.to_string())
        ),
    ])
}

/// Runs every case and prints one table; returns an error if the reference cannot run.
/// The bench on the generated cases and `extra` ones (real features prepared by the caller).
pub fn run_clustering(b: &ClusteringBench, extra: Vec<Case>) -> anyhow::Result<()> {
    let dir = tempfile::tempdir()?;
    let mut table = Table::new();
    table.load_preset(comfy_table::presets::UTF8_BORDERS_ONLY);
    table.set_header(vec![
        "case",
        "algorithm",
        "ursa s",
        "reference s",
        "speed-up",
        "quality",
        "iterations ursa / ref",
    ]);
    let threads = rayon::current_num_threads();
    for case in cases(b)?.into_iter().chain(extra) {
        let data_path = dir.path().join("x.f64");
        let labels_path = dir.path().join("labels.txt");
        write_matrix(&case.data, &data_path)?;

        table.add_row(kmeans_restarts_row(b, &case, &data_path, &labels_path)?);
        table.add_row(kmeans_same_starts_row(b, &case, dir.path(), &labels_path)?);
        let reference =
            run_reference(b, "ward", &data_path, &case.data, case.k, &labels_path, &[])?;
        let t = Instant::now();
        let ours = linkage_from_features(case.data.view(), Linkage::Ward).cut(case.k);
        let ours_s = t.elapsed().as_secs_f64();
        let theirs = read_labels(&labels_path)?;
        table.add_row(vec![
            case.name.clone(),
            format!("ward k={}", case.k),
            format!("{ours_s:.2}"),
            format!("{:.2}", reference.seconds),
            format!("{:.1}x", reference.seconds / ours_s),
            format!(
                "ARI vs scipy {} = {:.6}",
                reference.version,
                adjusted_rand(&theirs, &ours)
            ),
            "-".into(),
        ]);
    }
    println!(
        "ursa vs reference on the same data, {threads} threads, same machine; K-means: mean over {} seeds per side, median iterations",
        b.seeds.max(1)
    );
    println!("{table}");
    Ok(())
}
