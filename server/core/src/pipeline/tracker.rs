//! Multi-person tracking: a constant-velocity Kalman filter per person, global
//! assignment of torso fits to tracks with gating (Hungarian), and the
//! lifecycle tentative → confirmed → coasting → deleted.
//!
//! A track gets its public `track_id` (1, 2, …) when it is confirmed, so ids
//! are never spent on clutter. A confirmed track that misses its person coasts
//! on its prediction (its velocity decaying, [`COAST_VELOCITY_TAU_S`]), its
//! gate widening with the time since its last update, and keeps its id through
//! occlusions up to `track_delete_s`. Each track also
//! learns its person's torso size from fits that saw the torso from several
//! sensors, and its orientation from its heading; both are handed back to the
//! fit as a [`ShapeHint`], which keeps single-arc fits unbiased.
//!
//! Two reported tracks on one person (closer than 0.75 `merge_m`) are one too
//! many: the one seen less recently or less often goes, unless both are
//! established (a second old) and were just updated from separate fits whose
//! torsos overlap by less than half: two people in contact, arm in arm.

use nalgebra::{Matrix2, Matrix4, Vector2, Vector4};
use serde::{Deserialize, Serialize};

use super::Person;
use super::assignment::Assigner;
use super::ellipse::{EllipseFit, ShapeHint};

/// Age from which a track counts as established (two established tracks in
/// contact are two people), seconds.
const ESTABLISHED_S: f64 = 1.0;

/// Time constant of the velocity of an unseen (coasting) track, seconds: after
/// 0.3 s unseen its prediction has slowed to 37 % of its last speed, and it has
/// moved at most 0.3 s × that speed on. The assignment gate grows with the time
/// unseen, so a person who walked on is found again.
pub const COAST_VELOCITY_TAU_S: f64 = 0.3;

/// Tracking parameters, from `Settings`.
#[derive(Clone, Copy, Debug)]
pub struct TrackerParams {
    /// Assignment gate around a freshly updated track, metres.
    pub gate_m: f64,
    /// The gate grows by this speed times the time since the last update, m/s.
    pub reacquire_speed_mps: f64,
    /// Standard deviation of the white-noise acceleration, m/s².
    pub accel_sigma_mps2: f64,
    /// Standard deviation of a torso fit seen by several sensors, metres.
    pub measurement_sigma_m: f64,
    /// Updates needed to confirm a track.
    pub confirm_hits: u32,
    /// A tentative track missing longer than this is deleted, seconds.
    pub tentative_miss_s: f64,
    /// A confirmed track missing longer than this is deleted, seconds.
    pub delete_s: f64,
    /// Coasting confirmed tracks are reported (at their prediction) up to this, seconds.
    pub report_coast_s: f64,
    /// ... and up to this while another reported person hides them from every sensor, seconds.
    pub occluded_coast_s: f64,
    /// A tentative track this close to a confirmed one is a duplicate, metres.
    pub merge_m: f64,
    /// Learning rate of the torso size from multi-sensor fits (0–1).
    pub shape_rate: f64,
    /// A track that never moved farther than this from where it appeared counts as still, metres.
    pub still_m: f64,
    /// Typical torso half-width, metres (a new track's shape).
    pub torso_half_width_m: f64,
    /// Typical torso half-depth, metres (a new track's shape).
    pub torso_half_depth_m: f64,
    /// Standard deviation of the typical torso size, metres.
    pub torso_size_sigma_m: f64,
}

/// Where a track is in its life.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum TrackStatus {
    /// Seen too few times to be reported.
    Tentative,
    /// Reported, updated in the last frame.
    Confirmed,
    /// Reported, currently not seen (moving on its prediction).
    Coasting,
}

