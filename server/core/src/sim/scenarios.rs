//! The built-in scenarios, all in the paper's room with its three sensors.
//!
//! The first five are the localization paper's experiments (its Table 2): one
//! person on a line, a rectangle, a circle; two people face to face; three on
//! different rectangles. They start with 2 s of empty room so a background can
//! be learned. The rest stress the pipeline: a crowd, a person standing still,
//! two people side by side, and people present before any background is known.
//!
//! Paths keep every torso at least ~0.6 m (centre to centre) from every other
//! (except `side_by_side`, by design) and clear of the furniture.

use nalgebra::Point2;

use super::geometry::Room;
use super::people::{Path, Walker};
use super::{DEFAULT_START_STAMP, Scenario, paper_sensors};

/// Empty-room lead of the paper scenarios, seconds.
pub const PAPER_EMPTY_LEAD_S: f64 = 2.0;

fn p(x: f64, y: f64) -> Point2<f64> {
    Point2::new(x, y)
}

fn scenario(
    name: &'static str,
    description: &'static str,
    walkers: Vec<Walker>,
    empty_lead_s: f64,
    walking_s: f64,
) -> Scenario {
    Scenario {
        name,
        description,
        room: Room::paper_room(),
        sensors: paper_sensors(),
        walkers,
        start_stamp: DEFAULT_START_STAMP,
        duration_s: empty_lead_s + walking_s,
        empty_lead_s,
    }
}

/// Every built-in scenario, the paper's five first.
pub fn all() -> Vec<Scenario> {
    vec![
        line(),
        rectangle(),
        circle(),
        face_to_face(),
        three_rectangles(),
        crowd_of_six(),
        standing_still(),
        side_by_side(),
        present_at_start(),
        enter_and_leave(),
    ]
}

/// The scenarios a benchmark runs: every one, or only the one called `only`;
/// a smoke run (a benchmark built as a test) gets just the first 3 s of `line`
/// after its empty-room lead.
pub fn for_bench(only: Option<&str>, smoke: bool) -> Vec<Scenario> {
    all()
        .into_iter()
        .filter(|s| only.is_none_or(|o| o == s.name) && (!smoke || s.name == "line"))
        .map(|mut s| {
            if smoke {
                s.duration_s = s.empty_lead_s + 3.0;
            }
            s
        })
        .collect()
}

/// The built-in scenario called `name`, if any.
pub fn by_name(name: &str) -> Option<Scenario> {
    all().into_iter().find(|s| s.name == name)
}

/// Paper: one person walking back and forth on a 3.6 m line at 1.0 m/s; 2 s + 24 s.
pub fn line() -> Scenario {
    scenario(
        "line",
        "One person walks back and forth along a straight 3.6 m line at 1.0 m/s.",
        vec![Walker::new(Path::Line {
            a: p(1.2, 2.0),
            b: p(4.8, 2.0),
            speed: 1.0,
        })],
        PAPER_EMPTY_LEAD_S,
        24.0,
    )
}

/// Paper: one person looping a 3.0 × 2.1 m rectangle at 0.8 m/s (12.75 s a lap); 2 s + 27 s.
pub fn rectangle() -> Scenario {
    scenario(
        "rectangle",
        "One person walks twice around a 3.0 x 2.1 m rectangle at 0.8 m/s.",
        vec![
            Walker::new(Path::Rectangle {
                min: p(1.4, 1.0),
                max: p(4.4, 3.1),
                speed: 0.8,
                clockwise: false,
            })
            .with_torso(0.48, 0.28),
        ],
        PAPER_EMPTY_LEAD_S,
        27.0,
    )
}

/// Paper: one person on a circle of radius 1.2 m at 0.9 m/s (8.4 s a lap); 2 s + 25 s.
pub fn circle() -> Scenario {
    scenario(
        "circle",
        "One person walks around a circle of radius 1.2 m at 0.9 m/s.",
        vec![
            Walker::new(Path::Circle {
                centre: p(3.0, 2.2),
                radius: 1.2,
                speed: 0.9,
                start_angle: -std::f64::consts::FRAC_PI_2,
                clockwise: false,
            })
            .with_torso(0.42, 0.24),
        ],
        PAPER_EMPTY_LEAD_S,
        25.0,
    )
}

/// Paper: two people on parallel lines 0.8 m apart walking towards each other
/// at 1.0 m/s, passing (and briefly occluding each other) every 1.8 s; 2 s + 24 s.
pub fn face_to_face() -> Scenario {
    scenario(
        "face_to_face",
        "Two people walk towards each other on parallel lines 0.8 m apart and pass, back and forth.",
        vec![
            Walker::new(Path::Line {
                a: p(1.2, 1.8),
                b: p(4.8, 1.8),
                speed: 1.0,
            })
            .with_torso(0.46, 0.27),
            Walker::new(Path::Line {
                a: p(4.8, 2.6),
                b: p(1.2, 2.6),
                speed: 1.0,
            })
            .with_torso(0.42, 0.24),
        ],
        PAPER_EMPTY_LEAD_S,
        24.0,
    )
}

