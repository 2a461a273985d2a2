-- The id of the request that queued a job (x-request-id), so that its log lines and the
-- request's can be joined (issue 20). Null for jobs queued before, or not by a request.
ALTER TABLE jobs ADD COLUMN request_id TEXT;
