//! Any node answers any request (issue #20), against real `slamd serve --store postgres://…`
//! processes: a request through a node that does not hold its session is forwarded to the
//! owner and answered exactly as the owner answers it (bodies, ETags and 304s, an SSE stream,
//! another owner's token refused the same way, a forged forwarding mark ignored), and once
//! the owner is gone, answered 503 until a node took the session over; `GET /v1/sessions`
//! and the per-owner quota span the cluster; a node drained under load hands its sessions
//! over with every acknowledged batch kept and no answer but a retryable 503.

use crate::support;

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use futures_util::StreamExt;
use reqwest::Method;

use crate::cluster::{client, free_port, launch_probed, launch_with, owned_by, served, Node};
use crate::reference::Reference;
use slamd::client::SlamClient;
use slamd::http::dto::*;
use slamd::sessions::{Limits, Registry};
use support::pg::PgFixture;
use support::*;

const ALICE: &str = "alice-write-0123456789abcdef";
const ALICE_READ: &str = "alice-read-0123456789abcdef";
const BOB: &str = "bob-write-0123456789abcdef";
const ADMIN: &str = "admin-0123456789abcdef";

/// A tokens file for two owners and an admin; the `--tokens` flags that name it.
fn tokens(dir: &TempDir) -> Vec<String> {
    let doc = serde_json::json!({"tokens": [
        {"token": ALICE, "role": "write", "owner": "alice"},
        {"token": ALICE_READ, "role": "read", "owner": "alice"},
        {"token": BOB, "role": "write", "owner": "bob"},
        {"token": ADMIN, "role": "admin", "owner": "admin"},
    ]});
    let path = dir.path().join("tokens.json");
    std::fs::write(&path, doc.to_string()).expect("tokens file");
    vec!["--tokens".into(), path.display().to_string()]
}

