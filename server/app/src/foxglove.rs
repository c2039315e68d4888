//! Foxglove's message schemas as lidarspace fills them, in JSON: the one place that knows
//! their field names, shared by the MCAP export ([`crate::mcap_out`]) and the live Foxglove
//! WebSocket (`api::live::foxglove`).
//!
//! - `foxglove.LaserScan`: a scan in the room frame with the sensor's pose; a beam without a
//!   return is `null` (JSON has no NaN; the ROS bridge convention).
//! - `foxglove.FrameTransform`: room → sensor.
//! - `foxglove.SceneUpdate`: people (one entity `track-{id}` per track: a cylinder and its id
//!   as text, deleted when the track ends), the line map (one line list) and the zones (one
//!   entity per zone, id = the zone's id: a polygon as a line loop, a counting line as a line
//!   with an arrow to its "in" side, the name and counts as text and metadata).
//!
//! Stamps are scan time, split into whole seconds and nanoseconds.

use std::collections::{BTreeMap, BTreeSet};

use lidarspace_core::ros::stamp_parts;
use lidarspace_core::zones::{ZoneCount, ZoneKind};
use lidarspace_model::{MapSnapshot, Pose, Sensor, Zone};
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
    pose_at(pose.x, pose.y, 0.0, pose.theta)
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

/// Height of the zone outlines above the floor, metres (drawn over the map's lines).
const ZONE_OUTLINE_Z_M: f64 = 0.02;
/// Length of the arrow that points to a counting line's "in" side, metres.
const IN_ARROW_M: f64 = 0.4;

/// The zones as a `foxglove.SceneUpdate`, with the newest counts where known (by zone id).
/// `shown` holds the zone ids of the previous update; those missing now are deleted.
pub fn zones_update(
    stamp: f64,
    zones: &[Zone],
    counts: &BTreeMap<u64, ZoneCount>,
    shown: &mut BTreeSet<u64>,
) -> Value {
    let now: BTreeSet<u64> = zones.iter().map(|z| z.definition.id).collect();
    let deletions: Vec<Value> = shown
        .difference(&now)
        .map(|id| json!({"timestamp": time(stamp), "type": 0, "id": id.to_string()}))
        .collect();
    let entities: Vec<Value> = zones
        .iter()
        .map(|z| zone_entity(stamp, z, counts.get(&z.definition.id)))
        .collect();
    *shown = now;
    json!({"deletions": deletions, "entities": entities})
}

fn zone_entity(stamp: f64, zone: &Zone, count: Option<&ZoneCount>) -> Value {
    let d = &zone.definition;
    let outline: Vec<Value> = d
        .points
        .iter()
        .map(|[x, y]| point(*x, *y, ZONE_OUTLINE_Z_M))
        .collect();
    let mut metadata = vec![
        ("zone_id", d.id.to_string()),
        ("name", d.name.clone()),
        ("version", zone.version.to_string()),
    ];
    let (line_type, color, label, arrows) = match d.kind {
        ZoneKind::Polygon => {
            metadata.push(("kind", "polygon".into()));
            if let Some(capacity) = d.capacity {
                metadata.push(("capacity", capacity.to_string()));
            }
            let label = match count {
                Some(c) => {
                    metadata.extend([
                        ("occupancy", c.occupancy.to_string()),
                        ("entries", c.entries.to_string()),
                        ("exits", c.exits.to_string()),
                    ]);
                    match d.capacity {
                        Some(capacity) => format!("{}: {}/{capacity}", d.name, c.occupancy),
                        None => format!("{}: {}", d.name, c.occupancy),
                    }
                }
                None => d.name.clone(),
            };
            // LINE_LOOP: the outline closes back to the first vertex.
            (
                1,
                json!({"r": 0.95, "g": 0.6, "b": 0.1, "a": 1.0}),
                label,
                Vec::new(),
            )
        }
        ZoneKind::Line => {
            metadata.push(("kind", "line".into()));
            let label = match count {
                Some(c) => {
                    metadata.extend([
                        ("crossings_in", c.crossings_in.to_string()),
                        ("crossings_out", c.crossings_out.to_string()),
                    ]);
                    format!("{}: in {} out {}", d.name, c.crossings_in, c.crossings_out)
                }
                None => d.name.clone(),
            };
            let arrow = match d.points[..] {
                [[x1, y1], [x2, y2]] => {
                    // "In" is the left of walking from the first point to the second.
                    let yaw = (x2 - x1).atan2(-(y2 - y1));
                    vec![
                        json!({"pose": pose_at((x1 + x2) / 2.0, (y1 + y2) / 2.0, ZONE_OUTLINE_Z_M, yaw),
                        "shaft_length": IN_ARROW_M * 0.6, "shaft_diameter": 0.03,
                        "head_length": IN_ARROW_M * 0.4, "head_diameter": 0.09,
                        "color": {"r": 0.2, "g": 0.8, "b": 0.3, "a": 1.0}}),
                    ]
                }
                _ => Vec::new(),
            };
            // LINE_STRIP from the first point to the second.
            (
                0,
                json!({"r": 0.2, "g": 0.8, "b": 0.3, "a": 1.0}),
                label,
                arrow,
            )
        }
    };
    let (label_x, label_y) = centroid(&d.points);
    json!({
        "timestamp": time(stamp), "frame_id": ROOM_FRAME, "id": d.id.to_string(),
        // Until replaced by the next update or deleted with the zone.
        "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": false,
        "metadata": metadata.into_iter().map(|(k, v)| json!({"key": k, "value": v})).collect::<Vec<_>>(),
        "lines": [{"type": line_type, "pose": pose_at(0.0, 0.0, 0.0, 0.0), "thickness": 0.05,
            "scale_invariant": false, "points": outline, "color": color, "colors": [], "indices": []}],
        "arrows": arrows,
        "texts": [{"pose": pose_at(label_x, label_y, 0.3, 0.0), "billboard": true, "font_size": 14.0,
            "scale_invariant": true, "color": {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0}, "text": label}],
    })
}

