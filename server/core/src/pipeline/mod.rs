//! People localization for one room: scans in, fused frames of tracked people out.
//!
//! Interim: until the stages land, the pipeline only puts each scan's returns
//! into the room frame and emits no people.

use nalgebra::Point2;
use serde::{Deserialize, Serialize};

use crate::sensor::{Scan, Sensor, point_in_sensor};

/// Every tunable of the pipeline, with defaults for UTM-30LX rooms. Stored per room.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct Settings {
    /// Longest a frame waits for a silent sensor, seconds of scan time.
    pub fusion_lag_s: f64,
}

impl Default for Settings {
    fn default() -> Self {
        Self { fusion_lag_s: 0.25 }
    }
}

/// A setting that is out of range: the field's name and why.
#[derive(Clone, Debug, PartialEq)]
pub struct SettingError {
    pub field: &'static str,
    pub detail: String,
}

impl Settings {
    /// Checks every field; returns all problems at once.
    pub fn validate(&self) -> Result<(), Vec<SettingError>> {
        let mut errors = Vec::new();
        if !(self.fusion_lag_s.is_finite() && self.fusion_lag_s > 0.0 && self.fusion_lag_s <= 10.0)
        {
            errors.push(SettingError {
                field: "fusion_lag_s",
                detail: "must be in (0, 10] seconds".into(),
            });
        }
        if errors.is_empty() {
            Ok(())
        } else {
            Err(errors)
        }
    }
}

/// One tracked person in a fused frame (room frame, metres and metres per second).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Person {
    pub track_id: u64,
    pub x: f64,
    pub y: f64,
    pub vx: f64,
    pub vy: f64,
}

/// The people of the room at one instant of scan time.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Frame {
    /// Scan time of the frame, seconds since the Unix epoch.
    pub stamp: f64,
    pub people: Vec<Person>,
}

/// What one scan produced.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ScanOutput {
    /// Frames completed by this scan, oldest first.
    pub frames: Vec<Frame>,
    /// The scan's foreground returns in the room frame.
    pub foreground: Vec<Point2<f64>>,
}

/// The whole pipeline of one room.
pub struct RoomPipeline {
    sensors: Vec<Sensor>,
    settings: Settings,
}

impl RoomPipeline {
    pub fn new(sensors: Vec<Sensor>, settings: Settings) -> Self {
        Self { sensors, settings }
    }

    pub fn sensors(&self) -> &[Sensor] {
        &self.sensors
    }

    pub fn settings(&self) -> &Settings {
        &self.settings
    }

    /// Replaces a sensor's registered pose (after a calibration); used from its next scan.
    pub fn set_room_from_sensor(
        &mut self,
        sensor: usize,
        room_from_sensor: nalgebra::Isometry2<f64>,
    ) {
        if let Some(s) = self.sensors.get_mut(sensor) {
            s.room_from_sensor = room_from_sensor;
        }
    }

    /// Feeds one scan; each sensor's scans must come in stamp order.
    pub fn process(&mut self, scan: &Scan) -> ScanOutput {
        ScanOutput {
            frames: Vec::new(),
            foreground: self.points_in_room(scan),
        }
    }

    /// Emits every frame still waiting (at session close).
    pub fn finish(&mut self) -> Vec<Frame> {
        Vec::new()
    }

    /// All returns of a scan in the room frame.
    pub fn points_in_room(&self, scan: &Scan) -> Vec<Point2<f64>> {
        let Some(sensor) = self.sensors.get(scan.sensor) else {
            return Vec::new();
        };
        let room_from_sensor = scan.room_from_sensor.unwrap_or(sensor.room_from_sensor);
        scan.ranges
            .iter()
            .enumerate()
            .filter(|(_, r)| sensor.model.is_return(**r))
            .map(|(i, r)| room_from_sensor * point_in_sensor(&sensor.model, i, *r as f64))
            .collect()
    }
}
