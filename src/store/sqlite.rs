//! SQLite implementation of [`Store`].
//!
//! One writer connection and a small reader pool over a WAL database: SQLite allows one
//! writer at a time, and funnelling writes through one connection avoids "database is locked"
//! under concurrent requests, while WAL lets reads proceed during a write.

use std::path::Path;
use std::str::FromStr;
use std::time::Duration;

use async_trait::async_trait;
use sqlx::pool::PoolConnection;
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteRow,
    SqliteSynchronous,
};
use sqlx::{Row, Sqlite};

use std::collections::HashMap;

use super::rows::*;
use super::{RunFilter, Store, StoreError};
use crate::model::{
    ClusteringRun, Dataset, DatasetMeta, ImageRecord, ImageSetMeta, Page, PageRequest,
    SortingSession, ViewScorerInfo,
};

static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("./migrations");

pub struct SqliteStore {
    pub(super) writer: SqlitePool,
    pub(super) reader: SqlitePool,
}

impl SqliteStore {
    /// A reader connection, its wait recorded ([`super::pool_wait`]).
    pub(super) async fn read(&self) -> Result<PoolConnection<Sqlite>, sqlx::Error> {
        super::pool_wait::connection(&self.reader, "reader").await
    }

    /// The writer connection, its wait recorded.
    pub(super) async fn write(&self) -> Result<PoolConnection<Sqlite>, sqlx::Error> {
        super::pool_wait::connection(&self.writer, "writer").await
    }

    /// A transaction on the writer connection, its wait recorded.
    pub(super) async fn write_transaction(
        &self,
    ) -> Result<sqlx::Transaction<'static, Sqlite>, sqlx::Error> {
        super::pool_wait::transaction(&self.writer, "writer").await
    }

    /// Opens (creating if needed) the database file and applies pending migrations.
    pub async fn open(path: &Path) -> Result<SqliteStore, StoreError> {
        let options = SqliteConnectOptions::from_str("sqlite://")?
            .filename(path)
            .create_if_missing(true)
            // busy_timeout must be in place before the journal-mode switch takes a lock.
            .busy_timeout(Duration::from_secs(10))
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Normal)
            .foreign_keys(true);
        let writer = SqlitePoolOptions::new()
            .max_connections(1)
            .connect_with(options.clone())
            .await?;
        MIGRATOR.run(&writer).await?;
        let reader = SqlitePoolOptions::new()
            .max_connections(4)
            .connect_with(options.read_only(true))
            .await?;
        Ok(SqliteStore { writer, reader })
    }

    /// One page of a listing. `sql` selects `seq` plus what `row` reads, and takes two
    /// parameters: the `seq` to stay below and the row limit.
    async fn page_of<T>(
        &self,
        sql: &'static str,
        page: &PageRequest,
        row: fn(&SqliteRow) -> Result<T, StoreError>,
    ) -> Result<Page<T>, StoreError> {
        let rows = sqlx::query(sql)
            .bind(page.after.unwrap_or(i64::MAX))
            .bind(page.limit as i64 + 1)
            .fetch_all(&mut *self.read().await?)
            .await?;
        let rows = rows
            .iter()
            .map(|r| Ok((r.try_get::<i64, _>("seq")?, row(r)?)))
            .collect::<Result<Vec<_>, StoreError>>()?;
        Ok(into_page(rows, page.limit))
    }
}

/// Inserts image records inside an open transaction.
async fn insert_images(
    tx: &mut sqlx::SqliteConnection,
    images: &[ImageRecord],
) -> Result<(), StoreError> {
    for im in images {
        let view = im
            .metadata
            .view
            .as_ref()
            .map(|v| stored_json(v, &format!("view of {}", im.file_name)))
            .transpose()?;
        sqlx::query(
            "INSERT INTO images (id, image_set_id, position, file_name, sha256, format, width, height, bytes,
                                 object_id, view, scene, condition, label, sample_id, camera, kind)
             VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(&im.id)
        .bind(&im.image_set_id)
        .bind(im.position as i64)
        .bind(&im.file_name)
        .bind(&im.sha256)
        .bind(&im.format)
        .bind(im.width as i64)
        .bind(im.height as i64)
        .bind(im.bytes as i64)
        .bind(&im.metadata.object_id)
        .bind(view)
        .bind(&im.metadata.scene)
        .bind(&im.metadata.condition)
        .bind(&im.metadata.label)
        .bind(im.metadata.sample_id.map(|s| s as i64))
        .bind(&im.metadata.camera)
        .bind(&im.metadata.kind)
        .execute(&mut *tx)
        .await?;
    }
    Ok(())
}

