//! Pipeline and map snapshots: a run cut anywhere, snapshotted, restored and
//! continued gives the uninterrupted run's frames and map bit for bit; bytes
//! of another version, configuration or corrupt bytes are refused, never misread.

use lidarspace_core::mapping::{MapBuilder, MapSettings};
use lidarspace_core::pipeline::{ClusterMethod, Frame, RoomPipeline, Settings};
use lidarspace_core::sensor::{Scan, Sensor};
use lidarspace_core::sim::{Scenario, Simulator, scenarios};
use lidarspace_core::snapshot::SnapshotError;

/// One room as the service's worker runs it: the pipeline, and a map fed with
/// sensor 0's scans as a moving sensor's (line store and grid) and the other
/// sensors' learned backgrounds once a second of scan time.
struct Room {
    pipeline: RoomPipeline,
    map: MapBuilder,
    background_sent: Vec<f64>,
}

/// Everything a run produced, as bits (so -0.0 and NaN compare exactly).
#[derive(Debug, PartialEq, Default)]
struct Output {
    frames: Vec<(u64, Vec<[u64; 5]>)>,
    map: Vec<[u64; 5]>,
    static_points: Vec<[u64; 2]>,
    map_version: u64,
}

fn frame_bits(frames: &[Frame]) -> Vec<(u64, Vec<[u64; 5]>)> {
    frames
        .iter()
        .map(|f| {
            let people = f
                .people
                .iter()
                .map(|p| {
                    [
                        p.track_id,
                        p.x.to_bits(),
                        p.y.to_bits(),
                        p.vx.to_bits(),
                        p.vy.to_bits(),
                    ]
                })
                .collect();
            (f.stamp.to_bits(), people)
        })
        .collect()
}

impl Room {
    fn new(sensors: &[Sensor], settings: &Settings) -> Room {
        Room {
            pipeline: RoomPipeline::new(sensors.to_vec(), settings.clone()),
            map: MapBuilder::new(MapSettings::default()),
            background_sent: vec![f64::NEG_INFINITY; sensors.len()],
        }
    }

    fn feed(&mut self, scans: &[Scan], out: &mut Output) {
        for scan in scans {
            let frames = self.pipeline.process(scan).frames;
            out.frames.extend(frame_bits(&frames));
            let sensor = self.pipeline.sensors()[scan.sensor].clone();
            if scan.sensor == 0 {
                self.map.add_scan(
                    &sensor.model,
                    &sensor.room_from_sensor,
                    scan.stamp,
                    &scan.ranges,
                );
            } else if scan.stamp - self.background_sent[scan.sensor] >= 1.0
                && let Some(bg) = self.pipeline.background(scan.sensor)
            {
                self.map
                    .set_background(scan.sensor, &sensor.model, &sensor.room_from_sensor, &bg);
                self.background_sent[scan.sensor] = scan.stamp;
            }
        }
    }

    fn finish(mut self, out: &mut Output) {
        out.frames.extend(frame_bits(&self.pipeline.finish()));
        out.map = self
            .map
            .segments()
            .iter()
            .map(|s| {
                [
                    s.x1.to_bits(),
                    s.y1.to_bits(),
                    s.x2.to_bits(),
                    s.y2.to_bits(),
                    s.support.to_bits(),
                ]
            })
            .collect();
        out.static_points = self
            .map
            .static_points()
            .iter()
            .map(|p| [p.x.to_bits(), p.y.to_bits()])
            .collect();
        out.map_version = self.map.version();
    }
}

fn shortened(mut scenario: Scenario, walking_s: f64) -> Scenario {
    scenario.duration_s = scenario.empty_lead_s + walking_s;
    scenario
}

/// Cuts the run at each index, snapshots, restores into a fresh room and
/// continues: the output equals the uninterrupted run's.
fn check_cuts(scenario: Scenario, seed: u64, settings: &Settings, cuts: &[f64]) {
    let sensors = scenario.sensors.clone();
    let scans: Vec<Scan> = Simulator::new(scenario, seed).map(|s| s.scan).collect();
    let mut whole = Output::default();
    let mut room = Room::new(&sensors, settings);
    room.feed(&scans, &mut whole);
    room.finish(&mut whole);
    assert!(
        whole.frames.iter().any(|f| !f.1.is_empty()),
        "people are tracked"
    );
    assert!(!whole.map.is_empty(), "a map is built");

    let mut mid_fusion = 0;
    for &share in cuts {
        let cut = ((scans.len() as f64 * share) as usize).min(scans.len());
        let mut out = Output::default();
        let mut room = Room::new(&sensors, settings);
        room.feed(&scans[..cut], &mut out);
        let pipeline_bytes = room.pipeline.snapshot();
        let map_bytes = room.map.snapshot();
        let mut restored = Room {
            pipeline: RoomPipeline::restore(sensors.clone(), settings.clone(), &pipeline_bytes)
                .expect("pipeline restores"),
            map: MapBuilder::restore(MapSettings::default(), &map_bytes).expect("map restores"),
            background_sent: room.background_sent.clone(),
        };
        // Canonical: the restored state snapshots to the same bytes.
        assert_eq!(restored.pipeline.snapshot(), pipeline_bytes, "cut {cut}");
        assert_eq!(restored.map.snapshot(), map_bytes, "cut {cut}");
        // A frame still gathering its scans at the cut (the fusion buffer).
        let mut probe =
            RoomPipeline::restore(sensors.clone(), settings.clone(), &pipeline_bytes).unwrap();
        if !probe.finish().is_empty() {
            mid_fusion += 1;
        }
        restored.feed(&scans[cut..], &mut out);
        restored.finish(&mut out);
        assert_eq!(out.frames.len(), whole.frames.len(), "cut at scan {cut}");
        assert!(
            out == whole,
            "cut at scan {cut} of {} diverged",
            scans.len()
        );
    }
    assert!(mid_fusion >= cuts.len() - 2, "cuts inside pending frames");
}

