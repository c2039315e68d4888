//! Geometry invariants of the core, checked on random inputs (proptest): poses, the
//! beam geometry, the total-least-squares line, the torso ellipse fit, and finite
//! output of the whole pipeline for finite input.

use std::f64::consts::{PI, TAU};

use lidarspace_core::mapping::lines::Moments;
use lidarspace_core::pipeline::cluster::Representative;
use lidarspace_core::pipeline::ellipse::{self, EllipseFit};
use lidarspace_core::pipeline::{RoomPipeline, Settings};
use lidarspace_core::sensor::{Scan, Sensor, SensorModel, point_in_sensor, pose};
use nalgebra::{Isometry2, Point2, Vector2};
use proptest::prelude::*;

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * (1.0 + a.abs().max(b.abs()))
}

fn close_points(a: &Point2<f64>, b: &Point2<f64>, tol: f64) -> bool {
    close(a.x, b.x, tol) && close(a.y, b.y, tol)
}

/// The difference of two angles wrapped into (−π, π].
fn angle_diff(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(TAU);
    if d > PI { d - TAU } else { d }
}

fn any_pose() -> impl Strategy<Value = Isometry2<f64>> {
    (-100.0..100.0f64, -100.0..100.0f64, -10.0..10.0f64).prop_map(|(x, y, t)| pose(x, y, t))
}

fn any_point() -> impl Strategy<Value = Point2<f64>> {
    (-100.0..100.0f64, -100.0..100.0f64).prop_map(|(x, y)| Point2::new(x, y))
}

/// Sensor models from a few beams to a UTM-30LX's 1081, over fans up to 360°.
fn any_model() -> impl Strategy<Value = SensorModel> {
    (2usize..1500, 0.1..TAU, -PI..PI).prop_map(|(beams, fan, start)| SensorModel {
        angle_min: start,
        angle_increment: fan / (beams - 1) as f64,
        beam_count: beams,
        time_increment: 1.0e-5,
        scan_time: 0.025,
        range_min: 0.1,
        range_max: 30.0,
    })
}

