//! Line extraction from one ordered scan: split-and-merge with total-least-squares refits.
//!
//! The returns of a scan are first cut into runs where consecutive points are
//! farther apart than the adaptive breakpoint distance (Borges & Aldon: what a
//! surface at a grazing angle `λ` would give, plus noise). Each run is split
//! recursively at the point farthest from the chord (iterative end-point fit)
//! while that distance exceeds the split threshold; each piece is refitted by
//! total least squares, and neighbouring pieces whose union still fits are
//! merged again. Every line keeps its point moments (so later fusion refits the
//! union of points exactly) and the covariance of its (angle, offset).

use nalgebra::{Point2, Vector2};
use serde::{Deserialize, Serialize};

/// Centred first and second moments of a point set: enough to refit a
/// total-least-squares line to any union of sets exactly.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Moments {
    /// Number of points.
    pub n: f64,
    /// Mean x, metres.
    pub mean_x: f64,
    /// Mean y, metres.
    pub mean_y: f64,
    /// Σ (x − mean_x)², m².
    pub sxx: f64,
    /// Σ (x − mean_x)(y − mean_y), m².
    pub sxy: f64,
    /// Σ (y − mean_y)², m².
    pub syy: f64,
}

/// A fitted infinite line: a point on it, its unit direction, and residuals.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LineFit {
    /// The centroid of the points, on the line.
    pub centroid: Point2<f64>,
    /// Unit direction of the line.
    pub direction: Vector2<f64>,
    /// Mean squared distance of the points from the line, m² (the scatter's small eigenvalue / n).
    pub residual_variance: f64,
    /// Scatter along the line, Σ t², m² (the large eigenvalue).
    pub spread: f64,
}

impl LineFit {
    /// Unit normal (direction turned +90°).
    pub fn normal(&self) -> Vector2<f64> {
        Vector2::new(-self.direction.y, self.direction.x)
    }
    /// Signed distance of `p` from the line, metres.
    pub fn distance(&self, p: &Point2<f64>) -> f64 {
        (p - self.centroid).dot(&self.normal())
    }
    /// Position of `p`'s projection along the line from the centroid, metres.
    pub fn along(&self, p: &Point2<f64>) -> f64 {
        (p - self.centroid).dot(&self.direction)
    }
    /// The point at position `t` along the line.
    pub fn at(&self, t: f64) -> Point2<f64> {
        self.centroid + self.direction * t
    }
}

impl Moments {
    /// The moments of a point set.
    pub fn of(points: &[Point2<f64>]) -> Self {
        let mut m = Self::default();
        for p in points {
            m.add(p);
        }
        m
    }

    /// Adds one point (Welford's update).
    pub fn add(&mut self, p: &Point2<f64>) {
        self.n += 1.0;
        let dx = p.x - self.mean_x;
        let dy = p.y - self.mean_y;
        self.mean_x += dx / self.n;
        self.mean_y += dy / self.n;
        self.sxx += dx * (p.x - self.mean_x);
        self.sxy += dx * (p.y - self.mean_y);
        self.syy += dy * (p.y - self.mean_y);
    }

    /// The moments of the union of two point sets (Chan's parallel update).
    pub fn merged(&self, other: &Self) -> Self {
        let n = self.n + other.n;
        if n <= 0.0 {
            return Self::default();
        }
        let dx = other.mean_x - self.mean_x;
        let dy = other.mean_y - self.mean_y;
        let f = self.n * other.n / n;
        Self {
            n,
            mean_x: self.mean_x + dx * other.n / n,
            mean_y: self.mean_y + dy * other.n / n,
            sxx: self.sxx + other.sxx + dx * dx * f,
            sxy: self.sxy + other.sxy + dx * dy * f,
            syy: self.syy + other.syy + dy * dy * f,
        }
    }

    /// The total-least-squares line, if there are at least two distinct points.
    pub fn line(&self) -> Option<LineFit> {
        if self.n < 2.0 {
            return None;
        }
        let half_diff = 0.5 * (self.sxx - self.syy);
        let root = (half_diff * half_diff + self.sxy * self.sxy).sqrt();
        let mean = 0.5 * (self.sxx + self.syy);
        let large = mean + root;
        let small = (mean - root).max(0.0);
        if !(large.is_finite() && large > 0.0) {
            return None;
        }
        let angle = 0.5 * (2.0 * self.sxy).atan2(self.sxx - self.syy);
        Some(LineFit {
            centroid: Point2::new(self.mean_x, self.mean_y),
            direction: Vector2::new(angle.cos(), angle.sin()),
            residual_variance: small / self.n,
            spread: large,
        })
    }
}

