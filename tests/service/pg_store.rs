//! The PostgreSQL store in process (issue #20): sessions come back from another node bit for
//! bit (chunked checkpoints and the log after them), a node whose session was taken over is
//! fenced (its late write refused, nothing of it visible), and PostgreSQL cut off answers
//! 503 `storage_unavailable` with nothing acknowledged lost. Each test has a schema of its
//! own in `SLAMD_TEST_DATABASE_URL`'s database (see `support::pg`).

use crate::support;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use slamd::server::{ServerConfig, Storage};
use slamd::sessions::postgres::PgConfig;
use slamd::sessions::Limits;
use support::pg::PgFixture;
use support::*;

fn node(url: &str, id: &str, ttl: Duration, snapshot_every: u64) -> Storage {
    Storage::Postgres(PgConfig {
        url: url.to_string(),
        ca: None,
        node_id: id.to_string(),
        advertise: Some(format!("http://{id}.invalid")),
        lease_ttl: ttl,
        snapshot_every,
        // Small enough that every checkpoint spans several rows.
        checkpoint_chunk: 700,
    })
}

async fn start(storage: Storage) -> Server {
    Server::start(ServerConfig {
        storage,
        limits: Limits {
            max_sessions: 50,
            ..Limits::default()
        },
        ..ServerConfig::default()
    })
    .await
}

/// `f` until it answers, at most `tries` times 100 ms apart.
async fn eventually<T, E: std::fmt::Debug, F: std::future::Future<Output = Result<T, E>>>(
    tries: usize,
    mut f: impl FnMut() -> F,
) -> T {
    let mut last = None;
    for _ in 0..tries {
        match f().await {
            Ok(v) => return v,
            Err(e) => last = Some(e),
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    panic!("never answered: {last:?}");
}

/// Three sessions (known, nearest, JCBB) written on node a, which stops; node b recovers
/// them from their chunked checkpoints plus the log, goes on, and ends equal, bit for bit,
/// to a server that never stopped.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn another_node_recovers_every_session_bit_for_bit() {
    let Some(db) = PgFixture::new("another_node_recovers_every_session_bit_for_bit").await else {
        return;
    };
    let ttl = Duration::from_secs(2);
    let inputs: Vec<_> = (0..3).map(|k| batches(k, 21, 24, 3)).collect();
    let reference = start(Storage::Memory).await;
    let a = start(node(&db.url, "a", ttl, 5)).await;
    let mut ids = Vec::new();
    let mut ref_ids = Vec::new();
    for k in 0..3 {
        ids.push(
            a.client
                .create_session(&config(k))
                .await
                .expect("create")
                .id,
        );
        ref_ids.push(
            reference
                .client
                .create_session(&config(k))
                .await
                .expect("create")
                .id,
        );
        post_all(&a.client, &ids[k], &inputs[k][..13]).await;
        post_all(&reference.client, &ref_ids[k], &inputs[k][..13]).await;
    }
    let stored = db
        .execute("SELECT 1 FROM slamd_checkpoints WHERE parts > 1")
        .await;
    assert!(stored > 0, "checkpoints span several rows");
    // A crash: no shutdown checkpoint; the store is dropped with the server's tasks.
    a.crash().await;
    let b = start(node(&db.url, "b", ttl, 5)).await;
    for k in 0..3 {
        let id = &ids[k];
        let got = eventually(100, || b.client.get_stats(id)).await;
        assert_eq!(
            got.batches, 13,
            "session {k}: every acknowledged batch, none more"
        );
        assert_same_view(
            &view(&b.client, id).await,
            &view(&reference.client, &ref_ids[k]).await,
            &format!("session {k} after the takeover"),
        );
        post_all(&b.client, id, &inputs[k][13..]).await;
        post_all(&reference.client, &ref_ids[k], &inputs[k][13..]).await;
        assert_same_view(
            &view(&b.client, id).await,
            &view(&reference.client, &ref_ids[k]).await,
            &format!("session {k} at the end"),
        );
    }
    let listed = b.client.list_sessions().await.expect("list");
    assert_eq!(listed.sessions.len(), 3);
    b.stop().await;
}

/// Node a's lease on a session lapses and node b takes it over (a new epoch): a's late
/// write is refused (503, fenced), a drops the session, and b holds exactly what a had
/// acknowledged before, then goes on.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_node_whose_session_was_taken_over_is_fenced() {
    let Some(db) = PgFixture::new("a_node_whose_session_was_taken_over_is_fenced").await else {
        return;
    };
    let ttl = Duration::from_secs(1);
    let inputs = batches(1, 5, 12, 3);
    let reference = start(Storage::Memory).await;
    let a = start(node(&db.url, "a", ttl, 1000)).await;
    let b = start(node(&db.url, "b", ttl, 1000)).await;
    let id = a
        .client
        .create_session(&config(1))
        .await
        .expect("create")
        .id;
    let ref_id = reference
        .client
        .create_session(&config(1))
        .await
        .expect("create")
        .id;
    post_all(&a.client, &id, &inputs[..5]).await;
    post_all(&reference.client, &ref_id, &inputs[..5]).await;
    // b asks for it while a holds it: a retryable 503, b does not take it.
    let e = b.client.get_state(&id, None).await.unwrap_err();
    assert_eq!(e.code(), Some("storage_unavailable"), "{e:?}");
    assert!(b.registry.is_empty());
    // a's lease lapses as if a were paused, and b takes the session (a new epoch).
    assert_eq!(
        db.execute("UPDATE slamd_leases SET expires_at = now() - interval '1 hour'")
            .await,
        1
    );
    let store = b.registry.durable_store().expect("store").clone();
    let session: slamd::sessions::SessionId = id.parse().expect("uuid");
    tokio::task::spawn_blocking(move || store.claim(session))
        .await
        .expect("join")
        .expect("b claims the lapsed lease");
    // a's late write: refused, whether a learnt of the takeover already or finds out now.
    let e = a.client.post_steps(&id, &inputs[5]).await.unwrap_err();
    assert_eq!(e.code(), Some("storage_unavailable"), "{e:?}");
    // b serves what a acknowledged, nothing of the refused write.
    let got = eventually(100, || b.client.get_stats(&id)).await;
    assert_eq!(got.batches, 5);
    assert_same_view(
        &view(&b.client, &id).await,
        &view(&reference.client, &ref_id).await,
        "after the takeover",
    );
    // a no longer serves it from memory (it dropped it), and refuses it with a 503.
    let e = a.client.get_state(&id, None).await.unwrap_err();
    assert_eq!(e.code(), Some("storage_unavailable"), "{e:?}");
    assert!(
        a.registry.is_empty(),
        "a dropped the session it was fenced from"
    );
    post_all(&b.client, &id, &inputs[5..]).await;
    post_all(&reference.client, &ref_id, &inputs[5..]).await;
    assert_same_view(
        &view(&b.client, &id).await,
        &view(&reference.client, &ref_id).await,
        "at the end",
    );
    a.stop().await;
    b.stop().await;
}

