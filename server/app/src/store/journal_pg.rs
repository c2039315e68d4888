//! The journal writer on PostgreSQL: the same group commit as SQLite's
//! [`super::journal`] (the scans of many requests and the results of many workers in
//! one transaction), written for a server that several instances may share.
//!
//! The writer thread is not an async task, so it drives sqlx through the runtime's
//! handle. A group's scans go in one statement (arrays unnested in request order);
//! duplicates are found by the unique index `scans_dedupe` (`ON CONFLICT DO
//! NOTHING`), which stays exact when other servers append to the same session. A
//! commit with scans is durable when it returns (`synchronous_commit` on), so the
//! syncer has no file to sync and a 202 follows the commit; one of workers' results
//! alone does not wait for the disk.

use std::collections::HashMap;

use lidarspace_core::codec;
use sqlx::postgres::PgPool;
use sqlx::{Postgres, Row, Transaction};

use super::checkpoints::{Checkpoint, KEPT};
use super::events::Occupancy;
use super::journal::Appended;
use super::maps::encode_map;
use super::scans::JOURNAL_CODEC;
use super::{AppendRequest, ResultsCommit, StoreError, StoreResult, now_rfc3339};
use lidarspace_core::zones::{Direction, EventKind, ZoneEvent};

pub(super) struct PgJournal {
    pool: PgPool,
    runtime: tokio::runtime::Handle,
    /// This server's instance id: the owner its results are fenced by, and the
    /// sender named in its journal notifications.
    instance_id: String,
}

/// The channel on which a commit of scans names their sessions, `<instance> <session>`,
/// so that the server running a session's worker reads rows another server appended.
pub const JOURNAL_CHANNEL: &str = "lidarspace_journal";

impl PgJournal {
    /// Must be called inside the runtime, whose handle the writer thread then uses.
    pub(super) fn open(pool: PgPool, instance_id: &str) -> StoreResult<PgJournal> {
        let runtime = tokio::runtime::Handle::try_current()
            .map_err(|e| StoreError::Thread(std::io::Error::other(e)))?;
        Ok(PgJournal {
            pool,
            runtime,
            instance_id: instance_id.to_string(),
        })
    }

    pub(super) fn scan_exists(
        &self,
        session_id: &str,
        sensor_id: &str,
        stamp: f64,
    ) -> StoreResult<bool> {
        let found = self.runtime.block_on(
            sqlx::query(
                "SELECT 1 FROM scans WHERE session_id = $1 AND stamp = $2 AND sensor_id = $3",
            )
            .bind(session_id)
            .bind(stamp)
            .bind(sensor_id)
            .fetch_optional(&self.pool),
        )?;
        Ok(found.is_some())
    }

