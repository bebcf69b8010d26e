//! Durable sessions, in process: restarts give back every session bit for bit, checkpoints
//! bound the log, damaged records fail only their session, a full disk answers 503 without
//! touching memory, deletes delete, export/import round-trips exactly, 100 sessions recover.

use crate::support;

use std::sync::Arc;
use std::time::Instant;

use reqwest::Method;
use slamd::client::{problem, ClientError, SlamClient};
use slamd::http::dto::*;
use slamd::server::{ServerConfig, Storage};
use slamd::sessions::{Durability, Limits, OpenError, Registry, StoreConfig, StoreError};
use support::*;

pub(super) fn storage(dir: &TempDir, snapshot_every: u64) -> Storage {
    storage_span(
        dir,
        snapshot_every,
        slamd::sessions::store::DEFAULT_LOG_SPAN,
    )
}

/// A store whose journal segments hold `log_span / 4` records and that asks quiet sessions to
/// checkpoint once the log is `log_span` records past them.
fn storage_span(dir: &TempDir, snapshot_every: u64, log_span: u64) -> Storage {
    storage_with(dir, snapshot_every, log_span, Durability::Os)
}

fn storage_with(
    dir: &TempDir,
    snapshot_every: u64,
    log_span: u64,
    durability: Durability,
) -> Storage {
    Storage::Sqlite(StoreConfig {
        dir: dir.path().to_path_buf(),
        durability,
        snapshot_every,
        log_span,
    })
}

pub(super) async fn start(storage: Storage) -> Server {
    start_with(
        storage,
        Limits {
            max_sessions: 200,
            ..Limits::default()
        },
    )
    .await
}

async fn start_with(storage: Storage, limits: Limits) -> Server {
    Server::start(ServerConfig {
        storage,
        limits,
        ..ServerConfig::default()
    })
    .await
}

/// A session of [`config`]`(k)`; its id.
pub(super) async fn create(c: &SlamClient, k: usize) -> String {
    c.create_session(&config(k)).await.expect("create").id
}

pub(super) fn code(e: &ClientError) -> &str {
    e.code().unwrap_or("")
}

/// Three sessions (known, nearest, JCBB) through a crash and a graceful restart, compared bit
/// for bit before and after each, and at the end against a server that never stopped.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn restarts_give_back_every_session_bit_for_bit() {
    let dir = TempDir::new("restart");
    let inputs: Vec<_> = (0..3).map(|k| batches(k, 11, 30, 3)).collect();
    let reference = start(Storage::Memory).await;
    let mut ids = Vec::new();
    let mut ref_ids = Vec::new();
    let mut s = start(storage(&dir, 4)).await;
    for k in 0..3 {
        ids.push(create(&s.client, k).await);
        ref_ids.push(
            reference
                .client
                .create_session(&config(k))
                .await
                .expect("create")
                .id,
        );
    }
    for (phase, end) in [(0, 10), (10, 21), (21, 30)] {
        for k in 0..3 {
            post_all(&s.client, &ids[k], &inputs[k][phase..end]).await;
        }
        let before: Vec<_> =
            futures_util::future::join_all(ids.iter().map(|id| view(&s.client, id))).await;
        // The first restart is a crash (log replay), the others graceful (checkpoints).
        if phase == 0 {
            s.crash().await;
        } else {
            s.stop().await;
        }
        s = start(storage(&dir, 4)).await;
        let report = s.registry.recovery().expect("recovered").clone();
        assert_eq!((report.sessions, report.failed), (3, 0));
        if phase > 0 {
            assert_eq!(
                report.batches_replayed, 0,
                "a graceful stop checkpoints everything"
            );
        } else {
            assert!(report.batches_replayed > 0, "a crash replays the log");
        }
        for (k, id) in ids.iter().enumerate() {
            let after = view(&s.client, id).await;
            assert_same_view(
                &before[k],
                &after,
                &format!("session {k} after phase {phase}"),
            );
            let info = s.client.get_session(id).await.expect("info");
            assert_eq!(info.name.as_deref(), Some(format!("robot-{k}").as_str()));
            assert_eq!(info.stats.batches, end as u64);
        }
    }
    for k in 0..3 {
        post_all(&reference.client, &ref_ids[k], &inputs[k]).await;
        let a = view(&s.client, &ids[k]).await;
        let b = view(&reference.client, &ref_ids[k]).await;
        assert_same_view(
            &a,
            &b,
            &format!("session {k} against the uninterrupted run"),
        );
        assert!(!a.1.landmarks.is_empty());
    }
    s.stop().await;
    reference.stop().await;
}

fn db(dir: &TempDir) -> rusqlite::Connection {
    rusqlite::Connection::open(dir.path().join("slamd.db")).expect("open db")
}

