//! RoomPipeline end to end on simulated scenarios: order invariance, hostile
//! input, the background accessor, and looser versions of the accuracy bars
//! of `benches/accuracy.rs` (shortened scenarios, so this runs in CI in debug).

use lidarspace_core::eval::{evaluate, run_scenario};
use lidarspace_core::pipeline::{Frame, RoomPipeline, Settings};
use lidarspace_core::sensor::Scan;
use lidarspace_core::sim::{Scenario, Simulator, scenarios};

fn shortened(mut scenario: Scenario, walking_s: f64) -> Scenario {
    scenario.duration_s = scenario.empty_lead_s + walking_s;
    scenario
}

fn run(sensors: &[lidarspace_core::sensor::Sensor], scans: &[&Scan]) -> Vec<Frame> {
    let mut pipeline = RoomPipeline::new(sensors.to_vec(), Settings::default());
    let mut frames = Vec::new();
    for scan in scans {
        frames.extend(pipeline.process(scan).frames);
    }
    frames.extend(pipeline.finish());
    frames
}

#[test]
fn frames_do_not_depend_on_how_sensors_interleave() {
    let scenario = shortened(scenarios::three_rectangles(), 3.0);
    let sensors = scenario.sensors.clone();
    let scans: Vec<Scan> = Simulator::new(scenario, 3).map(|s| s.scan).collect();
    let in_order: Vec<&Scan> = scans.iter().collect();
    // The service's batches: sensor A's 4 scans, then B's, then C's, and so on.
    let mut per_sensor: Vec<Vec<&Scan>> = vec![Vec::new(); sensors.len()];
    for s in &scans {
        per_sensor[s.sensor].push(s);
    }
    let mut chunked = Vec::new();
    let longest = per_sensor.iter().map(|v| v.len()).max().unwrap_or(0);
    for start in (0..longest).step_by(4) {
        for list in &per_sensor {
            chunked.extend(list.iter().skip(start).take(4));
        }
    }
    assert_eq!(chunked.len(), scans.len());
    let a = run(&sensors, &in_order);
    let b = run(&sensors, &chunked);
    assert!(a.len() > 100);
    assert!(a.iter().any(|f| f.people.len() == 3), "people are tracked");
    assert_eq!(a, b);
    // Stamps strictly increase; ids start at 1.
    assert!(a.windows(2).all(|w| w[0].stamp < w[1].stamp));
    let min_id = a.iter().flat_map(|f| &f.people).map(|p| p.track_id).min();
    assert_eq!(min_id, Some(1));
}

#[test]
fn hostile_scans_are_ignored_without_panicking() {
    let scenario = shortened(scenarios::line(), 0.5);
    let sensors = scenario.sensors.clone();
    let mut pipeline = RoomPipeline::new(sensors.clone(), Settings::default());
    let good: Vec<Scan> = Simulator::new(scenario, 1)
        .map(|s| s.scan)
        .take(30)
        .collect();
    let n = sensors[0].model.beam_count;
    let base = good[0].stamp;
    let hostile = [
        Scan {
            sensor: 0,
            stamp: base,
            ranges: vec![1.0; 10],
            room_from_sensor: None,
        },
        Scan {
            sensor: 7,
            stamp: base,
            ranges: vec![1.0; n],
            room_from_sensor: None,
        },
        Scan {
            sensor: 0,
            stamp: f64::NAN,
            ranges: vec![1.0; n],
            room_from_sensor: None,
        },
        Scan {
            sensor: 0,
            stamp: f64::INFINITY,
            ranges: vec![1.0; n],
            room_from_sensor: None,
        },
        Scan {
            sensor: 0,
            stamp: 1e300,
            ranges: vec![1.0; n],
            room_from_sensor: None,
        },
        Scan {
            sensor: 1,
            stamp: base,
            ranges: vec![f32::NAN; n],
            room_from_sensor: None,
        },
        Scan {
            sensor: 2,
            stamp: base + 0.001,
            ranges: vec![f32::INFINITY; n],
            room_from_sensor: Some(lidarspace_core::sensor::pose(f64::NAN, 0.0, 0.0)),
        },
        Scan {
            sensor: 2,
            stamp: base + 0.002,
            ranges: (0..n)
                .map(|i| if i % 2 == 0 { f32::NEG_INFINITY } else { 1e30 })
                .collect(),
            room_from_sensor: None,
        },
    ];
    for scan in &hostile {
        let _ = pipeline.process(scan);
    }
    for scan in &good {
        let _ = pipeline.process(scan);
    }
    // A repeated (older) stamp is ignored too.
    let out = pipeline.process(&good[0]);
    assert!(out.frames.is_empty() && out.foreground.is_empty());
    let _ = pipeline.finish();
}

