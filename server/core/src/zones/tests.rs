use super::*;
use crate::pipeline::{Frame, Person};

fn polygon(id: u64, points: &[[f64; 2]]) -> ZoneDefinition {
    ZoneDefinition {
        id,
        name: format!("zone {id}"),
        kind: ZoneKind::Polygon,
        points: points.to_vec(),
        capacity: None,
        loitering_s: None,
    }
}

fn line(id: u64, from: [f64; 2], to: [f64; 2]) -> ZoneDefinition {
    ZoneDefinition {
        kind: ZoneKind::Line,
        points: vec![from, to],
        ..polygon(id, &[])
    }
}

/// The 2 m square with corners (0, 0) and (2, 2).
fn square(id: u64) -> ZoneDefinition {
    polygon(id, &[[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
}

fn frame(k: usize, people: &[(u64, f64, f64)]) -> Frame {
    Frame {
        stamp: 1_700_000_000.0 + k as f64 * 0.025,
        people: people
            .iter()
            .map(|&(track_id, x, y)| Person {
                track_id,
                x,
                y,
                vx: 0.0,
                vy: 0.0,
            })
            .collect(),
    }
}

/// Runs frames of one person (track 1) at the given positions; all events.
fn walk(evaluator: &mut ZoneEvaluator, positions: &[(f64, f64)]) -> Vec<ZoneEvent> {
    positions
        .iter()
        .enumerate()
        .flat_map(|(k, &(x, y))| evaluator.evaluate(&frame(k, &[(1, x, y)])).events)
        .collect()
}

/// Frames enough to stay beyond a line's band for the default confirmation time.
const CONFIRM_FRAMES: usize = (evaluator::CROSSING_CONFIRM_S / 0.025).round() as usize + 1;

/// `position` held for [`CONFIRM_FRAMES`] frames.
fn hold(position: (f64, f64)) -> impl Iterator<Item = (f64, f64)> {
    std::iter::repeat_n(position, CONFIRM_FRAMES)
}

fn types(events: &[ZoneEvent]) -> Vec<&'static str> {
    events.iter().map(|e| e.kind.type_name()).collect()
}

fn pointers(result: Result<(), Vec<DefinitionError>>) -> Vec<String> {
    result
        .err()
        .unwrap_or_default()
        .into_iter()
        .map(|e| e.pointer)
        .collect()
}

#[test]
fn valid_definitions_pass() {
    assert_eq!(square(1).validate(), Ok(()));
    let mut concave = polygon(
        2,
        &[[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [2.0, 1.0], [0.0, 3.0]],
    );
    concave.capacity = Some(5);
    concave.loitering_s = Some(300.0);
    assert_eq!(concave.validate(), Ok(()));
    assert_eq!(line(3, [0.0, 0.0], [0.0, 1.0]).validate(), Ok(()));
}

#[test]
fn invalid_definitions_name_the_field() {
    let bowtie = polygon(1, &[[0.0, 0.0], [2.0, 2.0], [2.0, 0.0], [0.0, 2.0]]);
    let errors = bowtie.validate().unwrap_err();
    assert_eq!(errors[0].pointer, "/points");
    assert!(
        errors[0].detail.contains("intersects itself"),
        "{}",
        errors[0].detail
    );

    assert_eq!(
        pointers(line(1, [1.0, 1.0], [1.0, 1.0]).validate()),
        ["/points/1"]
    );
    assert_eq!(
        pointers(polygon(1, &[[0.0, 0.0], [1.0, 0.0]]).validate()),
        ["/points"]
    );
    let mut three_point_line = line(1, [0.0, 0.0], [1.0, 0.0]);
    three_point_line.points.push([2.0, 0.0]);
    assert_eq!(pointers(three_point_line.validate()), ["/points"]);

    let mut not_finite = square(1);
    not_finite.points[2][1] = f64::NAN;
    not_finite.points[3][0] = f64::INFINITY;
    assert_eq!(
        pointers(not_finite.validate()),
        ["/points/2/1", "/points/3/0"]
    );

    let repeated = polygon(1, &[[0.0, 0.0], [2.0, 0.0], [2.0, 0.0], [0.0, 2.0]]);
    assert_eq!(pointers(repeated.validate()), ["/points/2"]);
    let flat = polygon(1, &[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]);
    assert_eq!(pointers(flat.validate()), ["/points/0"]);
    let thin = polygon(1, &[[0.0, 0.0], [1.0, 0.0], [2.0, 0.000001]]);
    assert_eq!(pointers(thin.validate()), ["/points"]);
    // A spike: the third edge runs back along the second.
    let spike = polygon(
        1,
        &[[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [2.0, 1.0], [0.0, 2.0]],
    );
    assert_eq!(pointers(spike.validate()), ["/points/3"]);
    // A vertex touching a non-adjacent edge.
    let touching = polygon(
        1,
        &[[0.0, 0.0], [4.0, 0.0], [4.0, 2.0], [2.0, 0.0], [0.0, 2.0]],
    );
    assert_eq!(pointers(touching.validate()), ["/points"]);

    let mut blank = square(1);
    blank.name = "  ".into();
    blank.capacity = Some(0);
    blank.loitering_s = Some(-1.0);
    assert_eq!(
        pointers(blank.validate()),
        ["/name", "/capacity", "/loitering_s"]
    );
    let mut line_with_capacity = line(1, [0.0, 0.0], [1.0, 0.0]);
    line_with_capacity.capacity = Some(3);
    line_with_capacity.loitering_s = Some(10.0);
    assert_eq!(
        pointers(line_with_capacity.validate()),
        ["/capacity", "/loitering_s"]
    );
    let pointer = |settings: ZoneSettings| settings.validate().err().map(|e| e.pointer);
    assert_eq!(
        pointer(ZoneSettings {
            hysteresis_m: f64::NAN,
            ..ZoneSettings::default()
        }),
        Some("/hysteresis_m".to_string())
    );
    assert_eq!(
        pointer(ZoneSettings {
            crossing_confirm_s: -0.1,
            ..ZoneSettings::default()
        }),
        Some("/crossing_confirm_s".to_string())
    );
    assert_eq!(pointer(ZoneSettings::default()), None);
}

#[test]
fn signed_distance_is_positive_inside() {
    let points = square(1).points;
    assert!((polygon_signed_distance(&points, [1.0, 0.5]) - 0.5).abs() < 1e-12);
    assert!((polygon_signed_distance(&points, [3.0, 1.0]) + 1.0).abs() < 1e-12);
    assert!((polygon_signed_distance(&points, [-0.3, -0.4]) + 0.5).abs() < 1e-12);
}

#[test]
fn a_person_on_the_border_enters_once_and_dwell_is_the_visit() {
    let mut evaluator = ZoneEvaluator::new(ZoneSettings::default(), vec![square(7)]);
    // From outside, onto the border at x = 0 swaying ±4 cm for 40 frames, then in, then out.
    let mut path: Vec<(f64, f64)> = vec![(-1.0, 1.0), (-0.5, 1.0)];
    path.extend((0..40).map(|k| (if k % 2 == 0 { 0.04 } else { -0.04 }, 1.0)));
    path.extend([
        (0.5, 1.0),
        (1.0, 1.0),
        (-0.04, 1.0),
        (-0.06, 1.0),
        (-1.0, 1.0),
    ]);
    let events = walk(&mut evaluator, &path);
    assert_eq!(types(&events), ["enter", "exit"]);
    assert_eq!(
        events[0].kind,
        EventKind::Enter {
            cause: EnterCause::Crossed
        }
    );
    // Entered at frame 42 (x = 0.5), left at frame 45 (x = −0.06).
    match events[1].kind {
        EventKind::Exit { cause, dwell_s } => {
            assert_eq!(cause, ExitCause::Crossed);
            assert!((dwell_s - 3.0 * 0.025).abs() < 1e-6, "{dwell_s}");
        }
        ref other => panic!("{other:?}"),
    }
    assert_eq!(
        events[0].id,
        format!("{}-7-1-enter", 1_700_000_000_000i64 + 42 * 25)
    );
}

#[test]
fn occupancy_and_ids_inside_per_frame() {
    let mut evaluator = ZoneEvaluator::new(ZoneSettings::default(), vec![square(1)]);
    let out = evaluator.evaluate(&frame(0, &[(3, 1.0, 1.0), (4, 5.0, 5.0), (9, 0.5, 1.5)]));
    assert_eq!(out.counts[0].occupancy, 2);
    assert_eq!(out.counts[0].track_ids, [3, 9]);
    assert_eq!(out.counts[0].entries, 2);
    let out = evaluator.evaluate(&frame(1, &[(3, 1.0, 1.0), (4, 1.0, 1.2)]));
    // 4 walked in, 9 ended inside.
    assert_eq!(out.counts[0].track_ids, [3, 4]);
    assert_eq!((out.counts[0].entries, out.counts[0].exits), (3, 1));
}

#[test]
fn tracks_born_or_lost_inside_say_so() {
    let mut evaluator = ZoneEvaluator::new(ZoneSettings::default(), vec![square(1)]);
    let mut events = Vec::new();
    for k in 0..10 {
        events.extend(evaluator.evaluate(&frame(k, &[(5, 1.0, 1.0)])).events);
    }
    events.extend(evaluator.evaluate(&frame(10, &[])).events);
    assert_eq!(
        events[0].kind,
        EventKind::Enter {
            cause: EnterCause::Born
        }
    );
    assert_eq!(
        events[1].kind,
        EventKind::Exit {
            cause: ExitCause::Lost,
            dwell_s: events[1].stamp - events[0].stamp
        }
    );
    assert!((events[1].stamp - events[0].stamp - 0.25).abs() < 1e-6);
    // Born in the band: no visit until clearly inside, and then it walked in.
    let mut evaluator = ZoneEvaluator::new(ZoneSettings::default(), vec![square(1)]);
    let events = walk(&mut evaluator, &[(0.02, 1.0), (0.03, 1.0), (0.2, 1.0)]);
    assert_eq!(
        events.iter().map(|e| e.kind.clone()).collect::<Vec<_>>(),
        [EventKind::Enter {
            cause: EnterCause::Crossed
        }]
    );
}

#[test]
fn line_crossings_have_a_direction_and_are_counted_once() {
    // From (0, 0) to (0, 2): its left ("in") is −x.
    let mut evaluator = ZoneEvaluator::new(
        ZoneSettings::default(),
        vec![line(2, [0.0, 0.0], [0.0, 2.0])],
    );
    let mut path = vec![(1.0, 1.0), (0.3, 1.0), (0.01, 1.0)];
    // Dithering over the line inside the band is not a crossing.
    path.extend((0..30).map(|k| (if k % 2 == 0 { 0.03 } else { -0.03 }, 1.0)));
    path.push((-0.3, 1.0)); // crossed in
    path.extend(hold((-1.0, 1.0)));
    path.extend(hold((1.0, 0.5))); // in one long step straight back out
    let events = walk(&mut evaluator, &path);
    let directions: Vec<_> = events
        .iter()
        .map(|e| match e.kind {
            EventKind::Crossing { direction } => direction,
            ref other => panic!("{other:?}"),
        })
        .collect();
    assert_eq!(directions, [Direction::In, Direction::Out]);
    let count = &evaluator.evaluate(&frame(100, &[(1, 1.0, 0.5)])).counts[0];
    assert_eq!((count.crossings_in, count.crossings_out), (1, 1));
}

/// A track confirmed on a line's band takes the side its velocity says it came
/// from, so the crossing it then completes counts; a still one has no side.
#[test]
fn a_track_born_on_a_line_band_takes_the_side_it_came_from() {
    // From (0, 0) to (0, 2): its left ("in") is −x; the band is ±0.05 m.
    let lines = vec![line(2, [0.0, 0.0], [0.0, 2.0])];
    // vx at birth, then vx_after on the frames after it.
    let run_with = |vx: f64, vx_after: f64, xs: &[f64]| {
        let mut evaluator = ZoneEvaluator::new(ZoneSettings::default(), lines.clone());
        let mut directions = Vec::new();
        for (k, &x) in xs.iter().enumerate() {
            let mut f = frame(k, &[(1, x, 1.0)]);
            f.people[0].vx = if k == 0 { vx } else { vx_after };
            for e in evaluator.evaluate(&f).events {
                if let EventKind::Crossing { direction } = e.kind {
                    directions.push(direction);
                }
            }
        }
        directions
    };
    let run = |vx: f64, xs: &[f64]| run_with(vx, vx, xs);
    // Walking in (−x) at 1 m/s, first seen 3 cm right of the line: it came from "out".
    let beyond = [-0.2; CONFIRM_FRAMES];
    let path = |start: &[f64]| [start, &beyond].concat();
    assert_eq!(
        run(-1.0, &path(&[0.03, 0.0, -0.03, -0.06])),
        [Direction::In]
    );
    // Standing on the band and then stepping out is not a crossing.
    assert!(run(0.0, &path(&[0.03, 0.03, -0.06])).is_empty());
    // Born beyond the band, the rule does not apply: an ordinary crossing.
    assert_eq!(run(-1.0, &path(&[0.2, 0.1])), [Direction::In]);
    // A wild birth velocity (−2.8 m/s from three detections) of a person who then
    // walks along the line, not away from it: the side it gave is not trusted.
    assert!(run_with(-2.8, 0.0, &path(&[0.045, -0.06])).is_empty());
    assert_eq!(
        run_with(-2.8, -0.5, &path(&[0.045, -0.06])),
        [Direction::In]
    );
}

/// A person hidden behind another while crossing keeps their id (the tracker
/// coasts it); the line remembers their side, so the crossing counts when they
/// are seen again, unless they stayed unseen longer than the tracker keeps ids.
#[test]
fn a_crossing_made_while_unseen_counts_when_the_track_is_seen_again() {
    // From (0, 0) to (0, 2): its left ("in") is −x; the band is ±0.05 m.
    let lines = vec![line(2, [0.0, 0.0], [0.0, 2.0])];
    let run = |unseen_frames: usize| {
        let mut evaluator = ZoneEvaluator::new(ZoneSettings::default(), lines.clone());
        let mut frames: Vec<Vec<(u64, f64, f64)>> = [0.3, 0.15, 0.02]
            .iter()
            .map(|&x| vec![(1, x, 1.0), (2, 1.0, 1.5)])
            .collect();
        frames.extend((0..unseen_frames).map(|_| vec![(2, 1.0, 1.5)]));
        frames.extend(hold((-0.2, 1.0)).map(|(x, y)| vec![(1, x, y), (2, 1.0, 1.5)]));
        let mut crossings = Vec::new();
        for (k, people) in frames.iter().enumerate() {
            for e in evaluator.evaluate(&frame(k, people)).events {
                if let EventKind::Crossing { direction } = e.kind {
                    crossings.push((e.track_id, direction));
                }
            }
        }
        crossings
    };
    // 8 frames (0.2 s) unseen, then beyond the band on the other side: one crossing in.
    assert_eq!(run(8), [(Some(1), Direction::In)]);
    // Unseen for longer than the memory: forgotten, so seen again it is a
    // new track with no crossing.
    let frames_forgotten = (evaluator::UNSEEN_LINE_MEMORY_S / 0.025) as usize + 2;
    assert!(run(frames_forgotten).is_empty());
}

/// A track that swings over a line and back within the confirmation time (an
/// arm fitted for the torso for a few frames) is not counted; one that stays
/// beyond is, at the frame its stay reaches the confirmation time, and one whose
/// track ends beyond the band is counted at its end.
#[test]
fn a_crossing_counts_once_the_track_has_stayed_beyond_the_band() {
    // From (0, 0) to (0, 2): its left ("in") is −x; the band is ±0.05 m.
    let lines = vec![line(2, [0.0, 0.0], [0.0, 2.0])];
    let crossings = |xs: &[f64]| {
        let mut evaluator = ZoneEvaluator::new(ZoneSettings::default(), lines.clone());
        let mut out = Vec::new();
        for (k, &x) in xs.iter().enumerate() {
            let people: &[(u64, f64, f64)] = if x.is_nan() { &[] } else { &[(1, x, 1.0)] };
            for e in evaluator.evaluate(&frame(k, people)).events {
                if let EventKind::Crossing { direction } = e.kind {
                    out.push((k, direction));
                }
            }
        }
        out
    };
    let frames_short = CONFIRM_FRAMES - 2;
    let swing: Vec<f64> = [0.3, 0.1]
        .into_iter()
        .chain(std::iter::repeat_n(-0.08, frames_short))
        .chain([0.1, 0.3, 0.3])
        .collect();
    assert!(crossings(&swing).is_empty());
    // A stay broken by the band starts afresh: two short stays are no crossing.
    let broken: Vec<f64> = [0.3, 0.1]
        .into_iter()
        .chain(std::iter::repeat_n(-0.08, frames_short))
        .chain([-0.02])
        .chain(std::iter::repeat_n(-0.08, frames_short))
        .chain([0.3])
        .collect();
    assert!(crossings(&broken).is_empty());
    // Stays: counted at the frame its stay (from frame 2) lasts the confirmation time.
    let stay: Vec<f64> = [0.3, 0.1]
        .into_iter()
        .chain(std::iter::repeat_n(-0.08, CONFIRM_FRAMES + 5))
        .collect();
    let confirmed_at = 2 + (evaluator::CROSSING_CONFIRM_S / 0.025).round() as usize;
    assert_eq!(crossings(&stay), [(confirmed_at, Direction::In)]);
    // Its track ends beyond the band: counted at the first frame without it.
    let ended: Vec<f64> = [0.3, 0.1, -0.08, -0.1, f64::NAN, f64::NAN].into();
    assert_eq!(crossings(&ended), [(4, Direction::In)]);
    // Confirmation 0 counts at the first frame beyond the band.
    let mut at_once = ZoneEvaluator::new(
        ZoneSettings {
            crossing_confirm_s: 0.0,
            ..ZoneSettings::default()
        },
        lines.clone(),
    );
    let events = walk(&mut at_once, &[(0.3, 1.0), (0.1, 1.0), (-0.08, 1.0)]);
    assert_eq!(types(&events), ["crossing"]);
    assert_eq!(events[0].stamp, frame(2, &[]).stamp);
}

#[test]
fn walking_round_the_end_of_a_line_is_not_a_crossing() {
    let mut evaluator = ZoneEvaluator::new(
        ZoneSettings::default(),
        vec![line(2, [0.0, 0.0], [0.0, 2.0])],
    );
    // Round the far end (y > 2) from +x to −x, then back through the segment.
    let events = walk(
        &mut evaluator,
        &[(1.0, 1.0), (1.0, 2.5), (0.0, 2.6), (-1.0, 2.5), (-1.0, 1.0)]
            .into_iter()
            .chain(hold((1.0, 1.0)))
            .collect::<Vec<_>>(),
    );
    assert_eq!(types(&events), ["crossing"]);
    assert_eq!(
        events[0].kind,
        EventKind::Crossing {
            direction: Direction::Out
        }
    );
}

#[test]
fn loitering_once_per_visit_and_over_capacity_once_per_episode() {
    let mut zone = square(1);
    zone.loitering_s = Some(1.0);
    zone.capacity = Some(1);
    let mut evaluator = ZoneEvaluator::new(ZoneSettings::default(), vec![zone]);
    let mut events = Vec::new();
    for k in 0..100 {
        // Track 2 is inside for frames 20..30 and 60..70: two episodes over capacity.
        let mut people = vec![(1, 1.0, 1.0)];
        if (20..30).contains(&k) || (60..70).contains(&k) {
            people.push((2, 1.5, 1.5));
        }
        events.extend(evaluator.evaluate(&frame(k, &people)).events);
    }
    let loitering: Vec<_> = events
        .iter()
        .filter(|e| e.kind.type_name() == "loitering")
        .collect();
    assert_eq!(loitering.len(), 1);
    assert_eq!(loitering[0].track_id, Some(1));
    assert!((loitering[0].stamp - frame(40, &[]).stamp).abs() < 1e-6);
    let over: Vec<_> = events
        .iter()
        .filter(|e| e.kind.type_name() == "over_capacity")
        .map(|e| (e.stamp, e.track_id, e.kind.clone()))
        .collect();
    let expected = |k| {
        (
            frame(k, &[]).stamp,
            None,
            EventKind::OverCapacity {
                occupancy: 2,
                capacity: 1,
            },
        )
    };
    assert_eq!(over, [expected(20), expected(60)]);
}

#[test]
fn definitions_apply_from_the_next_frame_and_keep_state() {
    let mut evaluator = ZoneEvaluator::new(ZoneSettings::default(), vec![square(1)]);
    for k in 0..5 {
        evaluator.evaluate(&frame(k, &[(1, 1.0, 1.0)]));
    }
    // Zone 1 grows (its visit stays open), zone 2 is new with the person inside.
    let mut bigger = square(1);
    bigger.points = vec![[0.0, 0.0], [3.0, 0.0], [3.0, 3.0], [0.0, 3.0]];
    let second = polygon(2, &[[0.5, 0.5], [1.5, 0.5], [1.5, 1.5], [0.5, 1.5]]);
    evaluator.set_definitions(vec![second, bigger]);
    let out = evaluator.evaluate(&frame(5, &[(1, 1.0, 1.0)]));
    assert_eq!(out.events.len(), 1);
    assert_eq!(out.events[0].zone_id, 2);
    assert_eq!(
        out.events[0].kind,
        EventKind::Enter {
            cause: EnterCause::Defined
        }
    );
    assert_eq!(
        out.counts
            .iter()
            .map(|c| (c.zone_id, c.entries))
            .collect::<Vec<_>>(),
        [(1, 1), (2, 1)]
    );
    // Removing zone 2 drops it without events.
    evaluator.set_definitions(vec![square(1)]);
    let out = evaluator.evaluate(&frame(6, &[(1, 1.0, 1.0)]));
    assert!(out.events.is_empty());
    assert_eq!(out.counts.len(), 1);
}

#[test]
fn out_of_order_frames_are_ignored() {
    let mut evaluator = ZoneEvaluator::new(ZoneSettings::default(), vec![square(1)]);
    evaluator.evaluate(&frame(5, &[(1, 1.0, 1.0)]));
    let stale = evaluator.evaluate(&frame(4, &[]));
    assert!(stale.events.is_empty());
    assert_eq!(stale.counts[0].occupancy, 1);
    let mut nan = frame(6, &[]);
    nan.stamp = f64::NAN;
    assert!(evaluator.evaluate(&nan).events.is_empty());
    assert_eq!(evaluator.last_stamp(), Some(frame(5, &[]).stamp));
}

/// A checkpointed evaluator resumes exactly: the same events, ids and counts
/// as one that ran through.
#[test]
fn serialised_state_resumes_identically() {
    let zones = vec![square(1), line(2, [1.0, -1.0], [1.0, 3.0])];
    let frames: Vec<Frame> = (0..200)
        .map(|k| {
            let t = k as f64 * 0.05;
            frame(
                k,
                &[(1, -1.0 + t, 1.0), (2, 1.0 + t.sin() * 1.5, 1.0 + t.cos())],
            )
        })
        .collect();
    let mut straight = ZoneEvaluator::new(ZoneSettings::default(), zones.clone());
    let expected: Vec<ZoneFrame> = frames.iter().map(|f| straight.evaluate(f)).collect();
    assert!(expected.iter().map(|f| f.events.len()).sum::<usize>() > 5);

    let mut first = ZoneEvaluator::new(ZoneSettings::default(), zones);
    let mut got: Vec<ZoneFrame> = frames[..97].iter().map(|f| first.evaluate(f)).collect();
    // Through serde's data model (JSON text needs serde_json's `float_roundtrip`, which the service enables).
    let state = serde_json::to_value(&first).unwrap();
    let mut resumed: ZoneEvaluator = serde_json::from_value(state).unwrap();
    got.extend(frames[97..].iter().map(|f| resumed.evaluate(f)));
    assert_eq!(got, expected);
    // Events read back from their JSON form.
    let events: Vec<ZoneEvent> = expected.iter().flat_map(|f| f.events.clone()).collect();
    let json = serde_json::to_value(&events).unwrap();
    assert_eq!(json[0]["type"], "enter");
    assert_eq!(json[0]["cause"], "crossed");
    let back: Vec<ZoneEvent> = serde_json::from_value(json).unwrap();
    assert_eq!(back, events);
}

/// Runs a simulated scenario through the pipeline and the zones; the tracked
/// and the true outputs, every frame.
fn simulate(
    scenario: &crate::sim::Scenario,
    zones: &[ZoneDefinition],
) -> (Vec<ZoneFrame>, Vec<ZoneFrame>) {
    let (frames, truth) = crate::eval::run_scenario(scenario, 3, &Default::default());
    let truth_frames = crate::eval::truth_frames(&frames, &truth);
    let run = |frames: &[Frame]| {
        let mut evaluator = ZoneEvaluator::new(ZoneSettings::default(), zones.to_vec());
        frames
            .iter()
            .map(|f| evaluator.evaluate(f))
            .collect::<Vec<_>>()
    };
    (run(&frames), run(&truth_frames))
}

fn crossings(out: &[ZoneFrame], zone_id: u64) -> Vec<Direction> {
    out.iter()
        .flat_map(|f| &f.events)
        .filter(|e| e.zone_id == zone_id)
        .filter_map(|e| match e.kind {
            EventKind::Crossing { direction } => Some(direction),
            _ => None,
        })
        .collect()
}

/// The walker of `line` goes from x 1.2 to 4.8 and back at 1 m/s for 24 s, so
/// it passes x = 3.0 at 1.8 s, 5.4 s, … 23.4 s: 4 times east ("out" of a line
/// pointing +y) and 3 times west.
#[test]
fn scripted_crossings_of_the_line_scenario_are_counted_exactly() {
    use Direction::{In, Out};
    let (tracked, truth) = simulate(
        &crate::sim::scenarios::line(),
        &[line(1, [3.0, 1.0], [3.0, 3.0])],
    );
    let expected = [Out, In, Out, In, Out, In, Out];
    assert_eq!(crossings(&truth, 1), expected);
    assert_eq!(crossings(&tracked, 1), expected);
}

/// The walker of `rectangle` loops (1.4, 1.0)–(4.4, 3.1) counter-clockwise at
/// 0.8 m/s (12.75 s a lap) for 27 s: it crosses x = 2.9 on the bottom edge at
/// 1.9 s and 14.6 s, walking east, and goes up the east edge through the zone
/// y 1.8–2.6 twice, 1.0 s each time.
#[test]
fn scripted_visits_of_the_rectangle_scenario_are_counted_exactly() {
    let zones = [
        line(1, [2.9, 0.5], [2.9, 1.5]),
        polygon(2, &[[4.0, 1.8], [4.8, 1.8], [4.8, 2.6], [4.0, 2.6]]),
    ];
    let (tracked, truth) = simulate(&crate::sim::scenarios::rectangle(), &zones);
    for out in [&truth, &tracked] {
        assert_eq!(crossings(out, 1), [Direction::Out, Direction::Out]);
        let visits: Vec<_> = out
            .iter()
            .flat_map(|f| &f.events)
            .filter(|e| e.zone_id == 2)
            .map(|e| &e.kind)
            .collect();
        assert_eq!(visits.len(), 4, "{visits:?}");
        for pair in visits.chunks(2) {
            assert_eq!(
                pair[0],
                &EventKind::Enter {
                    cause: EnterCause::Crossed
                }
            );
            match pair[1] {
                EventKind::Exit {
                    cause: ExitCause::Crossed,
                    dwell_s,
                } => assert!((dwell_s - 1.0).abs() < 0.1, "dwell {dwell_s}"),
                other => panic!("{other:?}"),
            }
        }
        let last = out.last().map(|f| f.counts[1].clone()).unwrap_or_default();
        assert_eq!((last.entries, last.exits, last.occupancy), (2, 2, 0));
    }
}

/// The demo room's zones are valid, and a crowd is counted from its tracks
/// nearly as from the truth. What remains comes from the tracker (a track lost
/// and reborn in an occlusion); the 1 % / 99 % bars over every scenario and
/// several seeds are the `zones` bench's.
#[test]
fn crowd_counts_agree_with_the_truth() {
    let zones = crate::sim::paper_room_zones();
    for zone in &zones {
        assert_eq!(zone.validate(), Ok(()), "{}", zone.name);
    }
    let scenario = crate::sim::scenarios::crowd_of_six();
    let (frames, truth) = crate::eval::run_scenario(&scenario, 3, &Default::default());
    let agreement = crate::eval::zone_agreement(&zones, &ZoneSettings::default(), &frames, &truth);
    assert!(agreement.frames > 900);
    let true_crossings: u64 = agreement
        .crossings
        .iter()
        .map(|l| l.truth.0 + l.truth.1)
        .sum();
    assert!(true_crossings >= 10, "{agreement:?}");
    for line in &agreement.crossings {
        assert!(line.tracked.0.abs_diff(line.truth.0) <= 1, "{agreement:?}");
        assert!(line.tracked.1.abs_diff(line.truth.1) <= 1, "{agreement:?}");
    }
    assert!(
        agreement.occupancy_exact_fraction() >= 0.98,
        "{agreement:?}"
    );
}

/// Tracks a frame behind the truth miss exact occupancy only at the border
/// frames, and agree within a frame everywhere.
#[test]
fn zone_agreement_counts_exact_and_within_a_frame() {
    use nalgebra::Point2;
    let xs: Vec<f64> = (0..40).map(|k| -1.0 + k as f64 * 0.1).collect();
    let truth: Vec<crate::eval::Truth> =
        xs.iter().map(|&x| vec![(0, Point2::new(x, 1.0))]).collect();
    let frames: Vec<Frame> = (0..40)
        .map(|k| frame(k, &[(1, xs[k.saturating_sub(1)], 1.0)]))
        .collect();
    let zones = [square(1), line(2, [1.0, 0.0], [1.0, 2.0])];
    let agreement = crate::eval::zone_agreement(&zones, &ZoneSettings::default(), &frames, &truth);
    assert_eq!(agreement.frames, 40);
    // In at x = 0.1 (frame 11) and out at x = 2.1 (frame 31): one frame late each.
    assert_eq!(agreement.occupancy_exact_frames, [(1, 38)]);
    assert_eq!(agreement.occupancy_within_a_frame, 40);
    assert_eq!(agreement.crossings[0].tracked, agreement.crossings[0].truth);
    assert_eq!(agreement.worst_crossing_error(), 0.0);
}
