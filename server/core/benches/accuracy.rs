//! Accuracy of the pipeline on the simulated scenarios, next to the paper's Table 2.
//!
//! `cargo bench -p lidarspace-core --bench accuracy` (harness = false). Runs
//! every built-in scenario of the simulator (the paper's 6.8 × 5.2 m room, three
//! UTM-30LX) through `RoomPipeline` with default settings and prints, per
//! person, the mean error of the matched track (cm), then MOTA (0.3 m gate),
//! IDF1 and identity switches, and whether each bar is met:
//! every person ≤ 2.0 cm on the paper's five scenarios, ≤ 3.5 cm on the others;
//! MOTA ≥ 0.98 everywhere; no identity switch on the paper's five.
//! Exits with status 1 when one of these is missed.
//!
//! Then the harder real-room scenarios (`scenarios::harder`, issue #21), each
//! with the share of its frames each person was tracked in and its own bars,
//! reported but not (yet) failing the run: `crowd_of_twelve` MOTA ≥ 0.97 and
//! every person ≤ 3 cm; `running` no lost track (no identity switch, every
//! runner tracked in ≥ 99 % of their frames) and ≤ 3 cm; `standing_from_start`
//! the still person tracked in ≥ 98 % of their frames at ≤ 2 cm, no false
//! positive (ghost) once their track's report coast (`track_report_coast_s`, the
//! same for anyone who vanishes) after they left is over, MOTA ≥ 0.98; `child` and `sensor_goes_silent` the
//! others' ≤ 3.5 cm and MOTA ≥ 0.98; `arm_in_arm` both ≤ 3.5 cm, MOTA ≥ 0.98 and
//! no identity switch when they split; `carrying_box` MOTA ≥ 0.98, no false
//! positive (a ghost track for the box) and the free walker ≤ 3.5 cm (the
//! carrier's error is reported). `-- <name>` runs one scenario;
//! `LIDARSPACE_SETTINGS='{...}'` (JSON) overrides settings and `LIDARSPACE_SEED=n`
//! the simulator seed (default 1), for tuning; `LIDARSPACE_DIAG=1` prints where
//! errors come from, `LIDARSPACE_NO_ARMS=1` / `LIDARSPACE_NO_SWAY=1` simplify the walkers.

use lidarspace_core::eval::{Evaluation, Truth, evaluate, run_scenario};
use lidarspace_core::pipeline::Frame;
use lidarspace_core::sim::{Scenario, scenarios};

mod common;

/// The paper's Table 2 (distributed LRF system), cm, per scenario and person.
fn paper_error_cm(name: &str) -> &'static [f64] {
    match name {
        "line" => &[5.328],
        "rectangle" => &[6.613],
        "circle" => &[12.376],
        "face_to_face" => &[5.469, 5.717],
        "three_rectangles" => &[7.721, 8.286, 9.134],
        _ => &[],
    }
}

