//! Straight-line maps of the static surroundings.
//!
//! Two methods:
//! - [`kmeans_map`]: the paper's method (Robot mapping using k-means
//!   clustering of laser range sensor data): k-means over the static points,
//!   centroids joined along the surfaces.
//! - [`MapBuilder`] (the default): every scan is cut into lines by
//!   split-and-merge with total-least-squares refits ([`lines`]); the lines are
//!   fused across sensors, scans and time ([`fusion`]) into one map that is
//!   updated incrementally as scans arrive. Moving sensors' lines count only
//!   once several scans support them and the free-space evidence of later
//!   beams ([`grid`]) does not show them gone (people walking by). Fixed
//!   sensors contribute their learned static background, replaced on each
//!   update.
//!
//! [`quality`] scores a map against scan points (how much of the data the
//! map explains and how much of the map the data supports).

pub mod fusion;
pub mod grid;
pub mod kmeans;
pub mod lines;
pub mod quality;
mod snapshot;

use std::collections::{BTreeMap, HashMap};
use std::hash::{BuildHasherDefault, Hasher};

use nalgebra::{Isometry2, Point2};
use serde::{Deserialize, Serialize};

use crate::sensor::{SensorModel, point_in_sensor};
use crate::settings::{above, closed, declare_settings};

pub use kmeans::{KMeansResult, kmeans, kmeans_map};

use fusion::{FusedLine, LineStore, MergeParams};
use grid::EvidenceGrid;
use lines::{ExtractedLine, ExtractionParams, ScanPoint, extract_lines};

/// A fast, deterministic hasher for integer grid keys (the std SipHash is
/// several times slower and the keys are not attacker-chosen secrets).
#[derive(Clone, Copy, Debug, Default)]
pub struct CellHasher(u64);

impl Hasher for CellHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for b in bytes {
            self.write_u64(*b as u64);
        }
    }
    fn write_u64(&mut self, v: u64) {
        self.0 = (self.0.rotate_left(5) ^ v).wrapping_mul(0x517c_c1b7_2722_0a95);
    }
    fn write_i64(&mut self, v: i64) {
        self.write_u64(v as u64);
    }
}

/// A hash map keyed by grid cell coordinates.
pub type CellMap<V> = HashMap<(i64, i64), V, BuildHasherDefault<CellHasher>>;

/// One straight wall piece of a map, room frame, metres.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Segment {
    /// First end point, x, metres.
    pub x1: f64,
    /// First end point, y, metres.
    pub y1: f64,
    /// Second end point, x, metres.
    pub x2: f64,
    /// Second end point, y, metres.
    pub y2: f64,
    /// Supporting evidence: the number of laser points fused into the segment
    /// (for the k-means map: the points whose two nearest centroids it joins).
    pub support: f64,
}

impl Segment {
    /// Length, metres.
    pub fn length(&self) -> f64 {
        (self.x2 - self.x1).hypot(self.y2 - self.y1)
    }
}

