//! A compact, lossless codec for a scan's ranges and intensities, for the journal.
//!
//! Real sensors report whole millimetres (SCIP, CoLa), so most ranges are
//! `k / 1000` for an integer `k`: stored as zig-zag varint deltas of `k` from
//! beam to beam (neighbouring beams mostly see the same surface: deltas of a
//! few millimetres, one or two bytes), then compressed with zstd. Values that
//! are not exact multiples of the quantum (NaN, ±Inf, −0.0, anything with
//! finer digits) are kept as exceptions, the common non-finite ones as a code,
//! the rest as their raw `f32` bits; a scan with more exceptions than pays is
//! stored as raw `f32` instead. Either way every value decodes to the very
//! `f32` bits it was encoded from.
//!
//! "Exact" means bit for bit: `v` is stored as `k` only when `k as f32 /
//! scale as f32` gives back `v`'s bits. That division is correctly rounded for
//! `|k| < 2²⁴`, so it is the `f32` nearest `k / scale`: what parsing the
//! decimal `"1.234"` gives, and what a gateway dividing whole millimetres gives.
//!
//! The first byte names the layout, so bytes of every [`Codec`] (the candidates
//! measured by `benches/codec.rs`) decode with the one [`decode`].
//! Layout after the tag: raw = the `f32`s little-endian; quantised = varint
//! count, varint scale, varint exception count, exceptions (varint gap from the
//! previous exception's index, varint code, 4 raw bytes for code [`RAW`]), then
//! one zig-zag varint delta per value (0 at exceptions). The zstd layouts are
//! the same bodies in one zstd frame.

use std::cell::RefCell;

/// Most values one encoded block may hold (the sensor model's beam limit).
pub const MAX_VALUES: usize = 1_000_000;

/// Millimetres per metre: the quantum of ranges.
pub const RANGE_SCALE: u32 = 1000;
/// Intensities are whole counts.
pub const INTENSITY_SCALE: u32 = 1;

/// The candidate layouts (all decodable; [`encode_ranges`] uses [`Codec::DEFAULT`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Codec {
    /// The `f32`s as they are.
    Raw,
    /// The `f32`s in a zstd frame of this level.
    RawZstd(i32),
    /// Quantised varint deltas with exceptions.
    Quantised,
    /// Quantised varint deltas with exceptions, in a zstd frame of this level.
    QuantisedZstd(i32),
    /// Quantised deltas with exceptions, Rice-coded (one parameter per block).
    QuantisedRice,
}

impl Codec {
    /// The journal's layout, chosen by `benches/codec.rs`: on millimetre
    /// simulator scans 999 bytes per 1081-beam scan (raw 4324, varint alone
    /// 1172, raw f32 in zstd 3407); zstd levels 3 to 19 are no smaller by
    /// more than 3 % (CARMEN logs) and up to 5 times slower to encode.
    pub const DEFAULT: Codec = Codec::QuantisedZstd(1);
}

const TAG_RAW: u8 = 1;
const TAG_RAW_ZSTD: u8 = 2;
const TAG_QUANTISED: u8 = 3;
const TAG_QUANTISED_ZSTD: u8 = 4;
const TAG_QUANTISED_RICE: u8 = 5;

/// A Rice code's quotient from this on is an escape: this many one bits, then
/// the zig-zagged delta in [`ESCAPE_BITS`] bits.
const ESCAPE_Q: u64 = 16;
/// Zig-zagged deltas of quanta below 2²⁴ are below 2²⁶.
const ESCAPE_BITS: u32 = 26;
/// Largest Rice parameter (deltas need no more bits than an escape's).
const MAX_RICE_K: u32 = ESCAPE_BITS;

/// Exception codes.
const CANONICAL_NAN: u64 = 0;
const POS_INF: u64 = 1;
const NEG_INF: u64 = 2;
/// Followed by the value's 4 raw bytes.
const RAW: u64 = 3;

/// `|k|` below this divides exactly-rounded in `f32`.
const K_LIMIT: f64 = 16_777_216.0;

/// Why bytes did not decode. Decoding never panics and never allocates more
/// than [`MAX_VALUES`] values.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum CodecError {
    /// Empty, or a layout tag this build does not know.
    #[error("unknown encoding (tag {0:?})")]
    UnknownTag(Option<u8>),
    /// More values than [`MAX_VALUES`].
    #[error("more than {MAX_VALUES} values")]
    TooLong,
    /// Truncated or inconsistent bytes.
    #[error("corrupt encoded values: {0}")]
    Corrupt(&'static str),
}

