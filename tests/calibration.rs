//! End-to-end tests of rod calibration (API.md "Calibration") against the real binary.
//!
//! The scans are simulated (seeded) in the paper's room at the paper's true sensor
//! poses, while the room's sensors are registered at wrong poses: a calibration must
//! find the truth from the scans alone.

use crate::common;

use common::{ADMIN, Server, pointers, temp_db};
use lidarspace_core::sim::{NoiseModel, Obstacle, Room, SensorCaster, paper_sensors, rod};
use nalgebra::{Isometry2, Point2};
use rand::SeedableRng;
use rand_pcg::Pcg64;
use serde_json::{Value, json};

/// The paper's sensors, registered about half a metre and 10–25° off.
const WRONG_POSES: [(&str, f64, f64, f64); 3] = [
    ("lrf-a", 0.7, 0.6, 0.5),
    ("lrf-b", 6.0, 0.8, 2.1),
    ("lrf-c", 3.0, 4.5, -1.3),
];

/// Five spots spread over the free part of the paper room; 0 and 1 are 3.7 m apart.
fn spots() -> Vec<Point2<f64>> {
    vec![
        Point2::new(1.4, 1.2),
        Point2::new(5.1, 1.1),
        Point2::new(3.4, 3.6),
        Point2::new(1.5, 3.2),
        Point2::new(4.4, 3.0),
    ]
}

/// What a technician's gateway uploads: scans of the empty room, then of each placement.
struct Recording {
    /// RawScan JSON of the empty room.
    background: Vec<Value>,
    /// RawScan JSON per placement.
    placements: Vec<Vec<Value>>,
}

/// Simulates `scans` sweeps per sensor of the empty room and of the rod standing at
/// each of `rods` in turn, with UTM-30LX noise.
fn record(rods: &[Point2<f64>], scans: usize, seed: u64) -> Recording {
    let room = Room::paper_room();
    let sensors = paper_sensors();
    let casters: Vec<SensorCaster> = sensors
        .iter()
        .map(|s| SensorCaster::new(&room, &s.model, &s.room_from_sensor))
        .collect();
    let noise = NoiseModel::utm30lx();
    let mut rng = Pcg64::seed_from_u64(seed);
    let mut stamp = 1_765_000_000.0;
    let mut sweep = |scene: &[Obstacle]| -> Vec<Value> {
        let mut out = Vec::new();
        for _ in 0..scans {
            for (sensor, caster) in sensors.iter().zip(&casters) {
                let ranges: Vec<Option<f32>> = caster
                    .cast_with(stamp, &|_| scene.to_vec(), &noise, &mut rng)
                    .into_iter()
                    .map(|r| r.is_finite().then_some(r))
                    .collect();
                out.push(json!({"sensor_id": sensor.id, "ranges": ranges}));
            }
            stamp += 0.025;
        }
        out
    };
    let background = sweep(&[]);
    let placements = rods.iter().map(|at| sweep(&[rod(*at)])).collect();
    Recording {
        background,
        placements,
    }
}

/// The POST body; `positions[j]` is sent as placement j's known position when given.
fn body(recording: &Recording, positions: &[Option<Point2<f64>>], apply: bool) -> Value {
    let placements: Vec<Value> = recording
        .placements
        .iter()
        .enumerate()
        .map(|(j, scans)| match positions.get(j).copied().flatten() {
            Some(p) => json!({"position": {"x": p.x, "y": p.y}, "scans": scans}),
            None => json!({"scans": scans}),
        })
        .collect();
    json!({"background": recording.background, "placements": placements, "apply": apply})
}

fn number(v: &Value) -> f64 {
    v.as_f64().unwrap_or(f64::NAN)
}

/// Position error (m) and angle error (degrees) of a `{"x","y","theta"}` against the truth.
fn pose_error(pose: &Value, truth: &Isometry2<f64>) -> (f64, f64) {
    let dx = number(&pose["x"]) - truth.translation.vector.x;
    let dy = number(&pose["y"]) - truth.translation.vector.y;
    let da = (number(&pose["theta"]) - truth.rotation.angle())
        .sin()
        .asin()
        .abs();
    (dx.hypot(dy), da.to_degrees())
}

