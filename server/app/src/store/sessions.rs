//! The `sessions` table: a session's state, settings and scan counters.

use lidarspace_core::pipeline::Settings;
use lidarspace_model::SessionState;
use sqlx::{AssertSqlSafe, Row};

use super::rooms::{settings_json, stored_settings};
use super::{Column, Dialect, Param, Store, StoreError, StoreResult, StoreRow, now_rfc3339};

/// A session as stored.
#[derive(Clone, Debug)]
pub struct SessionRow {
    pub id: String,
    pub room_id: String,
    pub state: SessionState,
    pub opened_at: String,
    pub closed_at: Option<String>,
    /// Pipeline settings copied from the room when the session opened.
    pub settings: Settings,
    pub scans_accepted: i64,
    pub scans_processed: i64,
    pub scans_duplicate: i64,
    pub scans_late: i64,
    pub processed_seq: i64,
    pub last_frame: Option<String>,
}

impl Store {
    /// Opens a new session in a room. Fails on the unique index if one is already open.
    pub async fn create_session(
        &self,
        id: &str,
        room_id: &str,
        settings: &Settings,
    ) -> StoreResult<SessionRow> {
        on_pool!(self, |pool| {
            let opened_at = now_rfc3339();
            sqlx::query(AssertSqlSafe(format!(
                "INSERT INTO sessions (id, room_id, seq, state, opened_at, settings) \
             VALUES ($1, $2, {}, 'open', $3, $4)",
                pool.next_session_number()
            )))
            .bind(id)
            .bind(room_id)
            .bind(&opened_at)
            .bind(settings_json(settings)?)
            .execute(pool)
            .await?;
            self.get_session(id)
                .await?
                .ok_or_else(|| StoreError::Corrupt(format!("session {id} vanished")))
        })
    }

    pub async fn get_session(&self, session_id: &str) -> StoreResult<Option<SessionRow>> {
        on_pool!(self, |pool| {
            let row = sqlx::query(AssertSqlSafe(format!("{SESSION_SELECT} WHERE id = $1")))
                .bind(session_id)
                .fetch_optional(pool)
                .await?;
            row.as_ref().map(session_from_row).transpose()
        })
    }

    /// A page of a room's sessions, newest first: at most `limit` older than the session
    /// numbered `before` (None: from the newest), each with its number for the next page.
    pub async fn list_sessions_page(
        &self,
        room_id: &str,
        before: Option<i64>,
        limit: i64,
    ) -> StoreResult<Vec<(i64, SessionRow)>> {
        on_pool!(self, |pool| {
            let select = SESSION_SELECT.replace(" FROM sessions", ", seq FROM sessions");
            let rows = sqlx::query(AssertSqlSafe(format!(
                "{select} WHERE room_id = $1 AND seq < $2 ORDER BY seq DESC LIMIT $3"
            )))
            .bind(room_id)
            .bind(before.unwrap_or(i64::MAX))
            .bind(limit)
            .fetch_all(pool)
            .await?;
            rows.iter()
                .map(|r| Ok((r.try_get(12)?, session_from_row(r)?)))
                .collect()
        })
    }

    pub async fn open_session_of(&self, room_id: &str) -> StoreResult<Option<SessionRow>> {
        on_pool!(self, |pool| {
            let row = sqlx::query(AssertSqlSafe(format!(
                "{SESSION_SELECT} WHERE room_id = $1 AND state = 'open'"
            )))
            .bind(room_id)
            .fetch_optional(pool)
            .await?;
            row.as_ref().map(session_from_row).transpose()
        })
    }

    pub async fn open_sessions(&self) -> StoreResult<Vec<SessionRow>> {
        on_pool!(self, |pool| {
            let rows = sqlx::query(AssertSqlSafe(format!(
                "{SESSION_SELECT} WHERE state = 'open' ORDER BY seq"
            )))
            .fetch_all(pool)
            .await?;
            rows.iter().map(session_from_row).collect()
        })
    }

    pub async fn mark_session_closed(&self, session_id: &str) -> StoreResult<()> {
        on_pool!(self, |pool| {
            sqlx::query("UPDATE sessions SET state = 'closed', closed_at = $1 WHERE id = $2")
                .bind(now_rfc3339())
                .bind(session_id)
                .execute(pool)
                .await?;
            Ok(())
        })
    }
}

/// The tables holding a session's rows (every one but `sessions`), each with the key
/// its batches delete by (the rowid, or the primary key after `session_id` in the
/// `WITHOUT ROWID` ones), that key's columns, and its rows per batch (checkpoints are
/// large blobs).
const SESSION_TABLES: &[(&str, &str, &str, i64)] = &[
    ("scans", "seq", "seq", 500),
    ("track_points", "(t, track_id)", "t, track_id", 500),
    ("zone_events", "rowid", "rowid", 500),
    ("zone_occupancy", "rowid", "rowid", 500),
    ("tracks", "track_id", "track_id", 500),
    ("checkpoints", "seq", "seq", 2),
    ("session_maps", "session_id", "session_id", 1),
];

