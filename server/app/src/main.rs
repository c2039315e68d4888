//! The `lidarspace` command line.

use clap::{Args, Parser, Subcommand};
use lidarspace::config::Config;
use tracing_subscriber::EnvFilter;

#[derive(Parser)]
#[command(
    name = "lidarspace",
    version,
    about = "People positions, tracks and line maps from 2-D laser range finders"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the server.
    Serve(Box<ServeArgs>),
    /// The server plus a simulated room of walkers streaming through the REST API; prints the viewer URL.
    Demo(DemoArgs),
    /// Upload a recording (NDJSON from GET .../scans, or a CARMEN log) through the REST API like a gateway.
    Replay(ReplayArgs),
    /// Import a recording into a new session through the REST API.
    Import {
        #[command(subcommand)]
        format: ImportFormat,
    },
    /// Export a session to a file through the REST API.
    Export {
        #[command(subcommand)]
        format: ExportFormat,
    },
    /// Read real sensors (Hokuyo SCIP 2.0, SICK CoLa-A/B) and post their scans, spooled on disk, to a server.
    Gateway {
        /// The gateway's configuration (see README "Connecting real sensors").
        #[arg(long)]
        config: std::path::PathBuf,
    },
    /// Manage room-bound tokens directly in the database.
    Token {
        #[command(subcommand)]
        action: TokenAction,
    },
}

#[derive(Args, Clone)]
struct DatabaseArg {
    /// SQLite URL; the file is created when missing.
    #[arg(
        long,
        env = "LIDARSPACE_DATABASE_URL",
        default_value = "sqlite://lidarspace.db"
    )]
    database: String,
}

