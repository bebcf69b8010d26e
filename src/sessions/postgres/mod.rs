//! Sessions in PostgreSQL (`slamd serve --store postgres://…`, issue #20): several slamd
//! nodes share one database, each session owned by one node at a time under a lease.
//!
//! # What is stored
//!
//! The tables (`schema.rs`; `slamd_meta` holds `schema_version`): `slamd_sessions` (spec,
//! fleet and owner, as the embedded store encodes them), `slamd_batches` (the input log: batch
//! `n` of a session, the same bytes and CRC as the embedded journal's record, so recovery
//! replays bit for bit what was acknowledged), `slamd_checkpoints` (a session's state after
//! batch `upto` in parts of at most [`CHECKPOINT_CHUNK`] bytes — a `bytea` holds at most
//! 1 GB — each with its CRC, put together and checked on read), `slamd_trajectory` (the
//! trajectory in segments), `slamd_leases` and `slamd_nodes` (below).
//!
//! # Writes
//!
//! One writer task per node commits everything queued while the previous transaction ran
//! (group commit, `writer.rs`), with `synchronous_commit = on`: a batch is acknowledged only
//! once its transaction committed. PostgreSQL unreachable: the write fails with
//! [`StoreError::Unavailable`] (HTTP 503 `storage_unavailable`), nothing is applied, and the
//! next write reconnects.
//!
//! # Ownership
//!
//! A session's lease row says which node owns it, under which epoch, until when (the
//! database's clock). [`SessionStore::claim`] takes it (a new epoch); a background task renews
//! every lease of the node each third of `--lease-ttl`; every write transaction takes the
//! lease rows of its sessions `FOR SHARE` and checks their epochs, so once another node has
//! taken a session over, no write of this node reaches it ([`StoreError::Fenced`]): the
//! registry then drops the session. A node that has not renewed its leases for a whole TTL
//! (the database unreachable, or the process paused) stops serving its sessions (503) until it
//! has, and drops those another node took meanwhile.

mod lease;
mod read;
mod schema;
pub mod target;
mod writer;

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

use tokio_postgres::Client;

pub use self::target::{Target, TargetError, TlsMode};
use self::writer::{Job, Reply, Write};
use super::codec;
use super::damage::Damage;
use super::journal::body_crc;
use super::registry::SessionId;
use super::session::{Checkpoint, StepInput, TrajectoryPoint};
use super::spec::{Fleet, SessionSpec};
use super::storage::{Durable, Located, SessionStore, StoreHealth};
use super::store::{
    Ack, AcksAtOpen, CheckpointRecord, LoggedBatch, OpenError, SessionLogs, StoreCounters,
    StoreError, StoredCheckpoint, StoredSession,
};

/// Checkpoints are stored in rows of at most this many bytes.
pub const CHECKPOINT_CHUNK: usize = 64 << 20;
/// Default `--lease-ttl`.
pub const DEFAULT_LEASE_TTL: Duration = Duration::from_secs(5);

/// How `slamd serve --store postgres://…` connects and owns sessions.
#[derive(Clone, PartialEq, Eq)]
pub struct PgConfig {
    /// `postgres://user:password@host:port/db?sslmode=…`.
    pub url: String,
    /// `--store-ca`: the PEM certificate authority the database's certificate chains to.
    pub ca: Option<PathBuf>,
    /// `--node-id`: this node's name in the lease rows (stable across restarts).
    pub node_id: String,
    /// `--advertise`: the URL other nodes and clients reach this node at.
    pub advertise: Option<String>,
    /// `--lease-ttl`.
    pub lease_ttl: Duration,
    /// Checkpoint a session every this many batches.
    pub snapshot_every: u64,
    /// Checkpoints are stored in rows of at most this many bytes ([`CHECKPOINT_CHUNK`]).
    pub checkpoint_chunk: usize,
}

impl std::fmt::Debug for PgConfig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never the password.
        let shown = Target::parse(&self.url, None)
            .map(|t| t.shown)
            .unwrap_or_else(|_| "(unparsable)".into());
        f.debug_struct("PgConfig")
            .field("url", &shown)
            .field("ca", &self.ca)
            .field("node_id", &self.node_id)
            .field("advertise", &self.advertise)
            .field("lease_ttl", &self.lease_ttl)
            .field("snapshot_every", &self.snapshot_every)
            .field("checkpoint_chunk", &self.checkpoint_chunk)
            .finish()
    }
}

