//! Where each component of the joint state sits.
//!
//! ```text
//! [ pose_0 … pose_{R−1} | clones of robot 0 (slot 0 … S−1) … clones of robot R−1 | calibration_0 … calibration_{R−1} | landmark 0 … ]
//!   3 each                 3 each                                                     c each                              d each
//! ```
//!
//! `R` robots (one for a single-robot filter: a fleet of one), `S` keyframe clones per robot
//! (0 without a smoother), `c` odometry calibration components per robot (0 without
//! calibration, else `[ε_v, ε_ω, b_ω]`, see [`super::config::OdometryCalibration`]) and `d`
//! components per landmark (2, or 3 with the signature as state). The poses and clones are all
//! `[x, y, θ]` blocks, so every heading the filter wraps is at `3b + 2` for block `b` before
//! the calibration and the landmarks.
//!
//! Every offset, size and label of the state comes from here; nothing else does arithmetic on
//! state indices. A split of the landmarks into an active and a passive part goes in as a
//! mapping behind [`StateLayout::landmark`], without touching its callers.

use super::config::{FilterConfig, CALIBRATION_DIM};

/// Components of a pose or a clone: `x`, `y`, `θ`.
pub const POSE_DIM: usize = 3;

/// The shape of a filter's state: fixed at creation except for the number of landmarks, which
/// the filter passes in where it matters.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StateLayout {
    /// Robots, in state order.
    robots: usize,
    /// Keyframe clone slots per robot.
    clone_slots: usize,
    /// Calibration components per robot.
    calibration_dim: usize,
    /// Components per landmark.
    landmark_dim: usize,
}

impl StateLayout {
    /// The layout of `robots` robots (at least one) under `config`.
    pub fn new(config: &FilterConfig, robots: usize) -> Self {
        Self {
            robots,
            clone_slots: config.clone_slots(),
            calibration_dim: config.calibration_dim(),
            landmark_dim: config.landmark_dim(),
        }
    }

    /// Number of robots.
    #[inline]
    pub fn robots(&self) -> usize {
        self.robots
    }

    /// Keyframe clone slots per robot.
    #[inline]
    pub fn clone_slots(&self) -> usize {
        self.clone_slots
    }

    /// Components per landmark: 2 (`x`, `y`), or 3 with the signature `s` as state.
    #[inline]
    pub fn landmark_dim(&self) -> usize {
        self.landmark_dim
    }

    /// State index of robot `r`'s `x` (then `y`, `θ`).
    #[inline]
    pub fn robot(&self, r: usize) -> usize {
        POSE_DIM * r
    }

    /// State index of the `x` of robot `r`'s clone slot `k` (then `y`, `θ`).
    #[inline]
    pub fn clone(&self, r: usize, k: usize) -> usize {
        debug_assert!(k < self.clone_slots);
        POSE_DIM * self.robots + POSE_DIM * (r * self.clone_slots + k)
    }

    /// Calibration components per robot: 0, or [`CALIBRATION_DIM`].
    #[inline]
    pub fn calibration_dim(&self) -> usize {
        self.calibration_dim
    }

    /// State index of robot `r`'s calibration block (`ε_v`, then `ε_ω`, `b_ω`); only with
    /// calibration.
    #[inline]
    pub fn calibration(&self, r: usize) -> usize {
        debug_assert!(self.calibration_dim > 0);
        POSE_DIM * self.robots * (1 + self.clone_slots) + self.calibration_dim * r
    }

    /// State index of the first landmark component: the size of everything before the map.
    #[inline]
    pub fn landmarks_start(&self) -> usize {
        (POSE_DIM * (1 + self.clone_slots) + self.calibration_dim) * self.robots
    }

    /// State index of the first component of landmark `slot`.
    #[inline]
    pub fn landmark(&self, slot: usize) -> usize {
        self.landmarks_start() + self.landmark_dim * slot
    }

    /// The state dimension with `landmarks` landmarks. Saturates instead of overflowing, so it
    /// can size-guard untrusted settings.
    pub fn dim(&self, landmarks: usize) -> usize {
        let head = POSE_DIM
            .saturating_mul(self.clone_slots.saturating_add(1))
            .saturating_add(self.calibration_dim)
            .saturating_mul(self.robots);
        head.saturating_add(self.landmark_dim.saturating_mul(landmarks))
    }

    /// The state indices of every heading (each pose's and clone's `θ`), in state order: the
    /// components an update wraps to (−π, π].
    pub fn headings(&self) -> impl Iterator<Item = usize> {
        (0..self.robots * (1 + self.clone_slots)).map(|b| POSE_DIM * b + 2)
    }

