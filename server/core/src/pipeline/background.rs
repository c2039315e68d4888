//! Per-beam static background, learned from the session's first seconds and
//! kept up to date slowly where nobody is tracked.
//!
//! Each beam keeps the farthest *stable* range it has seen: a farther range that
//! holds for `background_stable_s` replaces the background at once, so a person
//! present from the first scan occludes a beam only until they step away. A
//! closer range (something new in front of the wall) is foreground; it becomes
//! background only after it has stayed put for `furniture_absorb_s` without a
//! confirmed track near it, so people standing still are never absorbed while
//! moved furniture eventually is. Ranges within the margin of the background
//! pull it slowly (time constant `background_tau_s`) to follow drift.

use serde::{Deserialize, Serialize};

/// Parameters of the background model, taken from `Settings`.
#[derive(Clone, Copy, Debug)]
pub struct BackgroundParams {
    /// Seconds of scan time after the first scan until the background counts as learned.
    pub learn_s: f64,
    /// How long a farther range must hold before it replaces the background, seconds.
    pub stable_s: f64,
    /// How long a closer static object must stay, untracked, to become background, seconds.
    pub absorb_s: f64,
    /// Time constant of the slow update within the margin, seconds.
    pub tau_s: f64,
    /// A return is foreground when closer than the background by more than this, metres.
    pub margin_m: f64,
    /// Two ranges of a beam count as the same surface within this, metres.
    pub same_surface_m: f64,
}

/// The change candidates of one beam.
#[derive(Clone, Copy, Debug, Serialize, Deserialize)]
struct Candidates {
    /// Candidate farther range, metres (NaN = none).
    far: f32,
    /// Candidate closer range, metres (NaN = none).
    near: f32,
    /// Stamp when the farther candidate was first seen, seconds.
    far_since: f64,
    /// Stamp since when the closer candidate has been static and untracked, seconds.
    near_since: f64,
}

impl Candidates {
    /// Follows a return `z` farther than the background: true once the same surface
    /// has been seen for `stable_s` (then both candidates are cleared), false while
    /// it is new or still settling.
    fn farther_holds(&mut self, z: f32, stamp: f64, same: f32, stable_s: f64) -> bool {
        // Written so that a NaN candidate (none yet) starts a new one.
        if (z - self.far).abs() <= same {
            let holds = stamp - self.far_since >= stable_s;
            if holds {
                self.far = f32::NAN;
                self.near = f32::NAN;
            }
            return holds;
        }
        self.far = z;
        self.far_since = stamp;
        false
    }
}

/// The background state of every beam of one sensor. Beams may be *held*
/// ([`Background::hold`]): a person stands there from the first scan, so their
/// returns are foreground until the surface behind them shows and replaces them.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Background {
    /// Background range per beam, metres; NaN = no return seen yet (anything is foreground).
    range: Vec<f32>,
    /// Change candidates per beam.
    candidates: Vec<Candidates>,
    /// Stamp of the first scan, seconds (NaN before it).
    first_stamp: f64,
    /// Stamp of the last scan, seconds.
    last_stamp: f64,
    /// Per beam, the range of the person standing there (NaN = not held), metres.
    held: Vec<f32>,
    /// Per held beam, the last stamp its return was on a protecting track (or it was held), seconds.
    held_seen: Vec<f64>,
}

impl Background {
    /// An empty background for `beam_count` beams.
    pub fn new(beam_count: usize) -> Self {
        Self {
            range: vec![f32::NAN; beam_count],
            candidates: vec![
                Candidates {
                    far: f32::NAN,
                    near: f32::NAN,
                    far_since: 0.0,
                    near_since: 0.0,
                };
                beam_count
            ],
            first_stamp: f64::NAN,
            last_stamp: f64::NAN,
            held: vec![f32::NAN; beam_count],
            held_seen: vec![f64::NAN; beam_count],
        }
    }

    /// Holds beams `first..=last` at `ranges` (a person standing there, see
    /// [`super::standing`]) from `stamp` on: returns up to the margin behind
    /// that range are foreground, until a farther range holds for the stable
    /// time (the person stepped away: the hole is repaired) or they are off
    /// every protecting track for the absorb time (furniture after all).
    pub fn hold(&mut self, first: usize, last: usize, ranges: &[f32], stamp: f64) {
        let n = self.range.len();
        self.held.resize(n, f32::NAN);
        self.held_seen.resize(n, f64::NAN);
        for i in first..=last.min(n.saturating_sub(1)) {
            if let Some(&r) = ranges.get(i)
                && r.is_finite()
            {
                self.held[i] = r;
                self.held_seen[i] = stamp;
            }
        }
    }

