//! People localization for one room: scans in, fused frames of tracked people out.
//!
//! The stages, in data-flow order, each in its own module:
//! 1. [`beam_filter`]: per-beam Kalman filter with the abrupt-change reset;
//! 2. [`background`]: per-beam static background (farthest stable range),
//!    absorbing only untracked static objects; [`standing`] finds people
//!    standing in it from the first scan;
//! 3. [`foreground`]: foreground returns into the room frame, each with its beam time;
//! 4. [`cluster`]: area-divided grid (default) or mean shift representatives,
//!    segmented into person candidates;
//! 5. [`ellipse`]: torso centre by incomplete-ellipse fit;
//! 6. [`fusion`]: scans of all sensors gathered into frames on a grid of scan time
//!    (a sensor silent for `sensor_down_s` is declared down and not waited for);
//! 7. [`tracker`]: constant-velocity Kalman tracks with Hungarian assignment
//!    ([`assignment`]).
//!
//! Stages 1–3 run per sensor as each scan arrives; 4, 5 and 7 run per fused
//! frame. The only feedback, tracked people protecting their beams from the
//! background, is read from the frame at least `fusion_lag_s + frame_interval_s`
//! older than the scan, which every feeding order has emitted by then: so
//! the frames depend on the scans and their stamps only, not on how the scans
//! of different sensors interleave (as long as no sensor lags the newest scan
//! by more than `fusion_lag_s`).
//!
//! Furniture: a static object not on a protecting track for `furniture_absorb_s`
//! becomes background. A track protects its returns while it is young or once it
//! has moved (a person who walked in, then stands for minutes, stays a person);
//! a track that never moved more than `furniture_still_m` (an object put down and
//! left) stops protecting at `furniture_absorb_s` of age. So a person who appears
//! in place and never moves at all is taken for furniture after about twice
//! `furniture_absorb_s`.
//!
//! Standing from the first scan: with `standing_start = people` (the default),
//! the first `standing_start_s` of scans are searched once for people already
//! standing still ([`standing`]: torso-sized, elliptic, curved to every sensor
//! that sees them), whose beams are then held in the background and tracked
//! from the start; the background behind them is repaired when they step away.
//! `standing_start = furniture` takes everything present at the start for
//! background (a person standing there is found once they move).
//!
//! Settings: [`Settings`] is one table (doc, name, type, default, range, unit per
//! field, see [`crate::settings`]); the torso size rules are its cross-field checks.
//!
//! Bumped sensors ([`bump`]): every `bump_check_s` of scan time each sensor's
//! static view is registered against the other sensors' (scene registration);
//! a consistent offset beyond `bump_offset_m` / `bump_angle_rad` raises a
//! [`bump::BumpChange`] in [`ScanOutput::sensor_bumps`].
//!
//! Carried objects: a moving track whose segment reaches farther along its
//! walking direction than a torso can (a box held ahead) gathers evidence
//! ([`tracker::Track::carry_evidence_s`]); once it has shown for
//! [`tracker::CARRY_EVIDENCE_S`], only the segment's rear part, a torso deep
//! from its back, enters the torso fit. (Something carried behind, or a box
//! seen only from ahead, still biases the fit.)
//!
//! Reported people: confirmed tracks; a confirmed track that is momentarily
//! unseen is reported at its predicted position for `track_report_coast_s`,
//! or for up to `track_occluded_coast_s` while other reported people hide it
//! from every sensor that delivers scans (a person walking behind others in a
//! crowd, who has not left), and keeps its id for `track_delete_s`.

pub mod assignment;
pub mod background;
pub mod beam_filter;
pub mod bump;
pub mod cluster;
pub mod ellipse;
pub mod foreground;
pub mod fusion;
mod snapshot;
pub mod standing;
pub mod tracker;

use std::collections::VecDeque;

use nalgebra::{Isometry2, Point2};
use serde::{Deserialize, Serialize};

use crate::sensor::{Scan, Sensor, point_in_sensor};
pub use crate::settings::SettingError;
use crate::settings::{Bounds, Checked, SettingValue, above, closed, declare_settings};
use background::{Background, BackgroundParams};
use beam_filter::{BeamFilter, BeamFilterParams};
use cluster::grid::GridClusterer;
use cluster::segment::{Segment, Segmenter};
use cluster::{ClusterPoint, Representative};
use ellipse::TorsoModel;
use foreground::{BeamDirections, ForegroundPoint};
pub use fusion::SensorChange;
use fusion::{Fusion, PendingFrame};
use tracker::{Detection, TrackStatus, Tracker, TrackerParams};

/// What the pipeline makes of what stands still in the room from the first scan.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum StandingStart {
    /// Person-like shapes are tracked from the start (see [`standing`]).
    #[default]
    People,
    /// Everything is background until it moves (the furniture rule).
    Furniture,
}

impl SettingValue for StandingStart {
    fn checked(&self) -> Checked {
        Checked::Choice
    }
}

/// How foreground points become representatives.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum ClusterMethod {
    /// The paper's area-divided mode: one representative per grid cell across all sensors.
    #[default]
    Grid,
    /// The paper's Table 1 mean shift (bandwidth and ε from the settings); slower.
    MeanShift,
}

