//! The `zone_events` and `zone_occupancy` tables: a session's zone events (stored
//! with the worker's results, in its transaction) and per-minute occupancy, the
//! queries of the events API and the zone stats, and their pruning.

use std::collections::BTreeMap;

use lidarspace_core::zones::{EventKind, ZoneEvent, ZoneFrame};
use rusqlite::params;
use serde::{Deserialize, Serialize};
use sqlx::{AssertSqlSafe, Row};
use utoipa::ToSchema;

use super::{Dialect, Store, StoreError, StoreResult};

/// One zone's frames in one scan-time minute.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct OccupancyMinute {
    pub frames: u64,
    /// Sum over the frames of the people inside.
    pub occupancy_sum: u64,
    pub occupancy_max: u32,
}

/// Occupancy by (zone id, minute = floor(stamp / 60)).
pub type Occupancy = BTreeMap<(u64, i64), OccupancyMinute>;

/// Adds a frame's polygon counts to `occupancy` (lines have none).
pub fn add_occupancy(occupancy: &mut Occupancy, frame: &ZoneFrame, polygons: &[u64]) {
    let minute = (frame.stamp / 60.0).floor() as i64;
    for count in frame
        .counts
        .iter()
        .filter(|c| polygons.binary_search(&c.zone_id).is_ok())
    {
        let acc = occupancy.entry((count.zone_id, minute)).or_default();
        acc.frames += 1;
        acc.occupancy_sum += u64::from(count.occupancy);
        acc.occupancy_max = acc.occupancy_max.max(count.occupancy);
    }
}

/// Merges `more` into `occupancy`.
pub fn merge_occupancy(occupancy: &mut Occupancy, more: Occupancy) {
    for (key, m) in more {
        let acc = occupancy.entry(key).or_default();
        acc.frames += m.frames;
        acc.occupancy_sum += m.occupancy_sum;
        acc.occupancy_max = acc.occupancy_max.max(m.occupancy_max);
    }
}

/// Stores a commit's events and occupancy inside the writer's group transaction.
/// An event id already stored (the same frame processed again) is ignored.
pub(super) fn zone_results_in(
    tx: &rusqlite::Transaction<'_>,
    session_id: &str,
    events: &[ZoneEvent],
    occupancy: &Occupancy,
) -> StoreResult<()> {
    let mut outbox = Vec::with_capacity(events.len());
    {
        let mut insert = tx.prepare_cached(
            "INSERT INTO zone_events (session_id, id, stamp, zone_id, track_id, type, direction, dwell_s, event) \
             VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?) ON CONFLICT DO NOTHING",
        )?;
        for event in events {
            let json =
                serde_json::to_string(event).map_err(|e| StoreError::Corrupt(e.to_string()))?;
            let (direction, dwell_s) = match &event.kind {
                EventKind::Crossing { direction } => (
                    Some(match direction {
                        lidarspace_core::zones::Direction::In => "in",
                        lidarspace_core::zones::Direction::Out => "out",
                    }),
                    None,
                ),
                EventKind::Exit { dwell_s, .. } | EventKind::Loitering { dwell_s } => {
                    (None, Some(*dwell_s))
                }
                _ => (None, None),
            };
            insert.execute(params![
                session_id,
                event.id,
                event.stamp,
                event.zone_id as i64,
                event.track_id.map(|t| t as i64),
                event.kind.type_name(),
                direction,
                dwell_s,
                json
            ])?;
            outbox.push((event.id.clone(), json));
        }
    }
    super::webhooks::outbox_in(tx, session_id, &outbox)?;
    let mut upsert = tx.prepare_cached(
        "INSERT INTO zone_occupancy (session_id, zone_id, minute, frames, occupancy_sum, occupancy_max) \
         VALUES (?, ?, ?, ?, ?, ?) ON CONFLICT (session_id, zone_id, minute) DO UPDATE SET \
         frames = frames + excluded.frames, occupancy_sum = occupancy_sum + excluded.occupancy_sum, \
         occupancy_max = MAX(occupancy_max, excluded.occupancy_max)",
    )?;
    for ((zone_id, minute), m) in occupancy {
        upsert.execute(params![
            session_id,
            *zone_id as i64,
            minute,
            m.frames as i64,
            m.occupancy_sum as i64,
            m.occupancy_max
        ])?;
    }
    Ok(())
}

