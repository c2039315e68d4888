//! Hokuyo SCIP 2.0: the pure codec (no I/O). Commands the gateway sends, the blocks
//! the device answers with, the 2/3/4-character 6-bit encodings and the per-line checksum.
//!
//! A device answer is a block: the echoed command line, a status line, zero or more
//! data lines, and an empty line (so every block ends in `LF LF`). Every line after the
//! echo carries a checksum character: `(sum of the line's bytes & 0x3F) + 0x30`. Scan data
//! lines hold at most 64 data characters; a value may be split across two lines, so
//! the data characters of all lines are joined before decoding.

use std::collections::BTreeMap;

/// Most data characters on one line of scan data.
pub const DATA_LINE_CHARS: usize = 64;
/// Longest block the framer holds before giving up on finding its end (an `ME` scan of
/// 1081 beams is about 7 KB).
pub const MAX_BLOCK_BYTES: usize = 256 * 1024;
/// The 24-bit sensor clock's modulus (milliseconds).
pub const TIMESTAMP_MODULUS: u64 = 1 << 24;

/// Why a block could not be decoded.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum ScipError {
    /// A line's checksum character does not match its bytes (`line` counts from 0 = echo).
    #[error("line {line}: checksum mismatch")]
    Checksum { line: usize },
    /// A character outside the 6-bit alphabet `0x30..=0x6F`.
    #[error("line {line}: byte {byte:#04x} is not a SCIP character")]
    Character { line: usize, byte: u8 },
    /// A block lacks a line it must have, or its data does not divide into values.
    #[error("malformed block: {0}")]
    Malformed(&'static str),
    /// The device answered with a status other than success.
    #[error("device status {0}")]
    Status(Status),
}

/// The two-character status of an answer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Status(pub [u8; 2]);

impl Status {
    /// Command accepted.
    pub const OK: Status = Status(*b"00");
    /// Scan data follows (each block of a continuous `MD`/`ME`).
    pub const SCAN: Status = Status(*b"99");
    /// `BM`: the laser was already on; `QT`/`RS` and others use it as success too.
    pub const ALREADY: Status = Status(*b"02");

    /// Whether the command did what was asked.
    pub fn is_success(self) -> bool {
        self == Self::OK || self == Self::SCAN || self == Self::ALREADY
    }
}

impl std::fmt::Display for Status {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}{}", self.0[0] as char, self.0[1] as char)
    }
}

/// The SCIP checksum character of a line's bytes.
pub fn checksum(bytes: &[u8]) -> u8 {
    let sum = bytes.iter().fold(0u32, |s, &b| s.wrapping_add(b as u32));
    (sum & 0x3F) as u8 + 0x30
}

/// Decodes 1 to 4 characters of the 6-bit encoding (`value = Σ (c - 0x30) << 6k`).
pub fn decode_value(chars: &[u8]) -> Option<u32> {
    if chars.is_empty() || chars.len() > 4 {
        return None;
    }
    chars.iter().try_fold(0u32, |v, &c| {
        (0x30..=0x6F)
            .contains(&c)
            .then(|| (v << 6) | (c - 0x30) as u32)
    })
}

/// Encodes `value` in `width` characters (the low `6 * width` bits).
pub fn encode_value(value: u32, width: usize, out: &mut Vec<u8>) {
    for k in (0..width).rev() {
        out.push(((value >> (6 * k)) & 0x3F) as u8 + 0x30);
    }
}

/// The characters per value of a data command.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Encoding {
    /// `MS`/`GS`: 12-bit values.
    Two,
    /// `MD`/`GD`/`ME`: 18-bit values.
    Three,
    /// Timestamps: 24 bits.
    Four,
}

impl Encoding {
    /// Characters per value.
    pub fn width(self) -> usize {
        match self {
            Encoding::Two => 2,
            Encoding::Three => 3,
            Encoding::Four => 4,
        }
    }
}

/// What a continuous scan command asks for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ScanRequest {
    /// First step measured (`AMIN` for the whole field).
    pub start_step: u32,
    /// Last step measured (`AMAX`).
    pub end_step: u32,
    /// `ME` (ranges and intensities) instead of `MD` (ranges only).
    pub with_intensities: bool,
}

impl ScanRequest {
    /// The command line (without LF): continuous (`00` scans), every step, no skipped scans.
    pub fn command(&self) -> String {
        let name = if self.with_intensities { "ME" } else { "MD" };
        format!("{name}{:04}{:04}01000", self.start_step, self.end_step)
    }

    /// Number of steps (beams) in one scan.
    pub fn beam_count(&self) -> usize {
        (self.end_step.saturating_sub(self.start_step) + 1) as usize
    }
}

