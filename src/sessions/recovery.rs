//! Recovery at start, through [`SessionStore`] alone: every stored session comes back from
//! its newest usable checkpoint plus the log after it, checked against the backend's record of
//! what was acknowledged; a session whose data are damaged fails on its own.

use std::collections::{HashMap, HashSet};
use std::sync::Arc;
use std::time::{Duration, Instant, UNIX_EPOCH};

use super::damage::{Damage, Unrecoverable};
use super::registry::{Counters, FailedSession, Limits, RecoveryReport, SessionId, ShortSession};
use super::session::{Checkpoint, Session};
use super::storage::SessionStore;
use super::store::{Ack, AcksAtOpen, LoggedBatch, OpenError, Store, StoreError, StoredSession};

/// The sessions recovery brought back, those it could not, and what it found.
pub(crate) type Recovered = (
    HashMap<SessionId, Arc<Session>>,
    HashMap<SessionId, FailedSession>,
    RecoveryReport,
);

/// Recovers every session `store` holds (see [`super::Registry::open`]); `t0` is when the
/// store was opened.
pub(crate) fn recover_all(
    store: &Arc<dyn SessionStore>,
    limits: Limits,
    counters: &Arc<Counters>,
    t0: Instant,
) -> Result<Recovered, StoreError> {
    let open_error = |reason: OpenError| StoreError::Open {
        path: store.path().to_path_buf(),
        reason,
    };
    let logs = store.logs().map_err(|e| open_error(OpenError::Log(e)))?;
    let rows = store.sessions()?;
    let acks = marks(store.acks_at_open());
    let known: HashSet<SessionId> = rows.iter().map(|r| r.id).collect();
    let lost = lost_sessions(acks.as_ref(), &known);
    if !lost.is_empty() && store.acks_when_durable() {
        return Err(open_error(OpenError::SessionsLost(lost)));
    }
    for id in &lost {
        tracing::error!(session = %id,
            "an acknowledged session is missing from the database (it lost its newest transactions: a power loss with os durability, or its WAL deleted or damaged); it cannot be served");
    }
    let mut run = Run {
        store,
        limits,
        counters,
        sessions: HashMap::new(),
        failed: HashMap::new(),
        settled: Vec::new(),
        redo: Vec::new(),
        short: Vec::new(),
        replayed: 0,
    };
    for row in rows {
        let ack = acks.as_ref().and_then(|a| a.get(&row.id)).copied();
        let log = logs.get(&row.id).map_or(&[][..], Vec::as_slice);
        run.row(row, ack, log);
    }
    store
        .settle_acks(run.settled, acks.as_ref(), &known)
        .map_err(open_error)?;
    for id in &run.redo {
        store.delete(*id)?;
    }
    // A long replay now means a long one at the next start too: checkpoint those.
    for s in run.sessions.values() {
        if s.finish_recovery().unwrap_or(0) >= store.snapshot_every() {
            let _ = s.checkpoint_if_dirty();
        }
    }
    let report = RecoveryReport {
        sessions: run.sessions.len(),
        failed: run.failed.len(),
        batches_replayed: run.replayed,
        elapsed: t0.elapsed(),
        short: run.short,
        lost,
        deletions_redone: run.redo.len(),
    };
    tracing::info!(
        path = %store.path().display(),
        sessions = report.sessions,
        failed = report.failed,
        recovered_short = report.short.len(),
        lost = report.lost.len(),
        batches_replayed = report.batches_replayed,
        ms = report.elapsed.as_secs_f64() * 1e3,
        "sessions recovered"
    );
    Ok((run.sessions, run.failed, report))
}

/// Every session's mark, when the backend tracks them.
fn marks(found: AcksAtOpen) -> Option<HashMap<SessionId, Ack>> {
    match found {
        AcksAtOpen::Marks { acks, damaged } => {
            if damaged > 0 {
                tracing::error!(slots = damaged,
                    "marks in the acknowledgement ledger fail their checksum; those sessions are not checked");
            }
            Some(acks)
        }
        AcksAtOpen::Untracked { reset } => {
            if reset {
                tracing::warn!("the acknowledgement ledger was emptied: this start does not check how far sessions were acknowledged");
            }
            None
        }
    }
}

