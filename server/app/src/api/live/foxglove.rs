//! The live stream in the Foxglove WebSocket protocol (`foxglove.websocket.v1`), so the
//! Foxglove app shows a room without our viewer.
//!
//! Same authentication, `Origin` rule, socket caps, keepalive and revocation as the JSON
//! stream (it is the same socket loop with another [`LiveOutput`]). Channels, all JSON:
//! - `/people`: `foxglove.SceneUpdate` per fused frame, one entity per track, deletions when
//!   a track ends (and all people deleted when the session closes);
//! - `/map`: `foxglove.SceneUpdate` with the line map, when it changes;
//! - `/tf`: `foxglove.FrameTransform` room → sensor, when subscribed and with each scan that
//!   carries its own pose;
//! - `/scans/{sensor_id}`: each scan as `foxglove.LaserScan` in the room frame;
//! - `/zones`: `foxglove.SceneUpdate` with the room's zones and counting lines, on subscribe,
//!   when they change and when their counts change (occupancy and crossings in the labels).
//!
//! A client subscribes and unsubscribes by channel; one subscription per channel, so its
//! subscriptions are bounded by the channels. A slow client skips to the newest messages like
//! any live socket: nothing queues per client.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;

use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::{Message, WebSocketUpgrade};
use axum::extract::{Path, Query, State};
use axum::response::Response;
use lidarspace_core::zones::ZoneCount;
use lidarspace_model::{Room, Sensor, SessionState, Zone};
use serde::Deserialize;
use serde_json::{Value, json};

use super::{
    AppState, LiveEvent, LiveOutput, LiveParams, RequestParts, ZoneCounts, room_stream,
    session_stream, text,
};
use crate::api::error::{ApiResult, Problem};
use crate::foxglove;

/// The WebSocket subprotocol of the Foxglove protocol, version 1.
pub const SUBPROTOCOL: &str = "foxglove.websocket.v1";

const PEOPLE: u32 = 1;
const MAP: u32 = 2;
const TF: u32 = 3;
const ZONES: u32 = 4;
/// Channel of the room's first sensor's scans; the others follow in sensor order.
const FIRST_SCAN_CHANNEL: u32 = 16;

/// Opcode of a binary Message Data frame.
const MESSAGE_DATA: u8 = 0x01;

/// Status levels.
const WARNING: u8 = 1;
const ERROR: u8 = 2;

#[utoipa::path(get, path = "/api/v1/rooms/{room_id}/foxglove", tag = "live", security(("bearer" = [])),
    params(("room_id" = String, Path), ("ticket" = Option<String>, Query, description = "A ticket from `POST /api/v1/live-tickets`, for browsers")),
    description = "WebSocket in the Foxglove WebSocket protocol (subprotocol `foxglove.websocket.v1`), following the room's \
        open session from session to session: channels `/people`, `/map` and `/zones` (`foxglove.SceneUpdate`; zones sent on subscribe and when they \
        or their counts change), `/tf` (`foxglove.FrameTransform` room → sensor) and `/scans/{sensor_id}` \
        (`foxglove.LaserScan` in the room frame), JSON.",
    responses((status = 101, description = "Switching to the WebSocket protocol"), (status = 400, body = Problem),
        (status = 401, body = Problem), (status = 403, body = Problem), (status = 404, body = Problem),
        (status = 429, body = Problem, description = "The token has as many live sockets open as it may (`--max-sockets-per-token`)"),
        (status = 503, body = Problem, description = "The server has as many live sockets open as it may (`--max-sockets`)")))]
