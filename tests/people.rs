//! People localization end to end: a simulated gateway posts through the REST API,
//! and the stored tracks match the simulator's ground truth — also across a crash.

use crate::common;

use common::{ADMIN, Server, temp_db};
use lidarspace::gateway;
use lidarspace_core::sim::{Simulator, scenarios};
use serde_json::json;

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

#[tokio::test]
async fn one_walker_is_tracked_within_centimetres() {
    let (_dir, db) = temp_db();
    let s = Server::start(&db, &[]);
    let mut scenario = scenarios::line();
    scenario.duration_s = 8.0;
    let room_id = s.scenario_room(&scenario).await;
    let (_, session) = s
        .post(
            &format!("/api/v1/rooms/{room_id}/sessions"),
            Some(ADMIN),
            json!({}),
        )
        .await;
    let session_id = session["id"].as_str().expect("session").to_string();
    post_all(
        &s,
        &session_id,
        &gateway::batches(scenario.clone(), 7, 4, 0.0),
    )
    .await;
    let (status, closed) = s
        .post(
            &format!("/api/v1/sessions/{session_id}/close"),
            Some(ADMIN),
            json!({}),
        )
        .await;
    assert_eq!(status, 200);
    assert_eq!(closed["scans_processed"], closed["scans_accepted"]);

    let points = s.track_points(&session_id, 97).await;
    assert!(points.len() > 200, "only {} points", points.len());
    let ids: std::collections::BTreeSet<u64> = points.iter().map(|p| p.0).collect();
    assert_eq!(ids.len(), 1, "one person, one track: {ids:?}");
    let sim = Simulator::new(scenario, 7);
    let errors: Vec<f64> = points
        .iter()
        .filter_map(|(_, t, x, y)| {
            sim.truth_at(*t)
                .first()
                .map(|c| ((c.x - x).powi(2) + (c.y - y).powi(2)).sqrt())
        })
        .collect();
    let mean = errors.iter().sum::<f64>() / errors.len() as f64;
    assert!(mean < 0.04, "mean error {:.1} cm", mean * 100.0);

    let (_, people) = s
        .get(
            &format!("/api/v1/sessions/{session_id}/people"),
            Some(ADMIN),
        )
        .await;
    assert_eq!(
        people["people"].as_array().map(Vec::len),
        Some(1),
        "{people}"
    );
    // CSV export has the same points.
    let csv = s
        .client
        .get(s.url(&format!("/api/v1/sessions/{session_id}/tracks")))
        .bearer_auth(ADMIN)
        .header("accept", "text/csv")
        .send()
        .await
        .expect("csv")
        .text()
        .await
        .expect("text");
    assert_eq!(csv.lines().next(), Some("track_id,t,x,y"));
    assert_eq!(csv.lines().count(), points.len() + 1);
}

#[tokio::test]
async fn a_crash_mid_session_changes_nothing_in_the_results() {
    let mut scenario = scenarios::face_to_face();
    scenario.duration_s = 6.0;
    let batches = gateway::batches(scenario.clone(), 3, 4, 0.0);

    // Uninterrupted run.
    let (_dir_a, db_a) = temp_db();
    let a = Server::start(&db_a, &[]);
    let room_a = a.scenario_room(&scenario).await;
    let (_, sa) = a
        .post(
            &format!("/api/v1/rooms/{room_a}/sessions"),
            Some(ADMIN),
            json!({}),
        )
        .await;
    let sa = sa["id"].as_str().expect("id").to_string();
    post_all(&a, &sa, &batches).await;
    a.post(
        &format!("/api/v1/sessions/{sa}/close"),
        Some(ADMIN),
        json!({}),
    )
    .await;
    let expected = a.track_points(&sa, 10_000).await;
    assert!(!expected.is_empty());

    // Killed twice with SIGKILL; the gateway resends the batch it was sending (dedupe makes that safe).
    let (_dir_b, db_b) = temp_db();
    let mut b = Server::start(&db_b, &[]);
    let room_b = b.scenario_room(&scenario).await;
    let (_, sb) = b
        .post(
            &format!("/api/v1/rooms/{room_b}/sessions"),
            Some(ADMIN),
            json!({}),
        )
        .await;
    let sb = sb["id"].as_str().expect("id").to_string();
    let kills = [batches.len() / 3, 2 * batches.len() / 3];
    for (i, batch) in batches.iter().enumerate() {
        if kills.contains(&i) {
            b.kill();
            b = Server::start(&db_b, &[]);
            // Resend the two batches before the crash too: duplicates, not double-processing.
            for earlier in &batches[i.saturating_sub(2)..i] {
                let (status, _) = b
                    .post(
                        &format!("/api/v1/sessions/{sb}/scans"),
                        Some(ADMIN),
                        earlier.body.clone(),
                    )
                    .await;
                assert_eq!(status, 202);
            }
        }
        let (status, ack) = b
            .post(
                &format!("/api/v1/sessions/{sb}/scans"),
                Some(ADMIN),
                batch.body.clone(),
            )
            .await;
        assert_eq!(status, 202, "{ack}");
    }
    let (_, closed) = b
        .post(
            &format!("/api/v1/sessions/{sb}/close"),
            Some(ADMIN),
            json!({}),
        )
        .await;
    let total: usize = batches
        .iter()
        .map(|b| b.body["scans"].as_array().map_or(0, Vec::len))
        .sum();
    assert_eq!(closed["scans_processed"], json!(total), "{closed}");
    let got = b.track_points(&sb, 10_000).await;
    assert_eq!(got.len(), expected.len());
    assert!(got == expected, "tracks differ after crashes");
    b.kill();
    let store = lidarspace::store::Store::open(&format!("sqlite://{}", db_b.display()))
        .await
        .expect("the database opens");
    assert_eq!(
        store.integrity_check().await.expect("integrity check runs"),
        "ok"
    );
}
