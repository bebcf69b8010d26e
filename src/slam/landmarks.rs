//! Landmark management: provisional features and evidence-counter pruning (Thrun §10.3.3).
//!
//! A sighting that matches nothing in the map is a *candidate* feature, held outside the state
//! in a provisional list with its world position (from the inverse sensor model) and that
//! position's covariance `G_r P_rr G_rᵀ + G_z Q G_zᵀ`. Later unmatched sightings that fall inside
//! the match gate of a provisional feature count towards it; after `confirm_after` consistent
//! sightings the feature joins the state, initialised from the confirming sighting through the
//! full EKF augmentation (so none of its sightings is counted twice). A provisional feature not
//! seen for `provisional_timeout` steps is forgotten: clutter rarely repeats itself.
//!
//! With tentative initiation (the `nearest`/`jcbb` session default) a new feature is in the
//! state from its first sighting instead (`settle_tentative`, `merge_duplicates`,
//! `age_provisional`), and the provisional list outside the state holds *ambiguous places*:
//! sightings dropped between a landmark's gates, which start a feature after
//! [`AMBIGUOUS_TO_START`] drops at one place (`ambiguous_drops`).
//!
//! Pruning keeps Thrun's evidence counter per landmark: up on each sighting, down in each scan
//! where the landmark should have been seen (predicted well inside range and field of view) but
//! was not. A landmark whose counter falls below the threshold is removed and the state
//! compacted.

use nalgebra::{Matrix2, Vector2};

use serde::{Deserialize, Serialize};

use super::association::{
    optimal_assignment, over_budget, Assignment, Budget, PAIR_COST, PAIR_TEST_COST,
};
use super::chi2;
use super::config::{Initiation, SignatureMode};
use super::filter::{EkfSlam, LandmarkId, SightingOutcome, SightingStatus};
use super::measurement::Observation;

/// A feature seen but not yet in the state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Provisional {
    /// Name it will keep when confirmed.
    pub id: LandmarkId,
    /// Estimated world position.
    pub position: Vector2<f64>,
    /// Covariance of that estimate.
    pub covariance: Matrix2<f64>,
    /// Consistent sightings so far.
    pub sightings: u32,
    /// Step count at the last sighting.
    pub last_seen: u64,
    /// Scans since the last sighting in which it should have been seen (for a dormant anchor,
    /// since it went dormant).
    pub misses: u32,
    /// Label, when signatures are labels.
    pub label: Option<f64>,
    /// With tentative initiation: sighted [`DORMANT_AFTER_SIGHTINGS`] times or more and out of
    /// view when the timeout would have forgotten it, so it stays in the state as a possible
    /// anchor, taking no sightings, until a new name sighted [`DORMANT_MERGE_SIGHTINGS`] times
    /// merges into it. Back in view with no such name for [`DORMANT_MAX_MISSES`] scans, or
    /// among the least precise when there are more than [`dormant_limit`], it is forgotten.
    pub dormant: bool,
}

