//! Load benchmark of the real release server over loopback: N rooms × 3 simulated
//! sensors (`lidarspace_core::sim`, the `three_rectangles` scenario) posting through
//! the public REST API, one WebSocket client per room in `realtime` mode.
//!
//! ```text
//! cargo bench -p lidarspace --bench ingest                      # full json, full binary, realtime json
//! cargo bench -p lidarspace --bench ingest -- full --format binary --rooms 6 --seconds 20 --runs 3
//! cargo bench -p lidarspace --bench ingest -- realtime --format json --rooms 30 --seconds 30 --runs 3
//! ```
//! Realtime runs default to 30 s of scans, so that each run holds the WAL's first fill
//! (its file grows, and every sync also writes the inode) and several WAL restarts
//! (one about every 3 s at 30 rooms, each holding up commits for 15–40 ms): the tail
//! a live server has, not only its quiet stretches.
//! `--floats 17` (default) sends JSON ranges as the gateway's `serde_json::Value` prints
//! them, each `f32` widened to `f64` (17 significant digits, e.g. `3.2149999141693115`);
//! `--floats shortest` sends the shortest text that reads back to the same `f32` (`3.215`).
//! (`ROOMS`, `SECONDS`, `RUNS`, `FORMAT`, `FLOATS` in the environment set the same defaults.)
//! `LIDARSPACE_BENCH_POSTGRES=postgres://user@host:port` runs the server on PostgreSQL
//! instead of SQLite: a fresh database on that server per run (created with `psql`,
//! dropped after it).
//!
//! `--watch-elsewhere` (realtime on PostgreSQL only) starts a second server on the same
//! database and connects the live clients to it: the sessions' workers run on the first
//! (which opened them), so every frame crosses servers (relayed through PostgreSQL's
//! `LISTEN/NOTIFY`, issue #23) and the latency includes the hop.
//!
//! `takeover` (PostgreSQL only): three servers on one database; every session is opened
//! on the first, the sensors post in real time to the other two, and halfway through the
//! first is SIGKILLed. Figures per run: seconds from the kill until the survivors own
//! every session (`lidarspace_sessions_owned`), and until every session has processed
//! a scan more than at the kill (the slowest room).
//!
//! Modes:
//! - `full`: every sensor posts its 4-scan batches (1081 beams) back to back, as fast
//!   as the server answers (3 concurrent posters per room). The clock stops when every
//!   session is closed, i.e. every scan is durable, processed and its results stored.
//! - `realtime`: every sensor posts one scan per POST at its scan time (40 Hz, so
//!   120 scans/s per room), paced by the wall clock.
//!
//! Figures, each run on a fresh server and database; the last row is the median of the runs:
//! - scans/s acknowledged (202, durable) and durable + processed + stored (sessions closed);
//! - server CPU per scan: utime + stime of the server process (`/proc/pid/stat`) over the run;
//! - memory per live room: server VmRSS with the sessions live (after posting) minus VmRSS
//!   before the sessions were opened, divided by the number of rooms;
//! - `realtime` only: POST → WebSocket `frame` latency p50/p99/p99.9/max. A frame's latency is its
//!   arrival time at the room's client minus the send time of the POST that completed it:
//!   the earliest POST after which every sensor of the room had posted a scan stamped at
//!   or after the frame's stamp (the pipeline's own rule for emitting a frame). Frames
//!   emitted earlier by the fusion-lag rule (no such POST yet when they arrive) are
//!   counted, not timed; frames of the first second (warm-up) are not timed.

use std::collections::HashMap;
use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use bytes::Bytes;
use futures_util::StreamExt;
use lidarspace::gateway;
use lidarspace::wire;
use lidarspace_core::sim::{Scenario, scenarios};
use serde_json::{Value, json};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

const ADMIN: &str = "bench-admin-4e8b1d7a3c9f0625e2b8d4a7";
/// The simulated UTM-30LX's scan period (40 Hz), seconds.
const SCAN_PERIOD_S: f64 = 0.025;

