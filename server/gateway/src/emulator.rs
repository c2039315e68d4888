//! Device emulators (Hokuyo SCIP 2.0, SICK CoLa-A/B) for tests, benchmarks and
//! `lidarspace demo --via scip`.
//!
//! [`emulate_room`] runs a simulator scenario on its own thread and gives each of its
//! sensors a TCP listener that speaks its device's protocol. A SCIP device answers
//! `VV`/`PP`/`II` with the simulated model, `TM` with a 24-bit millisecond counter that runs
//! at its own (drifting) rate, switches the laser with `BM`/`QT`/`RS` and streams `MD`/`ME`.
//! A CoLa device answers `DeviceIdent` and `LMPscancfg` and streams `LMDscandata` telegrams
//! stamped with its 32-bit microsecond clock at the first beam and at transmission. Each
//! simulated scan is sent when its sweep ends in host time, encoded as the device encodes
//! it. Faults can be injected per device. Every scan sent is recorded with its true host
//! time, so tests can measure the gateway's stamps against it.

use std::collections::VecDeque;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use lidarspace_core::sensor::SensorModel;
use lidarspace_core::sim::{Scenario, Simulator};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::mpsc;

use crate::clock::DeviceClock;
use crate::cola::{self, Dialect, Framed};
use crate::config::DriverKind;
use crate::scip::{self, RawScan, ScanRequest};

/// Most sent scans a device remembers (the oldest are forgotten).
pub const SENT_LOG_CAP: usize = 200_000;

/// Faults one emulated device injects.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Faults {
    /// Every n-th scan sent has one data character changed (SCIP: its line's checksum
    /// fails; CoLa-B: the telegram's checksum; CoLa-A, which has none: a non-hex digit).
    pub bad_checksum_every: Option<u64>,
    /// Blocks are written in small pieces (values and lines split across TCP segments).
    pub split_writes: bool,
    /// At this scan (counted from the device's start) the device answers an error status
    /// instead of data (SCIP: and stops streaming until `RS` or a new connection; CoLa: a
    /// telegram with the device status "error").
    pub error_status_at: Option<u64>,
    /// At this scan the device drops the connection.
    pub disconnect_at: Option<u64>,
    /// At this scan the device stops sending (keeping the connection) for this long.
    pub stall: Option<(u64, Duration)>,
}

/// One emulated device's protocol, clock and faults.
#[derive(Clone, Debug, PartialEq)]
pub struct DeviceOptions {
    pub protocol: DriverKind,
    /// The device clock's reading at the room's host start, seconds (just below its
    /// counter's wrap, 2^24 ms for SCIP or 2^32 µs for CoLa, to cross it).
    pub clock_start_s: f64,
    /// How much faster the device's clock runs than the host's, parts per million.
    pub drift_ppm: f64,
    pub faults: Faults,
}

impl Default for DeviceOptions {
    fn default() -> Self {
        DeviceOptions {
            protocol: DriverKind::Scip,
            clock_start_s: 1000.0,
            drift_ppm: 30.0,
            faults: Faults::default(),
        }
    }
}

/// A scan as the emulator sent it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SentScan {
    /// The scan's stamp in the simulator.
    pub sim_stamp: f64,
    /// The true host time of beam 0, seconds since the Unix epoch.
    pub host_stamp: f64,
    /// The counter the device stamped its first beam with (SCIP: ms, CoLa: µs).
    pub counter: u64,
    /// Whether a fault corrupted it (the gateway must count it as a bad line, not post it).
    pub corrupted: bool,
    /// Whether it carried an error status (CoLa; the gateway must not post it).
    pub error_status: bool,
}

impl SentScan {
    /// Whether the gateway should post it.
    pub fn good(&self) -> bool {
        !self.corrupted && !self.error_status
    }
}

/// One running emulated device.
#[derive(Clone, Debug)]
pub struct Device {
    /// The scenario sensor's id.
    pub sensor_id: String,
    /// The protocol it speaks.
    pub protocol: DriverKind,
    /// Where it listens.
    pub addr: SocketAddr,
    /// Scans sent so far, oldest first (at most [`SENT_LOG_CAP`]).
    pub sent: Arc<Mutex<VecDeque<SentScan>>>,
}

