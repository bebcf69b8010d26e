//! The map of live sessions, the server-wide limits they are created under, and the counters
//! `/metrics` reports. With a [`Store`], creation and deletion are durable before they are
//! visible, and [`Registry::open`] brings every stored session back (see [`super::store`]).

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, PoisonError, RwLock};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use super::damage::Unrecoverable;
use super::error::SessionError;
use super::memory::MemoryBudget;
use super::session::{BatchResult, Checkpoint, ImportError, Session, StepStatus};
use super::spec::{Fleet, SessionSpec};
use super::storage::SessionStore;
use super::store::{Store, StoreConfig, StoreError};
use crate::slam::{FilterStats, RejectReason};

mod drain;
mod takeover;

/// A session's id.
pub type SessionId = uuid::Uuid;

/// Which sessions a caller may see. A session outside the scope is reported exactly like one
/// that does not exist, so ids do not leak between owners.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Scope {
    /// Every session (no tokens configured, or an admin).
    All,
    /// Only the sessions of this owner.
    Owner(String),
}

impl Scope {
    /// Whether a session with this owner is in the scope (an ownerless session only in `All`).
    pub fn sees(&self, owner: Option<&str>) -> bool {
        match self {
            Scope::All => true,
            Scope::Owner(me) => owner == Some(me.as_str()),
        }
    }
}

/// Server-wide limits. Defaults are generous enough for real robots and batch uploads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Most live sessions.
    pub max_sessions: usize,
    /// Most live sessions of one owner (sessions without an owner count only towards
    /// `max_sessions`).
    pub max_sessions_per_owner: usize,
    /// Most steps in one batch.
    pub max_steps_per_batch: usize,
    /// Most sightings in one step.
    pub max_sightings_per_step: usize,
    /// Largest `max_landmarks` a session may ask for (P grows as `8·(3+2N)²` bytes).
    pub max_landmarks_cap: usize,
    /// Poses kept per session's trajectory (oldest dropped first).
    pub trajectory_capacity: usize,
    /// Batch events kept per session for `Last-Event-ID` resume.
    pub event_replay: usize,
    /// How far a step's seq may be above the last applied one (the first seq above 0), so a
    /// stray `u64::MAX` cannot end a session's numbering (see [`super::seqs`]).
    pub max_seq_gap: u64,
    /// The server-wide memory budget \[bytes\] for session state and large reads (see
    /// [`super::memory`]); `u64::MAX` for none.
    pub max_memory: u64,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_sessions: 1024,
            max_sessions_per_owner: 256,
            max_steps_per_batch: 5000,
            max_sightings_per_step: 2000,
            max_landmarks_cap: 10_000,
            trajectory_capacity: 100_000,
            event_replay: 1024,
            max_seq_gap: super::seqs::DEFAULT_MAX_SEQ_GAP,
            max_memory: u64::MAX,
        }
    }
}

/// Lifetime counters over every session, for `/metrics`.
#[derive(Debug, Default)]
pub struct Counters {
    /// Sessions created.
    pub sessions_created: AtomicU64,
    /// Sessions deleted.
    pub sessions_deleted: AtomicU64,
    /// Batches accepted.
    pub batches: AtomicU64,
    /// Batches refused by validation.
    pub batches_refused: AtomicU64,
    /// Steps applied.
    pub steps_applied: AtomicU64,
    /// Steps skipped as duplicates.
    pub steps_duplicate: AtomicU64,
    /// Sightings that updated a landmark.
    pub sightings_updated: AtomicU64,
    /// Sightings that created one.
    pub sightings_created: AtomicU64,
    /// Sightings held provisional.
    pub sightings_provisional: AtomicU64,
    /// Sightings rejected.
    pub sightings_rejected: AtomicU64,
    /// Sightings dropped as ambiguous.
    pub sightings_ambiguous: AtomicU64,
    /// Of those, sightings their step's association work budget left undecided.
    pub sightings_over_budget: AtomicU64,
    /// The memory budget every session and large read counts against.
    pub memory: Arc<MemoryBudget>,
}

impl Counters {
    /// Counters at zero under a memory budget of `limit` bytes.
    pub fn with_memory_limit(limit: u64) -> Self {
        Self {
            memory: Arc::new(MemoryBudget::new(limit)),
            ..Self::default()
        }
    }
}

