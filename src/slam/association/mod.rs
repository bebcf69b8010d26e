//! Data association for sightings without a landmark name (Thrun §10.3; Neira & Tardós 2001).
//!
//! **Candidates.** Only landmarks whose mean could be in the sensor's range and field of view
//! (with a margin for their uncertainty) are considered. The innovation covariance of any
//! sighting of candidate `j` needs only the 5×5 block of P over the robot and `j`:
//! `S_j = H P[C,C] Hᵀ + Q`, O(1), and it does not depend on the sighting, so it is factored once
//! per candidate. A sighting is tested only against the candidates whose gate box, the range and
//! bearing within which `d²` can be inside the gate at all (`|ν_k| ≤ √(t·S_kk)`), contains it;
//! the candidates are sorted by predicted bearing so that finding them costs a binary search,
//! not a pass over every landmark.
//!
//! **Nearest (maximum likelihood) with mutual exclusion.** Pairs with Mahalanobis distance
//! `d²_ij = νᵀ S⁻¹ ν` inside the match gate are candidates; the scan's assignment minimises the
//! total negative log-likelihood `Σ d²_ij + ln det S_ij` jointly (Hungarian algorithm), each
//! sighting taking at most one landmark and each landmark at most one sighting. The assignment
//! decomposes over the connected components of the gate graph (sightings and landmarks joined by
//! gated pairs), which are solved one by one, usually a single pair each. A sighting left
//! unassigned starts a new landmark when it lies beyond the new-landmark gate of every landmark
//! still free, and is dropped as ambiguous otherwise.
//!
//! **JCBB.** Branch and bound over the sightings: each is paired with an individually compatible
//! landmark or left unpaired; a hypothesis survives only while its *joint* innovation
//! `νᵀ C⁻¹ ν` (C the full stacked innovation covariance, with every landmark-landmark and
//! robot-landmark cross term) passes `χ²(match_gate, 2·pairs)`, plus, with the clutter-aware
//! gate (tentative initiation), the amount by which each pairing's individual gate was widened
//! past the fixed one. The hypothesis with the most
//! pairings wins, ties broken by the smaller joint distance. The joint distance is kept
//! incrementally along the search path: pairing one more sighting adds two rows to the Cholesky
//! factor of C, O(p²) for a hypothesis of p pairings instead of O(p³) for a fresh factorisation.
//!
//! **The work budget.** However many sightings a step holds (up to the server's limit) and
//! however close together they lie, association does a bounded amount of work, counted in
//! operations, never by a clock, so that replaying a step decides exactly as it was decided the
//! first time. Work is counted in *units*, roughly one floating-point multiply-add each: a gate
//! box test costs [`PAIR_TEST_COST`], a Mahalanobis distance [`PAIR_COST`], pairing one more
//! sighting to a JCBB hypothesis of p pairings `48p + 4p² + 32`, ordering a sighting's `n`
//! candidates for the search `n(1 + log₂ n)`, an assignment over a component
//! of `n` sightings and `k` landmarks `2n²(n + k)`. Each stage has its own allowance per step:
//!
//! - gating against the map, [`GATE_BUDGET`]: sightings are gated in input order, and those the
//!   allowance does not reach are not associated at all;
//! - the search (JCBB, also bounded by [`JCBB_NODE_LIMIT`] nodes) or the assignment (nearest),
//!   [`SEARCH_BUDGET`]. A JCBB search that runs out keeps its best complete hypothesis; if it
//!   reached none, the sightings its path had decided keep the path's pairings. An assignment
//!   component too large for what is left is not solved;
//! - provisional features, [`PROVISIONAL_BUDGET`]: gating the step's fresh sightings against the
//!   provisional list and assigning them, as above.
//!
//! A sighting left undecided by the search is still matched when that is unambiguous: it has
//! exactly one free landmark inside its match gate and no other sighting of the step has that
//! landmark inside its gate. Every other undecided sighting is `ambiguous` with the reason
//! [`RejectReason::AssociationBudget`]: it neither updates a landmark nor creates one, which at
//! worst loses a sighting, where a guess could corrupt the map. At 1000 landmarks in view a step
//! of 2000 sightings, all in each other's gates, finishes association in a few tens of
//! milliseconds (`benches/association.rs`).