/// The mean of the vertices: where a zone's label goes.
fn centroid(points: &[[f64; 2]]) -> (f64, f64) {
    let n = points.len().max(1) as f64;
    let (x, y) = points
        .iter()
        .fold((0.0, 0.0), |(x, y), p| (x + p[0], y + p[1]));
    (x / n, y / n)
}

/// A position and a quaternion about z (yaw, radians).
fn pose_at(x: f64, y: f64, z: f64, yaw: f64) -> Value {
    let half = yaw / 2.0;
    json!({"position": point(x, y, z),
           "orientation": {"x": 0.0, "y": 0.0, "z": half.sin(), "w": half.cos()}})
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
"entities":{"type":"array","items":{"type":"object","properties":{"timestamp":{"type":"object"},"frame_id":{"type":"string"},"id":{"type":"string"},"lifetime":{"type":"object"},"frame_locked":{"type":"boolean"},"metadata":{"type":"array"},"cylinders":{"type":"array"},"texts":{"type":"array"},"lines":{"type":"array"},"arrows":{"type":"array"}}}}}}"#;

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

    fn zone(id: u64, kind: ZoneKind, points: Vec<[f64; 2]>) -> Zone {
        Zone {
            definition: lidarspace_core::zones::ZoneDefinition {
                id,
                name: format!("z{id}"),
                kind,
                points,
                capacity: None,
                loitering_s: None,
            },
            room_id: "r".into(),
            version: 1,
            valid_from: "2026-01-01T00:00:00.000Z".into(),
            valid_to: None,
        }
    }

    #[test]
    fn a_counting_line_points_to_its_in_side_and_a_removed_zone_is_deleted() {
        let zones = vec![
            zone(
                1,
                ZoneKind::Polygon,
                vec![[0.0, 0.0], [2.0, 0.0], [2.0, 1.0]],
            ),
            // Walking +x, "in" is +y (left): the arrow's yaw is π/2.
            zone(2, ZoneKind::Line, vec![[0.0, 0.0], [1.0, 0.0]]),
        ];
        let mut shown = BTreeSet::new();
        let counts = BTreeMap::from([(
            1,
            ZoneCount {
                zone_id: 1,
                occupancy: 2,
                track_ids: vec![3, 4],
                entries: 2,
                exits: 0,
                crossings_in: 0,
                crossings_out: 0,
            },
        )]);
        let update = zones_update(1.0, &zones, &counts, &mut shown);
        let polygon = &update["entities"][0];
        assert_eq!(polygon["id"], "1");
        assert_eq!(polygon["lines"][0]["type"], 1);
        assert_eq!(polygon["lines"][0]["points"][1]["x"], 2.0);
        assert_eq!(polygon["texts"][0]["text"], "z1: 2");
        let arrow = &update["entities"][1]["arrows"][0]["pose"];
        let yaw = 2.0
            * arrow["orientation"]["z"]
                .as_f64()
                .unwrap_or(0.0)
                .atan2(arrow["orientation"]["w"].as_f64().unwrap_or(1.0));
        assert!((yaw - std::f64::consts::FRAC_PI_2).abs() < 1e-12, "{yaw}");
        let update = zones_update(2.0, &zones[1..], &counts, &mut shown);
        assert_eq!(update["deletions"][0]["id"], "1");
        assert_eq!(update["entities"].as_array().map(Vec::len), Some(1));
    }
}