impl Counters {
    pub(crate) fn record_batch(&self, r: &BatchResult, before: &FilterStats, after: &FilterStats) {
        let add = |c: &AtomicU64, v: u64| {
            c.fetch_add(v, Ordering::Relaxed);
        };
        add(&self.batches, 1);
        // Applied by the filter in this batch: in a multi-robot session that includes queued
        // steps of earlier batches it released, and leaves out this batch's queued ones.
        add(&self.steps_applied, after.steps - before.steps);
        let duplicate = r
            .steps
            .iter()
            .filter(|s| s.status == StepStatus::Duplicate)
            .count() as u64;
        add(&self.steps_duplicate, duplicate);
        add(&self.sightings_updated, after.updates - before.updates);
        add(&self.sightings_created, after.created - before.created);
        add(
            &self.sightings_provisional,
            after.provisional - before.provisional,
        );
        add(&self.sightings_rejected, after.rejected - before.rejected);
        add(
            &self.sightings_ambiguous,
            after.ambiguous - before.ambiguous,
        );
        // Read off the batch's own steps (a multi-robot batch's released queued steps report
        // through `/events` instead).
        let over_budget = r
            .steps
            .iter()
            .flat_map(|s| &s.sightings)
            .filter(|o| o.reason == Some(RejectReason::AssociationBudget))
            .count() as u64;
        add(&self.sightings_over_budget, over_budget);
    }
}

/// A stored session that could not be recovered at start. Its data stay on disk untouched
/// (for inspection or repair) until it is deleted; it is never served.
#[derive(Debug, Clone, PartialEq)]
pub struct FailedSession {
    /// Its id.
    pub id: SessionId,
    /// Its name, when the spec was readable.
    pub name: Option<String>,
    /// When it was created.
    pub created_at: SystemTime,
    /// What is wrong with its data.
    pub reason: Unrecoverable,
    /// Who it belongs to.
    pub owner: Option<String>,
}

/// A session that came back with fewer batches than were acknowledged before the restart
/// (`os` durability, after a power loss or damage to the journal); it is served from there.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ShortSession {
    /// Its id.
    pub id: SessionId,
    /// Its name, when it has one.
    pub name: Option<String>,
    /// The last batch acknowledged before the restart.
    pub acknowledged: u64,
    /// The last batch it came back with.
    pub recovered: u64,
}

impl ShortSession {
    /// Acknowledged batches it lost.
    pub fn batches_lost(&self) -> u64 {
        self.acknowledged - self.recovered
    }
}

/// What [`Registry::open`] found.
#[derive(Debug, Clone, PartialEq)]
pub struct RecoveryReport {
    /// Sessions brought back.
    pub sessions: usize,
    /// Sessions that could not be.
    pub failed: usize,
    /// Logged batches replayed on top of checkpoints.
    pub batches_replayed: u64,
    /// Wall time from opening the database to serving.
    pub elapsed: Duration,
    /// Sessions that came back short of what was acknowledged (`os` durability; with fsync
    /// such a session fails).
    pub short: Vec<ShortSession>,
    /// Sessions the acknowledgement ledger knew that the database had lost (`os` durability;
    /// with fsync the start stops).
    pub lost: Vec<SessionId>,
    /// Deleted sessions whose rows had come back (a deletion the database lost), deleted
    /// again.
    pub deletions_redone: usize,
}

/// All live sessions.
#[derive(Debug, Default)]
pub struct Registry {
    /// Writers (create, delete) are rare; every request takes a read lock for a map lookup.
    sessions: RwLock<HashMap<SessionId, Arc<Session>>>,
    /// Stored sessions that could not be recovered; listed, refused, deletable.
    failed: RwLock<HashMap<SessionId, FailedSession>>,
    /// Creations admitted but not yet durable, counted against `max_sessions`.
    pending: AtomicUsize,
    /// The same, by owner, counted against `max_sessions_per_owner`.
    pending_by_owner: Mutex<HashMap<String, usize>>,
    /// Limits applied to new sessions and batches.
    limits: Limits,
    /// Shared with every session.
    counters: Arc<Counters>,
    /// Where sessions persist; `None` keeps them in memory only.
    store: Option<Arc<dyn SessionStore>>,
    /// The same store when it is the embedded one (tests inject faults through it).
    embedded: Option<Arc<Store>>,
    /// Wakes the takeover sweep early (a request for a session whose lease lapsed).
    takeovers: tokio::sync::Notify,
    /// What the start found, with a store.
    recovery: Option<RecoveryReport>,
    /// Set by [`Registry::drain`]: no new sessions, no takeovers; owned sessions handed over.
    draining: std::sync::atomic::AtomicBool,
}

