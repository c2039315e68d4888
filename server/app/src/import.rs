//! `lidarspace import carmen FILE`: a CARMEN log into a new session, through the public REST API.
//!
//! A thin wrapper of [`crate::replay`]: it makes the room (unless given) and the
//! laser, opens a session, replays the log into it at full speed, closes it and
//! reports the line map. `lidarspace replay FILE --format carmen --room R` does
//! the upload alone, into a room's open session.

use anyhow::{Context, ensure};
use lidarspace_core::carmen;
use serde_json::json;

use crate::client::ApiClient;
use crate::replay::{self, Encoding, Format, ReplayOptions, Speed, Target};

pub struct ImportOptions {
    pub file: std::path::PathBuf,
    pub server: String,
    pub token: String,
    /// An existing room; when missing, a room named after the file is made (needs the admin token).
    pub room: Option<String>,
    /// Scans per request.
    pub batch: usize,
    /// Hide the progress bar (scripts, tests).
    pub quiet: bool,
}

/// What an import did.
pub struct ImportSummary {
    pub room_id: String,
    pub session_id: String,
    pub scans: usize,
    pub accepted: i64,
    pub late: i64,
    pub segments: usize,
}

/// The sensor id CARMEN scans are registered under (the front laser).
pub const SENSOR_ID: &str = replay::CARMEN_SENSOR_ID;

pub async fn carmen(options: ImportOptions) -> anyhow::Result<ImportSummary> {
    ensure!(options.batch >= 1, "--batch must be at least 1");
    let text = std::fs::read_to_string(&options.file)
        .with_context(|| format!("reading {}", options.file.display()))?;
    let log = carmen::parse_str(&text).map_err(|e| anyhow::anyhow!("{e}"))?;
    ensure!(
        !log.scans.is_empty(),
        "{} has no FLASER scans",
        options.file.display()
    );
    let api = ApiClient::new(&options.server, &options.token)?;
    let room_id = match &options.room {
        Some(room) => room.clone(),
        None => {
            let (min_x, max_x) = log
                .scans
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), s| {
                    (lo.min(s.x), hi.max(s.x))
                });
            let (min_y, max_y) = log
                .scans
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), s| {
                    (lo.min(s.y), hi.max(s.y))
                });
            let name = options
                .file
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_else(|| "carmen".into());
            let room = api
                .call(reqwest::Method::POST, "/api/v1/rooms",
                    Some(json!({"name": name, "width_m": extent(min_x, max_x), "depth_m": extent(min_y, max_y)})))
                .await?;
            room["id"].as_str().context("room id")?.to_string()
        }
    };
    // The laser before the session: a session knows the sensors registered when it opened.
    replay::ensure_carmen_sensor(&api, &room_id, &log.model).await?;
    let session = api
        .call(
            reqwest::Method::POST,
            &format!("/api/v1/rooms/{room_id}/sessions"),
            Some(json!({})),
        )
        .await?;
    let session_id = session["id"].as_str().context("session id")?.to_string();
    drop(text);
    let replayed = replay::run(ReplayOptions {
        file: options.file.clone(),
        server: options.server.clone(),
        token: options.token.clone(),
        target: Target::Session(session_id.clone()),
        speed: Speed::Max,
        format: Format::Carmen,
        batch: options.batch,
        encoding: Encoding::Json,
        max_retries: 8,
        quiet: options.quiet,
    })
    .await?;
    let closed = api
        .call(
            reqwest::Method::POST,
            &format!("/api/v1/sessions/{session_id}/close"),
            Some(json!({})),
        )
        .await?;
    let map = api
        .call(
            reqwest::Method::GET,
            &format!("/api/v1/sessions/{session_id}/map"),
            None,
        )
        .await?;
    Ok(ImportSummary {
        room_id,
        session_id,
        scans: replayed.scans as usize,
        accepted: closed["scans_accepted"].as_i64().unwrap_or(0),
        late: closed["scans_late"].as_i64().unwrap_or(0),
        segments: map["segments"].as_array().map_or(0, Vec::len),
    })
}

/// A room side that holds the log's poses: the server takes poses within the room's
/// extent of the origin (plus a margin), wherever in the room the origin is.
fn extent(min: f64, max: f64) -> f64 {
    (max - min).max(min.abs()).max(max.abs()).max(1.0)
}
