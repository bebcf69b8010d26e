//! The state behind a session's lock and how a checked batch changes it: the filter, seqs,
//! trajectory and counters, the published snapshot built from them, and the memory they hold.

use std::collections::{HashSet, VecDeque};
use std::sync::Arc;
use std::time::Instant;

use super::batch::PendingEvent;
use super::ordering::Ordering;
use super::smoothing::KeyframeRecord;
use super::views::{
    LandmarkStatus, LandmarkView, LastSightings, MapLandmarks, MapSnapshot, RobotView,
    SessionStats, TrajectoryPoint,
};
use super::{BatchResult, StepInput, StepOutcome, StepStatus};
use crate::sessions::spec::{Fleet, SessionSpec};
use crate::slam::{EkfSlam, Pose2, SightingStatus};

/// Mutable per-session state, behind the std mutex.
#[derive(Clone)]
pub(super) struct SessionState {
    /// The estimator.
    pub(super) filter: EkfSlam,
    /// Stamp of the last applied step that had one.
    pub(super) last_stamp: Option<f64>,
    /// See [`MapSnapshot::version`].
    pub(super) version: u64,
    /// The newest poses, bounded by `Limits::trajectory_capacity`.
    pub(super) trajectory: VecDeque<TrajectoryPoint>,
    /// Index the next trajectory point gets.
    pub(super) next_index: u64,
    /// Counters and timings.
    pub(super) stats: SessionStats,
    /// `stats.batches` at the last checkpoint the store took.
    pub(super) checkpointed: u64,
    /// Trajectory points below this index are in the store's trajectory segments.
    pub(super) segmented: u64,
    /// The order steps apply in, each robot's progress and seqs, and a multi-robot session's
    /// reorder buffer.
    pub(super) ordering: Ordering,
    /// With a smoother: the keyframes the kept trajectory needs, oldest first.
    pub(super) keyframes: VecDeque<KeyframeRecord>,
    /// Set by a step an operation of which the filter refused because it would have made the
    /// state non-finite (see [`EkfSlam::may_overflow`]); read after a trial run.
    pub(super) non_finite: bool,
    /// The sightings of the last applied step that had any, for live views (not stored: a
    /// recovered session has none until its next such step).
    pub(super) last_sightings: Option<Arc<LastSightings>>,
}

impl SessionState {
    /// The state of a new session.
    pub(super) fn initial(spec: &SessionSpec, fleet: &Fleet) -> Self {
        let filter = EkfSlam::new(spec.filter.clone(), &spec.robot_starts(fleet));
        let trajectory: VecDeque<TrajectoryPoint> = (0..filter.robot_count())
            .map(|r| TrajectoryPoint {
                index: r as u64,
                robot: r,
                seq: None,
                stamp: None,
                elapsed: 0.0,
                pose: filter.robot_pose(r),
            })
            .collect();
        let keyframes = if filter.config().smoother.is_some() {
            trajectory
                .iter()
                .map(|p| KeyframeRecord {
                    robot: p.robot,
                    index: p.index,
                    stamp: None,
                    slot: 0,
                    filtered: p.pose,
                    retired: None,
                })
                .collect()
        } else {
            VecDeque::new()
        };
        Self {
            keyframes,
            next_index: trajectory.len() as u64,
            filter,
            last_stamp: None,
            version: 0,
            trajectory,
            stats: SessionStats::default(),
            checkpointed: 0,
            segmented: 0,
            ordering: Ordering::of(fleet),
            non_finite: false,
            last_sightings: None,
        }
    }

    /// Bytes the state holds, as the memory budget counts them: the covariance storage (with
    /// its slack), the mean and the kept trajectory.
    pub(super) fn footprint(&self) -> u64 {
        let st = self.filter.state();
        let bytes = st.covariance_bytes()
            + self.filter.local_area_bytes()
            + 8 * st.dim()
            + self.trajectory.len() * std::mem::size_of::<TrajectoryPoint>();
        bytes as u64
    }