proptest! {
    #[test]
    fn pose_composition_and_inverse_round_trip(a in any_pose(), b in any_pose(), p in any_point()) {
        let ab = a * b;
        prop_assert!(close_points(&(ab * p), &(a * (b * p)), 1e-9));
        prop_assert!(close_points(&(a.inverse() * (a * p)), &p, 1e-9));
        prop_assert!(close_points(&a.inverse_transform_point(&(a * p)), &p, 1e-9));
        prop_assert!(close_points(&((ab.inverse() * ab) * p), &p, 1e-9));
        // Angles add, modulo a turn; distances are kept.
        prop_assert!(angle_diff(ab.rotation.angle(), a.rotation.angle() + b.rotation.angle()).abs() < 1e-9);
        let q = Point2::new(p.y, -p.x);
        prop_assert!(close(nalgebra::distance(&(a * p), &(a * q)), nalgebra::distance(&p, &q), 1e-9));
    }

    #[test]
    fn pose_keeps_its_translation_and_wrapped_angle(x in -1e5..1e5f64, y in -1e5..1e5f64, theta in -50.0..50.0f64) {
        let p = pose(x, y, theta);
        prop_assert_eq!(p.translation.vector, Vector2::new(x, y));
        prop_assert!(angle_diff(p.rotation.angle(), theta).abs() < 1e-9);
        prop_assert!(close_points(&(p * Point2::origin()), &Point2::new(x, y), 1e-12));
    }

    #[test]
    fn beam_index_and_angle_correspond(model in any_model()) {
        let n = model.beam_count;
        prop_assert_eq!(
            SensorModel::beam_count_for(model.angle_min, model.beam_angle(n - 1), model.angle_increment),
            Some(n)
        );
        for i in [0, 1, n / 2, n - 2, n - 1] {
            let angle = model.beam_angle(i);
            let back = ((angle - model.angle_min) / model.angle_increment).round();
            prop_assert_eq!(back as usize, i);
            prop_assert!(model.beam_angle(i + 1) > angle);
        }
    }

    #[test]
    fn a_beam_point_goes_to_the_room_and_back(
        model in any_model(), room_from_sensor in any_pose(), beam in 0usize..1500, range in 0.1..30.0f64
    ) {
        let i = beam % model.beam_count;
        let in_sensor = point_in_sensor(&model, i, range);
        prop_assert!(close(in_sensor.coords.norm(), range, 1e-12));
        prop_assert!(angle_diff(in_sensor.y.atan2(in_sensor.x), model.beam_angle(i)).abs() < 1e-9);
        let in_room = room_from_sensor * in_sensor;
        prop_assert!(close(nalgebra::distance(&in_room, &(room_from_sensor * Point2::origin())), range, 1e-9));
        let back = room_from_sensor.inverse_transform_point(&in_room);
        prop_assert!(close_points(&back, &in_sensor, 1e-9));
    }

    #[test]
    fn collinear_points_fit_their_line_exactly(
        origin in any_point(), heading in -PI..PI,
        ts in proptest::collection::vec(-20.0..20.0f64, 2..60)
    ) {
        let spread = ts.iter().cloned().fold(f64::NEG_INFINITY, f64::max)
            - ts.iter().cloned().fold(f64::INFINITY, f64::min);
        prop_assume!(spread > 0.05);
        let direction = Vector2::new(heading.cos(), heading.sin());
        let points: Vec<Point2<f64>> = ts.iter().map(|t| origin + direction * *t).collect();
        let line = Moments::of(&points).line().expect("a line through distinct points");
        // Parallel (either sense), through every point, with no residual.
        prop_assert!(line.direction.perp(&direction).abs() < 1e-9, "{:?}", line.direction);
        prop_assert!((line.direction.norm() - 1.0).abs() < 1e-12);
        for p in &points {
            prop_assert!(line.distance(p).abs() < 1e-7 * (1.0 + origin.coords.norm()));
        }
        prop_assert!(line.residual_variance < 1e-12 * (1.0 + origin.coords.norm_squared()));
    }

    #[test]
    fn merged_moments_equal_the_moments_of_the_union(
        a in proptest::collection::vec(any_point(), 0..30),
        b in proptest::collection::vec(any_point(), 0..30),
    ) {
        let union: Vec<Point2<f64>> = a.iter().chain(&b).copied().collect();
        let merged = Moments::of(&a).merged(&Moments::of(&b));
        let whole = Moments::of(&union);
        prop_assert_eq!(merged.n, whole.n);
        for (m, w) in [(merged.mean_x, whole.mean_x), (merged.mean_y, whole.mean_y),
                       (merged.sxx, whole.sxx), (merged.sxy, whole.sxy), (merged.syy, whole.syy)] {
            prop_assert!(close(m, w, 1e-9), "{merged:?} vs {whole:?}");
        }
    }
}

/// Representatives of the arc of the ellipse (centre, theta, a, b) that `sensor` sees.
fn visible_arc(
    centre: Point2<f64>,
    theta: f64,
    (a, b): (f64, f64),
    sensor: Point2<f64>,
    index: usize,
) -> Vec<Representative> {
    let (s, c) = theta.sin_cos();
    let mut out = Vec::new();
    for k in 0..72 {
        let t = k as f64 * TAU / 72.0;
        let (u, v) = (a * t.cos(), b * t.sin());
        let p = Point2::new(centre.x + c * u - s * v, centre.y + s * u + c * v);
        let (nu, nv) = (t.cos() / a, t.sin() / b);
        let normal = Vector2::new(c * nu - s * nv, s * nu + c * nv);
        let ray = p - sensor;
        if normal.dot(&ray) < 0.0 {
            let ray = ray.normalize();
            out.push(Representative {
                x: p.x,
                y: p.y,
                weight: 3.0,
                ray_x: ray.x,
                ray_y: ray.y,
                sensors: 1 << index,
                track: None,
            });
        }
    }
    out
}