/// What the journal holds.
fn journal(dir: &TempDir) -> slamd::sessions::journal::Scan {
    slamd::sessions::journal::scan(&dir.path().join(slamd::sessions::journal::JOURNAL_DIR))
        .expect("scan")
}

/// The batch numbers of a session's records in the journal, in order.
fn journal_ns(dir: &TempDir, id: &str) -> Vec<u64> {
    let key = uuid::Uuid::parse_str(id).expect("uuid");
    journal(dir)
        .records
        .iter()
        .filter(|r| r.session.as_bytes() == key.as_bytes())
        .map(|r| r.n)
        .collect()
}

fn count(conn: &rusqlite::Connection, sql: &str, id: &str) -> i64 {
    let key = uuid::Uuid::parse_str(id).expect("uuid");
    conn.query_row(sql, [key.as_bytes().as_slice()], |r| r.get(0))
        .expect("count")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn checkpoints_bound_the_log_and_recovery_starts_from_them() {
    let dir = TempDir::new("truncate");
    let s = start(storage_span(&dir, 5, 1000)).await;
    let id = create(&s.client, 0).await;
    post_all(&s.client, &id, &batches(0, 3, 23, 2)).await;
    let before = view(&s.client, &id).await;
    s.crash().await;
    {
        let conn = db(&dir);
        // Checkpoints after batches 15 and 20 are kept, the log from 16 on.
        let q = "SELECT upto FROM checkpoints WHERE session = ?1 ORDER BY upto";
        let key = uuid::Uuid::parse_str(&id).expect("uuid");
        let mut st = conn.prepare(q).expect("prepare");
        let uptos: Vec<i64> = st
            .query_map([key.as_bytes().as_slice()], |r| r.get(0))
            .expect("query")
            .map(|r| r.expect("row"))
            .collect();
        assert_eq!(uptos, vec![15, 20]);
        // The journal has every batch from 16 on, in order (its first segment, of 250
        // records, is still open, so nothing was cut).
        let ns = journal_ns(&dir, &id);
        assert_eq!(ns, (1..=23).collect::<Vec<_>>());
    }
    let s = start(storage_span(&dir, 5, 1000)).await;
    assert_eq!(s.registry.recovery().expect("report").batches_replayed, 3);
    assert_same_view(
        &before,
        &view(&s.client, &id).await,
        "after replaying 21..23",
    );
    s.stop().await;
}

/// Flips one byte of a record, drops a log record, garbles a newest checkpoint: each hits
/// only its session (the last one falls back to the older checkpoint and loses nothing).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn damaged_records_fail_only_their_session() {
    let dir = TempDir::new("damage");
    let s = start(storage(&dir, 4)).await;
    let mut ids = Vec::new();
    for k in 0..4 {
        let id = create(&s.client, k).await;
        post_all(&s.client, &id, &batches(k, 5, 10, 2)).await;
        ids.push(id);
    }
    let healthy = view(&s.client, &ids[0]).await;
    let fallback = view(&s.client, &ids[3]).await;
    s.crash().await;
    {
        let key = |i: usize| {
            uuid::Uuid::parse_str(&ids[i])
                .expect("uuid")
                .as_bytes()
                .to_vec()
        };
        let scan = journal(&dir);
        let find = |i: usize, n: u64| {
            scan.records
                .iter()
                .find(|r| r.session.as_bytes().as_slice() == key(i) && r.n == n)
                .expect("logged")
        };
        // Session 1: a flipped bit in batch 10's payload (its header, and so the framing of
        // the records after it, intact).
        let flip = find(1, 10);
        // Session 2: batch 9 is gone, cut out of the file.
        let gone = find(2, 9);
        assert_eq!(flip.at.0, gone.at.0, "one segment");
        let path = &scan.segments[flip.at.0].path;
        let mut bytes = std::fs::read(path).expect("read");
        bytes[flip.at.1 as usize + 44 + 20] ^= 1;
        let start = gone.at.1 as usize;
        bytes.drain(start..start + 44 + gone.body.len());
        std::fs::write(path, &bytes).expect("write");
        let conn = db(&dir);
        // Session 3: the newest checkpoint (after batch 8) is truncated.
        conn.execute(
            "UPDATE checkpoints SET body = substr(body, 1, 40) WHERE session = ?1 AND upto = 8",
            [key(3)],
        )
        .expect("truncate");
    }
    let s = start(storage(&dir, 4)).await;
    let report = s.registry.recovery().expect("report").clone();
    assert_eq!((report.sessions, report.failed), (2, 2));
    assert_same_view(
        &healthy,
        &view(&s.client, &ids[0]).await,
        "untouched session",
    );
    assert_same_view(
        &fallback,
        &view(&s.client, &ids[3]).await,
        "from the older checkpoint",
    );
    let list = s.client.list_sessions().await.expect("list");
    assert_eq!(list.count, 2);
    let failed: Vec<_> = list
        .failed
        .iter()
        .map(|f| (f.id.clone(), f.codes.clone(), f.reason.clone()))
        .collect();
    assert_eq!(failed.len(), 2);
    let codes = |id: &str| {
        let f = failed.iter().find(|f| f.0 == id).expect("listed");
        (f.1.clone(), f.2.clone())
    };
    let (c1, why1) = codes(&ids[1]);
    assert!(c1.iter().any(|c| c == "batch_checksum"), "{c1:?}: {why1}");
    let (c2, why2) = codes(&ids[2]);
    assert!(c2.iter().any(|c| c == "batches_missing"), "{c2:?}: {why2}");
    let e = s.client.get_pose(&ids[1]).await.expect_err("not served");
    assert_eq!((e.status(), code(&e)), (Some(409), "session_failed"));
    // Deleting a failed session removes its data for good.
    s.client.delete_session(&ids[1]).await.expect("delete");
    s.stop().await;
    let s = start(storage(&dir, 4)).await;
    let list = s.client.list_sessions().await.expect("list");
    assert_eq!((list.count, list.failed.len()), (2, 1));
    assert_eq!(list.failed[0].id, ids[2]);
    // It fails the same way again: from its records set aside, each read once.
    assert!(
        list.failed[0].codes.iter().any(|c| c == "batches_missing"),
        "{:?}: {}",
        list.failed[0].codes,
        list.failed[0].reason
    );
    let conn = db(&dir);
    let kept = count(
        &conn,
        "SELECT COUNT(*) FROM failed_log WHERE session = ?1",
        &ids[2],
    );
    assert_eq!(kept, 9, "batches 1..=10 but 9, set aside once");
    drop(conn);
    s.stop().await;
}

