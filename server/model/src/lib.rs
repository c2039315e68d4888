//! # lidarspace-model: the service's own types
//!
//! The values the service, its CLI clients and sensor gateways exchange and store,
//! each written once: a sensor's [`Pose`] in the room and its [`Sensor`] spec (with
//! the core [`SensorModel`] it stands for), a [`Room`], a session's [`SessionState`],
//! the scan batch and its two codecs ([`wire`]), the messages of the live
//! stream ([`live::LiveMessage`]), a room's [`Zone`] versions, a rod [`calibration`]'s
//! request and result, and the [`FieldError`] a refused request points at. Pure data and
//! codecs: no I/O, no async, no server framework, so a gateway can depend on it alone.
//!
//! Where these values travel is told once, in the Architecture section of the
//! repository's README.

pub mod calibration;
pub mod live;
pub mod wire;
pub mod zone;

pub use zone::Zone;

use lidarspace_core::mapping::Segment;
use lidarspace_core::sensor::SensorModel;
use nalgebra::{Isometry2, Point2};
use serde::{Deserialize, Serialize};

/// One invalid field of a request.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct FieldError {
    /// JSON Pointer (RFC 6901) into the request body, e.g. `/scans/3/ranges`.
    pub pointer: String,
    /// What is wrong with it.
    pub detail: String,
}

/// A sensor's pose in the room frame: metres, and radians counter-clockwise from +x.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Pose {
    pub x: f64,
    pub y: f64,
    pub theta: f64,
}

impl Pose {
    /// The transform taking a point in the sensor frame to the room frame.
    pub fn room_from_sensor(&self) -> Isometry2<f64> {
        lidarspace_core::sensor::pose(self.x, self.y, self.theta)
    }

    /// The pose a `room_from_sensor` transform stands for.
    pub fn from_room_from_sensor(room_from_sensor: &Isometry2<f64>) -> Pose {
        let t = room_from_sensor.translation.vector;
        Pose {
            x: t.x,
            y: t.y,
            theta: room_from_sensor.rotation.angle(),
        }
    }
}

/// Seconds between scans assumed when a sensor spec does not say (a 40 Hz UTM-30LX).
pub const DEFAULT_SCAN_TIME_S: f64 = 0.025;

/// A laser range finder in a room (ROS `sensor_msgs/LaserScan` geometry) and its pose.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Sensor {
    /// The sensor's id (set from the path; ignored in a request body).
    #[serde(default)]
    #[cfg_attr(feature = "openapi", schema(read_only))]
    pub sensor_id: String,
    /// Model name, e.g. `UTM-30LX`.
    #[serde(default)]
    pub model: Option<String>,
    /// Angle of beam 0, radians.
    pub angle_min: f64,
    /// Angle of the last beam, radians.
    pub angle_max: f64,
    /// Angle between beams, radians.
    pub angle_increment: f64,
    /// Time between beams, seconds.
    #[serde(default)]
    pub time_increment: Option<f64>,
    /// Time between scans, seconds.
    #[serde(default)]
    pub scan_time: Option<f64>,
    /// Shortest valid range, metres.
    pub range_min: f64,
    /// Longest valid range, metres.
    pub range_max: f64,
    /// Pose of the sensor in the room frame.
    pub pose: Pose,
}

impl Sensor {
    /// The core sensor model of this spec, when its geometry gives a beam count.
    pub fn sensor_model(&self) -> Option<SensorModel> {
        let beam_count =
            SensorModel::beam_count_for(self.angle_min, self.angle_max, self.angle_increment)?;
        Some(SensorModel {
            angle_min: self.angle_min,
            angle_increment: self.angle_increment,
            beam_count,
            time_increment: self.time_increment.unwrap_or(0.0),
            scan_time: self.scan_time.unwrap_or(DEFAULT_SCAN_TIME_S),
            range_min: self.range_min,
            range_max: self.range_max,
        })
    }
}

/// A room.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Room {
    pub id: String,
    pub name: String,
    /// Extent along +x, metres.
    pub width_m: f64,
    /// Extent along +y, metres.
    pub depth_m: f64,
    /// RFC 3339.
    pub created_at: String,
}

/// A session's line map at one scan time, with the static points it was fitted to.
#[derive(Clone, Debug, PartialEq)]
pub struct MapSnapshot {
    /// Scan time of the newest scan in the map, seconds since the Unix epoch.
    pub stamp: f64,
    pub segments: Vec<Segment>,
    /// Room frame, metres (the input of the k-means map).
    pub static_points: Vec<Point2<f64>>,
}

/// Whether a session takes scans.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "lowercase")]
pub enum SessionState {
    /// Takes scans; at most one per room.
    Open,
    /// Closed: every accepted scan is processed and its results stored.
    Closed,
}

impl SessionState {
    /// The state as stored and sent: `open` or `closed`.
    pub fn as_str(self) -> &'static str {
        match self {
            SessionState::Open => "open",
            SessionState::Closed => "closed",
        }
    }

    /// Reads a stored state; `None` for any other text.
    pub fn parse(text: &str) -> Option<SessionState> {
        match text {
            "open" => Some(SessionState::Open),
            "closed" => Some(SessionState::Closed),
            _ => None,
        }
    }
}

impl std::fmt::Display for SessionState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pose_round_trips_through_its_isometry() {
        let pose = Pose {
            x: 1.5,
            y: -2.0,
            theta: 0.75,
        };
        let room_from_sensor = pose.room_from_sensor();
        let point = room_from_sensor * nalgebra::Point2::new(1.0, 0.0);
        assert!((point.x - (1.5 + 0.75f64.cos())).abs() < 1e-12);
        assert!((point.y - (-2.0 + 0.75f64.sin())).abs() < 1e-12);
        let back = Pose::from_room_from_sensor(&room_from_sensor);
        assert!((back.x - pose.x).abs() < 1e-12 && (back.theta - pose.theta).abs() < 1e-12);
    }

    #[test]
    fn a_sensor_spec_gives_its_model_with_defaults() {
        let sensor = Sensor {
            sensor_id: "lrf-a".into(),
            model: None,
            angle_min: -1.0,
            angle_max: 1.0,
            angle_increment: 0.5,
            time_increment: None,
            scan_time: None,
            range_min: 0.1,
            range_max: 30.0,
            pose: Pose {
                x: 0.0,
                y: 0.0,
                theta: 0.0,
            },
        };
        let model = sensor.sensor_model().expect("sound geometry");
        assert_eq!(model.beam_count, 5);
        assert_eq!(model.scan_time, DEFAULT_SCAN_TIME_S);
        assert_eq!(model.time_increment, 0.0);
        let bad = Sensor {
            angle_increment: f64::NAN,
            ..sensor
        };
        assert_eq!(bad.sensor_model(), None);
    }

    #[test]
    fn session_states_read_back_from_their_text() {
        for state in [SessionState::Open, SessionState::Closed] {
            assert_eq!(SessionState::parse(state.as_str()), Some(state));
            assert_eq!(
                serde_json::to_string(&state).expect("serialises"),
                format!("\"{state}\"")
            );
        }
        assert_eq!(SessionState::parse("closing"), None);
    }
}
