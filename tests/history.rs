//! History queries: room track cursors stay correct while a gateway keeps
//! posting, a CSV export of a million points streams with flat server memory,
//! and the per-session summary adds up.

use crate::common;
use crate::on_both_backends;

use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use common::{ADMIN, Backend, Server, TestDb, temp_db};
use lidarspace::gateway;
use lidarspace_core::sim::scenarios;
use serde_json::{Value, json};

/// A point as (t, session_id, track_id, x, y) with the floats as bits, in the API's order.
type Key = (u64, String, u64, u64, u64);

fn page_points(page: &Value) -> Vec<Key> {
    let mut out = Vec::new();
    for track in page["tracks"].as_array().expect("tracks") {
        let id = track["track_id"].as_u64().expect("id");
        let session = track["session_id"].as_str().expect("session").to_string();
        for p in track["points"].as_array().expect("points") {
            let f = |k: &str| p[k].as_f64().expect("number").to_bits();
            out.push((f("t"), session.clone(), id, f("x"), f("y")));
        }
    }
    out
}

fn sort_points(points: &mut [Key]) {
    points.sort_by(|a, b| {
        f64::from_bits(a.0)
            .total_cmp(&f64::from_bits(b.0))
            .then(a.1.cmp(&b.1))
            .then(a.2.cmp(&b.2))
    });
}

/// One pass over the room's tracks with small pages, following the cursor until it is null.
async fn pass(s: &Server, room_id: &str, token: &str, limit: usize) -> (Vec<Key>, usize) {
    let mut points = Vec::new();
    let mut cursor: Option<String> = None;
    let mut pages = 0;
    loop {
        let mut path = format!("/api/v1/rooms/{room_id}/tracks?limit={limit}");
        if let Some(c) = &cursor {
            path.push_str(&format!("&cursor={c}"));
        }
        let (status, page) = s.get(&path, Some(token)).await;
        assert_eq!(status, 200, "{page}");
        pages += 1;
        points.extend(page_points(&page));
        match page["next_cursor"].as_str() {
            Some(c) => cursor = Some(c.to_string()),
            None => break,
        }
    }
    (points, pages)
}

#[tokio::test]
async fn room_track_cursor_misses_and_repeats_nothing_under_concurrent_ingest() {
    let (_dir, db) = temp_db();
    // The pager makes hundreds of requests a second: no per-token rate limit here.
    let s = Arc::new(Server::start(&db, &["--rate-limit", "0"]));
    let mut scenario = scenarios::three_rectangles();
    scenario.duration_s = 7.0;
    let room_id = s.scenario_room(&scenario).await;
    let ingest = s.token("ingest", &room_id).await;
    let read = s.token("read", &room_id).await;
    let batches = gateway::batches(scenario, 9, 4, 0.0);

    let done = Arc::new(AtomicBool::new(false));
    let gateway_task = {
        let (s, done, room_id) = (s.clone(), done.clone(), room_id.clone());
        tokio::spawn(async move {
            let mut session_id = String::new();
            for b in &batches {
                let (status, ack) = s
                    .post(
                        &format!("/api/v1/rooms/{room_id}/scans"),
                        Some(&ingest),
                        b.body.clone(),
                    )
                    .await;
                assert_eq!(status, 202, "{ack}");
                session_id = ack["session_id"].as_str().expect("session").to_string();
                // A gateway's pace, a few times faster than real time.
                tokio::time::sleep(Duration::from_millis(8)).await;
            }
            s.wait_processed(&session_id).await;
            done.store(true, Ordering::Release);
            session_id
        })
    };

    // Passes while points keep arriving; each must be exactly a prefix of the final history.
    let mut passes = Vec::new();
    let mut pages_total = 0;
    while !done.load(Ordering::Acquire) {
        let (points, pages) = pass(&s, &room_id, &read, 7).await;
        pages_total += pages;
        passes.push(points);
    }
    let session_id = gateway_task.await.expect("the gateway finishes");
    s.post(
        &format!("/api/v1/sessions/{session_id}/close"),
        Some(ADMIN),
        json!({}),
    )
    .await;
    // Pages group their points by track, so compare in the API's (t, session, track) order.
    let (mut full, _) = pass(&s, &room_id, &read, 100_000).await;
    sort_points(&mut full);
    assert!(full.len() > 500, "only {} points", full.len());
    let growing = passes.iter().filter(|p| !p.is_empty()).count();
    assert!(
        growing >= 3 && pages_total > 50,
        "the passes did not overlap the ingest ({growing} non-empty passes, {pages_total} pages)"
    );
    for (i, points) in passes.iter().enumerate() {
        let mut sorted = points.clone();
        sort_points(&mut sorted);
        sorted.dedup();
        assert_eq!(sorted.len(), points.len(), "pass {i} repeated points");
        assert!(
            full[..points.len()] == sorted[..],
            "pass {i} ({} points) is not a prefix of the final history: a point was missed",
            points.len()
        );
    }
    let longest = passes.iter().map(Vec::len).max().unwrap_or(0);
    println!(
        "{} passes, {pages_total} pages of 7 during ingest; longest pass {longest} of {} points",
        passes.len(),
        full.len()
    );
}

