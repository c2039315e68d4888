//! `lidarspace demo`: the server plus a simulated gateway streaming a room of walkers in real
//! time; with `--via scip|cola-a|cola-b` the scans go through emulated devices and the real
//! gateway (`lidarspace-gateway`) instead.

use std::time::{Duration, Instant};

use anyhow::{Context, ensure};
use lidarspace_core::sim::scenarios;
use serde_json::{Value, json};

use lidarspace_gateway::config::{DriverKind, GatewayConfig, SensorConfig};
use lidarspace_gateway::emulator::{DeviceOptions, emulate_room, host_now};

use crate::client::{ApiClient, ClientError};
use crate::config::Config;
use crate::gateway;

pub struct DemoOptions {
    pub bind: String,
    pub database_url: String,
    pub scenario: String,
    /// Sessions to record before stopping (0 = forever).
    pub sessions: usize,
    /// Playback speed of the simulated gateway (1 = real time).
    pub speed: f64,
    /// Emulated devices of this protocol and the real gateway carry the scans; None: the
    /// simulated gateway posts them.
    pub via: Option<DriverKind>,
}

pub async fn run(options: DemoOptions) -> anyhow::Result<()> {
    let scenario = scenarios::by_name(&options.scenario).with_context(|| {
        format!(
            "no scenario `{}`; try crowd_of_six, three_rectangles, face_to_face",
            options.scenario
        )
    })?;
    ensure!(
        options.speed.is_finite() && options.speed > 0.0,
        "--speed must be positive"
    );
    ensure!(
        options.via.is_none() || options.speed == 1.0,
        "--via streams through emulated devices, which run in real time: drop --speed"
    );
    let admin = crate::api::auth::random_hex(16).map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let listener = tokio::net::TcpListener::bind(&options.bind).await?;
    let addr = listener.local_addr()?;
    let base = format!("http://{addr}");
    let config = Config::new(&options.database_url, &admin);
    let server = tokio::spawn(crate::serve(listener, config, async {
        let _ = tokio::signal::ctrl_c().await;
    }));

    let api = ApiClient::new(&base, &admin)?;
    let call = |method: reqwest::Method, path: String, body: Option<Value>| {
        let api = &api;
        async move { api.call(method, &path, body).await }
    };
    let room = call(reqwest::Method::POST, "/api/v1/rooms".into(), Some(json!({"name": "demo lab", "width_m": scenario.room.width_m, "depth_m": scenario.room.depth_m}))).await?;
    let room_id = room["id"].as_str().context("room id")?.to_string();
    for sensor in &scenario.sensors {
        call(
            reqwest::Method::PUT,
            format!("/api/v1/rooms/{room_id}/sensors/{}", sensor.id),
            Some(gateway::sensor_body(sensor)),
        )
        .await?;
    }
    let token = |scope: &'static str| {
        call(
            reqwest::Method::POST,
            "/api/v1/tokens".into(),
            Some(json!({"scope": scope, "room_id": room_id, "name": "demo"})),
        )
    };
    let read = token("read").await?["token"]
        .as_str()
        .context("token")?
        .to_string();
    let ingest = token("ingest").await?["token"]
        .as_str()
        .context("token")?
        .to_string();
    let gateway_api = api.with_token(&ingest);
    println!("listening on {base}");
    println!("viewer: {base}/#token={read}&room={room_id}");
    println!("admin token: {admin}");

    let mut cycle = 0usize;
    loop {
        cycle += 1;
        let session = call(
            reqwest::Method::POST,
            format!("/api/v1/rooms/{room_id}/sessions"),
            Some(json!({})),
        )
        .await?;
        let session_id = session["id"].as_str().context("session id")?.to_string();
        if let Some(protocol) = options.via {
            let dir = std::env::temp_dir()
                .join(format!("lidarspace-demo-{}-{cycle}", std::process::id()));
            let ran = via_gateway(
                &scenario,
                cycle as u64,
                protocol,
                &base,
                &room_id,
                &ingest,
                &dir,
            )
            .await;
            let _ = std::fs::remove_dir_all(&dir);
            ran?;
            call(
                reqwest::Method::POST,
                format!("/api/v1/sessions/{session_id}/close"),
                Some(json!({})),
            )
            .await?;
            println!(
                "session {session_id} recorded through the {} gateway and closed",
                protocol.name()
            );
            if options.sessions != 0 && cycle >= options.sessions {
                break;
            }
            continue;
        }
        // Stamps start now: the pipeline runs on scan time; the clock only paces the gateway.
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)?
            .as_secs_f64();
        let offset = now - scenario.start_stamp;
        let batches = gateway::batches(scenario.clone(), cycle as u64, 4, offset);
        let started = Instant::now();
        for batch in batches {
            let due = Duration::from_secs_f64(((batch.last_stamp - now) / options.speed).max(0.0));
            tokio::time::sleep_until(tokio::time::Instant::from_std(started + due)).await;
            let path = format!("/api/v1/sessions/{session_id}/scans");
            match gateway_api
                .call(reqwest::Method::POST, &path, Some(batch.body))
                .await
            {
                Ok(_) => {}
                // Refused batches are told, not fatal: the demo runs on.
                Err(e @ ClientError::Problem { .. }) => {
                    tracing::warn!(error = %e, "the demo gateway's batch was refused");
                }
                Err(e) => return Err(e.into()),
            }
        }
        call(
            reqwest::Method::POST,
            format!("/api/v1/sessions/{session_id}/close"),
            Some(json!({})),
        )
        .await?;
        println!("session {session_id} recorded and closed");
        if options.sessions != 0 && cycle >= options.sessions {
            break;
        }
    }
    server.abort();
    Ok(())
}

/// One scenario run through emulated devices speaking `protocol` and the real gateway,
/// which posts to the room's open session; its spool lives in `dir`.
async fn via_gateway(
    scenario: &lidarspace_core::sim::Scenario,
    seed: u64,
    protocol: DriverKind,
    base: &str,
    room_id: &str,
    ingest: &str,
    dir: &std::path::Path,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir)?;
    let token_file = dir.join("token");
    std::fs::write(&token_file, ingest)?;
    let host_start = host_now() + 2.0;
    let options = vec![
        DeviceOptions {
            protocol,
            ..DeviceOptions::default()
        };
        scenario.sensors.len()
    ];
    let devices = emulate_room(scenario.clone(), seed, host_start, options).await?;
    let sensors = devices
        .iter()
        .zip(&scenario.sensors)
        .map(|(d, s)| SensorConfig {
            id: d.sensor_id.clone(),
            driver: protocol,
            address: d.addr.to_string(),
            baud: 115_200,
            intensities: false,
            range_min: (protocol != DriverKind::Scip).then_some(s.model.range_min),
            range_max: (protocol != DriverKind::Scip).then_some(s.model.range_max),
            pose: None,
        })
        .collect();
    let config = GatewayConfig {
        server: base.to_string(),
        room_id: room_id.to_string(),
        token_file: Some(token_file),
        spool_dir: dir.join("spool"),
        spool_max_bytes: 256 << 20,
        metrics_bind: "127.0.0.1:0".into(),
        max_scans_per_post: 12,
        drain_timeout_s: 5.0,
        // The demo registered the sensors with their poses already.
        register_sensors: false,
        sensors,
    };
    let end = host_start + scenario.duration_s + 1.0;
    let stop = async move {
        tokio::time::sleep(Duration::from_secs_f64((end - host_now()).max(0.0))).await;
    };
    lidarspace_gateway::run::run_until(config, stop)
        .await
        .map_err(anyhow::Error::msg)
}
