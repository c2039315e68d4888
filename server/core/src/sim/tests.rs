//! Tests of casting, sensor effects and the simulator as a whole.

use std::f64::consts::PI;

use nalgebra::{Point2, Vector2};
use rand::SeedableRng;
use rand_pcg::Pcg64;

use super::*;
use crate::sensor::point_in_sensor;

/// Marches along a ray in 1 mm steps until it leaves free space: an
/// independent check of the analytic intersections.
fn marched_range(room: &Room, origin: Point2<f64>, dir: Vector2<f64>) -> f64 {
    let step = 0.001;
    let mut r = 0.0;
    while r < 20.0 {
        r += step;
        if !room.is_free(&(origin + dir * r)) {
            return r;
        }
    }
    f64::INFINITY
}

#[test]
fn empty_paper_room_walls_at_the_right_ranges() {
    let room = Room::paper_room();
    let mut rng = Pcg64::seed_from_u64(1);
    for sensor in paper_sensors() {
        let ranges = cast_scan_with(
            &room,
            &|_| Vec::new(),
            &sensor.model,
            &sensor.room_from_sensor,
            DEFAULT_START_STAMP,
            &NoiseModel::none(),
            &mut rng,
        );
        assert_eq!(ranges.len(), 1081);
        let origin = sensor.room_from_sensor * Point2::origin();
        for i in (0..1081).step_by(7) {
            let a = sensor.model.beam_angle(i);
            let dir = sensor.room_from_sensor * Vector2::new(a.cos(), a.sin());
            let marched = marched_range(&room, origin, dir);
            let r = ranges[i] as f64;
            assert!(
                (r - marched).abs() < 0.0015,
                "{} beam {i}: cast {r}, marched {marched}",
                sensor.id
            );
        }
    }
    // Hand-checked beams of lrf-a at (0.25, 0.25) looking 45°.
    let a = &paper_sensors()[0];
    let exact = SensorCaster::new(&room, &a.model, &a.room_from_sensor);
    let hits = exact.static_hits();
    let r = |i: usize| hits[i].map(|h| h.range).unwrap_or(f64::NAN);
    assert!((r(0) - 0.25).abs() < 1e-9, "beam 0 looks at the y = 0 wall");
    assert!(
        (r(1080) - 0.25).abs() < 1e-9,
        "beam 1080 looks at the x = 0 wall"
    );
    assert!(
        (r(360) - 6.55).abs() < 1e-9,
        "beam 360 runs along y = 0.25 to x = 6.8"
    );
    // Every beam of every sensor hits something: the room is closed.
    for s in paper_sensors() {
        let c = SensorCaster::new(&room, &s.model, &s.room_from_sensor);
        assert!(c.static_hits().iter().all(|h| h.is_some()), "{}", s.id);
    }
}

#[test]
fn noisy_empty_room_stays_near_the_truth() {
    let room = Room::paper_room();
    let s = &paper_sensors()[1];
    let caster = SensorCaster::new(&room, &s.model, &s.room_from_sensor);
    let mut rng = Pcg64::seed_from_u64(2);
    let mut within = 0usize;
    let mut nan = 0usize;
    let scans = 40;
    for k in 0..scans {
        let ranges =
            caster.cast_walkers(k as f64 * 0.025, &[], 0.0, &NoiseModel::utm30lx(), &mut rng);
        for (r, h) in ranges.iter().zip(caster.static_hits()) {
            let truth = h.map(|h| h.range).unwrap_or(f64::NAN);
            if r.is_nan() {
                nan += 1;
            } else {
                // Quantised to the millimetre (within f32 rounding).
                let mm = *r as f64 * 1000.0;
                assert!((mm - mm.round()).abs() < 1e-3);
                if (*r as f64 - truth).abs() < 5.0 * s.model.range_sigma(truth) + 0.001 {
                    within += 1;
                }
            }
        }
    }
    let total = (scans * 1081) as f64;
    assert!(
        within as f64 > 0.97 * total,
        "{within} of {total} within 5 sigma"
    );
    assert!((nan as f64) < 0.02 * total, "{nan} dropouts");
    assert!(nan > 0, "some beams drop out");
}

