//! Calibration against the simulator: the paper's room and sensors, a rod of
//! 8 mm radius at five spots, ten scans per placement, UTM-30LX noise.

use nalgebra::{Isometry2, Point2};
use rand::SeedableRng;
use rand_pcg::Pcg64;

use super::*;
use crate::sensor::Sensor;
use crate::sim::{NoiseModel, Obstacle, Room, SensorCaster, paper_sensors};

/// Five spots spread over the free part of the paper room (the spread fixes the
/// angles; placement 0 and 1 are 3.7 m apart and near a sensor each, for the gauge).
fn spots() -> Vec<Point2<f64>> {
    vec![
        Point2::new(1.4, 1.2),
        Point2::new(5.1, 1.1),
        Point2::new(3.4, 3.6),
        Point2::new(1.5, 3.2),
        Point2::new(4.4, 3.0),
    ]
}

/// What a test wants the simulated session to contain.
struct Session {
    room: Room,
    sensors: Vec<Sensor>,
    spots: Vec<Point2<f64>>,
    scans_per_placement: usize,
    /// Extra obstacles present in every placement but not in the background.
    clutter: Vec<Obstacle>,
    /// `(sensor, placement)` pairs whose scans are left out.
    missing: Vec<(usize, usize)>,
    seed: u64,
}

impl Session {
    fn paper(seed: u64) -> Self {
        Session {
            room: Room::paper_room(),
            sensors: paper_sensors(),
            spots: spots(),
            scans_per_placement: 10,
            clutter: Vec::new(),
            missing: Vec::new(),
            seed,
        }
    }

    /// Models, background and placements (all positions unknown).
    fn record(&self) -> (Vec<SensorModel>, Vec<RodScan>, Vec<Placement>) {
        let mut rng = Pcg64::seed_from_u64(self.seed);
        let noise = NoiseModel::utm30lx();
        let casters: Vec<SensorCaster> = self
            .sensors
            .iter()
            .map(|s| SensorCaster::new(&self.room, &s.model, &s.room_from_sensor))
            .collect();
        let models = self.sensors.iter().map(|s| s.model.clone()).collect();
        let mut stamp = 1_700_000_000.0;
        let mut background = Vec::new();
        // The empty room is recorded for ten scans whatever the placements use.
        for _ in 0..10 {
            for (s, caster) in casters.iter().enumerate() {
                let ranges = caster.cast_with(stamp, &|_| Vec::new(), &noise, &mut rng);
                background.push(RodScan { sensor: s, ranges });
            }
            stamp += 0.025;
        }
        let placements = self
            .spots
            .iter()
            .enumerate()
            .map(|(j, spot)| {
                let mut scene = self.clutter.clone();
                scene.push(Obstacle::Circle {
                    centre: *spot,
                    radius: 0.008,
                });
                let mut scans = Vec::new();
                for _ in 0..self.scans_per_placement {
                    for (s, caster) in casters.iter().enumerate() {
                        if self.missing.contains(&(s, j)) {
                            continue;
                        }
                        let ranges = caster.cast_with(stamp, &|_| scene.clone(), &noise, &mut rng);
                        scans.push(RodScan { sensor: s, ranges });
                    }
                    stamp += 0.025;
                }
                Placement {
                    position: None,
                    scans,
                }
            })
            .collect();
        (models, background, placements)
    }
}

/// Position error (m) and angle error (rad) of a solved pose against the truth.
fn pose_error(solved: &Isometry2<f64>, truth: &Isometry2<f64>) -> (f64, f64) {
    let dp = (solved.translation.vector - truth.translation.vector).norm();
    let da = (solved.rotation.angle() - truth.rotation.angle())
        .sin()
        .asin()
        .abs();
    (dp, da)
}

/// The room frame the gauge defines: placement 0 at the origin, placement 1 on +x.
fn gauge_from_room(p0: Point2<f64>, p1: Point2<f64>) -> Isometry2<f64> {
    let axis = p1 - p0;
    Isometry2::rotation(-axis.y.atan2(axis.x)) * Isometry2::translation(-p0.x, -p0.y)
}

