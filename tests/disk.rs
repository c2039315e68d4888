//! Disk trouble: the database on a tiny tmpfs. Once the disk is full, new
//! scans get 503 problem+json with `Retry-After` (never a 202 for a scan that
//! was not stored), reads keep working, and when the tmpfs is made bigger the
//! server takes scans again and processes every acknowledged one. With a
//! free-space floor (`--min-free-disk`) the same happens before the disk is
//! full: another file filling the filesystem stops ingest, deleting it resumes it.
//!
//! Needs root for `mount` (CI runs as root); without it the test fails saying so.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use common::{ADMIN, Server};
use lidarspace::gateway;
use lidarspace_core::sim::scenarios;
use serde_json::{Value, json};

/// The tests here fill filesystems and time how the server copes: one at a time.
static ONE_AT_A_TIME: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// A tmpfs mounted on a fresh directory, unmounted on drop.
struct Tmpfs {
    _dir: tempfile::TempDir,
    path: PathBuf,
}

fn is_root() -> bool {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find_map(|l| {
                l.strip_prefix("Uid:")
                    .map(|r| r.split_whitespace().next() == Some("0"))
            })
        })
        .unwrap_or(false)
}

fn run(cmd: &mut Command) {
    let out = cmd.output().expect("the command runs");
    assert!(
        out.status.success(),
        "{cmd:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

impl Tmpfs {
    fn mount(size: &str) -> Tmpfs {
        assert!(
            is_root(),
            "tests/disk.rs mounts a tmpfs and must run as root (CI does); run it with sudo"
        );
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("fs");
        std::fs::create_dir(&path).expect("mount point");
        run(Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(&path));
        Tmpfs { _dir: dir, path }
    }

    fn resize(&self, size: &str) {
        run(Command::new("mount")
            .args(["-o", &format!("remount,size={size}")])
            .arg(&self.path));
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.path).status();
    }
}

fn db_in(dir: &Path) -> PathBuf {
    dir.join("lidarspace.db")
}

async fn scans_stored(db: &Path, session_id: &str) -> i64 {
    let store = lidarspace::store::Store::open(&format!("sqlite://{}", db.display()))
        .await
        .expect("the database opens");
    assert_eq!(store.integrity_check().await.expect("runs"), "ok");
    let pool = sqlx::SqlitePool::connect(&format!("sqlite://{}", db.display()))
        .await
        .expect("pool");
    sqlx::query_scalar("SELECT COUNT(*) FROM scans WHERE session_id = ?")
        .bind(session_id)
        .fetch_one(&pool)
        .await
        .expect("count")
}

#[tokio::test]
async fn a_full_disk_gives_503_and_ingest_recovers_when_space_returns() {
    let started = Instant::now();
    let _alone = ONE_AT_A_TIME.lock().await;
    let fs = Tmpfs::mount("4m");
    let db = db_in(&fs.path);
    // No floor: this is about the disk really filling up. 4 MiB: a new database
    // (16 KiB pages, about fifty tables and indexes) and its WAL take a third of it,
    // so the disk fills while scans are journaled.
    let s = Server::start(&db, &["--min-free-disk", "0"]);
    let mut scenario = scenarios::line();
    scenario.duration_s = 30.0;
    let room_id = s.scenario_room(&scenario).await;
    let session_id = s.open_session(&room_id).await;
    let path = format!("/api/v1/sessions/{session_id}/scans");
    let batches: Vec<Value> = gateway::batches(scenario, 1, 4, 0.0)
        .into_iter()
        .map(|b| b.body)
        .collect();

    // Fill the disk: ingest until the first 503.
    let mut acked = 0u64;
    let mut next = 0;
    let mut refusals = 0;
    let mut latencies = Vec::new();
    while next < batches.len() && refusals < 5 {
        let t = Instant::now();
        let resp = s
            .client
            .post(s.url(&path))
            .bearer_auth(ADMIN)
            .json(&batches[next])
            .send()
            .await
            .expect("sent");
        let latency = t.elapsed();
        match resp.status().as_u16() {
            202 => {
                let ack: Value = resp.json().await.expect("ack");
                acked += ack["accepted"].as_u64().expect("accepted");
                next += 1;
            }
            503 => {
                latencies.push(latency);
                assert_eq!(resp.headers()["content-type"], "application/problem+json");
                let retry: u64 = resp.headers()["retry-after"]
                    .to_str()
                    .expect("text")
                    .parse()
                    .expect("integer seconds");
                assert!(retry >= 1);
                let problem: Value = resp.json().await.expect("problem");
                assert_eq!(problem["status"], 503);
                refusals += 1;
            }
            other => panic!(
                "batch {next}: {other} {}",
                resp.text().await.unwrap_or_default()
            ),
        }
    }
    assert_eq!(refusals, 5, "the disk never filled ({next} batches taken)");
    assert!(acked > 0);
    let full_after = next;
    // Reads still work on a full disk.
    let (status, _) = s
        .get(&format!("/api/v1/rooms/{room_id}"), Some(ADMIN))
        .await;
    assert_eq!(status, 200);
    let (status, _) = s
        .get(
            &format!("/api/v1/sessions/{session_id}/people"),
            Some(ADMIN),
        )
        .await;
    assert_eq!(status, 200);
    assert_eq!(s.get("/healthz", None).await.0, 200);

    // Space returns: the same batch is taken again (after a retry or two while the
    // writer notices), and the rest of the recording follows.
    fs.resize("64m");
    let acked = post_rest_and_close(s, &db, &session_id, &batches[next..], acked).await;
    // The log starts over well before it could take the disk again: a WAL that
    // fills the disk can never be copied back, and ingest would stay refused.
    let wal_bytes = std::fs::metadata(fs.path.join("lidarspace.db-wal")).map_or(0, |m| m.len());
    assert!(
        wal_bytes <= 32 << 20,
        "the WAL grew to {wal_bytes} bytes on a 64 MiB disk"
    );
    let max = latencies.iter().max().copied().unwrap_or_default();
    eprintln!(
        "disk: full after {full_after} batches of {}; 503 answered in at most {max:?}; \
         {acked} scans acknowledged and processed; test {:.1} s",
        batches.len(),
        started.elapsed().as_secs_f64()
    );
}

/// Posts one batch; the status and the response.
async fn post_batch(s: &Server, path: &str, batch: &Value) -> reqwest::Response {
    s.client
        .post(s.url(path))
        .bearer_auth(ADMIN)
        .json(batch)
        .send()
        .await
        .expect("sent")
}

#[tokio::test]
async fn under_the_free_space_floor_ingest_gives_503_and_resumes_by_itself() {
    let _alone = ONE_AT_A_TIME.lock().await;
    const MIB: u64 = 1 << 20;
    let fs = Tmpfs::mount("256m");
    let db = db_in(&fs.path);
    let floor = 128 * MIB;
    let s = Server::start(&db, &["--min-free-disk", &floor.to_string()]);
    let mut scenario = scenarios::line();
    scenario.duration_s = 10.0;
    let room_id = s.scenario_room(&scenario).await;
    let session_id = s.open_session(&room_id).await;
    let path = format!("/api/v1/sessions/{session_id}/scans");
    let batches: Vec<Value> = gateway::batches(scenario, 1, 4, 0.0)
        .into_iter()
        .map(|b| b.body)
        .collect();
    let third = batches.len() / 3;
    let mut acked = 0u64;
    for batch in &batches[..third] {
        let resp = post_batch(&s, &path, batch).await;
        assert_eq!(resp.status(), 202);
        acked += resp.json::<Value>().await.expect("ack")["accepted"]
            .as_u64()
            .expect("accepted");
    }
    let free = s.metric("lidarspace_disk_free_bytes").await;
    assert!(free > floor as f64, "{free} free on a fresh 256 MiB tmpfs");
    assert!(s.metric("lidarspace_database_bytes{file=\"main\"}").await > 0.0);

    // Another file takes the space: free drops under the floor, the disk is far from full.
    let filler = fs.path.join("filler");
    std::fs::write(&filler, vec![1u8; (160 * MIB) as usize]).expect("filler written");
    let deadline = Instant::now() + Duration::from_secs(10);
    let mut next = third;
    let refused = loop {
        let resp = post_batch(&s, &path, &batches[next]).await;
        match resp.status().as_u16() {
            202 => {
                acked += resp.json::<Value>().await.expect("ack")["accepted"]
                    .as_u64()
                    .expect("accepted");
                next += 1;
                assert!(Instant::now() < deadline, "ingest never stopped");
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            503 => break resp,
            other => panic!("{other} {}", resp.text().await.unwrap_or_default()),
        }
    };
    assert_eq!(
        refused.headers()["content-type"],
        "application/problem+json"
    );
    assert_eq!(refused.headers()["retry-after"], "10");
    let problem: Value = refused.json().await.expect("problem");
    assert_eq!(problem["status"], 503);
    assert!(
        problem["detail"]
            .as_str()
            .unwrap_or("")
            .contains("--min-free-disk"),
        "{problem}"
    );
    assert!(s.metric("lidarspace_disk_free_bytes").await < floor as f64);
    assert!(s.metric("lidarspace_low_disk_refused_total").await >= 1.0);
    // Reads and what was accepted go on: every acknowledged scan is processed.
    s.wait_processed(&session_id).await;
    let (status, _) = s
        .get(
            &format!("/api/v1/sessions/{session_id}/people"),
            Some(ADMIN),
        )
        .await;
    assert_eq!(status, 200);

    // The file goes: ingest resumes with no one doing anything else.
    std::fs::remove_file(&filler).expect("filler removed");
    post_rest_and_close(s, &db, &session_id, &batches[next..], acked).await;
}

/// Posts `rest` in order, retrying 503s for up to 30 s each (until the server takes
/// scans again), closes the session, and checks that every acknowledged scan (`acked`
/// so far and these) was processed and is in the journal, none more. Returns the acked.
async fn post_rest_and_close(
    s: Server,
    db: &Path,
    session_id: &str,
    rest: &[Value],
    mut acked: u64,
) -> u64 {
    let path = format!("/api/v1/sessions/{session_id}/scans");
    for batch in rest {
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            let (status, ack) = s.post(&path, Some(ADMIN), batch.clone()).await;
            match status {
                202 => {
                    acked += ack["accepted"].as_u64().expect("accepted");
                    break;
                }
                503 => {
                    assert!(Instant::now() < deadline, "ingest did not resume: {ack}");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
                other => panic!("{other} {ack}"),
            }
        }
    }
    let (status, closed) = s
        .post(
            &format!("/api/v1/sessions/{session_id}/close"),
            Some(ADMIN),
            json!({}),
        )
        .await;
    assert_eq!(status, 200, "{closed}");
    assert_eq!(closed["scans_accepted"], json!(acked), "{closed}");
    assert_eq!(closed["scans_processed"], json!(acked), "{closed}");
    s.kill();
    assert_eq!(scans_stored(db, session_id).await, acked as i64);
    acked
}
