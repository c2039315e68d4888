//! SICK CoLa-A and CoLa-B: the pure codec (no I/O) of what the gateway exchanges with TiM5xx,
//! TiM7xx and LMS1xx scanners: framing, the `DeviceIdent` and `LMPscancfg` answers, and
//! the `LMDscandata` scan telegram.
//!
//! CoLa-A (TCP 2111) frames ASCII between STX (`02`) and ETX (`03`), with no checksum.
//! Fields are separated by one space; numbers are hexadecimal without leading zeros, or
//! decimal with a `+`/`-` sign; a real is the hexadecimal of its IEEE-754 bits; strings are
//! bare. CoLa-B (TCP 2112) frames `02 02 02 02`, a big-endian `u32` payload length, the
//! payload and one XOR checksum byte over the payload; after the command name and one space,
//! fields are big-endian binary of their type's width and strings are raw bytes.
//!
//! An `LMDscandata` telegram carries, in order: version, device number, serial number,
//! device status, telegram and scan counters, the device's microsecond clock at the scan's
//! first beam ("time since start-up") and when the scan was handed to the interface ("time of
//! transmission"), I/O states, the scan and measurement frequencies, encoders, the 16-bit
//! channels (`DIST1`, sometimes `RSSI1`: content name, scale factor, scale offset, start
//! angle and angular step in 1/10 000°, values) and the 8-bit channels (`RSSI1`). What
//! follows (position, name, comment, time, event) is not needed and not read.

/// Largest telegram the framer holds before giving up on it (an LMS1xx scan of 1081 beams
/// with RSSI in CoLa-A is about 11 KB).
pub const MAX_TELEGRAM_BYTES: usize = 256 * 1024;
/// Most values one channel may carry (LMS1xx: 1141).
pub const MAX_CHANNEL_VALUES: usize = 10_000;
/// The microsecond clock's modulus (it wraps every 71.6 minutes).
pub const CLOCK_MODULUS: u64 = 1 << 32;

const STX: u8 = 0x02;
const ETX: u8 = 0x03;
const BINARY_START: [u8; 4] = [STX; 4];

/// The two encodings of the same telegrams.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dialect {
    /// CoLa-A: ASCII between STX and ETX.
    Ascii,
    /// CoLa-B: binary, length-prefixed, XOR checksum.
    Binary,
}