/// Events of a kind in a group, as a BIGINT on both backends (PostgreSQL neither sums
/// booleans nor returns BIGINT from SUM).
const COUNT_ENTER: &str = "CAST(SUM(CASE WHEN type = 'enter' THEN 1 ELSE 0 END) AS BIGINT)";
const COUNT_EXIT: &str = "CAST(SUM(CASE WHEN type = 'exit' THEN 1 ELSE 0 END) AS BIGINT)";
const COUNT_IN: &str = "CAST(SUM(CASE WHEN direction = 'in' THEN 1 ELSE 0 END) AS BIGINT)";
const COUNT_OUT: &str = "CAST(SUM(CASE WHEN direction = 'out' THEN 1 ELSE 0 END) AS BIGINT)";

/// Position in the (stamp, id) order of a session's events; exclusive.
#[derive(Clone, Debug, PartialEq)]
pub struct EventCursor {
    pub stamp: f64,
    pub id: String,
}

/// Which events of a session to read.
#[derive(Clone, Debug, Default)]
pub struct EventQuery {
    /// Only these types (empty: every type).
    pub types: Vec<&'static str>,
    pub zone_id: Option<u64>,
    pub from: Option<f64>,
    pub to: Option<f64>,
    pub after: Option<EventCursor>,
    pub limit: i64,
}

/// One zone's figures over one time bucket (over every session of its room).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct StatsBucket {
    /// Bucket start, seconds (scan time).
    pub start: f64,
    /// Frames evaluated in the bucket (polygons).
    pub frames: u64,
    /// Mean people inside over those frames (polygons).
    pub occupancy_mean: Option<f64>,
    /// Most people inside at once (polygons).
    pub occupancy_max: Option<u32>,
    pub entries: u64,
    pub exits: u64,
    /// Mean length of the visits that ended in the bucket, seconds.
    pub dwell_mean_s: Option<f64>,
    /// Longest visit that ended in the bucket, seconds.
    pub dwell_max_s: Option<f64>,
    /// Crossings of a line towards its left.
    pub crossings_in: u64,
    pub crossings_out: u64,
}

impl Store {
    /// A session's events in (stamp, id) order, filtered.
    pub async fn zone_events(
        &self,
        session_id: &str,
        query: &EventQuery,
    ) -> StoreResult<Vec<ZoneEvent>> {
        on_pool!(self, |pool| {
            // Constant fragments only: a numbered parameter per requested type, after the
            // five fixed ones, then the zone's and the limit's.
            let n_types = query.types.len();
            let types = if n_types == 0 {
                String::new()
            } else {
                let numbers: Vec<String> = (6..6 + n_types).map(|n| format!("${n}")).collect();
                format!(" AND type IN ({})", numbers.join(","))
            };
            let zone = match query.zone_id {
                Some(_) => format!(" AND zone_id = ${}", 6 + n_types),
                None => String::new(),
            };
            let limit = 6 + n_types + usize::from(query.zone_id.is_some());
            let (after_stamp, after_id) = match &query.after {
                Some(c) => (c.stamp, c.id.as_str()),
                None => (f64::NEG_INFINITY, ""),
            };
            let sql = format!(
                "SELECT event FROM zone_events WHERE session_id = $1 AND stamp >= $2 AND stamp <= $3 \
             AND (stamp, id) > ($4, $5){types}{zone} ORDER BY stamp, id LIMIT ${limit}"
            );
            let mut q = sqlx::query(AssertSqlSafe(sql))
                .bind(session_id)
                .bind(query.from.unwrap_or(f64::NEG_INFINITY).max(after_stamp))
                .bind(query.to.unwrap_or(f64::INFINITY))
                .bind(after_stamp)
                .bind(after_id);
            for t in &query.types {
                q = q.bind(*t);
            }
            if let Some(zone_id) = query.zone_id {
                q = q.bind(zone_id as i64);
            }
            let rows = q.bind(query.limit).fetch_all(pool).await?;
            rows.iter()
                .map(|r| {
                    let json: String = r.try_get(0)?;
                    serde_json::from_str(&json)
                        .map_err(|e| StoreError::Corrupt(format!("stored zone event: {e}")))
                })
                .collect()
        })
    }

