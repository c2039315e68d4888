//! Hit evidence of moving sensors on a sparse square grid.
//!
//! Each cell counts the distinct scans whose returns fell into it, when it was
//! first and last hit, how many scans saw through a mapped line there, and the
//! mean of its returns. Whether a line is static is read from the cells along
//! it (several scans over some time, rarely seen through: a person's path is
//! seen through again and again), and the cell means are the thinned static points. The grid
//! is stored in chunks created on first touch, so memory grows with the area
//! seen, not with time. Counts saturate.

use nalgebra::Point2;
use serde::{Deserialize, Serialize};

use super::CellMap;

/// Cells per chunk side.
const CHUNK: i64 = 64;

/// Evidence of one cell.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize)]
pub struct Cell {
    /// Distinct scans with a return in this cell.
    pub hit_scans: u32,
    /// Scan id of the last hit, to count each scan once.
    last_hit: u32,
    /// Distinct scans whose beams saw through a mapped line here.
    pub through_scans: u32,
    /// Scan id of the last see-through.
    last_through: u32,
    /// Stamp of the first hit, seconds.
    pub first_hit_stamp: f64,
    /// Stamp of the latest hit, seconds.
    pub last_hit_stamp: f64,
    /// Returns in the cell (halved with the sums when large, so the mean stays exact enough).
    returns: u32,
    /// Sum of the returns' x offsets from the cell corner, metres.
    sum_dx: f32,
    /// Sum of the returns' y offsets from the cell corner, metres.
    sum_dy: f32,
}

/// One chunk: its chunk coordinates and its cells, row by row.
type Chunk = ((i64, i64), Box<[Cell]>);

/// The sparse evidence grid.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EvidenceGrid {
    /// Cell side, metres.
    cell: f64,
    /// Chunk index by chunk coordinates.
    #[serde(with = "crate::snapshot::sorted_map")]
    index: CellMap<usize>,
    /// Chunk coordinates and cells, in creation order (deterministic iteration).
    chunks: Vec<Chunk>,
}

impl EvidenceGrid {
    pub fn new(cell: f64) -> Self {
        Self {
            cell,
            index: CellMap::default(),
            chunks: Vec::new(),
        }
    }

    /// Whether the chunk index points into the chunks and every chunk is
    /// whole (a restored snapshot must not index out of them).
    pub fn is_consistent(&self) -> bool {
        self.index.values().all(|&i| i < self.chunks.len())
            && self
                .chunks
                .iter()
                .all(|(_, cells)| cells.len() == (CHUNK * CHUNK) as usize)
    }

    /// Cell side, metres.
    pub fn cell_size(&self) -> f64 {
        self.cell
    }

    /// Number of allocated cells (for memory bounds).
    pub fn allocated_cells(&self) -> usize {
        self.chunks.len() * (CHUNK * CHUNK) as usize
    }

    /// Cell coordinates of a point.
    pub fn key(&self, p: &Point2<f64>) -> (i64, i64) {
        (
            (p.x / self.cell).floor() as i64,
            (p.y / self.cell).floor() as i64,
        )
    }

    fn chunk_of(ix: i64, iy: i64) -> ((i64, i64), usize) {
        let c = (ix.div_euclid(CHUNK), iy.div_euclid(CHUNK));
        let local = (iy.rem_euclid(CHUNK) * CHUNK + ix.rem_euclid(CHUNK)) as usize;
        (c, local)
    }

    fn chunk_mut(&mut self, c: (i64, i64)) -> usize {
        if let Some(i) = self.index.get(&c) {
            return *i;
        }
        let i = self.chunks.len();
        self.chunks.push((
            c,
            vec![Cell::default(); (CHUNK * CHUNK) as usize].into_boxed_slice(),
        ));
        self.index.insert(c, i);
        i
    }

    /// The cell at cell coordinates, if allocated.
    pub fn get(&self, ix: i64, iy: i64) -> Option<&Cell> {
        let (c, local) = Self::chunk_of(ix, iy);
        self.index.get(&c).map(|i| &self.chunks[*i].1[local])
    }