/// Releases a reserved creation slot (and the owner's).
struct Slot<'a> {
    pending: &'a AtomicUsize,
    by_owner: Option<(&'a Mutex<HashMap<String, usize>>, String)>,
}

impl Drop for Slot<'_> {
    fn drop(&mut self) {
        self.pending.fetch_sub(1, Ordering::SeqCst);
        if let Some((map, owner)) = &self.by_owner {
            let mut map = map.lock().unwrap_or_else(PoisonError::into_inner);
            if let Some(n) = map.get_mut(owner.as_str()) {
                *n -= 1;
                if *n == 0 {
                    map.remove(owner.as_str());
                }
            }
        }
    }
}

fn secs(t: SystemTime) -> f64 {
    t.duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

fn join_error(e: tokio::task::JoinError) -> SessionError {
    SessionError::Internal(e.to_string())
}

/// Deletes a session's stored data from async code.
async fn delete(store: &Arc<dyn SessionStore>, id: SessionId) -> Result<(), SessionError> {
    let store = store.clone();
    tokio::task::spawn_blocking(move || store.delete(id))
        .await
        .map_err(join_error)?
        .map_err(SessionError::from)
}

impl Registry {
    /// An empty registry that keeps everything in memory.
    pub fn new(limits: Limits) -> Self {
        Self {
            limits,
            counters: Arc::new(Counters::with_memory_limit(limits.max_memory)),
            ..Self::default()
        }
    }

    /// Opens the store in `config.dir` and recovers every session in it: its newest readable
    /// checkpoint plus the log after it. A session whose data are damaged is reported (logged
    /// and kept in [`Registry::failed`]) and the others load. Blocking: call it before serving
    /// or from `spawn_blocking`.
    ///
    /// Each session is checked against the acknowledgement ledger (`super::acks`): one that
    /// comes back with fewer batches than were acknowledged fails with fsync durability (its
    /// data kept) and is served but reported ([`RecoveryReport::short`], logged at WARN) with
    /// `os`; a session the ledger knows and the database does not stops the start with fsync
    /// and is reported ([`RecoveryReport::lost`]) with `os`; a deleted session whose rows came
    /// back is deleted again.
    pub fn open(limits: Limits, config: &StoreConfig) -> Result<Self, StoreError> {
        let t0 = Instant::now();
        let store = Arc::new(Store::open(config)?);
        let counters = Arc::new(Counters::with_memory_limit(limits.max_memory));
        let durable: Arc<dyn SessionStore> = store.clone();
        let (sessions, failed, report) =
            super::recovery::recover_all(&durable, limits, &counters, t0)?;
        let mut registry = Self::recovered(limits, counters, durable, sessions, failed, report);
        registry.embedded = Some(store);
        Ok(registry)
    }

    /// Recovers the sessions of a shared store (PostgreSQL, see [`super::postgres`]) this
    /// node can claim: those of no live node. Blocking.
    pub fn open_shared(limits: Limits, store: Arc<dyn SessionStore>) -> Result<Self, StoreError> {
        let t0 = Instant::now();
        let counters = Arc::new(Counters::with_memory_limit(limits.max_memory));
        store.limit_owner_sessions(limits.max_sessions_per_owner);
        let (sessions, failed, report) =
            super::recovery::recover_all(&store, limits, &counters, t0)?;
        Ok(Self::recovered(
            limits, counters, store, sessions, failed, report,
        ))
    }

    fn recovered(
        limits: Limits,
        counters: Arc<Counters>,
        store: Arc<dyn SessionStore>,
        sessions: HashMap<SessionId, Arc<Session>>,
        failed: HashMap<SessionId, FailedSession>,
        report: RecoveryReport,
    ) -> Self {
        Self {
            sessions: RwLock::new(sessions),
            failed: RwLock::new(failed),
            pending: AtomicUsize::new(0),
            pending_by_owner: Mutex::default(),
            limits,
            counters,
            store: Some(store),
            embedded: None,
            takeovers: tokio::sync::Notify::new(),
            recovery: Some(report),
            draining: std::sync::atomic::AtomicBool::new(false),
        }
    }

    /// The store as the sessions write through it.
    fn session_store(&self) -> Option<Arc<dyn SessionStore>> {
        self.store.clone()
    }

    /// The embedded store, when sessions persist in one (tests use it to inject faults).
    pub fn store(&self) -> Option<&Arc<Store>> {
        self.embedded.as_ref()
    }

    /// The store sessions persist in, whichever it is (health, metrics).
    pub fn durable_store(&self) -> Option<&Arc<dyn SessionStore>> {
        self.store.as_ref()
    }

    /// What the start recovered, when sessions persist.
    pub fn recovery(&self) -> Option<&RecoveryReport> {
        self.recovery.as_ref()
    }

    /// Stored sessions that could not be recovered, oldest first.
    pub fn failed(&self) -> Vec<FailedSession> {
        self.failed_in(&Scope::All)
    }

    /// [`Registry::failed`], of those in `scope`.
    pub fn failed_in(&self, scope: &Scope) -> Vec<FailedSession> {
        let map = self.failed.read().unwrap_or_else(PoisonError::into_inner);
        let mut v: Vec<_> = map
            .values()
            .filter(|f| scope.sees(f.owner.as_deref()))
            .cloned()
            .collect();
        v.sort_by_key(|f| (f.created_at, f.id));
        v
    }

    /// Graceful shutdown: checkpoints every session with batches since its last checkpoint,
    /// so the next start replays nothing, then closes the store. Blocking.
    pub fn shutdown(&self) {
        let Some(store) = &self.store else { return };
        for s in self.list() {
            if let Err(e) = s.checkpoint_if_dirty() {
                tracing::warn!(session = %s.id(), error = %e, "no checkpoint at shutdown; the log still has every batch");
            }
        }
        store.close();
    }

    /// Keeps the log short while the server runs: once a second, sessions the store reports
    /// as holding the log back ([`Store::laggards`]) checkpoint. With a shared store, also
    /// drops the sessions another node took and takes over those whose lease lapsed
    /// (`takeover.rs`), every third of the lease TTL. Runs until the store closes.
    pub async fn maintain(self: Arc<Self>) {
        let Some(store) = self.store.clone() else {
            return;
        };
        let every = store.lease_ttl().map_or(Duration::from_secs(1), |t| {
            (t / 3).min(Duration::from_secs(1))
        });
        let mut tick = tokio::time::interval(every);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                _ = tick.tick() => {}
                () = self.takeovers.notified() => {}
            }
            if store.is_closed() {
                return;
            }
            if store.shared() {
                let me = self.clone();
                let _ = tokio::task::spawn_blocking(move || me.sweep()).await;
            }
            for id in store.laggards() {
                let Ok(s) = self.get(&id.to_string()) else {
                    continue;
                };
                if let Err(e) = s.refresh_checkpoint().await {
                    warn_refresh(&id, &e);
                }
            }
        }
    }

    /// The limits in force.
    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// The lifetime counters.
    pub fn counters(&self) -> &Counters {
        &self.counters
    }

    /// Validates `spec` and creates a session from it, durably when there is a store. Runs as
    /// its own task, so a caller that goes away mid-write cannot leave memory and disk apart.
    pub async fn create(self: &Arc<Self>, spec: SessionSpec) -> Result<Arc<Session>, SessionError> {
        self.create_owned(spec, Fleet::default(), None).await
    }

    /// [`Registry::create`] of a session with several robots (an empty fleet: one robot).
    pub async fn create_fleet(
        self: &Arc<Self>,
        spec: SessionSpec,
        fleet: Fleet,
    ) -> Result<Arc<Session>, SessionError> {
        self.create_owned(spec, fleet, None).await
    }

    /// [`Registry::create_fleet`] for `owner`, under its `max_sessions_per_owner`.
    pub async fn create_owned(
        self: &Arc<Self>,
        spec: SessionSpec,
        fleet: Fleet,
        owner: Option<String>,
    ) -> Result<Arc<Session>, SessionError> {
        spec.validate(self.limits.max_landmarks_cap)?;
        fleet.validate()?;
        super::spec::validate_size(&spec, &fleet, self.limits.max_landmarks_cap)?;
        super::spec::validate_local_area(&spec, &fleet)?;
        let me = self.clone();
        tokio::spawn(async move {
            let s = Session::new(
                uuid::Uuid::new_v4(),
                spec,
                fleet,
                me.limits,
                me.counters.clone(),
                me.session_store(),
            )
            .owned_by(owner);
            me.admit(Arc::new(s), None).await
        })
        .await
        .map_err(join_error)?
    }

    /// Creates a session from an exported state (see [`Checkpoint`]) under a new id, after
    /// checking that the state fits the spec.
    pub async fn import(
        self: &Arc<Self>,
        spec: SessionSpec,
        fleet: Fleet,
        state: Checkpoint,
    ) -> Result<Arc<Session>, SessionError> {
        self.import_owned(spec, fleet, state, None).await
    }

    /// [`Registry::import`] for `owner`, under its `max_sessions_per_owner`.
    pub async fn import_owned(
        self: &Arc<Self>,
        spec: SessionSpec,
        fleet: Fleet,
        state: Checkpoint,
        owner: Option<String>,
    ) -> Result<Arc<Session>, SessionError> {
        spec.validate(self.limits.max_landmarks_cap)?;
        fleet.validate()?;
        super::spec::validate_size(&spec, &fleet, self.limits.max_landmarks_cap)?;
        super::spec::validate_local_area(&spec, &fleet)?;
        state
            .check_import(&spec, &fleet)
            .map_err(SessionError::InvalidImport)?;
        let me = self.clone();
        tokio::spawn(async move {
            let s = Session::restored(
                uuid::Uuid::new_v4(),
                spec,
                fleet,
                SystemTime::now(),
                me.limits,
                me.counters.clone(),
                me.session_store(),
                Some(state),
            )
            .map_err(|e| SessionError::InvalidImport(ImportError::Filter(e)))?
            .owned_by(owner);
            let s = Arc::new(s);
            // What is stored is what the session holds (its trajectory cut to this server's
            // capacity), so a restart gives back exactly the imported session.
            let stored = s.checkpoint()?;
            me.admit(s, Some(&stored)).await
        })
        .await
        .map_err(join_error)?
    }

    /// Reserves a place under `max_sessions`, makes the session durable, then visible.
    async fn admit(
        &self,
        s: Arc<Session>,
        checkpoint: Option<&Checkpoint>,
    ) -> Result<Arc<Session>, SessionError> {
        self.refuse_if_draining()?;
        let _slot = {
            let map = self.sessions.read().unwrap_or_else(PoisonError::into_inner);
            let mut by_owner = self
                .pending_by_owner
                .lock()
                .unwrap_or_else(PoisonError::into_inner);
            if map.len() + self.pending.load(Ordering::SeqCst) >= self.limits.max_sessions {
                return Err(SessionError::TooManySessions {
                    limit: self.limits.max_sessions,
                });
            }
            if let Some(owner) = s.owner() {
                let live = map.values().filter(|x| x.owner() == Some(owner)).count();
                let pending = by_owner.get(owner).copied().unwrap_or(0);
                if live + pending >= self.limits.max_sessions_per_owner {
                    return Err(SessionError::TooManyOwnerSessions {
                        limit: self.limits.max_sessions_per_owner,
                    });
                }
                *by_owner.entry(owner.to_string()).or_default() += 1;
            }
            self.pending.fetch_add(1, Ordering::SeqCst);
            Slot {
                pending: &self.pending,
                by_owner: s.owner().map(|o| (&self.pending_by_owner, o.to_string())),
            }
        };
        s.charge_new()?;
        if let Some(store) = &self.store {
            let (store, s2, checkpoint) = (store.clone(), s.clone(), checkpoint.cloned());
            let stored = tokio::task::spawn_blocking(move || {
                store.claim(s2.id())?;
                store.create(
                    s2.id(),
                    secs(s2.created_at()),
                    s2.spec(),
                    s2.fleet(),
                    s2.owner(),
                    checkpoint.as_ref(),
                )
            })
            .await
            .map_err(join_error)
            .and_then(|r| r.map_err(SessionError::from));
            if let Err(e) = stored {
                s.uncharge();
                return Err(e);
            }
        }
        self.sessions
            .write()
            .unwrap_or_else(PoisonError::into_inner)
            .insert(s.id(), s.clone());
        self.counters
            .sessions_created
            .fetch_add(1, Ordering::Relaxed);
        Ok(s)
    }

    /// The session with this id (as text, so a malformed id is simply not found). A stored
    /// session that failed to load is [`SessionError::Failed`].
    pub fn get(&self, id: &str) -> Result<Arc<Session>, SessionError> {
        self.get_in(id, &Scope::All)
    }

    /// [`Registry::get`] within `scope`: a session outside it is not found.
    pub fn get_in(&self, id: &str, scope: &Scope) -> Result<Arc<Session>, SessionError> {
        let not_found = || SessionError::NotFound(id.to_string());
        let key: SessionId = id.parse().map_err(|_| not_found())?;
        let map = self.sessions.read().unwrap_or_else(PoisonError::into_inner);
        if let Some(s) = map.get(&key) {
            if !scope.sees(s.owner()) {
                return Err(not_found());
            }
            let s = s.clone();
            drop(map);
            return match self.shared_store().map(|st| st.still_owns(&key)) {
                None | Some(Ok(())) => Ok(s),
                Some(Err(StoreError::Fenced { .. })) => {
                    self.drop_fenced(&key);
                    self.elsewhere(id, &key, scope)
                }
                Some(Err(e)) => Err(SessionError::Storage(e)),
            };
        }
        drop(map);
        let failed = self.failed.read().unwrap_or_else(PoisonError::into_inner);
        match failed.get(&key).filter(|f| scope.sees(f.owner.as_deref())) {
            Some(f) => Err(SessionError::Failed {
                id: id.to_string(),
                reason: f.reason.clone(),
            }),
            None => {
                drop(failed);
                self.elsewhere(id, &key, scope)
            }
        }
    }

    /// Removes a session and (first) its stored data; its event streams end and batches
    /// still queued for it are refused. Also removes a session that failed to load.
    pub async fn remove(self: &Arc<Self>, id: &str) -> Result<(), SessionError> {
        self.remove_in(id, &Scope::All).await
    }

    /// [`Registry::remove`] within `scope`: a session outside it is not found.
    pub async fn remove_in(self: &Arc<Self>, id: &str, scope: &Scope) -> Result<(), SessionError> {
        let me = self.clone();
        let (id, scope) = (id.to_string(), scope.clone());
        tokio::spawn(async move { me.remove_now(&id, &scope).await })
            .await
            .map_err(join_error)?
    }

    async fn remove_now(&self, id: &str, scope: &Scope) -> Result<(), SessionError> {
        let s = match self.get_in(id, scope) {
            Ok(s) => s,
            Err(SessionError::Failed { .. }) => return self.remove_failed(id).await,
            Err(e) => return Err(e),
        };
        if !s.begin_delete() {
            return Err(SessionError::NotFound(id.to_string()));
        }
        if let Some(store) = &self.store {
            if let Err(e) = delete(store, s.id()).await {
                s.cancel_delete();
                return Err(e);
            }
        }
        self.sessions
            .write()
            .unwrap_or_else(PoisonError::into_inner)
            .remove(&s.id());
        s.finish_delete();
        self.counters
            .sessions_deleted
            .fetch_add(1, Ordering::Relaxed);
        Ok(())
    }

    async fn remove_failed(&self, id: &str) -> Result<(), SessionError> {
        let key: SessionId = id
            .parse()
            .map_err(|_| SessionError::NotFound(id.to_string()))?;
        if let Some(store) = &self.store {
            delete(store, key).await?;
        }
        self.failed
            .write()
            .unwrap_or_else(PoisonError::into_inner)
            .remove(&key);
        Ok(())
    }

    /// Every live session, oldest first.
    pub fn list(&self) -> Vec<Arc<Session>> {
        self.list_in(&Scope::All)
    }

    /// Every live session in `scope`, oldest first.
    pub fn list_in(&self, scope: &Scope) -> Vec<Arc<Session>> {
        let map = self.sessions.read().unwrap_or_else(PoisonError::into_inner);
        let mut v: Vec<_> = map
            .values()
            .filter(|s| scope.sees(s.owner()))
            .cloned()
            .collect();
        v.sort_by_key(|s| (s.created_at(), s.id()));
        v
    }

    /// Number of live sessions.
    pub fn len(&self) -> usize {
        self.sessions
            .read()
            .unwrap_or_else(PoisonError::into_inner)
            .len()
    }

    /// True when no session is live.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