fn unavailable(e: impl std::fmt::Display) -> StoreError {
    StoreError::Unavailable(format!("PostgreSQL: {e}"))
}

/// A lease this node holds: its epoch, and until when it is surely still ours (by this
/// machine's monotonic clock: the start of the claim or renewal that set it, plus the TTL).
#[derive(Debug, Clone, Copy)]
struct Held {
    epoch: i64,
    until: Instant,
}

/// What the store's tasks share.
pub(crate) struct Shared {
    target: Target,
    node: String,
    advertise: Option<String>,
    ttl: Duration,
    chunk: std::sync::atomic::AtomicUsize,
    /// The connection for claims, renewals and reads (the writer has its own).
    ctl: tokio::sync::Mutex<Option<Client>>,
    owned: Mutex<HashMap<SessionId, Held>>,
    /// Sessions this node lost to another one (fenced), until the registry dropped them.
    lost: Mutex<HashSet<SessionId>>,
    reachable: AtomicBool,
    closed: AtomicBool,
    counters: StoreCounters,
    /// The cluster's forwarding key (`slamd_cluster`), read at open.
    forwarding_key: std::sync::OnceLock<String>,
    /// Most sessions of one owner over the whole cluster (`usize::MAX`: none).
    owner_quota: std::sync::atomic::AtomicUsize,
}

impl Shared {
    fn closed(&self) -> bool {
        self.closed.load(Ordering::SeqCst)
    }

    fn reachable(&self, yes: bool) {
        self.reachable.store(yes, Ordering::Relaxed);
    }

    fn owned(&self) -> std::sync::MutexGuard<'_, HashMap<SessionId, Held>> {
        self.owned.lock().unwrap_or_else(PoisonError::into_inner)
    }

    fn owned_now(&self) -> Vec<(SessionId, i64)> {
        self.owned().iter().map(|(id, h)| (*id, h.epoch)).collect()
    }

    fn renewed(&self, id: SessionId, epoch: i64, until: Instant) {
        if let Some(h) = self.owned().get_mut(&id) {
            if h.epoch == epoch {
                h.until = h.until.max(until);
            }
        }
    }

    /// Session `id`, held under `epoch`, was taken by another node.
    fn lose(&self, id: SessionId, epoch: i64) {
        let mut owned = self.owned();
        if owned.get(&id).is_some_and(|h| h.epoch == epoch) {
            owned.remove(&id);
            drop(owned);
            self.lost
                .lock()
                .unwrap_or_else(PoisonError::into_inner)
                .insert(id);
        }
    }

    /// A connection for `slot`, made if there is none (or it closed).
    async fn ensure<'a>(&self, slot: &'a mut Option<Client>) -> Result<&'a mut Client, StoreError> {
        if slot.as_ref().is_none_or(Client::is_closed) {
            *slot = None;
            let c =
                tokio::time::timeout(writer::OP_TIMEOUT, target::connect(&self.target, self.ttl))
                    .await
                    .map_err(|_| unavailable("connecting timed out"))
                    .and_then(|r| r.map_err(unavailable))
                    .inspect_err(|_| self.reachable(false))?;
            *slot = Some(c);
        }
        Ok(slot.as_mut().expect("just connected"))
    }

    /// The control connection, connected.
    async fn client(&self) -> Result<tokio::sync::MutexGuard<'_, Option<Client>>, StoreError> {
        let mut g = self.ctl.lock().await;
        self.ensure(&mut g).await?;
        Ok(g)
    }

    /// The outcome of an operation on the control connection `slot`: a lost or silent
    /// connection is dropped (the next operation reconnects).
    fn settle<R>(
        &self,
        slot: &mut Option<Client>,
        r: Result<Result<R, tokio_postgres::Error>, tokio::time::error::Elapsed>,
    ) -> Result<R, StoreError> {
        match r {
            Ok(Ok(v)) => {
                self.reachable(true);
                Ok(v)
            }
            Ok(Err(e)) => {
                if slot.as_ref().is_none_or(Client::is_closed) {
                    *slot = None;
                    self.reachable(false);
                }
                Err(unavailable(e))
            }
            Err(_) => {
                *slot = None;
                self.reachable(false);
                Err(unavailable("PostgreSQL did not answer in time"))
            }
        }
    }
}