declare_settings! {
    /// Every tunable of the pipeline, with defaults for UTM-30LX rooms. Stored per room.
    pub struct Settings {
        /// How foreground points are clustered: `grid` (default) or `mean_shift`.
        cluster_method: ClusterMethod = ClusterMethod::Grid, Bounds::Any, "";
        /// Process noise of the per-beam Kalman filter per scan, metres (Q = σ²).
        beam_process_sigma_m: f64 = 0.05, closed(0.0, 1.0), "m";
        /// Fixed part of the beam filter's reset threshold (eq. 4), metres: a larger change resets the estimate to the measurement.
        beam_reset_threshold_m: f64 = 0.03, closed(0.0, 10.0), "m";
        /// Range-dependent part of the reset threshold, in measurement standard deviations (`SensorModel::range_sigma`).
        beam_reset_sigmas: f64 = 2.0, closed(0.0, 100.0), "σ";
        /// Scan time after a sensor's first scan until its background counts as learned, seconds.
        background_learn_s: f64 = 2.0, closed(0.0, 3600.0), "s";
        /// How long a farther range must hold before it replaces the background (a person present from the start stepping away), seconds.
        background_stable_s: f64 = 0.25, closed(0.0, 60.0), "s";
        /// Time constant of the slow background update where the range is within the margin, seconds.
        background_tau_s: f64 = 60.0, closed(0.1, 1.0e6), "s";
        /// A return closer than the background by more than this is foreground, metres.
        background_margin_m: f64 = 0.10, closed(0.0, 5.0), "m";
        /// Two ranges of one beam within this count as the same surface (background stability tests), metres.
        background_same_surface_m: f64 = 0.05, closed(0.001, 5.0), "m";
        /// A static object not on a confirmed track for this long becomes background (moved furniture), seconds.
        furniture_absorb_s: f64 = 30.0, closed(0.1, 1.0e6), "s";
        /// A track that never moved farther than this from where it appeared (an object put down
        /// and left, not a person who walked in) stops protecting its returns once it is
        /// `furniture_absorb_s` old, so such an object becomes background after at most twice
        /// `furniture_absorb_s`, metres.
        furniture_still_m: f64 = 0.3, closed(0.0, 10.0), "m";
        /// What stands still in the room from the first scan: `people` (default) tracks what
        /// looks like a person (torso-sized, elliptic, curved to every sensor; see
        /// [`standing`]) from the start; `furniture` takes everything present at the start
        /// for background.
        standing_start: StandingStart = StandingStart::People, Bounds::Any, "";
        /// Scan time after a sensor's first scan at which its ranges are searched for people
        /// standing still (a few scans, to smooth the noise), seconds.
        standing_start_s: f64 = 0.075, closed(0.0, 10.0), "s";
        /// A standing person must be seen by at least this many sensors.
        standing_min_sensors: usize = 2, closed(1.0, 64.0), "sensors";
        /// Largest RMS distance of a standing person's returns to the fitted torso, metres.
        standing_fit_rms_m: f64 = 0.03, closed(0.001, 1.0), "m";
        /// Returns of one sensor within this RMS of a straight line, or of two meeting at a
        /// corner, are a flat face: furniture, not a person, metres.
        standing_flat_rms_m: f64 = 0.012, closed(0.0, 1.0), "m";
        /// Returns within this of a confirmed track are never absorbed into the background, metres.
        track_protect_radius_m: f64 = 0.5, closed(0.0, 5.0), "m";
        /// Side of the square cells of the area-divided clustering, metres (the paper's 10 cm).
        grid_cell_m: f64 = 0.10, closed(0.005, 1.0), "m";
        /// Radius of the flat kernel of mean shift clustering, metres.
        mean_shift_bandwidth_m: f64 = 0.10, closed(0.005, 1.0), "m";
        /// Mean shift stops when a shift is shorter than this (the paper's ε), metres.
        mean_shift_epsilon_m: f64 = 0.001, closed(1.0e-7, 0.5), "m";
        /// Representatives closer than this belong to the same new person candidate, metres.
        segment_gap_m: f64 = 0.20, closed(0.01, 2.0), "m";
        /// A tracked person claims the representatives within this of their predicted centre, metres.
        segment_claim_radius_m: f64 = 0.45, closed(0.05, 2.0), "m";
        /// A foreground return needs a neighbouring beam within this range difference, metres
        /// (drops lone returns: mixed pixels at depth edges, dust).
        foreground_neighbour_m: f64 = 0.05, closed(0.001, 10.0), "m";
        /// A person candidate needs at least this many foreground points.
        segment_min_points: usize = 6, closed(1.0, 1.0e6), "points";
        /// A candidate longer than this along its main axis is split in two (people side by side), metres.
        segment_split_m: f64 = 0.85, closed(0.1, 10.0), "m";
        /// Typical torso half-width (half the shoulder width), metres.
        torso_half_width_m: f64 = 0.225, closed(0.05, 1.0), "m";
        /// Typical torso half-depth (chest to back), metres.
        torso_half_depth_m: f64 = 0.13, closed(0.03, 1.0), "m";
        /// Standard deviation of the torso size prior, metres.
        torso_size_sigma_m: f64 = 0.03, closed(0.001, 1.0), "m";
        /// Smallest torso half-width the fit accepts, metres.
        torso_half_width_min_m: f64 = 0.15, closed(0.01, 1.0), "m";
        /// Largest torso half-width the fit accepts, metres.
        torso_half_width_max_m: f64 = 0.32, closed(0.01, 2.0), "m";
        /// Smallest torso half-depth the fit accepts, metres.
        torso_half_depth_min_m: f64 = 0.08, closed(0.01, 1.0), "m";
        /// Largest torso half-depth the fit accepts, metres.
        torso_half_depth_max_m: f64 = 0.2, closed(0.01, 2.0), "m";
        /// Standard deviation of a representative's distance to the torso outline, metres.
        fit_point_sigma_m: f64 = 0.01, closed(1.0e-4, 1.0), "m";
        /// Points of a tracked person farther than this outside the predicted torso outline,
        /// beside the shoulders, are taken for arms and dropped before the fit, metres (0 = keep).
        arm_reject_margin_m: f64 = 0.01, closed(0.0, 1.0), "m";
        /// How far beyond the torso outline an arm (swinging forward or back) reaches, metres.
        arm_reach_m: f64 = 0.16, closed(0.0, 1.0), "m";
        /// Scale of the fit's Cauchy loss, metres: points farther off the outline (arms) lose weight.
        fit_robust_m: f64 = 0.03, closed(1.0e-4, 1.0), "m";
        /// Gauss-Newton iterations of the torso fit.
        fit_iterations: usize = 8, closed(1.0, 200.0), "iterations";
        /// Longest a frame waits for a silent sensor, seconds of scan time.
        fusion_lag_s: f64 = 0.25, above(0.0, 10.0), "s";
        /// A sensor whose newest scan is this much older than the newest scan of any sensor is
        /// declared down: frames stop waiting for it until its next scan, seconds of scan time.
        sensor_down_s: f64 = 1.0, above(0.0, 3600.0), "s";
        /// Spacing of the fused frames on the grid of scan time, seconds.
        frame_interval_s: f64 = 0.025, closed(0.001, 1.0), "s";
        /// Assignment gate around a freshly updated track, metres.
        track_gate_m: f64 = 0.5, closed(0.01, 5.0), "m";
        /// The gate of a coasting track grows by this speed times its time unseen (up to 3 × the gate), metres per second.
        track_reacquire_speed_mps: f64 = 0.7, closed(0.0, 10.0), "m/s";
        /// Standard deviation of the white-noise acceleration of the constant-velocity model, m/s².
        track_accel_sigma_mps2: f64 = 4.0, closed(0.001, 100.0), "m/s²";
        /// Standard deviation of a torso fit seen by several sensors, metres (doubled for one sensor).
        track_measurement_sigma_m: f64 = 0.01, closed(1.0e-4, 1.0), "m";
        /// Detections needed to confirm a track (and give it an id).
        track_confirm_hits: u32 = 3, closed(1.0, 1000.0), "detections";
        /// A tentative track unseen for longer is deleted, seconds.
        track_tentative_miss_s: f64 = 0.1, closed(0.0, 10.0), "s";
        /// A confirmed track unseen for longer is deleted, seconds (its id survives shorter occlusions).
        track_delete_s: f64 = 2.0, closed(0.0, 600.0), "s";
        /// An unseen confirmed track is still reported, at its predicted position, for this long, seconds.
        track_report_coast_s: f64 = 0.2, closed(0.0, 600.0), "s";
        /// An unseen confirmed track that other reported people hide from every sensor is reported for up to this long, seconds (a person walking behind others in a crowd); the track ends at `track_delete_s` in any case.
        track_occluded_coast_s: f64 = 1.0, closed(0.0, 600.0), "s";
        /// A tentative track this close to another track is a duplicate and is dropped, metres; of two reported tracks closer than 0.75 × this, the one seen less recently is dropped.
        track_merge_m: f64 = 0.4, closed(0.0, 5.0), "m";
        /// Learning rate of a person's torso size from multi-sensor fits (0 to 1).
        track_shape_rate: f64 = 0.02, closed(0.0, 1.0), "";
        /// Window of scan time over which each sensor's static view is averaged and checked for a bump (registered against the other sensors' views), seconds; 0 = no bump detection.
        bump_check_s: f64 = 2.0, closed(0.0, 3600.0), "s";
        /// A sensor whose view is offset by more than this from its registered position is bumped, metres.
        bump_offset_m: f64 = 0.02, closed(0.001, 10.0), "m";
        /// A sensor whose view is turned by more than this from its registered angle is bumped, radians (0.5°).
        bump_angle_rad: f64 = 0.0087, closed(1.0e-5, 1.0), "rad";
        /// Consecutive windows over (or within) the bounds that raise (or clear) a bump warning.
        bump_checks: u32 = 2, closed(1.0, 1000.0), "windows";
    }
    cross_field: torso_range_errors;
}

