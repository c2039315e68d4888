//! The authorization matrix: every route of the live OpenAPI document (and so both
//! WebSocket routes and the live-ticket route) × every kind of caller, against the
//! real binary. Only the combinations the table allows may succeed; a route in the
//! document without a row in the table fails the test, so a new route forces a decision.
//!
//! The design (api/auth.rs): no or an unusable credential is 401; a valid token
//! without the scope, or of another room, is 403 (resources of other rooms are not
//! hidden behind 404: their ids are random and the caller is authenticated).
//! Also here: `lidarspace token create|list|revoke` on the command line.

use crate::common;

use std::collections::BTreeSet;
use std::process::Command;

use common::{ADMIN, Server, temp_db, utm30lx};
use lidarspace_core::sim::{NoiseModel, Obstacle, Room, SensorCaster, paper_sensors, rod};
use nalgebra::Point2;
use rand::SeedableRng;
use rand_pcg::Pcg64;
use reqwest::Method;
use serde_json::{Value, json};
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

/// Who is asking.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Caller {
    Nobody,
    /// An `Authorization` header that is not `Bearer <token>`.
    Malformed,
    /// A bearer secret the server never issued.
    Unknown,
    Revoked,
    IngestA,
    ReadA,
    ReadB,
    Admin,
}

const CALLERS: [Caller; 8] = [
    Caller::Nobody,
    Caller::Malformed,
    Caller::Unknown,
    Caller::Revoked,
    Caller::IngestA,
    Caller::ReadA,
    Caller::ReadB,
    Caller::Admin,
];

/// What a caller must get.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Expect {
    /// 2xx (101 for a WebSocket, with its `hello`).
    Ok,
    /// 401.
    Unauth,
    /// 403.
    Forbid,
}
use Expect::{Forbid as F, Ok as A, Unauth as U};