/// A TCP proxy between a node and PostgreSQL that the test can cut: while cut, every
/// connection through it is closed and new ones are dropped at once.
struct Proxy {
    addr: std::net::SocketAddr,
    cut: Arc<AtomicBool>,
    generation: Arc<tokio::sync::watch::Sender<u64>>,
}

impl Proxy {
    async fn start(to: String) -> Self {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind");
        let addr = listener.local_addr().expect("addr");
        let cut = Arc::new(AtomicBool::new(false));
        let generation = Arc::new(tokio::sync::watch::channel(0u64).0);
        let (c, g) = (cut.clone(), generation.clone());
        tokio::spawn(async move {
            while let Ok((mut inbound, _)) = listener.accept().await {
                if c.load(Ordering::SeqCst) {
                    continue;
                }
                let to = to.clone();
                let mut cut_off = g.subscribe();
                tokio::spawn(async move {
                    let Ok(mut outbound) = tokio::net::TcpStream::connect(&to).await else {
                        return;
                    };
                    tokio::select! {
                        _ = tokio::io::copy_bidirectional(&mut inbound, &mut outbound) => {}
                        _ = cut_off.changed() => {}
                    }
                });
            }
        });
        Self {
            addr,
            cut,
            generation,
        }
    }

    fn set_cut(&self, on: bool) {
        self.cut.store(on, Ordering::SeqCst);
        if on {
            self.generation.send_modify(|g| *g += 1);
        }
    }
}

