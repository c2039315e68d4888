//! A room's zones and counting lines: create, list (now or at a past time),
//! change and delete, each change a new version (issue 19). Validation is the
//! core's ([`ZoneDefinition::validate`]), its pointers answered as 422.

use axum::Json;
use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, StatusCode};
use lidarspace_core::zones::{ZoneDefinition, ZoneKind};
use lidarspace_model::Zone;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::auth::Principal;
use super::body;
use super::error::{ApiError, ApiResult, FieldError, Problem};
use super::rooms::room_or_404;
use crate::store::now_rfc3339;

/// Most zones and lines a room may have at once (each is evaluated on every frame).
pub const MAX_ZONES_PER_ROOM: i64 = 256;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(create_zone, list_zones))
        .routes(routes!(get_zone, put_zone, delete_zone))
        .routes(routes!(zone_versions))
}

/// A zone or counting line as a client writes it.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ZoneBody {
    /// Human name, 1 to 100 characters.
    pub name: String,
    /// `polygon` or `line`.
    pub kind: ZoneKind,
    /// Vertices `[x, y]` in the room frame, metres: a simple polygon of 3 to 256
    /// points, or a line's 2 points (from, to; "in" is its left side walking from the first to the second).
    pub points: Vec<[f64; 2]>,
    /// Most people the area should hold; more raise `over_capacity` (polygons only).
    #[serde(default)]
    pub capacity: Option<u32>,
    /// A visit longer than this raises `loitering`, seconds (polygons only).
    #[serde(default)]
    pub loitering_s: Option<f64>,
}

impl ZoneBody {
    /// The validated definition of zone `id`, or 422 with a pointer per problem.
    fn definition(self, id: u64) -> ApiResult<ZoneDefinition> {
        let definition = ZoneDefinition {
            id,
            name: self.name,
            kind: self.kind,
            points: self.points,
            capacity: self.capacity,
            loitering_s: self.loitering_s,
        };
        definition.validate().map_err(|errors| {
            ApiError::Invalid(
                "the zone is invalid".into(),
                errors
                    .into_iter()
                    .map(|e| FieldError {
                        pointer: e.pointer,
                        detail: e.detail,
                    })
                    .collect(),
            )
        })?;
        Ok(definition)
    }
}

/// Zones of a room.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct ZoneList {
    /// Ascending id.
    pub zones: Vec<Zone>,
}

/// Which definitions to list.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct ZoneListParams {
    /// RFC 3339: list the versions current at that time (deleted zones included) instead of now.
    pub at: Option<String>,
}

/// The zone id of a path, or 404 (ids are positive integers).
fn zone_id(raw: &str) -> ApiResult<i64> {
    raw.parse::<i64>()
        .ok()
        .filter(|id| *id > 0)
        .ok_or_else(|| ApiError::NotFound(format!("no zone `{raw}`")))
}

/// Tells the room's open session about a stored change, applied from its next frame.
fn changed(state: &AppState, room_id: &str) {
    state.sessions.zones_changed(room_id);
    state.metrics.zone_changes.inc();
}

#[utoipa::path(post, path = "/api/v1/rooms/{room_id}/zones", tag = "zones", security(("bearer" = [])),
    params(("room_id" = String, Path)), request_body = ZoneBody,
    responses((status = 201, body = Zone, description = "Created; the room's open session evaluates it from its next frame"),
        (status = 400, body = Problem), (status = 401, body = Problem), (status = 403, body = Problem),
        (status = 404, body = Problem), (status = 409, body = Problem, description = "The room has the most zones allowed"),
        (status = 415, body = Problem), (status = 422, body = Problem)))]
async fn create_zone(
    State(state): State<AppState>,
    principal: Principal,
    Path(room_id): Path<String>,
    headers: HeaderMap,
    raw: body::UnreadBody,
) -> ApiResult<(StatusCode, Json<Zone>)> {
    principal.require_admin()?;
    room_or_404(&state, &room_id).await?;
    let zone: ZoneBody = body::json(&headers, &raw.read(state.config.max_body_bytes).await?)?;
    let definition = zone.definition(0)?;
    if state.store.count_zones(&room_id).await? >= MAX_ZONES_PER_ROOM {
        return Err(ApiError::Conflict(format!(
            "the room already has the maximum of {MAX_ZONES_PER_ROOM} zones"
        )));
    }
    let zone = state
        .store
        .create_zone(&room_id, &definition, &now_rfc3339())
        .await?;
    changed(&state, &room_id);
    Ok((StatusCode::CREATED, Json(zone)))
}

#[utoipa::path(get, path = "/api/v1/rooms/{room_id}/zones", tag = "zones", security(("bearer" = [])),
    params(("room_id" = String, Path), ZoneListParams),
    responses((status = 200, body = ZoneList), (status = 401, body = Problem), (status = 403, body = Problem),
        (status = 404, body = Problem), (status = 422, body = Problem)))]
