//! One session: a filter behind a short std mutex, applied to in FIFO order off the async
//! workers, with a published snapshot so readers of pose and map never take the filter lock.
//!
//! With a `Store`, a batch is validated, logged durably, and only then applied (see
//! [`super::store`] for why that order keeps memory and disk in agreement); every
//! `snapshot_every` batches the whole state is written as a [`Checkpoint`].
//!
//! Admission refuses, before anything is logged: a seq out of order (see [`super::seqs`]), a
//! batch that would overflow the state (tried on a copy only when
//! [`EkfSlam::may_overflow`] says it could), and growth past the server's memory budget
//! (see [`super::memory`]; the batch is charged the most it can add, and the commit settles
//! the charge to what the session holds).

//! The files: `batch` (a batch's steps and results), `admit` (the checks before a batch is
//! logged), `state` (what a batch changes), `ordering` (the reorder buffer and seq rules),
//! `smoothing` (keyframes and the smoothed path), `views` (what readers see), and
//! `checkpoint` (the whole state as data). This file holds the session handle and the
//! pipeline that takes a batch from its turn to the log, the filter and the published snapshot.

mod admit;
mod batch;
mod checkpoint;
mod ordering;
mod smoothing;
mod state;
mod views;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, RwLock};
use std::time::SystemTime;

use super::admission::Admission;
use super::error::SessionError;
use super::events::EventHub;
use super::registry::{Counters, Limits, SessionId};
use super::spec::{Fleet, SessionSpec};
use super::storage::SessionStore;
use super::store::CheckpointRecord;
use crate::slam::{AssociationMode, EkfSlam, SnapshotError};

pub use batch::{BatchResult, StepInput, StepOutcome, StepStatus};
pub use checkpoint::{Checkpoint, ImportError};
pub use ordering::{FleetProgress, RobotProgress};
pub use smoothing::KeyframeRecord;
use state::SessionState;
pub use views::{
    CovarianceBlock, Entity, LandmarkStatus, LandmarkView, LastSightings, MapLandmarks,
    MapSnapshot, RobotView, SessionStats, StateCopy, TrajectoryPoint, TrajectoryRange,
};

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
    /// Set with `deleted` when the session moves to another node (drained, or taken over
    /// there): queued batches are then refused with a retryable 503, not as not found.
    moved: AtomicBool,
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
            moved: AtomicBool::new(false),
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

    /// [`Session::begin_delete`] for a session that moves to another node: what is queued
    /// for it here is refused as retryable ([`Session::gone`]).
    pub(crate) fn begin_move(&self) {
        self.moved.store(true, Ordering::SeqCst);
        self.deleted.store(true, Ordering::SeqCst);
    }

    /// Why a batch for a deleted (or moved) session is refused.
    pub(super) fn gone(&self) -> SessionError {
        if self.moved.load(Ordering::SeqCst) {
            SessionError::Storage(super::StoreError::Unavailable(format!(
                "session {} moved to another node; retry",
                self.id
            )))
        } else {
            SessionError::NotFound(self.id.to_string())
        }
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
    /// A light batch (see `Session::is_light`) runs on the calling async worker: it costs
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
        let queued = st.ordering.pending().iter();
        let (passes, sightings) = steps.iter().chain(queued).fold((0u64, 0u64), |(p, o), s| {
            let k = s.observations.len() as u64;
            (p + 1 + k + s.robot_sightings.len() as u64, o + k)
        });
        // A landmark takes at most 3 entries (x, y and a signature in the state).
        // The whole state's size, also in the local-area mode (where leaving an area costs
        // passes over all of P).
        let n = (st.filter.area_size().1 as u64).saturating_add(3 * sightings);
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

    /// A failed log write: the batch was not applied. (Deleted meanwhile: not found.)
    fn storage_error(&self, e: super::StoreError) -> SessionError {
        if self.deleted.load(Ordering::SeqCst) {
            self.gone()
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
        let c = {
            let st = self.lock()?;
            let mut c = st.checkpoint(true);
            // The local-area mode exports the dense state (brought current on a copy), which
            // any reader of the format understands; an import continues it densely until its
            // first step starts an area.
            if st.filter.in_local_area() {
                c.filter = st.filter.dense().snapshot();
            }
            c
        };
        if !c.is_finite() {
            return Err(SessionError::NotExportable(
                "the state holds a NaN or infinite value".into(),
            ));
        }
        Ok(c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sessions::SessionSpec;
    use crate::slam::{Control, FilterConfig, Observation};

    fn session() -> Arc<Session> {
        let spec = SessionSpec {
            name: None,
            filter: FilterConfig::default(),
            robot: crate::slam::RobotModel::default(),
            initial_pose: crate::slam::Pose2::default(),
            initial_covariance: nalgebra::Matrix3::zeros(),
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