#[test]
fn noise_statistics_follow_the_model() {
    // A wall 5 m straight ahead; beam 540 hits it head on.
    let room = Room::empty(10.0, 10.0);
    let model = SensorModel::utm30lx();
    let room_from_sensor = pose(5.0, 5.0, 0.0);
    let caster = SensorCaster::new(&room, &model, &room_from_sensor);
    let mut rng = Pcg64::seed_from_u64(3);
    let noise = NoiseModel::utm30lx();
    let mut samples = Vec::new();
    let mut dropouts = 0usize;
    let n = 3000;
    for k in 0..n {
        let ranges = caster.cast_walkers(k as f64 * 0.025, &[], 0.0, &noise, &mut rng);
        // Beams 538..=542 are within 0.5° of normal: truth 5 / cos, practically 5 m.
        for (i, r) in ranges.iter().enumerate().take(543).skip(538) {
            let truth = 5.0 / model.beam_angle(i).cos();
            if r.is_nan() {
                dropouts += 1;
            } else {
                samples.push(*r as f64 - truth);
            }
        }
    }
    let m = samples.len() as f64;
    let mean = samples.iter().sum::<f64>() / m;
    let sd = (samples.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / m).sqrt();
    let sigma = model.range_sigma(5.0);
    assert!(mean.abs() < 0.1 * sigma, "bias {mean}");
    // Quantisation adds 1 mm / sqrt(12) in quadrature.
    let expected = (sigma * sigma + 0.001f64.powi(2) / 12.0).sqrt();
    assert!((sd / expected - 1.0).abs() < 0.05, "sd {sd} vs {expected}");
    let p = dropouts as f64 / (5 * n) as f64;
    let expected_p = noise.dropout_probability_for(
        &Hit {
            range: 5.0,
            cos_incidence: 1.0,
        },
        &model,
    );
    assert!(
        (p - expected_p).abs() < 0.004,
        "dropout rate {p} vs {expected_p}"
    );

    // Grazing beams drop out far more often than head-on ones: a sensor 0.05 m
    // from the y = 0 wall looking along it sees it at grazing angles.
    let along = SensorCaster::new(&room, &model, &pose(0.3, 0.05, 0.0));
    let mut grazing_nan = 0usize;
    let mut grazing_total = 0usize;
    for k in 0..200 {
        let ranges = along.cast_walkers(k as f64 * 0.025, &[], 0.0, &noise, &mut rng);
        for (r, h) in ranges.iter().zip(along.static_hits()) {
            if let Some(h) = h
                && h.cos_incidence < 0.05
            {
                grazing_total += 1;
                grazing_nan += r.is_nan() as usize;
            }
        }
    }
    assert!(grazing_total > 1000);
    let grazing_p = grazing_nan as f64 / grazing_total as f64;
    assert!(grazing_p > 0.3, "grazing dropout rate {grazing_p}");
}

#[test]
fn beyond_range_max_is_nan() {
    let room = Room::empty(40.0, 4.0);
    let model = SensorModel::utm30lx();
    let mut rng = Pcg64::seed_from_u64(4);
    let ranges = cast_scan_with(
        &room,
        &|_| Vec::new(),
        &model,
        &pose(1.0, 2.0, 0.0),
        0.0,
        &NoiseModel::none(),
        &mut rng,
    );
    assert!(ranges[540].is_nan(), "39 m is beyond 30 m");
    assert!(
        (ranges[900] - 2.0).abs() < 1e-6,
        "beam 900 looks at the y = 4 wall"
    );
}