#[derive(Args)]
struct ServeArgs {
    /// Address to listen on (port 0 picks a free port).
    #[arg(long, env = "LIDARSPACE_BIND", default_value = "127.0.0.1:8080")]
    bind: String,
    #[command(flatten)]
    database: DatabaseArg,
    /// The admin token; when missing, one is made and printed once.
    #[arg(long, env = "LIDARSPACE_ADMIN_TOKEN")]
    admin_token: Option<String>,
    /// Largest request body, bytes.
    #[arg(long, env = "LIDARSPACE_MAX_BODY_BYTES", default_value_t = 16 * 1024 * 1024)]
    max_body_bytes: usize,
    /// Most scans in one batch.
    #[arg(long, env = "LIDARSPACE_MAX_SCANS_PER_BATCH", default_value_t = 400)]
    max_scans_per_batch: usize,
    /// Most beams a sensor may have.
    #[arg(long, env = "LIDARSPACE_MAX_BEAMS", default_value_t = 10_000)]
    max_beams: usize,
    /// Most sensors in one room.
    #[arg(long, env = "LIDARSPACE_MAX_SENSORS_PER_ROOM", default_value_t = 64)]
    max_sensors_per_room: usize,
    /// Directory of the viewer's static files.
    #[arg(long, env = "LIDARSPACE_WEB_DIR")]
    web_dir: Option<std::path::PathBuf>,
    /// Extra origins allowed to open WebSockets (comma-separated); the server's own origin always is.
    #[arg(long, env = "LIDARSPACE_ALLOWED_ORIGINS", value_delimiter = ',')]
    allowed_origins: Vec<String>,
    /// Time a client has to send a whole request body (e.g. 10s); 408 after.
    #[arg(long, env = "LIDARSPACE_BODY_TIMEOUT", default_value = "10s", value_parser = humantime::parse_duration)]
    body_timeout: std::time::Duration,
    /// Average requests per second per token (0 = unlimited); 429 above.
    #[arg(long, env = "LIDARSPACE_RATE_LIMIT", default_value_t = 1000.0)]
    rate_limit: f64,
    /// Requests a token may make in a burst above its average rate.
    #[arg(long, env = "LIDARSPACE_RATE_BURST", default_value_t = 2000)]
    rate_burst: u32,
    /// Requests of one token served at the same time (0 = unlimited); 429 above.
    #[arg(
        long,
        env = "LIDARSPACE_MAX_CONCURRENT_PER_TOKEN",
        default_value_t = 32
    )]
    max_concurrent_per_token: usize,
    /// Limit the admin token like room tokens (by default it is exempt).
    #[arg(long, env = "LIDARSPACE_LIMIT_ADMIN")]
    limit_admin: bool,
    /// Ingest requests served at the same time by the server (0 = unlimited); 503 above.
    #[arg(long, env = "LIDARSPACE_MAX_CONCURRENT_INGEST", default_value_t = 256)]
    max_concurrent_ingest: usize,
    /// Accepted scans waiting for the pipeline above which ingest answers 503 (0 = unlimited).
    #[arg(long, env = "LIDARSPACE_MAX_INGEST_BACKLOG", default_value_t = 200_000)]
    max_ingest_backlog: usize,
    /// Largest WebSocket message a live client may send, bytes; larger ones close the socket with 1009.
    #[arg(long, env = "LIDARSPACE_WS_MAX_MESSAGE_BYTES", default_value_t = 64 * 1024)]
    ws_max_message_bytes: usize,
    /// How long raw scans of closed sessions are kept after processing (e.g. 24h, 7d); tracks are kept.
    #[arg(long, env = "LIDARSPACE_JOURNAL_RETENTION", default_value = "24h", value_parser = humantime::parse_duration)]
    journal_retention: std::time::Duration,
    /// How often to look for journal rows past the retention (tests use a short one).
    #[arg(long, env = "LIDARSPACE_JOURNAL_PRUNE_INTERVAL", default_value = "60s", value_parser = humantime::parse_duration, hide = true)]
    journal_prune_interval: std::time::Duration,
    /// How long a live ticket stays valid, e.g. `60s` or `2m`.
    #[arg(long, env = "LIDARSPACE_TICKET_TTL", default_value = "60s", value_parser = parse_ticket_ttl)]
    ticket_ttl: std::time::Duration,
    // --- Round-the-clock rooms (issue 16) ---
    /// Scan time between checkpoints of an open session's whole state (e.g. 60s); a restart
    /// replays only the journal after the newest one.
    #[arg(long, env = "LIDARSPACE_CHECKPOINT_INTERVAL", default_value = "60s", value_parser = parse_positive_duration)]
    checkpoint_interval: std::time::Duration,
    /// How long zone events and occupancy of closed sessions are kept (e.g. 30d).
    #[arg(long, env = "LIDARSPACE_ZONE_EVENT_RETENTION", default_value = "30d", value_parser = humantime::parse_duration)]
    zone_event_retention: std::time::Duration,
    /// Most zone events an open session keeps (its oldest are deleted beyond), at least 1.
    #[arg(long, env = "LIDARSPACE_MAX_ZONE_EVENTS_PER_SESSION", default_value_t = 1_000_000, value_parser = clap::value_parser!(i64).range(1..))]
    max_zone_events_per_session: i64,
    /// How long track points of closed sessions are kept (e.g. 90d); their summaries stay.
    #[arg(long, env = "LIDARSPACE_TRACK_RETENTION", default_value = "90d", value_parser = humantime::parse_duration)]
    track_retention: std::time::Duration,
    /// How long track points of open sessions are kept, in scan time before their newest
    /// frame (e.g. 5d); the summary stays the same.
    #[arg(long, env = "LIDARSPACE_OPEN_TRACK_RETENTION", default_value = "5d", value_parser = parse_positive_duration)]
    open_track_retention: std::time::Duration,
    /// Free bytes of the database's filesystem below which ingest answers 503 (0 = off), checked every second.
    #[arg(long, env = "LIDARSPACE_MIN_FREE_DISK", default_value_t = 2 << 30)]
    min_free_disk: u64,
    #[command(flatten)]
    hostile: HostileArgs,
    #[command(flatten)]
    outputs: OutputArgs,
}

