//! Sensor poses (and unknown rod spots) from rod sightings: a weighted 2-D rigid
//! fit (SVD) per sensor to start, then Gauss–Newton over every unknown at once.
//!
//! Each sighting says "placement j is at `z` in sensor s's frame", with an
//! information matrix from the detector (tight along the beam, looser across it).
//! The residual is taken in the sensor frame, `room_from_sensor⁻¹ · p_j − z`, so
//! that information matrix applies unchanged. Known spots are held fixed; with
//! none known, placement 0 is held at the origin and placement 1 on the +x axis.

use nalgebra::{DMatrix, DVector, Isometry2, Matrix2, Point2, Vector2};

use super::CalibrationSettings;

/// One sighting of one placement by one sensor.
#[derive(Clone, Debug)]
pub(crate) struct Observation {
    /// Index of the sensor.
    pub sensor: usize,
    /// Index of the placement.
    pub placement: usize,
    /// Rod centre in the sensor frame, metres.
    pub centre_in_sensor: Point2<f64>,
    /// Inverse covariance of `centre_in_sensor`, 1/m².
    pub information: Matrix2<f64>,
}

/// Solved poses and spots, with the residual of each observation.
#[derive(Clone, Debug)]
pub(crate) struct Solution {
    /// `room_from_sensor` per sensor.
    pub poses: Vec<Isometry2<f64>>,
    /// Rod centre per placement, room frame.
    pub positions: Vec<Point2<f64>>,
    /// `|room_from_sensor · z − p|` per observation, metres, in input order.
    pub residuals: Vec<f64>,
}

/// How a placement's position enters the least squares.
#[derive(Clone, Copy, Debug)]
enum Slot {
    /// Held fixed (known, or the gauge origin).
    Fixed,
    /// Free x only (the gauge's +x placement), at this parameter index.
    XOnly(usize),
    /// Free x and y, at this parameter index.
    Free(usize),
}