/// One decoded block.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Block<'a> {
    /// The echoed command line.
    pub echo: &'a [u8],
    /// The answer's status.
    pub status: Status,
    /// The lines after the status, each without its LF (checksums not yet checked).
    pub lines: Vec<&'a [u8]>,
    /// Whether the status line carried its checksum (SCIP 2.0) or was bare (SCIP 1.1).
    pub status_checked: bool,
}

/// Splits the next complete block (ending in `LF LF`) off the front of `buffer`:
/// `Some(block_len)` including both LFs. A lone LF at the front (a stray empty line) is a
/// block of length 1 whose decode fails, so the caller skips it and resynchronises.
pub fn block_len(buffer: &[u8]) -> Option<usize> {
    if buffer.first() == Some(&b'\n') {
        return Some(1);
    }
    buffer.windows(2).position(|w| w == b"\n\n").map(|i| i + 2)
}

/// Parses a block's lines (from [`block_len`]) and checks the status line's checksum.
pub fn parse_block(block: &[u8]) -> Result<Block<'_>, ScipError> {
    let body = block
        .strip_suffix(b"\n\n")
        .ok_or(ScipError::Malformed("block does not end in an empty line"))?;
    let mut lines = body.split(|&b| b == b'\n');
    let echo = lines.next().ok_or(ScipError::Malformed("no echo"))?;
    let status_line = lines.next().ok_or(ScipError::Malformed("no status line"))?;
    // SCIP 1.1 status lines and some `SCIP2.0` answers carry no checksum: accept two bytes.
    let (status, status_checked) = match status_line {
        [a, b, sum] if checksum(&[*a, *b]) == *sum => (Status([*a, *b]), true),
        [_, _, _] => return Err(ScipError::Checksum { line: 1 }),
        [a, b] => (Status([*a, *b]), false),
        _ => return Err(ScipError::Malformed("status line is not 2 characters")),
    };
    Ok(Block {
        echo,
        status,
        lines: lines.collect(),
        status_checked,
    })
}

/// A line's data after checking its trailing checksum character.
fn checked(line: &[u8], index: usize) -> Result<&[u8], ScipError> {
    let (sum, data) = line
        .split_last()
        .ok_or(ScipError::Malformed("empty line inside a block"))?;
    if checksum(data) != *sum {
        return Err(ScipError::Checksum { line: index });
    }
    Ok(data)
}

/// One scan as the device encoded it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RawScan {
    /// The device's 24-bit millisecond counter at the scan.
    pub timestamp_ms: u32,
    /// Millimetres, one per step; values below `DMIN` are the device's error codes.
    pub ranges_mm: Vec<u32>,
    /// Intensities (`ME` only), one per step.
    pub intensities: Option<Vec<u32>>,
}

/// Decodes the data of a scan block (status `99`) of `request`, checking every line's
/// checksum. A block of any other status is [`ScipError::Status`].
pub fn decode_scan(block: &Block<'_>, request: &ScanRequest) -> Result<RawScan, ScipError> {
    if block.status != Status::SCAN {
        return Err(ScipError::Status(block.status));
    }
    let mut lines = block.lines.iter().enumerate();
    let (_, stamp_line) = lines.next().ok_or(ScipError::Malformed("no timestamp"))?;
    let stamp = checked(stamp_line, 2)?;
    if stamp.len() != 4 {
        return Err(ScipError::Malformed("timestamp is not 4 characters"));
    }
    let timestamp_ms = decode_value(stamp).ok_or(ScipError::Character {
        line: 2,
        byte: stamp
            .iter()
            .copied()
            .find(|c| !(0x30..=0x6F).contains(c))
            .unwrap_or(0),
    })?;
    let beams = request.beam_count();
    let per_step = if request.with_intensities { 6 } else { 3 };
    let mut data = Vec::with_capacity(beams * per_step);
    for (i, line) in lines {
        let chars = checked(line, i + 2)?;
        if chars.len() > DATA_LINE_CHARS {
            return Err(ScipError::Malformed("data line longer than 64 characters"));
        }
        if let Some(&byte) = chars.iter().find(|c| !(0x30..=0x6F).contains(*c)) {
            return Err(ScipError::Character { line: i + 2, byte });
        }
        data.extend_from_slice(chars);
    }
    if data.len() != beams * per_step {
        return Err(ScipError::Malformed(
            "data length does not match the requested steps",
        ));
    }
    // Every character was checked above, so the decodes cannot fail; 0 keeps it total.
    let value = |c: &[u8]| decode_value(c).unwrap_or(0);
    let (ranges_mm, intensities) = if request.with_intensities {
        let (r, i) = data
            .chunks_exact(6)
            .map(|c| (value(&c[..3]), value(&c[3..])))
            .unzip();
        (r, Some(i))
    } else {
        (data.chunks_exact(3).map(value).collect(), None)
    };
    Ok(RawScan {
        timestamp_ms,
        ranges_mm,
        intensities,
    })
}

