//! PostgreSQL implementation of [`JobStore`]: jobs, leases and the event log, shared by any
//! number of processes.
//!
//! A claim locks the job it takes with `FOR UPDATE SKIP LOCKED`, so concurrent claimers
//! never wait on each other or take the same job; the orphan and poison sweeps before it
//! skip locked rows the same way (a job another claimer is taking is its business). Events
//! are numbered from `jobs.last_event_seq`, incremented under the job row's lock in the
//! transaction that appends them, so two writers of one job's log (its worker and a cancel
//! from another replica) never pick the same number. New, handed-back and finished jobs are
//! announced on [`JOB_CHANNEL`] at commit, and so is every appended event (payload
//! `e:<job id>`: it wakes watchers, not idle workers).

use async_trait::async_trait;
use serde_json::json;
use sqlx::{Postgres, Row, Transaction};

use super::postgres::{EVENT_PREFIX, JOB_CHANNEL, PgStore};
use super::rows::{into_page, job_from_row, job_kind, json, run_status, status_event};
use super::{JobFilter, JobStore, LeaseState, StoreError};
use crate::model::{Job, JobEvent, JobKind, Page, PageRequest, RunStatus, now_rfc3339};

/// Appends an event to a job's log, numbered after its last one; takes the job row's lock
/// (held to the end of the caller's transaction).
async fn append_event(
    tx: &mut Transaction<'_, Postgres>,
    job_id: &str,
    kind: &str,
    data: serde_json::Value,
) -> Result<(), StoreError> {
    sqlx::query(
        "WITH next AS (
             UPDATE jobs SET last_event_seq = last_event_seq + 1 WHERE id = $1
             RETURNING last_event_seq
         )
         INSERT INTO job_events (job_id, seq, at, kind, data)
         SELECT $1, last_event_seq, $2, $3, $4 FROM next",
    )
    .bind(job_id)
    .bind(now_rfc3339())
    .bind(kind)
    .bind(data.to_string())
    .execute(&mut **tx)
    .await?;
    // Watchers of the job (SSE, gRPC) in any process read its log at once.
    sqlx::query("SELECT pg_notify($1, $2)")
        .bind(JOB_CHANNEL)
        .bind(format!("{EVENT_PREFIX}{job_id}"))
        .execute(&mut **tx)
        .await?;
    Ok(())
}

/// Announces a change of job `id` to every listening process, when the transaction commits.
async fn announce(tx: &mut Transaction<'_, Postgres>, id: &str) -> Result<(), StoreError> {
    sqlx::query("SELECT pg_notify($1, $2)")
        .bind(JOB_CHANNEL)
        .bind(id)
        .execute(&mut **tx)
        .await?;
    Ok(())
}

const GAVE_UP: &str = "each ended with the process dying or losing its lease";

#[async_trait]
impl JobStore for PgStore {
    async fn count_jobs(&self) -> Result<Vec<(JobKind, RunStatus, u64)>, StoreError> {
        let rows: Vec<(String, String, i64)> =
            sqlx::query_as("SELECT kind, status, COUNT(*) FROM jobs GROUP BY kind, status")
                .fetch_all(&mut *self.connection().await?)
                .await?;
        rows.into_iter()
            .map(|(kind, status, n)| Ok((job_kind(&kind)?, run_status(&status)?, n as u64)))
            .collect()
    }

    async fn insert_job(&self, job: &Job) -> Result<(), StoreError> {
        let mut tx = self.transaction().await?;
        sqlx::query(
            "INSERT INTO jobs (id, kind, status, params, progress, message, created_at, request_id,
                               parent_id)
             VALUES ($1, $2, $3, $4, 0, '', $5, $6, $7)",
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
        announce(&mut tx, &job.id).await?;
        tx.commit().await?;
        Ok(())
    }

    async fn get_job(&self, id: &str) -> Result<Option<Job>, StoreError> {
        let row = sqlx::query("SELECT * FROM jobs WHERE id = $1")
            .bind(id)
            .fetch_optional(&mut *self.connection().await?)
            .await?;
        row.as_ref().map(job_from_row).transpose()
    }

