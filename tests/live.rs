//! The live stream over a real WebSocket client.

mod common;

use std::time::Duration;

use common::{ADMIN, Server, temp_db};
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

async fn next_json<S>(ws: &mut S) -> Value
where
    S: StreamExt<Item = Result<Message, tokio_tungstenite::tungstenite::Error>> + Unpin,
{
    loop {
        let msg = tokio::time::timeout(Duration::from_secs(20), ws.next())
            .await
            .expect("a message in time")
            .expect("open")
            .expect("ok");
        if let Message::Text(text) = msg {
            return serde_json::from_str(text.as_str()).expect("JSON");
        }
    }
}

#[tokio::test]
async fn hello_then_frames_matching_the_people_route() {
    let (_dir, db) = temp_db();
    let s = Server::start(&db, &[]);
    let (_room_id, session_id, batches) = setup(&s).await;
    let mut request = ws_url(
        &s,
        &format!("/api/v1/sessions/{session_id}/live?points=foreground"),
    )
    .into_client_request()
    .expect("request");
    request.headers_mut().insert(
        "authorization",
        format!("Bearer {ADMIN}").parse().expect("header"),
    );
    let (mut ws, _) = tokio_tungstenite::connect_async(request)
        .await
        .expect("connects");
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

#[tokio::test]
async fn clients_that_never_read_do_not_hold_up_ingest() {
    let (_dir, db) = temp_db();
    let s = Server::start(&db, &[]);
    let (_room_id, session_id, batches) = setup(&s).await;
    // Five clients ask for every point and never read a byte.
    let mut idle = Vec::new();
    for _ in 0..5 {
        let mut request = ws_url(
            &s,
            &format!("/api/v1/sessions/{session_id}/live?points=all"),
        )
        .into_client_request()
        .expect("request");
        request.headers_mut().insert(
            "authorization",
            format!("Bearer {ADMIN}").parse().expect("header"),
        );
        idle.push(
            tokio_tungstenite::connect_async(request)
                .await
                .expect("connects")
                .0,
        );
    }
    let started = std::time::Instant::now();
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
    let (status, closed) = s
        .post(
            &format!("/api/v1/sessions/{session_id}/close"),
            Some(ADMIN),
            json!({}),
        )
        .await;
    assert_eq!(status, 200);
    assert_eq!(closed["scans_processed"], closed["scans_accepted"]);
    assert!(started.elapsed() < Duration::from_secs(60));
    drop(idle);
}
