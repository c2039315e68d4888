//! The disk guard: free space of the database's filesystem, looked at on a short
//! period (never per request), and the database's size on disk. Below the floor
//! (`--min-free-disk`) ingest answers 503 with `Retry-After` *before* the disk is
//! full, so what was accepted stays safe and workers can still store their
//! results; when space returns the next look lifts it, with no operator.
//! Reads, results and retention are not held back: retention frees space.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use crate::metrics::{DatabaseFileLabels, Metrics};

/// Whether free space is under the floor, as of the last look; cheap to clone.
#[derive(Clone, Default)]
pub struct DiskGuard {
    low: Arc<AtomicBool>,
}

/// What a look found.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DiskLook {
    /// Bytes an unprivileged process may still write on the database's filesystem.
    pub free_bytes: u64,
    /// The database file's and its WAL's bytes.
    pub main_bytes: u64,
    pub wal_bytes: u64,
}

impl DiskGuard {
    /// Whether ingest should be refused for want of space.
    pub fn is_low(&self) -> bool {
        self.low.load(Ordering::Relaxed)
    }

    /// Starts looking at the filesystem of `database` every `interval`, against
    /// `min_free_bytes` (0: never low, but still measured). None for a database
    /// without a file (in memory).
    pub fn spawn(
        database: Option<PathBuf>,
        min_free_bytes: u64,
        interval: Duration,
        metrics: Metrics,
    ) -> DiskGuard {
        let guard = DiskGuard::default();
        let Some(database) = database else {
            return guard;
        };
        let low = guard.low.clone();
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(interval);
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            let mut failing = false;
            loop {
                tick.tick().await;
                let path = database.clone();
                let look = tokio::task::spawn_blocking(move || look(&path)).await;
                let look = match look {
                    Ok(Ok(look)) => look,
                    Ok(Err(e)) => {
                        // Logged once per run of failures; the last verdict stands meanwhile.
                        if !failing {
                            tracing::warn!(error = %e, "cannot read the database filesystem's free space");
                        }
                        failing = true;
                        continue;
                    }
                    Err(_) => continue,
                };
                failing = false;
                metrics.disk_free_bytes.set(clamp_i64(look.free_bytes));
                for (file, bytes) in [("main", look.main_bytes), ("wal", look.wal_bytes)] {
                    metrics
                        .database_bytes
                        .get_or_create(&DatabaseFileLabels { file: file.into() })
                        .set(clamp_i64(bytes));
                }
                let now_low = min_free_bytes > 0 && look.free_bytes < min_free_bytes;
                let was_low = low.swap(now_low, Ordering::Relaxed);
                if now_low && !was_low {
                    tracing::warn!(
                        free_bytes = look.free_bytes,
                        min_free_bytes,
                        "free disk space under --min-free-disk: ingest answers 503 until it returns"
                    );
                } else if was_low && !now_low {
                    tracing::info!(
                        free_bytes = look.free_bytes,
                        "free disk space back: ingest resumes"
                    );
                }
            }
        });
        guard
    }
}

fn clamp_i64(v: u64) -> i64 {
    i64::try_from(v).unwrap_or(i64::MAX)
}

/// Bytes an unprivileged process may still write on the filesystem holding `path`.
pub fn free_bytes(path: &Path) -> std::io::Result<u64> {
    let stat = rustix::fs::statvfs(path)?;
    Ok(stat.f_bavail.saturating_mul(stat.f_frsize))
}

/// Free space of the filesystem holding `database` and the sizes of its files.
pub fn look(database: &Path) -> std::io::Result<DiskLook> {
    let free_bytes = free_bytes(database)?;
    let mut wal = database.as_os_str().to_owned();
    wal.push("-wal");
    let size = |p: &Path| std::fs::metadata(p).map_or(0, |m| m.len());
    Ok(DiskLook {
        free_bytes,
        main_bytes: size(database),
        wal_bytes: size(Path::new(&wal)),
    })
}