/// Every sensor's pose in `poses` within 1 cm and 0.2° of `truth` (as the frame sees it).
fn assert_poses_within_bars(label: &str, poses: &Value, frame_from_room: &Isometry2<f64>) {
    for sensor in paper_sensors() {
        let pose = &poses[&sensor.id];
        let (dp, da) = pose_error(pose, &(frame_from_room * sensor.room_from_sensor));
        println!(
            "{label}: {}: position error {:.2} mm, angle error {:.4}°, residual {:.2} mm, seen {}",
            sensor.id,
            dp * 1e3,
            da,
            number(&pose["residual_m"]) * 1e3,
            pose["placements_seen"]
        );
        assert!(dp < 0.01, "{label}: {} position error {dp} m", sensor.id);
        assert!(da < 0.2, "{label}: {} angle error {da}°", sensor.id);
        assert_eq!(pose["placements_seen"], 5, "{label}: {}", sensor.id);
    }
}

async fn sensor_poses(s: &Server, room_id: &str) -> Value {
    let (status, list) = s
        .get(&format!("/api/v1/rooms/{room_id}/sensors"), Some(ADMIN))
        .await;
    assert_eq!(status, 200, "{list}");
    let mut poses = serde_json::Map::new();
    for sensor in list["sensors"].as_array().into_iter().flatten() {
        if let Some(id) = sensor["sensor_id"].as_str() {
            poses.insert(id.to_string(), sensor["pose"].clone());
        }
    }
    Value::Object(poses)
}

#[tokio::test]
async fn rod_calibration_finds_the_true_poses_applies_them_and_is_listed() {
    let (_dir, db) = temp_db();
    let s = Server::start(&db, &[]);
    let room_id = s.room_with_sensors(&WRONG_POSES).await;
    let path = format!("/api/v1/rooms/{room_id}/calibrations");
    let spots = spots();
    let recording = record(&spots, 10, 11);
    let known: Vec<Option<Point2<f64>>> = spots.iter().copied().map(Some).collect();

    // Known positions anchor the room frame; apply replaces the registered poses.
    let (status, applied) = s
        .post(&path, Some(ADMIN), body(&recording, &known, true))
        .await;
    assert_eq!(status, 201, "{applied}");
    for field in ["id", "created_at", "rms_m", "poses", "placements", "inputs"] {
        assert!(applied.get(field).is_some(), "no {field}: {applied}");
    }
    assert_eq!(applied["applied"], true);
    assert_eq!(applied["room_id"], room_id.as_str());
    assert_eq!(applied["inputs"]["frame"], "room");
    assert_poses_within_bars("known positions", &applied["poses"], &Isometry2::identity());
    let rms = number(&applied["rms_m"]);
    println!("known positions: rms {:.2} mm", rms * 1e3);
    assert!(rms < 0.01, "rms {rms} m");
    // Known positions come back as given.
    for (j, spot) in spots.iter().enumerate() {
        assert_eq!(number(&applied["placements"][j]["x"]), spot.x);
        assert_eq!(number(&applied["placements"][j]["y"]), spot.y);
    }
    // The sensors now have the solved poses.
    let registered = sensor_poses(&s, &room_id).await;
    for sensor in paper_sensors() {
        for field in ["x", "y", "theta"] {
            assert_eq!(
                registered[&sensor.id][field], applied["poses"][&sensor.id][field],
                "{} {field}",
                sensor.id
            );
        }
    }

    // No known positions: placement 0 is the origin and placement 1 on +x. Not applied.
    let (status, unapplied) = s
        .post(&path, Some(ADMIN), body(&recording, &[], false))
        .await;
    assert_eq!(status, 201, "{unapplied}");
    assert_eq!(unapplied["applied"], false);
    assert_eq!(unapplied["inputs"]["frame"], "placements");
    let axis = spots[1] - spots[0];
    let frame_from_room = Isometry2::rotation(-axis.y.atan2(axis.x))
        * Isometry2::translation(-spots[0].x, -spots[0].y);
    assert_poses_within_bars("unknown positions", &unapplied["poses"], &frame_from_room);
    for (j, spot) in spots.iter().enumerate() {
        let expected = frame_from_room * spot;
        let got = Point2::new(
            number(&unapplied["placements"][j]["x"]),
            number(&unapplied["placements"][j]["y"]),
        );
        assert!(
            (got - expected).norm() < 0.01,
            "placement {j} at {got}, expected {expected}"
        );
    }
    assert_eq!(
        sensor_poses(&s, &room_id).await,
        registered,
        "a calibration without apply must not move the sensors"
    );

    // Listed newest first with their inputs, also to a read token of the room.
    let read = s.token("read", &room_id).await;
    let (status, list) = s.get(&path, Some(&read)).await;
    assert_eq!(status, 200, "{list}");
    let calibrations = list["calibrations"].as_array().expect("a list");
    assert_eq!(calibrations.len(), 2);
    assert_eq!(calibrations[0], unapplied);
    assert_eq!(calibrations[1], applied);
    let inputs = &calibrations[1]["inputs"];
    assert_eq!(inputs["background_scans"], 30);
    assert_eq!(inputs["sensors"], json!(["lrf-a", "lrf-b", "lrf-c"]));
    assert_eq!(inputs["placements"].as_array().map(Vec::len), Some(5));
    assert_eq!(inputs["placements"][2]["scans"], 30);
    assert_eq!(
        inputs["placements"][2]["position"],
        json!({"x": spots[2].x, "y": spots[2].y})
    );
    assert_eq!(
        calibrations[0]["inputs"]["placements"][2]["position"],
        Value::Null
    );

    // The applied poses and the list survive a restart (they are in SQLite).
    s.kill();
    let s = Server::start(&db, &[]);
    assert_eq!(sensor_poses(&s, &room_id).await, registered);
    assert_eq!(s.get(&path, Some(ADMIN)).await.1, list);
}

