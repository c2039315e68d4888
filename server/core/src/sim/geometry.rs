//! Static and moving shapes of the simulated world and analytic ray intersections.
//!
//! Every intersection is closed-form (ray vs segment, circle, ellipse); there is
//! no grid, so a beam costs a few dozen flops per shape it is tested against.

use nalgebra::{Point2, Vector2};

/// Rays start this far beyond their origin, metres, so a sensor standing on a
/// surface does not see itself.
const MIN_HIT_DISTANCE: f64 = 1.0e-6;

/// Where a ray first meets a shape.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    /// Distance from the ray origin along the (unit) ray direction, metres.
    pub range: f64,
    /// |cos| of the angle between the ray and the surface normal: 1 = head-on, 0 = grazing.
    pub cos_incidence: f64,
}

/// A shape in the room frame. Static furniture and walls use segments,
/// circles and polygons; people are ellipses (torso) and circles (arms).
#[derive(Clone, Debug, PartialEq)]
pub enum Obstacle {
    /// A thin straight surface from `a` to `b`.
    Segment {
        /// One end, room frame, metres.
        a: Point2<f64>,
        /// The other end, room frame, metres.
        b: Point2<f64>,
    },
    /// A solid disc: a pillar, an arm, a calibration rod.
    Circle {
        /// Centre in the room frame, metres.
        centre: Point2<f64>,
        /// Radius, metres.
        radius: f64,
    },
    /// A closed polygon through the vertices in order (the last joins the first).
    Polygon(Vec<Point2<f64>>),
    /// A solid ellipse, e.g. a torso.
    Ellipse {
        /// Centre in the room frame, metres.
        centre: Point2<f64>,
        /// Semi-axis along the ellipse's own x axis (which points at `heading`), metres.
        radius_along: f64,
        /// Semi-axis across, along the ellipse's own y axis, metres.
        radius_across: f64,
        /// Direction of the ellipse's own x axis in the room frame, radians.
        heading: f64,
    },
}

impl Obstacle {
    /// The first hit of the ray `origin + t * dir` (`dir` a unit vector) with this obstacle, if any.
    pub fn intersect(&self, origin: &Point2<f64>, dir: &Vector2<f64>) -> Option<Hit> {
        match self {
            Obstacle::Segment { a, b } => ray_segment(origin, dir, a, b),
            Obstacle::Circle { centre, radius } => ray_circle(origin, dir, centre, *radius),
            Obstacle::Polygon(vertices) => {
                let n = vertices.len();
                let mut best: Option<Hit> = None;
                for i in 0..n {
                    let a = &vertices[i];
                    let b = &vertices[(i + 1) % n];
                    best = nearer(best, ray_segment(origin, dir, a, b));
                }
                best
            }
            Obstacle::Ellipse {
                centre,
                radius_along,
                radius_across,
                heading,
            } => Shape::ellipse(*centre, *radius_along, *radius_across, *heading)
                .intersect(origin, dir),
        }
    }

    /// Appends this obstacle as primitive shapes (a polygon becomes its edges).
    pub(crate) fn push_shapes(&self, out: &mut Vec<Shape>) {
        match self {
            Obstacle::Segment { a, b } => out.push(Shape::Segment { a: *a, b: *b }),
            Obstacle::Circle { centre, radius } => out.push(Shape::Circle {
                centre: *centre,
                radius: *radius,
            }),
            Obstacle::Polygon(vertices) => {
                let n = vertices.len();
                for i in 0..n {
                    out.push(Shape::Segment {
                        a: vertices[i],
                        b: vertices[(i + 1) % n],
                    });
                }
            }
            Obstacle::Ellipse {
                centre,
                radius_along,
                radius_across,
                heading,
            } => out.push(Shape::ellipse(
                *centre,
                *radius_along,
                *radius_across,
                *heading,
            )),
        }
    }
}

