//! Loop closures confirmed by a second sighting (tentative initiation, issue #16).
//!
//! A sighting matched to a landmark far more precise than the robot closes a loop: it pulls
//! the whole pose, and every landmark placed since, toward that landmark. When the robot is
//! that uncertain its gate is wide, and one clutter return inside it closes the loop at the
//! wrong place; the robot is then confident and wrong, and the map it builds from there on is
//! doubled (random worlds at clutter 3 over five laps: 8 of 50 filters diverged, pose NEES
//! 300–4000). Clutter does not repeat itself at one place; a landmark does. So such a sighting
//! is held, not applied, and the match is made only when the same robot's next scans (within
//! [`CLOSURE_CONFIRM_SCANS`]) match the same landmark again at the same place: the two
//! sightings, taken a step apart, share the robot's error and differ by the sensor's noise
//! alone, and the second must be inside the session's match gate (not the clutter-widened
//! one). The held sighting updates nothing; the confirming one is applied as any match.

use nalgebra::Matrix2;
use serde::{Deserialize, Serialize};

use super::{EkfSlam, LandmarkId, SightingOutcome, SightingStatus};
use crate::slam::chi2;
use crate::slam::config::Initiation;
use crate::slam::measurement::Observation;

/// A sighting held back because alone it would have closed a loop.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeldClosure {
    /// The robot that saw it.
    pub robot: usize,
    /// The landmark it was matched to.
    pub landmark: LandmarkId,
    /// That robot's scans left in which a second sighting may confirm it.
    pub scans_left: u32,
    /// Where it placed the landmark, from the robot's estimate then \[m\].
    pub at: [f64; 2],
}

/// A match closes a loop when its landmark's position variance (trace) is under this share of
/// the robot's: the sighting would then mostly move the robot. (Measured 0.05 / 0.1 / 0.25 /
/// 0.5 on random worlds: 0.1 gains in every kind of world measured, 0.25 and 0.5 lose worlds
/// where closures are clean.)
pub const CLOSURE_PRECISION_RATIO: f64 = 0.1;

/// The robot's scans after a held sighting in which a second sighting may confirm its match.
pub const CLOSURE_CONFIRM_SCANS: u32 = 2;

impl EkfSlam {
    /// Whether robot `r`'s sighting `o`, matched by association to `slot`, is held back as an
    /// unconfirmed loop closure: returns its (ambiguous) outcome then, and `None` when the match
    /// is to be applied, either because it closes no loop or because it confirms a held one.
    pub(super) fn hold_closure(
        &mut self,
        r: usize,
        slot: usize,
        o: &Observation,
    ) -> Option<SightingOutcome> {
        let policy = self.config.landmarks;
        if policy.initiation != Initiation::Tentative || policy.confirm_after <= 1 {
            return None;
        }
        let landmark_var = self.landmark_covariance(slot).trace();
        let robot_var = self.robot_covariance(r).fixed_view::<2, 2>(0, 0).trace();
        if landmark_var >= CLOSURE_PRECISION_RATIO * robot_var {
            return None;
        }
        let sensor = self.robots[r].sensor;
        let placed = sensor.place(&self.robot_pose(r), o.range, o.bearing);
        // Two sightings a step apart differ by the sensor's noise of each.
        let spread: Matrix2<f64> =
            2.0 * placed.g_z * sensor.noise(o.range) * placed.g_z.transpose();
        let match_gate = self.config.association.match_gate;
        let id = self.landmarks[slot].id.clone();
        let same = |h: &HeldClosure| h.robot == r && h.landmark == id;
        if let Some(k) = self.held_closures.iter().position(same) {
            // Confirmed, it is applied; not, this sighting is held in its stead.
            let h = self.held_closures.remove(k);
            let d = placed.m - nalgebra::Vector2::new(h.at[0], h.at[1]);
            let same_place = spread
                .cholesky()
                .is_some_and(|ch| d.dot(&ch.solve(&d)) <= chi2::quantile(match_gate, 2));
            // And it closes the loop only inside the fixed match gate: the clutter-widened one
            // weighs a landmark against clutter, not against a landmark never mapped beside
            // it, which a closure at the edge of the range meets (random worlds without
            // clutter: a landmark first seen 1.7 m from one mapped a lap before, at d² 12,
            // closed the loop there and the pose NEES went to 207).
            let confirmed = same_place
                && self
                    .nis(r, slot, o)
                    .is_ok_and(|(nis, dof)| nis <= chi2::quantile(match_gate, dof));
            if confirmed {
                return None;
            }
        }
        self.held_closures.push(HeldClosure {
            robot: r,
            landmark: id,
            scans_left: CLOSURE_CONFIRM_SCANS,
            at: [placed.m.x, placed.m.y],
        });
        Some(SightingOutcome {
            status: SightingStatus::Ambiguous,
            landmark: None,
            nis: None,
            reason: None,
        })
    }

    /// Starts robot `r`'s scan: its held sightings have one scan fewer left, and those with
    /// none go.
    pub(super) fn age_held_closures(&mut self, r: usize) {
        self.held_closures.retain_mut(|h| {
            if h.robot != r {
                return true;
            }
            let alive = h.scans_left > 0;
            h.scans_left = h.scans_left.saturating_sub(1);
            alive
        });
    }

    /// Sightings held back as unconfirmed loop closures, waiting for their second sighting.
    pub fn held_closures(&self) -> &[HeldClosure] {
        &self.held_closures
    }
}
