//! Scoring tracked people against ground truth: mean error, CLEAR-MOT MOTA, IDF1, identity switches,
//! and zone counts of tracks against those of the truth ([`zone_agreement`]).
//!
//! Pure functions over the pipeline's frames and the truth at each frame's
//! stamp. Per frame, tracks are matched to true people CLEAR-MOT style: a
//! match of the previous frame is kept while it stays within the gate, the rest
//! are assigned globally (Hungarian) within the gate; a true person matched to
//! a different track than last time is an identity switch. IDF1 matches whole
//! trajectories: one global assignment of track ids to people that maximises
//! the frames where they are within the gate of each other.

use std::collections::BTreeMap;

use nalgebra::Point2;

use crate::pipeline::Frame;
use crate::pipeline::assignment::Assigner;

/// The scores of one run.
#[derive(Clone, Debug, PartialEq)]
pub struct Evaluation {
    /// Mean distance of each true person to their matched track, centimetres
    /// (None if never matched); index = person.
    pub mean_error_cm: Vec<Option<f64>>,
    /// Frames in which each true person was present; index = person.
    pub present_frames: Vec<usize>,
    /// Frames in which each true person was matched; index = person.
    pub matched_frames: Vec<usize>,
    /// Multiple object tracking accuracy: 1 − (misses + false positives + switches) / truths.
    pub mota: f64,
    /// Mean distance of all matches, centimetres.
    pub motp_cm: f64,
    /// Identity F1 score (0–1).
    pub idf1: f64,
    /// Identity switches.
    pub id_switches: usize,
    /// True people not matched, summed over frames.
    pub misses: usize,
    /// Reported people not matched, summed over frames.
    pub false_positives: usize,
    /// True people, summed over frames.
    pub truths: usize,
    /// Frames scored.
    pub frames: usize,
}

/// The true people at one instant: (person id, torso centre); ids are small
/// integers that identify a person for the whole run (people may come and go).
pub type Truth = Vec<(usize, Point2<f64>)>;

