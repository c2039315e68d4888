//! A ray-casting simulator of rooms, laser range finders and walking people.
//!
//! The world is a closed rectangular [`Room`] with furniture ([`Obstacle`]s),
//! a few fixed [`Sensor`]s, and scripted [`Walker`]s, each a torso ellipse with
//! two swinging arms (or holding a [`CarriedBox`]) following a [`Path`]. [`Simulator`] turns a [`Scenario`]
//! into the scans the sensors would send, in stamp order, each with the ground
//! truth torso centres at its stamp.
//!
//! Faithful to the UTM-30LX where the pipeline cares:
//! - beam `i` of a sweep is cast at `stamp + i * time_increment`, so a walking
//!   person is slightly sheared across a scan as on the real device;
//! - sensors are not synchronised: each has its own phase within the 25 ms
//!   period (drawn from the seed) and a tiny per-scan clock jitter;
//! - range noise grows with distance ([`SensorModel::range_sigma`]), ranges are
//!   rounded to 1 mm, beams drop out (more at grazing incidence and long range),
//!   depth edges give mixed pixels, and anything beyond `range_max` is NaN;
//! - people occlude each other and the furniture (first hit wins).
//!
//! Geometry is analytic (ray vs segment, circle, ellipse) and the static room
//! is traced once per sensor, so a sweep costs little more than its noise.
//!
//! Submodules: [`geometry`] (shapes, intersections, rooms), [`people`] (paths and
//! walkers), [`lidar`] (casting and sensor effects), [`scenarios`] (the scenario list).
//!
//! ```
//! use lidarspace_core::sim::{Simulator, scenarios};
//!
//! let scenario = scenarios::line();
//! let entered = scenario.entered_stamp();
//! let mut sim = Simulator::new(scenario, 7);
//! while let Some(s) = sim.next_scan() {
//!     // s.scan goes to the pipeline; s.truth holds one torso centre per walker
//!     // (empty during the empty-room lead).
//!     assert_eq!(s.truth.is_empty(), s.scan.stamp < entered);
//!     # if s.scan.stamp > entered + 1.0 { break; }
//! }
//! ```

pub mod geometry;
pub mod lidar;
pub mod people;
pub mod scenarios;

use nalgebra::{Isometry2, Point2};
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use rand_pcg::Pcg64;

pub use geometry::{Hit, Obstacle, Room, ray_circle, ray_ellipse, ray_segment};
pub use lidar::{NoiseModel, SensorCaster, apply_sensor_effects, cast_scan, cast_scan_with};
pub use people::{Body, CarriedBox, Path, Walker};

use crate::sensor::{Scan, Sensor, SensorModel, pose};

/// Scan-plane height of the sensors in the paper's room (on tables), metres; informative only.
pub const SENSOR_HEIGHT_M: f64 = 0.95;

/// Stamp of the first scan of every built-in scenario, seconds since the Unix epoch
/// (2023-11-14 22:13:20 UTC); a realistic magnitude so f64 stamp precision is tested too.
pub const DEFAULT_START_STAMP: f64 = 1_700_000_000.0;

/// The three UTM-30LX of the paper's room, at the 0.95 m torso height on tables:
/// - `lrf-a` in the origin corner at (0.25, 0.25), looking 45° into the room,
/// - `lrf-b` in the other near corner at (6.55, 0.25), looking 135°,
/// - `lrf-c` at the middle of the far wall (3.4, 4.95), looking −90° (towards −y).
pub fn paper_sensors() -> Vec<Sensor> {
    use std::f64::consts::FRAC_PI_4;
    let model = SensorModel::utm30lx();
    [
        ("lrf-a", pose(0.25, 0.25, FRAC_PI_4)),
        ("lrf-b", pose(6.55, 0.25, 3.0 * FRAC_PI_4)),
        ("lrf-c", pose(3.4, 4.95, -2.0 * FRAC_PI_4)),
    ]
    .into_iter()
    .map(|(id, room_from_sensor)| Sensor {
        id: id.to_string(),
        model: model.clone(),
        room_from_sensor,
    })
    .collect()
}

