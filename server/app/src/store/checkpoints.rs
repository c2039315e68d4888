//! The `checkpoints` table: snapshots of open sessions' workers, so a restart
//! replays only the journal after the newest one (see `session::worker`).
//!
//! A checkpoint is written by the journal writer inside the group transaction
//! that stores the results of the rows it covers ([`checkpoint_in`]), so the
//! state, the results and `processed_seq` never disagree after a crash. The
//! newest [`KEPT`] per session are kept; closing a session deletes them.

use rusqlite::params;
use sqlx::{AssertSqlSafe, Row};

use super::scans::journal_from_row;
use super::{Dialect, JournalRow, Store, StoreResult, now_rfc3339};

/// Checkpoints kept per session: the newest, and the one before as a fallback.
pub const KEPT: i64 = 2;

/// A worker's whole state after processing every journal row up to `seq`.
#[derive(Clone, Debug, PartialEq)]
pub struct Checkpoint {
    pub session_id: String,
    /// Journal position: every row with a seq up to this one went into the state.
    pub seq: i64,
    /// Scan time of the newest scan in the state, seconds.
    pub stamp: f64,
    /// `RoomPipeline::snapshot`.
    pub pipeline: Vec<u8>,
    /// `MapBuilder::snapshot`.
    pub map: Vec<u8>,
    /// The worker's own bookkeeping, in its own versioned snapshot.
    pub worker: Vec<u8>,
}

/// Stores a checkpoint inside the writer's group transaction and drops the
/// session's older ones beyond [`KEPT`].
pub(super) fn checkpoint_in(
    tx: &rusqlite::Transaction<'_>,
    checkpoint: &Checkpoint,
) -> StoreResult<()> {
    tx.prepare_cached(
        "INSERT INTO checkpoints (session_id, seq, stamp, pipeline, map, worker, created_at) \
         VALUES (?, ?, ?, ?, ?, ?, ?) ON CONFLICT (session_id, seq) DO UPDATE SET stamp = excluded.stamp, \
         pipeline = excluded.pipeline, map = excluded.map, worker = excluded.worker, created_at = excluded.created_at",
    )?
    .execute(params![
        checkpoint.session_id,
        checkpoint.seq,
        checkpoint.stamp,
        checkpoint.pipeline,
        checkpoint.map,
        checkpoint.worker,
        now_rfc3339()
    ])?;
    tx.prepare_cached(
        "DELETE FROM checkpoints WHERE session_id = ?1 AND seq < \
         (SELECT MIN(seq) FROM (SELECT seq FROM checkpoints WHERE session_id = ?1 ORDER BY seq DESC LIMIT ?2))",
    )?
    .execute(params![checkpoint.session_id, KEPT])?;
    Ok(())
}

impl Store {
    /// The session's checkpoints up to `up_to_seq` (its stored journal position), newest first.
    pub async fn checkpoints(
        &self,
        session_id: &str,
        up_to_seq: i64,
    ) -> StoreResult<Vec<Checkpoint>> {
        on_pool!(self, |pool| {
            let rows = sqlx::query(
                "SELECT seq, stamp, pipeline, map, worker FROM checkpoints \
             WHERE session_id = $1 AND seq <= $2 ORDER BY seq DESC LIMIT $3",
            )
            .bind(session_id)
            .bind(up_to_seq)
            .bind(KEPT)
            .fetch_all(pool)
            .await?;
            rows.iter()
                .map(|r| {
                    Ok(Checkpoint {
                        session_id: session_id.to_string(),
                        seq: r.try_get(0)?,
                        stamp: r.try_get(1)?,
                        pipeline: r.try_get(2)?,
                        map: r.try_get(3)?,
                        worker: r.try_get(4)?,
                    })
                })
                .collect()
        })
    }

    /// The seq of the session's newest checkpoint (0 when it has none).
    pub async fn newest_checkpoint_seq(&self, session_id: &str) -> StoreResult<i64> {
        on_pool!(self, |pool| {
            let row =
                sqlx::query("SELECT COALESCE(MAX(seq), 0) FROM checkpoints WHERE session_id = $1")
                    .bind(session_id)
                    .fetch_one(pool)
                    .await?;
            Ok(row.try_get(0)?)
        })
    }

    /// Deletes a session's checkpoints (it closed: it is never rebuilt again).
    pub async fn delete_checkpoints(&self, session_id: &str) -> StoreResult<()> {
        on_pool!(self, |pool| {
            sqlx::query("DELETE FROM checkpoints WHERE session_id = $1")
                .bind(session_id)
                .execute(pool)
                .await?;
            Ok(())
        })
    }

