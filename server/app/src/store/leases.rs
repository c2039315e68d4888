//! The `session_leases` table: which server runs each open session's worker when
//! several servers share one PostgreSQL database (issue #23).
//!
//! A lease names its owner (an instance id) and a token raised by every acquisition;
//! it expires `ttl` after its last renewal by the database's own clock, so servers'
//! clocks never matter. Any server may take an expired lease, or at once one whose
//! owner has no connection left (`pg_stat_activity`: a crashed server's are closed). The owner's results go
//! in only while the lease still has the token they were made under
//! (`journal_pg::results_in`), so a server that paused or lost its connection past
//! the expiry cannot store anything once another has taken over. On SQLite (one
//! server) nothing here is used: the one server runs every worker.

use sqlx::Row;
use sqlx::postgres::PgListener;

pub use super::journal_pg::JOURNAL_CHANNEL;

use super::sessions::{SESSION_SELECT_S, session_from_row};
use super::{Backend, SessionRow, Store, StoreResult};

/// The database clock, seconds since the epoch.
const NOW: &str = "EXTRACT(EPOCH FROM clock_timestamp())::float8";

/// Whether the owner of lease `l` has no connection to the database: its process is
/// gone (a crash closes its connections at once), so its lease need not run out.
/// A paused or cut-off owner keeps them until the server notices, and its lease
/// runs its course.
const OWNER_GONE: &str =
    "NOT EXISTS (SELECT 1 FROM pg_stat_activity a WHERE a.application_name = l.owner)";

