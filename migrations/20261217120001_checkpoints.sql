-- Checkpoints of open sessions' workers (session::worker, store::checkpoints): the
-- whole per-room state at a journal position, written in the same transaction as
-- the results and `processed_seq` of the rows it covers. A restart restores the
-- newest one it can read and replays only the journal rows after `seq`. The newest
-- two per session are kept (the older is the fallback should the newest not
-- restore); a session's checkpoints are deleted when it closes.
CREATE TABLE checkpoints (
    session_id  TEXT NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    -- Every journal row of the session with seq <= this went into the state (late ones were skipped).
    seq         INTEGER NOT NULL,
    -- Scan time of the newest scan in the state, seconds.
    stamp       REAL NOT NULL,
    -- RoomPipeline::snapshot, MapBuilder::snapshot and the worker's own bookkeeping,
    -- each a versioned snapshot (lidarspace_core::snapshot).
    pipeline    BLOB NOT NULL,
    map         BLOB NOT NULL,
    worker      BLOB NOT NULL,
    created_at  TEXT NOT NULL,
    PRIMARY KEY (session_id, seq)
) WITHOUT ROWID;
