//! Minimum-cost assignment (the Hungarian method, shortest augmenting paths,
//! O(n²·m)) with gating: pairs whose cost is not below the gate are never made.

/// Reusable buffers of the assignment.
#[derive(Clone, Debug, Default)]
pub struct Assigner {
    /// Row potentials (1-based, index 0 unused).
    u: Vec<f64>,
    /// Column potentials.
    v: Vec<f64>,
    /// Row matched to each column (0 = none).
    p: Vec<usize>,
    /// Previous column on the augmenting path.
    way: Vec<usize>,
    /// Shortest reduced distance to each column.
    minv: Vec<f64>,
    /// Whether a column is on the current tree.
    used: Vec<bool>,
    /// Cost matrix with gated entries replaced by a large cost, rows × cols.
    cost: Vec<f64>,
}

impl Assigner {
    /// Assigns rows to columns minimising total cost. `cost(r, c)` is the cost
    /// of a pair; pairs with cost ≥ `gate` (or non-finite) are left unassigned.
    /// Writes the column of each row (or None) to `out`.
    pub fn assign(
        &mut self,
        rows: usize,
        cols: usize,
        gate: f64,
        mut cost: impl FnMut(usize, usize) -> f64,
        out: &mut Vec<Option<usize>>,
    ) {
        out.clear();
        out.resize(rows, None);
        if rows == 0 || cols == 0 {
            return;
        }
        // A cost for "not a pair" that no sum of real pairs can beat.
        let big = gate.max(1.0) * (rows + cols + 1) as f64 * 4.0;
        let transpose = rows > cols;
        let (n, m) = if transpose {
            (cols, rows)
        } else {
            (rows, cols)
        };
        self.cost.clear();
        for i in 0..n {
            for j in 0..m {
                let (r, c) = if transpose { (j, i) } else { (i, j) };
                let x = cost(r, c);
                self.cost
                    .push(if x.is_finite() && x < gate { x } else { big });
            }
        }
        self.u.clear();
        self.u.resize(n + 1, 0.0);
        self.v.clear();
        self.v.resize(m + 1, 0.0);
        self.p.clear();
        self.p.resize(m + 1, 0);
        self.way.clear();
        self.way.resize(m + 1, 0);
        for i in 1..=n {
            self.p[0] = i;
            let mut j0 = 0;
            self.minv.clear();
            self.minv.resize(m + 1, f64::INFINITY);
            self.used.clear();
            self.used.resize(m + 1, false);
            loop {
                self.used[j0] = true;
                let i0 = self.p[j0];
                let mut delta = f64::INFINITY;
                let mut j1 = 0;
                for j in 1..=m {
                    if !self.used[j] {
                        let cur = self.cost[(i0 - 1) * m + (j - 1)] - self.u[i0] - self.v[j];
                        if cur < self.minv[j] {
                            self.minv[j] = cur;
                            self.way[j] = j0;
                        }
                        if self.minv[j] < delta {
                            delta = self.minv[j];
                            j1 = j;
                        }
                    }
                }
                if j1 == 0 {
                    break;
                }
                for j in 0..=m {
                    if self.used[j] {
                        self.u[self.p[j]] += delta;
                        self.v[j] -= delta;
                    } else {
                        self.minv[j] -= delta;
                    }
                }
                j0 = j1;
                if self.p[j0] == 0 {
                    break;
                }
            }
            loop {
                let j1 = self.way[j0];
                self.p[j0] = self.p[j1];
                j0 = j1;
                if j0 == 0 {
                    break;
                }
            }
        }
        for j in 1..=m {
            let i = self.p[j];
            if i == 0 || self.cost[(i - 1) * m + (j - 1)] >= big {
                continue;
            }
            let (r, c) = if transpose {
                (j - 1, i - 1)
            } else {
                (i - 1, j - 1)
            };
            out[r] = Some(c);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_the_global_optimum_not_the_greedy_one() {
        // Greedy takes (0,0)=1 then (1,1)=10: total 11; optimal is 2 + 3 = 5.
        let c = [[1.0, 2.0], [3.0, 10.0]];
        let mut out = Vec::new();
        Assigner::default().assign(2, 2, 100.0, |r, k| c[r][k], &mut out);
        assert_eq!(out, vec![Some(1), Some(0)]);
    }

    #[test]
    fn gates_and_rectangular_problems() {
        let c = [[0.1, 5.0, 0.3], [5.0, 5.0, 5.0]];
        let mut out = Vec::new();
        let mut a = Assigner::default();
        a.assign(2, 3, 1.0, |r, k| c[r][k], &mut out);
        assert_eq!(out, vec![Some(0), None]);
        // More rows than columns.
        a.assign(3, 2, 1.0, |r, k| c[k][r], &mut out);
        assert_eq!(out, vec![Some(0), None, None]);
        a.assign(0, 2, 1.0, |_, _| 0.0, &mut out);
        assert!(out.is_empty());
        a.assign(1, 1, 1.0, |_, _| f64::NAN, &mut out);
        assert_eq!(out, vec![None]);
    }
}