impl SettingValue for ClusterMethod {
    fn checked(&self) -> Checked {
        Checked::Choice
    }
}

impl Settings {
    /// The rules that tie the torso size to its accepted range.
    fn torso_range_errors(&self, errors: &mut Vec<SettingError>) {
        if self.torso_half_width_min_m > self.torso_half_width_max_m {
            errors.push(SettingError {
                field: "torso_half_width_min_m",
                detail: "must not exceed torso_half_width_max_m".into(),
            });
        }
        if self.torso_half_depth_min_m > self.torso_half_depth_max_m {
            errors.push(SettingError {
                field: "torso_half_depth_min_m",
                detail: "must not exceed torso_half_depth_max_m".into(),
            });
        }
        if !(self.torso_half_width_m >= self.torso_half_width_min_m
            && self.torso_half_width_m <= self.torso_half_width_max_m)
        {
            errors.push(SettingError {
                field: "torso_half_width_m",
                detail: "must lie within [torso_half_width_min_m, torso_half_width_max_m]".into(),
            });
        }
        if !(self.torso_half_depth_m >= self.torso_half_depth_min_m
            && self.torso_half_depth_m <= self.torso_half_depth_max_m)
        {
            errors.push(SettingError {
                field: "torso_half_depth_m",
                detail: "must lie within [torso_half_depth_min_m, torso_half_depth_max_m]".into(),
            });
        }
    }

    fn beam_filter_params(&self) -> BeamFilterParams {
        BeamFilterParams {
            process_sigma_m: self.beam_process_sigma_m,
            reset_threshold_m: self.beam_reset_threshold_m,
            reset_sigmas: self.beam_reset_sigmas,
        }
    }

    fn background_params(&self) -> BackgroundParams {
        BackgroundParams {
            learn_s: self.background_learn_s,
            stable_s: self.background_stable_s,
            absorb_s: self.furniture_absorb_s,
            tau_s: self.background_tau_s,
            margin_m: self.background_margin_m,
            same_surface_m: self.background_same_surface_m,
        }
    }

    /// The standing-person search's parameters from these settings.
    pub fn standing_params(&self) -> standing::StandingParams {
        standing::StandingParams {
            continuity_m: 0.08,
            margin_m: self.background_margin_m,
            beside_m: self.arm_reach_m + 0.05,
            width_range_m: (
                2.0 * self.torso_half_depth_min_m,
                2.0 * (self.torso_half_width_max_m + self.arm_reach_m),
            ),
            min_points: self.segment_min_points,
            min_sensors: self.standing_min_sensors,
            max_fit_rms_m: self.standing_fit_rms_m,
            flat_rms_m: self.standing_flat_rms_m,
        }
    }

    /// The torso fit's parameters from these settings.
    pub fn torso_model(&self) -> TorsoModel {
        TorsoModel {
            half_width_m: self.torso_half_width_m,
            half_depth_m: self.torso_half_depth_m,
            size_sigma_m: self.torso_size_sigma_m,
            half_width_range_m: (self.torso_half_width_min_m, self.torso_half_width_max_m),
            half_depth_range_m: (self.torso_half_depth_min_m, self.torso_half_depth_max_m),
            point_sigma_m: self.fit_point_sigma_m,
            robust_m: self.fit_robust_m,
            iterations: self.fit_iterations,
        }
    }

    fn tracker_params(&self) -> TrackerParams {
        TrackerParams {
            gate_m: self.track_gate_m,
            reacquire_speed_mps: self.track_reacquire_speed_mps,
            accel_sigma_mps2: self.track_accel_sigma_mps2,
            measurement_sigma_m: self.track_measurement_sigma_m,
            confirm_hits: self.track_confirm_hits,
            tentative_miss_s: self.track_tentative_miss_s,
            delete_s: self.track_delete_s,
            report_coast_s: self.track_report_coast_s,
            occluded_coast_s: self.track_occluded_coast_s,
            merge_m: self.track_merge_m,
            shape_rate: self.track_shape_rate,
            torso_half_width_m: self.torso_half_width_m,
            torso_half_depth_m: self.torso_half_depth_m,
            torso_size_sigma_m: self.torso_size_sigma_m,
            still_m: self.furniture_still_m,
        }
    }
}

/// One tracked person in a fused frame (room frame, metres and metres per second).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Person {
    /// Stable id of the track, from 1.
    pub track_id: u64,
    /// Torso centre x, metres.
    pub x: f64,
    /// Torso centre y, metres.
    pub y: f64,
    /// Velocity x, metres per second.
    pub vx: f64,
    /// Velocity y, metres per second.
    pub vy: f64,
}

/// The people of the room at one instant of scan time.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Frame {
    /// Scan time of the frame, seconds since the Unix epoch (a multiple of `frame_interval_s`).
    pub stamp: f64,
    /// The people, ordered by track id.
    pub people: Vec<Person>,
}

/// What one scan produced.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ScanOutput {
    /// Frames completed by this scan, oldest first.
    pub frames: Vec<Frame>,
    /// The scan's foreground returns in the room frame.
    pub foreground: Vec<Point2<f64>>,
    /// Sensors this scan showed to be down or brought back up.
    pub sensor_changes: Vec<SensorChange>,
    /// Bump warnings this scan raised or cleared (see [`bump`]).
    pub sensor_bumps: Vec<bump::BumpChange>,
}