/// Settles sightings that matched no landmark: provisional, confirmed or created.
///
/// Fresh sightings are assigned to provisional features jointly (the same optimal assignment
/// as for map landmarks), so a clutter sighting cannot take a feature from the true sighting
/// that arrives later in the same scan. The gate uses the sensor's share of the placement
/// covariance, `G_z Q G_zᵀ`: sightings a few steps apart share almost all of the robot's pose
/// error, so counting it twice would only widen the gate for clutter.
///
/// Gating and assignment are paid from `budget` as in [`super::association`]; a sighting the
/// budget does not reach is `ambiguous` ([`super::filter::RejectReason::AssociationBudget`]),
/// neither held nor created.
pub(crate) fn new_features(
    f: &mut EkfSlam,
    r: usize,
    obs: &[Observation],
    fresh: &[usize],
    budget: &mut Budget,
) -> Vec<Assignment> {
    let step = f.stats().steps;
    let confirm_after = f.config().landmarks.confirm_after.max(1);
    if confirm_after > 1 && f.config().landmarks.initiation == Initiation::Tentative {
        return fresh
            .iter()
            .map(|&oi| enter_tentative(f, r, None, oi, &obs[oi], step))
            .collect();
    }
    let gate = chi2::quantile(f.config().association.match_gate, 2);
    let label_mode = f.config().signature == SignatureMode::Label;
    let placed = place_sightings(f, r, obs, fresh);
    let (pairs, gated) = gate_provisional(f, obs, fresh, &placed, None, budget);
    let (chosen, undecided) = optimal_assignment(gated, &pairs, gate, budget);
    let mut out = Vec::with_capacity(fresh.len());
    let mut confirmed = Vec::new();
    for (i, &oi) in fresh.iter().enumerate() {
        if i >= gated || undecided[i] {
            out.push(Assignment::Outcome {
                obs: oi,
                outcome: over_budget(),
            });
            continue;
        }
        let o = &obs[oi];
        let (m, cov) = placed[i];
        let status = match chosen[i] {
            Some(k) if f.provisional()[k].sightings + 1 >= confirm_after => {
                confirmed.push(k);
                out.push(confirm(f, r, Some(f.provisional()[k].id.clone()), oi, o));
                continue;
            }
            Some(k) => {
                let p = &mut f.provisional_mut()[k];
                p.sighted(m, cov, step);
                p.id.clone()
            }
            None if confirm_after <= 1 => {
                out.push(confirm(f, r, None, oi, o));
                continue;
            }
            None => {
                let id = f.fresh_provisional_id();
                let label = if label_mode { o.signature } else { None };
                let p = Provisional::first(id.clone(), m, cov, step, label);
                f.provisional_mut().push(p);
                id
            }
        };
        out.push(Assignment::Outcome {
            obs: oi,
            outcome: SightingOutcome {
                status: SightingStatus::Provisional,
                landmark: Some(status),
                nis: None,
                reason: None,
            },
        });
    }
    // Confirmed features leave the provisional list (indices above stay valid until now).
    confirmed.sort_unstable_by(|a, b| b.cmp(a));
    for k in confirmed {
        f.provisional_mut().remove(k);
    }
    out
}

/// Robot `r`'s sightings `which` (indices into `obs`) placed in the world through the inverse
/// sensor model, each with the sensor's share of its covariance, `G_z Q G_zᵀ`.
fn place_sightings(
    f: &EkfSlam,
    r: usize,
    obs: &[Observation],
    which: &[usize],
) -> Vec<(Vector2<f64>, Matrix2<f64>)> {
    let pose = f.robot_pose(r);
    let sensor = f.robot_model(r).sensor;
    which
        .iter()
        .map(|&oi| {
            let p = sensor.place(&pose, obs[oi].range, obs[oi].bearing);
            (p.m, p.g_z * sensor.noise(obs[oi].range) * p.g_z.transpose())
        })
        .collect()
}

/// Fresh sightings (placed as `placed`) gated against every provisional feature (those `among`
/// marks, when given), in order, while the budget pays: a box test each (`e_k² ≤ gate · Σ_kk`
/// is implied by `d² ≤ gate`), a distance for those inside their box. Returns the gated
/// `(fresh index, feature, d²)` pairs and how many fresh sightings were gated.
fn gate_provisional(
    f: &EkfSlam,
    obs: &[Observation],
    fresh: &[usize],
    placed: &[(Vector2<f64>, Matrix2<f64>)],
    among: Option<&[bool]>,
    budget: &mut Budget,
) -> (Vec<(usize, usize, f64)>, usize) {
    let gate = chi2::quantile(f.config().association.match_gate, 2);
    let label_mode = f.config().signature == SignatureMode::Label;
    let mut pairs = Vec::new();
    let mut gated = 0;
    let mut hits = Vec::new();
    for (i, &oi) in fresh.iter().enumerate() {
        if !budget.spend(f.provisional().len() as u64 * PAIR_TEST_COST) {
            break;
        }
        hits.clear();
        for (k, p) in f.provisional().iter().enumerate() {
            if among.is_some_and(|m| !m[k]) {
                continue;
            }
            if label_mode && p.label.is_some() && p.label != obs[oi].signature {
                continue;
            }
            let e = placed[i].0 - p.position;
            let c = placed[i].1 + p.covariance;
            let slack = gate * (1.0 + 1e-6);
            if e.x * e.x <= slack * c[(0, 0)] && e.y * e.y <= slack * c[(1, 1)] {
                hits.push((k, e, c));
            }
        }
        if !budget.spend(hits.len() as u64 * PAIR_COST) {
            break;
        }
        for &(k, e, c) in &hits {
            let Some(ch) = c.cholesky() else {
                continue;
            };
            let d2 = e.dot(&ch.solve(&e));
            if d2 <= gate {
                pairs.push((i, k, d2));
            }
        }
        gated += 1;
    }
    (pairs, gated)
}