#[async_trait]
impl Store for SqliteStore {
    async fn ready(&self) -> Result<(), StoreError> {
        let applied: i64 =
            sqlx::query_scalar("SELECT COUNT(*) FROM _sqlx_migrations WHERE success = 1")
                .fetch_one(&mut *self.read().await?)
                .await?;
        if (applied as usize) < MIGRATOR.iter().count() {
            return Err(StoreError::Corrupt("migrations are not all applied".into()));
        }
        Ok(())
    }

    async fn pool_state(&self) -> Vec<super::PoolState> {
        let mut out = Vec::with_capacity(2);
        for (pool, p) in [("writer", &self.writer), ("reader", &self.reader)] {
            let (idle, open) = (p.num_idle() as u32, p.size());
            let started = std::time::Instant::now();
            // Taken and given back at once: the one writer connection is held for the
            // microseconds of the acquire only.
            let acquire_seconds =
                match tokio::time::timeout(std::time::Duration::from_secs(1), p.acquire()).await {
                    Ok(Ok(_connection)) => Some(started.elapsed().as_secs_f64()),
                    Ok(Err(_)) | Err(_) => None,
                };
            out.push(super::PoolState {
                pool,
                idle,
                open,
                acquire_seconds,
            });
        }
        out
    }

    async fn close(&self) {
        self.writer.close().await;
        self.reader.close().await;
    }

