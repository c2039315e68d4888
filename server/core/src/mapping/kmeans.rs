//! The paper's map: k-means over the static points, centroids joined along the surfaces.
//!
//! Seeding is greedy k-means++ (as scikit-learn's `init="k-means++"`: each new
//! centre is the best of `2 + ⌊ln k⌋` D²-sampled candidates) from a fixed
//! `Pcg64` seed. The Lloyd iterations use Hamerly's bounds (one upper bound to
//! the own centre, one lower bound to every other), which give exactly Lloyd's
//! assignments while skipping most distance computations. Points and centres
//! are kept as separate `x`/`y` arrays (SoA) and no buffer is allocated inside
//! the iteration loop. Iterations stop when no centroid moves (no assignment
//! changed), or after [`MAX_ITERATIONS`].

use std::collections::HashMap;

use nalgebra::Point2;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

use super::Segment;

/// Lloyd steps at most (scikit-learn's default `max_iter`).
pub const MAX_ITERATIONS: usize = 300;

/// The outcome of one k-means run.
#[derive(Clone, Debug, PartialEq)]
pub struct KMeansResult {
    /// Cluster centres; at most `k` (fewer when there are fewer finite points).
    pub centroids: Vec<Point2<f64>>,
    /// For each input point, the index of its centroid; `usize::MAX` for non-finite points,
    /// which are ignored.
    pub assignments: Vec<usize>,
    /// Lloyd steps run (assignment + update).
    pub iterations: usize,
    /// Sum of squared distances of the points to their centroids, m².
    pub inertia: f64,
}

impl KMeansResult {
    fn empty(n: usize) -> Self {
        Self {
            centroids: Vec::new(),
            assignments: vec![usize::MAX; n],
            iterations: 0,
            inertia: 0.0,
        }
    }
}

/// The finite points as SoA, and their original indices.
struct Soa {
    xs: Vec<f64>,
    ys: Vec<f64>,
    index: Vec<usize>,
}

fn soa(points: &[Point2<f64>]) -> Soa {
    let mut s = Soa {
        xs: Vec::with_capacity(points.len()),
        ys: Vec::with_capacity(points.len()),
        index: Vec::with_capacity(points.len()),
    };
    for (i, p) in points.iter().enumerate() {
        if p.x.is_finite() && p.y.is_finite() {
            s.xs.push(p.x);
            s.ys.push(p.y);
            s.index.push(i);
        }
    }
    s
}

/// Greedy k-means++ seeds: `k` (clamped to the finite points) centres chosen from the points.
pub fn kmeans_plus_plus(points: &[Point2<f64>], k: usize, seed: u64) -> Vec<Point2<f64>> {
    let s = soa(points);
    let (cx, cy) = seeds(&s.xs, &s.ys, k, seed);
    cx.iter()
        .zip(&cy)
        .map(|(x, y)| Point2::new(*x, *y))
        .collect()
}

fn seeds(xs: &[f64], ys: &[f64], k: usize, seed: u64) -> (Vec<f64>, Vec<f64>) {
    let n = xs.len();
    let k = k.min(n);
    let mut cx = Vec::with_capacity(k);
    let mut cy = Vec::with_capacity(k);
    if k == 0 {
        return (cx, cy);
    }
    let mut rng = Pcg64::seed_from_u64(seed);
    let first = rng.random_range(0..n);
    cx.push(xs[first]);
    cy.push(ys[first]);
    let mut closest: Vec<f64> = xs
        .iter()
        .zip(ys)
        .map(|(x, y)| (x - xs[first]).powi(2) + (y - ys[first]).powi(2))
        .collect();
    let mut potential: f64 = closest.iter().sum();
    let trials = 2 + (k as f64).ln().floor() as usize;
    let mut cumulative = vec![0.0; n];
    let mut candidate_best = vec![0.0; n];
    let mut candidate = vec![0.0; n];
    while cx.len() < k {
        let mut running = 0.0;
        for (c, d) in cumulative.iter_mut().zip(&closest) {
            running += d;
            *c = running;
        }
        let mut best_potential = f64::INFINITY;
        let mut best_index = 0;
        for _ in 0..trials {
            let target = rng.random::<f64>() * running;
            // First point whose cumulative D² reaches the target (never past the end).
            let pick = cumulative.partition_point(|c| *c < target).min(n - 1);
            let (px, py) = (xs[pick], ys[pick]);
            let mut pot = 0.0;
            for ((c, d), (x, y)) in candidate.iter_mut().zip(&closest).zip(xs.iter().zip(ys)) {
                let dd = (x - px) * (x - px) + (y - py) * (y - py);
                *c = if dd < *d { dd } else { *d };
                pot += *c;
            }
            if pot < best_potential {
                best_potential = pot;
                best_index = pick;
                std::mem::swap(&mut candidate, &mut candidate_best);
            }
        }
        cx.push(xs[best_index]);
        cy.push(ys[best_index]);
        std::mem::swap(&mut closest, &mut candidate_best);
        potential = best_potential;
    }
    let _ = potential;
    (cx, cy)
}

