//! Numeric datasets: the upload request, its validation, CSV parsing, and the core's
//! operations on them.

use serde::Deserialize;
use serde_json::Value;

use super::{Ursa, UrsaError};
use crate::model::{Dataset, DatasetMeta, new_id, now_rfc3339};
use crate::model::{Page, PageRequest};

/// An upload of a numeric dataset (the JSON body of `POST /v1/datasets`).
#[derive(Debug, Clone, Default, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewDataset {
    #[serde(default)]
    pub name: Option<String>,
    pub features: Vec<Vec<f64>>,
    /// Class of each row: strings or numbers.
    #[serde(default)]
    pub labels: Option<Vec<Value>>,
    #[serde(default)]
    pub feature_names: Option<Vec<String>>,
    #[serde(default)]
    pub object_ids: Option<Vec<String>>,
}

/// Size limits on what one upload may hold.
#[derive(Debug, Clone, Copy)]
pub struct DatasetLimits {
    pub max_values: usize,
}

impl NewDataset {
    /// Checks every rule and builds the dataset to store. Errors name the offending field.
    pub fn validate(self, limits: DatasetLimits) -> Result<Dataset, UrsaError> {
        let NewDataset {
            name,
            features,
            labels,
            feature_names,
            object_ids,
        } = self;
        let name = super::resource_name(name, "dataset")?;
        let n = features.len();
        let d = features.first().map_or(0, Vec::len);
        if n == 0 {
            return Err(UrsaError::invalid("features", "must hold at least one row"));
        }
        if d == 0 {
            return Err(UrsaError::invalid(
                "features[0]",
                "must hold at least one value",
            ));
        }
        if n.saturating_mul(d) > limits.max_values {
            return Err(UrsaError::invalid(
                "features",
                format!(
                    "{n} x {d} values exceed the limit of {} values",
                    limits.max_values
                ),
            ));
        }
        let mut flat = Vec::with_capacity(n * d);
        for (i, row) in features.iter().enumerate() {
            if row.len() != d {
                return Err(UrsaError::invalid(
                    format!("features[{i}]"),
                    format!("has {} values, expected {d}", row.len()),
                ));
            }
            if let Some(j) = row.iter().position(|v| !v.is_finite()) {
                return Err(UrsaError::invalid(
                    format!("features[{i}][{j}]"),
                    "is not a finite number",
                ));
            }
            flat.extend_from_slice(row);
        }
        let labels = labels.map(|l| label_strings(l, n)).transpose()?;
        let feature_names = match feature_names {
            Some(names) if names.len() != d => {
                return Err(UrsaError::invalid(
                    "feature_names",
                    format!("has {} names for {d} features", names.len()),
                ));
            }
            Some(names) => names,
            None => (0..d).map(|j| format!("f{j}")).collect(),
        };
        if let Some(ids) = &object_ids
            && ids.len() != n
        {
            return Err(UrsaError::invalid(
                "object_ids",
                format!("has {} ids for {n} rows", ids.len()),
            ));
        }
        Ok(Dataset {
            meta: DatasetMeta {
                id: new_id(),
                name,
                n_items: n,
                n_features: d,
                feature_names,
                has_labels: labels.is_some(),
                created_at: now_rfc3339(),
            },
            features: flat,
            labels,
            object_ids,
        })
    }
}

fn label_strings(labels: Vec<Value>, n: usize) -> Result<Vec<String>, UrsaError> {
    if labels.len() != n {
        return Err(UrsaError::invalid(
            "labels",
            format!("has {} labels for {n} rows", labels.len()),
        ));
    }
    labels
        .into_iter()
        .enumerate()
        .map(|(i, v)| match v {
            Value::String(s) => Ok(s),
            Value::Number(num) => Ok(num.to_string()),
            Value::Bool(b) => Ok(b.to_string()),
            _ => Err(UrsaError::invalid(
                format!("labels[{i}]"),
                "must be a string or a number",
            )),
        })
        .collect()
}

/// Parses a CSV document: a header row, numeric feature columns, an optional `label` column
/// (ground truth) and an optional `object_id` column.
pub fn parse_csv(bytes: &[u8], name: Option<String>) -> Result<NewDataset, UrsaError> {
    let mut reader = csv::ReaderBuilder::new()
        .has_headers(true)
        .trim(csv::Trim::All)
        .from_reader(bytes);
    let headers = reader
        .headers()
        .map_err(|e| UrsaError::invalid("csv", format!("header row: {e}")))?
        .clone();
    if headers.is_empty() || headers.iter().all(str::is_empty) {
        return Err(UrsaError::invalid("csv", "the header row is empty"));
    }
    let label_col = headers.iter().position(|h| h == "label");
    let id_col = headers.iter().position(|h| h == "object_id");
    let feature_cols: Vec<usize> = (0..headers.len())
        .filter(|&c| Some(c) != label_col && Some(c) != id_col)
        .collect();
    let mut out = NewDataset {
        name,
        feature_names: Some(
            feature_cols
                .iter()
                .map(|&c| headers[c].to_string())
                .collect(),
        ),
        labels: label_col.map(|_| Vec::new()),
        object_ids: id_col.map(|_| Vec::new()),
        ..NewDataset::default()
    };
    for record in reader.records() {
        let record = record.map_err(|e| UrsaError::invalid("csv", e.to_string()))?;
        let line = record.position().map_or(0, |p| p.line());
        let row = feature_cols
            .iter()
            .map(|&c| {
                record[c].parse::<f64>().map_err(|_| {
                    UrsaError::invalid(
                        "csv",
                        format!(
                            "line {line}, column '{}': '{}' is not a number",
                            &headers[c], &record[c]
                        ),
                    )
                })
            })
            .collect::<Result<Vec<f64>, _>>()?;
        out.features.push(row);
        if let (Some(c), Some(labels)) = (label_col, out.labels.as_mut()) {
            labels.push(Value::String(record[c].to_string()));
        }
        if let (Some(c), Some(ids)) = (id_col, out.object_ids.as_mut()) {
            ids.push(record[c].to_string());
        }
    }
    Ok(out)
}

