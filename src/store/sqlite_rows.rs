//! Reading and writing the columns of SQLite rows: feature blobs, JSON columns (refused
//! when they would not read back, read leniently where one damaged value must not hide a
//! set), the model types from their rows, pages from `limit + 1` rows.

use sqlx::Row;
use sqlx::sqlite::SqliteRow;

use super::StoreError;
use crate::model::{DatasetMeta, ImageMetadata, ImageRecord, ImageSetMeta, Page, ViewScorerInfo};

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

pub(super) fn meta_from_row(row: &SqliteRow) -> Result<DatasetMeta, StoreError> {
    Ok(DatasetMeta {
        id: row.try_get("id")?,
        name: row.try_get("name")?,
        n_items: row.try_get::<i64, _>("n_items")? as usize,
        n_features: row.try_get::<i64, _>("n_features")? as usize,
        feature_names: json(&row.try_get::<String, _>("feature_names")?, "feature_names")?,
        has_labels: row.try_get::<Option<String>, _>("labels")?.is_some(),
        created_at: row.try_get("created_at")?,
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

pub(super) fn image_set_from_row(row: &SqliteRow) -> Result<ImageSetMeta, StoreError> {
    Ok(ImageSetMeta {
        id: row.try_get("id")?,
        name: row.try_get("name")?,
        n_images: row.try_get::<i64, _>("n_images")? as usize,
        created_at: row.try_get("created_at")?,
    })
}

pub(super) fn image_from_row(row: &SqliteRow) -> Result<ImageRecord, StoreError> {
    Ok(ImageRecord {
        id: row.try_get("id")?,
        image_set_id: row.try_get("image_set_id")?,
        position: row.try_get::<i64, _>("position")? as usize,
        file_name: row.try_get("file_name")?,
        sha256: row.try_get("sha256")?,
        format: row.try_get("format")?,
        width: row.try_get::<i64, _>("width")? as u32,
        height: row.try_get::<i64, _>("height")? as u32,
        bytes: row.try_get::<i64, _>("bytes")? as usize,
        metadata: ImageMetadata {
            object_id: row.try_get("object_id")?,
            view: lenient_json(row.try_get("view")?, "view of an image"),
            scene: row.try_get("scene")?,
            condition: row.try_get("condition")?,
            label: row.try_get("label")?,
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