/// Runs `op` on the control connection.
macro_rules! on_control {
    ($shared:expr, |$c:ident| $body:expr) => {{
        let shared = $shared;
        match shared.client().await {
            Ok(mut g) => {
                let $c = g.as_mut().expect("connected");
                let r = tokio::time::timeout(writer::OP_TIMEOUT, $body).await;
                shared.settle(&mut *g, r)
            }
            Err(e) => Err(e),
        }
    }};
}

/// The PostgreSQL store.
pub struct PgStore {
    shared: Arc<Shared>,
    runtime: Mutex<Option<tokio::runtime::Runtime>>,
    handle: tokio::runtime::Handle,
    queue: Mutex<Option<tokio::sync::mpsc::UnboundedSender<Job>>>,
    snapshot_every: u64,
    path: PathBuf,
}

impl std::fmt::Debug for PgStore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PgStore")
            .field("target", &self.shared.target)
            .field("node", &self.shared.node)
            .finish_non_exhaustive()
    }
}

impl PgStore {
    /// Connects, creates or checks the schema, registers this node and starts the writer
    /// and the lease renewal. Blocking.
    pub fn open(config: &PgConfig) -> Result<Self, StoreError> {
        let target = Target::parse(&config.url, config.ca.as_deref())
            .map_err(|e| StoreError::Unavailable(e.to_string()))?;
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("slamd-postgres")
            .enable_all()
            .build()
            .map_err(unavailable)?;
        let path = PathBuf::from(&target.shown);
        let shared = Arc::new(Shared {
            target,
            node: config.node_id.clone(),
            advertise: config.advertise.clone(),
            ttl: config.lease_ttl.max(Duration::from_millis(300)),
            chunk: std::sync::atomic::AtomicUsize::new(config.checkpoint_chunk.max(1)),
            ctl: tokio::sync::Mutex::new(None),
            owned: Mutex::default(),
            lost: Mutex::default(),
            reachable: AtomicBool::new(false),
            closed: AtomicBool::new(false),
            counters: StoreCounters::default(),
            forwarding_key: std::sync::OnceLock::new(),
            owner_quota: std::sync::atomic::AtomicUsize::new(usize::MAX),
        });
        let handle = runtime.handle().clone();
        let s = shared.clone();
        let opened = bridge(&handle, async move {
            let mut g = s.client().await?;
            let c = g.as_mut().expect("connected");
            let key = schema::migrate(c)
                .await
                .map_err(|e| StoreError::Unavailable(format!("PostgreSQL store schema: {e}")))?;
            let _ = s.forwarding_key.set(key);
            lease::renew(c, &s, &[]).await.map_err(unavailable)?;
            Ok(())
        });
        if let Err(e) = opened {
            runtime.shutdown_background();
            return Err(e);
        }
        let (tx, rx) = tokio::sync::mpsc::unbounded_channel();
        handle.spawn(writer::run(shared.clone(), rx));
        handle.spawn(lease::keep(shared.clone()));
        tracing::info!(store = %shared.target.shown, node = %shared.node, ttl = ?shared.ttl, "PostgreSQL store open");
        Ok(Self {
            shared,
            runtime: Mutex::new(Some(runtime)),
            handle,
            queue: Mutex::new(Some(tx)),
            snapshot_every: config.snapshot_every.max(1),
            path,
        })
    }

    /// This node's id.
    pub fn node(&self) -> &str {
        &self.shared.node
    }

    /// Tests: store checkpoints in rows of at most `bytes`.
    #[doc(hidden)]
    pub fn set_checkpoint_chunk(&self, bytes: usize) {
        self.shared.chunk.store(bytes.max(1), Ordering::Relaxed);
    }

    /// Commit counters.
    pub fn counters(&self) -> &StoreCounters {
        &self.shared.counters
    }

