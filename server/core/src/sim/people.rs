//! Scripted walking people: a path (a deterministic function of time) and a
//! body made of a torso ellipse and two swinging arms, optionally holding a box
//! ([`CarriedBox`]) in front of the torso.
//!
//! Times here are *walker time*: seconds since the walker entered the room
//! (the scenario adds its start stamp and empty lead).

use std::f64::consts::{PI, TAU};

use nalgebra::{Point2, Vector2};

use super::geometry::{Obstacle, Shape};

/// Half the time window, seconds, over which the heading is taken from the
/// displacement, so a walker turns a corner over ~0.4 s instead of instantly.
const HEADING_HALF_WINDOW_S: f64 = 0.2;

/// A scripted path at constant speed; every variant is defined for all times.
#[derive(Clone, Debug, PartialEq)]
pub enum Path {
    /// Back and forth between `a` and `b` (starting at `a`).
    Line {
        /// Start, room frame, metres.
        a: Point2<f64>,
        /// Far end, room frame, metres.
        b: Point2<f64>,
        /// Walking speed, metres per second.
        speed: f64,
    },
    /// Through the points in order; `closed` loops back to the first point,
    /// otherwise the walker turns around at the ends (back and forth).
    Polyline {
        /// Vertices in walking order, room frame, metres.
        points: Vec<Point2<f64>>,
        /// Loop (true) or back and forth (false).
        closed: bool,
        /// Walking speed, metres per second.
        speed: f64,
    },
    /// A loop around an axis-aligned rectangle, counter-clockwise from `min`
    /// (clockwise if `clockwise`).
    Rectangle {
        /// Corner with the smallest x and y, metres.
        min: Point2<f64>,
        /// Corner with the largest x and y, metres.
        max: Point2<f64>,
        /// Walking speed, metres per second.
        speed: f64,
        /// Direction of travel.
        clockwise: bool,
    },
    /// A loop around a circle, starting at `centre + radius * (cos start_angle, sin start_angle)`.
    Circle {
        /// Centre, room frame, metres.
        centre: Point2<f64>,
        /// Radius, metres.
        radius: f64,
        /// Walking speed, metres per second.
        speed: f64,
        /// Where on the circle the walker starts, radians.
        start_angle: f64,
        /// Direction of travel.
        clockwise: bool,
    },
    /// Standing still.
    Stand {
        /// Where, room frame, metres.
        at: Point2<f64>,
        /// Facing direction, radians.
        heading: f64,
    },
}

impl Path {
    /// Walking speed, metres per second (0 for `Stand`; non-finite treated as 0).
    pub fn speed(&self) -> f64 {
        let s = match self {
            Path::Line { speed, .. }
            | Path::Polyline { speed, .. }
            | Path::Rectangle { speed, .. }
            | Path::Circle { speed, .. } => *speed,
            Path::Stand { .. } => 0.0,
        };
        if s.is_finite() { s.abs() } else { 0.0 }
    }

    /// Distance walked after `t` seconds of walker time, metres.
    pub fn distance_at(&self, t: f64) -> f64 {
        if t.is_finite() { self.speed() * t } else { 0.0 }
    }

    /// Where the path puts the walker at walker time `t` (before any body sway).
    pub fn position_at(&self, t: f64) -> Point2<f64> {
        let d = self.distance_at(t);
        match self {
            Path::Line { .. } | Path::Polyline { .. } | Path::Rectangle { .. } => self.locate(d).at,
            Path::Circle {
                centre,
                radius,
                start_angle,
                clockwise,
                ..
            } => {
                let swept = if *radius > 0.0 { d / radius } else { 0.0 };
                let angle = start_angle + if *clockwise { -swept } else { swept };
                centre + Vector2::new(angle.cos(), angle.sin()) * *radius
            }
            Path::Stand { at, .. } => *at,
        }
    }

