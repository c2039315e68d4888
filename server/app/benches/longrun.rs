//! Long-run bench (issue 16): one room fed hours of scan time as fast as the
//! server takes it — a looped simulator recording with its stamps shifted by the
//! loop's length — through the real server binary on a fresh database. Every
//! simulated hour it reports the database's bytes per scan accepted and per
//! journal row kept, the server's RSS and the journal rows kept; at the hours
//! given it SIGKILLs the server, restarts it on the same database and times the
//! restart to the first new scan processed.
//!
//! `cargo bench -p lidarspace --bench longrun -- --hours 3 --kill-at 1,3
//! [--loop-seconds 60] [--retention 1h] [--checkpoint-interval 20s] [--dbstat]`
//! [--rooms 1]` (`--dbstat`: bytes per table and index after each hour, from SQLite's
//! `dbstat`; `--hour-seconds 600`: a shorter "hour" of scan time, for a quick look;
//! `--rooms N`: N rooms fed at once, each its own session, with per-room lines;
//! `--keep-db PATH`: the database at PATH, kept afterwards).

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use bytes::Bytes;
use lidarspace::gateway;
use lidarspace::wire::{self, ScanIn};
use lidarspace_core::sim::scenarios;
use serde_json::{Value, json};

const ADMIN: &str = "bench-admin-token-longrun-0123456789";

struct Options {
    hours: usize,
    kill_at: Vec<usize>,
    loop_seconds: usize,
    retention: String,
    checkpoint_interval: String,
    /// Print bytes per table and index after each hour.
    dbstat: bool,
    /// Scan time of one reported "hour", seconds (3600; less for a quick look).
    hour_seconds: usize,
    /// Rooms fed at once, each its own open session.
    rooms: usize,
    /// Write the database here and keep it (to profile restarts on it afterwards).
    keep_db: Option<PathBuf>,
}

fn options() -> anyhow::Result<Options> {
    let mut o = Options {
        hours: 2,
        kill_at: vec![1, 2],
        loop_seconds: 60,
        retention: "1h".into(),
        checkpoint_interval: "20s".into(),
        dbstat: false,
        hour_seconds: 3600,
        rooms: 1,
        keep_db: None,
    };
    let mut args = std::env::args().skip(1);
    while let Some(arg) = args.next() {
        let mut value = || {
            args.next()
                .ok_or_else(|| anyhow::anyhow!("{arg} needs a value"))
        };
        match arg.as_str() {
            "--hours" => o.hours = value()?.parse()?,
            "--kill-at" => {
                o.kill_at = value()?
                    .split(',')
                    .map(str::parse)
                    .collect::<Result<_, _>>()?
            }
            "--loop-seconds" => o.loop_seconds = value()?.parse()?,
            "--retention" => o.retention = value()?,
            "--checkpoint-interval" => o.checkpoint_interval = value()?,
            "--dbstat" => o.dbstat = true,
            "--hour-seconds" => o.hour_seconds = value()?.parse()?,
            "--rooms" => o.rooms = value()?.parse::<usize>()?.max(1),
            "--keep-db" => o.keep_db = Some(PathBuf::from(value()?)),
            // cargo bench passes --bench.
            _ => {}
        }
    }
    Ok(o)
}

/// The server binary on `db`; killed on drop.
struct Server {
    child: Child,
    base: String,
}

impl Server {
    fn start(db: &Path, o: &Options) -> anyhow::Result<Server> {
        let mut child = Command::new(env!("CARGO_BIN_EXE_lidarspace"))
            .args(["serve", "--bind", "127.0.0.1:0", "--admin-token", ADMIN])
            .arg("--database")
            .arg(format!("sqlite://{}", db.display()))
            .args(["--journal-retention", &o.retention])
            .args(["--checkpoint-interval", &o.checkpoint_interval])
            .args(["--rate-limit", "0", "--max-concurrent-per-token", "0"])
            .env("RUST_LOG", "warn")
            .stdout(Stdio::piped())
            .spawn()?;
        let stdout = child
            .stdout
            .take()
            .ok_or_else(|| anyhow::anyhow!("no stdout"))?;
        let mut lines = BufReader::new(stdout).lines();
        let base = loop {
            let line = lines
                .next()
                .ok_or_else(|| anyhow::anyhow!("server exited"))??;
            if let Some(a) = line.strip_prefix("listening on ") {
                break a.trim().to_string();
            }
        };
        std::thread::spawn(move || for _ in lines {});
        Ok(Server { child, base })
    }

