//! Zones and counting lines against the real binary (issue 19): the definitions API
//! (validation with pointers, versions and history, caps), events made from the
//! frames (stored, paged, exported, live, in stats) and their determinism on replay.

use crate::common;
use crate::on_both_backends;

use std::collections::BTreeMap;
use std::time::Duration;

use common::{ADMIN, Backend, Server, TestDb, pointers, temp_db};
use futures_util::StreamExt;
use lidarspace::gateway;
use lidarspace_core::eval::{run_scenario, truth_frames};
use lidarspace_core::pipeline::Settings;
use lidarspace_core::sim::scenarios;
use lidarspace_core::zones::{ZoneDefinition, ZoneEvaluator, ZoneSettings};
use reqwest::Method;
use serde_json::{Value, json};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

fn queue_area() -> Value {
    json!({"name": "queue", "kind": "polygon", "points": [[1.0, 1.0], [3.0, 1.0], [3.0, 2.5], [1.0, 2.5]],
           "capacity": 3, "loitering_s": 300.0})
}

on_both_backends!(
    #[tokio::test]
    zones_are_validated_versioned_and_kept_in_history
);
async fn zones_are_validated_versioned_and_kept_in_history(backend: Backend) {
    let db = TestDb::new(backend);
    let s = Server::start_on(&db, &[]);
    let room = s.room_with_sensors(&[("a", 0.0, 0.0, 0.0)]).await;
    let zones = format!("/api/v1/rooms/{room}/zones");
    let read = s.token("read", &room).await;

    // Invalid definitions: 422 with pointers from the core's validation.
    let bowtie = json!({"name": "bowtie", "kind": "polygon", "points": [[0.0, 0.0], [2.0, 2.0], [2.0, 0.0], [0.0, 2.0]]});
    let (status, problem) = s.post(&zones, Some(ADMIN), bowtie).await;
    assert_eq!(status, 422, "{problem}");
    assert_eq!(pointers(&problem), ["/points"], "{problem}");
    assert!(
        problem["errors"][0]["detail"]
            .as_str()
            .unwrap_or("")
            .contains("intersects itself")
    );
    let dot =
        json!({"name": "door", "kind": "line", "points": [[1.0, 1.0], [1.0, 1.0]], "capacity": 2});
    let (status, problem) = s.post(&zones, Some(ADMIN), dot).await;
    assert_eq!(status, 422, "{problem}");
    assert_eq!(pointers(&problem), ["/points/1", "/capacity"], "{problem}");
    let (status, problem) = s
        .post(
            &zones,
            Some(ADMIN),
            json!({"name": "x", "kind": "line", "points": [[1.0, "a"], [2.0, 1.0]]}),
        )
        .await;
    assert_eq!(status, 422, "{problem}");
    assert_eq!(pointers(&problem), ["/points/0/1"], "{problem}");
    let (status, problem) = s
        .post(
            &zones,
            Some(ADMIN),
            json!({"name": "x", "kind": "circle", "points": []}),
        )
        .await;
    assert_eq!(status, 422, "{problem}");
    assert_eq!(pointers(&problem), ["/kind"], "{problem}");

    // Create: version 1; a read token lists it but cannot change it.
    let (status, created) = s.post(&zones, Some(ADMIN), queue_area()).await;
    assert_eq!(status, 201, "{created}");
    assert_eq!(created["version"], 1);
    assert_eq!(created["room_id"], room.as_str());
    assert_eq!(created["capacity"], 3);
    assert!(created.get("valid_to").is_none(), "{created}");
    let id = created["id"].as_u64().expect("a numeric id");
    let zone = format!("{zones}/{id}");
    let (status, _) = s.post(&zones, Some(&read), queue_area()).await;
    assert_eq!(status, 403);
    let (status, list) = s.get(&zones, Some(&read)).await;
    assert_eq!(status, 200, "{list}");
    assert_eq!(list["zones"].as_array().map(Vec::len), Some(1));
    assert_eq!(list["zones"][0]["points"], queue_area()["points"]);

    // A change is a new version; the old one is closed and still listed at its time.
    let v1_time = created["valid_from"]
        .as_str()
        .expect("valid_from")
        .to_string();
    tokio::time::sleep(std::time::Duration::from_millis(5)).await;
    let mut moved = queue_area();
    moved["points"] = json!([[4.0, 1.0], [6.0, 1.0], [6.0, 2.5], [4.0, 2.5]]);
    let (status, v2) = s.put(&zone, Some(ADMIN), moved.clone()).await;
    assert_eq!(status, 200, "{v2}");
    assert_eq!(v2["version"], 2);
    assert_eq!(v2["id"], id);
    let (status, problem) = s
        .put(
            &zone,
            Some(ADMIN),
            json!({"name": "", "kind": "polygon", "points": [[0.0, 0.0], [1.0, 0.0]]}),
        )
        .await;
    assert_eq!(status, 422, "{problem}");
    assert_eq!(pointers(&problem), ["/name", "/points"], "{problem}");
    let (_, current) = s.get(&zone, Some(&read)).await;
    assert_eq!(current["points"], moved["points"]);
    let (status, then) = s.get(&format!("{zones}?at={v1_time}"), Some(&read)).await;
    assert_eq!(status, 200, "{then}");
    assert_eq!(then["zones"][0]["version"], 1, "{then}");
    assert_eq!(then["zones"][0]["points"], queue_area()["points"]);
    let (status, problem) = s.get(&format!("{zones}?at=yesterday"), Some(&read)).await;
    assert_eq!(status, 422, "{problem}");
    assert_eq!(pointers(&problem), ["/at"]);
    let (_, versions) = s.get(&format!("{zone}/versions"), Some(&read)).await;
    let versions = versions["zones"].as_array().expect("versions").clone();
    assert_eq!(versions.len(), 2);
    assert_eq!(versions[0]["valid_to"], versions[1]["valid_from"]);

    // Delete: gone now, kept in the history and at past times.
    tokio::time::sleep(std::time::Duration::from_millis(5)).await;
    let (status, _) = s.req(Method::DELETE, &zone, Some(ADMIN), None).await;
    assert_eq!(status, 204);
    let (status, _) = s.get(&zone, Some(ADMIN)).await;
    assert_eq!(status, 404);
    let (status, _) = s.req(Method::DELETE, &zone, Some(ADMIN), None).await;
    assert_eq!(status, 404);
    let (status, _) = s.put(&zone, Some(ADMIN), moved).await;
    assert_eq!(status, 404);
    let (_, list) = s.get(&zones, Some(ADMIN)).await;
    assert_eq!(list["zones"], json!([]));
    let (_, then) = s.get(&format!("{zones}?at={v1_time}"), Some(ADMIN)).await;
    assert_eq!(then["zones"][0]["id"], id);
    let (_, versions) = s.get(&format!("{zone}/versions"), Some(ADMIN)).await;
    assert_eq!(versions["zones"].as_array().map(Vec::len), Some(2));
    assert!(versions["zones"][1]["valid_to"].is_string(), "{versions}");
    for bad in ["0", "x", "-3", "99999"] {
        let (status, problem) = s.get(&format!("{zones}/{bad}"), Some(ADMIN)).await;
        assert_eq!(status, 404, "{bad}: {problem}");
    }
    // A zone of one room is not reachable through another.
    let other = s.room_with_sensors(&[]).await;
    let (status, _) = s
        .get(
            &format!("/api/v1/rooms/{other}/zones/{id}/versions"),
            Some(ADMIN),
        )
        .await;
    assert_eq!(status, 404);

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
        metrics.contains("lidarspace_zone_changes_total 3"),
        "{metrics}"
    );
}

