//! Torso centre by least-squares fit of an incomplete ellipse.
//!
//! The torso is an ellipse with centre `c`, shoulder-line direction `theta`,
//! half-width `a` (along the shoulders) and half-depth `b`. The residual of a
//! representative is its radial distance to the outline (exact for a circle,
//! close to the normal distance for torso-like ellipses), solved by damped
//! Gauss-Newton with Cauchy weights, so arm points far off the outline lose
//! their pull. Gaussian priors on the sizes (the person's learned sizes once
//! tracked, else human torso sizes) and on the orientation (the track's) keep
//! the fit sound when only one short arc is visible: the centre then lies
//! behind the arc along the viewing rays, by about the torso's half-extent in
//! that direction (the sensor-facing-arc model, also the initial guess). A
//! penalty keeps every representative on the side of the centre facing its
//! sensor, since a laser cannot see the far side of a torso. Arcs seen by
//! several sensors enter one fit together.

use nalgebra::{Matrix5, Vector5};

use super::cluster::Representative;

/// Size and robustness parameters of the fit, from `Settings`.
#[derive(Clone, Copy, Debug)]
pub struct TorsoModel {
    /// Typical half-width (shoulder line), metres.
    pub half_width_m: f64,
    /// Typical half-depth (chest to back), metres.
    pub half_depth_m: f64,
    /// Standard deviation of the size prior, metres.
    pub size_sigma_m: f64,
    /// Smallest and largest half-width, metres.
    pub half_width_range_m: (f64, f64),
    /// Smallest and largest half-depth, metres.
    pub half_depth_range_m: (f64, f64),
    /// Standard deviation of a representative's distance to the outline, metres.
    pub point_sigma_m: f64,
    /// Scale of the Cauchy loss, metres: residuals beyond it (arms) lose weight.
    pub robust_m: f64,
    /// Gauss-Newton iterations.
    pub iterations: usize,
}

/// What is known of one person's torso before the fit (from its track).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ShapeHint {
    /// Shoulder-line direction, radians.
    pub theta: f64,
    /// Standard deviation of `theta`, radians.
    pub theta_sigma: f64,
    /// Learned half-width, metres.
    pub half_width_m: f64,
    /// Learned half-depth, metres.
    pub half_depth_m: f64,
    /// Standard deviation of the learned sizes, metres.
    pub size_sigma_m: f64,
}

/// A fitted torso.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EllipseFit {
    /// Centre x, metres.
    pub x: f64,
    /// Centre y, metres.
    pub y: f64,
    /// Shoulder-line direction, radians in (-π/2, π/2].
    pub theta: f64,
    /// Half-width, metres.
    pub half_width_m: f64,
    /// Half-depth, metres.
    pub half_depth_m: f64,
    /// Number of distinct sensors whose points entered the fit.
    pub sensor_count: u32,
    /// Root mean square distance of the representatives to the outline, metres.
    pub rms_m: f64,
}

/// Wraps an orientation of a symmetric ellipse into (-π/2, π/2].
fn wrap_half_turn(theta: f64) -> f64 {
    let pi = std::f64::consts::PI;
    let mut t = theta % pi;
    if t > pi / 2.0 {
        t -= pi;
    } else if t <= -pi / 2.0 {
        t += pi;
    }
    t
}

/// Normal equations and cost of the fit at parameters `p` = (cx, cy, θ, a, b).
struct Problem<'a> {
    reps: &'a [Representative],
    members: &'a [usize],
    model: &'a TorsoModel,
    /// Size prior means and sigma.
    a0: f64,
    b0: f64,
    size_sigma: f64,
    /// Orientation prior (theta, sigma).
    theta_prior: Option<(f64, f64)>,
}

