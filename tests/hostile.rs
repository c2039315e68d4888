//! The hostile-client battery (issue #17): one faulty or hostile client must never hurt
//! anyone else. Each test runs the real binary on port 0 and attacks it the way the issue
//! did; memory is read from `/proc/<pid>/status` (`VmRSS`, and `VmHWM` for the peak).

use crate::common;

use std::time::{Duration, Instant};

use common::{ADMIN, Server, temp_db};
use serde_json::Value;

/// A `/proc/<pid>/status` field in bytes (`VmRSS`, `VmHWM`).
fn proc_status_bytes(pid: u32, field: &str) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).expect("/proc is readable");
    let line = status
        .lines()
        .find(|l| l.starts_with(&format!("{field}:")))
        .unwrap_or_else(|| panic!("{field} in /proc/{pid}/status"));
    let kib: u64 = line
        .split_whitespace()
        .nth(1)
        .and_then(|v| v.parse().ok())
        .expect("a number of kB");
    kib * 1024
}

const MIB: u64 = 1024 * 1024;

/// 4 concurrent ~15 MiB bodies of empty scans: every request is answered (422 at
/// `/scans`, the batch limit found while parsing), and the peak memory stays within
/// 3 × the bodies in flight plus a constant (4.1 GB before the fix).
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn json_amplification_is_bounded_by_the_body() {
    let (_dir, db) = temp_db();
    let server = Server::start(&db, &[]);
    let room = server.room_with_sensors(&[("lrf-a", 0.0, 0.0, 0.0)]).await;
    let ingest = server.token("ingest", &room).await;
    let pid = server.child.id();
    let scan = br#"{"sensor_id":"lrf-a","stamp":1,"ranges":[],"intensities":[]},"#;
    let mut body = b"{\"scans\":[".to_vec();
    while body.len() + scan.len() < 15 * MIB as usize {
        body.extend_from_slice(scan);
    }
    body.pop();
    body.extend_from_slice(b"]}");
    let body = bytes::Bytes::from(body);
    let before = proc_status_bytes(pid, "VmRSS");
    let started = Instant::now();
    let requests = (0..4).map(|_| {
        let request = server
            .client
            .post(server.url(&format!("/api/v1/rooms/{room}/scans")))
            .bearer_auth(&ingest)
            .header("content-type", "application/json")
            .body(body.clone())
            .send();
        async move {
            let response = request.await.expect("every request is answered");
            let status = response.status().as_u16();
            let problem: Value = response.json().await.expect("a problem body");
            (status, problem)
        }
    });
    for (status, problem) in futures_util::future::join_all(requests).await {
        assert_eq!(status, 422, "{problem}");
        assert_eq!(common::pointers(&problem), ["/scans"], "{problem}");
    }
    let peak = proc_status_bytes(pid, "VmHWM");
    let in_flight = 4 * body.len() as u64;
    eprintln!(
        "json amplification: RSS {} MiB before, peak {} MiB, bodies {} MiB, {:.2} s",
        before / MIB,
        peak / MIB,
        in_flight / MIB,
        started.elapsed().as_secs_f64()
    );
    assert!(
        peak <= before + 3 * in_flight + 64 * MIB,
        "peak RSS {} MiB for {} MiB of bodies (from {} MiB)",
        peak / MIB,
        in_flight / MIB,
        before / MIB
    );
    // The server still serves.
    let (status, _) = server.get("/api/v1/rooms", Some(ADMIN)).await;
    assert_eq!(status, 200);
}

/// A scan with far more beams than any sensor may have is refused at its ranges while
/// parsing, for JSON and binary alike.
#[tokio::test]
async fn beams_beyond_the_limit_point_at_the_ranges() {
    let (_dir, db) = temp_db();
    let server = Server::start(&db, &["--max-beams", "2000"]);
    let room = server.room_with_sensors(&[("lrf-a", 0.0, 0.0, 0.0)]).await;
    let many = common::flat_scan("lrf-a", 1.0, 100_000, 1.0);
    let (status, problem) = server
        .post(
            &format!("/api/v1/rooms/{room}/scans"),
            Some(ADMIN),
            serde_json::json!({ "scans": [many] }),
        )
        .await;
    assert_eq!(status, 422, "{problem}");
    assert_eq!(common::pointers(&problem), ["/scans/0/ranges"], "{problem}");
    assert!(problem.to_string().contains("2000"), "{problem}");
}

/// 2 000 anonymous requests with made-up methods and paths leave `/metrics` the size it
/// was after the first few (it grew from 2.6 kB to 172 kB before the fix).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn made_up_methods_and_paths_do_not_grow_metrics() {
    let (_dir, db) = temp_db();
    let server = Server::start(&db, &[]);
    let metrics_bytes = || async {
        let (status, body) = server.get("/metrics", None).await;
        assert_eq!(status, 200);
        body.as_str().expect("Prometheus text").len()
    };
    let send = |i: usize| {
        let method = reqwest::Method::from_bytes(format!("X{i}Q").as_bytes()).expect("a method");
        let path = match i % 3 {
            0 => format!("/made/up/{i}"),
            1 => format!("/api/v1/rooms/room-{i}"),
            _ => format!("/api/v1/sessions/s{i}/scans"),
        };
        server.client.request(method, server.url(&path)).send()
    };
    for i in 0..30 {
        send(i).await.expect("answered");
    }
    let _ = server.get("/made/up/path", None).await;
    let after_warmup = metrics_bytes().await;
    for chunk in (30..2030).collect::<Vec<_>>().chunks(50) {
        let answers = futures_util::future::join_all(chunk.iter().map(|&i| send(i))).await;
        for answer in answers {
            let status = answer.expect("answered").status().as_u16();
            assert!((400..500).contains(&status), "{status}");
        }
    }
    let after = metrics_bytes().await;
    eprintln!("metrics: {after_warmup} bytes after warm-up, {after} bytes after 2 000 more");
    assert!(
        after <= after_warmup + 512,
        "/metrics grew from {after_warmup} to {after} bytes"
    );
    let text = server.get("/metrics", None).await.1;
    assert!(
        text.as_str()
            .is_some_and(|t| t.contains("method=\"other\"")),
        "{text}"
    );
}

