//! Import benchmark: a simulated room's scans (3 UTM-30LX at 40 Hz, 1081 beams) written as a
//! ROS 1 bag and a ROS 2 MCAP file by the Python `rosbags` package, then imported with the
//! real `lidarspace import rosbag|mcap` into the real server, into a room with the same
//! sensors. Per run and format it reports the file size and the import's scans per second
//! (wall time of the import process, which posts, waits for every 202, closes the session
//! and reads the map).
//!
//! Needs the interop clients (`bash .ci/interop-clients`).
//! `cargo bench -p lidarspace --bench import -- [--seconds 120] [--runs 3]`

#[path = "../../../tests/common/mod.rs"]
mod common;

use std::time::Instant;

use common::{ADMIN, Server, ros, temp_db};
use lidarspace_core::sim::scenarios;

fn args() -> anyhow::Result<(f64, usize)> {
    let (mut seconds, mut runs) = (120.0, 3);
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || {
            it.next()
                .ok_or_else(|| anyhow::anyhow!("{flag} needs a value"))
        };
        match flag.as_str() {
            "--seconds" => seconds = value()?.parse()?,
            "--runs" => runs = value()?.parse()?,
            // cargo bench passes --bench.
            "--bench" => {}
            other => anyhow::bail!("unknown argument {other}"),
        }
    }
    anyhow::ensure!(seconds >= 1.0 && runs >= 1, "--seconds ≥ 1, --runs ≥ 1");
    Ok((seconds, runs))
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> anyhow::Result<()> {
    let (seconds, runs) = args()?;
    let mut scenario = scenarios::face_to_face();
    scenario.duration_s = seconds;
    let dir = tempfile::tempdir()?;
    let (_, sent) = ros::nanosecond_batches(&scenario, 5);
    let (bag, mcap) = ros::write_bags(dir.path(), &scenario, &sent);
    println!(
        "{} scans ({seconds} s of 3 sensors at 40 Hz); bag {:.1} MB, MCAP {:.1} MB",
        sent.len(),
        std::fs::metadata(&bag)?.len() as f64 / 1e6,
        std::fs::metadata(&mcap)?.len() as f64 / 1e6
    );
    println!("| run | format | seconds | scans/s |\n|---|---|---|---|");
    for run in 1..=runs {
        for (format, file) in [("rosbag", &bag), ("mcap", &mcap)] {
            let (_db_dir, db) = temp_db();
            let server = Server::start(&db, &[]);
            let room = server.scenario_room(&scenario).await;
            let started = Instant::now();
            let out = std::process::Command::new(env!("CARGO_BIN_EXE_lidarspace"))
                .args(["import", format])
                .arg(file)
                .args([
                    "--room",
                    &room,
                    "--quiet",
                    "--server",
                    &server.base,
                    "--token",
                    ADMIN,
                ])
                .output()?;
            let elapsed = started.elapsed().as_secs_f64();
            anyhow::ensure!(
                out.status.success(),
                "{format}: {}",
                String::from_utf8_lossy(&out.stderr)
            );
            println!(
                "| {run} | {format} | {elapsed:.2} | {:.0} |",
                sent.len() as f64 / elapsed
            );
        }
    }
    Ok(())
}
