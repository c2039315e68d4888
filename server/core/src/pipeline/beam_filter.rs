//! Per-beam scalar Kalman filter with the paper's abrupt-change reset (eq. 2–4).
//!
//! Each beam's range is a constant (A = 1) disturbed by process noise Q; the
//! measurement noise R comes from [`SensorModel::range_sigma`], so it grows
//! with range. When a measurement differs from the last estimate by more than
//! the threshold (a person stepping into or out of the beam), A becomes 0 and
//! the prediction is the measurement itself (eq. 4): the filter follows jumps at
//! once and only smooths the small, noisy changes.

use serde::{Deserialize, Serialize};

use crate::sensor::SensorModel;

/// Filter state of every beam of one sensor.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct BeamFilter {
    /// Posterior range estimate per beam, metres; NaN = no return.
    estimate: Vec<f32>,
    /// Posterior variance per beam, square metres.
    variance: Vec<f32>,
}

/// Parameters of the beam filter, taken from `Settings`.
#[derive(Clone, Copy, Debug)]
pub struct BeamFilterParams {
    /// Process noise standard deviation per scan, metres (Q = sigma²).
    pub process_sigma_m: f64,
    /// Fixed part of the reset threshold, metres.
    pub reset_threshold_m: f64,
    /// Range-dependent part of the reset threshold, in measurement sigmas.
    pub reset_sigmas: f64,
}

impl BeamFilter {
    /// A filter for `beam_count` beams, with no estimate yet.
    pub fn new(beam_count: usize) -> Self {
        Self {
            estimate: vec![f32::NAN; beam_count],
            variance: vec![0.0; beam_count],
        }
    }

    /// The current estimates, metres (NaN = no return).
    pub fn estimate(&self) -> &[f32] {
        &self.estimate
    }

    /// Feeds one scan (ranges of the right length; invalid returns are NaN or
    /// outside the limits) and updates every beam's estimate.
    pub fn update(&mut self, model: &SensorModel, ranges: &[f32], params: &BeamFilterParams) {
        let q = (params.process_sigma_m * params.process_sigma_m) as f32;
        for ((x, p), &z) in self
            .estimate
            .iter_mut()
            .zip(self.variance.iter_mut())
            .zip(ranges.iter())
        {
            if !model.is_return(z) {
                // No return: the beam no longer sees what it saw.
                *x = f32::NAN;
                continue;
            }
            let sigma = model.range_sigma(z as f64);
            let r = (sigma * sigma) as f32;
            let threshold = (params.reset_threshold_m + params.reset_sigmas * sigma) as f32;
            if !x.is_finite() || (z - *x).abs() > threshold {
                // Eq. 4: A = 0, the prediction is the measurement.
                *x = z;
                *p = r;
                continue;
            }
            // Eq. 2 with A = I, then eq. 3 with H = 1.
            let prior = *p + q;
            let gain = prior / (prior + r);
            *x += gain * (z - *x);
            *p = (1.0 - gain) * prior;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    fn params() -> BeamFilterParams {
        BeamFilterParams {
            process_sigma_m: 0.002,
            reset_threshold_m: 0.03,
            reset_sigmas: 3.0,
        }
    }

    fn one_beam_model() -> SensorModel {
        SensorModel {
            beam_count: 1,
            ..SensorModel::utm30lx()
        }
    }

    #[test]
    fn smooths_noise_of_a_static_beam() {
        let model = one_beam_model();
        let mut filter = BeamFilter::new(1);
        let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
        let sigma = model.range_sigma(3.0);
        let noise = Normal::new(0.0, sigma).unwrap();
        let (mut raw_sq, mut filtered_sq) = (0.0, 0.0);
        for k in 0..2000 {
            let z = 3.0 + noise.sample(&mut rng);
            filter.update(&model, &[z as f32], &params());
            if k >= 100 {
                raw_sq += (z - 3.0).powi(2);
                filtered_sq += (filter.estimate()[0] as f64 - 3.0).powi(2);
            }
        }
        assert!(
            filtered_sq < 0.25 * raw_sq,
            "filtered {filtered_sq} raw {raw_sq}"
        );
    }

    #[test]
    fn resets_on_an_abrupt_change() {
        let model = one_beam_model();
        let mut filter = BeamFilter::new(1);
        for _ in 0..50 {
            filter.update(&model, &[4.0], &params());
        }
        filter.update(&model, &[1.5], &params());
        assert_eq!(filter.estimate()[0], 1.5);
        filter.update(&model, &[4.0], &params());
        assert_eq!(filter.estimate()[0], 4.0);
    }

    #[test]
    fn invalid_returns_clear_the_beam() {
        let model = SensorModel {
            beam_count: 3,
            ..SensorModel::utm30lx()
        };
        let mut filter = BeamFilter::new(3);
        filter.update(&model, &[f32::NAN, f32::INFINITY, 0.01], &params());
        assert!(filter.estimate().iter().all(|x| x.is_nan()));
        filter.update(&model, &[2.0, 2.0, 2.0], &params());
        assert!(filter.estimate().iter().all(|x| *x == 2.0));
    }
}