/// k-means of the finite points: greedy k-means++ from `seed`, then Lloyd steps
/// until no centroid moves. `k = 0` or no points give an empty result; `k` is
/// clamped to the number of finite points.
pub fn kmeans(points: &[Point2<f64>], k: usize, seed: u64) -> KMeansResult {
    let s = soa(points);
    if k == 0 || s.xs.is_empty() {
        return KMeansResult::empty(points.len());
    }
    let (cx, cy) = seeds(&s.xs, &s.ys, k, seed);
    lloyd(points.len(), &s, cx, cy)
}

/// k-means from given initial centres (non-finite ones are dropped): for
/// comparing the Lloyd phase with another implementation started from the same centres.
pub fn kmeans_from(points: &[Point2<f64>], initial: &[Point2<f64>]) -> KMeansResult {
    let s = soa(points);
    let (cx, cy): (Vec<f64>, Vec<f64>) = initial
        .iter()
        .filter(|c| c.x.is_finite() && c.y.is_finite())
        .map(|c| (c.x, c.y))
        .unzip();
    if cx.is_empty() || s.xs.is_empty() {
        return KMeansResult::empty(points.len());
    }
    lloyd(points.len(), &s, cx, cy)
}

/// Nearest and second-nearest centre of (x, y): (index, distance, second distance).
#[inline]
fn nearest_two(x: f64, y: f64, cx: &[f64], cy: &[f64]) -> (usize, f64, f64) {
    let mut best = f64::INFINITY;
    let mut second = f64::INFINITY;
    let mut index = 0;
    for (j, (a, b)) in cx.iter().zip(cy).enumerate() {
        let d = (x - a) * (x - a) + (y - b) * (y - b);
        if d < best {
            second = best;
            best = d;
            index = j;
        } else if d < second {
            second = d;
        }
    }
    (index, best.sqrt(), second.sqrt())
}

