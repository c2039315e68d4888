//! Sensor-pose calibration with a slender rod: solve, store, and optionally apply.
//!
//! The body's sensor ids are mapped to the room's registered sensors, checked
//! (every problem reported with a JSON Pointer), and handed to
//! [`lidarspace_core::calibration::calibrate`] off the async threads. The solver's
//! errors, which speak of sensor and placement indices, come back as 422 naming the
//! sensor ids and pointing at the placement. Only sensors that appear in the body
//! take part; the room's other sensors keep their poses.

use std::collections::{BTreeMap, HashMap};

use axum::Json;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, StatusCode};
use lidarspace_core::calibration::{
    self, CalibrationError, CalibrationSettings, Placement, RodScan,
};
use lidarspace_core::sensor::SensorModel;
use lidarspace_model::{Pose, Sensor};
use nalgebra::Point2;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::auth::{Principal, random_hex};
use super::body;
use super::error::{ApiError, ApiResult, FieldError, Problem};
use super::rooms::room_or_404;
use crate::store::{CalibrationRow, now_rfc3339};

/// Most placements in one calibration: the solve is dense in the placements, and the
/// method needs a handful (the paper uses five).
pub const MAX_PLACEMENTS: usize = 100;

/// Most field errors listed in one 422, so a body of thousands of bad scans gets a short answer.
const MAX_FIELD_ERRORS: usize = 100;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(create_calibration, list_calibrations))
}

/// One sweep of one sensor, as recorded for calibration.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RawScan {
    /// A sensor registered in the room.
    pub sensor_id: String,
    /// Metres, one per beam; `null`, 0 and values outside `[range_min, range_max]` mean no return.
    #[serde(deserialize_with = "super::body::beams_f32")]
    pub ranges: Vec<Option<f32>>,
}

/// A point in the room frame, metres.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, ToSchema, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Point {
    /// Metres along +x.
    pub x: f64,
    /// Metres along +y.
    pub y: f64,
}

/// The rod standing at one spot, and the scans taken of it.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PlacementIn {
    /// The rod's centre in the room frame, when measured; omitted = solved with the poses.
    #[serde(default)]
    pub position: Option<Point>,
    /// Scans of the rod at this spot: any number per sensor (ten is plenty).
    pub scans: Vec<RawScan>,
}

/// A calibration request.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CalibrationCreate {
    /// Scans of the empty room (no rod), at least one per calibrated sensor.
    pub background: Vec<RawScan>,
    /// Two or more rod placements (at most 100). With known positions they anchor the room
    /// frame (give two or more, or none); with none, placement 0 is the origin and
    /// placement 1 lies on the +x axis.
    pub placements: Vec<PlacementIn>,
    /// Replace the calibrated sensors' poses with the result (old poses stay in the history).
    #[serde(default)]
    pub apply: bool,
    /// Rod detection and solve tunables; defaults for the paper's 1.6 cm rod.
    #[serde(default)]
    pub settings: Option<CalibrationSettings>,
}

/// The solved pose of one sensor.
#[derive(Clone, Debug, Serialize, Deserialize, ToSchema, PartialEq)]
pub struct CalibratedPose {
    /// Metres, in the frame named by the calibration's `inputs.frame`.
    pub x: f64,
    /// Metres, same frame.
    pub y: f64,
    /// Radians counter-clockwise from +x, in (−π, π].
    pub theta: f64,
    /// RMS distance between this sensor's rod sightings and the solved spots, metres.
    pub residual_m: f64,
    /// Placements in which this sensor found the rod.
    pub placements_seen: usize,
}

/// What one placement of the request held.
#[derive(Clone, Debug, Serialize, Deserialize, ToSchema, PartialEq)]
pub struct PlacementSummary {
    /// Scans in the placement, over every sensor.
    pub scans: usize,
    /// The known position as given; `null` when it was solved.
    pub position: Option<Point>,
}

/// What a calibration was computed from.
#[derive(Clone, Debug, Serialize, Deserialize, ToSchema, PartialEq)]
pub struct CalibrationInputs {
    /// `room` when known positions anchored the result in the room frame; `placements` when
    /// none were known (placement 0 at the origin, placement 1 on the +x axis).
    pub frame: String,
    /// The calibrated sensors (those with scans in the request).
    pub sensors: Vec<String>,
    /// Scans of the empty room, over every sensor.
    pub background_scans: usize,
    /// One entry per placement, in request order.
    pub placements: Vec<PlacementSummary>,
}

