//! Sensor time to host time (pure: the caller passes every host time in).
//!
//! A Hokuyo stamps each scan with a 24-bit millisecond counter that wraps every
//! 4.66 h and runs at its own crystal's rate. [`ClockMapper`] turns it into host
//! seconds in three steps:
//! 1. unwrap the counter (a step back of less than half the modulus is a reorder, not a wrap);
//! 2. smooth the millisecond quantisation with the scan period: the motor turns at a steady
//!    rate, so an alpha-beta filter on the scan sequence gives each scan's sensor time to a
//!    few tens of microseconds;
//! 3. map sensor time to host time with `offset(s) = a + drift * s`, fitted to the minima of
//!    `host_received - sensor_time` over windows of a few seconds (the fastest deliveries
//!    carry the least queueing delay). The `TM` handshake at connect gives the true offset;
//!    the first window's minimum minus it is the fixed delivery latency, subtracted from
//!    then on, so stamps are beam-0 times rather than arrival times.

use std::collections::VecDeque;

use crate::scip::TIMESTAMP_MODULUS;

/// Tuning of the mapping; the defaults suit a 10–40 Hz scanner.
#[derive(Clone, Debug, PartialEq)]
pub struct ClockSettings {
    /// Seconds of sensor time per minimum window.
    pub window_s: f64,
    /// Windows the drift fit spans (a bounded history: `windows * window_s` seconds).
    pub windows: usize,
    /// Gain of the period filter on each scan's residual.
    pub alpha: f64,
    /// Gain of the period estimate.
    pub beta: f64,
    /// A residual beyond this (seconds) restarts the period filter (a stall, a reset).
    pub reset_s: f64,
}

impl Default for ClockSettings {
    fn default() -> Self {
        ClockSettings {
            window_s: 5.0,
            windows: 60,
            alpha: 0.002,
            beta: 1.0e-6,
            reset_s: 0.003,
        }
    }
}

/// Unwraps the 24-bit millisecond counter into a monotonic count.
#[derive(Clone, Debug, Default)]
pub struct CounterUnwrap {
    /// The previous raw counter value.
    last: Option<u32>,
    /// Milliseconds since the first value.
    total_ms: i64,
}

impl CounterUnwrap {
    /// Milliseconds since the first value seen (may step back a little on a reorder).
    pub fn unwrap(&mut self, raw_ms: u32) -> i64 {
        let modulus = TIMESTAMP_MODULUS as i64;
        let raw = raw_ms as i64 % modulus;
        if let Some(last) = self.last {
            let mut delta = (raw - last as i64).rem_euclid(modulus);
            if delta >= modulus / 2 {
                delta -= modulus;
            }
            self.total_ms += delta;
        }
        self.last = Some(raw as u32);
        self.total_ms
    }
}

/// The alpha-beta filter on the scan sequence (step 2).
#[derive(Clone, Debug)]
struct PeriodFilter {
    /// Filtered sensor time of the last scan, seconds.
    time: f64,
    /// Estimated scan period in sensor seconds.
    period: f64,
}

/// Sensor-to-host clock mapping of one sensor connection.
#[derive(Clone, Debug)]
pub struct ClockMapper {
    settings: ClockSettings,
    /// The nominal scan period (from the device's motor speed), seconds.
    nominal_period: f64,
    unwrap: CounterUnwrap,
    /// Raw counter of the first scan, so sensor seconds stay small and precise.
    origin_ms: Option<i64>,
    period: Option<PeriodFilter>,
    /// `host - sensor` from the `TM` exchange with the shortest round trip so far.
    sync_offset: Option<f64>,
    /// That exchange's round trip, seconds.
    sync_round_trip: f64,
    /// The first window's delivery latency (its minimum minus the sync offset).
    latency: Option<f64>,
    /// The open window: its start and its minimum `(sensor time, host - sensor)`.
    window: Option<(f64, (f64, f64))>,
    /// Closed windows' minima, oldest first, at most `settings.windows`.
    minima: VecDeque<(f64, f64)>,
    /// The fitted `offset(s) = a + drift * (s - s_ref)`: (s_ref, a, drift).
    fit: Option<(f64, f64, f64)>,
    /// The last stamp given, to keep stamps strictly increasing.
    last_stamp: Option<f64>,
}

