//! One session: a filter behind a short std mutex, applied to in FIFO order off the async
//! workers, with a published snapshot so readers of pose and map never take the filter lock.
//!
//! With a [`Store`], a batch is validated, logged durably, and only then applied (see
//! [`super::store`] for why that order keeps memory and disk in agreement); every
//! `snapshot_every` batches the whole state is written as a [`Checkpoint`].
//!
//! Admission refuses, before anything is logged: a seq out of order (see [`super::seqs`]), a
//! batch that would overflow the state (tried on a copy only when
//! [`EkfSlam::may_overflow`] says it could), and growth past the server's memory budget
//! (see [`super::memory`]; the batch is charged the most it can add, and the commit settles
//! the charge to what the session holds).

use std::collections::{HashSet, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, RwLock};
use std::time::{Duration, Instant, SystemTime};

use nalgebra::{DMatrix, Matrix2, Matrix3, Vector2};
use serde::{Deserialize, Serialize};

use super::admission::Admission;
use super::error::SessionError;
use super::events::{BatchEvent, EventHub};
use super::registry::{Counters, Limits, SessionId};
use super::seqs::{SeqClass, SeqRuns};
use super::spec::{Fleet, SessionSpec};
use super::storage::SessionStore;
use super::store::CheckpointRecord;
use crate::slam::smoother::{smoothed_between, Keyframe};
use crate::slam::{
    AssociationMode, Control, EkfSlam, FilterSnapshot, FilterStats, KeyframeTaken, Observation,
    Pose2, RobotSighting, SightingOutcome, SightingStatus, SignatureMode, SnapshotError,
};

/// One step of a batch, in domain types.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepInput {
    /// The robot that moved and sensed (its index in the fleet; 0 in a single-robot session).
    #[serde(default)]
    pub robot: usize,
    /// Client sequence number: a step whose seq was applied before is skipped as a duplicate;
    /// one at or below the last applied seq that was not refuses its batch (see
    /// [`super::seqs`]).
    pub seq: Option<u64>,
    /// Client time stamp [s], kept in the trajectory; the filter uses only `dt`.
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
    /// order once the window has passed it (see [`Fleet::reorder_window`]).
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
    pub pruned: Vec<String>,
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

/// Confirmed (in the state) or provisional (held outside it until seen often enough).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LandmarkStatus {
    /// Part of the joint state.
    Confirmed,
    /// A candidate feature outside the state.
    Provisional,
}

/// A landmark as readers see it.
#[derive(Debug, Clone, PartialEq)]
pub struct LandmarkView {
    /// Its name.
    pub id: String,
    /// World position [m].
    pub position: Vector2<f64>,
    /// 2×2 position covariance.
    pub covariance: Matrix2<f64>,
    /// Confirmed or provisional.
    pub status: LandmarkStatus,
    /// Sightings that went into it.
    pub observations: u64,
}

/// Per-session counters and timings.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SessionStats {
    /// The filter's lifetime counters.
    pub filter: FilterStats,
    /// Batches accepted (refused ones change nothing, not even this).
    pub batches: u64,
    /// Steps applied.
    pub steps_applied: u64,
    /// Steps skipped as duplicates.
    pub steps_duplicate: u64,
    /// Total time spent in the filter.
    pub apply_time_total: Duration,
    /// Longest single step.
    pub apply_time_max_step: Duration,
    /// State dimension `n`.
    pub state_dim: usize,
    /// Bytes held by P.
    pub covariance_bytes: usize,
    /// Landmarks in the state.
    pub landmarks: usize,
    /// Provisional features.
    pub provisional: usize,
}

/// The cheap published view: pose, map and stats after the last batch.
#[derive(Debug, Clone, PartialEq)]
pub struct MapSnapshot {
    /// Bumped by every batch that applied a step; ETags and SSE ids derive from it.
    pub version: u64,
    /// Last applied seq.
    pub seq: Option<u64>,
    /// Stamp of the last applied step that had one.
    pub stamp: Option<f64>,
    /// Current pose.
    pub pose: Pose2,
    /// Its 3×3 covariance.
    pub pose_covariance: Matrix3<f64>,
    /// Confirmed landmarks in state order, then provisional ones.
    pub landmarks: Vec<LandmarkView>,
    /// Counters and timings.
    pub stats: SessionStats,
    /// Every robot of a multi-robot session, in state order; empty for a single robot.
    pub robots: Vec<RobotView>,
    /// Steps held in the reorder buffer.
    pub queued: usize,
}

/// One robot of a multi-robot session as readers see it.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotView {
    /// Its name.
    pub name: String,
    /// Current pose.
    pub pose: Pose2,
    /// Its 3×3 covariance.
    pub covariance: Matrix3<f64>,
    /// Accepted and applied progress.
    pub progress: RobotProgress,
}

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
/// filter so that the log after it replays bit for bit.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct FleetProgress {
    /// Per robot, in state order.
    pub robots: Vec<RobotProgress>,
    /// Stamp of the last applied step: nothing older may be accepted.
    pub watermark: Option<f64>,
    /// Accepted steps not applied yet, in application order (stamp, then arrival).
    pub pending: Vec<StepInput>,
    /// Per robot, the seqs accepted (applied or queued), as [`super::seqs`] remembers them;
    /// empty in a state stored before they were (then each robot's `seq` and everything below
    /// it counts as accepted).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub accepted: Vec<SeqRuns>,
}

/// One trajectory entry.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryPoint {
    /// 0 for the initial pose, then 1, 2, … per applied step (in a multi-robot session the
    /// initial poses take 0..R and the index counts every robot's steps).
    pub index: u64,
    /// The robot whose pose this is (0 in a single-robot session).
    #[serde(default)]
    pub robot: usize,
    /// The step's seq.
    pub seq: Option<u64>,
    /// The step's stamp.
    pub stamp: Option<f64>,
    /// The pose estimate right after that step (not smoothed later).
    pub pose: Pose2,
}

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

/// An entity of a covariance query.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Entity {
    /// x, y, θ (of the first robot in a multi-robot session).
    Robot,
    /// x, y, θ of a named robot of a multi-robot session.
    NamedRobot(String),
    /// x, y of a named landmark in the state.
    Landmark(String),
}

/// A joint covariance block.
#[derive(Debug, Clone, PartialEq)]
pub struct CovarianceBlock {
    /// Session version it was read at.
    pub version: u64,
    /// Row (and column) labels, e.g. `robot.theta`, `L3.x`.
    pub labels: Vec<String>,
    /// The block, `labels.len()` square.
    pub matrix: DMatrix<f64>,
}

/// A copy of the full state.
#[derive(Debug, Clone, PartialEq)]
pub struct StateCopy {
    /// Session version it was read at.
    pub version: u64,
    /// Last applied seq.
    pub seq: Option<u64>,
    /// Component labels.
    pub labels: Vec<String>,
    /// The mean.
    pub mean: Vec<f64>,
    /// The covariance.
    pub covariance: DMatrix<f64>,
}

/// A session's whole state after some batch: what the store checkpoints and export carries.
/// Restored with the session's spec it gives a session whose every later batch answers bit for
/// bit as the original's would.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Checkpoint {
    /// The filter without its configuration (that is in the spec).
    pub filter: FilterSnapshot,
    /// Highest seq applied.
    pub last_seq: Option<u64>,
    /// The applied seqs a single-robot session remembers (see [`super::seqs`]); `None` in a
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

