-- Track points keep time and position only: the velocities were written with every
-- point and never read back (live frames carry them, from the pipeline), and cost
-- 18 of a point's ~75 bytes. Dropping them rewrites the table once, at upgrade.
ALTER TABLE track_points DROP COLUMN vx;
ALTER TABLE track_points DROP COLUMN vy;
