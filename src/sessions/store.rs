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
//! - `journal/acks`: the acknowledgement ledger ([`super::acks`]): each session's last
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

use super::acks::{self, Ack, AckFile};
use super::codec;
use super::damage::Damage;
use super::journal::{self, body_crc as batch_crc, crc, Journal, Record, Seed};
use super::registry::SessionId;
use super::session::{Checkpoint, StepInput, TrajectoryPoint};
use super::spec::{Fleet, SessionSpec};

/// One stored checkpoint: the batch count it covers, and the checkpoint or why it is unusable.
pub type StoredCheckpoint = (u64, Result<Checkpoint, Damage>);

/// One stored checkpoint's bytes, put together from its parts, or why they are unusable.
type StoredBody = (u64, Result<Vec<u8>, Damage>);

/// A checkpoint being put together from its rows, in `part` order.
struct Assembly {
    upto: u64,
    copy: i64,
    parts: i64,
    seen: i64,
    bytes: Result<Vec<u8>, Damage>,
}

impl Assembly {
    fn add(&mut self, id: &SessionId, part: i64, parts: i64, body: &[u8], sum: i64) {
        let upto = self.upto;
        let Ok(bytes) = &mut self.bytes else { return };
        if part != self.seen || parts != self.parts {
            self.bytes = Err(Damage::CheckpointPartOutOfPlace { upto, part, parts });
        } else if chunk_crc(id, upto, part as u64, body) as i64 != sum {
            self.bytes = Err(Damage::CheckpointChecksum {
                upto,
                part: (parts != 1).then_some(part),
            });
        } else {
            bytes.extend_from_slice(body);
            self.seen += 1;
        }
    }

    fn finish(self) -> StoredBody {
        let (upto, seen, parts) = (self.upto, self.seen, self.parts);
        let bytes = self.bytes.and_then(|b| {
            if seen == parts {
                Ok(b)
            } else {
                Err(Damage::CheckpointIncomplete { upto, seen, parts })
            }
        });
        (upto, bytes)
    }
}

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
    /// The data directory or database cannot be opened.
    #[error("cannot open the data directory {path}: {detail}")]
    Open {
        /// The database path.
        path: PathBuf,
        /// What went wrong.
        detail: String,
    },
}

fn unavailable(e: impl std::fmt::Display) -> StoreError {
    StoreError::Unavailable(e.to_string())
}

/// A change to the database.
enum Op {
    /// A new session, optionally with its first checkpoint (imports).
    Create {
        id: SessionId,
        created_at: f64,
        spec: Vec<u8>,
        owner: Option<String>,
        checkpoint: Option<CheckpointRecord>,
    },
    /// A checkpoint; truncates the trajectory (and lets the log be cut).
    Checkpoint {
        id: SessionId,
        record: CheckpointRecord,
    },
    /// Removes a session and everything it stored.
    Delete { id: SessionId },
    /// Fault injection: cap the database at `Some(pages)` (`None` lifts the cap).
    LimitPages(Option<u64>),
}

