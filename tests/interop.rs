//! Robotics interop against third-party readers and writers: a session exported as MCAP
//! (`lidarspace export mcap`, `GET .../recording.mcap`) read back with the Python `mcap`
//! reader and `mcap-ros2-support` decoder; ROS 1 bags and ROS 2 MCAP files written by the
//! Python `rosbags` package imported with `lidarspace import rosbag|mcap` to the same tracks
//! and map as the same scans posted directly.
//!
//! The Python packages live in a virtual environment made by `.ci/interop-clients`
//! (`target/interop-venv`, or the interpreter `LIDARSPACE_INTEROP_PYTHON` names); see
//! `common::ros`.

mod common;

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use common::{ADMIN, Server, ros, temp_db};
use lidarspace::gateway;
use lidarspace_core::ros::{stamp_parts, stamp_seconds};
use lidarspace_core::sim::scenarios;
use serde_json::{Value, json};

fn lidarspace(s: &Server, args: &[&str]) -> String {
    ros::run(
        std::process::Command::new(env!("CARGO_BIN_EXE_lidarspace"))
            .args(args)
            .args(["--server", &s.base, "--token", ADMIN]),
    )
}

/// The session id an import printed (`... session ID; map: ...`).
fn imported_session(stdout: &str) -> String {
    stdout
        .split_whitespace()
        .skip_while(|w| *w != "session")
        .nth(1)
        .expect("session id")
        .trim_end_matches(';')
        .to_string()
}

/// A 5-second, 3-sensor simulated session with stamps on whole nanoseconds (as ROS stores
/// them), posted directly; returns the room's scenario, the session id and the scans sent.
async fn posted_session(s: &Server) -> (lidarspace_core::sim::Scenario, String, Vec<Value>) {
    let mut scenario = scenarios::face_to_face();
    scenario.duration_s = 5.0;
    let room = s.scenario_room(&scenario).await;
    let session = s.open_session(&room).await;
    let (bodies, sent) = ros::nanosecond_batches(&scenario, 5);
    post_and_close(s, &session, bodies).await;
    (scenario, session, sent)
}

/// Posts the scan batches into the session, then closes it.
async fn post_and_close(s: &Server, session: &str, bodies: Vec<Value>) {
    for body in bodies {
        let (status, ack) = s
            .post(
                &format!("/api/v1/sessions/{session}/scans"),
                Some(ADMIN),
                body,
            )
            .await;
        assert_eq!(status, 202, "{ack}");
    }
    let (status, closed) = s
        .post(
            &format!("/api/v1/sessions/{session}/close"),
            Some(ADMIN),
            json!({}),
        )
        .await;
    assert_eq!(status, 200, "{closed}");
}

fn bits(points: Vec<(u64, f64, f64, f64)>) -> Vec<(u64, u64, u64, u64)> {
    points
        .into_iter()
        .map(|(id, t, x, y)| (id, t.to_bits(), x.to_bits(), y.to_bits()))
        .collect()
}

async fn map_segments(s: &Server, session: &str) -> Value {
    let (status, map) = s
        .get(&format!("/api/v1/sessions/{session}/map"), Some(ADMIN))
        .await;
    assert_eq!(status, 200, "{map}");
    map["segments"].clone()
}

fn ranges_bits(ranges: &Value) -> Vec<Option<u32>> {
    let ranges: Vec<Option<f32>> = serde_json::from_value(ranges.clone()).expect("ranges");
    ranges.into_iter().map(|r| r.map(f32::to_bits)).collect()
}

/// The summary line and the messages `read_mcap.py` printed.
fn read_mcap(file: &Path) -> (Value, Vec<Value>) {
    let out = ros::run(
        std::process::Command::new(ros::python())
            .arg(ros::script("read_mcap.py"))
            .arg(file),
    );
    let mut lines = out
        .lines()
        .map(|l| serde_json::from_str::<Value>(l).expect("a JSON line"));
    let summary = lines.next().expect("a summary line")["summary"].clone();
    (summary, lines.collect())
}

