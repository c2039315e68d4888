//! Fusion of the unsynchronised sensors of a room into frames on a fixed grid
//! of scan time.
//!
//! Frame `k` has stamp `k · frame_interval_s` and collects the foreground points
//! of every scan whose stamp lies in `[(k−1)·interval, k·interval)`. It is
//! emitted once every sensor of the room has sent a scan stamped at or after the
//! frame's stamp (nothing more can arrive for it), or once the newest scan of
//! any sensor is `fusion_lag_s` past it (a silent or lagging sensor does not
//! hold the room back). Both rules depend on stamps only, so how the scans of
//! different sensors interleave does not change the frames, as long as no
//! sensor lags the newest scan by more than the lag bound. A frame's points are
//! sorted by sensor and time before use, for the same reason.
//!
//! A sensor whose newest scan is more than `sensor_down_s` older than the newest
//! scan of any sensor (or that has sent nothing that long after the room's first
//! scan) is *down*: frames stop waiting for it, so a dead sensor delays frames by
//! `fusion_lag_s` only until then. Its next scan brings it back up. Both changes
//! are [`SensorChange`]s, stamped in scan time: down at its last scan (or the
//! room's first) plus `sensor_down_s`, up at the scan that brought it back.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use super::foreground::ForegroundPoint;

/// A frame waiting for its scans.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct PendingFrame {
    /// Grid index k; the frame stamp is `k · interval`.
    pub slot: i64,
    /// The foreground points gathered so far.
    pub points: Vec<ForegroundPoint>,
}

/// A sensor declared down or back up (see the module doc).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SensorChange {
    /// Index of the sensor.
    pub sensor: usize,
    /// Whether it is up (back) or down now.
    pub up: bool,
    /// Scan time of the change, seconds.
    pub stamp: f64,
}

/// The frames being gathered for one room.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Fusion {
    /// Frame interval, seconds.
    interval: f64,
    /// Lag bound, seconds.
    lag: f64,
    /// Stamp of each sensor's newest scan (NaN before its first).
    last_stamp: Vec<f64>,
    /// Newest stamp of any sensor.
    newest: f64,
    /// Slot of the last emitted frame.
    last_emitted: Option<i64>,
    /// Frames waiting, by increasing slot.
    pending: VecDeque<PendingFrame>,
    /// A sensor this far behind the newest scan is down, seconds.
    down_after: f64,
    /// Whether each sensor is down.
    down: Vec<bool>,
    /// Stamp of the room's first scan (NaN before it).
    first_stamp: f64,
    /// Point buffers to reuse (capacity only: not state).
    #[serde(skip)]
    pool: Vec<Vec<ForegroundPoint>>,
}

impl Fusion {
    /// Fusion of `sensor_count` sensors with the given frame interval, lag
    /// bound and down timeout (seconds).
    pub fn new(sensor_count: usize, interval: f64, lag: f64, down_after: f64) -> Self {
        Self {
            interval,
            lag,
            last_stamp: vec![f64::NAN; sensor_count],
            newest: f64::NEG_INFINITY,
            last_emitted: None,
            pending: VecDeque::new(),
            down_after,
            down: vec![false; sensor_count],
            first_stamp: f64::NAN,
            pool: Vec::new(),
        }
    }

    /// Whether sensor `sensor` is down.
    pub fn is_down(&self, sensor: usize) -> bool {
        self.down.get(sensor).copied().unwrap_or(false)
    }

    /// Number of sensors down.
    pub fn down_count(&self) -> usize {
        self.down.iter().filter(|d| **d).count()
    }

    /// Stamp of frame `slot`, seconds.
    pub fn frame_stamp(&self, slot: i64) -> f64 {
        slot as f64 * self.interval
    }

    /// The slot a scan stamped `stamp` belongs to (None for absurd stamps).
    pub fn slot_of(&self, stamp: f64) -> Option<i64> {
        let k = (stamp / self.interval).floor() + 1.0;
        (k.is_finite() && k.abs() < 9.0e15).then_some(k as i64)
    }

    /// Number of sensors.
    pub fn sensor_count(&self) -> usize {
        self.last_stamp.len()
    }

    /// Newest scan stamp of any sensor.
    pub fn newest(&self) -> f64 {
        self.newest
    }

