//! Three real `slamd serve --store postgres://…` processes on one database (issue #20), four
//! clients posting through random nodes (a node that does not hold a session forwards the
//! request to its owner; while the session moves it answers a retryable 503, and the client
//! tries again). Each cycle SIGKILLs the node that owns the
//! most sessions: its sessions move to the others once its leases lapse, and afterwards every
//! acknowledged seq is there, none half-applied, and every state equals an uninterrupted
//! library run. `CLUSTER_CYCLES` sets the number of cycles (3 by default; docs/scale-out.md
//! has the twenty-cycle command). A node stopped (SIGSTOP) past its lease and continued has
//! its late write refused, and nothing of it is visible; once it has dropped its stale copy,
//! it forwards requests for the session to the new owner.

use crate::support;

use std::collections::HashSet;
use std::process::{Child, Command};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::reference::Reference;
use slamd::client::SlamClient;
use slamd::http::dto::*;
use slamd::sessions::{Limits, Registry};
use support::pg::PgFixture;
use support::*;

const SESSIONS: usize = 4;
const PER_BATCH: usize = 3;
/// Inputs per session for each cycle (a cycle uses about 200-250 with forwarding on this
/// machine): a session that ran out of inputs could not acknowledge a batch after the kill.
const BATCHES_PER_CYCLE: usize = 700;
const NODES: [&str; 3] = ["a", "b", "c"];

pub(crate) fn free_port() -> u16 {
    let l = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
    l.local_addr().expect("addr").port()
}

/// A running node.
pub(crate) struct Node {
    pub(crate) name: &'static str,
    pub(crate) child: Child,
}

