//! Shared helpers of the end-to-end tests: the real `lidarspace` binary on a
//! port-0 listener with its own temporary database.
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use serde_json::{Value, json};

pub mod gateway;
pub mod postgres;
pub mod ros;

pub const ADMIN: &str = "test-admin-7f3a9c1e5b2d8064a1f9e3c7b5d2";

pub struct Server {
    pub child: Child,
    pub base: String,
    pub db: PathBuf,
    pub client: reqwest::Client,
}

impl Server {
    /// Starts the binary on `db` (a file path) with extra arguments.
    pub fn start(db: &Path, extra: &[&str]) -> Server {
        Server::start_with_env(db, extra, &[])
    }

    /// [`Server::start`] with extra environment variables (secrets that never go on the command line).
    pub fn start_with_env(db: &Path, extra: &[&str], env: &[(&str, &str)]) -> Server {
        Server::start_url(&format!("sqlite://{}", db.display()), db, extra, env)
    }

    /// Starts the binary on a test database of either backend.
    pub fn start_on(db: &TestDb, extra: &[&str]) -> Server {
        Server::start_url(&db.url, &db.path, extra, &[])
    }

    fn start_url(url: &str, db: &Path, extra: &[&str], env: &[(&str, &str)]) -> Server {
        let mut child = Command::new(env!("CARGO_BIN_EXE_lidarspace"))
            .arg("serve")
            .args(["--bind", "127.0.0.1:0", "--admin-token", ADMIN])
            .arg("--database")
            .arg(url)
            .args(extra)
            .env(
                "RUST_LOG",
                std::env::var("TEST_SERVER_LOG").unwrap_or("warn".into()),
            )
            .envs(env.iter().copied())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("the lidarspace binary starts");
        let stdout = child.stdout.take().expect("stdout is piped");
        let mut lines = BufReader::new(stdout).lines();
        let base = loop {
            let line = lines
                .next()
                .expect("the server prints its address")
                .expect("stdout is readable");
            if let Some(addr) = line.strip_prefix("listening on ") {
                break addr.trim().to_string();
            }
        };
        // Keep draining stdout so the child never blocks on a full pipe.
        std::thread::spawn(move || for _ in lines {});
        Server {
            child,
            base,
            db: db.to_path_buf(),
            client: reqwest::Client::builder()
                .timeout(Duration::from_secs(60))
                .build()
                .expect("client"),
        }
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{}", self.base, path)
    }