/// Sessions acknowledged as live that the database does not have, in id order.
fn lost_sessions(
    acks: Option<&HashMap<SessionId, Ack>>,
    known: &HashSet<SessionId>,
) -> Vec<SessionId> {
    let mut lost: Vec<SessionId> = acks
        .into_iter()
        .flatten()
        .filter(|(id, a)| matches!(a, Ack::Live(_)) && !known.contains(id))
        .map(|(id, _)| *id)
        .collect();
    lost.sort();
    lost
}

/// One recovery in progress.
struct Run<'a> {
    store: &'a Arc<dyn SessionStore>,
    limits: Limits,
    counters: &'a Arc<Counters>,
    sessions: HashMap<SessionId, Arc<Session>>,
    failed: HashMap<SessionId, FailedSession>,
    /// What the ledger holds from now on.
    settled: Vec<(SessionId, Ack)>,
    /// Deleted sessions whose rows came back, to delete again.
    redo: Vec<SessionId>,
    short: Vec<ShortSession>,
    replayed: u64,
}

impl Run<'_> {
    /// Recovers one stored session (or deletes it again, or fails it).
    fn row(&mut self, row: StoredSession, ack: Option<Ack>, log: &[LoggedBatch]) {
        if let Some(Ack::Deleted(at)) = ack {
            tracing::info!(session = %row.id,
                "a deleted session's rows came back (the database lost its deletion); deleted again");
            self.settled.push((row.id, Ack::Deleted(at)));
            self.redo.push(row.id);
            return;
        }
        if let Err(e) = self.store.claim(row.id) {
            // Routine on a shared store (another node's session); never on the embedded one.
            tracing::debug!(session = %row.id, error = %e, "another node owns this session; not recovered here");
            return;
        }
        let name = row.spec.as_ref().ok().and_then(|s| s.0.name.clone());
        // A shared backend's log is read only now that the lease is ours.
        let own_log = self.store.session_log(&row.id);
        let log = match &own_log {
            Some(Ok(l)) => l.as_slice(),
            _ => log,
        };
        let recovered = match &own_log {
            Some(Err(e)) => Err(Unrecoverable(vec![e.clone()])),
            _ => recover(self.store, &row, log, self.limits, self.counters),
        }
        .and_then(|r| self.check_acked(&row, name.clone(), ack, r));
        match recovered {
            Ok((s, n, last)) => {
                self.replayed += n;
                // A stored session comes back whatever the budget says.
                s.charge_recovered();
                self.sessions.insert(row.id, s);
                self.settled.push((row.id, Ack::Live(last)));
            }
            Err(reason) => {
                tracing::error!(session = %row.id, %reason,
                    "session could not be recovered; its data are kept on disk, it is not served");
                if let Err(e) = self.store.set_aside(&row.id, log) {
                    tracing::warn!(session = %row.id, error = %e,
                        "its log records could not be set aside; they hold the log back");
                }
                self.settled.push((row.id, ack.unwrap_or(Ack::Live(0))));
                let created_at =
                    UNIX_EPOCH + Duration::try_from_secs_f64(row.created_at).unwrap_or_default();
                let failed = FailedSession {
                    id: row.id,
                    name,
                    created_at,
                    reason,
                    owner: row.owner.clone(),
                };
                self.failed.insert(row.id, failed);
            }
        }
    }

    /// A recovered session against its acknowledged mark: short of it, it fails when batches
    /// were acknowledged only once durable, and is served but reported otherwise.
    fn check_acked(
        &mut self,
        row: &StoredSession,
        name: Option<String>,
        ack: Option<Ack>,
        r: (Arc<Session>, u64, u64),
    ) -> Result<(Arc<Session>, u64, u64), Unrecoverable> {
        let Some(Ack::Live(acked)) = ack else {
            return Ok(r);
        };
        if r.2 >= acked {
            return Ok(r);
        }
        if self.store.acks_when_durable() {
            return Err(Damage::AcknowledgedLost {
                acknowledged: acked,
                recovered: r.2,
            }
            .into());
        }
        tracing::warn!(session = %row.id, batches_lost = acked - r.2,
            acknowledged = acked, recovered = r.2,
            "session came back short of what was acknowledged (os durability: a power loss, or damage to the journal); served from there");
        self.short.push(ShortSession {
            id: row.id,
            name,
            acknowledged: acked,
            recovered: r.2,
        });
        Ok(r)
    }
}