/// Hamerly's exact k-means iterations.
fn lloyd(total: usize, s: &Soa, mut cx: Vec<f64>, mut cy: Vec<f64>) -> KMeansResult {
    let n = s.xs.len();
    let k = cx.len();
    let (xs, ys) = (&s.xs, &s.ys);
    let mut assign = vec![0usize; n];
    let mut upper = vec![0.0f64; n];
    let mut lower = vec![0.0f64; n];
    for i in 0..n {
        let (a, d1, d2) = nearest_two(xs[i], ys[i], &cx, &cy);
        assign[i] = a;
        upper[i] = d1;
        lower[i] = d2;
    }
    let mut sum_x = vec![0.0f64; k];
    let mut sum_y = vec![0.0f64; k];
    let mut count = vec![0usize; k];
    let mut moved = vec![0.0f64; k];
    let mut half_gap = vec![0.0f64; k];
    let mut iterations = 0;
    loop {
        iterations += 1;
        // Update step: centroids from the assignments (recomputed, so equal
        // assignments give bit-equal centroids and the stop test is exact).
        sum_x.fill(0.0);
        sum_y.fill(0.0);
        count.fill(0);
        for i in 0..n {
            let a = assign[i];
            sum_x[a] += xs[i];
            sum_y[a] += ys[i];
            count[a] += 1;
        }
        let mut max_move = 0.0f64;
        let mut max_move_at = 0;
        let mut second_move = 0.0f64;
        for j in 0..k {
            // An empty cluster keeps its centre.
            let (nx, ny) = if count[j] > 0 {
                (sum_x[j] / count[j] as f64, sum_y[j] / count[j] as f64)
            } else {
                (cx[j], cy[j])
            };
            let m = ((nx - cx[j]).powi(2) + (ny - cy[j]).powi(2)).sqrt();
            moved[j] = m;
            cx[j] = nx;
            cy[j] = ny;
            if m > max_move {
                second_move = max_move;
                max_move = m;
                max_move_at = j;
            } else if m > second_move {
                second_move = m;
            }
        }
        if max_move == 0.0 || iterations >= MAX_ITERATIONS {
            break;
        }
        // Half the distance from each centre to its nearest other centre.
        for j in 0..k {
            let mut best = f64::INFINITY;
            for l in 0..k {
                if l != j {
                    let d = (cx[j] - cx[l]).powi(2) + (cy[j] - cy[l]).powi(2);
                    if d < best {
                        best = d;
                    }
                }
            }
            half_gap[j] = 0.5 * best.sqrt();
        }
        // Assignment step with Hamerly's bounds.
        for i in 0..n {
            let a = assign[i];
            upper[i] += moved[a];
            lower[i] -= if a == max_move_at {
                second_move
            } else {
                max_move
            };
            let bound = half_gap[a].max(lower[i]);
            if upper[i] <= bound {
                continue;
            }
            upper[i] = ((xs[i] - cx[a]).powi(2) + (ys[i] - cy[a]).powi(2)).sqrt();
            if upper[i] <= bound {
                continue;
            }
            let (na, d1, d2) = nearest_two(xs[i], ys[i], &cx, &cy);
            assign[i] = na;
            upper[i] = d1;
            lower[i] = d2;
        }
    }
    let mut inertia = 0.0;
    let mut assignments = vec![usize::MAX; total];
    for i in 0..n {
        let a = assign[i];
        inertia += (xs[i] - cx[a]).powi(2) + (ys[i] - cy[a]).powi(2);
        assignments[s.index[i]] = a;
    }
    KMeansResult {
        centroids: cx
            .iter()
            .zip(&cy)
            .map(|(x, y)| Point2::new(*x, *y))
            .collect(),
        assignments,
        iterations,
        inertia,
    }
}

/// Cell size of the point grid used to test joins against the data, metres.
const JOIN_GRID_M: f64 = 0.1;

