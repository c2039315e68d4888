//! ROS messages as ROS stores them: ROS 1 serialisation (bags) and ROS 2 CDR (MCAP), for
//! `sensor_msgs/LaserScan` (read and written) and the poses of moving sensors (read):
//! `nav_msgs/Odometry` and `tf2_msgs/TFMessage`, and the planar pose track made of them
//! ([`PoseTrack`]: interpolation at a scan's stamp, composition along a frame chain).
//!
//! Owns the byte layout of these messages, nothing of the containers around them (bags and
//! MCAP files are read and written with their crates in the app). A LaserScan holds a header
//! (stamp, frame id), seven `float32` geometry values and two `float32` arrays; an Odometry a
//! header, the child frame id and a pose (`float64` position and quaternion, then covariances
//! and a twist, not read); a TFMessage an array of transforms (header, child frame id, `float64`
//! translation and quaternion).
//! - ROS 1: little-endian, packed; the header starts with a `uint32` sequence number, the
//!   stamp is two `uint32`, a string is a `uint32` length and its bytes.
//! - ROS 2 (CDR, XCDR1): a 4-byte encapsulation header (`00 01` little-endian, `00 00`
//!   big-endian), then every value aligned to its size counted from after that header; the
//!   stamp is `int32` seconds and `uint32` nanoseconds, a string's length counts its NUL.
//!
//! Decoding never trusts a length: an array or string longer than the bytes left is an
//! error, so memory stays bounded by the input.

/// One laser scan message.
#[derive(Clone, Debug, PartialEq)]
pub struct LaserScanMsg {
    /// Seconds part of the header stamp.
    pub stamp_sec: i64,
    /// Nanoseconds part of the header stamp, below 10⁹.
    pub stamp_nanosec: u32,
    pub frame_id: String,
    /// Angle of beam 0, radians.
    pub angle_min: f32,
    /// Angle of the last beam, radians.
    pub angle_max: f32,
    /// Angle between beams, radians.
    pub angle_increment: f32,
    /// Time between beams, seconds.
    pub time_increment: f32,
    /// Time between scans, seconds.
    pub scan_time: f32,
    /// Shortest valid range, metres.
    pub range_min: f32,
    /// Longest valid range, metres.
    pub range_max: f32,
    /// Metres per beam; NaN or ±inf = no valid return (REP 117).
    pub ranges: Vec<f32>,
    /// Empty when the sensor gave none.
    pub intensities: Vec<f32>,
}

impl LaserScanMsg {
    /// The header stamp as seconds since the Unix epoch.
    pub fn stamp(&self) -> f64 {
        stamp_seconds(self.stamp_sec, self.stamp_nanosec)
    }
}

/// Seconds and nanoseconds as one `f64` of seconds: the one conversion every ROS reader here uses,
/// so the same message always gives the same stamp.
pub fn stamp_seconds(sec: i64, nanosec: u32) -> f64 {
    sec as f64 + f64::from(nanosec) * 1e-9
}

/// Seconds since the Unix epoch as a ROS stamp, rounded to the nanosecond.
pub fn stamp_parts(stamp: f64) -> (i64, u32) {
    let sec = stamp.floor();
    let nanosec = ((stamp - sec) * 1e9).round();
    if nanosec >= 1e9 {
        (sec as i64 + 1, 0)
    } else {
        (sec as i64, nanosec.max(0.0) as u32)
    }
}

/// Why bytes are not a LaserScan.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RosDecodeError {
    #[error("the message ends at byte {at} inside `{field}`")]
    Truncated { field: &'static str, at: usize },
    #[error("`{field}` is not UTF-8")]
    NotUtf8 { field: &'static str },
    #[error(
        "unknown CDR encapsulation {0:#06x} (expected 0x0000 big-endian or 0x0001 little-endian)"
    )]
    Encapsulation(u16),
    #[error("the stamp's nanoseconds {0} are not below 10^9")]
    Nanoseconds(u32),
}

