//! Casting one laser sweep: exact geometry per beam, then the UTM-30LX's
//! measurement effects (range noise, 1 mm quantisation, dropouts, mixed pixels).
//!
//! A sensor's static surroundings never move, so [`SensorCaster`] traces the
//! walls and furniture once per beam when it is built; a scan then only tests
//! the beams that can see a person against that person's body, evaluated at
//! that beam's own time.

use nalgebra::{Isometry2, Point2, Vector2};
use rand::Rng;
use rand_distr::StandardNormal;
use rand_pcg::Pcg64;

use super::geometry::{Hit, Obstacle, Room, nearer};
use super::people::Walker;
use crate::sensor::SensorModel;

/// Largest beam count a caster accepts; a corrupt model with more beams is cut here
/// instead of exhausting memory.
pub const MAX_BEAMS: usize = 100_000;

/// How far from the measured truth a simulated sensor reports, and how often it fails.
#[derive(Clone, Debug, PartialEq)]
pub struct NoiseModel {
    /// Factor on [`SensorModel::range_sigma`] for the Gaussian range noise (0 = exact ranges).
    pub range_sigma_scale: f64,
    /// Reported ranges are rounded to this step, metres (the UTM-30LX reports millimetres); 0 = no rounding.
    pub quantisation_m: f64,
    /// Probability that any beam returns nothing.
    pub dropout_probability: f64,
    /// Extra dropout probability at fully grazing incidence; it grows linearly
    /// from 0 at `grazing_cos` to this value at cos = 0.
    pub grazing_dropout_probability: f64,
    /// |cos| of the incidence angle below which grazing dropouts start.
    pub grazing_cos: f64,
    /// Extra dropout probability at `range_max`, growing with the square of range.
    pub far_dropout_probability: f64,
    /// Probability that a depth edge (neighbouring beams differing by more than
    /// `mixed_pixel_edge_m`) gives one of its two beams a range in between.
    pub mixed_pixel_probability: f64,
    /// Depth jump between neighbouring beams that counts as an edge, metres.
    pub mixed_pixel_edge_m: f64,
    /// Standard deviation of each scan's stamp around its nominal time, seconds
    /// (clamped to ±4 sigma, which stays far below the scan period).
    pub clock_jitter_s: f64,
}

impl NoiseModel {
    /// The UTM-30LX as simulated by default.
    pub fn utm30lx() -> NoiseModel {
        NoiseModel {
            range_sigma_scale: 1.0,
            quantisation_m: 0.001,
            dropout_probability: 0.001,
            grazing_dropout_probability: 0.6,
            grazing_cos: 0.2,
            far_dropout_probability: 0.1,
            mixed_pixel_probability: 0.3,
            mixed_pixel_edge_m: 0.1,
            clock_jitter_s: 5.0e-5,
        }
    }

    /// A perfect sensor: exact ranges, no dropouts, no mixed pixels, no jitter.
    pub fn none() -> NoiseModel {
        NoiseModel {
            range_sigma_scale: 0.0,
            quantisation_m: 0.0,
            dropout_probability: 0.0,
            grazing_dropout_probability: 0.0,
            grazing_cos: 0.0,
            far_dropout_probability: 0.0,
            mixed_pixel_probability: 0.0,
            mixed_pixel_edge_m: f64::INFINITY,
            clock_jitter_s: 0.0,
        }
    }

    /// Probability that a beam with this true hit returns nothing.
    pub fn dropout_probability_for(&self, hit: &Hit, model: &SensorModel) -> f64 {
        let mut p = self.dropout_probability;
        if self.grazing_cos > 0.0 && hit.cos_incidence < self.grazing_cos {
            p += self.grazing_dropout_probability * (1.0 - hit.cos_incidence / self.grazing_cos);
        }
        if model.range_max > 0.0 {
            let f = (hit.range / model.range_max).clamp(0.0, 1.0);
            p += self.far_dropout_probability * f * f;
        }
        if p.is_finite() {
            p.clamp(0.0, 1.0)
        } else {
            0.0
        }
    }
}

impl Default for NoiseModel {
    fn default() -> Self {
        NoiseModel::utm30lx()
    }
}

/// One sensor placed in one room, with its beams' static hits precomputed.
#[derive(Clone, Debug)]
pub struct SensorCaster {
    /// The sensor's geometry and limits.
    model: SensorModel,
    /// Where the sensor stands.
    room_from_sensor: Isometry2<f64>,
    /// Beam origin in the room frame.
    origin: Point2<f64>,
    /// Unit direction of each beam in the room frame.
    dirs: Vec<Vector2<f64>>,
    /// First wall or furniture hit of each beam (None = nothing, e.g. a sensor outside the room looking out).
    static_hits: Vec<Option<Hit>>,
}

