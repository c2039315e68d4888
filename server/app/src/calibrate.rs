//! Calibration of a room's sensors, the operation behind
//! `POST /api/v1/rooms/{room_id}/calibrations`: by rod (the reference), by scene
//! ([`lidarspace_core::calibration::scene`]: the backgrounds registered to each other
//! from the registered poses, the first calibrated sensor the gauge), or combined (rod,
//! then scene from the rod's poses with the first sensor at its rod pose).
//!
//! The request's sensor ids are mapped to the room's registered sensors and checked
//! (every problem reported with a JSON Pointer), then handed to
//! [`lidarspace_core::calibration::calibrate`] off the async threads. The solver's
//! errors, which speak of sensor and placement indices, come back naming the sensor ids
//! and pointing at the placement. Only sensors that appear in the request take part;
//! the room's other sensors keep their poses. The result is stored, and with `apply`
//! written to the sensors and handed to the room's open session.

use std::collections::{BTreeMap, HashMap};

use lidarspace_core::calibration::scene::{self, SceneError, SceneSettings};
use lidarspace_core::calibration::{
    self, CalibrationError, CalibrationSettings, Placement, RodScan,
};
use lidarspace_core::sensor::SensorModel;
use lidarspace_model::calibration::{
    CalibratedPose, Calibration, CalibrationCreate, CalibrationInputs, CalibrationMethod,
    MAX_PLACEMENTS, PlacementSummary, Point, RawScan,
};
use lidarspace_model::{FieldError, Pose, Sensor};
use nalgebra::{Isometry2, Point2};

use crate::session::Sessions;
use crate::store::{StoreError, now_rfc3339};

/// Most field errors listed in one refusal, so a body of thousands of bad scans gets a short answer.
const MAX_FIELD_ERRORS: usize = 100;

/// Why a calibration was not made.
#[derive(Debug)]
pub enum CalibrateError {
    /// The request does not fit the room's sensors, or the rod could not be used: a
    /// summary and every problem found, each with its JSON Pointer.
    Invalid(String, Vec<FieldError>),
    Store(StoreError),
    /// The solver's task failed, or no random id could be made.
    Internal(String),
}

impl From<StoreError> for CalibrateError {
    fn from(e: StoreError) -> Self {
        CalibrateError::Store(e)
    }
}