    /// Where a polyline-like path (line, polyline, rectangle) is after walking `d` metres.
    fn locate(&self, d: f64) -> Located {
        let window = HEADING_HALF_WINDOW_S * self.speed();
        match self {
            Path::Line { a, b, .. } => along_polyline(&[*a, *b], false, d, window),
            Path::Polyline { points, closed, .. } => along_polyline(points, *closed, d, window),
            Path::Rectangle {
                min,
                max,
                clockwise,
                ..
            } => {
                let corners = if *clockwise {
                    [
                        *min,
                        Point2::new(min.x, max.y),
                        *max,
                        Point2::new(max.x, min.y),
                    ]
                } else {
                    [
                        *min,
                        Point2::new(max.x, min.y),
                        *max,
                        Point2::new(min.x, max.y),
                    ]
                };
                along_polyline(&corners, true, d, window)
            }
            Path::Circle { .. } | Path::Stand { .. } => Located {
                at: self.position_at(0.0),
                dir: None,
                near_corner: false,
            },
        }
    }

    /// Direction the walker faces at walker time `t`, radians: the direction of
    /// travel (see [`Self::pose_at`]).
    pub fn heading_at(&self, t: f64) -> f64 {
        let (_, forward) = self.pose_at(t);
        forward.y.atan2(forward.x)
    }

    /// Position and unit facing direction at walker time `t`. The direction is
    /// the direction of travel: exact on lines and circles, and on polylines and
    /// rectangles smoothed over ±0.2 s so corners are turned rather than snapped.
    /// At the ends of a back-and-forth path the walker turns on the spot.
    pub fn pose_at(&self, t: f64) -> (Point2<f64>, Vector2<f64>) {
        let fallback = Vector2::new(1.0, 0.0);
        match self {
            Path::Stand { at, heading } => (*at, Vector2::new(heading.cos(), heading.sin())),
            Path::Circle {
                centre,
                radius,
                start_angle,
                clockwise,
                ..
            } => {
                let d = self.distance_at(t);
                let swept = if *radius > 0.0 { d / radius } else { 0.0 };
                let angle = start_angle + if *clockwise { -swept } else { swept };
                let (s, c) = angle.sin_cos();
                let tangent = if *clockwise {
                    Vector2::new(s, -c)
                } else {
                    Vector2::new(-s, c)
                };
                (centre + Vector2::new(c, s) * *radius, tangent)
            }
            Path::Line { .. } | Path::Polyline { .. } | Path::Rectangle { .. } => {
                let located = self.locate(self.distance_at(t));
                let at = located.at;
                if let (false, Some(dir)) = (located.near_corner, located.dir) {
                    return (at, dir);
                }
                // Within the smoothing window of a corner: the direction of the
                // displacement over the window (equal to the edge direction at
                // the window's edges, so the heading is continuous).
                let h = HEADING_HALF_WINDOW_S;
                let ahead = self.position_at(t + h);
                let mut v = ahead - self.position_at(t - h);
                if v.norm_squared() <= 1.0e-12 {
                    // Exactly at a turning point the window is symmetric: look ahead only.
                    v = ahead - at;
                }
                let n = v.norm();
                (at, if n > 1.0e-6 { v / n } else { fallback })
            }
        }
    }

    /// Length of one pass: a loop's perimeter, or one way of a back-and-forth path, metres.
    pub fn length(&self) -> f64 {
        match self {
            Path::Line { a, b, .. } => (b - a).norm(),
            Path::Polyline { points, closed, .. } => polyline_length(points, *closed),
            Path::Rectangle { min, max, .. } => {
                2.0 * ((max.x - min.x).abs() + (max.y - min.y).abs())
            }
            Path::Circle { radius, .. } => TAU * radius.abs(),
            Path::Stand { .. } => 0.0,
        }
    }
}

fn polyline_length(points: &[Point2<f64>], closed: bool) -> f64 {
    let mut l: f64 = points.windows(2).map(|w| (w[1] - w[0]).norm()).sum();
    if closed && points.len() > 1 {
        l += (points[0] - points[points.len() - 1]).norm();
    }
    l
}

/// `x` modulo `period` into [0, period) (cheaper than `rem_euclid`'s fmod; a
/// finite `x` and positive `period` expected).
fn wrap(x: f64, period: f64) -> f64 {
    let r = x - (x / period).floor() * period;
    if r >= period || r < 0.0 { 0.0 } else { r }
}

