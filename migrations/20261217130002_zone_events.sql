-- What the workers made of a session's frames against its room's zones (issue 19):
-- the events, and occupancy per zone and scan-time minute for the stats.
-- Both are pruned with their session (see session::retention).
CREATE TABLE zone_events (
    session_id  TEXT NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    -- The core's deterministic id `{stamp_ms}-{zone}-{track}-{type}`: a replay gives the same.
    id          TEXT NOT NULL,
    stamp       REAL NOT NULL,
    zone_id     INTEGER NOT NULL,
    track_id    INTEGER,
    type        TEXT NOT NULL,
    -- Crossings: `in` or `out`.
    direction   TEXT,
    -- Exits and loitering: the visit's length so far, seconds.
    dwell_s     REAL,
    -- The whole event as the API serves it (JSON).
    event       TEXT NOT NULL,
    PRIMARY KEY (session_id, id)
);
CREATE INDEX zone_events_by_time ON zone_events (session_id, stamp, id);
CREATE INDEX zone_events_by_zone ON zone_events (zone_id, stamp);

CREATE TABLE zone_occupancy (
    session_id     TEXT NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    zone_id        INTEGER NOT NULL,
    -- floor(stamp / 60): the scan-time minute.
    minute         INTEGER NOT NULL,
    frames         INTEGER NOT NULL,
    -- Sum over the frames of the people inside, and the most at once.
    occupancy_sum  INTEGER NOT NULL,
    occupancy_max  INTEGER NOT NULL,
    PRIMARY KEY (session_id, zone_id, minute)
);
CREATE INDEX zone_occupancy_by_zone ON zone_occupancy (zone_id, minute);