/// Ranges (metres) in the default layout, whole millimetres compact.
pub fn encode_ranges(ranges: &[f32]) -> Vec<u8> {
    encode(ranges, RANGE_SCALE, Codec::DEFAULT)
}

/// Intensities in the default layout, whole counts compact.
pub fn encode_intensities(intensities: &[f32]) -> Vec<u8> {
    encode(intensities, INTENSITY_SCALE, Codec::DEFAULT)
}

/// `values` in `codec`'s layout, integer multiples of `1 / scale` compact
/// (`scale` ≥ 1; a quantised layout that would be larger than raw falls back to raw).
pub fn encode(values: &[f32], scale: u32, codec: Codec) -> Vec<u8> {
    let scale = scale.max(1);
    let (body, quantised) = match codec {
        Codec::Raw | Codec::RawZstd(_) => (raw_body(values), false),
        Codec::Quantised | Codec::QuantisedZstd(_) => match quantised_body(values, scale, false) {
            Some(body) => (body, true),
            None => (raw_body(values), false),
        },
        Codec::QuantisedRice => {
            return match quantised_body(values, scale, true) {
                Some(body) => tagged(TAG_QUANTISED_RICE, &body),
                None => tagged(TAG_RAW, &raw_body(values)),
            };
        }
    };
    let level = match codec {
        Codec::RawZstd(level) | Codec::QuantisedZstd(level) => Some(level),
        _ => None,
    };
    let tag = match (quantised, level.is_some()) {
        (false, false) => TAG_RAW,
        (false, true) => TAG_RAW_ZSTD,
        (true, false) => TAG_QUANTISED,
        (true, true) => TAG_QUANTISED_ZSTD,
    };
    match level {
        // Compressing into memory fails only on allocation failure; then the
        // body goes uncompressed, which decodes the same.
        Some(level) => compress(tag, &body, level)
            .unwrap_or_else(|| tagged(if quantised { TAG_QUANTISED } else { TAG_RAW }, &body)),
        None => tagged(tag, &body),
    }
}

fn tagged(tag: u8, body: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(1 + body.len());
    out.push(tag);
    out.extend_from_slice(body);
    out
}