#[tokio::test]
async fn unusable_rod_placements_are_422_naming_the_placement_or_the_sensor() {
    let (_dir, db) = temp_db();
    let s = Server::start(&db, &[]);
    let room_id = s.room_with_sensors(&WRONG_POSES).await;
    let path = format!("/api/v1/rooms/{room_id}/calibrations");
    let before = sensor_poses(&s, &room_id).await;

    // Placement 3's rod stands inside the cabinet: no sensor can see it.
    let mut hidden_spots = spots();
    hidden_spots[3] = Point2::new(5.2, 3.95);
    let hidden = record(&hidden_spots, 4, 12);
    let (status, problem) = s.post(&path, Some(ADMIN), body(&hidden, &[], true)).await;
    assert_eq!(status, 422, "{problem}");
    assert_eq!(pointers(&problem), vec!["/placements/3"], "{problem}");
    let detail = problem["errors"][0]["detail"].as_str().unwrap_or("");
    assert!(
        detail.contains("placement 3") && detail.contains("lrf-a"),
        "{detail}"
    );
    assert_eq!(problem["detail"], detail);

    // lrf-c's scans are left out of every placement but the first: it sees one.
    let mut one_sighting = record(&spots(), 4, 13);
    for scans in one_sighting.placements.iter_mut().skip(1) {
        scans.retain(|scan| scan["sensor_id"] != "lrf-c");
    }
    let (status, problem) = s
        .post(&path, Some(ADMIN), body(&one_sighting, &[], true))
        .await;
    assert_eq!(status, 422, "{problem}");
    assert_eq!(pointers(&problem), vec!["/placements"], "{problem}");
    let detail = problem["errors"][0]["detail"].as_str().unwrap_or("");
    assert!(
        detail.contains("lrf-c") && detail.contains("1 placement"),
        "{detail}"
    );

    // Every placement at one spot: degenerate, and the text names sensors by id.
    let one_spot = record(&[Point2::new(3.4, 3.6); 3], 3, 14);
    let (status, problem) = s.post(&path, Some(ADMIN), body(&one_spot, &[], true)).await;
    assert_eq!(status, 422, "{problem}");
    assert_eq!(pointers(&problem), vec!["/placements"], "{problem}");
    let detail = problem["detail"].as_str().unwrap_or("");
    assert!(
        detail.contains("degenerate") && detail.contains("lrf-") && !detail.contains("sensor 0"),
        "{detail}"
    );

    // Nothing was stored or moved.
    assert_eq!(
        s.get(&path, Some(ADMIN)).await.1,
        json!({"calibrations": []})
    );
    assert_eq!(sensor_poses(&s, &room_id).await, before);
}

