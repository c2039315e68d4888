//! Several servers on one PostgreSQL database (issue #23): three instances, gateways
//! posting to all three in turn, one instance SIGKILLed mid-run. No acknowledged scan
//! is lost, the killed instance's sessions are taken over by the others, the tracks
//! equal a single instance's bit for bit, and a dashboard on an instance that does
//! not run a room's worker gets its frames.

use crate::common;

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::{ADMIN, Backend, Server, TestDb};
use futures_util::StreamExt;
use lidarspace_core::sim::scenarios;
use serde_json::{Value, json};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

/// The instances checkpoint often, so that a takeover resumes from a checkpoint.
const CHECKPOINTS: [&str; 2] = ["--checkpoint-interval", "500ms"];

/// Posts every batch in order, each until acknowledged, batch `i` to instance
/// `i % 3` and on to the next live one when an instance does not answer (as a load
/// balancer in front of them would). Returns the accepted count per batch.
async fn gateway_run(
    batches: Arc<Vec<Value>>,
    session_id: String,
    bases: Arc<Mutex<Vec<Option<String>>>>,
    posted: Arc<AtomicUsize>,
) -> Vec<u64> {
    let client = reqwest::Client::builder()
        .timeout(Duration::from_secs(10))
        .build()
        .expect("client");
    let mut accepted = Vec::with_capacity(batches.len());
    for (i, body) in batches.iter().enumerate() {
        let mut target = i % 3;
        loop {
            let base = bases.lock().expect("bases")[target].clone();
            let Some(base) = base else {
                target = (target + 1) % 3;
                continue;
            };
            let url = format!("{base}/api/v1/sessions/{session_id}/scans");
            match client.post(url).bearer_auth(ADMIN).json(body).send().await {
                Ok(resp) if resp.status() == 202 => match resp.json::<Value>().await {
                    Ok(ack) => {
                        let count = |k: &str| ack[k].as_u64().expect("count");
                        assert_eq!(count("late"), 0, "batch {i}: {ack}");
                        accepted.push(count("accepted") + count("duplicates"));
                        break;
                    }
                    // Killed between the status line and the body: not known acknowledged.
                    Err(_) => target = (target + 1) % 3,
                },
                Ok(resp) if resp.status() == 503 => {
                    tokio::time::sleep(Duration::from_millis(20)).await;
                }
                Ok(resp) => panic!(
                    "batch {i}: {} {}",
                    resp.status(),
                    resp.text().await.unwrap_or_default()
                ),
                Err(_) => {
                    target = (target + 1) % 3;
                    tokio::time::sleep(Duration::from_millis(10)).await;
                }
            }
        }
        posted.store(i + 1, Ordering::Release);
    }
    accepted
}

/// Frames of a room's live stream as (stamp, people JSON), read until the stream
/// says the session closed.
async fn collect_frames(server_base: String, room_id: String) -> Vec<(f64, Value)> {
    let url = format!(
        "{}/api/v1/rooms/{room_id}/live",
        server_base.replacen("http", "ws", 1)
    );
    let mut request = url.into_client_request().expect("request");
    request.headers_mut().insert(
        "authorization",
        format!("Bearer {ADMIN}").parse().expect("header"),
    );
    let (mut ws, _) = tokio_tungstenite::connect_async(request)
        .await
        .expect("connects");
    let mut frames = Vec::new();
    let mut opened = false;
    let deadline = tokio::time::Instant::now() + Duration::from_secs(150);
    while let Ok(Some(Ok(msg))) = tokio::time::timeout_at(deadline, ws.next()).await {
        let Message::Text(text) = msg else { continue };
        let msg: Value = serde_json::from_str(text.as_str()).expect("JSON");
        match msg["type"].as_str() {
            Some("frame") => {
                opened = true;
                frames.push((msg["stamp"].as_f64().expect("stamp"), msg["people"].clone()));
            }
            Some("session") if opened && msg["state"] == "closed" => break,
            _ => {}
        }
    }
    frames
}

