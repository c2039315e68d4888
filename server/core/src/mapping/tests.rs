//! Tests of the default map on synthetic scans: a robot in a room with a person walking by.

use nalgebra::{Isometry2, Vector2};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use rand_pcg::Pcg64;

use super::*;
use crate::sensor::pose;

/// Walls of an 8 m × 6 m room with a 1 m door gap in the top wall.
fn walls() -> Vec<Segment> {
    let s = |x1, y1, x2, y2| Segment {
        x1,
        y1,
        x2,
        y2,
        support: 0.0,
    };
    vec![
        s(0.0, 0.0, 8.0, 0.0),
        s(8.0, 0.0, 8.0, 6.0),
        s(8.0, 6.0, 5.0, 6.0),
        s(4.0, 6.0, 0.0, 6.0),
        s(0.0, 6.0, 0.0, 0.0),
    ]
}

/// Casts one scan against the walls and a disc (a person), with 1 cm range noise.
fn cast(
    model: &SensorModel,
    room_from_sensor: &Isometry2<f64>,
    walls: &[Segment],
    person: Option<(Point2<f64>, f64)>,
    rng: &mut Pcg64,
) -> Vec<f32> {
    let noise = Normal::new(0.0, 0.01).unwrap();
    let origin = Point2::from(room_from_sensor.translation.vector);
    (0..model.beam_count)
        .map(|i| {
            let dir = room_from_sensor.rotation
                * Vector2::new(model.beam_angle(i).cos(), model.beam_angle(i).sin());
            let mut best = f64::INFINITY;
            for w in walls {
                let a = Point2::new(w.x1, w.y1);
                let e = Point2::new(w.x2, w.y2) - a;
                let denom = dir.perp(&e);
                if denom.abs() < 1e-12 {
                    continue;
                }
                let v = a - origin;
                let t = v.perp(&e) / denom;
                let u = v.perp(&dir) / denom;
                if t > 0.0 && (0.0..=1.0).contains(&u) {
                    best = best.min(t);
                }
            }
            if let Some((c, r)) = person {
                let oc = origin - c;
                let b = oc.dot(&dir);
                let disc = b * b - (oc.norm_squared() - r * r);
                if disc >= 0.0 {
                    let t = -b - disc.sqrt();
                    if t > 0.0 {
                        best = best.min(t);
                    }
                }
            }
            if best.is_finite() && best < model.range_max {
                (best + noise.sample(rng)) as f32
            } else {
                f32::NAN
            }
        })
        .collect()
}

fn distance_to_walls(p: &Point2<f64>, walls: &[Segment]) -> f64 {
    walls
        .iter()
        .map(|w| {
            quality::distance_to_segment(p, &Point2::new(w.x1, w.y1), &Point2::new(w.x2, w.y2))
        })
        .fold(f64::INFINITY, f64::min)
}

/// A robot drives along the room at 0.5 m/s, scanning at 10 Hz, while a person
/// walks across in front of it at 0.7 m/s, again and again, until the last 5 s.
fn robot_with_walker(map: &mut MapBuilder, scans: usize, seed: u64) {
    let model = SensorModel::utm30lx();
    let walls = walls();
    let mut rng = Pcg64::seed_from_u64(seed);
    for k in 0..scans {
        let t = k as f64 * 0.1;
        // Back and forth between x = 1.5 and x = 6.5 at y = 1.5, facing +y.
        let phase = (0.05 * k as f64) % 10.0;
        let x = if phase < 5.0 {
            1.5 + phase
        } else {
            11.5 - phase
        };
        let room_from_sensor = pose(x, 1.5, std::f64::consts::FRAC_PI_2 + 0.1 * (0.3 * t).sin());
        // The person crosses the room diagonally, again and again, 7 m every 10 s, and
        // has left through the door for the last 5 s.
        let s = (t % 10.0) / 10.0;
        let person = (k + 50 < scans).then(|| (Point2::new(0.6 + 6.8 * s, 5.0 - 2.0 * s), 0.2));
        let ranges = cast(&model, &room_from_sensor, &walls, person, &mut rng);
        map.add_scan(&model, &room_from_sensor, 1000.0 + t, &ranges);
    }
}

