//! End-to-end tests of the REST contract (API.md) against the real binary.

use crate::common;

use crate::on_both_backends;
use common::{ADMIN, Backend, Server, TestDb, flat_scan, pointers, utm30lx};
use reqwest::Method;
use serde_json::{Value, json};

on_both_backends!(
    #[tokio::test]
    service_routes_answer
);
async fn service_routes_answer(backend: Backend) {
    let db = TestDb::new(backend);
    let s = Server::start_on(&db, &[]);
    assert_eq!(s.get("/healthz", None).await.0, 200);
    assert_eq!(s.get("/readyz", None).await.0, 200);
    let metrics = s
        .client
        .get(s.url("/metrics"))
        .send()
        .await
        .expect("metrics")
        .text()
        .await
        .expect("text");
    assert!(
        metrics.contains(
            "lidarspace_http_requests_total{route=\"/healthz\",method=\"GET\",status=\"200\"} 1"
        ),
        "{metrics}"
    );
    assert!(metrics.contains("lidarspace_journal_depth"));
    let (status, doc) = s.get("/api/v1/openapi.json", None).await;
    assert_eq!(status, 200);
    assert_eq!(doc["openapi"], "3.1.0");
    assert_eq!(
        s.client
            .get(s.url("/docs/"))
            .send()
            .await
            .expect("docs")
            .status(),
        200
    );
    let (status, problem) = s.get("/no/such/route", None).await;
    assert_eq!(status, 404);
    assert_eq!(problem["status"], 404);
}

on_both_backends!(
    #[tokio::test]
    rooms_and_sensors_follow_the_contract
);
async fn rooms_and_sensors_follow_the_contract(backend: Backend) {
    let db = TestDb::new(backend);
    let s = Server::start_on(&db, &[]);
    // 401 without a token and with a bad one.
    assert_eq!(s.get("/api/v1/rooms", None).await.0, 401);
    assert_eq!(s.get("/api/v1/rooms", Some("nope")).await.0, 401);
    // 201 with the fields of API.md.
    let (status, room) = s
        .post(
            "/api/v1/rooms",
            Some(ADMIN),
            json!({"name": "lab-101", "width_m": 6.8, "depth_m": 5.2}),
        )
        .await;
    assert_eq!(status, 201);
    for field in ["id", "name", "width_m", "depth_m", "created_at"] {
        assert!(room.get(field).is_some(), "room lacks {field}: {room}");
    }
    let room_id = room["id"].as_str().expect("id");
    // 422 with a pointer, 400 malformed, 415 wrong type.
    let (status, problem) = s
        .post(
            "/api/v1/rooms",
            Some(ADMIN),
            json!({"name": "x", "width_m": -1.0, "depth_m": 5.2}),
        )
        .await;
    assert_eq!(status, 422);
    assert_eq!(pointers(&problem), vec!["/width_m"]);
    let resp = s
        .client
        .post(s.url("/api/v1/rooms"))
        .bearer_auth(ADMIN)
        .header("content-type", "application/json")
        .body("{")
        .send()
        .await
        .expect("sent");
    assert_eq!(resp.status(), 400);
    assert_eq!(resp.headers()["content-type"], "application/problem+json");
    let resp = s
        .client
        .post(s.url("/api/v1/rooms"))
        .bearer_auth(ADMIN)
        .header("content-type", "text/plain")
        .body("{}")
        .send()
        .await
        .expect("sent");
    assert_eq!(resp.status(), 415);
    // GET one, list, 404.
    assert_eq!(
        s.get(&format!("/api/v1/rooms/{room_id}"), Some(ADMIN))
            .await
            .1["name"],
        "lab-101"
    );
    assert_eq!(
        s.get("/api/v1/rooms", Some(ADMIN)).await.1["rooms"]
            .as_array()
            .map(Vec::len),
        Some(1)
    );
    assert_eq!(
        s.get("/api/v1/rooms/room_missing", Some(ADMIN)).await.0,
        404
    );
    // Sensors: 201 created, 200 replaced, 422 invalid, 404 unknown room, list.
    let path = format!("/api/v1/rooms/{room_id}/sensors/lrf-a");
    let (status, sensor) = s.put(&path, Some(ADMIN), utm30lx(0.25, 0.25, 0.8)).await;
    assert_eq!(status, 201, "{sensor}");
    assert_eq!(sensor["pose"]["theta"], 0.8);
    assert_eq!(
        s.put(&path, Some(ADMIN), utm30lx(0.3, 0.25, 0.8)).await.0,
        200
    );
    let mut bad = utm30lx(0.0, 0.0, 0.0);
    bad["angle_increment"] = json!(0.0);
    bad["range_max"] = json!(-1.0);
    let (status, problem) = s.put(&path, Some(ADMIN), bad).await;
    assert_eq!(status, 422);
    assert!(
        pointers(&problem).contains(&"/angle_increment".to_string()),
        "{problem}"
    );
    assert_eq!(
        s.put(
            &format!("/api/v1/rooms/{room_id}/sensors/bad id!"),
            Some(ADMIN),
            utm30lx(0.0, 0.0, 0.0)
        )
        .await
        .0,
        422
    );
    assert_eq!(
        s.put(
            "/api/v1/rooms/room_missing/sensors/lrf-a",
            Some(ADMIN),
            utm30lx(0.0, 0.0, 0.0)
        )
        .await
        .0,
        404
    );
    let (_, list) = s
        .get(&format!("/api/v1/rooms/{room_id}/sensors"), Some(ADMIN))
        .await;
    assert_eq!(list["sensors"][0]["pose"]["x"], 0.3);
    // Settings: defaults readable, invalid values 422 with the field, valid ones stored.
    let (status, settings) = s
        .get(&format!("/api/v1/rooms/{room_id}/settings"), Some(ADMIN))
        .await;
    assert_eq!(status, 200);
    let mut changed = settings.clone();
    changed["fusion_lag_s"] = json!(-3.0);
    let (status, problem) = s
        .put(
            &format!("/api/v1/rooms/{room_id}/settings"),
            Some(ADMIN),
            changed,
        )
        .await;
    assert_eq!(status, 422);
    let bad = pointers(&problem);
    assert!(
        !bad.is_empty() && bad.iter().all(|p| p == "/fusion_lag_s"),
        "{problem}"
    );
    let (status, problem) = s
        .put(
            &format!("/api/v1/rooms/{room_id}/settings"),
            Some(ADMIN),
            json!({"no_such_setting": 1}),
        )
        .await;
    assert_eq!(status, 422, "{problem}");
    let mut valid = settings.clone();
    valid["fusion_lag_s"] = json!(0.5);
    assert_eq!(
        s.put(
            &format!("/api/v1/rooms/{room_id}/settings"),
            Some(ADMIN),
            valid
        )
        .await
        .0,
        200
    );
    let (_, stored) = s
        .get(&format!("/api/v1/rooms/{room_id}/settings"), Some(ADMIN))
        .await;
    assert_eq!(stored["fusion_lag_s"], 0.5);
}