    fn block<R: Send + 'static>(
        &self,
        fut: impl std::future::Future<Output = Result<R, StoreError>> + Send + 'static,
    ) -> Result<R, StoreError> {
        bridge(&self.handle, fut)
    }

    fn epoch(&self, id: SessionId) -> Result<i64, StoreError> {
        self.shared
            .owned()
            .get(&id)
            .map(|h| h.epoch)
            .ok_or(StoreError::Fenced { id })
    }

    fn enqueue(&self, id: SessionId, write: Write, reply: Reply) -> Result<(), StoreError> {
        let epoch = self.epoch(id)?;
        let closed = || unavailable("the store is closed");
        let queue = self.queue.lock().unwrap_or_else(PoisonError::into_inner);
        let tx = queue.as_ref().ok_or_else(closed)?;
        tx.send(Job {
            id,
            epoch,
            write,
            reply,
        })
        .map_err(|_| closed())
    }

    fn submit(&self, id: SessionId, write: Write) -> Result<(), StoreError> {
        let (tx, rx) = std::sync::mpsc::sync_channel(1);
        self.enqueue(id, write, Reply::Blocking(tx))?;
        self.shared
            .counters
            .commands
            .fetch_add(1, Ordering::Relaxed);
        rx.recv()
            .unwrap_or_else(|_| Err(unavailable("the store's writer stopped")))
    }

    fn submit_async(&self, id: SessionId, write: Write) -> Durable {
        let (tx, rx) = tokio::sync::oneshot::channel();
        let queued = self.enqueue(id, write, Reply::Async(tx));
        self.shared
            .counters
            .commands
            .fetch_add(1, Ordering::Relaxed);
        Box::pin(async move {
            queued?;
            rx.await
                .unwrap_or_else(|_| Err(unavailable("the store's writer stopped")))
        })
    }

    fn batch(steps: &[StepInput], id: SessionId, n: u64, flush: bool) -> Write {
        let body = codec::encode_batch(steps, flush);
        let crc = i64::from(body_crc(&id, n, &body));
        Write::Batch { n, body, crc }
    }

    fn read<R: Send + 'static>(
        &self,
        fut: impl std::future::Future<Output = Result<R, StoreError>> + Send + 'static,
    ) -> Result<R, Damage> {
        self.block(fut).map_err(|e| Damage::Database(e.to_string()))
    }
}

/// Runs `fut` on the store's runtime and waits for it on this thread (any thread: an async
/// worker is blocked for the round trip, never deadlocked, since the runtime is the store's).
fn bridge<R: Send + 'static>(
    handle: &tokio::runtime::Handle,
    fut: impl std::future::Future<Output = Result<R, StoreError>> + Send + 'static,
) -> Result<R, StoreError> {
    let (tx, rx) = std::sync::mpsc::sync_channel(1);
    handle.spawn(async move {
        let _ = tx.send(fut.await);
    });
    rx.recv()
        .unwrap_or_else(|_| Err(unavailable("the store is closed")))
}

impl Drop for PgStore {
    fn drop(&mut self) {
        SessionStore::close(self);
        if let Some(rt) = self
            .runtime
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .take()
        {
            rt.shutdown_background();
        }
    }
}

impl SessionStore for PgStore {
    fn claim(&self, id: SessionId) -> Result<(), StoreError> {
        let s = self.shared.clone();
        let mine = s.owned().get(&id).map(|h| h.epoch);
        let started = Instant::now();
        let claimed = self.block(async move {
            let (node, ttl) = (s.node.clone(), s.ttl);
            on_control!(&s, |c| lease::claim(c, &id, &node, mine, ttl))
        })?;
        match claimed {
            lease::Claimed::Held(epoch) => {
                let until = started + self.shared.ttl;
                self.shared.owned().insert(id, Held { epoch, until });
                self.shared
                    .lost
                    .lock()
                    .unwrap_or_else(PoisonError::into_inner)
                    .remove(&id);
                Ok(())
            }
            lease::Claimed::Elsewhere => Err(StoreError::Fenced { id }),
        }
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
        let spec = codec::encode_spec(spec, fleet);
        let crc = i64::from(writer::session_crc(&id, created_at, &spec, owner));
        let checkpoint = checkpoint.map(|c| CheckpointRecord::new(c, c.trajectory.iter(), 0));
        let quota = self.shared.owner_quota.load(Ordering::Relaxed);
        let created = self.submit(
            id,
            Write::Create {
                created_at,
                spec,
                crc,
                owner: owner.map(str::to_string),
                quota: i64::try_from(quota).ok(),
                checkpoint,
            },
        );
        if let Err(StoreError::OwnerQuota { .. }) = created {
            self.shared.owned().remove(&id);
        }
        created
    }