impl Device {
    /// A copy of the scans sent so far.
    pub fn sent(&self) -> Vec<SentScan> {
        self.sent
            .lock()
            .map(|s| s.iter().copied().collect())
            .unwrap_or_default()
    }
}

/// The PP geometry of the simulated model: steps `0..beam_count`, forward at `AFRT`.
fn pp_lines(model: &SensorModel) -> Vec<String> {
    let ares = (std::f64::consts::TAU / model.angle_increment).round() as i64;
    let afrt = (-model.angle_min / model.angle_increment).round() as i64;
    vec![
        "MODL:UTM-30LX(lidarspace emulator)".into(),
        format!("DMIN:{}", (model.range_min * 1000.0).round() as i64),
        format!("DMAX:{}", (model.range_max * 1000.0).round() as i64),
        format!("ARES:{ares}"),
        "AMIN:0".into(),
        format!("AMAX:{}", model.beam_count.saturating_sub(1)),
        format!("AFRT:{afrt}"),
        format!("SCAN:{}", (60.0 / model.scan_time).round() as i64),
    ]
}

/// An angle of the simulated model in a SICK's frame (90° = forward), 1/10 000°.
fn sick_angle(radians: f64) -> i32 {
    ((radians + std::f64::consts::FRAC_PI_2).to_degrees() * 10_000.0).round() as i32
}

/// The `LMPscancfg` of the simulated model.
fn scan_config(model: &SensorModel) -> cola::ScanConfig {
    cola::ScanConfig {
        frequency_centi_hz: (100.0 / model.scan_time).round() as u32,
        resolution: (model.angle_increment.to_degrees() * 10_000.0).round() as u32,
        start_angle: sick_angle(model.angle_min),
        stop_angle: sick_angle(model.beam_angle(model.beam_count.saturating_sub(1))),
    }
}

/// Host seconds since the Unix epoch.
pub fn host_now() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// A scan the simulator thread hands to its device.
struct Timed {
    sim_stamp: f64,
    ranges: Vec<f32>,
}

/// Runs `scenario` in real time from `host_start` (host seconds; the scenario's first
/// stamp maps to it) and starts one SCIP device per sensor on `127.0.0.1:0`. `options`
/// gives each device's clock and faults (missing entries take the default). The devices
/// run until the runtime ends; the simulator thread ends with the scenario.
pub async fn emulate_room(
    scenario: Scenario,
    seed: u64,
    host_start: f64,
    options: Vec<DeviceOptions>,
) -> std::io::Result<Vec<Device>> {
    let mut senders = Vec::new();
    let mut devices = Vec::new();
    for (i, sensor) in scenario.sensors.iter().enumerate() {
        let listener = TcpListener::bind("127.0.0.1:0").await?;
        let (tx, rx) = mpsc::channel::<Timed>(8);
        senders.push(tx);
        let options = options.get(i).cloned().unwrap_or_default();
        let device = Device {
            sensor_id: sensor.id.clone(),
            protocol: options.protocol,
            addr: listener.local_addr()?,
            sent: Arc::new(Mutex::new(VecDeque::new())),
        };
        let state = DeviceState {
            model: sensor.model.clone(),
            options,
            host_start,
            sent: device.sent.clone(),
            scan_index: 0,
            telegrams: 0,
        };
        tokio::spawn(serve(listener, rx, state));
        devices.push(device);
    }
    let start_stamp = scenario.start_stamp;
    std::thread::Builder::new()
        .name("scip-emulator-sim".into())
        .spawn(move || {
            for sim in Simulator::new(scenario, seed) {
                let Some(tx) = senders.get(sim.scan.sensor) else {
                    continue;
                };
                let timed = Timed {
                    sim_stamp: sim.scan.stamp - start_stamp,
                    ranges: sim.scan.ranges,
                };
                if tx.blocking_send(timed).is_err() {
                    return;
                }
            }
        })?;
    Ok(devices)
}

