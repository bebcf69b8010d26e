//! The storage interface the sessions layer writes through: [`SessionStore`]. Today's
//! implementation is the embedded store ([`super::store::Store`]: the journal for the input
//! log, SQLite for specs, checkpoints and trajectory segments); a shared one (PostgreSQL, for
//! sessions spread over several nodes, issue #20) implements the same trait beside it.
//!
//! # What a backend promises
//!
//! - **Order and durability.** [`SessionStore::log_batch`] records batch `n` of a session
//!   after batch `n - 1`; once the future it returns resolves (or it returns `None`), the batch
//!   survives what the backend's durability mode promises, and only then is the batch applied
//!   and acknowledged. A refusal ([`StoreError::Unavailable`]) leaves nothing applied.
//! - **Group commit.** Many sessions' appends may share one sync (the journal's `fdatasync`, a
//!   PostgreSQL transaction commit): `log_batch` writes and returns at once; the future waits
//!   for the shared sync. A backend whose append is a network round trip returns the
//!   round-trip as the future, so a session's worker never blocks on it.
//! - **One writer per session (fencing).** The embedded store is owned by one process (the
//!   data directory's lock). A shared backend gives each session one owner at a time under a
//!   lease with an epoch, and checks that epoch in the same transaction as every write
//!   ([`SessionStore::log_batch`], [`SessionStore::checkpoint`], [`SessionStore::delete`]): a
//!   write from an owner whose lease was taken over fails with [`StoreError::Fenced`], and the
//!   session must then be dropped from memory, never served again from this node.
//!   [`SessionStore::claim`] takes (or confirms) the lease before a session is created,
//!   imported or recovered here.
//! - **Checkpoints are an optimisation.** [`SessionStore::checkpoint`] stores the whole state
//!   after batch `upto`; recovery may start from any stored checkpoint and replay the log after
//!   it, so a backend may keep only the newest few and truncate the log before the oldest kept.
//!   A checkpoint may exceed a single value's limit (SQLite's BLOB, PostgreSQL's `bytea`): the
//!   backend chunks it.
//! - **Damage is typed.** What recovery reads back is returned as data or as a
//!   [`Damage`] with a stable code, so one bad record fails one session, not the server.

use std::collections::{HashMap, HashSet};
use std::future::Future;
use std::path::Path;
use std::pin::Pin;
use std::time::Duration;

use super::damage::Damage;
use super::registry::SessionId;
use super::session::{Checkpoint, StepInput, TrajectoryPoint};
use super::spec::{Fleet, SessionSpec};
use super::store::{
    Ack, AcksAtOpen, CheckpointRecord, LoggedBatch, OpenError, SessionLogs, Store, StoreError,
    StoredCheckpoint, StoredSession,
};

/// A write that is made but not yet durable: resolves once it is (or fails).
pub type Durable = Pin<Box<dyn Future<Output = Result<(), StoreError>> + Send + 'static>>;

/// Where a stored session is, as a shared backend sees it ([`SessionStore::locate`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Located {
    /// The session's owner (the token's name), for scoping.
    pub owner: Option<String>,
    /// The node holding its lease, if any.
    pub node: Option<String>,
    /// Whether that lease is live (by the database's clock).
    pub live: bool,
    /// Where that node says it is reached (`--advertise`).
    pub advertise: Option<String>,
}

/// What `/healthz` and `/metrics` say about the store.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StoreHealth {
    /// Whether the last operation reached the store.
    pub reachable: bool,
    /// Sessions this node owns (holds the lease of).
    pub owned: usize,
    /// This node's id (shared backends).
    pub node: Option<String>,
}

/// Where sessions are kept durably. Blocking methods are called off the async workers
/// (`spawn_blocking`) or at start; [`SessionStore::log_batch`]'s wait is a future.
pub trait SessionStore: Send + Sync + std::fmt::Debug {
    /// Takes (or confirms) this node's ownership of session `id` before it is created,
    /// imported or recovered here. The embedded store owns every session of its directory;
    /// a shared backend takes the session's lease (a newer epoch) or refuses with
    /// [`StoreError::Fenced`] while another live node holds it.
    fn claim(&self, id: SessionId) -> Result<(), StoreError>;

    /// Durably records a new session: its spec, fleet and owner, and (for an import) its
    /// state. Blocking until durable.
    fn create(
        &self,
        id: SessionId,
        created_at: f64,
        spec: &SessionSpec,
        fleet: &Fleet,
        owner: Option<&str>,
        checkpoint: Option<&Checkpoint>,
    ) -> Result<(), StoreError>;

    /// Appends batch `n` of session `id`, encoded as validated. `None`: durable already;
    /// otherwise the future resolves when it is (see *Group commit* above).
    fn log_batch(
        &self,
        id: SessionId,
        n: u64,
        steps: &[StepInput],
        flush: bool,
    ) -> Result<Option<Durable>, StoreError>;