    fn log_batch(
        &self,
        id: SessionId,
        n: u64,
        steps: &[StepInput],
        flush: bool,
    ) -> Result<Option<Durable>, StoreError> {
        self.epoch(id)?;
        Ok(Some(
            self.submit_async(id, Self::batch(steps, id, n, flush)),
        ))
    }

    fn append(
        &self,
        id: SessionId,
        n: u64,
        steps: &[StepInput],
        flush: bool,
    ) -> Result<(), StoreError> {
        self.submit(id, Self::batch(steps, id, n, flush))
    }

    fn checkpoint(&self, id: SessionId, record: CheckpointRecord) -> Result<(), StoreError> {
        self.submit(id, Write::Checkpoint(record))
    }

    fn checkpoint_async(&self, id: SessionId, record: CheckpointRecord) -> Durable {
        self.submit_async(id, Write::Checkpoint(record))
    }

    fn delete(&self, id: SessionId) -> Result<(), StoreError> {
        self.submit(id, Write::Delete)?;
        self.shared.owned().remove(&id);
        Ok(())
    }

    fn snapshot_every(&self) -> u64 {
        self.snapshot_every
    }

    fn laggards(&self) -> Vec<SessionId> {
        // Each checkpoint truncates its own session's log: nothing is shared to hold back.
        Vec::new()
    }

    fn is_closed(&self) -> bool {
        self.shared.closed()
    }

    fn sessions(&self) -> Result<Vec<StoredSession>, StoreError> {
        let s = self.shared.clone();
        self.block(async move { on_control!(&s, |c| read::sessions(c, None)) })
            .map_err(|e| StoreError::Open {
                path: self.path.clone(),
                reason: OpenError::Unreadable(Damage::Database(e.to_string())),
            })
    }

    fn session(&self, id: &SessionId) -> Result<Option<StoredSession>, StoreError> {
        let (s, id) = (self.shared.clone(), *id);
        let rows = self.block(async move { on_control!(&s, |c| read::sessions(c, Some(id))) })?;
        Ok(rows.into_iter().next())
    }

    fn checkpoints(&self, id: &SessionId) -> Result<Vec<StoredCheckpoint>, Damage> {
        let (s, id) = (self.shared.clone(), *id);
        self.read(async move { on_control!(&s, |c| read::checkpoints(c, id)) })?
    }

    fn trajectory(&self, id: &SessionId) -> Result<Vec<TrajectoryPoint>, Damage> {
        let (s, id) = (self.shared.clone(), *id);
        self.read(async move { on_control!(&s, |c| read::trajectory(c, id)) })?
    }

    fn session_log(&self, id: &SessionId) -> Option<Result<Vec<LoggedBatch>, Damage>> {
        let (s, id) = (self.shared.clone(), *id);
        Some(
            self.read(async move { on_control!(&s, |c| read::log(c, id)) })
                .and_then(|r| r),
        )
    }

    fn path(&self) -> &Path {
        &self.path
    }

    fn acks_when_durable(&self) -> bool {
        true
    }

    fn logs(&self) -> Result<SessionLogs, Damage> {
        // Each session's log is read after its lease is claimed (`session_log`): read before,
        // it could miss what the previous owner committed in between.
        Ok(SessionLogs::new())
    }

    fn acks_at_open(&self) -> AcksAtOpen {
        // A commit is the acknowledgement: there is no separate record to check against.
        AcksAtOpen::Untracked { reset: false }
    }

    fn set_aside(&self, _id: &SessionId, _log: &[LoggedBatch]) -> Result<(), StoreError> {
        // The log of a session that failed stays in its table, which nothing truncates
        // while the session is not served.
        Ok(())
    }

