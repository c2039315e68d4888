//! Results: the newest people, and tracks of a session or of a whole room.

use std::collections::HashMap;

use axum::Json;
use axum::body::Body;
use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use futures_util::stream;
use lidarspace_core::pipeline::Frame;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::auth::Principal;
use super::error::{ApiError, ApiResult, Problem, problem_response};
use super::rooms::room_or_404;
use super::sessions::session_or_404;
use crate::store::{TrackCursor, TrackPointRow, TrackQuery, TrackScope};

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(get_people))
        .routes(routes!(session_tracks))
        .routes(routes!(room_tracks))
}

/// A tracked person, room frame.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct PersonOut {
    pub track_id: u64,
    /// Metres.
    pub x: f64,
    pub y: f64,
    /// Metres per second.
    pub vx: f64,
    pub vy: f64,
}

/// The newest fused frame.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct People {
    /// Scan time of the frame (null before the first frame).
    pub stamp: Option<f64>,
    pub people: Vec<PersonOut>,
}

impl From<Frame> for People {
    fn from(f: Frame) -> Self {
        People {
            stamp: Some(f.stamp),
            people: f
                .people
                .into_iter()
                .map(|p| PersonOut {
                    track_id: p.track_id,
                    x: p.x,
                    y: p.y,
                    vx: p.vx,
                    vy: p.vy,
                })
                .collect(),
        }
    }
}

#[utoipa::path(get, path = "/api/v1/sessions/{session_id}/people", tag = "results", security(("bearer" = [])),
    params(("session_id" = String, Path)),
    responses((status = 200, body = People), (status = 401, body = Problem), (status = 403, body = Problem), (status = 404, body = Problem)))]
async fn get_people(
    State(state): State<AppState>,
    principal: Principal,
    Path(session_id): Path<String>,
) -> ApiResult<Json<People>> {
    let row = session_or_404(&state, &session_id).await?;
    principal.require_read(&row.room_id)?;
    // An open session served here has its newest frame in memory, maybe not stored yet.
    let live = state
        .sessions
        .handle(&session_id)
        .and_then(|h| h.newest_frame());
    if let Some(frame) = live {
        return Ok(Json(frame.into()));
    }
    let people = match row.last_frame {
        Some(json) => serde_json::from_str::<Frame>(&json)
            .map_err(|e| ApiError::Internal(format!("stored frame: {e}")))?
            .into(),
        None => People {
            stamp: None,
            people: Vec::new(),
        },
    };
    Ok(Json(people))
}

/// Which track points, and how many per page.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct TrackParams {
    /// Earliest point time, seconds (scan time).
    pub from: Option<f64>,
    /// Latest point time, seconds (scan time).
    pub to: Option<f64>,
    /// Points per page, 1 to 100000 (default 10000). Ignored by the CSV and NDJSON exports, which stream every point.
    pub limit: Option<i64>,
    /// `next_cursor` of the previous page.
    pub cursor: Option<String>,
}

/// One point of a track.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct TrackPoint {
    /// Scan time, seconds.
    pub t: f64,
    pub x: f64,
    pub y: f64,
}

/// A person's track (or the part of it on this page).
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct Track {
    pub track_id: u64,
    pub session_id: String,
    /// Scan time of the track's first point.
    pub first_seen: f64,
    /// Scan time of the track's newest point.
    pub last_seen: f64,
    /// This page's points of the track, oldest first.
    pub points: Vec<TrackPoint>,
}

/// A page of track points, grouped by track.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct TrackPage {
    pub tracks: Vec<Track>,
    /// Follow until null. Points are ordered by time, so the cursor stays correct while new points arrive.
    pub next_cursor: Option<String>,
}

#[utoipa::path(get, path = "/api/v1/sessions/{session_id}/tracks", tag = "results", security(("bearer" = [])),
    params(("session_id" = String, Path), TrackParams),
    responses((status = 200, description = "A page of track points; with `Accept: text/csv`: rows `track_id,t,x,y`; \
            with `Accept: application/x-ndjson`: one point per line",
            content((TrackPage = "application/json"), (String = "text/csv"), (String = "application/x-ndjson"))),
        (status = 401, body = Problem), (status = 403, body = Problem), (status = 404, body = Problem),
        (status = 410, body = Problem, description = "The track points were pruned by `--track-retention` (the summary is kept)"),
        (status = 422, body = Problem)))]
async fn session_tracks(
    State(state): State<AppState>,
    principal: Principal,
    Path(session_id): Path<String>,
    params: Result<Query<TrackParams>, QueryRejection>,
    headers: HeaderMap,
) -> ApiResult<Response> {
    let row = session_or_404(&state, &session_id).await?;
    principal.require_read(&row.room_id)?;
    let params = track_params(params)?;
    if let Some(at) = state.store.track_points_pruned_at(&session_id).await? {
        return Ok(problem_response(
            StatusCode::GONE,
            "track-points-pruned",
            "Track points pruned",
            format!(
                "the track points of session `{session_id}` were pruned by retention at {at}; \
                 its summary (GET .../summary) is kept"
            ),
            Vec::new(),
            None,
        ));
    }
    tracks(state, TrackOwner::Session(session_id), params, &headers).await
}

