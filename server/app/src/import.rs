//! `lidarspace import carmen|mcap|rosbag FILE`: a recording into a new session, through the public REST API.
//!
//! CARMEN logs carry the robot's pose with each scan. ROS files (ROS 2 MCAP with
//! `sensor_msgs/msg/LaserScan` in CDR, ROS 1 bags with `sensor_msgs/LaserScan`) give one
//! sensor per LaserScan topic, registered from its first message's geometry; the messages
//! are decoded by [`lidarspace_core::ros`], the containers read with the `mcap` and
//! `rosbag` crates, and the file is read twice (topics first, then the scans) so it is
//! never held decoded in memory.
//!
//! A thin wrapper of [`crate::replay`]: it makes the room (unless given) and the
//! laser, opens a session, replays the log into it at full speed, closes it and
//! reports the line map. `lidarspace replay FILE --format carmen --room R` does
//! the upload alone, into a room's open session.

use std::collections::HashMap;

use anyhow::{Context, ensure};
use lidarspace_core::carmen;
use lidarspace_core::ros::{self, LaserScanMsg};
use lidarspace_model::Pose;
use serde_json::json;

use crate::client::ApiClient;
use crate::replay::{self, Encoding, Format, ReplayOptions, ScanRecord, Speed, Target};

pub struct ImportOptions {
    pub file: std::path::PathBuf,
    pub server: String,
    pub token: String,
    /// An existing room; when missing, a room named after the file is made (needs the admin token).
    pub room: Option<String>,
    /// Scans per request.
    pub batch: usize,
    /// Hide the progress bar (scripts, tests).
    pub quiet: bool,
}

/// What an import did.
pub struct ImportSummary {
    pub room_id: String,
    pub session_id: String,
    pub scans: usize,
    pub accepted: i64,
    pub late: i64,
    pub segments: usize,
}

/// The sensor id CARMEN scans are registered under (the front laser).
pub const SENSOR_ID: &str = replay::CARMEN_SENSOR_ID;

pub async fn carmen(options: ImportOptions) -> anyhow::Result<ImportSummary> {
    ensure!(options.batch >= 1, "--batch must be at least 1");
    let text = std::fs::read_to_string(&options.file)
        .with_context(|| format!("reading {}", options.file.display()))?;
    let log = carmen::parse_str(&text).map_err(|e| anyhow::anyhow!("{e}"))?;
    ensure!(
        !log.scans.is_empty(),
        "{} has no FLASER scans",
        options.file.display()
    );
    let api = ApiClient::new(&options.server, &options.token)?;
    let room_id = match &options.room {
        Some(room) => room.clone(),
        None => {
            let (min_x, max_x) = log
                .scans
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), s| {
                    (lo.min(s.x), hi.max(s.x))
                });
            let (min_y, max_y) = log
                .scans
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), s| {
                    (lo.min(s.y), hi.max(s.y))
                });
            let name = options
                .file
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_else(|| "carmen".into());
            let room = api
                .call(reqwest::Method::POST, "/api/v1/rooms",
                    Some(json!({"name": name, "width_m": extent(min_x, max_x), "depth_m": extent(min_y, max_y)})))
                .await?;
            room["id"].as_str().context("room id")?.to_string()
        }
    };
    // The laser before the session: a session knows the sensors registered when it opened.
    replay::ensure_carmen_sensor(&api, &room_id, &log.model).await?;
    let session_id = open_session(&api, &room_id).await?;
    drop(text);
    let replayed = replay::run(ReplayOptions {
        file: options.file.clone(),
        server: options.server.clone(),
        token: options.token.clone(),
        target: Target::Session(session_id.clone()),
        speed: Speed::Max,
        format: Format::Carmen,
        batch: options.batch,
        encoding: Encoding::Json,
        max_retries: 8,
        quiet: options.quiet,
    })
    .await?;
    finish_import(&api, room_id, session_id, replayed.scans).await
}

/// Opens the import's session in the room.
async fn open_session(api: &ApiClient, room_id: &str) -> anyhow::Result<String> {
    let session = api
        .call(
            reqwest::Method::POST,
            &format!("/api/v1/rooms/{room_id}/sessions"),
            Some(json!({})),
        )
        .await?;
    Ok(session["id"].as_str().context("session id")?.to_string())
}

