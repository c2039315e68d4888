//! The binary scan batch (`application/vnd.lidarspace.scans.v1`) against the real server:
//! processed exactly like the same JSON batch, REP 117 non-finite ranges as no return,
//! byte offsets for malformed bodies, JSON pointers for invalid ones, 415 otherwise.

use crate::common;

use common::{ADMIN, Server, pointers, temp_db};
use lidarspace::gateway;
use lidarspace::wire::{self, BINARY_CONTENT_TYPE, ScanIn};
use lidarspace_core::sim::scenarios;
use serde_json::{Value, json};

/// Posts raw bytes with a content type; (status, body as JSON).
async fn post_raw(s: &Server, path: &str, content_type: &str, body: Vec<u8>) -> (u16, Value) {
    let resp = s
        .client
        .post(s.url(path))
        .bearer_auth(ADMIN)
        .header("content-type", content_type)
        .body(body)
        .send()
        .await
        .expect("request is sent");
    let status = resp.status().as_u16();
    let text = resp.text().await.unwrap_or_default();
    (
        status,
        serde_json::from_str(&text).unwrap_or(Value::String(text)),
    )
}

/// A room with the scenario's sensors and an open session: (room id, session id).
async fn session_for(s: &Server, scenario: &lidarspace_core::sim::Scenario) -> (String, String) {
    let room_id = s.scenario_room(scenario).await;
    let session_id = s.open_session(&room_id).await;
    (room_id, session_id)
}

#[tokio::test]
async fn a_binary_batch_is_processed_like_the_same_json_batch() {
    let (_dir, db) = temp_db();
    let s = Server::start(&db, &[]);
    let mut scenario = scenarios::line();
    scenario.duration_s = 4.0;
    let batches = gateway::batches(scenario.clone(), 3, 4, 0.0);
    let (_, json_session) = session_for(&s, &scenario).await;
    let (_, binary_session) = session_for(&s, &scenario).await;
    let mut no_returns = 0usize;
    for batch in &batches {
        let (status, body) = s
            .post(
                &format!("/api/v1/sessions/{json_session}/scans"),
                Some(ADMIN),
                batch.body.clone(),
            )
            .await;
        assert_eq!(status, 202, "{body}");
        // The same scans in binary, each JSON `null` as one of REP 117's three "no return" values.
        let mut scans: Vec<ScanIn> =
            wire::decode_json(&serde_json::to_vec(&batch.body).expect("JSON"))
                .expect("the gateway's JSON decodes")
                .scans;
        for scan in &mut scans {
            for r in scan.ranges.iter_mut().filter(|r| r.is_nan()) {
                *r = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY][no_returns % 3];
                no_returns += 1;
            }
        }
        let bytes = wire::encode_binary(&scans).expect("encodes");
        let (status, body) = post_raw(
            &s,
            &format!("/api/v1/sessions/{binary_session}/scans"),
            BINARY_CONTENT_TYPE,
            bytes,
        )
        .await;
        assert_eq!(status, 202, "{body}");
        assert_eq!(body["accepted"], scans.len(), "{body}");
    }
    assert!(no_returns > 100, "the scenario has beams without return");
    for session in [&json_session, &binary_session] {
        let (status, closed) = s
            .post(
                &format!("/api/v1/sessions/{session}/close"),
                Some(ADMIN),
                json!({}),
            )
            .await;
        assert_eq!(status, 200, "{closed}");
    }
    let (from_json, from_binary) = (
        s.track_points(&json_session, 1000).await,
        s.track_points(&binary_session, 1000).await,
    );
    assert!(!from_json.is_empty(), "the walker was tracked");
    assert_eq!(from_json, from_binary);
    let (_, a) = s
        .get(&format!("/api/v1/sessions/{json_session}"), Some(ADMIN))
        .await;
    let (_, b) = s
        .get(&format!("/api/v1/sessions/{binary_session}"), Some(ADMIN))
        .await;
    assert_eq!(a["scans_processed"], b["scans_processed"]);
}

fn flat(sensor_id: &str, stamp: f64, beams: usize) -> ScanIn {
    ScanIn {
        sensor_id: sensor_id.into(),
        stamp,
        ranges: vec![2.0; beams],
        intensities: None,
        pose: None,
    }
}

#[tokio::test]
async fn malformed_and_invalid_binary_bodies_are_refused_with_offsets_and_pointers() {
    let (_dir, db) = temp_db();
    let s = Server::start(&db, &[]);
    let room_id = s.room_with_sensors(&[("lrf-a", 0.0, 0.0, 0.0)]).await;
    let path = format!("/api/v1/rooms/{room_id}/scans");
    let good = wire::encode_binary(&[flat("lrf-a", 1.0, 1081), flat("lrf-a", 1.025, 1081)])
        .expect("encodes");

    // Truncated in the second scan's ranges, one trailing byte, a wrong magic: 400 with the offset.
    let cut = good.len() - 10;
    let mut trailing = good.clone();
    trailing.push(7);
    let mut magic = good.clone();
    magic[0] = b'X';
    for (body, offset) in [
        (
            good[..cut].to_vec(),
            format!("byte offset {}", good.len() - 4 * 1081),
        ),
        (trailing, format!("byte offset {}", good.len())),
        (magic, "byte offset 0".to_string()),
        (b"garbage".to_vec(), "byte offset 0".to_string()),
    ] {
        let (status, problem) = post_raw(&s, &path, BINARY_CONTENT_TYPE, body).await;
        assert_eq!(status, 400, "{problem}");
        let detail = problem["detail"].as_str().unwrap_or_default();
        assert!(detail.contains(&offset), "{detail} names {offset}");
    }

    // Wrong beam count, unknown sensor, infinite intensity: 422 with the JSON form's pointers.
    let mut with_intensities = flat("lrf-a", 2.0, 1081);
    let mut intensities = vec![1.0; 1081];
    intensities[5] = f32::INFINITY;
    with_intensities.intensities = Some(intensities);
    let bad = wire::encode_binary(&[
        flat("lrf-a", 1.0, 1081),
        flat("lrf-a", 1.025, 1080),
        flat("lrf-z", 1.05, 1081),
        with_intensities,
    ])
    .expect("encodes");
    let (status, problem) = post_raw(&s, &path, BINARY_CONTENT_TYPE, bad).await;
    assert_eq!(status, 422, "{problem}");
    assert_eq!(
        pointers(&problem),
        vec![
            "/scans/1/ranges",
            "/scans/2/sensor_id",
            "/scans/3/intensities/5"
        ]
    );

    // Other content types: 415.
    let (status, problem) = post_raw(&s, &path, "application/octet-stream", good.clone()).await;
    assert_eq!(status, 415, "{problem}");

    // Nothing of the refused bodies was journaled; the good one is.
    let (status, body) = post_raw(&s, &path, BINARY_CONTENT_TYPE, good).await;
    assert_eq!(status, 202, "{body}");
    assert_eq!(body["accepted"], 2);
    let session_id = body["session_id"].as_str().expect("session");
    let session = s.wait_processed(session_id).await;
    assert_eq!(session["scans_accepted"], 2, "{session}");
}
