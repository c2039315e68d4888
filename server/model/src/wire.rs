//! Scan-batch codecs: the JSON body of API.md and the compact binary body
//! [`BINARY_CONTENT_TYPE`], both decoded into the same typed [`ScanBatch`]; the same
//! batch value for value as clients and recordings write it ([`RecordBatch`]), and the
//! server's answer ([`IngestResult`]).
//!
//! Pure functions over bytes (no I/O, no server state), so the ingest route,
//! the replay tool, the load benchmark and fuzz targets share them. The decoders
//! never panic and never allocate more than the body's length can justify: a
//! lying count fails as truncated before anything is reserved for it, nothing is
//! reserved ahead of the values actually read, and the server's limits
//! ([`DecodeLimits`]: scans per batch, beams per scan) stop a decode as soon as
//! they are passed, so a request holds at most its body plus about twice it
//! decoded (an f32 for every two bytes of `0,`), whatever the body says.
//!
//! # The binary layout (`application/vnd.lidarspace.scans.v1`)
//! All little-endian, no padding:
//! ```text
//! magic        4 bytes  b"LSB1"
//! scan_count   u32
//! per scan:
//!   sensor_id_len u8, sensor_id  sensor_id_len bytes of UTF-8
//!   stamp        f64   seconds since the Unix epoch (time of beam 0)
//!   beam_count   u32
//!   flags        u8    bit 0: intensities present, bit 1: pose present; other bits 0
//!   pose         3 × f64 (x m, y m, theta rad), only when bit 1 is set
//!   ranges       beam_count × f32 metres
//!   intensities  beam_count × f32, only when bit 0 is set
//! ```
//! Ranges follow ROS REP 117: NaN = no valid measurement, +Inf = no return
//! within `range_max`, −Inf = closer than `range_min`; the pipeline takes all
//! three (and any value outside `[range_min, range_max]`) as "no return".

use serde::de::{self, DeserializeSeed, Deserializer, IgnoredAny, MapAccess, SeqAccess, Visitor};
use serde::{Deserialize, Serialize};

use crate::Pose;

/// The media type of the binary scan batch.
pub const BINARY_CONTENT_TYPE: &str = "application/vnd.lidarspace.scans.v1";
/// The first four bytes of a binary scan batch.
pub const MAGIC: &[u8; 4] = b"LSB1";
/// Flag bit: the scan carries intensities.
pub const FLAG_INTENSITIES: u8 = 1;
/// Flag bit: the scan carries the sensor's pose.
pub const FLAG_POSE: u8 = 2;

/// The smallest encoded scan: empty id, stamp, beam count, flags.
const MIN_SCAN_BYTES: usize = 1 + 8 + 4 + 1;

/// A batch of scans, of one or several sensors.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct ScanBatch {
    pub scans: Vec<ScanIn>,
}

/// One sweep of one sensor (ROS `sensor_msgs/LaserScan`).
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct ScanIn {
    pub sensor_id: String,
    /// Time of beam 0, seconds since the Unix epoch.
    pub stamp: f64,
    /// Metres, one per beam; `null`, 0 and values outside `[range_min, range_max]` mean no return.
    /// (Decoded: `null` is NaN.)
    #[cfg_attr(feature = "openapi", schema(value_type = Vec<Option<f32>>))]
    #[serde(deserialize_with = "json_f32s", serialize_with = "json_f32s_out")]
    pub ranges: Vec<f32>,
    /// Optional, one per beam.
    #[cfg_attr(feature = "openapi", schema(value_type = Option<Vec<Option<f32>>>))]
    #[serde(
        default,
        deserialize_with = "json_opt_f32s",
        serialize_with = "json_opt_f32s_out",
        skip_serializing_if = "Option::is_none"
    )]
    pub intensities: Option<Vec<f32>>,
    /// The sensor's pose at this scan (a moving sensor); overrides the registered pose.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pose: Option<Pose>,
}

/// One scan as JSON text carries it, value for value: `null` is a beam without a value
/// where the decoded [`ScanIn`] has NaN. A recording's lines (`GET .../scans`), the
/// replay tool and the simulated gateway read and write it; `f32` ranges, so a
/// recording's values go back unchanged (serde_json prints the shortest text that reads
/// back to the same `f32`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct ScanRecord {
    pub sensor_id: String,
    /// Time of beam 0, seconds since the Unix epoch.
    pub stamp: f64,
    /// Metres, one per beam; `null` = no return.
    pub ranges: Vec<Option<f32>>,
    /// When the gateway sent them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub intensities: Option<Vec<Option<f32>>>,
    /// When the scan carried its own sensor pose.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pose: Option<Pose>,
}

/// A scan batch of [`ScanRecord`]s: one line of a recording, or a client's JSON body
/// (the same JSON as [`ScanBatch`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct RecordBatch {
    pub scans: Vec<ScanRecord>,
}