fn args(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

/// Status, content type, ETag and body of a GET through `c`.
async fn raw(c: &SlamClient, path: &str) -> (u16, String, Option<String>, String) {
    let r = c.request(Method::GET, path).send().await.expect("answer");
    let h = |n: &str| {
        r.headers()
            .get(n)
            .and_then(|v| v.to_str().ok())
            .map(str::to_string)
    };
    let (status, ct, etag) = (r.status().as_u16(), h("content-type"), h("etag"));
    (
        status,
        ct.unwrap_or_default(),
        etag,
        r.text().await.expect("body"),
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_request_through_a_node_that_does_not_hold_the_session_is_forwarded() {
    let Some(db) = PgFixture::new("a_request_through_a_non_owner_is_forwarded").await else {
        return;
    };
    let dir = TempDir::new("cluster-fwd");
    let flags = tokens(&dir);
    let ports: Vec<u16> = (0..2).map(|_| free_port()).collect();
    let mut a = launch_with(&dir, &db.url, "a", ports[0], &args(&flags)).await;
    let mut b = launch_with(&dir, &db.url, "b", ports[1], &args(&flags)).await;
    let (ca, cb) = (
        client(ports[0]).with_token(ALICE),
        client(ports[1]).with_token(ALICE),
    );
    let id = ca.create_session(&config(0)).await.expect("create").id;
    let inputs = batches(0, 7, 12, 3);
    // Writes through b: the body streams to a, the answer back.
    for s in &inputs[..6] {
        cb.post_steps(&id, s).await.expect("forwarded write");
    }
    let paths = [
        String::new(),
        "/pose".into(),
        "/map".into(),
        "/state".into(),
        "/trajectory".into(),
        "/stats".into(),
        "/robots/r0/pose".into(),
        "/nope".into(),
    ];
    for p in &paths {
        let path = format!("/v1/sessions/{id}{p}");
        let (on_a, through_b) = (raw(&ca, &path).await, raw(&cb, &path).await);
        assert_eq!(
            on_a, through_b,
            "{path}: the same answer through b as from a"
        );
    }
    let (status, _, etag, _) = raw(&ca, &format!("/v1/sessions/{id}/pose")).await;
    assert_eq!(status, 200);
    let etag = etag.expect("an ETag");
    let r = cb
        .request(Method::GET, &format!("/v1/sessions/{id}/pose"))
        .header("if-none-match", &etag)
        .send()
        .await
        .expect("answer");
    assert_eq!(r.status().as_u16(), 304, "If-None-Match reaches the owner");
    // A token on the query string (the dashboard's EventSource) is carried as the header.
    let open_b = client(ports[1]);
    let by_query = raw(
        &open_b,
        &format!("/v1/sessions/{id}/pose?access_token={ALICE_READ}"),
    )
    .await;
    assert_eq!(by_query.0, 200, "{by_query:?}");
    // Another owner's token: refused through b exactly as by a (not found, ids do not leak).
    let (bob_a, bob_b) = (
        client(ports[0]).with_token(BOB),
        client(ports[1]).with_token(BOB),
    );
    for p in ["", "/pose", "/events"] {
        let path = format!("/v1/sessions/{id}{p}");
        let (on_a, through_b) = (raw(&bob_a, &path).await, raw(&bob_b, &path).await);
        assert_eq!(on_a.0, 404, "{on_a:?}");
        assert_eq!(
            on_a, through_b,
            "{path}: bob is refused the same way through b"
        );
    }
    let e = bob_b.post_steps(&id, &inputs[6]).await.unwrap_err();
    assert_eq!(e.status(), Some(404), "{e:?}");
    // No token at all: b refuses it itself.
    let e = open_b.get_pose(&id).await.unwrap_err();
    assert_eq!(e.status(), Some(401), "{e:?}");
    // A forged forwarding mark is ignored: the request is forwarded (and scoped) as any.
    for (c, want) in [(&cb, 200), (&bob_b, 404), (&ca, 200)] {
        let r = c
            .request(Method::GET, &format!("/v1/sessions/{id}/pose"))
            .header("x-slamd-forwarded", "forged")
            .send()
            .await
            .expect("answer");
        assert_eq!(r.status().as_u16(), want, "a forged mark changes nothing");
    }
    // The event stream through b streams: a batch posted to a arrives as an event.
    let mut events = cb.events(&id, None).await.expect("stream through b");
    let posted = ca.post_steps(&id, &inputs[6]).await.expect("post on a");
    let seen = tokio::time::timeout(Duration::from_secs(5), async {
        while let Some(ev) = events.next().await {
            let ev = ev.expect("event");
            if let Some(batch) = ev.batch() {
                if batch.seq == posted.seq {
                    return true;
                }
            }
        }
        false
    })
    .await;
    assert_eq!(seen, Ok(true), "the batch's event came through b");
    drop(events);
    // What forwarding costs: the same read from the owner and through b.
    let n = 200;
    let mut took = [Duration::ZERO; 2];
    for (k, c) in [&ca, &cb].into_iter().enumerate() {
        let t0 = Instant::now();
        for _ in 0..n {
            c.get_pose(&id).await.expect("pose");
        }
        took[k] = t0.elapsed();
    }
    println!(
        "GET /pose, {n} sequential: from the owner {:.0} µs each, through another node {:.0} µs each (forwarding adds {:.0} µs)",
        took[0].as_secs_f64() * 1e6 / n as f64,
        took[1].as_secs_f64() * 1e6 / n as f64,
        (took[1].as_secs_f64() - took[0].as_secs_f64()) * 1e6 / n as f64
    );
    // The owner killed: b answers 503 (nothing to forward to) until its lease lapsed and b
    // took the session over, then serves it with everything acknowledged.
    let _ = a.child.kill();
    let _ = a.child.wait();
    let t0 = Instant::now();
    let pose = loop {
        match cb.get_session(&id).await {
            Ok(info) => break info,
            Err(e) => {
                assert_eq!(e.code(), Some("storage_unavailable"), "{e:?}");
                assert!(t0.elapsed() < Duration::from_secs(10), "b never took over");
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        }
    };
    assert_eq!(pose.seq, posted.seq, "every acknowledged batch is there");
    for n in [&mut a, &mut b] {
        let _ = n.child.kill();
        let _ = n.child.wait();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_session_list_and_the_per_owner_quota_span_the_cluster() {
    let Some(db) = PgFixture::new("the_session_list_and_quota_span_the_cluster").await else {
        return;
    };
    let dir = TempDir::new("cluster-list");
    let mut flags = tokens(&dir);
    flags.extend(["--max-sessions-per-owner".to_string(), "3".to_string()]);
    let ports: Vec<u16> = (0..2).map(|_| free_port()).collect();
    let mut a = launch_with(&dir, &db.url, "a", ports[0], &args(&flags)).await;
    let mut b = launch_with(&dir, &db.url, "b", ports[1], &args(&flags)).await;
    let alice = [
        client(ports[0]).with_token(ALICE),
        client(ports[1]).with_token(ALICE),
    ];
    let bob = client(ports[1]).with_token(BOB);
    let mut mine = Vec::new();
    for node in [0, 1, 0] {
        mine.push(
            alice[node]
                .create_session(&config(0))
                .await
                .expect("create")
                .id,
        );
    }
    let theirs = bob.create_session(&config(0)).await.expect("create").id;
    for c in &alice {
        let list = c.list_sessions().await.expect("list");
        let ids: Vec<&str> = list.sessions.iter().map(|s| s.id.as_str()).collect();
        assert_eq!(
            ids,
            mine,
            "every session of alice, oldest first, through {}",
            c.base_url()
        );
        assert_eq!(list.count, 3);
        // Each session names the node that holds it (where its Foxglove endpoint is).
        for (s, node) in list.sessions.iter().zip([0, 1, 0]) {
            let held = s.node.as_ref().expect("a node with a shared store");
            let name = ["a", "b"][node];
            let url = format!("http://127.0.0.1:{}", ports[node]);
            assert_eq!(
                (held.id.as_str(), held.url.as_deref()),
                (name, Some(url.as_str()))
            );
        }
    }
    // The session's own info says the same, through either node.
    for c in &alice {
        let info = c.get_session(&mine[1]).await.expect("info");
        let held = info.node.expect("a node with a shared store");
        assert_eq!(held.id, "b", "through {}", c.base_url());
    }
    let list = bob.list_sessions().await.expect("list");
    assert_eq!(list.count, 1);
    assert_eq!(list.sessions[0].id, theirs);
    let admin = client(ports[0])
        .with_token(ADMIN)
        .list_sessions()
        .await
        .expect("list");
    assert_eq!(admin.count, 4, "an admin sees every owner's sessions");
    // Alice has 3 over two nodes (2 on a, 1 on b): a fourth is refused on either.
    for c in &alice {
        let e = c.create_session(&config(0)).await.unwrap_err();
        assert_eq!(e.code(), Some("too_many_sessions"), "{e:?}");
    }
    let rows = db.client().await;
    let count = |sql: &'static str| {
        let rows = &rows;
        async move {
            rows.query_one(sql, &[])
                .await
                .expect("count")
                .get::<_, i64>(0)
        }
    };
    assert_eq!(
        count("SELECT count(*) FROM slamd_leases").await,
        count("SELECT count(*) FROM slamd_sessions").await,
        "a refused creation leaves no lease behind"
    );
    // Deleting one (held by b, through a: forwarded) makes room again.
    alice[0].delete_session(&mine[1]).await.expect("delete");
    alice[0]
        .create_session(&config(0))
        .await
        .expect("room again");
    for n in [&mut a, &mut b] {
        let _ = n.child.kill();
        let _ = n.child.wait();
    }
}

/// A client of the test CA only (`tests/data/tls`: a certificate for 127.0.0.1).
fn https_client(port: u16) -> SlamClient {
    use rustls::pki_types::pem::PemObject;
    let mut roots = rustls::RootCertStore::empty();
    for c in rustls::pki_types::CertificateDer::pem_file_iter(crate::bin::tls_data().join("ca.pem"))
        .expect("CA file")
    {
        roots.add(c.expect("CA")).expect("a CA");
    }
    #[allow(deprecated)] // slamd serves with the same provider.
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let config = rustls::ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .expect("versions")
        .with_root_certificates(roots)
        .with_no_client_auth();
    SlamClient::with_client(
        reqwest::Client::builder()
            .use_preconfigured_tls(config)
            .timeout(Duration::from_secs(10))
            .build()
            .expect("client"),
        format!("https://127.0.0.1:{port}"),
    )
}

/// Nodes that serve HTTPS forward to each other over HTTPS, checking the other's
/// certificate against `--cluster-ca`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn nodes_serving_https_forward_over_https_to_the_cluster_ca() {
    let Some(db) = PgFixture::new("nodes_serving_https_forward_over_https").await else {
        return;
    };
    let dir = TempDir::new("cluster-https");
    let tls = crate::bin::tls_data();
    let (cert, key, ca) = (
        tls.join("server.pem").display().to_string(),
        tls.join("server.key").display().to_string(),
        tls.join("ca.pem").display().to_string(),
    );
    let ports: Vec<u16> = (0..2).map(|_| free_port()).collect();
    let mut nodes = Vec::new();
    for (name, port) in ["a", "b"].into_iter().zip(&ports) {
        let advertise = format!("https://127.0.0.1:{port}");
        let flags = [
            "--tls-cert",
            &cert,
            "--tls-key",
            &key,
            "--cluster-ca",
            &ca,
            "--advertise",
            &advertise,
        ];
        nodes.push(launch_probed(&dir, &db.url, name, *port, &flags, https_client(*port)).await);
    }
    let (ca_client, cb) = (https_client(ports[0]), https_client(ports[1]));
    let id = ca_client
        .create_session(&config(0))
        .await
        .expect("create")
        .id;
    for s in &batches(0, 5, 3, 2) {
        cb.post_steps(&id, s).await.expect("forwarded over https");
    }
    let path = format!("/v1/sessions/{id}/state");
    assert_eq!(raw(&ca_client, &path).await, raw(&cb, &path).await);
    for mut n in nodes {
        let _ = n.child.kill();
        let _ = n.child.wait();
    }
}

const SESSIONS: usize = 4;
const PER_BATCH: usize = 3;
const BATCHES: usize = 2000;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_node_drained_under_load_hands_its_sessions_over_losing_nothing() {
    let Some(db) = PgFixture::new("a_node_drained_under_load").await else {
        return;
    };
    let dir = TempDir::new("cluster-drain");
    let names = ["a", "b", "c"];
    let ports: Vec<u16> = names.iter().map(|_| free_port()).collect();
    let mut nodes: Vec<Node> = Vec::new();
    for (name, port) in names.iter().zip(&ports) {
        nodes.push(launch_with(&dir, &db.url, name, *port, &[]).await);
    }
    let inputs: Arc<Vec<Vec<Vec<StepDto>>>> = Arc::new(
        (0..SESSIONS)
            .map(|k| batches(k, 53, BATCHES, PER_BATCH))
            .collect(),
    );
    let library = Arc::new(Registry::new(Limits::default()));
    let mut ids = Vec::new();
    let mut refs = Vec::new();
    for k in 0..SESSIONS {
        // Two on a, one each on b and c: a is the one drained.
        let c = client(ports[[0, 0, 1, 2][k]]);
        ids.push(c.create_session(&config(k)).await.expect("create").id);
        refs.push(Reference {
            session: library
                .create(config(k).to_spec().expect("spec"))
                .await
                .expect("reference"),
            applied: 0,
        });
    }
    let acked: Arc<Vec<AtomicU64>> = Arc::new((0..SESSIONS).map(|_| AtomicU64::new(0)).collect());
    let stop = Arc::new(AtomicBool::new(false));
    let refusals: Arc<Mutex<Vec<String>>> = Arc::default();
    let answered = Arc::new(AtomicU64::new(0));
    // Nodes the clients no longer send to (a load balancer's health check).
    let down: Arc<Mutex<Vec<usize>>> = Arc::default();
    let mut tasks = Vec::new();
    for (k, id) in ids.iter().enumerate() {
        let (id, inputs, acked, stop, ports) = (
            id.clone(),
            inputs.clone(),
            acked.clone(),
            stop.clone(),
            ports.clone(),
        );
        let (refusals, answered, down) = (refusals.clone(), answered.clone(), down.clone());
        tasks.push(tokio::spawn(async move {
            let mut rng = TestRng::seeded(k as u64 + 11);
            let mut n = 0;
            while !stop.load(Ordering::SeqCst) && n < BATCHES {
                let mut node = (rng.next().abs() * 3.0) as usize % 3;
                while down.lock().unwrap().contains(&node) {
                    node = (node + 1) % 3;
                }
                match client(ports[node]).post_steps(&id, &inputs[k][n]).await {
                    Ok(r) => {
                        acked[k].fetch_max(r.seq.unwrap_or(0), Ordering::SeqCst);
                        answered.fetch_add(1, Ordering::Relaxed);
                        n += 1;
                    }
                    Err(e) if e.code() == Some("storage_unavailable") => {
                        tokio::time::sleep(Duration::from_millis(10)).await;
                    }
                    Err(e) => {
                        refusals.lock().unwrap().push(format!("{e:?}"));
                        tokio::time::sleep(Duration::from_millis(10)).await;
                    }
                }
            }
        }));
    }
    tokio::time::sleep(Duration::from_millis(600)).await;
    let before = answered.load(Ordering::Relaxed);
    let drained = reqwest::Client::new()
        .post(format!("http://127.0.0.1:{}/v1/admin/drain", ports[0]))
        .send()
        .await
        .expect("drain");
    assert_eq!(drained.status().as_u16(), 202);
    let t0 = Instant::now();
    loop {
        let h = client(ports[0]).health().await.expect("health");
        let store = h.store.expect("a shared store");
        assert!(store.draining, "healthz says draining");
        if store.owned == 0 && h.sessions == 0 {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "a never handed its sessions over"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    println!(
        "drain: a held no session {:.0} ms after the request",
        t0.elapsed().as_secs_f64() * 1e3
    );
    let e = client(ports[0])
        .create_session(&config(0))
        .await
        .unwrap_err();
    assert_eq!(
        e.code(),
        Some("storage_unavailable"),
        "a draining node creates nothing"
    );
    // The load goes on through every node, a included (it forwards).
    tokio::time::sleep(Duration::from_millis(1000)).await;
    // SIGTERM drains too: b's sessions go to c (a, draining, takes none) while b still
    // answers, then b stops.
    down.lock().unwrap().push(1);
    let t1 = Instant::now();
    let pid = nodes[1].child.id().to_string();
    assert!(std::process::Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .expect("kill")
        .success());
    let status = nodes[1].child.wait().expect("b stops");
    assert!(
        status.success(),
        "b stopped cleanly after SIGTERM: {status}"
    );
    println!(
        "SIGTERM: b drained and stopped in {:.0} ms",
        t1.elapsed().as_secs_f64() * 1e3
    );
    tokio::time::sleep(Duration::from_millis(1000)).await;
    stop.store(true, Ordering::SeqCst);
    for t in tasks {
        t.await.expect("client task");
    }
    let refused = refusals.lock().unwrap().clone();
    assert!(refused.is_empty(), "only retryable 503s: {refused:?}");
    assert!(
        answered.load(Ordering::Relaxed) > before + 20,
        "batches were acknowledged after the drain"
    );
    assert!(owned_by(&db, "a").await.is_empty(), "a holds no lease");
    assert!(owned_by(&db, "b").await.is_empty(), "b holds no lease");
    for (k, id) in ids.iter().enumerate() {
        let (on, info) = served(&ports, id).await;
        let seq = info.seq.unwrap_or(0);
        let acked = acked[k].load(Ordering::SeqCst);
        assert!(
            seq >= acked,
            "session {k}: seq {seq} < acknowledged {acked}"
        );
        assert_eq!(seq % PER_BATCH as u64, 0, "session {k}: mid-batch");
        let whole = seq / PER_BATCH as u64;
        refs[k].advance(&inputs[k], whole as usize).await;
        let mut got = client(ports[on])
            .get_state(id, Some(4003))
            .await
            .expect("state");
        assert!(got.version >= refs[k].state().version);
        got.version = refs[k].state().version;
        assert_same_state(
            &got,
            &refs[k].state(),
            &format!("session {k} after the drain"),
        );
    }
    for mut n in nodes {
        let _ = n.child.kill();
        let _ = n.child.wait();
    }
}
