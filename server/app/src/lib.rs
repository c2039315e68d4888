//! # lidarspace: the service
//!
//! Sensor gateways upload laser scans over REST; lidarspace turns them into the
//! positions and tracks of the people in each room and a line map of the room.
//!
//! ## How a scan travels
//! 1. [`api::limits`] sheds load first (per-token rate and concurrency: 429;
//!    server-wide ingest cap and backlog: 503), then [`api::scans`] decodes the
//!    body ([`wire`]: JSON or the binary batch) and [`api::decode`] checks it
//!    against the session's sensors, answering problem+json with JSON pointers.
//! 2. [`session::writer`], the single writer thread, commits the scans of many
//!    requests in one SQLite transaction (WAL) on its own connection
//!    ([`store::journal`]); a syncer thread then `fdatasync`s the WAL, and only
//!    then does the request get its 202. Repeated `(sensor_id, stamp)` are
//!    duplicates; scans older than the newest processed one of their sensor are
//!    late. The committed rows go straight to their session's in-memory inbox
//!    (before the sync: live frames do not wait for the disk); a third thread
//!    checkpoints the WAL.
//! 3. [`session::worker`], one per open session, takes the new rows (from the
//!    journal instead after a restart or when it lags), feeds them in stamp order
//!    to the pure pipeline of `lidarspace-core`, sends the fused frames to live
//!    clients ([`api::live`]) at once and, at most every 100 ms, hands them with
//!    its journal position back to the writer, which stores both atomically in
//!    its next group commit. After a crash it rebuilds the pipeline from the
//!    journal, so every acknowledged scan is processed exactly once (and the
//!    frames live clients saw are the ones stored: processing is deterministic).
//! 4. Readers get results from [`store`] (people, tracks, summaries, exports,
//!    the raw-scan recording) and from the live stream; [`session::retention`]
//!    prunes raw scans of closed sessions after the retention time.

//! ## Modules
//! - [`api`]: one router per resource, auth, problem+json errors, the OpenAPI document.
//! - [`session`]: the writer, the workers and the registry of open sessions.
//! - [`store`]: every SQL query, behind one small interface.
//! - [`wire`]: the scan-batch codecs (JSON and the binary `application/vnd.lidarspace.scans.v1`).
//! - [`metrics`]: the Prometheus registry of one server.
//! - [`config`]: limits and settings of `lidarspace serve`.
//! - [`gateway`]: a simulated sensor gateway; [`demo`]: `lidarspace demo`;
//!   [`import`]: `lidarspace import carmen`; [`replay`]: `lidarspace replay`.

pub mod api;
pub mod config;
pub mod demo;
pub mod gateway;
pub mod import;
pub mod metrics;
pub mod replay;
pub mod session;
pub mod store;
pub mod wire;

use std::future::Future;
use std::time::Duration;

use api::{App, AppState};
use config::Config;
use metrics::Metrics;
use session::Sessions;
use store::Store;

/// Opens the database, resumes open sessions and builds the application.
pub async fn build(mut config: Config) -> anyhow::Result<(axum::Router, AppState)> {
    let store = Store::open(&config.database_url).await?;
    let metrics = Metrics::new();
    // The workers about to resume count down from what the last run left unprocessed.
    metrics.journal_depth.set(store.journal_backlog().await?);
    let sessions = Sessions::start(store.clone(), metrics.clone()).await?;
    session::retention::spawn(
        store.clone(),
        session::retention::Retention {
            keep: config.journal_retention,
            interval: config.journal_prune_interval,
        },
    );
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
    use axum::serve::ListenerExt;
    // Without TCP_NODELAY a small write (a live frame, a 202) can wait for the
    // peer's delayed ACK, tens of milliseconds.
    let listener = listener.tap_io(|stream| {
        if let Err(e) = stream.set_nodelay(true) {
            tracing::debug!(error = %e, "TCP_NODELAY not set");
        }
    });
    axum::serve(listener, router)
        .with_graceful_shutdown(shutdown)
        .await?;
    state.sessions.drain(Duration::from_secs(30)).await;
    Ok(())
}
