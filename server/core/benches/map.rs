//! The default map of the whole Intel Research Lab log (910 scans): every scan
//! fused, then the map computed once. The bar is under 1 s in release.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use lidarspace_core::carmen;
use lidarspace_core::mapping::{MapBuilder, MapSettings, kmeans_map};

fn bench(c: &mut Criterion) {
    let mut group = c.benchmark_group("map");
    group.sample_size(10);
    for file in ["intel-corrected.log", "freiburg-079-corrected.log"] {
        let path = format!(
            "{}/../../../shared/datasets/{file}",
            env!("CARGO_MANIFEST_DIR")
        );
        let Ok(log) = std::fs::read_to_string(&path)
            .map_err(|e| e.to_string())
            .and_then(|t| carmen::parse_str(&t).map_err(|e| e.to_string()))
        else {
            eprintln!("{path}: missing or malformed, skipped");
            continue;
        };
        let build = || {
            let mut map = MapBuilder::new(MapSettings::default());
            for s in &log.scans {
                map.add_scan(&log.model, &s.room_from_sensor(), s.stamp, &s.ranges);
            }
            map
        };
        let mut map = build();
        eprintln!("{file}: {} segments", map.segments().len());
        group.bench_function(format!("{file}: whole log, default method"), |b| {
            b.iter(|| {
                let mut map = build();
                black_box(map.segments())
            })
        });
        let points = map.static_points();
        eprintln!("{file}: {} static points", points.len());
        group.bench_function(
            format!("{file}: k-means map of the static points, k = 300"),
            |b| b.iter(|| black_box(kmeans_map(black_box(&points), 300, 1))),
        );
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