/// A primitive shape with everything precomputed that a ray test needs (`Copy`, no allocation).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum Shape {
    /// A straight surface.
    Segment {
        /// One end, room frame.
        a: Point2<f64>,
        /// The other end, room frame.
        b: Point2<f64>,
    },
    /// A solid disc.
    Circle {
        /// Centre, room frame.
        centre: Point2<f64>,
        /// Radius, metres.
        radius: f64,
    },
    /// A solid ellipse, stored as the inverse of its semi-axes and its axis direction.
    Ellipse {
        /// Centre, room frame.
        centre: Point2<f64>,
        /// 1 / semi-axis along the ellipse's own x axis, 1/metres.
        inv_radius_along: f64,
        /// 1 / semi-axis across, 1/metres.
        inv_radius_across: f64,
        /// Room-frame x component of the ellipse's own x axis.
        cos_heading: f64,
        /// Room-frame y component of the ellipse's own x axis.
        sin_heading: f64,
    },
}

impl Shape {
    /// An ellipse; non-positive or non-finite semi-axes make a shape no ray hits.
    pub(crate) fn ellipse(
        centre: Point2<f64>,
        radius_along: f64,
        radius_across: f64,
        heading: f64,
    ) -> Shape {
        let (sin_heading, cos_heading) = heading.sin_cos();
        Shape::Ellipse {
            centre,
            inv_radius_along: radius_along.recip(),
            inv_radius_across: radius_across.recip(),
            cos_heading,
            sin_heading,
        }
    }

    /// An ellipse whose own x axis points along the unit vector `forward`.
    pub(crate) fn ellipse_facing(
        centre: Point2<f64>,
        radius_along: f64,
        radius_across: f64,
        forward: Vector2<f64>,
    ) -> Shape {
        Shape::Ellipse {
            centre,
            inv_radius_along: radius_along.recip(),
            inv_radius_across: radius_across.recip(),
            cos_heading: forward.x,
            sin_heading: forward.y,
        }
    }

    pub(crate) fn intersect(&self, origin: &Point2<f64>, dir: &Vector2<f64>) -> Option<Hit> {
        match self {
            Shape::Segment { a, b } => ray_segment(origin, dir, a, b),
            Shape::Circle { centre, radius } => ray_circle(origin, dir, centre, *radius),
            Shape::Ellipse {
                centre,
                inv_radius_along,
                inv_radius_across,
                cos_heading,
                sin_heading,
            } => {
                // Into the ellipse's own frame, then scale it to the unit circle;
                // the ray parameter t is unchanged by this linear map.
                let f = origin - centre;
                let (c, s) = (*cos_heading, *sin_heading);
                let p = Vector2::new(c * f.x + s * f.y, -s * f.x + c * f.y);
                let v = Vector2::new(c * dir.x + s * dir.y, -s * dir.x + c * dir.y);
                let ps = Vector2::new(p.x * inv_radius_along, p.y * inv_radius_across);
                let vs = Vector2::new(v.x * inv_radius_along, v.y * inv_radius_across);
                let qa = vs.norm_squared();
                let qb = ps.dot(&vs);
                let qc = ps.norm_squared() - 1.0;
                let t = smallest_root(qa, qb, qc)?;
                let hit = p + v * t;
                // Gradient of x²/a² + y²/b² is the outward normal.
                let normal = Vector2::new(
                    hit.x * inv_radius_along * inv_radius_along,
                    hit.y * inv_radius_across * inv_radius_across,
                );
                Some(Hit {
                    range: t,
                    cos_incidence: cos_between(&v, &normal),
                })
            }
        }
    }

    /// Whether the shape's bounding extent is finite (a corrupt shape is skipped).
    pub(crate) fn is_finite(&self) -> bool {
        match self {
            Shape::Segment { a, b } => a
                .coords
                .iter()
                .chain(b.coords.iter())
                .all(|v| v.is_finite()),
            Shape::Circle { centre, radius } => {
                centre.coords.iter().all(|v| v.is_finite()) && radius.is_finite()
            }
            Shape::Ellipse {
                centre,
                inv_radius_along,
                inv_radius_across,
                cos_heading,
                sin_heading,
            } => {
                centre.coords.iter().all(|v| v.is_finite())
                    && inv_radius_along.is_finite()
                    && inv_radius_across.is_finite()
                    && cos_heading.is_finite()
                    && sin_heading.is_finite()
            }
        }
    }
}