impl SensorCaster {
    /// Traces every beam of `model` at `room_from_sensor` against the room's walls and furniture.
    pub fn new(
        room: &Room,
        model: &SensorModel,
        room_from_sensor: &Isometry2<f64>,
    ) -> SensorCaster {
        let shapes = room.shapes();
        let origin = room_from_sensor * Point2::origin();
        let n = model.beam_count.min(MAX_BEAMS);
        let dirs: Vec<Vector2<f64>> = (0..n)
            .map(|i| {
                let a = model.beam_angle(i);
                room_from_sensor * Vector2::new(a.cos(), a.sin())
            })
            .collect();
        let static_hits = dirs
            .iter()
            .map(|d| {
                shapes
                    .iter()
                    .fold(None, |best, s| nearer(best, s.intersect(&origin, d)))
            })
            .collect();
        SensorCaster {
            model: model.clone(),
            room_from_sensor: *room_from_sensor,
            origin,
            dirs,
            static_hits,
        }
    }

    /// The sensor model this caster was built for.
    pub fn model(&self) -> &SensorModel {
        &self.model
    }

    /// The pose this caster was built for.
    pub fn room_from_sensor(&self) -> &Isometry2<f64> {
        &self.room_from_sensor
    }

    /// Exact first hits of the empty room (walls and furniture), one per beam.
    pub fn static_hits(&self) -> &[Option<Hit>] {
        &self.static_hits
    }

    /// Room-frame points where each beam meets the empty room (None = no hit
    /// within `range_max`).
    pub fn static_points(&self) -> Vec<Option<Point2<f64>>> {
        self.dirs
            .iter()
            .zip(&self.static_hits)
            .map(|(d, h)| match h {
                Some(h) if h.range <= self.model.range_max => Some(self.origin + d * h.range),
                _ => None,
            })
            .collect()
    }

    /// Exact first hits of a sweep starting at `stamp`, with `dynamic(t)` giving
    /// the extra obstacles at time `t` (called once per beam at that beam's time).
    pub fn true_hits_with(
        &self,
        stamp: f64,
        dynamic: &dyn Fn(f64) -> Vec<Obstacle>,
    ) -> Vec<Option<Hit>> {
        let mut shapes = Vec::new();
        self.dirs
            .iter()
            .zip(&self.static_hits)
            .enumerate()
            .map(|(i, (d, h))| {
                let t = stamp + i as f64 * self.model.time_increment;
                shapes.clear();
                for o in dynamic(t) {
                    o.push_shapes(&mut shapes);
                }
                shapes
                    .iter()
                    .filter(|s| s.is_finite())
                    .fold(*h, |best, s| nearer(best, s.intersect(&self.origin, d)))
            })
            .collect()
    }

    /// Exact first hits of a sweep starting at `stamp` with `walkers` in the room.
    /// A walker's time is `beam time - entered_stamp - appears_after_s`; it is
    /// absent from beams measured while it is not present ([`Walker::is_present`]).
    pub fn true_hits_walkers(
        &self,
        stamp: f64,
        walkers: &[Walker],
        entered_stamp: f64,
    ) -> Vec<Option<Hit>> {
        let mut hits = self.static_hits.clone();
        let n = self.dirs.len();
        if n == 0 {
            return hits;
        }
        let dt = if self.model.time_increment.is_finite() {
            self.model.time_increment
        } else {
            0.0
        };
        let sweep_s = (n as f64 * dt).abs();
        for w in walkers {
            let t0 = stamp - entered_stamp - w.appears_after_s;
            if !t0.is_finite() || t0 + sweep_s < 0.0 || t0 - sweep_s >= w.stays_for_s {
                continue;
            }
            // Everything the walker's body covers during the sweep lies within this circle.
            let centre = w.centre_at(t0.max(0.0));
            let radius = w.body_radius() + w.max_centre_speed() * sweep_s + 0.01;
            let Some((first, last)) = self.beams_seeing_circle(&centre, radius) else {
                continue;
            };
            for (i, (hit, d)) in hits[first..=last]
                .iter_mut()
                .zip(&self.dirs[first..=last])
                .enumerate()
            {
                let t = t0 + (first + i) as f64 * dt;
                if !w.is_present(t) {
                    continue;
                }
                *hit = w
                    .shapes_at(t)
                    .as_slice()
                    .iter()
                    .filter(|s| s.is_finite())
                    .fold(*hit, |best, s| nearer(best, s.intersect(&self.origin, d)));
            }
        }
        hits
    }

    /// The inclusive range of beam indices whose rays may pass through the circle.
    fn beams_seeing_circle(&self, centre: &Point2<f64>, radius: f64) -> Option<(usize, usize)> {
        let n = self.dirs.len();
        let all = Some((0, n - 1));
        let p = self.room_from_sensor.inverse_transform_point(centre);
        let d = p.coords.norm();
        let inc = self.model.angle_increment;
        if !(d.is_finite() && radius.is_finite()) {
            return None;
        }
        if d <= radius || !(inc.is_finite() && inc > 0.0 && self.model.angle_min.is_finite()) {
            return all;
        }
        let a = p.y.atan2(p.x);
        let h = (radius / d).asin();
        let mut range: Option<(usize, usize)> = None;
        // The interval may wrap through ±π; try it shifted by a full turn both ways.
        for k in [-1.0, 0.0, 1.0] {
            let lo =
                ((a - h + k * std::f64::consts::TAU - self.model.angle_min) / inc).floor() - 1.0;
            let hi =
                ((a + h + k * std::f64::consts::TAU - self.model.angle_min) / inc).ceil() + 1.0;
            if hi < 0.0 || lo > (n - 1) as f64 {
                continue;
            }
            let lo = lo.max(0.0) as usize;
            let hi = (hi.min((n - 1) as f64)) as usize;
            range = Some(match range {
                Some((a, b)) => (a.min(lo), b.max(hi)),
                None => (lo, hi),
            });
        }
        range
    }

