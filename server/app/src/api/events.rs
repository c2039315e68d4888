//! Stored zone results: a session's events (filtered, paged by cursor, or exported
//! whole as CSV or NDJSON like tracks) and a zone's stats per time bucket.

use axum::Json;
use axum::body::Body;
use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use axum::http::HeaderMap;
use axum::response::{IntoResponse, Response};
use futures_util::stream;
use lidarspace_core::zones::{EventKind, ZoneEvent};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::auth::Principal;
use super::error::{ApiError, ApiResult, Problem};
use super::results::{Export, export_format, export_response};
use super::sessions::session_or_404;
use crate::store::{EventCursor, EventQuery, StatsBucket};

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(session_events))
        .routes(routes!(zone_stats))
}

/// Which events, and how many per page.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct EventParams {
    /// Only these types, comma-separated: `enter`, `exit`, `crossing`, `loitering`, `over_capacity`.
    #[serde(rename = "type")]
    #[param(rename = "type")]
    pub types: Option<String>,
    /// Only this zone's or line's events (ids are stored as signed 64-bit integers).
    #[param(minimum = 0)]
    pub zone: Option<i64>,
    /// Earliest event time, seconds (scan time).
    pub from: Option<f64>,
    /// Latest event time, seconds (scan time).
    pub to: Option<f64>,
    /// Events per page, 1 to 10000 (default 1000). Ignored by the CSV and NDJSON exports, which stream every event.
    pub limit: Option<i64>,
    /// `next_cursor` of the previous page.
    pub cursor: Option<String>,
}

/// A page of a session's zone events, oldest first.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct EventPage {
    pub events: Vec<ZoneEvent>,
    /// Follow until null. Events are ordered by time, so the cursor stays correct while new ones arrive.
    pub next_cursor: Option<String>,
}

/// A query string that does not parse is a 422 naming the parameter when the parser does.
pub(super) fn query_or_422<T>(
    query: Result<Query<T>, QueryRejection>,
    fields: &[&str],
) -> ApiResult<T> {
    query.map(|Query(params)| params).map_err(|e| {
        let text = e.body_text();
        // serde_urlencoded names the field either as `name` or as a `name: ` prefix.
        let field = fields.iter().find(|f| {
            text.contains(&format!("`{f}`")) || text.contains(&format!("query string: {f}: "))
        });
        ApiError::invalid(field.map_or(String::new(), |f| format!("/{f}")), text)
    })
}

fn finite_or_422(name: &str, value: Option<f64>) -> ApiResult<()> {
    if value.is_some_and(|v| !v.is_finite()) {
        return Err(ApiError::invalid(
            format!("/{name}"),
            "must be a finite number of seconds",
        ));
    }
    Ok(())
}

fn encode_cursor(c: &EventCursor) -> String {
    format!("{:016x}.{}", c.stamp.to_bits(), c.id)
}

fn decode_cursor(s: &str) -> Option<EventCursor> {
    let (bits, id) = s.split_once('.')?;
    let stamp = f64::from_bits(u64::from_str_radix(bits, 16).ok()?);
    (stamp.is_finite() && !id.is_empty() && id.len() <= 100).then(|| EventCursor {
        stamp,
        id: id.to_string(),
    })
}

fn event_query(params: &EventParams) -> ApiResult<EventQuery> {
    finite_or_422("from", params.from)?;
    finite_or_422("to", params.to)?;
    let mut types = Vec::new();
    if let Some(list) = &params.types {
        for name in list.split(',').map(str::trim).filter(|t| !t.is_empty()) {
            let known = EventKind::TYPE_NAMES
                .iter()
                .find(|t| **t == name)
                .ok_or_else(|| {
                    ApiError::invalid(
                        "/type",
                        format!(
                            "`{name}` is not one of {}",
                            EventKind::TYPE_NAMES.join(", ")
                        ),
                    )
                })?;
            if !types.contains(known) {
                types.push(*known);
            }
        }
    }
    let zone_id = match params.zone {
        Some(id) => Some(
            u64::try_from(id)
                .map_err(|_| ApiError::invalid("/zone", "must be a zone id (0 or more)"))?,
        ),
        None => None,
    };
    let limit = params.limit.unwrap_or(1000);
    if !(1..=10_000).contains(&limit) {
        return Err(ApiError::invalid("/limit", "must be 1 to 10000"));
    }
    let after = match &params.cursor {
        Some(c) => Some(
            decode_cursor(c)
                .ok_or_else(|| ApiError::invalid("/cursor", "is not a cursor this server made"))?,
        ),
        None => None,
    };
    Ok(EventQuery {
        types,
        zone_id,
        from: params.from,
        to: params.to,
        after,
        limit,
    })
}

