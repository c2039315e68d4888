//! Snapshots of a [`RoomPipeline`]: its whole state as bytes, and a pipeline
//! restored from them that goes on exactly as the original would have.
//!
//! The state is every stage's memory: each sensor's beam filter and
//! background, the fusion's pending frames and stamps, the tracker (tracks
//! with their covariances, the next id), the recent track positions that
//! protect the background, and the search for people standing from the first
//! scan while it is pending, and the bump detection's windows and references. Buffers that are only reused capacity, and what
//! follows from the sensors (beam direction tables), are rebuilt. The
//! settings and the sensors' ids and models are not restored from the bytes:
//! they come from the caller, and a snapshot taken with others is refused
//! (poses may differ: a calibration applies from the next scan, as live).

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use super::background::Background;
use super::beam_filter::BeamFilter;
use super::bump::BumpMonitor;
use super::foreground::BeamDirections;
use super::fusion::Fusion;
use super::standing::StandingSearch;
use super::tracker::Tracker;
use super::{FrameScratch, RoomPipeline, SensorState, Settings, TrackSnapshot, sanitize};
use crate::sensor::{Sensor, SensorModel};
use crate::snapshot::{self, Kind, SnapshotError};

const KIND: Kind = Kind {
    name: "room pipeline",
    magic: *b"LSRP",
    // Bump when any serialised state type changes its fields or their order.
    version: 5,
};

/// What the state was computed for, as postcard bytes: the settings, and each
/// sensor's id and model. Kept as bytes, so a change of those types' layout
/// shows as a mismatch instead of misreading the state behind it.
fn settings_bytes(settings: &Settings) -> Vec<u8> {
    postcard::to_allocvec(settings).unwrap_or_default()
}

fn sensors_bytes(sensors: &[Sensor]) -> Vec<u8> {
    let sensors: Vec<(&str, &SensorModel)> =
        sensors.iter().map(|s| (s.id.as_str(), &s.model)).collect();
    postcard::to_allocvec(&sensors).unwrap_or_default()
}

/// Per sensor: stages 1 and 2.
#[derive(Serialize, Deserialize)]
struct SensorMemory<F, B> {
    filter: F,
    background: B,
}

/// The serialised state; written from borrows, read into owned values.
#[derive(Serialize, Deserialize)]
struct State<C, S, F, T, R, P, B> {
    /// [`settings_bytes`].
    settings: C,
    /// [`sensors_bytes`].
    sensor_models: C,
    sensors: S,
    fusion: F,
    tracker: T,
    recent_tracks: R,
    standing: P,
    bump: B,
}

type Written<'a> = State<
    &'a [u8],
    Vec<SensorMemory<&'a BeamFilter, &'a Background>>,
    &'a Fusion,
    &'a Tracker,
    &'a VecDeque<TrackSnapshot>,
    &'a StandingSearch,
    &'a BumpMonitor,
>;

type Read = State<
    Vec<u8>,
    Vec<SensorMemory<BeamFilter, Background>>,
    Fusion,
    Tracker,
    VecDeque<TrackSnapshot>,
    StandingSearch,
    BumpMonitor,
>;

impl RoomPipeline {
    /// The pipeline's whole state as versioned bytes; equal states give equal
    /// bytes. [`RoomPipeline::restore`] turns them back into a pipeline whose
    /// every later frame is bit for bit the one this pipeline would produce.
    pub fn snapshot(&self) -> Vec<u8> {
        let (settings, sensor_models) =
            (settings_bytes(&self.settings), sensors_bytes(&self.sensors));
        let state: Written = State {
            settings: &settings,
            sensor_models: &sensor_models,
            sensors: self
                .states
                .iter()
                .map(|s| SensorMemory {
                    filter: &s.filter,
                    background: &s.background,
                })
                .collect(),
            fusion: &self.fusion,
            tracker: &self.tracker,
            recent_tracks: &self.snapshots,
            standing: &self.standing,
            bump: &self.bump,
        };
        snapshot::encode(KIND, &state)
    }

    /// The pipeline a [`RoomPipeline::snapshot`] was taken of, for these
    /// sensors and settings (settings are sanitised as in [`RoomPipeline::new`]).
    /// Refuses bytes of another format version, corrupt bytes, and snapshots
    /// taken with other settings or other sensor ids or models.
    pub fn restore(
        sensors: Vec<Sensor>,
        settings: Settings,
        bytes: &[u8],
    ) -> Result<RoomPipeline, SnapshotError> {
        let settings = sanitize(settings);
        let state: Read = snapshot::decode(KIND, bytes)?;
        let mismatch = |what| SnapshotError::Mismatch {
            kind: KIND.name,
            what,
        };
        if state.settings != settings_bytes(&settings) {
            return Err(mismatch("settings"));
        }
        if state.sensor_models != sensors_bytes(&sensors) {
            return Err(mismatch("sensors"));
        }
        let consistent = state.sensors.len() == sensors.len()
            && state.sensors.iter().zip(&sensors).all(|(m, s)| {
                m.filter.estimate().len() == s.model.beam_count
                    && m.background.ranges().len() == s.model.beam_count
            })
            && state.fusion.sensor_count() == sensors.len();
        if !consistent {
            return Err(SnapshotError::Corrupt {
                kind: KIND.name,
                detail: "per-sensor state does not match the sensors' beam counts".into(),
            });
        }
        let states = state
            .sensors
            .into_iter()
            .zip(&sensors)
            .map(|(m, s)| SensorState {
                filter: m.filter,
                background: m.background,
                directions: BeamDirections::new(&s.model),
                foreground: Vec::with_capacity(s.model.beam_count),
            })
            .collect();
        Ok(RoomPipeline {
            sensors,
            settings,
            states,
            fusion: state.fusion,
            tracker: state.tracker,
            snapshots: state.recent_tracks,
            standing: state.standing,
            bump: state.bump,
            bump_phase: 0.0,
            scratch: FrameScratch::default(),
        })
    }
}