/// The viewer and the API are served with a CSP that allows no inline script, and with
/// `nosniff`, no framing and no referrer.
#[tokio::test]
async fn browser_headers_are_on_the_viewer_and_the_api() {
    let (_dir, db) = temp_db();
    let server = Server::start(&db, &[]);
    for path in ["/", "/js/main.js", "/api/v1/rooms", "/no/such/page"] {
        let response = server
            .client
            .get(server.url(path))
            .bearer_auth(ADMIN)
            .send()
            .await
            .expect("answered");
        let header = |name: &str| {
            response
                .headers()
                .get(name)
                .and_then(|v| v.to_str().ok())
                .unwrap_or_default()
                .to_string()
        };
        let csp = header("content-security-policy");
        assert!(csp.contains("script-src 'self'"), "{path}: {csp}");
        assert!(!csp.contains("unsafe-inline"), "{path}: {csp}");
        assert!(csp.contains("frame-ancestors 'none'"), "{path}: {csp}");
        assert_eq!(header("x-content-type-options"), "nosniff", "{path}");
        assert_eq!(header("referrer-policy"), "no-referrer", "{path}");
    }
    // The viewer itself has no inline script or style for that policy to block.
    let web = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../web/index.html");
    let html = std::fs::read_to_string(web).expect("the viewer's page");
    for tag in html.split('<').skip(1) {
        let tag = tag.split('>').next().unwrap_or_default();
        assert!(!tag.starts_with("style"), "inline <style>: {tag}");
        assert!(!tag.contains(" style="), "inline style attribute: {tag}");
        assert!(!tag.contains(" on"), "inline handler: {tag}");
        if tag.starts_with("script") {
            assert!(tag.contains("src="), "inline <script>: {tag}");
        }
    }
}

/// `serve` refuses a short or low-entropy admin token with a message saying why, and
/// starts with a strong one.
#[test]
fn weak_admin_tokens_are_refused_at_start() {
    let (_dir, db) = temp_db();
    for (weak, why) in [
        ("test-admin-token", "at least 32"),
        ("aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa", "repeat"),
        ("abcdefghijklmnopqrstuvwxyz0123456789", "run"),
    ] {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_lidarspace"))
            .args(["serve", "--bind", "127.0.0.1:0", "--admin-token", weak])
            .arg("--database")
            .arg(format!("sqlite://{}", db.display()))
            .output()
            .expect("the binary runs");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{weak}: started");
        assert!(
            stderr.contains("too weak") && stderr.contains(why),
            "{weak}: {stderr}"
        );
    }
}

/// A read token with its secret and id.
async fn read_token(server: &Server, room: &str) -> (String, String) {
    let (status, created) = server
        .post(
            "/api/v1/tokens",
            Some(ADMIN),
            serde_json::json!({"scope": "read", "room_id": room, "name": "viewer"}),
        )
        .await;
    assert_eq!(status, 201, "{created}");
    let secret = created["token"].as_str().expect("the secret").to_string();
    let id = created["id"].as_str().expect("the id").to_string();
    (secret, id)
}

async fn revoke(server: &Server, token_id: &str) {
    let (status, body) = server
        .req(
            reqwest::Method::DELETE,
            &format!("/api/v1/tokens/{token_id}"),
            Some(ADMIN),
            None,
        )
        .await;
    assert_eq!(status, 204, "{body}");
}

/// Waits for the server to close `ws`, returning the close code and how long it took.
async fn closed_within(
    ws: &mut tokio_tungstenite::WebSocketStream<
        tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>,
    >,
    limit: Duration,
) -> (Option<u16>, Duration) {
    use futures_util::StreamExt;
    use tokio_tungstenite::tungstenite::Message;
    let started = Instant::now();
    loop {
        let left = limit.saturating_sub(started.elapsed());
        match tokio::time::timeout(left, ws.next()).await {
            Err(_) => panic!("still open after {limit:?}"),
            Ok(Some(Ok(Message::Close(frame)))) => {
                return (frame.map(|f| u16::from(f.code)), started.elapsed());
            }
            Ok(Some(Ok(_))) => continue,
            Ok(Some(Err(_)) | None) => return (None, started.elapsed()),
        }
    }
}

/// A live socket of a revoked token closes with 1008 within 5 s, whether it was opened
/// with the bearer header or with a ticket; an unused ticket of a revoked token is
/// refused (the socket stayed open 20 s and more before the fix).
#[tokio::test]
async fn revocation_closes_live_sockets_and_kills_tickets() {
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    let (_dir, db) = temp_db();
    let server = Server::start(&db, &[]);
    let room = server.room_with_sensors(&[("lrf-a", 0.0, 0.0, 0.0)]).await;
    let ws_base = server.base.replacen("http", "ws", 1);
    let (secret, id) = read_token(&server, &room).await;
    let mut request = format!("{ws_base}/api/v1/rooms/{room}/live")
        .into_client_request()
        .expect("request");
    request.headers_mut().insert(
        "authorization",
        format!("Bearer {secret}").parse().expect("header"),
    );
    let (mut by_header, _) = tokio_tungstenite::connect_async(request)
        .await
        .expect("connects");
    let ticket_for = |secret: String| {
        let server = &server;
        let room = room.clone();
        async move {
            let (status, body) = server
                .post(
                    "/api/v1/live-tickets",
                    Some(&secret),
                    serde_json::json!({ "room_id": room }),
                )
                .await;
            assert_eq!(status, 201, "{body}");
            body["ticket"].as_str().expect("a ticket").to_string()
        }
    };
    let used = ticket_for(secret.clone()).await;
    let unused = ticket_for(secret.clone()).await;
    let (mut by_ticket, _) = tokio_tungstenite::connect_async(format!(
        "{ws_base}/api/v1/rooms/{room}/live?ticket={used}"
    ))
    .await
    .expect("connects with the ticket");
    revoke(&server, &id).await;
    for ws in [&mut by_header, &mut by_ticket] {
        let (code, took) = closed_within(ws, Duration::from_secs(5)).await;
        eprintln!("revoked token's socket closed with {code:?} after {took:?}");
        assert_eq!(code, Some(1008));
    }
    match tokio_tungstenite::connect_async(format!(
        "{ws_base}/api/v1/rooms/{room}/live?ticket={unused}"
    ))
    .await
    {
        Err(tokio_tungstenite::tungstenite::Error::Http(response)) => {
            assert_eq!(response.status().as_u16(), 401)
        }
        other => panic!(
            "a revoked token's ticket must be refused: {:?}",
            other.map(|r| r.1)
        ),
    }
}

