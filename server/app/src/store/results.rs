//! What workers store and readers query: frames, track points and track summaries.

use std::sync::Arc;

use lidarspace_core::pipeline::Frame;
use lidarspace_core::summary::PathLengths;
use lidarspace_core::zones::ZoneEvent;
use lidarspace_model::MapSnapshot;
use serde::{Deserialize, Serialize};
use sqlx::{AssertSqlSafe, Row};

use super::events::Occupancy;
use super::{Dialect, Store, StoreResult, now_rfc3339};

/// Points read per query when walking a whole session.
const WALK_PAGE_POINTS: i64 = 5_000;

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
    /// The lease token the worker runs under on a shared database (`leases`):
    /// stored only while the lease still has it. None on SQLite.
    pub lease_token: Option<i64>,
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
    /// Distance walked (metres) and points, stored once the track's points were
    /// pruned by retention; None while the points are there to walk.
    pub walked: Option<(f64, u64)>,
}

/// Whose track points to read.
#[derive(Clone, Copy)]
pub enum TrackScope<'a> {
    Session(&'a str),
    Room(&'a str),
}

impl Store {
    pub async fn session_track_summaries(&self, session_id: &str) -> StoreResult<Vec<TrackRow>> {
        on_pool!(self, |pool| {
            let rows = sqlx::query(
                "SELECT track_id, first_seen, last_seen, distance_m, points FROM tracks \
             WHERE session_id = $1 ORDER BY track_id",
            )
            .bind(session_id)
            .fetch_all(pool)
            .await?;
            rows.iter()
                .map(|r| {
                    let distance: Option<f64> = r.try_get(3)?;
                    let points: Option<i64> = r.try_get(4)?;
                    Ok(TrackRow {
                        track_id: r.try_get(0)?,
                        first_seen: r.try_get(1)?,
                        last_seen: r.try_get(2)?,
                        walked: distance.zip(points).map(|(d, n)| (d, n.max(0) as u64)),
                    })
                })
                .collect()
        })
    }

    /// Walks every stored point of a session once, in time order, a page at a time:
    /// per track the distance and point count (what the summary serves), going on
    /// from what the track's pruned points walked (open-session retention). One read
    /// transaction, so a pruning batch committed meanwhile is seen entirely or not at all.
    pub async fn session_path_lengths(&self, session_id: &str) -> StoreResult<PathLengths> {
        on_pool!(self, |pool| {
            let mut walked = PathLengths::default();
            let mut tx = pool.begin().await?;
            let prefixes = sqlx::query(
                "SELECT track_id, pruned_distance_m, pruned_points, pruned_last_x, pruned_last_y \
             FROM tracks WHERE session_id = $1 AND pruned_points IS NOT NULL",
            )
            .bind(session_id)
            .fetch_all(&mut *tx)
            .await?;
            for r in &prefixes {
                walked.resume(
                    r.try_get(0)?,
                    r.try_get(1)?,
                    r.try_get::<i64, _>(2)?.max(0) as u64,
                    (r.try_get(3)?, r.try_get(4)?),
                );
            }
            let (mut after_t, mut after_track) = (f64::NEG_INFINITY, i64::MIN);
            loop {
                let rows = sqlx::query(
                    "SELECT track_id, t, x, y FROM track_points WHERE session_id = $1 AND t >= $2 \
                 AND (t, track_id) > ($3, $4) ORDER BY t, track_id LIMIT $5",
                )
                .bind(session_id)
                .bind(after_t)
                .bind(after_t)
                .bind(after_track)
                .bind(WALK_PAGE_POINTS)
                .fetch_all(&mut *tx)
                .await?;
                for r in &rows {
                    after_track = r.try_get(0)?;
                    after_t = r.try_get(1)?;
                    walked.add(after_track, after_t, r.try_get(2)?, r.try_get(3)?);
                }
                if (rows.len() as i64) < WALK_PAGE_POINTS {
                    tx.commit().await?;
                    return Ok(walked);
                }
            }
        })
    }

    /// Open sessions whose newest frame is stamped more than `keep_s` (scan time)
    /// after their oldest track point: with the cutoff (newest frame stamp minus
    /// `keep_s`) before which their points go.
    pub async fn open_sessions_with_old_track_points(
        &self,
        keep_s: f64,
        limit: i64,
    ) -> StoreResult<Vec<(String, f64)>> {
        on_pool!(self, |pool| {
            let rows = sqlx::query(AssertSqlSafe(format!(
                "SELECT id, cutoff FROM (SELECT s.id, s.seq, \
             {} - $1 AS cutoff FROM sessions s \
             WHERE s.state = 'open' AND s.last_frame IS NOT NULL) c \
             WHERE cutoff IS NOT NULL AND EXISTS (SELECT 1 FROM track_points p \
             WHERE p.session_id = c.id AND p.t < c.cutoff) ORDER BY seq LIMIT $2",
                pool.json_number("s.last_frame", "stamp")
            )))
            .bind(keep_s)
            .bind(limit)
            .fetch_all(pool)
            .await?;
            rows.iter()
                .map(|r| Ok((r.try_get::<String, _>(0)?, r.try_get::<f64, _>(1)?)))
                .collect()
        })
    }

    /// Deletes up to `limit` of the oldest track points of an open session stamped
    /// before `before_t`, in one short transaction that first adds what they walked
    /// to their tracks' pruned prefix (so the summary stays the same) and records
    /// the cutoff (so a replay does not store them again); returns how many went.
    pub async fn prune_open_track_points_batch(
        &self,
        session_id: &str,
        before_t: f64,
        limit: i64,
    ) -> StoreResult<u64> {
        on_pool!(self, |pool| {
            let mut tx = pool.begin_writing().await?;
            let marked = sqlx::query(AssertSqlSafe(format!(
                "UPDATE sessions SET track_points_pruned_before = \
             {}(COALESCE(track_points_pruned_before, $1), $2) WHERE id = $3 AND state = 'open'",
                pool.greatest()
            )))
            .bind(before_t)
            .bind(before_t)
            .bind(session_id)
            .execute(&mut *tx)
            .await?;
            if marked.rows_affected() == 0 {
                // Closed meanwhile: the closed sessions' retention takes it from here.
                return Ok(0);
            }
            let rows = sqlx::query(
                "SELECT track_id, t, x, y FROM track_points WHERE session_id = $1 AND t < $2 \
             ORDER BY t, track_id LIMIT $3",
            )
            .bind(session_id)
            .bind(before_t)
            .bind(limit)
            .fetch_all(&mut *tx)
            .await?;
            let mut points = Vec::with_capacity(rows.len());
            for r in &rows {
                points.push((
                    r.try_get::<i64, _>(0)?,
                    r.try_get::<f64, _>(1)?,
                    r.try_get::<f64, _>(2)?,
                    r.try_get::<f64, _>(3)?,
                ));
            }
            let Some(&(last_track, last_t, _, _)) = points.last() else {
                tx.commit().await?;
                return Ok(0);
            };
            let mut track_ids: Vec<i64> = points.iter().map(|p| p.0).collect();
            track_ids.sort_unstable();
            track_ids.dedup();
            let mut walked = PathLengths::default();
            for &track_id in &track_ids {
                let prefix = sqlx::query(
                "SELECT pruned_distance_m, pruned_points, pruned_last_x, pruned_last_y FROM tracks \
                 WHERE session_id = $1 AND track_id = $2 AND pruned_points IS NOT NULL",
            )
            .bind(session_id)
            .bind(track_id)
            .fetch_optional(&mut *tx)
            .await?;
                if let Some(r) = prefix {
                    walked.resume(
                        track_id,
                        r.try_get(0)?,
                        r.try_get::<i64, _>(1)?.max(0) as u64,
                        (r.try_get(2)?, r.try_get(3)?),
                    );
                }
            }
            for &(track_id, t, x, y) in &points {
                walked.add(track_id, t, x, y);
            }
            for &track_id in &track_ids {
                let Some(w) = walked.track(track_id) else {
                    continue;
                };
                let (x, y) = w.last();
                sqlx::query(
                "UPDATE tracks SET pruned_distance_m = $1, pruned_points = $2, pruned_last_x = $3, \
                 pruned_last_y = $4 WHERE session_id = $5 AND track_id = $6",
            )
            .bind(w.distance_m)
            .bind(w.points as i64)
            .bind(x)
            .bind(y)
            .bind(session_id)
            .bind(track_id)
            .execute(&mut *tx)
            .await?;
            }
            // Exactly the points read: the first `limit` in (t, track_id) order.
            let done = sqlx::query(
            "DELETE FROM track_points WHERE session_id = $1 AND t <= $2 AND (t, track_id) <= ($3, $4)",
        )
        .bind(session_id)
        .bind(last_t)
        .bind(last_t)
        .bind(last_track)
        .execute(&mut *tx)
        .await?;
            tx.commit().await?;
            Ok(done.rows_affected())
        })
    }

    /// When retention began pruning the session's track points (RFC 3339), if it has.
    pub async fn track_points_pruned_at(&self, session_id: &str) -> StoreResult<Option<String>> {
        self.session_field(session_id, "track_points_pruned_at")
            .await
    }

    /// Closed sessions, closed before `closed_before` (RFC 3339, the format of
    /// `closed_at`), that still have track points; with whether their track
    /// summaries were already stored (a pass that stopped half-way).
    pub async fn sessions_with_old_track_points(
        &self,
        closed_before: &str,
        limit: i64,
    ) -> StoreResult<Vec<(String, bool)>> {
        on_pool!(self, |pool| {
            let rows = sqlx::query(
            "SELECT s.id, s.track_points_pruned_at IS NOT NULL FROM sessions s \
             WHERE s.state = 'closed' AND s.closed_at < $1 \
             AND EXISTS (SELECT 1 FROM track_points p WHERE p.session_id = s.id) ORDER BY s.seq LIMIT $2",
        )
        .bind(closed_before)
        .bind(limit)
        .fetch_all(pool)
        .await?;
            rows.iter()
                .map(|r| Ok((r.try_get::<String, _>(0)?, r.try_get::<bool, _>(1)?)))
                .collect()
        })
    }

    /// Stores each track's distance and point count from `walked` and marks the
    /// closed session's points as being pruned, in one transaction: from then on
    /// the summary reads these instead of the points.
    pub async fn store_walked_tracks(
        &self,
        session_id: &str,
        walked: &PathLengths,
    ) -> StoreResult<()> {
        on_pool!(self, |pool| {
            let tracks = self.session_track_summaries(session_id).await?;
            let mut tx = pool.begin().await?;
            let marked = sqlx::query(
                "UPDATE sessions SET track_points_pruned_at = $1 \
             WHERE id = $2 AND state = 'closed' AND track_points_pruned_at IS NULL",
            )
            .bind(now_rfc3339())
            .bind(session_id)
            .execute(&mut *tx)
            .await?;
            if marked.rows_affected() == 0 {
                // Open, or stored already: walking what is left would undercount.
                return Ok(());
            }
            for track in &tracks {
                let w = walked.track(track.track_id);
                sqlx::query(
                "UPDATE tracks SET distance_m = $1, points = $2 WHERE session_id = $3 AND track_id = $4",
            )
            .bind(w.map_or(0.0, |w| w.distance_m))
            .bind(w.map_or(0, |w| w.points as i64))
            .bind(session_id)
            .bind(track.track_id)
            .execute(&mut *tx)
            .await?;
            }
            tx.commit().await?;
            Ok(())
        })
    }

    /// Deletes up to `limit` of the oldest track points of a session whose track
    /// summaries are stored ([`Self::store_walked_tracks`]), in one short
    /// transaction; returns how many went.
    pub async fn prune_track_points_batch(&self, session_id: &str, limit: i64) -> StoreResult<u64> {
        on_pool!(self, |pool| {
            let done = sqlx::query(
            "DELETE FROM track_points WHERE (session_id, t, track_id) IN \
             (SELECT session_id, t, track_id FROM track_points WHERE session_id = $1 \
              AND EXISTS (SELECT 1 FROM sessions WHERE id = $2 AND track_points_pruned_at IS NOT NULL) \
              ORDER BY t LIMIT $3)",
        )
        .bind(session_id)
        .bind(session_id)
        .bind(limit)
        .execute(pool)
        .await?;
            Ok(done.rows_affected())
        })
    }

    /// Track points of one session, or of every session of a room, in (t, session_id, track_id) order.
    pub async fn track_points(
        &self,
        scope: TrackScope<'_>,
        query: &TrackQuery<'_>,
    ) -> StoreResult<Vec<TrackPointRow>> {
        on_pool!(self, |pool| {
            let (filter, key) = match scope {
                TrackScope::Session(id) => ("p.session_id = $1", id),
                TrackScope::Room(id) => (
                    "p.session_id IN (SELECT id FROM sessions WHERE room_id = $1)",
                    id,
                ),
            };
            let (ct, cs, ctr) = match query.after {
                Some(c) => (c.t, c.session_id.as_str(), c.track_id),
                None => (f64::NEG_INFINITY, "", i64::MIN),
            };
            let sql = format!(
                "SELECT p.session_id, p.track_id, p.t, p.x, p.y FROM track_points p WHERE {filter} \
             AND p.t >= $2 AND p.t <= $3 AND (p.t, p.session_id, p.track_id) > ($4, $5, $6) \
             ORDER BY p.t, p.session_id, p.track_id LIMIT $7"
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
                .fetch_all(pool)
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
        })
    }
}
