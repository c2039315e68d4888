//! Sensor poses from a slender rod (the localization paper's section 4.2), or
//! from the static room alone ([`scene`]: markerless registration of the backgrounds).
//!
//! The rod (1.6 cm across) is stood at a few spots that every sensor can see;
//! each sensor scans the empty room once (the background) and each placement a
//! few times. [`calibrate`] finds the rod in every sensor's view of every
//! placement ([`detect`]), then solves each sensor's `room_from_sensor` by
//! weighted least squares over its placements ([`solve`]). Placements with a known
//! position anchor the room frame; when none is known, placement 0 is the origin
//! and placement 1 lies on the +x axis, and the spots are solved with the poses.
//!
//! A sensor that misses the rod in some placement (occluded, or the rod fell
//! between two beams far away) is normal as long as it sees two or more. Errors:
//! - [`CalibrationError::RodNotFound`]: no sensor found the rod in a placement;
//! - [`CalibrationError::TooFewPlacements`]: a sensor found it in fewer than two;
//! - [`CalibrationError::Degenerate`]: a sensor's sightings are all at one spot;
//!   one known position only (fixes no rotation) or known positions that coincide;
//!   with no known position, placements 0 and 1 at one spot (no +x axis); a sensor
//!   sharing fewer than two distinct spots with the sensors already located (the
//!   unknown-spot problem is underdetermined); or a predicted standard deviation of
//!   a sensor's angle or position beyond the settings' bounds (spots too close).
//!   Spots on one line, even through a sensor, are not degenerate: two distinct
//!   points with range and bearing fix a 2-D pose.
//! - [`CalibrationError::BadInput`] and [`CalibrationError::NoBackground`] for input
//!   that cannot be used (unknown sensor, beam count, non-finite values).
//!
//! A sighting that ends up more than `outlier_residual_m` from its solved spot is
//! taken for a misdetection, dropped, and the solve repeated (while every sensor
//! keeps two placements).

mod detect;
pub mod scene;
mod solve;

#[cfg(test)]
mod tests;

use nalgebra::{Isometry2, Point2};

use crate::sensor::SensorModel;
use crate::settings::{closed, declare_settings};

/// One scan from one sensor, as given to calibration.
#[derive(Clone, Debug, PartialEq)]
pub struct RodScan {
    /// Index of the sensor in the `models` slice given to [`calibrate`].
    pub sensor: usize,
    /// Ranges in metres, one per beam; NaN (or anything outside the model's limits) = no return.
    pub ranges: Vec<f32>,
}

/// The rod standing at one spot, and the scans taken of it.
#[derive(Clone, Debug, PartialEq)]
pub struct Placement {
    /// The rod's centre in the room frame when it was measured; `None` = solve it.
    pub position: Option<Point2<f64>>,
    /// Repeated scans of the rod at this spot, any number per sensor.
    pub scans: Vec<RodScan>,
}

declare_settings! {
    /// Tunables of rod detection and of the pose solve.
    pub struct CalibrationSettings {
        /// Radius of the rod, metres (the paper's rod: 0.008).
        rod_radius_m: f64 = 0.008, closed(1e-4, 0.5), "m";
        /// A return at least this much nearer than the background is foreground, metres.
        foreground_margin_m: f64 = 0.05, closed(0.0, 5.0), "m";
        /// Fraction of a placement's scans in which a beam must be foreground.
        min_foreground_fraction: f64 = 0.5, closed(0.0, 1.0), "";
        /// Largest range step between neighbouring beams of one object, metres.
        cluster_jump_m: f64 = 0.05, closed(1e-4, 5.0), "m";
        /// How much wider than the rod's diameter a sighting may be (beam width, noise), metres.
        width_tolerance_m: f64 = 0.02, closed(0.0, 1.0), "m";
        /// Lower bound on the standard deviation of a rod centre (model error), metres.
        centre_sigma_floor_m: f64 = 0.001, closed(1e-6, 1.0), "m";
        /// Candidates that recur within this distance in other placements are static clutter, metres.
        clutter_radius_m: f64 = 0.03, closed(0.0, 1.0), "m";
        /// Spots closer than this count as one, metres (two distinct spots fix a 2-D pose).
        min_separation_m: f64 = 0.05, closed(1e-4, 10.0), "m";
        /// Largest acceptable predicted standard deviation of a sensor's angle, radians.
        max_theta_sigma_rad: f64 = 0.02, closed(1e-6, 1.0), "rad";
        /// Largest acceptable predicted standard deviation of a sensor's position, metres.
        max_position_sigma_m: f64 = 0.05, closed(1e-6, 10.0), "m";
        /// A sighting this far from its solved spot is dropped as a misdetection, metres.
        outlier_residual_m: f64 = 0.05, closed(1e-3, 100.0), "m";
    }
}

/// The solved pose of one sensor.
#[derive(Clone, Debug, PartialEq)]
pub struct SensorCalibration {
    /// Pose of the sensor in the room frame; `room_from_sensor * point_in_sensor` is a room point.
    pub room_from_sensor: Isometry2<f64>,
    /// RMS distance between the sensor's rod centres (mapped to the room) and the spots, metres.
    pub residual_m: f64,
    /// Number of placements in which this sensor found the rod.
    pub placements_seen: usize,
}