/// Where zone events go besides the API (issue 19): webhooks and MQTT.
#[derive(Args)]
struct OutputArgs {
    /// Attempts of a webhook delivery before it is dead (dead letters are listed in the API).
    #[arg(long, env = "LIDARSPACE_WEBHOOK_MAX_ATTEMPTS", default_value_t = 8, value_parser = clap::value_parser!(i64).range(1..=100))]
    webhook_max_attempts: i64,
    /// Wait after a webhook delivery's first failure, doubled after each further one (up to 10 min).
    #[arg(long, env = "LIDARSPACE_WEBHOOK_BACKOFF", default_value = "1s", value_parser = parse_positive_duration)]
    webhook_backoff: std::time::Duration,
    /// Deliveries one webhook may have waiting; its oldest are declared dead (`outbox full`) beyond.
    #[arg(long, env = "LIDARSPACE_WEBHOOK_MAX_PENDING", default_value_t = 100_000, value_parser = clap::value_parser!(i64).range(1..))]
    webhook_max_pending: i64,
    /// How often the webhook outbox is pruned and its cap applied.
    #[arg(long, env = "LIDARSPACE_WEBHOOK_PRUNE_INTERVAL", default_value = "10s", value_parser = parse_positive_duration, hide = true)]
    webhook_prune_interval: std::time::Duration,
    /// MQTT broker for zone events and counts, `mqtt://host[:port]` or `mqtts://host[:port]` (TLS); none: not published.
    #[arg(long, env = "LIDARSPACE_MQTT_URL")]
    mqtt_url: Option<String>,
    /// Topic template: `{room}`, `{session}`, `{zone}` and `{type}` (an event's type or `counts`).
    #[arg(
        long,
        env = "LIDARSPACE_MQTT_TOPIC",
        default_value = "lidarspace/{room}/{zone}/{type}"
    )]
    mqtt_topic: String,
    /// MQTT client id; it also names the broker's persistent session.
    #[arg(long, env = "LIDARSPACE_MQTT_CLIENT_ID", default_value = "lidarspace")]
    mqtt_client_id: String,
    /// PEM file of the CA certificates an `mqtts://` broker's certificate must chain to (default: the platform's roots).
    #[arg(long, env = "LIDARSPACE_MQTT_CA_FILE")]
    mqtt_ca_file: Option<std::path::PathBuf>,
    /// MQTT username (its password from LIDARSPACE_MQTT_PASSWORD, never the command line).
    #[arg(long, env = "LIDARSPACE_MQTT_USERNAME")]
    mqtt_username: Option<String>,
    /// How often each open session's zone counts are published (retained).
    #[arg(long, env = "LIDARSPACE_MQTT_COUNTS_INTERVAL", default_value = "10s", value_parser = parse_positive_duration)]
    mqtt_counts_interval: std::time::Duration,
    /// MQTT messages held before they are sent (the client's bounded queue).
    #[arg(long, env = "LIDARSPACE_MQTT_QUEUE", default_value_t = 1000, value_parser = clap::value_parser!(u32).range(1..=1_000_000))]
    mqtt_queue: u32,
}