    /// The most [`SessionState::footprint`] can become after a batch of `steps` steps that
    /// adds `new_landmarks` landmarks: the covariance storage grown as
    /// [`crate::slam::GaussianState`] grows it, the trajectory up to `capacity`.
    pub(super) fn footprint_after(
        &self,
        steps: usize,
        new_landmarks: usize,
        capacity: usize,
    ) -> u64 {
        let st = self.filter.state();
        let add = self.filter.config().landmark_dim() * new_landmarks;
        let grown = |n: usize, cap: usize| if n <= cap { cap } else { n + n / 8 + 16 };
        let n = st.dim() + add;
        let cap = grown(n, st.capacity()) as u64;
        // The local-area mode also holds the full state, which its new landmarks join.
        let (_, full) = self.filter.area_size();
        let full_cap = match self.filter.local_area_capacity() {
            Some(c) => grown(full + add, c) as u64,
            None => 0,
        };
        let points = (self.trajectory.len() + steps).min(capacity.max(1));
        (8 * cap * cap)
            .saturating_add(8 * full_cap * full_cap)
            .saturating_add(8 * (n + full) as u64)
            .saturating_add((points * std::mem::size_of::<TrajectoryPoint>()) as u64)
    }

    /// Applies a checked batch; returns the result and, when something applied, its event.
    /// In a multi-robot session the batch's fresh steps are queued and whatever is due (see
    /// [`Ordering::due`]) is applied in stamp order, steps of earlier batches included.
    pub(super) fn apply_all(
        &mut self,
        steps: &[StepInput],
        flush: bool,
        capacity: usize,
    ) -> (BatchResult, Option<PendingEvent>) {
        let mut out = Vec::with_capacity(steps.len());
        let mut ev = PendingEvent {
            steps_applied: 0,
            touched: HashSet::new(),
            removed: Vec::new(),
        };
        // Steps in arrival order apply as they come; in stamp order they join the reorder
        // buffer, remembering where this batch posted each (`origin`, parallel to the queue).
        let stamped = self.ordering.is_stamped();
        let mut origin: Vec<Option<usize>> = vec![None; self.ordering.pending().len()];
        for (i, s) in steps.iter().enumerate() {
            // `check` passed on the whole batch before: a step that is not fresh is skipped.
            if !self.ordering.accept(i, s) {
                self.stats.steps_duplicate += 1;
                out.push(self.duplicate(s));
            } else if stamped {
                out.push(self.queued(s));
                let at = self.ordering.enqueue(s.clone());
                origin.insert(at, Some(i));
            } else {
                out.push(self.apply_one(s, capacity, &mut ev));
                self.ordering.applied(s);
            }
        }
        let due = self.ordering.due(flush);
        let released: Vec<StepInput> = self.ordering.progress.pending.drain(..due).collect();
        for (s, posted) in released.iter().zip(origin.drain(..due)) {
            let outcome = self.apply_one(s, capacity, &mut ev);
            self.ordering.applied(s);
            // Report it where it was posted, if it was posted in this batch.
            if let Some(i) = posted {
                out[i] = outcome;
            }
        }
        let queued = self.ordering.pending().len();
        let robot = steps.first().map_or(0, |s| s.robot);
        let mut result = self.finish_batch(out, queued, ev);
        result.0.pose = self.filter.robot_pose(robot);
        result
    }

    /// The outcome of a skipped step.
    fn duplicate(&self, s: &StepInput) -> StepOutcome {
        StepOutcome {
            seq: s.seq,
            status: StepStatus::Duplicate,
            pose: self.filter.robot_pose(s.robot),
            sightings: Vec::new(),
            robot_sightings: Vec::new(),
            pruned: Vec::new(),
        }
    }

    /// The outcome of a step held in the reorder buffer.
    fn queued(&self, s: &StepInput) -> StepOutcome {
        StepOutcome {
            status: StepStatus::Queued,
            ..self.duplicate(s)
        }
    }

    /// Applies one checked step to the filter and the trajectory.
    fn apply_one(&mut self, s: &StepInput, capacity: usize, ev: &mut PendingEvent) -> StepOutcome {
        let t0 = Instant::now();
        let report = self.filter.step_unchecked(
            s.robot,
            s.control.as_ref(),
            &s.observations,
            &s.robot_sightings,
        );
        if report.non_finite {
            // Only a trial run (or a batch `may_overflow` misjudged) gets here; the filter
            // refused the operation, so the state stays finite and a replay does the same.
            self.non_finite = true;
        }
        let took = t0.elapsed();
        self.stats.apply_time_total += took;
        self.stats.apply_time_max_step = self.stats.apply_time_max_step.max(took);
        self.stats.steps_applied += 1;
        self.last_stamp = s.stamp.or(self.last_stamp);
        let pose = self.filter.robot_pose(s.robot);
        if !s.observations.is_empty() {
            self.last_sightings = Some(Arc::new(LastSightings {
                robot: s.robot,
                sensor: self.filter.robot_model(s.robot).sensor.sensor_pose(&pose),
                sightings: s.observations.clone(),
            }));
        }
        self.push_point(s, pose, capacity);
        if let Some(k) = report.keyframe {
            self.keyframe(s, k);
        }
        ev.steps_applied += 1;
        for o in &report.outcomes {
            let touched = matches!(
                o.status,
                SightingStatus::Updated | SightingStatus::Created | SightingStatus::Provisional
            );
            if let (true, Some(id)) = (touched, &o.landmark) {
                ev.touched.insert(id.clone());
            }
        }
        ev.removed.extend(report.pruned.iter().cloned());
        StepOutcome {
            seq: s.seq,
            status: StepStatus::Applied,
            pose,
            sightings: report.outcomes,
            robot_sightings: report.robot_outcomes,
            pruned: report.pruned,
        }
    }

