//! Sensor-pose calibration with a slender rod or from the static scene: the request
//! and the stored result (`POST /api/v1/rooms/{room_id}/calibrations`).

use std::collections::BTreeMap;

use lidarspace_core::calibration::CalibrationSettings;
use serde::{Deserialize, Serialize};

/// Most placements in one calibration: the solve is dense in the placements, and the
/// method needs a handful (the paper uses five).
pub const MAX_PLACEMENTS: usize = 100;

/// One sweep of one sensor, as recorded for calibration.
#[derive(Debug, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct RawScan {
    /// A sensor registered in the room.
    pub sensor_id: String,
    /// Metres, one per beam; `null`, 0 and values outside `[range_min, range_max]` mean no return.
    #[serde(deserialize_with = "crate::wire::beams_f32")]
    pub ranges: Vec<Option<f32>>,
}

/// A point in the room frame, metres.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Point {
    /// Metres along +x.
    pub x: f64,
    /// Metres along +y.
    pub y: f64,
}

/// The rod standing at one spot, and the scans taken of it.
#[derive(Debug, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct PlacementIn {
    /// The rod's centre in the room frame, when measured; omitted = solved with the poses.
    #[serde(default)]
    pub position: Option<Point>,
    /// Scans of the rod at this spot: any number per sensor (ten is plenty).
    pub scans: Vec<RawScan>,
}

/// How a calibration finds the poses.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum CalibrationMethod {
    /// The rod placements alone (the reference method).
    #[default]
    Rod,
    /// The static room alone: the sensors' backgrounds registered to each other (no
    /// placements), from the registered poses as the initial guess (within ~10 cm / 3°).
    /// The first calibrated sensor (in the room's order) keeps its registered pose: the
    /// scene fixes where the sensors are relative to it, not where the room's origin is.
    Scene,
    /// The rod solve, then the scene registration from its poses with the first
    /// calibrated sensor held at its rod pose (the rod fixes the frame).
    Combined,
}

/// A calibration request.
#[derive(Debug, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct CalibrationCreate {
    /// Scans of the empty room (no rod), at least one per calibrated sensor.
    pub background: Vec<RawScan>,
    /// Two or more rod placements (at most 100); none with method `scene`. With known
    /// positions they anchor the room frame (give two or more, or none); with none,
    /// placement 0 is the origin and placement 1 lies on the +x axis.
    #[serde(default)]
    pub placements: Vec<PlacementIn>,
    /// `rod` (default), `scene` or `combined`.
    #[serde(default)]
    pub method: CalibrationMethod,
    /// Replace the calibrated sensors' poses with the result (old poses stay in the history).
    #[serde(default)]
    pub apply: bool,
    /// Rod detection and solve tunables; defaults for the paper's 1.6 cm rod.
    #[serde(default)]
    pub settings: Option<CalibrationSettings>,
}

/// The solved pose of one sensor.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct CalibratedPose {
    /// Metres, in the frame named by the calibration's `inputs.frame`.
    pub x: f64,
    /// Metres, same frame.
    pub y: f64,
    /// Radians counter-clockwise from +x, in (−π, π].
    pub theta: f64,
    /// RMS distance between this sensor's rod sightings and the solved spots (method
    /// `rod`), or of its scene point pairs to their lines (`scene`, `combined`), metres.
    pub residual_m: f64,
    /// Placements in which this sensor found the rod (0 with method `scene`).
    pub placements_seen: usize,
    /// Point pairs this sensor took part in during scene registration (`scene`, `combined`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scene_pairs: Option<usize>,
}

/// What one placement of the request held.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct PlacementSummary {
    /// Scans in the placement, over every sensor.
    pub scans: usize,
    /// The known position as given; `null` when it was solved.
    pub position: Option<Point>,
}

/// What a calibration was computed from.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct CalibrationInputs {
    /// The method used (`rod` for calibrations stored before methods existed).
    #[serde(default)]
    pub method: CalibrationMethod,
    /// `room` when known positions (or, with method `scene`, the first sensor's registered
    /// pose) anchored the result in the room frame; `placements` when none were known
    /// (placement 0 at the origin, placement 1 on the +x axis).
    pub frame: String,
    /// The calibrated sensors (those with scans in the request).
    pub sensors: Vec<String>,
    /// Scans of the empty room, over every sensor.
    pub background_scans: usize,
    /// One entry per placement, in request order.
    pub placements: Vec<PlacementSummary>,
}

/// A stored calibration: its inputs' summary and its result.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Calibration {
    /// `cal_` and 20 hex digits.
    pub id: String,
    /// The room whose sensors were calibrated.
    pub room_id: String,
    /// RFC 3339.
    pub created_at: String,
    /// Whether the poses were written to the room's sensors.
    pub applied: bool,
    /// RMS over every rod sighting of its distance to the solved spot (scene: over every
    /// point pair of its distance to the line), metres.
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
