//! The input log: append-only segment files of CRC-framed records, one record per accepted
//! batch of any session, in the order the batches were accepted.
//!
//! # Why a file of its own
//!
//! A batch's log write is on the path of every request. In SQLite it was a transaction
//! (BEGIN, an INSERT, COMMIT, the WAL frame and its index, the shared-memory locks): profiled
//! under load, about a quarter of the server's CPU with `os` durability. Here it is one
//! `pwrite` of the framed record, under a lock held for that write only, on the request's own
//! worker. With [`Durability::Fsync`](super::store::Durability::Fsync) a syncer thread
//! `fdatasync`s the segment for everyone who wrote since its last sync (group commit), and each
//! writer waits for the sync that covers its record.
//!
//! # Layout
//!
//! `journal/` in the data directory holds segments named by their first record's sequence
//! number (`00000000000000000001.log`). A segment starts with a 24-byte header (magic
//! `SLAMDLOG`, format version, the journal's id, which the database keeps too, so a segment
//! from another data directory is not read), then records:
//!
//! ```text
//! 0   len       u32   body length
//! 4   seq       u64   global sequence number (consecutive across segments)
//! 12  session   16 B  session id
//! 28  n         u64   the session's batch number
//! 36  body_crc  u32   CRC-32 of (session, n, body): the checksum the session checks
//! 40  head_crc  u32   CRC-32 of bytes 0..40
//! 44  body      len B the batch, encoded by [`super::codec::encode_batch`]
//! ```
//!
//! All integers are little-endian. The header checksum keeps the framing trustworthy: a
//! damaged body is still a record of known length (its session fails with "batch n fails its
//! checksum", and every other session reads on). A damaged header is skipped by searching for
//! the next valid one, and the records lost in between are reported. A record cut short at the
//! end of the newest segment is a write the crash interrupted: it is cut off at open (whether
//! it had been acknowledged is for the acknowledgement ledger, `super::acks`, to say: the
//! session it belonged to is then reported by recovery). A segment whose own header does not
//! read (its magic damaged, or another data directory's) stops the open: what it held is
//! unknown, and a new segment must not be written over it.
//!
//! # Bookkeeping and truncation
//!
//! The journal knows, per session, the first record it still needs (after the older of its two
//! newest checkpoints: `Marks`). A segment is deleted once every session needs only records
//! after it. A segment is closed once it holds [`SEGMENT_BYTES`] or a quarter of the log span,
//! whichever comes first, so the journal stays within about 1.25 log spans.
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, PoisonError};

use super::acks::{Ack, AckFile};
use super::registry::SessionId;
use super::store::StoreCounters;

mod error;
mod format;
mod marks;

/// Opens the newest segment for appending, its torn tail cut off (said in `repaired`), or
/// starts a new one when it has no header; returns the file, its first record and its
/// length. `closed` loses the segment that stays open.
fn reopen_tail(
    dir: &Path,
    id: u64,
    segments: &[Segment],
    next_seq: u64,
    closed: &mut BTreeMap<u64, PathBuf>,
    repaired: &mut Vec<String>,
) -> Result<(File, u64, u64), JournalError> {
    match segments.last() {
        Some(s) if s.valid_len >= FILE_HEAD as u64 => {
            closed.remove(&s.first);
            let file = File::options()
                .read(true)
                .write(true)
                .open(&s.path)
                .map_err(JournalError::io(&s.path))?;
            if s.file_len > s.valid_len {
                repaired.push(format!(
                    "{}: {} bytes after the last whole record cut off (a write the \
                     crash interrupted; a session missing acknowledged batches is \
                     reported by recovery)",
                    s.path.display(),
                    s.file_len - s.valid_len
                ));
                file.set_len(s.valid_len)
                    .and_then(|()| file.sync_data())
                    .map_err(JournalError::io(&s.path))?;
            }
            Ok((file, s.first, s.valid_len))
        }
        _ => {
            if let Some(s) = segments.last() {
                // A segment whose header was never written: start it again (under the
                // next record's number, which is normally its own).
                closed.remove(&s.first);
                if s.first != next_seq {
                    std::fs::remove_file(&s.path).map_err(JournalError::io(&s.path))?;
                }
            }
            let file = create_segment(dir, id, next_seq, true).map_err(JournalError::io(dir))?;
            Ok((file, next_seq, FILE_HEAD as u64))
        }
    }
}

