//! Record → replay: a session's journal streamed as NDJSON and uploaded again
//! with `lidarspace replay` (the real binary) gives identical tracks; the
//! retention task prunes old raw scans of closed sessions and nothing else.

use crate::common;
use crate::on_both_backends;

use std::time::{Duration, Instant};

use common::{ADMIN, Backend, Server, TestDb, temp_db};
use lidarspace::gateway;
use lidarspace_core::sim::scenarios;
use serde_json::{Value, json};

/// Every stored point of a session as (track_id, t, x, y) bit patterns, in (t, track_id) order.
async fn points_bits(s: &Server, session_id: &str) -> Vec<(u64, u64, u64, u64)> {
    s.track_points(session_id, 5000)
        .await
        .into_iter()
        .map(|(id, t, x, y)| (id, t.to_bits(), x.to_bits(), y.to_bits()))
        .collect()
}

async fn recording(s: &Server, session_id: &str) -> (u16, String) {
    let resp = s
        .client
        .get(s.url(&format!("/api/v1/sessions/{session_id}/scans")))
        .bearer_auth(ADMIN)
        .send()
        .await
        .expect("GET scans");
    let status = resp.status().as_u16();
    if status == 200 {
        assert_eq!(
            resp.headers()
                .get("content-type")
                .and_then(|v| v.to_str().ok()),
            Some("application/x-ndjson")
        );
    }
    (status, resp.text().await.expect("body"))
}

/// Runs `lidarspace replay` and returns the session id it printed and its stdout.
fn replay(s: &Server, file: &std::path::Path, args: &[&str]) -> (String, String) {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_lidarspace"))
        .arg("replay")
        .arg(file)
        .args(["--server", &s.base, "--token", ADMIN, "--quiet"])
        .args(args)
        .output()
        .expect("the replay runs");
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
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
    (session_id, stdout)
}

async fn close(s: &Server, session_id: &str) -> Value {
    let (status, closed) = s
        .post(
            &format!("/api/v1/sessions/{session_id}/close"),
            Some(ADMIN),
            json!({}),
        )
        .await;
    assert_eq!(status, 200, "{closed}");
    closed
}

#[tokio::test]
async fn a_recorded_session_replays_to_identical_tracks() {
    let (dir, db) = temp_db();
    let s = Server::start(&db, &[]);
    let mut scenario = scenarios::face_to_face();
    scenario.duration_s = 5.0;
    assert_eq!(scenario.sensors.len(), 3);
    let batches = gateway::batches(scenario.clone(), 11, 4, 0.0);
    let room_a = s.scenario_room(&scenario).await;
    let (_, session) = s
        .post(
            &format!("/api/v1/rooms/{room_a}/sessions"),
            Some(ADMIN),
            json!({}),
        )
        .await;
    let original = session["id"].as_str().expect("session").to_string();
    for b in &batches {
        let (status, ack) = s
            .post(
                &format!("/api/v1/sessions/{original}/scans"),
                Some(ADMIN),
                b.body.clone(),
            )
            .await;
        assert_eq!(status, 202, "{ack}");
    }
    let closed = close(&s, &original).await;
    let expected = points_bits(&s, &original).await;
    assert!(expected.len() > 100, "only {} points", expected.len());

    // The recording: every accepted scan once, ranges exactly the f32 the gateway sent.
    let (status, text) = recording(&s, &original).await;
    assert_eq!(status, 200, "{text}");
    let mut recorded = std::collections::HashMap::new();
    let mut lines = 0;
    for line in text.lines() {
        lines += 1;
        let batch: lidarspace::api::recordings::RecordedBatch =
            serde_json::from_str(line).expect("each line is a scan batch");
        for scan in batch.scans {
            recorded.insert((scan.sensor_id.clone(), scan.stamp.to_bits()), scan.ranges);
        }
    }
    assert_eq!(
        recorded.len() as i64,
        closed["scans_accepted"].as_i64().expect("count")
    );
    assert!(lines > 1, "the recording comes in several lines");
    for b in &batches {
        for scan in b.body["scans"].as_array().expect("scans") {
            let key = (
                scan["sensor_id"].as_str().expect("id").to_string(),
                scan["stamp"].as_f64().expect("stamp").to_bits(),
            );
            let sent: Vec<Option<f32>> =
                serde_json::from_value(scan["ranges"].clone()).expect("ranges");
            let got = recorded.get(&key);
            assert!(
                got == Some(&sent),
                "scan {key:?} differs: recorded {:?}, stamp {}",
                got.map(|r| &r[..3]),
                scan["stamp"]
            );
        }
    }
    let file = dir.path().join("session.ndjson");
    std::fs::write(&file, &text).expect("the recording is written");

    // Replayed as fast as possible into a fresh room with the same sensors.
    let room_b = s.scenario_room(&scenario).await;
    let (replayed, stdout) = replay(&s, &file, &["--room", &room_b, "--speed", "max"]);
    assert!(
        stdout.contains(&format!("{} accepted", recorded.len())),
        "{stdout}"
    );
    close(&s, &replayed).await;
    let got = points_bits(&s, &replayed).await;
    assert_eq!(got.len(), expected.len());
    assert!(got == expected, "replayed tracks differ from the original");

    // Paced, in the binary body; replaying the same file again (as JSON) into that
    // session only gives duplicates.
    let room_c = s.scenario_room(&scenario).await;
    let started = Instant::now();
    let (paced, _) = replay(
        &s,
        &file,
        &[
            "--room", &room_c, "--speed", "4", "--batch", "8", "--binary",
        ],
    );
    let took = started.elapsed();
    let span = scenario_span(&text);
    assert!(
        took.as_secs_f64() >= span / 4.0 * 0.9,
        "--speed 4 took {took:?} for {span:.2} s of scans"
    );
    let (_, again) = replay(&s, &file, &["--session", &paced, "--speed", "max"]);
    assert!(again.contains(" 0 accepted"), "{again}");
    assert!(
        again.contains(&format!("{} duplicates", recorded.len())),
        "{again}"
    );
    close(&s, &paced).await;
    assert!(
        points_bits(&s, &paced).await == expected,
        "tracks differ at --speed 4 with binary batches"
    );
}