fn main() {
    let only: Option<String> = std::env::args().skip(1).find(|a| !a.starts_with('-'));
    // `cargo bench` passes --bench; `cargo test --all-targets` does not: then
    // this is a smoke run (one short scenario, no bars), as criterion does.
    let smoke = !std::env::args().any(|a| a == "--bench");
    let settings = common::settings_from_env();
    let paper_five = [
        "line",
        "rectangle",
        "circle",
        "face_to_face",
        "three_rectangles",
    ];
    let mut all_ok = true;
    let mut harder_missed = Vec::new();
    println!(
        "{:<18} {:>6} {:>12} {:>10} {:>7} {:>7} {:>5} {:>6}",
        "scenario", "person", "error_cm", "paper_cm", "MOTA", "IDF1", "IDSW", "bars"
    );
    let harder: Vec<&str> = scenarios::harder().iter().map(|s| s.name).collect();
    let list = scenarios::for_bench_with_harder(only.as_deref(), smoke);
    for mut scenario in list {
        // Tuning aids: remove the walkers' sway or arms to see what they cost.
        for w in &mut scenario.walkers {
            if std::env::var("LIDARSPACE_NO_SWAY").is_ok() {
                w.sway_m = 0.0;
            }
            if std::env::var("LIDARSPACE_NO_ARMS").is_ok() {
                w.arm_radius_m = 0.001;
                w.arm_swing_m = 0.0;
            }
        }
        let seed = std::env::var("LIDARSPACE_SEED")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(1);
        let (frames, truth) = run_scenario(&scenario, seed, &settings);
        let e = evaluate(&frames, &truth, 0.3);
        if std::env::var("LIDARSPACE_DIAG").is_ok() {
            diagnose(&frames, &truth);
        }
        let is_paper = paper_five.contains(&scenario.name);
        let error_bar = if is_paper { 2.0 } else { 3.5 };
        let paper = paper_error_cm(scenario.name);
        let errors_ok = e
            .mean_error_cm
            .iter()
            .all(|m| m.is_some_and(|m| m <= error_bar));
        let is_harder = harder.contains(&scenario.name);
        // A track still reports a vanished person this long (as through an occlusion).
        let coast_s = settings.track_report_coast_s + settings.frame_interval_s;
        let ok = if is_harder {
            let ok = harder_bars_met(&scenario, &frames, &truth, &e, coast_s);
            if !ok {
                harder_missed.push(scenario.name);
            }
            ok
        } else {
            errors_ok && e.mota >= 0.98 && (!is_paper || e.id_switches == 0)
        };
        all_ok &= ok || is_harder;
        for (p, m) in e.mean_error_cm.iter().enumerate() {
            let paper_cm = paper
                .get(p)
                .map(|v| format!("{v:.3}"))
                .unwrap_or_else(|| "-".into());
            let error = m
                .map(|m| format!("{m:.3}"))
                .unwrap_or_else(|| "never".into());
            if p == 0 {
                println!(
                    "{:<18} {:>6} {:>12} {:>10} {:>7.4} {:>7.4} {:>5} {:>6}",
                    scenario.name,
                    format!("P{}", p + 1),
                    error,
                    paper_cm,
                    e.mota,
                    e.idf1,
                    e.id_switches,
                    if ok { "met" } else { "MISSED" }
                );
            } else {
                println!(
                    "{:<18} {:>6} {:>12} {:>10}",
                    "",
                    format!("P{}", p + 1),
                    error,
                    paper_cm
                );
            }
        }
        println!(
            "{:<18} misses {} false positives {} of {} truths over {} frames, MOTP {:.3} cm",
            "", e.misses, e.false_positives, e.truths, e.frames, e.motp_cm
        );
        if scenario.name == "carrying_box" {
            print_carrier_error(&scenario, &frames, &truth);
        }
        if is_harder {
            let shares: Vec<String> = tracked_shares(&e)
                .iter()
                .enumerate()
                .map(|(p, share)| format!("P{} {:.1} %", p + 1, 100.0 * share))
                .collect();
            println!(
                "{:<18} tracked in: {}; false positives after someone left: {} (from {coast_s} s after: {})",
                "",
                shares.join(", "),
                false_positives_after_leaving(&scenario, &frames, &truth, 0.0),
                false_positives_after_leaving(&scenario, &frames, &truth, coast_s)
            );
        }
    }
    if !harder_missed.is_empty() {
        println!(
            "harder scenarios' bars missed: {}",
            harder_missed.join(", ")
        );
    }
    if smoke {
        println!("smoke run (no --bench): bars not checked");
        return;
    }
    if !all_ok {
        println!("some bars were missed");
        std::process::exit(1);
    }
    println!("all bars met");
}

/// Share of each person's frames in which they were matched to a track.
fn tracked_shares(e: &Evaluation) -> Vec<f64> {
    e.present_frames
        .iter()
        .zip(&e.matched_frames)
        .map(|(&n, &m)| if n > 0 { m as f64 / n as f64 } else { 0.0 })
        .collect()
}

