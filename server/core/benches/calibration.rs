//! Scene (markerless) calibration and bumped-sensor detection on the simulator.
//!
//! `cargo bench -p lidarspace-core --bench calibration` (harness = false).
//!
//! Scene registration: the paper's room (3 sensors) and `large_room` (10 × 7 m,
//! 4 sensors); per trial (seeds 1–5) every sensor but the gauge (`lrf-a`) starts
//! 10 cm / 3° off in a seeded random direction, the backgrounds are the median of
//! 1 s of empty-room scans. Prints every sensor's position and angle error per
//! trial; bar: ≤ 1 cm and ≤ 0.2° for every sensor in every trial.
//!
//! Bumped-sensor detection: `sensor_bumped` (the paper room, `lrf-b` knocked
//! 3 cm / 1° at 12 s) through `RoomPipeline` with default settings, seeds 1–3:
//! bar detected within 10 s of scan time, nothing else raised. Then normal scans
//! (`three_rectangles`' people walking on, no bump) for `LIDARSPACE_NORMAL_S`
//! seconds of scan time (default 3600): bar no warning raised; prints the largest
//! offset any check found.
//!
//! Exits with status 1 when a bar is missed; a smoke run (built as a test, no
//! `--bench`) runs one trial and checks nothing.

use std::time::Instant;

use lidarspace_core::calibration::scene::{SceneSettings, register_room};
use lidarspace_core::pipeline::{RoomPipeline, Settings};
use lidarspace_core::sensor::SensorModel;
use lidarspace_core::sim::{Room, Simulator, empty_room_backgrounds, paper_sensors, scenarios};
use nalgebra::{Isometry2, Vector2};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

fn main() {
    let smoke = !std::env::args().any(|a| a == "--bench");
    let trials: u64 = if smoke { 1 } else { 5 };
    let mut all_ok = true;
    println!("scene registration (gauge lrf-a; others start 10 cm / 3° off)");
    println!(
        "{:<12} {:>5} {:>7} {:>9} {:>9} {:>6} {:>8}",
        "room", "trial", "sensor", "error_mm", "error_deg", "pairs", "time_ms"
    );
    let rooms = [
        ("paper", Room::paper_room(), paper_sensors()),
        (
            "large_4",
            scenarios::large_room(),
            scenarios::large_room_sensors(),
        ),
    ];
    for (name, room, sensors) in &rooms {
        let models: Vec<SensorModel> = sensors.iter().map(|s| s.model.clone()).collect();
        let (mut worst_mm, mut worst_deg) = (0.0f64, 0.0f64);
        for trial in 1..=trials {
            let bg = empty_room_backgrounds(room, sensors, 1.0, trial);
            let mut rng = Pcg64::seed_from_u64(100 + trial);
            let initial: Vec<Isometry2<f64>> = sensors
                .iter()
                .enumerate()
                .map(|(s, sensor)| {
                    let p = sensor.room_from_sensor;
                    if s == 0 {
                        return p;
                    }
                    let direction = rng.random::<f64>() * std::f64::consts::TAU;
                    let sign = if rng.random::<bool>() { 1.0 } else { -1.0 };
                    Isometry2::new(
                        p.translation.vector
                            + 0.10 * Vector2::new(direction.cos(), direction.sin()),
                        p.rotation.angle() + sign * 3.0f64.to_radians(),
                    )
                })
                .collect();
            let started = Instant::now();
            let result = register_room(&models, &bg, &initial, &SceneSettings::default());
            let ms = started.elapsed().as_secs_f64() * 1e3;
            match result {
                Ok(r) => {
                    for (got, truth) in r.poses.iter().zip(sensors).skip(1) {
                        let mm = (got.room_from_sensor.translation.vector
                            - truth.room_from_sensor.translation.vector)
                            .norm()
                            * 1e3;
                        let deg = (got.room_from_sensor.rotation.angle()
                            - truth.room_from_sensor.rotation.angle())
                        .abs()
                        .to_degrees();
                        worst_mm = worst_mm.max(mm);
                        worst_deg = worst_deg.max(deg);
                        println!(
                            "{name:<12} {trial:>5} {:>7} {mm:>9.2} {deg:>9.4} {:>6} {ms:>8.1}",
                            truth.id, got.matches
                        );
                    }
                }
                Err(e) => {
                    all_ok = false;
                    println!("{name:<12} {trial:>5} failed: {e}");
                }
            }
        }
        let ok = worst_mm <= 10.0 && worst_deg <= 0.2;
        all_ok &= ok;
        println!(
            "{name:<12} worst {worst_mm:.2} mm, {worst_deg:.4}° (bar 10 mm, 0.2°): {}",
            if ok { "met" } else { "MISSED" }
        );
    }

    all_ok &= bump_detection(smoke);

    if smoke {
        println!("smoke run (no --bench): bars not checked");
        return;
    }
    if !all_ok {
        println!("some bars were missed");
        std::process::exit(1);
    }
    println!("all bars met");
}