/// Each session's marks from what the database knows (`seed`) and the records read: sessions
/// the database no longer has (deleted) get none.
fn marks_at_open(seed: &Seed, records: &[Record]) -> HashMap<SessionId, Marks> {
    let mut sessions: HashMap<SessionId, Marks> = HashMap::new();
    for id in &seed.sessions {
        sessions.entry(*id).or_default();
    }
    for (id, upto) in &seed.checkpoints {
        sessions.entry(*id).or_default().checkpointed(*upto);
    }
    // Records of sessions the database no longer has (deleted) are needed by nobody.
    for r in records {
        if let Some(m) = sessions.get_mut(&r.session) {
            m.appended(r.n, r.seq);
        }
    }
    sessions
}

#[cfg(test)]
mod tests;

pub use error::JournalError;
pub use format::scan;
pub(crate) use format::write_new;
use format::*;
use marks::Marks;

/// The journal's directory inside the data directory.
pub const JOURNAL_DIR: &str = "journal";
/// A segment is closed once it is this large.
pub const SEGMENT_BYTES: u64 = 8 << 20;
const MAGIC: &[u8; 8] = b"SLAMDLOG";
const VERSION: u32 = 1;
/// Segment header: magic, version, reserved (zero), journal id.
const FILE_HEAD: usize = 24;
/// Record header.
const HEAD: usize = 44;
/// Larger bodies are not believed (a request body is at most a few MiB).
const MAX_BODY: u32 = 256 << 20;

/// One record as read back.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Record {
    /// Global sequence number.
    pub seq: u64,
    /// The session it belongs to.
    pub session: SessionId,
    /// The session's batch number.
    pub n: u64,
    /// The encoded batch.
    pub body: Vec<u8>,
    /// The checksum written with it (of session, n and body); checked by the session's replay.
    pub body_crc: u32,
    /// Where it is: its segment's index in [`Scan::segments`], and its offset in that file.
    pub at: (usize, u64),
}

/// A segment file as found by [`scan`].
#[derive(Debug, Clone)]
pub struct Segment {
    /// The first sequence number it may hold (from its name).
    pub first: u64,
    /// Its path.
    pub path: PathBuf,
    /// Bytes up to the end of its last valid record.
    pub valid_len: u64,
    /// Its length on disk.
    pub file_len: u64,
}

/// What [`scan`] found: every readable record in order, the segments, and what was wrong.
#[derive(Debug, Default)]
pub struct Scan {
    /// The records, by sequence number.
    pub records: Vec<Record>,
    /// The segments, oldest first (those whose header does not read are not listed).
    pub segments: Vec<Segment>,
    /// Damage found (unreadable stretches, foreign or unreadable segments), for the log.
    pub damage: Vec<String>,
    /// The journal id the segments carry (`None`: no readable segment).
    pub id: Option<u64>,
    /// Segments whose header does not read (damaged, or another journal's): what they hold
    /// is unknown, so `Journal::open` refuses to go on over them.
    pub unreadable: Vec<PathBuf>,
}

/// CRC-32 of `parts`, one after the other (every checksum the store keeps).
pub(crate) fn crc(parts: &[&[u8]]) -> u32 {
    let mut h = crc32fast::Hasher::new();
    for p in parts {
        h.update(p);
    }
    h.finalize()
}

/// The checksum of a batch body as the session replay checks it.
pub(crate) fn body_crc(id: &SessionId, n: u64, body: &[u8]) -> u32 {
    crc(&[id.as_bytes(), &n.to_le_bytes(), body])
}

