//! `lidarspace import carmen|mcap|rosbag FILE`: a recording into a new session, through the public REST API.
//!
//! CARMEN logs carry the robot's pose with each scan. ROS files (ROS 2 MCAP with
//! `sensor_msgs/msg/LaserScan` in CDR, ROS 1 bags with `sensor_msgs/LaserScan`) give one
//! sensor per LaserScan topic, registered from its first message's geometry; the messages
//! are decoded by [`lidarspace_core::ros`], the containers read with the `mcap` and
//! `rosbag` crates, and the file is read twice (topics first, then the scans) so it is
//! never held decoded in memory.
//!
//! Moving sensors: with `--pose-topic` (`nav_msgs/Odometry`) and/or `--tf` (`tf2_msgs/TFMessage`
//! on `/tf` and `/tf_static`) the first pass also collects the transforms into a
//! [`ros::FrameTree`] (bounded by [`MAX_POSES`]); each scan whose frame is in it gets the pose of
//! its frame in the root frame (the room) at its stamp, interpolated. A scan outside the poses'
//! time span is left out (never extrapolated) and counted.
//!
//! A thin wrapper of [`crate::replay`]: it makes the room (unless given) and the
//! laser, opens a session, replays the log into it at full speed, closes it and
//! reports the line map. `lidarspace replay FILE --format carmen --room R` does
//! the upload alone, into a room's open session.

use std::collections::HashMap;

use anyhow::{Context, ensure};
use lidarspace_core::ros::{self, ChainPose, FrameTree, LaserScanMsg, TransformMsg};
use lidarspace_model::Pose;
use serde_json::json;

use crate::client::ApiClient;
use crate::replay::{self, Encoding, Format, ReplayOptions, Speed, Target};
use crate::wire::ScanRecord;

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
    /// Scans left out because their moving frame had no pose at their stamp.
    pub without_pose: u64,
    pub accepted: i64,
    pub late: i64,
    pub segments: usize,
}

/// The sensor id CARMEN scans are registered under (the front laser).
pub const SENSOR_ID: &str = replay::CARMEN_SENSOR_ID;

