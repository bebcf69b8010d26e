//! Which landmarks a sighting could be: candidates in view, their factored innovation
//! covariances and gate boxes, and the gate that pairs sightings with them.

use nalgebra::{Cholesky, Matrix2, Matrix2x3, Matrix3, Vector2, Vector3, U2, U3};

use crate::slam::config::SignatureMode;
use crate::slam::filter::EkfSlam;
use crate::slam::geometry::wrap_angle;
use crate::slam::measurement::Observation;

use super::{Budget, PAIR_COST, PAIR_TEST_COST};

/// One gated (sighting, landmark) pair.
#[derive(Debug, Clone, Copy)]
pub(super) struct Pair {
    /// Index into `Candidates::list`.
    pub(super) cand: usize,
    /// Landmark slot.
    pub(super) slot: usize,
    /// Mahalanobis distance.
    pub(super) d2: f64,
    /// Negative log-likelihood used for the assignment.
    pub(super) cost: f64,
    /// The match gate this pair passed ([`Thresholds::match_gate`]).
    pub(super) gate: f64,
}

/// Compact measurement model of one candidate: predicted sighting and Jacobians at the current
/// mean, and its innovation covariance's factor and gate box.
pub(super) struct Candidate {
    pub(super) slot: usize,
    pub(super) z: Vector2<f64>,
    pub(super) h_r: Matrix2x3<f64>,
    pub(super) h_m: Matrix2<f64>,
    /// Measurement noise variances (range, bearing) at the predicted range.
    pub(super) q: Vector2<f64>,
    /// `S`'s Cholesky factor and `ln det S`; `None` when `S` is not positive definite (or the
    /// Jacobian degenerate), which leaves the candidate out of every gate.
    pub(super) gate: Option<(Factor, f64)>,
    /// Half-widths in range and bearing of the box that holds every sighting inside the
    /// new-landmark gate.
    pub(super) half_range: f64,
    pub(super) half_bearing: f64,
}

/// The Cholesky factor of a candidate's `S`: 2×2, or 3×3 with the signature as state. Fixed
/// sizes keep a distance free of allocation (the arithmetic is nalgebra's either way).
pub(super) enum Factor {
    Planar(Cholesky<f64, U2>),
    Signed(Cholesky<f64, U3>),
}

impl Factor {
    /// `S`'s factor and `ln det S`, if `S` is positive definite.
    pub(super) fn new(s: &nalgebra::DMatrix<f64>) -> Option<(Factor, f64)> {
        let logdet = |d: &[f64]| 2.0 * d.iter().map(|v| v.ln()).sum::<f64>();
        if s.nrows() == 3 {
            let ch = Matrix3::from_fn(|i, j| s[(i, j)]).cholesky()?;
            let ld = logdet(ch.l().diagonal().as_slice());
            Some((Factor::Signed(ch), ld))
        } else {
            let ch = Matrix2::from_fn(|i, j| s[(i, j)]).cholesky()?;
            let ld = logdet(ch.l().diagonal().as_slice());
            Some((Factor::Planar(ch), ld))
        }
    }

    /// `νᵀ S⁻¹ ν` for the range-bearing innovation `e` and, with the signature as state, the
    /// signature's innovation `ds`.
    pub(super) fn d2(&self, e: &Vector2<f64>, ds: impl FnOnce() -> f64) -> f64 {
        match self {
            Factor::Planar(ch) => e.dot(&ch.solve(e)),
            Factor::Signed(ch) => {
                let nu = Vector3::new(e[0], e[1], ds());
                nu.dot(&ch.solve(&nu))
            }
        }
    }
}

