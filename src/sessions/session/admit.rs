//! What a batch must pass before it is logged: the whole-batch checks, the trial run of a
//! batch that could overflow, and the memory budget's charge.

use std::sync::atomic::Ordering;

use super::state::SessionState;
use super::{Session, StepInput};
use crate::sessions::error::SessionError;
use crate::slam::AssociationMode;

impl Session {
    /// Validates a batch against the current state; returns the number it will have in the
    /// log. The caller holds the session's queue turn (or serialises batches itself), so the
    /// state cannot move between this check and [`Session::commit`]. A batch with no steps is
    /// refused ([`SessionError::EmptyBatch`]: it is neither counted nor logged) unless it
    /// flushes a multi-robot session's queue.
    pub(super) fn admit(&self, steps: &[StepInput], flush: bool) -> Result<u64, SessionError> {
        if self.deleted.load(Ordering::SeqCst) {
            return Err(self.gone());
        }
        let st = self.lock()?;
        let empty = steps.is_empty() && !(flush && st.ordering.is_stamped());
        let admitted = if empty {
            Err(SessionError::EmptyBatch)
        } else {
            self.check(&st, steps, true).and_then(|new_landmarks| {
                self.trial(&st, steps)?;
                self.reserve_growth(&st, steps.len(), new_landmarks)
            })
        };
        if let Err(e) = admitted {
            self.counters
                .batches_refused
                .fetch_add(1, Ordering::Relaxed);
            return Err(e);
        }
        Ok(st.stats.batches + 1)
    }

    /// Counts against the memory budget what the session may grow to by a batch of `steps`
    /// steps adding up to `new_landmarks` landmarks (see [`SessionState::footprint_after`]);
    /// refused, with nothing counted, when that does not fit. The next commit settles the
    /// count to what the session really holds.
    pub(super) fn reserve_growth(
        &self,
        st: &SessionState,
        steps: usize,
        new_landmarks: usize,
    ) -> Result<(), SessionError> {
        let after = st.footprint_after(steps, new_landmarks, self.limits.trajectory_capacity);
        let charged = self.charged.load(Ordering::Acquire);
        let extra = after.saturating_sub(charged);
        let budget = &self.counters.memory;
        if extra > 0 && !budget.try_add(extra) {
            return Err(SessionError::MemoryBudgetExceeded {
                need: extra,
                used: budget.used(),
                limit: budget.limit(),
            });
        }
        self.charged.fetch_add(extra, Ordering::AcqRel);
        Ok(())
    }

    /// Sets the session's count in the memory budget to what its state holds now.
    pub(super) fn settle(&self, st: &SessionState) {
        if self.deleted.load(Ordering::SeqCst) {
            return;
        }
        let now = st.footprint();
        let was = self.charged.swap(now, Ordering::AcqRel);
        let budget = &self.counters.memory;
        if now > was {
            budget.add(now - was);
        } else {
            budget.sub(was - now);
        }
    }

    /// Counts a new (or imported) session's state against the memory budget; refused when it
    /// does not fit.
    pub(crate) fn charge_new(&self) -> Result<(), SessionError> {
        let bytes = self.lock()?.footprint();
        let budget = &self.counters.memory;
        if !budget.try_add(bytes) {
            return Err(SessionError::MemoryBudgetExceeded {
                need: bytes,
                used: budget.used(),
                limit: budget.limit(),
            });
        }
        self.charged.store(bytes, Ordering::Release);
        Ok(())
    }

    /// Counts a session recovered at start, whatever the budget (it exists already).
    pub(crate) fn charge_recovered(&self) {
        if let Ok(st) = self.lock() {
            self.settle(&st);
        }
    }

    /// Stops counting the session (deleted, or never admitted).
    pub(crate) fn uncharge(&self) {
        self.counters
            .memory
            .sub(self.charged.swap(0, Ordering::AcqRel));
    }