    /// Records a return of scan `scan_id` at `p`.
    pub fn add_hit(&mut self, p: &Point2<f64>, scan_id: u32, stamp: f64) {
        let (ix, iy) = self.key(p);
        let (c, local) = Self::chunk_of(ix, iy);
        let ci = self.chunk_mut(c);
        let corner = (ix as f64 * self.cell, iy as f64 * self.cell);
        let cell = &mut self.chunks[ci].1[local];
        if cell.last_hit != scan_id {
            if cell.hit_scans == 0 {
                cell.first_hit_stamp = stamp;
            }
            cell.last_hit = scan_id;
            cell.last_hit_stamp = stamp;
            cell.hit_scans = cell.hit_scans.saturating_add(1);
        }
        if cell.returns >= 1 << 16 {
            cell.returns /= 2;
            cell.sum_dx *= 0.5;
            cell.sum_dy *= 0.5;
        }
        cell.returns += 1;
        cell.sum_dx += (p.x - corner.0) as f32;
        cell.sum_dy += (p.y - corner.1) as f32;
    }

    /// Records that a beam of scan `scan_id` saw through a mapped line at `p`.
    pub fn add_through(&mut self, p: &Point2<f64>, scan_id: u32) {
        let (ix, iy) = self.key(p);
        let (c, local) = Self::chunk_of(ix, iy);
        let ci = self.chunk_mut(c);
        let cell = &mut self.chunks[ci].1[local];
        if cell.last_through != scan_id {
            cell.last_through = scan_id;
            cell.through_scans = cell.through_scans.saturating_add(1);
        }
    }

    /// Whether any of the 3 × 3 cells around `p` satisfies `test`.
    pub fn any_near(&self, p: &Point2<f64>, test: impl Fn(&Cell) -> bool) -> bool {
        let (cx, cy) = self.key(p);
        let (lx, ly) = (cx.rem_euclid(CHUNK), cy.rem_euclid(CHUNK));
        if (1..CHUNK - 1).contains(&lx) && (1..CHUNK - 1).contains(&ly) {
            // All nine cells in one chunk: one lookup.
            let (c, _) = Self::chunk_of(cx, cy);
            let Some(i) = self.index.get(&c) else {
                return false;
            };
            let cells = &self.chunks[*i].1;
            return (ly - 1..=ly + 1)
                .any(|y| (lx - 1..=lx + 1).any(|x| test(&cells[(y * CHUNK + x) as usize])));
        }
        (cx.saturating_sub(1)..=cx.saturating_add(1)).any(|ix| {
            (cy.saturating_sub(1)..=cy.saturating_add(1))
                .any(|iy| self.get(ix, iy).is_some_and(&test))
        })
    }

    /// Each cell with returns: its mean return and its evidence, in a deterministic order.
    pub fn occupied(&self) -> impl Iterator<Item = (Point2<f64>, &Cell)> + '_ {
        self.chunks.iter().flat_map(move |((cx, cy), cells)| {
            cells.iter().enumerate().filter_map(move |(local, cell)| {
                if cell.returns == 0 {
                    return None;
                }
                let ix = cx * CHUNK + local as i64 % CHUNK;
                let iy = cy * CHUNK + local as i64 / CHUNK;
                let n = cell.returns as f64;
                Some((
                    Point2::new(
                        ix as f64 * self.cell + cell.sum_dx as f64 / n,
                        iy as f64 * self.cell + cell.sum_dy as f64 / n,
                    ),
                    cell,
                ))
            })
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hits_count_each_scan_once_and_average() {
        let mut g = EvidenceGrid::new(0.1);
        g.add_hit(&Point2::new(0.31, 0.52), 3, 10.0);
        g.add_hit(&Point2::new(0.33, 0.54), 3, 10.0);
        g.add_hit(&Point2::new(-6.41, 0.52), 4, 11.0);
        g.add_hit(&Point2::new(-6.41, 0.52), 5, 12.5);
        g.add_through(&Point2::new(-6.41, 0.52), 6);
        g.add_through(&Point2::new(-6.41, 0.52), 6);
        let occ: Vec<_> = g.occupied().collect();
        assert_eq!(occ.len(), 2);
        assert!((occ[0].0 - Point2::new(0.32, 0.53)).norm() < 1e-6);
        assert_eq!(occ[0].1.hit_scans, 1);
        let c = occ[1].1;
        assert_eq!((c.hit_scans, c.through_scans), (2, 1));
        assert_eq!((c.first_hit_stamp, c.last_hit_stamp), (11.0, 12.5));
        assert!(g.any_near(&Point2::new(0.25, 0.45), |c| c.hit_scans == 1));
        // Across a chunk border (cells -64 and -65).
        assert!(g.any_near(&Point2::new(-6.35, 0.55), |c| c.hit_scans == 2));
        assert!(!g.any_near(&Point2::new(3.0, 3.0), |c| c.hit_scans > 0));
    }
}
