//! Per-session summary: people count over time, distance walked and time in
//! the room per track, and the session's totals.
//!
//! The handler streams the session's stored points from the store in time order,
//! a page at a time, into [`lidarspace_core::summary`], which owns the analytics.
//! Once retention pruned a closed session's points (session::track_retention),
//! the per-track distance and point count stored before they went are served.

use axum::Json;
use axum::extract::{Path, State};
use lidarspace_core::summary::{PathLengths, count_over_time};
use lidarspace_model::SessionState;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::auth::Principal;
use super::error::{ApiResult, Problem};
use super::sessions::session_or_404;
pub use lidarspace_core::summary::CountChange;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(session_summary))
}

/// One person's track in numbers.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct TrackSummary {
    pub track_id: u64,
    /// Scan time of the first point, seconds.
    pub first_seen: f64,
    /// Scan time of the newest point, seconds.
    pub last_seen: f64,
    /// `last_seen - first_seen`, seconds.
    pub time_in_room_s: f64,
    /// Sum of the lengths between consecutive stored points, metres.
    pub distance_m: f64,
    /// Stored points.
    pub points: u64,
}

/// A session in numbers.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct SessionSummary {
    pub session_id: String,
    /// `open` (the numbers so far) or `closed`.
    pub state: SessionState,
    /// Scan time of the first track point (null without any).
    pub first_seen: Option<f64>,
    /// Scan time of the last track point.
    pub last_seen: Option<f64>,
    /// People tracked.
    pub tracks_total: u64,
    /// Most people in the room at once.
    pub peak_count: u32,
    /// Sum of every track's distance, metres.
    pub distance_m: f64,
    /// Sum of every track's time in the room, seconds.
    pub person_seconds: f64,
    /// The number of people over time, at each change, oldest first.
    pub people_count: Vec<CountChange>,
    /// Per track, by track id.
    pub tracks: Vec<TrackSummary>,
}

#[utoipa::path(get, path = "/api/v1/sessions/{session_id}/summary", tag = "results", security(("bearer" = [])),
    params(("session_id" = String, Path)),
    responses((status = 200, body = SessionSummary),
        (status = 401, body = Problem), (status = 403, body = Problem), (status = 404, body = Problem)))]
async fn session_summary(
    State(state): State<AppState>,
    principal: Principal,
    Path(session_id): Path<String>,
) -> ApiResult<Json<SessionSummary>> {
    let row = session_or_404(&state, &session_id).await?;
    principal.require_read(&row.room_id)?;
    // Once retention pruned the points, each track's walk was stored before they went.
    // The tracks are read after the walk: should retention store them meanwhile,
    // the stored figures win over a walk of what was left.
    let pruned = state
        .store
        .track_points_pruned_at(&session_id)
        .await?
        .is_some();
    let walked = if pruned {
        PathLengths::default()
    } else {
        state.store.session_path_lengths(&session_id).await?
    };
    let rows = state.store.session_track_summaries(&session_id).await?;
    let people_count = count_over_time(rows.iter().map(|r| (r.first_seen, r.last_seen)));
    let tracks: Vec<TrackSummary> = rows
        .iter()
        .map(|r| {
            let (distance_m, points) = r.walked.unwrap_or_else(|| {
                walked
                    .track(r.track_id)
                    .map_or((0.0, 0), |w| (w.distance_m, w.points))
            });
            TrackSummary {
                track_id: r.track_id as u64,
                first_seen: r.first_seen,
                last_seen: r.last_seen,
                time_in_room_s: r.last_seen - r.first_seen,
                distance_m,
                points,
            }
        })
        .collect();
    // A track's first and last sighting are those of its points, so the tracks'
    // span is the points' span (and stays once the points are pruned).
    let span = rows
        .iter()
        .map(|r| (r.first_seen, r.last_seen))
        .reduce(|a, b| (a.0.min(b.0), a.1.max(b.1)));
    Ok(Json(SessionSummary {
        session_id,
        state: row.state,
        first_seen: span.map(|s| s.0),
        last_seen: span.map(|s| s.1),
        tracks_total: tracks.len() as u64,
        peak_count: people_count.iter().map(|c| c.count).max().unwrap_or(0),
        distance_m: tracks.iter().map(|t| t.distance_m).sum(),
        person_seconds: tracks.iter().map(|t| t.time_in_room_s).sum(),
        people_count,
        tracks,
    }))
}
