//! Durable sessions: one SQLite database under `--data-dir`, an input log per session, periodic
//! checkpoints, and the group commit every change goes through.
//!
//! # What is stored
//!
//! `slamd.db` (WAL mode, schema 2) holds these tables:
//!
//! - `sessions(id, created_at, spec, crc, owner)`: what each session was created from, and
//!   who it belongs to (`owner` is NULL for sessions made without tokens, and in databases
//!   written before owners existed: the column is added when such a database is opened).
//! - `log(seq, session, n, body, crc)`: the input log of every session, in the order the
//!   batches were accepted. Row `seq` is batch `n` (the `n`-th batch its session accepted),
//!   encoded exactly as validated (seq, stamp, control, sightings; see [`super::codec`]). The
//!   filter is deterministic, so the inputs *are* the state.
//! - `checkpoints(session, upto, copy, body, crc)`: the full session state after batch `upto`
//!   (mean, covariance, landmark registry, provisional features, counters, last seq) but for
//!   its trajectory, which would make every checkpoint as large as the robot's whole history
//!   (`copy` numbers repeated checkpoints of one state, see *Truncating the log*):
//! - `trajectory(session, first, last, body, crc)`: trajectory points in segments, each written
//!   once, with the checkpoint that follows them; segments older than the session's kept
//!   trajectory are deleted.
//!
//! Every payload carries a CRC-32 over the session id, its position and its bytes, so a flipped
//! bit, a record moved to another session or a half-written row is detected at start; SQLite's
//! own WAL checksums already discard a torn final transaction after a crash.
//!
//! # Why one database
//!
//! Group commit: concurrent batches of different sessions land in one transaction and share
//! one WAL sync, which a file per session cannot do (one sync per file). A lock on
//! `slamd.lock`, taken before the database is opened and dropped by the OS when the process
//! exits (even by SIGKILL), keeps a second server off the data directory. Isolation between sessions is by record, not by file: each session is recovered
//! on its own, and a session whose records fail their checksums, do not decode or do not
//! replay is reported as *failed* while every other session loads. (Damage to SQLite's own
//! structures that makes the `sessions` table unreadable stops the start with a clear error:
//! serving an empty server over a broken data directory would look like data loss.)
//!
//! # The write path
//!
//! `validate → log durably → apply in memory → respond`. A batch is checked against the
//! session's state, appended to the log, and only after the commit returns is it applied to
//! the filter; if the write fails (disk full, I/O error) the caller gets
//! [`StoreError::Unavailable`] (HTTP 503 `storage_unavailable`) and the filter never saw the
//! batch, so memory and disk agree.
//!
//! Group commit runs on one writer thread, as in database engines: callers queue their
//! command and wait for its result; the writer takes everything queued, commits it in one
//! transaction (one WAL sync) and answers each caller. Under load every sync is shared by
//! everyone who arrived while the previous one ran, and a busy writer needs no wake-up. Async
//! callers (the batch path of small sessions) await the answer without occupying a thread;
//! blocking callers wait on a channel. If a group's transaction fails, its commands are retried
//! one by one so that a single bad command cannot fail its neighbours.
//!
//! With [`Durability::Os`] a small session's batch is committed on the request's own worker
//! instead ([`Store::try_append_now`]) when the database is free, or after a spin of a few
//! microseconds while another worker commits: a commit without fsync is a write to the OS of
//! one 1 KiB page, cheaper than the two thread hand-offs through the writer, which measured
//! as most of what `os` durability cost. A busy database (the writer holding it) is not
//! waited for: the batch goes through the writer. WAL checkpoints run on a thread and a
//! connection of their own, so no commit waits for their syncs.
//!
//! # Durability
//!
//! - [`Durability::Fsync`] (`PRAGMA synchronous=FULL`): the WAL is fsynced before every
//!   acknowledgement. Survives a crash of the process, of the OS, and power loss.
//! - [`Durability::Os`] (`synchronous=NORMAL` in WAL mode): a commit is written to the OS but
//!   not fsynced (SQLite syncs at its checkpoints). Survives a crash of the process (SIGKILL,
//!   OOM): nothing acknowledged is lost. After power loss or a kernel crash the newest
//!   transactions may be missing, but the database is consistent: every session is at a
//!   batch boundary of its acknowledged history.
//!
//! # Why one log for every session
//!
//! The log is keyed by a global sequence number, not by `(session, n)`: a commit then appends
//! to the last page of one B-tree, however many sessions its batches come from. Keyed by
//! session (schema 1), every batch of a group landed on its own session's index page and a
//! commit wrote about one WAL page per batch on top of the table's own; the WAL writes and
//! their checksums were most of what `os` durability cost.
//!
//! # Checkpoints and recovery
//!
//! Every `snapshot_every` batches, and for every session on graceful shutdown, the session
//! state is written as a checkpoint. The two newest checkpoints are kept, so a checkpoint that
//! turns out corrupt still leaves an older one plus the log after it. On start the log is read
//! once, in order, and each session is rebuilt from its newest readable checkpoint (or its
//! spec) and its batches after it; they must follow without gaps. Replaying a validated input
//! through the same code path gives a state bit-identical to the one before the restart.
//!
//! # Truncating the log
//!
//! A session needs the log rows after the older of its two newest checkpoints (all of its
//! rows while it has fewer than two). The writer keeps, per session, the first row it still
//! needs; the log is cut below the smallest of those, a range delete at the front of the
//! B-tree. A session that stops posting would hold that cut back for ever, so once the log
//! reaches [`StoreConfig::log_span`] rows past a session's first needed row, the session is
//! asked to checkpoint (see [`Store::laggards`]); a session with nothing new since its last
//! checkpoint writes the same state again as a second `copy`, after which it needs no row.
//!
//! Deleting a session deletes its rows (foreign keys cascade); the space is reused by SQLite.