/// The limits against hostile clients (issue #17), kept together.
#[derive(Args)]
struct HostileArgs {
    /// Time a client has to send a request's headers (e.g. 10s); the connection is closed after.
    #[arg(long, env = "LIDARSPACE_HEADER_READ_TIMEOUT", default_value = "10s", value_parser = parse_positive_duration)]
    header_read_timeout: std::time::Duration,
    /// TCP connections served at once (0 = unlimited); further ones are closed at accept.
    #[arg(long, env = "LIDARSPACE_MAX_CONNECTIONS", default_value_t = 4096)]
    max_connections: usize,
    /// How often live WebSockets are pinged.
    #[arg(long, env = "LIDARSPACE_WS_PING_INTERVAL", default_value = "15s", value_parser = parse_positive_duration)]
    ws_ping_interval: std::time::Duration,
    /// A live WebSocket from which nothing (not even a pong) arrives for this long is closed.
    #[arg(long, env = "LIDARSPACE_WS_IDLE_TIMEOUT", default_value = "45s", value_parser = parse_positive_duration)]
    ws_idle_timeout: std::time::Duration,
    /// Live WebSockets open at once per room token (0 = unlimited); 429 above.
    #[arg(long, env = "LIDARSPACE_MAX_SOCKETS_PER_TOKEN", default_value_t = 16)]
    max_sockets_per_token: usize,
    /// Live WebSockets open at once on the server (0 = unlimited); 503 above.
    #[arg(long, env = "LIDARSPACE_MAX_SOCKETS", default_value_t = 1024)]
    max_sockets: usize,
    /// How far outside the room a scan's own pose may be, metres (|x| ≤ width + margin, |y| ≤ depth + margin); 422 beyond.
    #[arg(long, env = "LIDARSPACE_POSE_MARGIN", default_value_t = 10.0)]
    pose_margin: f64,
    /// Memory of one session's map grid, bytes (at least one 192 KiB chunk); beyond it the least-seen parts go.
    #[arg(long, env = "LIDARSPACE_MAX_MAP_BYTES", default_value_t = 128 * 1024 * 1024)]
    max_map_bytes: usize,
    /// Most of the server's ingest concurrency, backlog and journal writer queue one room may hold (above 0, up to 1 = no share); 503 for that room beyond.
    #[arg(long, env = "LIDARSPACE_ROOM_INGEST_SHARE", default_value_t = 0.5)]
    room_ingest_share: f64,
    /// Jobs the journal writer's queue holds (ingest requests and workers' results, at least 1); 503 when full.
    #[arg(long, env = "LIDARSPACE_WRITER_QUEUE_JOBS", default_value_t = 1024, value_parser = clap::value_parser!(u32).range(1..))]
    writer_queue_jobs: u32,
    /// Sessions a room keeps, its open one included (at least 1); beyond it the oldest closed ones are deleted.
    #[arg(long, env = "LIDARSPACE_MAX_SESSIONS_PER_ROOM", default_value_t = 10_000, value_parser = clap::value_parser!(i64).range(1..))]
    max_sessions_per_room: i64,
    /// Lines one session's map keeps (at least 1); beyond it the least-seen lines go.
    #[arg(long, env = "LIDARSPACE_MAX_MAP_LINES", default_value_t = 50_000, value_parser = clap::value_parser!(u32).range(1..))]
    max_map_lines: u32,
}

impl HostileArgs {
    fn apply(self, config: &mut Config) -> anyhow::Result<()> {
        anyhow::ensure!(
            self.pose_margin.is_finite() && self.pose_margin >= 0.0,
            "--pose-margin must be a non-negative number of metres"
        );
        config.pose_margin_m = self.pose_margin;
        config.max_map_bytes = self.max_map_bytes;
        anyhow::ensure!(
            self.room_ingest_share > 0.0 && self.room_ingest_share <= 1.0,
            "--room-ingest-share must be above 0 and at most 1"
        );
        config.room_ingest_share = self.room_ingest_share;
        config.writer_queue_jobs = self.writer_queue_jobs as usize;
        config.max_sessions_per_room = self.max_sessions_per_room;
        config.max_map_lines = self.max_map_lines as usize;
        config.header_read_timeout = self.header_read_timeout;
        config.max_connections = self.max_connections;
        config.ws_ping_interval = self.ws_ping_interval;
        config.ws_idle_timeout = self.ws_idle_timeout;
        config.max_sockets_per_token = self.max_sockets_per_token;
        config.max_sockets = self.max_sockets;
        Ok(())
    }
}

/// The MQTT publisher's settings from the flags, when a broker is named.
fn mqtt_settings(args: &OutputArgs) -> anyhow::Result<Option<lidarspace::mqtt::MqttSettings>> {
    let Some(url) = &args.mqtt_url else {
        return Ok(None);
    };
    let mut settings = lidarspace::mqtt::MqttSettings::parse(url, &args.mqtt_topic)
        .map_err(|e| anyhow::anyhow!("--mqtt-url/--mqtt-topic: {e}"))?;
    settings.client_id = args.mqtt_client_id.clone();
    settings.counts_interval = args.mqtt_counts_interval;
    settings.queue = args.mqtt_queue as usize;
    if let Some(ca_file) = &args.mqtt_ca_file {
        settings
            .trust(ca_file)
            .map_err(|e| anyhow::anyhow!("--mqtt-ca-file: {e}"))?;
    }
    if let Some(user) = &args.mqtt_username {
        let password = std::env::var("LIDARSPACE_MQTT_PASSWORD").unwrap_or_default();
        settings.credentials = Some((user.clone(), password));
    }
    Ok(Some(settings))
}

