//! Server configuration: every `lidarspace serve` flag with its `LIDARSPACE_*` variable, its
//! default and its check, declared once here (clap parses them; [`Config::new`] takes the same
//! defaults for servers started in code).

use std::path::PathBuf;
use std::time::Duration;

use clap::builder::RangedU64ValueParser;

/// The database, shared by `serve`, `demo` and `token`.
#[derive(clap::Args, Clone, Debug)]
pub struct Database {
    /// SQLite URL (the file is created when missing), or a `postgres://` URL of an existing database.
    #[arg(
        long = "database",
        value_name = "DATABASE",
        env = "LIDARSPACE_DATABASE_URL",
        default_value = "sqlite://lidarspace.db"
    )]
    pub url: String,
}

/// Everything `lidarspace serve` can be told (but where to listen).
#[derive(clap::Args, Clone, Debug)]
pub struct Config {
    #[command(flatten)]
    pub database: Database,
    /// The admin token; when missing (or empty), one is made and printed once. Only its hash
    /// is kept after start.
    #[arg(
        long,
        env = "LIDARSPACE_ADMIN_TOKEN",
        default_value = "",
        hide_default_value = true,
        hide_env_values = true
    )]
    pub admin_token: String,
    /// Largest request body, bytes.
    #[arg(long, env = "LIDARSPACE_MAX_BODY_BYTES", default_value_t = 16 * 1024 * 1024)]
    pub max_body_bytes: usize,
    /// Most scans in one batch.
    #[arg(long, env = "LIDARSPACE_MAX_SCANS_PER_BATCH", default_value_t = 400)]
    pub max_scans_per_batch: usize,
    /// Most beams a sensor may have.
    #[arg(long, env = "LIDARSPACE_MAX_BEAMS", default_value_t = 10_000)]
    pub max_beams: usize,
    /// Most sensors in one room.
    #[arg(long, env = "LIDARSPACE_MAX_SENSORS_PER_ROOM", default_value_t = 64)]
    pub max_sensors_per_room: usize,
    /// Directory of the viewer's static files.
    #[arg(
        long,
        env = "LIDARSPACE_WEB_DIR",
        default_value = concat!(env!("CARGO_MANIFEST_DIR"), "/../../web"),
        hide_default_value = true
    )]
    pub web_dir: PathBuf,
    /// Extra origins allowed to open WebSockets (comma-separated); the server's own origin always is.
    #[arg(long, env = "LIDARSPACE_ALLOWED_ORIGINS", value_delimiter = ',')]
    pub allowed_origins: Vec<String>,
    /// Time a client has to send a whole request body (e.g. 10s); 408 after.
    #[arg(long, env = "LIDARSPACE_BODY_TIMEOUT", default_value = "10s", value_parser = humantime::parse_duration)]
    pub body_timeout: Duration,
    /// Average requests per second per token (0 = unlimited); 429 above.
    #[arg(long = "rate-limit", value_name = "RATE_LIMIT", env = "LIDARSPACE_RATE_LIMIT", default_value_t = 1000.0, value_parser = non_negative)]
    pub rate_limit_per_s: f64,
    /// Requests a token may make in a burst above its average rate.
    #[arg(
        long = "rate-burst",
        value_name = "RATE_BURST",
        env = "LIDARSPACE_RATE_BURST",
        default_value_t = 2000
    )]
    pub rate_limit_burst: u32,
    /// Requests of one token served at the same time (0 = unlimited); 429 above.
    #[arg(
        long,
        env = "LIDARSPACE_MAX_CONCURRENT_PER_TOKEN",
        default_value_t = 32
    )]
    pub max_concurrent_per_token: usize,
    /// Limit the admin token like room tokens (by default it is exempt).
    #[arg(long, env = "LIDARSPACE_LIMIT_ADMIN")]
    pub limit_admin: bool,
    /// Tokens whose limiter state is kept; idle ones are evicted first.
    #[arg(skip = 10_000_usize)]
    pub limiter_capacity: usize,
    /// Ingest requests served at the same time by the server (0 = unlimited); 503 above.
    #[arg(long, env = "LIDARSPACE_MAX_CONCURRENT_INGEST", default_value_t = 256)]
    pub max_concurrent_ingest: usize,
    /// Accepted scans waiting for the pipeline above which ingest answers 503 (0 = unlimited).
    #[arg(long, env = "LIDARSPACE_MAX_INGEST_BACKLOG", default_value_t = 200_000)]
    pub max_ingest_backlog: usize,
    /// Largest WebSocket message a live client may send, bytes; larger ones close the socket with 1009.
    #[arg(long, env = "LIDARSPACE_WS_MAX_MESSAGE_BYTES", default_value_t = 64 * 1024)]
    pub ws_max_message_bytes: usize,
    /// How long raw scans of closed sessions are kept after processing (e.g. 24h, 7d); tracks are kept.
    #[arg(long, env = "LIDARSPACE_JOURNAL_RETENTION", default_value = "24h", value_parser = humantime::parse_duration)]
    pub journal_retention: Duration,
    /// How often to look for journal rows past the retention (tests use a short one).
    #[arg(long, env = "LIDARSPACE_JOURNAL_PRUNE_INTERVAL", default_value = "60s", value_parser = positive_duration, hide = true)]
    pub journal_prune_interval: Duration,
    /// How long a live ticket stays valid, e.g. `60s` or `2m`.
    #[arg(long, env = "LIDARSPACE_TICKET_TTL", default_value = "60s", value_parser = ticket_ttl)]
    pub ticket_ttl: Duration,
    // --- Hostile clients (issue #17): connections, sockets, poses, maps. ---
    /// Time a client has to send a request's headers (e.g. 10s); the connection is closed after.
    #[arg(long, env = "LIDARSPACE_HEADER_READ_TIMEOUT", default_value = "10s", value_parser = positive_duration)]
    pub header_read_timeout: Duration,
    /// TCP connections served at once (0 = unlimited); further ones are closed at accept.
    #[arg(long, env = "LIDARSPACE_MAX_CONNECTIONS", default_value_t = 4096)]
    pub max_connections: usize,
    /// How often live WebSockets are pinged.
    #[arg(long, env = "LIDARSPACE_WS_PING_INTERVAL", default_value = "15s", value_parser = positive_duration)]
    pub ws_ping_interval: Duration,
    /// A live WebSocket from which nothing (not even a pong) arrives for this long is closed.
    #[arg(long, env = "LIDARSPACE_WS_IDLE_TIMEOUT", default_value = "45s", value_parser = positive_duration)]
    pub ws_idle_timeout: Duration,
    /// Live WebSockets open at once per room token (0 = unlimited); 429 above.
    #[arg(long, env = "LIDARSPACE_MAX_SOCKETS_PER_TOKEN", default_value_t = 16)]
    pub max_sockets_per_token: usize,
    /// Live WebSockets open at once on the server (0 = unlimited); 503 above.
    #[arg(long, env = "LIDARSPACE_MAX_SOCKETS", default_value_t = 1024)]
    pub max_sockets: usize,
    /// How far outside the room a scan's own pose may be, metres (|x| ≤ width + margin, |y| ≤ depth + margin); 422 beyond.
    #[arg(long = "pose-margin", value_name = "POSE_MARGIN", env = "LIDARSPACE_POSE_MARGIN", default_value_t = 10.0, value_parser = non_negative)]
    pub pose_margin_m: f64,
    /// Memory of one session's map grid, bytes (at least one 192 KiB chunk); beyond it the least-seen parts go.
    #[arg(long, env = "LIDARSPACE_MAX_MAP_BYTES", default_value_t = 128 * 1024 * 1024)]
    pub max_map_bytes: usize,
    /// Most of the server's ingest concurrency, backlog and journal writer queue one room may hold (above 0, up to 1 = no share); 503 for that room beyond.
    #[arg(long, env = "LIDARSPACE_ROOM_INGEST_SHARE", default_value_t = 0.5, value_parser = share)]
    pub room_ingest_share: f64,
    /// Jobs the journal writer's queue holds (ingest requests and workers' results, at least 1); 503 when full.
    #[arg(long, env = "LIDARSPACE_WRITER_QUEUE_JOBS", default_value_t = 1024, value_parser = RangedU64ValueParser::<usize>::new().range(1..=u64::from(u32::MAX)))]
    pub writer_queue_jobs: usize,
    /// Sessions a room keeps, its open one included (at least 1); beyond it the oldest closed ones are deleted.
    #[arg(long, env = "LIDARSPACE_MAX_SESSIONS_PER_ROOM", default_value_t = 10_000, value_parser = clap::value_parser!(i64).range(1..))]
    pub max_sessions_per_room: i64,
    /// Lines one session's map keeps (at least 1); beyond it the least-seen lines go.
    #[arg(long, env = "LIDARSPACE_MAX_MAP_LINES", default_value_t = 50_000, value_parser = RangedU64ValueParser::<usize>::new().range(1..=u64::from(u32::MAX)))]
    pub max_map_lines: usize,
    // --- Round-the-clock rooms (issue 16) ---
    /// Scan time between checkpoints of an open session's whole state (e.g. 20s); a restart
    /// replays only the journal after the newest one, so this bounds restart time.
    #[arg(long, env = "LIDARSPACE_CHECKPOINT_INTERVAL", default_value = "20s", value_parser = positive_duration)]
    pub checkpoint_interval: Duration,
    /// How long zone events and occupancy of closed sessions are kept (e.g. 30d).
    #[arg(long, env = "LIDARSPACE_ZONE_EVENT_RETENTION", default_value = "30d", value_parser = humantime::parse_duration)]
    pub zone_event_retention: Duration,
    /// Most zone events an open session keeps (its oldest are deleted beyond), at least 1.
    #[arg(long, env = "LIDARSPACE_MAX_ZONE_EVENTS_PER_SESSION", default_value_t = 1_000_000, value_parser = clap::value_parser!(i64).range(1..))]
    pub max_zone_events_per_session: i64,
    /// How long track points of closed sessions are kept (e.g. 90d); their summaries stay.
    #[arg(long, env = "LIDARSPACE_TRACK_RETENTION", default_value = "90d", value_parser = humantime::parse_duration)]
    pub track_retention: Duration,
    /// How long track points of open sessions are kept, in scan time before their newest
    /// frame (e.g. 5d); the summary stays the same.
    #[arg(long, env = "LIDARSPACE_OPEN_TRACK_RETENTION", default_value = "5d", value_parser = positive_duration)]
    pub open_track_retention: Duration,
    /// Free bytes of the database's filesystem below which ingest answers 503 (0 = off), checked every second.
    #[arg(long = "min-free-disk", value_name = "MIN_FREE_DISK", env = "LIDARSPACE_MIN_FREE_DISK", default_value_t = 2 << 30)]
    pub min_free_disk_bytes: u64,
    /// How often free space and database size are looked at.
    #[arg(skip = Duration::from_secs(1))]
    pub disk_check_interval: Duration,
    /// Retries and deadlines of webhook deliveries.
    #[command(flatten)]
    pub webhooks: crate::webhooks::WebhookSettings,
    /// The MQTT broker zone events and counts go to (none: not published).
    #[command(flatten)]
    pub mqtt: crate::mqtt::MqttOutput,
}