use std::collections::HashMap;
use std::future::Future;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex, PoisonError};
use std::thread::JoinHandle;

use rusqlite::{params, Connection, OptionalExtension};

use super::codec::{self, DecodeError};
use super::registry::SessionId;
use super::session::{Checkpoint, StepInput, TrajectoryPoint};
use super::spec::{Fleet, SessionSpec};

/// One stored checkpoint: the batch count it covers, and the checkpoint or why it is unusable.
pub(crate) type StoredCheckpoint = (u64, Result<Checkpoint, String>);

/// Default checkpoint interval in batches.
pub const DEFAULT_SNAPSHOT_EVERY: u64 = 1000;
/// Name of the database file in the data directory.
pub const DB_FILE: &str = "slamd.db";
/// Schema version this build writes and reads (version 1 is upgraded when opened).
const SCHEMA: i64 = 2;
/// Commits between two WAL checkpoints. A thread of its own runs them on its own connection,
/// so that no commit waits for one (a checkpoint syncs, with `os` durability too).
const WAL_CHECKPOINT_EVERY: u64 = 4096;
/// How long an inline append waits for a busy database before handing the batch to the
/// writer instead.
const INLINE_SPIN: std::time::Duration = std::time::Duration::from_micros(40);
/// SQLite's own checkpoint in the committing connection, in WAL pages: only a backstop for
/// the checkpointer.
const WAL_AUTOCHECKPOINT: u64 = 65536;
/// The columns of schema 2's `checkpoints` table (created new, or from schema 1's).
const CHECKPOINTS_V2: &str = "(
    session BLOB NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    upto INTEGER NOT NULL,
    copy INTEGER NOT NULL,
    body BLOB NOT NULL,
    crc INTEGER NOT NULL,
    PRIMARY KEY (session, upto, copy))";
/// The columns of schema 2's `log` table.
const LOG_V2: &str = "(
    seq INTEGER PRIMARY KEY,
    session BLOB NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    n INTEGER NOT NULL,
    body BLOB NOT NULL,
    crc INTEGER NOT NULL)";
