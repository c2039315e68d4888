-- Retention of open sessions' journals behind their checkpoints (session::retention):
-- raw scans stamped before this (scan time, seconds) may have been pruned, and a
-- recording (GET .../scans) starts here. NULL: nothing of the open session pruned.
ALTER TABLE sessions ADD COLUMN journal_kept_from DOUBLE PRECISION;