declare_settings! {
    /// Every tunable of the default map, with defaults for indoor laser data.
    pub struct MapSettings {
        /// A scan point farther than this from its piece's chord splits the piece, metres.
        split_distance_m: f64 = 0.03, above(0.0, 1.0), "m";
        /// Fewest scan points on an extracted line; fewer are outliers.
        min_points: usize = 3, closed(2.0, 1000.0), "points";
        /// Shortest extracted line, metres.
        min_length_m: f64 = 0.05, closed(0.0, 10.0), "m";
        /// Grazing angle of the adaptive breakpoint detector, degrees.
        breakpoint_angle_deg: f64 = 10.0, above(0.0, 89.0), "°";
        /// Smallest distance between consecutive points that breaks a run, metres.
        breakpoint_min_m: f64 = 0.05, above(0.0, 10.0), "m";
        /// Range noise for breakpoints and the line covariance floor, metres.
        range_sigma_m: f64 = 0.01, above(0.0, 1.0), "m";
        /// Returns farther than this are not used for lines, metres.
        max_range_m: f64 = 30.0, above(0.0, 1000.0), "m";
        /// Largest angle between lines that merge, degrees.
        merge_angle_deg: f64 = 3.0, above(0.0, 45.0), "°";
        /// Largest distance of an end point from the other line when merging, metres.
        merge_distance_m: f64 = 0.035, above(0.0, 1.0), "m";
        /// Largest gap along the line bridged by a merge, metres.
        merge_gap_m: f64 = 0.15, closed(0.0, 0.9), "m";
        /// Largest RMS residual of a merged line, metres (keeps curved walls as polylines).
        merge_rms_m: f64 = 0.015, above(0.0, 1.0), "m";
        /// Distinct scans of a moving sensor that must support a line before it is mapped.
        min_scans: u32 = 2, closed(1.0, 1000.0), "scans";
        /// A moving sensor's line still below `min_scans` after this long is forgotten, seconds.
        transient_timeout_s: f64 = 10.0, above(0.0, 86_400.0), "s";
        /// Side of the evidence grid's cells, metres.
        grid_cell_m: f64 = 0.05, closed(0.01, 1.0), "m";
        /// A beam crossing a line counts as seeing through it only when it returns more
        /// than this far beyond it, metres.
        free_margin_m: f64 = 0.3, closed(0.0, 5.0), "m";
        /// A moving sensor's line is gone (a person who walked on, a door opened) once the
        /// scans whose beams crossed it exceed `see_through_ratio` × the scans that observed it, + 2.
        see_through_ratio: f64 = 2.0, above(0.0, 1000.0), "";
        /// A moving sensor's returns in a grid cell count as static only once they span
        /// this long (a person walking by is in view for less, a wall for longer), seconds.
        min_age_s: f64 = 1.0, closed(0.0, 3600.0), "s";
        /// Beams closer than this to parallel with a line never count as crossing it, degrees.
        min_crossing_angle_deg: f64 = 30.0, above(0.0, 90.0), "°";
    }
}

impl MapSettings {
    fn extraction(&self) -> ExtractionParams {
        ExtractionParams {
            split_distance_m: self.split_distance_m,
            min_points: self.min_points,
            min_length_m: self.min_length_m,
            breakpoint_angle: self.breakpoint_angle_deg.to_radians(),
            breakpoint_min_m: self.breakpoint_min_m,
            range_sigma_m: self.range_sigma_m,
        }
    }

    fn merge(&self) -> MergeParams {
        MergeParams {
            max_angle: self.merge_angle_deg.to_radians(),
            max_distance_m: self.merge_distance_m,
            max_gap_m: self.merge_gap_m,
            max_rms_m: self.merge_rms_m,
        }
    }
}

/// What one fixed sensor contributes: the lines and points of its static background.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct Background {
    /// Lines extracted from the background ranges.
    lines: Vec<ExtractedLine>,
    /// The background's returns in the room frame.
    points: Vec<Point2<f64>>,
}

/// Scans between two prunes of forgotten transient lines.
const PRUNE_EVERY_SCANS: u32 = 64;

/// The default-method map, built incrementally from scans and backgrounds.
pub struct MapBuilder {
    /// The settings in use (invalid ones replaced by defaults).
    settings: MapSettings,
    /// Lines from moving sensors, fused.
    store: LineStore,
    /// Hit and free-space evidence from moving sensors.
    grid: EvidenceGrid,
    /// Fixed sensors' backgrounds by sensor index.
    backgrounds: BTreeMap<usize, Background>,
    /// Id of the latest moving-sensor scan (ids start at 1).
    scan_id: u32,
    /// Latest stamp seen, seconds.
    latest_stamp: f64,
    /// The map as last computed.
    cache: Vec<Segment>,
    /// Whether input arrived since `cache` was computed.
    dirty: bool,
    /// Bumped on every input that changes the map's evidence.
    version: u64,
    /// Scratch: one scan's returns.
    returns: Vec<ScanPoint>,
    /// Scratch: one scan's lines.
    extracted: Vec<ExtractedLine>,
    /// Scratch: where one scan's beams saw through mapped lines.
    crossings: Vec<Point2<f64>>,
    /// Most lines `store` keeps (see [`MapBuilder::set_max_lines`]).
    max_lines: usize,
    /// Lines dropped so far to stay within `max_lines`.
    dropped_lines: u64,
}

