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

/// One file of the database (`main`, `wal`), for its size.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct DatabaseFileLabels {
    pub file: String,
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
    /// How long the journal writer held up commits to let the WAL start over.
    pub wal_restart_seconds: Histogram,
    /// TCP connections being served (issue #17: connection cap).
    pub connections_open: Gauge,
    /// TCP connections closed at accept because `max_connections` were open.
    pub connections_refused: Counter,
    /// Live WebSockets open.
    pub live_sockets: Gauge,
    /// Live WebSockets refused by a socket cap, or closed for silence.
    pub live_sockets_refused: Counter,
    pub live_sockets_idle_closed: Counter,
    /// Map grid chunks dropped to keep sessions' maps within their memory cap.
    pub map_chunks_dropped: Counter,
    /// Bearer secrets the store did not know.
    pub auth_failures: Counter,
    /// Bearer secrets refused from memory (negative cache, address over its failure budget).
    pub auth_refused_unchecked: Counter,
    /// Worker task handles held (one per open session, and finished ones until the next open).
    pub session_workers: Gauge,
    /// Open sessions whose worker runs on this server (shared database: those it leases).
    pub sessions_owned: Gauge,
    /// Leases this server renewed, took over from a dead server, and lost.
    pub lease_renewals: Counter,
    pub lease_takeovers: Counter,
    pub leases_lost: Counter,
    /// Frames for other servers' live clients dropped because the relay lagged.
    pub live_relay_dropped: Counter,
    /// K-means map requests answered from the cache, and computed.
    pub kmeans_cache_hits: Counter,
    pub kmeans_cache_misses: Counter,
    /// Ingest requests refused because their room was over its share.
    pub room_share_refused: Counter,
    /// Sessions deleted on request, and by the per-room session cap.
    pub sessions_deleted: Counter,
    pub sessions_capped: Counter,
    /// Map lines dropped to keep sessions' line stores within their cap.
    pub map_lines_dropped: Counter,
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
    /// Per open session: sensors declared down (silent for the room's `sensor_down_s`).
    pub sensors_down: Family<SessionLabels, Gauge>,
    pub sensors_bumped: Family<SessionLabels, Gauge>,
    /// Zone definitions created, changed or deleted.
    pub zone_changes: Counter,
    /// Zone events made by the workers (each once, live and stored).
    pub zone_events: Counter,
    /// Zone event and occupancy rows deleted by retention.
    pub zone_rows_pruned: Counter,
    // --- Bounded disk (issue 16) ---
    /// Track points deleted by `--track-retention` (closed sessions) and `--open-track-retention`.
    pub track_points_pruned: Counter,
    /// Free bytes (for unprivileged users) of the database's filesystem, at the last check.
    pub disk_free_bytes: Gauge,
    /// Bytes of the database's files (`main`, `wal`), at the last check.
    pub database_bytes: Family<DatabaseFileLabels, Gauge>,
    /// Ingest requests refused because free disk space was under `--min-free-disk`.
    pub low_disk_refused: Counter,
    /// Webhook deliveries acknowledged.
    pub webhook_delivered: Counter,
    /// Webhook attempts that failed (answered other than 2xx, or not reached).
    pub webhook_failed_attempts: Counter,
    /// Webhook deliveries given up (dead letters), overflowed ones included.
    pub webhook_dead: Counter,
    /// Webhook deliveries declared dead unsent because their subscription's outbox was full.
    pub webhook_overflowed: Counter,
    /// Webhook deliveries waiting (at the last prune pass).
    pub webhook_pending: Gauge,
    /// Rows in the webhook outbox, every state (at the last prune pass).
    pub webhook_outbox_rows: Gauge,
    /// 1 while the MQTT publisher is connected to its broker.
    pub mqtt_connected: Gauge,
    /// MQTT messages handed to the client's bounded queue (events and counts).
    pub mqtt_published: Counter,
    /// MQTT publishes the broker acknowledged (QoS 1).
    pub mqtt_acked: Counter,
    /// MQTT connection attempts that failed or connections lost.
    pub mqtt_reconnects: Counter,
    /// Stored zone events not yet handed to the MQTT client.
    pub mqtt_backlog: Gauge,
    /// MQTT counts messages skipped because the queue was full.
    pub mqtt_counts_skipped: Counter,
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
        let wal_restart_seconds = Histogram::new(exponential_buckets(0.0005, 2.0, 14));
        registry.register(
            "wal_restart_seconds",
            "How long the journal writer held up commits to let the WAL start over",
            wal_restart_seconds.clone(),
        );
        let connections_open = Gauge::default();
        registry.register(
            "connections_open",
            "TCP connections being served",
            connections_open.clone(),
        );
        let connections_refused = Counter::default();
        registry.register(
            "connections_refused",
            "TCP connections closed at accept because the connection cap was reached",
            connections_refused.clone(),
        );
        let live_sockets = Gauge::default();
        registry.register("live_sockets", "Live WebSockets open", live_sockets.clone());
        let live_sockets_refused = Counter::default();
        registry.register(
            "live_sockets_refused",
            "Live WebSockets refused by the per-token or server-wide socket cap",
            live_sockets_refused.clone(),
        );
        let live_sockets_idle_closed = Counter::default();
        registry.register(
            "live_sockets_idle_closed",
            "Live WebSockets closed because nothing, not even a pong, arrived within the idle timeout",
            live_sockets_idle_closed.clone(),
        );
        let map_chunks_dropped = Counter::default();
        registry.register(
            "map_chunks_dropped",
            "Least-seen map grid chunks dropped to keep a session's map within --max-map-bytes",
            map_chunks_dropped.clone(),
        );
        let auth_failures = Counter::default();
        registry.register(
            "auth_failures",
            "Bearer secrets looked up and not found (unknown or revoked)",
            auth_failures.clone(),
        );
        let auth_refused_unchecked = Counter::default();
        registry.register(
            "auth_refused_unchecked",
            "Bearer secrets refused without a lookup: recently unknown, or their address spent its failure budget",
            auth_refused_unchecked.clone(),
        );
        let session_workers = Gauge::default();
        registry.register(
            "session_workers",
            "Session worker handles held, as of the latest session opened",
            session_workers.clone(),
        );
        let sessions_owned = Gauge::default();
        registry.register(
            "sessions_owned",
            "Open sessions whose worker runs on this server",
            sessions_owned.clone(),
        );
        let lease_renewals = Counter::default();
        registry.register(
            "lease_renewals",
            "Session leases renewed by this server (shared database)",
            lease_renewals.clone(),
        );
        let lease_takeovers = Counter::default();
        registry.register(
            "lease_takeovers",
            "Session leases this server took after another server's had expired",
            lease_takeovers.clone(),
        );
        let leases_lost = Counter::default();
        registry.register(
            "leases_lost",
            "Session leases this server found taken by another server; their workers stopped",
            leases_lost.clone(),
        );
        let live_relay_dropped = Counter::default();
        registry.register(
            "live_relay_dropped",
            "Frame batches for other servers' live clients dropped because the relay lagged",
            live_relay_dropped.clone(),
        );
        let kmeans_cache_hits = Counter::default();
        registry.register(
            "kmeans_cache_hits",
            "K-means map requests answered from the cache",
            kmeans_cache_hits.clone(),
        );
        let kmeans_cache_misses = Counter::default();
        registry.register(
            "kmeans_cache_misses",
            "K-means maps computed",
            kmeans_cache_misses.clone(),
        );
        let room_share_refused = Counter::default();
        registry.register(
            "room_share_refused",
            "Ingest requests refused with 503 because their room held its share of the server's ingest or journal writer queue",
            room_share_refused.clone(),
        );
        let sessions_deleted = Counter::default();
        registry.register(
            "sessions_deleted",
            "Closed sessions deleted by DELETE /api/v1/sessions/{id}",
            sessions_deleted.clone(),
        );
        let sessions_capped = Counter::default();
        registry.register(
            "sessions_capped",
            "Oldest closed sessions deleted to keep their room within --max-sessions-per-room",
            sessions_capped.clone(),
        );
        let map_lines_dropped = Counter::default();
        registry.register(
            "map_lines_dropped",
            "Map lines dropped to keep sessions' line stores within --max-map-lines",
            map_lines_dropped.clone(),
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
        let sensors_down = Family::<SessionLabels, Gauge>::default();
        registry.register(
            "sensors_down",
            "Sensors of an open session declared down: silent for the room's sensor_down_s of scan time, so frames no longer wait for them",
            sensors_down.clone(),
        );
        let sensors_bumped = Family::<SessionLabels, Gauge>::default();
        registry.register(
            "sensors_bumped",
            "Sensors of an open session whose bump warning is raised: their static view is offset from their registered pose (bump_offset_m / bump_angle_rad)",
            sensors_bumped.clone(),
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
        let track_points_pruned = Counter::default();
        registry.register(
            "track_points_pruned",
            "Track points deleted by retention (closed and open sessions)",
            track_points_pruned.clone(),
        );
        let disk_free_bytes = Gauge::default();
        registry.register(
            "disk_free_bytes",
            "Free bytes of the database's filesystem at the last check",
            disk_free_bytes.clone(),
        );
        let database_bytes = Family::<DatabaseFileLabels, Gauge>::default();
        registry.register(
            "database_bytes",
            "Bytes of the database's main file and WAL at the last check",
            database_bytes.clone(),
        );
        let low_disk_refused = Counter::default();
        registry.register(
            "low_disk_refused",
            "Ingest requests answered 503 because free disk space was under the floor",
            low_disk_refused.clone(),
        );
        let webhook_delivered = Counter::default();
        registry.register(
            "webhook_delivered",
            "Webhook deliveries acknowledged with a 2xx",
            webhook_delivered.clone(),
        );
        let webhook_failed_attempts = Counter::default();
        registry.register(
            "webhook_failed_attempts",
            "Webhook attempts answered other than 2xx or not reached",
            webhook_failed_attempts.clone(),
        );
        let webhook_dead = Counter::default();
        registry.register(
            "webhook_dead",
            "Webhook deliveries given up after every attempt failed",
            webhook_dead.clone(),
        );
        let webhook_overflowed = Counter::default();
        registry.register(
            "webhook_overflowed",
            "Webhook deliveries declared dead unsent because the subscription's outbox was full",
            webhook_overflowed.clone(),
        );
        let webhook_pending = Gauge::default();
        registry.register(
            "webhook_pending",
            "Webhook deliveries waiting for an attempt",
            webhook_pending.clone(),
        );
        let webhook_outbox_rows = Gauge::default();
        registry.register(
            "webhook_outbox_rows",
            "Rows in the webhook outbox (pending, delivered and dead)",
            webhook_outbox_rows.clone(),
        );
        let mqtt_connected = Gauge::default();
        registry.register(
            "mqtt_connected",
            "1 while the MQTT publisher is connected to its broker",
            mqtt_connected.clone(),
        );
        let mqtt_published = Counter::default();
        registry.register(
            "mqtt_published",
            "MQTT messages handed to the client's bounded queue",
            mqtt_published.clone(),
        );
        let mqtt_acked = Counter::default();
        registry.register(
            "mqtt_acked",
            "MQTT publishes acknowledged by the broker",
            mqtt_acked.clone(),
        );
        let mqtt_reconnects = Counter::default();
        registry.register(
            "mqtt_reconnects",
            "MQTT connection attempts failed or connections lost",
            mqtt_reconnects.clone(),
        );
        let mqtt_backlog = Gauge::default();
        registry.register(
            "mqtt_backlog",
            "Stored zone events not yet handed to the MQTT client",
            mqtt_backlog.clone(),
        );
        let mqtt_counts_skipped = Counter::default();
        registry.register(
            "mqtt_counts_skipped",
            "MQTT counts messages skipped because the queue was full",
            mqtt_counts_skipped.clone(),
        );
        Metrics {
            registry: Arc::new(registry),
            track_points_pruned,
            disk_free_bytes,
            database_bytes,
            low_disk_refused,
            room_share_refused,
            sessions_deleted,
            sessions_capped,
            map_lines_dropped,
            kmeans_cache_hits,
            kmeans_cache_misses,
            session_workers,
            sessions_owned,
            lease_renewals,
            lease_takeovers,
            leases_lost,
            live_relay_dropped,
            auth_failures,
            auth_refused_unchecked,
            map_chunks_dropped,
            connections_open,
            connections_refused,
            live_sockets,
            live_sockets_refused,
            live_sockets_idle_closed,
            requests,
            scans_accepted,
            scans_duplicate,
            scans_late,
            scans_processed,
            journal_depth,
            commit_seconds,
            wal_restart_seconds,
            checkpoints_written,
            checkpoint_restores,
            checkpoint_restore_failures,
            checkpoint_age_seconds,
            restore_seconds,
            sensors_down,
            sensors_bumped,
            zone_changes,
            zone_events,
            zone_rows_pruned,
            webhook_delivered,
            webhook_failed_attempts,
            webhook_dead,
            webhook_overflowed,
            webhook_pending,
            webhook_outbox_rows,
            mqtt_connected,
            mqtt_published,
            mqtt_acked,
            mqtt_reconnects,
            mqtt_backlog,
            mqtt_counts_skipped,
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
