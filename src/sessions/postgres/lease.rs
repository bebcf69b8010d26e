//! Leases: which node owns each session, under which epoch, until when (by the database's
//! clock). A node takes a session's lease in [`claim`] (a new epoch unless it holds it
//! already), renews every lease it holds in one statement every third of the TTL, and gives
//! them up at shutdown; every write checks the epoch (see [`super::writer`]).

use std::collections::HashSet;
use std::time::{Duration, Instant};

use tokio_postgres::Client;

use super::{Located, Shared};
use crate::sessions::registry::SessionId;

/// What [`claim`] found.
pub(super) enum Claimed {
    /// This node holds the lease under this epoch.
    Held(i64),
    /// Another node holds it and its lease is live.
    Elsewhere,
}

fn secs(d: Duration) -> f64 {
    d.as_secs_f64()
}

/// Takes (or confirms) session `id`'s lease for this node.
pub(super) async fn claim(
    c: &mut Client,
    id: &SessionId,
    node: &str,
    mine: Option<i64>,
    ttl: Duration,
) -> Result<Claimed, tokio_postgres::Error> {
    let key = id.as_bytes().as_slice();
    let tx = c.transaction().await?;
    let row = tx
        .query_opt(
            "SELECT node, epoch, expires_at > now() FROM slamd_leases WHERE session = $1 FOR UPDATE",
            &[&key],
        )
        .await?;
    let epoch = match row {
        None => {
            let r = tx
                .query_opt(
                    "INSERT INTO slamd_leases (session, node, epoch, expires_at)
                     VALUES ($1, $2, 1, now() + $3 * interval '1 second')
                     ON CONFLICT (session) DO NOTHING RETURNING epoch",
                    &[&key, &node, &secs(ttl)],
                )
                .await?;
            match r {
                Some(r) => r.get::<_, i64>(0),
                // Another node inserted it meanwhile: it is theirs.
                None => return Ok(Claimed::Elsewhere),
            }
        }
        Some(r) => {
            let (holder, epoch, live): (String, i64, bool) = (r.get(0), r.get(1), r.get(2));
            let same = holder == node && mine == Some(epoch);
            if live && holder != node {
                return Ok(Claimed::Elsewhere);
            }
            // This node's own live lease under an epoch it does not know is an earlier run of
            // this node's: a new epoch fences whatever that run may still write.
            let next = if same { epoch } else { epoch + 1 };
            tx.execute(
                "UPDATE slamd_leases SET node = $2, epoch = $3, expires_at = now() + $4 * interval '1 second'
                 WHERE session = $1",
                &[&key, &node, &next, &secs(ttl)],
            )
            .await?;
            next
        }
    };
    tx.commit().await?;
    Ok(Claimed::Held(epoch))
}

/// Renews every lease in `owned` still held under its epoch, and this node's heartbeat.
/// Returns the sessions renewed.
pub(super) async fn renew(
    c: &mut Client,
    shared: &Shared,
    owned: &[(SessionId, i64)],
) -> Result<HashSet<SessionId>, tokio_postgres::Error> {
    c.execute(
        "INSERT INTO slamd_nodes (id, advertise, heartbeat) VALUES ($1, $2, now())
         ON CONFLICT (id) DO UPDATE SET advertise = EXCLUDED.advertise, heartbeat = now()",
        &[&shared.node, &shared.advertise],
    )
    .await?;
    if owned.is_empty() {
        return Ok(HashSet::new());
    }
    let (ids, epochs) = columns(owned);
    let tx = c.transaction().await?;
    lock_in_order(&tx, &ids).await?;
    let rows = tx
        .query(
            "UPDATE slamd_leases l SET expires_at = now() + $3 * interval '1 second'
             FROM unnest($1::bytea[], $2::int8[]) AS o(session, epoch)
             WHERE l.session = o.session AND l.epoch = o.epoch AND l.node = $4
             RETURNING l.session",
            &[&ids, &epochs, &secs(shared.ttl), &shared.node],
        )
        .await?;
    tx.commit().await?;
    Ok(rows
        .into_iter()
        .filter_map(|r| SessionId::from_slice(&r.get::<_, Vec<u8>>(0)).ok())
        .collect())
}

/// The ids and epochs of `owned`, as the columns `unnest` takes.
fn columns(owned: &[(SessionId, i64)]) -> (Vec<&[u8]>, Vec<i64>) {
    owned
        .iter()
        .map(|(id, e)| (id.as_bytes().as_slice(), *e))
        .unzip()
}

/// Locks the lease rows `ids` in session order, the order the writer takes them in (`FOR
/// SHARE`, sorted): a renewal and a write transaction never wait for each other in a cycle.
async fn lock_in_order(
    tx: &tokio_postgres::Transaction<'_>,
    ids: &[&[u8]],
) -> Result<(), tokio_postgres::Error> {
    tx.execute(
        "SELECT 1 FROM slamd_leases WHERE session = ANY($1) ORDER BY session FOR NO KEY UPDATE",
        &[&ids],
    )
    .await
    .map(drop)
}