/// A slow-loris client that trickles its headers is cut off after the header-read
/// timeout (before the fix it was served for as long as it kept trickling).
#[tokio::test]
async fn slow_headers_are_cut_off() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let (_dir, db) = temp_db();
    let server = Server::start(&db, &["--header-read-timeout", "1s"]);
    let addr = server.base.trim_start_matches("http://").to_string();
    let stream = tokio::net::TcpStream::connect(&addr)
        .await
        .expect("connects");
    let (mut read, mut write) = stream.into_split();
    let started = Instant::now();
    let trickle = tokio::spawn(async move {
        if write
            .write_all(b"GET /api/v1/rooms HTTP/1.1\r\nHost: x\r\n")
            .await
            .is_err()
        {
            return;
        }
        for i in 0..100 {
            tokio::time::sleep(Duration::from_millis(200)).await;
            if write
                .write_all(format!("X-Slow-{i}: a\r\n").as_bytes())
                .await
                .is_err()
            {
                return;
            }
        }
    });
    let mut buf = [0u8; 1024];
    let ended = tokio::time::timeout(Duration::from_secs(10), async {
        loop {
            match read.read(&mut buf).await {
                Ok(0) | Err(_) => return,
                Ok(_) => continue,
            }
        }
    })
    .await;
    let took = started.elapsed();
    trickle.abort();
    eprintln!("slow-loris connection closed after {took:?}");
    assert!(ended.is_ok(), "still open after 10 s of trickled headers");
    assert!(took < Duration::from_secs(4), "closed only after {took:?}");
    // Everyone else is still served.
    let (status, _) = server.get("/api/v1/rooms", Some(ADMIN)).await;
    assert_eq!(status, 200);
}

/// Beyond `--max-connections` a connection is closed at once and counted; when one
/// goes, the next is served (before the fix every connection was served).
#[tokio::test]
async fn connections_beyond_the_cap_are_closed() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let (_dir, db) = temp_db();
    let server = Server::start(
        &db,
        &["--max-connections", "3", "--header-read-timeout", "30s"],
    );
    let addr = server.base.trim_start_matches("http://").to_string();
    let mut idle = Vec::new();
    for _ in 0..3 {
        idle.push(
            tokio::net::TcpStream::connect(&addr)
                .await
                .expect("connects"),
        );
    }
    tokio::time::sleep(Duration::from_millis(200)).await;
    let mut extra = tokio::net::TcpStream::connect(&addr)
        .await
        .expect("the kernel accepts");
    let _ = extra
        .write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
        .await;
    let mut answer = Vec::new();
    let read = tokio::time::timeout(Duration::from_secs(5), extra.read_to_end(&mut answer)).await;
    assert!(
        read.is_ok(),
        "the connection over the cap was neither served nor closed"
    );
    assert!(
        answer.is_empty(),
        "served over the cap: {}",
        String::from_utf8_lossy(&answer)
    );
    drop(idle.pop());
    let mut metrics = String::new();
    for _ in 0..50 {
        tokio::time::sleep(Duration::from_millis(100)).await;
        if let Ok(response) = server.client.get(server.url("/metrics")).send().await {
            metrics = response.text().await.expect("the metrics");
            break;
        }
    }
    assert!(
        metrics.contains("lidarspace_connections_refused_total 1"),
        "{metrics}"
    );
}

type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// A live socket of the room, with `token` in the bearer header.
async fn room_socket(server: &Server, room: &str, token: &str) -> Result<Ws, u16> {
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    let ws_base = server.base.replacen("http", "ws", 1);
    let mut request = format!("{ws_base}/api/v1/rooms/{room}/live")
        .into_client_request()
        .expect("request");
    request.headers_mut().insert(
        "authorization",
        format!("Bearer {token}").parse().expect("header"),
    );
    match tokio_tungstenite::connect_async(request).await {
        Ok((ws, _)) => Ok(ws),
        Err(tokio_tungstenite::tungstenite::Error::Http(response)) => {
            Err(response.status().as_u16())
        }
        Err(e) => panic!("live socket: {e}"),
    }
}

/// Live sockets are pinged; one that reads (and so answers pings) stays open, one that
/// stays silent is closed with 1001 after the idle timeout (it stayed open forever
/// before the fix).
#[tokio::test]
async fn silent_live_sockets_are_closed() {
    use futures_util::StreamExt;
    use tokio_tungstenite::tungstenite::Message;
    let (_dir, db) = temp_db();
    let server = Server::start(
        &db,
        &["--ws-ping-interval", "300ms", "--ws-idle-timeout", "1s"],
    );
    let room = server.room_with_sensors(&[("lrf-a", 0.0, 0.0, 0.0)]).await;
    let mut listening = room_socket(&server, &room, ADMIN).await.expect("opens");
    let mut silent = room_socket(&server, &room, ADMIN).await.expect("opens");
    let started = Instant::now();
    let mut pings = 0;
    while started.elapsed() < Duration::from_secs(3) {
        match tokio::time::timeout(Duration::from_millis(500), listening.next()).await {
            Err(_) => {}
            Ok(Some(Ok(Message::Ping(_)))) => pings += 1,
            Ok(Some(Ok(Message::Close(frame)))) => panic!("a listening socket closed: {frame:?}"),
            Ok(Some(Ok(_))) => {}
            Ok(other) => panic!("a listening socket ended: {other:?}"),
        }
    }
    assert!(pings >= 3, "{pings} pings in 3 s");
    // Its close frame (1001) may be lost behind the pongs it owes: it has ended either way.
    let (code, _) = closed_within(&mut silent, Duration::from_secs(2)).await;
    assert!(code.is_none() || code == Some(1001), "{code:?}");
    let metrics = server.get("/metrics", None).await.1;
    assert!(
        metrics
            .as_str()
            .is_some_and(|m| m.contains("lidarspace_live_sockets_idle_closed_total 1")),
        "{metrics}"
    );
}