fn assert_within_bars(label: &str, result: &Calibration, truth: &[Isometry2<f64>]) {
    assert_within(label, result, truth, 0.01, 0.2);
}

/// Every pose within `max_m` and `max_deg` of the truth, and small residuals.
fn assert_within(
    label: &str,
    result: &Calibration,
    truth: &[Isometry2<f64>],
    max_m: f64,
    max_deg: f64,
) {
    for (s, (solved, truth)) in result.sensors.iter().zip(truth).enumerate() {
        let (dp, da) = pose_error(&solved.room_from_sensor, truth);
        println!(
            "{label}: sensor {s}: position error {:.1} mm, angle error {:.3}°, residual {:.1} mm, seen {}",
            dp * 1e3,
            da.to_degrees(),
            solved.residual_m * 1e3,
            solved.placements_seen
        );
        assert!(dp < max_m, "{label}: sensor {s} position error {dp} m");
        assert!(
            da.to_degrees() < max_deg,
            "{label}: sensor {s} angle error {}°",
            da.to_degrees()
        );
        assert!(solved.residual_m.is_finite() && solved.residual_m < 0.02);
    }
    println!("{label}: rms {:.1} mm", result.rms_m * 1e3);
    assert!(result.rms_m.is_finite() && result.rms_m < 0.02);
}

#[test]
fn known_spots_give_every_pose_within_1_cm_and_0_2_degrees() {
    for seed in [1, 2, 3] {
        let session = Session::paper(seed);
        let (models, background, mut placements) = session.record();
        for (p, spot) in placements.iter_mut().zip(&session.spots) {
            p.position = Some(*spot);
        }
        let result = calibrate(
            &models,
            &background,
            &placements,
            &CalibrationSettings::default(),
        )
        .expect("calibration succeeds");
        let truth: Vec<_> = session.sensors.iter().map(|s| s.room_from_sensor).collect();
        assert_within_bars(&format!("known, seed {seed}"), &result, &truth);
        assert_eq!(result.placements, session.spots);
    }
}

#[test]
fn unknown_spots_give_every_pose_within_bars_in_the_gauge_frame() {
    for seed in [4, 5, 6] {
        let session = Session::paper(seed);
        let (models, background, placements) = session.record();
        let result = calibrate(
            &models,
            &background,
            &placements,
            &CalibrationSettings::default(),
        )
        .expect("calibration succeeds");
        let gauge = gauge_from_room(session.spots[0], session.spots[1]);
        let truth: Vec<_> = session
            .sensors
            .iter()
            .map(|s| gauge * s.room_from_sensor)
            .collect();
        assert_within_bars(&format!("unknown, seed {seed}"), &result, &truth);
        // The gauge holds exactly, and every spot is recovered.
        assert_eq!(result.placements[0], Point2::origin());
        assert_eq!(result.placements[1].y, 0.0);
        assert!(result.placements[1].x > 0.0);
        for (solved, spot) in result.placements.iter().zip(&session.spots) {
            let err = (solved - gauge * spot).norm();
            assert!(err < 0.01, "spot error {err} m");
        }
    }
}

#[test]
fn mixed_known_and_unknown_spots_anchor_the_room_frame() {
    let session = Session::paper(7);
    let (models, background, mut placements) = session.record();
    // Two known spots 4.2 m apart anchor the frame; the other three are solved.
    for j in [1, 3] {
        placements[j].position = Some(session.spots[j]);
    }
    let result = calibrate(
        &models,
        &background,
        &placements,
        &CalibrationSettings::default(),
    )
    .expect("calibration succeeds");
    let truth: Vec<_> = session.sensors.iter().map(|s| s.room_from_sensor).collect();
    assert_within_bars("mixed", &result, &truth);
    for j in [0, 2, 4] {
        assert!((result.placements[j] - session.spots[j]).norm() < 0.01);
    }
}

