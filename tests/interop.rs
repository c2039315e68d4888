//! Robotics interop against third-party readers and writers: a session exported as MCAP
//! (`lidarspace export mcap`, `GET .../recording.mcap`) read back with the Python `mcap`
//! reader and `mcap-ros2-support` decoder; ROS 1 bags and ROS 2 MCAP files written by the
//! Python `rosbags` package imported with `lidarspace import rosbag|mcap` to the same tracks
//! and map as the same scans posted directly.
//!
//! The Python packages live in a virtual environment made by `.ci/interop-clients`
//! (`target/interop-venv`, or the interpreter `LIDARSPACE_INTEROP_PYTHON` names); see
//! `common::ros`.

use crate::common;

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

/// A planar pose: x, y metres, yaw radians.
type Planar = (f64, f64, f64);

fn compose(a: Planar, b: Planar) -> Planar {
    let (sin, cos) = a.2.sin_cos();
    (
        a.0 + cos * b.0 - sin * b.1,
        a.1 + sin * b.0 + cos * b.1,
        a.2 + b.2,
    )
}

fn inverse(a: Planar) -> Planar {
    let (sin, cos) = a.2.sin_cos();
    (-(cos * a.0 + sin * a.1), sin * a.0 - cos * a.1, -a.2)
}

/// The scans a session stored (`GET .../scans`, NDJSON), in order.
async fn stored_scans(s: &Server, session: &str) -> Vec<Value> {
    let (status, body) = s
        .get(&format!("/api/v1/sessions/{session}/scans"), Some(ADMIN))
        .await;
    assert_eq!(status, 200, "{body}");
    let text = match body {
        Value::String(text) => text,
        // A single line parses as JSON.
        one => one.to_string(),
    };
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .flat_map(|l| {
            let line: Value = serde_json::from_str(l).expect("an NDJSON line");
            line["scans"].as_array().expect("scans").clone()
        })
        .collect()
}

