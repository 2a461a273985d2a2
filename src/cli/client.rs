//! Client commands: thin calls to the HTTP API, printed as tables or JSON.

use anyhow::{Context, bail};
use comfy_table::Table;
use serde_json::{Value, json};

use super::{ClusterArgs, DatasetsCommand, RunsCommand};

pub(super) async fn send(request: reqwest::RequestBuilder) -> anyhow::Result<Value> {
    let response = request
        .send()
        .await
        .context("cannot reach the ursa server (is `ursa serve` running? see --server)")?;
    let status = response.status();
    let text = response.text().await?;
    let body: Value = if text.is_empty() {
        Value::Null
    } else {
        serde_json::from_str(&text).unwrap_or(Value::String(text))
    };
    if !status.is_success() {
        let err = &body["error"];
        match err["field"].as_str() {
            Some(field) => bail!(
                "{status}: {field}: {}",
                err["message"].as_str().unwrap_or("")
            ),
            None => bail!(
                "{status}: {}",
                err["message"]
                    .as_str()
                    .map(str::to_string)
                    .unwrap_or(body.to_string())
            ),
        }
    }
    Ok(body)
}

/// The items of a list answer under `key`, or the answer itself when it is one item.
pub(super) fn items(body: &Value, key: &str) -> Vec<Value> {
    body[key]
        .as_array()
        .cloned()
        .unwrap_or_else(|| vec![body.clone()])
}

/// A string field of an answer, empty when absent.
pub(super) fn text(v: &Value, key: &str) -> String {
    v[key].as_str().unwrap_or("").to_string()
}

pub(super) fn print_table(headers: &[&str], rows: Vec<Vec<String>>) {
    let mut table = Table::new();
    table.load_preset(comfy_table::presets::UTF8_BORDERS_ONLY);
    table.set_header(headers.to_vec());
    for r in rows {
        table.add_row(r);
    }
    println!("{table}");
}

fn fmt_f(v: &Value) -> String {
    v.as_f64().map_or("-".to_string(), |f| format!("{f:.4}"))
}

pub async fn datasets(server: &str, json_out: bool, cmd: DatasetsCommand) -> anyhow::Result<()> {
    let http = super::http_client();
    let body = match cmd {
        DatasetsCommand::Upload { file, name } => {
            let bytes =
                std::fs::read(&file).with_context(|| format!("cannot read {}", file.display()))?;
            let name = name.unwrap_or_else(|| {
                file.file_stem()
                    .map_or("dataset".into(), |s| s.to_string_lossy().into_owned())
            });
            let req = http
                .post(format!("{server}/v1/datasets"))
                .query(&[("name", name)])
                .header("content-type", "text/csv")
                .body(bytes);
            send(req).await?
        }
        DatasetsCommand::List => send(http.get(format!("{server}/v1/datasets"))).await?,
        DatasetsCommand::Show { id } => {
            send(http.get(format!("{server}/v1/datasets/{id}"))).await?
        }
        DatasetsCommand::Delete { id } => {
            send(http.delete(format!("{server}/v1/datasets/{id}"))).await?;
            json!({"deleted": id})
        }
    };
    if json_out {
        println!("{}", serde_json::to_string_pretty(&body)?);
        return Ok(());
    }
    let items = items(&body, "datasets");
    if items.iter().all(|d| d.get("id").is_none()) {
        println!("{body}");
        return Ok(());
    }
    let rows = items
        .iter()
        .map(|d| {
            vec![
                text(d, "id"),
                text(d, "name"),
                d["n_items"].to_string(),
                d["n_features"].to_string(),
                d["has_labels"].to_string(),
                text(d, "created_at"),
            ]
        })
        .collect();
    print_table(
        &["id", "name", "items", "features", "labels", "created"],
        rows,
    );
    Ok(())
}

fn print_runs(runs: &[Value]) {
    let rows = runs
        .iter()
        .map(|r| {
            let m = &r["metrics"];
            vec![
                text(r, "id"),
                text(r, "algorithm"),
                r["k"].to_string(),
                fmt_f(&m["nmi"]),
                fmt_f(&m["purity"]),
                fmt_f(&m["fmi"]),
                fmt_f(&r["inertia"]),
                fmt_f(&r["timings_ms"]["total"]),
                r["params"].to_string(),
            ]
        })
        .collect();
    print_table(
        &[
            "id",
            "algorithm",
            "k",
            "nmi",
            "purity",
            "fmi",
            "inertia",
            "ms",
            "params",
        ],
        rows,
    );
}

pub async fn cluster(server: &str, json_out: bool, a: ClusterArgs) -> anyhow::Result<()> {
    let mut params = serde_json::Map::new();
    let mut put = |k: &str, v: Option<Value>| {
        if let Some(v) = v {
            params.insert(k.to_string(), v);
        }
    };
    put("exponent", a.exponent.map(Value::from));
    put("linkage", a.linkage.map(Value::from));
    put("seed", a.seed.map(Value::from));
    put("n_init", a.n_init.map(Value::from));
    put("max_iter", a.max_iter.map(Value::from));
    put("tol", a.tol.map(Value::from));
    put("standardize", a.standardize.then_some(Value::Bool(true)));
    let body =
        json!({"dataset_id": a.dataset, "algorithm": a.algorithm, "k": a.k, "params": params});
    let run = send(
        super::http_client()
            .post(format!("{server}/v1/clusterings"))
            .json(&body),
    )
    .await?;
    if json_out {
        println!("{}", serde_json::to_string_pretty(&run)?);
    } else {
        print_runs(std::slice::from_ref(&run));
        println!("assignments: {}", run["assignments"]);
        if let Some(w) = run.get("weights") {
            println!("weights: {w}");
        }
    }
    Ok(())
}

pub async fn runs(server: &str, json_out: bool, cmd: RunsCommand) -> anyhow::Result<()> {
    let http = super::http_client();
    let body = match cmd {
        RunsCommand::List { dataset, limit } => {
            let mut req = http
                .get(format!("{server}/v1/clusterings"))
                .query(&[("page_size", limit.to_string())]);
            if let Some(d) = dataset {
                req = req.query(&[("dataset_id", d)]);
            }
            send(req).await?
        }
        RunsCommand::Show { id } => send(http.get(format!("{server}/v1/clusterings/{id}"))).await?,
    };
    if json_out {
        println!("{}", serde_json::to_string_pretty(&body)?);
    } else {
        let runs = items(&body, "clusterings");
        print_runs(&runs);
    }
    Ok(())
}
