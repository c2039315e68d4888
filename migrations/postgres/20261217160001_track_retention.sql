-- Retention of track points (session::track_retention): the points of sessions
-- closed longer ago than `--track-retention` are deleted. Before the first goes, each
-- track's walked distance and point count are stored here, so the session summary
-- is served the same afterwards; `track_points_pruned_at` says when that happened
-- (the session's points are then gone or going: GET .../tracks answers 410).
ALTER TABLE tracks ADD COLUMN distance_m DOUBLE PRECISION;
ALTER TABLE tracks ADD COLUMN points BIGINT;
ALTER TABLE sessions ADD COLUMN track_points_pruned_at TEXT;
