//! The SCIP 2.0 driver: one task per sensor that connects, reads the device's geometry,
//! syncs its clock, streams `MD`/`ME` and hands each good scan, stamped in host time, to
//! a sink. Bad lines are counted and the scan dropped; an error status, a stall or a lost
//! connection ends the session (`QT`/`RS` sent where the link still works) and the
//! driver reconnects with exponential backoff.

use std::sync::Arc;
use std::sync::atomic::AtomicU64;
use std::time::Duration;

use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::gauge::Gauge;

use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio::sync::watch;

use lidarspace_model::wire::ScanIn;

use crate::clock::{ClockMapper, ClockSettings};
use crate::emulator::host_now;
use crate::scip::{self, MAX_BLOCK_BYTES, ScanRequest, ScipError, Specs};

/// Metrics of one sensor's driver (handles into the gateway's registry).
#[derive(Clone, Debug, Default)]
pub struct DriverStats {
    /// Good scans handed to the spool.
    pub scans_read: Counter,
    /// Scans dropped for a bad line (checksum, character, length).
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
    /// `host:port` of the device.
    pub address: String,
    /// Ask for intensities (`ME`).
    pub intensities: bool,
    /// No data for this long ends the session.
    pub stall_timeout: Duration,
}

/// Receives the driver's output.
pub trait ScanSink: Send + Sync {
    /// The device's geometry, after every (re)connect.
    fn specs(&self, sensor_id: &str, specs: &Specs);
    /// One good scan.
    /// A scan with its host stamp; ranges in metres, NaN = the device's error code, +Inf = beyond `DMAX`.
    fn scan(&self, scan: ScanIn);
}

/// Why a session ended.
#[derive(Debug, thiserror::Error)]
enum SessionEnd {
    #[error("i/o: {0}")]
    Io(#[from] std::io::Error),
    #[error("SCIP: {0}")]
    Scip(#[from] ScipError),
    #[error("{0}")]
    Device(String),
    #[error("no data for {0:?}")]
    Stall(Duration),
    #[error("shutting down")]
    Shutdown,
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
        let end = match TcpStream::connect(&config.address).await {
            Ok(stream) => {
                let _ = stream.set_nodelay(true);
                session(stream, &config, sink.as_ref(), &stats, &mut shutdown).await
            }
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

/// A framed connection to a device.
struct Link<S> {
    stream: S,
    buffer: Vec<u8>,
    stall_timeout: Duration,
}

impl<S: AsyncRead + AsyncWrite + Unpin> Link<S> {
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
            let mut chunk = [0u8; 16 * 1024];
            let n = tokio::time::timeout(self.stall_timeout, self.stream.read(&mut chunk))
                .await
                .map_err(|_| SessionEnd::Stall(self.stall_timeout))??;
            if n == 0 {
                return Err(SessionEnd::Io(std::io::ErrorKind::UnexpectedEof.into()));
            }
            self.buffer.extend_from_slice(&chunk[..n]);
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

async fn session<S: AsyncRead + AsyncWrite + Unpin>(
    stream: S,
    config: &DriverConfig,
    sink: &dyn ScanSink,
    stats: &DriverStats,
    shutdown: &mut watch::Receiver<bool>,
) -> Result<(), SessionEnd> {
    let mut link = Link {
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
    sink.specs(&config.sensor_id, &specs);

    let mut clock = ClockMapper::new(ClockSettings::default(), specs.scan_time());
    link.command("TM0").await?;
    for _ in 0..10 {
        let sent = host_now();
        let block = link.command("TM1").await?;
        let received = host_now();
        let raw = scip::decode_time(&scip::parse_block(&block)?)?;
        clock.sync(sent, raw, received);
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
        match handle_scan(
            &block,
            &request,
            &specs,
            &mut clock,
            received,
            &config.sensor_id,
        ) {
            Ok(scan) => {
                stats.scans_read.inc();
                if let Some(offset) = clock.offset() {
                    stats.clock_offset.set(offset);
                }
                stats.clock_drift.set(clock.drift());
                sink.scan(scan);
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

/// Decodes one streamed block into a stamped scan.
fn handle_scan(
    block: &[u8],
    request: &ScanRequest,
    specs: &Specs,
    clock: &mut ClockMapper,
    received: f64,
    sensor_id: &str,
) -> Result<ScanIn, ScipError> {
    let parsed = scip::parse_block(block)?;
    let raw = scip::decode_scan(&parsed, request)?;
    Ok(ScanIn {
        sensor_id: sensor_id.to_string(),
        stamp: clock.stamp(raw.timestamp_ms, received),
        ranges: raw.ranges_mm.iter().map(|&mm| specs.range_m(mm)).collect(),
        intensities: raw
            .intensities
            .map(|i| i.iter().map(|&v| v as f32).collect()),
        pose: None,
    })
}
