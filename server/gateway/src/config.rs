//! `gateway.toml`: what the gateway connects to and where it keeps its spool.

use std::path::{Path, PathBuf};

use lidarspace_model::Pose;
use serde::Deserialize;

/// The whole configuration file.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct GatewayConfig {
    /// The server, e.g. `http://10.0.0.5:8080`.
    pub server: String,
    /// The room the sensors stand in.
    pub room_id: String,
    /// A file holding the ingest token; without it, `LIDARSPACE_TOKEN` is read.
    pub token_file: Option<PathBuf>,
    /// The spool directory.
    pub spool_dir: PathBuf,
    /// Cap on the spool's bytes (default 2 GiB: about an hour of three UTM-30LX at 40 Hz).
    #[serde(default = "default_spool_bytes")]
    pub spool_max_bytes: u64,
    /// Where Prometheus metrics are served (default `127.0.0.1:9108`).
    #[serde(default = "default_metrics")]
    pub metrics_bind: String,
    /// Most scans per POST (default 12: a few per sensor).
    #[serde(default = "default_batch")]
    pub max_scans_per_post: usize,
    /// Seconds SIGTERM lets the spool drain before exiting (default 5).
    #[serde(default = "default_drain")]
    pub drain_timeout_s: f64,
    /// Register each sensor's geometry from what the device reports (needs an admin token;
    /// with an ingest token the registration is only checked). Default true.
    #[serde(default = "default_true")]
    pub register_sensors: bool,
    #[serde(rename = "sensor")]
    pub sensors: Vec<SensorConfig>,
}

/// One sensor.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SensorConfig {
    /// The sensor id in the room (1 to 64 of `A-Z a-z 0-9 . _ -`).
    pub id: String,
    /// The device's protocol.
    pub driver: DriverKind,
    /// `host:port` (a UST-10LX listens on 192.168.0.10:10940, a SICK on port 2111 for
    /// CoLa-A and 2112 for CoLa-B), or a Hokuyo's USB serial port as
    /// `serial:///dev/ttyACM0` (SCIP only).
    pub address: String,
    /// Baud rate of a serial port (default 115200; a CDC-ACM device ignores it).
    #[serde(default = "default_baud")]
    pub baud: u32,
    /// Ask for intensities (Hokuyo: `ME` instead of `MD`; SICK: post the `RSSI1` channel).
    #[serde(default)]
    pub intensities: bool,
    /// Valid ranges of a SICK in metres (its telegrams do not carry them); by default from
    /// the model (TiM5xx/7xx 0.05–25 m, LMS1xx 0.5–20 m).
    pub range_min: Option<f64>,
    pub range_max: Option<f64>,
    /// The sensor's pose in the room; without it a registered pose is kept.
    pub pose: Option<Pose>,
}

/// The protocol a sensor speaks.
#[derive(Clone, Copy, Debug, Deserialize, PartialEq, Eq)]
pub enum DriverKind {
    /// Hokuyo SCIP 2.0 (URG, UTM, UST series).
    #[serde(rename = "scip")]
    Scip,
    /// SICK CoLa-A, ASCII (TiM5xx/7xx, LMS1xx; TCP 2111).
    #[serde(rename = "cola-a")]
    ColaA,
    /// SICK CoLa-B, binary (TCP 2112).
    #[serde(rename = "cola-b")]
    ColaB,
}

impl DriverKind {
    /// The name `gateway.toml` gives it.
    pub fn name(self) -> &'static str {
        match self {
            DriverKind::Scip => "scip",
            DriverKind::ColaA => "cola-a",
            DriverKind::ColaB => "cola-b",
        }
    }
}

fn default_spool_bytes() -> u64 {
    2 << 30
}
fn default_metrics() -> String {
    "127.0.0.1:9108".into()
}
fn default_batch() -> usize {
    12
}
fn default_drain() -> f64 {
    5.0
}
fn default_baud() -> u32 {
    115_200
}
fn default_true() -> bool {
    true
}