    /// A label per state component: `{robot}.x`, `{robot}.clone{k}.theta`, `{landmark}.y`,
    /// `{landmark}.s`, … with `robots[r]` the prefix of robot `r`'s components.
    pub fn labels<'a>(
        &self,
        robots: &[String],
        landmarks: impl Iterator<Item = &'a str>,
    ) -> Vec<String> {
        debug_assert_eq!(robots.len(), self.robots);
        const POSE: [&str; POSE_DIM] = ["x", "y", "theta"];
        const CALIBRATION: [&str; CALIBRATION_DIM] =
            ["linear_scale", "angular_scale", "angular_bias"];
        let mut labels: Vec<String> = robots
            .iter()
            .flat_map(|p| POSE.map(|c| format!("{p}.{c}")))
            .collect();
        for p in robots {
            for k in 0..self.clone_slots {
                labels.extend(POSE.map(|c| format!("{p}.clone{k}.{c}")));
            }
        }
        for p in robots.iter().filter(|_| self.calibration_dim > 0) {
            labels.extend(CALIBRATION.map(|c| format!("{p}.odometry.{c}")));
        }
        let components = &["x", "y", "s"][..self.landmark_dim];
        for id in landmarks {
            labels.extend(components.iter().map(|c| format!("{id}.{c}")));
        }
        labels
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::slam::config::{OdometryCalibration, SignatureMode, SmootherConfig};

    fn layout(robots: usize, slots: usize, signature: bool) -> StateLayout {
        layout_with(robots, slots, signature, false)
    }

    fn layout_with(robots: usize, slots: usize, signature: bool, calibration: bool) -> StateLayout {
        let config = FilterConfig {
            calibration: calibration.then(OdometryCalibration::default),
            smoother: (slots > 0).then_some(SmootherConfig {
                keyframe_every: 1.0,
                slots,
                on_time: true,
            }),
            signature: if signature {
                SignatureMode::State { std: 1.0 }
            } else {
                SignatureMode::Ignore
            },
            ..FilterConfig::default()
        };
        StateLayout::new(&config, robots)
    }

    #[test]
    fn offsets_tile_the_state_without_gaps() {
        let l = layout(2, 3, true);
        assert_eq!((l.robot(0), l.robot(1)), (0, 3));
        assert_eq!(l.clone(0, 0), 6);
        assert_eq!(l.clone(0, 2), 12);
        assert_eq!(l.clone(1, 0), 15);
        assert_eq!(l.clone(1, 2), 21);
        assert_eq!(l.landmarks_start(), 24);
        assert_eq!(l.landmark(0), 24);
        assert_eq!(l.landmark(2), 30);
        assert_eq!(l.dim(3), 33);
        let headings: Vec<usize> = l.headings().collect();
        assert_eq!(headings, vec![2, 5, 8, 11, 14, 17, 20, 23]);
    }

    #[test]
    fn labels_name_every_component_once() {
        let l = layout(2, 1, true);
        let robots = ["robot:a".to_string(), "robot:b".to_string()];
        let labels = l.labels(&robots, ["L0", "L1"].into_iter());
        assert_eq!(labels.len(), l.dim(2));
        assert_eq!(labels[3], "robot:b.x");
        assert_eq!(labels[l.clone(1, 0) + 2], "robot:b.clone0.theta");
        assert_eq!(labels[l.landmark(1) + 2], "L1.s");
        let single = layout(1, 0, false).labels(&["robot".to_string()], ["7"].into_iter());
        assert_eq!(single, ["robot.x", "robot.y", "robot.theta", "7.x", "7.y"]);
    }

    /// The calibration blocks sit between the clones and the map, one per robot.
    #[test]
    fn calibration_blocks_follow_the_clones() {
        let l = layout_with(2, 1, false, true);
        assert_eq!(
            (l.clone(1, 0), l.calibration(0), l.calibration(1)),
            (9, 12, 15)
        );
        assert_eq!((l.landmarks_start(), l.dim(1)), (18, 20));
        let headings: Vec<usize> = l.headings().collect();
        assert_eq!(headings, vec![2, 5, 8, 11]);
        let robots = ["a".to_string(), "b".to_string()];
        let labels = l.labels(&robots, ["L0"].into_iter());
        assert_eq!(labels.len(), l.dim(1));
        assert_eq!(labels[l.calibration(1) + 1], "b.odometry.angular_scale");
        assert_eq!(labels[l.landmark(0)], "L0.x");
    }

    /// The size guard counts robots, clones and signature states, and cannot overflow.
    #[test]
    fn dim_counts_everything_and_saturates() {
        assert_eq!(layout(1, 0, false).dim(1000), 2003);
        assert_eq!(layout(64, 256, true).dim(1000), 3 * 64 * 257 + 3000);
        assert_eq!(layout(1, 0, true).dim(usize::MAX), usize::MAX);
    }
}
