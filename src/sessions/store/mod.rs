//! Durable sessions under `--data-dir`: the input log of every session in the journal (CRC-framed
//! segment files, [`super::journal`]), and in one SQLite database what each session was created
//! from and its periodic checkpoints.
//!
//! # What is stored
//!
//! - `journal/`: one record per accepted batch of any session, in the order the batches were
//!   accepted: batch `n` of a session (the `n`-th batch it accepted), encoded exactly as
//!   validated (seq, stamp, control, sightings; see [`super::codec`]). The filter is
//!   deterministic, so the inputs *are* the state.
//!
//! - `journal/acks`: the acknowledgement ledger (`super::acks`): each session's last
//!   acknowledged batch, and the tombstones of deleted sessions, checked at start.
//!
//! `slamd.db` (WAL mode, schema 5) holds these tables:
//!
//! - `meta(key, value)`: the schema version, the journal's id (a segment of another data
//!   directory's journal is not read), and whether the directory has an acknowledgement
//!   ledger (`acks`: once it has, a missing ledger stops the start).
//! - `sessions(id, created_at, spec, crc, owner)`: what each session was created from, and
//!   who it belongs to (`owner` is NULL for sessions made without tokens, and in databases
//!   written before owners existed: the column is added when such a database is opened).
//! - `checkpoints(session, upto, copy, part, parts, body, crc)`: the full session state after
//!   batch `upto`, in `parts` rows of at most [`CHECKPOINT_CHUNK`] bytes (SQLite caps a BLOB
//!   at 10⁹ bytes; a session at the landmark cap needs 1.6 GB)
//!   (mean, covariance, landmark registry, provisional features, counters, last seq) but for
//!   its trajectory, which would make every checkpoint as large as the robot's whole history
//!   (`copy` numbers repeated checkpoints of one state, see *Truncating the log*):
//! - `trajectory(session, first, last, body, crc)`: trajectory points in segments, each written
//!   once, with the checkpoint that follows them; segments older than the session's kept
//!   trajectory are deleted.
//! - `failed_log(session, n, body, crc)`: the log records of sessions that failed to recover,
//!   kept (with their spec and checkpoints) until the session is deleted.
//!
//! Every payload carries a CRC-32 over the session id, its position and its bytes, so a flipped
//! bit, a record moved to another session or a half-written row is detected at start; SQLite's
//! own WAL checksums already discard a torn final transaction after a crash, and the journal
//! cuts off a record the crash left half-written.
//!
//! A lock on `slamd.lock`, taken before anything is opened and dropped by the OS when the
//! process exits (even by SIGKILL), keeps a second server off the data directory. Isolation
//! between sessions is by record, not by file: each session is recovered on its own, and a
//! session whose records fail their checksums, do not decode or do not replay is reported as
//! *failed* while every other session loads. (Damage to SQLite's own structures that makes the
//! `sessions` table unreadable stops the start with a clear error: serving an empty server over
//! a broken data directory would look like data loss.)
//!
//! # The write path
//!
//! `validate → log durably → apply in memory → respond`. A batch is checked against the
//! session's state, appended to the journal, and only once that is durable is it applied to
//! the filter; if the write fails (disk full, I/O error) the caller gets
//! [`StoreError::Unavailable`] (HTTP 503 `storage_unavailable`) and the filter never saw the
//! batch, so memory and disk agree.
//!
//! A batch's record is written on the request's own worker: one `pwrite` under a lock held
//! for that write alone, with no thread woken. With [`Durability::Os`] that is the whole cost.
//! With [`Durability::Fsync`] a syncer thread `fdatasync`s the journal for every record written
//! since its last sync and wakes their writers: under load every sync is shared by everyone
//! who wrote while the previous one ran (group commit).
//!
//! Creations, checkpoints and deletions go through one writer thread that commits everything
//! queued in one SQLite transaction and answers each caller; if a group's transaction fails,
//! its commands are retried one by one so that a single bad command cannot fail its
//! neighbours. WAL checkpoints and journal truncation run on a thread and a connection of
//! their own, so no batch waits for their syncs.
//!
//! # Durability
//!
//! - [`Durability::Fsync`]: the journal is fsynced before a batch is acknowledged, and SQLite
//!   commits with `synchronous=FULL`. Survives a crash of the process, of the OS, and power
//!   loss.
//! - [`Durability::Os`]: a batch is acknowledged once the OS has its record (no fsync), and
//!   SQLite commits with `synchronous=NORMAL`. Survives a crash of the process (SIGKILL, OOM):
//!   nothing acknowledged is lost. After power loss or a kernel crash the newest records may be
//!   missing: closed segments are synced, and the newest one is read up to its last whole
//!   record, so every session is at a batch boundary of its acknowledged history.
//!
//! # Checkpoints and recovery
//!
//! Every `snapshot_every` batches, and for every session on graceful shutdown, the session
//! state is written as a checkpoint. The two newest checkpoints are kept, so a checkpoint that
//! turns out corrupt still leaves an older one plus the log after it. On start the journal is
//! read once, in order, and each session is rebuilt from its newest readable checkpoint (or its
//! spec) and its batches after it; they must follow without gaps. Replaying a validated input
//! through the same code path gives a state bit-identical to the one before the restart.
//!
//! # Truncating the log
//!
//! A session needs the records after the older of its two newest checkpoints (all of its
//! records while it has fewer than two). The journal keeps, per session, the first record it
//! still needs, and deletes a closed segment once no session needs any record in it (after
//! the checkpoints that replace it are synced). A session that stops posting would hold that
//! back for ever, so once the journal is [`StoreConfig::log_span`] records past a session's
//! first needed record, the session is asked to checkpoint (see [`Store::laggards`]); a session
//! with nothing new since its last checkpoint writes the same state again as a second `copy`,
//! after which it needs no record.
//!
//! Deleting a session deletes its rows in the database at once; its records in the journal are
//! no longer read, and go with their segments, at most about a log span later (at once when no
//! session needs any record: the open segment is then closed and deleted too).
//!
//! # Older data directories
//!
//! Schema 5 is the first store format this build reads, and the only one: each record kind
//! has one encoding ([`super::codec`]). A data directory written by an older slamd (schemas 1
//! to 4) is refused at start with a message that says how to carry it forward: run the slamd
//! that wrote it, export every session (`GET /v1/sessions/{id}/export`) and import the
//! documents into a server on a new data directory (`POST /v1/sessions/import`); the export
//! format is stable across these versions ([`crate::http::export`]). A directory of a newer
//! schema is refused too.
//!
//! # What recovery checks
//!
//! See [`super::registry::Registry::open`] and the README's durability section: a session with
//! fewer batches than its mark in the ledger fails (fsync) or is reported short (`os`); a
//! session the ledger knows and SQLite does not stops the start (fsync) or is reported lost
//! (`os`); a tombstoned session whose rows came back is deleted again; a journal segment whose
//! header does not read, or a new database over a journal that holds records, stops the
//! start.

