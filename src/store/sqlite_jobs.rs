//! SQLite implementation of [`JobStore`]: jobs, leases and the event log.
//!
//! Claims are one `UPDATE ... WHERE id = (SELECT ...) RETURNING` on the single writer
//! connection, so two workers (in this process or another sharing the file) never get the
//! same job. Every state change appends its event in the same transaction.

use async_trait::async_trait;
use serde_json::json;
use sqlx::{Row, Sqlite, Transaction};

use super::rows::{into_page, job_from_row, job_kind, json, run_status, status_event};
use super::sqlite::SqliteStore;
use super::{JobFilter, JobStore, LeaseState, StoreError};
use crate::model::{Job, JobEvent, JobKind, Page, PageRequest, RunStatus, now_rfc3339};

/// Appends an event to a job's log; its sequence number follows the job's last one (safe:
/// writes go through one connection, inside the caller's transaction).
async fn append_event(
    tx: &mut Transaction<'_, Sqlite>,
    job_id: &str,
    kind: &str,
    data: serde_json::Value,
) -> Result<(), StoreError> {
    sqlx::query(
        "INSERT INTO job_events (job_id, seq, at, kind, data)
         VALUES (?, (SELECT COALESCE(MAX(seq), 0) + 1 FROM job_events WHERE job_id = ?), ?, ?, ?)",
    )
    .bind(job_id)
    .bind(job_id)
    .bind(now_rfc3339())
    .bind(kind)
    .bind(data.to_string())
    .execute(&mut **tx)
    .await?;
    Ok(())
}

#[async_trait]
impl JobStore for SqliteStore {
    async fn count_jobs(&self) -> Result<Vec<(JobKind, RunStatus, u64)>, StoreError> {
        let rows =
            sqlx::query("SELECT kind, status, COUNT(*) AS n FROM jobs GROUP BY kind, status")
                .fetch_all(&mut *self.read().await?)
                .await?;
        rows.iter()
            .map(|r| {
                let (kind, status): (String, String) = (r.try_get("kind")?, r.try_get("status")?);
                Ok((
                    job_kind(&kind)?,
                    run_status(&status)?,
                    r.try_get::<i64, _>("n")? as u64,
                ))
            })
            .collect()
    }