impl Problem<'_> {
    /// Returns (cost, JᵀWJ, JᵀWe, sum of squared outline distances).
    fn linearise(
        &self,
        p: &Vector5<f64>,
        with_jacobian: bool,
    ) -> (f64, Matrix5<f64>, Vector5<f64>, f64) {
        let (cx, cy, theta, a, b) = (p[0], p[1], p[2], p[3], p[4]);
        let (s, c) = theta.sin_cos();
        let inv_sigma = 1.0 / self.model.point_sigma_m;
        let robust2 = self.model.robust_m * self.model.robust_m;
        let mut h = Matrix5::zeros();
        let mut g = Vector5::zeros();
        let mut cost = 0.0;
        let mut sq = 0.0;
        for &i in self.members {
            let Some(r) = self.reps.get(i) else { continue };
            if !(r.x.is_finite() && r.y.is_finite() && r.ray_x.is_finite() && r.ray_y.is_finite()) {
                continue;
            }
            let (dx, dy) = (r.x - cx, r.y - cy);
            let u = c * dx + s * dy;
            let v = -s * dx + c * dy;
            let rho = (u * u + v * v).sqrt();
            if rho < 1e-9 {
                continue;
            }
            let q = (u * u / (a * a) + v * v / (b * b)).sqrt();
            let e = rho * (1.0 - 1.0 / q);
            sq += e * e;
            // Cauchy weight (IRLS) and cost.
            let w = 1.0 / (1.0 + e * e / robust2);
            cost += robust2 * (1.0 + e * e / robust2).ln() * inv_sigma * inv_sigma;
            // A laser sees the near side only: penalise points beyond the centre.
            // (Points near the silhouette may lie a little beyond it: slack.)
            // Far-off points (arms, mixed pixels) are left to the robust loss.
            let beyond = dx * r.ray_x + dy * r.ray_y - self.model.half_depth_range_m.0;
            if beyond > 0.0 && e.abs() < 2.0 * self.model.robust_m {
                let res = beyond * inv_sigma;
                cost += res * res;
                if with_jacobian {
                    let j = Vector5::new(-r.ray_x, -r.ray_y, 0.0, 0.0, 0.0) * inv_sigma;
                    h += j * j.transpose();
                    g += j * res;
                }
            }
            if with_jacobian {
                let q3 = q * q * q;
                let de_du = (u / rho) * (1.0 - 1.0 / q) + rho * u / (a * a * q3);
                let de_dv = (v / rho) * (1.0 - 1.0 / q) + rho * v / (b * b * q3);
                let j = Vector5::new(
                    -de_du * c + de_dv * s,
                    -de_du * s - de_dv * c,
                    de_du * v - de_dv * u,
                    -rho * u * u / (a * a * a * q3),
                    -rho * v * v / (b * b * b * q3),
                ) * inv_sigma;
                h += j * j.transpose() * w;
                g += j * (e * inv_sigma) * w;
            }
        }
        let inv_size = 1.0 / self.size_sigma;
        let (ra, rb) = ((a - self.a0) * inv_size, (b - self.b0) * inv_size);
        cost += ra * ra + rb * rb;
        if with_jacobian {
            h[(3, 3)] += inv_size * inv_size;
            h[(4, 4)] += inv_size * inv_size;
            g[3] += inv_size * ra;
            g[4] += inv_size * rb;
        }
        if let Some((t0, sigma)) = self.theta_prior {
            let rt = wrap_half_turn(theta - t0) / sigma;
            cost += rt * rt;
            if with_jacobian {
                h[(2, 2)] += 1.0 / (sigma * sigma);
                g[2] += rt / sigma;
            }
        }
        (cost, h, g, sq)
    }

    fn clamp(&self, p: &mut Vector5<f64>) {
        let (wa, wb) = (self.model.half_width_range_m, self.model.half_depth_range_m);
        p[2] = wrap_half_turn(p[2]);
        p[3] = p[3].clamp(wa.0, wa.1);
        p[4] = p[4].clamp(wb.0, wb.1);
    }

    /// Damped Gauss-Newton from `p`; returns the final parameters and cost.
    fn solve(&self, mut p: Vector5<f64>) -> (Vector5<f64>, f64) {
        self.clamp(&mut p);
        let mut lambda = 1e-3;
        let (mut cost, mut h, mut g, _) = self.linearise(&p, true);
        for _ in 0..self.model.iterations {
            let mut damped = h;
            for k in 0..5 {
                damped[(k, k)] += lambda * h[(k, k)].max(1e-6) + 1e-9;
            }
            let Some(chol) = damped.cholesky() else { break };
            let step = chol.solve(&(-g));
            if !step.iter().all(|x| x.is_finite()) {
                break;
            }
            let mut candidate = p + step;
            self.clamp(&mut candidate);
            let (new_cost, new_h, new_g, _) = self.linearise(&candidate, true);
            if new_cost <= cost {
                // Converged when the centre moves less than 0.1 mm.
                let small = step.fixed_rows::<2>(0).norm() < 1e-4;
                p = candidate;
                cost = new_cost;
                h = new_h;
                g = new_g;
                lambda = (lambda * 0.3).max(1e-6);
                if small {
                    break;
                }
            } else {
                lambda *= 10.0;
                if lambda > 1e6 {
                    break;
                }
            }
        }
        (p, cost)
    }
}

/// Support (half-extent) of the ellipse in unit direction (dx, dy).
fn half_extent(theta: f64, a: f64, b: f64, dx: f64, dy: f64) -> f64 {
    let (s, c) = theta.sin_cos();
    let along = dx * c + dy * s;
    let across = -dx * s + dy * c;
    (a * a * along * along + b * b * across * across).sqrt()
}

