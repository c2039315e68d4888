//! Retention of track points: the points of sessions closed longer ago than the
//! retention are deleted, so a room recorded round the clock does not grow its
//! results without bound. What stays: the session, its tracks (first and last
//! sighting) and, stored just before the first point goes, each track's walked
//! distance and point count, so the session summary is served as before. The
//! map and last frame are one row per session and stay; zone events and
//! occupancy have their own retention ([`super::zone_retention`]).
//!
//! Age is wall clock since the session closed (an operational policy, like the
//! journal's for closed sessions); what is stored never depends on it. Deletes
//! run in short batches with pauses, so the journal writer's group commits
//! interleave. A pass stopped half-way (a restart) goes on deleting, and never
//! walks the points again: the stored figures are of the whole session.
//!
//! Open sessions (a room recorded for months) lose the points stamped more than
//! `keep_open` before their newest frame, in scan time, oldest first. Each batch
//! is one transaction that adds what its points walked to their tracks' pruned
//! prefix (distance, points, last position) and deletes them, so the summary,
//! which walks the kept points on from that prefix, stays the same. The session
//! records the cutoff, and a replay after a restart stores no point before it.

use std::time::{Duration, SystemTime};

use super::retention::{BATCH_ROWS, BETWEEN_BATCHES, SESSIONS_PER_PASS};
use crate::metrics::Metrics;
use crate::store::{Store, StoreResult};

/// How long track points stay, and how often to look.
#[derive(Clone, Copy, Debug)]
pub struct TrackRetention {
    /// Closed sessions: wall clock since they closed.
    pub keep: Duration,
    /// Open sessions: scan time before their newest frame.
    pub keep_open: Duration,
    pub interval: Duration,
}

/// Starts the pruning task of one server; it runs until the runtime stops.
pub fn spawn(
    store: Store,
    metrics: Metrics,
    retention: TrackRetention,
) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(retention.interval);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tick.tick().await;
            let pass = match prune_once(&store, &metrics, retention.keep).await {
                Ok(closed) => prune_open_once(&store, &metrics, retention.keep_open)
                    .await
                    .map(|open| closed + open),
                Err(e) => Err(e),
            };
            match pass {
                Ok(0) => {}
                Ok(deleted) => tracing::info!(deleted, "pruned old track points"),
                Err(e) => {
                    tracing::warn!(error = %e, "track point pruning failed; trying again later")
                }
            }
        }
    })
}

/// One pass; returns the points deleted (also counted in the metrics as they go).
pub async fn prune_once(store: &Store, metrics: &Metrics, keep: Duration) -> StoreResult<u64> {
    let Some(cutoff) = SystemTime::now().checked_sub(keep) else {
        return Ok(0);
    };
    let cutoff = humantime::format_rfc3339_millis(cutoff).to_string();
    let mut deleted = 0;
    for (session_id, summarised) in store
        .sessions_with_old_track_points(&cutoff, SESSIONS_PER_PASS)
        .await?
    {
        if !summarised {
            let walked = store.session_path_lengths(&session_id).await?;
            store.store_walked_tracks(&session_id, &walked).await?;
        }
        deleted += in_batches(metrics, || {
            store.prune_track_points_batch(&session_id, BATCH_ROWS)
        })
        .await?;
    }
    Ok(deleted)
}

/// One pass over open sessions; returns the points deleted (also counted in the metrics).
pub async fn prune_open_once(
    store: &Store,
    metrics: &Metrics,
    keep_open: Duration,
) -> StoreResult<u64> {
    let mut deleted = 0;
    for (session_id, before_t) in store
        .open_sessions_with_old_track_points(keep_open.as_secs_f64(), SESSIONS_PER_PASS)
        .await?
    {
        deleted += in_batches(metrics, || {
            store.prune_open_track_points_batch(&session_id, before_t, BATCH_ROWS)
        })
        .await?;
    }
    Ok(deleted)
}

/// Runs `batch` until one deletes fewer than a full batch, pausing between them
/// so the journal writer's commits interleave; returns the points deleted.
async fn in_batches<F, Fut>(metrics: &Metrics, mut batch: F) -> StoreResult<u64>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = StoreResult<u64>>,
{
    let mut deleted = 0;
    loop {
        let n = batch().await?;
        metrics.track_points_pruned.inc_by(n);
        deleted += n;
        if n < BATCH_ROWS as u64 {
            return Ok(deleted);
        }
        tokio::time::sleep(BETWEEN_BATCHES).await;
    }
}