#[tokio::test]
async fn malformed_scans_are_refused_with_pointers() {
    let (_dir, db) = temp_db();
    let s = Server::start(&db, &[]);
    let room_id = s.room_with_sensors(&WRONG_POSES).await;
    let path = format!("/api/v1/rooms/{room_id}/calibrations");
    let recording = record(&spots(), 3, 15);
    let good = body(&recording, &[], false);

    // An unknown sensor, a wrong beam count, a range beyond f32 and a bad position, at once.
    let mut bad = good.clone();
    bad["background"][3]["sensor_id"] = json!("lrf-z");
    bad["placements"][1]["scans"][2]["ranges"] = json!([1.0, 2.0, 3.0]);
    bad["placements"][2]["scans"][0]["ranges"][17] = json!(1e39);
    bad["placements"][4]["position"] = json!({"x": 1e300, "y": 0.0});
    let (status, problem) = s.post(&path, Some(ADMIN), bad).await;
    assert_eq!(status, 422, "{problem}");
    assert_eq!(
        pointers(&problem),
        vec![
            "/background/3/sensor_id",
            "/placements/1/scans/2/ranges",
            "/placements/2/scans/0/ranges/17",
            "/placements/4/position/x",
        ],
        "{problem}"
    );

    // Too few placements; a bad setting points at its field; unknown fields are refused.
    let mut one = good.clone();
    one["placements"] = json!([good["placements"][0]]);
    let (status, problem) = s.post(&path, Some(ADMIN), one).await;
    assert_eq!(status, 422, "{problem}");
    assert_eq!(pointers(&problem), vec!["/placements"]);
    let mut tuned = good.clone();
    tuned["settings"] = json!({"rod_radius_m": -0.008});
    let (status, problem) = s.post(&path, Some(ADMIN), tuned).await;
    assert_eq!(status, 422, "{problem}");
    assert_eq!(pointers(&problem), vec!["/settings/rod_radius_m"]);
    let mut extra = good.clone();
    extra["background"][0]["stamp"] = json!(1.0);
    assert_eq!(s.post(&path, Some(ADMIN), extra).await.0, 422);

    // NaN is not JSON: 400; a body that is not declared JSON: 415.
    let text = serde_json::to_string(&good).expect("serialises");
    let nan = text.replacen("\"ranges\":[", "\"ranges\":[NaN,", 1);
    let resp = s
        .client
        .post(s.url(&path))
        .bearer_auth(ADMIN)
        .header("content-type", "application/json")
        .body(nan)
        .send()
        .await
        .expect("sent");
    assert_eq!(resp.status(), 400);
    assert_eq!(resp.headers()["content-type"], "application/problem+json");
    let resp = s
        .client
        .post(s.url(&path))
        .bearer_auth(ADMIN)
        .header("content-type", "text/plain")
        .body(text)
        .send()
        .await
        .expect("sent");
    assert_eq!(resp.status(), 415);

    // The good body still works after all that.
    assert_eq!(s.post(&path, Some(ADMIN), good).await.0, 201);
}

#[tokio::test]
async fn calibration_needs_the_admin_token_and_an_existing_room() {
    let (_dir, db) = temp_db();
    let s = Server::start(&db, &[]);
    let room_id = s.room_with_sensors(&WRONG_POSES).await;
    let path = format!("/api/v1/rooms/{room_id}/calibrations");
    let small = json!({"background": [], "placements": [], "apply": true});
    assert_eq!(s.post(&path, None, small.clone()).await.0, 401);
    assert_eq!(s.post(&path, Some("nope"), small.clone()).await.0, 401);
    assert_eq!(s.get(&path, None).await.0, 401);
    let read = s.token("read", &room_id).await;
    let ingest = s.token("ingest", &room_id).await;
    let (status, problem) = s.post(&path, Some(&read), small.clone()).await;
    assert_eq!(status, 403, "{problem}");
    assert_eq!(s.post(&path, Some(&ingest), small.clone()).await.0, 403);
    assert_eq!(s.get(&path, Some(&ingest)).await.0, 403);
    let (_, other) = s
        .post(
            "/api/v1/rooms",
            Some(ADMIN),
            json!({"name": "other", "width_m": 3.0, "depth_m": 3.0}),
        )
        .await;
    let other_id = other["id"].as_str().expect("id");
    assert_eq!(
        s.get(
            &format!("/api/v1/rooms/{other_id}/calibrations"),
            Some(&read)
        )
        .await
        .0,
        403
    );
    let missing = "/api/v1/rooms/room_missing/calibrations";
    assert_eq!(s.post(missing, Some(ADMIN), small).await.0, 404);
    assert_eq!(s.get(missing, Some(ADMIN)).await.0, 404);
    assert_eq!(
        s.get(&path, Some(&read)).await.1,
        json!({"calibrations": []})
    );
}

/// The paper's sensors: `lrf-a` at its true pose (the scene's gauge), the others
/// registered 6–8 cm and 2.3–2.6° off.
const NEAR_POSES: [(&str, f64, f64, f64); 3] = [
    ("lrf-a", 0.25, 0.25, std::f64::consts::FRAC_PI_4),
    ("lrf-b", 6.49, 0.31, 2.401_194_490_192_345),
    ("lrf-c", 3.46, 4.90, -1.610_796_326_794_896_6),
];

