//! Sessions: open, list, read, close, delete; their sensors' bump warnings.

use axum::Json;
use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, StatusCode};
use lidarspace_model::SessionState;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::auth::Principal;
use super::body;
use super::error::{ApiError, ApiResult, Problem};
use super::rooms::room_or_404;
use crate::store::SessionRow;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(open_session, list_sessions))
        .routes(routes!(get_session, delete_session))
        .routes(routes!(close_session))
        .routes(routes!(list_sensor_bumps))
}

/// A session's bump warnings, oldest first.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct SensorBumpList {
    /// Raised or cleared, oldest first (at most `MAX_SENSOR_BUMPS` = 1000 per session).
    pub sensor_bumps: Vec<crate::store::sensor_bumps::SensorBump>,
}

#[utoipa::path(get, path = "/api/v1/sessions/{session_id}/sensor-bumps", tag = "sessions", security(("bearer" = [])),
    params(("session_id" = String, Path)),
    responses((status = 200, body = SensorBumpList, description = "Every bump warning of the session's sensors, raised or cleared \
            (the live stream's `sensor_bump` messages), oldest first"),
        (status = 401, body = Problem), (status = 403, body = Problem), (status = 404, body = Problem)))]
async fn list_sensor_bumps(
    State(state): State<AppState>,
    principal: Principal,
    Path(session_id): Path<String>,
) -> ApiResult<Json<SensorBumpList>> {
    let row = session_or_404(&state, &session_id).await?;
    principal.require_read(&row.room_id)?;
    let sensor_bumps = state.store.list_sensor_bumps(&session_id).await?;
    Ok(Json(SensorBumpList { sensor_bumps }))
}

/// A recording of a room: scans in, people and tracks out.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct Session {
    pub id: String,
    pub room_id: String,
    pub state: SessionState,
    /// RFC 3339.
    pub opened_at: String,
    /// RFC 3339, once closed.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub closed_at: Option<String>,
    /// Scans journaled.
    pub scans_accepted: i64,
    /// Scans run through the pipeline with their results stored.
    pub scans_processed: i64,
    /// Scans ignored as repeats of a journaled (sensor_id, stamp).
    pub scans_duplicate: i64,
    /// Scans older than one already processed for their sensor, not processed.
    pub scans_late: i64,
}

impl From<SessionRow> for Session {
    fn from(r: SessionRow) -> Self {
        Session {
            id: r.id,
            room_id: r.room_id,
            state: r.state,
            opened_at: r.opened_at,
            closed_at: r.closed_at,
            scans_accepted: r.scans_accepted,
            scans_processed: r.scans_processed,
            scans_duplicate: r.scans_duplicate,
            scans_late: r.scans_late,
        }
    }
}

/// A room's sessions, newest first.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct SessionList {
    pub sessions: Vec<Session>,
    /// Set when older sessions follow: pass it as `cursor` for the next page.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub next_cursor: Option<String>,
}

/// Which page of a room's sessions.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct SessionListParams {
    /// Sessions per page, 1 to 1000 (default 100).
    pub limit: Option<i64>,
    /// `next_cursor` of the previous page.
    pub cursor: Option<String>,
}

/// Sessions per page unless `limit` says otherwise, and at most.
const SESSIONS_PER_PAGE: i64 = 100;
const MAX_SESSIONS_PER_PAGE: i64 = 1000;

/// Options for a new session (none yet; the room's settings apply).
#[derive(Debug, Default, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SessionCreate {}

/// The session, or 404.
pub async fn session_or_404(state: &AppState, session_id: &str) -> ApiResult<SessionRow> {
    state
        .store
        .get_session(session_id)
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("no session `{session_id}`")))
}

#[utoipa::path(post, path = "/api/v1/rooms/{room_id}/sessions", tag = "sessions", security(("bearer" = [])),
    params(("room_id" = String, Path)), request_body(content = Option<SessionCreate>, description = "`{}`, or no body at all"),
    responses((status = 201, body = Session, description = "Opened; the room's previous open session was closed"),
        (status = 400, body = Problem), (status = 401, body = Problem), (status = 403, body = Problem),
        (status = 404, body = Problem), (status = 415, body = Problem), (status = 422, body = Problem)))]
async fn open_session(
    State(state): State<AppState>,
    principal: Principal,
    Path(room_id): Path<String>,
    headers: HeaderMap,
    raw: body::UnreadBody,
) -> ApiResult<(StatusCode, Json<Session>)> {
    principal.require_ingest(&room_id)?;
    room_or_404(&state, &room_id).await?;
    let raw = raw.read(state.config.max_body_bytes).await?;
    // An empty body is taken as `{}`; gateways often post nothing.
    if !raw.is_empty() {
        let _: SessionCreate = body::json(&headers, &raw)?;
    }
    let row = state
        .sessions
        .open_in_room(&room_id)
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("no room `{room_id}`")))?;
    Ok((StatusCode::CREATED, Json(row.into())))
}