/// A cursor over message bytes; `origin` is where CDR alignment counts from.
struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
    origin: usize,
    little_endian: bool,
    aligned: bool,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize, field: &'static str) -> Result<&'a [u8], RosDecodeError> {
        if self.aligned {
            let offset = (self.at - self.origin) % n.clamp(1, 8);
            if offset != 0 && n <= 8 {
                self.at += n - offset;
            }
        }
        let end = self.at.checked_add(n).filter(|&e| e <= self.bytes.len());
        let Some(end) = end else {
            return Err(RosDecodeError::Truncated {
                field,
                at: self.bytes.len(),
            });
        };
        let out = &self.bytes[self.at..end];
        self.at = end;
        Ok(out)
    }

    fn u32(&mut self, field: &'static str) -> Result<u32, RosDecodeError> {
        let b: [u8; 4] = self
            .take(4, field)?
            .try_into()
            .map_err(|_| RosDecodeError::Truncated { field, at: self.at })?;
        Ok(if self.little_endian {
            u32::from_le_bytes(b)
        } else {
            u32::from_be_bytes(b)
        })
    }

    fn f32(&mut self, field: &'static str) -> Result<f32, RosDecodeError> {
        self.u32(field).map(f32::from_bits)
    }

    fn f64(&mut self, field: &'static str) -> Result<f64, RosDecodeError> {
        let b: [u8; 8] = self
            .take(8, field)?
            .try_into()
            .map_err(|_| RosDecodeError::Truncated { field, at: self.at })?;
        Ok(f64::from_bits(if self.little_endian {
            u64::from_le_bytes(b)
        } else {
            u64::from_be_bytes(b)
        }))
    }

    /// A header: stamp and frame id (ROS 1 with its sequence number first).
    fn header(&mut self, ros1: bool) -> Result<(i64, u32, String), RosDecodeError> {
        if ros1 {
            let _seq = self.u32("header.seq")?;
            let sec = self.u32("header.stamp.secs")?;
            let nanosec = self.u32("header.stamp.nsecs")?;
            let frame_id = self.string("header.frame_id", false)?;
            Ok((i64::from(sec), nanosec, frame_id))
        } else {
            let sec = self.u32("header.stamp.sec")? as i32;
            let nanosec = self.u32("header.stamp.nanosec")?;
            let frame_id = self.string("header.frame_id", true)?;
            Ok((i64::from(sec), nanosec, frame_id))
        }
    }

    /// A header, a child frame id and a translation and rotation (`float64`): a
    /// `TransformStamped`, and how an Odometry begins.
    fn transform(&mut self, ros1: bool) -> Result<TransformMsg, RosDecodeError> {
        let (stamp_sec, stamp_nanosec, frame_id) = self.header(ros1)?;
        if stamp_nanosec >= 1_000_000_000 {
            return Err(RosDecodeError::Nanoseconds(stamp_nanosec));
        }
        let child_frame_id = self.string("child_frame_id", !ros1)?;
        let mut translation = [0.0; 3];
        for v in &mut translation {
            *v = self.f64("translation")?;
        }
        let mut rotation = [0.0; 4];
        for v in &mut rotation {
            *v = self.f64("rotation")?;
        }
        Ok(TransformMsg {
            stamp_sec,
            stamp_nanosec,
            frame_id,
            child_frame_id,
            translation,
            rotation,
        })
    }

    /// A string of `len` bytes (CDR: the length counts a trailing NUL, dropped here).
    fn string(
        &mut self,
        field: &'static str,
        nul_terminated: bool,
    ) -> Result<String, RosDecodeError> {
        let len = self.u32(field)? as usize;
        // Bytes, so no alignment inside.
        let aligned = std::mem::replace(&mut self.aligned, false);
        let end = self.at.checked_add(len).filter(|&e| e <= self.bytes.len());
        self.aligned = aligned;
        let Some(end) = end else {
            return Err(RosDecodeError::Truncated {
                field,
                at: self.bytes.len(),
            });
        };
        let mut text = &self.bytes[self.at..end];
        self.at = end;
        if nul_terminated && let Some((0, rest)) = text.split_last() {
            text = rest;
        }
        String::from_utf8(text.to_vec()).map_err(|_| RosDecodeError::NotUtf8 { field })
    }

    fn f32_array(&mut self, field: &'static str) -> Result<Vec<f32>, RosDecodeError> {
        let count = self.u32(field)? as usize;
        // Never reserve more than the bytes left could hold.
        if count > (self.bytes.len() - self.at.min(self.bytes.len())) / 4 {
            return Err(RosDecodeError::Truncated {
                field,
                at: self.bytes.len(),
            });
        }
        (0..count).map(|_| self.f32(field)).collect()
    }

    fn geometry_and_arrays(
        &mut self,
        stamp_sec: i64,
        stamp_nanosec: u32,
        frame_id: String,
    ) -> Result<LaserScanMsg, RosDecodeError> {
        if stamp_nanosec >= 1_000_000_000 {
            return Err(RosDecodeError::Nanoseconds(stamp_nanosec));
        }
        Ok(LaserScanMsg {
            stamp_sec,
            stamp_nanosec,
            frame_id,
            angle_min: self.f32("angle_min")?,
            angle_max: self.f32("angle_max")?,
            angle_increment: self.f32("angle_increment")?,
            time_increment: self.f32("time_increment")?,
            scan_time: self.f32("scan_time")?,
            range_min: self.f32("range_min")?,
            range_max: self.f32("range_max")?,
            ranges: self.f32_array("ranges")?,
            intensities: self.f32_array("intensities")?,
        })
    }
}

/// A ROS 1 `sensor_msgs/LaserScan` (as stored in a `.bag`).
pub fn decode_ros1(bytes: &[u8]) -> Result<LaserScanMsg, RosDecodeError> {
    let mut r = Reader {
        bytes,
        at: 0,
        origin: 0,
        little_endian: true,
        aligned: false,
    };
    let (sec, nanosec, frame_id) = r.header(true)?;
    r.geometry_and_arrays(sec, nanosec, frame_id)
}

