//! `ursa bench view-scores`: clustering problems per second in the semantic-view-score loop
//! (thesis section 6.4.2), ursa against the same loop written with scikit-learn and a
//! batched numpy ward, on the same problems in one run.
//!
//! The data has COIL-100's structure as issue 6 uses it (100 categories, one object each,
//! 3 scenes of 24 views, 1,280-d features): generated, so the benchmark runs anywhere.
//! Features are category centres plus scene and view perturbations, so the problems have
//! the mix of easy and confusable pictures the real scores see. Both sides get the same
//! features and the same list of problems (pictures and k); each reports its wall time and
//! the partitions of the problems it clustered, and the agreement is printed.

use std::io::Write;
use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

use anyhow::{Context, bail};
use ndarray::Array2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use rayon::prelude::*;

use crate::cluster::agglomerative::Linkage;
use crate::metrics::{adjusted_rand, fowlkes_mallows_dense};
use crate::semantic::problems::{Problem, ProblemShape, random_views, sample_problem};
use crate::semantic::scores::{ScoreSetup, chunk_rng, score_chunks};
use crate::semantic::small::{PairDistances, Scratch, SmallMethod, cluster_small};
use crate::semantic::{PictureInfo, ViewCatalog};

#[derive(Debug, Clone, clap::Args)]
pub struct ViewScoresBench {
    /// Python interpreter with numpy and scikit-learn.
    #[arg(long, default_value = "python3")]
    pub python: String,
    /// Problems in the shared list (ursa and batched numpy run all of them).
    #[arg(long, default_value_t = 100_000)]
    pub problems: u64,
    /// Of those, how many the scikit-learn loop runs (it is slow).
    #[arg(long, default_value_t = 2_000)]
    pub sklearn_problems: u64,
    /// Problems of ursa's own Monte Carlo loop (sampling included).
    #[arg(long, default_value_t = 2_000_000)]
    pub monte_carlo_problems: u64,
    /// Feature dimension of the generated pictures.
    #[arg(long, default_value_t = 1_280)]
    pub dim: usize,
    /// Seed of the generated scenes and problems.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// COIL-like pictures and their features.
fn dataset(dim: usize, seed: u64) -> (ViewCatalog, Array2<f32>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut pictures = Vec::new();
    let mut features = Array2::<f32>::zeros((7200, dim));
    let mut row = 0;
    for c in 0..100 {
        let centre: Vec<f32> = (0..dim)
            .map(|_| rng.sample::<f32, _>(StandardNormal))
            .collect();
        for s in 0..3 {
            let scene: Vec<f32> = (0..dim)
                .map(|_| 0.5 * rng.sample::<f32, _>(StandardNormal))
                .collect();
            for v in 0..24 {
                // Some views of a scene are much noisier (a bad pose).
                let noise = if (v + 7 * c + 5 * s) % 6 == 0 {
                    1.6
                } else {
                    0.7
                };
                for j in 0..dim {
                    features[(row, j)] =
                        centre[j] + scene[j] + noise * rng.sample::<f32, _>(StandardNormal);
                }
                pictures.push(PictureInfo {
                    category: format!("c{c}"),
                    object: format!("c{c}"),
                    scene: format!("c{c}@{s}"),
                    theta_deg: 5.0 * v as f64,
                    phi_deg: 0.0,
                    object_azimuth_deg: None,
                });
                row += 1;
            }
        }
    }
    (
        ViewCatalog::new(&pictures, (0.0, 0.0)).expect("a valid catalog"),
        features,
    )
}

fn shape() -> ProblemShape {
    ProblemShape {
        max_categories: 15,
        max_objects_per_category: 1,
        ..Default::default()
    }
}

/// The shared problem list: `(k, truth, pictures)`.
fn problem_list(catalog: &ViewCatalog, n: u64, seed: u64) -> Vec<(usize, Vec<usize>, Vec<usize>)> {
    let mut rng = chunk_rng(seed, 0);
    let mut p = Problem::default();
    let mut pictures = Vec::new();
    (0..n)
        .map(|_| {
            sample_problem(catalog, &shape(), &mut rng, &mut p);
            random_views(catalog, &p, &mut rng, &mut pictures);
            (p.k, p.truth.clone(), pictures.clone())
        })
        .collect()
}

/// Ward + local FM over the list, in parallel; returns seconds and the partitions.
fn ursa_on_list(
    distances: &PairDistances,
    list: &[(usize, Vec<usize>, Vec<usize>)],
) -> (f64, Vec<Vec<usize>>, f64) {
    let started = Instant::now();
    let out: Vec<(Vec<usize>, f64)> = list
        .par_iter()
        .map_init(
            || (Scratch::default(), chunk_rng(0, 0), Vec::new(), Vec::new()),
            |(scratch, rng, cells, local), (k, truth, pictures)| {
                let mut labels = Vec::new();
                cluster_small(
                    distances,
                    pictures,
                    *k,
                    SmallMethod::Linkage(Linkage::Ward),
                    rng,
                    scratch,
                    &mut labels,
                );
                fowlkes_mallows_dense(truth, &labels, (*k, pictures.len()), cells, local);
                let sum: f64 = local.iter().sum();
                (labels, sum)
            },
        )
        .collect();
    let seconds = started.elapsed().as_secs_f64();
    let checksum = out.iter().map(|o| o.1).sum();
    (seconds, out.into_iter().map(|o| o.0).collect(), checksum)
}

#[derive(Debug, serde::Deserialize)]
struct Side {
    name: String,
    problems: u64,
    seconds: f64,
    /// One-off work before the loop (the distance matrix).
    setup_seconds: f64,
    local_fm_sum: f64,
}

#[derive(Debug, serde::Deserialize)]
struct Reference {
    sides: Vec<Side>,
    versions: serde_json::Value,
}

pub fn run_view_scores(b: &ViewScoresBench) -> anyhow::Result<()> {
    let threads = rayon::current_num_threads();
    let (catalog, features) = dataset(b.dim, b.seed);
    let t = Instant::now();
    let distances = PairDistances::from_features(features.view());
    let distance_seconds = t.elapsed().as_secs_f64();
    let list = problem_list(&catalog, b.problems, b.seed);
    let mean_size = list.iter().map(|p| p.2.len()).sum::<usize>() as f64 / list.len().max(1) as f64;

    let (ursa_seconds, ursa_labels, ursa_sum) = ursa_on_list(&distances, &list);
    let setup = ScoreSetup {
        catalog: &catalog,
        distances: &distances,
        method: SmallMethod::Linkage(Linkage::Ward),
        shape: shape(),
        seed: b.seed,
    };
    let per_chunk = 2_000;
    let chunks = b.monte_carlo_problems.div_ceil(per_chunk);
    let t = Instant::now();
    let sums = score_chunks(&setup, 0..chunks, per_chunk, b.monte_carlo_problems);
    let monte_carlo_seconds = t.elapsed().as_secs_f64();

    // The reference side: features, problem list, partitions back.
    let dir = tempfile::tempdir()?;
    let feature_path = dir.path().join("features.f32");
    let mut f = std::io::BufWriter::new(std::fs::File::create(&feature_path)?);
    for v in features.iter() {
        f.write_all(&v.to_le_bytes())?;
    }
    f.flush()?;
    let list_path = dir.path().join("problems.jsonl");
    let mut f = std::io::BufWriter::new(std::fs::File::create(&list_path)?);
    for (k, truth, pictures) in &list {
        serde_json::to_writer(&mut f, &serde_json::json!([k, truth, pictures]))?;
        f.write_all(b"\n")?;
    }
    f.flush()?;
    let labels_path = dir.path().join("sklearn_labels.jsonl");
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("benches/view_scores_reference.py");
    let out = Command::new(&b.python)
        .arg(&script)
        .args(["--features", &feature_path.to_string_lossy()])
        .args(["--rows", "7200", "--dim", &b.dim.to_string()])
        .args(["--problems", &list_path.to_string_lossy()])
        .args(["--sklearn-problems", &b.sklearn_problems.to_string()])
        .args(["--labels-out", &labels_path.to_string_lossy()])
        .env("OMP_NUM_THREADS", threads.to_string())
        .output()
        .with_context(|| format!("cannot run {}", b.python))?;
    if !out.status.success() {
        bail!("reference failed: {}", String::from_utf8_lossy(&out.stderr));
    }
    let reference: Reference = serde_json::from_slice(&out.stdout).context("reference output")?;
    let sklearn_labels: Vec<Vec<usize>> = std::fs::read_to_string(&labels_path)?
        .lines()
        .map(serde_json::from_str)
        .collect::<Result<_, _>>()?;
    let same = sklearn_labels
        .iter()
        .zip(&ursa_labels)
        .filter(|(a, b)| adjusted_rand(a, b) > 1.0 - 1e-12)
        .count();

    println!(
        "problems: {} (mean {:.1} pictures, {} categories at most, {}-d features), {} threads; ursa distance matrix {:.2} s (once)",
        list.len(),
        mean_size,
        shape().max_categories,
        b.dim,
        threads,
        distance_seconds
    );
    let ursa_rate = list.len() as f64 / ursa_seconds;
    let mut table = comfy_table::Table::new();
    table.load_preset(comfy_table::presets::UTF8_BORDERS_ONLY);
    table.set_header(vec![
        "implementation",
        "problems",
        "seconds",
        "problems/s",
        "ursa speed-up",
        "sum of local FM",
    ]);
    table.add_row(vec![
        "ursa (ward + local FM, same list)".to_string(),
        list.len().to_string(),
        format!("{ursa_seconds:.3}"),
        format!("{ursa_rate:.0}"),
        "1.0".into(),
        format!("{ursa_sum:.3}"),
    ]);
    for side in &reference.sides {
        let rate = side.problems as f64 / side.seconds;
        table.add_row(vec![
            format!("{} (+{:.2} s setup)", side.name, side.setup_seconds),
            side.problems.to_string(),
            format!("{:.3}", side.seconds),
            format!("{rate:.0}"),
            format!("{:.1}", ursa_rate / rate),
            format!("{:.3}", side.local_fm_sum),
        ]);
    }
    table.add_row(vec![
        "ursa Monte Carlo loop (sampling + ward + scores)".to_string(),
        sums.problems.to_string(),
        format!("{monte_carlo_seconds:.3}"),
        format!("{:.0}", sums.problems as f64 / monte_carlo_seconds),
        String::new(),
        String::new(),
    ]);
    println!("{table}");
    println!(
        "partitions identical to scikit-learn's on {same} of {} problems; reference versions {}",
        sklearn_labels.len(),
        reference.versions
    );
    Ok(())
}
