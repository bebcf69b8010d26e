//! A step's input and its validation: what is refused before anything changes.

use serde::{Deserialize, Serialize};

use super::EkfSlam;
use crate::slam::config::{AssociationMode, SignatureMode};
use crate::slam::measurement::Observation;
use crate::slam::motion::{Control, MotionError};

/// Largest magnitude accepted for a sighting's range, bearing or signature: far beyond any
/// sensor, and small enough that its square cannot overflow.
pub const MAX_MEASUREMENT: f64 = 1e6;

/// Longest landmark name, in characters (Unicode scalar values, as session names are
/// counted): at most 512 bytes of UTF-8.
pub const MAX_LANDMARK_NAME_CHARS: usize = 128;

/// Whether `name` may name a landmark: 1 to [`MAX_LANDMARK_NAME_CHARS`] characters.
pub fn is_valid_landmark_name(name: &str) -> bool {
    !name.is_empty() && name.chars().count() <= MAX_LANDMARK_NAME_CHARS
}

/// Input that cannot be applied; nothing was changed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[allow(missing_docs)] // a variant's fields are the values its message names
pub enum InputError {
    /// The control is malformed or of the wrong kind.
    #[error(transparent)]
    Motion(#[from] MotionError),
    /// A sighting component is NaN or infinite.
    #[error("sighting {index}: range, bearing and signature must be finite")]
    NonFinite { index: usize },
    /// A sighting's range, bearing or signature exceeds [`MAX_MEASUREMENT`].
    #[error("sighting {index}: range, bearing and signature must be at most {MAX_MEASUREMENT:e} in magnitude")]
    OutOfRange { index: usize },
    /// A sighting has a negative or zero range.
    #[error("sighting {index}: range must be positive (got {range})")]
    NonPositiveRange { index: usize, range: f64 },
    /// In known mode every sighting must name its landmark.
    #[error("sighting {index}: known-correspondence sessions need a landmark name")]
    MissingLandmark { index: usize },
    /// A landmark name is empty or too long.
    #[error("sighting {index}: landmark names must be 1 to 128 characters")]
    BadLandmarkName { index: usize },
    /// With signatures as state, every sighting needs one.
    #[error("sighting {index}: this session estimates signatures, so each sighting needs one")]
    MissingSignature { index: usize },
    /// A robot-to-robot sighting names a robot the filter does not have, or the observer.
    #[error("robot sighting {index}: robot {robot} is not another robot of this filter")]
    BadRobot { index: usize, robot: usize },
    /// The batch would create more landmarks than the session allows.
    #[error("the map would hold {would} landmarks; the limit is {limit}")]
    TooManyLandmarks { would: usize, limit: usize },
}

/// A range-bearing sighting of another robot's marker (see [`crate::slam::RobotModel::marker`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RobotSighting {
    /// The robot seen (its index in the filter).
    pub robot: usize,
    /// Range from the observer's sensor \[m\].
    pub range: f64,
    /// Bearing in the observer's sensor frame \[rad\].
    pub bearing: f64,
}

impl EkfSlam {
    /// Checks a step of robot `r` (which must exist) without changing anything. After `Ok`,
    /// [`EkfSlam::step`] cannot fail on it.
    pub fn validate(
        &self,
        r: usize,
        control: Option<&Control>,
        obs: &[Observation],
        robots: &[RobotSighting],
    ) -> Result<(), InputError> {
        if let Some(u) = control {
            self.robots[r].motion.validate(u)?;
        }
        for (index, o) in robots.iter().enumerate() {
            if o.robot >= self.robots.len() || o.robot == r {
                return Err(InputError::BadRobot {
                    index,
                    robot: o.robot,
                });
            }
            if !(o.range.is_finite() && o.bearing.is_finite()) {
                return Err(InputError::NonFinite { index });
            }
            if o.range.abs() > MAX_MEASUREMENT || o.bearing.abs() > MAX_MEASUREMENT {
                return Err(InputError::OutOfRange { index });
            }
            if o.range <= 0.0 {
                return Err(InputError::NonPositiveRange {
                    index,
                    range: o.range,
                });
            }
        }
        for (index, o) in obs.iter().enumerate() {
            if !(o.range.is_finite() && o.bearing.is_finite())
                || o.signature.is_some_and(|s| !s.is_finite())
            {
                return Err(InputError::NonFinite { index });
            }
            if o.range.abs() > MAX_MEASUREMENT
                || o.bearing.abs() > MAX_MEASUREMENT
                || o.signature.is_some_and(|s| s.abs() > MAX_MEASUREMENT)
            {
                return Err(InputError::OutOfRange { index });
            }
            if o.range <= 0.0 {
                return Err(InputError::NonPositiveRange {
                    index,
                    range: o.range,
                });
            }
            match &o.landmark {
                None if self.config.association.mode == AssociationMode::Known => {
                    return Err(InputError::MissingLandmark { index })
                }
                Some(name) if !is_valid_landmark_name(name) => {
                    return Err(InputError::BadLandmarkName { index })
                }
                _ => {}
            }
            if matches!(self.config.signature, SignatureMode::State { .. }) && o.signature.is_none()
            {
                return Err(InputError::MissingSignature { index });
            }
        }
        Ok(())
    }

    /// Landmarks a batch of steps would add by name (known correspondences), for the
    /// whole-batch `max_landmarks` check.
    pub fn new_names<'a>(&self, obs: impl Iterator<Item = &'a Observation>) -> usize {
        let mut seen = std::collections::HashSet::new();
        obs.filter_map(|o| o.landmark.as_deref())
            .filter(|n| {
                let passive = self.area.as_ref().is_some_and(|a| a.is_passive(n));
                !self.index.contains_key(*n) && !passive && seen.insert(*n)
            })
            .count()
    }
}
