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
    Serve(ServeArgs),
    /// The server plus a simulated room of walkers streaming through the REST API; prints the viewer URL.
    Demo(DemoArgs),
    /// Import a recording into a new session through the REST API.
    Import {
        #[command(subcommand)]
        format: ImportFormat,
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
    /// How long a live ticket stays valid, e.g. `60s` or `2m`.
    #[arg(long, env = "LIDARSPACE_TICKET_TTL", default_value = "60s", value_parser = parse_ticket_ttl)]
    ticket_ttl: std::time::Duration,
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
}

#[derive(Subcommand)]
enum ImportFormat {
    /// A CARMEN log (`FLASER` lines with their poses), e.g. the Intel Research Lab log.
    Carmen {
        file: std::path::PathBuf,
        /// Base URL of the server.
        #[arg(long, default_value = "http://127.0.0.1:8080")]
        server: String,
        /// Bearer token (admin, to make the room and register the sensor).
        #[arg(long, env = "LIDARSPACE_TOKEN")]
        token: String,
        /// An existing room to import into (default: a new room named after the file).
        #[arg(long)]
        room: Option<String>,
        /// Scans per request.
        #[arg(long, default_value_t = 50)]
        batch: usize,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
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
        Command::Serve(args) => serve(args).await,
        Command::Token { action } => token(action).await,
        Command::Import {
            format:
                ImportFormat::Carmen {
                    file,
                    server,
                    token,
                    room,
                    batch,
                    quiet,
                },
        } => {
            let summary = lidarspace::import::carmen(lidarspace::import::ImportOptions {
                file,
                server,
                token,
                room,
                batch,
                quiet,
            })
            .await?;
            println!(
                "imported {} scans ({} accepted, {} late) into room {} session {}; map: {} segments",
                summary.scans,
                summary.accepted,
                summary.late,
                summary.room_id,
                summary.session_id,
                summary.segments
            );
            Ok(())
        }
        Command::Demo(args) => {
            lidarspace::demo::run(lidarspace::demo::DemoOptions {
                bind: args.bind,
                database_url: args.database.database,
                scenario: args.scenario,
                sessions: args.sessions,
                speed: args.speed,
            })
            .await
        }
    }
}

async fn serve(args: ServeArgs) -> anyhow::Result<()> {
    let admin_token = match args.admin_token {
        Some(t) if !t.is_empty() => t,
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
    config.ticket_ttl = args.ticket_ttl;
    if let Some(dir) = args.web_dir {
        config.web_dir = dir;
    }
    let listener = tokio::net::TcpListener::bind(&args.bind).await?;
    // Tests and scripts read this line to find a port-0 server.
    println!("listening on http://{}", listener.local_addr()?);
    lidarspace::serve(listener, config, shutdown_signal()).await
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
