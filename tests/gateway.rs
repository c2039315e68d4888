//! End to end: Hokuyo SCIP 2.0 and SICK CoLa-A/B emulators (the simulator's scans with the
//! device's timing and encoding) → the real `lidarspace gateway` process → the real server.

mod common;

use std::collections::HashSet;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use common::gateway::{Gateway, SerialBridge, recorded, stamp_errors};
use common::{ADMIN, Server, temp_db};
use lidarspace_core::sim::{Scenario, Simulator, scenarios};
use lidarspace_gateway::config::DriverKind;
use lidarspace_gateway::emulator::{
    Device, DeviceOptions, Faults, SentScan, emulate_room, host_now,
};
use serde_json::{Value, json};
use tokio::net::{TcpListener, TcpStream};

const SEED: u64 = 18;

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
                // Only a later outage cuts this connection, not the ones before it.
                gen_rx.borrow_and_update();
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

/// Every device's sent scans once they stop sending (a loaded machine may run the
/// simulator a little behind the host clock).
async fn all_sent(devices: &[Device]) -> Vec<Vec<SentScan>> {
    let total = |d: &[Device]| d.iter().map(|d| d.sent().len()).sum::<usize>();
    for _ in 0..20 {
        let before = total(devices);
        tokio::time::sleep(Duration::from_millis(500)).await;
        if total(devices) == before {
            break;
        }
    }
    devices.iter().map(Device::sent).collect()
}

