//! Fusion of lines across scans, sensors and time.
//!
//! Every map line keeps the moments of all points it was fused from, so a
//! merge is an exact total-least-squares refit of the union. A new line is
//! merged with a map line when they are nearly parallel, the shorter one's end
//! points lie close to the longer one's line, their extents overlap or leave
//! only a small gap, and the union still fits a straight line (its RMS
//! residual stays small, which keeps curved walls as chains of short lines).
//! The merged line is merged again with its neighbours until nothing more
//! fits, so collinear pieces grow into one wall and overlaps are fused.
//! A coarse hash grid over the lines finds the candidates.

use nalgebra::Point2;
use serde::{Deserialize, Serialize};

use super::CellMap;
use super::lines::{LineFit, Moments};

/// Side of the candidate-search grid, metres (larger than every merge distance).
const INDEX_CELL_M: f64 = 0.5;

/// Lines shorter than this are tested for see-through as blobs, metres.
const SHORT_LINE_M: f64 = 0.3;

/// Merge gates (a part of [`super::MapSettings`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MergeParams {
    /// Largest angle between merged lines, radians.
    pub max_angle: f64,
    /// Largest distance of an end point from the other line (and from the merged line), metres.
    pub max_distance_m: f64,
    /// Largest gap between the extents along the line, metres.
    pub max_gap_m: f64,
    /// Largest RMS residual of the merged line, metres.
    pub max_rms_m: f64,
}

/// One fused line.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FusedLine {
    /// Moments of every point fused into the line.
    pub moments: Moments,
    /// First end point (room frame, metres).
    pub p1: Point2<f64>,
    /// Second end point.
    pub p2: Point2<f64>,
    /// Number of distinct scans that contributed (approximate after merges of lines from one scan).
    pub scans: u32,
    /// Id of the latest contributing scan (0 for fixed-sensor backgrounds).
    pub last_scan: u32,
    /// Stamp of the latest contribution, seconds.
    pub last_stamp: f64,
    /// From a fixed sensor's background: static by construction.
    pub fixed: bool,
    /// Distinct scans whose beams crossed the line (not grazing) and returned well
    /// beyond it: evidence that it is gone.
    pub pass_scans: u32,
    /// Id of the last scan counted in `pass_scans`.
    pub last_pass_scan: u32,
}

impl FusedLine {
    /// Length, metres.
    pub fn length(&self) -> f64 {
        (self.p2 - self.p1).norm()
    }
}

