-- no-transaction
-- The features blob moves to the end of the row. SQLite reads a row's columns in order, and
-- `created_at` came after `features`: every read of a dataset's metadata (the admission of
-- each clustering request, list pages) walked the blob's overflow pages to reach it, 1.6 MB
-- of page reads for a 100,000 x 2 dataset. Found profiling the load benchmark's hostile mix,
-- where requests naming such a dataset back to back slowed every reader.
--
-- SQLite cannot reorder columns, so the table is rebuilt (sqlite.org/lang_altertable.html,
-- "making other kinds of table schema changes"). Foreign keys are off meanwhile: with them
-- on, dropping the old table would delete every run of every dataset (ON DELETE CASCADE),
-- and the pragma is a no-op inside a transaction, hence no-transaction above and the explicit
-- transaction below. Run twice (a crash after the commit, before sqlx records it), it
-- rebuilds the table again from the new one: the same content.
PRAGMA foreign_keys = OFF;
BEGIN;
CREATE TABLE datasets_new (
    seq           INTEGER PRIMARY KEY AUTOINCREMENT,
    id            TEXT NOT NULL UNIQUE,
    name          TEXT NOT NULL,
    n_items       INTEGER NOT NULL,
    n_features    INTEGER NOT NULL,
    feature_names TEXT NOT NULL,       -- JSON array of strings
    labels        TEXT,                -- JSON array of strings, NULL when unlabelled
    object_ids    TEXT,                -- JSON array of strings, NULL when absent
    created_at    TEXT NOT NULL,
    features      BLOB NOT NULL        -- last: see above
);
INSERT INTO datasets_new
    (seq, id, name, n_items, n_features, feature_names, labels, object_ids, created_at, features)
    SELECT seq, id, name, n_items, n_features, feature_names, labels, object_ids, created_at, features
    FROM datasets;
DROP TABLE datasets;
ALTER TABLE datasets_new RENAME TO datasets;
-- Listing jobs of one kind walked every job (there was no index on kind).
CREATE INDEX IF NOT EXISTS jobs_by_kind ON jobs(kind, seq);
COMMIT;
PRAGMA foreign_keys = ON;