/// The scenario, shortened to `walking_s` after the empty lead.
fn scenario(walking_s: f64) -> Scenario {
    let mut s = scenarios::line();
    s.duration_s = s.empty_lead_s + walking_s;
    s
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

/// Held by each test of this file for its whole run: each runs a server, a gateway and
/// emulators, and two at once on 2 cores delay deliveries for seconds, while the stamp
/// tests check stamps to a millisecond (a CoLa run beside another test saw 1.12 ms).
static ONE_AT_A_TIME: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// The room's three devices streaming 8 s of walking through the gateway: stamps are the
/// emulator's true beam-0 host times to well under a millisecond; bad lines are counted
/// and never posted; the first device's counter (which `options[0]` starts just below its
/// wrap) is crossed without a jump; and the tracks equal those of the same scans posted
/// directly with their true stamps.
async fn scans_match_direct_posts(
    options: Vec<DeviceOptions>,
    wrap_ticks: u64,
    label: &str,
    link: Link,
) {
    let _alone = ONE_AT_A_TIME.lock().await;
    let (_db_dir, db) = temp_db();
    let server = Server::start(&db, &[]);
    let scenario = scenario(8.0);
    let room = server.scenario_room(&scenario).await;
    let token = server.token("ingest", &room).await;
    let host_start = host_now() + 3.0;
    let devices = emulate_room(scenario.clone(), SEED, host_start, options)
        .await
        .expect("emulators");
    let dir = tempfile::tempdir().expect("dir");
    let bridges: Vec<SerialBridge> = match link {
        Link::Tcp => Vec::new(),
        Link::Serial => devices
            .iter()
            .map(|d| SerialBridge::to_device(d.addr))
            .collect(),
    };
    let gateway = match link {
        Link::Tcp => Gateway::start(dir.path(), &server.base, &room, &token, &devices),
        Link::Serial => {
            let addresses: Vec<String> = bridges.iter().map(SerialBridge::address).collect();
            Gateway::start_at(
                dir.path(),
                &server.base,
                &room,
                &token,
                &devices,
                &addresses,
            )
        }
    };

    tokio::time::sleep(Duration::from_secs_f64(
        host_start + scenario.duration_s - host_now() + 1.0,
    ))
    .await;
    let sent = all_sent(&devices).await;
    let count = |f: fn(&SentScan) -> bool| -> usize {
        sent.iter().map(|s| s.iter().filter(|x| f(x)).count()).sum()
    };
    let good = count(SentScan::good);
    let corrupted = count(|x| x.corrupted);
    let error_statuses = count(|x| x.error_status);
    assert!(corrupted > 5, "{corrupted} corrupted scans");
    let expected_scans = (scenario.duration_s / 0.025) as usize * 3;
    let all: usize = sent.iter().map(Vec::len).sum();
    assert!(
        all as f64 >= 0.95 * expected_scans as f64,
        "only {all} of {expected_scans} scans sent"
    );
    let session = wait_accepted(&server, &room, good as i64, 20).await;
    assert_eq!(gateway.metric("bad_lines").await as usize, corrupted);
    assert_eq!(
        gateway.metric("error_statuses").await as usize,
        error_statuses
    );
    let cpu = gateway.cpu_seconds();
    let streamed_s = scenario.duration_s;
    println!(
        "{label}: gateway CPU {cpu:.2} s over {streamed_s:.0} s of 3 sensors at 40 Hz = {:.1} % of a core per sensor",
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
    let errors = stamp_errors(&devices, &sent, &stored);
    for device in &devices {
        let stamps = &stored[&device.sensor_id];
        let max_step = stamps
            .windows(2)
            .map(|w| w[1] - w[0])
            .fold(0.0f64, f64::max);
        assert!(
            stamps.windows(2).all(|w| w[1] > w[0]) && max_step < 0.0255 * 2.0,
            "{}: stamps not increasing, or a jump of {max_step} s",
            device.sensor_id
        );
    }
    let wrapped = sent[0][0].counter > wrap_ticks / 2
        && sent[0].iter().any(|s| s.counter < wrap_ticks / 1000);
    assert!(wrapped, "the first device's counter crossed the wrap");
    println!(
        "{label}: gateway stamps: worst offset error {:.3} ms, mean {:.3} ms, jitter {:.4} ms RMS over {} scans",
        errors.worst * 1e3,
        errors.mean * 1e3,
        errors.jitter * 1e3,
        errors.scans
    );
    assert!(
        errors.worst < 1.0e-3,
        "worst stamp error {} s",
        errors.worst
    );
    assert!(errors.jitter < 1.0e-4, "jitter {} s RMS", errors.jitter);

    // The same scans posted directly, with their true stamps, into a second room.
    let direct_room = server.scenario_room(&scenario).await;
    let direct_session = server.open_session(&direct_room).await;
    let kept: HashSet<(usize, u64)> = sent
        .iter()
        .enumerate()
        .flat_map(|(i, s)| {
            s.iter()
                .filter(|x| x.good())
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
    let (mut worst_m, mut sum_m) = (0.0f64, 0.0);
    for (g, d) in via_gateway.iter().zip(&direct) {
        // Two sensors' scans less than the mapping error apart can swap order, so a
        // fused frame (and its track point) may come one scan period (25 ms) earlier or later.
        assert!((g.1 - d.1).abs() < 0.026, "point times {} vs {}", g.1, d.1);
        let difference = ((g.2 - d.2).powi(2) + (g.3 - d.3).powi(2)).sqrt();
        worst_m = worst_m.max(difference);
        sum_m += difference;
    }
    let mean_m = sum_m / direct.len() as f64;
    println!(
        "{label}: tracks via the gateway vs direct: {} points, position difference mean {:.2} mm, worst {:.2} mm",
        direct.len(),
        mean_m * 1e3,
        worst_m * 1e3
    );
    // Sub-millisecond stamp differences move the filtered tracks by millimetres; the
    // tracker's gating makes an occasional point differ by a few centimetres.
    assert!(mean_m < 0.005, "positions differ by {mean_m} m on average");
    assert!(worst_m < 0.05, "positions differ by up to {worst_m} m");
}

/// How the gateway reaches the devices.
#[derive(Clone, Copy, PartialEq)]
enum Link {
    Tcp,
    /// A pseudo-terminal per device, as a Hokuyo on USB (CDC-ACM) would be.
    Serial,
}

/// Hokuyo SCIP 2.0: the 24-bit millisecond counter wraps 4 s in; lines arrive in pieces;
/// every 25th scan of the second device has a bad checksum.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn scip_scans_match_direct_posts_within_the_stamp_mapping() {
    scans_match_direct_posts(scip_options(), 1 << 24, "SCIP", Link::Tcp).await;
}

/// The same devices on USB serial (`serial:///dev/pts/N` addresses, opened with
/// `serialport`): the same checks as over TCP.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn scip_over_serial_matches_direct_posts_within_the_stamp_mapping() {
    scans_match_direct_posts(scip_options(), 1 << 24, "SCIP over serial", Link::Serial).await;
}

/// Three SCIP devices: the first's counter wraps 4 s in and its lines arrive in pieces,
/// every 25th scan of the second has a bad checksum, the third drifts the other way.
fn scip_options() -> Vec<DeviceOptions> {
    vec![
        DeviceOptions {
            clock_start_s: ((1u64 << 24) - 4_000) as f64 / 1000.0,
            drift_ppm: 40.0,
            faults: Faults {
                split_writes: true,
                ..Faults::default()
            },
            ..DeviceOptions::default()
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
    ]
}

/// SICK CoLa-A and CoLa-B: the 32-bit microsecond clock wraps 4 s in and telegrams arrive
/// in pieces; CoLa-B telegrams with a bad checksum and CoLa-A ones with a non-hex digit are
/// counted and dropped; a telegram with the device status "error" is counted, not posted.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cola_scans_match_direct_posts_within_the_stamp_mapping() {
    let options = vec![
        DeviceOptions {
            protocol: DriverKind::ColaA,
            clock_start_s: ((1u64 << 32) - 4_000_000) as f64 * 1e-6,
            drift_ppm: 40.0,
            faults: Faults {
                split_writes: true,
                bad_checksum_every: Some(40),
                ..Faults::default()
            },
        },
        DeviceOptions {
            protocol: DriverKind::ColaB,
            faults: Faults {
                bad_checksum_every: Some(25),
                error_status_at: Some(100),
                ..Faults::default()
            },
            ..DeviceOptions::default()
        },
        DeviceOptions {
            protocol: DriverKind::ColaB,
            drift_ppm: -25.0,
            ..DeviceOptions::default()
        },
    ];
    scans_match_direct_posts(options, 1 << 32, "CoLa", Link::Tcp).await;
}

/// A 30 s server outage in the middle loses no scan; a gateway SIGKILL during the outage
/// and a restart lose none the spool held; a device error status and a disconnect are
/// recovered from.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_outage_and_a_gateway_sigkill_lose_nothing_spooled() {
    let _alone = ONE_AT_A_TIME.lock().await;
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
        gateway.metric("reconnects").await >= 2.0,
        "the error status and the disconnect reconnected"
    );
    assert!(
        gateway.metric("spool_depth").await > 1000.0,
        "the spool fills during the outage"
    );
    let kill_at = host_now();
    gateway.sigkill();
    let gateway = Gateway::start(dir.path(), &proxy.url, &room, &token, &devices);
    at(38.5).await;
    proxy.set_up(true);
    let outage_s = host_now() - outage_start;
    assert!(outage_s >= 30.0, "outage of {outage_s} s");
    at(scenario.duration_s + 1.0).await;

    let sent: Vec<f64> = all_sent(&devices)
        .await
        .into_iter()
        .flatten()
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
            // Identifies the scan (a fifth of the period); the stamps' accuracy is measured
            // by the other tests.
            let found = stamps.iter().any(|t| (t - s.host_stamp).abs() < 5.0e-3);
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
    println!(
        "outage {outage_s:.1} s, gateway SIGKILLed and restarted: {stored_count} scans stored, {missing} lost in the kill window"
    );
    assert!(gateway.sigterm().success());
}