/// A ROS 2 `sensor_msgs/msg/LaserScan` in CDR (as stored in MCAP with encoding `cdr`).
pub fn decode_cdr(bytes: &[u8]) -> Result<LaserScanMsg, RosDecodeError> {
    let mut r = cdr_reader(bytes)?;
    let (sec, nanosec, frame_id) = r.header(false)?;
    r.geometry_and_arrays(sec, nanosec, frame_id)
}

/// A reader after the CDR encapsulation header.
fn cdr_reader(bytes: &[u8]) -> Result<Reader<'_>, RosDecodeError> {
    let header = bytes.get(..4).ok_or(RosDecodeError::Truncated {
        field: "encapsulation",
        at: bytes.len(),
    })?;
    let kind = u16::from_be_bytes([header[0], header[1]]);
    let little_endian = match kind {
        0x0000 => false,
        0x0001 => true,
        other => return Err(RosDecodeError::Encapsulation(other)),
    };
    Ok(Reader {
        bytes,
        at: 4,
        origin: 4,
        little_endian,
        aligned: true,
    })
}

fn ros1_reader(bytes: &[u8]) -> Reader<'_> {
    Reader {
        bytes,
        at: 0,
        origin: 0,
        little_endian: true,
        aligned: false,
    }
}

/// The pose of `child_frame_id` in `frame_id` at the stamp: one transform of a TFMessage, or
/// an Odometry's pose (its twist and covariances are not read).
#[derive(Clone, Debug, PartialEq)]
pub struct TransformMsg {
    pub stamp_sec: i64,
    /// Below 10⁹.
    pub stamp_nanosec: u32,
    /// The parent frame (an Odometry's `header.frame_id`, e.g. `odom`).
    pub frame_id: String,
    /// The frame whose pose this is (e.g. `base_link`).
    pub child_frame_id: String,
    /// x, y, z, metres.
    pub translation: [f64; 3],
    /// Quaternion x, y, z, w.
    pub rotation: [f64; 4],
}

impl TransformMsg {
    /// The header stamp as seconds since the Unix epoch.
    pub fn stamp(&self) -> f64 {
        stamp_seconds(self.stamp_sec, self.stamp_nanosec)
    }

    /// The planar part: x, y and the rotation about z (yaw, radians, in (-π, π]); roll, pitch
    /// and z are dropped. None when a value is not finite or the quaternion is zero.
    pub fn planar(&self) -> Option<PlanarPose> {
        let [qx, qy, qz, qw] = self.rotation;
        let norm = qx * qx + qy * qy + qz * qz + qw * qw;
        let values = [self.translation[0], self.translation[1], norm];
        if !values.iter().all(|v| v.is_finite()) || norm <= 0.0 {
            return None;
        }
        let yaw = (2.0 * (qw * qz + qx * qy)).atan2(norm - 2.0 * (qy * qy + qz * qz));
        Some(PlanarPose {
            x: self.translation[0],
            y: self.translation[1],
            yaw,
        })
    }
}

/// Bytes of an Odometry after its pose: pose covariance, twist and twist covariance (`float64`).
const ODOMETRY_TAIL_F64: usize = 36 + 6 + 36;

/// A ROS 1 `nav_msgs/Odometry`.
pub fn decode_odometry_ros1(bytes: &[u8]) -> Result<TransformMsg, RosDecodeError> {
    let mut r = ros1_reader(bytes);
    let pose = r.transform(true)?;
    r.take(8 * ODOMETRY_TAIL_F64, "pose.covariance")?;
    Ok(pose)
}

/// A ROS 2 `nav_msgs/msg/Odometry` in CDR.
pub fn decode_odometry_cdr(bytes: &[u8]) -> Result<TransformMsg, RosDecodeError> {
    let mut r = cdr_reader(bytes)?;
    let pose = r.transform(false)?;
    // Still aligned to 8 after the rotation, and packed from there.
    r.take(8 * ODOMETRY_TAIL_F64, "pose.covariance")?;
    Ok(pose)
}

/// Fewest bytes a transform takes in a TFMessage (an empty frame id and child frame id): so a
/// count the bytes cannot hold is refused before anything is reserved.
const TRANSFORM_MIN_BYTES: usize = 4 + 4 + 4 + 4 + 7 * 8;

fn transforms(r: &mut Reader<'_>, ros1: bool) -> Result<Vec<TransformMsg>, RosDecodeError> {
    let count = r.u32("transforms")? as usize;
    if count > (r.bytes.len() - r.at.min(r.bytes.len())) / TRANSFORM_MIN_BYTES {
        return Err(RosDecodeError::Truncated {
            field: "transforms",
            at: r.bytes.len(),
        });
    }
    (0..count).map(|_| r.transform(ros1)).collect()
}

/// A ROS 1 `tf2_msgs/TFMessage` (`/tf`, `/tf_static`).
pub fn decode_tf_ros1(bytes: &[u8]) -> Result<Vec<TransformMsg>, RosDecodeError> {
    transforms(&mut ros1_reader(bytes), true)
}