/// Solves every sensor pose; the error text says which sensor or placement is undetermined.
pub(crate) fn solve(
    sensor_count: usize,
    known: &[Option<Point2<f64>>],
    observations: &[Observation],
    settings: &CalibrationSettings,
) -> Result<Solution, String> {
    let placement_count = known.len();
    let min_sep = settings.min_separation_m;
    let known_idx: Vec<usize> = (0..placement_count)
        .filter(|&j| known[j].is_some())
        .collect();
    if known_idx.len() == 1 {
        return Err(format!(
            "only placement {} has a known position: one point fixes the room origin but not its \
             rotation; give two or more known positions, or none",
            known_idx[0]
        ));
    }
    if known_idx.len() >= 2 {
        let pts: Vec<Point2<f64>> = known.iter().flatten().copied().collect();
        if spread(&pts) < min_sep {
            return Err(format!(
                "the known positions lie within {min_sep} m of each other: they fix no rotation"
            ));
        }
    }
    let by_sensor: Vec<Vec<&Observation>> = (0..sensor_count)
        .map(|s| observations.iter().filter(|o| o.sensor == s).collect())
        .collect();
    for (s, obs) in by_sensor.iter().enumerate() {
        let pts: Vec<Point2<f64>> = obs.iter().map(|o| o.centre_in_sensor).collect();
        if spread(&pts) < min_sep {
            let seen: Vec<usize> = obs.iter().map(|o| o.placement).collect();
            return Err(format!(
                "sensor {s} sees the rod at fewer than two distinct spots (placements {seen:?} \
                 lie within {min_sep} m of each other), so its angle is undetermined"
            ));
        }
    }

    let (mut poses, mut positions) = initialise(sensor_count, known, &by_sensor, settings)?;
    if known_idx.is_empty() {
        let (Some(p0), Some(p1)) = (
            positions.first().copied().flatten(),
            positions.get(1).copied().flatten(),
        ) else {
            return Err("placements 0 and 1 must both be seen to fix the room frame".into());
        };
        let axis = p1 - p0;
        if axis.norm() < min_sep {
            return Err(format!(
                "placements 0 and 1 are {:.3} m apart: with no known positions they define the \
                 +x axis, which needs at least {min_sep} m",
                axis.norm()
            ));
        }
        let gauge =
            Isometry2::rotation(-axis.y.atan2(axis.x)) * Isometry2::translation(-p0.x, -p0.y);
        for pose in poses.iter_mut().flatten() {
            *pose = gauge * *pose;
        }
        for p in positions.iter_mut().flatten() {
            *p = gauge * *p;
        }
        if let Some(Some(p)) = positions.get_mut(0) {
            *p = Point2::origin();
        }
        if let Some(Some(p)) = positions.get_mut(1) {
            p.y = 0.0;
        }
    }
    let mut poses: Vec<Isometry2<f64>> = poses
        .into_iter()
        .map(|p| p.unwrap_or_else(Isometry2::identity))
        .collect();
    let mut positions: Vec<Point2<f64>> = positions
        .into_iter()
        .map(|p| p.unwrap_or_else(Point2::origin))
        .collect();

    // Parameter layout: (x, y, θ) per sensor, then the free placement coordinates.
    let mut slots = vec![Slot::Fixed; placement_count];
    let mut n = 3 * sensor_count;
    for (j, slot) in slots.iter_mut().enumerate() {
        if known[j].is_some() || (known_idx.is_empty() && j == 0) {
            continue;
        }
        if known_idx.is_empty() && j == 1 {
            *slot = Slot::XOnly(n);
            n += 1;
        } else {
            *slot = Slot::Free(n);
            n += 2;
        }
    }

    let mut cost = total_cost(&poses, &positions, observations);
    let mut hessian = DMatrix::zeros(n, n);
    for _ in 0..30 {
        let (h, g) = normal_equations(&poses, &positions, observations, &slots, n);
        hessian = h;
        let Some(chol) = hessian.clone().cholesky() else {
            return Err(singular_detail(&hessian, &slots, sensor_count));
        };
        let step = chol.solve(&(-g));
        let mut scale = 1.0;
        let mut improved = false;
        for _ in 0..12 {
            let (p2, q2) = apply(&poses, &positions, &slots, &step, scale);
            let c2 = total_cost(&p2, &q2, observations);
            if c2.is_finite() && c2 <= cost {
                poses = p2;
                positions = q2;
                cost = c2;
                improved = true;
                break;
            }
            scale *= 0.5;
        }
        if !improved || step.amax() * scale < 1e-10 {
            break;
        }
    }
    let (h, _) = normal_equations(&poses, &positions, observations, &slots, n);
    hessian = if h.iter().all(|v| v.is_finite()) {
        h
    } else {
        hessian
    };
    check_conditioning(&hessian, &slots, sensor_count, settings)?;

    let residuals = observations
        .iter()
        .map(|o| ((poses[o.sensor] * o.centre_in_sensor) - positions[o.placement]).norm())
        .collect();
    Ok(Solution {
        poses,
        positions,
        residuals,
    })
}