thread_local! {
    /// This thread's zstd contexts, set up once: creating a compression context
    /// (its tables, hundreds of kB) cost more than compressing the scan in it
    /// (`ZSTD_createCCtx` was the journal writer's third-largest symbol).
    static COMPRESSOR: RefCell<Option<(i32, zstd::bulk::Compressor<'static>)>> =
        const { RefCell::new(None) };
    static DECOMPRESSOR: RefCell<Option<zstd::bulk::Decompressor<'static>>> =
        const { RefCell::new(None) };
}

/// `tag` and `body` in one zstd frame of `level`, in this thread's context; None
/// when zstd fails (allocation).
fn compress(tag: u8, body: &[u8], level: i32) -> Option<Vec<u8>> {
    COMPRESSOR.with(|slot| {
        let mut slot = slot.try_borrow_mut().ok()?;
        if slot.as_ref().is_none_or(|(l, _)| *l != level) {
            *slot = Some((level, zstd::bulk::Compressor::new(level).ok()?));
        }
        let (_, compressor) = slot.as_mut()?;
        let mut out = Vec::with_capacity(1 + zstd::zstd_safe::compress_bound(body.len()));
        out.push(tag);
        let mut cursor = std::io::Cursor::new(out);
        cursor.set_position(1);
        compressor.compress_to_buffer(body, &mut cursor).ok()?;
        Some(cursor.into_inner())
    })
}

/// The values encoded in `bytes` (any layout), bit for bit.
pub fn decode(bytes: &[u8]) -> Result<Vec<f32>, CodecError> {
    let (&tag, rest) = bytes.split_first().ok_or(CodecError::UnknownTag(None))?;
    match tag {
        TAG_RAW => decode_raw(rest),
        TAG_QUANTISED => decode_quantised(rest, false),
        TAG_QUANTISED_RICE => decode_quantised(rest, true),
        TAG_RAW_ZSTD => decode_raw(&decompress(rest, 4 * MAX_VALUES)?),
        TAG_QUANTISED_ZSTD => decode_quantised(&decompress(rest, MAX_QUANTISED_BODY)?, false),
        other => Err(CodecError::UnknownTag(Some(other))),
    }
}

/// Longest quantised body of [`MAX_VALUES`]: three 10-byte header varints, and
/// per value a delta varint (≤ 4 bytes for |k| < 2²⁴, so deltas < 2²⁶ zig-zagged)
/// or an exception (≤ 10 + 1 + 4 bytes).
const MAX_QUANTISED_BODY: usize = 30 + 20 * MAX_VALUES;

fn decompress(bytes: &[u8], limit: usize) -> Result<Vec<u8>, CodecError> {
    const CORRUPT: CodecError = CodecError::Corrupt("zstd frame");
    DECOMPRESSOR.with(|slot| {
        let Ok(mut slot) = slot.try_borrow_mut() else {
            return zstd::bulk::decompress(bytes, limit).map_err(|_| CORRUPT);
        };
        if slot.is_none() {
            *slot = Some(zstd::bulk::Decompressor::new().map_err(|_| CORRUPT)?);
        }
        match slot.as_mut() {
            Some(decompressor) => decompressor.decompress(bytes, limit).map_err(|_| CORRUPT),
            None => Err(CORRUPT),
        }
    })
}

fn raw_body(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

fn decode_raw(body: &[u8]) -> Result<Vec<f32>, CodecError> {
    if !body.len().is_multiple_of(4) {
        return Err(CodecError::Corrupt("raw length not a multiple of 4"));
    }
    if body.len() / 4 > MAX_VALUES {
        return Err(CodecError::TooLong);
    }
    Ok(body
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect())
}

/// The integer `k` with `k / scale` = `v` bit for bit, if any.
fn quantum_of(v: f32, scale: u32) -> Option<i64> {
    let x = v as f64 * scale as f64;
    if x.is_nan() || x.abs() >= K_LIMIT {
        return None;
    }
    // Rounded by truncation (`f64::round` is a libm call per value here, the
    // encoder's largest cost); a candidate off by one at a tie only costs an
    // exception, since every candidate is checked below.
    let k = (x + 0.5f64.copysign(x)) as i64;
    (dequantise(k, scale).to_bits() == v.to_bits()).then_some(k)
}

fn dequantise(k: i64, scale: u32) -> f32 {
    k as f32 / scale as f32
}

/// The quantised body (deltas as varints, or Rice-coded), or None when raw is smaller.
fn quantised_body(values: &[f32], scale: u32, rice: bool) -> Option<Vec<u8>> {
    let mut exceptions = Vec::new();
    let mut deltas = Vec::with_capacity(values.len() * 2);
    // Rice: the zig-zagged deltas, coded once their parameter is known.
    let mut zigzags: Vec<u32> = Vec::with_capacity(if rice { values.len() } else { 0 });
    let mut put = |deltas: &mut Vec<u8>, z: u64| {
        if rice {
            // Below 2²⁶ (quanta below 2²⁴).
            zigzags.push(z as u32);
        } else {
            put_varint(deltas, z);
        }
    };
    let (mut previous_k, mut previous_exception, mut count) = (0i64, 0usize, 0u64);
    for (i, &v) in values.iter().enumerate() {
        match quantum_of(v, scale) {
            Some(k) => {
                put(&mut deltas, zigzag(k - previous_k));
                previous_k = k;
            }
            None => {
                put(&mut deltas, 0);
                put_varint(&mut exceptions, (i - previous_exception) as u64);
                previous_exception = i;
                count += 1;
                let code = if v.is_nan() && v.to_bits() == f32::NAN.to_bits() {
                    CANONICAL_NAN
                } else if v == f32::INFINITY {
                    POS_INF
                } else if v == f32::NEG_INFINITY {
                    NEG_INF
                } else {
                    RAW
                };
                put_varint(&mut exceptions, code);
                if code == RAW {
                    exceptions.extend_from_slice(&v.to_le_bytes());
                }
            }
        }
    }
    let mut body = Vec::with_capacity(16 + exceptions.len() + deltas.len());
    put_varint(&mut body, values.len() as u64);
    put_varint(&mut body, scale as u64);
    put_varint(&mut body, count);
    body.extend_from_slice(&exceptions);
    if rice {
        put_rice(&mut body, &zigzags);
    } else {
        body.extend_from_slice(&deltas);
    }
    (body.len() <= 4 * values.len()).then_some(body)
}

/// Bits of `z` Rice-coded with parameter `k`.
fn rice_bits(z: u32, k: u32) -> u64 {
    let q = (z >> k) as u64;
    if q < ESCAPE_Q {
        q + 1 + k as u64
    } else {
        ESCAPE_Q + ESCAPE_BITS as u64
    }
}

/// The parameter byte, then the Rice codes of `zigzags` (bits low first, the last
/// byte padded with zeros). The parameter is the cheapest of three around the
/// mean's magnitude.
fn put_rice(out: &mut Vec<u8>, zigzags: &[u32]) {
    let mean = zigzags.iter().map(|z| *z as u64).sum::<u64>() / zigzags.len().max(1) as u64;
    let guess = (64 - mean.leading_zeros()).min(MAX_RICE_K);
    let cost = |k: u32| zigzags.iter().map(|z| rice_bits(*z, k)).sum::<u64>();
    let k = [guess.saturating_sub(1), guess, (guess + 1).min(MAX_RICE_K)]
        .into_iter()
        .min_by_key(|k| (cost(*k), *k))
        .unwrap_or(guess);
    out.push(k as u8);
    let mut bits = BitWriter {
        out,
        acc: 0,
        filled: 0,
    };
    for &z in zigzags {
        let q = (z >> k) as u64;
        if q < ESCAPE_Q {
            // q ones, a zero, then the k low bits.
            bits.put((1 << q) - 1, q as u32 + 1);
            bits.put(z as u64 & ((1 << k) - 1), k);
        } else {
            bits.put((1 << ESCAPE_Q) - 1, ESCAPE_Q as u32);
            bits.put(z as u64, ESCAPE_BITS);
        }
    }
    bits.finish();
}

struct BitWriter<'a> {
    out: &'a mut Vec<u8>,
    acc: u64,
    filled: u32,
}

impl BitWriter<'_> {
    /// The low `n` (≤ 32) bits of `v`.
    fn put(&mut self, v: u64, n: u32) {
        self.acc |= v << self.filled;
        self.filled += n;
        while self.filled >= 8 {
            self.out.push(self.acc as u8);
            self.acc >>= 8;
            self.filled -= 8;
        }
    }
    fn finish(self) {
        if self.filled > 0 {
            self.out.push(self.acc as u8);
        }
    }
}