impl Provisional {
    /// A feature seen once, at step `step`, placed at `m` with covariance `cov`.
    fn first(
        id: LandmarkId,
        m: Vector2<f64>,
        cov: Matrix2<f64>,
        step: u64,
        label: Option<f64>,
    ) -> Self {
        Self {
            id,
            position: m,
            covariance: cov,
            sightings: 1,
            last_seen: step,
            misses: 0,
            label,
            dormant: false,
        }
    }

    /// One more sighting at step `step`, placed at `m` with covariance `cov`: fused in, counted,
    /// and its misses forgiven.
    fn sighted(&mut self, m: Vector2<f64>, cov: Matrix2<f64>, step: u64) {
        self.fuse(m, cov);
        self.sightings += 1;
        self.last_seen = step;
        self.misses = 0;
    }

    /// Fuses another estimate of the feature's position (information form); a fused estimate
    /// that is not finite is not taken.
    fn fuse(&mut self, m: Vector2<f64>, cov: Matrix2<f64>) {
        if let (Some(a), Some(b)) = (self.covariance.try_inverse(), cov.try_inverse()) {
            if let Some(c) = (a + b).try_inverse() {
                let position = c * (a * self.position + b * m);
                if position.iter().chain(c.iter()).all(|v| v.is_finite()) {
                    self.position = position;
                    self.covariance = c;
                }
            }
        }
    }
}

/// Adds a tentative landmark to the state from robot `r`'s sighting `oi` (under `name`, or a
/// fresh one) and tracks it in the provisional list (same name) until it is confirmed or
/// marginalised out.
fn enter_tentative(
    f: &mut EkfSlam,
    r: usize,
    name: Option<LandmarkId>,
    oi: usize,
    o: &Observation,
    step: u64,
) -> Assignment {
    let outcome = match f.add_landmark(r, name, o) {
        Ok(id) => {
            let slot = f.slot(&id).expect("just added");
            let label = f.landmarks()[slot].label;
            let (position, covariance) = (f.landmark_position(slot), f.landmark_covariance(slot));
            let p = Provisional::first(id.clone(), position, covariance, step, label);
            f.provisional_mut().push(p);
            SightingOutcome {
                status: SightingStatus::Provisional,
                landmark: Some(id),
                nis: None,
                reason: None,
            }
        }
        Err(reason) => f.rejected(None, None, reason),
    };
    Assignment::Outcome { obs: oi, outcome }
}

/// Ambiguous drops at one place that start a tentative feature there (the third: two could be
/// one landmark's sightings both thrown just past its match gate).
pub const AMBIGUOUS_TO_START: u32 = 3;