#[test]
fn mixed_pixels_appear_at_depth_edges() {
    // A pillar 2 m ahead in front of a wall 5 m ahead.
    let room = Room {
        width_m: 10.0,
        depth_m: 10.0,
        obstacles: vec![Obstacle::Circle {
            centre: Point2::new(7.0, 5.0),
            radius: 0.2,
        }],
    };
    let model = SensorModel::utm30lx();
    let caster = SensorCaster::new(&room, &model, &pose(5.0, 5.0, 0.0));
    let mut rng = Pcg64::seed_from_u64(5);
    let mut mixed = 0usize;
    for k in 0..100 {
        let ranges =
            caster.cast_walkers(k as f64 * 0.025, &[], 0.0, &NoiseModel::utm30lx(), &mut rng);
        mixed += ranges
            .iter()
            .filter(|r| (2.0..4.8).contains(&(**r as f64)))
            .count();
    }
    // Two edges per scan, 30% each: about 60 in 100 scans.
    assert!((25..=100).contains(&mixed), "{mixed} mixed pixels");
    // None without the effect.
    let ranges = caster.cast_walkers(0.0, &[], 0.0, &NoiseModel::none(), &mut rng);
    assert_eq!(
        ranges
            .iter()
            .filter(|r| (2.0..4.8).contains(&(**r as f64)))
            .count(),
        0
    );
}

#[test]
fn each_beam_sees_the_world_at_its_own_time() {
    // A rod that jumps from 2 m to 3 m straight ahead halfway through the sweep.
    let model = SensorModel::utm30lx();
    let stamp = 100.0;
    let jump = stamp + 540.5 * model.time_increment;
    let rod = move |t: f64| {
        let x = if t < jump { 2.0 } else { 3.0 };
        vec![Obstacle::Circle {
            centre: Point2::new(1.0 + x, 5.0),
            radius: 0.05,
        }]
    };
    let room = Room::empty(10.0, 10.0);
    let mut rng = Pcg64::seed_from_u64(6);
    let ranges = cast_scan_with(
        &room,
        &rod,
        &model,
        &pose(1.0, 5.0, 0.0),
        stamp,
        &NoiseModel::none(),
        &mut rng,
    );
    // Beam 540 is measured before the jump, beam 541 (0.25° off-axis) after it.
    assert!(
        (ranges[540] - 1.95).abs() < 1e-4,
        "beam 540 sees the rod at 2 m: {}",
        ranges[540]
    );
    assert!(
        (2.9..3.0).contains(&ranges[541]),
        "beam 541 sees it at 3 m: {}",
        ranges[541]
    );
}

#[test]
fn fast_walker_casting_matches_the_generic_path() {
    for scenario in [
        scenarios::crowd_of_six(),
        scenarios::enter_and_leave(),
        scenarios::carrying_box(),
    ] {
        let entered = scenario.entered_stamp();
        for s in &scenario.sensors {
            let caster = SensorCaster::new(&scenario.room, &s.model, &s.room_from_sensor);
            for k in [0usize, 37, 200, 555, 640, 881] {
                let stamp = entered - 0.01 + k as f64 * 0.025;
                let fast = caster.true_hits_walkers(stamp, &scenario.walkers, entered);
                let walkers = scenario.walkers.clone();
                let generic = caster.true_hits_with(stamp, &move |t| {
                    walkers
                        .iter()
                        .filter(|w| w.is_present(t - entered - w.appears_after_s))
                        .flat_map(|w| w.obstacles_at(t - entered - w.appears_after_s))
                        .collect()
                });
                assert_eq!(fast.len(), generic.len());
                // The generic path works in absolute stamps (f64 resolution ~0.2 µs at
                // 1.7e9 s), the fast path in walker time: equal to far below a millimetre
                // (grazing hits amplify the time difference).
                for (i, (f, g)) in fast.iter().zip(&generic).enumerate() {
                    match (f, g) {
                        (Some(f), Some(g)) => assert!(
                            (f.range - g.range).abs() < 1e-4,
                            "{} {} scan {k} beam {i}: {f:?} vs {g:?}",
                            scenario.name,
                            s.id
                        ),
                        (None, None) => {}
                        _ => panic!("{} scan {k} beam {i}: {f:?} vs {g:?}", s.id),
                    }
                }
            }
        }
    }
}