#[tokio::test]
async fn a_session_exports_to_mcap_that_third_party_readers_read() {
    let (dir, db) = temp_db();
    let s = Server::start(&db, &[]);
    let (scenario, session, sent) = posted_session(&s).await;
    let points = s.track_points(&session, 5000).await;
    assert!(points.len() > 100, "only {} track points", points.len());
    let segments = map_segments(&s, &session).await;
    let per_sensor = |id: &str| sent.iter().filter(|scan| scan["sensor_id"] == id).count() as u64;
    let sent_by_key: HashMap<(String, u64), &Value> = sent
        .iter()
        .map(|scan| {
            let key = (
                scan["sensor_id"].as_str().expect("id").to_string(),
                scan["stamp"].as_f64().expect("stamp").to_bits(),
            );
            (key, scan)
        })
        .collect();

    // Foxglove schemas through the CLI.
    let file = dir.path().join("session.mcap");
    let printed = lidarspace(
        &s,
        &[
            "export",
            "mcap",
            "--session",
            &session,
            file.to_str().expect("utf-8"),
        ],
    );
    assert!(printed.contains("wrote"), "{printed}");
    let (summary, messages) = read_mcap(&file);
    assert!(
        summary["chunks"].as_u64().expect("chunks") >= 1,
        "{summary}"
    );
    assert_eq!(
        summary["message_indexed"], true,
        "chunks carry message indexes: {summary}"
    );
    let channels = &summary["channels"];
    for sensor in &scenario.sensors {
        let channel = &channels[format!("/scans/{}", sensor.id)];
        assert_eq!(channel["schema"], "foxglove.LaserScan", "{channels}");
        assert_eq!(channel["schema_encoding"], "jsonschema");
        assert_eq!(channel["message_encoding"], "json");
        assert_eq!(
            channel["count"].as_u64(),
            Some(per_sensor(&sensor.id)),
            "{channels}"
        );
    }
    let frames: BTreeMap<u64, Vec<(u64, u64, u64)>> =
        points
            .iter()
            .fold(BTreeMap::new(), |mut frames, &(id, t, x, y)| {
                frames
                    .entry(t.to_bits())
                    .or_default()
                    .push((id, x.to_bits(), y.to_bits()));
                frames
            });
    assert_eq!(channels["/people"]["schema"], "foxglove.SceneUpdate");
    assert_eq!(
        channels["/people"]["count"].as_u64(),
        Some(frames.len() as u64)
    );
    assert_eq!(channels["/map"]["count"].as_u64(), Some(1));
    assert_eq!(channels["/tf"]["schema"], "foxglove.FrameTransform");

    let mut exported_frames = BTreeMap::new();
    let mut last_log_time = 0;
    for m in &messages {
        let log_time = m["log_time"].as_u64().expect("log time");
        assert!(log_time >= last_log_time, "read back in log-time order");
        last_log_time = log_time;
        let body = &m["message"];
        let topic = m["topic"].as_str().expect("topic");
        if let Some(sensor) = topic.strip_prefix("/scans/") {
            let (sec, nsec) = (
                body["timestamp"]["sec"].as_i64(),
                body["timestamp"]["nsec"].as_u64(),
            );
            let stamp = stamp_seconds(sec.expect("sec"), nsec.expect("nsec") as u32);
            let scan = sent_by_key
                .get(&(sensor.to_string(), stamp.to_bits()))
                .unwrap_or_else(|| panic!("an exported scan of {sensor} at {stamp} was sent"));
            assert_eq!(
                ranges_bits(&body["ranges"]),
                ranges_bits(&scan["ranges"]),
                "{sensor} {stamp}"
            );
            assert_eq!(body["frame_id"], "room");
        } else if topic == "/people" {
            let entities = body["entities"].as_array().expect("entities");
            let t = entities.first().map(|e| {
                stamp_seconds(
                    e["timestamp"]["sec"].as_i64().expect("sec"),
                    e["timestamp"]["nsec"].as_u64().expect("nsec") as u32,
                )
            });
            let people: Vec<(u64, u64, u64)> = entities
                .iter()
                .map(|e| {
                    let id = e["id"]
                        .as_str()
                        .and_then(|id| id.strip_prefix("track-"))
                        .expect("track id");
                    let at = &e["cylinders"][0]["pose"]["position"];
                    (
                        id.parse().expect("a number"),
                        at["x"].as_f64().expect("x").to_bits(),
                        at["y"].as_f64().expect("y").to_bits(),
                    )
                })
                .collect();
            if let Some(t) = t {
                exported_frames.insert(log_time, (t, people));
            }
        } else if topic == "/map" {
            let lines = &body["entities"][0]["lines"][0]["points"];
            assert_eq!(
                lines.as_array().map(Vec::len),
                segments.as_array().map(|s| 2 * s.len()),
                "two points per map segment"
            );
        }
    }
    // Every frame's people where the tracks API has them (to the nanosecond of the stamp).
    assert_eq!(exported_frames.len(), frames.len());
    for ((t_bits, expected), (_, (t, people))) in frames.iter().zip(&exported_frames) {
        let t_api = f64::from_bits(*t_bits);
        assert!((t - t_api).abs() < 1e-6, "frame at {t_api} exported at {t}");
        let mut expected = expected.clone();
        expected.sort();
        let mut people = people.clone();
        people.sort();
        assert_eq!(people, expected, "people at {t_api}");
    }

    // ROS 2 LaserScan in CDR over HTTP, decoded by mcap-ros2-support.
    let resp = s
        .client
        .get(s.url(&format!(
            "/api/v1/sessions/{session}/recording.mcap?scans=ros2"
        )))
        .bearer_auth(ADMIN)
        .send()
        .await
        .expect("GET recording.mcap");
    assert_eq!(resp.status().as_u16(), 200);
    assert_eq!(
        resp.headers()
            .get("content-type")
            .and_then(|v| v.to_str().ok()),
        Some("application/x-mcap")
    );
    let ros2 = dir.path().join("session-ros2.mcap");
    std::fs::write(&ros2, resp.bytes().await.expect("body")).expect("written");
    let (summary, messages) = read_mcap(&ros2);
    let channel = &summary["channels"]["/scans/lrf-a"];
    assert_eq!(channel["schema"], "sensor_msgs/msg/LaserScan", "{summary}");
    assert_eq!(channel["schema_encoding"], "ros2msg");
    assert_eq!(channel["message_encoding"], "cdr");
    let mut decoded = 0;
    for m in messages.iter().filter(|m| {
        m["topic"]
            .as_str()
            .is_some_and(|t| t.starts_with("/scans/"))
    }) {
        let body = &m["message"];
        let sensor = body["frame_id"].as_str().expect("frame id");
        let stamp = stamp_seconds(
            body["sec"].as_i64().expect("sec"),
            body["nanosec"].as_u64().expect("ns") as u32,
        );
        let scan = sent_by_key
            .get(&(sensor.to_string(), stamp.to_bits()))
            .expect("a sent scan");
        assert_eq!(ranges_bits(&body["ranges"]), ranges_bits(&scan["ranges"]));
        decoded += 1;
    }
    assert_eq!(decoded, sent.len());

    // A bad query names the parameter; a read token of another room is refused.
    let (status, problem) = s
        .get(
            &format!("/api/v1/sessions/{session}/recording.mcap?scans=ros3"),
            Some(ADMIN),
        )
        .await;
    assert_eq!(status, 422, "{problem}");
    assert_eq!(common::pointers(&problem), ["/scans"]);
    let other = s.room_with_sensors(&[]).await;
    let token = s.token("read", &other).await;
    let (status, _) = s
        .get(
            &format!("/api/v1/sessions/{session}/recording.mcap"),
            Some(&token),
        )
        .await;
    assert_eq!(status, 403);
}

