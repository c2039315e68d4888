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
    /// Zone definitions created, changed or deleted.
    pub zone_changes: Counter,
    /// Zone events made by the workers (each once, live and stored).
    pub zone_events: Counter,
    /// Zone event and occupancy rows deleted by retention.
    pub zone_rows_pruned: Counter,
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
        let zone_changes = Counter::default();
        registry.register(
            "zone_changes",
            "Zones and counting lines created, changed or deleted",
            zone_changes.clone(),
        );
        let zone_events = Counter::default();
        registry.register(
            "zone_events",
            "Zone events made from frames",
            zone_events.clone(),
        );
        let zone_rows_pruned = Counter::default();
        registry.register(
            "zone_rows_pruned",
            "Zone event and occupancy rows deleted by retention",
            zone_rows_pruned.clone(),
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
            zone_changes,
            zone_events,
            zone_rows_pruned,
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