/// Parses the `KEY:VALUE;sum` lines of a `VV`, `PP` or `II` answer. The checksum covers
/// `KEY:VALUE`; some firmware includes the `;`, so both are accepted.
pub fn decode_info(block: &Block<'_>) -> Result<BTreeMap<String, String>, ScipError> {
    if !block.status.is_success() {
        return Err(ScipError::Status(block.status));
    }
    let mut out = BTreeMap::new();
    for (i, line) in block.lines.iter().enumerate() {
        let (sum, with_semicolon) = line
            .split_last()
            .ok_or(ScipError::Malformed("empty info line"))?;
        let text = with_semicolon
            .strip_suffix(b";")
            .ok_or(ScipError::Malformed("info line without `;`"))?;
        if checksum(text) != *sum && checksum(with_semicolon) != *sum {
            return Err(ScipError::Checksum { line: i + 2 });
        }
        let text = std::str::from_utf8(text)
            .map_err(|_| ScipError::Malformed("info line is not UTF-8"))?;
        let (key, value) = text
            .split_once(':')
            .ok_or(ScipError::Malformed("info line without `:`"))?;
        out.insert(key.to_string(), value.to_string());
    }
    Ok(out)
}

/// Decodes a `TM1` answer: the device's 24-bit millisecond counter.
pub fn decode_time(block: &Block<'_>) -> Result<u32, ScipError> {
    if !block.status.is_success() {
        return Err(ScipError::Status(block.status));
    }
    let line = block
        .lines
        .first()
        .ok_or(ScipError::Malformed("no time line"))?;
    let chars = checked(line, 2)?;
    if chars.len() != 4 {
        return Err(ScipError::Malformed("time is not 4 characters"));
    }
    decode_value(chars).ok_or(ScipError::Malformed("time has a non-SCIP character"))
}

/// The geometry a device reports in its `PP` answer, in SI units.
#[derive(Clone, Debug, PartialEq)]
pub struct Specs {
    /// `MODL`, e.g. `UTM-30LX`.
    pub model: String,
    /// `DMIN`, millimetres: smaller values are error codes.
    pub dmin_mm: u32,
    /// `DMAX`, millimetres.
    pub dmax_mm: u32,
    /// `ARES`: steps in a full turn.
    pub ares: u32,
    /// `AMIN`, `AMAX`: first and last measurable step.
    pub amin: u32,
    pub amax: u32,
    /// `AFRT`: the step pointing forward (angle 0).
    pub afrt: u32,
    /// `SCAN`: motor speed, revolutions per minute.
    pub scan_rpm: u32,
}

impl Specs {
    /// Reads the `PP` keys; a missing or non-numeric key is named in the error.
    pub fn from_info(info: &BTreeMap<String, String>) -> Result<Specs, String> {
        let number = |key: &str| -> Result<u32, String> {
            let text = info.get(key).ok_or(format!("PP lacks {key}"))?;
            // `SCAN` may carry a suffix on some firmware (e.g. "2400(Hz)"): digits only.
            let digits: String = text.chars().take_while(char::is_ascii_digit).collect();
            digits
                .parse()
                .map_err(|_| format!("PP {key} is not a number: {text:?}"))
        };
        let specs = Specs {
            model: info.get("MODL").cloned().unwrap_or_default(),
            dmin_mm: number("DMIN")?,
            dmax_mm: number("DMAX")?,
            ares: number("ARES")?,
            amin: number("AMIN")?,
            amax: number("AMAX")?,
            afrt: number("AFRT")?,
            scan_rpm: number("SCAN")?,
        };
        if specs.ares == 0
            || specs.scan_rpm == 0
            || specs.amax < specs.amin
            || specs.dmax_mm <= specs.dmin_mm
        {
            return Err(format!("PP values are inconsistent: {specs:?}"));
        }
        Ok(specs)
    }

    /// Radians between steps.
    pub fn angle_increment(&self) -> f64 {
        std::f64::consts::TAU / self.ares as f64
    }

    /// Angle of `step`, radians (0 = forward, counter-clockwise positive).
    pub fn step_angle(&self, step: u32) -> f64 {
        (step as f64 - self.afrt as f64) * self.angle_increment()
    }