async fn list_zones(
    State(state): State<AppState>,
    principal: Principal,
    Path(room_id): Path<String>,
    params: Result<Query<ZoneListParams>, QueryRejection>,
) -> ApiResult<Json<ZoneList>> {
    principal.require_read(&room_id)?;
    room_or_404(&state, &room_id).await?;
    let Query(params) = params.map_err(|e| ApiError::invalid("/at", e.body_text()))?;
    let at = match &params.at {
        Some(at) => Some(
            humantime::parse_rfc3339_weak(at)
                .map(|t| humantime::format_rfc3339_millis(t).to_string())
                .map_err(|e| ApiError::invalid("/at", format!("must be an RFC 3339 time: {e}")))?,
        ),
        None => None,
    };
    let zones = state.store.zones(&room_id, at.as_deref()).await?;
    Ok(Json(ZoneList { zones }))
}

#[utoipa::path(get, path = "/api/v1/rooms/{room_id}/zones/{zone_id}", tag = "zones", security(("bearer" = [])),
    params(("room_id" = String, Path), ("zone_id" = String, Path)),
    responses((status = 200, body = Zone, description = "The current version"), (status = 401, body = Problem),
        (status = 403, body = Problem), (status = 404, body = Problem)))]
async fn get_zone(
    State(state): State<AppState>,
    principal: Principal,
    Path((room_id, raw_id)): Path<(String, String)>,
) -> ApiResult<Json<Zone>> {
    principal.require_read(&room_id)?;
    let id = zone_id(&raw_id)?;
    state
        .store
        .zone(&room_id, id)
        .await?
        .map(Json)
        .ok_or_else(|| ApiError::NotFound(format!("no zone `{raw_id}` in room `{room_id}`")))
}

#[utoipa::path(put, path = "/api/v1/rooms/{room_id}/zones/{zone_id}", tag = "zones", security(("bearer" = [])),
    params(("room_id" = String, Path), ("zone_id" = String, Path)), request_body = ZoneBody,
    responses((status = 200, body = Zone, description = "The new version; the open session applies it from its next frame"),
        (status = 400, body = Problem), (status = 401, body = Problem), (status = 403, body = Problem),
        (status = 404, body = Problem), (status = 415, body = Problem), (status = 422, body = Problem)))]
async fn put_zone(
    State(state): State<AppState>,
    principal: Principal,
    Path((room_id, raw_id)): Path<(String, String)>,
    headers: HeaderMap,
    raw: body::UnreadBody,
) -> ApiResult<Json<Zone>> {
    principal.require_admin()?;
    let id = zone_id(&raw_id)?;
    let zone: ZoneBody = body::json(&headers, &raw.read(state.config.max_body_bytes).await?)?;
    let definition = zone.definition(id as u64)?;
    let zone = state
        .store
        .update_zone(&room_id, id, &definition, &now_rfc3339())
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("no zone `{raw_id}` in room `{room_id}`")))?;
    changed(&state, &room_id);
    Ok(Json(zone))
}

#[utoipa::path(delete, path = "/api/v1/rooms/{room_id}/zones/{zone_id}", tag = "zones", security(("bearer" = [])),
    params(("room_id" = String, Path), ("zone_id" = String, Path)),
    responses((status = 204, description = "Deleted; its versions stay in the history"), (status = 401, body = Problem),
        (status = 403, body = Problem), (status = 404, body = Problem)))]
async fn delete_zone(
    State(state): State<AppState>,
    principal: Principal,
    Path((room_id, raw_id)): Path<(String, String)>,
) -> ApiResult<StatusCode> {
    principal.require_admin()?;
    let id = zone_id(&raw_id)?;
    if !state
        .store
        .delete_zone(&room_id, id, &now_rfc3339())
        .await?
    {
        return Err(ApiError::NotFound(format!(
            "no zone `{raw_id}` in room `{room_id}`"
        )));
    }
    changed(&state, &room_id);
    Ok(StatusCode::NO_CONTENT)
}

#[utoipa::path(get, path = "/api/v1/rooms/{room_id}/zones/{zone_id}/versions", tag = "zones", security(("bearer" = [])),
    params(("room_id" = String, Path), ("zone_id" = String, Path)),
    responses((status = 200, body = ZoneList, description = "Every kept version (the newest 100), oldest first, also of a deleted zone"),
        (status = 401, body = Problem), (status = 403, body = Problem), (status = 404, body = Problem)))]
async fn zone_versions(
    State(state): State<AppState>,
    principal: Principal,
    Path((room_id, raw_id)): Path<(String, String)>,
) -> ApiResult<Json<ZoneList>> {
    principal.require_read(&room_id)?;
    let id = zone_id(&raw_id)?;
    let zones = state.store.zone_versions(&room_id, id).await?;
    if zones.is_empty() {
        return Err(ApiError::NotFound(format!(
            "no zone `{raw_id}` in room `{room_id}`"
        )));
    }
    Ok(Json(ZoneList { zones }))
}