#[derive(Clone, Copy, PartialEq)]
enum Mode {
    Full,
    Realtime,
    Takeover,
}

#[derive(Clone, Copy, PartialEq)]
enum Format {
    Json,
    Binary,
}

impl Format {
    fn name(self) -> &'static str {
        match self {
            Format::Json => "json",
            Format::Binary => "binary",
        }
    }
    fn content_type(self) -> &'static str {
        match self {
            Format::Json => "application/json",
            Format::Binary => wire::BINARY_CONTENT_TYPE,
        }
    }
}

/// The text of JSON floats (see the module doc).
#[derive(Clone, Copy, PartialEq)]
enum Floats {
    Digits17,
    Shortest,
}

fn parse_floats(s: &str) -> anyhow::Result<Floats> {
    match s {
        "17" => Ok(Floats::Digits17),
        "shortest" => Ok(Floats::Shortest),
        other => anyhow::bail!("unknown --floats `{other}` (17 or shortest)"),
    }
}

struct Options {
    runs: usize,
    floats: Floats,
    watch_elsewhere: bool,
    plans: Vec<(Mode, Format, usize, usize)>,
}

fn env_or(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn parse_format(s: &str) -> anyhow::Result<Format> {
    match s {
        "json" => Ok(Format::Json),
        "binary" => Ok(Format::Binary),
        other => anyhow::bail!("unknown format `{other}` (json or binary)"),
    }
}

fn options() -> anyhow::Result<Options> {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| a != "--bench")
        .collect();
    let mut mode = None;
    let mut format = std::env::var("FORMAT")
        .ok()
        .map(|f| parse_format(&f))
        .transpose()?;
    let mut rooms = std::env::var("ROOMS").ok().and_then(|v| v.parse().ok());
    let mut seconds = std::env::var("SECONDS").ok().and_then(|v| v.parse().ok());
    let mut runs = env_or("RUNS", 3);
    let mut floats = std::env::var("FLOATS")
        .ok()
        .map(|f| parse_floats(&f))
        .transpose()?
        .unwrap_or(Floats::Digits17);
    let mut watch_elsewhere = false;
    let mut it = args.iter();
    while let Some(arg) = it.next() {
        let mut value = || {
            it.next()
                .ok_or_else(|| anyhow::anyhow!("`{arg}` needs a value"))
        };
        match arg.as_str() {
            "full" => mode = Some(Mode::Full),
            "realtime" => mode = Some(Mode::Realtime),
            "takeover" => mode = Some(Mode::Takeover),
            "--format" => format = Some(parse_format(value()?)?),
            "--rooms" => rooms = Some(value()?.parse()?),
            "--seconds" => seconds = Some(value()?.parse()?),
            "--runs" => runs = value()?.parse()?,
            "--floats" => floats = parse_floats(value()?)?,
            "--watch-elsewhere" => watch_elsewhere = true,
            other => anyhow::bail!("unknown argument `{other}` (see the bench's doc)"),
        }
    }
    let plan = |mode: Mode, format: Format| match mode {
        Mode::Full => (mode, format, rooms.unwrap_or(6), seconds.unwrap_or(20)),
        Mode::Realtime => (mode, format, rooms.unwrap_or(30), seconds.unwrap_or(30)),
        Mode::Takeover => (mode, format, rooms.unwrap_or(10), seconds.unwrap_or(20)),
    };
    let plans = match mode {
        Some(m) => vec![plan(m, format.unwrap_or(Format::Json))],
        None => vec![
            plan(Mode::Full, Format::Json),
            plan(Mode::Full, Format::Binary),
            plan(Mode::Realtime, format.unwrap_or(Format::Json)),
        ],
    };
    anyhow::ensure!(
        mode != Some(Mode::Takeover) || bench_postgres().is_some(),
        "takeover needs LIDARSPACE_BENCH_POSTGRES (servers share only a PostgreSQL database)"
    );
    anyhow::ensure!(
        !watch_elsewhere || bench_postgres().is_some(),
        "--watch-elsewhere needs LIDARSPACE_BENCH_POSTGRES (servers share only a PostgreSQL database)"
    );
    Ok(Options {
        runs: runs.max(1),
        floats,
        watch_elsewhere,
        plans,
    })
}