/// The merged line of `a` and `b`, if the gates allow it.
pub fn try_merge(a: &FusedLine, b: &FusedLine, params: &MergeParams) -> Option<FusedLine> {
    // Cheap reject first: bounding boxes farther apart than any merge could bridge.
    let reach = params.max_gap_m + params.max_distance_m;
    if a.p1.x.min(a.p2.x) - reach > b.p1.x.max(b.p2.x)
        || b.p1.x.min(b.p2.x) - reach > a.p1.x.max(a.p2.x)
        || a.p1.y.min(a.p2.y) - reach > b.p1.y.max(b.p2.y)
        || b.p1.y.min(b.p2.y) - reach > a.p1.y.max(a.p2.y)
    {
        return None;
    }
    let (long, short) = if a.length() >= b.length() {
        (a, b)
    } else {
        (b, a)
    };
    let long_fit = line_through(long)?;
    let short_dir = (short.p2 - short.p1).try_normalize(1e-12)?;
    // A short line's angle is uncertain; for it the end-point distances gate the angle.
    let angle_gate = params
        .max_angle
        .sin()
        .max((2.0 * params.max_distance_m / short.length().max(1e-9)).min(1.0));
    if long_fit.direction.perp(&short_dir).abs() > angle_gate {
        return None;
    }
    if long_fit.distance(&short.p1).abs() > params.max_distance_m
        || long_fit.distance(&short.p2).abs() > params.max_distance_m
    {
        return None;
    }
    let (l0, l1) = ordered(long_fit.along(&long.p1), long_fit.along(&long.p2));
    let (s0, s1) = ordered(long_fit.along(&short.p1), long_fit.along(&short.p2));
    let gap = (s0 - l1).max(l0 - s1).max(0.0);
    if gap > params.max_gap_m {
        return None;
    }
    let moments = a.moments.merged(&b.moments);
    let fit = moments.line()?;
    if fit.residual_variance.sqrt() > params.max_rms_m {
        return None;
    }
    let ends = [a.p1, a.p2, b.p1, b.p2];
    if ends
        .iter()
        .any(|p| fit.distance(p).abs() > params.max_distance_m)
    {
        return None;
    }
    let mut t_min = f64::INFINITY;
    let mut t_max = f64::NEG_INFINITY;
    for p in &ends {
        let t = fit.along(p);
        t_min = t_min.min(t);
        t_max = t_max.max(t);
    }
    let shared_scan = a.last_scan == b.last_scan && a.last_scan != 0;
    let (newer, _) = if a.last_stamp >= b.last_stamp {
        (a, b)
    } else {
        (b, a)
    };
    Some(FusedLine {
        moments,
        p1: fit.at(t_min),
        p2: fit.at(t_max),
        scans: if shared_scan {
            a.scans.max(b.scans)
        } else {
            a.scans.saturating_add(b.scans)
        },
        last_scan: newer.last_scan,
        last_stamp: a.last_stamp.max(b.last_stamp),
        fixed: a.fixed || b.fixed,
        pass_scans: a.pass_scans.saturating_add(b.pass_scans),
        last_pass_scan: a.last_pass_scan.max(b.last_pass_scan),
    })
}

fn ordered(a: f64, b: f64) -> (f64, f64) {
    if a <= b { (a, b) } else { (b, a) }
}

/// The line of the end points' segment, with the moments' centroid (for gating).
fn line_through(l: &FusedLine) -> Option<LineFit> {
    let direction = (l.p2 - l.p1).try_normalize(1e-12)?;
    Some(LineFit {
        centroid: Point2::from((l.p1.coords + l.p2.coords) * 0.5),
        direction,
        residual_variance: 0.0,
        spread: 0.0,
    })
}

/// The map's lines with a spatial index for merging.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct LineStore {
    params: MergeParams,
    /// Lines by id; `None` for free slots.
    lines: Vec<Option<FusedLine>>,
    /// Index cells each line is registered in.
    cells_of: Vec<Vec<(i64, i64)>>,
    /// Free ids, reused.
    free: Vec<usize>,
    /// Line ids by index cell.
    #[serde(with = "crate::snapshot::sorted_map")]
    index: CellMap<Vec<usize>>,
    /// Per-id marks for deduplicating candidates.
    seen: Vec<u32>,
    /// Current mark.
    mark: u32,
    /// Scratch for candidates.
    #[serde(skip)]
    candidates: Vec<usize>,
}

impl LineStore {
    pub fn new(params: MergeParams) -> Self {
        Self {
            params,
            lines: Vec::new(),
            cells_of: Vec::new(),
            free: Vec::new(),
            index: CellMap::default(),
            seen: Vec::new(),
            mark: 0,
            candidates: Vec::new(),
        }
    }

    /// Whether every stored id points into the tables (a restored snapshot
    /// must not index out of them).
    pub fn is_consistent(&self) -> bool {
        let n = self.lines.len();
        self.cells_of.len() == n
            && self.seen.len() == n
            && self
                .free
                .iter()
                .all(|&id| id < n && self.lines[id].is_none())
            && self.index.values().flatten().all(|&id| id < n)
    }

    /// Number of lines.
    pub fn len(&self) -> usize {
        self.lines.len() - self.free.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The lines in id order (deterministic).
    pub fn iter(&self) -> impl Iterator<Item = (usize, &FusedLine)> + '_ {
        self.lines
            .iter()
            .enumerate()
            .filter_map(|(i, l)| l.as_ref().map(|l| (i, l)))
    }