impl ClockMapper {
    /// A mapper for a device whose scans come every `nominal_period` seconds.
    pub fn new(settings: ClockSettings, nominal_period: f64) -> Self {
        ClockMapper {
            settings,
            nominal_period,
            unwrap: CounterUnwrap::default(),
            origin_ms: None,
            period: None,
            sync_offset: None,
            sync_round_trip: f64::INFINITY,
            latency: None,
            window: None,
            minima: VecDeque::new(),
            fit: None,
            last_stamp: None,
        }
    }

    /// Sensor seconds of a raw counter value (the middle of its millisecond).
    fn sensor_seconds(&mut self, raw_ms: u32) -> f64 {
        let total = self.unwrap.unwrap(raw_ms);
        let origin = *self.origin_ms.get_or_insert(total);
        (total - origin) as f64 / 1000.0 + 0.0005
    }

    /// One `TM1` exchange: the host times just before the request and just after the
    /// answer, and the counter the device answered. Call for several exchanges before the
    /// first scan; the one with the shortest round trip wins.
    pub fn sync(&mut self, host_sent: f64, raw_ms: u32, host_received: f64) -> f64 {
        let sensor = self.sensor_seconds(raw_ms);
        let offset = (host_sent + host_received) / 2.0 - sensor;
        let round_trip = host_received - host_sent;
        if round_trip < self.sync_round_trip {
            self.sync_round_trip = round_trip;
            self.sync_offset = Some(offset);
        }
        round_trip
    }

    /// Host time (seconds since the Unix epoch) of a scan the device stamped `raw_ms`, which
    /// arrived complete at `host_received`.
    pub fn stamp(&mut self, raw_ms: u32, host_received: f64) -> f64 {
        let measured = self.sensor_seconds(raw_ms);
        let sensor = self.filter_period(measured);
        self.observe(sensor, host_received - sensor);
        let offset = self.offset_at(sensor).unwrap_or(host_received - sensor);
        let mut stamp = sensor + offset;
        if let Some(last) = self.last_stamp
            && stamp <= last
        {
            stamp = last + 1.0e-6;
        }
        self.last_stamp = Some(stamp);
        stamp
    }

    /// Step 2: the scan's sensor time with the millisecond quantisation filtered out.
    fn filter_period(&mut self, measured: f64) -> f64 {
        let s = &self.settings;
        let Some(f) = &mut self.period else {
            self.period = Some(PeriodFilter {
                time: measured,
                period: self.nominal_period,
            });
            return measured;
        };
        let elapsed = measured - f.time;
        let scans = (elapsed / f.period).round().max(1.0);
        let predicted = f.time + scans * f.period;
        let residual = measured - predicted;
        if residual.abs() > s.reset_s || !residual.is_finite() {
            f.time = measured;
            f.period = self.nominal_period;
            return measured;
        }
        f.time = predicted + s.alpha * residual;
        f.period += s.beta * residual / scans;
        f.time
    }

    /// Step 3: collects the windows' minima and refits the offset line when one closes.
    fn observe(&mut self, sensor: f64, offset: f64) {
        match &mut self.window {
            None => self.window = Some((sensor, (sensor, offset))),
            Some((start, min)) => {
                if offset < min.1 {
                    *min = (sensor, offset);
                }
                if sensor - *start >= self.settings.window_s {
                    let closed = *min;
                    self.window = Some((sensor, (sensor, offset)));
                    if self.latency.is_none() {
                        self.latency = Some(self.sync_offset.map_or(0.0, |sync| closed.1 - sync));
                    }
                    self.minima.push_back(closed);
                    while self.minima.len() > self.settings.windows.max(1) {
                        self.minima.pop_front();
                    }
                    self.refit();
                }
            }
        }
    }

    /// Least-squares line through the windows' minima.
    fn refit(&mut self) {
        let n = self.minima.len() as f64;
        let s_ref = self.minima.iter().map(|m| m.0).sum::<f64>() / n;
        let mean = self.minima.iter().map(|m| m.1).sum::<f64>() / n;
        let (mut sxy, mut sxx) = (0.0, 0.0);
        for (s, o) in &self.minima {
            sxy += (s - s_ref) * (o - mean);
            sxx += (s - s_ref) * (s - s_ref);
        }
        let drift = if self.minima.len() >= 2 && sxx > 0.0 {
            sxy / sxx
        } else {
            0.0
        };
        self.fit = Some((s_ref, mean, drift));
    }