    /// SIGKILL, as a crash would.
    pub fn kill(mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    pub async fn req(
        &self,
        method: reqwest::Method,
        path: &str,
        token: Option<&str>,
        body: Option<Value>,
    ) -> (u16, Value) {
        let mut rb = self.client.request(method, self.url(path));
        if let Some(t) = token {
            rb = rb.bearer_auth(t);
        }
        if let Some(b) = body {
            rb = rb.json(&b);
        }
        let resp = rb.send().await.expect("request is sent");
        let status = resp.status().as_u16();
        let text = resp.text().await.unwrap_or_default();
        (
            status,
            serde_json::from_str(&text).unwrap_or(Value::String(text)),
        )
    }

    pub async fn get(&self, path: &str, token: Option<&str>) -> (u16, Value) {
        self.req(reqwest::Method::GET, path, token, None).await
    }

    pub async fn post(&self, path: &str, token: Option<&str>, body: Value) -> (u16, Value) {
        self.req(reqwest::Method::POST, path, token, Some(body))
            .await
    }

    pub async fn put(&self, path: &str, token: Option<&str>, body: Value) -> (u16, Value) {
        self.req(reqwest::Method::PUT, path, token, Some(body))
            .await
    }

    /// A room with the given sensors (UTM-30LX geometry), returning its id.
    pub async fn room_with_sensors(&self, sensors: &[(&str, f64, f64, f64)]) -> String {
        let (status, room) = self
            .post(
                "/api/v1/rooms",
                Some(ADMIN),
                json!({"name": "lab", "width_m": 6.8, "depth_m": 5.2}),
            )
            .await;
        assert_eq!(status, 201, "{room}");
        let room_id = room["id"].as_str().expect("room id").to_string();
        for (id, x, y, theta) in sensors {
            let (status, body) = self
                .put(
                    &format!("/api/v1/rooms/{room_id}/sensors/{id}"),
                    Some(ADMIN),
                    utm30lx(*x, *y, *theta),
                )
                .await;
            assert_eq!(status, 201, "{body}");
        }
        room_id
    }

    /// A room of the 8 s `enter_and_leave` scenario with the paper room's zones
    /// and lines (`sim::paper_room_zones`), and the scenario.
    pub async fn zoned_room(&self) -> (String, lidarspace_core::sim::Scenario) {
        let mut scenario = lidarspace_core::sim::scenarios::enter_and_leave();
        scenario.duration_s = 8.0;
        let room = self.scenario_room(&scenario).await;
        for zone in lidarspace_core::sim::paper_room_zones() {
            let mut body = serde_json::to_value(&zone).expect("json");
            body.as_object_mut().expect("object").remove("id");
            let (status, answer) = self
                .post(&format!("/api/v1/rooms/{room}/zones"), Some(ADMIN), body)
                .await;
            assert_eq!(status, 201, "{answer}");
        }
        (room, scenario)
    }

    /// Plays a scenario (seed 3) into a new session of the room, closes it, and
    /// returns the session and its stored zone events (more than 5).
    pub async fn play_closed(
        &self,
        room: &str,
        scenario: lidarspace_core::sim::Scenario,
    ) -> (String, Vec<Value>) {
        let session = self.open_session(room).await;
        for b in lidarspace::gateway::batches(scenario, 3, 4, 0.0) {
            let (status, ack) = self
                .post(
                    &format!("/api/v1/sessions/{session}/scans"),
                    Some(ADMIN),
                    b.body,
                )
                .await;
            assert_eq!(status, 202, "{ack}");
        }
        let (status, _) = self
            .post(
                &format!("/api/v1/sessions/{session}/close"),
                Some(ADMIN),
                json!({}),
            )
            .await;
        assert_eq!(status, 200);
        let (_, page) = self
            .get(
                &format!("/api/v1/sessions/{session}/events?limit=10000"),
                Some(ADMIN),
            )
            .await;
        let events = page["events"].as_array().expect("events").clone();
        assert!(events.len() > 5, "only {} events", events.len());
        (session, events)
    }

    /// Posts every batch into the session, each acknowledged, then closes it; the
    /// closed session as the close answers it.
    pub async fn post_all_and_close(&self, session: &str, batches: &[Value]) -> Value {
        for body in batches {
            let (status, ack) = self
                .post(
                    &format!("/api/v1/sessions/{session}/scans"),
                    Some(ADMIN),
                    body.clone(),
                )
                .await;
            assert_eq!(status, 202, "{ack}");
        }
        let (status, closed) = self
            .post(
                &format!("/api/v1/sessions/{session}/close"),
                Some(ADMIN),
                json!({}),
            )
            .await;
        assert_eq!(status, 200, "{closed}");
        closed
    }

    /// A room with the sensors of a simulated scenario, returning its id.
    pub async fn scenario_room(&self, scenario: &lidarspace_core::sim::Scenario) -> String {
        let (status, room) = self
            .post(
                "/api/v1/rooms",
                Some(ADMIN),
                json!({"name": scenario.name, "width_m": 6.8, "depth_m": 5.2}),
            )
            .await;
        assert_eq!(status, 201, "{room}");
        let room_id = room["id"].as_str().expect("room").to_string();
        for sensor in &scenario.sensors {
            let (status, body) = self
                .put(
                    &format!("/api/v1/rooms/{room_id}/sensors/{}", sensor.id),
                    Some(ADMIN),
                    lidarspace::gateway::sensor_body(sensor),
                )
                .await;
            assert_eq!(status, 201, "{body}");
        }
        room_id
    }

    /// Opens a new session in the room, returning its id.
    pub async fn open_session(&self, room_id: &str) -> String {
        let (status, body) = self
            .post(
                &format!("/api/v1/rooms/{room_id}/sessions"),
                Some(ADMIN),
                json!({}),
            )
            .await;
        assert_eq!(status, 201, "{body}");
        body["id"].as_str().expect("session id").to_string()
    }

    /// Every stored point of a session as (track_id, t, x, y) in (t, track_id) order,
    /// following cursors with pages of `limit` points.
    pub async fn track_points(&self, session_id: &str, limit: usize) -> Vec<(u64, f64, f64, f64)> {
        let mut points = Vec::new();
        let mut cursor: Option<String> = None;
        loop {
            let mut path = format!("/api/v1/sessions/{session_id}/tracks?limit={limit}");
            if let Some(c) = &cursor {
                path.push_str(&format!("&cursor={c}"));
            }
            let (status, page) = self.get(&path, Some(ADMIN)).await;
            assert_eq!(status, 200, "{page}");
            for track in page["tracks"].as_array().expect("tracks") {
                let id = track["track_id"].as_u64().expect("id");
                for p in track["points"].as_array().expect("points") {
                    let f = |k: &str| p[k].as_f64().expect("a number");
                    points.push((id, f("t"), f("x"), f("y")));
                }
            }
            match page["next_cursor"].as_str() {
                Some(c) => cursor = Some(c.to_string()),
                None => break,
            }
        }
        points.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        points
    }

    pub async fn token(&self, scope: &str, room_id: &str) -> String {
        let (status, body) = self
            .post(
                "/api/v1/tokens",
                Some(ADMIN),
                json!({"scope": scope, "room_id": room_id, "name": "t"}),
            )
            .await;
        assert_eq!(status, 201, "{body}");
        body["token"].as_str().expect("token").to_string()
    }

    /// The value of the metric `name` (with its labels, if any) in the server's Prometheus text.
    pub async fn metric(&self, name: &str) -> f64 {
        let text = self
            .client
            .get(self.url("/metrics"))
            .bearer_auth(ADMIN)
            .send()
            .await
            .expect("metrics")
            .text()
            .await
            .expect("metrics text");
        text.lines()
            .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.trim().parse().ok())
            .unwrap_or_else(|| panic!("no {name} in {text}"))
    }