/// Closes the import's session and reports what the server made of it.
async fn finish_import(
    api: &ApiClient,
    room_id: String,
    session_id: String,
    scans: u64,
) -> anyhow::Result<ImportSummary> {
    let closed = api
        .call(
            reqwest::Method::POST,
            &format!("/api/v1/sessions/{session_id}/close"),
            Some(json!({})),
        )
        .await?;
    let map = api
        .call(
            reqwest::Method::GET,
            &format!("/api/v1/sessions/{session_id}/map"),
            None,
        )
        .await?;
    Ok(ImportSummary {
        room_id,
        session_id,
        scans: scans as usize,
        accepted: closed["scans_accepted"].as_i64().unwrap_or(0),
        late: closed["scans_late"].as_i64().unwrap_or(0),
        segments: map["segments"].as_array().map_or(0, Vec::len),
    })
}

/// A room side that holds the log's poses: the server takes poses within the room's
/// extent of the origin (plus a margin), wherever in the room the origin is.
fn extent(min: f64, max: f64) -> f64 {
    (max - min).max(min.abs()).max(max.abs()).max(1.0)
}

/// Which ROS container a file is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RosContainer {
    /// ROS 2 MCAP with `sensor_msgs/msg/LaserScan` in CDR.
    Mcap,
    /// ROS 1 `.bag` (v2.0) with `sensor_msgs/LaserScan`.
    Rosbag,
}

/// `lidarspace import mcap|rosbag`: what to read and where it goes.
pub struct RosImportOptions {
    pub import: ImportOptions,
    /// Topic → sensor id; empty = every LaserScan topic, named after its messages' frame id.
    pub topics: Vec<(String, String)>,
    /// Sensor id → pose in the room frame for sensors the room does not have yet (default: the origin).
    pub poses: Vec<(String, Pose)>,
}

/// One LaserScan topic of the file and the sensor its scans go to.
struct ScanTopic {
    sensor_id: String,
    /// The first message: the sensor's geometry.
    first: LaserScanMsg,
    count: u64,
}

/// A `topic=sensor` argument.
pub fn parse_topic_mapping(text: &str) -> Result<(String, String), String> {
    match text.split_once('=') {
        Some((topic, sensor)) if !topic.is_empty() && valid_sensor_id(sensor) => {
            Ok((topic.to_string(), sensor.to_string()))
        }
        _ => Err(format!(
            "`{text}`: expected TOPIC=SENSOR_ID, e.g. /scan=lrf-a (sensor ids: 1-64 of A-Z a-z 0-9 . _ -)"
        )),
    }
}

/// A `sensor=x,y,theta` argument (metres, radians).
pub fn parse_pose_mapping(text: &str) -> Result<(String, Pose), String> {
    let bad = || {
        format!("`{text}`: expected SENSOR_ID=X,Y,THETA (metres, radians), e.g. lrf-a=1.5,0,1.57")
    };
    let (sensor, numbers) = text.split_once('=').ok_or_else(bad)?;
    let values: Vec<f64> = numbers
        .split(',')
        .map(|v| v.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| bad())?;
    match values[..] {
        [x, y, theta] if valid_sensor_id(sensor) && values.iter().all(|v| v.is_finite()) => {
            Ok((sensor.to_string(), Pose { x, y, theta }))
        }
        _ => Err(bad()),
    }
}

fn valid_sensor_id(id: &str) -> bool {
    (1..=64).contains(&id.len())
        && id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'-'))
}

/// A frame id as a sensor id: leading slashes dropped, other characters outside the id set as `-`.
fn sensor_id_of_frame(frame_id: &str) -> String {
    let id: String = frame_id
        .trim_start_matches('/')
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-') {
                c
            } else {
                '-'
            }
        })
        .take(64)
        .collect();
    if id.is_empty() { "laser".into() } else { id }
}

/// An opened ROS file.
enum RosFile {
    Mcap(memmap2::Mmap),
    Rosbag(rosbag::RosBag),
}

/// One LaserScan message and its topic.
type TopicScan = anyhow::Result<(String, LaserScanMsg)>;

impl RosFile {
    fn open(container: RosContainer, path: &std::path::Path) -> anyhow::Result<RosFile> {
        let opening = || format!("opening {}", path.display());
        Ok(match container {
            RosContainer::Mcap => {
                let file = std::fs::File::open(path).with_context(opening)?;
                // SAFETY: the file is only read; one changed under the import gives wrong scans or
                // a decoding error (every length is checked), not undefined behaviour here.
                RosFile::Mcap(unsafe { memmap2::Mmap::map(&file) }.with_context(opening)?)
            }
            RosContainer::Rosbag => {
                RosFile::Rosbag(rosbag::RosBag::new(path).with_context(opening)?)
            }
        })
    }

