//! The `ursa` command line: the server, a client of its HTTP API, and the local tools
//! (evaluation protocols and benchmarks) that need no server.

mod client;
mod deep_eval;
mod image_eval;
mod local;
mod localization_eval;
pub(crate) mod resources;
mod tokens;
mod trajectories;
mod view_eval;

use anyhow::Context;
use clap::{Parser, Subcommand};

use crate::server::ServeConfig;

#[derive(Debug, Parser)]
#[command(
    name = "ursa",
    version,
    about = "Unsupervised robotic sorting: clustering, view selection, trajectory learning"
)]
pub struct Cli {
    /// Base URL of the ursa HTTP API (client commands); `host:port` means `http://host:port`.
    #[arg(
        long,
        global = true,
        env = "URSA_SERVER",
        default_value = "http://127.0.0.1:8080",
        value_parser = server_url
    )]
    pub server: String,
    /// Print JSON instead of tables.
    #[arg(long, global = true)]
    pub json: bool,
    /// How log lines are written (to stderr): `text` for people, `json` (one object per
    /// line, with the request id of each) for log shippers.
    #[arg(
        long,
        global = true,
        env = "URSA_LOG_FORMAT",
        value_enum,
        default_value = "text"
    )]
    pub log_format: LogFormat,
    /// The API token client commands send (`Authorization: Bearer`), when the server
    /// needs one; `ursa tokens create` makes one.
    #[arg(long, global = true, env = "URSA_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// A PEM certificate client commands also trust (a server's self-signed or private-CA
    /// certificate, for `--server https://...`).
    #[arg(long, global = true, env = "URSA_CA_CERT")]
    pub ca_cert: Option<std::path::PathBuf>,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LogFormat {
    Text,
    Json,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the HTTP + gRPC service.
    Serve(ServeConfig),
    /// Run background jobs only, from a shared database (`--database-url postgres://...`),
    /// beside API replicas started with `ursa serve --no-workers`; its one listener
    /// (`--http-addr`) answers /healthz, /readyz and /metrics.
    Worker(ServeConfig),
    /// Upload, list, show and delete numeric datasets.
    #[command(subcommand)]
    Datasets(DatasetsCommand),
    /// Cluster a stored dataset and print the run.
    Cluster(ClusterArgs),
    /// List and show clustering runs.
    #[command(subcommand)]
    Runs(RunsCommand),
    /// Upload a folder of pictures, list, show and delete image sets.
    #[command(subcommand, name = "image-sets")]
    ImageSets(resources::ImagesCommand),
    /// Sort an image set's objects into bins and print the bins.
    Sort(resources::SortArgs),
    /// List, show, watch (with a progress bar) and cancel background jobs.
    #[command(subcommand)]
    Jobs(resources::JobsCommand),
    /// Learn a trajectory on the simulated arm and follow its learning curve.
    #[command(subcommand)]
    Trajectories(trajectories::TrajectoriesCommand),
    /// Create, list and revoke API tokens, in the server's data directory.
    #[command(subcommand)]
    Tokens(tokens::TokensCommand),
    /// Run a thesis evaluation protocol locally.
    #[command(subcommand)]
    Eval(EvalCommand),
    /// Benchmark ursa against the Python reference implementations in one run.
    #[command(subcommand)]
    Bench(BenchCommand),
}

#[derive(Debug, Subcommand)]
pub enum DatasetsCommand {
    /// Upload a CSV file (header row, optional `label` and `object_id` columns).
    Upload {
        /// The CSV file.
        file: std::path::PathBuf,
        /// Dataset name (default: the file name).
        #[arg(long)]
        name: Option<String>,
    },
    /// List the datasets.
    List,
    /// Show a dataset's description.
    Show {
        /// The dataset's id.
        id: String,
    },
    /// Delete a dataset and its clustering runs.
    Delete {
        /// The dataset's id.
        id: String,
    },
}