/// One row per route of the document, columns in the order of [`CALLERS`]:
/// nobody, malformed, unknown, revoked, ingest A, read A, read B, admin.
/// Room-scoped routes are asked about room A (or a session of room A).
const TABLE: &[(&str, &str, [Expect; 8])] = &[
    ("GET", "/healthz", [A, A, A, A, A, A, A, A]),
    ("GET", "/readyz", [A, A, A, A, A, A, A, A]),
    ("GET", "/metrics", [A, A, A, A, A, A, A, A]),
    ("POST", "/api/v1/live-tickets", [U, U, U, U, F, A, F, A]),
    // A room token lists just its own room (checked below); an ingest token reads nothing.
    ("GET", "/api/v1/rooms", [U, U, U, U, F, A, A, A]),
    ("POST", "/api/v1/rooms", [U, U, U, U, F, F, F, A]),
    ("GET", "/api/v1/rooms/{room_id}", [U, U, U, U, F, A, F, A]),
    (
        "GET",
        "/api/v1/rooms/{room_id}/calibrations",
        [U, U, U, U, F, A, F, A],
    ),
    (
        "POST",
        "/api/v1/rooms/{room_id}/calibrations",
        [U, U, U, U, F, F, F, A],
    ),
    (
        "GET",
        "/api/v1/rooms/{room_id}/live",
        [U, U, U, U, F, A, F, A],
    ),
    (
        "GET",
        "/api/v1/rooms/{room_id}/foxglove",
        [U, U, U, U, F, A, F, A],
    ),
    (
        "POST",
        "/api/v1/rooms/{room_id}/scans",
        [U, U, U, U, A, F, F, A],
    ),
    (
        "GET",
        "/api/v1/rooms/{room_id}/sensors",
        [U, U, U, U, F, A, F, A],
    ),
    (
        "PUT",
        "/api/v1/rooms/{room_id}/sensors/{sensor_id}",
        [U, U, U, U, F, F, F, A],
    ),
    (
        "GET",
        "/api/v1/rooms/{room_id}/sessions",
        [U, U, U, U, F, A, F, A],
    ),
    (
        "POST",
        "/api/v1/rooms/{room_id}/sessions",
        [U, U, U, U, A, F, F, A],
    ),
    (
        "GET",
        "/api/v1/rooms/{room_id}/settings",
        [U, U, U, U, F, A, F, A],
    ),
    (
        "PUT",
        "/api/v1/rooms/{room_id}/settings",
        [U, U, U, U, F, F, F, A],
    ),
    (
        "GET",
        "/api/v1/rooms/{room_id}/tracks",
        [U, U, U, U, F, A, F, A],
    ),
    (
        "GET",
        "/api/v1/sessions/{session_id}",
        [U, U, U, U, F, A, F, A],
    ),
    (
        "DELETE",
        "/api/v1/sessions/{session_id}",
        [U, U, U, U, F, F, F, A],
    ),
    (
        "POST",
        "/api/v1/sessions/{session_id}/close",
        [U, U, U, U, A, F, F, A],
    ),
    (
        "GET",
        "/api/v1/sessions/{session_id}/live",
        [U, U, U, U, F, A, F, A],
    ),
    (
        "GET",
        "/api/v1/sessions/{session_id}/map",
        [U, U, U, U, F, A, F, A],
    ),
    (
        "GET",
        "/api/v1/sessions/{session_id}/people",
        [U, U, U, U, F, A, F, A],
    ),
    (
        "POST",
        "/api/v1/sessions/{session_id}/scans",
        [U, U, U, U, A, F, F, A],
    ),
    (
        "GET",
        "/api/v1/sessions/{session_id}/tracks",
        [U, U, U, U, F, A, F, A],
    ),
    (
        "GET",
        "/api/v1/sessions/{session_id}/scans",
        [U, U, U, U, F, A, F, A],
    ),
    (
        "GET",
        "/api/v1/sessions/{session_id}/recording.mcap",
        [U, U, U, U, F, A, F, A],
    ),
    (
        "GET",
        "/api/v1/sessions/{session_id}/foxglove",
        [U, U, U, U, F, A, F, A],
    ),
    (
        "GET",
        "/api/v1/sessions/{session_id}/summary",
        [U, U, U, U, F, A, F, A],
    ),
    (
        "GET",
        "/api/v1/rooms/{room_id}/zones",
        [U, U, U, U, F, A, F, A],
    ),
    (
        "POST",
        "/api/v1/rooms/{room_id}/zones",
        [U, U, U, U, F, F, F, A],
    ),
    (
        "GET",
        "/api/v1/rooms/{room_id}/zones/{zone_id}",
        [U, U, U, U, F, A, F, A],
    ),
    (
        "PUT",
        "/api/v1/rooms/{room_id}/zones/{zone_id}",
        [U, U, U, U, F, F, F, A],
    ),
    (
        "DELETE",
        "/api/v1/rooms/{room_id}/zones/{zone_id}",
        [U, U, U, U, F, F, F, A],
    ),
    (
        "GET",
        "/api/v1/rooms/{room_id}/zones/{zone_id}/versions",
        [U, U, U, U, F, A, F, A],
    ),
    (
        "GET",
        "/api/v1/rooms/{room_id}/zones/{zone_id}/stats",
        [U, U, U, U, F, A, F, A],
    ),
    (
        "GET",
        "/api/v1/rooms/{room_id}/zones/live",
        [U, U, U, U, F, A, F, A],
    ),
    (
        "GET",
        "/api/v1/sessions/{session_id}/events",
        [U, U, U, U, F, A, F, A],
    ),
    (
        "GET",
        "/api/v1/sessions/{session_id}/sensor-bumps",
        [U, U, U, U, F, A, F, A],
    ),
    (
        "GET",
        "/api/v1/rooms/{room_id}/webhooks",
        [U, U, U, U, F, F, F, A],
    ),
    (
        "POST",
        "/api/v1/rooms/{room_id}/webhooks",
        [U, U, U, U, F, F, F, A],
    ),
    (
        "DELETE",
        "/api/v1/rooms/{room_id}/webhooks/{webhook_id}",
        [U, U, U, U, F, F, F, A],
    ),
    (
        "GET",
        "/api/v1/rooms/{room_id}/webhooks/{webhook_id}/deliveries",
        [U, U, U, U, F, F, F, A],
    ),
    ("GET", "/api/v1/tokens", [U, U, U, U, F, F, F, A]),
    ("POST", "/api/v1/tokens", [U, U, U, U, F, F, F, A]),
    (
        "DELETE",
        "/api/v1/tokens/{token_id}",
        [U, U, U, U, F, F, F, A],
    ),
];

/// WebSocket routes (answered with 101, not with a body).
const WEBSOCKETS: [&str; 5] = [
    "/api/v1/rooms/{room_id}/live",
    "/api/v1/rooms/{room_id}/zones/live",
    "/api/v1/rooms/{room_id}/foxglove",
    "/api/v1/sessions/{session_id}/live",
    "/api/v1/sessions/{session_id}/foxglove",
];

