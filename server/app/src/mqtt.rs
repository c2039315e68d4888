//! The MQTT publisher: zone events and periodic counts to a configured broker.
//!
//! Events are read from the `zone_events` table in commit order (so MQTT carries
//! exactly the stored events, with their deterministic ids) and handed to the
//! client at QoS 1 only while it is connected; the client's request queue is
//! bounded (`queue`), so a slow or absent broker holds up only this task, which
//! then stops reading further rows: nothing waits in memory beyond the queue and
//! the pipeline never waits for it. Every `counts_interval` (wall clock: a
//! delivery matter), each open session's newest counts go out, one retained
//! message per zone; when the queue is full they are skipped and counted (the
//! next ones replace them).
//!
//! The session is persistent (clean session off, fixed client id), so what was
//! in flight at a disconnect is sent again on resume when the broker kept the
//! session. Lost connections are retried with exponential backoff (0.1 s doubling
//! to 10 s). `mqtts://` connects over TLS (rustls with the `ring` provider; the
//! broker's certificate is checked against `--mqtt-ca-file` or the platform's
//! roots, and its name against the URL's host); an optional username and password
//! either way.
//!
//! Topics come from a template with `{room}`, `{session}`, `{zone}` and `{type}`
//! (`enter`, `exit`, `crossing`, `loitering`, `over_capacity`, or `counts`).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use rumqttc::tokio_rustls::rustls;
use rumqttc::{AsyncClient, Event, MqttOptions, Packet, QoS, TlsConfiguration, Transport};

use crate::metrics::Metrics;
use crate::session::Sessions;
use crate::store::Store;

/// Where and how to publish.
#[derive(Clone, Debug)]
pub struct MqttSettings {
    /// Broker host.
    pub host: String,
    /// Broker port.
    pub port: u16,
    /// The client id (also names the broker's persistent session).
    pub client_id: String,
    /// Username and password, when the broker wants them.
    pub credentials: Option<(String, String)>,
    /// Topic template, e.g. `lidarspace/{room}/{zone}/{type}`.
    pub topic: String,
    /// How often each open session's counts are published.
    pub counts_interval: Duration,
    /// Messages the client holds before it has sent them (its request queue).
    pub queue: usize,
    /// TLS (an `mqtts://` URL): whom to trust, set by [`MqttSettings::trust`].
    pub tls: Option<Arc<rustls::ClientConfig>>,
}

/// The `--mqtt-*` flags as given.
#[derive(clap::Args, Clone, Debug)]
struct MqttFlags {
    /// MQTT broker for zone events and counts, `mqtt://host[:port]` or `mqtts://host[:port]` (TLS); none: not published.
    #[arg(long, env = "LIDARSPACE_MQTT_URL")]
    mqtt_url: Option<String>,
    /// Topic template: `{room}`, `{session}`, `{zone}` and `{type}` (an event's type or `counts`).
    #[arg(
        long,
        env = "LIDARSPACE_MQTT_TOPIC",
        default_value = "lidarspace/{room}/{zone}/{type}"
    )]
    mqtt_topic: String,
    /// MQTT client id; it also names the broker's persistent session.
    #[arg(long, env = "LIDARSPACE_MQTT_CLIENT_ID", default_value = "lidarspace")]
    mqtt_client_id: String,
    /// PEM file of the CA certificates an `mqtts://` broker's certificate must chain to (default: the platform's roots).
    #[arg(long, env = "LIDARSPACE_MQTT_CA_FILE")]
    mqtt_ca_file: Option<std::path::PathBuf>,
    /// MQTT username (its password from LIDARSPACE_MQTT_PASSWORD, never the command line).
    #[arg(long, env = "LIDARSPACE_MQTT_USERNAME")]
    mqtt_username: Option<String>,
    /// How often each open session's zone counts are published (retained).
    #[arg(long, env = "LIDARSPACE_MQTT_COUNTS_INTERVAL", default_value = "10s", value_parser = crate::config::positive_duration)]
    mqtt_counts_interval: Duration,
    /// MQTT messages held before they are sent (the client's bounded queue).
    #[arg(long, env = "LIDARSPACE_MQTT_QUEUE", default_value_t = 1000, value_parser = clap::value_parser!(u32).range(1..=1_000_000))]
    mqtt_queue: u32,
}

