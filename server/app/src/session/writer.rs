//! The single writer: many ingest requests and many workers' results, one transaction.
//!
//! SQLite has one writer at a time anyway; funnelling every write of the hot path
//! through one thread (with its own connection, [`JournalWriter`]) lets a burst of
//! requests and the results of every session's worker share one transaction. A
//! commit only writes the WAL; a second thread, the syncer, makes it durable
//! (`fdatasync`, one for every commit that came in meanwhile) and only then
//! answers the requests. So once committed, the new rows go straight to their
//! session's in-memory inbox, and live frames never wait for the disk, while a
//! 202 still means the scans survive power loss. (Rows handed on are committed:
//! a crash of the process keeps them; only a power cut in the milliseconds before
//! the sync could lose a scan a live client has seen, and its gateway, without a
//! 202, sends it again.)
//!
//! A worker's results (frames, late marks, map) and its journal position are one
//! unit of a group: stored together or not at all. When a group fails, its parts
//! are retried alone once, so one session's bad results cannot fail everyone's scans.
//! Where the writer sits in the data flow: the README's Architecture section.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use tokio::sync::{mpsc, oneshot};

use super::{IngestCounts, IngestError, SessionHandle};
use crate::metrics::Metrics;
use crate::store::journal::{Appended, Checkpointer, JournalWriter};
use crate::store::{AppendRequest, JournalRow, JournalScan, ResultsCommit, Store, StoreError};

pub enum WriteJob {
    Scans {
        session: Arc<SessionHandle>,
        scans: Vec<JournalScan>,
        reply: oneshot::Sender<Result<IngestCounts, IngestError>>,
    },
    /// A worker's results with its new journal position. On an error the worker
    /// sends the same commit again; it never re-reads the rows.
    Results {
        commit: Arc<ResultsCommit>,
        reply: oneshot::Sender<Result<(), IngestError>>,
    },
    /// Answers once every job before it is committed and on disk.
    Barrier(oneshot::Sender<()>),
}

/// Jobs per group commit; a burst larger than this takes several commits.
const MAX_JOBS_PER_COMMIT: usize = 256;

/// Least time between two WAL checkpoints. Each ends with an fsync of the database
/// file, which the writer's next commit (an fsync of the WAL on the same disk) waits
/// behind: fewer, larger checkpoints cost the commits less (measured: p99 POST → frame
/// at 30 live rooms 10.8 ms at 250 ms, 12.1 ms at 100 ms, 12–19 ms at 50 ms).
const CHECKPOINT_INTERVAL: std::time::Duration = std::time::Duration::from_millis(250);

/// Starts the writer and checkpointer threads, the writer's queue holding
/// `queue_jobs` jobs; they stop once every sender is dropped.
pub fn start(
    store: &Store,
    metrics: Metrics,
    queue_jobs: usize,
) -> Result<mpsc::Sender<WriteJob>, StoreError> {
    let journal = JournalWriter::open(store)?;
    let checkpointer = Checkpointer::open(store)?;
    let (jobs_tx, jobs) = mpsc::channel(queue_jobs);
    // At most one pending nudge: a checkpoint covers every commit before it.
    let (committed, nudges) = std::sync::mpsc::sync_channel::<()>(1);
    let restart_due = Arc::new(AtomicBool::new(false));
    let restart_asked = restart_due.clone();
    // PostgreSQL checkpoints by itself: no thread, and the nudges go nowhere.
    if let Some(checkpointer) = checkpointer {
        std::thread::Builder::new()
            .name("wal-checkpoint".into())
            .spawn(move || {
                while nudges.recv().is_ok() {
                    match checkpointer.checkpoint() {
                        Ok(due) => {
                            if due {
                                restart_asked.store(true, Ordering::Relaxed)
                            }
                        }
                        Err(e) => {
                            tracing::warn!(error = %e, "WAL checkpoint failed; the next commit retries it")
                        }
                    }
                    std::thread::sleep(CHECKPOINT_INTERVAL);
                }
            })
            .map_err(StoreError::Thread)?;
    }
    let wal = journal.wal_file()?;
    let (answers, synced) = std::sync::mpsc::channel::<Answers>();
    std::thread::Builder::new()
        .name("wal-sync".into())
        .spawn(move || sync_and_answer(wal, synced))
        .map_err(StoreError::Thread)?;
    let writer = Writer {
        journal,
        metrics,
        committed,
        restart_due,
        answers,
    };
    std::thread::Builder::new()
        .name("journal-writer".into())
        .spawn(move || writer.run(jobs))
        .map_err(StoreError::Thread)?;
    Ok(jobs_tx)
}