/// A place on a polyline-like path.
struct Located {
    /// The point on the path.
    at: Point2<f64>,
    /// Unit direction of travel along the current edge (None on a degenerate path).
    dir: Option<Vector2<f64>>,
    /// Whether the point is within the heading-smoothing window of a corner.
    near_corner: bool,
}

/// The point `distance` metres along a polyline, looping or bouncing at the
/// ends; `window_m` is how near a corner counts as near.
fn along_polyline(points: &[Point2<f64>], closed: bool, distance: f64, window_m: f64) -> Located {
    let Some(first) = points.first() else {
        return Located {
            at: Point2::origin(),
            dir: None,
            near_corner: false,
        };
    };
    let total = polyline_length(points, closed);
    if !(total > 0.0 && total.is_finite() && distance.is_finite()) {
        return Located {
            at: *first,
            dir: None,
            near_corner: false,
        };
    }
    let (mut s, backwards) = if closed {
        (wrap(distance, total), false)
    } else {
        // Back and forth: period 2 * total, the second half mirrored.
        let s = wrap(distance, 2.0 * total);
        if s > total {
            (2.0 * total - s, true)
        } else {
            (s, false)
        }
    };
    let n = points.len();
    let edges = if closed { n } else { n - 1 };
    for i in 0..edges {
        let a = points[i];
        let b = points[if i + 1 == n { 0 } else { i + 1 }];
        let l = (b - a).norm();
        if s <= l || i + 1 == edges {
            let f = if l > 0.0 {
                (s / l).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let dir = (l > 0.0).then(|| if backwards { (a - b) / l } else { (b - a) / l });
            // Every vertex of a loop is a corner; a back-and-forth path turns on
            // the spot at its ends, so only its inner vertices are corners.
            let near_start = s < window_m && (closed || i > 0);
            let near_end = l - s < window_m && (closed || i + 1 < edges);
            return Located {
                at: a + (b - a) * f,
                dir,
                near_corner: near_start || near_end,
            };
        }
        s -= l;
    }
    Located {
        at: *first,
        dir: None,
        near_corner: false,
    }
}

/// One simulated person: a torso ellipse facing the walking direction, two
/// arms swinging with the gait, and a little lateral sway, on a scripted path.
#[derive(Clone, Debug, PartialEq)]
pub struct Walker {
    /// The scripted path.
    pub path: Path,
    /// Seconds added to walker time before evaluating the path, so walkers on
    /// the same kind of path can start at different places along it.
    pub path_offset_s: f64,
    /// Full torso width across the walking direction (shoulder to shoulder), metres.
    pub torso_width_m: f64,
    /// Full torso depth along the walking direction (chest to back), metres.
    pub torso_depth_m: f64,
    /// Radius of each arm (a circle beside the torso), metres.
    pub arm_radius_m: f64,
    /// Forward/backward swing amplitude of each arm at walking speed, metres.
    pub arm_swing_m: f64,
    /// Lateral sway amplitude of the torso while walking, metres.
    pub sway_m: f64,
    /// Length of one gait cycle (two steps), metres; arms swing once and the torso
    /// sways once per cycle.
    pub gait_cycle_m: f64,
    /// Seconds after the scenario's people enter ([`super::Scenario::entered_stamp`])
    /// that this walker appears, at its path's start (its walker time 0).
    pub appears_after_s: f64,
    /// Walker time at which this walker leaves (vanishes from the room); infinite = stays.
    pub stays_for_s: f64,
    /// A box held in front of the torso for part of the walk, if any.
    pub carrying: Option<CarriedBox>,
}

/// A rigid box a walker holds in front of the torso at torso height (in the
/// scan plane), both hands at its sides; it turns with the walker.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CarriedBox {
    /// Full width across the walking direction, metres.
    pub width_m: f64,
    /// Full depth along the walking direction, metres.
    pub depth_m: f64,
    /// Distance from the torso centre ahead to the box's centre, metres.
    pub ahead_m: f64,
    /// Walker time at which the box is picked up, seconds.
    pub from_s: f64,
    /// Walker time at which it is put down (vanishes), seconds.
    pub until_s: f64,
}