/// One run's figures.
#[derive(Clone, Copy, Default)]
struct Figures {
    scans: usize,
    acked_per_s: f64,
    processed_per_s: f64,
    cpu_us_per_scan: f64,
    mb_per_room: f64,
    p50_ms: f64,
    p99_ms: f64,
    p999_ms: f64,
    max_ms: f64,
    refused: usize,
}

/// The release server on a fresh database; killed on drop.
struct Server {
    child: Child,
    base: String,
    /// Its `--database`.
    url: String,
    _dir: tempfile::TempDir,
    /// The PostgreSQL server and database of this run, dropped with it (None for a
    /// second server on another's database).
    postgres: Option<(String, String)>,
}

/// The PostgreSQL server to bench on (`LIDARSPACE_BENCH_POSTGRES`), if any.
fn bench_postgres() -> Option<String> {
    std::env::var("LIDARSPACE_BENCH_POSTGRES")
        .ok()
        .filter(|u| !u.is_empty())
        .map(|u| u.trim_end_matches('/').to_string())
}

/// Runs one SQL statement on the PostgreSQL server's `postgres` database.
fn psql(base: &str, sql: &str) -> anyhow::Result<()> {
    let status = Command::new("psql")
        .args([
            "-q",
            "-v",
            "ON_ERROR_STOP=1",
            "-d",
            &format!("{base}/postgres"),
            "-c",
            sql,
        ])
        .status()?;
    anyhow::ensure!(status.success(), "psql {sql}: {status}");
    Ok(())
}

impl Server {
    fn start() -> anyhow::Result<Server> {
        let dir = tempfile::tempdir()?;
        let db = dir.path().join("bench.db");
        let postgres = match bench_postgres() {
            Some(base) => {
                static RUN: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
                let run = RUN.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                let name = format!("lidarspace_bench_{}_{run}", std::process::id());
                psql(&base, &format!("CREATE DATABASE {name}"))?;
                Some((base, name))
            }
            None => None,
        };
        let url = match &postgres {
            Some((base, name)) => format!("{base}/{name}"),
            None => format!("sqlite://{}", db.display()),
        };
        Server::spawn(url, dir, postgres)
    }

    /// Another server on this one's (PostgreSQL) database.
    fn start_beside(&self) -> anyhow::Result<Server> {
        Server::spawn(self.url.clone(), tempfile::tempdir()?, None)
    }

    fn spawn(
        url: String,
        dir: tempfile::TempDir,
        postgres: Option<(String, String)>,
    ) -> anyhow::Result<Server> {
        let mut child = Command::new(env!("CARGO_BIN_EXE_lidarspace"))
            .args(["serve", "--bind", "127.0.0.1:0", "--admin-token", ADMIN])
            .arg("--database")
            .arg(&url)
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
        Ok(Server {
            child,
            base,
            url,
            _dir: dir,
            postgres,
        })
    }

    /// utime + stime, seconds (clock ticks of 1/100 s).
    fn cpu_seconds(&self) -> f64 {
        let stat =
            std::fs::read_to_string(format!("/proc/{}/stat", self.child.id())).unwrap_or_default();
        let fields: Vec<&str> = stat
            .rsplit(')')
            .next()
            .unwrap_or("")
            .split_whitespace()
            .collect();
        let ticks = |i: usize| -> f64 { fields.get(i).and_then(|v| v.parse().ok()).unwrap_or(0.0) };
        (ticks(11) + ticks(12)) / 100.0
    }

