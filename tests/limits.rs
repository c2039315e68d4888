//! Request limits against the real binary, each with a non-default value:
//! stalled and slow bodies (408), per-token rate and concurrency (429 with
//! `Retry-After`), server-wide ingest concurrency (503), WebSocket message
//! size (close 1009), sensors per room, beams per sensor, scans per batch and
//! body size.

use crate::common;

use std::time::{Duration, Instant};

use common::{ADMIN, Server, flat_scan, pointers, temp_db, utm30lx};
use futures_util::{SinkExt, StreamExt};
use serde_json::{Value, json};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;

/// A raw HTTP/1.1 request whose body is cut short: headers announce
/// `content_length` bytes, only `sent` of them follow. The connection stays open.
async fn stalled_post(
    s: &Server,
    path: &str,
    token: &str,
    content_length: usize,
    sent: &[u8],
) -> TcpStream {
    let addr = s.base.trim_start_matches("http://");
    let mut stream = TcpStream::connect(addr).await.expect("connects");
    let head = format!(
        "POST {path} HTTP/1.1\r\nHost: {addr}\r\nAuthorization: Bearer {token}\r\n\
         Content-Type: application/json\r\nContent-Length: {content_length}\r\n\r\n"
    );
    stream.write_all(head.as_bytes()).await.expect("head sent");
    stream.write_all(sent).await.expect("part of the body sent");
    stream.flush().await.expect("flushed");
    stream
}

/// Whether the server has already answered on this connection (without consuming the answer).
async fn answered(stream: &TcpStream) -> bool {
    let mut byte = [0u8; 1];
    matches!(
        tokio::time::timeout(Duration::from_millis(5), stream.peek(&mut byte)).await,
        Ok(Ok(_)) | Ok(Err(_))
    )
}

/// Reads a response head and what of the body has come within `limit`: (status, text).
async fn read_response(stream: &mut TcpStream, limit: Duration) -> (u16, String) {
    let mut buf = Vec::new();
    let deadline = tokio::time::Instant::now() + limit;
    loop {
        let mut chunk = [0u8; 4096];
        match tokio::time::timeout_at(deadline, stream.read(&mut chunk)).await {
            Ok(Ok(0)) | Err(_) => break,
            Ok(Ok(n)) => buf.extend_from_slice(&chunk[..n]),
            Ok(Err(_)) => break,
        }
        let text = String::from_utf8_lossy(&buf);
        if let Some((head, body)) = text.split_once("\r\n\r\n")
            && head
                .lines()
                .find_map(|l| {
                    l.to_ascii_lowercase()
                        .strip_prefix("content-length: ")
                        .map(str::to_string)
                })
                .and_then(|n| n.trim().parse::<usize>().ok())
                .is_some_and(|n| body.len() >= n)
        {
            break;
        }
    }
    let text = String::from_utf8_lossy(&buf).to_string();
    let status = text
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    (status, text)
}

fn room_body() -> Value {
    json!({"name": "slow", "width_m": 6.8, "depth_m": 5.2})
}

#[tokio::test]
async fn stalled_and_slow_bodies_get_408_after_the_configured_time() {
    let (_dir, db) = temp_db();
    let s = Server::start(&db, &["--body-timeout", "1s"]);
    let body = serde_json::to_vec(&room_body()).expect("json");
    // Half a body, then nothing.
    let started = Instant::now();
    let mut stalled = stalled_post(
        &s,
        "/api/v1/rooms",
        ADMIN,
        body.len(),
        &body[..body.len() / 2],
    )
    .await;
    let (status, text) = read_response(&mut stalled, Duration::from_secs(10)).await;
    let waited = started.elapsed();
    assert_eq!(status, 408, "{text}");
    assert!(text.contains("application/problem+json"), "{text}");
    assert!(text.contains("request-timeout"), "{text}");
    assert!(
        waited >= Duration::from_millis(900) && waited < Duration::from_secs(4),
        "408 after {waited:?}"
    );
    // A body that keeps trickling (one byte every 150 ms) never resets the clock.
    let started = Instant::now();
    let mut slow = stalled_post(&s, "/api/v1/rooms", ADMIN, body.len(), &body[..1]).await;
    let trickle = async {
        for b in &body[1..] {
            tokio::time::sleep(Duration::from_millis(150)).await;
            if slow.write_all(std::slice::from_ref(b)).await.is_err() {
                break;
            }
        }
    };
    let _ = tokio::time::timeout(Duration::from_millis(1500), trickle).await;
    let (status, text) = read_response(&mut slow, Duration::from_secs(10)).await;
    assert_eq!(status, 408, "{text}");
    assert!(started.elapsed() < Duration::from_secs(4));
    // A body that arrives in time is served, and nothing of the stalled ones was stored.
    let (status, _) = s.post("/api/v1/rooms", Some(ADMIN), room_body()).await;
    assert_eq!(status, 201);
    let (_, rooms) = s.get("/api/v1/rooms", Some(ADMIN)).await;
    assert_eq!(rooms["rooms"].as_array().map(Vec::len), Some(1));
}