/// The paper's line map: k-means centroids joined in order along the surfaces.
///
/// Two centroids are neighbours along a surface when some points have them as
/// their two nearest centroids (their Voronoi cells touch inside the data).
/// Joins are taken strongest first (most such points), each centroid joining at
/// most two others so the joins form polylines, and a join is kept only when the
/// data follows it: every point sampled along it is within
/// `max(0.15 m, 0.55 × its length)` of a data point, which lets a join cut a
/// right-angle corner but not jump across an empty room. `support` is the
/// number of points whose two nearest centroids are the join's ends.
pub fn kmeans_map(points: &[Point2<f64>], k: usize, seed: u64) -> Vec<Segment> {
    let result = kmeans(points, k, seed);
    let centroids = &result.centroids;
    if centroids.len() < 2 {
        return Vec::new();
    }
    let cx: Vec<f64> = centroids.iter().map(|c| c.x).collect();
    let cy: Vec<f64> = centroids.iter().map(|c| c.y).collect();
    let mut pair_counts: HashMap<(usize, usize), usize> = HashMap::new();
    let mut grid: HashMap<(i64, i64), Vec<Point2<f64>>> = HashMap::new();
    for (p, a) in points.iter().zip(&result.assignments) {
        if *a == usize::MAX {
            continue;
        }
        let mut second = usize::MAX;
        let mut second_d = f64::INFINITY;
        for (j, (x, y)) in cx.iter().zip(&cy).enumerate() {
            if j != *a {
                let d = (p.x - x).powi(2) + (p.y - y).powi(2);
                if d < second_d {
                    second_d = d;
                    second = j;
                }
            }
        }
        let key = (*a.min(&second), *a.max(&second));
        *pair_counts.entry(key).or_insert(0) += 1;
        grid.entry(grid_key(p)).or_default().push(*p);
    }
    let mut pairs: Vec<((usize, usize), usize)> = pair_counts.into_iter().collect();
    pairs.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
    let mut degree = vec![0u8; centroids.len()];
    let mut segments = Vec::new();
    for ((a, b), support) in pairs {
        if degree[a] >= 2 || degree[b] >= 2 {
            continue;
        }
        let (pa, pb) = (centroids[a], centroids[b]);
        let length = (pb - pa).norm();
        let tolerance = (0.55 * length).max(0.15);
        if !follows_data(&grid, pa, pb, tolerance) {
            continue;
        }
        degree[a] += 1;
        degree[b] += 1;
        segments.push(Segment {
            x1: pa.x,
            y1: pa.y,
            x2: pb.x,
            y2: pb.y,
            support: support as f64,
        });
    }
    segments
}

fn grid_key(p: &Point2<f64>) -> (i64, i64) {
    (
        (p.x / JOIN_GRID_M).floor() as i64,
        (p.y / JOIN_GRID_M).floor() as i64,
    )
}

