//! The real `lidarspace gateway` process of the gateway tests and benchmark, and what the
//! server recorded of its scans.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use lidarspace_gateway::config::DriverKind;
use lidarspace_gateway::emulator::Device;
use serde_json::Value;

use super::{ADMIN, Server};

/// The gateway process with its config in `dir`.
pub struct Gateway {
    pub child: Child,
    pub metrics: String,
}

impl Gateway {
    pub fn start(
        dir: &Path,
        server: &str,
        room_id: &str,
        token: &str,
        devices: &[Device],
    ) -> Gateway {
        let addresses: Vec<String> = devices.iter().map(|d| d.addr.to_string()).collect();
        Gateway::start_at(dir, server, room_id, token, devices, &addresses)
    }

    /// The gateway reading `devices[i]` at `addresses[i]` (e.g. a serial port).
    pub fn start_at(
        dir: &Path,
        server: &str,
        room_id: &str,
        token: &str,
        devices: &[Device],
        addresses: &[String],
    ) -> Gateway {
        std::fs::write(dir.join("token"), format!("{token}\n")).expect("token file");
        let mut config = format!(
            "server = \"{server}\"\nroom_id = \"{room_id}\"\ntoken_file = \"{}\"\nspool_dir = \"{}\"\n\
             metrics_bind = \"127.0.0.1:0\"\ndrain_timeout_s = 5\n",
            dir.join("token").display(),
            dir.join("spool").display()
        );
        for (d, address) in devices.iter().zip(addresses) {
            config.push_str(&format!(
                "[[sensor]]\nid = \"{}\"\ndriver = \"{}\"\naddress = \"{address}\"\n",
                d.sensor_id,
                d.protocol.name(),
            ));
            if d.protocol != DriverKind::Scip {
                // The simulated UTM-30LX's limits (a SICK's telegrams do not carry them).
                config.push_str("range_min = 0.1\nrange_max = 30.0\n");
            }
        }
        std::fs::write(dir.join("gateway.toml"), config).expect("config");
        let mut child = Command::new(env!("CARGO_BIN_EXE_lidarspace"))
            .args(["gateway", "--config"])
            .arg(dir.join("gateway.toml"))
            .env("RUST_LOG", "warn")
            .env_remove("LIDARSPACE_TOKEN")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("the gateway starts");
        let stdout = child.stdout.take().expect("stdout");
        let mut lines = std::io::BufRead::lines(std::io::BufReader::new(stdout));
        let metrics = loop {
            let line = lines
                .next()
                .expect("the gateway prints its metrics address")
                .expect("readable");
            if let Some(url) = line.strip_prefix("metrics on ") {
                break url.trim().to_string();
            }
        };
        std::thread::spawn(move || for _ in lines {});
        Gateway { child, metrics }
    }

    /// The sum over sensors of a metric.
    pub async fn metric(&self, name: &str) -> f64 {
        let text = reqwest::get(&self.metrics)
            .await
            .expect("metrics")
            .text()
            .await
            .expect("text");
        text.lines()
            .filter(|l| l.starts_with(&format!("lidarspace_gateway_{name}")) && !l.starts_with('#'))
            .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
            .sum()
    }

    /// CPU seconds (user + system) the gateway has used, from /proc (clock ticks of 10 ms).
    pub fn cpu_seconds(&self) -> f64 {
        let stat =
            std::fs::read_to_string(format!("/proc/{}/stat", self.child.id())).unwrap_or_default();
        let after_name = stat.rsplit(')').next().unwrap_or_default();
        let fields: Vec<&str> = after_name.split_whitespace().collect();
        let ticks = |i: usize| {
            fields
                .get(i)
                .and_then(|f| f.parse::<f64>().ok())
                .unwrap_or(0.0)
        };
        // utime and stime are fields 14 and 15 of the line, 12 and 13 after the name.
        (ticks(11) + ticks(12)) / 100.0
    }

