-- Bump warnings of a session's sensors, raised or cleared (issue 21): at most
-- MAX_SENSOR_BUMPS per session (store::sensor_bumps), deleted with the session.
CREATE TABLE sensor_bumps (
    session_id        TEXT NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    -- Scan time of the check that decided, seconds.
    stamp             REAL NOT NULL,
    sensor_id         TEXT NOT NULL,
    bumped            INTEGER NOT NULL,
    offset_x_m        REAL NOT NULL,
    offset_y_m        REAL NOT NULL,
    offset_theta_rad  REAL NOT NULL,
    PRIMARY KEY (session_id, stamp, sensor_id)
);
