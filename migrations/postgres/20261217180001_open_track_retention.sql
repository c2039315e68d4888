-- Retention of an open session's track points by scan time (session::track_retention):
-- points stamped before `track_points_pruned_before` are deleted oldest first, and
-- what they walked goes into the track first: distance and points of the pruned
-- prefix, and the prefix's last position, from which the walk of the kept points
-- goes on. A replay after a restart stores no point before that stamp again.
ALTER TABLE tracks ADD COLUMN pruned_distance_m DOUBLE PRECISION;
ALTER TABLE tracks ADD COLUMN pruned_points BIGINT;
ALTER TABLE tracks ADD COLUMN pruned_last_x DOUBLE PRECISION;
ALTER TABLE tracks ADD COLUMN pruned_last_y DOUBLE PRECISION;
ALTER TABLE sessions ADD COLUMN track_points_pruned_before DOUBLE PRECISION;
