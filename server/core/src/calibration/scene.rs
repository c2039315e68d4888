//! Markerless (scene) registration: sensor poses from the static room alone.
//!
//! Every sensor's background (its per-beam view of the empty room) becomes a set
//! of points with line normals, in the sensor's frame: a beam's normal is the
//! line fitted through its neighbours within `normal_radius_m`, kept only where
//! that fit is straight (`max_line_rms_m` plus the range noise) and has neighbours on both sides, so
//! corners, depth edges and mixed pixels take no part; normals face the sensor.
//!
//! [`register`] then solves all poses together: one least squares over the
//! point-to-line distances of every overlapping pair of views, in both
//! directions (each point of one view against the line of its nearest
//! compatible point of the other: within the gate, normals within 45°, so the
//! two faces of a thin wall or cabinet never pair). Robust: Huber weights with
//! a knee that shrinks with the gate, from `initial_gate_m` (the guesses may be
//! off by ~10 cm / 3°) down to `final_gate_m`; Gauss–Newton steps re-pairing
//! after each. Solving all pairs at once is the pose graph's least squares with
//! the pair constraints written out point by point, so the result is globally
//! consistent.
//!
//! Gauge: the views marked `fixed` keep their given pose (the room frame is
//! theirs). [`register_room`] fixes the first sensor: the scene fixes where the
//! sensors are relative to each other, never where the room's origin is.
//!
//! A pose the scene cannot constrain is an error, not a guess:
//! [`SceneError::NoOverlap`] when a sensor shares fewer than `min_matches`
//! point pairs with the views connected to the gauge, and
//! [`SceneError::Unconstrained`] when the normal equations are nearly singular
//! along a direction (a featureless corridor: its smallest eigenvalue below
//! `min_eigen_ratio` of the largest, with rotations scaled by 1 m) or the
//! predicted standard deviation of a pose (from the point noise
//! [`SensorModel::range_sigma`]) exceeds the settings' bounds.

use nalgebra::{DMatrix, DVector, Isometry2, Point2, SymmetricEigen, Vector2};

use crate::sensor::{SensorModel, point_in_sensor};
use crate::settings::{closed, declare_settings};

declare_settings! {
    /// Tunables of scene registration.
    pub struct SceneSettings {
        /// Largest point-to-point distance of a pair at the first iteration, metres (the guesses' error).
        initial_gate_m: f64 = 0.5, closed(0.01, 5.0), "m";
        /// Largest point-to-point distance of a pair once converged, metres.
        final_gate_m: f64 = 0.05, closed(0.005, 1.0), "m";
        /// Knee of the Huber loss at the final gate, metres (residuals beyond count linearly).
        huber_m: f64 = 0.01, closed(1e-4, 1.0), "m";
        /// Neighbours within this distance of a point fit its line, metres.
        normal_radius_m: f64 = 0.15, closed(0.01, 2.0), "m";
        /// A point is used only where its neighbours lie on a line within this RMS (plus the range noise), metres.
        max_line_rms_m: f64 = 0.005, closed(1e-4, 0.5), "m";
        /// Fewest point pairs that make two views overlap.
        min_matches: usize = 50, closed(1.0, 1.0e6), "pairs";
        /// Most Gauss–Newton iterations.
        max_iterations: usize = 80, closed(1.0, 10000.0), "iterations";
        /// Smallest eigenvalue of the normal equations relative to the largest (rotation in 1 m units).
        min_eigen_ratio: f64 = 1.0e-3, closed(0.0, 1.0), "";
        /// Largest acceptable predicted standard deviation of a sensor's position, metres.
        max_position_sigma_m: f64 = 0.005, closed(1e-6, 10.0), "m";
        /// Largest acceptable predicted standard deviation of a sensor's angle, radians.
        max_theta_sigma_rad: f64 = 0.002, closed(1e-6, 1.0), "rad";
    }
}

/// One sensor's static view, as given to [`register`].
#[derive(Clone, Copy, Debug)]
pub struct SceneView<'a> {
    /// The sensor's beam geometry.
    pub model: &'a SensorModel,
    /// Background range per beam, metres; NaN (or outside the model's limits) = none.
    pub ranges: &'a [f32],
    /// The initial guess (or, when `fixed`, the pose) in the room frame.
    pub room_from_sensor: Isometry2<f64>,
    /// Whether the pose is given (the gauge) rather than solved.
    pub fixed: bool,
}

