//! The sensor drivers: one task per sensor that connects over TCP (or, for a Hokuyo,
//! USB serial: [`crate::serial`]), learns the device's geometry, streams its scans and hands each good one,
//! stamped in host time, to a sink. Hokuyo SCIP 2.0: `PP`/`VV` at connect, clock sync with
//! `TM`, `BM` and a continuous `MD`/`ME`; SICK CoLa-A/B: `DeviceIdent`, `LMPscancfg`,
//! `sEN LMDscandata 1`. Bad lines and telegrams are counted and the scan dropped; an error
//! status, a stall or a lost connection ends the session (`QT`/`RS` or `sEN LMDscandata 0`
//! sent where the link still works) and the driver reconnects with exponential backoff.

use std::sync::Arc;
use std::sync::atomic::AtomicU64;
use std::time::Duration;

use lidarspace_core::sensor::SensorModel;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::gauge::Gauge;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio::sync::watch;

use lidarspace_model::wire::ScanIn;

use crate::clock::{ClockMapper, ClockSettings, DeviceClock};
use crate::cola::{self, ColaError, Dialect, Framed};
use crate::config::DriverKind;
use crate::emulator::host_now;
use crate::scip::{self, MAX_BLOCK_BYTES, ScanRequest, ScipError, Specs};

/// Metrics of one sensor's driver (handles into the gateway's registry).
#[derive(Clone, Debug, Default)]
pub struct DriverStats {
    /// Good scans handed to the spool.
    pub scans_read: Counter,
    /// Scans dropped for a bad line or telegram (checksum, character, length, framing).
    pub bad_lines: Counter,
    pub reconnects: Counter,
    /// Error statuses the device answered while streaming.
    pub error_statuses: Counter,
    /// Host minus sensor clock at the last scan, seconds (the unwrapped counter's origin
    /// is this session's first value).
    pub clock_offset: Gauge<f64, AtomicU64>,
    /// Drift of host against sensor clock, seconds per second.
    pub clock_drift: Gauge<f64, AtomicU64>,
}

/// What a driver needs to know about its sensor.
#[derive(Clone, Debug)]
pub struct DriverConfig {
    pub sensor_id: String,
    pub driver: DriverKind,
    /// `host:port` of the device, or `serial:///dev/...`.
    pub address: String,
    /// Baud rate of a serial port.
    pub baud: u32,
    /// Ask for intensities (`ME`; a SICK sends `RSSI1` when it is configured to).
    pub intensities: bool,
    /// No data for this long ends the session.
    pub stall_timeout: Duration,
    /// Valid ranges of a SICK (its telegrams do not say), metres; None: by model.
    pub range_limits: Option<(f64, f64)>,
}

/// Receives the driver's output.
pub trait ScanSink: Send + Sync {
    /// The device's model name and geometry, after every (re)connect.
    fn geometry(&self, sensor_id: &str, model_name: &str, geometry: &SensorModel);
    /// One good scan with its host stamp; ranges in metres, NaN = the device's error code
    /// or no echo, +Inf = beyond the device's maximum.
    fn scan(&self, scan: ScanIn);
}

