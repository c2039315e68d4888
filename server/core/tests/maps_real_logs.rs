//! The default map on the real CARMEN logs: the map must explain the scan end
//! points and the data must support the map.

use lidarspace_core::carmen;
use lidarspace_core::mapping::{MapBuilder, MapSettings, quality};
use nalgebra::Point2;

fn log(file: &str) -> carmen::CarmenLog {
    let path = format!(
        "{}/../../../shared/datasets/{file}",
        env!("CARGO_MANIFEST_DIR")
    );
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    carmen::parse_str(&text).unwrap_or_else(|e| panic!("{path}: {e}"))
}

/// All end points with ranges below 20 m, in the world frame.
fn end_points(log: &carmen::CarmenLog) -> Vec<Point2<f64>> {
    let mut points = Vec::new();
    for s in &log.scans {
        let room_from_sensor = s.room_from_sensor();
        for (i, r) in s.ranges.iter().enumerate() {
            if r.is_finite() && *r < 20.0 {
                points.push(
                    room_from_sensor
                        * lidarspace_core::sensor::point_in_sensor(&log.model, i, *r as f64),
                );
            }
        }
    }
    points
}

fn check(file: &str) {
    let log = log(file);
    let mut map = MapBuilder::new(MapSettings::default());
    for s in &log.scans {
        map.add_scan(&log.model, &s.room_from_sensor(), s.stamp, &s.ranges);
    }
    let segments = map.segments();
    let points = end_points(&log);
    let explained = quality::point_coverage(&points, &segments, 0.05);
    let supported = quality::length_coverage(&segments, &points, 0.05);
    let length: f64 = segments.iter().map(|s| s.length()).sum();
    println!(
        "{file}: {} segments, {:.1} m, {:.2} % of {} end points within 5 cm, {:.2} % of length supported",
        segments.len(),
        length,
        100.0 * explained,
        points.len(),
        100.0 * supported
    );
    assert!(explained >= 0.95, "{file}: {explained}");
    assert!(supported >= 0.95, "{file}: {supported}");
}

#[test]
fn intel_map_explains_the_scans() {
    check("intel-corrected.log");
}

#[test]
fn freiburg_079_map_explains_the_scans() {
    check("freiburg-079-corrected.log");
}