    /// [`SessionStore::log_batch`], blocking until the batch is durable.
    fn append(
        &self,
        id: SessionId,
        n: u64,
        steps: &[StepInput],
        flush: bool,
    ) -> Result<(), StoreError>;

    /// Stores a checkpoint, blocking until durable.
    fn checkpoint(&self, id: SessionId, record: CheckpointRecord) -> Result<(), StoreError>;

    /// Stores a checkpoint off the caller's thread; the future resolves when durable.
    fn checkpoint_async(&self, id: SessionId, record: CheckpointRecord) -> Durable;

    /// Removes a session and everything it stored. Blocking.
    fn delete(&self, id: SessionId) -> Result<(), StoreError>;

    /// Batches between checkpoints.
    fn snapshot_every(&self) -> u64;

    /// Sessions that should checkpoint soon so the log can be truncated.
    fn laggards(&self) -> Vec<SessionId>;

    /// Whether the store was closed (every write then fails).
    fn is_closed(&self) -> bool;

    /// Every stored session, oldest first (recovery). A row that cannot be read is returned
    /// with its [`Damage`]; an unreadable table is an error for the whole store.
    fn sessions(&self) -> Result<Vec<StoredSession>, StoreError>;

    /// A session's checkpoints, newest first, each whole or with its [`Damage`].
    fn checkpoints(&self, id: &SessionId) -> Result<Vec<StoredCheckpoint>, Damage>;

    /// A session's stored trajectory points, oldest first.
    fn trajectory(&self, id: &SessionId) -> Result<Vec<TrajectoryPoint>, Damage>;

    /// Where the store is, for messages (the embedded store's database file).
    fn path(&self) -> &Path;

    /// Whether a batch is acknowledged only once durable (the embedded store's fsync
    /// durability): then a session that comes back short of its acknowledged batches fails.
    fn acks_when_durable(&self) -> bool;

    /// Every session's logged batches, each session's in order (recovery).
    fn logs(&self) -> Result<SessionLogs, Damage>;

    /// What the backend's own record of acknowledgements said at open (the embedded store's
    /// ledger; the first call gets it). A backend whose commits are its acknowledgements has
    /// none: [`AcksAtOpen::Untracked`].
    fn acks_at_open(&self) -> AcksAtOpen;

    /// Keeps the log of a session that could not be recovered with its other data, out of the
    /// way of the live log. Blocking; at start.
    fn set_aside(&self, id: &SessionId, log: &[LoggedBatch]) -> Result<(), StoreError>;

    /// Records the marks recovery settled on (`settled`; `acks` were the marks at open, `known`
    /// the sessions the database holds), and keeps them from now on. Blocking; at start.
    fn settle_acks(
        &self,
        settled: Vec<(SessionId, Ack)>,
        acks: Option<&HashMap<SessionId, Ack>>,
        known: &HashSet<SessionId>,
    ) -> Result<(), OpenError>;

    /// Commits no more and releases what the store holds (the embedded store's directory
    /// lock; a shared backend's leases, so other nodes take its sessions at once). Blocking.
    fn close(&self);

    /// Tests: stops at once, as a crash of the process would (a shared backend keeps its
    /// leases until they lapse). The embedded store closes.
    #[doc(hidden)]
    fn halt(&self) {
        self.close();
    }

    /// One stored session row (recovery of one session, at takeover).
    fn session(&self, id: &SessionId) -> Result<Option<StoredSession>, StoreError> {
        Ok(self.sessions()?.into_iter().find(|r| r.id == *id))
    }

    /// A session's log, read on its own after [`SessionStore::claim`], for a backend that
    /// others write to (`None`: it is in [`SessionStore::logs`]).
    fn session_log(&self, _id: &SessionId) -> Option<Result<Vec<LoggedBatch>, Damage>> {
        None
    }

    /// Whether several nodes share the backend (leases, takeover, fencing).
    fn shared(&self) -> bool {
        false
    }

    /// Whether this node may still serve session `id` from memory: [`StoreError::Fenced`]
    /// once another node took it (drop it), [`StoreError::Unavailable`] while the lease is
    /// not known to be live (retry). The embedded store owns every session.
    fn still_owns(&self, _id: &SessionId) -> Result<(), StoreError> {
        Ok(())
    }

    /// Forgets that session `id` was fenced, once the registry dropped it.
    fn forget(&self, _id: &SessionId) {}

    /// Gives up this node's lease on session `id` at once (a takeover refused).
    fn release(&self, _id: &SessionId) {}