use std::collections::HashMap;
use std::future::Future;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex, PoisonError};
use std::thread::JoinHandle;

use rusqlite::{params, Connection, OptionalExtension};

use super::acks::{self, AckFile};
pub use super::acks::{Ack, LedgerError};
use super::codec;
use super::damage::Damage;
use super::journal::{self, body_crc as batch_crc, crc, Journal, Record, Seed};
use super::registry::SessionId;
use super::session::{Checkpoint, StepInput, TrajectoryPoint};
use super::spec::{Fleet, SessionSpec};

mod open;
mod read;
#[cfg(test)]
mod tests;
mod writer;

pub(crate) use writer::chunk_crc;
use writer::*;

/// One stored checkpoint: the batch count it covers, and the checkpoint or why it is unusable.
pub type StoredCheckpoint = (u64, Result<Checkpoint, Damage>);

/// Default checkpoint interval in batches.
pub const DEFAULT_SNAPSHOT_EVERY: u64 = 1000;
/// Name of the database file in the data directory.
pub const DB_FILE: &str = "slamd.db";
/// Schema version this build writes and reads (versions 1 to 3 are upgraded when opened).
const SCHEMA: i64 = 5;
/// A checkpoint is stored in rows of at most this many bytes: SQLite's bundled build caps a
/// BLOB at 1,000,000,000 bytes, and the covariance of a session at the landmark cap (10,000)
/// is 1.6 GB. Smaller chunks also keep each statement's copy of its bytes small.
pub const CHECKPOINT_CHUNK: usize = 64 << 20;
/// Commits between two WAL checkpoints. A thread of its own runs them on its own connection,
/// so that no commit waits for one (a checkpoint syncs, with `os` durability too).
const WAL_CHECKPOINT_EVERY: u64 = 64;
/// SQLite's own checkpoint in the committing connection, in WAL pages: only a backstop for
/// the checkpointer.
const WAL_AUTOCHECKPOINT: u64 = 65536;
/// The columns of the `checkpoints` table: a checkpoint in `parts` rows, numbered by `part`
/// from 0.
const CHECKPOINTS: &str = "(
    session BLOB NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    upto INTEGER NOT NULL,
    copy INTEGER NOT NULL,
    part INTEGER NOT NULL,
    parts INTEGER NOT NULL,
    body BLOB NOT NULL,
    crc INTEGER NOT NULL,
    PRIMARY KEY (session, upto, copy, part))";