/// Scores `frames` against `truth`, where `truth[k]` holds the people present
/// at `frames[k].stamp`. Frames without truth (beyond `truth.len()`) are not
/// scored. `gate_m` is the match distance (0.3 m for the usual CLEAR-MOT setting).
pub fn evaluate(frames: &[Frame], truth: &[Truth], gate_m: f64) -> Evaluation {
    let people = truth
        .iter()
        .flat_map(|t| t.iter().map(|(id, _)| id + 1))
        .max()
        .unwrap_or(0)
        .min(1 << 20);
    let mut sum_error = vec![0.0; people];
    let mut matched_frames = vec![0usize; people];
    let mut present_frames = vec![0usize; people];
    // Last track id matched to each person (for switches), and the current match.
    let mut last_id: Vec<Option<u64>> = vec![None; people];
    let mut current: Vec<Option<u64>> = vec![None; people];
    let (mut misses, mut false_positives, mut switches, mut truths) = (0, 0, 0, 0);
    let (mut total_error, mut matches) = (0.0, 0usize);
    let mut predictions = 0usize;
    // Frames where person p and track id are within the gate, for IDF1.
    let mut together: BTreeMap<(usize, u64), usize> = BTreeMap::new();
    let mut assigner = Assigner::default();
    let mut assigned = Vec::new();
    let mut scored = 0;
    for (frame, true_centres) in frames.iter().zip(truth) {
        scored += 1;
        truths += true_centres.len();
        predictions += frame.people.len();
        // Index p runs over the people present; pid[p] is their id.
        let pid = |p: usize| true_centres[p].0.min(people.saturating_sub(1));
        let distance = |p: usize, k: usize| {
            let (t, r) = (&true_centres[p].1, &frame.people[k]);
            ((t.x - r.x).powi(2) + (t.y - r.y).powi(2)).sqrt()
        };
        for p in 0..true_centres.len() {
            present_frames[pid(p)] += 1;
            for (k, reported) in frame.people.iter().enumerate() {
                let d = distance(p, k);
                if d.is_finite() && d < gate_m {
                    *together.entry((pid(p), reported.track_id)).or_insert(0) += 1;
                }
            }
        }
        let mut track_used = vec![false; frame.people.len()];
        let mut person_match: Vec<Option<usize>> = vec![None; true_centres.len()];
        // Keep last frame's matches that are still within the gate.
        for (p, matched) in person_match.iter_mut().enumerate() {
            let Some(id) = current.get(pid(p)).copied().flatten() else {
                continue;
            };
            if let Some(k) = frame.people.iter().position(|r| r.track_id == id)
                && !track_used[k]
                && distance(p, k) < gate_m
            {
                track_used[k] = true;
                *matched = Some(k);
            }
        }
        let free_people: Vec<usize> = (0..true_centres.len())
            .filter(|&p| person_match[p].is_none())
            .collect();
        let free_tracks: Vec<usize> = (0..frame.people.len())
            .filter(|&k| !track_used[k])
            .collect();
        assigner.assign(
            free_people.len(),
            free_tracks.len(),
            gate_m,
            |r, c| distance(free_people[r], free_tracks[c]),
            &mut assigned,
        );
        for (r, c) in assigned.iter().enumerate() {
            if let Some(c) = c {
                person_match[free_people[r]] = Some(free_tracks[*c]);
                track_used[free_tracks[*c]] = true;
            }
        }
        current.iter_mut().for_each(|c| *c = None);
        for (p, m) in person_match.iter().enumerate() {
            match m {
                Some(k) => {
                    let id = frame.people[*k].track_id;
                    let q = pid(p);
                    if last_id[q].is_some_and(|l| l != id) {
                        switches += 1;
                    }
                    last_id[q] = Some(id);
                    current[q] = Some(id);
                    let d = distance(p, *k);
                    sum_error[q] += d;
                    matched_frames[q] += 1;
                    total_error += d;
                    matches += 1;
                }
                None => misses += 1,
            }
        }
        false_positives += track_used.iter().filter(|u| !**u).count();
    }
    // IDF1: best one-to-one assignment of track ids to people.
    let ids: Vec<u64> = {
        let mut ids: Vec<u64> = together.keys().map(|(_, id)| *id).collect();
        ids.sort_unstable();
        ids.dedup();
        ids
    };
    let most = together.values().copied().max().unwrap_or(0) as f64 + 1.0;
    assigner.assign(
        people,
        ids.len(),
        most,
        |p, c| {
            let n = together.get(&(p, ids[c])).copied().unwrap_or(0);
            if n > 0 {
                most - n as f64
            } else {
                f64::INFINITY
            }
        },
        &mut assigned,
    );
    let idtp: usize = assigned
        .iter()
        .enumerate()
        .filter_map(|(p, c)| c.and_then(|c| together.get(&(p, ids[c])).copied()))
        .sum();
    let denominator = (truths + predictions) as f64;
    Evaluation {
        mean_error_cm: sum_error
            .iter()
            .zip(&matched_frames)
            .map(|(s, n)| (*n > 0).then(|| 100.0 * s / *n as f64))
            .collect(),
        present_frames,
        matched_frames,
        mota: if truths > 0 {
            1.0 - (misses + false_positives + switches) as f64 / truths as f64
        } else if false_positives == 0 {
            1.0
        } else {
            f64::NEG_INFINITY
        },
        motp_cm: if matches > 0 {
            100.0 * total_error / matches as f64
        } else {
            0.0
        },
        idf1: if denominator > 0.0 {
            2.0 * idtp as f64 / denominator
        } else {
            1.0
        },
        id_switches: switches,
        misses,
        false_positives,
        truths,
        frames: scored,
    }
}

/// Runs a simulated scenario through a room pipeline: the frames, and the
/// truth at each frame's stamp (person id = walker index; for [`evaluate`]).
/// Deterministic in `seed`.
pub fn run_scenario(
    scenario: &crate::sim::Scenario,
    seed: u64,
    settings: &crate::pipeline::Settings,
) -> (Vec<Frame>, Vec<Truth>) {
    let mut pipeline =
        crate::pipeline::RoomPipeline::new(scenario.sensors.clone(), settings.clone());
    let mut frames = Vec::new();
    for sim_scan in crate::sim::Simulator::new(scenario.clone(), seed) {
        frames.extend(pipeline.process(&sim_scan.scan).frames);
    }
    frames.extend(pipeline.finish());
    let truth = frames
        .iter()
        .map(|f| scenario.present_at(f.stamp))
        .collect();
    (frames, truth)
}

/// The truth at each frame's stamp as frames of its own (track id = person id + 1,
/// no velocity), so anything evaluated on tracks can be evaluated on the truth.
pub fn truth_frames(frames: &[Frame], truth: &[Truth]) -> Vec<Frame> {
    frames
        .iter()
        .zip(truth)
        .map(|(frame, people)| Frame {
            stamp: frame.stamp,
            people: people
                .iter()
                .map(|(id, centre)| crate::pipeline::Person {
                    track_id: *id as u64 + 1,
                    x: centre.x,
                    y: centre.y,
                    vx: 0.0,
                    vy: 0.0,
                })
                .collect(),
        })
        .collect()
}