#[utoipa::path(get, path = "/api/v1/sessions/{session_id}/events", tag = "zones", security(("bearer" = [])),
    params(("session_id" = String, Path), EventParams),
    responses((status = 200, description = "A page of zone events in (stamp, id) order; with `Accept: text/csv`: rows \
            `id,stamp,zone_id,track_id,type,cause,direction,dwell_s,occupancy,capacity`; with `Accept: application/x-ndjson`: one event per line",
            content((EventPage = "application/json"), (String = "text/csv"), (String = "application/x-ndjson"))),
        (status = 401, body = Problem), (status = 403, body = Problem), (status = 404, body = Problem), (status = 422, body = Problem)))]
async fn session_events(
    State(state): State<AppState>,
    principal: Principal,
    Path(session_id): Path<String>,
    params: Result<Query<EventParams>, QueryRejection>,
    headers: HeaderMap,
) -> ApiResult<Response> {
    let row = session_or_404(&state, &session_id).await?;
    principal.require_read(&row.room_id)?;
    let params = query_or_422(params, &["type", "zone", "from", "to", "limit", "cursor"])?;
    let mut query = event_query(&params)?;
    if let Some(format) = export_format(&headers) {
        return Ok(export(state, session_id, query, format));
    }
    let limit = query.limit;
    query.limit += 1;
    let mut events = state.store.zone_events(&session_id, &query).await?;
    let next_cursor = if events.len() as i64 > limit {
        events.truncate(limit as usize);
        events.last().map(|e| {
            encode_cursor(&EventCursor {
                stamp: e.stamp,
                id: e.id.clone(),
            })
        })
    } else {
        None
    };
    Ok(Json(EventPage {
        events,
        next_cursor,
    })
    .into_response())
}

/// Streams every matching event page by page, so a long export is never held in memory.
fn export(state: AppState, session_id: String, query: EventQuery, format: Export) -> Response {
    const PAGE: i64 = 2_000;
    let head = stream::iter((format == Export::Csv).then(|| {
        Ok::<_, std::io::Error>(bytes::Bytes::from_static(
            b"id,stamp,zone_id,track_id,type,cause,direction,dwell_s,occupancy,capacity\n",
        ))
    }));
    let first = EventQuery {
        limit: PAGE,
        ..query
    };
    let pages = stream::unfold(Some(first), move |query| {
        let state = state.clone();
        let session_id = session_id.clone();
        async move {
            let query = query?;
            match state.store.zone_events(&session_id, &query).await {
                Ok(events) if events.is_empty() => None,
                Ok(events) => {
                    let more = events.len() as i64 == PAGE;
                    let next = events.last().map(|e| EventCursor {
                        stamp: e.stamp,
                        id: e.id.clone(),
                    });
                    let chunk = render_rows(&events, format);
                    let next_query = more.then_some(EventQuery {
                        after: next,
                        ..query
                    });
                    Some((Ok(bytes::Bytes::from(chunk)), next_query))
                }
                Err(e) => {
                    tracing::warn!(error = %e, "event export failed mid-stream");
                    Some((Err(std::io::Error::other("the export failed")), None))
                }
            }
        }
    });
    use futures_util::StreamExt;
    export_response(Body::from_stream(head.chain(pages)), format)
}

fn render_rows(events: &[ZoneEvent], format: Export) -> String {
    use std::fmt::Write;
    let mut out = String::with_capacity(events.len() * 96);
    for e in events {
        match format {
            Export::Ndjson => {
                // Serialising an event cannot fail (strings, numbers and enums only).
                out.push_str(&serde_json::to_string(e).unwrap_or_default());
                out.push('\n');
            }
            Export::Csv => {
                let (mut cause, mut direction, mut dwell, mut occupancy, mut capacity) = (
                    String::new(),
                    "",
                    String::new(),
                    String::new(),
                    String::new(),
                );
                match &e.kind {
                    EventKind::Enter { cause: c } => cause = enum_name(c),
                    EventKind::Exit { cause: c, dwell_s } => {
                        cause = enum_name(c);
                        dwell = dwell_s.to_string();
                    }
                    EventKind::Crossing { direction: d } => {
                        direction = match d {
                            lidarspace_core::zones::Direction::In => "in",
                            lidarspace_core::zones::Direction::Out => "out",
                        }
                    }
                    EventKind::Loitering { dwell_s } => dwell = dwell_s.to_string(),
                    EventKind::OverCapacity {
                        occupancy: o,
                        capacity: c,
                    } => {
                        occupancy = o.to_string();
                        capacity = c.to_string();
                    }
                }
                let track = e.track_id.map(|t| t.to_string()).unwrap_or_default();
                let _ = writeln!(
                    out,
                    "{},{},{},{},{},{},{},{},{},{}",
                    e.id,
                    e.stamp,
                    e.zone_id,
                    track,
                    e.kind.type_name(),
                    cause,
                    direction,
                    dwell,
                    occupancy,
                    capacity
                );
            }
        }
    }
    out
}