    async fn list_jobs(
        &self,
        filter: &JobFilter,
        page: &PageRequest,
    ) -> Result<Page<Job>, StoreError> {
        let status = filter.status.map(RunStatus::as_str);
        let kind = filter.kind.map(JobKind::as_str);
        let (sql, keys): (&'static str, Vec<&str>) = match (status, kind) {
            (None, None) => (
                "SELECT * FROM jobs WHERE seq < $1 ORDER BY seq DESC LIMIT $2",
                vec![],
            ),
            (Some(s), None) => (
                "SELECT * FROM jobs WHERE status = $1 AND seq < $2 ORDER BY seq DESC LIMIT $3",
                vec![s],
            ),
            (None, Some(k)) => (
                "SELECT * FROM jobs WHERE kind = $1 AND seq < $2 ORDER BY seq DESC LIMIT $3",
                vec![k],
            ),
            (Some(s), Some(k)) => (
                "SELECT * FROM jobs WHERE status = $1 AND kind = $2 AND seq < $3
                 ORDER BY seq DESC LIMIT $4",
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
            .fetch_all(&mut *self.connection().await?)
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
        let mut tx = self.transaction().await?;
        // Orphans whose cancellation was asked for while nobody held them: cancel, not rerun.
        let orphans: Vec<String> = sqlx::query_scalar(
            "UPDATE jobs SET status = 'cancelled', finished_at = $1, lease_owner = NULL
             WHERE id IN (SELECT id FROM jobs
                          WHERE status = 'running' AND cancel_requested = 1
                            AND lease_expires_ms < $2
                          FOR UPDATE SKIP LOCKED)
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
        // Jobs whose every attempt ended with the process dying: a poison job would otherwise
        // kill every process that claims it, forever.
        let poisoned: Vec<(String, i64)> = sqlx::query_as(
            "UPDATE jobs SET status = 'failed', finished_at = $1, lease_owner = NULL,
                    error = 'gave up after ' || attempts || ' attempts: ' || $4
             WHERE id IN (SELECT id FROM jobs
                          WHERE status = 'running' AND lease_expires_ms < $2 AND attempts >= $3
                          FOR UPDATE SKIP LOCKED)
             RETURNING id, attempts",
        )
        .bind(now_rfc3339())
        .bind(now_ms)
        .bind(i64::from(max_attempts))
        .bind(GAVE_UP)
        .fetch_all(&mut *tx)
        .await?;
        for (id, attempts) in &poisoned {
            let extra = json!({
                "attempt": attempts,
                "previous_attempt": "lost",
                "error": format!("gave up after {attempts} attempts: {GAVE_UP}"),
            });
            append_event(
                &mut tx,
                id,
                "status",
                status_event(RunStatus::Failed, extra),
            )
            .await?;
        }
        // The oldest claimable job that no other claimer is taking now, locked until commit.
        let next: Option<(String, String)> = sqlx::query_as(
            "SELECT id, status FROM jobs
             WHERE status = 'queued' OR (status = 'running' AND lease_expires_ms < $1)
             ORDER BY seq LIMIT 1
             FOR UPDATE SKIP LOCKED",
        )
        .bind(now_ms)
        .fetch_optional(&mut *tx)
        .await?;
        let Some((next_id, was)) = next else {
            tx.commit().await?;
            return Ok(None);
        };
        let row = sqlx::query(
            "UPDATE jobs SET status = 'running', lease_owner = $1, lease_expires_ms = $2,
                    attempts = attempts + 1, started_at = COALESCE(started_at, $3)
             WHERE id = $4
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
            "UPDATE jobs SET lease_expires_ms = $1
             WHERE id = $2 AND lease_owner = $3 AND status = 'running'
             RETURNING cancel_requested",
        )
        .bind(expires_ms)
        .bind(id)
        .bind(owner)
        .fetch_optional(&mut *self.connection().await?)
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
        let mut tx = self.transaction().await?;
        let done = sqlx::query(
            "UPDATE jobs SET progress = $1, message = $2
             WHERE id = $3 AND lease_owner = $4 AND status = 'running'",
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
        let mut tx = self.transaction().await?;
        let held: Option<i32> = sqlx::query_scalar(
            "SELECT 1 FROM jobs WHERE id = $1 AND lease_owner = $2 AND status = 'running'
             FOR UPDATE",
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
        let mut tx = self.transaction().await?;
        let progress = if status == RunStatus::Finished {
            1.0
        } else {
            -1.0
        };
        let done = sqlx::query(
            "UPDATE jobs SET status = $1, result = $2, error = $3, finished_at = $4,
                    lease_owner = NULL,
                    progress = CASE WHEN $5 >= 0 THEN $5 ELSE progress END
             WHERE id = $6 AND lease_owner = $7 AND status = 'running'",
        )
        .bind(status.as_str())
        .bind(result.map(|r| r.to_string()))
        .bind(error)
        .bind(now_rfc3339())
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
            announce(&mut tx, id).await?;
        }
        tx.commit().await?;
        Ok(held)
    }

    async fn release_job(&self, id: &str, owner: &str) -> Result<bool, StoreError> {
        let mut tx = self.transaction().await?;
        let done = sqlx::query(
            "UPDATE jobs SET status = 'queued', lease_owner = NULL, lease_expires_ms = NULL,
                    attempts = GREATEST(attempts - 1, 0)
             WHERE id = $1 AND lease_owner = $2 AND status = 'running'",
        )
        .bind(id)
        .bind(owner)
        .execute(&mut *tx)
        .await?;
        let held = done.rows_affected() > 0;
        if held {
            let extra = json!({"reason": "worker shut down; the job will resume"});
            append_event(
                &mut tx,
                id,
                "status",
                status_event(RunStatus::Queued, extra),
            )
            .await?;
            announce(&mut tx, id).await?;
        }
        tx.commit().await?;
        Ok(held)
    }

    async fn request_cancel(&self, id: &str) -> Result<Option<Job>, StoreError> {
        let mut tx = self.transaction().await?;
        let queued = sqlx::query(
            "UPDATE jobs SET status = 'cancelled', cancel_requested = 1, finished_at = $1
             WHERE id = $2 AND status = 'queued'",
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
            announce(&mut tx, id).await?;
        } else {
            let running = sqlx::query(
                "UPDATE jobs SET cancel_requested = 1
                 WHERE id = $1 AND status = 'running' AND cancel_requested = 0",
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
        let row = sqlx::query("SELECT * FROM jobs WHERE id = $1")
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
        // Concurrent claimers of one piece: the second waits for the first's row lock, then
        // evaluates the condition against the row the first wrote.
        let done = sqlx::query(
            "INSERT INTO job_pieces (job_id, key, owner_job, owner) VALUES ($1, $2, $3, $4)
             ON CONFLICT (job_id, key) DO UPDATE
               SET owner_job = excluded.owner_job, owner = excluded.owner
               WHERE (job_pieces.owner_job = excluded.owner_job
                      AND job_pieces.owner = excluded.owner)
                  OR NOT EXISTS (
                 SELECT 1 FROM jobs j WHERE j.id = job_pieces.owner_job
                   AND j.status = 'running' AND j.lease_owner = job_pieces.owner
                   AND j.lease_expires_ms >= $5)",
        )
        .bind(job_id)
        .bind(key)
        .bind(owner_job)
        .bind(owner)
        .bind(now_ms)
        .execute(&mut *self.connection().await?)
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
            "SELECT seq, at, kind, data FROM job_events WHERE job_id = $1 AND seq > $2
             ORDER BY seq LIMIT $3",
        )
        .bind(id)
        .bind(after_seq as i64)
        .bind(limit as i64)
        .fetch_all(&mut *self.connection().await?)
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