#[tokio::test]
async fn ros_bags_and_mcap_files_import_to_the_same_tracks_as_the_scans_posted() {
    let (dir, db) = temp_db();
    let s = Server::start(&db, &[]);
    let (scenario, direct, sent) = posted_session(&s).await;
    let expected = bits(s.track_points(&direct, 5000).await);
    assert!(expected.len() > 100, "only {} track points", expected.len());
    let expected_map = map_segments(&s, &direct).await;

    // The same scans as ROS messages, one topic per sensor, written by `rosbags`.
    let (bag, mcap) = ros::write_bags(dir.path(), &scenario, &sent);
    let geometry = ros::geometry(&scenario);

    // ROS 1 bag, sensors named after the frame ids, into a room with the same sensors.
    let room = s.scenario_room(&scenario).await;
    let out = lidarspace(
        &s,
        &[
            "import",
            "rosbag",
            bag.to_str().expect("utf-8"),
            "--room",
            &room,
            "--quiet",
        ],
    );
    let from_bag = imported_session(&out);
    assert_eq!(
        bits(s.track_points(&from_bag, 5000).await),
        expected,
        "ROS 1 bag: {out}"
    );
    assert_eq!(map_segments(&s, &from_bag).await, expected_map);

    // ROS 2 MCAP with an explicit topic mapping.
    let room = s.scenario_room(&scenario).await;
    let mut args = vec![
        "import".to_string(),
        "mcap".into(),
        mcap.display().to_string(),
        "--room".into(),
        room,
        "--quiet".into(),
    ];
    for sensor in &scenario.sensors {
        args.extend(["--topic".into(), format!("/{0}/scan={0}", sensor.id)]);
    }
    let out = lidarspace(&s, &args.iter().map(String::as_str).collect::<Vec<_>>());
    let from_mcap = imported_session(&out);
    assert_eq!(
        bits(s.track_points(&from_mcap, 5000).await),
        expected,
        "ROS 2 MCAP: {out}"
    );
    assert_eq!(map_segments(&s, &from_mcap).await, expected_map);

    // Into a new room: the sensors are registered from the messages, placed by --pose.
    let mut args = vec![
        "import".to_string(),
        "mcap".into(),
        mcap.display().to_string(),
        "--quiet".into(),
    ];
    for sensor in &scenario.sensors {
        let p = sensor.room_from_sensor;
        args.extend([
            "--pose".into(),
            format!(
                "{}={},{},{}",
                sensor.id,
                p.translation.x,
                p.translation.y,
                p.rotation.angle()
            ),
        ]);
    }
    let out = lidarspace(&s, &args.iter().map(String::as_str).collect::<Vec<_>>());
    let session = imported_session(&out);
    let (_, row) = s
        .get(&format!("/api/v1/sessions/{session}"), Some(ADMIN))
        .await;
    assert_eq!(
        row["scans_accepted"].as_u64(),
        Some(sent.len() as u64),
        "{row}"
    );
    let room = row["room_id"].as_str().expect("room").to_string();
    let (_, sensors) = s
        .get(&format!("/api/v1/rooms/{room}/sensors"), Some(ADMIN))
        .await;
    let sensors = sensors["sensors"].as_array().expect("sensors").clone();
    assert_eq!(sensors.len(), scenario.sensors.len());
    for registered in &sensors {
        let id = registered["sensor_id"].as_str().expect("id");
        let g = &geometry[id];
        let f32_of = |v: &Value| v.as_f64().expect("number") as f32;
        assert_eq!(
            f32_of(&registered["angle_increment"]),
            f32_of(&g["angle_increment"]),
            "{id}"
        );
        assert_eq!(
            f32_of(&registered["range_max"]),
            f32_of(&g["range_max"]),
            "{id}"
        );
    }
    let tracked = s.track_points(&session, 5000).await;
    assert!(
        tracked.len() > 100,
        "the imported room tracks people: {} points",
        tracked.len()
    );

    // A topic the file lacks is an error that names it.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_lidarspace"))
        .args([
            "import",
            "mcap",
            &mcap.display().to_string(),
            "--topic",
            "/nope=lrf-x",
            "--quiet",
        ])
        .args(["--server", &s.base, "--token", ADMIN])
        .output()
        .expect("runs");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nope"));
}