/// The result of a calibration.
#[derive(Clone, Debug, PartialEq)]
pub struct Calibration {
    /// One entry per sensor, in the order of the `models` slice.
    pub sensors: Vec<SensorCalibration>,
    /// Rod centre per placement in the room frame (known positions are returned as given).
    pub placements: Vec<Point2<f64>>,
    /// RMS over every sighting of the distance between the sighting and its spot, metres.
    pub rms_m: f64,
}

/// Why a calibration failed; every variant names what the user has to fix.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum CalibrationError {
    /// The sensor has no scan in the background.
    #[error("sensor {sensor} has no background scan of the empty room")]
    NoBackground {
        /// Index of the sensor.
        sensor: usize,
    },
    /// No sensor found the rod in the placement; `sensor` is one that tried.
    #[error(
        "the rod was not found in placement {placement} (sensor {sensor} and every other sensor missed it)"
    )]
    RodNotFound {
        /// Index of a sensor that scanned the placement (the first one).
        sensor: usize,
        /// Index of the placement.
        placement: usize,
    },
    /// The sensor found the rod in fewer than two placements.
    #[error("sensor {sensor} found the rod in {seen} placement(s); at least two are needed")]
    TooFewPlacements {
        /// Index of the sensor.
        sensor: usize,
        /// Placements in which it found the rod.
        seen: usize,
    },
    /// The placements leave a pose or spot undetermined.
    #[error("degenerate calibration geometry: {detail}")]
    Degenerate {
        /// What is undetermined, naming the sensor or placement.
        detail: String,
    },
    /// Malformed input (unknown sensor, wrong beam count, non-finite position or setting).
    #[error("bad calibration input: {detail}")]
    BadInput {
        /// What is wrong, naming the scan.
        detail: String,
    },
}

/// Finds the rod in every placement and solves every sensor's pose.
pub fn calibrate(
    models: &[SensorModel],
    background: &[RodScan],
    placements: &[Placement],
    settings: &CalibrationSettings,
) -> Result<Calibration, CalibrationError> {
    validate(models, background, placements, settings)?;
    let sensor_count = models.len();

    let backgrounds = (0..sensor_count)
        .map(|s| {
            let scans: Vec<&[f32]> = background
                .iter()
                .filter(|b| b.sensor == s)
                .map(|b| b.ranges.as_slice())
                .collect();
            if scans.is_empty() {
                Err(CalibrationError::NoBackground { sensor: s })
            } else {
                Ok(detect::Background::from_scans(&models[s], &scans))
            }
        })
        .collect::<Result<Vec<_>, _>>()?;

    // Candidates per (sensor, placement), then static clutter and ambiguity removed.
    let mut candidates: Vec<Vec<Vec<detect::Candidate>>> = vec![Vec::new(); sensor_count];
    for (s, per_sensor) in candidates.iter_mut().enumerate() {
        for placement in placements {
            let scans: Vec<&[f32]> = placement
                .scans
                .iter()
                .filter(|r| r.sensor == s)
                .map(|r| r.ranges.as_slice())
                .collect();
            per_sensor.push(detect::rod_candidates(
                &models[s],
                &backgrounds[s],
                &scans,
                settings,
            ));
        }
    }
    let mut observations = Vec::new();
    for (s, per_sensor) in candidates.iter().enumerate() {
        for (j, found) in per_sensor.iter().enumerate() {
            if let Some(c) = pick_rod(per_sensor, j, found, settings) {
                observations.push(solve::Observation {
                    sensor: s,
                    placement: j,
                    centre_in_sensor: c.sighting.centre_in_sensor,
                    information: c.sighting.information,
                });
            }
        }
    }

    for (j, placement) in placements.iter().enumerate() {
        if !observations.iter().any(|o| o.placement == j) {
            let sensor = placement.scans.iter().map(|r| r.sensor).min().unwrap_or(0);
            return Err(CalibrationError::RodNotFound {
                sensor,
                placement: j,
            });
        }
    }
    for s in 0..sensor_count {
        let seen = observations.iter().filter(|o| o.sensor == s).count();
        if seen < 2 {
            return Err(CalibrationError::TooFewPlacements { sensor: s, seen });
        }
    }

    let known: Vec<Option<Point2<f64>>> = placements.iter().map(|p| p.position).collect();
    let mut solution = solve::solve(sensor_count, &known, &observations, settings)
        .map_err(|detail| CalibrationError::Degenerate { detail })?;
    // A wrong sighting (clutter taken for the rod) shows as one large residual: drop
    // the worst one and solve again, while every sensor keeps two placements and
    // every placement a sensor.
    while let Some((worst, &residual)) = solution
        .residuals
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
    {
        if residual.is_nan() || residual <= settings.outlier_residual_m {
            break;
        }
        let o = &observations[worst];
        let sensor_keeps = observations.iter().filter(|x| x.sensor == o.sensor).count() > 2;
        let placement_keeps = observations
            .iter()
            .filter(|x| x.placement == o.placement)
            .count()
            > 1;
        if !(sensor_keeps && placement_keeps) {
            break;
        }
        let mut fewer = observations.clone();
        fewer.remove(worst);
        match solve::solve(sensor_count, &known, &fewer, settings) {
            Ok(s) => {
                observations = fewer;
                solution = s;
            }
            Err(_) => break,
        }
    }

    let rms = |values: &mut dyn Iterator<Item = f64>| {
        let (sum, count) = values.fold((0.0, 0usize), |(s, n), r| (s + r * r, n + 1));
        if count == 0 {
            0.0
        } else {
            (sum / count as f64).sqrt()
        }
    };
    let sensors = (0..sensor_count)
        .map(|s| {
            let mut own = observations
                .iter()
                .zip(&solution.residuals)
                .filter(|(o, _)| o.sensor == s)
                .map(|(_, r)| *r);
            SensorCalibration {
                room_from_sensor: solution.poses[s],
                residual_m: rms(&mut own),
                placements_seen: observations.iter().filter(|o| o.sensor == s).count(),
            }
        })
        .collect();
    let rms_m = rms(&mut solution.residuals.iter().copied());
    let placements = known
        .iter()
        .zip(&solution.positions)
        .map(|(k, solved)| k.unwrap_or(*solved))
        .collect();
    Ok(Calibration {
        sensors,
        placements,
        rms_m,
    })
}