/// Live sockets are capped per token (bearer and ticket sockets alike: 429) and per
/// server (503); a closed socket gives its place back.
#[tokio::test]
async fn live_sockets_are_capped_per_token_and_per_server() {
    let (_dir, db) = temp_db();
    let server = Server::start(&db, &["--max-sockets-per-token", "2", "--max-sockets", "3"]);
    let room = server.room_with_sensors(&[("lrf-a", 0.0, 0.0, 0.0)]).await;
    let (read, _) = read_token(&server, &room).await;
    let mut first = room_socket(&server, &room, &read).await.expect("opens");
    let _second = room_socket(&server, &room, &read).await.expect("opens");
    assert_eq!(room_socket(&server, &room, &read).await.err(), Some(429));
    let (status, ticket) = server
        .post(
            "/api/v1/live-tickets",
            Some(&read),
            serde_json::json!({ "room_id": room }),
        )
        .await;
    assert_eq!(status, 201, "{ticket}");
    let ws_base = server.base.replacen("http", "ws", 1);
    let by_ticket = tokio_tungstenite::connect_async(format!(
        "{ws_base}/api/v1/rooms/{room}/live?ticket={}",
        ticket["ticket"].as_str().expect("a ticket")
    ))
    .await;
    match by_ticket {
        Err(tokio_tungstenite::tungstenite::Error::Http(response)) => {
            assert_eq!(response.status().as_u16(), 429)
        }
        other => panic!(
            "a third socket of the token by ticket: {:?}",
            other.map(|r| r.1)
        ),
    }
    let _admin = room_socket(&server, &room, ADMIN).await.expect("opens");
    assert_eq!(room_socket(&server, &room, ADMIN).await.err(), Some(503));
    first.close(None).await.expect("closes");
    drop(first);
    let mut reopened = Err(0);
    for _ in 0..40 {
        tokio::time::sleep(Duration::from_millis(50)).await;
        reopened = room_socket(&server, &room, ADMIN).await;
        if reopened.is_ok() {
            break;
        }
    }
    assert!(reopened.is_ok(), "{:?}", reopened.err());
}

/// A live socket opened with a bearer token holds one of that token's concurrent
/// requests while it is open (before the fix it left the count once its 101 was sent).
#[tokio::test]
async fn live_sockets_count_against_the_token_concurrency() {
    let (_dir, db) = temp_db();
    let server = Server::start(&db, &["--max-concurrent-per-token", "2"]);
    let room = server.room_with_sensors(&[("lrf-a", 0.0, 0.0, 0.0)]).await;
    let (read, _) = read_token(&server, &room).await;
    let path = format!("/api/v1/rooms/{room}");
    assert_eq!(server.get(&path, Some(&read)).await.0, 200);
    let mut first = room_socket(&server, &room, &read).await.expect("opens");
    let _second = room_socket(&server, &room, &read).await.expect("opens");
    let (status, problem) = server.get(&path, Some(&read)).await;
    assert_eq!(status, 429, "{problem}");
    first.close(None).await.expect("closes");
    drop(first);
    let mut status = 0;
    for _ in 0..40 {
        tokio::time::sleep(Duration::from_millis(50)).await;
        status = server.get(&path, Some(&read)).await.0;
        if status == 200 {
            break;
        }
    }
    assert_eq!(status, 200);
}

/// A scan whose own pose lies outside the room (plus the margin) is refused at the
/// pose's field; nothing of its batch is journaled (before the fix anything within
/// ±1e5 m was taken).
#[tokio::test]
async fn poses_outside_the_room_are_refused() {
    let (_dir, db) = temp_db();
    let server = Server::start(&db, &["--pose-margin", "2"]);
    let room = server.room_with_sensors(&[("lrf-a", 0.0, 0.0, 0.0)]).await;
    let mut inside = common::flat_scan("lrf-a", 1.0, 1081, 3.0);
    inside["pose"] = serde_json::json!({"x": -8.0, "y": 7.0, "theta": 0.5});
    let mut outside = common::flat_scan("lrf-a", 2.0, 1081, 3.0);
    outside["pose"] = serde_json::json!({"x": 8.0, "y": -90000.0, "theta": 0.0});
    let (status, problem) = server
        .post(
            &format!("/api/v1/rooms/{room}/scans"),
            Some(ADMIN),
            serde_json::json!({ "scans": [inside.clone(), outside] }),
        )
        .await;
    assert_eq!(status, 422, "{problem}");
    assert_eq!(common::pointers(&problem), ["/scans/1/pose/y"], "{problem}");
    let (status, body) = server
        .post(
            &format!("/api/v1/rooms/{room}/scans"),
            Some(ADMIN),
            serde_json::json!({ "scans": [inside] }),
        )
        .await;
    assert_eq!(status, 202, "{body}");
    assert_eq!(body["accepted"], 1, "{body}");
}

/// Prometheus counter value of `name` (0 when absent).
async fn counter(server: &Server, name: &str) -> f64 {
    let text = server.get("/metrics", None).await.1;
    text.as_str()
        .unwrap_or_default()
        .lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.parse().ok())
        .unwrap_or(0.0)
}

/// A 2 km square room with one UTM-30LX, and its open session.
async fn hangar_session(server: &Server) -> String {
    let (status, room) = server
        .post(
            "/api/v1/rooms",
            Some(ADMIN),
            serde_json::json!({"name": "hangar", "width_m": 2000.0, "depth_m": 2000.0}),
        )
        .await;
    assert_eq!(status, 201, "{room}");
    let room = room["id"].as_str().expect("room id").to_string();
    let (status, body) = server
        .put(
            &format!("/api/v1/rooms/{room}/sensors/lrf-a"),
            Some(ADMIN),
            common::utm30lx(0.0, 0.0, 0.0),
        )
        .await;
    assert_eq!(status, 201, "{body}");
    server.open_session(&room).await
}

/// Posts `batches.0` batches of `batches.1` scans, `step_s` apart, every beam at
/// `range_m`, each scan at its own pose scattered over the hangar (seeded).
async fn post_pose_flood(
    server: &Server,
    session: &str,
    seed: u64,
    batches: (usize, usize),
    step_s: f64,
    range_m: f64,
) {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let mut stamp = 1.0;
    for _ in 0..batches.0 {
        let scans: Vec<Value> = (0..batches.1)
            .map(|_| {
                stamp += step_s;
                let mut scan = common::flat_scan("lrf-a", stamp, 1081, range_m);
                scan["pose"] = serde_json::json!({
                    "x": rng.random_range(-2000.0..2000.0),
                    "y": rng.random_range(-2000.0..2000.0),
                    "theta": rng.random_range(-3.0..3.0),
                });
                scan
            })
            .collect();
        let (status, body) = server
            .post(
                &format!("/api/v1/sessions/{session}/scans"),
                Some(ADMIN),
                serde_json::json!({ "scans": scans }),
            )
            .await;
        assert_eq!(status, 202, "{body}");
    }
}

