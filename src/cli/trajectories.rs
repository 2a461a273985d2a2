//! `ursa trajectories`: queue trajectory learning on the simulated arm and follow its
//! learning curve in the terminal, one line per iteration, from the job's event stream.

use anyhow::{Context, bail};
use clap::Subcommand;
use serde_json::{Value, json};

use super::client::{print_table, send, text};
use super::resources::ended;

#[derive(Debug, Subcommand)]
pub enum TrajectoriesCommand {
    /// Queue a positioning job (thesis 7.5.1) and follow its learning curve until it ends.
    Learn {
        /// The simulated arm: iiwa14, ur10 or irb140.
        #[arg(long, default_value = "iiwa14")]
        robot: String,
        /// Where the flange must go, `x,y,z` in mm in the robot's base frame.
        #[arg(long, value_delimiter = ',', required = true)]
        target_mm: Vec<f64>,
        /// Rollouts per iteration (the server's default when omitted).
        #[arg(long)]
        samples: Option<u64>,
        /// Most iterations before giving up.
        #[arg(long)]
        max_iterations: Option<u64>,
        /// Distance at which learning stops, mm.
        #[arg(long)]
        tolerance_mm: Option<f64>,
        /// Seed of the exploration noise (the server draws one when omitted).
        #[arg(long)]
        seed: Option<u64>,
        /// Print the job's id and return at once instead of following it.
        #[arg(long)]
        no_follow: bool,
    },
    /// Follow a trajectory job's learning curve until it ends (from its first iteration).
    Watch {
        /// The job's id.
        id: String,
    },
    /// Show a trajectory job: every iteration so far and, once finished, the outcome.
    Show {
        /// The job's id.
        id: String,
    },
    /// Cancel a trajectory job.
    Cancel {
        /// The job's id.
        id: String,
    },
}

pub async fn trajectories(
    server: &str,
    json_out: bool,
    cmd: TrajectoriesCommand,
) -> anyhow::Result<()> {
    let http = super::http_client();
    let url = format!("{server}/v1/trajectory-jobs");
    match cmd {
        TrajectoriesCommand::Learn {
            robot,
            target_mm,
            samples,
            max_iterations,
            tolerance_mm,
            seed,
            no_follow,
        } => {
            let body = json!({
                "robot": robot,
                "task": {"kind": "positioning", "target_mm": target_mm},
                "samples": samples, "max_iterations": max_iterations, "seed": seed,
                "params": {"tolerance_mm": tolerance_mm},
            });
            let job = send(http.post(&url).json(&body)).await?;
            let id = text(&job, "id");
            if no_follow || json_out {
                println!(
                    "{}",
                    if json_out {
                        serde_json::to_string_pretty(&job)?
                    } else {
                        id
                    }
                );
                return Ok(());
            }
            println!("trajectory job {id} queued; Ctrl-C stops following, not the job");
            follow(&http, &url, &id).await
        }
        TrajectoriesCommand::Watch { id } => follow(&http, &url, &id).await,
        TrajectoriesCommand::Show { id } => {
            let view = send(http.get(format!("{url}/{id}"))).await?;
            if json_out {
                println!("{}", serde_json::to_string_pretty(&view)?);
                return Ok(());
            }
            let iterations = view["iterations"].as_array().cloned().unwrap_or_default();
            let first = iterations.first().and_then(|it| it["distance_mm"].as_f64());
            for it in &iterations {
                println!("{}", curve_line(it, first));
            }
            summary(&view);
            Ok(())
        }
        TrajectoriesCommand::Cancel { id } => {
            let view = send(http.delete(format!("{url}/{id}"))).await?;
            print_table(
                &["id", "status"],
                vec![vec![text(&view, "id"), text(&view, "status")]],
            );
            Ok(())
        }
    }
}

/// Prints each iteration as it is learned, from the job's Server-Sent Events, then the
/// outcome.
async fn follow(http: &reqwest::Client, url: &str, id: &str) -> anyhow::Result<()> {
    let mut response = http
        .get(format!("{url}/{id}/events"))
        .send()
        .await
        .context("the server does not answer")?;
    if !response.status().is_success() {
        let status = response.status();
        let body: Value = response.json().await.unwrap_or(Value::Null);
        bail!(
            "{status}: {}",
            body["error"]["message"].as_str().unwrap_or("")
        );
    }
    let mut buffer = String::new();
    let mut first = None;
    'stream: while let Some(chunk) = response.chunk().await? {
        buffer.push_str(&String::from_utf8_lossy(&chunk));
        // An event ends with an empty line; its `data:` line is the JobEvent.
        while let Some(end) = buffer.find("\n\n") {
            let event: String = buffer.drain(..end + 2).collect();
            let Some(data) = event.lines().find_map(|l| l.strip_prefix("data:")) else {
                continue;
            };
            let Ok(e) = serde_json::from_str::<Value>(data.trim()) else {
                continue;
            };
            match e["kind"].as_str() {
                Some("log") => {
                    let it = &e["data"]["iteration"];
                    first = first.or(it["distance_mm"].as_f64());
                    println!("{}", curve_line(it, first));
                }
                Some("status") if ended(e["data"]["status"].as_str().unwrap_or("")) => {
                    break 'stream;
                }
                _ => {}
            }
        }
    }
    summary(&send(http.get(format!("{url}/{id}"))).await?);
    Ok(())
}

/// One iteration as a line: its numbers and a bar whose length is the distance on a log
/// scale, from the first iteration's distance (full) down to 1e-5 of it (empty).
fn curve_line(it: &Value, first: Option<f64>) -> String {
    let d = it["distance_mm"].as_f64().unwrap_or(f64::NAN);
    let width = 40.0;
    let filled = match first {
        Some(f) if f > 0.0 && d > 0.0 => {
            ((1.0 + (d / f).log10() / 5.0).clamp(0.0, 1.0) * width) as usize
        }
        _ => 0,
    };
    format!(
        "{:>5}  {:>12.4} mm  cost {:>12.4e}  {}  |{:<40}|",
        it["iteration"].as_u64().unwrap_or(0),
        d,
        it["cost"].as_f64().unwrap_or(f64::NAN),
        if it["accepted"] == false {
            "rejected"
        } else {
            "accepted"
        },
        "#".repeat(filled)
    )
}

fn summary(view: &Value) {
    let status = text(view, "status");
    match view["final_distance_mm"].as_f64() {
        Some(d) => println!(
            "{status}: final distance {d:.4} mm ({})",
            if view["converged"] == true {
                "converged"
            } else {
                "not converged"
            }
        ),
        None => println!(
            "{status}{}",
            view["error"]
                .as_str()
                .map(|e| format!(": {e}"))
                .unwrap_or_default()
        ),
    }
}