impl From<ScanIn> for ScanRecord {
    fn from(scan: ScanIn) -> ScanRecord {
        // JSON has no NaN: a beam without a value is `null`.
        let beams = |v: Vec<f32>| -> Vec<Option<f32>> {
            v.into_iter().map(|r| r.is_finite().then_some(r)).collect()
        };
        ScanRecord {
            sensor_id: scan.sensor_id,
            stamp: scan.stamp,
            ranges: beams(scan.ranges),
            intensities: scan.intensities.map(beams),
            pose: scan.pose,
        }
    }
}

impl From<&ScanRecord> for ScanIn {
    fn from(scan: &ScanRecord) -> ScanIn {
        // `null` is NaN once decoded (REP 117: no valid measurement).
        let beams = |v: &[Option<f32>]| v.iter().map(|r| r.unwrap_or(f32::NAN)).collect();
        ScanIn {
            sensor_id: scan.sensor_id.clone(),
            stamp: scan.stamp,
            ranges: beams(&scan.ranges),
            intensities: scan.intensities.as_deref().map(beams),
            pose: scan.pose,
        }
    }
}

/// What happened to a batch (the answer to `POST .../scans`).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct IngestResult {
    pub session_id: String,
    /// Scans journaled (durable).
    pub accepted: usize,
    /// Scans ignored as repeats of a journaled (sensor_id, stamp).
    pub duplicates: usize,
    /// Scans older than one already processed for their sensor; not processed.
    pub late: usize,
}

/// The binary scan batch, `Content-Type: application/vnd.lidarspace.scans.v1`: the same
/// batch as the JSON body in about a fifth of the bytes, decoded without parsing numbers.
///
/// All little-endian, no padding:
///
/// | field | type | notes |
/// |---|---|---|
/// | magic | 4 bytes | `LSB1` |
/// | scan_count | u32 | |
/// | per scan: sensor_id_len | u8 | |
/// | sensor_id | sensor_id_len bytes | UTF-8 |
/// | stamp | f64 | seconds since the Unix epoch, time of beam 0 |
/// | beam_count | u32 | must equal the sensor's beam count |
/// | flags | u8 | bit 0: intensities present; bit 1: pose present; other bits 0 |
/// | pose | 3 × f64 | x, y metres, theta radians; only when bit 1 is set |
/// | ranges | beam_count × f32 | metres |
/// | intensities | beam_count × f32 | only when bit 0 is set; NaN = no value |
///
/// Ranges per ROS REP 117: NaN = no valid measurement, +Inf = no return within
/// `range_max`, −Inf = closer than `range_min`; all three, 0 and any value outside
/// `[range_min, range_max]` are "no return". Truncated bodies, trailing bytes, a wrong
/// magic or unknown flag bits are 400 naming the byte offset; semantic problems are 422
/// with the same JSON pointers as the JSON body (`/scans/3/ranges`, `/scans/0/sensor_id`).
#[cfg(feature = "openapi")]
#[derive(utoipa::ToSchema)]
#[schema(value_type = String, format = Binary)]
#[allow(dead_code)] // only its schema is used
pub struct BinaryScanBatch(Vec<u8>);

/// Why a body could not be decoded.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum WireError {
    /// Not well-formed (bad syntax, truncated, trailing bytes): a 400.
    #[error("{0}")]
    Malformed(String),
    /// Well-formed but a field is wrong: a 422 with a JSON Pointer to it.
    #[error("{pointer}: {detail}")]
    Invalid { pointer: String, detail: String },
}

/// The limits a decoder enforces while it reads: a batch over them fails at the first
/// scan or beam too many, before the rest of the body is decoded.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DecodeLimits {
    /// Most scans in one batch (`/scans` beyond it).
    pub max_scans: usize,
    /// Most beams (ranges, and intensities) in one scan (`/scans/{i}/ranges` beyond it).
    pub max_beams: usize,
}

impl DecodeLimits {
    /// No limit but the body's own length (tools reading their own files).
    pub const NONE: DecodeLimits = DecodeLimits {
        max_scans: usize::MAX,
        max_beams: usize::MAX,
    };
}

/// Decodes a JSON scan batch. Syntax errors are [`WireError::Malformed`]; a wrong
/// shape or a non-finite number points at the field (`/scans/2/ranges/17`).
pub fn decode_json(body: &[u8]) -> Result<ScanBatch, WireError> {
    decode_json_within(body, DecodeLimits::NONE)
}

/// [`decode_json`] that stops at the first scan or beam beyond `limits` (a 422 at
/// `/scans` or `/scans/{i}/ranges`), having decoded no more than that.
pub fn decode_json_within(body: &[u8], limits: DecodeLimits) -> Result<ScanBatch, WireError> {
    parse_json_seed(body, BatchSeed(limits))
}