#[test]
fn walkers_are_seen_and_occlude() {
    let scenario = scenarios::line();
    let entered = scenario.entered_stamp();
    let sim = Simulator::with_noise(scenario.clone(), 7, NoiseModel::none());
    let mut seen_by_all = 0usize;
    let scans: Vec<SimScan> = sim.collect();
    for s in scans.iter().filter(|s| s.scan.stamp > entered + 0.5) {
        let truth = s.truth[0];
        let sensor = &scenario.sensors[s.scan.sensor];
        let points: Vec<Point2<f64>> = s
            .scan
            .ranges
            .iter()
            .enumerate()
            .filter(|(_, r)| r.is_finite())
            .map(|(i, r)| sensor.room_from_sensor * point_in_sensor(&sensor.model, i, *r as f64))
            .collect();
        let on_person = points.iter().filter(|p| (*p - truth).norm() < 0.4).count();
        // At 2–4 m a 0.45 m wide torso spans a few dozen 0.25° beams.
        if on_person >= 10 {
            seen_by_all += 1;
        }
        // Nothing is seen through the person: no return behind the torso
        // within its shadow (points farther than the centre along rays through it).
        let origin = sensor.room_from_sensor * Point2::origin();
        let to_centre = truth - origin;
        for p in &points {
            let v = p - origin;
            let off_axis = (v.perp(&to_centre) / to_centre.norm()).abs();
            if off_axis < 0.05 && v.dot(&to_centre) > 0.0 {
                assert!(
                    v.norm() < to_centre.norm(),
                    "seen through the person at {p}"
                );
            }
        }
    }
    let walking = scans
        .iter()
        .filter(|s| s.scan.stamp > entered + 0.5)
        .count();
    assert!(
        seen_by_all as f64 > 0.95 * walking as f64,
        "{seen_by_all} of {walking}"
    );
}

#[test]
fn same_seed_same_scans_and_other_seed_differs() {
    let a: Vec<SimScan> = Simulator::new(scenarios::face_to_face(), 42)
        .take(300)
        .collect();
    let b: Vec<SimScan> = Simulator::new(scenarios::face_to_face(), 42)
        .take(300)
        .collect();
    assert_eq!(a.len(), 300);
    // Compare bitwise (NaN != NaN under PartialEq).
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x.scan.stamp.to_bits(), y.scan.stamp.to_bits());
        assert_eq!(x.scan.sensor, y.scan.sensor);
        assert!(
            x.scan
                .ranges
                .iter()
                .zip(&y.scan.ranges)
                .all(|(r, s)| r.to_bits() == s.to_bits())
        );
        assert_eq!(x.truth, y.truth);
    }
    let c: Vec<SimScan> = Simulator::new(scenarios::face_to_face(), 43)
        .take(300)
        .collect();
    assert!(a.iter().zip(&c).any(|(x, y)| x.scan.stamp != y.scan.stamp));
}