/// The file whose lock keeps a second server off the data directory.
pub const LOCK_FILE: &str = "slamd.lock";
/// Default [`StoreConfig::log_span`].
pub const DEFAULT_LOG_SPAN: u64 = 1 << 16;

/// How far a commit goes before it is acknowledged.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Durability {
    /// fsync the WAL on every commit: survives power loss.
    #[default]
    Fsync,
    /// Hand the commit to the OS without fsync: survives a crash of the process.
    Os,
}

impl std::str::FromStr for Durability {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "fsync" => Ok(Self::Fsync),
            "os" => Ok(Self::Os),
            _ => Err(format!("durability: `fsync` or `os`, not `{s}`")),
        }
    }
}

/// Where and how sessions are persisted.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StoreConfig {
    /// The data directory; created if missing.
    pub dir: PathBuf,
    /// fsync or OS durability.
    pub durability: Durability,
    /// Checkpoint a session every this many batches (at least 1).
    pub snapshot_every: u64,
    /// Log records past a session's first needed record after which it is asked to
    /// checkpoint (at least 1): bounds the log when sessions go quiet. A journal segment
    /// holds at most a quarter of it.
    pub log_span: u64,
}

impl StoreConfig {
    /// A store in `dir` with fsync durability and the default checkpoint interval.
    pub fn new(dir: impl Into<PathBuf>) -> Self {
        Self {
            dir: dir.into(),
            durability: Durability::Fsync,
            snapshot_every: DEFAULT_SNAPSHOT_EVERY,
            log_span: DEFAULT_LOG_SPAN,
        }
    }
}

/// A storage failure.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum StoreError {
    /// A write could not be made durable (disk full, I/O error, store closed); nothing of
    /// the request was applied.
    #[error("storage unavailable: {0}")]
    Unavailable(String),
    /// A shared backend refused a write because another node took the session over (its
    /// lease has a newer epoch): this node must drop the session. The embedded store, the only
    /// writer of its directory, never returns it (see [`super::storage`]).
    #[error("session {id} is owned by another node now; this node's write was refused")]
    Fenced {
        /// The session.
        id: SessionId,
    },
    /// A shared backend counted the owner's sessions over every node and found no room
    /// (`max_sessions_per_owner`); nothing was written.
    #[error("this owner already has {limit} sessions across the cluster (the per-owner limit)")]
    OwnerQuota {
        /// The limit.
        limit: usize,
    },
    /// The data directory or database cannot be opened.
    #[error("cannot open the data directory {}: {reason}", path.display())]
    Open {
        /// The file or directory that could not be used.
        path: PathBuf,
        /// What went wrong.
        reason: OpenError,
    },
}

