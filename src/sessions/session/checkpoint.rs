//! Checkpoints: a session's whole state as plain data, for the store and export, its checks
//! on import, and the session state rebuilt from one.

use std::collections::{HashSet, VecDeque};
use std::time::Duration;

use serde::{Deserialize, Serialize};

use super::ordering::{FleetProgress, Ordering};
use super::smoothing::KeyframeRecord;
use super::state::SessionState;
use super::views::{SessionStats, TrajectoryPoint};
use crate::sessions::seqs::SeqRuns;
use crate::sessions::spec::{Fleet, SessionSpec};
use crate::sessions::store::CheckpointRecord;
use crate::slam::{EkfSlam, FilterSnapshot, SnapshotError};

/// A session's whole state after some batch: what the store checkpoints and export carries.
/// Restored with the session's spec it gives a session whose every later batch answers bit for
/// bit as the original's would.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Checkpoint {
    /// The filter without its configuration (that is in the spec).
    pub filter: FilterSnapshot,
    /// Highest seq applied.
    pub last_seq: Option<u64>,
    /// The applied seqs a single-robot session remembers (see [`crate::sessions::seqs`]); `None` in a
    /// state stored before they were, which then counts every seq up to `last_seq` as applied.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub applied_seqs: Option<SeqRuns>,
    /// Stamp of the last applied step that had one.
    pub last_stamp: Option<f64>,
    /// Session version.
    pub version: u64,
    /// Batches accepted: the log position this state is at.
    pub batches: u64,
    /// Steps applied.
    pub steps_applied: u64,
    /// Steps skipped as duplicates.
    pub steps_duplicate: u64,
    /// Time spent in the filter.
    pub apply_time_total: Duration,
    /// Longest single step.
    pub apply_time_max_step: Duration,
    /// Index the next trajectory point gets.
    pub next_index: u64,
    /// The kept trajectory, oldest first.
    pub trajectory: Vec<TrajectoryPoint>,
    /// The ordering state of a multi-robot session; `None` for a single robot.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fleet: Option<FleetProgress>,
    /// With a smoother: the keyframes back to the oldest kept trajectory point, oldest first.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub keyframes: Vec<KeyframeRecord>,
}

/// Why an imported state is not a valid state of the spec it comes with.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ImportError {
    /// A number is NaN or infinite.
    #[error("every number must be finite")]
    NonFinite,
    /// More landmarks than the spec allows.
    #[error("{landmarks} landmarks; the session allows {limit}")]
    TooManyLandmarks {
        /// Landmarks in the state.
        landmarks: usize,
        /// The spec's `max_landmarks`.
        limit: usize,
    },
    /// A landmark name is empty or too long.
    #[error("landmark names must be 1 to 128 characters")]
    InvalidLandmarkName,
    /// Two landmarks (or provisional features) share a name.
    #[error("landmark {0:?} appears twice")]
    LandmarkTwice(String),
    /// A provisional feature that does not match the spec's initiation: with `provisional` none
    /// may be a landmark of the state (with `tentative` either is right: a tentative landmark,
    /// or a place of ambiguous drops held outside the state), and only a tentative landmark
    /// may be dormant.
    #[error("provisional feature {0:?} does not fit the session's initiation")]
    ProvisionalMisplaced(String),
    /// The filter's part does not fit the spec.
    #[error("{0}")]
    Filter(SnapshotError),
    /// The state has other robots than the spec.
    #[error("the state's robots are not the session's")]
    RobotsDiffer,
    /// A step in the reorder buffer names a robot the session does not have.
    #[error("a queued step names a robot the session does not have")]
    QueuedStepRobot,
    /// A fleet's accepted seqs are not ascending runs ending at each robot's seq.
    #[error("accepted seqs must be ascending runs ending at each robot's seq")]
    AcceptedSeqs,
    /// The applied seqs are not ascending runs ending at `last_seq`.
    #[error("applied seqs must be ascending runs ending at last_seq")]
    AppliedSeqs,
    /// A diagonal entry of the covariance is negative.
    #[error("the covariance has a negative variance")]
    NegativeVariance,
    /// A provisional feature's covariance has a negative diagonal entry.
    #[error("a provisional feature has a negative variance")]
    ProvisionalVariance,
    /// Trajectory indices do not increase, or reach `next_index`.
    #[error("trajectory indices must increase and stay below next_index")]
    TrajectoryOrder,
    /// Keyframes that do not fit the smoother, the robots or the trajectory.
    #[error("keyframes must match the smoother, its robots and the trajectory")]
    Keyframes,
    /// The step counters add up past `u64`.
    #[error("step counters overflow")]
    CounterOverflow,
}

