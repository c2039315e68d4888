//! Gateway benchmark: the room's three emulated devices (40 Hz UTM-30LX geometry, Hokuyo
//! SCIP 2.0 or SICK CoLa-A/B, drifting clocks) → the real `lidarspace gateway` process → the
//! real server. Per run it reports the gateway's CPU per sensor (user + system time of the
//! process over the streaming time) and its stamps against the emulators' true beam-0 host
//! times: worst and mean offset error and scan-to-scan jitter (RMS).
//!
//! `cargo bench -p lidarspace --bench gateway -- [--protocol scip|cola-a|cola-b] [--seconds 20] [--runs 3]`

#[path = "../../../tests/common/mod.rs"]
mod common;

use std::time::Duration;

use common::gateway::{Gateway, recorded, stamp_errors};
use common::{ADMIN, Server, temp_db};
use lidarspace_core::sim::scenarios;
use lidarspace_gateway::config::DriverKind;
use lidarspace_gateway::emulator::{Device, DeviceOptions, emulate_room, host_now};

struct Args {
    protocol: DriverKind,
    seconds: f64,
    runs: usize,
}

fn args() -> anyhow::Result<Args> {
    let mut args = Args {
        protocol: DriverKind::Scip,
        seconds: 20.0,
        runs: 3,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || {
            it.next()
                .ok_or_else(|| anyhow::anyhow!("{flag} needs a value"))
        };
        match flag.as_str() {
            "--protocol" => {
                args.protocol = match value()?.as_str() {
                    "scip" => DriverKind::Scip,
                    "cola-a" => DriverKind::ColaA,
                    "cola-b" => DriverKind::ColaB,
                    other => anyhow::bail!("--protocol {other}: scip, cola-a or cola-b"),
                }
            }
            "--seconds" => args.seconds = value()?.parse()?,
            "--runs" => args.runs = value()?.parse()?,
            // cargo bench passes --bench.
            "--bench" => {}
            other => anyhow::bail!("unknown argument {other}"),
        }
    }
    anyhow::ensure!(args.seconds >= 6.0, "--seconds must be at least 6");
    Ok(args)
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> anyhow::Result<()> {
    let args = args()?;
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!(
        "gateway bench: {} × 3 sensors at 40 Hz, {} s per run, {} runs; load average at start {}",
        args.protocol.name(),
        args.seconds,
        args.runs,
        load.split_whitespace()
            .take(3)
            .collect::<Vec<_>>()
            .join(" ")
    );
    for run in 1..=args.runs {
        let (_db_dir, db) = temp_db();
        let server = Server::start(&db, &[]);
        let mut scenario = scenarios::line();
        scenario.duration_s = scenario.empty_lead_s + args.seconds;
        let room = server.scenario_room(&scenario).await;
        let token = server.token("ingest", &room).await;
        let host_start = host_now() + 3.0;
        let options = [30.0, -25.0, 45.0]
            .map(|drift_ppm| DeviceOptions {
                protocol: args.protocol,
                drift_ppm,
                ..DeviceOptions::default()
            })
            .to_vec();
        let devices = emulate_room(scenario.clone(), run as u64, host_start, options).await?;
        let dir = tempfile::tempdir()?;
        let gateway = Gateway::start(dir.path(), &server.base, &room, &token, &devices);
        let cpu_start = gateway.cpu_seconds();
        let wall_start = host_now();
        tokio::time::sleep(Duration::from_secs_f64(
            (host_start + scenario.duration_s - host_now()).max(0.0),
        ))
        .await;
        let cpu = gateway.cpu_seconds() - cpu_start;
        let wall = host_now() - wall_start;
        let sent: Vec<_> = devices.iter().map(Device::sent).collect();
        let good: usize = sent
            .iter()
            .map(|s| s.iter().filter(|x| x.good()).count())
            .sum();
        // Let the last POSTs land, then read what the server stored.
        let mut session_id = String::new();
        for _ in 0..100 {
            tokio::time::sleep(Duration::from_millis(100)).await;
            let (_, list) = server
                .get(&format!("/api/v1/rooms/{room}/sessions"), Some(ADMIN))
                .await;
            if let Some(id) = list["sessions"][0]["id"].as_str() {
                session_id = id.to_string();
                let (_, s) = server
                    .get(&format!("/api/v1/sessions/{id}"), Some(ADMIN))
                    .await;
                if s["scans_accepted"].as_u64() >= Some(good as u64) {
                    break;
                }
            }
        }
        anyhow::ensure!(gateway.sigterm().success(), "the gateway failed");
        server.wait_processed(&session_id).await;
        let stored = recorded(&server, &session_id).await;
        let errors = stamp_errors(&devices, &sent, &stored);
        println!(
            "run {run}: CPU {:.2} % of a core per sensor ({cpu:.2} s over {wall:.1} s); stamps vs true clock over {} scans: worst {:.3} ms, mean {:+.3} ms, jitter {:.4} ms RMS",
            cpu / wall / 3.0 * 100.0,
            errors.scans,
            errors.worst * 1e3,
            errors.mean * 1e3,
            errors.jitter * 1e3,
        );
    }
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!(
        "load average at end {}",
        load.split_whitespace()
            .take(3)
            .collect::<Vec<_>>()
            .join(" ")
    );
    Ok(())
}