    /// Seconds per revolution.
    pub fn scan_time(&self) -> f64 {
        60.0 / self.scan_rpm as f64
    }

    /// Seconds between consecutive steps.
    pub fn time_increment(&self) -> f64 {
        self.scan_time() / self.ares as f64
    }

    /// Metres of a decoded range; error codes (below `DMIN`) are NaN (no valid
    /// measurement, ROS REP 117), values beyond `DMAX` +Inf (no return).
    pub fn range_m(&self, mm: u32) -> f32 {
        if mm < self.dmin_mm {
            f32::NAN
        } else if mm > self.dmax_mm {
            f32::INFINITY
        } else {
            (mm as f64 / 1000.0) as f32
        }
    }

    /// The geometry of a full-field scan (`AMIN` to `AMAX`) as the pipeline's sensor model.
    pub fn sensor_model(&self) -> lidarspace_core::sensor::SensorModel {
        lidarspace_core::sensor::SensorModel {
            angle_min: self.step_angle(self.amin),
            angle_increment: self.angle_increment(),
            beam_count: self.full_request(false).beam_count(),
            time_increment: self.time_increment(),
            scan_time: self.scan_time(),
            range_min: self.dmin_mm as f64 / 1000.0,
            range_max: self.dmax_mm as f64 / 1000.0,
        }
    }

    /// The whole field of view.
    pub fn full_request(&self, with_intensities: bool) -> ScanRequest {
        ScanRequest {
            start_step: self.amin,
            end_step: self.amax,
            with_intensities,
        }
    }
}

/// Appends a line and its checksum character and LF (the emulator's and tests' encoder).
pub fn push_checked_line(out: &mut Vec<u8>, data: &[u8]) {
    out.extend_from_slice(data);
    out.push(checksum(data));
    out.push(b'\n');
}

/// Encodes a scan block as a device sends it: echo, `99b`, timestamp, data in lines of
/// 64 characters, empty line.
pub fn encode_scan(request: &ScanRequest, scan: &RawScan) -> Vec<u8> {
    let mut data = Vec::with_capacity(scan.ranges_mm.len() * 6);
    for (i, &r) in scan.ranges_mm.iter().enumerate() {
        encode_value(r, 3, &mut data);
        if let Some(intensities) = &scan.intensities {
            encode_value(intensities.get(i).copied().unwrap_or(0), 3, &mut data);
        }
    }
    let mut out = Vec::with_capacity(data.len() + data.len() / 32 + 40);
    out.extend_from_slice(request.command().as_bytes());
    out.push(b'\n');
    push_checked_line(&mut out, b"99");
    let mut stamp = Vec::with_capacity(4);
    encode_value(scan.timestamp_ms, 4, &mut stamp);
    push_checked_line(&mut out, &stamp);
    for line in data.chunks(DATA_LINE_CHARS) {
        push_checked_line(&mut out, line);
    }
    out.push(b'\n');
    out
}