pub(super) async fn room_foxglove(
    State(state): State<AppState>,
    Path(room_id): Path<String>,
    Query(params): Query<LiveParams>,
    RequestParts(parts): RequestParts,
    upgrade: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> ApiResult<Response> {
    room_stream(
        state,
        room_id,
        params,
        parts,
        upgrade,
        FoxgloveOutput::default(),
    )
    .await
}

#[utoipa::path(get, path = "/api/v1/sessions/{session_id}/foxglove", tag = "live", security(("bearer" = [])),
    params(("session_id" = String, Path), ("ticket" = Option<String>, Query, description = "A ticket from `POST /api/v1/live-tickets`, for browsers")),
    description = "WebSocket in the Foxglove WebSocket protocol for one session until it closes; channels as for a room.",
    responses((status = 101, description = "Switching to the WebSocket protocol"), (status = 400, body = Problem),
        (status = 401, body = Problem), (status = 403, body = Problem), (status = 404, body = Problem),
        (status = 429, body = Problem, description = "The token has as many live sockets open as it may (`--max-sockets-per-token`)"),
        (status = 503, body = Problem, description = "The server has as many live sockets open as it may (`--max-sockets`)")))]
pub(super) async fn session_foxglove(
    State(state): State<AppState>,
    Path(session_id): Path<String>,
    Query(params): Query<LiveParams>,
    RequestParts(parts): RequestParts,
    upgrade: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> ApiResult<Response> {
    session_stream(
        state,
        session_id,
        params,
        parts,
        upgrade,
        FoxgloveOutput::default(),
    )
    .await
}

/// One Foxglove client: the room's sensors and what it subscribed to.
#[derive(Default)]
pub(super) struct FoxgloveOutput {
    sensors: Vec<Sensor>,
    /// Subscription id → channel id (one per channel).
    subscriptions: BTreeMap<u32, u32>,
    /// Tracks in the last `/people` update sent.
    shown: BTreeSet<i64>,
    /// Scan time of the newest frame or scan seen: the time of messages sent for no frame of
    /// their own (a deletion only removes entities stamped before it).
    newest_stamp: f64,
    /// The room's zones as last read.
    zones: Arc<Vec<Zone>>,
    /// The session's newest counts by zone id (empty between sessions).
    zone_counts: BTreeMap<u64, ZoneCount>,
    /// Zones in the last `/zones` update sent.
    shown_zones: BTreeSet<u64>,
}

/// A client's JSON message (the operations this server offers).
#[derive(Deserialize)]
#[serde(tag = "op", rename_all = "camelCase")]
enum ClientOp {
    Subscribe {
        subscriptions: Vec<Subscription>,
    },
    Unsubscribe {
        #[serde(rename = "subscriptionIds")]
        subscription_ids: Vec<u32>,
    },
}

#[derive(Deserialize)]
struct Subscription {
    id: u32,
    #[serde(rename = "channelId")]
    channel_id: u32,
}

fn status(level: u8, message: String) -> Message {
    text(json!({"op": "status", "level": level, "message": message}).to_string())
}

impl FoxgloveOutput {
    fn channels(&self) -> Vec<Value> {
        let schema = |name: &str, text: &str| (name.to_string(), text.to_string());
        let mut channels = vec![
            (
                PEOPLE,
                "/people".to_string(),
                schema("foxglove.SceneUpdate", foxglove::SCENE_UPDATE_SCHEMA),
            ),
            (
                MAP,
                "/map".to_string(),
                schema("foxglove.SceneUpdate", foxglove::SCENE_UPDATE_SCHEMA),
            ),
            (
                TF,
                "/tf".to_string(),
                schema("foxglove.FrameTransform", foxglove::FRAME_TRANSFORM_SCHEMA),
            ),
            (
                ZONES,
                "/zones".to_string(),
                schema("foxglove.SceneUpdate", foxglove::SCENE_UPDATE_SCHEMA),
            ),
        ];
        for (index, sensor) in self.sensors.iter().enumerate() {
            channels.push((
                FIRST_SCAN_CHANNEL + index as u32,
                format!("/scans/{}", sensor.sensor_id),
                schema("foxglove.LaserScan", foxglove::LASER_SCAN_SCHEMA),
            ));
        }
        channels
            .into_iter()
            .map(|(id, topic, (schema_name, schema))| {
                json!({"id": id, "topic": topic, "encoding": "json", "schemaName": schema_name,
                       "schema": schema, "schemaEncoding": "jsonschema"})
            })
            .collect()
    }

    fn known_channel(&self, channel: u32) -> bool {
        matches!(channel, PEOPLE | MAP | TF | ZONES)
            || (FIRST_SCAN_CHANNEL..FIRST_SCAN_CHANNEL + self.sensors.len() as u32)
                .contains(&channel)
    }

    /// Message Data frames of `channel`'s subscription, if it has one.
    fn publish(&self, channel: u32, stamp: f64, payload: &Value) -> Option<Message> {
        let (&subscription, _) = self.subscriptions.iter().find(|(_, c)| **c == channel)?;
        let payload = payload.to_string();
        let mut frame = Vec::with_capacity(13 + payload.len());
        frame.push(MESSAGE_DATA);
        frame.extend_from_slice(&subscription.to_le_bytes());
        frame.extend_from_slice(&foxglove::nanoseconds(stamp).to_le_bytes());
        frame.extend_from_slice(payload.as_bytes());
        Some(Message::Binary(frame.into()))
    }

    /// Each sensor's registered pose, for a new `/tf` subscription.
    fn transforms(&self, stamp: f64) -> Vec<Message> {
        self.sensors
            .iter()
            .filter_map(|s| {
                self.publish(
                    TF,
                    stamp,
                    &foxglove::frame_transform(stamp, &s.sensor_id, &s.pose),
                )
            })
            .collect()
    }

    fn subscribe(&mut self, subscriptions: Vec<Subscription>) -> Vec<Message> {
        let mut replies = Vec::new();
        for Subscription { id, channel_id } in subscriptions {
            if !self.known_channel(channel_id) {
                replies.push(status(WARNING, format!("no channel {channel_id}")));
            } else if self.subscriptions.contains_key(&id) {
                replies.push(status(WARNING, format!("subscription id {id} is in use")));
            } else if self.subscriptions.values().any(|c| *c == channel_id) {
                replies.push(status(
                    WARNING,
                    format!("channel {channel_id} is already subscribed"),
                ));
            } else {
                self.subscriptions.insert(id, channel_id);
                if channel_id == TF {
                    replies.extend(self.transforms(self.newest_stamp));
                }
                if channel_id == PEOPLE {
                    self.shown.clear();
                }
                if channel_id == ZONES {
                    self.shown_zones.clear();
                    replies.extend(self.publish_zones(self.newest_stamp));
                }
            }
        }
        replies
    }

    /// The zones with their counts on `/zones`, if subscribed.
    fn publish_zones(&mut self, stamp: f64) -> Option<Message> {
        if !self.subscriptions.values().any(|c| *c == ZONES) {
            return None;
        }
        let update =
            foxglove::zones_update(stamp, &self.zones, &self.zone_counts, &mut self.shown_zones);
        self.publish(ZONES, stamp, &update)
    }

    /// New counts: `/zones` again when any zone's changed.
    fn set_counts(&mut self, stamp: f64, counts: &[ZoneCount]) -> Vec<Message> {
        let stamp = stamp.max(self.newest_stamp);
        let counts: BTreeMap<u64, ZoneCount> =
            counts.iter().map(|c| (c.zone_id, c.clone())).collect();
        if counts == self.zone_counts {
            return Vec::new();
        }
        self.zone_counts = counts;
        self.publish_zones(stamp).into_iter().collect()
    }
}

impl LiveOutput for FoxgloveOutput {
    fn subprotocol(&self) -> Option<&'static str> {
        Some(SUBPROTOCOL)
    }

    fn opening(
        &mut self,
        room: Room,
        sensors: Vec<Sensor>,
        session_id: Option<&str>,
    ) -> Vec<Message> {
        self.sensors = sensors;
        let info = json!({"op": "serverInfo", "name": format!("lidarspace room {}", room.name),
            "capabilities": [], "metadata": {"room_id": room.id, "session_id": session_id.unwrap_or("")}});
        let advertise = json!({"op": "advertise", "channels": self.channels()});
        vec![text(info.to_string()), text(advertise.to_string())]
    }

    fn wants_scans(&self) -> bool {
        // Subscriptions change while the socket lives; scans are made for it all along.
        true
    }

    fn session(&mut self, session_id: &str, state: SessionState) -> Vec<Message> {
        let mut out = vec![status(
            0,
            format!("session {session_id} is {}", state.as_str()),
        )];
        if state == SessionState::Closed && !self.shown.is_empty() {
            let clear = foxglove::people_update(self.newest_stamp, &[], &mut self.shown);
            out.extend(self.publish(PEOPLE, self.newest_stamp, &clear));
        }
        if state == SessionState::Closed {
            // Counts are the session's: none until the next one has some.
            out.extend(self.set_counts(self.newest_stamp, &[]));
        }
        out
    }

    fn event(&mut self, event: &LiveEvent) -> Vec<Message> {
        match event {
            LiveEvent::Frame(frame) => {
                self.newest_stamp = self.newest_stamp.max(frame.stamp);
                if !self.subscriptions.values().any(|c| *c == PEOPLE) {
                    return Vec::new();
                }
                let people: Vec<(i64, f64, f64)> = frame
                    .people
                    .iter()
                    .map(|p| (p.track_id as i64, p.x, p.y))
                    .collect();
                let update = foxglove::people_update(frame.stamp, &people, &mut self.shown);
                self.publish(PEOPLE, frame.stamp, &update)
                    .into_iter()
                    .collect()
            }
            LiveEvent::Map(map) => self
                .publish(MAP, map.stamp, &foxglove::map_update(map))
                .into_iter()
                .collect(),
            LiveEvent::Points {
                stamp,
                sensor_id,
                ranges,
                pose,
                ..
            } => {
                let Some(index) = self.sensors.iter().position(|s| s.sensor_id == *sensor_id)
                else {
                    return Vec::new();
                };
                self.newest_stamp = self.newest_stamp.max(*stamp);
                let sensor = &self.sensors[index];
                let mut out = Vec::new();
                if let Some(pose) = pose {
                    out.extend(self.publish(
                        TF,
                        *stamp,
                        &foxglove::frame_transform(*stamp, sensor_id, pose),
                    ));
                }
                let channel = FIRST_SCAN_CHANNEL + index as u32;
                if self.subscriptions.values().any(|c| *c == channel) {
                    let scan = foxglove::laser_scan(
                        *stamp,
                        sensor,
                        pose.as_ref().unwrap_or(&sensor.pose),
                        ranges,
                        None,
                    );
                    out.extend(self.publish(channel, *stamp, &scan));
                }
                out
            }
            LiveEvent::Session { session_id, state } => self.session(session_id, *state),
            LiveEvent::Counts(counts) => self.counts(counts),
            LiveEvent::Zones(zones) => self.zones(zones),
            LiveEvent::Zone(_) | LiveEvent::Sensor { .. } | LiveEvent::SensorBump { .. } => {
                Vec::new()
            }
        }
    }

    fn counts(&mut self, counts: &ZoneCounts) -> Vec<Message> {
        self.set_counts(counts.stamp, &counts.zones)
    }

    fn wants_zones(&self) -> bool {
        true
    }

    fn zones(&mut self, zones: &Arc<Vec<Zone>>) -> Vec<Message> {
        if **zones == *self.zones {
            return Vec::new();
        }
        self.zones = zones.clone();
        self.publish_zones(self.newest_stamp).into_iter().collect()
    }

    fn client(&mut self, message: &Message) -> Vec<Message> {
        match message {
            Message::Text(body) => match serde_json::from_str::<ClientOp>(body.as_str()) {
                Ok(ClientOp::Subscribe { subscriptions }) => self.subscribe(subscriptions),
                Ok(ClientOp::Unsubscribe { subscription_ids }) => {
                    for id in subscription_ids {
                        self.subscriptions.remove(&id);
                    }
                    Vec::new()
                }
                Err(e) => vec![status(
                    ERROR,
                    format!("unsupported or malformed message: {e}"),
                )],
            },
            Message::Binary(_) => vec![status(ERROR, "client publishing is not supported".into())],
            Message::Ping(_) | Message::Pong(_) | Message::Close(_) => Vec::new(),
        }
    }
}