/// Per-sensor state of stages 1–3.
struct SensorState {
    /// Stage 1.
    filter: BeamFilter,
    /// Stage 2.
    background: Background,
    /// Beam direction tables for stage 3.
    directions: BeamDirections,
    /// The current scan's foreground points (reused buffer).
    foreground: Vec<ForegroundPoint>,
}

/// Positions of the reported tracks at one frame, for background protection.
#[derive(Serialize, Deserialize)]
struct TrackSnapshot {
    /// Frame stamp, seconds.
    stamp: f64,
    /// Track centres (x, y), metres.
    centres: Vec<(f64, f64)>,
}

/// Reusable buffers of the per-frame stages.
#[derive(Default)]
struct FrameScratch {
    /// Motion-compensated, claimed points.
    points: Vec<ClusterPoint>,
    /// Representatives of the frame.
    reps: Vec<Representative>,
    /// Segment members.
    members: Vec<usize>,
    /// Person candidates.
    segments: Vec<Segment>,
    /// Predicted track centres.
    predicted: Vec<(f64, f64)>,
    /// Room positions of the sensors that deliver scans.
    origins: Vec<(f64, f64)>,
    /// Per track: cos and sin of the shoulder line, 1 / half-width, 1 / half-depth, established.
    shapes: Vec<(f64, f64, f64, f64, bool)>,
    /// Torso detections.
    detections: Vec<Detection>,
    /// The torso's part of a segment with something carried ahead of it.
    torso_members: Vec<usize>,
    /// Grid clustering buffers.
    grid: GridClusterer,
    /// Segmentation buffers.
    segmenter: Segmenter,
}

/// The whole pipeline of one room.
pub struct RoomPipeline {
    /// The room's sensors, indexed by `Scan::sensor`.
    sensors: Vec<Sensor>,
    /// The tunables.
    settings: Settings,
    /// Stages 1–3 per sensor.
    states: Vec<SensorState>,
    /// Stage 6.
    fusion: Fusion,
    /// Stage 7.
    tracker: Tracker,
    /// Reported track positions of recent frames, oldest first.
    snapshots: VecDeque<TrackSnapshot>,
    /// The search for people standing from the first scan.
    standing: standing::StandingSearch,
    /// Bumped-sensor detection.
    bump: bump::BumpMonitor,
    /// Shift of this room's bump-check windows, a fraction of `bump_check_s`
    /// (configuration, like the settings: set by the owner, not snapshotted).
    bump_phase: f64,
    /// Per-frame buffers.
    scratch: FrameScratch,
}

impl RoomPipeline {
    /// A pipeline for a room's sensors. Settings that fail `validate` are
    /// replaced by the defaults.
    pub fn new(sensors: Vec<Sensor>, settings: Settings) -> Self {
        let settings = sanitize(settings);
        let states = sensors
            .iter()
            .map(|s| SensorState {
                filter: BeamFilter::new(s.model.beam_count),
                background: Background::new(s.model.beam_count),
                directions: BeamDirections::new(&s.model),
                foreground: Vec::with_capacity(s.model.beam_count),
            })
            .collect();
        let fusion = Fusion::new(
            sensors.len(),
            settings.frame_interval_s,
            settings.fusion_lag_s,
            settings.sensor_down_s,
        );
        let standing = standing::StandingSearch::new(
            sensors.len(),
            settings.standing_start == StandingStart::People,
        );
        let beam_counts: Vec<usize> = sensors.iter().map(|s| s.model.beam_count).collect();
        Self {
            sensors,
            settings,
            states,
            fusion,
            tracker: Tracker::new(),
            snapshots: VecDeque::new(),
            standing,
            bump: bump::BumpMonitor::new(&beam_counts),
            bump_phase: 0.0,
            scratch: FrameScratch::default(),
        }
    }

    /// Shifts this room's bump-check windows by `phase` (a fraction of
    /// `bump_check_s`, e.g. [`bump::phase_of`] the room's id), so that the
    /// rooms of one server do not all check at the same instant of scan time.
    /// Set it before the first scan, and again (the same) on a restored pipeline.
    pub fn set_bump_phase(&mut self, phase: f64) {
        self.bump_phase = if phase.is_finite() {
            phase.rem_euclid(1.0)
        } else {
            0.0
        };
    }

    /// The room's sensors (with their current registered poses).
    pub fn sensors(&self) -> &[Sensor] {
        &self.sensors
    }

    /// The settings in use (the defaults if the given ones were invalid).
    pub fn settings(&self) -> &Settings {
        &self.settings
    }

    /// Replaces a sensor's registered pose (after a calibration); used from its next scan.
    pub fn set_room_from_sensor(&mut self, sensor: usize, room_from_sensor: Isometry2<f64>) {
        if let Some(s) = self.sensors.get_mut(sensor) {
            s.room_from_sensor = room_from_sensor;
            // The references were taken at the old poses.
            self.bump.reset();
        }
    }

    /// Whether sensor `sensor`'s bump warning is raised (see [`bump`]).
    pub fn is_sensor_bumped(&self, sensor: usize) -> bool {
        self.bump.is_bumped(sensor)
    }

    /// The offset (x, y metres, θ radians) of sensor `sensor`'s last bump check, if any.
    pub fn sensor_bump_offset(&self, sensor: usize) -> Option<[f64; 3]> {
        self.bump.last_offset(sensor)
    }

    /// Number of sensors whose bump warning is raised.
    pub fn sensors_bumped(&self) -> usize {
        (0..self.sensors.len())
            .filter(|&s| self.bump.is_bumped(s))
            .count()
    }

    /// Bump detection's parameters for sensor `sensor`: its windows are shifted
    /// by the room's phase plus its share of the window, so a room's sensors
    /// check one after another.
    fn bump_params(&self, sensor: usize) -> bump::BumpParams {
        let share = sensor as f64 / self.sensors.len().max(1) as f64;
        bump::BumpParams {
            check_s: self.settings.bump_check_s,
            offset_s: (self.bump_phase + share).rem_euclid(1.0) * self.settings.bump_check_s,
            offset_m: self.settings.bump_offset_m,
            angle_rad: self.settings.bump_angle_rad,
            checks: self.settings.bump_checks,
        }
    }

    /// The learned static background ranges of a sensor, metres per beam (NaN
    /// where no return has been seen); None for an unknown sensor or until
    /// `background_learn_s` of its scans have passed.
    pub fn background(&self, sensor: usize) -> Option<Vec<f32>> {
        let state = self.states.get(sensor)?;
        let params = self.settings.background_params();
        state
            .background
            .is_learned(&params)
            .then(|| state.background.ranges().to_vec())
    }

