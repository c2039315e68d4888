//! Finding the rod in one sensor's scans of one placement, against that sensor's
//! empty-room background, and estimating the rod's centre in the sensor frame.
//!
//! The rod is thin (1.6 cm), so it covers one to a few beams. Its centre is not
//! the nearest hit: each hit lies on the rod's near surface, so the centre is
//! recovered from the beam geometry. The bearing is the midpoint of the bearings
//! consistent with "these beams hit, their neighbours missed" (that interval is
//! symmetric about the mean of the first and last hit beam), and the range
//! follows in closed form from each hit lying on a circle of the known radius.

use nalgebra::{Matrix2, Point2, Vector2};

use super::CalibrationSettings;
use crate::sensor::SensorModel;

/// The empty room as one sensor sees it.
#[derive(Clone, Debug)]
pub(crate) struct Background {
    /// Near quantile of the returns per beam, metres; `+inf` where the beam never returned.
    ranges: Vec<f64>,
}

impl Background {
    /// Summarises repeated scans of the empty room beam by beam. A beam at a depth
    /// edge flickers between the near and the far surface (mixed pixels, dropouts),
    /// so the reference is the near end of its returns (the 10 % quantile), not the
    /// median: the rod must stand in front of the nearest surface the beam sees.
    /// The result is then the minimum over each beam and its two neighbours.
    pub(crate) fn from_scans(model: &SensorModel, scans: &[&[f32]]) -> Self {
        let own: Vec<f64> = (0..model.beam_count)
            .map(|i| {
                let mut returns: Vec<f64> = scans
                    .iter()
                    .filter_map(|s| s.get(i).copied())
                    .filter(|&r| model.is_return(r))
                    .map(f64::from)
                    .collect();
                quantile(&mut returns, 0.1).unwrap_or(f64::INFINITY)
            })
            .collect();
        // The nearest of each beam and its neighbours: a beam that grazes a wall or
        // sits on a depth edge often drops out or flickers in a short recording, and
        // its neighbours say where the surface is.
        let ranges = (0..own.len())
            .map(|i| {
                own[i.saturating_sub(1)..(i + 2).min(own.len())]
                    .iter()
                    .copied()
                    .fold(f64::INFINITY, f64::min)
            })
            .collect();
        Self { ranges }
    }
}

/// Where one sensor saw the rod in one placement.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct RodSighting {
    /// Estimated centre of the rod in the sensor frame, metres.
    pub centre_in_sensor: Point2<f64>,
    /// Inverse covariance of `centre_in_sensor` (sensor frame), 1/m².
    pub information: Matrix2<f64>,
    /// Number of beams that hit the rod.
    pub beams: usize,
}

/// A rod-sized foreground object in one placement, before clutter is ruled out.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Candidate {
    /// The centre estimate and its uncertainty.
    pub sighting: RodSighting,
    /// First and last beam of the run that hit it.
    beams: (usize, usize),
    /// Nearest averaged hit range of the run, metres.
    nearest_m: f64,
}

