//! Crash durability: a simulated gateway streams a recording while the server
//! is killed with SIGKILL at random moments (seeded) and restarted on the same
//! database. The gateway keeps a journal of what was acknowledged and resends
//! whatever was not (dedupe makes that safe). In the end every acknowledged
//! scan is processed exactly once: the counts add up, the tracks equal an
//! uninterrupted run's bit for bit, and the database passes its integrity check.
//! The killed server checkpoints every 200 ms of scan time, so the kills land
//! before, during and after checkpoints and most restarts resume from one; the
//! uninterrupted run never checkpoints. A checkpoint the server cannot read
//! falls back to an older one or to the whole journal, with the same tracks.

use crate::common;

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::on_both_backends;
use common::{ADMIN, Backend, Server, TestDb, temp_db};
use lidarspace::gateway;
use lidarspace_core::sim::scenarios;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use serde_json::{Value, json};
use tokio::sync::watch;

const SEED: u64 = 20_261_213;
const KILLS: usize = 30;
/// The killed servers' checkpoint interval (scan time).
const CHECKPOINTS: [&str; 2] = ["--checkpoint-interval", "200ms"];

/// What the gateway was told about one batch.
#[derive(Clone, Copy, Debug)]
struct Ack {
    accepted: u64,
    duplicates: u64,
    late: u64,
    /// Attempts until the 202 (1 = no retry).
    attempts: u32,
}

/// Posts every batch in order, each until it is acknowledged, following the
/// server to its current address; batch `i` waits until `allowed` exceeds `i`.
async fn gateway_run(
    batches: Arc<Vec<Value>>,
    session_id: String,
    mut base: watch::Receiver<String>,
    journal: Arc<Mutex<Vec<Option<Ack>>>>,
    allowed: Arc<AtomicUsize>,
) {
    let client = reqwest::Client::builder()
        .timeout(Duration::from_secs(10))
        .build()
        .expect("client");
    for (i, body) in batches.iter().enumerate() {
        while i >= allowed.load(Ordering::Acquire) {
            tokio::time::sleep(Duration::from_millis(2)).await;
        }
        let mut attempts = 0;
        loop {
            attempts += 1;
            let url = format!(
                "{}/api/v1/sessions/{session_id}/scans",
                base.borrow_and_update().as_str()
            );
            match client.post(url).bearer_auth(ADMIN).json(body).send().await {
                Ok(resp) if resp.status() == 202 => {
                    let ack: Value = match resp.json().await {
                        Ok(ack) => ack,
                        // Killed between the status line and the body: not known acknowledged.
                        Err(_) => continue,
                    };
                    let count = |k: &str| ack[k].as_u64().expect("count");
                    journal.lock().expect("journal")[i] = Some(Ack {
                        accepted: count("accepted"),
                        duplicates: count("duplicates"),
                        late: count("late"),
                        attempts,
                    });
                    break;
                }
                Ok(resp) if resp.status() == 503 => {
                    tokio::time::sleep(Duration::from_millis(20)).await;
                }
                Ok(resp) => panic!(
                    "batch {i}: {} {}",
                    resp.status(),
                    resp.text().await.unwrap_or_default()
                ),
                // The server is gone: wait for the next one (or retry the same address shortly).
                Err(_) => {
                    let _ = tokio::time::timeout(Duration::from_millis(20), base.changed()).await;
                }
            }
        }
    }
}

