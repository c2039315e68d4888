//! The live stream over a real WebSocket client.

use crate::common;

use std::time::Duration;

use crate::on_both_backends;
use common::{ADMIN, Backend, Server, TestDb, temp_db};
use futures_util::StreamExt;
use lidarspace::gateway;
use lidarspace_core::sim::scenarios;
use serde_json::{Value, json};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

async fn setup(s: &Server) -> (String, String, Vec<gateway::Batch>) {
    let mut scenario = scenarios::line();
    scenario.duration_s = 5.0;
    let (_, room) = s
        .post(
            "/api/v1/rooms",
            Some(ADMIN),
            json!({"name": "live", "width_m": 6.8, "depth_m": 5.2}),
        )
        .await;
    let room_id = room["id"].as_str().expect("room").to_string();
    for sensor in &scenario.sensors {
        s.put(
            &format!("/api/v1/rooms/{room_id}/sensors/{}", sensor.id),
            Some(ADMIN),
            gateway::sensor_body(sensor),
        )
        .await;
    }
    let (_, session) = s
        .post(
            &format!("/api/v1/rooms/{room_id}/sessions"),
            Some(ADMIN),
            json!({}),
        )
        .await;
    (
        room_id,
        session["id"].as_str().expect("session").to_string(),
        gateway::batches(scenario, 5, 4, 0.0),
    )
}

fn ws_url(s: &Server, path: &str) -> String {
    format!("{}{}", s.base.replacen("http", "ws", 1), path)
}

type LiveSocket =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// A live stream at `path`, opened with the admin token in the `authorization` header.
async fn connect_as_admin(s: &Server, path: &str) -> LiveSocket {
    let mut request = ws_url(s, path).into_client_request().expect("request");
    request.headers_mut().insert(
        "authorization",
        format!("Bearer {ADMIN}").parse().expect("header"),
    );
    tokio_tungstenite::connect_async(request)
        .await
        .expect("connects")
        .0
}

async fn next_json<S>(ws: &mut S) -> Value
where
    S: StreamExt<Item = Result<Message, tokio_tungstenite::tungstenite::Error>> + Unpin,
{
    // One deadline for the whole wait: the server's pings (not text) come more often
    // than any per-message timeout, so skipping them must not restart it.
    tokio::time::timeout(Duration::from_secs(20), async {
        loop {
            let msg = ws.next().await.expect("open").expect("ok");
            if let Message::Text(text) = msg {
                return serde_json::from_str(text.as_str()).expect("JSON");
            }
        }
    })
    .await
    .expect("a text message within 20 s")
}

#[tokio::test]
async fn hello_then_frames_matching_the_people_route() {
    let (_dir, db) = temp_db();
    let s = Server::start(&db, &[]);
    let (_room_id, session_id, batches) = setup(&s).await;
    let mut ws = connect_as_admin(
        &s,
        &format!("/api/v1/sessions/{session_id}/live?points=foreground"),
    )
    .await;
    let hello = next_json(&mut ws).await;
    assert_eq!(hello["type"], "hello");
    assert_eq!(hello["session_id"], session_id.as_str());
    assert_eq!(hello["sensors"].as_array().map(Vec::len), Some(3));
    for b in &batches {
        assert_eq!(
            s.post(
                &format!("/api/v1/sessions/{session_id}/scans"),
                Some(ADMIN),
                b.body.clone()
            )
            .await
            .0,
            202
        );
    }
    s.wait_processed(&session_id).await;
    // Read until the newest frame equals what GET .../people reports.
    let (_, people) = s
        .get(
            &format!("/api/v1/sessions/{session_id}/people"),
            Some(ADMIN),
        )
        .await;
    let mut saw_points = false;
    let mut saw_person = false;
    loop {
        let msg = next_json(&mut ws).await;
        match msg["type"].as_str() {
            Some("points") => saw_points = true,
            Some("frame") => {
                saw_person |= msg["people"].as_array().is_some_and(|p| !p.is_empty());
                if msg["stamp"] == people["stamp"] {
                    assert_eq!(msg["people"], people["people"]);
                    break;
                }
            }
            _ => {}
        }
    }
    assert!(saw_points && saw_person);
    s.post(
        &format!("/api/v1/sessions/{session_id}/close"),
        Some(ADMIN),
        json!({}),
    )
    .await;
    loop {
        let msg = next_json(&mut ws).await;
        if msg["type"] == "session" {
            assert_eq!(msg["state"], "closed");
            break;
        }
    }
}