/// Paper: three people on three separate rectangles (0.7 m or more apart) at
/// 0.7–0.9 m/s; 2 s + 28 s.
pub fn three_rectangles() -> Scenario {
    scenario(
        "three_rectangles",
        "Three people each walk around their own rectangle at different speeds.",
        three_rectangle_walkers(),
        PAPER_EMPTY_LEAD_S,
        28.0,
    )
}

fn three_rectangle_walkers() -> Vec<Walker> {
    vec![
        Walker::new(Path::Rectangle {
            min: p(0.9, 0.8),
            max: p(2.7, 2.2),
            speed: 0.8,
            clockwise: false,
        })
        .with_torso(0.45, 0.26),
        Walker::new(Path::Rectangle {
            min: p(3.4, 0.8),
            max: p(5.0, 2.0),
            speed: 0.7,
            clockwise: true,
        })
        .with_torso(0.40, 0.22),
        Walker::new(Path::Rectangle {
            min: p(1.4, 2.9),
            max: p(4.0, 4.1),
            speed: 0.9,
            clockwise: false,
        })
        .with_torso(0.50, 0.30)
        .with_path_offset(2.0),
    ]
}

/// Extra: six people at once: two on a big circle (opposite sides), one on a
/// small inner circle the other way, and three on lines around them; 2 s + 25 s.
pub fn crowd_of_six() -> Scenario {
    let centre = p(2.9, 2.1);
    let big = |start_angle: f64| Path::Circle {
        centre,
        radius: 1.4,
        speed: 1.0,
        start_angle,
        clockwise: false,
    };
    scenario(
        "crowd_of_six",
        "Six people walk at once on circles and lines, occluding each other often.",
        vec![
            Walker::new(big(0.0)).with_torso(0.45, 0.26),
            Walker::new(big(std::f64::consts::PI)).with_torso(0.42, 0.25),
            Walker::new(Path::Circle {
                centre,
                radius: 0.6,
                speed: 0.6,
                start_angle: 0.5,
                clockwise: true,
            })
            .with_torso(0.48, 0.28),
            Walker::new(Path::Line {
                a: p(1.9, 4.15),
                b: p(4.0, 4.15),
                speed: 0.8,
            })
            .with_torso(0.40, 0.23),
            Walker::new(Path::Line {
                a: p(4.95, 0.7),
                b: p(4.95, 3.2),
                speed: 0.7,
            })
            .with_torso(0.50, 0.30),
            Walker::new(Path::Line {
                a: p(0.75, 0.9),
                b: p(0.75, 4.2),
                speed: 1.2,
            })
            .with_torso(0.44, 0.24),
        ],
        PAPER_EMPTY_LEAD_S,
        25.0,
    )
}

/// Extra: one person standing still for 15 s in mid-room (a background model
/// must not absorb them) while another walks back and forth 1 m behind; 2 s + 15 s.
pub fn standing_still() -> Scenario {
    scenario(
        "standing_still",
        "One person stands still for 15 s while another walks past behind them.",
        vec![
            Walker::new(Path::Stand {
                at: p(2.6, 2.0),
                heading: 0.5,
            })
            .with_torso(0.46, 0.27),
            Walker::new(Path::Line {
                a: p(1.2, 3.0),
                b: p(4.6, 3.0),
                speed: 0.9,
            })
            .with_torso(0.42, 0.24),
        ],
        PAPER_EMPTY_LEAD_S,
        15.0,
    )
}

/// Extra: two people walking in step side by side, torso centres 0.5 m apart
/// (their inner arms almost touch), back and forth at 0.9 m/s; 2 s + 24 s.
pub fn side_by_side() -> Scenario {
    scenario(
        "side_by_side",
        "Two people walk side by side, torso centres 0.5 m apart, back and forth.",
        vec![
            Walker::new(Path::Line {
                a: p(1.2, 1.9),
                b: p(4.8, 1.9),
                speed: 0.9,
            })
            .with_torso(0.40, 0.24),
            Walker::new(Path::Line {
                a: p(1.2, 2.4),
                b: p(4.8, 2.4),
                speed: 0.9,
            })
            .with_torso(0.40, 0.23),
        ],
        PAPER_EMPTY_LEAD_S,
        24.0,
    )
}

