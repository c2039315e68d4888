//! A session as an MCAP file for Foxglove: raw scans, people and the line map.
//!
//! Owns the topics and the file layout of the export (the Foxglove messages come from
//! [`crate::foxglove`]); the route that streams it is
//! `GET /api/v1/sessions/{id}/recording.mcap` ([`crate::api::recordings`]). Topics:
//! - `/scans/{sensor_id}`: each journaled scan, as `foxglove.LaserScan` (JSON, in the room
//!   frame with the sensor's pose; beams without a return are `null`, the ROS bridge
//!   convention, since JSON has no NaN) or, when asked, `sensor_msgs/msg/LaserScan` (CDR, in
//!   the sensor's frame, NaN for no return);
//! - `/tf`: `foxglove.FrameTransform` room → sensor, at a sensor's first scan and with every
//!   scan that carries its own pose;
//! - `/people`: `foxglove.SceneUpdate` per frame, one entity per track (`track-{id}`, a
//!   cylinder and its id as text), and a deletion when a track ends;
//! - `/map`: `foxglove.SceneUpdate` with the line map as one line list, at the map's stamp.
//!
//! Log times are scan time (nanoseconds since the Unix epoch). The writer makes zstd chunks
//! with message indexes and a summary, so Foxglove seeks in the file; it writes to an
//! in-memory buffer that the caller drains as the file grows, so a session of hours is never
//! held whole.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::io::Write;
use std::sync::{Arc, Mutex, PoisonError};

use lidarspace_core::ros::{LaserScanMsg, encode_cdr, stamp_parts};
use lidarspace_model::{MapSnapshot, Sensor};
use mcap::records::MessageHeader;
use mcap::write::NoSeek;

use crate::foxglove::{self, nanoseconds};
use crate::store::RecordedScan;

/// How scans are written.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum ScanEncoding {
    /// `foxglove.LaserScan` in JSON.
    #[default]
    Foxglove,
    /// `sensor_msgs/msg/LaserScan` in CDR (ROS 2).
    Ros2,
}

/// The growing file, shared between the writer and the caller that drains it.
#[derive(Clone, Default)]
struct Drain(Arc<Mutex<Vec<u8>>>);