/// Starting poses and spots: place sensors one by one, each by a rigid fit to ≥ 2
/// distinct spots already placed, until every sensor is placed.
#[allow(clippy::type_complexity)]
fn initialise(
    sensor_count: usize,
    known: &[Option<Point2<f64>>],
    by_sensor: &[Vec<&Observation>],
    settings: &CalibrationSettings,
) -> Result<(Vec<Option<Isometry2<f64>>>, Vec<Option<Point2<f64>>>), String> {
    let mut poses: Vec<Option<Isometry2<f64>>> = vec![None; sensor_count];
    let mut positions: Vec<Option<Point2<f64>>> = known.to_vec();
    if known.iter().all(Option::is_none) {
        // Provisional frame: the sensor that sees placement 0 and the most others.
        let reference = (0..sensor_count)
            .filter(|&s| by_sensor[s].iter().any(|o| o.placement == 0))
            .max_by_key(|&s| (by_sensor[s].len(), std::cmp::Reverse(s)));
        let Some(reference) = reference else {
            return Err("placement 0 is seen by no sensor".into());
        };
        poses[reference] = Some(Isometry2::identity());
        for o in &by_sensor[reference] {
            positions[o.placement] = Some(o.centre_in_sensor);
        }
    }
    loop {
        let mut progress = false;
        for s in 0..sensor_count {
            if poses[s].is_some() {
                continue;
            }
            let pairs: Vec<(Point2<f64>, Point2<f64>, f64)> = by_sensor[s]
                .iter()
                .filter_map(|o| {
                    positions[o.placement].map(|p| (o.centre_in_sensor, p, o.information.trace()))
                })
                .collect();
            let placed: Vec<Point2<f64>> = pairs.iter().map(|p| p.1).collect();
            if pairs.len() >= 2 && spread(&placed) >= settings.min_separation_m {
                poses[s] = rigid_fit(&pairs);
                progress |= poses[s].is_some();
            }
        }
        for (s, obs) in by_sensor.iter().enumerate() {
            let Some(pose) = poses[s] else { continue };
            for o in obs {
                if positions[o.placement].is_none() {
                    positions[o.placement] = Some(pose * o.centre_in_sensor);
                    progress = true;
                }
            }
        }
        if !progress {
            break;
        }
    }
    if let Some(s) = (0..sensor_count).find(|&s| poses[s].is_none()) {
        let seen: Vec<usize> = by_sensor[s].iter().map(|o| o.placement).collect();
        return Err(format!(
            "sensor {s} sees placements {seen:?} but shares fewer than two distinct ones with the \
             sensors and known positions that fix the room frame, so its pose is undetermined"
        ));
    }
    Ok((poses, positions))
}

/// Weighted 2-D rigid fit `room ≈ T · sensor` by SVD (Kabsch), reflection excluded.
pub(crate) fn rigid_fit(pairs: &[(Point2<f64>, Point2<f64>, f64)]) -> Option<Isometry2<f64>> {
    let w_sum: f64 = pairs.iter().map(|p| p.2).sum();
    if !(w_sum.is_finite() && w_sum > 0.0) {
        return None;
    }
    let mean_a = pairs.iter().map(|p| p.0.coords * p.2).sum::<Vector2<f64>>() / w_sum;
    let mean_b = pairs.iter().map(|p| p.1.coords * p.2).sum::<Vector2<f64>>() / w_sum;
    let cross: Matrix2<f64> = pairs
        .iter()
        .map(|p| (p.0.coords - mean_a) * (p.1.coords - mean_b).transpose() * p.2)
        .sum();
    let svd = cross.try_svd(true, true, 1e-15, 100)?;
    let (u, v_t) = (svd.u?, svd.v_t?);
    let v = v_t.transpose();
    let d = (v * u.transpose()).determinant().signum();
    let rotation = v * Matrix2::new(1.0, 0.0, 0.0, d) * u.transpose();
    let theta = rotation[(1, 0)].atan2(rotation[(0, 0)]);
    let translation = mean_b - nalgebra::Rotation2::new(theta) * mean_a;
    theta
        .is_finite()
        .then(|| Isometry2::new(translation, theta))
        .filter(|t| t.translation.vector.iter().all(|v| v.is_finite()))
}

/// Largest distance of any point from the first, metres (0 for fewer than two points).
fn spread(points: &[Point2<f64>]) -> f64 {
    let Some(first) = points.first() else {
        return 0.0;
    };
    points
        .iter()
        .map(|p| (p - first).norm())
        .fold(0.0, f64::max)
}

/// Residual in the sensor frame: `room_from_sensor⁻¹ · p − z`.
fn residual(pose: &Isometry2<f64>, p: &Point2<f64>, z: &Point2<f64>) -> Vector2<f64> {
    pose.inverse_transform_point(p) - z
}

