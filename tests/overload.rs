//! Overload: measure the ingest rate the server sustains, then offer several
//! times that from many concurrent gateways. The server must shed the excess
//! quickly (429/503 with `Retry-After`), keep answering reads and feeding a
//! live client, and lose nothing it acknowledged.
//!
//! Each simulated gateway owns one sensor and posts its scans in order, so no
//! scan is late and every acknowledged one must be processed.

mod common;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use common::{ADMIN, Server, temp_db, utm30lx};
use futures_util::StreamExt;
use serde_json::{Value, json};
use tokio::sync::Mutex;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

const ROOMS: usize = 2;
const SENSORS_PER_ROOM: usize = 24;
const SCANS_PER_BATCH: usize = 2;
const T0: f64 = 1765000000.0;
/// The flood offers this many times the calm request rate (at most; a gateway waits for its answer).
const FLOOD_FACTOR: f64 = 4.5;
/// In-order gateways of the calm phase.
const CALM_GATEWAYS: usize = 2;

/// What the gateways saw.
#[derive(Default)]
struct Tally {
    attempts: AtomicU64,
    acked_scans: AtomicU64,
    refused_429: AtomicU64,
    refused_503: AtomicU64,
    /// Latencies of 202s and of refusals, seconds.
    accepted_latency: Mutex<Vec<f64>>,
    refused_latency: Mutex<Vec<f64>>,
}