/// The open segment and the log's bookkeeping, behind one lock held for one write.
struct Tail {
    /// The open segment (shared with the syncer, which syncs it outside the lock).
    file: Arc<File>,
    /// Its first sequence number.
    first: u64,
    /// Its length.
    len: u64,
    /// Records in it.
    records: u64,
    /// The next record's sequence number.
    next_seq: u64,
    /// Closed segments: first sequence number → path.
    closed: BTreeMap<u64, PathBuf>,
    /// Per session.
    sessions: HashMap<SessionId, Marks>,
    /// Fault injection: bytes the journal may still grow by.
    room: Option<u64>,
    /// Set once a write could not be undone or a sync failed: the journal takes no more.
    broken: Option<JournalError>,
    /// Set by [`Journal::close`]: the journal takes no more.
    shut: bool,
    /// Reused for framing.
    buf: Vec<u8>,
    /// Batches written since the syncer last took them, `(session, n)`: marked acknowledged
    /// in the ledger once their sync is done (fsync durability).
    unacked: Vec<(SessionId, u64)>,
}

impl Tail {
    /// The first record any session needs (`next_seq` if none needs one).
    fn low_water(&self) -> u64 {
        self.sessions
            .values()
            .filter_map(Marks::need_from)
            .min()
            .unwrap_or(self.next_seq)
    }

    /// The first sequence number still in the journal.
    fn floor(&self) -> u64 {
        self.closed.keys().next().copied().unwrap_or(self.first)
    }
}

/// How far the syncer has got.
#[derive(Debug, Clone, Default)]
struct Synced {
    /// Every record up to this one is synced.
    upto: u64,
    /// A sync failed: nothing after `upto` will be.
    failed: Option<JournalError>,
}

/// The open journal.
pub(crate) struct Journal {
    dir: PathBuf,
    id: u64,
    fsync: bool,
    /// Close a segment after this many records.
    segment_records: u64,
    tail: Mutex<Tail>,
    /// Wakes the syncer (with the tail's lock).
    written: Condvar,
    synced: Mutex<Synced>,
    synced_cv: Condvar,
    synced_tx: tokio::sync::watch::Sender<Synced>,
    /// Set on close: the syncer ends once everything written is synced.
    closing: AtomicBool,
    /// Appends (`commands`, `journal_appends`) and syncs (`commits`).
    counters: Arc<StoreCounters>,
    /// Fault injection: every sync fails while set.
    fail_syncs: AtomicBool,
    /// The acknowledgement ledger ([`super::acks`]), once recovery has settled it. Lock
    /// order: never take `tail` while holding it.
    acks: Mutex<Option<AckFile>>,
}

impl std::fmt::Debug for Journal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Journal")
            .field("dir", &self.dir)
            .finish_non_exhaustive()
    }
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

/// What the database knows of the sessions when the journal is opened.
#[derive(Debug, Default)]
pub(crate) struct Seed {
    /// Every session.
    pub sessions: Vec<SessionId>,
    /// The two newest checkpoints of each, `(session, upto)`, older first.
    pub checkpoints: Vec<(SessionId, u64)>,
}

/// What [`Journal::open`] read: the records, for recovery, and what was wrong, for the log.
pub(crate) struct Opened {
    pub journal: Journal,
    pub records: Vec<Record>,
    /// Records lost or unreadable: the sessions that held them say what they miss.
    pub damage: Vec<String>,
    /// What a crash normally leaves and was put right: the torn tail of the newest segment,
    /// a write that was never acknowledged.
    pub repaired: Vec<String>,
}

