//! The gateway process: one driver task per sensor appending to the spool, the uploader
//! posting from it, sensor registration, Prometheus metrics on a local port, and SIGTERM
//! handling (drivers stop, the spool drains for `drain_timeout_s`, the rest stays spooled).

use std::sync::{Arc, Mutex};
use std::time::Duration;

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::registry::Registry;
use serde_json::{Value, json};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpListener;
use tokio::sync::{Notify, mpsc, watch};

use crate::config::{GatewayConfig, SensorConfig};
use lidarspace_model::wire::{BINARY_CONTENT_TYPE, ScanIn, encode_binary};

use crate::driver::{self, DriverConfig, DriverStats, ScanSink};
use crate::scip::Specs;
use crate::spool::Spool;
use crate::uploader::{self, UploadStats, UploaderConfig};

/// Segment size of the spool.
const SPOOL_SEGMENT_BYTES: u64 = 16 << 20;

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct SensorLabel {
    sensor: String,
}

/// Appends the drivers' scans to the spool and queues registrations.
struct SpoolSink {
    spool: Arc<Mutex<Spool>>,
    pushed: Arc<Notify>,
    registrations: mpsc::Sender<(String, Specs)>,
    spool_errors: Counter,
}

impl ScanSink for SpoolSink {
    fn specs(&self, sensor_id: &str, specs: &Specs) {
        // Bounded: one registration per connect; a full queue only skips a re-check.
        let _ = self
            .registrations
            .try_send((sensor_id.to_string(), specs.clone()));
    }

    fn scan(&self, scan: ScanIn) {
        // The spool's record is a one-scan binary batch: the uploader concatenates them.
        let record = match encode_binary(std::slice::from_ref(&scan)) {
            Ok(r) => r,
            Err(e) => {
                tracing::error!(sensor = %scan.sensor_id, "scan not encodable: {e}");
                self.spool_errors.inc();
                return;
            }
        };
        let pushed = self.spool.lock().map(|mut s| s.push(&record));
        match pushed {
            Ok(Ok(())) => self.pushed.notify_one(),
            Ok(Err(e)) => {
                self.spool_errors.inc();
                tracing::error!(sensor = %scan.sensor_id, "spool write failed, scan lost: {e}");
            }
            Err(_) => {
                self.spool_errors.inc();
            }
        }
    }
}

/// Runs the gateway until SIGTERM or SIGINT.
pub async fn run(config: GatewayConfig) -> Result<(), String> {
    let token = config.token()?;
    let spool = Spool::open(
        &config.spool_dir,
        config.spool_max_bytes,
        SPOOL_SEGMENT_BYTES,
    )
    .map_err(|e| format!("spool {}: {e}", config.spool_dir.display()))?;
    tracing::info!(
        "spool {}: {} scans waiting",
        config.spool_dir.display(),
        spool.depth()
    );
    let spool = Arc::new(Mutex::new(spool));
    let pushed = Arc::new(Notify::new());
    let (shutdown_tx, shutdown) = watch::channel(false);

    let mut registry = Registry::with_prefix("lidarspace_gateway");
    let families = Families::register(&mut registry);
    let upload_stats = UploadStats::default();
    registry.register(
        "scans_posted",
        "Scans the server acknowledged",
        upload_stats.scans_posted.clone(),
    );
    registry.register(
        "scans_rejected",
        "Scans the server rejected as invalid (dropped)",
        upload_stats.scans_rejected.clone(),
    );
    registry.register(
        "post_retries",
        "POSTs retried",
        upload_stats.post_retries.clone(),
    );
    registry.register(
        "post_latency_seconds",
        "POST round trip",
        upload_stats.post_latency.clone(),
    );
    let spool_gauges = SpoolGauges::default();
    registry.register(
        "spool_depth",
        "Scans in the spool not yet acknowledged",
        spool_gauges.depth.clone(),
    );
    registry.register(
        "spool_bytes",
        "Bytes of the spool's files",
        spool_gauges.bytes.clone(),
    );
    registry.register(
        "spool_dropped",
        "Scans dropped because the spool was full",
        spool_gauges.dropped.clone(),
    );
    let spool_errors = Counter::default();
    registry.register(
        "spool_errors",
        "Scans lost to spool write or encoding errors",
        spool_errors.clone(),
    );

    let listener = TcpListener::bind(&config.metrics_bind)
        .await
        .map_err(|e| format!("metrics_bind {}: {e}", config.metrics_bind))?;
    let metrics_addr = listener.local_addr().map_err(|e| e.to_string())?;
    println!("metrics on http://{metrics_addr}/metrics");
    tokio::spawn(serve_metrics(
        listener,
        Arc::new(registry),
        spool.clone(),
        spool_gauges,
    ));

    let (reg_tx, reg_rx) = mpsc::channel(64);
    tokio::spawn(register_sensors(config.clone(), token.clone(), reg_rx));
    let sink: Arc<dyn ScanSink> = Arc::new(SpoolSink {
        spool: spool.clone(),
        pushed: pushed.clone(),
        registrations: reg_tx,
        spool_errors,
    });
    let mut drivers = Vec::new();
    for sensor in &config.sensors {
        let stats = families.for_sensor(&sensor.id);
        drivers.push(tokio::spawn(driver::run(
            driver_config(sensor),
            sink.clone(),
            stats,
            shutdown.clone(),
        )));
    }
    let syncing = spool.clone();
    tokio::spawn(async move {
        loop {
            tokio::time::sleep(Duration::from_secs(1)).await;
            if let Ok(Err(e)) = syncing.lock().map(|mut s| s.sync()) {
                tracing::warn!("spool sync failed: {e}");
            }
        }
    });
    tokio::spawn(async move {
        wait_for_signal().await;
        tracing::info!("stopping: draining the spool");
        let _ = shutdown_tx.send(true);
    });
    let uploader_config = UploaderConfig {
        server: config.server.clone(),
        room_id: config.room_id.clone(),
        token,
        max_scans_per_post: config.max_scans_per_post,
        max_bytes_per_post: 4 << 20,
        drain_timeout: Duration::from_secs_f64(config.drain_timeout_s),
        content_type: BINARY_CONTENT_TYPE.to_string(),
    };
    uploader::run(
        spool.clone(),
        pushed,
        uploader_config,
        upload_stats,
        shutdown,
    )
    .await;
    for d in drivers {
        let _ = tokio::time::timeout(Duration::from_secs(2), d).await;
    }
    let left = spool.lock().map(|mut s| {
        let _ = s.sync();
        s.depth()
    });
    tracing::info!("stopped; {} scans stay spooled", left.unwrap_or(0));
    Ok(())
}