    /// Feeds one scan; each sensor's scans must come in stamp order (an older
    /// or repeated stamp, a wrong beam count, an unknown sensor or a
    /// non-finite stamp make the scan ignored).
    pub fn process(&mut self, scan: &Scan) -> ScanOutput {
        let mut out = ScanOutput::default();
        let s = scan.sensor;
        let Some(sensor) = self.sensors.get(s) else {
            return out;
        };
        let stamp = scan.stamp;
        let last = self.fusion.last_stamp(s);
        if !stamp.is_finite()
            || scan.ranges.len() != sensor.model.beam_count
            || self.fusion.slot_of(stamp).is_none()
            || stamp <= last
        {
            return out;
        }
        let model = sensor.model.clone();
        let room_from_sensor = match scan.room_from_sensor {
            Some(p)
                if p.translation.vector.iter().all(|x| x.is_finite())
                    && p.rotation.angle().is_finite() =>
            {
                p
            }
            _ => sensor.room_from_sensor,
        };
        self.fusion.note_scan(s, stamp, &mut out.sensor_changes);
        let window_s = self.settings.standing_start_s;
        let in_window = self.standing.note_scan(s, stamp, &scan.ranges, window_s);
        let last_stamps: Vec<f64> = (0..self.sensors.len())
            .map(|k| self.fusion.last_stamp(k))
            .collect();
        if self.standing.is_ready(
            &last_stamps,
            self.fusion.newest(),
            window_s,
            self.settings.fusion_lag_s,
        ) {
            self.find_standing_people();
        }
        self.emit_ready(false, &mut out.frames);

        // Stages 1–3 for this sensor.
        let limit = stamp - self.settings.fusion_lag_s - self.settings.frame_interval_s;
        let protect = self
            .snapshots
            .iter()
            .rev()
            .find(|snap| snap.stamp <= limit)
            .map(|snap| snap.centres.as_slice());
        let protect2 = self.settings.track_protect_radius_m.powi(2);
        let bg_params = self.settings.background_params();
        let filter_params = self.settings.beam_filter_params();
        let Some(state) = self.states.get_mut(s) else {
            return out;
        };
        state.filter.update(&model, &scan.ranges, &filter_params);
        if self.standing.is_pending() && !in_window {
            let pose = [
                room_from_sensor.translation.vector.x,
                room_from_sensor.translation.vector.y,
                room_from_sensor.rotation.angle(),
            ];
            self.standing.keep(s, stamp, pose, state.filter.estimate());
        }
        let directions = &state.directions;
        state
            .background
            .update(stamp, state.filter.estimate(), &bg_params, |i, range| {
                protect.is_some_and(|centres| {
                    directions
                        .point(&room_from_sensor, i, range as f64)
                        .is_some_and(|(x, y, _, _)| {
                            centres
                                .iter()
                                .any(|c| (c.0 - x).powi(2) + (c.1 - y).powi(2) < protect2)
                        })
                })
            });
        state.foreground.clear();
        let background = &state.background;
        let estimate = state.filter.estimate();
        let neighbour_m = self.settings.foreground_neighbour_m as f32;
        foreground::extract(
            &model,
            &state.directions,
            &room_from_sensor,
            s,
            stamp,
            estimate,
            |i, r| {
                background.is_foreground(i, r, &bg_params)
                    && foreground::has_close_neighbour(estimate, i, neighbour_m)
            },
            &mut state.foreground,
        );
        out.foreground
            .extend(state.foreground.iter().map(|p| Point2::new(p.x, p.y)));
        self.fusion.add(stamp, &state.foreground);
        // A moving sensor (a pose per scan) has no fixed view to compare.
        if scan.room_from_sensor.is_none() {
            let bump_params = self.bump_params(s);
            let background = &self.states[s].background;
            self.bump.note(
                s,
                stamp,
                &scan.ranges,
                &model,
                background.is_learned(&bg_params),
                &self.sensors,
                &bump_params,
                |i, r| !background.is_foreground(i, r, &bg_params),
                &mut out.sensor_bumps,
            );
        }
        self.emit_ready(false, &mut out.frames);
        out
    }

    /// People standing still from the first scan (see [`standing`]), found once:
    /// their beams are held in the background, and the returns they gave in the
    /// kept scans join those scans' frames.
    fn find_standing_people(&mut self) {
        let window_s = self.settings.standing_start_s;
        let ends: Vec<f64> = (0..self.sensors.len())
            .map(|k| self.standing.window_end(k, window_s))
            .collect();
        let (means, kept) = self.standing.finish();
        let views: Vec<standing::SensorView> = self
            .sensors
            .iter()
            .zip(&self.states)
            .zip(&means)
            .map(|((sensor, state), ranges)| standing::SensorView {
                room_from_sensor: &sensor.room_from_sensor,
                directions: &state.directions,
                ranges,
            })
            .collect();
        let found = standing::find(
            &views,
            &self.settings.torso_model(),
            &self.settings.standing_params(),
        );
        self.standing.set_found(found.len());
        for run in found.iter().flat_map(|c| &c.runs) {
            if let (Some(state), Some(ranges)) =
                (self.states.get_mut(run.sensor), means.get(run.sensor))
            {
                state
                    .background
                    .hold(run.first, run.last, ranges, ends[run.sensor]);
            }
        }
        if found.is_empty() {
            return;
        }
        let bg_params = self.settings.background_params();
        let neighbour_m = self.settings.foreground_neighbour_m as f32;
        let mut points = Vec::new();
        for (s, scans) in kept.into_iter().enumerate() {
            let (Some(sensor), Some(state)) = (self.sensors.get(s), self.states.get(s)) else {
                continue;
            };
            for (stamp, [x, y, angle], estimate) in scans {
                let pose = crate::sensor::pose(x, y, angle);
                points.clear();
                foreground::extract(
                    &sensor.model,
                    &state.directions,
                    &pose,
                    s,
                    stamp,
                    &estimate,
                    |i, r| {
                        state.background.is_held(i)
                            && state.background.is_foreground(i, r, &bg_params)
                            && foreground::has_close_neighbour(&estimate, i, neighbour_m)
                    },
                    &mut points,
                );
                self.fusion.add(stamp, &points);
            }
        }
    }

    /// Number of sensors currently down (see [`fusion`]).
    pub fn sensors_down(&self) -> usize {
        self.fusion.down_count()
    }

    /// Whether sensor `sensor` is currently down.
    pub fn is_sensor_down(&self, sensor: usize) -> bool {
        self.fusion.is_down(sensor)
    }

    /// People found standing still from the first scan (0 until the search ran).
    pub fn standing_people_found(&self) -> usize {
        self.standing.found()
    }

    /// Emits every frame still waiting (at session close).
    pub fn finish(&mut self) -> Vec<Frame> {
        let mut frames = Vec::new();
        self.emit_ready(true, &mut frames);
        frames
    }