#[test]
fn a_walking_person_leaves_no_lines_and_walls_are_recovered() {
    let mut map = MapBuilder::new(MapSettings::default());
    robot_with_walker(&mut map, 300, 1);
    let segments = map.segments();
    let walls = walls();
    for s in &segments {
        for p in [Point2::new(s.x1, s.y1), Point2::new(s.x2, s.y2)] {
            assert!(
                distance_to_walls(&p, &walls) < 0.05,
                "a line off the walls: {s:?}"
            );
        }
    }
    let (recall, precision) = quality::match_segments(&segments, &walls, 0.03);
    assert!(recall > 0.9, "recall {recall}");
    assert!(precision > 0.95, "precision {precision}");
    let static_points = map.static_points();
    assert!(!static_points.is_empty());
    let off = static_points
        .iter()
        .filter(|p| distance_to_walls(p, &walls) > 0.1)
        .count();
    assert_eq!(off, 0, "static points on the person's path");
}

/// A pose flood: the scans of a sensor in the room posted at scattered far-away poses
/// (as a hostile client would), each leaving lines seen once. The line store stays at
/// its cap, the lines that go are the flood's (seen by one scan each), so the walls
/// seen for 30 s stay mapped, and the same input drops the same lines.
#[test]
fn a_pose_flood_keeps_the_line_store_at_its_cap() {
    use rand::Rng;
    let flood = |map: &mut MapBuilder| {
        let model = SensorModel::utm30lx();
        let walls = walls();
        let mut rng = Pcg64::seed_from_u64(9);
        for k in 0..400 {
            let seen_from = pose(3.5, 2.5, rng.random_range(-3.0..3.0));
            let ranges = cast(&model, &seen_from, &walls, None, &mut rng);
            let claimed = pose(
                rng.random_range(-5000.0..5000.0),
                rng.random_range(-5000.0..5000.0),
                0.0,
            );
            map.add_scan(&model, &claimed, 1030.0 + k as f64 * 0.025, &ranges);
            assert!(map.footprint().0 <= 200, "{} lines", map.footprint().0);
        }
    };
    // The grid's own cap keeps the flood's chunks from taking a gigabyte meanwhile.
    let grid_cap = 200 * grid::CHUNK_BYTES;
    let mut map = MapBuilder::new(MapSettings::default());
    map.set_max_grid_bytes(grid_cap);
    map.set_max_lines(200);
    robot_with_walker(&mut map, 300, 1);
    flood(&mut map);
    let dropped = map.dropped_lines();
    assert!(dropped > 400, "{dropped} lines dropped");
    let (recall, _) = quality::match_segments(&map.segments(), &walls(), 0.03);
    assert!(recall > 0.9, "recall {recall} after the flood");
    let mut again = MapBuilder::new(MapSettings::default());
    again.set_max_grid_bytes(grid_cap);
    again.set_max_lines(200);
    robot_with_walker(&mut again, 300, 1);
    flood(&mut again);
    assert_eq!(again.dropped_lines(), dropped);
    assert_eq!(again.segments(), map.segments());
}

#[test]
fn memory_stays_bounded_over_a_long_session() {
    let mut map = MapBuilder::new(MapSettings::default());
    robot_with_walker(&mut map, 400, 2);
    let (lines_early, cells_early) = map.footprint();
    robot_with_walker(&mut map, 1200, 3);
    let (lines_late, cells_late) = map.footprint();
    assert_eq!(
        cells_late, cells_early,
        "the grid grows with area, not time"
    );
    assert!(
        lines_late <= lines_early + 20,
        "{lines_early} -> {lines_late} lines"
    );
    for (_, l) in map.store.iter() {
        eprintln!(
            "{:?} {:?} scans {} pass {} n {}",
            l.p1, l.p2, l.scans, l.pass_scans, l.moments.n
        );
    }
    assert!(lines_late < 200, "{lines_late} lines");
}

