//! Stochastic clones for the fixed-lag smoother: each robot's ring of keyframe slots, and the
//! O(n) copy of a pose into a slot (see [`crate::slam::SmootherConfig`]).

use serde::{Deserialize, Serialize};

use super::{EkfSlam, KeyframeTaken};
use crate::slam::config::KEYFRAME_TOLERANCE;
use crate::slam::geometry::Pose2;

/// One robot's ring of keyframe slots: which slot is oldest and when the next keyframe is due.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct CloneRing {
    /// Control time since the start: the sum of the robot's controls' `dt` \[s\].
    pub clock: f64,
    /// `clock` at the newest keyframe.
    pub last: f64,
    /// The slot the next keyframe goes to: the oldest one once all are filled.
    pub next: usize,
    /// Slots holding a keyframe. Slot 0 holds the initial pose; the others start as copies of
    /// it that stand for no keyframe.
    pub filled: usize,
}

impl EkfSlam {
    /// The estimate of robot `r`'s clone slot `k`: the pose the robot had when the keyframe
    /// was taken, as corrected by every update since.
    pub fn clone_pose(&self, r: usize, k: usize) -> Pose2 {
        let o = self.layout.clone(r, k);
        let m = self.state.mean();
        Pose2::new(m[o], m[o + 1], m[o + 2])
    }

    /// Robot `r`'s keyframe ring, with a smoother.
    pub fn clone_ring(&self, r: usize) -> Option<&CloneRing> {
        self.clones.get(r)
    }

    /// Clones robot `r`'s pose into its slot `k`, marginalising what the slot held: the slot's
    /// rows and columns become copies of the pose's (`P_cc = P_rr`, `P_cr = P_rr`,
    /// `P_cx = P_rx`). O(n).
    pub fn clone_into(&mut self, r: usize, k: usize) {
        let (o, c) = (self.layout.robot(r), self.layout.clone(r, k));
        let n = self.state.dim();
        for i in 0..3 {
            let v = self.state.mean()[o + i];
            self.state.mean_mut()[c + i] = v;
        }
        for i in (0..n).filter(|i| !(c..c + 3).contains(i)) {
            for a in 0..3 {
                let v = self.state.p(o + a, i);
                self.state.set_sym(c + a, i, v);
            }
        }
        for a in 0..3 {
            for b in 0..3 {
                let v = self.state.p(o + a, o + b);
                self.state.set_sym(c + a, c + b, v);
            }
        }
    }

    /// Advances robot `r`'s keyframe clock by `dt` and, once a keyframe is due, clones the pose
    /// into the oldest slot.
    pub(super) fn keyframe(&mut self, r: usize, dt: f64) -> Option<KeyframeTaken> {
        let smoother = self.config.smoother?;
        let slots = self.layout.clone_slots();
        let ring = self.clones.get_mut(r)?;
        ring.clock += dt;
        let every = if smoother.on_time {
            smoother.keyframe_every * (1.0 - KEYFRAME_TOLERANCE)
        } else {
            smoother.keyframe_every
        };
        if ring.clock - ring.last < every {
            return None;
        }
        let ring = *ring;
        let retired = (ring.filled == slots).then(|| self.clone_pose(r, ring.next));
        self.clone_into(r, ring.next);
        self.clones[r] = CloneRing {
            last: ring.clock,
            next: (ring.next + 1) % slots,
            filled: (ring.filled + 1).min(slots),
            ..ring
        };
        Some(KeyframeTaken {
            slot: ring.next,
            retired,
        })
    }
}