on_both_backends!(
    #[tokio::test]
    sessions_open_close_and_refuse_scans_when_closed
);
async fn sessions_open_close_and_refuse_scans_when_closed(backend: Backend) {
    let db = TestDb::new(backend);
    let s = Server::start_on(&db, &[]);
    let room_id = s.room_with_sensors(&[("lrf-a", 0.25, 0.25, 0.8)]).await;
    let (status, first) = s
        .post(
            &format!("/api/v1/rooms/{room_id}/sessions"),
            Some(ADMIN),
            json!({}),
        )
        .await;
    assert_eq!(status, 201);
    assert_eq!(first["state"], "open");
    let first_id = first["id"].as_str().expect("id").to_string();
    let (status, second) = s
        .post(
            &format!("/api/v1/rooms/{room_id}/sessions"),
            Some(ADMIN),
            json!({}),
        )
        .await;
    assert_eq!(status, 201);
    let second_id = second["id"].as_str().expect("id").to_string();
    // Opening the second closed the first; the list is newest first.
    let (_, list) = s
        .get(&format!("/api/v1/rooms/{room_id}/sessions"), Some(ADMIN))
        .await;
    let ids: Vec<_> = list["sessions"]
        .as_array()
        .expect("list")
        .iter()
        .map(|x| x["id"].as_str().unwrap_or("").to_string())
        .collect();
    assert_eq!(ids, vec![second_id.clone(), first_id.clone()]);
    assert_eq!(list["sessions"][1]["state"], "closed");
    // Posting to the closed one: 409.
    let batch = json!({"scans": [flat_scan("lrf-a", 1765000000.0, 1081, 3.0)]});
    assert_eq!(
        s.post(
            &format!("/api/v1/sessions/{first_id}/scans"),
            Some(ADMIN),
            batch.clone()
        )
        .await
        .0,
        409
    );
    let (status, ack) = s
        .post(
            &format!("/api/v1/sessions/{second_id}/scans"),
            Some(ADMIN),
            batch.clone(),
        )
        .await;
    assert_eq!(status, 202, "{ack}");
    let (status, closed) = s
        .post(
            &format!("/api/v1/sessions/{second_id}/close"),
            Some(ADMIN),
            json!({}),
        )
        .await;
    assert_eq!(status, 200);
    assert_eq!(closed["state"], "closed");
    // Close answers only once everything accepted is processed.
    assert_eq!(closed["scans_processed"], closed["scans_accepted"]);
    assert_eq!(closed["scans_accepted"], 1);
    assert_eq!(
        s.post(
            &format!("/api/v1/sessions/{second_id}/scans"),
            Some(ADMIN),
            batch
        )
        .await
        .0,
        409
    );
    assert_eq!(
        s.get("/api/v1/sessions/ses_missing", Some(ADMIN)).await.0,
        404
    );
    assert_eq!(
        s.post("/api/v1/sessions/ses_missing/close", Some(ADMIN), json!({}))
            .await
            .0,
        404
    );
    assert_eq!(
        s.post(
            "/api/v1/rooms/room_missing/sessions",
            Some(ADMIN),
            json!({})
        )
        .await
        .0,
        404
    );
    // People of a session with no frames yet: null stamp, no people.
    let (status, people) = s
        .get(&format!("/api/v1/sessions/{second_id}/people"), Some(ADMIN))
        .await;
    assert_eq!(status, 200);
    assert!(people["people"].as_array().is_some());
}

