-- Retention of the raw-scan journal (session::retention). Only closed sessions are
-- pruned; when pruning of a session's journal begins its wall-clock time is set here,
-- so GET .../scans can answer 410 instead of a silently incomplete recording.
-- Tracks, points and maps are never pruned.
ALTER TABLE sessions ADD COLUMN journal_pruned_at TEXT;