#[derive(Debug, clap::Args)]
pub struct ClusterArgs {
    /// The dataset to cluster (its id).
    #[arg(long)]
    pub dataset: String,
    /// kmeans, gr-kmeans, cv-kmeans, agglomerative, gdl or jule.
    #[arg(long, default_value = "kmeans")]
    pub algorithm: String,
    /// Number of clusters.
    #[arg(long)]
    pub k: i64,
    /// gr-kmeans / cv-kmeans: the exponent p of the feature weights (thesis chapter 2).
    #[arg(long)]
    pub exponent: Option<f64>,
    /// agglomerative: ward, average, complete or single.
    #[arg(long)]
    pub linkage: Option<String>,
    /// Random seed (the server draws one when omitted; the run shows it).
    #[arg(long)]
    pub seed: Option<u64>,
    /// K-means family: restarts from new seeds, the best kept.
    #[arg(long)]
    pub n_init: Option<u64>,
    /// K-means family: most iterations of one restart.
    #[arg(long)]
    pub max_iter: Option<u64>,
    /// K-means family: summed squared centre shift, relative to the features' mean variance,
    /// that ends a restart.
    #[arg(long)]
    pub tol: Option<f64>,
    /// Z-score the features first (kmeans, agglomerative).
    #[arg(long)]
    pub standardize: bool,
}

#[derive(Debug, Subcommand)]
pub enum RunsCommand {
    /// List clustering runs, newest first.
    List {
        /// Only the runs of this dataset.
        #[arg(long)]
        dataset: Option<String>,
        /// Most runs listed.
        #[arg(long, default_value_t = 50)]
        limit: usize,
    },
    /// Show a run: its parameters, assignments and metrics.
    Show {
        /// The run's id.
        id: String,
    },
}

#[derive(Debug, Subcommand)]
pub enum EvalCommand {
    /// Thesis Table 2.2: K-means, GR, GR^2, CV, CV^2 on Iris and Wine, mean over seeds.
    #[command(name = "table-2-2")]
    Table22 {
        /// Folder holding iris.csv and wine.csv.
        #[arg(long, default_value = "../shared/datasets/uci")]
        data_dir: std::path::PathBuf,
        /// Runs averaged per method (seeds 0, 1, ...).
        #[arg(long, default_value_t = 200)]
        seeds: u64,
    },
    /// Image clustering on COIL-100, UMist and the tool dataset (thesis App. B, Table 5.2).
    Images(image_eval::ImageEvalArgs),
    /// Semantic view selection on COIL-100 scenes (thesis Tables 6.2, 6.3).
    #[command(name = "view-selection")]
    ViewSelection(view_eval::ViewEvalArgs),
    /// Deep clustering on UMist and COIL-100 (thesis Appendix E): JULE vs ward and gdl.
    #[command(name = "deep-clustering")]
    DeepClustering(deep_eval::DeepEvalArgs),
    /// Stereo localisation (thesis chapter 8): a generated dataset's classical baselines and
    /// a regressor from CNN features to the tool tip, against the training samples.
    Localization(localization_eval::LocalizationEvalArgs),
}

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// K-means and ward: ursa vs scikit-learn / SciPy on the same Gaussian blobs.
    Clustering(crate::bench::ClusteringBench),
    /// Feature extraction: ursa vs the onnxruntime Python package, same model and threads.
    Extraction(crate::bench::extraction::ExtractionBench),
    /// Trajectory learning: wall time per iteration on the simulated iiwa.
    Trajectory(crate::bench::trajectory::TrajectoryBench),
    /// Semantic view scores: clustering problems per second, ursa vs scikit-learn and
    /// batched numpy on the same problems.
    #[command(name = "view-scores")]
    ViewScores(crate::bench::view_scores::ViewScoresBench),
    /// The server under load: well-behaved clients and SSE watchers, calm and beside a
    /// hostile mix (loopback only, bounded in time).
    Load(crate::bench::load::LoadBench),
    /// The dashboard's budgets: each page's first-load bytes and time over the tool
    /// pictures' session and a 7,200-picture set (needs ../shared and the models).
    Pages(crate::bench::pages::PagesBench),
    /// Deep clustering's speed: DMVC on UMist and COIL-100 with the features cached, where
    /// the time goes (each stage; training, neighbour graphs, merging).
    #[command(name = "deep-clustering")]
    DeepClustering(deep_eval::DeepEvalArgs),
    /// The view scorer's MLP: a training step hand-written vs on candle (autodiff).
    #[command(name = "scorer-training")]
    ScorerTraining(crate::bench::scorer_training::ScorerTrainingBench),
    /// A stereo localisation dataset (3,000 samples, 640 x 480 by default) generated and
    /// exported by a server on this machine, timed, with its figures.
    Localization(crate::bench::localization::LocalizationBench),
    /// A sharded view-score job run by 1, 2 and 3 worker processes over PostgreSQL, and the
    /// job and piece claims per second the database sustains.
    #[command(name = "scale-out")]
    ScaleOut(crate::bench::scale_out::ScaleOutBench),
}