/// Scan time covered by a recording, seconds.
fn scenario_span(text: &str) -> f64 {
    let stamps: Vec<f64> = text
        .lines()
        .flat_map(|l| {
            let v: Value = serde_json::from_str(l).expect("json");
            v["scans"]
                .as_array()
                .expect("scans")
                .iter()
                .map(|s| s["stamp"].as_f64().expect("stamp"))
                .collect::<Vec<_>>()
        })
        .collect();
    let lo = stamps.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = stamps.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    hi - lo
}

#[tokio::test]
async fn replay_aborts_on_a_bad_batch_with_the_problem_detail() {
    let (dir, db) = temp_db();
    let s = Server::start(&db, &[]);
    let room = s.room_with_sensors(&[("lrf-a", 0.0, 0.0, 0.0)]).await;
    let file = dir.path().join("bad.ndjson");
    std::fs::write(
        &file,
        "{\"scans\":[{\"sensor_id\":\"lrf-a\",\"stamp\":1.0,\"ranges\":[1.0,2.0]}]}\n",
    )
    .expect("written");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_lidarspace"))
        .arg("replay")
        .arg(&file)
        .args([
            "--server", &s.base, "--token", ADMIN, "--quiet", "--room", &room,
        ])
        .output()
        .expect("runs");
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("422"), "{stderr}");
    assert!(stderr.contains("/scans/0/ranges"), "{stderr}");
    assert!(stderr.contains("1081 beams"), "{stderr}");
}