impl Store {
    /// Deletes one small batch of a session's rows, from the first of its tables that
    /// has any; 0 when none is left. One short transaction, so ingest never waits long.
    pub async fn delete_session_rows_batch(&self, session_id: &str) -> StoreResult<u64> {
        on_pool!(self, |pool| {
            for (table, key, columns, batch) in SESSION_TABLES {
                let deleted = sqlx::query(AssertSqlSafe(format!(
                    "DELETE FROM {table} WHERE session_id = $1 AND {key} IN \
                 (SELECT {columns} FROM {table} WHERE session_id = $1 LIMIT $2)"
                )))
                .bind(session_id)
                .bind(*batch)
                .execute(pool)
                .await?
                .rows_affected();
                if deleted > 0 {
                    return Ok(deleted);
                }
            }
            Ok(0)
        })
    }

    /// Deletes a closed session's own row (and, by cascade, anything of it still left);
    /// false when there was none. An open session is never deleted here.
    pub async fn delete_closed_session_row(&self, session_id: &str) -> StoreResult<bool> {
        on_pool!(self, |pool| {
            let deleted = sqlx::query("DELETE FROM sessions WHERE id = $1 AND state = 'closed'")
                .bind(session_id)
                .execute(pool)
                .await?
                .rows_affected();
            Ok(deleted > 0)
        })
    }

    /// Closed sessions beyond the newest `keep` of their room (every room), oldest
    /// first, at most `limit` of them.
    pub async fn closed_sessions_beyond(&self, keep: i64, limit: i64) -> StoreResult<Vec<String>> {
        self.session_ids(
            "SELECT id FROM (SELECT id, state, seq, ROW_NUMBER() OVER \
             (PARTITION BY room_id ORDER BY seq DESC) AS newer FROM sessions) ranked \
             WHERE newer > $1 AND state = 'closed' ORDER BY seq LIMIT $2",
            keep,
            limit,
        )
        .await
    }

    /// One column of a session's row (`None` when the session or the value is missing);
    /// `column` is one of this module's constants, never outside text.
    pub(super) async fn session_field<T>(
        &self,
        session_id: &str,
        column: &'static str,
    ) -> StoreResult<Option<T>>
    where
        T: Column + Send + Unpin,
    {
        on_pool!(self, |pool| {
            let row = sqlx::query(AssertSqlSafe(format!(
                "SELECT {column} FROM sessions WHERE id = $1"
            )))
            .bind(session_id)
            .fetch_optional(pool)
            .await?;
            Ok(row
                .map(|r| r.try_get::<Option<T>, _>(0))
                .transpose()?
                .flatten())
        })
    }

    /// The session ids (first column) of a query of retention's, bound to a cutoff and a
    /// limit.
    pub(super) async fn session_ids<A: Param>(
        &self,
        sql: &'static str,
        cutoff: A,
        limit: i64,
    ) -> StoreResult<Vec<String>> {
        on_pool!(self, |pool| {
            let rows = sqlx::query(sql)
                .bind(cutoff)
                .bind(limit)
                .fetch_all(pool)
                .await?;
            rows.iter()
                .map(|r| Ok(r.try_get::<String, _>(0)?))
                .collect()
        })
    }
}

const SESSION_SELECT: &str = "SELECT id, room_id, state, opened_at, closed_at, settings, scans_accepted, \
    scans_processed, scans_duplicate, scans_late, processed_seq, last_frame FROM sessions";

/// [`SESSION_SELECT`] with the table named `s`, for joins.
pub(super) const SESSION_SELECT_S: &str = "SELECT s.id, s.room_id, s.state, s.opened_at, s.closed_at, s.settings, \
    s.scans_accepted, s.scans_processed, s.scans_duplicate, s.scans_late, s.processed_seq, s.last_frame FROM sessions s";

pub(super) fn session_from_row(r: &impl StoreRow) -> StoreResult<SessionRow> {
    Ok(SessionRow {
        id: r.col(0)?,
        room_id: r.col(1)?,
        state: {
            let text: String = r.col(2)?;
            SessionState::parse(&text)
                .ok_or_else(|| StoreError::Corrupt(format!("session state `{text}`")))?
        },
        opened_at: r.col(3)?,
        closed_at: r.col(4)?,
        settings: stored_settings(&r.col::<String>(5)?)?,
        scans_accepted: r.col(6)?,
        scans_processed: r.col(7)?,
        scans_duplicate: r.col(8)?,
        scans_late: r.col(9)?,
        processed_seq: r.col(10)?,
        last_frame: r.col(11)?,
    })
}
