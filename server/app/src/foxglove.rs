//! Foxglove's message schemas as lidarspace fills them, in JSON: the one place that knows
//! their field names, shared by the MCAP export ([`crate::mcap_out`]) and the live Foxglove
//! WebSocket (`api::live::foxglove`).
//!
//! - `foxglove.LaserScan`: a scan in the room frame with the sensor's pose; a beam without a
//!   return is `null` (JSON has no NaN; the ROS bridge convention).
//! - `foxglove.FrameTransform`: room → sensor.
//! - `foxglove.SceneUpdate`: people (one entity `track-{id}` per track: a cylinder and its id
//!   as text, deleted when the track ends) and the line map (one line list).
//!
//! Stamps are scan time, split into whole seconds and nanoseconds.

use std::collections::BTreeSet;

use lidarspace_core::ros::stamp_parts;
use lidarspace_model::{MapSnapshot, Pose, Sensor};
use serde_json::{Value, json};

/// Radius and height of the cylinder drawn for a person, metres.
const PERSON_RADIUS_M: f64 = 0.2;
const PERSON_HEIGHT_M: f64 = 1.7;

/// The frame every position here is in.
pub const ROOM_FRAME: &str = "room";

/// Scan time as nanoseconds since the Unix epoch (MCAP log times, WebSocket message times).
pub fn nanoseconds(stamp: f64) -> u64 {
    (stamp.max(0.0) * 1e9).round() as u64
}

fn time(stamp: f64) -> Value {
    let (sec, nsec) = stamp_parts(stamp);
    json!({"sec": sec, "nsec": nsec})
}

fn point(x: f64, y: f64, z: f64) -> Value {
    json!({"x": x, "y": y, "z": z})
}

/// A planar pose as position and a quaternion about z.
fn pose_json(pose: &Pose) -> Value {
    let half = pose.theta / 2.0;
    json!({"position": point(pose.x, pose.y, 0.0),
           "orientation": {"x": 0.0, "y": 0.0, "z": half.sin(), "w": half.cos()}})
}

/// A scan as `foxglove.LaserScan` in the room frame.
pub fn laser_scan(
    stamp: f64,
    sensor: &Sensor,
    pose: &Pose,
    ranges: &[f32],
    intensities: Option<&[f32]>,
) -> Value {
    let beams =
        |v: &[f32]| -> Vec<Option<f32>> { v.iter().map(|r| r.is_finite().then_some(*r)).collect() };
    let last_angle =
        sensor.angle_min + ranges.len().saturating_sub(1) as f64 * sensor.angle_increment;
    json!({
        "timestamp": time(stamp),
        "frame_id": ROOM_FRAME,
        "pose": pose_json(pose),
        "start_angle": sensor.angle_min,
        "end_angle": last_angle,
        "ranges": beams(ranges),
        "intensities": intensities.map(beams).unwrap_or_default(),
    })
}

/// Room → sensor as `foxglove.FrameTransform`.
pub fn frame_transform(stamp: f64, sensor_id: &str, pose: &Pose) -> Value {
    let half = pose.theta / 2.0;
    json!({"timestamp": time(stamp), "parent_frame_id": ROOM_FRAME, "child_frame_id": sensor_id,
           "translation": point(pose.x, pose.y, 0.0),
           "rotation": {"x": 0.0, "y": 0.0, "z": half.sin(), "w": half.cos()}})
}

/// The people of one frame as a `foxglove.SceneUpdate`: (track id, x, y) in the room frame.
/// `shown` holds the tracks of the previous update; those missing now are deleted.
pub fn people_update(stamp: f64, people: &[(i64, f64, f64)], shown: &mut BTreeSet<i64>) -> Value {
    let now: BTreeSet<i64> = people.iter().map(|p| p.0).collect();
    let deletions: Vec<Value> = shown
        .difference(&now)
        .map(|id| json!({"timestamp": time(stamp), "type": 0, "id": format!("track-{id}")}))
        .collect();
    let entities: Vec<Value> = people
        .iter()
        .map(|&(id, x, y)| person_entity(stamp, id, x, y))
        .collect();
    *shown = now;
    json!({"deletions": deletions, "entities": entities})
}