#[test]
fn an_occluded_view_is_normal_while_two_placements_remain() {
    let mut session = Session::paper(8);
    session.missing = vec![(2, 0), (2, 3), (0, 4)];
    let (models, background, mut placements) = session.record();
    for (p, spot) in placements.iter_mut().zip(&session.spots) {
        p.position = Some(*spot);
    }
    let result = calibrate(
        &models,
        &background,
        &placements,
        &CalibrationSettings::default(),
    )
    .expect("calibration succeeds");
    assert_eq!(result.sensors[0].placements_seen, 4);
    assert_eq!(result.sensors[2].placements_seen, 3);
    let truth: Vec<_> = session.sensors.iter().map(|s| s.room_from_sensor).collect();
    assert_within_bars("occluded", &result, &truth);
}

#[test]
fn furniture_missing_from_the_background_is_not_taken_for_the_rod() {
    let mut session = Session::paper(9);
    // A chair leg (2.4 cm) moved in after the background was recorded.
    session.clutter = vec![Obstacle::Circle {
        centre: Point2::new(2.8, 1.9),
        radius: 0.012,
    }];
    let (models, background, mut placements) = session.record();
    for (p, spot) in placements.iter_mut().zip(&session.spots) {
        p.position = Some(*spot);
    }
    let result = calibrate(
        &models,
        &background,
        &placements,
        &CalibrationSettings::default(),
    )
    .expect("calibration succeeds");
    let truth: Vec<_> = session.sensors.iter().map(|s| s.room_from_sensor).collect();
    assert_within_bars("clutter", &result, &truth);
}

#[test]
fn a_placement_no_sensor_sees_is_rod_not_found() {
    let mut session = Session::paper(10);
    // Placement 3 inside the pillar: every beam stops at the pillar first.
    session.spots[3] = Point2::new(5.6, 2.2);
    let (models, background, placements) = session.record();
    let err = calibrate(
        &models,
        &background,
        &placements,
        &CalibrationSettings::default(),
    )
    .expect_err("rod hidden");
    assert_eq!(
        err,
        CalibrationError::RodNotFound {
            sensor: 0,
            placement: 3
        }
    );
}

#[test]
fn a_sensor_that_sees_one_placement_is_too_few() {
    let mut session = Session::paper(11);
    session.missing = (1..5).map(|j| (1, j)).collect();
    let (models, background, placements) = session.record();
    let err = calibrate(
        &models,
        &background,
        &placements,
        &CalibrationSettings::default(),
    )
    .expect_err("too few");
    assert_eq!(
        err,
        CalibrationError::TooFewPlacements { sensor: 1, seen: 1 }
    );
    // No placements at all: the first sensor sees none.
    let err =
        calibrate(&models, &background, &[], &CalibrationSettings::default()).expect_err("none");
    assert_eq!(
        err,
        CalibrationError::TooFewPlacements { sensor: 0, seen: 0 }
    );
}

fn degenerate_detail(err: CalibrationError) -> String {
    match err {
        CalibrationError::Degenerate { detail } => detail,
        other => panic!("expected Degenerate, got {other:?}"),
    }
}

#[test]
fn one_spot_for_every_placement_is_degenerate() {
    let mut session = Session::paper(12);
    session.spots = vec![Point2::new(3.0, 2.0); 3];
    session.scans_per_placement = 3;
    let (models, background, mut placements) = session.record();
    let detail = degenerate_detail(
        calibrate(
            &models,
            &background,
            &placements,
            &CalibrationSettings::default(),
        )
        .unwrap_err(),
    );
    assert!(
        detail.contains("sensor 0") && detail.contains("distinct"),
        "{detail}"
    );
    for p in placements.iter_mut() {
        p.position = Some(Point2::new(3.0, 2.0));
    }
    let detail = degenerate_detail(
        calibrate(
            &models,
            &background,
            &placements,
            &CalibrationSettings::default(),
        )
        .unwrap_err(),
    );
    assert!(detail.contains("known positions"), "{detail}");
}

#[test]
fn spots_too_close_for_the_angle_are_degenerate() {
    let mut session = Session::paper(13);
    session.spots = vec![Point2::new(3.4, 1.8), Point2::new(3.49, 1.8)];
    session.scans_per_placement = 3;
    let (models, background, mut placements) = session.record();
    for (p, spot) in placements.iter_mut().zip(&session.spots) {
        p.position = Some(*spot);
    }
    let detail = degenerate_detail(
        calibrate(
            &models,
            &background,
            &placements,
            &CalibrationSettings::default(),
        )
        .unwrap_err(),
    );
    assert!(detail.contains("angle of sensor"), "{detail}");
}