fn warn_refresh(id: &SessionId, e: &SessionError) {
    tracing::warn!(session = %id, error = %e, "no checkpoint for a quiet session; the log keeps its records");
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::slam::{FilterConfig, Pose2, RobotModel};

    fn spec() -> SessionSpec {
        SessionSpec {
            name: None,
            filter: FilterConfig::default(),
            robot: RobotModel::default(),
            initial_pose: Pose2::default(),
            initial_covariance: nalgebra::Matrix3::zeros(),
        }
    }

    fn registry(max_sessions: usize, per_owner: usize) -> Arc<Registry> {
        Arc::new(Registry::new(Limits {
            max_sessions,
            max_sessions_per_owner: per_owner,
            ..Limits::default()
        }))
    }

    async fn owned(r: &Arc<Registry>, owner: &str) -> Result<Arc<Session>, SessionError> {
        r.create_owned(spec(), Fleet::default(), Some(owner.into()))
            .await
    }

    #[tokio::test]
    async fn owners_see_and_delete_only_their_own_sessions() {
        let r = registry(10, 10);
        let a = owned(&r, "alice").await.unwrap();
        let b = owned(&r, "bob").await.unwrap();
        let alice = Scope::Owner("alice".into());
        let ids = |v: Vec<Arc<Session>>| v.iter().map(|s| s.id()).collect::<Vec<_>>();
        assert_eq!(ids(r.list_in(&alice)), vec![a.id()]);
        assert_eq!(r.list_in(&Scope::All).len(), 2);
        // Another owner's session is "not found", not "forbidden": ids do not leak.
        let other = b.id().to_string();
        assert!(matches!(
            r.get_in(&other, &alice),
            Err(SessionError::NotFound(_))
        ));
        assert!(matches!(
            r.remove_in(&other, &alice).await,
            Err(SessionError::NotFound(_))
        ));
        assert_eq!(r.len(), 2);
        r.remove_in(&a.id().to_string(), &alice).await.unwrap();
        assert_eq!(ids(r.list()), vec![b.id()]);
        assert!(matches!(
            r.get(&a.id().to_string()),
            Err(SessionError::NotFound(_))
        ));
    }

    #[tokio::test]
    async fn the_session_limits_refuse_and_a_delete_frees_a_place() {
        let r = registry(3, 2);
        owned(&r, "alice").await.unwrap();
        let second = owned(&r, "alice").await.unwrap();
        assert!(matches!(
            owned(&r, "alice").await,
            Err(SessionError::TooManyOwnerSessions { limit: 2 })
        ));
        owned(&r, "bob").await.unwrap();
        assert!(matches!(
            owned(&r, "carol").await,
            Err(SessionError::TooManySessions { limit: 3 })
        ));
        assert_eq!(r.len(), 3);
        r.remove(&second.id().to_string()).await.unwrap();
        owned(&r, "carol").await.unwrap();
        assert_eq!(r.len(), 3);
    }

    #[tokio::test]
    async fn an_invalid_spec_is_refused_and_leaves_no_session() {
        let r = registry(10, 10);
        let mut bad = spec();
        bad.initial_pose = Pose2::new(f64::NAN, 0.0, 0.0);
        assert!(matches!(r.create(bad).await, Err(SessionError::Spec(_))));
        assert!(r.is_empty());
    }
}
