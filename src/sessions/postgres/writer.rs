//! The writer task: every write of every session of this node (batches, creations,
//! checkpoints, deletions) goes through one queue, and what is queued while a transaction
//! runs goes into the next one (group commit). Each transaction first takes the lease rows of
//! the sessions it writes `FOR SHARE` and checks their epochs (fencing): a takeover's
//! `UPDATE` of the row waits for it, and once the takeover has committed, no write of the old
//! epoch gets through.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;

use tokio_postgres::{Client, Transaction};

use super::{unavailable, Shared};
use crate::sessions::journal::body_crc;
use crate::sessions::registry::SessionId;
pub(super) use crate::sessions::store::{chunk_crc, session_crc};
use crate::sessions::store::{CheckpointRecord, StoreError};

/// Most writes one transaction takes: bounds a group's latency under a flood.
const MAX_GROUP: usize = 1024;
/// A transaction that takes longer than this is given up and its connection dropped (a
/// network that stopped answering without closing).
pub(super) const OP_TIMEOUT: Duration = Duration::from_secs(10);

/// What a job writes.
pub(super) enum Write {
    /// Batch `n`, encoded, with its checksum.
    Batch { n: u64, body: Vec<u8>, crc: i64 },
    /// A new session (with its first checkpoint, for an import).
    Create {
        created_at: f64,
        spec: Vec<u8>,
        crc: i64,
        owner: Option<String>,
        /// Most sessions `owner` may have over the whole cluster (`None`: no limit).
        quota: Option<i64>,
        checkpoint: Option<CheckpointRecord>,
    },
    /// A checkpoint; the log and trajectory before the older kept one go.
    Checkpoint(CheckpointRecord),
    /// The session and everything it stored, and its lease.
    Delete,
}

/// Where a job's result goes.
pub(super) enum Reply {
    /// A blocked thread.
    Blocking(std::sync::mpsc::SyncSender<Result<(), StoreError>>),
    /// A task.
    Async(tokio::sync::oneshot::Sender<Result<(), StoreError>>),
}

impl Reply {
    fn send(self, r: Result<(), StoreError>) {
        match self {
            Self::Blocking(tx) => drop(tx.send(r)),
            Self::Async(tx) => drop(tx.send(r)),
        }
    }
}

/// One queued write of session `id`, made under lease epoch `epoch`.
pub(super) struct Job {
    pub(super) id: SessionId,
    pub(super) epoch: i64,
    pub(super) write: Write,
    pub(super) reply: Reply,
}

/// Runs until the queue closes.
pub(super) async fn run(shared: Arc<Shared>, mut rx: tokio::sync::mpsc::UnboundedReceiver<Job>) {
    let mut client: Option<Client> = None;
    while let Some(first) = rx.recv().await {
        let mut group = vec![first];
        while group.len() < MAX_GROUP {
            match rx.try_recv() {
                Ok(j) => group.push(j),
                Err(_) => break,
            }
        }
        let results = commit(&shared, &mut client, &group).await;
        for (job, r) in group.into_iter().zip(results) {
            if matches!(r, Err(StoreError::Fenced { .. })) {
                shared.lose(job.id, job.epoch);
            }
            job.reply.send(r);
        }
    }
}