#[test]
fn scans_come_in_stamp_order_with_unsynchronised_sensors() {
    let scenario = scenarios::rectangle();
    let sim = Simulator::new(scenario.clone(), 9);
    let phases = sim.sensor_phases();
    assert_eq!(phases.len(), 3);
    assert!(phases.iter().all(|p| (0.0..0.025).contains(p)));
    assert!((phases[0] - phases[1]).abs() > 1e-4 || (phases[1] - phases[2]).abs() > 1e-4);
    let scans: Vec<SimScan> = sim.collect();
    // 40 Hz per sensor over the whole duration.
    let expected = 3.0 * 40.0 * scenario.duration_s;
    assert!(
        (scans.len() as f64 - expected).abs() <= 3.0,
        "{} scans",
        scans.len()
    );
    assert!(scans.windows(2).all(|w| w[0].scan.stamp <= w[1].scan.stamp));
    assert!(scans[0].scan.stamp >= scenario.start_stamp - 1e-3);
    assert!(scans.last().unwrap().scan.stamp < scenario.end_stamp());
    for sensor in 0..3 {
        let stamps: Vec<f64> = scans
            .iter()
            .filter(|s| s.scan.sensor == sensor)
            .map(|s| s.scan.stamp)
            .collect();
        let mut jittered = false;
        for w in stamps.windows(2) {
            let dt = w[1] - w[0];
            assert!((dt - 0.025).abs() < 0.0005, "period {dt}");
            jittered |= (dt - 0.025).abs() > 1e-6;
        }
        assert!(jittered, "stamps jitter a little");
    }
}

#[test]
fn truth_is_empty_before_entry_then_follows_the_walkers() {
    let scenario = scenarios::three_rectangles();
    let entered = scenario.entered_stamp();
    let sim = Simulator::new(scenario.clone(), 11);
    assert!(sim.truth_at(entered - 0.001).is_empty());
    assert_eq!(sim.truth_at(entered).len(), 3);
    for s in sim.take(2000) {
        if s.scan.stamp < entered {
            assert!(s.truth.is_empty());
        } else {
            assert_eq!(s.truth.len(), 3);
            for (w, c) in scenario.walkers.iter().zip(&s.truth) {
                assert_eq!(*c, w.centre_at(s.scan.stamp - entered));
            }
        }
    }
    // enter_and_leave: people come and go, each keeping its walker index.
    let scenario = scenarios::enter_and_leave();
    let entered = scenario.entered_stamp();
    let mut seen = std::collections::BTreeSet::new();
    for s in Simulator::new(scenario.clone(), 2) {
        assert_eq!(s.truth.len(), s.truth_walkers.len());
        for (k, c) in s.truth_walkers.iter().zip(&s.truth) {
            let w = &scenario.walkers[*k];
            let t = s.scan.stamp - entered - w.appears_after_s;
            assert!(w.is_present(t));
            assert_eq!(*c, w.centre_at(t));
        }
        seen.insert(s.truth_walkers.clone());
    }
    assert!(seen.contains(&vec![]) && seen.contains(&vec![0]) && seen.contains(&vec![0, 1]));
    assert!(seen.contains(&vec![0, 1, 2]) && seen.contains(&vec![1, 2]));
    // present_at_start has people from the first scan.
    let first = Simulator::new(scenarios::present_at_start(), 1)
        .next_scan()
        .unwrap();
    assert_eq!(first.truth.len(), 3);
}

#[test]
fn the_empty_lead_shows_only_the_room() {
    let scenario = scenarios::line();
    let entered = scenario.entered_stamp();
    let sim = Simulator::with_noise(scenario, 12, NoiseModel::none());
    let casters: Vec<SensorCaster> = (0..3).map(|i| sim.caster(i).unwrap().clone()).collect();
    for s in sim.take_while(|s| s.scan.stamp + 0.026 < entered) {
        let exact = casters[s.scan.sensor].static_hits();
        for (r, h) in s.scan.ranges.iter().zip(exact) {
            assert!((*r as f64 - h.unwrap().range).abs() < 1e-5);
        }
    }
}