/// One gateway: its sensor's scans in order, each batch until acknowledged,
/// retrying refusals at once (ignoring `Retry-After`, to keep the pressure on).
/// With a `period`, it makes at most one attempt per period (the flood's pace).
#[allow(clippy::too_many_arguments)]
async fn gateway(
    client: reqwest::Client,
    url: String,
    token: String,
    sensor_id: String,
    next_batch: Arc<AtomicU64>,
    stop: Arc<AtomicBool>,
    period: Option<Duration>,
    tally: Arc<Tally>,
) {
    let mut pace = period.map(|p| {
        let mut interval = tokio::time::interval(p);
        interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        interval
    });
    let ranges = serde_json::to_string(&vec![3.0f32; 1081]).expect("json");
    while !stop.load(Ordering::Relaxed) {
        if let Some(pace) = &mut pace {
            pace.tick().await;
        }
        let k = next_batch.load(Ordering::Relaxed);
        // Built as text: the gateways must not be slower than the server they flood.
        let scans: Vec<String> = (0..SCANS_PER_BATCH)
            .map(|i| {
                let stamp = T0 + 0.025 * (k as usize * SCANS_PER_BATCH + i) as f64;
                format!(r#"{{"sensor_id":"{sensor_id}","stamp":{stamp},"ranges":{ranges}}}"#)
            })
            .collect();
        let body = format!(r#"{{"scans":[{}]}}"#, scans.join(","));
        let started = Instant::now();
        tally.attempts.fetch_add(1, Ordering::Relaxed);
        let resp = match client
            .post(&url)
            .bearer_auth(&token)
            .header("content-type", "application/json")
            .body(body)
            .send()
            .await
        {
            Ok(resp) => resp,
            Err(e) => panic!("request failed: {e}"),
        };
        let latency = started.elapsed().as_secs_f64();
        match resp.status().as_u16() {
            202 => {
                let ack: Value = resp.json().await.expect("ack");
                assert_eq!(ack["late"], 0, "{ack}");
                let accepted = ack["accepted"].as_u64().expect("accepted");
                assert_eq!(accepted, SCANS_PER_BATCH as u64, "{ack}");
                tally.acked_scans.fetch_add(accepted, Ordering::Relaxed);
                tally.accepted_latency.lock().await.push(latency);
                next_batch.fetch_add(1, Ordering::Relaxed);
            }
            status @ (429 | 503) => {
                let retry_after = resp
                    .headers()
                    .get("retry-after")
                    .and_then(|v| v.to_str().ok())
                    .and_then(|v| v.parse::<u64>().ok());
                assert!(
                    retry_after.is_some_and(|s| s >= 1),
                    "{status} without Retry-After"
                );
                if status == 429 {
                    tally.refused_429.fetch_add(1, Ordering::Relaxed);
                } else {
                    tally.refused_503.fetch_add(1, Ordering::Relaxed);
                }
                tally.refused_latency.lock().await.push(latency);
                if pace.is_none() {
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
            }
            other => panic!("{other}: {}", resp.text().await.unwrap_or_default()),
        }
    }
}

struct Room {
    id: String,
    session_id: String,
    ingest: String,
    read: String,
    sensors: Vec<String>,
}

async fn setup(s: &Server) -> Vec<Room> {
    let mut rooms = Vec::new();
    for r in 0..ROOMS {
        let (_, room) = s
            .post(
                "/api/v1/rooms",
                Some(ADMIN),
                json!({"name": format!("busy-{r}"), "width_m": 6.8, "depth_m": 5.2}),
            )
            .await;
        let id = room["id"].as_str().expect("room").to_string();
        let mut sensors = Vec::new();
        for i in 0..SENSORS_PER_ROOM {
            let sensor_id = format!("lrf-{i}");
            let x = 0.2 + 6.4 * (i as f64 / SENSORS_PER_ROOM as f64);
            let (status, _) = s
                .put(
                    &format!("/api/v1/rooms/{id}/sensors/{sensor_id}"),
                    Some(ADMIN),
                    utm30lx(x, 0.2, 1.57),
                )
                .await;
            assert_eq!(status, 201);
            sensors.push(sensor_id);
        }
        let (_, session) = s
            .post(
                &format!("/api/v1/rooms/{id}/sessions"),
                Some(ADMIN),
                json!({}),
            )
            .await;
        rooms.push(Room {
            session_id: session["id"].as_str().expect("session").to_string(),
            ingest: s.token("ingest", &id).await,
            read: s.token("read", &id).await,
            id,
            sensors,
        });
    }
    rooms
}

/// Runs `gateways` gateways (spread over the rooms' sensors) for `duration`; returns the tally.
async fn run_gateways(
    s: &Server,
    rooms: &[Room],
    next: &[Vec<Arc<AtomicU64>>],
    gateways: usize,
    period: Option<Duration>,
    duration: Duration,
) -> Arc<Tally> {
    let tally = Arc::new(Tally::default());
    let stop = Arc::new(AtomicBool::new(false));
    let client = reqwest::Client::builder()
        .timeout(Duration::from_secs(30))
        .pool_max_idle_per_host(256)
        .build()
        .expect("client");
    let mut tasks = Vec::new();
    for g in 0..gateways {
        let (r, i) = (g % ROOMS, g / ROOMS);
        let room = &rooms[r];
        tasks.push(tokio::spawn(gateway(
            client.clone(),
            s.url(&format!("/api/v1/sessions/{}/scans", room.session_id)),
            room.ingest.clone(),
            room.sensors[i].clone(),
            next[r][i].clone(),
            stop.clone(),
            period,
            tally.clone(),
        )));
    }
    tokio::time::sleep(duration).await;
    stop.store(true, Ordering::Relaxed);
    for t in tasks {
        t.await.expect("a gateway panicked");
    }
    tally
}

fn percentile(values: &mut [f64], p: f64) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    values.sort_by(f64::total_cmp);
    values[((values.len() - 1) as f64 * p).round() as usize]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_ingest_flood_is_shed_quickly_and_loses_nothing_acknowledged() {
    let started = Instant::now();
    let (_dir, db) = temp_db();
    // Tight caps so a test-sized flood reaches them: 16 ingest requests at once per server, 12 per
    // token; no rate limit, so the calm phase measures the server, not the limiter.
    let s = Server::start(
        &db,
        &[
            "--max-concurrent-ingest",
            "16",
            "--max-concurrent-per-token",
            "12",
            "--rate-limit",
            "0",
        ],
    );
    let rooms = setup(&s).await;
    let next: Vec<Vec<Arc<AtomicU64>>> = rooms
        .iter()
        .map(|r| {
            r.sensors
                .iter()
                .map(|_| Arc::new(AtomicU64::new(0)))
                .collect()
        })
        .collect();

    // 1. The sustainable rate: a few gateways, well under the caps. Two, so that on
    // 2 cores the flood's client can still offer several times their rate.
    let window = Duration::from_millis(1500);
    let calm = run_gateways(&s, &rooms, &next, CALM_GATEWAYS, None, window).await;
    let sustainable = calm.acked_scans.load(Ordering::Relaxed) as f64 / window.as_secs_f64();
    let calm_requests = calm.attempts.load(Ordering::Relaxed) as f64 / window.as_secs_f64();
    assert_eq!(
        (
            calm.refused_429.load(Ordering::Relaxed),
            calm.refused_503.load(Ordering::Relaxed)
        ),
        (0, 0),
        "refusals at a calm rate"
    );
    assert!(sustainable > 0.0);

    // 2. The flood: every sensor's gateway at once, retrying refusals quickly,
    //    while a reader polls and a live client listens.
    let live_frames = Arc::new(AtomicU64::new(0));
    let mut request = format!(
        "{}/api/v1/rooms/{}/live",
        s.base.replacen("http", "ws", 1),
        rooms[0].id
    )
    .into_client_request()
    .expect("request");
    request.headers_mut().insert(
        "authorization",
        format!("Bearer {}", rooms[0].read).parse().expect("header"),
    );
    let (mut ws, _) = tokio_tungstenite::connect_async(request)
        .await
        .expect("connects");
    let frames = live_frames.clone();
    let listener = tokio::spawn(async move {
        while let Some(Ok(msg)) = ws.next().await {
            if let Message::Text(text) = msg
                && text.contains("\"type\":\"frame\"")
            {
                frames.fetch_add(1, Ordering::Relaxed);
            }
        }
    });
    let reading = Arc::new(AtomicBool::new(true));
    let reader = {
        let (client, reading) = (s.client.clone(), reading.clone());
        let urls = [
            s.url(&format!("/api/v1/sessions/{}", rooms[0].session_id)),
            s.url(&format!("/api/v1/sessions/{}/people", rooms[1].session_id)),
        ];
        let token = rooms[0].read.clone();
        let token_1 = rooms[1].read.clone();
        tokio::spawn(async move {
            let mut latencies = Vec::new();
            while reading.load(Ordering::Relaxed) {
                for (url, token) in urls.iter().zip([&token, &token_1]) {
                    let t = Instant::now();
                    let status = client
                        .get(url)
                        .bearer_auth(token)
                        .send()
                        .await
                        .expect("read sent")
                        .status();
                    assert_eq!(status, 200, "a read during the flood");
                    latencies.push(t.elapsed().as_secs_f64());
                }
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            latencies
        })
    };
    let frames_before = live_frames.load(Ordering::Relaxed);
    let flood_window = Duration::from_secs(3);
    let gateways = ROOMS * SENSORS_PER_ROOM;
    let flood = run_gateways(
        &s,
        &rooms,
        &next,
        gateways,
        Some(Duration::from_secs_f64(
            gateways as f64 / (FLOOD_FACTOR * calm_requests),
        )),
        flood_window,
    )
    .await;
    let frames_during = live_frames.load(Ordering::Relaxed) - frames_before;
    reading.store(false, Ordering::Relaxed);
    let mut read_latency = reader.await.expect("reader");

    let offered = flood.attempts.load(Ordering::Relaxed) as f64 / flood_window.as_secs_f64();
    let flood_acked = flood.acked_scans.load(Ordering::Relaxed) as f64 / flood_window.as_secs_f64();
    let (r429, r503) = (
        flood.refused_429.load(Ordering::Relaxed),
        flood.refused_503.load(Ordering::Relaxed),
    );
    let mut refused = flood.refused_latency.lock().await.clone();
    let mut accepted = flood.accepted_latency.lock().await.clone();
    let (refused_p50, refused_p99, refused_max) = (
        percentile(&mut refused, 0.5),
        percentile(&mut refused, 0.99),
        percentile(&mut refused, 1.0),
    );
    let (accepted_p50, accepted_p99) = (
        percentile(&mut accepted, 0.5),
        percentile(&mut accepted, 0.99),
    );
    let (read_p50, read_max) = (
        percentile(&mut read_latency, 0.5),
        percentile(&mut read_latency, 1.0),
    );
    eprintln!(
        "overload: sustainable {sustainable:.0} scans/s ({calm_requests:.0} requests/s from {CALM_GATEWAYS} gateways); \
         flood offered {offered:.0} requests/s = {:.1}x the sustainable request rate from {} gateways, \
         {flood_acked:.0} scans/s acknowledged, {r429} x 429 and {r503} x 503; \
         refusal latency p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms; 202 latency p50 {:.1} ms, p99 {:.1} ms; \
         reads p50 {:.1} ms, max {:.1} ms; {frames_during} live frames during the flood",
        offered / calm_requests,
        ROOMS * SENSORS_PER_ROOM,
        refused_p50 * 1e3,
        refused_p99 * 1e3,
        refused_max * 1e3,
        accepted_p50 * 1e3,
        accepted_p99 * 1e3,
        read_p50 * 1e3,
        read_max * 1e3,
    );
    assert!(
        offered >= 3.0 * calm_requests,
        "the flood offered only {:.1}x the sustainable rate",
        offered / calm_requests
    );
    assert!(r429 + r503 > 0, "nothing was shed");
    assert!(refused_p99 < 0.25, "refusals are slow: p99 {refused_p99} s");
    assert!(read_max < 2.0, "a read took {read_max} s during the flood");
    assert!(
        frames_during > 0,
        "the live client got nothing during the flood"
    );

    // 3. Nothing acknowledged is lost: each session has processed exactly what was acknowledged.
    let acked_total =
        calm.acked_scans.load(Ordering::Relaxed) + flood.acked_scans.load(Ordering::Relaxed);
    let mut accepted_total = 0;
    for (room, next) in rooms.iter().zip(&next) {
        let acked: u64 = next
            .iter()
            .map(|n| n.load(Ordering::Relaxed) * SCANS_PER_BATCH as u64)
            .sum();
        let (status, closed) = s
            .post(
                &format!("/api/v1/sessions/{}/close", room.session_id),
                Some(ADMIN),
                json!({}),
            )
            .await;
        assert_eq!(status, 200, "{closed}");
        assert_eq!(closed["scans_accepted"], json!(acked), "{closed}");
        assert_eq!(closed["scans_processed"], json!(acked), "{closed}");
        assert_eq!(closed["scans_late"], json!(0), "{closed}");
        accepted_total += acked;
    }
    assert_eq!(accepted_total, acked_total);
    listener.abort();
    eprintln!("overload: test {:.1} s", started.elapsed().as_secs_f64());
}