    /// Newest scan stamp of `sensor` (NaN before its first).
    pub fn last_stamp(&self, sensor: usize) -> f64 {
        self.last_stamp.get(sensor).copied().unwrap_or(f64::NAN)
    }

    /// Notes a scan's arrival (before its points are added); appends the
    /// sensors it brings back up or shows to be down to `changes`.
    pub fn note_scan(&mut self, sensor: usize, stamp: f64, changes: &mut Vec<SensorChange>) {
        if let Some(s) = self.last_stamp.get_mut(sensor) {
            *s = stamp;
        }
        if self.first_stamp.is_nan() {
            self.first_stamp = stamp;
        }
        self.newest = self.newest.max(stamp);
        if let Some(down) = self.down.get_mut(sensor)
            && *down
        {
            *down = false;
            changes.push(SensorChange {
                sensor,
                up: true,
                stamp,
            });
        }
        for (k, (down, &last)) in self.down.iter_mut().zip(&self.last_stamp).enumerate() {
            let since = if last.is_nan() {
                self.first_stamp
            } else {
                last
            };
            if !*down && self.newest - since > self.down_after {
                *down = true;
                changes.push(SensorChange {
                    sensor: k,
                    up: false,
                    stamp: since + self.down_after,
                });
            }
        }
    }

    /// Adds a scan's points to its frame. Returns false (and adds nothing) when
    /// the frame was already emitted: the scan is too late for fusion.
    pub fn add(&mut self, stamp: f64, points: &[ForegroundPoint]) -> bool {
        let Some(slot) = self.slot_of(stamp) else {
            return false;
        };
        if self.last_emitted.is_some_and(|e| slot <= e) {
            return false;
        }
        let index = match self.pending.binary_search_by_key(&slot, |f| f.slot) {
            Ok(i) => i,
            Err(i) => {
                let mut buffer = self.pool.pop().unwrap_or_default();
                buffer.clear();
                self.pending.insert(
                    i,
                    PendingFrame {
                        slot,
                        points: buffer,
                    },
                );
                i
            }
        };
        self.pending[index].points.extend_from_slice(points);
        true
    }

    /// Removes and returns the oldest frame if it is complete (`flush` = at
    /// session close, everything is complete).
    pub fn pop_ready(&mut self, flush: bool) -> Option<PendingFrame> {
        let front = self.pending.front()?;
        let stamp = self.frame_stamp(front.slot);
        let all_reported = self
            .last_stamp
            .iter()
            .zip(&self.down)
            .all(|(&s, &down)| down || s >= stamp);
        let lag_passed = self.newest >= stamp + self.lag;
        if !(flush || all_reported || lag_passed) {
            return None;
        }
        let mut frame = self.pending.pop_front()?;
        self.last_emitted = Some(frame.slot);
        // Each sensor's points come in time order (its scans arrive in stamp
        // order, beams in order), except those a standing-person search adds
        // late: by sensor, then by beam time.
        frame
            .points
            .sort_by(|a, b| a.sensor.cmp(&b.sensor).then(a.t.total_cmp(&b.t)));
        Some(frame)
    }