/// Parses any JSON body with pointer-precise errors (see [`decode_json`]).
pub fn parse_json<T: de::DeserializeOwned>(body: &[u8]) -> Result<T, WireError> {
    parse_json_seed(body, std::marker::PhantomData::<T>)
}

/// [`parse_json`] for a seeded decode (one that carries limits).
fn parse_json_seed<T, S>(body: &[u8], seed: S) -> Result<T, WireError>
where
    S: for<'de> DeserializeSeed<'de, Value = T> + Clone,
{
    // Path tracking costs about a third of the parse; good bodies go without it and
    // only a failing one is parsed again to find the pointer.
    let mut deserializer = serde_json::Deserializer::from_slice(body);
    match seed.clone().deserialize(&mut deserializer) {
        Ok(value) if deserializer.end().is_ok() => Ok(value),
        _ => parse_json_tracked(body, seed),
    }
}

/// Whether the body is JSON at all, checked without building anything from it (a
/// `serde_json::Value` of a large body is many times its size). Skipping does not check
/// strings' UTF-8, but JSON text is UTF-8 as a whole (RFC 8259 §8.1).
fn is_json_text(body: &[u8]) -> bool {
    std::str::from_utf8(body).is_ok() && serde_json::from_slice::<IgnoredAny>(body).is_ok()
}

/// [`parse_json`] with serde_path_to_error, for the pointer of the first problem.
fn parse_json_tracked<T, S>(body: &[u8], seed: S) -> Result<T, WireError>
where
    S: for<'de> DeserializeSeed<'de, Value = T>,
{
    let mut deserializer = serde_json::Deserializer::from_slice(body);
    let mut track = serde_path_to_error::Track::new();
    let value = seed.deserialize(serde_path_to_error::Deserializer::new(
        &mut deserializer,
        &mut track,
    ));
    let inner = match value {
        Ok(value) => {
            deserializer
                .end()
                .map_err(|e| WireError::Malformed(format!("the body is not valid JSON: {e}")))?;
            return Ok(value);
        }
        Err(inner) => inner,
    };
    let pointer = json_pointer(&track.path());
    Err({
        // With exact float parsing (`float_roundtrip`) a number too large for its
        // field is a syntax error to serde_json; to the client it is a bad value there.
        let out_of_range = inner.to_string().starts_with("number out of range");
        match inner.classify() {
            serde_json::error::Category::Syntax if out_of_range => WireError::Invalid {
                pointer,
                detail: "must be a finite number".into(),
            },
            // A shape error can come before a syntax error (or invalid UTF-8, which
            // skipping does not check) further on: a body that is not JSON at all is a
            // 400, whatever its start looked like (found by fuzzing).
            serde_json::error::Category::Data if !is_json_text(body) => {
                WireError::Malformed("the body is not valid JSON".into())
            }
            serde_json::error::Category::Data => WireError::Invalid {
                pointer,
                detail: inner.to_string(),
            },
            _ => WireError::Malformed(format!("the body is not valid JSON: {inner}")),
        }
    })
}

/// A serde path as an RFC 6901 JSON Pointer.
fn json_pointer(path: &serde_path_to_error::Path) -> String {
    use serde_path_to_error::Segment;
    let mut out = String::new();
    for segment in path.iter() {
        out.push('/');
        match segment {
            Segment::Seq { index } => out.push_str(&index.to_string()),
            Segment::Map { key } => out.push_str(&key.replace('~', "~0").replace('/', "~1")),
            Segment::Enum { variant } => out.push_str(variant),
            Segment::Unknown => out.push('?'),
        }
    }
    out
}

/// One JSON beam value: a finite number, or `null` for no value (NaN).
struct JsonBeam(f32);

impl<'de> Deserialize<'de> for JsonBeam {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        // Read as f64 and narrowed: exact (`float_roundtrip`) parsing straight to f32
        // would make a number beyond f32's range a syntax error of the whole body, and
        // decimal → f64 → f32 rounds like decimal → f32 (f64 has more than 2 × 24 + 2 bits).
        match Option::<f64>::deserialize(d)? {
            None => Ok(JsonBeam(f32::NAN)),
            Some(v) if (v as f32).is_finite() => Ok(JsonBeam(v as f32)),
            Some(_) => Err(de::Error::custom("must be a finite number or null")),
        }
    }
}

/// Reads a JSON array of beams straight into an f32 buffer (no `Option` per beam),
/// failing at the first beam beyond `max_beams`.
#[derive(Clone, Copy)]
struct BeamsSeed {
    max_beams: usize,
}

impl<'de> DeserializeSeed<'de> for BeamsSeed {
    type Value = Vec<f32>;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Vec<f32>, D::Error> {
        d.deserialize_seq(self)
    }
}