/// The file whose lock keeps a second server off the data directory.
pub const LOCK_FILE: &str = "slamd.lock";
/// Default [`StoreConfig::log_span`].
pub const DEFAULT_LOG_SPAN: u64 = 1 << 16;
/// The log is cut once this many rows at its front are no longer needed (or 1/64 of the
/// log span, if less).
const TRUNCATE_EVERY: u64 = 1024;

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
    /// Log rows past a session's first needed row after which it is asked to checkpoint
    /// (at least 1): bounds the log when sessions go quiet.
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
    /// Batch `n` of a session.
    Append {
        id: SessionId,
        n: u64,
        body: Vec<u8>,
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
pub(crate) struct CheckpointRecord {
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

/// A command that could not be committed on the caller's thread, for [`Store::submit_op`].
pub(crate) struct PendingOp(Box<Op>);

/// A queued command and where its result goes.
struct Job {
    op: Op,
    reply: Reply,
}

/// Most commands one transaction takes: bounds a group's latency under a flood.
const MAX_GROUP: usize = 1024;

/// A session row as read at start.
#[derive(Debug)]
pub(crate) struct StoredSession {
    /// Its id.
    pub id: SessionId,
    /// Creation time [s since the epoch].
    pub created_at: f64,
    /// Its spec and fleet, or why they cannot be read.
    pub spec: Result<(SessionSpec, Fleet), String>,
    /// Who it belongs to.
    pub owner: Option<String>,
}

/// One logged batch as read at start.
#[derive(Debug)]
pub(crate) struct LoggedBatch {
    n: u64,
    body: Vec<u8>,
    crc: i64,
}

/// Every session's logged batches, each session's in order.
pub(crate) type SessionLogs = HashMap<SessionId, Vec<LoggedBatch>>;

/// Where each session stands in the log: what the writer needs to cut it.
#[derive(Debug, Default, Clone)]
struct Marks {
    /// The session's first row in the log.
    first: Option<i64>,
    /// Its two newest checkpoints, older first: `(upto, its first row after the checkpoint)`.
    checkpoints: Vec<(u64, Option<i64>)>,
    /// The last batch logged.
    last_n: u64,
}

impl Marks {
    /// The first row the session still needs; `None`: none of the rows now in the log.
    fn need_from(&self) -> Option<i64> {
        match self.checkpoints.as_slice() {
            [(_, after), _] => *after,
            _ => self.first,
        }
    }

    fn appended(&mut self, n: u64, seq: i64) {
        self.first.get_or_insert(seq);
        for (upto, after) in &mut self.checkpoints {
            if n > *upto && after.is_none() {
                *after = Some(seq);
            }
        }
        self.last_n = self.last_n.max(n);
    }

    fn checkpointed(&mut self, upto: u64) {
        let after = if upto >= self.last_n {
            None
        } else {
            // Batches after `upto` were logged first (not the way sessions write, but safe):
            // a lower bound of the first of them.
            self.checkpoints
                .iter()
                .rev()
                .find(|(u, _)| *u <= upto)
                .and_then(|c| c.1)
                .or(self.first)
        };
        self.checkpoints.push((upto, after));
        if self.checkpoints.len() > 2 {
            self.checkpoints.remove(0);
        }
    }
}

/// The log's bookkeeping, owned by whoever holds the connection.
#[derive(Debug, Default)]
struct LogMarks {
    /// The next row's `seq`.
    next_seq: i64,
    /// Rows below this are gone.
    floor: i64,
    /// Per session.
    sessions: HashMap<SessionId, Marks>,
}

impl LogMarks {
    /// The first row any session needs (`next_seq` if none needs one).
    fn low_water(&self) -> i64 {
        self.sessions
            .values()
            .filter_map(Marks::need_from)
            .min()
            .unwrap_or(self.next_seq)
    }
}

/// The connection and the log's bookkeeping, behind one lock.
struct Db {
    conn: Connection,
    marks: LogMarks,
    /// Wakes the checkpointer; `None` once closing.
    wal: Option<mpsc::SyncSender<()>>,
    /// The commit count when the checkpointer was last woken.
    checkpointed_at: u64,
}

/// What a committed command changed in the log's bookkeeping.
enum Effect {
    None,
    Created(SessionId, Option<u64>),
    Appended(SessionId, u64, i64),
    Checkpointed(SessionId, u64),
    Deleted(SessionId),
}

/// What the store has done, for metrics and for checking that commits are shared.
#[derive(Debug, Default)]
pub struct StoreCounters {
    /// Transactions committed (each one WAL sync with [`Durability::Fsync`]).
    pub commits: AtomicU64,
    /// Commands committed (batches, checkpoints, creations, deletions).
    pub commands: AtomicU64,
    /// Commands that failed.
    pub failures: AtomicU64,
    /// Log rows deleted because no session needs them any more.
    pub log_truncated: AtomicU64,
    /// Appends committed on the caller's thread ([`Store::try_append_now`]).
    pub inline_commits: AtomicU64,
    /// WAL checkpoints run by the writer.
    pub wal_checkpoints: AtomicU64,
}

/// The durable store: the database connection and the group-commit writer in front of it.
pub struct Store {
    /// The main connection and the log's bookkeeping. Used by
    /// recovery and readers, and by the writer for each commit; `None` once closed.
    conn: Arc<Mutex<Option<Db>>>,
    /// The writer's queue; `None` once closed.
    queue: Mutex<Option<mpsc::Sender<Job>>>,
    /// The writer thread, joined on close.
    writer: Mutex<Option<JoinHandle<()>>>,
    /// Checkpoint interval in batches.
    snapshot_every: u64,
    /// Whether appends may commit on the caller's thread ([`Store::try_append_now`]).
    inline: bool,
    /// Rows the log is cut by at least.
    chunk: i64,
    /// See [`StoreConfig::log_span`].
    log_span: u64,
    /// The database file.
    path: PathBuf,
    /// Commit counters.
    counters: Arc<StoreCounters>,
    /// The WAL checkpointer thread, joined on close.
    checkpointer: Mutex<Option<JoinHandle<()>>>,
    /// Held (locked) while the store is open; dropped by [`Store::close`].
    lock: Mutex<Option<std::fs::File>>,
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
fn read_log(c: &Connection, sql: &str, out: &mut SessionLogs) -> Result<(), String> {
    let mut q = c.prepare(sql).map_err(|e| e.to_string())?;
    let mut rows = q.query([]).map_err(|e| e.to_string())?;
    while let Some(r) = rows.next().map_err(|e| e.to_string())? {
        let id: Vec<u8> = r.get(0).map_err(|e| e.to_string())?;
        let Ok(id) = SessionId::from_slice(&id) else {
            tracing::error!("a log row has a malformed session id; skipped");
            continue;
        };
        out.entry(id).or_default().push(LoggedBatch {
            n: r.get::<_, i64>(1).map_err(|e| e.to_string())? as u64,
            body: r.get(2).map_err(|e| e.to_string())?,
            crc: r.get(3).map_err(|e| e.to_string())?,
        });
    }
    Ok(())
}

fn crc(parts: &[&[u8]]) -> u32 {
    let mut h = crc32fast::Hasher::new();
    for p in parts {
        h.update(p);
    }
    h.finalize()
}

fn batch_crc(id: &SessionId, n: u64, body: &[u8]) -> u32 {
    crc(&[id.as_bytes(), &n.to_le_bytes(), body])
}

/// Covers the owner too when there is one; a row without one sums as before owners existed.
fn session_crc(id: &SessionId, created_at: f64, spec: &[u8], owner: Option<&str>) -> u32 {
    let at = created_at.to_bits().to_le_bytes();
    match owner {
        None => crc(&[id.as_bytes(), &at, spec]),
        Some(o) => crc(&[id.as_bytes(), &at, spec, b"\0owner:", o.as_bytes()]),
    }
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
        // Pages of 1 KiB: a commit of a few small batches writes one page to the WAL, so a
        // smaller page is that much less to write and checksum per commit.
        conn.execute_batch(&format!(
            "PRAGMA page_size = 1024;
             PRAGMA journal_mode = WAL;
             PRAGMA synchronous = {sync};
             PRAGMA foreign_keys = ON;
             PRAGMA journal_size_limit = 67108864;
             PRAGMA wal_autocheckpoint = {WAL_AUTOCHECKPOINT};
             PRAGMA cache_size = -65536;"
        ))
        .map_err(|e| open_error(&path, in_use(e)))?;
        Self::schema(&conn).map_err(|e| open_error(&path, in_use(e)))?;
        let found: i64 = conn
            .query_row("SELECT value FROM meta WHERE key = 'schema'", [], |r| {
                r.get(0)
            })
            .map_err(|e| open_error(&path, e))?;
        if found != SCHEMA {
            return Err(open_error(
                &path,
                format!("schema version {found}; this slamd reads version {SCHEMA}"),
            ));
        }
        let marks = Self::marks(&conn).map_err(|e| open_error(&path, e))?;
        let counters = Arc::new(StoreCounters::default());
        let side = Connection::open(&path).map_err(|e| open_error(&path, e))?;
        side.execute_batch(&format!(
            "PRAGMA synchronous = {sync}; PRAGMA busy_timeout = 1000;"
        ))
        .map_err(|e| open_error(&path, e))?;
        let (wal, wal_rx) = mpsc::sync_channel(1);
        let checkpointer = std::thread::Builder::new()
            .name("slamd-wal".into())
            .spawn({
                let counters = counters.clone();
                move || checkpoint_loop(&wal_rx, &side, &counters)
            })
            .map_err(|e| open_error(&path, e))?;
        let conn = Arc::new(Mutex::new(Some(Db {
            conn,
            marks,
            wal: Some(wal),
            checkpointed_at: 0,
        })));
        let (tx, rx) = mpsc::channel();
        let chunk = (config.log_span / 64).clamp(1, TRUNCATE_EVERY) as i64;
        let writer = std::thread::Builder::new()
            .name("slamd-store".into())
            .spawn({
                let (conn, counters) = (conn.clone(), counters.clone());
                move || write_loop(&rx, &conn, &counters, chunk)
            })
            .map_err(|e| open_error(&path, e))?;
        Ok(Self {
            conn,
            queue: Mutex::new(Some(tx)),
            writer: Mutex::new(Some(writer)),
            snapshot_every: config.snapshot_every.max(1),
            inline: config.durability == Durability::Os,
            chunk,
            log_span: config.log_span.max(1),
            path,
            counters,
            checkpointer: Mutex::new(Some(checkpointer)),
            lock: Mutex::new(Some(lock)),
        })
    }

    /// Creates the tables if missing, or upgrades a schema-1 database, in one transaction.
    fn schema(conn: &Connection) -> rusqlite::Result<()> {
        conn.execute_batch(
            "BEGIN EXCLUSIVE;
             CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value INTEGER NOT NULL);
             CREATE TABLE IF NOT EXISTS sessions (
                 id BLOB PRIMARY KEY,
                 created_at REAL NOT NULL,
                 spec BLOB NOT NULL,
                 crc INTEGER NOT NULL,
                 owner TEXT);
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
                 crc INTEGER NOT NULL);",
        )?;
        let found: Option<i64> = conn
            .query_row("SELECT value FROM meta WHERE key = 'schema'", [], |r| {
                r.get(0)
            })
            .optional()?;
        match found {
            // Schema 1: the log keyed by session, one checkpoint per batch count.
            Some(1) => conn.execute_batch(&format!(
                "CREATE TABLE checkpoints2 {CHECKPOINTS_V2};
                 INSERT INTO checkpoints2 SELECT session, upto, 0, body, crc FROM checkpoints;
                 DROP TABLE checkpoints;
                 ALTER TABLE checkpoints2 RENAME TO checkpoints;
                 CREATE TABLE log {LOG_V2};
                 INSERT INTO log (session, n, body, crc)
                     SELECT session, n, body, crc FROM batches ORDER BY session, n;
                 DROP TABLE batches;
                 UPDATE meta SET value = 2 WHERE key = 'schema';"
            ))?,
            None => conn.execute_batch(&format!(
                "INSERT INTO meta (key, value) VALUES ('schema', 2);
                 CREATE TABLE checkpoints {CHECKPOINTS_V2};
                 CREATE TABLE log {LOG_V2};"
            ))?,
            Some(_) => {}
        }
        conn.execute_batch("COMMIT")?;
        // Databases from before owners: add the column (NULL: no owner).
        let has_owner = conn
            .prepare("SELECT 1 FROM pragma_table_info('sessions') WHERE name = 'owner'")?
            .exists([])?;
        if !has_owner {
            conn.execute_batch("ALTER TABLE sessions ADD COLUMN owner TEXT")?;
        }
        Ok(())
    }

    /// The log's bookkeeping as the database has it: one pass over the checkpoints and the
    /// log's keys.
    fn marks(conn: &Connection) -> rusqlite::Result<LogMarks> {
        let mut marks = LogMarks::default();
        let mut q = conn.prepare(
            "SELECT session, upto FROM checkpoints ORDER BY session, upto DESC, copy DESC",
        )?;
        let mut rows = q.query([])?;
        while let Some(r) = rows.next()? {
            let Ok(id) = SessionId::from_slice(&r.get::<_, Vec<u8>>(0)?) else {
                continue;
            };
            let m = marks.sessions.entry(id).or_default();
            if m.checkpoints.len() < 2 {
                m.checkpoints.insert(0, (r.get::<_, i64>(1)? as u64, None));
            }
        }
        let mut q = conn.prepare("SELECT id FROM sessions")?;
        let mut rows = q.query([])?;
        while let Some(r) = rows.next()? {
            if let Ok(id) = SessionId::from_slice(&r.get::<_, Vec<u8>>(0)?) {
                marks.sessions.entry(id).or_default();
            }
        }
        let mut q = conn.prepare("SELECT seq, session, n FROM log ORDER BY seq")?;
        let mut rows = q.query([])?;
        let mut floor = None;
        let mut last = 0;
        while let Some(r) = rows.next()? {
            let seq: i64 = r.get(0)?;
            floor.get_or_insert(seq);
            last = seq;
            let Ok(id) = SessionId::from_slice(&r.get::<_, Vec<u8>>(1)?) else {
                continue;
            };
            if let Some(m) = marks.sessions.get_mut(&id) {
                m.appended(r.get::<_, i64>(2)? as u64, seq);
            }
        }
        marks.next_seq = last + 1;
        marks.floor = floor.unwrap_or(marks.next_seq);
        Ok(marks)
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
        f: impl FnOnce(&Connection) -> Result<R, String>,
    ) -> Result<R, String> {
        let guard = self.conn.lock().unwrap_or_else(PoisonError::into_inner);
        match guard.as_ref() {
            Some(db) => f(&db.conn),
            None => Err("the store is closed".into()),
        }
    }

    /// Sessions holding the log back: the log has grown [`StoreConfig::log_span`] rows past
    /// the first row they need. Each should checkpoint ([`super::Session::refresh_checkpoint`]).
    pub fn laggards(&self) -> Vec<SessionId> {
        let guard = self.conn.lock().unwrap_or_else(PoisonError::into_inner);
        let Some(db) = guard.as_ref() else {
            return Vec::new();
        };
        let limit = db.marks.next_seq.saturating_sub(self.log_span as i64);
        db.marks
            .sessions
            .iter()
            .filter(|(_, m)| m.need_from().is_some_and(|s| s < limit))
            .map(|(id, _)| *id)
            .collect()
    }

    /// Moves the log rows of a session that could not be recovered to `failed_log`, where
    /// they stay (with its spec and checkpoints) until the session is deleted, and stops it
    /// from holding the log back. Blocking; at start, before serving.
    pub(crate) fn set_aside(&self, id: &SessionId) -> Result<(), String> {
        let mut guard = self.conn.lock().unwrap_or_else(PoisonError::into_inner);
        let db = guard.as_mut().ok_or("the store is closed")?;
        let key = id.as_bytes().as_slice();
        db.conn
            .execute_batch("BEGIN")
            .and_then(|()| {
                db.conn.execute(
                    "INSERT INTO failed_log (session, n, body, crc)
                     SELECT session, n, body, crc FROM log WHERE session = ?1 ORDER BY seq",
                    [key],
                )
            })
            .and_then(|_| db.conn.execute("DELETE FROM log WHERE session = ?1", [key]))
            .and_then(|_| db.conn.execute_batch("COMMIT"))
            .map_err(|e| {
                let _ = db.conn.execute_batch("ROLLBACK");
                e.to_string()
            })?;
        db.marks.sessions.remove(id);
        Ok(())
    }

    /// Rows in the log now.
    pub fn log_rows(&self) -> u64 {
        let guard = self.conn.lock().unwrap_or_else(PoisonError::into_inner);
        guard
            .as_ref()
            .map_or(0, |db| (db.marks.next_seq - db.marks.floor).max(0) as u64)
    }

    /// Every session row, oldest first. An unreadable `sessions` table is an error for the
    /// whole store; a row that fails its checksum or does not decode is returned as such.
    pub(crate) fn sessions(&self) -> Result<Vec<StoredSession>, StoreError> {
        self.with_reader(|c| {
            let mut q = c
                .prepare(
                    "SELECT id, created_at, spec, crc, owner FROM sessions ORDER BY created_at, id",
                )
                .map_err(|e| e.to_string())?;
            let rows = q
                .query_map([], |r| {
                    Ok((
                        r.get::<_, Vec<u8>>(0)?,
                        r.get::<_, f64>(1)?,
                        r.get::<_, Vec<u8>>(2)?,
                        r.get::<_, i64>(3)?,
                        r.get::<_, Option<String>>(4)?,
                    ))
                })
                .map_err(|e| e.to_string())?;
            let mut out = Vec::new();
            for row in rows {
                let (id, created_at, spec, sum, owner) = row.map_err(|e| e.to_string())?;
                let Ok(id) = SessionId::from_slice(&id) else {
                    tracing::error!("a session row has a malformed id; skipped");
                    continue;
                };
                let spec = if session_crc(&id, created_at, &spec, owner.as_deref()) as i64 != sum {
                    Err("the session's spec fails its checksum".to_string())
                } else {
                    codec::decode_spec(&spec).map_err(|e| format!("the session's spec: {e}"))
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
    pub(crate) fn checkpoints(&self, id: &SessionId) -> Result<Vec<StoredCheckpoint>, String> {
        self.with_reader(|c| {
            let mut q = c
                .prepare(
                    "SELECT upto, body, crc FROM checkpoints WHERE session = ?1
                     ORDER BY upto DESC, copy DESC",
                )
                .map_err(|e| e.to_string())?;
            let rows = q
                .query_map([id.as_bytes().as_slice()], |r| {
                    Ok((
                        r.get::<_, i64>(0)?,
                        r.get::<_, Vec<u8>>(1)?,
                        r.get::<_, i64>(2)?,
                    ))
                })
                .map_err(|e| e.to_string())?;
            let mut out = Vec::new();
            for row in rows {
                let (upto, body, sum) = row.map_err(|e| e.to_string())?;
                let upto = upto as u64;
                let c = if batch_crc(id, upto, &body) as i64 != sum {
                    Err(format!("checkpoint after batch {upto} fails its checksum"))
                } else {
                    codec::decode_checkpoint(&body)
                        .map_err(|e: DecodeError| format!("checkpoint after batch {upto}: {e}"))
                };
                out.push((upto, c));
            }
            Ok(out)
        })
    }

    /// A session's stored trajectory points, oldest first.
    pub(crate) fn trajectory(&self, id: &SessionId) -> Result<Vec<TrajectoryPoint>, String> {
        self.with_reader(|c| {
            let mut q = c
                .prepare(
                    "SELECT first, body, crc FROM trajectory WHERE session = ?1 ORDER BY first",
                )
                .map_err(|e| e.to_string())?;
            let mut rows = q
                .query([id.as_bytes().as_slice()])
                .map_err(|e| e.to_string())?;
            let mut points: Vec<TrajectoryPoint> = Vec::new();
            while let Some(r) = rows.next().map_err(|e| e.to_string())? {
                let first = r.get::<_, i64>(0).map_err(|e| e.to_string())? as u64;
                let body: Vec<u8> = r.get(1).map_err(|e| e.to_string())?;
                let sum: i64 = r.get(2).map_err(|e| e.to_string())?;
                if batch_crc(id, first, &body) as i64 != sum {
                    return Err(format!("trajectory from point {first} fails its checksum"));
                }
                let seg = codec::decode_points(&body)
                    .map_err(|e| format!("trajectory from point {first}: {e}"))?;
                let after = points.last().map(|p| p.index);
                if seg.first().map(|p| p.index) != Some(first)
                    || seg.windows(2).any(|w| w[0].index >= w[1].index)
                    || after.is_some_and(|a| a >= first)
                {
                    return Err(format!("trajectory from point {first} is out of order"));
                }
                points.extend(seg);
            }
            Ok(points)
        })
    }

    /// The whole log, read once in order and split by session (for recovery), after the rows
    /// set aside for sessions that failed to recover before (see [`Store::set_aside`]).
    pub(crate) fn logs(&self) -> Result<SessionLogs, String> {
        self.with_reader(|c| {
            let mut out = SessionLogs::new();
            for sql in [
                "SELECT session, n, body, crc FROM failed_log ORDER BY rowid",
                "SELECT session, n, body, crc FROM log ORDER BY seq",
            ] {
                read_log(c, sql, &mut out)?;
            }
            Ok(out)
        })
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
        let body = codec::encode_batch(steps, flush);
        self.submit(Op::Append { id, n, body })
    }

    /// With `os` durability and the database free, logs batch `n` of a session on the
    /// calling thread, in its own transaction, and returns whether it is durable; otherwise
    /// returns the encoded command for [`Store::submit_op`]. A commit without fsync is a
    /// write to the OS, shorter than waking the writer thread and being woken by it; a busy
    /// database (the writer or another caller committing) is not waited for.
    pub(crate) fn try_append_now(
        &self,
        id: SessionId,
        n: u64,
        steps: &[StepInput],
        flush: bool,
    ) -> Result<Result<(), StoreError>, PendingOp> {
        let op = Op::Append {
            id,
            n,
            body: codec::encode_batch(steps, flush),
        };
        if !self.inline {
            return Err(PendingOp(Box::new(op)));
        }
        // Another worker's commit takes a few microseconds: worth a short spin. The writer
        // may hold the database for milliseconds (a WAL checkpoint, a big session's
        // checkpoint): then the batch goes through it rather than stalling this worker.
        let start = std::time::Instant::now();
        let mut spins = 0u32;
        let guard = loop {
            match self.conn.try_lock() {
                Ok(g) => break g,
                Err(std::sync::TryLockError::Poisoned(p)) => break p.into_inner(),
                Err(std::sync::TryLockError::WouldBlock) => {
                    spins += 1;
                    if spins.is_multiple_of(64) && start.elapsed() >= INLINE_SPIN {
                        return Err(PendingOp(Box::new(op)));
                    }
                    std::hint::spin_loop();
                }
            }
        };
        let r = commit_locked(guard, &self.counters, self.chunk, std::slice::from_ref(&op))
            .pop()
            .unwrap_or(Ok(()));
        if r.is_ok() {
            self.counters.inline_commits.fetch_add(1, Ordering::Relaxed);
        }
        Ok(r)
    }

    /// Queues a command [`Store::try_append_now`] handed back; the future completes once it
    /// is durable.
    pub(crate) fn submit_op(
        &self,
        op: PendingOp,
    ) -> impl Future<Output = Result<(), StoreError>> + Send + 'static {
        self.submit_async(*op.0)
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

    /// Fault injection for tests: `Some(pages)` caps the database at that many pages, so the
    /// next write that needs more fails exactly as on a full disk (`SQLITE_FULL`); `Some(0)`
    /// caps it at its current size; `None` lifts the cap. Blocking.
    pub fn limit_pages(&self, pages: Option<u64>) -> Result<(), StoreError> {
        self.submit(Op::LimitPages(pages))
    }

    /// Feeds a session's logged batches (from [`Store::logs`]) after `after` to `f` in order,
    /// checking each one's checksum and that they follow without a gap. Returns the last.
    pub(crate) fn replay(
        id: &SessionId,
        log: &[LoggedBatch],
        after: u64,
        mut f: impl FnMut(u64, Vec<StepInput>, bool) -> Result<(), String>,
    ) -> Result<u64, String> {
        let mut last = after;
        for b in log.iter().filter(|b| b.n > after) {
            let n = b.n;
            if n != last + 1 {
                return Err(if n <= last {
                    format!("batch {n} is logged twice")
                } else {
                    format!("the log jumps from batch {last} to {n}: batches are missing")
                });
            }
            if batch_crc(id, n, &b.body) as i64 != b.crc {
                return Err(format!("batch {n} fails its checksum"));
            }
            let (steps, flush) =
                codec::decode_batch(&b.body).map_err(|e| format!("batch {n}: {e}"))?;
            f(n, steps, flush).map_err(|e| format!("batch {n} does not replay: {e}"))?;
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
        drop(
            self.queue
                .lock()
                .unwrap_or_else(PoisonError::into_inner)
                .take(),
        );
        let writer = self
            .writer
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .take();
        if let Some(writer) = writer {
            // The writer exits once the queue is drained and the sender is gone.
            let _ = writer.join();
        }
        let conn = self
            .conn
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .take();
        // The checkpointer ends with its signal; its connection closes before the last one.
        let checkpointer = self
            .checkpointer
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .take();
        let conn = conn.map(|mut db| {
            db.wal = None;
            db
        });
        if let Some(checkpointer) = checkpointer {
            let _ = checkpointer.join();
        }
        drop(conn);
        // Closed: another store may open the directory now.
        drop(
            self.lock
                .lock()
                .unwrap_or_else(PoisonError::into_inner)
                .take(),
        );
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
fn write_loop(
    rx: &mpsc::Receiver<Job>,
    conn: &Mutex<Option<Db>>,
    counters: &StoreCounters,
    chunk: i64,
) {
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
        let results = commit(conn, counters, chunk, &ops);
        for (reply, r) in replies.into_iter().zip(results) {
            reply.send(r);
        }
    }
}

/// The checkpointer thread: on every signal, copies the WAL into the database on its own
/// connection (PASSIVE: it waits for nobody, and commits go on meanwhile; with `os`
/// durability its syncs are the only ones). Ends when the signal's sender is dropped.
fn checkpoint_loop(rx: &mpsc::Receiver<()>, conn: &Connection, counters: &StoreCounters) {
    while rx.recv().is_ok() {
        while rx.try_recv().is_ok() {}
        match conn.query_row("PRAGMA wal_checkpoint(PASSIVE)", [], |_| Ok(())) {
            Ok(()) => {
                counters.wal_checkpoints.fetch_add(1, Ordering::Relaxed);
            }
            Err(e) => tracing::warn!(error = %e, "WAL checkpoint failed; the WAL stays longer"),
        }
    }
}

/// Commits `ops` in one transaction; if it fails, each one alone. One result per op.
fn commit(
    conn: &Mutex<Option<Db>>,
    counters: &StoreCounters,
    chunk: i64,
    ops: &[Op],
) -> Vec<Result<(), StoreError>> {
    let guard = conn.lock().unwrap_or_else(PoisonError::into_inner);
    commit_locked(guard, counters, chunk, ops)
}

/// [`commit`] with the connection already locked.
fn commit_locked(
    mut guard: std::sync::MutexGuard<'_, Option<Db>>,
    counters: &StoreCounters,
    chunk: i64,
    ops: &[Op],
) -> Vec<Result<(), StoreError>> {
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
    if ops.iter().any(|op| matches!(op, Op::Checkpoint { .. })) {
        truncate(db, counters, chunk);
    }
    if let Some(wal) = &db.wal {
        let commits = counters.commits.load(Ordering::Relaxed);
        if commits / WAL_CHECKPOINT_EVERY != db.checkpointed_at / WAL_CHECKPOINT_EVERY {
            db.checkpointed_at = commits;
            // Full: a checkpoint is running or about to, which is all this asks for.
            let _ = wal.try_send(());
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

/// Cuts the log below the first row any session needs, in steps of [`TRUNCATE_EVERY`] rows.
/// A failure is harmless: the rows stay until the next attempt.
fn truncate(db: &mut Db, counters: &StoreCounters, chunk: i64) {
    let low = db.marks.low_water();
    if low - db.marks.floor < chunk {
        return;
    }
    let cut = db
        .conn
        .prepare_cached("DELETE FROM log WHERE seq < ?1")
        .and_then(|mut q| q.execute([low]));
    match cut {
        Ok(rows) => {
            counters
                .log_truncated
                .fetch_add(rows as u64, Ordering::Relaxed);
            db.marks.floor = low;
        }
        Err(e) => tracing::warn!(error = %e, "the log could not be cut; it is kept"),
    }
}

/// One transaction over `ops`; the log's bookkeeping follows only once it is committed.
/// BEGIN and COMMIT are cached statements: rusqlite's `Transaction` parses them anew every
/// time, which showed in profiles of small batches.
fn transaction(db: &mut Db, ops: &[&Op]) -> Result<(), StoreError> {
    let mut next_seq = db.marks.next_seq;
    let mut effects = Vec::with_capacity(ops.len());
    let mut run = |c: &Connection| -> rusqlite::Result<()> {
        c.prepare_cached("BEGIN")?.execute([])?;
        for op in ops {
            effects.push(exec(c, op, &mut next_seq)?);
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
        unavailable(e)
    })?;
    let marks = &mut db.marks;
    marks.next_seq = next_seq;
    for effect in effects {
        match effect {
            Effect::None => {}
            Effect::Created(id, upto) => {
                let m = marks.sessions.entry(id).or_default();
                if let Some(upto) = upto {
                    m.last_n = upto;
                    m.checkpointed(upto);
                }
            }
            Effect::Appended(id, n, seq) => marks.sessions.entry(id).or_default().appended(n, seq),
            Effect::Checkpointed(id, upto) => {
                marks.sessions.entry(id).or_default().checkpointed(upto);
            }
            Effect::Deleted(id) => {
                marks.sessions.remove(&id);
            }
        }
    }
    Ok(())
}

fn exec(c: &Connection, op: &Op, next_seq: &mut i64) -> rusqlite::Result<Effect> {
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
                put_checkpoint(c, id, record)?;
            }
            Ok(Effect::Created(*id, checkpoint.as_ref().map(|r| r.upto)))
        }
        Op::Append { id, n, body } => {
            let seq = *next_seq;
            c.prepare_cached(
                "INSERT INTO log (seq, session, n, body, crc) VALUES (?1, ?2, ?3, ?4, ?5)",
            )?
            .execute(params![
                seq,
                id.as_bytes().as_slice(),
                *n as i64,
                body,
                batch_crc(id, *n, body) as i64
            ])?;
            *next_seq += 1;
            Ok(Effect::Appended(*id, *n, seq))
        }
        Op::Checkpoint { id, record } => {
            put_checkpoint(c, id, record)?;
            // Keep the two newest (a repeated state counts twice: see `copy`).
            c.prepare_cached(
                "DELETE FROM checkpoints WHERE session = ?1 AND (upto, copy) NOT IN (
                     SELECT upto, copy FROM checkpoints WHERE session = ?1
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

fn put_checkpoint(c: &Connection, id: &SessionId, r: &CheckpointRecord) -> rusqlite::Result<()> {
    let key = id.as_bytes().as_slice();
    // A second checkpoint of the same state is a second copy of it.
    c.prepare_cached(
        "INSERT INTO checkpoints (session, upto, copy, body, crc)
         VALUES (?1, ?2, (SELECT COALESCE(MAX(copy) + 1, 0) FROM checkpoints
                          WHERE session = ?1 AND upto = ?2), ?3, ?4)",
    )?
    .execute(params![
        key,
        r.upto as i64,
        r.body,
        batch_crc(id, r.upto, &r.body) as i64
    ])?;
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