#[test]
fn spots_on_one_line_through_a_sensor_still_fix_its_pose() {
    // Collinear with sensor c (the line x = 3.4 below it); two distinct points fix a
    // 2-D rigid pose, so this is not degenerate with range and bearing.
    let mut session = Session::paper(14);
    session.spots = vec![
        Point2::new(3.4, 1.0),
        Point2::new(3.4, 3.4),
        Point2::new(3.4, 2.6),
        Point2::new(3.4, 1.8),
    ];
    let (models, background, mut placements) = session.record();
    for (p, spot) in placements.iter_mut().zip(&session.spots) {
        p.position = Some(*spot);
    }
    let result = calibrate(
        &models,
        &background,
        &placements,
        &CalibrationSettings::default(),
    )
    .expect("collinear spots calibrate");
    let truth: Vec<_> = session.sensors.iter().map(|s| s.room_from_sensor).collect();
    // Spots on one line fix the angles less well than spread ones (the across-beam
    // quantisation is not averaged over a second direction): looser bars.
    assert_within("collinear", &result, &truth, 0.025, 0.4);

    // The same with the spots unknown: still determined, in the gauge frame.
    for p in placements.iter_mut() {
        p.position = None;
    }
    let result = calibrate(
        &models,
        &background,
        &placements,
        &CalibrationSettings::default(),
    )
    .expect("collinear unknown spots calibrate");
    let gauge = gauge_from_room(session.spots[0], session.spots[1]);
    let truth: Vec<_> = truth.iter().map(|t| gauge * t).collect();
    assert_within("collinear, unknown", &result, &truth, 0.025, 0.4);
}

#[test]
fn unknown_spots_underdetermined_are_degenerate() {
    // Sensor 0 sees 0 and 1, sensor 1 sees 1 and 2, sensor 2 sees 2 and 3: a chain
    // sharing one spot per link, so sensor 1's angle is free.
    let mut session = Session::paper(15);
    session.spots = spots()[..4].to_vec();
    session.scans_per_placement = 3;
    session.missing = vec![(0, 2), (0, 3), (1, 0), (1, 3), (2, 0), (2, 1)];
    let (models, background, placements) = session.record();
    let detail = degenerate_detail(
        calibrate(
            &models,
            &background,
            &placements,
            &CalibrationSettings::default(),
        )
        .unwrap_err(),
    );
    assert!(detail.contains("sensor 1"), "{detail}");

    // A single known spot fixes no rotation.
    let mut placements = placements;
    placements[2].position = Some(session.spots[2]);
    let detail = degenerate_detail(
        calibrate(
            &models,
            &background,
            &placements,
            &CalibrationSettings::default(),
        )
        .unwrap_err(),
    );
    assert!(detail.contains("placement 2"), "{detail}");
}

#[test]
fn gauge_needs_placements_0_and_1_apart() {
    let mut session = Session::paper(16);
    session.spots = vec![
        Point2::new(2.0, 1.4),
        Point2::new(2.0, 1.4),
        Point2::new(3.2, 2.6),
        Point2::new(4.3, 3.1),
    ];
    session.scans_per_placement = 3;
    let (models, background, placements) = session.record();
    let detail = degenerate_detail(
        calibrate(
            &models,
            &background,
            &placements,
            &CalibrationSettings::default(),
        )
        .unwrap_err(),
    );
    assert!(detail.contains("placements 0 and 1"), "{detail}");
}

