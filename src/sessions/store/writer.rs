//! The writer thread (creations, checkpoints, deletions grouped into one SQLite
//! transaction) and the housekeeping thread (WAL checkpoints, journal truncation).

use super::*;

/// A change to the database.
pub(super) enum Op {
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

/// Where a command's result goes.
pub(super) enum Reply {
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
pub(super) struct Job {
    pub(super) op: Op,
    pub(super) reply: Reply,
}

/// Most commands one transaction takes: bounds a group's latency under a flood.
pub(super) const MAX_GROUP: usize = 1024;

/// The connection, behind one lock.
pub(super) struct Db {
    pub(super) conn: Connection,
    /// The log's bookkeeping, told of what each commit changed.
    pub(super) journal: Arc<Journal>,
    /// Wakes the housekeeper; `None` once closing.
    pub(super) chores: Option<mpsc::Sender<Chore>>,
    /// The commit count when a WAL checkpoint was last asked for.
    pub(super) checkpointed_at: u64,
    /// Largest checkpoint row ([`CHECKPOINT_CHUNK`]; smaller in tests).
    pub(super) chunk: usize,
}

/// Work for the housekeeping thread.
pub(super) enum Chore {
    /// Copy the WAL into the database.
    WalCheckpoint,
    /// Delete the journal segments no session needs (once the checkpoints are synced).
    Cut,
}

/// What a committed command changed in the log's bookkeeping.
pub(super) enum Effect {
    None,
    Created(SessionId, Option<u64>),
    Checkpointed(SessionId, u64),
    Deleted(SessionId),
}

/// The writer thread: takes every queued command, commits them in one transaction, answers
/// each; ends when the queue's sender is dropped and nothing is left.
pub(super) fn write_loop(
    rx: &mpsc::Receiver<Job>,
    conn: &Mutex<Option<Db>>,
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

/// The housekeeping thread: WAL checkpoints on its own connection (PASSIVE: it waits for
/// nobody, and commits go on meanwhile), and journal truncation. With `os` durability a cut
/// follows a WAL checkpoint, whose sync makes the checkpoints that replace the cut records
/// durable first; with fsync they are already. Ends when the queue's sender is dropped.
pub(super) fn housekeeping(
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
pub(super) fn commit(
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

/// One transaction over `ops`; the log's bookkeeping follows only once it is committed.
/// BEGIN and COMMIT are cached statements: rusqlite's `Transaction` parses them anew every
/// time, which showed in profiles of small batches.
///
/// A deletion is marked in the acknowledgement ledger (its tombstone, durable with fsync)
/// before its rows go, so a deletion SQLite loses (its WAL gone) is still done at the next
/// start; a transaction that fails puts the old marks back.
pub(super) fn transaction(db: &mut Db, ops: &[&Op]) -> Result<(), StoreError> {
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

pub(super) fn exec(c: &Connection, op: &Op, chunk: usize) -> rusqlite::Result<Effect> {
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
/// checkpoint did before chunks (the embedded and the PostgreSQL store alike).
pub(crate) fn chunk_crc(id: &SessionId, upto: u64, part: u64, chunk: &[u8]) -> u32 {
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
pub(super) fn chunks(body: &[u8], chunk: usize) -> Vec<&[u8]> {
    if body.is_empty() {
        return vec![body];
    }
    body.chunks(chunk.max(1)).collect()
}

pub(super) fn put_checkpoint(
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
