-- Checkpoints of open sessions' workers (session::worker, store::checkpoints): the
-- whole per-room state at a journal position, written in the same transaction as
-- the results and `processed_seq` of the rows it covers. A restart restores the
-- newest one it can read and replays only the journal rows after `seq`. The newest
-- two per session are kept (the older is the fallback should the newest not
-- restore); a session's checkpoints are deleted when it closes.
CREATE TABLE checkpoints (
    session_id  TEXT NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    -- Every journal row of the session with seq <= this went into the state (late ones were skipped).
    seq         BIGINT NOT NULL,
    -- Scan time of the newest scan in the state, seconds.
    stamp       DOUBLE PRECISION NOT NULL,
    -- RoomPipeline::snapshot, MapBuilder::snapshot and the worker's own bookkeeping,
    -- each a versioned snapshot (lidarspace_core::snapshot).
    pipeline    BYTEA NOT NULL,
    map         BYTEA NOT NULL,
    worker      BYTEA NOT NULL,
    created_at  TEXT NOT NULL,
    PRIMARY KEY (session_id, seq)
);