#[tokio::test]
async fn moving_sensors_import_with_poses_from_odometry_and_tf() {
    let (dir, db) = temp_db();
    let s = Server::start(&db, &[]);
    let mut scenario = scenarios::face_to_face();
    scenario.duration_s = 3.0;
    let (_, sent) = ros::nanosecond_batches(&scenario, 7);
    let mover = scenario.sensors[0].id.clone();
    let start = scenario.sensors[0].room_from_sensor;
    let stamps: Vec<f64> = sent
        .iter()
        .filter(|scan| scan["sensor_id"] == mover.as_str())
        .filter_map(|scan| scan["stamp"].as_f64())
        .collect();
    let (first, last) = (stamps[0], stamps[stamps.len() - 1]);
    // The sensor drives and turns at constant rates, so interpolating its poses is exact; the
    // poses begin 0.1 s after its first scan, so the scans before are left out.
    let poses_from = first + 0.1;
    let room_from_sensor = |t: f64| -> Planar {
        let dt = t - poses_from;
        (
            start.translation.x + 0.05 * dt,
            start.translation.y - 0.03 * dt,
            start.rotation.angle() + 0.02 * dt,
        )
    };
    // The laser on the robot's base: odom → base_link (/tf) and base_link → laser (/tf_static).
    let base_from_laser: Planar = (0.3, -0.1, 0.4);
    let laser_from_base = inverse(base_from_laser);
    let pose_json = |frame: &str, child: &str, p: Planar| json!({"frame_id": frame, "child_frame_id": child, "x": p.0, "y": p.1, "yaw": p.2});
    let mut other = Vec::new();
    let (sec, nanosec) = stamp_parts(poses_from);
    other.push(
        json!({"type": "tf", "topic": "/tf_static", "sec": sec, "nanosec": nanosec,
        "transforms": [pose_json("base_link", &mover, base_from_laser)]}),
    );
    let mut t = poses_from;
    while t < last + 0.5 {
        let (sec, nanosec) = stamp_parts(t);
        let at = stamp_seconds(sec, nanosec);
        let sensor = room_from_sensor(at);
        let mut odometry = pose_json("odom", &mover, sensor);
        odometry["type"] = json!("odometry");
        odometry["topic"] = json!("/odom");
        odometry["sec"] = json!(sec);
        odometry["nanosec"] = json!(nanosec);
        other.push(odometry);
        other.push(
            json!({"type": "tf", "topic": "/tf", "sec": sec, "nanosec": nanosec,
            "transforms": [pose_json("odom", "base_link", compose(sensor, laser_from_base))]}),
        );
        t += 0.02;
    }
    let (bag, mcap) = ros::write_bags_with(dir.path(), &scenario, &sent, &other);
    let left_out = stamps.iter().filter(|t| **t < poses_from).count();
    assert!(left_out > 0);

    for (file, container, source) in [
        (&bag, "rosbag", &["--pose-topic", "/odom"][..]),
        (&mcap, "mcap", &["--tf"][..]),
    ] {
        let room = s.scenario_room(&scenario).await;
        let mut args = vec![
            "import",
            container,
            file.to_str().expect("utf-8"),
            "--room",
            &room,
        ];
        args.extend(source);
        args.push("--quiet");
        let out = lidarspace(&s, &args);
        assert!(
            out.contains(&format!("left out {left_out} scans outside")),
            "{container}: {out}"
        );
        let imported = imported_session(&out);
        let stored = stored_scans(&s, &imported).await;
        assert_eq!(stored.len(), sent.len() - left_out, "{container}");
        for scan in &stored {
            if scan["sensor_id"] != mover.as_str() {
                assert!(scan.get("pose").is_none(), "{container}: {scan}");
                continue;
            }
            let t = scan["stamp"].as_f64().expect("stamp");
            let (x, y, yaw) = room_from_sensor(t);
            let pose = &scan["pose"];
            let got = |k: &str| pose[k].as_f64().unwrap_or(f64::NAN);
            let turn = (got("theta") - yaw).rem_euclid(std::f64::consts::TAU);
            assert!(
                (got("x") - x).abs() < 1e-6
                    && (got("y") - y).abs() < 1e-6
                    && turn.min(std::f64::consts::TAU - turn) < 1e-6,
                "{container}: {scan} vs ({x}, {y}, {yaw})"
            );
        }
        // The same scans with those poses posted directly give the same tracks and map.
        let direct_room = s.scenario_room(&scenario).await;
        let direct = s.open_session(&direct_room).await;
        let bodies = stored
            .chunks(12)
            .map(|scans| json!({"scans": scans}))
            .collect();
        post_and_close(&s, &direct, bodies).await;
        let tracked = bits(s.track_points(&imported, 5000).await);
        assert!(
            tracked.len() > 50,
            "{container}: {} track points",
            tracked.len()
        );
        assert_eq!(
            tracked,
            bits(s.track_points(&direct, 5000).await),
            "{container}"
        );
        assert_eq!(
            map_segments(&s, &imported).await,
            map_segments(&s, &direct).await,
            "{container}"
        );
    }
}

