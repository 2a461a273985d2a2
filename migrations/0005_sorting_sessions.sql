-- Sorting sessions: per-object bin decisions for an image set. Parameters are write-once;
-- the decision is one JSON document.
CREATE TABLE sorting_sessions (
    seq           INTEGER PRIMARY KEY AUTOINCREMENT,
    id            TEXT NOT NULL UNIQUE,
    image_set_id  TEXT NOT NULL REFERENCES image_sets(id) ON DELETE CASCADE,
    method        TEXT NOT NULL,
    params        TEXT NOT NULL,
    result        TEXT NOT NULL,
    created_at    TEXT NOT NULL
);
CREATE INDEX sorting_sessions_by_set ON sorting_sessions(image_set_id, seq);