impl Journal {
    /// Opens the journal `id` in `dir` (creating it if missing), cuts off a torn final record,
    /// and reads everything for recovery. `log_span` sizes the segments; `seed` is what the
    /// database knows of the sessions, for the bookkeeping.
    pub(crate) fn open(
        dir: &Path,
        id: u64,
        fsync: bool,
        log_span: u64,
        seed: &Seed,
        counters: Arc<StoreCounters>,
    ) -> Result<Opened, JournalError> {
        std::fs::create_dir_all(dir).map_err(JournalError::io(dir))?;
        let scan = scan(dir).map_err(JournalError::io(dir))?;
        if scan.id.is_some_and(|found| found != id) {
            return Err(JournalError::ForeignSegments { dir: dir.into() });
        }
        if !scan.unreadable.is_empty() {
            return Err(JournalError::UnreadableSegments {
                dir: dir.into(),
                segments: scan.unreadable,
            });
        }
        let damage = scan.damage;
        let mut repaired = Vec::new();
        let next_seq = scan.records.last().map_or_else(
            || scan.segments.last().map_or(1, |s| s.first),
            |r| r.seq + 1,
        );
        let mut closed: BTreeMap<u64, PathBuf> = scan
            .segments
            .iter()
            .map(|s| (s.first, s.path.clone()))
            .collect();
        let (file, first, len) = reopen_tail(
            dir,
            id,
            &scan.segments,
            next_seq,
            &mut closed,
            &mut repaired,
        )?;
        let records_in_open = scan
            .records
            .iter()
            .rev()
            .take_while(|r| r.seq >= first)
            .count() as u64;
        let sessions = marks_at_open(seed, &scan.records);
        let (synced_tx, _) = tokio::sync::watch::channel(Synced {
            upto: next_seq - 1,
            failed: None,
        });
        let journal = Journal {
            dir: dir.to_path_buf(),
            id,
            fsync,
            segment_records: (log_span / 4).max(1),
            tail: Mutex::new(Tail {
                file: Arc::new(file),
                first,
                len,
                records: records_in_open,
                next_seq,
                closed,
                sessions,
                room: None,
                broken: None,
                shut: false,
                buf: Vec::new(),
                unacked: Vec::new(),
            }),
            written: Condvar::new(),
            synced: Mutex::new(Synced {
                upto: next_seq - 1,
                failed: None,
            }),
            synced_cv: Condvar::new(),
            synced_tx,
            closing: false.into(),
            counters,
            fail_syncs: false.into(),
            acks: Mutex::new(None),
        };
        Ok(Opened {
            journal,
            records: scan.records,
            damage,
            repaired,
        })
    }

    /// Writes batch `n` of session `id`; returns its sequence number once the OS has it
    /// (durable against a crash of the process; with fsync, see [`Journal::wait_synced`]).
    /// On failure nothing of it stays in the journal.
    pub(crate) fn append(&self, id: &SessionId, n: u64, body: &[u8]) -> Result<u64, JournalError> {
        let mut guard = lock(&self.tail);
        let t = &mut *guard;
        if let Some(why) = &t.broken {
            return Err(why.clone());
        }
        if t.shut {
            return Err(JournalError::Closed);
        }
        if t.records >= self.segment_records || t.len >= SEGMENT_BYTES {
            self.roll(t)?;
        }
        let seq = t.next_seq;
        let mut buf = std::mem::take(&mut t.buf);
        buf.clear();
        frame(&mut buf, seq, id, n, body);
        let written = match t.room {
            Some(room) if room < buf.len() as u64 => Err(io::Error::new(
                io::ErrorKind::StorageFull,
                "no space left on the device (capped)",
            )),
            _ => t.file.write_all_at(&buf, t.len),
        };
        if let Err(e) = written {
            // A partial record must not stay where the next one follows it.
            if let Err(e2) = t.file.set_len(t.len) {
                t.broken = Some(JournalError::UndoFailed(Arc::new(e2)));
            }
            t.buf = buf;
            return Err(JournalError::Write(Arc::new(e)));
        }
        if let Some(room) = &mut t.room {
            *room -= buf.len() as u64;
        }
        t.len += buf.len() as u64;
        t.records += 1;
        t.next_seq += 1;
        t.buf = buf;
        // A session deleted while this batch was on its way needs nothing.
        if let Some(m) = t.sessions.get_mut(id) {
            m.appended(n, seq);
        }
        if self.fsync {
            t.unacked.push((*id, n));
        }
        drop(guard);
        self.counters.commands.fetch_add(1, Ordering::Relaxed);
        self.counters
            .journal_appends
            .fetch_add(1, Ordering::Relaxed);
        if self.fsync {
            self.written.notify_one();
        } else {
            // `os`: acknowledged once the OS has it; the mark follows the record.
            self.mark(|a| a.acked(*id, n));
        }
        Ok(seq)
    }

