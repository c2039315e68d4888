//! Zones and counting lines: what people who run a room ask of the tracks.
//!
//! This module owns the definitions ([`ZoneDefinition`]: a simple polygon or a
//! directed counting line in the room frame, metres), their validation (every
//! problem named by a JSON pointer into the definition, so the API can answer
//! 422 with pointers), and, in [`evaluator`], the pure, scan-time evaluation of
//! the pipeline's frames against them: occupancy and the ids inside per frame,
//! `enter`/`exit` with dwell, `crossing` of lines with a direction, `loitering`
//! and `over_capacity` events. Nothing here reads a clock: results depend only
//! on the frames and their stamps, so a replayed recording gives the same
//! events with the same ids.

pub mod evaluator;
#[cfg(test)]
mod tests;

use nalgebra::Point2;
use serde::{Deserialize, Serialize};

use crate::sim::geometry::distance_to_segment;

pub use evaluator::{
    Direction, EnterCause, EventKind, ExitCause, ZoneCount, ZoneEvaluator, ZoneEvent, ZoneFrame,
    ZoneSettings,
};

/// Most vertices a polygon may have (validation is quadratic in them).
pub const MAX_POINTS: usize = 256;
/// Longest zone name, characters.
pub const MAX_NAME_CHARS: usize = 100;
/// Largest coordinate magnitude accepted, metres (far beyond any room).
pub const MAX_COORDINATE_M: f64 = 10_000.0;
/// Longest loitering threshold, seconds (a week).
pub const MAX_LOITERING_S: f64 = 7.0 * 24.0 * 3600.0;
/// Largest capacity accepted, people.
pub const MAX_CAPACITY: u32 = 1_000_000;
/// Shortest counting line and shortest polygon edge, metres.
pub const MIN_LENGTH_M: f64 = 0.01;

/// What a zone is: an area people are in, or a line people cross.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum ZoneKind {
    /// A simple polygon (vertices in order, either orientation, closed implicitly).
    Polygon,
    /// A directed counting line from `points[0]` to `points[1]`; "in" is its
    /// left side walking from the first point to the second.
    Line,
}

/// One zone or counting line of a room, as the service stores it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ZoneDefinition {
    /// Id of the zone, stable across its versions (given by the service).
    pub id: u64,
    /// Human name, 1 to 100 characters.
    pub name: String,
    /// Polygon or line.
    pub kind: ZoneKind,
    /// Vertices `[x, y]` in the room frame, metres: at least 3 for a polygon,
    /// exactly 2 (from, to) for a line.
    pub points: Vec<[f64; 2]>,
    /// Most people the area should hold; more raise `over_capacity` (polygons only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub capacity: Option<u32>,
    /// A visit longer than this raises `loitering`, seconds (polygons only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub loitering_s: Option<f64>,
}

/// A problem with a definition: where (a JSON pointer relative to the
/// definition, e.g. `/points/2/0`) and what.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{pointer}: {detail}")]
pub struct DefinitionError {
    /// JSON pointer to the offending value within the definition.
    pub pointer: String,
    /// What is wrong with it.
    pub detail: String,
}

fn problem(
    errors: &mut Vec<DefinitionError>,
    pointer: impl Into<String>,
    detail: impl Into<String>,
) {
    errors.push(DefinitionError {
        pointer: pointer.into(),
        detail: detail.into(),
    });
}

impl ZoneDefinition {
    /// Checks every field; returns all problems at once.
    pub fn validate(&self) -> Result<(), Vec<DefinitionError>> {
        let mut errors = Vec::new();
        let name_chars = self.name.chars().count();
        if self.name.trim().is_empty() || name_chars > MAX_NAME_CHARS {
            problem(
                &mut errors,
                "/name",
                format!("must be 1 to {MAX_NAME_CHARS} characters, not blank"),
            );
        }
        if let Some(capacity) = self.capacity
            && !(1..=MAX_CAPACITY).contains(&capacity)
        {
            problem(
                &mut errors,
                "/capacity",
                format!("must be in [1, {MAX_CAPACITY}], got {capacity}"),
            );
        }
        if let Some(loitering_s) = self.loitering_s
            && !(loitering_s.is_finite() && loitering_s > 0.0 && loitering_s <= MAX_LOITERING_S)
        {
            problem(
                &mut errors,
                "/loitering_s",
                format!(
                    "must be a finite number of seconds in (0, {MAX_LOITERING_S}], got {loitering_s}"
                ),
            );
        }
        let coordinates_ok = self.check_coordinates(&mut errors);
        match self.kind {
            ZoneKind::Line => {
                if self.points.len() != 2 {
                    problem(
                        &mut errors,
                        "/points",
                        format!("a line has exactly 2 points, got {}", self.points.len()),
                    );
                } else if coordinates_ok && length(self.points[0], self.points[1]) < MIN_LENGTH_M {
                    problem(
                        &mut errors,
                        "/points/1",
                        format!("a line must be at least {MIN_LENGTH_M} m long"),
                    );
                }
                if self.capacity.is_some() {
                    problem(&mut errors, "/capacity", "only polygons have a capacity");
                }
                if self.loitering_s.is_some() {
                    problem(
                        &mut errors,
                        "/loitering_s",
                        "only polygons have a loitering threshold",
                    );
                }
            }
            ZoneKind::Polygon => {
                if self.points.len() < 3 {
                    problem(
                        &mut errors,
                        "/points",
                        format!(
                            "a polygon needs at least 3 points, got {}",
                            self.points.len()
                        ),
                    );
                } else if self.points.len() > MAX_POINTS {
                    problem(
                        &mut errors,
                        "/points",
                        format!("at most {MAX_POINTS} points, got {}", self.points.len()),
                    );
                } else if coordinates_ok {
                    check_simple_polygon(&self.points, &mut errors);
                }
            }
        }
        if errors.is_empty() {
            Ok(())
        } else {
            Err(errors)
        }
    }

