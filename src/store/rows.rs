//! Reading and writing the columns of stored rows, for both databases: feature blobs, JSON
//! columns (refused when they would not read back, read leniently where one damaged value
//! must not hide a set), the model types from their rows, pages from `limit + 1` rows.
//!
//! The two schemas give each column the same meaning and a matching type (TEXT, 64-bit
//! integers, doubles, bytes), so one reader per model type serves both through [`Cols`].

use sqlx::Row;
use sqlx::postgres::PgRow;
use sqlx::sqlite::SqliteRow;

use super::StoreError;
use crate::model::{
    ApiToken, Dataset, DatasetMeta, ImageMetadata, ImageRecord, ImageSetMeta, Job, JobKind, Page,
    RunStatus, Scope, ViewScorerInfo,
};

/// The typed column reads the row codecs need, for a row of either database.
pub(super) trait Cols {
    fn text(&self, col: &str) -> Result<String, sqlx::Error>;
    fn opt_text(&self, col: &str) -> Result<Option<String>, sqlx::Error>;
    fn int(&self, col: &str) -> Result<i64, sqlx::Error>;
    fn opt_int(&self, col: &str) -> Result<Option<i64>, sqlx::Error>;
    fn real(&self, col: &str) -> Result<f64, sqlx::Error>;
}

macro_rules! cols_for {
    ($row:ty) => {
        impl Cols for $row {
            fn text(&self, col: &str) -> Result<String, sqlx::Error> {
                self.try_get(col)
            }
            fn opt_text(&self, col: &str) -> Result<Option<String>, sqlx::Error> {
                self.try_get(col)
            }
            fn int(&self, col: &str) -> Result<i64, sqlx::Error> {
                self.try_get(col)
            }
            fn opt_int(&self, col: &str) -> Result<Option<i64>, sqlx::Error> {
                self.try_get(col)
            }
            fn real(&self, col: &str) -> Result<f64, sqlx::Error> {
                self.try_get(col)
            }
        }
    };
}
cols_for!(SqliteRow);
cols_for!(PgRow);