/// A ROS 2 `tf2_msgs/msg/TFMessage` in CDR.
pub fn decode_tf_cdr(bytes: &[u8]) -> Result<Vec<TransformMsg>, RosDecodeError> {
    transforms(&mut cdr_reader(bytes)?, false)
}

/// A pose in the plane: metres and radians.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlanarPose {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

impl PlanarPose {
    /// `self ∘ child`: the pose of a frame given in `self`'s frame, in `self`'s parent frame.
    pub fn compose(&self, child: &PlanarPose) -> PlanarPose {
        let (sin, cos) = self.yaw.sin_cos();
        PlanarPose {
            x: self.x + cos * child.x - sin * child.y,
            y: self.y + sin * child.x + cos * child.y,
            yaw: wrap_angle(self.yaw + child.yaw),
        }
    }
}

/// An angle in (-π, π].
pub fn wrap_angle(angle: f64) -> f64 {
    let wrapped = angle.rem_euclid(std::f64::consts::TAU);
    if wrapped > std::f64::consts::PI {
        wrapped - std::f64::consts::TAU
    } else {
        wrapped
    }
}

/// Why a pose track refused a sample.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PoseTrackError {
    #[error("more than {0} poses for one frame")]
    Full(usize),
    #[error("a pose at stamp {0} is not finite")]
    NotFinite(f64),
}

/// One frame's poses in its parent frame over time, for interpolation at scan stamps.
/// Bounded: at most `capacity` samples.
#[derive(Clone, Debug)]
pub struct PoseTrack {
    samples: Vec<(f64, PlanarPose)>,
    capacity: usize,
    sorted: bool,
}

impl PoseTrack {
    pub fn new(capacity: usize) -> PoseTrack {
        PoseTrack {
            samples: Vec::new(),
            capacity,
            sorted: true,
        }
    }

    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// Adds the pose at `stamp` (seconds); samples may come in any order.
    pub fn push(&mut self, stamp: f64, pose: PlanarPose) -> Result<(), PoseTrackError> {
        if ![stamp, pose.x, pose.y, pose.yaw]
            .iter()
            .all(|v| v.is_finite())
        {
            return Err(PoseTrackError::NotFinite(stamp));
        }
        if self.samples.len() >= self.capacity {
            return Err(PoseTrackError::Full(self.capacity));
        }
        if self.samples.last().is_some_and(|(t, _)| *t > stamp) {
            self.sorted = false;
        }
        self.samples.push((stamp, pose));
        Ok(())
    }

    /// Sorts by stamp; of samples with the same stamp the last pushed is kept.
    pub fn finish(&mut self) {
        if !self.sorted {
            // Stable, so equal stamps keep their order and the dedup below keeps the last.
            self.samples.sort_by(|a, b| a.0.total_cmp(&b.0));
            self.sorted = true;
        }
        let mut kept: Vec<(f64, PlanarPose)> = Vec::with_capacity(self.samples.len());
        for sample in self.samples.drain(..) {
            match kept.last_mut() {
                Some(last) if last.0 == sample.0 => *last = sample,
                _ => kept.push(sample),
            }
        }
        self.samples = kept;
    }

    /// The pose at `stamp`: linear in x and y and along the shorter way round in yaw between
    /// the samples around it. None before the first sample or after the last (never
    /// extrapolated). Call [`PoseTrack::finish`] after the last push.
    pub fn at(&self, stamp: f64) -> Option<PlanarPose> {
        let after = self.samples.partition_point(|(t, _)| *t < stamp);
        let (t1, p1) = *self.samples.get(after)?;
        if t1 == stamp {
            return Some(p1);
        }
        let (t0, p0) = *self.samples.get(after.checked_sub(1)?)?;
        let f = (stamp - t0) / (t1 - t0);
        Some(PlanarPose {
            x: p0.x + f * (p1.x - p0.x),
            y: p0.y + f * (p1.y - p0.y),
            yaw: wrap_angle(p0.yaw + f * wrap_angle(p1.yaw - p0.yaw)),
        })
    }
}

