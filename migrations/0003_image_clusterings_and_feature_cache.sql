-- Runs may cluster an image set (through a CNN's features) instead of a numeric dataset:
-- exactly one of dataset_id and image_set_id is set. SQLite cannot drop NOT NULL in place,
-- so the table is rebuilt (inside the migration's transaction).
CREATE TABLE runs_new (
    seq           INTEGER PRIMARY KEY AUTOINCREMENT,
    id            TEXT NOT NULL UNIQUE,
    dataset_id    TEXT REFERENCES datasets(id) ON DELETE CASCADE,
    image_set_id  TEXT REFERENCES image_sets(id) ON DELETE CASCADE,
    algorithm     TEXT NOT NULL,
    k             INTEGER NOT NULL,
    status        TEXT NOT NULL,
    params        TEXT NOT NULL,
    result        TEXT NOT NULL,
    created_at    TEXT NOT NULL,
    CHECK ((dataset_id IS NULL) <> (image_set_id IS NULL))
);
INSERT INTO runs_new (seq, id, dataset_id, algorithm, k, status, params, result, created_at)
    SELECT seq, id, dataset_id, algorithm, k, status, params, result, created_at FROM runs;
DROP TABLE runs;
ALTER TABLE runs_new RENAME TO runs;
CREATE INDEX runs_by_dataset ON runs(dataset_id, seq);
CREATE INDEX runs_by_image_set ON runs(image_set_id, seq);

-- Feature vectors per (picture content, model): clustering a set again, or another set with
-- the same pictures, runs no inference. `model_key` is the model name and the start of its
-- ONNX file's SHA-256, so a replaced model file never serves stale features. `data` is
-- little-endian f32, `dim` values.
CREATE TABLE feature_cache (
    sha256     TEXT NOT NULL,
    model_key  TEXT NOT NULL,
    dim        INTEGER NOT NULL,
    data       BLOB NOT NULL,
    created_at TEXT NOT NULL,
    PRIMARY KEY (model_key, sha256)
) WITHOUT ROWID;
