-- Sharded jobs (issue 21). A child job helps its parent (`parent_id`): it computes pieces of
-- the parent's work, each stored as a checkpoint of the parent. `job_pieces` says who is
-- computing a piece: a claim holds while the claiming job (`owner_job`) runs under the same
-- lease owner, so the pieces of a worker that died go back to the others when its lease runs
-- out, and no piece is computed by two live workers at once.
ALTER TABLE jobs ADD COLUMN parent_id TEXT;
CREATE INDEX jobs_by_parent ON jobs(parent_id);
CREATE TABLE job_pieces (
    job_id     TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
    key        TEXT NOT NULL,
    owner_job  TEXT NOT NULL,
    owner      TEXT NOT NULL,
    PRIMARY KEY (job_id, key)
);
