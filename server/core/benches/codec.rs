//! The journal codec's candidates: bytes per scan and encode/decode µs per
//! scan, on millimetre-quantised simulator scans (1081 beams, 3 sensors, people
//! walking) and on the CARMEN logs of `../shared/datasets/`.
//!
//! `cargo bench -p lidarspace-core --bench codec [-- RUNS]`: each candidate
//! encodes and decodes every scan of a data set RUNS times (default 5);
//! reported are the mean bytes per scan and the median over the runs of the
//! time per scan. Every decoded scan is checked bit for bit.

use std::time::Instant;

use lidarspace_core::carmen;
use lidarspace_core::codec::{self, Codec, RANGE_SCALE};
use lidarspace_core::sim::{Simulator, scenarios};

const CANDIDATES: [(&str, Codec); 11] = [
    ("raw f32", Codec::Raw),
    ("f32 + zstd 1", Codec::RawZstd(1)),
    ("f32 + zstd 3", Codec::RawZstd(3)),
    ("mm deltas varint", Codec::Quantised),
    ("mm deltas Rice", Codec::QuantisedRice),
    ("mm deltas + zstd -5", Codec::QuantisedZstd(-5)),
    ("mm deltas + zstd -1", Codec::QuantisedZstd(-1)),
    ("mm deltas + zstd 1", Codec::QuantisedZstd(1)),
    ("mm deltas + zstd 3", Codec::QuantisedZstd(3)),
    ("mm deltas + zstd 9", Codec::QuantisedZstd(9)),
    ("mm deltas + zstd 19", Codec::QuantisedZstd(19)),
];

/// Simulated scans as a SCIP gateway would send them: whole millimetres, no
/// return (the simulator's NaN and out-of-range values) kept as they are.
fn simulator_scans() -> Vec<Vec<f32>> {
    let mut scenario = scenarios::three_rectangles();
    scenario.duration_s = scenario.empty_lead_s + 8.0;
    Simulator::new(scenario, 7)
        .map(|s| {
            s.scan
                .ranges
                .iter()
                .map(|r| {
                    if r.is_finite() {
                        (*r as f64 * 1000.0).round() as f32 / 1000.0
                    } else {
                        *r
                    }
                })
                .collect()
        })
        .collect()
}

fn carmen_scans(file: &str) -> Option<Vec<Vec<f32>>> {
    // ../shared beside the repository (a clone; a worktree one level deeper).
    let text = ["../../..", "../../../.."].iter().find_map(|up| {
        let path = format!("{}/{up}/shared/datasets/{file}", env!("CARGO_MANIFEST_DIR"));
        std::fs::read_to_string(path).ok()
    })?;
    let log = carmen::parse_str(&text).ok()?;
    Some(log.scans.into_iter().map(|s| s.ranges).collect())
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn bench(name: &str, scans: &[Vec<f32>], runs: usize) {
    let beams = scans.first().map_or(0, |s| s.len());
    println!(
        "\n{name}: {} scans of {beams} beams ({} bytes as raw f32)",
        scans.len(),
        4 * beams
    );
    println!(
        "{:<22} {:>12} {:>8} {:>14} {:>14}",
        "candidate", "bytes/scan", "ratio", "encode µs/scan", "decode µs/scan"
    );
    for (label, candidate) in CANDIDATES {
        let mut encoded: Vec<Vec<u8>> = Vec::new();
        let (mut encode_us, mut decode_us) = (Vec::new(), Vec::new());
        for _ in 0..runs {
            let t = Instant::now();
            encoded = scans
                .iter()
                .map(|s| codec::encode(s, RANGE_SCALE, candidate))
                .collect();
            encode_us.push(t.elapsed().as_secs_f64() * 1e6 / scans.len() as f64);
            let t = Instant::now();
            let decoded: Vec<Vec<f32>> = encoded
                .iter()
                .map(|b| codec::decode(b).expect("decodes"))
                .collect();
            decode_us.push(t.elapsed().as_secs_f64() * 1e6 / scans.len() as f64);
            for (a, b) in decoded.iter().zip(scans) {
                assert!(
                    a.iter()
                        .map(|x| x.to_bits())
                        .eq(b.iter().map(|x| x.to_bits())),
                    "{label}: a scan did not round-trip"
                );
            }
        }
        let bytes = encoded.iter().map(Vec::len).sum::<usize>() as f64 / scans.len() as f64;
        println!(
            "{label:<22} {bytes:>12.1} {:>8.3} {:>14.2} {:>14.2}",
            bytes / (4 * beams) as f64,
            median(encode_us),
            median(decode_us)
        );
    }
}

fn main() {
    let runs = std::env::args()
        .skip(1)
        .find_map(|a| a.parse::<usize>().ok())
        .unwrap_or(5)
        .max(1);
    bench(
        "simulator, three_rectangles, mm-quantised",
        &simulator_scans(),
        runs,
    );
    for file in ["intel-corrected.log", "freiburg-079-corrected.log"] {
        match carmen_scans(file) {
            Some(scans) => bench(&format!("CARMEN {file}"), &scans, runs),
            None => println!("\n{file}: not readable, skipped"),
        }
    }
}
