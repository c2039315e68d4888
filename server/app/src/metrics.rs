//! Prometheus metrics of one server, in its own registry (nothing process-global,
//! so tests can run many servers in one process).

use std::sync::Arc;

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct RequestLabels {
    /// The matched route template, e.g. `/api/v1/sessions/{session_id}/scans`.
    pub route: String,
    pub method: String,
    pub status: u16,
}

/// One open session, for per-session gauges (removed when the session closes,
/// so their number is bounded by the open sessions).
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct SessionLabels {
    pub session_id: String,
}

/// A gauge of seconds.
pub type SecondsGauge = Gauge<f64, std::sync::atomic::AtomicU64>;

#[derive(Clone)]
pub struct Metrics {
    registry: Arc<Registry>,
    pub requests: Family<RequestLabels, Counter>,
    pub scans_accepted: Counter,
    pub scans_duplicate: Counter,
    pub scans_late: Counter,
    pub scans_processed: Counter,
    /// Accepted scans not yet processed, over all sessions of this server.
    pub journal_depth: Gauge,
    /// Duration of one group commit of the journal.
    pub commit_seconds: Histogram,
    // --- Checkpoints (issue 16) ---
    /// Worker checkpoints handed to the writer.
    pub checkpoints_written: Counter,
    /// Sessions resumed from a checkpoint.
    pub checkpoint_restores: Counter,
    /// Checkpoints this build could not restore (another format version, corrupt).
    pub checkpoint_restore_failures: Counter,
    /// Per open session: scan time from its newest checkpoint to its newest processed scan.
    pub checkpoint_age_seconds: Family<SessionLabels, SecondsGauge>,
    /// Per open session: wall-clock time its worker took to restore and replay after the start.
    pub restore_seconds: Family<SessionLabels, SecondsGauge>,
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

impl Metrics {
    pub fn new() -> Metrics {
        let mut registry = Registry::with_prefix("lidarspace");
        let requests = Family::<RequestLabels, Counter>::default();
        registry.register(
            "http_requests",
            "HTTP requests by matched route, method and status",
            requests.clone(),
        );
        let scans_accepted = Counter::default();
        registry.register("scans_accepted", "Scans journaled", scans_accepted.clone());
        let scans_duplicate = Counter::default();
        registry.register(
            "scans_duplicate",
            "Scans ignored as duplicates of a journaled scan",
            scans_duplicate.clone(),
        );
        let scans_late = Counter::default();
        registry.register(
            "scans_late",
            "Scans older than one already processed for their sensor",
            scans_late.clone(),
        );
        let scans_processed = Counter::default();
        registry.register(
            "scans_processed",
            "Scans run through the pipeline",
            scans_processed.clone(),
        );
        let journal_depth = Gauge::default();
        registry.register(
            "journal_depth",
            "Journaled scans waiting for the pipeline",
            journal_depth.clone(),
        );
        let commit_seconds = Histogram::new(exponential_buckets(0.0005, 2.0, 14));
        registry.register(
            "journal_commit_seconds",
            "Duration of one journal group commit",
            commit_seconds.clone(),
        );
        let checkpoints_written = Counter::default();
        registry.register(
            "checkpoints_written",
            "Worker checkpoints stored with their results",
            checkpoints_written.clone(),
        );
        let checkpoint_restores = Counter::default();
        registry.register(
            "checkpoint_restores",
            "Open sessions resumed from a checkpoint",
            checkpoint_restores.clone(),
        );
        let checkpoint_restore_failures = Counter::default();
        registry.register(
            "checkpoint_restore_failures",
            "Checkpoints that could not be restored (another format version, corrupt); the journal was replayed instead",
            checkpoint_restore_failures.clone(),
        );
        let checkpoint_age_seconds = Family::<SessionLabels, SecondsGauge>::default();
        registry.register(
            "checkpoint_age_seconds",
            "Scan time from an open session's newest checkpoint to its newest processed scan",
            checkpoint_age_seconds.clone(),
        );
        let restore_seconds = Family::<SessionLabels, SecondsGauge>::default();
        registry.register(
            "session_restore_seconds",
            "Time an open session's worker took at start to restore its checkpoint and replay the journal after it",
            restore_seconds.clone(),
        );
        Metrics {
            registry: Arc::new(registry),
            requests,
            scans_accepted,
            scans_duplicate,
            scans_late,
            scans_processed,
            journal_depth,
            commit_seconds,
            checkpoints_written,
            checkpoint_restores,
            checkpoint_restore_failures,
            checkpoint_age_seconds,
            restore_seconds,
        }
    }

    /// The Prometheus text exposition.
    pub fn render(&self) -> String {
        let mut out = String::new();
        if prometheus_client::encoding::text::encode(&mut out, &self.registry).is_err() {
            out.clear();
        }
        out
    }
}