/// Reads what [`BitWriter`] wrote, never past the end.
struct BitReader<'a> {
    bytes: &'a [u8],
    /// Next byte to load.
    at: usize,
    acc: u64,
    held: u32,
}

impl BitReader<'_> {
    fn refill(&mut self) {
        while self.held <= 56 && self.at < self.bytes.len() {
            self.acc |= (self.bytes[self.at] as u64) << self.held;
            self.at += 1;
            self.held += 8;
        }
    }
    /// `n` (≤ 32) bits.
    fn get(&mut self, n: u32) -> Result<u64, CodecError> {
        if self.held < n {
            self.refill();
            if self.held < n {
                return Err(CodecError::Corrupt("truncated Rice code"));
            }
        }
        let v = self.acc & ((1u64 << n) - 1);
        self.acc >>= n;
        self.held -= n;
        Ok(v)
    }
    /// One Rice code of parameter `k`.
    fn rice(&mut self, k: u32) -> Result<u64, CodecError> {
        if self.held < 32 {
            self.refill();
        }
        let ones = (self.acc.trailing_ones() as u64).min(ESCAPE_Q);
        if ones == ESCAPE_Q {
            self.get(ESCAPE_Q as u32)?;
            return self.get(ESCAPE_BITS);
        }
        // The quotient's ones and their zero.
        self.get(ones as u32 + 1)?;
        Ok((ones << k) | self.get(k)?)
    }
    /// Whether everything was read but zero padding of the last byte.
    fn at_end(&self) -> bool {
        self.at == self.bytes.len() && self.held < 8 && self.acc == 0
    }
}