    async fn insert_dataset(&self, d: &Dataset) -> Result<(), StoreError> {
        let to_json = |v: &Vec<String>| serde_json::to_string(v).expect("strings serialise");
        sqlx::query(
            "INSERT INTO datasets (id, name, n_items, n_features, feature_names, labels, object_ids, features, created_at)
             VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(&d.meta.id)
        .bind(&d.meta.name)
        .bind(d.meta.n_items as i64)
        .bind(d.meta.n_features as i64)
        .bind(to_json(&d.meta.feature_names))
        .bind(d.labels.as_ref().map(to_json))
        .bind(d.object_ids.as_ref().map(to_json))
        .bind(features_to_blob(&d.features))
        .bind(&d.meta.created_at)
        .execute(&mut *self.write().await?)
        .await?;
        Ok(())
    }

    async fn get_dataset(&self, id: &str) -> Result<Option<Dataset>, StoreError> {
        let row = sqlx::query(
            "SELECT seq, id, name, n_items, n_features, feature_names, labels, object_ids, features, created_at
             FROM datasets WHERE id = ?",
        )
        .bind(id)
        .fetch_optional(&mut *self.read().await?)
        .await?;
        let Some(row) = row else { return Ok(None) };
        dataset_from_parts(
            meta_from_row(&row)?,
            &row.try_get::<Vec<u8>, _>("features")?,
            row.try_get("labels")?,
            row.try_get("object_ids")?,
        )
        .map(Some)
    }

    async fn get_dataset_meta(&self, id: &str) -> Result<Option<DatasetMeta>, StoreError> {
        let row = sqlx::query(
            "SELECT seq, id, name, n_items, n_features, feature_names, labels, created_at FROM datasets WHERE id = ?",
        )
            .bind(id)
            .fetch_optional(&mut *self.read().await?)
            .await?;
        row.as_ref().map(meta_from_row).transpose()
    }

    async fn list_datasets(&self, page: &PageRequest) -> Result<Page<DatasetMeta>, StoreError> {
        self.page_of(
            "SELECT seq, id, name, n_items, n_features, feature_names, labels, created_at
             FROM datasets WHERE seq < ? ORDER BY seq DESC LIMIT ?",
            page,
            meta_from_row,
        )
        .await
    }

    async fn delete_dataset(&self, id: &str) -> Result<bool, StoreError> {
        // Runs go with their dataset through ON DELETE CASCADE, in the same statement.
        let done = sqlx::query("DELETE FROM datasets WHERE id = ?")
            .bind(id)
            .execute(&mut *self.write().await?)
            .await?;
        Ok(done.rows_affected() > 0)
    }

    async fn insert_run(&self, run: &ClusteringRun) -> Result<(), StoreError> {
        let params = stored_json(&run.params, &format!("parameters of run {}", run.id))?;
        let result = stored_json(run, &format!("run {}", run.id))?;
        sqlx::query(
            "INSERT INTO runs (id, dataset_id, image_set_id, algorithm, k, status, params, result, created_at)
             VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(&run.id)
        .bind(&run.dataset_id)
        .bind(&run.image_set_id)
        .bind(&run.algorithm)
        .bind(run.k as i64)
        .bind(run.status.as_str())
        .bind(params)
        .bind(result)
        .bind(&run.created_at)
        .execute(&mut *self.write().await?)
        .await?;
        Ok(())
    }

    async fn get_run(&self, id: &str) -> Result<Option<ClusteringRun>, StoreError> {
        let text: Option<String> = sqlx::query_scalar("SELECT result FROM runs WHERE id = ?")
            .bind(id)
            .fetch_optional(&mut *self.read().await?)
            .await?;
        text.map(|t| json(&t, "run")).transpose()
    }

    async fn insert_image_set(
        &self,
        set: &ImageSetMeta,
        images: &[ImageRecord],
    ) -> Result<(), StoreError> {
        let mut tx = self.write_transaction().await?;
        sqlx::query("INSERT INTO image_sets (id, name, n_images, created_at) VALUES (?, ?, ?, ?)")
            .bind(&set.id)
            .bind(&set.name)
            .bind(set.n_images as i64)
            .bind(&set.created_at)
            .execute(&mut *tx)
            .await?;
        insert_images(&mut tx, images).await?;
        tx.commit().await?;
        Ok(())
    }

    async fn append_images(
        &self,
        set_id: &str,
        images: &[ImageRecord],
    ) -> Result<Option<usize>, StoreError> {
        let mut tx = self.write_transaction().await?;
        let updated: Option<i64> = sqlx::query_scalar(
            "UPDATE image_sets SET n_images = n_images + ? WHERE id = ? RETURNING n_images",
        )
        .bind(images.len() as i64)
        .bind(set_id)
        .fetch_optional(&mut *tx)
        .await?;
        let Some(count) = updated else {
            return Ok(None);
        };
        // Positions continue the set's, read inside the transaction (one writer connection,
        // so concurrent appends cannot interleave).
        let placed = placed_after(images, count as usize - images.len());
        insert_images(&mut tx, &placed).await?;
        tx.commit().await?;
        Ok(Some(count as usize))
    }

    async fn get_image_set(&self, id: &str) -> Result<Option<ImageSetMeta>, StoreError> {
        let row = sqlx::query("SELECT id, name, n_images, created_at FROM image_sets WHERE id = ?")
            .bind(id)
            .fetch_optional(&mut *self.read().await?)
            .await?;
        row.as_ref().map(image_set_from_row).transpose()
    }

    async fn list_image_sets(&self, page: &PageRequest) -> Result<Page<ImageSetMeta>, StoreError> {
        self.page_of(
            "SELECT seq, id, name, n_images, created_at FROM image_sets WHERE seq < ? ORDER BY seq DESC LIMIT ?",
            page,
            image_set_from_row,
        )
        .await
    }

    async fn list_images(&self, set_id: &str) -> Result<Vec<ImageRecord>, StoreError> {
        let rows = sqlx::query("SELECT * FROM images WHERE image_set_id = ? ORDER BY position")
            .bind(set_id)
            .fetch_all(&mut *self.read().await?)
            .await?;
        rows.iter().map(image_from_row).collect()
    }

    async fn list_images_range(
        &self,
        set_id: &str,
        start: usize,
        limit: usize,
    ) -> Result<Vec<ImageRecord>, StoreError> {
        let rows = sqlx::query(
            "SELECT * FROM images WHERE image_set_id = ? AND position >= ? \
             ORDER BY position LIMIT ?",
        )
        .bind(set_id)
        .bind(i64::try_from(start).unwrap_or(i64::MAX))
        .bind(i64::try_from(limit).unwrap_or(i64::MAX))
        .fetch_all(&mut *self.read().await?)
        .await?;
        rows.iter().map(image_from_row).collect()
    }

    async fn count_objects(&self, set_id: &str) -> Result<u64, StoreError> {
        let n: i64 = sqlx::query_scalar(
            "SELECT COUNT(DISTINCT object_id) FROM images WHERE image_set_id = ?",
        )
        .bind(set_id)
        .fetch_one(&mut *self.read().await?)
        .await?;
        Ok(n.max(0) as u64)
    }

    async fn get_image(&self, id: &str) -> Result<Option<ImageRecord>, StoreError> {
        let row = sqlx::query("SELECT * FROM images WHERE id = ?")
            .bind(id)
            .fetch_optional(&mut *self.read().await?)
            .await?;
        row.as_ref().map(image_from_row).transpose()
    }

    async fn delete_image_set(&self, id: &str) -> Result<bool, StoreError> {
        let done = sqlx::query("DELETE FROM image_sets WHERE id = ?")
            .bind(id)
            .execute(&mut *self.write().await?)
            .await?;
        Ok(done.rows_affected() > 0)
    }

    async fn list_runs(
        &self,
        filter: &RunFilter,
        page: &PageRequest,
    ) -> Result<Page<ClusteringRun>, StoreError> {
        // One statement per filter, each answered by its index (`runs_by_dataset`,
        // `runs_by_image_set`): `(? IS NULL OR dataset_id = ?)` made SQLite walk every run
        // backwards by seq, so listing one dataset's runs grew with the whole table (found
        // profiling the load benchmark, whose second phase ran 1.6x slower for it).
        let (sql, keys): (&'static str, Vec<&str>) =
            match (filter.dataset_id.as_deref(), filter.image_set_id.as_deref()) {
                (None, None) => (
                    "SELECT seq, result FROM runs WHERE seq < ? ORDER BY seq DESC LIMIT ?",
                    vec![],
                ),
                (Some(d), None) => (
                    "SELECT seq, result FROM runs WHERE dataset_id = ? AND seq < ?
                     ORDER BY seq DESC LIMIT ?",
                    vec![d],
                ),
                (None, Some(s)) => (
                    "SELECT seq, result FROM runs WHERE image_set_id = ? AND seq < ?
                     ORDER BY seq DESC LIMIT ?",
                    vec![s],
                ),
                (Some(d), Some(s)) => (
                    "SELECT seq, result FROM runs WHERE dataset_id = ? AND image_set_id = ?
                     AND seq < ? ORDER BY seq DESC LIMIT ?",
                    vec![d, s],
                ),
            };
        let mut query = sqlx::query_as(sql);
        for key in keys {
            query = query.bind(key);
        }
        let rows: Vec<(i64, String)> = query
            .bind(page.after.unwrap_or(i64::MAX))
            .bind(page.limit as i64 + 1)
            .fetch_all(&mut *self.read().await?)
            .await?;
        json_page(rows, page.limit, "run")
    }

    async fn cached_features(
        &self,
        model_key: &str,
        hashes: &[String],
    ) -> Result<HashMap<String, Vec<f32>>, StoreError> {
        let mut found = HashMap::new();
        // One query per picture on the reader pool: an indexed point lookup costs microseconds,
        // and literal SQL stays simple (no dynamically sized IN lists). One connection for all.
        let mut connection = self.read().await?;
        for hash in hashes {
            let row: Option<(i64, Vec<u8>)> = sqlx::query_as(
                "SELECT dim, data FROM feature_cache WHERE model_key = ? AND sha256 = ?",
            )
            .bind(model_key)
            .bind(hash)
            .fetch_optional(&mut *connection)
            .await?;
            if let Some((dim, data)) = row {
                found.insert(hash.clone(), cached_vector(hash, dim, &data)?);
            }
        }
        Ok(found)
    }

    async fn cache_features(
        &self,
        model_key: &str,
        features: &[(String, Vec<f32>)],
    ) -> Result<(), StoreError> {
        let mut tx = self.write_transaction().await?;
        let now = crate::model::now_rfc3339();
        for (hash, vector) in features {
            sqlx::query(
                "INSERT OR REPLACE INTO feature_cache (sha256, model_key, dim, data, created_at)
                 VALUES (?, ?, ?, ?, ?)",
            )
            .bind(hash)
            .bind(model_key)
            .bind(vector.len() as i64)
            .bind(vector_to_blob(vector))
            .bind(&now)
            .execute(&mut *tx)
            .await?;
        }
        tx.commit().await?;
        Ok(())
    }

    async fn put_view_scorer(&self, info: &ViewScorerInfo, scorer: &str) -> Result<(), StoreError> {
        sqlx::query(
            "INSERT INTO view_scorers (name, kind, model, summary, scorer, created_at)
             VALUES (?, ?, ?, ?, ?, ?)
             ON CONFLICT(name) DO UPDATE SET kind = excluded.kind, model = excluded.model,
               summary = excluded.summary, scorer = excluded.scorer,
               created_at = excluded.created_at",
        )
        .bind(&info.name)
        .bind(&info.kind)
        .bind(&info.model)
        .bind(info.summary.to_string())
        .bind(scorer)
        .bind(&info.created_at)
        .execute(&mut *self.write().await?)
        .await?;
        Ok(())
    }

    async fn get_view_scorer(
        &self,
        name: &str,
    ) -> Result<Option<(ViewScorerInfo, String)>, StoreError> {
        let row: Option<(String, String, String, String, String, String)> = sqlx::query_as(
            "SELECT name, kind, model, summary, created_at, scorer FROM view_scorers WHERE name = ?",
        )
        .bind(name)
        .fetch_optional(&mut *self.read().await?)
        .await?;
        row.map(|(name, kind, model, summary, created_at, scorer)| {
            Ok((
                view_scorer_info((name, kind, model, summary, created_at))?,
                scorer,
            ))
        })
        .transpose()
    }

    async fn get_view_scorer_info(&self, name: &str) -> Result<Option<ViewScorerInfo>, StoreError> {
        let row: Option<ViewScorerRow> = sqlx::query_as(
            "SELECT name, kind, model, summary, created_at FROM view_scorers WHERE name = ?",
        )
        .bind(name)
        .fetch_optional(&mut *self.read().await?)
        .await?;
        row.map(view_scorer_info).transpose()
    }

    async fn list_view_scorers(&self) -> Result<Vec<ViewScorerInfo>, StoreError> {
        let rows: Vec<ViewScorerRow> = sqlx::query_as(
            "SELECT name, kind, model, summary, created_at FROM view_scorers ORDER BY name",
        )
        .fetch_all(&mut *self.read().await?)
        .await?;
        rows.into_iter().map(view_scorer_info).collect()
    }

    async fn save_checkpoint(
        &self,
        job_id: &str,
        key: &str,
        value: &str,
    ) -> Result<(), StoreError> {
        sqlx::query(
            "INSERT INTO job_checkpoints (job_id, key, value) VALUES (?, ?, ?)
             ON CONFLICT(job_id, key) DO UPDATE SET value = excluded.value",
        )
        .bind(job_id)
        .bind(key)
        .bind(value)
        .execute(&mut *self.write().await?)
        .await?;
        Ok(())
    }

    async fn load_checkpoint(&self, job_id: &str, key: &str) -> Result<Option<String>, StoreError> {
        Ok(
            sqlx::query_scalar("SELECT value FROM job_checkpoints WHERE job_id = ? AND key = ?")
                .bind(job_id)
                .bind(key)
                .fetch_optional(&mut *self.read().await?)
                .await?,
        )
    }

    async fn insert_sorting_session(&self, s: &SortingSession) -> Result<(), StoreError> {
        let result = stored_json(s, &format!("sorting session {}", s.id))?;
        sqlx::query(
            "INSERT INTO sorting_sessions (id, image_set_id, method, params, result, created_at)
             VALUES (?, ?, ?, ?, ?, ?)",
        )
        .bind(&s.id)
        .bind(&s.image_set_id)
        .bind(&s.method)
        .bind(stored_json(
            &s.params,
            &format!("parameters of session {}", s.id),
        )?)
        .bind(result)
        .bind(&s.created_at)
        .execute(&mut *self.write().await?)
        .await?;
        Ok(())
    }

    async fn get_sorting_session(&self, id: &str) -> Result<Option<SortingSession>, StoreError> {
        let text: Option<String> =
            sqlx::query_scalar("SELECT result FROM sorting_sessions WHERE id = ?")
                .bind(id)
                .fetch_optional(&mut *self.read().await?)
                .await?;
        text.map(|t| json(&t, "sorting session")).transpose()
    }

    async fn list_sorting_sessions(
        &self,
        image_set_id: Option<&str>,
        page: &PageRequest,
    ) -> Result<Page<SortingSession>, StoreError> {
        // One statement per filter, as in `list_runs`.
        let query = match image_set_id {
            None => sqlx::query_as(
                "SELECT seq, result FROM sorting_sessions WHERE seq < ?
                 ORDER BY seq DESC LIMIT ?",
            ),
            Some(set) => sqlx::query_as(
                "SELECT seq, result FROM sorting_sessions WHERE image_set_id = ? AND seq < ?
                 ORDER BY seq DESC LIMIT ?",
            )
            .bind(set),
        };
        let rows: Vec<(i64, String)> = query
            .bind(page.after.unwrap_or(i64::MAX))
            .bind(page.limit as i64 + 1)
            .fetch_all(&mut *self.read().await?)
            .await?;
        json_page(rows, page.limit, "sorting session")
    }
}

#[cfg(test)]
mod tests {
    use crate::model::View;

    #[test]
    fn a_value_that_would_not_read_back_is_refused_before_it_is_stored() {
        let nan = View::Angles {
            theta_deg: f64::NAN,
            phi_deg: 1.0,
            object_azimuth_deg: None,
        };
        let e = super::stored_json(&nan, "view of a.png").unwrap_err();
        assert!(e.to_string().contains("would not read back"), "{e}");
        assert_eq!(super::stored_json(&View::Index(3), "view").unwrap(), "3");
    }

    /// Migration 7 rebuilds the parent table of runs: a database made by the migrations
    /// before it keeps every dataset and every run, and the features now come last.
    #[tokio::test]
    async fn moving_the_features_last_keeps_datasets_and_their_runs() {
        use sqlx::sqlite::{SqliteConnectOptions, SqlitePoolOptions};
        let dir = tempfile::tempdir().unwrap();
        let options = SqliteConnectOptions::new()
            .filename(dir.path().join("old.db"))
            .create_if_missing(true)
            .foreign_keys(true);
        let pool = SqlitePoolOptions::new()
            .max_connections(1)
            .connect_with(options)
            .await
            .unwrap();
        // The migrations before 7, as a database made by an earlier version had them.
        let old = dir.path().join("migrations");
        std::fs::create_dir(&old).unwrap();
        let source = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("migrations");
        for entry in std::fs::read_dir(source).unwrap() {
            let path = entry.unwrap().path();
            let name = path.file_name().unwrap().to_string_lossy().to_string();
            if name.as_str() < "0007" {
                std::fs::copy(&path, old.join(&name)).unwrap();
            }
        }
        let before = sqlx::migrate::Migrator::new(old.as_path()).await.unwrap();
        assert_eq!(before.iter().count(), 6);
        before.run(&pool).await.unwrap();
        for sql in [
            "INSERT INTO datasets (id, name, n_items, n_features, feature_names, features, created_at) \
             VALUES ('d1', 'one', 1, 1, '[\"x\"]', x'0000803f', 'then')",
            "INSERT INTO runs (id, dataset_id, algorithm, k, status, params, result, created_at) \
             VALUES ('r1', 'd1', 'kmeans', 1, 'finished', '{}', '{}', 'then')",
        ] {
            sqlx::query(sql).execute(&pool).await.unwrap();
        }
        super::MIGRATOR.run(&pool).await.unwrap();
        let runs: i64 = sqlx::query_scalar("SELECT count(*) FROM runs WHERE dataset_id = 'd1'")
            .fetch_one(&pool)
            .await
            .unwrap();
        assert_eq!(
            runs, 1,
            "the run outlived the rebuild of its dataset's table"
        );
        let columns: Vec<String> =
            sqlx::query_scalar("SELECT name FROM pragma_table_info('datasets')")
                .fetch_all(&pool)
                .await
                .unwrap();
        assert_eq!(columns.last().map(String::as_str), Some("features"));
        let fk: bool = sqlx::query_scalar("PRAGMA foreign_keys")
            .fetch_one(&pool)
            .await
            .unwrap();
        assert!(fk, "foreign keys are on again after the migration");
        // The cascade still holds on the new table.
        sqlx::query("DELETE FROM datasets WHERE id = 'd1'")
            .execute(&pool)
            .await
            .unwrap();
        let runs: i64 = sqlx::query_scalar("SELECT count(*) FROM runs")
            .fetch_one(&pool)
            .await
            .unwrap();
        assert_eq!(runs, 0);
    }
}