impl Config {
    /// The flags' defaults (no `LIDARSPACE_*` variable is read) with this database and token.
    pub fn new(database_url: impl Into<String>, admin_token: impl Into<String>) -> Config {
        let mut config: Config = defaults();
        config.database.url = database_url.into();
        config.admin_token = admin_token.into();
        config
    }
}

/// A flag group as parsed from no flags and no environment: its declared defaults.
pub fn defaults<T: clap::Args + clap::FromArgMatches>() -> T {
    let command = T::augment_args(clap::Command::new("defaults")).mut_args(|arg| arg.env(None));
    let parsed = command
        .try_get_matches_from(["defaults"])
        .and_then(|matches| T::from_arg_matches(&matches));
    match parsed {
        Ok(value) => value,
        // Only a default that fails its own check gets here: a bug in a declaration.
        Err(e) => panic!("a declared default does not parse: {e}"),
    }
}

fn non_negative(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v >= 0.0 => Ok(v),
        _ => Err("must be a non-negative number".into()),
    }
}

fn share(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v > 0.0 && v <= 1.0 => Ok(v),
        _ => Err("must be above 0 and at most 1".into()),
    }
}

/// A duration above zero, e.g. `10s` or `2m`.
pub fn positive_duration(s: &str) -> Result<Duration, String> {
    let d = humantime::parse_duration(s).map_err(|e| e.to_string())?;
    if d.is_zero() {
        return Err("must be more than 0 s".into());
    }
    Ok(d)
}

fn ticket_ttl(s: &str) -> Result<Duration, String> {
    let ttl = humantime::parse_duration(s).map_err(|e| e.to_string())?;
    if ttl.is_zero() || ttl > Duration::from_secs(24 * 3600) {
        return Err("must be more than 0 s and at most 24 h".into());
    }
    Ok(ttl)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn code_defaults_are_the_flags_defaults() {
        let c = Config::new("sqlite::memory:", "t");
        assert_eq!(c.database.url, "sqlite::memory:");
        assert_eq!(c.max_body_bytes, 16 * 1024 * 1024);
        assert_eq!(c.rate_limit_per_s, 1000.0);
        assert_eq!(c.journal_retention, Duration::from_secs(24 * 3600));
        assert_eq!(c.zone_event_retention, Duration::from_secs(30 * 24 * 3600));
        assert_eq!(c.limiter_capacity, 10_000);
        assert_eq!(c.disk_check_interval, Duration::from_secs(1));
        assert_eq!(c.webhooks.max_backoff, Duration::from_secs(600));
        assert!(c.mqtt.settings.is_none());
        assert!(c.web_dir.join("index.html").exists(), "{:?}", c.web_dir);
    }
}