    fn settle_acks(
        &self,
        _settled: Vec<(SessionId, Ack)>,
        _acks: Option<&HashMap<SessionId, Ack>>,
        _known: &HashSet<SessionId>,
    ) -> Result<(), OpenError> {
        Ok(())
    }

    fn close(&self) {
        if self.shared.closed.swap(true, Ordering::SeqCst) {
            return;
        }
        // The writer ends once what is queued is committed; then the leases go, so that
        // other nodes take the sessions over at once instead of after a TTL.
        drop(
            self.queue
                .lock()
                .unwrap_or_else(PoisonError::into_inner)
                .take(),
        );
        let owned = self.shared.owned_now();
        if owned.is_empty() {
            return;
        }
        let s = self.shared.clone();
        let node = s.node.clone();
        match self.block(async move { on_control!(&s, |c| lease::release(c, &node, &owned)) }) {
            Ok(n) => tracing::info!(sessions = n, "leases released"),
            Err(e) => {
                tracing::warn!(error = %e, "leases not released; other nodes take the sessions over once they lapse")
            }
        }
        self.shared.owned().clear();
    }

    fn shared(&self) -> bool {
        true
    }

    fn halt(&self) {
        self.shared.closed.store(true, Ordering::SeqCst);
        drop(
            self.queue
                .lock()
                .unwrap_or_else(PoisonError::into_inner)
                .take(),
        );
        self.shared.owned().clear();
        if let Some(rt) = self
            .runtime
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .take()
        {
            rt.shutdown_background();
        }
    }

    fn still_owns(&self, id: &SessionId) -> Result<(), StoreError> {
        if self
            .shared
            .lost
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .contains(id)
        {
            return Err(StoreError::Fenced { id: *id });
        }
        match self.shared.owned().get(id) {
            None => Err(StoreError::Fenced { id: *id }),
            Some(h) if Instant::now() >= h.until => Err(StoreError::Unavailable(
                "this node has not renewed its lease on the session in time (PostgreSQL unreachable?); retry".into(),
            )),
            Some(_) => Ok(()),
        }
    }

    fn forget(&self, id: &SessionId) {
        self.shared
            .lost
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .remove(id);
    }

    fn release(&self, id: &SessionId) {
        let Some(h) = self.shared.owned().remove(id) else {
            return;
        };
        let (s, owned) = (self.shared.clone(), vec![(*id, h.epoch)]);
        let node = s.node.clone();
        if let Err(e) =
            self.block(async move { on_control!(&s, |c| lease::release(c, &node, &owned)) })
        {
            tracing::warn!(session = %id, error = %e, "lease not released; it lapses by itself");
        }
    }

    fn locate(&self, id: &SessionId) -> Result<Option<Located>, StoreError> {
        let (s, id) = (self.shared.clone(), *id);
        self.block(async move { on_control!(&s, |c| lease::locate(c, &id)) })
    }

    fn placements(&self, owner: Option<&str>) -> Result<Vec<(SessionId, Located)>, StoreError> {
        let (s, owner) = (self.shared.clone(), owner.map(str::to_string));
        self.block(async move { on_control!(&s, |c| lease::placements(c, owner.as_deref())) })
    }

    fn forwarding_key(&self) -> Option<String> {
        self.shared.forwarding_key.get().cloned()
    }

    fn limit_owner_sessions(&self, max: usize) {
        self.shared.owner_quota.store(max, Ordering::Relaxed);
    }

    fn lapsed(&self, held: &[SessionId]) -> Result<Vec<SessionId>, StoreError> {
        let (s, held) = (self.shared.clone(), held.to_vec());
        let node = s.node.clone();
        self.block(async move { on_control!(&s, |c| lease::lapsed(c, &node, &held, 64)) })
    }

    fn health(&self) -> StoreHealth {
        StoreHealth {
            reachable: !self.shared.closed() && self.shared.reachable.load(Ordering::Relaxed),
            owned: self.shared.owned().len(),
            node: Some(self.shared.node.clone()),
        }
    }

    fn node(&self) -> Option<&str> {
        Some(&self.shared.node)
    }

    fn advertise(&self) -> Option<&str> {
        self.shared.advertise.as_deref()
    }

    fn lease_ttl(&self) -> Option<Duration> {
        Some(self.shared.ttl)
    }
}
