//! Item 1: damaged or missing data on disk. A journal segment removed, truncated, cut in half
//! or with its magic zeroed, `slamd.db-wal` deleted, a deleted session's rows coming back:
//! before, each of these brought sessions back as new or rolled back, silently. Now the
//! acknowledgement ledger (`journal/acks`) says how far each session was acknowledged, so with
//! `fsync` such a session fails loudly (409 `session_failed`, listed, its data kept) or the
//! start stops with a clear error, and with `os` a session that came back short is listed with
//! what it lost. (Checkpoints past SQLite's BLOB limit are the store's unit tests.)

use std::path::{Path, PathBuf};
use std::time::Duration;

#[allow(unused_imports)]
use crate::bin::*;
use crate::support::{batches, config, TempDir};

/// `fsync` or `os`.
type Durability = &'static str;

/// Sessions made by [`fill`]: their ids and the last seq each was acknowledged.
struct Filled {
    ids: Vec<String>,
    last_seq: Vec<u64>,
}

/// Two sessions, six batches of two steps each, posted alternately (their records interleave
/// in the journal); every batch acknowledged. Then SIGKILL: nothing is checkpointed.
async fn fill(dir: &TempDir, durability: Durability) -> Filled {
    let s = Slamd::start(dir, &["--durability", durability]).await;
    let mut ids = Vec::new();
    for _ in 0..2 {
        ids.push(
            s.client
                .create_session(&config(0))
                .await
                .expect("create")
                .id,
        );
    }
    let all: Vec<_> = (0..2).map(|k| batches(0, 10 + k, 6, 2)).collect();
    for b in 0..6 {
        for (id, session) in ids.iter().zip(&all) {
            s.client.post_steps(id, &session[b]).await.expect("post");
        }
    }
    let last_seq = all
        .iter()
        .map(|b| {
            b.last()
                .and_then(|b| b.last())
                .and_then(|s| s.seq)
                .expect("seq")
        })
        .collect();
    // Long enough for the `os` ledger's marks to be written (they are on each batch; this
    // only leaves the server idle, as a crash would find it).
    tokio::time::sleep(Duration::from_millis(300)).await;
    s.kill();
    Filled { ids, last_seq }
}

/// A start that must be refused: its exit status (`None`: it served instead, and was killed
/// after a minute) and its log.
fn refused(dir: &TempDir, durability: Durability) -> (Option<std::process::ExitStatus>, String) {
    Slamd::start_refused_within(dir, &["--durability", durability], Duration::from_secs(60))
}

fn journal_dir(dir: &TempDir) -> PathBuf {
    dir.path().join("data").join("journal")
}

/// The journal's segments, oldest first.
fn segments(dir: &TempDir) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(journal_dir(dir))
        .expect("journal dir")
        .map(|e| e.expect("entry").path())
        .filter(|p| p.extension().is_some_and(|e| e == "log"))
        .collect();
    v.sort();
    v
}

fn set_len(path: &Path, len: u64) {
    std::fs::OpenOptions::new()
        .write(true)
        .open(path)
        .expect("open")
        .set_len(len)
        .expect("truncate");
}

fn file_len(path: &Path) -> u64 {
    std::fs::metadata(path).expect("stat").len()
}

/// With fsync: every session in `failed` is listed as failed with a reason naming the lost
/// batches, answers 409 `session_failed`, and the log says so; the others are served whole.
async fn assert_failed(s: &Slamd, f: &Filled, failed: &[usize]) {
    let list = s.client.list_sessions().await.expect("list");
    for (k, id) in f.ids.iter().enumerate() {
        let listed = list.failed.iter().find(|x| &x.id == id);
        if failed.contains(&k) {
            let listed =
                listed.unwrap_or_else(|| panic!("session {k} is not listed as failed: {list:?}"));
            assert_eq!(
                listed.codes,
                ["acknowledged_batches_lost"],
                "{}",
                listed.reason
            );
            let e = s.client.get_session(id).await.expect_err("failed");
            assert_eq!(
                (e.status(), e.code()),
                (Some(409), Some("session_failed")),
                "{e:?}"
            );
        } else {
            assert!(listed.is_none(), "session {k} failed: {list:?}");
            let info = s.client.get_session(id).await.expect("served");
            assert_eq!(info.seq, Some(f.last_seq[k]), "session {k} is whole");
        }
    }
    if !failed.is_empty() {
        assert!(
            s.log().contains("session could not be recovered"),
            "{}",
            s.log()
        );
    }
}

