//! Segmentation of representatives into person candidates.
//!
//! Tracked people claim the representatives nearest to their predicted centre
//! (within the claim radius; a representative already claimed, see
//! [`super::ClusterPoint::track`], keeps its claim), so two people walking side by side or passing
//! face to face, whose outlines nearly touch, stay two candidates. What no
//! track claims is grouped by single linkage (gap below `gap_m`); a group that
//! touches a claimed one joins it (an arm reaching out), the rest are new
//! candidates. A candidate longer than one person (`split_m` along its main
//! axis; two people entering side by side) is split in two where the split
//! leaves the least spread, repeatedly; a claimed candidate's track keeps the
//! part nearest to it.

use super::Representative;

/// One person candidate: its representatives are `members[start..end]`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Segment {
    /// Index of the predicted track that claimed it, if any.
    pub track: Option<usize>,
    /// First member in the members list.
    pub start: usize,
    /// One past the last member.
    pub end: usize,
    /// Total weight (foreground points) of its representatives.
    pub weight: f64,
}

/// Reusable buffers of the segmentation.
#[derive(Clone, Debug, Default)]
pub struct Segmenter {
    /// Group label per representative (track index, or tracks + linkage root).
    label: Vec<usize>,
    /// Union-find parents of the unclaimed representatives.
    parent: Vec<usize>,
    /// Representative indices sorted by label.
    order: Vec<(usize, usize)>,
}

fn find(parent: &mut [usize], mut i: usize) -> usize {
    while parent[i] != i {
        parent[i] = parent[parent[i]];
        i = parent[i];
    }
    i
}

impl Segmenter {
    /// Splits `reps` into candidates. `tracks` are predicted centres (x, y).
    /// Writes representative indices to `members` and the candidates to `out`,
    /// claimed ones first in track order, then new ones; drops candidates
    /// lighter than `min_weight` points.
    #[allow(clippy::too_many_arguments)]
    pub fn segment(
        &mut self,
        reps: &[Representative],
        tracks: &[(f64, f64)],
        claim_radius_m: f64,
        gap_m: f64,
        min_weight: f64,
        split_m: f64,
        members: &mut Vec<usize>,
        out: &mut Vec<Segment>,
    ) {
        members.clear();
        out.clear();
        let n = reps.len();
        let unclaimed = usize::MAX;
        self.label.clear();
        let claim2 = claim_radius_m * claim_radius_m;
        for r in reps {
            if let Some(k) = r.track.filter(|&k| k < tracks.len()) {
                self.label.push(k);
                continue;
            }
            let mut best = (unclaimed, claim2);
            for (k, t) in tracks.iter().enumerate() {
                let d2 = (r.x - t.0).powi(2) + (r.y - t.1).powi(2);
                if d2 < best.1 {
                    best = (k, d2);
                }
            }
            self.label.push(best.0);
        }
        // Single linkage of the unclaimed representatives.
        self.parent.clear();
        self.parent.extend(0..n);
        let gap2 = gap_m * gap_m;
        for i in 0..n {
            if self.label[i] != unclaimed {
                continue;
            }
            for j in (i + 1)..n {
                if self.label[j] != unclaimed {
                    continue;
                }
                let d2 = (reps[i].x - reps[j].x).powi(2) + (reps[i].y - reps[j].y).powi(2);
                if d2 < gap2 {
                    let (a, b) = (find(&mut self.parent, i), find(&mut self.parent, j));
                    if a != b {
                        self.parent[a.max(b)] = a.min(b);
                    }
                }
            }
        }
        // An unclaimed group touching a claimed representative joins that track.
        let track_count = tracks.len();
        let mut joined: Vec<(usize, usize)> = Vec::new();
        for i in 0..n {
            if self.label[i] != unclaimed {
                continue;
            }
            for j in 0..n {
                let k = self.label[j];
                if k == unclaimed || k >= track_count {
                    continue;
                }
                let d2 = (reps[i].x - reps[j].x).powi(2) + (reps[i].y - reps[j].y).powi(2);
                if d2 < gap2 {
                    let root = find(&mut self.parent, i);
                    if !joined.iter().any(|(r, _)| *r == root) {
                        joined.push((root, k));
                    }
                    break;
                }
            }
        }
        for i in 0..n {
            if self.label[i] == unclaimed {
                let root = find(&mut self.parent, i);
                self.label[i] = match joined.iter().find(|(r, _)| *r == root) {
                    Some((_, k)) => *k,
                    None => track_count + root,
                };
            }
        }
        self.order.clear();
        self.order
            .extend(self.label.iter().enumerate().map(|(i, &l)| (l, i)));
        self.order.sort_unstable();
        let mut start = 0;
        while start < self.order.len() {
            let label = self.order[start].0;
            let mut end = start;
            let mut weight = 0.0;
            let first_member = members.len();
            while end < self.order.len() && self.order[end].0 == label {
                let i = self.order[end].1;
                members.push(i);
                weight += reps[i].weight;
                end += 1;
            }
            if weight >= min_weight {
                out.push(Segment {
                    track: (label < track_count).then_some(label),
                    start: first_member,
                    end: members.len(),
                    weight,
                });
            } else {
                members.truncate(first_member);
            }
            start = end;
        }
        // Split candidates longer than one person (a few rounds at most).
        let mut k = 0;
        let mut splits = 0;
        while k < out.len() && splits < 16 {
            match split(reps, members, &out[k], split_m) {
                Some(mid) => {
                    splits += 1;
                    let s = out[k];
                    let weight_of = |a: usize, b: usize| -> f64 {
                        members[a..b].iter().map(|&i| reps[i].weight).sum()
                    };
                    let mut first = Segment {
                        track: None,
                        start: s.start,
                        end: mid,
                        weight: weight_of(s.start, mid),
                    };
                    let mut second = Segment {
                        track: None,
                        start: mid,
                        end: s.end,
                        weight: weight_of(mid, s.end),
                    };
                    if let Some(t) = s.track.and_then(|t| tracks.get(t).map(|c| (t, c))) {
                        let d = |seg: &Segment| {
                            let (sx, sy) = centroid(reps, &members[seg.start..seg.end]);
                            (sx - t.1.0).powi(2) + (sy - t.1.1).powi(2)
                        };
                        if d(&first) <= d(&second) {
                            first.track = Some(t.0);
                        } else {
                            second.track = Some(t.0);
                        }
                    }
                    out[k] = first;
                    out.push(second);
                }
                None => k += 1,
            }
        }
        out.retain(|s| s.weight >= min_weight);
    }
}