    /// Polls until the session has processed every accepted scan.
    pub async fn wait_processed(&self, session_id: &str) -> Value {
        for _ in 0..600 {
            let (_, s) = self
                .get(&format!("/api/v1/sessions/{session_id}"), Some(ADMIN))
                .await;
            if s["scans_processed"].as_i64().unwrap_or(-1) + s["scans_late"].as_i64().unwrap_or(0)
                >= s["scans_accepted"].as_i64().unwrap_or(i64::MAX)
            {
                return s;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        panic!("session {session_id} did not finish processing");
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub fn utm30lx(x: f64, y: f64, theta: f64) -> Value {
    json!({"model": "UTM-30LX", "angle_min": -2.356194490192345, "angle_max": 2.356194490192345,
           "angle_increment": 0.004363323129985824, "time_increment": 1.736e-05, "scan_time": 0.025,
           "range_min": 0.1, "range_max": 30.0, "pose": {"x": x, "y": y, "theta": theta}})
}

/// A scan of `n` beams all at `range`.
pub fn flat_scan(sensor_id: &str, stamp: f64, n: usize, range: f64) -> Value {
    json!({"sensor_id": sensor_id, "stamp": stamp, "ranges": vec![range; n]})
}

/// Which store a test's server runs on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    Sqlite,
    Postgres,
}

/// A test's own database: a SQLite file in a temporary directory, or a fresh database
/// on the test run's PostgreSQL ([`postgres`]).
pub struct TestDb {
    pub backend: Backend,
    /// The server's `--database`.
    pub url: String,
    /// The SQLite file (empty on PostgreSQL).
    pub path: PathBuf,
    _dir: Option<tempfile::TempDir>,
}

impl TestDb {
    pub fn new(backend: Backend) -> TestDb {
        match backend {
            Backend::Sqlite => {
                let (dir, path) = temp_db();
                TestDb {
                    backend,
                    url: format!("sqlite://{}", path.display()),
                    path,
                    _dir: Some(dir),
                }
            }
            Backend::Postgres => TestDb {
                backend,
                url: postgres::fresh_database(),
                path: PathBuf::new(),
                _dir: None,
            },
        }
    }

    /// The store the server uses, opened beside it (for checks of what it holds).
    pub async fn store(&self) -> lidarspace::store::Store {
        lidarspace::store::Store::open(&self.url)
            .await
            .expect("the test database opens")
    }
}

/// Runs a test written as `async fn name(backend: Backend)` once per backend, as the
/// tests `name::sqlite` and `name::postgres`.
#[macro_export]
macro_rules! on_both_backends {
    ($(#[$attr:meta])* $name:ident) => {
        mod $name {
            $(#[$attr])*
            async fn sqlite() {
                super::$name($crate::common::Backend::Sqlite).await
            }
            $(#[$attr])*
            async fn postgres() {
                super::$name($crate::common::Backend::Postgres).await
            }
        }
    };
}

/// A scenario's scans as gateway batch bodies (`per_batch` scans each), and how many scans they hold.
pub fn batch_bodies(
    scenario: &lidarspace_core::sim::Scenario,
    seed: u64,
    per_batch: usize,
) -> (Vec<Value>, u64) {
    let batches: Vec<Value> = lidarspace::gateway::batches(scenario.clone(), seed, per_batch, 0.0)
        .into_iter()
        .map(|b| b.body)
        .collect();
    let total = batches
        .iter()
        .map(|b| b["scans"].as_array().map_or(0, Vec::len) as u64)
        .sum();
    (batches, total)
}

/// A database path in a fresh temporary directory (kept alive by the returned guard).
pub fn temp_db() -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().expect("temp dir");
    let db = dir.path().join("lidarspace.db");
    (dir, db)
}

/// The JSON pointers of a problem+json body's `errors`.
pub fn pointers(problem: &Value) -> Vec<String> {
    problem["errors"]
        .as_array()
        .map(|e| {
            e.iter()
                .filter_map(|x| x["pointer"].as_str().map(String::from))
                .collect()
        })
        .unwrap_or_default()
}