#[test]
fn background_is_available_once_learned() {
    let scenario = shortened(scenarios::line(), 0.5);
    let sensors = scenario.sensors.clone();
    let learn_s = Settings::default().background_learn_s;
    let mut pipeline = RoomPipeline::new(sensors.clone(), Settings::default());
    let start = scenario.start_stamp;
    let mut seen_none = false;
    for sim in Simulator::new(scenario, 1) {
        let _ = pipeline.process(&sim.scan);
        if sim.scan.sensor == 0 && sim.scan.stamp < start + learn_s - 0.1 {
            seen_none |= pipeline.background(0).is_none();
        }
    }
    assert!(seen_none);
    let background = pipeline
        .background(0)
        .expect("learned after the learning time");
    assert_eq!(background.len(), sensors[0].model.beam_count);
    // The paper room is closed: nearly every beam of the empty room has a wall.
    let finite = background.iter().filter(|r| r.is_finite()).count();
    assert!(finite > background.len() * 9 / 10);
    assert!(pipeline.background(9).is_none());
}

/// Looser bars than the accuracy bench, on shortened scenarios (6 s of walking,
/// so torso sizes are still being learned): ≤ 1.5 cm on the paper's five (one 1.7),
/// ≤ 5 cm on the others, MOTA ≥ 0.95, no identity switch on the paper's five.
fn check(scenario: Scenario, walking_s: f64, error_bar_cm: f64, no_switches: bool) {
    let scenario = shortened(scenario, walking_s);
    let (frames, truth) = run_scenario(&scenario, 5, &Settings::default());
    let e = evaluate(&frames, &truth, 0.3);
    for (p, m) in e.mean_error_cm.iter().enumerate() {
        let m = m.unwrap_or(f64::INFINITY);
        assert!(
            m <= error_bar_cm,
            "{} P{}: {m:.2} cm ({e:?})",
            scenario.name,
            p + 1
        );
    }
    assert!(e.mota >= 0.95, "{}: MOTA {} ({e:?})", scenario.name, e.mota);
    if no_switches {
        assert_eq!(e.id_switches, 0, "{}: {e:?}", scenario.name);
    }
}

#[test]
fn accuracy_one_person_on_a_line() {
    check(scenarios::line(), 6.0, 1.5, true);
}

#[test]
fn accuracy_one_person_on_a_rectangle() {
    check(scenarios::rectangle(), 6.0, 1.5, true);
}

#[test]
fn accuracy_one_person_on_a_circle() {
    check(scenarios::circle(), 6.0, 1.5, true);
}

#[test]
fn accuracy_two_people_face_to_face() {
    check(scenarios::face_to_face(), 6.0, 1.5, true);
}

#[test]
fn accuracy_three_people_on_rectangles() {
    // 1.7 cm: with tracks confirmed at 3 detections (for zone occupancy), the
    // second person's first, not yet settled fits count (1.59 cm; 1.38 at 4).
    check(scenarios::three_rectangles(), 6.0, 1.7, true);
}

#[test]
fn accuracy_crowd_of_six() {
    check(scenarios::crowd_of_six(), 6.0, 5.0, false);
}

