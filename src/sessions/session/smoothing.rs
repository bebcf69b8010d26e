//! The smoothed trajectory: the keyframes a session with a smoother keeps, and each trajectory
//! point carried by the keyframes around it (see [`crate::slam::smoother`]).

use serde::{Deserialize, Serialize};

use super::state::SessionState;
use super::views::TrajectoryPoint;
use super::StepInput;
use crate::slam::smoother::{smoothed_between, Keyframe};
use crate::slam::{KeyframeTaken, Pose2};

/// A keyframe of a session with a smoother: a trajectory point whose pose the filter cloned
/// (see [`crate::slam::SmootherConfig`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct KeyframeRecord {
    /// The robot it belongs to.
    pub robot: usize,
    /// The index of the trajectory point it was taken at.
    pub index: u64,
    /// That point's stamp.
    pub stamp: Option<f64>,
    /// The clone slot holding it while it is in the window.
    pub slot: usize,
    /// The filtered pose it was cloned from (the point's pose).
    pub filtered: Pose2,
    /// Its final smoothed estimate, once its slot was recycled; `None` while in the window
    /// (the clone's estimate is read from the filter then).
    pub retired: Option<Pose2>,
}

impl SessionState {
    /// Records the keyframe step `s` (the newest trajectory point) was cloned into, retiring
    /// the one its slot held, and forgets keyframes the kept trajectory no longer needs.
    pub(super) fn keyframe(&mut self, s: &StepInput, k: KeyframeTaken) {
        let held = self
            .keyframes
            .iter_mut()
            .rev()
            .find(|r| r.robot == s.robot && r.slot == k.slot && r.retired.is_none());
        if let (Some(r), Some(p)) = (held, k.retired) {
            r.retired = Some(p);
        }
        self.keyframes.push_back(KeyframeRecord {
            robot: s.robot,
            index: self.next_index - 1,
            stamp: s.stamp,
            slot: k.slot,
            filtered: self.filter.robot_pose(s.robot),
            retired: None,
        });
        // The oldest keyframe goes once a later one of its robot precedes every kept point.
        let front = self.trajectory.front().map_or(0, |p| p.index);
        while let Some(old) = self.keyframes.front() {
            let superseded = self
                .keyframes
                .iter()
                .skip(1)
                .find(|r| r.robot == old.robot)
                .is_some_and(|r| r.index <= front);
            if !superseded {
                break;
            }
            self.keyframes.pop_front();
        }
    }

    /// Robot `robot`'s smoothed pose of each of `points` (its own, oldest first): each carried
    /// by the keyframes around it (see [`crate::slam::smoother`]); after the newest keyframe,
    /// towards the live pose.
    pub(super) fn smoothed(&self, robot: usize, points: &mut [TrajectoryPoint]) {
        let f = &self.filter;
        let kfs: Vec<&KeyframeRecord> =
            self.keyframes.iter().filter(|k| k.robot == robot).collect();
        // After the newest keyframe the live pose, which later steps (of other robots, in a
        // fleet) may have corrected since the robot's newest point, is the other end.
        let Some(newest) = self.trajectory.iter().rev().find(|p| p.robot == robot) else {
            return;
        };
        let live = Keyframe {
            t: 0.0,
            filtered: newest.pose,
            smoothed: f.robot_pose(robot),
        };
        let at = |k: &KeyframeRecord| Keyframe {
            t: 0.0,
            filtered: k.filtered,
            smoothed: k.retired.unwrap_or_else(|| f.clone_pose(robot, k.slot)),
        };
        let mut j = 0;
        for p in points.iter_mut() {
            while j + 1 < kfs.len() && kfs[j + 1].index <= p.index {
                j += 1;
            }
            let Some(a) = kfs.get(j).filter(|a| a.index <= p.index) else {
                continue;
            };
            let (b_index, b_stamp, b) = match kfs.get(j + 1) {
                Some(b) => (b.index, b.stamp, at(b)),
                None => (newest.index, newest.stamp, live),
            };
            // Blend by stamps when all three have one, else by trajectory index.
            let (ta, tb, t) = match (a.stamp, b_stamp, p.stamp) {
                (Some(ta), Some(tb), Some(t)) => (ta, tb, t),
                _ => (a.index as f64, b_index as f64, p.index as f64),
            };
            let ka = Keyframe { t: ta, ..at(a) };
            let kb = Keyframe { t: tb, ..b };
            p.pose = smoothed_between(&ka, Some(&kb), t, &p.pose);
        }
    }
}