/// The registered pose of one view.
#[derive(Clone, Debug, PartialEq)]
pub struct ScenePose {
    /// Pose in the room frame (as given for a fixed view).
    pub room_from_sensor: Isometry2<f64>,
    /// RMS point-to-line distance of this view's pairs at the solution, metres.
    pub residual_m: f64,
    /// Point pairs this view takes part in at the solution.
    pub matches: usize,
    /// Predicted standard deviation of the position, metres (0 for a fixed view).
    pub position_sigma_m: f64,
    /// Predicted standard deviation of the angle, radians (0 for a fixed view).
    pub theta_sigma_rad: f64,
}

/// The result of [`register`].
#[derive(Clone, Debug, PartialEq)]
pub struct SceneRegistration {
    /// One entry per view, in order.
    pub poses: Vec<ScenePose>,
    /// RMS point-to-line distance over every pair, metres.
    pub rms_m: f64,
    /// Gauss–Newton iterations run.
    pub iterations: usize,
}

/// Why scene registration failed; each names the view (sensor index) to look at.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum SceneError {
    /// Malformed input (no view, none fixed, beam count, non-finite pose or setting).
    #[error("bad scene registration input: {detail}")]
    BadInput {
        /// What is wrong.
        detail: String,
    },
    /// The view has too few straight-surface points to register.
    #[error(
        "sensor {sensor} sees {points} usable surface points in its background; at least {needed} are needed"
    )]
    TooFewPoints {
        /// Index of the view.
        sensor: usize,
        /// Usable points found.
        points: usize,
        /// Points needed (`min_matches`).
        needed: usize,
    },
    /// The view shares too little of the scene with the views tied to the gauge.
    #[error(
        "sensor {sensor} shares {matches} surface point pairs with the other sensors (at least {needed} needed): its view does not overlap theirs"
    )]
    NoOverlap {
        /// Index of the view.
        sensor: usize,
        /// Pairs it has with views connected to the gauge.
        matches: usize,
        /// Pairs needed (`min_matches`).
        needed: usize,
    },
    /// The scene leaves a pose (nearly) undetermined along some direction.
    #[error("the scene cannot constrain sensor {sensor}: {detail}")]
    Unconstrained {
        /// Index of the view.
        sensor: usize,
        /// The direction and the predicted uncertainty.
        detail: String,
    },
}

/// Summarises repeated scans of the empty room beam by beam: the median of
/// each beam's returns (NaN where it has none).
pub fn background_from_scans(model: &SensorModel, scans: &[&[f32]]) -> Vec<f32> {
    (0..model.beam_count)
        .map(|i| {
            let mut returns: Vec<f32> = scans
                .iter()
                .filter_map(|s| s.get(i).copied())
                .filter(|&r| model.is_return(r))
                .collect();
            if returns.is_empty() {
                return f32::NAN;
            }
            returns.sort_by(f32::total_cmp);
            let n = returns.len();
            if n % 2 == 1 {
                returns[n / 2]
            } else {
                0.5 * (returns[n / 2 - 1] + returns[n / 2])
            }
        })
        .collect()
}

/// Registers every sensor of a room from its background with sensor 0 as the
/// gauge: `initial[0]` is kept, the others are solved from their guesses.
pub fn register_room(
    models: &[SensorModel],
    backgrounds: &[Vec<f32>],
    initial: &[Isometry2<f64>],
    settings: &SceneSettings,
) -> Result<SceneRegistration, SceneError> {
    if models.len() != backgrounds.len() || models.len() != initial.len() {
        return Err(SceneError::BadInput {
            detail: format!(
                "{} models, {} backgrounds and {} poses",
                models.len(),
                backgrounds.len(),
                initial.len()
            ),
        });
    }
    let views: Vec<SceneView> = (0..models.len())
        .map(|s| SceneView {
            model: &models[s],
            ranges: &backgrounds[s],
            room_from_sensor: initial[s],
            fixed: s == 0,
        })
        .collect();
    register(&views, settings)
}

/// A surface point with its line normal, in the sensor frame. Stored in `f32`
/// (micrometres at 30 m): a bump check keeps every sensor's reference surface.
#[derive(Clone, Copy, Debug)]
struct SurfacePoint {
    /// The beam it was measured by (points are in beam order).
    beam: u32,
    at: [f32; 2],
    normal: [f32; 2],
    /// Standard deviation of the range, metres.
    sigma: f32,
}

