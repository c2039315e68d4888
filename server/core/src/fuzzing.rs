//! The bodies of the fuzz targets in `fuzz/`, here so that the saved corpus also runs as
//! an ordinary test on stable Rust (`tests/fuzz_corpus.rs`). Each function takes arbitrary
//! bytes and panics only when an invariant is broken: that is what the fuzzer looks for.

use nalgebra::{Isometry2, Point2};

use crate::calibration::{CalibrationSettings, Placement, RodScan, calibrate};
use crate::carmen;
use crate::mapping::{MapBuilder, MapSettings};
use crate::pipeline::cluster::Representative;
use crate::pipeline::ellipse;
use crate::pipeline::{RoomPipeline, Settings};
use crate::sensor::{Scan, Sensor, SensorModel, pose};

/// Reads numbers from fuzz input as raw bits, so NaN, ±∞, huge and denormal values all
/// occur; past the end it yields zeros.
pub struct Bytes<'a> {
    data: &'a [u8],
}

impl<'a> Bytes<'a> {
    pub fn new(data: &'a [u8]) -> Self {
        Self { data }
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    fn take<const N: usize>(&mut self) -> [u8; N] {
        let mut out = [0u8; N];
        let n = N.min(self.data.len());
        out[..n].copy_from_slice(&self.data[..n]);
        self.data = &self.data[n..];
        out
    }

    pub fn u8(&mut self) -> u8 {
        self.take::<1>()[0]
    }

    pub fn f32(&mut self) -> f32 {
        f32::from_le_bytes(self.take())
    }

    pub fn f64(&mut self) -> f64 {
        f64::from_le_bytes(self.take())
    }

    /// A value the REST API would let through for a pose coordinate: finite, |v| ≤ 1e5.
    pub fn api_coordinate(&mut self) -> f64 {
        let v = self.f64();
        if v.is_finite() {
            v.clamp(-1.0e5, 1.0e5)
        } else {
            0.0
        }
    }
}

fn finite_pose(p: &Isometry2<f64>) -> bool {
    p.translation.vector.iter().all(|v| v.is_finite())
        && p.rotation.re.is_finite()
        && p.rotation.im.is_finite()
}

/// `carmen_parse`: any text gives a log or an error naming a line, never a panic; a log's
/// scans all match its model.
pub fn carmen_parse(data: &[u8]) {
    let text = String::from_utf8_lossy(data);
    let streamed = carmen::scans_in(&text).count();
    match carmen::parse_str(&text) {
        Ok(log) => {
            assert!(log.scans.len() <= streamed);
            for scan in &log.scans {
                assert_eq!(scan.ranges.len(), log.model.beam_count);
                assert!(scan.line >= 1);
            }
            assert!(log.model.scan_time.is_finite() && log.model.scan_time > 0.0);
        }
        Err(e) => assert!(!e.to_string().is_empty()),
    }
}

/// A small sensor model from fuzz input: 2–64 beams over a plausible fan.
fn model(b: &mut Bytes) -> SensorModel {
    let beams = 2 + (b.u8() % 63) as usize;
    SensorModel {
        angle_min: -1.5,
        angle_increment: 3.0 / beams as f64,
        beam_count: beams,
        time_increment: 1.0e-5,
        scan_time: 0.025,
        range_min: 0.1,
        range_max: 30.0,
    }
}

fn ranges(b: &mut Bytes, n: usize) -> Vec<f32> {
    (0..n).map(|_| b.f32()).collect()
}

/// `pipeline_geometry`: the room pipeline, the torso fit, the line map and the rod
/// calibration on arbitrary floats (ranges raw, stamps and poses as the API admits them):
/// no panic, and every number that comes out is finite.
pub fn pipeline_geometry(data: &[u8]) {
    let mut b = Bytes::new(data);
    match b.u8() % 4 {
        0 => room_pipeline(&mut b),
        1 => torso_fit(&mut b),
        2 => line_map(&mut b),
        _ => rod_calibration(&mut b),
    }
}

fn room_pipeline(b: &mut Bytes) {
    let sensors: Vec<Sensor> = (0..1 + b.u8() % 2)
        .map(|i| Sensor {
            id: format!("s{i}"),
            model: model(b),
            room_from_sensor: pose(b.api_coordinate(), b.api_coordinate(), b.api_coordinate()),
        })
        .collect();
    let mut pipeline = RoomPipeline::new(sensors.clone(), Settings::default());
    let mut stamp = 1.0e9;
    let mut frames = Vec::new();
    for _ in 0..64 {
        if b.is_empty() {
            break;
        }
        let mode = b.u8();
        let sensor = (mode as usize / 4) % sensors.len();
        // Mostly 40 Hz; sometimes any stamp the API accepts (finite, non-negative).
        stamp = match mode % 4 {
            0 | 1 => stamp + 0.025,
            2 => stamp + b.f32().abs() as f64 % 10.0,
            _ => {
                let raw = b.f64();
                if raw.is_finite() && raw >= 0.0 {
                    raw
                } else {
                    stamp
                }
            }
        };
        let room_from_sensor = (mode & 0x80 != 0)
            .then(|| pose(b.api_coordinate(), b.api_coordinate(), b.api_coordinate()));
        let scan = Scan {
            sensor,
            stamp,
            ranges: ranges(b, sensors[sensor].model.beam_count),
            room_from_sensor,
        };
        let out = pipeline.process(&scan);
        for p in &out.foreground {
            assert!(p.x.is_finite() && p.y.is_finite(), "foreground {p:?}");
        }
        frames.extend(out.frames);
    }
    frames.extend(pipeline.finish());
    for frame in &frames {
        assert!(frame.stamp.is_finite(), "frame stamp {}", frame.stamp);
        for p in &frame.people {
            assert!(
                [p.x, p.y, p.vx, p.vy].iter().all(|v| v.is_finite()),
                "person {p:?}"
            );
        }
    }
}

fn torso_fit(b: &mut Bytes) {
    let n = 1 + (b.u8() % 16) as usize;
    let reps: Vec<Representative> = (0..n)
        .map(|_| Representative {
            x: b.f64(),
            y: b.f64(),
            weight: b.f64(),
            ray_x: b.f64(),
            ray_y: b.f64(),
            sensors: u64::from(b.u8()),
            track: None,
        })
        .collect();
    let members: Vec<usize> = (0..n).collect();
    let model = Settings::default().torso_model();
    let hint = (b.u8() & 1 == 1).then(|| ellipse::ShapeHint {
        theta: b.f64(),
        theta_sigma: b.f64(),
        half_width_m: b.f64(),
        half_depth_m: b.f64(),
        size_sigma_m: b.f64(),
    });
    if let Some(fit) = ellipse::fit(&reps, &members, &model, hint.as_ref()) {
        assert!(
            [
                fit.x,
                fit.y,
                fit.theta,
                fit.half_width_m,
                fit.half_depth_m,
                fit.rms_m
            ]
            .iter()
            .all(|v| v.is_finite()),
            "fit {fit:?}"
        );
    }
}

fn line_map(b: &mut Bytes) {
    let mut map = MapBuilder::new(MapSettings::default());
    let model = model(b);
    let fixed = pose(b.api_coordinate(), b.api_coordinate(), b.api_coordinate());
    map.set_background(0, &model, &fixed, &ranges(b, model.beam_count));
    let mut stamp = 0.0;
    while !b.is_empty() {
        let room_from_sensor = pose(b.api_coordinate(), b.api_coordinate(), b.api_coordinate());
        stamp += 0.025;
        map.add_scan(
            &model,
            &room_from_sensor,
            stamp,
            &ranges(b, model.beam_count),
        );
    }
    for s in map.segments() {
        assert!(
            [s.x1, s.y1, s.x2, s.y2, s.support]
                .iter()
                .all(|v| v.is_finite()),
            "segment {s:?}"
        );
    }
    for p in map.static_points() {
        assert!(p.x.is_finite() && p.y.is_finite());
    }
}

fn rod_calibration(b: &mut Bytes) {
    let models: Vec<SensorModel> = (0..1 + b.u8() % 2).map(|_| model(b)).collect();
    let scan = |b: &mut Bytes| {
        let sensor = (b.u8() as usize) % models.len();
        RodScan {
            sensor,
            ranges: ranges(b, models[sensor].beam_count),
        }
    };
    let background: Vec<RodScan> = (0..1 + b.u8() % 3).map(|_| scan(b)).collect();
    let placements: Vec<Placement> = (0..2 + b.u8() % 3)
        .map(|_| Placement {
            position: (b.u8() & 1 == 1).then(|| Point2::new(b.f64(), b.f64())),
            scans: (0..1 + b.u8() % 3).map(|_| scan(b)).collect(),
        })
        .collect();
    if let Ok(c) = calibrate(
        &models,
        &background,
        &placements,
        &CalibrationSettings::default(),
    ) {
        assert!(c.rms_m.is_finite(), "rms {}", c.rms_m);
        for s in &c.sensors {
            assert!(finite_pose(&s.room_from_sensor), "{s:?}");
            assert!(s.residual_m.is_finite());
        }
        for p in &c.placements {
            assert!(p.x.is_finite() && p.y.is_finite());
        }
    }
}