/// Landmarks that could be in view: predicted range and bearing within the sensor's region,
/// widened by three standard deviations of the landmark's and the robot's position; each with
/// its innovation covariance factored and its gate box for the gate `t`. Dormant anchors
/// ([`crate::slam::landmarks::Provisional::dormant`]) take no sightings and are left out.
pub(super) fn candidates(f: &EkfSlam, r: usize, t: f64, among: Option<&[bool]>) -> Vec<Candidate> {
    let model = *f.robot_model(r);
    let region = model.region;
    let pcov = f.robot_covariance(r);
    let robot_sd = (pcov[(0, 0)] + pcov[(1, 1)]).max(0.0).sqrt();
    let half_fov = region.fov / 2.0;
    let mut dormant = vec![false; f.landmarks().len()];
    for slot in f
        .provisional()
        .iter()
        .filter(|p| p.dormant)
        .filter_map(|p| f.slot(&p.id))
    {
        dormant[slot] = true;
    }
    let mut out = Vec::new();
    for slot in 0..f.landmarks().len() {
        if among.is_some_and(|m| !m[slot]) || dormant[slot] {
            continue;
        }
        // The sighting's model from the filter's one Jacobian builder: `H` (at the first
        // estimate with first-estimates Jacobians) and `S` are those the update would use.
        let Some(lin) = f.linearize(r, slot) else {
            continue;
        };
        let lc = f.landmark_covariance(slot);
        let sd = (lc[(0, 0)] + lc[(1, 1)]).max(0.0).sqrt() + robot_sd;
        let margin = 3.0 * sd + 3.0 * model.sensor.range_std_at(lin.z[0]);
        if lin.z[0] > region.max_range + margin {
            continue;
        }
        if half_fov < std::f64::consts::PI {
            let ang_margin = (margin / lin.z[0].max(1e-3)).min(std::f64::consts::PI)
                + 3.0 * model.sensor.bearing_std
                + 3.0 * pcov[(2, 2)].max(0.0).sqrt();
            if lin.z[1].abs() > half_fov + ang_margin {
                continue;
            }
        }
        let s = Some(lin.covariance(f.state()));
        // `d² ≤ t` implies `ν_k² ≤ t·S_kk` (Cauchy–Schwarz in the S⁻¹ inner product); the
        // slack keeps a pair on the gate's edge from being lost to rounding.
        let half = |k: usize| {
            s.as_ref()
                .map_or(f64::NAN, |s| (t * s[(k, k)]).sqrt() * (1.0 + 1e-6))
        };
        let (half_range, half_bearing) = (half(0), half(1));
        let gate = s.as_ref().and_then(Factor::new);
        out.push(Candidate {
            slot,
            z: lin.z,
            h_r: lin.h_robot,
            h_m: lin.h_landmark,
            q: Vector2::new(lin.noise[(0, 0)], lin.noise[(1, 1)]),
            gate,
            half_range,
            half_bearing,
        });
    }
    out
}

/// Innovation of a sighting against a candidate, bearing wrapped.
pub(super) fn innovation(c: &Candidate, o: &Observation) -> Vector2<f64> {
    Vector2::new(o.range - c.z[0], wrap_angle(o.bearing - c.z[1]))
}

/// The gated pairs of a step.
pub(super) struct Gated {
    /// Sightings gated against every candidate: the first `complete` (in input order); the
    /// budget did not reach the others.
    pub(super) complete: usize,
    /// Per gated sighting, its pairs inside the match gate, by slot.
    pub(super) matches: Vec<Vec<Pair>>,
    /// Per gated sighting, `(slot, d²)` inside the new-landmark gate.
    pub(super) near: Vec<Vec<(usize, f64)>>,
}

/// The gates a sighting is tested with.
#[derive(Debug, Clone, Copy)]
pub(super) struct Thresholds {
    /// `d²` inside which a pair may match.
    pub(super) match_t: f64,
    /// `d²` inside which a sighting is not new.
    pub(super) new_t: f64,
    /// With tentative initiation, `−2 ln(2π λ / A)`: the clutter rate per scan `λ` (estimated
    /// as the sightings that started a feature per scan, an overestimate by the real features)
    /// over the sensor's area `A`.
    pub(super) clutter: Option<f64>,
    /// How far the innovation covariances have been borne out, `s ≤ 1`: the mean NIS per
    /// degree of freedom of the filter's updates so far ([`nis_scale`]).
    pub(super) nis_scale: f64,
}

