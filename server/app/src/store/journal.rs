//! The journal writer's own connection: the hot path's writes, synchronous.
//!
//! Every other query goes through sqlx's pool, where each statement is a round
//! trip to the connection's thread. A group commit is dozens of statements
//! (a scan insert per scan, results of several sessions), so the writer owns
//! one plain SQLite connection on its own thread instead and runs the whole
//! transaction there with cached prepared statements: no hand-off per statement,
//! and the blobs are bound without copying. Same database, same schema, same
//! durability (WAL, `synchronous = FULL`); SQLite serialises it with the pool's
//! writers through the busy timeout.
//!
//! Checkpoints (copying the WAL back into the database file, with its own
//! `fsync`) would otherwise run inside the writer's commits and stall every
//! request waiting on them; a [`Checkpointer`] on another thread and connection
//! runs them beside the writer instead.

use std::path::Path;
use std::time::Duration;

use rusqlite::{Connection, OpenFlags, OptionalExtension, TransactionBehavior, params};

use super::{AppendRequest, ResultsCommit, StoreError, StoreResult};

/// The journal writer's connection (see the module doc).
pub struct JournalWriter {
    conn: Connection,
}

/// Per request, per scan: the journal seq it got, or None for a duplicate.
pub type Appended = Vec<Vec<Option<i64>>>;

impl JournalWriter {
    /// Opens the database file that `store` uses (migrated already by [`super::Store::open`]).
    pub fn open(store: &super::Store) -> StoreResult<JournalWriter> {
        let conn = open_connection(store.filename())?;
        conn.busy_timeout(Duration::from_secs(5))?;
        // FULL: a committed transaction survives power loss, which a 202 promises.
        conn.pragma_update(None, "synchronous", "FULL")?;
        conn.pragma_update(None, "foreign_keys", "ON")?;
        conn.set_prepared_statement_cache_capacity(32);
        // The Checkpointer does this connection's checkpoints.
        conn.pragma_update(None, "wal_autocheckpoint", 0)?;
        // A log that started over is cut back to this size, so a burst does not keep its disk space.
        conn.pragma_update(None, "journal_size_limit", WAL_RESTART_FRAMES * 4096)?;
        Ok(JournalWriter { conn })
    }

    /// Copies the rest of the WAL (the Checkpointer has done most of it) and has the
    /// next commit write it from the start again, between two group commits.
    pub fn restart_wal(&self) -> StoreResult<()> {
        self.conn
            .query_row("PRAGMA wal_checkpoint(RESTART)", [], |_| Ok(()))?;
        Ok(())
    }

    /// Whether a scan with this key is already in the journal.
    pub fn scan_exists(&self, session_id: &str, sensor_id: &str, stamp: f64) -> StoreResult<bool> {
        let found = self
            .conn
            .prepare_cached(
                "SELECT 1 FROM scans WHERE session_id = ? AND sensor_id = ? AND stamp = ?",
            )?
            .query_row(params![session_id, sensor_id, stamp], |_| Ok(()))
            .optional()?;
        Ok(found.is_some())
    }

    /// The group commit: the scans of many requests and the results of many workers
    /// in one transaction, so one `fsync` covers them all. Each worker's results and
    /// its journal position are stored together or not at all.
    pub fn commit_group(
        &mut self,
        requests: &[AppendRequest<'_>],
        results: &[&ResultsCommit],
    ) -> StoreResult<Appended> {
        let tx = self
            .conn
            .transaction_with_behavior(TransactionBehavior::Immediate)?;
        let mut appended = Vec::with_capacity(requests.len());
        // (session, accepted, duplicates, late): one counter update per session and group.
        let mut counts: Vec<(&str, i64, i64, i64)> = Vec::new();
        {
            let mut insert = tx.prepare_cached(
                "INSERT INTO scans (session_id, sensor_id, stamp, ranges, intensities, pose_x, pose_y, pose_theta) \
                 VALUES (?, ?, ?, ?, ?, ?, ?, ?) ON CONFLICT DO NOTHING",
            )?;
            for request in requests {
                let mut seqs = Vec::with_capacity(request.scans.len());
                for scan in request.scans {
                    let (x, y, theta) = match scan.pose {
                        Some((x, y, theta)) => (Some(x), Some(y), Some(theta)),
                        None => (None, None, None),
                    };
                    let inserted = insert.execute(params![
                        request.session_id,
                        scan.sensor_id,
                        scan.stamp,
                        scan.ranges,
                        scan.intensities,
                        x,
                        y,
                        theta
                    ])?;
                    seqs.push((inserted == 1).then(|| tx.last_insert_rowid()));
                }
                let accepted = seqs.iter().flatten().count() as i64;
                let duplicates = seqs.len() as i64 - accepted + request.late_duplicates;
                match counts.iter_mut().find(|c| c.0 == request.session_id) {
                    Some(c) => {
                        c.1 += accepted;
                        c.2 += duplicates;
                        c.3 += request.late;
                    }
                    None => counts.push((request.session_id, accepted, duplicates, request.late)),
                }
                appended.push(seqs);
            }
        }
        for (session_id, accepted, duplicates, late) in counts {
            tx.prepare_cached(
                "UPDATE sessions SET scans_accepted = scans_accepted + ?, scans_duplicate = scans_duplicate + ?, \
                 scans_late = scans_late + ? WHERE id = ?",
            )?
            .execute(params![accepted, duplicates, late, session_id])?;
        }
        for commit in results {
            results_in(&tx, commit)?;
        }
        tx.commit()?;
        Ok(appended)
    }
}

/// WAL frames after which the writer makes the log start over (see
/// [`Checkpointer::checkpoint`]): 256 MB of 4 KiB pages. That stalls commits for
/// about 15 ms (copying what came in during the last passive checkpoint, and an
/// fsync), so it should be rare: at 30 live rooms the WAL grows about 50 MB/s,
/// and a restart every 5 s delays well under 1 % of the frames.
const WAL_RESTART_FRAMES: i64 = 65536;

/// Checkpoints the WAL beside the writer (see the module doc).
pub struct Checkpointer {
    conn: Connection,
}

impl Checkpointer {
    pub fn open(store: &super::Store) -> StoreResult<Checkpointer> {
        let conn = open_connection(store.filename())?;
        conn.busy_timeout(Duration::from_secs(5))?;
        conn.pragma_update(None, "synchronous", "FULL")?;
        Ok(Checkpointer { conn })
    }

