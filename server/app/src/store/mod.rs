//! Every database query of the service, behind one small interface.
//!
//! Handlers and workers call [`Store`] methods and never write SQL, so a
//! PostgreSQL backend can take this module's place without touching them.
//! Rooms share no rows, so they could be spread over several servers.

pub mod journal;

use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::time::Duration;

use serde::{Deserialize, Serialize};
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
// Dynamic SQL here is only ever built from constant fragments, never from input.
use sqlx::{AssertSqlSafe, Row, SqlitePool};

use lidarspace_core::pipeline::Frame;

pub type StoreResult<T> = Result<T, StoreError>;

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("database: {0}")]
    Database(#[from] sqlx::Error),
    #[error("database: {0}")]
    Sqlite(#[from] rusqlite::Error),
    #[error("migration: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    #[error("starting the journal writer: {0}")]
    Thread(std::io::Error),
    #[error("stored data is corrupt: {0}")]
    Corrupt(String),
}

impl StoreError {
    /// Whether the failure is the disk or the database being unavailable
    /// (full, locked, read-only), which clients should retry later.
    pub fn is_unavailable(&self) -> bool {
        match self {
            StoreError::Database(sqlx::Error::Database(e)) => {
                let msg = e.message().to_ascii_lowercase();
                msg.contains("full")
                    || msg.contains("locked")
                    || msg.contains("busy")
                    || msg.contains("readonly")
                    || msg.contains("disk i/o")
            }
            StoreError::Database(sqlx::Error::PoolTimedOut | sqlx::Error::Io(_)) => true,
            StoreError::Sqlite(rusqlite::Error::SqliteFailure(e, _)) => matches!(
                e.code,
                rusqlite::ErrorCode::DiskFull
                    | rusqlite::ErrorCode::DatabaseBusy
                    | rusqlite::ErrorCode::DatabaseLocked
                    | rusqlite::ErrorCode::ReadOnly
                    | rusqlite::ErrorCode::SystemIoFailure
                    | rusqlite::ErrorCode::CannotOpen
            ),
            _ => false,
        }
    }
}

/// A room as stored.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RoomRow {
    pub id: String,
    pub name: String,
    pub width_m: f64,
    pub depth_m: f64,
    pub created_at: String,
}

/// A sensor as stored: the API's Sensor fields with the pose flattened.
#[derive(Clone, Debug, PartialEq)]
pub struct SensorRow {
    pub sensor_id: String,
    pub model: Option<String>,
    pub angle_min: f64,
    pub angle_max: f64,
    pub angle_increment: f64,
    pub time_increment: Option<f64>,
    pub scan_time: Option<f64>,
    pub range_min: f64,
    pub range_max: f64,
    pub pose_x: f64,
    pub pose_y: f64,
    pub pose_theta: f64,
}

/// A session as stored.
#[derive(Clone, Debug)]
pub struct SessionRow {
    pub id: String,
    pub room_id: String,
    pub state: String,
    pub opened_at: String,
    pub closed_at: Option<String>,
    /// Pipeline settings JSON copied from the room when the session opened.
    pub settings: String,
    pub scans_accepted: i64,
    pub scans_processed: i64,
    pub scans_duplicate: i64,
    pub scans_late: i64,
    pub processed_seq: i64,
    pub last_frame: Option<String>,
}

/// One scan to append to a session's journal.
#[derive(Clone, Debug)]
pub struct JournalScan {
    pub sensor_id: String,
    pub stamp: f64,
    /// Little-endian f32 per beam.
    pub ranges: Vec<u8>,
    pub intensities: Option<Vec<u8>>,
    pub pose: Option<(f64, f64, f64)>,
}

/// The scans of one ingest request, for [`journal::JournalWriter::commit_group`].
pub struct AppendRequest<'a> {
    pub session_id: &'a str,
    pub scans: &'a [JournalScan],
    /// Scans of the request turned away as late (not journaled).
    pub late: i64,
    /// Scans of the request below the late line that were already in the journal.
    pub late_duplicates: i64,
}

/// One journal row read back for processing.
#[derive(Clone, Debug)]
pub struct JournalRow {
    pub seq: i64,
    pub sensor_id: String,
    pub stamp: f64,
    pub ranges: Vec<u8>,
    pub pose: Option<(f64, f64, f64)>,
}

/// What a worker stores after processing journal rows up to `processed_seq`.
/// Owned, so the journal writer can commit it in its group transaction.
#[derive(Debug)]
pub struct ResultsCommit {
    pub session_id: String,
    pub processed_seq: i64,
    pub processed: i64,
    /// Journal rows found late (older than their sensor's newest processed scan).
    pub late_seqs: Vec<i64>,
    pub frames: Vec<Frame>,
    /// The session's new line map, when it changed.
    pub map: Option<MapRow>,
}

