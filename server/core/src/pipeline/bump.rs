//! Bumped-sensor detection: scene registration ([`crate::calibration::scene`])
//! of each sensor's recent static view against the others', in scan time.
//!
//! Scan time is cut into windows of `bump_check_s` on an absolute grid shifted
//! per sensor (`floor((stamp - offset) / bump_check_s)`, the offset a fraction
//! of the window: the room's phase plus the sensor's share), so that a room's
//! sensors, and the rooms of a server, do not all run their checks at the same
//! instant and hold up every frame together. Per sensor, each window averages,
//! beam by beam, the returns that are not foreground to the learned background
//! (people and what moves take no part) of one scan in each twentieth of the
//! window. A sensor's first complete window after its background is learned is
//! its *reference*, with the pose it was registered at. At the end of every
//! later window the sensor's average is registered
//! (its pose free, from the registered pose) against the other sensors'
//! references (fixed, at their reference poses): a sensor that moved shows the
//! move, one that did not shows nothing, whoever else moved since, because the
//! references are of before. Only references at least two windows old are used
//! (they ended more than a window before the check, whatever the offsets, so
//! they exist by then whatever the interleaving of the sensors' scans, as long
//! as no sensor lags by more than a window), so the result depends on the scans
//! and their stamps only. When the others cannot constrain the pose (no
//! overlap, a corridor) the sensor's own reference is the target.
//!
//! An offset beyond `bump_offset_m` or `bump_angle_rad` in `bump_checks`
//! consecutive windows raises a [`BumpChange`] (`bumped`); as many consecutive
//! windows within both clear it. A new registered pose (a calibration) drops
//! every reference (taken again) and clears raised warnings at the next check.
//! State per sensor: three numbers per beam; nothing grows with time. A check
//! costs a bounded registration (at most `CHECK_SOURCES` sampled points per
//! view as pair sources, a bump-sized first gate, few iterations; each
//! reference's surface points are made once, not at every check), so replaying
//! the journal after a restart is not held up by them.

use nalgebra::Isometry2;
use serde::{Deserialize, Serialize};

use crate::calibration::scene::{SceneSettings, SceneSurface, SceneView, register_surfaces};
use crate::sensor::{Sensor, SensorModel};

/// Parameters of bump detection, from `Settings`.
#[derive(Clone, Copy, Debug)]
pub struct BumpParams {
    /// Window (and check interval) in scan time, seconds; 0 = off.
    pub check_s: f64,
    /// Shift of this sensor's windows, seconds, in `[0, check_s)`.
    pub offset_s: f64,
    /// A position offset beyond this is a bump, metres.
    pub offset_m: f64,
    /// An angle offset beyond this is a bump, radians.
    pub angle_rad: f64,
    /// Consecutive windows that raise (or clear) a warning.
    pub checks: u32,
}

/// A sensor's bump warning raised or cleared, at the end of a window.
#[derive(Clone, Debug, PartialEq)]
pub struct BumpChange {
    /// Index of the sensor.
    pub sensor: usize,
    /// End of the window that decided, seconds of scan time.
    pub stamp: f64,
    /// Raised (true) or cleared.
    pub bumped: bool,
    /// Estimated pose minus registered pose along x and y, room frame, metres.
    pub offset_m: [f64; 2],
    /// Estimated angle minus registered angle, radians.
    pub offset_rad: f64,
}

/// One sensor's windows and warning.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct SensorBump {
    /// Index of the window being accumulated (i64::MIN before the first scan).
    window: i64,
    /// Index of the last sample slot averaged (see [`SAMPLES_PER_WINDOW`]).
    slot: i64,
    /// Per beam: sum and count of the window's static returns.
    sum: Vec<f64>,
    count: Vec<u32>,
    /// The reference view (per-beam mean ranges), its window and its registered pose (x, y, θ).
    reference: Option<(Vec<f32>, i64, [f64; 3])>,
    /// The reference's surface, made from it at the first check that uses it
    /// (not in snapshots: a restored monitor makes it again, identically).
    #[serde(skip)]
    surface: Option<SceneSurface>,
    /// Consecutive windows over / within the bounds.
    over: u32,
    within: u32,
    /// Whether the warning is raised.
    bumped: bool,
    /// Raised but dropped by a new pose: report the clearing at the next check.
    clear_pending: bool,
    /// The last check's offset (x, y metres, θ radians).
    last: Option<[f64; 3]>,
}