/// The writer thread's state.
struct Writer {
    journal: JournalWriter,
    metrics: Metrics,
    /// Nudges the checkpointer after each commit.
    committed: std::sync::mpsc::SyncSender<()>,
    /// Set by the checkpointer when only the writer can let the WAL start over.
    restart_due: Arc<AtomicBool>,
    /// Each commit's answers, to the syncer.
    answers: std::sync::mpsc::Sender<Answers>,
}

impl Writer {
    /// The writer thread's loop; returns when every sender is gone.
    fn run(mut self, mut jobs: mpsc::Receiver<WriteJob>) {
        while let Some(first) = jobs.blocking_recv() {
            let mut batch = vec![first];
            while batch.len() < MAX_JOBS_PER_COMMIT {
                match jobs.try_recv() {
                    Ok(job) => batch.push(job),
                    Err(_) => break,
                }
            }
            let answers = commit(&mut self.journal, &self.metrics, batch);
            if self.answers.send(answers).is_err() {
                tracing::error!("the WAL syncer has stopped; the writer stops");
                return;
            }
            if self.restart_due.swap(false, Ordering::Relaxed) {
                // The commit path's one stall: timed, since it is what the latency tail sees.
                let started = Instant::now();
                if let Err(e) = self.journal.restart_wal() {
                    tracing::warn!(error = %e, "restarting the WAL failed; it is tried again later");
                }
                self.metrics
                    .wal_restart_seconds
                    .observe(started.elapsed().as_secs_f64());
            }
            // Full means a checkpoint is already due; it will see this commit too.
            let _ = self.committed.try_send(());
        }
    }
}

/// One request's scans after sorting out the late ones.
struct Prepared {
    session: Arc<SessionHandle>,
    scans: Vec<JournalScan>,
    late: usize,
    late_duplicates: usize,
    reply: oneshot::Sender<Result<IngestCounts, IngestError>>,
}

/// A worker's results waiting in a group.
struct PendingResults {
    commit: Arc<ResultsCommit>,
    reply: oneshot::Sender<Result<(), IngestError>>,
}

/// An ingest request's answer, sent once its commit is on disk.
struct Answer {
    reply: oneshot::Sender<Result<IngestCounts, IngestError>>,
    result: Result<IngestCounts, IngestError>,
}

impl Answer {
    fn new(
        reply: oneshot::Sender<Result<IngestCounts, IngestError>>,
        result: Result<IngestCounts, IngestError>,
    ) -> Self {
        Answer { reply, result }
    }

    fn send(self, synced: &std::io::Result<()>) {
        let result = match synced {
            Ok(()) => self.result,
            Err(e) => self.result.and(Err(IngestError::Unavailable(format!(
                "syncing the journal: {e}"
            )))),
        };
        let _ = self.reply.send(result);
    }
}

/// What a group commit owes its ingest requests and barriers once the WAL is on
/// disk. Workers' results are answered at once: they need no sync, since lost
/// with the disk they are made again from the journal (their journal position is
/// lost with them).
#[derive(Default)]
struct Answers {
    scans: Vec<Answer>,
    barriers: Vec<oneshot::Sender<()>>,
}

impl Answers {
    /// Whether scans were committed, so that the answers wait for a sync.
    fn scans_committed(&self) -> bool {
        self.scans.iter().any(|a| a.result.is_ok())
    }
}

/// The syncer thread: makes commits durable with one `fdatasync` of the WAL for
/// as many of them as came in meanwhile, then answers their requests. The writer
/// has already handed the rows on, so live frames never wait for the disk; a 202
/// (and a barrier) still does.
fn sync_and_answer(wal: Option<std::fs::File>, answers: std::sync::mpsc::Receiver<Answers>) {
    while let Ok(first) = answers.recv() {
        let mut batch = vec![first];
        batch.extend(answers.try_iter());
        let synced = match &wal {
            Some(wal) if batch.iter().any(Answers::scans_committed) => wal.sync_data(),
            _ => Ok(()),
        };
        if let Err(e) = &synced {
            tracing::error!(error = %e, "syncing the WAL failed; its scans are not acknowledged");
        }
        for answers in batch {
            for answer in answers.scans {
                answer.send(&synced);
            }
            for done in answers.barriers {
                let _ = done.send(());
            }
        }
    }
}

