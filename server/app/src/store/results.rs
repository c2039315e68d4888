//! What workers store and readers query: frames, track points and track summaries.

use std::sync::Arc;

use lidarspace_core::pipeline::Frame;
use lidarspace_core::zones::ZoneEvent;
use lidarspace_model::MapSnapshot;
use serde::{Deserialize, Serialize};
use sqlx::{AssertSqlSafe, Row};

use super::events::Occupancy;
use super::{Store, StoreResult};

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
    pub map: Option<Arc<MapSnapshot>>,
    /// The worker's state at a journal position up to `processed_seq`, when one was due.
    pub checkpoint: Option<super::Checkpoint>,
    /// Zone events of these frames.
    pub zone_events: Vec<ZoneEvent>,
    /// Polygon occupancy of these frames by zone and minute.
    pub occupancy: Occupancy,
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

/// Whose track points to read.
#[derive(Clone, Copy)]
pub enum TrackScope<'a> {
    Session(&'a str),
    Room(&'a str),
}

impl Store {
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
}
