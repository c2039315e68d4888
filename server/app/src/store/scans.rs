//! The journal's `scans` table as the pool reads it: rows for workers, recordings and
//! retention. Ranges are stored as little-endian f32 blobs and handed out as `Vec<f32>`;
//! the writes are [`super::journal`]'s.

use lidarspace_model::Pose;
use sqlx::{AssertSqlSafe, Row};

use lidarspace_core::codec;

use super::{Dialect, Store, StoreError, StoreResult, StoreRow, decode_f32s, now_rfc3339};

/// One scan to append to a session's journal.
#[derive(Clone, Debug)]
pub struct JournalScan {
    pub sensor_id: String,
    pub stamp: f64,
    /// Metres per beam, NaN = no return.
    pub ranges: Vec<f32>,
    pub intensities: Option<Vec<f32>>,
    pub pose: Option<Pose>,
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

impl<'a> AppendRequest<'a> {
    /// Adds this request's outcome to a group commit's per-session counters
    /// `(session, accepted, duplicates, late)`; `seqs` holds each scan's journal
    /// seq, None for a duplicate.
    pub(super) fn tally(&self, seqs: &[Option<i64>], counts: &mut Vec<(&'a str, i64, i64, i64)>) {
        let accepted = seqs.iter().flatten().count() as i64;
        let duplicates = seqs.len() as i64 - accepted + self.late_duplicates;
        match counts.iter_mut().find(|c| c.0 == self.session_id) {
            Some(c) => {
                c.1 += accepted;
                c.2 += duplicates;
                c.3 += self.late;
            }
            None => counts.push((self.session_id, accepted, duplicates, self.late)),
        }
    }
}

/// One journal row read back for processing.
#[derive(Clone, Debug)]
pub struct JournalRow {
    pub seq: i64,
    pub sensor_id: String,
    pub stamp: f64,
    /// Metres per beam, NaN = no return.
    pub ranges: Vec<f32>,
    pub pose: Option<Pose>,
}

impl Store {
    /// Journal rows appended after `after_seq`, in append order.
    pub async fn journal_after(
        &self,
        session_id: &str,
        after_seq: i64,
        limit: i64,
    ) -> StoreResult<Vec<JournalRow>> {
        on_pool!(self, |pool| {
            // `+session_id` keeps SQLite off scans_by_stamp, which would visit (and sort)
            // every row of the session for each chunk; walking seq from `after_seq`
            // reads only what came after, the other sessions' rows without their blobs.
            let rows = sqlx::query(AssertSqlSafe(format!(
            "SELECT seq, sensor_id, stamp, ranges, pose_x, pose_y, pose_theta, codec FROM scans \
             WHERE {} = $1 AND seq > $2 ORDER BY seq LIMIT $3",
            pool.session_id_unindexed()
        )))
        .bind(session_id)
        .bind(after_seq)
        .bind(limit)
        .fetch_all(pool)
        .await?;
            rows.iter().map(journal_from_row).collect()
        })
    }

