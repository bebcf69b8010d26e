//! Data association for sightings without a landmark name (Thrun §10.3; Neira & Tardós 2001).
//!
//! **Candidates.** Only landmarks whose mean could be in the sensor's range and field of view
//! (with a margin for their uncertainty) are considered. For each candidate `j` and sighting
//! `i` the innovation covariance needs only the 5×5 block of P over the robot and `j`:
//! `S_ij = H P[C,C] Hᵀ + Q`, O(1), so the whole association is O(N) plus the pair work, far
//! below the O(n²) update it precedes.
//!
//! **Nearest (maximum likelihood) with mutual exclusion.** Pairs with Mahalanobis distance
//! `d²_ij = νᵀ S⁻¹ ν` inside the match gate are candidates; the scan's assignment minimises the
//! total negative log-likelihood `Σ d²_ij + ln det S_ij` jointly (Hungarian algorithm), each
//! sighting taking at most one landmark and each landmark at most one sighting. A sighting left
//! unassigned starts a new landmark when it lies beyond the new-landmark gate of every landmark,
//! and is dropped as ambiguous otherwise.
//!
//! **JCBB.** Branch and bound over the sightings: each is paired with an individually compatible
//! landmark or left unpaired; a hypothesis survives only while its *joint* innovation
//! `νᵀ C⁻¹ ν` (C the full stacked innovation covariance, with every landmark-landmark and
//! robot-landmark cross term) passes `χ²(match_gate, 2·pairs)`. The hypothesis with the most
//! pairings wins, ties broken by the smaller joint distance.

use nalgebra::{DMatrix, DVector, Matrix2, Matrix2x3, Vector2};

use super::chi2;
use super::config::{AssociationMode, SignatureMode};
use super::filter::{EkfSlam, SightingOutcome};
use super::geometry::wrap_angle;
use super::landmarks;
use super::measurement::Observation;

/// The association of one unnamed sighting.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Assignment {
    /// Update landmark `slot` with sighting `obs`.
    Match { obs: usize, slot: usize },
    /// Sighting `obs` is settled without an update of the state (provisional, created later,
    /// ambiguous).
    Outcome {
        obs: usize,
        outcome: SightingOutcome,
    },
}

/// Largest number of JCBB nodes explored per scan before the best found so far is taken.
const JCBB_NODE_LIMIT: usize = 50_000;

/// One gated (sighting, landmark) pair.
#[derive(Debug, Clone, Copy)]
struct Pair {
    /// Index into the unnamed list.
    i: usize,
    /// Landmark slot.
    slot: usize,
    /// Mahalanobis distance.
    d2: f64,
    /// Negative log-likelihood used for the assignment.
    cost: f64,
}

/// Compact measurement model of one candidate: innovation and Jacobians at the current mean.
struct Candidate {
    slot: usize,
    z: Vector2<f64>,
    h_r: Matrix2x3<f64>,
    h_m: Matrix2<f64>,
}