struct World {
    room_a: String,
    room_b: String,
    /// A closed session of room A with results.
    session_a: String,
    ingest_a: String,
    read_a: String,
    read_b: String,
    revoked: String,
    /// A calibration request room A's sensors can solve.
    calibration: Value,
    stamp: f64,
}

impl World {
    fn header(&self, caller: Caller) -> Option<String> {
        match caller {
            Caller::Nobody => None,
            Caller::Malformed => Some(format!("Basic {ADMIN}")),
            Caller::Unknown => Some("Bearer lds_0123456789abcdef".into()),
            Caller::Revoked => Some(format!("Bearer {}", self.revoked)),
            Caller::IngestA => Some(format!("Bearer {}", self.ingest_a)),
            Caller::ReadA => Some(format!("Bearer {}", self.read_a)),
            Caller::ReadB => Some(format!("Bearer {}", self.read_b)),
            Caller::Admin => Some(format!("Bearer {ADMIN}")),
        }
    }

    /// A fresh scan batch of room A's sensor `lrf-a` (a new stamp each time).
    fn scans(&mut self) -> Value {
        self.stamp += 0.025;
        json!({"scans": [{"sensor_id": "lrf-a", "stamp": self.stamp, "ranges": vec![3.0; 1081]}]})
    }
}

/// Room A holds the paper room's three sensors; a calibration of them from simulated
/// rod scans (known positions) is what `POST .../calibrations` is given.
fn calibration_request() -> Value {
    let room = Room::paper_room();
    let sensors = paper_sensors();
    let casters: Vec<SensorCaster> = sensors
        .iter()
        .map(|s| SensorCaster::new(&room, &s.model, &s.room_from_sensor))
        .collect();
    let noise = NoiseModel::utm30lx();
    let mut rng = Pcg64::seed_from_u64(7);
    let mut sweep = |scene: &[Obstacle]| -> Vec<Value> {
        let mut out = Vec::new();
        for _ in 0..3 {
            for (sensor, caster) in sensors.iter().zip(&casters) {
                let ranges: Vec<Option<f32>> = caster
                    .cast_with(1.0e9, &|_| scene.to_vec(), &noise, &mut rng)
                    .into_iter()
                    .map(|r| r.is_finite().then_some(r))
                    .collect();
                out.push(json!({"sensor_id": sensor.id, "ranges": ranges}));
            }
        }
        out
    };
    let background = sweep(&[]);
    let spots = [
        Point2::new(1.4, 1.2),
        Point2::new(5.1, 1.1),
        Point2::new(3.4, 3.6),
    ];
    let placements: Vec<Value> = spots
        .iter()
        .map(|p| json!({"position": {"x": p.x, "y": p.y}, "scans": sweep(&[rod(*p)])}))
        .collect();
    json!({"background": background, "placements": placements, "apply": false})
}

async fn setup(s: &Server) -> World {
    let sensors: Vec<(String, f64, f64, f64)> = paper_sensors()
        .iter()
        .map(|p| {
            let t = p.room_from_sensor.translation.vector;
            (p.id.clone(), t.x, t.y, p.room_from_sensor.rotation.angle())
        })
        .collect();
    let sensors: Vec<(&str, f64, f64, f64)> = sensors
        .iter()
        .map(|(id, x, y, theta)| (id.as_str(), *x, *y, *theta))
        .collect();
    let room_a = s.room_with_sensors(&sensors).await;
    let room_b = s.room_with_sensors(&[("b", 0.0, 0.0, 0.0)]).await;
    let ingest_a = s.token("ingest", &room_a).await;
    let read_a = s.token("read", &room_a).await;
    let read_b = s.token("read", &room_b).await;
    // Its id from its own answer: the token list is in creation order only to the
    // millisecond, so "the last one listed" could be read_b.
    let (status, created) = s
        .post(
            "/api/v1/tokens",
            Some(ADMIN),
            json!({"scope": "read", "room_id": room_a, "name": "t"}),
        )
        .await;
    assert_eq!(status, 201, "{created}");
    let revoked = created["token"].as_str().expect("the secret").to_string();
    let revoked_id = created["id"].as_str().expect("the id").to_string();
    let (status, _) = s
        .req(
            Method::DELETE,
            &format!("/api/v1/tokens/{revoked_id}"),
            Some(ADMIN),
            None,
        )
        .await;
    assert_eq!(status, 204);

    let mut world = World {
        session_a: String::new(),
        room_a,
        room_b,
        ingest_a,
        read_a,
        read_b,
        revoked,
        calibration: calibration_request(),
        stamp: 1.765e9,
    };
    // A closed session of room A with a few scans, for the session read routes.
    world.session_a = s.open_session(&world.room_a).await;
    for _ in 0..5 {
        let body = world.scans();
        let (status, r) = s
            .post(
                &format!("/api/v1/sessions/{}/scans", world.session_a),
                Some(ADMIN),
                body,
            )
            .await;
        assert_eq!(status, 202, "{r}");
    }
    let (status, r) = s
        .post(
            &format!("/api/v1/sessions/{}/close", world.session_a),
            Some(ADMIN),
            json!({}),
        )
        .await;
    assert_eq!(status, 200, "{r}");
    world
}

