//! Rooms, their sensors and their pipeline settings.

use axum::Json;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, StatusCode};
use lidarspace_core::pipeline::Settings;
use lidarspace_core::sensor::SensorModel;
pub use lidarspace_model::{Pose, Room, Sensor};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::auth::{Principal, random_hex};
use super::body;
use super::error::{ApiError, ApiResult, FieldError, Problem};
use crate::store::now_rfc3339;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(create_room, list_rooms))
        .routes(routes!(get_room))
        .routes(routes!(put_sensor))
        .routes(routes!(list_sensors))
        .routes(routes!(get_settings, put_settings))
}

/// A new room.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RoomCreate {
    /// Human name, 1–200 characters.
    pub name: String,
    /// Extent along +x, metres.
    pub width_m: f64,
    /// Extent along +y, metres.
    pub depth_m: f64,
}

/// The rooms visible to the caller.
#[derive(Debug, Serialize, ToSchema)]
pub struct RoomList {
    pub rooms: Vec<Room>,
}

/// The sensors of a room.
#[derive(Debug, Serialize, ToSchema)]
pub struct SensorList {
    pub sensors: Vec<Sensor>,
}

/// Whether `id` is 1 to 64 of `A-Z a-z 0-9 . _ -`.
pub fn valid_sensor_id(id: &str) -> bool {
    (1..=64).contains(&id.len())
        && id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b"._-".contains(&b))
}

#[utoipa::path(post, path = "/api/v1/rooms", tag = "rooms", request_body = RoomCreate,
    security(("bearer" = [])),
    responses((status = 201, body = Room), (status = 400, body = Problem), (status = 401, body = Problem),
        (status = 403, body = Problem), (status = 415, body = Problem), (status = 422, body = Problem)))]
async fn create_room(
    State(state): State<AppState>,
    principal: Principal,
    headers: HeaderMap,
    raw: body::UnreadBody,
) -> ApiResult<(StatusCode, Json<Room>)> {
    principal.require_admin()?;
    let create: RoomCreate = body::json(&headers, &raw.read(state.config.max_body_bytes).await?)?;
    body::invalid_unless_empty("the room is invalid", validate_room(&create))?;
    let room = Room {
        id: format!("room_{}", random_hex(10)?),
        name: create.name,
        width_m: create.width_m,
        depth_m: create.depth_m,
        created_at: now_rfc3339(),
    };
    state.store.create_room(&room, &Settings::default()).await?;
    Ok((StatusCode::CREATED, Json(room)))
}

#[utoipa::path(get, path = "/api/v1/rooms", tag = "rooms", security(("bearer" = [])),
    responses((status = 200, body = RoomList, description = "Every room for admin; a room token sees its own room"),
        (status = 401, body = Problem), (status = 403, body = Problem)))]
async fn list_rooms(
    State(state): State<AppState>,
    principal: Principal,
) -> ApiResult<Json<RoomList>> {
    let rooms = state.store.list_rooms().await?;
    let rooms = match principal.room_limit() {
        None => rooms,
        Some(room_id) => {
            principal.require_read(room_id)?;
            rooms.into_iter().filter(|r| r.id == room_id).collect()
        }
    };
    Ok(Json(RoomList { rooms }))
}

/// The room, or 404.
pub async fn room_or_404(state: &AppState, room_id: &str) -> ApiResult<Room> {
    state
        .store
        .get_room(room_id)
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("no room `{room_id}`")))
}

#[utoipa::path(get, path = "/api/v1/rooms/{room_id}", tag = "rooms", security(("bearer" = [])),
    params(("room_id" = String, Path)),
    responses((status = 200, body = Room), (status = 401, body = Problem), (status = 403, body = Problem), (status = 404, body = Problem)))]
async fn get_room(
    State(state): State<AppState>,
    principal: Principal,
    Path(room_id): Path<String>,
) -> ApiResult<Json<Room>> {
    principal.require_read(&room_id)?;
    Ok(Json(room_or_404(&state, &room_id).await?))
}

#[utoipa::path(put, path = "/api/v1/rooms/{room_id}/sensors/{sensor_id}", tag = "rooms", security(("bearer" = [])),
    params(("room_id" = String, Path), ("sensor_id" = String, Path, description = "1 to 64 of `A-Z a-z 0-9 . _ -`")),
    request_body = Sensor,
    responses((status = 201, body = Sensor, description = "Created"), (status = 200, body = Sensor, description = "Replaced"),
        (status = 400, body = Problem), (status = 401, body = Problem), (status = 403, body = Problem),
        (status = 404, body = Problem), (status = 415, body = Problem), (status = 422, body = Problem)))]