/// Why a data directory is not opened: each reason an operator must act on, typed, and
/// saying what to do.
#[derive(Debug, Clone, thiserror::Error)]
pub enum OpenError {
    /// A file or directory could not be made, opened or locked.
    #[error("{0}")]
    Io(Arc<std::io::Error>),
    /// SQLite refused the database.
    #[error("{0}")]
    Database(Arc<rusqlite::Error>),
    /// Another process holds the directory's lock.
    #[error("the database is locked: another slamd is using this data directory")]
    Locked,
    /// The database was written with another store schema.
    #[error("{}", open::other_schema(*found))]
    OtherSchema {
        /// The schema the database says it has.
        found: i64,
    },
    /// The database has a journal and the journal directory is gone.
    #[error(
        "{} is missing: it holds every session's log (restore it, or move {DB_FILE} away to \
         start empty)",
        dir.display()
    )]
    JournalMissing {
        /// The journal directory.
        dir: PathBuf,
    },
    /// A journal without the database that knew it: the database lost its transactions.
    #[error(
        "{DB_FILE} has no journal, but {} holds one: the database lost its transactions \
         ({DB_FILE}-wal deleted or damaged, or {DB_FILE} replaced?). Restore them, or move {} \
         away too to start empty",
        dir.display(),
        dir.display()
    )]
    JournalWithoutDatabase {
        /// The journal directory.
        dir: PathBuf,
    },
    /// The acknowledgement ledger is not this journal's.
    #[error(
        "{0}: restore it, or empty it (`: > {path}`) to start without checking how far each \
         session was acknowledged",
        path = .0.path().display()
    )]
    Ledger(acks::LedgerError),
    /// The database says there is a ledger and there is none.
    #[error(
        "{} is missing: it records how far each session was acknowledged (restore it, or \
         create it empty to start without that check)",
        path.display()
    )]
    LedgerMissing {
        /// Where the ledger should be.
        path: PathBuf,
    },
    /// The journal cannot be opened.
    #[error("{0}")]
    Journal(#[from] journal::JournalError),
    /// Sessions the ledger says were acknowledged are not in the database (fsync durability).
    #[error(
        "{} acknowledged session(s) are missing from the database ({}): it lost committed \
         transactions ({DB_FILE}-wal deleted or damaged?). Restore it, or start once with \
         `--durability os` to go on without them (they are then reported as lost)",
        .0.len(),
        ids(.0)
    )]
    SessionsLost(Vec<SessionId>),
    /// The sessions cannot be read.
    #[error("{0}")]
    Unreadable(Damage),
    /// The session log cannot be read for recovery.
    #[error("the log cannot be read: {0}")]
    Log(Damage),
    /// The ledger recovery settled on cannot be written.
    #[error("the acknowledgement ledger cannot be written: {0}")]
    LedgerUnwritable(Arc<std::io::Error>),
    /// The database cannot record that the directory has a ledger.
    #[error("the acknowledgement ledger cannot be written: {0}")]
    LedgerUnrecorded(Damage),
}

fn ids(ids: &[SessionId]) -> String {
    let ids: Vec<String> = ids.iter().map(ToString::to_string).collect();
    ids.join(", ")
}

/// Reasons compare by what they say (the I/O and SQLite errors they carry do not compare).
impl PartialEq for OpenError {
    fn eq(&self, other: &Self) -> bool {
        self.to_string() == other.to_string()
    }
}

impl Eq for OpenError {}

impl From<std::io::Error> for OpenError {
    fn from(e: std::io::Error) -> Self {
        Self::Io(Arc::new(e))
    }
}

impl From<rusqlite::Error> for OpenError {
    fn from(e: rusqlite::Error) -> Self {
        match e.sqlite_error_code() {
            Some(rusqlite::ErrorCode::DatabaseBusy | rusqlite::ErrorCode::DatabaseLocked) => {
                Self::Locked
            }
            _ => Self::Database(Arc::new(e)),
        }
    }
}

fn unavailable(e: impl std::fmt::Display) -> StoreError {
    StoreError::Unavailable(e.to_string())
}

/// A checkpoint as stored: the encoded state after batch `upto` without its trajectory, the
/// trajectory points made since the previous checkpoint, and where the kept trajectory starts.
#[derive(Debug)]
pub struct CheckpointRecord {
    /// Batches the state includes.
    pub upto: u64,
    /// `codec::encode_checkpoint` of the state.
    pub body: Vec<u8>,
    /// New trajectory points: `(first index, last index, encoded points)`.
    pub segment: Option<(u64, u64, Vec<u8>)>,
    /// Segments wholly before this trajectory index have left the kept trajectory.
    pub keep_from: u64,
}

impl CheckpointRecord {
    /// The record of `c` (its trajectory is not read) with `points` as the new segment.
    pub(crate) fn new<'a>(
        c: &Checkpoint,
        points: impl ExactSizeIterator<Item = &'a TrajectoryPoint> + Clone,
        keep_from: u64,
    ) -> Self {
        let mut ends = points.clone();
        let first = ends.next().map(|p| p.index);
        let last = ends.last().map(|p| p.index).or(first);
        let segment = first
            .zip(last)
            .map(|(f, l)| (f, l, codec::encode_points(points)));
        Self {
            upto: c.batches,
            body: codec::encode_checkpoint(c),
            segment,
            keep_from,
        }
    }
}