#[test]
fn accuracy_one_person_standing_still() {
    check(scenarios::standing_still(), 6.0, 5.0, false);
}

#[test]
fn accuracy_two_people_side_by_side() {
    check(scenarios::side_by_side(), 6.0, 5.0, false);
}

#[test]
fn accuracy_people_present_before_the_background() {
    check(scenarios::present_at_start(), 6.0, 5.0, false);
}

#[test]
fn accuracy_people_entering_and_leaving() {
    check(scenarios::enter_and_leave(), 12.0, 5.0, false);
}

#[test]
fn a_person_who_walked_in_and_stands_still_outlasts_the_absorb_time() {
    use lidarspace_core::sim::{Path, Walker};
    // Walks for 5 s, then stands (a second walker takes over at the same spot)
    // for 15 s; untracked static objects are absorbed after 3 s.
    let mut scenario = scenarios::standing_still();
    let walk = Path::Line {
        a: nalgebra::Point2::new(1.5, 2.0),
        b: nalgebra::Point2::new(4.5, 2.0),
        speed: 1.0,
    };
    let walker = Walker::new(walk.clone())
        .with_torso(0.46, 0.27)
        .with_presence(0.0, 5.0);
    let stop = walker.centre_at(5.0);
    let stander = Walker::new(Path::Stand {
        at: stop,
        heading: 0.0,
    })
    .with_torso(0.46, 0.27)
    .with_presence(5.0, f64::INFINITY);
    scenario.walkers = vec![walker, stander];
    scenario.duration_s = scenario.empty_lead_s + 20.0;
    let settings = Settings {
        furniture_absorb_s: 3.0,
        ..Settings::default()
    };
    let (frames, truth) = run_scenario(&scenario, 2, &settings);
    let first = frames
        .iter()
        .position(|f| f.stamp > scenario.end_stamp() - 3.0)
        .unwrap();
    let late = frames.len() - first;
    assert!(late > 50);
    let e = evaluate(&frames[first..], &truth[first..], 0.3);
    assert_eq!(e.present_frames.get(1), Some(&late));
    assert!(
        e.matched_frames[1] as f64 >= 0.95 * late as f64,
        "the standing person dissolved: {e:?}"
    );
    assert!(e.mean_error_cm[1].is_some_and(|m| m < 2.0), "{e:?}");
    // One identity from walking to standing.
    let ids: std::collections::BTreeSet<u64> = frames
        .iter()
        .flat_map(|f| f.people.iter().map(|p| p.track_id))
        .collect();
    assert_eq!(ids.len(), 1, "{ids:?}");
}

#[test]
fn furniture_put_down_becomes_background() {
    // An empty room; from 3 s on, sensor 0 sees a new static object at 2 m.
    let mut scenario = scenarios::line();
    scenario.walkers.clear();
    scenario.duration_s = 14.0;
    let sensors = scenario.sensors.clone();
    let start = scenario.start_stamp;
    let settings = Settings {
        furniture_absorb_s: 2.0,
        ..Settings::default()
    };
    let mut pipeline = RoomPipeline::new(sensors, settings);
    let mut frames = Vec::new();
    let mut seen_object = false;
    for sim in Simulator::new(scenario, 4) {
        let mut scan = sim.scan;
        if scan.sensor == 0 && scan.stamp > start + 3.0 {
            for r in &mut scan.ranges[500..=530] {
                *r = 2.0;
            }
        }
        let out = pipeline.process(&scan);
        seen_object |= scan.sensor == 0 && out.foreground.len() > 20;
        frames.extend(out.frames);
    }
    frames.extend(pipeline.finish());
    assert!(seen_object, "the new object was foreground at first");
    let end = start + 14.0;
    let late: Vec<&Frame> = frames.iter().filter(|f| f.stamp > end - 2.0).collect();
    assert!(late.len() > 50);
    assert!(late.iter().all(|f| f.people.is_empty()), "still a person");
}