impl<'de> Visitor<'de> for BeamsSeed {
    type Value = Vec<f32>;
    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str("an array of numbers or nulls")
    }
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<f32>, A::Error> {
        // Nothing reserved ahead of what was read (JSON gives no length): the buffer
        // grows with the values, never past the limit, and is trimmed to them at the
        // end, so 2 bytes of `0,` hold at most 4 bytes of f32 once decoded.
        let mut out = Vec::new();
        while let Some(JsonBeam(v)) = seq.next_element()? {
            if out.len() == self.max_beams {
                return Err(de::Error::custom(format!(
                    "more than {} beams (the most a sensor may have)",
                    self.max_beams
                )));
            }
            if out.len() == out.capacity() {
                let room = self.max_beams - out.len();
                out.reserve_exact(out.len().clamp(64, 1 << 16).min(room));
            }
            out.push(v);
        }
        out.shrink_to_fit();
        Ok(out)
    }
}

/// `intensities`: absent or `null` is none, else beams like `ranges`.
#[derive(Clone, Copy)]
struct OptBeamsSeed(BeamsSeed);

impl<'de> DeserializeSeed<'de> for OptBeamsSeed {
    type Value = Option<Vec<f32>>;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        d.deserialize_option(self)
    }
}

impl<'de> Visitor<'de> for OptBeamsSeed {
    type Value = Option<Vec<f32>>;
    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str("null or an array of numbers or nulls")
    }
    fn visit_none<E: de::Error>(self) -> Result<Self::Value, E> {
        Ok(None)
    }
    fn visit_unit<E: de::Error>(self) -> Result<Self::Value, E> {
        Ok(None)
    }
    fn visit_some<D: Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        self.0.deserialize(d).map(Some)
    }
}

fn json_f32s<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f32>, D::Error> {
    BeamsSeed {
        max_beams: usize::MAX,
    }
    .deserialize(d)
}

fn json_opt_f32s<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Vec<f32>>, D::Error> {
    OptBeamsSeed(BeamsSeed {
        max_beams: usize::MAX,
    })
    .deserialize(d)
}

/// A whole JSON batch under [`DecodeLimits`]: `{"scans": [...]}` and nothing else.
#[derive(Clone, Copy)]
struct BatchSeed(DecodeLimits);

impl<'de> DeserializeSeed<'de> for BatchSeed {
    type Value = ScanBatch;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<ScanBatch, D::Error> {
        d.deserialize_struct("ScanBatch", &["scans"], self)
    }
}

impl<'de> Visitor<'de> for BatchSeed {
    type Value = ScanBatch;
    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str("an object with `scans`")
    }
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<ScanBatch, A::Error> {
        let mut scans = None;
        while let Some(key) = map.next_key::<FieldName>()? {
            match key.0.as_str() {
                "scans" if scans.is_some() => return Err(de::Error::duplicate_field("scans")),
                "scans" => scans = Some(map.next_value_seed(ScansSeed(self.0))?),
                other => return Err(de::Error::unknown_field(other, &["scans"])),
            }
        }
        let scans = scans.ok_or_else(|| de::Error::missing_field("scans"))?;
        Ok(ScanBatch { scans })
    }
}

/// The `scans` array, failing at the first scan beyond the limit.
#[derive(Clone, Copy)]
struct ScansSeed(DecodeLimits);

impl<'de> DeserializeSeed<'de> for ScansSeed {
    type Value = Vec<ScanIn>;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Vec<ScanIn>, D::Error> {
        d.deserialize_seq(self)
    }
}

impl<'de> Visitor<'de> for ScansSeed {
    type Value = Vec<ScanIn>;
    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str("an array of scans")
    }
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<ScanIn>, A::Error> {
        let beams = BeamsSeed {
            max_beams: self.0.max_beams,
        };
        let mut scans = Vec::new();
        while let Some(scan) = seq.next_element_seed(ScanSeed(beams))? {
            if scans.len() == self.0.max_scans {
                return Err(de::Error::custom(format!(
                    "at most {} scans per batch",
                    self.0.max_scans
                )));
            }
            scans.push(scan);
        }
        Ok(scans)
    }
}

/// An object key, read without keeping it past the match (short; freed at once).
struct FieldName(String);

impl<'de> Deserialize<'de> for FieldName {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        String::deserialize(d).map(FieldName)
    }
}

/// One scan object with its beams under the limit; the same fields and errors as the
/// derived `ScanIn` (unknown fields refused).
#[derive(Clone, Copy)]
struct ScanSeed(BeamsSeed);

const SCAN_FIELDS: &[&str] = &["sensor_id", "stamp", "ranges", "intensities", "pose"];

impl<'de> DeserializeSeed<'de> for ScanSeed {
    type Value = ScanIn;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<ScanIn, D::Error> {
        d.deserialize_struct("ScanIn", SCAN_FIELDS, self)
    }
}