/// Commits `group` in one transaction; a group that fails for a reason other than the
/// connection is retried one write at a time, so one bad write cannot fail its neighbours.
async fn commit(
    shared: &Shared,
    client: &mut Option<Client>,
    group: &[Job],
) -> Vec<Result<(), StoreError>> {
    let all = |e: StoreError| group.iter().map(|_| Err(e.clone())).collect();
    let c = match shared.ensure(client).await {
        Ok(c) => c,
        Err(e) => return all(e),
    };
    match tokio::time::timeout(
        OP_TIMEOUT,
        transact(
            c,
            group,
            shared.chunk.load(std::sync::atomic::Ordering::Relaxed),
        ),
    )
    .await
    {
        Ok(Ok(results)) => {
            shared.reachable(true);
            shared
                .counters
                .commits
                .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            results
        }
        Err(_) => {
            *client = None;
            shared.reachable(false);
            all(unavailable("PostgreSQL did not answer in time"))
        }
        Ok(Err(e)) if c.is_closed() || group.len() == 1 => {
            if c.is_closed() {
                *client = None;
                shared.reachable(false);
            }
            tracing::error!(error = %e, "PostgreSQL write failed");
            all(unavailable(e))
        }
        Ok(Err(_)) => {
            let mut out = Vec::with_capacity(group.len());
            for job in group {
                let one = std::slice::from_ref(job);
                let r = match client.as_mut() {
                    None => Err(unavailable("the connection to PostgreSQL was lost")),
                    Some(c) => match tokio::time::timeout(
                        OP_TIMEOUT,
                        transact(
                            c,
                            one,
                            shared.chunk.load(std::sync::atomic::Ordering::Relaxed),
                        ),
                    )
                    .await
                    {
                        Ok(Ok(mut r)) => r.pop().unwrap_or(Ok(())),
                        Ok(Err(e)) => {
                            tracing::error!(session = %job.id, error = %e, "PostgreSQL write failed");
                            if c.is_closed() {
                                *client = None;
                            }
                            Err(unavailable(e))
                        }
                        Err(_) => {
                            *client = None;
                            Err(unavailable("PostgreSQL did not answer in time"))
                        }
                    },
                };
                out.push(r);
            }
            out
        }
    }
}

/// The batches of a group waiting to be inserted, as columns.
#[derive(Default)]
struct Batches<'a> {
    ids: Vec<&'a [u8]>,
    ns: Vec<i64>,
    bodies: Vec<&'a [u8]>,
    crcs: Vec<i64>,
}

impl<'a> Batches<'a> {
    /// Inserts what is pending. A batch number already there is one whose earlier commit was
    /// never acknowledged (its outcome unknown: the connection went): replaced.
    async fn flush(&mut self, tx: &Transaction<'_>) -> Result<(), tokio_postgres::Error> {
        if self.ids.is_empty() {
            return Ok(());
        }
        tx.execute(
            "INSERT INTO slamd_batches (session, n, body, crc)
             SELECT * FROM unnest($1::bytea[], $2::int8[], $3::bytea[], $4::int8[])
             ON CONFLICT (session, n) DO UPDATE SET body = EXCLUDED.body, crc = EXCLUDED.crc",
            &[&self.ids, &self.ns, &self.bodies, &self.crcs],
        )
        .await?;
        *self = Self::default();
        Ok(())
    }
}

/// One transaction over `group`: the epochs checked, then every write in order.
async fn transact(
    client: &mut Client,
    group: &[Job],
    chunk: usize,
) -> Result<Vec<Result<(), StoreError>>, tokio_postgres::Error> {
    let tx = client.transaction().await?;
    let mut ids: Vec<&[u8]> = group.iter().map(|j| j.id.as_bytes().as_slice()).collect();
    ids.sort_unstable();
    ids.dedup();
    let epochs: HashMap<Vec<u8>, i64> = tx
        .query(
            "SELECT session, epoch FROM slamd_leases WHERE session = ANY($1) ORDER BY session FOR SHARE",
            &[&ids],
        )
        .await?
        .into_iter()
        .map(|r| (r.get::<_, Vec<u8>>(0), r.get::<_, i64>(1)))
        .collect();
    let mut out = Vec::with_capacity(group.len());
    let mut batches = Batches::default();
    for job in group {
        let key = job.id.as_bytes().as_slice();
        if epochs.get(key) != Some(&job.epoch) {
            out.push(Err(StoreError::Fenced { id: job.id }));
            continue;
        }
        if let Write::Create {
            owner: Some(owner),
            quota: Some(limit),
            ..
        } = &job.write
        {
            if owner_full(&tx, owner, *limit).await? {
                // The lease claimed for it goes too: there is no session to own.
                tx.execute("DELETE FROM slamd_leases WHERE session = $1", &[&key])
                    .await?;
                out.push(Err(StoreError::OwnerQuota {
                    limit: usize::try_from(*limit).unwrap_or(usize::MAX),
                }));
                continue;
            }
        }
        out.push(Ok(()));
        match &job.write {
            Write::Batch { n, body, crc } => {
                batches.ids.push(key);
                batches.ns.push(*n as i64);
                batches.bodies.push(body);
                batches.crcs.push(*crc);
            }
            Write::Create {
                created_at,
                spec,
                crc,
                owner,
                checkpoint,
                ..
            } => {
                batches.flush(&tx).await?;
                tx.execute(
                    "INSERT INTO slamd_sessions (id, created_at, spec, crc, owner) VALUES ($1, $2, $3, $4, $5)",
                    &[&key, created_at, spec, crc, owner],
                )
                .await?;
                if let Some(c) = checkpoint {
                    write_checkpoint(&tx, &job.id, c, chunk).await?;
                }
            }
            Write::Checkpoint(c) => {
                batches.flush(&tx).await?;
                write_checkpoint(&tx, &job.id, c, chunk).await?;
            }
            Write::Delete => {
                batches.flush(&tx).await?;
                tx.execute("DELETE FROM slamd_sessions WHERE id = $1", &[&key])
                    .await?;
                tx.execute("DELETE FROM slamd_leases WHERE session = $1", &[&key])
                    .await?;
            }
        }
    }
    batches.flush(&tx).await?;
    tx.commit().await?;
    Ok(out)
}