fn total_cost(poses: &[Isometry2<f64>], positions: &[Point2<f64>], obs: &[Observation]) -> f64 {
    obs.iter()
        .map(|o| {
            let e = residual(
                &poses[o.sensor],
                &positions[o.placement],
                &o.centre_in_sensor,
            );
            (e.transpose() * o.information * e)[(0, 0)]
        })
        .sum()
}

/// Gauss–Newton normal equations `H = Jᵀ W J`, `g = Jᵀ W e`.
fn normal_equations(
    poses: &[Isometry2<f64>],
    positions: &[Point2<f64>],
    obs: &[Observation],
    slots: &[Slot],
    n: usize,
) -> (DMatrix<f64>, DVector<f64>) {
    let mut h = DMatrix::zeros(n, n);
    let mut g = DVector::zeros(n);
    for o in obs {
        let pose = &poses[o.sensor];
        let p = positions[o.placement];
        let e = residual(pose, &p, &o.centre_in_sensor);
        let theta = pose.rotation.angle();
        let (s, c) = theta.sin_cos();
        let rt = Matrix2::new(c, s, -s, c);
        let d = p.coords - pose.translation.vector;
        let d_rt = Matrix2::new(-s, c, -c, -s) * d;
        // Columns of the Jacobian with their parameter indices.
        let mut cols: Vec<(usize, Vector2<f64>)> = vec![
            (3 * o.sensor, -rt.column(0).into_owned()),
            (3 * o.sensor + 1, -rt.column(1).into_owned()),
            (3 * o.sensor + 2, d_rt),
        ];
        match slots[o.placement] {
            Slot::Fixed => {}
            Slot::XOnly(k) => cols.push((k, rt.column(0).into_owned())),
            Slot::Free(k) => {
                cols.push((k, rt.column(0).into_owned()));
                cols.push((k + 1, rt.column(1).into_owned()));
            }
        }
        let w = &o.information;
        for &(a, ja) in &cols {
            let wja = w * ja;
            g[a] += wja.dot(&e);
            for &(b, jb) in &cols {
                h[(a, b)] += wja.dot(&jb);
            }
        }
    }
    (h, g)
}

fn apply(
    poses: &[Isometry2<f64>],
    positions: &[Point2<f64>],
    slots: &[Slot],
    step: &DVector<f64>,
    scale: f64,
) -> (Vec<Isometry2<f64>>, Vec<Point2<f64>>) {
    let poses = poses
        .iter()
        .enumerate()
        .map(|(s, pose)| {
            let t = pose.translation.vector;
            Isometry2::new(
                Vector2::new(t.x + scale * step[3 * s], t.y + scale * step[3 * s + 1]),
                pose.rotation.angle() + scale * step[3 * s + 2],
            )
        })
        .collect();
    let positions = positions
        .iter()
        .zip(slots)
        .map(|(p, slot)| match *slot {
            Slot::Fixed => *p,
            Slot::XOnly(k) => Point2::new(p.x + scale * step[k], p.y),
            Slot::Free(k) => Point2::new(p.x + scale * step[k], p.y + scale * step[k + 1]),
        })
        .collect();
    (poses, positions)
}

/// Names what a parameter index is, for error messages.
fn describe(index: usize, slots: &[Slot], sensor_count: usize) -> String {
    if index < 3 * sensor_count {
        let what = ["x", "y", "angle"][index % 3];
        return format!("the {what} of sensor {}", index / 3);
    }
    for (j, slot) in slots.iter().enumerate() {
        match *slot {
            Slot::XOnly(k) if k == index => return format!("the position of placement {j}"),
            Slot::Free(k) if k == index || k + 1 == index => {
                return format!("the position of placement {j}");
            }
            _ => {}
        }
    }
    format!("parameter {index}")
}