/// One tracked person.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Track {
    /// Public id, 0 until confirmed.
    pub id: u64,
    /// State (x, y, vx, vy) in metres and m/s at `stamp`.
    pub state: Vector4<f64>,
    /// State covariance.
    pub covariance: Matrix4<f64>,
    /// Time of the state, seconds.
    pub stamp: f64,
    /// Time of the last update with a detection, seconds.
    pub last_update: f64,
    /// Lifecycle status.
    pub status: TrackStatus,
    /// Number of updates.
    pub hits: u32,
    /// Learned torso half-width, metres.
    pub half_width_m: f64,
    /// Learned torso half-depth, metres.
    pub half_depth_m: f64,
    /// Learned shoulder-line direction, radians.
    pub theta: f64,
    /// Number of multi-sensor fits that taught the shape.
    pub shape_views: u32,
    /// Time the track was created, seconds.
    pub born: f64,
    /// Where the track was created (x, y), metres.
    pub birth: (f64, f64),
    /// Whether it ever moved farther than `still_m` from its birth place (a
    /// person walking; an object put down and left has not).
    pub travelled: bool,
    /// Seconds of evidence, 0 to [`CARRY_EVIDENCE_MAX_S`], that the person
    /// carries something ahead of the torso: grows while its detections show
    /// it, shrinks while they do not; from [`CARRY_EVIDENCE_S`] on, only the
    /// torso part of its segment is fitted.
    pub carry_evidence_s: f64,
}

impl Track {
    /// The torso prior this track hands to the next fit.
    pub fn shape_hint(&self, params: &TrackerParams) -> ShapeHint {
        let (vx, vy) = (self.state[2], self.state[3]);
        let speed = (vx * vx + vy * vy).sqrt();
        // Walking people face their heading: shoulders across it.
        let (theta, theta_sigma) = if speed > 0.3 {
            (vy.atan2(vx) + std::f64::consts::FRAC_PI_2, 0.3)
        } else {
            (self.theta, 0.6)
        };
        let learned = (self.shape_views as f64 / 20.0).min(1.0);
        ShapeHint {
            theta,
            theta_sigma,
            half_width_m: self.half_width_m,
            half_depth_m: self.half_depth_m,
            size_sigma_m: params.torso_size_sigma_m * (1.0 - 0.6 * learned),
        }
    }
}

/// A torso detection of one frame.
#[derive(Clone, Copy, Debug)]
pub struct Detection {
    /// The fit.
    pub fit: EllipseFit,
    /// Whether its segment reached farther ahead than a torso (something carried).
    pub carried_ahead: bool,
}

/// Evidence from which a track counts as carrying something ahead, seconds
/// (turning walkers and runners show it for up to ~0.25 s at a time).
pub const CARRY_EVIDENCE_S: f64 = 0.5;

/// Most evidence a track keeps, seconds: a put-down box is forgotten within this.
pub const CARRY_EVIDENCE_MAX_S: f64 = 1.0;

impl Track {
    /// Whether the track counts as carrying something ahead of the torso.
    pub fn carries(&self) -> bool {
        self.carry_evidence_s >= CARRY_EVIDENCE_S
    }
}

/// All tracks of a room.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct Tracker {
    /// Live tracks, oldest first.
    tracks: Vec<Track>,
    /// Next public id.
    next_id: u64,
    /// Assignment buffers (scratch from here on: not state).
    #[serde(skip)]
    assigner: Assigner,
    /// Column assigned to each track.
    #[serde(skip)]
    assigned: Vec<Option<usize>>,
    /// Whether each detection was used.
    #[serde(skip)]
    used: Vec<bool>,
}

impl Tracker {
    /// No tracks; the first confirmed track gets id 1.
    pub fn new() -> Self {
        Self {
            next_id: 1,
            ..Self::default()
        }
    }

    /// The live tracks.
    pub fn tracks(&self) -> &[Track] {
        &self.tracks
    }