use super::chi2;
use super::config::AssociationMode;
use super::filter::{EkfSlam, RejectReason, SightingOutcome, SightingStatus};
use super::landmarks;
use super::measurement::Observation;

mod assignment;
mod gating;
mod jcbb;
#[cfg(test)]
mod tests;

pub(crate) use assignment::optimal_assignment;
use gating::{candidates, clutter_log_density, gate, nis_scale, Pair, Thresholds};
use jcbb::jcbb;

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

/// What association decided for one unnamed sighting, before anything is applied.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Decision {
    /// A sighting of the landmark in `slot`.
    Match(usize),
    /// No landmark still free lies inside its new-landmark gate: a new feature.
    New,
    /// A free landmark lies between its match and new-landmark gates: dropped.
    Ambiguous {
        /// The closest such landmark's squared Mahalanobis distance.
        nis: f64,
    },
    /// The step's work budget ran out before it was decided: dropped
    /// ([`RejectReason::AssociationBudget`]).
    OverBudget,
}

/// Largest number of JCBB nodes explored per scan before the best found so far is taken.
pub const JCBB_NODE_LIMIT: usize = 50_000;

/// Work units per step for gating sightings against the map's candidates: ~370 k Mahalanobis
/// distances, a few milliseconds. A scan as it should look (each sighting in the box of a
/// landmark or two) uses a few thousand; 2000 sightings among 1000 landmarks all inside each
/// other's gates get the first ~330 sightings gated.
pub const GATE_BUDGET: u64 = 12_000_000;

/// Work units per step for the JCBB search or the nearest-neighbour assignment. 20 M units let
/// JCBB build a jointly compatible hypothesis of ~230 pairings, or solve an assignment of ~170
/// sightings that all compete for the same landmarks; ordinary scans use a tiny fraction.
pub const SEARCH_BUDGET: u64 = 20_000_000;

/// Work units per step for matching fresh sightings to provisional features.
pub const PROVISIONAL_BUDGET: u64 = 10_000_000;

/// Units of one gate box test (a sighting against a candidate's range and bearing bounds).
pub const PAIR_TEST_COST: u64 = 4;

/// Units of one Mahalanobis distance of a sighting to a landmark (or provisional feature).
pub const PAIR_COST: u64 = 32;

/// Units of pairing one more sighting to a JCBB hypothesis of `p` pairings: its cross
/// covariances with the `p` pairings (~48 multiply-adds each), two rows of forward
/// substitution against the `2p × 2p` Cholesky factor (`4p²`) and the new diagonal block.
pub(super) fn extension_cost(p: usize) -> u64 {
    let p = p as u64;
    48 * p + 4 * p * p + 32
}

/// Units of sorting a sighting's `n` gated candidates by distance for the JCBB search.
pub(super) fn sort_cost(n: usize) -> u64 {
    let n = n as u64;
    n * (1 + u64::from(64 - n.leading_zeros()))
}

/// Units of an optimal assignment of `n` sightings to `k` targets: the Hungarian algorithm
/// over `n` rows and `k + n` columns visits at most `n²(k + n)` cells, two units each.
pub(super) fn assignment_cost(n: usize, k: usize) -> u64 {
    let (n, k) = (n as u64, k as u64);
    2u64.saturating_mul(n)
        .saturating_mul(n)
        .saturating_mul(n + k)
}

/// The work units left to one stage of one step's association.
#[derive(Debug, Clone)]
pub(crate) struct Budget {
    left: u64,
}

impl Budget {
    pub(crate) fn new(units: u64) -> Self {
        Budget { left: units }
    }

    /// Takes `units` if that many are left and says whether it did; a refused request takes
    /// nothing, so the decision does not depend on how the work was split.
    #[must_use]
    pub(crate) fn spend(&mut self, units: u64) -> bool {
        if units <= self.left {
            self.left -= units;
            true
        } else {
            false
        }
    }
}