/// A session's stored line map: stamp, segments JSON and static points (LE f32 x, y pairs).
#[derive(Clone, Debug)]
pub struct MapRow {
    pub stamp: f64,
    pub segments_json: String,
    pub static_points: Vec<u8>,
}

/// A token as stored (never the secret).
#[derive(Clone, Debug)]
pub struct TokenRow {
    pub id: String,
    pub scope: String,
    pub room_id: String,
    pub name: String,
    pub created_at: String,
    pub revoked_at: Option<String>,
}

/// One stored track point, with the session it belongs to.
#[derive(Clone, Debug, PartialEq)]
pub struct TrackPointRow {
    pub session_id: String,
    pub track_id: i64,
    pub t: f64,
    pub x: f64,
    pub y: f64,
}

/// Position in the (t, session_id, track_id) order of track points; exclusive.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrackCursor {
    pub t: f64,
    pub session_id: String,
    pub track_id: i64,
}

/// Which track points to read.
pub struct TrackQuery<'a> {
    pub from: Option<f64>,
    pub to: Option<f64>,
    pub after: Option<&'a TrackCursor>,
    pub limit: i64,
}

/// The track summary kept per session.
#[derive(Clone, Debug)]
pub struct TrackRow {
    pub track_id: i64,
    pub first_seen: f64,
    pub last_seen: f64,
}

pub fn now_rfc3339() -> String {
    humantime::format_rfc3339_millis(std::time::SystemTime::now()).to_string()
}

/// The SQLite database of one server.
#[derive(Clone)]
pub struct Store {
    pool: SqlitePool,
    /// The database file (or sqlx's shared in-memory name), for the journal writer's connection.
    filename: PathBuf,
}

impl Store {
    /// Opens (creating when missing) and migrates the database at `url`.
    pub async fn open(url: &str) -> StoreResult<Store> {
        let options = SqliteConnectOptions::from_str(url)?
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            // FULL: a committed transaction survives power loss, which a 202 promises.
            .synchronous(SqliteSynchronous::Full)
            .busy_timeout(Duration::from_secs(5))
            .foreign_keys(true);
        let filename = options.get_filename().to_path_buf();
        let pool = SqlitePoolOptions::new()
            .max_connections(8)
            .acquire_timeout(Duration::from_secs(10))
            .connect_with(options)
            .await?;
        sqlx::migrate!("../../migrations").run(&pool).await?;
        Ok(Store { pool, filename })
    }

    fn filename(&self) -> &Path {
        &self.filename
    }

    pub async fn ping(&self) -> StoreResult<()> {
        sqlx::query("SELECT 1").execute(&self.pool).await?;
        Ok(())
    }

    pub async fn integrity_check(&self) -> StoreResult<String> {
        let row = sqlx::query("PRAGMA integrity_check")
            .fetch_one(&self.pool)
            .await?;
        Ok(row.try_get::<String, _>(0)?)
    }

    // ---- rooms ----