#[tokio::test]
async fn tickets_are_single_use_and_foreign_origins_refused() {
    let (_dir, db) = temp_db();
    let s = Server::start(&db, &[]);
    let (room_id, _session_id, _) = setup(&s).await;
    let read = s.token("read", &room_id).await;
    let ingest = s.token("ingest", &room_id).await;
    assert_eq!(
        s.post(
            "/api/v1/live-tickets",
            Some(&ingest),
            json!({"room_id": room_id})
        )
        .await
        .0,
        403
    );
    let (status, ticket) = s
        .post(
            "/api/v1/live-tickets",
            Some(&read),
            json!({"room_id": room_id}),
        )
        .await;
    assert_eq!(status, 201);
    let ticket = ticket["ticket"].as_str().expect("ticket").to_string();
    let url = ws_url(&s, &format!("/api/v1/rooms/{room_id}/live?ticket={ticket}"));
    let (mut ws, _) = tokio_tungstenite::connect_async(url.clone())
        .await
        .expect("first use connects");
    assert_eq!(next_json(&mut ws).await["type"], "hello");
    match tokio_tungstenite::connect_async(url).await {
        Err(tokio_tungstenite::tungstenite::Error::Http(resp)) => assert_eq!(resp.status(), 401),
        other => panic!("a used ticket must be refused, got {:?}", other.map(|_| ())),
    }
    let mut request = ws_url(&s, &format!("/api/v1/rooms/{room_id}/live"))
        .into_client_request()
        .expect("request");
    request.headers_mut().insert(
        "authorization",
        format!("Bearer {read}").parse().expect("header"),
    );
    request
        .headers_mut()
        .insert("origin", "http://evil.example".parse().expect("header"));
    match tokio_tungstenite::connect_async(request).await {
        Err(tokio_tungstenite::tungstenite::Error::Http(resp)) => assert_eq!(resp.status(), 403),
        other => panic!(
            "a foreign origin must be refused, got {:?}",
            other.map(|_| ())
        ),
    }
    let mut request = ws_url(&s, &format!("/api/v1/rooms/{room_id}/live"))
        .into_client_request()
        .expect("request");
    request
        .headers_mut()
        .insert("origin", s.base.parse().expect("header"));
    request.headers_mut().insert(
        "authorization",
        format!("Bearer {read}").parse().expect("header"),
    );
    assert!(
        tokio_tungstenite::connect_async(request).await.is_ok(),
        "the server's own origin is allowed"
    );
    let _ = ws.close(None).await;
}

/// Resident memory of a process, bytes (VmRSS of /proc/<pid>/status).
fn resident_bytes(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).expect("proc status");
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
        .expect("VmRSS")
        * 1024
}

/// Opens a session in the room, posts every batch, closes it; seconds taken.
async fn ingest_session(s: &Server, room_id: &str, batches: &[gateway::Batch]) -> (String, f64) {
    let (status, session) = s
        .post(
            &format!("/api/v1/rooms/{room_id}/sessions"),
            Some(ADMIN),
            json!({}),
        )
        .await;
    assert_eq!(status, 201);
    let session_id = session["id"].as_str().expect("session id").to_string();
    let started = std::time::Instant::now();
    for b in batches {
        let (status, _) = s
            .post(
                &format!("/api/v1/sessions/{session_id}/scans"),
                Some(ADMIN),
                b.body.clone(),
            )
            .await;
        assert_eq!(status, 202);
    }
    let (status, closed) = s
        .post(
            &format!("/api/v1/sessions/{session_id}/close"),
            Some(ADMIN),
            json!({}),
        )
        .await;
    assert_eq!(status, 200);
    assert_eq!(closed["scans_processed"], closed["scans_accepted"]);
    (session_id, started.elapsed().as_secs_f64())
}