/// Every rod-sized foreground object in the scans of one placement by one sensor.
pub(crate) fn rod_candidates(
    model: &SensorModel,
    background: &Background,
    scans: &[&[f32]],
    settings: &CalibrationSettings,
) -> Vec<Candidate> {
    let n = model.beam_count;
    if scans.is_empty() || n < 3 || background.ranges.len() != n {
        return Vec::new();
    }
    // Per beam: the averaged foreground range (if the beam is foreground in enough
    // scans) and the median of all returns (to judge whether a neighbour occludes).
    let mut foreground: Vec<Option<(f64, usize)>> = vec![None; n];
    let mut nearest_return: Vec<f64> = vec![f64::INFINITY; n];
    let needed = ((scans.len() as f64) * settings.min_foreground_fraction)
        .ceil()
        .max(1.0) as usize;
    for i in 0..n {
        let mut all: Vec<f64> = scans
            .iter()
            .filter_map(|s| s.get(i).copied())
            .filter(|&r| model.is_return(r))
            .map(f64::from)
            .collect();
        let limit = background.ranges[i] - settings.foreground_margin_m;
        let mut near: Vec<f64> = all.iter().copied().filter(|&r| r < limit).collect();
        if let Some(m) = median(&mut all) {
            nearest_return[i] = m;
        }
        if near.len() >= needed {
            foreground[i] = nearest_mode(&mut near, |r| 4.0 * model.range_sigma(r));
        }
    }

    let mut out = Vec::new();
    let mut i = 0;
    while i < n {
        let Some((r0, _)) = foreground[i] else {
            i += 1;
            continue;
        };
        // A run of consecutive foreground beams with no range jump.
        let first = i;
        let mut last = i;
        let mut prev = r0;
        while last + 1 < n {
            match foreground[last + 1] {
                Some((r, _)) if (r - prev).abs() <= settings.cluster_jump_m => {
                    prev = r;
                    last += 1;
                }
                _ => break,
            }
        }
        i = last + 1;
        // Beams beside the rod that return it only now and then (mixed pixels blend
        // rod and wall) are not part of it: trim weakly supported edge beams.
        let support = |j: usize| foreground[j].map_or(0, |f| f.1);
        let strongest = (first..=last).map(support).max().unwrap_or(0);
        let (mut first, mut last) = (first, last);
        while first < last && 2 * support(first) < strongest {
            first += 1;
        }
        while last > first && 2 * support(last) < strongest {
            last -= 1;
        }
        if let Some(c) = candidate(model, &foreground, &nearest_return, first, last, settings) {
            out.push(c);
        }
    }
    // A run right beside a nearer one is the blend of rod and background that
    // mixed pixels leave at the rod's edge, not a second object.
    let shadowed = |c: &Candidate| {
        out.iter().any(|o: &Candidate| {
            o.nearest_m < c.nearest_m && (o.beams.1 + 2 >= c.beams.0 && c.beams.1 + 2 >= o.beams.0)
        })
    };
    let keep: Vec<bool> = out.iter().map(|c| !shadowed(c)).collect();
    out.into_iter()
        .zip(keep)
        .filter_map(|(c, k)| k.then_some(c))
        .collect()
}

/// Checks one run of foreground beams for being the rod and estimates its centre.
fn candidate(
    model: &SensorModel,
    foreground: &[Option<(f64, usize)>],
    nearest_return: &[f64],
    first: usize,
    last: usize,
    settings: &CalibrationSettings,
) -> Option<Candidate> {
    let n = model.beam_count;
    // At the edge of the field of view the rod may extend past the last beam.
    if first == 0 || last + 1 >= n {
        return None;
    }
    let hits: Vec<(f64, f64, usize)> = (first..=last)
        .filter_map(|i| foreground[i].map(|(r, k)| (model.beam_angle(i), r, k)))
        .collect();
    let (&(a_first, r_first, _), &(a_last, r_last, _)) = (hits.first()?, hits.last()?);
    let nearest = hits.iter().map(|h| h.1).fold(f64::INFINITY, f64::min);
    // A nearer object right beside the run may hide part of the rod: its edge is unknown.
    let occluded = |j: usize| nearest_return[j] < nearest - settings.cluster_jump_m;
    if occluded(first - 1) || occluded(last + 1) {
        return None;
    }
    let p_first = Vector2::new(r_first * a_first.cos(), r_first * a_first.sin());
    let p_last = Vector2::new(r_last * a_last.cos(), r_last * a_last.sin());
    let radius = settings.rod_radius_m;
    if (p_last - p_first).norm() > 2.0 * radius + settings.width_tolerance_m {
        return None;
    }

    let bearing = 0.5 * (a_first + a_last);
    let u = Vector2::new(bearing.cos(), bearing.sin());
    let samples: usize = hits.iter().map(|h| h.2).sum();
    let d_mid = range_to_centre(&hits, bearing, radius)?;

    // The true bearing is uniform over the interval consistent with which beams hit.
    let increment = model.angle_increment.abs();
    let alpha = (radius / d_mid).min(1.0).asin();
    let half_span = 0.5 * (a_last - a_first).abs();
    let mut interval = 2.0 * (alpha - half_span).min(half_span + increment - alpha);
    if !(interval > 0.0 && interval <= increment) {
        interval = increment;
    }
    // How far behind a hit the centre lies depends on where across the rod the beam
    // struck; average the closed form over the bearing interval instead of assuming
    // a central hit (which would put the centre up to ~3 mm too far at 4 m).
    const STEPS: usize = 9;
    let mut d_sum = 0.0;
    for k in 0..STEPS {
        let offset = interval * ((k as f64 + 0.5) / STEPS as f64 - 0.5);
        d_sum += range_to_centre(&hits, bearing + offset, radius)?;
    }
    let d = d_sum / STEPS as f64;
    if !(d.is_finite() && d > radius) {
        return None;
    }
    let floor = settings.centre_sigma_floor_m;
    let sigma_across = ((d * interval).powi(2) / 12.0 + floor * floor).sqrt();
    let sigma_along = (model.range_sigma(d).powi(2) / samples.max(1) as f64 + floor * floor).sqrt();
    let across = Vector2::new(-u.y, u.x);
    let information = u * u.transpose() / (sigma_along * sigma_along)
        + across * across.transpose() / (sigma_across * sigma_across);
    Some(Candidate {
        sighting: RodSighting {
            centre_in_sensor: Point2::from(d * u),
            information,
            beams: hits.len(),
        },
        beams: (first, last),
        nearest_m: nearest,
    })
}