/// The concrete path and body of one attempt; routes that consume what they act on
/// (close, revoke, scans into a session) get a fresh target each time.
async fn request_for(
    s: &Server,
    w: &mut World,
    method: &str,
    template: &str,
) -> (String, Option<Value>) {
    let room = w.room_a.clone();
    let session = w.session_a.clone();
    let zone_body = json!({"name": "door", "kind": "line", "points": [[1.0, 1.0], [2.0, 1.0]]});
    // Routes of one webhook act on a fresh one (a delete consumes it).
    let template = &if template.contains("{webhook_id}") {
        let (status, hook) = s
            .post(
                &format!("/api/v1/rooms/{room}/webhooks"),
                Some(ADMIN),
                json!({"url": "http://127.0.0.1:9/hook"}),
            )
            .await;
        assert_eq!(status, 201, "{hook}");
        template.replace("{webhook_id}", hook["id"].as_str().expect("id"))
    } else {
        template.to_string()
    };
    // Routes of one zone act on a fresh one (a delete consumes it).
    let template = &if template.contains("{zone_id}") {
        let (status, zone) = s
            .post(
                &format!("/api/v1/rooms/{room}/zones"),
                Some(ADMIN),
                zone_body.clone(),
            )
            .await;
        assert_eq!(status, 201, "{zone}");
        template.replace("{zone_id}", &zone["id"].to_string())
    } else {
        template.to_string()
    };
    match (method, template.as_str()) {
        ("POST", "/api/v1/rooms/{room_id}/webhooks") => (
            format!("/api/v1/rooms/{room}/webhooks"),
            Some(json!({"url": "http://127.0.0.1:9/hook"})),
        ),
        ("DELETE", path) if path.starts_with("/api/v1/rooms/{room_id}/webhooks/") => {
            (path.replace("{room_id}", &room), None)
        }
        ("POST", "/api/v1/rooms/{room_id}/zones") => {
            (format!("/api/v1/rooms/{room}/zones"), Some(zone_body))
        }
        ("PUT", path) if path.starts_with("/api/v1/rooms/{room_id}/zones/") => {
            (path.replace("{room_id}", &room), Some(zone_body))
        }
        ("DELETE", path) if path.starts_with("/api/v1/rooms/{room_id}/zones/") => {
            (path.replace("{room_id}", &room), None)
        }
        ("POST", "/api/v1/live-tickets") => (template.clone(), Some(json!({"room_id": room}))),
        ("POST", "/api/v1/rooms") => (
            template.into(),
            Some(json!({"name": "made by the matrix", "width_m": 4.0, "depth_m": 3.0})),
        ),
        ("POST", "/api/v1/rooms/{room_id}/calibrations") => (
            format!("/api/v1/rooms/{room}/calibrations"),
            Some(w.calibration.clone()),
        ),
        ("POST", "/api/v1/rooms/{room_id}/scans") => {
            (format!("/api/v1/rooms/{room}/scans"), Some(w.scans()))
        }
        ("PUT", "/api/v1/rooms/{room_id}/sensors/{sensor_id}") => (
            format!("/api/v1/rooms/{room}/sensors/extra"),
            Some(utm30lx(1.0, 1.0, 0.0)),
        ),
        ("POST", "/api/v1/rooms/{room_id}/sessions") => {
            (format!("/api/v1/rooms/{room}/sessions"), Some(json!({})))
        }
        ("PUT", "/api/v1/rooms/{room_id}/settings") => {
            let (status, settings) = s
                .get(&format!("/api/v1/rooms/{room}/settings"), Some(ADMIN))
                .await;
            assert_eq!(status, 200, "{settings}");
            (format!("/api/v1/rooms/{room}/settings"), Some(settings))
        }
        ("DELETE", "/api/v1/sessions/{session_id}") => {
            // A fresh closed session (a delete consumes it; an open one is a 409).
            let fresh = s.open_session(&room).await;
            let (status, closed) = s
                .post(
                    &format!("/api/v1/sessions/{fresh}/close"),
                    Some(ADMIN),
                    json!({}),
                )
                .await;
            assert_eq!(status, 200, "{closed}");
            (format!("/api/v1/sessions/{fresh}"), None)
        }
        ("POST", "/api/v1/sessions/{session_id}/close") => {
            let fresh = s.open_session(&room).await;
            (format!("/api/v1/sessions/{fresh}/close"), Some(json!({})))
        }
        ("POST", "/api/v1/sessions/{session_id}/scans") => {
            let fresh = s.open_session(&room).await;
            (format!("/api/v1/sessions/{fresh}/scans"), Some(w.scans()))
        }
        ("POST", "/api/v1/tokens") => (
            template.into(),
            Some(json!({"scope": "read", "room_id": room, "name": "made by the matrix"})),
        ),
        ("DELETE", "/api/v1/tokens/{token_id}") => {
            // A fresh token by its own id (the list's order is only to the millisecond).
            let (_, created) = s
                .post(
                    "/api/v1/tokens",
                    Some(ADMIN),
                    json!({"scope": "read", "room_id": room, "name": "t"}),
                )
                .await;
            let id = created["id"].as_str().expect("the id").to_string();
            (format!("/api/v1/tokens/{id}"), None)
        }
        _ => {
            assert!(
                method == "GET",
                "{method} {template}: no request is made up for it in request_for"
            );
            (
                template
                    .replace("{room_id}", &room)
                    .replace("{session_id}", &session),
                None,
            )
        }
    }
}

