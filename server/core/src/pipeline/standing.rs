//! People standing still from the first scan, told apart from furniture.
//!
//! A room that opens with someone already standing still (a queue, an office)
//! gives a background with that person in it: the farthest stable range of
//! their beams is their torso. Early in the session ([`RoomPipeline`]'s
//! `standing_start_*` settings) the sensors' first ranges are searched for what
//! a person has and furniture does not:
//! - in each sensor, a short run of beams closer than what lies on both sides
//!   of it (a free-standing object, not a stretch of wall), torso-sized;
//! - the runs of several sensors at one place, which together fit a torso
//!   ellipse closely (the fit the tracker uses), torso-sized in both axes;
//! - seen from every side as a curved outline: a box or a pillar shows a
//!   straight face to at least one sensor, a torso to none.
//!
//! The beams of such a candidate are *held* in the background
//! ([`super::background::Background::hold`]): they stay foreground while they
//! see the person, and the farther surface behind them replaces them when the
//! person steps away, so the hole they leave is repaired without a ghost.
//!
//! [`RoomPipeline`]: super::RoomPipeline

use nalgebra::Isometry2;

use super::cluster::Representative;
use super::ellipse::{self, EllipseFit, TorsoModel};
use super::foreground::BeamDirections;

/// Parameters of the search, from `Settings`.
#[derive(Clone, Copy, Debug)]
pub struct StandingParams {
    /// Consecutive returns farther apart than this (room frame) end a run, metres.
    pub continuity_m: f64,
    /// What lies beside a run must be farther than it by more than this, metres.
    pub margin_m: f64,
    /// How far beside a run to look for what lies behind it (past an arm), metres.
    pub beside_m: f64,
    /// Shortest and longest run (end to end), metres.
    pub width_range_m: (f64, f64),
    /// Fewest returns in a run.
    pub min_points: usize,
    /// Fewest sensors that must see a candidate.
    pub min_sensors: usize,
    /// Largest RMS distance of the candidate's returns to the fitted torso, metres.
    pub max_fit_rms_m: f64,
    /// A run whose returns lie within this RMS of one straight line is a flat face, metres.
    pub flat_rms_m: f64,
}

/// One sensor's first ranges and where it stands.
pub struct SensorView<'a> {
    /// Pose of the sensor in the room.
    pub room_from_sensor: &'a Isometry2<f64>,
    /// Beam direction tables.
    pub directions: &'a BeamDirections,
    /// Ranges per beam, metres (NaN = no return).
    pub ranges: &'a [f32],
}

/// The returns of one sensor on a candidate: beams `first..=last`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Run {
    /// Index of the sensor in the views.
    pub sensor: usize,
    /// First beam.
    pub first: usize,
    /// Last beam.
    pub last: usize,
}

/// A person standing still, found in the first ranges.
#[derive(Clone, Debug, PartialEq)]
pub struct Candidate {
    /// The torso fitted to all its returns.
    pub fit: EllipseFit,
    /// Its beams, per sensor.
    pub runs: Vec<Run>,
}

/// The mean range per beam over a sensor's first scans (the search looks at
/// means, so the range noise does not hide a torso's curvature).
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct FirstRanges {
    /// Sum of the returns per beam, metres.
    sum: Vec<f64>,
    /// Returns per beam.
    count: Vec<u32>,
    /// Scans added.
    scans: u32,
}

impl FirstRanges {
    /// Adds one scan's ranges (NaN = no return).
    pub fn add(&mut self, ranges: &[f32]) {
        if self.sum.len() != ranges.len() {
            self.sum = vec![0.0; ranges.len()];
            self.count = vec![0; ranges.len()];
            self.scans = 0;
        }
        for ((s, c), &r) in self.sum.iter_mut().zip(self.count.iter_mut()).zip(ranges) {
            if r.is_finite() {
                *s += r as f64;
                *c += 1;
            }
        }
        self.scans += 1;
    }

    /// Scans added so far.
    pub fn scans(&self) -> u32 {
        self.scans
    }

    /// The mean range per beam; NaN where fewer than half the scans had a return.
    pub fn mean(&self) -> Vec<f32> {
        self.sum
            .iter()
            .zip(&self.count)
            .map(|(&s, &c)| {
                if 2 * c >= self.scans.max(1) {
                    (s / c as f64) as f32
                } else {
                    f32::NAN
                }
            })
            .collect()
    }
}

/// One scan kept while the search is pending: (stamp, pose x, y, angle, filtered ranges).
type KeptScan = (f64, [f64; 3], Vec<f32>);