    pub async fn create_room(&self, room: &RoomRow, settings_json: &str) -> StoreResult<()> {
        sqlx::query("INSERT INTO rooms (id, name, width_m, depth_m, created_at, settings) VALUES (?, ?, ?, ?, ?, ?)")
            .bind(&room.id)
            .bind(&room.name)
            .bind(room.width_m)
            .bind(room.depth_m)
            .bind(&room.created_at)
            .bind(settings_json)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    pub async fn list_rooms(&self) -> StoreResult<Vec<RoomRow>> {
        let rows = sqlx::query(
            "SELECT id, name, width_m, depth_m, created_at FROM rooms ORDER BY created_at, id",
        )
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(room_from_row).collect()
    }

    pub async fn get_room(&self, room_id: &str) -> StoreResult<Option<RoomRow>> {
        let row =
            sqlx::query("SELECT id, name, width_m, depth_m, created_at FROM rooms WHERE id = ?")
                .bind(room_id)
                .fetch_optional(&self.pool)
                .await?;
        row.as_ref().map(room_from_row).transpose()
    }

    pub async fn room_settings(&self, room_id: &str) -> StoreResult<Option<String>> {
        let row = sqlx::query("SELECT settings FROM rooms WHERE id = ?")
            .bind(room_id)
            .fetch_optional(&self.pool)
            .await?;
        Ok(row.map(|r| r.try_get::<String, _>(0)).transpose()?)
    }

    pub async fn set_room_settings(&self, room_id: &str, settings_json: &str) -> StoreResult<bool> {
        let done = sqlx::query("UPDATE rooms SET settings = ? WHERE id = ?")
            .bind(settings_json)
            .bind(room_id)
            .execute(&self.pool)
            .await?;
        Ok(done.rows_affected() > 0)
    }

    // ---- sensors ----

    /// Creates or replaces a sensor; returns true when it was created. The pose joins the history.
    pub async fn upsert_sensor(&self, room_id: &str, sensor: &SensorRow) -> StoreResult<bool> {
        // IMMEDIATE: this transaction reads before it writes, and a deferred one would fail
        // with SQLITE_BUSY (no busy wait) when the journal writer commits in between.
        let mut tx = self.pool.begin_with("BEGIN IMMEDIATE").await?;
        let existed = sqlx::query("SELECT 1 FROM sensors WHERE room_id = ? AND sensor_id = ?")
            .bind(room_id)
            .bind(&sensor.sensor_id)
            .fetch_optional(&mut *tx)
            .await?
            .is_some();
        let now = now_rfc3339();
        sqlx::query(
            "INSERT INTO sensors (room_id, sensor_id, model, angle_min, angle_max, angle_increment, time_increment, \
             scan_time, range_min, range_max, pose_x, pose_y, pose_theta, updated_at) \
             VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?) \
             ON CONFLICT (room_id, sensor_id) DO UPDATE SET model = excluded.model, angle_min = excluded.angle_min, \
             angle_max = excluded.angle_max, angle_increment = excluded.angle_increment, \
             time_increment = excluded.time_increment, scan_time = excluded.scan_time, range_min = excluded.range_min, \
             range_max = excluded.range_max, pose_x = excluded.pose_x, pose_y = excluded.pose_y, \
             pose_theta = excluded.pose_theta, updated_at = excluded.updated_at",
        )
        .bind(room_id)
        .bind(&sensor.sensor_id)
        .bind(&sensor.model)
        .bind(sensor.angle_min)
        .bind(sensor.angle_max)
        .bind(sensor.angle_increment)
        .bind(sensor.time_increment)
        .bind(sensor.scan_time)
        .bind(sensor.range_min)
        .bind(sensor.range_max)
        .bind(sensor.pose_x)
        .bind(sensor.pose_y)
        .bind(sensor.pose_theta)
        .bind(&now)
        .execute(&mut *tx)
        .await?;
        insert_pose_history(
            &mut tx,
            room_id,
            &sensor.sensor_id,
            (sensor.pose_x, sensor.pose_y, sensor.pose_theta),
            "put",
            &now,
        )
        .await?;
        tx.commit().await?;
        Ok(!existed)
    }

    pub async fn list_sensors(&self, room_id: &str) -> StoreResult<Vec<SensorRow>> {
        let rows = sqlx::query(
            "SELECT sensor_id, model, angle_min, angle_max, angle_increment, time_increment, scan_time, range_min, \
             range_max, pose_x, pose_y, pose_theta FROM sensors WHERE room_id = ? ORDER BY sensor_id",
        )
        .bind(room_id)
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|r| {
                Ok(SensorRow {
                    sensor_id: r.try_get(0)?,
                    model: r.try_get(1)?,
                    angle_min: r.try_get(2)?,
                    angle_max: r.try_get(3)?,
                    angle_increment: r.try_get(4)?,
                    time_increment: r.try_get(5)?,
                    scan_time: r.try_get(6)?,
                    range_min: r.try_get(7)?,
                    range_max: r.try_get(8)?,
                    pose_x: r.try_get(9)?,
                    pose_y: r.try_get(10)?,
                    pose_theta: r.try_get(11)?,
                })
            })
            .collect()
    }

    // ---- sessions ----

    /// Opens a new session in a room. Fails on the unique index if one is already open.
    pub async fn create_session(
        &self,
        id: &str,
        room_id: &str,
        settings_json: &str,
    ) -> StoreResult<SessionRow> {
        let opened_at = now_rfc3339();
        sqlx::query(
            "INSERT INTO sessions (id, room_id, seq, state, opened_at, settings) \
             VALUES (?, ?, (SELECT COALESCE(MAX(seq), 0) + 1 FROM sessions), 'open', ?, ?)",
        )
        .bind(id)
        .bind(room_id)
        .bind(&opened_at)
        .bind(settings_json)
        .execute(&self.pool)
        .await?;
        self.get_session(id)
            .await?
            .ok_or_else(|| StoreError::Corrupt(format!("session {id} vanished")))
    }

    pub async fn get_session(&self, session_id: &str) -> StoreResult<Option<SessionRow>> {
        let row = sqlx::query(AssertSqlSafe(format!("{SESSION_SELECT} WHERE id = ?")))
            .bind(session_id)
            .fetch_optional(&self.pool)
            .await?;
        row.as_ref().map(session_from_row).transpose()
    }