    /// The line with this id.
    pub fn get(&self, id: usize) -> Option<&FusedLine> {
        self.lines.get(id).and_then(|l| l.as_ref())
    }

    /// Ids of the lines within `radius` (at most half an index cell) of `p`, sorted.
    pub fn lines_near(&self, p: &Point2<f64>, radius: f64) -> Vec<usize> {
        let cx = (p.x / INDEX_CELL_M).floor() as i64;
        let cy = (p.y / INDEX_CELL_M).floor() as i64;
        let mut ids = Vec::new();
        for ix in cx.saturating_sub(1)..=cx.saturating_add(1) {
            for iy in cy.saturating_sub(1)..=cy.saturating_add(1) {
                for &id in self.index.get(&(ix, iy)).map_or(&[][..], |v| v.as_slice()) {
                    if let Some(l) = self.get(id)
                        && super::quality::distance_to_segment(p, &l.p1, &l.p2) <= radius
                    {
                        ids.push(id);
                    }
                }
            }
        }
        ids.sort_unstable();
        ids.dedup();
        ids
    }

    /// Fuses a line into the map, merging it with every line it fits, transitively.
    /// Returns its id.
    pub fn insert(&mut self, mut line: FusedLine) -> usize {
        if !(line.p1.coords.iter().all(|v| v.is_finite())
            && line.p2.coords.iter().all(|v| v.is_finite()))
        {
            // Never index a non-finite line; keep it out of the map.
            return usize::MAX;
        }
        loop {
            self.find_candidates(&line);
            let mut best: Option<(usize, FusedLine, f64)> = None;
            for &id in &self.candidates {
                let Some(other) = self.lines[id].as_ref() else {
                    continue;
                };
                if let Some(merged) = try_merge(other, &line, &self.params) {
                    let rms = merged.moments.line().map_or(0.0, |f| f.residual_variance);
                    if best.as_ref().is_none_or(|b| rms < b.2) {
                        best = Some((id, merged, rms));
                    }
                }
            }
            match best {
                Some((id, merged, _)) => {
                    self.remove(id);
                    line = merged;
                }
                None => break,
            }
        }
        let id = match self.free.pop() {
            Some(id) => id,
            None => {
                self.lines.push(None);
                self.cells_of.push(Vec::new());
                self.seen.push(0);
                self.lines.len() - 1
            }
        };
        let cells = index_cells(&line);
        for c in &cells {
            self.index.entry(*c).or_default().push(id);
        }
        self.cells_of[id] = cells;
        self.lines[id] = Some(line);
        id
    }

    /// Removes a line; returns it.
    pub fn remove(&mut self, id: usize) -> Option<FusedLine> {
        let line = self.lines.get_mut(id)?.take()?;
        for c in std::mem::take(&mut self.cells_of[id]) {
            if let Some(ids) = self.index.get_mut(&c) {
                ids.retain(|i| *i != id);
                if ids.is_empty() {
                    self.index.remove(&c);
                }
            }
        }
        self.free.push(id);
        Some(line)
    }