/// The outcome of a sighting left undecided when the work budget ran out.
pub(crate) fn over_budget() -> SightingOutcome {
    SightingOutcome {
        status: SightingStatus::Ambiguous,
        landmark: None,
        nis: None,
        reason: Some(RejectReason::AssociationBudget),
    }
}

/// Associates robot `r`'s unnamed sightings `unnamed` (indices into `obs`) at its pose.
pub(crate) fn associate(
    f: &mut EkfSlam,
    r: usize,
    obs: &[Observation],
    unnamed: &[usize],
) -> Vec<Assignment> {
    let decisions = decide_staged(f, r, obs, unnamed);
    let mut out = Vec::with_capacity(unnamed.len());
    let mut fresh = Vec::new();
    let mut dropped = Vec::new();
    for (&oi, d) in unnamed.iter().zip(decisions) {
        match d {
            Decision::Match(slot) => out.push(Assignment::Match { obs: oi, slot }),
            Decision::New => fresh.push(oi),
            Decision::Ambiguous { nis } => dropped.push((oi, nis)),
            Decision::OverBudget => out.push(Assignment::Outcome {
                obs: oi,
                outcome: over_budget(),
            }),
        }
    }
    // Ambiguous drops may mark a place (tentative initiation); new features go through the
    // provisional list (which may confirm them into the state).
    let mut budget = Budget::new(PROVISIONAL_BUDGET);
    out.extend(landmarks::ambiguous_drops(f, r, obs, &dropped, &mut budget));
    out.extend(landmarks::new_features(f, r, obs, &fresh, &mut budget));
    out
}

/// [`decide`], in two stages when the map holds tentative landmarks
/// ([`crate::slam::Initiation::Tentative`]): the confirmed map first, as if the tentative ones
/// were not there, then the sightings it left unmatched (new, or ambiguous) against the
/// tentative landmarks alone. A tentative landmark so takes only what the map cannot claim, as
/// a provisional feature would: one started next to a landmark (from clutter, or from a
/// sighting the landmark's gate missed) cannot split that landmark's sightings with it and
/// become its lasting twin. A sighting the confirmed map found ambiguous stays so unless a
/// tentative landmark matches it: that is how a feature started at a place of repeated
/// ambiguous drops ([`landmarks::ambiguous_drops`]) is seen again.
fn decide_staged(f: &EkfSlam, r: usize, obs: &[Observation], unnamed: &[usize]) -> Vec<Decision> {
    if f.provisional().is_empty()
        || f.config().landmarks.initiation != crate::slam::Initiation::Tentative
    {
        return decide(f, r, obs, unnamed);
    }
    let tentative = f.tentative_slots();
    if !tentative.iter().any(|&t| t) {
        return decide(f, r, obs, unnamed);
    }
    let confirmed: Vec<bool> = tentative.iter().map(|t| !t).collect();
    let mut decisions = decide_among(f, r, obs, unnamed, Some(&confirmed));
    let left: Vec<usize> = (0..unnamed.len())
        .filter(|&i| matches!(decisions[i], Decision::New | Decision::Ambiguous { .. }))
        .collect();
    if left.is_empty() {
        return decisions;
    }
    let second: Vec<usize> = left.iter().map(|&i| unnamed[i]).collect();
    for (i, d) in left
        .into_iter()
        .zip(decide_among(f, r, obs, &second, Some(&tentative)))
    {
        decisions[i] = match (decisions[i], d) {
            (Decision::Ambiguous { nis }, Decision::New) => Decision::Ambiguous { nis },
            (Decision::Ambiguous { nis: a }, Decision::Ambiguous { nis: b }) => {
                Decision::Ambiguous { nis: a.min(b) }
            }
            (_, d) => d,
        };
    }
    decisions
}

/// Decides robot `r`'s unnamed sightings `unnamed` (indices into `obs`) against the map, one
/// decision per sighting in order, within the work budget. Changes nothing: creating the new
/// features and applying the matches is the caller's.
pub fn decide(f: &EkfSlam, r: usize, obs: &[Observation], unnamed: &[usize]) -> Vec<Decision> {
    decide_among(f, r, obs, unnamed, None)
}