on_both_backends!(
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    acknowledged_scans_survive_many_sigkills_exactly_once
);
async fn acknowledged_scans_survive_many_sigkills_exactly_once(backend: Backend) {
    let started = Instant::now();
    let mut scenario = scenarios::face_to_face();
    scenario.duration_s = 30.0;
    let batches: Vec<Value> = gateway::batches(scenario.clone(), 11, 3, 0.0)
        .into_iter()
        .map(|b| b.body)
        .collect();
    let total: u64 = batches
        .iter()
        .map(|b| b["scans"].as_array().map_or(0, Vec::len) as u64)
        .sum();
    assert_eq!(scenario.sensors.len(), 3);

    // The uninterrupted run.
    let db_a = TestDb::new(backend);
    let a = Server::start_on(&db_a, &[]);
    let room_a = a.scenario_room(&scenario).await;
    let session_a = a.open_session(&room_a).await;
    let closed_a = a.post_all_and_close(&session_a, &batches).await;
    assert_eq!(closed_a["scans_processed"], json!(total));
    let expected = a.track_points(&session_a, 10_000).await;
    assert!(!expected.is_empty());
    drop(a);
    let reference_s = started.elapsed().as_secs_f64();

    // The same recording, killed again and again.
    let db_b = TestDb::new(backend);
    let mut server = Server::start_on(&db_b, &CHECKPOINTS);
    let room_b = server.scenario_room(&scenario).await;
    let session_b = server.open_session(&room_b).await;
    let (base_tx, base_rx) = watch::channel(server.base.clone());
    let journal = Arc::new(Mutex::new(vec![None; batches.len()]));
    // The gateway may run only up to the next kill's share of the recording, so the
    // kills spread over the whole of it however fast this machine posts.
    let allowed = Arc::new(AtomicUsize::new(0));
    let generator = tokio::spawn(gateway_run(
        Arc::new(batches.clone()),
        session_b.clone(),
        base_rx,
        journal.clone(),
        allowed.clone(),
    ));
    let mut rng = Pcg64::seed_from_u64(SEED);
    let mut kills = 0;
    let mut acked_at_kill = Vec::new();
    // Per kill: the newest stored checkpoint's seq, and whether that server had resumed from one.
    let mut checkpoint_at_kill = Vec::new();
    let mut resumed_from_checkpoint = 0;
    while kills < KILLS && !generator.is_finished() {
        allowed.store((kills + 1) * batches.len() / KILLS, Ordering::Release);
        // A restarted server on PostgreSQL takes longer to restore (a backend process per
        // connection), so its lives are longer for the kills to spread over the recording.
        let uptime = Duration::from_millis(match backend {
            Backend::Sqlite => rng.random_range(10..300),
            Backend::Postgres => rng.random_range(100..600),
        });
        tokio::time::sleep(uptime).await;
        if generator.is_finished() {
            break;
        }
        acked_at_kill.push(journal.lock().expect("journal").iter().flatten().count());
        checkpoint_at_kill.push(
            db_b.store()
                .await
                .newest_checkpoint_seq(&session_b)
                .await
                .expect("newest checkpoint"),
        );
        if counter(&server, "lidarspace_checkpoint_restores_total").await == Some(1) {
            resumed_from_checkpoint += 1;
        }
        server.kill();
        kills += 1;
        server = Server::start_on(&db_b, &CHECKPOINTS);
        base_tx.send_replace(server.base.clone());
    }
    allowed.store(batches.len(), Ordering::Release);
    tokio::time::timeout(Duration::from_secs(120), generator)
        .await
        .expect("the gateway finishes")
        .expect("the gateway does not panic");
    assert!(
        kills >= 20,
        "only {kills} kills before the recording ended; acked at each kill: {acked_at_kill:?}"
    );
    // Kills fell before the first checkpoint and between many later ones.
    let mut checkpoints_seen = checkpoint_at_kill.clone();
    checkpoints_seen.dedup();
    assert!(
        checkpoints_seen.len() >= 6,
        "kills between too few checkpoints: {checkpoint_at_kill:?}; acked at each kill {acked_at_kill:?}; {resumed_from_checkpoint} resumed"
    );
    assert!(
        resumed_from_checkpoint >= 5,
        "only {resumed_from_checkpoint} restarts resumed from a checkpoint"
    );

    let journal: Vec<Ack> = journal
        .lock()
        .expect("journal")
        .iter()
        .map(|a| a.expect("every batch acknowledged"))
        .collect();
    for (ack, body) in journal.iter().zip(&batches) {
        let size = body["scans"].as_array().map_or(0, Vec::len) as u64;
        assert_eq!(ack.accepted + ack.duplicates, size, "{ack:?}");
        assert_eq!(ack.late, 0, "{ack:?}");
    }
    let retried = journal.iter().filter(|a| a.attempts > 1).count();
    let acked_twice: u64 = journal.iter().map(|a| a.duplicates).sum();

    let (status, closed) = server
        .post(
            &format!("/api/v1/sessions/{session_b}/close"),
            Some(ADMIN),
            json!({}),
        )
        .await;
    assert_eq!(status, 200, "{closed}");
    assert_eq!(closed["scans_accepted"], json!(total), "{closed}");
    assert_eq!(closed["scans_processed"], json!(total), "{closed}");
    assert_eq!(closed["scans_late"], json!(0), "{closed}");
    // The journal depth counts what each restart left unprocessed, so it ends at zero.
    let metrics = server
        .client
        .get(server.url("/metrics"))
        .send()
        .await
        .expect("metrics")
        .text()
        .await
        .expect("text");
    assert!(
        metrics.lines().any(|l| l == "lidarspace_journal_depth 0"),
        "{}",
        metrics
            .lines()
            .filter(|l| l.contains("journal_depth"))
            .collect::<Vec<_>>()
            .join("\n")
    );
    let got = server.track_points(&session_b, 10_000).await;
    assert_eq!(got.len(), expected.len());
    assert!(got == expected, "tracks differ after {kills} kills");
    server.kill();
    let store = db_b.store().await;
    assert_eq!(store.integrity_check().await.expect("runs"), "ok");
    eprintln!(
        "crash ({backend:?}): {kills} SIGKILLs survived; {} batches ({total} scans), {retried} resent, \
         {acked_twice} scans acknowledged as duplicates of a lost ack; acked at each kill {acked_at_kill:?}; \
         newest checkpoint seq at each kill {checkpoint_at_kill:?}; {resumed_from_checkpoint} restarts \
         resumed from a checkpoint; reference run {reference_s:.1} s, whole test {:.1} s",
        batches.len(),
        started.elapsed().as_secs_f64()
    );
}

