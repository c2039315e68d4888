//! Snapshots of a [`MapBuilder`]: the fused lines with their index and free
//! ids, the evidence grid, the fixed sensors' backgrounds, the scan counter,
//! the cached map and its version. Scratch buffers are rebuilt empty; the
//! settings come from the caller, and a snapshot taken with others is refused.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::fusion::LineStore;
use super::grid::EvidenceGrid;
use super::{Background, MapBuilder, MapSettings, Segment};
use crate::snapshot::{self, Kind, SnapshotError};

const KIND: Kind = Kind {
    name: "map builder",
    magic: *b"LSMB",
    // Bump when any serialised state type changes its fields or their order.
    version: 1,
};

/// The serialised state; written from borrows, read into owned values.
#[derive(Serialize, Deserialize)]
struct State<B, L, G, M, C> {
    /// The settings' postcard bytes (see the pipeline's snapshot).
    settings: B,
    store: L,
    grid: G,
    backgrounds: M,
    scan_id: u32,
    latest_stamp: f64,
    cache: C,
    dirty: bool,
    version: u64,
}

type Written<'a> = State<
    &'a [u8],
    &'a LineStore,
    &'a EvidenceGrid,
    &'a BTreeMap<usize, Background>,
    &'a [Segment],
>;

type Read = State<Vec<u8>, LineStore, EvidenceGrid, BTreeMap<usize, Background>, Vec<Segment>>;

fn settings_bytes(settings: &MapSettings) -> Vec<u8> {
    postcard::to_allocvec(settings).unwrap_or_default()
}

impl MapBuilder {
    /// The builder's whole state as versioned bytes; equal states give equal bytes.
    pub fn snapshot(&self) -> Vec<u8> {
        let settings = settings_bytes(&self.settings);
        let state: Written = State {
            settings: &settings,
            store: &self.store,
            grid: &self.grid,
            backgrounds: &self.backgrounds,
            scan_id: self.scan_id,
            latest_stamp: self.latest_stamp,
            cache: &self.cache,
            dirty: self.dirty,
            version: self.version,
        };
        snapshot::encode(KIND, &state)
    }

    /// The builder a [`MapBuilder::snapshot`] was taken of, with these settings
    /// (invalid ones replaced by the defaults, as in [`MapBuilder::new`]).
    pub fn restore(settings: MapSettings, bytes: &[u8]) -> Result<MapBuilder, SnapshotError> {
        let settings = MapBuilder::new(settings).settings;
        let state: Read = snapshot::decode(KIND, bytes)?;
        if state.settings != settings_bytes(&settings) {
            return Err(SnapshotError::Mismatch {
                kind: KIND.name,
                what: "settings",
            });
        }
        if !state.store.is_consistent() || !state.grid.is_consistent() {
            return Err(SnapshotError::Corrupt {
                kind: KIND.name,
                detail: "line store or grid indices point outside their tables".into(),
            });
        }
        Ok(MapBuilder {
            settings,
            store: state.store,
            grid: state.grid,
            backgrounds: state.backgrounds,
            scan_id: state.scan_id,
            latest_stamp: state.latest_stamp,
            cache: state.cache,
            dirty: state.dirty,
            version: state.version,
            returns: Vec::new(),
            extracted: Vec::new(),
            crossings: Vec::new(),
            // The caps are the caller's, like the grid's (set again after a restore).
            max_lines: usize::MAX,
            dropped_lines: 0,
        })
    }
}