/// The bump detection of one room (see the module doc).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct BumpMonitor {
    sensors: Vec<SensorBump>,
}

/// A window's mean view: beams with returns in at least a quarter of the window's scans.
fn mean_view(sum: &[f64], count: &[u32]) -> Vec<f32> {
    let most = count.iter().copied().max().unwrap_or(0);
    sum.iter()
        .zip(count)
        .map(|(&s, &n)| {
            if n > 0 && 4 * n >= most {
                (s / f64::from(n)) as f32
            } else {
                f32::NAN
            }
        })
        .collect()
}

/// Scans averaged per window at most: the first of each of this many equal
/// slots of scan time. A static view's mean needs no more (the range noise of
/// the mean is already well under the bounds), and the per-beam background
/// test of every scan was a tenth of the pipeline's time.
const SAMPLES_PER_WINDOW: i64 = 20;

/// Pair sources per view of a check: a few hundred points fix a pose to well
/// under the bounds, and bound the check's cost whatever the beam count.
const CHECK_SOURCES: usize = 150;

/// Registration settings of a check: the guess is the registered pose, so the
/// search starts at a gate of a bump's size and needs few iterations.
fn check_settings() -> SceneSettings {
    SceneSettings {
        initial_gate_m: 0.1,
        max_iterations: 12,
        ..SceneSettings::default()
    }
}

/// A phase in `[0, 1)` for [`crate::pipeline::RoomPipeline::set_bump_phase`]
/// from a stable key (a room's id): FNV-1a, the same on every build and server.
pub fn phase_of(key: &str) -> f64 {
    let mut hash: u64 = 0xcbf2_9ce4_8422_2325;
    for &byte in key.as_bytes() {
        hash = (hash ^ u64::from(byte)).wrapping_mul(0x0000_0100_0000_01b3);
    }
    (hash >> 11) as f64 / (1u64 << 53) as f64
}

fn pose_of(p: &[f64; 3]) -> Isometry2<f64> {
    crate::sensor::pose(p[0], p[1], p[2])
}

impl BumpMonitor {
    /// A monitor for sensors with these beam counts.
    pub fn new(beam_counts: &[usize]) -> Self {
        Self {
            sensors: beam_counts
                .iter()
                .map(|&n| SensorBump {
                    window: i64::MIN,
                    slot: i64::MIN,
                    sum: vec![0.0; n],
                    count: vec![0; n],
                    reference: None,
                    surface: None,
                    over: 0,
                    within: 0,
                    bumped: false,
                    clear_pending: false,
                    last: None,
                })
                .collect(),
        }
    }

    /// Whether sensor `sensor`'s warning is raised.
    pub fn is_bumped(&self, sensor: usize) -> bool {
        self.sensors.get(sensor).is_some_and(|s| s.bumped)
    }

    /// The offset (x, y metres, θ radians) sensor `sensor`'s last check found, if any.
    pub fn last_offset(&self, sensor: usize) -> Option<[f64; 3]> {
        self.sensors.get(sensor)?.last
    }

    /// Drops every reference (the registered poses changed); raised warnings
    /// are cleared at each sensor's next check.
    pub fn reset(&mut self) {
        for s in &mut self.sensors {
            s.reference = None;
            s.surface = None;
            s.last = None;
            s.over = 0;
            s.within = 0;
            s.clear_pending |= s.bumped;
            s.bumped = false;
        }
    }