pub async fn carmen(options: ImportOptions) -> anyhow::Result<ImportSummary> {
    ensure!(options.batch >= 1, "--batch must be at least 1");
    let log = replay::read_carmen(&options.file)?;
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

/// The sensors whose scans' frames are in the transforms (all in one root frame, the room).
/// An error when a pose source was asked for and gave nothing, or moves none of the scans.
fn moving_sensors(
    sources: &PoseSources,
    frames: &FrameTree,
    messages: u64,
    topics: &[(String, ScanTopic)],
) -> anyhow::Result<std::collections::HashSet<String>> {
    let mut moving = std::collections::HashSet::new();
    if !sources.any() {
        return Ok(moving);
    }
    ensure!(
        messages > 0,
        "no pose messages ({}{}{})",
        sources
            .odometry_topic
            .as_deref()
            .map(|t| format!("nav_msgs/Odometry on {t}"))
            .unwrap_or_default(),
        if sources.odometry_topic.is_some() && sources.tf {
            ", "
        } else {
            ""
        },
        if sources.tf {
            "tf2_msgs/TFMessage on /tf or /tf_static"
        } else {
            ""
        }
    );
    let mut root: Option<(&str, &str)> = None;
    for (_, t) in topics {
        let frame = t.first.frame_id.as_str();
        if !frames.contains(frame) {
            continue;
        }
        let frame_root = frames.root_of(frame)?;
        if let Some((other_frame, other_root)) = root {
            ensure!(
                other_root == frame_root,
                "the scan frames `{other_frame}` and `{frame}` are in different trees (roots `{other_root}` and `{frame_root}`); import their topics separately with --topic"
            );
        }
        root = Some((frame, frame_root));
        moving.insert(t.sensor_id.clone());
    }
    ensure!(
        !moving.is_empty(),
        "the transforms move none of the scan frames ({})",
        topics
            .iter()
            .map(|(_, t)| t.first.frame_id.as_str())
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(moving)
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
        without_pose: 0,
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
    /// Where moving sensors' poses come from.
    pub pose_sources: PoseSources,
}

/// The messages that give moving sensors' poses.
#[derive(Clone, Debug, Default)]
pub struct PoseSources {
    /// A `nav_msgs/Odometry` topic: the pose of its `child_frame_id` in its `header.frame_id`.
    pub odometry_topic: Option<String>,
    /// `tf2_msgs/TFMessage` on `/tf` (moving) and `/tf_static` (fixed).
    pub tf: bool,
}

impl PoseSources {
    fn any(&self) -> bool {
        self.odometry_topic.is_some() || self.tf
    }
}

/// Most moving poses an import holds (32 bytes each: 128 MiB), an hour of 100 Hz `/tf` for
/// ten frames.
pub const MAX_POSES: usize = 4_000_000;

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

/// One message the import reads.
enum RosMessage {
    /// A LaserScan and its topic.
    Scan(String, LaserScanMsg),
    /// Transforms of a pose source; `fixed` when from `/tf_static`.
    Transforms {
        transforms: Vec<TransformMsg>,
        fixed: bool,
    },
}

type ReadMessage = anyhow::Result<RosMessage>;

/// What a channel or connection carries, by its type and topic.
#[derive(Clone, Copy)]
enum Carries {
    Scans,
    Odometry,
    Tf { fixed: bool },
}

fn carries(type_name: &str, topic: &str, poses: &PoseSources) -> Option<Carries> {
    let odometry = poses.odometry_topic.as_deref() == Some(topic);
    let tf = poses.tf && matches!(topic, "/tf" | "/tf_static");
    match type_name {
        "sensor_msgs/msg/LaserScan" | "sensor_msgs/LaserScan" => Some(Carries::Scans),
        "nav_msgs/msg/Odometry" | "nav_msgs/Odometry" if odometry => Some(Carries::Odometry),
        "tf2_msgs/msg/TFMessage" | "tf2_msgs/TFMessage" if tf => Some(Carries::Tf {
            fixed: topic == "/tf_static",
        }),
        _ => None,
    }
}

/// Decodes one message of a channel (`cdr`: ROS 2, else ROS 1).
fn decode(
    what: Carries,
    topic: &str,
    data: &[u8],
    cdr: bool,
) -> Result<RosMessage, ros::RosDecodeError> {
    Ok(match what {
        Carries::Scans => RosMessage::Scan(
            topic.to_string(),
            if cdr {
                ros::decode_cdr(data)?
            } else {
                ros::decode_ros1(data)?
            },
        ),
        Carries::Odometry => RosMessage::Transforms {
            transforms: vec![if cdr {
                ros::decode_odometry_cdr(data)?
            } else {
                ros::decode_odometry_ros1(data)?
            }],
            fixed: false,
        },
        Carries::Tf { fixed } => RosMessage::Transforms {
            transforms: if cdr {
                ros::decode_tf_cdr(data)?
            } else {
                ros::decode_tf_ros1(data)?
            },
            fixed,
        },
    })
}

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

    /// Every LaserScan message with its topic, and the messages of the pose sources, in file
    /// order, decoded one chunk at a time. Messages of other types are skipped; one that does
    /// not decode is an error that names its topic and position.
    fn messages<'a>(
        &'a self,
        poses: &'a PoseSources,
    ) -> anyhow::Result<Box<dyn Iterator<Item = ReadMessage> + 'a>> {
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
                    if channel.message_encoding != "cdr" {
                        return None;
                    }
                    let what = carries(&channel.schema.as_ref()?.name, &channel.topic, poses)?;
                    Some(
                        decode(what, &channel.topic, &message.data, true).with_context(|| {
                            format!(
                                "message {index} on {} (sequence {})",
                                channel.topic, message.sequence
                            )
                        }),
                    )
                })))
            }
            RosFile::Rosbag(bag) => {
                // Connections are declared inside the chunks, before their first message.
                let mut topics: HashMap<u32, Option<(String, Carries)>> = HashMap::new();
                Ok(Box::new(bag.chunk_records().flat_map(
                    move |record| -> Vec<ReadMessage> {
                        let chunk = match record {
                            Ok(rosbag::ChunkRecord::Chunk(chunk)) => chunk,
                            Ok(_) => return Vec::new(),
                            Err(e) => return vec![Err(anyhow::anyhow!("bag chunk: {e}"))],
                        };
                        let mut out = Vec::new();
                        for message in chunk.messages() {
                            match message {
                                Ok(rosbag::MessageRecord::Connection(c)) => {
                                    let what = carries(c.tp, c.topic, poses)
                                        .map(|what| (c.topic.to_string(), what));
                                    topics.insert(c.id, what);
                                }
                                Ok(rosbag::MessageRecord::MessageData(m)) => {
                                    if let Some(Some((topic, what))) = topics.get(&m.conn_id) {
                                        out.push(decode(*what, topic, m.data, false).with_context(
                                            || {
                                                format!(
                                                    "message on {topic} logged at {} ns",
                                                    m.time
                                                )
                                            },
                                        ));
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
    // First pass: the topics, their sensors and counts, and the moving frames' poses.
    let mut topics: Vec<(String, ScanTopic)> = Vec::new();
    let mut frames = FrameTree::new(MAX_POSES);
    let mut pose_messages = 0u64;
    for message in file.messages(&options.pose_sources)? {
        let (topic, scan) = match message? {
            RosMessage::Scan(topic, scan) => (topic, scan),
            RosMessage::Transforms { transforms, fixed } => {
                pose_messages += 1;
                for t in &transforms {
                    frames.add(t, fixed).with_context(|| {
                        format!(
                            "the transform of `{}` in `{}`",
                            t.child_frame_id, t.frame_id
                        )
                    })?;
                }
                continue;
            }
        };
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
    frames.finish();
    let moving = moving_sensors(&options.pose_sources, &frames, pose_messages, &topics)
        .with_context(|| format!("the poses in {}", import.file.display()))?;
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
                    let moves = if moving.contains(&t.sensor_id) {
                        frames.reach()
                    } else {
                        0.0
                    };
                    p.x.abs().max(p.y.abs())
                        + moves
                        + f64::from(t.first.range_max).clamp(1.0, 100.0)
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
    // Second pass: the scans, streamed from the file to the uploader, with their poses.
    let no_poses = PoseSources::default();
    let without_pose = std::cell::Cell::new(0u64);
    let records = file
        .messages(&no_poses)?
        .filter_map(|message| match message {
            Ok(RosMessage::Scan(topic, scan)) => {
                let sensor = sensor_of.get(&topic)?;
                let pose = if moving.contains(sensor) {
                    match frames.pose_in_root(&scan.frame_id, scan.stamp()) {
                        Ok(ChainPose::Pose { pose, .. }) => Some(Pose {
                            x: pose.x,
                            y: pose.y,
                            theta: pose.yaw,
                        }),
                        Ok(ChainPose::OutsideTime) => {
                            without_pose.set(without_pose.get() + 1);
                            return None;
                        }
                        // Its frame is not in the tree: the registered pose holds.
                        Ok(ChainPose::NotInTree) => None,
                        Err(e) => return Some(Err(e.into())),
                    }
                } else {
                    None
                };
                let mut record = ros_record(sensor, scan);
                record.pose = pose;
                Some(Ok(record))
            }
            Ok(RosMessage::Transforms { .. }) => None,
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
    let mut summary = finish_import(&api, room_id, session_id, replayed.scans).await?;
    summary.without_pose = without_pose.get();
    Ok(summary)
}