#[utoipa::path(get, path = "/api/v1/rooms/{room_id}/sessions", tag = "sessions", security(("bearer" = [])),
    params(("room_id" = String, Path), SessionListParams),
    responses((status = 200, body = SessionList), (status = 401, body = Problem), (status = 403, body = Problem),
        (status = 404, body = Problem), (status = 422, body = Problem)))]
async fn list_sessions(
    State(state): State<AppState>,
    principal: Principal,
    Path(room_id): Path<String>,
    params: Result<Query<SessionListParams>, QueryRejection>,
) -> ApiResult<Json<SessionList>> {
    principal.require_read(&room_id)?;
    let Query(params) = params.map_err(|e| {
        let text = e.body_text();
        let field = if text.contains("`cursor`") {
            "/cursor"
        } else {
            "/limit"
        };
        ApiError::invalid(field, text)
    })?;
    let limit = params.limit.unwrap_or(SESSIONS_PER_PAGE);
    if !(1..=MAX_SESSIONS_PER_PAGE).contains(&limit) {
        return Err(ApiError::invalid(
            "/limit",
            format!("must be 1 to {MAX_SESSIONS_PER_PAGE}"),
        ));
    }
    let before = match &params.cursor {
        None => None,
        Some(c) => Some(
            c.parse::<i64>()
                .ok()
                .filter(|seq| *seq > 0)
                .ok_or_else(|| ApiError::invalid("/cursor", "is not a cursor this server made"))?,
        ),
    };
    room_or_404(&state, &room_id).await?;
    let mut page = state
        .store
        .list_sessions_page(&room_id, before, limit + 1)
        .await?;
    let next_cursor = if page.len() as i64 > limit {
        page.truncate(limit as usize);
        page.last().map(|(seq, _)| seq.to_string())
    } else {
        None
    };
    Ok(Json(SessionList {
        sessions: page
            .into_iter()
            .map(|(_, row)| Session::from(row))
            .collect(),
        next_cursor,
    }))
}

#[utoipa::path(get, path = "/api/v1/sessions/{session_id}", tag = "sessions", security(("bearer" = [])),
    params(("session_id" = String, Path)),
    responses((status = 200, body = Session), (status = 401, body = Problem), (status = 403, body = Problem), (status = 404, body = Problem)))]
async fn get_session(
    State(state): State<AppState>,
    principal: Principal,
    Path(session_id): Path<String>,
) -> ApiResult<Json<Session>> {
    let row = session_or_404(&state, &session_id).await?;
    principal.require_read(&row.room_id)?;
    Ok(Json(row.into()))
}

#[utoipa::path(post, path = "/api/v1/sessions/{session_id}/close", tag = "sessions", security(("bearer" = [])),
    params(("session_id" = String, Path)),
    responses((status = 200, body = Session, description = "Closed, once every accepted scan is processed and every result stored"),
        (status = 401, body = Problem), (status = 403, body = Problem), (status = 404, body = Problem)))]
async fn close_session(
    State(state): State<AppState>,
    principal: Principal,
    Path(session_id): Path<String>,
) -> ApiResult<Json<Session>> {
    let row = session_or_404(&state, &session_id).await?;
    principal.require_ingest(&row.room_id)?;
    state.sessions.close(&session_id, &row.room_id).await?;
    Ok(Json(session_or_404(&state, &session_id).await?.into()))
}

#[utoipa::path(delete, path = "/api/v1/sessions/{session_id}", tag = "sessions", security(("bearer" = [])),
    params(("session_id" = String, Path)),
    responses((status = 204, description = "Deleted with its journal, tracks, map, checkpoints and zone events"),
        (status = 401, body = Problem), (status = 403, body = Problem, description = "Not the admin token"),
        (status = 404, body = Problem), (status = 409, body = Problem, description = "The session is open: close it first")))]
async fn delete_session(
    State(state): State<AppState>,
    principal: Principal,
    Path(session_id): Path<String>,
) -> ApiResult<StatusCode> {
    principal.require_admin()?;
    let row = session_or_404(&state, &session_id).await?;
    if row.state == SessionState::Open {
        return Err(ApiError::Conflict(format!(
            "session `{session_id}` is open; close it first"
        )));
    }
    // On its own task, so a client that goes away does not cut the deletion short.
    let store = state.store.clone();
    let id = session_id.clone();
    let deleted =
        tokio::spawn(async move { crate::session::deletion::delete_session(&store, &id).await })
            .await
            .map_err(|e| ApiError::Internal(format!("the deletion task failed: {e}")))??;
    if !deleted {
        // Another deletion (the cap's) finished it first.
        return Err(ApiError::NotFound(format!("no session `{session_id}`")));
    }
    state.metrics.sessions_deleted.inc();
    Ok(StatusCode::NO_CONTENT)
}