/// How the zone counts of tracked people agree with those of the truth.
#[derive(Clone, Debug, PartialEq)]
pub struct ZoneAgreement {
    /// Frames compared.
    pub frames: usize,
    /// Per zone, ascending id: (zone id, frames whose occupancy equals the truth's);
    /// polygons only.
    pub occupancy_exact_frames: Vec<(u64, usize)>,
    /// (Frame, polygon) pairs whose occupancy equals the truth's at that frame or
    /// at one next to it: what is left of the errors when one frame of timing at
    /// a border (2.5 cm at 1 m/s and 40 frames/s) is forgiven.
    pub occupancy_within_a_frame: usize,
    /// Per line, ascending id: its counts at the end, with every track ended
    /// after the last frame on both sides, so that a crossing still waiting for
    /// its confirmation when the recording stops counts for whichever side made it.
    pub crossings: Vec<LineAgreement>,
}

/// One counting line's totals from the tracks and from the truth.
#[derive(Clone, Debug, PartialEq)]
pub struct LineAgreement {
    /// The line.
    pub line_id: u64,
    /// Crossings in and out counted from the tracks.
    pub tracked: (u64, u64),
    /// Crossings in and out counted from the truth.
    pub truth: (u64, u64),
}

impl ZoneAgreement {
    /// The fraction of (frame, polygon) pairs whose occupancy is exact (1 without polygons).
    pub fn occupancy_exact_fraction(&self) -> f64 {
        let exact: usize = self.occupancy_exact_frames.iter().map(|(_, n)| n).sum();
        let pairs = self.frames * self.occupancy_exact_frames.len();
        if pairs == 0 {
            1.0
        } else {
            exact as f64 / pairs as f64
        }
    }

    /// [`Self::occupancy_within_a_frame`] as a fraction of the (frame, polygon) pairs.
    pub fn occupancy_within_a_frame_fraction(&self) -> f64 {
        let pairs = self.frames * self.occupancy_exact_frames.len();
        if pairs == 0 {
            1.0
        } else {
            self.occupancy_within_a_frame as f64 / pairs as f64
        }
    }

    /// The largest relative error of a line count, in or out (a count of 0
    /// against a true 0 is exact; anything against a true 0 is an error of 1).
    pub fn worst_crossing_error(&self) -> f64 {
        self.crossings
            .iter()
            .flat_map(|l| [(l.tracked.0, l.truth.0), (l.tracked.1, l.truth.1)])
            .map(|(tracked, real)| match (tracked, real) {
                (t, r) if t == r => 0.0,
                (_, 0) => 1.0,
                (t, r) => (t as f64 - r as f64).abs() / r as f64,
            })
            .fold(0.0, f64::max)
    }
}

