//! The journal writer's own connection: the hot path's writes, synchronous.
//!
//! Every other query goes through sqlx's pool, where each statement is a round
//! trip to the connection's thread. A group commit is dozens of statements
//! (a scan insert per scan, results of several sessions), so the writer owns
//! one plain SQLite connection on its own thread instead and runs the whole
//! transaction there with cached prepared statements: no hand-off per statement,
//! and the blobs are bound without copying. Same database, same schema; SQLite
//! serialises it with the pool's writers through the busy timeout. Its commits
//! leave the WAL unsynced (`synchronous = NORMAL`): the writer's syncer thread
//! syncs the WAL file itself ([`JournalWriter::wal_file`]) before anything is
//! acknowledged, so the rows can be handed on while the disk catches up.
//!
//! Checkpoints (copying the WAL back into the database file, with its own
//! `fsync`) would otherwise run inside the writer's commits and stall every
//! request waiting on them; a [`Checkpointer`] on another thread and connection
//! runs them beside the writer instead.

use std::path::Path;
use std::time::Duration;

use lidarspace_core::codec;
use rusqlite::{Connection, OpenFlags, OptionalExtension, TransactionBehavior, params};

use super::maps::encode_map;
use super::scans::JOURNAL_CODEC;
use super::{AppendRequest, ResultsCommit, StoreError, StoreResult};

/// The journal writer's connection (see the module doc), or on PostgreSQL its
/// pool ([`super::journal_pg`]).
pub struct JournalWriter {
    backend: WriterBackend,
}

enum WriterBackend {
    Sqlite(Connection),
    Postgres(super::journal_pg::PgJournal),
}

/// Per request, per scan: the journal seq it got, or None for a duplicate.
pub type Appended = Vec<Vec<Option<i64>>>;

impl JournalWriter {
    /// Opens the database file that `store` uses (migrated already by [`super::Store::open`]).
    pub fn open(store: &super::Store) -> StoreResult<JournalWriter> {
        let Some(filename) = store.filename() else {
            let pool = store.postgres_pool().cloned().ok_or_else(|| {
                StoreError::Corrupt("a store with neither a file nor a pool".into())
            })?;
            return Ok(JournalWriter {
                backend: WriterBackend::Postgres(super::journal_pg::PgJournal::open(
                    pool,
                    store.instance_id(),
                )?),
            });
        };
        let conn = open_connection(filename)?;
        conn.busy_timeout(Duration::from_secs(5))?;
        // NORMAL: a commit writes the WAL without syncing it, so the writer can hand
        // the rows on at once; the syncer thread then syncs the WAL ([`Self::wal_file`])
        // before any 202, which promises that the scans survive power loss.
        conn.pragma_update(None, "synchronous", "NORMAL")?;
        conn.pragma_update(None, "foreign_keys", "ON")?;
        conn.set_prepared_statement_cache_capacity(32);
        // The Checkpointer does this connection's checkpoints.
        conn.pragma_update(None, "wal_autocheckpoint", 0)?;
        // A log that started over is cut back to this size, so a burst does not keep
        // its disk space. Above the restart length: under steady load the file is
        // written over in place rather than cut and grown again each time.
        conn.pragma_update(None, "journal_size_limit", WAL_RESTART_BYTES * 5 / 4)?;
        Ok(JournalWriter {
            backend: WriterBackend::Sqlite(conn),
        })
    }

    /// Copies the little the [`Checkpointer`] left of the WAL, between two group
    /// commits, so that the next commit finds the log fully copied and starts it
    /// over: a cheap reset of the log's header rather than a blocking checkpoint.
    /// (The reset waits for no one: if a reader still holds an old snapshot, the
    /// log goes on growing and the Checkpointer asks again.)
    pub fn restart_wal(&self) -> StoreResult<()> {
        if let WriterBackend::Sqlite(conn) = &self.backend {
            conn.query_row("PRAGMA wal_checkpoint(PASSIVE)", [], |_| Ok(()))?;
        }
        Ok(())
    }

    /// The WAL file, for syncing commits from another thread (`fdatasync` of any
    /// handle of the file makes all of it durable); None for an in-memory database
    /// and on PostgreSQL, whose commits are durable when they return.
    /// The writer's connection keeps the WAL open, so the file stays the same one.
    pub fn wal_file(&self) -> StoreResult<Option<std::fs::File>> {
        let WriterBackend::Sqlite(conn) = &self.backend else {
            return Ok(None);
        };
        let Some(path) = conn.path().filter(|p| !p.is_empty()) else {
            return Ok(None);
        };
        // A read opens the WAL (and creates it, should every other connection be closed).
        conn.query_row("SELECT count(*) FROM sqlite_master", [], |_| Ok(()))?;
        let wal = format!("{path}-wal");
        match std::fs::File::open(&wal) {
            Ok(file) => Ok(Some(file)),
            Err(e) => Err(StoreError::Thread(std::io::Error::new(
                e.kind(),
                format!("opening {wal}: {e}"),
            ))),
        }
    }