#[utoipa::path(get, path = "/api/v1/rooms/{room_id}/tracks", tag = "results", security(("bearer" = [])),
    params(("room_id" = String, Path), TrackParams),
    responses((status = 200, description = "A page of track points; with `Accept: text/csv`: rows `track_id,t,x,y,session_id`; \
            with `Accept: application/x-ndjson`: one point per line",
            content((TrackPage = "application/json"), (String = "text/csv"), (String = "application/x-ndjson"))),
        (status = 401, body = Problem), (status = 403, body = Problem), (status = 404, body = Problem), (status = 422, body = Problem)))]
async fn room_tracks(
    State(state): State<AppState>,
    principal: Principal,
    Path(room_id): Path<String>,
    params: Result<Query<TrackParams>, QueryRejection>,
    headers: HeaderMap,
) -> ApiResult<Response> {
    principal.require_read(&room_id)?;
    room_or_404(&state, &room_id).await?;
    let params = track_params(params)?;
    tracks(state, TrackOwner::Room(room_id), params, &headers).await
}

/// A query string that does not parse is a 422 problem naming the parameter when the
/// parser does (found by schemathesis: it was a plain-text 400).
fn track_params(query: Result<Query<TrackParams>, QueryRejection>) -> ApiResult<TrackParams> {
    query.map(|Query(params)| params).map_err(|e| {
        let text = e.body_text();
        let field = ["from", "to", "limit", "cursor"]
            .into_iter()
            .find(|f| text.contains(&format!("`{f}`")));
        ApiError::invalid(field.map_or(String::new(), |f| format!("/{f}")), text)
    })
}

#[derive(Clone)]
enum TrackOwner {
    Session(String),
    Room(String),
}

impl TrackOwner {
    fn scope(&self) -> TrackScope<'_> {
        match self {
            TrackOwner::Session(id) => TrackScope::Session(id),
            TrackOwner::Room(id) => TrackScope::Room(id),
        }
    }
}

#[derive(Clone, Copy, PartialEq)]
pub(super) enum Export {
    Csv,
    Ndjson,
}

pub(super) fn export_format(headers: &HeaderMap) -> Option<Export> {
    let accept = headers
        .get(header::ACCEPT)?
        .to_str()
        .ok()?
        .to_ascii_lowercase();
    if accept.contains("text/csv") {
        Some(Export::Csv)
    } else if accept.contains("application/x-ndjson") {
        Some(Export::Ndjson)
    } else {
        None
    }
}

fn encode_cursor(c: &TrackCursor) -> String {
    format!("{:016x}.{}.{}", c.t.to_bits(), c.track_id, c.session_id)
}

fn decode_cursor(s: &str) -> Option<TrackCursor> {
    let mut parts = s.splitn(3, '.');
    let t = f64::from_bits(u64::from_str_radix(parts.next()?, 16).ok()?);
    let track_id = parts.next()?.parse().ok()?;
    let session_id = parts.next()?.to_string();
    t.is_finite().then_some(TrackCursor {
        t,
        session_id,
        track_id,
    })
}