#[test]
fn malformed_input_is_bad_input_or_no_background_never_a_panic() {
    let mut session = Session::paper(17);
    session.scans_per_placement = 2;
    session.spots.truncate(3);
    let (models, background, placements) = session.record();
    let settings = CalibrationSettings::default();
    let is_bad = |r: Result<Calibration, CalibrationError>| {
        matches!(r, Err(CalibrationError::BadInput { .. }))
    };

    let mut short = placements.clone();
    short[1].scans[0].ranges.pop();
    assert!(is_bad(calibrate(&models, &background, &short, &settings)));
    let mut stranger = placements.clone();
    stranger[0].scans[0].sensor = 7;
    assert!(is_bad(calibrate(
        &models,
        &background,
        &stranger,
        &settings
    )));
    let mut nan_spot = placements.clone();
    nan_spot[0].position = Some(Point2::new(f64::NAN, 0.0));
    assert!(is_bad(calibrate(
        &models,
        &background,
        &nan_spot,
        &settings
    )));
    let mut empty = placements.clone();
    empty[2].scans.clear();
    assert!(is_bad(calibrate(&models, &background, &empty, &settings)));
    assert!(is_bad(calibrate(&[], &background, &placements, &settings)));
    let bad_settings = CalibrationSettings {
        rod_radius_m: f64::NAN,
        ..CalibrationSettings::default()
    };
    assert!(is_bad(calibrate(
        &models,
        &background,
        &placements,
        &bad_settings
    )));
    let mut bad_model = models.clone();
    bad_model[1].angle_increment = f64::INFINITY;
    assert!(is_bad(calibrate(
        &bad_model,
        &background,
        &placements,
        &settings
    )));

    let without_c: Vec<RodScan> = background
        .iter()
        .filter(|b| b.sensor != 2)
        .cloned()
        .collect();
    assert_eq!(
        calibrate(&models, &without_c, &placements, &settings),
        Err(CalibrationError::NoBackground { sensor: 2 })
    );

    // Garbage ranges everywhere: errors, not panics.
    let mut garbage = placements.clone();
    for (k, scan) in garbage
        .iter_mut()
        .flat_map(|p| p.scans.iter_mut())
        .enumerate()
    {
        for (i, r) in scan.ranges.iter_mut().enumerate() {
            *r = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -1.0, 1e30, 0.0][(i + k) % 6];
        }
    }
    assert!(calibrate(&models, &background, &garbage, &settings).is_err());
    let mut nan_background = background.clone();
    for b in nan_background.iter_mut() {
        b.ranges.iter_mut().for_each(|r| *r = f32::NAN);
    }
    assert!(calibrate(&models, &nan_background, &garbage, &settings).is_err());
}

#[test]
fn calibration_is_deterministic() {
    let session = Session::paper(18);
    let (models, background, placements) = session.record();
    let settings = CalibrationSettings::default();
    let a = calibrate(&models, &background, &placements, &settings);
    let b = calibrate(&models, &background, &placements, &settings);
    assert_eq!(a, b);
}

#[test]
fn every_sighting_is_near_the_true_rod_centre() {
    let session = Session::paper(1);
    let (models, background, placements) = session.record();
    let settings = CalibrationSettings::default();
    let mut seen = 0;
    for (s, sensor) in session.sensors.iter().enumerate() {
        let bg: Vec<&[f32]> = background
            .iter()
            .filter(|b| b.sensor == s)
            .map(|b| b.ranges.as_slice())
            .collect();
        let bg = detect::Background::from_scans(&models[s], &bg);
        for (j, p) in placements.iter().enumerate() {
            let scans: Vec<&[f32]> = p
                .scans
                .iter()
                .filter(|r| r.sensor == s)
                .map(|r| r.ranges.as_slice())
                .collect();
            let found = detect::rod_candidates(&models[s], &bg, &scans, &settings);
            let truth = sensor
                .room_from_sensor
                .inverse_transform_point(&session.spots[j]);
            let range = truth.coords.norm();
            for c in &found {
                let d = c.sighting.centre_in_sensor - truth;
                let e = d.norm();
                let u = truth.coords / range;
                println!(
                    "sensor {s} placement {j}: range {range:.2} m, {} beams, error {:.1} mm (along {:.1}, across {:.1})",
                    c.sighting.beams,
                    e * 1e3,
                    d.dot(&u) * 1e3,
                    (u.x * d.y - u.y * d.x) * 1e3
                );
                assert!(e < 0.015, "sensor {s} placement {j}: sighting {e} m off");
            }
            // Within 3.6 m the rod always spans a beam (the paper's figure).
            if range < 3.6 {
                assert_eq!(found.len(), 1, "sensor {s} placement {j} at {range} m");
            }
            seen += found.len();
        }
    }
    assert!(seen >= 12, "only {seen} of 15 sightings");
}