fn driver_config(sensor: &SensorConfig) -> DriverConfig {
    DriverConfig {
        sensor_id: sensor.id.clone(),
        address: sensor.address.clone(),
        intensities: sensor.intensities,
        stall_timeout: Duration::from_secs(2),
    }
}

async fn wait_for_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = term.recv() => {}
                    _ = tokio::signal::ctrl_c() => {}
                }
            }
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}

/// The per-sensor metric families.
struct Families {
    scans_read: Family<SensorLabel, Counter>,
    bad_lines: Family<SensorLabel, Counter>,
    reconnects: Family<SensorLabel, Counter>,
    error_statuses: Family<SensorLabel, Counter>,
    clock_offset: Family<SensorLabel, Gauge<f64, std::sync::atomic::AtomicU64>>,
    clock_drift: Family<SensorLabel, Gauge<f64, std::sync::atomic::AtomicU64>>,
}

impl Families {
    fn register(registry: &mut Registry) -> Families {
        let f = Families {
            scans_read: Family::default(),
            bad_lines: Family::default(),
            reconnects: Family::default(),
            error_statuses: Family::default(),
            clock_offset: Family::default(),
            clock_drift: Family::default(),
        };
        registry.register(
            "scans_read",
            "Good scans read from the sensor",
            f.scans_read.clone(),
        );
        registry.register(
            "bad_lines",
            "Scans dropped for a bad line (checksum, character, length)",
            f.bad_lines.clone(),
        );
        registry.register(
            "reconnects",
            "Sessions with the sensor that ended and were retried",
            f.reconnects.clone(),
        );
        registry.register(
            "error_statuses",
            "Error statuses the sensor answered while streaming",
            f.error_statuses.clone(),
        );
        registry.register(
            "clock_offset_seconds",
            "Host minus sensor clock",
            f.clock_offset.clone(),
        );
        registry.register(
            "clock_drift",
            "Drift of the host clock against the sensor's, s/s",
            f.clock_drift.clone(),
        );
        f
    }

    fn for_sensor(&self, id: &str) -> Arc<DriverStats> {
        let l = SensorLabel {
            sensor: id.to_string(),
        };
        Arc::new(DriverStats {
            scans_read: self.scans_read.get_or_create(&l).clone(),
            bad_lines: self.bad_lines.get_or_create(&l).clone(),
            reconnects: self.reconnects.get_or_create(&l).clone(),
            error_statuses: self.error_statuses.get_or_create(&l).clone(),
            clock_offset: self.clock_offset.get_or_create(&l).clone(),
            clock_drift: self.clock_drift.get_or_create(&l).clone(),
        })
    }
}