/// The rod among one placement's candidates. Furniture that was not there when
/// the background was taken shows up at the same spot in every placement; a
/// candidate is taken for such clutter when it recurs in another placement that
/// also holds a different candidate (the rod, elsewhere). If more than one
/// candidate remains, the view is ambiguous and the rod counts as unseen.
fn pick_rod<'a>(
    per_sensor: &[Vec<detect::Candidate>],
    placement: usize,
    found: &'a [detect::Candidate],
    settings: &CalibrationSettings,
) -> Option<&'a detect::Candidate> {
    let near = |a: &detect::Candidate, b: &detect::Candidate| {
        (a.sighting.centre_in_sensor - b.sighting.centre_in_sensor).norm()
            <= settings.clutter_radius_m
    };
    let is_clutter = |c: &detect::Candidate| {
        per_sensor.iter().enumerate().any(|(k, others)| {
            k != placement
                && others.iter().any(|o| near(o, c))
                && others.iter().any(|o| !near(o, c))
        })
    };
    let mut moving = found.iter().filter(|c| !is_clutter(c));
    match (moving.next(), moving.next()) {
        (Some(c), None) => Some(c),
        _ => None,
    }
}

fn validate(
    models: &[SensorModel],
    background: &[RodScan],
    placements: &[Placement],
    settings: &CalibrationSettings,
) -> Result<(), CalibrationError> {
    let bad = |detail: String| Err(CalibrationError::BadInput { detail });
    if let Err(errors) = settings.validate() {
        let named: Vec<String> = errors
            .iter()
            .map(|e| format!("setting {} {}", e.field, e.detail))
            .collect();
        return bad(named.join("; "));
    }
    if models.is_empty() {
        return bad("no sensors".into());
    }
    for (s, m) in models.iter().enumerate() {
        let ok = m.angle_min.is_finite()
            && m.angle_increment.is_finite()
            && m.angle_increment != 0.0
            && m.beam_count >= 3
            && m.beam_count <= 1_000_000
            && (m.angle_increment * m.beam_count as f64).abs() <= 2.0 * std::f64::consts::PI + 1e-6
            && !m.range_min.is_nan()
            && !m.range_max.is_nan()
            && m.range_max > m.range_min;
        if !ok {
            return bad(format!("sensor {s} has an invalid model"));
        }
    }
    let check_scan = |scan: &RodScan, place: &str| {
        let Some(model) = models.get(scan.sensor) else {
            return bad(format!(
                "{place}: sensor {} is not one of the {} sensors",
                scan.sensor,
                models.len()
            ));
        };
        if scan.ranges.len() != model.beam_count {
            return bad(format!(
                "{place}: sensor {} sent {} ranges, its model has {} beams",
                scan.sensor,
                scan.ranges.len(),
                model.beam_count
            ));
        }
        Ok(())
    };
    for (k, scan) in background.iter().enumerate() {
        check_scan(scan, &format!("background scan {k}"))?;
    }
    for (j, placement) in placements.iter().enumerate() {
        if let Some(p) = placement.position
            && !(p.x.is_finite() && p.y.is_finite() && p.coords.norm() <= 1.0e5)
        {
            return bad(format!("placement {j} has a non-finite or absurd position"));
        }
        if placement.scans.is_empty() {
            return bad(format!("placement {j} has no scans"));
        }
        for (k, scan) in placement.scans.iter().enumerate() {
            check_scan(scan, &format!("placement {j} scan {k}"))?;
        }
    }
    Ok(())
}
