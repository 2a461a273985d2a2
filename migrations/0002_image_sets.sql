-- Image sets: metadata here, image bytes in the content-addressed blob store (by SHA-256).
CREATE TABLE image_sets (
    seq         INTEGER PRIMARY KEY AUTOINCREMENT,
    id          TEXT NOT NULL UNIQUE,
    name        TEXT NOT NULL,
    n_images    INTEGER NOT NULL,
    created_at  TEXT NOT NULL
);

CREATE TABLE images (
    seq           INTEGER PRIMARY KEY AUTOINCREMENT,
    id            TEXT NOT NULL UNIQUE,
    image_set_id  TEXT NOT NULL REFERENCES image_sets(id) ON DELETE CASCADE,
    position      INTEGER NOT NULL,      -- order in the set, 0-based
    file_name     TEXT NOT NULL,
    sha256        TEXT NOT NULL,
    format        TEXT NOT NULL,         -- "png" or "jpeg"
    width         INTEGER NOT NULL,
    height        INTEGER NOT NULL,
    bytes         INTEGER NOT NULL,
    object_id     TEXT,
    view          TEXT,                  -- JSON: an index or {"theta_deg", "phi_deg"}
    scene         TEXT,
    condition     TEXT,
    label         TEXT,
    UNIQUE (image_set_id, position)
);

CREATE INDEX images_by_hash ON images(sha256);