#[derive(Clone, Default)]
struct SpoolGauges {
    depth: Gauge,
    bytes: Gauge,
    dropped: Gauge,
}

/// A minimal HTTP/1.1 responder: every request gets the metrics text.
async fn serve_metrics(
    listener: TcpListener,
    registry: Arc<Registry>,
    spool: Arc<Mutex<Spool>>,
    gauges: SpoolGauges,
) {
    loop {
        let Ok((mut stream, _)) = listener.accept().await else {
            continue;
        };
        let registry = registry.clone();
        let spool = spool.clone();
        let gauges = gauges.clone();
        tokio::spawn(async move {
            let mut request = [0u8; 4096];
            let _ = tokio::time::timeout(Duration::from_secs(5), stream.read(&mut request)).await;
            if let Ok(s) = spool.lock() {
                gauges.depth.set(s.depth() as i64);
                gauges.bytes.set(s.bytes() as i64);
                gauges.dropped.set(s.dropped() as i64);
            }
            let mut text = String::new();
            if prometheus_client::encoding::text::encode(&mut text, &registry).is_err() {
                return;
            }
            let head = format!(
                "HTTP/1.1 200 OK\r\ncontent-type: text/plain; version=0.0.4\r\ncontent-length: {}\r\nconnection: close\r\n\r\n",
                text.len()
            );
            let _ = stream.write_all(head.as_bytes()).await;
            let _ = stream.write_all(text.as_bytes()).await;
        });
    }
}

/// The API.md Sensor body of what a device reports.
pub fn sensor_body(specs: &Specs, pose: (f64, f64, f64)) -> Value {
    json!({
        "model": specs.model,
        "angle_min": specs.step_angle(specs.amin),
        "angle_max": specs.step_angle(specs.amax),
        "angle_increment": specs.angle_increment(),
        "time_increment": specs.time_increment(),
        "scan_time": specs.scan_time(),
        "range_min": specs.dmin_mm as f64 / 1000.0,
        "range_max": specs.dmax_mm as f64 / 1000.0,
        "pose": {"x": pose.0, "y": pose.1, "theta": pose.2},
    })
}

/// Registers (or, without the right, checks) each sensor's geometry as its device reports it.
async fn register_sensors(
    config: GatewayConfig,
    token: String,
    mut rx: mpsc::Receiver<(String, Specs)>,
) {
    let Ok(client) = reqwest::Client::builder()
        .timeout(Duration::from_secs(10))
        .build()
    else {
        return;
    };
    let base = format!(
        "{}/api/v1/rooms/{}/sensors",
        config.server.trim_end_matches('/'),
        config.room_id
    );
    while let Some((id, specs)) = rx.recv().await {
        let hint = config
            .sensors
            .iter()
            .find(|s| s.id == id)
            .and_then(|s| s.pose);
        let registered = async {
            let list: Value = client
                .get(&base)
                .bearer_auth(&token)
                .send()
                .await
                .ok()?
                .json()
                .await
                .ok()?;
            list.get("sensors")?
                .as_array()?
                .iter()
                .find(|s| s.get("id").and_then(Value::as_str) == Some(&id))
                .cloned()
        }
        .await;
        let pose = match (hint, registered.as_ref().and_then(|s| s.get("pose"))) {
            (Some(p), _) => (p.x, p.y, p.theta),
            (None, Some(p)) => (
                p["x"].as_f64().unwrap_or(0.0),
                p["y"].as_f64().unwrap_or(0.0),
                p["theta"].as_f64().unwrap_or(0.0),
            ),
            (None, None) => {
                tracing::warn!(sensor = %id, "no pose in the config and none registered: registering at the room's origin");
                (0.0, 0.0, 0.0)
            }
        };
        if !config.register_sensors {
            continue;
        }
        let body = sensor_body(&specs, pose);
        match client
            .put(format!("{base}/{id}"))
            .bearer_auth(&token)
            .json(&body)
            .send()
            .await
        {
            Ok(r) if r.status().is_success() => tracing::info!(sensor = %id, "registered: {body}"),
            Ok(r) if r.status().as_u16() == 403 => {
                tracing::info!(sensor = %id, "the token may not register sensors; the registered geometry is used")
            }
            Ok(r) => {
                tracing::warn!(sensor = %id, "registration answered {}: {}", r.status(), r.text().await.unwrap_or_default())
            }
            Err(e) => tracing::warn!(sensor = %id, "registration failed: {e}"),
        }
    }
}