#[tokio::test]
async fn clients_that_never_read_do_not_hold_up_ingest() {
    let (_dir, db) = temp_db();
    let s = Server::start(&db, &[]);
    let (room_id, first_session, _) = setup(&s).await;
    let mut scenario = scenarios::three_rectangles();
    scenario.duration_s = 8.0;
    let batches = gateway::batches(scenario, 7, 4, 0.0);
    // Warm up (and close the session `setup` opened) so both timed runs start alike.
    let (status, _) = s
        .post(
            &format!("/api/v1/sessions/{first_session}/close"),
            Some(ADMIN),
            json!({}),
        )
        .await;
    assert_eq!(status, 200);
    let (_, alone_s) = ingest_session(&s, &room_id, &batches).await;
    let rss_before = resident_bytes(s.child.id());

    // Five clients follow the room asking for every point of every scan, and never
    // read a byte: unless the server drops what they cannot take, it queues about
    // 1081 × 2 coordinates per scan per client (tens of MB over this recording).
    let mut idle = Vec::new();
    for _ in 0..5 {
        idle.push(connect_as_admin(&s, &format!("/api/v1/rooms/{room_id}/live?points=all")).await);
    }
    let (_, watched_s) = ingest_session(&s, &room_id, &batches).await;
    let rss_after = resident_bytes(s.child.id());
    let growth_mb = (rss_after.saturating_sub(rss_before)) as f64 / 1.0e6;
    eprintln!(
        "ingest of {} batches: {alone_s:.2} s alone, {watched_s:.2} s with 5 idle clients; \
         resident memory grew {growth_mb:.1} MB",
        batches.len()
    );
    assert!(
        watched_s <= 2.0 * alone_s + 2.0,
        "idle clients slowed ingest: {watched_s:.2} s vs {alone_s:.2} s"
    );
    assert!(
        growth_mb < 24.0,
        "memory grew {growth_mb:.1} MB with 5 idle clients"
    );

    // Keep data flowing for longer than the 2 s send deadline: the server gives up on
    // clients whose socket stays full, so after what the buffers held each stream ends.
    let (status, session) = s
        .post(
            &format!("/api/v1/rooms/{room_id}/sessions"),
            Some(ADMIN),
            json!({}),
        )
        .await;
    assert_eq!(status, 201);
    let session_id = session["id"].as_str().expect("session id");
    for b in batches.iter().take(200) {
        let (status, _) = s
            .post(
                &format!("/api/v1/sessions/{session_id}/scans"),
                Some(ADMIN),
                b.body.clone(),
            )
            .await;
        assert_eq!(status, 202);
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    for ws in &mut idle {
        let ended = tokio::time::timeout(Duration::from_secs(30), async {
            loop {
                match ws.next().await {
                    Some(Ok(Message::Close(_))) | Some(Err(_)) | None => return,
                    Some(Ok(_)) => {}
                }
            }
        })
        .await;
        assert!(ended.is_ok(), "an idle client was never closed");
    }
}

/// A sensor that goes silent mid-session is announced down once it has been
/// silent for `sensor_down_s` (and counted in `lidarspace_sensors_down`), and up
/// again with its next scan.
#[tokio::test]
async fn a_silent_sensor_is_announced_down_then_up() {
    let (_dir, db) = temp_db();
    let s = Server::start(&db, &[]);
    let (_room_id, session_id, _) = setup(&s).await;
    let mut scenario = scenarios::line();
    scenario.duration_s = 6.0;
    scenario
        .sensor_outages
        .push(lidarspace_core::sim::SensorOutage {
            sensor: 1,
            from_s: 2.0,
            until_s: 4.0,
        });
    let start = scenario.start_stamp;
    let batches = gateway::batches(scenario, 5, 4, 0.0);
    let mut ws = connect_as_admin(&s, &format!("/api/v1/sessions/{session_id}/live")).await;
    assert_eq!(next_json(&mut ws).await["type"], "hello");
    let scans_path = format!("/api/v1/sessions/{session_id}/scans");
    let post = |b: &gateway::Batch| s.post(&scans_path, Some(ADMIN), b.body.clone());
    // Up to 3.9 s: lrf-b has been silent for 1.9 s, longer than the default 1 s.
    let (before, after): (Vec<_>, Vec<_>) =
        batches.iter().partition(|b| b.last_stamp - start < 3.9);
    for b in &before {
        assert_eq!(post(b).await.0, 202);
    }
    s.wait_processed(&session_id).await;
    let gauge = format!("lidarspace_sensors_down{{session_id=\"{session_id}\"}}");
    assert_eq!(s.metric(&gauge).await, 1.0);
    let down = loop {
        let msg = next_json(&mut ws).await;
        if msg["type"] == "sensor" {
            break msg;
        }
    };
    assert_eq!(down["sensor_id"], "lrf-b");
    assert_eq!(down["state"], "down");
    let down_at = down["stamp"].as_f64().expect("stamp") - start;
    assert!((2.97..3.0).contains(&down_at), "{down}");
    for b in &after {
        assert_eq!(post(b).await.0, 202);
    }
    s.wait_processed(&session_id).await;
    let up = loop {
        let msg = next_json(&mut ws).await;
        if msg["type"] == "sensor" {
            break msg;
        }
    };
    assert_eq!(
        (up["sensor_id"].as_str(), up["state"].as_str()),
        (Some("lrf-b"), Some("up"))
    );
    assert!(up["stamp"].as_f64().expect("stamp") - start >= 4.0, "{up}");
    assert_eq!(s.metric(&gauge).await, 0.0);
}

// A sensor knocked 3 cm / 1° mid-session (scenario `sensor_bumped`) is announced
// with a `sensor_bump` message carrying the offset, counted in
// `lidarspace_sensors_bumped`, and listed with the session (stored on both backends).
on_both_backends!(
    #[tokio::test]
    a_bumped_sensor_is_announced_counted_and_stored
);
async fn a_bumped_sensor_is_announced_counted_and_stored(backend: Backend) {
    let db = TestDb::new(backend);
    let s = Server::start_on(&db, &[]);
    let (_room_id, session_id, _) = setup(&s).await;
    let mut scenario = scenarios::sensor_bumped();
    scenario.duration_s = 19.0;
    let start = scenario.start_stamp;
    let batches = gateway::batches(scenario, 5, 8, 0.0);
    let mut ws = connect_as_admin(&s, &format!("/api/v1/sessions/{session_id}/live")).await;
    assert_eq!(next_json(&mut ws).await["type"], "hello");
    let scans_path = format!("/api/v1/sessions/{session_id}/scans");
    let posting = async {
        for b in &batches {
            assert_eq!(
                s.post(&scans_path, Some(ADMIN), b.body.clone()).await.0,
                202
            );
        }
    };
    // Read while posting: a client that falls behind skips to the newest messages
    // (the broadcast channel is bounded), and would miss the one it waits for.
    let mut seen = Vec::new();
    let reading = async {
        loop {
            let msg = next_json(&mut ws).await;
            if msg["type"] == "sensor_bump" {
                return msg;
            }
            seen.push(msg["type"].as_str().unwrap_or("?").to_string());
        }
    };
    let ((), bump) = tokio::time::timeout(Duration::from_secs(60), async {
        tokio::join!(posting, reading)
    })
    .await
    .unwrap_or_else(|_| {
        let last = &seen[seen.len().saturating_sub(5)..];
        panic!(
            "no sensor_bump message within 60 s; {} other messages came, the last {last:?}",
            seen.len()
        );
    });
    s.wait_processed(&session_id).await;
    assert_eq!(bump["sensor_id"], "lrf-b", "{bump}");
    assert_eq!(bump["bumped"], true, "{bump}");
    let after = bump["stamp"].as_f64().expect("stamp") - start - 12.0;
    assert!((0.0..=10.0).contains(&after), "{bump}");
    let dx = bump["offset_x_m"].as_f64().unwrap_or(f64::NAN);
    let dtheta = bump["offset_theta_rad"].as_f64().unwrap_or(f64::NAN);
    assert!((dx + 0.0212).abs() < 0.01, "{bump}");
    assert!((dtheta.to_degrees() - 1.0).abs() < 0.2, "{bump}");
    let gauge = format!("lidarspace_sensors_bumped{{session_id=\"{session_id}\"}}");
    assert_eq!(s.metric(&gauge).await, 1.0);
    let (status, list) = s
        .get(
            &format!("/api/v1/sessions/{session_id}/sensor-bumps"),
            Some(ADMIN),
        )
        .await;
    assert_eq!(status, 200, "{list}");
    let entries = list["sensor_bumps"].as_array().expect("a list");
    assert_eq!(entries.len(), 1, "{list}");
    assert_eq!(entries[0]["sensor_id"], "lrf-b");
    assert_eq!(entries[0]["stamp"], bump["stamp"]);
    assert_eq!(entries[0]["offset_x_m"], bump["offset_x_m"]);
}
