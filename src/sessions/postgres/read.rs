//! What recovery reads back from PostgreSQL, each record checked against its CRC, with what
//! is wrong typed as [`Damage`] (as the embedded store does).

use tokio_postgres::Client;

use super::writer::{chunk_crc, session_crc};
use crate::sessions::codec;
use crate::sessions::damage::Damage;
use crate::sessions::journal::body_crc;
use crate::sessions::registry::SessionId;
use crate::sessions::session::TrajectoryPoint;
use crate::sessions::store::{LoggedBatch, StoredCheckpoint, StoredSession};

type PgResult<T> = Result<T, tokio_postgres::Error>;

/// A checkpoint being put together: its `upto`, parts seen, parts it says it has, bytes.
type Assembly = (u64, i32, i32, Result<Vec<u8>, Damage>);

/// The session rows (all, or `only` that one), oldest first.
pub(super) async fn sessions(
    c: &mut Client,
    only: Option<SessionId>,
) -> PgResult<Vec<StoredSession>> {
    let rows = match only {
        None => {
            c.query(
                "SELECT id, created_at, spec, crc, owner FROM slamd_sessions ORDER BY created_at, id",
                &[],
            )
            .await?
        }
        Some(id) => {
            c.query(
                "SELECT id, created_at, spec, crc, owner FROM slamd_sessions WHERE id = $1",
                &[&id.as_bytes().as_slice()],
            )
            .await?
        }
    };
    let mut out = Vec::with_capacity(rows.len());
    for r in rows {
        let Ok(id) = SessionId::from_slice(&r.get::<_, Vec<u8>>(0)) else {
            tracing::error!("a session row has a malformed id; skipped");
            continue;
        };
        let created_at: f64 = r.get(1);
        let spec: Vec<u8> = r.get(2);
        let sum: i64 = r.get(3);
        let owner: Option<String> = r.get(4);
        let spec = if i64::from(session_crc(&id, created_at, &spec, owner.as_deref())) != sum {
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
}

/// A session's checkpoints, newest first, each put together from its parts and decoded.
pub(super) async fn checkpoints(
    c: &mut Client,
    id: SessionId,
) -> PgResult<Result<Vec<StoredCheckpoint>, Damage>> {
    let rows = c
        .query(
            "SELECT upto, part, parts, body, crc FROM slamd_checkpoints WHERE session = $1
             ORDER BY upto DESC, part",
            &[&id.as_bytes().as_slice()],
        )
        .await?;
    let mut out: Vec<StoredCheckpoint> = Vec::new();
    let mut acc: Option<Assembly> = None;
    let finish = |(upto, seen, parts, bytes): Assembly| {
        let c = bytes
            .and_then(|b| {
                if seen == parts {
                    Ok(b)
                } else {
                    Err(Damage::CheckpointIncomplete {
                        upto,
                        seen: i64::from(seen),
                        parts: i64::from(parts),
                    })
                }
            })
            .and_then(|b| {
                codec::decode_checkpoint(&b)
                    .map_err(|error| Damage::CheckpointUndecodable { upto, error })
            });
        (upto, c)
    };
    for r in rows {
        let upto = r.get::<_, i64>(0) as u64;
        let (part, parts): (i32, i32) = (r.get(1), r.get(2));
        let body: Vec<u8> = r.get(3);
        let sum: i64 = r.get(4);
        if acc.as_ref().is_some_and(|a| a.0 != upto) {
            out.extend(acc.take().map(finish));
        }
        let a = acc.get_or_insert_with(|| (upto, 0, parts, Ok(Vec::new())));
        let Ok(bytes) = &mut a.3 else { continue };
        if part != a.1 || parts != a.2 {
            a.3 = Err(Damage::CheckpointPartOutOfPlace {
                upto,
                part: i64::from(part),
                parts: i64::from(parts),
            });
        } else if i64::from(chunk_crc(&id, upto, part as u64, &body)) != sum {
            a.3 = Err(Damage::CheckpointChecksum {
                upto,
                part: (parts != 1).then_some(i64::from(part)),
            });
        } else {
            bytes.extend_from_slice(&body);
            a.1 += 1;
        }
    }
    out.extend(acc.map(finish));
    Ok(Ok(out))
}

/// A session's stored trajectory points, oldest first.
pub(super) async fn trajectory(
    c: &mut Client,
    id: SessionId,
) -> PgResult<Result<Vec<TrajectoryPoint>, Damage>> {
    let rows = c
        .query(
            "SELECT first, body, crc FROM slamd_trajectory WHERE session = $1 ORDER BY first",
            &[&id.as_bytes().as_slice()],
        )
        .await?;
    let mut points: Vec<TrajectoryPoint> = Vec::new();
    for r in rows {
        let first = r.get::<_, i64>(0) as u64;
        let body: Vec<u8> = r.get(1);
        let sum: i64 = r.get(2);
        if i64::from(body_crc(&id, first, &body)) != sum {
            return Ok(Err(Damage::TrajectoryChecksum(first)));
        }
        let seg = match codec::decode_points(&body) {
            Ok(s) => s,
            Err(error) => return Ok(Err(Damage::TrajectoryUndecodable { first, error })),
        };
        let after = points.last().map(|p| p.index);
        if seg.first().map(|p| p.index) != Some(first)
            || seg.windows(2).any(|w| w[0].index >= w[1].index)
            || after.is_some_and(|a| a >= first)
        {
            return Ok(Err(Damage::TrajectoryOutOfOrder(first)));
        }
        points.extend(seg);
    }
    Ok(Ok(points))
}

/// A session's logged batches, in order (checked as they are replayed).
pub(super) async fn log(
    c: &mut Client,
    id: SessionId,
) -> PgResult<Result<Vec<LoggedBatch>, Damage>> {
    let rows = c
        .query(
            "SELECT n, body, crc FROM slamd_batches WHERE session = $1 ORDER BY n",
            &[&id.as_bytes().as_slice()],
        )
        .await?;
    Ok(Ok(rows
        .into_iter()
        .map(|r| LoggedBatch::stored(r.get::<_, i64>(0) as u64, r.get(1), r.get(2)))
        .collect()))
}