/// A stored calibration: its inputs' summary and its result.
#[derive(Clone, Debug, Serialize, Deserialize, ToSchema, PartialEq)]
pub struct Calibration {
    /// `cal_` and 20 hex digits.
    pub id: String,
    /// The room whose sensors were calibrated.
    pub room_id: String,
    /// RFC 3339.
    pub created_at: String,
    /// Whether the poses were written to the room's sensors.
    pub applied: bool,
    /// RMS over every rod sighting of its distance to the solved spot, metres.
    pub rms_m: f64,
    /// Solved pose per sensor id.
    pub poses: BTreeMap<String, CalibratedPose>,
    /// The rod centre per placement, in request order (known positions as given).
    pub placements: Vec<Point>,
    /// What the calibration was computed from.
    pub inputs: CalibrationInputs,
    /// The settings used.
    pub settings: CalibrationSettings,
}

/// A room's calibrations, newest first.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct CalibrationList {
    /// Newest first.
    pub calibrations: Vec<Calibration>,
}

#[utoipa::path(post, path = "/api/v1/rooms/{room_id}/calibrations", tag = "rooms", security(("bearer" = [])),
    params(("room_id" = String, Path)), request_body = CalibrationCreate,
    responses((status = 201, body = Calibration, description = "Solved and stored; with `apply` the sensors' poses were replaced \
            and the room's open session uses them from its next scan"),
        (status = 400, body = Problem, description = "Not JSON (`NaN` is not JSON)"),
        (status = 401, body = Problem), (status = 403, body = Problem, description = "Needs the admin token"),
        (status = 404, body = Problem), (status = 413, body = Problem), (status = 415, body = Problem),
        (status = 422, body = Problem, description = "Invalid scans (pointer to the field), or the rod could not be used: \
            `errors[0].pointer` is the placement (`/placements/3`) or `/placements`, and the detail names the sensor")))]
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
    let sensors = state.store.list_sensors(&room_id).await?;
    let apply = create.apply;
    let problem = prepare(create, &sensors)?;
    let ids = problem.ids.clone();
    let settings = problem.settings.clone();
    // A few hundred sweeps of detection and a small dense solve: CPU work, off the async threads.
    let solved = tokio::task::spawn_blocking(move || {
        let result = calibration::calibrate(
            &problem.models,
            &problem.background,
            &problem.placements,
            &problem.settings,
        );
        (result, problem.scanned_by)
    })
    .await
    .map_err(|e| ApiError::Internal(format!("calibration task: {e}")))?;
    let (result, scanned_by) = solved;
    let result = result.map_err(|e| solver_problem(e, &ids, &scanned_by))?;

    let poses: BTreeMap<String, CalibratedPose> = ids
        .iter()
        .zip(&result.sensors)
        .map(|(id, s)| {
            let t = s.room_from_sensor.translation.vector;
            (
                id.clone(),
                CalibratedPose {
                    x: t.x,
                    y: t.y,
                    theta: s.room_from_sensor.rotation.angle(),
                    residual_m: s.residual_m,
                    placements_seen: s.placements_seen,
                },
            )
        })
        .collect();
    let calibration = Calibration {
        id: format!("cal_{}", random_hex(10)?),
        room_id: room_id.clone(),
        created_at: now_rfc3339(),
        applied: apply,
        rms_m: result.rms_m,
        poses,
        placements: result
            .placements
            .iter()
            .map(|p| Point { x: p.x, y: p.y })
            .collect(),
        inputs: problem_inputs(&ids, &scanned_by),
        settings,
    };
    let new_poses: Vec<(String, Pose)> = if apply {
        calibration
            .poses
            .iter()
            .map(|(id, p)| {
                let pose = Pose {
                    x: p.x,
                    y: p.y,
                    theta: p.theta,
                };
                (id.clone(), pose)
            })
            .collect()
    } else {
        Vec::new()
    };
    state
        .store
        .insert_calibration(&to_row(&calibration)?, &new_poses)
        .await?;
    state
        .sessions
        .apply_calibrated_poses(&room_id, &new_poses)
        .await;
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
    let rows = state.store.list_calibrations(&room_id).await?;
    let calibrations = rows
        .into_iter()
        .map(from_row)
        .collect::<ApiResult<Vec<_>>>()?;
    Ok(Json(CalibrationList { calibrations }))
}