impl MapBuilder {
    /// A builder with `settings`; settings that fail [`MapSettings::validate`] are
    /// replaced by the defaults (the service validates before it gets here).
    pub fn new(settings: MapSettings) -> Self {
        let settings = if settings.validate().is_ok() {
            settings
        } else {
            MapSettings::default()
        };
        Self {
            store: LineStore::new(settings.merge()),
            grid: EvidenceGrid::new(settings.grid_cell_m),
            settings,
            backgrounds: BTreeMap::new(),
            scan_id: 0,
            latest_stamp: f64::NEG_INFINITY,
            cache: Vec::new(),
            dirty: false,
            version: 0,
            returns: Vec::new(),
            extracted: Vec::new(),
            crossings: Vec::new(),
            max_lines: usize::MAX,
            dropped_lines: 0,
        }
    }

    /// The settings in use.
    pub fn settings(&self) -> &MapSettings {
        &self.settings
    }

    /// The returns of a scan in the room frame, in beam order, into `self.returns`.
    fn collect_returns(
        &mut self,
        model: &SensorModel,
        room_from_sensor: &Isometry2<f64>,
        ranges: &[f32],
    ) {
        self.returns.clear();
        let n = ranges.len().min(model.beam_count);
        for (i, r) in ranges.iter().enumerate().take(n) {
            if model.is_return(*r) && (*r as f64) <= self.settings.max_range_m {
                let range = *r as f64;
                self.returns.push(ScanPoint {
                    beam: i,
                    range,
                    point: room_from_sensor * point_in_sensor(model, i, range),
                });
            }
        }
    }

    /// A moving sensor's scan at its own pose.
    pub fn add_scan(
        &mut self,
        model: &SensorModel,
        room_from_sensor: &Isometry2<f64>,
        stamp: f64,
        ranges: &[f32],
    ) {
        if !pose_is_finite(room_from_sensor) || !model_is_usable(model) {
            return;
        }
        let stamp = if stamp.is_finite() {
            stamp
        } else if self.latest_stamp.is_finite() {
            self.latest_stamp
        } else {
            0.0
        };
        self.latest_stamp = self.latest_stamp.max(stamp);
        self.scan_id = self.scan_id.wrapping_add(1).max(1);
        let scan_id = self.scan_id;
        self.collect_returns(model, room_from_sensor, ranges);
        let origin = Point2::from(room_from_sensor.translation.vector);
        let min_sin = self.settings.min_crossing_angle_deg.to_radians().sin();
        self.crossings.clear();
        for ret in &self.returns {
            self.store.count_pass_through(
                &origin,
                &ret.point,
                scan_id,
                self.settings.free_margin_m,
                min_sin,
                &mut self.crossings,
            );
            self.grid.add_hit(&ret.point, scan_id, stamp);
        }
        for p in &self.crossings {
            self.grid.add_through(p, scan_id);
        }
        self.extracted.clear();
        extract_lines(
            &self.returns,
            model.angle_increment,
            &self.settings.extraction(),
            &mut self.extracted,
        );
        for l in self.extracted.drain(..) {
            self.store.insert(FusedLine {
                moments: l.moments,
                p1: l.p1,
                p2: l.p2,
                scans: 1,
                last_scan: scan_id,
                last_stamp: stamp,
                fixed: false,
                pass_scans: 0,
                last_pass_scan: 0,
            });
        }
        if scan_id.is_multiple_of(PRUNE_EVERY_SCANS) {
            self.prune();
        }
        self.cap_lines();
        self.dirty = true;
        self.version += 1;
    }