/// What one device carries from connection to connection.
struct DeviceState {
    model: SensorModel,
    options: DeviceOptions,
    host_start: f64,
    sent: Arc<Mutex<VecDeque<SentScan>>>,
    /// Scans produced so far (sent or not): the fault schedule counts these.
    scan_index: u64,
    /// CoLa telegrams sent (the telegram counter).
    telegrams: u16,
}

impl DeviceState {
    fn clock(&self) -> DeviceClock {
        match self.options.protocol {
            DriverKind::Scip => DeviceClock::SCIP,
            DriverKind::ColaA | DriverKind::ColaB => DeviceClock::COLA,
        }
    }

    /// The device's counter at host time `host`.
    fn counter_at(&self, host: f64) -> u64 {
        let clock = self.clock();
        let seconds = self.options.clock_start_s
            + (host - self.host_start) * (1.0 + self.options.drift_ppm * 1e-6);
        (seconds / clock.tick_s).floor().max(0.0) as u64 % clock.modulus
    }

    fn record(&self, scan: SentScan) {
        if let Ok(mut sent) = self.sent.lock() {
            if sent.len() >= SENT_LOG_CAP {
                sent.pop_front();
            }
            sent.push_back(scan);
        }
    }
}

/// Accepts one client at a time (like the device) and serves it until it leaves;
/// scans that come due with no streaming client are dropped.
async fn serve(listener: TcpListener, mut scans: mpsc::Receiver<Timed>, mut state: DeviceState) {
    loop {
        tokio::select! {
            accepted = listener.accept() => {
                let Ok((stream, _)) = accepted else { continue };
                let _ = stream.set_nodelay(true);
                if session(stream, &mut scans, &mut state).await.is_none() {
                    return;
                }
            }
            timed = scans.recv() => {
                let Some(timed) = timed else { return };
                state.scan_index += 1;
                let host_stamp = state.host_start + timed.sim_stamp;
                sleep_until_host(host_stamp + sweep_s(&state.model)).await;
            }
        }
    }
}

/// Seconds from beam 0 to the last beam.
fn sweep_s(model: &SensorModel) -> f64 {
    model.beam_count as f64 * model.time_increment
}

async fn sleep_until_host(host: f64) {
    let wait = host - host_now();
    if wait > 0.0 {
        tokio::time::sleep(Duration::from_secs_f64(wait)).await;
    }
}

/// What a client has switched on.
#[derive(Default)]
struct Mode {
    laser_on: bool,
    /// SCIP: the continuous scan asked for.
    request: Option<ScanRequest>,
    /// CoLa: `sEN LMDscandata 1` was received.
    cola_streaming: bool,
    /// SCIP: an error status was sent; nothing more until `RS`.
    failed: bool,
}

fn dialect(protocol: DriverKind) -> Option<Dialect> {
    match protocol {
        DriverKind::Scip => None,
        DriverKind::ColaA => Some(Dialect::Ascii),
        DriverKind::ColaB => Some(Dialect::Binary),
    }
}

/// Answers every whole command in `input` (consumed).
fn answer_all(input: &mut Vec<u8>, state: &DeviceState, mode: &mut Mode) -> Vec<u8> {
    let mut out = Vec::new();
    match dialect(state.options.protocol) {
        None => {
            while let Some(end) = input.iter().position(|&b| b == b'\n') {
                let line: Vec<u8> = input.drain(..=end).collect();
                let line = String::from_utf8_lossy(&line[..end]).into_owned();
                out.extend(answer(&line, state, mode));
            }
        }
        Some(d) => loop {
            match cola::split_frame(d, input) {
                Framed::Incomplete => break,
                Framed::Skip { consumed, .. } => {
                    input.drain(..consumed);
                }
                Framed::Telegram { consumed, payload } => {
                    let telegram = input[payload].to_vec();
                    input.drain(..consumed);
                    out.extend(cola_answer(d, &telegram, state, mode));
                }
            }
        },
    }
    out
}

