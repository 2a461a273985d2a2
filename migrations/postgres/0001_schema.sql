-- The PostgreSQL schema of ursa (issue 21): the same tables, columns and meanings as the
-- SQLite migrations (the folder above) at their 0010, so that one set of row readers serves
-- both (src/store/rows.rs). Types match what those readers decode: TEXT, BIGINT for every
-- integer, DOUBLE PRECISION, BYTEA. `seq` orders listings and is the page token.
--
-- Differences, each for concurrency (SQLite has one writer; PostgreSQL has many):
-- `jobs.last_event_seq` numbers a job's events under the job row's lock, and job claims
-- use `FOR UPDATE SKIP LOCKED` (src/store/postgres_jobs.rs).

CREATE TABLE datasets (
    seq           BIGSERIAL PRIMARY KEY,
    id            TEXT NOT NULL UNIQUE,
    name          TEXT NOT NULL,
    n_items       BIGINT NOT NULL,
    n_features    BIGINT NOT NULL,
    feature_names TEXT NOT NULL,       -- JSON array of strings
    labels        TEXT,                -- JSON array of strings, NULL when unlabelled
    object_ids    TEXT,                -- JSON array of strings, NULL when absent
    created_at    TEXT NOT NULL,
    features      BYTEA NOT NULL       -- row-major little-endian f64 (n_items x n_features)
);

CREATE TABLE image_sets (
    seq         BIGSERIAL PRIMARY KEY,
    id          TEXT NOT NULL UNIQUE,
    name        TEXT NOT NULL,
    n_images    BIGINT NOT NULL,
    created_at  TEXT NOT NULL
);

CREATE TABLE images (
    seq           BIGSERIAL PRIMARY KEY,
    id            TEXT NOT NULL UNIQUE,
    image_set_id  TEXT NOT NULL REFERENCES image_sets(id) ON DELETE CASCADE,
    position      BIGINT NOT NULL,       -- order in the set, 0-based
    file_name     TEXT NOT NULL,
    sha256        TEXT NOT NULL,
    format        TEXT NOT NULL,         -- "png" or "jpeg"
    width         BIGINT NOT NULL,
    height        BIGINT NOT NULL,
    bytes         BIGINT NOT NULL,
    object_id     TEXT,
    view          TEXT,                  -- JSON: an index or {"theta_deg", "phi_deg"}
    scene         TEXT,
    condition     TEXT,
    label         TEXT,
    UNIQUE (image_set_id, position)
);
CREATE INDEX images_by_hash ON images(sha256);

-- Exactly one of dataset_id and image_set_id is set.
CREATE TABLE runs (
    seq           BIGSERIAL PRIMARY KEY,
    id            TEXT NOT NULL UNIQUE,
    dataset_id    TEXT REFERENCES datasets(id) ON DELETE CASCADE,
    image_set_id  TEXT REFERENCES image_sets(id) ON DELETE CASCADE,
    algorithm     TEXT NOT NULL,
    k             BIGINT NOT NULL,
    status        TEXT NOT NULL,
    params        TEXT NOT NULL,
    result        TEXT NOT NULL,
    created_at    TEXT NOT NULL,
    CHECK ((dataset_id IS NULL) <> (image_set_id IS NULL))
);
CREATE INDEX runs_by_dataset ON runs(dataset_id, seq);
CREATE INDEX runs_by_image_set ON runs(image_set_id, seq);

CREATE TABLE feature_cache (
    sha256     TEXT NOT NULL,
    model_key  TEXT NOT NULL,
    dim        BIGINT NOT NULL,
    data       BYTEA NOT NULL,           -- little-endian f32, `dim` values
    created_at TEXT NOT NULL,
    PRIMARY KEY (model_key, sha256)
);

CREATE TABLE jobs (
    seq               BIGSERIAL PRIMARY KEY,
    id                TEXT NOT NULL UNIQUE,
    kind              TEXT NOT NULL,
    status            TEXT NOT NULL,           -- queued, running, finished, failed, cancelled
    params            TEXT NOT NULL,           -- JSON, write-once
    result            TEXT,                    -- JSON, when finished
    error             TEXT,                    -- when failed
    progress          DOUBLE PRECISION NOT NULL DEFAULT 0,
    message           TEXT NOT NULL DEFAULT '',
    cancel_requested  BIGINT NOT NULL DEFAULT 0,
    attempts          BIGINT NOT NULL DEFAULT 0,
    lease_owner       TEXT,
    lease_expires_ms  BIGINT,
    created_at        TEXT NOT NULL,
    started_at        TEXT,
    finished_at       TEXT,
    request_id        TEXT,
    parent_id         TEXT,                    -- the job a child job helps (sharded jobs)
    last_event_seq    BIGINT NOT NULL DEFAULT 0  -- the seq of the job's newest event
);
CREATE INDEX jobs_by_status ON jobs(status, seq);
CREATE INDEX jobs_by_kind ON jobs(kind, seq);
CREATE INDEX jobs_by_parent ON jobs(parent_id);

CREATE TABLE job_events (
    job_id  TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
    seq     BIGINT NOT NULL,
    at      TEXT NOT NULL,
    kind    TEXT NOT NULL,                     -- status, progress, log
    data    TEXT NOT NULL,                     -- JSON
    PRIMARY KEY (job_id, seq)
);

CREATE TABLE sorting_sessions (
    seq           BIGSERIAL PRIMARY KEY,
    id            TEXT NOT NULL UNIQUE,
    image_set_id  TEXT NOT NULL REFERENCES image_sets(id) ON DELETE CASCADE,
    method        TEXT NOT NULL,
    params        TEXT NOT NULL,
    result        TEXT NOT NULL,
    created_at    TEXT NOT NULL
);
CREATE INDEX sorting_sessions_by_set ON sorting_sessions(image_set_id, seq);

CREATE TABLE view_scorers (
    seq         BIGSERIAL PRIMARY KEY,
    name        TEXT NOT NULL UNIQUE,
    kind        TEXT NOT NULL,
    model       TEXT NOT NULL,
    summary     TEXT NOT NULL,
    scorer      TEXT NOT NULL,
    created_at  TEXT NOT NULL
);

CREATE TABLE job_checkpoints (
    job_id  TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
    key     TEXT NOT NULL,
    value   TEXT NOT NULL,
    PRIMARY KEY (job_id, key)
);

-- Who computes a piece of a sharded job (see ../0010_sharded_jobs.sql).
CREATE TABLE job_pieces (
    job_id     TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
    key        TEXT NOT NULL,
    owner_job  TEXT NOT NULL,
    owner      TEXT NOT NULL,
    PRIMARY KEY (job_id, key)
);

CREATE TABLE api_tokens (
    seq           BIGSERIAL PRIMARY KEY,
    id            TEXT NOT NULL UNIQUE,
    name          TEXT NOT NULL,
    scope         TEXT NOT NULL CHECK (scope IN ('read', 'write', 'admin')),
    secret_sha256 TEXT NOT NULL,
    created_at    TEXT NOT NULL
);