/// A pose flood over a large room: scans at scattered poses with 29 m ranges. The
/// session's map stays within `--max-map-bytes` (least-seen chunks dropped and counted),
/// so RSS grows by a few MiB; before the fix every place reached made a 192 KiB chunk
/// (4.0 GB for the issue's flood, never freed).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_pose_flood_keeps_the_map_within_its_cap() {
    let (_dir, db) = temp_db();
    let server = Server::start(&db, &["--max-map-bytes", "8388608"]);
    let session = hangar_session(&server).await;
    let pid = server.child.id();
    let before = proc_status_bytes(pid, "VmRSS");
    post_pose_flood(&server, &session, 17, (8, 100), 0.025, 29.0).await;
    server.wait_processed(&session).await;
    let after = proc_status_bytes(pid, "VmRSS");
    let dropped = counter(&server, "lidarspace_map_chunks_dropped_total").await;
    eprintln!(
        "pose flood: RSS {} MiB before, {} MiB after 800 scans; {dropped} map chunks dropped",
        before / MIB,
        after / MIB
    );
    // These 800 scans reach about 45 000 chunks: some 8 GiB of grid without the cap.
    assert!(dropped > 1000.0, "{dropped} chunks dropped");
    assert!(
        after <= before + 128 * MIB,
        "RSS grew from {} MiB to {} MiB",
        before / MIB,
        after / MIB
    );
}

/// A flood of random bearer secrets from one address: after a small budget of failed
/// lookups every one is refused from memory (429, then 401 for a repeat) without a
/// database query or a limiter bucket each, while a token that works keeps working
/// (before the fix every random secret got its own burst and a lookup).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn random_tokens_cost_no_lookup_each() {
    let (_dir, db) = temp_db();
    let server = Server::start(&db, &[]);
    let room = server.room_with_sensors(&[("lrf-a", 0.0, 0.0, 0.0)]).await;
    let (read, _) = read_token(&server, &room).await;
    let path = format!("/api/v1/rooms/{room}");
    assert_eq!(server.get(&path, Some(&read)).await.0, 200);
    let mut statuses = std::collections::BTreeMap::new();
    for chunk in (0..400).collect::<Vec<u32>>().chunks(10) {
        let answers = futures_util::future::join_all(chunk.iter().map(|i| {
            let secret = format!("lds_{i:064x}");
            let path = path.clone();
            let server = &server;
            async move { server.get(&path, Some(&secret)).await.0 }
        }))
        .await;
        for status in answers {
            *statuses.entry(status).or_insert(0) += 1;
        }
    }
    // The same unknown secret again and again is answered from the negative cache.
    let first = format!("lds_{:064x}", 0);
    for _ in 0..50 {
        assert_eq!(server.get(&path, Some(&first)).await.0, 401);
    }
    let lookups = counter(&server, "lidarspace_auth_failures_total").await;
    let unchecked = counter(&server, "lidarspace_auth_refused_unchecked_total").await;
    eprintln!(
        "random tokens: statuses {statuses:?}; {lookups} failed lookups, {unchecked} refused unchecked"
    );
    assert!(
        statuses.keys().all(|s| *s == 401 || *s == 429),
        "{statuses:?}"
    );
    assert!(
        statuses.get(&429).copied().unwrap_or(0) >= 360,
        "{statuses:?}"
    );
    assert!(lookups <= 32.0, "{lookups} lookups for 450 random secrets");
    assert!(unchecked >= 400.0, "{unchecked}");
    // The working token is not locked out by the flood from its address.
    assert_eq!(server.get(&path, Some(&read)).await.0, 200);
}

/// Live routes check credentials before looking the room or session up (401, not 404,
/// for an unknown id), and a ticket is spent only by an upgrade: a plain GET with it
/// leaves it usable (before the fix it answered 404 for unknown ids and burnt the ticket).
#[tokio::test]
async fn live_routes_check_credentials_first_and_spend_tickets_on_upgrade() {
    let (_dir, db) = temp_db();
    let server = Server::start(&db, &[]);
    let room = server.room_with_sensors(&[("lrf-a", 0.0, 0.0, 0.0)]).await;
    let ws_base = server.base.replacen("http", "ws", 1);
    for path in [
        "/api/v1/rooms/room_nosuchroom/live",
        "/api/v1/sessions/ses_nosuchsession/live",
    ] {
        match tokio_tungstenite::connect_async(format!("{ws_base}{path}")).await {
            Err(tokio_tungstenite::tungstenite::Error::Http(response)) => {
                assert_eq!(response.status().as_u16(), 401, "{path}")
            }
            other => panic!("{path}: {:?}", other.map(|r| r.1)),
        }
    }
    let (status, ticket) = server
        .post(
            "/api/v1/live-tickets",
            Some(ADMIN),
            serde_json::json!({ "room_id": room }),
        )
        .await;
    assert_eq!(status, 201, "{ticket}");
    let ticket = ticket["ticket"].as_str().expect("a ticket").to_string();
    let live = format!("/api/v1/rooms/{room}/live?ticket={ticket}");
    let (status, _) = server.get(&live, None).await;
    assert_eq!(status, 400, "a plain GET is not an upgrade");
    let (ws, _) = tokio_tungstenite::connect_async(format!("{ws_base}{live}"))
        .await
        .expect("the ticket still opens a socket");
    drop(ws);
    match tokio_tungstenite::connect_async(format!("{ws_base}{live}")).await {
        Err(tokio_tungstenite::tungstenite::Error::Http(response)) => {
            assert_eq!(response.status().as_u16(), 401)
        }
        other => panic!("a spent ticket opened a socket: {:?}", other.map(|r| r.1)),
    }
}