    /// Closes the open segment and starts the next one.
    fn roll(&self, t: &mut Tail) -> Result<(), JournalError> {
        if self.fsync {
            // The syncer syncs the open segment only: what it has not synced here is synced
            // now, before anything lands in the next one. A failed sync may have lost what
            // was written: as in the syncer, the journal takes no more.
            if let Err(e) = self.sync(&t.file) {
                let why = JournalError::SyncFailed(Arc::new(e));
                t.broken = Some(why.clone());
                return Err(why);
            }
        }
        // A failure here (a full disk) leaves the open segment as it was; the next append
        // tries again (a half-made file is made anew, or read as empty at the next start).
        let file = create_segment(&self.dir, self.id, t.next_seq, self.fsync)
            .map_err(|e| JournalError::NewSegment(Arc::new(e)))?;
        let old = std::mem::replace(&mut t.file, Arc::new(file));
        if !self.fsync {
            // With `os` durability nothing waits for it; it is synced so that after a power
            // loss the older segments are whole (the newest one may lose its tail). Without a
            // thread for it, it is left to the OS.
            let _ = std::thread::Builder::new()
                .name("slamd-segment-sync".into())
                .spawn(move || {
                    let _ = old.sync_data();
                });
        }
        let path = self.dir.join(segment_name(t.first));
        t.closed.insert(t.first, path);
        t.first = t.next_seq;
        t.len = FILE_HEAD as u64;
        t.records = 0;
        Ok(())
    }

    /// Blocks until record `seq` is synced (fsync durability; at once otherwise).
    pub(crate) fn wait_synced(&self, seq: u64) -> Result<(), JournalError> {
        if !self.fsync {
            return Ok(());
        }
        let mut s = lock(&self.synced);
        loop {
            if s.upto >= seq {
                return Ok(());
            }
            if let Some(why) = &s.failed {
                return Err(why.clone());
            }
            s = self
                .synced_cv
                .wait(s)
                .unwrap_or_else(PoisonError::into_inner);
        }
    }