/// The fuzz target's body (`fuzz/fuzz_targets/scip_decode.rs`): any bytes framed and
/// decoded as a device stream never panic, and every scan that decodes has the requested
/// number of steps and re-encodes to the very block it came from.
pub fn fuzz_scip_decode(data: &[u8]) {
    let with_intensities = data.first().is_some_and(|b| b & 1 == 1);
    let request = ScanRequest {
        start_step: 0,
        end_step: data.get(1).map_or(0, |&b| b as u32 % 64),
        with_intensities,
    };
    let mut rest = data.get(2..).unwrap_or_default();
    while let Some(len) = block_len(rest) {
        let (block, tail) = rest.split_at(len);
        rest = tail;
        let Ok(parsed) = parse_block(block) else {
            continue;
        };
        let _ = decode_info(&parsed);
        let _ = decode_time(&parsed);
        if let Ok(scan) = decode_scan(&parsed, &request) {
            assert_eq!(scan.ranges_mm.len(), request.beam_count());
            assert!(scan.timestamp_ms < TIMESTAMP_MODULUS as u32);
            let full_lines = parsed.lines.get(1..parsed.lines.len().saturating_sub(1));
            if parsed.echo == request.command().as_bytes()
                && parsed.status_checked
                && full_lines.is_some_and(|l| l.iter().all(|l| l.len() == DATA_LINE_CHARS + 1))
            {
                assert_eq!(encode_scan(&request, &scan), block);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checksums_of_the_status_lines_the_protocol_document_shows() {
        assert_eq!(checksum(b"00"), b'P');
        assert_eq!(checksum(b"99"), b'b');
    }

    #[test]
    fn encodings_of_two_three_and_four_characters() {
        // The protocol document's examples: "1Dh" = 5432, "CB" = 1234.
        assert_eq!(decode_value(b"CB"), Some(1234));
        assert_eq!(decode_value(b"1Dh"), Some(5432));
        assert_eq!(decode_value(b"oooo"), Some((1 << 24) - 1));
        assert_eq!(decode_value(b"0p"), None);
        assert_eq!(decode_value(b""), None);
        for (value, width) in [(0, 2), (4095, 2), (262_143, 3), (16_777_215, 4), (5432, 3)] {
            let mut out = Vec::new();
            encode_value(value, width, &mut out);
            assert_eq!(out.len(), width);
            assert_eq!(decode_value(&out), Some(value));
        }
    }

    fn scan(beams: usize, intensities: bool) -> (ScanRequest, RawScan) {
        let request = ScanRequest {
            start_step: 0,
            end_step: beams as u32 - 1,
            with_intensities: intensities,
        };
        let raw = RawScan {
            timestamp_ms: 0xFF_FFF0,
            ranges_mm: (0..beams as u32).map(|i| i * 37 % 60_000).collect(),
            intensities: intensities.then(|| (0..beams as u32).map(|i| i * 11).collect()),
        };
        (request, raw)
    }

    #[test]
    fn a_scan_split_over_many_lines_round_trips() {
        for intensities in [false, true] {
            let (request, raw) = scan(1081, intensities);
            let bytes = encode_scan(&request, &raw);
            // 1081 × 3 characters do not divide by 64: values straddle line ends.
            assert!(bytes.split(|&b| b == b'\n').any(|l| l.len() == 65));
            assert_eq!(block_len(&bytes), Some(bytes.len()));
            let block = parse_block(&bytes).expect("a block");
            assert_eq!(decode_scan(&block, &request), Ok(raw));
        }
    }

    #[test]
    fn a_flipped_byte_in_any_data_line_is_a_checksum_error() {
        let (request, raw) = scan(200, false);
        let bytes = encode_scan(&request, &raw);
        let echo = request.command().len() + 1;
        for at in
            (echo + 4..bytes.len() - 2).filter(|&i| bytes[i] != b'\n' && bytes[i + 1] != b'\n')
        {
            let mut bad = bytes.clone();
            bad[at] = if bad[at] == b'0' { b'1' } else { b'0' };
            let block = parse_block(&bad).expect("framing is intact");
            assert!(
                matches!(
                    decode_scan(&block, &request),
                    Err(ScipError::Checksum { .. })
                ),
                "byte {at}"
            );
        }
    }

    #[test]
    fn error_statuses_and_info_lines() {
        let block = b"MD0000108001000\n0Ee\n\n";
        let parsed = parse_block(block).expect("framed");
        let request = ScanRequest {
            start_step: 0,
            end_step: 1080,
            with_intensities: false,
        };
        assert_eq!(
            decode_scan(&parsed, &request),
            Err(ScipError::Status(Status(*b"0E")))
        );
        assert_eq!(
            parse_block(b"MD\n00Q\n\n").map(|_| ()),
            Err(ScipError::Checksum { line: 1 })
        );

        let mut pp = b"PP\n00P\n".to_vec();
        for line in [
            "MODL:UTM-30LX",
            "DMIN:23",
            "DMAX:60000",
            "ARES:1440",
            "AMIN:0",
            "AMAX:1080",
            "AFRT:540",
            "SCAN:2400",
        ] {
            pp.extend_from_slice(line.as_bytes());
            pp.push(b';');
            pp.push(checksum(line.as_bytes()));
            pp.push(b'\n');
        }
        pp.push(b'\n');
        let info = decode_info(&parse_block(&pp).expect("framed")).expect("info");
        let specs = Specs::from_info(&info).expect("specs");
        assert_eq!(specs.full_request(false).beam_count(), 1081);
        assert!((specs.step_angle(specs.amin) + 135f64.to_radians()).abs() < 1e-12);
        assert!((specs.scan_time() - 0.025).abs() < 1e-12);
        assert!(specs.range_m(5).is_nan());
        assert_eq!(specs.range_m(1234), 1.234);
        assert!(specs.range_m(60_001).is_infinite());
    }

    #[test]
    fn a_stray_empty_line_is_skipped_as_its_own_block() {
        assert_eq!(block_len(b"\nMD\n00P\n\n"), Some(1));
        assert!(parse_block(b"\n").is_err());
        assert_eq!(block_len(b"MD\n00P\n"), None);
    }
}
