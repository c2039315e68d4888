//! Snapshot size and snapshot/restore time of a room's pipeline and map
//! builder, as a checkpointing worker would take them.
//!
//! `cargo bench -p lidarspace-core --bench snapshot [-- RUNS]`: a room of the
//! paper's 3 UTM-30LX sensors (1081 beams) with three people walking is fed
//! 10 s of scans; its map gets sensor 0's scans as a moving sensor's and the
//! others' backgrounds. Then snapshot and restore run RUNS times each
//! (default 200); reported are the bytes and the median and max times.

use std::time::Instant;

use lidarspace_core::mapping::{MapBuilder, MapSettings};
use lidarspace_core::pipeline::{RoomPipeline, Settings};
use lidarspace_core::sim::{Simulator, scenarios};

fn stats(mut us: Vec<f64>) -> (f64, f64) {
    us.sort_by(f64::total_cmp);
    (us[us.len() / 2], us[us.len() - 1])
}

fn time<T>(runs: usize, mut f: impl FnMut() -> T) -> (f64, f64) {
    let mut us = Vec::with_capacity(runs);
    for _ in 0..runs {
        let t = Instant::now();
        std::hint::black_box(f());
        us.push(t.elapsed().as_secs_f64() * 1e6);
    }
    stats(us)
}

fn main() {
    let runs = std::env::args()
        .skip(1)
        .find_map(|a| a.parse::<usize>().ok())
        .unwrap_or(200)
        .max(1);
    let mut scenario = scenarios::three_rectangles();
    scenario.duration_s = scenario.empty_lead_s + 10.0;
    let sensors = scenario.sensors.clone();
    let settings = Settings::default();
    let mut pipeline = RoomPipeline::new(sensors.clone(), settings.clone());
    let mut map = MapBuilder::new(MapSettings::default());
    let mut people = 0;
    for sim in Simulator::new(scenario, 3) {
        let scan = sim.scan;
        for f in pipeline.process(&scan).frames {
            people = f.people.len();
        }
        let sensor = &sensors[scan.sensor];
        if scan.sensor == 0 {
            map.add_scan(
                &sensor.model,
                &sensor.room_from_sensor,
                scan.stamp,
                &scan.ranges,
            );
        } else if let Some(bg) = pipeline.background(scan.sensor) {
            map.set_background(scan.sensor, &sensor.model, &sensor.room_from_sensor, &bg);
        }
    }
    let (lines, cells) = map.footprint();
    println!(
        "room: {} sensors × 1081 beams, {people} people tracked; map: {lines} lines, {cells} grid cells",
        sensors.len()
    );
    let bytes = pipeline.snapshot();
    let (snap_med, snap_max) = time(runs, || pipeline.snapshot());
    let (rest_med, rest_max) = time(runs, || {
        RoomPipeline::restore(sensors.clone(), settings.clone(), &bytes).expect("restores")
    });
    println!(
        "pipeline: {} bytes; snapshot {snap_med:.1} µs (max {snap_max:.1}); restore {rest_med:.1} µs (max {rest_max:.1}); {runs} runs",
        bytes.len()
    );
    let map_bytes = map.snapshot();
    let (snap_med, snap_max) = time(runs, || map.snapshot());
    let (rest_med, rest_max) = time(runs, || {
        MapBuilder::restore(MapSettings::default(), &map_bytes).expect("restores")
    });
    println!(
        "map builder: {} bytes; snapshot {snap_med:.1} µs (max {snap_max:.1}); restore {rest_med:.1} µs (max {rest_max:.1}); {runs} runs",
        map_bytes.len()
    );
    let compressed = zstd::bulk::compress(&bytes, 1).map_or(0, |c| c.len());
    println!("pipeline snapshot in zstd level 1: {compressed} bytes");
}