/// The nearer of two optional hits.
pub(crate) fn nearer(a: Option<Hit>, b: Option<Hit>) -> Option<Hit> {
    match (a, b) {
        (Some(x), Some(y)) => Some(if y.range < x.range { y } else { x }),
        (x, None) => x,
        (None, y) => y,
    }
}

/// |cos| of the angle between two vectors; 0 when either is degenerate.
fn cos_between(u: &Vector2<f64>, v: &Vector2<f64>) -> f64 {
    let d = u.norm() * v.norm();
    if d > 0.0 && d.is_finite() {
        (u.dot(v) / d).abs().min(1.0)
    } else {
        0.0
    }
}

/// Smallest root t > MIN_HIT_DISTANCE of qa t² + 2 qb t + qc = 0.
fn smallest_root(qa: f64, qb: f64, qc: f64) -> Option<f64> {
    if qa.is_nan() || qa <= 0.0 {
        return None;
    }
    let disc = qb * qb - qa * qc;
    if disc.is_nan() || disc < 0.0 {
        return None;
    }
    let sq = disc.sqrt();
    let t1 = (-qb - sq) / qa;
    if t1 > MIN_HIT_DISTANCE {
        return Some(t1);
    }
    // The origin is inside the shape: the ray sees its inside surface.
    let t2 = (-qb + sq) / qa;
    (t2 > MIN_HIT_DISTANCE).then_some(t2)
}

/// First hit of the ray `origin + t * dir` with the segment `a`–`b`.
pub fn ray_segment(
    origin: &Point2<f64>,
    dir: &Vector2<f64>,
    a: &Point2<f64>,
    b: &Point2<f64>,
) -> Option<Hit> {
    let e = b - a;
    let denom = dir.perp(&e);
    if denom == 0.0 || !denom.is_finite() {
        // Parallel (or degenerate): a beam along a surface does not return.
        return None;
    }
    let w = a - origin;
    let t = w.perp(&e) / denom;
    let s = w.perp(dir) / denom;
    if t > MIN_HIT_DISTANCE && (0.0..=1.0).contains(&s) {
        Some(Hit {
            range: t,
            cos_incidence: (denom.abs() / e.norm()).min(1.0),
        })
    } else {
        None
    }
}

/// First hit of the ray `origin + t * dir` with the disc at `centre` of `radius`.
pub fn ray_circle(
    origin: &Point2<f64>,
    dir: &Vector2<f64>,
    centre: &Point2<f64>,
    radius: f64,
) -> Option<Hit> {
    if radius.is_nan() || radius <= 0.0 {
        return None;
    }
    let f = origin - centre;
    let t = smallest_root(
        dir.norm_squared(),
        f.dot(dir),
        f.norm_squared() - radius * radius,
    )?;
    let normal = f + dir * t;
    Some(Hit {
        range: t,
        cos_incidence: cos_between(dir, &normal),
    })
}

/// First hit of the ray with a solid ellipse (see [`Obstacle::Ellipse`] for the parameters).
pub fn ray_ellipse(
    origin: &Point2<f64>,
    dir: &Vector2<f64>,
    centre: &Point2<f64>,
    radius_along: f64,
    radius_across: f64,
    heading: f64,
) -> Option<Hit> {
    if !(radius_along > 0.0 && radius_across > 0.0) {
        return None;
    }
    Shape::ellipse(*centre, radius_along, radius_across, heading).intersect(origin, dir)
}

/// The static part of the world: a closed rectangular room and its furniture.
#[derive(Clone, Debug, PartialEq)]
pub struct Room {
    /// Inside extent along x, metres; the walls are x = 0 and x = `width_m`.
    pub width_m: f64,
    /// Inside extent along y, metres; the walls are y = 0 and y = `depth_m`.
    pub depth_m: f64,
    /// Furniture and any other static shapes inside the walls (the walls are implicit).
    pub obstacles: Vec<Obstacle>,
}