/// The solver's input, built from a checked request.
struct Prepared {
    /// Sensor id per solver index, in the room's sensor order.
    ids: Vec<String>,
    /// Beam geometry per solver index.
    models: Vec<SensorModel>,
    /// Scans of the empty room.
    background: Vec<RodScan>,
    /// The rod placements, in request order.
    placements: Vec<Placement>,
    /// The request's settings or the defaults.
    settings: CalibrationSettings,
    /// Which sensors scanned what, for messages and the summary.
    scanned_by: Scanned,
}

/// What the request held, for error messages and the stored summary.
struct Scanned {
    /// Per placement, the solver indices of the sensors with scans in it (ascending).
    sensors: Vec<Vec<usize>>,
    /// Scans of the empty room.
    background_scans: usize,
    /// Per placement, as stored and listed.
    summary: Vec<PlacementSummary>,
}

/// Checks the request against the room's sensors and converts it; every problem found
/// is reported at once, with a pointer.
fn prepare(create: CalibrationCreate, sensors: &[Sensor]) -> ApiResult<Prepared> {
    let mut errors = Errors::default();
    let settings = create.settings.unwrap_or_default();
    for e in settings.validate().err().unwrap_or_default() {
        errors.push(e.pointer("/settings"), e.detail);
    }
    if create.background.is_empty() {
        errors.push(
            "/background",
            "must hold at least one scan of the empty room",
        );
    }
    if create.placements.len() < 2 {
        errors.push(
            "/placements",
            "must hold at least two placements of the rod",
        );
    } else if create.placements.len() > MAX_PLACEMENTS {
        errors.push(
            "/placements",
            format!("at most {MAX_PLACEMENTS} placements"),
        );
    }

    // The room's sensors by id, with their models; the calibrated ones are those the body names.
    let room: HashMap<&str, (usize, Option<SensorModel>)> = sensors
        .iter()
        .enumerate()
        .map(|(i, r)| (r.sensor_id.as_str(), (i, r.sensor_model())))
        .collect();
    let mut used = vec![false; sensors.len()];
    let mut check = |scan: &RawScan, at: &str, errors: &mut Errors| -> Option<usize> {
        let Some((i, model)) = room.get(scan.sensor_id.as_str()) else {
            errors.push(
                format!("{at}/sensor_id"),
                format!("sensor `{}` is not registered in the room", scan.sensor_id),
            );
            return None;
        };
        let Some(model) = model else {
            errors.push(
                format!("{at}/sensor_id"),
                format!("sensor `{}` has an unusable beam geometry", scan.sensor_id),
            );
            return None;
        };
        if scan.ranges.len() != model.beam_count {
            errors.push(
                format!("{at}/ranges"),
                format!(
                    "has {} values; sensor `{}` has {} beams",
                    scan.ranges.len(),
                    scan.sensor_id,
                    model.beam_count
                ),
            );
            return None;
        }
        if let Some(j) = scan
            .ranges
            .iter()
            .position(|r| r.is_some_and(|r| !r.is_finite()))
        {
            errors.push(
                format!("{at}/ranges/{j}"),
                "must be a finite number or null",
            );
            return None;
        }
        used[*i] = true;
        Some(*i)
    };

    // Room indices first; they become solver indices once the used sensors are known.
    let background: Vec<Indexed> = create
        .background
        .into_iter()
        .enumerate()
        .filter_map(|(k, scan)| {
            let i = check(&scan, &format!("/background/{k}"), &mut errors)?;
            Some((i, ranges_of(scan)))
        })
        .collect();
    let mut placements: Vec<(Option<Point2<f64>>, Vec<Indexed>)> = Vec::new();
    let mut summary = Vec::new();
    for (j, placement) in create.placements.into_iter().enumerate() {
        if let Some(p) = placement.position {
            for (name, v) in [("x", p.x), ("y", p.y)] {
                if !(v.is_finite() && v.abs() <= 1.0e5) {
                    errors.push(
                        format!("/placements/{j}/position/{name}"),
                        "must be a finite number of metres",
                    );
                }
            }
        }
        if placement.scans.is_empty() {
            errors.push(
                format!("/placements/{j}/scans"),
                "must hold at least one scan of the rod",
            );
        }
        summary.push(PlacementSummary {
            scans: placement.scans.len(),
            position: placement.position,
        });
        let scans = placement
            .scans
            .into_iter()
            .enumerate()
            .filter_map(|(k, scan)| {
                let i = check(&scan, &format!("/placements/{j}/scans/{k}"), &mut errors)?;
                Some((i, ranges_of(scan)))
            })
            .collect();
        placements.push((placement.position.map(|p| Point2::new(p.x, p.y)), scans));
    }
    if let Some(problem) = errors.into_problem() {
        return Err(problem);
    }

    let mut solver_index = vec![usize::MAX; sensors.len()];
    let mut ids = Vec::new();
    let mut models = Vec::new();
    for (i, row) in sensors.iter().enumerate() {
        if let (true, Some(model)) = (used[i], row.sensor_model()) {
            solver_index[i] = ids.len();
            ids.push(row.sensor_id.clone());
            models.push(model);
        }
    }
    let background_scans = background.len();
    let background = background
        .into_iter()
        .map(|(i, ranges)| RodScan {
            sensor: solver_index[i],
            ranges,
        })
        .collect();
    let mut scanned = Vec::with_capacity(placements.len());
    let placements = placements
        .into_iter()
        .map(|(position, scans)| {
            let mut by: Vec<usize> = scans.iter().map(|(i, _)| solver_index[*i]).collect();
            by.sort_unstable();
            by.dedup();
            scanned.push(by);
            Placement {
                position,
                scans: scans
                    .into_iter()
                    .map(|(i, ranges)| RodScan {
                        sensor: solver_index[i],
                        ranges,
                    })
                    .collect(),
            }
        })
        .collect();
    Ok(Prepared {
        ids,
        models,
        background,
        placements,
        settings,
        scanned_by: Scanned {
            sensors: scanned,
            background_scans,
            summary,
        },
    })
}

