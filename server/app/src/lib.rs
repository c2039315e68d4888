//! # lidarspace: the service
//!
//! Sensor gateways upload laser scans over REST; lidarspace turns them into the
//! positions and tracks of the people in each room and a line map of the room.
//!
//! How a scan travels from a gateway to a dashboard, and which module does
//! what on the way, is told once: in the Architecture section of the
//! repository's `README.md`.

//! ## Modules
//! - [`api`]: one router per resource, auth, problem+json errors, the OpenAPI document.
//! - [`session`]: the writer, the workers and the registry of open sessions.
//! - [`store`]: every SQL query, one module per resource, typed values out.
//! - [`wire`]: the scan-batch codecs, re-exported from `lidarspace-model`.
//! - [`webhooks`]: the dispatcher of the webhook outbox.
//! - [`mqtt`]: the publisher of zone events and counts to an MQTT broker.
//! - [`metrics`]: the Prometheus registry of one server.
//! - [`config`]: limits and settings of `lidarspace serve`.
//! - [`disk`]: the disk guard (free space against `--min-free-disk`, database bytes).
//! - [`connections`]: the accept loop (header-read timeout, connection cap, client address).
//! - [`client`]: the REST client of the CLI commands below.
//! - [`gateway`]: a simulated sensor gateway; [`demo`]: `lidarspace demo`;
//!   [`import`]: `lidarspace import carmen|mcap|rosbag`; [`replay`]: `lidarspace replay`.
//! - [`mcap_out`]: a session as an MCAP file for Foxglove (scans, people, map);
//!   [`foxglove`]: the Foxglove messages it and the live Foxglove WebSocket send.

pub mod api;
pub mod calibrate;
pub mod client;
pub mod config;
pub mod connections;
pub mod demo;
pub mod disk;
pub mod foxglove;
pub mod gateway;
pub mod gateway_cmd;
pub mod ids;
pub mod import;
pub mod mcap_out;
pub mod memory;
pub mod metrics;
pub mod mqtt;
pub mod replay;
pub mod session;
pub mod store;
pub mod webhooks;

/// The scan-batch codecs, from [`lidarspace_model::wire`].
pub use lidarspace_model::wire;

use std::future::Future;
use std::time::Duration;

use api::{App, AppState};
use config::Config;
use metrics::Metrics;
use session::Sessions;
use store::Store;

/// Opens the database, resumes open sessions and builds the application.
pub async fn build(mut config: Config) -> anyhow::Result<(axum::Router, AppState)> {
    let store = Store::open(&config.database.url).await?;
    let metrics = Metrics::new();
    // `journal_depth` starts at 0: each resumed worker adds what its session left unprocessed.
    let durability = session::Durability {
        checkpoint_interval_s: config.checkpoint_interval.as_secs_f64(),
    };
    let sessions = Sessions::start_with(
        store.clone(),
        metrics.clone(),
        session::SessionLimits {
            max_map_bytes: config.max_map_bytes,
            max_map_lines: config.max_map_lines,
            writer_queue_jobs: config.writer_queue_jobs,
            room_writer_share: config.room_ingest_share,
        },
        durability,
    )
    .await?;
    session::retention::spawn(
        store.clone(),
        session::retention::Retention {
            keep: config.journal_retention,
            interval: config.journal_prune_interval,
        },
    );
    session::deletion::spawn_cap(
        store.clone(),
        metrics.clone(),
        session::deletion::SessionCap {
            max_per_room: config.max_sessions_per_room,
            interval: config.journal_prune_interval,
        },
    );
    session::zone_retention::spawn(
        store.clone(),
        metrics.clone(),
        session::zone_retention::ZoneRetention {
            keep: config.zone_event_retention,
            max_events_per_session: config.max_zone_events_per_session,
            interval: config.journal_prune_interval,
        },
    );
    session::track_retention::spawn(
        store.clone(),
        metrics.clone(),
        session::track_retention::TrackRetention {
            keep: config.track_retention,
            keep_open: config.open_track_retention,
            interval: config.journal_prune_interval,
        },
    );
    let disk = disk::DiskGuard::spawn(
        store.database_file(),
        config.min_free_disk_bytes,
        config.disk_check_interval,
        metrics.clone(),
    );
    webhooks::spawn(store.clone(), metrics.clone(), config.webhooks);
    memory::spawn_trim();
    if let Some(mqtt) = config.mqtt.settings.clone() {
        mqtt::spawn(store.clone(), sessions.clone(), metrics.clone(), mqtt);
    }
    let admin_hash = api::auth::hash_token(&config.admin_token);
    // Only the hash is kept: the running server holds no admin secret to leak.
    zeroize::Zeroize::zeroize(&mut config.admin_token);
    let state = AppState::new(App {
        store,
        config,
        sessions,
        metrics,
        admin_hash,
        limits: api::limits::Limits::new(),
        kmeans_cache: api::maps::KmeansCache::default(),
        disk,
    });
    Ok((api::router(state.clone()), state))
}

/// Serves on a bound listener until `shutdown` resolves, then drains every session.
pub async fn serve(
    listener: tokio::net::TcpListener,
    config: Config,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    let (router, state) = build(config).await?;
    tracing::info!(addr = %listener.local_addr()?, "lidarspace listening");
    connections::serve(listener, router, &state.config, &state.metrics, shutdown).await;
    state.sessions.drain(Duration::from_secs(30)).await;
    Ok(())
}