/// Checks a state's names: valid, and unique among the landmarks and among the provisional
/// features. With tentative initiation a provisional feature is a landmark of the state (the
/// same name, tracked until confirmed) or a place of ambiguous drops outside it; otherwise the
/// two lists are disjoint.
fn check_names(f: &FilterSnapshot, tentative: bool) -> Result<(), ImportError> {
    let mut landmarks = HashSet::new();
    for id in f.landmarks.iter().map(|l| &l.id) {
        if !crate::slam::is_valid_landmark_name(id) {
            return Err(ImportError::InvalidLandmarkName);
        }
        if !landmarks.insert(id.as_str()) {
            return Err(ImportError::LandmarkTwice(id.to_string()));
        }
    }
    let mut provisional = HashSet::new();
    for p in &f.provisional {
        let id = &p.id;
        if !crate::slam::is_valid_landmark_name(id) {
            return Err(ImportError::InvalidLandmarkName);
        }
        if !provisional.insert(id.as_str()) {
            return Err(ImportError::LandmarkTwice(id.to_string()));
        }
        let in_state = landmarks.contains(id.as_str());
        // A landmark of the state is waiting only under tentative initiation, and a dormant
        // anchor is such a landmark: a dormant place would never age out.
        if (in_state && !tentative) || (p.dormant && !in_state) {
            return Err(ImportError::ProvisionalMisplaced(id.to_string()));
        }
    }
    Ok(())
}

impl Checkpoint {
    /// Checks an imported state against the spec it comes with: shapes, finite numbers, a
    /// non-negative covariance diagonal, valid and unique names, the spec's map limit, and an
    /// ordered trajectory. (Positive semi-definiteness is not re-checked: O(n³).)
    pub fn check_import(&self, spec: &SessionSpec, fleet: &Fleet) -> Result<(), ImportError> {
        if !self.is_finite() {
            return Err(ImportError::NonFinite);
        }
        let f = &self.filter;
        let limit = spec.filter.landmarks.max_landmarks;
        if f.landmarks.len() > limit {
            return Err(ImportError::TooManyLandmarks {
                landmarks: f.landmarks.len(),
                limit,
            });
        }
        let tentative = spec.filter.landmarks.initiation == crate::slam::Initiation::Tentative;
        check_names(f, tentative)?;
        let models = spec.robot_models(fleet);
        let filter = EkfSlam::restore(spec.filter.clone(), &models, f.clone())
            .map_err(ImportError::Filter)?;
        if self.fleet.as_ref().map(|p| p.robots.len()) != fleet.is_multi().then_some(models.len()) {
            return Err(ImportError::RobotsDiffer);
        }
        if let Some(p) = &self.fleet {
            if p.pending.iter().any(|s| s.robot >= models.len()) {
                return Err(ImportError::QueuedStepRobot);
            }
            let seqs_ok = p.accepted.is_empty()
                || (p.accepted.len() == p.robots.len()
                    && p.accepted
                        .iter()
                        .zip(&p.robots)
                        .all(|(a, r)| a.is_valid() && a.last() == r.seq));
            if !seqs_ok {
                return Err(ImportError::AcceptedSeqs);
            }
        }
        let seqs_ok = self
            .applied_seqs
            .as_ref()
            .is_none_or(|a| self.fleet.is_none() && a.is_valid() && a.last() == self.last_seq);
        if !seqs_ok {
            return Err(ImportError::AppliedSeqs);
        }
        let st = filter.state();
        if (0..st.dim()).any(|i| st.p(i, i) < 0.0) {
            return Err(ImportError::NegativeVariance);
        }
        if f.provisional
            .iter()
            .any(|p| p.covariance[(0, 0)] < 0.0 || p.covariance[(1, 1)] < 0.0)
        {
            return Err(ImportError::ProvisionalVariance);
        }
        let ordered = self.trajectory.windows(2).all(|w| w[0].index < w[1].index);
        let bounded = self
            .trajectory
            .last()
            .is_none_or(|p| p.index < self.next_index);
        if !ordered || !bounded {
            return Err(ImportError::TrajectoryOrder);
        }
        let slots = spec.filter.clone_slots();
        let robots = filter.robot_count();
        let kf_ok = self.keyframes.is_empty() == (slots == 0)
            && self
                .keyframes
                .iter()
                .all(|k| k.robot < robots && k.slot < slots && k.index < self.next_index)
            && self.keyframes.windows(2).all(|w| w[0].index <= w[1].index);
        if !kf_ok {
            return Err(ImportError::Keyframes);
        }
        if self
            .steps_applied
            .checked_add(self.steps_duplicate)
            .is_none()
        {
            return Err(ImportError::CounterOverflow);
        }
        Ok(())
    }