/// Why a frame or telegram could not be decoded.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum ColaError {
    /// CoLa-B: the checksum byte is not the XOR of the payload.
    #[error("checksum mismatch")]
    Checksum,
    /// A frame longer than [`MAX_TELEGRAM_BYTES`].
    #[error("a frame longer than {MAX_TELEGRAM_BYTES} bytes")]
    TooLong,
    /// Bytes outside a frame, or a frame cut short by the next one's start.
    #[error("framing lost: {0}")]
    Framing(&'static str),
    /// A field is missing or not of its type (the field's name).
    #[error("field {0} is missing or malformed")]
    Field(&'static str),
    /// A telegram other than the one expected.
    #[error("expected {expected}, got {got:?}")]
    Unexpected { expected: &'static str, got: String },
    /// The device answered `sFA` with this error code.
    #[error("the device answered error {0}")]
    Device(u16),
    /// The scan telegram's device status is not "ok".
    #[error("device status {0:#06x}")]
    Status(u16),
}

/// What the front of a receive buffer holds.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Framed {
    /// Not a whole frame yet.
    Incomplete,
    /// The first `consumed` bytes are no telegram: drop them (`error` says why, when it
    /// is a fault rather than idle noise).
    Skip {
        consumed: usize,
        error: Option<ColaError>,
    },
    /// A whole frame of `consumed` bytes whose payload is `buffer[payload]`.
    Telegram {
        consumed: usize,
        payload: std::ops::Range<usize>,
    },
}

/// Splits the next frame off the front of `buffer`.
pub fn split_frame(dialect: Dialect, buffer: &[u8]) -> Framed {
    match dialect {
        Dialect::Ascii => split_ascii(buffer),
        Dialect::Binary => split_binary(buffer),
    }
}

fn split_ascii(buffer: &[u8]) -> Framed {
    let Some(start) = buffer.iter().position(|&b| b == STX) else {
        return if buffer.is_empty() {
            Framed::Incomplete
        } else {
            Framed::Skip {
                consumed: buffer.len(),
                error: Some(ColaError::Framing("bytes before STX")),
            }
        };
    };
    if start > 0 {
        return Framed::Skip {
            consumed: start,
            error: Some(ColaError::Framing("bytes before STX")),
        };
    }
    match buffer[1..].iter().position(|&b| b == ETX || b == STX) {
        Some(i) if buffer[1 + i] == ETX => Framed::Telegram {
            consumed: i + 2,
            payload: 1..1 + i,
        },
        Some(i) => Framed::Skip {
            consumed: 1 + i,
            error: Some(ColaError::Framing("STX inside a telegram")),
        },
        None if buffer.len() > MAX_TELEGRAM_BYTES => Framed::Skip {
            consumed: buffer.len(),
            error: Some(ColaError::TooLong),
        },
        None => Framed::Incomplete,
    }
}

fn split_binary(buffer: &[u8]) -> Framed {
    if !buffer.starts_with(&BINARY_START) {
        // A prefix of the start sequence may still be completed by the next read.
        if BINARY_START.starts_with(buffer) {
            return Framed::Incomplete;
        }
        let next = (1..buffer.len())
            .find(|&i| {
                let rest = &buffer[i..];
                rest.starts_with(&BINARY_START) || BINARY_START.starts_with(rest)
            })
            .unwrap_or(buffer.len());
        return Framed::Skip {
            consumed: next,
            error: Some(ColaError::Framing("bytes outside a frame")),
        };
    }
    let Some(len) = buffer.get(4..8) else {
        return Framed::Incomplete;
    };
    let len = u32::from_be_bytes([len[0], len[1], len[2], len[3]]) as usize;
    if len > MAX_TELEGRAM_BYTES {
        // Most likely a stray STX before a real frame: resynchronise one byte on.
        return Framed::Skip {
            consumed: 1,
            error: Some(ColaError::TooLong),
        };
    }
    let total = 8 + len + 1;
    if buffer.len() < total {
        return Framed::Incomplete;
    }
    let payload = 8..8 + len;
    if xor(&buffer[payload.clone()]) != buffer[total - 1] {
        return Framed::Skip {
            consumed: total,
            error: Some(ColaError::Checksum),
        };
    }
    Framed::Telegram {
        consumed: total,
        payload,
    }
}

fn xor(bytes: &[u8]) -> u8 {
    bytes.iter().fold(0, |x, &b| x ^ b)
}

/// Frames a payload (a command or, in the emulator, an answer).
pub fn frame(dialect: Dialect, payload: &[u8]) -> Vec<u8> {
    match dialect {
        Dialect::Ascii => [&[STX], payload, &[ETX]].concat(),
        Dialect::Binary => {
            let mut out = Vec::with_capacity(payload.len() + 9);
            out.extend_from_slice(&BINARY_START);
            out.extend_from_slice(&(payload.len() as u32).to_be_bytes());
            out.extend_from_slice(payload);
            out.push(xor(payload));
            out
        }
    }
}

/// Builds a telegram's payload field by field in either dialect.
pub struct Writer {
    dialect: Dialect,
    out: Vec<u8>,
    /// Fields written so far.
    fields: usize,
}

impl Writer {
    /// Starts a telegram of `kind` (`sRN`, `sEN`, `sRA`, `sSN`, ...) and command `name`.
    pub fn new(dialect: Dialect, kind: &str, name: &str) -> Writer {
        Writer {
            dialect,
            out: format!("{kind} {name}").into_bytes(),
            fields: 0,
        }
    }

    fn separate(&mut self) {
        // CoLa-A separates every field; CoLa-B has one space after the name, then binary.
        if self.dialect == Dialect::Ascii || self.fields == 0 {
            self.out.push(b' ');
        }
        self.fields += 1;
    }

    /// An unsigned field of `width` bytes.
    pub fn uint(mut self, value: u32, width: usize) -> Writer {
        self.separate();
        match self.dialect {
            Dialect::Ascii => self.out.extend_from_slice(format!("{value:X}").as_bytes()),
            Dialect::Binary => self
                .out
                .extend_from_slice(&value.to_be_bytes()[4 - width.min(4)..]),
        }
        self
    }

    /// A signed 32-bit field (CoLa-A: the hexadecimal of its two's complement).
    pub fn int32(self, value: i32) -> Writer {
        self.uint(value as u32, 4)
    }

    /// An IEEE-754 single.
    pub fn real(self, value: f32) -> Writer {
        self.uint(value.to_bits(), 4)
    }

    /// A fixed-length string (`DIST1`).
    pub fn string(mut self, value: &str) -> Writer {
        self.separate();
        self.out.extend_from_slice(value.as_bytes());
        self
    }

    /// A string with a 16-bit length before it.
    pub fn flex_string(self, value: &str) -> Writer {
        self.uint(value.len() as u32, 2).string(value)
    }

    /// The payload.
    pub fn finish(self) -> Vec<u8> {
        self.out
    }

    /// The framed telegram.
    pub fn framed(self) -> Vec<u8> {
        let dialect = self.dialect;
        frame(dialect, &self.finish())
    }
}

/// Reads a telegram's fields in either dialect.
pub struct Reader<'a> {
    dialect: Dialect,
    rest: &'a [u8],
}