pub(super) fn features_to_blob(values: &[f64]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

pub(super) fn blob_to_features(blob: &[u8]) -> Result<Vec<f64>, StoreError> {
    if !blob.len().is_multiple_of(8) {
        return Err(StoreError::Corrupt(format!(
            "feature blob of {} bytes",
            blob.len()
        )));
    }
    Ok(blob
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
        .collect())
}

pub(super) fn json<T: serde::de::DeserializeOwned>(
    text: &str,
    what: &str,
) -> Result<T, StoreError> {
    serde_json::from_str(text).map_err(|e| StoreError::Corrupt(format!("{what}: {e}")))
}

pub(super) fn optional_json<T: serde::de::DeserializeOwned>(
    text: Option<String>,
    what: &str,
) -> Result<Option<T>, StoreError> {
    text.map(|t| json(&t, what)).transpose()
}

/// The JSON text of `value`, refused unless it reads back as a `T`: JSON has no NaN or
/// infinity (serde writes them as `null`), so a value that would be stored but could never be
/// read again fails here, before the transaction commits, instead of failing every later read.
pub(super) fn stored_json<T: serde::Serialize + serde::de::DeserializeOwned>(
    value: &T,
    what: &str,
) -> Result<String, StoreError> {
    let text = serde_json::to_string(value)
        .map_err(|e| StoreError::Corrupt(format!("{what} cannot be stored: {e}")))?;
    serde_json::from_str::<T>(&text)
        .map_err(|e| StoreError::Corrupt(format!("{what} would not read back once stored: {e}")))?;
    Ok(text)
}

/// An optional part of a row (a picture's view angles) read leniently: a value that no longer
/// decodes is dropped with a warning, so that one damaged row never makes its whole set
/// unreadable.
pub(super) fn lenient_json<T: serde::de::DeserializeOwned>(
    text: Option<String>,
    what: &str,
) -> Option<T> {
    let text = text?;
    match serde_json::from_str(&text) {
        Ok(v) => Some(v),
        Err(e) => {
            tracing::warn!("{what}: stored value {text:?} does not decode ({e}); read as absent");
            None
        }
    }
}

pub(super) fn meta_from_row(row: &impl Cols) -> Result<DatasetMeta, StoreError> {
    Ok(DatasetMeta {
        id: row.text("id")?,
        name: row.text("name")?,
        n_items: row.int("n_items")? as usize,
        n_features: row.int("n_features")? as usize,
        feature_names: json(&row.text("feature_names")?, "feature_names")?,
        has_labels: row.opt_text("labels")?.is_some(),
        created_at: row.text("created_at")?,
    })
}

/// Turns `limit + 1` fetched rows into a page: the extra row only says there is more.
pub(super) fn into_page<T>(mut rows: Vec<(i64, T)>, limit: usize) -> Page<T> {
    let more = rows.len() > limit;
    rows.truncate(limit);
    let next_page_token = if more {
        rows.last().map(|(seq, _)| seq.to_string())
    } else {
        None
    };
    Page {
        items: rows.into_iter().map(|(_, t)| t).collect(),
        next_page_token,
    }
}

pub(super) fn image_set_from_row(row: &impl Cols) -> Result<ImageSetMeta, StoreError> {
    Ok(ImageSetMeta {
        id: row.text("id")?,
        name: row.text("name")?,
        n_images: row.int("n_images")? as usize,
        created_at: row.text("created_at")?,
    })
}

pub(super) fn image_from_row(row: &impl Cols) -> Result<ImageRecord, StoreError> {
    Ok(ImageRecord {
        id: row.text("id")?,
        image_set_id: row.text("image_set_id")?,
        position: row.int("position")? as usize,
        file_name: row.text("file_name")?,
        sha256: row.text("sha256")?,
        format: row.text("format")?,
        width: row.int("width")? as u32,
        height: row.int("height")? as u32,
        bytes: row.int("bytes")? as usize,
        metadata: ImageMetadata {
            object_id: row.opt_text("object_id")?,
            view: lenient_json(row.opt_text("view")?, "view of an image"),
            scene: row.opt_text("scene")?,
            condition: row.opt_text("condition")?,
            label: row.opt_text("label")?,
            sample_id: row.opt_int("sample_id")?.map(|s| s as u64),
            camera: row.opt_text("camera")?,
            kind: row.opt_text("kind")?,
        },
    })
}

/// `name, kind, model, summary, created_at` of a `view_scorers` row.
pub(super) type ViewScorerRow = (String, String, String, String, String);

pub(super) fn view_scorer_info(
    (name, kind, model, summary, created_at): ViewScorerRow,
) -> Result<ViewScorerInfo, StoreError> {
    Ok(ViewScorerInfo {
        name,
        kind,
        model,
        summary: json(&summary, "view scorer")?,
        created_at,
    })
}

pub(super) fn job_kind(kind: &str) -> Result<JobKind, StoreError> {
    JobKind::parse(kind).ok_or_else(|| StoreError::Corrupt(format!("job kind {kind}")))
}

pub(super) fn run_status(status: &str) -> Result<RunStatus, StoreError> {
    RunStatus::parse(status).ok_or_else(|| StoreError::Corrupt(format!("job status {status}")))
}

pub(super) fn job_from_row(row: &impl Cols) -> Result<Job, StoreError> {
    let status = row.text("status")?;
    let params = row.text("params")?;
    let result = row.opt_text("result")?;
    let kind = row.text("kind")?;
    Ok(Job {
        id: row.text("id")?,
        kind: job_kind(&kind)?,
        status: run_status(&status)?,
        params: json(&params, "job params")?,
        result: result.map(|r| json(&r, "job result")).transpose()?,
        error: row.opt_text("error")?,
        progress: row.real("progress")?,
        message: row.text("message")?,
        cancel_requested: row.int("cancel_requested")? != 0,
        attempts: row.int("attempts")? as u32,
        created_at: row.text("created_at")?,
        started_at: row.opt_text("started_at")?,
        finished_at: row.opt_text("finished_at")?,
        request_id: row.opt_text("request_id")?,
        parent_id: row.opt_text("parent_id")?,
    })
}

/// The data of a status event: the status, and what else the change says.
pub(super) fn status_event(status: RunStatus, extra: serde_json::Value) -> serde_json::Value {
    let mut data = serde_json::json!({"status": status.as_str()});
    if let (Some(d), serde_json::Value::Object(e)) = (data.as_object_mut(), extra) {
        d.extend(e);
    }
    data
}

pub(super) fn token(row: &impl Cols) -> Result<ApiToken, StoreError> {
    let scope = row.text("scope")?;
    Ok(ApiToken {
        id: row.text("id")?,
        name: row.text("name")?,
        scope: Scope::parse(&scope)
            .ok_or_else(|| StoreError::Corrupt(format!("token scope '{scope}'")))?,
        created_at: row.text("created_at")?,
    })
}

/// A dataset from its metadata and its stored columns, its features checked against its
/// shape.
pub(super) fn dataset_from_parts(
    meta: DatasetMeta,
    blob: &[u8],
    labels: Option<String>,
    object_ids: Option<String>,
) -> Result<Dataset, StoreError> {
    let features = blob_to_features(blob)?;
    if features.len() != meta.n_items * meta.n_features {
        return Err(StoreError::Corrupt(format!(
            "dataset {}: {} values for {} x {}",
            meta.id,
            features.len(),
            meta.n_items,
            meta.n_features
        )));
    }
    Ok(Dataset {
        labels: optional_json(labels, "labels")?,
        object_ids: optional_json(object_ids, "object_ids")?,
        features,
        meta,
    })
}

/// `images` with positions continuing a set of `base` pictures.
pub(super) fn placed_after(images: &[ImageRecord], base: usize) -> Vec<ImageRecord> {
    images
        .iter()
        .enumerate()
        .map(|(i, im)| ImageRecord {
            position: base + i,
            ..im.clone()
        })
        .collect()
}

/// A page of documents stored as JSON text, from `limit + 1` `(seq, text)` rows.
pub(super) fn json_page<T: serde::de::DeserializeOwned>(
    rows: Vec<(i64, String)>,
    limit: usize,
    what: &str,
) -> Result<Page<T>, StoreError> {
    let rows = rows
        .into_iter()
        .map(|(seq, t)| Ok((seq, json(&t, what)?)))
        .collect::<Result<Vec<_>, StoreError>>()?;
    Ok(into_page(rows, limit))
}

/// A feature-cache vector as stored: little-endian f32.
pub(super) fn vector_to_blob(vector: &[f32]) -> Vec<u8> {
    vector.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// A cached vector of `dim` values read back, refused when its bytes do not match.
pub(super) fn cached_vector(hash: &str, dim: i64, data: &[u8]) -> Result<Vec<f32>, StoreError> {
    if data.len() as i64 != dim * 4 {
        return Err(StoreError::Corrupt(format!("cached features of {hash}")));
    }
    Ok(data
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect())
}
