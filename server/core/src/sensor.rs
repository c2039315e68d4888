//! The laser range finder model and the scan type every stage shares.

use nalgebra::{Isometry2, Point2};
use serde::{Deserialize, Serialize};

/// Geometry and limits of one 2-D laser range finder, as in ROS `sensor_msgs/LaserScan`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SensorModel {
    /// Angle of beam 0 in the sensor frame, radians (0 = forward, counter-clockwise positive).
    pub angle_min: f64,
    /// Angle between consecutive beams, radians.
    pub angle_increment: f64,
    /// Number of beams in one scan.
    pub beam_count: usize,
    /// Time between consecutive beams, seconds; beam `i` is measured at `stamp + i * time_increment`.
    pub time_increment: f64,
    /// Time between scans, seconds.
    pub scan_time: f64,
    /// Shortest valid range, metres.
    pub range_min: f64,
    /// Longest valid range, metres.
    pub range_max: f64,
}

impl SensorModel {
    /// Hokuyo UTM-30LX: 270°, 0.25° steps (1081 beams), 40 Hz, 0.1–30 m.
    pub fn utm30lx() -> Self {
        let angle_increment = 0.25_f64.to_radians();
        Self {
            angle_min: -135.0_f64.to_radians(),
            angle_increment,
            beam_count: 1081,
            // One revolution (360°) takes the 25 ms scan time; beams are 0.25° apart.
            time_increment: 0.025 / 1440.0,
            scan_time: 0.025,
            range_min: 0.1,
            range_max: 30.0,
        }
    }

    /// The beam count API.md derives from the angles: `round((max - min) / increment) + 1`.
    pub fn beam_count_for(angle_min: f64, angle_max: f64, angle_increment: f64) -> Option<usize> {
        let n = ((angle_max - angle_min) / angle_increment).round() + 1.0;
        (n.is_finite() && (1.0..=1.0e6).contains(&n)).then_some(n as usize)
    }

    /// Angle of beam `i` in the sensor frame, radians.
    pub fn beam_angle(&self, i: usize) -> f64 {
        self.angle_min + i as f64 * self.angle_increment
    }

    /// Whether a measured range is a return (finite and within the limits).
    pub fn is_return(&self, range: f32) -> bool {
        range.is_finite() && (range as f64) >= self.range_min && (range as f64) <= self.range_max
    }

    /// Standard deviation of one range measurement, metres. The UTM-30LX is
    /// specified at ±30 mm below 10 m and ±50 mm beyond; measured noise is
    /// smaller and grows with range (the paper's Figure 2), modelled linearly.
    pub fn range_sigma(&self, range: f64) -> f64 {
        0.004 + 0.002 * range
    }
}

/// A sensor registered in a room: its model and where it stands.
#[derive(Clone, Debug, PartialEq)]
pub struct Sensor {
    /// Client-chosen id, e.g. `lrf-a`.
    pub id: String,
    pub model: SensorModel,
    /// Pose of the sensor in the room frame; `room_from_sensor * point_in_sensor` is a room point.
    pub room_from_sensor: Isometry2<f64>,
}

/// One sweep of one sensor.
#[derive(Clone, Debug, PartialEq)]
pub struct Scan {
    /// Index of the sensor in the room's sensor list given to the pipeline.
    pub sensor: usize,
    /// Time of beam 0, seconds since the Unix epoch (scan time, never wall-clock time).
    pub stamp: f64,
    /// Ranges in metres, one per beam; NaN (or any value outside the limits) means no return.
    pub ranges: Vec<f32>,
    /// The sensor's pose at this scan when it moves (a robot); overrides the registered pose.
    pub room_from_sensor: Option<Isometry2<f64>>,
}

/// Converts beam `i` at `range` to a point in the sensor frame.
pub fn point_in_sensor(model: &SensorModel, i: usize, range: f64) -> Point2<f64> {
    let angle = model.beam_angle(i);
    Point2::new(range * angle.cos(), range * angle.sin())
}

/// Builds a `room_from_sensor` isometry from x, y (metres) and theta (radians).
pub fn pose(x: f64, y: f64, theta: f64) -> Isometry2<f64> {
    Isometry2::new(nalgebra::Vector2::new(x, y), theta)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utm30lx_has_1081_beams_over_270_degrees() {
        let m = SensorModel::utm30lx();
        assert_eq!(m.beam_count, 1081);
        let last = m.beam_angle(m.beam_count - 1);
        assert!((last - 135.0_f64.to_radians()).abs() < 1e-9);
        assert_eq!(
            SensorModel::beam_count_for(-2.356194, 2.356194, 0.00436332),
            Some(1081)
        );
    }

    #[test]
    fn room_from_sensor_maps_forward_beam() {
        let m = SensorModel::utm30lx();
        let room_from_sensor = pose(1.0, 2.0, std::f64::consts::FRAC_PI_2);
        // Beam 540 looks forward; forward is +y in the room for theta = 90°.
        let p = room_from_sensor * point_in_sensor(&m, 540, 2.0);
        assert!((p.x - 1.0).abs() < 1e-9 && (p.y - 4.0).abs() < 1e-9);
    }
}