async fn tracks(
    state: AppState,
    owner: TrackOwner,
    params: TrackParams,
    headers: &HeaderMap,
) -> ApiResult<Response> {
    for (name, v) in [("from", params.from), ("to", params.to)] {
        if v.is_some_and(|v| !v.is_finite()) {
            return Err(ApiError::invalid(
                format!("/{name}"),
                "must be a finite number of seconds",
            ));
        }
    }
    let limit = params.limit.unwrap_or(10_000);
    if !(1..=100_000).contains(&limit) {
        return Err(ApiError::invalid("/limit", "must be 1 to 100000"));
    }
    let after = match &params.cursor {
        Some(c) => Some(
            decode_cursor(c)
                .ok_or_else(|| ApiError::invalid("/cursor", "is not a cursor this server made"))?,
        ),
        None => None,
    };
    if let Some(format) = export_format(headers) {
        return Ok(export(state, owner, params.from, params.to, after, format));
    }
    let query = TrackQuery {
        from: params.from,
        to: params.to,
        after: after.as_ref(),
        limit: limit + 1,
    };
    let mut points = state.store.track_points(owner.scope(), &query).await?;
    let next_cursor = if points.len() as i64 > limit {
        points.truncate(limit as usize);
        points.last().map(|p| {
            encode_cursor(&TrackCursor {
                t: p.t,
                session_id: p.session_id.clone(),
                track_id: p.track_id,
            })
        })
    } else {
        None
    };
    // Group by track, in order of first appearance on the page.
    let mut summaries: HashMap<String, HashMap<i64, (f64, f64)>> = HashMap::new();
    let mut order: Vec<(String, i64)> = Vec::new();
    let mut grouped: HashMap<(String, i64), Vec<TrackPoint>> = HashMap::new();
    for p in points {
        let key = (p.session_id.clone(), p.track_id);
        grouped
            .entry(key.clone())
            .or_insert_with(|| {
                order.push(key.clone());
                Vec::new()
            })
            .push(TrackPoint {
                t: p.t,
                x: p.x,
                y: p.y,
            });
    }
    for (session_id, _) in &order {
        if !summaries.contains_key(session_id) {
            let rows = state.store.session_track_summaries(session_id).await?;
            summaries.insert(
                session_id.clone(),
                rows.into_iter()
                    .map(|r| (r.track_id, (r.first_seen, r.last_seen)))
                    .collect(),
            );
        }
    }
    let tracks = order
        .into_iter()
        .map(|(session_id, track_id)| {
            let points = grouped
                .remove(&(session_id.clone(), track_id))
                .unwrap_or_default();
            let fallback = (
                points.first().map_or(0.0, |p| p.t),
                points.last().map_or(0.0, |p| p.t),
            );
            let (first_seen, last_seen) = summaries
                .get(&session_id)
                .and_then(|m| m.get(&track_id))
                .copied()
                .unwrap_or(fallback);
            Track {
                track_id: track_id as u64,
                session_id,
                first_seen,
                last_seen,
                points,
            }
        })
        .collect();
    Ok(Json(TrackPage {
        tracks,
        next_cursor,
    })
    .into_response())
}

/// Streams every matching point page by page, so an export of hours is never held in memory.
fn export(
    state: AppState,
    owner: TrackOwner,
    from: Option<f64>,
    to: Option<f64>,
    after: Option<TrackCursor>,
    format: Export,
) -> Response {
    const PAGE: i64 = 5_000;
    let with_session = matches!(owner, TrackOwner::Room(_));
    let header_line = match (format, with_session) {
        (Export::Csv, false) => Some("track_id,t,x,y\n".to_string()),
        (Export::Csv, true) => Some("track_id,t,x,y,session_id\n".to_string()),
        (Export::Ndjson, _) => None,
    };
    let head = stream::iter(header_line.map(|h| Ok::<_, std::io::Error>(bytes::Bytes::from(h))));
    let pages = stream::unfold(Some(after), move |cursor| {
        let state = state.clone();
        let owner = owner.clone();
        async move {
            let after = cursor?;
            let query = TrackQuery {
                from,
                to,
                after: after.as_ref(),
                limit: PAGE,
            };
            match state.store.track_points(owner.scope(), &query).await {
                Ok(points) if points.is_empty() => None,
                Ok(points) => {
                    let next = points.last().map(|p| TrackCursor {
                        t: p.t,
                        session_id: p.session_id.clone(),
                        track_id: p.track_id,
                    });
                    let more = points.len() as i64 == PAGE;
                    let chunk = render_rows(&points, format, with_session);
                    Some((
                        Ok(bytes::Bytes::from(chunk)),
                        if more { Some(next) } else { None },
                    ))
                }
                Err(e) => {
                    tracing::warn!(error = %e, "track export failed mid-stream");
                    Some((Err(std::io::Error::other("the export failed")), None))
                }
            }
        }
    });
    use futures_util::StreamExt;
    export_response(Body::from_stream(head.chain(pages)), format)
}

/// A streamed export with its format's content type.
pub(super) fn export_response(body: Body, format: Export) -> Response {
    let mut response = body.into_response();
    let content_type = match format {
        Export::Csv => "text/csv; charset=utf-8",
        Export::Ndjson => "application/x-ndjson",
    };
    response
        .headers_mut()
        .insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    response
}

fn render_rows(points: &[TrackPointRow], format: Export, with_session: bool) -> String {
    use std::fmt::Write;
    let mut out = String::with_capacity(points.len() * 48);
    for p in points {
        let _ = match (format, with_session) {
            (Export::Csv, false) => writeln!(out, "{},{},{},{}", p.track_id, p.t, p.x, p.y),
            (Export::Csv, true) => writeln!(
                out,
                "{},{},{},{},{}",
                p.track_id, p.t, p.x, p.y, p.session_id
            ),
            (Export::Ndjson, _) => writeln!(
                out,
                r#"{{"track_id":{},"session_id":"{}","t":{},"x":{},"y":{}}}"#,
                p.track_id, p.session_id, p.t, p.x, p.y
            ),
        };
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cursor_round_trips_exactly() {
        let c = TrackCursor {
            t: 1765000000.0251234,
            session_id: "ses_ab.cd".into(),
            track_id: 7,
        };
        assert_eq!(decode_cursor(&encode_cursor(&c)), Some(c));
        assert_eq!(decode_cursor("garbage"), None);
    }
}