/// Mutable per-session state, behind the std mutex.
#[derive(Clone)]
struct SessionState {
    /// The estimator.
    filter: EkfSlam,
    /// Highest seq applied so far.
    last_seq: Option<u64>,
    /// The applied seqs remembered (single-robot sessions; a fleet keeps them per robot).
    applied: SeqRuns,
    /// Stamp of the last applied step that had one.
    last_stamp: Option<f64>,
    /// See [`MapSnapshot::version`].
    version: u64,
    /// The newest poses, bounded by `Limits::trajectory_capacity`.
    trajectory: VecDeque<TrajectoryPoint>,
    /// Index the next trajectory point gets.
    next_index: u64,
    /// Counters and timings.
    stats: SessionStats,
    /// `stats.batches` at the last checkpoint the store took.
    checkpointed: u64,
    /// Trajectory points below this index are in the store's trajectory segments.
    segmented: u64,
    /// The reorder buffer and per-robot progress of a multi-robot session.
    fleet: Option<FleetState>,
    /// With a smoother: the keyframes the kept trajectory needs, oldest first.
    keyframes: VecDeque<KeyframeRecord>,
    /// Set by a step an operation of which the filter refused because it would have made the
    /// state non-finite (see [`EkfSlam::may_overflow`]); read after a trial run.
    non_finite: bool,
}

/// [`FleetProgress`] plus the session's fixed ordering settings.
#[derive(Clone)]
struct FleetState {
    /// Robot names, in state order.
    names: Vec<String>,
    /// See [`Fleet::reorder_window`].
    window: f64,
    /// The durable part.
    progress: FleetProgress,
}

/// One robot's filter and everything around it.
pub struct Session {
    /// Registry key.
    id: SessionId,
    /// What it was created from; immutable, so read without locks.
    spec: SessionSpec,
    /// Its robots when it has several; immutable.
    fleet: Fleet,
    /// Creation time, for listings.
    created_at: SystemTime,
    /// Server limits in force at creation.
    limits: Limits,
    /// The filter. Held only for validation + application or a short read (a covariance
    /// block); never across an await.
    state: Mutex<SessionState>,
    /// Batches take turns here (tokio's mutex is FIFO), so a session applies them in arrival
    /// order; the owned guard rides into the blocking task.
    queue: Arc<tokio::sync::Mutex<()>>,
    /// Swapped after each batch; readers clone the `Arc` and never touch `state`.
    snapshot: RwLock<Arc<MapSnapshot>>,
    /// Permits for [`Session::read`]: the blocking-pool threads this session's lock-taking
    /// reads may hold at once.
    readers: Arc<tokio::sync::Semaphore>,
    /// Applied-batch events for SSE.
    events: EventHub,
    /// Server-wide counters this session adds to.
    counters: Arc<Counters>,
    /// Set on delete so queued batches are refused.
    deleted: AtomicBool,
    /// Where batches are logged before they are applied; `None` keeps the session in memory.
    store: Option<Arc<dyn SessionStore>>,
    /// Bytes this session counts in the server's memory budget (see [`super::memory`]).
    charged: std::sync::atomic::AtomicU64,
    /// Who it belongs to (the owner of the token that created it); `None` when the server ran
    /// without tokens. Immutable and persisted, so isolation survives restarts.
    owner: Option<String>,
}

impl std::fmt::Debug for Session {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Session")
            .field("id", &self.id)
            .finish_non_exhaustive()
    }
}

/// Covariance work [multiply-adds] up to which a batch is applied on an async worker: ~50 µs.
const LIGHT_WORK: u64 = 1 << 17;

/// Reads of one session that may wait for its filter lock on the blocking pool at once (see
/// [`Session::read`]); more wait for a turn without holding a thread, so one busy session's
/// readers cannot take the whole pool from other sessions' batches.
const READERS_PER_SESSION: usize = 4;

fn warn_checkpoint(id: SessionId, e: &SessionError) {
    tracing::warn!(session = %id, error = %e, "checkpoint failed; the log keeps every batch");
}

