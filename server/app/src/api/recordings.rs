//! Recordings: a session's journaled raw scans streamed back as NDJSON.
//!
//! Each line is one scan batch in the API's JSON (`{"scans": [...]}`), so the
//! body is directly a file for `lidarspace replay`; replaying it into a fresh
//! room with the same sensors gives the same tracks. Scans go in stamp order,
//! a few dozen per line, read from the store a page at a time so a session of
//! hours is never held in memory. Ranges are `f32` printed as the shortest text
//! that reads back to the same `f32`; beams without a return are `null`.
//!
//! Scans the worker found late (never processed) are left out, as are scans
//! journaled after the request began. Retention prunes the raw scans of closed
//! sessions (`--journal-retention`); once pruning of a session has begun the
//! route answers 410 Gone rather than give an incomplete recording. Open
//! sessions lose the old scans behind their checkpoints: their recording is
//! what is kept, from the stamp the `Journal-Kept-From` header gives (410 when
//! nothing is kept).

use axum::body::Body;
use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use futures_util::stream;
use lidarspace_model::wire::{ScanIn, ScanRecord};
use serde::Deserialize;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::auth::Principal;
use super::error::{ApiResult, Problem, problem_response};
use super::sessions::session_or_404;
use crate::mcap_out::{ScanEncoding, SessionMcap};
use crate::store::{RecordedScan, TrackCursor, TrackPointRow, TrackQuery, TrackScope};

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(session_scans))
        .routes(routes!(session_mcap))
}

/// Journal rows read per store query.
const PAGE_ROWS: i64 = 400;
/// Scans per NDJSON line.
const SCANS_PER_LINE: usize = 40;

/// One line of a recording: a scan batch as `POST .../scans` takes it.
pub use crate::wire::RecordBatch as RecordedBatch;

#[utoipa::path(get, path = "/api/v1/sessions/{session_id}/scans", tag = "sessions", security(("bearer" = [])),
    params(("session_id" = String, Path)),
    responses(
        (status = 200, body = RecordedBatch, content_type = "application/x-ndjson",
            description = "The session's journaled scans in stamp order, one scan batch (the API's JSON) per line: \
                a file for `lidarspace replay`. Late scans are left out. Streamed; a session of hours is fine.",
            headers(("Journal-Kept-From" = f64, description = "When older scans of the open session were pruned \
                behind its checkpoints: the stamp (seconds) where the kept part, and so this recording, starts"))),
        (status = 401, body = Problem), (status = 403, body = Problem), (status = 404, body = Problem),
        (status = 410, body = Problem, description = "The raw scans were pruned by retention (tracks are kept)")))]
async fn session_scans(
    State(state): State<AppState>,
    principal: Principal,
    Path(session_id): Path<String>,
) -> ApiResult<Response> {
    let row = session_or_404(&state, &session_id).await?;
    principal.require_read(&row.room_id)?;
    let (up_to_seq, kept_from) = match kept_part(&state, &session_id).await? {
        Ok(kept) => kept,
        Err(gone) => return Ok(gone),
    };
    let start = kept_from.map(|stamp| (stamp, i64::MIN));
    let pages = stream::unfold(Some(start), move |after: Option<Option<(f64, i64)>>| {
        let state = state.clone();
        let session_id = session_id.clone();
        async move {
            let after = after?;
            match state
                .store
                .recorded_scans(&session_id, up_to_seq, after, PAGE_ROWS)
                .await
            {
                Ok(rows) if rows.is_empty() => None,
                Ok(rows) => {
                    let next = rows.last().map(|r| (r.stamp, r.seq));
                    let more = rows.len() as i64 == PAGE_ROWS;
                    match render_lines(rows) {
                        Ok(chunk) => Some((Ok(bytes::Bytes::from(chunk)), more.then_some(next))),
                        Err(e) => {
                            tracing::warn!(session = %session_id, error = %e, "a journal row is corrupt; the recording stops");
                            Some((Err(std::io::Error::other("corrupt journal row")), None))
                        }
                    }
                }
                Err(e) => {
                    tracing::warn!(session = %session_id, error = %e, "recording failed mid-stream");
                    Some((Err(std::io::Error::other("the recording failed")), None))
                }
            }
        }
    });
    let mut response = Body::from_stream(pages).into_response();
    response.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/x-ndjson"),
    );
    if let Some(stamp) = kept_from
        && let Ok(value) = HeaderValue::from_str(&stamp.to_string())
    {
        response.headers_mut().insert("journal-kept-from", value);
    }
    Ok(response)
}