impl<'a> Reader<'a> {
    /// Splits `payload` into its kind (`sRA`), command name (`LMDscandata`) and fields.
    pub fn new(
        dialect: Dialect,
        payload: &'a [u8],
    ) -> Result<(&'a str, &'a str, Reader<'a>), ColaError> {
        let (kind, rest) = split_token(payload);
        let (name, rest) = split_token(rest);
        let text = |b: &'a [u8]| std::str::from_utf8(b).map_err(|_| ColaError::Field("command"));
        Ok((text(kind)?, text(name)?, Reader { dialect, rest }))
    }

    /// The next ASCII token.
    fn token(&mut self, field: &'static str) -> Result<&'a [u8], ColaError> {
        let (token, rest) = split_token(self.rest);
        if token.is_empty() {
            return Err(ColaError::Field(field));
        }
        self.rest = rest;
        Ok(token)
    }

    /// `n` raw bytes.
    fn bytes(&mut self, n: usize, field: &'static str) -> Result<&'a [u8], ColaError> {
        if self.rest.len() < n {
            return Err(ColaError::Field(field));
        }
        let (head, rest) = self.rest.split_at(n);
        self.rest = rest;
        Ok(head)
    }

    /// An unsigned field of `width` bytes (1, 2 or 4).
    pub fn uint(&mut self, width: usize, field: &'static str) -> Result<u32, ColaError> {
        match self.dialect {
            Dialect::Ascii => {
                let token = self.token(field)?;
                let value = parse_ascii_number(token).ok_or(ColaError::Field(field))?;
                let max = if width >= 4 {
                    u32::MAX as i64
                } else {
                    (1i64 << (8 * width)) - 1
                };
                // A negative decimal is the two's complement of its width.
                let value = if value < 0 { value + max + 1 } else { value };
                u32::try_from(value)
                    .ok()
                    .filter(|&v| v as i64 <= max)
                    .ok_or(ColaError::Field(field))
            }
            Dialect::Binary => {
                let b = self.bytes(width, field)?;
                Ok(b.iter().fold(0u32, |v, &x| (v << 8) | x as u32))
            }
        }
    }

    /// A signed 32-bit field.
    pub fn int32(&mut self, field: &'static str) -> Result<i32, ColaError> {
        self.uint(4, field).map(|v| v as i32)
    }

    /// An IEEE-754 single.
    pub fn real(&mut self, field: &'static str) -> Result<f32, ColaError> {
        self.uint(4, field).map(f32::from_bits)
    }

    /// A fixed-length string of `len` bytes.
    pub fn string(&mut self, len: usize, field: &'static str) -> Result<&'a [u8], ColaError> {
        match self.dialect {
            Dialect::Ascii => self
                .token(field)
                .and_then(|t| (t.len() == len).then_some(t).ok_or(ColaError::Field(field))),
            Dialect::Binary => self.bytes(len, field),
        }
    }

    /// A string with a 16-bit length before it (CoLa-A: the length token, a space, then
    /// exactly that many bytes, which may hold spaces).
    pub fn flex_string(&mut self, field: &'static str) -> Result<&'a [u8], ColaError> {
        let len = self.uint(2, field)? as usize;
        match self.dialect {
            Dialect::Ascii => {
                let s = self.bytes(len, field)?;
                self.rest = self.rest.strip_prefix(b" ").unwrap_or(self.rest);
                Ok(s)
            }
            Dialect::Binary => self.bytes(len, field),
        }
    }
}

/// The token before the first space and what follows that space.
fn split_token(bytes: &[u8]) -> (&[u8], &[u8]) {
    match bytes.iter().position(|&b| b == b' ') {
        Some(i) => (&bytes[..i], &bytes[i + 1..]),
        None => (bytes, &[]),
    }
}

/// CoLa-A numbers: hexadecimal, or decimal after `+`/`-`.
fn parse_ascii_number(token: &[u8]) -> Option<i64> {
    let text = std::str::from_utf8(token).ok()?;
    let value = match text.as_bytes().first()? {
        b'+' | b'-' => text.parse::<i64>().ok()?,
        _ if text.len() <= 8 => i64::from_str_radix(text, 16).ok()?,
        _ => return None,
    };
    (value >= i32::MIN as i64 && value <= u32::MAX as i64).then_some(value)
}

/// A command to the device: `sRN LMPscancfg`, `sEN LMDscandata 1`, ...
pub fn command(dialect: Dialect, kind: &str, name: &str, args: &[(u32, usize)]) -> Vec<u8> {
    args.iter()
        .fold(Writer::new(dialect, kind, name), |w, &(v, width)| {
            w.uint(v, width)
        })
        .framed()
}

/// Checks a telegram is `kind name` (an `sFA` error answer becomes [`ColaError::Device`]).
pub fn expect<'a>(
    dialect: Dialect,
    payload: &'a [u8],
    kind: &'static str,
    name: &'static str,
) -> Result<Reader<'a>, ColaError> {
    if let Some(code) = payload.strip_prefix(b"sFA") {
        let code = code.strip_prefix(b" ").unwrap_or(code);
        let code = match dialect {
            Dialect::Ascii => parse_ascii_number(split_token(code).0).unwrap_or(0),
            Dialect::Binary => code.iter().take(2).fold(0i64, |v, &x| (v << 8) | x as i64),
        };
        return Err(ColaError::Device(code.clamp(0, u16::MAX as i64) as u16));
    }
    let (k, n, fields) = Reader::new(dialect, payload)?;
    if k != kind || n != name {
        return Err(ColaError::Unexpected {
            expected: name,
            got: format!("{k} {n}"),
        });
    }
    Ok(fields)
}

/// The device's identity (`sRN DeviceIdent`): its name and firmware version.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DeviceIdent {
    pub name: String,
    pub version: String,
}

pub fn decode_ident(dialect: Dialect, payload: &[u8]) -> Result<DeviceIdent, ColaError> {
    let mut r = expect(dialect, payload, "sRA", "DeviceIdent")?;
    let text = |b: &[u8]| String::from_utf8_lossy(b).trim().to_string();
    let name = text(r.flex_string("name")?);
    let version = text(r.flex_string("version")?);
    Ok(DeviceIdent { name, version })
}

/// The answer to `sRN LMPscancfg`: scan frequency and the first sector's geometry.
#[derive(Clone, Debug, PartialEq)]
pub struct ScanConfig {
    /// Scans per second × 100.
    pub frequency_centi_hz: u32,
    /// Angular resolution, 1/10 000°.
    pub resolution: u32,
    /// First and last beam's angles in the device's frame, 1/10 000°.
    pub start_angle: i32,
    pub stop_angle: i32,
}

pub fn decode_scan_config(dialect: Dialect, payload: &[u8]) -> Result<ScanConfig, ColaError> {
    let mut r = expect(dialect, payload, "sRA", "LMPscancfg")?;
    let frequency_centi_hz = r.uint(4, "scan frequency")?;
    let sectors = r.uint(2, "sectors")?;
    if sectors == 0 {
        return Err(ColaError::Field("sectors"));
    }
    Ok(ScanConfig {
        frequency_centi_hz,
        resolution: r.uint(4, "angular resolution")?,
        start_angle: r.int32("start angle")?,
        stop_angle: r.int32("stop angle")?,
    })
}

pub fn encode_scan_config(dialect: Dialect, config: &ScanConfig) -> Vec<u8> {
    Writer::new(dialect, "sRA", "LMPscancfg")
        .uint(config.frequency_centi_hz, 4)
        .uint(1, 2)
        .uint(config.resolution, 4)
        .int32(config.start_angle)
        .int32(config.stop_angle)
        .framed()
}

/// One output channel of a scan telegram.
#[derive(Clone, Debug, PartialEq)]
pub struct Channel {
    /// `DIST1`, `RSSI1`, ...
    pub content: String,
    /// Value × `scale` + `offset` is millimetres (`DIST`) or digits (`RSSI`).
    pub scale: f32,
    pub offset: f32,
    /// The first value's angle in the device's frame, 1/10 000°.
    pub start_angle: i32,
    /// Angle between values, 1/10 000°.
    pub step: u32,
    pub values: Vec<u32>,
}

/// One `LMDscandata` telegram.
#[derive(Clone, Debug, PartialEq)]
pub struct ScanTelegram {
    /// Telegrams handed to the interface (wraps at 2^16).
    pub telegram_counter: u16,
    /// Scans measured (wraps at 2^16).
    pub scan_counter: u16,
    /// The device's microsecond clock at the scan's first beam.
    pub scan_start_us: u32,
    /// The device's microsecond clock when the scan was handed to the interface.
    pub transmission_us: u32,
    /// Scans per second × 100.
    pub scan_frequency_centi_hz: u32,
    /// Beams per second ÷ 100.
    pub measurement_frequency_hecto_hz: u32,
    /// The `DIST1` channel.
    pub distances: Channel,
    /// The `RSSI1` channel, 16- or 8-bit, when the device sends it.
    pub intensities: Option<Channel>,
}

/// Reads one channel whose values are `width` bytes.
fn read_channel(r: &mut Reader<'_>, width: usize) -> Result<Channel, ColaError> {
    let content = String::from_utf8_lossy(r.string(5, "channel content")?).into_owned();
    let scale = r.real("scale factor")?;
    let offset = r.real("scale offset")?;
    let start_angle = r.int32("start angle")?;
    let step = r.uint(2, "angular step")?;
    let count = r.uint(2, "amount of data")? as usize;
    if count > MAX_CHANNEL_VALUES {
        return Err(ColaError::Field("amount of data"));
    }
    let values = (0..count)
        .map(|_| r.uint(width, "data"))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Channel {
        content,
        scale,
        offset,
        start_angle,
        step,
        values,
    })
}