/// At most this many scans per sensor are kept while the search is pending
/// (it runs within `fusion_lag_s` of the first scans: 0.25 s is 10 scans at 40 Hz).
const MAX_KEPT_SCANS: usize = 64;

/// The search for people standing from the first scan, while it is pending.
///
/// Each sensor's scans stamped within `standing_start_s` of its own first are
/// averaged ([`FirstRanges`]); the search runs once every sensor's window is
/// complete (or `fusion_lag_s` after the first window ended, without silent
/// sensors). Its beams are held from each sensor's window end; the scans of a
/// sensor after its window that were processed before the search ran are kept,
/// so their held returns join their frames late, as if the hold had been there:
/// which sensor's scans come first does not change the frames.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct StandingSearch {
    /// Per sensor, the stamp of its first scan (NaN before it), seconds.
    first_stamp: Vec<f64>,
    /// Per sensor, its first scans' mean ranges.
    first: Vec<FirstRanges>,
    /// Per sensor, the scans after its window processed before the search ran.
    kept: Vec<Vec<KeptScan>>,
    /// Whether the search has run (or is off).
    done: bool,
    /// People found by the search.
    found: usize,
}

impl StandingSearch {
    /// A pending search over `sensor_count` sensors; `enabled` = false never searches.
    pub fn new(sensor_count: usize, enabled: bool) -> Self {
        Self {
            first_stamp: vec![f64::NAN; sensor_count],
            first: vec![FirstRanges::default(); sensor_count],
            kept: vec![Vec::new(); sensor_count],
            done: !enabled,
            found: 0,
        }
    }

    /// Whether the search is still to run.
    pub fn is_pending(&self) -> bool {
        !self.done
    }

    /// People found by the search.
    pub fn found(&self) -> usize {
        self.found
    }

    /// End of sensor `s`'s window (NaN before its first scan), seconds.
    pub fn window_end(&self, s: usize, window_s: f64) -> f64 {
        self.first_stamp.get(s).copied().unwrap_or(f64::NAN) + window_s
    }

    /// Notes a scan's raw ranges; true when it lies in its sensor's window.
    pub fn note_scan(&mut self, s: usize, stamp: f64, ranges: &[f32], window_s: f64) -> bool {
        if self.done {
            return false;
        }
        let Some(first) = self.first_stamp.get_mut(s) else {
            return false;
        };
        if first.is_nan() {
            *first = stamp;
        }
        let in_window = stamp < *first + window_s || self.first[s].scans() == 0;
        if in_window {
            self.first[s].add(ranges);
        }
        in_window
    }

    /// Keeps a scan after its window (the search has not run yet).
    pub fn keep(&mut self, s: usize, stamp: f64, pose: [f64; 3], estimate: &[f32]) {
        if let Some(kept) = self.kept.get_mut(s)
            && !self.done
            && kept.len() < MAX_KEPT_SCANS
        {
            kept.push((stamp, pose, estimate.to_vec()));
        }
    }

    /// Whether the search can run: every sensor's window is complete, or the
    /// newest scan is `lag_s` past the earliest window's end.
    pub fn is_ready(&self, last_stamps: &[f64], newest: f64, window_s: f64, lag_s: f64) -> bool {
        if self.done {
            return false;
        }
        let earliest = self
            .first_stamp
            .iter()
            .copied()
            .filter(|t| t.is_finite())
            .fold(f64::INFINITY, f64::min);
        if !earliest.is_finite() {
            return false;
        }
        let all = self
            .first_stamp
            .iter()
            .zip(last_stamps)
            .all(|(&f, &l)| f.is_finite() && l >= f + window_s);
        all || newest >= earliest + window_s + lag_s
    }

    /// Ends the search: each sensor's mean first ranges (empty for a sensor
    /// without scans) and its kept scans; records how many people were found.
    pub fn finish(&mut self) -> (Vec<Vec<f32>>, Vec<Vec<KeptScan>>) {
        self.done = true;
        let means = self
            .first
            .iter()
            .map(|f| if f.scans() > 0 { f.mean() } else { Vec::new() })
            .collect();
        self.first = Vec::new();
        (means, std::mem::take(&mut self.kept))
    }

    /// Records the number of people found.
    pub fn set_found(&mut self, found: usize) {
        self.found = found;
    }
}

/// A run with its returns in the room frame.
struct Found {
    run: Run,
    points: Vec<(f64, f64, f64, f64)>,
    centre: (f64, f64),
}

