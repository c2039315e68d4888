//! End to end: SCIP 2.0 emulators (the simulator's scans with the device's timing and
//! encoding) → the real `lidarspace gateway` process → the real server binary.

mod common;

use std::collections::{BTreeMap, HashSet};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use common::{ADMIN, Server, temp_db};
use lidarspace_core::sim::{Scenario, Simulator, scenarios};
use lidarspace_gateway::emulator::{Device, DeviceOptions, Faults, emulate_room, host_now};
use serde_json::{Value, json};
use tokio::net::{TcpListener, TcpStream};

const SEED: u64 = 18;

/// The gateway process with its config in `dir`.
struct Gateway {
    child: Child,
    metrics: String,
}

impl Gateway {
    fn start(dir: &Path, server: &str, room_id: &str, token: &str, devices: &[Device]) -> Gateway {
        std::fs::write(dir.join("token"), format!("{token}\n")).expect("token file");
        let mut config = format!(
            "server = \"{server}\"\nroom_id = \"{room_id}\"\ntoken_file = \"{}\"\nspool_dir = \"{}\"\n\
             metrics_bind = \"127.0.0.1:0\"\ndrain_timeout_s = 5\n",
            dir.join("token").display(),
            dir.join("spool").display()
        );
        for d in devices {
            config.push_str(&format!(
                "[[sensor]]\nid = \"{}\"\ndriver = \"scip\"\naddress = \"{}\"\n",
                d.sensor_id, d.addr
            ));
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
    async fn metric(&self, name: &str) -> f64 {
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
    fn cpu_seconds(&self) -> f64 {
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

    fn sigterm(mut self) -> std::process::ExitStatus {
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

    fn sigkill(mut self) {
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

/// A TCP proxy in front of the server that can be taken down (an outage the gateway
/// cannot tell from the server being gone: connections refused... or cut).
struct Proxy {
    url: String,
    up: Arc<AtomicBool>,
    generation: tokio::sync::watch::Sender<u64>,
}

impl Proxy {
    async fn start(target: String) -> Proxy {
        let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
        let url = format!("http://{}", listener.local_addr().expect("addr"));
        let up = Arc::new(AtomicBool::new(true));
        let (generation, gen_rx) = tokio::sync::watch::channel(0u64);
        let target = target.trim_start_matches("http://").to_string();
        let up2 = up.clone();
        tokio::spawn(async move {
            loop {
                let Ok((inbound, _)) = listener.accept().await else {
                    continue;
                };
                if !up2.load(Ordering::SeqCst) {
                    drop(inbound);
                    continue;
                }
                let target = target.clone();
                let mut gen_rx = gen_rx.clone();
                tokio::spawn(async move {
                    let Ok(outbound) = TcpStream::connect(&target).await else {
                        return;
                    };
                    let (mut ri, mut wi) = inbound.into_split();
                    let (mut ro, mut wo) = outbound.into_split();
                    tokio::select! {
                        _ = tokio::io::copy(&mut ri, &mut wo) => {}
                        _ = tokio::io::copy(&mut ro, &mut wi) => {}
                        _ = gen_rx.changed() => {}
                    }
                });
            }
        });
        Proxy {
            url,
            up,
            generation,
        }
    }

    fn set_up(&self, up: bool) {
        self.up.store(up, Ordering::SeqCst);
        if !up {
            self.generation.send_modify(|g| *g += 1);
        }
    }
}

/// The scenario, shortened to `walking_s` after the empty lead.
fn scenario(walking_s: f64) -> Scenario {
    let mut s = scenarios::line();
    s.duration_s = s.empty_lead_s + walking_s;
    s
}

/// (sensor id, stamp) of every scan the server holds in `session`, from its recording.
async fn recorded(server: &Server, session: &str) -> BTreeMap<String, Vec<f64>> {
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

async fn session_of(server: &Server, room: &str) -> Value {
    let (status, list) = server
        .get(&format!("/api/v1/rooms/{room}/sessions"), Some(ADMIN))
        .await;
    assert_eq!(status, 200, "{list}");
    list["sessions"][0].clone()
}

/// Waits until the room's session has accepted `expected` scans (or the time is up) and
/// every accepted scan is processed.
async fn wait_accepted(server: &Server, room: &str, expected: i64, seconds: u64) -> Value {
    for _ in 0..seconds * 10 {
        let s = session_of(server, room).await;
        if let Some(id) = s["id"].as_str() {
            let (_, s) = server
                .get(&format!("/api/v1/sessions/{id}"), Some(ADMIN))
                .await;
            if s["scans_accepted"].as_i64() >= Some(expected) {
                return server.wait_processed(id).await;
            }
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    session_of(server, room).await
}

/// Gateway stamps are the emulator's true beam-0 host times to well under a millisecond;
/// bad lines are counted and never posted; the 24-bit wrap is crossed without a jump;
/// values and lines split across TCP segments decode; and the tracks equal those of the
/// same scans posted directly with their true stamps.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn gateway_scans_match_direct_posts_within_the_stamp_mapping() {
    let (_db_dir, db) = temp_db();
    let server = Server::start(&db, &[]);
    let scenario = scenario(8.0);
    let room = server.scenario_room(&scenario).await;
    let token = server.token("ingest", &room).await;
    let host_start = host_now() + 3.0;
    let options = vec![
        // The counter wraps 4 s in; lines arrive in pieces.
        DeviceOptions {
            counter_start_ms: (1 << 24) - 4_000,
            drift_ppm: 40.0,
            faults: Faults {
                split_writes: true,
                ..Faults::default()
            },
        },
        DeviceOptions {
            faults: Faults {
                bad_checksum_every: Some(25),
                ..Faults::default()
            },
            ..DeviceOptions::default()
        },
        DeviceOptions {
            drift_ppm: -25.0,
            ..DeviceOptions::default()
        },
    ];
    let devices = emulate_room(scenario.clone(), SEED, host_start, options)
        .await
        .expect("emulators");
    let dir = tempfile::tempdir().expect("dir");
    let gateway = Gateway::start(dir.path(), &server.base, &room, &token, &devices);

    tokio::time::sleep(Duration::from_secs_f64(
        host_start + scenario.duration_s - host_now() + 1.0,
    ))
    .await;
    let sent: Vec<_> = devices.iter().map(Device::sent).collect();
    let good: usize = sent
        .iter()
        .map(|s| s.iter().filter(|x| !x.corrupted).count())
        .sum();
    let corrupted: usize = sent
        .iter()
        .map(|s| s.iter().filter(|x| x.corrupted).count())
        .sum();
    assert!(corrupted > 5, "{corrupted} corrupted scans");
    let expected_scans = (scenario.duration_s / 0.025) as usize * 3;
    assert!(
        good + corrupted + 6 >= expected_scans,
        "only {} of {expected_scans} scans sent",
        good + corrupted
    );
    let session = wait_accepted(&server, &room, good as i64, 20).await;
    assert_eq!(gateway.metric("bad_lines").await as usize, corrupted);
    let cpu = gateway.cpu_seconds();
    let streamed_s = scenario.duration_s;
    println!(
        "gateway CPU: {cpu:.2} s over {streamed_s:.0} s of 3 sensors at 40 Hz = {:.1} % of a core per sensor",
        cpu / streamed_s / 3.0 * 100.0
    );
    assert!(gateway.sigterm().success());
    assert_eq!(
        session["scans_accepted"].as_i64(),
        Some(good as i64),
        "{session}"
    );
    let session_id = session["id"].as_str().expect("id").to_string();

    // Stamps against the true host times.
    let stored = recorded(&server, &session_id).await;
    let mut worst = 0.0f64;
    let (mut jitter_sq, mut jitter_n) = (0.0, 0usize);
    for (device, sent) in devices.iter().zip(&sent) {
        let truth: Vec<f64> = sent
            .iter()
            .filter(|s| !s.corrupted)
            .map(|s| s.host_stamp)
            .collect();
        let stamps = &stored[&device.sensor_id];
        assert_eq!(stamps.len(), truth.len(), "{}", device.sensor_id);
        let mut last_error = None;
        for (stamp, truth) in stamps.iter().zip(&truth) {
            let error = stamp - truth;
            worst = worst.max(error.abs());
            if let Some(last) = last_error {
                jitter_sq += (error - last) * (error - last);
                jitter_n += 1;
            }
            last_error = Some(error);
        }
        let max_step = stamps
            .windows(2)
            .map(|w| w[1] - w[0])
            .fold(0.0f64, f64::max);
        assert!(
            max_step < 0.0255 * 2.0,
            "{}: a jump of {max_step} s",
            device.sensor_id
        );
    }
    let wrapped =
        sent[0].iter().any(|s| s.counter_ms < 1000) && sent[0][0].counter_ms > (1 << 24) - 5000;
    assert!(wrapped, "the first device's counter crossed the wrap");
    let jitter = (jitter_sq / jitter_n as f64).sqrt();
    println!(
        "gateway stamps: worst offset error {:.3} ms, jitter {:.4} ms RMS over {jitter_n} scans",
        worst * 1e3,
        jitter * 1e3
    );
    assert!(worst < 1.0e-3, "worst stamp error {worst} s");
    assert!(jitter < 1.0e-4, "jitter {jitter} s RMS");

    // The same scans posted directly, with their true stamps, into a second room.
    let direct_room = server.scenario_room(&scenario).await;
    let direct_session = server.open_session(&direct_room).await;
    let kept: HashSet<(usize, u64)> = sent
        .iter()
        .enumerate()
        .flat_map(|(i, s)| {
            s.iter()
                .filter(|x| !x.corrupted)
                .map(move |x| (i, x.sim_stamp.to_bits()))
        })
        .collect();
    let mut pending: Vec<Vec<Value>> = vec![Vec::new(); 3];
    for sim in Simulator::new(scenario.clone(), SEED) {
        let i = sim.scan.sensor;
        let sim_stamp = sim.scan.stamp - scenario.start_stamp;
        if !kept.contains(&(i, sim_stamp.to_bits())) {
            continue;
        }
        let ranges: Vec<Option<f32>> = sim
            .scan
            .ranges
            .iter()
            .map(|r| r.is_finite().then_some(*r))
            .collect();
        pending[i].push(json!({"sensor_id": scenario.sensors[i].id, "stamp": host_start + sim_stamp, "ranges": ranges}));
        if pending[i].len() == 4 {
            let scans = std::mem::take(&mut pending[i]);
            let (status, body) = server
                .post(
                    &format!("/api/v1/sessions/{direct_session}/scans"),
                    Some(ADMIN),
                    json!({"scans": scans}),
                )
                .await;
            assert_eq!(status, 202, "{body}");
        }
    }
    for scans in pending.into_iter().filter(|p| !p.is_empty()) {
        let (status, body) = server
            .post(
                &format!("/api/v1/sessions/{direct_session}/scans"),
                Some(ADMIN),
                json!({"scans": scans}),
            )
            .await;
        assert_eq!(status, 202, "{body}");
    }
    server.wait_processed(&direct_session).await;
    let via_gateway = server.track_points(&session_id, 10_000).await;
    let direct = server.track_points(&direct_session, 10_000).await;
    assert!(!direct.is_empty(), "the direct session has tracks");
    assert_eq!(via_gateway.len(), direct.len(), "track points");
    let ids = |p: &[(u64, f64, f64, f64)]| p.iter().map(|x| x.0).collect::<HashSet<_>>().len();
    assert_eq!(ids(&via_gateway), ids(&direct), "tracks");
    let mut worst_m = 0.0f64;
    for (g, d) in via_gateway.iter().zip(&direct) {
        assert!((g.1 - d.1).abs() < 2.0e-3, "point times {} vs {}", g.1, d.1);
        worst_m = worst_m.max(((g.2 - d.2).powi(2) + (g.3 - d.3).powi(2)).sqrt());
    }
    println!(
        "tracks via the gateway vs direct: {} points, worst position difference {:.2} mm",
        direct.len(),
        worst_m * 1e3
    );
    assert!(worst_m < 0.01, "positions differ by up to {worst_m} m");
}

/// A 30 s server outage in the middle loses no scan; a gateway SIGKILL during the outage
/// and a restart lose none the spool held; a device error status and a disconnect are
/// recovered from.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_outage_and_a_gateway_sigkill_lose_nothing_spooled() {
    let (_db_dir, db) = temp_db();
    let server = Server::start(&db, &[]);
    let proxy = Proxy::start(server.base.clone()).await;
    let scenario = scenario(40.0);
    let room = server.scenario_room(&scenario).await;
    let token = server.token("ingest", &room).await;
    let host_start = host_now() + 3.0;
    let options = vec![
        DeviceOptions {
            faults: Faults {
                error_status_at: Some(200),
                ..Faults::default()
            },
            ..DeviceOptions::default()
        },
        DeviceOptions {
            faults: Faults {
                disconnect_at: Some(300),
                ..Faults::default()
            },
            ..DeviceOptions::default()
        },
        DeviceOptions::default(),
    ];
    let devices = emulate_room(scenario.clone(), SEED, host_start, options)
        .await
        .expect("emulators");
    let dir = tempfile::tempdir().expect("dir");
    let gateway = Gateway::start(dir.path(), &proxy.url, &room, &token, &devices);

    let at = |t: f64| {
        tokio::time::sleep(Duration::from_secs_f64(
            (host_start + t - host_now()).max(0.0),
        ))
    };
    at(8.0).await;
    proxy.set_up(false);
    let outage_start = host_now();
    at(20.0).await;
    let read_before_kill = gateway.metric("scans_read").await;
    assert!(
        gateway.metric("spool_depth").await > 1000.0,
        "the spool fills during the outage"
    );
    let kill_at = host_now();
    gateway.sigkill();
    let gateway = Gateway::start(dir.path(), &proxy.url, &room, &token, &devices);
    at(38.0).await;
    proxy.set_up(true);
    let outage_s = host_now() - outage_start;
    assert!(outage_s >= 30.0, "outage of {outage_s} s");
    at(scenario.duration_s + 1.0).await;

    let sent: Vec<f64> = devices
        .iter()
        .flat_map(|d| d.sent())
        .map(|s| s.host_stamp)
        .collect();
    let session = wait_accepted(&server, &room, sent.len() as i64, 60).await;
    let session_id = session["id"].as_str().expect("id").to_string();
    let stored = recorded(&server, &session_id).await;
    let stored_count: usize = stored.values().map(Vec::len).sum();
    assert!(
        stored_count as f64 >= read_before_kill,
        "{stored_count} stored, {read_before_kill} read before the kill"
    );
    // Every scan the devices sent is stored, except those in flight when the gateway was
    // killed (written to its socket but never read) and until it reconnected.
    let mut missing = 0;
    for (device, stamps) in devices.iter().map(|d| (d, &stored[&d.sensor_id])) {
        for s in device.sent() {
            let found = stamps.iter().any(|t| (t - s.host_stamp).abs() < 2.0e-3);
            if !found {
                missing += 1;
                assert!(
                    s.host_stamp > kill_at - 0.5 && s.host_stamp < kill_at + 3.0,
                    "{}: scan at {:.3} s lost outside the kill window",
                    device.sensor_id,
                    s.host_stamp - host_start
                );
            }
        }
    }
    assert!(
        gateway.metric("reconnects").await >= 2.0,
        "the error status and the disconnect reconnected"
    );
    println!(
        "outage {outage_s:.1} s, gateway SIGKILLed and restarted: {stored_count} scans stored, {missing} lost in the kill window"
    );
    assert!(gateway.sigterm().success());
}
