//! Durable sessions: one SQLite database under `--data-dir`, an input log per session, periodic
//! checkpoints, and the group commit every change goes through.
//!
//! # What is stored
//!
//! `slamd.db` (WAL mode) holds three tables:
//!
//! - `sessions(id, created_at, spec, crc, owner)`: what each session was created from, and
//!   who it belongs to (`owner` is NULL for sessions made without tokens, and in databases
//!   written before owners existed: the column is added when such a database is opened).
//! - `batches(session, n, body, crc)`: the input log. Batch `n` is the `n`-th batch the session
//!   accepted, encoded exactly as validated (seq, stamp, control, sightings; see
//!   [`super::codec`]). The filter is deterministic, so the inputs *are* the state.
//! - `checkpoints(session, upto, body, crc)`: the full session state after batch `upto` (mean,
//!   covariance, landmark registry, provisional features, counters, last seq) but for its
//!   trajectory, which would make every checkpoint as large as the robot's whole history:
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
//! one WAL sync, which a file per session cannot do (one sync per file). A single file is also
//! one lock: opening it takes an exclusive lock, so two servers can never write the same data
//! directory. Isolation between sessions is by record, not by file: each session is recovered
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
//! # Checkpoints and recovery
//!
//! Every `snapshot_every` batches, and for every session on graceful shutdown, the session
//! state is written as a checkpoint. The two newest checkpoints are kept and the log before the
//! older of them is deleted in the same transaction, so a checkpoint that turns out corrupt
//! still leaves an older one plus the log after it. On start each session is rebuilt from its
//! newest readable checkpoint (or its spec) and the log after it; batches must follow without
//! gaps. Replaying a validated input through the same code path gives a state bit-identical to
//! the one before the restart.
//!
//! Deleting a session deletes its rows (foreign keys cascade); the space is reused by SQLite.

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
/// Schema version this build writes and reads.
const SCHEMA: i64 = 1;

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
}