/// A room's sessions come a page at a time with a cursor, newest first, and the worker
/// handles of closed sessions are let go (one was kept per session forever before).
#[tokio::test]
async fn sessions_page_with_a_cursor_and_closed_workers_are_let_go() {
    let (_dir, db) = temp_db();
    let server = Server::start(&db, &[]);
    let room = server.room_with_sensors(&[("lrf-a", 0.0, 0.0, 0.0)]).await;
    let mut opened = Vec::new();
    for _ in 0..7 {
        // Opening a session closes the room's previous one.
        opened.push(server.open_session(&room).await);
    }
    opened.reverse();
    let mut listed = Vec::new();
    let mut cursor: Option<String> = None;
    let mut pages = 0;
    loop {
        let mut path = format!("/api/v1/rooms/{room}/sessions?limit=3");
        if let Some(c) = &cursor {
            path.push_str(&format!("&cursor={c}"));
        }
        let (status, page) = server.get(&path, Some(ADMIN)).await;
        assert_eq!(status, 200, "{page}");
        pages += 1;
        for s in page["sessions"].as_array().expect("sessions") {
            listed.push(s["id"].as_str().expect("an id").to_string());
        }
        match page["next_cursor"].as_str() {
            Some(c) => cursor = Some(c.to_string()),
            None => break,
        }
    }
    assert_eq!(pages, 3);
    assert_eq!(listed, opened, "every session once, newest first");
    let (status, problem) = server
        .get(
            &format!("/api/v1/rooms/{room}/sessions?limit=100000"),
            Some(ADMIN),
        )
        .await;
    assert_eq!(status, 422, "{problem}");
    assert_eq!(common::pointers(&problem), ["/limit"]);
    let (status, problem) = server
        .get(
            &format!("/api/v1/rooms/{room}/sessions?cursor=nonsense"),
            Some(ADMIN),
        )
        .await;
    assert_eq!(status, 422, "{problem}");
    assert_eq!(common::pointers(&problem), ["/cursor"]);
    let workers = counter(&server, "lidarspace_session_workers").await;
    assert!(
        workers <= 2.0,
        "{workers} worker handles for 1 open session"
    );
}

/// Asking for the same k-means map again is answered from a bounded cache (it was
/// recomputed on every request before).
#[tokio::test]
async fn kmeans_maps_are_cached() {
    let (_dir, db) = temp_db();
    let server = Server::start(&db, &[]);
    let room = server.room_with_sensors(&[("lrf-a", 0.0, 0.0, 0.0)]).await;
    let session = server.open_session(&room).await;
    let path = format!("/api/v1/sessions/{session}/map?method=kmeans&k=5");
    let (status, first) = server.get(&path, Some(ADMIN)).await;
    assert_eq!(status, 200, "{first}");
    for _ in 0..5 {
        let (status, again) = server.get(&path, Some(ADMIN)).await;
        assert_eq!(status, 200);
        assert_eq!(again, first);
    }
    assert_eq!(
        counter(&server, "lidarspace_kmeans_cache_misses_total").await,
        1.0
    );
    assert_eq!(
        counter(&server, "lidarspace_kmeans_cache_hits_total").await,
        5.0
    );
    for k in 1..=100 {
        let path = format!("/api/v1/sessions/{session}/map?method=kmeans&k={k}");
        assert_eq!(server.get(&path, Some(ADMIN)).await.0, 200);
    }
    // k = 5 was pushed out by the 100 others: computed again.
    assert_eq!(server.get(&path, Some(ADMIN)).await.0, 200);
    assert_eq!(
        counter(&server, "lidarspace_kmeans_cache_misses_total").await,
        101.0
    );
}

/// What the calm room saw while another room was flooded.
struct Fairness {
    /// The calm room's answers by status.
    calm: std::collections::BTreeMap<u16, u32>,
    /// The calm room's request latencies, seconds, sorted.
    latencies: Vec<f64>,
    /// The flooded room's 503s.
    flood_refused: u64,
}

impl Fairness {
    fn report(&self, what: &str) {
        let latencies = &self.latencies;
        eprintln!(
            "{what}: calm room {:?}, latency p50 {:.3} s p95 {:.3} s; flooded room 503s: {}; load {}",
            self.calm,
            latencies[latencies.len() / 2],
            latencies[latencies.len() * 95 / 100],
            self.flood_refused,
            std::fs::read_to_string("/proc/loadavg")
                .unwrap_or_default()
                .trim()
        );
    }

    /// The calm room got 202 every time, and the flood was refused at least once.
    fn assert_fair(&self) {
        assert_eq!(self.calm.get(&202).copied(), Some(40), "{:?}", self.calm);
        assert!(
            self.flood_refused > 0,
            "the flood was never refused: no overload to be fair about"
        );
    }
}

/// How the flood posts its batches.
#[derive(Clone, Copy, PartialEq)]
enum FloodBody {
    /// 50-scan JSON batches.
    Json,
    /// 200-scan binary batches: cheap to decode, so a refused poster is back at once
    /// and the journal writer's queue is what fills.
    Binary,
}

