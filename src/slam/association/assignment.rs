//! The minimum-cost one-to-one assignment of sightings to landmarks, per connected component
//! of the gate graph (Hungarian algorithm).

use super::{assignment_cost, Budget};

/// Minimum-cost assignment of `m` sightings to targets over gated `(sighting, target, cost)`
/// triples, each sighting to at most one target and each target to at most one sighting.
/// Leaving a sighting unassigned costs more than any pair, so the assignment first maximises
/// the number of pairs, then minimises their total cost.
///
/// Solved per connected component of the gate graph, in the order of their first sightings,
/// each as long as `budget` pays for it; returns each sighting's target and whether it was
/// left undecided (its component too large for what was left).
pub(crate) fn optimal_assignment(
    m: usize,
    pairs: &[(usize, usize, f64)],
    gate: f64,
    budget: &mut Budget,
) -> (Vec<Option<usize>>, Vec<bool>) {
    let mut chosen = vec![None; m];
    let mut undecided = vec![false; m];
    let Some(top) = pairs.iter().map(|p| p.1).max() else {
        return (chosen, undecided);
    };
    let max_cost = pairs.iter().map(|p| p.2.abs()).fold(0.0f64, f64::max);
    let skip = gate + max_cost + 1.0;
    // Components: sightings are nodes 0..m, target `t` is node m + t.
    let mut uf = UnionFind::new(m + top + 1);
    for &(i, t, _) in pairs {
        uf.union(i, m + t);
    }
    // Components numbered in the order of their first sighting.
    let mut component_of_root = vec![usize::MAX; m + top + 1];
    let mut components: Vec<Vec<(usize, usize, f64)>> = Vec::new();
    let mut first_row = vec![usize::MAX; m + top + 1];
    for &(i, _, _) in pairs {
        let root = uf.find(i);
        first_row[root] = first_row[root].min(i);
    }
    let mut roots: Vec<usize> = (0..first_row.len())
        .filter(|&x| first_row[x] != usize::MAX)
        .collect();
    roots.sort_by_key(|&root| first_row[root]);
    for root in roots {
        component_of_root[root] = components.len();
        components.push(Vec::new());
    }
    for &(i, t, c) in pairs {
        components[component_of_root[uf.find(i)]].push((i, t, c));
    }
    let mut row_seen = vec![false; m];
    let mut target_seen = vec![false; top + 1];
    for comp in components {
        // Its size, counted before anything is sorted or allocated for it.
        let (mut n, mut k) = (0, 0);
        for &(i, t, _) in &comp {
            n += usize::from(!std::mem::replace(&mut row_seen[i], true));
            k += usize::from(!std::mem::replace(&mut target_seen[t], true));
        }
        if !budget.spend(assignment_cost(n, k)) {
            for &(i, _, _) in &comp {
                undecided[i] = true;
            }
            continue;
        }
        let mut rows: Vec<usize> = comp.iter().map(|p| p.0).collect();
        rows.sort_unstable();
        rows.dedup();
        let mut tgts: Vec<usize> = comp.iter().map(|p| p.1).collect();
        tgts.sort_unstable();
        tgts.dedup();
        let local: Vec<(usize, usize, f64)> = comp
            .iter()
            .map(|&(i, t, c)| {
                let r = rows.binary_search(&i).expect("row listed");
                (r, t, c)
            })
            .collect();
        for (r, t) in assign(rows.len(), &tgts, &local, skip)
            .into_iter()
            .enumerate()
        {
            chosen[rows[r]] = t;
        }
    }
    (chosen, undecided)
}

/// [`optimal_assignment`] of one component: `m` rows, its sorted `targets`, leaving a row
/// unassigned at cost `skip`.
pub(super) fn assign(
    m: usize,
    targets: &[usize],
    pairs: &[(usize, usize, f64)],
    skip: f64,
) -> Vec<Option<usize>> {
    let k = targets.len();
    let big = 1e12;
    // m rows × (k + m) columns: targets, then one private "unassigned" column per sighting.
    let cols = k + m;
    let mut cost = vec![big; m * cols];
    for &(i, t, c) in pairs {
        let j = targets.binary_search(&t).expect("target listed");
        cost[i * cols + j] = c;
    }
    for i in 0..m {
        cost[i * cols + k + i] = skip;
    }
    let assign = hungarian(m, cols, &cost);
    assign
        .into_iter()
        .enumerate()
        .map(|(i, j)| (j < k && cost[i * cols + j] < big).then(|| targets[j]))
        .collect()
}

/// Disjoint sets with path halving and union by size.
pub(super) struct UnionFind {
    pub(super) parent: Vec<usize>,
    pub(super) size: Vec<usize>,
}

impl UnionFind {
    fn new(n: usize) -> Self {
        UnionFind {
            parent: (0..n).collect(),
            size: vec![1; n],
        }
    }

    fn find(&mut self, mut x: usize) -> usize {
        while self.parent[x] != x {
            self.parent[x] = self.parent[self.parent[x]];
            x = self.parent[x];
        }
        x
    }

    fn union(&mut self, a: usize, b: usize) {
        let (mut a, mut b) = (self.find(a), self.find(b));
        if a == b {
            return;
        }
        if self.size[a] < self.size[b] {
            std::mem::swap(&mut a, &mut b);
        }
        self.parent[b] = a;
        self.size[a] += self.size[b];
    }
}

/// Kuhn–Munkres for an `n × m` cost matrix (row-major) with `n ≤ m`: returns each row's
/// column, minimising the total cost. O(n²·m).
pub(super) fn hungarian(n: usize, m: usize, a: &[f64]) -> Vec<usize> {
    let inf = f64::INFINITY;
    let mut u = vec![0.0; n + 1];
    let mut v = vec![0.0; m + 1];
    let mut p = vec![0usize; m + 1];
    let mut way = vec![0usize; m + 1];
    for i in 1..=n {
        p[0] = i;
        let mut j0 = 0;
        let mut minv = vec![inf; m + 1];
        let mut used = vec![false; m + 1];
        loop {
            used[j0] = true;
            let i0 = p[j0];
            let mut delta = inf;
            let mut j1 = 0;
            for j in 1..=m {
                if !used[j] {
                    let cur = a[(i0 - 1) * m + (j - 1)] - u[i0] - v[j];
                    if cur < minv[j] {
                        minv[j] = cur;
                        way[j] = j0;
                    }
                    if minv[j] < delta {
                        delta = minv[j];
                        j1 = j;
                    }
                }
            }
            for j in 0..=m {
                if used[j] {
                    u[p[j]] += delta;
                    v[j] -= delta;
                } else {
                    minv[j] -= delta;
                }
            }
            j0 = j1;
            if p[j0] == 0 {
                break;
            }
        }
        loop {
            let j1 = way[j0];
            p[j0] = p[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut ans = vec![0; n];
    for j in 1..=m {
        if p[j] != 0 {
            ans[p[j] - 1] = j - 1;
        }
    }
    ans
}