#[test]
fn three_people_continue_bit_for_bit_after_restores() {
    check_cuts(
        shortened(scenarios::three_rectangles(), 3.0),
        5,
        &Settings::default(),
        &[0.0, 0.05, 0.31, 0.5, 0.77, 0.999, 1.0],
    );
}

#[test]
fn people_entering_and_leaving_continue_bit_for_bit_with_mean_shift() {
    let settings = Settings {
        cluster_method: ClusterMethod::MeanShift,
        ..Settings::default()
    };
    let scenario = scenarios::enter_and_leave();
    let cuts = [0.2, 0.45, 0.7, 0.9];
    check_cuts(scenario, 11, &settings, &cuts);
}

fn fed_pipeline() -> (Vec<Sensor>, Vec<Scan>, RoomPipeline) {
    let scenario = shortened(scenarios::line(), 1.0);
    let sensors = scenario.sensors.clone();
    let scans: Vec<Scan> = Simulator::new(scenario, 2).map(|s| s.scan).collect();
    let mut pipeline = RoomPipeline::new(sensors.clone(), Settings::default());
    for s in &scans[..scans.len() / 2] {
        pipeline.process(s);
    }
    (sensors, scans, pipeline)
}

#[test]
fn snapshots_of_another_version_configuration_or_kind_are_refused() {
    let (sensors, _, pipeline) = fed_pipeline();
    let bytes = pipeline.snapshot();
    let settings = Settings::default();

    let mut newer = bytes.clone();
    newer[4] = newer[4].wrapping_add(1);
    assert!(matches!(
        RoomPipeline::restore(sensors.clone(), settings.clone(), &newer),
        Err(SnapshotError::Version { .. })
    ));

    let other_settings = Settings {
        track_gate_m: 0.6,
        ..Settings::default()
    };
    assert_eq!(
        RoomPipeline::restore(sensors.clone(), other_settings, &bytes).err(),
        Some(SnapshotError::Mismatch {
            kind: "room pipeline",
            what: "settings"
        })
    );

    let mut renamed = sensors.clone();
    renamed[0].id = "someone-else".into();
    assert!(matches!(
        RoomPipeline::restore(renamed, settings.clone(), &bytes),
        Err(SnapshotError::Mismatch {
            what: "sensors",
            ..
        })
    ));
    assert!(matches!(
        RoomPipeline::restore(sensors[..1].to_vec(), settings.clone(), &bytes),
        Err(SnapshotError::Mismatch { .. })
    ));

    // A map snapshot is not a pipeline snapshot, and the other way round.
    let map_bytes = MapBuilder::new(MapSettings::default()).snapshot();
    assert!(matches!(
        RoomPipeline::restore(sensors.clone(), settings.clone(), &map_bytes),
        Err(SnapshotError::NotASnapshot { .. })
    ));
    assert!(matches!(
        MapBuilder::restore(MapSettings::default(), &bytes),
        Err(SnapshotError::NotASnapshot { .. })
    ));
    let other_map = MapSettings {
        merge_gap_m: MapSettings::default().merge_gap_m * 2.0,
        ..MapSettings::default()
    };
    assert!(matches!(
        MapBuilder::restore(other_map, &map_bytes),
        Err(SnapshotError::Mismatch { .. })
    ));

    // A moved sensor (a calibration) is the same sensor: the pose is not compared.
    let mut moved = sensors.clone();
    moved[1].room_from_sensor.translation.vector.x += 0.5;
    assert!(RoomPipeline::restore(moved, settings, &bytes).is_ok());
}

#[test]
fn corrupt_snapshots_never_panic() {
    let (sensors, scans, pipeline) = fed_pipeline();
    let bytes = pipeline.snapshot();
    let later = &scans[scans.len() / 2..scans.len() / 2 + 12];
    let mut state = 0x9e37_79b9_7f4a_7c15_u64;
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let mut restored = 0;
    for _ in 0..300 {
        let mut bad = bytes.clone();
        for _ in 0..1 + next() % 3 {
            let at = 6 + (next() as usize) % (bad.len() - 6);
            bad[at] ^= 1 << (next() % 8);
        }
        if next() % 8 == 0 {
            bad.truncate((next() as usize) % bad.len());
        }
        if let Ok(mut p) = RoomPipeline::restore(sensors.clone(), Settings::default(), &bad) {
            restored += 1;
            for s in later {
                p.process(s);
            }
            p.finish();
        }
    }
    // Most single flips land in floats, which decode; the pipeline goes on.
    assert!(restored > 0);

    let mut map = MapBuilder::new(MapSettings::default());
    let sensor = &sensors[0];
    for s in scans.iter().filter(|s| s.sensor == 0).take(80) {
        map.add_scan(&sensor.model, &sensor.room_from_sensor, s.stamp, &s.ranges);
    }
    let map_bytes = map.snapshot();
    for _ in 0..300 {
        let mut bad = map_bytes.clone();
        let at = 6 + (next() as usize) % (bad.len() - 6);
        bad[at] ^= 1 << (next() % 8);
        if let Ok(mut m) = MapBuilder::restore(MapSettings::default(), &bad) {
            for s in scans.iter().filter(|s| s.sensor == 0).skip(80).take(3) {
                m.add_scan(&sensor.model, &sensor.room_from_sensor, s.stamp, &s.ranges);
            }
            m.segments();
            m.static_points();
        }
    }
}