/// A batch written to the journal whose sync is still to come (fsync durability): await it
/// before applying the batch.
pub(crate) type Unsynced =
    std::pin::Pin<Box<dyn Future<Output = Result<(), StoreError>> + Send + 'static>>;

/// A session row as read at start.
#[derive(Debug)]
pub struct StoredSession {
    /// Its id.
    pub id: SessionId,
    /// Creation time [s since the epoch].
    pub created_at: f64,
    /// Its spec and fleet, or why they cannot be read.
    pub spec: Result<(SessionSpec, Fleet), Damage>,
    /// Who it belongs to.
    pub owner: Option<String>,
}

/// One logged batch as read at start.
#[derive(Debug)]
pub struct LoggedBatch {
    n: u64,
    body: Vec<u8>,
    crc: i64,
    /// In the journal (`None`: in `failed_log`, set aside at an earlier start).
    seq: Option<u64>,
}

impl LoggedBatch {
    /// Batch `n` as another backend stored it: its encoded body and the CRC
    /// [`journal::body_crc`] gave it (checked when it is replayed).
    pub(crate) fn stored(n: u64, body: Vec<u8>, crc: i64) -> Self {
        Self {
            n,
            body,
            crc,
            seq: None,
        }
    }
}

/// Every session's logged batches, each session's in order.
pub type SessionLogs = HashMap<SessionId, Vec<LoggedBatch>>;

/// What the store has done, for metrics and for checking that commits are shared.
#[derive(Debug, Default)]
pub struct StoreCounters {
    /// Durable commits: SQLite transactions, and journal syncs with [`Durability::Fsync`]
    /// (each one fsync, shared by every batch written since the previous one).
    pub commits: AtomicU64,
    /// Commands made durable (batches, checkpoints, creations, deletions).
    pub commands: AtomicU64,
    /// Commands that failed.
    pub failures: AtomicU64,
    /// Log records dropped (with their journal segments) because no session needs them.
    pub log_truncated: AtomicU64,
    /// Batches written to the journal.
    pub journal_appends: AtomicU64,
    /// WAL checkpoints run by the housekeeping thread.
    pub wal_checkpoints: AtomicU64,
}

/// The durable store: the journal, the database connection and the group-commit writer in
/// front of it.
pub struct Store {
    /// The input log.
    journal: Arc<Journal>,
    /// What the journal held at open, for [`Store::logs`] (taken once).
    recovered: Mutex<Option<Vec<Record>>>,
    /// The journal's syncer (fsync durability), joined on close.
    syncer: Mutex<Option<JoinHandle<()>>>,
    /// The main connection. Used by recovery and readers, and by the writer for each commit;
    /// `None` once closed.
    conn: Arc<Mutex<Option<Db>>>,
    /// The writer's queue; `None` once closed.
    queue: Mutex<Option<mpsc::Sender<Job>>>,
    /// The writer thread, joined on close.
    writer: Mutex<Option<JoinHandle<()>>>,
    /// Checkpoint interval in batches.
    snapshot_every: u64,
    /// See [`StoreConfig::log_span`].
    log_span: u64,
    /// The database file.
    path: PathBuf,
    /// Commit counters.
    counters: Arc<StoreCounters>,
    /// The housekeeping thread (WAL checkpoints, journal truncation), joined on close.
    housekeeper: Mutex<Option<JoinHandle<()>>>,
    /// Held (locked) while the store is open; dropped by [`Store::close`].
    lock: Mutex<Option<std::fs::File>>,
    /// The acknowledgement ledger as found at open, for recovery (taken once).
    acks_found: Mutex<Option<AcksAtOpen>>,
    /// The journal's id (the ledger carries it too).
    journal_id: u64,
    /// The journal's directory.
    journal_dir: PathBuf,
    /// fsync durability.
    fsync: bool,
}

/// What the acknowledgement ledger (`sessions/acks.rs`) said at open.
#[derive(Debug)]
pub enum AcksAtOpen {
    /// None to check against: a data directory from before the ledger, a new one, or the
    /// operator emptied the file to start without the check (`reset`).
    Untracked {
        /// The file was emptied on purpose.
        reset: bool,
    },
    /// Every session's mark; `damaged` slots failed their checksum.
    Marks {
        /// The marks, by session.
        acks: HashMap<SessionId, Ack>,
        /// Slots that failed their checksum.
        damaged: usize,
    },
}