    /// Feeds one scan of `sensor` (stamp order per sensor). `learned` tells
    /// whether its background is learned, `is_static(i, range)` whether a
    /// return is background. Completing a window runs that sensor's check.
    #[allow(clippy::too_many_arguments)]
    pub fn note(
        &mut self,
        sensor: usize,
        stamp: f64,
        ranges: &[f32],
        model: &SensorModel,
        learned: bool,
        sensors: &[Sensor],
        params: &BumpParams,
        is_static: impl Fn(usize, f32) -> bool,
        changes: &mut Vec<BumpChange>,
    ) {
        if params.check_s.is_nan() || params.check_s <= 0.0 || !stamp.is_finite() {
            return;
        }
        // Windows are whole numbers of slots, so both come from one rounding.
        let slot = ((stamp - params.offset_s) * (SAMPLES_PER_WINDOW as f64) / params.check_s)
            .floor()
            .clamp(-1.0e15, 1.0e15) as i64;
        let window = slot.div_euclid(SAMPLES_PER_WINDOW);
        let Some(state) = self.sensors.get(sensor) else {
            return;
        };
        if window != state.window {
            if state.window != i64::MIN && window > state.window {
                self.close_window(sensor, learned, sensors, params, changes);
            }
            if let Some(state) = self.sensors.get_mut(sensor) {
                state.window = window;
                state.sum.iter_mut().for_each(|s| *s = 0.0);
                state.count.iter_mut().for_each(|c| *c = 0);
            }
        }
        let Some(state) = self.sensors.get_mut(sensor) else {
            return;
        };
        if slot == state.slot {
            return;
        }
        state.slot = slot;
        for (i, &r) in ranges.iter().enumerate().take(state.sum.len()) {
            if model.is_return(r) && is_static(i, r) {
                state.sum[i] += f64::from(r);
                state.count[i] += 1;
            }
        }
    }

    /// The end of `sensor`'s current window: take the reference, or check.
    fn close_window(
        &mut self,
        sensor: usize,
        learned: bool,
        sensors: &[Sensor],
        params: &BumpParams,
        changes: &mut Vec<BumpChange>,
    ) {
        let Some(state) = self.sensors.get(sensor) else {
            return;
        };
        let Some(registered) = sensors.get(sensor) else {
            return;
        };
        let window = state.window;
        let stamp = (window + 1) as f64 * params.check_s + params.offset_s;
        let view = mean_view(&state.sum, &state.count);
        let p = &registered.room_from_sensor;
        let pose = [
            p.translation.vector.x,
            p.translation.vector.y,
            p.rotation.angle(),
        ];
        if state.reference.is_none() {
            if learned {
                let state = &mut self.sensors[sensor];
                state.reference = Some((view, window, pose));
                state.surface = None;
                if state.clear_pending {
                    state.clear_pending = false;
                    changes.push(BumpChange {
                        sensor,
                        stamp,
                        bumped: false,
                        offset_m: [0.0, 0.0],
                        offset_rad: 0.0,
                    });
                }
            }
            return;
        }
        let settings = check_settings();
        for (state, s) in self.sensors.iter_mut().zip(sensors) {
            if let Some((ranges, _, _)) = &state.reference
                && state.surface.is_none()
            {
                state.surface = Some(SceneSurface::new(&s.model, ranges, &settings));
            }
        }
        let Some(offset) = self.offset(sensor, &view, window, sensors, &settings) else {
            return;
        };
        let state = &mut self.sensors[sensor];
        let (dx, dy, dtheta) = offset;
        state.last = Some([dx, dy, dtheta]);
        let over = dx.hypot(dy) > params.offset_m || dtheta.abs() > params.angle_rad;
        if over {
            state.over += 1;
            state.within = 0;
        } else {
            state.within += 1;
            state.over = 0;
        }
        let raise = over && !state.bumped && state.over >= params.checks;
        let clear = !over && state.bumped && state.within >= params.checks;
        if raise || clear {
            state.bumped = raise;
            changes.push(BumpChange {
                sensor,
                stamp,
                bumped: raise,
                offset_m: [dx, dy],
                offset_rad: dtheta,
            });
        }
    }