impl SurfacePoint {
    fn at(&self) -> Point2<f64> {
        Point2::new(f64::from(self.at[0]), f64::from(self.at[1]))
    }
    fn normal(&self) -> Vector2<f64> {
        Vector2::new(f64::from(self.normal[0]), f64::from(self.normal[1]))
    }
    fn sigma(&self) -> f64 {
        f64::from(self.sigma)
    }
}

/// The straight-surface points of a background (see the module doc).
fn surface_points(
    model: &SensorModel,
    ranges: &[f32],
    settings: &SceneSettings,
) -> Vec<SurfacePoint> {
    let points: Vec<Option<Point2<f64>>> = ranges
        .iter()
        .enumerate()
        .map(|(i, &r)| {
            model
                .is_return(r)
                .then(|| point_in_sensor(model, i, f64::from(r)))
        })
        .collect();
    let radius_squared = settings.normal_radius_m * settings.normal_radius_m;
    let mut out = Vec::new();
    for (i, p) in points.iter().enumerate() {
        let Some(p) = *p else { continue };
        // Walk out on both sides while neighbours stay within the radius; the
        // line fit's moments are summed on the way, as offsets from `p`.
        let (mut n, mut sx, mut sy, mut sxx, mut sxy, mut syy) = (1.0f64, 0.0, 0.0, 0.0, 0.0, 0.0);
        let mut sides = [0usize; 2];
        for (side, step) in [(0usize, -1isize), (1, 1)] {
            let mut j = i as isize + step;
            let mut gaps = 0;
            while j >= 0 && (j as usize) < points.len() {
                match points[j as usize] {
                    Some(q) if (q - p).norm_squared() <= radius_squared => {
                        let d = q - p;
                        n += 1.0;
                        sx += d.x;
                        sy += d.y;
                        sxx += d.x * d.x;
                        sxy += d.x * d.y;
                        syy += d.y * d.y;
                        sides[side] += 1;
                    }
                    Some(_) => break,
                    None => {
                        gaps += 1;
                        if gaps > 2 {
                            break;
                        }
                    }
                }
                j += step;
            }
        }
        if sides[0] < 2 || sides[1] < 2 {
            continue;
        }
        let (mx, my) = (sx / n, sy / n);
        let (a, b, c) = (sxx / n - mx * mx, sxy / n - mx * my, syy / n - my * my);
        // The 2×2 covariance's smaller eigenvalue and its eigenvector (the line's normal).
        let half_gap = (0.5 * (a - c)).hypot(b);
        let small = 0.5 * (a + c) - half_gap;
        let normal = if b.abs() > 1e-18 {
            Vector2::new(small - c, b)
        } else if a <= c {
            Vector2::new(1.0, 0.0)
        } else {
            Vector2::new(0.0, 1.0)
        };
        let Some(normal) = normal.try_normalize(1e-300) else {
            continue;
        };
        // Straight within the model error plus the range noise (a short recording of a far wall is noisy).
        let range = p.coords.norm();
        let line_rms = small.max(0.0).sqrt();
        if line_rms.is_nan() || line_rms > settings.max_line_rms_m + model.range_sigma(range) {
            continue;
        }
        let normal = if normal.dot(&p.coords) > 0.0 {
            -normal
        } else {
            normal
        };
        // Grazing beams measure poorly (and drop out): keep incidence within 75°.
        if range <= 0.0 || (-normal.dot(&p.coords) / range) < 0.26 {
            continue;
        }
        out.push(SurfacePoint {
            beam: i as u32,
            at: [p.x as f32, p.y as f32],
            normal: [normal.x as f32, normal.y as f32],
            sigma: model.range_sigma(range) as f32,
        });
    }
    out
}