fn commit(store: &mut JournalWriter, metrics: &Metrics, batch: Vec<WriteJob>) -> Answers {
    let mut answers = Answers::default();
    let mut prepared = Vec::new();
    let mut results = Vec::new();
    let mut barriers = Vec::new();
    for job in batch {
        match job {
            WriteJob::Barrier(done) => barriers.push(done),
            WriteJob::Results { commit, reply } => results.push(PendingResults { commit, reply }),
            WriteJob::Scans {
                session,
                scans,
                reply,
            } => {
                // Once a close has begun nothing more is journaled for the session, so
                // everything acknowledged is before the close's barrier and gets processed.
                if !session.is_open() {
                    answers
                        .scans
                        .push(Answer::new(reply, Err(IngestError::Closed)));
                    continue;
                }
                match split_late(store, &session, scans) {
                    Ok((scans, late, late_duplicates)) => prepared.push(Prepared {
                        session,
                        scans,
                        late,
                        late_duplicates,
                        reply,
                    }),
                    Err(e) => answers
                        .scans
                        .push(Answer::new(reply, Err(IngestError::from_store(&e)))),
                }
            }
        }
    }
    if !prepared.is_empty() || !results.is_empty() {
        let started = Instant::now();
        let outcome = group(store, &prepared, &results);
        metrics
            .commit_seconds
            .observe(started.elapsed().as_secs_f64());
        match outcome {
            Ok(inserted) => {
                answer_scans(metrics, &mut answers, prepared, Ok(inserted));
                for r in results {
                    let _ = r.reply.send(Ok(()));
                }
            }
            Err(e) if prepared.len() + results.len() > 1 => {
                // Retry each part alone so one failing part fails only itself.
                tracing::warn!(error = %e, requests = prepared.len(), results = results.len(),
                    "group commit failed; retrying its parts alone");
                if !prepared.is_empty() {
                    let alone = group(store, &prepared, &[]);
                    answer_scans(metrics, &mut answers, prepared, alone);
                }
                for r in results {
                    let alone = group(store, &[], std::slice::from_ref(&r));
                    let _ = r
                        .reply
                        .send(alone.map(|_| ()).map_err(|e| IngestError::from_store(&e)));
                }
            }
            Err(e) => {
                for r in results {
                    let _ = r.reply.send(Err(IngestError::from_store(&e)));
                }
                answer_scans(metrics, &mut answers, prepared, Err(e));
            }
        }
    }
    answers.barriers = barriers;
    answers
}

/// One transaction of scan appends and worker results.
fn group(
    store: &mut JournalWriter,
    prepared: &[Prepared],
    results: &[PendingResults],
) -> Result<Appended, StoreError> {
    let requests: Vec<AppendRequest<'_>> = prepared
        .iter()
        .map(|p| AppendRequest {
            session_id: &p.session.id,
            scans: &p.scans,
            late: p.late as i64,
            late_duplicates: p.late_duplicates as i64,
        })
        .collect();
    let commits: Vec<&ResultsCommit> = results.iter().map(|r| r.commit.as_ref()).collect();
    store.commit_group(&requests, &commits)
}

/// The answers to the ingest requests of a group once it is committed (or failed);
/// hands the new journal rows to their sessions' workers.
fn answer_scans(
    metrics: &Metrics,
    answers: &mut Answers,
    prepared: Vec<Prepared>,
    outcome: Result<Appended, StoreError>,
) {
    match outcome {
        Ok(outcome) => {
            for (p, seqs) in prepared.into_iter().zip(outcome) {
                let total = p.scans.len();
                let rows: Vec<JournalRow> = p
                    .scans
                    .into_iter()
                    .zip(seqs)
                    .filter_map(|(scan, seq)| {
                        Some(JournalRow {
                            seq: seq?,
                            sensor_id: scan.sensor_id,
                            stamp: scan.stamp,
                            ranges: scan.ranges,
                            pose: scan.pose,
                        })
                    })
                    .collect();
                let accepted = rows.len();
                let counts = IngestCounts {
                    accepted,
                    duplicates: total - accepted + p.late_duplicates,
                    late: p.late,
                };
                metrics.scans_accepted.inc_by(counts.accepted as u64);
                metrics.scans_duplicate.inc_by(counts.duplicates as u64);
                metrics.scans_late.inc_by(counts.late as u64);
                p.session.deliver(rows);
                answers.scans.push(Answer::new(p.reply, Ok(counts)));
            }
        }
        Err(e) => {
            tracing::warn!(error = %e, requests = prepared.len(), "journal commit failed; nothing of it was acknowledged");
            for p in prepared {
                answers
                    .scans
                    .push(Answer::new(p.reply, Err(IngestError::from_store(&e))));
            }
        }
    }
}

/// Splits off scans older than their sensor's newest processed scan: late,
/// unless the very same scan is already journaled (a gateway's retry), which is a duplicate.
fn split_late(
    store: &JournalWriter,
    session: &SessionHandle,
    scans: Vec<JournalScan>,
) -> Result<(Vec<JournalScan>, usize, usize), crate::store::StoreError> {
    let mut keep = Vec::with_capacity(scans.len());
    let (mut late, mut duplicates) = (0, 0);
    for scan in scans {
        match session.newest_processed(&scan.sensor_id) {
            Some(newest) if scan.stamp < newest => {
                if store.scan_exists(&session.id, &scan.sensor_id, scan.stamp)? {
                    duplicates += 1;
                } else {
                    late += 1;
                }
            }
            _ => keep.push(scan),
        }
    }
    Ok((keep, late, duplicates))
}
