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
//! Pruning keeps Thrun's evidence counter per landmark: up on each sighting, down in each scan
//! where the landmark should have been seen (predicted well inside range and field of view) but
//! was not. A landmark whose counter falls below the threshold is removed and the state
//! compacted.

use nalgebra::{Matrix2, Vector2};
use serde::{Deserialize, Serialize};

use super::association::Assignment;
use super::chi2;
use super::config::SignatureMode;
use super::filter::{EkfSlam, SightingOutcome, SightingStatus};
use super::measurement::Observation;

/// A feature seen but not yet in the state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Provisional {
    /// Name it will keep when confirmed.
    pub id: String,
    /// Estimated world position.
    pub position: Vector2<f64>,
    /// Covariance of that estimate.
    pub covariance: Matrix2<f64>,
    /// Consistent sightings so far.
    pub sightings: u32,
    /// Step count at the last sighting.
    pub last_seen: u64,
    /// Label, when signatures are labels.
    pub label: Option<f64>,
}

/// Settles sightings that matched no landmark: provisional, confirmed or created.
pub(crate) fn new_features(
    f: &mut EkfSlam,
    obs: &[Observation],
    fresh: &[usize],
) -> Vec<Assignment> {
    let step = f.stats().steps;
    let timeout = f.config().landmarks.provisional_timeout;
    f.provisional_mut()
        .retain(|p| step.saturating_sub(p.last_seen) <= timeout);
    let confirm_after = f.config().landmarks.confirm_after.max(1);
    let gate = chi2::quantile(f.config().association.match_gate, 2);
    let label_mode = f.config().signature == SignatureMode::Label;
    let mut taken = vec![false; f.provisional().len()];
    let mut out = Vec::with_capacity(fresh.len());
    for &oi in fresh {
        let o = &obs[oi];
        let pose = f.pose();
        let sensor = f.config().sensor;
        let placed = sensor.place(&pose, o.range, o.bearing);
        let cov = placed.g_robot * f.pose_covariance() * placed.g_robot.transpose()
            + placed.g_z * sensor.noise() * placed.g_z.transpose();
        // Nearest provisional feature, each taken at most once per scan.
        let mut best: Option<(usize, f64)> = None;
        for (k, p) in f.provisional().iter().enumerate() {
            if taken[k] || (label_mode && p.label.is_some() && p.label != o.signature) {
                continue;
            }
            let e = placed.m - p.position;
            let Some(ch) = (cov + p.covariance).cholesky() else {
                continue;
            };
            let d2 = e.dot(&ch.solve(&e));
            if d2 <= gate && best.is_none_or(|b| d2 < b.1) {
                best = Some((k, d2));
            }
        }
        let count = best.map_or(1, |(k, _)| f.provisional()[k].sightings + 1);
        if count >= confirm_after {
            let id = best.map(|(k, _)| f.provisional_mut().remove(k).id);
            if let Some((k, _)) = best {
                taken.remove(k);
            }
            let outcome = match f.add_landmark(id, o) {
                Ok(id) => SightingOutcome {
                    status: SightingStatus::Created,
                    landmark: Some(id),
                    nis: best.map(|b| b.1),
                    reason: None,
                },
                Err(reason) => f.rejected(None, None, reason),
            };
            out.push(Assignment::Outcome { obs: oi, outcome });
            continue;
        }
        let id = match best {
            Some((k, d2)) => {
                taken[k] = true;
                let p = &mut f.provisional_mut()[k];
                // Fuse the two position estimates (information form), ignoring their
                // correlation through the pose: it only steers the gate, never the state.
                let (Some(a), Some(b)) = (p.covariance.try_inverse(), cov.try_inverse()) else {
                    continue;
                };
                let info = a + b;
                if let Some(c) = info.try_inverse() {
                    p.position = c * (a * p.position + b * placed.m);
                    p.covariance = c;
                }
                p.sightings += 1;
                p.last_seen = step;
                let _ = d2;
                p.id.clone()
            }
            None => {
                let id = f.fresh_provisional_id();
                let label = if label_mode { o.signature } else { None };
                f.provisional_mut().push(Provisional {
                    id: id.clone(),
                    position: placed.m,
                    covariance: cov,
                    sightings: 1,
                    last_seen: step,
                    label,
                });
                taken.push(true);
                id
            }
        };
        out.push(Assignment::Outcome {
            obs: oi,
            outcome: SightingOutcome {
                status: SightingStatus::Provisional,
                landmark: Some(id),
                nis: None,
                reason: None,
            },
        });
    }
    out
}

/// Applies the evidence counter after a scan; returns the names of removed landmarks.
pub(crate) fn prune(f: &mut EkfSlam, outcomes: &[SightingOutcome]) -> Vec<String> {
    let Some(policy) = f.config().landmarks.prune else {
        return Vec::new();
    };
    let region = f.config().region;
    let pose = f.pose();
    let sensor = f.config().sensor;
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
        // "Should have been seen": comfortably inside range and field of view.
        let expected =
            pred.z[0] < 0.9 * region.max_range && pred.z[1].abs() < 0.9 * region.fov / 2.0;
        if expected {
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