    /// All returns of a scan in the room frame.
    pub fn points_in_room(&self, scan: &Scan) -> Vec<Point2<f64>> {
        let Some(sensor) = self.sensors.get(scan.sensor) else {
            return Vec::new();
        };
        let room_from_sensor = scan.room_from_sensor.unwrap_or(sensor.room_from_sensor);
        scan.ranges
            .iter()
            .enumerate()
            .take(sensor.model.beam_count)
            .filter(|(_, r)| sensor.model.is_return(**r))
            .map(|(i, r)| room_from_sensor * point_in_sensor(&sensor.model, i, *r as f64))
            .collect()
    }

    fn emit_ready(&mut self, flush: bool, frames: &mut Vec<Frame>) {
        while let Some(pending) = self.fusion.pop_ready(flush) {
            let frame = self.process_frame(&pending);
            self.fusion.recycle(pending);
            frames.push(frame);
        }
    }

    /// Stages 4, 5 and 7 on one fused frame.
    fn process_frame(&mut self, pending: &PendingFrame) -> Frame {
        let stamp = self.fusion.frame_stamp(pending.slot);
        let settings = &self.settings;
        let params = settings.tracker_params();
        self.tracker.predict(stamp, &params);
        let scratch = &mut self.scratch;
        scratch.predicted.clear();
        scratch.predicted.extend(
            self.tracker
                .tracks()
                .iter()
                .map(|t| (t.state[0], t.state[1])),
        );
        // Motion compensation: each point moves with its nearest track to the
        // frame time; points beside a tracked torso's shoulders are arms, dropped.
        let claim2 = settings.segment_claim_radius_m.powi(2);
        scratch.shapes.clear();
        scratch.shapes.extend(self.tracker.tracks().iter().map(|t| {
            let hint = t.shape_hint(&params);
            let (s, c) = hint.theta.sin_cos();
            // Reciprocals once per track: the outline test runs per point and track.
            (
                c,
                s,
                hint.half_width_m.recip(),
                hint.half_depth_m.recip(),
                t.hits >= params.confirm_hits,
            )
        }));
        let arm_margin = settings.arm_reject_margin_m;
        let arm_reach = settings.arm_reach_m;
        let tracks = self.tracker.tracks();
        // (|u| / half-width along the shoulders, distance outside the outline) to track j.
        let outline = |j: usize, x: f64, y: f64| {
            let (c, s, inv_a, inv_b, _) = scratch.shapes[j];
            let (dx, dy) = (x - tracks[j].state[0], y - tracks[j].state[1]);
            let (u, v) = (c * dx + s * dy, -s * dx + c * dy);
            let rho = (u * u + v * v).sqrt();
            let (ua, vb) = (u * inv_a, v * inv_b);
            let q = (ua * ua + vb * vb).sqrt();
            let outside = if q > 0.0 { rho * (1.0 - 1.0 / q) } else { 0.0 };
            (ua.abs(), outside)
        };
        scratch.points.clear();
        for p in &pending.points {
            // Claimed by the track whose predicted outline is nearest (centre within the radius).
            let mut best: Option<(usize, f64)> = None;
            for (k, c) in scratch.predicted.iter().enumerate() {
                let d2 = (p.x - c.0).powi(2) + (p.y - c.1).powi(2);
                if d2 < claim2 {
                    let outside = outline(k, p.x, p.y).1;
                    if best.is_none_or(|b| outside < b.1) {
                        best = Some((k, outside));
                    }
                }
            }
            let mut point = ClusterPoint::new(p.x, p.y, p.ray_x, p.ray_y, p.sensor);
            if let Some((k, _)) = best {
                let t = &tracks[k];
                let dt = (stamp - p.t).clamp(-0.2, 0.2);
                point.x += t.state[2] * dt;
                point.y += t.state[3] * dt;
                point.track = Some(k);
                if arm_margin > 0.0 {
                    let (along, outside) = outline(k, point.x, point.y);
                    // An arm hangs beside the shoulder, at most ~0.1 m out ...
                    let arm = scratch.shapes[k].4
                        && along > 0.6
                        && outside > arm_margin
                        && outside < arm_margin + arm_reach;
                    // ... unless the point is on another person's torso.
                    let on_other = arm
                        && (0..tracks.len())
                            .any(|j| j != k && outline(j, point.x, point.y).1 < arm_margin);
                    if arm && !on_other {
                        continue;
                    }
                }
            }
            scratch.points.push(point);
        }
        match settings.cluster_method {
            ClusterMethod::Grid => {
                scratch
                    .grid
                    .cluster(&scratch.points, settings.grid_cell_m, &mut scratch.reps)
            }
            ClusterMethod::MeanShift => cluster::mean_shift::cluster(
                &scratch.points,
                settings.mean_shift_bandwidth_m,
                settings.mean_shift_epsilon_m,
                &mut scratch.reps,
            ),
        }
        scratch.segmenter.segment(
            &scratch.reps,
            &scratch.predicted,
            settings.segment_claim_radius_m,
            settings.segment_gap_m,
            settings.segment_min_points as f64,
            settings.segment_split_m,
            &mut scratch.members,
            &mut scratch.segments,
        );
        let torso = settings.torso_model();
        scratch.detections.clear();
        for seg in &scratch.segments {
            let track = seg.track.and_then(|k| self.tracker.tracks().get(k));
            let hint = track.map(|t| t.shape_hint(&params));
            let mut members = &scratch.members[seg.start..seg.end];
            let mut carried = false;
            if let (Some(t), Some(h)) = (track, hint.as_ref()) {
                carried = carried_ahead(
                    &scratch.reps,
                    members,
                    (t.state[2], t.state[3]),
                    2.0 * h.half_depth_m + CARRIED_MARGIN_M,
                    &mut scratch.torso_members,
                );
                if t.carries() && scratch.torso_members.len() >= 3 {
                    members = &scratch.torso_members;
                }
            }
            if let Some(fit) = ellipse::fit(&scratch.reps, members, &torso, hint.as_ref()) {
                scratch.detections.push(Detection {
                    fit,
                    carried_ahead: carried,
                });
            }
        }
        self.tracker.update(stamp, &scratch.detections, &params);
        let mut people = Vec::new();
        scratch.origins.clear();
        scratch.origins.extend(
            (0..self.sensors.len())
                .filter(|&i| !self.fusion.is_down(i))
                .map(|i| {
                    let t = self.sensors[i].room_from_sensor.translation.vector;
                    (t.x, t.y)
                }),
        );
        self.tracker
            .people(stamp, &params, &scratch.origins, &mut people);
        // Remember where reported people are, for background protection.
        let keep_after = self.fusion.newest() - 2.0 * settings.fusion_lag_s - 2.0;
        let mut centres = Vec::new();
        while self.snapshots.len() > 1 && self.snapshots[1].stamp <= keep_after {
            if let Some(old) = self.snapshots.pop_front() {
                centres = old.centres;
            }
        }
        centres.clear();
        // Tracks that never moved stop protecting after the absorb time (furniture).
        let absorb_s = settings.furniture_absorb_s;
        centres.extend(
            self.tracker
                .tracks()
                .iter()
                .filter(|t| t.status != TrackStatus::Tentative)
                .filter(|t| t.travelled || stamp - t.born < absorb_s)
                .map(|t| (t.state[0], t.state[1])),
        );
        self.snapshots.push_back(TrackSnapshot { stamp, centres });
        Frame { stamp, people }
    }
}