impl std::fmt::Debug for Store {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Store")
            .field("path", &self.path)
            .field("snapshot_every", &self.snapshot_every)
            .finish_non_exhaustive()
    }
}

/// What `slot` holds, taken out; a poisoned lock is taken over (closing must not panic).
fn take<T>(slot: &Mutex<Option<T>>) -> Option<T> {
    slot.lock().unwrap_or_else(PoisonError::into_inner).take()
}

/// The checksum of a session row (the embedded and the PostgreSQL store alike): covers the
/// owner too when there is one; a row without one sums as before owners existed.
pub(crate) fn session_crc(
    id: &SessionId,
    created_at: f64,
    spec: &[u8],
    owner: Option<&str>,
) -> u32 {
    let at = created_at.to_bits().to_le_bytes();
    match owner {
        None => crc(&[id.as_bytes(), &at, spec]),
        Some(o) => crc(&[id.as_bytes(), &at, spec, b"\0owner:", o.as_bytes()]),
    }
}

fn open_error(path: &Path, e: impl Into<OpenError>) -> StoreError {
    StoreError::Open {
        path: path.to_path_buf(),
        reason: e.into(),
    }
}

impl Store {
    /// The database file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Checkpoint interval in batches.
    pub fn snapshot_every(&self) -> u64 {
        self.snapshot_every
    }

    /// Commit counters.
    pub fn counters(&self) -> &StoreCounters {
        &self.counters
    }

    fn with_reader<R>(
        &self,
        f: impl FnOnce(&Connection) -> Result<R, Damage>,
    ) -> Result<R, Damage> {
        let guard = self.conn.lock().unwrap_or_else(PoisonError::into_inner);
        match guard.as_ref() {
            Some(db) => f(&db.conn),
            None => Err(Damage::Database("the store is closed".into())),
        }
    }

    /// Sessions holding the log back: the journal has grown [`StoreConfig::log_span`] records
    /// past the first record they need. Each should checkpoint
    /// ([`super::Session::refresh_checkpoint`]).
    pub fn laggards(&self) -> Vec<SessionId> {
        self.journal.laggards(self.log_span)
    }

    /// Copies the journal records of a session that could not be recovered (`log`, as
    /// [`Store::logs`] gave it) to `failed_log`, where they stay (with its spec and
    /// checkpoints) until the session is deleted, and stops it from holding the log back.
    /// Blocking; at start, before serving.
    pub fn set_aside(&self, id: &SessionId, log: &[LoggedBatch]) -> Result<(), StoreError> {
        let mut guard = self.conn.lock().unwrap_or_else(PoisonError::into_inner);
        let db = guard
            .as_mut()
            .ok_or_else(|| unavailable("the store is closed"))?;
        let key = id.as_bytes().as_slice();
        let c = &db.conn;
        c.execute_batch("BEGIN")
            .and_then(|()| {
                let mut q = c.prepare_cached(
                    "INSERT INTO failed_log (session, n, body, crc) VALUES (?1, ?2, ?3, ?4)",
                )?;
                for b in log.iter().filter(|b| b.seq.is_some()) {
                    q.execute(params![key, b.n as i64, b.body, b.crc])?;
                }
                Ok(())
            })
            .and_then(|()| c.execute_batch("COMMIT"))
            .map_err(|e| {
                let _ = c.execute_batch("ROLLBACK");
                unavailable(e)
            })?;
        self.journal.forget(id);
        // Like a deletion: its journal copies may be all that keeps segments (or the whole
        // journal) alive. With `os`, the housekeeper's WAL checkpoint first makes the rows above
        // durable; with `fsync` the commit already is.
        if let Some(chores) = &db.chores {
            if self.journal.can_cut() {
                let _ = chores.send(Chore::Cut);
            }
        }
        Ok(())
    }

    /// Installs the marks recovery settled on (`settled`), adding the tombstones the ledger
    /// still needs: a tombstone stays while the journal may hold records from before the
    /// deletion (it was made past the journal's first record); a session the database lost
    /// (live in `acks`, not `known`) is reported once, then its records are hidden as if it had
    /// been deleted. Blocking; at start, before serving.
    pub fn settle_acks(
        &self,
        mut settled: Vec<(SessionId, Ack)>,
        acks: Option<&HashMap<SessionId, Ack>>,
        known: &std::collections::HashSet<SessionId>,
    ) -> Result<(), OpenError> {
        let floor = self.journal_floor();
        let next = floor + self.log_records();
        for (id, a) in acks.into_iter().flatten() {
            match a {
                Ack::Deleted(at) if *at > floor && !known.contains(id) => {
                    settled.push((*id, *a));
                }
                Ack::Live(_) if !known.contains(id) => {
                    settled.push((*id, Ack::Deleted(next)));
                }
                _ => {}
            }
        }
        self.install_acks(settled)
    }

