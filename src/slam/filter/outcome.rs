//! What a step reports: per-sighting outcomes, the step's report, typed update refusals and
//! the filter's lifetime counters; and a landmark's metadata.

use std::borrow::Borrow;
use std::fmt;
use std::sync::Arc;

use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::slam::geometry::Pose2;

/// A landmark's name: the client's, or one the filter assigned (`"L<k>"` in unknown modes).
///
/// Shared: the name is allocated once, when the landmark (or provisional feature) is made, and
/// every copy after that (into each sighting's outcome, each published map view, the name
/// index) is a reference count. It reads as a `&str` (`Deref`, `Borrow<str>`: a map keyed by
/// it is looked up with a `&str`) and is written and read by serde as a plain string.
#[derive(Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct LandmarkId(Arc<str>);

impl LandmarkId {
    /// The name as a string slice.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl std::ops::Deref for LandmarkId {
    type Target = str;
    fn deref(&self) -> &str {
        &self.0
    }
}

impl AsRef<str> for LandmarkId {
    fn as_ref(&self) -> &str {
        &self.0
    }
}

impl Borrow<str> for LandmarkId {
    fn borrow(&self) -> &str {
        &self.0
    }
}

impl From<String> for LandmarkId {
    fn from(s: String) -> Self {
        Self(s.into())
    }
}

impl From<&str> for LandmarkId {
    fn from(s: &str) -> Self {
        Self(s.into())
    }
}

impl From<LandmarkId> for String {
    fn from(id: LandmarkId) -> Self {
        id.0.as_ref().to_owned()
    }
}

impl PartialEq<str> for LandmarkId {
    fn eq(&self, other: &str) -> bool {
        *self.0 == *other
    }
}

impl PartialEq<&str> for LandmarkId {
    fn eq(&self, other: &&str) -> bool {
        *self.0 == **other
    }
}

impl PartialEq<String> for LandmarkId {
    fn eq(&self, other: &String) -> bool {
        *self.0 == **other
    }
}

impl fmt::Display for LandmarkId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl fmt::Debug for LandmarkId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Debug::fmt(&*self.0, f)
    }
}

impl Serialize for LandmarkId {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.serialize_str(&self.0)
    }
}

impl<'de> Deserialize<'de> for LandmarkId {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        String::deserialize(deserializer).map(Self::from)
    }
}

/// A landmark in the state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Landmark {
    /// Its name.
    pub id: LandmarkId,
    /// Sightings that updated or created it.
    pub observations: u64,
    /// Evidence counter for pruning.
    pub evidence: f64,
    /// Its label when signatures are labels.
    pub label: Option<f64>,
    /// The position it was initialised at, where first-estimates Jacobians linearise its
    /// sightings; `None` in state restored from before it was kept.
    #[serde(default)]
    pub first_estimate: Option<[f64; 2]>,
    /// Where the unobservable rotation of the linearised system moves it (see
    /// [`Linearization::ObservabilityConstrained`](crate::slam::config::Linearization)):
    /// its robot's anchor plus its offset from the robot at initialisation; `None` with any
    /// other linearisation and in state restored from before it was kept.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub anchor: Option<[f64; 2]>,
}

/// What happened to one sighting.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum SightingStatus {
    /// It updated an existing landmark.
    Updated,
    /// It created a landmark in the state.
    Created,
    /// It is held as (or added to) a provisional feature outside the state.
    Provisional,
    /// It was refused; see the reason.
    Rejected,
    /// It lay between the match and new-landmark gates of some landmark, or (tentative
    /// initiation) would have closed a loop alone and waits for a second sighting at its place
    /// ([`HeldClosure`](super::HeldClosure)); it was dropped.
    Ambiguous,
}

/// Why a sighting was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum RejectReason {
    /// Its NIS exceeded the outlier gate.
    OutlierGate,
    /// The innovation covariance was not positive definite (numerical breakdown).
    NotPositiveDefinite,
    /// The landmark estimate sits on the sensor, where the bearing is undefined.
    Degenerate,
    /// Its label differs from the landmark's.
    SignatureMismatch,
    /// The state already holds `max_landmarks`.
    MapFull,
    /// With status `Ambiguous`: the step's association work budget ran out before this
    /// sighting was decided (see [`crate::slam::association`]), so it neither updated nor created
    /// a landmark.
    AssociationBudget,
}

