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
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpListener;
use tokio::sync::{Notify, mpsc, watch};

use crate::config::{GatewayConfig, SensorConfig};
use lidarspace_model::wire::{BINARY_CONTENT_TYPE, ScanIn, encode_binary};
use lidarspace_model::{Pose, Sensor};

use crate::driver::{self, DriverConfig, DriverStats, ScanSink};
use crate::spool::Spool;
use crate::uploader::{self, UploadStats, UploaderConfig};
use lidarspace_core::sensor::SensorModel;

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
    registrations: mpsc::Sender<Registration>,
    spool_errors: Counter,
}

/// A device's report after a connect: sensor id, model name, geometry.
type Registration = (String, String, SensorModel);

impl ScanSink for SpoolSink {
    fn geometry(&self, sensor_id: &str, model_name: &str, geometry: &SensorModel) {
        // Bounded: one registration per connect; a full queue only skips a re-check.
        let _ = self.registrations.try_send((
            sensor_id.to_string(),
            model_name.to_string(),
            geometry.clone(),
        ));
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
    run_until(config, wait_for_signal()).await
}

/// Runs the gateway until `stop` completes (then drains the spool for `drain_timeout_s`).
pub async fn run_until(
    config: GatewayConfig,
    stop: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<(), String> {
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
    let metrics_task = tokio::spawn(serve_metrics(
        listener,
        Arc::new(registry),
        spool.clone(),
        spool_gauges,
    ));

    let (reg_tx, reg_rx) = mpsc::channel(64);
    let registration_task = tokio::spawn(register_sensors(config.clone(), token.clone(), reg_rx));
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
    let sync_task = tokio::spawn(async move {
        loop {
            tokio::time::sleep(Duration::from_secs(1)).await;
            if let Ok(Err(e)) = syncing.lock().map(|mut s| s.sync()) {
                tracing::warn!("spool sync failed: {e}");
            }
        }
    });
    let stop_task = tokio::spawn(async move {
        stop.await;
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
    // In-process callers (`lidarspace demo --via`) go on running: leave nothing behind.
    for task in [metrics_task, registration_task, sync_task, stop_task] {
        task.abort();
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
        driver: sensor.driver,
        address: sensor.address.clone(),
        baud: sensor.baud,
        intensities: sensor.intensities,
        stall_timeout: Duration::from_secs(2),
        range_limits: sensor.range_min.zip(sensor.range_max),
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

/// The API.md Sensor body of what a device reports, at `pose`.
pub fn sensor_body(
    sensor_id: &str,
    model_name: &str,
    geometry: &SensorModel,
    pose: Pose,
) -> Sensor {
    Sensor {
        sensor_id: sensor_id.to_string(),
        model: Some(model_name.to_string()),
        angle_min: geometry.angle_min,
        angle_max: geometry.beam_angle(geometry.beam_count.saturating_sub(1)),
        angle_increment: geometry.angle_increment,
        time_increment: Some(geometry.time_increment),
        scan_time: Some(geometry.scan_time),
        range_min: geometry.range_min,
        range_max: geometry.range_max,
        pose,
    }
}

/// Registers (or, without the right, checks) each sensor's geometry as its device reports it.
async fn register_sensors(
    config: GatewayConfig,
    token: String,
    mut rx: mpsc::Receiver<Registration>,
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
    while let Some((id, model_name, geometry)) = rx.recv().await {
        let hint = config
            .sensors
            .iter()
            .find(|s| s.id == id)
            .and_then(|s| s.pose);
        #[derive(serde::Deserialize)]
        struct SensorList {
            sensors: Vec<Sensor>,
        }
        // Without read scope (an ingest token) the list is refused: the config's pose rules.
        let registered_pose = async {
            let list: SensorList = client
                .get(&base)
                .bearer_auth(&token)
                .send()
                .await
                .ok()?
                .error_for_status()
                .ok()?
                .json()
                .await
                .ok()?;
            list.sensors
                .into_iter()
                .find(|s| s.sensor_id == id)
                .map(|s| s.pose)
        }
        .await;
        let pose = match (hint, registered_pose) {
            (Some(p), _) => p,
            (None, Some(p)) => p,
            (None, None) => {
                tracing::warn!(sensor = %id, "no pose in the config and none registered: registering at the room's origin");
                Pose {
                    x: 0.0,
                    y: 0.0,
                    theta: 0.0,
                }
            }
        };
        if !config.register_sensors {
            continue;
        }
        let body = match serde_json::to_value(sensor_body(&id, &model_name, &geometry, pose)) {
            Ok(body) => body,
            Err(e) => {
                tracing::error!(sensor = %id, "sensor body: {e}");
                continue;
            }
        };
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