    /// Predicts every track to `stamp`.
    pub fn predict(&mut self, stamp: f64, params: &TrackerParams) {
        let q = params.accel_sigma_mps2 * params.accel_sigma_mps2;
        for t in &mut self.tracks {
            let dt = stamp - t.stamp;
            if dt.is_nan() || dt <= 0.0 {
                continue;
            }
            let dt = dt.min(5.0);
            let mut f = Matrix4::identity();
            f[(0, 2)] = dt;
            f[(1, 3)] = dt;
            let (d2, d3, d4) = (dt * dt, dt * dt * dt / 2.0, dt * dt * dt * dt / 4.0);
            let mut qm = Matrix4::zeros();
            qm[(0, 0)] = d4;
            qm[(1, 1)] = d4;
            qm[(0, 2)] = d3;
            qm[(2, 0)] = d3;
            qm[(1, 3)] = d3;
            qm[(3, 1)] = d3;
            qm[(2, 2)] = d2;
            qm[(3, 3)] = d2;
            if t.status == TrackStatus::Coasting {
                // Unseen, its velocity decays: the prediction of a person who turned
                // or stopped behind others does not run on across lines and zones.
                // The position moves by the integral of the decaying velocity.
                let decay = (-dt / COAST_VELOCITY_TAU_S).exp();
                f[(0, 2)] = COAST_VELOCITY_TAU_S * (1.0 - decay);
                f[(1, 3)] = COAST_VELOCITY_TAU_S * (1.0 - decay);
                f[(2, 2)] = decay;
                f[(3, 3)] = decay;
            }
            t.state = f * t.state;
            t.covariance = f * t.covariance * f.transpose() + qm * q;
            t.stamp = stamp;
        }
    }