#[test]
fn degenerate_inputs_do_not_panic() {
    let mut scenario = scenarios::line();
    scenario.sensors[0].model.scan_time = 0.0;
    scenario.sensors[1].room_from_sensor = pose(f64::NAN, 1.0, 0.0);
    scenario.sensors[2].model.beam_count = 0;
    scenario.walkers[0].torso_width_m = f64::NAN;
    let scans: Vec<SimScan> = Simulator::new(scenario, 1).take(200).collect();
    assert_eq!(scans.len(), 200);
    assert!(
        scans.iter().all(|s| s.scan.sensor != 0),
        "a sensor with no period sends nothing"
    );
    for s in &scans {
        if s.scan.sensor == 1 {
            assert!(s.scan.ranges.iter().all(|r| r.is_nan()));
        } else {
            assert!(s.scan.ranges.is_empty());
        }
    }
    let mut nan_duration = scenarios::line();
    nan_duration.duration_s = f64::NAN;
    assert!(Simulator::new(nan_duration, 1).next_scan().is_none());
    // A walker outside the room, a path with no points, a huge time.
    let w = Walker::new(Path::Polyline {
        points: vec![],
        closed: true,
        speed: 1.0,
    });
    assert!(w.centre_at(1e300).coords.iter().all(|v| v.is_finite()));
    let far = Walker::new(Path::Circle {
        centre: Point2::new(1e9, 0.0),
        radius: 1.0,
        speed: 1.0,
        start_angle: PI,
        clockwise: false,
    });
    let room = Room::paper_room();
    let s = &paper_sensors()[0];
    let c = SensorCaster::new(&room, &s.model, &s.room_from_sensor);
    assert_eq!(c.true_hits_walkers(0.0, &[far], 0.0), c.static_hits());
}

#[test]
fn visible_surfaces_cover_the_seen_walls() {
    let room = Room::paper_room();
    let sensors = paper_sensors();
    let segments = room.wall_segments();
    let visible = visible_surfaces(&room, &sensors, 0.3);
    let length = |a: &Point2<f64>, b: &Point2<f64>| (b - a).norm();
    for v in &visible {
        let (a, b) = segments[v.source];
        assert!(geometry::distance_to_segment(&v.a, &a, &b) < 1e-6);
        assert!(geometry::distance_to_segment(&v.b, &a, &b) < 1e-6);
        assert!(v.beam_hits >= 2);
    }
    let seen: f64 = visible.iter().map(|v| length(&v.a, &v.b)).sum();
    let total: f64 = segments.iter().map(|(a, b)| length(a, b)).sum();
    assert!(
        seen > 0.75 * total && seen <= total + 1e-9,
        "{seen} of {total} m seen"
    );
    // The wall behind the cabinet (y = 5.2, x 0.6–1.5) is hidden: the far wall is split.
    let far_wall: Vec<_> = visible.iter().filter(|v| v.source == 2).collect();
    assert!(far_wall.len() >= 2, "{far_wall:?}");
    let hidden = Point2::new(1.05, 5.2);
    assert!(
        far_wall
            .iter()
            .all(|v| geometry::distance_to_segment(&hidden, &v.a, &v.b) > 0.3)
    );
    // Each pillar face is seen by some sensor.
    for k in segments.len() - 4..segments.len() {
        assert!(visible.iter().any(|v| v.source == k), "pillar face {k}");
    }
}

#[test]
fn a_rod_is_seen_at_its_distance() {
    let room = Room::paper_room();
    let s = &paper_sensors()[0];
    let at = Point2::new(2.25, 2.25);
    let mut rng = Pcg64::seed_from_u64(8);
    let ranges = cast_scan(
        &room,
        &|_| vec![rod(at)],
        &s.model,
        &s.room_from_sensor,
        0.0,
        &mut rng,
    );
    // lrf-a at (0.25, 0.25) looking 45°: the rod is straight ahead (beam 540) at 2.83 m.
    let expect = (2.0f64 * 2.0 * 2.0).sqrt() - ROD_RADIUS_M;
    let r = ranges[540] as f64;
    assert!((r - expect).abs() < 0.05 || r.is_nan(), "{r} vs {expect}");
    let near = ranges[535..=545]
        .iter()
        .filter(|r| (**r as f64 - expect).abs() < 0.05)
        .count();
    assert!(near >= 1, "the rod shows up in the scan");
}