/// Whether step `step` with seq `seq` is fresh (to be applied) or a duplicate (skipped) against
/// the seqs `runs` remembers and the fresh ones `batch` of earlier steps of its batch.
/// `max_gap`: the live rules, which refuse a seq out of order or too far ahead; `None` when
/// replaying the log, which holds only batches once accepted, so an out-of-order seq there
/// comes from a release that skipped it as a duplicate, and is skipped again.
fn fresh_seq(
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

impl Session {
    /// A new session from a validated spec, at its initial state.
    pub(crate) fn new(
        id: SessionId,
        spec: SessionSpec,
        fleet: Fleet,
        limits: Limits,
        counters: Arc<Counters>,
        store: Option<Arc<dyn SessionStore>>,
    ) -> Self {
        let st = SessionState::initial(&spec, &fleet);
        Self::with_state(
            id,
            (spec, fleet),
            SystemTime::now(),
            limits,
            counters,
            store,
            st,
        )
    }

    /// The same session belonging to `owner` (set before it is admitted, never after).
    pub(crate) fn owned_by(mut self, owner: Option<String>) -> Self {
        self.owner = owner;
        self
    }

    /// A session from a validated spec at a checkpointed state (recovery, import).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn restored(
        id: SessionId,
        spec: SessionSpec,
        fleet: Fleet,
        created_at: SystemTime,
        limits: Limits,
        counters: Arc<Counters>,
        store: Option<Arc<dyn SessionStore>>,
        checkpoint: Option<Checkpoint>,
    ) -> Result<Self, SnapshotError> {
        let st = match checkpoint {
            None => SessionState::initial(&spec, &fleet),
            Some(c) => SessionState::from_checkpoint(&spec, &fleet, c, limits.trajectory_capacity)?,
        };
        Ok(Self::with_state(
            id,
            (spec, fleet),
            created_at,
            limits,
            counters,
            store,
            st,
        ))
    }

    fn with_state(
        id: SessionId,
        (spec, fleet): (SessionSpec, Fleet),
        created_at: SystemTime,
        limits: Limits,
        counters: Arc<Counters>,
        store: Option<Arc<dyn SessionStore>>,
        st: SessionState,
    ) -> Self {
        let snapshot = RwLock::new(Arc::new(st.snapshot()));
        Self {
            id,
            spec,
            fleet,
            created_at,
            limits,
            state: Mutex::new(st),
            queue: Arc::new(tokio::sync::Mutex::new(())),
            snapshot,
            readers: Arc::new(tokio::sync::Semaphore::new(READERS_PER_SESSION)),
            events: EventHub::new(limits.event_replay),
            counters,
            deleted: AtomicBool::new(false),
            store,
            charged: std::sync::atomic::AtomicU64::new(0),
            owner: None,
        }
    }

    /// The session id.
    pub fn id(&self) -> SessionId {
        self.id
    }

    /// What the session was created from.
    pub fn spec(&self) -> &SessionSpec {
        &self.spec
    }

    /// Its robots (none for a single-robot session).
    pub fn fleet(&self) -> &Fleet {
        &self.fleet
    }

    /// When it was created.
    pub fn created_at(&self) -> SystemTime {
        self.created_at
    }

    /// Who it belongs to; `None` for a session created without tokens.
    pub fn owner(&self) -> Option<&str> {
        self.owner.as_deref()
    }

    /// The latest published snapshot (no filter lock).
    pub fn snapshot(&self) -> Arc<MapSnapshot> {
        self.snapshot
            .read()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .clone()
    }

    /// The session's event hub.
    pub fn events(&self) -> &EventHub {
        &self.events
    }

    /// Refuses batches from now on; false if it already was.
    pub(crate) fn begin_delete(&self) -> bool {
        !self.deleted.swap(true, Ordering::SeqCst)
    }

    /// Undoes [`Session::begin_delete`] when the store could not delete the data.
    pub(crate) fn cancel_delete(&self) {
        self.deleted.store(false, Ordering::SeqCst);
    }

    /// Ends the session's event streams once it is gone, and its count in the memory budget.
    pub(crate) fn finish_delete(&self) {
        self.events.close();
        self.uncharge();
    }

    fn lock(&self) -> Result<MutexGuard<'_, SessionState>, SessionError> {
        self.state.lock().map_err(|_| SessionError::Poisoned)
    }

    /// Read access to the filter under the short lock (tools, tests, extensions).
    pub fn with_filter<R>(&self, f: impl FnOnce(&EkfSlam) -> R) -> Result<R, SessionError> {
        Ok(f(&self.lock()?.filter))
    }

    /// Applies a batch whole or not at all, after every batch that arrived before it.
    ///
    /// A light batch (see [`Session::is_light`]) runs on the calling async worker: it costs
    /// less than handing it to another thread would, and with a store its log write is awaited
    /// without holding a thread. Anything heavier runs on the blocking pool, so a large map
    /// never stalls the async workers.
    pub async fn apply(
        self: &Arc<Self>,
        steps: Vec<StepInput>,
    ) -> Result<BatchResult, SessionError> {
        self.submit(steps, false).await
    }

    /// [`Session::apply`] for any session: in a multi-robot session the steps (each naming its
    /// robot) join the reorder buffer and whatever the window releases is applied in stamp
    /// order; `flush` releases everything queued.
    pub async fn submit(
        self: &Arc<Self>,
        steps: Vec<StepInput>,
        flush: bool,
    ) -> Result<BatchResult, SessionError> {
        self.submit_within(steps, flush, &Admission::new()).await
    }

    /// [`Session::submit`] for a request with a deadline: the batch is applied only if it is
    /// admitted (gets its turn) before `admission` expires, and once admitted it is applied
    /// and answered whatever the deadline says (see [`Admission`]). Waiting for the turn is
    /// the only part a deadline may cut short.
    pub async fn submit_within(
        self: &Arc<Self>,
        steps: Vec<StepInput>,
        flush: bool,
        admission: &Admission,
    ) -> Result<BatchResult, SessionError> {
        let turn = self.queue.clone().lock_owned().await;
        if !admission.admit() {
            return Err(SessionError::TimedOut);
        }
        if !self.is_light(&steps) {
            let me = self.clone();
            return tokio::task::spawn_blocking(move || {
                let _turn = turn;
                me.submit_blocking(&steps, flush)
            })
            .await
            .map_err(|e| SessionError::Internal(e.to_string()))?;
        }
        let Some(store) = self.store.clone() else {
            // Nothing below awaits: the batch cannot be cut short by a dropped request.
            let _turn = turn;
            let n = self.admit(&steps, flush)?;
            return Ok(self.commit(n, &steps, flush)?.0);
        };
        let n = self.admit(&steps, flush)?;
        // The batch's record is written on this worker. With `os` durability that is all, and
        // nothing awaits between the write and the apply, so a dropped request cannot split
        // them, and no thread is woken.
        let unsynced = match store.log_batch(self.id, n, &steps, flush) {
            Err(e) => return Err(self.storage_error(e)),
            Ok(Some(unsynced)) => unsynced,
            Ok(None) => {
                let (result, due) = self.commit(n, &steps, flush)?;
                if due {
                    // The batch is durable and applied: a checkpoint that cannot even be
                    // encoded costs a longer replay, not this answer.
                    if let Err(e) = self.checkpoint_in_background(turn, store) {
                        warn_checkpoint(self.id, &e);
                    }
                }
                return Ok(result);
            }
        };
        // fsync durability: the sync is awaited in a task of its own, because once logged, a
        // batch must be applied even if the request that brought it is dropped (client gone,
        // timeout), or memory would fall behind the log.
        let me = self.clone();
        tokio::spawn(async move {
            unsynced.await.map_err(|e| me.storage_error(e))?;
            let (result, due) = me.commit(n, &steps, flush)?;
            if due {
                // As with `os`: the checkpoint is written while the turn waits in a task.
                if let Err(e) = me.checkpoint_in_background(turn, store) {
                    warn_checkpoint(me.id, &e);
                }
            }
            Ok(result)
        })
        .await
        .map_err(|e| SessionError::Internal(e.to_string()))?
    }

    /// A due checkpoint after a durable, applied batch: encoded now, under the session's turn,
    /// and written by the writer while the turn waits in a task (the next batch follows it).
    fn checkpoint_in_background(
        self: &Arc<Self>,
        turn: tokio::sync::OwnedMutexGuard<()>,
        store: Arc<dyn SessionStore>,
    ) -> Result<(), SessionError> {
        let Some((upto, next_index, record)) = self.checkpoint_record()? else {
            return Ok(());
        };
        let written = store.checkpoint_async(self.id, record);
        let me = self.clone();
        tokio::spawn(async move {
            let _turn = turn;
            match written.await {
                Ok(()) => {
                    if let Err(e) = me.checkpointed(upto, next_index) {
                        warn_checkpoint(me.id, &e);
                    }
                }
                Err(e) => warn_checkpoint(me.id, &e.into()),
            }
        });
        Ok(())
    }

    /// Whether a batch is cheap enough to apply on an async worker: known or nearest-neighbour
    /// association (a JCBB search may spend its whole per-step work budget, milliseconds; see
    /// [`crate::slam::association`]) and at most
    /// [`LIGHT_WORK`] multiply-adds of covariance work, estimated as one `n²` pass per
    /// prediction and per sighting, `n` the dimension the batch could grow the state to (each
    /// sighting may add a landmark: a first batch naming 1000 landmarks is not light). A
    /// 20-landmark robot posting one scan is ~10⁴.
    fn is_light(&self, steps: &[StepInput]) -> bool {
        if self.spec.filter.association.mode == AssociationMode::Jcbb {
            return false;
        }
        let Ok(st) = self.state.try_lock() else {
            // A reader holds the lock (a state copy of a big map, say): let a thread wait.
            return false;
        };
        // A multi-robot batch may release every queued step too.
        let queued = st.fleet.iter().flat_map(|f| f.progress.pending.iter());
        let (passes, sightings) = steps.iter().chain(queued).fold((0u64, 0u64), |(p, o), s| {
            let k = s.observations.len() as u64;
            (p + 1 + k + s.robot_sightings.len() as u64, o + k)
        });
        // A landmark takes at most 3 entries (x, y and a signature in the state).
        let n = (st.filter.state().dim() as u64).saturating_add(3 * sightings);
        drop(st);
        passes.saturating_mul(n.saturating_mul(n)) <= LIGHT_WORK
    }

    /// [`Session::apply`] on the calling thread, without queueing: for synchronous callers that
    /// serialise their own batches. With a store it blocks until the batch is durable (a WAL
    /// commit, an fsync with [`super::Durability::Fsync`]): call it from a blocking thread.
    pub fn apply_blocking(&self, steps: &[StepInput]) -> Result<BatchResult, SessionError> {
        self.submit_blocking(steps, false)
    }

    /// [`Session::submit`] on the calling thread, as [`Session::apply_blocking`].
    pub fn submit_blocking(
        &self,
        steps: &[StepInput],
        flush: bool,
    ) -> Result<BatchResult, SessionError> {
        let n = self.admit(steps, flush)?;
        if let Some(store) = &self.store {
            store
                .append(self.id, n, steps, flush)
                .map_err(|e| self.storage_error(e))?;
        }
        let (result, due) = self.commit(n, steps, flush)?;
        if due {
            // Once every `snapshot_every` batches this one waits for a second commit. A
            // failure costs nothing but a longer replay: the log it would truncate stays.
            if let Err(e) = self.checkpoint_if_dirty() {
                warn_checkpoint(self.id, &e);
            }
        }
        Ok(result)
    }

    /// Validates a batch against the current state; returns the number it will have in the
    /// log. The caller holds the session's queue turn (or serialises batches itself), so the
    /// state cannot move between this check and [`Session::commit`]. A batch with no steps is
    /// refused ([`SessionError::EmptyBatch`]: it is neither counted nor logged) unless it
    /// flushes a multi-robot session's queue.
    fn admit(&self, steps: &[StepInput], flush: bool) -> Result<u64, SessionError> {
        if self.deleted.load(Ordering::SeqCst) {
            return Err(SessionError::NotFound(self.id.to_string()));
        }
        let st = self.lock()?;
        let empty = steps.is_empty() && !(flush && st.fleet.is_some());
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
    fn reserve_growth(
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
    fn settle(&self, st: &SessionState) {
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
    fn trial(&self, st: &SessionState, steps: &[StepInput]) -> Result<(), SessionError> {
        let queued = st.fleet.iter().flat_map(|f| f.progress.pending.iter());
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

    /// A failed log write: the batch was not applied. (Deleted meanwhile: not found.)
    fn storage_error(&self, e: super::StoreError) -> SessionError {
        if self.deleted.load(Ordering::SeqCst) {
            SessionError::NotFound(self.id.to_string())
        } else {
            SessionError::Storage(e)
        }
    }

    /// Applies admitted (and, with a store, logged) batch `n`, publishes the snapshot and the
    /// event; returns the result and whether a checkpoint is due.
    fn commit(
        &self,
        n: u64,
        steps: &[StepInput],
        flush: bool,
    ) -> Result<(BatchResult, bool), SessionError> {
        let mut st = self.lock()?;
        if st.stats.batches + 1 != n {
            return Err(SessionError::Internal(
                "batches of one session were applied concurrently".into(),
            ));
        }
        let before = st.filter.stats().clone();
        let (result, event) = st.apply_all(steps, flush, self.limits.trajectory_capacity);
        self.settle(&st);
        let snap = Arc::new(st.snapshot());
        *self
            .snapshot
            .write()
            .unwrap_or_else(std::sync::PoisonError::into_inner) = snap.clone();
        if let Some(ev) = event {
            self.events.publish(Arc::new(ev.finish(&snap)));
        }
        let after = st.filter.stats().clone();
        let due = self
            .store
            .as_ref()
            .is_some_and(|store| st.stats.batches - st.checkpointed >= store.snapshot_every());
        drop(st);
        self.counters.record_batch(&result, &before, &after);
        Ok((result, due))
    }

    /// Checkpoints the session if it has batches since its last checkpoint: after every
    /// `snapshot_every` batches, and at graceful shutdown so the next start replays nothing.
    /// The record is encoded under the lock (it must be the state after exactly the last
    /// batch; the session's queue turn keeps the next one out), written after it. Blocking.
    pub(crate) fn checkpoint_if_dirty(&self) -> Result<(), SessionError> {
        let Some(store) = &self.store else {
            return Ok(());
        };
        if let Some((upto, next_index, record)) = self.checkpoint_record()? {
            store.checkpoint(self.id, record)?;
            self.checkpointed(upto, next_index)?;
        }
        Ok(())
    }

    /// Checkpoints the session even with nothing new since its last checkpoint (a second copy
    /// of the same state), so that it no longer needs the log records before it: for a quiet
    /// session that holds the log back (see [`super::store::Store::laggards`]).
    pub async fn refresh_checkpoint(self: &Arc<Self>) -> Result<(), SessionError> {
        let Some(store) = self.store.clone() else {
            return Ok(());
        };
        let turn = self.queue.clone().lock_owned().await;
        let me = self.clone();
        tokio::task::spawn_blocking(move || {
            let _turn = turn;
            let (upto, next_index, record) = {
                let st = me.lock()?;
                let record = st.record(me.limits.trajectory_capacity);
                (st.stats.batches, st.next_index, record)
            };
            store.checkpoint(me.id, record)?;
            me.checkpointed(upto, next_index)
        })
        .await
        .map_err(|e| SessionError::Internal(e.to_string()))?
    }

    /// The checkpoint record of the state now, if it has batches since the last checkpoint,
    /// with the batch count and trajectory index it covers.
    fn checkpoint_record(&self) -> Result<Option<(u64, u64, CheckpointRecord)>, SessionError> {
        let st = self.lock()?;
        if st.stats.batches == st.checkpointed {
            return Ok(None);
        }
        let record = st.record(self.limits.trajectory_capacity);
        Ok(Some((st.stats.batches, st.next_index, record)))
    }

    /// Notes a stored checkpoint. Only after the write: after a failed one the next attempt
    /// stores the same trajectory points again.
    fn checkpointed(&self, upto: u64, next_index: u64) -> Result<(), SessionError> {
        let mut st = self.lock()?;
        st.checkpointed = st.checkpointed.max(upto);
        st.segmented = st.segmented.max(next_index);
        Ok(())
    }

    /// Re-applies logged batch `n` during recovery: validated again (a log is input too), but
    /// without server limits (they may have changed since), counters or events.
    pub(crate) fn replay(
        &self,
        n: u64,
        steps: &[StepInput],
        flush: bool,
    ) -> Result<(), SessionError> {
        let mut st = self.lock()?;
        if n != st.stats.batches + 1 {
            return Err(SessionError::Internal(format!(
                "batch {n} follows batch {}",
                st.stats.batches
            )));
        }
        self.check(&st, steps, false)?;
        st.apply_all(steps, flush, self.limits.trajectory_capacity);
        Ok(())
    }

    /// Publishes the state after recovery (readers see it) and notes where it stands.
    pub(crate) fn finish_recovery(&self) -> Result<u64, SessionError> {
        let st = self.lock()?;
        *self
            .snapshot
            .write()
            .unwrap_or_else(std::sync::PoisonError::into_inner) = Arc::new(st.snapshot());
        Ok(st.stats.batches - st.checkpointed)
    }

    /// The whole state as a [`Checkpoint`].
    pub(crate) fn checkpoint(&self) -> Result<Checkpoint, SessionError> {
        Ok(self.lock()?.checkpoint(true))
    }

    /// The whole state as a [`Checkpoint`], for export. Refused when the state holds a
    /// non-finite number, which JSON cannot carry.
    pub fn export(&self) -> Result<Checkpoint, SessionError> {
        let c = self.checkpoint()?;
        if !c.is_finite() {
            return Err(SessionError::NotExportable(
                "the state holds a NaN or infinite value".into(),
            ));
        }
        Ok(c)
    }

    /// Whole-batch validation: nothing is applied unless every step would be. `limits`:
    /// whether the server's batch-size limits apply (not when replaying the log). Returns the
    /// most landmarks the batch can add (exact with known correspondences).
    fn check(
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
        let mut batch_seqs = Vec::new();
        let mut progress = st.fleet.as_ref().map(|f| f.progress.clone());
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
            if let Some(fl) = &st.fleet {
                if s.robot >= fl.names.len() {
                    return Err(SessionError::UnknownRobot(s.robot.to_string()));
                }
                let p = progress.as_mut().expect("a fleet has its progress");
                fresh.extend(FleetState::check(p, i, s, max_gap)?);
            } else if s.robot != 0 || !s.robot_sightings.is_empty() {
                return Err(SessionError::NotMultiRobot);
            }
            st.filter
                .validate_robot(
                    s.robot,
                    s.control.as_ref(),
                    &s.observations,
                    &s.robot_sightings,
                )
                .map_err(|error| SessionError::Step { step: i, error })?;
            if st.fleet.is_none() {
                match s.seq {
                    None => fresh.push(s),
                    Some(q) => {
                        if fresh_seq(&st.applied, &batch_seqs, i, q, max_gap)? {
                            batch_seqs.push(q);
                            fresh.push(s);
                        }
                    }
                }
            }
        }
        let f = &st.filter;
        // Queued steps will create their landmarks too.
        let queued = st.fleet.iter().flat_map(|fl| fl.progress.pending.iter());
        let sightings = fresh
            .iter()
            .copied()
            .chain(queued)
            .flat_map(|s| s.observations.iter());
        let limit = f.config().landmarks.max_landmarks;
        if f.config().association.mode == AssociationMode::Known {
            let new = f.new_names(sightings);
            let would = f.landmarks().len() + new;
            if would > limit {
                return Err(SessionError::TooManyLandmarks { would, limit });
            }
            return Ok(new);
        }
        // Unknown correspondences: each sighting may start a landmark, up to the limit.
        Ok(sightings
            .count()
            .min(limit.saturating_sub(f.landmarks().len())))
    }

    /// Runs `read`, which takes the filter lock (a state copy, a covariance block, a
    /// trajectory page, an export), on the blocking pool, and whatever it then builds from the
    /// copy (serialising it) with it: a batch holds that lock while it applies, and a reader
    /// waiting for it on an async worker would stall every request that worker serves. At
    /// most [`READERS_PER_SESSION`] of one session's reads hold a thread; later ones wait for
    /// a turn without one.
    pub async fn read<R: Send + 'static>(
        self: &Arc<Self>,
        read: impl FnOnce(&Session) -> R + Send + 'static,
    ) -> Result<R, SessionError> {
        let internal = |e: String| SessionError::Internal(e);
        let permit = self
            .readers
            .clone()
            .acquire_owned()
            .await
            .map_err(|e| internal(e.to_string()))?;
        let me = self.clone();
        tokio::task::spawn_blocking(move || {
            let _permit = permit;
            read(&me)
        })
        .await
        .map_err(|e| internal(e.to_string()))
    }

    /// The joint covariance block of `of`, in that order, under the short lock.
    pub fn covariance(
        &self,
        of: &[Entity],
        max_dim: usize,
    ) -> Result<CovarianceBlock, SessionError> {
        let st = self.lock()?;
        let f = &st.filter;
        let mut idx = Vec::new();
        let mut labels = Vec::new();
        for e in of {
            match e {
                Entity::Robot => {
                    idx.extend([0, 1, 2]);
                    labels.extend(["robot.x", "robot.y", "robot.theta"].map(String::from));
                }
                Entity::NamedRobot(name) => {
                    let r = self
                        .fleet
                        .index(name)
                        .ok_or_else(|| SessionError::UnknownRobot(name.clone()))?;
                    let o = f.robot_offset(r);
                    idx.extend([o, o + 1, o + 2]);
                    labels.extend(["x", "y", "theta"].map(|c| format!("robot:{name}.{c}")));
                }
                Entity::Landmark(id) => {
                    let slot = f
                        .slot(id)
                        .ok_or_else(|| SessionError::UnknownLandmark(id.clone()))?;
                    let o = f.landmark_offset(slot);
                    idx.extend([o, o + 1]);
                    labels.extend([format!("{id}.x"), format!("{id}.y")]);
                }
            }
            if idx.len() > max_dim {
                return Err(SessionError::StateTooLarge {
                    dim: idx.len(),
                    max: max_dim,
                });
            }
        }
        Ok(CovarianceBlock {
            version: st.version,
            labels,
            matrix: f.state().block(&idx),
        })
    }

    /// A copy of the full mean and covariance, refused when `n > max_dim`.
    pub fn state_copy(&self, max_dim: usize) -> Result<StateCopy, SessionError> {
        let st = self.lock()?;
        let f = &st.filter;
        let dim = f.state().dim();
        if dim > max_dim {
            return Err(SessionError::StateTooLarge { dim, max: max_dim });
        }
        let mut labels: Vec<String> = if self.fleet.is_multi() {
            self.fleet
                .robots
                .iter()
                .flat_map(|r| ["x", "y", "theta"].map(|c| format!("robot:{}.{c}", r.name)))
                .collect()
        } else {
            ["robot.x", "robot.y", "robot.theta"]
                .map(String::from)
                .into()
        };
        // Clones: `robot.clone3.x`, or `robot:{name}.clone3.x` in a fleet.
        let robot_prefixes: Vec<String> = if self.fleet.is_multi() {
            self.fleet
                .robots
                .iter()
                .map(|r| format!("robot:{}", r.name))
                .collect()
        } else {
            vec!["robot".into()]
        };
        for prefix in &robot_prefixes {
            for k in 0..f.config().clone_slots() {
                labels.extend(["x", "y", "theta"].map(|c| format!("{prefix}.clone{k}.{c}")));
            }
        }
        let sig = matches!(f.config().signature, SignatureMode::State { .. });
        for lm in f.landmarks() {
            labels.push(format!("{}.x", lm.id));
            labels.push(format!("{}.y", lm.id));
            if sig {
                labels.push(format!("{}.s", lm.id));
            }
        }
        Ok(StateCopy {
            version: st.version,
            seq: st.last_seq,
            labels,
            mean: f.state().mean().to_vec(),
            covariance: f.state().to_matrix(),
        })
    }

    /// Up to `limit` trajectory points with `index > since`, oldest first, and the session
    /// version they were read at.
    pub fn trajectory(
        &self,
        since: Option<u64>,
        limit: usize,
    ) -> Result<(u64, Vec<TrajectoryPoint>), SessionError> {
        self.robot_trajectory(None, since, limit)
    }

    /// [`Session::trajectory`] of one robot (`None`: every robot's points, interleaved).
    pub fn robot_trajectory(
        &self,
        robot: Option<usize>,
        since: Option<u64>,
        limit: usize,
    ) -> Result<(u64, Vec<TrajectoryPoint>), SessionError> {
        self.robot_trajectory_as(robot, since, limit, false)
    }

    /// [`Session::robot_trajectory`], smoothed (see [`crate::slam::smoother`]) when
    /// `smoothed`: each point as the fixed-lag smoother has it now, final once its keyframes
    /// have left the window. Refused for a session without a smoother.
    pub fn robot_trajectory_as(
        &self,
        robot: Option<usize>,
        since: Option<u64>,
        limit: usize,
        smoothed: bool,
    ) -> Result<(u64, Vec<TrajectoryPoint>), SessionError> {
        if smoothed && self.spec.filter.smoother.is_none() {
            return Err(SessionError::NoSmoother);
        }
        let st = self.lock()?;
        let start = since.map_or(0, |s| s.saturating_add(1));
        let first = st.trajectory.front().map_or(0, |p| p.index);
        let skip = usize::try_from(start.saturating_sub(first)).unwrap_or(usize::MAX);
        let pts = st
            .trajectory
            .iter()
            .skip(skip)
            .filter(|p| robot.is_none_or(|r| p.robot == r))
            .take(limit)
            .copied()
            .collect();
        let mut pts: Vec<TrajectoryPoint> = pts;
        if smoothed {
            for r in 0..st.filter.robot_count() {
                let mut mine: Vec<TrajectoryPoint> =
                    pts.iter().filter(|p| p.robot == r).copied().collect();
                st.smoothed(r, &mut mine);
                let mut it = mine.into_iter();
                for p in pts.iter_mut().filter(|p| p.robot == r) {
                    *p = it.next().expect("same points");
                }
            }
        }
        Ok((st.version, pts))
    }
}

/// An event being assembled during a batch; finished against the new snapshot.
struct PendingEvent {
    steps_applied: usize,
    touched: HashSet<String>,
    removed: Vec<String>,
}

impl PendingEvent {
    fn finish(self, snap: &MapSnapshot) -> BatchEvent {
        let changed = snap
            .landmarks
            .iter()
            .filter(|l| self.touched.contains(&l.id))
            .cloned()
            .collect();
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

impl Checkpoint {
    /// Checks an imported state against the spec it comes with: shapes, finite numbers, a
    /// non-negative covariance diagonal, valid and unique names, the spec's map limit, and an
    /// ordered trajectory. (Positive semi-definiteness is not re-checked: O(n³).)
    pub fn check_import(&self, spec: &SessionSpec, fleet: &Fleet) -> Result<(), String> {
        if !self.is_finite() {
            return Err("every number must be finite".into());
        }
        let f = &self.filter;
        let limit = spec.filter.landmarks.max_landmarks;
        if f.landmarks.len() > limit {
            return Err(format!(
                "{} landmarks; the session allows {limit}",
                f.landmarks.len()
            ));
        }
        let mut names = HashSet::new();
        let ids = f.landmarks.iter().map(|l| &l.id);
        for id in ids.chain(f.provisional.iter().map(|p| &p.id)) {
            if !crate::slam::is_valid_landmark_name(id) {
                return Err("landmark names must be 1 to 128 characters".into());
            }
            if !names.insert(id.as_str()) {
                return Err(format!("landmark {id:?} appears twice"));
            }
        }
        let models: Vec<_> = fleet.robots.iter().map(|r| r.model).collect();
        let filter = if fleet.is_multi() {
            EkfSlam::restore_robots(spec.filter.clone(), &models, f.clone())
        } else {
            EkfSlam::restore(spec.filter.clone(), f.clone())
        }
        .map_err(|e| e.to_string())?;
        if self.fleet.as_ref().map(|p| p.robots.len()) != fleet.is_multi().then_some(models.len()) {
            return Err("the state's robots are not the session's".into());
        }
        if let Some(p) = &self.fleet {
            if p.pending.iter().any(|s| s.robot >= models.len()) {
                return Err("a queued step names a robot the session does not have".into());
            }
            let seqs_ok = p.accepted.is_empty()
                || (p.accepted.len() == p.robots.len()
                    && p.accepted
                        .iter()
                        .zip(&p.robots)
                        .all(|(a, r)| a.is_valid() && a.last() == r.seq));
            if !seqs_ok {
                return Err(
                    "accepted seqs must be ascending runs ending at each robot's seq".into(),
                );
            }
        }
        let seqs_ok = self
            .applied_seqs
            .as_ref()
            .is_none_or(|a| self.fleet.is_none() && a.is_valid() && a.last() == self.last_seq);
        if !seqs_ok {
            return Err("applied seqs must be ascending runs ending at last_seq".into());
        }
        let st = filter.state();
        if (0..st.dim()).any(|i| st.p(i, i) < 0.0) {
            return Err("the covariance has a negative variance".into());
        }
        if f.provisional
            .iter()
            .any(|p| p.covariance[(0, 0)] < 0.0 || p.covariance[(1, 1)] < 0.0)
        {
            return Err("a provisional feature has a negative variance".into());
        }
        let ordered = self.trajectory.windows(2).all(|w| w[0].index < w[1].index);
        let bounded = self
            .trajectory
            .last()
            .is_none_or(|p| p.index < self.next_index);
        if !ordered || !bounded {
            return Err("trajectory indices must increase and stay below next_index".into());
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
            return Err("keyframes must match the smoother, its robots and the trajectory".into());
        }
        if self
            .steps_applied
            .checked_add(self.steps_duplicate)
            .is_none()
        {
            return Err("step counters overflow".into());
        }
        Ok(())
    }

    /// True when every number is finite (what JSON can carry and an import accepts).
    pub fn is_finite(&self) -> bool {
        let f = &self.filter;
        let fin = |v: &f64| v.is_finite();
        f.mean.iter().all(fin)
            && f.covariance_lower.iter().all(fin)
            && f.landmarks
                .iter()
                .all(|l| l.evidence.is_finite() && l.label.is_none_or(|v| v.is_finite()))
            && f.provisional.iter().all(|p| {
                p.position.iter().all(fin)
                    && p.covariance.iter().all(fin)
                    && p.label.is_none_or(|v| v.is_finite())
            })
            && f.stats.nis_sum.is_finite()
            && self.last_stamp.is_none_or(|v| v.is_finite())
            && self
                .trajectory
                .iter()
                .all(|p| p.pose.is_finite() && p.stamp.is_none_or(|v| v.is_finite()))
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

impl FleetState {
    fn new(fleet: &Fleet, progress: Option<FleetProgress>) -> Self {
        Self {
            names: fleet.robots.iter().map(|r| r.name.clone()).collect(),
            window: fleet.reorder_window,
            progress: progress.unwrap_or_else(|| FleetProgress {
                robots: vec![RobotProgress::default(); fleet.robots.len()],
                watermark: None,
                pending: Vec::new(),
                accepted: vec![SeqRuns::default(); fleet.robots.len()],
            }),
        }
    }

    /// Whether step `s` (number `step` of its batch) may be accepted, advancing `p` as
    /// accepting it would: it needs a stamp no older than the last applied step's nor its
    /// robot's last accepted one. A seq its robot had accepted is a duplicate (`None`),
    /// whatever its stamp; one at or below its robot's last accepted seq that was not is
    /// refused, as in a single-robot session (see [`fresh_seq`] for `max_gap`).
    fn check<'a>(
        p: &mut FleetProgress,
        step: usize,
        s: &'a StepInput,
        max_gap: Option<u64>,
    ) -> Result<Option<&'a StepInput>, SessionError> {
        let watermark = p.watermark;
        if p.accepted.len() != p.robots.len() {
            // A state stored before accepted seqs were remembered.
            p.accepted = p.robots.iter().map(|r| SeqRuns::upto(r.seq)).collect();
        }
        let r = &mut p.robots[s.robot];
        let accepted = &mut p.accepted[s.robot];
        if let Some(q) = s.seq {
            if !fresh_seq(accepted, &[], step, q, max_gap)? {
                return Ok(None);
            }
        }
        let Some(t) = s.stamp else {
            return Err(SessionError::MissingStamp { step });
        };
        for limit in [watermark, r.stamp].into_iter().flatten() {
            if t < limit {
                return Err(SessionError::StampTooOld {
                    step,
                    stamp: t,
                    limit,
                });
            }
        }
        r.seq = s.seq.or(r.seq);
        r.stamp = Some(t);
        if let Some(q) = s.seq {
            accepted.push(q);
        }
        Ok(Some(s))
    }

    /// Queues an accepted step behind every queued one with a stamp not above its own (so
    /// equal stamps keep their arrival order).
    fn enqueue(&mut self, s: StepInput) {
        let t = s.stamp.unwrap_or(f64::NEG_INFINITY);
        let at = self
            .progress
            .pending
            .partition_point(|q| q.stamp.unwrap_or(f64::NEG_INFINITY) <= t);
        self.progress.pending.insert(at, s);
    }

    /// How many queued steps are due: those with a stamp at or below the newest accepted
    /// stamp minus the window, or at or below every robot's newest (no robot can still send
    /// anything older); all of them on `flush`.
    fn due(&self, flush: bool) -> usize {
        let pending = &self.progress.pending;
        if flush {
            return pending.len();
        }
        let stamps = || self.progress.robots.iter().map(|r| r.stamp);
        let newest = stamps().flatten().fold(f64::NEG_INFINITY, f64::max);
        let all_past = stamps()
            .map(|t| t.unwrap_or(f64::NEG_INFINITY))
            .fold(f64::INFINITY, f64::min);
        let limit = (newest - self.window).max(all_past);
        pending.partition_point(|q| q.stamp.unwrap_or(f64::NEG_INFINITY) <= limit)
    }
}

impl SessionState {
    /// The state of a new session.
    fn initial(spec: &SessionSpec, fleet: &Fleet) -> Self {
        let filter = if fleet.is_multi() {
            let robots: Vec<_> = fleet
                .robots
                .iter()
                .map(|r| (r.model, r.initial_pose, r.initial_covariance))
                .collect();
            EkfSlam::with_robots(spec.filter.clone(), &robots)
        } else {
            EkfSlam::new(
                spec.filter.clone(),
                spec.initial_pose,
                spec.initial_covariance,
            )
        };
        let trajectory: VecDeque<TrajectoryPoint> = (0..filter.robot_count())
            .map(|r| TrajectoryPoint {
                index: r as u64,
                robot: r,
                seq: None,
                stamp: None,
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
            last_seq: None,
            applied: SeqRuns::default(),
            last_stamp: None,
            version: 0,
            trajectory,
            stats: SessionStats::default(),
            checkpointed: 0,
            segmented: 0,
            fleet: fleet.is_multi().then(|| FleetState::new(fleet, None)),
            non_finite: false,
        }
    }

    /// The state a checkpoint describes; the trajectory keeps its newest `capacity` points.
    fn from_checkpoint(
        spec: &SessionSpec,
        fleet: &Fleet,
        c: Checkpoint,
        capacity: usize,
    ) -> Result<Self, SnapshotError> {
        let filter = if fleet.is_multi() {
            let models: Vec<_> = fleet.robots.iter().map(|r| r.model).collect();
            EkfSlam::restore_robots(spec.filter.clone(), &models, c.filter)?
        } else {
            EkfSlam::restore(spec.filter.clone(), c.filter)?
        };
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
            last_seq: c.last_seq,
            applied: c.applied_seqs.unwrap_or_else(|| SeqRuns::upto(c.last_seq)),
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
            fleet: fleet
                .is_multi()
                .then(|| FleetState::new(fleet, c.fleet.clone())),
            non_finite: false,
        })
    }

    /// Bytes the state holds, as the memory budget counts them: the covariance storage (with
    /// its slack), the mean and the kept trajectory.
    fn footprint(&self) -> u64 {
        let st = self.filter.state();
        let bytes = st.covariance_bytes()
            + 8 * st.dim()
            + self.trajectory.len() * std::mem::size_of::<TrajectoryPoint>();
        bytes as u64
    }

    /// The most [`SessionState::footprint`] can become after a batch of `steps` steps that
    /// adds `new_landmarks` landmarks: the covariance storage grown as
    /// [`crate::slam::GaussianState`] grows it, the trajectory up to `capacity`.
    fn footprint_after(&self, steps: usize, new_landmarks: usize, capacity: usize) -> u64 {
        let st = self.filter.state();
        let n = st.dim() + self.filter.config().landmark_dim() * new_landmarks;
        let cap = st.capacity();
        let cap = if n <= cap { cap } else { n + n / 8 + 16 };
        let points = (self.trajectory.len() + steps).min(capacity.max(1));
        (8 * cap as u64 * cap as u64)
            .saturating_add(8 * n as u64)
            .saturating_add((points * std::mem::size_of::<TrajectoryPoint>()) as u64)
    }

    /// The store's record of the state: all of it but the trajectory points already stored.
    fn record(&self, capacity: usize) -> CheckpointRecord {
        let front = self.trajectory.front().map_or(self.next_index, |p| p.index);
        let stored = usize::try_from(self.segmented.saturating_sub(front)).unwrap_or(usize::MAX);
        let fresh = self.trajectory.iter().skip(stored);
        let keep_from = self.next_index.saturating_sub(capacity as u64);
        CheckpointRecord::new(&self.checkpoint(false), fresh, keep_from)
    }

    /// The whole state (the trajectory only `with_trajectory`), for the store and export.
    /// O(n²).
    fn checkpoint(&self, with_trajectory: bool) -> Checkpoint {
        Checkpoint {
            filter: self.filter.snapshot(),
            last_seq: self.last_seq,
            applied_seqs: self.fleet.is_none().then(|| self.applied.clone()),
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
            fleet: self.fleet.as_ref().map(|f| f.progress.clone()),
            keyframes: self.keyframes.iter().copied().collect(),
        }
    }

    /// Applies a checked batch; returns the result and, when something applied, its event.
    /// In a multi-robot session the batch's fresh steps are queued and whatever is due (see
    /// [`FleetState::due`]) is applied in stamp order, steps of earlier batches included.
    fn apply_all(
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
        let Some(mut fleet) = self.fleet.take() else {
            for (i, s) in steps.iter().enumerate() {
                // `check` passed on the whole batch before: a seq that is not fresh is skipped.
                let fresh = s
                    .seq
                    .is_none_or(|q| fresh_seq(&self.applied, &[], i, q, None).unwrap_or(false));
                if !fresh {
                    self.stats.steps_duplicate += 1;
                    out.push(self.duplicate(s));
                    continue;
                }
                out.push(self.apply_one(s, capacity, &mut ev));
                if let Some(q) = s.seq {
                    self.applied.push(q);
                }
                self.last_seq = s.seq.or(self.last_seq);
            }
            return self.finish_batch(out, 0, ev);
        };
        // Queue the fresh steps; remember where this batch's ones sit in the queue.
        let mut mine: Vec<(usize, StepInput)> = Vec::new();
        for (i, s) in steps.iter().enumerate() {
            match FleetState::check(&mut fleet.progress, i, s, None) {
                Ok(Some(_)) => {
                    out.push(self.queued(s));
                    mine.push((i, s.clone()));
                    fleet.enqueue(s.clone());
                }
                // `check` passed on the whole batch before, so anything else is a duplicate.
                _ => {
                    self.stats.steps_duplicate += 1;
                    out.push(self.duplicate(s));
                }
            }
        }
        let due = fleet.due(flush);
        let released: Vec<StepInput> = fleet.progress.pending.drain(..due).collect();
        for s in &released {
            let outcome = self.apply_one(s, capacity, &mut ev);
            let r = &mut fleet.progress.robots[s.robot];
            r.applied_seq = s.seq.or(r.applied_seq);
            r.applied_stamp = s.stamp.or(r.applied_stamp);
            fleet.progress.watermark = s.stamp.or(fleet.progress.watermark);
            // Report it where it was posted, if it was posted in this batch.
            if let Some(k) = mine.iter().position(|(_, m)| m == s) {
                let (i, _) = mine.remove(k);
                out[i] = outcome;
            }
        }
        self.last_stamp = fleet.progress.watermark;
        let queued = fleet.progress.pending.len();
        let robot = steps.first().map_or(0, |s| s.robot);
        self.fleet = Some(fleet);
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
        let report = self.filter.step_robot_unchecked(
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
            seq: self.last_seq,
            pose: self.filter.pose(),
            queued,
        };
        (result, applied.then_some(ev))
    }

    /// Records the keyframe step `s` (the newest trajectory point) was cloned into, retiring
    /// the one its slot held, and forgets keyframes the kept trajectory no longer needs.
    fn keyframe(&mut self, s: &StepInput, k: KeyframeTaken) {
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
    fn smoothed(&self, robot: usize, points: &mut [TrajectoryPoint]) {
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

    fn push_point(&mut self, s: &StepInput, pose: Pose2, capacity: usize) {
        if self.trajectory.len() >= capacity.max(1) {
            self.trajectory.pop_front();
        }
        self.trajectory.push_back(TrajectoryPoint {
            index: self.next_index,
            robot: s.robot,
            seq: s.seq,
            stamp: s.stamp,
            pose,
        });
        self.next_index += 1;
    }

    fn snapshot(&self) -> MapSnapshot {
        let f = &self.filter;
        let mut landmarks: Vec<LandmarkView> = f
            .landmarks()
            .iter()
            .enumerate()
            .map(|(slot, l)| LandmarkView {
                id: l.id.clone(),
                position: f.landmark_position(slot),
                covariance: f.landmark_covariance(slot),
                status: LandmarkStatus::Confirmed,
                observations: l.observations,
            })
            .collect();
        landmarks.extend(f.provisional().iter().map(|p| LandmarkView {
            id: p.id.clone(),
            position: p.position,
            covariance: p.covariance,
            status: LandmarkStatus::Provisional,
            observations: u64::from(p.sightings),
        }));
        let mut stats = self.stats.clone();
        stats.filter = f.stats().clone();
        stats.state_dim = f.state().dim();
        stats.covariance_bytes = f.state().covariance_bytes();
        stats.landmarks = f.landmarks().len();
        stats.provisional = f.provisional().len();
        let robots = self.fleet.as_ref().map_or_else(Vec::new, |fl| {
            fl.names
                .iter()
                .enumerate()
                .map(|(r, name)| RobotView {
                    name: name.clone(),
                    pose: f.robot_pose(r),
                    covariance: f.robot_covariance(r),
                    progress: fl.progress.robots[r],
                })
                .collect()
        });
        MapSnapshot {
            version: self.version,
            seq: self.last_seq,
            stamp: self.last_stamp,
            pose: f.pose(),
            pose_covariance: f.pose_covariance(),
            landmarks,
            stats,
            robots,
            queued: self
                .fleet
                .as_ref()
                .map_or(0, |fl| fl.progress.pending.len()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sessions::SessionSpec;
    use crate::slam::FilterConfig;

    fn session() -> Arc<Session> {
        let spec = SessionSpec {
            name: None,
            filter: FilterConfig::default(),
            initial_pose: Pose2::default(),
            initial_covariance: Matrix3::zeros(),
        };
        spec.validate(Limits::default().max_landmarks_cap)
            .expect("valid spec");
        Arc::new(Session::new(
            uuid::Uuid::new_v4(),
            spec,
            Fleet::default(),
            Limits::default(),
            Arc::default(),
            None,
        ))
    }

    fn step(seq: u64) -> StepInput {
        StepInput {
            robot: 0,
            robot_sightings: Vec::new(),
            seq: Some(seq),
            stamp: None,
            control: Some(Control::Velocity {
                v: 1.0,
                w: 0.1,
                dt: 0.1,
            }),
            observations: vec![Observation::known(2.0 + seq as f64 * 0.01, 0.3, "a")],
        }
    }

    /// On a current-thread runtime tasks first run in spawn order, so the queue sees the
    /// batches in that order; any overtaking would turn later seqs' predecessors into
    /// duplicates.
    #[tokio::test]
    async fn batches_apply_in_arrival_order() {
        let s = session();
        let tasks: Vec<_> = (1..=40u64)
            .map(|k| {
                let s = s.clone();
                tokio::spawn(async move { s.apply(vec![step(k)]).await })
            })
            .collect();
        for t in tasks {
            let r = t.await.expect("task").expect("batch");
            assert_eq!(r.steps[0].status, StepStatus::Applied);
        }
        assert_eq!(s.snapshot().seq, Some(40));
        assert_eq!(s.snapshot().version, 40);
    }

    #[test]
    fn refused_batch_changes_nothing_and_duplicates_do_not_bump_the_version() {
        let s = session();
        s.apply_blocking(&[step(1), step(2)]).expect("ok");
        let before = s.snapshot();
        let mut bad = step(3);
        bad.observations[0].range = f64::NAN;
        assert!(s.apply_blocking(&[step(3), bad]).is_err());
        assert_eq!(*s.snapshot(), *before);
        let r = s.apply_blocking(&[step(1), step(2)]).expect("ok");
        assert!(r.steps.iter().all(|x| x.status == StepStatus::Duplicate));
        assert_eq!(s.snapshot().version, before.version);
        assert_eq!(s.snapshot().stats.steps_duplicate, 2);
    }
}
