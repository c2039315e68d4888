//! `lidarspace demo`: the server plus a simulated gateway streaming a room of walkers in real time.

use std::time::{Duration, Instant};

use anyhow::{Context, ensure};
use lidarspace_core::sim::scenarios;
use serde_json::{Value, json};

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