/// Zones and counting lines over the walkable middle of the paper's room, for
/// counting tests, the zones benchmark and the demo (ids 1–3 polygons, 11–13 lines):
/// - 1 `west`: the room's half left of x = 2.9;
/// - 2 `queue`: a 1.3 m square at x 3.3–4.6, y 1.5–2.8;
/// - 3 `corner`: a triangle at (1.0, 1.0), (2.6, 1.0), (1.0, 2.6) (capacity 1);
/// - 11 `door`: x = 2.9 from y 0.3 up to 2.1 ("in" = west);
/// - 12 `hall`: y = 2.1 from x 2.9 to 0.3 ("in" = south);
/// - 13 `east`: x = 4.2 from y 3.5 down to 0.3 ("in" = east).
///
/// Every x is 1.1 cm more than these round figures: the scripted walkers start and
/// turn at round x and walk 1 m/s in 25 ms frames, so a border at a round x puts
/// the truth exactly on the hysteresis threshold at a frame instant, a coin toss for
/// any estimate (0.5 wrong frames per crossing at any accuracy).
pub fn paper_room_zones() -> Vec<crate::zones::ZoneDefinition> {
    const OFF_GRID_M: f64 = 0.011;
    use crate::zones::{ZoneDefinition, ZoneKind};
    let zone = |id, name: &str, kind, points: &[[f64; 2]]| ZoneDefinition {
        id,
        name: name.to_string(),
        kind,
        points: points.iter().map(|[x, y]| [x + OFF_GRID_M, *y]).collect(),
        capacity: None,
        loitering_s: None,
    };
    let mut corner = zone(
        3,
        "corner",
        ZoneKind::Polygon,
        &[[1.0, 1.0], [2.6, 1.0], [1.0, 2.6]],
    );
    corner.capacity = Some(1);
    vec![
        zone(
            1,
            "west",
            ZoneKind::Polygon,
            &[[0.3, 0.3], [2.9, 0.3], [2.9, 4.6], [0.3, 4.6]],
        ),
        zone(
            2,
            "queue",
            ZoneKind::Polygon,
            &[[3.3, 1.5], [4.6, 1.5], [4.6, 2.8], [3.3, 2.8]],
        ),
        corner,
        zone(11, "door", ZoneKind::Line, &[[2.9, 0.3], [2.9, 2.1]]),
        zone(12, "hall", ZoneKind::Line, &[[2.9, 2.1], [0.3, 2.1]]),
        zone(13, "east", ZoneKind::Line, &[[4.2, 3.5], [4.2, 0.3]]),
    ]
}

/// The part of a ground-truth straight surface that some sensor's beams reach.
#[derive(Clone, Debug, PartialEq)]
pub struct VisibleSurface {
    /// One end of the visible part, room frame, metres.
    pub a: Point2<f64>,
    /// The other end, room frame, metres.
    pub b: Point2<f64>,
    /// Index of the whole surface in [`Room::wall_segments`].
    pub source: usize,
    /// How many beams (over all sensors, one empty-room sweep each) hit this part.
    pub beam_hits: usize,
}