fn vm_rss_kib(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    status
        .lines()
        .find(|l| l.starts_with("VmRSS:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()
}

#[tokio::test]
async fn a_csv_export_of_a_million_points_streams_with_flat_memory() {
    const POINTS: i64 = 1_000_000;
    const TRACKS: i64 = 4;
    let (_dir, db) = temp_db();
    let s = Server::start(&db, &[]);
    let room_id = s.room_with_sensors(&[("lrf-a", 0.0, 0.0, 0.0)]).await;
    let (_, session) = s
        .post(
            &format!("/api/v1/rooms/{room_id}/sessions"),
            Some(ADMIN),
            json!({}),
        )
        .await;
    let session_id = session["id"].as_str().expect("session").to_string();
    s.post(
        &format!("/api/v1/sessions/{session_id}/close"),
        Some(ADMIN),
        json!({}),
    )
    .await;

    // Fixture: a 2.9-hour session of four people at 25 Hz, written with SQL.
    let seeded = Instant::now();
    let pool = sqlx::SqlitePool::connect(&format!("sqlite://{}", db.display()))
        .await
        .expect("the test opens the database");
    sqlx::query(
        "INSERT INTO track_points (session_id, t, track_id, x, y) \
         WITH RECURSIVE n(i) AS (SELECT 0 UNION ALL SELECT i + 1 FROM n WHERE i < ? - 1) \
         SELECT ?, 1700000000.0 + (i / ?) * 0.04, i % ?, 1.0 + (i % 977) * 0.005, 2.0 + (i % 613) * 0.007 FROM n",
    )
    .bind(POINTS)
    .bind(&session_id)
    .bind(TRACKS)
    .bind(TRACKS)
    .execute(&pool)
    .await
    .expect("points are seeded");
    for track in 0..TRACKS {
        sqlx::query(
            "INSERT INTO tracks (session_id, track_id, first_seen, last_seen) VALUES (?, ?, ?, ?)",
        )
        .bind(&session_id)
        .bind(track)
        .bind(1700000000.0)
        .bind(1700000000.0 + (POINTS / TRACKS) as f64 * 0.04)
        .execute(&pool)
        .await
        .expect("tracks are seeded");
    }
    pool.close().await;
    let seeded = seeded.elapsed();

    let csv = export_with_rss(
        &s,
        &format!("/api/v1/sessions/{session_id}/tracks"),
        "text/csv",
    )
    .await;
    println!(
        "CSV export of {POINTS} points (session): {} bytes in {:?} (seeded in {seeded:?}); \
         server VmRSS {:.1} MiB before, peak growth {:.1} MiB",
        csv.bytes, csv.took, csv.before_mib, csv.growth_mib
    );
    assert!(String::from_utf8_lossy(&csv.first).starts_with("track_id,t,x,y\n"));
    assert_eq!(
        csv.lines,
        POINTS as u64 + 1,
        "header plus one row per point"
    );
    assert!(
        // 48 MiB: 36 MiB was seen after 16 KiB pages and the webhook, MQTT and retention
        // tasks' connections joined (a million points are 32 MB of CSV; still no copy of it).
        csv.growth_mib < 48.0,
        "server memory grew {:.1} MiB",
        csv.growth_mib
    );
    let ndjson = export_with_rss(
        &s,
        &format!("/api/v1/rooms/{room_id}/tracks"),
        "application/x-ndjson",
    )
    .await;
    println!(
        "NDJSON export of {POINTS} points (room): {} bytes in {:?}; peak growth {:.1} MiB",
        ndjson.bytes, ndjson.took, ndjson.growth_mib
    );
    assert!(String::from_utf8_lossy(&ndjson.first).starts_with("{\"track_id\":0,"));
    assert_eq!(ndjson.lines, POINTS as u64, "one line per point");
    assert!(
        ndjson.growth_mib < 32.0,
        "server memory grew {:.1} MiB",
        ndjson.growth_mib
    );
}

struct Export {
    lines: u64,
    bytes: u64,
    first: Vec<u8>,
    took: Duration,
    before_mib: f64,
    growth_mib: f64,
}

/// Downloads an export chunk by chunk while sampling the server's VmRSS every 5 ms.
async fn export_with_rss(s: &Server, path: &str, accept: &str) -> Export {
    let pid = s.child.id();
    let before = vm_rss_kib(pid).expect("the server's VmRSS is readable");
    let peak = Arc::new(AtomicU64::new(before));
    let sampling = Arc::new(AtomicBool::new(true));
    let sampler = {
        let (peak, sampling) = (peak.clone(), sampling.clone());
        std::thread::spawn(move || {
            while sampling.load(Ordering::Acquire) {
                if let Some(rss) = vm_rss_kib(pid) {
                    peak.fetch_max(rss, Ordering::AcqRel);
                }
                std::thread::sleep(Duration::from_millis(5));
            }
        })
    };
    let started = Instant::now();
    let mut resp = s
        .client
        .get(s.url(path))
        .bearer_auth(ADMIN)
        .header("accept", accept)
        .timeout(Duration::from_secs(300))
        .send()
        .await
        .expect("the export starts");
    assert_eq!(resp.status(), 200);
    let (mut lines, mut bytes, mut first) = (0u64, 0u64, Vec::new());
    while let Some(chunk) = resp.chunk().await.expect("the export streams") {
        if first.len() < 64 {
            first.extend_from_slice(&chunk[..chunk.len().min(64)]);
        }
        lines += chunk.iter().filter(|b| **b == b'\n').count() as u64;
        bytes += chunk.len() as u64;
    }
    let took = started.elapsed();
    sampling.store(false, Ordering::Release);
    sampler.join().expect("the sampler stops");
    Export {
        lines,
        bytes,
        first,
        took,
        before_mib: before as f64 / 1024.0,
        growth_mib: (peak.load(Ordering::Acquire).saturating_sub(before)) as f64 / 1024.0,
    }
}

#[tokio::test]
async fn the_session_summary_counts_people_and_their_walk() {
    let (_dir, db) = temp_db();
    let s = Server::start(&db, &[]);
    let mut scenario = scenarios::face_to_face();
    scenario.duration_s = 6.0;
    let room_id = s.scenario_room(&scenario).await;
    let (_, session) = s
        .post(
            &format!("/api/v1/rooms/{room_id}/sessions"),
            Some(ADMIN),
            json!({}),
        )
        .await;
    let session_id = session["id"].as_str().expect("session").to_string();
    for b in gateway::batches(scenario, 4, 4, 0.0) {
        let (status, _) = s
            .post(
                &format!("/api/v1/sessions/{session_id}/scans"),
                Some(ADMIN),
                b.body,
            )
            .await;
        assert_eq!(status, 202);
    }
    s.post(
        &format!("/api/v1/sessions/{session_id}/close"),
        Some(ADMIN),
        json!({}),
    )
    .await;
    let (status, summary) = s
        .get(
            &format!("/api/v1/sessions/{session_id}/summary"),
            Some(ADMIN),
        )
        .await;
    assert_eq!(status, 200, "{summary}");
    let (_, page) = s
        .get(
            &format!("/api/v1/sessions/{session_id}/tracks?limit=100000"),
            Some(ADMIN),
        )
        .await;

    // Distance and time per track agree with the stored points.
    let mut by_track: HashMap<u64, Vec<(f64, f64, f64)>> = HashMap::new();
    for track in page["tracks"].as_array().expect("tracks") {
        let id = track["track_id"].as_u64().expect("id");
        for p in track["points"].as_array().expect("points") {
            let f = |k: &str| p[k].as_f64().expect("number");
            by_track
                .entry(id)
                .or_default()
                .push((f("t"), f("x"), f("y")));
        }
    }
    let tracks = summary["tracks"].as_array().expect("tracks");
    assert_eq!(tracks.len(), by_track.len());
    assert_eq!(summary["tracks_total"], json!(by_track.len()));
    assert!(by_track.len() >= 2, "two people walk: {summary}");
    let mut total = 0.0;
    for t in tracks {
        let id = t["track_id"].as_u64().expect("id");
        let points = &by_track[&id];
        let walked: f64 = points
            .windows(2)
            .map(|w| (w[1].1 - w[0].1).hypot(w[1].2 - w[0].2))
            .sum();
        let f = |k: &str| t[k].as_f64().expect("number");
        assert!((f("distance_m") - walked).abs() < 1e-9, "{t} vs {walked}");
        assert_eq!(t["points"], json!(points.len()));
        assert_eq!(f("first_seen"), points[0].0);
        assert_eq!(f("last_seen"), points[points.len() - 1].0);
        assert!((f("time_in_room_s") - (f("last_seen") - f("first_seen"))).abs() < 1e-9);
        total += walked;
    }
    assert!((summary["distance_m"].as_f64().expect("distance") - total).abs() < 1e-6);

    // Both walkers move at 1 m/s: the longest track walked about its time in the room.
    let longest = tracks
        .iter()
        .max_by(|a, b| {
            let time = |v: &Value| v["time_in_room_s"].as_f64().unwrap_or(0.0);
            time(a).total_cmp(&time(b))
        })
        .expect("a track");
    let (time, distance) = (
        longest["time_in_room_s"].as_f64().expect("time"),
        longest["distance_m"].as_f64().expect("distance"),
    );
    assert!(time > 3.0, "{longest}");
    assert!(
        distance > 0.85 * time && distance < 1.4 * time,
        "walked {distance:.2} m in {time:.2} s at 1 m/s"
    );

    // The count over time: steps up and down between 0 and the peak, ending at 0.
    let series = summary["people_count"].as_array().expect("series");
    assert!(!series.is_empty());
    assert_eq!(series.last().map(|c| c["count"].clone()), Some(json!(0)));
    assert_eq!(summary["peak_count"], json!(2), "{summary}");
    let times: Vec<f64> = series.iter().map(|c| c["t"].as_f64().expect("t")).collect();
    assert!(times.windows(2).all(|w| w[0] < w[1]), "{times:?}");
    assert_eq!(times[0], summary["first_seen"].as_f64().expect("first"));
    assert_eq!(
        times[times.len() - 1],
        summary["last_seen"].as_f64().expect("last")
    );

    // A read token of another room may not read it.
    let other = s.room_with_sensors(&[]).await;
    let token = s.token("read", &other).await;
    let (status, _) = s
        .get(
            &format!("/api/v1/sessions/{session_id}/summary"),
            Some(&token),
        )
        .await;
    assert_eq!(status, 403);
}

/// Posts a scenario's scans into a new session of a new room; returns (room, session).
async fn recorded_session(s: &Server, seconds: f64) -> (String, String) {
    let mut scenario = scenarios::face_to_face();
    scenario.duration_s = seconds;
    let room_id = s.scenario_room(&scenario).await;
    let session_id = s.open_session(&room_id).await;
    for b in gateway::batches(scenario, 4, 4, 0.0) {
        let (status, body) = s
            .post(
                &format!("/api/v1/sessions/{session_id}/scans"),
                Some(ADMIN),
                b.body,
            )
            .await;
        assert_eq!(status, 202, "{body}");
    }
    s.wait_processed(&session_id).await;
    (room_id, session_id)
}

on_both_backends!(
    #[tokio::test]
    track_retention_prunes_closed_sessions_points_and_keeps_their_summary
);
async fn track_retention_prunes_closed_sessions_points_and_keeps_their_summary(backend: Backend) {
    let db = TestDb::new(backend);
    let s = Server::start_on(
        &db,
        &[
            "--track-retention",
            "3s",
            "--journal-prune-interval",
            "200ms",
        ],
    );
    let (closed_room, closed) = recorded_session(&s, 6.0).await;
    let (_, open) = recorded_session(&s, 3.0).await;
    let (status, _) = s
        .post(
            &format!("/api/v1/sessions/{closed}/close"),
            Some(ADMIN),
            json!({}),
        )
        .await;
    assert_eq!(status, 200);
    let (status, before) = s
        .get(&format!("/api/v1/sessions/{closed}/summary"), Some(ADMIN))
        .await;
    assert_eq!(status, 200, "{before}");
    let points: u64 = before["tracks"]
        .as_array()
        .expect("tracks")
        .iter()
        .map(|t| t["points"].as_u64().expect("points"))
        .sum();
    assert!(points > 100, "the walkers left points: {before}");
    let (status, _) = s
        .get(&format!("/api/v1/sessions/{closed}/tracks"), Some(ADMIN))
        .await;
    assert_eq!(status, 200, "kept while younger than the retention");

    // Pruned once closed for longer than the retention (wall clock).
    let deadline = Instant::now() + Duration::from_secs(30);
    let gone = loop {
        let (status, body) = s
            .get(&format!("/api/v1/sessions/{closed}/tracks"), Some(ADMIN))
            .await;
        if status == 410 {
            break body;
        }
        assert_eq!(status, 200, "{body}");
        assert!(Instant::now() < deadline, "points never pruned");
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    assert_eq!(gone["status"], json!(410));
    assert!(
        gone["detail"].as_str().unwrap_or("").contains("summary"),
        "{gone}"
    );
    // Every point went, in batches, and is counted.
    let deadline = Instant::now() + Duration::from_secs(30);
    while s.metric("lidarspace_track_points_pruned_total").await < points as f64 {
        assert!(Instant::now() < deadline, "not every point was pruned");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    assert_eq!(
        s.metric("lidarspace_track_points_pruned_total").await,
        points as f64
    );
    let (_, room_page) = s
        .get(&format!("/api/v1/rooms/{closed_room}/tracks"), Some(ADMIN))
        .await;
    assert_eq!(room_page["tracks"], json!([]), "{room_page}");

    // The summary is served the same, bit for bit, from what was stored before.
    let (status, after) = s
        .get(&format!("/api/v1/sessions/{closed}/summary"), Some(ADMIN))
        .await;
    assert_eq!(status, 200, "{after}");
    assert_eq!(after, before);
    // And after a restart (the stored figures are not walked again).
    s.kill();
    let s = Server::start_on(&db, &["--track-retention", "3s"]);
    let (_, again) = s
        .get(&format!("/api/v1/sessions/{closed}/summary"), Some(ADMIN))
        .await;
    assert_eq!(again, before);

    // An open session keeps its points, however old.
    let (status, page) = s
        .get(
            &format!("/api/v1/sessions/{open}/tracks?limit=10"),
            Some(ADMIN),
        )
        .await;
    assert_eq!(status, 200, "{page}");
    assert!(!page["tracks"].as_array().expect("tracks").is_empty());
}

on_both_backends!(
    #[tokio::test]
    open_track_retention_prunes_old_points_of_an_open_session_and_keeps_its_summary
);
async fn open_track_retention_prunes_old_points_of_an_open_session_and_keeps_its_summary(
    backend: Backend,
) {
    let db = TestDb::new(backend);
    let s = Server::start_on(&db, &[]);
    let (_, open) = recorded_session(&s, 6.0).await;
    let (status, before) = s
        .get(&format!("/api/v1/sessions/{open}/summary"), Some(ADMIN))
        .await;
    assert_eq!(status, 200, "{before}");
    let all = s.track_points(&open, 1000).await;
    // The retention counts back from the newest frame's stamp.
    let (_, people) = s
        .get(&format!("/api/v1/sessions/{open}/people"), Some(ADMIN))
        .await;
    let newest = people["stamp"].as_f64().expect("a newest frame");
    let old = all.iter().filter(|p| p.1 < newest - 2.0).count();
    assert!(old > 100, "{old} of {} points older than 2 s", all.len());

    // With a 2 s retention in scan time, the older points go, in batches, and are counted.
    s.kill();
    let retention = [
        "--open-track-retention",
        "2s",
        "--journal-prune-interval",
        "200ms",
    ];
    let s = Server::start_on(&db, &retention);
    let deadline = Instant::now() + Duration::from_secs(30);
    while s.metric("lidarspace_track_points_pruned_total").await < old as f64 {
        assert!(Instant::now() < deadline, "old points never pruned");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let kept = s.track_points(&open, 1000).await;
    assert_eq!(kept.len(), all.len() - old);
    assert!(
        kept.iter().all(|p| p.1 >= newest - 2.0),
        "an old point stayed"
    );
    assert_eq!(kept[..], all[old..], "the newer points stay as they were");
    assert_eq!(
        s.metric("lidarspace_track_points_pruned_total").await,
        old as f64
    );
    // The summary (walked distance, points, spans) is served the same, bit for bit.
    let (_, after) = s
        .get(&format!("/api/v1/sessions/{open}/summary"), Some(ADMIN))
        .await;
    assert_eq!(after, before);

    // A restart replays the journal: the pruned points are not stored again.
    s.kill();
    let s = Server::start_on(&db, &retention);
    s.wait_processed(&open).await;
    let (_, again) = s
        .get(&format!("/api/v1/sessions/{open}/summary"), Some(ADMIN))
        .await;
    assert_eq!(again, before);
    assert_eq!(s.track_points(&open, 1000).await, kept);
}