    /// Copies what it can of the WAL into the database without blocking the writer.
    /// Returns whether the log has grown long: a busy writer can keep it from ever
    /// starting over, and only the writer itself can then make it
    /// ([`JournalWriter::restart_wal`]); a blocking checkpoint here would wait for
    /// the write lock and starve.
    pub fn checkpoint(&self) -> StoreResult<bool> {
        // Even fully copied, a log only starts over when no commit came in meanwhile;
        // its length says whether that keeps happening.
        let log: i64 = self
            .conn
            .query_row("PRAGMA wal_checkpoint(PASSIVE)", [], |r| r.get(1))?;
        Ok(log >= WAL_RESTART_FRAMES)
    }
}

fn open_connection(filename: &Path) -> StoreResult<Connection> {
    let name = filename.to_string_lossy();
    // sqlx names `sqlite::memory:` databases `file:sqlx-in-memory-N` in shared-cache
    // mode, so a second connection sees the same database through that URI.
    let conn = if name.starts_with("file:sqlx-in-memory-") {
        Connection::open_with_flags(
            &*name,
            OpenFlags::SQLITE_OPEN_READ_WRITE
                | OpenFlags::SQLITE_OPEN_URI
                | OpenFlags::SQLITE_OPEN_MEMORY
                | OpenFlags::SQLITE_OPEN_SHARED_CACHE
                | OpenFlags::SQLITE_OPEN_NO_MUTEX,
        )?
    } else {
        Connection::open_with_flags(
            filename,
            OpenFlags::SQLITE_OPEN_READ_WRITE | OpenFlags::SQLITE_OPEN_NO_MUTEX,
        )?
    };
    Ok(conn)
}

/// Stores one worker's results and its journal position inside the group transaction.
fn results_in(tx: &rusqlite::Transaction<'_>, commit: &ResultsCommit) -> StoreResult<()> {
    for seq in &commit.late_seqs {
        tx.prepare_cached("UPDATE scans SET late = 1 WHERE seq = ?")?
            .execute([seq])?;
    }
    // Each track's first and last sighting in this commit, for one upsert per track.
    let mut seen: Vec<(i64, f64, f64)> = Vec::new();
    {
        let mut insert = tx.prepare_cached(
            "INSERT INTO track_points (session_id, t, track_id, x, y, vx, vy) VALUES (?, ?, ?, ?, ?, ?, ?) \
             ON CONFLICT DO NOTHING",
        )?;
        for frame in &commit.frames {
            let t = frame.stamp;
            for person in &frame.people {
                let track_id = person.track_id as i64;
                insert.execute(params![
                    commit.session_id,
                    t,
                    track_id,
                    person.x,
                    person.y,
                    person.vx,
                    person.vy
                ])?;
                match seen.iter_mut().find(|(id, _, _)| *id == track_id) {
                    Some((_, first, last)) => {
                        *first = first.min(t);
                        *last = last.max(t);
                    }
                    None => seen.push((track_id, t, t)),
                }
            }
        }
    }
    {
        let mut upsert = tx.prepare_cached(
            "INSERT INTO tracks (session_id, track_id, first_seen, last_seen) VALUES (?, ?, ?, ?) \
             ON CONFLICT (session_id, track_id) DO UPDATE SET \
             first_seen = MIN(first_seen, excluded.first_seen), last_seen = MAX(last_seen, excluded.last_seen)",
        )?;
        for (track_id, first, last) in seen {
            upsert.execute(params![commit.session_id, track_id, first, last])?;
        }
    }
    if let Some(map) = &commit.map {
        tx.prepare_cached(
            "INSERT INTO session_maps (session_id, stamp, segments, static_points) VALUES (?, ?, ?, ?) \
             ON CONFLICT (session_id) DO UPDATE SET stamp = excluded.stamp, segments = excluded.segments, \
             static_points = excluded.static_points",
        )?
        .execute(params![
            commit.session_id,
            map.stamp,
            map.segments_json,
            map.static_points
        ])?;
    }
    let last_frame = match commit.frames.last() {
        Some(frame) => {
            Some(serde_json::to_string(frame).map_err(|e| StoreError::Corrupt(e.to_string()))?)
        }
        None => None,
    };
    tx.prepare_cached(
        "UPDATE sessions SET processed_seq = MAX(processed_seq, ?), scans_processed = scans_processed + ?, \
         scans_late = scans_late + ?, last_frame = COALESCE(?, last_frame) WHERE id = ?",
    )?
    .execute(params![
        commit.processed_seq,
        commit.processed,
        commit.late_seqs.len() as i64,
        last_frame,
        commit.session_id
    ])?;
    Ok(())
}
