//! Per-session summary: people count over time, distance walked and time in
//! the room per track, and the session's totals.
//!
//! Distances come from streaming the session's stored points in time order a
//! page at a time, keeping only each track's last position, so the memory is
//! per track, not per point. The count over time comes from the tracks'
//! first and last sightings (a person counts from `first_seen` to `last_seen`).

use std::collections::HashMap;

use axum::Json;
use axum::extract::{Path, State};
use lidarspace_model::SessionState;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::auth::Principal;
use super::error::{ApiResult, Problem};
use super::sessions::session_or_404;
use crate::store::{TrackCursor, TrackQuery, TrackRow, TrackScope};

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(session_summary))
}

/// Points read per store query.
const PAGE_POINTS: i64 = 5_000;

/// A change of the number of people in the room.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CountChange {
    /// Scan time, seconds.
    pub t: f64,
    /// People in the room from `t` until the next change.
    pub count: u32,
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
    // Walk every point once, in time order; per track only the last position is kept.
    let mut walked: HashMap<i64, Walked> = HashMap::new();
    let mut after: Option<TrackCursor> = None;
    let mut span: Option<(f64, f64)> = None;
    loop {
        let query = TrackQuery {
            from: None,
            to: None,
            after: after.as_ref(),
            limit: PAGE_POINTS,
        };
        let points = state
            .store
            .track_points(TrackScope::Session(&session_id), &query)
            .await?;
        for p in &points {
            span = Some(span.map_or((p.t, p.t), |(a, b)| (a.min(p.t), b.max(p.t))));
            let w = walked.entry(p.track_id).or_insert(Walked {
                last: (p.x, p.y),
                distance_m: 0.0,
                points: 0,
            });
            w.distance_m += (p.x - w.last.0).hypot(p.y - w.last.1);
            w.last = (p.x, p.y);
            w.points += 1;
        }
        if (points.len() as i64) < PAGE_POINTS {
            break;
        }
        after = points.last().map(|p| TrackCursor {
            t: p.t,
            session_id: p.session_id.clone(),
            track_id: p.track_id,
        });
    }
    let rows = state.store.session_track_summaries(&session_id).await?;
    let people_count = count_over_time(&rows);
    let tracks: Vec<TrackSummary> = rows
        .iter()
        .map(|r| {
            let w = walked.get(&r.track_id);
            TrackSummary {
                track_id: r.track_id as u64,
                first_seen: r.first_seen,
                last_seen: r.last_seen,
                time_in_room_s: r.last_seen - r.first_seen,
                distance_m: w.map_or(0.0, |w| w.distance_m),
                points: w.map_or(0, |w| w.points),
            }
        })
        .collect();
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

struct Walked {
    last: (f64, f64),
    distance_m: f64,
    points: u64,
}

/// The count at each instant it changes: a track counts from its first to its
/// last sighting; one leaving and one arriving at the same instant is no change.
pub fn count_over_time(tracks: &[TrackRow]) -> Vec<CountChange> {
    let mut events: Vec<(f64, i32)> = tracks
        .iter()
        .flat_map(|t| [(t.first_seen, 1), (t.last_seen, -1)])
        .collect();
    events.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut out: Vec<CountChange> = Vec::new();
    let mut count = 0i64;
    let mut i = 0;
    while i < events.len() {
        let t = events[i].0;
        while i < events.len() && events[i].0 == t {
            count += events[i].1 as i64;
            i += 1;
        }
        let count = count.max(0) as u32;
        if out.last().map_or(count > 0, |c| c.count != count) {
            out.push(CountChange { t, count });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn track(track_id: i64, first_seen: f64, last_seen: f64) -> TrackRow {
        TrackRow {
            track_id,
            first_seen,
            last_seen,
        }
    }

    #[test]
    fn count_steps_at_arrivals_and_departures() {
        let series =
            count_over_time(&[track(1, 0.0, 10.0), track(2, 2.0, 5.0), track(3, 5.0, 8.0)]);
        let got: Vec<(f64, u32)> = series.iter().map(|c| (c.t, c.count)).collect();
        // At 5.0 one leaves and one arrives: no change.
        assert_eq!(got, vec![(0.0, 1), (2.0, 2), (8.0, 1), (10.0, 0)]);
        assert!(count_over_time(&[]).is_empty());
    }
}
