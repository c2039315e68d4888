//! Counting accuracy of zones on the simulated scenarios.
//!
//! `cargo bench -p lidarspace-core --bench zones` (harness = false). Runs every
//! built-in scenario, then the harder ones of `scenarios::harder` (issue #21),
//! through `RoomPipeline` with default settings, evaluates the
//! paper room's zones and lines (`sim::paper_room_zones`) on the tracks and, with
//! the same evaluator, on the simulator's ground truth at the same stamps, and
//! prints per scenario: frames, the share of (frame, polygon) pairs whose
//! occupancy is exact (and, informative, within one frame of the truth's), and each line's counts in/out tracked vs true. Bars:
//! every line count within 1 % and occupancy exact in ≥ 99 % of frames; exits
//! with status 1 when one is missed. `-- <name>` runs one scenario;
//! `LIDARSPACE_SEEDS=n` runs seeds 1..=n (default 3); `LIDARSPACE_DIAG=1` prints
//! the frames whose occupancy differs; `LIDARSPACE_SETTINGS='{...}'` (JSON)
//! overrides pipeline settings, for tuning.

use lidarspace_core::eval::{Truth, run_scenario, truth_frames, zone_agreement};
use lidarspace_core::pipeline::Frame;
use lidarspace_core::sim::{paper_room_zones, scenarios};
use lidarspace_core::zones::{ZoneEvaluator, ZoneSettings};

mod common;

fn main() {
    let only: Option<String> = std::env::args().skip(1).find(|a| !a.starts_with('-'));
    // Without --bench (`cargo test --all-targets`) this is a smoke run: one short scenario, no bars.
    let smoke = !std::env::args().any(|a| a == "--bench");
    let seeds: u64 = std::env::var("LIDARSPACE_SEEDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(if smoke { 1 } else { 3 });
    let settings = common::settings_from_env();
    let zones = paper_room_zones();
    let zone_settings = ZoneSettings::default();
    let mut all_ok = true;
    println!(
        "{:<18} {:>4} {:>6} {:>10} {:>10}  lines: id tracked in/out vs true in/out",
        "scenario", "seed", "frames", "occ_exact", "occ_±1fr"
    );
    for scenario in scenarios::for_bench_with_harder(only.as_deref(), smoke) {
        for seed in 1..=seeds {
            let (frames, truth) = run_scenario(&scenario, seed, &settings);
            let agreement = zone_agreement(&zones, &zone_settings, &frames, &truth);
            let occupancy = agreement.occupancy_exact_fraction();
            let worst = agreement.worst_crossing_error();
            let ok = occupancy >= 0.99 && worst <= 0.01;
            all_ok &= ok;
            let lines: Vec<String> = agreement
                .crossings
                .iter()
                .map(|l| {
                    let ((ti, to), (ri, ro)) = (l.tracked, l.truth);
                    format!("{}: {ti}/{to} vs {ri}/{ro}", l.line_id)
                })
                .collect();
            println!(
                "{:<18} {:>4} {:>6} {:>9.2}% {:>9.2}%  {}  {}",
                scenario.name,
                seed,
                agreement.frames,
                occupancy * 100.0,
                agreement.occupancy_within_a_frame_fraction() * 100.0,
                lines.join(", "),
                if ok { "met" } else { "MISSED" }
            );
            if std::env::var("LIDARSPACE_DIAG").is_ok() {
                diagnose(&zones, &zone_settings, &frames, &truth);
            }
        }
    }
    if smoke {
        println!("smoke run (no --bench): bars not checked");
        return;
    }
    if !all_ok {
        println!("some bars MISSED");
        std::process::exit(1);
    }
    println!("all bars met");
}

/// Prints each frame where a polygon's occupancy differs: tracked and true ids inside.
fn diagnose(
    zones: &[lidarspace_core::zones::ZoneDefinition],
    settings: &ZoneSettings,
    frames: &[Frame],
    truth: &[Truth],
) {
    let mut tracked = ZoneEvaluator::new(settings.clone(), zones.to_vec());
    let mut real = ZoneEvaluator::new(settings.clone(), zones.to_vec());
    for (frame, true_frame) in frames.iter().zip(truth_frames(frames, truth)) {
        let (t, r) = (tracked.evaluate(frame), real.evaluate(&true_frame));
        for (who, evaluated, f) in [("tracked", &t, frame), ("true", &r, &true_frame)] {
            for e in &evaluated.events {
                if let lidarspace_core::zones::EventKind::Crossing { direction } = &e.kind {
                    let at = f.people.iter().find(|p| Some(p.track_id) == e.track_id);
                    println!(
                        "  {:.3} line {}: {who} crossing {direction:?} by {:?} at {:?}",
                        e.stamp,
                        e.zone_id,
                        e.track_id,
                        at.map(|p| (p.x, p.y))
                    );
                }
            }
        }
        for (tc, rc) in t.counts.iter().zip(&r.counts) {
            if tc.occupancy != rc.occupancy {
                let at = |f: &Frame| -> Vec<String> {
                    f.people
                        .iter()
                        .map(|p| format!("{}@({:.3},{:.3})", p.track_id, p.x, p.y))
                        .collect()
                };
                println!(
                    "  {:.3} zone {}: tracked {:?} true {:?}  people {:?} truth {:?}",
                    frame.stamp,
                    tc.zone_id,
                    tc.track_ids,
                    rc.track_ids,
                    at(frame),
                    at(&true_frame)
                );
            }
        }
    }
}