/// Ends the leases in `owned` now, so that other nodes may take the sessions at once.
pub(super) async fn release(
    c: &mut Client,
    node: &str,
    owned: &[(SessionId, i64)],
) -> Result<u64, tokio_postgres::Error> {
    let (ids, epochs) = columns(owned);
    let tx = c.transaction().await?;
    lock_in_order(&tx, &ids).await?;
    let n = tx
        .execute(
            "UPDATE slamd_leases l SET expires_at = now()
             FROM unnest($1::bytea[], $2::int8[]) AS o(session, epoch)
             WHERE l.session = o.session AND l.epoch = o.epoch AND l.node = $3",
            &[&ids, &epochs, &node],
        )
        .await?;
    tx.commit().await?;
    Ok(n)
}

/// Sessions but `held` whose lease lapsed (or that have none) or that `node` holds
/// (claimed, not yet recovered), oldest first, at most `limit`.
pub(super) async fn lapsed(
    c: &mut Client,
    node: &str,
    held: &[SessionId],
    limit: i64,
) -> Result<Vec<SessionId>, tokio_postgres::Error> {
    let held: Vec<&[u8]> = held.iter().map(|id| id.as_bytes().as_slice()).collect();
    let rows = c
        .query(
            "SELECT s.id FROM slamd_sessions s LEFT JOIN slamd_leases l ON l.session = s.id
             WHERE (l.session IS NULL OR l.expires_at <= now() OR l.node = $2)
               AND NOT (s.id = ANY($3))
             ORDER BY s.created_at, s.id LIMIT $1",
            &[&limit, &node, &held],
        )
        .await?;
    Ok(rows
        .into_iter()
        .filter_map(|r| SessionId::from_slice(&r.get::<_, Vec<u8>>(0)).ok())
        .collect())
}

/// Where session `id` is: `None` when no such session is stored.
pub(super) async fn locate(
    c: &mut Client,
    id: &SessionId,
) -> Result<Option<Located>, tokio_postgres::Error> {
    let row = c
        .query_opt(
            "SELECT s.owner, l.node, coalesce(l.expires_at > now(), false), n.advertise
             FROM slamd_sessions s
             LEFT JOIN slamd_leases l ON l.session = s.id
             LEFT JOIN slamd_nodes n ON n.id = l.node
             WHERE s.id = $1",
            &[&id.as_bytes().as_slice()],
        )
        .await?;
    Ok(row.map(|r| Located {
        owner: r.get(0),
        node: r.get(1),
        live: r.get(2),
        advertise: r.get(3),
    }))
}

/// Every stored session of `owner` (every session: `None`) and where it is, oldest first:
/// the cluster-wide listing.
pub(super) async fn placements(
    c: &mut Client,
    owner: Option<&str>,
) -> Result<Vec<(SessionId, Located)>, tokio_postgres::Error> {
    let rows = c
        .query(
            "SELECT s.id, s.owner, l.node, coalesce(l.expires_at > now(), false), n.advertise
             FROM slamd_sessions s
             LEFT JOIN slamd_leases l ON l.session = s.id
             LEFT JOIN slamd_nodes n ON n.id = l.node
             WHERE $1::text IS NULL OR s.owner = $1
             ORDER BY s.created_at, s.id",
            &[&owner],
        )
        .await?;
    Ok(rows
        .into_iter()
        .filter_map(|r| {
            let id = SessionId::from_slice(&r.get::<_, Vec<u8>>(0)).ok()?;
            Some((
                id,
                Located {
                    owner: r.get(1),
                    node: r.get(2),
                    live: r.get(3),
                    advertise: r.get(4),
                },
            ))
        })
        .collect())
}

/// The renewal loop: every third of the TTL, until the store closes.
pub(super) async fn keep(shared: std::sync::Arc<Shared>) {
    let every = shared.ttl / 3;
    loop {
        tokio::time::sleep(every).await;
        if shared.closed() {
            return;
        }
        let owned = shared.owned_now();
        let started = Instant::now();
        let renewed = match shared.client().await {
            Ok(mut g) => {
                let c = g.as_mut().expect("connected");
                let r = tokio::time::timeout(super::writer::OP_TIMEOUT, renew(c, &shared, &owned))
                    .await;
                shared.settle(&mut g, r)
            }
            Err(e) => Err(e),
        };
        match renewed {
            Ok(renewed) => {
                for (id, epoch) in owned {
                    if renewed.contains(&id) {
                        shared.renewed(id, epoch, started + shared.ttl);
                    } else {
                        tracing::warn!(session = %id, "this node's lease on the session was taken over by another node; it is dropped here");
                        shared.lose(id, epoch);
                    }
                }
            }
            Err(e) => tracing::warn!(error = %e, "leases not renewed: PostgreSQL unreachable"),
        }
    }
}