/// PostgreSQL cut off mid-load: batches are refused with 503 `storage_unavailable` and not
/// applied; once it is back the node resumes by itself, and every acknowledged batch (and
/// only those) is in the database.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn postgres_cut_off_answers_503_and_loses_nothing_acknowledged() {
    let Some(db) =
        PgFixture::new("postgres_cut_off_answers_503_and_loses_nothing_acknowledged").await
    else {
        return;
    };
    let cfg: tokio_postgres::Config = db.base.parse().expect("SLAMD_TEST_DATABASE_URL");
    let host = match cfg.get_hosts().first() {
        Some(tokio_postgres::config::Host::Tcp(h)) => h.clone(),
        _ => "127.0.0.1".to_string(),
    };
    let port = cfg.get_ports().first().copied().unwrap_or(5432);
    let proxy = Proxy::start(format!("{host}:{port}")).await;
    let (user, password) = (
        cfg.get_user().unwrap_or("postgres").to_string(),
        cfg.get_password()
            .map(|p| String::from_utf8_lossy(p).into_owned())
            .unwrap_or_default(),
    );
    let dbname = cfg.get_dbname().unwrap_or("postgres");
    let via = db.url.replacen(
        &db.base,
        &format!("postgres://{user}:{password}@{}/{dbname}", proxy.addr),
        1,
    );
    let ttl = Duration::from_secs(1);
    let inputs = batches(0, 9, 30, 2);
    let a = start(node(&via, "a", ttl, 4)).await;
    let id = a
        .client
        .create_session(&config(0))
        .await
        .expect("create")
        .id;
    let mut acked = Vec::new();
    for b in &inputs[..6] {
        a.client.post_steps(&id, b).await.expect("accepted");
        acked.push(b.clone());
    }
    proxy.set_cut(true);
    let mut refused = 0;
    for b in &inputs[6..10] {
        match a.client.post_steps(&id, b).await {
            Ok(_) => acked.push(b.clone()),
            Err(e) => {
                assert_eq!(e.code(), Some("storage_unavailable"), "{e:?}");
                refused += 1;
                break;
            }
        }
    }
    assert_eq!(refused, 1, "a batch is refused while PostgreSQL is cut off");
    let e = a
        .client
        .post_steps(&id, &inputs[acked.len()])
        .await
        .unwrap_err();
    assert_eq!(e.code(), Some("storage_unavailable"), "{e:?}");
    proxy.set_cut(false);
    // Resumes by itself: the next batch (the one refused) goes through within a few tries.
    let next = inputs[acked.len()].clone();
    eventually(100, || a.client.post_steps(&id, &next)).await;
    acked.push(next);
    for b in &inputs[acked.len()..20] {
        a.client.post_steps(&id, b).await.expect("accepted");
        acked.push(b.clone());
    }
    // Another node recovers exactly the acknowledged batches.
    let reference = start(Storage::Memory).await;
    let ref_id = reference
        .client
        .create_session(&config(0))
        .await
        .expect("create")
        .id;
    post_all(&reference.client, &ref_id, &acked).await;
    a.crash().await;
    db.execute("UPDATE slamd_leases SET expires_at = now() - interval '1 hour'")
        .await;
    let b = start(node(&db.url, "b", ttl, 4)).await;
    let got = eventually(100, || b.client.get_stats(&id)).await;
    assert_eq!(got.batches, acked.len() as u64);
    assert_same_view(
        &view(&b.client, &id).await,
        &view(&reference.client, &ref_id).await,
        "after PostgreSQL came back",
    );
    b.stop().await;
}

/// `sslmode=require`: the node's connections to PostgreSQL are TLS (rustls), and it serves
/// as over a plain one; `/metrics` says the store is reachable and how many sessions the node
/// owns.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_store_connects_over_tls_and_reports_itself_in_metrics() {
    let Some(db) =
        PgFixture::new("the_store_connects_over_tls_and_reports_itself_in_metrics").await
    else {
        return;
    };
    let ssl_on = db
        .client()
        .await
        .query_one("SHOW ssl", &[])
        .await
        .map(|r| r.get::<_, String>(0))
        .unwrap_or_default();
    if ssl_on != "on" {
        println!("SKIPPED: the_store_connects_over_tls: the test server has ssl = off");
        return;
    }
    let url = format!("{}&sslmode=require", db.url);
    let a = start(node(&url, "tls", Duration::from_secs(2), 10)).await;
    let id = a
        .client
        .create_session(&config(0))
        .await
        .expect("create")
        .id;
    post_all(&a.client, &id, &batches(0, 3, 4, 2)).await;
    let encrypted: i64 = db
        .client()
        .await
        .query_one(
            "SELECT count(*) FROM pg_stat_ssl s JOIN pg_stat_activity a USING (pid)
             WHERE s.ssl AND a.application_name = 'slamd'",
            &[],
        )
        .await
        .expect("pg_stat_ssl")
        .get(0);
    assert!(
        encrypted >= 2,
        "the writer's and the control connection are TLS: {encrypted}"
    );
    let health = a.client.health().await.expect("healthz");
    let store = health.store.expect("a shared store is reported");
    assert!(store.reachable);
    assert_eq!((store.owned, store.node.as_deref()), (1, Some("tls")));
    let metrics = a.client.metrics().await.expect("metrics");
    assert!(metrics.contains("slamd_store_reachable 1"), "{metrics}");
    assert!(
        metrics.contains("slamd_store_sessions_owned 1"),
        "{metrics}"
    );
    a.stop().await;
}
