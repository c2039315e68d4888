//! Retention of zone results: the events and per-minute occupancy of sessions
//! closed longer ago than the retention are deleted, and an open session keeps
//! at most a fixed number of events (its oldest go first), so the tables stay
//! bounded under round-the-clock recording. Age is wall clock (an operational
//! policy); what is stored never depends on it. Deletes run in short batches,
//! like the journal's (see [`super::retention`]).

use std::time::{Duration, SystemTime};

use crate::metrics::Metrics;
use crate::store::{Store, StoreResult};

/// Rows deleted per transaction.
const BATCH_ROWS: i64 = 500;
/// Sessions looked at per pass.
const SESSIONS_PER_PASS: i64 = 64;
/// Pause between two delete transactions, so writers get the database in between.
const BETWEEN_BATCHES: Duration = Duration::from_millis(5);

/// How long zone results of closed sessions stay, and the cap of an open session.
#[derive(Clone, Copy, Debug)]
pub struct ZoneRetention {
    pub keep: Duration,
    pub max_events_per_session: i64,
    pub interval: Duration,
}

/// Starts the pruning task of one server; it runs until the runtime stops.
pub fn spawn(
    store: Store,
    metrics: Metrics,
    retention: ZoneRetention,
) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(retention.interval);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tick.tick().await;
            match prune_once(&store, retention).await {
                Ok(0) => {}
                Ok(deleted) => {
                    metrics.zone_rows_pruned.inc_by(deleted);
                    tracing::info!(deleted, "pruned zone events and occupancy");
                }
                Err(e) => {
                    tracing::warn!(error = %e, "zone result pruning failed; trying again later")
                }
            }
        }
    })
}

/// One pass; returns the rows deleted.
pub async fn prune_once(store: &Store, retention: ZoneRetention) -> StoreResult<u64> {
    let mut deleted = 0;
    if let Some(cutoff) = SystemTime::now().checked_sub(retention.keep) {
        let cutoff = humantime::format_rfc3339_millis(cutoff).to_string();
        for session_id in store
            .sessions_with_old_zone_results(&cutoff, SESSIONS_PER_PASS)
            .await?
        {
            loop {
                let n = store
                    .prune_zone_results_batch(&session_id, BATCH_ROWS)
                    .await?;
                deleted += n;
                if n == 0 {
                    break;
                }
                tokio::time::sleep(BETWEEN_BATCHES).await;
            }
        }
    }
    for (session_id, count) in store
        .sessions_over_event_cap(retention.max_events_per_session)
        .await?
    {
        let mut excess = count - retention.max_events_per_session;
        while excess > 0 {
            let n = store
                .prune_oldest_zone_events(&session_id, excess.min(BATCH_ROWS))
                .await?;
            if n == 0 {
                break;
            }
            deleted += n;
            excess -= n as i64;
            tokio::time::sleep(BETWEEN_BATCHES).await;
        }
    }
    Ok(deleted)
}