impl Thresholds {
    /// The match gate of a sighting of candidate `c` (`ln det S` = `logdet`, predicted range
    /// `range`): with a clutter estimate, the `d²` below which a sighting of the landmark is
    /// likelier than a clutter return at that place, `N(ν; 0, S) > λ·range/A` (clutter uniform
    /// over the sensor's area, in range-bearing coordinates); never narrower than the match
    /// gate, never wider than the new-landmark gate. A real sighting the map's error put past
    /// the fixed gate (the 1 % a 0.99 gate drops, and the most informative ones) is so used
    /// where clutter is thin, instead of being dropped as ambiguous.
    ///
    /// The comparison trusts `S` only as far as the updates have borne it out: with sightings
    /// whose innovations run at `s` times `S` (`s` = [`Thresholds::nis_scale`]), the density
    /// is `N(ν; 0, s S)` and the bound `s (c − 2 ln r − ln det S − 2 ln s)`. A sensor model
    /// stated loosely, to cover heavy tails (Victoria Park's trunks: mean NIS 0.36 of 2), so
    /// keeps the fixed gate: a sighting at `d²` 15 there is far out in what its noise really is,
    /// more likely the next tree than its own.
    pub(super) fn match_gate(&self, logdet: f64, range: f64, planar: bool) -> f64 {
        match self.clutter {
            Some(c) if planar => {
                let s = self.nis_scale;
                (s * (c - 2.0 * range.max(1e-3).ln() - logdet - 2.0 * s.ln()))
                    .clamp(self.match_t, self.new_t.max(self.match_t))
            }
            _ => self.match_t,
        }
    }
}

/// Updates a filter's NIS statistics start from, as if each had a NIS of its degrees of
/// freedom (2), so that a few sightings do not move [`nis_scale`] far.
const NIS_PRIOR_UPDATES: f64 = 20.0;

/// The mean NIS per degree of freedom of the filter's updates so far (range-bearing: 2), with
/// [`NIS_PRIOR_UPDATES`] at 1, and never above 1: how far the innovation covariances `S` have
/// been borne out, for [`Thresholds::match_gate`], which it only ever narrows.
pub(super) fn nis_scale(f: &EkfSlam) -> f64 {
    let stats = f.stats();
    let k = NIS_PRIOR_UPDATES;
    let s = (stats.nis_sum + 2.0 * k) / (2.0 * (stats.nis_count as f64 + k));
    if s.is_finite() {
        s.clamp(1e-3, 1.0)
    } else {
        1.0
    }
}

/// `−2 ln(2π λ / A)` for robot `r`'s sensor, with tentative initiation (see [`Thresholds`]).
pub(super) fn clutter_log_density(f: &EkfSlam, r: usize) -> Option<f64> {
    if f.config().landmarks.initiation != crate::slam::Initiation::Tentative {
        return None;
    }
    let region = f.robot_model(r).region;
    if !region.max_range.is_finite() {
        return None;
    }
    let area = 0.5 * region.fov.min(std::f64::consts::TAU) * region.max_range.powi(2);
    let stats = f.stats();
    let rate = (stats.provisional as f64 + 1.0) / (stats.steps as f64 + 1.0);
    Some(-2.0 * (std::f64::consts::TAU * rate / area).ln())
}

/// The gateable candidates sorted by predicted bearing, so a sighting is tested only against
/// those whose bearing box can hold it.
struct BearingIndex {
    /// Candidates with a usable gate, by predicted bearing (then index).
    order: Vec<usize>,
    /// Their predicted bearings, in `order`.
    bearings: Vec<f64>,
    /// The widest bearing half-width among them.
    widest: f64,
}

impl BearingIndex {
    fn new(cands: &[Candidate]) -> Self {
        let mut order: Vec<usize> = (0..cands.len())
            .filter(|&c| {
                cands[c].gate.is_some()
                    && !cands[c].half_range.is_nan()
                    && !cands[c].half_bearing.is_nan()
            })
            .collect();
        order.sort_by(|&a, &b| cands[a].z[1].total_cmp(&cands[b].z[1]).then(a.cmp(&b)));
        let bearings = order.iter().map(|&c| cands[c].z[1]).collect();
        let widest = order
            .iter()
            .map(|&c| cands[c].half_bearing)
            .fold(0.0f64, f64::max);
        Self {
            order,
            bearings,
            widest,
        }
    }