impl GatewayConfig {
    /// Reads and checks a configuration file; errors name the file and the field.
    pub fn load(path: &Path) -> Result<GatewayConfig, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let config: GatewayConfig =
            toml::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
        config
            .check()
            .map_err(|e| format!("{}: {e}", path.display()))?;
        Ok(config)
    }

    fn check(&self) -> Result<(), String> {
        if self.sensors.is_empty() {
            return Err("no [[sensor]]".into());
        }
        for (i, s) in self.sensors.iter().enumerate() {
            let valid_id = (1..=64).contains(&s.id.len())
                && s.id
                    .bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b"._-".contains(&b));
            if !valid_id {
                return Err(format!(
                    "sensor[{i}].id {:?}: 1 to 64 of A-Z a-z 0-9 . _ -",
                    s.id
                ));
            }
            match crate::serial::device_path(&s.address) {
                Some(path) if !path.starts_with('/') => {
                    return Err(format!(
                        "sensor[{i}].address {:?}: a serial port is serial:// and an absolute path, e.g. serial:///dev/ttyACM0",
                        s.address
                    ));
                }
                Some(_) if s.driver != DriverKind::Scip => {
                    return Err(format!(
                        "sensor[{i}].address {:?}: serial ports are for driver = \"scip\"; a SICK is host:port",
                        s.address
                    ));
                }
                Some(_) if s.baud == 0 => {
                    return Err(format!("sensor[{i}].baud: must be above 0"));
                }
                Some(_) => {}
                None if s.address.starts_with('/') => {
                    return Err(format!(
                        "sensor[{i}].address {:?}: write a serial port as serial://{}",
                        s.address, s.address
                    ));
                }
                None => {}
            }
            match (s.range_min, s.range_max) {
                (None, None) => {}
                (Some(lo), Some(hi))
                    if lo.is_finite() && hi.is_finite() && 0.0 <= lo && lo < hi => {}
                _ => {
                    return Err(format!(
                        "sensor[{i}].range_min/range_max: both, with 0 <= range_min < range_max"
                    ));
                }
            }
            if self.sensors[..i].iter().any(|o| o.id == s.id) {
                return Err(format!("sensor[{i}].id {:?} appears twice", s.id));
            }
        }
        if !(self.drain_timeout_s.is_finite() && self.drain_timeout_s >= 0.0) {
            return Err("drain_timeout_s must be a non-negative number".into());
        }
        if self.max_scans_per_post == 0 {
            return Err("max_scans_per_post must be at least 1".into());
        }
        Ok(())
    }

    /// The ingest token: the file's first line, else `LIDARSPACE_TOKEN`.
    pub fn token(&self) -> Result<String, String> {
        let token = match &self.token_file {
            Some(path) => std::fs::read_to_string(path)
                .map_err(|e| format!("token_file {}: {e}", path.display()))?
                .lines()
                .next()
                .unwrap_or_default()
                .trim()
                .to_string(),
            None => std::env::var("LIDARSPACE_TOKEN")
                .map_err(|_| "no token: set token_file or LIDARSPACE_TOKEN".to_string())?,
        };
        if token.is_empty() {
            return Err("the token is empty".into());
        }
        Ok(token)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_config_of_three_sensors_reads_and_bad_fields_are_named() {
        let text = r#"
server = "http://127.0.0.1:8080"
room_id = "r1"
spool_dir = "/var/lib/lidarspace-gateway"
[[sensor]]
id = "ust-a"
driver = "scip"
address = "192.168.0.10:10940"
pose = { x = 0.2, y = 0.2, theta = 0.785 }
[[sensor]]
id = "ust-b"
driver = "scip"
address = "192.168.0.11:10940"
"#;
        let config: GatewayConfig = toml::from_str(text).expect("parses");
        assert!(config.check().is_ok());
        assert_eq!(config.sensors.len(), 2);
        assert_eq!(config.sensors[0].driver, DriverKind::Scip);
        let sick = text.replacen(
            "\"scip\"",
            "\"cola-b\"\nrange_min = 0.05\nrange_max = 25.0",
            1,
        );
        let config: GatewayConfig = toml::from_str(&sick).expect("parses");
        assert!(config.check().is_ok());
        assert_eq!(config.sensors[0].driver, DriverKind::ColaB);
        let err = toml::from_str::<GatewayConfig>(&text.replacen("\"scip\"", "\"urg\"", 1))
            .expect_err("unknown driver");
        assert!(err.to_string().contains("driver"), "{err}");
        assert_eq!(config.max_scans_per_post, 12);
        let bad = text.replace("\"ust-b\"", "\"ust a\"");
        let config: GatewayConfig = toml::from_str(&bad).expect("parses");
        assert!(config.check().expect_err("bad id").contains("sensor[1].id"));
        let err = toml::from_str::<GatewayConfig>(&text.replace("room_id", "room"))
            .expect_err("unknown field");
        assert!(err.to_string().contains("room"), "{err}");
    }

    #[test]
    fn serial_ports_are_absolute_serial_addresses_of_scip_sensors() {
        let text = |address: &str, driver: &str| {
            format!(
                "server = \"http://127.0.0.1:8080\"\nroom_id = \"r1\"\nspool_dir = \"/tmp/s\"\n\
                 [[sensor]]\nid = \"utm\"\ndriver = \"{driver}\"\naddress = \"{address}\"\n"
            )
        };
        let check = |address: &str, driver: &str| {
            toml::from_str::<GatewayConfig>(&text(address, driver))
                .expect("parses")
                .check()
        };
        let config: GatewayConfig =
            toml::from_str(&text("serial:///dev/ttyACM0", "scip")).expect("parses");
        assert!(config.check().is_ok());
        assert_eq!(config.sensors[0].baud, 115_200);
        assert!(
            check("/dev/ttyACM0", "scip")
                .expect_err("bare path")
                .contains("serial:///dev/ttyACM0")
        );
        assert!(
            check("serial://ttyACM0", "scip")
                .expect_err("relative")
                .contains("absolute")
        );
        assert!(
            check("serial:///dev/ttyACM0", "cola-a")
                .expect_err("SICK")
                .contains("scip")
        );
    }
}