/// Associates robot `r`'s unnamed sightings `unnamed` (indices into `obs`) at its pose.
pub(crate) fn associate(
    f: &mut EkfSlam,
    r: usize,
    obs: &[Observation],
    unnamed: &[usize],
) -> Vec<Assignment> {
    let cands = candidates(f, r);
    let dz = 2;
    let match_t = chi2::quantile(f.config().association.match_gate, dz);
    let new_t = chi2::quantile(f.config().association.new_landmark_gate, dz);
    let label_mode = f.config().signature == SignatureMode::Label;
    // Individual distances for every (sighting, candidate); `near` keeps those inside the
    // new-landmark gate for the decision on sightings left unassigned.
    let mut near: Vec<(usize, usize, f64)> = Vec::new();
    let mut pairs = Vec::new();
    for (i, &oi) in unnamed.iter().enumerate() {
        let o = &obs[oi];
        for c in &cands {
            if label_mode {
                if let (Some(a), Some(b)) = (f.landmarks()[c.slot].label, o.signature) {
                    if a != b {
                        continue;
                    }
                }
            }
            let (d2, logdet) = distance(f, r, c.slot, o);
            if d2 <= new_t {
                near.push((i, c.slot, d2));
            }
            if d2 <= match_t {
                pairs.push(Pair {
                    i,
                    slot: c.slot,
                    d2,
                    cost: d2 + logdet,
                });
            }
        }
    }
    let chosen: Vec<Option<usize>> = match f.config().association.mode {
        AssociationMode::Jcbb => jcbb(f, r, obs, unnamed, &pairs, &cands),
        _ => {
            let triples: Vec<(usize, usize, f64)> =
                pairs.iter().map(|p| (p.i, p.slot, p.cost)).collect();
            optimal_assignment(unnamed.len(), &triples, match_t)
        }
    };
    // A sighting left unassigned is new only if no landmark that is still free this scan lies
    // inside its new-landmark gate: a landmark another sighting took (mutual exclusion) cannot
    // be what this one saw, so it must not make this one "ambiguous".
    let taken: std::collections::HashSet<usize> = chosen.iter().flatten().copied().collect();
    let mut out = Vec::with_capacity(unnamed.len());
    let mut fresh = Vec::new();
    for (i, &oi) in unnamed.iter().enumerate() {
        if let Some(slot) = chosen[i] {
            out.push(Assignment::Match { obs: oi, slot });
            continue;
        }
        let closest_free = near
            .iter()
            .filter(|&&(j, slot, _)| j == i && !taken.contains(&slot))
            .map(|&(_, _, d2)| d2)
            .fold(f64::INFINITY, f64::min);
        if closest_free.is_infinite() {
            fresh.push(oi);
        } else {
            out.push(Assignment::Outcome {
                obs: oi,
                outcome: SightingOutcome {
                    status: super::filter::SightingStatus::Ambiguous,
                    landmark: None,
                    nis: Some(closest_free),
                    reason: None,
                },
            });
        }
    }
    // New features go through the provisional list (which may confirm them into the state).
    out.extend(landmarks::new_features(f, r, obs, &fresh));
    out
}

/// Landmarks that could be in view: predicted range and bearing within the sensor's region,
/// widened by three standard deviations of the landmark's and the robot's position.
fn candidates(f: &EkfSlam, r: usize) -> Vec<Candidate> {
    let model = *f.robot_model(r);
    let region = model.region;
    let pose = f.robot_pose(r);
    let pcov = f.robot_covariance(r);
    let robot_sd = (pcov[(0, 0)] + pcov[(1, 1)]).max(0.0).sqrt();
    let half_fov = region.fov / 2.0;
    let mut out = Vec::new();
    for slot in 0..f.landmarks().len() {
        let m = f.landmark_position(slot);
        let Some(pred) = model.sensor.predict(&pose, &m) else {
            continue;
        };
        let lc = f.landmark_covariance(slot);
        let sd = (lc[(0, 0)] + lc[(1, 1)]).max(0.0).sqrt() + robot_sd;
        let margin = 3.0 * sd + 3.0 * model.sensor.range_std_at(pred.z[0]);
        if pred.z[0] > region.max_range + margin {
            continue;
        }
        if half_fov < std::f64::consts::PI {
            let ang_margin = (margin / pred.z[0].max(1e-3)).min(std::f64::consts::PI)
                + 3.0 * model.sensor.bearing_std
                + 3.0 * pcov[(2, 2)].max(0.0).sqrt();
            if pred.z[1].abs() > half_fov + ang_margin {
                continue;
            }
        }
        out.push(Candidate {
            slot,
            z: pred.z,
            h_r: pred.h_robot,
            h_m: pred.h_landmark,
        });
    }
    out
}

/// Innovation of a sighting against a candidate, bearing wrapped.
fn innovation(c: &Candidate, o: &Observation) -> Vector2<f64> {
    Vector2::new(o.range - c.z[0], wrap_angle(o.bearing - c.z[1]))
}

/// Mahalanobis distance and `ln det S` of a sighting against landmark `slot` (O(1)).
fn distance(f: &EkfSlam, r: usize, slot: usize, o: &Observation) -> (f64, f64) {
    let Ok((nu, s)) = f.innovation_by(r, slot, o) else {
        return (f64::INFINITY, 0.0);
    };
    match s.cholesky() {
        Some(ch) => {
            let logdet = 2.0 * ch.l().diagonal().iter().map(|v| v.ln()).sum::<f64>();
            (nu.dot(&ch.solve(&nu)), logdet)
        }
        None => (f64::INFINITY, 0.0),
    }
}