/// A session set aside at start keeps its records in `failed_log`; its journal copies are
/// needed by nobody, and go at once, not at the next checkpoint or deletion of another session.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_set_aside_does_not_hold_the_log_back() {
    let dir = TempDir::new("aside");
    // No checkpoints; segments of two records.
    let s = start(storage_span(&dir, 1000, 8)).await;
    let id = create(&s.client, 0).await;
    post_all(&s.client, &id, &batches(0, 5, 10, 2)).await;
    s.crash().await;
    let scan = journal(&dir);
    assert!(scan.segments.len() >= 5, "{} segments", scan.segments.len());
    let flip = scan.records.iter().find(|r| r.n == 7).expect("logged");
    let path = &scan.segments[flip.at.0].path;
    let mut bytes = std::fs::read(path).expect("read");
    bytes[flip.at.1 as usize + 44 + 20] ^= 1;
    std::fs::write(path, &bytes).expect("write");

    let s = start(storage_span(&dir, 1000, 8)).await;
    let list = s.client.list_sessions().await.expect("list");
    assert_eq!((list.count, list.failed.len()), (0, 1));
    let t0 = Instant::now();
    while !journal(&dir).records.is_empty() {
        assert!(
            t0.elapsed().as_secs() < 5,
            "the journal still holds {:?} of the session set aside",
            journal_ns(&dir, &id)
        );
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    s.stop().await;
    // Its records are still there for it, read once: it fails the same way.
    let s = start(storage_span(&dir, 1000, 8)).await;
    let list = s.client.list_sessions().await.expect("list");
    assert_eq!(list.failed.len(), 1);
    assert!(
        list.failed[0].codes.iter().any(|c| c == "batch_checksum"),
        "{:?}: {}",
        list.failed[0].codes,
        list.failed[0].reason
    );
    let kept = count(
        &db(&dir),
        "SELECT COUNT(*) FROM failed_log WHERE session = ?1",
        &id,
    );
    assert_eq!(kept, 10);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_disk_answers_503_and_leaves_memory_as_the_disk_has_it() {
    let dir = TempDir::new("full");
    let s = start(storage(&dir, 1000)).await;
    let id = create(&s.client, 0).await;
    let input = batches(0, 9, 6, 40);
    post_all(&s.client, &id, &input[..3]).await;
    let before = view(&s.client, &id).await;
    let store = s.registry.store().expect("durable").clone();
    store.limit_space(Some(0)).expect("cap");
    let e = s
        .client
        .post_steps(&id, &input[3])
        .await
        .expect_err("nothing can be logged");
    assert_eq!((e.status(), code(&e)), (Some(503), "storage_unavailable"));
    assert_same_view(
        &before,
        &view(&s.client, &id).await,
        "after the refused batch",
    );
    store.limit_space(None).expect("uncap");
    drop(store);
    // The client retries: the same batch now applies, once.
    post_all(&s.client, &id, &input[3..]).await;
    let after = view(&s.client, &id).await;
    assert_eq!(after.0.seq, Some(6 * 40));
    s.crash().await;
    let s = start(storage(&dir, 1000)).await;
    assert_same_view(&after, &view(&s.client, &id).await, "after the restart");
    s.stop().await;
}

/// A sync that fails (fsync durability) is a 503 for the batches waiting on it, and the journal
/// then refuses writes until a restart: what it had written may or may not be on the disk.
/// After the restart the client's retries (same seqs) end where an uninterrupted run does,
/// whichever way the refused batch went.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failed_sync_refuses_writes_until_a_restart_and_loses_nothing_acknowledged() {
    let dir = TempDir::new("syncfail");
    let fsync = || {
        storage_with(
            &dir,
            1000,
            slamd::sessions::store::DEFAULT_LOG_SPAN,
            Durability::Fsync,
        )
    };
    let s = start(fsync()).await;
    let id = create(&s.client, 0).await;
    let input = batches(0, 9, 6, 5);
    post_all(&s.client, &id, &input[..3]).await;
    let before = view(&s.client, &id).await;
    let store = s.registry.store().expect("durable").clone();
    store.fail_syncs(true);
    let e = s
        .client
        .post_steps(&id, &input[3])
        .await
        .expect_err("not durable");
    assert_eq!((e.status(), code(&e)), (Some(503), "storage_unavailable"));
    assert_same_view(
        &before,
        &view(&s.client, &id).await,
        "after the failed sync",
    );
    store.fail_syncs(false);
    let e = s
        .client
        .post_steps(&id, &input[3])
        .await
        .expect_err("still refused");
    assert_eq!((e.status(), code(&e)), (Some(503), "storage_unavailable"));
    assert_same_view(&before, &view(&s.client, &id).await, "after the refusal");
    drop(store);
    s.crash().await;
    let s = start(fsync()).await;
    // Here the refused batch's write went through (its sync did not), so it is replayed, and
    // the client's retry of it is a duplicate.
    assert_eq!(s.registry.recovery().expect("report").batches_replayed, 4);
    post_all(&s.client, &id, &input[3..]).await;
    let after = view(&s.client, &id).await;
    let m = start(Storage::Memory).await;
    let plain = create(&m.client, 0).await;
    post_all(&m.client, &plain, &input).await;
    assert_same_view(
        &view(&m.client, &plain).await,
        &after,
        "against an uninterrupted run",
    );
    m.stop().await;
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn deleting_a_session_deletes_its_data() {
    let dir = TempDir::new("delete");
    let s = start(storage(&dir, 3)).await;
    let gone = create(&s.client, 0).await;
    let kept = create(&s.client, 1).await;
    post_all(&s.client, &gone, &batches(0, 1, 8, 2)).await;
    post_all(&s.client, &kept, &batches(1, 1, 8, 2)).await;
    s.client.delete_session(&gone).await.expect("delete");
    s.crash().await;
    {
        let conn = db(&dir);
        for table in ["sessions WHERE id", "checkpoints WHERE session"] {
            let sql = format!("SELECT COUNT(*) FROM {table} = ?1");
            assert_eq!(count(&conn, &sql, &gone), 0, "{table}");
            assert!(count(&conn, &sql, &kept) > 0, "{table}");
        }
    }
    let s = start(storage(&dir, 3)).await;
    let e = s.client.get_session(&gone).await.expect_err("deleted");
    assert_eq!(code(&e), "session_not_found");
    assert_eq!(s.client.list_sessions().await.expect("list").count, 1);
    // The journal still has the deleted session's records (they go with their segment)...
    let key = |id: &str| uuid::Uuid::parse_str(id).expect("uuid");
    assert!(journal(&dir)
        .records
        .iter()
        .any(|r| r.session == key(&gone)));
    // ...until no session needs any record: then every segment goes, the open one too, with
    // no further traffic to wait for.
    s.client.delete_session(&kept).await.expect("delete");
    let t0 = Instant::now();
    while !journal(&dir).records.is_empty() {
        assert!(
            t0.elapsed().as_secs() < 5,
            "records left after every session was deleted"
        );
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    s.stop().await;
}

pub(super) async fn export(c: &SlamClient, id: &str) -> serde_json::Value {
    let res = c
        .request(Method::GET, &format!("/v1/sessions/{id}/export"))
        .send()
        .await
        .expect("send");
    assert_eq!(res.status(), 200);
    res.json().await.expect("json")
}

pub(super) async fn import(
    c: &SlamClient,
    doc: &serde_json::Value,
) -> Result<SessionInfo, ClientError> {
    let res = c
        .request(Method::POST, "/v1/sessions/import")
        .json(doc)
        .send()
        .await
        .expect("send");
    if res.status() == 201 {
        return Ok(res.json().await.expect("json"));
    }
    Err(problem(res).await)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_second_server_cannot_open_the_same_data_directory() {
    let dir = TempDir::new("lock");
    let s = start(storage(&dir, 10)).await;
    let config = StoreConfig::new(dir.path());
    let second = tokio::task::spawn_blocking(move || Registry::open(Limits::default(), &config))
        .await
        .expect("join");
    let e = second.expect_err("locked");
    assert!(
        matches!(
            e,
            StoreError::Open {
                reason: OpenError::Locked,
                ..
            }
        ),
        "{e}"
    );
    s.stop().await;
}

/// 100 sessions with logs and checkpoints: all come back, bit for bit; prints the time.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_hundred_sessions_come_back_after_a_crash() {
    let dir = TempDir::new("hundred");
    let s = start(storage(&dir, 16)).await;
    let mut ids = Vec::new();
    for k in 0..100 {
        ids.push(create(&s.client, k).await);
    }
    // 40 batches of 2 steps each: two checkpoints and 8 logged batches per session.
    let tasks: Vec<_> = ids
        .iter()
        .enumerate()
        .map(|(k, id)| {
            let (c, id) = (s.client.clone(), id.clone());
            tokio::spawn(async move { post_all(&c, &id, &batches(k, k as u64, 40, 2)).await })
        })
        .collect();
    for t in tasks {
        t.await.expect("task");
    }
    let mut before = Vec::new();
    for id in &ids {
        before.push(view(&s.client, id).await);
    }
    s.crash().await;
    let t0 = Instant::now();
    let s = start(storage(&dir, 16)).await;
    let took = t0.elapsed();
    let report = s.registry.recovery().expect("report").clone();
    println!(
        "recovered {} sessions ({} batches replayed) in {:.1} ms (open to serving: {:.1} ms)",
        report.sessions,
        report.batches_replayed,
        report.elapsed.as_secs_f64() * 1e3,
        took.as_secs_f64() * 1e3
    );
    assert_eq!((report.sessions, report.failed), (100, 0));
    assert_eq!(report.batches_replayed, 100 * 8);
    for (id, v) in ids.iter().zip(&before) {
        assert_same_view(v, &view(&s.client, id).await, "after recovery");
    }
    s.stop().await;
}

/// Sixteen robots posting at once with fsync durability share their WAL syncs.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_sessions_share_commits() {
    let dir = TempDir::new("group");
    let s = start(Storage::Sqlite(StoreConfig {
        dir: dir.path().to_path_buf(),
        durability: Durability::Fsync,
        snapshot_every: 1000,
        log_span: slamd::sessions::store::DEFAULT_LOG_SPAN,
    }))
    .await;
    let mut ids = Vec::new();
    for k in 0..16 {
        ids.push(create(&s.client, k).await);
    }
    let store = s.registry.store().expect("durable").clone();
    let (c0, b0) = (
        store
            .counters()
            .commits
            .load(std::sync::atomic::Ordering::SeqCst),
        store
            .counters()
            .commands
            .load(std::sync::atomic::Ordering::SeqCst),
    );
    let tasks: Vec<_> = ids
        .iter()
        .enumerate()
        .map(|(k, id)| {
            let (c, id) = (s.client.clone(), id.clone());
            tokio::spawn(async move { post_all(&c, &id, &batches(k, 2, 25, 1)).await })
        })
        .collect();
    for t in tasks {
        t.await.expect("task");
    }
    let commits = store
        .counters()
        .commits
        .load(std::sync::atomic::Ordering::SeqCst)
        - c0;
    let commands = store
        .counters()
        .commands
        .load(std::sync::atomic::Ordering::SeqCst)
        - b0;
    println!(
        "{commands} batches in {commits} commits ({:.1} per sync)",
        commands as f64 / commits as f64
    );
    assert_eq!(commands, 16 * 25);
    assert!(
        commands >= 2 * commits,
        "{commands} batches, {commits} commits"
    );
    // The same counters on /metrics, for operators watching the group-commit factor.
    let text = s.client.metrics().await.expect("metrics");
    let metric = |name: &str| -> u64 {
        let line = text
            .lines()
            .find(|l| l.starts_with(&format!("{name} ")))
            .unwrap_or_else(|| panic!("{name} missing"));
        line.split_whitespace().nth(1).unwrap().parse().unwrap()
    };
    assert!(metric("slamd_store_commands_total") >= b0 + commands);
    assert!(metric("slamd_store_commits_total") >= c0 + commits);
    assert_eq!(metric("slamd_store_failures_total"), 0);
    drop(store);
    s.stop().await;
}

/// Trajectory points are stored once, in segments; those older than the kept trajectory are
/// deleted, and what is kept comes back exactly.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_stored_trajectory_follows_the_kept_one() {
    let dir = TempDir::new("trajectory");
    let limits = Limits {
        trajectory_capacity: 7,
        ..Limits::default()
    };
    let s = start_with(storage(&dir, 3), limits).await;
    let id = create(&s.client, 0).await;
    post_all(&s.client, &id, &batches(0, 4, 20, 1)).await;
    let before = view(&s.client, &id).await;
    assert_eq!(before.2.poses.len(), 7);
    assert_eq!(before.2.poses[0].index, 14);
    s.crash().await;
    {
        let conn = db(&dir);
        let stored = count(
            &conn,
            "SELECT COUNT(*) FROM trajectory WHERE session = ?1",
            &id,
        );
        let oldest = count(
            &conn,
            "SELECT MIN(first) FROM trajectory WHERE session = ?1",
            &id,
        );
        // Checkpoints after batches 15 and 18: segments from point 10 on (13..=18 are in use).
        assert!(stored <= 3, "{stored} segments");
        assert!(oldest >= 10, "oldest segment starts at {oldest}");
    }
    let s = start_with(storage(&dir, 3), limits).await;
    assert_same_view(&before, &view(&s.client, &id).await, "after the restart");
    s.stop().await;
}