#[tokio::test]
async fn zones_per_room_and_versions_per_zone_are_capped() {
    let (_dir, db) = temp_db();
    let s = Server::start(&db, &[]);
    let room = s.room_with_sensors(&[]).await;
    let zones = format!("/api/v1/rooms/{room}/zones");
    let mut first = None;
    for i in 0..256 {
        let (status, zone) = s
            .post(
                &zones,
                Some(ADMIN),
                json!({"name": format!("line {i}"), "kind": "line",
                "points": [[0.0, i as f64 * 0.1], [1.0, i as f64 * 0.1]]}),
            )
            .await;
        assert_eq!(status, 201, "{zone}");
        first.get_or_insert(zone["id"].as_u64().expect("id"));
    }
    let (status, problem) = s.post(&zones, Some(ADMIN), queue_area()).await;
    assert_eq!(status, 409, "{problem}");
    assert!(problem["detail"].as_str().unwrap_or("").contains("256"));

    // Versions: the newest 100 are kept.
    let zone = format!("{zones}/{}", first.expect("a zone"));
    for i in 0..120 {
        let (status, body) = s
            .put(&zone, Some(ADMIN), json!({"name": format!("v{i}"), "kind": "line", "points": [[0.0, 0.0], [2.0, 0.0]]}))
            .await;
        assert_eq!(status, 200, "{body}");
    }
    let (_, versions) = s.get(&format!("{zone}/versions"), Some(ADMIN)).await;
    let versions = versions["zones"].as_array().expect("versions");
    assert_eq!(versions.len(), 100);
    assert_eq!(versions[0]["version"], 22);
    assert_eq!(versions[99]["version"], 121);
    assert_eq!(versions[99]["name"], "v119");

    // Deleting one makes room for another.
    let (status, _) = s.req(Method::DELETE, &zone, Some(ADMIN), None).await;
    assert_eq!(status, 204);
    let (status, body) = s.post(&zones, Some(ADMIN), queue_area()).await;
    assert_eq!(status, 201, "{body}");
}