/// The seq of the session's newest stored checkpoint (0 for none).
async fn newest_checkpoint(db: &std::path::Path, session_id: &str) -> i64 {
    let pool = sqlx::SqlitePool::connect(&format!("sqlite://{}", db.display()))
        .await
        .expect("pool");
    let seq: i64 =
        sqlx::query_scalar("SELECT COALESCE(MAX(seq), 0) FROM checkpoints WHERE session_id = ?")
            .bind(session_id)
            .fetch_one(&pool)
            .await
            .expect("newest checkpoint");
    pool.close().await;
    seq
}

/// A counter of the server's `/metrics`, None when it is not there.
async fn counter(server: &Server, name: &str) -> Option<u64> {
    counter_f64(server, name).await.map(|v| v as u64)
}

/// A sample of the server's `/metrics` (name with labels), None when it is not there.
async fn counter_f64(server: &Server, name: &str) -> Option<f64> {
    let text = server
        .client
        .get(server.url("/metrics"))
        .send()
        .await
        .ok()?
        .text()
        .await
        .ok()?;
    text.lines()
        .find_map(|l| l.strip_prefix(name)?.trim().parse().ok())
}

/// Posts batches one after the other, each acknowledged.
async fn post_all(server: &Server, session_id: &str, batches: &[Value]) {
    for body in batches {
        let (status, ack) = server
            .post(
                &format!("/api/v1/sessions/{session_id}/scans"),
                Some(ADMIN),
                body.clone(),
            )
            .await;
        assert_eq!(status, 202, "{ack}");
    }
}

