-- The newest line map of each session (the default method), and the static
-- points it was built from, so the k-means map can be made on request.
CREATE TABLE session_maps (
    session_id     TEXT PRIMARY KEY REFERENCES sessions(id) ON DELETE CASCADE,
    stamp          DOUBLE PRECISION NOT NULL,
    segments       TEXT NOT NULL,
    -- Little-endian f32 pairs x, y (metres).
    static_points  BYTEA NOT NULL
);