/// Shapes kept by [`Ursa::dataset_shape`]; past this many the cache starts over.
const CACHED_SHAPES: usize = 10_000;

impl super::Ursa {
    /// Rows and columns of dataset `id`, what every clustering's admission needs. A dataset
    /// never changes once stored, so its shape is kept in memory after the first read:
    /// requests refused by the budget then cost no database read (profiled under the load
    /// benchmark's hostile mix, hundreds of refusals a second took reader connections from
    /// the other requests). A deleted dataset is forgotten; on another replica a stale
    /// shape only lets a request on to the full read, which finds nothing.
    pub async fn dataset_shape(&self, id: &str) -> Result<(usize, usize), UrsaError> {
        if let Some(&shape) = self.shapes().get(id) {
            return Ok(shape);
        }
        let meta = self.get_dataset_meta(id).await?;
        let shape = (meta.n_items, meta.n_features);
        let mut shapes = self.shapes();
        if shapes.len() >= CACHED_SHAPES {
            shapes.clear();
        }
        shapes.insert(id.to_string(), shape);
        Ok(shape)
    }

    pub(super) fn forget_dataset_shape(&self, id: &str) {
        self.shapes().remove(id);
    }

    fn shapes(
        &self,
    ) -> std::sync::MutexGuard<'_, std::collections::HashMap<String, (usize, usize)>> {
        // A panic while the lock was held cannot leave a half-written map entry.
        self.dataset_shapes
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }
}

impl Ursa {
    pub async fn create_dataset(&self, upload: NewDataset) -> Result<DatasetMeta, UrsaError> {
        let dataset = upload.validate(self.limits.dataset)?;
        self.store.insert_dataset(&dataset).await?;
        tracing::info!(id = %dataset.meta.id, n_items = dataset.meta.n_items, n_features = dataset.meta.n_features, "dataset created");
        Ok(dataset.meta)
    }

    pub async fn get_dataset(&self, id: &str) -> Result<Dataset, UrsaError> {
        self.store
            .get_dataset(id)
            .await?
            .ok_or_else(|| UrsaError::not_found("dataset", id))
    }

    pub async fn get_dataset_meta(&self, id: &str) -> Result<DatasetMeta, UrsaError> {
        self.store
            .get_dataset_meta(id)
            .await?
            .ok_or_else(|| UrsaError::not_found("dataset", id))
    }

    pub async fn list_datasets(&self, page: PageRequest) -> Result<Page<DatasetMeta>, UrsaError> {
        Ok(self.store.list_datasets(&page).await?)
    }

    pub async fn delete_dataset(&self, id: &str) -> Result<(), UrsaError> {
        self.forget_dataset_shape(id);
        if self.store.delete_dataset(id).await? {
            Ok(())
        } else {
            Err(UrsaError::not_found("dataset", id))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const LIMITS: DatasetLimits = DatasetLimits { max_values: 1000 };

    fn field_of(e: UrsaError) -> String {
        match e {
            UrsaError::InvalidArgument { field, .. } => field,
            other => panic!("expected invalid argument, got {other}"),
        }
    }

    #[test]
    fn ragged_rows_name_the_row() {
        let d = NewDataset {
            features: vec![vec![1.0, 2.0], vec![3.0]],
            ..Default::default()
        };
        assert_eq!(field_of(d.validate(LIMITS).unwrap_err()), "features[1]");
    }

    #[test]
    fn label_count_must_match() {
        let d = NewDataset {
            features: vec![vec![1.0], vec![2.0]],
            labels: Some(vec![Value::from(1)]),
            ..Default::default()
        };
        assert_eq!(field_of(d.validate(LIMITS).unwrap_err()), "labels");
    }

    #[test]
    fn csv_with_label_column() {
        let d = parse_csv(b"a,b,label\n1,2,x\n3,4,y\n", None)
            .unwrap()
            .validate(LIMITS)
            .unwrap();
        assert_eq!(d.meta.feature_names, vec!["a", "b"]);
        assert_eq!(d.features, vec![1.0, 2.0, 3.0, 4.0]);
        assert_eq!(d.labels, Some(vec!["x".to_string(), "y".to_string()]));
    }

    #[test]
    fn csv_nan_is_rejected_with_position() {
        let d = parse_csv(b"a,b\n1,2\nNaN,4\n", None).unwrap();
        assert_eq!(field_of(d.validate(LIMITS).unwrap_err()), "features[1][0]");
    }

    #[test]
    fn malformed_csv_names_the_line() {
        let e = parse_csv(b"a,b\n1,2\n3\n", None).unwrap_err();
        assert!(e.to_string().contains("line: 3"), "{e}");
        let e = parse_csv(b"a,b\n1,zz\n", None).unwrap_err();
        assert!(e.to_string().contains("'zz' is not a number"), "{e}");
    }

    #[test]
    fn too_many_values_rejected() {
        let d = NewDataset {
            features: vec![vec![0.0; 100]; 11],
            ..Default::default()
        };
        assert_eq!(field_of(d.validate(LIMITS).unwrap_err()), "features");
    }
}
