//! Local commands: evaluation protocols on files, no server involved.

use std::path::Path;

use anyhow::Context;
use comfy_table::Table;
use ndarray::Array2;

use crate::eval::{self, MethodScore};
use crate::metrics;
use crate::service::{DatasetLimits, parse_csv};

/// Reads a labelled CSV into a matrix and label codes, with the same parser as uploads.
pub fn load_labelled_csv(path: &Path) -> anyhow::Result<(Array2<f64>, Vec<usize>)> {
    let bytes = std::fs::read(path).with_context(|| {
        format!(
            "cannot read {} (is ../shared/datasets there?)",
            path.display()
        )
    })?;
    let d = parse_csv(&bytes, None)?.validate(DatasetLimits {
        max_values: usize::MAX,
    })?;
    let labels = d
        .labels
        .with_context(|| format!("{} has no label column", path.display()))?;
    let x = Array2::from_shape_vec((d.meta.n_items, d.meta.n_features), d.features)?;
    Ok((x, metrics::encode(&labels)))
}

pub fn table_2_2(data_dir: &Path, seeds: u64, json: bool) -> anyhow::Result<()> {
    let mut all = serde_json::Map::new();
    let mut table = Table::new();
    table.load_preset(comfy_table::presets::UTF8_BORDERS_ONLY);
    table.set_header(vec![
        "dataset",
        "method",
        "PUR",
        "NMI",
        "sklearn PUR",
        "sklearn NMI",
        "thesis PUR",
        "thesis NMI",
        "max |Δ sklearn|",
    ]);
    for name in ["iris", "wine"] {
        let (x, y) = load_labelled_csv(&data_dir.join(format!("{name}.csv")))?;
        let started = std::time::Instant::now();
        let scores = eval::table_2_2(x.view(), &y, 3, seeds)?;
        tracing::info!(
            dataset = name,
            seeds,
            seconds = started.elapsed().as_secs_f64(),
            "table 2.2 done"
        );
        for (s, r) in scores.iter().zip(eval::table_2_2_reference(name)) {
            let delta = (s.purity - r.sklearn.0)
                .abs()
                .max((s.nmi - r.sklearn.1).abs());
            table.add_row(vec![
                name.to_string(),
                s.method.to_string(),
                format!("{:.3}", s.purity),
                format!("{:.3}", s.nmi),
                format!("{:.3}", r.sklearn.0),
                format!("{:.3}", r.sklearn.1),
                format!("{:.2}", r.thesis.0),
                format!("{:.2}", r.thesis.1),
                format!("{delta:.3}"),
            ]);
        }
        all.insert(
            name.to_string(),
            serde_json::to_value::<&Vec<MethodScore>>(&scores)?,
        );
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&all)?);
    } else {
        println!(
            "Thesis Table 2.2 protocol: mean over {seeds} seeds, k-means++ with n_init = 10, z-scored data, weights on raw data"
        );
        println!("{table}");
    }
    Ok(())
}