    /// Resident memory, bytes.
    fn rss_bytes(&self) -> f64 {
        let status = std::fs::read_to_string(format!("/proc/{}/status", self.child.id()))
            .unwrap_or_default();
        status
            .lines()
            .find_map(|l| l.strip_prefix("VmRSS:"))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
            .unwrap_or(0.0)
            * 1024.0
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        if let Some((base, name)) = &self.postgres
            && let Err(e) = psql(
                base,
                &format!("DROP DATABASE IF EXISTS {name} WITH (FORCE)"),
            )
        {
            eprintln!("dropping the bench database {name}: {e}");
        }
    }
}

/// One sensor's posts: (stamp of its newest scan, body).
type Posts = Vec<(f64, Bytes)>;

/// The scenario's scans as request bodies, per sensor index, `per_batch` scans per POST.
fn bodies(
    scenario: &Scenario,
    per_batch: usize,
    format: Format,
    floats: Floats,
) -> anyhow::Result<Vec<Posts>> {
    let index: HashMap<String, usize> = scenario
        .sensors
        .iter()
        .enumerate()
        .map(|(i, s)| (s.id.clone(), i))
        .collect();
    let mut out = vec![Vec::new(); scenario.sensors.len()];
    for batch in gateway::batches(scenario.clone(), 1, per_batch, 0.0) {
        let json = serde_json::to_vec(&batch.body)?;
        let decoded = wire::decode_json(&json).map_err(|e| anyhow::anyhow!("{e}"))?;
        let Some(sensor) = decoded.scans.first().and_then(|s| index.get(&s.sensor_id)) else {
            continue;
        };
        let body = match format {
            Format::Json if floats == Floats::Shortest => serde_json::to_vec(&wire::RecordBatch {
                scans: decoded
                    .scans
                    .into_iter()
                    .map(wire::ScanRecord::from)
                    .collect(),
            })?,
            Format::Json => json,
            Format::Binary => {
                wire::encode_binary(&decoded.scans).map_err(|e| anyhow::anyhow!("{e}"))?
            }
        };
        out[*sensor].push((batch.last_stamp, Bytes::from(body)));
    }
    Ok(out)
}

/// Rooms with the scenario's sensors: room ids.
async fn rooms(
    client: &reqwest::Client,
    base: &str,
    scenario: &Scenario,
    n: usize,
) -> anyhow::Result<Vec<String>> {
    let mut out = Vec::new();
    for r in 0..n {
        let room: Value = client
            .post(format!("{base}/api/v1/rooms"))
            .bearer_auth(ADMIN)
            .json(&json!({"name": format!("bench-{r}"), "width_m": 6.8, "depth_m": 5.2}))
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
        out.push(room_id);
    }
    Ok(out)
}

/// POSTs an empty JSON body as the admin and returns the JSON answer.
async fn post_admin(client: &reqwest::Client, url: String) -> anyhow::Result<Value> {
    Ok(client
        .post(url)
        .bearer_auth(ADMIN)
        .json(&json!({}))
        .send()
        .await?
        .json()
        .await?)
}

async fn open_session(
    client: &reqwest::Client,
    base: &str,
    room_id: &str,
) -> anyhow::Result<String> {
    let session = post_admin(client, format!("{base}/api/v1/rooms/{room_id}/sessions")).await?;
    Ok(session["id"].as_str().unwrap_or_default().to_string())
}

async fn close_session(
    client: &reqwest::Client,
    base: &str,
    session_id: &str,
) -> anyhow::Result<i64> {
    let closed = post_admin(client, format!("{base}/api/v1/sessions/{session_id}/close")).await?;
    Ok(closed["scans_processed"].as_i64().unwrap_or(0))
}

/// When each room became complete up to a stamp: (min over sensors of the newest posted
/// stamp, send time of the POST that raised it), increasing.
#[derive(Default)]
struct Timeline {
    newest: Vec<f64>,
    complete: Vec<(f64, Instant)>,
}

