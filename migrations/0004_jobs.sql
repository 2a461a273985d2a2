-- Background jobs: long work (feature extraction, clusterings of large sets, later trajectory
-- learning and view scoring) with progress, cancellation and leases.
--
-- A worker claims a job by setting lease_owner and lease_expires_ms in one UPDATE; it renews
-- the lease while it works. A job whose lease ran out (its process died) is claimed again by
-- any process sharing the database, so a restart loses nothing: the job runs again, and its
-- work is idempotent (feature extraction resumes from the feature cache).
CREATE TABLE jobs (
    seq               INTEGER PRIMARY KEY AUTOINCREMENT,
    id                TEXT NOT NULL UNIQUE,
    kind              TEXT NOT NULL,
    status            TEXT NOT NULL,           -- queued, running, finished, failed, cancelled
    params            TEXT NOT NULL,           -- JSON, write-once
    result            TEXT,                    -- JSON, when finished
    error             TEXT,                    -- when failed
    progress          REAL NOT NULL DEFAULT 0, -- 0 to 1
    message           TEXT NOT NULL DEFAULT '',
    cancel_requested  INTEGER NOT NULL DEFAULT 0,
    attempts          INTEGER NOT NULL DEFAULT 0,
    lease_owner       TEXT,
    lease_expires_ms  INTEGER,
    created_at        TEXT NOT NULL,
    started_at        TEXT,
    finished_at       TEXT
);
CREATE INDEX jobs_by_status ON jobs(status, seq);

-- Append-only event log of each job; `seq` orders the events of one job and is the SSE
-- event id / gRPC resume point.
CREATE TABLE job_events (
    job_id  TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
    seq     INTEGER NOT NULL,
    at      TEXT NOT NULL,
    kind    TEXT NOT NULL,                     -- status, progress, log
    data    TEXT NOT NULL,                     -- JSON
    PRIMARY KEY (job_id, seq)
) WITHOUT ROWID;