    /// Open sessions with checkpoints: (id, seq of the oldest kept checkpoint,
    /// stamp of the newest), for pruning their journal behind the checkpoints.
    pub async fn open_sessions_behind_checkpoints(
        &self,
        limit: i64,
    ) -> StoreResult<Vec<(String, i64, f64)>> {
        on_pool!(self, |pool| {
            let rows = sqlx::query(
                "SELECT c.session_id, MIN(c.seq), MAX(c.stamp) FROM checkpoints c \
             JOIN sessions s ON s.id = c.session_id WHERE s.state = 'open' \
             GROUP BY c.session_id ORDER BY MIN(s.seq) LIMIT $1",
            )
            .bind(limit)
            .fetch_all(pool)
            .await?;
            rows.iter()
                .map(|r| Ok((r.try_get(0)?, r.try_get(1)?, r.try_get(2)?)))
                .collect()
        })
    }

    /// Deletes up to `limit` journal rows of an open session stamped before
    /// `before_stamp` with a seq up to `up_to_seq` (behind its checkpoints), in one
    /// short transaction that also records where the kept part now starts.
    pub async fn prune_open_journal_batch(
        &self,
        session_id: &str,
        before_stamp: f64,
        up_to_seq: i64,
        limit: i64,
    ) -> StoreResult<u64> {
        on_pool!(self, |pool| {
            let mut tx = pool.begin().await?;
            let done = sqlx::query(
            "DELETE FROM scans WHERE seq IN (SELECT seq FROM scans WHERE session_id = $1 AND stamp < $2 \
             AND seq <= $3 LIMIT $4)",
        )
        .bind(session_id)
        .bind(before_stamp)
        .bind(up_to_seq)
        .bind(limit)
        .execute(&mut *tx)
        .await?;
            if done.rows_affected() > 0 {
                sqlx::query(AssertSqlSafe(format!(
                "UPDATE sessions SET journal_kept_from = {}(COALESCE(journal_kept_from, $1), $1) \
                 WHERE id = $2",
                pool.greatest()
            )))
            .bind(before_stamp)
            .bind(session_id)
            .execute(&mut *tx)
            .await?;
            }
            tx.commit().await?;
            Ok(done.rows_affected())
        })
    }

    /// Where the kept part of a session's journal starts (scan time), once pruning
    /// behind its checkpoints has begun.
    pub async fn journal_kept_from(&self, session_id: &str) -> StoreResult<Option<f64>> {
        self.session_field(session_id, "journal_kept_from").await
    }

    /// Processed, non-late journal rows with `after_seq < seq <= up_to_seq`, in stamp
    /// order after `after` (stamp, seq): what a worker restored from the checkpoint
    /// at `after_seq` replays to be where it was.
    pub async fn journal_after_checkpoint(
        &self,
        session_id: &str,
        after_seq: i64,
        up_to_seq: i64,
        after: Option<(f64, i64)>,
        limit: i64,
    ) -> StoreResult<Vec<JournalRow>> {
        on_pool!(self, |pool| {
            // The first page seeks scans_by_stamp at the range's oldest stamp, found on
            // the primary key, rather than walk the session's whole journal. That walk
            // reads every session's rows in the range, so the later pages, which start
            // at their previous page's last stamp, skip it.
            let (stamp, seq) = match after {
                Some(after) => after,
                None => {
                    let oldest: Option<f64> = sqlx::query(AssertSqlSafe(format!(
                        "SELECT MIN(stamp) FROM scans WHERE seq > $1 AND seq <= $2 AND {} = $3",
                        pool.session_id_unindexed()
                    )))
                    .bind(after_seq)
                    .bind(up_to_seq)
                    .bind(session_id)
                    .fetch_one(pool)
                    .await?
                    .try_get(0)?;
                    match oldest {
                        Some(oldest) => (oldest, i64::MIN),
                        None => return Ok(Vec::new()),
                    }
                }
            };
            let rows = sqlx::query(
            "SELECT seq, sensor_id, stamp, ranges, pose_x, pose_y, pose_theta, codec FROM scans \
             WHERE session_id = $1 AND stamp >= $2 AND seq > $3 AND seq <= $4 AND late = 0 \
             AND (stamp > $5 OR (stamp = $6 AND seq > $7)) ORDER BY stamp, seq LIMIT $8",
        )
        .bind(session_id)
        .bind(stamp)
        .bind(after_seq)
        .bind(up_to_seq)
        .bind(stamp)
        .bind(stamp)
        .bind(seq)
        .bind(limit)
        .fetch_all(pool)
        .await?;
            rows.iter().map(journal_from_row).collect()
        })
    }
}
