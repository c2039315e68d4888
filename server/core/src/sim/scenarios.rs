//! The built-in scenarios, all in the paper's room with its three sensors.
//!
//! The first five are the localization paper's experiments (its Table 2): one
//! person on a line, a rectangle, a circle; two people face to face; three on
//! different rectangles. They start with 2 s of empty room so a background can
//! be learned. The rest stress the pipeline: a crowd, a person standing still,
//! two people side by side, and people present before any background is known.
//!
//! Paths keep every torso at least ~0.6 m (centre to centre) from every other
//! (except `side_by_side` and `arm_in_arm`, by design) and clear of the furniture.
//!
//! [`harder`] lists the real-room scenarios of issue #21, kept apart so the
//! benches that score [`all`] keep their figures: twelve people, two runners,
//! a person standing from the first scan, a child, a sensor that goes silent,
//! two people arm in arm (one merged blob that splits), a person carrying a box.

use nalgebra::Point2;

use super::geometry::Room;
use super::people::{CarriedBox, Path, Walker};
use super::{DEFAULT_START_STAMP, Scenario, SensorOutage, paper_sensors};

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
        sensor_outages: Vec::new(),
        sensor_bumps: Vec::new(),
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

/// The harder real-room scenarios (issue #21), in the accuracy bench after [`all`].
pub fn harder() -> Vec<Scenario> {
    vec![
        crowd_of_twelve(),
        running(),
        standing_from_start(),
        child(),
        sensor_goes_silent(),
        arm_in_arm(),
        carrying_box(),
    ]
}

/// The scenarios a benchmark runs: every one of `list`, or only the one called
/// `only`; a smoke run (a benchmark built as a test) gets just the first 3 s of
/// `line` after its empty-room lead.
pub fn for_bench(only: Option<&str>, smoke: bool) -> Vec<Scenario> {
    for_bench_of(all(), only, smoke)
}

/// [`for_bench`] followed by the [`harder`] real-room scenarios, filtered alike.
pub fn for_bench_with_harder(only: Option<&str>, smoke: bool) -> Vec<Scenario> {
    let mut list = for_bench(only, smoke);
    list.extend(for_bench_of(harder(), only, smoke));
    list
}

/// [`for_bench`] over a given list of scenarios.
pub fn for_bench_of(list: Vec<Scenario>, only: Option<&str>, smoke: bool) -> Vec<Scenario> {
    list.into_iter()
        .filter(|s| only.is_none_or(|o| o == s.name) && (!smoke || s.name == "line"))
        .map(|mut s| {
            if smoke {
                s.duration_s = s.empty_lead_s + 3.0;
            }
            s
        })
        .collect()
}