/// Whether a moving track's segment reaches farther along its walking
/// direction `velocity` than a torso can: between the 5th and 95th weight
/// percentile of its points along that direction more than `CARRIED_SPAN_M`,
/// with at least `CARRIED_SHARE` of the weight beyond `torso_depth_m` from the
/// rear (5th percentile): something is carried ahead of it. `torso` gets the
/// members within `torso_depth_m` of the rear (the back, seen by a sensor
/// behind), or is left empty for a track too slow to tell ahead from behind.
fn carried_ahead(
    reps: &[cluster::Representative],
    members: &[usize],
    velocity: (f64, f64),
    torso_depth_m: f64,
    torso: &mut Vec<usize>,
) -> bool {
    torso.clear();
    let speed = (velocity.0 * velocity.0 + velocity.1 * velocity.1).sqrt();
    if !(speed > 0.3 && speed.is_finite()) || members.len() < 6 {
        return false;
    }
    let (ux, uy) = (velocity.0 / speed, velocity.1 / speed);
    let along = |i: usize| reps.get(i).map_or(0.0, |r| r.x * ux + r.y * uy);
    let weight = |i: usize| reps.get(i).map_or(0.0, |r| r.weight);
    torso.extend_from_slice(members);
    torso.sort_by(|&a, &b| along(a).total_cmp(&along(b)));
    let total: f64 = torso.iter().map(|&i| weight(i)).sum();
    let percentile = |q: f64| {
        let mut seen = 0.0;
        for &i in torso.iter() {
            seen += weight(i);
            if seen >= q * total {
                return along(i);
            }
        }
        torso.last().map_or(0.0, |&i| along(i))
    };
    let (rear, front) = (percentile(0.05), percentile(0.95));
    let ahead: f64 = torso
        .iter()
        .filter(|&&i| along(i) > rear + torso_depth_m)
        .map(|&i| weight(i))
        .sum();
    torso.retain(|&i| along(i) <= rear + torso_depth_m);
    front - rear > CARRIED_SPAN_M && ahead >= CARRIED_SHARE * total
}

/// A segment deeper than this along its track's walking direction may carry
/// something ahead of the torso (a torso and swinging arms span ~0.35 m), metres.
const CARRIED_SPAN_M: f64 = 0.45;

/// Share of a segment's weight ahead of the torso that makes it a carried object.
const CARRIED_SHARE: f64 = 0.3;

/// The torso part reaches this much farther than twice the track's half-depth
/// from the rear (the hands on the object), metres.
const CARRIED_MARGIN_M: f64 = 0.05;