impl MqttFlags {
    fn settings(self) -> Result<Option<MqttSettings>, String> {
        let Some(url) = &self.mqtt_url else {
            return Ok(None);
        };
        let mut settings = MqttSettings::parse(url, &self.mqtt_topic)
            .map_err(|e| format!("--mqtt-url/--mqtt-topic: {e}"))?;
        settings.client_id = self.mqtt_client_id;
        settings.counts_interval = self.mqtt_counts_interval;
        settings.queue = self.mqtt_queue as usize;
        if let Some(ca_file) = &self.mqtt_ca_file {
            settings
                .trust(ca_file)
                .map_err(|e| format!("--mqtt-ca-file: {e}"))?;
        }
        if let Some(user) = self.mqtt_username {
            let password = std::env::var("LIDARSPACE_MQTT_PASSWORD").unwrap_or_default();
            settings.credentials = Some((user, password));
        }
        Ok(Some(settings))
    }
}

/// Where zone events and counts are published: the `--mqtt-*` flags, checked (URL, topic,
/// CA file) while the command line is parsed.
#[derive(Clone, Debug)]
pub struct MqttOutput {
    /// None: no broker named, nothing published.
    pub settings: Option<MqttSettings>,
}

impl clap::FromArgMatches for MqttOutput {
    fn from_arg_matches(matches: &clap::ArgMatches) -> Result<Self, clap::Error> {
        let settings = <MqttFlags as clap::FromArgMatches>::from_arg_matches(matches)?
            .settings()
            .map_err(|e| clap::Error::raw(clap::error::ErrorKind::ValueValidation, e))?;
        Ok(MqttOutput { settings })
    }

    fn update_from_arg_matches(&mut self, matches: &clap::ArgMatches) -> Result<(), clap::Error> {
        *self = Self::from_arg_matches(matches)?;
        Ok(())
    }
}

impl clap::Args for MqttOutput {
    fn augment_args(command: clap::Command) -> clap::Command {
        <MqttFlags as clap::Args>::augment_args(command)
    }

    fn augment_args_for_update(command: clap::Command) -> clap::Command {
        <MqttFlags as clap::Args>::augment_args_for_update(command)
    }
}

/// The placeholders a topic template may use.
const PLACEHOLDERS: [&str; 4] = ["{room}", "{session}", "{zone}", "{type}"];
/// Rows read per pass.
const BATCH: i64 = 256;
/// Pause when no new event is stored (or the broker is away).
const IDLE: Duration = Duration::from_millis(100);
const BACKOFF_FIRST: Duration = Duration::from_millis(100);
const BACKOFF_MAX: Duration = Duration::from_secs(10);

impl MqttSettings {
    /// Settings from a `mqtt://host[:port]` URL (port 1883 by default) or an
    /// `mqtts://host[:port]` one (TLS, port 8883, trusting the platform's roots
    /// until [`MqttSettings::trust`] names a CA file) and a topic template; an
    /// error says what is wrong.
    pub fn parse(url: &str, topic: &str) -> Result<MqttSettings, String> {
        let parsed = reqwest::Url::parse(url).map_err(|e| format!("`{url}` is not a URL: {e}"))?;
        let tls = match parsed.scheme() {
            "mqtt" | "tcp" => false,
            "mqtts" | "ssl" => true,
            other => return Err(format!("scheme `{other}` is not mqtt:// or mqtts://")),
        };
        let host = parsed
            .host_str()
            .filter(|h| !h.is_empty())
            .ok_or_else(|| format!("`{url}` names no host"))?
            .to_string();
        check_topic(topic)?;
        let tls = if tls { Some(tls_config(None)?) } else { None };
        Ok(MqttSettings {
            port: parsed
                .port()
                .unwrap_or(if tls.is_some() { 8883 } else { 1883 }),
            host,
            client_id: "lidarspace".into(),
            credentials: None,
            topic: topic.to_string(),
            counts_interval: Duration::from_secs(10),
            queue: 1000,
            tls,
        })
    }

    /// Trusts only the CA certificates of the PEM file `ca_file` for the broker's
    /// certificate; an error when the URL was not `mqtts://` or the file has none.
    pub fn trust(&mut self, ca_file: &std::path::Path) -> Result<(), String> {
        if self.tls.is_none() {
            return Err("a CA file is for mqtts:// URLs".into());
        }
        self.tls = Some(tls_config(Some(ca_file))?);
        Ok(())
    }
}