/// A loose speed bar so a gross regression fails CI; the real figure comes from
/// `cargo bench --bench sim` (about 20 000 scans/s for six walkers in release).
#[test]
fn simulating_is_far_faster_than_real_time() {
    let mut scenario = scenarios::crowd_of_six();
    scenario.empty_lead_s = 0.0;
    scenario.duration_s = 1.0;
    let started = std::time::Instant::now();
    let scans = Simulator::new(scenario, 1).count();
    let elapsed = started.elapsed().as_secs_f64();
    assert_eq!(scans, 120);
    // One second of scan time (120 scans) in under 1.5 s even in a loaded debug build.
    assert!(elapsed < 1.5, "1 s of six walkers took {elapsed} s");
}

#[test]
fn a_moving_sensor_maps_the_same_walls() {
    let room = Room::paper_room();
    let model = SensorModel::utm30lx();
    let path = Path::Rectangle {
        min: Point2::new(1.0, 1.0),
        max: Point2::new(4.0, 3.0),
        speed: 0.5,
        clockwise: false,
    };
    let scans = moving_sensor_scans(&room, &[], &model, &path, 100.0, 2.0, 3);
    assert_eq!(scans.len(), 80);
    let walls = room.wall_segments();
    let mut on_surface = 0usize;
    let mut returns = 0usize;
    for (k, s) in scans.iter().enumerate() {
        assert_eq!(s.scan.stamp, 100.0 + k as f64 * 0.025);
        let room_from_sensor = s.scan.room_from_sensor.unwrap();
        let at = room_from_sensor * Point2::origin();
        assert!((at - path.position_at(k as f64 * 0.025)).norm() < 1e-9);
        for (i, r) in s.scan.ranges.iter().enumerate() {
            if !r.is_finite() {
                continue;
            }
            returns += 1;
            let p = room_from_sensor * point_in_sensor(&model, i, *r as f64);
            if walls
                .iter()
                .any(|(a, b)| geometry::distance_to_segment(&p, a, b) < 0.05)
            {
                on_surface += 1;
            }
        }
    }
    // Every return lies on a true surface, bar the mixed pixels at depth edges.
    assert!(
        on_surface as f64 > 0.97 * returns as f64,
        "{on_surface} of {returns}"
    );
    assert!(moving_sensor_scans(&room, &[], &model, &path, 0.0, f64::NAN, 1).is_empty());
}

/// The carried box is cast: while it is carried, exact sweeps differ from
/// those of the same walker without a box (the box hides the chest and shows
/// its own outline); before it is picked up and after it is put down, not at all.
#[test]
fn a_carried_box_is_seen_while_carried_only() {
    let scenario = scenarios::carrying_box();
    let entered = scenario.entered_stamp();
    let held = scenarios::carried_box();
    let mut bare = scenario.walkers.clone();
    bare[0].carrying = None;
    let (mut changed_held, mut changed_free) = (0usize, 0usize);
    for s in &scenario.sensors {
        let caster = SensorCaster::new(&scenario.room, &s.model, &s.room_from_sensor);
        for k in 0..250 {
            let t = k as f64 * 0.1;
            let with_box = caster.true_hits_walkers(entered + t, &scenario.walkers, entered);
            let without = caster.true_hits_walkers(entered + t, &bare, entered);
            let changed = with_box
                .iter()
                .zip(&without)
                .filter(|(a, b)| a.map(|h| h.range) != b.map(|h| h.range))
                .count();
            // A sweep lasts 27 ms: skip the ones that straddle a pick-up or put-down.
            let straddles = [held.from_s, held.until_s]
                .iter()
                .any(|e| (e - 0.03..e + 0.001).contains(&t));
            if straddles {
                continue;
            }
            if held.is_carried(t) {
                changed_held += changed;
            } else {
                changed_free += changed;
            }
        }
    }
    assert!(changed_held > 3000, "{changed_held} beams see the box");
    assert_eq!(changed_free, 0);
}
