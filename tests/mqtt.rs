//! MQTT publishing against the real binary and Debian's `mosquitto` (issue 19),
//! started by the test on a free port with a password file and persistence: a
//! real subscriber gets every stored zone event once on its topic
//! (`lidarspace/{room}/{zone}/{type}`), retained counts per zone, and the events
//! stored while the broker was down after it is back (reconnect with backoff,
//! QoS 1 on persistent sessions); and over TLS (`mqtts://`) to a listener with a
//! certificate the `openssl` CLI signs at test time with a CA of its own.

use crate::common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use common::{Server, temp_db};
use rumqttc::{AsyncClient, Event, MqttOptions, Packet, QoS};
use serde_json::Value;

/// A `mosquitto` of the test's own, on `port`, with users from a password file
/// and its state kept in `dir` (so sessions survive a restart).
struct Broker {
    child: Child,
}

impl Broker {
    fn start(dir: &Path, port: u16) -> Broker {
        Broker::start_with(dir, port, "")
    }

    /// `extra` is appended to the configuration (e.g. another listener).
    /// `user root`: started as root (as in CI), mosquitto otherwise drops to the
    /// `mosquitto` user, cannot write its state into the test's private directory,
    /// and forgets the watcher's session over a restart, so the events published
    /// before the watcher is back are lost.
    fn start_with(dir: &Path, port: u16, extra: &str) -> Broker {
        let conf = dir.join("mosquitto.conf");
        std::fs::write(
            &conf,
            format!(
                "listener {port} 127.0.0.1\nallow_anonymous false\npassword_file {pw}\n\
                 persistence true\npersistence_location {dir}/\nuser root\n{extra}",
                pw = dir.join("passwd").display(),
                dir = dir.display()
            ),
        )
        .expect("conf");
        let mut child = Command::new(mosquitto())
            .arg("-c")
            .arg(&conf)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("mosquitto starts");
        // Ready once it accepts connections.
        for _ in 0..100 {
            if std::net::TcpStream::connect(("127.0.0.1", port)).is_ok() {
                return Broker { child };
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = child.kill();
        let _ = child.wait();
        panic!("mosquitto did not listen on {port}");
    }

    /// Stops it like an operator would (SIGTERM: it saves its sessions).
    fn stop(mut self) {
        let _ = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status();
        let _ = self.child.wait();
    }
}

impl Drop for Broker {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn mosquitto() -> PathBuf {
    ["/usr/sbin/mosquitto", "/usr/bin/mosquitto"]
        .iter()
        .map(PathBuf::from)
        .find(|p| p.exists())
        .expect("mosquitto is installed (apt-get install mosquitto)")
}

fn free_port() -> u16 {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
    listener.local_addr().expect("addr").port()
}

/// What the subscriber got: (topic, payload, retained), and how often it subscribed.
#[derive(Default)]
struct Inbox {
    messages: Vec<(String, Value, bool)>,
    subscribed: usize,
    /// While set, the subscriber stays away (does not reconnect).
    away: bool,
}

/// A real subscriber to `lidarspace/#` (QoS 1, persistent session) that
/// reconnects and subscribes again whenever it connects.
fn subscriber(port: u16) -> Arc<Mutex<Inbox>> {
    let inbox = Arc::new(Mutex::new(Inbox::default()));
    let mut options = MqttOptions::new("watcher", "127.0.0.1", port);
    options
        .set_credentials("watcher", "watcher-pw")
        .set_clean_session(false)
        .set_keep_alive(Duration::from_secs(5));
    let (client, mut eventloop) = AsyncClient::new(options, 100);
    let seen = inbox.clone();
    tokio::spawn(async move {
        loop {
            if seen.lock().unwrap().away {
                tokio::time::sleep(Duration::from_millis(50)).await;
                continue;
            }
            match eventloop.poll().await {
                Ok(Event::Incoming(Packet::ConnAck(_))) => {
                    let _ = client.subscribe("lidarspace/#", QoS::AtLeastOnce).await;
                }
                Ok(Event::Incoming(Packet::SubAck(_))) => seen.lock().unwrap().subscribed += 1,
                Ok(Event::Incoming(Packet::Publish(p))) => {
                    let payload = serde_json::from_slice(&p.payload).unwrap_or(Value::Null);
                    seen.lock()
                        .unwrap()
                        .messages
                        .push((p.topic, payload, p.retain));
                }
                Ok(_) => {}
                Err(_) => tokio::time::sleep(Duration::from_millis(50)).await,
            }
        }
    });
    inbox
}

/// The metric once `good` holds for it (or its value after 10 s).
async fn metric_when(s: &Server, name: &str, good: impl Fn(f64) -> bool) -> f64 {
    for _ in 0..100 {
        let value = s.metric(name).await;
        if good(value) {
            return value;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    s.metric(name).await
}

async fn wait_for(what: &str, mut done: impl FnMut() -> bool) {
    for _ in 0..300 {
        if done() {
            return;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    panic!("timed out waiting for {what}");
}

/// The events the subscriber got for `session`, by id, with how often each came.
fn received(inbox: &Inbox, room: &str, session: &str) -> BTreeMap<String, (usize, Value)> {
    let mut out: BTreeMap<String, (usize, Value)> = BTreeMap::new();
    for (topic, payload, _) in &inbox.messages {
        if payload["session_id"] != session || topic.ends_with("/counts") {
            continue;
        }
        let event = &payload["event"];
        assert_eq!(
            *topic,
            format!(
                "lidarspace/{room}/{}/{}",
                event["zone_id"],
                event["type"].as_str().unwrap_or("")
            ),
            "{payload}"
        );
        let id = event["id"].as_str().expect("id").to_string();
        let entry = out.entry(id).or_insert((0, event.clone()));
        entry.0 += 1;
    }
    out
}

fn assert_every_event_once(inbox: &Inbox, room: &str, session: &str, events: &[Value]) {
    let got = received(inbox, room, session);
    let want: BTreeMap<String, Value> = events
        .iter()
        .map(|e| (e["id"].as_str().expect("id").to_string(), e.clone()))
        .collect();
    assert_eq!(
        got.keys().collect::<Vec<_>>(),
        want.keys().collect::<Vec<_>>()
    );
    for (id, (times, event)) in &got {
        assert_eq!(*times, 1, "{id} came {times} times");
        assert_eq!(event, &want[id]);
    }
}

/// The broker's password file in `dir`: the server's and the watcher's users.
fn write_passwords(dir: &Path) {
    let passwd = dir.join("passwd");
    for (i, (user, password)) in [("lidarspace", "server-pw"), ("watcher", "watcher-pw")]
        .into_iter()
        .enumerate()
    {
        let mut cmd = Command::new("mosquitto_passwd");
        if i == 0 {
            cmd.arg("-c");
        }
        let status = cmd
            .arg("-b")
            .arg(&passwd)
            .args([user, password])
            .status()
            .expect("mosquitto_passwd runs");
        assert!(status.success());
    }
}

/// Runs the `openssl` CLI in `dir`.
fn openssl(dir: &Path, args: &[&str]) {
    let out = Command::new("openssl")
        .args(args)
        .current_dir(dir)
        .output()
        .expect("the openssl CLI runs");
    assert!(
        out.status.success(),
        "openssl {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A self-signed CA (`ca.pem`) and a server certificate it signs for 127.0.0.1
/// (`server.pem`, `server.key`) in `dir`, made by the `openssl` CLI.
fn make_certificates(dir: &Path) {
    let ec = [
        "-newkey",
        "ec",
        "-pkeyopt",
        "ec_paramgen_curve:prime256v1",
        "-nodes",
    ];
    let mut ca = vec![
        "req",
        "-x509",
        "-days",
        "2",
        "-subj",
        "/CN=lidarspace test CA",
    ];
    ca.extend(ec);
    ca.extend(["-keyout", "ca.key", "-out", "ca.pem"]);
    openssl(dir, &ca);
    let mut csr = vec!["req", "-new", "-subj", "/CN=127.0.0.1"];
    csr.extend(ec);
    csr.extend(["-keyout", "server.key", "-out", "server.csr"]);
    openssl(dir, &csr);
    std::fs::write(
        dir.join("server.ext"),
        "basicConstraints=CA:FALSE\nkeyUsage=digitalSignature\nextendedKeyUsage=serverAuth\n\
         subjectAltName=IP:127.0.0.1\n",
    )
    .expect("extensions");
    openssl(
        dir,
        &[
            "x509",
            "-req",
            "-in",
            "server.csr",
            "-CA",
            "ca.pem",
            "-CAkey",
            "ca.key",
            "-CAcreateserial",
            "-days",
            "2",
            "-extfile",
            "server.ext",
            "-out",
            "server.pem",
        ],
    );
    // mosquitto started as root drops to its own user, which must read these (test-only keys).
    use std::os::unix::fs::PermissionsExt;
    for (path, mode) in [(dir.to_path_buf(), 0o755), (dir.join("server.key"), 0o644)] {
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(mode)).expect("chmod");
    }
}

#[tokio::test]
async fn zone_events_reach_a_broker_over_tls_that_is_checked() {
    let broker_dir = tempfile::tempdir().expect("dir");
    write_passwords(broker_dir.path());
    make_certificates(broker_dir.path());
    let (plain, tls) = (free_port(), free_port());
    let dir = broker_dir.path().display();
    let _broker = Broker::start_with(
        broker_dir.path(),
        plain,
        &format!(
            "listener {tls} 127.0.0.1\ncafile {dir}/ca.pem\ncertfile {dir}/server.pem\n\
             keyfile {dir}/server.key\n"
        ),
    );
    for _ in 0..100 {
        if std::net::TcpStream::connect(("127.0.0.1", tls)).is_ok() {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    // The watcher listens on the plain listener; the server publishes over TLS.
    let inbox = subscriber(plain);
    wait_for("the subscriber", || inbox.lock().unwrap().subscribed >= 1).await;
    let url = format!("mqtts://127.0.0.1:{tls}");
    let ca = format!("{dir}/ca.pem");
    let password = [("LIDARSPACE_MQTT_PASSWORD", "server-pw")];

    // Without the test CA (the platform's roots only) the handshake fails: the certificate is checked.
    let (_untrusting_dir, untrusting_db) = temp_db();
    let untrusting = Server::start_with_env(
        &untrusting_db,
        &[
            "--mqtt-url",
            &url,
            "--mqtt-username",
            "lidarspace",
            "--mqtt-client-id",
            "untrusting",
        ],
        &password,
    );
    assert!(
        metric_when(&untrusting, "lidarspace_mqtt_reconnects_total", |v| v
            >= 2.0)
        .await
            >= 2.0
    );
    assert_eq!(untrusting.metric("lidarspace_mqtt_connected").await, 0.0);
    drop(untrusting);

    let (_dir, db) = temp_db();
    let s = Server::start_with_env(
        &db,
        &[
            "--mqtt-url",
            &url,
            "--mqtt-ca-file",
            &ca,
            "--mqtt-username",
            "lidarspace",
        ],
        &password,
    );
    assert_eq!(
        metric_when(&s, "lidarspace_mqtt_connected", |v| v == 1.0).await,
        1.0,
        "logged in over TLS"
    );
    let (room, scenario) = s.zoned_room().await;
    let (session, events) = s.play_closed(&room, scenario).await;
    assert!(!events.is_empty());
    wait_for("the session's events", || {
        received(&inbox.lock().unwrap(), &room, &session).len() >= events.len()
    })
    .await;
    assert_every_event_once(&inbox.lock().unwrap(), &room, &session, &events);
}

#[tokio::test]
async fn zone_events_and_counts_reach_a_real_broker_also_after_an_outage() {
    let broker_dir = tempfile::tempdir().expect("dir");
    write_passwords(broker_dir.path());
    let port = free_port();
    let broker = Broker::start(broker_dir.path(), port);
    let inbox = subscriber(port);
    wait_for("the subscriber", || inbox.lock().unwrap().subscribed >= 1).await;

    let (_dir, db) = temp_db();
    let url = format!("mqtt://127.0.0.1:{port}");
    let s = Server::start_with_env(
        &db,
        &[
            "--mqtt-url",
            &url,
            "--mqtt-username",
            "lidarspace",
            "--mqtt-counts-interval",
            "200ms",
        ],
        &[("LIDARSPACE_MQTT_PASSWORD", "server-pw")],
    );
    assert_eq!(
        metric_when(&s, "lidarspace_mqtt_connected", |v| v == 1.0).await,
        1.0,
        "logged in"
    );

    let (room, scenario) = s.zoned_room().await;

    // Broker up: every event once on its topic, and retained counts per zone.
    let (first, first_events) = s.play_closed(&room, scenario.clone()).await;
    wait_for("the first session's events", || {
        received(&inbox.lock().unwrap(), &room, &first).len() >= first_events.len()
    })
    .await;
    {
        let inbox = inbox.lock().unwrap();
        assert_every_event_once(&inbox, &room, &first, &first_events);
        let counts: Vec<&(String, Value, bool)> = inbox
            .messages
            .iter()
            .filter(|(topic, payload, _)| {
                topic.ends_with("/counts") && payload["session_id"] == first.as_str()
            })
            .collect();
        assert!(
            !counts.is_empty(),
            "counts are published while the session is open"
        );
        for (topic, payload, _) in counts {
            assert_eq!(
                *topic,
                format!("lidarspace/{room}/{}/counts", payload["counts"]["zone_id"]),
                "{payload}"
            );
            assert!(payload["counts"]["occupancy"].is_u64(), "{payload}");
            assert!(payload["stamp"].is_f64(), "{payload}");
        }
    }

    // Broker down: the events are stored, and published once it is back.
    broker.stop();
    assert_eq!(
        metric_when(&s, "lidarspace_mqtt_connected", |v| v == 0.0).await,
        0.0
    );
    let (second, second_events) = s.play_closed(&room, scenario).await;
    assert!(received(&inbox.lock().unwrap(), &room, &second).is_empty());
    // They wait in the table, not in memory: the backlog gauge counts them.
    let waiting = second_events.len() as f64;
    assert!(metric_when(&s, "lidarspace_mqtt_backlog", |v| v >= waiting).await >= waiting);
    // The broker comes back before the watcher does: the server's backlog drains
    // into the broker, which keeps the events for the watcher's session.
    inbox.lock().unwrap().away = true;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let _broker = Broker::start(broker_dir.path(), port);
    // Every stored event handed to the client, then every message it sent acked
    // (read in this order, so the events are among the acknowledged).
    let mut delivered = false;
    for _ in 0..100 {
        if s.metric("lidarspace_mqtt_backlog").await == 0.0 {
            let published = s.metric("lidarspace_mqtt_published_total").await;
            if s.metric("lidarspace_mqtt_acked_total").await >= published {
                delivered = true;
                break;
            }
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert!(
        delivered,
        "the broker acknowledged every event while the watcher was away"
    );
    inbox.lock().unwrap().away = false;
    let mut got_all = false;
    for _ in 0..300 {
        if received(&inbox.lock().unwrap(), &room, &second).len() >= second_events.len() {
            got_all = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    if !got_all {
        // What each side saw, so that a rare stall says where it was.
        let mut figures = Vec::new();
        for name in [
            "lidarspace_mqtt_connected",
            "lidarspace_mqtt_backlog",
            "lidarspace_mqtt_published_total",
            "lidarspace_mqtt_acked_total",
            "lidarspace_mqtt_reconnects_total",
        ] {
            figures.push(format!("{name} {}", s.metric(name).await));
        }
        let inbox = inbox.lock().unwrap();
        panic!(
            "timed out waiting for the second session's events: {} of {} received; the \
             subscriber subscribed {} times and got {} messages; server: {}",
            received(&inbox, &room, &second).len(),
            second_events.len(),
            inbox.subscribed,
            inbox.messages.len(),
            figures.join(", ")
        );
    }
    assert_every_event_once(&inbox.lock().unwrap(), &room, &second, &second_events);
    assert!(s.metric("lidarspace_mqtt_reconnects_total").await >= 1.0);
    assert_eq!(
        metric_when(&s, "lidarspace_mqtt_backlog", |v| v == 0.0).await,
        0.0
    );
    assert_eq!(s.metric("lidarspace_mqtt_connected").await, 1.0);
}