/// A line extracted from one scan.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ExtractedLine {
    /// First end point: the first point's projection on the line (room frame, metres).
    pub p1: Point2<f64>,
    /// Second end point: the last point's projection on the line.
    pub p2: Point2<f64>,
    /// Moments of the supporting points.
    pub moments: Moments,
    /// Covariance of (line angle in radians, normal offset in metres) at the centroid,
    /// from the residual scatter floored at the sensor noise: diag(σ²/Σt², σ²/n).
    pub covariance: [f64; 2],
    /// Largest distance of a supporting point from the line, metres.
    pub max_residual: f64,
}

/// Tunables of the extraction (a part of [`super::MapSettings`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ExtractionParams {
    /// A point farther than this from a piece's chord splits the piece, metres.
    pub split_distance_m: f64,
    /// Fewest points on a line; shorter pieces are dropped as outliers.
    pub min_points: usize,
    /// Shortest line kept, metres.
    pub min_length_m: f64,
    /// Grazing angle of the breakpoint detector, radians.
    pub breakpoint_angle: f64,
    /// Smallest breakpoint distance, metres.
    pub breakpoint_min_m: f64,
    /// Range noise assumed for the covariance floor and breakpoints, metres.
    pub range_sigma_m: f64,
}

/// One return of a scan, in order of beam index.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ScanPoint {
    /// Beam index.
    pub beam: usize,
    /// Range, metres.
    pub range: f64,
    /// The point in the room frame.
    pub point: Point2<f64>,
}

/// Extracts lines from the returns of one scan, in beam order. `angle_increment`
/// is the beam step in radians (for the breakpoint distance).
pub fn extract_lines(
    returns: &[ScanPoint],
    angle_increment: f64,
    params: &ExtractionParams,
    out: &mut Vec<ExtractedLine>,
) {
    let step = angle_increment.abs().max(1e-6);
    let mut start = 0;
    for i in 1..=returns.len() {
        let cut = i == returns.len() || {
            let (a, b) = (&returns[i - 1], &returns[i]);
            let dphi = step * (b.beam.saturating_sub(a.beam)).max(1) as f64;
            let r = a.range.min(b.range);
            let lambda = params.breakpoint_angle;
            let dmax = if dphi < lambda {
                r * dphi.sin() / (lambda - dphi).sin() + 3.0 * params.range_sigma_m
            } else {
                0.0
            };
            (b.point - a.point).norm() > dmax.max(params.breakpoint_min_m)
        };
        if cut {
            split_and_merge(&returns[start..i], params, out);
            start = i;
        }
    }
}

fn chord_farthest(points: &[ScanPoint]) -> (usize, f64) {
    let a = points[0].point;
    let b = points[points.len() - 1].point;
    let d = b - a;
    let len = d.norm();
    let mut best = (0, 0.0);
    for (i, p) in points
        .iter()
        .enumerate()
        .skip(1)
        .take(points.len().saturating_sub(2))
    {
        let dist = if len > 1e-12 {
            ((p.point - a).perp(&d) / len).abs()
        } else {
            (p.point - a).norm()
        };
        if dist > best.1 {
            best = (i, dist);
        }
    }
    best
}

fn max_residual(points: &[ScanPoint], fit: &LineFit) -> f64 {
    points
        .iter()
        .map(|p| fit.distance(&p.point).abs())
        .fold(0.0, f64::max)
}

fn fit(points: &[ScanPoint]) -> Option<(Moments, LineFit)> {
    let mut m = Moments::default();
    for p in points {
        m.add(&p.point);
    }
    m.line().map(|l| (m, l))
}