/// A batch whose request is dropped while its log write is in flight (client gone, timeout)
/// is still applied once logged: memory never falls behind the log, later batches keep their
/// numbers, and a restart recovers exactly the state the server had. Run with the async
/// (light) batch path of a small session, where the drop can land between log and apply.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dropped_requests_never_split_memory_from_the_log() {
    use slamd::sessions::{SessionSpec, StepInput};
    use slamd::slam::{Control, FilterConfig, Pose2};
    let dir = TempDir::new("dropped");
    let config = StoreConfig {
        dir: dir.path().to_path_buf(),
        durability: Durability::Os,
        snapshot_every: 7,
        log_span: slamd::sessions::store::DEFAULT_LOG_SPAN,
    };
    let spec = SessionSpec {
        name: None,
        filter: FilterConfig::default(),
        robot: slamd::slam::RobotModel::default(),
        initial_pose: Pose2::default(),
        initial_covariance: nalgebra::Matrix3::zeros(),
    };
    let open = |config: StoreConfig| async move {
        tokio::task::spawn_blocking(move || Registry::open(Limits::default(), &config))
            .await
            .expect("join")
            .map(Arc::new)
            .expect("open")
    };
    let registry = open(config.clone()).await;
    let s = registry.create(spec).await.expect("create");
    let step = |seq: u64| StepInput {
        robot: 0,
        robot_sightings: Vec::new(),
        seq: Some(seq),
        stamp: None,
        control: Some(Control::Velocity {
            v: 1.0,
            w: 0.1,
            dt: 0.1,
        }),
        observations: Vec::new(),
    };
    let mut seq = 0;
    for i in 0..60u64 {
        seq += 1;
        let fut = s.apply(vec![step(seq)]);
        if i % 2 == 0 {
            // Polled once, then dropped: the batch is logged (or about to be) but its
            // request is gone before the write is acknowledged.
            use futures_util::FutureExt;
            let _ = fut.now_or_never();
        } else {
            fut.await.expect("apply");
        }
    }
    let last = s
        .apply(vec![step(seq + 1)])
        .await
        .expect("a later batch still applies");
    let before = s.export().expect("export");
    assert_eq!(last.seq, Some(seq + 1));
    assert!(before.batches >= 31, "{} batches", before.batches);
    registry.store().expect("store").close();
    drop((s, registry));

    let registry = open(config).await;
    let s = registry.get(&before_id(&registry)).expect("recovered");
    let after = s.export().expect("export");
    assert_eq!(after.batches, before.batches);
    assert_eq!(after.steps_applied, before.steps_applied);
    assert_eq!(after.filter, before.filter, "bit-identical filter state");
}

