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
    /// Point buffers to reuse (capacity only: not state).
    #[serde(skip)]
    pool: Vec<Vec<ForegroundPoint>>,
}

impl Fusion {
    /// Fusion of `sensor_count` sensors with the given frame interval and lag bound.
    pub fn new(sensor_count: usize, interval: f64, lag: f64) -> Self {
        Self {
            interval,
            lag,
            last_stamp: vec![f64::NAN; sensor_count],
            newest: f64::NEG_INFINITY,
            last_emitted: None,
            pending: VecDeque::new(),
            pool: Vec::new(),
        }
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

    /// Notes a scan's arrival (before its points are added).
    pub fn note_scan(&mut self, sensor: usize, stamp: f64) {
        if let Some(s) = self.last_stamp.get_mut(sensor) {
            *s = stamp;
        }
        self.newest = self.newest.max(stamp);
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
        let all_reported = self.last_stamp.iter().all(|&s| s >= stamp);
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
        f.note_scan(sensor, stamp);
        f.add(stamp, &[point(sensor, stamp)]);
        while let Some(frame) = f.pop_ready(false) {
            out.push((frame.slot, frame.points.len()));
            f.recycle(frame);
        }
    }

    #[test]
    fn waits_for_every_sensor_then_emits_in_order() {
        let mut f = Fusion::new(2, 0.025, 0.25);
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
        let mut f = Fusion::new(2, 0.025, 0.25);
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
            let mut f = Fusion::new(3, 0.025, 0.25);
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
}
