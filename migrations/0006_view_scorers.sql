-- Semantic view selection (thesis chapter 6).
-- Trained view scorers, one per name (retraining a name replaces it); the scorer (weights or
-- reference scenes) and its cross-validated evaluation are JSON documents.
CREATE TABLE view_scorers (
    seq         INTEGER PRIMARY KEY AUTOINCREMENT,
    name        TEXT NOT NULL UNIQUE,
    kind        TEXT NOT NULL,
    model       TEXT NOT NULL,
    summary     TEXT NOT NULL,
    scorer      TEXT NOT NULL,
    created_at  TEXT NOT NULL
);

-- Finished pieces of long jobs (chunks of Monte Carlo problems), so that a job resumed after
-- a restart or a lost lease continues where it was. Removed with the job.
CREATE TABLE job_checkpoints (
    job_id  TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
    key     TEXT NOT NULL,
    value   TEXT NOT NULL,
    PRIMARY KEY (job_id, key)
);