async fn put_sensor(
    State(state): State<AppState>,
    principal: Principal,
    Path((room_id, sensor_id)): Path<(String, String)>,
    headers: HeaderMap,
    raw: body::UnreadBody,
) -> ApiResult<(StatusCode, Json<Sensor>)> {
    principal.require_admin()?;
    room_or_404(&state, &room_id).await?;
    if !valid_sensor_id(&sensor_id) {
        return Err(ApiError::invalid(
            "/sensor_id",
            "must be 1 to 64 of `A-Z a-z 0-9 . _ -` (path parameter)",
        ));
    }
    let mut sensor: Sensor = body::json(&headers, &raw.read(state.config.max_body_bytes).await?)?;
    sensor.sensor_id = sensor_id;
    let errors = validate_sensor(&sensor, state.config.max_beams);
    if !errors.is_empty() {
        return Err(ApiError::Invalid("the sensor is invalid".into(), errors));
    }
    let existing = state.store.list_sensors(&room_id).await?;
    if existing.len() >= state.config.max_sensors_per_room
        && !existing.iter().any(|s| s.sensor_id == sensor.sensor_id)
    {
        return Err(ApiError::Conflict(format!(
            "the room already has the maximum of {} sensors",
            state.config.max_sensors_per_room
        )));
    }
    let created = state.store.upsert_sensor(&room_id, &sensor).await?;
    state
        .sessions
        .sensor_pose_changed(&room_id, &sensor.sensor_id, sensor.pose)
        .await;
    Ok((
        if created {
            StatusCode::CREATED
        } else {
            StatusCode::OK
        },
        Json(sensor),
    ))
}

/// What is wrong with a room to be made.
pub fn validate_room(create: &RoomCreate) -> Vec<FieldError> {
    let mut errors = Vec::new();
    if create.name.trim().is_empty() || create.name.chars().count() > 200 {
        errors.push(FieldError {
            pointer: "/name".into(),
            detail: "must be 1 to 200 characters".into(),
        });
    }
    for (field, value) in [("width_m", create.width_m), ("depth_m", create.depth_m)] {
        if !(value.is_finite() && value > 0.0 && value <= 10_000.0) {
            errors.push(FieldError {
                pointer: format!("/{field}"),
                detail: "must be a positive number of metres up to 10000".into(),
            });
        }
    }
    errors
}

/// Settings' problems as field errors.
fn settings_errors(settings: &Settings) -> Vec<FieldError> {
    settings
        .validate()
        .err()
        .unwrap_or_default()
        .into_iter()
        .map(|e| FieldError {
            pointer: format!("/{}", e.field),
            detail: e.detail,
        })
        .collect()
}

/// `room_body`: `POST /api/v1/rooms` on arbitrary bytes.
#[doc(hidden)]
pub fn fuzz_room_body(data: &[u8]) {
    let outcome = body::parse_json::<RoomCreate>(data)
        .and_then(|c| body::invalid_unless_empty("the room is invalid", validate_room(&c)));
    body::fuzz_check_outcome(data, outcome);
}

/// `sensor_body`: `PUT /api/v1/rooms/{room_id}/sensors/{sensor_id}` on arbitrary bytes.
#[doc(hidden)]
pub fn fuzz_sensor_body(data: &[u8]) {
    let outcome = body::parse_json::<Sensor>(data).and_then(|mut sensor| {
        sensor.sensor_id = "lrf-a".into();
        body::invalid_unless_empty("the sensor is invalid", validate_sensor(&sensor, 10_000))
    });
    body::fuzz_check_outcome(data, outcome);
}

/// `settings_body`: `PUT /api/v1/rooms/{room_id}/settings` on arbitrary bytes.
#[doc(hidden)]
pub fn fuzz_settings_body(data: &[u8]) {
    let outcome = body::parse_json::<Settings>(data).and_then(|settings| {
        body::invalid_unless_empty("the settings are invalid", settings_errors(&settings))
    });
    body::fuzz_check_outcome(data, outcome);
}

