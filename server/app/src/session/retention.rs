//! Retention of the raw-scan journal: processed scans of closed sessions are
//! deleted once they are older than the retention; tracks, points and maps stay.
//! Open sessions lose the scans behind their checkpoints that are older than
//! the retention.
//!
//! Closed sessions: age is a wall-clock matter (an operational policy, unlike the
//! pipeline's scan time): every row of a closed session was processed by the time
//! it closed, so a session's rows go once `closed_at` is older than the retention
//! — never earlier than the retention after their processing.
//!
//! Open sessions: a restart restores the worker from a checkpoint and replays only
//! the journal after it, so the rows behind the older of the two kept checkpoints
//! are needed by no restart (the older one is the fallback should the newest not
//! restore). Of those, the ones stamped more than the retention (in scan time)
//! before the newest checkpoint go, and the session records where its kept
//! journal starts, which recordings report.
//!
//! Pruning never blocks ingest: each batch is one short transaction of a few
//! hundred deletes, and the task yields between batches so the journal writer's
//! group commits interleave.

use std::time::{Duration, SystemTime};

use crate::store::Store;

/// Journal rows (and, for the other retentions, rows) deleted per transaction.
pub(super) const BATCH_ROWS: i64 = 500;
/// Sessions looked at per pass.
pub(super) const SESSIONS_PER_PASS: i64 = 64;
/// Pause between two delete transactions, so writers get the database in between.
pub(super) const BETWEEN_BATCHES: Duration = Duration::from_millis(5);

/// How long processed journal rows are kept, and how often to look for old ones.
#[derive(Clone, Copy, Debug)]
pub struct Retention {
    pub keep: Duration,
    pub interval: Duration,
}

/// Starts the pruning task of one server; it runs until the runtime stops.
pub fn spawn(store: Store, retention: Retention) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(retention.interval);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tick.tick().await;
            match prune_once(&store, retention.keep).await {
                Ok(0) => {}
                Ok(deleted) => tracing::info!(deleted, "pruned old journal rows"),
                Err(e) => tracing::warn!(error = %e, "journal pruning failed; trying again later"),
            }
        }
    })
}

/// One pass: deletes the processed journal rows of every session closed longer
/// than `keep` ago, batch by batch. Returns the number of rows deleted.
pub async fn prune_once(store: &Store, keep: Duration) -> crate::store::StoreResult<u64> {
    let Some(cutoff) = SystemTime::now().checked_sub(keep) else {
        return Ok(0);
    };
    let cutoff = humantime::format_rfc3339_millis(cutoff).to_string();
    let mut deleted = 0;
    for session_id in store.sessions_to_prune(&cutoff, SESSIONS_PER_PASS).await? {
        loop {
            let n = store.prune_journal_batch(&session_id, BATCH_ROWS).await?;
            deleted += n;
            if n < BATCH_ROWS as u64 {
                break;
            }
            tokio::time::sleep(BETWEEN_BATCHES).await;
        }
    }
    deleted += prune_open_sessions(store, keep).await?;
    Ok(deleted)
}

/// Deletes the journal rows of open sessions behind their checkpoints and older
/// than `keep` in scan time (see the module doc). Returns the number deleted.
async fn prune_open_sessions(store: &Store, keep: Duration) -> crate::store::StoreResult<u64> {
    let mut deleted = 0;
    for (session_id, behind_seq, newest_stamp) in store
        .open_sessions_behind_checkpoints(SESSIONS_PER_PASS)
        .await?
    {
        let before_stamp = newest_stamp - keep.as_secs_f64();
        loop {
            let n = store
                .prune_open_journal_batch(&session_id, before_stamp, behind_seq, BATCH_ROWS)
                .await?;
            deleted += n;
            if n < BATCH_ROWS as u64 {
                break;
            }
            tokio::time::sleep(BETWEEN_BATCHES).await;
        }
    }
    Ok(deleted)
}