/// `lidarspace demo --via scip` runs the demo's room through emulated SCIP devices and the
/// real gateway: one session of the 26 s `line` scenario is recorded with (nearly) every
/// scan and the walker's track.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_demo_runs_through_the_scip_gateway() {
    use std::io::BufRead;
    let _alone = ONE_AT_A_TIME.lock().await;
    let (_db_dir, db) = temp_db();
    let mut demo = std::process::Command::new(env!("CARGO_BIN_EXE_lidarspace"))
        .args([
            "demo",
            "--via",
            "scip",
            "--sessions",
            "1",
            "--scenario",
            "line",
        ])
        .args(["--bind", "127.0.0.1:0", "--database"])
        .arg(format!("sqlite://{}", db.display()))
        .env("RUST_LOG", "warn")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::inherit())
        .spawn()
        .expect("the demo starts");
    let stdout = demo.stdout.take().expect("stdout");
    let lines = tokio::task::spawn_blocking(move || {
        std::io::BufReader::new(stdout)
            .lines()
            .map_while(Result::ok)
            .collect::<Vec<String>>()
    });
    let lines = tokio::time::timeout(Duration::from_secs(120), lines)
        .await
        .expect("the demo ends after its one session")
        .expect("stdout read");
    assert!(demo.wait().expect("exit status").success(), "{lines:?}");
    let session = lines
        .iter()
        .find_map(|l| {
            l.strip_prefix("session ")?
                .strip_suffix(" recorded through the scip gateway and closed")
        })
        .unwrap_or_else(|| panic!("no session recorded: {lines:?}"))
        .to_string();
    let server = Server::start(&db, &[]);
    let (status, recorded) = server
        .get(&format!("/api/v1/sessions/{session}"), Some(ADMIN))
        .await;
    assert_eq!(status, 200, "{recorded}");
    assert_eq!(recorded["state"], "closed", "{recorded}");
    let expected = (scenarios::line().duration_s / 0.025) as i64 * 3;
    let accepted = recorded["scans_accepted"].as_i64().unwrap_or(0);
    println!("demo --via scip: {accepted} of {expected} scans recorded");
    assert!(
        accepted as f64 >= 0.95 * expected as f64,
        "{accepted} of {expected} scans"
    );
    assert!(
        !server.track_points(&session, 10_000).await.is_empty(),
        "the walker's track"
    );
}
