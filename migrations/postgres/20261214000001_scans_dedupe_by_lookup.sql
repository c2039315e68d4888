-- SQLite drops its unique index here (its single writer looks duplicates up). On
-- PostgreSQL several servers may append to one session, so `scans_dedupe` stays:
-- the journal writer's `ON CONFLICT DO NOTHING` relies on it (store::journal_pg).
SELECT 1;