/// Whether `owner` already has `limit` sessions, cluster-wide. The advisory lock (held to the
/// end of the transaction) serialises the creations of one owner on every node, so two nodes
/// cannot both see room for the last one.
async fn owner_full(
    tx: &Transaction<'_>,
    owner: &str,
    limit: i64,
) -> Result<bool, tokio_postgres::Error> {
    tx.execute(
        "SELECT pg_advisory_xact_lock($1::int4, hashtext($2))",
        &[&OWNER_LOCK, &owner],
    )
    .await?;
    let n: i64 = tx
        .query_one(
            "SELECT count(*) FROM slamd_sessions WHERE owner = $1",
            &[&owner],
        )
        .await?
        .get(0);
    Ok(n >= limit)
}

/// The first key of the per-owner advisory locks (any constant of our own).
const OWNER_LOCK: i32 = 0x51a4;

/// Stores a checkpoint in parts of at most `chunk` bytes with its trajectory segment, and
/// keeps the two newest checkpoints and the log after the older one.
async fn write_checkpoint(
    tx: &Transaction<'_>,
    id: &SessionId,
    c: &CheckpointRecord,
    chunk: usize,
) -> Result<(), tokio_postgres::Error> {
    let key = id.as_bytes().as_slice();
    let upto = c.upto as i64;
    tx.execute(
        "DELETE FROM slamd_checkpoints WHERE session = $1 AND upto = $2",
        &[&key, &upto],
    )
    .await?;
    let parts: Vec<&[u8]> = if c.body.is_empty() {
        vec![&[][..]]
    } else {
        c.body.chunks(chunk.max(1)).collect()
    };
    let count = parts.len() as i32;
    for (part, body) in parts.into_iter().enumerate() {
        let sum = i64::from(chunk_crc(id, c.upto, part as u64, body));
        tx.execute(
            "INSERT INTO slamd_checkpoints (session, upto, part, parts, body, crc) VALUES ($1, $2, $3, $4, $5, $6)",
            &[&key, &upto, &(part as i32), &count, &body, &sum],
        )
        .await?;
    }
    if let Some((first, last, body)) = &c.segment {
        let sum = i64::from(body_crc(id, *first, body));
        tx.execute(
            "INSERT INTO slamd_trajectory (session, first, last, body, crc) VALUES ($1, $2, $3, $4, $5)
             ON CONFLICT (session, first) DO UPDATE SET last = EXCLUDED.last, body = EXCLUDED.body, crc = EXCLUDED.crc",
            &[&key, &(*first as i64), &(*last as i64), body, &sum],
        )
        .await?;
    }
    tx.execute(
        "DELETE FROM slamd_trajectory WHERE session = $1 AND last < $2",
        &[&key, &(c.keep_from as i64)],
    )
    .await?;
    let older: Option<i64> = tx
        .query_opt(
            "SELECT DISTINCT upto FROM slamd_checkpoints WHERE session = $1 ORDER BY upto DESC OFFSET 1 LIMIT 1",
            &[&key],
        )
        .await?
        .map(|r| r.get(0));
    if let Some(older) = older {
        tx.execute(
            "DELETE FROM slamd_checkpoints WHERE session = $1 AND upto < $2",
            &[&key, &older],
        )
        .await?;
        tx.execute(
            "DELETE FROM slamd_batches WHERE session = $1 AND n <= $2",
            &[&key, &older],
        )
        .await?;
    }
    Ok(())
}
