//! Joint compatibility branch and bound (Neira & Tardós 2001) with the joint distance kept
//! incrementally along the search path.

use nalgebra::{Matrix2, Matrix2x3, Matrix3x2, Vector2, Vector3};

use crate::slam::chi2;
use crate::slam::config::SignatureMode;
use crate::slam::filter::EkfSlam;
use crate::slam::measurement::Observation;
use crate::slam::state::GaussianState;

use super::gating::{innovation, Candidate, Pair};
use super::{extension_cost, sort_cost, Budget, JCBB_NODE_LIMIT};

/// What the joint covariance needs of one candidate: with `H = [H_r | H_m]` (the filter's
/// linearisation, see [`crate::slam::filter`]), `U = H P[(r, j), r]` (2×3) and
/// `W = P[r, j] H_mᵀ` (3×2), so that the range-bearing block of `C` between candidates `a` and
/// `b` is `U_a H_rbᵀ + H_ra W_b + H_ma P[j_a, j_b] H_mbᵀ`. With the signature as state each
/// pairing adds a third row, `H_s = e_s`, whose blocks read P directly (see [`SignatureRow`]).
pub(super) struct JointRow {
    pub(super) u: Matrix2x3<f64>,
    pub(super) w: Matrix3x2<f64>,
    /// State index of the landmark's `x`.
    pub(super) off: usize,
    /// Measurement noise variances (range, bearing).
    pub(super) q: Vector2<f64>,
    /// With the signature as state: its row.
    pub(super) sig: Option<SignatureRow>,
}

/// The signature row of a pairing: `C[s_a, ·] = P[s_a, r] H_rᵀ + P[s_a, j] H_mᵀ` against a
/// range-bearing row, `P[s_a, s_b]` against a signature row.
pub(super) struct SignatureRow {
    /// `P[s, r]`: the signature's covariance with the robot's pose.
    pub(super) pr: Vector3<f64>,
    /// The signature's noise variance σs².
    pub(super) q: f64,
}

/// The [`JointRow`] of each candidate some gated pair names, for robot `r`'s sightings: built
/// from the candidate's linearisation, the same `H` the gate and the update use.
pub(super) fn joint_rows(
    f: &EkfSlam,
    r: usize,
    matches: &[Vec<Pair>],
    cands: &[Candidate],
) -> Vec<Option<JointRow>> {
    let ro = f.layout().robot(r);
    let p = |i: usize, j: usize| f.state().p(i, j);
    let prr = nalgebra::Matrix3::from_fn(|i, j| p(ro + i, ro + j));
    let mut rows: Vec<Option<JointRow>> = (0..cands.len()).map(|_| None).collect();
    for pr in matches.iter().flatten() {
        if rows[pr.cand].is_some() {
            continue;
        }
        let c = &cands[pr.cand];
        let off = f.layout().landmark(c.slot);
        let pjr = Matrix2x3::from_fn(|i, j| p(off + i, ro + j));
        rows[pr.cand] = Some(JointRow {
            u: c.h_r * prr + c.h_m * pjr,
            w: pjr.transpose() * c.h_m.transpose(),
            off,
            q: c.q,
            sig: match f.config().signature {
                SignatureMode::State { std } => Some(SignatureRow {
                    pr: Vector3::from_fn(|k, _| p(off + 2, ro + k)),
                    q: std * std,
                }),
                _ => None,
            },
        });
    }
    rows
}

/// Joint compatibility branch and bound over the first `matches.len()` sightings (those gated):
/// each sighting's chosen slot, and which were left undecided by the budget.
pub(super) fn jcbb(
    f: &EkfSlam,
    r: usize,
    obs: &[Observation],
    unnamed: &[usize],
    matches: &[Vec<Pair>],
    cands: &[Candidate],
    budget: &mut Budget,
) -> (Vec<Option<usize>>, Vec<bool>) {
    let m = matches.len();
    let rows = joint_rows(f, r, matches, cands);
    let mut search = Jcbb {
        f,
        obs,
        unnamed,
        matches,
        per_obs: vec![Vec::new(); m],
        cands,
        rows: &rows,
        kz: match f.config().signature {
            SignatureMode::State { .. } => 3,
            _ => 2,
        },
        budget,
        match_gate: f.config().association.match_gate,
        thresholds: vec![0.0],
        hyp: vec![None; m],
        on_path: vec![false; cands.len()],
        path: Vec::new(),
        l: Vec::new(),
        y: Vec::new(),
        d2: vec![0.0],
        slack: vec![0.0],
        match_t: chi2::quantile(f.config().association.match_gate, 2),
        best: vec![None; m],
        best_pairs: 0,
        best_d2: f64::INFINITY,
        nodes: 0,
        leaf_found: false,
        exhausted: false,
        prefix: None,
    };
    search.run();
    if search.leaf_found {
        return (search.best, vec![false; m]);
    }
    // No complete hypothesis: the levels the search passed keep its path's pairings.
    let prefix = search.prefix.unwrap_or_default();
    let decided = prefix.len();
    let mut chosen = prefix;
    chosen.resize(m, None);
    (chosen, (0..m).map(|i| i >= decided).collect())
}

