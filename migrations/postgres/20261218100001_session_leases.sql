-- Which server runs each open session's worker when several servers share this
-- database (issue #23, `store::leases`): one lease per open session, renewed by its
-- owner every second; an expired one is taken over by any server.
CREATE TABLE session_leases (
    session_id  TEXT PRIMARY KEY REFERENCES sessions(id) ON DELETE CASCADE,
    -- The owning server's instance id (random per process start).
    owner       TEXT NOT NULL,
    -- Raised by every acquisition (fencing): a worker's results are stored only
    -- while the lease still has the token they were made under.
    token       BIGINT NOT NULL,
    -- The database's clock, seconds since the Unix epoch.
    expires_at  DOUBLE PRECISION NOT NULL
);
-- A close asked on any server: ingest into the session stops at once (the journal
-- append checks it under the session row's lock), the owner's worker drains and closes.
ALTER TABLE sessions ADD COLUMN close_requested BOOLEAN NOT NULL DEFAULT false;
-- Session numbers ("newest first" order) from a sequence: servers opening sessions at
-- once would read the same MAX(seq).
CREATE SEQUENCE session_numbers;
SELECT setval('session_numbers', COALESCE((SELECT MAX(seq) FROM sessions), 0) + 1, false);
