//! The `lidarspace` command line.

use clap::{Args, Parser, Subcommand};
use lidarspace::config::{Config, Database};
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

#[derive(Args)]
struct ServeArgs {
    /// Address to listen on (port 0 picks a free port).
    #[arg(long, env = "LIDARSPACE_BIND", default_value = "127.0.0.1:8080")]
    bind: String,
    #[command(flatten)]
    config: Config,
}

#[derive(Args)]
struct DemoArgs {
    /// Address to listen on (port 0 picks a free port).
    #[arg(long, env = "LIDARSPACE_BIND", default_value = "127.0.0.1:8080")]
    bind: String,
    #[command(flatten)]
    database: Database,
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
        database: Database,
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
        database: Database,
    },
    /// Revoke a token by id.
    Revoke {
        #[command(flatten)]
        database: Database,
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
                database_url: args.database.url,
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
    let mut config = args.config;
    if config.admin_token.is_empty() {
        config.admin_token =
            lidarspace::api::auth::new_secret().map_err(|e| anyhow::anyhow!("{e:?}"))?;
        println!("admin token (shown once): {}", config.admin_token);
    } else if let Some(why) =
        lidarspace::api::admin_token::admin_token_weakness(&config.admin_token)
    {
        anyhow::bail!(
            "the admin token (--admin-token / LIDARSPACE_ADMIN_TOKEN) is too weak: {why}. \
             Use at least 32 random characters (e.g. `openssl rand -hex 32`), \
             or leave it out and one is made and printed once"
        );
    }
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
            let store = Store::open(&database.url).await?;
            anyhow::ensure!(store.get_room(&room).await?.is_some(), "no room `{room}`");
            let scope = Scope::parse(&scope)
                .ok_or_else(|| anyhow::anyhow!("scope must be ingest or read"))?;
            let created = lidarspace::api::tokens::make_token(&store, scope, &room, &name)
                .await
                .map_err(|e| anyhow::anyhow!("{e:?}"))?;
            println!("{}", serde_json::to_string_pretty(&created)?);
        }
        TokenAction::List { database } => {
            let store = Store::open(&database.url).await?;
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
            let store = Store::open(&database.url).await?;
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