/// The `--server` value as a base URL: `http://` added when no scheme is given (a newcomer's
/// `--server 127.0.0.1:8080` failed with a message that blamed the server), no trailing `/`.
fn server_url(given: &str) -> Result<String, String> {
    let given = given.trim();
    let full = if given.contains("://") {
        given.to_string()
    } else {
        format!("http://{given}")
    };
    let url = reqwest::Url::parse(&full).map_err(|e| format!("not a URL ({e}): {given}"))?;
    if !matches!(url.scheme(), "http" | "https") || url.host_str().is_none() {
        return Err(format!(
            "expected http://HOST:PORT or https://HOST:PORT, got {given}"
        ));
    }
    Ok(full.trim_end_matches('/').to_string())
}

/// `--token` and `--ca-cert` of this invocation. Global to every client command, as the
/// flags are, so that each one's HTTP client uses them without threading them through
/// every signature.
struct ClientSettings {
    token: Option<String>,
    ca: Option<reqwest::Certificate>,
}

static CLIENT: std::sync::OnceLock<ClientSettings> = std::sync::OnceLock::new();

/// The HTTP client of the client commands: it sends `--token` when there is one and also
/// trusts `--ca-cert`.
pub(crate) fn http_client() -> reqwest::Client {
    let settings = CLIENT.get();
    let mut headers = reqwest::header::HeaderMap::new();
    if let Some(token) = settings.and_then(|s| s.token.as_deref()) {
        match reqwest::header::HeaderValue::from_str(&format!("Bearer {}", token.trim())) {
            Ok(mut v) => {
                v.set_sensitive(true);
                headers.insert(reqwest::header::AUTHORIZATION, v);
            }
            Err(_) => tracing::warn!("--token holds characters a header cannot carry; not sent"),
        }
    }
    let mut builder = reqwest::Client::builder().default_headers(headers);
    if let Some(ca) = settings.and_then(|s| s.ca.clone()) {
        builder = builder.add_root_certificate(ca);
    }
    builder.build().unwrap_or_default()
}