impl CarriedBox {
    /// Whether the box is carried at walker time `t`.
    pub fn is_carried(&self, t: f64) -> bool {
        t >= self.from_s && t < self.until_s
    }

    /// Distance from the torso centre to the box's farthest corner, metres.
    fn reach_m(&self) -> f64 {
        let ahead = self.ahead_m.abs() + 0.5 * self.depth_m;
        (ahead * ahead + 0.25 * self.width_m * self.width_m).sqrt()
    }
}

/// A walker's body at one instant.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Body {
    /// Torso centre (the ground truth position), room frame, metres.
    pub centre: Point2<f64>,
    /// Facing direction (unit vector, room frame).
    pub forward: Vector2<f64>,
    /// Left and right arm centres, room frame, metres.
    pub arms: [Point2<f64>; 2],
    /// Corners of the carried box (counter-clockwise), if one is carried now.
    pub carried: Option<[Point2<f64>; 4]>,
}

impl Body {
    /// Facing direction, radians.
    pub fn heading(&self) -> f64 {
        self.forward.y.atan2(self.forward.x)
    }
}

impl Walker {
    /// A walker of average build (0.45 m wide, 0.26 m deep torso, 0.045 m arms).
    pub fn new(path: Path) -> Walker {
        Walker {
            path,
            path_offset_s: 0.0,
            torso_width_m: 0.45,
            torso_depth_m: 0.26,
            arm_radius_m: 0.045,
            arm_swing_m: 0.12,
            sway_m: 0.02,
            gait_cycle_m: 1.4,
            appears_after_s: 0.0,
            stays_for_s: f64::INFINITY,
            carrying: None,
        }
    }

    /// Carries `carried` in front of the torso over its walker-time span.
    pub fn with_box(mut self, carried: CarriedBox) -> Walker {
        self.carrying = Some(carried);
        self
    }

    /// Appears `after_s` seconds after the scenario's people enter and stays `for_s` seconds.
    pub fn with_presence(mut self, after_s: f64, for_s: f64) -> Walker {
        self.appears_after_s = after_s;
        self.stays_for_s = for_s;
        self
    }

    /// Whether the walker is in the room at walker time `t`.
    pub fn is_present(&self, t: f64) -> bool {
        t >= 0.0 && t < self.stays_for_s
    }

    /// Sets the torso size (full width across × full depth along), metres.
    pub fn with_torso(mut self, width_m: f64, depth_m: f64) -> Walker {
        self.torso_width_m = width_m;
        self.torso_depth_m = depth_m;
        self
    }

    /// Starts `offset_s` seconds further along the path.
    pub fn with_path_offset(mut self, offset_s: f64) -> Walker {
        self.path_offset_s = offset_s;
        self
    }

    /// Torso centre at walker time `t` (seconds since the walker entered): the
    /// ground truth a localizer should report. Includes the lateral sway.
    pub fn centre_at(&self, t: f64) -> Point2<f64> {
        self.body_at(t).centre
    }