    pub async fn list_sessions(&self, room_id: &str) -> StoreResult<Vec<SessionRow>> {
        let rows = sqlx::query(AssertSqlSafe(format!(
            "{SESSION_SELECT} WHERE room_id = ? ORDER BY seq DESC"
        )))
        .bind(room_id)
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(session_from_row).collect()
    }

    pub async fn open_session_of(&self, room_id: &str) -> StoreResult<Option<SessionRow>> {
        let row = sqlx::query(AssertSqlSafe(format!(
            "{SESSION_SELECT} WHERE room_id = ? AND state = 'open'"
        )))
        .bind(room_id)
        .fetch_optional(&self.pool)
        .await?;
        row.as_ref().map(session_from_row).transpose()
    }

    pub async fn open_sessions(&self) -> StoreResult<Vec<SessionRow>> {
        let rows = sqlx::query(AssertSqlSafe(format!(
            "{SESSION_SELECT} WHERE state = 'open' ORDER BY seq"
        )))
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(session_from_row).collect()
    }

    /// Journal rows of open sessions not yet handed to the pipeline (the journal depth at start).
    pub async fn journal_backlog(&self) -> StoreResult<i64> {
        let row = sqlx::query(
            "SELECT COUNT(*) FROM scans JOIN sessions ON scans.session_id = sessions.id \
             WHERE sessions.state = 'open' AND scans.seq > sessions.processed_seq",
        )
        .fetch_one(&self.pool)
        .await?;
        Ok(row.try_get::<i64, _>(0)?)
    }