/// Reported people not matched to anyone in the frames from `after_s` after a
/// walker left (ghosts where they were, or anywhere), summed over those frames.
fn false_positives_after_leaving(
    scenario: &Scenario,
    frames: &[Frame],
    truth: &[Truth],
    after_s: f64,
) -> usize {
    let left_at = after_s
        + scenario
            .walkers
            .iter()
            .map(|w| scenario.entered_stamp() + w.appears_after_s + w.stays_for_s)
            .filter(|t| t.is_finite())
            .fold(f64::INFINITY, f64::min);
    let after: Vec<usize> = (0..frames.len())
        .filter(|&k| frames[k].stamp >= left_at)
        .collect();
    let Some(&first) = after.first() else {
        return 0;
    };
    evaluate(&frames[first..], &truth[first..], 0.3).false_positives
}

/// The bars of the harder scenarios (see the module doc).
fn harder_bars_met(
    scenario: &Scenario,
    frames: &[Frame],
    truth: &[Truth],
    e: &Evaluation,
    coast_s: f64,
) -> bool {
    let errors_within = |bar: f64| e.mean_error_cm.iter().all(|m| m.is_some_and(|m| m <= bar));
    let shares = tracked_shares(e);
    match scenario.name {
        "crowd_of_twelve" => e.mota >= 0.97 && errors_within(3.0),
        "running" => e.id_switches == 0 && shares.iter().all(|&s| s >= 0.99) && errors_within(3.0),
        "arm_in_arm" => e.mota >= 0.98 && e.id_switches == 0 && errors_within(3.5),
        // The carrier's error is reported, not barred (the box shifts the blob
        // ahead of the torso); the other walker ≤ 3.5 cm and no ghost for the box.
        "carrying_box" => {
            e.mota >= 0.98
                && e.false_positives == 0
                && e.mean_error_cm
                    .iter()
                    .skip(1)
                    .all(|m| m.is_some_and(|m| m <= 3.5))
        }
        "standing_from_start" => {
            shares.first().is_some_and(|&s| s >= 0.98)
                && e.mean_error_cm
                    .first()
                    .is_some_and(|m| m.is_some_and(|m| m <= 2.0))
                && false_positives_after_leaving(scenario, frames, truth, coast_s) == 0
                && e.mota >= 0.98
        }
        _ => e.mota >= 0.98 && errors_within(3.5),
    }
}

/// Where the box carrier's error comes from: the nearest report's mean error
/// (within the 0.3 m gate) while the box is carried and while it is not, and
/// its mean offset along and across the walker's facing direction.
fn print_carrier_error(scenario: &Scenario, frames: &[Frame], truth: &[Truth]) {
    let Some((carrier, held)) = scenario
        .walkers
        .iter()
        .enumerate()
        .find_map(|(i, w)| w.carrying.map(|b| (i, b)))
    else {
        return;
    };
    let w = &scenario.walkers[carrier];
    // (count, |error|, along, across) while carried and while not.
    let mut sums = [(0usize, 0.0, 0.0, 0.0); 2];
    for (f, t) in frames.iter().zip(truth) {
        let Some((_, q)) = t.iter().find(|(id, _)| *id == carrier) else {
            continue;
        };
        let Some((d, dx, dy)) = f
            .people
            .iter()
            .map(|p| {
                let (dx, dy) = (p.x - q.x, p.y - q.y);
                ((dx * dx + dy * dy).sqrt(), dx, dy)
            })
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .filter(|m| m.0 < 0.3)
        else {
            continue;
        };
        let walker_time = f.stamp - scenario.entered_stamp() - w.appears_after_s;
        let forward = w.body_at(walker_time).forward;
        let s = &mut sums[usize::from(!held.is_carried(walker_time))];
        s.0 += 1;
        s.1 += d;
        s.2 += dx * forward.x + dy * forward.y;
        s.3 += -dx * forward.y + dy * forward.x;
    }
    for (label, (n, abs, along, across)) in ["carrying", "not carrying"].iter().zip(sums) {
        let n = n.max(1) as f64;
        println!(
            "{:<18} P{} {label}: error {:.2} cm, offset along its facing {:+.2} cm, across {:+.2} cm",
            "",
            carrier + 1,
            100.0 * abs / n,
            100.0 * along / n,
            100.0 * across / n
        );
    }
}