    /// The whole body at walker time `t`.
    pub fn body_at(&self, t: f64) -> Body {
        let tp = t + self.path_offset_s;
        let (on_path, forward) = self.path.pose_at(tp);
        let left = Vector2::new(-forward.y, forward.x);
        let phase = if self.gait_cycle_m > 0.0 {
            TAU * self.path.distance_at(tp) / self.gait_cycle_m
        } else {
            0.0
        };
        let (sway, swing) = if self.path.speed() > 0.0 {
            (self.sway_m * phase.sin(), self.arm_swing_m * phase.sin())
        } else {
            // Standing people are not perfectly still: a slow 5 mm sway (4 s period).
            (0.005 * (PI * 0.5 * tp).sin(), 0.0)
        };
        let centre = on_path + left * sway;
        if let Some(b) = self.carrying.filter(|b| b.is_carried(t)) {
            // Both hands hold the box's sides just ahead of the chest; no swing.
            let side = 0.5 * b.width_m + self.arm_radius_m;
            let ahead = 0.5 * self.torso_depth_m + self.arm_radius_m;
            let (half_w, half_d) = (0.5 * b.width_m, 0.5 * b.depth_m);
            let at = |along: f64, across: f64| centre + forward * along + left * across;
            return Body {
                centre,
                forward,
                arms: [at(ahead, side), at(ahead, -side)],
                carried: Some([
                    at(b.ahead_m - half_d, -half_w),
                    at(b.ahead_m + half_d, -half_w),
                    at(b.ahead_m + half_d, half_w),
                    at(b.ahead_m - half_d, half_w),
                ]),
            };
        }
        let arm_side = 0.5 * self.torso_width_m + self.arm_radius_m + 0.005;
        // The arms hang beside the shoulders and swing forward and back in opposite phase.
        let arms = [
            centre + left * arm_side + forward * swing,
            centre - left * arm_side - forward * swing,
        ];
        Body {
            centre,
            forward,
            arms,
            carried: None,
        }
    }

    /// Radius around the torso centre that contains the whole body, metres.
    pub fn body_radius(&self) -> f64 {
        let side = 0.5 * self.torso_width_m + self.arm_radius_m + 0.005;
        let arm = (side * side + self.arm_swing_m * self.arm_swing_m).sqrt() + self.arm_radius_m;
        let carried = self.carrying.map_or(0.0, |b| {
            let side = 0.5 * b.width_m + self.arm_radius_m;
            let ahead = 0.5 * self.torso_depth_m + self.arm_radius_m;
            b.reach_m()
                .max((side * side + ahead * ahead).sqrt() + self.arm_radius_m)
        });
        arm.max(0.5 * self.torso_depth_m).max(carried)
    }

    /// Upper bound of the torso centre's speed (walking plus sway), metres per second.
    pub fn max_centre_speed(&self) -> f64 {
        let v = self.path.speed();
        let sway_rate = if self.gait_cycle_m > 0.0 {
            TAU * self.sway_m.abs() / self.gait_cycle_m
        } else {
            0.0
        };
        // The standing sway: 5 mm at a quarter of a turn per second.
        v * (1.0 + sway_rate) + 0.005 * PI * 0.5
    }

    /// The body at walker time `t` as obstacles (torso ellipse, the two arms, then any carried box).
    pub fn obstacles_at(&self, t: f64) -> Vec<Obstacle> {
        let b = self.body_at(t);
        let mut out = vec![
            Obstacle::Ellipse {
                centre: b.centre,
                radius_along: 0.5 * self.torso_depth_m,
                radius_across: 0.5 * self.torso_width_m,
                heading: b.heading(),
            },
            Obstacle::Circle {
                centre: b.arms[0],
                radius: self.arm_radius_m,
            },
            Obstacle::Circle {
                centre: b.arms[1],
                radius: self.arm_radius_m,
            },
        ];
        if let Some(corners) = b.carried {
            out.push(Obstacle::Polygon(corners.to_vec()));
        }
        out
    }

    /// The body at walker time `t` as primitive shapes (no allocation): torso,
    /// arms, then the carried box's four sides if one is carried.
    pub(crate) fn shapes_at(&self, t: f64) -> BodyShapes {
        let b = self.body_at(t);
        let body = [
            Shape::ellipse_facing(
                b.centre,
                0.5 * self.torso_depth_m,
                0.5 * self.torso_width_m,
                b.forward,
            ),
            Shape::Circle {
                centre: b.arms[0],
                radius: self.arm_radius_m,
            },
            Shape::Circle {
                centre: b.arms[1],
                radius: self.arm_radius_m,
            },
        ];
        let mut shapes = [body[0]; 7];
        shapes[..3].copy_from_slice(&body);
        let mut len = 3;
        if let Some(c) = b.carried {
            for k in 0..4 {
                shapes[len] = Shape::Segment {
                    a: c[k],
                    b: c[(k + 1) % 4],
                };
                len += 1;
            }
        }
        BodyShapes { shapes, len }
    }
}

