//! Foreground returns into the room frame, each with its own time.
//!
//! Beam `i` is measured at `stamp + i * time_increment`; the point keeps that
//! time so fusion can compensate a person's motion within the sweep. The pose
//! is the scan's own `room_from_sensor` when it has one (a moving sensor), else
//! the registered one. Beam directions are precomputed once per sensor.

use nalgebra::Isometry2;
use serde::{Deserialize, Serialize};

use crate::sensor::SensorModel;

/// One foreground return in the room frame.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ForegroundPoint {
    /// Room x, metres.
    pub x: f64,
    /// Room y, metres.
    pub y: f64,
    /// Time the beam was measured, seconds (scan time).
    pub t: f64,
    /// Unit direction of the beam in the room frame (sensor → point), x.
    pub ray_x: f64,
    /// Unit direction of the beam in the room frame, y.
    pub ray_y: f64,
    /// Index of the sensor that measured it.
    pub sensor: usize,
}

/// Precomputed beam directions of one sensor model.
#[derive(Clone, Debug)]
pub struct BeamDirections {
    /// cos of each beam angle in the sensor frame.
    cos: Vec<f64>,
    /// sin of each beam angle in the sensor frame.
    sin: Vec<f64>,
}

impl BeamDirections {
    /// Tables for every beam of `model`.
    pub fn new(model: &SensorModel) -> Self {
        let (cos, sin) = (0..model.beam_count)
            .map(|i| {
                let a = model.beam_angle(i);
                (a.cos(), a.sin())
            })
            .unzip();
        Self { cos, sin }
    }

    /// Room point and unit ray of beam `i` at `range`.
    #[inline]
    pub fn point(
        &self,
        room_from_sensor: &Isometry2<f64>,
        i: usize,
        range: f64,
    ) -> Option<(f64, f64, f64, f64)> {
        let (c, s) = (*self.cos.get(i)?, *self.sin.get(i)?);
        let rot = room_from_sensor.rotation;
        let (rc, rs) = (rot.cos_angle(), rot.sin_angle());
        let ray_x = rc * c - rs * s;
        let ray_y = rs * c + rc * s;
        let origin = room_from_sensor.translation.vector;
        Some((
            origin.x + range * ray_x,
            origin.y + range * ray_y,
            ray_x,
            ray_y,
        ))
    }
}

/// Whether beam `i` has a neighbouring beam whose range differs by at most
/// `within_m`: a lone return (a mixed pixel at a depth edge) has none.
#[inline]
pub fn has_close_neighbour(ranges: &[f32], i: usize, within_m: f32) -> bool {
    let Some(&r) = ranges.get(i) else {
        return false;
    };
    let close = |j: usize| ranges.get(j).is_some_and(|&n| (n - r).abs() <= within_m);
    (i > 0 && close(i - 1)) || close(i + 1)
}

/// Appends the foreground beams (`is_foreground(i, range)`) of one scan to `out`.
#[allow(clippy::too_many_arguments)]
pub fn extract(
    model: &SensorModel,
    directions: &BeamDirections,
    room_from_sensor: &Isometry2<f64>,
    sensor: usize,
    stamp: f64,
    ranges: &[f32],
    mut is_foreground: impl FnMut(usize, f32) -> bool,
    out: &mut Vec<ForegroundPoint>,
) {
    for (i, &r) in ranges.iter().enumerate() {
        if !is_foreground(i, r) {
            continue;
        }
        if let Some((x, y, ray_x, ray_y)) = directions.point(room_from_sensor, i, r as f64) {
            out.push(ForegroundPoint {
                x,
                y,
                t: stamp + i as f64 * model.time_increment,
                ray_x,
                ray_y,
                sensor,
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lone_returns_have_no_close_neighbour() {
        let ranges = [4.0, 2.0, 2.01, 4.0, 3.0, 4.0, f32::NAN];
        assert!(has_close_neighbour(&ranges, 1, 0.05));
        assert!(has_close_neighbour(&ranges, 2, 0.05));
        assert!(!has_close_neighbour(&ranges, 4, 0.05));
        assert!(!has_close_neighbour(&ranges, 6, 0.05));
        assert!(!has_close_neighbour(&ranges, 9, 0.05));
    }
    use crate::sensor::{point_in_sensor, pose};

    #[test]
    fn points_match_the_sensor_model_and_carry_beam_times() {
        let model = SensorModel::utm30lx();
        let directions = BeamDirections::new(&model);
        let room_from_sensor = pose(1.0, 2.0, 0.7);
        let mut ranges = vec![f32::NAN; model.beam_count];
        ranges[100] = 2.0;
        ranges[900] = 3.5;
        let mut out = Vec::new();
        extract(
            &model,
            &directions,
            &room_from_sensor,
            2,
            10.0,
            &ranges,
            |_, r| r.is_finite(),
            &mut out,
        );
        assert_eq!(out.len(), 2);
        let expected = room_from_sensor * point_in_sensor(&model, 900, 3.5);
        assert!((out[1].x - expected.x).abs() < 1e-5 && (out[1].y - expected.y).abs() < 1e-5);
        assert!((out[1].t - (10.0 + 900.0 * model.time_increment)).abs() < 1e-12);
        let origin = room_from_sensor.translation.vector;
        let ray = ((out[1].x - origin.x) / 3.5, (out[1].y - origin.y) / 3.5);
        assert!((ray.0 - out[1].ray_x).abs() < 1e-6 && (ray.1 - out[1].ray_y).abs() < 1e-6);
        assert_eq!(out[0].sensor, 2);
    }
}