/// The surface point of one view nearest to `p` (in that view's sensor frame)
/// within `gate` whose normal is within 45° of `normal` (ties: lower index).
/// Points within `gate` of `p` lie within `asin(gate / |p|)` of its bearing, so
/// only the beams of that angular window are searched: the points are in beam
/// order and no lookup structure is built, whatever the pose.
fn nearest(
    points: &[SurfacePoint],
    model: &SensorModel,
    p: &Point2<f64>,
    normal: &Vector2<f64>,
    gate: f64,
) -> Option<usize> {
    // Squared distances: the search is the registration's inner loop.
    let gate_squared = gate * gate;
    let mut best: Option<(f64, usize)> = None;
    let mut consider = |range: std::ops::Range<usize>| {
        for (k, q) in points.iter().enumerate().take(range.end).skip(range.start) {
            let d = (q.at() - p).norm_squared();
            if d > gate_squared || q.normal().dot(normal) < std::f64::consts::FRAC_1_SQRT_2 {
                continue;
            }
            if best.is_none_or(|(bd, bk)| d < bd || (d == bd && k < bk)) {
                best = Some((d, k));
            }
        }
    };
    let distance = p.coords.norm();
    let increment = model.angle_increment;
    if !(distance > gate && increment.is_finite() && increment != 0.0 && distance.is_finite()) {
        // Within the gate of the sensor itself (or odd geometry): every point.
        consider(0..points.len());
        return best.map(|(_, k)| k);
    }
    let half = (gate / distance).asin();
    let bearing = p.y.atan2(p.x);
    // The window in beam units, a beam wider on each side for rounding; the
    // bearing is tried a turn either way, for models whose angles pass ±π.
    for turn in [-1.0, 0.0, 1.0] {
        let centre = bearing + turn * std::f64::consts::TAU;
        let a = (centre - half - model.angle_min) / increment;
        let b = (centre + half - model.angle_min) / increment;
        let (lo, hi) = (a.min(b).floor() - 1.0, a.max(b).ceil() + 1.0);
        if hi < 0.0 || lo > (model.beam_count as f64) {
            continue;
        }
        let (lo, hi) = (lo.max(0.0) as usize, hi as usize);
        let start = points.partition_point(|q| (q.beam as usize) < lo);
        let end = start
            + points
                .get(start..)
                .unwrap_or_default()
                .iter()
                .take_while(|q| (q.beam as usize) <= hi)
                .count();
        consider(start..end);
    }
    best.map(|(_, k)| k)
}

/// One point pair at the current poses: residual, Jacobian blocks and weight.
struct Pair {
    source: usize,
    target: usize,
    residual: f64,
    /// d residual / d (x, y, θ) of the source view.
    d_source: [f64; 3],
    /// d residual / d (x, y, θ) of the target view.
    d_target: [f64; 3],
    /// 1 / σ² of the pair.
    information: f64,
}

fn perp(v: &Vector2<f64>) -> Vector2<f64> {
    Vector2::new(-v.y, v.x)
}

/// Every pair between views at `poses` within `gate`, from every `stride[s]`-th
/// point of view `s` (each point is a target, looked up in its view's frame).
fn pairs(
    points: &[&[SurfacePoint]],
    views: &[SceneView],
    poses: &[Isometry2<f64>],
    gate: f64,
    stride: &[usize],
) -> Vec<Pair> {
    let mut out = Vec::new();
    for (s, source) in points.iter().enumerate() {
        for (t, target) in points.iter().enumerate() {
            if s == t || (views[s].fixed && views[t].fixed) {
                continue;
            }
            let source_pose = &poses[s];
            let target_pose = &poses[t];
            let target_from_room = target_pose.inverse();
            for p in source.iter().step_by(stride[s].max(1)) {
                let at = source_pose * p.at();
                let normal = source_pose.rotation * p.normal();
                let Some(k) = nearest(
                    target,
                    views[t].model,
                    &(target_from_room * at),
                    &(target_from_room.rotation * normal),
                    gate,
                ) else {
                    continue;
                };
                let q = target_pose * target[k].at();
                let n = target_pose.rotation * target[k].normal();
                let residual = n.dot(&(at - q));
                let source_arm = at - source_pose.translation.vector;
                let target_arm = q - target_pose.translation.vector;
                let d_theta_target = perp(&n).dot(&(at - q)) - n.dot(&perp(&target_arm.coords));
                let sigma_target = target[k].sigma();
                out.push(Pair {
                    source: s,
                    target: t,
                    residual,
                    d_source: [n.x, n.y, n.dot(&perp(&source_arm.coords))],
                    d_target: [-n.x, -n.y, d_theta_target],
                    information: 1.0 / (p.sigma() * p.sigma() + sigma_target * sigma_target),
                });
            }
        }
    }
    out
}

/// Solves the poses of the views not `fixed` (see the module doc).
pub fn register(
    views: &[SceneView],
    settings: &SceneSettings,
) -> Result<SceneRegistration, SceneError> {
    register_sampled(views, settings, usize::MAX)
}

/// [`register`] with at most about `max_sources` points of each view as pair
/// sources (every k-th of its surface points; all remain targets): the cost of
/// an iteration is bounded whatever the beam count, for checks that run often.
pub fn register_sampled(
    views: &[SceneView],
    settings: &SceneSettings,
    max_sources: usize,
) -> Result<SceneRegistration, SceneError> {
    validate(views, settings)?;
    let surfaces: Vec<SceneSurface> = views
        .iter()
        .map(|v| SceneSurface::new(v.model, v.ranges, settings))
        .collect();
    let surfaces: Vec<&SceneSurface> = surfaces.iter().collect();
    register_surfaces(views, &surfaces, settings, max_sources)
}