/// Sends one HTTP request as `caller`: the status and the body.
async fn http(
    s: &Server,
    w: &World,
    caller: Caller,
    method: &str,
    path: &str,
    body: Option<Value>,
) -> (u16, String) {
    let method = Method::from_bytes(method.as_bytes()).expect("a method");
    let mut rb = s.client.request(method, s.url(path));
    if let Some(h) = w.header(caller) {
        rb = rb.header("authorization", h);
    }
    if let Some(b) = body {
        rb = rb.json(&b);
    }
    let resp = rb
        .send()
        .await
        .unwrap_or_else(|e| panic!("{path} as {caller:?}: {e:?}"));
    let status = resp.status().as_u16();
    (status, resp.text().await.unwrap_or_default())
}

/// Opens a WebSocket as `caller`: 101 (after reading the `hello`) or the refusal's status.
async fn websocket(s: &Server, w: &World, caller: Caller, path: &str) -> (u16, String) {
    let mut request = format!("{}{}", s.base.replacen("http", "ws", 1), path)
        .into_client_request()
        .expect("request");
    if let Some(h) = w.header(caller) {
        request
            .headers_mut()
            .insert("authorization", h.parse().expect("header"));
    }
    match tokio_tungstenite::connect_async(request).await {
        Ok((mut ws, resp)) => {
            use futures_util::StreamExt;
            let first = tokio::time::timeout(std::time::Duration::from_secs(10), ws.next())
                .await
                .expect("hello in time")
                .expect("open")
                .expect("ok");
            let _ = ws.close(None).await;
            (resp.status().as_u16(), first.to_string())
        }
        Err(tokio_tungstenite::tungstenite::Error::Http(resp)) => (
            resp.status().as_u16(),
            String::from_utf8_lossy(resp.body().as_deref().unwrap_or_default()).into(),
        ),
        Err(e) => panic!("{path}: handshake failed without an HTTP answer: {e}"),
    }
}