/// A checked scan: the room index of its sensor and its ranges (NaN = no return).
type Indexed = (usize, Vec<f32>);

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
    let outcome = body::parse_json::<CalibrationCreate>(data)
        .and_then(|create| prepare(create, &sensors).map(|_| ()));
    body::fuzz_check_outcome(data, outcome);
}

fn ranges_of(scan: RawScan) -> Vec<f32> {
    scan.ranges
        .into_iter()
        .map(|r| r.unwrap_or(f32::NAN))
        .collect()
}

/// Field errors collected while checking a request, at most [`MAX_FIELD_ERRORS`].
#[derive(Default)]
struct Errors {
    /// The first problems found.
    list: Vec<FieldError>,
    /// Every problem found, listed or not.
    total: usize,
}

impl Errors {
    fn push(&mut self, pointer: impl Into<String>, detail: impl Into<String>) {
        self.total += 1;
        if self.list.len() < MAX_FIELD_ERRORS {
            self.list.push(FieldError {
                pointer: pointer.into(),
                detail: detail.into(),
            });
        }
    }

    fn into_problem(self) -> Option<ApiError> {
        if self.total == 0 {
            return None;
        }
        let shown = if self.total > self.list.len() {
            format!(" (the first {} are listed)", self.list.len())
        } else {
            String::new()
        };
        Some(ApiError::Invalid(
            format!(
                "{} problem(s) in the calibration request{shown}",
                self.total
            ),
            self.list,
        ))
    }
}

/// A solver error as a 422 that names sensor ids and points at the placement.
fn solver_problem(error: CalibrationError, ids: &[String], scanned: &Scanned) -> ApiError {
    let id = |s: usize| ids.get(s).map_or_else(|| format!("#{s}"), Clone::clone);
    let (pointer, detail) = match &error {
        CalibrationError::NoBackground { sensor } => (
            "/background".to_string(),
            format!(
                "sensor {} has no background scan of the empty room",
                id(*sensor)
            ),
        ),
        CalibrationError::RodNotFound { sensor, placement } => {
            let tried: Vec<String> = scanned
                .sensors
                .get(*placement)
                .map(|by| by.iter().map(|&s| id(s)).collect())
                .unwrap_or_else(|| vec![id(*sensor)]);
            let others = if tried.len() > 1 {
                format!(" (nor by {})", tried[1..].join(", "))
            } else {
                String::new()
            };
            (
                format!("/placements/{placement}"),
                format!(
                    "rod not found by sensor {}{others} in placement {placement}: is the rod \
                     standing there and clear of furniture and people?",
                    tried.first().cloned().unwrap_or_else(|| id(*sensor))
                ),
            )
        }
        CalibrationError::TooFewPlacements { sensor, seen } => (
            "/placements".to_string(),
            format!(
                "sensor {} found the rod in {seen} placement(s); at least two are needed: \
                 stand the rod where this sensor sees it",
                id(*sensor)
            ),
        ),
        CalibrationError::Degenerate { detail } => (
            "/placements".to_string(),
            format!(
                "degenerate calibration geometry: {}",
                name_sensors(detail, ids)
            ),
        ),
        CalibrationError::BadInput { detail } => (
            String::new(),
            format!("bad calibration input: {}", name_sensors(detail, ids)),
        ),
    };
    ApiError::Invalid(detail.clone(), vec![FieldError { pointer, detail }])
}