    pub async fn mark_session_closed(&self, session_id: &str) -> StoreResult<()> {
        sqlx::query("UPDATE sessions SET state = 'closed', closed_at = ? WHERE id = ?")
            .bind(now_rfc3339())
            .bind(session_id)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    // ---- journal ----
    /// Journal rows appended after `after_seq`, in append order.
    pub async fn journal_after(
        &self,
        session_id: &str,
        after_seq: i64,
        limit: i64,
    ) -> StoreResult<Vec<JournalRow>> {
        // `+session_id` keeps SQLite off scans_by_stamp, which would visit (and sort)
        // every row of the session for each chunk; walking seq from `after_seq`
        // reads only what came after, the other sessions' rows without their blobs.
        let rows = sqlx::query(
            "SELECT seq, sensor_id, stamp, ranges, pose_x, pose_y, pose_theta FROM scans \
             WHERE +session_id = ? AND seq > ? ORDER BY seq LIMIT ?",
        )
        .bind(session_id)
        .bind(after_seq)
        .bind(limit)
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(journal_from_row).collect()
    }

    /// Already-processed, non-late journal rows in stamp order after `after` (stamp, seq),
    /// for rebuilding a worker's pipeline after a restart.
    pub async fn journal_processed_by_stamp(
        &self,
        session_id: &str,
        up_to_seq: i64,
        after: Option<(f64, i64)>,
        limit: i64,
    ) -> StoreResult<Vec<JournalRow>> {
        let (stamp, seq) = after.unwrap_or((f64::NEG_INFINITY, i64::MIN));
        let rows = sqlx::query(
            "SELECT seq, sensor_id, stamp, ranges, pose_x, pose_y, pose_theta FROM scans \
             WHERE session_id = ? AND seq <= ? AND late = 0 AND (stamp > ? OR (stamp = ? AND seq > ?)) \
             ORDER BY stamp, seq LIMIT ?",
        )
        .bind(session_id)
        .bind(up_to_seq)
        .bind(stamp)
        .bind(stamp)
        .bind(seq)
        .bind(limit)
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(journal_from_row).collect()
    }

    // ---- results ----

    pub async fn session_track_summaries(&self, session_id: &str) -> StoreResult<Vec<TrackRow>> {
        let rows = sqlx::query("SELECT track_id, first_seen, last_seen FROM tracks WHERE session_id = ? ORDER BY track_id")
            .bind(session_id)
            .fetch_all(&self.pool)
            .await?;
        rows.iter()
            .map(|r| {
                Ok(TrackRow {
                    track_id: r.try_get(0)?,
                    first_seen: r.try_get(1)?,
                    last_seen: r.try_get(2)?,
                })
            })
            .collect()
    }

    /// Track points of one session, or of every session of a room, in (t, session_id, track_id) order.
    pub async fn track_points(
        &self,
        scope: TrackScope<'_>,
        query: &TrackQuery<'_>,
    ) -> StoreResult<Vec<TrackPointRow>> {
        let (filter, key) = match scope {
            TrackScope::Session(id) => ("p.session_id = ?", id),
            TrackScope::Room(id) => (
                "p.session_id IN (SELECT id FROM sessions WHERE room_id = ?)",
                id,
            ),
        };
        let (ct, cs, ctr) = match query.after {
            Some(c) => (c.t, c.session_id.as_str(), c.track_id),
            None => (f64::NEG_INFINITY, "", i64::MIN),
        };
        let sql = format!(
            "SELECT p.session_id, p.track_id, p.t, p.x, p.y FROM track_points p WHERE {filter} \
             AND p.t >= ? AND p.t <= ? AND (p.t, p.session_id, p.track_id) > (?, ?, ?) \
             ORDER BY p.t, p.session_id, p.track_id LIMIT ?"
        );
        let rows = sqlx::query(AssertSqlSafe(sql))
            .bind(key)
            // The cursor's time as the lower bound too: SQLite then seeks the index to
            // it instead of scanning from `from` (a row-value bound alone is no range).
            .bind(query.from.unwrap_or(f64::NEG_INFINITY).max(ct))
            .bind(query.to.unwrap_or(f64::INFINITY))
            .bind(ct)
            .bind(cs)
            .bind(ctr)
            .bind(query.limit)
            .fetch_all(&self.pool)
            .await?;
        rows.iter()
            .map(|r| {
                Ok(TrackPointRow {
                    session_id: r.try_get(0)?,
                    track_id: r.try_get(1)?,
                    t: r.try_get(2)?,
                    x: r.try_get(3)?,
                    y: r.try_get(4)?,
                })
            })
            .collect()
    }

    // ---- maps ----

    /// The stored map of a session: (stamp, segments JSON, static points).
    pub async fn load_map(&self, session_id: &str) -> StoreResult<Option<(f64, String, Vec<u8>)>> {
        let row = sqlx::query(
            "SELECT stamp, segments, static_points FROM session_maps WHERE session_id = ?",
        )
        .bind(session_id)
        .fetch_optional(&self.pool)
        .await?;
        match row {
            Some(r) => Ok(Some((r.try_get(0)?, r.try_get(1)?, r.try_get(2)?))),
            None => Ok(None),
        }
    }

    // ---- live tickets ----

    /// Stores a ticket for `room_id`, bound to the token that asked for it (None: the
    /// admin token), after deleting the tickets that have expired by `now` (only those:
    /// the others are valid whatever the TTL).
    pub async fn create_ticket(
        &self,
        ticket_hash: &[u8],
        room_id: &str,
        token_id: Option<&str>,
        now: f64,
        expires_at: f64,
    ) -> StoreResult<()> {
        sqlx::query("DELETE FROM live_tickets WHERE expires_at < ?")
            .bind(now)
            .execute(&self.pool)
            .await?;
        sqlx::query(
            "INSERT INTO live_tickets (ticket_hash, room_id, token_id, expires_at) VALUES (?, ?, ?, ?)",
        )
        .bind(ticket_hash)
        .bind(room_id)
        .bind(token_id)
        .bind(expires_at)
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    /// Redeems a ticket once: returns its room and token (None: the admin's) when it
    /// exists, has not expired and its token is not revoked, and deletes it.
    pub async fn redeem_ticket(
        &self,
        ticket_hash: &[u8],
        now: f64,
    ) -> StoreResult<Option<(String, Option<String>)>> {
        let row = sqlx::query(
            "DELETE FROM live_tickets WHERE ticket_hash = ? \
             RETURNING room_id, expires_at, token_id, \
             token_id IS NULL OR EXISTS (SELECT 1 FROM tokens t \
                 WHERE t.id = live_tickets.token_id AND t.revoked_at IS NULL)",
        )
        .bind(ticket_hash)
        .fetch_optional(&self.pool)
        .await?;
        match row {
            Some(r) => {
                let expires_at: f64 = r.try_get(1)?;
                let token_live: bool = r.try_get(3)?;
                if expires_at < now || !token_live {
                    return Ok(None);
                }
                Ok(Some((r.try_get(0)?, r.try_get(2)?)))
            }
            None => Ok(None),
        }
    }

    /// Whether the token with this id exists and is not revoked.
    pub async fn token_is_live(&self, id: &str) -> StoreResult<bool> {
        let row = sqlx::query("SELECT 1 FROM tokens WHERE id = ? AND revoked_at IS NULL")
            .bind(id)
            .fetch_optional(&self.pool)
            .await?;
        Ok(row.is_some())
    }

    // ---- tokens ----

    pub async fn create_token(&self, token: &TokenRow, token_hash: &[u8]) -> StoreResult<()> {
        sqlx::query("INSERT INTO tokens (id, scope, room_id, name, token_hash, created_at) VALUES (?, ?, ?, ?, ?, ?)")
            .bind(&token.id)
            .bind(&token.scope)
            .bind(&token.room_id)
            .bind(&token.name)
            .bind(token_hash)
            .bind(&token.created_at)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    pub async fn list_tokens(&self) -> StoreResult<Vec<TokenRow>> {
        let rows = sqlx::query("SELECT id, scope, room_id, name, created_at, revoked_at FROM tokens ORDER BY created_at, id")
            .fetch_all(&self.pool)
            .await?;
        rows.iter().map(token_from_row).collect()
    }

    /// Revokes a token; false when there is no such token.
    pub async fn revoke_token(&self, id: &str) -> StoreResult<bool> {
        let mut tx = self.pool.begin().await?;
        let done =
            sqlx::query("UPDATE tokens SET revoked_at = COALESCE(revoked_at, ?) WHERE id = ?")
                .bind(now_rfc3339())
                .bind(id)
                .execute(&mut *tx)
                .await?;
        // Its tickets die with it.
        sqlx::query("DELETE FROM live_tickets WHERE token_id = ?")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(done.rows_affected() > 0)
    }

    /// The live (not revoked) token with this hash, with its stored hash for a constant-time check.
    pub async fn token_by_hash(
        &self,
        token_hash: &[u8],
    ) -> StoreResult<Option<(TokenRow, Vec<u8>)>> {
        let row = sqlx::query(
            "SELECT id, scope, room_id, name, created_at, revoked_at, token_hash FROM tokens \
             WHERE token_hash = ? AND revoked_at IS NULL",
        )
        .bind(token_hash)
        .fetch_optional(&self.pool)
        .await?;
        match row {
            Some(r) => Ok(Some((token_from_row(&r)?, r.try_get(6)?))),
            None => Ok(None),
        }
    }

    // ---- calibrations ----

    /// Stores a calibration and writes `poses` (empty unless it is applied) to the room's
    /// sensors, in one transaction: a listed calibration marked applied is always in effect
    /// for the sensors that still exist. Old poses stay in `sensor_pose_history`; the new
    /// ones enter it with source `calibration:<id>`.
    pub async fn insert_calibration(
        &self,
        calibration: &CalibrationRow,
        poses: &[(String, (f64, f64, f64))],
    ) -> StoreResult<()> {
        let mut tx = self.pool.begin().await?;
        sqlx::query(
            "INSERT INTO calibrations (id, room_id, seq, created_at, applied, rms_m, inputs, settings, poses, placements) \
             VALUES (?, ?, (SELECT COALESCE(MAX(seq), 0) + 1 FROM calibrations), ?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(&calibration.id)
        .bind(&calibration.room_id)
        .bind(&calibration.created_at)
        .bind(calibration.applied)
        .bind(calibration.rms_m)
        .bind(&calibration.inputs_json)
        .bind(&calibration.settings_json)
        .bind(&calibration.poses_json)
        .bind(&calibration.placements_json)
        .execute(&mut *tx)
        .await?;
        let source = format!("calibration:{}", calibration.id);
        for (sensor_id, (x, y, theta)) in poses {
            sqlx::query("UPDATE sensors SET pose_x = ?, pose_y = ?, pose_theta = ?, updated_at = ? WHERE room_id = ? AND sensor_id = ?")
                .bind(x)
                .bind(y)
                .bind(theta)
                .bind(&calibration.created_at)
                .bind(&calibration.room_id)
                .bind(sensor_id)
                .execute(&mut *tx)
                .await?;
            insert_pose_history(
                &mut tx,
                &calibration.room_id,
                sensor_id,
                (*x, *y, *theta),
                &source,
                &calibration.created_at,
            )
            .await?;
        }
        tx.commit().await?;
        Ok(())
    }

    /// A room's calibrations, newest first.
    pub async fn list_calibrations(&self, room_id: &str) -> StoreResult<Vec<CalibrationRow>> {
        let rows = sqlx::query(
            "SELECT id, room_id, created_at, applied, rms_m, inputs, settings, poses, placements \
             FROM calibrations WHERE room_id = ? ORDER BY seq DESC",
        )
        .bind(room_id)
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|r| {
                Ok(CalibrationRow {
                    id: r.try_get(0)?,
                    room_id: r.try_get(1)?,
                    created_at: r.try_get(2)?,
                    applied: r.try_get(3)?,
                    rms_m: r.try_get(4)?,
                    inputs_json: r.try_get(5)?,
                    settings_json: r.try_get(6)?,
                    poses_json: r.try_get(7)?,
                    placements_json: r.try_get(8)?,
                })
            })
            .collect()
    }
}

/// A calibration as stored; the JSON columns are written and read by `api::calibrations`.
#[derive(Clone, Debug, PartialEq)]
pub struct CalibrationRow {
    pub id: String,
    pub room_id: String,
    pub created_at: String,
    /// Whether the poses were written to the room's sensors.
    pub applied: bool,
    /// RMS distance of the rod sightings to their solved spots, metres.
    pub rms_m: f64,
    /// Summary of the inputs (frame, sensors, scans per placement, known positions).
    pub inputs_json: String,
    /// The calibration settings used.
    pub settings_json: String,
    /// The solved pose per sensor id.
    pub poses_json: String,
    /// The rod centre per placement.
    pub placements_json: String,
}

/// Whose track points to read.
#[derive(Clone, Copy)]
pub enum TrackScope<'a> {
    Session(&'a str),
    Room(&'a str),
}

const SESSION_SELECT: &str = "SELECT id, room_id, state, opened_at, closed_at, settings, scans_accepted, \
    scans_processed, scans_duplicate, scans_late, processed_seq, last_frame FROM sessions";

fn room_from_row(r: &sqlx::sqlite::SqliteRow) -> StoreResult<RoomRow> {
    Ok(RoomRow {
        id: r.try_get(0)?,
        name: r.try_get(1)?,
        width_m: r.try_get(2)?,
        depth_m: r.try_get(3)?,
        created_at: r.try_get(4)?,
    })
}

fn session_from_row(r: &sqlx::sqlite::SqliteRow) -> StoreResult<SessionRow> {
    Ok(SessionRow {
        id: r.try_get(0)?,
        room_id: r.try_get(1)?,
        state: r.try_get(2)?,
        opened_at: r.try_get(3)?,
        closed_at: r.try_get(4)?,
        settings: r.try_get(5)?,
        scans_accepted: r.try_get(6)?,
        scans_processed: r.try_get(7)?,
        scans_duplicate: r.try_get(8)?,
        scans_late: r.try_get(9)?,
        processed_seq: r.try_get(10)?,
        last_frame: r.try_get(11)?,
    })
}

fn journal_from_row(r: &sqlx::sqlite::SqliteRow) -> StoreResult<JournalRow> {
    let x: Option<f64> = r.try_get(4)?;
    let y: Option<f64> = r.try_get(5)?;
    let theta: Option<f64> = r.try_get(6)?;
    Ok(JournalRow {
        seq: r.try_get(0)?,
        sensor_id: r.try_get(1)?,
        stamp: r.try_get(2)?,
        ranges: r.try_get(3)?,
        pose: match (x, y, theta) {
            (Some(x), Some(y), Some(theta)) => Some((x, y, theta)),
            _ => None,
        },
    })
}

fn token_from_row(r: &sqlx::sqlite::SqliteRow) -> StoreResult<TokenRow> {
    Ok(TokenRow {
        id: r.try_get(0)?,
        scope: r.try_get(1)?,
        room_id: r.try_get(2)?,
        name: r.try_get(3)?,
        created_at: r.try_get(4)?,
        revoked_at: r.try_get(5)?,
    })
}

async fn insert_pose_history(
    tx: &mut sqlx::Transaction<'_, sqlx::Sqlite>,
    room_id: &str,
    sensor_id: &str,
    (x, y, theta): (f64, f64, f64),
    source: &str,
    now: &str,
) -> StoreResult<()> {
    sqlx::query("INSERT INTO sensor_pose_history (room_id, sensor_id, pose_x, pose_y, pose_theta, source, changed_at) VALUES (?, ?, ?, ?, ?, ?, ?)")
        .bind(room_id)
        .bind(sensor_id)
        .bind(x)
        .bind(y)
        .bind(theta)
        .bind(source)
        .bind(now)
        .execute(&mut **tx)
        .await?;
    Ok(())
}

/// Encodes ranges as little-endian f32 (NaN = no return), the journal's compact form.
pub fn encode_f32s(values: impl IntoIterator<Item = f32>) -> Vec<u8> {
    values.into_iter().flat_map(f32::to_le_bytes).collect()
}

/// Decodes little-endian f32s; None when the length is not a multiple of 4.
pub fn decode_f32s(bytes: &[u8]) -> Option<Vec<f32>> {
    bytes.len().is_multiple_of(4).then(|| {
        bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    })
}

// ---- recordings and retention (GET .../scans, session::retention) ----

/// One journaled scan as a recording gives it back.
#[derive(Clone, Debug)]
pub struct RecordedScan {
    pub seq: i64,
    pub sensor_id: String,
    pub stamp: f64,
    /// Little-endian f32 per beam, NaN = no return.
    pub ranges: Vec<u8>,
    pub intensities: Option<Vec<u8>>,
    pub pose: Option<(f64, f64, f64)>,
}

impl Store {
    /// The newest journal seq of a session (0 when it has none): a recording stops
    /// there, so scans arriving while it streams cannot slip in behind its position.
    pub async fn journal_last_seq(&self, session_id: &str) -> StoreResult<i64> {
        let row = sqlx::query("SELECT COALESCE(MAX(seq), 0) FROM scans WHERE session_id = ?")
            .bind(session_id)
            .fetch_one(&self.pool)
            .await?;
        Ok(row.try_get(0)?)
    }

    /// Journal rows of a session with seq <= `up_to_seq`, not found late, in
    /// (stamp, seq) order after `after`: one page of a recording.
    pub async fn recorded_scans(
        &self,
        session_id: &str,
        up_to_seq: i64,
        after: Option<(f64, i64)>,
        limit: i64,
    ) -> StoreResult<Vec<RecordedScan>> {
        let (stamp, seq) = after.unwrap_or((f64::NEG_INFINITY, i64::MIN));
        let rows = sqlx::query(
            // `stamp >= ?` lets SQLite seek `scans_by_stamp` to the page start; the OR alone is no range.
            "SELECT seq, sensor_id, stamp, ranges, intensities, pose_x, pose_y, pose_theta FROM scans \
             WHERE session_id = ? AND stamp >= ? AND seq <= ? AND late = 0 AND (stamp > ? OR (stamp = ? AND seq > ?)) \
             ORDER BY stamp, seq LIMIT ?",
        )
        .bind(session_id)
        .bind(stamp)
        .bind(up_to_seq)
        .bind(stamp)
        .bind(stamp)
        .bind(seq)
        .bind(limit)
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|r| {
                let x: Option<f64> = r.try_get(5)?;
                let y: Option<f64> = r.try_get(6)?;
                let theta: Option<f64> = r.try_get(7)?;
                Ok(RecordedScan {
                    seq: r.try_get(0)?,
                    sensor_id: r.try_get(1)?,
                    stamp: r.try_get(2)?,
                    ranges: r.try_get(3)?,
                    intensities: r.try_get(4)?,
                    pose: match (x, y, theta) {
                        (Some(x), Some(y), Some(theta)) => Some((x, y, theta)),
                        _ => None,
                    },
                })
            })
            .collect()
    }

    /// When pruning of the session's journal began (RFC 3339), if it has.
    pub async fn journal_pruned_at(&self, session_id: &str) -> StoreResult<Option<String>> {
        let row = sqlx::query("SELECT journal_pruned_at FROM sessions WHERE id = ?")
            .bind(session_id)
            .fetch_optional(&self.pool)
            .await?;
        Ok(row
            .map(|r| r.try_get::<Option<String>, _>(0))
            .transpose()?
            .flatten())
    }

    /// Closed sessions, closed before `closed_before` (RFC 3339, the format of
    /// `closed_at`), that still have journal rows.
    pub async fn sessions_to_prune(
        &self,
        closed_before: &str,
        limit: i64,
    ) -> StoreResult<Vec<String>> {
        let rows = sqlx::query(
            "SELECT s.id FROM sessions s WHERE s.state = 'closed' AND s.closed_at < ? \
             AND EXISTS (SELECT 1 FROM scans j WHERE j.session_id = s.id) ORDER BY s.seq LIMIT ?",
        )
        .bind(closed_before)
        .bind(limit)
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|r| Ok(r.try_get::<String, _>(0)?))
            .collect()
    }

    /// Deletes up to `limit` processed journal rows of a closed session in one short
    /// transaction, marking the session pruned first; returns how many went.
    /// Rows past the session's processed position are never deleted.
    pub async fn prune_journal_batch(&self, session_id: &str, limit: i64) -> StoreResult<u64> {
        let mut tx = self.pool.begin().await?;
        sqlx::query(
            "UPDATE sessions SET journal_pruned_at = COALESCE(journal_pruned_at, ?) \
             WHERE id = ? AND state = 'closed'",
        )
        .bind(now_rfc3339())
        .bind(session_id)
        .execute(&mut *tx)
        .await?;
        let done = sqlx::query(
            "DELETE FROM scans WHERE seq IN (SELECT seq FROM scans WHERE session_id = ? \
             AND seq <= (SELECT processed_seq FROM sessions WHERE id = ? AND state = 'closed') LIMIT ?)",
        )
        .bind(session_id)
        .bind(session_id)
        .bind(limit)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(done.rows_affected())
    }
}