/// The densest group of returns within `width(r)` (ties: the nearer group), as its
/// mean and size. A beam that grazes the thin rod returns the rod in some scans and
/// a blend of rod and background in others (mixed pixels, always farther than the
/// rod), so neither the mean nor the median of all returns is the rod's range.
fn nearest_mode(values: &mut [f64], width: impl Fn(f64) -> f64) -> Option<(f64, usize)> {
    values.sort_by(f64::total_cmp);
    let mut best: Option<(usize, usize)> = None;
    // Two pointers: the window's end only moves forward as its start does
    // (`width` grows with range), so this is linear after the sort.
    let mut end = 0;
    for start in 0..values.len() {
        let limit = values[start] + width(values[start]);
        end = end.max(start);
        while end < values.len() && values[end] <= limit {
            end += 1;
        }
        let count = end - start;
        if best.is_none_or(|(_, c)| count > c) {
            best = Some((start, count));
        }
    }
    let (start, count) = best.filter(|b| b.1 > 0)?;
    let group = &values[start..start + count];
    let mean = group.iter().sum::<f64>() / count as f64;
    mean.is_finite().then_some((mean, count))
}

/// Range of the rod centre at `bearing` from hits `(angle, range, weight)`: each hit
/// `h` lies on the near side of the rod, so `|h − d·u| = R` gives `d` in closed form.
fn range_to_centre(hits: &[(f64, f64, usize)], bearing: f64, radius: f64) -> Option<f64> {
    let mut weight_sum = 0.0;
    let mut d_sum = 0.0;
    for &(a, r, k) in hits {
        let delta = a - bearing;
        let lateral = r * delta.sin();
        let d = r * delta.cos() + (radius * radius - lateral * lateral).max(0.0).sqrt();
        d_sum += k as f64 * d;
        weight_sum += k as f64;
    }
    let d = d_sum / weight_sum;
    (weight_sum > 0.0 && d.is_finite() && d > radius).then_some(d)
}

/// The `q` quantile (nearest rank below) of finite values (sorts in place); `None` when empty.
fn quantile(values: &mut [f64], q: f64) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    values.sort_by(f64::total_cmp);
    let k = ((values.len() - 1) as f64 * q).floor() as usize;
    values.get(k).copied()
}

