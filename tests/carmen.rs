//! The Intel Research Lab log replayed through the CLI and the REST API gives an accurate line map;
//! `lidarspace import carmen` (replay into a new room and session) still works.

use crate::common;

use common::{ADMIN, Server};
use lidarspace_core::carmen;
use lidarspace_core::mapping::Segment;
use lidarspace_core::mapping::quality::{length_coverage, point_coverage};
use lidarspace_core::sensor::point_in_sensor;
use serde_json::json;

const INTEL: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../../shared/datasets/intel-corrected.log"
);

#[tokio::test]
async fn intel_log_replays_and_maps_within_5_cm() {
    let dir = tempfile::tempdir().expect("temp dir");
    let s = Server::start(&dir.path().join("db.sqlite"), &[]);
    let (status, room) = s
        .post(
            "/api/v1/rooms",
            Some(ADMIN),
            json!({"name": "intel", "width_m": 40.0, "depth_m": 40.0}),
        )
        .await;
    assert_eq!(status, 201, "{room}");
    let room_id = room["id"].as_str().expect("room id");
    // `replay` registers the CARMEN laser in the room and posts into the room's open session.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_lidarspace"))
        .args([
            "replay", INTEL, "--quiet", "--speed", "max", "--batch", "40", "--server", &s.base,
            "--token", ADMIN, "--room", room_id,
        ])
        .output()
        .expect("the replay runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let session_id = stdout
        .split_whitespace()
        .skip_while(|w| *w != "session")
        .nth(1)
        .expect("session id")
        .trim_end_matches(':')
        .to_string();
    let (status, closed) = s
        .post(
            &format!("/api/v1/sessions/{session_id}/close"),
            Some(ADMIN),
            json!({}),
        )
        .await;
    assert_eq!(status, 200, "{closed}");
    assert!(
        stdout.contains(&format!("{} accepted", closed["scans_accepted"])),
        "{stdout}"
    );

    let (status, map) = s
        .get(&format!("/api/v1/sessions/{session_id}/map"), Some(ADMIN))
        .await;
    assert_eq!(status, 200);
    let segments: Vec<Segment> = serde_json::from_value(map["segments"].clone()).expect("segments");
    let text = std::fs::read_to_string(INTEL).expect("the Intel log is in ../shared/datasets");
    let log = carmen::parse_str(&text).expect("parses");
    let end_points: Vec<_> = log
        .scans
        .iter()
        .flat_map(|scan| {
            let pose = scan.room_from_sensor();
            let model = log.model.clone();
            scan.ranges
                .iter()
                .enumerate()
                .filter(|(_, r)| r.is_finite() && **r < 20.0)
                .map(move |(i, r)| pose * point_in_sensor(&model, i, *r as f64))
                .collect::<Vec<_>>()
        })
        .collect();
    let points_near = point_coverage(&end_points, &segments, 0.05);
    let length_near = length_coverage(&segments, &end_points, 0.05);
    println!(
        "intel via the API: {} segments, {:.2} % of end points and {:.2} % of segment length within 5 cm",
        segments.len(),
        points_near * 100.0,
        length_near * 100.0
    );
    assert!(points_near >= 0.95, "{points_near}");
    assert!(length_near >= 0.95, "{length_near}");
    let (_, kmeans) = s
        .get(
            &format!("/api/v1/sessions/{session_id}/map?method=kmeans&k=300"),
            Some(ADMIN),
        )
        .await;
    assert!(kmeans["segments"].as_array().is_some_and(|g| g.len() > 100));
}

#[tokio::test]
async fn import_carmen_makes_a_room_and_a_closed_session() {
    let dir = tempfile::tempdir().expect("temp dir");
    let s = Server::start(&dir.path().join("db.sqlite"), &[]);
    // The first 300 lines of the log keep this quick.
    let text = std::fs::read_to_string(INTEL).expect("the Intel log is in ../shared/datasets");
    let head: String = text.lines().take(300).flat_map(|l| [l, "\n"]).collect();
    let log = dir.path().join("intel-head.log");
    std::fs::write(&log, &head).expect("written");
    let expected = carmen::parse_str(&head).expect("parses").scans.len();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_lidarspace"))
        .args(["import", "carmen"])
        .arg(&log)
        .args(["--quiet", "--server", &s.base, "--token", ADMIN])
        .output()
        .expect("the importer runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.starts_with(&format!(
            "imported {expected} scans ({expected} accepted, 0 late)"
        )),
        "{stdout}"
    );
    let session_id = stdout
        .split_whitespace()
        .skip_while(|w| *w != "session")
        .nth(1)
        .expect("session id")
        .trim_end_matches(';')
        .to_string();
    let (status, session) = s
        .get(&format!("/api/v1/sessions/{session_id}"), Some(ADMIN))
        .await;
    assert_eq!(status, 200);
    assert_eq!(session["state"], "closed");
    assert_eq!(session["scans_processed"], json!(expected));
}