/// One client connection. None when the scenario has ended (no more scans).
async fn session(
    stream: TcpStream,
    scans: &mut mpsc::Receiver<Timed>,
    state: &mut DeviceState,
) -> Option<()> {
    let (mut read, mut write) = stream.into_split();
    let mut input = Vec::new();
    let mut mode = Mode::default();
    // The next scan and its index, waiting for its sweep to end; commands are answered
    // meanwhile.
    let mut pending: Option<(u64, Timed)> = None;
    loop {
        let due = pending
            .as_ref()
            .map(|(_, t)| state.host_start + t.sim_stamp + sweep_s(&state.model));
        tokio::select! {
            n = read.read_buf(&mut input) => {
                if !matches!(n, Ok(n) if n > 0) || input.len() > 64 * 1024 {
                    return Some(());
                }
                let answers = answer_all(&mut input, state, &mut mode);
                if write.write_all(&answers).await.is_err() {
                    return Some(());
                }
            }
            timed = scans.recv(), if pending.is_none() => {
                state.scan_index += 1;
                pending = Some((state.scan_index, timed?));
            }
            _ = sleep_until_host(due.unwrap_or(0.0)), if due.is_some() => {
                let Some((index, timed)) = pending.take() else { continue };
                let host_stamp = state.host_start + timed.sim_stamp;
                let streaming = match dialect(state.options.protocol) {
                    None => mode.laser_on && !mode.failed && mode.request.is_some(),
                    Some(_) => mode.cola_streaming,
                };
                if !streaming {
                    continue;
                }
                let faults = state.options.faults.clone();
                if faults.disconnect_at == Some(index) {
                    return Some(());
                }
                if let Some((at, pause)) = faults.stall && at == index {
                    tokio::time::sleep(pause).await;
                    continue;
                }
                let error_status = faults.error_status_at == Some(index);
                let counter = state.counter_at(host_stamp);
                let mut block = match (dialect(state.options.protocol), mode.request) {
                    (None, Some(request)) if error_status => {
                        mode.failed = true;
                        let mut block = format!("{}\n", request.command()).into_bytes();
                        scip::push_checked_line(&mut block, b"50");
                        block.push(b'\n');
                        if write.write_all(&block).await.is_err() {
                            return Some(());
                        }
                        continue;
                    }
                    (None, Some(request)) => encode(&state.model, &request, counter as u32, &timed.ranges),
                    (None, None) => continue,
                    (Some(d), _) => {
                        state.telegrams = state.telegrams.wrapping_add(1);
                        cola_scan(d, state, index, counter, &timed.ranges, error_status)
                    }
                };
                let corrupted = !error_status && faults.bad_checksum_every.is_some_and(|n| n > 0 && index.is_multiple_of(n));
                if corrupted {
                    corrupt(&mut block, state.options.protocol);
                }
                state.record(SentScan { sim_stamp: timed.sim_stamp, host_stamp, counter, corrupted, error_status });
                let written = if faults.split_writes {
                    write_in_pieces(&mut write, &block).await
                } else {
                    write.write_all(&block).await
                };
                if written.is_err() {
                    return Some(());
                }
            }
        }
    }
}