    pub(super) fn commit_group(
        &self,
        requests: &[AppendRequest<'_>],
        results: &[&ResultsCommit],
    ) -> StoreResult<Appended> {
        self.runtime.block_on(async {
            let mut tx = self.pool.begin().await?;
            if requests.is_empty() {
                // Workers' results alone need not wait for the disk (as on SQLite, where
                // only scans wait for the syncer): lost with it, they are made again from
                // the journal, their journal position being lost with them. A later
                // synchronous commit flushes them too.
                sqlx::query("SET LOCAL synchronous_commit = off")
                    .execute(&mut *tx)
                    .await?;
            }
            lock_sessions(&mut tx, requests, results).await?;
            let appended = append_scans(&mut tx, requests).await?;
            notify_appended(&mut tx, &self.instance_id, requests, &appended).await?;
            for commit in results {
                results_in(&mut tx, commit, &self.instance_id).await?;
            }
            tx.commit().await?;
            Ok(appended)
        })
    }
}

/// Locks the rows of every session the group touches, in id order (so two servers'
/// groups never deadlock), and fails for scans of a session that is closed or asked
/// to close. Holding the row until the commit makes each session's appends commit in
/// the order of their seqs across servers, so a worker that has read up to a seq
/// never later finds a smaller one; and a close (which updates the row) lets no scan
/// in after it.
async fn lock_sessions(
    tx: &mut Transaction<'_, Postgres>,
    requests: &[AppendRequest<'_>],
    results: &[&ResultsCommit],
) -> StoreResult<()> {
    let mut ids: Vec<&str> = requests
        .iter()
        .map(|r| r.session_id)
        .chain(results.iter().map(|c| c.session_id.as_str()))
        .collect();
    ids.sort_unstable();
    ids.dedup();
    if ids.is_empty() {
        return Ok(());
    }
    let rows = sqlx::query(
        "SELECT id, state = 'open' AND NOT close_requested FROM sessions WHERE id = ANY($1) \
         ORDER BY id FOR NO KEY UPDATE",
    )
    .bind(&ids)
    .fetch_all(&mut **tx)
    .await?;
    let mut open = std::collections::HashSet::with_capacity(rows.len());
    for row in &rows {
        if row.try_get::<bool, _>(1)? {
            open.insert(row.try_get::<String, _>(0)?);
        }
    }
    match requests.iter().find(|r| !open.contains(r.session_id)) {
        Some(closed) => Err(StoreError::SessionClosed(closed.session_id.to_string())),
        None => Ok(()),
    }
}

/// Tells the other servers which sessions got new rows (delivered at commit).
async fn notify_appended(
    tx: &mut Transaction<'_, Postgres>,
    instance_id: &str,
    requests: &[AppendRequest<'_>],
    appended: &Appended,
) -> StoreResult<()> {
    // "instance session count": the owner counts the scans as waiting for its worker.
    let mut counts: std::collections::BTreeMap<&str, usize> = Default::default();
    for (r, seqs) in requests.iter().zip(appended) {
        let count = seqs.iter().filter(|s| s.is_some()).count();
        if count > 0 {
            *counts.entry(r.session_id).or_default() += count;
        }
    }
    let payloads: Vec<String> = counts
        .iter()
        .map(|(session_id, count)| format!("{instance_id} {session_id} {count}"))
        .collect();
    if !payloads.is_empty() {
        sqlx::query("SELECT pg_notify($1, p) FROM UNNEST($2::text[]) AS p")
            .bind(JOURNAL_CHANNEL)
            .bind(&payloads)
            .execute(&mut **tx)
            .await?;
    }
    Ok(())
}

/// Inserts every scan of the requests in one statement; per request, per scan, the
/// seq it got or None for a duplicate (of a stored scan or of one before it here).
async fn append_scans(
    tx: &mut Transaction<'_, Postgres>,
    requests: &[AppendRequest<'_>],
) -> StoreResult<Appended> {
    let total: usize = requests.iter().map(|r| r.scans.len()).sum();
    let mut sessions = Vec::with_capacity(total);
    let mut sensors = Vec::with_capacity(total);
    let mut stamps = Vec::with_capacity(total);
    let mut ranges = Vec::with_capacity(total);
    let mut intensities = Vec::with_capacity(total);
    let (mut xs, mut ys, mut thetas) = (
        Vec::with_capacity(total),
        Vec::with_capacity(total),
        Vec::with_capacity(total),
    );
    for request in requests {
        for scan in request.scans {
            sessions.push(request.session_id);
            sensors.push(scan.sensor_id.as_str());
            stamps.push(scan.stamp);
            ranges.push(codec::encode_ranges(&scan.ranges));
            intensities.push(
                scan.intensities
                    .as_ref()
                    .map(|v| codec::encode_intensities(v)),
            );
            xs.push(scan.pose.map(|p| p.x));
            ys.push(scan.pose.map(|p| p.y));
            thetas.push(scan.pose.map(|p| p.theta));
        }
    }
    // (session, sensor, stamp bits) → seq of the rows this statement inserted.
    let mut inserted: HashMap<(String, String, u64), i64> = HashMap::with_capacity(total);
    if total > 0 {
        let rows = sqlx::query(
            "INSERT INTO scans (session_id, sensor_id, stamp, ranges, intensities, pose_x, pose_y, pose_theta, codec) \
             SELECT s, n, t, r, i, x, y, th, $9 FROM UNNEST($1::text[], $2::text[], $3::float8[], $4::bytea[], \
             $5::bytea[], $6::float8[], $7::float8[], $8::float8[]) WITH ORDINALITY AS u(s, n, t, r, i, x, y, th, o) \
             ORDER BY o ON CONFLICT (session_id, sensor_id, stamp) DO NOTHING \
             RETURNING seq, session_id, sensor_id, stamp",
        )
        .bind(&sessions)
        .bind(&sensors)
        .bind(&stamps)
        .bind(&ranges)
        .bind(&intensities)
        .bind(&xs)
        .bind(&ys)
        .bind(&thetas)
        .bind(JOURNAL_CODEC)
        .fetch_all(&mut **tx)
        .await?;
        for r in &rows {
            let stamp: f64 = r.try_get(3)?;
            inserted.insert(
                (r.try_get(1)?, r.try_get(2)?, stamp.to_bits()),
                r.try_get(0)?,
            );
        }
    }
    let mut appended = Vec::with_capacity(requests.len());
    // (session, accepted, duplicates, late): one counter update per session and group.
    let mut counts: Vec<(&str, i64, i64, i64)> = Vec::new();
    for request in requests {
        let seqs: Vec<Option<i64>> = request
            .scans
            .iter()
            .map(|scan| {
                // The first of equal scans took the row; the ones after it are duplicates.
                inserted.remove(&(
                    request.session_id.to_string(),
                    scan.sensor_id.clone(),
                    scan.stamp.to_bits(),
                ))
            })
            .collect();
        request.tally(&seqs, &mut counts);
        appended.push(seqs);
    }
    for (session_id, accepted, duplicates, late) in counts {
        sqlx::query(
            "UPDATE sessions SET scans_accepted = scans_accepted + $1, scans_duplicate = scans_duplicate + $2, \
             scans_late = scans_late + $3 WHERE id = $4",
        )
        .bind(accepted)
        .bind(duplicates)
        .bind(late)
        .bind(session_id)
        .execute(&mut **tx)
        .await?;
    }
    Ok(appended)
}

/// Stores one worker's results and its journal position inside the group transaction
/// (SQLite's `journal::results_in`, statement for statement).
async fn results_in(
    tx: &mut Transaction<'_, Postgres>,
    commit: &ResultsCommit,
    instance_id: &str,
) -> StoreResult<()> {
    if let Some(token) = commit.lease_token {
        // Fencing: this transaction holds the session's row (`lock_sessions`), which a
        // takeover locks before it raises the token (`leases::acquire_lease`); so either
        // the takeover waits for this commit, or this finds the new token and stores nothing.
        let held = sqlx::query(
            "SELECT 1 FROM session_leases WHERE session_id = $1 AND owner = $2 AND token = $3",
        )
        .bind(&commit.session_id)
        .bind(instance_id)
        .bind(token)
        .fetch_optional(&mut **tx)
        .await?;
        if held.is_none() {
            return Err(StoreError::LeaseLost(commit.session_id.clone()));
        }
    }
    if !commit.late_seqs.is_empty() {
        sqlx::query("UPDATE scans SET late = 1 WHERE seq = ANY($1)")
            .bind(&commit.late_seqs)
            .execute(&mut **tx)
            .await?;
    }
    // Points before this stamp were pruned (open-session track retention) and are
    // in their tracks' pruned prefix: a replay after a restart must not add them again.
    let pruned_before: f64 =
        sqlx::query("SELECT track_points_pruned_before FROM sessions WHERE id = $1")
            .bind(&commit.session_id)
            .fetch_optional(&mut **tx)
            .await?
            .map(|r| r.try_get::<Option<f64>, _>(0))
            .transpose()?
            .flatten()
            .unwrap_or(f64::NEG_INFINITY);
    let (mut ts, mut track_ids, mut xs, mut ys) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    // Each track's first and last sighting in this commit, for one upsert per track.
    let mut seen: Vec<(i64, f64, f64)> = Vec::new();
    for frame in &commit.frames {
        let t = frame.stamp;
        for person in &frame.people {
            let track_id = person.track_id as i64;
            if t >= pruned_before {
                ts.push(t);
                track_ids.push(track_id);
                xs.push(person.x);
                ys.push(person.y);
            }
            match seen.iter_mut().find(|(id, _, _)| *id == track_id) {
                Some((_, first, last)) => {
                    *first = first.min(t);
                    *last = last.max(t);
                }
                None => seen.push((track_id, t, t)),
            }
        }
    }
    if !ts.is_empty() {
        sqlx::query(
            "INSERT INTO track_points (session_id, t, track_id, x, y) \
             SELECT $1, t, k, x, y FROM UNNEST($2::float8[], $3::int8[], $4::float8[], $5::float8[]) AS u(t, k, x, y) \
             ON CONFLICT DO NOTHING",
        )
        .bind(&commit.session_id)
        .bind(&ts)
        .bind(&track_ids)
        .bind(&xs)
        .bind(&ys)
        .execute(&mut **tx)
        .await?;
    }
    if !seen.is_empty() {
        let ids: Vec<i64> = seen.iter().map(|s| s.0).collect();
        let firsts: Vec<f64> = seen.iter().map(|s| s.1).collect();
        let lasts: Vec<f64> = seen.iter().map(|s| s.2).collect();
        sqlx::query(
            "INSERT INTO tracks (session_id, track_id, first_seen, last_seen) \
             SELECT $1, k, f, l FROM UNNEST($2::int8[], $3::float8[], $4::float8[]) AS u(k, f, l) \
             ON CONFLICT (session_id, track_id) DO UPDATE SET \
             first_seen = LEAST(tracks.first_seen, excluded.first_seen), \
             last_seen = GREATEST(tracks.last_seen, excluded.last_seen)",
        )
        .bind(&commit.session_id)
        .bind(&ids)
        .bind(&firsts)
        .bind(&lasts)
        .execute(&mut **tx)
        .await?;
    }
    if let Some(map) = &commit.map {
        let (segments, static_points) = encode_map(map)?;
        sqlx::query(
            "INSERT INTO session_maps (session_id, stamp, segments, static_points) VALUES ($1, $2, $3, $4) \
             ON CONFLICT (session_id) DO UPDATE SET stamp = excluded.stamp, segments = excluded.segments, \
             static_points = excluded.static_points",
        )
        .bind(&commit.session_id)
        .bind(map.stamp)
        .bind(segments)
        .bind(static_points)
        .execute(&mut **tx)
        .await?;
    }
    if let Some(checkpoint) = &commit.checkpoint {
        checkpoint_in(tx, checkpoint).await?;
    }
    zone_results_in(
        tx,
        &commit.session_id,
        &commit.zone_events,
        &commit.occupancy,
    )
    .await?;
    let last_frame = match commit.frames.last() {
        Some(frame) => {
            Some(serde_json::to_string(frame).map_err(|e| StoreError::Corrupt(e.to_string()))?)
        }
        None => None,
    };
    sqlx::query(
        "UPDATE sessions SET processed_seq = GREATEST(processed_seq, $1), scans_processed = scans_processed + $2, \
         scans_late = scans_late + $3, last_frame = COALESCE($4, last_frame) WHERE id = $5",
    )
    .bind(commit.processed_seq)
    .bind(commit.processed)
    .bind(commit.late_seqs.len() as i64)
    .bind(last_frame)
    .bind(&commit.session_id)
    .execute(&mut **tx)
    .await?;
    Ok(())
}

/// `checkpoints::checkpoint_in` on PostgreSQL.
async fn checkpoint_in(
    tx: &mut Transaction<'_, Postgres>,
    checkpoint: &Checkpoint,
) -> StoreResult<()> {
    sqlx::query(
        "INSERT INTO checkpoints (session_id, seq, stamp, pipeline, map, worker, created_at) \
         VALUES ($1, $2, $3, $4, $5, $6, $7) ON CONFLICT (session_id, seq) DO UPDATE SET stamp = excluded.stamp, \
         pipeline = excluded.pipeline, map = excluded.map, worker = excluded.worker, created_at = excluded.created_at",
    )
    .bind(&checkpoint.session_id)
    .bind(checkpoint.seq)
    .bind(checkpoint.stamp)
    .bind(&checkpoint.pipeline)
    .bind(&checkpoint.map)
    .bind(&checkpoint.worker)
    .bind(now_rfc3339())
    .execute(&mut **tx)
    .await?;
    sqlx::query(
        "DELETE FROM checkpoints WHERE session_id = $1 AND seq < \
         (SELECT MIN(seq) FROM (SELECT seq FROM checkpoints WHERE session_id = $1 ORDER BY seq DESC LIMIT $2) kept)",
    )
    .bind(&checkpoint.session_id)
    .bind(KEPT)
    .execute(&mut **tx)
    .await?;
    Ok(())
}

/// `events::zone_results_in` (with `webhooks::outbox_in`) on PostgreSQL.
async fn zone_results_in(
    tx: &mut Transaction<'_, Postgres>,
    session_id: &str,
    events: &[ZoneEvent],
    occupancy: &Occupancy,
) -> StoreResult<()> {
    for event in events {
        let json = serde_json::to_string(event).map_err(|e| StoreError::Corrupt(e.to_string()))?;
        let (direction, dwell_s) = match &event.kind {
            EventKind::Crossing { direction } => (
                Some(match direction {
                    Direction::In => "in",
                    Direction::Out => "out",
                }),
                None,
            ),
            EventKind::Exit { dwell_s, .. } | EventKind::Loitering { dwell_s } => {
                (None, Some(*dwell_s))
            }
            _ => (None, None),
        };
        sqlx::query(
            "INSERT INTO zone_events (session_id, id, stamp, zone_id, track_id, type, direction, dwell_s, event) \
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9) ON CONFLICT DO NOTHING",
        )
        .bind(session_id)
        .bind(&event.id)
        .bind(event.stamp)
        .bind(event.zone_id as i64)
        .bind(event.track_id.map(|t| t as i64))
        .bind(event.kind.type_name())
        .bind(direction)
        .bind(dwell_s)
        .bind(&json)
        .execute(&mut **tx)
        .await?;
        // The body SQLite's json_object writes: compact, keys in this order.
        sqlx::query(
            "INSERT INTO webhook_deliveries (webhook_id, event_id, body, state) \
             SELECT w.id, $1, '{\"room_id\":' || to_json(w.room_id)::text || ',\"session_id\":' \
             || to_json(s.id)::text || ',\"event\":' || $2 || '}', 'pending' \
             FROM webhooks w JOIN sessions s ON s.room_id = w.room_id WHERE s.id = $3 \
             ON CONFLICT DO NOTHING",
        )
        .bind(&event.id)
        .bind(&json)
        .bind(session_id)
        .execute(&mut **tx)
        .await?;
    }
    for ((zone_id, minute), m) in occupancy {
        sqlx::query(
            "INSERT INTO zone_occupancy (session_id, zone_id, minute, frames, occupancy_sum, occupancy_max) \
             VALUES ($1, $2, $3, $4, $5, $6) ON CONFLICT (session_id, zone_id, minute) DO UPDATE SET \
             frames = zone_occupancy.frames + excluded.frames, \
             occupancy_sum = zone_occupancy.occupancy_sum + excluded.occupancy_sum, \
             occupancy_max = GREATEST(zone_occupancy.occupancy_max, excluded.occupancy_max)",
        )
        .bind(session_id)
        .bind(*zone_id as i64)
        .bind(minute)
        .bind(m.frames as i64)
        .bind(m.occupancy_sum as i64)
        .bind(i64::from(m.occupancy_max))
        .execute(&mut **tx)
        .await?;
    }
    Ok(())
}
