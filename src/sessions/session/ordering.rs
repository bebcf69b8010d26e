//! The order a session applies its steps in, one path for one robot or many: per-robot
//! progress and seqs, and for a multi-robot session the stamp-ordered reorder buffer.
//!
//! A single-robot session is a fleet of one whose steps apply in arrival order as they come
//! (stamps optional, kept in the trajectory); a multi-robot session's steps need stamps and
//! apply in stamp order once the reorder window has passed them. Both remember each robot's
//! accepted seqs the same way (see [`crate::sessions::seqs`]).

use serde::{Deserialize, Serialize};

use super::StepInput;
use crate::sessions::error::SessionError;
use crate::sessions::seqs::{SeqClass, SeqRuns};
use crate::sessions::spec::Fleet;

/// How far one robot's posts have got.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct RobotProgress {
    /// Highest seq accepted (applied or queued): retries of it are duplicates.
    pub seq: Option<u64>,
    /// Newest stamp accepted: this robot's next step may not be older.
    pub stamp: Option<f64>,
    /// Highest seq applied to the filter.
    pub applied_seq: Option<u64>,
    /// Stamp of its last applied step.
    pub applied_stamp: Option<f64>,
}

/// The ordering state of a multi-robot session: what a checkpoint must carry besides the
/// filter so that the log after it replays bit for bit (a single-robot session's is its
/// robot's applied seqs, see [`super::Checkpoint::applied_seqs`]).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct FleetProgress {
    /// Per robot, in state order.
    pub robots: Vec<RobotProgress>,
    /// Stamp of the last applied step: nothing older may be accepted.
    pub watermark: Option<f64>,
    /// Accepted steps not applied yet, in application order (stamp, then arrival).
    pub pending: Vec<StepInput>,
    /// Per robot, the seqs accepted (applied or queued), as [`crate::sessions::seqs`] remembers them;
    /// empty in a state stored before they were (then each robot's `seq` and everything below
    /// it counts as accepted).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub accepted: Vec<SeqRuns>,
}

/// The ordering of a session's steps: fixed settings and the progress they apply to.
#[derive(Clone)]
pub(super) struct Ordering {
    /// Robot names in state order; empty for a single-robot session (its one robot unnamed).
    pub(super) names: Vec<String>,
    /// `None`: one robot's steps, applied in arrival order as they come; `Some`: every robot's
    /// steps in stamp order, held back by this window (see [`crate::sessions::Fleet::reorder_window`]).
    window: Option<f64>,
    /// Per robot (one for a single-robot session), its progress and accepted seqs; the
    /// pending queue and watermark stay empty in arrival order.
    pub(super) progress: FleetProgress,
}

/// What a batch's earlier steps accepted, per robot, while the batch is checked (the progress
/// itself changes only when the batch is applied).
#[derive(Debug, Default, Clone)]
pub(super) struct BatchProgress {
    /// Fresh seqs of the batch so far, ascending.
    seqs: Vec<u64>,
    /// Newest stamp accepted in the batch so far.
    stamp: Option<f64>,
}

/// Whether step `step` with seq `seq` is fresh (to be applied) or a duplicate (skipped) against
/// the seqs `runs` remembers and the fresh ones `batch` of earlier steps of its batch.
/// `max_gap`: the live rules, which refuse a seq out of order or too far ahead; `None` when
/// replaying the log, which holds only batches once accepted, so an out-of-order seq there
/// comes from a release that skipped it as a duplicate, and is skipped again.
pub(super) fn fresh_seq(
    runs: &SeqRuns,
    batch: &[u64],
    step: usize,
    seq: u64,
    max_gap: Option<u64>,
) -> Result<bool, SessionError> {
    let last = batch.last().copied().or(runs.last());
    match (runs.classify(seq, batch), max_gap) {
        (SeqClass::Duplicate, _) | (SeqClass::OutOfOrder, None) => Ok(false),
        (SeqClass::OutOfOrder, Some(_)) => Err(SessionError::SeqOutOfOrder {
            step,
            seq,
            last: last.unwrap_or(0),
        }),
        (SeqClass::Fresh, Some(limit)) if seq - last.unwrap_or(0) > limit => {
            Err(SessionError::SeqGapTooLarge { step, seq, limit })
        }
        (SeqClass::Fresh, _) => Ok(true),
    }
}

impl Ordering {
    /// The ordering of a new session with robots `fleet` (none: a single robot).
    pub(super) fn of(fleet: &Fleet) -> Self {
        if fleet.is_multi() {
            Self::stamped(fleet, None)
        } else {
            Self::arrival(SeqRuns::default(), None)
        }
    }

    /// The ordering of a single-robot session whose robot applied the seqs `applied` (the
    /// highest `last_seq`).
    pub(super) fn arrival(applied: SeqRuns, last_seq: Option<u64>) -> Self {
        let robot = RobotProgress {
            seq: last_seq,
            applied_seq: last_seq,
            ..RobotProgress::default()
        };
        Self {
            names: Vec::new(),
            window: None,
            progress: FleetProgress {
                robots: vec![robot],
                watermark: None,
                pending: Vec::new(),
                accepted: vec![applied],
            },
        }
    }