/// Evaluates `zones` on the tracked `frames` and on the `truth` at their
/// stamps with the same evaluator, and compares occupancy frame by frame and
/// the line counts at the end.
pub fn zone_agreement(
    zones: &[crate::zones::ZoneDefinition],
    settings: &crate::zones::ZoneSettings,
    frames: &[Frame],
    truth: &[Truth],
) -> ZoneAgreement {
    use crate::zones::{ZoneEvaluator, ZoneKind};
    let truth_frames = truth_frames(frames, truth);
    let mut tracked = ZoneEvaluator::new(settings.clone(), zones.to_vec());
    let mut real = ZoneEvaluator::new(settings.clone(), zones.to_vec());
    let polygons: Vec<bool> = tracked
        .definitions()
        .map(|d| d.kind == ZoneKind::Polygon)
        .collect();
    let mut exact = vec![0usize; polygons.len()];
    let (mut last_tracked, mut last_real) = (Vec::new(), Vec::new());
    // Occupancy per frame and zone, from the tracks and from the truth.
    let (mut tracked_occupancy, mut real_occupancy) = (Vec::new(), Vec::new());
    for (frame, true_frame) in frames.iter().zip(&truth_frames) {
        last_tracked = tracked.evaluate(frame).counts;
        last_real = real.evaluate(true_frame).counts;
        for (i, (t, r)) in last_tracked.iter().zip(&last_real).enumerate() {
            if t.occupancy == r.occupancy {
                exact[i] += 1;
            }
        }
        tracked_occupancy.push(last_tracked.iter().map(|c| c.occupancy).collect::<Vec<_>>());
        real_occupancy.push(last_real.iter().map(|c| c.occupancy).collect::<Vec<_>>());
    }
    let mut occupancy_within_a_frame = 0;
    for (k, tracked_k) in tracked_occupancy.iter().enumerate() {
        let near = &real_occupancy[k.saturating_sub(1)..(k + 2).min(real_occupancy.len())];
        occupancy_within_a_frame += tracked_k
            .iter()
            .enumerate()
            .filter(|(i, occupancy)| polygons[*i] && near.iter().any(|r| r[*i] == **occupancy))
            .count();
    }
    // The room empties one frame after the last: pending crossings of tracks
    // ending beyond the band count (the evaluator's loss rule).
    if let Some(last) = frames.last() {
        let empty = Frame {
            stamp: last.stamp + 0.025,
            people: Vec::new(),
        };
        last_tracked = tracked.evaluate(&empty).counts;
        last_real = real.evaluate(&empty).counts;
    }
    let ids: Vec<u64> = tracked.definitions().map(|d| d.id).collect();
    ZoneAgreement {
        frames: truth_frames.len(),
        occupancy_exact_frames: ids
            .iter()
            .zip(&exact)
            .zip(&polygons)
            .filter(|(_, is_polygon)| **is_polygon)
            .map(|((id, n), _)| (*id, *n))
            .collect(),
        occupancy_within_a_frame,
        crossings: last_tracked
            .iter()
            .zip(&last_real)
            .zip(&polygons)
            .filter(|(_, is_polygon)| !**is_polygon)
            .map(|((t, r), _)| LineAgreement {
                line_id: t.zone_id,
                tracked: (t.crossings_in, t.crossings_out),
                truth: (r.crossings_in, r.crossings_out),
            })
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::Person;

    fn person(id: u64, x: f64, y: f64) -> Person {
        Person {
            track_id: id,
            x,
            y,
            vx: 0.0,
            vy: 0.0,
        }
    }

    #[test]
    fn perfect_tracks_score_perfectly_with_their_error() {
        let frames: Vec<Frame> = (1..11)
            .map(|k| Frame {
                stamp: k as f64,
                people: vec![person(1, k as f64 + 0.01, 0.0), person(2, 0.0, k as f64)],
            })
            .collect();
        let truth: Vec<_> = (1..11)
            .map(|k| {
                vec![
                    (0, Point2::new(k as f64, 0.0)),
                    (1, Point2::new(0.0, k as f64 + 0.02)),
                ]
            })
            .collect();
        let e = evaluate(&frames, &truth, 0.3);
        assert_eq!(e.mota, 1.0);
        assert_eq!(e.idf1, 1.0);
        assert_eq!(e.id_switches, 0);
        assert!((e.mean_error_cm[0].unwrap() - 1.0).abs() < 1e-9);
        assert!((e.mean_error_cm[1].unwrap() - 2.0).abs() < 1e-9);
    }

    #[test]
    fn a_swap_counts_a_switch_for_each_person_and_lowers_idf1() {
        let truth: Vec<_> = (0..10)
            .map(|_| vec![(0, Point2::new(0.0, 0.0)), (1, Point2::new(1.0, 0.0))])
            .collect();
        let frames: Vec<Frame> = (0..10)
            .map(|k| {
                let (a, b) = if k < 5 { (1, 2) } else { (2, 1) };
                Frame {
                    stamp: k as f64,
                    people: vec![person(a, 0.0, 0.0), person(b, 1.0, 0.0)],
                }
            })
            .collect();
        let e = evaluate(&frames, &truth, 0.3);
        assert_eq!(e.id_switches, 2);
        assert!((e.mota - (1.0 - 2.0 / 20.0)).abs() < 1e-12);
        assert!((e.idf1 - 0.5).abs() < 1e-12);
    }

    #[test]
    fn misses_and_false_positives() {
        let truth = vec![
            vec![(0, Point2::new(0.0, 0.0))],
            vec![(0, Point2::new(0.0, 0.0))],
        ];
        let frames = vec![
            Frame {
                stamp: 0.0,
                people: vec![],
            },
            Frame {
                stamp: 1.0,
                people: vec![person(1, 2.0, 0.0)],
            },
        ];
        let e = evaluate(&frames, &truth, 0.3);
        assert_eq!((e.misses, e.false_positives), (2, 1));
        assert!((e.mota - (1.0 - 3.0 / 2.0)).abs() < 1e-12);
        assert_eq!(e.mean_error_cm, vec![None]);
        assert_eq!(e.idf1, 0.0);
    }

    #[test]
    fn people_who_come_and_go_keep_their_ids() {
        // Person 1 is present only in the second half; person 0 throughout.
        let truth: Vec<Truth> = (0..10)
            .map(|k| {
                let mut t = vec![(0, Point2::new(0.0, 0.0))];
                if k >= 5 {
                    t.push((1, Point2::new(2.0, 0.0)));
                }
                t
            })
            .collect();
        let frames: Vec<Frame> = (0..10)
            .map(|k| Frame {
                stamp: k as f64,
                people: if k >= 5 {
                    vec![person(1, 0.0, 0.0), person(2, 2.0, 0.0)]
                } else {
                    vec![person(1, 0.0, 0.0)]
                },
            })
            .collect();
        let e = evaluate(&frames, &truth, 0.3);
        assert_eq!(e.present_frames, vec![10, 5]);
        assert_eq!((e.mota, e.idf1, e.id_switches), (1.0, 1.0, 0));
    }
}