fn decode_quantised(body: &[u8], rice: bool) -> Result<Vec<f32>, CodecError> {
    let mut at = 0usize;
    let n = get_varint(body, &mut at)?;
    if n > MAX_VALUES as u64 {
        return Err(CodecError::TooLong);
    }
    let n = n as usize;
    let scale = get_varint(body, &mut at)?;
    let scale = u32::try_from(scale)
        .ok()
        .filter(|s| *s >= 1)
        .ok_or(CodecError::Corrupt("scale"))?;
    let count = get_varint(body, &mut at)?;
    if count > n as u64 {
        return Err(CodecError::Corrupt("more exceptions than values"));
    }
    // (index, value) of each exception, by increasing index.
    let mut exceptions = Vec::with_capacity(count as usize);
    let mut index = 0u64;
    for e in 0..count {
        let gap = get_varint(body, &mut at)?;
        if e > 0 && gap == 0 {
            return Err(CodecError::Corrupt("exception indices not increasing"));
        }
        index = index
            .checked_add(gap)
            .filter(|i| *i < n as u64)
            .ok_or(CodecError::Corrupt("exception index"))?;
        let value = match get_varint(body, &mut at)? {
            CANONICAL_NAN => f32::NAN,
            POS_INF => f32::INFINITY,
            NEG_INF => f32::NEG_INFINITY,
            RAW => {
                let raw = body
                    .get(at..at + 4)
                    .ok_or(CodecError::Corrupt("truncated exception"))?;
                at += 4;
                f32::from_le_bytes([raw[0], raw[1], raw[2], raw[3]])
            }
            _ => return Err(CodecError::Corrupt("exception code")),
        };
        exceptions.push((index as usize, value));
    }
    let mut bits = if rice {
        let k = *body
            .get(at)
            .ok_or(CodecError::Corrupt("no Rice parameter"))? as u32;
        if k > MAX_RICE_K {
            return Err(CodecError::Corrupt("Rice parameter"));
        }
        at += 1;
        Some((
            k,
            BitReader {
                bytes: &body[at..],
                at: 0,
                acc: 0,
                held: 0,
            },
        ))
    } else {
        None
    };
    let mut values = Vec::with_capacity(n);
    let mut k = 0i64;
    let mut next_exception = exceptions.iter().peekable();
    for i in 0..n {
        let z = match &mut bits {
            Some((rice_k, reader)) => reader.rice(*rice_k)?,
            None => get_varint(body, &mut at)?,
        };
        let delta = unzigzag(z);
        k = k
            .checked_add(delta)
            .filter(|k| (*k as f64).abs() < K_LIMIT)
            .ok_or(CodecError::Corrupt("quantum out of range"))?;
        match next_exception.peek() {
            Some((index, value)) if *index == i => {
                values.push(*value);
                next_exception.next();
            }
            _ => values.push(dequantise(k, scale)),
        }
    }
    let ended = match &bits {
        Some((_, reader)) => reader.at_end(),
        None => at == body.len(),
    };
    if !ended {
        return Err(CodecError::Corrupt("bytes after the values"));
    }
    Ok(values)
}

fn zigzag(v: i64) -> u64 {
    ((v << 1) ^ (v >> 63)) as u64
}

fn unzigzag(v: u64) -> i64 {
    ((v >> 1) as i64) ^ -((v & 1) as i64)
}