/// A body's primitive shapes at one instant (at most torso, two arms and a box's four sides).
pub(crate) struct BodyShapes {
    /// The shapes; only the first `len` are used.
    shapes: [Shape; 7],
    /// How many are used.
    len: usize,
}

impl BodyShapes {
    /// The shapes in use.
    pub(crate) fn as_slice(&self) -> &[Shape] {
        &self.shapes[..self.len]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: Point2<f64>, b: Point2<f64>, tol: f64) -> bool {
        (a - b).norm() < tol
    }

    #[test]
    fn line_goes_back_and_forth_at_its_speed() {
        let path = Path::Line {
            a: Point2::new(1.0, 2.0),
            b: Point2::new(4.0, 2.0),
            speed: 1.0,
        };
        assert!(close(path.position_at(0.0), Point2::new(1.0, 2.0), 1e-12));
        assert!(close(path.position_at(1.5), Point2::new(2.5, 2.0), 1e-12));
        assert!(close(path.position_at(3.0), Point2::new(4.0, 2.0), 1e-12));
        assert!(close(path.position_at(4.0), Point2::new(3.0, 2.0), 1e-12));
        assert!(close(path.position_at(6.0), Point2::new(1.0, 2.0), 1e-12));
        assert!(path.heading_at(1.0).abs() < 1e-9);
        assert!((path.heading_at(4.5).abs() - PI).abs() < 1e-9);
        assert!(close(
            path.position_at(f64::NAN),
            Point2::new(1.0, 2.0),
            1e-12
        ));
    }

    #[test]
    fn rectangle_and_circle_loop() {
        let rect = Path::Rectangle {
            min: Point2::new(1.0, 1.0),
            max: Point2::new(3.0, 2.0),
            speed: 0.5,
            clockwise: false,
        };
        assert!((rect.length() - 6.0).abs() < 1e-12);
        assert!(close(rect.position_at(4.0), Point2::new(3.0, 1.0), 1e-12));
        assert!(close(rect.position_at(5.0), Point2::new(3.0, 1.5), 1e-12));
        assert!(close(rect.position_at(12.0), Point2::new(1.0, 1.0), 1e-12));
        // Heading turns smoothly through the corner: halfway (45°) right at it.
        assert!((rect.heading_at(4.0) - PI / 4.0).abs() < 1e-9);
        let circle = Path::Circle {
            centre: Point2::new(3.0, 2.0),
            radius: 1.0,
            speed: 1.0,
            start_angle: 0.0,
            clockwise: false,
        };
        assert!(close(
            circle.position_at(PI / 2.0),
            Point2::new(3.0, 3.0),
            1e-12
        ));
        assert!(close(circle.position_at(TAU), Point2::new(4.0, 2.0), 1e-12));
        assert!((circle.heading_at(0.0) - PI / 2.0).abs() < 1e-9);
        let clockwise = Path::Circle {
            centre: Point2::new(3.0, 2.0),
            radius: 1.0,
            speed: 1.0,
            start_angle: 0.0,
            clockwise: true,
        };
        assert!(close(
            clockwise.position_at(PI / 2.0),
            Point2::new(3.0, 1.0),
            1e-12
        ));
        assert!((clockwise.heading_at(0.0) + PI / 2.0).abs() < 1e-9);
    }

    #[test]
    fn walker_truth_follows_its_path_within_the_sway() {
        let path = Path::Circle {
            centre: Point2::new(3.0, 2.0),
            radius: 1.2,
            speed: 0.9,
            start_angle: 0.0,
            clockwise: true,
        };
        let w = Walker::new(path.clone());
        let mut max_off: f64 = 0.0;
        for k in 0..400 {
            let t = k as f64 * 0.05;
            let c = w.centre_at(t);
            let off = (c - path.position_at(t)).norm();
            max_off = max_off.max(off);
            // The torso stays on the circle within the sway.
            assert!(((c - Point2::new(3.0, 2.0)).norm() - 1.2).abs() <= w.sway_m + 1e-3);
        }
        assert!(max_off <= w.sway_m + 1e-9);
        assert!(max_off > 0.5 * w.sway_m, "the torso sways");
    }