#[tokio::test]
async fn scene_calibration_finds_the_poses_from_the_empty_room_alone() {
    let (_dir, db) = temp_db();
    let s = Server::start(&db, &[]);
    let room_id = s.room_with_sensors(&NEAR_POSES).await;
    let path = format!("/api/v1/rooms/{room_id}/calibrations");
    let empty_room = record(&[], 10, 21);
    let request = json!({"method": "scene", "background": empty_room.background, "apply": true});
    let (status, applied) = s.post(&path, Some(ADMIN), request).await;
    assert_eq!(status, 201, "{applied}");
    assert_eq!(applied["inputs"]["method"], "scene");
    assert_eq!(applied["inputs"]["frame"], "room");
    assert_eq!(applied["placements"], json!([]));
    for sensor in paper_sensors() {
        let pose = &applied["poses"][&sensor.id];
        let (dp, da) = pose_error(pose, &sensor.room_from_sensor);
        println!(
            "scene: {}: position error {:.2} mm, angle error {:.4}°, residual {:.2} mm, pairs {}",
            sensor.id,
            dp * 1e3,
            da,
            number(&pose["residual_m"]) * 1e3,
            pose["scene_pairs"]
        );
        assert!(dp < 0.01, "{} position error {dp} m", sensor.id);
        assert!(da < 0.2, "{} angle error {da}°", sensor.id);
        assert_eq!(pose["placements_seen"], 0);
        assert!(pose["scene_pairs"].as_u64().unwrap_or(0) >= 100, "{pose}");
    }
    let registered = sensor_poses(&s, &room_id).await;
    for sensor in paper_sensors() {
        assert_eq!(
            registered[&sensor.id]["x"],
            applied["poses"][&sensor.id]["x"]
        );
    }

    // Placements with method scene are a mistake in the request.
    let with_rod = record(&spots()[..2], 2, 22);
    let mut request = body(&with_rod, &[], false);
    request["method"] = json!("scene");
    let (status, problem) = s.post(&path, Some(ADMIN), request).await;
    assert_eq!(status, 422, "{problem}");
    assert_eq!(pointers(&problem), vec!["/placements"], "{problem}");
}

#[tokio::test]
async fn combined_calibration_refines_the_rod_poses_with_the_scene() {
    let (_dir, db) = temp_db();
    let s = Server::start(&db, &[]);
    let room_id = s.room_with_sensors(&WRONG_POSES).await;
    let path = format!("/api/v1/rooms/{room_id}/calibrations");
    let spots = spots();
    let recording = record(&spots, 10, 23);
    let known: Vec<Option<Point2<f64>>> = spots.iter().copied().map(Some).collect();
    let mut request = body(&recording, &known, false);
    request["method"] = json!("combined");
    let (status, combined) = s.post(&path, Some(ADMIN), request).await;
    assert_eq!(status, 201, "{combined}");
    assert_eq!(combined["inputs"]["method"], "combined");
    assert_eq!(combined["inputs"]["frame"], "room");
    assert_poses_within_bars("combined", &combined["poses"], &Isometry2::identity());
    for sensor in paper_sensors() {
        assert!(
            combined["poses"][&sensor.id]["scene_pairs"]
                .as_u64()
                .unwrap_or(0)
                >= 100
        );
    }
    // A rod calibration (the default method) says so and has no scene pairs.
    let (status, rod) = s
        .post(&path, Some(ADMIN), body(&recording, &known, false))
        .await;
    assert_eq!(status, 201, "{rod}");
    assert_eq!(rod["inputs"]["method"], "rod");
    assert!(rod["poses"]["lrf-a"].get("scene_pairs").is_none(), "{rod}");
}

#[tokio::test]
async fn a_scene_that_cannot_constrain_a_pose_is_422_pointing_at_the_sensor() {
    let (_dir, db) = temp_db();
    let s = Server::start(&db, &[]);
    // lrf-c registered far outside the room: its view overlaps nobody's.
    let mut poses = NEAR_POSES;
    poses[2] = ("lrf-c", 30.0, 30.0, 0.0);
    let room_id = s.room_with_sensors(&poses).await;
    let path = format!("/api/v1/rooms/{room_id}/calibrations");
    let before = sensor_poses(&s, &room_id).await;
    let empty_room = record(&[], 4, 24);
    let request = json!({"method": "scene", "background": empty_room.background, "apply": true});
    let (status, problem) = s.post(&path, Some(ADMIN), request).await;
    assert_eq!(status, 422, "{problem}");
    // Background scans go a, b, c per sweep: lrf-c's first is number 2.
    assert_eq!(pointers(&problem), vec!["/background/2"], "{problem}");
    let detail = problem["detail"].as_str().unwrap_or("");
    assert!(
        detail.contains("lrf-c") && detail.contains("overlap"),
        "{detail}"
    );
    assert_eq!(
        s.get(&path, Some(ADMIN)).await.1,
        json!({"calibrations": []})
    );
    assert_eq!(sensor_poses(&s, &room_id).await, before);
}