/// A TLS client configuration (ring, TLS 1.2 and 1.3, no client certificate)
/// trusting the certificates of `ca_file`, or the platform's roots.
fn tls_config(ca_file: Option<&std::path::Path>) -> Result<Arc<rustls::ClientConfig>, String> {
    use rustls::pki_types::CertificateDer;
    use rustls::pki_types::pem::PemObject;
    let mut roots = rustls::RootCertStore::empty();
    match ca_file {
        Some(path) => {
            let certs = CertificateDer::pem_file_iter(path)
                .and_then(|certs| certs.collect::<Result<Vec<_>, _>>())
                .map_err(|e| format!("CA file `{}`: {e}", path.display()))?;
            let (added, _) = roots.add_parsable_certificates(certs);
            if added == 0 {
                return Err(format!(
                    "CA file `{}` holds no usable certificate",
                    path.display()
                ));
            }
        }
        None => {
            // Unreadable platform certificates are skipped: a broker they would have vouched
            // for then fails its handshake, which the log and `lidarspace_mqtt_connected` tell.
            let found = rustls_native_certs::load_native_certs();
            for e in &found.errors {
                tracing::warn!(error = %e, "a platform CA certificate could not be read");
            }
            roots.add_parsable_certificates(found.certs);
        }
    }
    // ring, deliberately: rustls deprecates its provider for lacking post-quantum key
    // exchange, but the other one (aws-lc-rs) is a long cmake C build.
    #[allow(deprecated)]
    let provider = rustls::crypto::ring::default_provider();
    let config = rustls::ClientConfig::builder_with_provider(Arc::new(provider))
        .with_safe_default_protocol_versions()
        .map_err(|e| format!("TLS: {e}"))?
        .with_root_certificates(roots)
        .with_no_client_auth();
    Ok(Arc::new(config))
}

/// A template is a valid topic name once filled: no wildcards, no empty template.
fn check_topic(template: &str) -> Result<(), String> {
    if template.is_empty() || template.contains(['+', '#', '\0']) {
        return Err(format!(
            "topic template `{template}` must be non-empty without `+`, `#` or NUL"
        ));
    }
    let mut rest = template.to_string();
    for p in PLACEHOLDERS {
        rest = rest.replace(p, "");
    }
    if rest.contains(['{', '}']) {
        return Err(format!(
            "topic template `{template}` may only use {}",
            PLACEHOLDERS.join(", ")
        ));
    }
    Ok(())
}

/// The topic of one message. Values never add levels or wildcards (`/`, `+`, `#`
/// and NUL become `_`), so every topic is a valid topic name.
fn topic(template: &str, room: &str, session: &str, zone: i64, kind: &str) -> String {
    let level = |v: &str| v.replace(['/', '+', '#', '\0'], "_");
    template
        .replace("{room}", &level(room))
        .replace("{session}", &level(session))
        .replace("{zone}", &zone.to_string())
        .replace("{type}", &level(kind))
}