/// The only segment removed while the server is down.
#[tokio::test]
async fn a_removed_segment_fails_its_sessions_with_fsync() {
    let dir = TempDir::new("hostile-journal-rm");
    let f = fill(&dir, "fsync").await;
    let segs = segments(&dir);
    assert_eq!(segs.len(), 1, "{segs:?}");
    std::fs::remove_file(&segs[0]).expect("rm");
    let s = Slamd::start(&dir, &["--durability", "fsync"]).await;
    assert_failed(&s, &f, &[0, 1]).await;
    // The data are kept: a restart says the same.
    s.kill();
    let s = Slamd::start(&dir, &["--durability", "fsync"]).await;
    assert_failed(&s, &f, &[0, 1]).await;
}

/// The segment truncated by a few bytes: its last record (the second session's sixth batch,
/// acknowledged) is cut short. Only that session fails; the torn tail is still cut off with a
/// warning.
#[tokio::test]
async fn a_truncated_segment_fails_the_session_whose_batch_it_cut() {
    let dir = TempDir::new("hostile-journal-trunc");
    let f = fill(&dir, "fsync").await;
    let seg = &segments(&dir)[0];
    set_len(seg, file_len(seg) - 10);
    let s = Slamd::start(&dir, &["--durability", "fsync"]).await;
    assert_failed(&s, &f, &[1]).await;
    assert!(s.log().contains("torn tail was cut off"), "{}", s.log());
}

/// A torn tail past the last acknowledged record (bytes a crash left after it) stays a
/// warning, and nothing fails (a guard on what must not change: this held before too).
#[tokio::test]
async fn a_torn_tail_past_the_acknowledged_records_is_only_a_warning() {
    let dir = TempDir::new("hostile-journal-torn");
    let f = fill(&dir, "fsync").await;
    let seg = &segments(&dir)[0];
    let len = file_len(seg);
    set_len(seg, len + 37);
    let s = Slamd::start(&dir, &["--durability", "fsync"]).await;
    assert_failed(&s, &f, &[]).await;
    assert!(s.log().contains("torn tail was cut off"), "{}", s.log());
}

/// With `fsync` a segment cut in half fails both sessions (before: rolled back to an earlier
/// seq, logged as "never acknowledged"). With `os` the same cut is what a power loss may do:
/// both are served from where they came back, listed under `recovered_short` with the batches
/// they lost, counted on /metrics and logged at WARN.
#[tokio::test]
async fn a_segment_cut_in_half_fails_with_fsync_and_is_reported_with_os() {
    for durability in ["fsync", "os"] {
        let dir = TempDir::new(&format!("hostile-journal-half-{durability}"));
        let f = fill(&dir, durability).await;
        let seg = &segments(&dir)[0];
        set_len(seg, file_len(seg) / 2);
        let s = Slamd::start(&dir, &["--durability", durability]).await;
        if durability == "fsync" {
            assert_failed(&s, &f, &[0, 1]).await;
            continue;
        }
        let list = s.client.list_sessions().await.expect("list");
        assert!(list.failed.is_empty(), "{list:?}");
        assert_eq!(list.recovered_short.len(), 2, "{list:?}");
        let mut lost = 0;
        for (k, id) in f.ids.iter().enumerate() {
            let short = list
                .recovered_short
                .iter()
                .find(|x| &x.id == id)
                .unwrap_or_else(|| panic!("session {k} not listed: {list:?}"));
            assert_eq!(short.acknowledged, 6);
            assert!(short.recovered < 6, "{short:?}");
            assert_eq!(short.batches_lost, 6 - short.recovered);
            lost += short.batches_lost;
            // Served from where it came back: two steps a batch.
            let info = s.client.get_session(id).await.expect("served");
            assert_eq!(info.stats.steps_applied, 2 * short.recovered, "{info:?}");
        }
        let metrics = s.client.metrics().await.expect("metrics");
        assert!(
            metrics.contains("slamd_recovery_sessions_short 2")
                && metrics.contains(&format!("slamd_recovery_batches_lost {lost}")),
            "{metrics}"
        );
        let log = s.log();
        assert!(
            log.contains("WARN") && log.contains("came back short") && log.contains("batches_lost"),
            "{log}"
        );
    }
}

/// A segment whose magic is zeroed cannot be read at all: the start stops, naming it. Moved
/// away by the operator, its sessions fail (fsync) instead of coming back as new.
#[tokio::test]
async fn a_segment_with_its_magic_zeroed_stops_the_start() {
    let dir = TempDir::new("hostile-journal-magic");
    let f = fill(&dir, "fsync").await;
    let seg = segments(&dir)[0].clone();
    let mut bytes = std::fs::read(&seg).expect("read");
    bytes[..8].fill(0);
    std::fs::write(&seg, &bytes).expect("write");
    let (status, log) = refused(&dir, "fsync");
    assert!(status.is_some_and(|s| !s.success()), "{log}");
    let name = seg
        .file_name()
        .expect("name")
        .to_string_lossy()
        .into_owned();
    assert!(
        log.contains("cannot be read as segments of this journal") && log.contains(&name),
        "{log}"
    );
    std::fs::rename(&seg, dir.path().join(&name)).expect("move away");
    let s = Slamd::start(&dir, &["--durability", "fsync"]).await;
    assert_failed(&s, &f, &[0, 1]).await;
}