    /// True when every number is finite (what JSON can carry and an import accepts).
    pub fn is_finite(&self) -> bool {
        let f = &self.filter;
        let fin = |v: &f64| v.is_finite();
        f.mean.iter().all(fin)
            && f.covariance_lower.iter().all(fin)
            && f.landmarks.iter().all(|l| {
                l.evidence.is_finite()
                    && l.label.is_none_or(|v| v.is_finite())
                    && l.first_estimate.iter().chain(&l.anchor).flatten().all(fin)
            })
            && f.anchors.iter().flatten().all(fin)
            && f.provisional.iter().all(|p| {
                p.position.iter().all(fin)
                    && p.covariance.iter().all(fin)
                    && p.label.is_none_or(|v| v.is_finite())
            })
            && f.held_closures.iter().all(|h| h.at.iter().all(fin))
            && f.stats.nis_sum.is_finite()
            && self.last_stamp.is_none_or(|v| v.is_finite())
            && self.trajectory.iter().all(|p| {
                p.pose.is_finite() && p.stamp.is_none_or(|v| v.is_finite()) && p.elapsed.is_finite()
            })
            && self.keyframes.iter().all(|k| {
                k.filtered.is_finite()
                    && k.retired.is_none_or(|p| p.is_finite())
                    && k.stamp.is_none_or(|v| v.is_finite())
            })
            && self
                .filter
                .clones
                .iter()
                .all(|r| r.clock.is_finite() && r.last.is_finite())
    }
}

impl SessionState {
    /// The state a checkpoint describes; the trajectory keeps its newest `capacity` points.
    pub(super) fn from_checkpoint(
        spec: &SessionSpec,
        fleet: &Fleet,
        c: Checkpoint,
        capacity: usize,
    ) -> Result<Self, SnapshotError> {
        let filter = EkfSlam::restore(spec.filter.clone(), &spec.robot_models(fleet), c.filter)?;
        if c.fleet.is_some() != fleet.is_multi()
            || c.fleet
                .as_ref()
                .is_some_and(|p| p.robots.len() != fleet.robots.len())
        {
            return Err(SnapshotError::Robots);
        }
        let mut trajectory = VecDeque::from(c.trajectory);
        while trajectory.len() > capacity.max(1) {
            trajectory.pop_front();
        }
        Ok(Self {
            keyframes: VecDeque::from(c.keyframes),
            filter,
            last_stamp: c.last_stamp,
            version: c.version,
            trajectory,
            next_index: c.next_index,
            stats: SessionStats {
                batches: c.batches,
                steps_applied: c.steps_applied,
                steps_duplicate: c.steps_duplicate,
                apply_time_total: c.apply_time_total,
                apply_time_max_step: c.apply_time_max_step,
                ..SessionStats::default()
            },
            checkpointed: c.batches,
            segmented: c.next_index,
            ordering: if fleet.is_multi() {
                Ordering::stamped(fleet, c.fleet)
            } else {
                let applied = c.applied_seqs.unwrap_or_else(|| SeqRuns::upto(c.last_seq));
                Ordering::arrival(applied, c.last_seq)
            },
            non_finite: false,
            last_sightings: None,
        })
    }

    /// The store's record of the state: all of it but the trajectory points already stored.
    pub(super) fn record(&self, capacity: usize) -> CheckpointRecord {
        let front = self.trajectory.front().map_or(self.next_index, |p| p.index);
        let stored = usize::try_from(self.segmented.saturating_sub(front)).unwrap_or(usize::MAX);
        let fresh = self.trajectory.iter().skip(stored);
        let keep_from = self.next_index.saturating_sub(capacity as u64);
        CheckpointRecord::new(&self.checkpoint(false), fresh, keep_from)
    }