fn before_id(registry: &Registry) -> String {
    let list = registry.list();
    assert_eq!(list.len(), 1);
    list[0].id().to_string()
}

/// Every session's records in the journal, in log order: `(session, n)`.
fn log_rows(dir: &TempDir) -> Vec<(uuid::Uuid, u64)> {
    journal(dir)
        .records
        .iter()
        .map(|r| (r.session, r.n))
        .collect()
}

/// A session that stops posting would keep the whole log behind it: once the log is
/// `log_span` rows past it, it checkpoints (twice: the second a copy of the same state),
/// needs no row any more, and the log is cut past it. It still comes back bit for bit.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_quiet_session_does_not_hold_the_log_back() {
    quiet_session(Durability::Os).await;
}

/// The same with fsync durability: segments are synced as they close, records wait for the
/// syncer, and the cut needs no WAL checkpoint first.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_quiet_session_does_not_hold_the_log_back_with_fsync() {
    quiet_session(Durability::Fsync).await;
}

async fn quiet_session(durability: Durability) {
    let dir = TempDir::new("quiet");
    let s = start(storage_with(&dir, 5, 20, durability)).await;
    let quiet = create(&s.client, 0).await;
    let busy = create(&s.client, 1).await;
    post_all(&s.client, &quiet, &batches(0, 2, 3, 2)).await;
    let before = view(&s.client, &quiet).await;
    let quiet_id = uuid::Uuid::parse_str(&quiet).expect("uuid");
    // The busy robot posts until the quiet one's rows are gone (the maintenance task runs
    // once a second; two rounds are needed).
    let input = batches(1, 3, 400, 1);
    let mut posted = 0;
    let t0 = Instant::now();
    loop {
        post_all(&s.client, &busy, &input[posted..posted + 10]).await;
        posted += 10;
        if !log_rows(&dir).iter().any(|(id, _)| *id == quiet_id) {
            break;
        }
        assert!(
            posted < input.len() && t0.elapsed().as_secs() < 30,
            "the quiet session's rows are still in the log after {posted} batches"
        );
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    }
    // The log holds what the busy session needs, not its whole history (the housekeeping
    // thread deletes the segments as it gets to them).
    let t1 = Instant::now();
    loop {
        let rows = log_rows(&dir).len();
        if rows < 30 {
            break;
        }
        assert!(t1.elapsed().as_secs() < 5, "{rows} rows left in the log");
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    let busy_view = view(&s.client, &busy).await;
    s.crash().await;
    let s = start(storage_with(&dir, 5, 20, durability)).await;
    assert_same_view(&before, &view(&s.client, &quiet).await, "quiet session");
    assert_same_view(&busy_view, &view(&s.client, &busy).await, "busy session");
    s.stop().await;
}

/// A data directory written by an older store schema (1 to 4) is not upgraded in place: the
/// start stops with a message naming the way forward (export from the old server, import into
/// a new one), and the directory is left as it was.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_older_data_directory_is_refused_with_the_way_forward() {
    let dir = TempDir::new("oldschema");
    let s = start(storage(&dir, 4)).await;
    let id = create(&s.client, 0).await;
    post_all(&s.client, &id, &batches(0, 4, 3, 2)).await;
    s.crash().await;
    let logged = journal(&dir).records.len();
    assert!(logged > 0);
    for old in [1, 4] {
        db(&dir)
            .execute("UPDATE meta SET value = ?1 WHERE key = 'schema'", [old])
            .expect("an older schema");
        let config = StoreConfig::new(dir.path());
        let e = Registry::open(Limits::default(), &config).expect_err("refused");
        let StoreError::Open { reason, .. } = &e else {
            panic!("{e}");
        };
        assert_eq!(*reason, OpenError::OtherSchema { found: old });
        // The way forward is the operator's to read: the text is the contract here.
        let e = e.to_string();
        assert!(
            e.contains("/export") && e.contains("/v1/sessions/import"),
            "{e}"
        );
    }
    assert_eq!(journal(&dir).records.len(), logged, "nothing was rewritten");
}

