//! The smoothed path of a fixed-lag smoother by stochastic cloning.
//!
//! The filter keeps a robot's last keyframe poses as clones in its state (see
//! [`super::SmootherConfig`]); every update corrects them, so a clone's estimate is the
//! smoothed pose of its keyframe given everything seen until the clone is recycled. The poses
//! between two keyframes `a` and `b` are not in the state: each is carried along with the
//! correction of its keyframes. With `F` the filtered (online) pose and `S` the smoothed one,
//! a step at `t` with filtered pose `F_t` gets
//!
//! ```text
//! A = S_a ⊕ (F_a⁻¹ ⊕ F_t)      B = S_b ⊕ (F_b⁻¹ ⊕ F_t)      S_t = (1 − α) A + α B
//! α = (t − t_a) / (t_b − t_a)   (headings blended the short way round)
//! ```
//!
//! so the path keeps the filter's relative motion and bends to meet both corrected keyframes.

use super::geometry::{wrap_angle, Pose2};
use serde::{Deserialize, Serialize};

/// A keyframe: where the filter had the robot when it was cloned, and where the smoother has
/// it now (final once its slot is recycled).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Keyframe {
    /// When it was taken (the step's stamp, or any clock the path's points share) \[s\].
    pub t: f64,
    /// The filtered pose at `t`: what the clone started as.
    pub filtered: Pose2,
    /// The clone's estimate now.
    pub smoothed: Pose2,
}

impl Keyframe {
    /// `S_k ⊕ (F_k⁻¹ ⊕ f)`: the filtered pose `f` moved by this keyframe's correction.
    pub fn carry(&self, f: &Pose2) -> Pose2 {
        self.smoothed.compose(&self.filtered.between(f))
    }
}

/// The smoothed pose of a step at `t` with filtered pose `f`, between keyframes `a` and `b`
/// (`a.t ≤ t ≤ b.t`); `b` may be `None` after the newest keyframe, and then `a` alone
/// carries it.
pub fn smoothed_between(a: &Keyframe, b: Option<&Keyframe>, t: f64, f: &Pose2) -> Pose2 {
    let pa = a.carry(f);
    let Some(b) = b else { return pa };
    let pb = b.carry(f);
    let span = b.t - a.t;
    let w = if span > 0.0 {
        ((t - a.t) / span).clamp(0.0, 1.0)
    } else {
        0.0
    };
    Pose2::new(
        pa.x + w * (pb.x - pa.x),
        pa.y + w * (pb.y - pa.y),
        pa.theta + w * wrap_angle(pb.theta - pa.theta),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uncorrected_keyframes_leave_the_path_alone() {
        let a = Keyframe {
            t: 0.0,
            filtered: Pose2::new(1.0, 2.0, 0.3),
            smoothed: Pose2::new(1.0, 2.0, 0.3),
        };
        let b = Keyframe {
            t: 1.0,
            filtered: Pose2::new(2.0, 2.5, 0.5),
            smoothed: Pose2::new(2.0, 2.5, 0.5),
        };
        let f = Pose2::new(1.4, 2.2, 0.4);
        let s = smoothed_between(&a, Some(&b), 0.4, &f);
        assert!((s.x - f.x).abs() < 1e-12 && (s.y - f.y).abs() < 1e-12);
        assert!((s.theta - f.theta).abs() < 1e-12);
    }

    #[test]
    fn a_step_meets_each_keyframe_at_its_time() {
        let a = Keyframe {
            t: 0.0,
            filtered: Pose2::new(0.0, 0.0, 0.0),
            smoothed: Pose2::new(0.1, -0.2, 0.05),
        };
        let b = Keyframe {
            t: 2.0,
            filtered: Pose2::new(2.0, 0.0, 0.0),
            smoothed: Pose2::new(1.8, 0.3, -0.1),
        };
        let at_a = smoothed_between(&a, Some(&b), 0.0, &a.filtered);
        assert!((at_a.x - 0.1).abs() < 1e-12 && (at_a.theta - 0.05).abs() < 1e-12);
        let at_b = smoothed_between(&a, Some(&b), 2.0, &b.filtered);
        assert!((at_b.x - 1.8).abs() < 1e-12 && (at_b.y - 0.3).abs() < 1e-12);
        assert!((at_b.theta + 0.1).abs() < 1e-12);
        // After the newest keyframe, its correction alone: a rigid move of the filtered path.
        let f = Pose2::new(3.0, 0.0, 0.0);
        let s = smoothed_between(&b, None, 3.0, &f);
        let want = b.smoothed.compose(&Pose2::new(1.0, 0.0, 0.0));
        assert!((s.x - want.x).abs() < 1e-12 && (s.y - want.y).abs() < 1e-12);
    }
}