/// A scan as little-endian CDR; the inverse of [`decode_cdr`]. Seconds beyond `int32` saturate.
pub fn encode_cdr(msg: &LaserScanMsg) -> Vec<u8> {
    let mut out = Vec::with_capacity(
        64 + msg.frame_id.len() + 4 * (msg.ranges.len() + msg.intensities.len()),
    );
    out.extend_from_slice(&[0x00, 0x01, 0x00, 0x00]);
    let sec = msg
        .stamp_sec
        .clamp(i64::from(i32::MIN), i64::from(i32::MAX)) as i32;
    out.extend_from_slice(&sec.to_le_bytes());
    out.extend_from_slice(&msg.stamp_nanosec.to_le_bytes());
    out.extend_from_slice(&(msg.frame_id.len() as u32 + 1).to_le_bytes());
    out.extend_from_slice(msg.frame_id.as_bytes());
    out.push(0);
    // Pad to 4 from the end of the encapsulation header.
    while (out.len() - 4) % 4 != 0 {
        out.push(0);
    }
    for v in [
        msg.angle_min,
        msg.angle_max,
        msg.angle_increment,
        msg.time_increment,
        msg.scan_time,
        msg.range_min,
        msg.range_max,
    ] {
        out.extend_from_slice(&v.to_le_bytes());
    }
    for values in [&msg.ranges, &msg.intensities] {
        out.extend_from_slice(&(values.len() as u32).to_le_bytes());
        for v in values.iter() {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

/// Most links a chain from a frame up to its root may have (a cycle would be endless).
pub const MAX_CHAIN_LINKS: usize = 32;

/// Why transforms do not make a tree.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FrameTreeError {
    #[error("frame `{child}` has two parents, `{first}` and `{second}`")]
    TwoParents {
        child: String,
        first: String,
        second: String,
    },
    #[error("frame `{0}` is both static (/tf_static) and moving")]
    StaticAndMoving(String),
    #[error(
        "the pose of `{child}` in `{parent}` at stamp {stamp} is not finite or its quaternion is zero"
    )]
    BadPose {
        child: String,
        parent: String,
        stamp: f64,
    },
    #[error("more than {0} poses in all (the limit keeps an import's memory bounded)")]
    Full(usize),
    #[error("the frames above `{0}` form a cycle or a chain of more than {MAX_CHAIN_LINKS} links")]
    Cycle(String),
}

/// A frame's pose in its parent frame.
#[derive(Clone, Debug)]
enum Link {
    /// From `/tf_static`: the same at every stamp.
    Fixed(PlanarPose),
    /// From `/tf` or odometry: interpolated at each stamp.
    Moving(PoseTrack),
}

/// Where a frame is at a stamp, by [`FrameTree::pose_in_root`].
#[derive(Clone, Debug, PartialEq)]
pub enum ChainPose<'a> {
    /// The frame has no parent in the tree.
    NotInTree,
    /// A moving link on the way up has no pose at the stamp (before its first or after its last).
    OutsideTime,
    /// The pose of the frame in the root of its chain.
    Pose { root: &'a str, pose: PlanarPose },
}

/// Frames linked to their parents by transforms (tf2's tree, or odometry's one link), for the
/// pose of a scan's frame in the root frame at the scan's stamp. Frame names are compared
/// without leading slashes (ROS 1 `tf` wrote `/odom`, tf2 writes `odom`). Bounded: at most
/// `max_samples` moving poses in all.
#[derive(Clone, Debug)]
pub struct FrameTree {
    /// Child frame → (parent frame, link).
    links: std::collections::HashMap<String, (String, Link)>,
    samples: usize,
    max_samples: usize,
}

fn frame_name(frame: &str) -> &str {
    frame.trim_start_matches('/')
}

impl FrameTree {
    pub fn new(max_samples: usize) -> FrameTree {
        FrameTree {
            links: std::collections::HashMap::new(),
            samples: 0,
            max_samples,
        }
    }

    /// Moving poses held.
    pub fn samples(&self) -> usize {
        self.samples
    }

    /// Adds a transform: `fixed` for `/tf_static` (the newest one holds), else one pose of a
    /// moving link.
    pub fn add(&mut self, t: &TransformMsg, fixed: bool) -> Result<(), FrameTreeError> {
        let child = frame_name(&t.child_frame_id);
        let parent = frame_name(&t.frame_id);
        let pose = t.planar().ok_or_else(|| FrameTreeError::BadPose {
            child: child.to_string(),
            parent: parent.to_string(),
            stamp: t.stamp(),
        })?;
        if let Some((known, _)) = self.links.get(child)
            && known != parent
        {
            return Err(FrameTreeError::TwoParents {
                child: child.to_string(),
                first: known.clone(),
                second: parent.to_string(),
            });
        }
        let entry = self.links.entry(child.to_string()).or_insert_with(|| {
            let link = if fixed {
                Link::Fixed(pose)
            } else {
                Link::Moving(PoseTrack::new(usize::MAX))
            };
            (parent.to_string(), link)
        });
        match (&mut entry.1, fixed) {
            (Link::Fixed(held), true) => *held = pose,
            (Link::Moving(track), false) => {
                if self.samples >= self.max_samples {
                    return Err(FrameTreeError::Full(self.max_samples));
                }
                track
                    .push(t.stamp(), pose)
                    .map_err(|_| FrameTreeError::BadPose {
                        child: child.to_string(),
                        parent: parent.to_string(),
                        stamp: t.stamp(),
                    })?;
                self.samples += 1;
            }
            _ => return Err(FrameTreeError::StaticAndMoving(child.to_string())),
        }
        Ok(())
    }

    /// Sorts the moving poses; call after the last [`FrameTree::add`].
    pub fn finish(&mut self) {
        for (_, link) in self.links.values_mut() {
            if let Link::Moving(track) = link {
                track.finish();
            }
        }
    }

    /// Whether the frame has a parent here.
    pub fn contains(&self, frame: &str) -> bool {
        self.links.contains_key(frame_name(frame))
    }