/// Query of the MCAP export.
#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct McapQuery {
    /// `foxglove` (default): scans as `foxglove.LaserScan` in JSON; `ros2`: as
    /// `sensor_msgs/msg/LaserScan` in CDR.
    #[serde(default)]
    pub scans: ScanEncoding,
}

/// MCAP bytes gathered before they go out as one piece of the body.
const MCAP_PIECE_BYTES: usize = 256 * 1024;
/// Pieces of the body in flight to a slow client.
const MCAP_PIECES_IN_FLIGHT: usize = 4;

#[utoipa::path(get, path = "/api/v1/sessions/{session_id}/recording.mcap", tag = "sessions", security(("bearer" = [])),
    params(("session_id" = String, Path), McapQuery),
    responses(
        (status = 200, content_type = "application/x-mcap",
            description = "The session as an MCAP file for Foxglove, chunked (zstd) and indexed: `/scans/{sensor_id}` \
                (the journaled scans), `/tf` (room → sensor), `/people` (`foxglove.SceneUpdate` per frame, one entity \
                per track) and `/map` (the line map). Log times are scan time. Streamed.",
            headers(("Journal-Kept-From" = f64, description = "As for `GET .../scans`: where the kept part starts"))),
        (status = 401, body = Problem), (status = 403, body = Problem), (status = 404, body = Problem),
        (status = 410, body = Problem, description = "The raw scans were pruned by retention (tracks are kept)"),
        (status = 422, body = Problem, description = "A query parameter is invalid (its pointer names it)")))]
async fn session_mcap(
    State(state): State<AppState>,
    principal: Principal,
    Path(session_id): Path<String>,
    query: Result<Query<McapQuery>, QueryRejection>,
) -> ApiResult<Response> {
    let row = session_or_404(&state, &session_id).await?;
    principal.require_read(&row.room_id)?;
    let query = super::events::query_or_422(query, &["scans"])?;
    let (up_to_seq, kept_from) = match kept_part(&state, &session_id).await? {
        Ok(kept) => kept,
        Err(gone) => return Ok(gone),
    };
    let sensors = state.store.list_sensors(&row.room_id).await?;
    let mcap = SessionMcap::new(&session_id, sensors, query.scans)
        .map_err(|e| super::error::ApiError::Internal(format!("starting the MCAP file: {e}")))?;
    let (tx, rx) = tokio::sync::mpsc::channel(MCAP_PIECES_IN_FLIGHT);
    tokio::spawn(async move {
        let export = McapExport {
            state,
            session_id,
            up_to_seq,
            tx: tx.clone(),
        };
        if let Err(e) = export.run(mcap, kept_from).await {
            // A client that went away is no failure; anything else ends the body with an error.
            if !tx.is_closed() {
                tracing::warn!(error = %e, "the MCAP export failed mid-stream");
                let _ = tx
                    .send(Err(std::io::Error::other("the export failed")))
                    .await;
            }
        }
    });
    let body = stream::unfold(rx, |mut rx| async move {
        rx.recv().await.map(|piece| (piece, rx))
    });
    let mut response = Body::from_stream(body).into_response();
    response.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/x-mcap"),
    );
    if let Some(stamp) = kept_from
        && let Ok(value) = HeaderValue::from_str(&stamp.to_string())
    {
        response.headers_mut().insert("journal-kept-from", value);
    }
    Ok(response)
}

/// The producer of one MCAP body: scans and frames merged in scan-time order, a page at a time.
struct McapExport {
    state: AppState,
    session_id: String,
    up_to_seq: i64,
    tx: tokio::sync::mpsc::Sender<Result<bytes::Bytes, std::io::Error>>,
}