    /// Returns a frame's point buffer for reuse.
    pub fn recycle(&mut self, frame: PendingFrame) {
        if self.pool.len() < 64 {
            self.pool.push(frame.points);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn point(sensor: usize, t: f64) -> ForegroundPoint {
        ForegroundPoint {
            x: t,
            y: 0.0,
            t,
            ray_x: 1.0,
            ray_y: 0.0,
            sensor,
        }
    }

    fn feed(f: &mut Fusion, sensor: usize, stamp: f64, out: &mut Vec<(i64, usize)>) {
        f.note_scan(sensor, stamp, &mut Vec::new());
        f.add(stamp, &[point(sensor, stamp)]);
        while let Some(frame) = f.pop_ready(false) {
            out.push((frame.slot, frame.points.len()));
            f.recycle(frame);
        }
    }

    #[test]
    fn waits_for_every_sensor_then_emits_in_order() {
        let mut f = Fusion::new(2, 0.025, 0.25, 1.0);
        let mut out = Vec::new();
        feed(&mut f, 0, 0.001, &mut out);
        feed(&mut f, 0, 0.026, &mut out);
        assert!(out.is_empty(), "sensor 1 has not reported");
        feed(&mut f, 1, 0.010, &mut out);
        assert!(out.is_empty());
        feed(&mut f, 1, 0.035, &mut out);
        assert_eq!(out, vec![(1, 2)]);
    }

    #[test]
    fn a_silent_sensor_holds_frames_only_for_the_lag() {
        let mut f = Fusion::new(2, 0.025, 0.25, 1.0);
        let mut out = Vec::new();
        let mut t = 0.0;
        while t < 0.5 {
            feed(&mut f, 0, t + 0.001, &mut out);
            t += 0.025;
        }
        assert!(!out.is_empty());
        let last = out.last().unwrap().0 as f64 * 0.025;
        assert!(
            last <= 0.5 - 0.25 + 1e-9 && last > 0.5 - 0.25 - 0.05,
            "{last}"
        );
        // A scan for an emitted frame is late.
        assert!(!f.add(0.002, &[point(1, 0.002)]));
    }

    #[test]
    fn interleaving_does_not_change_frames() {
        let run = |order: &[(usize, f64)]| {
            let mut f = Fusion::new(3, 0.025, 0.25, 1.0);
            let mut out = Vec::new();
            for &(s, t) in order {
                feed(&mut f, s, t, &mut out);
            }
            while let Some(frame) = f.pop_ready(true) {
                out.push((frame.slot, frame.points.len()));
            }
            out
        };
        let mut in_order = Vec::new();
        for k in 0..40 {
            for s in 0..3 {
                in_order.push((s, k as f64 * 0.025 + 0.003 + 0.007 * s as f64));
            }
        }
        let mut chunked = Vec::new();
        for chunk in 0..10 {
            for s in 0..3 {
                for k in chunk * 4..chunk * 4 + 4 {
                    chunked.push((s, k as f64 * 0.025 + 0.003 + 0.007 * s as f64));
                }
            }
        }
        assert_eq!(run(&in_order), run(&chunked));
    }

    /// A sensor silent for longer than the down timeout is declared down (frames
    /// then come as soon as the others have reported), and its next scan brings
    /// it back, with a change stamped in scan time each way.
    #[test]
    fn a_silent_sensor_is_declared_down_and_taken_back() {
        let mut f = Fusion::new(2, 0.025, 0.25, 1.0);
        let mut changes = Vec::new();
        // Emitted frames with the newest stamp when each was emitted.
        let mut emitted: Vec<(f64, f64)> = Vec::new();
        let mut scan =
            |f: &mut Fusion, sensor: usize, stamp: f64, changes: &mut Vec<SensorChange>| {
                f.note_scan(sensor, stamp, changes);
                f.add(stamp, &[point(sensor, stamp)]);
                while let Some(frame) = f.pop_ready(false) {
                    emitted.push((f.frame_stamp(frame.slot), f.newest()));
                    f.recycle(frame);
                }
            };
        // Both report for 1 s; then sensor 1 is silent for 3 s; then both again.
        for k in 0..200 {
            let t = k as f64 * 0.025 + 0.001;
            let silent = (1.0..4.0).contains(&t);
            scan(&mut f, 0, t, &mut changes);
            if !silent {
                scan(&mut f, 1, t + 0.002, &mut changes);
            }
            if (2.1..3.9).contains(&t) {
                assert!(f.is_down(1) && f.down_count() == 1);
            }
        }
        assert_eq!(changes.len(), 2, "{changes:?}");
        let last_before = 39.0 * 0.025 + 0.003;
        assert_eq!(changes[0].sensor, 1);
        assert!(!changes[0].up);
        assert!((changes[0].stamp - (last_before + 1.0)).abs() < 1e-9);
        assert!(changes[1].up && (changes[1].stamp - (160.0 * 0.025 + 0.003)).abs() < 1e-9);
        assert!(!f.is_down(1));
        // Held for the lag while it was merely late, not at all once down.
        let delay = |from: f64, to: f64| {
            emitted
                .iter()
                .filter(|(s, _)| (from..to).contains(s))
                .map(|(s, newest)| newest - s)
                .fold(0.0, f64::max)
        };
        assert!(delay(1.2, 1.9) > 0.2, "late: waits for the lag");
        assert!(delay(2.1, 3.9) < 0.03, "down: no wait");
        assert!(delay(4.1, 4.9) < 0.03, "back up: no wait");
    }
}
