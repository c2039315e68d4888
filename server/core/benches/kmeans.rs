//! k-means speed: 100 000 noisy wall points with k = 30, and the Intel Research
//! Lab log's end points (ranges < 20 m) with k = 300.
//!
//! `KMEANS_DUMP_DIR=/tmp/km cargo bench -p lidarspace-core --bench kmeans` also
//! writes both data sets and this crate's k-means++ seeds as CSV, for
//! `benches/sklearn_kmeans.py` to run scikit-learn on exactly the same data.

use std::hint::black_box;
use std::io::Write;

use criterion::{Criterion, criterion_group, criterion_main};
use lidarspace_core::carmen;
use lidarspace_core::mapping::kmeans::{kmeans, kmeans_from, kmeans_plus_plus};
use lidarspace_core::sensor::point_in_sensor;
use nalgebra::Point2;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use rand_pcg::Pcg64;

/// 100 000 points on the walls of an 8 m × 6 m room with an inner wall and a
/// pillar, 1 cm range noise.
fn wall_points() -> Vec<Point2<f64>> {
    let walls = [
        ((0.0, 0.0), (8.0, 0.0)),
        ((8.0, 0.0), (8.0, 6.0)),
        ((8.0, 6.0), (0.0, 6.0)),
        ((0.0, 6.0), (0.0, 0.0)),
        ((3.0, 0.0), (3.0, 2.5)),
        ((5.0, 4.0), (5.5, 4.0)),
        ((5.5, 4.0), (5.5, 4.5)),
        ((5.5, 4.5), (5.0, 4.5)),
        ((5.0, 4.5), (5.0, 4.0)),
    ];
    let lengths: Vec<f64> = walls
        .iter()
        .map(|((x1, y1), (x2, y2))| f64::hypot(x2 - x1, y2 - y1))
        .collect();
    let total: f64 = lengths.iter().sum();
    let mut rng = Pcg64::seed_from_u64(2024);
    let noise = Normal::new(0.0, 0.01).unwrap_or_else(|_| unreachable!());
    let mut points = Vec::with_capacity(100_000);
    while points.len() < 100_000 {
        let mut u = rng.random::<f64>() * total;
        let mut w = 0;
        while w + 1 < walls.len() && u > lengths[w] {
            u -= lengths[w];
            w += 1;
        }
        let ((x1, y1), (x2, y2)) = walls[w];
        let t = (u / lengths[w]).clamp(0.0, 1.0);
        let (nx, ny) = (-(y2 - y1) / lengths[w], (x2 - x1) / lengths[w]);
        let e = noise.sample(&mut rng);
        points.push(Point2::new(
            x1 + (x2 - x1) * t + nx * e,
            y1 + (y2 - y1) * t + ny * e,
        ));
    }
    points
}

/// The Intel log's end points with ranges below 20 m, world frame.
fn intel_points() -> Vec<Point2<f64>> {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../../shared/datasets/intel-corrected.log"
    );
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let Ok(log) = carmen::parse_str(&text) else {
        return Vec::new();
    };
    let mut points = Vec::new();
    for s in &log.scans {
        let room_from_sensor = s.room_from_sensor();
        for (i, r) in s.ranges.iter().enumerate() {
            if r.is_finite() && *r < 20.0 {
                points.push(room_from_sensor * point_in_sensor(&log.model, i, *r as f64));
            }
        }
    }
    points
}

fn dump(dir: &str, name: &str, points: &[Point2<f64>]) {
    let Ok(mut f) = std::fs::File::create(format!("{dir}/{name}.csv")) else {
        return;
    };
    for p in points {
        let _ = writeln!(f, "{:.17e},{:.17e}", p.x, p.y);
    }
}

fn bench(c: &mut Criterion) {
    let walls = wall_points();
    let intel = intel_points();
    let cases = [("walls_100k_k30", &walls, 30), ("intel_k300", &intel, 300)];
    let dump_dir = std::env::var("KMEANS_DUMP_DIR").ok();
    for (name, points, k) in cases {
        if points.is_empty() {
            eprintln!("{name}: no data, skipped");
            continue;
        }
        let seeds = kmeans_plus_plus(points, k, 1);
        let full = kmeans(points, k, 1);
        let lloyd = kmeans_from(points, &seeds);
        eprintln!(
            "{name}: n = {}, k = {k}, {} Lloyd steps, inertia {:.6e} (from the same seeds: {} steps, {:.6e})",
            points.len(),
            full.iterations,
            full.inertia,
            lloyd.iterations,
            lloyd.inertia
        );
        if let Some(dir) = &dump_dir {
            dump(dir, name, points);
            dump(dir, &format!("{name}_seeds"), &seeds);
        }
        let mut group = c.benchmark_group(name);
        group.sample_size(10);
        group.bench_function("kmeans (seeding + Lloyd)", |b| {
            b.iter(|| black_box(kmeans(black_box(points), k, 1)))
        });
        group.bench_function("seeding (greedy k-means++)", |b| {
            b.iter(|| black_box(kmeans_plus_plus(black_box(points), k, 1)))
        });
        group.bench_function("Lloyd from fixed seeds (Hamerly)", |b| {
            b.iter(|| black_box(kmeans_from(black_box(points), &seeds)))
        });
        group.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