    #[test]
    fn arms_swing_beside_the_torso() {
        let w = Walker::new(Path::Line {
            a: Point2::new(1.0, 2.0),
            b: Point2::new(5.0, 2.0),
            speed: 1.0,
        });
        let b0 = w.body_at(0.35); // a quarter gait cycle in: full swing
        let lateral = 0.5 * w.torso_width_m + w.arm_radius_m + 0.005;
        for arm in b0.arms {
            assert!(((arm.y - b0.centre.y).abs() - lateral).abs() < 1e-9);
            assert!(((arm.x - b0.centre.x).abs() - w.arm_swing_m).abs() < 1e-6);
        }
        // Opposite phase: one forward, one back.
        assert!((b0.arms[0].x - b0.centre.x) * (b0.arms[1].x - b0.centre.x) < 0.0);
        for k in 0..100 {
            let b = w.body_at(k as f64 * 0.07);
            for arm in b.arms {
                assert!((arm - b.centre).norm() + w.arm_radius_m <= w.body_radius() + 1e-9);
            }
        }
    }

    #[test]
    fn heading_turns_corners_smoothly() {
        let paths = [
            Path::Rectangle {
                min: Point2::new(1.0, 1.0),
                max: Point2::new(3.0, 2.0),
                speed: 1.0,
                clockwise: true,
            },
            Path::Polyline {
                points: vec![
                    Point2::new(1.0, 1.0),
                    Point2::new(3.0, 1.0),
                    Point2::new(3.0, 3.0),
                ],
                closed: false,
                speed: 1.2,
            },
        ];
        for path in paths {
            let dt = 0.01;
            let mut turned = 0.0;
            for k in 0..2000 {
                let t = k as f64 * dt;
                let dh = (path.heading_at(t + dt) - path.heading_at(t) + PI).rem_euclid(TAU) - PI;
                // A back-and-forth path turns around on the spot at its ends.
                if dh.abs() > PI - 1e-6 {
                    continue;
                }
                // 90° over the 0.4 s window is at most ~4 rad/s.
                assert!(dh.abs() < 0.06, "{path:?} jumps {dh} at {t}");
                turned += dh.abs();
            }
            assert!(turned > 1.0, "{path:?} turns");
            // Away from corners the heading is the edge direction.
            let (_, dir) = path.pose_at(0.5);
            assert!(
                (dir - Vector2::new(1.0, 0.0)).norm() < 1e-9
                    || (dir - Vector2::new(0.0, 1.0)).norm() < 1e-9
            );
        }
    }

    #[test]
    fn centre_speed_stays_under_its_bound() {
        let mut swaying = Walker::new(Path::Rectangle {
            min: Point2::new(1.0, 1.0),
            max: Point2::new(3.0, 2.0),
            speed: 1.3,
            clockwise: true,
        });
        swaying.sway_m = 0.2;
        let standing = Walker::new(Path::Stand {
            at: Point2::new(2.0, 2.0),
            heading: 0.0,
        });
        for w in [swaying, standing] {
            let dt = 1e-3;
            let mut fastest: f64 = 0.0;
            for k in 0..20_000 {
                let t = k as f64 * dt;
                fastest = fastest.max((w.centre_at(t + dt) - w.centre_at(t)).norm() / dt);
            }
            assert!(
                fastest <= w.max_centre_speed(),
                "{fastest} > {}",
                w.max_centre_speed()
            );
            assert!(fastest > 0.5 * w.max_centre_speed());
        }
    }

    #[test]
    fn standing_walker_stays_put() {
        let w = Walker::new(Path::Stand {
            at: Point2::new(2.0, 2.0),
            heading: 0.5,
        });
        for k in 0..100 {
            let c = w.centre_at(k as f64 * 0.15);
            assert!((c - Point2::new(2.0, 2.0)).norm() <= 0.0051);
        }
        assert!((w.body_at(3.0).heading() - 0.5).abs() < 1e-12);
    }
}
