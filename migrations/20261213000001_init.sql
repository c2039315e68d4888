-- Rooms, their sensors, sessions, the raw-scan journal, results and tokens.
-- Ids are opaque text made by the server; times are RFC 3339 text (metadata)
-- or scan-time seconds as REAL (pipeline results).

CREATE TABLE rooms (
    id          TEXT PRIMARY KEY,
    name        TEXT NOT NULL,
    width_m     REAL NOT NULL,
    depth_m     REAL NOT NULL,
    created_at  TEXT NOT NULL,
    -- The pipeline settings as JSON; a session copies them when it opens.
    settings    TEXT NOT NULL DEFAULT '{}'
);

CREATE TABLE sensors (
    room_id         TEXT NOT NULL REFERENCES rooms(id) ON DELETE CASCADE,
    sensor_id       TEXT NOT NULL,
    model           TEXT,
    angle_min       REAL NOT NULL,
    angle_max       REAL NOT NULL,
    angle_increment REAL NOT NULL,
    time_increment  REAL,
    scan_time       REAL,
    range_min       REAL NOT NULL,
    range_max       REAL NOT NULL,
    pose_x          REAL NOT NULL,
    pose_y          REAL NOT NULL,
    pose_theta      REAL NOT NULL,
    updated_at      TEXT NOT NULL,
    PRIMARY KEY (room_id, sensor_id)
);

-- Every pose a sensor has had, so a calibration never loses the old one.
CREATE TABLE sensor_pose_history (
    room_id     TEXT NOT NULL,
    sensor_id   TEXT NOT NULL,
    pose_x      REAL NOT NULL,
    pose_y      REAL NOT NULL,
    pose_theta  REAL NOT NULL,
    source      TEXT NOT NULL,
    changed_at  TEXT NOT NULL
);

CREATE TABLE sessions (
    id               TEXT PRIMARY KEY,
    room_id          TEXT NOT NULL REFERENCES rooms(id) ON DELETE CASCADE,
    -- Order of opening within the server, for "newest first".
    seq              INTEGER NOT NULL,
    state            TEXT NOT NULL CHECK (state IN ('open', 'closed')),
    opened_at        TEXT NOT NULL,
    closed_at        TEXT,
    settings         TEXT NOT NULL,
    scans_accepted   INTEGER NOT NULL DEFAULT 0,
    scans_processed  INTEGER NOT NULL DEFAULT 0,
    scans_duplicate  INTEGER NOT NULL DEFAULT 0,
    scans_late       INTEGER NOT NULL DEFAULT 0,
    -- Journal rows up to this seq have been handed to the pipeline and their results stored.
    processed_seq    INTEGER NOT NULL DEFAULT 0,
    -- The newest fused frame as JSON, for GET .../people.
    last_frame       TEXT
);
CREATE INDEX sessions_by_room ON sessions (room_id, seq);
CREATE UNIQUE INDEX one_open_session_per_room ON sessions (room_id) WHERE state = 'open';

-- The raw-scan journal. A row is durable once its transaction commits; the
-- primary key makes a repeated (sensor_id, stamp) a duplicate.
CREATE TABLE scans (
    seq         INTEGER PRIMARY KEY AUTOINCREMENT,
    session_id  TEXT NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    sensor_id   TEXT NOT NULL,
    stamp       REAL NOT NULL,
    -- Little-endian f32 metres per beam; NaN = no return.
    ranges      BLOB NOT NULL,
    -- Little-endian f32 per beam, or NULL.
    intensities BLOB,
    pose_x      REAL,
    pose_y      REAL,
    pose_theta  REAL,
    -- Set when the worker found the scan older than one already processed for its sensor.
    late        INTEGER NOT NULL DEFAULT 0
);
CREATE UNIQUE INDEX scans_dedupe ON scans (session_id, sensor_id, stamp);
CREATE INDEX scans_by_stamp ON scans (session_id, stamp);

CREATE TABLE tracks (
    session_id  TEXT NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    track_id    INTEGER NOT NULL,
    first_seen  REAL NOT NULL,
    last_seen   REAL NOT NULL,
    PRIMARY KEY (session_id, track_id)
) WITHOUT ROWID;

-- Ordered by time first, so a cursor stays correct while new points arrive.
CREATE TABLE track_points (
    session_id  TEXT NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    t           REAL NOT NULL,
    track_id    INTEGER NOT NULL,
    x           REAL NOT NULL,
    y           REAL NOT NULL,
    vx          REAL NOT NULL,
    vy          REAL NOT NULL,
    PRIMARY KEY (session_id, t, track_id)
) WITHOUT ROWID;

CREATE TABLE tokens (
    id          TEXT PRIMARY KEY,
    scope       TEXT NOT NULL CHECK (scope IN ('ingest', 'read')),
    room_id     TEXT NOT NULL REFERENCES rooms(id) ON DELETE CASCADE,
    name        TEXT NOT NULL,
    -- SHA-256 of the secret; the secret itself is never stored.
    token_hash  BLOB NOT NULL UNIQUE,
    created_at  TEXT NOT NULL,
    revoked_at  TEXT
);