/// A journal that is gone stops the start with a clear error instead of serving sessions
/// that silently lost their log.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_missing_journal_stops_the_start() {
    let dir = TempDir::new("nojournal");
    let s = start(storage(&dir, 4)).await;
    let id = create(&s.client, 0).await;
    post_all(&s.client, &id, &batches(0, 4, 3, 2)).await;
    s.crash().await;
    std::fs::remove_dir_all(dir.path().join(slamd::sessions::journal::JOURNAL_DIR))
        .expect("remove");
    let config = StoreConfig::new(dir.path());
    let e = Registry::open(Limits::default(), &config).expect_err("refused");
    assert!(
        matches!(
            e,
            StoreError::Open {
                reason: OpenError::JournalMissing { .. },
                ..
            }
        ),
        "{e}"
    );
}

/// A session with a fixed-lag smoother (clones in the state, keyframes in its checkpoints,
/// spec and checkpoint format V4) comes back bit for bit from the log and from checkpoints,
/// its smoothed path included; export/import carries the keyframes too.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_smoothing_session_comes_back_bit_for_bit() {
    let dir = TempDir::new("smoother");
    let s = start(storage(&dir, 4)).await;
    let mut cfg = config(0);
    cfg.smoother = Some(SmootherConfigDto {
        lag_s: 2.0,
        keyframe_every_s: Some(0.5),
    });
    let id = s.client.create_session(&cfg).await.expect("create").id;
    let input = batches(0, 5, 22, 3);
    post_all(&s.client, &id, &input[..11]).await;
    let smoothed = |c: SlamClient, id: String| async move {
        c.get_smoothed_trajectory(&id).await.expect("smoothed")
    };
    let before = (
        view(&s.client, &id).await,
        smoothed(s.client.clone(), id.clone()).await,
    );
    assert_eq!(before.1.poses.len(), (before.0).2.poses.len());
    assert_ne!(
        serde_json::to_value(&before.1.poses).expect("json"),
        serde_json::to_value(&(before.0).2.poses).expect("json"),
        "the smoother moved no pose: the test would not see keyframes"
    );
    // A crash: checkpoints after batches 4 and 8, then batches 9..11 replayed from the log.
    s.crash().await;
    let s = start(storage(&dir, 4)).await;
    assert_eq!(s.registry.recovery().expect("report").batches_replayed, 3);
    assert_same_view(&before.0, &view(&s.client, &id).await, "after the crash");
    let after = smoothed(s.client.clone(), id.clone()).await;
    assert_eq!(
        serde_json::to_value(&before.1.poses).expect("json"),
        serde_json::to_value(&after.poses).expect("json"),
        "smoothed path after the crash"
    );
    // More batches, a graceful restart (from the shutdown checkpoint), the same again.
    post_all(&s.client, &id, &input[11..]).await;
    let more = (
        view(&s.client, &id).await,
        smoothed(s.client.clone(), id.clone()).await,
    );
    let doc = export(&s.client, &id).await;
    s.stop().await;
    let s = start(storage(&dir, 4)).await;
    assert_same_view(&more.0, &view(&s.client, &id).await, "after the restart");
    assert_eq!(
        serde_json::to_value(&more.1.poses).expect("json"),
        serde_json::to_value(&smoothed(s.client.clone(), id.clone()).await.poses).expect("json"),
        "smoothed path after the restart"
    );
    let copy = import(&s.client, &doc).await.expect("import").id;
    assert_eq!(
        serde_json::to_value(&more.1.poses).expect("json"),
        serde_json::to_value(&smoothed(s.client.clone(), copy.clone()).await.poses).expect("json"),
        "smoothed path of the imported copy"
    );
    s.stop().await;
}