/// The per-sighting result reported back to clients.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SightingOutcome {
    /// What happened.
    pub status: SightingStatus,
    /// The landmark it was applied to or created, if any.
    pub landmark: Option<LandmarkId>,
    /// Its NIS against the landmark it was tested with, if any.
    pub nis: Option<f64>,
    /// Why it was refused, for `Rejected`; for `Ambiguous`, `AssociationBudget` when the
    /// work budget left it undecided.
    pub reason: Option<RejectReason>,
}

/// The result of one step.
#[derive(Debug, Clone, PartialEq)]
pub struct StepReport {
    /// One outcome per sighting, in input order.
    pub outcomes: Vec<SightingOutcome>,
    /// One outcome per robot-to-robot sighting, in input order (applied after the landmarks).
    pub robot_outcomes: Vec<SightingOutcome>,
    /// NIS of the stacked update in joint mode (with its degrees of freedom).
    pub joint_nis: Option<(f64, usize)>,
    /// Landmarks removed from the state during this step: pruned, or (tentative initiation)
    /// merged into another or forgotten unconfirmed.
    pub pruned: Vec<LandmarkId>,
    /// The keyframe this step's pose was cloned into, with a smoother.
    pub keyframe: Option<KeyframeTaken>,
    /// An operation of the step (its prediction, a landmark's creation) was refused because
    /// it would have made the state non-finite: the state is as before that operation, never
    /// non-finite, but the step is not what the client asked for (see
    /// [`super::EkfSlam::may_overflow`]).
    pub non_finite: bool,
}

/// A step's pose cloned into a keyframe slot (see [`crate::slam::SmootherConfig`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KeyframeTaken {
    /// The slot, `0..slots`, of the stepping robot.
    pub slot: usize,
    /// The final estimate of the keyframe that slot held before (marginalised now); `None` when
    /// the slot held no keyframe yet.
    pub retired: Option<Pose2>,
}

/// A typed refusal of one update; the state is untouched.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum UpdateError {
    /// `S` failed its Cholesky factorisation.
    #[error("innovation covariance is not positive definite")]
    NotPositiveDefinite,
    /// A landmark estimate coincides with the sensor.
    #[error("landmark estimate coincides with the sensor")]
    Degenerate,
}

/// Running counters over the filter's life.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct FilterStats {
    /// Steps applied.
    pub steps: u64,
    /// Sightings that updated a landmark.
    pub updates: u64,
    /// Landmarks created in the state.
    pub created: u64,
    /// Sightings held provisional.
    pub provisional: u64,
    /// Sightings rejected, any reason.
    pub rejected: u64,
    /// Of those, by the outlier gate.
    pub rejected_outlier: u64,
    /// Sightings dropped as ambiguous.
    pub ambiguous: u64,
    /// Landmarks removed by pruning.
    pub pruned: u64,
    /// Validated controls whose prediction overflowed and was skipped.
    pub refused_controls: u64,
    /// Sum of the NIS of applied sightings.
    pub nis_sum: f64,
    /// Number of NIS values in `nis_sum`.
    pub nis_count: u64,
}

impl From<UpdateError> for RejectReason {
    fn from(e: UpdateError) -> Self {
        match e {
            UpdateError::NotPositiveDefinite => RejectReason::NotPositiveDefinite,
            UpdateError::Degenerate => RejectReason::Degenerate,
        }
    }
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use serde::Deserialize;

    use super::LandmarkId;

    #[test]
    fn a_landmark_id_is_one_shared_string_read_and_written_as_a_plain_one() {
        let id = LandmarkId::from("L7");
        let copy = id.clone();
        // A copy shares the allocation: the point of the type.
        assert!(std::ptr::eq(id.as_str().as_ptr(), copy.as_str().as_ptr()));
        assert_eq!(id, "L7");
        assert_eq!(id, String::from("L7"));
        assert_eq!(id.to_string(), "L7");
        assert_eq!(format!("{id:?}"), "\"L7\"");
        // A map keyed by ids is looked up with a &str.
        let index: HashMap<LandmarkId, usize> = HashMap::from([(id.clone(), 3)]);
        assert_eq!(index.get("L7"), Some(&3));
        assert_eq!(index.get("L8"), None);
        // serde reads it from a plain string, and nothing else (the wire's JSON form is
        // checked where the wire is: `http::reads_dto`'s tests).
        use serde::de::{value::Error, IntoDeserializer};
        let back = LandmarkId::deserialize("tree 4".into_deserializer());
        assert_eq!(
            back.map_err(|e: Error| e.to_string()).as_deref(),
            Ok("tree 4")
        );
        assert!(LandmarkId::deserialize(7u32.into_deserializer())
            .map_err(|e: Error| e)
            .is_err());
    }
}
