//! Sensor-pose calibration (rod, scene or both): the routes. The work (checks against the
//! room's sensors, the solve, storing and applying) is [`crate::calibrate`]'s.

use axum::Json;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, StatusCode};
use lidarspace_model::Sensor;
pub use lidarspace_model::calibration::{
    CalibratedPose, Calibration, CalibrationCreate, CalibrationInputs, MAX_PLACEMENTS, PlacementIn,
    PlacementSummary, Point, RawScan,
};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::auth::Principal;
use super::body;
use super::error::{ApiError, ApiResult, Problem};
use super::rooms::room_or_404;
use crate::calibrate::{CalibrateError, calibrate_room};

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(create_calibration, list_calibrations))
}

/// A room's calibrations, newest first.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct CalibrationList {
    /// Newest first.
    pub calibrations: Vec<Calibration>,
}

impl From<CalibrateError> for ApiError {
    fn from(e: CalibrateError) -> Self {
        match e {
            CalibrateError::Invalid(title, errors) => ApiError::Invalid(title, errors),
            CalibrateError::Store(e) => e.into(),
            CalibrateError::Internal(e) => ApiError::Internal(e),
        }
    }
}

#[utoipa::path(post, path = "/api/v1/rooms/{room_id}/calibrations", tag = "rooms", security(("bearer" = [])),
    params(("room_id" = String, Path)), request_body = CalibrationCreate,
    responses((status = 201, body = Calibration, description = "Solved and stored; with `apply` the sensors' poses were replaced \
            and the room's open session uses them from its next scan"),
        (status = 400, body = Problem, description = "Not JSON (`NaN` is not JSON)"),
        (status = 401, body = Problem), (status = 403, body = Problem, description = "Needs the admin token"),
        (status = 404, body = Problem), (status = 413, body = Problem), (status = 415, body = Problem),
        (status = 422, body = Problem, description = "Invalid scans (pointer to the field), or the rod could not be used: \
            `errors[0].pointer` is the placement (`/placements/3`) or `/placements`, and the detail names the sensor; \
            or the scene cannot constrain a pose (method `scene`/`combined`: no overlap, a featureless corridor): \
            the pointer is that sensor's first background scan (`/background/2`)")))]
async fn create_calibration(
    State(state): State<AppState>,
    principal: Principal,
    Path(room_id): Path<String>,
    headers: HeaderMap,
    raw: body::UnreadBody,
) -> ApiResult<(StatusCode, Json<Calibration>)> {
    principal.require_admin()?;
    room_or_404(&state, &room_id).await?;
    let create: CalibrationCreate =
        body::json(&headers, &raw.read(state.config.max_body_bytes).await?)?;
    let calibration = calibrate_room(&state.sessions, &room_id, create).await?;
    Ok((StatusCode::CREATED, Json(calibration)))
}

#[utoipa::path(get, path = "/api/v1/rooms/{room_id}/calibrations", tag = "rooms", security(("bearer" = [])),
    params(("room_id" = String, Path)),
    responses((status = 200, body = CalibrationList, description = "Every calibration of the room, newest first"),
        (status = 401, body = Problem), (status = 403, body = Problem), (status = 404, body = Problem)))]
async fn list_calibrations(
    State(state): State<AppState>,
    principal: Principal,
    Path(room_id): Path<String>,
) -> ApiResult<Json<CalibrationList>> {
    principal.require_read(&room_id)?;
    room_or_404(&state, &room_id).await?;
    let calibrations = state.store.list_calibrations(&room_id).await?;
    Ok(Json(CalibrationList { calibrations }))
}

/// `calibration_body`: `POST /api/v1/rooms/{room_id}/calibrations` on arbitrary bytes,
/// prepared against two registered UTM-30LX sensors `a` and `b` (the solve itself is
/// the core's and has its own fuzz target).
#[doc(hidden)]
pub fn fuzz_calibration_body(data: &[u8]) {
    let sensor = |id: &str, x: f64| Sensor {
        sensor_id: id.into(),
        model: Some("UTM-30LX".into()),
        angle_min: -2.356194490192345,
        angle_max: 2.356194490192345,
        angle_increment: 0.004363323129985824,
        time_increment: Some(1.736e-5),
        scan_time: Some(0.025),
        range_min: 0.1,
        range_max: 30.0,
        pose: lidarspace_model::Pose {
            x,
            y: 0.0,
            theta: 0.0,
        },
    };
    let sensors = [sensor("a", 0.0), sensor("b", 3.0)];
    let outcome = body::parse_json::<CalibrationCreate>(data).and_then(|create| {
        crate::calibrate::prepare(create, &sensors)
            .map(|_| ())
            .map_err(ApiError::from)
    });
    body::fuzz_check_outcome(data, outcome);
}