    /// Refuses a checked batch whose application would make the state non-finite. Only a
    /// batch that [`EkfSlam::may_overflow`] (a huge state or control) is tried, on a copy of
    /// the state: a rare cost, paid before the batch is logged, so a refused batch is in
    /// neither memory nor the log and a replay never meets it. Every other batch is applied
    /// directly, with no copy of P on the hot path.
    pub(super) fn trial(&self, st: &SessionState, steps: &[StepInput]) -> Result<(), SessionError> {
        let queued = st.ordering.pending().iter();
        let controls = steps.iter().chain(queued).map(|s| s.control.as_ref());
        if !st.filter.may_overflow(controls) {
            return Ok(());
        }
        // The copy counts against the memory budget while it lives.
        let budget = &self.counters.memory;
        let bytes = st.footprint();
        let Some(_held) = budget.hold(bytes) else {
            return Err(SessionError::MemoryBudgetExceeded {
                need: bytes,
                used: budget.used(),
                limit: budget.limit(),
            });
        };
        let mut trial = st.clone();
        // A trial releases everything queued, as the latest a later batch could.
        trial.apply_all(steps, true, self.limits.trajectory_capacity);
        if trial.non_finite {
            return Err(SessionError::NonFiniteState);
        }
        Ok(())
    }

    /// Whole-batch validation: nothing is applied unless every step would be. `limits`:
    /// whether the server's batch-size limits apply (not when replaying the log). Returns the
    /// most landmarks the batch can add (exact with known correspondences).
    pub(super) fn check(
        &self,
        st: &SessionState,
        steps: &[StepInput],
        limits: bool,
    ) -> Result<usize, SessionError> {
        let limit = self.limits.max_steps_per_batch;
        if limits && steps.len() > limit {
            return Err(SessionError::TooManySteps {
                got: steps.len(),
                limit,
            });
        }
        let max_gap = limits.then_some(self.limits.max_seq_gap);
        let ordering = &st.ordering;
        let mut batch = ordering.batch();
        let mut fresh = Vec::with_capacity(steps.len());
        for (i, s) in steps.iter().enumerate() {
            let limit = self.limits.max_sightings_per_step;
            if limits && s.observations.len() > limit {
                return Err(SessionError::TooManySightings {
                    step: i,
                    got: s.observations.len(),
                    limit,
                });
            }
            if s.stamp.is_some_and(|t| !t.is_finite()) {
                return Err(SessionError::NonFiniteStamp { step: i });
            }
            if !ordering.is_stamped() && (s.robot != 0 || !s.robot_sightings.is_empty()) {
                return Err(SessionError::NotMultiRobot);
            }
            if s.robot >= st.filter.robot_count() {
                return Err(SessionError::UnknownRobot(s.robot.to_string()));
            }
            let validate = || {
                st.filter
                    .validate(
                        s.robot,
                        s.control.as_ref(),
                        &s.observations,
                        &s.robot_sightings,
                    )
                    .map_err(|error| SessionError::Step { step: i, error })
            };
            // Which refusal a step with several faults gets: a fleet's order errors (seq,
            // stamp) come before its input errors, a single robot's after them.
            let is_fresh = if ordering.is_stamped() {
                let is_fresh = ordering.check(&mut batch, i, s, max_gap)?;
                validate()?;
                is_fresh
            } else {
                validate()?;
                ordering.check(&mut batch, i, s, max_gap)?
            };
            if is_fresh {
                fresh.push(s);
            }
        }
        let f = &st.filter;
        // Queued steps will create their landmarks too.
        let queued = ordering.pending().iter();
        let sightings = fresh
            .iter()
            .copied()
            .chain(queued)
            .flat_map(|s| s.observations.iter());
        let limit = f.config().landmarks.max_landmarks;
        if f.config().association.mode == AssociationMode::Known {
            let new = f.new_names(sightings);
            let would = f.landmark_count() + new;
            if would > limit {
                return Err(SessionError::TooManyLandmarks { would, limit });
            }
            return Ok(new);
        }
        // Unknown correspondences: each sighting may start a landmark, up to the limit.
        Ok(sightings
            .count()
            .min(limit.saturating_sub(f.landmark_count())))
    }
}