/// The paper room's zones and lines (`sim::paper_room_zones`) created in `room`:
/// the core definitions with the ids the server gave them.
async fn create_paper_zones(s: &Server, room: &str) -> Vec<ZoneDefinition> {
    let mut created = Vec::new();
    for mut zone in lidarspace_core::sim::paper_room_zones() {
        let mut body = serde_json::to_value(&zone).expect("json");
        body.as_object_mut().expect("object").remove("id");
        let (status, answer) = s
            .post(&format!("/api/v1/rooms/{room}/zones"), Some(ADMIN), body)
            .await;
        assert_eq!(status, 201, "{answer}");
        zone.id = answer["id"].as_u64().expect("id");
        created.push(zone);
    }
    created
}

/// Every stored event of a session, following cursors with pages of `limit`.
async fn stored_events(s: &Server, session_id: &str, filter: &str, limit: usize) -> Vec<Value> {
    let mut events = Vec::new();
    let mut cursor: Option<String> = None;
    loop {
        let mut path = format!("/api/v1/sessions/{session_id}/events?limit={limit}{filter}");
        if let Some(c) = &cursor {
            path.push_str(&format!("&cursor={c}"));
        }
        let (status, page) = s.get(&path, Some(ADMIN)).await;
        assert_eq!(status, 200, "{page}");
        events.extend(page["events"].as_array().expect("events").iter().cloned());
        match page["next_cursor"].as_str() {
            Some(c) => cursor = Some(c.to_string()),
            None => return events,
        }
    }
}

async fn export(s: &Server, session_id: &str, accept: &str) -> String {
    let resp = s
        .client
        .get(s.url(&format!("/api/v1/sessions/{session_id}/events")))
        .bearer_auth(ADMIN)
        .header("accept", accept)
        .send()
        .await
        .expect("export");
    assert_eq!(resp.status(), 200);
    resp.text().await.expect("body")
}

fn ids(events: &[Value]) -> Vec<String> {
    events
        .iter()
        .map(|e| e["id"].as_str().expect("id").to_string())
        .collect()
}

/// Posts every batch of a scenario into a session, in gateway order.
async fn post_all(s: &Server, session_id: &str, batches: &[gateway::Batch]) {
    for b in batches {
        let (status, ack) = s
            .post(
                &format!("/api/v1/sessions/{session_id}/scans"),
                Some(ADMIN),
                b.body.clone(),
            )
            .await;
        assert_eq!(status, 202, "{ack}");
    }
}

async fn close(s: &Server, session_id: &str) {
    let (status, closed) = s
        .post(
            &format!("/api/v1/sessions/{session_id}/close"),
            Some(ADMIN),
            json!({}),
        )
        .await;
    assert_eq!(status, 200, "{closed}");
}

/// Crossings (in, out) per line id, from events.
fn crossings(events: &[Value]) -> BTreeMap<u64, (u64, u64)> {
    let mut out = BTreeMap::new();
    for e in events.iter().filter(|e| e["type"] == "crossing") {
        let entry = out
            .entry(e["zone_id"].as_u64().expect("zone"))
            .or_insert((0, 0));
        match e["direction"].as_str() {
            Some("in") => entry.0 += 1,
            Some("out") => entry.1 += 1,
            other => panic!("direction {other:?}"),
        }
    }
    out
}