    /// Index ranges of `order` whose bearing lies in [lo, hi] (inside (-π, π]).
    fn span(&self, lo: f64, hi: f64) -> std::ops::Range<usize> {
        self.bearings.partition_point(|&b| b < lo)..self.bearings.partition_point(|&b| b <= hi)
    }

    /// The (at most two, across ±π) ranges of `order` within `widest` of bearing `b`.
    fn windows(&self, b: f64) -> [std::ops::Range<usize>; 2] {
        let (pi, w) = (std::f64::consts::PI, self.widest);
        if w >= pi {
            [0..self.order.len(), 0..0]
        } else if b - w < -pi {
            [self.span(-pi, b + w), self.span(b - w + 2.0 * pi, pi)]
        } else if b + w > pi {
            [self.span(b - w, pi), self.span(-pi, b + w - 2.0 * pi)]
        } else {
            [self.span(b - w, b + w), 0..0]
        }
    }
}

/// Gates each sighting, in input order, against the candidates whose box holds it, until the
/// budget cannot pay for the next sighting's tests and distances.
pub(super) fn gate(
    f: &EkfSlam,
    obs: &[Observation],
    unnamed: &[usize],
    cands: &[Candidate],
    thresholds: Thresholds,
    budget: &mut Budget,
) -> Gated {
    let label_mode = f.config().signature == SignatureMode::Label;
    let index = BearingIndex::new(cands);
    let mut out = Gated {
        complete: 0,
        matches: Vec::new(),
        near: Vec::new(),
    };
    let mut hits = Vec::new();
    for &oi in unnamed {
        let o = &obs[oi];
        let windows = index.windows(wrap_angle(o.bearing));
        let tests = windows.iter().map(|w| w.len() as u64).sum::<u64>();
        if !budget.spend(tests * PAIR_TEST_COST) {
            break;
        }
        hits.clear();
        for w in windows {
            for &c in &index.order[w] {
                let cand = &cands[c];
                if label_mode {
                    if let (Some(a), Some(l)) = (f.landmarks()[cand.slot].label, o.signature) {
                        if a != l {
                            continue;
                        }
                    }
                }
                let nu = innovation(cand, o);
                if nu[0].abs() <= cand.half_range && nu[1].abs() <= cand.half_bearing {
                    hits.push(c);
                }
            }
        }
        if !budget.spend(hits.len() as u64 * PAIR_COST) {
            break;
        }
        hits.sort_unstable();
        let (matches, near) = distances(f, o, &hits, cands, thresholds);
        out.matches.push(matches);
        out.near.push(near);
        out.complete += 1;
    }
    out
}

/// Sighting `o`'s Mahalanobis distance to each candidate of `hits` (inside its box): the
/// pairs inside their match gate, and the `(slot, d²)` of those inside the new-landmark gate.
fn distances(
    f: &EkfSlam,
    o: &Observation,
    hits: &[usize],
    cands: &[Candidate],
    thresholds: Thresholds,
) -> (Vec<Pair>, Vec<(usize, f64)>) {
    let mut matches = Vec::new();
    let mut near = Vec::new();
    for &c in hits {
        let cand = &cands[c];
        let Some((ch, logdet)) = &cand.gate else {
            continue;
        };
        let d2 = ch.d2(&innovation(cand, o), || {
            let mean = f.state().mean()[f.layout().landmark(cand.slot) + 2];
            o.signature.unwrap_or(mean) - mean
        });
        if d2 <= thresholds.new_t {
            near.push((cand.slot, d2));
        }
        let planar = matches!(ch, Factor::Planar(_));
        let gate = thresholds.match_gate(*logdet, cand.z[0], planar);
        if d2 <= gate {
            matches.push(Pair {
                cand: c,
                slot: cand.slot,
                d2,
                cost: d2 + logdet,
                gate,
            });
        }
    }
    (matches, near)
}
