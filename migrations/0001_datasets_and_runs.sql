-- Numeric datasets: features are a row-major little-endian f64 blob (n_items x n_features).
CREATE TABLE datasets (
    seq           INTEGER PRIMARY KEY AUTOINCREMENT,
    id            TEXT NOT NULL UNIQUE,
    name          TEXT NOT NULL,
    n_items       INTEGER NOT NULL,
    n_features    INTEGER NOT NULL,
    feature_names TEXT NOT NULL,       -- JSON array of strings
    labels        TEXT,                -- JSON array of strings, NULL when unlabelled
    object_ids    TEXT,                -- JSON array of strings, NULL when absent
    features      BLOB NOT NULL,
    created_at    TEXT NOT NULL
);

-- Clustering runs. Parameters are write-once; the result is stored as one JSON document
-- (assignments, metrics, weights, centroids, inertia, timings).
CREATE TABLE runs (
    seq         INTEGER PRIMARY KEY AUTOINCREMENT,
    id          TEXT NOT NULL UNIQUE,
    dataset_id  TEXT NOT NULL REFERENCES datasets(id) ON DELETE CASCADE,
    algorithm   TEXT NOT NULL,
    k           INTEGER NOT NULL,
    status      TEXT NOT NULL,
    params      TEXT NOT NULL,
    result      TEXT NOT NULL,
    created_at  TEXT NOT NULL
);

CREATE INDEX runs_by_dataset ON runs(dataset_id, seq);