on_both_backends!(
    #[tokio::test]
    scans_are_validated_deduplicated_and_late_ones_counted
);
async fn scans_are_validated_deduplicated_and_late_ones_counted(backend: Backend) {
    let db = TestDb::new(backend);
    let s = Server::start_on(
        &db,
        &["--max-body-bytes", "50000", "--max-scans-per-batch", "8"],
    );
    let room_id = s
        .room_with_sensors(&[("lrf-a", 0.25, 0.25, 0.8), ("lrf-b", 6.5, 0.3, 2.3)])
        .await;
    let t0 = 1765000000.0;
    let batch: Vec<Value> = (0..4)
        .map(|i| flat_scan("lrf-a", t0 + 0.025 * i as f64, 1081, 3.0))
        .collect();
    let (status, ack) = s
        .post(
            &format!("/api/v1/rooms/{room_id}/scans"),
            Some(ADMIN),
            json!({"scans": batch}),
        )
        .await;
    assert_eq!(status, 202, "{ack}");
    assert_eq!(
        (
            ack["accepted"].as_i64(),
            ack["duplicates"].as_i64(),
            ack["late"].as_i64()
        ),
        (Some(4), Some(0), Some(0))
    );
    let session_id = ack["session_id"].as_str().expect("session").to_string();
    // The same batch again: all duplicates.
    let (_, ack) = s
        .post(
            &format!("/api/v1/sessions/{session_id}/scans"),
            Some(ADMIN),
            json!({"scans": batch}),
        )
        .await;
    assert_eq!(
        (ack["accepted"].as_i64(), ack["duplicates"].as_i64()),
        (Some(0), Some(4))
    );
    s.wait_processed(&session_id).await;
    // Older than what was processed for lrf-a: late. lrf-b has no processed scan yet: accepted.
    let late = json!({"scans": [flat_scan("lrf-a", t0 - 1.0, 1081, 3.0), flat_scan("lrf-b", t0 - 1.0, 1081, 3.0)]});
    let (_, ack) = s
        .post(
            &format!("/api/v1/sessions/{session_id}/scans"),
            Some(ADMIN),
            late,
        )
        .await;
    assert_eq!(
        (ack["accepted"].as_i64(), ack["late"].as_i64()),
        (Some(1), Some(1)),
        "{ack}"
    );
    let session = s.wait_processed(&session_id).await;
    assert_eq!(session["scans_accepted"], 5);
    assert_eq!(session["scans_duplicate"], 4);
    assert_eq!(session["scans_late"], 1);
    // Validation: pointers into the request; nothing of a bad batch is journaled.
    let mut nan_free_but_wrong = flat_scan("lrf-a", t0 + 5.0, 1080, 3.0);
    nan_free_but_wrong["stamp"] = json!(t0 + 5.0);
    let body = json!({"scans": [flat_scan("lrf-a", t0 + 4.0, 1081, 3.0), nan_free_but_wrong, flat_scan("ghost", t0, 1081, 1.0)]});
    let (status, problem) = s
        .post(
            &format!("/api/v1/sessions/{session_id}/scans"),
            Some(ADMIN),
            body,
        )
        .await;
    assert_eq!(status, 422);
    assert_eq!(
        pointers(&problem),
        vec!["/scans/1/ranges", "/scans/2/sensor_id"]
    );
    let (status, problem) = s
        .post(
            &format!("/api/v1/sessions/{session_id}/scans"),
            Some(ADMIN),
            json!({"scans": [{"sensor_id": "lrf-a", "stamp": "soon", "ranges": []}]}),
        )
        .await;
    assert_eq!(status, 422);
    assert_eq!(pointers(&problem), vec!["/scans/0/stamp"]);
    let mut huge = flat_scan("lrf-a", t0 + 6.0, 1081, 3.0);
    huge["ranges"][7] = json!(1e39);
    let (status, problem) = s
        .post(
            &format!("/api/v1/sessions/{session_id}/scans"),
            Some(ADMIN),
            json!({"scans": [huge]}),
        )
        .await;
    assert_eq!(status, 422);
    assert_eq!(pointers(&problem), vec!["/scans/0/ranges/7"]);
    let resp = s
        .client
        .post(s.url(&format!("/api/v1/sessions/{session_id}/scans")))
        .bearer_auth(ADMIN)
        .header("content-type", "application/json")
        .body(r#"{"scans":[{"sensor_id":"lrf-a","stamp":1,"ranges":[NaN]}]}"#)
        .send()
        .await
        .expect("sent");
    assert_eq!(resp.status(), 400);
    let nine: Vec<Value> = (0..9)
        .map(|i| flat_scan("lrf-b", t0 + i as f64, 3, 1.0))
        .collect();
    let (status, problem) = s
        .post(
            &format!("/api/v1/sessions/{session_id}/scans"),
            Some(ADMIN),
            json!({"scans": nine}),
        )
        .await;
    assert_eq!(status, 422);
    assert_eq!(pointers(&problem), vec!["/scans"]);
    let big: Vec<Value> = (0..8)
        .map(|i| flat_scan("lrf-a", t0 + 10.0 + i as f64, 1081, 3.123456))
        .collect();
    let (status, problem) = s
        .post(
            &format!("/api/v1/sessions/{session_id}/scans"),
            Some(ADMIN),
            json!({"scans": big}),
        )
        .await;
    assert_eq!(status, 413, "{problem}");
    assert_eq!(problem["status"], 413);
    // Nothing of the rejected batches was journaled.
    let (_, session) = s
        .get(&format!("/api/v1/sessions/{session_id}"), Some(ADMIN))
        .await;
    assert_eq!(session["scans_accepted"], 5);
}

on_both_backends!(
    #[tokio::test]
    tokens_are_scoped_to_a_room_and_revocable
);
async fn tokens_are_scoped_to_a_room_and_revocable(backend: Backend) {
    let db = TestDb::new(backend);
    let s = Server::start_on(&db, &[]);
    let room_a = s.room_with_sensors(&[("lrf-a", 0.25, 0.25, 0.0)]).await;
    let room_b = s.room_with_sensors(&[("lrf-a", 0.25, 0.25, 0.0)]).await;
    let (status, created) = s
        .post(
            "/api/v1/tokens",
            Some(ADMIN),
            json!({"scope": "read", "room_id": room_a, "name": "dashboard"}),
        )
        .await;
    assert_eq!(status, 201);
    let read_a = created["token"].as_str().expect("secret").to_string();
    let read_id = created["id"].as_str().expect("id").to_string();
    let ingest_a = s.token("ingest", &room_a).await;
    assert_eq!(
        s.post(
            "/api/v1/tokens",
            Some(ADMIN),
            json!({"scope": "root", "room_id": room_a, "name": "x"})
        )
        .await
        .0,
        422
    );
    assert_eq!(
        s.post(
            "/api/v1/tokens",
            Some(&read_a),
            json!({"scope": "read", "room_id": room_a, "name": "x"})
        )
        .await
        .0,
        403
    );
    // Listing never shows secrets.
    let (_, list) = s.get("/api/v1/tokens", Some(ADMIN)).await;
    assert!(!list.to_string().contains(&read_a));
    assert_eq!(list["tokens"].as_array().map(Vec::len), Some(2));
    let scan = json!({"scans": [flat_scan("lrf-a", 1765000000.0, 1081, 2.0)]});
    // A read token cannot ingest; an ingest token can, in its room only.
    assert_eq!(
        s.post(
            &format!("/api/v1/rooms/{room_a}/scans"),
            Some(&read_a),
            scan.clone()
        )
        .await
        .0,
        403
    );
    assert_eq!(
        s.post(
            &format!("/api/v1/rooms/{room_a}/scans"),
            Some(&ingest_a),
            scan.clone()
        )
        .await
        .0,
        202
    );
    assert_eq!(
        s.post(
            &format!("/api/v1/rooms/{room_b}/scans"),
            Some(&ingest_a),
            scan.clone()
        )
        .await
        .0,
        403
    );
    // Read scope: its room yes, the other room no, admin routes no.
    assert_eq!(
        s.get(&format!("/api/v1/rooms/{room_a}/sessions"), Some(&read_a))
            .await
            .0,
        200
    );
    assert_eq!(
        s.get(&format!("/api/v1/rooms/{room_b}"), Some(&read_a))
            .await
            .0,
        403
    );
    assert_eq!(
        s.get(&format!("/api/v1/rooms/{room_a}"), Some(&ingest_a))
            .await
            .0,
        403
    );
    assert_eq!(
        s.put(
            &format!("/api/v1/rooms/{room_a}/sensors/x"),
            Some(&read_a),
            utm30lx(0.0, 0.0, 0.0)
        )
        .await
        .0,
        403
    );
    let (_, rooms) = s.get("/api/v1/rooms", Some(&read_a)).await;
    assert_eq!(rooms["rooms"].as_array().map(Vec::len), Some(1));
    // Revoked: 401 from then on; revoking an unknown id: 404.
    assert_eq!(
        s.req(
            Method::DELETE,
            &format!("/api/v1/tokens/{read_id}"),
            Some(ADMIN),
            None
        )
        .await
        .0,
        204
    );
    assert_eq!(
        s.get(&format!("/api/v1/rooms/{room_a}"), Some(&read_a))
            .await
            .0,
        401
    );
    assert_eq!(
        s.req(
            Method::DELETE,
            "/api/v1/tokens/tok_missing",
            Some(ADMIN),
            None
        )
        .await
        .0,
        404
    );
}

on_both_backends!(
    #[tokio::test]
    everything_survives_a_crash_and_open_sessions_resume
);
async fn everything_survives_a_crash_and_open_sessions_resume(backend: Backend) {
    let db = TestDb::new(backend);
    let s = Server::start_on(&db, &[]);
    let room_id = s.room_with_sensors(&[("lrf-a", 0.25, 0.25, 0.8)]).await;
    let read = s.token("read", &room_id).await;
    let t0 = 1765000000.0;
    let batch: Vec<Value> = (0..40)
        .map(|i| flat_scan("lrf-a", t0 + 0.025 * i as f64, 1081, 3.0))
        .collect();
    let mut session_id = String::new();
    for chunk in batch.chunks(4) {
        let (status, ack) = s
            .post(
                &format!("/api/v1/rooms/{room_id}/scans"),
                Some(ADMIN),
                json!({"scans": chunk}),
            )
            .await;
        assert_eq!(status, 202);
        session_id = ack["session_id"].as_str().expect("session").to_string();
    }
    s.kill();
    let s = Server::start_on(&db, &[]);
    let (_, room) = s
        .get(&format!("/api/v1/rooms/{room_id}"), Some(&read))
        .await;
    assert_eq!(room["name"], "lab");
    let (_, sensors) = s
        .get(&format!("/api/v1/rooms/{room_id}/sensors"), Some(&read))
        .await;
    assert_eq!(sensors["sensors"][0]["sensor_id"], "lrf-a");
    let session = s.wait_processed(&session_id).await;
    assert_eq!(session["state"], "open");
    assert_eq!(session["scans_accepted"], 40);
    assert_eq!(session["scans_processed"], 40);
    // The resumed session still dedupes and takes new scans.
    let (_, ack) = s
        .post(
            &format!("/api/v1/rooms/{room_id}/scans"),
            Some(ADMIN),
            json!({"scans": [batch[0].clone(), flat_scan("lrf-a", t0 + 2.0, 1081, 3.0)]}),
        )
        .await;
    assert_eq!(ack["session_id"], session_id.as_str());
    assert_eq!(
        (ack["accepted"].as_i64(), ack["duplicates"].as_i64()),
        (Some(1), Some(1))
    );
    let (_, closed) = s
        .post(
            &format!("/api/v1/sessions/{session_id}/close"),
            Some(ADMIN),
            json!({}),
        )
        .await;
    assert_eq!(closed["scans_processed"], 41);
}
