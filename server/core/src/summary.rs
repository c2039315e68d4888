//! Session analytics over stored tracks: the number of people over time, and the
//! distance each track walked. Pure: the caller streams the points in (from the
//! store, a page at a time) and keeps nothing but what is here, so the memory is
//! per track, not per point.

use std::collections::HashMap;

use serde::{Deserialize, Serialize};

/// A change of the number of people in the room.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct CountChange {
    /// Scan time, seconds.
    pub t: f64,
    /// People in the room from `t` until the next change.
    pub count: u32,
}

/// The count at each instant it changes, from each track's (first, last) sighting in
/// scan time: a track counts from its first to its last sighting; one leaving and one
/// arriving at the same instant is no change.
pub fn count_over_time(spans: impl IntoIterator<Item = (f64, f64)>) -> Vec<CountChange> {
    let mut events: Vec<(f64, i32)> = spans
        .into_iter()
        .flat_map(|(first, last)| [(first, 1), (last, -1)])
        .collect();
    events.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut out: Vec<CountChange> = Vec::new();
    let mut count = 0i64;
    let mut i = 0;
    while i < events.len() {
        let t = events[i].0;
        while i < events.len() && events[i].0 == t {
            count += events[i].1 as i64;
            i += 1;
        }
        let count = count.max(0) as u32;
        if out.last().map_or(count > 0, |c| c.count != count) {
            out.push(CountChange { t, count });
        }
    }
    out
}

/// How far one track walked.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Walked {
    /// Sum of the lengths between consecutive points, metres.
    pub distance_m: f64,
    /// Points seen.
    pub points: u64,
    last: (f64, f64),
}

impl Walked {
    /// Position of the latest point fed, room frame metres.
    pub fn last(&self) -> (f64, f64) {
        self.last
    }
}

/// Distances walked per track, fed with the track points in time order.
#[derive(Debug, Default)]
pub struct PathLengths {
    tracks: HashMap<i64, Walked>,
    /// Scan times of the first and the last point fed.
    span: Option<(f64, f64)>,
}

impl PathLengths {
    /// One track point at scan time `t`, room frame metres.
    pub fn add(&mut self, track_id: i64, t: f64, x: f64, y: f64) {
        self.span = Some(self.span.map_or((t, t), |(a, b)| (a.min(t), b.max(t))));
        let w = self.tracks.entry(track_id).or_insert(Walked {
            distance_m: 0.0,
            points: 0,
            last: (x, y),
        });
        w.distance_m += (x - w.last.0).hypot(y - w.last.1);
        w.last = (x, y);
        w.points += 1;
    }

    /// Goes on from a track's walk so far (of points no longer fed: pruned ones),
    /// `last` the position of its latest point; call before feeding the track.
    pub fn resume(&mut self, track_id: i64, distance_m: f64, points: u64, last: (f64, f64)) {
        self.tracks.insert(
            track_id,
            Walked {
                distance_m,
                points,
                last,
            },
        );
    }

    /// The track's distance and point count, if it had points.
    pub fn track(&self, track_id: i64) -> Option<Walked> {
        self.tracks.get(&track_id).copied()
    }

    /// Scan times of the earliest and the latest point fed.
    pub fn span(&self) -> Option<(f64, f64)> {
        self.span
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn count_steps_at_arrivals_and_departures() {
        let series = count_over_time([(0.0, 10.0), (2.0, 5.0), (5.0, 8.0)]);
        let got: Vec<(f64, u32)> = series.iter().map(|c| (c.t, c.count)).collect();
        // At 5.0 one leaves and one arrives: no change.
        assert_eq!(got, vec![(0.0, 1), (2.0, 2), (8.0, 1), (10.0, 0)]);
        assert!(count_over_time([]).is_empty());
    }

    #[test]
    fn path_lengths_sum_steps_per_track() {
        let mut lengths = PathLengths::default();
        lengths.add(1, 0.0, 0.0, 0.0);
        lengths.add(2, 0.5, 5.0, 5.0);
        lengths.add(1, 1.0, 3.0, 4.0);
        lengths.add(1, 2.0, 3.0, 5.0);
        let one = lengths.track(1).expect("track 1");
        assert!((one.distance_m - 6.0).abs() < 1e-12);
        assert_eq!(one.points, 3);
        assert_eq!(lengths.track(2).map(|w| w.distance_m), Some(0.0));
        assert_eq!(lengths.track(3), None);
        assert_eq!(lengths.span(), Some((0.0, 2.0)));
    }

    #[test]
    fn a_resumed_walk_equals_the_whole_walk() {
        let points = [
            (0.0, 0.0, 0.0),
            (1.0, 3.0, 4.0),
            (2.0, 3.0, 5.0),
            (3.0, 0.0, 1.0),
        ];
        let mut whole = PathLengths::default();
        for (t, x, y) in points {
            whole.add(7, t, x, y);
        }
        let mut prefix = PathLengths::default();
        for (t, x, y) in &points[..2] {
            prefix.add(7, *t, *x, *y);
        }
        let p = prefix.track(7).expect("prefix");
        let mut rest = PathLengths::default();
        rest.resume(7, p.distance_m, p.points, p.last());
        for (t, x, y) in &points[2..] {
            rest.add(7, *t, *x, *y);
        }
        assert_eq!(rest.track(7), whole.track(7));
    }
}