    /// `host - sensor` at sensor time `s`: the fitted line less the delivery latency, or the
    /// sync's offset before the first window closes.
    fn offset_at(&self, s: f64) -> Option<f64> {
        match (self.fit, self.latency) {
            (Some((s_ref, a, drift)), Some(latency)) => Some(a + drift * (s - s_ref) - latency),
            _ => self.sync_offset,
        }
    }

    /// The current estimate of `host - sensor` at the last scan, seconds (a metric).
    pub fn offset(&self) -> Option<f64> {
        let s = self.period.as_ref().map_or(0.0, |p| p.time);
        self.offset_at(s)
    }

    /// The estimated drift of the host clock against the sensor's, seconds per second.
    pub fn drift(&self) -> f64 {
        self.fit.map_or(0.0, |f| f.2)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_pcg::Pcg64;

    #[test]
    fn the_counter_unwraps_across_the_24_bit_wrap_and_tolerates_a_reorder() {
        let mut u = CounterUnwrap::default();
        assert_eq!(u.unwrap(0xFF_FFF0), 0);
        assert_eq!(u.unwrap(0x00_0005), 21);
        assert_eq!(u.unwrap(0x00_0003), 19);
        assert_eq!(u.unwrap(0xFF_FFFF), 15);
    }

    /// A device 50 ppm fast, whose counter starts 30 s before the wrap, seen over a link
    /// with 3 ms fixed latency plus exponential queueing (2 ms mean): after the first three
    /// windows stamps are within 1 ms of the true beam-0 times (the counter's millisecond
    /// and the `TM` round trip bound that), scan-to-scan jitter is under 20 µs RMS, stamps
    /// strictly increase across the wrap and the drift is found.
    #[test]
    fn stamps_follow_the_true_clock_through_drift_jitter_and_the_wrap() {
        let mut rng = Pcg64::seed_from_u64(7);
        let period = 0.025;
        let drift = 50.0e-6;
        let host0 = 1.765e9;
        let counter0_ms = (TIMESTAMP_MODULUS - 30_000) as f64;
        let raw_at = |host: f64| -> u32 {
            let ms = counter0_ms + (host - host0) * 1000.0 * (1.0 + drift);
            (ms.floor() as u64 % TIMESTAMP_MODULUS) as u32
        };
        let mut mapper = ClockMapper::new(ClockSettings::default(), period);
        for k in 0..5 {
            let sent = host0 - 1.0 + k as f64 * 0.01;
            let rtt = 0.0004 + rng.random::<f64>() * 0.002;
            mapper.sync(sent, raw_at(sent + rtt / 2.0), sent + rtt);
        }
        let mut last = f64::MIN;
        let mut worst = 0.0f64;
        let (mut jitter_sq, mut jitter_n) = (0.0, 0);
        let mut last_error = None;
        for k in 0..(120.0 / period) as usize {
            let truth = host0 + k as f64 * period;
            let queue = -0.002 * (1.0 - rng.random::<f64>()).ln();
            let received = truth + 0.75 * period + 0.003 + queue;
            let stamp = mapper.stamp(raw_at(truth), received);
            assert!(stamp > last, "scan {k}: {stamp} after {last}");
            last = stamp;
            if k as f64 * period > 15.0 {
                let error = stamp - truth;
                worst = worst.max(error.abs());
                if let Some(last_error) = last_error {
                    jitter_sq += (error - last_error) * (error - last_error);
                    jitter_n += 1;
                }
                last_error = Some(error);
            }
        }
        assert!(worst < 1.0e-3, "worst stamp error {worst} s");
        let jitter = (jitter_sq / jitter_n as f64).sqrt();
        assert!(jitter < 2.0e-5, "jitter {jitter} s RMS");
        assert!(
            (mapper.drift() + drift).abs() < 10.0e-6,
            "drift {}",
            mapper.drift()
        );
    }
}