impl<'de> Visitor<'de> for ScanSeed {
    type Value = ScanIn;
    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str("a scan object")
    }
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<ScanIn, A::Error> {
        fn once<T, E: de::Error>(slot: &Option<T>, name: &'static str) -> Result<(), E> {
            match slot {
                Some(_) => Err(E::duplicate_field(name)),
                None => Ok(()),
            }
        }
        let (mut sensor_id, mut stamp, mut ranges) = (None, None, None);
        let (mut intensities, mut pose) = (None, None);
        while let Some(key) = map.next_key::<FieldName>()? {
            match key.0.as_str() {
                "sensor_id" => {
                    once(&sensor_id, "sensor_id")?;
                    sensor_id = Some(map.next_value::<String>()?);
                }
                "stamp" => {
                    once(&stamp, "stamp")?;
                    stamp = Some(map.next_value::<f64>()?);
                }
                "ranges" => {
                    once(&ranges, "ranges")?;
                    ranges = Some(map.next_value_seed(self.0)?);
                }
                "intensities" => {
                    once(&intensities, "intensities")?;
                    intensities = Some(map.next_value_seed(OptBeamsSeed(self.0))?);
                }
                "pose" => {
                    once(&pose, "pose")?;
                    pose = Some(map.next_value::<Option<Pose>>()?);
                }
                other => return Err(de::Error::unknown_field(other, SCAN_FIELDS)),
            }
        }
        Ok(ScanIn {
            sensor_id: sensor_id.ok_or_else(|| de::Error::missing_field("sensor_id"))?,
            stamp: stamp.ok_or_else(|| de::Error::missing_field("stamp"))?,
            ranges: ranges.ok_or_else(|| de::Error::missing_field("ranges"))?,
            intensities: intensities.flatten(),
            pose: pose.flatten(),
        })
    }
}

fn json_f32s_out<S: serde::Serializer>(values: &[f32], s: S) -> Result<S::Ok, S::Error> {
    s.collect_seq(values.iter().map(|v| v.is_finite().then_some(*v)))
}

fn json_opt_f32s_out<S: serde::Serializer>(
    values: &Option<Vec<f32>>,
    s: S,
) -> Result<S::Ok, S::Error> {
    match values {
        Some(v) => json_f32s_out(v, s),
        None => s.serialize_none(),
    }
}

/// Beam values read as `f64` and narrowed to `f32`: a number beyond `f32` becomes
/// infinite, which validation then reports at its pointer together with every other
/// problem of the body. (Read as `f32` directly, exact float parsing would stop the
/// whole body at the first such number.)
pub fn beams_f32<'de, D>(deserializer: D) -> Result<Vec<Option<f32>>, D::Error>
where
    D: serde::Deserializer<'de>,
{
    struct Beams;
    impl<'de> serde::de::Visitor<'de> for Beams {
        type Value = Vec<Option<f32>>;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str("an array of numbers or nulls")
        }
        fn visit_seq<A: serde::de::SeqAccess<'de>>(
            self,
            mut seq: A,
        ) -> Result<Self::Value, A::Error> {
            let mut out = Vec::with_capacity(seq.size_hint().unwrap_or(0).min(1 << 16));
            while let Some(v) = seq.next_element::<Option<f64>>()? {
                out.push(v.map(|v| v as f32));
            }
            Ok(out)
        }
    }
    deserializer.deserialize_seq(Beams)
}

/// Reads the binary layout front to back, naming the byte offset of any problem.
struct Reader<'a> {
    body: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn remaining(&self) -> usize {
        self.body.len() - self.at
    }

    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], WireError> {
        if n > self.remaining() {
            return Err(WireError::Malformed(format!(
                "truncated at byte offset {}: {what} needs {n} bytes, {} left",
                self.at,
                self.remaining()
            )));
        }
        let bytes = &self.body[self.at..self.at + n];
        self.at += n;
        Ok(bytes)
    }

    fn array<const N: usize>(&mut self, what: &str) -> Result<[u8; N], WireError> {
        let mut out = [0u8; N];
        out.copy_from_slice(self.take(N, what)?);
        Ok(out)
    }

    fn u8(&mut self, what: &str) -> Result<u8, WireError> {
        Ok(self.array::<1>(what)?[0])
    }
    fn u32(&mut self, what: &str) -> Result<u32, WireError> {
        Ok(u32::from_le_bytes(self.array(what)?))
    }
    fn f64(&mut self, what: &str) -> Result<f64, WireError> {
        Ok(f64::from_le_bytes(self.array(what)?))
    }

    fn f32s(&mut self, count: usize, what: &str) -> Result<Vec<f32>, WireError> {
        let bytes = match count.checked_mul(4) {
            Some(n) => self.take(n, what)?,
            None => {
                return Err(WireError::Malformed(format!(
                    "truncated at byte offset {}: {what} of {count} beams cannot fit",
                    self.at
                )));
            }
        };
        Ok(bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }
}

