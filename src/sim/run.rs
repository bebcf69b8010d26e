//! The output of a simulation: what the filter is fed, step by step, and the ground truth to
//! judge it by.

use serde::{Deserialize, Serialize};

use super::path::Trajectory;
use super::scenario::Scenario;
use super::world::World;
use crate::slam::{Control, Observation, Pose2};

/// One range-bearing sighting, with the answer key attached.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimSighting {
    /// Measured range from the sensor \[m\]; always positive.
    pub range: f64,
    /// Measured bearing in the sensor frame \[rad\], wrapped to (−π, π].
    pub bearing: f64,
    /// The id of the landmark actually seen; `None` for clutter (a false detection).
    pub truth: Option<String>,
    /// The landmark's signature (for clutter, a random label from the same set).
    pub signature: f64,
}

impl SimSighting {
    /// True for a false detection.
    pub fn is_clutter(&self) -> bool {
        self.truth.is_none()
    }
}

/// One step of a run: the control the filter predicts with, then the scan it updates with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimStep {
    /// Time at the end of the step \[s\] (the run starts at 0).
    pub stamp: f64,
    /// The commanded control (what the filter receives, not what the robot did).
    pub control: Control,
    /// Whether the sensor scanned after this step (see `Scenario::observe_every`); when false,
    /// `sightings` is empty because nothing was looked at, not because nothing was visible.
    pub scanned: bool,
    /// The sightings of the scan, taken at the true pose *after* the step's motion, in random
    /// order.
    pub sightings: Vec<SimSighting>,
    /// For the odometry model, the odometry reading after the step (in the robot's odometry
    /// frame, which starts at the origin); `control` is built from it and the previous one.
    pub odometry: Option<Pose2>,
}

impl SimStep {
    /// The sightings with known correspondences: clutter dropped, each named by its true
    /// landmark, no signature.
    pub fn observations_known(&self) -> Vec<Observation> {
        self.observations(true, false)
    }

    /// The sightings for a filter that must associate them itself: no names, clutter kept,
    /// no signature.
    pub fn observations_unknown(&self) -> Vec<Observation> {
        self.observations(false, false)
    }

    /// As [`SimStep::observations_known`], with each landmark's signature attached.
    pub fn observations_known_with_signatures(&self) -> Vec<Observation> {
        self.observations(true, true)
    }

    /// As [`SimStep::observations_unknown`], with signatures attached (clutter carries a random
    /// label, so a signature alone does not reveal it).
    pub fn observations_unknown_with_signatures(&self) -> Vec<Observation> {
        self.observations(false, true)
    }

    /// The sightings as observations: with `known`, clutter is dropped and each carries its
    /// landmark's id; otherwise all are anonymous. With `signatures`, each carries its label.
    pub fn observations(&self, known: bool, signatures: bool) -> Vec<Observation> {
        self.sightings
            .iter()
            .filter(|s| !known || s.truth.is_some())
            .map(|s| Observation {
                range: s.range,
                bearing: s.bearing,
                landmark: if known { s.truth.clone() } else { None },
                signature: signatures.then_some(s.signature),
            })
            .collect()
    }
}

/// A complete simulated run: the world, the inputs for the filter and the ground truth.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Run {
    /// The scenario that produced this run (running it again gives an identical run).
    pub config: Scenario,
    /// The true landmarks.
    pub world: World,
    /// The closed path the robot was steered along.
    pub trajectory: Trajectory,
    /// The true pose at time 0, before the first step (a filter started here with zero pose
    /// covariance is exactly right).
    pub initial: Pose2,
    /// For the odometry model, the odometry reading at time 0 (the origin of the odometry
    /// frame).
    pub initial_odometry: Option<Pose2>,
    /// The steps, in time order.
    pub steps: Vec<SimStep>,
    /// The true pose after each step: `truth[i]` is where step `i`'s scan was taken.
    pub truth: Vec<Pose2>,
}

impl Run {
    /// Number of steps.
    pub fn len(&self) -> usize {
        self.steps.len()
    }

    /// True when the run has no steps.
    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    /// The true pose before step `i` (the pose its control starts from): `initial` for the
    /// first step, else `truth[i − 1]`.
    pub fn pose_before(&self, i: usize) -> Pose2 {
        if i == 0 {
            self.initial
        } else {
            self.truth[i - 1]
        }
    }

    /// The poses obtained by integrating the commanded controls from `initial` without any
    /// correction: what a robot without a map would believe (to show or bound the drift).
    pub fn dead_reckoning(&self) -> Vec<Pose2> {
        let model = self.config.motion;
        let mut pose = self.initial;
        self.steps
            .iter()
            .map(|s| {
                pose = model
                    .step(&pose, &s.control)
                    .expect("the simulator only commands valid controls")
                    .pose;
                pose
            })
            .collect()
    }
}