/// Rewrites one checkpoint blob column of every stored checkpoint of a session
/// (only the newest when `newest_only`).
async fn damage_checkpoints(
    db: &std::path::Path,
    session_id: &str,
    column: &str,
    newest_only: bool,
    damage: impl Fn(&mut Vec<u8>),
) -> usize {
    let pool = sqlx::SqlitePool::connect(&format!("sqlite://{}", db.display()))
        .await
        .expect("pool");
    let select = format!(
        "SELECT seq, {column} FROM checkpoints WHERE session_id = ? ORDER BY seq DESC LIMIT ?"
    );
    let rows: Vec<(i64, Vec<u8>)> = sqlx::query_as(sqlx::AssertSqlSafe(select))
        .bind(session_id)
        .bind(if newest_only { 1 } else { 100 })
        .fetch_all(&pool)
        .await
        .expect("checkpoints");
    for (seq, mut bytes) in rows.clone() {
        damage(&mut bytes);
        let update =
            format!("UPDATE checkpoints SET {column} = ? WHERE session_id = ? AND seq = ?");
        sqlx::query(sqlx::AssertSqlSafe(update))
            .bind(bytes)
            .bind(session_id)
            .bind(seq)
            .execute(&pool)
            .await
            .expect("damaged");
    }
    pool.close().await;
    rows.len()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unreadable_checkpoints_fall_back_to_older_ones_and_the_journal() {
    let mut scenario = scenarios::face_to_face();
    scenario.duration_s = 12.0;
    let batches: Vec<Value> = gateway::batches(scenario.clone(), 11, 3, 0.0)
        .into_iter()
        .map(|b| b.body)
        .collect();
    let (first, rest) = batches.split_at(batches.len() / 3);
    let (second, third) = rest.split_at(rest.len() / 2);

    let (_dir_a, db_a) = temp_db();
    let a = Server::start(&db_a, &[]);
    let room_a = a.scenario_room(&scenario).await;
    let session_a = a.open_session(&room_a).await;
    post_all(&a, &session_a, &batches).await;
    a.post(
        &format!("/api/v1/sessions/{session_a}/close"),
        Some(ADMIN),
        json!({}),
    )
    .await;
    let expected = a.track_points(&session_a, 10_000).await;
    assert!(!expected.is_empty());
    drop(a);

    let (_dir_b, db_b) = temp_db();
    let b = Server::start(&db_b, &CHECKPOINTS);
    let room_b = b.scenario_room(&scenario).await;
    let session_b = b.open_session(&room_b).await;
    post_all(&b, &session_b, first).await;
    b.wait_processed(&session_b).await;
    b.kill();
    // The newest checkpoint truncated: the one before it is restored instead.
    let damaged = damage_checkpoints(&db_b, &session_b, "pipeline", true, |bytes| {
        bytes.truncate(bytes.len() / 2)
    })
    .await;
    assert_eq!(damaged, 1);
    let b = Server::start(&db_b, &CHECKPOINTS);
    post_all(&b, &session_b, second).await;
    b.wait_processed(&session_b).await;
    assert_eq!(
        counter(&b, "lidarspace_checkpoint_restore_failures_total").await,
        Some(1)
    );
    assert_eq!(
        counter(&b, "lidarspace_checkpoint_restores_total").await,
        Some(1)
    );
    // The open session's checkpoint age (scan time, under the 1 s interval) and restore time.
    let age = counter_f64(
        &b,
        &format!("lidarspace_checkpoint_age_seconds{{session_id=\"{session_b}\"}}"),
    )
    .await
    .expect("checkpoint age");
    assert!((0.0..0.5).contains(&age), "{age}");
    let restore = counter_f64(
        &b,
        &format!("lidarspace_session_restore_seconds{{session_id=\"{session_b}\"}}"),
    )
    .await
    .expect("restore time");
    assert!(restore > 0.0 && restore < 3.0, "{restore}");
    b.kill();
    // Every checkpoint in a format version this build does not read (as after an
    // upgrade): none is misread, the whole journal is replayed.
    let damaged = damage_checkpoints(&db_b, &session_b, "worker", false, |bytes| {
        bytes[4] = bytes[4].wrapping_add(1)
    })
    .await;
    assert_eq!(damaged, 2);
    let b = Server::start(&db_b, &CHECKPOINTS);
    post_all(&b, &session_b, third).await;
    let (_, closed) = b
        .post(
            &format!("/api/v1/sessions/{session_b}/close"),
            Some(ADMIN),
            json!({}),
        )
        .await;
    assert_eq!(closed["scans_processed"], closed["scans_accepted"]);
    assert_eq!(
        counter(&b, "lidarspace_checkpoint_restore_failures_total").await,
        Some(2)
    );
    assert_eq!(
        counter(&b, "lidarspace_checkpoint_restores_total").await,
        Some(0)
    );
    let got = b.track_points(&session_b, 10_000).await;
    assert!(got == expected, "tracks differ after falling back");
    // A closed session is never rebuilt: its checkpoints are gone.
    b.kill();
    assert_eq!(newest_checkpoint(&db_b, &session_b).await, 0);
}

/// Session counters as stored: (state, accepted, processed, processed_seq, newest journal seq).
async fn stored_session(db: &std::path::Path, session_id: &str) -> (String, i64, i64, i64, i64) {
    let pool = sqlx::SqlitePool::connect(&format!("sqlite://{}", db.display()))
        .await
        .expect("pool");
    let row: (String, i64, i64, i64) = sqlx::query_as(
        "SELECT state, scans_accepted, scans_processed, processed_seq FROM sessions WHERE id = ?",
    )
    .bind(session_id)
    .fetch_one(&pool)
    .await
    .expect("session row");
    let newest: i64 =
        sqlx::query_scalar("SELECT COALESCE(MAX(seq), 0) FROM scans WHERE session_id = ?")
            .bind(session_id)
            .fetch_one(&pool)
            .await
            .expect("newest seq");
    pool.close().await;
    (row.0, row.1, row.2, row.3, newest)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_drains_every_session_before_exit_and_sessions_resume() {
    let started = Instant::now();
    let (_dir, db) = temp_db();
    let mut s = Server::start(&db, &[]);
    let mut scenario = scenarios::line();
    scenario.duration_s = 20.0;
    let batches: Vec<Value> = gateway::batches(scenario.clone(), 5, 20, 0.0)
        .into_iter()
        .map(|b| b.body)
        .collect();
    let mut sessions = Vec::new();
    for _ in 0..2 {
        let room_id = s.scenario_room(&scenario).await;
        sessions.push((room_id.clone(), s.open_session(&room_id).await));
    }
    // A live viewer stays connected through the shutdown; it must not hold it up.
    let url = format!(
        "{}/api/v1/rooms/{}/live",
        s.base.replacen("http", "ws", 1),
        sessions[0].0
    );
    let mut request =
        tokio_tungstenite::tungstenite::client::IntoClientRequest::into_client_request(url)
            .expect("request");
    request.headers_mut().insert(
        "authorization",
        format!("Bearer {ADMIN}").parse().expect("header"),
    );
    let (ws, _) = tokio_tungstenite::connect_async(request)
        .await
        .expect("connects");
    // Both sessions get the recording at once, as fast as the server takes it; SIGTERM
    // comes in the middle. The gateways stop at the first failed request.
    let mut posters = Vec::new();
    for (_, session_id) in &sessions {
        let (client, url) = (
            s.client.clone(),
            s.url(&format!("/api/v1/sessions/{session_id}/scans")),
        );
        let batches = batches.clone();
        posters.push(tokio::spawn(async move {
            let mut acked = 0;
            for body in &batches {
                match client.post(&url).bearer_auth(ADMIN).json(body).send().await {
                    Ok(resp) if resp.status() == 202 => match resp.json::<Value>().await {
                        Ok(ack) => acked += ack["accepted"].as_i64().expect("accepted"),
                        Err(_) => break,
                    },
                    Ok(resp) => panic!("{}", resp.status()),
                    Err(_) => break,
                }
            }
            acked
        }));
    }
    tokio::time::sleep(Duration::from_millis(250)).await;
    let mut backlog = 0;
    for (_, session_id) in &sessions {
        let (_, row) = s
            .get(&format!("/api/v1/sessions/{session_id}"), Some(ADMIN))
            .await;
        backlog += row["scans_accepted"].as_i64().unwrap_or(0)
            - row["scans_processed"].as_i64().unwrap_or(0);
    }
    let term_at = Instant::now();
    let pid = s.child.id().to_string();
    let status = std::process::Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .expect("kill runs");
    assert!(status.success());
    let exit = loop {
        if let Some(exit) = s.child.try_wait().expect("wait") {
            break exit;
        }
        assert!(
            term_at.elapsed() < Duration::from_secs(30),
            "the server did not exit within 30 s of SIGTERM"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    };
    let drain_s = term_at.elapsed().as_secs_f64();
    assert!(exit.success(), "exit after SIGTERM: {exit:?}");
    let mut accepted = 0;
    for poster in posters {
        accepted += poster.await.expect("poster");
    }
    let total = 2 * batches
        .iter()
        .map(|b| b["scans"].as_array().map_or(0, Vec::len) as i64)
        .sum::<i64>();
    assert!(accepted < total, "SIGTERM came after the whole recording");
    drop(ws);
    // Everything acknowledged was processed and stored before exit; the sessions stay open.
    let mut stored_accepted = 0;
    for (_, session_id) in &sessions {
        let (state, acc, processed, processed_seq, newest) = stored_session(&db, session_id).await;
        assert_eq!(state, "open");
        assert_eq!(processed, acc, "session {session_id} not drained");
        assert_eq!(processed_seq, newest, "session {session_id} not drained");
        stored_accepted += acc;
    }
    // Requests in flight at SIGTERM were finished and answered: stored is exactly what was acknowledged.
    assert_eq!(stored_accepted, accepted);
    // After a restart they resume: they take more scans and close with everything processed.
    s = Server::start(&db, &[]);
    for (room_id, session_id) in &sessions {
        let (status, ack) = s
            .post(
                &format!("/api/v1/rooms/{room_id}/scans"),
                Some(ADMIN),
                json!({"scans": [{"sensor_id": scenario.sensors[0].id, "stamp": 1.0e10, "ranges": vec![3.0; scenario.sensors[0].model.beam_count]}]}),
            )
            .await;
        assert_eq!(status, 202, "{ack}");
        assert_eq!(ack["session_id"], session_id.as_str());
        let (_, closed) = s
            .post(
                &format!("/api/v1/sessions/{session_id}/close"),
                Some(ADMIN),
                json!({}),
            )
            .await;
        assert_eq!(closed["scans_processed"], closed["scans_accepted"]);
    }
    eprintln!(
        "sigterm: {accepted} of {total} scans acknowledged in 2 sessions, {backlog} unprocessed at SIGTERM, \
         drained and exited {drain_s:.2} s after it; test {:.1} s",
        started.elapsed().as_secs_f64()
    );
}