/// A CoLa scan telegram of the simulated scan: millimetres (0 = no echo), RSSI 200 for a
/// return and 0 for none, stamped with the clock at its first beam and now.
fn cola_scan(
    dialect: Dialect,
    state: &DeviceState,
    index: u64,
    scan_start: u64,
    ranges: &[f32],
    error_status: bool,
) -> Vec<u8> {
    let model = &state.model;
    let values: Vec<u32> = ranges
        .iter()
        .map(|&r| {
            if model.is_return(r) {
                ((r as f64 * 1000.0).round() as u32).min(0xFFFF)
            } else {
                0
            }
        })
        .collect();
    let channel = |content: &str, values: Vec<u32>| cola::Channel {
        content: content.into(),
        scale: 1.0,
        offset: 0.0,
        start_angle: sick_angle(model.angle_min),
        step: (model.angle_increment.to_degrees() * 10_000.0).round() as u32,
        values,
    };
    let rssi = values
        .iter()
        .map(|&v| if v > 0 { 200 } else { 0 })
        .collect();
    let telegram = cola::ScanTelegram {
        telegram_counter: state.telegrams,
        scan_counter: index as u16,
        scan_start_us: scan_start as u32,
        transmission_us: state.counter_at(host_now()) as u32,
        scan_frequency_centi_hz: (100.0 / model.scan_time).round() as u32,
        measurement_frequency_hecto_hz: (0.01 / model.time_increment).round() as u32,
        distances: channel("DIST1", values),
        intensities: Some(channel("RSSI1", rssi)),
    };
    let framed = cola::encode_scan(dialect, &telegram);
    if !error_status {
        return framed;
    }
    // The device status "error" (its two bytes follow version, device and serial number).
    let Framed::Telegram { payload, .. } = cola::split_frame(dialect, &framed) else {
        return framed;
    };
    let body = &framed[payload];
    let patched = match dialect {
        Dialect::Binary => {
            let at = b"sSN LMDscandata ".len() + 2 + 2 + 4 + 1;
            let mut body = body.to_vec();
            body[at] = 1;
            body
        }
        Dialect::Ascii => String::from_utf8_lossy(body)
            .replacen(" C0FFEE 0 0 ", " C0FFEE 0 1 ", 1)
            .into_bytes(),
    };
    cola::frame(dialect, &patched)
}

/// The CoLa error answer `sFA` with `code`.
fn refusal(d: Dialect, code: u16) -> Vec<u8> {
    match d {
        Dialect::Ascii => cola::frame(d, format!("sFA {code:X}").as_bytes()),
        Dialect::Binary => cola::frame(d, &[b"sFA".as_slice(), &code.to_be_bytes()].concat()),
    }
}

/// The CoLa device's answer to one telegram.
fn cola_answer(d: Dialect, telegram: &[u8], state: &DeviceState, mode: &mut Mode) -> Vec<u8> {
    let Ok((kind, name, mut fields)) = cola::Reader::new(d, telegram) else {
        return refusal(d, 1);
    };
    match (kind, name) {
        ("sRN", "DeviceIdent") => cola::Writer::new(d, "sRA", "DeviceIdent")
            .flex_string("lidarspace CoLa emulator")
            .flex_string("V1.0")
            .framed(),
        ("sRN", "LMPscancfg") => cola::encode_scan_config(d, &scan_config(&state.model)),
        ("sEN", "LMDscandata") => match fields.uint(1, "start/stop") {
            Ok(on @ (0 | 1)) => {
                mode.cola_streaming = on == 1;
                cola::Writer::new(d, "sEA", "LMDscandata")
                    .uint(on, 1)
                    .framed()
            }
            _ => refusal(d, 3),
        },
        _ => refusal(d, 1),
    }
}

/// Changes one data byte in the middle of the block: SCIP and CoLa-B keep it a valid
/// character so only the checksum tells; CoLa-A (no checksum) gets a non-hex digit.
fn corrupt(block: &mut [u8], protocol: DriverKind) {
    let mid = block.len() / 2;
    let at = match protocol {
        DriverKind::Scip => {
            (mid..block.len()).find(|&i| block[i] != b'\n' && block.get(i + 1) != Some(&b'\n'))
        }
        DriverKind::ColaA => (mid..block.len()).find(|&i| block[i].is_ascii_hexdigit()),
        DriverKind::ColaB => Some(mid),
    };
    if let Some(at) = at {
        block[at] = match protocol {
            DriverKind::ColaA => b'Z',
            _ if block[at] == b'0' => b'1',
            _ => b'0',
        };
    }
}

async fn write_in_pieces(
    write: &mut tokio::net::tcp::OwnedWriteHalf,
    block: &[u8],
) -> std::io::Result<()> {
    // Piece lengths that never line up with the 65-byte lines or 3-byte values.
    for (k, piece) in block.chunks(47).enumerate() {
        write.write_all(piece).await?;
        write.flush().await?;
        // A pause now and then so the pieces land in separate reads (not so often that a
        // long CoLa-A telegram takes longer than the scan period).
        if k % 32 == 7 {
            tokio::time::sleep(Duration::from_micros(200)).await;
        }
    }
    Ok(())
}

