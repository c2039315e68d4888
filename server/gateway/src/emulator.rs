//! SCIP 2.0 device emulators for tests, benchmarks and `lidarspace demo --via scip`.
//!
//! [`emulate_room`] runs a simulator scenario on its own thread and gives each of its
//! sensors a TCP listener that speaks SCIP 2.0 like a Hokuyo: `VV`/`PP`/`II` describe the
//! simulated model, `TM` reads a 24-bit millisecond counter that runs at its own (drifting)
//! rate, `BM`/`QT`/`RS` switch the laser, and a continuous `MD`/`ME` streams each simulated
//! scan when its sweep ends in host time, encoded as the device encodes it. Faults can be
//! injected per device. Every scan sent is recorded with its true host time, so tests
//! can measure the gateway's stamps against it.

use std::collections::VecDeque;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use lidarspace_core::sensor::SensorModel;
use lidarspace_core::sim::{Scenario, Simulator};
use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::mpsc;

use crate::scip::{self, RawScan, ScanRequest, TIMESTAMP_MODULUS};

/// Most sent scans a device remembers (the oldest are forgotten).
pub const SENT_LOG_CAP: usize = 200_000;

/// Faults one emulated device injects.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Faults {
    /// Every n-th scan sent has one data character changed (its line's checksum fails).
    pub bad_checksum_every: Option<u64>,
    /// Blocks are written in small pieces (values and lines split across TCP segments).
    pub split_writes: bool,
    /// At this scan (counted from the device's start) the device answers an error status
    /// instead of data and stops streaming until `RS` or a new connection.
    pub error_status_at: Option<u64>,
    /// At this scan the device drops the connection.
    pub disconnect_at: Option<u64>,
    /// At this scan the device stops sending (keeping the connection) for this long.
    pub stall: Option<(u64, Duration)>,
}

/// One emulated device's clock and faults.
#[derive(Clone, Debug, PartialEq)]
pub struct DeviceOptions {
    /// The counter's value at the room's host start, milliseconds (near 2^24 to cross the wrap).
    pub counter_start_ms: u32,
    /// How much faster the device's clock runs than the host's, parts per million.
    pub drift_ppm: f64,
    pub faults: Faults,
}

impl Default for DeviceOptions {
    fn default() -> Self {
        DeviceOptions {
            counter_start_ms: 1_000_000,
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
    /// The 24-bit counter the device stamped it with.
    pub counter_ms: u32,
    /// Whether a fault corrupted it (the gateway must not post it).
    pub corrupted: bool,
}

/// One running emulated device.
#[derive(Clone, Debug)]
pub struct Device {
    /// The scenario sensor's id.
    pub sensor_id: String,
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
        let device = Device {
            sensor_id: sensor.id.clone(),
            addr: listener.local_addr()?,
            sent: Arc::new(Mutex::new(VecDeque::new())),
        };
        let state = DeviceState {
            model: sensor.model.clone(),
            options: options.get(i).cloned().unwrap_or_default(),
            host_start,
            sent: device.sent.clone(),
            scan_index: 0,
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
}

impl DeviceState {
    /// The device's counter at host time `host`.
    fn counter_at(&self, host: f64) -> u32 {
        let ms = self.options.counter_start_ms as f64
            + (host - self.host_start) * 1000.0 * (1.0 + self.options.drift_ppm * 1e-6);
        (ms.floor().max(0.0) as u64 % TIMESTAMP_MODULUS) as u32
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

/// One client connection. None when the scenario has ended (no more scans).
async fn session(
    stream: TcpStream,
    scans: &mut mpsc::Receiver<Timed>,
    state: &mut DeviceState,
) -> Option<()> {
    let (read, mut write) = stream.into_split();
    let mut lines = BufReader::new(read).lines();
    let mut streaming: Option<ScanRequest> = None;
    let mut laser_on = false;
    let mut failed = false;
    loop {
        tokio::select! {
            line = lines.next_line() => {
                let Ok(Some(line)) = line else { return Some(()) };
                let answer = answer(&line, state, &mut laser_on, &mut streaming, &mut failed);
                if write.write_all(&answer).await.is_err() {
                    return Some(());
                }
            }
            timed = scans.recv() => {
                let timed = timed?;
                state.scan_index += 1;
                let index = state.scan_index;
                let host_stamp = state.host_start + timed.sim_stamp;
                sleep_until_host(host_stamp + sweep_s(&state.model)).await;
                let Some(request) = streaming.filter(|_| laser_on && !failed) else { continue };
                let faults = state.options.faults.clone();
                if faults.disconnect_at == Some(index) {
                    return Some(());
                }
                if let Some((at, pause)) = faults.stall && at == index {
                    tokio::time::sleep(pause).await;
                    continue;
                }
                if faults.error_status_at == Some(index) {
                    failed = true;
                    let mut block = format!("{}\n", request.command()).into_bytes();
                    scip::push_checked_line(&mut block, b"50");
                    block.push(b'\n');
                    if write.write_all(&block).await.is_err() {
                        return Some(());
                    }
                    continue;
                }
                let counter_ms = state.counter_at(host_stamp);
                let mut block = encode(&state.model, &request, counter_ms, &timed.ranges);
                let corrupted = faults.bad_checksum_every.is_some_and(|n| n > 0 && index.is_multiple_of(n));
                if corrupted {
                    corrupt(&mut block);
                }
                state.record(SentScan { sim_stamp: timed.sim_stamp, host_stamp, counter_ms, corrupted });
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

/// Changes one data character in the middle of the block (keeping it a SCIP character).
fn corrupt(block: &mut [u8]) {
    let mid = block.len() / 2;
    if let Some(at) =
        (mid..block.len()).find(|&i| block[i] != b'\n' && block.get(i + 1) != Some(&b'\n'))
    {
        block[at] = if block[at] == b'0' { b'1' } else { b'0' };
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
        if k % 8 == 7 {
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
fn answer(
    line: &str,
    state: &DeviceState,
    laser_on: &mut bool,
    streaming: &mut Option<ScanRequest>,
    failed: &mut bool,
) -> Vec<u8> {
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
            let lasr = if *laser_on { "LASR:ON" } else { "LASR:OFF" };
            info(
                &mut out,
                &[lasr.into(), "STAT:sensor is working normally".into()],
            );
        }
        "TM" => match line.get(2..3) {
            Some("1") => {
                status(&mut out, b"00");
                let mut t = Vec::new();
                scip::encode_value(state.counter_at(host_now()), 4, &mut t);
                scip::push_checked_line(&mut out, &t);
            }
            Some("0") | Some("2") => status(&mut out, b"00"),
            _ => status(&mut out, b"0C"),
        },
        "BM" => {
            let already = *laser_on;
            *laser_on = true;
            status(&mut out, if already { b"02" } else { b"00" });
        }
        "QT" => {
            *laser_on = false;
            *streaming = None;
            status(&mut out, b"00");
        }
        "RS" => {
            *laser_on = false;
            *streaming = None;
            *failed = false;
            status(&mut out, b"00");
        }
        "MD" | "ME" => match parse_md(line, state.model.beam_count) {
            Some(request) => {
                *streaming = Some(request);
                *laser_on = true;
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