    /// Forgets moving-sensor lines that later beams saw through (gone), and those
    /// that never became static in time, so memory stays bounded over long sessions.
    fn prune(&mut self) {
        let now = self.latest_stamp;
        let timeout = self.settings.transient_timeout_s;
        let doomed: Vec<usize> = self
            .store
            .iter()
            .filter(|(_, l)| {
                self.is_gone(l) || (now - l.last_stamp > timeout && !self.is_static(l))
            })
            .map(|(id, _)| id)
            .collect();
        for id in doomed {
            self.store.remove(id);
        }
    }

    /// Whether a grid cell's returns are static: hit by `min_scans` scans at
    /// least `min_age_s` apart, and seen through by at most half as many.
    fn cell_is_static(&self, c: &grid::Cell) -> bool {
        c.hit_scans >= self.settings.min_scans
            && c.last_hit_stamp - c.first_hit_stamp >= self.settings.min_age_s
            && 2 * c.through_scans <= c.hit_scans
    }

    /// Share of a line's length with a static grid cell next to it. Reading
    /// the cells, not the merged lines, lets slightly offset views of one wall
    /// support each other, and remembers a person's path after their lines are gone.
    fn static_share(&self, line: &FusedLine) -> f64 {
        let steps = ((line.length() / self.grid.cell_size()).ceil() as usize).clamp(1, 100_000);
        let supported = (0..=steps)
            .filter(|s| {
                let p = line.p1 + (line.p2 - line.p1) * (*s as f64 / steps as f64);
                self.grid.any_near(&p, |c| self.cell_is_static(c))
            })
            .count();
        supported as f64 / (steps + 1) as f64
    }

    /// Whether a moving sensor's line belongs in the map: not gone, and mostly on
    /// static grid cells.
    fn is_static(&self, line: &FusedLine) -> bool {
        line.fixed || (!self.is_gone(line) && self.static_share(line) >= 0.5)
    }

    /// Whether later beams saw through a moving sensor's line more often than it was observed.
    fn is_gone(&self, line: &FusedLine) -> bool {
        !line.fixed
            && line.pass_scans as f64 > self.settings.see_through_ratio * line.scans as f64 + 2.0
    }

    /// A fixed sensor's learned static background (replaces what that sensor contributed before).
    pub fn set_background(
        &mut self,
        sensor: usize,
        model: &SensorModel,
        room_from_sensor: &Isometry2<f64>,
        ranges: &[f32],
    ) {
        if !pose_is_finite(room_from_sensor) || !model_is_usable(model) {
            return;
        }
        self.collect_returns(model, room_from_sensor, ranges);
        let mut lines = Vec::new();
        extract_lines(
            &self.returns,
            model.angle_increment,
            &self.settings.extraction(),
            &mut lines,
        );
        let background = Background {
            lines,
            points: self.returns.iter().map(|r| r.point).collect(),
        };
        if self.backgrounds.get(&sensor) != Some(&background) {
            self.backgrounds.insert(sensor, background);
            self.dirty = true;
            self.version += 1;
        }
    }

    /// Forgets a fixed sensor's background (the sensor was removed).
    pub fn remove_background(&mut self, sensor: usize) {
        if self.backgrounds.remove(&sensor).is_some() {
            self.dirty = true;
            self.version += 1;
        }
    }

    /// The current default-method map (cached; recomputed incrementally after new input).
    pub fn segments(&mut self) -> Vec<Segment> {
        if self.dirty {
            self.cache = self.compute();
            self.dirty = false;
        }
        self.cache.clone()
    }

    fn compute(&self) -> Vec<Segment> {
        let mut out = LineStore::new(self.settings.merge());
        for (_, line) in self.store.iter() {
            if self.is_static(line) {
                out.insert(line.clone());
            }
        }
        for background in self.backgrounds.values() {
            for l in &background.lines {
                out.insert(FusedLine {
                    moments: l.moments,
                    p1: l.p1,
                    p2: l.p2,
                    scans: 1,
                    last_scan: 0,
                    last_stamp: f64::NEG_INFINITY,
                    fixed: true,
                    pass_scans: 0,
                    last_pass_scan: 0,
                });
            }
        }
        out.iter()
            .map(|(_, l)| Segment {
                x1: l.p1.x,
                y1: l.p1.y,
                x2: l.p2.x,
                y2: l.p2.y,
                support: l.moments.n,
            })
            .collect()
    }

