//! PostgreSQL implementation of [`Store`], for replicated deployments (issue 21): any number
//! of API and worker processes over one database.
//!
//! One pool of connections; each method is one statement or one transaction, as in the
//! SQLite store. What differs is concurrency: PostgreSQL has many writers, so the statements
//! that SQLite's single writer serialises take row locks here (`append_images` updates the
//! set's row first, job events are numbered under the job's row, claims skip locked rows;
//! see `postgres_jobs`). Queries are checked at run time, like the SQLite store's, so that
//! building needs no database.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;

use async_trait::async_trait;
use sqlx::pool::PoolConnection;
use sqlx::postgres::{PgConnectOptions, PgListener, PgPool, PgPoolOptions, PgRow};
use sqlx::{Postgres, Row};

use super::rows::*;
use super::{PoolState, RunFilter, Store, StoreError};
use crate::model::{
    ClusteringRun, Dataset, DatasetMeta, ImageRecord, ImageSetMeta, Page, PageRequest,
    SortingSession, ViewScorerInfo,
};

static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("./migrations/postgres");

/// The channel on which job changes are announced (`NOTIFY ursa_jobs, '<job id>'`).
pub(super) const JOB_CHANNEL: &str = "ursa_jobs";
/// Payload prefix of an announced event of a job's log (`e:<job id>`).
pub(super) const EVENT_PREFIX: &str = "e:";

pub struct PgStore {
    pub(super) pool: PgPool,
    /// Woken when any process announces a job change: idle workers look at the queue at once
    /// instead of at their next poll. A hint only: a notification lost while the listener
    /// reconnects delays nothing by more than the poll interval.
    wake: Arc<tokio::sync::Notify>,
    /// Woken when any process appends an event to a job's log (or changes a job): watchers
    /// read the log at once instead of at their next poll. A hint, as `wake`.
    events: Arc<tokio::sync::Notify>,
    listener: tokio::task::JoinHandle<()>,
}

impl PgStore {
    /// A connection of the pool, its wait recorded ([`super::pool_wait`]).
    pub(super) async fn connection(&self) -> Result<PoolConnection<Postgres>, sqlx::Error> {
        super::pool_wait::connection(&self.pool, "postgres").await
    }

    /// A transaction on a connection of the pool, its wait recorded.
    pub(super) async fn transaction(
        &self,
    ) -> Result<sqlx::Transaction<'static, Postgres>, sqlx::Error> {
        super::pool_wait::transaction(&self.pool, "postgres").await
    }

    /// Connects to `url` (`postgres://user@host/db`), applies pending migrations (under
    /// sqlx's advisory lock, so replicas starting together migrate once) and starts
    /// listening for job changes.
    pub async fn open(url: &str, max_connections: u32) -> Result<PgStore, StoreError> {
        let options: PgConnectOptions = url.parse()?;
        let pool = PgPoolOptions::new()
            .max_connections(max_connections.max(2))
            .acquire_timeout(Duration::from_secs(10))
            .connect_with(options)
            .await?;
        MIGRATOR.run(&pool).await?;
        let wake = Arc::new(tokio::sync::Notify::new());
        let events = Arc::new(tokio::sync::Notify::new());
        let listener = tokio::spawn(listen(pool.clone(), wake.clone(), events.clone()));
        Ok(PgStore {
            pool,
            wake,
            events,
            listener,
        })
    }

    async fn page_of<T>(
        &self,
        sql: &'static str,
        page: &PageRequest,
        row: fn(&PgRow) -> Result<T, StoreError>,
    ) -> Result<Page<T>, StoreError> {
        let rows = sqlx::query(sql)
            .bind(page.after.unwrap_or(i64::MAX))
            .bind(page.limit as i64 + 1)
            .fetch_all(&mut *self.connection().await?)
            .await?;
        let rows = rows
            .iter()
            .map(|r| Ok((r.try_get::<i64, _>("seq")?, row(r)?)))
            .collect::<Result<Vec<_>, StoreError>>()?;
        Ok(into_page(rows, page.limit))
    }
}