impl Timeline {
    fn posted(&mut self, sensor: usize, stamp: f64, at: Instant) {
        self.newest[sensor] = self.newest[sensor].max(stamp);
        let min = self.newest.iter().copied().fold(f64::INFINITY, f64::min);
        if self.complete.last().is_none_or(|(m, _)| min > *m) {
            self.complete.push((min, at));
        }
    }
    /// Send time of the earliest POST after which every sensor had a scan at or after `stamp`.
    fn completed(&self, stamp: f64) -> Option<Instant> {
        let i = self.complete.partition_point(|(m, _)| *m < stamp);
        self.complete.get(i).map(|(_, at)| *at)
    }
}

async fn run_once(
    mode: Mode,
    format: Format,
    floats: Floats,
    n_rooms: usize,
    seconds: usize,
    watch_elsewhere: bool,
) -> anyhow::Result<Figures> {
    let server = Server::start()?;
    let base = server.base.clone();
    let watcher = if watch_elsewhere {
        Some(server.start_beside()?)
    } else {
        None
    };
    let live_base = watcher.as_ref().map_or(base.clone(), |w| w.base.clone());
    let client = reqwest::Client::builder()
        .pool_max_idle_per_host(512)
        .build()?;
    let mut scenario = scenarios::three_rectangles();
    scenario.duration_s = seconds as f64;
    let per_batch = if mode == Mode::Full { 4 } else { 1 };
    let posts = Arc::new(bodies(&scenario, per_batch, format, floats)?);
    let scans_per_room = posts.iter().map(Vec::len).sum::<usize>() * per_batch;
    let sensor_count = posts.len();
    let room_ids = rooms(&client, &base, &scenario, n_rooms).await?;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let rss_before = server.rss_bytes();
    let mut sessions = Vec::new();
    for room_id in &room_ids {
        sessions.push(open_session(&client, &base, room_id).await?);
    }

    // Realtime: one live client per room, timing frames against the room's timeline.
    let timelines: Vec<Arc<Mutex<Timeline>>> = (0..n_rooms)
        .map(|_| {
            Arc::new(Mutex::new(Timeline {
                newest: vec![f64::NEG_INFINITY; sensor_count],
                complete: Vec::new(),
            }))
        })
        .collect();
    let latencies = Arc::new(Mutex::new(Vec::<f64>::new()));
    let early = Arc::new(Mutex::new(0usize));
    let mut clients = Vec::new();
    if mode == Mode::Realtime {
        for (room_id, timeline) in room_ids.iter().zip(&timelines) {
            let url = format!(
                "{}/api/v1/rooms/{room_id}/live",
                live_base.replacen("http", "ws", 1)
            );
            let mut request = url.into_client_request()?;
            request
                .headers_mut()
                .insert("authorization", format!("Bearer {ADMIN}").parse()?);
            let (mut ws, _) = tokio_tungstenite::connect_async(request).await?;
            let (timeline, latencies, early) = (timeline.clone(), latencies.clone(), early.clone());
            clients.push(tokio::spawn(async move {
                while let Some(Ok(msg)) = ws.next().await {
                    let arrived = Instant::now();
                    let Message::Text(text) = msg else { continue };
                    let Ok(event) = serde_json::from_str::<Value>(text.as_str()) else {
                        continue;
                    };
                    if event["type"] != "frame" {
                        continue;
                    }
                    let stamp = event["stamp"].as_f64().unwrap_or(0.0);
                    if stamp < 1.0 {
                        continue; // warm-up
                    }
                    let sent = timeline.lock().ok().and_then(|t| t.completed(stamp));
                    match sent {
                        Some(sent) if sent <= arrived => {
                            if let Ok(mut l) = latencies.lock() {
                                l.push((arrived - sent).as_secs_f64() * 1e3);
                            }
                        }
                        _ => {
                            if let Ok(mut e) = early.lock() {
                                *e += 1;
                            }
                        }
                    }
                }
            }));
        }
    }

    let cpu_before = server.cpu_seconds();
    let started = Instant::now();
    let first_stamp = posts
        .iter()
        .filter_map(|p| p.first().map(|(s, _)| *s))
        .fold(f64::INFINITY, f64::min);
    // Every room plays the same recording; real rooms' sensors are not in step with
    // each other's, so each room starts at its own (seeded) offset within a scan period.
    let room_offsets: Vec<f64> = {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_pcg::Pcg64::seed_from_u64(30);
        (0..sessions.len())
            .map(|_| rng.random_range(0.0..SCAN_PERIOD_S))
            .collect()
    };
    let mut tasks = Vec::new();
    for (room, session_id) in sessions.iter().enumerate() {
        for sensor in 0..sensor_count {
            let (client, posts, timeline) =
                (client.clone(), posts.clone(), timelines[room].clone());
            let offset = room_offsets[room];
            let url = format!("{base}/api/v1/sessions/{session_id}/scans");
            tasks.push(tokio::spawn(async move {
                let mut refused = 0usize;
                for (stamp, body) in &posts[sensor] {
                    if mode == Mode::Realtime {
                        let due = started
                            + Duration::from_secs_f64((stamp - first_stamp).max(0.0) + offset);
                        tokio::time::sleep_until(due.into()).await;
                    }
                    let sent = Instant::now();
                    if let Ok(mut t) = timeline.lock() {
                        t.posted(sensor, *stamp, sent);
                    }
                    let resp = client
                        .post(&url)
                        .bearer_auth(ADMIN)
                        .header("content-type", format.content_type())
                        .body(body.clone())
                        .send()
                        .await;
                    if !resp.map(|r| r.status().as_u16() == 202).unwrap_or(false) {
                        refused += 1;
                    }
                }
                refused
            }));
        }
    }
    let mut refused = 0;
    for t in tasks {
        refused += t.await?;
    }
    let acked = started.elapsed().as_secs_f64();
    let rss_live = server.rss_bytes();
    let mut closes = Vec::new();
    for session_id in sessions {
        let (client, base) = (client.clone(), base.clone());
        closes.push(tokio::spawn(async move {
            close_session(&client, &base, &session_id).await
        }));
    }
    let mut processed = 0;
    for c in closes {
        processed += c.await??;
    }
    let total = started.elapsed().as_secs_f64();
    let cpu = server.cpu_seconds() - cpu_before;
    drop(watcher);
    drop(server);
    for c in clients {
        c.abort();
    }
    let scans = n_rooms * scans_per_room;
    if processed as usize + refused * per_batch < scans {
        eprintln!("warning: {processed} of {scans} scans processed");
    }
    let mut lat = latencies.lock().map(|l| l.clone()).unwrap_or_default();
    lat.sort_by(f64::total_cmp);
    let pct = |p: f64| {
        if lat.is_empty() {
            f64::NAN
        } else {
            lat[((lat.len() - 1) as f64 * p).round() as usize]
        }
    };
    if mode == Mode::Realtime {
        eprintln!(
            "  ({} frames timed, {} emitted before their completing POST by the lag rule)",
            lat.len(),
            early.lock().map(|e| *e).unwrap_or(0)
        );
    }
    Ok(Figures {
        scans,
        acked_per_s: scans as f64 / acked,
        processed_per_s: scans as f64 / total,
        cpu_us_per_scan: cpu / scans as f64 * 1e6,
        mb_per_room: (rss_live - rss_before) / n_rooms as f64 / 1e6,
        p50_ms: pct(0.5),
        p99_ms: pct(0.99),
        p999_ms: pct(0.999),
        max_ms: pct(1.0),
        refused,
    })
}

