//! Sensor time to host time (pure: the caller passes every host time in).
//!
//! A Hokuyo stamps each scan with a 24-bit millisecond counter that wraps every 4.66 h; a
//! SICK with a 32-bit microsecond counter that wraps every 71.6 min; both run at their own
//! crystal's rate. [`ClockMapper`] turns such a counter into host seconds in three steps:
//! 1. unwrap the counter (a step back of less than half the modulus is a reorder, not a wrap);
//! 2. smooth the tick quantisation with the scan period: the motor turns at a steady
//!    rate, so an alpha-beta filter on the scan sequence gives each scan's sensor time to a
//!    few tens of microseconds;
//! 3. map sensor time to host time with `offset(s) = a + drift * s`, fitted to the minima of
//!    `host_received - sensor_time_sent` over windows of a few seconds (the fastest
//!    deliveries carry the least queueing delay). A Hokuyo's scan carries only its own
//!    time: the `TM` handshake at connect gives the true offset and the first window's
//!    minimum minus it is the fixed delivery latency, subtracted from then on. A SICK
//!    telegram also carries the time it was handed to the interface, so the minimum needs no
//!    correction beyond the LAN's own latency. Either way stamps are beam-0 times rather
//!    than arrival times.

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

/// A device's free-running counter: how far it counts and how long one tick is.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DeviceClock {
    /// The counter wraps to 0 here.
    pub modulus: u64,
    /// Seconds per tick.
    pub tick_s: f64,
}

impl DeviceClock {
    /// Hokuyo SCIP 2.0: 24-bit milliseconds.
    pub const SCIP: DeviceClock = DeviceClock {
        modulus: TIMESTAMP_MODULUS,
        tick_s: 1.0e-3,
    };
    /// SICK CoLa: 32-bit microseconds since power-up.
    pub const COLA: DeviceClock = DeviceClock {
        modulus: crate::cola::CLOCK_MODULUS,
        tick_s: 1.0e-6,
    };
}

/// Unwraps a wrapping counter into a monotonic count.
#[derive(Clone, Debug)]
pub struct CounterUnwrap {
    modulus: i64,
    /// The previous raw counter value.
    last: Option<i64>,
    /// Ticks since the first value.
    total: i64,
}

impl CounterUnwrap {
    pub fn new(modulus: u64) -> CounterUnwrap {
        CounterUnwrap {
            modulus: modulus.clamp(2, 1 << 62) as i64,
            last: None,
            total: 0,
        }
    }