/// Settles robot `r`'s sightings that association dropped as ambiguous (`dropped`: index into
/// `obs` and the `d²` to the closest free landmark, which lies between its match and
/// new-landmark gates).
///
/// With [`Initiation::Tentative`] a drop is evidence too: a landmark the map does not have, seen
/// next to one it has, is dropped at the same place scan after scan, while a sighting of the
/// mapped landmark thrown past its gate does not repeat. Each drop is held as an *ambiguous
/// place*: a provisional feature outside the state (placed, gated and assigned as on the
/// chapter's list, aged by the same misses and timeout), and the [`AMBIGUOUS_TO_START`]th drop
/// at one place starts a tentative feature from its sighting, under the place's name. So an
/// unmapped landmark gets a name of its own before the robot's drift brings its sightings inside
/// the gate of its neighbour, whose name they would then take. The drop itself stays ambiguous:
/// it updates nothing.
pub(crate) fn ambiguous_drops(
    f: &mut EkfSlam,
    r: usize,
    obs: &[Observation],
    dropped: &[(usize, f64)],
    budget: &mut Budget,
) -> Vec<Assignment> {
    let ambiguous = |oi: usize, nis: f64| Assignment::Outcome {
        obs: oi,
        outcome: SightingOutcome {
            status: SightingStatus::Ambiguous,
            landmark: None,
            nis: Some(nis),
            reason: None,
        },
    };
    let policy = f.config().landmarks;
    if policy.initiation != Initiation::Tentative || policy.confirm_after <= 1 {
        return dropped
            .iter()
            .map(|&(oi, nis)| ambiguous(oi, nis))
            .collect();
    }
    let step = f.stats().steps;
    let gate = chi2::quantile(f.config().association.match_gate, 2);
    let label_mode = f.config().signature == SignatureMode::Label;
    let which: Vec<usize> = dropped.iter().map(|d| d.0).collect();
    let placed = place_sightings(f, r, obs, &which);
    let places: Vec<bool> = f
        .provisional()
        .iter()
        .map(|p| f.slot(&p.id).is_none())
        .collect();
    let (pairs, gated) = gate_provisional(f, obs, &which, &placed, Some(&places), budget);
    let (chosen, undecided) = optimal_assignment(gated, &pairs, gate, budget);
    let mut out = Vec::with_capacity(dropped.len());
    let mut starts = Vec::new();
    for (i, &(oi, nis)) in dropped.iter().enumerate() {
        out.push(ambiguous(oi, nis));
        if i >= gated || undecided[i] {
            continue;
        }
        let (m, cov) = placed[i];
        match chosen[i] {
            Some(k) if f.provisional()[k].sightings + 1 >= AMBIGUOUS_TO_START => {
                out.pop();
                starts.push((k, i));
            }
            Some(k) => {
                f.provisional_mut()[k].sighted(m, cov, step);
            }
            None => {
                let id = f.fresh_provisional_id();
                let label = if label_mode { obs[oi].signature } else { None };
                f.provisional_mut()
                    .push(Provisional::first(id, m, cov, step, label));
            }
        }
    }
    // The places that start a feature leave the list (the highest index first), then their
    // features enter the state under the places' names.
    starts.sort_unstable_by_key(|s| std::cmp::Reverse(s.0));
    let named: Vec<(LandmarkId, usize)> = starts
        .into_iter()
        .map(|(k, i)| (f.provisional_mut().remove(k).id, dropped[i].0))
        .collect();
    for (id, oi) in named {
        out.push(enter_tentative(f, r, Some(id), oi, &obs[oi], step));
    }
    out
}

/// After robot `r`'s scan in [`Initiation::Tentative`]: a tentative landmark a sighting
/// updated counts it, and is confirmed (leaves the provisional list) at `confirm_after`.
pub(crate) fn settle_tentative(f: &mut EkfSlam, outcomes: &[SightingOutcome]) {
    if f.provisional().is_empty() || f.config().landmarks.initiation != Initiation::Tentative {
        return;
    }
    let step = f.stats().steps;
    let confirm_after = f.config().landmarks.confirm_after;
    for o in outcomes {
        if o.status != SightingStatus::Updated {
            continue;
        }
        let Some(id) = o.landmark.as_deref() else {
            continue;
        };
        let Some(k) = f.provisional().iter().position(|p| p.id == id) else {
            continue;
        };
        let Some(slot) = f.slot(id) else {
            continue;
        };
        let (position, covariance) = (f.landmark_position(slot), f.landmark_covariance(slot));
        let p = &mut f.provisional_mut()[k];
        p.sightings += 1;
        p.last_seen = step;
        p.misses = 0;
        p.position = position;
        p.covariance = covariance;
        if p.sightings >= confirm_after {
            f.provisional_mut().remove(k);
        }
    }
}

/// Mahalanobis d² below which a tentative landmark and another landmark are taken for one
/// point: the median of χ²₂, so that two landmarks only as far apart as their relative
/// uncertainty typically puts them are merged, and two the sensor has told apart are not.
const MERGE_D2: f64 = 1.386;