/// A pipeline never runs on nonsense: settings that fail `validate` are
/// replaced by the defaults as a whole (the service validates before storing).
fn sanitize(settings: Settings) -> Settings {
    if settings.validate().is_ok() {
        settings
    } else {
        Settings::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_every_bad_field_is_reported() {
        assert_eq!(Settings::default().validate(), Ok(()));
        let bad = Settings {
            fusion_lag_s: f64::NAN,
            grid_cell_m: -1.0,
            track_confirm_hits: 0,
            torso_half_width_min_m: 0.3,
            torso_half_width_max_m: 0.2,
            ..Settings::default()
        };
        let errors = bad.validate().unwrap_err();
        let fields: Vec<&str> = errors.iter().map(|e| e.field).collect();
        for f in [
            "fusion_lag_s",
            "grid_cell_m",
            "track_confirm_hits",
            "torso_half_width_min_m",
            "torso_half_width_m",
        ] {
            assert!(fields.contains(&f), "{f} missing from {fields:?}");
        }
        // An invalid configuration falls back to the defaults.
        let pipeline = RoomPipeline::new(Vec::new(), bad);
        assert_eq!(pipeline.settings(), &Settings::default());
    }

    #[test]
    fn settings_serde_defaults_unknown_fields_and_cluster_method() {
        let s: Settings = serde_json::from_str(r#"{"cluster_method": "mean_shift"}"#).unwrap();
        assert_eq!(s.cluster_method, ClusterMethod::MeanShift);
        assert_eq!(s.fusion_lag_s, Settings::default().fusion_lag_s);
        assert!(serde_json::from_str::<Settings>(r#"{"no_such_field": 1}"#).is_err());
        let json = serde_json::to_value(Settings::default()).unwrap();
        assert_eq!(json["cluster_method"], "grid");
    }

    /// A walker's segment with a box ahead is found deeper than a torso and cut
    /// to its rear part; a bare torso (with arms) is not, nor a slow track.
    #[test]
    fn something_carried_ahead_is_cut_from_the_torso() {
        let rep = |x: f64, y: f64| cluster::Representative {
            x,
            y,
            weight: 4.0,
            ray_x: 0.0,
            ray_y: 1.0,
            sensors: 1,
            track: None,
        };
        // Walking +x: the back arc at x -0.13 … 0, arms beside the shoulders.
        let mut reps: Vec<_> = (0..7)
            .map(|k| {
                let a = std::f64::consts::PI * (0.5 + k as f64 / 6.0);
                rep(0.13 * a.cos(), 0.225 * a.sin())
            })
            .collect();
        reps.push(rep(0.1, 0.28));
        reps.push(rep(-0.1, -0.28));
        let torso_only: Vec<usize> = (0..reps.len()).collect();
        let mut kept = Vec::new();
        assert!(!carried_ahead(
            &reps,
            &torso_only,
            (0.9, 0.0),
            0.31,
            &mut kept
        ));
        // A 0.4 m wide box face at x 0.46 and its sides from x 0.16.
        for k in 0..5 {
            reps.push(rep(0.46, -0.2 + 0.1 * k as f64));
            reps.push(rep(0.16 + 0.075 * k as f64, 0.2));
        }
        let all: Vec<usize> = (0..reps.len()).collect();
        assert!(carried_ahead(&reps, &all, (0.9, 0.0), 0.31, &mut kept));
        assert!(kept.iter().all(|&i| reps[i].x <= 0.19), "{kept:?}");
        assert!(kept.len() >= torso_only.len());
        // Too slow to tell ahead from behind.
        assert!(!carried_ahead(&reps, &all, (0.1, 0.0), 0.31, &mut kept));
        assert!(kept.is_empty());
    }

    /// Carrying a box ahead: once the carry is recognised, the carrier's
    /// torso is tracked within 4 cm (2.8 measured; the whole blob's fit sits
    /// ~17 cm ahead), and the box gets no track of its own.
    #[test]
    fn a_box_carried_ahead_does_not_drag_the_torso_fit() {
        let mut scenario = crate::sim::scenarios::carrying_box();
        scenario.duration_s = scenario.empty_lead_s + 12.0;
        let (frames, truth) = crate::eval::run_scenario(&scenario, 2, &Settings::default());
        let e = crate::eval::evaluate(&frames, &truth, 0.3);
        assert_eq!(e.false_positives, 0, "{e:?}");
        let entered = scenario.entered_stamp();
        let (mut sum, mut n) = (0.0, 0.0);
        for (f, t) in frames.iter().zip(&truth) {
            // Carried from 4 s of walker time and recognised within 2 s; from
            // 10 s only one distant sensor (lrf-c) is behind the carrier.
            if !(6.0..10.0).contains(&(f.stamp - entered)) {
                continue;
            }
            let Some((_, q)) = t.iter().find(|(id, _)| *id == 0) else {
                continue;
            };
            let d = f
                .people
                .iter()
                .map(|p| ((p.x - q.x).powi(2) + (p.y - q.y).powi(2)).sqrt())
                .fold(f64::INFINITY, f64::min);
            sum += d;
            n += 1.0;
        }
        assert!(n > 150.0);
        let mean_cm = 100.0 * sum / n;
        assert!(mean_cm < 4.0, "carrier off by {mean_cm} cm");
    }

    #[test]
    fn mean_shift_clustering_also_tracks_a_person() {
        let mut scenario = crate::sim::scenarios::line();
        scenario.duration_s = scenario.empty_lead_s + 3.0;
        let settings = Settings {
            cluster_method: ClusterMethod::MeanShift,
            ..Settings::default()
        };
        let (frames, truth) = crate::eval::run_scenario(&scenario, 2, &settings);
        let e = crate::eval::evaluate(&frames, &truth, 0.3);
        assert!(e.mota > 0.9, "{e:?}");
        assert!(e.mean_error_cm[0].is_some_and(|m| m < 5.0), "{e:?}");
    }

    /// A person standing still from the first scan is tracked from the start and
    /// leaves no ghost; with the furniture rule they are never tracked.
    #[test]
    fn a_person_standing_from_the_first_scan_is_tracked_and_leaves_no_ghost() {
        let mut scenario = crate::sim::scenarios::standing_from_start();
        scenario.duration_s = 15.0;
        let settings = Settings::default();
        let (frames, truth) = crate::eval::run_scenario(&scenario, 4, &settings);
        let e = crate::eval::evaluate(&frames, &truth, 0.3);
        let share = e.matched_frames[0] as f64 / e.present_frames[0] as f64;
        assert!(share >= 0.98, "{e:?}");
        assert!(e.mean_error_cm[0].is_some_and(|m| m <= 2.0), "{e:?}");
        // Once the vanished person's track has stopped coasting, nobody is at their place.
        let left = scenario.start_stamp + 12.0 + settings.track_report_coast_s + 0.025;
        let ghosts = frames
            .iter()
            .filter(|f| f.stamp >= left)
            .flat_map(|f| &f.people)
            .filter(|p| (p.x - 2.6).powi(2) + (p.y - 2.0).powi(2) < 0.25)
            .count();
        assert_eq!(ghosts, 0);
        let furniture = Settings {
            standing_start: StandingStart::Furniture,
            ..Settings::default()
        };
        let (frames, truth) = crate::eval::run_scenario(&scenario, 4, &furniture);
        let e = crate::eval::evaluate(&frames, &truth, 0.3);
        assert_eq!(e.matched_frames[0], 0, "{e:?}");
    }

    /// The search's held returns reach the same frames whichever sensor's scans
    /// come first (within the fusion lag): here each sensor's scans in chunks
    /// of four, one sensor after the other.
    #[test]
    fn standing_people_do_not_depend_on_how_sensors_interleave() {
        let mut scenario = crate::sim::scenarios::standing_from_start();
        scenario.duration_s = 2.0;
        let scans: Vec<Scan> = crate::sim::Simulator::new(scenario.clone(), 5)
            .map(|s| s.scan)
            .collect();
        let run = |order: &[&Scan]| {
            let mut p = RoomPipeline::new(scenario.sensors.clone(), Settings::default());
            let mut frames = Vec::new();
            for scan in order {
                frames.extend(p.process(scan).frames);
            }
            frames.extend(p.finish());
            assert_eq!(p.standing_people_found(), 1);
            frames
        };
        let in_order: Vec<&Scan> = scans.iter().collect();
        let mut chunked: Vec<&Scan> = Vec::new();
        let period = 0.025;
        let t0 = scenario.start_stamp;
        let chunk_of = |s: &Scan| ((s.stamp - t0) / (4.0 * period)).floor() as i64;
        let last_chunk = scans.iter().map(chunk_of).max().unwrap_or(0);
        for chunk in 0..=last_chunk {
            for sensor in 0..scenario.sensors.len() {
                chunked.extend(
                    scans
                        .iter()
                        .filter(|s| s.sensor == sensor && chunk_of(s) == chunk),
                );
            }
        }
        let a = run(&in_order);
        let b = run(&chunked);
        assert_eq!(a, b);
        assert!(a.iter().filter(|f| !f.people.is_empty()).count() > 60);
    }

    /// The simulated sensor outage: declared down `sensor_down_s` after its last
    /// scan, back up at its first scan after the outage, frames not held once down.
    #[test]
    fn a_sensor_going_silent_is_declared_down_and_comes_back() {
        let mut scenario = crate::sim::scenarios::sensor_goes_silent();
        scenario.duration_s = 25.0;
        let settings = Settings::default();
        let mut p = RoomPipeline::new(scenario.sensors.clone(), settings.clone());
        let mut changes = Vec::new();
        let mut worst_wait_down: f64 = 0.0;
        let t0 = scenario.start_stamp;
        for sim in crate::sim::Simulator::new(scenario.clone(), 6) {
            let out = p.process(&sim.scan);
            changes.extend(out.sensor_changes);
            let t = sim.scan.stamp - t0;
            if (14.0..21.9).contains(&t) {
                assert!(p.is_sensor_down(1) && p.sensors_down() == 1, "{t}");
                for f in &out.frames {
                    worst_wait_down = worst_wait_down.max(sim.scan.stamp - f.stamp);
                }
            }
        }
        assert_eq!(changes.len(), 2, "{changes:?}");
        assert_eq!((changes[0].sensor, changes[0].up), (1, false));
        let down_at = changes[0].stamp - t0;
        assert!((12.97..13.0).contains(&down_at), "{down_at}");
        assert_eq!((changes[1].sensor, changes[1].up), (1, true));
        assert!((22.0..22.03).contains(&(changes[1].stamp - t0)));
        assert_eq!(p.sensors_down(), 0);
        // Frames come as soon as the two live sensors have reported.
        assert!(worst_wait_down < 0.06, "{worst_wait_down}");
    }
}