/// Decodes a binary scan batch (layout in the module doc). Truncation, trailing
/// bytes, a wrong magic or unknown flag bits are [`WireError::Malformed`] naming
/// the byte offset; a sensor id that is not UTF-8 points at `/scans/{i}/sensor_id`.
pub fn decode_binary(body: &[u8]) -> Result<ScanBatch, WireError> {
    decode_binary_within(body, DecodeLimits::NONE)
}

/// [`decode_binary`] that refuses a `scan_count` or `beam_count` beyond `limits` as soon
/// as it reads it (a 422 at `/scans` or `/scans/{i}/ranges`).
pub fn decode_binary_within(body: &[u8], limits: DecodeLimits) -> Result<ScanBatch, WireError> {
    let mut r = Reader { body, at: 0 };
    if r.take(4, "the magic")? != MAGIC {
        return Err(WireError::Malformed(
            "byte offset 0: the magic is not `LSB1`".into(),
        ));
    }
    let count_at = r.at;
    let count = r.u32("scan_count")? as usize;
    if count > r.remaining() / MIN_SCAN_BYTES {
        return Err(WireError::Malformed(format!(
            "byte offset {count_at}: scan_count {count} needs at least {} bytes, the body has {} left",
            count.saturating_mul(MIN_SCAN_BYTES),
            r.remaining()
        )));
    }
    if count > limits.max_scans {
        return Err(WireError::Invalid {
            pointer: "/scans".into(),
            detail: format!("at most {} scans per batch", limits.max_scans),
        });
    }
    // A decoded scan is several times its smallest encoding: reserved only up to the
    // limit, whatever the count.
    let mut scans = Vec::with_capacity(count.min(limits.max_scans).min(1024));
    for i in 0..count {
        let id_len = r.u8("sensor_id_len")? as usize;
        let id = r.take(id_len, "sensor_id")?;
        let sensor_id = std::str::from_utf8(id)
            .map_err(|_| WireError::Invalid {
                pointer: format!("/scans/{i}/sensor_id"),
                detail: "is not UTF-8".into(),
            })?
            .to_string();
        let stamp = r.f64("stamp")?;
        let beam_count = r.u32("beam_count")? as usize;
        let flags_at = r.at;
        let flags = r.u8("flags")?;
        if flags & !(FLAG_INTENSITIES | FLAG_POSE) != 0 {
            return Err(WireError::Malformed(format!(
                "byte offset {flags_at}: unknown flag bits {flags:#04x} in scan {i}"
            )));
        }
        if beam_count > limits.max_beams {
            return Err(WireError::Invalid {
                pointer: format!("/scans/{i}/ranges"),
                detail: format!(
                    "more than {} beams (the most a sensor may have)",
                    limits.max_beams
                ),
            });
        }
        let pose = if flags & FLAG_POSE != 0 {
            Some(Pose {
                x: r.f64("pose x")?,
                y: r.f64("pose y")?,
                theta: r.f64("pose theta")?,
            })
        } else {
            None
        };
        let ranges = r.f32s(beam_count, "ranges")?;
        let intensities = if flags & FLAG_INTENSITIES != 0 {
            Some(r.f32s(beam_count, "intensities")?)
        } else {
            None
        };
        scans.push(ScanIn {
            sensor_id,
            stamp,
            ranges,
            intensities,
            pose,
        });
    }
    if r.remaining() > 0 {
        return Err(WireError::Malformed(format!(
            "byte offset {}: {} trailing bytes after the last scan",
            r.at,
            r.remaining()
        )));
    }
    Ok(ScanBatch { scans })
}