/// Floods one room with `flooders` concurrent posters while another room posts one
/// scan every 25 ms, 40 times.
async fn flood_one_room(server_args: &[&str], flooders: u32, body: FloodBody) -> Fairness {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
    let (_dir, db) = temp_db();
    let mut args = vec!["--rate-limit", "0", "--max-concurrent-per-token", "0"];
    args.extend_from_slice(server_args);
    let server = Arc::new(Server::start(&db, &args));
    let flooded = server.room_with_sensors(&[("lrf-a", 0.0, 0.0, 0.0)]).await;
    let calm = server.room_with_sensors(&[("lrf-a", 0.0, 0.0, 0.0)]).await;
    let flood_token = server.token("ingest", &flooded).await;
    let calm_token = server.token("ingest", &calm).await;
    let stop = Arc::new(AtomicBool::new(false));
    let flood_refused = Arc::new(AtomicU64::new(0));
    let mut tasks = Vec::new();
    for g in 0..flooders {
        let (server, room, token) = (server.clone(), flooded.clone(), flood_token.clone());
        let (stop, refused) = (stop.clone(), flood_refused.clone());
        tasks.push(tokio::spawn(async move {
            let mut stamp = 1.0 + f64::from(g) * 1e4;
            let path = format!("/api/v1/rooms/{room}/scans");
            while !stop.load(Ordering::Relaxed) {
                // A connection error (the server busy accepting) counts as neither.
                let request = server.client.post(server.url(&path)).bearer_auth(&token);
                let request = match body {
                    FloodBody::Json => {
                        let scans: Vec<Value> = (0..50)
                            .map(|_| {
                                stamp += 0.025;
                                common::flat_scan("lrf-a", stamp, 1081, 4.0)
                            })
                            .collect();
                        request.json(&serde_json::json!({ "scans": scans }))
                    }
                    FloodBody::Binary => {
                        let scans: Vec<lidarspace::wire::ScanIn> = (0..200)
                            .map(|_| {
                                stamp += 0.025;
                                lidarspace::wire::ScanIn {
                                    sensor_id: "lrf-a".into(),
                                    stamp,
                                    ranges: vec![4.0; 1081],
                                    intensities: None,
                                    pose: None,
                                }
                            })
                            .collect();
                        let bytes = lidarspace::wire::encode_binary(&scans).expect("encodes");
                        request
                            .header("content-type", lidarspace::wire::BINARY_CONTENT_TYPE)
                            .body(bytes)
                    }
                };
                let status = request
                    .send()
                    .await
                    .map_or(0, |response| response.status().as_u16());
                if status == 503 {
                    refused.fetch_add(1, Ordering::Relaxed);
                }
            }
        }));
    }
    tokio::time::sleep(Duration::from_millis(500)).await;
    let mut latencies = Vec::new();
    let mut calm_statuses = std::collections::BTreeMap::new();
    // A connection of its own per post: a pooled one the server let go of under the
    // flood would fail as a broken pipe, which says nothing about the room's share.
    let calm_client = reqwest::Client::builder()
        .pool_max_idle_per_host(0)
        .timeout(Duration::from_secs(30))
        .build()
        .expect("client");
    for i in 0..40 {
        let scan = common::flat_scan("lrf-a", 1.0 + f64::from(i) * 0.025, 1081, 4.0);
        let started = Instant::now();
        let status = calm_client
            .post(server.url(&format!("/api/v1/rooms/{calm}/scans")))
            .bearer_auth(&calm_token)
            .json(&serde_json::json!({ "scans": [scan] }))
            .send()
            .await
            .map_or(0, |response| response.status().as_u16());
        latencies.push(started.elapsed().as_secs_f64());
        *calm_statuses.entry(status).or_insert(0) += 1;
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
    stop.store(true, Ordering::Relaxed);
    for task in tasks {
        let _ = task.await;
    }
    latencies.sort_by(f64::total_cmp);
    Fairness {
        calm: calm_statuses,
        latencies,
        flood_refused: flood_refused.load(Ordering::Relaxed),
    }
}

/// One room's ingest flood gives *that room* 503s; another room posting at its usual
/// pace keeps getting 202 (before the fix the flood held every server-wide ingest slot
/// and the other room got 503 too).
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn one_rooms_flood_leaves_another_room_served() {
    let fairness = flood_one_room(
        &["--max-concurrent-ingest", "8", "--room-ingest-share", "0.5"],
        24,
        FloodBody::Json,
    )
    .await;
    fairness.report("fairness (ingest concurrency)");
    fairness.assert_fair();
}

/// With no server-wide ingest limit, the journal writer's queue is what one room's
/// flood of binary batches fills: each room may hold only its share of it, so the
/// flooded room gets 503 and the other keeps getting 202 (before the fix the queue was
/// shared and the other room got "the journal writer queue is full": 8 of its 40 posts).
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn one_rooms_flood_leaves_the_writer_queue_to_others() {
    let fairness = flood_one_room(
        &[
            "--max-concurrent-ingest",
            "0",
            "--max-ingest-backlog",
            "0",
            "--writer-queue-jobs",
            "8",
            "--room-ingest-share",
            "0.5",
        ],
        32,
        FloodBody::Binary,
    )
    .await;
    fairness.report("fairness (writer queue)");
    fairness.assert_fair();
}

/// A token without the scope is refused before its body is read: the 403 comes while
/// the body is still on its way (before the fix the server read the whole body first,
/// here waiting for bytes that never came until the body timeout).
#[tokio::test]
async fn the_scope_is_checked_before_the_body_is_read() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let (_dir, db) = temp_db();
    let server = Server::start(&db, &[]);
    let room = server.room_with_sensors(&[("lrf-a", 0.0, 0.0, 0.0)]).await;
    let (read, _) = read_token(&server, &room).await;
    let addr = server.base.trim_start_matches("http://").to_string();
    let mut stream = tokio::net::TcpStream::connect(&addr)
        .await
        .expect("connects");
    let started = Instant::now();
    stream
        .write_all(
            format!(
                "POST /api/v1/rooms/{room}/scans HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {read}\r\n\
                 Content-Type: application/json\r\nContent-Length: 15000000\r\n\r\n{{\"scans\":["
            )
            .as_bytes(),
        )
        .await
        .expect("sends the head");
    let mut answer = vec![0u8; 4096];
    let n = tokio::time::timeout(Duration::from_secs(5), stream.read(&mut answer))
        .await
        .expect("answered before the body arrived")
        .expect("readable");
    let head = String::from_utf8_lossy(&answer[..n]).to_string();
    eprintln!(
        "scope refusal after {:?} with the body unsent",
        started.elapsed()
    );
    assert!(head.starts_with("HTTP/1.1 403"), "{head}");
}

/// A flood of scans at scattered poses, 2 ms apart in scan time, each leaving the arcs
/// of its 4 m ranges as lines seen once: the moving sensors' line store stays at
/// `--max-map-lines` (least-seen lines dropped, counted); before the fix every line
/// younger than the 10 s transient timeout was kept, however many scans made them.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_line_flood_keeps_the_line_store_at_its_cap() {
    let (_dir, db) = temp_db();
    let server = Server::start(
        &db,
        &["--max-map-lines", "500", "--max-map-bytes", "8388608"],
    );
    let session = hangar_session(&server).await;
    post_pose_flood(&server, &session, 18, (4, 250), 0.002, 4.0).await;
    server.wait_processed(&session).await;
    let dropped = counter(&server, "lidarspace_map_lines_dropped_total").await;
    eprintln!("line flood: 1000 scans in 2 s of scan time; {dropped} map lines dropped (cap 500)");
    // Each scan's arc gives a few dozen lines, all within the transient timeout:
    // without the cap the store would hold them all.
    assert!(dropped >= 5000.0, "{dropped} lines dropped");
}

/// Rows of `session` in every table that holds a session's rows.
fn stored_rows(
    db: &std::path::Path,
    session: &str,
) -> std::collections::BTreeMap<&'static str, i64> {
    let conn = rusqlite::Connection::open(db).expect("the database opens");
    [
        "sessions",
        "scans",
        "tracks",
        "track_points",
        "session_maps",
        "checkpoints",
        "zone_events",
        "zone_occupancy",
    ]
    .into_iter()
    .map(|table| {
        let column = if table == "sessions" {
            "id"
        } else {
            "session_id"
        };
        let n = conn
            .query_row(
                &format!("SELECT COUNT(*) FROM {table} WHERE {column} = ?"),
                [session],
                |r| r.get(0),
            )
            .expect("counts");
        (table, n)
    })
    .collect()
}