/// The block of the joint innovation covariance `C` between the pairings of candidates `ca`
/// (row `a`) and `cb` (row `b`): its first 2 rows and columns, or 3 with signature rows.
#[allow(clippy::needless_range_loop)] // entry-by-entry, as the equations read
fn joint_block(
    state: &GaussianState,
    a: &JointRow,
    ca: &Candidate,
    b: &JointRow,
    cb: &Candidate,
) -> [[f64; 3]; 3] {
    let pjj = Matrix2::from_fn(|i, j| state.p(a.off + i, b.off + j));
    let m = a.u * cb.h_r.transpose() + ca.h_r * b.w + ca.h_m * pjj * cb.h_m.transpose();
    let mut out = [
        [m[(0, 0)], m[(0, 1)], 0.0],
        [m[(1, 0)], m[(1, 1)], 0.0],
        [0.0; 3],
    ];
    if let (Some(sa), Some(sb)) = (&a.sig, &b.sig) {
        for i in 0..2 {
            out[i][2] = (0..3).map(|k| ca.h_r[(i, k)] * sb.pr[k]).sum::<f64>()
                + (0..2)
                    .map(|k| ca.h_m[(i, k)] * state.p(a.off + k, b.off + 2))
                    .sum::<f64>();
            out[2][i] = (0..3).map(|k| sa.pr[k] * cb.h_r[(i, k)]).sum::<f64>()
                + (0..2)
                    .map(|k| state.p(a.off + 2, b.off + k) * cb.h_m[(i, k)])
                    .sum::<f64>();
        }
        out[2][2] = state.p(a.off + 2, b.off + 2);
    }
    out
}

/// One level of the JCBB search in progress.
pub(super) struct Frame {
    /// The sighting this level decides.
    pub(super) level: usize,
    /// Pairings in the hypothesis above this level.
    pub(super) pairs: usize,
    /// Next entry of this sighting's candidate list to try.
    pub(super) next: usize,
    /// Whether this level's sighting is paired on the path (its extension to undo).
    pub(super) paired: bool,
    /// Whether the unpaired branch was taken.
    pub(super) unpaired: bool,
}

pub(super) struct Jcbb<'a> {
    pub(super) f: &'a EkfSlam,
    pub(super) obs: &'a [Observation],
    pub(super) unnamed: &'a [usize],
    /// Per sighting, its gated pairs.
    pub(super) matches: &'a [Vec<Pair>],
    /// Per sighting the search has reached, (candidate, d², how far its individual gate was
    /// widened past the fixed one) in increasing d² (stable: ties by slot); sorted when the
    /// search first reaches the sighting.
    pub(super) per_obs: Vec<Vec<(usize, f64, f64)>>,
    pub(super) cands: &'a [Candidate],
    pub(super) rows: &'a [Option<JointRow>],
    /// Rows of `H` per pairing: 2, or 3 with the signature as state.
    pub(super) kz: usize,
    pub(super) budget: &'a mut Budget,
    pub(super) match_gate: f64,
    /// `χ²(match_gate, 2p)` for a hypothesis of `p` pairings, computed as needed.
    pub(super) thresholds: Vec<f64>,
    /// The hypothesis on the search path: a slot per decided level.
    pub(super) hyp: Vec<Option<usize>>,
    /// Candidates paired on the path.
    pub(super) on_path: Vec<bool>,
    /// The path's pairings in order: (sighting, candidate).
    pub(super) path: Vec<(usize, usize)>,
    /// Lower Cholesky factor of the path's joint innovation covariance, packed by rows (row
    /// `q` holds `q + 1` entries).
    pub(super) l: Vec<f64>,
    /// `L⁻¹ ν` of the path's joint innovation.
    pub(super) y: Vec<f64>,
    /// Joint Mahalanobis distance after each pairing of the path (`d2[0] = 0`).
    pub(super) d2: Vec<f64>,
    /// The path's summed widening of the individual gates over the fixed one, after each
    /// pairing (`slack[0] = 0`).
    pub(super) slack: Vec<f64>,
    /// `χ²(match_gate, 2)`: the fixed individual gate.
    pub(super) match_t: f64,
    pub(super) best: Vec<Option<usize>>,
    pub(super) best_pairs: usize,
    pub(super) best_d2: f64,
    pub(super) nodes: usize,
    /// Whether some complete hypothesis was reached.
    pub(super) leaf_found: bool,
    /// Whether the work budget ran out.
    pub(super) exhausted: bool,
    /// The path's decisions above the level where the search stopped, when it stopped before
    /// reaching any complete hypothesis.
    pub(super) prefix: Option<Vec<Option<usize>>>,
}