/// Takes over one session a shared backend holds (its lease already claimed): its row, its
/// newest usable checkpoint and its log after it, read now. `Ok(None)`: no such session.
pub(crate) fn recover_one(
    store: &Arc<dyn SessionStore>,
    id: &SessionId,
    limits: Limits,
    counters: &Arc<Counters>,
) -> Result<Option<(Arc<Session>, StoredSession)>, Unrecoverable> {
    let row = match store.session(id) {
        Ok(Some(row)) => row,
        Ok(None) => return Ok(None),
        Err(e) => return Err(Unrecoverable(vec![Damage::Database(e.to_string())])),
    };
    let log = match store.session_log(id) {
        Some(Ok(log)) => log,
        Some(Err(e)) => return Err(Unrecoverable(vec![e])),
        None => Vec::new(),
    };
    let (s, replayed, _) = recover(store, &row, &log, limits, counters)?;
    let _ = s.finish_recovery();
    if replayed >= store.snapshot_every() {
        let _ = s.checkpoint_if_dirty();
    }
    Ok(Some((s, row)))
}

/// Rebuilds one stored session: its newest checkpoint that restores and whose log after it
/// replays, else the next older one, else its initial state and the whole log. Returns the
/// session, the number of batches replayed and the last batch it holds, or every reason it
/// could not be rebuilt.
fn recover(
    store: &Arc<dyn SessionStore>,
    row: &StoredSession,
    log: &[LoggedBatch],
    limits: Limits,
    counters: &Arc<Counters>,
) -> Result<(Arc<Session>, u64, u64), Unrecoverable> {
    let (spec, fleet) = row.spec.clone()?;
    // The server's landmark cap may have dropped since; the session already exists.
    spec.validate(usize::MAX)
        .and_then(|()| fleet.validate())
        .map_err(|e| Damage::SpecInvalid(e.to_string()))?;
    let created_at = UNIX_EPOCH + Duration::try_from_secs_f64(row.created_at).unwrap_or_default();
    let mut problems = Vec::new();
    let mut candidates: Vec<(u64, Option<Checkpoint>)> = Vec::new();
    // Checkpoints need the trajectory segments; the initial state does not.
    let points = store.trajectory(&row.id).unwrap_or_else(|e| {
        problems.push(e);
        Vec::new()
    });
    let checkpoints = if problems.is_empty() {
        store.checkpoints(&row.id)?
    } else {
        Vec::new()
    };
    for (upto, c) in checkpoints {
        match c {
            Ok(mut c) if c.batches == upto => {
                c.trajectory = points
                    .iter()
                    .filter(|p| p.index < c.next_index)
                    .copied()
                    .collect();
                candidates.push((upto, Some(c)));
            }
            Ok(_) => problems.push(Damage::CheckpointMislabelled(upto)),
            Err(e) => problems.push(e),
        }
    }
    candidates.push((0, None));
    for (upto, c) in candidates {
        let s = match Session::restored(
            row.id,
            spec.clone(),
            fleet.clone(),
            created_at,
            limits,
            counters.clone(),
            Some(store.clone()),
            c,
        ) {
            Ok(s) => s.owned_by(row.owner.clone()),
            Err(e) => {
                problems.push(Damage::CheckpointUnrestorable {
                    upto,
                    error: e.to_string(),
                });
                continue;
            }
        };
        match Store::replay(&row.id, log, upto, |n, steps, flush| {
            s.replay(n, &steps, flush).map_err(Box::new)
        }) {
            Ok(last) => {
                if !problems.is_empty() {
                    tracing::warn!(session = %row.id, problems = %Unrecoverable(problems),
                        "recovered from an older state after skipping damaged records");
                }
                return Ok((Arc::new(s), last - upto, last));
            }
            Err(e) => problems.push(Damage::Replay {
                upto,
                damage: Box::new(e),
            }),
        }
    }
    Err(Unrecoverable(problems))
}
