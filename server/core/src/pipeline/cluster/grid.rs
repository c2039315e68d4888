//! The paper's area-divided clustering: the room is divided into square cells
//! (10 cm by default) and the points of each cell, from every sensor, become one
//! representative at their mean. The number of representatives of a person
//! then depends on their size, not on their distance to the sensors.

use super::{Accumulator, Representative};

/// Reusable buffers of the grid clustering (no allocation once warmed up).
#[derive(Clone, Debug, Default)]
pub struct GridClusterer {
    /// (cell x, cell y, point index) per point, sorted.
    keys: Vec<(i64, i64, u32)>,
}

impl GridClusterer {
    /// Clusters `points` (x, y, ray x, ray y, sensor) into `out`, ordered by cell.
    pub fn cluster(
        &mut self,
        points: &[(f64, f64, f64, f64, usize)],
        cell_m: f64,
        out: &mut Vec<Representative>,
    ) {
        out.clear();
        self.keys.clear();
        if !(cell_m.is_finite() && cell_m > 0.0) {
            return;
        }
        for (k, p) in points.iter().enumerate() {
            let (cx, cy) = ((p.0 / cell_m).floor(), (p.1 / cell_m).floor());
            if cx.is_finite() && cy.is_finite() && cx.abs() < 1e12 && cy.abs() < 1e12 {
                self.keys.push((cx as i64, cy as i64, k as u32));
            }
        }
        self.keys.sort_unstable();
        let mut acc = Accumulator::default();
        let mut current: Option<(i64, i64)> = None;
        for &(cx, cy, k) in &self.keys {
            if current != Some((cx, cy)) {
                out.extend(acc.representative());
                acc = Accumulator::default();
                current = Some((cx, cy));
            }
            let p = points[k as usize];
            acc.add(p.0, p.1, p.2, p.3, p.4);
        }
        out.extend(acc.representative());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_representative_per_cell_across_sensors() {
        let points = [
            (0.01, 0.01, 1.0, 0.0, 0),
            (0.03, 0.05, 1.0, 0.0, 1),
            (0.15, 0.05, 0.0, 1.0, 0),
            (-0.05, 0.05, 0.0, 1.0, 2),
        ];
        let mut clusterer = GridClusterer::default();
        let mut out = Vec::new();
        clusterer.cluster(&points, 0.1, &mut out);
        assert_eq!(out.len(), 3);
        let first = out.iter().find(|r| r.weight == 2.0).unwrap();
        assert!((first.x - 0.02).abs() < 1e-12 && (first.y - 0.03).abs() < 1e-12);
        assert_eq!(first.sensors, 0b11);
        assert!((first.ray_x - 1.0).abs() < 1e-12);
    }

    #[test]
    fn ignores_non_finite_points_and_bad_cells() {
        let points = [(f64::NAN, 0.0, 1.0, 0.0, 0), (1e300, 0.0, 1.0, 0.0, 0)];
        let mut clusterer = GridClusterer::default();
        let mut out = Vec::new();
        clusterer.cluster(&points, 0.1, &mut out);
        assert!(out.is_empty());
        clusterer.cluster(&[(0.0, 0.0, 1.0, 0.0, 0)], f64::NAN, &mut out);
        assert!(out.is_empty());
    }
}