    /// Removes the `count` least-seen lines: the fewest contributing scans first,
    /// then the longest unseen, then the lowest id, so the choice depends only on
    /// the scans. Returns how many went.
    pub fn drop_least_seen(&mut self, count: usize) -> usize {
        let mut seen: Vec<(u32, f64, usize)> = self
            .iter()
            .map(|(id, l)| (l.scans, l.last_stamp, id))
            .collect();
        seen.sort_unstable_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)).then(a.2.cmp(&b.2)));
        let mut dropped = 0;
        for (_, _, id) in seen.into_iter().take(count) {
            if self.remove(id).is_some() {
                dropped += 1;
            }
        }
        dropped
    }

    /// Counts a beam of scan `scan_id` from `origin` to its return `end` as
    /// seeing through every line it crosses at more than `min_sin` (sine of the
    /// angle between beam and line), more than `margin` before its return and
    /// more than `margin / 3` (at most a fifth of the line) inside its ends. Each scan counts once per line.
    /// The crossing points are pushed to `crossings`.
    pub fn count_pass_through(
        &mut self,
        origin: &Point2<f64>,
        end: &Point2<f64>,
        scan_id: u32,
        margin: f64,
        min_sin: f64,
        crossings: &mut Vec<Point2<f64>>,
    ) {
        let d = end - origin;
        let range = d.norm();
        if !(range.is_finite() && range > margin) {
            return;
        }
        let dir = d / range;
        let reach = range - margin;
        // Walk the index cells along the beam, sampled every half cell.
        let steps = ((reach / (0.5 * INDEX_CELL_M)).ceil() as usize).clamp(1, 100_000);
        let mut last_cell = (i64::MIN, i64::MIN);
        for s in 0..=steps {
            let p = origin + dir * (reach * s as f64 / steps as f64);
            let cell = (
                (p.x / INDEX_CELL_M).floor() as i64,
                (p.y / INDEX_CELL_M).floor() as i64,
            );
            if cell == last_cell {
                continue;
            }
            last_cell = cell;
            let Some(ids) = self.index.get(&cell) else {
                continue;
            };
            for &id in ids {
                let Some(line) = self.lines[id].as_mut() else {
                    continue;
                };
                if line.last_pass_scan == scan_id || line.fixed {
                    continue;
                }
                let e = line.p2 - line.p1;
                let len = e.norm();
                if len < SHORT_LINE_M {
                    // A short line's direction says little (a person's flank seen edge-on):
                    // any beam passing close by its middle sees through it.
                    let mid = line.p1 + e * 0.5;
                    let t = (mid - origin).dot(&dir);
                    if t > 0.0 && t < reach && (mid - origin).perp(&dir).abs() < 0.25 * len {
                        crossings.push(origin + dir * t);
                        line.last_pass_scan = scan_id;
                        line.pass_scans = line.pass_scans.saturating_add(1);
                    }
                    continue;
                }
                let denom = dir.perp(&e);
                if len <= 0.0 || denom.abs() < min_sin * len {
                    continue;
                }
                // origin + dir * t = p1 + e * u
                let w = line.p1 - origin;
                let t = w.perp(&e) / denom;
                let u = w.perp(&dir) / denom;
                // Stay clear of the ends (corners, pose error): 5 cm, at most a fifth.
                let inset = (margin / 3.0 / len).min(0.2);
                if t > 0.0 && t < reach && u > inset && u < 1.0 - inset {
                    crossings.push(origin + dir * t);
                    line.last_pass_scan = scan_id;
                    line.pass_scans = line.pass_scans.saturating_add(1);
                }
            }
        }
    }

    fn find_candidates(&mut self, line: &FusedLine) {
        self.mark = self.mark.wrapping_add(1);
        if self.mark == 0 {
            self.seen.fill(0);
            self.mark = 1;
        }
        self.candidates.clear();
        for (cx, cy) in index_cells(line) {
            for ix in cx.saturating_sub(1)..=cx.saturating_add(1) {
                for iy in cy.saturating_sub(1)..=cy.saturating_add(1) {
                    if let Some(ids) = self.index.get(&(ix, iy)) {
                        for &id in ids {
                            if self.seen[id] != self.mark {
                                self.seen[id] = self.mark;
                                self.candidates.push(id);
                            }
                        }
                    }
                }
            }
        }
        // Deterministic order regardless of hash-map layout.
        self.candidates.sort_unstable();
    }
}