/// Whether every sample along `a`–`b` has a data point within `tolerance`.
fn follows_data(
    grid: &HashMap<(i64, i64), Vec<Point2<f64>>>,
    a: Point2<f64>,
    b: Point2<f64>,
    tolerance: f64,
) -> bool {
    let length = (b - a).norm();
    let steps = ((length / JOIN_GRID_M).ceil() as usize).clamp(1, 10_000);
    let reach = (tolerance / JOIN_GRID_M).ceil() as i64;
    (0..=steps).all(|s| {
        let q = a + (b - a) * (s as f64 / steps as f64);
        let (gx, gy) = grid_key(&q);
        (gx - reach..=gx + reach).any(|ix| {
            (gy - reach..=gy + reach).any(|iy| {
                grid.get(&(ix, iy))
                    .is_some_and(|cell| cell.iter().any(|p| (p - q).norm() <= tolerance))
            })
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Points every `step` metres along the sides of an axis-aligned rectangle.
    fn rectangle(w: f64, h: f64, step: f64) -> Vec<Point2<f64>> {
        let mut pts = Vec::new();
        let nx = (w / step) as usize;
        let ny = (h / step) as usize;
        for i in 0..nx {
            let x = i as f64 * step;
            pts.push(Point2::new(x, 0.0));
            pts.push(Point2::new(x + step, h));
        }
        for i in 0..ny {
            let y = i as f64 * step;
            pts.push(Point2::new(w, y));
            pts.push(Point2::new(0.0, y + step));
        }
        pts
    }

    /// Plain Lloyd's algorithm with the same stop rule, to check the bounds.
    fn naive(points: &[Point2<f64>], init: &[Point2<f64>]) -> Vec<usize> {
        let mut c = init.to_vec();
        let mut assign = vec![0; points.len()];
        for _ in 0..MAX_ITERATIONS {
            for (i, p) in points.iter().enumerate() {
                let mut best = f64::INFINITY;
                for (j, q) in c.iter().enumerate() {
                    let d = (p - q).norm_squared();
                    if d < best {
                        best = d;
                        assign[i] = j;
                    }
                }
            }
            let mut sums = vec![(0.0, 0.0, 0usize); c.len()];
            for (p, a) in points.iter().zip(&assign) {
                sums[*a].0 += p.x;
                sums[*a].1 += p.y;
                sums[*a].2 += 1;
            }
            let next: Vec<_> = sums
                .iter()
                .zip(&c)
                .map(|(s, old)| {
                    if s.2 > 0 {
                        Point2::new(s.0 / s.2 as f64, s.1 / s.2 as f64)
                    } else {
                        *old
                    }
                })
                .collect();
            if next == c {
                break;
            }
            c = next;
        }
        assign
    }

    #[test]
    fn hamerly_gives_lloyds_assignments() {
        let mut rng = Pcg64::seed_from_u64(7);
        let points: Vec<_> = (0..3000)
            .map(|_| Point2::new(rng.random::<f64>() * 10.0, rng.random::<f64>() * 4.0))
            .collect();
        for k in [1, 2, 7, 40] {
            let init = kmeans_plus_plus(&points, k, 3);
            let fast = kmeans_from(&points, &init);
            assert_eq!(fast.assignments, naive(&points, &init), "k = {k}");
            assert!(fast.iterations >= 1);
        }
    }

    #[test]
    fn deterministic_and_separates_clusters() {
        let mut pts = Vec::new();
        for (cx, cy) in [(0.0, 0.0), (5.0, 0.0), (0.0, 5.0)] {
            for i in 0..50 {
                let a = i as f64 * 0.37;
                pts.push(Point2::new(cx + 0.1 * a.cos(), cy + 0.1 * a.sin()));
            }
        }
        let r1 = kmeans(&pts, 3, 11);
        let r2 = kmeans(&pts, 3, 11);
        assert_eq!(r1, r2);
        for c in 0..3 {
            let ids: std::collections::HashSet<_> =
                r1.assignments[c * 50..(c + 1) * 50].iter().collect();
            assert_eq!(ids.len(), 1, "cluster {c} split");
        }
        assert!(r1.inertia < 150.0 * 0.011);
    }

    #[test]
    fn degenerate_inputs_do_not_panic() {
        assert!(kmeans(&[], 5, 0).centroids.is_empty());
        let p = vec![Point2::new(1.0, 1.0); 10];
        assert!(kmeans(&p, 0, 0).centroids.is_empty());
        let r = kmeans(&p, 20, 0);
        assert_eq!(r.centroids.len(), 10);
        assert_eq!(r.centroids[0], Point2::new(1.0, 1.0));
        let mixed = vec![
            Point2::new(f64::NAN, 0.0),
            Point2::new(0.0, 0.0),
            Point2::new(f64::INFINITY, 1.0),
            Point2::new(2.0, 0.0),
        ];
        let r = kmeans(&mixed, 5, 0);
        assert_eq!(r.centroids.len(), 2);
        assert_eq!(r.assignments[0], usize::MAX);
        assert_ne!(r.assignments[1], r.assignments[3]);
        assert!(kmeans_map(&mixed, 5, 0).len() <= 1);
        assert!(kmeans_map(&[], 3, 0).is_empty());
        assert!(kmeans_map(&p, 0, 0).is_empty());
    }

    #[test]
    fn kmeans_map_joins_centroids_around_a_room() {
        let pts = rectangle(6.0, 4.0, 0.02);
        let segs = kmeans_map(&pts, 30, 1);
        // 30 centroids around a closed loop: close to 30 joins, none crossing the room.
        assert!(segs.len() >= 26 && segs.len() <= 30, "{}", segs.len());
        for s in &segs {
            let mid = Point2::new(0.5 * (s.x1 + s.x2), 0.5 * (s.y1 + s.y2));
            let to_wall = mid.x.min(6.0 - mid.x).min(mid.y).min(4.0 - mid.y);
            assert!(to_wall < 0.3, "join across the room: {s:?}");
        }
        let total: f64 = segs
            .iter()
            .map(|s| ((s.x2 - s.x1).powi(2) + (s.y2 - s.y1).powi(2)).sqrt())
            .sum();
        assert!(total > 0.85 * 20.0, "total {total}");
    }
}