/// Minimum-cost assignment of `m` sightings to targets over gated `(sighting, target, cost)`
/// triples, each sighting to at most one target and each target to at most one sighting.
/// Leaving a sighting unassigned costs more than any pair, so the assignment first maximises
/// the number of pairs, then minimises their total cost.
pub(crate) fn optimal_assignment(
    m: usize,
    pairs: &[(usize, usize, f64)],
    gate: f64,
) -> Vec<Option<usize>> {
    let mut targets: Vec<usize> = pairs.iter().map(|p| p.1).collect();
    targets.sort_unstable();
    targets.dedup();
    if targets.is_empty() {
        return vec![None; m];
    }
    let k = targets.len();
    let big = 1e12;
    let max_cost = pairs.iter().map(|p| p.2.abs()).fold(0.0f64, f64::max);
    let skip = gate + max_cost + 1.0;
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

/// Kuhn–Munkres for an `n × m` cost matrix (row-major) with `n ≤ m`: returns each row's
/// column, minimising the total cost. O(n²·m).
fn hungarian(n: usize, m: usize, a: &[f64]) -> Vec<usize> {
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

/// Joint compatibility branch and bound.
fn jcbb(
    f: &EkfSlam,
    r: usize,
    obs: &[Observation],
    unnamed: &[usize],
    pairs: &[Pair],
    cands: &[Candidate],
) -> Vec<Option<usize>> {
    let m = unnamed.len();
    let mut per_obs: Vec<Vec<(usize, f64)>> = vec![Vec::new(); m];
    for p in pairs {
        per_obs[p.i].push((p.slot, p.d2));
    }
    for list in &mut per_obs {
        list.sort_by(|a, b| a.1.total_cmp(&b.1));
    }
    let cand_of = |slot: usize| cands.iter().find(|c| c.slot == slot).expect("candidate");
    let mut search = Jcbb {
        f,
        robot: r,
        obs,
        unnamed,
        per_obs: &per_obs,
        cand_of: &cand_of,
        thresholds: (0..=m)
            .map(|p| chi2::quantile(f.config().association.match_gate, 2 * p))
            .collect(),
        best: vec![None; m],
        best_pairs: 0,
        best_d2: f64::INFINITY,
        nodes: 0,
    };
    let mut hyp = vec![None; m];
    search.recurse(0, &mut hyp, 0);
    search.best
}

struct Jcbb<'a, F: Fn(usize) -> &'a Candidate> {
    f: &'a EkfSlam,
    /// The observing robot.
    robot: usize,
    obs: &'a [Observation],
    unnamed: &'a [usize],
    per_obs: &'a [Vec<(usize, f64)>],
    cand_of: &'a F,
    /// `χ²(match_gate, 2p)` for a hypothesis of `p` pairings.
    thresholds: Vec<f64>,
    best: Vec<Option<usize>>,
    best_pairs: usize,
    best_d2: f64,
    nodes: usize,
}

impl<'a, F: Fn(usize) -> &'a Candidate> Jcbb<'a, F> {
    fn recurse(&mut self, i: usize, hyp: &mut Vec<Option<usize>>, pairs: usize) {
        self.nodes += 1;
        if i == hyp.len() {
            if pairs > 0 {
                let d2 = self.joint_d2(hyp);
                if pairs > self.best_pairs || (pairs == self.best_pairs && d2 < self.best_d2) {
                    self.best = hyp.clone();
                    self.best_pairs = pairs;
                    self.best_d2 = d2;
                }
            }
            return;
        }
        if self.nodes > JCBB_NODE_LIMIT {
            return;
        }
        let remaining = hyp.len() - i;
        for k in 0..self.per_obs[i].len() {
            let (slot, _) = self.per_obs[i][k];
            if hyp[..i].contains(&Some(slot)) {
                continue;
            }
            hyp[i] = Some(slot);
            let d2 = self.joint_d2(hyp);
            if d2 <= self.thresholds[pairs + 1] {
                self.recurse(i + 1, hyp, pairs + 1);
            }
            hyp[i] = None;
        }
        // Leaving this sighting unpaired can only win if the rest could still beat the best.
        if pairs + remaining > self.best_pairs {
            self.recurse(i + 1, hyp, pairs);
        }
    }

    /// Joint Mahalanobis distance of a hypothesis, with all cross-covariances.
    fn joint_d2(&self, hyp: &[Option<usize>]) -> f64 {
        let items: Vec<(usize, &Candidate)> = hyp
            .iter()
            .enumerate()
            .filter_map(|(i, s)| s.map(|slot| (i, (self.cand_of)(slot))))
            .collect();
        let k = 2 * items.len();
        if k == 0 {
            return 0.0;
        }
        // State indices touched and the compact Jacobian over them.
        let ro = self.f.robot_offset(self.robot);
        let mut idx = vec![ro, ro + 1, ro + 2];
        for (_, c) in &items {
            let o = self.f.landmark_offset(c.slot);
            idx.push(o);
            idx.push(o + 1);
        }
        let pc = self.f.state().block(&idx);
        let mut h = DMatrix::<f64>::zeros(k, idx.len());
        let mut nu = DVector::<f64>::zeros(k);
        for (r, (i, c)) in items.iter().enumerate() {
            let e = innovation(c, &self.obs[self.unnamed[*i]]);
            nu[2 * r] = e[0];
            nu[2 * r + 1] = e[1];
            for a in 0..2 {
                for b in 0..3 {
                    h[(2 * r + a, b)] = c.h_r[(a, b)];
                }
                for b in 0..2 {
                    h[(2 * r + a, 3 + 2 * r + b)] = c.h_m[(a, b)];
                }
            }
        }
        let mut s = &h * pc * h.transpose();
        for (r, (_, c)) in items.iter().enumerate() {
            let q = self.f.robot_model(self.robot).sensor.noise(c.z[0]);
            s[(2 * r, 2 * r)] += q[(0, 0)];
            s[(2 * r + 1, 2 * r + 1)] += q[(1, 1)];
        }
        match s.cholesky() {
            Some(ch) => nu.dot(&ch.solve(&nu)),
            None => f64::INFINITY,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brute(n: usize, m: usize, a: &[f64]) -> f64 {
        fn rec(r: usize, n: usize, m: usize, a: &[f64], used: &mut Vec<bool>) -> f64 {
            if r == n {
                return 0.0;
            }
            let mut best = f64::INFINITY;
            for j in 0..m {
                if !used[j] {
                    used[j] = true;
                    best = best.min(a[r * m + j] + rec(r + 1, n, m, a, used));
                    used[j] = false;
                }
            }
            best
        }
        rec(0, n, m, a, &mut vec![false; m])
    }

    #[test]
    fn hungarian_is_optimal_against_brute_force() {
        let mut s = 7u64;
        for trial in 0..200 {
            let n = 1 + trial % 5;
            let m = n + trial % 3;
            let a: Vec<f64> = (0..n * m)
                .map(|_| {
                    s = s.wrapping_mul(6364136223846793005).wrapping_add(1);
                    ((s >> 33) % 1000) as f64 / 10.0
                })
                .collect();
            let ans = hungarian(n, m, &a);
            let total: f64 = ans.iter().enumerate().map(|(i, &j)| a[i * m + j]).sum();
            let mut cols = ans.clone();
            cols.sort_unstable();
            cols.dedup();
            assert_eq!(cols.len(), n, "each column once");
            assert!((total - brute(n, m, &a)).abs() < 1e-9);
        }
    }

    #[test]
    fn assignment_prefers_the_joint_optimum_over_greedy() {
        // Sighting 0 is closest to landmark 5 (1.0 vs 2.0), but sighting 1 can only take 5:
        // greedy would strand sighting 1; the joint optimum gives 0→6, 1→5.
        let pairs = [(0, 5, 1.0), (0, 6, 2.0), (1, 5, 1.5)];
        let a = optimal_assignment(2, &pairs, 9.21);
        assert_eq!(a, vec![Some(6), Some(5)]);
    }
}
