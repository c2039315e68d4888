//! Ingest throughput over loopback: the real server binary, N rooms × 3 simulated
//! sensors, 4-scan JSON batches of 1081 beams, as fast as the server takes them.
//! The clock stops when every session is closed, i.e. when every scan is durable,
//! processed and its results stored.
//!
//! `cargo bench -p lidarspace --bench ingest` (set `ROOMS`, `SECONDS` to change the load).

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::Instant;

use lidarspace::gateway;
use lidarspace_core::sim::scenarios;
use serde_json::{Value, json};

const ADMIN: &str = "bench-admin";

fn env_or(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn cpu_seconds(pid: u32) -> f64 {
    // utime + stime from /proc/<pid>/stat, in clock ticks of 1/100 s.
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    let fields: Vec<&str> = stat
        .rsplit(')')
        .next()
        .unwrap_or("")
        .split_whitespace()
        .collect();
    let ticks: f64 = fields.get(11).and_then(|v| v.parse().ok()).unwrap_or(0.0)
        + fields.get(12).and_then(|v| v.parse().ok()).unwrap_or(0.0);
    ticks / 100.0
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    if std::env::args().any(|a| a == "--list" || a == "--test") {
        return Ok(()); // `cargo test --all-targets` probes bench binaries; this one only runs under `cargo bench`.
    }
    let rooms = env_or("ROOMS", 6);
    let seconds = env_or("SECONDS", 20);
    let dir = tempfile::tempdir()?;
    let db = dir.path().join("bench.db");
    let exe = env!("CARGO_BIN_EXE_lidarspace");
    let mut child = Command::new(exe)
        .args([
            "serve",
            "--bind",
            "127.0.0.1:0",
            "--admin-token",
            ADMIN,
            "--database",
        ])
        .arg(format!("sqlite://{}", db.display()))
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .spawn()?;
    let mut lines = BufReader::new(
        child
            .stdout
            .take()
            .ok_or_else(|| anyhow::anyhow!("no stdout"))?,
    )
    .lines();
    let base = loop {
        let line = lines
            .next()
            .ok_or_else(|| anyhow::anyhow!("server exited"))??;
        if let Some(a) = line.strip_prefix("listening on ") {
            break a.trim().to_string();
        }
    };
    std::thread::spawn(move || for _ in lines {});
    let client = reqwest::Client::new();

    let mut scenario = scenarios::three_rectangles();
    scenario.duration_s = seconds as f64;
    let bodies: Vec<bytes::Bytes> = gateway::batches(scenario.clone(), 1, 4, 0.0)
        .into_iter()
        .map(|b| bytes::Bytes::from(serde_json::to_vec(&b.body).unwrap_or_default()))
        .collect();
    let scans_per_room: usize = bodies.len() * 4;
    let mean_body = bodies.iter().map(|b| b.len()).sum::<usize>() / bodies.len().max(1);

    let mut sessions = Vec::new();
    for r in 0..rooms {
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
                .await?;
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

    let cpu_before = cpu_seconds(child.id());
    let started = Instant::now();
    let mut tasks = Vec::new();
    for session_id in sessions.clone() {
        let (client, base, bodies) = (client.clone(), base.clone(), bodies.clone());
        tasks.push(tokio::spawn(async move {
            let mut refused = 0usize;
            for body in bodies {
                let resp = client
                    .post(format!("{base}/api/v1/sessions/{session_id}/scans"))
                    .bearer_auth(ADMIN)
                    .header("content-type", "application/json")
                    .body(body)
                    .send()
                    .await;
                if !resp.map(|r| r.status().as_u16() == 202).unwrap_or(false) {
                    refused += 1;
                }
            }
            refused
        }));
    }
    let mut refused = 0;
    for t in tasks {
        refused += t.await?;
    }
    let acked = started.elapsed().as_secs_f64();
    let mut processed = 0i64;
    for session_id in &sessions {
        let closed: Value = client
            .post(format!("{base}/api/v1/sessions/{session_id}/close"))
            .bearer_auth(ADMIN)
            .json(&json!({}))
            .send()
            .await?
            .json()
            .await?;
        processed += closed["scans_processed"].as_i64().unwrap_or(0);
    }
    let total = started.elapsed().as_secs_f64();
    let cpu = cpu_seconds(child.id()) - cpu_before;
    let scans = rooms * scans_per_room;
    println!(
        "ingest: {rooms} rooms x 3 sensors, 4-scan JSON batches of 1081 beams (~{} kB each), {scans} scans",
        mean_body / 1000
    );
    println!(
        "  acknowledged (durable):      {:>8.0} scans/s  ({acked:.2} s, {refused} refused)",
        scans as f64 / acked
    );
    println!(
        "  durable + processed + stored:{:>8.0} scans/s  ({total:.2} s, {processed} processed)",
        scans as f64 / total
    );
    println!(
        "  server CPU: {:.1} µs per scan ({cpu:.2} s)",
        cpu / scans as f64 * 1e6
    );
    let _ = child.kill();
    Ok(())
}