    /// Whether a scan with this key is already in the journal. This is the
    /// duplicate check: the writer is the only writer of scans, so a lookup
    /// before each insert is exact (and cheaper than a unique index's page).
    pub fn scan_exists(&self, session_id: &str, sensor_id: &str, stamp: f64) -> StoreResult<bool> {
        match &self.backend {
            WriterBackend::Sqlite(conn) => scan_exists(conn, session_id, sensor_id, stamp),
            WriterBackend::Postgres(pg) => pg.scan_exists(session_id, sensor_id, stamp),
        }
    }

    /// The group commit: the scans of many requests and the results of many workers
    /// in one transaction, so one `fsync` covers them all. Each worker's results and
    /// its journal position are stored together or not at all.
    pub fn commit_group(
        &mut self,
        requests: &[AppendRequest<'_>],
        results: &[&ResultsCommit],
    ) -> StoreResult<Appended> {
        let conn = match &mut self.backend {
            WriterBackend::Sqlite(conn) => conn,
            WriterBackend::Postgres(pg) => return pg.commit_group(requests, results),
        };
        let tx = conn.transaction_with_behavior(TransactionBehavior::Immediate)?;
        let mut appended = Vec::with_capacity(requests.len());
        // (session, accepted, duplicates, late): one counter update per session and group.
        let mut counts: Vec<(&str, i64, i64, i64)> = Vec::new();
        {
            let mut insert = tx.prepare_cached(
                "INSERT INTO scans (session_id, sensor_id, stamp, ranges, intensities, pose_x, pose_y, pose_theta, codec) \
                 VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
            )?;
            for request in requests {
                let mut seqs = Vec::with_capacity(request.scans.len());
                for scan in request.scans {
                    let (x, y, theta) = match scan.pose {
                        Some(p) => (Some(p.x), Some(p.y), Some(p.theta)),
                        None => (None, None, None),
                    };
                    // Within the transaction, so a repeat inside one group is found too.
                    if scan_exists(&tx, request.session_id, &scan.sensor_id, scan.stamp)? {
                        seqs.push(None);
                        continue;
                    }
                    insert.execute(params![
                        request.session_id,
                        scan.sensor_id,
                        scan.stamp,
                        codec::encode_ranges(&scan.ranges),
                        scan.intensities
                            .as_ref()
                            .map(|v| codec::encode_intensities(v)),
                        x,
                        y,
                        theta,
                        JOURNAL_CODEC
                    ])?;
                    seqs.push(Some(tx.last_insert_rowid()));
                }
                request.tally(&seqs, &mut counts);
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

/// WAL bytes after which the log should start over: 256 MB (in frames of the
/// database's page size: 65536 of 4 KiB, 16384 of 16 KiB). Under
/// constant commits it never does by itself (each commit finds frames not yet copied),
/// so the [`Checkpointer`] catches up with the writer and then has the writer copy
/// the last few frames itself ([`JournalWriter::restart_wal`]). That copy and its
/// fsync of the database file hold up commits for 15–40 ms on this disk
/// (`lidarspace_wal_restart_seconds` times it). At 30 live rooms the WAL grows
/// about 80 MB/s: a restart every 3.3 s.
const WAL_RESTART_BYTES: i64 = 256 << 20;

/// On a small or nearly full disk the log starts over once it holds this share of
/// the space it could take (free space plus its own length), so that the WAL never
/// takes the disk: a full disk would stop the checkpoint from growing the database,
/// and so the log from ever starting over, even once space returns.
const WAL_SHARE_OF_SPACE: i64 = 4;

/// The log is never asked to start over below this length: restarts cost a sync.
const WAL_RESTART_MIN_BYTES: i64 = 1 << 20;

/// The Checkpointer's catch-up stops once a pass finds at most this many new bytes
/// of frames: what is left for the writer to copy between two commits.
const CATCH_UP_BYTES: i64 = 4 << 20;

/// Catch-up passes at most: under a write rate close to the disk's, the
/// Checkpointer never gets closer and the writer copies what is left.
const CATCH_UP_PASSES: usize = 8;

/// Checkpoints the WAL beside the writer (see the module doc).
pub struct Checkpointer {
    conn: Connection,
    /// The database file, whose filesystem's free space bounds the log.
    path: std::path::PathBuf,
    page_bytes: i64,
    /// [`CATCH_UP_BYTES`] in frames of this database's pages.
    catch_up_frames: i64,
}

impl Checkpointer {
    /// None on PostgreSQL, which checkpoints by itself.
    pub fn open(store: &super::Store) -> StoreResult<Option<Checkpointer>> {
        let Some(filename) = store.filename() else {
            return Ok(None);
        };
        let conn = open_connection(filename)?;
        conn.busy_timeout(Duration::from_secs(5))?;
        conn.pragma_update(None, "synchronous", "FULL")?;
        let page_bytes: i64 = conn
            .query_row("PRAGMA page_size", [], |r| r.get::<_, i64>(0))?
            .max(512);
        Ok(Some(Checkpointer {
            conn,
            path: filename.to_path_buf(),
            page_bytes,
            catch_up_frames: CATCH_UP_BYTES / page_bytes,
        }))
    }

    /// The log length in frames at which it should start over: [`WAL_RESTART_BYTES`],
    /// or less when the disk has little room ([`WAL_SHARE_OF_SPACE`]).
    fn restart_frames(&self, log_frames: i64) -> i64 {
        let restart_bytes = match crate::disk::free_bytes(&self.path) {
            Ok(free) => {
                let free = i64::try_from(free).unwrap_or(i64::MAX);
                let room = free.saturating_add(log_frames.max(0) * self.page_bytes);
                (room / WAL_SHARE_OF_SPACE).clamp(WAL_RESTART_MIN_BYTES, WAL_RESTART_BYTES)
            }
            // In memory (no file) or unreadable: the usual length.
            Err(_) => WAL_RESTART_BYTES,
        };
        restart_bytes / self.page_bytes
    }

    /// Copies what it can of the WAL into the database without blocking the writer.
    /// Returns whether the writer should now let the log start over: a busy writer
    /// keeps it from ever starting over by itself, and a blocking checkpoint here
    /// would wait for the write lock and starve. Once the log is long this catches
    /// up with the writer first, so that the writer's own share is small.
    pub fn checkpoint(&self) -> StoreResult<bool> {
        let mut log = self.passive()?;
        if log < self.restart_frames(log) {
            return Ok(false);
        }
        for _ in 0..CATCH_UP_PASSES {
            let now = self.passive()?;
            let grown = now - log;
            log = now;
            if grown <= self.catch_up_frames {
                break;
            }
        }
        Ok(true)
    }

    /// One passive checkpoint; the log's length in frames, -1 when it could not run
    /// (another checkpoint was running).
    fn passive(&self) -> StoreResult<i64> {
        Ok(self
            .conn
            .query_row("PRAGMA wal_checkpoint(PASSIVE)", [], |r| r.get(1))?)
    }
}

fn scan_exists(
    conn: &Connection,
    session_id: &str,
    sensor_id: &str,
    stamp: f64,
) -> StoreResult<bool> {
    let found = conn
        .prepare_cached("SELECT 1 FROM scans WHERE session_id = ? AND stamp = ? AND sensor_id = ?")?
        .query_row(params![session_id, stamp, sensor_id], |_| Ok(()))
        .optional()?;
    Ok(found.is_some())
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
    // Points before this stamp were pruned (open-session track retention) and are
    // in their tracks' pruned prefix: a replay after a restart must not add them again.
    let pruned_before: f64 = tx
        .prepare_cached("SELECT track_points_pruned_before FROM sessions WHERE id = ?")?
        .query_row([&commit.session_id], |r| r.get::<_, Option<f64>>(0))
        .optional()?
        .flatten()
        .unwrap_or(f64::NEG_INFINITY);
    // Each track's first and last sighting in this commit, for one upsert per track.
    let mut seen: Vec<(i64, f64, f64)> = Vec::new();
    {
        let mut insert = tx.prepare_cached(
            "INSERT INTO track_points (session_id, t, track_id, x, y) VALUES (?, ?, ?, ?, ?) \
             ON CONFLICT DO NOTHING",
        )?;
        for frame in &commit.frames {
            let t = frame.stamp;
            for person in &frame.people {
                let track_id = person.track_id as i64;
                if t >= pruned_before {
                    insert.execute(params![commit.session_id, t, track_id, person.x, person.y])?;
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
        let (segments, static_points) = encode_map(map)?;
        tx.prepare_cached(
            "INSERT INTO session_maps (session_id, stamp, segments, static_points) VALUES (?, ?, ?, ?) \
             ON CONFLICT (session_id) DO UPDATE SET stamp = excluded.stamp, segments = excluded.segments, \
             static_points = excluded.static_points",
        )?
        .execute(params![
            commit.session_id,
            map.stamp,
            segments,
            static_points
        ])?;
    }
    if let Some(checkpoint) = &commit.checkpoint {
        super::checkpoints::checkpoint_in(tx, checkpoint)?;
    }
    super::events::zone_results_in(
        tx,
        &commit.session_id,
        &commit.zone_events,
        &commit.occupancy,
    )?;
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
