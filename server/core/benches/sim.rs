//! Simulator throughput in scans per second (1081 beams each, UTM-30LX noise).
//!
//! `cargo bench -p lidarspace-core --bench sim`; the throughput line reads
//! "elem/s" = scans/s. Each iteration simulates one second of a scenario with
//! people present from the first scan (3 sensors × 40 Hz = 120 scans).

use std::hint::black_box;

use criterion::{BatchSize, Criterion, Throughput, criterion_group, criterion_main};
use lidarspace_core::sensor::SensorModel;
use lidarspace_core::sim::{
    NoiseModel, Obstacle, Room, SensorCaster, Simulator, paper_sensors, scenarios,
};
use nalgebra::Point2;
use rand::SeedableRng;
use rand_pcg::Pcg64;

const SCANS_PER_SECOND: u64 = 120;

fn bench_scenarios(c: &mut Criterion) {
    let mut group = c.benchmark_group("sim_scans");
    group.throughput(Throughput::Elements(SCANS_PER_SECOND));
    // The empty room: only the sensor effects cost anything.
    let empty = || {
        let mut s = scenarios::line();
        s.walkers.clear();
        s.name = "empty_room";
        s
    };
    for make in [
        empty,
        scenarios::line,
        scenarios::three_rectangles,
        scenarios::crowd_of_six,
    ] {
        let mut scenario = make();
        scenario.empty_lead_s = 0.0;
        let name = scenario.name;
        group.bench_function(name, |b| {
            b.iter_batched(
                || Simulator::new(scenario.clone(), 1),
                |mut sim| {
                    for _ in 0..SCANS_PER_SECOND {
                        black_box(sim.next_scan());
                    }
                },
                BatchSize::SmallInput,
            )
        });
    }
    group.finish();
}

fn bench_generic_cast(c: &mut Criterion) {
    // The calibration tests' path: one rod through the generic closure API.
    let room = Room::paper_room();
    let sensor = &paper_sensors()[0];
    let caster = SensorCaster::new(&room, &sensor.model, &sensor.room_from_sensor);
    let rod = |_t: f64| {
        vec![Obstacle::Circle {
            centre: Point2::new(2.0, 1.5),
            radius: 0.008,
        }]
    };
    let mut rng = Pcg64::seed_from_u64(1);
    let noise = NoiseModel::utm30lx();
    let mut group = c.benchmark_group("sim_cast");
    group.throughput(Throughput::Elements(1));
    group.bench_function("rod_closure", |b| {
        b.iter(|| black_box(caster.cast_with(0.0, &rod, &noise, &mut rng)))
    });
    group.bench_function("caster_new", |b| {
        b.iter(|| {
            black_box(SensorCaster::new(
                &room,
                &SensorModel::utm30lx(),
                &sensor.room_from_sensor,
            ))
        })
    });
    group.finish();
}

criterion_group!(benches, bench_scenarios, bench_generic_cast);
criterion_main!(benches);