/// Runs the parsed command line.
pub async fn run(cli: Cli) -> anyhow::Result<()> {
    let Cli {
        server,
        json,
        token,
        ca_cert,
        command,
        log_format: _,
    } = cli;
    let ca = match ca_cert {
        Some(path) => {
            let pem = std::fs::read(&path)
                .with_context(|| format!("--ca-cert: cannot read {}", path.display()))?;
            Some(reqwest::Certificate::from_pem(&pem).context("--ca-cert: not a PEM certificate")?)
        }
        None => None,
    };
    let _ = CLIENT.set(ClientSettings { token, ca });
    match command {
        Command::Serve(config) => {
            let server = crate::server::Server::bind(&config).await?;
            server.run(crate::server::shutdown_signal()).await
        }
        Command::Worker(config) => {
            crate::server::run_worker(&config, crate::server::shutdown_signal()).await
        }
        Command::Datasets(cmd) => client::datasets(&server, json, cmd).await,
        Command::Cluster(args) => client::cluster(&server, json, args).await,
        Command::Runs(cmd) => client::runs(&server, json, cmd).await,
        Command::Tokens(cmd) => tokens::tokens(json, cmd).await,
        Command::ImageSets(cmd) => resources::images(&server, json, cmd).await,
        Command::Sort(args) => resources::sort(&server, json, args).await,
        Command::Jobs(cmd) => resources::jobs(&server, json, cmd).await,
        Command::Trajectories(cmd) => trajectories::trajectories(&server, json, cmd).await,
        Command::Eval(EvalCommand::Table22 { data_dir, seeds }) => {
            tokio::task::spawn_blocking(move || local::table_2_2(&data_dir, seeds, json)).await?
        }
        Command::Eval(EvalCommand::Images(args)) => image_eval::images(args, json).await,
        Command::Eval(EvalCommand::ViewSelection(args)) => {
            view_eval::view_selection(args, json).await
        }
        Command::Eval(EvalCommand::DeepClustering(args)) => {
            deep_eval::deep_clustering(args, json).await
        }
        Command::Eval(EvalCommand::Localization(args)) => {
            localization_eval::localization(args, json).await
        }
        Command::Bench(BenchCommand::Extraction(b)) => {
            tokio::task::spawn_blocking(move || crate::bench::extraction::run_extraction(&b))
                .await?
        }
        Command::Bench(BenchCommand::DeepClustering(mut args)) => {
            args.only_dmvc = true;
            deep_eval::deep_clustering(args, json).await
        }
        Command::Bench(BenchCommand::ScorerTraining(b)) => {
            tokio::task::spawn_blocking(move || {
                crate::bench::scorer_training::run_scorer_training(&b)
            })
            .await?
        }
        Command::Bench(BenchCommand::ViewScores(b)) => {
            tokio::task::spawn_blocking(move || crate::bench::view_scores::run_view_scores(&b))
                .await?
        }
        Command::Bench(BenchCommand::Trajectory(b)) => {
            tokio::task::spawn_blocking(move || crate::bench::trajectory::run_trajectory(&b))
                .await?
        }
        Command::Bench(BenchCommand::Load(b)) => crate::bench::load::run_load(&b).await,
        Command::Bench(BenchCommand::Localization(b)) => {
            crate::bench::localization::run_localization(&b).await
        }
        Command::Bench(BenchCommand::Pages(b)) => crate::bench::pages::run_pages(&b).await,
        Command::Bench(BenchCommand::ScaleOut(b)) => {
            crate::bench::scale_out::run_scale_out(&b).await
        }
        Command::Bench(BenchCommand::Clustering(b)) => {
            let mut extra = Vec::new();
            if let Some(model) = &b.coil_100_model {
                extra.push(image_eval::coil_100_features(&b.shared, model).await?);
            }
            tokio::task::spawn_blocking(move || crate::bench::run_clustering(&b, extra)).await?
        }
    }
}

#[cfg(test)]
mod tests {
    use super::server_url;

    #[test]
    fn a_server_without_scheme_is_http_and_nonsense_is_refused() {
        assert_eq!(
            server_url("127.0.0.1:8080").unwrap(),
            "http://127.0.0.1:8080"
        );
        assert_eq!(server_url("https://ursa.lab/").unwrap(), "https://ursa.lab");
        assert_eq!(server_url("http://h:1").unwrap(), "http://h:1");
        assert!(server_url("ftp://h").is_err());
        assert!(server_url("http://").is_err());
    }
}

#[cfg(test)]
mod help {
    /// Every command and flag of `ursa` says what it is (`ursa help ...`).
    #[test]
    fn every_command_and_flag_has_help_text() {
        fn walk(cmd: &clap::Command, path: &str, missing: &mut Vec<String>) {
            let here = format!("{path} {}", cmd.get_name());
            if cmd.get_about().is_none() && path.contains(' ') {
                missing.push(here.clone());
            }
            for arg in cmd.get_arguments() {
                let builtin = matches!(arg.get_id().as_str(), "help" | "version");
                if !builtin && arg.get_help().is_none() && arg.get_long_help().is_none() {
                    missing.push(format!("{here} {}", arg.get_id()));
                }
            }
            for sub in cmd.get_subcommands().filter(|s| s.get_name() != "help") {
                walk(sub, &here, missing);
            }
        }
        let mut missing = Vec::new();
        walk(
            &<super::Cli as clap::CommandFactory>::command(),
            "",
            &mut missing,
        );
        assert!(missing.is_empty(), "without help text: {missing:#?}");
    }
}
