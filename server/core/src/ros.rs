//! `sensor_msgs/LaserScan` as ROS stores it: ROS 1 serialisation (bags) and ROS 2 CDR (MCAP).
//!
//! Owns the byte layout of the one ROS message lidarspace reads and writes, nothing of the
//! containers around it (bags and MCAP files are read and written with their crates in the
//! app). Both layouts hold the same fields: a header (stamp, frame id), seven `float32`
//! geometry values and two `float32` arrays.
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
    let _seq = r.u32("header.seq")?;
    let sec = r.u32("header.stamp.secs")?;
    let nanosec = r.u32("header.stamp.nsecs")?;
    let frame_id = r.string("header.frame_id", false)?;
    r.geometry_and_arrays(i64::from(sec), nanosec, frame_id)
}

/// A ROS 2 `sensor_msgs/msg/LaserScan` in CDR (as stored in MCAP with encoding `cdr`).
pub fn decode_cdr(bytes: &[u8]) -> Result<LaserScanMsg, RosDecodeError> {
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
    let mut r = Reader {
        bytes,
        at: 4,
        origin: 4,
        little_endian,
        aligned: true,
    };
    let sec = r.u32("header.stamp.sec")? as i32;
    let nanosec = r.u32("header.stamp.nanosec")?;
    let frame_id = r.string("header.frame_id", true)?;
    r.geometry_and_arrays(i64::from(sec), nanosec, frame_id)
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