fn split_and_merge(run: &[ScanPoint], params: &ExtractionParams, out: &mut Vec<ExtractedLine>) {
    let min_points = params.min_points.max(2);
    if run.len() < min_points {
        return;
    }
    // Split: pieces as [start, end) index ranges over `run`, in order.
    let mut pieces: Vec<(usize, usize)> = Vec::new();
    let mut stack = vec![(0, run.len())];
    while let Some((s, e)) = stack.pop() {
        let piece = &run[s..e];
        if piece.len() >= 3 {
            let (at, dist) = chord_farthest(piece);
            if dist > params.split_distance_m && at > 0 {
                // The corner point goes to both sides; push the right half first so the
                // left half is handled (and emitted) first.
                stack.push((s + at, e));
                stack.push((s, s + at + 1));
                continue;
            }
        }
        pieces.push((s, e));
    }
    // Merge neighbours whose union still fits within the split distance.
    let mut merged: Vec<(usize, usize)> = Vec::with_capacity(pieces.len());
    for piece in pieces {
        if let Some(last) = merged.last_mut() {
            let union = (last.0, piece.1);
            if let Some((_, l)) = fit(&run[union.0..union.1])
                && max_residual(&run[union.0..union.1], &l) <= params.split_distance_m
            {
                *last = union;
                continue;
            }
        }
        merged.push(piece);
    }
    // A split point went to both sides: keep it on the side whose line it fits better.
    for i in 1..merged.len() {
        let (left, right) = (merged[i - 1], merged[i]);
        if left.1 != right.0 + 1 {
            continue;
        }
        let shared = &run[right.0].point;
        let to_left = fit(&run[left.0..right.0]).map(|(_, l)| l.distance(shared).abs());
        let to_right = fit(&run[right.0 + 1..right.1]).map(|(_, l)| l.distance(shared).abs());
        let keep_left = match (to_left, to_right) {
            (Some(a), Some(b)) => a <= b,
            (Some(_), None) => true,
            _ => false,
        };
        if keep_left {
            merged[i].0 += 1;
        } else {
            merged[i - 1].1 -= 1;
        }
    }
    for (s, e) in merged {
        let pts = &run[s..e];
        if pts.len() < min_points {
            continue;
        }
        let Some((moments, line)) = fit(pts) else {
            continue;
        };
        let p1 = line.at(line.along(&pts[0].point));
        let p2 = line.at(line.along(&pts[pts.len() - 1].point));
        if (p2 - p1).norm() < params.min_length_m {
            continue;
        }
        let dof = (moments.n - 2.0).max(1.0);
        let sigma2 = (line.residual_variance * moments.n / dof).max(params.range_sigma_m.powi(2));
        out.push(ExtractedLine {
            p1,
            p2,
            moments,
            covariance: [sigma2 / line.spread.max(1e-12), sigma2 / moments.n],
            max_residual: max_residual(pts, &line),
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sensor::{SensorModel, point_in_sensor, pose};

    fn params() -> ExtractionParams {
        ExtractionParams {
            split_distance_m: 0.03,
            min_points: 4,
            min_length_m: 0.05,
            breakpoint_angle: 10f64.to_radians(),
            breakpoint_min_m: 0.05,
            range_sigma_m: 0.01,
        }
    }

    #[test]
    fn moments_merge_equals_moments_of_union() {
        let a: Vec<_> = (0..10)
            .map(|i| Point2::new(i as f64, 0.5 * i as f64 + 1.0))
            .collect();
        let b: Vec<_> = (0..7)
            .map(|i| Point2::new(-3.0 + i as f64 * 0.3, 2.0))
            .collect();
        let union: Vec<_> = a.iter().chain(&b).copied().collect();
        let m = Moments::of(&a).merged(&Moments::of(&b));
        let u = Moments::of(&union);
        for (x, y) in [
            (m.n, u.n),
            (m.mean_x, u.mean_x),
            (m.sxx, u.sxx),
            (m.sxy, u.sxy),
            (m.syy, u.syy),
        ] {
            assert!((x - y).abs() < 1e-9, "{x} vs {y}");
        }
        let l = Moments::of(&a).line().unwrap();
        assert!(l.residual_variance < 1e-20);
        assert!((l.direction.y / l.direction.x - 0.5).abs() < 1e-9);
        assert!(Moments::of(&a[..1]).line().is_none());
    }

    #[test]
    fn corner_of_a_room_gives_two_lines() {
        // A sensor at (1, 1) looking at the corner (4, 3) of walls x = 4 and y = 3.
        let model = SensorModel::utm30lx();
        let room_from_sensor = pose(1.0, 1.0, 0.6);
        let mut returns = Vec::new();
        for i in 0..model.beam_count {
            let a = model.beam_angle(i) + 0.6;
            let (c, s) = (a.cos(), a.sin());
            let tx = if c > 1e-9 { 3.0 / c } else { f64::INFINITY };
            let ty = if s > 1e-9 { 2.0 / s } else { f64::INFINITY };
            let r = tx.min(ty);
            if r.is_finite() && r < 6.0 {
                returns.push(ScanPoint {
                    beam: i,
                    range: r,
                    point: room_from_sensor * point_in_sensor(&model, i, r),
                });
            }
        }
        let mut lines = Vec::new();
        extract_lines(&returns, model.angle_increment, &params(), &mut lines);
        assert_eq!(lines.len(), 2, "{lines:?}");
        for l in &lines {
            assert!(l.max_residual < 1e-6);
            let on_x4 = (l.p1.x - 4.0).abs() < 1e-6 && (l.p2.x - 4.0).abs() < 1e-6;
            let on_y3 = (l.p1.y - 3.0).abs() < 1e-6 && (l.p2.y - 3.0).abs() < 1e-6;
            assert!(on_x4 || on_y3, "{l:?}");
            assert!(l.covariance[0] > 0.0 && l.covariance[1] > 0.0);
        }
    }

    #[test]
    fn isolated_points_and_gaps_are_not_lines() {
        let returns: Vec<_> = (0..6)
            .map(|i| ScanPoint {
                beam: i,
                range: 2.0,
                point: Point2::new(i as f64, 0.0),
            })
            .collect();
        let mut lines = Vec::new();
        extract_lines(&returns, 0.01, &params(), &mut lines);
        assert!(lines.is_empty());
        extract_lines(&[], 0.01, &params(), &mut lines);
        assert!(lines.is_empty());
    }
}