    /// Counts the batch and bumps the version when something applied.
    fn finish_batch(
        &mut self,
        steps: Vec<StepOutcome>,
        queued: usize,
        ev: PendingEvent,
    ) -> (BatchResult, Option<PendingEvent>) {
        self.stats.batches += 1;
        let applied = ev.steps_applied > 0;
        if applied {
            self.version += 1;
        }
        let result = BatchResult {
            steps,
            version: self.version,
            seq: self.ordering.last_seq(),
            pose: self.filter.robot_pose(0),
            queued,
        };
        (result, applied.then_some(ev))
    }

    fn push_point(&mut self, s: &StepInput, pose: Pose2, capacity: usize) {
        let before = self.trajectory.back().map_or(0.0, |p| p.elapsed);
        let dt = s.control.as_ref().map_or(0.0, |u| u.dt());
        if self.trajectory.len() >= capacity.max(1) {
            self.trajectory.pop_front();
        }
        self.trajectory.push_back(TrajectoryPoint {
            index: self.next_index,
            robot: s.robot,
            seq: s.seq,
            stamp: s.stamp,
            elapsed: before + dt,
            pose,
        });
        self.next_index += 1;
    }

    pub(super) fn snapshot(&self) -> MapSnapshot {
        let f = &self.filter;
        let landmarks = map_landmarks(f);
        let mut stats = self.stats.clone();
        stats.filter = f.stats().clone();
        stats.state_dim = f.area_size().1;
        stats.covariance_bytes = f.state().covariance_bytes() + f.local_area_bytes();
        // Confirmed landmarks: a tentative one is counted with the provisional features.
        stats.landmarks = f.landmark_count() - f.tentative_slots().iter().filter(|&&t| t).count();
        stats.provisional = f.provisional().len();
        stats.gate_overrides = f.gate_overrides();
        let ordering = &self.ordering;
        let names = ordering.names.iter().enumerate();
        let robots = names
            .map(|(r, name)| RobotView {
                name: name.clone(),
                pose: f.robot_pose(r),
                covariance: f.robot_covariance(r),
                progress: ordering.progress.robots[r],
            })
            .collect();
        MapSnapshot {
            version: self.version,
            seq: ordering.last_seq(),
            stamp: self.last_stamp,
            pose: f.robot_pose(0),
            pose_covariance: f.robot_covariance(0),
            landmarks,
            stats,
            robots,
            queued: ordering.pending().len(),
            sightings: self.last_sightings.clone(),
        }
    }
}

/// The landmarks a snapshot publishes: the state's in state order, then the provisional features
/// held outside it. In the local-area mode while an area lasts, the area's view, from which a
/// reader computes the dense filter's map (see [`MapLandmarks`]; the mode has no tentative
/// landmarks); otherwise the list.
fn map_landmarks(f: &EkfSlam) -> MapLandmarks {
    // With tentative initiation a provisional feature is a landmark of the state under the
    // same name: it is listed once, from the state, as provisional.
    let held: Vec<LandmarkView> = f
        .provisional()
        .iter()
        .filter(|p| f.slot(&p.id).is_none())
        .map(|p| LandmarkView {
            id: p.id.clone(),
            position: p.position,
            covariance: p.covariance,
            status: LandmarkStatus::Provisional,
            observations: u64::from(p.sightings),
        })
        .collect();
    if let Some(view) = f.area_view() {
        return MapLandmarks::of_area(view, held);
    }
    let tentative = f.tentative_slots();
    let mut list: Vec<LandmarkView> = f
        .landmarks()
        .iter()
        .enumerate()
        .map(|(slot, l)| LandmarkView {
            id: l.id.clone(),
            position: f.landmark_position(slot),
            covariance: f.landmark_covariance(slot),
            status: if tentative[slot] {
                LandmarkStatus::Provisional
            } else {
                LandmarkStatus::Confirmed
            },
            observations: l.observations,
        })
        .collect();
    list.extend(held);
    list.into()
}
