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
use axum::extract::{Path, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use futures_util::stream;
use lidarspace_model::Pose;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::auth::Principal;
use super::error::{ApiResult, Problem, problem_response};
use super::sessions::session_or_404;
use crate::store::RecordedScan;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(session_scans))
}

/// Journal rows read per store query.
const PAGE_ROWS: i64 = 400;
/// Scans per NDJSON line.
const SCANS_PER_LINE: usize = 40;

/// One line of a recording: a scan batch as `POST .../scans` takes it.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct RecordedBatch {
    pub scans: Vec<RecordedScanOut>,
}

/// One journaled scan.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct RecordedScanOut {
    pub sensor_id: String,
    /// Time of beam 0, seconds since the Unix epoch.
    pub stamp: f64,
    /// Metres, one per beam; `null` = no return.
    pub ranges: Vec<Option<f32>>,
    /// When the gateway sent them.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub intensities: Option<Vec<Option<f32>>>,
    /// When the scan carried its own sensor pose.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pose: Option<Pose>,
}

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
    if let Some(at) = state.store.journal_pruned_at(&session_id).await? {
        return Ok(problem_response(
            StatusCode::GONE,
            "journal-pruned",
            "Raw scans pruned",
            format!(
                "the raw scans of session `{session_id}` were pruned by retention at {at}; its tracks are kept"
            ),
            Vec::new(),
            None,
        ));
    }
    let up_to_seq = state.store.journal_last_seq(&session_id).await?;
    // Pruned behind the checkpoints: the recording starts where the kept part does.
    let kept_from = state.store.journal_kept_from(&session_id).await?;
    let start = kept_from.map(|stamp| (stamp, i64::MIN));
    if kept_from.is_some()
        && state
            .store
            .recorded_scans(&session_id, up_to_seq, start, 1)
            .await?
            .is_empty()
    {
        return Ok(problem_response(
            StatusCode::GONE,
            "journal-pruned",
            "Raw scans pruned",
            format!(
                "every raw scan of session `{session_id}` kept so far was pruned by retention; its tracks are kept"
            ),
            Vec::new(),
            None,
        ));
    }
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

fn scan_out(row: RecordedScan) -> RecordedScanOut {
    // JSON has no NaN: a beam without a value is `null`.
    let beams = |v: Vec<f32>| -> Vec<Option<f32>> {
        v.into_iter().map(|r| r.is_finite().then_some(r)).collect()
    };
    RecordedScanOut {
        ranges: beams(row.ranges),
        intensities: row.intensities.map(beams),
        pose: row.pose,
        sensor_id: row.sensor_id,
        stamp: row.stamp,
    }
}