impl StoreConfig {
    /// A store in `dir` with fsync durability and the default checkpoint interval.
    pub fn new(dir: impl Into<PathBuf>) -> Self {
        Self {
            dir: dir.into(),
            durability: Durability::Fsync,
            snapshot_every: DEFAULT_SNAPSHOT_EVERY,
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
    /// A checkpoint; truncates the log and the trajectory.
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

/// What the store has done, for metrics and for checking that commits are shared.
#[derive(Debug, Default)]
pub struct StoreCounters {
    /// Transactions committed (each one WAL sync with [`Durability::Fsync`]).
    pub commits: AtomicU64,
    /// Commands committed (batches, checkpoints, creations, deletions).
    pub commands: AtomicU64,
    /// Commands that failed.
    pub failures: AtomicU64,
}

/// The durable store: the database connection and the group-commit writer in front of it.
pub struct Store {
    /// The one connection (it holds the exclusive lock). Used by recovery and readers, and by
    /// the writer for each commit; `None` once closed.
    conn: Arc<Mutex<Option<Connection>>>,
    /// The writer's queue; `None` once closed.
    queue: Mutex<Option<mpsc::Sender<Job>>>,
    /// The writer thread, joined on close.
    writer: Mutex<Option<JoinHandle<()>>>,
    /// Checkpoint interval in batches.
    snapshot_every: u64,
    /// The database file.
    path: PathBuf,
    /// Commit counters.
    counters: Arc<StoreCounters>,
}

impl std::fmt::Debug for Store {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Store")
            .field("path", &self.path)
            .field("snapshot_every", &self.snapshot_every)
            .finish_non_exhaustive()
    }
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
        let conn = Connection::open(&path).map_err(|e| open_error(&path, e))?;
        let sync = match config.durability {
            Durability::Fsync => "FULL",
            Durability::Os => "NORMAL",
        };
        // EXCLUSIVE before the first access: WAL without shared memory, and a lock that keeps
        // a second server off this directory until this process exits (even by SIGKILL).
        conn.execute_batch(&format!(
            "PRAGMA locking_mode = EXCLUSIVE;
             PRAGMA journal_mode = WAL;
             PRAGMA synchronous = {sync};
             PRAGMA foreign_keys = ON;
             PRAGMA journal_size_limit = 67108864;
             PRAGMA wal_autocheckpoint = 4096;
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
        let conn = Arc::new(Mutex::new(Some(conn)));
        let counters = Arc::new(StoreCounters::default());
        let (tx, rx) = mpsc::channel();
        let writer = std::thread::Builder::new()
            .name("slamd-store".into())
            .spawn({
                let (conn, counters) = (conn.clone(), counters.clone());
                move || write_loop(&rx, &conn, &counters)
            })
            .map_err(|e| open_error(&path, e))?;
        Ok(Self {
            conn,
            queue: Mutex::new(Some(tx)),
            writer: Mutex::new(Some(writer)),
            snapshot_every: config.snapshot_every.max(1),
            path,
            counters,
        })
    }

    /// Creates the tables if missing. `BEGIN EXCLUSIVE` takes the write lock right away, so a
    /// second server fails here even before this one has written anything.
    fn schema(conn: &Connection) -> rusqlite::Result<()> {
        conn.execute_batch(
            "BEGIN EXCLUSIVE;
             CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value INTEGER NOT NULL);
             INSERT OR IGNORE INTO meta (key, value) VALUES ('schema', 1);
             CREATE TABLE IF NOT EXISTS sessions (
                 id BLOB PRIMARY KEY,
                 created_at REAL NOT NULL,
                 spec BLOB NOT NULL,
                 crc INTEGER NOT NULL,
                 owner TEXT);
             CREATE TABLE IF NOT EXISTS checkpoints (
                 session BLOB NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
                 upto INTEGER NOT NULL,
                 body BLOB NOT NULL,
                 crc INTEGER NOT NULL,
                 PRIMARY KEY (session, upto));
             CREATE TABLE IF NOT EXISTS trajectory (
                 session BLOB NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
                 first INTEGER NOT NULL,
                 last INTEGER NOT NULL,
                 body BLOB NOT NULL,
                 crc INTEGER NOT NULL,
                 PRIMARY KEY (session, first));
             CREATE TABLE IF NOT EXISTS batches (
                 session BLOB NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
                 n INTEGER NOT NULL,
                 body BLOB NOT NULL,
                 crc INTEGER NOT NULL,
                 PRIMARY KEY (session, n));
             COMMIT;",
        )?;
        // Databases from before owners: add the column (NULL: no owner).
        let has_owner = conn
            .prepare("SELECT 1 FROM pragma_table_info('sessions') WHERE name = 'owner'")?
            .exists([])?;
        if !has_owner {
            conn.execute_batch("ALTER TABLE sessions ADD COLUMN owner TEXT")?;
        }
        Ok(())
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
            Some(conn) => f(conn),
            None => Err("the store is closed".into()),
        }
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
                    "SELECT upto, body, crc FROM checkpoints WHERE session = ?1 ORDER BY upto DESC",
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

    /// Feeds the session's logged batches after `after` to `f` in order, checking each one's
    /// checksum and that they follow without a gap.
    pub(crate) fn replay(
        &self,
        id: &SessionId,
        after: u64,
        mut f: impl FnMut(u64, Vec<StepInput>, bool) -> Result<(), String>,
    ) -> Result<u64, String> {
        self.with_reader(|c| {
            let mut q = c
                .prepare(
                    "SELECT n, body, crc FROM batches WHERE session = ?1 AND n > ?2 ORDER BY n",
                )
                .map_err(|e| e.to_string())?;
            let mut rows = q
                .query(params![id.as_bytes().as_slice(), after as i64])
                .map_err(|e| e.to_string())?;
            let mut last = after;
            while let Some(r) = rows.next().map_err(|e| e.to_string())? {
                let n = r.get::<_, i64>(0).map_err(|e| e.to_string())? as u64;
                let body: Vec<u8> = r.get(1).map_err(|e| e.to_string())?;
                let sum: i64 = r.get(2).map_err(|e| e.to_string())?;
                if n != last + 1 {
                    return Err(format!(
                        "the log jumps from batch {last} to {n}: batches are missing"
                    ));
                }
                if batch_crc(id, n, &body) as i64 != sum {
                    return Err(format!("batch {n} fails its checksum"));
                }
                let (steps, flush) =
                    codec::decode_batch(&body).map_err(|e| format!("batch {n}: {e}"))?;
                f(n, steps, flush).map_err(|e| format!("batch {n} does not replay: {e}"))?;
                last = n;
            }
            Ok(last)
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

    /// [`Store::append`] for async callers: the batch is encoded and queued now (so batches
    /// queued in order are committed in order); the future completes once it is durable.
    pub(crate) fn append_async(
        &self,
        id: SessionId,
        n: u64,
        steps: &[StepInput],
        flush: bool,
    ) -> impl Future<Output = Result<(), StoreError>> + Send + 'static {
        let body = codec::encode_batch(steps, flush);
        self.submit_async(Op::Append { id, n, body })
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
        drop(conn);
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
    conn: &Mutex<Option<Connection>>,
    counters: &StoreCounters,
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
        let results = commit(conn, counters, &ops);
        for (reply, r) in replies.into_iter().zip(results) {
            reply.send(r);
        }
    }
}

/// Commits `ops` in one transaction; if it fails, each one alone. One result per op.
fn commit(
    conn: &Mutex<Option<Connection>>,
    counters: &StoreCounters,
    ops: &[Op],
) -> Vec<Result<(), StoreError>> {
    let guard = conn.lock().unwrap_or_else(PoisonError::into_inner);
    let Some(conn) = guard.as_ref() else {
        return ops
            .iter()
            .map(|_| Err(unavailable("the store is closed")))
            .collect();
    };
    let all: Vec<&Op> = ops.iter().collect();
    let results = match transaction(conn, &all) {
        Ok(()) => {
            counters.commits.fetch_add(1, Ordering::Relaxed);
            ops.iter().map(|_| Ok(())).collect()
        }
        Err(e) if ops.len() == 1 => vec![Err(e)],
        Err(_) => ops
            .iter()
            .map(|op| {
                let r = transaction(conn, &[op]);
                if r.is_ok() {
                    counters.commits.fetch_add(1, Ordering::Relaxed);
                }
                r
            })
            .collect(),
    };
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

/// One transaction over `ops`. BEGIN and COMMIT are cached statements: rusqlite's
/// `Transaction` parses them anew every time, which showed in profiles of small batches.
fn transaction(conn: &Connection, ops: &[&Op]) -> Result<(), StoreError> {
    let run = |c: &Connection| -> rusqlite::Result<()> {
        c.prepare_cached("BEGIN")?.execute([])?;
        for op in ops {
            exec(c, op)?;
        }
        c.prepare_cached("COMMIT")?.execute([])?;
        Ok(())
    };
    run(conn).map_err(|e| {
        if !conn.is_autocommit() {
            // Some errors (SQLITE_FULL, I/O) roll back by themselves; others leave it open.
            let _ = conn.execute_batch("ROLLBACK");
        }
        unavailable(e)
    })
}

fn exec(c: &Connection, op: &Op) -> rusqlite::Result<()> {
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
        }
        Op::Append { id, n, body } => {
            c.prepare_cached(
                "INSERT INTO batches (session, n, body, crc) VALUES (?1, ?2, ?3, ?4)",
            )?
            .execute(params![
                id.as_bytes().as_slice(),
                *n as i64,
                body,
                batch_crc(id, *n, body) as i64
            ])?;
        }
        Op::Checkpoint { id, record } => {
            put_checkpoint(c, id, record)?;
            let key = id.as_bytes().as_slice();
            // Keep the two newest; the log up to the older of them is no longer needed.
            c.prepare_cached(
                "DELETE FROM checkpoints WHERE session = ?1 AND upto < (
                     SELECT MIN(upto) FROM (SELECT upto FROM checkpoints
                         WHERE session = ?1 ORDER BY upto DESC LIMIT 2))",
            )?
            .execute([key])?;
            c.prepare_cached(
                "DELETE FROM batches WHERE session = ?1 AND n <= (
                     SELECT MIN(upto) FROM (SELECT upto FROM checkpoints
                         WHERE session = ?1 ORDER BY upto DESC LIMIT 2)
                     HAVING COUNT(*) = 2)",
            )?
            .execute([key])?;
        }
        Op::Delete { id } => {
            c.prepare_cached("DELETE FROM sessions WHERE id = ?1")?
                .execute([id.as_bytes().as_slice()])?;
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
        }
    }
    Ok(())
}

fn put_checkpoint(c: &Connection, id: &SessionId, r: &CheckpointRecord) -> rusqlite::Result<()> {
    let key = id.as_bytes().as_slice();
    c.prepare_cached(
        "INSERT OR REPLACE INTO checkpoints (session, upto, body, crc) VALUES (?1, ?2, ?3, ?4)",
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