/// A test that fails part-way leaves no node running (one paused by SIGSTOP is continued first,
/// so that SIGKILL is acted on at once).
impl Drop for Node {
    fn drop(&mut self) {
        let pid = self.child.id().to_string();
        let _ = Command::new("kill").args(["-CONT", &pid]).status();
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub(crate) fn client(port: u16) -> SlamClient {
    SlamClient::with_client(
        reqwest::Client::builder()
            .timeout(Duration::from_secs(10))
            .build()
            .expect("client"),
        format!("http://127.0.0.1:{port}"),
    )
}

async fn launch(dir: &TempDir, url: &str, name: &'static str, port: u16) -> Node {
    launch_with(dir, url, name, port, &[]).await
}

/// [`launch`] with more `serve` flags (a tokens file, limits).
pub(crate) async fn launch_with(
    dir: &TempDir,
    url: &str,
    name: &'static str,
    port: u16,
    extra: &[&str],
) -> Node {
    launch_probed(dir, url, name, port, extra, client(port)).await
}

/// [`launch_with`], waiting for `probe` to get an answer from `/healthz` (a TLS node).
pub(crate) async fn launch_probed(
    dir: &TempDir,
    url: &str,
    name: &'static str,
    port: u16,
    extra: &[&str],
    probe: SlamClient,
) -> Node {
    let advertise = format!("http://127.0.0.1:{port}");
    let advertise = if extra.contains(&"--advertise") {
        Vec::new()
    } else {
        vec!["--advertise", advertise.as_str()]
    };
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(dir.path().join(format!("{name}.log")))
        .expect("log file");
    let child = Command::new(env!("CARGO_BIN_EXE_slamd"))
        .args(["serve", "--addr", &format!("127.0.0.1:{port}")])
        .args(["--store", url, "--node-id", name, "--lease-ttl", "1"])
        .args(&advertise)
        .args(["--snapshot-every", "5"])
        .args(extra)
        .env("RUST_LOG", "slamd=info")
        .current_dir(dir.path())
        // slamd logs to stdout.
        .stdout(log.try_clone().expect("log file"))
        .stderr(log)
        .spawn()
        .expect("start slamd");
    let mut n = Node { name, child };
    let c = probe;
    let t0 = Instant::now();
    // `/healthz` is public: it answers with or without a tokens file.
    while c.health().await.is_err() {
        if let Ok(Some(status)) = n.child.try_wait() {
            let log =
                std::fs::read_to_string(dir.path().join(format!("{name}.log"))).unwrap_or_default();
            panic!("node {name} exited with {status} before serving:\n{log}");
        }
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "node {name} did not come up"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    n.child.try_wait().expect("alive");
    n
}

/// The session through whichever node serves it (after a takeover, within a few seconds).
pub(crate) async fn served(ports: &[u16], id: &str) -> (usize, SessionInfo) {
    let t0 = Instant::now();
    loop {
        for (i, p) in ports.iter().enumerate() {
            if let Ok(info) = client(*p).get_session(id).await {
                return (i, info);
            }
        }
        assert!(
            t0.elapsed() < Duration::from_secs(15),
            "session {id} is served nowhere"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// The last lines of every node's log, for a failure's message.
pub(crate) fn log_tails(dir: &TempDir) -> String {
    let mut out = String::new();
    for name in NODES {
        let log =
            std::fs::read_to_string(dir.path().join(format!("{name}.log"))).unwrap_or_default();
        let lines: Vec<&str> = log.lines().collect();
        out.push_str(&format!("--- {name}.log\n"));
        for l in &lines[lines.len().saturating_sub(30)..] {
            out.push_str(l);
            out.push('\n');
        }
    }
    out
}

/// The node holding the most live leases.
pub(crate) async fn busiest(db: &PgFixture) -> String {
    let c = db.client().await;
    let row = c
        .query_one(
            "SELECT node FROM slamd_leases WHERE expires_at > now()
             GROUP BY node ORDER BY count(*) DESC, node LIMIT 1",
            &[],
        )
        .await
        .expect("leases");
    row.get(0)
}

/// Sessions whose live lease `node` holds.
pub(crate) async fn owned_by(db: &PgFixture, node: &str) -> HashSet<Vec<u8>> {
    let c = db.client().await;
    c.query(
        "SELECT session FROM slamd_leases WHERE node = $1 AND expires_at > now()",
        &[&node],
    )
    .await
    .expect("leases")
    .into_iter()
    .map(|r| r.get(0))
    .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigkill_of_an_owner_moves_its_sessions_and_loses_nothing_acknowledged() {
    let Some(db) = PgFixture::new("sigkill_of_an_owner_moves_its_sessions").await else {
        return;
    };
    let cycles: usize = std::env::var("CLUSTER_CYCLES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3);
    let total = BATCHES_PER_CYCLE * cycles.max(3);
    let dir = TempDir::new("cluster");
    let ports: Vec<u16> = NODES.iter().map(|_| free_port()).collect();
    let mut nodes = Vec::new();
    for (name, port) in NODES.iter().zip(&ports) {
        nodes.push(launch(&dir, &db.url, name, *port).await);
    }
    let inputs: Arc<Vec<Vec<Vec<StepDto>>>> = Arc::new(
        (0..SESSIONS)
            .map(|k| batches(k, 31, total, PER_BATCH))
            .collect(),
    );
    let library = Arc::new(Registry::new(Limits::default()));
    let mut ids = Vec::new();
    let mut refs = Vec::new();
    for k in 0..SESSIONS {
        // Created on the node that receives the request: spread over the three.
        let c = client(ports[k % NODES.len()]);
        ids.push(c.create_session(&config(k)).await.expect("create").id);
        let spec = config(k).to_spec().expect("spec");
        refs.push(Reference {
            session: library.create(spec).await.expect("reference"),
            applied: 0,
        });
    }
    let acked: Arc<Vec<AtomicU64>> = Arc::new((0..SESSIONS).map(|_| AtomicU64::new(0)).collect());
    let next: Arc<Vec<AtomicU64>> = Arc::new((0..SESSIONS).map(|_| AtomicU64::new(0)).collect());
    let mut failovers = Vec::new();
    for cycle in 0..cycles {
        let stop = Arc::new(AtomicBool::new(false));
        let killed_at: Arc<Mutex<Option<Instant>>> = Arc::default();
        let victims: Arc<Mutex<HashSet<usize>>> = Arc::default();
        let moved: Arc<Mutex<Vec<Duration>>> = Arc::default();
        let mut tasks = Vec::new();
        for (k, id) in ids.iter().enumerate() {
            let (id, inputs, acked, next, stop, ports) = (
                id.clone(),
                inputs.clone(),
                acked.clone(),
                next.clone(),
                stop.clone(),
                ports.clone(),
            );
            let (killed_at, victims, moved) = (killed_at.clone(), victims.clone(), moved.clone());
            tasks.push(tokio::spawn(async move {
                let mut rng = TestRng::seeded((cycle * SESSIONS + k) as u64 + 1);
                while !stop.load(Ordering::SeqCst) {
                    let n = next[k].load(Ordering::SeqCst) as usize;
                    if n >= total {
                        break;
                    }
                    let node = (rng.next().abs() * 3.0) as usize % 3;
                    let sent = Instant::now();
                    match client(ports[node]).post_steps(&id, &inputs[k][n]).await {
                        Ok(r) => {
                            acked[k].fetch_max(r.seq.unwrap_or(0), Ordering::SeqCst);
                            next[k].store(n as u64 + 1, Ordering::SeqCst);
                            // Taken over: a batch sent after the kill was acknowledged. (One
                            // the victim answered before it died moved nothing: the victims
                            // are named just before the kill.)
                            let killed = *killed_at.lock().unwrap();
                            if let Some(t) = killed.filter(|&t| sent > t) {
                                if victims.lock().unwrap().remove(&k) {
                                    moved.lock().unwrap().push(t.elapsed());
                                }
                            }
                        }
                        Err(_) => tokio::time::sleep(Duration::from_millis(10)).await,
                    }
                }
            }));
        }
        tokio::time::sleep(Duration::from_millis(600)).await;
        let victim = busiest(&db).await;
        let theirs = owned_by(&db, &victim).await;
        {
            let mut v = victims.lock().unwrap();
            for (k, id) in ids.iter().enumerate() {
                let key = id.parse::<uuid::Uuid>().expect("uuid").as_bytes().to_vec();
                if theirs.contains(&key) {
                    v.insert(k);
                }
            }
        }
        let at = nodes.iter().position(|n| n.name == victim).expect("a node");
        nodes[at].child.kill().expect("SIGKILL");
        *killed_at.lock().unwrap() = Some(Instant::now());
        nodes[at].child.wait().expect("wait");
        // The others take its sessions once its leases lapse (1 s).
        tokio::time::sleep(Duration::from_millis(3000)).await;
        stop.store(true, Ordering::SeqCst);
        for t in tasks {
            t.await.expect("client task");
        }
        let left: Vec<usize> = victims.lock().unwrap().iter().copied().collect();
        assert!(
            left.is_empty(),
            "cycle {cycle}: every session of node {victim} was taken over and acknowledged a batch; not {left:?} ({:?})\n{}",
            left.iter().map(|k| &ids[*k]).collect::<Vec<_>>(),
            log_tails(&dir)
        );
        failovers.extend(moved.lock().unwrap().iter().copied());
        for (k, id) in ids.iter().enumerate() {
            let (on, info) = served(&ports, id).await;
            assert_ne!(
                on, at,
                "cycle {cycle}: session {k} moved off the killed node"
            );
            let seq = info.seq.unwrap_or(0);
            let acked = acked[k].load(Ordering::SeqCst);
            assert!(
                seq >= acked,
                "cycle {cycle} session {k}: seq {seq} < acknowledged {acked}"
            );
            assert_eq!(
                seq % PER_BATCH as u64,
                0,
                "cycle {cycle} session {k}: mid-batch"
            );
            let whole = seq / PER_BATCH as u64;
            // A batch whose answer the kill cut off may be committed and then sent again
            // through another node: applied once, the copy counted as a batch of duplicates.
            assert!(
                info.stats.batches >= whole,
                "cycle {cycle} session {k}: {} batches for seq {seq}",
                info.stats.batches
            );
            refs[k].advance(&inputs[k], whole as usize).await;
            let mut got = client(ports[on])
                .get_state(id, Some(4003))
                .await
                .expect("state");
            // The version counts those copies too; everything else is compared bit for bit.
            assert!(got.version >= refs[k].state().version);
            got.version = refs[k].state().version;
            assert_same_state(
                &got,
                &refs[k].state(),
                &format!("cycle {cycle} session {k}"),
            );
            next[k].store(whole, Ordering::SeqCst);
        }
        nodes[at] = launch(&dir, &db.url, NODES[at], ports[at]).await;
    }
    let worst = failovers.iter().max().copied().unwrap_or_default();
    println!(
        "{cycles} SIGKILL cycles, {} sessions moved; kill to first acknowledged batch on the new owner: worst {:.2} s (lease TTL 1 s)",
        failovers.len(),
        worst.as_secs_f64()
    );
    for mut n in nodes {
        let _ = n.child.kill();
        let _ = n.child.wait();
    }
}

/// A node stopped past its lease while the others take its session over: when it goes on,
/// the batch it was sent meanwhile is refused (503), and nothing of it is visible.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_node_paused_past_its_lease_cannot_write_when_it_wakes() {
    let Some(db) = PgFixture::new("a_node_paused_past_its_lease_cannot_write").await else {
        return;
    };
    let dir = TempDir::new("cluster-stop");
    let ports: Vec<u16> = (0..2).map(|_| free_port()).collect();
    let mut a = launch(&dir, &db.url, "a", ports[0]).await;
    let mut b = launch(&dir, &db.url, "b", ports[1]).await;
    let inputs = batches(1, 41, 20, PER_BATCH);
    let library = Arc::new(Registry::new(Limits::default()));
    let mut reference = Reference {
        session: library
            .create(config(1).to_spec().expect("spec"))
            .await
            .expect("ref"),
        applied: 0,
    };
    let (ca, cb) = (client(ports[0]), client(ports[1]));
    let id = ca.create_session(&config(1)).await.expect("create").id;
    for s in &inputs[..5] {
        ca.post_steps(&id, s).await.expect("accepted");
    }
    let pid = a.child.id().to_string();
    assert!(Command::new("kill")
        .args(["-STOP", &pid])
        .status()
        .expect("kill")
        .success());
    // Sent to the stopped node: it is read only when the node goes on.
    let (late_c, late_id, late) = (ca.clone(), id.clone(), inputs[12].clone());
    let late = tokio::spawn(async move { late_c.post_steps(&late_id, &late).await });
    // b takes the session over once a's lease lapsed, and goes on with it.
    let t0 = Instant::now();
    for s in &inputs[5..9] {
        loop {
            match cb.post_steps(&id, s).await {
                Ok(_) => break,
                Err(e) => {
                    assert_eq!(e.code(), Some("storage_unavailable"), "{e:?}");
                    assert!(t0.elapsed() < Duration::from_secs(15), "b never took over");
                    tokio::time::sleep(Duration::from_millis(20)).await;
                }
            }
        }
    }
    assert!(Command::new("kill")
        .args(["-CONT", &pid])
        .status()
        .expect("kill")
        .success());
    let e = late.await.expect("join").unwrap_err();
    assert_eq!(
        e.code(),
        Some("storage_unavailable"),
        "the late write is refused: {e:?}"
    );
    // Nothing of it anywhere: b's state is a's five batches and its own four.
    reference.advance(&inputs, 9).await;
    let got = cb.get_state(&id, Some(4003)).await.expect("state");
    assert_same_state(&got, &reference.state(), "after the pause");
    // And a does not serve its stale copy: once it has dropped it, it forwards to b.
    let through_a = eventually_served(&ca, &id).await;
    assert_same_state(&through_a, &reference.state(), "through the woken node");
    for n in [&mut a, &mut b] {
        let _ = n.child.kill();
        let _ = n.child.wait();
    }
}

/// The state through `c` once it answers (a woken node first refuses with 503 until it has
/// dropped its stale copy, then forwards to the new owner); never a stale copy.
async fn eventually_served(c: &SlamClient, id: &str) -> StateResponse {
    let t0 = Instant::now();
    loop {
        match c.get_state(id, Some(4003)).await {
            Ok(s) => return s,
            Err(e) => {
                assert_eq!(e.code(), Some("storage_unavailable"), "{e:?}");
                assert!(
                    t0.elapsed() < Duration::from_secs(10),
                    "the woken node never forwarded"
                );
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        }
    }
}