    /// Resident memory, bytes: in total (`VmRSS`) or one part of it (`RssAnon`:
    /// the heap; `RssFile`: mapped files, the binary's own pages among them).
    fn rss_bytes(&self, field: &str) -> f64 {
        let status = std::fs::read_to_string(format!("/proc/{}/status", self.child.id()))
            .unwrap_or_default();
        status
            .lines()
            .find_map(|l| l.strip_prefix(field)?.strip_prefix(':'))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
            .unwrap_or(0.0)
            * 1024.0
    }

    fn kill(mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Bytes on disk of the database file, or of its `-wal` or `-shm` companion.
fn file_bytes(db: &Path, suffix: &str) -> u64 {
    let mut path = db.as_os_str().to_owned();
    path.push(suffix);
    std::fs::metadata(PathBuf::from(path)).map_or(0, |m| m.len())
}

/// Bytes per table and index (SQLite's `dbstat`: pages, and payload within them),
/// largest first, with the WAL's file size; printed after each simulated hour.
fn table_bytes(db: &Path, scans: usize) -> anyhow::Result<()> {
    let conn = rusqlite::Connection::open_with_flags(
        db,
        rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY | rusqlite::OpenFlags::SQLITE_OPEN_NO_MUTEX,
    )?;
    let mut stmt = conn.prepare(
        "SELECT name, SUM(pgsize), SUM(payload), COUNT(*) FROM dbstat GROUP BY name ORDER BY SUM(pgsize) DESC",
    )?;
    let rows = stmt.query_map([], |r| {
        Ok((
            r.get::<_, String>(0)?,
            r.get::<_, i64>(1)?,
            r.get::<_, i64>(2)?,
            r.get::<_, i64>(3)?,
        ))
    })?;
    let free: i64 = conn.query_row("PRAGMA freelist_count", [], |r| r.get(0))?;
    let page: i64 = conn.query_row("PRAGMA page_size", [], |r| r.get(0))?;
    println!(
        "     {:<28} {:>12} {:>10} {:>12} {:>8}",
        "table/index", "bytes", "B/scan", "payload B", "pages"
    );
    let per_scan = |b: i64| b as f64 / scans.max(1) as f64;
    for row in rows {
        let (name, bytes, payload, pages) = row?;
        println!(
            "     {name:<28} {bytes:>12} {:>10.1} {payload:>12} {pages:>8}",
            per_scan(bytes)
        );
    }
    let mut wal = db.as_os_str().to_owned();
    wal.push("-wal");
    let wal = std::fs::metadata(PathBuf::from(wal)).map_or(0, |m| m.len()) as i64;
    println!(
        "     {:<28} {:>12} {:>10.1}\n     {:<28} {:>12} {:>10.1}   (page size {page})",
        "(free pages)",
        free * page,
        per_scan(free * page),
        "(WAL file)",
        wal,
        per_scan(wal)
    );
    Ok(())
}

/// Journal rows kept in the database, per session.
fn journal_rows(db: &Path) -> anyhow::Result<std::collections::HashMap<String, i64>> {
    let conn = rusqlite::Connection::open_with_flags(
        db,
        rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY | rusqlite::OpenFlags::SQLITE_OPEN_NO_MUTEX,
    )?;
    let mut stmt = conn.prepare("SELECT session_id, COUNT(*) FROM scans GROUP BY session_id")?;
    let rows = stmt.query_map([], |r| Ok((r.get::<_, String>(0)?, r.get::<_, i64>(1)?)))?;
    Ok(rows.collect::<Result<_, _>>()?)
}

/// Waits until every scan accepted into the session is processed.
async fn drained(client: &reqwest::Client, base: &str, session: &str) -> anyhow::Result<()> {
    loop {
        let (acc, done) = session_counts(client, base, session).await?;
        if done >= acc {
            return Ok(());
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}

/// Posts `loops` loops of the recording into one session, the first shifted by
/// `first_loop` loop lengths, two requests in flight (as a gateway with a small
/// window would keep); returns the scans posted.
async fn feed(
    client: reqwest::Client,
    url: String,
    batches: std::sync::Arc<Vec<Vec<ScanIn>>>,
    first_loop: usize,
    loops: usize,
    loop_span: f64,
) -> anyhow::Result<usize> {
    let mut posted = 0;
    for l in first_loop..first_loop + loops {
        let shift = l as f64 * loop_span;
        let mut in_flight = Vec::new();
        for scans in batches.iter() {
            let shifted: Vec<ScanIn> = scans
                .iter()
                .map(|s| ScanIn {
                    stamp: s.stamp + shift,
                    ..s.clone()
                })
                .collect();
            let body =
                Bytes::from(wire::encode_binary(&shifted).map_err(|e| anyhow::anyhow!("{e}"))?);
            in_flight.push(tokio::spawn({
                let (client, url) = (client.clone(), url.clone());
                async move { post(&client, &url, body).await }
            }));
            if in_flight.len() >= 2 {
                in_flight.remove(0).await??;
            }
            posted += shifted.len();
        }
        for task in in_flight {
            task.await??;
        }
    }
    Ok(posted)
}

async fn session_counts(
    client: &reqwest::Client,
    base: &str,
    session: &str,
) -> anyhow::Result<(i64, i64)> {
    let s: Value = client
        .get(format!("{base}/api/v1/sessions/{session}"))
        .bearer_auth(ADMIN)
        .send()
        .await?
        .json()
        .await?;
    Ok((
        s["scans_accepted"].as_i64().unwrap_or(0),
        s["scans_processed"].as_i64().unwrap_or(0) + s["scans_late"].as_i64().unwrap_or(0),
    ))
}

/// Posts until the server answers 202 (retrying 503s and refused connections).
async fn post(client: &reqwest::Client, url: &str, body: Bytes) -> anyhow::Result<()> {
    loop {
        match client
            .post(url)
            .bearer_auth(ADMIN)
            .header("content-type", "application/vnd.lidarspace.scans.v1")
            .body(body.clone())
            .send()
            .await
        {
            Ok(r) if r.status() == 202 => return Ok(()),
            Ok(r) if r.status() == 503 || r.status() == 429 => {
                tokio::time::sleep(Duration::from_millis(20)).await
            }
            Ok(r) => anyhow::bail!("{} {}", r.status(), r.text().await.unwrap_or_default()),
            Err(_) => tokio::time::sleep(Duration::from_millis(20)).await,
        }
    }
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let o = options()?;
    let dir = tempfile::tempdir()?;
    let db = match &o.keep_db {
        Some(path) => path.clone(),
        None => dir.path().join("longrun.db"),
    };
    let mut server = Server::start(&db, &o)?;
    let client = reqwest::Client::builder().build()?;

    // One loop of the simulator, as batches of 4 scans of one sensor each.
    let mut scenario = scenarios::three_rectangles();
    scenario.duration_s = o.loop_seconds as f64;
    let mut batches: Vec<Vec<ScanIn>> = Vec::new();
    for batch in gateway::batches(scenario.clone(), 1, 4, 0.0) {
        let json = serde_json::to_vec(&batch.body)?;
        batches.push(
            wire::decode_json(&json)
                .map_err(|e| anyhow::anyhow!("{e}"))?
                .scans,
        );
    }
    let scans_per_loop: usize = batches.iter().map(Vec::len).sum();
    let batches = std::sync::Arc::new(batches);
    let loop_span = o.loop_seconds as f64;

    let base = server.base.clone();
    let mut sessions: Vec<String> = Vec::new();
    for r in 0..o.rooms {
        let room: Value = client
            .post(format!("{base}/api/v1/rooms"))
            .bearer_auth(ADMIN)
            .json(&json!({"name": format!("longrun-{r}"), "width_m": 6.8, "depth_m": 5.2}))
            .send()
            .await?
            .json()
            .await?;
        let room_id = room["id"].as_str().unwrap_or_default().to_string();
        for sensor in &scenario.sensors {
            client
                .put(format!(
                    "{base}/api/v1/rooms/{room_id}/sensors/{}",
                    sensor.id
                ))
                .bearer_auth(ADMIN)
                .json(&gateway::sensor_body(sensor))
                .send()
                .await?
                .error_for_status()?;
        }
        let session: Value = client
            .post(format!("{base}/api/v1/rooms/{room_id}/sessions"))
            .bearer_auth(ADMIN)
            .json(&json!({}))
            .send()
            .await?
            .json()
            .await?;
        sessions.push(session["id"].as_str().unwrap_or_default().to_string());
    }

    println!(
        "longrun: {} room(s), 3 sensors at 40 Hz each, {scans_per_loop} scans per {loop_span} s loop, \
         retention {}, checkpoint interval {}",
        o.rooms, o.retention, o.checkpoint_interval
    );
    // B/scan: all bytes over the scans accepted so far; B/kept: over the journal
    // rows kept (the steady state once the retention is reached), in total and
    // for the main file and the WAL (with its shared memory) apart.
    println!(
        "{:>4} {:>10} {:>12} {:>9} {:>9} {:>9} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>8}",
        "hour",
        "scans",
        "journal kept",
        "db MB",
        "main MB",
        "WAL MB",
        "B/scan",
        "B/kept",
        "main/kp",
        "WAL/kp",
        "RSS MB",
        "anon MB",
        "wall s"
    );
    let loops_per_hour = (o.hour_seconds / o.loop_seconds).max(1);
    let started = Instant::now();
    let mut accepted = vec![0usize; o.rooms];
    for hour in 1..=o.hours {
        let mut feeders = Vec::new();
        for session_id in &sessions {
            feeders.push(tokio::spawn(feed(
                client.clone(),
                format!("{}/api/v1/sessions/{session_id}/scans", server.base),
                batches.clone(),
                (hour - 1) * loops_per_hour,
                loops_per_hour,
                loop_span,
            )));
        }
        for (r, feeder) in feeders.into_iter().enumerate() {
            accepted[r] += feeder.await??;
        }
        // Let the workers catch up, so the figures are of drained rooms.
        for session_id in &sessions {
            drained(&client, &server.base, session_id).await?;
        }
        let main_bytes = file_bytes(&db, "") as f64;
        let wal_bytes = (file_bytes(&db, "-wal") + file_bytes(&db, "-shm")) as f64;
        let bytes = main_bytes + wal_bytes;
        let kept_by_session = journal_rows(&db)?;
        let kept: i64 = kept_by_session.values().sum();
        let total: usize = accepted.iter().sum();
        let per_kept = |b: f64| b / kept.max(1) as f64;
        println!(
            "{hour:>4} {total:>10} {kept:>12} {:>9.1} {:>9.1} {:>9.1} {:>7.0} {:>7.0} {:>7.0} {:>7.0} {:>7.1} {:>7.1} {:>8.1}",
            bytes / 1e6,
            main_bytes / 1e6,
            wal_bytes / 1e6,
            bytes / total as f64,
            per_kept(bytes),
            per_kept(main_bytes),
            per_kept(wal_bytes),
            server.rss_bytes("VmRSS") / 1e6,
            server.rss_bytes("RssAnon") / 1e6,
            started.elapsed().as_secs_f64()
        );
        if o.rooms > 1 {
            for (r, session_id) in sessions.iter().enumerate() {
                println!(
                    "     room {r}: {} scans, {} journal rows kept",
                    accepted[r],
                    kept_by_session.get(session_id).copied().unwrap_or(0)
                );
            }
        }
        if o.dbstat {
            table_bytes(&db, total)?;
        }
        if o.kill_at.contains(&hour) {
            server.kill();
            let restart = Instant::now();
            server = Server::start(&db, &o)?;
            let listening = restart.elapsed().as_secs_f64();
            // The first new scans: one sensor's next batch per room after everything sent so far.
            let shift = (hour * loops_per_hour) as f64 * loop_span;
            let first: Vec<ScanIn> = batches[0]
                .iter()
                .map(|s| ScanIn {
                    stamp: s.stamp + shift - 1e-3,
                    ..s.clone()
                })
                .collect();
            let body =
                Bytes::from(wire::encode_binary(&first).map_err(|e| anyhow::anyhow!("{e}"))?);
            let mut firsts = Vec::new();
            for session_id in &sessions {
                let (client, base, session_id, body) = (
                    client.clone(),
                    server.base.clone(),
                    session_id.clone(),
                    body.clone(),
                );
                firsts.push(tokio::spawn(async move {
                    post(
                        &client,
                        &format!("{base}/api/v1/sessions/{session_id}/scans"),
                        body,
                    )
                    .await?;
                    drained(&client, &base, &session_id).await?;
                    anyhow::Ok(restart.elapsed().as_secs_f64())
                }));
            }
            let mut seconds = Vec::new();
            for (r, task) in firsts.into_iter().enumerate() {
                seconds.push(task.await??);
                accepted[r] += first.len();
            }
            let slowest = seconds.iter().copied().fold(0.0, f64::max);
            println!(
                "     SIGKILL after hour {hour}: listening {listening:.2} s, first new scan processed \
                 {slowest:.2} s after the restart{}; RSS then {:.1} MB ({:.1} MB anon)",
                if o.rooms > 1 { " (slowest room)" } else { "" },
                server.rss_bytes("VmRSS") / 1e6,
                server.rss_bytes("RssAnon") / 1e6,
            );
            if o.rooms > 1 {
                let each: Vec<String> = seconds.iter().map(|s| format!("{s:.2}")).collect();
                println!("     per room, s: {}", each.join(" "));
            }
        }
    }
    Ok(())
}