/// The parts of the room's straight surfaces ([`Room::wall_segments`]) that the
/// sensors see in the empty room: the fair ground truth for map recall (a map
/// cannot contain a wall hidden behind a cabinet). A surface seen with a gap of
/// more than `max_gap_m` between neighbouring beam hits is split there; parts
/// hit by fewer than two beams are left out.
pub fn visible_surfaces(room: &Room, sensors: &[Sensor], max_gap_m: f64) -> Vec<VisibleSurface> {
    let segments = room.wall_segments();
    let mut along: Vec<Vec<f64>> = vec![Vec::new(); segments.len()];
    for s in sensors {
        let caster = SensorCaster::new(room, &s.model, &s.room_from_sensor);
        for p in caster.static_points().into_iter().flatten() {
            for (k, (a, b)) in segments.iter().enumerate() {
                if geometry::distance_to_segment(&p, a, b) < 1.0e-6 {
                    along[k].push((p - a).norm());
                    break;
                }
            }
        }
    }
    let mut out = Vec::new();
    for (k, mut hits) in along.into_iter().enumerate() {
        hits.sort_by(f64::total_cmp);
        let (a, b) = segments[k];
        let dir = (b - a).normalize();
        let mut start = 0;
        for i in 0..hits.len() {
            let last = i + 1 == hits.len();
            if last || hits[i + 1] - hits[i] > max_gap_m {
                if i > start {
                    out.push(VisibleSurface {
                        a: a + dir * hits[start],
                        b: a + dir * hits[i],
                        source: k,
                        beam_hits: i + 1 - start,
                    });
                }
                start = i + 1;
            }
        }
    }
    out
}

/// Every sensor's median background over `seconds` of `room` with no one in it:
/// what scene registration ([`crate::calibration::scene`]) is given.
pub fn empty_room_backgrounds(
    room: &Room,
    sensors: &[Sensor],
    seconds: f64,
    seed: u64,
) -> Vec<Vec<f32>> {
    let mut scenario = scenarios::line();
    scenario.room = room.clone();
    scenario.sensors = sensors.to_vec();
    scenario.walkers.clear();
    scenario.duration_s = seconds;
    let mut scans: Vec<Vec<Vec<f32>>> = vec![Vec::new(); sensors.len()];
    for s in Simulator::new(scenario, seed) {
        scans[s.scan.sensor].push(s.scan.ranges);
    }
    sensors
        .iter()
        .zip(&scans)
        .map(|(sensor, own)| {
            let refs: Vec<&[f32]> = own.iter().map(Vec::as_slice).collect();
            crate::calibration::scene::background_from_scans(&sensor.model, &refs)
        })
        .collect()
}

/// Radius of the slender calibration rod, metres.
pub const ROD_RADIUS_M: f64 = 0.008;

/// The calibration rod standing at `at` (a thin circle), for [`cast_scan`]'s dynamic obstacles.
pub fn rod(at: Point2<f64>) -> Obstacle {
    Obstacle::Circle {
        centre: at,
        radius: ROD_RADIUS_M,
    }
}

/// A complete simulated session: where, who, and for how long.
#[derive(Clone, Debug, PartialEq)]
pub struct Scenario {
    /// Short unique name, e.g. `line`.
    pub name: &'static str,
    /// One sentence on what the scenario exercises.
    pub description: &'static str,
    /// The static room.
    pub room: Room,
    /// The sensors; `Scan::sensor` indexes this list.
    pub sensors: Vec<Sensor>,
    /// The people; `SimScan::truth_walkers` indexes this list.
    pub walkers: Vec<Walker>,
    /// Nominal stamp of the session start, seconds since the Unix epoch.
    pub start_stamp: f64,
    /// Length of the session, seconds; scans stamped at or after `start_stamp + duration_s` are not produced.
    pub duration_s: f64,
    /// Seconds of empty room before the people enter, each at its path's start
    /// (a walker may appear later still: [`Walker::appears_after_s`]); 0 =
    /// present from the first scan.
    pub empty_lead_s: f64,
    /// Spans of scan time in which a sensor sends nothing (unplugged, crashed).
    pub sensor_outages: Vec<SensorOutage>,
    /// Sensors knocked to another pose mid-run (their registered pose stays in `sensors`).
    pub sensor_bumps: Vec<SensorBump>,
}

/// A sensor bumped mid-run: from `start_stamp + at_s` on it scans from
/// `room_from_sensor`, while [`Scenario::sensors`] keeps the registered pose.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SensorBump {
    /// Index of the sensor in [`Scenario::sensors`].
    pub sensor: usize,
    /// When it is bumped, seconds after the scenario's start stamp.
    pub at_s: f64,
    /// Its true pose from then on.
    pub room_from_sensor: Isometry2<f64>,
}