    pub fn sigterm(mut self) -> std::process::ExitStatus {
        let pid = self.child.id().to_string();
        Command::new("kill")
            .args(["-TERM", &pid])
            .status()
            .expect("kill runs");
        for _ in 0..300 {
            if let Ok(Some(status)) = self.child.try_wait() {
                return status;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        panic!("the gateway did not exit within 15 s of SIGTERM");
    }

    pub fn sigkill(mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for Gateway {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// (sensor id, stamp) of every scan the server holds in `session`, from its recording.
pub async fn recorded(server: &Server, session: &str) -> BTreeMap<String, Vec<f64>> {
    let resp = server
        .client
        .get(server.url(&format!("/api/v1/sessions/{session}/scans")))
        .bearer_auth(ADMIN)
        .send()
        .await
        .expect("recording");
    let text = resp.text().await.expect("text");
    let mut out: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    for line in text.lines().filter(|l| !l.is_empty()) {
        let batch: Value = serde_json::from_str(line).expect("NDJSON");
        for scan in batch["scans"].as_array().expect("scans") {
            out.entry(scan["sensor_id"].as_str().expect("id").to_string())
                .or_default()
                .push(scan["stamp"].as_f64().expect("stamp"));
        }
    }
    for stamps in out.values_mut() {
        stamps.sort_by(f64::total_cmp);
    }
    out
}

/// The gateway's stamps against the emulators' true beam-0 host times.
#[derive(Clone, Copy, Debug, Default)]
pub struct StampErrors {
    /// Largest |stamp − truth|, seconds.
    pub worst: f64,
    /// Mean of stamp − truth, seconds.
    pub mean: f64,
    /// RMS of the scan-to-scan change of stamp − truth, seconds.
    pub jitter: f64,
    /// Scans compared.
    pub scans: usize,
}

/// Pairs each device's good sent scans with the stamps the server stored for its sensor
/// (both in order; the counts must match) and measures the errors.
pub fn stamp_errors(
    devices: &[Device],
    sent: &[Vec<lidarspace_gateway::emulator::SentScan>],
    stored: &BTreeMap<String, Vec<f64>>,
) -> StampErrors {
    let mut e = StampErrors::default();
    let (mut sum, mut jitter_sq, mut jitter_n) = (0.0, 0.0, 0usize);
    for (device, sent) in devices.iter().zip(sent) {
        let truth: Vec<f64> = sent
            .iter()
            .filter(|s| s.good())
            .map(|s| s.host_stamp)
            .collect();
        let stamps = stored.get(&device.sensor_id).cloned().unwrap_or_default();
        assert_eq!(
            stamps.len(),
            truth.len(),
            "{}: scans stored",
            device.sensor_id
        );
        let mut last_error = None;
        for (stamp, truth) in stamps.iter().zip(&truth) {
            let error = stamp - truth;
            e.worst = e.worst.max(error.abs());
            sum += error;
            e.scans += 1;
            if let Some(last) = last_error {
                jitter_sq += (error - last) * (error - last);
                jitter_n += 1;
            }
            last_error = Some(error);
        }
    }
    e.mean = sum / e.scans.max(1) as f64;
    e.jitter = (jitter_sq / jitter_n.max(1) as f64).sqrt();
    e
}

/// A pseudo-terminal pair standing in for a Hokuyo's USB serial port (CDC-ACM): the
/// gateway opens the slave side by its path as it would `/dev/ttyACM0`, and two
/// threads carry the bytes between the master side and the emulated device's TCP
/// port, so the same emulator speaks SCIP over the "serial line".
pub struct SerialBridge {
    /// The slave's path, e.g. `/dev/pts/7`.
    pub path: String,
    /// Held open so that the master never reads EIO while the gateway reconnects.
    _slave: std::os::fd::OwnedFd,
}

impl SerialBridge {
    pub fn to_device(device: std::net::SocketAddr) -> SerialBridge {
        let pty = nix::pty::openpty(None, None).expect("a pseudo-terminal pair");
        let path = nix::unistd::ttyname(&pty.slave)
            .expect("the slave's name")
            .display()
            .to_string();
        let master = std::fs::File::from(pty.master);
        let tcp = std::net::TcpStream::connect(device).expect("the emulated device");
        let _ = tcp.set_nodelay(true);
        let (mut master_in, mut tcp_out) = (
            master.try_clone().expect("master clone"),
            tcp.try_clone().expect("tcp clone"),
        );
        std::thread::spawn(move || {
            // The gateway's commands, to the device.
            let _ = std::io::copy(&mut master_in, &mut tcp_out);
        });
        let (mut master_out, mut tcp_in) = (master, tcp);
        std::thread::spawn(move || {
            // The device's answers and scans, to the gateway.
            let _ = std::io::copy(&mut tcp_in, &mut master_out);
        });
        SerialBridge {
            path,
            _slave: pty.slave,
        }
    }

    /// The address `gateway.toml` gives the sensor.
    pub fn address(&self) -> String {
        format!("serial://{}", self.path)
    }
}