/// Decodes an `sSN LMDscandata` (streamed) or `sRA LMDscandata` (polled) telegram.
pub fn decode_scan(dialect: Dialect, payload: &[u8]) -> Result<ScanTelegram, ColaError> {
    let mut r = match expect(dialect, payload, "sSN", "LMDscandata") {
        Err(ColaError::Unexpected { .. }) => expect(dialect, payload, "sRA", "LMDscandata")?,
        other => other?,
    };
    r.uint(2, "version")?;
    r.uint(2, "device number")?;
    r.uint(4, "serial number")?;
    let status = (r.uint(1, "device status")? << 8) | r.uint(1, "device status")?;
    let telegram_counter = r.uint(2, "telegram counter")? as u16;
    let scan_counter = r.uint(2, "scan counter")? as u16;
    let scan_start_us = r.uint(4, "time since start-up")?;
    let transmission_us = r.uint(4, "time of transmission")?;
    for field in ["inputs", "inputs", "outputs", "outputs"] {
        r.uint(1, field)?;
    }
    r.uint(2, "layer angle")?;
    let scan_frequency_centi_hz = r.uint(4, "scan frequency")?;
    let measurement_frequency_hecto_hz = r.uint(4, "measurement frequency")?;
    let encoders = r.uint(2, "amount of encoder")?;
    for _ in 0..encoders.min(3) {
        r.uint(4, "encoder position")?;
        r.uint(2, "encoder speed")?;
    }
    if status != 0 {
        return Err(ColaError::Status(status as u16));
    }
    let mut distances = None;
    let mut intensities = None;
    for width in [2, 1] {
        let channels = r.uint(2, "amount of channels")?;
        if channels > 8 {
            return Err(ColaError::Field("amount of channels"));
        }
        for _ in 0..channels {
            let channel = read_channel(&mut r, width)?;
            match channel.content.as_str() {
                "DIST1" if distances.is_none() => distances = Some(channel),
                "RSSI1" if intensities.is_none() => intensities = Some(channel),
                _ => {}
            }
        }
    }
    let distances = distances.ok_or(ColaError::Field("DIST1 channel"))?;
    if intensities
        .as_ref()
        .is_some_and(|i| i.values.len() != distances.values.len())
    {
        return Err(ColaError::Field("RSSI1 channel"));
    }
    Ok(ScanTelegram {
        telegram_counter,
        scan_counter,
        scan_start_us,
        transmission_us,
        scan_frequency_centi_hz,
        measurement_frequency_hecto_hz,
        distances,
        intensities,
    })
}