/// Starts once and stops gracefully (the database's WAL is folded into `slamd.db`), so that
/// what the next run commits is in `slamd.db-wal` alone. Returns the session made then.
async fn settled_session(dir: &TempDir, durability: Durability) -> String {
    let s = Slamd::start(dir, &["--durability", durability]).await;
    let id = s
        .client
        .create_session(&config(0))
        .await
        .expect("create")
        .id;
    for b in batches(0, 3, 2, 2) {
        s.client.post_steps(&id, &b).await.expect("post");
    }
    assert!(s.terminate(Duration::from_secs(60)), "graceful stop");
    id
}

/// `slamd.db-wal` deleted while the server is down: the sessions created since the last WAL
/// checkpoint are gone from SQLite, but the ledger knows them. With fsync the start stops
/// (naming them and the WAL); with `os` (where a power loss may do this by contract) the
/// others are served and the lost ones are logged and counted.
#[tokio::test]
async fn a_deleted_wal_stops_the_start_with_fsync_and_is_reported_with_os() {
    for durability in ["fsync", "os"] {
        let dir = TempDir::new(&format!("hostile-journal-wal-{durability}"));
        let old = settled_session(&dir, durability).await;
        let s = Slamd::start(&dir, &["--durability", durability]).await;
        let new = s
            .client
            .create_session(&config(0))
            .await
            .expect("create")
            .id;
        for b in batches(0, 4, 3, 2) {
            s.client.post_steps(&new, &b).await.expect("post");
        }
        tokio::time::sleep(Duration::from_millis(300)).await;
        s.kill();
        let wal = dir.path().join("data").join("slamd.db-wal");
        assert!(wal.exists(), "the run committed into the WAL");
        std::fs::remove_file(&wal).expect("rm wal");
        if durability == "fsync" {
            let (status, log) = refused(&dir, "fsync");
            assert!(status.is_some_and(|s| !s.success()), "{log}");
            assert!(
                log.contains("missing from the database")
                    && log.contains(&new)
                    && log.contains("slamd.db-wal"),
                "{log}"
            );
            continue;
        }
        let s = Slamd::start(&dir, &["--durability", "os"]).await;
        let list = s.client.list_sessions().await.expect("list");
        assert_eq!(
            list.sessions
                .iter()
                .map(|x| x.id.clone())
                .collect::<Vec<_>>(),
            vec![old.clone()],
            "{list:?}"
        );
        let metrics = s.client.metrics().await.expect("metrics");
        assert!(
            metrics.contains("slamd_recovery_sessions_lost 1"),
            "{metrics}"
        );
        let log = s.log();
        assert!(
            log.contains("ERROR")
                && log.contains("missing from the database")
                && log.contains(&new),
            "{log}"
        );
        // Reported once: the next start is clean.
        s.kill();
        let s = Slamd::start(&dir, &["--durability", "os"]).await;
        let metrics = s.client.metrics().await.expect("metrics");
        assert!(
            metrics.contains("slamd_recovery_sessions_lost 0"),
            "{metrics}"
        );
    }
}

/// A deleted session never comes back: deleted, then the server killed and `slamd.db-wal`
/// (which held the deletion) removed, its rows in `slamd.db` are back, and its records are
/// still in the journal. Before, it was served again; now its tombstone in the ledger has the
/// deletion done again, and nothing is reported as lost or failed.
#[tokio::test]
async fn a_deleted_session_stays_deleted_when_the_database_loses_the_deletion() {
    let dir = TempDir::new("hostile-journal-tomb");
    let gone = settled_session(&dir, "fsync").await;
    let s = Slamd::start(&dir, &["--durability", "fsync"]).await;
    s.client.delete_session(&gone).await.expect("delete");
    s.kill();
    let wal = dir.path().join("data").join("slamd.db-wal");
    assert!(wal.exists(), "the deletion is in the WAL");
    std::fs::remove_file(&wal).expect("rm wal");
    for _ in 0..2 {
        let s = Slamd::start(&dir, &["--durability", "fsync"]).await;
        let e = s.client.get_session(&gone).await.expect_err("deleted");
        assert_eq!(
            (e.status(), e.code()),
            (Some(404), Some("session_not_found")),
            "{e:?}"
        );
        let list = s.client.list_sessions().await.expect("list");
        assert!(
            list.sessions.is_empty() && list.failed.is_empty() && list.recovered_short.is_empty(),
            "{list:?}"
        );
        s.kill();
    }
    let log = std::fs::read_to_string(dir.path().join("slamd.log")).expect("log");
    assert!(log.contains("deleted again"), "{log}");
}