impl Store {
    /// Takes the session's lease for this server when nobody holds it, it has
    /// expired or its owner is gone; the new token, or None when another server holds it.
    pub async fn acquire_lease(&self, session_id: &str, ttl_s: f64) -> StoreResult<Option<i64>> {
        let Backend::Postgres { pool } = &self.backend else {
            return Ok(Some(1));
        };
        let mut tx = pool.begin().await?;
        // The session's row first, as every journal append and results commit takes it:
        // a results commit under the old token either finishes before this takeover or
        // finds the new token (`journal_pg::results_in`). Lease rows themselves are only
        // ever locked one statement at a time, so renewals never deadlock with commits.
        let open = sqlx::query(
            "SELECT 1 FROM sessions WHERE id = $1 AND state = 'open' FOR NO KEY UPDATE",
        )
        .bind(session_id)
        .fetch_optional(&mut *tx)
        .await?;
        if open.is_none() {
            return Ok(None);
        }
        let row = sqlx::query(sqlx::AssertSqlSafe(format!(
            "INSERT INTO session_leases AS l (session_id, owner, token, expires_at) \
             VALUES ($1, $2, 1, {NOW} + $3) \
             ON CONFLICT (session_id) DO UPDATE SET owner = excluded.owner, \
             token = l.token + 1, expires_at = excluded.expires_at \
             WHERE l.expires_at < {NOW} OR {OWNER_GONE} RETURNING token"
        )))
        .bind(session_id)
        .bind(self.instance_id())
        .bind(ttl_s)
        .fetch_optional(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(row.map(|r| r.try_get(0)).transpose()?)
    }

    /// Renews the leases this server holds with these tokens; the ids of those
    /// renewed (a lease another server took since is not among them).
    pub async fn renew_leases(
        &self,
        held: &[(String, i64)],
        ttl_s: f64,
    ) -> StoreResult<Vec<String>> {
        let Backend::Postgres { pool } = &self.backend else {
            return Ok(held.iter().map(|(id, _)| id.clone()).collect());
        };
        if held.is_empty() {
            return Ok(Vec::new());
        }
        let ids: Vec<&str> = held.iter().map(|(id, _)| id.as_str()).collect();
        let tokens: Vec<i64> = held.iter().map(|(_, t)| *t).collect();
        let rows = sqlx::query(sqlx::AssertSqlSafe(format!(
            "UPDATE session_leases l SET expires_at = {NOW} + $3 \
             FROM UNNEST($1::text[], $2::int8[]) AS h(id, token) \
             WHERE l.session_id = h.id AND l.token = h.token AND l.owner = $4 RETURNING l.session_id"
        )))
        .bind(&ids)
        .bind(&tokens)
        .bind(ttl_s)
        .bind(self.instance_id())
        .fetch_all(pool)
        .await?;
        rows.iter().map(|r| Ok(r.try_get(0)?)).collect()
    }

    /// Lets another server take the lease at once (a graceful shutdown's hand-over).
    pub async fn release_lease(&self, session_id: &str, token: i64) -> StoreResult<()> {
        let Backend::Postgres { pool } = &self.backend else {
            return Ok(());
        };
        sqlx::query(
            "UPDATE session_leases SET expires_at = 0 WHERE session_id = $1 AND token = $2 AND owner = $3",
        )
        .bind(session_id)
        .bind(token)
        .bind(self.instance_id())
        .execute(pool)
        .await?;
        Ok(())
    }

    /// Up to `limit` open sessions, oldest first, whose worker runs nowhere: no lease,
    /// one that has expired, or one whose owner is gone.
    pub async fn unleased_open_sessions(&self, limit: i64) -> StoreResult<Vec<SessionRow>> {
        let Backend::Postgres { pool } = &self.backend else {
            return Ok(Vec::new());
        };
        let rows = sqlx::query(sqlx::AssertSqlSafe(format!(
            "{SESSION_SELECT_S} LEFT JOIN session_leases l ON l.session_id = s.id \
             WHERE s.state = 'open' AND (l.session_id IS NULL OR l.expires_at < {NOW} OR {OWNER_GONE}) \
             ORDER BY s.seq LIMIT $1"
        )))
        .bind(limit)
        .fetch_all(pool)
        .await?;
        rows.iter().map(session_from_row).collect()
    }

    /// Asks for the session to close, from any server: from this commit on no scan
    /// is journaled into it (the append checks the flag under the row's lock).
    pub async fn request_close(&self, session_id: &str) -> StoreResult<()> {
        on_pool!(self, |pool| {
            sqlx::query(
                "UPDATE sessions SET close_requested = TRUE WHERE id = $1 AND state = 'open'",
            )
            .bind(session_id)
            .execute(pool)
            .await?;
        });
        Ok(())
    }

    /// Each of these sessions that still exists: (id, asked to close, closed).
    pub async fn session_states(
        &self,
        session_ids: &[String],
    ) -> StoreResult<Vec<(String, bool, bool)>> {
        let Backend::Postgres { pool } = &self.backend else {
            return Ok(Vec::new());
        };
        if session_ids.is_empty() {
            return Ok(Vec::new());
        }
        let rows = sqlx::query(
            "SELECT id, close_requested, state <> 'open' FROM sessions WHERE id = ANY($1)",
        )
        .bind(session_ids)
        .fetch_all(pool)
        .await?;
        rows.iter()
            .map(|r| Ok((r.try_get(0)?, r.try_get(1)?, r.try_get(2)?)))
            .collect()
    }

    /// Forgets a closed session's lease.
    pub async fn delete_lease(&self, session_id: &str) -> StoreResult<()> {
        on_pool!(self, |pool| {
            sqlx::query("DELETE FROM session_leases WHERE session_id = $1")
                .bind(session_id)
                .execute(pool)
                .await?;
        });
        Ok(())
    }

    /// A connection listening on these channels (shared database only).
    pub async fn listen(&self, channels: &[&str]) -> StoreResult<Option<PgListener>> {
        let Backend::Postgres { pool } = &self.backend else {
            return Ok(None);
        };
        let mut listener = PgListener::connect_with(pool).await?;
        listener.listen_all(channels.iter().copied()).await?;
        Ok(Some(listener))
    }

    /// Sends each payload as a notification on `channel`, in one statement.
    pub async fn notify(&self, channel: &str, payloads: &[String]) -> StoreResult<()> {
        let Backend::Postgres { pool } = &self.backend else {
            return Ok(());
        };
        if payloads.is_empty() {
            return Ok(());
        }
        sqlx::query("SELECT pg_notify($1, p) FROM UNNEST($2::text[]) AS p")
            .bind(channel)
            .bind(payloads)
            .execute(pool)
            .await?;
        Ok(())
    }
}