/// Checkpoints in chunks: a session's checkpoints stored in many small rows (a chunk of 512
/// bytes here; 64 MiB in production, below SQLite's 10⁹-byte BLOB limit) come back bit for
/// bit, from the checkpoint alone (graceful stop) and from the checkpoint plus the log (crash).
#[tokio::test]
async fn checkpoints_in_chunks_come_back_bit_for_bit() {
    let dir = TempDir::new("chunks");
    let s = start(storage(&dir, 4)).await;
    s.registry.store().expect("store").set_checkpoint_chunk(512);
    let mut ids = Vec::new();
    for k in 0..3 {
        let id = create(&s.client, k).await;
        // Seed 5: the third session maps enough landmarks for three chunks.
        post_all(&s.client, &id, &batches(k, 5, 10, 2)).await;
        ids.push(id);
    }
    let before: Vec<_> =
        futures_util::future::join_all(ids.iter().map(|id| view(&s.client, id))).await;
    s.crash().await;
    let parts = count(
        &db(&dir),
        "SELECT MAX(parts) FROM checkpoints WHERE session = ?1",
        &ids[2],
    );
    assert!(parts > 2, "the checkpoint is in {parts} rows");
    let s = start(storage(&dir, 4)).await;
    let report = s.registry.recovery().expect("report").clone();
    assert_eq!((report.sessions, report.failed), (3, 0));
    assert_eq!(report.batches_replayed, 3 * 2, "batches 9 and 10 of each");
    for (id, v) in ids.iter().zip(&before) {
        assert_same_view(v, &view(&s.client, id).await, "from chunks and the log");
    }
    // The shutdown checkpoint in chunks too.
    s.registry.store().expect("store").set_checkpoint_chunk(512);
    s.stop().await;
    let s = start(storage(&dir, 4)).await;
    assert_eq!(s.registry.recovery().expect("report").batches_replayed, 0);
    for (id, v) in ids.iter().zip(&before) {
        assert_same_view(v, &view(&s.client, id).await, "from chunks alone");
    }
}