/// The straight-surface points of one view's ranges, in its sensor frame. They
/// do not depend on the pose, so a view registered again and again (a bump
/// check's references) is prepared once.
#[derive(Clone, Debug)]
pub struct SceneSurface {
    points: Vec<SurfacePoint>,
}

impl SceneSurface {
    /// The surface of `ranges` seen by `model`, for registrations with `settings`.
    pub fn new(model: &SensorModel, ranges: &[f32], settings: &SceneSettings) -> Self {
        Self {
            points: surface_points(model, ranges, settings),
        }
    }
}

/// [`register_sampled`] with each view's surface prepared by [`SceneSurface::new`]
/// (with the same `settings` and that view's model and ranges).
pub fn register_surfaces(
    views: &[SceneView],
    surfaces: &[&SceneSurface],
    settings: &SceneSettings,
    max_sources: usize,
) -> Result<SceneRegistration, SceneError> {
    validate(views, settings)?;
    if surfaces.len() != views.len() {
        return Err(SceneError::BadInput {
            detail: format!("{} surfaces for {} views", surfaces.len(), views.len()),
        });
    }
    let points: Vec<&[SurfacePoint]> = surfaces.iter().map(|s| s.points.as_slice()).collect();
    for (s, p) in points.iter().enumerate() {
        if p.len() < settings.min_matches {
            return Err(SceneError::TooFewPoints {
                sensor: s,
                points: p.len(),
                needed: settings.min_matches,
            });
        }
    }
    // Parameter index of each free view (3 each).
    let mut slot = vec![None; views.len()];
    let mut free = 0;
    for (s, v) in views.iter().enumerate() {
        if !v.fixed {
            slot[s] = Some(free);
            free += 1;
        }
    }
    let mut poses: Vec<Isometry2<f64>> = views.iter().map(|v| v.room_from_sensor).collect();
    let gate_at = |iteration: usize| {
        // Halve the gate every 3 iterations down to the final one.
        let g = settings.initial_gate_m * 0.5f64.powi((iteration / 3) as i32);
        g.max(settings.final_gate_m)
    };
    let max_sources = max_sources.max(1);
    let stride: Vec<usize> = points
        .iter()
        .map(|p| p.len().div_ceil(max_sources))
        .collect();
    let mut iterations = 0;
    let mut last: Vec<Pair> = Vec::new();
    let mut normal_matrix = DMatrix::<f64>::zeros(3 * free, 3 * free);
    while iterations < settings.max_iterations {
        let gate = gate_at(iterations);
        let knee = settings.huber_m.max(0.2 * gate);
        iterations += 1;
        let found = pairs(&points, views, &poses, gate, &stride);
        let mut h = DMatrix::<f64>::zeros(3 * free, 3 * free);
        let mut g = DVector::<f64>::zeros(3 * free);
        for pair in &found {
            let robust = if pair.residual.abs() <= knee {
                1.0
            } else {
                knee / pair.residual.abs()
            };
            let w = robust * pair.information;
            let blocks = [
                (slot[pair.source], pair.d_source),
                (slot[pair.target], pair.d_target),
            ];
            for (a, ja) in blocks {
                let Some(a) = a else { continue };
                for i in 0..3 {
                    g[3 * a + i] += w * ja[i] * pair.residual;
                }
                for (b, jb) in blocks {
                    let Some(b) = b else { continue };
                    for i in 0..3 {
                        for j in 0..3 {
                            h[(3 * a + i, 3 * b + j)] += w * ja[i] * jb[j];
                        }
                    }
                }
            }
        }
        normal_matrix = h.clone();
        last = found;
        // Levenberg damping keeps a step finite while a view is (still) unconstrained;
        // the constraint check below works on the undamped matrix.
        for i in 0..3 * free {
            h[(i, i)] += 1e-9 * h[(i, i)].abs().max(1.0);
        }
        let Some(step) = h.cholesky().map(|c| c.solve(&(-g))) else {
            break;
        };
        let mut largest = 0.0f64;
        for s in 0..views.len() {
            let Some(a) = slot[s] else { continue };
            let (dx, dy, dt) = (step[3 * a], step[3 * a + 1], step[3 * a + 2]);
            if !(dx.is_finite() && dy.is_finite() && dt.is_finite()) {
                continue;
            }
            // The derivatives above turn the view about its own position, then shift it.
            let centre = poses[s].translation.vector;
            let rotated = Isometry2::new(centre, 0.0)
                * Isometry2::new(Vector2::zeros(), dt)
                * Isometry2::new(-centre, 0.0);
            poses[s] = Isometry2::new(Vector2::new(dx, dy), 0.0) * rotated * poses[s];
            largest = largest.max(dx.abs().max(dy.abs())).max(dt.abs());
        }
        if gate <= settings.final_gate_m && largest < 1e-6 {
            break;
        }
    }

    check_constraints(views, &slot, &last, &normal_matrix, settings)?;
    let covariance = normal_matrix.clone().try_inverse();
    let poses = (0..views.len())
        .map(|s| {
            let own = last.iter().filter(|p| p.source == s || p.target == s);
            let (sum, count) = own.fold((0.0, 0usize), |(a, n), p| {
                (a + p.residual * p.residual, n + 1)
            });
            let (position_sigma_m, theta_sigma_rad) = match (slot[s], &covariance) {
                (Some(a), Some(c)) => (
                    (c[(3 * a, 3 * a)] + c[(3 * a + 1, 3 * a + 1)])
                        .max(0.0)
                        .sqrt(),
                    c[(3 * a + 2, 3 * a + 2)].max(0.0).sqrt(),
                ),
                _ => (0.0, 0.0),
            };
            ScenePose {
                room_from_sensor: poses[s],
                residual_m: if count == 0 {
                    0.0
                } else {
                    (sum / count as f64).sqrt()
                },
                matches: count,
                position_sigma_m,
                theta_sigma_rad,
            }
        })
        .collect();
    let rms_m = if last.is_empty() {
        0.0
    } else {
        (last.iter().map(|p| p.residual * p.residual).sum::<f64>() / last.len() as f64).sqrt()
    };
    Ok(SceneRegistration {
        poses,
        rms_m,
        iterations,
    })
}

