//! The hostile-client battery (issue #17): one faulty or hostile client must never hurt
//! anyone else. Each test runs the real binary on port 0 and attacks it the way the issue
//! did; memory is read from `/proc/<pid>/status` (`VmRSS`, and `VmHWM` for the peak).

mod common;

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