    /// A zone's figures per bucket of `bucket_minutes`, over the sessions of its room,
    /// for buckets starting in [from, to) seconds; at most `limit` buckets, oldest first.
    pub async fn zone_stats(
        &self,
        zone_id: u64,
        bucket_minutes: i64,
        from: f64,
        to: f64,
        limit: i64,
    ) -> StoreResult<Vec<StatsBucket>> {
        on_pool!(self, |pool| {
            let bucket_s = (bucket_minutes * 60) as f64;
            let first = (from / bucket_s).floor() as i64;
            let last = (to / bucket_s).ceil() as i64;
            let occupancy = sqlx::query(
            "SELECT minute / $1 AS b, CAST(SUM(frames) AS BIGINT), CAST(SUM(occupancy_sum) AS BIGINT), \
             MAX(occupancy_max) FROM zone_occupancy \
             WHERE zone_id = $2 AND minute >= $3 AND minute < $4 GROUP BY b ORDER BY b LIMIT $5",
        )
        .bind(bucket_minutes)
        .bind(zone_id as i64)
        .bind(first.saturating_mul(bucket_minutes))
        .bind(last.saturating_mul(bucket_minutes))
        .bind(limit)
        .fetch_all(pool)
        .await?;
            let events = sqlx::query(AssertSqlSafe(format!(
            "SELECT {} AS b, {}, {}, AVG(CASE WHEN type = 'exit' THEN dwell_s END), \
             MAX(CASE WHEN type = 'exit' THEN dwell_s END), {}, {} \
             FROM zone_events WHERE zone_id = $2 AND stamp >= $3 AND stamp < $4 GROUP BY b ORDER BY b LIMIT $5",
            pool.truncated("stamp / $1"),
            COUNT_ENTER,
            COUNT_EXIT,
            COUNT_IN,
            COUNT_OUT,
        )))
        .bind(bucket_s)
        .bind(zone_id as i64)
        .bind(first as f64 * bucket_s)
        .bind(last as f64 * bucket_s)
        .bind(limit)
        .fetch_all(pool)
        .await?;
            let mut buckets: BTreeMap<i64, StatsBucket> = BTreeMap::new();
            let count = |v: Option<i64>| v.unwrap_or(0).max(0) as u64;
            for r in &occupancy {
                let b: i64 = r.try_get(0)?;
                let frames = count(r.try_get(1)?);
                let sum = count(r.try_get(2)?);
                let max: Option<i64> = r.try_get(3)?;
                let bucket = buckets.entry(b).or_default();
                bucket.frames = frames;
                bucket.occupancy_mean = (frames > 0).then(|| sum as f64 / frames as f64);
                bucket.occupancy_max = max.map(|m| m.clamp(0, i64::from(u32::MAX)) as u32);
            }
            for r in &events {
                let b: i64 = r.try_get(0)?;
                let bucket = buckets.entry(b).or_default();
                bucket.entries = count(r.try_get(1)?);
                bucket.exits = count(r.try_get(2)?);
                bucket.dwell_mean_s = r.try_get(3)?;
                bucket.dwell_max_s = r.try_get(4)?;
                bucket.crossings_in = count(r.try_get(5)?);
                bucket.crossings_out = count(r.try_get(6)?);
            }
            Ok(buckets
                .into_iter()
                .take(limit.max(0) as usize)
                .map(|(b, mut bucket)| {
                    bucket.start = b as f64 * bucket_s;
                    bucket
                })
                .collect())
        })
    }

    /// Sessions whose zone results may go: closed before `closed_before` and still holding some.
    pub async fn sessions_with_old_zone_results(
        &self,
        closed_before: &str,
        limit: i64,
    ) -> StoreResult<Vec<String>> {
        self.session_ids(
            "SELECT s.id FROM sessions s WHERE s.state = 'closed' AND s.closed_at < $1 AND \
             (EXISTS (SELECT 1 FROM zone_events e WHERE e.session_id = s.id) \
              OR EXISTS (SELECT 1 FROM zone_occupancy o WHERE o.session_id = s.id)) ORDER BY s.seq LIMIT $2",
            closed_before,
            limit,
        )
        .await
    }