    /// Every LaserScan message with its topic, in file order, decoded one chunk at a time.
    /// Messages of other types are skipped; a LaserScan that does not decode is an error that
    /// names its topic and position.
    fn scans(&self) -> anyhow::Result<Box<dyn Iterator<Item = TopicScan> + '_>> {
        match self {
            RosFile::Mcap(bytes) => {
                let messages = mcap::MessageStream::new(bytes)?.enumerate();
                Ok(Box::new(messages.filter_map(|(index, message)| {
                    let message = match message {
                        Ok(m) => m,
                        Err(e) => {
                            return Some(Err(
                                anyhow::Error::from(e).context(format!("MCAP message {index}"))
                            ));
                        }
                    };
                    let channel = &message.channel;
                    let is_scan = channel.message_encoding == "cdr"
                        && channel
                            .schema
                            .as_ref()
                            .is_some_and(|s| s.name == "sensor_msgs/msg/LaserScan");
                    is_scan.then(|| {
                        let scan = ros::decode_cdr(&message.data).with_context(|| {
                            format!(
                                "message {index} on {} (sequence {})",
                                channel.topic, message.sequence
                            )
                        })?;
                        Ok((channel.topic.clone(), scan))
                    })
                })))
            }
            RosFile::Rosbag(bag) => {
                // Connections are declared inside the chunks, before their first message.
                let mut topics: HashMap<u32, Option<String>> = HashMap::new();
                Ok(Box::new(bag.chunk_records().flat_map(
                    move |record| -> Vec<TopicScan> {
                        let chunk = match record {
                            Ok(rosbag::ChunkRecord::Chunk(chunk)) => chunk,
                            Ok(_) => return Vec::new(),
                            Err(e) => return vec![Err(anyhow::anyhow!("bag chunk: {e}"))],
                        };
                        let mut out = Vec::new();
                        for message in chunk.messages() {
                            match message {
                                Ok(rosbag::MessageRecord::Connection(c)) => {
                                    let topic = (c.tp == "sensor_msgs/LaserScan")
                                        .then(|| c.topic.to_string());
                                    topics.insert(c.id, topic);
                                }
                                Ok(rosbag::MessageRecord::MessageData(m)) => {
                                    if let Some(Some(topic)) = topics.get(&m.conn_id) {
                                        out.push(
                                            ros::decode_ros1(m.data)
                                                .with_context(|| {
                                                    format!(
                                                        "message on {topic} logged at {} ns",
                                                        m.time
                                                    )
                                                })
                                                .map(|scan| (topic.clone(), scan)),
                                        );
                                    }
                                }
                                Err(e) => out.push(Err(anyhow::anyhow!("bag message: {e}"))),
                            }
                        }
                        out
                    },
                )))
            }
        }
    }
}

/// A ROS scan as the API takes it: NaN and ±inf (REP 117) are no return.
fn ros_record(sensor_id: &str, scan: LaserScanMsg) -> ScanRecord {
    let beams = |v: Vec<f32>| -> Vec<Option<f32>> {
        v.into_iter().map(|r| r.is_finite().then_some(r)).collect()
    };
    ScanRecord {
        sensor_id: sensor_id.to_string(),
        stamp: scan.stamp(),
        ranges: beams(scan.ranges),
        intensities: (!scan.intensities.is_empty()).then(|| beams(scan.intensities)),
        pose: None,
    }
}

/// The sensor a topic's first message describes, as `PUT .../sensors/{id}` takes it.
fn sensor_body(first: &LaserScanMsg, pose: Pose) -> serde_json::Value {
    let beams = first.ranges.len().max(1);
    let angle_increment = f64::from(first.angle_increment);
    let angle_min = f64::from(first.angle_min);
    json!({"model": "ROS LaserScan", "angle_min": angle_min,
        "angle_max": angle_min + (beams - 1) as f64 * angle_increment,
        "angle_increment": angle_increment,
        "time_increment": (first.time_increment > 0.0).then_some(f64::from(first.time_increment)),
        "scan_time": (first.scan_time > 0.0).then_some(f64::from(first.scan_time)),
        "range_min": f64::from(first.range_min), "range_max": f64::from(first.range_max),
        "pose": {"x": pose.x, "y": pose.y, "theta": pose.theta}})
}