/// Overlap with the gauge, then the conditioning of the normal equations.
fn check_constraints(
    views: &[SceneView],
    slot: &[Option<usize>],
    pairs: &[Pair],
    h: &DMatrix<f64>,
    settings: &SceneSettings,
) -> Result<(), SceneError> {
    let n = views.len();
    let mut between = vec![vec![0usize; n]; n];
    for p in pairs {
        between[p.source][p.target] += 1;
        between[p.target][p.source] += 1;
    }
    // Views reachable from the gauge through overlapping pairs.
    let mut reached: Vec<bool> = views.iter().map(|v| v.fixed).collect();
    let mut changed = true;
    while changed {
        changed = false;
        for s in 0..n {
            if reached[s] {
                continue;
            }
            if (0..n).any(|t| reached[t] && between[s][t] / 2 >= settings.min_matches) {
                reached[s] = true;
                changed = true;
            }
        }
    }
    if let Some(s) = (0..n).find(|&s| !reached[s]) {
        let matches = (0..n)
            .filter(|&t| reached[t])
            .map(|t| between[s][t] / 2)
            .sum();
        return Err(SceneError::NoOverlap {
            sensor: s,
            matches,
            needed: settings.min_matches,
        });
    }
    let free = h.nrows() / 3;
    if free == 0 {
        return Ok(());
    }
    // Rotations in 1 m units, so metres and radians weigh alike.
    let eig = SymmetricEigen::new(h.clone());
    let (mut smallest, mut largest, mut at) = (f64::INFINITY, 0.0f64, 0);
    for (k, &v) in eig.eigenvalues.iter().enumerate() {
        if v < smallest {
            smallest = v;
            at = k;
        }
        largest = largest.max(v);
    }
    let owner = |vector: &DVector<f64>| {
        (0..free)
            .max_by(|&a, &b| {
                let norm = |i: usize| vector.rows(3 * i, 3).norm();
                norm(a).total_cmp(&norm(b)).then(b.cmp(&a))
            })
            .unwrap_or(0)
    };
    let sensor_of = |a: usize| slot.iter().position(|s| *s == Some(a)).unwrap_or(0);
    if largest.is_nan()
        || smallest.is_nan()
        || largest <= 0.0
        || smallest < settings.min_eigen_ratio * largest
    {
        let v: DVector<f64> = eig.eigenvectors.column(at).into_owned();
        let a = owner(&v);
        let (x, y, t) = (v[3 * a], v[3 * a + 1], v[3 * a + 2]);
        let what = if t.abs() > x.hypot(y) {
            "its rotation".to_string()
        } else {
            let len = x.hypot(y).max(1e-12);
            format!("its position along ({:.2}, {:.2})", x / len, y / len)
        };
        return Err(SceneError::Unconstrained {
            sensor: sensor_of(a),
            detail: format!(
                "the static scene does not fix {what} (a featureless corridor or too little \
                 overlap; condition {:.1e})",
                smallest.max(0.0) / largest.max(f64::MIN_POSITIVE)
            ),
        });
    }
    if let Some(c) = h.clone().try_inverse() {
        for a in 0..free {
            let position = (c[(3 * a, 3 * a)] + c[(3 * a + 1, 3 * a + 1)])
                .max(0.0)
                .sqrt();
            let theta = c[(3 * a + 2, 3 * a + 2)].max(0.0).sqrt();
            if position > settings.max_position_sigma_m || theta > settings.max_theta_sigma_rad {
                return Err(SceneError::Unconstrained {
                    sensor: sensor_of(a),
                    detail: format!(
                        "predicted standard deviation {:.1} mm / {:.3}° exceeds the bounds \
                         ({:.1} mm / {:.3}°)",
                        position * 1e3,
                        theta.to_degrees(),
                        settings.max_position_sigma_m * 1e3,
                        settings.max_theta_sigma_rad.to_degrees()
                    ),
                });
            }
        }
    }
    Ok(())
}