/// The index cells along a line (sampled every half cell), deduplicated.
fn index_cells(line: &FusedLine) -> Vec<(i64, i64)> {
    let d = line.p2 - line.p1;
    let steps = ((d.norm() / (0.5 * INDEX_CELL_M)).ceil() as usize).clamp(1, 100_000);
    let mut cells: Vec<(i64, i64)> = (0..=steps)
        .map(|s| {
            let p = line.p1 + d * (s as f64 / steps as f64);
            (
                (p.x / INDEX_CELL_M).floor() as i64,
                (p.y / INDEX_CELL_M).floor() as i64,
            )
        })
        .collect();
    cells.sort_unstable();
    cells.dedup();
    cells
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> MergeParams {
        MergeParams {
            max_angle: 3f64.to_radians(),
            max_distance_m: 0.035,
            max_gap_m: 0.15,
            max_rms_m: 0.015,
        }
    }

    fn line(x1: f64, y1: f64, x2: f64, y2: f64, scan: u32) -> FusedLine {
        let n = 20;
        let pts: Vec<_> = (0..n)
            .map(|i| {
                let t = i as f64 / (n - 1) as f64;
                Point2::new(x1 + (x2 - x1) * t, y1 + (y2 - y1) * t)
            })
            .collect();
        FusedLine {
            moments: Moments::of(&pts),
            p1: Point2::new(x1, y1),
            p2: Point2::new(x2, y2),
            scans: 1,
            last_scan: scan,
            last_stamp: scan as f64,
            fixed: false,
            pass_scans: 0,
            last_pass_scan: 0,
        }
    }

    #[test]
    fn collinear_pieces_fuse_into_one_wall() {
        let mut store = LineStore::new(params());
        store.insert(line(0.0, 0.0, 1.0, 0.01, 1));
        store.insert(line(2.1, 0.0, 3.0, 0.0, 2));
        assert_eq!(store.len(), 2, "1.1 m apart: a doorway stays open");
        store.insert(line(0.9, 0.0, 2.2, 0.0, 3));
        assert_eq!(store.len(), 1);
        let (_, l) = store.iter().next().unwrap();
        assert!((l.p1.x.min(l.p2.x) - 0.0).abs() < 0.01 && (l.p1.x.max(l.p2.x) - 3.0).abs() < 0.01);
        assert_eq!(l.scans, 3);
        assert_eq!(l.moments.n, 60.0);
    }

    #[test]
    fn parallel_offsets_and_corners_stay_apart() {
        let mut store = LineStore::new(params());
        store.insert(line(0.0, 0.0, 2.0, 0.0, 1));
        store.insert(line(0.0, 0.1, 2.0, 0.1, 2));
        store.insert(line(2.0, 0.0, 2.0, 2.0, 3));
        assert_eq!(store.len(), 3);
        let removed = store.remove(0).unwrap();
        assert_eq!(removed.p2.x, 2.0);
        assert_eq!(store.len(), 2);
        assert_eq!(store.insert(line(f64::NAN, 0.0, 1.0, 0.0, 4)), usize::MAX);
        assert_eq!(store.len(), 2);
    }

    #[test]
    fn an_arc_stays_a_polyline() {
        // A quarter circle of radius 2 m seen as 16 chords: the chords may merge
        // pairwise, but never into one straight line across the arc.
        let mut store = LineStore::new(params());
        let r = 2.0;
        for i in 0..16 {
            let a0 = i as f64 * std::f64::consts::FRAC_PI_2 / 16.0;
            let a1 = (i + 1) as f64 * std::f64::consts::FRAC_PI_2 / 16.0;
            store.insert(line(
                r * a0.cos(),
                r * a0.sin(),
                r * a1.cos(),
                r * a1.sin(),
                i + 1,
            ));
        }
        assert!(store.len() >= 4, "{}", store.len());
        for (_, l) in store.iter() {
            let mid = (l.p1.coords + l.p2.coords) * 0.5;
            assert!((mid.norm() - r).abs() < 0.04);
        }
    }
}
