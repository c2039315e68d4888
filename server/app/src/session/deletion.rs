//! Deleting stored sessions: one on request (`DELETE /api/v1/sessions/{id}`), and
//! the oldest closed ones of a room beyond `--max-sessions-per-room` (issue #17:
//! a room opens one session at a time, but without this it keeps every one ever
//! made).
//!
//! A session's journal, results, checkpoints and events go in small transactions
//! of a few hundred rows with a pause between them, so the journal writer's group
//! commits interleave and ingest never waits behind a large delete; its own row
//! goes last, so a deletion cut short (a restart) leaves a session that can be
//! deleted again. Open sessions are never deleted.

use std::time::Duration;

use crate::metrics::Metrics;
use crate::store::{Store, StoreResult};

/// Pause between two delete transactions, so writers get the database in between.
const BETWEEN_BATCHES: Duration = Duration::from_millis(5);
/// Sessions removed per pass of the cap.
const SESSIONS_PER_PASS: i64 = 64;

/// Deletes every row of a closed session, batch by batch, then the session itself;
/// false when there was no closed session of that id.
pub async fn delete_session(store: &Store, session_id: &str) -> StoreResult<bool> {
    while store.delete_session_rows_batch(session_id).await? > 0 {
        tokio::time::sleep(BETWEEN_BATCHES).await;
    }
    store.delete_closed_session_row(session_id).await
}

/// How many sessions a room keeps, and how often that is enforced.
#[derive(Clone, Copy, Debug)]
pub struct SessionCap {
    /// Sessions a room keeps, its open one included (at least 1).
    pub max_per_room: i64,
    pub interval: Duration,
}

/// Starts the task that keeps every room within its session cap; it runs until
/// the runtime stops.
pub fn spawn_cap(store: Store, metrics: Metrics, cap: SessionCap) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(cap.interval);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tick.tick().await;
            match enforce_cap_once(&store, &metrics, cap.max_per_room).await {
                Ok(0) => {}
                Ok(removed) => tracing::info!(removed, "removed sessions beyond the per-room cap"),
                Err(e) => {
                    tracing::warn!(error = %e, "removing sessions beyond the cap failed; trying again later")
                }
            }
        }
    })
}

/// One pass: deletes the oldest closed sessions of every room that keeps more than
/// `max_per_room`. Returns how many were removed.
pub async fn enforce_cap_once(
    store: &Store,
    metrics: &Metrics,
    max_per_room: i64,
) -> StoreResult<u64> {
    let mut removed = 0;
    for session_id in store
        .closed_sessions_beyond(max_per_room.max(1), SESSIONS_PER_PASS)
        .await?
    {
        if delete_session(store, &session_id).await? {
            metrics.sessions_capped.inc();
            removed += 1;
        }
    }
    Ok(removed)
}