    /// Where a session this node does not hold is (`None`: not stored at all).
    fn locate(&self, _id: &SessionId) -> Result<Option<Located>, StoreError> {
        Ok(None)
    }

    /// Every stored session of `owner` (`None`: every session) and where it is, oldest
    /// first (the cluster-wide listing; a backend of one node stores nothing elsewhere).
    fn placements(&self, _owner: Option<&str>) -> Result<Vec<(SessionId, Located)>, StoreError> {
        Ok(Vec::new())
    }

    /// The secret the nodes of a cluster mark forwarded requests with (shared backends).
    fn forwarding_key(&self) -> Option<String> {
        None
    }

    /// Counts `max_sessions_per_owner` over every node sharing the backend, in the creation's
    /// transaction ([`StoreError::OwnerQuota`]). The embedded store's one node counts them.
    fn limit_owner_sessions(&self, _max: usize) {}

    /// Stored sessions but `held` (those in memory here) that no node holds a live lease on,
    /// or that this node claimed and has not recovered yet (the takeover sweep).
    fn lapsed(&self, _held: &[SessionId]) -> Result<Vec<SessionId>, StoreError> {
        Ok(Vec::new())
    }

    /// Reachability and ownership, for `/healthz` and `/metrics`.
    fn health(&self) -> StoreHealth {
        StoreHealth {
            reachable: !self.is_closed(),
            owned: 0,
            node: None,
        }
    }

    /// This node's id (shared backends).
    fn node(&self) -> Option<&str> {
        None
    }

    /// The URL clients and other nodes reach this node at (`--advertise`; shared backends).
    fn advertise(&self) -> Option<&str> {
        None
    }

    /// The lease TTL (shared backends).
    fn lease_ttl(&self) -> Option<Duration> {
        None
    }
}

impl SessionStore for Store {
    fn claim(&self, _id: SessionId) -> Result<(), StoreError> {
        // The data directory's lock makes this process the only writer of every session.
        Ok(())
    }

    fn create(
        &self,
        id: SessionId,
        created_at: f64,
        spec: &SessionSpec,
        fleet: &Fleet,
        owner: Option<&str>,
        checkpoint: Option<&Checkpoint>,
    ) -> Result<(), StoreError> {
        Store::create(self, id, created_at, spec, fleet, owner, checkpoint)
    }

    fn log_batch(
        &self,
        id: SessionId,
        n: u64,
        steps: &[StepInput],
        flush: bool,
    ) -> Result<Option<Durable>, StoreError> {
        Store::log_batch(self, id, n, steps, flush)
    }

    fn append(
        &self,
        id: SessionId,
        n: u64,
        steps: &[StepInput],
        flush: bool,
    ) -> Result<(), StoreError> {
        Store::append(self, id, n, steps, flush)
    }

    fn checkpoint(&self, id: SessionId, record: CheckpointRecord) -> Result<(), StoreError> {
        Store::checkpoint(self, id, record)
    }

    fn checkpoint_async(&self, id: SessionId, record: CheckpointRecord) -> Durable {
        Box::pin(Store::checkpoint_async(self, id, record))
    }

    fn delete(&self, id: SessionId) -> Result<(), StoreError> {
        Store::delete(self, id)
    }

    fn snapshot_every(&self) -> u64 {
        Store::snapshot_every(self)
    }

    fn laggards(&self) -> Vec<SessionId> {
        Store::laggards(self)
    }

    fn is_closed(&self) -> bool {
        Store::is_closed(self)
    }

    fn sessions(&self) -> Result<Vec<StoredSession>, StoreError> {
        Store::sessions(self)
    }

    fn checkpoints(&self, id: &SessionId) -> Result<Vec<StoredCheckpoint>, Damage> {
        Store::checkpoints(self, id)
    }

    fn trajectory(&self, id: &SessionId) -> Result<Vec<TrajectoryPoint>, Damage> {
        Store::trajectory(self, id)
    }

    fn path(&self) -> &Path {
        Store::path(self)
    }

    fn acks_when_durable(&self) -> bool {
        Store::is_fsync(self)
    }

    fn logs(&self) -> Result<SessionLogs, Damage> {
        Store::logs(self)
    }

    fn acks_at_open(&self) -> AcksAtOpen {
        Store::acks_at_open(self)
    }

    fn set_aside(&self, id: &SessionId, log: &[LoggedBatch]) -> Result<(), StoreError> {
        Store::set_aside(self, id, log)
    }

    fn settle_acks(
        &self,
        settled: Vec<(SessionId, Ack)>,
        acks: Option<&HashMap<SessionId, Ack>>,
        known: &HashSet<SessionId>,
    ) -> Result<(), OpenError> {
        Store::settle_acks(self, settled, acks, known)
    }

    fn close(&self) {
        Store::close(self);
    }
}