async fn metric_or_zero(server: &Server, name: &str) -> f64 {
    let Ok(resp) = server.client.get(server.url("/metrics")).send().await else {
        return 0.0;
    };
    let text = resp.text().await.unwrap_or_default();
    text.lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.trim().parse().ok())
        .unwrap_or(0.0)
}

/// The tracks one instance alone makes of these batches, on a database of its own.
async fn reference_tracks(
    scenario: &lidarspace_core::sim::Scenario,
    batches: &[Value],
) -> Vec<(u64, f64, f64, f64)> {
    let db = TestDb::new(Backend::Postgres);
    let reference = Server::start_on(&db, &[]);
    let room = reference.scenario_room(scenario).await;
    let session = reference.open_session(&room).await;
    reference.post_all_and_close(&session, batches).await;
    let expected = reference.track_points(&session, 10_000).await;
    assert!(!expected.is_empty());
    expected
}

/// Posts one batch, which must be acknowledged.
async fn post(server: &Server, session: &str, body: Value) {
    let (status, ack) = server
        .post(
            &format!("/api/v1/sessions/{session}/scans"),
            Some(ADMIN),
            body,
        )
        .await;
    assert_eq!(status, 202, "{ack}");
}

/// Stops (SIGSTOP) or resumes (SIGCONT) a server process, as a long pause would.
fn signal(server: &Server, name: &str) {
    let status = std::process::Command::new("kill")
        .args([name, &server.child.id().to_string()])
        .status()
        .expect("kill runs");
    assert!(status.success(), "kill {name}");
}

