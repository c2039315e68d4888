//! Scores of a line map against laser points.
//!
//! - [`point_coverage`]: the share of points within a tolerance of some segment
//!   (how much of the data the map explains).
//! - [`length_coverage`]: the share of the map's total segment length within a
//!   tolerance of some point (how much of the map the data supports).
//! - [`match_segments`]: recall and precision of a map against true walls.
//!
//! Both use uniform hash grids, so they stay fast for 10⁵–10⁶ points.

use std::collections::HashMap;

use nalgebra::{Point2, Vector2};

use super::Segment;

/// Distance from `p` to the segment `a`–`b`, metres.
pub fn distance_to_segment(p: &Point2<f64>, a: &Point2<f64>, b: &Point2<f64>) -> f64 {
    let d: Vector2<f64> = b - a;
    let len2 = d.norm_squared();
    let t = if len2 > 0.0 {
        ((p - a).dot(&d) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (p - (a + d * t)).norm()
}

fn ends(s: &Segment) -> (Point2<f64>, Point2<f64>) {
    (Point2::new(s.x1, s.y1), Point2::new(s.x2, s.y2))
}

fn finite(s: &Segment) -> bool {
    [s.x1, s.y1, s.x2, s.y2].iter().all(|v| v.is_finite())
}

fn key(p: &Point2<f64>, cell: f64) -> (i64, i64) {
    ((p.x / cell).floor() as i64, (p.y / cell).floor() as i64)
}

/// Share of the finite `points` within `tolerance` of a segment (1 for no points).
pub fn point_coverage(points: &[Point2<f64>], segments: &[Segment], tolerance: f64) -> f64 {
    let cell = tolerance.max(0.01) * 4.0;
    let mut index: HashMap<(i64, i64), Vec<usize>> = HashMap::new();
    for (i, s) in segments.iter().enumerate().filter(|(_, s)| finite(s)) {
        let (a, b) = ends(s);
        let steps = ((s.length() / (0.5 * cell)).ceil() as usize).clamp(1, 1_000_000);
        let mut keys: Vec<_> = (0..=steps)
            .map(|k| key(&(a + (b - a) * (k as f64 / steps as f64)), cell))
            .collect();
        keys.sort_unstable();
        keys.dedup();
        for k in keys {
            index.entry(k).or_default().push(i);
        }
    }
    let mut total = 0usize;
    let mut covered = 0usize;
    for p in points.iter().filter(|p| p.x.is_finite() && p.y.is_finite()) {
        total += 1;
        let (cx, cy) = key(p, cell);
        let hit = (cx - 1..=cx + 1).any(|ix| {
            (cy - 1..=cy + 1).any(|iy| {
                index.get(&(ix, iy)).is_some_and(|ids| {
                    ids.iter().any(|i| {
                        let (a, b) = ends(&segments[*i]);
                        distance_to_segment(p, &a, &b) <= tolerance
                    })
                })
            })
        });
        if hit {
            covered += 1;
        }
    }
    if total == 0 {
        1.0
    } else {
        covered as f64 / total as f64
    }
}

/// A point grid for "is any point within r of q" queries.
struct PointGrid {
    cell: f64,
    cells: HashMap<(i64, i64), Vec<Point2<f64>>>,
}

impl PointGrid {
    fn new(points: &[Point2<f64>], cell: f64) -> Self {
        let mut cells: HashMap<(i64, i64), Vec<Point2<f64>>> = HashMap::new();
        for p in points.iter().filter(|p| p.x.is_finite() && p.y.is_finite()) {
            cells.entry(key(p, cell)).or_default().push(*p);
        }
        Self { cell, cells }
    }

    fn any_within(&self, q: &Point2<f64>, r: f64) -> bool {
        let (cx, cy) = key(q, self.cell);
        let reach = (r / self.cell).ceil() as i64;
        (cx - reach..=cx + reach).any(|ix| {
            (cy - reach..=cy + reach).any(|iy| {
                self.cells
                    .get(&(ix, iy))
                    .is_some_and(|c| c.iter().any(|p| (p - q).norm() <= r))
            })
        })
    }
}

/// Share of the total length of `segments` within `tolerance` of some point,
/// sampled every centimetre (1 for an empty map).
pub fn length_coverage(segments: &[Segment], points: &[Point2<f64>], tolerance: f64) -> f64 {
    let grid = PointGrid::new(points, tolerance.max(0.01));
    let mut total = 0.0;
    let mut covered = 0.0;
    for s in segments.iter().filter(|s| finite(s)) {
        let (a, b) = ends(s);
        let length = s.length();
        let steps = ((length / 0.01).ceil() as usize).clamp(1, 10_000_000);
        let piece = length / steps as f64;
        for k in 0..steps {
            let q = a + (b - a) * ((k as f64 + 0.5) / steps as f64);
            total += piece;
            if grid.any_within(&q, tolerance) {
                covered += piece;
            }
        }
    }
    if total > 0.0 { covered / total } else { 1.0 }
}

/// Recall (share of true wall length within `tolerance` of the map) and
/// precision (share of map length within `tolerance` of a true wall), sampled
/// every centimetre.
pub fn match_segments(map: &[Segment], truth: &[Segment], tolerance: f64) -> (f64, f64) {
    let covered_by = |from: &[Segment], to: &[Segment]| -> f64 {
        let mut total = 0.0;
        let mut covered = 0.0;
        for s in from.iter().filter(|s| finite(s)) {
            let (a, b) = ends(s);
            let steps = ((s.length() / 0.01).ceil() as usize).clamp(1, 10_000_000);
            let piece = s.length() / steps as f64;
            for k in 0..steps {
                let q = a + (b - a) * ((k as f64 + 0.5) / steps as f64);
                total += piece;
                if to.iter().filter(|t| finite(t)).any(|t| {
                    let (c, d) = ends(t);
                    distance_to_segment(&q, &c, &d) <= tolerance
                }) {
                    covered += piece;
                }
            }
        }
        if total > 0.0 { covered / total } else { 1.0 }
    };
    (covered_by(truth, map), covered_by(map, truth))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn seg(x1: f64, y1: f64, x2: f64, y2: f64) -> Segment {
        Segment {
            x1,
            y1,
            x2,
            y2,
            support: 1.0,
        }
    }

    #[test]
    fn coverage_counts_points_and_length() {
        let map = vec![seg(0.0, 0.0, 1.0, 0.0), seg(5.0, 5.0, 6.0, 5.0)];
        let points: Vec<_> = (0..=10)
            .map(|i| Point2::new(i as f64 * 0.1, 0.02))
            .chain([Point2::new(3.0, 3.0), Point2::new(f64::NAN, 0.0)])
            .collect();
        assert!((point_coverage(&points, &map, 0.05) - 11.0 / 12.0).abs() < 1e-9);
        assert!((length_coverage(&map, &points, 0.05) - 0.5).abs() < 0.02);
        let (recall, precision) = match_segments(&map[..1], &map, 0.03);
        assert!((recall - 0.5).abs() < 1e-9 && (precision - 1.0).abs() < 1e-9);
        assert_eq!(point_coverage(&[], &map, 0.05), 1.0);
        assert_eq!(length_coverage(&[], &points, 0.05), 1.0);
    }
}
