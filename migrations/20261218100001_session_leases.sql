-- Which server runs each open session's worker when several servers share one
-- PostgreSQL database (issue #23, `store::leases`). A SQLite file belongs to one
-- server, which runs every worker; the table and column are here so that both
-- schemas stay the same.
CREATE TABLE session_leases (
    session_id  TEXT PRIMARY KEY REFERENCES sessions(id) ON DELETE CASCADE,
    -- The owning server's instance id (random per process start).
    owner       TEXT NOT NULL,
    -- Raised by every acquisition: results carry the token they were made under.
    token       INTEGER NOT NULL,
    -- The database's clock, seconds since the Unix epoch.
    expires_at  REAL NOT NULL
);
-- A close asked on any server: ingest stops, the owner's worker drains and closes.
ALTER TABLE sessions ADD COLUMN close_requested INTEGER NOT NULL DEFAULT 0;