#[tokio::test]
async fn every_route_admits_exactly_the_callers_the_table_allows() {
    let (_dir, db) = temp_db();
    let s = Server::start(&db, &[]);
    let mut w = setup(&s).await;

    // The table covers the live document exactly.
    let (status, doc) = s.get("/api/v1/openapi.json", None).await;
    assert_eq!(status, 200);
    let mut documented = BTreeSet::new();
    for (path, item) in doc["paths"].as_object().expect("paths") {
        for (method, op) in item.as_object().expect("path item") {
            let method = method.to_uppercase();
            let row = TABLE
                .iter()
                .find(|(m, p, _)| *m == method && p == path)
                .unwrap_or_else(|| panic!("{method} {path} is in the OpenAPI document but not in TABLE: decide who may call it"));
            // The document's `security` agrees with the table: public routes have none.
            let public = row.2.iter().all(|e| *e == A);
            let secured = op
                .get("security")
                .is_some_and(|s| s.as_array().is_some_and(|a| !a.is_empty()));
            assert_eq!(
                secured, !public,
                "{method} {path}: the document's security disagrees with TABLE"
            );
            documented.insert((method, path.clone()));
        }
    }
    for (m, p, _) in TABLE {
        assert!(
            documented.contains(&(m.to_string(), p.to_string())),
            "{m} {p} is in TABLE but not in the OpenAPI document"
        );
    }
    for ws in WEBSOCKETS {
        assert!(
            documented.contains(&("GET".into(), ws.into())),
            "{ws} is documented"
        );
    }

    let mut checked = 0;
    let mut failures = Vec::new();
    for (method, template, row) in TABLE {
        // Refused callers first, so the allowed ones find the state the route expects.
        let mut order: Vec<usize> = (0..CALLERS.len()).collect();
        order.sort_by_key(|&i| row[i] == A);
        for i in order {
            let caller = CALLERS[i];
            let (path, mut body) = request_for(&s, &mut w, method, template).await;
            // A refusal may come before a large body is read (the connection then closes
            // under the client): refused callers send a small stand-in.
            if row[i] != A && body.as_ref().is_some_and(|b| b.to_string().len() > 65_536) {
                body = Some(json!({}));
            }
            let (status, text) = if WEBSOCKETS.contains(template) {
                websocket(&s, &w, caller, &path).await
            } else {
                http(&s, &w, caller, method, &path, body).await
            };
            let good = match row[i] {
                A if WEBSOCKETS.contains(template) => {
                    status == 101 && (text.contains("\"hello\"") || text.contains("\"serverInfo\""))
                }
                A => (200..300).contains(&status),
                U => status == 401 && text.contains("\"status\":401"),
                F => status == 403 && text.contains("\"status\":403"),
            };
            if !good {
                failures.push(format!(
                    "{method} {template} as {caller:?}: expected {:?}, got {status}: {}",
                    row[i],
                    text.chars().take(200).collect::<String>()
                ));
            }
            checked += 1;
        }
    }
    assert!(
        failures.is_empty(),
        "{} of {checked} combinations wrong:\n{}",
        failures.len(),
        failures.join("\n")
    );
    println!(
        "authorization matrix: {} routes × {} callers = {checked} combinations",
        TABLE.len(),
        CALLERS.len()
    );

    // A room token's room list is its own room only; admin sees every room.
    let (_, rooms) = s.get("/api/v1/rooms", Some(&w.read_b)).await;
    let ids: Vec<&str> = rooms["rooms"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(|r| r["id"].as_str())
        .collect();
    assert_eq!(ids, vec![w.room_b.as_str()], "{rooms}");
    let (_, rooms) = s.get("/api/v1/rooms", Some(ADMIN)).await;
    let ids: Vec<&str> = rooms["rooms"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(|r| r["id"].as_str())
        .collect();
    assert!(
        ids.contains(&w.room_a.as_str()) && ids.contains(&w.room_b.as_str()),
        "{rooms}"
    );
}

/// Runs `lidarspace token ...` against the database of a running server.
fn cli(db: &std::path::Path, args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_lidarspace"))
        .arg("token")
        .args(args)
        .arg("--database")
        .arg(format!("sqlite://{}", db.display()))
        .env("RUST_LOG", "warn")
        .output()
        .expect("the binary runs");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

#[tokio::test]
async fn token_cli_creates_lists_and_revokes_for_a_running_server() {
    let (_dir, db) = temp_db();
    let s = Server::start(&db, &[]);
    let room = s.room_with_sensors(&[("a", 0.0, 0.0, 0.0)]).await;
    let other = s.room_with_sensors(&[("b", 0.0, 0.0, 0.0)]).await;

    let (ok, out, err) = cli(
        &db,
        &[
            "create",
            "--scope",
            "read",
            "--room",
            &room,
            "--name",
            "wall display",
        ],
    );
    assert!(ok, "{err}");
    let created: Value = serde_json::from_str(&out).expect("create prints JSON");
    let secret = created["token"].as_str().expect("the secret").to_string();
    let id = created["id"].as_str().expect("the id").to_string();
    assert_eq!(created["scope"], "read");
    assert_eq!(created["room_id"], room.as_str());
    assert_eq!(created["name"], "wall display");

    // The running server honours it at once, for its room and scope only.
    assert_eq!(
        s.get(&format!("/api/v1/rooms/{room}"), Some(&secret))
            .await
            .0,
        200
    );
    assert_eq!(
        s.get(&format!("/api/v1/rooms/{other}"), Some(&secret))
            .await
            .0,
        403
    );
    assert_eq!(
        s.post(
            &format!("/api/v1/rooms/{room}/sessions"),
            Some(&secret),
            json!({})
        )
        .await
        .0,
        403
    );
    let (ok, out, err) = cli(&db, &["create", "--scope", "ingest", "--room", &room]);
    assert!(ok, "{err}");
    let ingest: Value = serde_json::from_str(&out).expect("JSON");
    let ingest_secret = ingest["token"].as_str().expect("secret");
    assert_eq!(
        s.post(
            &format!("/api/v1/rooms/{room}/sessions"),
            Some(ingest_secret),
            json!({})
        )
        .await
        .0,
        201
    );

    // Listed with id, scope, room, name and state, never with a secret; the API agrees.
    let (ok, out, err) = cli(&db, &["list"]);
    assert!(ok, "{err}");
    assert!(
        !out.contains(&secret) && !out.contains(ingest_secret),
        "a secret was listed: {out}"
    );
    let line = out
        .lines()
        .find(|l| l.starts_with(&id))
        .unwrap_or_else(|| panic!("{id} not listed: {out}"));
    assert_eq!(
        line.split('\t').collect::<Vec<_>>(),
        vec![id.as_str(), "read", room.as_str(), "wall display", "active"]
    );
    let (_, api) = s.get("/api/v1/tokens", Some(ADMIN)).await;
    assert_eq!(api["tokens"].as_array().map(Vec::len), Some(2), "{api}");

    // Revoked: refused by the running server, listed as revoked, and not revocable twice.
    let (ok, out, err) = cli(&db, &["revoke", &id]);
    assert!(ok, "{err}");
    assert!(out.contains(&id), "{out}");
    let (status, problem) = s.get(&format!("/api/v1/rooms/{room}"), Some(&secret)).await;
    assert_eq!(status, 401, "{problem}");
    let (_, out, _) = cli(&db, &["list"]);
    let line = out
        .lines()
        .find(|l| l.starts_with(&id))
        .expect("still listed");
    assert!(!line.ends_with("active"), "{line}");
    let (_, api) = s.get("/api/v1/tokens", Some(ADMIN)).await;
    assert!(
        api["tokens"]
            .as_array()
            .into_iter()
            .flatten()
            .any(|t| t["id"] == id.as_str() && t["revoked_at"].is_string()),
        "{api}"
    );
    // Revoking again is harmless and keeps the first revocation time.
    let revoked_at = |api: &Value| {
        api["tokens"]
            .as_array()
            .into_iter()
            .flatten()
            .find(|t| t["id"] == id.as_str())
            .map(|t| t["revoked_at"].clone())
    };
    let first = revoked_at(&api);
    let (ok, _, err) = cli(&db, &["revoke", &id]);
    assert!(ok, "{err}");
    assert_eq!(
        revoked_at(&s.get("/api/v1/tokens", Some(ADMIN)).await.1),
        first
    );

    // Bad input is refused with a message and no token is made.
    let (ok, _, err) = cli(&db, &["create", "--scope", "read", "--room", "room_nope"]);
    assert!(!ok && err.contains("room_nope"), "{err}");
    let (ok, _, err) = cli(&db, &["create", "--scope", "admin", "--room", &room]);
    assert!(!ok && err.contains("admin"), "{err}");
    let (ok, _, err) = cli(&db, &["revoke", "tok_nope"]);
    assert!(!ok && err.contains("tok_nope"), "{err}");
    let (_, api) = s.get("/api/v1/tokens", Some(ADMIN)).await;
    assert_eq!(api["tokens"].as_array().map(Vec::len), Some(2), "{api}");
}