#[tokio::test]
async fn a_token_over_its_rate_gets_429_with_retry_after_and_others_do_not() {
    let (_dir, db) = temp_db();
    let s = Server::start(&db, &["--rate-limit", "2", "--rate-burst", "3"]);
    let room_id = s.room_with_sensors(&[]).await;
    let read = s.token("read", &room_id).await;
    let other = s.token("read", &room_id).await;
    let path = format!("/api/v1/rooms/{room_id}");
    for _ in 0..3 {
        assert_eq!(s.get(&path, Some(&read)).await.0, 200);
    }
    let started = Instant::now();
    let resp = s
        .client
        .get(s.url(&path))
        .bearer_auth(&read)
        .send()
        .await
        .expect("sent");
    let latency = started.elapsed();
    assert_eq!(resp.status(), 429);
    assert_eq!(resp.headers()["content-type"], "application/problem+json");
    let retry_after: u64 = resp.headers()["retry-after"]
        .to_str()
        .expect("text")
        .parse()
        .expect("integer seconds");
    assert!(retry_after >= 1, "Retry-After {retry_after}");
    let problem: Value = resp.json().await.expect("problem");
    assert_eq!(problem["status"], 429);
    eprintln!("429 (rate) answered in {latency:?}, Retry-After {retry_after}");
    // Another token has its own bucket; admin is exempt by default.
    assert_eq!(s.get(&path, Some(&other)).await.0, 200);
    for _ in 0..20 {
        assert_eq!(s.get(&path, Some(ADMIN)).await.0, 200);
    }
    // After Retry-After the token may ask again.
    tokio::time::sleep(Duration::from_secs(retry_after)).await;
    assert_eq!(s.get(&path, Some(&read)).await.0, 200);
}

#[tokio::test]
async fn admin_is_limited_when_asked_to_be() {
    let (_dir, db) = temp_db();
    let s = Server::start(
        &db,
        &["--rate-limit", "1", "--rate-burst", "2", "--limit-admin"],
    );
    assert_eq!(s.get("/api/v1/rooms", Some(ADMIN)).await.0, 200);
    assert_eq!(s.get("/api/v1/rooms", Some(ADMIN)).await.0, 200);
    assert_eq!(s.get("/api/v1/rooms", Some(ADMIN)).await.0, 429);
    // Unauthenticated routes are not limited per token.
    for _ in 0..5 {
        assert_eq!(s.get("/healthz", None).await.0, 200);
    }
}

