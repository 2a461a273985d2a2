-- API tokens (issue 20). The token itself is shown once, when it is created; only the
-- SHA-256 of its secret part is kept, so the database file holds nothing that opens ursa.
CREATE TABLE api_tokens (
    seq          INTEGER PRIMARY KEY AUTOINCREMENT,
    id           TEXT NOT NULL UNIQUE,
    name         TEXT NOT NULL,
    scope        TEXT NOT NULL CHECK (scope IN ('read', 'write', 'admin')),
    secret_sha256 TEXT NOT NULL,
    created_at   TEXT NOT NULL
);