#[tokio::test]
async fn the_foxglove_reference_client_sees_the_people_the_tracks_api_stores() {
    use std::io::{BufRead, BufReader};
    let (_dir, db) = temp_db();
    let s = Server::start(&db, &[]);
    let mut scenario = scenarios::face_to_face();
    scenario.duration_s = 5.0;
    let room = s.scenario_room(&scenario).await;
    let session = s.open_session(&room).await;
    let token = s.token("read", &room).await;

    let client_dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/foxglove");
    assert!(
        client_dir
            .join("node_modules/@foxglove/ws-protocol")
            .exists(),
        "run `bash .ci/interop-clients` (npm ci in tests/foxglove)"
    );
    let url = format!(
        "{}/api/v1/rooms/{room}/foxglove",
        s.base.replacen("http", "ws", 1)
    );
    let mut node = std::process::Command::new("node")
        .arg("client.mjs")
        .args([&url, &token])
        .current_dir(&client_dir)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::inherit())
        .spawn()
        .expect("node runs");
    let mut lines = BufReader::new(node.stdout.take().expect("stdout")).lines();
    assert_eq!(lines.next().and_then(Result::ok).as_deref(), Some("ready"));

    let bodies = gateway::batches(scenario.clone(), 5, 4, 0.0)
        .into_iter()
        .map(|b| b.body)
        .collect();
    post_and_close(&s, &session, bodies).await;
    let report: Value = tokio::task::spawn_blocking(move || {
        let line = lines
            .next()
            .and_then(Result::ok)
            .expect("the client's report");
        serde_json::from_str(&line).expect("a JSON report")
    })
    .await
    .expect("joined");
    assert!(node.wait().expect("node exits").success());

    let topics: Vec<&str> = report["channels"]
        .as_array()
        .expect("channels")
        .iter()
        .filter_map(|c| c["topic"].as_str())
        .collect();
    for sensor in &scenario.sensors {
        assert!(
            topics.contains(&format!("/scans/{}", sensor.id).as_str()),
            "{topics:?}"
        );
    }
    assert!(topics.contains(&"/people") && topics.contains(&"/map") && topics.contains(&"/tf"));
    // Unsubscribed after 20 scans: no more came.
    let first_scans = report["channels"]
        .as_array()
        .and_then(|c| {
            c.iter().find(|c| {
                c["topic"]
                    .as_str()
                    .is_some_and(|t| t.starts_with("/scans/"))
            })
        })
        .and_then(|c| c["topic"].as_str())
        .expect("a scan channel");
    assert_eq!(
        report["counts"][first_scans].as_u64(),
        Some(20),
        "{}",
        report["counts"]
    );
    let other_scans = format!("/scans/{}", scenario.sensors[2].id);
    assert!(
        report["counts"][&other_scans].as_u64().unwrap_or(0) > 100,
        "{}",
        report["counts"]
    );
    assert_eq!(
        report["counts"]["/tf"].as_u64(),
        Some(scenario.sensors.len() as u64)
    );

    // Every person the client saw is a stored track point, and it saw nearly all of them.
    let stored: HashMap<(u64, u64), (f64, f64)> = s
        .track_points(&session, 5000)
        .await
        .into_iter()
        .map(|(id, t, x, y)| {
            (
                (
                    id,
                    stamp_parts(t).0 as u64 * 1_000_000_000 + stamp_parts(t).1 as u64,
                ),
                (x, y),
            )
        })
        .collect();
    let seen = report["people"].as_array().expect("people");
    assert!(
        seen.len() * 10 >= stored.len() * 9,
        "saw {} of {} points",
        seen.len(),
        stored.len()
    );
    for p in seen {
        let n = |i: usize| p[i].as_f64().expect("a number");
        let key = (n(2) as u64, n(0) as u64 * 1_000_000_000 + n(1) as u64);
        let (x, y) = stored
            .get(&key)
            .unwrap_or_else(|| panic!("{p} is a stored track point"));
        assert_eq!(
            (n(3).to_bits(), n(4).to_bits()),
            (x.to_bits(), y.to_bits()),
            "{p}"
        );
    }
}