    /// The ordering of the multi-robot session `fleet`, at `progress` (`None`: new).
    pub(super) fn stamped(fleet: &Fleet, progress: Option<FleetProgress>) -> Self {
        let n = fleet.robots.len();
        let mut progress = progress.unwrap_or_else(|| FleetProgress {
            robots: vec![RobotProgress::default(); n],
            watermark: None,
            pending: Vec::new(),
            accepted: vec![SeqRuns::default(); n],
        });
        if progress.accepted.len() != progress.robots.len() {
            // A state stored before accepted seqs were remembered.
            progress.accepted = progress
                .robots
                .iter()
                .map(|r| SeqRuns::upto(r.seq))
                .collect();
        }
        Self {
            names: fleet.robots.iter().map(|r| r.name.clone()).collect(),
            window: Some(fleet.reorder_window),
            progress,
        }
    }

    /// Whether steps apply in stamp order (a multi-robot session).
    pub(super) fn is_stamped(&self) -> bool {
        self.window.is_some()
    }

    /// Accepted steps not applied yet.
    pub(super) fn pending(&self) -> &[StepInput] {
        &self.progress.pending
    }

    /// The highest seq applied, of a single-robot session (a fleet's are per robot).
    pub(super) fn last_seq(&self) -> Option<u64> {
        match self.window {
            None => self.progress.robots[0].applied_seq,
            Some(_) => None,
        }
    }

    /// A fresh record of what a batch accepts, one entry per robot.
    pub(super) fn batch(&self) -> Vec<BatchProgress> {
        vec![BatchProgress::default(); self.progress.robots.len()]
    }

    /// Whether step `s` (number `step` of its batch, whose earlier steps accepted `batch`) may
    /// be accepted: `Ok(true)` fresh (`batch` then records it), `Ok(false)` a duplicate. A seq
    /// its robot had accepted is a duplicate whatever its stamp; one at or below the robot's
    /// last accepted seq that was not is refused (see [`fresh_seq`] for `max_gap`). In stamp
    /// order a step needs a stamp no older than the last applied step's nor its robot's last
    /// accepted one.
    pub(super) fn check(
        &self,
        batch: &mut [BatchProgress],
        step: usize,
        s: &StepInput,
        max_gap: Option<u64>,
    ) -> Result<bool, SessionError> {
        let b = &mut batch[s.robot];
        if let Some(q) = s.seq {
            if !fresh_seq(&self.progress.accepted[s.robot], &b.seqs, step, q, max_gap)? {
                return Ok(false);
            }
        }
        if self.is_stamped() {
            let Some(t) = s.stamp else {
                return Err(SessionError::MissingStamp { step });
            };
            let robot = b.stamp.or(self.progress.robots[s.robot].stamp);
            for limit in [self.progress.watermark, robot].into_iter().flatten() {
                if t < limit {
                    return Err(SessionError::StampTooOld {
                        step,
                        stamp: t,
                        limit,
                    });
                }
            }
            b.stamp = Some(t);
        }
        b.seqs.extend(s.seq);
        Ok(true)
    }

    /// Accepts step `s` (number `step` of a checked batch) if it is fresh, advancing its robot's
    /// progress; false for a duplicate (a checked batch holds nothing else).
    pub(super) fn accept(&mut self, step: usize, s: &StepInput) -> bool {
        let fresh = s.seq.is_none_or(|q| {
            fresh_seq(&self.progress.accepted[s.robot], &[], step, q, None).unwrap_or(false)
        });
        if !fresh {
            return false;
        }
        let r = &mut self.progress.robots[s.robot];
        r.seq = s.seq.or(r.seq);
        r.stamp = s.stamp.or(r.stamp);
        if let Some(q) = s.seq {
            self.progress.accepted[s.robot].push(q);
        }
        true
    }

    /// Notes that accepted step `s` was applied.
    pub(super) fn applied(&mut self, s: &StepInput) {
        let r = &mut self.progress.robots[s.robot];
        r.applied_seq = s.seq.or(r.applied_seq);
        r.applied_stamp = s.stamp.or(r.applied_stamp);
        if self.is_stamped() {
            self.progress.watermark = s.stamp.or(self.progress.watermark);
        }
    }

    /// Queues an accepted step behind every queued one with a stamp not above its own (so
    /// equal stamps keep their arrival order); returns where it went.
    pub(super) fn enqueue(&mut self, s: StepInput) -> usize {
        let t = s.stamp.unwrap_or(f64::NEG_INFINITY);
        let at = self
            .progress
            .pending
            .partition_point(|q| q.stamp.unwrap_or(f64::NEG_INFINITY) <= t);
        self.progress.pending.insert(at, s);
        at
    }

    /// How many queued steps are due: those with a stamp at or below the newest accepted
    /// stamp minus the window, or at or below every robot's newest (no robot can still send
    /// anything older); all of them on `flush`.
    pub(super) fn due(&self, flush: bool) -> usize {
        let pending = &self.progress.pending;
        let Some(window) = self.window else {
            return pending.len();
        };
        if flush {
            return pending.len();
        }
        let stamps = || self.progress.robots.iter().map(|r| r.stamp);
        let newest = stamps().flatten().fold(f64::NEG_INFINITY, f64::max);
        let all_past = stamps()
            .map(|t| t.unwrap_or(f64::NEG_INFINITY))
            .fold(f64::INFINITY, f64::min);
        let limit = (newest - window).max(all_past);
        pending.partition_point(|q| q.stamp.unwrap_or(f64::NEG_INFINITY) <= limit)
    }
}