    /// The root above a frame (the frame itself when it has no parent).
    pub fn root_of<'a>(&'a self, frame: &'a str) -> Result<&'a str, FrameTreeError> {
        let mut at = frame_name(frame);
        for _ in 0..=MAX_CHAIN_LINKS {
            match self.links.get(at) {
                Some((parent, _)) => at = parent,
                None => return Ok(at),
            }
        }
        Err(FrameTreeError::Cycle(frame.to_string()))
    }

    /// The pose of `frame` in the root above it at `stamp`: each link's pose at the stamp
    /// ([`PoseTrack::at`] for moving ones), composed from the root down.
    pub fn pose_in_root<'a>(
        &'a self,
        frame: &'a str,
        stamp: f64,
    ) -> Result<ChainPose<'a>, FrameTreeError> {
        let mut at = frame_name(frame);
        if !self.links.contains_key(at) {
            return Ok(ChainPose::NotInTree);
        }
        let mut pose = PlanarPose {
            x: 0.0,
            y: 0.0,
            yaw: 0.0,
        };
        for _ in 0..=MAX_CHAIN_LINKS {
            let Some((parent, link)) = self.links.get(at) else {
                return Ok(ChainPose::Pose { root: at, pose });
            };
            let parent_from_at = match link {
                Link::Fixed(p) => *p,
                Link::Moving(track) => match track.at(stamp) {
                    Some(p) => p,
                    None => return Ok(ChainPose::OutsideTime),
                },
            };
            pose = parent_from_at.compose(&pose);
            at = parent;
        }
        Err(FrameTreeError::Cycle(frame.to_string()))
    }

    /// An upper bound of how far from its root any frame gets, metres: the sum over the links
    /// of their longest translation (to size a room that holds the poses).
    pub fn reach(&self) -> f64 {
        self.links
            .values()
            .map(|(_, link)| match link {
                Link::Fixed(p) => p.x.hypot(p.y),
                Link::Moving(track) => track
                    .samples
                    .iter()
                    .map(|(_, p)| p.x.hypot(p.y))
                    .fold(0.0, f64::max),
            })
            .sum()
    }
}

/// The `ros2msg` schema text of `sensor_msgs/msg/LaserScan` with the types it uses, as MCAP
/// files carry it (each dependency after a line of `=` and `MSG: package/Type`).
pub const LASER_SCAN_ROS2MSG: &str = "\
std_msgs/Header header
float32 angle_min
float32 angle_max
float32 angle_increment
float32 time_increment
float32 scan_time
float32 range_min
float32 range_max
float32[] ranges
float32[] intensities
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
";

#[cfg(test)]
mod tests {
    use super::*;

    fn scan() -> LaserScanMsg {
        LaserScanMsg {
            stamp_sec: 1_700_000_000,
            stamp_nanosec: 25_000_000,
            frame_id: "laser".into(),
            angle_min: -2.356,
            angle_max: 2.356,
            angle_increment: 0.004_363,
            time_increment: 1.736e-5,
            scan_time: 0.025,
            range_min: 0.1,
            range_max: 30.0,
            ranges: vec![1.0, f32::NAN, 2.5, f32::INFINITY],
            intensities: vec![],
        }
    }

    fn same(a: &LaserScanMsg, b: &LaserScanMsg) -> bool {
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        a.stamp_sec == b.stamp_sec
            && a.stamp_nanosec == b.stamp_nanosec
            && a.frame_id == b.frame_id
            && a.angle_increment == b.angle_increment
            && a.range_max == b.range_max
            && bits(&a.ranges) == bits(&b.ranges)
            && bits(&a.intensities) == bits(&b.intensities)
    }

    #[test]
    fn cdr_round_trips_for_every_frame_id_length() {
        // Each length puts the geometry at another padding after the string.
        for name in ["", "a", "ab", "abc", "abcd", "laser_front"] {
            let mut msg = scan();
            msg.frame_id = name.into();
            let bytes = encode_cdr(&msg);
            let back = decode_cdr(&bytes).expect("decodes");
            assert!(same(&msg, &back), "{name}: {back:?}");
        }
    }