/// In [`Initiation::Tentative`]: a tentative landmark this scan saw (or started) that is,
/// within the uncertainty of their difference, the same point as another landmark is merged
/// into it ([`EkfSlam::merge_landmarks`], exact): two names of one point, from a feature
/// started while the landmark's estimate was still far off, or from two returns closer than
/// the sensor can separate. Two landmarks the sensor has told apart have a relative covariance
/// far smaller than their distance and are left alone; a name the client gave is never merged
/// away (only tentative landmarks, which the filter named, are). Returns the merged-away names.
pub(crate) fn merge_duplicates(f: &mut EkfSlam, outcomes: &[SightingOutcome]) -> Vec<LandmarkId> {
    if f.provisional().is_empty() || f.config().landmarks.initiation != Initiation::Tentative {
        return Vec::new();
    }
    let step = f.stats().steps;
    let mut merged = Vec::new();
    let seen: Vec<LandmarkId> = outcomes
        .iter()
        .filter(|o| {
            matches!(
                o.status,
                SightingStatus::Updated | SightingStatus::Provisional
            )
        })
        .filter_map(|o| o.landmark.clone())
        .collect();
    for id in seen {
        let is_tentative = |f: &EkfSlam, id: &str| f.provisional().iter().any(|p| p.id == id);
        let Some(t) = f.slot(&id).filter(|_| is_tentative(f, &id)) else {
            continue;
        };
        // A dormant anchor is merged with only by a name sighted often enough not to be
        // clutter: that merge closes a loop. (Merging confirmed names into dormant anchors
        // too loses worlds: 36 / 34 against 37 / 35.)
        let strong = f.landmarks()[t].observations >= u64::from(DORMANT_MERGE_SIGHTINGS);
        let mt = f.landmark_position(t);
        let mut best: Option<(usize, f64)> = None;
        for j in 0..f.landmarks().len() {
            if j == t || (f.landmark_position(j) - mt).norm() > MERGE_RADIUS {
                continue;
            }
            // Two labels say two things, however close.
            if let (Some(a), Some(b)) = (f.landmarks()[t].label, f.landmarks()[j].label) {
                if a != b {
                    continue;
                }
            }
            if !strong && is_dormant(f, &f.landmarks()[j].id) {
                continue;
            }
            let d2 = relative_d2(f, t, j);
            if d2 < MERGE_D2 && best.is_none_or(|(_, b)| d2 < b) {
                best = Some((j, d2));
            }
        }
        let Some((j, _)) = best else {
            continue;
        };
        // The tentative one goes; of two tentative ones, the younger.
        let (keep, drop) = if j < t || !is_tentative(f, &f.landmarks()[j].id) {
            (j, t)
        } else {
            (t, j)
        };
        let (kept, gone) = (
            f.landmarks()[keep].id.clone(),
            f.landmarks()[drop].id.clone(),
        );
        if f.merge_landmarks(keep, drop) {
            // Two tentative names pool their sightings; a confirmed one stays confirmed.
            let pending = f
                .provisional()
                .iter()
                .find(|p| p.id == gone)
                .map_or(0, |p| p.sightings);
            f.provisional_mut().retain(|p| p.id != gone);
            let confirm_after = f.config().landmarks.confirm_after;
            if let Some(k) = f.provisional().iter().position(|p| p.id == kept) {
                // A dormant anchor the merge reached is awake again, seen this scan.
                let p = &mut f.provisional_mut()[k];
                if p.dormant {
                    p.dormant = false;
                    p.misses = 0;
                    p.last_seen = step;
                }
                let total = f.provisional()[k].sightings + pending;
                if total >= confirm_after {
                    f.provisional_mut().remove(k);
                } else {
                    f.provisional_mut()[k].sightings = total;
                }
            }
            merged.push(gone);
        }
    }
    merged
}

/// Landmarks further apart than this are never merged \[m\].
const MERGE_RADIUS: f64 = 1.0;

/// Sightings a new tentative name needs before a dormant anchor may be merged into it: one or
/// two sightings are too often clutter (merging at 1 / 2 / 3 / 4 / 5: 35 / 36 / **37** / 37 /
/// 36 random worlds of 50, nearest; docs/association.md, *Dormant anchors*).
pub const DORMANT_MERGE_SIGHTINGS: u32 = 3;

/// Sightings a tentative feature needs to go dormant rather than be forgotten: a feature seen
/// once is as often clutter, and dormant clutter would pile up in the state (~85 per 400 steps
/// of the random worlds' clutter at 1); seen twice, it is rarely clutter, and the worlds pass
/// as with one (37 / 35; held out 33 / 35).
pub const DORMANT_AFTER_SIGHTINGS: u32 = 2;