fn write_channel(w: Writer, channel: &Channel, width: usize) -> Writer {
    let w = w
        .string(&channel.content)
        .real(channel.scale)
        .real(channel.offset)
        .int32(channel.start_angle)
        .uint(channel.step, 2)
        .uint(channel.values.len() as u32, 2);
    channel.values.iter().fold(w, |w, &v| w.uint(v, width))
}

/// Encodes a streamed scan telegram as a device sends it (16-bit `DIST1`, 8-bit `RSSI1`),
/// framed.
pub fn encode_scan(dialect: Dialect, scan: &ScanTelegram) -> Vec<u8> {
    let w = Writer::new(dialect, "sSN", "LMDscandata")
        .uint(1, 2)
        .uint(1, 2)
        .uint(0x00C0_FFEE, 4)
        .uint(0, 1)
        .uint(0, 1)
        .uint(scan.telegram_counter as u32, 2)
        .uint(scan.scan_counter as u32, 2)
        .uint(scan.scan_start_us, 4)
        .uint(scan.transmission_us, 4)
        .uint(0, 1)
        .uint(0, 1)
        .uint(0, 1)
        .uint(0, 1)
        .uint(0, 2)
        .uint(scan.scan_frequency_centi_hz, 4)
        .uint(scan.measurement_frequency_hecto_hz, 4)
        .uint(0, 2)
        .uint(1, 2);
    let w = write_channel(w, &scan.distances, 2);
    let w = match &scan.intensities {
        Some(rssi) => write_channel(w.uint(1, 2), rssi, 1),
        None => w.uint(0, 2),
    };
    // Position, name, comment, time, event info: none.
    (0..5).fold(w, |w, _| w.uint(0, 2)).framed()
}