    async fn insert_job(&self, job: &Job) -> Result<(), StoreError> {
        let mut tx = self.write_transaction().await?;
        sqlx::query(
            "INSERT INTO jobs (id, kind, status, params, progress, message, created_at, request_id,
                               parent_id)
             VALUES (?, ?, ?, ?, 0, '', ?, ?, ?)",
        )
        .bind(&job.id)
        .bind(job.kind.as_str())
        .bind(job.status.as_str())
        .bind(job.params.to_string())
        .bind(&job.created_at)
        .bind(&job.request_id)
        .bind(&job.parent_id)
        .execute(&mut *tx)
        .await?;
        append_event(
            &mut tx,
            &job.id,
            "status",
            status_event(job.status, json!({})),
        )
        .await?;
        tx.commit().await?;
        Ok(())
    }

    async fn get_job(&self, id: &str) -> Result<Option<Job>, StoreError> {
        let row = sqlx::query("SELECT * FROM jobs WHERE id = ?")
            .bind(id)
            .fetch_optional(&mut *self.read().await?)
            .await?;
        row.as_ref().map(job_from_row).transpose()
    }

    async fn list_jobs(
        &self,
        filter: &JobFilter,
        page: &PageRequest,
    ) -> Result<Page<Job>, StoreError> {
        // One statement per filter, each answered by an index (`jobs_by_status`,
        // `jobs_by_kind`), as in the store's `list_runs`.
        let status = filter.status.map(RunStatus::as_str);
        let kind = filter.kind.map(JobKind::as_str);
        let (sql, keys): (&'static str, Vec<&str>) = match (status, kind) {
            (None, None) => (
                "SELECT * FROM jobs WHERE seq < ? ORDER BY seq DESC LIMIT ?",
                vec![],
            ),
            (Some(s), None) => (
                "SELECT * FROM jobs WHERE status = ? AND seq < ? ORDER BY seq DESC LIMIT ?",
                vec![s],
            ),
            (None, Some(k)) => (
                "SELECT * FROM jobs WHERE kind = ? AND seq < ? ORDER BY seq DESC LIMIT ?",
                vec![k],
            ),
            (Some(s), Some(k)) => (
                "SELECT * FROM jobs WHERE status = ? AND kind = ? AND seq < ?
                 ORDER BY seq DESC LIMIT ?",
                vec![s, k],
            ),
        };
        let mut query = sqlx::query(sql);
        for key in keys {
            query = query.bind(key);
        }
        let rows = query
            .bind(page.after.unwrap_or(i64::MAX))
            .bind(page.limit as i64 + 1)
            .fetch_all(&mut *self.read().await?)
            .await?;
        let rows = rows
            .iter()
            .map(|r| Ok((r.try_get::<i64, _>("seq")?, job_from_row(r)?)))
            .collect::<Result<Vec<_>, StoreError>>()?;
        Ok(into_page(rows, page.limit))
    }

    async fn claim_job(
        &self,
        owner: &str,
        now_ms: i64,
        expires_ms: i64,
        max_attempts: u32,
    ) -> Result<Option<Job>, StoreError> {
        let mut tx = self.write_transaction().await?;
        // Orphans whose cancellation was asked for while nobody held them: cancel, not rerun.
        let orphans: Vec<String> = sqlx::query_scalar(
            "UPDATE jobs SET status = 'cancelled', finished_at = ?, lease_owner = NULL
             WHERE status = 'running' AND cancel_requested = 1 AND lease_expires_ms < ?
             RETURNING id",
        )
        .bind(now_rfc3339())
        .bind(now_ms)
        .fetch_all(&mut *tx)
        .await?;
        for id in &orphans {
            append_event(
                &mut tx,
                id,
                "status",
                status_event(RunStatus::Cancelled, json!({})),
            )
            .await?;
        }
        // Jobs whose every attempt ended with the process dying (the lease ran out): a poison
        // job would otherwise kill every process that claims it, forever.
        let poisoned: Vec<(String, i64)> = sqlx::query_as(
            "UPDATE jobs SET status = 'failed', finished_at = ?, lease_owner = NULL,
                    error = 'gave up after ' || attempts || ' attempts: each ended with the process dying or losing its lease'
             WHERE status = 'running' AND lease_expires_ms < ? AND attempts >= ?
             RETURNING id, attempts",
        )
        .bind(now_rfc3339())
        .bind(now_ms)
        .bind(i64::from(max_attempts))
        .fetch_all(&mut *tx)
        .await?;
        for (id, attempts) in &poisoned {
            let extra = json!({
                "attempt": attempts,
                "previous_attempt": "lost",
                "error": format!("gave up after {attempts} attempts: each ended with the process dying or losing its lease"),
            });
            append_event(
                &mut tx,
                id,
                "status",
                status_event(RunStatus::Failed, extra),
            )
            .await?;
        }
        // The next job, and whether its last attempt was lost (still `running` under a lease
        // that ran out: its process died) rather than queued or handed back.
        let next: Option<(String, String)> = sqlx::query_as(
            "SELECT id, status FROM jobs
             WHERE status = 'queued' OR (status = 'running' AND lease_expires_ms < ?)
             ORDER BY seq LIMIT 1",
        )
        .bind(now_ms)
        .fetch_optional(&mut *tx)
        .await?;
        let Some((next_id, was)) = next else {
            tx.commit().await?;
            return Ok(None);
        };
        let row = sqlx::query(
            "UPDATE jobs SET status = 'running', lease_owner = ?, lease_expires_ms = ?,
                    attempts = attempts + 1, started_at = COALESCE(started_at, ?)
             WHERE id = ?
             RETURNING *",
        )
        .bind(owner)
        .bind(expires_ms)
        .bind(now_rfc3339())
        .bind(&next_id)
        .fetch_optional(&mut *tx)
        .await?;
        let job = row.as_ref().map(job_from_row).transpose()?;
        if let Some(j) = &job {
            let mut extra = json!({"attempt": j.attempts, "worker": owner});
            if was == "running" {
                extra["previous_attempt"] = json!("lost");
                extra["reason"] = json!(
                    "the previous attempt ended without finishing (its process died or lost its lease)"
                );
            }
            append_event(
                &mut tx,
                &j.id,
                "status",
                status_event(RunStatus::Running, extra),
            )
            .await?;
        }
        tx.commit().await?;
        Ok(job)
    }

    async fn renew_lease(
        &self,
        id: &str,
        owner: &str,
        expires_ms: i64,
    ) -> Result<LeaseState, StoreError> {
        let row: Option<i64> = sqlx::query_scalar(
            "UPDATE jobs SET lease_expires_ms = ?
             WHERE id = ? AND lease_owner = ? AND status = 'running'
             RETURNING cancel_requested",
        )
        .bind(expires_ms)
        .bind(id)
        .bind(owner)
        .fetch_optional(&mut *self.write().await?)
        .await?;
        Ok(LeaseState {
            held: row.is_some(),
            cancel_requested: row.is_some_and(|c| c != 0),
        })
    }

    async fn job_progress(
        &self,
        id: &str,
        owner: &str,
        progress: f64,
        message: &str,
    ) -> Result<bool, StoreError> {
        let mut tx = self.write_transaction().await?;
        let done = sqlx::query(
            "UPDATE jobs SET progress = ?, message = ?
             WHERE id = ? AND lease_owner = ? AND status = 'running'",
        )
        .bind(progress)
        .bind(message)
        .bind(id)
        .bind(owner)
        .execute(&mut *tx)
        .await?;
        let held = done.rows_affected() > 0;
        if held {
            append_event(
                &mut tx,
                id,
                "progress",
                json!({"progress": progress, "message": message}),
            )
            .await?;
        }
        tx.commit().await?;
        Ok(held)
    }

    async fn job_log(
        &self,
        id: &str,
        owner: &str,
        data: &serde_json::Value,
    ) -> Result<bool, StoreError> {
        let mut tx = self.write_transaction().await?;
        let held: Option<i64> = sqlx::query_scalar(
            "SELECT 1 FROM jobs WHERE id = ? AND lease_owner = ? AND status = 'running'",
        )
        .bind(id)
        .bind(owner)
        .fetch_optional(&mut *tx)
        .await?;
        if held.is_some() {
            append_event(&mut tx, id, "log", data.clone()).await?;
        }
        tx.commit().await?;
        Ok(held.is_some())
    }

    async fn finish_job(
        &self,
        id: &str,
        owner: &str,
        status: RunStatus,
        result: Option<&serde_json::Value>,
        error: Option<&str>,
    ) -> Result<bool, StoreError> {
        let mut tx = self.write_transaction().await?;
        let progress = if status == RunStatus::Finished {
            1.0
        } else {
            -1.0
        };
        let done = sqlx::query(
            "UPDATE jobs SET status = ?, result = ?, error = ?, finished_at = ?, lease_owner = NULL,
                    progress = CASE WHEN ? >= 0 THEN ? ELSE progress END
             WHERE id = ? AND lease_owner = ? AND status = 'running'",
        )
        .bind(status.as_str())
        .bind(result.map(|r| r.to_string()))
        .bind(error)
        .bind(now_rfc3339())
        .bind(progress)
        .bind(progress)
        .bind(id)
        .bind(owner)
        .execute(&mut *tx)
        .await?;
        let held = done.rows_affected() > 0;
        if held {
            let extra = match (result, error) {
                (_, Some(e)) => json!({"error": e}),
                (Some(r), None) => json!({"result": r}),
                _ => json!({}),
            };
            append_event(&mut tx, id, "status", status_event(status, extra)).await?;
        }
        tx.commit().await?;
        Ok(held)
    }

    async fn release_job(&self, id: &str, owner: &str) -> Result<bool, StoreError> {
        let mut tx = self.write_transaction().await?;
        let done = sqlx::query(
            "UPDATE jobs SET status = 'queued', lease_owner = NULL, lease_expires_ms = NULL,
                    attempts = MAX(attempts - 1, 0)
             WHERE id = ? AND lease_owner = ? AND status = 'running'",
        )
        .bind(id)
        .bind(owner)
        .execute(&mut *tx)
        .await?;
        let held = done.rows_affected() > 0;
        if held {
            // A handed-back attempt does not count against the job's attempts.
            let extra = json!({"reason": "worker shut down; the job will resume"});
            append_event(
                &mut tx,
                id,
                "status",
                status_event(RunStatus::Queued, extra),
            )
            .await?;
        }
        tx.commit().await?;
        Ok(held)
    }

    async fn request_cancel(&self, id: &str) -> Result<Option<Job>, StoreError> {
        let mut tx = self.write_transaction().await?;
        let queued = sqlx::query(
            "UPDATE jobs SET status = 'cancelled', cancel_requested = 1, finished_at = ?
             WHERE id = ? AND status = 'queued'",
        )
        .bind(now_rfc3339())
        .bind(id)
        .execute(&mut *tx)
        .await?;
        if queued.rows_affected() > 0 {
            append_event(
                &mut tx,
                id,
                "status",
                status_event(RunStatus::Cancelled, json!({})),
            )
            .await?;
        } else {
            let running = sqlx::query(
                "UPDATE jobs SET cancel_requested = 1 WHERE id = ? AND status = 'running' AND cancel_requested = 0",
            )
            .bind(id)
            .execute(&mut *tx)
            .await?;
            if running.rows_affected() > 0 {
                append_event(
                    &mut tx,
                    id,
                    "log",
                    json!({"message": "cancellation requested"}),
                )
                .await?;
            }
        }
        let row = sqlx::query("SELECT * FROM jobs WHERE id = ?")
            .bind(id)
            .fetch_optional(&mut *tx)
            .await?;
        let job = row.as_ref().map(job_from_row).transpose()?;
        tx.commit().await?;
        Ok(job)
    }

    async fn claim_piece(
        &self,
        job_id: &str,
        key: &str,
        owner_job: &str,
        owner: &str,
        now_ms: i64,
    ) -> Result<bool, StoreError> {
        let done = sqlx::query(
            "INSERT INTO job_pieces (job_id, key, owner_job, owner) VALUES (?, ?, ?, ?)
             ON CONFLICT (job_id, key) DO UPDATE
               SET owner_job = excluded.owner_job, owner = excluded.owner
               WHERE (job_pieces.owner_job = excluded.owner_job
                      AND job_pieces.owner = excluded.owner)
                  OR NOT EXISTS (
                 SELECT 1 FROM jobs j WHERE j.id = job_pieces.owner_job
                   AND j.status = 'running' AND j.lease_owner = job_pieces.owner
                   AND j.lease_expires_ms >= ?)",
        )
        .bind(job_id)
        .bind(key)
        .bind(owner_job)
        .bind(owner)
        .bind(now_ms)
        .execute(&mut *self.write().await?)
        .await?;
        Ok(done.rows_affected() > 0)
    }

    async fn job_events(
        &self,
        id: &str,
        after_seq: u64,
        limit: usize,
    ) -> Result<Vec<JobEvent>, StoreError> {
        let rows: Vec<(i64, String, String, String)> = sqlx::query_as(
            "SELECT seq, at, kind, data FROM job_events WHERE job_id = ? AND seq > ? ORDER BY seq LIMIT ?",
        )
        .bind(id)
        .bind(after_seq as i64)
        .bind(limit as i64)
        .fetch_all(&mut *self.read().await?)
        .await?;
        rows.into_iter()
            .map(|(seq, at, kind, data)| {
                Ok(JobEvent {
                    seq: seq as u64,
                    at,
                    kind,
                    data: json(&data, "job event")?,
                })
            })
            .collect()
    }
}