fn validate_sensor(s: &Sensor, max_beams: usize) -> Vec<FieldError> {
    let mut errors = Vec::new();
    fn check_into(errors: &mut Vec<FieldError>, ok: bool, pointer: &str, detail: &str) {
        if !ok {
            errors.push(FieldError {
                pointer: pointer.into(),
                detail: detail.into(),
            });
        }
    }
    macro_rules! check {
        ($ok:expr, $pointer:expr, $detail:expr) => {
            check_into(&mut errors, $ok, $pointer, $detail)
        };
    }
    let finite = |v: f64| v.is_finite();
    check!(
        finite(s.angle_min) && s.angle_min.abs() <= 2.0 * std::f64::consts::PI,
        "/angle_min",
        "must be a finite angle within ±2π radians"
    );
    check!(
        finite(s.angle_max) && s.angle_max.abs() <= 2.0 * std::f64::consts::PI,
        "/angle_max",
        "must be a finite angle within ±2π radians"
    );
    check!(
        finite(s.angle_increment) && s.angle_increment > 0.0,
        "/angle_increment",
        "must be a positive number of radians"
    );
    if errors.is_empty() {
        let n = SensorModel::beam_count_for(s.angle_min, s.angle_max, s.angle_increment);
        let ok = s.angle_max > s.angle_min && n.is_some_and(|n| n >= 2 && n <= max_beams);
        check!(
            ok,
            "/angle_max",
            &format!("angle_max must exceed angle_min and give 2 to {max_beams} beams")
        );
    }
    check!(
        finite(s.range_min) && s.range_min >= 0.0,
        "/range_min",
        "must be a non-negative number of metres"
    );
    check!(
        finite(s.range_max) && s.range_max > s.range_min && s.range_max <= 1000.0,
        "/range_max",
        "must exceed range_min, at most 1000 m"
    );
    if let Some(t) = s.time_increment {
        check!(
            finite(t) && (0.0..=1.0).contains(&t),
            "/time_increment",
            "must be 0 to 1 seconds"
        );
    }
    if let Some(t) = s.scan_time {
        check!(
            finite(t) && t > 0.0 && t <= 60.0,
            "/scan_time",
            "must be a positive number of seconds up to 60"
        );
    }
    check!(
        finite(s.pose.x) && s.pose.x.abs() <= 1.0e5,
        "/pose/x",
        "must be a finite number of metres"
    );
    check!(
        finite(s.pose.y) && s.pose.y.abs() <= 1.0e5,
        "/pose/y",
        "must be a finite number of metres"
    );
    check!(
        finite(s.pose.theta) && s.pose.theta.abs() <= 100.0,
        "/pose/theta",
        "must be a finite number of radians"
    );
    if let Some(m) = &s.model {
        check!(
            m.chars().count() <= 100,
            "/model",
            "must be at most 100 characters"
        );
    }
    errors
}

#[utoipa::path(get, path = "/api/v1/rooms/{room_id}/sensors", tag = "rooms", security(("bearer" = [])),
    params(("room_id" = String, Path)),
    responses((status = 200, body = SensorList), (status = 401, body = Problem), (status = 403, body = Problem), (status = 404, body = Problem)))]
async fn list_sensors(
    State(state): State<AppState>,
    principal: Principal,
    Path(room_id): Path<String>,
) -> ApiResult<Json<SensorList>> {
    principal.require_read(&room_id)?;
    room_or_404(&state, &room_id).await?;
    let sensors = state.store.list_sensors(&room_id).await?;
    Ok(Json(SensorList { sensors }))
}

/// The room's stored settings, falling back to defaults for fields stored before they existed.
pub async fn room_settings(state: &AppState, room_id: &str) -> ApiResult<Settings> {
    state
        .store
        .room_settings(room_id)
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("no room `{room_id}`")))
}

#[utoipa::path(get, path = "/api/v1/rooms/{room_id}/settings", tag = "rooms", security(("bearer" = [])),
    params(("room_id" = String, Path)),
    responses((status = 200, body = Settings), (status = 401, body = Problem), (status = 403, body = Problem), (status = 404, body = Problem)))]
async fn get_settings(
    State(state): State<AppState>,
    principal: Principal,
    Path(room_id): Path<String>,
) -> ApiResult<Json<Settings>> {
    principal.require_read(&room_id)?;
    Ok(Json(room_settings(&state, &room_id).await?))
}

#[utoipa::path(put, path = "/api/v1/rooms/{room_id}/settings", tag = "rooms", security(("bearer" = [])),
    params(("room_id" = String, Path)), request_body = Settings,
    responses((status = 200, body = Settings, description = "Stored; sessions opened from now on use them"),
        (status = 400, body = Problem), (status = 401, body = Problem), (status = 403, body = Problem),
        (status = 404, body = Problem), (status = 415, body = Problem), (status = 422, body = Problem)))]
async fn put_settings(
    State(state): State<AppState>,
    principal: Principal,
    Path(room_id): Path<String>,
    headers: HeaderMap,
    raw: body::UnreadBody,
) -> ApiResult<Json<Settings>> {
    principal.require_admin()?;
    room_or_404(&state, &room_id).await?;
    let settings: Settings = body::json(&headers, &raw.read(state.config.max_body_bytes).await?)?;
    body::invalid_unless_empty("the settings are invalid", settings_errors(&settings))?;
    state.store.set_room_settings(&room_id, &settings).await?;
    Ok(Json(settings))
}
