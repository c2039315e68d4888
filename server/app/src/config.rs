//! Server configuration: where to listen, which database, and the limits.

use std::path::PathBuf;
use std::time::Duration;

/// Everything `lidarspace serve` can be told.
#[derive(Clone, Debug)]
pub struct Config {
    /// SQLite URL, e.g. `sqlite://lidarspace.db`.
    pub database_url: String,
    /// The admin token (only its hash is kept after start).
    pub admin_token: String,
    /// Largest request body, bytes.
    pub max_body_bytes: usize,
    /// Most scans in one batch.
    pub max_scans_per_batch: usize,
    /// Most beams a sensor may have.
    pub max_beams: usize,
    /// Most sensors in one room.
    pub max_sensors_per_room: usize,
    /// Where the viewer's static files are.
    pub web_dir: PathBuf,
    /// Origins allowed to open WebSockets besides the server's own.
    pub allowed_origins: Vec<String>,
    /// How long a client may take to send a whole request body (408 after).
    pub body_timeout: Duration,
    /// Requests per second each token may make on average (0 = no limit).
    pub rate_limit_per_s: f64,
    /// Requests a token may make at once above its average rate.
    pub rate_limit_burst: u32,
    /// Requests of one token being served at the same time (0 = no limit).
    pub max_concurrent_per_token: usize,
    /// Whether the admin token is rate- and concurrency-limited like room tokens.
    pub limit_admin: bool,
    /// Tokens whose limiter state is kept; idle ones are evicted first.
    pub limiter_capacity: usize,
    /// Ingest requests being served at the same time by the whole server (0 = no limit); 503 above.
    pub max_concurrent_ingest: usize,
    /// Accepted but not yet processed scans of the whole server above which ingest answers 503 (0 = no limit).
    pub max_ingest_backlog: usize,
    /// Largest WebSocket message (and frame) a live client may send, bytes; larger closes with 1009.
    pub ws_max_message_bytes: usize,
    /// How long processed raw scans of closed sessions are kept (wall clock); tracks are kept.
    pub journal_retention: std::time::Duration,
    /// How often the retention task looks for journal rows to prune.
    pub journal_prune_interval: std::time::Duration,
    /// How long a live ticket stays valid.
    pub ticket_ttl: Duration,
    // --- Hostile clients (issue #17): connections, sockets, poses, maps. ---
    /// Time a client has to send a request's headers; the connection is closed after.
    pub header_read_timeout: Duration,
    /// TCP connections served at once; further ones are closed at accept (0 = no limit).
    pub max_connections: usize,
    /// How often a live socket is pinged.
    pub ws_ping_interval: Duration,
    /// A live socket from which nothing (not even a pong) arrives for this long is closed.
    pub ws_idle_timeout: Duration,
    /// Live sockets open at once per room token (0 = no limit); 429 above.
    pub max_sockets_per_token: usize,
    /// Live sockets open at once on the whole server (0 = no limit); 503 above.
    pub max_sockets: usize,
    /// How far outside the room (|x| ≤ width + margin, |y| ≤ depth + margin) a scan's pose may be, metres.
    pub pose_margin_m: f64,
    /// Memory of one session's map grid, bytes; beyond it the least-seen parts go.
    pub max_map_bytes: usize,
    /// Most of the server's ingest concurrency, backlog and writer queue one room may hold (0 to 1; 1 = no share).
    pub room_ingest_share: f64,
    /// Jobs the journal writer's queue holds; a room may fill `room_ingest_share` of it.
    pub writer_queue_jobs: usize,
    /// Sessions a room keeps, its open one included; the oldest closed ones go beyond.
    pub max_sessions_per_room: i64,
    /// Lines one session's map keeps; the least-seen go beyond.
    pub max_map_lines: usize,
    // --- end of the hostile-client block ---
    // --- Round-the-clock rooms (issue 16) ---
    /// Scan time between a worker's checkpoints of its whole state (> 0).
    pub checkpoint_interval: Duration,
    /// How long zone events and occupancy of closed sessions are kept (wall clock).
    pub zone_event_retention: Duration,
    /// Most zone events an open session keeps; its oldest go beyond.
    pub max_zone_events_per_session: i64,
    /// How long track points of closed sessions are kept (wall clock); summaries stay.
    pub track_retention: Duration,
    /// How long track points of open sessions are kept (scan time before the newest frame).
    pub open_track_retention: Duration,
    /// Free space of the database's filesystem below which ingest answers 503, bytes (0 = off).
    pub min_free_disk_bytes: u64,
    /// How often free space and database size are looked at.
    pub disk_check_interval: Duration,
    /// Retries and deadlines of webhook deliveries.
    pub webhooks: crate::webhooks::WebhookSettings,
    /// The MQTT broker zone events and counts go to (none: not published).
    pub mqtt: Option<crate::mqtt::MqttSettings>,
}

impl Config {
    /// Defaults for everything but the database and the token.
    pub fn new(database_url: impl Into<String>, admin_token: impl Into<String>) -> Config {
        Config {
            database_url: database_url.into(),
            admin_token: admin_token.into(),
            max_body_bytes: 16 * 1024 * 1024,
            max_scans_per_batch: 400,
            max_beams: 10_000,
            max_sensors_per_room: 64,
            web_dir: PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../web")),
            allowed_origins: Vec::new(),
            body_timeout: Duration::from_secs(10),
            rate_limit_per_s: 1000.0,
            rate_limit_burst: 2000,
            max_concurrent_per_token: 32,
            limit_admin: false,
            limiter_capacity: 10_000,
            max_concurrent_ingest: 256,
            max_ingest_backlog: 200_000,
            ws_max_message_bytes: 64 * 1024,
            journal_retention: std::time::Duration::from_secs(24 * 3600),
            journal_prune_interval: std::time::Duration::from_secs(60),
            ticket_ttl: Duration::from_secs(60),
            // Hostile clients (issue #17).
            header_read_timeout: Duration::from_secs(10),
            max_connections: 4096,
            ws_ping_interval: Duration::from_secs(15),
            ws_idle_timeout: Duration::from_secs(45),
            max_sockets_per_token: 16,
            max_sockets: 1024,
            pose_margin_m: 10.0,
            max_map_bytes: 128 * 1024 * 1024,
            room_ingest_share: 0.5,
            writer_queue_jobs: 1024,
            max_sessions_per_room: 10_000,
            max_map_lines: 50_000,
            checkpoint_interval: Duration::from_secs(60),
            zone_event_retention: Duration::from_secs(30 * 24 * 3600),
            max_zone_events_per_session: 1_000_000,
            track_retention: Duration::from_secs(90 * 24 * 3600),
            open_track_retention: Duration::from_secs(5 * 24 * 3600),
            min_free_disk_bytes: 2 << 30,
            disk_check_interval: Duration::from_secs(1),
            webhooks: crate::webhooks::WebhookSettings::default(),
            mqtt: None,
        }
    }
}