/// LEB128: seven bits a byte, low first.
fn put_varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn get_varint(bytes: &[u8], at: &mut usize) -> Result<u64, CodecError> {
    let mut v = 0u64;
    for shift in (0..64).step_by(7) {
        let b = *bytes
            .get(*at)
            .ok_or(CodecError::Corrupt("truncated varint"))?;
        *at += 1;
        v |= ((b & 0x7f) as u64) << shift;
        if b & 0x80 == 0 {
            return Ok(v);
        }
    }
    Err(CodecError::Corrupt("varint longer than 64 bits"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const CODECS: [Codec; 6] = [
        Codec::Raw,
        Codec::QuantisedRice,
        Codec::RawZstd(3),
        Codec::Quantised,
        Codec::QuantisedZstd(1),
        Codec::QuantisedZstd(3),
    ];

    fn bits(values: &[f32]) -> Vec<u32> {
        values.iter().map(|v| v.to_bits()).collect()
    }

    fn round_trips(values: &[f32], scale: u32) {
        for codec in CODECS {
            let bytes = encode(values, scale, codec);
            let back = decode(&bytes).expect("decodes");
            assert_eq!(bits(&back), bits(values), "{codec:?} scale {scale}");
        }
    }

    #[test]
    fn millimetres_are_compact_and_everything_else_is_exact() {
        // A wall 3.000..3.540 m with every kind of exception among it.
        let mut ranges: Vec<f32> = (0..1081)
            .map(|i| (3000 + (i % 541)) as f32 / 1000.0)
            .collect();
        ranges[5] = f32::NAN;
        ranges[6] = f32::from_bits(0x7fc0_0001); // a NaN with a payload
        ranges[7] = f32::INFINITY;
        ranges[8] = f32::NEG_INFINITY;
        ranges[9] = -0.0;
        ranges[10] = 0.0;
        ranges[11] = 1.234_567_8;
        ranges[12] = f32::MIN_POSITIVE / 2.0; // subnormal
        ranges[13] = 20_000.001; // beyond the exact-division range
        round_trips(&ranges, RANGE_SCALE);
        let compact = encode(&ranges, RANGE_SCALE, Codec::Quantised);
        assert_eq!(compact[0], TAG_QUANTISED);
        assert!(compact.len() < 1081 + 60, "{} bytes", compact.len());
        // The decimal a JSON gateway sends reads to the same f32 as its millimetres.
        assert_eq!(
            quantum_of("1.234".parse::<f32>().unwrap(), 1000),
            Some(1234)
        );
        assert_eq!(
            quantum_of("29.999".parse::<f32>().unwrap(), 1000),
            Some(29_999)
        );
    }

    #[test]
    fn values_off_the_quantum_fall_back_to_raw() {
        let values: Vec<f32> = (0..100).map(|i| i as f32 * 0.123_456_7 + 0.5e-4).collect();
        let bytes = encode(&values, RANGE_SCALE, Codec::Quantised);
        assert_eq!(bytes[0], TAG_RAW);
        assert_eq!(bytes.len(), 1 + 400);
        round_trips(&values, RANGE_SCALE);
        round_trips(&[], RANGE_SCALE);
        round_trips(&[7.0, 8.0, 255.0], INTENSITY_SCALE);
    }

    #[test]
    fn bad_bytes_are_errors() {
        assert_eq!(decode(&[]), Err(CodecError::UnknownTag(None)));
        assert_eq!(decode(&[9, 1, 2]), Err(CodecError::UnknownTag(Some(9))));
        assert!(decode(&[TAG_RAW, 1, 2, 3]).is_err());
        assert!(decode(&[TAG_RAW_ZSTD, 1, 2, 3]).is_err());
        // A count beyond the limit is refused before anything is allocated.
        let mut huge = vec![TAG_QUANTISED];
        put_varint(&mut huge, u64::MAX);
        assert_eq!(decode(&huge), Err(CodecError::TooLong));
        // A zstd bomb stops at the limit.
        let bomb = encode(&vec![0.0; MAX_VALUES + 1], 1, Codec::RawZstd(3));
        assert!(decode(&bomb).is_err());
        for codec in [Codec::Quantised, Codec::QuantisedRice] {
            let good = encode(&[1.0, 2.0, f32::NAN, 4.5, 900.0], RANGE_SCALE, codec);
            for cut in 1..good.len() {
                assert!(decode(&good[..cut]).is_err(), "{codec:?} cut {cut}");
            }
            let mut longer = good.clone();
            longer.push(0);
            assert!(decode(&longer).is_err(), "{codec:?} trailing byte");
        }
        // A Rice parameter beyond an escape's bits is refused.
        assert!(decode(&[TAG_QUANTISED_RICE, 1, 1, 0, 27, 0]).is_err());
    }

    proptest! {
        #![proptest_config(ProptestConfig {
            cases: 400,
            rng_seed: proptest::test_runner::RngSeed::Fixed(16),
            ..ProptestConfig::default()
        })]

        /// Any f32 sequence round-trips bit for bit, through every layout and scale.
        #[test]
        fn any_f32_sequence_round_trips(
            raw in proptest::collection::vec(any::<u32>(), 0..300),
            millimetres in proptest::collection::vec(-40_000i32..40_000, 0..300),
            scale in prop_oneof![Just(1u32), Just(1000u32), 1u32..100_000],
        ) {
            let mut values: Vec<f32> = raw.iter().map(|b| f32::from_bits(*b)).collect();
            // Mostly quantum-exact values too, interleaved with the arbitrary ones.
            for (i, k) in millimetres.iter().enumerate() {
                values.insert((i * 3).min(values.len()), *k as f32 / scale as f32);
            }
            for codec in CODECS {
                let back = decode(&encode(&values, scale, codec)).unwrap();
                prop_assert_eq!(bits(&back), bits(&values));
            }
        }

        /// Arbitrary bytes decode to an error or to values, never a panic.
        #[test]
        fn arbitrary_bytes_never_panic(tag in 0u8..6, body in proptest::collection::vec(any::<u8>(), 0..200)) {
            let mut bytes = vec![tag];
            bytes.extend_from_slice(&body);
            let _ = decode(&bytes);
        }
    }
}