#[tokio::test]
async fn concurrent_requests_of_one_token_beyond_the_cap_get_429() {
    let (_dir, db) = temp_db();
    let s = Server::start(
        &db,
        &["--max-concurrent-per-token", "2", "--body-timeout", "3s"],
    );
    let room_id = s.room_with_sensors(&[("lrf-a", 0.25, 0.25, 0.8)]).await;
    let ingest = s.token("ingest", &room_id).await;
    let other = s.token("ingest", &room_id).await;
    let path = format!("/api/v1/rooms/{room_id}/scans");
    let body = serde_json::to_vec(&json!({"scans": [flat_scan("lrf-a", 1765000000.0, 1081, 3.0)]}))
        .expect("json");
    // Two requests of the token in flight (their bodies stall).
    let mut held = Vec::new();
    for _ in 0..2 {
        held.push(stalled_post(&s, &path, &ingest, body.len(), &body[..10]).await);
    }
    // Wait until both are being served: a third is refused quickly without touching the database.
    let mut refused = None;
    for _ in 0..100 {
        // A held request that lost the race to a probe was refused itself: hold a new one.
        for stream in &mut held {
            if answered(stream).await {
                *stream = stalled_post(&s, &path, &ingest, body.len(), &body[..10]).await;
            }
        }
        let started = Instant::now();
        let resp = s
            .client
            .post(s.url(&path))
            .bearer_auth(&ingest)
            .header("content-type", "application/json")
            .body(body.clone())
            .send()
            .await
            .expect("sent");
        let latency = started.elapsed();
        let mut still_held = true;
        for stream in &held {
            still_held &= !answered(stream).await;
        }
        if resp.status() == 429 && still_held {
            refused = Some((latency, resp));
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let (latency, resp) = refused.expect("a third concurrent request is refused");
    assert_eq!(resp.headers()["retry-after"], "1");
    assert_eq!(resp.headers()["content-type"], "application/problem+json");
    eprintln!("429 (concurrency) answered in {latency:?}");
    assert!(latency < Duration::from_secs(1), "{latency:?}");
    // Another token is not held up.
    let (status, ack) = s
        .post(
            &path,
            Some(&other),
            json!({"scans": [flat_scan("lrf-a", 1765000001.0, 1081, 3.0)]}),
        )
        .await;
    assert_eq!(status, 202, "{ack}");
    // Once the stalled ones end (408), the token's slots are free again.
    for stream in &mut held {
        assert_eq!(read_response(stream, Duration::from_secs(10)).await.0, 408);
    }
    drop(held);
    let (status, ack) = s
        .post(
            &path,
            Some(&ingest),
            json!({"scans": [flat_scan("lrf-a", 1765000002.0, 1081, 3.0)]}),
        )
        .await;
    assert_eq!(status, 202, "{ack}");
}

#[tokio::test]
async fn ingest_beyond_the_server_wide_cap_gets_503() {
    let (_dir, db) = temp_db();
    let s = Server::start(
        &db,
        &["--max-concurrent-ingest", "1", "--body-timeout", "3s"],
    );
    let room_id = s.room_with_sensors(&[("lrf-a", 0.25, 0.25, 0.8)]).await;
    let path = format!("/api/v1/rooms/{room_id}/scans");
    let batch = json!({"scans": [flat_scan("lrf-a", 1765000000.0, 1081, 3.0)]});
    let body = serde_json::to_vec(&batch).expect("json");
    let mut held = stalled_post(&s, &path, ADMIN, body.len(), &body[..10]).await;
    let mut refused = None;
    for _ in 0..100 {
        if answered(&held).await {
            held = stalled_post(&s, &path, ADMIN, body.len(), &body[..10]).await;
        }
        let started = Instant::now();
        let resp = s
            .client
            .post(s.url(&path))
            .bearer_auth(ADMIN)
            .json(&batch)
            .send()
            .await
            .expect("sent");
        let latency = started.elapsed();
        if resp.status() == 503 && !answered(&held).await {
            refused = Some((latency, resp));
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let (latency, resp) = refused.expect("a second concurrent ingest is refused");
    assert_eq!(resp.headers()["retry-after"], "1");
    assert_eq!(resp.headers()["content-type"], "application/problem+json");
    eprintln!("503 (ingest concurrency) answered in {latency:?}");
    // Reads are not ingest: served.
    assert_eq!(
        s.get(&format!("/api/v1/rooms/{room_id}"), Some(ADMIN))
            .await
            .0,
        200
    );
    assert_eq!(
        read_response(&mut held, Duration::from_secs(10)).await.0,
        408
    );
    drop(held);
    let (status, _) = s.post(&path, Some(ADMIN), batch).await;
    assert_eq!(status, 202);
}

#[tokio::test]
async fn a_websocket_message_over_the_limit_closes_with_1009() {
    let (_dir, db) = temp_db();
    let s = Server::start(&db, &["--ws-max-message-bytes", "1024"]);
    let room_id = s.room_with_sensors(&[("lrf-a", 0.25, 0.25, 0.8)]).await;
    let read = s.token("read", &room_id).await;
    let url = format!(
        "{}/api/v1/rooms/{room_id}/live",
        s.base.replacen("http", "ws", 1)
    );
    let mut request = url.into_client_request().expect("request");
    request.headers_mut().insert(
        "authorization",
        format!("Bearer {read}").parse().expect("header"),
    );
    let (mut ws, _) = tokio_tungstenite::connect_async(request)
        .await
        .expect("connects");
    let first = tokio::time::timeout(Duration::from_secs(10), ws.next())
        .await
        .expect("hello in time")
        .expect("open")
        .expect("ok");
    assert!(first.to_text().unwrap_or("").contains("hello"));
    // Under the limit: ignored, the socket stays open.
    ws.send(Message::Text("x".repeat(1000).into()))
        .await
        .expect("sent");
    ws.send(Message::Text("y".repeat(1025).into()))
        .await
        .expect("sent");
    let code = loop {
        let msg = tokio::time::timeout(Duration::from_secs(10), ws.next())
            .await
            .expect("closed in time");
        match msg {
            Some(Ok(Message::Close(Some(frame)))) => break frame.code,
            Some(Ok(Message::Close(None))) | None | Some(Err(_)) => panic!("closed without 1009"),
            Some(Ok(_)) => continue,
        }
    };
    assert_eq!(code, CloseCode::Size);
}

#[tokio::test]
async fn sensor_beam_batch_and_body_limits_follow_their_flags() {
    let (_dir, db) = temp_db();
    let s = Server::start(
        &db,
        &[
            "--max-sensors-per-room",
            "2",
            "--max-beams",
            "1081",
            "--max-scans-per-batch",
            "3",
            "--max-body-bytes",
            "30000",
        ],
    );
    let room_id = s
        .room_with_sensors(&[("lrf-a", 0.25, 0.25, 0.8), ("lrf-b", 6.5, 0.3, 2.3)])
        .await;
    // A third sensor is one too many; replacing one of the two is fine.
    let (status, problem) = s
        .put(
            &format!("/api/v1/rooms/{room_id}/sensors/lrf-c"),
            Some(ADMIN),
            utm30lx(1.0, 1.0, 0.0),
        )
        .await;
    assert_eq!(status, 409, "{problem}");
    assert!(
        problem["detail"].as_str().unwrap_or("").contains('2'),
        "{problem}"
    );
    assert_eq!(
        s.put(
            &format!("/api/v1/rooms/{room_id}/sensors/lrf-b"),
            Some(ADMIN),
            utm30lx(6.4, 0.3, 2.3)
        )
        .await
        .0,
        200
    );
    // 1081 beams is the limit: 1082 is refused, pointing at the field that sets the count.
    let other_room = s.room_with_sensors(&[]).await;
    let mut wide = utm30lx(0.0, 0.0, 0.0);
    wide["angle_max"] = json!(2.356194490192345 + 0.004363323129985824);
    let (status, problem) = s
        .put(
            &format!("/api/v1/rooms/{other_room}/sensors/wide"),
            Some(ADMIN),
            wide,
        )
        .await;
    assert_eq!(status, 422, "{problem}");
    assert!(problem.to_string().contains("1081"), "{problem}");
    assert!(!pointers(&problem).is_empty(), "{problem}");
    // Scans per batch: 3 pass, 4 are refused at /scans. Short ranges keep the body small.
    let path = format!("/api/v1/rooms/{room_id}/scans");
    let scans = |n: usize, t: f64| -> Value {
        json!({"scans": (0..n).map(|i| flat_scan("lrf-a", t + 0.025 * i as f64, 1081, 1.0)).collect::<Vec<_>>()})
    };
    let three = scans(3, 1765000000.0);
    assert!(serde_json::to_vec(&three).expect("json").len() < 30000);
    let (status, ack) = s.post(&path, Some(ADMIN), three).await;
    assert_eq!(status, 202, "{ack}");
    let (status, problem) = s.post(&path, Some(ADMIN), scans(4, 1765000001.0)).await;
    assert_eq!(status, 422);
    assert_eq!(pointers(&problem), vec!["/scans"]);
    // Body: 30000 bytes is the limit.
    let big = json!({"scans": (0..3).map(|i| json!({"sensor_id": "lrf-a", "stamp": 1765000002.0 + i as f64, "ranges": vec![1.234_567_8; 1081]})).collect::<Vec<_>>()});
    assert!(serde_json::to_vec(&big).expect("json").len() > 30000);
    let (status, problem) = s.post(&path, Some(ADMIN), big).await;
    assert_eq!(status, 413, "{problem}");
    assert!(
        problem["detail"].as_str().unwrap_or("").contains("30000"),
        "{problem}"
    );
    let session_id = ack["session_id"].as_str().expect("session");
    let session = s.wait_processed(session_id).await;
    assert_eq!(session["scans_accepted"], 3);
}
