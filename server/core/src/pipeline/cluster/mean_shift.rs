//! The paper's mean shift clustering (Table 1) with a flat kernel: from every
//! point, shift to the mean of the points within the bandwidth until the shift
//! is below ε; a converged mode closer than half the bandwidth to an existing
//! cluster votes for it, otherwise it starts a new cluster. The representative
//! is the mode; its weight the number of votes. Quadratic in the number of
//! points, so it is an option; the grid is the default.

use super::{Accumulator, ClusterPoint, Representative};

/// Most shifts from one seed before giving up on convergence.
const MAX_SHIFTS: usize = 100;

/// Mean shift clustering of `points` into `out`; points claimed by different
/// tracks are clustered apart.
pub fn cluster(
    points: &[ClusterPoint],
    bandwidth_m: f64,
    epsilon_m: f64,
    out: &mut Vec<Representative>,
) {
    out.clear();
    if !(bandwidth_m.is_finite() && bandwidth_m > 0.0 && epsilon_m.is_finite() && epsilon_m > 0.0) {
        return;
    }
    let h2 = bandwidth_m * bandwidth_m;
    // Mode and votes of each cluster.
    let mut modes: Vec<(f64, f64, Accumulator)> = Vec::new();
    for p in points {
        if !(p.x.is_finite() && p.y.is_finite()) {
            continue;
        }
        let (mut x, mut y) = (p.x, p.y);
        for _ in 0..MAX_SHIFTS {
            let (mut sx, mut sy, mut n) = (0.0, 0.0, 0.0);
            // Points claimed by different tracks never pull each other.
            for q in points.iter().filter(|q| q.track == p.track) {
                let (dx, dy) = (q.x - x, q.y - y);
                if dx * dx + dy * dy <= h2 {
                    sx += q.x;
                    sy += q.y;
                    n += 1.0;
                }
            }
            if n == 0.0 {
                break;
            }
            let (mx, my) = (sx / n, sy / n);
            let shift = ((mx - x).powi(2) + (my - y).powi(2)).sqrt();
            x = mx;
            y = my;
            if shift < epsilon_m {
                break;
            }
        }
        let similar = modes.iter_mut().find(|(cx, cy, votes)| {
            votes.track == p.track && (cx - x).powi(2) + (cy - y).powi(2) < 0.25 * h2
        });
        match similar {
            Some((_, _, votes)) => votes.add(p),
            None => {
                let mut votes = Accumulator::default();
                votes.add(p);
                modes.push((x, y, votes));
            }
        }
    }
    for (x, y, votes) in modes {
        if let Some(mut r) = votes.representative() {
            r.x = x;
            r.y = y;
            out.push(r);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_two_blobs() {
        let mut points = Vec::new();
        for k in 0..10 {
            let d = k as f64 * 0.005;
            points.push(ClusterPoint::new(d, 0.0, 1.0, 0.0, 0));
            points.push(ClusterPoint::new(1.0 + d, 1.0, 0.0, 1.0, 1));
        }
        let mut out = Vec::new();
        cluster(&points, 0.1, 1e-4, &mut out);
        assert_eq!(out.len(), 2);
        assert!(out.iter().all(|r| r.weight == 10.0));
        assert!((out[0].x - 0.0225).abs() < 1e-6);
        assert!((out[1].y - 1.0).abs() < 1e-9);
    }

    #[test]
    fn smaller_bandwidth_gives_more_clusters() {
        let points: Vec<_> = (0..40)
            .map(|k| ClusterPoint::new(k as f64 * 0.01, 0.0, 1.0, 0.0, 0))
            .collect();
        let (mut wide, mut narrow) = (Vec::new(), Vec::new());
        cluster(&points, 0.2, 1e-4, &mut wide);
        cluster(&points, 0.03, 1e-4, &mut narrow);
        assert!(
            narrow.len() > wide.len(),
            "{} vs {}",
            narrow.len(),
            wide.len()
        );
        let total: f64 = narrow.iter().map(|r| r.weight).sum();
        assert_eq!(total, 40.0);
    }
}
