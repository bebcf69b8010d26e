//! The real `slamd` binary, killed with SIGKILL at random moments while four clients post
//! batches concurrently, then restarted, 20 times over. After every restart: each session's
//! last seq is at least the highest acknowledged one (nothing acknowledged is lost), it sits on
//! a batch boundary with matching batch and version counters (no batch was half-applied), and
//! the full state equals, bit for bit, an uninterrupted in-process library run of the same
//! batches.

use crate::support;

use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::reference::Reference;
use slamd::client::SlamClient;
use slamd::http::dto::*;
use slamd::sessions::{Limits, Registry};
use support::*;

const SESSIONS: usize = 4;
const PER_BATCH: usize = 3;
const BATCHES: usize = 3000;
const CYCLES: usize = 20;

fn free_port() -> u16 {
    let l = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
    l.local_addr().expect("addr").port()
}

/// A running `slamd serve`.
struct Proc {
    child: Child,
    client: SlamClient,
}

async fn launch(dir: &TempDir, port: u16, durability: &str) -> Proc {
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(dir.path().join("slamd.log"))
        .expect("log file");
    let child = Command::new(env!("CARGO_BIN_EXE_slamd"))
        .args([
            "serve",
            "--addr",
            &format!("127.0.0.1:{port}"),
            "--data-dir",
        ])
        .arg(dir.path().join("data"))
        .args(["--durability", durability, "--snapshot-every", "5"])
        .env("RUST_LOG", "slamd=info")
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .expect("start slamd");
    let client = SlamClient::with_client(
        reqwest::Client::builder()
            .timeout(Duration::from_secs(10))
            .build()
            .expect("client"),
        format!("http://127.0.0.1:{port}"),
    );
    let mut p = Proc { child, client };
    let t0 = Instant::now();
    loop {
        if p.client.health().await.is_ok() {
            return p;
        }
        if let Ok(Some(status)) = p.child.try_wait() {
            let log = std::fs::read_to_string(dir.path().join("slamd.log")).unwrap_or_default();
            panic!("slamd exited with {status} before serving:\n{log}");
        }
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "slamd did not come up"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigkill_loses_nothing_acknowledged_and_never_half_applies_a_batch() {
    let t_start = Instant::now();
    let dir = TempDir::new("crash");
    let seed = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(1, |d| d.as_nanos() as u64);
    println!("kill-timing seed {seed}");
    let mut rng = TestRng::seeded(seed);
    let inputs: Arc<Vec<Vec<Vec<StepDto>>>> = Arc::new(
        (0..SESSIONS)
            .map(|k| batches(k, 77, BATCHES, PER_BATCH))
            .collect(),
    );
    let port = free_port();
    let mut p = launch(&dir, port, "fsync").await;
    let library = Arc::new(Registry::new(Limits::default()));
    let mut ids = Vec::new();
    let mut refs = Vec::new();
    for k in 0..SESSIONS {
        ids.push(
            p.client
                .create_session(&config(k))
                .await
                .expect("create")
                .id,
        );
        let spec = config(k).to_spec().expect("spec");
        refs.push(Reference {
            session: library.create(spec).await.expect("reference"),
            applied: 0,
        });
    }
    let acked: Arc<Vec<AtomicU64>> = Arc::new((0..SESSIONS).map(|_| AtomicU64::new(0)).collect());
    let mut killed_with_requests_in_flight = 0;
    for cycle in 0..CYCLES {
        let stop = Arc::new(AtomicBool::new(false));
        let mut tasks = Vec::new();
        for (k, id) in ids.iter().enumerate() {
            let (c, id, inputs, acked, stop) = (
                p.client.clone(),
                id.clone(),
                inputs.clone(),
                acked.clone(),
                stop.clone(),
            );
            tasks.push(tokio::spawn(async move {
                let Ok(info) = c.get_session(&id).await else {
                    return 0; // killed before this client started
                };
                let seq = info.seq.unwrap_or(0);
                let mut next = (seq as usize) / PER_BATCH;
                let mut posted = 0;
                while !stop.load(Ordering::SeqCst) && next < BATCHES {
                    match c.post_steps(&id, &inputs[k][next]).await {
                        Ok(r) => {
                            acked[k].fetch_max(r.seq.unwrap_or(0), Ordering::SeqCst);
                            next += 1;
                            posted += 1;
                        }
                        Err(_) => break,
                    }
                }
                posted
            }));
        }
        tokio::time::sleep(Duration::from_millis(
            40 + (rng.next().abs() * 200.0) as u64,
        ))
        .await;
        p.child.kill().expect("SIGKILL");
        let status = p.child.wait().expect("wait");
        assert!(!status.success(), "slamd was killed");
        stop.store(true, Ordering::SeqCst);
        let mut posted = 0;
        for t in tasks {
            posted += t.await.expect("client task");
        }
        if posted > 0 {
            killed_with_requests_in_flight += 1;
        }
        let durability = if cycle % 2 == 0 { "os" } else { "fsync" };
        p = launch(&dir, port, durability).await;
        for (k, id) in ids.iter().enumerate() {
            let info = p.client.get_session(id).await.expect("recovered");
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
            assert_eq!(
                info.stats.batches, whole,
                "cycle {cycle} session {k}: batches"
            );
            assert_eq!(info.version, whole, "cycle {cycle} session {k}: version");
            refs[k].advance(&inputs[k], whole as usize).await;
            let got = p.client.get_state(id, Some(4003)).await.expect("state");
            assert_same_state(
                &got,
                &refs[k].state(),
                &format!("cycle {cycle} session {k}"),
            );
        }
    }
    // The last word: a graceful stop (SIGTERM) and one more start give the same maps.
    let before: Vec<MapResponse> =
        futures_util::future::join_all(ids.iter().map(|id| p.client.get_map(id)))
            .await
            .into_iter()
            .map(|m| m.expect("map"))
            .collect();
    let pid = p.child.id().to_string();
    let term = Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .expect("kill");
    assert!(term.success());
    assert!(p.child.wait().expect("wait").success(), "graceful exit");
    let mut p = launch(&dir, port, "fsync").await;
    for (k, id) in ids.iter().enumerate() {
        let map = p.client.get_map(id).await.expect("map");
        assert_same_map(&map, &before[k], &format!("session {k} after SIGTERM"));
        let reference = MapResponse::from(&*refs[k].session.snapshot());
        assert_same_map(
            &map,
            &reference,
            &format!("session {k} against the library"),
        );
        assert!(refs[k].applied > 0, "session {k} got batches through");
    }
    let total: usize = refs.iter().map(|r| r.applied).sum();
    println!(
        "{CYCLES} SIGKILL cycles ({killed_with_requests_in_flight} with batches flowing), \
         {total} batches recovered, {:.1} s",
        t_start.elapsed().as_secs_f64()
    );
    assert!(killed_with_requests_in_flight >= CYCLES / 2);
    p.child.kill().expect("kill");
    let _ = p.child.wait();
}