/// The runs of one sensor: free-standing, torso-sized groups of returns.
fn runs_of(sensor: usize, view: &SensorView, params: &StandingParams, out: &mut Vec<Found>) {
    let n = view.ranges.len();
    let point = |i: usize| -> Option<(f64, f64, f64, f64)> {
        let r = *view.ranges.get(i)?;
        if !r.is_finite() {
            return None;
        }
        view.directions.point(view.room_from_sensor, i, r as f64)
    };
    let mut i = 0;
    while i < n {
        let Some(start) = point(i) else {
            i += 1;
            continue;
        };
        let mut points = vec![start];
        let mut last = i;
        let mut j = i + 1;
        // One missing return (a dropout) does not end a run.
        while j < n && j <= last + 2 {
            if let Some(p) = point(j) {
                let q = points[points.len() - 1];
                if ((p.0 - q.0).powi(2) + (p.1 - q.1).powi(2)).sqrt() > params.continuity_m {
                    break;
                }
                points.push(p);
                last = j;
            }
            j += 1;
        }
        let run_first = i;
        i = last + 1;
        let (a, b) = (points[0], points[points.len() - 1]);
        let width = ((a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)).sqrt();
        if points.len() < params.min_points {
            continue;
        }
        if width < params.width_range_m.0 || width > params.width_range_m.1 {
            continue;
        }
        // Free-standing: on both sides, within an arm's width of beams, some return
        // is farther by the margin (or there is none); a piece of wall between two
        // occluders has only closer returns beside it.
        let range_at = |k: usize| view.ranges.get(k).copied().unwrap_or(f32::NAN) as f64;
        let spacing = width / (points.len() - 1).max(1) as f64;
        let window = ((params.beside_m / spacing.max(1e-4)).ceil() as usize).clamp(2, 64);
        let farther_beside = |inner: f64, side: &mut dyn Iterator<Item = usize>| {
            let mut any_return = false;
            for k in side.take(window) {
                let r = range_at(k);
                if r.is_finite() {
                    any_return = true;
                    if r > inner + params.margin_m {
                        return true;
                    }
                }
            }
            !any_return
        };
        let left = farther_beside(range_at(run_first), &mut (0..run_first).rev());
        let right = farther_beside(range_at(last), &mut (last + 1..n));
        if !(left && right) {
            continue;
        }
        let m = points.len() as f64;
        let centre = (
            points.iter().map(|p| p.0).sum::<f64>() / m,
            points.iter().map(|p| p.1).sum::<f64>() / m,
        );
        out.push(Found {
            run: Run {
                sensor,
                first: run_first,
                last,
            },
            points,
            centre,
        });
    }
}

/// RMS distance of points to their total-least-squares line (metres) and the
/// line's direction (radians).
fn line_fit(points: &[(f64, f64, f64, f64)]) -> (f64, f64) {
    let m = points.len() as f64;
    if m < 3.0 {
        return (0.0, 0.0);
    }
    let (cx, cy) = (
        points.iter().map(|p| p.0).sum::<f64>() / m,
        points.iter().map(|p| p.1).sum::<f64>() / m,
    );
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for p in points {
        let (dx, dy) = (p.0 - cx, p.1 - cy);
        sxx += dx * dx;
        sxy += dx * dy;
        syy += dy * dy;
    }
    // Smallest eigenvalue of the scatter matrix = sum of squared distances to the line.
    let tr = sxx + syy;
    let det = sxx * syy - sxy * sxy;
    let smallest = 0.5 * (tr - (tr * tr - 4.0 * det).max(0.0).sqrt());
    let direction = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    ((smallest.max(0.0) / m).sqrt(), direction)
}

/// Whether a run is flat: one straight face, or two meeting at a square-ish
/// corner (a box); two chords of a curved torso meet at a shallow angle.
fn is_flat(points: &[(f64, f64, f64, f64)], flat_rms_m: f64) -> bool {
    if line_fit(points).0 <= flat_rms_m {
        return true;
    }
    let n = points.len();
    (4..n.saturating_sub(3)).any(|k| {
        let (rms_a, dir_a) = line_fit(&points[..k]);
        let (rms_b, dir_b) = line_fit(&points[k..]);
        let turn = (dir_a - dir_b).rem_euclid(std::f64::consts::PI);
        let turn = turn.min(std::f64::consts::PI - turn);
        rms_a <= flat_rms_m && rms_b <= flat_rms_m && turn > 1.1
    })
}