fn parse_positive_duration(s: &str) -> Result<std::time::Duration, String> {
    let d = humantime::parse_duration(s).map_err(|e| e.to_string())?;
    if d.is_zero() {
        return Err("must be more than 0 s".into());
    }
    Ok(d)
}

fn parse_ticket_ttl(s: &str) -> Result<std::time::Duration, String> {
    let ttl = humantime::parse_duration(s).map_err(|e| e.to_string())?;
    if ttl.is_zero() || ttl > std::time::Duration::from_secs(24 * 3600) {
        return Err("must be more than 0 s and at most 24 h".into());
    }
    Ok(ttl)
}

#[derive(Args)]
struct DemoArgs {
    /// Address to listen on (port 0 picks a free port).
    #[arg(long, env = "LIDARSPACE_BIND", default_value = "127.0.0.1:8080")]
    bind: String,
    #[command(flatten)]
    database: DatabaseArg,
    /// Simulated scenario (crowd_of_six, three_rectangles, face_to_face, side_by_side, ...).
    #[arg(long, default_value = "crowd_of_six")]
    scenario: String,
    /// Sessions to record, one scenario run each (0 = forever).
    #[arg(long, default_value_t = 0)]
    sessions: usize,
    /// Playback speed of the simulated gateway (1 = real time).
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// Carry the scans through emulated devices of this protocol (scip, cola-a, cola-b) and
    /// the real gateway instead of posting them directly.
    #[arg(long, value_parser = ["direct", "scip", "cola-a", "cola-b"], default_value = "direct")]
    via: String,
}

#[derive(Args)]
struct ReplayArgs {
    /// The recording: NDJSON (one scan batch per line) or a CARMEN log.
    file: std::path::PathBuf,
    /// Base URL of the server.
    #[arg(long, default_value = "http://127.0.0.1:8080")]
    server: String,
    /// Bearer token (ingest token of the room, or admin; CARMEN needs admin to register the laser).
    #[arg(long, env = "LIDARSPACE_TOKEN")]
    token: String,
    /// Post into this room's open session (opened if none).
    #[arg(long, conflicts_with = "session", required_unless_present = "session")]
    room: Option<String>,
    /// Post into this open session.
    #[arg(long)]
    session: Option<String>,
    /// 1 = real time, N = N times faster, max = as fast as the server accepts.
    #[arg(long, default_value = "1")]
    speed: lidarspace::replay::Speed,
    #[arg(long, value_enum, default_value_t = lidarspace::replay::Format::Auto)]
    format: lidarspace::replay::Format,
    /// Scans per request (one sensor's scans per request).
    #[arg(long, default_value_t = 4)]
    batch: usize,
    /// Retries of one request (connection errors, 5xx, 429) before giving up.
    #[arg(long, default_value_t = 8)]
    max_retries: u32,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
    /// Send the compact binary scan batch instead of JSON.
    #[arg(long)]
    binary: bool,
}