/// Why a session ended.
#[derive(Debug, thiserror::Error)]
enum SessionEnd {
    #[error("i/o: {0}")]
    Io(#[from] std::io::Error),
    #[error("SCIP: {0}")]
    Scip(#[from] ScipError),
    #[error("CoLa: {0}")]
    Cola(#[from] ColaError),
    #[error("{0}")]
    Device(String),
    #[error("no data for {0:?}")]
    Stall(Duration),
    #[error("shutting down")]
    Shutdown,
}

/// A byte stream to a device.
pub trait DeviceStream: AsyncRead + AsyncWrite + Unpin + Send {}
impl<T: AsyncRead + AsyncWrite + Unpin + Send> DeviceStream for T {}

/// Opens the link to the device at `host:port` or its serial port.
async fn connect(config: &DriverConfig) -> std::io::Result<Box<dyn DeviceStream>> {
    if let Some(path) = crate::serial::device_path(&config.address) {
        return Ok(Box::new(crate::serial::open(path, config.baud).await?));
    }
    let stream = TcpStream::connect(&config.address).await?;
    let _ = stream.set_nodelay(true);
    Ok(Box::new(stream))
}

/// Runs the driver until `shutdown` becomes true.
pub async fn run(
    config: DriverConfig,
    sink: Arc<dyn ScanSink>,
    stats: Arc<DriverStats>,
    mut shutdown: watch::Receiver<bool>,
) {
    let mut backoff = Duration::from_millis(100);
    loop {
        if *shutdown.borrow() {
            return;
        }
        let started = std::time::Instant::now();
        let end = match connect(&config).await {
            Ok(stream) => match config.driver {
                DriverKind::Scip => {
                    scip_session(stream, &config, sink.as_ref(), &stats, &mut shutdown).await
                }
                DriverKind::ColaA | DriverKind::ColaB => {
                    let dialect = if config.driver == DriverKind::ColaA {
                        Dialect::Ascii
                    } else {
                        Dialect::Binary
                    };
                    let link = ColaLink {
                        stream,
                        dialect,
                        buffer: Vec::new(),
                        stall_timeout: config.stall_timeout,
                        front_arrived: 0.0,
                        last_read: 0.0,
                    };
                    cola_session(link, &config, sink.as_ref(), &stats, &mut shutdown).await
                }
            },
            Err(e) => Err(SessionEnd::Io(e)),
        };
        match end {
            Err(SessionEnd::Shutdown) | Ok(()) => return,
            Err(e) => {
                tracing::warn!(sensor = %config.sensor_id, "session ended: {e}; reconnecting in {backoff:?}")
            }
        }
        stats.reconnects.inc();
        if started.elapsed() > Duration::from_secs(10) {
            backoff = Duration::from_millis(100);
        }
        tokio::select! {
            _ = tokio::time::sleep(backoff) => {}
            _ = shutdown.changed() => return,
        }
        backoff = (backoff * 2).min(Duration::from_secs(10));
    }
}

/// Reads more bytes into `buffer`, failing on a stall or the end of the stream.
async fn fill(
    stream: &mut (impl AsyncRead + Unpin),
    buffer: &mut Vec<u8>,
    stall_timeout: Duration,
) -> Result<(), SessionEnd> {
    let mut chunk = [0u8; 16 * 1024];
    let n = tokio::time::timeout(stall_timeout, stream.read(&mut chunk))
        .await
        .map_err(|_| SessionEnd::Stall(stall_timeout))??;
    if n == 0 {
        return Err(SessionEnd::Io(std::io::ErrorKind::UnexpectedEof.into()));
    }
    buffer.extend_from_slice(&chunk[..n]);
    Ok(())
}

/// Publishes the clock estimate of the last scan.
fn publish_clock(stats: &DriverStats, clock: &ClockMapper) {
    if let Some(offset) = clock.offset() {
        stats.clock_offset.set(offset);
    }
    stats.clock_drift.set(clock.drift());
}

/// A framed SCIP connection to a device.
struct ScipLink {
    stream: Box<dyn DeviceStream>,
    buffer: Vec<u8>,
    stall_timeout: Duration,
}

impl ScipLink {
    async fn send(&mut self, command: &str) -> Result<(), SessionEnd> {
        self.stream
            .write_all(format!("{command}\n").as_bytes())
            .await?;
        Ok(())
    }

    /// The next complete block (its bytes), skipping nothing.
    async fn block(&mut self) -> Result<Vec<u8>, SessionEnd> {
        loop {
            if let Some(len) = scip::block_len(&self.buffer) {
                return Ok(self.buffer.drain(..len).collect());
            }
            if self.buffer.len() > MAX_BLOCK_BYTES {
                self.buffer.clear();
                return Err(SessionEnd::Device("a block longer than the limit".into()));
            }
            fill(&mut self.stream, &mut self.buffer, self.stall_timeout).await?;
        }
    }

    /// Sends a command and waits for the block that echoes it (earlier blocks, e.g. scans
    /// still in flight after `QT`, are skipped).
    async fn command(&mut self, command: &str) -> Result<Vec<u8>, SessionEnd> {
        self.send(command).await?;
        for _ in 0..1000 {
            let block = self.block().await?;
            if block.starts_with(command.as_bytes()) {
                return Ok(block);
            }
        }
        Err(SessionEnd::Device(format!("no answer to {command}")))
    }
}

/// `TM1` exchanges at connect: at least this many.
const SYNC_EXCHANGES_MIN: usize = 10;
/// ... and more, up to this many, until one round trip is at most [`SYNC_ROUND_TRIP_GOOD_S`].
const SYNC_EXCHANGES_MAX: usize = 200;
const SYNC_ROUND_TRIP_GOOD_S: f64 = 0.4e-3;

async fn scip_session(
    stream: Box<dyn DeviceStream>,
    config: &DriverConfig,
    sink: &dyn ScanSink,
    stats: &DriverStats,
    shutdown: &mut watch::Receiver<bool>,
) -> Result<(), SessionEnd> {
    let mut link = ScipLink {
        stream,
        buffer: Vec::new(),
        stall_timeout: config.stall_timeout,
    };
    // A device left streaming by a previous gateway: stop it first.
    link.send("QT").await?;
    let pp = link.command("PP").await?;
    let specs = Specs::from_info(&scip::decode_info(&scip::parse_block(&pp)?)?)
        .map_err(SessionEnd::Device)?;
    if let Ok(vv) = link.command("VV").await
        && let Ok(info) = scip::parse_block(&vv).and_then(|b| scip::decode_info(&b))
    {
        tracing::info!(sensor = %config.sensor_id, "device {:?} serial {:?}, {}", specs.model,
            info.get("SERI").map(String::as_str).unwrap_or("?"), info.get("PROT").map(String::as_str).unwrap_or("?"));
    }
    sink.geometry(&config.sensor_id, &specs.model, &specs.sensor_model());

    let mut clock = ClockMapper::new(
        ClockSettings::default(),
        DeviceClock::SCIP,
        specs.scan_time(),
    );
    // The offset is known to half the best round trip, and SCIP cannot sync again while
    // streaming: on a busy host, keep asking until one exchange came back fast.
    link.command("TM0").await?;
    let mut best_round_trip = f64::INFINITY;
    for exchange in 0..SYNC_EXCHANGES_MAX {
        if exchange >= SYNC_EXCHANGES_MIN && best_round_trip <= SYNC_ROUND_TRIP_GOOD_S {
            break;
        }
        let sent = host_now();
        let block = link.command("TM1").await?;
        let received = host_now();
        let raw = scip::decode_time(&scip::parse_block(&block)?)?;
        best_round_trip = best_round_trip.min(clock.sync(sent, raw as u64, received));
    }
    if best_round_trip > SYNC_ROUND_TRIP_GOOD_S {
        tracing::warn!(sensor = %config.sensor_id,
            "clock sync: best TM1 round trip {:.2} ms, so stamps may be off by half of it",
            best_round_trip * 1e3);
    }
    link.command("TM2").await?;
    let bm = link.command("BM").await?;
    check_status(&bm, "BM")?;

    let request = specs.full_request(config.intensities);
    let ack = link.command(&request.command()).await?;
    check_status(&ack, "MD")?;
    loop {
        let block = tokio::select! {
            block = link.block() => block?,
            _ = shutdown.changed() => {
                let _ = link.send("QT").await;
                return Err(SessionEnd::Shutdown);
            }
        };
        let received = host_now();
        match decode_scip_scan(&block, &request, &specs) {
            Ok((raw, scan)) => {
                stats.scans_read.inc();
                let stamp = clock.stamp(raw as u64, received);
                publish_clock(stats, &clock);
                sink.scan(ScanIn {
                    sensor_id: config.sensor_id.clone(),
                    stamp,
                    ..scan
                });
            }
            Err(ScipError::Status(status)) => {
                stats.error_statuses.inc();
                let _ = link.send("RS").await;
                return Err(SessionEnd::Device(format!(
                    "device status {status} while streaming"
                )));
            }
            Err(e) => {
                stats.bad_lines.inc();
                tracing::debug!(sensor = %config.sensor_id, "scan dropped: {e}");
            }
        }
    }
}

fn check_status(block: &[u8], command: &str) -> Result<(), SessionEnd> {
    let parsed = scip::parse_block(block)?;
    if parsed.status.is_success() {
        Ok(())
    } else {
        Err(SessionEnd::Device(format!(
            "{command} answered {}",
            parsed.status
        )))
    }
}

/// Decodes one streamed block: its raw timestamp and the scan (id and stamp still unset).
fn decode_scip_scan(
    block: &[u8],
    request: &ScanRequest,
    specs: &Specs,
) -> Result<(u32, ScanIn), ScipError> {
    let parsed = scip::parse_block(block)?;
    let raw = scip::decode_scan(&parsed, request)?;
    let scan = ScanIn {
        sensor_id: String::new(),
        stamp: 0.0,
        ranges: raw.ranges_mm.iter().map(|&mm| specs.range_m(mm)).collect(),
        intensities: raw
            .intensities
            .map(|i| i.iter().map(|&v| v as f32).collect()),
        pose: None,
    };
    Ok((raw.timestamp_ms, scan))
}

/// A framed CoLa connection to a device.
struct ColaLink {
    stream: Box<dyn DeviceStream>,
    dialect: Dialect,
    buffer: Vec<u8>,
    stall_timeout: Duration,
    /// Host time the front of `buffer` arrived: a long telegram takes a while to arrive
    /// whole, and its first byte is what follows the device's transmission time.
    front_arrived: f64,
    /// Host time of the last read.
    last_read: f64,
}

impl ColaLink {
    async fn send(
        &mut self,
        kind: &str,
        name: &str,
        args: &[(u32, usize)],
    ) -> Result<(), SessionEnd> {
        let telegram = cola::command(self.dialect, kind, name, args);
        self.stream.write_all(&telegram).await?;
        Ok(())
    }

    /// The next telegram's payload and the host time its first byte arrived; framing
    /// faults are counted in `bad` and skipped.
    async fn telegram(&mut self, bad: &Counter) -> Result<(Vec<u8>, f64), SessionEnd> {
        loop {
            match cola::split_frame(self.dialect, &self.buffer) {
                Framed::Incomplete => {
                    let was_empty = self.buffer.is_empty();
                    fill(&mut self.stream, &mut self.buffer, self.stall_timeout).await?;
                    self.last_read = host_now();
                    if was_empty {
                        self.front_arrived = self.last_read;
                    }
                }
                Framed::Skip { consumed, error } => {
                    if let Some(e) = error {
                        bad.inc();
                        tracing::debug!("telegram dropped: {e}");
                    }
                    self.buffer.drain(..consumed);
                    self.front_arrived = self.last_read;
                }
                Framed::Telegram { consumed, payload } => {
                    let telegram = self.buffer[payload].to_vec();
                    let arrived = self.front_arrived;
                    self.buffer.drain(..consumed);
                    // What is left came in the last read at the latest.
                    self.front_arrived = self.last_read;
                    return Ok((telegram, arrived));
                }
            }
        }
    }

    /// Sends a request and waits for the telegram answering it (`sRA name` or `sEA name`;
    /// streamed scans in between are skipped).
    async fn request(
        &mut self,
        kind: &str,
        name: &str,
        args: &[(u32, usize)],
        bad: &Counter,
    ) -> Result<Vec<u8>, SessionEnd> {
        self.send(kind, name, args).await?;
        for _ in 0..1000 {
            let (telegram, _) = self.telegram(bad).await?;
            let answers = telegram.get(4..).is_some_and(|rest| {
                rest.starts_with(name.as_bytes()) && rest.get(name.len()).is_none_or(|&b| b == b' ')
            });
            if answers || telegram.starts_with(b"sFA") {
                return Ok(telegram);
            }
        }
        Err(SessionEnd::Device(format!("no answer to {kind} {name}")))
    }
}

/// Valid ranges (metres) of SICK models, by the start of their `DeviceIdent` name.
const SICK_RANGES: &[(&str, f64, f64)] = &[
    ("TiM5", 0.05, 25.0),
    ("TiM7", 0.05, 25.0),
    ("LMS1", 0.5, 20.0),
];

/// The geometry a scan telegram describes. SICK angles are 0° along the device's
/// right-hand side (90° = forward), counter-clockwise.
fn cola_geometry(
    scan: &cola::ScanTelegram,
    range_limits: (f64, f64),
) -> Result<SensorModel, SessionEnd> {
    let d = &scan.distances;
    let degrees = |v: f64| (v / 10_000.0).to_radians();
    if d.values.is_empty() || d.step == 0 || scan.scan_frequency_centi_hz == 0 {
        return Err(SessionEnd::Device(format!(
            "a scan of {} values, step {}, {} cHz is no geometry",
            d.values.len(),
            d.step,
            scan.scan_frequency_centi_hz
        )));
    }
    let scan_time = 100.0 / scan.scan_frequency_centi_hz as f64;
    let time_increment = if scan.measurement_frequency_hecto_hz > 0 {
        1.0 / (scan.measurement_frequency_hecto_hz as f64 * 100.0)
    } else {
        scan_time * d.step as f64 / 3_600_000.0
    };
    Ok(SensorModel {
        angle_min: degrees(d.start_angle as f64) - std::f64::consts::FRAC_PI_2,
        angle_increment: degrees(d.step as f64),
        beam_count: d.values.len(),
        time_increment,
        scan_time,
        range_min: range_limits.0,
        range_max: range_limits.1,
    })
}

async fn cola_session(
    mut link: ColaLink,
    config: &DriverConfig,
    sink: &dyn ScanSink,
    stats: &DriverStats,
    shutdown: &mut watch::Receiver<bool>,
) -> Result<(), SessionEnd> {
    let dialect = link.dialect;
    let bad = &stats.bad_lines;
    // A device left streaming by a previous gateway: stop it first.
    link.send("sEN", "LMDscandata", &[(0, 1)]).await?;
    let ident = cola::decode_ident(
        dialect,
        &link.request("sRN", "DeviceIdent", &[], bad).await?,
    )?;
    let scan_config =
        cola::decode_scan_config(dialect, &link.request("sRN", "LMPscancfg", &[], bad).await?)?;
    let range_limits = config.range_limits.unwrap_or_else(|| {
        SICK_RANGES
            .iter()
            .find(|(prefix, ..)| ident.name.starts_with(prefix))
            .map(|&(_, lo, hi)| (lo, hi))
            .unwrap_or_else(|| {
                tracing::warn!(sensor = %config.sensor_id, "unknown SICK model {:?}: set range_min/range_max; assuming 0.05–25 m", ident.name);
                (0.05, 25.0)
            })
    });
    tracing::info!(sensor = %config.sensor_id, "device {:?} {:?}, {:?}", ident.name, ident.version, scan_config);
    let started = link.request("sEN", "LMDscandata", &[(1, 1)], bad).await?;
    cola::expect(dialect, &started, "sEA", "LMDscandata")?;

    let mut clock = ClockMapper::new(
        ClockSettings::default(),
        DeviceClock::COLA,
        100.0 / scan_config.frequency_centi_hz.max(1) as f64,
    );
    // The first scan's geometry is registered; a scan of another geometry ends the session.
    let mut geometry: Option<(i32, u32, usize)> = None;
    loop {
        let (telegram, received) = tokio::select! {
            telegram = link.telegram(bad) => telegram?,
            _ = shutdown.changed() => {
                let _ = link.send("sEN", "LMDscandata", &[(0, 1)]).await;
                return Err(SessionEnd::Shutdown);
            }
        };
        let scan = match cola::decode_scan(dialect, &telegram) {
            Ok(scan) => scan,
            Err(ColaError::Unexpected { got, .. }) => {
                tracing::debug!(sensor = %config.sensor_id, "ignoring telegram {got}");
                continue;
            }
            Err(ColaError::Status(status)) => {
                stats.error_statuses.inc();
                tracing::warn!(sensor = %config.sensor_id, "scan dropped: device status {status:#06x}");
                continue;
            }
            Err(e) => {
                bad.inc();
                tracing::debug!(sensor = %config.sensor_id, "scan dropped: {e}");
                continue;
            }
        };
        let d = &scan.distances;
        let shape = (d.start_angle, d.step, d.values.len());
        match geometry {
            None => {
                sink.geometry(
                    &config.sensor_id,
                    &ident.name,
                    &cola_geometry(&scan, range_limits)?,
                );
                geometry = Some(shape);
            }
            Some(g) if g != shape => {
                return Err(SessionEnd::Device(format!(
                    "the scan geometry changed from {g:?} to {shape:?}"
                )));
            }
            Some(_) => {}
        }
        let stamp = clock.stamp_sent(
            scan.scan_start_us as u64,
            scan.transmission_us as u64,
            received,
        );
        publish_clock(stats, &clock);
        stats.scans_read.inc();
        let scale = |c: &cola::Channel, v: u32| v as f32 * c.scale + c.offset;
        sink.scan(ScanIn {
            sensor_id: config.sensor_id.clone(),
            stamp,
            // 0 is the device's "no echo".
            ranges: d
                .values
                .iter()
                .map(|&v| {
                    if v == 0 {
                        f32::NAN
                    } else {
                        scale(d, v) / 1000.0
                    }
                })
                .collect(),
            intensities: scan
                .intensities
                .as_ref()
                .filter(|_| config.intensities)
                .map(|c| c.values.iter().map(|&v| scale(c, v)).collect()),
            pose: None,
        });
    }
}