/// [`decide`] against the landmarks `among` marks (all when `None`).
fn decide_among(
    f: &EkfSlam,
    r: usize,
    obs: &[Observation],
    unnamed: &[usize],
    among: Option<&[bool]>,
) -> Vec<Decision> {
    let match_gate = f.config().association.match_gate;
    let match_t = chi2::quantile(match_gate, 2);
    let new_t = chi2::quantile(f.config().association.new_landmark_gate, 2);
    let cands = candidates(f, r, match_t.max(new_t), among);
    let clutter = clutter_log_density(f, r);
    let gated = gate(
        f,
        obs,
        unnamed,
        &cands,
        Thresholds {
            match_t,
            new_t,
            clutter,
            nis_scale: nis_scale(f),
        },
        &mut Budget::new(GATE_BUDGET),
    );
    let mut search = Budget::new(SEARCH_BUDGET);
    let k = gated.complete;
    let (mut chosen, mut undecided) = match f.config().association.mode {
        AssociationMode::Jcbb => jcbb(f, r, obs, unnamed, &gated.matches, &cands, &mut search),
        _ => {
            let triples: Vec<(usize, usize, f64)> = gated
                .matches
                .iter()
                .enumerate()
                .flat_map(|(i, ps)| ps.iter().map(move |p| (i, p.slot, p.cost)))
                .collect();
            optimal_assignment(k, &triples, match_t, &mut search)
        }
    };
    let slots = f.landmarks().len();
    settle_unambiguous(slots, &gated.matches, &mut chosen, &mut undecided);
    // A sighting left unassigned is new only if no landmark that is still free this scan lies
    // inside its new-landmark gate: a landmark another sighting took (mutual exclusion) cannot
    // be what this one saw, so it must not make this one "ambiguous".
    let taken = taken_slots(slots, &chosen);
    (0..unnamed.len())
        .map(|i| {
            if i >= k || undecided[i] {
                return Decision::OverBudget;
            }
            if let Some(slot) = chosen[i] {
                return Decision::Match(slot);
            }
            let closest_free = gated.near[i]
                .iter()
                .filter(|&&(slot, _)| !taken[slot])
                .map(|&(_, d2)| d2)
                .fold(f64::INFINITY, f64::min);
            if closest_free.is_infinite() {
                Decision::New
            } else {
                Decision::Ambiguous { nis: closest_free }
            }
        })
        .collect()
}

/// The cheap fallback for sightings the search left undecided: such a sighting takes the one
/// free landmark inside its match gate when no other sighting has that landmark inside its
/// gate; with no free landmark in its gate it is decided as unmatched (new or ambiguous by the
/// usual rule). Every other undecided sighting stays undecided.
fn settle_unambiguous(
    slots: usize,
    matches: &[Vec<Pair>],
    chosen: &mut [Option<usize>],
    undecided: &mut [bool],
) {
    if !undecided.iter().any(|&u| u) {
        return;
    }
    let mut claims = vec![0u32; slots];
    for p in matches.iter().flatten() {
        claims[p.slot] += 1;
    }
    let taken = taken_slots(slots, chosen);
    for (i, ps) in matches.iter().enumerate() {
        if !undecided[i] {
            continue;
        }
        let mut free = ps.iter().filter(|p| !taken[p.slot]);
        match (free.next(), free.next()) {
            (None, _) => undecided[i] = false,
            (Some(p), None) if claims[p.slot] == 1 => {
                chosen[i] = Some(p.slot);
                undecided[i] = false;
            }
            _ => {}
        }
    }
}

/// Which of `slots` landmark slots a sighting has been matched to.
pub(super) fn taken_slots(slots: usize, chosen: &[Option<usize>]) -> Vec<bool> {
    let mut taken = vec![false; slots];
    for &slot in chosen.iter().flatten() {
        taken[slot] = true;
    }
    taken
}
