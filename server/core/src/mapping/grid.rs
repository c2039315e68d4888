//! Hit evidence of moving sensors on a sparse square grid.
//!
//! Each cell counts the distinct scans whose returns fell into it, when it was
//! first and last hit, how many scans saw through a mapped line there, and the
//! mean of its returns. Whether a line is static is read from the cells along
//! it (several scans over some time, rarely seen through: a person's path is
//! seen through again and again), and the cell means are the thinned static points. The grid
//! is stored in chunks created on first touch, so memory grows with the area
//! seen, not with time. Counts saturate.
//!
//! The area seen is up to the client (a sensor's pose travels with its scans),
//! so the chunks are capped ([`EvidenceGrid::set_max_chunks`]): a new chunk
//! beyond the cap first drops the least-seen eighth of the chunks (fewest
//! scans hitting them; ties by chunk coordinates), counted in
//! [`EvidenceGrid::dropped_chunks`]. The map degrades where it was seen least
//! and stays deterministic. The cap is the service's, not part of a snapshot.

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
    /// Most chunks kept (see the module doc).
    #[serde(skip, default = "no_cap")]
    max_chunks: usize,
    /// Chunks dropped to stay within `max_chunks`.
    #[serde(skip)]
    dropped_chunks: u64,
    /// Scan hits per chunk, aligned with `chunks` (recounted from the cells after a
    /// restore), so that finding the least-seen chunks reads no cells.
    #[serde(skip)]
    chunk_hits: Vec<u64>,
}

fn no_cap() -> usize {
    usize::MAX
}

/// Bytes of one chunk's cells.
pub const CHUNK_BYTES: usize = (CHUNK * CHUNK) as usize * std::mem::size_of::<Cell>();

impl EvidenceGrid {
    pub fn new(cell: f64) -> Self {
        Self {
            cell,
            index: CellMap::default(),
            chunks: Vec::new(),
            max_chunks: no_cap(),
            dropped_chunks: 0,
            chunk_hits: Vec::new(),
        }
    }

    /// Recounts `chunk_hits` when it is not aligned with the chunks (after a restore).
    fn align_chunk_hits(&mut self) {
        if self.chunk_hits.len() != self.chunks.len() {
            self.chunk_hits = self
                .chunks
                .iter()
                .map(|(_, cells)| cells.iter().map(|x| u64::from(x.hit_scans)).sum())
                .collect();
        }
    }

    /// Keeps at most `max` chunks (at least one); see the module doc.
    pub fn set_max_chunks(&mut self, max: usize) {
        self.max_chunks = max.max(1);
        if self.chunks.len() > self.max_chunks {
            self.drop_least_seen(self.chunks.len() - self.max_chunks);
        }
    }

    /// Chunks dropped so far to stay within the cap.
    pub fn dropped_chunks(&self) -> u64 {
        self.dropped_chunks
    }

    /// Drops the `count` chunks hit by the fewest scans, keeping the creation order
    /// of the others.
    fn drop_least_seen(&mut self, count: usize) {
        self.align_chunk_hits();
        let mut seen: Vec<(u64, (i64, i64))> = self
            .chunk_hits
            .iter()
            .zip(&self.chunks)
            .map(|(hits, (c, _))| (*hits, *c))
            .collect();
        seen.sort_unstable();
        let gone: std::collections::BTreeSet<(i64, i64)> =
            seen.iter().take(count).map(|(_, c)| *c).collect();
        let mut keep = self.chunks.iter().map(|(c, _)| !gone.contains(c));
        self.chunk_hits.retain(|_| keep.next().unwrap_or(false));
        self.chunks.retain(|(c, _)| !gone.contains(c));
        self.index.clear();
        for (i, (c, _)) in self.chunks.iter().enumerate() {
            self.index.insert(*c, i);
        }
        self.dropped_chunks += gone.len() as u64;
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
        self.align_chunk_hits();
        if let Some(i) = self.index.get(&c) {
            return *i;
        }
        if self.chunks.len() >= self.max_chunks {
            // An eighth at once, so that a flood of new places does not scan every
            // chunk for each one.
            let count = (self.max_chunks / 8).max(1).min(self.chunks.len());
            self.drop_least_seen(count);
        }
        let i = self.chunks.len();
        self.chunks.push((
            c,
            vec![Cell::default(); (CHUNK * CHUNK) as usize].into_boxed_slice(),
        ));
        self.chunk_hits.push(0);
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
            self.chunk_hits[ci] += 1;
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

    #[test]
    fn the_least_seen_chunks_go_beyond_the_cap() {
        let mut g = EvidenceGrid::new(0.1);
        g.set_max_chunks(16);
        // A wall seen by many scans, in one chunk.
        for scan in 1..=50 {
            g.add_hit(&Point2::new(1.0, 1.0), scan, f64::from(scan));
        }
        // A flood of places each seen once, one chunk (6.4 m) apart.
        for i in 0..1000 {
            g.add_hit(
                &Point2::new(10.0 + 6.4 * f64::from(i), -50.0),
                100 + i as u32,
                100.0,
            );
            assert!(g.allocated_cells() <= 16 * (CHUNK * CHUNK) as usize);
            assert!(g.is_consistent());
        }
        assert!(g.dropped_chunks() >= 1000 - 16);
        // The wall is still there, with its evidence.
        assert_eq!(g.get(10, 10).map(|c| c.hit_scans), Some(50));
        // Deterministic: the same input gives the same grid.
        let mut again = EvidenceGrid::new(0.1);
        again.set_max_chunks(16);
        for scan in 1..=50 {
            again.add_hit(&Point2::new(1.0, 1.0), scan, f64::from(scan));
        }
        for i in 0..1000 {
            again.add_hit(
                &Point2::new(10.0 + 6.4 * f64::from(i), -50.0),
                100 + i as u32,
                100.0,
            );
        }
        let keys = |g: &EvidenceGrid| g.chunks.iter().map(|(c, _)| *c).collect::<Vec<_>>();
        assert_eq!(keys(&g), keys(&again));
    }
}