#[test]
fn a_fixed_sensor_background_is_replaced_not_accumulated() {
    let model = SensorModel::utm30lx();
    let mut rng = Pcg64::seed_from_u64(5);
    // Two sensors back to back see the whole room between them.
    let a = pose(4.0, 3.0, 0.3);
    let b = pose(4.2, 3.1, 0.3 + std::f64::consts::PI);
    let room = walls();
    let mut map = MapBuilder::new(MapSettings::default());
    assert!(map.segments().is_empty());
    let v0 = map.version();
    let first = cast(&model, &a, &room, None, &mut rng);
    map.set_background(0, &model, &a, &first);
    let behind = cast(&model, &b, &room, None, &mut rng);
    map.set_background(1, &model, &b, &behind);
    let v1 = map.version();
    assert!(v1 > v0);
    let segments = map.segments();
    let (recall, precision) = quality::match_segments(&segments, &room, 0.03);
    assert!(recall > 0.97 && precision > 0.99, "{recall} {precision}");
    assert!(segments.len() <= 8, "collinear views fused: {segments:?}");
    let room_from_sensor = a;
    // The same background again: nothing changes.
    map.set_background(0, &model, &room_from_sensor, &first);
    assert_eq!(map.version(), v1);
    // A cabinet appears in front of the right wall; the old view is replaced.
    let mut with_cabinet = room.clone();
    with_cabinet.push(Segment {
        x1: 7.0,
        y1: 2.0,
        x2: 7.0,
        y2: 4.0,
        support: 0.0,
    });
    let second = cast(&model, &room_from_sensor, &with_cabinet, None, &mut rng);
    map.set_background(0, &model, &room_from_sensor, &second);
    assert!(map.version() > v1);
    let segments = map.segments();
    let hidden = segments.iter().any(|s| {
        let mid = Point2::new(0.5 * (s.x1 + s.x2), 0.5 * (s.y1 + s.y2));
        (mid.x - 8.0).abs() < 0.05 && (2.2..3.8).contains(&mid.y)
    });
    assert!(!hidden, "the wall behind the cabinet is still mapped");
    assert!(
        segments
            .iter()
            .any(|s| (s.x1 - 7.0).abs() < 0.03 && (s.x2 - 7.0).abs() < 0.03)
    );
    // Non-finite input is ignored, never a panic.
    map.set_background(2, &model, &pose(f64::NAN, 0.0, 0.0), &second);
    map.add_scan(
        &model,
        &room_from_sensor,
        f64::NAN,
        &[f32::NAN, f32::INFINITY, -1.0],
    );
    map.add_scan(&model, &room_from_sensor, 1.0, &[]);
    let _ = map.segments();
    map.remove_background(0);
    map.remove_background(1);
    assert!(map.segments().is_empty());
}