/// Checks `create` against the room's sensors, solves, stores the calibration and, with
/// `apply`, writes the poses to the sensors and the room's open session.
pub async fn calibrate_room(
    sessions: &Sessions,
    room_id: &str,
    create: CalibrationCreate,
) -> Result<Calibration, CalibrateError> {
    let store = sessions.store();
    let sensors = store.list_sensors(room_id).await?;
    let apply = create.apply;
    let method = create.method;
    let problem = prepare(create, &sensors)?;
    let ids = problem.ids.clone();
    let settings = problem.settings.clone();
    // A few hundred sweeps of detection and a small dense solve: CPU work, off the async threads.
    let solved = tokio::task::spawn_blocking(move || {
        let result = solve(&problem);
        (result, problem.scanned_by, problem.first_background)
    })
    .await
    .map_err(|e| CalibrateError::Internal(format!("calibration task: {e}")))?;
    let (result, scanned_by, first_background) = solved;
    let result = result.map_err(|e| match e {
        Failure::Rod(e) => solver_problem(e, &ids, &scanned_by),
        Failure::Scene(e) => scene_problem(e, &ids, &first_background),
    })?;

    let poses: BTreeMap<String, CalibratedPose> = ids
        .iter()
        .zip(&result.sensors)
        .map(|(id, s)| {
            let pose = Pose::from_room_from_sensor(&s.room_from_sensor);
            (
                id.clone(),
                CalibratedPose {
                    x: pose.x,
                    y: pose.y,
                    theta: pose.theta,
                    residual_m: s.residual_m,
                    placements_seen: s.placements_seen,
                    scene_pairs: s.scene_pairs,
                },
            )
        })
        .collect();
    let id =
        crate::ids::random_hex(10).map_err(|e| CalibrateError::Internal(format!("random: {e}")))?;
    let calibration = Calibration {
        id: format!("cal_{id}"),
        room_id: room_id.to_string(),
        created_at: now_rfc3339(),
        applied: apply,
        rms_m: result.rms_m,
        poses,
        placements: result
            .placements
            .iter()
            .map(|p| Point { x: p.x, y: p.y })
            .collect(),
        inputs: problem_inputs(method, &ids, &scanned_by),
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
    store.insert_calibration(&calibration, &new_poses).await?;
    sessions.apply_calibrated_poses(room_id, &new_poses).await;
    Ok(calibration)
}

/// One sensor's solved pose, whatever the method.
struct SolvedSensor {
    room_from_sensor: Isometry2<f64>,
    residual_m: f64,
    placements_seen: usize,
    scene_pairs: Option<usize>,
}

/// A solved calibration, whatever the method.
struct Solved {
    sensors: Vec<SolvedSensor>,
    rms_m: f64,
    placements: Vec<Point2<f64>>,
}

/// Why a solve failed: the rod's or the scene's error.
enum Failure {
    Rod(CalibrationError),
    Scene(SceneError),
}

/// Runs the request's method (CPU work: call off the async threads).
fn solve(problem: &Prepared) -> Result<Solved, Failure> {
    let rod = || {
        calibration::calibrate(
            &problem.models,
            &problem.background,
            &problem.placements,
            &problem.settings,
        )
        .map_err(Failure::Rod)
    };
    let scene_from = |initial: &[Isometry2<f64>]| {
        let backgrounds: Vec<Vec<f32>> = problem
            .models
            .iter()
            .enumerate()
            .map(|(s, model)| {
                let scans: Vec<&[f32]> = problem
                    .background
                    .iter()
                    .filter(|b| b.sensor == s)
                    .map(|b| b.ranges.as_slice())
                    .collect();
                scene::background_from_scans(model, &scans)
            })
            .collect();
        scene::register_room(
            &problem.models,
            &backgrounds,
            initial,
            &SceneSettings::default(),
        )
        .map_err(Failure::Scene)
    };
    match problem.method {
        CalibrationMethod::Rod => {
            let r = rod()?;
            Ok(Solved {
                sensors: r
                    .sensors
                    .iter()
                    .map(|s| SolvedSensor {
                        room_from_sensor: s.room_from_sensor,
                        residual_m: s.residual_m,
                        placements_seen: s.placements_seen,
                        scene_pairs: None,
                    })
                    .collect(),
                rms_m: r.rms_m,
                placements: r.placements,
            })
        }
        CalibrationMethod::Scene => {
            let r = scene_from(&problem.initial)?;
            Ok(Solved {
                sensors: r
                    .poses
                    .iter()
                    .map(|p| SolvedSensor {
                        room_from_sensor: p.room_from_sensor,
                        residual_m: p.residual_m,
                        placements_seen: 0,
                        scene_pairs: Some(p.matches),
                    })
                    .collect(),
                rms_m: r.rms_m,
                placements: Vec::new(),
            })
        }
        CalibrationMethod::Combined => {
            let rod = rod()?;
            let initial: Vec<Isometry2<f64>> =
                rod.sensors.iter().map(|s| s.room_from_sensor).collect();
            let r = scene_from(&initial)?;
            Ok(Solved {
                sensors: r
                    .poses
                    .iter()
                    .zip(&rod.sensors)
                    .map(|(p, s)| SolvedSensor {
                        room_from_sensor: p.room_from_sensor,
                        residual_m: p.residual_m,
                        placements_seen: s.placements_seen,
                        scene_pairs: Some(p.matches),
                    })
                    .collect(),
                rms_m: r.rms_m,
                placements: rod.placements,
            })
        }
    }
}

/// The solver's input, built from a checked request.
pub struct Prepared {
    /// Rod, scene or both.
    method: CalibrationMethod,
    /// The registered pose per solver index (the scene's initial guess and gauge).
    initial: Vec<Isometry2<f64>>,
    /// Per solver index, the request index of its first background scan (for pointers).
    first_background: Vec<usize>,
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
pub fn prepare(create: CalibrationCreate, sensors: &[Sensor]) -> Result<Prepared, CalibrateError> {
    let mut errors = Errors::default();
    let method = create.method;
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
    if method == CalibrationMethod::Scene {
        if !create.placements.is_empty() {
            errors.push(
                "/placements",
                "must be empty with method `scene` (use `combined` for rod and scene)",
            );
        }
    } else if create.placements.len() < 2 {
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
    let background: Vec<(usize, Indexed)> = create
        .background
        .into_iter()
        .enumerate()
        .filter_map(|(k, scan)| {
            let i = check(&scan, &format!("/background/{k}"), &mut errors)?;
            Some((k, (i, ranges_of(scan))))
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
    let mut initial = Vec::new();
    for (i, row) in sensors.iter().enumerate() {
        if let (true, Some(model)) = (used[i], row.sensor_model()) {
            solver_index[i] = ids.len();
            ids.push(row.sensor_id.clone());
            models.push(model);
            initial.push(row.pose.room_from_sensor());
        }
    }
    let background_scans = background.len();
    let mut first_background = vec![usize::MAX; ids.len()];
    for (k, (i, _)) in &background {
        if let Some(first) = first_background.get_mut(solver_index[*i]) {
            *first = (*first).min(*k);
        }
    }
    let background = background
        .into_iter()
        .map(|(_, (i, ranges))| RodScan {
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
        method,
        initial,
        first_background,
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

    fn into_problem(self) -> Option<CalibrateError> {
        if self.total == 0 {
            return None;
        }
        let shown = if self.total > self.list.len() {
            format!(" (the first {} are listed)", self.list.len())
        } else {
            String::new()
        };
        Some(CalibrateError::Invalid(
            format!(
                "{} problem(s) in the calibration request{shown}",
                self.total
            ),
            self.list,
        ))
    }
}

/// A solver error as a 422 that names sensor ids and points at the placement.
fn solver_problem(error: CalibrationError, ids: &[String], scanned: &Scanned) -> CalibrateError {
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
    CalibrateError::Invalid(detail.clone(), vec![FieldError { pointer, detail }])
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

/// A scene registration error as a 422 pointing at the sensor's first background scan.
fn scene_problem(error: SceneError, ids: &[String], first_background: &[usize]) -> CalibrateError {
    let id = |s: usize| ids.get(s).map_or_else(|| format!("#{s}"), Clone::clone);
    let at = |s: usize| match first_background.get(s) {
        Some(&k) if k != usize::MAX => format!("/background/{k}"),
        _ => "/background".to_string(),
    };
    let (pointer, detail) = match &error {
        SceneError::BadInput { detail } => (
            "/background".to_string(),
            format!("bad scene calibration input: {}", name_sensors(detail, ids)),
        ),
        SceneError::TooFewPoints {
            sensor,
            points,
            needed,
        } => (
            at(*sensor),
            format!(
                "sensor {} sees {points} usable wall or furniture points in its background \
                 (at least {needed} needed): is the room empty and within its range?",
                id(*sensor)
            ),
        ),
        SceneError::NoOverlap {
            sensor,
            matches,
            needed,
        } => (
            at(*sensor),
            format!(
                "sensor {} shares {matches} surface point pairs with the other sensors' views \
                 (at least {needed} needed): its view does not overlap theirs, or its registered \
                 pose (the initial guess) is more than ~0.3 m / 5° off; use the rod",
                id(*sensor)
            ),
        ),
        SceneError::Unconstrained { sensor, detail } => (
            at(*sensor),
            format!(
                "the scene cannot constrain sensor {}: {detail}; use the rod",
                id(*sensor)
            ),
        ),
    };
    CalibrateError::Invalid(detail.clone(), vec![FieldError { pointer, detail }])
}

fn problem_inputs(
    method: CalibrationMethod,
    ids: &[String],
    scanned: &Scanned,
) -> CalibrationInputs {
    CalibrationInputs {
        method,
        frame: if method == CalibrationMethod::Scene
            || scanned.summary.iter().any(|p| p.position.is_some())
        {
            "room".into()
        } else {
            "placements".into()
        },
        sensors: ids.to_vec(),
        background_scans: scanned.background_scans,
        placements: scanned.summary.clone(),
    }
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