fn centroid(reps: &[Representative], members: &[usize]) -> (f64, f64) {
    let (mut x, mut y, mut w) = (0.0, 0.0, 0.0);
    for &i in members {
        x += reps[i].x * reps[i].weight;
        y += reps[i].y * reps[i].weight;
        w += reps[i].weight;
    }
    if w > 0.0 { (x / w, y / w) } else { (0.0, 0.0) }
}

/// If the segment is longer than `split_m` along its main axis, sorts its
/// members along that axis and returns where to cut (least total spread).
fn split(
    reps: &[Representative],
    members: &mut [usize],
    seg: &Segment,
    split_m: f64,
) -> Option<usize> {
    let slice = members.get_mut(seg.start..seg.end)?;
    if slice.len() < 4 {
        return None;
    }
    let (cx, cy) = centroid(reps, slice);
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for &i in slice.iter() {
        let (dx, dy) = (reps[i].x - cx, reps[i].y - cy);
        sxx += dx * dx;
        sxy += dx * dy;
        syy += dy * dy;
    }
    let angle = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    let (ax, ay) = (angle.cos(), angle.sin());
    let project = |i: usize| (reps[i].x - cx) * ax + (reps[i].y - cy) * ay;
    slice.sort_by(|&a, &b| project(a).total_cmp(&project(b)).then(a.cmp(&b)));
    let first = project(*slice.first()?);
    let last = project(*slice.last()?);
    let long = last - first > split_m;
    if !long {
        return None;
    }
    // Cut minimising the summed squared spread of the two halves (1-D 2-means).
    let n = slice.len();
    let (mut best, mut best_cost) = (None, f64::INFINITY);
    for cut in 2..=n.saturating_sub(2) {
        let cost = |part: &[usize]| {
            let m = part.iter().map(|&i| project(i)).sum::<f64>() / part.len() as f64;
            part.iter().map(|&i| (project(i) - m).powi(2)).sum::<f64>()
        };
        let c = cost(&slice[..cut]) + cost(&slice[cut..]);
        if c < best_cost {
            best_cost = c;
            best = Some(cut);
        }
    }
    // Both parts must look like people, not an arm or a stray cell.
    let best = best?;
    let weight = |part: &[usize]| part.iter().map(|&i| reps[i].weight).sum::<f64>();
    let (a, b) = (weight(&slice[..best]), weight(&slice[best..]));
    (a.min(b) >= 0.25 * (a + b)).then_some(seg.start + best)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rep(x: f64, y: f64) -> Representative {
        Representative {
            x,
            y,
            weight: 2.0,
            ray_x: 1.0,
            ray_y: 0.0,
            sensors: 1,
            track: None,
        }
    }

    /// Two torso outlines (radius 0.2 m) whose centres are `d` apart along x.
    fn two_people(d: f64) -> Vec<Representative> {
        let mut reps = Vec::new();
        for k in 0..8 {
            let a = k as f64 * std::f64::consts::TAU / 8.0;
            reps.push(rep(0.2 * a.cos(), 0.2 * a.sin()));
            reps.push(rep(d + 0.2 * a.cos(), 0.2 * a.sin()));
        }
        reps
    }

    #[test]
    fn tracks_keep_people_walking_side_by_side_apart() {
        let reps = two_people(0.5);
        let (mut members, mut out) = (Vec::new(), Vec::new());
        let mut segmenter = Segmenter::default();
        // Without tracks (and no splitting) the outlines 0.1 m apart merge.
        segmenter.segment(&reps, &[], 0.45, 0.2, 3.0, 10.0, &mut members, &mut out);
        assert_eq!(out.len(), 1);
        segmenter.segment(
            &reps,
            &[(0.0, 0.0), (0.5, 0.0)],
            0.45,
            0.2,
            3.0,
            0.85,
            &mut members,
            &mut out,
        );
        assert_eq!(out.len(), 2);
        for s in &out {
            let k = s.track.unwrap();
            for &i in &members[s.start..s.end] {
                assert!((reps[i].x - k as f64 * 0.5).abs() <= 0.2 + 1e-9);
            }
        }
    }

    #[test]
    fn people_entering_side_by_side_are_split() {
        let reps = two_people(0.5);
        let (mut members, mut out) = (Vec::new(), Vec::new());
        let mut segmenter = Segmenter::default();
        segmenter.segment(&reps, &[], 0.45, 0.2, 3.0, 0.85, &mut members, &mut out);
        assert_eq!(out.len(), 2);
        for s in &out {
            let xs: Vec<f64> = members[s.start..s.end].iter().map(|&i| reps[i].x).collect();
            let all_left = xs.iter().all(|x| *x <= 0.2 + 1e-9);
            let all_right = xs.iter().all(|x| *x >= 0.3 - 1e-9);
            assert!(all_left || all_right, "{xs:?}");
        }
    }

    #[test]
    fn unclaimed_groups_become_new_candidates_and_small_ones_are_dropped() {
        let mut reps = two_people(2.0);
        reps.push(rep(5.0, 5.0));
        let (mut members, mut out) = (Vec::new(), Vec::new());
        let mut segmenter = Segmenter::default();
        segmenter.segment(
            &reps,
            &[(0.0, 0.0)],
            0.45,
            0.2,
            3.0,
            0.85,
            &mut members,
            &mut out,
        );
        assert_eq!(out.len(), 2);
        assert_eq!(out[0].track, Some(0));
        assert_eq!(out[1].track, None);
        assert_eq!(out[1].end - out[1].start, 8);
    }

    #[test]
    fn an_arm_beyond_the_claim_radius_joins_its_person() {
        let mut reps = two_people(3.0);
        reps.push(rep(0.38, 0.0));
        reps.push(rep(0.5, 0.0));
        let (mut members, mut out) = (Vec::new(), Vec::new());
        let mut segmenter = Segmenter::default();
        segmenter.segment(
            &reps,
            &[(0.0, 0.0)],
            0.45,
            0.2,
            3.0,
            0.85,
            &mut members,
            &mut out,
        );
        assert_eq!(out.len(), 2);
        assert_eq!(out[0].end - out[0].start, 10);
    }
}