/// Starts the publisher; it runs until the runtime stops.
pub fn spawn(store: Store, sessions: Sessions, metrics: Metrics, settings: MqttSettings) {
    let mut options = MqttOptions::new(&settings.client_id, &settings.host, settings.port);
    options
        .set_keep_alive(Duration::from_secs(15))
        .set_clean_session(false);
    if let Some((user, password)) = &settings.credentials {
        options.set_credentials(user, password);
    }
    if let Some(config) = &settings.tls {
        options.set_transport(Transport::tls_with_config(TlsConfiguration::Rustls(
            config.clone(),
        )));
    }
    let (client, mut eventloop) = AsyncClient::new(options, settings.queue.max(1));
    let connected = Arc::new(AtomicBool::new(false));
    let up = connected.clone();
    let loop_metrics = metrics.clone();
    let broker = format!("{}:{}", settings.host, settings.port);
    // The event loop: connection, acknowledgements, reconnects.
    tokio::spawn(async move {
        let mut backoff = BACKOFF_FIRST;
        loop {
            match eventloop.poll().await {
                Ok(Event::Incoming(Packet::ConnAck(_))) => {
                    tracing::info!(%broker, "connected to the MQTT broker");
                    backoff = BACKOFF_FIRST;
                    up.store(true, Ordering::Release);
                    loop_metrics.mqtt_connected.set(1);
                }
                Ok(Event::Incoming(Packet::PubAck(_))) => {
                    loop_metrics.mqtt_acked.inc();
                }
                Ok(_) => {}
                Err(e) => {
                    if up.swap(false, Ordering::AcqRel) {
                        tracing::warn!(%broker, error = %e, "lost the MQTT broker; reconnecting");
                    } else {
                        tracing::debug!(%broker, error = %e, "MQTT broker not reached");
                    }
                    loop_metrics.mqtt_connected.set(0);
                    loop_metrics.mqtt_reconnects.inc();
                    tokio::time::sleep(backoff).await;
                    backoff = (backoff * 2).min(BACKOFF_MAX);
                }
            }
        }
    });
    tokio::spawn(async move {
        // Events stored from now on; older ones went out before (or are in the API).
        let mut cursor = loop {
            match store.newest_zone_event_row().await {
                Ok(row) => break row,
                Err(e) => {
                    tracing::warn!(error = %e, "reading zone events failed; retrying");
                    tokio::time::sleep(Duration::from_secs(1)).await;
                }
            }
        };
        let mut counts_due = tokio::time::Instant::now() + settings.counts_interval;
        loop {
            if tokio::time::Instant::now() >= counts_due {
                counts_due = tokio::time::Instant::now() + settings.counts_interval;
                publish_counts(&client, &sessions, &metrics, &settings.topic);
            }
            if let Ok(newest) = store.newest_zone_event_row().await {
                metrics.mqtt_backlog.set(newest - cursor);
            }
            if !connected.load(Ordering::Acquire) {
                tokio::time::sleep(IDLE).await;
                continue;
            }
            let rows = match store.zone_events_after(cursor, BATCH).await {
                Ok(rows) => rows,
                Err(e) => {
                    tracing::warn!(error = %e, "reading zone events failed; retrying");
                    tokio::time::sleep(Duration::from_secs(1)).await;
                    continue;
                }
            };
            if rows.is_empty() {
                tokio::time::sleep(IDLE).await;
                continue;
            }
            for row in rows {
                let payload = format!(
                    r#"{{"room_id":{},"session_id":{},"event":{}}}"#,
                    serde_json::Value::from(row.room_id.as_str()),
                    serde_json::Value::from(row.session_id.as_str()),
                    row.event_json
                );
                let to = topic(
                    &settings.topic,
                    &row.room_id,
                    &row.session_id,
                    row.zone_id,
                    &row.kind,
                );
                // Waits while the queue is full: the table is the backlog.
                if client
                    .publish(to, QoS::AtLeastOnce, false, payload)
                    .await
                    .is_err()
                {
                    tracing::error!("the MQTT event loop stopped; events are no longer published");
                    return;
                }
                metrics.mqtt_published.inc();
                cursor = row.row;
            }
        }
    });
}

/// Each open session's newest counts, one retained message per zone; skipped
/// (and counted) when the queue is full.
fn publish_counts(client: &AsyncClient, sessions: &Sessions, metrics: &Metrics, template: &str) {
    for handle in sessions.open_handles() {
        let Some(counts) = handle.newest_counts() else {
            continue;
        };
        for zone in &counts.zones {
            let payload = serde_json::json!({
                "room_id": handle.room_id(),
                "session_id": handle.id(),
                "stamp": counts.stamp,
                "counts": zone,
            });
            let zone_id = i64::try_from(zone.zone_id).unwrap_or(i64::MAX);
            let to = topic(template, handle.room_id(), handle.id(), zone_id, "counts");
            match client.try_publish(to, QoS::AtLeastOnce, true, payload.to_string()) {
                Ok(()) => metrics.mqtt_published.inc(),
                Err(_) => metrics.mqtt_counts_skipped.inc(),
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_and_templates_are_checked() {
        let s = MqttSettings::parse("mqtt://broker.local", "lidarspace/{room}/{zone}/{type}")
            .expect("valid");
        assert_eq!((s.host.as_str(), s.port), ("broker.local", 1883));
        assert_eq!(
            MqttSettings::parse("mqtt://b:1999", "x/{type}")
                .expect("valid")
                .port,
            1999
        );
        let mut tls = MqttSettings::parse("mqtts://b", "x").expect("TLS");
        assert_eq!(tls.port, 8883);
        assert!(tls.tls.is_some());
        assert!(
            tls.trust(std::path::Path::new("/nonexistent/ca.pem"))
                .is_err()
        );
        let mut plain = MqttSettings::parse("mqtt://b", "x").expect("plain");
        assert!(plain.tls.is_none());
        assert!(plain.trust(std::path::Path::new("/etc/hostname")).is_err());
        assert!(MqttSettings::parse("http://b", "x").is_err());
        assert!(MqttSettings::parse("mqtt://b", "x/#").is_err());
        assert!(MqttSettings::parse("mqtt://b", "x/{zone_name}").is_err());
        assert_eq!(
            topic("lidarspace/{room}/{zone}/{type}", "r1", "s1", 7, "enter"),
            "lidarspace/r1/7/enter"
        );
        assert_eq!(
            topic("{room}/{session}/{type}", "a/b+", "#", 1, "exit"),
            "a_b_/_/exit"
        );
    }
}