/// The bump part (see the module doc); true when its bars are met.
fn bump_detection(smoke: bool) -> bool {
    let mut ok = true;
    println!();
    println!("bump detection (sensor_bumped: lrf-b 3 cm / 1° at 12 s)");
    println!(
        "{:>5} {:>10} {:>10} {:>10} {:>10} {:>7}",
        "seed", "latency_s", "dx_mm", "dy_mm", "dtheta_deg", "others"
    );
    let seeds: u64 = if smoke { 1 } else { 3 };
    for seed in 1..=seeds {
        let scenario = scenarios::sensor_bumped();
        let bump_at = scenario.start_stamp + scenario.sensor_bumps[0].at_s;
        let mut pipeline = RoomPipeline::new(scenario.sensors.clone(), Settings::default());
        let mut changes = Vec::new();
        for s in Simulator::new(scenario, seed) {
            changes.extend(pipeline.process(&s.scan).sensor_bumps);
        }
        let hit = changes.iter().find(|c| c.sensor == 1 && c.bumped);
        let others = changes
            .iter()
            .filter(|c| c.sensor != 1 || !c.bumped)
            .count();
        match hit {
            Some(c) => {
                let latency = c.stamp - bump_at;
                ok &= (0.0..=10.0).contains(&latency) && others == 0;
                println!(
                    "{seed:>5} {latency:>10.2} {:>10.1} {:>10.1} {:>10.3} {others:>7}",
                    c.offset_m[0] * 1e3,
                    c.offset_m[1] * 1e3,
                    c.offset_rad.to_degrees()
                );
            }
            None => {
                ok = false;
                println!("{seed:>5} not detected ({others} other changes)");
            }
        }
    }
    println!("truth: dx -21.2 mm, dy 21.2 mm, dtheta 1.000°; bar latency ≤ 10 s, no other warning");

    let normal_s: f64 = std::env::var("LIDARSPACE_NORMAL_S")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(if smoke { 20.0 } else { 3600.0 });
    let mut scenario = scenarios::three_rectangles();
    scenario.duration_s = scenario.empty_lead_s + normal_s;
    let mut pipeline = RoomPipeline::new(scenario.sensors.clone(), Settings::default());
    let sensors = scenario.sensors.len();
    let (mut raised, mut checks) = (0usize, 0usize);
    let (mut worst_mm, mut worst_deg) = (0.0f64, 0.0f64);
    let mut last: Vec<Option<[f64; 3]>> = vec![None; sensors];
    let started = Instant::now();
    for s in Simulator::new(scenario, 7) {
        let out = pipeline.process(&s.scan);
        raised += out.sensor_bumps.iter().filter(|c| c.bumped).count();
        let k = s.scan.sensor;
        let now = pipeline.sensor_bump_offset(k);
        if now != last[k] {
            if let Some([dx, dy, dt]) = now {
                checks += 1;
                worst_mm = worst_mm.max(dx.hypot(dy) * 1e3);
                worst_deg = worst_deg.max(dt.abs().to_degrees());
            }
            last[k] = now;
        }
    }
    let normal_ok = raised == 0 && checks > 0;
    ok &= normal_ok;
    println!(
        "normal scans: {normal_s:.0} s of scan time, {checks} checks, {raised} warnings, largest offset \
         {worst_mm:.2} mm / {worst_deg:.4}° (bounds 20 mm / 0.5°), {:.0} s wall: {}",
        started.elapsed().as_secs_f64(),
        if normal_ok { "met" } else { "MISSED" }
    );
    ok
}