#[derive(Args)]
struct ImportArgs {
    file: std::path::PathBuf,
    /// Base URL of the server.
    #[arg(long, default_value = "http://127.0.0.1:8080")]
    server: String,
    /// Bearer token (admin, to make the room and register the sensors).
    #[arg(long, env = "LIDARSPACE_TOKEN")]
    token: String,
    /// An existing room to import into (default: a new room named after the file).
    #[arg(long)]
    room: Option<String>,
    /// Scans of one sensor per request (default: 50 for CARMEN's one laser; 4 for ROS files,
    /// whose sensors' scans must reach the server within the fusion lag of each other).
    #[arg(long)]
    batch: Option<usize>,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

impl ImportArgs {
    fn options(self, default_batch: usize) -> lidarspace::import::ImportOptions {
        lidarspace::import::ImportOptions {
            file: self.file,
            server: self.server,
            token: self.token,
            room: self.room,
            batch: self.batch.unwrap_or(default_batch),
            quiet: self.quiet,
        }
    }
}

#[derive(Args)]
struct RosImportArgs {
    #[command(flatten)]
    import: ImportArgs,
    /// A LaserScan topic and the sensor id its scans go to, e.g. `/scan=lrf-a`; repeatable
    /// (default: every LaserScan topic, named after its frame id).
    #[arg(long = "topic", value_parser = lidarspace::import::parse_topic_mapping)]
    topics: Vec<(String, String)>,
    /// The room-frame pose of a sensor the room does not have yet, `lrf-a=X,Y,THETA` (metres,
    /// radians); repeatable (default: the origin).
    #[arg(long = "pose", value_parser = lidarspace::import::parse_pose_mapping)]
    poses: Vec<(String, lidarspace_model::Pose)>,
    /// A `nav_msgs/Odometry` topic, e.g. `/odom`: moving sensors' poses (the pose of its
    /// `child_frame_id` in its `header.frame_id`, the room frame), interpolated at each scan.
    #[arg(long)]
    pose_topic: Option<String>,
    /// Moving sensors' poses from `tf2_msgs/TFMessage` on `/tf` and `/tf_static`: each scan
    /// frame's pose in the root of its tree (the room frame), interpolated at each scan.
    #[arg(long)]
    tf: bool,
}

#[derive(Subcommand)]
enum ImportFormat {
    /// A CARMEN log (`FLASER` lines with their poses), e.g. the Intel Research Lab log.
    Carmen(ImportArgs),
    /// A ROS 2 MCAP file with `sensor_msgs/msg/LaserScan` (CDR) topics.
    Mcap(RosImportArgs),
    /// A ROS 1 bag with `sensor_msgs/LaserScan` topics.
    Rosbag(RosImportArgs),
}

#[derive(Subcommand)]
enum ExportFormat {
    /// A session as an MCAP file for Foxglove (scans, people, the line map).
    Mcap {
        /// The session to export.
        #[arg(long)]
        session: String,
        /// The file to write.
        file: std::path::PathBuf,
        /// Scans as `foxglove` (foxglove.LaserScan, JSON) or `ros2` (sensor_msgs/msg/LaserScan, CDR).
        #[arg(long, value_parser = ["foxglove", "ros2"], default_value = "foxglove")]
        scans: String,
        /// Base URL of the server.
        #[arg(long, default_value = "http://127.0.0.1:8080")]
        server: String,
        /// Bearer token (read scope of the session's room, or admin).
        #[arg(long, env = "LIDARSPACE_TOKEN")]
        token: String,
    },
}

#[derive(Subcommand)]
enum TokenAction {
    /// Make an `ingest` or `read` token for a room and print it once.
    Create {
        #[command(flatten)]
        database: DatabaseArg,
        #[arg(long, value_parser = ["ingest", "read"])]
        scope: String,
        #[arg(long)]
        room: String,
        #[arg(long, default_value = "cli")]
        name: String,
    },
    /// List tokens (never their secrets).
    List {
        #[command(flatten)]
        database: DatabaseArg,
    },
    /// Revoke a token by id.
    Revoke {
        #[command(flatten)]
        database: DatabaseArg,
        id: String,
    },
}

#[tokio::main]
async fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    match run(Cli::parse()).await {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("lidarspace: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

async fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Serve(args) => serve(*args).await,
        Command::Token { action } => token(action).await,
        Command::Replay(args) => replay(args).await,
        Command::Import { format } => {
            let summary = match format {
                ImportFormat::Carmen(args) => lidarspace::import::carmen(args.options(50)).await?,
                ImportFormat::Mcap(args) => {
                    ros_import(lidarspace::import::RosContainer::Mcap, args).await?
                }
                ImportFormat::Rosbag(args) => {
                    ros_import(lidarspace::import::RosContainer::Rosbag, args).await?
                }
            };
            println!(
                "imported {} scans ({} accepted, {} late) into room {} session {}; map: {} segments",
                summary.scans,
                summary.accepted,
                summary.late,
                summary.room_id,
                summary.session_id,
                summary.segments
            );
            if summary.without_pose > 0 {
                println!(
                    "left out {} scans outside the poses' time span (poses are interpolated, never extrapolated)",
                    summary.without_pose
                );
            }
            Ok(())
        }
        Command::Export {
            format:
                ExportFormat::Mcap {
                    session,
                    file,
                    scans,
                    server,
                    token,
                },
        } => {
            let api = lidarspace::client::ApiClient::new(&server, &token)?;
            let bytes = api
                .download(
                    &format!("/api/v1/sessions/{session}/recording.mcap?scans={scans}"),
                    &file,
                )
                .await?;
            println!("wrote {} ({bytes} bytes)", file.display());
            Ok(())
        }
        Command::Gateway { config } => lidarspace::gateway_cmd::run(&config).await,
        Command::Demo(args) => {
            lidarspace::demo::run(lidarspace::demo::DemoOptions {
                bind: args.bind,
                database_url: args.database.database,
                scenario: args.scenario,
                sessions: args.sessions,
                speed: args.speed,
                via: match args.via.as_str() {
                    "scip" => Some(lidarspace_gateway::config::DriverKind::Scip),
                    "cola-a" => Some(lidarspace_gateway::config::DriverKind::ColaA),
                    "cola-b" => Some(lidarspace_gateway::config::DriverKind::ColaB),
                    _ => None,
                },
            })
            .await
        }
    }
}

async fn serve(args: ServeArgs) -> anyhow::Result<()> {
    let admin_token = match args.admin_token {
        Some(t) if !t.is_empty() => {
            if let Some(why) = lidarspace::api::admin_token::admin_token_weakness(&t) {
                anyhow::bail!(
                    "the admin token (--admin-token / LIDARSPACE_ADMIN_TOKEN) is too weak: {why}. \
                     Use at least 32 random characters (e.g. `openssl rand -hex 32`), \
                     or leave it out and one is made and printed once"
                );
            }
            t
        }
        _ => {
            let t = lidarspace::api::auth::new_secret().map_err(|e| anyhow::anyhow!("{e:?}"))?;
            println!("admin token (shown once): {t}");
            t
        }
    };
    let mut config = Config::new(args.database.database, admin_token);
    config.max_body_bytes = args.max_body_bytes;
    config.max_scans_per_batch = args.max_scans_per_batch;
    config.max_beams = args.max_beams;
    config.max_sensors_per_room = args.max_sensors_per_room;
    config.allowed_origins = args.allowed_origins;
    config.body_timeout = args.body_timeout;
    anyhow::ensure!(
        args.rate_limit.is_finite() && args.rate_limit >= 0.0,
        "--rate-limit must be a non-negative number"
    );
    config.rate_limit_per_s = args.rate_limit;
    config.rate_limit_burst = args.rate_burst;
    config.max_concurrent_per_token = args.max_concurrent_per_token;
    config.limit_admin = args.limit_admin;
    config.max_concurrent_ingest = args.max_concurrent_ingest;
    config.max_ingest_backlog = args.max_ingest_backlog;
    config.ws_max_message_bytes = args.ws_max_message_bytes;
    config.journal_retention = args.journal_retention;
    config.checkpoint_interval = args.checkpoint_interval;
    anyhow::ensure!(
        !args.journal_prune_interval.is_zero(),
        "--journal-prune-interval must be positive"
    );
    config.journal_prune_interval = args.journal_prune_interval;
    config.ticket_ttl = args.ticket_ttl;
    config.zone_event_retention = args.zone_event_retention;
    config.max_zone_events_per_session = args.max_zone_events_per_session;
    config.track_retention = args.track_retention;
    config.open_track_retention = args.open_track_retention;
    config.min_free_disk_bytes = args.min_free_disk;
    config.webhooks.max_attempts = args.outputs.webhook_max_attempts;
    config.webhooks.backoff = args.outputs.webhook_backoff;
    config.webhooks.max_pending = args.outputs.webhook_max_pending;
    config.webhooks.prune_interval = args.outputs.webhook_prune_interval;
    config.mqtt = mqtt_settings(&args.outputs)?;
    if let Some(dir) = args.web_dir {
        config.web_dir = dir;
    }
    args.hostile.apply(&mut config)?;
    let listener = tokio::net::TcpListener::bind(&args.bind).await?;
    // Tests and scripts read this line to find a port-0 server.
    println!("listening on http://{}", listener.local_addr()?);
    lidarspace::serve(listener, config, shutdown_signal()).await
}

async fn replay(args: ReplayArgs) -> anyhow::Result<()> {
    use lidarspace::replay::{Encoding, ReplayOptions, Target};
    let target = match (args.room, args.session) {
        (_, Some(session)) => Target::Session(session),
        (Some(room), None) => Target::Room(room),
        (None, None) => anyhow::bail!("give --room or --session"),
    };
    let summary = lidarspace::replay::run(ReplayOptions {
        file: args.file,
        server: args.server,
        token: args.token,
        target,
        speed: args.speed,
        format: args.format,
        batch: args.batch,
        encoding: if args.binary {
            Encoding::Binary
        } else {
            Encoding::Json
        },
        max_retries: args.max_retries,
        quiet: args.quiet,
    })
    .await?;
    let seconds = summary.elapsed.as_secs_f64();
    println!(
        "replayed {} scans in {} requests ({} retried) into session {}: {} accepted, {} duplicates, {} late; {:.2} s, {:.0} scans/s",
        summary.scans,
        summary.requests,
        summary.retries,
        summary.session_id.as_deref().unwrap_or("-"),
        summary.accepted,
        summary.duplicates,
        summary.late,
        seconds,
        summary.scans as f64 / seconds.max(1e-9)
    );
    Ok(())
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! { _ = ctrl_c => {}, _ = terminate => {} }
    tracing::info!("shutting down: finishing requests, then draining sessions");
}

async fn token(action: TokenAction) -> anyhow::Result<()> {
    use lidarspace::api::auth::Scope;
    use lidarspace::store::Store;
    match action {
        TokenAction::Create {
            database,
            scope,
            room,
            name,
        } => {
            let store = Store::open(&database.database).await?;
            anyhow::ensure!(store.get_room(&room).await?.is_some(), "no room `{room}`");
            let scope = Scope::parse(&scope)
                .ok_or_else(|| anyhow::anyhow!("scope must be ingest or read"))?;
            let created = lidarspace::api::tokens::make_token(&store, scope, &room, &name)
                .await
                .map_err(|e| anyhow::anyhow!("{e:?}"))?;
            println!("{}", serde_json::to_string_pretty(&created)?);
        }
        TokenAction::List { database } => {
            let store = Store::open(&database.database).await?;
            for t in store.list_tokens().await? {
                println!(
                    "{}\t{}\t{}\t{}\t{}",
                    t.id,
                    t.scope,
                    t.room_id,
                    t.name,
                    t.revoked_at.as_deref().unwrap_or("active")
                );
            }
        }
        TokenAction::Revoke { database, id } => {
            let store = Store::open(&database.database).await?;
            anyhow::ensure!(store.revoke_token(&id).await?, "no token `{id}`");
            println!("revoked {id}");
        }
    }
    Ok(())
}

async fn ros_import(
    container: lidarspace::import::RosContainer,
    args: RosImportArgs,
) -> anyhow::Result<lidarspace::import::ImportSummary> {
    lidarspace::import::ros(
        container,
        lidarspace::import::RosImportOptions {
            import: args.import.options(4),
            topics: args.topics,
            poses: args.poses,
            pose_sources: lidarspace::import::PoseSources {
                odometry_topic: args.pose_topic,
                tf: args.tf,
            },
        },
    )
    .await
}