/// A serde enum's name as it appears in JSON (`crossed`, `born`, ...).
fn enum_name<T: Serialize>(value: &T) -> String {
    match serde_json::to_value(value) {
        Ok(serde_json::Value::String(s)) => s,
        _ => String::new(),
    }
}

/// Which buckets.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct StatsParams {
    /// Bucket length, a whole number of minutes from `1m` to `1d` (humantime: `1m`, `15m`, `1h`); default `1m`.
    pub bucket: Option<String>,
    /// Earliest bucket start, seconds (scan time); default: the first stored.
    pub from: Option<f64>,
    /// Buckets starting before this, seconds (scan time); default: the last stored.
    pub to: Option<f64>,
}

/// A zone's stats.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct ZoneStats {
    pub zone_id: u64,
    /// Bucket length, seconds.
    pub bucket_s: f64,
    /// Buckets with frames or events, oldest first (at most 10000).
    pub buckets: Vec<StatsBucket>,
}

/// Most buckets one answer holds.
const MAX_BUCKETS: i64 = 10_000;

#[utoipa::path(get, path = "/api/v1/rooms/{room_id}/zones/{zone_id}/stats", tag = "zones", security(("bearer" = [])),
    params(("room_id" = String, Path), ("zone_id" = String, Path), StatsParams),
    responses((status = 200, body = ZoneStats), (status = 401, body = Problem), (status = 403, body = Problem),
        (status = 404, body = Problem), (status = 422, body = Problem)))]
async fn zone_stats(
    State(state): State<AppState>,
    principal: Principal,
    Path((room_id, raw_id)): Path<(String, String)>,
    params: Result<Query<StatsParams>, QueryRejection>,
) -> ApiResult<Json<ZoneStats>> {
    principal.require_read(&room_id)?;
    let zone_id = raw_id
        .parse::<i64>()
        .ok()
        .filter(|id| *id > 0)
        .ok_or_else(|| ApiError::NotFound(format!("no zone `{raw_id}`")))?;
    // Deleted zones keep their stats: any version of the zone in this room will do.
    if state
        .store
        .zone_versions(&room_id, zone_id)
        .await?
        .is_empty()
    {
        return Err(ApiError::NotFound(format!(
            "no zone `{raw_id}` in room `{room_id}`"
        )));
    }
    let params = query_or_422(params, &["bucket", "from", "to"])?;
    finite_or_422("from", params.from)?;
    finite_or_422("to", params.to)?;
    let bucket = humantime::parse_duration(params.bucket.as_deref().unwrap_or("1m"))
        .map_err(|e| ApiError::invalid("/bucket", format!("must be a duration like `1m`: {e}")))?;
    let seconds = bucket.as_secs();
    if bucket.subsec_nanos() != 0 || seconds % 60 != 0 || !(60..=86_400).contains(&seconds) {
        return Err(ApiError::invalid(
            "/bucket",
            "must be a whole number of minutes from 1m to 1d",
        ));
    }
    let buckets = state
        .store
        .zone_stats(
            zone_id as u64,
            (seconds / 60) as i64,
            params.from.unwrap_or(0.0),
            params.to.unwrap_or(1.0e12),
            MAX_BUCKETS,
        )
        .await?;
    Ok(Json(ZoneStats {
        zone_id: zone_id as u64,
        bucket_s: seconds as f64,
        buckets,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cursor_round_trips_exactly() {
        let c = EventCursor {
            stamp: 1765000000.025,
            id: "1765000000025-3-7-enter".into(),
        };
        assert_eq!(decode_cursor(&encode_cursor(&c)), Some(c));
        assert_eq!(decode_cursor("garbage"), None);
        assert_eq!(decode_cursor("7ff0000000000000.x"), None);
    }
}