/// Whether the tentative feature named `id` is a dormant anchor.
pub(crate) fn is_dormant(f: &EkfSlam, id: &str) -> bool {
    f.provisional().iter().any(|p| p.id == id && p.dormant)
}

/// `d²` of the difference of landmarks `a` and `b` under its covariance
/// `P_aa + P_bb − P_ab − P_ba`.
fn relative_d2(f: &EkfSlam, a: usize, b: usize) -> f64 {
    let (ia, ib) = (f.layout().landmark(a), f.layout().landmark(b));
    let p = f.state();
    let mut s = Matrix2::zeros();
    for r in 0..2 {
        for c in 0..2 {
            s[(r, c)] = p.p(ia + r, ia + c) + p.p(ib + r, ib + c)
                - p.p(ia + r, ib + c)
                - p.p(ib + r, ia + c);
        }
    }
    let d = f.landmark_position(a) - f.landmark_position(b);
    match s.cholesky() {
        Some(ch) => d.dot(&ch.solve(&d)),
        None => f64::INFINITY,
    }
}

/// Adds a feature to the state from robot `r`'s sighting `oi` (the full EKF augmentation).
fn confirm(
    f: &mut EkfSlam,
    r: usize,
    id: Option<LandmarkId>,
    oi: usize,
    o: &Observation,
) -> Assignment {
    let outcome = match f.add_landmark(r, id.clone(), o) {
        Ok(id) => SightingOutcome {
            status: SightingStatus::Created,
            landmark: Some(id),
            nis: None,
            reason: None,
        },
        Err(reason) => f.rejected(id, None, reason),
    };
    Assignment::Outcome { obs: oi, outcome }
}

/// Ages the provisional list after a scan: features that should have been seen in it but were
/// not count a miss, and those past `provisional_max_misses` or `provisional_timeout` go.
/// Returns the tentative landmarks this removed from the state.
/// The scan is robot `r`'s; steps count every robot's.
pub(crate) fn age_provisional(f: &mut EkfSlam, r: usize) -> Vec<LandmarkId> {
    if f.provisional().is_empty() {
        return Vec::new();
    }
    let step = f.stats().steps;
    let policy = f.config().landmarks;
    let region = f.robot_model(r).region;
    let sensor = f.robot_model(r).sensor;
    let pose = f.robot_pose(r);
    let tentative = policy.initiation == Initiation::Tentative;
    let mut forgotten = Vec::new();
    let mut list = std::mem::take(f.provisional_mut());
    list.retain_mut(|p| {
        if p.last_seen == step {
            return true;
        }
        let slot = f.slot(&p.id);
        let position = match slot {
            Some(slot) if tentative => f.landmark_position(slot),
            _ => p.position,
        };
        let in_view = sensor
            .predict(&pose, &position)
            .is_some_and(|pred| expected_in_view(&pred.z, &region));
        if in_view {
            p.misses += 1;
        }
        if p.dormant {
            // Negative information: the robot is back where the anchor should be, and no new
            // name has been merged into it in that many scans. Clutter does not come back.
            let revisited_empty = p.misses > DORMANT_MAX_MISSES;
            if revisited_empty {
                forgotten.push(p.id.clone());
            }
            return !revisited_empty;
        }
        let missed_out = p.misses > policy.provisional_max_misses;
        let timed_out = step.saturating_sub(p.last_seen) > policy.provisional_timeout;
        if tentative
            && slot.is_some()
            && p.sightings >= DORMANT_AFTER_SIGHTINGS
            && timed_out
            && !missed_out
            && !in_view
        {
            // Not seen because it could not be: an anchor the robot may come back to. (A
            // place, outside the state, ages as before.)
            p.dormant = true;
            p.misses = 0;
            return true;
        }
        let keep = !missed_out && !timed_out;
        if !keep && tentative {
            forgotten.push(p.id.clone());
        }
        keep
    });
    *f.provisional_mut() = list;
    let evicted = evict_dormant_over_limit(f, &forgotten);
    forgotten.extend(evicted);
    // Marginalising a landmark out of a Gaussian is dropping its rows and columns: exact.
    forgotten.retain(|id| f.remove_landmark(id));
    forgotten
}