impl Room {
    /// The localization paper's 6.8 × 5.2 m room, furnished like an office. The
    /// furniture reaches above the 0.95 m scan plane, so the beams see it:
    /// - a cabinet against the far wall (x 0.6–1.5, y 4.75–5.2),
    /// - a tall table box (x 4.6–5.8, y 3.6–4.3),
    /// - a square pillar (0.35 m, centred at (5.6, 2.2)).
    ///
    /// People walk in the free middle (about x 0.8–5.1, y 0.7–3.4, and up to y 4.3
    /// left of x 4.2).
    pub fn paper_room() -> Room {
        let rect = |x0: f64, y0: f64, x1: f64, y1: f64| {
            Obstacle::Polygon(vec![
                Point2::new(x0, y0),
                Point2::new(x1, y0),
                Point2::new(x1, y1),
                Point2::new(x0, y1),
            ])
        };
        Room {
            width_m: 6.8,
            depth_m: 5.2,
            obstacles: vec![
                rect(0.6, 4.75, 1.5, 5.2),
                rect(4.6, 3.6, 5.8, 4.3),
                rect(5.425, 2.025, 5.775, 2.375),
            ],
        }
    }

    /// An empty room of the given inside size (walls only).
    pub fn empty(width_m: f64, depth_m: f64) -> Room {
        Room {
            width_m,
            depth_m,
            obstacles: Vec::new(),
        }
    }

    /// The four walls as segments, counter-clockwise from the origin corner.
    pub fn outer_walls(&self) -> Vec<(Point2<f64>, Point2<f64>)> {
        let (w, d) = (self.width_m, self.depth_m);
        let c = [
            Point2::new(0.0, 0.0),
            Point2::new(w, 0.0),
            Point2::new(w, d),
            Point2::new(0.0, d),
        ];
        (0..4).map(|i| (c[i], c[(i + 1) % 4])).collect()
    }

    /// Ground-truth straight surfaces for map tests: the four walls, then every
    /// straight furniture face (segments and polygon edges) that does not lie on
    /// a wall (a cabinet's back against the wall is not a separate surface).
    /// Curved shapes (circles, ellipses) have no straight surfaces.
    pub fn wall_segments(&self) -> Vec<(Point2<f64>, Point2<f64>)> {
        let mut out = self.outer_walls();
        let on_wall = |a: &Point2<f64>, b: &Point2<f64>| {
            const TOL: f64 = 1.0e-3;
            let same = |u: f64, v: f64, w: f64| (u - w).abs() < TOL && (v - w).abs() < TOL;
            same(a.x, b.x, 0.0)
                || same(a.x, b.x, self.width_m)
                || same(a.y, b.y, 0.0)
                || same(a.y, b.y, self.depth_m)
        };
        let mut shapes = Vec::new();
        for o in &self.obstacles {
            if matches!(o, Obstacle::Segment { .. } | Obstacle::Polygon(_)) {
                o.push_shapes(&mut shapes);
            }
        }
        for s in shapes {
            if let Shape::Segment { a, b } = s
                && !on_wall(&a, &b)
                && (b - a).norm() > 0.0
            {
                out.push((a, b));
            }
        }
        out
    }

    /// Walls and furniture as primitive shapes (non-finite shapes dropped).
    pub(crate) fn shapes(&self) -> Vec<Shape> {
        let mut out: Vec<Shape> = self
            .outer_walls()
            .into_iter()
            .map(|(a, b)| Shape::Segment { a, b })
            .collect();
        for o in &self.obstacles {
            o.push_shapes(&mut out);
        }
        out.retain(Shape::is_finite);
        out
    }

    /// Whether a point is inside the walls and outside every piece of furniture.
    pub fn is_free(&self, p: &Point2<f64>) -> bool {
        if !(p.x > 0.0 && p.x < self.width_m && p.y > 0.0 && p.y < self.depth_m) {
            return false;
        }
        self.obstacles.iter().all(|o| match o {
            Obstacle::Segment { .. } => true,
            Obstacle::Circle { centre, radius } => (p - centre).norm() > *radius,
            Obstacle::Polygon(v) => !point_in_polygon(p, v),
            Obstacle::Ellipse {
                centre,
                radius_along,
                radius_across,
                heading,
            } => {
                let f = p - centre;
                let (s, c) = heading.sin_cos();
                let x = (c * f.x + s * f.y) / radius_along;
                let y = (-s * f.x + c * f.y) / radius_across;
                x * x + y * y > 1.0
            }
        })
    }

