//! Pipeline throughput in scans per second (criterion).
//!
//! `cargo bench -p lidarspace-core --bench pipeline`; "elem/s" = scans/s. The
//! scans (3 sensors, 3 people on rectangles, 1081 beams, UTM-30LX noise) are
//! simulated once up front; each iteration feeds all of them to a fresh
//! `RoomPipeline`, so the figure covers every stage: beam filter, background,
//! foreground, grid clustering, segmentation, torso fits, fusion and tracking.

use std::hint::black_box;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use lidarspace_core::pipeline::{RoomPipeline, Settings};
use lidarspace_core::sim::{Simulator, scenarios};

fn bench_pipeline(c: &mut Criterion) {
    let mut scenario = scenarios::three_rectangles();
    // 2 s of empty room for the background, then 4 s with three walkers.
    scenario.duration_s = scenario.empty_lead_s + 4.0;
    let sensors = scenario.sensors.clone();
    let scans: Vec<_> = Simulator::new(scenario, 1).map(|s| s.scan).collect();
    let mut group = c.benchmark_group("pipeline");
    group.throughput(Throughput::Elements(scans.len() as u64));
    group.sample_size(20);
    let no_bump = Settings {
        bump_check_s: 0.0,
        ..Settings::default()
    };
    for (name, settings) in [
        ("three_rectangles_scans", Settings::default()),
        ("three_rectangles_scans_bump_checks_off", no_bump),
    ] {
        group.bench_function(name, |b| {
            b.iter(|| {
                let mut pipeline = RoomPipeline::new(sensors.clone(), settings.clone());
                let mut people = 0usize;
                for scan in &scans {
                    let out = pipeline.process(black_box(scan));
                    people += out.frames.iter().map(|f| f.people.len()).sum::<usize>();
                }
                people += pipeline.finish().len();
                black_box(people)
            })
        });
    }
    group.finish();

    // 20 s of scans, so bump detection (a check per sensor every `bump_check_s` = 2 s
    // once the references are taken) runs several times; with and without it.
    let mut scenario = scenarios::three_rectangles();
    scenario.duration_s = 20.0;
    let sensors = scenario.sensors.clone();
    let long: Vec<_> = Simulator::new(scenario, 1).map(|s| s.scan).collect();
    let mut group = c.benchmark_group("pipeline_20s");
    group.throughput(Throughput::Elements(long.len() as u64));
    group.sample_size(10);
    for (name, bump_check_s) in [("bump_checks_on", 2.0), ("bump_checks_off", 0.0)] {
        let settings = Settings {
            bump_check_s,
            ..Settings::default()
        };
        group.bench_function(name, |b| {
            b.iter(|| {
                let mut pipeline = RoomPipeline::new(sensors.clone(), settings.clone());
                let mut people = 0usize;
                for scan in &long {
                    let out = pipeline.process(black_box(scan));
                    people += out.frames.iter().map(|f| f.people.len()).sum::<usize>();
                }
                black_box(people)
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench_pipeline);
criterion_main!(benches);