/// Extra: three people already walking when the first scan arrives (no empty
/// room to learn the background from): a rectangle, a circle and a line; 20 s.
pub fn present_at_start() -> Scenario {
    scenario(
        "present_at_start",
        "Three people are already walking at the first scan, before any background is known.",
        vec![
            Walker::new(Path::Rectangle {
                min: p(0.9, 0.8),
                max: p(2.7, 2.2),
                speed: 0.8,
                clockwise: false,
            })
            .with_torso(0.45, 0.26),
            Walker::new(Path::Circle {
                centre: p(4.2, 1.4),
                radius: 0.7,
                speed: 0.8,
                start_angle: 0.0,
                clockwise: false,
            })
            .with_torso(0.42, 0.25),
            Walker::new(Path::Line {
                a: p(1.4, 3.4),
                b: p(4.0, 3.4),
                speed: 1.1,
            })
            .with_torso(0.48, 0.28),
        ],
        0.0,
        20.0,
    )
}

/// Extra: people come and go (tracks must be born and end): A walks a line
/// from the start and leaves after 14 s; B appears at 4 s on a rectangle and
/// leaves after 16 s; C appears at 8 s on a circle and stays. People appear at
/// their path's start and vanish where they are (there is no door); 2 s + 24 s.
pub fn enter_and_leave() -> Scenario {
    scenario(
        "enter_and_leave",
        "Three people appear and disappear at different times.",
        vec![
            Walker::new(Path::Line {
                a: p(1.2, 1.2),
                b: p(4.6, 1.2),
                speed: 1.0,
            })
            .with_torso(0.45, 0.26)
            .with_presence(0.0, 14.0),
            Walker::new(Path::Rectangle {
                min: p(0.9, 2.0),
                max: p(2.4, 3.6),
                speed: 0.8,
                clockwise: true,
            })
            .with_torso(0.42, 0.24)
            .with_presence(4.0, 16.0),
            Walker::new(Path::Circle {
                centre: p(3.7, 2.9),
                radius: 0.6,
                speed: 0.7,
                start_angle: 0.0,
                clockwise: false,
            })
            .with_torso(0.48, 0.28)
            .with_presence(8.0, f64::INFINITY),
        ],
        PAPER_EMPTY_LEAD_S,
        24.0,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_unique_and_found() {
        let all = all();
        assert_eq!(all.len(), 10);
        for (i, s) in all.iter().enumerate() {
            assert!(all[i + 1..].iter().all(|o| o.name != s.name));
            assert_eq!(by_name(s.name).as_ref(), Some(s));
        }
        assert!(by_name("nope").is_none());
    }

    #[test]
    fn paper_scenarios_start_empty_and_last_20_to_30_s() {
        for s in all().iter().take(5) {
            assert_eq!(s.empty_lead_s, PAPER_EMPTY_LEAD_S, "{}", s.name);
            let walking = s.duration_s - s.empty_lead_s;
            assert!((20.0..=30.0).contains(&walking), "{}", s.name);
        }
        assert_eq!(present_at_start().empty_lead_s, 0.0);
    }

    /// Every torso stays in free space clear of furniture and walls, people keep
    /// apart (side_by_side by design at 0.5 m), speeds are human and sizes in range.
    #[test]
    fn walkers_keep_clear_of_furniture_and_each_other() {
        for s in all() {
            let mut min_gap = f64::INFINITY;
            for k in 0..((s.duration_s - s.empty_lead_s) / 0.05) as usize {
                let t = k as f64 * 0.05;
                let present = s.present_at(s.entered_stamp() + t);
                let centres: Vec<_> = present.iter().map(|(_, c)| *c).collect();
                for (w, c) in present.iter().map(|(i, c)| (&s.walkers[*i], c)) {
                    assert!(s.room.is_free(c), "{} at {t}: {c}", s.name);
                    let clear = s.room.clearance(c);
                    assert!(
                        clear > w.body_radius() + 0.02,
                        "{} at {t}: {c} clearance {clear}",
                        s.name
                    );
                    for sensor in &s.sensors {
                        let at = sensor.room_from_sensor * Point2::origin();
                        assert!((at - c).norm() > 0.6, "{} too near {}", s.name, sensor.id);
                    }
                }
                for i in 0..centres.len() {
                    for j in i + 1..centres.len() {
                        min_gap = min_gap.min((centres[i] - centres[j]).norm());
                    }
                }
            }
            if s.walkers.len() > 1 {
                let bar = if s.name == "side_by_side" { 0.49 } else { 0.6 };
                assert!(min_gap >= bar, "{}: people come {min_gap} m close", s.name);
            }
            for w in &s.walkers {
                let v = w.path.speed();
                assert!(v == 0.0 || (0.5..=1.3).contains(&v), "{}", s.name);
                assert!((0.40..=0.50).contains(&w.torso_width_m));
                assert!((0.22..=0.30).contains(&w.torso_depth_m));
            }
        }
    }
}
