//! A batch in domain types: its steps, what each step and the batch did, and the event it
//! publishes.

use std::collections::HashSet;

use serde::{Deserialize, Serialize};

use super::views::MapSnapshot;
use crate::sessions::events::BatchEvent;
use crate::slam::{Control, LandmarkId, Observation, Pose2, RobotSighting, SightingOutcome};

/// One step of a batch, in domain types.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepInput {
    /// The robot that moved and sensed (its index in the fleet; 0 in a single-robot session).
    #[serde(default)]
    pub robot: usize,
    /// Client sequence number: a step whose seq was applied before is skipped as a duplicate;
    /// one at or below the last applied seq that was not refuses its batch (see
    /// [`crate::sessions::seqs`]).
    pub seq: Option<u64>,
    /// Client time stamp \[s\], kept in the trajectory; the filter uses only `dt`.
    pub stamp: Option<f64>,
    /// The motion since the previous step, if any.
    pub control: Option<Control>,
    /// Sightings taken after the motion.
    pub observations: Vec<Observation>,
    /// Sightings of other robots, applied after `observations`.
    #[serde(default)]
    pub robot_sightings: Vec<RobotSighting>,
}

/// Whether a step was applied.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepStatus {
    /// Predicted and updated.
    Applied,
    /// Skipped: its seq was applied before (a retry).
    Duplicate,
    /// Accepted (durable) and held in the session's reorder buffer; it is applied in stamp
    /// order once the window has passed it (see [`crate::sessions::Fleet::reorder_window`]).
    Queued,
}

/// What one step of a batch did.
#[derive(Debug, Clone, PartialEq)]
pub struct StepOutcome {
    /// The step's seq, echoed.
    pub seq: Option<u64>,
    /// Applied or skipped.
    pub status: StepStatus,
    /// The pose after this step (unchanged for a duplicate).
    pub pose: Pose2,
    /// One outcome per sighting (empty for a duplicate).
    pub sightings: Vec<SightingOutcome>,
    /// One outcome per robot-to-robot sighting.
    pub robot_sightings: Vec<SightingOutcome>,
    /// Landmarks pruned by this step.
    pub pruned: Vec<LandmarkId>,
}

/// What a batch did.
#[derive(Debug, Clone, PartialEq)]
pub struct BatchResult {
    /// Per step, in input order.
    pub steps: Vec<StepOutcome>,
    /// Session version after the batch (bumped only when some step applied).
    pub version: u64,
    /// Last applied seq after the batch.
    pub seq: Option<u64>,
    /// Pose after the batch (of the batch's robot in a multi-robot session).
    pub pose: Pose2,
    /// Steps held in the session's reorder buffer after the batch (any robot's).
    pub queued: usize,
}

/// An event being assembled during a batch; finished against the new snapshot.
pub(super) struct PendingEvent {
    pub(super) steps_applied: usize,
    pub(super) touched: HashSet<LandmarkId>,
    pub(super) removed: Vec<LandmarkId>,
}

impl PendingEvent {
    pub(super) fn finish(self, snap: &MapSnapshot) -> BatchEvent {
        let changed = snap.landmarks.named(&self.touched);
        BatchEvent {
            version: snap.version,
            seq: snap.seq,
            stamp: snap.stamp,
            pose: snap.pose,
            steps_applied: self.steps_applied,
            changed,
            removed: self.removed,
        }
    }
}
