//! Scan ingest: validate, journal durably, answer 202.

use std::sync::Arc;

use axum::Json;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, StatusCode};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::auth::Principal;
use super::body;
use super::decode;
use super::error::{ApiError, ApiResult, Problem};
use super::rooms::room_or_404;
use super::sessions::session_or_404;
use crate::session::{IngestError, SessionHandle};
use crate::wire::{self, BINARY_CONTENT_TYPE, BinaryScanBatch};

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(post_session_scans))
        .routes(routes!(post_room_scans))
}

pub use crate::wire::{IngestResult, ScanBatch, ScanIn};

#[utoipa::path(post, path = "/api/v1/sessions/{session_id}/scans", tag = "scans", security(("bearer" = [])),
    params(("session_id" = String, Path)), request_body(description = "A JSON batch, or the same batch in the binary layout of `BinaryScanBatch`",
        content((ScanBatch = "application/json"), (BinaryScanBatch = "application/vnd.lidarspace.scans.v1"))),
    responses((status = 202, body = IngestResult, description = "Journaled durably"),
        (status = 400, body = Problem), (status = 401, body = Problem), (status = 403, body = Problem),
        (status = 404, body = Problem), (status = 409, body = Problem, description = "The session is closed"),
        (status = 413, body = Problem), (status = 415, body = Problem), (status = 422, body = Problem),
        (status = 503, body = Problem, description = "Overloaded or the disk is full; retry after `Retry-After`")))]
async fn post_session_scans(
    State(state): State<AppState>,
    principal: Principal,
    Path(session_id): Path<String>,
    headers: HeaderMap,
    raw: body::UnreadBody,
) -> ApiResult<(StatusCode, Json<IngestResult>)> {
    // The hot path needs no database read: an open session's handle knows its room.
    let active = state.sessions.handle(&session_id);
    let (room_id, unfollowed) = match &active {
        Some(handle) => (handle.room_id().to_string(), None),
        None => {
            let row = session_or_404(&state, &session_id).await?;
            (row.room_id.clone(), Some(row))
        }
    };
    principal.require_ingest(&room_id)?;
    let active = match unfollowed {
        // On a shared database its worker may run on another server.
        Some(row) => state.sessions.handle_or_follow(&row).await?,
        None => active,
    };
    refuse_on_low_disk(&state)?;
    let raw = raw.read(state.config.max_body_bytes).await?;
    let batch = decode_batch(&state, &headers, &raw)?;
    let handle = active
        .filter(|h| h.is_open())
        .ok_or_else(|| ApiError::Conflict(format!("session `{session_id}` is closed")))?;
    ingest(&state, handle, batch).await
}

#[utoipa::path(post, path = "/api/v1/rooms/{room_id}/scans", tag = "scans", security(("bearer" = [])),
    params(("room_id" = String, Path)), request_body(description = "A JSON batch, or the same batch in the binary layout of `BinaryScanBatch`",
        content((ScanBatch = "application/json"), (BinaryScanBatch = "application/vnd.lidarspace.scans.v1"))),
    responses((status = 202, body = IngestResult, description = "Journaled durably into the room's open session (opened if none)"),
        (status = 400, body = Problem), (status = 401, body = Problem), (status = 403, body = Problem),
        (status = 404, body = Problem), (status = 413, body = Problem), (status = 415, body = Problem),
        (status = 422, body = Problem), (status = 503, body = Problem)))]
async fn post_room_scans(
    State(state): State<AppState>,
    principal: Principal,
    Path(room_id): Path<String>,
    headers: HeaderMap,
    raw: body::UnreadBody,
) -> ApiResult<(StatusCode, Json<IngestResult>)> {
    principal.require_ingest(&room_id)?;
    refuse_on_low_disk(&state)?;
    let open = state.sessions.open_handle_of(&room_id);
    if open.is_none() {
        room_or_404(&state, &room_id).await?;
    }

    let raw = raw.read(state.config.max_body_bytes).await?;
    let batch = decode_batch(&state, &headers, &raw)?;
    let handle = match open {
        Some(handle) => handle,
        None => state
            .sessions
            .open_or_create(&room_id)
            .await?
            .ok_or_else(|| ApiError::NotFound(format!("no room `{room_id}`")))?,
    };
    ingest(&state, handle, batch).await
}

/// How long a client refused for want of disk space should wait: the guard looks
/// every second, but space seldom returns that fast.
const LOW_DISK_RETRY_AFTER_S: u64 = 10;

/// 503 while free disk space is under `--min-free-disk` (see [`crate::disk`]):
/// refused before anything is read or stored, so nothing accepted is at risk.
fn refuse_on_low_disk(state: &AppState) -> ApiResult<()> {
    if state.disk.is_low() {
        state.metrics.low_disk_refused.inc();
        return Err(ApiError::LowDisk(
            format!(
                "free disk space is under the server's floor of {} bytes (--min-free-disk); \
                 scans are taken again once space returns",
                state.config.min_free_disk_bytes
            ),
            LOW_DISK_RETRY_AFTER_S,
        ));
    }
    Ok(())
}

/// Decodes the body by its content type: JSON or the binary layout; anything else is 415.
/// The server's limits stop the decode at the first scan or beam too many.
fn decode_batch(state: &AppState, headers: &HeaderMap, raw: &[u8]) -> ApiResult<ScanBatch> {
    let limits = wire::DecodeLimits {
        max_scans: state.config.max_scans_per_batch,
        max_beams: state.config.max_beams,
    };
    if body::content_type(headers).as_deref() == Some(BINARY_CONTENT_TYPE) {
        Ok(wire::decode_binary_within(raw, limits)?)
    } else if body::is_json(headers) {
        Ok(wire::decode_json_within(raw, limits)?)
    } else {
        Err(ApiError::UnsupportedMediaType(format!(
            "expected `Content-Type: application/json` or `{BINARY_CONTENT_TYPE}`"
        )))
    }
}

async fn ingest(
    state: &AppState,
    handle: Arc<SessionHandle>,
    batch: ScanBatch,
) -> ApiResult<(StatusCode, Json<IngestResult>)> {
    if let Some((width_m, depth_m)) = handle.room_extent() {
        let extent = decode::PoseExtent {
            width_m,
            depth_m,
            margin_m: state.config.pose_margin_m,
        };
        decode::check_pose_extent(&batch, extent)?;
    }
    let beam_count = |id: &str| handle.sensor(id).map(|slot| slot.beam_count);
    let scans = decode::validate(batch, beam_count, state.config.max_scans_per_batch)?;
    let session_id = handle.id().to_string();
    match state.sessions.ingest(handle, scans).await {
        Ok(counts) => Ok((
            StatusCode::ACCEPTED,
            Json(IngestResult {
                session_id,
                accepted: counts.accepted,
                duplicates: counts.duplicates,
                late: counts.late,
            }),
        )),
        Err(IngestError::Closed) => Err(ApiError::Conflict(format!(
            "session `{session_id}` is closed"
        ))),
        Err(IngestError::Overloaded) => Err(ApiError::Unavailable(
            "the journal writer queue is full".into(),
            1,
        )),
        Err(e @ IngestError::RoomOverloaded { .. }) => {
            Err(ApiError::Shed(format!("{e}; retry later"), 1))
        }
        Err(IngestError::Unavailable(cause)) => Err(ApiError::Unavailable(cause, 5)),
        Err(IngestError::Failed(cause)) => Err(ApiError::Internal(cause)),
        // Only a worker's results are fenced; an ingest never is.
        Err(e @ IngestError::Fenced) => Err(ApiError::Internal(e.to_string())),
    }
}