/// Encodes scans in the binary layout. Fails (pointing at the scan) when a sensor
/// id is longer than 255 bytes, or intensities do not match the ranges in length.
pub fn encode_binary(scans: &[ScanIn]) -> Result<Vec<u8>, WireError> {
    let size: usize = scans
        .iter()
        .map(|s| {
            MIN_SCAN_BYTES
                + s.sensor_id.len()
                + s.pose.map_or(0, |_| 24)
                + 4 * (s.ranges.len() + s.intensities.as_ref().map_or(0, Vec::len))
        })
        .sum();
    let mut out = Vec::with_capacity(8 + size);
    out.extend_from_slice(MAGIC);
    let count = u32::try_from(scans.len()).map_err(|_| WireError::Invalid {
        pointer: "/scans".into(),
        detail: "more than u32::MAX scans".into(),
    })?;
    out.extend_from_slice(&count.to_le_bytes());
    for (i, scan) in scans.iter().enumerate() {
        let id_len = u8::try_from(scan.sensor_id.len()).map_err(|_| WireError::Invalid {
            pointer: format!("/scans/{i}/sensor_id"),
            detail: "longer than 255 bytes".into(),
        })?;
        let beams = u32::try_from(scan.ranges.len()).map_err(|_| WireError::Invalid {
            pointer: format!("/scans/{i}/ranges"),
            detail: "more than u32::MAX beams".into(),
        })?;
        if let Some(intensities) = &scan.intensities
            && intensities.len() != scan.ranges.len()
        {
            return Err(WireError::Invalid {
                pointer: format!("/scans/{i}/intensities"),
                detail: "must have one value per beam".into(),
            });
        }
        out.push(id_len);
        out.extend_from_slice(scan.sensor_id.as_bytes());
        out.extend_from_slice(&scan.stamp.to_le_bytes());
        out.extend_from_slice(&beams.to_le_bytes());
        let flags = scan.intensities.as_ref().map_or(0, |_| FLAG_INTENSITIES)
            | scan.pose.map_or(0, |_| FLAG_POSE);
        out.push(flags);
        if let Some(p) = scan.pose {
            for v in [p.x, p.y, p.theta] {
                out.extend_from_slice(&v.to_le_bytes());
            }
        }
        for v in &scan.ranges {
            out.extend_from_slice(&v.to_le_bytes());
        }
        for v in scan.intensities.iter().flatten() {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scan(id: &str, beams: usize) -> ScanIn {
        ScanIn {
            sensor_id: id.into(),
            stamp: 12.5,
            ranges: (0..beams).map(|i| i as f32 * 0.01).collect(),
            intensities: None,
            pose: None,
        }
    }

    #[test]
    fn binary_round_trips_with_rep117_values() {
        let mut a = scan("lrf-a", 5);
        a.ranges[1] = f32::NAN;
        a.ranges[2] = f32::INFINITY;
        a.ranges[3] = f32::NEG_INFINITY;
        a.intensities = Some(vec![1.0, 2.0, 3.0, 4.0, 5.0]);
        let mut b = scan("lrf-ü", 3);
        b.pose = Some(Pose {
            x: 1.0,
            y: -2.0,
            theta: 0.5,
        });
        let bytes = encode_binary(&[a.clone(), b.clone()]).expect("encodes");
        let back = decode_binary(&bytes).expect("decodes");
        assert_eq!(back.scans[1], b);
        let ra = &back.scans[0].ranges;
        assert!(ra[1].is_nan() && ra[2] == f32::INFINITY && ra[3] == f32::NEG_INFINITY);
        assert_eq!(back.scans[0].intensities, a.intensities);
    }

    #[test]
    fn every_truncation_and_trailing_byte_is_malformed_with_an_offset() {
        let bytes = encode_binary(&[scan("a", 4), scan("b", 2)]).expect("encodes");
        for len in 0..bytes.len() {
            match decode_binary(&bytes[..len]) {
                Err(WireError::Malformed(m)) => assert!(m.contains("byte offset"), "{m}"),
                other => panic!("prefix of {len} bytes: {other:?}"),
            }
        }
        let mut longer = bytes.clone();
        longer.push(0);
        match decode_binary(&longer) {
            Err(WireError::Malformed(m)) => {
                assert!(m.contains(&format!("byte offset {}", bytes.len())), "{m}")
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn a_lying_count_fails_before_allocating() {
        let mut bytes = MAGIC.to_vec();
        bytes.extend_from_slice(&u32::MAX.to_le_bytes());
        assert!(matches!(
            decode_binary(&bytes),
            Err(WireError::Malformed(_))
        ));
        let mut one = encode_binary(&[scan("a", 0)]).expect("encodes");
        // beam_count sits after magic, count, id length, id and stamp.
        one[4 + 4 + 1 + 1 + 8..4 + 4 + 1 + 1 + 8 + 4].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(matches!(decode_binary(&one), Err(WireError::Malformed(_))));
    }

    #[test]
    fn json_beams_are_f32_with_null_as_nan_and_pointers_on_errors() {
        let batch = decode_json(br#"{"scans":[{"sensor_id":"a","stamp":1,"ranges":[1.5,null]}]}"#)
            .expect("decodes");
        assert_eq!(batch.scans[0].ranges[0], 1.5);
        assert!(batch.scans[0].ranges[1].is_nan());
        for (body, pointer) in [
            (
                r#"{"scans":[{"sensor_id":"a","stamp":1,"ranges":[1]},{"sensor_id":"a","stamp":1,"ranges":[2,"x"]}]}"#,
                "/scans/1/ranges/1",
            ),
            (
                r#"{"scans":[{"sensor_id":"a","stamp":1,"ranges":[1e39]}]}"#,
                "/scans/0/ranges/0",
            ),
            (
                r#"{"scans":[{"sensor_id":"a","stamp":1,"ranges":[1],"intensities":[0,1e40]}]}"#,
                "/scans/0/intensities/1",
            ),
        ] {
            match decode_json(body.as_bytes()) {
                Err(WireError::Invalid { pointer: p, .. }) => assert_eq!(p, pointer),
                other => panic!("{body}: {other:?}"),
            }
        }
        assert!(matches!(
            decode_json(br#"{"scans":[{"ranges":[NaN]}]}"#),
            Err(WireError::Malformed(_))
        ));
    }

    #[test]
    fn json_beams_read_back_bit_for_bit_in_both_spellings_of_an_f32() {
        // f32 bit patterns over every exponent, printed as the shortest f32 text
        // and as the 17-digit f64 text a gateway's JSON library may make of it.
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let values: Vec<f32> = (0..20_000)
            .filter_map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                let v = f32::from_bits(state as u32);
                v.is_finite().then_some(v)
            })
            .collect();
        for text in [
            values.iter().map(|v| v.to_string()).collect::<Vec<_>>(),
            values.iter().map(|v| format!("{:?}", *v as f64)).collect(),
        ] {
            let body = format!(
                r#"{{"scans":[{{"sensor_id":"a","stamp":1,"ranges":[{}]}}]}}"#,
                text.join(",")
            );
            let batch = decode_json(body.as_bytes()).expect("decodes");
            let back = &batch.scans[0].ranges;
            assert_eq!(back.len(), values.len());
            for (v, b) in values.iter().zip(back) {
                assert_eq!(v.to_bits(), b.to_bits(), "{v}");
            }
        }
    }

    #[test]
    fn limits_stop_the_decode_at_the_first_scan_or_beam_too_many() {
        let limits = DecodeLimits {
            max_scans: 2,
            max_beams: 3,
        };
        let three = br#"{"scans":[{"sensor_id":"a","stamp":1,"ranges":[]},{"sensor_id":"a","stamp":1,"ranges":[]},{"sensor_id":"a","stamp":1,"ranges":[]}]}"#;
        let wide = br#"{"scans":[{"sensor_id":"a","stamp":1,"ranges":[1,2,3,4]}]}"#;
        let wide_intensities =
            br#"{"scans":[{"sensor_id":"a","stamp":1,"ranges":[1],"intensities":[1,2,3,4]}]}"#;
        for (body, pointer) in [
            (&three[..], "/scans"),
            (&wide[..], "/scans/0/ranges"),
            (&wide_intensities[..], "/scans/0/intensities"),
        ] {
            match decode_json_within(body, limits) {
                Err(WireError::Invalid { pointer: p, .. }) => assert_eq!(p, pointer),
                other => panic!("{}: {other:?}", String::from_utf8_lossy(body)),
            }
        }
        let binary_three =
            encode_binary(&[scan("a", 0), scan("a", 0), scan("a", 0)]).expect("encodes");
        let binary_wide = encode_binary(&[scan("a", 4)]).expect("encodes");
        for (body, pointer) in [(binary_three, "/scans"), (binary_wide, "/scans/0/ranges")] {
            match decode_binary_within(&body, limits) {
                Err(WireError::Invalid { pointer: p, .. }) => assert_eq!(p, pointer),
                other => panic!("{other:?}"),
            }
        }
        // At the limits, the same batch as without them.
        let fits = br#"{"scans":[{"sensor_id":"a","stamp":1,"ranges":[1,null,3],"intensities":null,"pose":{"x":1,"y":2,"theta":0}}]}"#;
        let batch = decode_json_within(fits, limits).expect("within the limits");
        assert_eq!(batch.scans[0].pose.map(|p| p.y), Some(2.0));
        assert_eq!(batch.scans[0].intensities, None);
        assert_eq!(
            batch.scans[0].ranges.capacity(),
            3,
            "nothing reserved beyond the input"
        );
    }

    #[test]
    fn the_limited_json_decoder_refuses_what_the_derived_one_refuses() {
        for (body, pointer) in [
            (
                r#"{"scans":[{"sensor_id":"a","stamp":1,"ranges":[],"x":1}]}"#,
                "/scans/0",
            ),
            (r#"{"scans":[{"sensor_id":"a","ranges":[]}]}"#, "/scans/0"),
            (
                r#"{"scans":[{"sensor_id":"a","stamp":1,"stamp":2,"ranges":[]}]}"#,
                "/scans/0",
            ),
            (r#"{"scans":[],"more":1}"#, ""),
            (
                r#"{"scans":[{"sensor_id":"a","stamp":1,"ranges":[],"pose":{"x":1}}]}"#,
                "/scans/0/pose",
            ),
        ] {
            match decode_json(body.as_bytes()) {
                Err(WireError::Invalid { pointer: p, .. }) => assert_eq!(p, pointer, "{body}"),
                other => panic!("{body}: {other:?}"),
            }
        }
    }

    #[test]
    fn garbage_never_panics() {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        for len in 0..512 {
            let bytes: Vec<u8> = (0..len)
                .map(|_| {
                    state ^= state << 13;
                    state ^= state >> 7;
                    state ^= state << 17;
                    state as u8
                })
                .collect();
            let _ = decode_binary(&bytes);
            let mut framed = MAGIC.to_vec();
            framed.extend_from_slice(&bytes);
            let _ = decode_binary(&framed);
            let _ = decode_json(&bytes);
        }
    }
}
