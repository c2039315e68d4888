-- Sensor-pose calibrations of a room (POST /api/v1/rooms/{room_id}/calibrations).
-- The scans themselves are not kept: a row holds what the API lists, a summary
-- of the inputs and the result. Applying a result also writes the poses to
-- `sensors` and `sensor_pose_history` (source `calibration:<id>`), in the same
-- transaction as the row.
CREATE TABLE calibrations (
    id          TEXT PRIMARY KEY,
    room_id     TEXT NOT NULL REFERENCES rooms(id) ON DELETE CASCADE,
    -- Order of creation within the server, for "newest first".
    seq         BIGINT NOT NULL,
    created_at  TEXT NOT NULL,
    -- Whether the poses were written to the room's sensors.
    applied     BOOLEAN NOT NULL,
    -- RMS over every rod sighting of its distance to the solved spot, metres.
    rms_m       DOUBLE PRECISION NOT NULL,
    -- JSON: which frame the poses are in, the sensors, and per placement the scan count and known position.
    inputs      TEXT NOT NULL,
    -- JSON: the CalibrationSettings used.
    settings    TEXT NOT NULL,
    -- JSON: {"<sensor_id>": {"x", "y", "theta", "residual_m", "placements_seen"}}.
    poses       TEXT NOT NULL,
    -- JSON: [{"x", "y"}], the rod centre per placement in the poses' frame.
    placements  TEXT NOT NULL
);
CREATE INDEX calibrations_by_room ON calibrations (room_id, seq);