    /// Ticks since the first value seen (may step back a little on a reorder).
    pub fn unwrap(&mut self, raw: u64) -> i64 {
        let modulus = self.modulus;
        let raw = (raw % modulus as u64) as i64;
        if let Some(last) = self.last {
            let mut delta = (raw - last).rem_euclid(modulus);
            if delta >= modulus / 2 {
                delta -= modulus;
            }
            self.total += delta;
        }
        self.last = Some(raw);
        self.total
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
    /// Seconds per counter tick.
    tick_s: f64,
    /// The nominal scan period (from the device's motor speed), seconds.
    nominal_period: f64,
    unwrap: CounterUnwrap,
    /// Unwrapped counter of the first value, so sensor seconds stay small and precise.
    origin: Option<i64>,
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
    /// A mapper for a device with `clock` whose scans come every `nominal_period` seconds.
    pub fn new(settings: ClockSettings, clock: DeviceClock, nominal_period: f64) -> Self {
        ClockMapper {
            settings,
            tick_s: clock.tick_s,
            nominal_period,
            unwrap: CounterUnwrap::new(clock.modulus),
            origin: None,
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

    /// Sensor seconds of a raw counter value (the middle of its tick).
    fn sensor_seconds(&mut self, raw: u64) -> f64 {
        let total = self.unwrap.unwrap(raw);
        let origin = *self.origin.get_or_insert(total);
        (total - origin) as f64 * self.tick_s + self.tick_s / 2.0
    }

    /// One `TM1` exchange: the host times just before the request and just after the
    /// answer, and the counter the device answered. Call for several exchanges before the
    /// first scan; the one with the shortest round trip wins.
    pub fn sync(&mut self, host_sent: f64, raw: u64, host_received: f64) -> f64 {
        let sensor = self.sensor_seconds(raw);
        let offset = (host_sent + host_received) / 2.0 - sensor;
        let round_trip = host_received - host_sent;
        if round_trip < self.sync_round_trip {
            self.sync_round_trip = round_trip;
            self.sync_offset = Some(offset);
        }
        round_trip
    }

    /// Host time (seconds since the Unix epoch) of a scan the device stamped `raw` (SCIP:
    /// the scan's only time), which arrived complete at `host_received`.
    pub fn stamp(&mut self, raw: u64, host_received: f64) -> f64 {
        let measured = self.sensor_seconds(raw);
        let sensor = self.filter_period(measured);
        self.observe(sensor, host_received - sensor);
        self.monotonic(sensor, host_received - sensor)
    }

    /// Host time of a scan whose first beam the device stamped `raw_start` and which it sent
    /// at `raw_sent` (CoLa), arriving complete at `host_received`.
    pub fn stamp_sent(&mut self, raw_start: u64, raw_sent: u64, host_received: f64) -> f64 {
        let measured = self.sensor_seconds(raw_start);
        let sent = self.sensor_seconds(raw_sent);
        let sensor = self.filter_period(measured);
        self.observe(sensor, host_received - sent);
        self.monotonic(sensor, host_received - sent)
    }

    /// `sensor` mapped to host time, never at or before the last stamp given.
    fn monotonic(&mut self, sensor: f64, fallback_offset: f64) -> f64 {
        let offset = self.offset_at(sensor).unwrap_or(fallback_offset);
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

    /// `host - sensor` at sensor time `s`: the fitted line less the delivery latency; before
    /// the first window closes, the sync's offset, else the open window's minimum so far.
    fn offset_at(&self, s: f64) -> Option<f64> {
        match (self.fit, self.latency) {
            (Some((s_ref, a, drift)), Some(latency)) => Some(a + drift * (s - s_ref) - latency),
            _ => self.sync_offset.or(self.window.map(|w| w.1.1)),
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
        let mut u = CounterUnwrap::new(TIMESTAMP_MODULUS);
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
        let raw_at = |host: f64| -> u64 {
            let ms = counter0_ms + (host - host0) * 1000.0 * (1.0 + drift);
            ms.floor() as u64 % TIMESTAMP_MODULUS
        };
        let mut mapper = ClockMapper::new(ClockSettings::default(), DeviceClock::SCIP, period);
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

    /// A SICK at 25 Hz whose microsecond clock wraps 3 s in and runs 30 ppm slow, each
    /// telegram sent 2 ms after its sweep and delivered with exponential queueing: stamps
    /// are the true first-beam times to well under a millisecond from the first window on,
    /// strictly increasing across the wrap.
    #[test]
    fn transmission_times_anchor_a_microsecond_clock_across_its_wrap() {
        let mut rng = Pcg64::seed_from_u64(11);
        let period = 0.04;
        let drift = -30.0e-6;
        let host0 = 1.765e9;
        let counter0_us = (DeviceClock::COLA.modulus - 3_000_000) as f64;
        let raw_at = |host: f64| -> u64 {
            let us = counter0_us + (host - host0) * 1.0e6 * (1.0 + drift);
            us.floor() as u64 % DeviceClock::COLA.modulus
        };
        let mut mapper = ClockMapper::new(ClockSettings::default(), DeviceClock::COLA, period);
        let mut last = f64::MIN;
        let mut worst = 0.0f64;
        for k in 0..(60.0 / period) as usize {
            let truth = host0 + k as f64 * period;
            let sent = truth + 0.75 * period + 0.002;
            let received = sent + 0.0002 - 0.001 * (1.0 - rng.random::<f64>()).ln();
            let stamp = mapper.stamp_sent(raw_at(truth), raw_at(sent), received);
            assert!(stamp > last, "scan {k}: {stamp} after {last}");
            last = stamp;
            if k as f64 * period > 6.0 {
                worst = worst.max((stamp - truth).abs());
            }
        }
        // The 0.2 ms delivery floor plus the first windows' queueing stay under 0.8 ms.
        assert!(worst < 0.8e-3, "worst stamp error {worst} s");
        assert!(
            (mapper.drift() + drift).abs() < 10.0e-6,
            "drift {}",
            mapper.drift()
        );
    }
}