    #[test]
    fn ros1_layout_is_packed_little_endian() {
        let msg = scan();
        let mut bytes = Vec::new();
        bytes.extend_from_slice(&7u32.to_le_bytes());
        bytes.extend_from_slice(&1_700_000_000u32.to_le_bytes());
        bytes.extend_from_slice(&25_000_000u32.to_le_bytes());
        bytes.extend_from_slice(&5u32.to_le_bytes());
        bytes.extend_from_slice(b"laser");
        for v in [-2.356f32, 2.356, 0.004_363, 1.736e-5, 0.025, 0.1, 30.0] {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        bytes.extend_from_slice(&4u32.to_le_bytes());
        for v in &msg.ranges {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        bytes.extend_from_slice(&0u32.to_le_bytes());
        assert!(same(&decode_ros1(&bytes).expect("decodes"), &msg));
        // Every cut is an error, never a panic or a huge allocation.
        for cut in 0..bytes.len() {
            assert!(decode_ros1(&bytes[..cut]).is_err(), "cut at {cut}");
        }
    }

    #[test]
    fn lying_lengths_are_errors() {
        let mut bytes = encode_cdr(&scan());
        // The ranges count claims a billion floats.
        let at = bytes.len() - 4 - 4 * 4 - 4;
        bytes[at..at + 4].copy_from_slice(&1_000_000_000u32.to_le_bytes());
        assert!(matches!(
            decode_cdr(&bytes),
            Err(RosDecodeError::Truncated {
                field: "ranges",
                ..
            })
        ));
        assert_eq!(
            decode_cdr(&[0, 3, 0, 0]),
            Err(RosDecodeError::Encapsulation(3))
        );
    }

    /// Writes messages in either layout, aligning CDR values as a ROS 2 writer does.
    struct Writer {
        out: Vec<u8>,
        cdr: bool,
    }

    impl Writer {
        fn new(cdr: bool) -> Writer {
            Writer {
                out: if cdr { vec![0, 1, 0, 0] } else { Vec::new() },
                cdr,
            }
        }
        fn align(&mut self, n: usize) {
            while self.cdr && !(self.out.len() - 4).is_multiple_of(n) {
                self.out.push(0);
            }
        }
        fn u32(&mut self, v: u32) {
            self.align(4);
            self.out.extend_from_slice(&v.to_le_bytes());
        }
        fn f64(&mut self, v: f64) {
            self.align(8);
            self.out.extend_from_slice(&v.to_le_bytes());
        }
        fn string(&mut self, v: &str) {
            self.u32(v.len() as u32 + u32::from(self.cdr));
            self.out.extend_from_slice(v.as_bytes());
            if self.cdr {
                self.out.push(0);
            }
        }
        fn transform(&mut self, t: &TransformMsg) {
            if !self.cdr {
                self.u32(3);
            }
            self.u32(t.stamp_sec as u32);
            self.u32(t.stamp_nanosec);
            self.string(&t.frame_id);
            self.string(&t.child_frame_id);
            for v in t.translation.iter().chain(&t.rotation) {
                self.f64(*v);
            }
        }
    }

    fn transform(child: &str, x: f64, yaw: f64) -> TransformMsg {
        TransformMsg {
            stamp_sec: 1_700_000_000,
            stamp_nanosec: 5,
            frame_id: "odom".into(),
            child_frame_id: child.into(),
            translation: [x, -2.0, 0.1],
            rotation: [0.0, 0.0, (yaw / 2.0).sin(), (yaw / 2.0).cos()],
        }
    }

    #[test]
    fn odometry_decodes_in_both_layouts_and_every_cut_is_an_error() {
        for cdr in [false, true] {
            for child in ["", "b", "base_link"] {
                let pose = transform(child, 1.5, 2.5);
                let mut w = Writer::new(cdr);
                w.transform(&pose);
                for i in 0..ODOMETRY_TAIL_F64 {
                    w.f64(i as f64);
                }
                let decode = if cdr {
                    decode_odometry_cdr
                } else {
                    decode_odometry_ros1
                };
                assert_eq!(decode(&w.out), Ok(pose.clone()), "cdr {cdr}, {child}");
                let planar = pose.planar().expect("finite");
                assert!((planar.yaw - 2.5).abs() < 1e-12 && planar.x == 1.5 && planar.y == -2.0);
                for cut in 0..w.out.len() {
                    assert!(decode(&w.out[..cut]).is_err(), "cdr {cdr}, cut at {cut}");
                }
            }
        }
    }

    #[test]
    fn tf_messages_decode_in_both_layouts_and_lying_counts_are_errors() {
        for cdr in [false, true] {
            let sent = vec![transform("base", 1.0, 0.5), transform("laser_a", 0.2, -3.0)];
            let mut w = Writer::new(cdr);
            w.u32(sent.len() as u32);
            for t in &sent {
                w.transform(t);
            }
            let decode = if cdr { decode_tf_cdr } else { decode_tf_ros1 };
            assert_eq!(decode(&w.out), Ok(sent.clone()), "cdr {cdr}");
            for cut in 0..w.out.len() {
                assert!(decode(&w.out[..cut]).is_err(), "cdr {cdr}, cut at {cut}");
            }
            let at = if cdr { 4 } else { 0 };
            w.out[at..at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
            assert!(matches!(
                decode(&w.out),
                Err(RosDecodeError::Truncated {
                    field: "transforms",
                    ..
                })
            ));
        }
        let mut bad = transform("b", 0.0, 0.0);
        bad.rotation = [0.0; 4];
        assert_eq!(bad.planar(), None);
    }

    #[test]
    fn a_pose_track_interpolates_the_short_way_round_and_never_extrapolates() {
        let mut track = PoseTrack::new(3);
        let pose = |x: f64, yaw: f64| PlanarPose { x, y: -x, yaw };
        // Out of order: sorted by finish.
        track.push(2.0, pose(2.0, -3.0)).expect("room");
        track.push(1.0, pose(1.0, 3.0)).expect("room");
        track.push(3.0, pose(4.0, -3.0)).expect("room");
        assert_eq!(
            track.push(4.0, pose(0.0, 0.0)),
            Err(PoseTrackError::Full(3))
        );
        track.finish();
        assert_eq!(track.at(0.5), None);
        assert_eq!(track.at(3.5), None);
        assert_eq!(track.at(1.0), Some(pose(1.0, 3.0)));
        assert_eq!(track.at(3.0), Some(pose(4.0, -3.0)));
        let mid = track.at(1.5).expect("inside");
        assert_eq!((mid.x, mid.y), (1.5, -1.5));
        // From 3 to -3 rad the short way is through ±π (0.28 rad), not through 0.
        let short = std::f64::consts::TAU - 6.0;
        assert!(
            (wrap_angle(mid.yaw - (3.0 + short / 2.0))).abs() < 1e-12,
            "{}",
            mid.yaw
        );
        assert!(mid.yaw.abs() > 3.0);
        let late = track.at(2.25).expect("inside");
        assert_eq!((late.x, late.yaw), (2.5, -3.0));
        assert!(matches!(
            PoseTrack::new(1).push(f64::NAN, pose(0.0, 0.0)),
            Err(PoseTrackError::NotFinite(_))
        ));
    }

    #[test]
    fn composed_poses_chain_frames() {
        let odom_from_base = PlanarPose {
            x: 1.0,
            y: 2.0,
            yaw: std::f64::consts::FRAC_PI_2,
        };
        let base_from_laser = PlanarPose {
            x: 0.5,
            y: 0.0,
            yaw: std::f64::consts::FRAC_PI_2,
        };
        let odom_from_laser = odom_from_base.compose(&base_from_laser);
        assert!((odom_from_laser.x - 1.0).abs() < 1e-12);
        assert!((odom_from_laser.y - 2.5).abs() < 1e-12);
        assert!((odom_from_laser.yaw - std::f64::consts::PI).abs() < 1e-12);
    }

    #[test]
    fn a_frame_tree_composes_a_moving_and_a_static_link() {
        let mut tree = FrameTree::new(2);
        let mut odom = transform("base_link", 0.0, 0.0);
        odom.frame_id = "/odom".into();
        odom.translation = [1.0, 0.0, 0.0];
        tree.add(&odom, false).expect("added");
        odom.stamp_sec += 1;
        odom.translation = [3.0, 0.0, 0.0];
        tree.add(&odom, false).expect("added");
        let mut mount = transform("laser", 0.0, std::f64::consts::FRAC_PI_2);
        mount.frame_id = "base_link".into();
        mount.translation = [0.5, 0.25, 0.0];
        tree.add(&mount, true).expect("added");
        // The cap counts moving poses only.
        assert_eq!(tree.add(&odom, false), Err(FrameTreeError::Full(2)));
        tree.finish();
        let mid = odom.stamp() - 0.5;
        match tree.pose_in_root("laser", mid).expect("a tree") {
            ChainPose::Pose { root, pose } => {
                assert_eq!(root, "odom");
                assert!(
                    (pose.x - 2.5).abs() < 1e-9 && (pose.y - 0.25).abs() < 1e-12,
                    "{pose:?}"
                );
                assert!((pose.yaw - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(
            tree.pose_in_root("laser", mid + 2.0),
            Ok(ChainPose::OutsideTime)
        );
        assert_eq!(tree.pose_in_root("camera", mid), Ok(ChainPose::NotInTree));
        assert_eq!(tree.root_of("/laser"), Ok("odom"));
        assert!((tree.reach() - (3.0 + 0.5f64.hypot(0.25))).abs() < 1e-12);
        let mut other_parent = mount.clone();
        other_parent.frame_id = "map".into();
        assert!(matches!(
            tree.add(&other_parent, true),
            Err(FrameTreeError::TwoParents { .. })
        ));
        let mut moving_mount = mount.clone();
        moving_mount.child_frame_id = "laser".into();
        assert_eq!(
            tree.add(&moving_mount, false),
            Err(FrameTreeError::StaticAndMoving("laser".into()))
        );
        let mut cycle = FrameTree::new(8);
        for (parent, child) in [("a", "b"), ("b", "a")] {
            let mut t = transform(child, 0.0, 0.0);
            t.frame_id = parent.into();
            cycle.add(&t, true).expect("added");
        }
        assert!(matches!(cycle.root_of("a"), Err(FrameTreeError::Cycle(_))));
        assert!(matches!(
            cycle.pose_in_root("a", 0.0),
            Err(FrameTreeError::Cycle(_))
        ));
    }

    #[test]
    fn stamps_convert_both_ways() {
        assert_eq!(stamp_parts(1_700_000_000.5), (1_700_000_000, 500_000_000));
        assert_eq!(stamp_parts(12.999_999_999_9), (13, 0));
        // An f64 near 1.7e9 s resolves 0.24 µs: the nanoseconds are the nearest to it...
        let (s, n) = stamp_parts(1_700_000_123.456_789);
        assert!((stamp_seconds(s, n) - 1_700_000_123.456_789).abs() < 1e-6);
        // ...and a stamp made from parts gives the same parts again (what an import relies on).
        assert_eq!(stamp_parts(stamp_seconds(s, n)), (s, n));
    }
}