#[tokio::test]
async fn the_foxglove_reference_client_sees_the_people_the_tracks_api_stores() {
    use std::io::{BufRead, BufReader};
    let (_dir, db) = temp_db();
    let s = Server::start(&db, &[]);
    let mut scenario = scenarios::face_to_face();
    scenario.duration_s = 5.0;
    let room = s.scenario_room(&scenario).await;
    // A zone over the whole room (so people are counted in it), a counting line and a zone
    // that is deleted while the client watches.
    let mut zone_ids = Vec::new();
    for body in [
        json!({"name": "floor", "kind": "polygon", "points": [[-20, -20], [20, -20], [20, 20], [-20, 20]]}),
        json!({"name": "door", "kind": "line", "points": [[3.4, 0.0], [3.4, 5.2]]}),
        json!({"name": "corner", "kind": "polygon", "points": [[0, 0], [1, 0], [0, 1]], "capacity": 1}),
    ] {
        let (status, zone) = s
            .post(&format!("/api/v1/rooms/{room}/zones"), Some(ADMIN), body)
            .await;
        assert_eq!(status, 201, "{zone}");
        zone_ids.push(zone["id"].as_u64().expect("zone id"));
    }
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
    assert_eq!(lines.next().and_then(Result::ok).as_deref(), Some("zones"));
    // Changed while the client watches: a new version of the floor, the corner deleted.
    let (status, floor) = s
        .put(
            &format!("/api/v1/rooms/{room}/zones/{}", zone_ids[0]),
            Some(ADMIN),
            json!({"name": "floor", "kind": "polygon",
                   "points": [[-20, -20], [20, -20], [20, 20], [0, 25], [-20, 20]]}),
        )
        .await;
    assert_eq!(status, 200, "{floor}");
    let (status, _) = s
        .req(
            reqwest::Method::DELETE,
            &format!("/api/v1/rooms/{room}/zones/{}", zone_ids[2]),
            Some(ADMIN),
            None,
        )
        .await;
    assert_eq!(status, 204);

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
    for topic in ["/people", "/map", "/tf", "/zones"] {
        assert!(topics.contains(&topic), "{topics:?}");
    }
    check_foxglove_zones(&s, &room, &zone_ids, &report["zones"]).await;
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

/// The `/zones` updates the Foxglove client saw: first the three zones as created, then (with
/// the corner deleted) the zones API's current geometry, versions and names; the floor's
/// occupancy counted people; the line's arrow points to its left ("in") side.
async fn check_foxglove_zones(s: &Server, room: &str, zone_ids: &[u64], updates: &Value) {
    let updates = updates.as_array().expect("zones updates");
    let ids = |u: &Value| -> Vec<String> {
        u["entities"]
            .as_array()
            .expect("entities")
            .iter()
            .filter_map(|e| e["id"].as_str().map(str::to_string))
            .collect()
    };
    let all: Vec<String> = zone_ids.iter().map(u64::to_string).collect();
    assert_eq!(ids(&updates[0]), all, "{}", updates[0]);
    let deleted_at = updates
        .iter()
        .position(|u| u["deleted"].as_array().is_some_and(|d| !d.is_empty()))
        .expect("an update deletes the corner");
    assert_eq!(updates[deleted_at]["deleted"], json!([all[2]]));
    let (status, listed) = s
        .get(&format!("/api/v1/rooms/{room}/zones"), Some(ADMIN))
        .await;
    assert_eq!(status, 200, "{listed}");
    let listed = listed["zones"].as_array().expect("zones").clone();
    assert_eq!(listed.len(), 2);
    let last = updates.last().expect("an update");
    assert_eq!(ids(last), all[..2].to_vec(), "{last}");
    for (zone, entity) in listed
        .iter()
        .zip(last["entities"].as_array().expect("entities"))
    {
        let points: Vec<[f64; 2]> = serde_json::from_value(zone["points"].clone()).expect("points");
        let drawn: Vec<[f64; 2]> =
            serde_json::from_value(entity["points"].clone()).expect("drawn points");
        assert_eq!(drawn, points, "{entity}");
        let (kind, line_type) = match zone["kind"].as_str() {
            Some("polygon") => ("polygon", 1),
            _ => ("line", 0),
        };
        assert_eq!(entity["type"], line_type, "{entity}");
        assert_eq!(entity["metadata"]["kind"], kind);
        assert_eq!(entity["metadata"]["name"], zone["name"]);
        assert_eq!(
            entity["metadata"]["version"],
            zone["version"].to_string().as_str()
        );
        assert!(
            entity["label"]
                .as_str()
                .is_some_and(|l| l.starts_with(zone["name"].as_str().unwrap_or("?"))),
            "{entity}"
        );
    }
    assert_eq!(last["entities"][0]["metadata"]["version"], "2");
    // The door runs +y, so its "in" side is -x: the arrow's yaw is π.
    let yaw = last["entities"][1]["arrowYaw"][0]
        .as_f64()
        .expect("an arrow");
    assert!((yaw.abs() - std::f64::consts::PI).abs() < 1e-9, "{yaw}");
    let most_inside = updates
        .iter()
        .filter_map(|u| u["entities"][0]["metadata"]["occupancy"].as_str())
        .filter_map(|o| o.parse::<u32>().ok())
        .max();
    assert!(
        most_inside.is_some_and(|n| n > 0),
        "the floor counted people: {most_inside:?}"
    );
}
