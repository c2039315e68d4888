//! ROS files for the interop tests and the import bench: simulated scans on whole nanoseconds,
//! written as a ROS 1 bag and a ROS 2 MCAP file by the Python `rosbags` package.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use lidarspace::gateway;
use lidarspace_core::ros::{stamp_parts, stamp_seconds};
use lidarspace_core::sim::Scenario;
use serde_json::{Value, json};

pub fn python() -> PathBuf {
    if let Ok(path) = std::env::var("LIDARSPACE_INTEROP_PYTHON") {
        return PathBuf::from(path);
    }
    let venv = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../target/interop-venv/bin/python");
    assert!(
        venv.exists(),
        "{} is missing: run `bash .ci/interop-clients` (PyPI mcap, mcap-ros2-support, rosbags)",
        venv.display()
    );
    venv
}

pub fn script(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/interop")
        .join(name)
}

/// Runs a command to success and gives its stdout.
pub fn run(command: &mut std::process::Command) -> String {
    let out = command.output().expect("the command runs");
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "{command:?}: {stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

/// The scenario's scan batches (4 per sensor) with stamps on whole nanoseconds, as ROS stores
/// them: the batch bodies and every scan in them.
pub fn nanosecond_batches(scenario: &Scenario, seed: u64) -> (Vec<Value>, Vec<Value>) {
    let mut sent = Vec::new();
    let mut bodies = Vec::new();
    for mut batch in gateway::batches(scenario.clone(), seed, 4, 0.0) {
        for scan in batch.body["scans"].as_array_mut().expect("scans") {
            let (sec, nanosec) = stamp_parts(scan["stamp"].as_f64().expect("stamp"));
            scan["stamp"] = json!(stamp_seconds(sec, nanosec));
            sent.push(scan.clone());
        }
        bodies.push(batch.body);
    }
    (bodies, sent)
}

/// Each sensor's body for `PUT .../sensors/{id}`, by id.
pub fn geometry(scenario: &Scenario) -> HashMap<&str, Value> {
    scenario
        .sensors
        .iter()
        .map(|sensor| (sensor.id.as_str(), gateway::sensor_body(sensor)))
        .collect()
}

/// The scans as `sensor_msgs/LaserScan` on `/{sensor_id}/scan` (frame id = sensor id), in a ROS 1
/// bag and a ROS 2 MCAP file under `dir`; returns their paths.
pub fn write_bags(dir: &Path, scenario: &Scenario, sent: &[Value]) -> (PathBuf, PathBuf) {
    write_bags_with(dir, scenario, sent, &[])
}

/// As [`write_bags`], and `other` messages too (odometry, tf: see `write_ros.py`) in both files.
pub fn write_bags_with(
    dir: &Path,
    scenario: &Scenario,
    sent: &[Value],
    other: &[Value],
) -> (PathBuf, PathBuf) {
    let geometry = geometry(scenario);
    let mut lines = String::new();
    for scan in sent {
        let id = scan["sensor_id"].as_str().expect("id");
        let g = &geometry[id];
        let (sec, nanosec) = stamp_parts(scan["stamp"].as_f64().expect("stamp"));
        let message = json!({"topic": format!("/{id}/scan"), "sec": sec, "nanosec": nanosec,
            "frame_id": id, "angle_min": g["angle_min"], "angle_max": g["angle_max"],
            "angle_increment": g["angle_increment"], "time_increment": g["time_increment"].as_f64().unwrap_or(0.0),
            "scan_time": g["scan_time"].as_f64().unwrap_or(0.0), "range_min": g["range_min"],
            "range_max": g["range_max"], "ranges": scan["ranges"]});
        lines.push_str(&message.to_string());
        lines.push('\n');
    }
    for message in other {
        lines.push_str(&message.to_string());
        lines.push('\n');
    }
    let scans_file = dir.join("scans.ndjson");
    std::fs::write(&scans_file, lines).expect("written");
    let bag = dir.join("scans.bag");
    let bag2 = dir.join("scans-ros2");
    run(std::process::Command::new(python())
        .arg(script("write_ros.py"))
        .args([&scans_file, &bag, &bag2]));
    let mcap = std::fs::read_dir(&bag2)
        .expect("the ROS 2 bag directory")
        .filter_map(Result::ok)
        .map(|e| e.path())
        .find(|p| p.extension().is_some_and(|e| e == "mcap"))
        .expect("an .mcap file in the ROS 2 bag");
    (bag, mcap)
}
