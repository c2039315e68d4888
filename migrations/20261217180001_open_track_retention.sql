-- Retention of an open session's track points by scan time (session::track_retention):
-- points stamped before `track_points_pruned_before` are deleted oldest first, and
-- what they walked goes into the track first: distance and points of the pruned
-- prefix, and the prefix's last position, from which the walk of the kept points
-- goes on. A replay after a restart stores no point before that stamp again.
ALTER TABLE tracks ADD COLUMN pruned_distance_m REAL;
ALTER TABLE tracks ADD COLUMN pruned_points INTEGER;
ALTER TABLE tracks ADD COLUMN pruned_last_x REAL;
ALTER TABLE tracks ADD COLUMN pruned_last_y REAL;
ALTER TABLE sessions ADD COLUMN track_points_pruned_before REAL;