/// A sensor that goes silent for a while: it sends no scan stamped in
/// `[start_stamp + from_s, start_stamp + until_s)`, then resumes on its own clock.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SensorOutage {
    /// Index of the sensor in [`Scenario::sensors`].
    pub sensor: usize,
    /// Start of the silence, seconds after the scenario's start stamp.
    pub from_s: f64,
    /// End of the silence, seconds after the start stamp (infinite = never comes back).
    pub until_s: f64,
}

impl Scenario {
    /// Whether sensor `sensor` is silent at `stamp` (see [`SensorOutage`]).
    pub fn sensor_silent_at(&self, sensor: usize, stamp: f64) -> bool {
        let t = stamp - self.start_stamp;
        self.sensor_outages
            .iter()
            .any(|o| o.sensor == sensor && t >= o.from_s && t < o.until_s)
    }

    /// Stamp at which the walkers appear (walker time 0).
    pub fn entered_stamp(&self) -> f64 {
        self.start_stamp + self.empty_lead_s
    }

    /// Stamp after the last scan.
    pub fn end_stamp(&self) -> f64 {
        self.start_stamp + self.duration_s
    }

    /// Torso centres of the walkers present at stamp `t`, in walker order. In
    /// every built-in scenario except `enter_and_leave` all walkers enter
    /// together at [`Self::entered_stamp`] and stay, so this is empty before
    /// then and has one entry per walker (index = walker) after.
    pub fn truth_at(&self, t: f64) -> Vec<Point2<f64>> {
        self.present_at(t).into_iter().map(|(_, c)| c).collect()
    }

    /// The walkers present at stamp `t`: (index into `walkers`, torso centre).
    pub fn present_at(&self, t: f64) -> Vec<(usize, Point2<f64>)> {
        let since_entry = t - self.entered_stamp();
        self.walkers
            .iter()
            .enumerate()
            .filter_map(|(i, w)| {
                let walker_time = since_entry - w.appears_after_s;
                w.is_present(walker_time)
                    .then(|| (i, w.centre_at(walker_time)))
            })
            .collect()
    }
}

/// One simulated scan and the ground truth at its stamp.
#[derive(Clone, Debug, PartialEq)]
pub struct SimScan {
    /// The scan as a sensor would send it.
    pub scan: Scan,
    /// Torso centres of every walker at `scan.stamp` (index = walker); empty
    /// while the room is still empty (see [`Scenario::truth_at`]). `scan.stamp`
    /// is beam 0's time: a beam that sees a person is measured up to 27 ms later,
    /// so use [`Scenario::truth_at`] for exact per-beam truth.
    pub truth: Vec<Point2<f64>>,
    /// For each entry of `truth`, the index of its walker in `Scenario::walkers`
    /// (a stable ground-truth identity for tracking metrics).
    pub truth_walkers: Vec<usize>,
}

/// The clock and random streams of one simulated sensor.
#[derive(Clone, Debug)]
struct SensorClock {
    /// Traces this sensor's beams.
    caster: SensorCaster,
    /// From this stamp on, the bumped sensor's caster traces instead ([`SensorBump`]).
    bumped: Option<(f64, SensorCaster)>,
    /// Offset of this sensor's scans within the scan period, seconds.
    phase_s: f64,
    /// Index of the next scan of this sensor.
    next_index: u64,
    /// Stamp of the next scan (jitter included); None once the session is over for it.
    next_stamp: Option<f64>,
    /// Draws range noise, dropouts and mixed pixels.
    noise_rng: Pcg64,
    /// Draws the clock jitter.
    clock_rng: Pcg64,
}

/// Produces a scenario's scans of all sensors, merged in stamp order.
#[derive(Clone, Debug)]
pub struct Simulator {
    /// What is simulated.
    scenario: Scenario,
    /// The sensor effects applied to every sweep.
    noise: NoiseModel,
    /// One clock per scenario sensor, same order.
    clocks: Vec<SensorClock>,
}