    /// Records in the journal now.
    pub fn log_records(&self) -> u64 {
        self.journal.records()
    }

    /// Whether batches are acknowledged only once synced ([`Durability::Fsync`]).
    pub fn is_fsync(&self) -> bool {
        self.fsync
    }

    /// What the acknowledgement ledger said at open (the first call gets it).
    pub fn acks_at_open(&self) -> AcksAtOpen {
        take(&self.acks_found).unwrap_or(AcksAtOpen::Untracked { reset: false })
    }

    /// The first sequence number still in the journal: a tombstone made before it no longer
    /// has records to hide.
    pub(crate) fn journal_floor(&self) -> u64 {
        self.journal.floor()
    }

    /// Writes the ledger recovery settled on (anew, synced) and marks in it from now on;
    /// from then on the database says the data directory has one, so a ledger that goes
    /// missing stops the start. Blocking; at start, before serving.
    fn install_acks(
        &self,
        acks: impl IntoIterator<Item = (SessionId, Ack)>,
    ) -> Result<(), OpenError> {
        let file = AckFile::create(&self.journal_dir, self.journal_id, acks)
            .map_err(|e| OpenError::LedgerUnwritable(Arc::new(e)))?;
        self.journal.install_acks(file);
        self.with_reader(|c| {
            c.execute(
                "INSERT OR REPLACE INTO meta (key, value) VALUES ('acks', 1)",
                [],
            )
            .map(drop)
            .map_err(Damage::from)
        })
        .map_err(OpenError::LedgerUnrecorded)
    }

    /// Tests: store checkpoints in rows of at most `bytes` (default [`CHECKPOINT_CHUNK`]).
    #[doc(hidden)]
    pub fn set_checkpoint_chunk(&self, bytes: usize) {
        if let Some(db) = self
            .conn
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .as_mut()
        {
            db.chunk = bytes.max(1);
        }
    }

    /// Logs a session's creation (blocking until durable).
    pub(crate) fn create(
        &self,
        id: SessionId,
        created_at: f64,
        spec: &SessionSpec,
        fleet: &Fleet,
        owner: Option<&str>,
        checkpoint: Option<&Checkpoint>,
    ) -> Result<(), StoreError> {
        let checkpoint = checkpoint.map(|c| CheckpointRecord::new(c, c.trajectory.iter(), 0));
        self.submit(Op::Create {
            id,
            created_at,
            spec: codec::encode_spec(spec, fleet),
            owner: owner.map(str::to_string),
            checkpoint,
        })
    }

    /// Logs batch `n` of a session (blocking until durable); `flush` as the batch asked.
    pub(crate) fn append(
        &self,
        id: SessionId,
        n: u64,
        steps: &[StepInput],
        flush: bool,
    ) -> Result<(), StoreError> {
        let seq = self.write(id, n, steps, flush)?;
        self.journal.wait_synced(seq).map_err(unavailable)
    }

    fn write(
        &self,
        id: SessionId,
        n: u64,
        steps: &[StepInput],
        flush: bool,
    ) -> Result<u64, StoreError> {
        let body = codec::encode_batch(steps, flush);
        self.journal.append(&id, n, &body).map_err(|e| {
            tracing::error!(error = %e, "storage write failed");
            self.counters.failures.fetch_add(1, Ordering::Relaxed);
            unavailable(e)
        })
    }

    /// Writes batch `n` of a session to the journal on the calling thread. `Ok(None)`: it is
    /// durable (`os` durability: the OS has it). `Ok(Some(wait))`: it is written, and durable
    /// once `wait` completes (fsync durability: the syncer's next sync). An error: nothing of
    /// it is in the log.
    pub(crate) fn log_batch(
        &self,
        id: SessionId,
        n: u64,
        steps: &[StepInput],
        flush: bool,
    ) -> Result<Option<Unsynced>, StoreError> {
        let seq = self.write(id, n, steps, flush)?;
        if self.journal.is_synced(seq) {
            return Ok(None);
        }
        let synced = self.journal.synced(seq);
        Ok(Some(Box::pin(
            async move { synced.await.map_err(unavailable) },
        )))
    }