    /// Completes once record `seq` is synced (fsync durability; at once otherwise).
    pub(crate) fn synced(
        &self,
        seq: u64,
    ) -> impl std::future::Future<Output = Result<(), JournalError>> + Send + 'static {
        let rx = self.fsync.then(|| self.synced_tx.subscribe());
        async move {
            let Some(mut rx) = rx else {
                return Ok(());
            };
            let s = rx
                .wait_for(|s| s.upto >= seq || s.failed.is_some())
                .await
                .map_err(|_| JournalError::SyncerStopped)?
                .clone();
            match s.failed {
                Some(why) if s.upto < seq => Err(why),
                _ => Ok(()),
            }
        }
    }

    /// The syncer: syncs the open segment whenever records were written since its last sync,
    /// marks their batches acknowledged in the ledger and publishes how far it got (fsync
    /// durability); syncs the ledger when idle for 100 ms and every
    /// [`super::acks::SYNC_EVERY_GROUPS`] groups. With `os` durability it only syncs the
    /// ledger (every 100 ms when written). Runs until [`Journal::close`].
    pub(crate) fn sync_loop(&self) {
        loop {
            let work = {
                let mut t = lock(&self.tail);
                loop {
                    let done = lock(&self.synced).upto;
                    if self.fsync && t.next_seq - 1 > done && t.broken.is_none() {
                        break Some((
                            t.file.clone(),
                            t.next_seq - 1,
                            std::mem::take(&mut t.unacked),
                        ));
                    }
                    if self.closing.load(Ordering::Acquire) {
                        drop(t);
                        self.sync_acks();
                        return;
                    }
                    let (guard, waited) = self
                        .written
                        .wait_timeout(t, std::time::Duration::from_millis(100))
                        .unwrap_or_else(PoisonError::into_inner);
                    t = guard;
                    let idle = waited.timed_out()
                        && !(self.fsync && t.next_seq - 1 > lock(&self.synced).upto);
                    if idle && lock(&self.acks).as_ref().is_some_and(AckFile::unsynced) {
                        break None;
                    }
                }
            };
            let Some((file, target, unacked)) = work else {
                self.sync_acks();
                continue;
            };
            let r = self.sync(&file);
            let failed = r.err().map(|e| {
                let why = JournalError::SyncFailed(Arc::new(e));
                tracing::error!(error = %why, "journal sync failed");
                lock(&self.tail).broken = Some(why.clone());
                why
            });
            if failed.is_none() {
                // Durable: marked before anyone is told, so a mark never trails an answer
                // by more than the ledger's own sync.
                let due = self.mark(|a| {
                    for (id, n) in &unacked {
                        a.acked(*id, *n);
                    }
                    a.group_done()
                });
                if due == Some(true) {
                    self.sync_acks();
                }
            }
            let mut s = lock(&self.synced);
            match failed {
                None => {
                    self.counters.commits.fetch_add(1, Ordering::Relaxed);
                    s.upto = s.upto.max(target);
                }
                Some(why) => s.failed = Some(why),
            }
            let published = s.clone();
            drop(s);
            self.synced_cv.notify_all();
            self.synced_tx.send_replace(published);
        }
    }

    /// Updates the ledger (when recovery has installed it) and writes the change; returns
    /// what `f` returned. A failed write costs only the check it allows: warned, not fatal.
    fn mark<R>(&self, f: impl FnOnce(&mut AckFile) -> R) -> Option<R> {
        let mut guard = lock(&self.acks);
        let a = guard.as_mut()?;
        let r = f(a);
        if let Err(e) = a.flush() {
            tracing::warn!(error = %e, "the acknowledgement ledger could not be written; recovery checks against an older mark");
        }
        Some(r)
    }

    /// Writes and syncs the ledger.
    fn sync_acks(&self) {
        if let Some(a) = lock(&self.acks).as_mut() {
            if let Err(e) = a.sync() {
                tracing::warn!(error = %e, "the acknowledgement ledger could not be synced; recovery checks against an older mark");
            }
        }
    }

    /// Installs the ledger recovery settled on: from now on batches, creations and deletions
    /// are marked in it.
    pub(crate) fn install_acks(&self, acks: AckFile) {
        *lock(&self.acks) = Some(acks);
    }

    /// Marks session `id` deleted before its rows go (a deletion whose transaction then fails
    /// is undone with [`Journal::restore_ack`]); durable on return with fsync durability.
    /// Returns the mark it replaced.
    pub(crate) fn tombstone(&self, id: SessionId) -> Option<Ack> {
        let at = lock(&self.tail).next_seq;
        let prev = self.mark(|a| {
            let prev = a.get(&id);
            a.set(id, Ack::Deleted(at));
            prev
        });
        if self.fsync {
            self.sync_acks();
        }
        prev.flatten()
    }

    /// Puts back the mark a failed deletion replaced.
    pub(crate) fn restore_ack(&self, id: SessionId, prev: Option<Ack>) {
        if let Some(prev) = prev {
            self.mark(|a| a.set(id, prev));
        }
    }

    /// Makes the ledger's creations durable (fsync durability; written already with `os`).
    pub(crate) fn creations_done(&self) {
        if self.fsync {
            self.sync_acks();
        }
    }

    /// The first sequence number still in the journal.
    pub(crate) fn floor(&self) -> u64 {
        lock(&self.tail).floor()
    }

    /// Stops the syncer once it has synced everything written (it returns from
    /// [`Journal::sync_loop`]), and syncs the open segment.
    pub(crate) fn close(&self) {
        let file = {
            let mut t = lock(&self.tail);
            t.shut = true;
            t.file.clone()
        };
        self.closing.store(true, Ordering::Release);
        self.written.notify_all();
        let _ = file.sync_data();
    }

    /// Whether record `seq` is durable already (always, with `os` durability).
    pub(crate) fn is_synced(&self, seq: u64) -> bool {
        !self.fsync || lock(&self.synced).upto >= seq
    }

    /// A session was created (with a checkpoint after batch `upto`, for imports); its mark
    /// in the ledger is written (synced by [`Journal::creations_done`]).
    pub(crate) fn created(&self, id: SessionId, upto: Option<u64>) {
        {
            let mut t = lock(&self.tail);
            let m = t.sessions.entry(id).or_default();
            if let Some(upto) = upto {
                m.last_n = upto;
                m.checkpointed(upto);
            }
        }
        self.mark(|a| a.set(id, Ack::Live(upto.unwrap_or(0))));
    }

    /// A checkpoint of session `id` after batch `upto` is durable.
    pub(crate) fn checkpointed(&self, id: SessionId, upto: u64) {
        // A session deleted meanwhile needs nothing (as in `append`).
        if let Some(m) = lock(&self.tail).sessions.get_mut(&id) {
            m.checkpointed(upto);
        }
    }

    /// Session `id` is gone (deleted, or set aside): it needs no record any more.
    pub(crate) fn forget(&self, id: &SessionId) {
        lock(&self.tail).sessions.remove(id);
    }

    /// The first record any session needs.
    #[cfg(test)]
    fn low_water(&self) -> u64 {
        lock(&self.tail).low_water()
    }

    /// Sessions that need a record more than `span` records back.
    pub(crate) fn laggards(&self, span: u64) -> Vec<SessionId> {
        let t = lock(&self.tail);
        let limit = t.next_seq.saturating_sub(span);
        t.sessions
            .iter()
            .filter(|(_, m)| m.need_from().is_some_and(|s| s < limit))
            .map(|(id, _)| *id)
            .collect()
    }

    /// Records in the journal now (from the first kept segment on).
    pub(crate) fn records(&self) -> u64 {
        let t = lock(&self.tail);
        t.next_seq - t.floor()
    }

    /// Whether [`Journal::cut`] would delete a segment now.
    pub(crate) fn can_cut(&self) -> bool {
        let t = lock(&self.tail);
        // The oldest closed segment ends where the next one (or the open one) starts.
        let end = t.closed.keys().nth(1).copied().unwrap_or(t.first);
        let low = t.low_water();
        (!t.closed.is_empty() && end <= low) || (t.records > 0 && low >= t.next_seq)
    }

    /// Deletes the closed segments whose records are all below `below`; returns the records
    /// they held. The caller makes sure the checkpoints that replace them are durable first.
    /// When no session needs any record at all (every session deleted, or checkpointed and
    /// quiet), the open segment is closed first, so that it goes too: a deleted session's
    /// records do not wait for traffic that may never come.
    pub(crate) fn cut(&self, below: u64) -> Result<u64, JournalError> {
        let doomed: Vec<(u64, PathBuf, u64)> = {
            let mut guard = lock(&self.tail);
            let t = &mut *guard;
            let below = below.min(t.low_water());
            if t.records > 0 && below >= t.next_seq {
                // A failure (no room for a new segment) only keeps the open one.
                let _ = self.roll(t);
            }
            let firsts: Vec<u64> = t.closed.keys().copied().collect();
            let mut doomed = Vec::new();
            for (i, first) in firsts.iter().enumerate() {
                let end = firsts.get(i + 1).copied().unwrap_or(t.first);
                if end > below {
                    break;
                }
                let path = t.closed.remove(first).expect("listed");
                doomed.push((*first, path, end - first));
            }
            doomed
        };
        let mut records = 0;
        for (_, path, n) in doomed {
            std::fs::remove_file(&path).map_err(JournalError::io(&path))?;
            records += n;
        }
        Ok(records)
    }

    /// `fdatasync`, or the injected failure.
    fn sync(&self, file: &File) -> io::Result<()> {
        if self.fail_syncs.load(Ordering::Relaxed) {
            return Err(io::Error::other("input/output error (injected)"));
        }
        file.sync_data()
    }

    /// Fault injection: while `on`, every sync fails as on a failing disk (`EIO`).
    pub(crate) fn fail_syncs(&self, on: bool) {
        self.fail_syncs.store(on, Ordering::Relaxed);
    }

    /// Fault injection: `Some(bytes)` lets the journal grow by that many bytes more, as a
    /// disk with that much room would; `None` lifts the cap.
    pub(crate) fn limit(&self, room: Option<u64>) {
        lock(&self.tail).room = room;
    }
}
