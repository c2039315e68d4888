//! The paper's area-divided clustering: the room is divided into square cells
//! (10 cm by default) and the points of each cell, from every sensor, become one
//! representative at their mean. The number of representatives of a person
//! then depends on their size, not on their distance to the sensors.

use super::{Accumulator, ClusterPoint, Representative};

/// Reusable buffers of the grid clustering (no allocation once warmed up).
#[derive(Clone, Debug, Default)]
pub struct GridClusterer {
    /// (claiming track, cell x, cell y, point index) per point, sorted.
    keys: Vec<(u64, i64, i64, u32)>,
}

impl GridClusterer {
    /// Clusters `points` into `out`, ordered by claiming track and cell; points
    /// claimed by different tracks never share a representative.
    pub fn cluster(&mut self, points: &[ClusterPoint], cell_m: f64, out: &mut Vec<Representative>) {
        out.clear();
        self.keys.clear();
        if !(cell_m.is_finite() && cell_m > 0.0) {
            return;
        }
        for (k, p) in points.iter().enumerate() {
            let (cx, cy) = ((p.x / cell_m).floor(), (p.y / cell_m).floor());
            if cx.is_finite() && cy.is_finite() && cx.abs() < 1e12 && cy.abs() < 1e12 {
                let track = p.track.map_or(u64::MAX, |t| t as u64);
                self.keys.push((track, cx as i64, cy as i64, k as u32));
            }
        }
        self.keys.sort_unstable();
        let mut acc = Accumulator::default();
        let mut current: Option<(u64, i64, i64)> = None;
        for &(track, cx, cy, k) in &self.keys {
            if current != Some((track, cx, cy)) {
                out.extend(acc.representative());
                acc = Accumulator::default();
                current = Some((track, cx, cy));
            }
            acc.add(&points[k as usize]);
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
            ClusterPoint::new(0.01, 0.01, 1.0, 0.0, 0),
            ClusterPoint::new(0.03, 0.05, 1.0, 0.0, 1),
            ClusterPoint::new(0.15, 0.05, 0.0, 1.0, 0),
            ClusterPoint::new(-0.05, 0.05, 0.0, 1.0, 2),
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
        let points = [
            ClusterPoint::new(f64::NAN, 0.0, 1.0, 0.0, 0),
            ClusterPoint::new(1e300, 0.0, 1.0, 0.0, 0),
        ];
        let mut clusterer = GridClusterer::default();
        let mut out = Vec::new();
        clusterer.cluster(&points, 0.1, &mut out);
        assert!(out.is_empty());
        clusterer.cluster(
            &[ClusterPoint::new(0.0, 0.0, 1.0, 0.0, 0)],
            f64::NAN,
            &mut out,
        );
        assert!(out.is_empty());
    }

    #[test]
    fn points_of_different_tracks_never_share_a_cell() {
        let mut a = ClusterPoint::new(0.01, 0.01, 1.0, 0.0, 0);
        let mut b = ClusterPoint::new(0.02, 0.02, 1.0, 0.0, 0);
        a.track = Some(0);
        b.track = Some(1);
        let mut out = Vec::new();
        GridClusterer::default().cluster(&[a, b], 0.1, &mut out);
        assert_eq!(out.len(), 2);
        assert_eq!((out[0].track, out[1].track), (Some(0), Some(1)));
    }
}