/// The device's encoding of a simulated scan: millimetres, no return = error code 1,
/// intensities (for `ME`) 1000 for a return and 0 for none.
fn encode(model: &SensorModel, request: &ScanRequest, counter_ms: u32, ranges: &[f32]) -> Vec<u8> {
    let steps = request.start_step as usize..=request.end_step as usize;
    let ranges_mm: Vec<u32> = steps
        .clone()
        .map(|i| match ranges.get(i) {
            Some(&r) if model.is_return(r) => (r as f64 * 1000.0).round() as u32,
            _ => 1,
        })
        .collect();
    let intensities = request.with_intensities.then(|| {
        ranges_mm
            .iter()
            .map(|&mm| if mm > 1 { 1000 } else { 0 })
            .collect()
    });
    scip::encode_scan(
        request,
        &RawScan {
            timestamp_ms: counter_ms,
            ranges_mm,
            intensities,
        },
    )
}

/// The device's answer to one command line.
fn answer(line: &str, state: &DeviceState, mode: &mut Mode) -> Vec<u8> {
    let line = line.trim_end_matches('\r');
    let mut out = format!("{line}\n").into_bytes();
    let status = |out: &mut Vec<u8>, s: &[u8]| scip::push_checked_line(out, s);
    let info = |out: &mut Vec<u8>, lines: &[String]| {
        for l in lines {
            out.extend_from_slice(l.as_bytes());
            out.push(b';');
            out.push(scip::checksum(l.as_bytes()));
            out.push(b'\n');
        }
    };
    let code = line.get(..2).unwrap_or(line);
    match code {
        "VV" => {
            status(&mut out, b"00");
            info(
                &mut out,
                &[
                    "VEND:lidarspace".into(),
                    "PROD:SCIP 2.0 emulator".into(),
                    "FIRM:1.0".into(),
                    "PROT:SCIP 2.0".into(),
                    "SERI:EMU0001".into(),
                ],
            );
        }
        "PP" => {
            status(&mut out, b"00");
            info(&mut out, &pp_lines(&state.model));
        }
        "II" => {
            status(&mut out, b"00");
            let lasr = if mode.laser_on { "LASR:ON" } else { "LASR:OFF" };
            info(
                &mut out,
                &[lasr.into(), "STAT:sensor is working normally".into()],
            );
        }
        "TM" => match line.get(2..3) {
            Some("1") => {
                status(&mut out, b"00");
                let mut t = Vec::new();
                scip::encode_value(state.counter_at(host_now()) as u32, 4, &mut t);
                scip::push_checked_line(&mut out, &t);
            }
            Some("0") | Some("2") => status(&mut out, b"00"),
            _ => status(&mut out, b"0C"),
        },
        "BM" => {
            let already = mode.laser_on;
            mode.laser_on = true;
            status(&mut out, if already { b"02" } else { b"00" });
        }
        "QT" => {
            mode.laser_on = false;
            mode.request = None;
            status(&mut out, b"00");
        }
        "RS" => {
            mode.laser_on = false;
            mode.request = None;
            mode.failed = false;
            status(&mut out, b"00");
        }
        "MD" | "ME" => match parse_md(line, state.model.beam_count) {
            Some(request) => {
                mode.request = Some(request);
                mode.laser_on = true;
                status(&mut out, b"00");
            }
            None => status(&mut out, b"01"),
        },
        _ if line == "SCIP2.0" => status(&mut out, b"0E"),
        _ => status(&mut out, b"0E"),
    }
    out.push(b'\n');
    out
}

/// `MDsssseeeeccinn`: the steps asked for, or None when out of range.
fn parse_md(line: &str, beam_count: usize) -> Option<ScanRequest> {
    let start: u32 = line.get(2..6)?.parse().ok()?;
    let end: u32 = line.get(6..10)?.parse().ok()?;
    (start <= end && (end as usize) < beam_count).then_some(ScanRequest {
        start_step: start,
        end_step: end,
        with_intensities: line.starts_with("ME"),
    })
}