    /// Assigns the detections of the frame at `stamp` (tracks already
    /// predicted to it), updates, creates, confirms and deletes tracks.
    pub fn update(&mut self, stamp: f64, detections: &[Detection], params: &TrackerParams) {
        let tracks = &self.tracks;
        let max_gate = 3.0 * params.gate_m;
        self.assigner.assign(
            tracks.len(),
            detections.len(),
            max_gate,
            |r, c| {
                let t = &tracks[r];
                let d = &detections[c].fit;
                let dist = ((t.state[0] - d.x).powi(2) + (t.state[1] - d.y).powi(2)).sqrt();
                let gate = (params.gate_m
                    + params.reacquire_speed_mps * (stamp - t.last_update).max(0.0))
                .min(max_gate);
                if dist < gate { dist } else { f64::INFINITY }
            },
            &mut self.assigned,
        );
        self.used.clear();
        self.used.resize(detections.len(), false);
        for (k, a) in self.assigned.iter().enumerate() {
            let Some(c) = *a else { continue };
            self.used[c] = true;
            let track = &mut self.tracks[k];
            let fit = &detections[c].fit;
            let dt = (stamp - track.last_update).clamp(0.0, CARRY_EVIDENCE_MAX_S);
            track.carry_evidence_s = if detections[c].carried_ahead {
                track.carry_evidence_s + dt
            } else {
                track.carry_evidence_s - dt
            }
            .clamp(0.0, CARRY_EVIDENCE_MAX_S);
            let sigma = if fit.sensor_count >= 2 {
                params.measurement_sigma_m
            } else {
                2.0 * params.measurement_sigma_m
            };
            kalman_update(track, fit.x, fit.y, sigma);
            let moved =
                (track.state[0] - track.birth.0).powi(2) + (track.state[1] - track.birth.1).powi(2);
            track.travelled |= moved > params.still_m * params.still_m;
            track.last_update = stamp;
            track.hits += 1;
            if fit.sensor_count >= 2 {
                let rate = params.shape_rate;
                track.half_width_m += rate * (fit.half_width_m - track.half_width_m);
                track.half_depth_m += rate * (fit.half_depth_m - track.half_depth_m);
                track.shape_views += 1;
            }
            track.theta = fit.theta;
            match track.status {
                TrackStatus::Tentative if track.hits >= params.confirm_hits => {
                    track.status = TrackStatus::Confirmed;
                    track.id = self.next_id;
                    self.next_id += 1;
                }
                TrackStatus::Coasting => track.status = TrackStatus::Confirmed,
                _ => {}
            }
        }
        // Missed tracks coast or die.
        for (k, track) in self.tracks.iter_mut().enumerate() {
            if self.assigned.get(k).copied().flatten().is_none()
                && track.status == TrackStatus::Confirmed
            {
                track.status = TrackStatus::Coasting;
            }
        }
        self.tracks.retain(|t| {
            let missing = stamp - t.last_update;
            match t.status {
                TrackStatus::Tentative => missing <= params.tentative_miss_s,
                _ => missing <= params.delete_s,
            }
        });
        // Duplicates of confirmed tracks (fragments of one person) die young.
        let confirmed: Vec<(f64, f64)> = self
            .tracks
            .iter()
            .filter(|t| t.status != TrackStatus::Tentative)
            .map(|t| (t.state[0], t.state[1]))
            .collect();
        let merge2 = params.merge_m * params.merge_m;
        self.tracks.retain(|t| {
            t.status != TrackStatus::Tentative
                || !confirmed
                    .iter()
                    .any(|c| (c.0 - t.state[0]).powi(2) + (c.1 - t.state[1]).powi(2) < merge2)
        });
        // Two reported tracks on one person: the one seen less often goes. Two
        // established tracks both just updated from separate segments whose
        // torsos overlap by less than half are two people in contact (arm in
        // arm), not one (a young fragment still goes).
        let duplicate2 = 0.5625 * merge2;
        let mut k = 0;
        while k < self.tracks.len() {
            let t = &self.tracks[k];
            let dominated = t.status != TrackStatus::Tentative
                && self.tracks.iter().enumerate().any(|(j, o)| {
                    let d2 = (o.state[0] - t.state[0]).powi(2) + (o.state[1] - t.state[1]).powi(2);
                    let both_seen = t.last_update == stamp
                        && o.last_update == stamp
                        && stamp - t.born >= ESTABLISHED_S
                        && stamp - o.born >= ESTABLISHED_S;
                    j != k
                        && o.status != TrackStatus::Tentative
                        && d2 < duplicate2
                        && !(both_seen && touching_not_overlapping(t, o, d2))
                        && (o.last_update > t.last_update
                            || (o.last_update == t.last_update && (o.hits, j) > (t.hits, k)))
                });
            if dominated {
                self.tracks.remove(k);
            } else {
                k += 1;
            }
        }
        // Unused detections start tentative tracks.
        for (c, d) in detections.iter().enumerate() {
            if self.used[c] {
                continue;
            }
            let f = &d.fit;
            if !(f.x.is_finite() && f.y.is_finite()) {
                continue;
            }
            let near_existing = self
                .tracks
                .iter()
                .any(|t| (t.state[0] - f.x).powi(2) + (t.state[1] - f.y).powi(2) < merge2);
            if near_existing {
                continue;
            }
            let mut covariance = Matrix4::zeros();
            let sp = params.measurement_sigma_m * 2.0;
            covariance[(0, 0)] = sp * sp;
            covariance[(1, 1)] = sp * sp;
            covariance[(2, 2)] = 1.0;
            covariance[(3, 3)] = 1.0;
            let mut track = Track {
                id: 0,
                state: Vector4::new(f.x, f.y, 0.0, 0.0),
                covariance,
                stamp,
                last_update: stamp,
                status: TrackStatus::Tentative,
                hits: 1,
                half_width_m: params.torso_half_width_m,
                half_depth_m: params.torso_half_depth_m,
                theta: f.theta,
                shape_views: 0,
                born: stamp,
                birth: (f.x, f.y),
                travelled: false,
                carry_evidence_s: 0.0,
            };
            if params.confirm_hits <= 1 {
                track.status = TrackStatus::Confirmed;
                track.id = self.next_id;
                self.next_id += 1;
            }
            self.tracks.push(track);
        }
    }

    /// The people to report at `stamp`: confirmed tracks, and coasting ones at
    /// their predicted position up to `report_coast_s`, or up to
    /// `occluded_coast_s` while [`hidden`] from every sensor in `origins`
    /// (the room positions of the sensors that deliver scans); ordered by id.
    pub fn people(
        &self,
        stamp: f64,
        params: &TrackerParams,
        origins: &[(f64, f64)],
        out: &mut Vec<Person>,
    ) {
        out.clear();
        let seen = |t: &Track| {
            t.status == TrackStatus::Confirmed
                || (t.status == TrackStatus::Coasting
                    && stamp - t.last_update <= params.report_coast_s)
        };
        for t in &self.tracks {
            let unseen = stamp - t.last_update;
            let report = seen(t)
                || (t.status == TrackStatus::Coasting
                    && unseen <= params.occluded_coast_s
                    && hidden(t, self.tracks.iter().filter(|u| seen(u)), origins));
            if report {
                out.push(Person {
                    track_id: t.id,
                    x: t.state[0],
                    y: t.state[1],
                    vx: t.state[2],
                    vy: t.state[3],
                });
            }
        }
        out.sort_by_key(|p| p.track_id);
    }
}