    /// Deletes up to `limit` of a session's zone events (oldest first) and, once they
    /// are gone, its occupancy; returns how many rows went.
    pub async fn prune_zone_results_batch(&self, session_id: &str, limit: i64) -> StoreResult<u64> {
        on_pool!(self, |pool| {
            let done = self.prune_oldest_zone_events(session_id, limit).await?;
            if done > 0 {
                return Ok(done);
            }
            let done = sqlx::query("DELETE FROM zone_occupancy WHERE session_id = $1")
                .bind(session_id)
                .execute(pool)
                .await?;
            Ok(done.rows_affected())
        })
    }

    /// Deletes a session's `n` oldest zone events; returns how many went.
    pub async fn prune_oldest_zone_events(&self, session_id: &str, n: i64) -> StoreResult<u64> {
        on_pool!(self, |pool| {
            let done = sqlx::query(
                "DELETE FROM zone_events WHERE rowid IN (SELECT rowid FROM zone_events \
             WHERE session_id = $1 ORDER BY stamp, id LIMIT $2)",
            )
            .bind(session_id)
            .bind(n)
            .execute(pool)
            .await?;
            Ok(done.rows_affected())
        })
    }

    /// Open sessions holding more than `cap` zone events, with how many.
    pub async fn sessions_over_event_cap(&self, cap: i64) -> StoreResult<Vec<(String, i64)>> {
        on_pool!(self, |pool| {
            let rows = sqlx::query(
            "SELECT e.session_id, COUNT(*) AS n FROM zone_events e JOIN sessions s ON s.id = e.session_id \
             WHERE s.state = 'open' GROUP BY e.session_id HAVING COUNT(*) > $1",
        )
        .bind(cap)
        .fetch_all(pool)
        .await?;
            rows.iter()
                .map(|r| Ok((r.try_get(0)?, r.try_get(1)?)))
                .collect()
        })
    }

    /// Stored zone events after the row `after` (SQLite rowid, ascending: commit order),
    /// with their room and session, for publishers that follow the table.
    pub async fn zone_events_after(
        &self,
        after: i64,
        limit: i64,
    ) -> StoreResult<Vec<StoredZoneEvent>> {
        on_pool!(self, |pool| {
            let rows = sqlx::query(
            "SELECT e.rowid, s.room_id, e.session_id, e.zone_id, e.type, e.event FROM zone_events e \
             JOIN sessions s ON s.id = e.session_id WHERE e.rowid > $1 ORDER BY e.rowid LIMIT $2",
        )
        .bind(after)
        .bind(limit)
        .fetch_all(pool)
        .await?;
            rows.iter()
                .map(|r| {
                    Ok(StoredZoneEvent {
                        row: r.try_get(0)?,
                        room_id: r.try_get(1)?,
                        session_id: r.try_get(2)?,
                        zone_id: r.try_get(3)?,
                        kind: r.try_get(4)?,
                        event_json: r.try_get(5)?,
                    })
                })
                .collect()
        })
    }

    /// The newest zone event's row (0 when there is none).
    pub async fn newest_zone_event_row(&self) -> StoreResult<i64> {
        on_pool!(self, |pool| {
            Ok(
                sqlx::query_scalar("SELECT COALESCE(MAX(rowid), 0) FROM zone_events")
                    .fetch_one(pool)
                    .await?,
            )
        })
    }
}

/// A stored zone event as publishers read it.
#[derive(Clone, Debug, PartialEq)]
pub struct StoredZoneEvent {
    /// Its SQLite rowid: the order events were committed in.
    pub row: i64,
    pub room_id: String,
    pub session_id: String,
    pub zone_id: i64,
    /// `enter`, `exit`, `crossing`, `loitering` or `over_capacity`.
    pub kind: String,
    /// The event as the API serves it.
    pub event_json: String,
}