/// Replaces the solver's `sensor <index>` with `sensor <id>` in a message.
fn name_sensors(text: &str, ids: &[String]) -> String {
    const WORD: &str = "sensor ";
    let mut out = String::with_capacity(text.len());
    let mut rest = text;
    while let Some(at) = rest.find(WORD) {
        let (before, after) = rest.split_at(at + WORD.len());
        out.push_str(before);
        let digits = after.bytes().take_while(u8::is_ascii_digit).count();
        match after[..digits]
            .parse::<usize>()
            .ok()
            .and_then(|s| ids.get(s))
        {
            Some(id) => out.push_str(id),
            None => out.push_str(&after[..digits]),
        }
        rest = &after[digits..];
    }
    out.push_str(rest);
    out
}

fn problem_inputs(ids: &[String], scanned: &Scanned) -> CalibrationInputs {
    CalibrationInputs {
        frame: if scanned.summary.iter().any(|p| p.position.is_some()) {
            "room".into()
        } else {
            "placements".into()
        },
        sensors: ids.to_vec(),
        background_scans: scanned.background_scans,
        placements: scanned.summary.clone(),
    }
}

fn to_json<T: Serialize>(value: &T) -> ApiResult<String> {
    serde_json::to_string(value).map_err(|e| ApiError::Internal(format!("calibration JSON: {e}")))
}

fn from_json<T: serde::de::DeserializeOwned>(id: &str, json: &str) -> ApiResult<T> {
    serde_json::from_str(json)
        .map_err(|e| ApiError::Internal(format!("stored calibration {id} is corrupt: {e}")))
}

fn to_row(c: &Calibration) -> ApiResult<CalibrationRow> {
    Ok(CalibrationRow {
        id: c.id.clone(),
        room_id: c.room_id.clone(),
        created_at: c.created_at.clone(),
        applied: c.applied,
        rms_m: c.rms_m,
        inputs_json: to_json(&c.inputs)?,
        settings_json: to_json(&c.settings)?,
        poses_json: to_json(&c.poses)?,
        placements_json: to_json(&c.placements)?,
    })
}

fn from_row(r: CalibrationRow) -> ApiResult<Calibration> {
    Ok(Calibration {
        inputs: from_json(&r.id, &r.inputs_json)?,
        settings: from_json(&r.id, &r.settings_json)?,
        poses: from_json(&r.id, &r.poses_json)?,
        placements: from_json(&r.id, &r.placements_json)?,
        id: r.id,
        room_id: r.room_id,
        created_at: r.created_at,
        applied: r.applied,
        rms_m: r.rms_m,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn solver_indices_become_sensor_ids() {
        let ids = vec!["lrf-a".to_string(), "lrf-b".to_string()];
        assert_eq!(
            name_sensors(
                "sensor 1 sees placements [0] but sensor 0 and the sensors do not; sensor 7",
                &ids
            ),
            "sensor lrf-b sees placements [0] but sensor lrf-a and the sensors do not; sensor 7"
        );
        assert_eq!(name_sensors("sensor ", &ids), "sensor ");
    }

    #[test]
    fn a_bad_setting_points_at_its_field() {
        let settings = CalibrationSettings {
            rod_radius_m: f64::NAN,
            ..CalibrationSettings::default()
        };
        let errors = settings.validate().expect_err("NaN radius is refused");
        let pointers: Vec<String> = errors.iter().map(|e| e.pointer("/settings")).collect();
        assert_eq!(pointers, vec!["/settings/rod_radius_m"]);
    }
}