/// Text for a singular problem: what the direction of no information moves most.
fn singular_detail(h: &DMatrix<f64>, slots: &[Slot], sensor_count: usize) -> String {
    let culprit = if h.iter().all(|v| v.is_finite()) {
        let eig = h.clone().symmetric_eigen();
        let smallest = eig.eigenvalues.imin();
        Some(eig.eigenvectors.column(smallest).iamax())
    } else {
        None
    };
    match culprit {
        Some(k) => format!(
            "the placements do not determine {}: the least-squares problem is singular",
            describe(k, slots, sensor_count)
        ),
        None => "the least-squares problem is singular".into(),
    }
}

/// Rejects solutions whose predicted standard deviation is beyond the settings' bounds.
fn check_conditioning(
    h: &DMatrix<f64>,
    slots: &[Slot],
    sensor_count: usize,
    settings: &CalibrationSettings,
) -> Result<(), String> {
    let Some(chol) = h.clone().cholesky() else {
        return Err(singular_detail(h, slots, sensor_count));
    };
    let cov = chol.inverse();
    for s in 0..sensor_count {
        let sigma_theta = cov[(3 * s + 2, 3 * s + 2)].max(0.0).sqrt();
        if sigma_theta.is_nan() || sigma_theta > settings.max_theta_sigma_rad {
            return Err(format!(
                "the angle of sensor {s} is poorly determined (standard deviation {:.2}°, bound \
                 {:.2}°): spread the placements wider or add more",
                sigma_theta.to_degrees(),
                settings.max_theta_sigma_rad.to_degrees()
            ));
        }
        let sigma_xy = (cov[(3 * s, 3 * s)] + cov[(3 * s + 1, 3 * s + 1)])
            .max(0.0)
            .sqrt();
        if sigma_xy.is_nan() || sigma_xy > settings.max_position_sigma_m {
            return Err(format!(
                "the position of sensor {s} is poorly determined (standard deviation {sigma_xy:.3} \
                 m, bound {} m)",
                settings.max_position_sigma_m
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sensor::pose;

    fn exact_observations(poses: &[Isometry2<f64>], spots: &[Point2<f64>]) -> Vec<Observation> {
        let mut obs = Vec::new();
        for (s, p) in poses.iter().enumerate() {
            for (j, spot) in spots.iter().enumerate() {
                obs.push(Observation {
                    sensor: s,
                    placement: j,
                    centre_in_sensor: p.inverse_transform_point(spot),
                    information: Matrix2::new(1.0e5, 0.0, 0.0, 2.0e5),
                });
            }
        }
        obs
    }

    fn truth() -> (Vec<Isometry2<f64>>, Vec<Point2<f64>>) {
        let poses = vec![
            pose(0.3, 0.2, 0.7),
            pose(6.0, 0.5, 2.4),
            pose(3.0, 5.0, -1.6),
        ];
        let spots = vec![
            Point2::new(1.0, 1.0),
            Point2::new(4.0, 1.5),
            Point2::new(3.0, 3.0),
            Point2::new(1.5, 3.5),
        ];
        (poses, spots)
    }

    #[test]
    fn exact_sightings_give_exact_poses_with_known_spots() {
        let (poses, spots) = truth();
        let known: Vec<_> = spots.iter().copied().map(Some).collect();
        let solution = solve(
            3,
            &known,
            &exact_observations(&poses, &spots),
            &Default::default(),
        )
        .expect("solves");
        for (solved, truth) in solution.poses.iter().zip(&poses) {
            assert!((solved.translation.vector - truth.translation.vector).norm() < 1e-9);
            assert!((solved.rotation.angle() - truth.rotation.angle()).abs() < 1e-9);
        }
        assert!(solution.residuals.iter().all(|r| *r < 1e-9));
    }

    #[test]
    fn exact_sightings_give_exact_poses_in_the_gauge_frame() {
        let (poses, spots) = truth();
        let axis = spots[1] - spots[0];
        let gauge = Isometry2::rotation(-axis.y.atan2(axis.x))
            * Isometry2::translation(-spots[0].x, -spots[0].y);
        let solution = solve(
            3,
            &[None; 4],
            &exact_observations(&poses, &spots),
            &Default::default(),
        )
        .expect("solves");
        for (solved, truth) in solution.poses.iter().zip(&poses) {
            let truth = gauge * truth;
            assert!((solved.translation.vector - truth.translation.vector).norm() < 1e-9);
            assert!(
                (solved.rotation.angle() - truth.rotation.angle())
                    .sin()
                    .abs()
                    < 1e-9
            );
        }
        for (solved, spot) in solution.positions.iter().zip(&spots) {
            assert!((solved - gauge * spot).norm() < 1e-9);
        }
    }

    #[test]
    fn rigid_fit_recovers_a_rotation_beyond_90_degrees_and_rejects_no_weight() {
        let t = pose(-1.0, 2.0, 2.9);
        let pairs: Vec<_> = [
            Point2::new(1.0, 0.0),
            Point2::new(0.0, 2.0),
            Point2::new(3.0, 1.0),
        ]
        .into_iter()
        .map(|a| (a, t * a, 1.0))
        .collect();
        let fit = rigid_fit(&pairs).expect("fits");
        assert!((fit.rotation.angle() - 2.9).abs() < 1e-12);
        assert!((fit.translation.vector - t.translation.vector).norm() < 1e-12);
        let weightless: Vec<_> = pairs.iter().map(|p| (p.0, p.1, 0.0)).collect();
        assert!(rigid_fit(&weightless).is_none());
    }

    mod random_geometry {
        use super::*;
        use proptest::prelude::*;

        proptest! {
            // Seeded, like everything here: every run checks the same cases.
            #![proptest_config(ProptestConfig {
                rng_seed: proptest::test_runner::RngSeed::Fixed(20261214),
                ..ProptestConfig::with_cases(300)
            })]
            /// Exact sightings of spots on a coarse grid (so spots coincide now and
            /// then) with random visibility and random known spots: the solver
            /// either errs or recovers the truth exactly; it never panics.
            #[test]
            fn exact_data_is_solved_exactly_or_refused(
                poses in prop::collection::vec((-3.0..3.0, -3.0..3.0, -3.2..3.2), 1..4),
                spots in prop::collection::vec((0..4i32, 0..4i32), 2..6),
                seen in prop::collection::vec(prop::bool::weighted(0.85), 24),
                known in prop::collection::vec(any::<bool>(), 6),
            ) {
                let poses: Vec<_> = poses.iter().map(|&(x, y, t)| pose(x, y, t)).collect();
                let spots: Vec<_> = spots
                    .iter()
                    .map(|&(i, j)| Point2::new(i as f64 * 0.7, j as f64 * 0.7))
                    .collect();
                let obs: Vec<Observation> = exact_observations(&poses, &spots)
                    .into_iter()
                    .filter(|o| seen[(o.sensor * 6 + o.placement) % 24])
                    .collect();
                let known: Vec<_> = spots
                    .iter()
                    .enumerate()
                    .map(|(j, p)| known[j].then_some(*p))
                    .collect();
                let settings = CalibrationSettings::default();
                if let Ok(solution) = solve(poses.len(), &known, &obs, &settings) {
                    let frame = if known.iter().all(Option::is_none) {
                        let axis = spots[1] - spots[0];
                        Isometry2::rotation(-axis.y.atan2(axis.x))
                            * Isometry2::translation(-spots[0].x, -spots[0].y)
                    } else {
                        Isometry2::identity()
                    };
                    for (solved, truth) in solution.poses.iter().zip(&poses) {
                        let truth = frame * truth;
                        prop_assert!((solved.translation.vector - truth.translation.vector).norm() < 1e-6);
                        prop_assert!((solved.rotation.angle() - truth.rotation.angle()).sin().abs() < 1e-6);
                    }
                }
            }
        }
    }
}