/// Listens on [`JOB_CHANNEL`] for as long as the store lives, reconnecting after errors.
async fn listen(pool: PgPool, wake: Arc<tokio::sync::Notify>, events: Arc<tokio::sync::Notify>) {
    loop {
        let mut listener = match PgListener::connect_with(&pool).await {
            Ok(l) => l,
            Err(e) => {
                tracing::warn!(error = %e, "cannot listen for job changes; retrying");
                tokio::time::sleep(Duration::from_secs(1)).await;
                continue;
            }
        };
        if let Err(e) = listener.listen(JOB_CHANNEL).await {
            tracing::warn!(error = %e, "cannot listen for job changes; retrying");
            tokio::time::sleep(Duration::from_secs(1)).await;
            continue;
        }
        loop {
            match listener.recv().await {
                Ok(n) => {
                    events.notify_waiters();
                    if !n.payload().starts_with(EVENT_PREFIX) {
                        wake.notify_waiters();
                    }
                }
                Err(e) => {
                    // Notifications sent meanwhile are lost: wake everyone to re-read.
                    tracing::debug!(error = %e, "job listener lost its connection");
                    wake.notify_waiters();
                    events.notify_waiters();
                    break;
                }
            }
        }
        if pool.is_closed() {
            return;
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

/// Inserts image records inside an open transaction.
async fn insert_images(
    tx: &mut sqlx::PgConnection,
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
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14, $15, $16, $17)",
        )
        .bind(&im.id)
        .bind(&im.image_set_id)
        .bind(im.position as i64)
        .bind(&im.file_name)
        .bind(&im.sha256)
        .bind(&im.format)
        .bind(i64::from(im.width))
        .bind(i64::from(im.height))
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
impl Store for PgStore {
    async fn ready(&self) -> Result<(), StoreError> {
        let applied: i64 =
            sqlx::query_scalar("SELECT COUNT(*) FROM _sqlx_migrations WHERE success")
                .fetch_one(&mut *self.connection().await?)
                .await?;
        if (applied as usize) < MIGRATOR.iter().count() {
            return Err(StoreError::Corrupt("migrations are not all applied".into()));
        }
        Ok(())
    }

    async fn pool_state(&self) -> Vec<PoolState> {
        let (idle, open) = (self.pool.num_idle() as u32, self.pool.size());
        let started = std::time::Instant::now();
        let acquire_seconds =
            match tokio::time::timeout(Duration::from_secs(1), self.pool.acquire()).await {
                Ok(Ok(_connection)) => Some(started.elapsed().as_secs_f64()),
                Ok(Err(_)) | Err(_) => None,
            };
        vec![PoolState {
            pool: "postgres",
            idle,
            open,
            acquire_seconds,
        }]
    }

    fn job_signal(&self) -> Option<Arc<tokio::sync::Notify>> {
        Some(self.wake.clone())
    }

    fn job_events_signal(&self) -> Option<Arc<tokio::sync::Notify>> {
        Some(self.events.clone())
    }

    async fn close(&self) {
        self.listener.abort();
        self.pool.close().await;
    }

    async fn insert_dataset(&self, d: &Dataset) -> Result<(), StoreError> {
        let to_json = |v: &Vec<String>| serde_json::to_string(v).expect("strings serialise");
        sqlx::query(
            "INSERT INTO datasets (id, name, n_items, n_features, feature_names, labels, object_ids, features, created_at)
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9)",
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
        .execute(&mut *self.connection().await?)
        .await?;
        Ok(())
    }

    async fn get_dataset(&self, id: &str) -> Result<Option<Dataset>, StoreError> {
        let row = sqlx::query(
            "SELECT seq, id, name, n_items, n_features, feature_names, labels, object_ids, features, created_at
             FROM datasets WHERE id = $1",
        )
        .bind(id)
        .fetch_optional(&mut *self.connection().await?)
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
            "SELECT seq, id, name, n_items, n_features, feature_names, labels, created_at FROM datasets WHERE id = $1",
        )
        .bind(id)
        .fetch_optional(&mut *self.connection().await?)
        .await?;
        row.as_ref().map(meta_from_row).transpose()
    }

    async fn list_datasets(&self, page: &PageRequest) -> Result<Page<DatasetMeta>, StoreError> {
        self.page_of(
            "SELECT seq, id, name, n_items, n_features, feature_names, labels, created_at
             FROM datasets WHERE seq < $1 ORDER BY seq DESC LIMIT $2",
            page,
            meta_from_row,
        )
        .await
    }

    async fn delete_dataset(&self, id: &str) -> Result<bool, StoreError> {
        let done = sqlx::query("DELETE FROM datasets WHERE id = $1")
            .bind(id)
            .execute(&mut *self.connection().await?)
            .await?;
        Ok(done.rows_affected() > 0)
    }

    async fn insert_run(&self, run: &ClusteringRun) -> Result<(), StoreError> {
        let params = stored_json(&run.params, &format!("parameters of run {}", run.id))?;
        let result = stored_json(run, &format!("run {}", run.id))?;
        sqlx::query(
            "INSERT INTO runs (id, dataset_id, image_set_id, algorithm, k, status, params, result, created_at)
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9)",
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
        .execute(&mut *self.connection().await?)
        .await?;
        Ok(())
    }

    async fn get_run(&self, id: &str) -> Result<Option<ClusteringRun>, StoreError> {
        let text: Option<String> = sqlx::query_scalar("SELECT result FROM runs WHERE id = $1")
            .bind(id)
            .fetch_optional(&mut *self.connection().await?)
            .await?;
        text.map(|t| json(&t, "run")).transpose()
    }

    async fn insert_image_set(
        &self,
        set: &ImageSetMeta,
        images: &[ImageRecord],
    ) -> Result<(), StoreError> {
        let mut tx = self.transaction().await?;
        sqlx::query(
            "INSERT INTO image_sets (id, name, n_images, created_at) VALUES ($1, $2, $3, $4)",
        )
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
        let mut tx = self.transaction().await?;
        // The update locks the set's row until commit: concurrent appends to one set (from
        // any replica) take their positions one after the other.
        let updated: Option<i64> = sqlx::query_scalar(
            "UPDATE image_sets SET n_images = n_images + $1 WHERE id = $2 RETURNING n_images",
        )
        .bind(images.len() as i64)
        .bind(set_id)
        .fetch_optional(&mut *tx)
        .await?;
        let Some(count) = updated else {
            return Ok(None);
        };
        let placed = placed_after(images, count as usize - images.len());
        insert_images(&mut tx, &placed).await?;
        tx.commit().await?;
        Ok(Some(count as usize))
    }

    async fn get_image_set(&self, id: &str) -> Result<Option<ImageSetMeta>, StoreError> {
        let row =
            sqlx::query("SELECT id, name, n_images, created_at FROM image_sets WHERE id = $1")
                .bind(id)
                .fetch_optional(&mut *self.connection().await?)
                .await?;
        row.as_ref().map(image_set_from_row).transpose()
    }

    async fn list_image_sets(&self, page: &PageRequest) -> Result<Page<ImageSetMeta>, StoreError> {
        self.page_of(
            "SELECT seq, id, name, n_images, created_at FROM image_sets WHERE seq < $1
             ORDER BY seq DESC LIMIT $2",
            page,
            image_set_from_row,
        )
        .await
    }

    async fn list_images(&self, set_id: &str) -> Result<Vec<ImageRecord>, StoreError> {
        let rows = sqlx::query("SELECT * FROM images WHERE image_set_id = $1 ORDER BY position")
            .bind(set_id)
            .fetch_all(&mut *self.connection().await?)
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
            "SELECT * FROM images WHERE image_set_id = $1 AND position >= $2 \
             ORDER BY position LIMIT $3",
        )
        .bind(set_id)
        .bind(i64::try_from(start).unwrap_or(i64::MAX))
        .bind(i64::try_from(limit).unwrap_or(i64::MAX))
        .fetch_all(&mut *self.connection().await?)
        .await?;
        rows.iter().map(image_from_row).collect()
    }

    async fn count_objects(&self, set_id: &str) -> Result<u64, StoreError> {
        let n: i64 = sqlx::query_scalar(
            "SELECT COUNT(DISTINCT object_id) FROM images WHERE image_set_id = $1",
        )
        .bind(set_id)
        .fetch_one(&mut *self.connection().await?)
        .await?;
        Ok(n.max(0) as u64)
    }

    async fn get_image(&self, id: &str) -> Result<Option<ImageRecord>, StoreError> {
        let row = sqlx::query("SELECT * FROM images WHERE id = $1")
            .bind(id)
            .fetch_optional(&mut *self.connection().await?)
            .await?;
        row.as_ref().map(image_from_row).transpose()
    }

    async fn delete_image_set(&self, id: &str) -> Result<bool, StoreError> {
        let done = sqlx::query("DELETE FROM image_sets WHERE id = $1")
            .bind(id)
            .execute(&mut *self.connection().await?)
            .await?;
        Ok(done.rows_affected() > 0)
    }

    async fn list_runs(
        &self,
        filter: &RunFilter,
        page: &PageRequest,
    ) -> Result<Page<ClusteringRun>, StoreError> {
        // PostgreSQL plans `($1::text IS NULL OR dataset_id = $1)` per execution with the
        // generic plan's help no better than SQLite did: one statement per filter here too.
        let (sql, keys): (&'static str, Vec<&str>) =
            match (filter.dataset_id.as_deref(), filter.image_set_id.as_deref()) {
                (None, None) => (
                    "SELECT seq, result FROM runs WHERE seq < $1 ORDER BY seq DESC LIMIT $2",
                    vec![],
                ),
                (Some(d), None) => (
                    "SELECT seq, result FROM runs WHERE dataset_id = $1 AND seq < $2
                     ORDER BY seq DESC LIMIT $3",
                    vec![d],
                ),
                (None, Some(s)) => (
                    "SELECT seq, result FROM runs WHERE image_set_id = $1 AND seq < $2
                     ORDER BY seq DESC LIMIT $3",
                    vec![s],
                ),
                (Some(d), Some(s)) => (
                    "SELECT seq, result FROM runs WHERE dataset_id = $1 AND image_set_id = $2
                     AND seq < $3 ORDER BY seq DESC LIMIT $4",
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
            .fetch_all(&mut *self.connection().await?)
            .await?;
        json_page(rows, page.limit, "run")
    }

    async fn cached_features(
        &self,
        model_key: &str,
        hashes: &[String],
    ) -> Result<HashMap<String, Vec<f32>>, StoreError> {
        // One round trip for the whole batch (a network hop costs more than SQLite's
        // in-process point lookups).
        let rows: Vec<(String, i64, Vec<u8>)> = sqlx::query_as(
            "SELECT sha256, dim, data FROM feature_cache WHERE model_key = $1 AND sha256 = ANY($2)",
        )
        .bind(model_key)
        .bind(hashes)
        .fetch_all(&mut *self.connection().await?)
        .await?;
        rows.into_iter()
            .map(|(hash, dim, data)| Ok((hash.clone(), cached_vector(&hash, dim, &data)?)))
            .collect()
    }

    async fn cache_features(
        &self,
        model_key: &str,
        features: &[(String, Vec<f32>)],
    ) -> Result<(), StoreError> {
        let mut tx = self.transaction().await?;
        let now = crate::model::now_rfc3339();
        for (hash, vector) in features {
            sqlx::query(
                "INSERT INTO feature_cache (sha256, model_key, dim, data, created_at)
                 VALUES ($1, $2, $3, $4, $5)
                 ON CONFLICT (model_key, sha256) DO UPDATE SET dim = excluded.dim,
                   data = excluded.data, created_at = excluded.created_at",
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
             VALUES ($1, $2, $3, $4, $5, $6)
             ON CONFLICT (name) DO UPDATE SET kind = excluded.kind, model = excluded.model,
               summary = excluded.summary, scorer = excluded.scorer,
               created_at = excluded.created_at",
        )
        .bind(&info.name)
        .bind(&info.kind)
        .bind(&info.model)
        .bind(info.summary.to_string())
        .bind(scorer)
        .bind(&info.created_at)
        .execute(&mut *self.connection().await?)
        .await?;
        Ok(())
    }

    async fn get_view_scorer(
        &self,
        name: &str,
    ) -> Result<Option<(ViewScorerInfo, String)>, StoreError> {
        let row: Option<(String, String, String, String, String, String)> = sqlx::query_as(
            "SELECT name, kind, model, summary, created_at, scorer FROM view_scorers WHERE name = $1",
        )
        .bind(name)
        .fetch_optional(&mut *self.connection().await?)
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
            "SELECT name, kind, model, summary, created_at FROM view_scorers WHERE name = $1",
        )
        .bind(name)
        .fetch_optional(&mut *self.connection().await?)
        .await?;
        row.map(view_scorer_info).transpose()
    }

    async fn list_view_scorers(&self) -> Result<Vec<ViewScorerInfo>, StoreError> {
        let rows: Vec<ViewScorerRow> = sqlx::query_as(
            "SELECT name, kind, model, summary, created_at FROM view_scorers ORDER BY name",
        )
        .fetch_all(&mut *self.connection().await?)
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
            "INSERT INTO job_checkpoints (job_id, key, value) VALUES ($1, $2, $3)
             ON CONFLICT (job_id, key) DO UPDATE SET value = excluded.value",
        )
        .bind(job_id)
        .bind(key)
        .bind(value)
        .execute(&mut *self.connection().await?)
        .await?;
        Ok(())
    }

    async fn load_checkpoint(&self, job_id: &str, key: &str) -> Result<Option<String>, StoreError> {
        Ok(
            sqlx::query_scalar("SELECT value FROM job_checkpoints WHERE job_id = $1 AND key = $2")
                .bind(job_id)
                .bind(key)
                .fetch_optional(&mut *self.connection().await?)
                .await?,
        )
    }

    async fn insert_sorting_session(&self, s: &SortingSession) -> Result<(), StoreError> {
        let result = stored_json(s, &format!("sorting session {}", s.id))?;
        sqlx::query(
            "INSERT INTO sorting_sessions (id, image_set_id, method, params, result, created_at)
             VALUES ($1, $2, $3, $4, $5, $6)",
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
        .execute(&mut *self.connection().await?)
        .await?;
        Ok(())
    }

    async fn get_sorting_session(&self, id: &str) -> Result<Option<SortingSession>, StoreError> {
        let text: Option<String> =
            sqlx::query_scalar("SELECT result FROM sorting_sessions WHERE id = $1")
                .bind(id)
                .fetch_optional(&mut *self.connection().await?)
                .await?;
        text.map(|t| json(&t, "sorting session")).transpose()
    }

    async fn list_sorting_sessions(
        &self,
        image_set_id: Option<&str>,
        page: &PageRequest,
    ) -> Result<Page<SortingSession>, StoreError> {
        let query = match image_set_id {
            None => sqlx::query_as(
                "SELECT seq, result FROM sorting_sessions WHERE seq < $1
                 ORDER BY seq DESC LIMIT $2",
            ),
            Some(set) => sqlx::query_as(
                "SELECT seq, result FROM sorting_sessions WHERE image_set_id = $1 AND seq < $2
                 ORDER BY seq DESC LIMIT $3",
            )
            .bind(set),
        };
        let rows: Vec<(i64, String)> = query
            .bind(page.after.unwrap_or(i64::MAX))
            .bind(page.limit as i64 + 1)
            .fetch_all(&mut *self.connection().await?)
            .await?;
        json_page(rows, page.limit, "sorting session")
    }
}