/// Takes the least precise dormant anchors (largest position covariance trace) off the
/// provisional list while there are more than [`dormant_limit`] of them; returns their names,
/// for the caller to marginalise out with the tentative landmarks `leaving` (no longer on the
/// list, so not to be counted confirmed). A bound on the state whatever the clutter: anchors
/// cost what landmarks cost, and the least precise would close the weakest loop.
fn evict_dormant_over_limit(f: &mut EkfSlam, leaving: &[LandmarkId]) -> Vec<LandmarkId> {
    let tentative = f.tentative_slots();
    let confirmed = (tentative.iter().zip(f.landmarks()))
        .filter(|&(&t, lm)| !t && !leaving.contains(&lm.id))
        .count();
    let limit = dormant_limit(confirmed);
    let mut dormant: Vec<(f64, LandmarkId)> = f
        .provisional()
        .iter()
        .filter(|p| p.dormant)
        .filter_map(|p| {
            let spread = f.landmark_covariance(f.slot(&p.id)?).trace();
            Some((spread, p.id.clone()))
        })
        .collect();
    if dormant.len() <= limit {
        return Vec::new();
    }
    dormant.sort_unstable_by(|a, b| b.0.total_cmp(&a.0).then_with(|| a.1.cmp(&b.1)));
    let evicted: Vec<LandmarkId> = dormant
        .drain(..dormant.len() - limit)
        .map(|(_, id)| id)
        .collect();
    f.provisional_mut().retain(|p| !evicted.contains(&p.id));
    evicted
}

/// Scans a dormant anchor may be expected in view without a new name merging into it before it
/// is forgotten: about twice the scans a new name needs to reach [`DORMANT_MERGE_SIGHTINGS`].
/// (5 and 10 measure the same; without the rule, five laps at clutter 3 leave up to 139
/// dormant anchors in the state, with it 45.)
pub const DORMANT_MAX_MISSES: u32 = 10;

/// The most dormant anchors a map of `confirmed` landmarks keeps: as many as the map itself,
/// and at least [`DORMANT_MIN_LIMIT`]. The revisit rule keeps far fewer in a world the robot
/// returns through; this bounds one it never returns to.
pub fn dormant_limit(confirmed: usize) -> usize {
    confirmed.max(DORMANT_MIN_LIMIT)
}

/// The floor of [`dormant_limit`], for a map that has just begun.
pub const DORMANT_MIN_LIMIT: usize = 16;

/// "Should have been seen": comfortably inside range and field of view.
fn expected_in_view(z: &nalgebra::Vector2<f64>, region: &super::config::SensorRegion) -> bool {
    z[0] < 0.9 * region.max_range && z[1].abs() < 0.9 * region.fov / 2.0
}

/// Applies the evidence counter after robot `r`'s scan; returns the names of removed landmarks.
pub(crate) fn prune(f: &mut EkfSlam, r: usize, outcomes: &[SightingOutcome]) -> Vec<LandmarkId> {
    let Some(policy) = f.config().landmarks.prune else {
        return Vec::new();
    };
    let region = f.robot_model(r).region;
    let pose = f.robot_pose(r);
    let sensor = f.robot_model(r).sensor;
    let seen: std::collections::HashSet<&str> = outcomes
        .iter()
        .filter(|o| matches!(o.status, SightingStatus::Updated | SightingStatus::Created))
        .filter_map(|o| o.landmark.as_deref())
        .collect();
    let mut doomed = Vec::new();
    for slot in 0..f.landmarks().len() {
        if seen.contains(f.landmarks()[slot].id.as_str()) {
            continue;
        }
        let Some(pred) = sensor.predict(&pose, &f.landmark_position(slot)) else {
            continue;
        };
        if expected_in_view(&pred.z, &region) {
            let lm = &mut f.landmarks_mut()[slot];
            lm.evidence -= policy.miss;
            if lm.evidence < policy.threshold {
                doomed.push(lm.id.clone());
            }
        }
    }
    for id in &doomed {
        f.remove_landmark(id);
    }
    f.stats_mut().pruned += doomed.len() as u64;
    doomed
}
