//! A simulated sensor gateway: the simulator's scans as the API's JSON batches
//! ([`RecordBatch`]).
//!
//! Used by `lidarspace demo`, the load benchmark and the end-to-end tests, so
//! they all speak the public REST API exactly like a real gateway.

use lidarspace_core::sensor::Sensor;
use lidarspace_core::sim::{Scenario, Simulator};
use lidarspace_model::wire::{RecordBatch, ScanRecord};
use serde_json::{Value, json};

/// One batch for one sensor, ready to POST.
pub struct Batch {
    /// Stamp of the batch's newest scan.
    pub last_stamp: f64,
    pub body: Value,
}

/// The sensor registration body (API.md Sensor) of a simulated sensor.
pub fn sensor_body(sensor: &Sensor) -> Value {
    let m = &sensor.model;
    let angle_max = m.angle_min + (m.beam_count.saturating_sub(1)) as f64 * m.angle_increment;
    json!({"model": "UTM-30LX", "angle_min": m.angle_min, "angle_max": angle_max, "angle_increment": m.angle_increment,
           "time_increment": m.time_increment, "scan_time": m.scan_time, "range_min": m.range_min, "range_max": m.range_max,
           "pose": {"x": sensor.room_from_sensor.translation.x, "y": sensor.room_from_sensor.translation.y,
                    "theta": sensor.room_from_sensor.rotation.angle()}})
}

/// Runs a scenario and groups each sensor's scans into batches of `per_batch`,
/// emitted in the order a gateway would send them (a sensor's batch when it is full).
/// `stamp_offset` shifts every stamp (e.g. to start at the present).
pub fn batches(scenario: Scenario, seed: u64, per_batch: usize, stamp_offset: f64) -> Vec<Batch> {
    let sensors = scenario.sensors.clone();
    let mut pending: Vec<Vec<ScanRecord>> = vec![Vec::new(); sensors.len()];
    let mut out = Vec::new();
    let mut last = vec![0.0; sensors.len()];
    for sim_scan in Simulator::new(scenario, seed) {
        let scan = sim_scan.scan;
        let Some(sensor) = sensors.get(scan.sensor) else {
            continue;
        };
        let stamp = scan.stamp + stamp_offset;
        let ranges: Vec<Option<f32>> = scan
            .ranges
            .iter()
            .map(|r| r.is_finite().then_some(*r))
            .collect();
        pending[scan.sensor].push(ScanRecord {
            sensor_id: sensor.id.clone(),
            stamp,
            ranges,
            intensities: None,
            pose: None,
        });
        last[scan.sensor] = stamp;
        if pending[scan.sensor].len() >= per_batch {
            let scans = std::mem::take(&mut pending[scan.sensor]);
            out.push(Batch {
                last_stamp: stamp,
                body: batch_body(scans),
            });
        }
    }
    for (i, scans) in pending.into_iter().enumerate() {
        if !scans.is_empty() {
            out.push(Batch {
                last_stamp: last[i],
                body: batch_body(scans),
            });
        }
    }
    out
}

/// The JSON body of a batch (as a value, for tests that look into it).
fn batch_body(scans: Vec<ScanRecord>) -> Value {
    // A struct of strings, numbers and options always converts.
    serde_json::to_value(RecordBatch { scans }).unwrap_or(Value::Null)
}