fn validate(views: &[SceneView], settings: &SceneSettings) -> Result<(), SceneError> {
    let bad = |detail: String| Err(SceneError::BadInput { detail });
    if let Err(errors) = settings.validate() {
        let named: Vec<String> = errors
            .iter()
            .map(|e| format!("setting {} {}", e.field, e.detail))
            .collect();
        return bad(named.join("; "));
    }
    if views.is_empty() {
        return bad("no sensors".into());
    }
    if !views.iter().any(|v| v.fixed) {
        return bad("no sensor is fixed: the gauge (the room frame) is undefined".into());
    }
    for (s, v) in views.iter().enumerate() {
        let m = v.model;
        let model_ok = m.angle_min.is_finite()
            && m.angle_increment.is_finite()
            && m.angle_increment != 0.0
            && m.beam_count >= 3
            && m.beam_count <= 1_000_000
            && m.range_min.is_finite()
            && m.range_max.is_finite()
            && m.range_max > m.range_min;
        if !model_ok {
            return bad(format!("sensor {s} has an invalid model"));
        }
        if v.ranges.len() != m.beam_count {
            return bad(format!(
                "sensor {s} has {} background ranges, its model has {} beams",
                v.ranges.len(),
                m.beam_count
            ));
        }
        let t = v.room_from_sensor.translation.vector;
        let angle = v.room_from_sensor.rotation.angle();
        if !(t.x.is_finite() && t.y.is_finite() && angle.is_finite() && t.norm() <= 1.0e5) {
            return bad(format!("sensor {s} has a non-finite or absurd pose"));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sensor::{Sensor, pose};
    use crate::sim::{Room, empty_room_backgrounds, scenarios};

    /// Each sensor but the first moved by about 10 cm / 3°, in alternating directions.
    fn perturbed(sensors: &[Sensor]) -> Vec<Isometry2<f64>> {
        sensors
            .iter()
            .enumerate()
            .map(|(s, sensor)| {
                if s == 0 {
                    return sensor.room_from_sensor;
                }
                let sign = if s % 2 == 0 { -1.0 } else { 1.0 };
                let off = pose(0.08 * sign, -0.06, (3.0f64 * sign).to_radians());
                let p = sensor.room_from_sensor;
                Isometry2::new(
                    p.translation.vector + off.translation.vector,
                    p.rotation.angle() + off.rotation.angle(),
                )
            })
            .collect()
    }

    fn assert_registers(room: &Room, sensors: &[Sensor]) {
        let models: Vec<SensorModel> = sensors.iter().map(|s| s.model.clone()).collect();
        let bg = empty_room_backgrounds(room, sensors, 0.25, 5);
        let result = register_room(&models, &bg, &perturbed(sensors), &SceneSettings::default())
            .expect("the room constrains every pose");
        for (s, (got, truth)) in result.poses.iter().zip(sensors).enumerate() {
            let d =
                got.room_from_sensor.translation.vector - truth.room_from_sensor.translation.vector;
            let dtheta = (got.room_from_sensor.rotation.angle()
                - truth.room_from_sensor.rotation.angle())
            .abs();
            assert!(d.norm() <= 0.01, "sensor {s}: {} m off", d.norm());
            assert!(
                dtheta.to_degrees() <= 0.2,
                "sensor {s}: {}° off",
                dtheta.to_degrees()
            );
            assert!(got.matches >= 100, "sensor {s}: {} pairs", got.matches);
        }
    }

    #[test]
    fn the_paper_room_registers_from_perturbed_poses() {
        assert_registers(&Room::paper_room(), &crate::sim::paper_sensors());
    }

    #[test]
    fn the_large_room_with_four_sensors_registers() {
        assert_registers(&scenarios::large_room(), &scenarios::large_room_sensors());
    }

    #[test]
    fn registration_is_deterministic() {
        let sensors = crate::sim::paper_sensors();
        let models: Vec<SensorModel> = sensors.iter().map(|s| s.model.clone()).collect();
        let bg = empty_room_backgrounds(&Room::paper_room(), &sensors, 0.1, 9);
        let run = || {
            register_room(
                &models,
                &bg,
                &perturbed(&sensors),
                &SceneSettings::default(),
            )
        };
        assert_eq!(run(), run());
    }

    #[test]
    fn a_featureless_corridor_is_refused() {
        // 70 m long: both ends lie beyond the 30 m range, only two parallel walls show.
        let room = Room::empty(70.0, 2.0);
        let model = SensorModel::utm30lx();
        let sensors: Vec<Sensor> = [pose(35.0, 1.0, 0.0), pose(37.0, 1.0, std::f64::consts::PI)]
            .into_iter()
            .enumerate()
            .map(|(i, p)| Sensor {
                id: format!("s{i}"),
                model: model.clone(),
                room_from_sensor: p,
            })
            .collect();
        let models = vec![model.clone(), model];
        let bg = empty_room_backgrounds(&room, &sensors, 0.1, 3);
        let initial = vec![
            sensors[0].room_from_sensor,
            pose(37.05, 1.02, std::f64::consts::PI),
        ];
        let err = register_room(&models, &bg, &initial, &SceneSettings::default())
            .expect_err("the corridor leaves x free");
        match err {
            SceneError::Unconstrained { sensor, detail } => {
                assert_eq!(sensor, 1);
                assert!(
                    detail.contains("position along (1.00, 0.00)")
                        || detail.contains("(-1.00, 0.00)")
                        || detail.contains("(-1.00, -0.00)")
                        || detail.contains("(1.00, -0.00)"),
                    "{detail}"
                );
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn views_that_do_not_overlap_are_refused() {
        let room = Room::paper_room();
        let sensors = crate::sim::paper_sensors();
        let models: Vec<SensorModel> = sensors.iter().map(|s| s.model.clone()).collect();
        let bg = empty_room_backgrounds(&room, &sensors, 0.1, 3);
        let mut initial: Vec<Isometry2<f64>> = sensors.iter().map(|s| s.room_from_sensor).collect();
        initial[2] = pose(60.0, 60.0, 0.0);
        let err = register_room(&models, &bg, &initial, &SceneSettings::default())
            .expect_err("sensor 2 is far away");
        assert!(
            matches!(err, SceneError::NoOverlap { sensor: 2, .. }),
            "{err:?}"
        );
    }

    #[test]
    fn bad_input_is_refused() {
        let model = SensorModel::utm30lx();
        let ranges = vec![3.0f32; 10];
        let view = SceneView {
            model: &model,
            ranges: &ranges,
            room_from_sensor: pose(0.0, 0.0, 0.0),
            fixed: true,
        };
        let err = register(&[view], &SceneSettings::default()).expect_err("beam count");
        assert!(matches!(err, SceneError::BadInput { .. }));
        let ranges = vec![f32::NAN; model.beam_count];
        let free = SceneView {
            ranges: &ranges,
            fixed: false,
            ..view
        };
        let err = register(&[free], &SceneSettings::default()).expect_err("no gauge");
        assert!(matches!(err, SceneError::BadInput { .. }));
        let fixed = SceneView {
            fixed: true,
            ..free
        };
        let err = register(&[fixed], &SceneSettings::default()).expect_err("no points");
        assert!(matches!(
            err,
            SceneError::TooFewPoints {
                sensor: 0,
                points: 0,
                ..
            }
        ));
    }
}