    /// The registered offset of `sensor`'s view of `window`: against the other
    /// sensors' references two or more windows old, else against its own.
    fn offset(
        &self,
        sensor: usize,
        view: &[f32],
        window: i64,
        sensors: &[Sensor],
        settings: &SceneSettings,
    ) -> Option<(f64, f64, f64)> {
        let registered = sensors.get(sensor)?;
        let free = SceneView {
            model: &registered.model,
            ranges: view,
            room_from_sensor: registered.room_from_sensor,
            fixed: false,
        };
        let free_surface = SceneSurface::new(&registered.model, view, settings);
        let others: Vec<(SceneView, &SceneSurface)> = self
            .sensors
            .iter()
            .zip(sensors)
            .enumerate()
            .filter(|(t, (state, _))| {
                *t != sensor && state.reference.as_ref().is_some_and(|r| r.1 <= window - 2)
            })
            .filter_map(|(_, (state, s))| reference_view(state, s))
            .collect();
        if !others.is_empty()
            && let Some(offset) = solve(others, (free, &free_surface), registered, settings)
        {
            return Some(offset);
        }
        // Against its own reference, in the room frame at the reference pose.
        let own = reference_view(self.sensors.get(sensor)?, registered)?;
        solve(vec![own], (free, &free_surface), registered, settings)
    }
}

/// A sensor's reference as a fixed view, with its surface (once made).
fn reference_view<'a>(
    state: &'a SensorBump,
    sensor: &'a Sensor,
) -> Option<(SceneView<'a>, &'a SceneSurface)> {
    let (ranges, _, pose) = state.reference.as_ref()?;
    let view = SceneView {
        model: &sensor.model,
        ranges,
        room_from_sensor: pose_of(pose),
        fixed: true,
    };
    Some((view, state.surface.as_ref()?))
}