    /// Reports non-finite or huge coordinates; true when every one is usable.
    fn check_coordinates(&self, errors: &mut Vec<DefinitionError>) -> bool {
        let before = errors.len();
        for (i, point) in self.points.iter().take(MAX_POINTS + 1).enumerate() {
            for (axis, value) in point.iter().enumerate() {
                if !(value.is_finite() && value.abs() <= MAX_COORDINATE_M) {
                    problem(
                        errors,
                        format!("/points/{i}/{axis}"),
                        format!(
                            "must be a finite number of metres within ±{MAX_COORDINATE_M}, got {value}"
                        ),
                    );
                }
            }
        }
        errors.len() == before
    }
}

fn length(a: [f64; 2], b: [f64; 2]) -> f64 {
    (b[0] - a[0]).hypot(b[1] - a[1])
}

/// Twice the signed area of triangle `a b c` (positive counter-clockwise).
fn orientation(a: [f64; 2], b: [f64; 2], c: [f64; 2]) -> f64 {
    (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
}

/// Whether `p`, known collinear with `a b`, lies within their bounding box.
fn within_box(a: [f64; 2], b: [f64; 2], p: [f64; 2]) -> bool {
    p[0] >= a[0].min(b[0])
        && p[0] <= a[0].max(b[0])
        && p[1] >= a[1].min(b[1])
        && p[1] <= a[1].max(b[1])
}

/// Whether the closed segments `a b` and `c d` share a point.
fn segments_touch(a: [f64; 2], b: [f64; 2], c: [f64; 2], d: [f64; 2]) -> bool {
    let (o1, o2) = (orientation(a, b, c), orientation(a, b, d));
    let (o3, o4) = (orientation(c, d, a), orientation(c, d, b));
    if o1 * o2 < 0.0 && o3 * o4 < 0.0 {
        return true;
    }
    (o1 == 0.0 && within_box(a, b, c))
        || (o2 == 0.0 && within_box(a, b, d))
        || (o3 == 0.0 && within_box(c, d, a))
        || (o4 == 0.0 && within_box(c, d, b))
}

/// Short edges, zero area, and edges that cross or touch any but their neighbours
/// (and neighbours that fold back onto each other) make a polygon not simple.
fn check_simple_polygon(points: &[[f64; 2]], errors: &mut Vec<DefinitionError>) {
    let n = points.len();
    let edge = |i: usize| (points[i], points[(i + 1) % n]);
    let mut short = false;
    for i in 0..n {
        let (a, b) = edge(i);
        if length(a, b) < MIN_LENGTH_M {
            short = true;
            problem(
                errors,
                format!("/points/{}", (i + 1) % n),
                format!("repeats point {i} (edges must be at least {MIN_LENGTH_M} m long)"),
            );
        }
    }
    if short {
        return;
    }
    for i in 0..n {
        let (a, b) = edge(i);
        // A neighbour shares one vertex; it only breaks simplicity by folding back along this edge.
        let (_, next_end) = edge((i + 1) % n);
        if orientation(a, b, next_end) == 0.0
            && (next_end[0] - b[0]) * (b[0] - a[0]) + (next_end[1] - b[1]) * (b[1] - a[1]) < 0.0
        {
            problem(
                errors,
                format!("/points/{}", (i + 2) % n),
                format!(
                    "edge {}–{} folds back onto edge {i}–{}",
                    (i + 1) % n,
                    (i + 2) % n,
                    (i + 1) % n
                ),
            );
            return;
        }
        for j in i + 2..n {
            if i == 0 && j == n - 1 {
                continue; // the closing edge is point 0's other neighbour
            }
            let (c, d) = edge(j);
            if segments_touch(a, b, c, d) {
                problem(
                    errors,
                    "/points",
                    format!(
                        "the polygon intersects itself: edge {i}–{} meets edge {j}–{}",
                        (i + 1) % n,
                        (j + 1) % n
                    ),
                );
                return;
            }
        }
    }
    let doubled_area: f64 = (0..n)
        .map(|i| orientation([0.0, 0.0], edge(i).0, edge(i).1))
        .sum();
    if doubled_area.abs() < MIN_LENGTH_M * MIN_LENGTH_M {
        problem(errors, "/points", "the polygon encloses no area");
    }
}

/// Signed distance from `p` to the border of the polygon `points`, metres:
/// positive inside, negative outside.
pub fn polygon_signed_distance(points: &[[f64; 2]], p: [f64; 2]) -> f64 {
    let n = points.len();
    let mut inside = false;
    let mut nearest = f64::INFINITY;
    for i in 0..n {
        let (a, b) = (points[i], points[(i + 1) % n]);
        if (a[1] > p[1]) != (b[1] > p[1]) {
            let x = a[0] + (p[1] - a[1]) / (b[1] - a[1]) * (b[0] - a[0]);
            if p[0] < x {
                inside = !inside;
            }
        }
        nearest = nearest.min(distance_to_segment(
            &Point2::from(p),
            &Point2::from(a),
            &Point2::from(b),
        ));
    }
    if inside { nearest } else { -nearest }
}