/// Share of a track's angular extent, seen from a sensor, that nearer people
/// must cover for it to count as hidden from that sensor.
const HIDDEN_SHARE: f64 = 0.5;

/// Whether track `t` is hidden from every sensor at `origins` by the torsos of
/// `others` (learned half-widths, as discs): from each sensor, people nearer
/// than it cover at least [`HIDDEN_SHARE`] of the angle its torso spans. A
/// person walking behind others in a crowd stays reported while unseen; one who
/// vanished in plain view (left the room) is not. No sensor: not hidden.
fn hidden<'a>(
    t: &Track,
    others: impl Iterator<Item = &'a Track> + Clone,
    origins: &[(f64, f64)],
) -> bool {
    let mut covered: Vec<(f64, f64)> = Vec::new();
    !origins.is_empty()
        && origins.iter().all(|&(ox, oy)| {
            let (dx, dy) = (t.state[0] - ox, t.state[1] - oy);
            let range = dx.hypot(dy);
            if range <= t.half_width_m {
                return false;
            }
            let bearing = dy.atan2(dx);
            let half = (t.half_width_m / range).asin();
            covered.clear();
            for u in others.clone() {
                if std::ptr::eq(u, t) {
                    continue;
                }
                let (ux, uy) = (u.state[0] - ox, u.state[1] - oy);
                let u_range = ux.hypot(uy);
                if u_range >= range || u_range <= u.half_width_m {
                    continue;
                }
                // Bearing of u relative to t's, wrapped into [-π, π).
                let mut rel = uy.atan2(ux) - bearing;
                rel = (rel + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                    - std::f64::consts::PI;
                let u_half = (u.half_width_m / u_range).asin();
                let (lo, hi) = ((rel - u_half).max(-half), (rel + u_half).min(half));
                if lo < hi {
                    covered.push((lo, hi));
                }
            }
            covered.sort_by(|a, b| a.0.total_cmp(&b.0));
            let (mut total, mut end) = (0.0, -half);
            for &(lo, hi) in &covered {
                if hi > end {
                    total += hi - lo.max(end);
                    end = hi;
                }
            }
            total >= HIDDEN_SHARE * 2.0 * half
        })
}

/// Whether the torsos of tracks `a` and `b` (learned sizes and orientations),
/// `d2` apart squared, overlap by less than half their extents along the line
/// between their centres.
fn touching_not_overlapping(a: &Track, b: &Track, d2: f64) -> bool {
    let d = d2.sqrt();
    if d <= 1e-9 {
        return false;
    }
    let (ux, uy) = ((b.state[0] - a.state[0]) / d, (b.state[1] - a.state[1]) / d);
    // Half-extent of a torso in direction u (shoulder line at `theta`).
    let extent = |t: &Track| {
        let (s, c) = t.theta.sin_cos();
        let (along, across) = (ux * c + uy * s, -ux * s + uy * c);
        (t.half_width_m.powi(2) * along * along + t.half_depth_m.powi(2) * across * across).sqrt()
    };
    d > 0.5 * (extent(a) + extent(b))
}

/// Kalman update of a constant-velocity track with a position measurement.
fn kalman_update(track: &mut Track, x: f64, y: f64, sigma: f64) {
    let p = track.covariance;
    let s = p.fixed_view::<2, 2>(0, 0) + Matrix2::identity() * (sigma * sigma);
    let Some(s_inv) = s.try_inverse() else { return };
    let pht = p.fixed_view::<4, 2>(0, 0).into_owned();
    let gain = pht * s_inv;
    let innovation = Vector2::new(x - track.state[0], y - track.state[1]);
    track.state += gain * innovation;
    let mut h = nalgebra::Matrix2x4::zeros();
    h[(0, 0)] = 1.0;
    h[(1, 1)] = 1.0;
    track.covariance = (Matrix4::identity() - gain * h) * p;
    // Keep it symmetric against round-off.
    track.covariance = (track.covariance + track.covariance.transpose()) * 0.5;
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> TrackerParams {
        TrackerParams {
            gate_m: 0.5,
            reacquire_speed_mps: 0.7,
            accel_sigma_mps2: 2.0,
            measurement_sigma_m: 0.02,
            confirm_hits: 4,
            tentative_miss_s: 0.1,
            delete_s: 2.0,
            report_coast_s: 0.2,
            occluded_coast_s: 1.0,
            merge_m: 0.25,
            shape_rate: 0.05,
            torso_half_width_m: 0.2,
            torso_half_depth_m: 0.12,
            torso_size_sigma_m: 0.03,
            still_m: 0.3,
        }
    }

    fn det(x: f64, y: f64) -> Detection {
        Detection {
            carried_ahead: false,
            fit: EllipseFit {
                x,
                y,
                theta: 0.0,
                half_width_m: 0.2,
                half_depth_m: 0.12,
                sensor_count: 2,
                rms_m: 0.0,
            },
        }
    }

    fn step(tracker: &mut Tracker, t: f64, dets: &[Detection]) -> Vec<Person> {
        tracker.predict(t, &params());
        tracker.update(t, dets, &params());
        let mut people = Vec::new();
        tracker.people(t, &params(), &[], &mut people);
        people
    }

    #[test]
    fn confirms_after_hits_and_estimates_velocity() {
        let mut tracker = Tracker::new();
        let mut people = Vec::new();
        for k in 0..80 {
            let t = k as f64 * 0.025;
            people = step(&mut tracker, t, &[det(1.0 + 1.2 * t, 2.0)]);
            if k < 3 {
                assert!(people.is_empty());
            }
        }
        assert_eq!(people.len(), 1);
        assert_eq!(people[0].track_id, 1);
        assert!((people[0].vx - 1.2).abs() < 0.05 && people[0].vy.abs() < 0.05);
    }

    #[test]
    fn keeps_its_id_through_a_1_5_s_occlusion() {
        let mut tracker = Tracker::new();
        let pos = |t: f64| 1.0 + 1.0 * t;
        let mut t = 0.0;
        while t < 2.0 {
            step(&mut tracker, t, &[det(pos(t), 2.0)]);
            t += 0.025;
        }
        while t < 3.5 {
            step(&mut tracker, t, &[]);
            t += 0.025;
        }
        let mut people = Vec::new();
        while t < 4.0 {
            people = step(&mut tracker, t, &[det(pos(t), 2.0)]);
            t += 0.025;
        }
        assert_eq!(people.len(), 1);
        assert_eq!(people[0].track_id, 1);
    }

    /// Two people walking at y = 2 (x 2.0 and 3.0, 1 m/s); after 1 s the far
    /// one is no longer detected. With the sensor at `origin`, how many are
    /// reported at each of 0.1 s, 0.5 s, 0.9 s and 1.2 s after that.
    fn reported_after_one_vanishes(origin: (f64, f64)) -> Vec<usize> {
        let mut tracker = Tracker::new();
        let mut t = 0.0;
        let mut counts = Vec::new();
        while t < 2.3 {
            let dets = if t < 1.0 {
                vec![det(2.0 + t, 2.0), det(3.0 + t, 2.0)]
            } else {
                vec![det(2.0 + t, 2.0)]
            };
            tracker.predict(t, &params());
            tracker.update(t, &dets, &params());
            let mut people = Vec::new();
            tracker.people(t, &params(), &[origin], &mut people);
            for at in [1.1, 1.5, 1.9, 2.2] {
                if (t - at).abs() < 0.012 {
                    counts.push(people.len());
                }
            }
            t += 0.025;
        }
        counts
    }

    #[test]
    fn an_unseen_person_hidden_behind_another_stays_reported_up_to_the_occluded_coast() {
        // The sensor looks along the line of walking: the near person hides the far one.
        assert_eq!(reported_after_one_vanishes((0.0, 2.0)), vec![2, 2, 2, 1]);
    }

    #[test]
    fn an_unseen_person_in_plain_view_is_dropped_after_the_report_coast() {
        // The sensor looks across the line of walking: nobody hides the far one, who left.
        assert_eq!(reported_after_one_vanishes((2.5, 0.0)), vec![2, 1, 1, 1]);
    }

    #[test]
    fn an_unseen_track_slows_down_instead_of_running_on() {
        let mut tracker = Tracker::new();
        let mut t = 0.0;
        while t < 1.0 {
            step(&mut tracker, t, &[det(1.0 + t, 2.0)]);
            t += 0.025;
        }
        let last_x = tracker.tracks()[0].state[0];
        while t < 2.0 {
            step(&mut tracker, t, &[]);
            t += 0.025;
        }
        let track = &tracker.tracks()[0];
        // At 1 m/s, constant velocity would have gone on 1 m; the decaying one about τ.
        let on = track.state[0] - last_x;
        assert!(
            on > 0.5 * COAST_VELOCITY_TAU_S && on < 1.2 * COAST_VELOCITY_TAU_S,
            "{on}"
        );
        assert!(track.state[2].abs() < 0.1, "{}", track.state[2]);
    }

    #[test]
    fn two_people_passing_face_to_face_keep_their_ids() {
        let mut tracker = Tracker::new();
        let mut t = 0.0;
        let mut first = Vec::new();
        let mut last = Vec::new();
        while t < 5.0 {
            // P1 walks +x on y = 2.0, P2 walks −x on y = 2.5.
            let dets = [det(0.5 + 1.2 * t, 2.0), det(6.5 - 1.2 * t, 2.5)];
            let people = step(&mut tracker, t, &dets);
            if t > 0.5 && first.is_empty() {
                first = people.clone();
            }
            last = people;
            t += 0.025;
        }
        assert_eq!(first.len(), 2);
        assert_eq!(last.len(), 2);
        for (a, b) in first.iter().zip(&last) {
            assert_eq!(a.track_id, b.track_id);
            // Same lane (y) as at the start: no swap.
            assert!((a.y - b.y).abs() < 0.05);
        }
    }

    /// Two people walking +y side by side (shoulder lines along x) whose tracks
    /// come `gap_m` apart (centre to centre) at `close_at_s`; the ids reported after 3.5 s.
    fn side_by_side_ids(second_from_s: f64, close_at_s: f64, gap_m: f64) -> Vec<u64> {
        let params = TrackerParams {
            merge_m: 0.4,
            ..params()
        };
        let mut tracker = Tracker::new();
        let mut people = Vec::new();
        let mut t = 0.0;
        while t < 3.5 {
            let y = 1.0 + 0.9 * t;
            // Approach over 0.3 s from 0.6 m apart.
            let f = ((t - close_at_s) / 0.3 + 1.0).clamp(0.0, 1.0);
            let apart = 0.6 + (gap_m - 0.6) * f;
            let mut dets = vec![det(2.0, y)];
            if t >= second_from_s {
                dets.push(det(2.0 + apart, y));
            }
            tracker.predict(t, &params);
            tracker.update(t, &dets, &params);
            tracker.people(t, &params, &[], &mut people);
            t += 0.025;
        }
        people.iter().map(|p| p.track_id).collect()
    }

    #[test]
    fn two_established_people_in_contact_keep_both_tracks() {
        // 0.28 m apart with 0.2 m half-widths: touching, overlapping by less than half.
        assert_eq!(side_by_side_ids(0.0, 2.0, 0.28), vec![1, 2]);
        // 0.15 m apart the torsos overlap by more than half: one person, one track.
        assert_eq!(side_by_side_ids(0.0, 2.0, 0.15).len(), 1);
        // A track younger than a second that closes in on another is a fragment.
        assert_eq!(side_by_side_ids(2.0, 2.5, 0.28).len(), 1);
    }

    #[test]
    fn lonely_clutter_never_gets_an_id() {
        let mut tracker = Tracker::new();
        for k in 0..40 {
            let t = k as f64 * 0.025;
            let dets: Vec<_> = if k % 5 == 0 {
                vec![det(3.0, 3.0)]
            } else {
                vec![]
            };
            assert!(step(&mut tracker, t, &dets).is_empty());
        }
    }
}
