//! The single journal writer: many ingest requests, one transaction.
//!
//! SQLite has one writer at a time anyway; funnelling every append through one
//! task lets a burst of requests share one `fsync`, so durability does not
//! cost throughput.

use std::sync::Arc;
use std::time::Instant;

use tokio::sync::{mpsc, oneshot};

use super::{IngestCounts, IngestError, SessionHandle};
use crate::metrics::Metrics;
use crate::store::{AppendRequest, JournalScan, Store};

pub enum WriteJob {
    Scans {
        session: Arc<SessionHandle>,
        scans: Vec<JournalScan>,
        reply: oneshot::Sender<Result<IngestCounts, IngestError>>,
    },
    /// Answers once every job before it is committed.
    Barrier(oneshot::Sender<()>),
}

/// Requests per group commit; a burst larger than this takes several commits.
const MAX_JOBS_PER_COMMIT: usize = 256;

pub async fn run(store: Store, metrics: Metrics, mut jobs: mpsc::Receiver<WriteJob>) {
    while let Some(first) = jobs.recv().await {
        let mut batch = vec![first];
        while batch.len() < MAX_JOBS_PER_COMMIT {
            match jobs.try_recv() {
                Ok(job) => batch.push(job),
                Err(_) => break,
            }
        }
        commit(&store, &metrics, batch).await;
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

async fn commit(store: &Store, metrics: &Metrics, batch: Vec<WriteJob>) {
    let mut prepared = Vec::new();
    let mut barriers = Vec::new();
    for job in batch {
        match job {
            WriteJob::Barrier(done) => barriers.push(done),
            WriteJob::Scans {
                session,
                scans,
                reply,
            } => {
                // Once a close has begun nothing more is journaled for the session, so
                // everything acknowledged is before the close's barrier and gets processed.
                if !session.is_open() {
                    let _ = reply.send(Err(IngestError::Closed));
                    continue;
                }
                match split_late(store, &session, scans).await {
                    Ok((scans, late, late_duplicates)) => prepared.push(Prepared {
                        session,
                        scans,
                        late,
                        late_duplicates,
                        reply,
                    }),
                    Err(e) => {
                        let _ = reply.send(Err(IngestError::from_store(&e)));
                    }
                }
            }
        }
    }
    if !prepared.is_empty() {
        let requests: Vec<AppendRequest<'_>> = prepared
            .iter()
            .map(|p| AppendRequest {
                session_id: &p.session.id,
                scans: &p.scans,
                late: p.late as i64,
                late_duplicates: p.late_duplicates as i64,
            })
            .collect();
        let started = Instant::now();
        let result = store.append_scans(&requests).await;
        metrics
            .commit_seconds
            .observe(started.elapsed().as_secs_f64());
        drop(requests);
        match result {
            Ok(outcome) => {
                for (p, inserted) in prepared.into_iter().zip(outcome) {
                    let accepted = inserted.iter().filter(|new| **new).count();
                    let counts = IngestCounts {
                        accepted,
                        duplicates: inserted.len() - accepted + p.late_duplicates,
                        late: p.late,
                    };
                    metrics.scans_accepted.inc_by(counts.accepted as u64);
                    metrics.scans_duplicate.inc_by(counts.duplicates as u64);
                    metrics.scans_late.inc_by(counts.late as u64);
                    metrics.journal_depth.inc_by(counts.accepted as i64);
                    p.session.wake.notify_one();
                    let _ = p.reply.send(Ok(counts));
                }
            }
            Err(e) => {
                tracing::warn!(error = %e, requests = prepared.len(), "group commit failed; nothing of it was acknowledged");
                for p in prepared {
                    let _ = p.reply.send(Err(IngestError::from_store(&e)));
                }
            }
        }
    }
    for done in barriers {
        let _ = done.send(());
    }
}

/// Splits off scans older than their sensor's newest processed scan: late,
/// unless the very same scan is already journaled (a gateway's retry), which is a duplicate.
async fn split_late(
    store: &Store,
    session: &SessionHandle,
    scans: Vec<JournalScan>,
) -> Result<(Vec<JournalScan>, usize, usize), crate::store::StoreError> {
    let mut keep = Vec::with_capacity(scans.len());
    let (mut late, mut duplicates) = (0, 0);
    for scan in scans {
        match session.newest_processed(&scan.sensor_id) {
            Some(newest) if scan.stamp < newest => {
                if store
                    .scan_exists(&session.id, &scan.sensor_id, scan.stamp)
                    .await?
                {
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