/// Polls a metric of a server until it reaches `at_least`; the seconds it took.
async fn wait_metric(server: &Server, name: &str, at_least: f64, within: Duration) -> f64 {
    let started = Instant::now();
    while metric_or_zero(server, name).await < at_least {
        assert!(
            started.elapsed() < within,
            "{name} never reached {at_least}"
        );
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
    started.elapsed().as_secs_f64()
}

/// An instance paused past its lease's expiry stores nothing once another has taken
/// over: its results are fenced, its worker stops, and the tracks are still exactly
/// the single instance's.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_paused_instance_is_fenced_once_its_lease_is_taken() {
    let mut scenario = scenarios::face_to_face();
    scenario.duration_s = 12.0;
    let (batches, total) = common::batch_bodies(&scenario, 3, 3);
    let expected = reference_tracks(&scenario, &batches).await;

    let db = TestDb::new(Backend::Postgres);
    let paused = Server::start_on(&db, &CHECKPOINTS);
    let other = Server::start_on(&db, &CHECKPOINTS);
    let room = paused.scenario_room(&scenario).await;
    let session = paused.open_session(&room).await;
    let third = batches.len() / 3;
    for body in &batches[..third] {
        post(&paused, &session, body.clone()).await;
    }
    // Paused with its worker's last results unstored, past the lease's expiry.
    signal(&paused, "-STOP");
    let takeover_s = wait_metric(
        &other,
        "lidarspace_lease_takeovers_total",
        1.0,
        Duration::from_secs(20),
    )
    .await;
    for body in &batches[third..2 * third] {
        post(&other, &session, body.clone()).await;
    }
    signal(&paused, "-CONT");
    wait_metric(
        &paused,
        "lidarspace_leases_lost_total",
        1.0,
        Duration::from_secs(20),
    )
    .await;
    // The gauge is set at the end of the keeper's round that stopped the worker.
    let deadline = Instant::now() + Duration::from_secs(5);
    while metric_or_zero(&paused, "lidarspace_sessions_owned").await > 0.0 {
        assert!(
            Instant::now() < deadline,
            "the paused instance still counts the session as owned"
        );
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
    // Both still take scans; only the new owner processes them.
    for (i, body) in batches[2 * third..].iter().enumerate() {
        post(
            if i % 2 == 0 { &paused } else { &other },
            &session,
            body.clone(),
        )
        .await;
    }
    let (status, closed) = paused
        .post(
            &format!("/api/v1/sessions/{session}/close"),
            Some(ADMIN),
            json!({}),
        )
        .await;
    assert_eq!(status, 200, "{closed}");
    assert_eq!(closed["scans_processed"], json!(total), "{closed}");
    let got = other.track_points(&session, 10_000).await;
    assert_eq!(got.len(), expected.len());
    assert!(got == expected, "tracks differ after the fenced pause");
    eprintln!(
        "fencing: the other instance took the paused one's session {takeover_s:.2} s after the SIGSTOP"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn three_instances_share_rooms_and_take_over_a_killed_ones_sessions() {
    let mut scenario = scenarios::face_to_face();
    scenario.duration_s = 20.0;
    let (batches, total) = common::batch_bodies(&scenario, 7, 3);

    let expected = reference_tracks(&scenario, &batches).await;

    // Three instances on one database; two rooms, opened on instances 0 and 1.
    let db = TestDb::new(Backend::Postgres);
    let mut servers: Vec<Option<Server>> = (0..3)
        .map(|_| Some(Server::start_on(&db, &CHECKPOINTS)))
        .collect();
    let server = |servers: &Vec<Option<Server>>, i: usize| -> String {
        servers[i].as_ref().expect("running").base.clone()
    };
    let first = servers[0].as_ref().expect("running");
    let rooms = [
        first.scenario_room(&scenario).await,
        first.scenario_room(&scenario).await,
    ];
    let mut sessions = Vec::new();
    for (i, room) in rooms.iter().enumerate() {
        sessions.push(
            servers[i]
                .as_ref()
                .expect("running")
                .open_session(room)
                .await,
        );
    }
    // A dashboard on instance 2, which runs neither room's worker.
    let dashboard = tokio::spawn(collect_frames(server(&servers, 2), rooms[0].clone()));
    tokio::time::sleep(Duration::from_millis(300)).await;

    let bases = Arc::new(Mutex::new(
        (0..3)
            .map(|i| Some(server(&servers, i)))
            .collect::<Vec<_>>(),
    ));
    let batches = Arc::new(batches);
    let progress: Vec<Arc<AtomicUsize>> = (0..2).map(|_| Arc::new(AtomicUsize::new(0))).collect();
    let gateways: Vec<_> = sessions
        .iter()
        .zip(&progress)
        .map(|(session, posted)| {
            tokio::spawn(gateway_run(
                batches.clone(),
                session.clone(),
                bases.clone(),
                posted.clone(),
            ))
        })
        .collect();

    // Mid-run, SIGKILL the instance that runs room 0's worker.
    while progress[0].load(Ordering::Acquire) < batches.len() * 2 / 5 {
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    // Room 0's session was opened on instance 0, so its worker runs there.
    let victim = 0;
    let owner = servers[victim].as_ref().expect("running");
    let deadline = Instant::now() + Duration::from_secs(10);
    while metric_or_zero(owner, "lidarspace_sessions_owned").await < 1.0 {
        assert!(
            Instant::now() < deadline,
            "instance 0 never counted its session as owned"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let posted_at_kill = progress[0].load(Ordering::Acquire);
    let stamp_at_kill = batches[..posted_at_kill]
        .iter()
        .flat_map(|b| b["scans"].as_array().into_iter().flatten())
        .filter_map(|scan| scan["stamp"].as_f64())
        .fold(f64::NEG_INFINITY, f64::max);
    bases.lock().expect("bases")[victim] = None;
    let killed_at = Instant::now();
    servers[victim].take().expect("running").kill();
    let survivors: Vec<&Server> = servers.iter().flatten().collect();
    let takeover_s = loop {
        let mut taken = 0.0;
        for s in &survivors {
            taken += metric_or_zero(s, "lidarspace_lease_takeovers_total").await;
        }
        if taken >= 1.0 {
            break killed_at.elapsed().as_secs_f64();
        }
        assert!(
            killed_at.elapsed() < Duration::from_secs(30),
            "nobody took over the killed instance's session within 30 s"
        );
        tokio::time::sleep(Duration::from_millis(25)).await;
    };

    let mut acknowledged = Vec::new();
    for gateway in gateways {
        let accepted = tokio::time::timeout(Duration::from_secs(120), gateway)
            .await
            .expect("the gateways finish")
            .expect("a gateway does not panic");
        acknowledged.push(accepted.iter().sum::<u64>());
    }
    // The ingest limits count what waits for each instance's own workers: with every
    // scan processed nothing waits anywhere, though most were posted to instances that
    // do not run the session's worker (which used to count them for good, and shed
    // every scan once that count passed the backlog limit).
    for session in &sessions {
        survivors[0].wait_processed(session).await;
    }
    for (i, s) in survivors.iter().enumerate() {
        let deadline = Instant::now() + Duration::from_secs(5);
        loop {
            let depth = metric_or_zero(s, "lidarspace_journal_depth").await;
            if depth == 0.0 {
                break;
            }
            assert!(
                Instant::now() < deadline,
                "survivor {i}: journal_depth {depth} with every scan processed"
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
    // Closed on an instance that may not run the worker; every scan is processed once.
    for (i, session) in sessions.iter().enumerate() {
        let s = survivors[i % survivors.len()];
        let (status, closed) = s
            .post(
                &format!("/api/v1/sessions/{session}/close"),
                Some(ADMIN),
                json!({}),
            )
            .await;
        assert_eq!(status, 200, "{closed}");
        assert_eq!(acknowledged[i], total);
        assert_eq!(closed["state"], "closed", "{closed}");
        assert_eq!(closed["scans_accepted"], json!(total), "{closed}");
        assert_eq!(closed["scans_processed"], json!(total), "{closed}");
        assert_eq!(closed["scans_late"], json!(0), "{closed}");
        for reader in &survivors {
            let got = reader.track_points(session, 10_000).await;
            assert_eq!(got.len(), expected.len(), "session {i}");
            assert!(
                got == expected,
                "session {i}: tracks differ from the single instance's"
            );
        }
    }
    let frames = dashboard.await.expect("the dashboard does not panic");
    let with_people = frames
        .iter()
        .filter(|(_, p)| p.as_array().is_some_and(|p| !p.is_empty()))
        .count();
    assert!(
        frames.len() > 100 && with_people > 50,
        "the dashboard on instance 2 got {} frames ({with_people} with people)",
        frames.len()
    );
    // Relayed frames are the ones the workers made, before and after the takeover:
    // each frame's people are the tracks' points at its stamp.
    let before_kill = frames.iter().filter(|(t, _)| *t <= stamp_at_kill).count();
    let after_kill = frames.len() - before_kill;
    assert!(
        before_kill > 50 && after_kill > 50,
        "frames on instance 2: {before_kill} up to the kill's stamp, {after_kill} after"
    );
    let mut stored: std::collections::HashMap<u64, Vec<(u64, f64, f64)>> = Default::default();
    for (id, t, x, y) in &expected {
        stored.entry(t.to_bits()).or_default().push((*id, *x, *y));
    }
    for (t, people) in &frames {
        let mut seen: Vec<(u64, f64, f64)> = people
            .as_array()
            .expect("people")
            .iter()
            .map(|p| {
                let f = |k: &str| p[k].as_f64().expect("a number");
                (p["track_id"].as_u64().expect("track id"), f("x"), f("y"))
            })
            .collect();
        seen.sort_by_key(|p| p.0);
        let mut want = stored.get(&t.to_bits()).cloned().unwrap_or_default();
        want.sort_by_key(|p| p.0);
        assert_eq!(
            seen, want,
            "the relayed frame at {t} differs from the stored tracks"
        );
    }
    let mut takeovers = 0.0;
    for s in &survivors {
        takeovers += metric_or_zero(s, "lidarspace_lease_takeovers_total").await;
    }
    eprintln!(
        "cluster: {total} scans per room over 3 instances; instance {victim} killed after {} of {} \
         batches; takeover {takeover_s:.2} s after the kill ({takeovers} takeovers); dashboard on \
         instance 2 got {} frames ({with_people} with people; {before_kill} up to the kill's stamp, {after_kill} after)",
        posted_at_kill,
        batches.len(),
        frames.len()
    );
}