    /// Number of beams held.
    pub fn held_count(&self) -> usize {
        self.held.iter().filter(|h| h.is_finite()).count()
    }

    /// Whether beam `i` is held.
    pub fn is_held(&self, i: usize) -> bool {
        self.held.get(i).is_some_and(|h| h.is_finite())
    }

    /// Whether the learning period has passed.
    pub fn is_learned(&self, params: &BackgroundParams) -> bool {
        self.last_stamp - self.first_stamp >= params.learn_s
    }

    /// The background ranges, metres (NaN where no return has been seen).
    pub fn ranges(&self) -> &[f32] {
        &self.range
    }

    /// Whether a filtered range on beam `i` is in front of the background.
    #[inline]
    pub fn is_foreground(&self, i: usize, range: f32, params: &BackgroundParams) -> bool {
        if !range.is_finite() {
            return false;
        }
        if let Some(&held) = self.held.get(i)
            && held.is_finite()
        {
            return range < held + params.margin_m as f32;
        }
        match self.range.get(i) {
            Some(bg) if bg.is_finite() => range < bg - params.margin_m as f32,
            Some(_) => true,
            None => false,
        }
    }

    /// Feeds one scan's filtered ranges (NaN = no return). `is_tracked(i, range)`
    /// tells whether beam `i`'s return lies on a confirmed track; such returns
    /// are never absorbed.
    pub fn update(
        &mut self,
        stamp: f64,
        ranges: &[f32],
        params: &BackgroundParams,
        mut is_tracked: impl FnMut(usize, f32) -> bool,
    ) {
        if self.first_stamp.is_nan() {
            self.first_stamp = stamp;
        }
        let dt = if self.last_stamp.is_finite() {
            (stamp - self.last_stamp).clamp(0.0, 1.0)
        } else {
            0.0
        };
        self.last_stamp = stamp;
        let alpha = (dt / params.tau_s.max(1e-6)).min(1.0) as f32;
        let margin = params.margin_m as f32;
        let same = params.same_surface_m as f32;
        let n = self.range.len();
        self.held.resize(n, f32::NAN);
        self.held_seen.resize(n, f64::NAN);
        let beams = self
            .range
            .iter_mut()
            .zip(self.candidates.iter_mut())
            .zip(ranges.iter());
        for (i, ((bg, c), &z)) in beams.enumerate() {
            if !z.is_finite() {
                continue;
            }
            if let Some(held) = self.held.get_mut(i)
                && held.is_finite()
            {
                let Some(seen) = self.held_seen.get_mut(i) else {
                    continue;
                };
                if z > *held + margin {
                    // Past the person: once it holds, the hole they leave is repaired.
                    if c.farther_holds(z, stamp, same, params.stable_s) {
                        *bg = z;
                        *held = f32::NAN;
                    }
                } else {
                    c.far = f32::NAN;
                    if is_tracked(i, z) {
                        *seen = stamp;
                    } else if stamp - *seen >= params.absorb_s {
                        *bg = *held;
                        *held = f32::NAN;
                    }
                }
                continue;
            }
            if !bg.is_finite() {
                *bg = z;
                c.far = f32::NAN;
                c.near = f32::NAN;
                continue;
            }
            if z > *bg + margin {
                // Farther than the background: what stood there has moved away.
                if c.farther_holds(z, stamp, same, params.stable_s) {
                    *bg = z;
                }
            } else if z < *bg - margin {
                c.far = f32::NAN;
                let same_candidate = (z - c.near).abs() <= same;
                if !same_candidate || is_tracked(i, z) {
                    // A person (or something new or moving): restart the clock.
                    c.near = z;
                    c.near_since = stamp;
                } else if stamp - c.near_since >= params.absorb_s {
                    *bg = z;
                    c.near = f32::NAN;
                }
            } else {
                c.far = f32::NAN;
                c.near = f32::NAN;
                *bg += alpha * (z - *bg);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> BackgroundParams {
        BackgroundParams {
            learn_s: 2.0,
            stable_s: 0.25,
            absorb_s: 10.0,
            tau_s: 30.0,
            margin_m: 0.1,
            same_surface_m: 0.05,
        }
    }

    fn feed(bg: &mut Background, t0: f64, seconds: f64, ranges: &[f32], tracked: bool) -> f64 {
        let mut t = t0;
        while t < t0 + seconds {
            bg.update(t, ranges, &params(), |_, _| tracked);
            t += 0.025;
        }
        t
    }

    #[test]
    fn learns_the_farthest_stable_range_under_a_person_present_from_the_start() {
        let mut bg = Background::new(2);
        // Beam 0 sees a person at 1.5 m in front of a wall at 4 m; beam 1 the wall.
        let t = feed(&mut bg, 0.0, 1.0, &[1.5, 4.0], false);
        assert!(!bg.is_foreground(0, 1.5, &params()));
        // The person steps away: after the stable time the wall is the background.
        let t = feed(&mut bg, t, 0.5, &[4.0, 4.0], false);
        assert!((bg.ranges()[0] - 4.0).abs() < 1e-3);
        // The person returns: now foreground.
        assert!(bg.is_foreground(0, 1.5, &params()));
        let _ = feed(&mut bg, t, 1.5, &[4.0, 4.0], false);
        assert!(bg.is_learned(&params()));
    }

    #[test]
    fn a_tracked_person_standing_still_is_never_absorbed() {
        let mut bg = Background::new(1);
        let t = feed(&mut bg, 0.0, 2.0, &[4.0], false);
        let _ = feed(&mut bg, t, 120.0, &[2.0], true);
        assert!(bg.is_foreground(0, 2.0, &params()));
        assert!((bg.ranges()[0] - 4.0).abs() < 1e-3);
    }

    #[test]
    fn moved_furniture_becomes_background_after_the_absorb_time() {
        let mut bg = Background::new(1);
        let t = feed(&mut bg, 0.0, 2.0, &[4.0], false);
        let t = feed(&mut bg, t, 9.0, &[2.0], false);
        assert!(bg.is_foreground(0, 2.0, &params()));
        let _ = feed(&mut bg, t, 1.5, &[2.0], false);
        assert!(!bg.is_foreground(0, 2.0, &params()));
    }

    #[test]
    fn brief_far_glitches_do_not_replace_the_background() {
        let mut bg = Background::new(1);
        let mut t = feed(&mut bg, 0.0, 1.0, &[3.0], false);
        for k in 0..200 {
            let z = if k % 4 == 0 { 6.0 } else { 3.0 };
            bg.update(t, &[z], &params(), |_, _| false);
            t += 0.025;
        }
        assert!((bg.ranges()[0] - 3.0).abs() < 1e-3);
    }

    #[test]
    fn a_held_person_is_foreground_until_the_wall_behind_shows() {
        let mut bg = Background::new(2);
        // Both beams see a person at 2 m from the first scan; beam 0 is held.
        let t = feed(&mut bg, 0.0, 0.1, &[2.0, 2.0], false);
        bg.hold(0, 0, &[2.0, 2.0], t);
        assert_eq!(bg.held_count(), 1);
        assert!(bg.is_foreground(0, 2.0, &params()));
        assert!(!bg.is_foreground(1, 2.0, &params()));
        let t = feed(&mut bg, t, 5.0, &[2.004, 2.0], true);
        assert!(bg.is_foreground(0, 2.0, &params()));
        // The person leaves: the wall behind is never foreground and replaces them.
        assert!(!bg.is_foreground(0, 4.0, &params()));
        let _ = feed(&mut bg, t, 0.5, &[4.0, 4.0], false);
        assert_eq!(bg.held_count(), 0);
        assert!((bg.ranges()[0] - 4.0).abs() < 1e-3);
        assert!(bg.is_foreground(0, 2.0, &params()));
    }

    #[test]
    fn a_held_object_off_every_track_becomes_background_after_the_absorb_time() {
        let mut bg = Background::new(1);
        let t = feed(&mut bg, 0.0, 0.1, &[2.0], false);
        bg.hold(0, 0, &[2.0], t);
        let t = feed(&mut bg, t, 9.0, &[2.0], false);
        assert!(bg.is_foreground(0, 2.0, &params()));
        let _ = feed(&mut bg, t, 1.5, &[2.0], false);
        assert_eq!(bg.held_count(), 0);
        assert!(!bg.is_foreground(0, 2.0, &params()));
    }

    #[test]
    fn unknown_background_makes_any_return_foreground() {
        let mut bg = Background::new(1);
        bg.update(0.0, &[f32::NAN], &params(), |_, _| false);
        assert!(bg.is_foreground(0, 2.0, &params()));
        assert!(!bg.is_foreground(0, f32::NAN, &params()));
        assert!(!bg.is_foreground(5, 2.0, &params()));
    }
}