/// A counter or gauge of a server's `/metrics` (0 when absent or unreachable).
async fn metric(client: &reqwest::Client, base: &str, name: &str) -> f64 {
    let Ok(resp) = client.get(format!("{base}/metrics")).send().await else {
        return 0.0;
    };
    let text = resp.text().await.unwrap_or_default();
    text.lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.trim().parse().ok())
        .unwrap_or(0.0)
}

/// Scans a session has processed, as the API says.
async fn processed(client: &reqwest::Client, base: &str, session_id: &str) -> i64 {
    let Ok(resp) = client
        .get(format!("{base}/api/v1/sessions/{session_id}"))
        .bearer_auth(ADMIN)
        .send()
        .await
    else {
        return -1;
    };
    let session: Value = resp.json().await.unwrap_or_default();
    session["scans_processed"].as_i64().unwrap_or(-1)
}

/// One takeover run (see the module doc): (all owned again, every room processing), seconds.
async fn takeover_once(
    format: Format,
    floats: Floats,
    n_rooms: usize,
    seconds: usize,
) -> anyhow::Result<(f64, f64)> {
    // The survivors: the first holds the database (dropped with it).
    let survivor = Server::start()?;
    let other = survivor.start_beside()?;
    let victim = survivor.start_beside()?;
    let client = reqwest::Client::builder()
        .pool_max_idle_per_host(512)
        .build()?;
    let mut scenario = scenarios::three_rectangles();
    scenario.duration_s = seconds as f64;
    let posts = Arc::new(bodies(&scenario, 1, format, floats)?);
    let room_ids = rooms(&client, &victim.base, &scenario, n_rooms).await?;
    let mut sessions = Vec::new();
    for room_id in &room_ids {
        sessions.push(open_session(&client, &victim.base, room_id).await?);
    }
    let bases = [survivor.base.clone(), other.base.clone()];
    let started = Instant::now();
    let first_stamp = posts
        .iter()
        .filter_map(|p| p.first().map(|(s, _)| *s))
        .fold(f64::INFINITY, f64::min);
    let mut tasks = Vec::new();
    for (room, session_id) in sessions.iter().enumerate() {
        for sensor in 0..posts.len() {
            let (client, posts) = (client.clone(), posts.clone());
            let url = format!(
                "{}/api/v1/sessions/{session_id}/scans",
                bases[(room + sensor) % 2]
            );
            tasks.push(tokio::spawn(async move {
                for (stamp, body) in &posts[sensor] {
                    let due = started + Duration::from_secs_f64((stamp - first_stamp).max(0.0));
                    tokio::time::sleep_until(due.into()).await;
                    let _ = client
                        .post(&url)
                        .bearer_auth(ADMIN)
                        .header("content-type", format.content_type())
                        .body(body.clone())
                        .send()
                        .await;
                }
            }));
        }
    }
    tokio::time::sleep(Duration::from_secs_f64(seconds as f64 / 2.0)).await;
    let mut at_kill = Vec::new();
    for session_id in &sessions {
        at_kill.push(processed(&client, &survivor.base, session_id).await);
    }
    let killed = Instant::now();
    drop(victim);
    let mut owned_s = None;
    let mut processing_s = None;
    while owned_s.is_none() || processing_s.is_none() {
        anyhow::ensure!(
            killed.elapsed() < Duration::from_secs(60),
            "no takeover within 60 s"
        );
        if owned_s.is_none() {
            let mut owned = 0.0;
            for base in &bases {
                owned += metric(&client, base, "lidarspace_sessions_owned").await;
            }
            if owned >= n_rooms as f64 {
                owned_s = Some(killed.elapsed().as_secs_f64());
            }
        }
        if processing_s.is_none() {
            let mut all = true;
            for (session_id, before) in sessions.iter().zip(&at_kill) {
                all &= processed(&client, &survivor.base, session_id).await > *before;
            }
            if all {
                processing_s = Some(killed.elapsed().as_secs_f64());
            }
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    for t in tasks {
        t.await?;
    }
    for session_id in &sessions {
        close_session(&client, &survivor.base, session_id).await?;
    }
    drop(other);
    drop(survivor);
    Ok((
        owned_s.unwrap_or(f64::NAN),
        processing_s.unwrap_or(f64::NAN),
    ))
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

fn row(label: &str, f: &Figures) {
    println!(
        "{label:<24} {:>7} {:>10.0} {:>10.0} {:>9.1} {:>8.2} {:>7.2} {:>7.2} {:>8.2} {:>7.1} {:>7}",
        f.scans,
        f.acked_per_s,
        f.processed_per_s,
        f.cpu_us_per_scan,
        f.mb_per_room,
        f.p50_ms,
        f.p99_ms,
        f.p999_ms,
        f.max_ms,
        f.refused
    );
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    if std::env::args().any(|a| a == "--list" || a == "--test") {
        return Ok(()); // `cargo test --all-targets` probes bench binaries; this one only runs under `cargo bench`.
    }
    let options = options()?;
    println!(
        "store: {}",
        match bench_postgres() {
            Some(base) => format!("PostgreSQL at {base}"),
            None => "SQLite".into(),
        }
    );
    println!(
        "{:<24} {:>7} {:>10} {:>10} {:>9} {:>8} {:>7} {:>7} {:>8} {:>7} {:>7}",
        "run",
        "scans",
        "acked/s",
        "stored/s",
        "CPU µs",
        "MB/room",
        "p50 ms",
        "p99 ms",
        "p99.9 ms",
        "max ms",
        "refused"
    );
    for (mode, format, n_rooms, seconds) in options.plans {
        if mode == Mode::Takeover {
            let mut owned = Vec::new();
            let mut processing = Vec::new();
            for i in 0..options.runs {
                let (o, p) = takeover_once(format, options.floats, n_rooms, seconds).await?;
                println!(
                    "takeover {n_rooms} rooms #{}: all owned again {o:.3} s after the kill, every room processing {p:.3} s",
                    i + 1
                );
                owned.push(o);
                processing.push(p);
            }
            println!(
                "takeover {n_rooms} rooms median: all owned {:.3} s, every room processing {:.3} s",
                median(owned),
                median(processing)
            );
            continue;
        }
        let floats = match (format, options.floats) {
            (Format::Json, Floats::Shortest) => " shortest",
            (Format::Json, Floats::Digits17) => " 17-digit",
            (Format::Binary, _) => "",
        };
        let name = format!(
            "{}{} {}{floats} {}x3",
            if options.watch_elsewhere { "x-" } else { "" },
            match mode {
                Mode::Full => "full",
                Mode::Realtime => "realtime",
                Mode::Takeover => "takeover",
            },
            format.name(),
            n_rooms
        );
        let mut runs = Vec::new();
        for i in 0..options.runs {
            let f = run_once(
                mode,
                format,
                options.floats,
                n_rooms,
                seconds,
                options.watch_elsewhere,
            )
            .await?;
            row(&format!("{name} #{}", i + 1), &f);
            runs.push(f);
        }
        let m = |get: fn(&Figures) -> f64| median(runs.iter().map(get).collect());
        row(
            &format!("{name} median"),
            &Figures {
                scans: runs[0].scans,
                acked_per_s: m(|f| f.acked_per_s),
                processed_per_s: m(|f| f.processed_per_s),
                cpu_us_per_scan: m(|f| f.cpu_us_per_scan),
                mb_per_room: m(|f| f.mb_per_room),
                p50_ms: m(|f| f.p50_ms),
                p99_ms: m(|f| f.p99_ms),
                p999_ms: m(|f| f.p999_ms),
                max_ms: m(|f| f.max_ms),
                refused: runs.iter().map(|f| f.refused).sum(),
            },
        );
    }
    Ok(())
}