    /// The whole state (the trajectory only `with_trajectory`), for the store and export.
    /// O(n²).
    pub(super) fn checkpoint(&self, with_trajectory: bool) -> Checkpoint {
        Checkpoint {
            filter: self.filter.snapshot(),
            last_seq: self.ordering.last_seq(),
            applied_seqs: (!self.ordering.is_stamped())
                .then(|| self.ordering.progress.accepted[0].clone()),
            last_stamp: self.last_stamp,
            version: self.version,
            batches: self.stats.batches,
            steps_applied: self.stats.steps_applied,
            steps_duplicate: self.stats.steps_duplicate,
            apply_time_total: self.stats.apply_time_total,
            apply_time_max_step: self.stats.apply_time_max_step,
            next_index: self.next_index,
            trajectory: if with_trajectory {
                self.trajectory.iter().copied().collect()
            } else {
                Vec::new()
            },
            fleet: self
                .ordering
                .is_stamped()
                .then(|| self.ordering.progress.clone()),
            keyframes: self.keyframes.iter().copied().collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::slam::{
        AssociationConfig, AssociationMode, FilterConfig, Initiation, LandmarkPolicy, Observation,
        Pose2, RobotModel,
    };

    /// A tentative filter's snapshot holding one tentative landmark, `L0`.
    fn tentative_snapshot() -> FilterSnapshot {
        let config = tentative_config();
        let init = (
            RobotModel::default(),
            Pose2::default(),
            nalgebra::Matrix3::identity() * 1e-4,
        );
        let mut f = EkfSlam::new(config, &[init]);
        f.step(0, None, &[Observation::unknown(3.0, 0.2)], &[])
            .unwrap();
        let snap = f.snapshot();
        assert_eq!(snap.provisional.len(), 1);
        snap
    }

    fn tentative_config() -> FilterConfig {
        FilterConfig {
            association: AssociationConfig {
                mode: AssociationMode::Nearest,
                ..Default::default()
            },
            landmarks: LandmarkPolicy {
                confirm_after: 5,
                initiation: Initiation::Tentative,
                ..Default::default()
            },
            ..Default::default()
        }
    }

    /// Only a tentative landmark of the state may be imported dormant: a dormant place (outside
    /// the state) would never age out, and `provisional` initiation has no dormant features.
    #[test]
    fn only_tentative_landmarks_import_dormant() {
        let mut snap = tentative_snapshot();
        assert!(check_names(&snap, true).is_ok());
        snap.provisional[0].dormant = true;
        assert!(check_names(&snap, true).is_ok());
        assert!(matches!(
            check_names(&snap, false),
            Err(ImportError::ProvisionalMisplaced(_))
        ));
        let mut place = snap.provisional[0].clone();
        place.id = "P1".into();
        snap.provisional.push(place);
        assert!(matches!(
            check_names(&snap, true),
            Err(ImportError::ProvisionalMisplaced(id)) if id == "P1"
        ));
        snap.provisional[1].dormant = false;
        assert!(
            check_names(&snap, true).is_ok(),
            "an ordinary place is fine"
        );
    }

    /// Every position a checkpoint carries counts for [`Checkpoint::is_finite`]: a landmark's
    /// first estimate and anchor, and the robots' anchors, as well as the mean.
    #[test]
    fn positions_outside_the_mean_must_be_finite_too() {
        let mut c = Checkpoint {
            filter: tentative_snapshot(),
            last_seq: None,
            applied_seqs: None,
            last_stamp: None,
            version: 0,
            batches: 0,
            steps_applied: 0,
            steps_duplicate: 0,
            apply_time_total: Duration::ZERO,
            apply_time_max_step: Duration::ZERO,
            next_index: 0,
            trajectory: Vec::new(),
            fleet: None,
            keyframes: Vec::new(),
        };
        assert!(c.is_finite());
        c.filter.anchors = vec![[0.0, 1.0]];
        c.filter.landmarks[0].anchor = Some([2.0, 3.0]);
        assert!(c.is_finite());
        for damage in 0..3 {
            let mut bad = c.clone();
            match damage {
                0 => bad.filter.anchors[0][1] = f64::NAN,
                1 => bad.filter.landmarks[0].anchor = Some([f64::INFINITY, 0.0]),
                _ => bad.filter.landmarks[0].first_estimate = Some([0.0, f64::NAN]),
            }
            assert!(!bad.is_finite(), "damage {damage}");
        }
    }

    /// A held loop closure must name a robot and a landmark of the state.
    #[test]
    fn held_closures_import_only_when_they_fit_the_state() {
        let snap = tentative_snapshot();
        let landmark = snap.landmarks[0].id.clone();
        let held = |landmark: &str, at: [f64; 2]| crate::slam::HeldClosure {
            robot: 0,
            landmark: landmark.into(),
            scans_left: 1,
            at,
        };
        let restore = |snap: &FilterSnapshot| {
            EkfSlam::restore(tentative_config(), &[RobotModel::default()], snap.clone()).map(|_| ())
        };
        let mut ok = snap.clone();
        ok.held_closures = vec![held(&landmark, [1.0, 2.0])];
        assert!(restore(&ok).is_ok());
        let mut nowhere = snap.clone();
        nowhere.held_closures = vec![held("nowhere", [1.0, 2.0])];
        assert!(matches!(restore(&nowhere), Err(SnapshotError::HeldClosure)));
        let mut robot = ok.clone();
        robot.held_closures[0].robot = 1;
        assert!(matches!(restore(&robot), Err(SnapshotError::HeldClosure)));
    }
}