/// The free view registered against `fixed`: its pose minus the registered one.
fn solve<'a>(
    mut fixed: Vec<(SceneView<'a>, &'a SceneSurface)>,
    free: (SceneView<'a>, &'a SceneSurface),
    registered: &Sensor,
    settings: &SceneSettings,
) -> Option<(f64, f64, f64)> {
    fixed.push(free);
    let (views, surfaces): (Vec<SceneView>, Vec<&SceneSurface>) = fixed.into_iter().unzip();
    let r = register_surfaces(&views, &surfaces, settings, CHECK_SOURCES).ok()?;
    let got = r.poses.last()?.room_from_sensor;
    let d = got.translation.vector - registered.room_from_sensor.translation.vector;
    let dtheta = (got.rotation * registered.room_from_sensor.rotation.inverse()).angle();
    Some((d.x, d.y, dtheta))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::{RoomPipeline, Settings};
    use crate::sim::{Simulator, scenarios};

    /// The bump changes of a scenario's run, with its start stamp.
    fn run(scenario: crate::sim::Scenario) -> (f64, Vec<BumpChange>, RoomPipeline) {
        let start = scenario.start_stamp;
        let mut pipeline = RoomPipeline::new(scenario.sensors.clone(), Settings::default());
        let mut changes = Vec::new();
        for s in Simulator::new(scenario, 4) {
            changes.extend(pipeline.process(&s.scan).sensor_bumps);
        }
        (start, changes, pipeline)
    }

    #[test]
    fn a_bumped_sensor_is_detected_within_10_s_and_no_other() {
        let mut scenario = scenarios::sensor_bumped();
        scenario.duration_s = 21.0;
        let (start, changes, pipeline) = run(scenario);
        assert_eq!(changes.len(), 1, "{changes:?}");
        let c = &changes[0];
        assert!(c.bumped && c.sensor == 1, "{c:?}");
        let latency = c.stamp - (start + 12.0);
        assert!(
            (0.0..=10.0).contains(&latency),
            "detected {latency} s after"
        );
        // The estimate is the bump: 3 cm at 135°, +1°.
        assert!((c.offset_m[0] + 0.0212).abs() < 0.01, "{c:?}");
        assert!((c.offset_m[1] - 0.0212).abs() < 0.01, "{c:?}");
        assert!((c.offset_rad.to_degrees() - 1.0).abs() < 0.2, "{c:?}");
        assert!(pipeline.is_sensor_bumped(1) && pipeline.sensors_bumped() == 1);
    }

    #[test]
    fn checks_are_spread_over_the_window_by_sensor_and_room_phase() {
        let check_s = Settings::default().bump_check_s;
        for phase in [0.0, 0.3] {
            let mut scenario = scenarios::sensor_bumped();
            scenario.duration_s = 21.0;
            let mut pipeline = RoomPipeline::new(scenario.sensors.clone(), Settings::default());
            pipeline.set_bump_phase(phase);
            let mut changes = Vec::new();
            for s in Simulator::new(scenario, 4) {
                changes.extend(pipeline.process(&s.scan).sensor_bumps);
            }
            assert_eq!(changes.len(), 1, "phase {phase}: {changes:?}");
            // Sensor 1 of 3 checks a third of a window after the room's phase.
            let offset = (phase + 1.0 / 3.0) * check_s;
            let windows = (changes[0].stamp - offset) / check_s;
            assert!(
                (windows - windows.round()).abs() < 1e-6,
                "phase {phase}: decided at {} (offset {offset})",
                changes[0].stamp
            );
        }
        // A room's phase is FNV-1a of its id (worked out independently from the
        // published offset basis and prime), so every build and server agrees; rooms differ.
        assert!((phase_of("room-1") - 0.748_346_694_970_839_9).abs() < 1e-15);
        assert_ne!(phase_of("room-1"), phase_of("room-2"));
        assert!((0.0..1.0).contains(&phase_of("")));
    }

    #[test]
    fn a_new_pose_clears_the_warning_and_takes_new_references() {
        let mut scenario = scenarios::sensor_bumped();
        scenario.duration_s = 30.0;
        let bumped_pose = scenario.sensor_bumps[0].room_from_sensor;
        let start = scenario.start_stamp;
        let mut pipeline = RoomPipeline::new(scenario.sensors.clone(), Settings::default());
        let mut changes = Vec::new();
        let mut recalibrated = false;
        for s in Simulator::new(scenario, 4) {
            if !recalibrated && pipeline.is_sensor_bumped(1) {
                // A calibration finds the sensor where it now is.
                pipeline.set_room_from_sensor(1, bumped_pose);
                recalibrated = true;
            }
            changes.extend(pipeline.process(&s.scan).sensor_bumps);
        }
        assert!(recalibrated);
        let flags: Vec<(usize, bool)> = changes.iter().map(|c| (c.sensor, c.bumped)).collect();
        assert_eq!(flags, vec![(1, true), (1, false)], "{changes:?}");
        assert!(changes[1].stamp < start + 30.0);
        assert_eq!(pipeline.sensors_bumped(), 0);
    }

    #[test]
    fn normal_scans_raise_nothing_and_off_means_off() {
        let mut scenario = scenarios::three_rectangles();
        scenario.duration_s = 20.0;
        let (_, changes, _) = run(scenario);
        assert!(changes.is_empty(), "{changes:?}");
        let mut scenario = scenarios::sensor_bumped();
        scenario.duration_s = 21.0;
        let settings = Settings {
            bump_check_s: 0.0,
            ..Settings::default()
        };
        let mut pipeline = RoomPipeline::new(scenario.sensors.clone(), settings);
        for s in Simulator::new(scenario, 4) {
            assert!(pipeline.process(&s.scan).sensor_bumps.is_empty());
        }
    }
}