/// Mean signed error along and across each person's velocity (tuning aid).
fn diagnose(frames: &[lidarspace_core::pipeline::Frame], truth: &[lidarspace_core::eval::Truth]) {
    let (mut along, mut across, mut along_abs, mut across_abs, mut n) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for (f, t) in frames.iter().zip(truth) {
        for p in &f.people {
            let Some(q) = t.iter().map(|(_, q)| q).min_by(|a, b| {
                let da = (a.x - p.x).powi(2) + (a.y - p.y).powi(2);
                let db = (b.x - p.x).powi(2) + (b.y - p.y).powi(2);
                da.total_cmp(&db)
            }) else {
                continue;
            };
            let speed = (p.vx * p.vx + p.vy * p.vy).sqrt();
            if speed < 0.3 {
                continue;
            }
            let (ux, uy) = (p.vx / speed, p.vy / speed);
            let (dx, dy) = (p.x - q.x, p.y - q.y);
            let a = dx * ux + dy * uy;
            let c = -dx * uy + dy * ux;
            along += a;
            across += c;
            along_abs += a.abs();
            across_abs += c.abs();
            n += 1.0;
        }
    }
    // Per person: spans where the nearest report is more than 5 cm off.
    let t0 = frames.first().map(|f| f.stamp).unwrap_or(0.0);
    for p in 0..truth
        .iter()
        .flat_map(|t| t.iter().map(|(id, _)| id + 1))
        .max()
        .unwrap_or(0)
    {
        let mut spans: Vec<(f64, f64, f64)> = Vec::new();
        for (f, t) in frames.iter().zip(truth) {
            let Some((_, q)) = t.iter().find(|(id, _)| *id == p) else {
                continue;
            };
            let d = f
                .people
                .iter()
                .map(|r| ((r.x - q.x).powi(2) + (r.y - q.y).powi(2)).sqrt())
                .fold(f64::INFINITY, f64::min);
            if d > 0.05 {
                match spans.last_mut() {
                    Some(s) if f.stamp - s.1 < 0.1 => {
                        s.1 = f.stamp;
                        s.2 = s.2.max(d);
                    }
                    _ => spans.push((f.stamp, f.stamp, d)),
                }
            }
        }
        let text: Vec<String> = spans
            .iter()
            .take(8)
            .map(|s| {
                format!(
                    "{:.2}-{:.2}s max {:.0}cm",
                    s.0 - t0,
                    s.1 - t0,
                    100.0 * s.2.min(9.99)
                )
            })
            .collect();
        println!("  P{} off >5cm: {}", p + 1, text.join(", "));
    }
    // Tracks never near any truth (ghosts): where and when.
    let mut ghosts: std::collections::BTreeMap<u64, (usize, f64, f64, f64)> = Default::default();
    for (f, t) in frames.iter().zip(truth) {
        for p in &f.people {
            let near = t
                .iter()
                .any(|(_, q)| (q.x - p.x).powi(2) + (q.y - p.y).powi(2) < 0.09);
            if !near {
                let g = ghosts.entry(p.track_id).or_insert((0, 0.0, 0.0, f.stamp));
                g.0 += 1;
                g.1 += p.x;
                g.2 += p.y;
            }
        }
    }
    for (id, (count, x, y, first)) in ghosts {
        println!(
            "  ghost track {id}: {count} frames around ({:.2}, {:.2}) from t={:.2}",
            x / count as f64,
            y / count as f64,
            first - frames.first().map(|f| f.stamp).unwrap_or(0.0)
        );
    }
    if n > 0.0 {
        println!(
            "  diag: along {:+.2} cm (|{:.2}|), across {:+.2} cm (|{:.2}|)",
            100.0 * along / n,
            100.0 * along_abs / n,
            100.0 * across / n,
            100.0 * across_abs / n
        );
    }
}