/// The same representatives seen in another frame: positions and rays moved by `t`.
fn moved(reps: &[Representative], t: &Isometry2<f64>) -> Vec<Representative> {
    reps.iter()
        .map(|r| {
            let p = t * Point2::new(r.x, r.y);
            let ray = t * Vector2::new(r.ray_x, r.ray_y);
            Representative {
                x: p.x,
                y: p.y,
                ray_x: ray.x,
                ray_y: ray.y,
                ..*r
            }
        })
        .collect()
}

fn fit_all(reps: &[Representative]) -> Option<EllipseFit> {
    let members: Vec<usize> = (0..reps.len()).collect();
    ellipse::fit(reps, &members, &Settings::default().torso_model(), None)
}

proptest! {
    // Seeded, like everything here: every run checks the same cases.
    #![proptest_config(ProptestConfig {
        rng_seed: proptest::test_runner::RngSeed::Fixed(20261214),
        ..ProptestConfig::with_cases(64)
    })]

    #[test]
    fn ellipse_fit_of_exact_arcs_recovers_the_centre_in_any_frame(
        cx in 1.0..6.0f64, cy in 1.0..4.0f64, theta in -PI..PI,
        a in 0.17..0.25f64, b in 0.10..0.15f64, frame in any_pose()
    ) {
        let centre = Point2::new(cx, cy);
        // Three sensors around the person, as in a room with sensors on three walls.
        let sensors = [Point2::new(0.0, 0.0), Point2::new(6.8, 0.0), Point2::new(3.4, 5.2)];
        let reps: Vec<Representative> = sensors
            .iter()
            .enumerate()
            .flat_map(|(k, s)| visible_arc(centre, theta, (a, b), *s, k))
            .collect();
        let fit = fit_all(&reps).expect("a fit");
        let error = nalgebra::distance(&Point2::new(fit.x, fit.y), &centre);
        prop_assert!(error < 0.01, "centre off by {error} m: {fit:?}");
        prop_assert_eq!(fit.sensor_count, 3);

        // Moving the input moves the fit with it. Not to float precision: the Gauss-Newton
        // fit may settle in a slightly different spot of its (flat) cost, so to 2 mm.
        let fit_moved = fit_all(&moved(&reps, &frame)).expect("a fit");
        let expected = frame * Point2::new(fit.x, fit.y);
        let drift = nalgebra::distance(&Point2::new(fit_moved.x, fit_moved.y), &expected);
        prop_assert!(drift < 0.002, "moved fit off by {drift} m: {fit:?} vs {fit_moved:?}");
        prop_assert_eq!(fit_moved.sensor_count, 3);
    }

    #[test]
    fn finite_scans_give_finite_people_and_points(
        pose_xyt in (-50.0..50.0f64, -50.0..50.0f64, -PI..PI),
        scans in proptest::collection::vec(
            (0.0..0.2f64, proptest::collection::vec(proptest::num::f32::NORMAL | proptest::num::f32::ZERO | proptest::num::f32::SUBNORMAL, 64)),
            1..60
        )
    ) {
        let model = SensorModel {
            angle_min: -1.5,
            angle_increment: 3.0 / 63.0,
            beam_count: 64,
            time_increment: 1.0e-5,
            scan_time: 0.025,
            range_min: 0.1,
            range_max: 30.0,
        };
        let sensor = Sensor {
            id: "s".into(),
            model,
            room_from_sensor: pose(pose_xyt.0, pose_xyt.1, pose_xyt.2),
        };
        let mut pipeline = RoomPipeline::new(vec![sensor], Settings::default());
        let mut stamp = 1.765e9;
        let mut frames = Vec::new();
        for (step, ranges) in scans {
            stamp += step;
            let out = pipeline.process(&Scan { sensor: 0, stamp, ranges, room_from_sensor: None });
            prop_assert!(out.foreground.iter().all(|p| p.x.is_finite() && p.y.is_finite()));
            frames.extend(out.frames);
        }
        frames.extend(pipeline.finish());
        for f in &frames {
            prop_assert!(f.stamp.is_finite());
            for p in &f.people {
                prop_assert!([p.x, p.y, p.vx, p.vy].iter().all(|v| v.is_finite()), "{p:?}");
            }
        }
    }
}
