//! Live tickets: single-use, expiring (`--ticket-ttl`), bound to their room, and no
//! substitute for a bearer token.

use crate::common;

use std::time::{Duration, SystemTime, UNIX_EPOCH};

use common::{ADMIN, Server, temp_db};
use futures_util::StreamExt;
use serde_json::{Value, json};
use tokio_tungstenite::tungstenite::{Error as WsError, Message};

fn ws_url(s: &Server, path: &str) -> String {
    format!("{}{}", s.base.replacen("http", "ws", 1), path)
}

/// The HTTP status a WebSocket handshake is refused with, or 101 when it is accepted
/// (then the first message must be `hello`).
async fn connect_status(url: &str) -> u16 {
    match tokio_tungstenite::connect_async(url).await {
        Ok((mut ws, resp)) => {
            let first = tokio::time::timeout(Duration::from_secs(10), ws.next())
                .await
                .expect("hello in time")
                .expect("open")
                .expect("ok");
            let Message::Text(text) = first else {
                panic!("expected a text hello, got {first:?}");
            };
            let hello: Value = serde_json::from_str(text.as_str()).expect("JSON");
            assert_eq!(hello["type"], "hello");
            let _ = ws.close(None).await;
            resp.status().as_u16()
        }
        Err(WsError::Http(resp)) => resp.status().as_u16(),
        Err(e) => panic!("handshake failed without an HTTP answer: {e}"),
    }
}

async fn ticket(s: &Server, token: &str, room_id: &str) -> (String, f64) {
    let (status, body) = s
        .post(
            "/api/v1/live-tickets",
            Some(token),
            json!({"room_id": room_id}),
        )
        .await;
    assert_eq!(status, 201, "{body}");
    let expires = humantime::parse_rfc3339(body["expires_at"].as_str().expect("expires_at"))
        .expect("RFC 3339")
        .duration_since(UNIX_EPOCH)
        .expect("after the epoch")
        .as_secs_f64();
    (
        body["ticket"].as_str().expect("ticket").to_string(),
        expires,
    )
}

fn unix_now() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .expect("after the epoch")
        .as_secs_f64()
}

#[tokio::test]
async fn a_ticket_opens_one_connection_of_its_own_room() {
    let (_dir, db) = temp_db();
    let s = Server::start(&db, &[]);
    let room_a = s.room_with_sensors(&[("a", 0.0, 0.0, 0.0)]).await;
    let room_b = s.room_with_sensors(&[("b", 0.0, 0.0, 0.0)]).await;
    let session_a = s.open_session(&room_a).await;
    let session_b = s.open_session(&room_b).await;
    let read_a = s.token("read", &room_a).await;

    // Default TTL: 60 s (API.md).
    let before = unix_now();
    let (t, expires) = ticket(&s, &read_a, &room_a).await;
    assert!(
        (expires - before - 60.0).abs() < 5.0,
        "expires {expires}, now {before}"
    );

    // Single use on the room stream, and on the session stream.
    let room_url =
        |t: &str, room: &str| ws_url(&s, &format!("/api/v1/rooms/{room}/live?ticket={t}"));
    assert_eq!(connect_status(&room_url(&t, &room_a)).await, 101);
    assert_eq!(connect_status(&room_url(&t, &room_a)).await, 401);
    let (t, _) = ticket(&s, &read_a, &room_a).await;
    let session_url =
        |t: &str, session: &str| ws_url(&s, &format!("/api/v1/sessions/{session}/live?ticket={t}"));
    assert_eq!(connect_status(&session_url(&t, &session_a)).await, 101);
    assert_eq!(connect_status(&session_url(&t, &session_a)).await, 401);

    // Bound to its room: refused on another room's streams; only an upgrade spends it
    // (issue #17), so it still opens its own room's stream once.
    let (t, _) = ticket(&s, &read_a, &room_a).await;
    assert_eq!(connect_status(&room_url(&t, &room_b)).await, 403);
    assert_eq!(connect_status(&room_url(&t, &room_a)).await, 101);
    assert_eq!(connect_status(&room_url(&t, &room_a)).await, 401);
    let (t, _) = ticket(&s, &read_a, &room_a).await;
    assert_eq!(connect_status(&session_url(&t, &session_b)).await, 403);

    // A read token of room A cannot get a ticket for room B; admin can for any room.
    let (status, _) = s
        .post(
            "/api/v1/live-tickets",
            Some(&read_a),
            json!({"room_id": room_b}),
        )
        .await;
    assert_eq!(status, 403);
    let (t, _) = ticket(&s, ADMIN, &room_b).await;
    assert_eq!(connect_status(&room_url(&t, &room_b)).await, 101);

    // A ticket is not a bearer token, and made-up tickets are refused.
    let (t, _) = ticket(&s, &read_a, &room_a).await;
    let (status, body) = s.get(&format!("/api/v1/rooms/{room_a}"), Some(&t)).await;
    assert_eq!(status, 401, "{body}");
    assert_eq!(
        connect_status(&room_url("ltk_0000000000000000", &room_a)).await,
        401
    );
    assert_eq!(connect_status(&room_url("", &room_a)).await, 401);
    // The failed bearer use did not spend it.
    assert_eq!(connect_status(&room_url(&t, &room_a)).await, 101);

    // Revoking the token that asked for a ticket does not matter to the ticket's short life,
    // but a revoked token gets no new ticket.
    let (_, tokens) = s.get("/api/v1/tokens", Some(ADMIN)).await;
    let id = tokens["tokens"][0]["id"]
        .as_str()
        .expect("token id")
        .to_string();
    let (status, _) = s
        .req(
            reqwest::Method::DELETE,
            &format!("/api/v1/tokens/{id}"),
            Some(ADMIN),
            None,
        )
        .await;
    assert_eq!(status, 204);
    let (status, _) = s
        .post(
            "/api/v1/live-tickets",
            Some(&read_a),
            json!({"room_id": room_a}),
        )
        .await;
    assert_eq!(status, 401);
}

#[tokio::test]
async fn tickets_expire_after_the_configured_ttl() {
    let (_dir, db) = temp_db();
    let s = Server::start(&db, &["--ticket-ttl", "1s"]);
    let room = s.room_with_sensors(&[("a", 0.0, 0.0, 0.0)]).await;
    let read = s.token("read", &room).await;
    let url = |t: &str| ws_url(&s, &format!("/api/v1/rooms/{room}/live?ticket={t}"));

    let before = unix_now();
    let (fresh, expires) = ticket(&s, &read, &room).await;
    assert!(
        (expires - before - 1.0).abs() < 0.5,
        "expires {expires}, now {before}"
    );
    let (stale, expires) = ticket(&s, &read, &room).await;
    assert_eq!(
        connect_status(&url(&fresh)).await,
        101,
        "used within its TTL"
    );
    // Wait (event-driven on the wall clock) until the second ticket is past its expiry.
    while unix_now() <= expires + 0.05 {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_eq!(connect_status(&url(&stale)).await, 401, "expired");
}

#[test]
fn a_bad_ticket_ttl_is_refused_at_start() {
    for ttl in ["0s", "soon", "2days"] {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_lidarspace"))
            .args(["serve", "--bind", "127.0.0.1:0", "--ticket-ttl", ttl])
            .output()
            .expect("runs");
        assert!(!out.status.success(), "--ticket-ttl {ttl} must be refused");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(stderr.contains("--ticket-ttl"), "{stderr}");
    }
}
