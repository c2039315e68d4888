//! Scan ingest: validate, journal durably, answer 202.

use std::sync::Arc;

use axum::Json;
use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, StatusCode};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::auth::Principal;
use super::body;
use super::error::{ApiError, ApiResult, FieldError, Problem};
use super::rooms::{room_or_404, room_settings};
use super::sessions::{new_session_id, session_or_404};
use crate::session::{IngestError, SessionHandle};
use crate::store::{JournalScan, encode_f32s};
use crate::wire::{self, BINARY_CONTENT_TYPE, BinaryScanBatch};

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(post_session_scans))
        .routes(routes!(post_room_scans))
}

pub use crate::wire::{ScanBatch, ScanIn};

/// What happened to a batch.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct IngestResult {
    pub session_id: String,
    /// Scans journaled (durable).
    pub accepted: usize,
    /// Scans ignored as repeats of a journaled (sensor_id, stamp).
    pub duplicates: usize,
    /// Scans older than one already processed for their sensor; not processed.
    pub late: usize,
}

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
    raw: Result<Bytes, BytesRejection>,
) -> ApiResult<(StatusCode, Json<IngestResult>)> {
    // The hot path needs no database read: an open session's handle knows its room.
    let active = state.sessions.handle(&session_id);
    let room_id = match &active {
        Some(handle) => handle.room_id.clone(),
        None => session_or_404(&state, &session_id).await?.room_id,
    };
    principal.require_ingest(&room_id)?;
    let raw = body::bytes(raw, state.config.max_body_bytes)?;
    let batch = decode_batch(&headers, &raw)?;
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
    raw: Result<Bytes, BytesRejection>,
) -> ApiResult<(StatusCode, Json<IngestResult>)> {
    principal.require_ingest(&room_id)?;
    let open = state.sessions.open_handle_of(&room_id);
    if open.is_none() {
        room_or_404(&state, &room_id).await?;
    }
    let raw = body::bytes(raw, state.config.max_body_bytes)?;
    let batch = decode_batch(&headers, &raw)?;
    let handle = match open {
        Some(handle) => handle,
        None => {
            let settings = serde_json::to_string(&room_settings(&state, &room_id).await?)
                .map_err(|e| ApiError::Internal(e.to_string()))?;
            state
                .sessions
                .open_or_create(&room_id, new_session_id, &settings)
                .await?
        }
    };
    ingest(&state, handle, batch).await
}

/// Decodes the body by its content type: JSON or the binary layout; anything else is 415.
fn decode_batch(headers: &HeaderMap, raw: &[u8]) -> ApiResult<ScanBatch> {
    if body::content_type(headers).as_deref() == Some(BINARY_CONTENT_TYPE) {
        Ok(wire::decode_binary(raw)?)
    } else if body::is_json(headers) {
        Ok(wire::decode_json(raw)?)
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
    let scans = validate(&handle, batch, state.config.max_scans_per_batch)?;
    let session_id = handle.id.clone();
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
        Err(IngestError::Unavailable(cause)) => Err(ApiError::Unavailable(cause, 5)),
        Err(IngestError::Failed(cause)) => Err(ApiError::Internal(cause)),
    }
}

/// Checks every scan against the session's sensors; all problems are reported at once
/// and nothing of a batch with a problem is journaled.
fn validate(
    handle: &SessionHandle,
    batch: ScanBatch,
    max_scans: usize,
) -> ApiResult<Vec<JournalScan>> {
    if batch.scans.is_empty() {
        return Err(ApiError::invalid("/scans", "must hold at least one scan"));
    }
    if batch.scans.len() > max_scans {
        return Err(ApiError::invalid(
            "/scans",
            format!("at most {max_scans} scans per batch"),
        ));
    }
    let mut errors = Vec::new();
    let mut out = Vec::with_capacity(batch.scans.len());
    for (i, scan) in batch.scans.into_iter().enumerate() {
        let at = |field: &str| format!("/scans/{i}/{field}");
        let before = errors.len();
        let Some(slot) = handle.sensors.get(&scan.sensor_id) else {
            errors.push(FieldError {
                pointer: at("sensor_id"),
                detail: format!(
                    "sensor `{}` is not registered in the room (as of the session's opening)",
                    scan.sensor_id
                ),
            });
            continue;
        };
        if !(scan.stamp.is_finite() && scan.stamp >= 0.0) {
            errors.push(FieldError {
                pointer: at("stamp"),
                detail: "must be a finite, non-negative number of seconds".into(),
            });
        }
        if scan.ranges.len() != slot.beam_count {
            errors.push(FieldError {
                pointer: at("ranges"),
                detail: format!(
                    "has {} values; sensor `{}` has {} beams",
                    scan.ranges.len(),
                    scan.sensor_id,
                    slot.beam_count
                ),
            });
        }
        // Non-finite ranges are REP 117 "no return" (the JSON decoder already refused
        // non-finite numbers, which JSON cannot carry).
        if let Some(intensities) = &scan.intensities {
            if intensities.len() != slot.beam_count {
                errors.push(FieldError {
                    pointer: at("intensities"),
                    detail: format!(
                        "has {} values; the sensor has {} beams",
                        intensities.len(),
                        slot.beam_count
                    ),
                });
            } else if let Some(j) = intensities.iter().position(|v| v.is_infinite()) {
                errors.push(FieldError {
                    pointer: format!("/scans/{i}/intensities/{j}"),
                    detail: "must be a finite number or NaN (no value)".into(),
                });
            }
        }
        if let Some(pose) = &scan.pose {
            for (name, v) in [("x", pose.x), ("y", pose.y), ("theta", pose.theta)] {
                if !(v.is_finite() && v.abs() <= 1.0e5) {
                    errors.push(FieldError {
                        pointer: format!("/scans/{i}/pose/{name}"),
                        detail: "must be a finite number".into(),
                    });
                }
            }
        }
        if errors.len() == before {
            out.push(JournalScan {
                sensor_id: scan.sensor_id,
                stamp: scan.stamp,
                ranges: encode_f32s(scan.ranges.iter().copied()),
                intensities: scan.intensities.map(|v| encode_f32s(v.iter().copied())),
                pose: scan.pose.map(|p| (p.x, p.y, p.theta)),
            });
        }
    }
    if errors.is_empty() {
        Ok(out)
    } else {
        Err(ApiError::Invalid(
            format!(
                "{} problem(s) in the batch; nothing was journaled",
                errors.len()
            ),
            errors,
        ))
    }
}