/// Median of finite values (sorts in place); `None` when empty.
fn median(values: &mut [f64]) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    values.sort_by(f64::total_cmp);
    let m = values.len() / 2;
    Some(if values.len() % 2 == 1 {
        values[m]
    } else {
        0.5 * (values[m - 1] + values[m])
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Exact range of beam `angle` (sensor at origin) to a circle, if it hits.
    fn ray_circle(angle: f64, centre: Vector2<f64>, radius: f64) -> Option<f64> {
        let v = Vector2::new(angle.cos(), angle.sin());
        let along = v.dot(&centre);
        let disc = radius * radius - (centre.norm_squared() - along * along);
        (disc >= 0.0 && along > 0.0).then(|| along - disc.sqrt())
    }

    fn scan_with_rod(model: &SensorModel, wall: f32, centre: Vector2<f64>) -> Vec<f32> {
        (0..model.beam_count)
            .map(|i| {
                ray_circle(model.beam_angle(i), centre, 0.008)
                    .map(|r| r as f32)
                    .unwrap_or(wall)
            })
            .collect()
    }

    #[test]
    fn noiseless_rod_centre_is_within_the_bearing_quantisation() {
        let model = SensorModel::utm30lx();
        let settings = CalibrationSettings::default();
        let bg_scan = vec![6.0_f32; model.beam_count];
        let background = Background::from_scans(&model, &[&bg_scan]);
        for (k, d) in [0.5, 1.5, 2.5, 3.5].into_iter().enumerate() {
            let bearing = 0.3 + 0.000_7 * k as f64;
            let centre = d * Vector2::new(bearing.cos(), bearing.sin());
            let scan = scan_with_rod(&model, 6.0, centre);
            let found = rod_candidates(&model, &background, &[&scan], &settings);
            assert_eq!(found.len(), 1, "range {d}");
            let s = &found[0].sighting;
            let err = (s.centre_in_sensor.coords - centre).norm();
            // Lateral error is bounded by half a beam spacing at that range; the
            // range error by the f32 storage, not by the rod radius.
            assert!(
                err < 0.5 * d * model.angle_increment + 1e-4,
                "range {d}: {err}"
            );
            let along = (s.centre_in_sensor.coords.norm() - d).abs();
            assert!(along < 1e-3, "range {d}: along-beam error {along}");
        }
    }

    #[test]
    fn nearest_hit_is_not_the_centre() {
        let model = SensorModel::utm30lx();
        let settings = CalibrationSettings::default();
        let bg_scan = vec![5.0_f32; model.beam_count];
        let background = Background::from_scans(&model, &[&bg_scan]);
        let centre = Vector2::new(1.0, 0.2);
        let scan = scan_with_rod(&model, 5.0, centre);
        let found = rod_candidates(&model, &background, &[&scan], &settings);
        let s = &found[0].sighting;
        let nearest = scan.iter().copied().fold(f32::INFINITY, f32::min) as f64;
        // The estimate is pushed back by about the radius beyond the nearest hit.
        assert!(s.centre_in_sensor.coords.norm() > nearest + 0.006);
        assert!((s.centre_in_sensor.coords - centre).norm() < 0.002);
        assert!(s.beams >= 3);
    }

    #[test]
    fn wide_objects_field_of_view_edges_and_empty_input_are_not_rods() {
        let model = SensorModel::utm30lx();
        let settings = CalibrationSettings::default();
        let bg_scan = vec![5.0_f32; model.beam_count];
        let background = Background::from_scans(&model, &[&bg_scan]);
        // A leg-sized object (12 cm) at 2 m.
        let leg = scan_with_rod_radius(&model, Vector2::new(2.0, 0.0), 0.06);
        assert!(rod_candidates(&model, &background, &[&leg], &settings).is_empty());
        // A rod only at beam 0.
        let mut edge = bg_scan.clone();
        edge[0] = 1.0;
        assert!(rod_candidates(&model, &background, &[&edge], &settings).is_empty());
        // No scans, a short scan, NaN everywhere.
        assert!(rod_candidates(&model, &background, &[], &settings).is_empty());
        let nan = vec![f32::NAN; model.beam_count];
        assert!(rod_candidates(&model, &background, &[&nan], &settings).is_empty());
        let short = vec![1.0_f32; 10];
        let _ = rod_candidates(&model, &background, &[&short], &settings);
    }

    #[test]
    fn rod_in_front_of_a_beam_with_no_background_return_is_found() {
        let model = SensorModel::utm30lx();
        let settings = CalibrationSettings::default();
        let bg_scan = vec![f32::NAN; model.beam_count];
        let background = Background::from_scans(&model, &[&bg_scan]);
        let centre = Vector2::new(0.0, 2.0);
        let scan: Vec<f32> = (0..model.beam_count)
            .map(|i| {
                ray_circle(model.beam_angle(i), centre, 0.008)
                    .map(|r| r as f32)
                    .unwrap_or(f32::INFINITY)
            })
            .collect();
        let found = rod_candidates(&model, &background, &[&scan], &settings);
        assert_eq!(found.len(), 1);
    }

    #[test]
    fn the_rod_range_is_the_dense_near_group_not_the_median_of_blends() {
        // Four returns on the rod near 6.10 m, five mixed pixels spread towards the wall.
        let mut values = vec![6.1, 6.12, 6.09, 6.11, 6.5, 6.8, 7.1, 6.3, 7.3];
        let (mean, count) = nearest_mode(&mut values, |r| 4.0 * (0.004 + 0.002 * r)).unwrap();
        assert_eq!(count, 4);
        assert!((mean - 6.105).abs() < 1e-9);
        assert_eq!(nearest_mode(&mut [], |_| 0.1), None);
    }

    fn scan_with_rod_radius(model: &SensorModel, centre: Vector2<f64>, radius: f64) -> Vec<f32> {
        (0..model.beam_count)
            .map(|i| {
                ray_circle(model.beam_angle(i), centre, radius)
                    .map(|r| r as f32)
                    .unwrap_or(5.0)
            })
            .collect()
    }
}