/// `DELETE /api/v1/sessions/{id}` (admin) removes a closed session with its journal,
/// tracks, map, checkpoints and zone rows; an open one is a 409 (before, stored
/// sessions could not be deleted at all: 405).
#[tokio::test]
async fn closed_sessions_can_be_deleted_and_open_ones_cannot() {
    let (_dir, db) = temp_db();
    let server = Server::start(&db, &[]);
    let mut scenario = lidarspace_core::sim::scenarios::face_to_face();
    scenario.duration_s = 4.0;
    let room = server.scenario_room(&scenario).await;
    let (status, zone) = server
        .post(
            &format!("/api/v1/rooms/{room}/zones"),
            Some(ADMIN),
            serde_json::json!({"name": "all", "kind": "polygon",
                "points": [[0.0, 0.0], [6.8, 0.0], [6.8, 5.2], [0.0, 5.2]]}),
        )
        .await;
    assert_eq!(status, 201, "{zone}");
    let doomed = server.open_session(&room).await;
    let sensor_id = scenario.sensors[0].id.clone();
    for batch in lidarspace::gateway::batches(scenario, 3, 8, 0.0) {
        let (status, body) = server
            .post(
                &format!("/api/v1/sessions/{doomed}/scans"),
                Some(ADMIN),
                batch.body,
            )
            .await;
        assert_eq!(status, 202, "{body}");
    }
    server.wait_processed(&doomed).await;
    let path = format!("/api/v1/sessions/{doomed}");
    let (status, problem) = server
        .req(reqwest::Method::DELETE, &path, Some(ADMIN), None)
        .await;
    assert_eq!(status, 409, "{problem}");
    assert!(
        problem["detail"]
            .as_str()
            .unwrap_or_default()
            .contains("open"),
        "{problem}"
    );
    // Opening the next session closes this one.
    let kept = server.open_session(&room).await;
    let (status, _) = server
        .post(
            &format!("/api/v1/sessions/{kept}/scans"),
            Some(ADMIN),
            serde_json::json!({"scans": [common::flat_scan(&sensor_id, 1.0, 1081, 4.0)]}),
        )
        .await;
    assert_eq!(status, 202);
    let before = stored_rows(&server.db, &doomed);
    eprintln!("session rows before the delete: {before:?}");
    for table in ["sessions", "scans", "tracks", "track_points", "zone_events"] {
        assert!(before[table] > 0, "{table}: {before:?}");
    }
    let ingest = server.token("ingest", &room).await;
    let (status, _) = server
        .req(reqwest::Method::DELETE, &path, Some(&ingest), None)
        .await;
    assert_eq!(status, 403, "only the admin deletes");
    let (status, _) = server.req(reqwest::Method::DELETE, &path, None, None).await;
    assert_eq!(status, 401);
    let (status, body) = server
        .req(reqwest::Method::DELETE, &path, Some(ADMIN), None)
        .await;
    assert_eq!(status, 204, "{body}");
    let after = stored_rows(&server.db, &doomed);
    assert!(after.values().all(|n| *n == 0), "left behind: {after:?}");
    assert_eq!(server.get(&path, Some(ADMIN)).await.0, 404);
    let (status, _) = server
        .req(reqwest::Method::DELETE, &path, Some(ADMIN), None)
        .await;
    assert_eq!(status, 404);
    // The room's other session is untouched.
    assert_eq!(stored_rows(&server.db, &kept)["scans"], 1);
    assert_eq!(
        counter(&server, "lidarspace_sessions_deleted_total").await,
        1.0
    );
}

/// A room keeps at most `--max-sessions-per-room` sessions: beyond it the oldest
/// closed ones are deleted (counted), the open one and other rooms' never (before,
/// every session a room ever opened was kept).
#[tokio::test]
async fn a_room_keeps_at_most_its_cap_of_sessions() {
    let (_dir, db) = temp_db();
    let server = Server::start(
        &db,
        &[
            "--max-sessions-per-room",
            "3",
            "--journal-prune-interval",
            "100ms",
        ],
    );
    let busy = server.room_with_sensors(&[("lrf-a", 0.0, 0.0, 0.0)]).await;
    let quiet = server.room_with_sensors(&[("lrf-a", 0.0, 0.0, 0.0)]).await;
    let quiet_sessions = [
        server.open_session(&quiet).await,
        server.open_session(&quiet).await,
    ];
    let mut opened = Vec::new();
    for i in 0..7 {
        let session = server.open_session(&busy).await;
        let scan = common::flat_scan("lrf-a", 1.0 + f64::from(i), 1081, 4.0);
        let (status, _) = server
            .post(
                &format!("/api/v1/sessions/{session}/scans"),
                Some(ADMIN),
                serde_json::json!({ "scans": [scan] }),
            )
            .await;
        assert_eq!(status, 202);
        opened.push(session);
    }
    let listed = |room: String| {
        let server = &server;
        async move {
            let (status, page) = server
                .get(&format!("/api/v1/rooms/{room}/sessions"), Some(ADMIN))
                .await;
            assert_eq!(status, 200, "{page}");
            page["sessions"]
                .as_array()
                .expect("sessions")
                .iter()
                .map(|s| s["id"].as_str().expect("id").to_string())
                .collect::<Vec<_>>()
        }
    };
    let started = Instant::now();
    while listed(busy.clone()).await.len() > 3 {
        assert!(
            started.elapsed() < Duration::from_secs(20),
            "the cap was never applied"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let newest: Vec<String> = opened.iter().rev().take(3).cloned().collect();
    assert_eq!(listed(busy.clone()).await, newest);
    for gone in &opened[..4] {
        assert!(
            stored_rows(&server.db, gone).values().all(|n| *n == 0),
            "{gone}"
        );
    }
    let mut quiet_listed = listed(quiet.clone()).await;
    quiet_listed.sort();
    let mut quiet_expected = quiet_sessions.to_vec();
    quiet_expected.sort();
    assert_eq!(quiet_listed, quiet_expected);
    assert_eq!(
        counter(&server, "lidarspace_sessions_capped_total").await,
        4.0
    );
}