impl McapExport {
    async fn run(&self, mut mcap: SessionMcap, kept_from: Option<f64>) -> anyhow::Result<()> {
        let store = &self.state.store;
        let mut scans = std::collections::VecDeque::<RecordedScan>::new();
        let mut scan_after = kept_from.map(|stamp| (stamp, i64::MIN));
        let mut scans_done = false;
        let mut points = std::collections::VecDeque::<TrackPointRow>::new();
        let mut track_after: Option<TrackCursor> = None;
        let mut points_done = false;
        loop {
            if scans.is_empty() && !scans_done {
                let page = store
                    .recorded_scans(&self.session_id, self.up_to_seq, scan_after, PAGE_ROWS)
                    .await?;
                scans_done = (page.len() as i64) < PAGE_ROWS;
                scan_after = page.last().map(|r| (r.stamp, r.seq)).or(scan_after);
                scans.extend(page);
            }
            // A frame is whole once a later point (or the end) is in hand.
            while !points_done
                && points
                    .front()
                    .is_none_or(|first| points.back().is_some_and(|last| last.t == first.t))
            {
                let page = store
                    .track_points(
                        TrackScope::Session(&self.session_id),
                        &TrackQuery {
                            from: None,
                            to: None,
                            after: track_after.as_ref(),
                            limit: PAGE_ROWS,
                        },
                    )
                    .await?;
                points_done = (page.len() as i64) < PAGE_ROWS;
                if let Some(last) = page.last() {
                    track_after = Some(TrackCursor {
                        t: last.t,
                        session_id: last.session_id.clone(),
                        track_id: last.track_id,
                    });
                }
                points.extend(page);
            }
            let next_scan = scans.front().map(|s| s.stamp);
            let next_frame = points.front().map(|p| p.t);
            let frame_first = match (next_scan, next_frame) {
                (None, None) => break,
                (Some(scan), Some(frame)) => frame < scan,
                (None, Some(_)) => true,
                (Some(_), None) => false,
            };
            if frame_first {
                let t = next_frame.unwrap_or_default();
                let mut people = Vec::new();
                while let Some(p) = points.front().filter(|p| p.t == t) {
                    people.push((p.track_id, p.x, p.y));
                    points.pop_front();
                }
                mcap.write_people(t, &people)?;
            } else if let Some(scan) = scans.pop_front() {
                mcap.write_scan(&scan)?;
            }
            if mcap.pending_bytes() >= MCAP_PIECE_BYTES {
                self.send(mcap.take_bytes()).await?;
            }
        }
        if let Some(map) = store.load_map(&self.session_id).await? {
            mcap.write_map(&map)?;
        }
        self.send(mcap.finish()?).await
    }

    async fn send(&self, piece: Vec<u8>) -> anyhow::Result<()> {
        self.tx
            .send(Ok(bytes::Bytes::from(piece)))
            .await
            .map_err(|_| anyhow::anyhow!("the client went away"))
    }
}

/// Where a recording of the session ends (its newest journal seq) and, when older scans of the
/// open session were pruned behind its checkpoints, the stamp its kept part starts from; or the
/// 410 to answer when its raw scans are gone.
async fn kept_part(
    state: &AppState,
    session_id: &str,
) -> ApiResult<Result<(i64, Option<f64>), Response>> {
    let gone = |detail: String| {
        problem_response(
            StatusCode::GONE,
            "journal-pruned",
            "Raw scans pruned",
            detail,
            Vec::new(),
            None,
        )
    };
    if let Some(at) = state.store.journal_pruned_at(session_id).await? {
        return Ok(Err(gone(format!(
            "the raw scans of session `{session_id}` were pruned by retention at {at}; its tracks are kept"
        ))));
    }
    let up_to_seq = state.store.journal_last_seq(session_id).await?;
    let kept_from = state.store.journal_kept_from(session_id).await?;
    if let Some(stamp) = kept_from
        && state
            .store
            .recorded_scans(session_id, up_to_seq, Some((stamp, i64::MIN)), 1)
            .await?
            .is_empty()
    {
        return Ok(Err(gone(format!(
            "every raw scan of session `{session_id}` kept so far was pruned by retention; its tracks are kept"
        ))));
    }
    Ok(Ok((up_to_seq, kept_from)))
}

/// Journal rows as NDJSON lines of up to [`SCANS_PER_LINE`] scans.
fn render_lines(rows: Vec<RecordedScan>) -> Result<Vec<u8>, String> {
    let mut out = Vec::with_capacity(rows.len() * 4096);
    let mut rows = rows.into_iter().peekable();
    while rows.peek().is_some() {
        let scans = rows
            .by_ref()
            .take(SCANS_PER_LINE)
            .map(scan_out)
            .collect::<Vec<_>>();
        serde_json::to_writer(&mut out, &RecordedBatch { scans }).map_err(|e| e.to_string())?;
        out.push(b'\n');
    }
    Ok(out)
}

fn scan_out(row: RecordedScan) -> ScanRecord {
    ScanIn {
        sensor_id: row.sensor_id,
        stamp: row.stamp,
        ranges: row.ranges,
        intensities: row.intensities,
        pose: row.pose,
    }
    .into()
}