    /// Distance from a point to the nearest wall or furniture surface, metres
    /// (used to check that scripted paths keep people clear of furniture).
    pub fn clearance(&self, p: &Point2<f64>) -> f64 {
        self.shapes()
            .iter()
            .map(|s| match s {
                Shape::Segment { a, b } => distance_to_segment(p, a, b),
                Shape::Circle { centre, radius } => ((p - centre).norm() - radius).abs(),
                // Rough bound for ellipses: distance to the centre minus the larger semi-axis.
                Shape::Ellipse {
                    centre,
                    inv_radius_along,
                    inv_radius_across,
                    ..
                } => ((p - centre).norm()
                    - inv_radius_along.recip().max(inv_radius_across.recip()))
                .max(0.0),
            })
            .fold(f64::INFINITY, f64::min)
    }
}

/// Distance from `p` to the segment `a`–`b`, metres.
pub fn distance_to_segment(p: &Point2<f64>, a: &Point2<f64>, b: &Point2<f64>) -> f64 {
    let e = b - a;
    let l2 = e.norm_squared();
    if l2.is_nan() || l2 <= 0.0 {
        return (p - a).norm();
    }
    let s = ((p - a).dot(&e) / l2).clamp(0.0, 1.0);
    (p - (a + e * s)).norm()
}