impl Simulator {
    /// A simulator with the default UTM-30LX noise; the same scenario and seed
    /// always give identical scans.
    pub fn new(scenario: Scenario, seed: u64) -> Self {
        Self::with_noise(scenario, seed, NoiseModel::utm30lx())
    }

    /// A simulator with a chosen noise model (e.g. [`NoiseModel::none`]).
    pub fn with_noise(scenario: Scenario, seed: u64, noise: NoiseModel) -> Self {
        let mut master = Pcg64::seed_from_u64(seed);
        let clocks = scenario
            .sensors
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let caster = SensorCaster::new(&scenario.room, &s.model, &s.room_from_sensor);
                let bumped = scenario
                    .sensor_bumps
                    .iter()
                    .find(|b| b.sensor == i)
                    .map(|b| {
                        (
                            scenario.start_stamp + b.at_s,
                            SensorCaster::new(&scenario.room, &s.model, &b.room_from_sensor),
                        )
                    });
                let period = s.model.scan_time;
                let phase_s = if period.is_finite() && period > 0.0 {
                    master.random::<f64>() * period
                } else {
                    0.0
                };
                let mut clock = SensorClock {
                    caster,
                    bumped,
                    phase_s,
                    next_index: 0,
                    next_stamp: None,
                    noise_rng: Pcg64::seed_from_u64(master.random()),
                    clock_rng: Pcg64::seed_from_u64(master.random()),
                };
                clock.next_stamp = Self::stamp_of(&scenario, &noise, &mut clock);
                clock
            })
            .collect();
        Simulator {
            scenario,
            noise,
            clocks,
        }
    }

    /// Stamp of a clock's next scan, or None when it is past the session end
    /// (or the model's scan time is unusable).
    fn stamp_of(scenario: &Scenario, noise: &NoiseModel, clock: &mut SensorClock) -> Option<f64> {
        let period = clock.caster.model().scan_time;
        if !(period.is_finite() && period > 0.0) {
            return None;
        }
        let mut jitter = 0.0;
        if noise.clock_jitter_s > 0.0 {
            let z: f64 = clock.clock_rng.sample(StandardNormal);
            jitter = (z * noise.clock_jitter_s)
                .clamp(-4.0 * noise.clock_jitter_s, 4.0 * noise.clock_jitter_s)
                .clamp(-0.25 * period, 0.25 * period);
        }
        let stamp =
            scenario.start_stamp + clock.phase_s + clock.next_index as f64 * period + jitter;
        (stamp.is_finite() && stamp < scenario.end_stamp()).then_some(stamp)
    }

    /// The scenario being simulated.
    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }

    /// The sensor effects in use.
    pub fn noise(&self) -> &NoiseModel {
        &self.noise
    }

    /// Offset of each sensor's scans within the scan period, seconds (same order as the sensors).
    pub fn sensor_phases(&self) -> Vec<f64> {
        self.clocks.iter().map(|c| c.phase_s).collect()
    }

    /// The caster of sensor `i` (e.g. to read its exact empty-room hits).
    pub fn caster(&self, i: usize) -> Option<&SensorCaster> {
        self.clocks.get(i).map(|c| &c.caster)
    }

    /// The next scan of any sensor, in stamp order (ties go to the lower sensor
    /// index); None when every sensor has reached the end of the session. A
    /// sensor in an outage ([`Scenario::sensor_outages`]) skips its scans; the
    /// other sensors' scans are the same as without the outage.
    pub fn next_scan(&mut self) -> Option<SimScan> {
        loop {
            let scan = self.next_cast_or_skip()?;
            if let Some(scan) = scan {
                return Some(scan);
            }
        }
    }

    /// The next scan in stamp order, or `Some(None)` when it fell in an outage.
    fn next_cast_or_skip(&mut self) -> Option<Option<SimScan>> {
        let (i, stamp) = self
            .clocks
            .iter()
            .enumerate()
            .filter_map(|(i, c)| c.next_stamp.map(|s| (i, s)))
            .min_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)))?;
        if self.scenario.sensor_silent_at(i, stamp) {
            let clock = &mut self.clocks[i];
            clock.next_index += 1;
            clock.next_stamp = Self::stamp_of(&self.scenario, &self.noise, clock);
            return Some(None);
        }
        let entered = self.scenario.entered_stamp();
        let clock = &mut self.clocks[i];
        let caster = match &clock.bumped {
            Some((from, bumped)) if stamp >= *from => bumped,
            _ => &clock.caster,
        };
        let ranges = caster.cast_walkers(
            stamp,
            &self.scenario.walkers,
            entered,
            &self.noise,
            &mut clock.noise_rng,
        );
        clock.next_index += 1;
        let (truth_walkers, truth) = self.scenario.present_at(stamp).into_iter().unzip();
        clock.next_stamp = Self::stamp_of(&self.scenario, &self.noise, clock);
        Some(Some(SimScan {
            scan: Scan {
                sensor: i,
                stamp,
                ranges,
                room_from_sensor: None,
            },
            truth,
            truth_walkers,
        }))
    }

    /// Walkers' torso centres at stamp `t` (see [`Scenario::truth_at`]: empty
    /// before they enter, else one per walker in order).
    pub fn truth_at(&self, t: f64) -> Vec<Point2<f64>> {
        self.scenario.truth_at(t)
    }

    /// Pose of sensor `i` as registered in the scenario.
    pub fn room_from_sensor(&self, i: usize) -> Option<Isometry2<f64>> {
        self.scenario.sensors.get(i).map(|s| s.room_from_sensor)
    }
}