/// The built-in scenario called `name` (of [`all`] or [`harder`]), if any.
pub fn by_name(name: &str) -> Option<Scenario> {
    all().into_iter().chain(harder()).find(|s| s.name == name)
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

/// Harder: twelve people at once: seven spaced evenly round a 3.2 × 3.1 m
/// rectangle at 0.9 m/s, four round an inner circle the other way at 0.7 m/s, one
/// on a line by the east furniture at 1.1 m/s; 2 s + 25 s.
pub fn crowd_of_twelve() -> Scenario {
    let outer = Path::Rectangle {
        min: p(0.9, 0.9),
        max: p(4.1, 4.0),
        speed: 0.9,
        clockwise: false,
    };
    // Equal speeds at equal spacing keep the gaps along each loop constant.
    let outer_lap_s = outer.length() / 0.9;
    let inner = Path::Circle {
        centre: p(2.5, 2.45),
        radius: 0.8,
        speed: 0.7,
        start_angle: 0.0,
        clockwise: true,
    };
    let inner_lap_s = inner.length() / 0.7;
    let torsos = [
        (0.45, 0.26),
        (0.42, 0.25),
        (0.48, 0.28),
        (0.40, 0.23),
        (0.50, 0.30),
        (0.44, 0.24),
        (0.46, 0.27),
        (0.43, 0.25),
        (0.47, 0.26),
        (0.41, 0.22),
        (0.49, 0.29),
        (0.44, 0.26),
    ];
    let mut walkers = Vec::new();
    for k in 0..7 {
        walkers.push(Walker::new(outer.clone()).with_path_offset(k as f64 * outer_lap_s / 7.0));
    }
    for k in 0..4 {
        walkers.push(Walker::new(inner.clone()).with_path_offset(k as f64 * inner_lap_s / 4.0));
    }
    walkers.push(Walker::new(Path::Line {
        a: p(5.0, 0.8),
        b: p(5.0, 2.9),
        speed: 1.1,
    }));
    for (w, (width, depth)) in walkers.iter_mut().zip(torsos) {
        w.torso_width_m = width;
        w.torso_depth_m = depth;
    }
    scenario(
        "crowd_of_twelve",
        "Twelve people walk at once on a rectangle, a circle and a line.",
        walkers,
        PAPER_EMPTY_LEAD_S,
        25.0,
    )
}

/// Harder: two people running at 3 m/s on opposite sides of a circle of radius
/// 1.5 m (6 m/s² towards its centre), longer strides and wider arm swing; 2 s + 20 s.
pub fn running() -> Scenario {
    let runner = |start_angle: f64, width: f64, depth: f64| {
        let mut w = Walker::new(Path::Circle {
            centre: p(2.9, 2.3),
            radius: 1.5,
            speed: 3.0,
            start_angle,
            clockwise: false,
        })
        .with_torso(width, depth);
        w.gait_cycle_m = 2.6;
        w.arm_swing_m = 0.2;
        w.sway_m = 0.025;
        w
    };
    scenario(
        "running",
        "Two people run round a circle at 3 m/s.",
        vec![
            runner(0.0, 0.44, 0.25),
            runner(std::f64::consts::PI, 0.42, 0.24),
        ],
        PAPER_EMPTY_LEAD_S,
        20.0,
    )
}

/// Harder: one person already standing still at the first scan (through the
/// whole background learning time) who leaves after 12 s, while another walks
/// a line from the first scan; nobody stands there afterwards; 20 s.
pub fn standing_from_start() -> Scenario {
    scenario(
        "standing_from_start",
        "One person stands still from the first scan and leaves after 12 s; another walks throughout.",
        vec![
            Walker::new(Path::Stand {
                at: p(2.6, 2.0),
                heading: 0.5,
            })
            .with_torso(0.46, 0.27)
            .with_presence(0.0, 12.0),
            Walker::new(Path::Line {
                a: p(1.4, 3.4),
                b: p(4.0, 3.4),
                speed: 1.0,
            })
            .with_torso(0.42, 0.24),
        ],
        0.0,
        20.0,
    )
}

/// Harder: a child (0.30 × 0.18 m torso, thin arms, short steps) walking a
/// rectangle at 0.8 m/s while an adult walks a line; 2 s + 25 s.
pub fn child() -> Scenario {
    let mut child = Walker::new(Path::Rectangle {
        min: p(1.2, 1.0),
        max: p(3.6, 2.6),
        speed: 0.8,
        clockwise: false,
    })
    .with_torso(0.30, 0.18);
    child.arm_radius_m = 0.03;
    child.arm_swing_m = 0.08;
    child.gait_cycle_m = 1.0;
    child.sway_m = 0.015;
    scenario(
        "child",
        "A child-size person walks a rectangle while an adult walks a line.",
        vec![
            child,
            Walker::new(Path::Line {
                a: p(1.4, 3.6),
                b: p(4.2, 3.6),
                speed: 1.0,
            })
            .with_torso(0.46, 0.27),
        ],
        PAPER_EMPTY_LEAD_S,
        25.0,
    )
}

/// Harder: `three_rectangles` with `lrf-b` silent from 12 s to 22 s after the
/// start (10 s down mid-run, then back); 2 s + 28 s.
pub fn sensor_goes_silent() -> Scenario {
    let mut s = scenario(
        "sensor_goes_silent",
        "Three people walk their rectangles; one sensor goes silent for 10 s mid-run.",
        three_rectangle_walkers(),
        PAPER_EMPTY_LEAD_S,
        28.0,
    );
    s.sensor_outages.push(SensorOutage {
        sensor: 1,
        from_s: 12.0,
        until_s: 22.0,
    });
    s
}

/// Gap between the two torso ellipses of [`arm_in_arm`] while they walk together, metres.
pub const ARM_IN_ARM_GAP_M: f64 = 0.02;

/// Harder: two people walking arm in arm, shoulders touching (torso ellipses
/// 2 cm apart, in step, so every sensor sees one merged blob) along 2.6 m, then
/// splitting 1.5 m apart over 1.44 m and back together, back and forth at
/// 0.9 m/s (9 s a round trip): together 2.9 s at first and 5.8 s through each
/// west turn, apart 3.2 s round each east end; three splits and three joins; 2 s + 25 s.
pub fn arm_in_arm() -> Scenario {
    let (wa, wb) = (0.42, 0.40);
    let ya = 2.0;
    let yb = ya + 0.5 * (wa + wb) + ARM_IN_ARM_GAP_M;
    let walker = |y: f64, spread: f64, width: f64, depth: f64| {
        let mut w = Walker::new(Path::Polyline {
            points: vec![p(1.0, y), p(3.6, y), p(4.8, y + spread)],
            closed: false,
            speed: 0.9,
        })
        .with_torso(width, depth);
        // Linked arms hardly swing.
        w.arm_swing_m = 0.05;
        w
    };
    scenario(
        "arm_in_arm",
        "Two people walk arm in arm (one merged blob), split apart and join again, back and forth.",
        vec![walker(ya, -0.75, wa, 0.25), walker(yb, 0.75, wb, 0.23)],
        PAPER_EMPTY_LEAD_S,
        25.0,
    )
}

/// The box of [`carrying_box`]: 0.40 m across, 0.30 m deep, its back 3 cm
/// ahead of the 0.26 m deep torso, carried from 4 s to 18 s of walker time.
pub fn carried_box() -> CarriedBox {
    CarriedBox {
        width_m: 0.40,
        depth_m: 0.30,
        ahead_m: 0.13 + 0.03 + 0.15,
        from_s: 4.0,
        until_s: 18.0,
    }
}

/// Harder: one person walks a 2.7 × 1.8 m rectangle at 0.8 m/s, carrying a box
/// in front of the torso ([`carried_box`], from 4 s to 18 s) that hides their
/// chest from the sensors ahead and merges with the torso in every scan, while
/// another walks a line freely; 2 s + 25 s.
pub fn carrying_box() -> Scenario {
    scenario(
        "carrying_box",
        "A person walks a rectangle carrying a 40 x 30 cm box for 14 s; another walks a line.",
        vec![
            Walker::new(Path::Rectangle {
                min: p(1.3, 1.2),
                max: p(4.0, 3.0),
                speed: 0.8,
                clockwise: false,
            })
            .with_torso(0.45, 0.26)
            .with_box(carried_box()),
            Walker::new(Path::Line {
                a: p(1.6, 4.0),
                b: p(3.9, 4.0),
                speed: 1.0,
            })
            .with_torso(0.42, 0.24),
        ],
        PAPER_EMPTY_LEAD_S,
        25.0,
    )
}

/// Extra (bumped-sensor detection, issue #21): `three_rectangles` with `lrf-b`
/// knocked 3 cm (towards the room, along its view) and turned 1° at 12 s (its registered pose stays); 2 s + 28 s.
pub fn sensor_bumped() -> Scenario {
    let mut s = scenario(
        "sensor_bumped",
        "Three people walk their rectangles; one sensor is bumped by 3 cm / 1° mid-run.",
        three_rectangle_walkers(),
        PAPER_EMPTY_LEAD_S,
        28.0,
    );
    let registered = s.sensors[1].room_from_sensor;
    s.sensor_bumps.push(super::SensorBump {
        sensor: 1,
        at_s: 12.0,
        room_from_sensor: nalgebra::Isometry2::new(
            registered.translation.vector + nalgebra::Vector2::new(-0.0212, 0.0212),
            registered.rotation.angle() + 1.0f64.to_radians(),
        ),
    });
    s
}

/// A larger furnished room, 10 × 7 m: a cabinet and a shelf against the walls,
/// two table boxes and a round pillar in the scan plane.
pub fn large_room() -> Room {
    use super::geometry::Obstacle;
    let rect = |x0: f64, y0: f64, x1: f64, y1: f64| {
        Obstacle::Polygon(vec![p(x0, y0), p(x1, y0), p(x1, y1), p(x0, y1)])
    };
    Room {
        width_m: 10.0,
        depth_m: 7.0,
        obstacles: vec![
            rect(1.0, 6.55, 2.2, 7.0),
            rect(9.55, 2.5, 10.0, 4.0),
            rect(3.0, 4.4, 4.4, 5.2),
            rect(6.4, 1.2, 7.6, 1.9),
            Obstacle::Circle {
                centre: p(5.2, 3.0),
                radius: 0.2,
            },
        ],
    }
}

/// Four UTM-30LX in the corners of [`large_room`], 0.3 m from both walls, each
/// looking along the room's diagonal (`lrf-a` … `lrf-d`, counter-clockwise from the origin).
pub fn large_room_sensors() -> Vec<crate::sensor::Sensor> {
    use crate::sensor::{Sensor, SensorModel, pose};
    use std::f64::consts::FRAC_PI_4;
    let model = SensorModel::utm30lx();
    [
        ("lrf-a", pose(0.3, 0.3, FRAC_PI_4)),
        ("lrf-b", pose(9.7, 0.3, 3.0 * FRAC_PI_4)),
        ("lrf-c", pose(9.7, 6.7, -3.0 * FRAC_PI_4)),
        ("lrf-d", pose(0.3, 6.7, -FRAC_PI_4)),
    ]
    .into_iter()
    .map(|(id, room_from_sensor)| Sensor {
        id: id.to_string(),
        model: model.clone(),
        room_from_sensor,
    })
    .collect()
}

/// Extra (scene registration, issue #21): [`large_room`] with its four sensors;
/// two people walk rectangles after the 2 s empty lead; 2 s + 20 s.
pub fn large_room_four_sensors() -> Scenario {
    let rect = |min: Point2<f64>, max: Point2<f64>, speed: f64| Path::Rectangle {
        min,
        max,
        speed,
        clockwise: false,
    };
    Scenario {
        name: "large_room_four_sensors",
        description: "A 10 × 7 m furnished room with four corner sensors; two people walk rectangles.",
        room: large_room(),
        sensors: large_room_sensors(),
        walkers: vec![
            Walker::new(rect(p(1.5, 1.5), p(4.5, 3.8), 1.0)),
            Walker::new(rect(p(5.9, 2.6), p(8.6, 5.6), 0.9)).with_torso(0.42, 0.25),
        ],
        start_stamp: DEFAULT_START_STAMP,
        duration_s: PAPER_EMPTY_LEAD_S + 20.0,
        empty_lead_s: PAPER_EMPTY_LEAD_S,
        sensor_outages: Vec::new(),
        sensor_bumps: Vec::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_unique_and_found() {
        assert_eq!(super::all().len(), 10);
        assert_eq!(harder().len(), 7);
        let all: Vec<Scenario> = super::all().into_iter().chain(harder()).collect();
        for (i, s) in all.iter().enumerate() {
            assert!(all[i + 1..].iter().all(|o| o.name != s.name));
            assert_eq!(by_name(s.name).as_ref(), Some(s));
        }
        assert!(by_name("nope").is_none());
    }

    /// Arm in arm: while together the torso ellipses are parallel and 0–3 cm
    /// apart (one blob), they never overlap, and they split 1.5 m apart and join
    /// again several times.
    #[test]
    fn arm_in_arm_touches_then_splits_and_joins() {
        let s = arm_in_arm();
        let (a, b) = (&s.walkers[0], &s.walkers[1]);
        let (mut together, mut splits, mut was_together) = (0usize, 0usize, true);
        let mut widest: f64 = 0.0;
        let steps = ((s.duration_s - s.empty_lead_s) / 0.01) as usize;
        for k in 0..steps {
            let t = k as f64 * 0.01;
            let (ba, bb) = (a.body_at(t), b.body_at(t));
            let d = (bb.centre - ba.centre).norm();
            widest = widest.max(d);
            // Torso outlines: no point of one inside the other.
            for j in 0..72 {
                let phi = j as f64 * std::f64::consts::TAU / 72.0;
                let left = nalgebra::Vector2::new(-ba.forward.y, ba.forward.x);
                let q = ba.centre
                    + ba.forward * (0.5 * a.torso_depth_m * phi.cos())
                    + left * (0.5 * a.torso_width_m * phi.sin());
                let r = q - bb.centre;
                let left_b = nalgebra::Vector2::new(-bb.forward.y, bb.forward.x);
                let u = r.dot(&bb.forward) / (0.5 * b.torso_depth_m);
                let v = r.dot(&left_b) / (0.5 * b.torso_width_m);
                assert!(u * u + v * v > 1.0, "torsos overlap at {t}");
            }
            let gap = d - 0.5 * (a.torso_width_m + b.torso_width_m);
            let parallel = ba.forward.dot(&bb.forward) > 1.0 - 1e-9;
            let is_together = parallel && gap < 0.03;
            if is_together {
                assert!(gap >= 0.0, "{gap} at {t}");
                together += 1;
            }
            if was_together && !is_together {
                splits += 1;
            }
            was_together = is_together;
        }
        assert!(together * 2 > steps, "together {together} of {steps}");
        assert!(widest > 1.5, "{widest}");
        assert_eq!(splits, 3);
    }

    #[test]
    fn paper_scenarios_start_empty_and_last_20_to_30_s() {
        for s in all().iter().take(5) {
            assert_eq!(s.empty_lead_s, PAPER_EMPTY_LEAD_S, "{}", s.name);
            let walking = s.duration_s - s.empty_lead_s;
            assert!((20.0..=30.0).contains(&walking), "{}", s.name);
        }
        assert_eq!(present_at_start().empty_lead_s, 0.0);
        assert_eq!(standing_from_start().empty_lead_s, 0.0);
    }

    /// A silent sensor sends nothing in its outage and resumes after; the
    /// other sensors' scans are those of the run without the outage.
    #[test]
    fn a_silent_sensor_skips_its_outage_only() {
        let mut silent = sensor_goes_silent();
        silent.duration_s = 24.0;
        let mut normal = silent.clone();
        normal.sensor_outages.clear();
        let t0 = silent.start_stamp;
        let a: Vec<_> = crate::sim::Simulator::new(silent, 3).collect();
        let b: Vec<_> = crate::sim::Simulator::new(normal, 3).collect();
        let in_outage = |t: f64| (12.0..22.0).contains(&(t - t0));
        assert!(
            a.iter()
                .all(|s| s.scan.sensor != 1 || !in_outage(s.scan.stamp))
        );
        assert!(
            a.iter()
                .any(|s| s.scan.sensor == 1 && s.scan.stamp - t0 >= 22.0)
        );
        // Bit patterns: a NaN (no return) is not equal to itself.
        let others = |v: &[crate::sim::SimScan]| -> Vec<(u64, Vec<u32>)> {
            v.iter()
                .filter(|s| s.scan.sensor != 1)
                .map(|s| {
                    let ranges = s.scan.ranges.iter().map(|r| r.to_bits()).collect();
                    (s.scan.stamp.to_bits(), ranges)
                })
                .collect()
        };
        assert_eq!(others(&a), others(&b));
        let silent_scans = b.len() - a.len();
        assert!((395..=405).contains(&silent_scans), "{silent_scans}");
    }

    /// Every torso stays in free space clear of furniture and walls, people keep
    /// apart (side_by_side by design at 0.5 m), speeds are human and sizes in range.
    #[test]
    fn walkers_keep_clear_of_furniture_and_each_other() {
        for s in all().into_iter().chain(harder()) {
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
                let bar = match s.name {
                    "side_by_side" => 0.49,
                    // Shoulders touching: the torsos' half widths plus the gap.
                    "arm_in_arm" => 0.41 + ARM_IN_ARM_GAP_M - 0.001,
                    _ => 0.6,
                };
                assert!(min_gap >= bar, "{}: people come {min_gap} m close", s.name);
            }
            for w in &s.walkers {
                let v = w.path.speed();
                let fastest = if s.name == "running" { 3.0 } else { 1.3 };
                assert!(v == 0.0 || (0.5..=fastest).contains(&v), "{}", s.name);
                let (widths, depths) = if s.name == "child" {
                    (0.30..=0.50, 0.18..=0.30)
                } else {
                    (0.40..=0.50, 0.22..=0.30)
                };
                assert!(widths.contains(&w.torso_width_m), "{}", s.name);
                assert!(depths.contains(&w.torso_depth_m), "{}", s.name);
            }
        }
    }
}