impl Jcbb<'_> {
    /// Depth-first search with an explicit stack (a step may hold thousands of sightings).
    /// Visits the hypotheses in the order and with the bounds of the recursive formulation:
    /// at each level, each individually compatible free landmark in increasing `d²`, then the
    /// sighting unpaired if the remaining levels could still beat the best.
    fn run(&mut self) {
        let k = self.hyp.len();
        let mut frames: Vec<Frame> = Vec::new();
        let mut call = Some((0usize, 0usize));
        loop {
            if let Some((level, pairs)) = call.take() {
                if let Some(level) = self.enter(level, pairs) {
                    if !self.order(level) {
                        if !self.leaf_found && self.prefix.is_none() {
                            self.prefix = Some(self.hyp[..level].to_vec());
                        }
                        break;
                    }
                    frames.push(Frame {
                        level,
                        pairs,
                        next: 0,
                        paired: false,
                        unpaired: false,
                    });
                }
            }
            let Some(fr) = frames.last_mut() else {
                break;
            };
            if fr.paired {
                self.retract(fr.level);
                fr.paired = false;
            }
            while fr.next < self.per_obs[fr.level].len() && !self.exhausted {
                let (c, _, widening) = self.per_obs[fr.level][fr.next];
                fr.next += 1;
                if self.on_path[c] {
                    continue;
                }
                if self.extend(fr.level, c, fr.pairs + 1, widening) {
                    fr.paired = true;
                    call = Some((fr.level + 1, fr.pairs + 1));
                    break;
                }
            }
            if self.exhausted {
                if !self.leaf_found && self.prefix.is_none() {
                    self.prefix = Some(self.hyp[..fr.level].to_vec());
                }
                break;
            }
            if call.is_some() {
                continue;
            }
            if !fr.unpaired {
                fr.unpaired = true;
                // Leaving this sighting unpaired can only win if the rest could still beat
                // the best.
                if fr.pairs + (k - fr.level) > self.best_pairs {
                    call = Some((fr.level + 1, fr.pairs));
                    continue;
                }
            }
            frames.pop();
        }
    }

    /// Enters level `level` with `pairs` pairings above it: walks through levels without
    /// candidates (each a node, bounded as in the full search) and scores a complete
    /// hypothesis. Returns the level whose candidates are to be tried, if any.
    fn enter(&mut self, mut level: usize, pairs: usize) -> Option<usize> {
        let k = self.hyp.len();
        loop {
            self.nodes += 1;
            if level == k {
                self.leaf_found = true;
                if pairs > 0 {
                    let d2 = *self.d2.last().expect("d2 after each pairing");
                    if pairs > self.best_pairs || (pairs == self.best_pairs && d2 < self.best_d2) {
                        self.best.clone_from(&self.hyp);
                        self.best_pairs = pairs;
                        self.best_d2 = d2;
                    }
                }
                return None;
            }
            if self.nodes > JCBB_NODE_LIMIT {
                if !self.leaf_found && self.prefix.is_none() {
                    self.prefix = Some(self.hyp[..level].to_vec());
                }
                return None;
            }
            if !self.matches[level].is_empty() {
                return Some(level);
            }
            if pairs + (k - level) > self.best_pairs {
                level += 1;
            } else {
                return None;
            }
        }
    }

    /// Orders sighting `level`'s candidates by `d²` the first time the search reaches it, if
    /// the budget pays for the sort; out of budget, sets `exhausted` and says so.
    fn order(&mut self, level: usize) -> bool {
        let ps = &self.matches[level];
        if self.per_obs[level].len() == ps.len() {
            return true;
        }
        if !self.budget.spend(sort_cost(ps.len())) {
            self.exhausted = true;
            return false;
        }
        let match_t = self.match_t;
        let mut list: Vec<(usize, f64, f64)> = ps
            .iter()
            .map(|p| (p.cand, p.d2, (p.gate - match_t).max(0.0)))
            .collect();
        list.sort_by(|a, b| a.1.total_cmp(&b.1));
        self.per_obs[level] = list;
        true
    }

    /// `χ²(match_gate, 2p)`, the joint gate of `p` pairings at the fixed individual gate (the
    /// path's [`Jcbb::slack`] is added to it).
    fn threshold(&mut self, p: usize) -> f64 {
        while self.thresholds.len() <= p {
            let q = self.thresholds.len();
            self.thresholds.push(chi2::quantile(self.match_gate, 2 * q));
        }
        self.thresholds[p]
    }

    /// Pairs sighting `level` with candidate `c`, whose individual gate was widened by
    /// `widening` past the fixed one, on the path if the joint hypothesis of `pairs` pairings
    /// stays compatible (its joint distance within `χ²(match_gate, 2·pairs)` plus the widening
    /// of its pairings' individual gates); says whether it did. Out of budget: sets `exhausted`
    /// and pairs nothing.
    // Index loops: the arithmetic is a packed Cholesky factor's, row by row.
    #[allow(clippy::needless_range_loop)]
    pub(super) fn extend(&mut self, level: usize, c: usize, pairs: usize, widening: f64) -> bool {
        let p = self.path.len();
        if !self.budget.spend(extension_cost(p)) {
            self.exhausted = true;
            return false;
        }
        // Each pairing brings the widening its individual gate was given (the clutter-aware
        // gate, `Thresholds::match_gate`) to the joint one: a pairing individually compatible
        // only past the fixed gate could otherwise never be part of a hypothesis of its own.
        let slack = self.slack[p] + widening;
        let threshold = self.threshold(pairs) + slack;
        let cand = &self.cands[c];
        let a = self.rows[c]
            .as_ref()
            .expect("joint row of a gated candidate");
        let state = self.f.state();
        // The new block row of C against the path's pairings, and its diagonal block (the
        // first `kz` rows and columns of each).
        let block = |b: &JointRow, cb: &Candidate| joint_block(state, a, cand, b, cb);
        let kz = self.kz;
        let q = kz * p;
        let mut xs: Vec<Vec<f64>> = (0..kz).map(|i| Vec::with_capacity(q + i + 1)).collect();
        for &(_, cb) in &self.path {
            let b = self.rows[cb].as_ref().expect("joint row");
            let blk = block(b, &self.cands[cb]);
            for (x, row) in xs.iter_mut().zip(&blk) {
                x.extend_from_slice(&row[..kz]);
            }
        }
        let diag = block(a, cand);
        // Forward substitution: the new rows of L left of the diagonal.
        for row in 0..q {
            let lr = &self.l[row * (row + 1) / 2..row * (row + 1) / 2 + row + 1];
            for x in xs.iter_mut() {
                let mut s = x[row];
                for t in 0..row {
                    s -= lr[t] * x[t];
                }
                x[row] = s / lr[row];
            }
        }
        let dot = |u: &[f64], v: &[f64]| u.iter().zip(v).map(|(a, b)| a * b).sum::<f64>();
        // The new diagonal block of L: the Cholesky factor of what is left of `diag + Q`.
        let noise = [a.q[0], a.q[1], a.sig.as_ref().map_or(0.0, |s| s.q)];
        let mut l = [[0.0f64; 3]; 3];
        for i in 0..kz {
            for j in 0..=i {
                let mut v = if i == j {
                    diag[i][i] + noise[i]
                } else {
                    diag[i][j]
                };
                v -= dot(&xs[i], &xs[j]);
                for t in 0..j {
                    v -= l[i][t] * l[j][t];
                }
                l[i][j] = if i == j { v.sqrt() } else { v / l[j][j] };
            }
        }
        // Not positive definite (a NaN root) or degenerate: incompatible.
        let positive = (0..kz).all(|i| l[i][i] > 0.0);
        if !positive {
            return false;
        }
        let o = &self.obs[self.unnamed[level]];
        let e = innovation(cand, o);
        let ds = match kz {
            3 => {
                let mean = state.mean()[a.off + 2];
                o.signature.unwrap_or(mean) - mean
            }
            _ => 0.0,
        };
        let nu = [e[0], e[1], ds];
        let mut ys = [0.0f64; 3];
        let mut d2 = self.d2[p];
        for i in 0..kz {
            let mut v = nu[i] - dot(&xs[i], &self.y);
            for t in 0..i {
                v -= l[i][t] * ys[t];
            }
            ys[i] = v / l[i][i];
            d2 += ys[i] * ys[i];
        }
        // A NaN distance is incompatible too.
        let compatible = d2 <= threshold;
        if !compatible {
            return false;
        }
        for (i, x) in xs.iter_mut().enumerate() {
            x.extend_from_slice(&l[i][..=i]);
            self.l.extend_from_slice(x);
        }
        self.y.extend_from_slice(&ys[..kz]);
        self.d2.push(d2);
        self.slack.push(slack);
        self.path.push((level, c));
        self.on_path[c] = true;
        self.hyp[level] = Some(cand.slot);
        true
    }

    /// Undoes the pairing of sighting `level`, the last on the path.
    pub(super) fn retract(&mut self, level: usize) {
        let (at, c) = self.path.pop().expect("a pairing to undo");
        debug_assert_eq!(at, level);
        let q = self.kz * self.path.len();
        self.l.truncate(q * (q + 1) / 2);
        self.y.truncate(q);
        self.d2.pop();
        self.slack.pop();
        self.on_path[c] = false;
        self.hyp[level] = None;
    }
}