/// Fits a torso to the representatives `reps[members]`. Returns None for
/// fewer than one usable representative.
pub fn fit(
    reps: &[Representative],
    members: &[usize],
    model: &TorsoModel,
    hint: Option<&ShapeHint>,
) -> Option<EllipseFit> {
    let (mut sx, mut sy, mut rx, mut ry, mut sw) = (0.0, 0.0, 0.0, 0.0, 0.0);
    let mut sensors = 0u64;
    for &i in members {
        let r = reps.get(i)?;
        if !(r.x.is_finite() && r.y.is_finite() && r.weight.is_finite() && r.weight > 0.0) {
            continue;
        }
        sx += r.x * r.weight;
        sy += r.y * r.weight;
        rx += r.ray_x * r.weight;
        ry += r.ray_y * r.weight;
        sw += r.weight;
        sensors |= r.sensors;
    }
    if sw <= 0.0 {
        return None;
    }
    let (mx, my, rx, ry) = (sx / sw, sy / sw, rx / sw, ry / sw);
    let ray_norm = (rx * rx + ry * ry).sqrt();
    let (a0, b0, size_sigma) = match hint {
        Some(h) => (h.half_width_m, h.half_depth_m, h.size_sigma_m),
        None => (model.half_width_m, model.half_depth_m, model.size_sigma_m),
    };
    let problem = Problem {
        reps,
        members,
        model,
        a0,
        b0,
        size_sigma: size_sigma.max(1e-4),
        theta_prior: hint.map(|h| (h.theta, h.theta_sigma.max(1e-3))),
    };
    // Orientations to start from: the track's, else facing and side-on to the sensors.
    let facing = if ray_norm > 1e-6 {
        ry.atan2(rx) + std::f64::consts::FRAC_PI_2
    } else {
        0.0
    };
    let starts: [Option<f64>; 2] = match hint {
        Some(h) => [Some(h.theta), None],
        None => [Some(facing), Some(facing + std::f64::consts::FRAC_PI_2)],
    };
    let mut best: Option<(Vector5<f64>, f64)> = None;
    for theta in starts.into_iter().flatten() {
        // Sensor-facing-arc model: the centre is behind the visible arc.
        let depth = if ray_norm > 1e-6 {
            0.8 * half_extent(theta, a0, b0, rx / ray_norm, ry / ray_norm)
        } else {
            0.0
        };
        let p0 = Vector5::new(mx + depth * rx, my + depth * ry, theta, a0, b0);
        let (p, cost) = if members.len() >= 3 {
            problem.solve(p0)
        } else {
            (p0, 0.0)
        };
        if best.as_ref().is_none_or(|(_, c)| cost < *c) {
            best = Some((p, cost));
        }
    }
    let (mut p, _) = best?;
    if !p.iter().all(|x| x.is_finite()) {
        return None;
    }
    // A centre farther from every representative than a torso is wide is a
    // failed fit: fall back to the sensor-facing-arc estimate.
    let nearest = members
        .iter()
        .filter_map(|&i| reps.get(i))
        .map(|r| ((r.x - p[0]).powi(2) + (r.y - p[1]).powi(2)).sqrt())
        .fold(f64::INFINITY, f64::min);
    let plausible = nearest <= model.half_width_range_m.1 + model.robust_m;
    if !plausible {
        let depth = if ray_norm > 1e-6 { b0 } else { 0.0 };
        p = Vector5::new(
            mx + depth * rx / ray_norm.max(1e-6),
            my + depth * ry / ray_norm.max(1e-6),
            p[2],
            a0,
            b0,
        );
    }
    let (_, _, _, sq) = problem.linearise(&p, false);
    let rms_m = (sq / members.len().max(1) as f64).sqrt();
    // Points far beyond any room (found by fuzzing) overflow the residuals: no fit.
    if !(rms_m.is_finite() && p.iter().all(|x| x.is_finite())) {
        return None;
    }
    Some(EllipseFit {
        x: p[0],
        y: p[1],
        theta: wrap_half_turn(p[2]),
        half_width_m: p[3],
        half_depth_m: p[4],
        sensor_count: sensors.count_ones(),
        rms_m,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> TorsoModel {
        TorsoModel {
            half_width_m: 0.2,
            half_depth_m: 0.12,
            size_sigma_m: 0.03,
            half_width_range_m: (0.12, 0.32),
            half_depth_range_m: (0.07, 0.2),
            point_sigma_m: 0.01,
            robust_m: 0.03,
            iterations: 15,
        }
    }

    /// Points of the ellipse (centre, theta, a, b) visible from `sensor`, one
    /// every `step` radians of the parameter, as representatives.
    fn visible_arc(
        centre: (f64, f64),
        theta: f64,
        a: f64,
        b: f64,
        sensor: (f64, f64),
        sensor_index: usize,
    ) -> Vec<Representative> {
        let (s, c) = theta.sin_cos();
        let mut out = Vec::new();
        for k in 0..72 {
            let t = k as f64 * std::f64::consts::TAU / 72.0;
            let (u, v) = (a * t.cos(), b * t.sin());
            let (x, y) = (centre.0 + c * u - s * v, centre.1 + s * u + c * v);
            // Outward normal of the ellipse at t.
            let (nu, nv) = (t.cos() / a, t.sin() / b);
            let (nx, ny) = (c * nu - s * nv, s * nu + c * nv);
            let (rx, ry) = (x - sensor.0, y - sensor.1);
            let len = (rx * rx + ry * ry).sqrt();
            if nx * rx + ny * ry < 0.0 {
                out.push(Representative {
                    x,
                    y,
                    weight: 3.0,
                    ray_x: rx / len,
                    ray_y: ry / len,
                    sensors: 1 << sensor_index,
                    track: None,
                });
            }
        }
        out
    }

    #[test]
    fn three_sensors_recover_the_centre_and_size() {
        let (centre, theta, a, b) = ((3.0, 2.0), 0.4, 0.22, 0.13);
        let mut reps = Vec::new();
        for (k, s) in [(0.0, 0.0), (6.8, 0.0), (3.4, 5.2)].iter().enumerate() {
            reps.extend(visible_arc(centre, theta, a, b, *s, k));
        }
        let members: Vec<usize> = (0..reps.len()).collect();
        let f = fit(&reps, &members, &model(), None).unwrap();
        let err = ((f.x - centre.0).powi(2) + (f.y - centre.1).powi(2)).sqrt();
        assert!(err < 0.003, "error {err} fit {f:?}");
        assert!((f.half_width_m - a).abs() < 0.01 && (f.half_depth_m - b).abs() < 0.01);
        assert_eq!(f.sensor_count, 3);
    }

    #[test]
    fn one_short_arc_puts_the_centre_behind_it() {
        let (centre, theta, a, b) = ((3.0, 2.0), 0.0, 0.2, 0.12);
        // The sensor looks along +y at the chest: only the front arc is visible.
        let reps = visible_arc(centre, theta, a, b, (3.0, -1.0), 0);
        let members: Vec<usize> = (0..reps.len()).collect();
        let hint = ShapeHint {
            theta: 0.0,
            theta_sigma: 0.3,
            half_width_m: 0.2,
            half_depth_m: 0.12,
            size_sigma_m: 0.02,
        };
        let f = fit(&reps, &members, &model(), Some(&hint)).unwrap();
        let err = ((f.x - centre.0).powi(2) + (f.y - centre.1).powi(2)).sqrt();
        assert!(err < 0.01, "error {err} fit {f:?}");
        let unhinted = fit(&reps, &members, &model(), None).unwrap();
        assert!(
            unhinted.y > 2.0 - 0.03,
            "centre behind the arc: {unhinted:?}"
        );
    }

    #[test]
    fn arm_points_do_not_drag_the_centre() {
        let (centre, theta, a, b) = ((1.0, 1.0), 0.0, 0.2, 0.12);
        let mut reps = Vec::new();
        for (k, s) in [(1.0, -2.0), (1.0, 4.0)].iter().enumerate() {
            reps.extend(visible_arc(centre, theta, a, b, *s, k));
        }
        // An arm hanging beside the right shoulder.
        for k in 0..4 {
            reps.push(Representative {
                x: 1.0 + 0.28 + 0.01 * k as f64,
                y: 1.0 + 0.02 * k as f64,
                weight: 3.0,
                ray_x: 0.0,
                ray_y: 1.0,
                sensors: 1,
                track: None,
            });
        }
        let members: Vec<usize> = (0..reps.len()).collect();
        let f = fit(&reps, &members, &model(), None).unwrap();
        let err = ((f.x - centre.0).powi(2) + (f.y - centre.1).powi(2)).sqrt();
        assert!(err < 0.01, "error {err} fit {f:?}");
    }

    #[test]
    fn degenerate_inputs_do_not_panic() {
        let reps = [Representative {
            x: f64::NAN,
            y: 0.0,
            weight: 1.0,
            ray_x: 0.0,
            ray_y: 0.0,
            sensors: 1,
            track: None,
        }];
        assert!(fit(&reps, &[0], &model(), None).is_none());
        assert!(fit(&reps, &[], &model(), None).is_none());
        assert!(fit(&reps, &[5], &model(), None).is_none());
        let one = [Representative {
            x: 1.0,
            y: 1.0,
            weight: 1.0,
            ray_x: 1.0,
            ray_y: 0.0,
            sensors: 1,
            track: None,
        }];
        let f = fit(&one, &[0], &model(), None).unwrap();
        assert!(f.x > 1.0);
    }
}