    /// Already-processed, non-late journal rows in stamp order after `after` (stamp, seq),
    /// for rebuilding a worker's pipeline after a restart: a recording's pages, without
    /// the intensities the pipeline does not use.
    pub async fn journal_processed_by_stamp(
        &self,
        session_id: &str,
        up_to_seq: i64,
        after: Option<(f64, i64)>,
        limit: i64,
    ) -> StoreResult<Vec<JournalRow>> {
        let rows = self
            .recorded_scans(session_id, up_to_seq, after, limit)
            .await?;
        Ok(rows
            .into_iter()
            .map(|r| JournalRow {
                seq: r.seq,
                sensor_id: r.sensor_id,
                stamp: r.stamp,
                ranges: r.ranges,
                pose: r.pose,
            })
            .collect())
    }
}

pub(super) fn journal_from_row(r: &impl StoreRow) -> StoreResult<JournalRow> {
    let x: Option<f64> = r.col(4)?;
    let y: Option<f64> = r.col(5)?;
    let theta: Option<f64> = r.col(6)?;
    Ok(JournalRow {
        seq: r.col(0)?,
        sensor_id: r.col(1)?,
        stamp: r.col(2)?,
        ranges: stored_values(r.col(3)?, r.col(7)?)?,
        pose: stored_pose(x, y, theta),
    })
}

/// How the journal writes ranges and intensities now (`scans.codec`): [`codec`].
pub(super) const JOURNAL_CODEC: i64 = 1;
/// `scans.codec` of rows written before the codec: little-endian `f32` per beam.
const RAW_F32: i64 = 0;

/// A ranges or intensities column read back, in the layout its row's `codec` names.
fn stored_values(bytes: Vec<u8>, layout: i64) -> StoreResult<Vec<f32>> {
    match layout {
        RAW_F32 => decode_f32s(&bytes).ok_or_else(|| {
            StoreError::Corrupt("a float array of a length not a multiple of 4".into())
        }),
        JOURNAL_CODEC => {
            codec::decode(&bytes).map_err(|e| StoreError::Corrupt(format!("journal scan: {e}")))
        }
        other => Err(StoreError::Corrupt(format!(
            "journal codec {other} unknown"
        ))),
    }
}

/// A scan's pose from its three nullable columns.
fn stored_pose(x: Option<f64>, y: Option<f64>, theta: Option<f64>) -> Option<Pose> {
    match (x, y, theta) {
        (Some(x), Some(y), Some(theta)) => Some(Pose { x, y, theta }),
        _ => None,
    }
}

/// One journaled scan as a recording gives it back.
#[derive(Clone, Debug)]
pub struct RecordedScan {
    pub seq: i64,
    pub sensor_id: String,
    pub stamp: f64,
    /// Metres per beam, NaN = no return.
    pub ranges: Vec<f32>,
    pub intensities: Option<Vec<f32>>,
    pub pose: Option<Pose>,
}

impl Store {
    /// The newest journal seq of a session (0 when it has none): a recording stops
    /// there, so scans arriving while it streams cannot slip in behind its position.
    pub async fn journal_last_seq(&self, session_id: &str) -> StoreResult<i64> {
        on_pool!(self, |pool| {
            let row = sqlx::query("SELECT COALESCE(MAX(seq), 0) FROM scans WHERE session_id = $1")
                .bind(session_id)
                .fetch_one(pool)
                .await?;
            Ok(row.try_get(0)?)
        })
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
        on_pool!(self, |pool| {
            let (stamp, seq) = after.unwrap_or((f64::NEG_INFINITY, i64::MIN));
            let rows = sqlx::query(
            // `stamp >= ?` lets SQLite seek `scans_by_stamp` to the page start; the OR alone is no range.
            "SELECT seq, sensor_id, stamp, ranges, intensities, pose_x, pose_y, pose_theta, codec FROM scans \
             WHERE session_id = $1 AND stamp >= $2 AND seq <= $3 AND late = 0 AND (stamp > $4 OR (stamp = $5 AND seq > $6)) \
             ORDER BY stamp, seq LIMIT $7",
        )
        .bind(session_id)
        .bind(stamp)
        .bind(up_to_seq)
        .bind(stamp)
        .bind(stamp)
        .bind(seq)
        .bind(limit)
        .fetch_all(pool)
        .await?;
            rows.iter()
                .map(|r| {
                    let x: Option<f64> = r.try_get(5)?;
                    let y: Option<f64> = r.try_get(6)?;
                    let theta: Option<f64> = r.try_get(7)?;
                    let layout: i64 = r.try_get(8)?;
                    Ok(RecordedScan {
                        seq: r.try_get(0)?,
                        sensor_id: r.try_get(1)?,
                        stamp: r.try_get(2)?,
                        ranges: stored_values(r.try_get(3)?, layout)?,
                        intensities: r
                            .try_get::<Option<Vec<u8>>, _>(4)?
                            .map(|bytes| stored_values(bytes, layout))
                            .transpose()?,
                        pose: stored_pose(x, y, theta),
                    })
                })
                .collect()
        })
    }

    /// When pruning of the session's journal began (RFC 3339), if it has.
    pub async fn journal_pruned_at(&self, session_id: &str) -> StoreResult<Option<String>> {
        self.session_field(session_id, "journal_pruned_at").await
    }

    /// Closed sessions, closed before `closed_before` (RFC 3339, the format of
    /// `closed_at`), that still have journal rows.
    pub async fn sessions_to_prune(
        &self,
        closed_before: &str,
        limit: i64,
    ) -> StoreResult<Vec<String>> {
        self.session_ids(
            "SELECT s.id FROM sessions s WHERE s.state = 'closed' AND s.closed_at < $1 \
             AND EXISTS (SELECT 1 FROM scans j WHERE j.session_id = s.id) ORDER BY s.seq LIMIT $2",
            closed_before,
            limit,
        )
        .await
    }

    /// Deletes up to `limit` processed journal rows of a closed session in one short
    /// transaction, marking the session pruned first; returns how many went.
    /// Rows past the session's processed position are never deleted.
    pub async fn prune_journal_batch(&self, session_id: &str, limit: i64) -> StoreResult<u64> {
        on_pool!(self, |pool| {
            let mut tx = pool.begin().await?;
            sqlx::query(
                "UPDATE sessions SET journal_pruned_at = COALESCE(journal_pruned_at, $1) \
             WHERE id = $2 AND state = 'closed'",
            )
            .bind(now_rfc3339())
            .bind(session_id)
            .execute(&mut *tx)
            .await?;
            let done = sqlx::query(
            "DELETE FROM scans WHERE seq IN (SELECT seq FROM scans WHERE session_id = $1 \
             AND seq <= (SELECT processed_seq FROM sessions WHERE id = $2 AND state = 'closed') LIMIT $3)",
        )
        .bind(session_id)
        .bind(session_id)
        .bind(limit)
        .execute(&mut *tx)
        .await?;
            tx.commit().await?;
            Ok(done.rows_affected())
        })
    }
}