on_both_backends!(
    #[tokio::test]
    frames_give_stored_and_live_events_that_replay_identically
);
async fn frames_give_stored_and_live_events_that_replay_identically(backend: Backend) {
    let db = TestDb::new(backend);
    let dir = tempfile::tempdir().expect("temp dir");
    let s = Server::start_on(&db, &[]);
    let mut scenario = scenarios::enter_and_leave();
    scenario.duration_s = 12.0;
    let seed = 5;
    let room = s.scenario_room(&scenario).await;
    let zones = create_paper_zones(&s, &room).await;
    let session = s.open_session(&room).await;

    // The integrators' stream, listening from the start.
    let mut request = format!(
        "{}/api/v1/rooms/{room}/zones/live",
        s.base.replacen("http", "ws", 1)
    )
    .into_client_request()
    .expect("request");
    request.headers_mut().insert(
        "authorization",
        format!("Bearer {ADMIN}").parse().expect("header"),
    );
    let (ws, _) = tokio_tungstenite::connect_async(request)
        .await
        .expect("connects");
    let listener = tokio::spawn(async move {
        let mut ws = ws;
        let mut messages = Vec::new();
        while let Ok(Some(Ok(message))) =
            tokio::time::timeout(Duration::from_secs(30), ws.next()).await
        {
            if let Message::Text(text) = message {
                let value: Value = serde_json::from_str(&text).expect("json");
                let done = value["type"] == "session" && value["state"] == "closed";
                messages.push(value);
                if done {
                    break;
                }
            }
        }
        messages
    });

    let batches = gateway::batches(scenario.clone(), seed, 4, 0.0);
    post_all(&s, &session, &batches).await;
    close(&s, &session).await;

    let events = stored_events(&s, &session, "", 7).await;
    assert!(events.len() > 10, "only {} events", events.len());
    let stamps: Vec<f64> = events
        .iter()
        .map(|e| e["stamp"].as_f64().expect("stamp"))
        .collect();
    assert!(
        stamps.windows(2).all(|w| w[0] <= w[1]),
        "events in stamp order"
    );

    // Scripted crossings are counted exactly: the same evaluator on the ground truth.
    let (frames, truth) = run_scenario(&scenario, seed, &Settings::default());
    let mut on_truth = ZoneEvaluator::new(ZoneSettings::default(), zones.clone());
    let mut true_crossings = BTreeMap::new();
    for frame in truth_frames(&frames, &truth) {
        for count in on_truth.evaluate(&frame).counts {
            if count.crossings_in + count.crossings_out > 0 {
                true_crossings.insert(count.zone_id, (count.crossings_in, count.crossings_out));
            }
        }
    }
    // The scripted walk: one person straight through `door` and `east`, back and forth.
    // (`hall` runs 10 cm from the edge of another walker's rectangle, inside the
    // tracker's error, so its counts are not scripted: see the zones bench.)
    let scripted: Vec<u64> = zones
        .iter()
        .filter(|z| z.name == "door" || z.name == "east")
        .map(|z| z.id)
        .collect();
    let counted = crossings(&events);
    for line in &scripted {
        let truth = true_crossings.get(line).copied().unwrap_or_default();
        assert!(truth.0 + truth.1 >= 2, "line {line}: {true_crossings:?}");
        assert_eq!(
            counted.get(line).copied().unwrap_or_default(),
            truth,
            "line {line}"
        );
    }
    // And every event is the core evaluator's on the same frames.
    let mut on_tracks = ZoneEvaluator::new(ZoneSettings::default(), zones.clone());
    let expected: Vec<Value> = frames
        .iter()
        .flat_map(|f| on_tracks.evaluate(f).events)
        .map(|e| serde_json::to_value(e).expect("json"))
        .collect();
    assert_eq!(ids(&events), ids(&expected));
    assert_eq!(events, expected);

    // Filters.
    let door = zones.iter().find(|z| z.name == "door").expect("door").id;
    let only_door = stored_events(&s, &session, &format!("&zone={door}&type=crossing"), 1000).await;
    assert!(!only_door.is_empty());
    assert!(
        only_door
            .iter()
            .all(|e| e["zone_id"] == door && e["type"] == "crossing")
    );
    let (from, to) = (stamps[stamps.len() / 3], stamps[2 * stamps.len() / 3]);
    let window = stored_events(
        &s,
        &session,
        &format!("&from={from}&to={to}&type=enter,exit"),
        1000,
    )
    .await;
    assert_eq!(
        window.len(),
        events
            .iter()
            .filter(|e| (e["type"] == "enter" || e["type"] == "exit")
                && (from..=to).contains(&e["stamp"].as_f64().unwrap_or(0.0)))
            .count()
    );
    for (query, pointer) in [
        ("type=walk", "/type"),
        ("limit=0", "/limit"),
        ("cursor=zz", "/cursor"),
        ("zone=x", "/zone"),
    ] {
        let (status, problem) = s
            .get(
                &format!("/api/v1/sessions/{session}/events?{query}"),
                Some(ADMIN),
            )
            .await;
        assert_eq!(status, 422, "{query}: {problem}");
        assert_eq!(pointers(&problem), [pointer], "{query}: {problem}");
    }

    // Exports: every event, as NDJSON lines and CSV rows.
    let ndjson = export(&s, &session, "application/x-ndjson").await;
    let lines: Vec<Value> = ndjson
        .lines()
        .map(|l| serde_json::from_str(l).expect("a line"))
        .collect();
    assert_eq!(lines, events);
    let csv = export(&s, &session, "text/csv").await;
    let mut rows = csv.lines();
    assert_eq!(
        rows.next(),
        Some("id,stamp,zone_id,track_id,type,cause,direction,dwell_s,occupancy,capacity")
    );
    let rows: Vec<&str> = rows.collect();
    assert_eq!(rows.len(), events.len());
    assert!(rows[0].starts_with(&format!("{},", events[0]["id"].as_str().expect("id"))));

    // Live: the same events, and counts, and nothing else but hello and session.
    let messages = listener.await.expect("listener");
    let live_events: Vec<Value> = messages
        .iter()
        .filter(|m| m["type"] == "event")
        .map(|m| m["event"].clone())
        .collect();
    assert_eq!(ids(&live_events), ids(&events));
    assert!(messages.iter().any(|m| m["type"] == "counts"));
    assert!(messages.iter().all(|m| {
        ["hello", "session", "event", "counts"].contains(&m["type"].as_str().unwrap_or(""))
    }));
    let last_counts = messages
        .iter()
        .rev()
        .find(|m| m["type"] == "counts")
        .expect("counts");
    let door_count = last_counts["zones"]
        .as_array()
        .expect("zones")
        .iter()
        .find(|z| z["zone_id"] == door)
        .expect("door counted");
    assert_eq!(
        (
            door_count["crossings_in"].as_u64(),
            door_count["crossings_out"].as_u64()
        ),
        true_crossings
            .get(&door)
            .map(|(i, o)| (Some(*i), Some(*o)))
            .unwrap_or((Some(0), Some(0)))
    );

    // Stats per minute agree with the events.
    let west = zones.iter().find(|z| z.name == "west").expect("west").id;
    let (status, stats) = s
        .get(
            &format!("/api/v1/rooms/{room}/zones/{west}/stats?bucket=1m"),
            Some(ADMIN),
        )
        .await;
    assert_eq!(status, 200, "{stats}");
    let buckets = stats["buckets"].as_array().expect("buckets");
    let sum = |k: &str| {
        buckets
            .iter()
            .map(|b| b[k].as_u64().unwrap_or(0))
            .sum::<u64>()
    };
    let count = |t: &str| {
        events
            .iter()
            .filter(|e| e["zone_id"] == west && e["type"] == t)
            .count() as u64
    };
    assert_eq!(sum("entries"), count("enter"));
    assert_eq!(sum("exits"), count("exit"));
    assert!(sum("frames") > 0);
    assert!(
        buckets
            .iter()
            .any(|b| b["occupancy_max"].as_u64() >= Some(1)),
        "{stats}"
    );
    let (status, problem) = s
        .get(
            &format!("/api/v1/rooms/{room}/zones/{west}/stats?bucket=90s"),
            Some(ADMIN),
        )
        .await;
    assert_eq!(status, 422, "{problem}");
    assert_eq!(pointers(&problem), ["/bucket"]);

    // Replayed into a new session of the room: the very same events, ids and all.
    let resp = s
        .client
        .get(s.url(&format!("/api/v1/sessions/{session}/scans")))
        .bearer_auth(ADMIN)
        .send()
        .await
        .expect("recording");
    let file = dir.path().join("session.ndjson");
    std::fs::write(&file, resp.text().await.expect("body")).expect("written");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_lidarspace"))
        .arg("replay")
        .arg(&file)
        .args([
            "--server", &s.base, "--token", ADMIN, "--quiet", "--room", &room, "--speed", "max",
        ])
        .output()
        .expect("the replay runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let (_, sessions) = s
        .get(&format!("/api/v1/rooms/{room}/sessions"), Some(ADMIN))
        .await;
    let replayed = sessions["sessions"]
        .as_array()
        .expect("sessions")
        .iter()
        .map(|x| x["id"].as_str().expect("id").to_string())
        .find(|id| *id != session)
        .expect("the replayed session");
    close(&s, &replayed).await;
    assert_eq!(stored_events(&s, &replayed, "", 1000).await, events);
}

#[tokio::test]
async fn a_zone_change_applies_from_the_next_frame() {
    let (_dir, db) = temp_db();
    let s = Server::start(&db, &[]);
    let mut scenario = scenarios::enter_and_leave();
    scenario.duration_s = 8.0;
    let room = s.scenario_room(&scenario).await;
    let session = s.open_session(&room).await;
    let batches = gateway::batches(scenario, 3, 4, 0.0);
    let (first, rest) = batches.split_at(batches.len() / 2);
    post_all(&s, &session, first).await;
    s.wait_processed(&session).await;
    let (_, people) = s
        .get(&format!("/api/v1/sessions/{session}/people"), Some(ADMIN))
        .await;
    let processed_up_to = people["stamp"].as_f64().expect("a frame");
    create_paper_zones(&s, &room).await;
    post_all(&s, &session, rest).await;
    close(&s, &session).await;
    let events = stored_events(&s, &session, "", 1000).await;
    assert!(!events.is_empty());
    assert!(
        events
            .iter()
            .all(|e| e["stamp"].as_f64() > Some(processed_up_to)),
        "no event before the zones existed (frames up to {processed_up_to} were processed)"
    );
    // People inside a zone when it appears enter it as `defined`, not `crossed`.
    let first_stamp = events[0]["stamp"].as_f64().expect("stamp");
    assert!(
        events
            .iter()
            .filter(|e| e["type"] == "enter" && e["stamp"].as_f64() == Some(first_stamp))
            .all(|e| e["cause"] == "defined" || e["cause"] == "born")
    );
}

on_both_backends!(
    #[tokio::test]
    an_open_session_keeps_at_most_its_cap_of_events
);
async fn an_open_session_keeps_at_most_its_cap_of_events(backend: Backend) {
    let db = TestDb::new(backend);
    let s = Server::start_on(
        &db,
        &[
            "--max-zone-events-per-session",
            "5",
            "--journal-prune-interval",
            "200ms",
        ],
    );
    let mut scenario = scenarios::enter_and_leave();
    scenario.duration_s = 8.0;
    let room = s.scenario_room(&scenario).await;
    create_paper_zones(&s, &room).await;
    let session = s.open_session(&room).await;
    post_all(&s, &session, &gateway::batches(scenario, 3, 4, 0.0)).await;
    s.wait_processed(&session).await;
    // A pruning pass counts its deletions when it ends, so the rows and the metric
    // agree once the pass that brought the session under its cap is over.
    let mut seen = (0, 0.0, 0.0);
    for _ in 0..100 {
        let events = stored_events(&s, &session, "", 1000).await;
        let made = s.metric("lidarspace_zone_events_total").await;
        let pruned = s.metric("lidarspace_zone_rows_pruned_total").await;
        seen = (events.len(), made, pruned);
        if !events.is_empty() && events.len() <= 5 && made - pruned == events.len() as f64 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let (kept, made, pruned) = seen;
    assert!(kept > 0 && kept <= 5, "{kept} events kept, cap 5");
    assert!(made > 5.0, "{made} events made");
    assert_eq!(
        made - pruned,
        kept as f64,
        "{made} made, {pruned} pruned, {kept} kept"
    );
}