    /// [`Store::checkpoint`] for async callers, queued now.
    pub(crate) fn checkpoint_async(
        &self,
        id: SessionId,
        record: CheckpointRecord,
    ) -> impl Future<Output = Result<(), StoreError>> + Send + 'static {
        self.submit_async(Op::Checkpoint { id, record })
    }

    /// Stores a checkpoint, encoded by the caller, and truncates the log (blocking until
    /// durable). A failed checkpoint loses nothing: the log stays.
    pub(crate) fn checkpoint(
        &self,
        id: SessionId,
        record: CheckpointRecord,
    ) -> Result<(), StoreError> {
        self.submit(Op::Checkpoint { id, record })
    }

    /// Deletes a session's data (blocking until durable).
    pub(crate) fn delete(&self, id: SessionId) -> Result<(), StoreError> {
        self.submit(Op::Delete { id })
    }

    /// Fault injection for tests: a full disk. `Some(0)` lets neither the database nor the
    /// journal grow (the next write that needs room fails exactly as on a full disk:
    /// `SQLITE_FULL`, `ENOSPC`); `Some(pages)` caps the database at that many pages, and the
    /// journal at that many KiB more; `None` lifts the caps. Blocking.
    pub fn limit_space(&self, pages: Option<u64>) -> Result<(), StoreError> {
        self.journal.limit(pages.map(|p| p * 1024));
        self.submit(Op::LimitPages(pages))
    }

    /// Fault injection for tests: while `on`, every journal sync fails as on a failing disk
    /// (`EIO`). After the first failure the journal takes no more writes until the server
    /// restarts: what it had written may be lost, or may not.
    pub fn fail_syncs(&self, on: bool) {
        self.journal.fail_syncs(on);
    }

    /// Whether [`Store::close`] has been called.
    pub fn is_closed(&self) -> bool {
        self.queue
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .is_none()
    }

    /// Commits no more (later writes fail with [`StoreError::Unavailable`]) and closes the
    /// database once the commands already queued are committed, releasing its lock.
    pub fn close(&self) {
        drop(take(&self.queue));
        if let Some(writer) = take(&self.writer) {
            // The writer exits once the queue is drained and the sender is gone.
            let _ = writer.join();
        }
        // No more records; the syncer ends once those written are synced.
        self.journal.close();
        if let Some(syncer) = take(&self.syncer) {
            let _ = syncer.join();
        }
        // The housekeeper ends with its queue; its connection closes before the last one.
        let conn = take(&self.conn).map(|mut db| {
            db.chores = None;
            db
        });
        if let Some(housekeeper) = take(&self.housekeeper) {
            let _ = housekeeper.join();
        }
        drop(conn);
        // Closed: another store may open the directory now.
        drop(take(&self.lock));
    }

    fn enqueue(&self, op: Op, reply: Reply) -> Result<(), StoreError> {
        let queue = self.queue.lock().unwrap_or_else(PoisonError::into_inner);
        let closed = || unavailable("the store is closed");
        let tx = queue.as_ref().ok_or_else(closed)?;
        tx.send(Job { op, reply }).map_err(|_| closed())
    }

    /// Queues `op` for the writer and blocks until its group is committed.
    fn submit(&self, op: Op) -> Result<(), StoreError> {
        let (tx, rx) = mpsc::sync_channel(1);
        self.enqueue(op, Reply::Blocking(tx))?;
        rx.recv()
            .unwrap_or_else(|_| Err(unavailable("the store's writer stopped")))
    }

    /// Queues `op` for the writer now; the future completes once its group is committed.
    fn submit_async(
        &self,
        op: Op,
    ) -> impl Future<Output = Result<(), StoreError>> + Send + 'static {
        let (tx, rx) = tokio::sync::oneshot::channel();
        let queued = self.enqueue(op, Reply::Async(tx));
        async move {
            queued?;
            rx.await
                .unwrap_or_else(|_| Err(unavailable("the store's writer stopped")))
        }
    }
}

impl Drop for Store {
    fn drop(&mut self) {
        // Stops the writer, which holds the connection and with it the directory's lock.
        self.close();
    }
}