/// A checkpoint as stored: the encoded state after batch `upto` without its trajectory, the
/// trajectory points made since the previous checkpoint, and where the kept trajectory starts.
#[derive(Debug)]
pub struct CheckpointRecord {
    /// Batches the state includes.
    pub upto: u64,
    /// [`codec::encode_checkpoint`] of the state.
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

/// Where a command's result goes.
enum Reply {
    /// A thread blocked in [`Store::submit`].
    Blocking(mpsc::SyncSender<Result<(), StoreError>>),
    /// A task awaiting [`Store::submit_async`].
    Async(tokio::sync::oneshot::Sender<Result<(), StoreError>>),
}

impl Reply {
    fn send(self, r: Result<(), StoreError>) {
        // A caller that stopped waiting (a dropped request) needs no answer.
        match self {
            Self::Blocking(tx) => drop(tx.send(r)),
            Self::Async(tx) => drop(tx.send(r)),
        }
    }
}

/// A batch written to the journal whose sync is still to come (fsync durability): await it
/// before applying the batch.
pub(crate) type Unsynced =
    std::pin::Pin<Box<dyn Future<Output = Result<(), StoreError>> + Send + 'static>>;

/// A queued command and where its result goes.
struct Job {
    op: Op,
    reply: Reply,
}

/// Most commands one transaction takes: bounds a group's latency under a flood.
const MAX_GROUP: usize = 1024;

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
pub(crate) struct LoggedBatch {
    n: u64,
    body: Vec<u8>,
    crc: i64,
    /// In the journal (`None`: in `failed_log`, set aside at an earlier start).
    seq: Option<u64>,
}

/// Every session's logged batches, each session's in order.
pub(crate) type SessionLogs = HashMap<SessionId, Vec<LoggedBatch>>;

/// The connection, behind one lock.
struct Db {
    conn: Connection,
    /// The log's bookkeeping, told of what each commit changed.
    journal: Arc<Journal>,
    /// Wakes the housekeeper; `None` once closing.
    chores: Option<mpsc::Sender<Chore>>,
    /// The commit count when a WAL checkpoint was last asked for.
    checkpointed_at: u64,
    /// Largest checkpoint row ([`CHECKPOINT_CHUNK`]; smaller in tests).
    chunk: usize,
}

/// Work for the housekeeping thread.
enum Chore {
    /// Copy the WAL into the database.
    WalCheckpoint,
    /// Delete the journal segments no session needs (once the checkpoints are synced).
    Cut,
}

/// What a committed command changed in the log's bookkeeping.
enum Effect {
    None,
    Created(SessionId, Option<u64>),
    Checkpointed(SessionId, u64),
    Deleted(SessionId),
}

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

/// What the acknowledgement ledger ([`super::acks`]) said at open.
#[derive(Debug)]
pub(crate) enum AcksAtOpen {
    /// None to check against: a data directory from before the ledger, a new one, or the
    /// operator emptied the file to start without the check (`reset`).
    Untracked {
        /// The file was emptied on purpose.
        reset: bool,
    },
    /// Every session's mark; `damaged` slots failed their checksum.
    Marks {
        acks: HashMap<SessionId, Ack>,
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

/// Appends the rows of `sql` (session, n, body, crc) to `out`, by session.
fn read_log(c: &Connection, sql: &str, out: &mut SessionLogs) -> Result<(), Damage> {
    let mut q = c.prepare(sql)?;
    let mut rows = q.query([])?;
    while let Some(r) = rows.next()? {
        let id: Vec<u8> = r.get(0)?;
        let Ok(id) = SessionId::from_slice(&id) else {
            tracing::error!("a log row has a malformed session id; skipped");
            continue;
        };
        out.entry(id).or_default().push(LoggedBatch {
            n: r.get::<_, i64>(1)? as u64,
            body: r.get(2)?,
            crc: r.get(3)?,
            seq: None,
        });
    }
    Ok(())
}

/// What `slot` holds, taken out; a poisoned lock is taken over (closing must not panic).
fn take<T>(slot: &Mutex<Option<T>>) -> Option<T> {
    slot.lock().unwrap_or_else(PoisonError::into_inner).take()
}

/// Covers the owner too when there is one; a row without one sums as before owners existed.
fn session_crc(id: &SessionId, created_at: f64, spec: &[u8], owner: Option<&str>) -> u32 {
    let at = created_at.to_bits().to_le_bytes();
    match owner {
        None => crc(&[id.as_bytes(), &at, spec]),
        Some(o) => crc(&[id.as_bytes(), &at, spec, b"\0owner:", o.as_bytes()]),
    }
}

/// Why a database of another schema is not opened, and for an older one how its sessions are
/// carried forward.
fn other_schema(found: i64) -> String {
    if found > SCHEMA {
        return format!(
            "store schema {found} was written by a newer slamd; this one reads schema {SCHEMA}"
        );
    }
    format!(
        "store schema {found} was written by an older slamd; this one reads schema {SCHEMA} \
         only. To carry the sessions forward, start the slamd that wrote this directory, export \
         each session (GET /v1/sessions/{{id}}/export) and import the documents into a server \
         on a new data directory (POST /v1/sessions/import)"
    )
}

fn open_error(path: &Path, e: impl std::fmt::Display) -> StoreError {
    StoreError::Open {
        path: path.to_path_buf(),
        detail: e.to_string(),
    }
}

impl Store {
    /// Opens (creating if needed) the database in `config.dir` and locks it for this process.
    pub fn open(config: &StoreConfig) -> Result<Self, StoreError> {
        let path = config.dir.join(DB_FILE);
        std::fs::create_dir_all(&config.dir).map_err(|e| open_error(&config.dir, e))?;
        // A lock the OS drops when this process exits, even by SIGKILL: one server per
        // directory. (SQLite's exclusive locking mode would do it too, but then only one
        // connection could use the database, and checkpoints would stall commits.)
        let lock_path = config.dir.join(LOCK_FILE);
        let lock = std::fs::File::options()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&lock_path)
            .map_err(|e| open_error(&lock_path, e))?;
        lock.try_lock().map_err(|e| match e {
            std::fs::TryLockError::WouldBlock => open_error(
                &path,
                "the database is locked: another slamd is using this data directory",
            ),
            std::fs::TryLockError::Error(e) => open_error(&lock_path, e),
        })?;
        let conn = Connection::open(&path).map_err(|e| open_error(&path, e))?;
        let sync = match config.durability {
            Durability::Fsync => "FULL",
            Durability::Os => "NORMAL",
        };
        conn.execute_batch(&format!(
            "PRAGMA journal_mode = WAL;
             PRAGMA synchronous = {sync};
             PRAGMA foreign_keys = ON;
             PRAGMA journal_size_limit = 67108864;
             PRAGMA wal_autocheckpoint = {WAL_AUTOCHECKPOINT};
             PRAGMA cache_size = -65536;"
        ))
        .map_err(|e| open_error(&path, in_use(e)))?;
        let meta = |key: &str| -> Option<i64> {
            conn.query_row("SELECT value FROM meta WHERE key = ?1", [key], |r| r.get(0))
                .ok()
        };
        let found_schema = meta("schema");
        if let Some(found) = found_schema.filter(|v| *v != SCHEMA) {
            return Err(open_error(&path, other_schema(found)));
        }
        let tracked = found_schema.is_some() && meta("acks").is_some();
        Self::schema(&conn).map_err(|e| open_error(&path, in_use(e)))?;
        let journal_dir = config.dir.join(journal::JOURNAL_DIR);
        let journal_id = Self::journal_id(&conn, &journal_dir).map_err(|e| open_error(&path, e))?;
        let acks_found = match acks::read(&journal_dir, journal_id) {
            Err(e) => {
                return Err(open_error(
                    &path,
                    format!(
                        "{e}: restore it, or empty it (`: > {}`) to start without checking \
                         how far each session was acknowledged",
                        journal_dir.join(acks::ACKS_FILE).display()
                    ),
                ))
            }
            Ok(acks::Found::Missing) if tracked => {
                return Err(open_error(
                    &path,
                    format!(
                        "{} is missing: it records how far each session was acknowledged \
                         (restore it, or create it empty to start without that check)",
                        journal_dir.join(acks::ACKS_FILE).display()
                    ),
                ))
            }
            Ok(acks::Found::Missing) => AcksAtOpen::Untracked { reset: false },
            Ok(acks::Found::Reset) => AcksAtOpen::Untracked { reset: true },
            Ok(acks::Found::Marks { acks, damaged }) => AcksAtOpen::Marks { acks, damaged },
        };
        let seed = Self::seed(&conn).map_err(|e| open_error(&path, e))?;
        let counters = Arc::new(StoreCounters::default());
        let fsync = config.durability == Durability::Fsync;
        let opened = Journal::open(
            &journal_dir,
            journal_id,
            fsync,
            config.log_span.max(1),
            &seed,
            counters.clone(),
        )
        .map_err(|e| open_error(&journal_dir, e))?;
        for r in &opened.repaired {
            tracing::warn!(repaired = %r, "the journal's torn tail was cut off");
        }
        for d in &opened.damage {
            tracing::error!(damage = %d, "the journal is damaged; the sessions it held report what they miss");
        }
        let journal = Arc::new(opened.journal);
        // With `os` durability it syncs only the acknowledgement ledger.
        let syncer = {
            let journal = journal.clone();
            Some(
                std::thread::Builder::new()
                    .name("slamd-sync".into())
                    .spawn(move || journal.sync_loop())
                    .map_err(|e| open_error(&path, e))?,
            )
        };
        let side = Connection::open(&path).map_err(|e| open_error(&path, e))?;
        side.execute_batch(&format!(
            "PRAGMA synchronous = {sync}; PRAGMA busy_timeout = 1000;"
        ))
        .map_err(|e| open_error(&path, e))?;
        let (chores, chores_rx) = mpsc::channel();
        let housekeeper = std::thread::Builder::new()
            .name("slamd-housekeeping".into())
            .spawn({
                let (counters, journal) = (counters.clone(), journal.clone());
                move || housekeeping(&chores_rx, &side, &journal, fsync, &counters)
            })
            .map_err(|e| open_error(&path, e))?;
        if journal.can_cut() {
            // Records nobody needs since before the start (sessions deleted, say).
            let _ = chores.send(Chore::Cut);
        }
        let conn = Arc::new(Mutex::new(Some(Db {
            conn,
            journal: journal.clone(),
            chores: Some(chores),
            checkpointed_at: 0,
            chunk: CHECKPOINT_CHUNK,
        })));
        let (tx, rx) = mpsc::channel();
        let writer = std::thread::Builder::new()
            .name("slamd-store".into())
            .spawn({
                let (conn, counters) = (conn.clone(), counters.clone());
                move || write_loop(&rx, &conn, &counters)
            })
            .map_err(|e| open_error(&path, e))?;
        Ok(Self {
            journal,
            recovered: Mutex::new(Some(opened.records)),
            syncer: Mutex::new(syncer),
            conn,
            queue: Mutex::new(Some(tx)),
            writer: Mutex::new(Some(writer)),
            snapshot_every: config.snapshot_every.max(1),
            log_span: config.log_span.max(1),
            path,
            counters,
            housekeeper: Mutex::new(Some(housekeeper)),
            lock: Mutex::new(Some(lock)),
            acks_found: Mutex::new(Some(acks_found)),
            journal_id,
            journal_dir,
            fsync,
        })
    }

    /// The journal's id; for a new database, a new empty journal's.
    fn journal_id(conn: &Connection, dir: &Path) -> Result<u64, String> {
        let e = |e: rusqlite::Error| e.to_string();
        let found: Option<i64> = conn
            .query_row("SELECT value FROM meta WHERE key = 'journal'", [], |r| {
                r.get(0)
            })
            .optional()
            .map_err(e)?;
        match found {
            Some(_) if !dir.is_dir() => {
                return Err(format!(
                    "{} is missing: it holds every session's log (restore it, or move \
                     {DB_FILE} away to start empty)",
                    dir.display()
                ))
            }
            Some(id) => return Ok(id as u64),
            None => {}
        }
        // A database without a journal over a journal that holds something: the database
        // lost what it had (its WAL deleted before it reached the main file, or the file
        // replaced). Making a new journal would delete every session's log.
        let held = journal::scan(dir)
            .map(|s| !s.records.is_empty() || !s.damage.is_empty())
            .unwrap_or(true)
            || acks::exists(dir);
        if held {
            return Err(format!(
                "{DB_FILE} has no journal, but {} holds one: the database lost its \
                 transactions ({DB_FILE}-wal deleted or damaged, or {DB_FILE} replaced?). \
                 Restore them, or move {} away too to start empty",
                dir.display(),
                dir.display()
            ));
        }
        let id = uuid::Uuid::new_v4().as_u64_pair().0;
        journal::write_new(dir, id, std::iter::empty())
            .map_err(|e| format!("{}: {e}", dir.display()))?;
        conn.execute(
            "INSERT INTO meta (key, value) VALUES ('journal', ?1)",
            [id as i64],
        )
        .map_err(e)?;
        Ok(id)
    }

    /// Creates the tables of a new database (its journal still to make), in one transaction.
    fn schema(conn: &Connection) -> rusqlite::Result<()> {
        conn.execute_batch(&format!(
            "BEGIN EXCLUSIVE;
             CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value INTEGER NOT NULL);
             INSERT OR IGNORE INTO meta (key, value) VALUES ('schema', {SCHEMA});
             CREATE TABLE IF NOT EXISTS sessions (
                 id BLOB PRIMARY KEY,
                 created_at REAL NOT NULL,
                 spec BLOB NOT NULL,
                 crc INTEGER NOT NULL,
                 owner TEXT);
             CREATE TABLE IF NOT EXISTS checkpoints {CHECKPOINTS};
             CREATE TABLE IF NOT EXISTS trajectory (
                 session BLOB NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
                 first INTEGER NOT NULL,
                 last INTEGER NOT NULL,
                 body BLOB NOT NULL,
                 crc INTEGER NOT NULL,
                 PRIMARY KEY (session, first));
             CREATE TABLE IF NOT EXISTS failed_log (
                 session BLOB NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
                 n INTEGER NOT NULL,
                 body BLOB NOT NULL,
                 crc INTEGER NOT NULL);
             COMMIT;"
        ))
    }