on_both_backends!(
    #[tokio::test]
    retention_prunes_raw_scans_of_closed_sessions_only
);
async fn retention_prunes_raw_scans_of_closed_sessions_only(backend: Backend) {
    let db = TestDb::new(backend);
    let mut s = Server::start_on(
        &db,
        &[
            "--journal-retention",
            "1s",
            "--journal-prune-interval",
            "100ms",
        ],
    );
    let mut scenario = scenarios::line();
    scenario.duration_s = 5.0;
    let batches = gateway::batches(scenario.clone(), 5, 4, 0.0);
    let half = batches.len() / 2;
    let room_closed = s.scenario_room(&scenario).await;
    let room_open = s.scenario_room(&scenario).await;
    let mut sessions = Vec::new();
    for room in [&room_closed, &room_open] {
        let (_, session) = s
            .post(
                &format!("/api/v1/rooms/{room}/sessions"),
                Some(ADMIN),
                json!({}),
            )
            .await;
        let id = session["id"].as_str().expect("session").to_string();
        for b in &batches[..half] {
            let (status, _) = s
                .post(
                    &format!("/api/v1/sessions/{id}/scans"),
                    Some(ADMIN),
                    b.body.clone(),
                )
                .await;
            assert_eq!(status, 202);
        }
        sessions.push(id);
    }
    let (closed, open) = (&sessions[0], &sessions[1]);
    close(&s, closed).await;
    s.wait_processed(open).await;
    let points_before = points_bits(&s, closed).await;
    assert!(!points_before.is_empty());

    // Within a few prune intervals of the retention passing, the closed session's scans are gone.
    let deadline = Instant::now() + Duration::from_secs(20);
    let gone = loop {
        let (status, body) = recording(&s, closed).await;
        if status == 410 {
            break body;
        }
        assert_eq!(status, 200);
        assert!(
            Instant::now() < deadline,
            "the closed session was never pruned"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let problem: Value = serde_json::from_str(&gone).expect("problem json");
    assert_eq!(problem["status"], 410);
    assert!(
        problem["detail"]
            .as_str()
            .is_some_and(|d| d.contains("pruned"))
    );
    let store = db.store().await;
    let deadline = Instant::now() + Duration::from_secs(20);
    while store.journal_last_seq(closed).await.expect("query") != 0 {
        assert!(
            Instant::now() < deadline,
            "rows of the closed session remain"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // Tracks are kept; the open session keeps its whole journal and takes more scans.
    assert!(points_bits(&s, closed).await == points_before);
    tokio::time::sleep(Duration::from_millis(1300)).await;
    let (status, text) = recording(&s, open).await;
    assert_eq!(status, 200);
    let kept: usize = text
        .lines()
        .map(|l| {
            serde_json::from_str::<Value>(l).expect("json")["scans"]
                .as_array()
                .map_or(0, Vec::len)
        })
        .sum();
    let sent: usize = batches[..half]
        .iter()
        .map(|b| b.body["scans"].as_array().map_or(0, Vec::len))
        .sum();
    assert_eq!(kept, sent);
    // A restart after pruning: the closed session is not rebuilt, the open one resumes
    // from its whole journal.
    s.kill();
    s = Server::start_on(
        &db,
        &[
            "--journal-retention",
            "1s",
            "--journal-prune-interval",
            "100ms",
        ],
    );
    assert!(points_bits(&s, closed).await == points_before);
    for b in &batches[half..] {
        let (status, _) = s
            .post(
                &format!("/api/v1/sessions/{open}/scans"),
                Some(ADMIN),
                b.body.clone(),
            )
            .await;
        assert_eq!(status, 202);
    }
    let closed_open = close(&s, open).await;
    assert_eq!(
        closed_open["scans_processed"],
        closed_open["scans_accepted"]
    );
}

/// Reads one HTTP request (head and Content-Length body) from a socket.
async fn read_request(socket: &mut tokio::net::TcpStream) {
    use tokio::io::AsyncReadExt;
    let mut buf = Vec::new();
    let mut chunk = [0u8; 8192];
    loop {
        let n = socket.read(&mut chunk).await.unwrap_or(0);
        if n == 0 {
            return;
        }
        buf.extend_from_slice(&chunk[..n]);
        if let Some(end) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            let head = String::from_utf8_lossy(&buf[..end]).to_ascii_lowercase();
            let length: usize = head
                .lines()
                .find_map(|l| l.strip_prefix("content-length:"))
                .and_then(|v| v.trim().parse().ok())
                .unwrap_or(0);
            if buf.len() >= end + 4 + length {
                return;
            }
        }
    }
}

#[tokio::test]
async fn replay_retries_through_503_and_dropped_connections() {
    use tokio::io::AsyncWriteExt;
    let (dir, db) = temp_db();
    let s = Server::start(&db, &[]);
    let room = s.room_with_sensors(&[("lrf-a", 0.0, 0.0, 0.0)]).await;
    let file = dir.path().join("two.ndjson");
    let scan =
        |stamp: f64| json!({"sensor_id": "lrf-a", "stamp": stamp, "ranges": vec![2.5; 1081]});
    std::fs::write(
        &file,
        format!(
            "{}\n{}\n",
            json!({"scans": [scan(1.0), scan(1.025)]}),
            json!({"scans": [scan(1.05)]})
        ),
    )
    .expect("written");

    // A flaky hop in front of the real server: the first connection gets a 503 with
    // Retry-After, the second is dropped unanswered, later ones are passed through.
    let proxy = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind");
    let proxy_url = format!("http://{}", proxy.local_addr().expect("addr"));
    let upstream = s.base.trim_start_matches("http://").to_string();
    tokio::spawn(async move {
        let mut n = 0;
        while let Ok((mut socket, _)) = proxy.accept().await {
            n += 1;
            let upstream = upstream.clone();
            tokio::spawn(async move {
                match n {
                    1 => {
                        read_request(&mut socket).await;
                        let body = r#"{"type":"about:blank","title":"Service unavailable","status":503,"detail":"busy"}"#;
                        let answer = format!(
                            "HTTP/1.1 503 Service Unavailable\r\nretry-after: 1\r\ncontent-type: application/problem+json\r\n\
                             content-length: {}\r\nconnection: close\r\n\r\n{body}",
                            body.len()
                        );
                        let _ = socket.write_all(answer.as_bytes()).await;
                    }
                    2 => read_request(&mut socket).await,
                    _ => {
                        if let Ok(mut server) = tokio::net::TcpStream::connect(&upstream).await {
                            let _ = tokio::io::copy_bidirectional(&mut socket, &mut server).await;
                        }
                    }
                }
            });
        }
    });
    let started = Instant::now();
    let out = tokio::process::Command::new(env!("CARGO_BIN_EXE_lidarspace"))
        .arg("replay")
        .arg(&file)
        .args([
            "--server", &proxy_url, "--token", ADMIN, "--quiet", "--room", &room,
        ])
        .args(["--speed", "max", "--batch", "2"])
        .output()
        .await
        .expect("the replay runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("in 2 requests (2 retried)"), "{stdout}");
    assert!(stdout.contains("3 accepted, 0 duplicates"), "{stdout}");
    assert!(
        started.elapsed() >= Duration::from_secs(1),
        "Retry-After: 1 was not honoured"
    );
}

/// A journal row's seq, ranges and intensities blobs and codec, as stored.
type JournalBlobs = (i64, Vec<u8>, Option<Vec<u8>>, i64);

#[tokio::test]
async fn journal_rows_of_earlier_builds_stay_readable_and_new_ones_are_compact() {
    let (_dir, db) = temp_db();
    let s = Server::start(&db, &[]);
    let mut scenario = scenarios::face_to_face();
    scenario.duration_s = 3.0;
    let batches = gateway::batches(scenario.clone(), 11, 4, 0.0);
    let room = s.scenario_room(&scenario).await;
    let session = s.open_session(&room).await;
    for b in &batches {
        let (status, ack) = s
            .post(
                &format!("/api/v1/sessions/{session}/scans"),
                Some(ADMIN),
                b.body.clone(),
            )
            .await;
        assert_eq!(status, 202, "{ack}");
    }
    close(&s, &session).await;
    let (status, written) = recording(&s, &session).await;
    assert_eq!(status, 200, "{written}");
    s.kill();

    // The simulator's millimetre scans take a quarter of their raw f32 size (4 bytes a beam) or less.
    let pool = sqlx::SqlitePool::connect(&format!("sqlite://{}", db.display()))
        .await
        .expect("pool");
    let rows: Vec<JournalBlobs> =
        sqlx::query_as("SELECT seq, ranges, intensities, codec FROM scans WHERE session_id = ?")
            .bind(&session)
            .fetch_all(&pool)
            .await
            .expect("rows");
    let beams = scenario.sensors[0].model.beam_count;
    let per_scan = rows.iter().map(|r| r.1.len()).sum::<usize>() / rows.len();
    assert!(
        per_scan <= beams,
        "{per_scan} bytes per scan of {beams} beams"
    );
    assert!(rows.iter().all(|r| r.3 == 1));
    // On disk the rows fill their pages (a new database's 16 KiB pages hold about
    // fifteen rows of ~1.1 kB; 4 KiB pages held three and left over a fifth empty).
    let (page_bytes, payload_bytes): (i64, i64) = sqlx::query_as(
        "SELECT SUM(pgsize), SUM(payload) FROM dbstat WHERE name = 'scans' AND pagetype = 'leaf'",
    )
    .fetch_one(&pool)
    .await
    .expect("dbstat");
    assert!(
        page_bytes as f64 <= 1.2 * payload_bytes as f64,
        "{page_bytes} bytes of pages for {payload_bytes} bytes of journal rows"
    );
    // Rewritten as an earlier build wrote them (little-endian f32, codec 0): they
    // read back the same, and the recording is the very same text.
    let raw = |bytes: &[u8]| -> Vec<u8> {
        lidarspace_core::codec::decode(bytes)
            .expect("decodes")
            .into_iter()
            .flat_map(f32::to_le_bytes)
            .collect()
    };
    for (seq, ranges, intensities, _) in &rows {
        sqlx::query("UPDATE scans SET ranges = ?, intensities = ?, codec = 0 WHERE seq = ?")
            .bind(raw(ranges))
            .bind(intensities.as_deref().map(raw))
            .bind(seq)
            .execute(&pool)
            .await
            .expect("rewritten");
    }
    pool.close().await;
    let s = Server::start(&db, &[]);
    let (status, read) = recording(&s, &session).await;
    assert_eq!(status, 200, "{read}");
    assert!(read == written, "the recording of raw rows differs");
}

/// A recording with where its kept part starts (the `Journal-Kept-From` header).
async fn recording_kept_from(s: &Server, session_id: &str) -> (u16, Option<f64>, String) {
    let resp = s
        .client
        .get(s.url(&format!("/api/v1/sessions/{session_id}/scans")))
        .bearer_auth(ADMIN)
        .send()
        .await
        .expect("GET scans");
    let status = resp.status().as_u16();
    let kept_from = resp
        .headers()
        .get("journal-kept-from")
        .and_then(|v| v.to_str().ok()?.parse().ok());
    (status, kept_from, resp.text().await.expect("body"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn open_sessions_are_pruned_behind_their_checkpoints_and_resume_identically() {
    let flags = [
        "--journal-retention",
        "2s",
        "--journal-prune-interval",
        "100ms",
        "--checkpoint-interval",
        "1s",
    ];
    let mut scenario = scenarios::face_to_face();
    scenario.duration_s = 12.0;
    let batches = gateway::batches(scenario.clone(), 11, 4, 0.0);
    let post_all = |s: &Server, session: String, batches: Vec<Value>| {
        let (client, url) = (
            s.client.clone(),
            s.url(&format!("/api/v1/sessions/{session}/scans")),
        );
        async move {
            for body in batches {
                let resp = client
                    .post(&url)
                    .bearer_auth(ADMIN)
                    .json(&body)
                    .send()
                    .await
                    .expect("POST");
                assert_eq!(resp.status(), 202);
            }
        }
    };
    let bodies: Vec<Value> = batches.iter().map(|b| b.body.clone()).collect();
    let cut = bodies.len() * 2 / 3;

    let (_dir_a, db_a) = temp_db();
    let a = Server::start(&db_a, &[]);
    let room_a = a.scenario_room(&scenario).await;
    let session_a = a.open_session(&room_a).await;
    post_all(&a, session_a.clone(), bodies.clone()).await;
    close(&a, &session_a).await;
    let expected = points_bits(&a, &session_a).await;
    assert!(!expected.is_empty());
    drop(a);

    let (_dir_b, db_b) = temp_db();
    let mut s = Server::start(&db_b, &flags);
    let room = s.scenario_room(&scenario).await;
    let session = s.open_session(&room).await;
    post_all(&s, session.clone(), bodies[..cut].to_vec()).await;
    s.wait_processed(&session).await;
    // Within a few prune intervals the old scans behind the checkpoints are gone; the
    // recording serves the rest and says where it starts.
    let deadline = Instant::now() + Duration::from_secs(20);
    let (kept_from, text) = loop {
        let (status, kept_from, text) = recording_kept_from(&s, &session).await;
        assert_eq!(status, 200, "{text}");
        if let Some(kept_from) = kept_from {
            break (kept_from, text);
        }
        assert!(
            Instant::now() < deadline,
            "the open session was never pruned"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let stamps: Vec<f64> = text
        .lines()
        .flat_map(|l| {
            let batch: Value = serde_json::from_str(l).expect("json");
            batch["scans"]
                .as_array()
                .expect("scans")
                .iter()
                .map(|scan| scan["stamp"].as_f64().expect("stamp"))
                .collect::<Vec<_>>()
        })
        .collect();
    let sent: Vec<f64> = bodies[..cut]
        .iter()
        .flat_map(|b| {
            b["scans"]
                .as_array()
                .expect("scans")
                .iter()
                .map(|scan| scan["stamp"].as_f64().expect("stamp"))
                .collect::<Vec<_>>()
        })
        .collect();
    let first_sent = sent.iter().copied().fold(f64::INFINITY, f64::min);
    let last_sent = sent.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    assert!(
        kept_from > first_sent && kept_from < last_sent - 1.9,
        "kept from {kept_from}, sent {first_sent}..{last_sent}"
    );
    assert!(!stamps.is_empty() && stamps.iter().all(|&t| t >= kept_from));
    assert!(stamps.len() < sent.len());
    // Every scan at or after the kept part's start is still there.
    assert_eq!(
        stamps.len(),
        sent.iter().filter(|&&t| t >= kept_from).count()
    );
    // A restart resumes from the checkpoint; the rest of the recording gives the
    // same tracks as the run that kept everything.
    s.kill();
    s = Server::start(&db_b, &flags);
    post_all(&s, session.clone(), bodies[cut..].to_vec()).await;
    let closed = close(&s, &session).await;
    assert_eq!(closed["scans_processed"], closed["scans_accepted"]);
    let got = points_bits(&s, &session).await;
    assert!(got == expected, "tracks differ after pruning and a restart");
}