/// `lidarspace import mcap|rosbag FILE`: the file's LaserScan topics into a new session, one
/// sensor per topic, through the public API (like `import carmen`). Sensors the room lacks are
/// registered from their first message's geometry; ones it has are used as they are.
pub async fn ros(
    container: RosContainer,
    options: RosImportOptions,
) -> anyhow::Result<ImportSummary> {
    let import = &options.import;
    ensure!(import.batch >= 1, "--batch must be at least 1");
    let file = RosFile::open(container, &import.file)?;
    let wanted: HashMap<&str, &str> = options
        .topics
        .iter()
        .map(|(t, s)| (t.as_str(), s.as_str()))
        .collect();
    // First pass: the topics, their sensors and counts.
    let mut topics: Vec<(String, ScanTopic)> = Vec::new();
    for scan in file.scans()? {
        let (topic, scan) = scan?;
        if !wanted.is_empty() && !wanted.contains_key(topic.as_str()) {
            continue;
        }
        match topics.iter_mut().find(|(t, _)| *t == topic) {
            Some((_, known)) => known.count += 1,
            None => {
                let sensor_id = wanted
                    .get(topic.as_str())
                    .map_or_else(|| sensor_id_of_frame(&scan.frame_id), |s| s.to_string());
                topics.push((
                    topic,
                    ScanTopic {
                        sensor_id,
                        first: scan,
                        count: 1,
                    },
                ));
            }
        }
    }
    for topic in wanted.keys() {
        ensure!(
            topics.iter().any(|(t, _)| t == topic),
            "{} has no sensor_msgs LaserScan on topic {topic}",
            import.file.display()
        );
    }
    ensure!(
        !topics.is_empty(),
        "{} has no sensor_msgs LaserScan messages",
        import.file.display()
    );
    let api = ApiClient::new(&import.server, &import.token)?;
    let pose_of = |sensor: &str| {
        options.poses.iter().find(|(s, _)| s == sensor).map_or(
            Pose {
                x: 0.0,
                y: 0.0,
                theta: 0.0,
            },
            |(_, p)| *p,
        )
    };
    let room_id = match &import.room {
        Some(room) => room.clone(),
        None => {
            // Big enough for the sensors and what they see: the server checks poses against it.
            let reach = topics
                .iter()
                .map(|(_, t)| {
                    let p = pose_of(&t.sensor_id);
                    p.x.abs().max(p.y.abs()) + f64::from(t.first.range_max).clamp(1.0, 100.0)
                })
                .fold(1.0, f64::max);
            let name = import
                .file
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_else(|| "ros".into());
            let room = api
                .call(reqwest::Method::POST, "/api/v1/rooms",
                    Some(json!({"name": name, "width_m": reach.min(10_000.0), "depth_m": reach.min(10_000.0)})))
                .await?;
            room["id"].as_str().context("room id")?.to_string()
        }
    };
    let registered = api
        .call(
            reqwest::Method::GET,
            &format!("/api/v1/rooms/{room_id}/sensors"),
            None,
        )
        .await?;
    for (topic, t) in &topics {
        let known = registered["sensors"]
            .as_array()
            .is_some_and(|s| s.iter().any(|s| s["sensor_id"] == t.sensor_id.as_str()));
        if !known {
            api.call(
                reqwest::Method::PUT,
                &format!("/api/v1/rooms/{room_id}/sensors/{}", t.sensor_id),
                Some(sensor_body(&t.first, pose_of(&t.sensor_id))),
            )
            .await
            .with_context(|| format!("registering sensor `{}` for topic {topic}", t.sensor_id))?;
        }
    }
    // The sensors before the session: a session knows the sensors registered when it opened.
    let session_id = open_session(&api, &room_id).await?;
    let sensor_of: HashMap<String, String> = topics
        .iter()
        .map(|(topic, t)| (topic.clone(), t.sensor_id.clone()))
        .collect();
    let total: u64 = topics.iter().map(|(_, t)| t.count).sum();
    // Second pass: the scans, streamed from the file to the uploader.
    let records = file.scans()?.filter_map(|scan| match scan {
        Ok((topic, scan)) => sensor_of
            .get(&topic)
            .map(|sensor| Ok(ros_record(sensor, scan))),
        Err(e) => Some(Err(e)),
    });
    let replayed = replay::upload_scans(
        &ReplayOptions {
            file: import.file.clone(),
            server: import.server.clone(),
            token: import.token.clone(),
            target: Target::Session(session_id.clone()),
            speed: Speed::Max,
            format: Format::Auto,
            batch: import.batch,
            encoding: Encoding::Binary,
            max_retries: 8,
            quiet: import.quiet,
        },
        Some(total),
        records,
    )
    .await?;
    finish_import(&api, room_id, session_id, replayed.scans).await
}