    /// What the database knows of the sessions, for the journal's bookkeeping: every session
    /// and the two newest checkpoints of each, older first.
    fn seed(conn: &Connection) -> rusqlite::Result<Seed> {
        let mut seed = Seed::default();
        let mut q = conn.prepare(
            "SELECT session, upto FROM checkpoints WHERE part = 0
             ORDER BY session, upto DESC, copy DESC",
        )?;
        let mut rows = q.query([])?;
        let mut newest: HashMap<SessionId, Vec<u64>> = HashMap::new();
        while let Some(r) = rows.next()? {
            let Ok(id) = SessionId::from_slice(&r.get::<_, Vec<u8>>(0)?) else {
                continue;
            };
            let kept = newest.entry(id).or_default();
            if kept.len() < 2 {
                kept.insert(0, r.get::<_, i64>(1)? as u64);
            }
        }
        for (id, uptos) in newest {
            seed.checkpoints.extend(uptos.into_iter().map(|u| (id, u)));
        }
        let mut q = conn.prepare("SELECT id FROM sessions")?;
        let mut rows = q.query([])?;
        while let Some(r) = rows.next()? {
            if let Ok(id) = SessionId::from_slice(&r.get::<_, Vec<u8>>(0)?) {
                seed.sessions.push(id);
            }
        }
        Ok(seed)
    }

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
    pub(crate) fn set_aside(&self, id: &SessionId, log: &[LoggedBatch]) -> Result<(), String> {
        let mut guard = self.conn.lock().unwrap_or_else(PoisonError::into_inner);
        let db = guard.as_mut().ok_or("the store is closed")?;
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
                e.to_string()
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

    /// Records in the journal now.
    pub fn log_records(&self) -> u64 {
        self.journal.records()
    }

    /// Whether batches are acknowledged only once synced ([`Durability::Fsync`]).
    pub fn is_fsync(&self) -> bool {
        self.fsync
    }

    /// What the acknowledgement ledger said at open (the first call gets it).
    pub(crate) fn acks_at_open(&self) -> AcksAtOpen {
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
    pub(crate) fn install_acks(
        &self,
        acks: impl IntoIterator<Item = (SessionId, Ack)>,
    ) -> Result<(), String> {
        let file = AckFile::create(&self.journal_dir, self.journal_id, acks)
            .map_err(|e| format!("{}: {e}", self.journal_dir.display()))?;
        self.journal.install_acks(file);
        self.with_reader(|c| {
            c.execute(
                "INSERT OR REPLACE INTO meta (key, value) VALUES ('acks', 1)",
                [],
            )
            .map(drop)
            .map_err(Damage::from)
        })
        .map_err(|e| e.to_string())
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

    /// Every session row, oldest first. An unreadable `sessions` table is an error for the
    /// whole store; a row that fails its checksum or does not decode is returned as such.
    pub(crate) fn sessions(&self) -> Result<Vec<StoredSession>, StoreError> {
        self.with_reader(|c| {
            let mut q = c.prepare(
                "SELECT id, created_at, spec, crc, owner FROM sessions ORDER BY created_at, id",
            )?;
            let rows = q.query_map([], |r| {
                Ok((
                    r.get::<_, Vec<u8>>(0)?,
                    r.get::<_, f64>(1)?,
                    r.get::<_, Vec<u8>>(2)?,
                    r.get::<_, i64>(3)?,
                    r.get::<_, Option<String>>(4)?,
                ))
            })?;
            let mut out = Vec::new();
            for row in rows {
                let (id, created_at, spec, sum, owner) = row?;
                let Ok(id) = SessionId::from_slice(&id) else {
                    tracing::error!("a session row has a malformed id; skipped");
                    continue;
                };
                let spec = if session_crc(&id, created_at, &spec, owner.as_deref()) as i64 != sum {
                    Err(Damage::SpecChecksum)
                } else {
                    codec::decode_spec(&spec).map_err(Damage::SpecUndecodable)
                };
                out.push(StoredSession {
                    id,
                    created_at,
                    spec,
                    owner,
                });
            }
            Ok(out)
        })
        .map_err(|e| open_error(&self.path, e))
    }

    /// A session's checkpoints, newest first: `(upto, checkpoint or why it is unusable)`.
    pub(crate) fn checkpoints(&self, id: &SessionId) -> Result<Vec<StoredCheckpoint>, Damage> {
        Ok(self
            .checkpoint_bodies(id)?
            .into_iter()
            .map(|(upto, body)| {
                let c = body.and_then(|body| {
                    codec::decode_checkpoint(&body)
                        .map_err(|error| Damage::CheckpointUndecodable { upto, error })
                });
                (upto, c)
            })
            .collect())
    }

    /// A session's checkpoints as stored, newest first, each put together from its parts:
    /// `(upto, its bytes or why they are unusable)`.
    fn checkpoint_bodies(&self, id: &SessionId) -> Result<Vec<StoredBody>, Damage> {
        self.with_reader(|c| {
            let mut q = c.prepare(
                "SELECT upto, copy, part, parts, body, crc FROM checkpoints WHERE session = ?1
                     ORDER BY upto DESC, copy DESC, part",
            )?;
            let mut rows = q.query([id.as_bytes().as_slice()])?;
            let mut out = Vec::new();
            let mut acc: Option<Assembly> = None;
            while let Some(r) = rows.next()? {
                let get = |i| r.get::<_, i64>(i);
                let (upto, copy, part, parts) = (get(0)? as u64, get(1)?, get(2)?, get(3)?);
                let body: Vec<u8> = r.get(4)?;
                let sum = get(5)?;
                if acc
                    .as_ref()
                    .is_some_and(|a| (a.upto, a.copy) != (upto, copy))
                {
                    out.extend(acc.take().map(Assembly::finish));
                }
                let a = acc.get_or_insert_with(|| Assembly {
                    upto,
                    copy,
                    parts,
                    seen: 0,
                    bytes: Ok(Vec::new()),
                });
                a.add(id, part, parts, &body, sum);
            }
            out.extend(acc.map(Assembly::finish));
            Ok(out)
        })
    }

    /// A session's stored trajectory points, oldest first.
    pub(crate) fn trajectory(&self, id: &SessionId) -> Result<Vec<TrajectoryPoint>, Damage> {
        self.with_reader(|c| {
            let mut q = c.prepare(
                "SELECT first, body, crc FROM trajectory WHERE session = ?1 ORDER BY first",
            )?;
            let mut rows = q.query([id.as_bytes().as_slice()])?;
            let mut points: Vec<TrajectoryPoint> = Vec::new();
            while let Some(r) = rows.next()? {
                let first = r.get::<_, i64>(0)? as u64;
                let body: Vec<u8> = r.get(1)?;
                let sum: i64 = r.get(2)?;
                if batch_crc(id, first, &body) as i64 != sum {
                    return Err(Damage::TrajectoryChecksum(first));
                }
                let seg = codec::decode_points(&body)
                    .map_err(|error| Damage::TrajectoryUndecodable { first, error })?;
                let after = points.last().map(|p| p.index);
                if seg.first().map(|p| p.index) != Some(first)
                    || seg.windows(2).any(|w| w[0].index >= w[1].index)
                    || after.is_some_and(|a| a >= first)
                {
                    return Err(Damage::TrajectoryOutOfOrder(first));
                }
                points.extend(seg);
            }
            Ok(points)
        })
    }

    /// The whole log, read once in order and split by session (for recovery): the rows set
    /// aside for sessions that failed to recover before (see [`Store::set_aside`]), then the
    /// journal as it was read at open (which only the first call gets).
    pub(crate) fn logs(&self) -> Result<SessionLogs, Damage> {
        let mut out = self.with_reader(|c| {
            let mut out = SessionLogs::new();
            read_log(
                c,
                "SELECT session, n, body, crc FROM failed_log ORDER BY rowid",
                &mut out,
            )?;
            Ok(out)
        })?;
        let records = take(&self.recovered).unwrap_or_default();
        // A session with rows set aside failed before: its journal records (until their
        // segment goes) are the copies in `failed_log`, and it has written nothing since.
        let set_aside: std::collections::HashSet<SessionId> = out.keys().copied().collect();
        for r in records {
            if set_aside.contains(&r.session) {
                continue;
            }
            out.entry(r.session).or_default().push(LoggedBatch {
                n: r.n,
                body: r.body,
                crc: i64::from(r.body_crc),
                seq: Some(r.seq),
            });
        }
        Ok(out)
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

    /// Feeds a session's logged batches (from [`Store::logs`]) after `after` to `f` in order,
    /// checking each one's checksum and that they follow without a gap. Returns the last.
    pub(crate) fn replay(
        id: &SessionId,
        log: &[LoggedBatch],
        after: u64,
        mut f: impl FnMut(u64, Vec<StepInput>, bool) -> Result<(), String>,
    ) -> Result<u64, Damage> {
        let mut last = after;
        for b in log.iter().filter(|b| b.n > after) {
            let n = b.n;
            if n != last + 1 {
                return Err(if n <= last {
                    Damage::BatchTwice(n)
                } else {
                    Damage::BatchesMissing { last, next: n }
                });
            }
            if batch_crc(id, n, &b.body) as i64 != b.crc {
                return Err(Damage::BatchChecksum(n));
            }
            let (steps, flush) = codec::decode_batch(&b.body)
                .map_err(|error| Damage::BatchUndecodable { n, error })?;
            f(n, steps, flush).map_err(|error| Damage::BatchUnreplayable { n, error })?;
            last = n;
        }
        Ok(last)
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

/// The writer thread: takes every queued command, commits them in one transaction, answers
/// each; ends when the queue's sender is dropped and nothing is left.
fn write_loop(rx: &mpsc::Receiver<Job>, conn: &Mutex<Option<Db>>, counters: &StoreCounters) {
    while let Ok(first) = rx.recv() {
        let mut jobs = vec![first];
        while jobs.len() < MAX_GROUP {
            match rx.try_recv() {
                Ok(job) => jobs.push(job),
                Err(_) => break,
            }
        }
        let (ops, replies): (Vec<Op>, Vec<Reply>) =
            jobs.into_iter().map(|j| (j.op, j.reply)).unzip();
        let results = commit(conn, counters, &ops);
        for (reply, r) in replies.into_iter().zip(results) {
            reply.send(r);
        }
    }
}

/// The housekeeping thread: WAL checkpoints on its own connection (PASSIVE: it waits for
/// nobody, and commits go on meanwhile), and journal truncation. With `os` durability a cut
/// follows a WAL checkpoint, whose sync makes the checkpoints that replace the cut records
/// durable first; with fsync they are already. Ends when the queue's sender is dropped.
fn housekeeping(
    rx: &mpsc::Receiver<Chore>,
    conn: &Connection,
    journal: &Journal,
    fsync: bool,
    counters: &StoreCounters,
) {
    while let Ok(first) = rx.recv() {
        let (mut wal, mut cut) = (false, false);
        for chore in std::iter::once(first).chain(rx.try_iter()) {
            match chore {
                Chore::WalCheckpoint => wal = true,
                Chore::Cut => cut = true,
            }
        }
        let mut synced = fsync;
        if wal || (cut && !fsync) {
            match conn.query_row("PRAGMA wal_checkpoint(PASSIVE)", [], |_| Ok(())) {
                Ok(()) => {
                    counters.wal_checkpoints.fetch_add(1, Ordering::Relaxed);
                    synced = true;
                }
                Err(e) => tracing::warn!(error = %e, "WAL checkpoint failed; the WAL stays longer"),
            }
        }
        if cut && synced {
            match journal.cut(u64::MAX) {
                Ok(records) => {
                    counters.log_truncated.fetch_add(records, Ordering::Relaxed);
                }
                Err(e) => {
                    tracing::warn!(error = %e, "a journal segment could not be deleted; it is kept")
                }
            }
        }
    }
}

/// Commits `ops` in one transaction; if it fails, each one alone. One result per op.
fn commit(
    conn: &Mutex<Option<Db>>,
    counters: &StoreCounters,
    ops: &[Op],
) -> Vec<Result<(), StoreError>> {
    let mut guard = conn.lock().unwrap_or_else(PoisonError::into_inner);
    let Some(db) = guard.as_mut() else {
        return ops
            .iter()
            .map(|_| Err(unavailable("the store is closed")))
            .collect();
    };
    let all: Vec<&Op> = ops.iter().collect();
    let results = match transaction(db, &all) {
        Ok(()) => {
            counters.commits.fetch_add(1, Ordering::Relaxed);
            ops.iter().map(|_| Ok(())).collect()
        }
        Err(e) if ops.len() == 1 => vec![Err(e)],
        Err(_) => ops
            .iter()
            .map(|op| {
                let r = transaction(db, &[op]);
                if r.is_ok() {
                    counters.commits.fetch_add(1, Ordering::Relaxed);
                }
                r
            })
            .collect(),
    };
    if let Some(chores) = &db.chores {
        let frees = |op: &Op| matches!(op, Op::Checkpoint { .. } | Op::Delete { .. });
        if ops.iter().any(frees) && db.journal.can_cut() {
            let _ = chores.send(Chore::Cut);
        }
        let commits = counters.commits.load(Ordering::Relaxed);
        if commits / WAL_CHECKPOINT_EVERY != db.checkpointed_at / WAL_CHECKPOINT_EVERY {
            db.checkpointed_at = commits;
            let _ = chores.send(Chore::WalCheckpoint);
        }
    }
    for r in &results {
        match r {
            Ok(()) => counters.commands.fetch_add(1, Ordering::Relaxed),
            Err(e) => {
                tracing::error!(error = %e, "storage write failed");
                counters.failures.fetch_add(1, Ordering::Relaxed)
            }
        };
    }
    results
}

fn in_use(e: rusqlite::Error) -> String {
    match e.sqlite_error_code() {
        Some(rusqlite::ErrorCode::DatabaseBusy | rusqlite::ErrorCode::DatabaseLocked) => {
            "the database is locked: another slamd is using this data directory".into()
        }
        _ => e.to_string(),
    }
}

/// One transaction over `ops`; the log's bookkeeping follows only once it is committed.
/// BEGIN and COMMIT are cached statements: rusqlite's `Transaction` parses them anew every
/// time, which showed in profiles of small batches.
///
/// A deletion is marked in the acknowledgement ledger (its tombstone, durable with fsync)
/// before its rows go, so a deletion SQLite loses (its WAL gone) is still done at the next
/// start; a transaction that fails puts the old marks back.
fn transaction(db: &mut Db, ops: &[&Op]) -> Result<(), StoreError> {
    let tombstoned: Vec<(SessionId, Option<Ack>)> = ops
        .iter()
        .filter_map(|op| match op {
            Op::Delete { id } => Some(*id),
            _ => None,
        })
        .map(|id| (id, db.journal.tombstone(id)))
        .collect();
    let mut effects = Vec::with_capacity(ops.len());
    let chunk = db.chunk;
    let mut run = |c: &Connection| -> rusqlite::Result<()> {
        c.prepare_cached("BEGIN")?.execute([])?;
        for op in ops {
            effects.push(exec(c, op, chunk)?);
        }
        c.prepare_cached("COMMIT")?.execute([])?;
        Ok(())
    };
    let conn = &db.conn;
    run(conn).map_err(|e| {
        if !conn.is_autocommit() {
            // Some errors (SQLITE_FULL, I/O) roll back by themselves; others leave it open.
            let _ = conn.execute_batch("ROLLBACK");
        }
        for (id, prev) in &tombstoned {
            db.journal.restore_ack(*id, *prev);
        }
        unavailable(e)
    })?;
    let mut created = false;
    for effect in effects {
        match effect {
            Effect::None => {}
            Effect::Created(id, upto) => {
                db.journal.created(id, upto);
                created = true;
            }
            Effect::Checkpointed(id, upto) => db.journal.checkpointed(id, upto),
            Effect::Deleted(id) => db.journal.forget(&id),
        }
    }
    if created {
        db.journal.creations_done();
    }
    Ok(())
}

fn exec(c: &Connection, op: &Op, chunk: usize) -> rusqlite::Result<Effect> {
    match op {
        Op::Create {
            id,
            created_at,
            spec,
            owner,
            checkpoint,
        } => {
            c.prepare_cached(
                "INSERT INTO sessions (id, created_at, spec, crc, owner) VALUES (?1, ?2, ?3, ?4, ?5)",
            )?
            .execute(params![
                id.as_bytes().as_slice(),
                created_at,
                spec,
                session_crc(id, *created_at, spec, owner.as_deref()) as i64,
                owner
            ])?;
            if let Some(record) = checkpoint {
                put_checkpoint(c, id, record, chunk)?;
            }
            Ok(Effect::Created(*id, checkpoint.as_ref().map(|r| r.upto)))
        }
        Op::Checkpoint { id, record } => {
            put_checkpoint(c, id, record, chunk)?;
            // Keep the two newest (a repeated state counts twice: see `copy`).
            c.prepare_cached(
                "DELETE FROM checkpoints WHERE session = ?1 AND (upto, copy) NOT IN (
                     SELECT upto, copy FROM checkpoints WHERE session = ?1 AND part = 0
                     ORDER BY upto DESC, copy DESC LIMIT 2)",
            )?
            .execute([id.as_bytes().as_slice()])?;
            Ok(Effect::Checkpointed(*id, record.upto))
        }
        Op::Delete { id } => {
            c.prepare_cached("DELETE FROM sessions WHERE id = ?1")?
                .execute([id.as_bytes().as_slice()])?;
            Ok(Effect::Deleted(*id))
        }
        Op::LimitPages(pages) => {
            let current: i64 = c.query_row("PRAGMA page_count", [], |r| r.get(0))?;
            let cap = match pages {
                None => i64::from(u32::MAX - 1),
                Some(0) => current,
                Some(p) => *p as i64,
            };
            c.query_row(&format!("PRAGMA max_page_count = {cap}"), [], |_| Ok(()))
                .optional()?;
            Ok(Effect::None)
        }
    }
}

/// The checksum of part `part` of the checkpoint after batch `upto`: part 0 sums as a whole
/// checkpoint did before chunks.
fn chunk_crc(id: &SessionId, upto: u64, part: u64, chunk: &[u8]) -> u32 {
    if part == 0 {
        batch_crc(id, upto, chunk)
    } else {
        crc(&[
            id.as_bytes(),
            &upto.to_le_bytes(),
            &part.to_le_bytes(),
            chunk,
        ])
    }
}

/// `body` in rows of at most `chunk` bytes (one row if it is empty).
fn chunks(body: &[u8], chunk: usize) -> Vec<&[u8]> {
    if body.is_empty() {
        return vec![body];
    }
    body.chunks(chunk.max(1)).collect()
}

fn put_checkpoint(
    c: &Connection,
    id: &SessionId,
    r: &CheckpointRecord,
    chunk: usize,
) -> rusqlite::Result<()> {
    let key = id.as_bytes().as_slice();
    // A second checkpoint of the same state is a second copy of it.
    let copy: i64 = c
        .prepare_cached(
            "SELECT COALESCE(MAX(copy) + 1, 0) FROM checkpoints WHERE session = ?1 AND upto = ?2",
        )?
        .query_row(params![key, r.upto as i64], |row| row.get(0))?;
    let parts = chunks(&r.body, chunk);
    let mut insert = c.prepare_cached(
        "INSERT INTO checkpoints (session, upto, copy, part, parts, body, crc)
         VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)",
    )?;
    for (part, bytes) in parts.iter().enumerate() {
        insert.execute(params![
            key,
            r.upto as i64,
            copy,
            part as i64,
            parts.len() as i64,
            bytes,
            chunk_crc(id, r.upto, part as u64, bytes) as i64
        ])?;
    }
    if let Some((first, last, body)) = &r.segment {
        // Segments start where a checkpoint ended. One reaching this far was written after a
        // checkpoint that recovery could not use, and is replaced by this one.
        c.prepare_cached("DELETE FROM trajectory WHERE session = ?1 AND last >= ?2")?
            .execute(params![key, *first as i64])?;
        c.prepare_cached(
            "INSERT INTO trajectory (session, first, last, body, crc)
             VALUES (?1, ?2, ?3, ?4, ?5)",
        )?
        .execute(params![
            key,
            *first as i64,
            *last as i64,
            body,
            batch_crc(id, *first, body) as i64
        ])?;
    }
    c.prepare_cached("DELETE FROM trajectory WHERE session = ?1 AND last < ?2")?
        .execute(params![key, r.keep_from as i64])?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tempdir(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("slamd-store-{tag}-{}", uuid::Uuid::new_v4()));
        std::fs::create_dir_all(&d).expect("mkdir");
        d
    }

    /// A store with one session row `id` (no spec: only the checkpoint rows matter here).
    fn store_with_session(dir: &Path, id: SessionId) -> Store {
        let mut config = StoreConfig::new(dir);
        config.durability = Durability::Os;
        let store = Store::open(&config).expect("open");
        store
            .submit(Op::Create {
                id,
                created_at: 0.0,
                spec: Vec::new(),
                owner: None,
                checkpoint: None,
            })
            .expect("create");
        store
    }

    fn record(upto: u64, body: Vec<u8>) -> CheckpointRecord {
        CheckpointRecord {
            upto,
            body,
            segment: None,
            keep_from: 0,
        }
    }

    fn pattern(len: usize, seed: u8) -> Vec<u8> {
        (0..len)
            .map(|i| (i as u8).wrapping_mul(31).wrapping_add(seed))
            .collect()
    }

    fn rows(store: &Store, id: &SessionId, upto: u64) -> i64 {
        store
            .with_reader(|c| {
                c.query_row(
                    "SELECT COUNT(*) FROM checkpoints WHERE session = ?1 AND upto = ?2",
                    params![id.as_bytes().as_slice(), upto as i64],
                    |r| r.get(0),
                )
                .map_err(Damage::from)
            })
            .expect("count")
    }

    /// Checkpoints of every size around the chunk boundary are stored in
    /// `ceil(len / chunk)` rows (one if empty) and put back together byte for byte; a damaged,
    /// missing or extra part makes that checkpoint unusable, never a wrong one.
    #[test]
    fn checkpoints_are_stored_in_chunks_and_put_back_together() {
        let dir = tempdir("chunks");
        let id = SessionId::new_v4();
        let store = store_with_session(&dir, id);
        store.set_checkpoint_chunk(100);
        for (upto, len) in [
            (1, 0),
            (2, 1),
            (3, 99),
            (4, 100),
            (5, 101),
            (6, 200),
            (7, 1007),
        ] {
            let body = pattern(len, upto as u8);
            store
                .checkpoint(id, record(upto, body.clone()))
                .expect("checkpoint");
            assert_eq!(rows(&store, &id, upto), len.div_ceil(100).max(1) as i64);
            let got = store.checkpoint_bodies(&id).expect("read");
            // The two newest are kept.
            assert!(got.len() <= 2, "{}", got.len());
            assert_eq!(got[0].0, upto);
            assert_eq!(got[0].1.as_ref().expect("whole"), &body, "{len} bytes");
        }
        let damage = |sql: &str| {
            store
                .with_reader(|c| c.execute(sql, []).map(drop).map_err(Damage::from))
                .expect("damage")
        };
        damage("UPDATE checkpoints SET body = zeroblob(length(body)) WHERE upto = 7 AND part = 4");
        let got = store.checkpoint_bodies(&id).expect("read");
        assert_eq!(
            got[0].1.as_ref().expect_err("damaged"),
            &Damage::CheckpointChecksum {
                upto: 7,
                part: Some(4)
            }
        );
        assert_eq!(got[1].1.as_ref().expect("older one").len(), 200);
        damage("DELETE FROM checkpoints WHERE upto = 6 AND part = 1");
        let got = store.checkpoint_bodies(&id).expect("read");
        assert_eq!(
            got[1].1.as_ref().expect_err("incomplete"),
            &Damage::CheckpointIncomplete {
                upto: 6,
                seen: 1,
                parts: 2
            },
        );
        store.close();
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// A data directory of an older schema is refused, with the way to carry it forward;
    /// one of a newer schema is refused too.
    #[test]
    fn other_schemas_are_refused_with_the_way_forward() {
        for (found, says) in [(4, "POST /v1/sessions/import"), (6, "newer slamd")] {
            let dir = tempdir(&format!("schema{found}"));
            let store = store_with_session(&dir, SessionId::new_v4());
            store.close();
            drop(store);
            let conn = Connection::open(dir.join(DB_FILE)).expect("db");
            conn.execute("UPDATE meta SET value = ?1 WHERE key = 'schema'", [found])
                .expect("set the schema");
            drop(conn);
            let Err(StoreError::Open { detail, .. }) = Store::open(&StoreConfig::new(&dir)) else {
                panic!("schema {found} opened");
            };
            assert!(detail.contains(says), "{detail}");
            let _ = std::fs::remove_dir_all(&dir);
        }
    }

    /// A checkpoint larger than SQLite's BLOB limit (1,000,000,000 bytes: a session near the
    /// 10,000-landmark cap has a 1.6 GB covariance triangle) is stored and read back whole.
    /// Needs about 3 GB of memory and 1 GB of disk for a minute: run with `--ignored`.
    #[test]
    #[ignore = "1 GB checkpoint: run with --ignored"]
    fn a_checkpoint_past_the_blob_limit_round_trips() {
        let dir = tempdir("big");
        let id = SessionId::new_v4();
        let store = store_with_session(&dir, id);
        let len = 1_000_000_000 + 4096 + 7;
        let body = pattern(len, 3);
        let sum = crc(&[&body]);
        store
            .checkpoint(id, record(1, body))
            .expect("a checkpoint past the BLOB limit");
        assert_eq!(rows(&store, &id, 1), len.div_ceil(CHECKPOINT_CHUNK) as i64);
        let got = store.checkpoint_bodies(&id).expect("read");
        let back = got[0].1.as_ref().expect("whole");
        assert_eq!((back.len(), crc(&[back])), (len, sum));
        store.close();
        let _ = std::fs::remove_dir_all(&dir);
    }
}