/// Scans of one sensor carried along `path` (a robot), facing its direction of
/// travel, with `walkers` entering at `start_stamp`. Every scan carries its pose
/// in `Scan::room_from_sensor` (as the API's per-scan `pose`); the sweep is cast
/// from the pose at the scan's stamp (a robot moves ~1 cm during one sweep,
/// which one pose per scan cannot express). Scans are 40 Hz from `start_stamp`
/// for `duration_s`, with the default noise; `Scan::sensor` is 0.
pub fn moving_sensor_scans(
    room: &Room,
    walkers: &[Walker],
    model: &SensorModel,
    path: &Path,
    start_stamp: f64,
    duration_s: f64,
    seed: u64,
) -> Vec<SimScan> {
    let mut rng = Pcg64::seed_from_u64(seed);
    let noise = NoiseModel::utm30lx();
    let period = model.scan_time;
    if !(period.is_finite() && period > 0.0 && duration_s.is_finite()) {
        return Vec::new();
    }
    let count = (duration_s / period).ceil().clamp(0.0, 1.0e7) as usize;
    let scenario = Scenario {
        name: "moving_sensor",
        description: "",
        room: room.clone(),
        sensors: Vec::new(),
        walkers: walkers.to_vec(),
        start_stamp,
        duration_s,
        empty_lead_s: 0.0,
        sensor_outages: Vec::new(),
        sensor_bumps: Vec::new(),
    };
    (0..count)
        .map(|k| {
            let t = k as f64 * period;
            let stamp = start_stamp + t;
            let (at, forward) = path.pose_at(t);
            let room_from_sensor = pose(at.x, at.y, forward.y.atan2(forward.x));
            let caster = SensorCaster::new(room, model, &room_from_sensor);
            let ranges = caster.cast_walkers(stamp, walkers, start_stamp, &noise, &mut rng);
            let (truth_walkers, truth) = scenario.present_at(stamp).into_iter().unzip();
            SimScan {
                scan: Scan {
                    sensor: 0,
                    stamp,
                    ranges,
                    room_from_sensor: Some(room_from_sensor),
                },
                truth,
                truth_walkers,
            }
        })
        .collect()
}

impl Iterator for Simulator {
    type Item = SimScan;

    fn next(&mut self) -> Option<SimScan> {
        self.next_scan()
    }
}

#[cfg(test)]
mod tests;