    /// Bumps whenever the map's segments change (the live stream sends a `map` message then).
    /// It counts inputs that changed the map's evidence: every moving-sensor scan,
    /// and each background that differs from the sensor's previous one.
    pub fn version(&self) -> u64 {
        self.version
    }

    /// The static points the k-means map clusters, thinned to one per grid cell:
    /// the moving sensors' static cells (see [`MapSettings::min_age_s`]) that lie on a
    /// line of the map (so people and clutter the map rejected are left out),
    /// plus the fixed sensors' background points.
    pub fn static_points(&self) -> Vec<Point2<f64>> {
        let mut verdict: HashMap<usize, bool> = HashMap::new();
        let near = self.settings.merge_distance_m;
        let mut points: Vec<Point2<f64>> = self
            .grid
            .occupied()
            .filter(|(p, c)| {
                self.cell_is_static(c)
                    && self.store.lines_near(p, near).iter().any(|id| {
                        *verdict.entry(*id).or_insert_with(|| {
                            self.store.get(*id).is_some_and(|l| self.is_static(l))
                        })
                    })
            })
            .map(|(p, _)| p)
            .collect();
        let cell = self.settings.grid_cell_m;
        let mut thinned: BTreeMap<(i64, i64), (f64, f64, f64)> = BTreeMap::new();
        for p in self.backgrounds.values().flat_map(|b| &b.points) {
            let key = ((p.x / cell).floor() as i64, (p.y / cell).floor() as i64);
            let e = thinned.entry(key).or_insert((0.0, 0.0, 0.0));
            e.0 += p.x;
            e.1 += p.y;
            e.2 += 1.0;
        }
        points.extend(thinned.values().map(|(x, y, n)| Point2::new(x / n, y / n)));
        points
    }

    /// Caps the evidence grid at about `max_bytes` (at least one chunk); beyond it the
    /// least-seen parts of the map go (see [`grid`]).
    pub fn set_max_grid_bytes(&mut self, max_bytes: usize) {
        self.grid.set_max_chunks(max_bytes / grid::CHUNK_BYTES);
    }

    /// Grid chunks dropped so far to stay within [`MapBuilder::set_max_grid_bytes`].
    pub fn dropped_grid_chunks(&self) -> u64 {
        self.grid.dropped_chunks()
    }

    /// Caps the moving sensors' fused lines at `max` (at least one); beyond it the
    /// least-seen lines go (fewest scans, then longest unseen), an eighth of the cap
    /// at a time so the sort is rare.
    pub fn set_max_lines(&mut self, max: usize) {
        self.max_lines = max.max(1);
        self.cap_lines();
    }

    /// Lines dropped so far to stay within [`MapBuilder::set_max_lines`].
    pub fn dropped_lines(&self) -> u64 {
        self.dropped_lines
    }

    fn cap_lines(&mut self) {
        let len = self.store.len();
        if len > self.max_lines {
            let count = len - self.max_lines + self.max_lines / 8;
            self.dropped_lines += self.store.drop_least_seen(count) as u64;
            self.dirty = true;
            self.version += 1;
        }
    }

    /// Memory in use, roughly: (fused lines, allocated grid cells).
    pub fn footprint(&self) -> (usize, usize) {
        (self.store.len(), self.grid.allocated_cells())
    }
}

fn pose_is_finite(p: &Isometry2<f64>) -> bool {
    p.translation
        .vector
        .iter()
        .all(|v| v.is_finite() && v.abs() < 1e7)
        && p.rotation.re.is_finite()
        && p.rotation.im.is_finite()
}

fn model_is_usable(m: &SensorModel) -> bool {
    m.angle_min.is_finite() && m.angle_increment.is_finite() && m.angle_increment != 0.0
}

#[cfg(test)]
mod tests;