    /// A noisy sweep at `stamp` with `walkers` (see [`Self::true_hits_walkers`]).
    pub fn cast_walkers(
        &self,
        stamp: f64,
        walkers: &[Walker],
        entered_stamp: f64,
        noise: &NoiseModel,
        rng: &mut Pcg64,
    ) -> Vec<f32> {
        let hits = self.true_hits_walkers(stamp, walkers, entered_stamp);
        apply_sensor_effects(&hits, &self.model, noise, rng)
    }

    /// A noisy sweep at `stamp` with arbitrary extra obstacles (see [`Self::true_hits_with`]).
    pub fn cast_with(
        &self,
        stamp: f64,
        dynamic: &dyn Fn(f64) -> Vec<Obstacle>,
        noise: &NoiseModel,
        rng: &mut Pcg64,
    ) -> Vec<f32> {
        let hits = self.true_hits_with(stamp, dynamic);
        apply_sensor_effects(&hits, &self.model, noise, rng)
    }
}

/// Turns exact hits into what the sensor reports: mixed pixels at depth edges,
/// dropouts, Gaussian range noise, quantisation. NaN = no return (nothing hit,
/// beyond `range_max`, closer than `range_min`, or a dropout).
pub fn apply_sensor_effects(
    hits: &[Option<Hit>],
    model: &SensorModel,
    noise: &NoiseModel,
    rng: &mut Pcg64,
) -> Vec<f32> {
    let truth: Vec<f64> = hits
        .iter()
        .map(|h| match h {
            Some(h) if h.range <= model.range_max => h.range,
            _ => f64::NAN,
        })
        .collect();
    let mut measured = truth.clone();
    if noise.mixed_pixel_probability > 0.0 {
        for i in 1..truth.len() {
            let (r0, r1) = (truth[i - 1], truth[i]);
            // The beam footprint straddles the edge: the return blends both surfaces.
            if r0.is_finite()
                && r1.is_finite()
                && (r0 - r1).abs() > noise.mixed_pixel_edge_m
                && rng.random::<f64>() < noise.mixed_pixel_probability
            {
                let u: f64 = rng.random();
                let j = if rng.random::<bool>() { i - 1 } else { i };
                measured[j] = r0.min(r1) + u * (r0 - r1).abs();
            }
        }
    }
    hits.iter()
        .zip(&measured)
        .map(|(h, &r)| {
            let Some(h) = h else {
                return f32::NAN;
            };
            if !r.is_finite() {
                return f32::NAN;
            }
            let p = noise.dropout_probability_for(&Hit { range: r, ..*h }, model);
            if p > 0.0 && rng.random::<f64>() < p {
                return f32::NAN;
            }
            let mut r = r;
            if noise.range_sigma_scale > 0.0 {
                let z: f64 = rng.sample(StandardNormal);
                r += noise.range_sigma_scale * model.range_sigma(r) * z;
            }
            if noise.quantisation_m > 0.0 {
                r = (r / noise.quantisation_m).round() * noise.quantisation_m;
            }
            if r >= model.range_min && r <= model.range_max {
                r as f32
            } else {
                f32::NAN
            }
        })
        .collect()
}

/// Casts one full sweep of a sensor with the default UTM-30LX noise: beam `i`
/// at `stamp + i * time_increment` sees the room plus `dynamic(t)` at that instant.
/// For repeated sweeps from one pose build a [`SensorCaster`] once instead.
pub fn cast_scan(
    room: &Room,
    dynamic: &dyn Fn(f64) -> Vec<Obstacle>,
    model: &SensorModel,
    room_from_sensor: &Isometry2<f64>,
    stamp: f64,
    rng: &mut Pcg64,
) -> Vec<f32> {
    cast_scan_with(
        room,
        dynamic,
        model,
        room_from_sensor,
        stamp,
        &NoiseModel::utm30lx(),
        rng,
    )
}

/// [`cast_scan`] with a chosen noise model (e.g. [`NoiseModel::none`] for exact ranges).
pub fn cast_scan_with(
    room: &Room,
    dynamic: &dyn Fn(f64) -> Vec<Obstacle>,
    model: &SensorModel,
    room_from_sensor: &Isometry2<f64>,
    stamp: f64,
    noise: &NoiseModel,
    rng: &mut Pcg64,
) -> Vec<f32> {
    SensorCaster::new(room, model, room_from_sensor).cast_with(stamp, dynamic, noise, rng)
}
