//! `lidarspace import carmen FILE`: a CARMEN log into a new session, through the public REST API.

use std::time::Duration;

use anyhow::{Context, ensure};
use indicatif::{ProgressBar, ProgressStyle};
use lidarspace_core::carmen;
use serde_json::{Value, json};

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
pub const SENSOR_ID: &str = "carmen-front";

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
    let base = options.server.trim_end_matches('/').to_string();
    let client = reqwest::Client::builder()
        .timeout(Duration::from_secs(120))
        .build()?;
    let call = |method: reqwest::Method, path: String, body: Value| {
        let rb = client
            .request(method, format!("{base}{path}"))
            .bearer_auth(&options.token)
            .json(&body);
        async move {
            let resp = rb.send().await?;
            let status = resp.status();
            let body: Value = resp.json().await.unwrap_or(Value::Null);
            ensure!(status.is_success(), "{status}: {body}");
            anyhow::Ok(body)
        }
    };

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
            let room = call(reqwest::Method::POST, "/api/v1/rooms".into(),
                json!({"name": name, "width_m": (max_x - min_x).max(1.0), "depth_m": (max_y - min_y).max(1.0)})).await?;
            room["id"].as_str().context("room id")?.to_string()
        }
    };
    let m = &log.model;
    let angle_max = m.angle_min + (m.beam_count.saturating_sub(1)) as f64 * m.angle_increment;
    call(reqwest::Method::PUT, format!("/api/v1/rooms/{room_id}/sensors/{SENSOR_ID}"), json!({
        "model": "SICK LMS (CARMEN)", "angle_min": m.angle_min, "angle_max": angle_max, "angle_increment": m.angle_increment,
        "time_increment": m.time_increment, "scan_time": m.scan_time, "range_min": m.range_min, "range_max": m.range_max,
        "pose": {"x": 0.0, "y": 0.0, "theta": 0.0}})).await?;
    let session = call(
        reqwest::Method::POST,
        format!("/api/v1/rooms/{room_id}/sessions"),
        json!({}),
    )
    .await?;
    let session_id = session["id"].as_str().context("session id")?.to_string();

    let bar = if options.quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(log.scans.len() as u64)
    };
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} scans  {per_sec}  eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    for chunk in log.scans.chunks(options.batch) {
        let scans: Vec<Value> = chunk
            .iter()
            .map(|s| {
                json!({"sensor_id": SENSOR_ID, "stamp": s.stamp,
                "ranges": s.ranges.iter().map(|r| r.is_finite().then_some(*r)).collect::<Vec<_>>(),
                "pose": {"x": s.x, "y": s.y, "theta": s.theta}})
            })
            .collect();
        call(
            reqwest::Method::POST,
            format!("/api/v1/sessions/{session_id}/scans"),
            json!({"scans": scans}),
        )
        .await?;
        bar.inc(chunk.len() as u64);
    }
    bar.finish_and_clear();
    let closed = call(
        reqwest::Method::POST,
        format!("/api/v1/sessions/{session_id}/close"),
        json!({}),
    )
    .await?;
    let map = call(
        reqwest::Method::GET,
        format!("/api/v1/sessions/{session_id}/map"),
        Value::Null,
    )
    .await?;
    Ok(ImportSummary {
        room_id,
        session_id,
        scans: log.scans.len(),
        accepted: closed["scans_accepted"].as_i64().unwrap_or(0),
        late: closed["scans_late"].as_i64().unwrap_or(0),
        segments: map["segments"].as_array().map_or(0, Vec::len),
    })
}