/// Even-odd test of a point against a closed polygon.
fn point_in_polygon(p: &Point2<f64>, v: &[Point2<f64>]) -> bool {
    let n = v.len();
    let mut inside = false;
    for i in 0..n {
        let (a, b) = (v[i], v[(i + 1) % n]);
        if (a.y > p.y) != (b.y > p.y) {
            let x = a.x + (p.y - a.y) / (b.y - a.y) * (b.x - a.x);
            if p.x < x {
                inside = !inside;
            }
        }
    }
    inside
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::{FRAC_PI_2, FRAC_PI_4};

    fn unit(angle: f64) -> Vector2<f64> {
        Vector2::new(angle.cos(), angle.sin())
    }

    #[test]
    fn ray_hits_segment_at_the_right_range_and_incidence() {
        let o = Point2::new(0.0, 0.0);
        let a = Point2::new(2.0, -3.0);
        let b = Point2::new(2.0, 3.0);
        let hit = ray_segment(&o, &unit(0.0), &a, &b).unwrap();
        assert!((hit.range - 2.0).abs() < 1e-12);
        assert!((hit.cos_incidence - 1.0).abs() < 1e-12);
        let hit = ray_segment(&o, &unit(FRAC_PI_4), &a, &b).unwrap();
        assert!((hit.range - 2.0 * 2f64.sqrt()).abs() < 1e-12);
        assert!((hit.cos_incidence - FRAC_PI_4.cos()).abs() < 1e-12);
        // Misses: beyond the end (y = 2 tan 1.0 > 3), behind the origin, parallel.
        assert!(ray_segment(&o, &unit(1.0), &a, &b).is_none());
        assert!(ray_segment(&o, &unit(std::f64::consts::PI), &a, &b).is_none());
        assert!(ray_segment(&o, &unit(FRAC_PI_2), &a, &b).is_none());
    }

    #[test]
    fn ray_hits_circle_front_surface() {
        let o = Point2::new(0.0, 0.0);
        let c = Point2::new(3.0, 0.0);
        let hit = ray_circle(&o, &unit(0.0), &c, 0.5).unwrap();
        assert!((hit.range - 2.5).abs() < 1e-12);
        assert!((hit.cos_incidence - 1.0).abs() < 1e-12);
        // Tangent ray at angle asin(0.5/3) just touches; a little wider misses.
        let tangent = (0.5f64 / 3.0).asin();
        assert!(ray_circle(&o, &unit(tangent + 1e-6), &c, 0.5).is_none());
        let near_tangent = ray_circle(&o, &unit(tangent - 1e-4), &c, 0.5).unwrap();
        assert!(near_tangent.cos_incidence < 0.05);
        assert!(ray_circle(&o, &unit(std::f64::consts::PI), &c, 0.5).is_none());
        // From inside, the ray sees the inner surface.
        let inside = ray_circle(&c, &unit(0.3), &c, 0.5).unwrap();
        assert!((inside.range - 0.5).abs() < 1e-12);
        assert!(ray_circle(&o, &unit(0.0), &c, f64::NAN).is_none());
    }

    #[test]
    fn ray_hits_rotated_ellipse() {
        let o = Point2::new(0.0, 0.0);
        let c = Point2::new(4.0, 0.0);
        // Along-axis 0.13 pointing at +y, across 0.23 along x: the ray along +x meets the across side.
        let hit = ray_ellipse(&o, &unit(0.0), &c, 0.13, 0.23, FRAC_PI_2).unwrap();
        assert!((hit.range - (4.0 - 0.23)).abs() < 1e-12);
        assert!((hit.cos_incidence - 1.0).abs() < 1e-9);
        let hit = ray_ellipse(&o, &unit(0.0), &c, 0.13, 0.23, 0.0).unwrap();
        assert!((hit.range - (4.0 - 0.13)).abs() < 1e-12);
        // An offset ray at y = 0.1 through an axis-aligned ellipse: x = 4 - a sqrt(1 - (y/b)²).
        let o2 = Point2::new(0.0, 0.1);
        let hit = ray_ellipse(&o2, &unit(0.0), &c, 0.13, 0.23, 0.0).unwrap();
        let expect = 4.0 - 0.13 * (1.0 - (0.1f64 / 0.23).powi(2)).sqrt();
        assert!((hit.range - expect).abs() < 1e-12);
        assert!(hit.cos_incidence < 1.0 && hit.cos_incidence > 0.0);
        // Agrees with the polygon-free obstacle path and misses when off to the side.
        let e = Obstacle::Ellipse {
            centre: c,
            radius_along: 0.13,
            radius_across: 0.23,
            heading: 0.0,
        };
        assert_eq!(e.intersect(&o2, &unit(0.0)), Some(hit));
        assert!(ray_ellipse(&Point2::new(0.0, 0.3), &unit(0.0), &c, 0.13, 0.23, 0.0).is_none());
        assert!(ray_ellipse(&o, &unit(0.0), &c, 0.0, 0.23, 0.0).is_none());
    }

    #[test]
    fn polygon_returns_nearest_edge() {
        let square = Obstacle::Polygon(vec![
            Point2::new(1.0, -0.5),
            Point2::new(2.0, -0.5),
            Point2::new(2.0, 0.5),
            Point2::new(1.0, 0.5),
        ]);
        let hit = square
            .intersect(&Point2::new(0.0, 0.0), &unit(0.0))
            .unwrap();
        assert!((hit.range - 1.0).abs() < 1e-12);
        let back = square.intersect(&Point2::new(3.0, 0.0), &unit(std::f64::consts::PI));
        assert!((back.unwrap().range - 1.0).abs() < 1e-12);
    }

    #[test]
    fn paper_room_surfaces_and_free_space() {
        let room = Room::paper_room();
        let walls = room.wall_segments();
        // 4 walls + cabinet (3 faces off the wall) + table box (4) + pillar (4).
        assert_eq!(walls.len(), 4 + 3 + 4 + 4);
        assert!(room.is_free(&Point2::new(3.0, 2.0)));
        assert!(!room.is_free(&Point2::new(5.6, 2.2)));
        assert!(!room.is_free(&Point2::new(1.0, 5.0)));
        assert!(!room.is_free(&Point2::new(-0.1, 2.0)));
        assert!(!room.is_free(&Point2::new(f64::NAN, 2.0)));
        assert!((room.clearance(&Point2::new(3.0, 0.5)) - 0.5).abs() < 1e-12);
    }
}
