//! The messages of the live stream (`/api/v1/sessions/{id}/live`, `/api/v1/rooms/{id}/live`):
//! one JSON text message each, told apart by `type` (API.md "Live stream").

use lidarspace_core::mapping::Segment;
use lidarspace_core::pipeline::Person;
use lidarspace_core::zones::{ZoneCount, ZoneEvent};
use serde::{Deserialize, Serialize};

use crate::{Room, Sensor, SessionState};

/// One message of the live stream.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "lowercase")]
pub enum LiveMessage {
    /// First message: the room, its sensors and the session followed (none yet for a room's stream).
    Hello {
        session_id: Option<String>,
        room: Room,
        sensors: Vec<Sensor>,
    },
    /// A session opened or closed; after `closed` a session's stream ends.
    Session {
        session_id: String,
        state: SessionState,
    },
    /// A fused frame: the people at one scan time.
    Frame { stamp: f64, people: Vec<Person> },
    /// One scan's points in the room frame, `[x0, y0, x1, y1, …]` metres (only when asked for).
    Points {
        stamp: f64,
        sensor_id: String,
        xy: Vec<f32>,
    },
    /// The line map changed.
    Map { stamp: f64, segments: Vec<Segment> },
    /// A zone event (`enter`, `exit`, `crossing`, `loitering`, `over_capacity`), in scan time;
    /// its `id` is the same on every replay, fit as an idempotency key.
    Event { event: ZoneEvent },
    /// Every zone's occupancy and counters after the frame at `stamp`: sent when any of
    /// them changed, and once after `hello` while a session is open.
    Counts { stamp: f64, zones: Vec<ZoneCount> },
    /// A sensor was declared down (silent for the room's `sensor_down_s` of scan time:
    /// frames no longer wait for it) or is back up (its next scan), at scan time `stamp`.
    Sensor {
        stamp: f64,
        sensor_id: String,
        state: SensorStatus,
    },
    /// A sensor's view no longer matches the others' (it was bumped: `bumped` true), or
    /// matches again (`false`), at scan time `stamp`: its static view registered against
    /// the other sensors' is offset from its registered pose by `offset_x_m`,
    /// `offset_y_m` (room frame) and `offset_theta_rad`, consistently over the room's
    /// `bump_checks` windows of `bump_check_s`.
    #[serde(rename = "sensor_bump")]
    SensorBump {
        stamp: f64,
        sensor_id: String,
        bumped: bool,
        offset_x_m: f64,
        offset_y_m: f64,
        offset_theta_rad: f64,
    },
}

/// Whether a sensor is sending scans.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SensorStatus {
    /// Sending: its scans are fused.
    Up,
    /// Silent for longer than the room's `sensor_down_s`.
    Down,
}

impl LiveMessage {
    /// The message as the JSON text sent to a client.
    pub fn to_json(&self) -> String {
        // Every field is a string, a number, a sequence or a map with string keys:
        // serialising cannot fail (serde_json writes a non-finite number as null).
        serde_json::to_string(self).unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sensor_messages_name_the_sensor_and_its_state() {
        let down = LiveMessage::Sensor {
            stamp: 12.5,
            sensor_id: "lrf-b".into(),
            state: SensorStatus::Down,
        };
        let value: serde_json::Value = serde_json::from_str(&down.to_json()).expect("JSON");
        assert_eq!(value["type"], "sensor");
        assert_eq!(value["sensor_id"], "lrf-b");
        assert_eq!(value["state"], "down");
        assert_eq!(
            serde_json::from_str::<LiveMessage>(&down.to_json()).expect("reads back"),
            down
        );
    }

    #[test]
    fn bump_messages_carry_the_offset() {
        let bump = LiveMessage::SensorBump {
            stamp: 14.0,
            sensor_id: "lrf-b".into(),
            bumped: true,
            offset_x_m: -0.021,
            offset_y_m: 0.021,
            offset_theta_rad: 0.017,
        };
        let value: serde_json::Value = serde_json::from_str(&bump.to_json()).expect("JSON");
        assert_eq!(value["type"], "sensor_bump");
        assert_eq!(value["bumped"], true);
        assert_eq!(value["offset_x_m"], -0.021);
        assert_eq!(
            serde_json::from_str::<LiveMessage>(&bump.to_json()).expect("reads back"),
            bump
        );
    }

    #[test]
    fn messages_are_tagged_by_type_and_read_back() {
        let closed = LiveMessage::Session {
            session_id: "sess_1".into(),
            state: SessionState::Closed,
        };
        let text = closed.to_json();
        let value: serde_json::Value = serde_json::from_str(&text).expect("JSON");
        assert_eq!(value["type"], "session");
        assert_eq!(value["state"], "closed");
        assert_eq!(
            serde_json::from_str::<LiveMessage>(&text).expect("reads back"),
            closed
        );
        let points = LiveMessage::Points {
            stamp: 2.5,
            sensor_id: "lrf-a".into(),
            xy: vec![1.0, 2.0],
        };
        let value: serde_json::Value = serde_json::from_str(&points.to_json()).expect("JSON");
        assert_eq!(value["type"], "points");
        assert_eq!(value["xy"], serde_json::json!([1.0, 2.0]));
    }
}