/// People standing in the views (see the module doc), as torso fits with their beams.
pub fn find(views: &[SensorView], torso: &TorsoModel, params: &StandingParams) -> Vec<Candidate> {
    let mut found = Vec::new();
    for (s, view) in views.iter().enumerate() {
        runs_of(s, view, params, &mut found);
    }
    // Group runs of different sensors around one place (a torso's reach).
    let reach2 = (2.0 * torso.half_width_range_m.1).powi(2);
    let mut group_of: Vec<Option<usize>> = vec![None; found.len()];
    let mut groups: Vec<Vec<usize>> = Vec::new();
    for k in 0..found.len() {
        if group_of[k].is_some() {
            continue;
        }
        let g = groups.len();
        group_of[k] = Some(g);
        let mut members = vec![k];
        for j in k + 1..found.len() {
            let near = members.iter().any(|&m| {
                let (a, b) = (found[m].centre, found[j].centre);
                (a.0 - b.0).powi(2) + (a.1 - b.1).powi(2) < reach2
            });
            if group_of[j].is_none() && near {
                group_of[j] = Some(g);
                members.push(j);
            }
        }
        groups.push(members);
    }
    let mut out = Vec::new();
    for members in groups {
        let mut sensors: Vec<usize> = members.iter().map(|&m| found[m].run.sensor).collect();
        sensors.sort_unstable();
        sensors.dedup();
        if sensors.len() < params.min_sensors {
            continue;
        }
        if members
            .iter()
            .any(|&m| is_flat(&found[m].points, params.flat_rms_m))
        {
            continue;
        }
        let reps: Vec<Representative> = members
            .iter()
            .flat_map(|&m| {
                let sensor = found[m].run.sensor;
                found[m].points.iter().map(move |p| Representative {
                    x: p.0,
                    y: p.1,
                    weight: 1.0,
                    ray_x: p.2,
                    ray_y: p.3,
                    sensors: 1u64 << (sensor % 64),
                    track: None,
                })
            })
            .collect();
        let all: Vec<usize> = (0..reps.len()).collect();
        let Some(fit) = ellipse::fit(&reps, &all, torso, None) else {
            continue;
        };
        let within = |v: f64, (lo, hi): (f64, f64)| v > lo + 1e-3 && v < hi - 1e-3;
        if fit.rms_m > params.max_fit_rms_m
            || !within(fit.half_width_m, torso.half_width_range_m)
            || !within(fit.half_depth_m, torso.half_depth_range_m)
        {
            continue;
        }
        out.push(Candidate {
            fit,
            runs: members.iter().map(|&m| found[m].run).collect(),
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::Settings;
    use crate::sim::{Simulator, scenarios};

    /// What the search finds in the first scans of a scenario.
    fn first_views(scenario: crate::sim::Scenario, seed: u64) -> Vec<Candidate> {
        let sensors = scenario.sensors.clone();
        let settings = Settings::default();
        let mut averages = vec![FirstRanges::default(); sensors.len()];
        for s in Simulator::new(scenario, seed) {
            if s.scan.stamp - crate::sim::DEFAULT_START_STAMP > settings.standing_start_s {
                break;
            }
            averages[s.scan.sensor].add(&s.scan.ranges);
        }
        let first: Vec<Option<Vec<f32>>> = averages.iter().map(|a| Some(a.mean())).collect();
        let dirs: Vec<BeamDirections> = sensors
            .iter()
            .map(|s| BeamDirections::new(&s.model))
            .collect();
        let views: Vec<SensorView> = sensors
            .iter()
            .zip(&dirs)
            .zip(&first)
            .map(|((s, d), r)| SensorView {
                room_from_sensor: &s.room_from_sensor,
                directions: d,
                ranges: r.as_deref().unwrap_or(&[]),
            })
            .collect();
        find(&views, &settings.torso_model(), &settings.standing_params())
    }

    #[test]
    fn finds_the_person_standing_from_the_first_scan_and_not_the_furniture() {
        for seed in 1..=5 {
            let found = first_views(scenarios::standing_from_start(), seed);
            assert_eq!(found.len(), 1, "seed {seed}: {found:?}");
            let f = &found[0].fit;
            assert!(
                ((f.x - 2.6).powi(2) + (f.y - 2.0).powi(2)).sqrt() < 0.05,
                "{f:?}"
            );
            assert!(found[0].runs.len() >= 2);
            // The empty paper room: cabinets and the pillar are furniture.
            let empty = first_views(scenarios::line(), seed);
            assert!(empty.is_empty(), "seed {seed}: {empty:?}");
        }
    }
}