impl Write for Drain {
    fn write(&mut self, bytes: &[u8]) -> std::io::Result<usize> {
        self.0
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .extend_from_slice(bytes);
        Ok(bytes.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// One session's MCAP file being written.
pub struct SessionMcap {
    writer: mcap::Writer<NoSeek<Drain>>,
    drain: Drain,
    encoding: ScanEncoding,
    sensors: HashMap<String, Sensor>,
    /// Channel per sensor, made at its first scan.
    scan_channels: HashMap<String, u16>,
    scan_schema: u16,
    tf: u16,
    people: u16,
    map: u16,
    /// Tracks in the previous frame, to delete those that ended.
    shown: BTreeSet<i64>,
    sequence: u32,
    session_id: String,
}

impl SessionMcap {
    pub fn new(
        session_id: &str,
        sensors: Vec<Sensor>,
        encoding: ScanEncoding,
    ) -> mcap::McapResult<Self> {
        let drain = Drain::default();
        let mut writer = mcap::WriteOptions::new()
            .disable_seeking(true)
            .profile("")
            .library(concat!("lidarspace ", env!("CARGO_PKG_VERSION")))
            .create(NoSeek::new(drain.clone()))?;
        let scan_schema = match encoding {
            ScanEncoding::Foxglove => writer.add_schema(
                "foxglove.LaserScan",
                "jsonschema",
                foxglove::LASER_SCAN_SCHEMA.as_bytes(),
            )?,
            ScanEncoding::Ros2 => writer.add_schema(
                "sensor_msgs/msg/LaserScan",
                "ros2msg",
                lidarspace_core::ros::LASER_SCAN_ROS2MSG.as_bytes(),
            )?,
        };
        let tf_schema = writer.add_schema(
            "foxglove.FrameTransform",
            "jsonschema",
            foxglove::FRAME_TRANSFORM_SCHEMA.as_bytes(),
        )?;
        let scene_schema = writer.add_schema(
            "foxglove.SceneUpdate",
            "jsonschema",
            foxglove::SCENE_UPDATE_SCHEMA.as_bytes(),
        )?;
        let none = BTreeMap::new();
        let tf = writer.add_channel(tf_schema, "/tf", "json", &none)?;
        let people = writer.add_channel(scene_schema, "/people", "json", &none)?;
        let map = writer.add_channel(scene_schema, "/map", "json", &none)?;
        Ok(SessionMcap {
            writer,
            drain,
            encoding,
            sensors: sensors
                .into_iter()
                .map(|s| (s.sensor_id.clone(), s))
                .collect(),
            scan_channels: HashMap::new(),
            scan_schema,
            tf,
            people,
            map,
            shown: BTreeSet::new(),
            sequence: 0,
            session_id: session_id.to_string(),
        })
    }

    /// The bytes written since the last call.
    pub fn take_bytes(&mut self) -> Vec<u8> {
        std::mem::take(&mut *self.drain.0.lock().unwrap_or_else(PoisonError::into_inner))
    }

    /// Bytes waiting to be taken.
    pub fn pending_bytes(&self) -> usize {
        self.drain
            .0
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .len()
    }

    fn put(&mut self, channel_id: u16, stamp: f64, data: &[u8]) -> mcap::McapResult<()> {
        self.sequence = self.sequence.wrapping_add(1);
        let log_time = nanoseconds(stamp);
        self.writer.write_to_known_channel(
            &MessageHeader {
                channel_id,
                sequence: self.sequence,
                log_time,
                publish_time: log_time,
            },
            data,
        )
    }

    /// One journaled scan (and its frame transform when it is the sensor's first or carries a
    /// pose). Scans of a sensor the room no longer has are left out: their beam angles are unknown.
    pub fn write_scan(&mut self, scan: &RecordedScan) -> mcap::McapResult<()> {
        // A copy: `put` borrows the whole writer.
        let Some(sensor) = self.sensors.get(&scan.sensor_id).cloned() else {
            return Ok(());
        };
        let pose = scan.pose.unwrap_or(sensor.pose);
        let first = !self.scan_channels.contains_key(&scan.sensor_id);
        if first || scan.pose.is_some() {
            let tf = foxglove::frame_transform(scan.stamp, &scan.sensor_id, &pose);
            self.put(self.tf, scan.stamp, tf.to_string().as_bytes())?;
        }
        let channel = match self.scan_channels.get(&scan.sensor_id) {
            Some(&id) => id,
            None => {
                let encoding = match self.encoding {
                    ScanEncoding::Foxglove => "json",
                    ScanEncoding::Ros2 => "cdr",
                };
                let id = self.writer.add_channel(
                    self.scan_schema,
                    &format!("/scans/{}", scan.sensor_id),
                    encoding,
                    &BTreeMap::new(),
                )?;
                self.scan_channels.insert(scan.sensor_id.clone(), id);
                id
            }
        };
        let data = match self.encoding {
            ScanEncoding::Foxglove => foxglove::laser_scan(
                scan.stamp,
                &sensor,
                &pose,
                &scan.ranges,
                scan.intensities.as_deref(),
            )
            .to_string()
            .into_bytes(),
            ScanEncoding::Ros2 => {
                let (stamp_sec, stamp_nanosec) = stamp_parts(scan.stamp);
                let last_angle = sensor.angle_min
                    + scan.ranges.len().saturating_sub(1) as f64 * sensor.angle_increment;
                encode_cdr(&LaserScanMsg {
                    stamp_sec,
                    stamp_nanosec,
                    frame_id: scan.sensor_id.clone(),
                    angle_min: sensor.angle_min as f32,
                    angle_max: last_angle as f32,
                    angle_increment: sensor.angle_increment as f32,
                    time_increment: sensor.time_increment.unwrap_or(0.0) as f32,
                    scan_time: sensor.scan_time.unwrap_or(0.0) as f32,
                    range_min: sensor.range_min as f32,
                    range_max: sensor.range_max as f32,
                    ranges: scan.ranges.clone(),
                    intensities: scan.intensities.clone().unwrap_or_default(),
                })
            }
        };
        self.put(channel, scan.stamp, &data)
    }

    /// One frame's people: (track id, x, y) in the room frame, metres.
    pub fn write_people(&mut self, stamp: f64, people: &[(i64, f64, f64)]) -> mcap::McapResult<()> {
        let update = foxglove::people_update(stamp, people, &mut self.shown);
        self.put(self.people, stamp, update.to_string().as_bytes())
    }

    /// The session's line map.
    pub fn write_map(&mut self, map: &MapSnapshot) -> mcap::McapResult<()> {
        let update = foxglove::map_update(map);
        self.put(self.map, map.stamp, update.to_string().as_bytes())
    }

    /// Ends the file (the summary and its indexes) and gives the last bytes.
    pub fn finish(mut self) -> mcap::McapResult<Vec<u8>> {
        // At the end: a metadata record closes the open chunk, and a chunk of schemas alone
        // would carry no message index.
        self.writer.write_metadata(&mcap::records::Metadata {
            name: "lidarspace".into(),
            metadata: BTreeMap::from([("session_id".to_string(), self.session_id.clone())]),
        })?;
        // People still shown at the end stay: the file ends, not the tracks.
        self.writer.finish()?;
        Ok(self.take_bytes())
    }
}