/// Per sensor over `seeds`, known or unknown spots: (mean, worst) position error
/// in metres, (mean, worst) angle error in degrees, and the mean RMS residual.
fn survey(seeds: std::ops::Range<u64>, unknown: bool) -> Vec<[f64; 5]> {
    let mut table = vec![[0.0; 5]; 3];
    let n = (seeds.end - seeds.start) as f64;
    for seed in seeds {
        let session = Session::paper(seed);
        let (models, background, mut placements) = session.record();
        let gauge = if unknown {
            gauge_from_room(session.spots[0], session.spots[1])
        } else {
            for (p, spot) in placements.iter_mut().zip(&session.spots) {
                p.position = Some(*spot);
            }
            Isometry2::identity()
        };
        let result = calibrate(
            &models,
            &background,
            &placements,
            &CalibrationSettings::default(),
        )
        .expect("calibration succeeds");
        for (s, (solved, sensor)) in result.sensors.iter().zip(&session.sensors).enumerate() {
            let (dp, da) = pose_error(&solved.room_from_sensor, &(gauge * sensor.room_from_sensor));
            let row = &mut table[s];
            row[0] += dp / n;
            row[1] = row[1].max(dp);
            row[2] += da.to_degrees() / n;
            row[3] = row[3].max(da.to_degrees());
            row[4] += result.rms_m / n;
        }
    }
    table
}

#[test]
fn twenty_seeds_all_within_1_cm_and_0_2_degrees() {
    for unknown in [false, true] {
        for (s, row) in survey(100..120, unknown).iter().enumerate() {
            println!(
                "unknown spots {unknown}, sensor {s}: position mean {:.1} worst {:.1} mm, angle mean {:.3} worst {:.3}°, rms {:.1} mm",
                row[0] * 1e3,
                row[1] * 1e3,
                row[2],
                row[3],
                row[4] * 1e3
            );
            assert!(row[1] < 0.01 && row[3] < 0.2, "sensor {s}: {row:?}");
        }
    }
}

mod no_panics {
    use super::*;
    use proptest::prelude::*;

    fn range() -> impl Strategy<Value = f32> {
        prop_oneof![
            Just(f32::NAN),
            Just(f32::INFINITY),
            Just(f32::NEG_INFINITY),
            Just(0.0_f32),
            Just(f32::MAX),
            -1.0_f32..40.0,
            1.0_f32..1.2,
        ]
    }

    fn small_model() -> SensorModel {
        SensorModel {
            beam_count: 12,
            angle_increment: 0.01,
            ..SensorModel::utm30lx()
        }
    }

    fn scans(sensors: usize) -> impl Strategy<Value = Vec<RodScan>> {
        prop::collection::vec(
            (0..sensors + 1, prop::collection::vec(range(), 11..14)),
            0..6,
        )
        .prop_map(|v| {
            v.into_iter()
                .map(|(sensor, ranges)| RodScan { sensor, ranges })
                .collect()
        })
    }

    fn position() -> impl Strategy<Value = Option<Point2<f64>>> {
        prop_oneof![
            Just(None),
            (-5.0..5.0, -5.0..5.0).prop_map(|(x, y)| Some(Point2::new(x, y))),
            Just(Some(Point2::new(f64::NAN, f64::INFINITY))),
        ]
    }

    proptest! {
        // Seeded, like everything here: every run checks the same cases.
        #![proptest_config(ProptestConfig {
            rng_seed: proptest::test_runner::RngSeed::Fixed(20261214),
            ..ProptestConfig::with_cases(200)
        })]
        #[test]
        fn arbitrary_input_gives_a_result_or_an_error(
            background in scans(2),
            placements in prop::collection::vec((position(), scans(2)), 0..5),
        ) {
            let models = vec![small_model(), small_model()];
            let placements: Vec<Placement> = placements
                .into_iter()
                .map(|(position, scans)| Placement { position, scans })
                .collect();
            if let Ok(result) = calibrate(&models, &background, &placements, &CalibrationSettings::default()) {
                prop_assert_eq!(result.sensors.len(), 2);
                prop_assert!(result.rms_m.is_finite());
            }
        }
    }
}