/// The fuzz target's body (`fuzz/fuzz_targets/cola_decode.rs`): any bytes framed and decoded
/// as a device stream, in the dialect the first byte picks, never panic; a scan that
/// decodes re-encodes and decodes to itself.
pub fn fuzz_cola_decode(data: &[u8]) {
    let dialect = if data.first().is_some_and(|b| b & 1 == 1) {
        Dialect::Binary
    } else {
        Dialect::Ascii
    };
    let mut rest = data.get(1..).unwrap_or_default();
    loop {
        match split_frame(dialect, rest) {
            Framed::Incomplete => return,
            Framed::Skip { consumed, .. } => {
                assert!(consumed > 0 && consumed <= rest.len());
                rest = &rest[consumed..];
            }
            Framed::Telegram { consumed, payload } => {
                let body = &rest[payload];
                let _ = decode_ident(dialect, body);
                let _ = decode_scan_config(dialect, body);
                if let Ok(scan) = decode_scan(dialect, body)
                    && scan.distances.values.iter().all(|&v| v <= 0xFFFF)
                    && scan
                        .intensities
                        .as_ref()
                        .is_none_or(|i| i.values.iter().all(|&v| v <= 0xFF) && i.content.len() == 5)
                    && scan.distances.content.len() == 5
                {
                    let again = encode_scan(dialect, &scan);
                    let Framed::Telegram { payload, .. } = split_frame(dialect, &again) else {
                        panic!("an encoded scan frames");
                    };
                    let decoded = decode_scan(dialect, &again[payload]).expect("re-decodes");
                    assert_eq!(decoded.distances.values, scan.distances.values);
                    assert_eq!(decoded.scan_start_us, scan.scan_start_us);
                }
                rest = &rest[consumed..];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_documented_start_command_frames_in_both_dialects() {
        // The operating instructions' examples of `sEN LMDscandata 1`.
        assert_eq!(
            command(Dialect::Ascii, "sEN", "LMDscandata", &[(1, 1)]),
            b"\x02sEN LMDscandata 1\x03"
        );
        let binary = command(Dialect::Binary, "sEN", "LMDscandata", &[(1, 1)]);
        let mut expected = vec![2, 2, 2, 2, 0, 0, 0, 0x11];
        expected.extend_from_slice(b"sEN LMDscandata ");
        expected.extend_from_slice(&[0x01, 0x33]);
        assert_eq!(binary, expected);
        // The polled request without arguments: `sRN LMDscandata`, checksum 05.
        let poll = command(Dialect::Binary, "sRN", "LMDscandata", &[]);
        assert_eq!(poll.last(), Some(&0x05));
        assert_eq!(&poll[4..8], &[0, 0, 0, 0x0F]);
    }

    #[test]
    fn a_documented_ascii_scan_config_decodes() {
        // 50 Hz, one sector of 0.5° from -45° to 225°.
        let payload = b"sRA LMPscancfg 1388 1 1388 FFF92230 225510";
        let config = decode_scan_config(Dialect::Ascii, payload).expect("decodes");
        assert_eq!(
            config,
            ScanConfig {
                frequency_centi_hz: 5000,
                resolution: 5000,
                start_angle: -450_000,
                stop_angle: 2_250_000,
            }
        );
        for dialect in [Dialect::Ascii, Dialect::Binary] {
            let framed = encode_scan_config(dialect, &config);
            let Framed::Telegram { payload, consumed } = split_frame(dialect, &framed) else {
                panic!("frames")
            };
            assert_eq!(consumed, framed.len());
            assert_eq!(
                decode_scan_config(dialect, &framed[payload]),
                Ok(config.clone())
            );
        }
        assert_eq!(
            decode_scan_config(Dialect::Ascii, b"sFA 2").map(|_| ()),
            Err(ColaError::Device(2))
        );
    }

    fn telegram(beams: usize, rssi: bool) -> ScanTelegram {
        ScanTelegram {
            telegram_counter: 0xFFFF,
            scan_counter: 7,
            scan_start_us: 0xFFFF_FF00,
            transmission_us: 0x0000_1234,
            scan_frequency_centi_hz: 2500,
            measurement_frequency_hecto_hz: 270,
            distances: Channel {
                content: "DIST1".into(),
                scale: 1.0,
                offset: 0.0,
                start_angle: -450_000,
                step: 2500,
                values: (0..beams as u32).map(|i| i * 61 % 65_536).collect(),
            },
            intensities: rssi.then(|| Channel {
                content: "RSSI1".into(),
                scale: 1.0,
                offset: 0.0,
                start_angle: -450_000,
                step: 2500,
                values: (0..beams as u32).map(|i| i % 256).collect(),
            }),
        }
    }

    #[test]
    fn scans_round_trip_in_both_dialects_and_split_anywhere() {
        for dialect in [Dialect::Ascii, Dialect::Binary] {
            for rssi in [false, true] {
                let scan = telegram(1081, rssi);
                let framed = encode_scan(dialect, &scan);
                for cut in [1, 3, 7, framed.len() / 2, framed.len() - 1] {
                    assert_eq!(split_frame(dialect, &framed[..cut]), Framed::Incomplete);
                }
                let Framed::Telegram { payload, consumed } = split_frame(dialect, &framed) else {
                    panic!("frames")
                };
                assert_eq!(consumed, framed.len());
                assert_eq!(decode_scan(dialect, &framed[payload]), Ok(scan));
            }
        }
    }

    #[test]
    fn a_flipped_binary_byte_fails_the_checksum_and_noise_is_skipped() {
        let framed = encode_scan(Dialect::Binary, &telegram(100, false));
        for at in 8..framed.len() - 1 {
            let mut bad = framed.clone();
            bad[at] ^= 0x10;
            assert_eq!(
                split_frame(Dialect::Binary, &bad),
                Framed::Skip {
                    consumed: framed.len(),
                    error: Some(ColaError::Checksum)
                },
                "byte {at}"
            );
        }
        let noisy = [b"xy\x02".as_slice(), &framed].concat();
        assert_eq!(
            split_frame(Dialect::Binary, &noisy),
            Framed::Skip {
                consumed: 2,
                error: Some(ColaError::Framing("bytes outside a frame"))
            }
        );
        let ascii = [b"junk".as_slice(), b"\x02sRA LMDsc", b"\x02sFA 5\x03"].concat();
        assert!(matches!(
            split_frame(Dialect::Ascii, &ascii),
            Framed::Skip { consumed: 4, .. }
        ));
        assert!(matches!(
            split_frame(Dialect::Ascii, &ascii[4..]),
            Framed::Skip {
                consumed: 10,
                error: Some(ColaError::Framing(_))
            }
        ));
    }

    #[test]
    fn a_bad_device_status_or_a_non_hex_field_is_an_error() {
        let framed = encode_scan(Dialect::Ascii, &telegram(10, false));
        let text = String::from_utf8(framed[1..framed.len() - 1].to_vec()).expect("ascii");
        let bad_status = text.replacen("C0FFEE 0 0", "C0FFEE 0 1", 1);
        assert_eq!(
            decode_scan(Dialect::Ascii, bad_status.as_bytes()),
            Err(ColaError::Status(1))
        );
        // The last distance comes before the 8-bit channel count and five empty trailers.
        let mut tokens: Vec<&str> = text.split(' ').collect();
        let last_value = tokens.len() - 7;
        tokens[last_value] = "1Z";
        assert_eq!(
            decode_scan(Dialect::Ascii, tokens.join(" ").as_bytes()),
            Err(ColaError::Field("data"))
        );
        let ident = b"sRA DeviceIdent 8 LMS1xx_1 A V1.55 18.5";
        assert_eq!(
            decode_ident(Dialect::Ascii, ident),
            Ok(DeviceIdent {
                name: "LMS1xx_1".into(),
                version: "V1.55 18.5".into()
            })
        );
    }
}