#[test]
fn settings_defaults_validate_and_bad_values_are_named() {
    assert!(MapSettings::default().validate().is_ok());
    let bad = MapSettings {
        split_distance_m: f64::NAN,
        min_scans: 0,
        ..MapSettings::default()
    };
    let errors = bad.validate().unwrap_err();
    let fields: Vec<_> = errors.iter().map(|e| e.field).collect();
    assert_eq!(fields, vec!["split_distance_m", "min_scans"]);
    let parsed: MapSettings = serde_json::from_str(r#"{"min_points": 5}"#).unwrap();
    assert_eq!(parsed.min_points, 5);
    assert_eq!(parsed.merge_gap_m, MapSettings::default().merge_gap_m);
}

mod simulated {
    use super::*;
    use crate::sim::{self, Path, Room, Walker};

    fn as_segments(pairs: &[(Point2<f64>, Point2<f64>)]) -> Vec<Segment> {
        pairs
            .iter()
            .map(|(a, b)| Segment {
                x1: a.x,
                y1: a.y,
                x2: b.x,
                y2: b.y,
                support: 0.0,
            })
            .collect()
    }

    /// The static background a people pipeline would learn: the per-beam median
    /// of empty-room sweeps.
    fn background(room: &Room, s: &crate::sensor::Sensor, rng: &mut Pcg64) -> Vec<f32> {
        let sweeps: Vec<Vec<f32>> = (0..9)
            .map(|k| {
                sim::cast_scan(
                    room,
                    &|_| Vec::new(),
                    &s.model,
                    &s.room_from_sensor,
                    k as f64 * 0.025,
                    rng,
                )
            })
            .collect();
        (0..s.model.beam_count)
            .map(|i| {
                let mut r: Vec<f32> = sweeps
                    .iter()
                    .map(|w| w[i])
                    .filter(|r| r.is_finite())
                    .collect();
                r.sort_by(f32::total_cmp);
                r.get(r.len() / 2).copied().unwrap_or(f32::NAN)
            })
            .collect()
    }

    #[test]
    fn paper_room_walls_from_the_three_fixed_sensors() {
        let room = Room::paper_room();
        let sensors = sim::paper_sensors();
        let mut rng = Pcg64::seed_from_u64(9);
        let mut map = MapBuilder::new(MapSettings::default());
        for (i, s) in sensors.iter().enumerate() {
            let ranges = background(&room, s, &mut rng);
            map.set_background(i, &s.model, &s.room_from_sensor, &ranges);
        }
        let segments = map.segments();
        let visible: Vec<_> = sim::visible_surfaces(&room, &sensors, 0.3)
            .iter()
            .map(|v| (v.a, v.b))
            .collect();
        let truth = as_segments(&room.wall_segments());
        let (recall, _) = quality::match_segments(&segments, &as_segments(&visible), 0.03);
        let (_, precision) = quality::match_segments(&segments, &truth, 0.03);
        eprintln!(
            "paper room, default map: {} segments, recall {:.2} %, precision {:.2} %",
            segments.len(),
            100.0 * recall,
            100.0 * precision
        );
        assert!(recall >= 0.97, "recall {recall}");
        assert!(precision >= 0.97, "precision {precision}");

        // The paper's k-means map of the same static points.
        let points = map.static_points();
        let kmeans = kmeans_map(&points, 30, 1);
        let (k_recall, _) = quality::match_segments(&kmeans, &as_segments(&visible), 0.1);
        let (_, k_precision) = quality::match_segments(&kmeans, &truth, 0.1);
        eprintln!(
            "paper room, k-means map (k = 30): {} segments, recall {:.2} %, precision {:.2} % at 10 cm",
            kmeans.len(),
            100.0 * k_recall,
            100.0 * k_precision
        );
        assert!(kmeans.len() >= 20, "{}", kmeans.len());
        assert!(
            k_recall > 0.6 && k_precision > 0.7,
            "{k_recall} {k_precision}"
        );
    }

    #[test]
    fn paper_room_from_a_robot_with_a_walker_who_leaves() {
        let room = Room::paper_room();
        let model = SensorModel::utm30lx();
        // The robot loops around the free middle; a person walks the rectangle for 12 s.
        let robot = Path::Rectangle {
            min: Point2::new(1.0, 0.8),
            max: Point2::new(4.0, 3.2),
            speed: 0.6,
            clockwise: false,
        };
        let walker = Walker::new(Path::Rectangle {
            min: Point2::new(1.6, 1.3),
            max: Point2::new(3.6, 2.8),
            speed: 0.8,
            clockwise: true,
        })
        .with_presence(0.0, 12.0);
        let scans = sim::moving_sensor_scans(
            &room,
            std::slice::from_ref(&walker),
            &model,
            &robot,
            100.0,
            18.0,
            4,
        );
        let mut map = MapBuilder::new(MapSettings::default());
        for (k, s) in scans.iter().enumerate() {
            // 10 Hz is plenty for a map.
            if k % 4 == 0
                && let Some(room_from_sensor) = s.scan.room_from_sensor
            {
                map.add_scan(&model, &room_from_sensor, s.scan.stamp, &s.scan.ranges);
            }
        }
        let segments = map.segments();
        let truth = as_segments(&room.wall_segments());
        let (recall, precision) = quality::match_segments(&segments, &truth, 0.03);
        eprintln!(
            "paper room from a robot: {} segments, recall {:.2} % (of all surfaces), precision {:.2} %",
            segments.len(),
            100.0 * recall,
            100.0 * precision
        );
        // No line where the person walked (their rectangle, ± their body).
        let path = as_segments(&[
            (Point2::new(1.6, 1.3), Point2::new(3.6, 1.3)),
            (Point2::new(3.6, 1.3), Point2::new(3.6, 2.8)),
            (Point2::new(3.6, 2.8), Point2::new(1.6, 2.8)),
            (Point2::new(1.6, 2.8), Point2::new(1.6, 1.3)),
        ]);
        for s in &segments {
            let mid = Point2::new(0.5 * (s.x1 + s.x2), 0.5 * (s.y1 + s.y2));
            assert!(
                distance_to_walls(&mid, &path) > 0.4 || distance_to_walls(&mid, &truth) < 0.05,
                "a line left by the walker: {s:?}"
            );
        }
        assert!(precision >= 0.9, "precision {precision}");
        assert!(recall >= 0.8, "recall {recall}");
    }
}