fn person_entity(stamp: f64, id: i64, x: f64, y: f64) -> Value {
    let at = |z: f64| json!({"position": point(x, y, z), "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}});
    json!({
        "timestamp": time(stamp), "frame_id": ROOM_FRAME, "id": format!("track-{id}"),
        // Until replaced by the next frame or deleted when the track ends.
        "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": false,
        "metadata": [{"key": "track_id", "value": id.to_string()}],
        "cylinders": [{"pose": at(PERSON_HEIGHT_M / 2.0),
            "size": point(2.0 * PERSON_RADIUS_M, 2.0 * PERSON_RADIUS_M, PERSON_HEIGHT_M),
            "bottom_scale": 1.0, "top_scale": 1.0, "color": {"r": 0.1, "g": 0.5, "b": 0.9, "a": 0.8}}],
        "texts": [{"pose": at(PERSON_HEIGHT_M + 0.2), "billboard": true, "font_size": 14.0,
            "scale_invariant": true, "color": {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0},
            "text": id.to_string()}],
    })
}

/// The line map as a `foxglove.SceneUpdate` with one line list.
pub fn map_update(map: &MapSnapshot) -> Value {
    let points: Vec<Value> = map
        .segments
        .iter()
        .flat_map(|s| [point(s.x1, s.y1, 0.0), point(s.x2, s.y2, 0.0)])
        .collect();
    json!({"deletions": [], "entities": [{
        "timestamp": time(map.stamp), "frame_id": ROOM_FRAME, "id": "map",
        "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": false,
        "metadata": [{"key": "segments", "value": map.segments.len().to_string()}],
        "lines": [{
            // LINE_LIST: each pair of points is one wall segment.
            "type": 2, "pose": pose_json(&Pose { x: 0.0, y: 0.0, theta: 0.0 }),
            "thickness": 0.03, "scale_invariant": false, "points": points,
            "color": {"r": 0.1, "g": 0.1, "b": 0.1, "a": 1.0}, "colors": [], "indices": []
        }]
    }]})
}

/// JSON Schemas of the message types above (the fields lidarspace fills).
pub const LASER_SCAN_SCHEMA: &str = r#"{"title":"foxglove.LaserScan","type":"object","properties":{
"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},
"frame_id":{"type":"string"},
"pose":{"type":"object","properties":{"position":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"}}},"orientation":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"},"w":{"type":"number"}}}}},
"start_angle":{"type":"number"},"end_angle":{"type":"number"},
"ranges":{"type":"array","items":{"type":["number","null"]}},
"intensities":{"type":"array","items":{"type":["number","null"]}}}}"#;
pub const FRAME_TRANSFORM_SCHEMA: &str = r#"{"title":"foxglove.FrameTransform","type":"object","properties":{
"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},
"parent_frame_id":{"type":"string"},"child_frame_id":{"type":"string"},
"translation":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"}}},
"rotation":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"},"w":{"type":"number"}}}}}"#;
pub const SCENE_UPDATE_SCHEMA: &str = r#"{"title":"foxglove.SceneUpdate","type":"object","properties":{
"deletions":{"type":"array","items":{"type":"object","properties":{"timestamp":{"type":"object"},"type":{"type":"integer"},"id":{"type":"string"}}}},
"entities":{"type":"array","items":{"type":"object","properties":{"timestamp":{"type":"object"},"frame_id":{"type":"string"},"id":{"type":"string"},"lifetime":{"type":"object"},"frame_locked":{"type":"boolean"},"metadata":{"type":"array"},"cylinders":{"type":"array"},"texts":{"type":"array"},"lines":{"type":"array"}}}}}}"#;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schemas_are_json() {
        for text in [
            LASER_SCAN_SCHEMA,
            FRAME_TRANSFORM_SCHEMA,
            SCENE_UPDATE_SCHEMA,
        ] {
            serde_json::from_str::<Value>(text).expect("each schema is JSON");
        }
    }

    #[test]
    fn a_track_that_ends_is_deleted_once() {
        let mut shown = BTreeSet::new();
        let first = people_update(1.0, &[(1, 0.0, 0.0), (2, 1.0, 1.0)], &mut shown);
        assert_eq!(first["deletions"].as_array().map(Vec::len), Some(0));
        let second = people_update(1.1, &[(2, 1.0, 1.1)], &mut shown);
        assert_eq!(second["deletions"][0]["id"], "track-1");
        assert_eq!(second["entities"][0]["id"], "track-2");
        let third = people_update(1.2, &[(2, 1.0, 1.2)], &mut shown);
        assert_eq!(third["deletions"].as_array().map(Vec::len), Some(0));
    }
}
