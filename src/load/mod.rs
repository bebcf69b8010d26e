//! `slamd load`: drives K sessions concurrently over HTTP and reports throughput and latency
//! percentiles, against a baseline measured in the same process.
//!
//! # Workload
//!
//! Every session replays the same simulated run ([`Workload`]): a loop of `landmarks`
//! landmarks (20 by default) whose spacing and sensor range give about five sightings per
//! step, known correspondences, one step per request by default. Before timing, each session
//! is sent its first lap in one batch, so the timed requests update full maps, not growing
//! ones. Bodies are prepared before timing (only `seq` is spliced in per request) and
//! responses are read but not parsed, so the client spends as little of the shared CPU as it
//! can.
//!
//! # Modes
//!
//! - `ingest`: `POST /v1/sessions/{id}/steps`, each session one robot (one request in flight).
//! - `echo`: the same bodies to `POST /bench/echo/{id}`, a route that parses them with the API's
//!   own extractor into the same [`StepsRequest`](crate::http::dto::StepsRequest) and answers
//!   a small JSON without touching a filter. It exists only on the server this tool hosts in-process, never in the production
//!   router, and it has none of the production middleware (trace, metrics, CORS, compression,
//!   limits), so the ingest/echo ratio charges all of that to slamd.
//! - `stack`: the same bodies to `POST /v1/sessions/{id}/steps` of a session that does not
//!   exist: every production layer and the extractor run, then a 404, no filter.
//! - `suite`: stack, then echo and ingest alternating for `--rounds` rounds, ingest with map
//!   pollers, and ingest at half the measured ingest rate (open loop), on one self-hosted
//!   server, then the targets (ratios: the median over the rounds).
//! - `foxglove`: ingest alternating without and with one Foxglove subscriber per session
//!   (`--foxglove-addr` on the self-hosted server, every channel of its session subscribed)
//!   for `--rounds` rounds: the cost of the live endpoint, target ≥ 90 % (median ratio).
//! - `durability`: ingest into three self-hosted servers, in memory, `os` and `fsync` (on
//!   temporary data directories; a fourth on PostgreSQL with `--store URL`), alternating for
//!   `--rounds` rounds, then the durability target on the median of the per-round ratios
//!   (and with `--store`, PostgreSQL ≥ 50 % of `fsync`, and the database server's CPU).
//!
//! `--rate R` makes the load open loop: requests are scheduled at `R` per second in total, and
//! when a session has fallen behind its schedule latency is measured from the scheduled time,
//! so a stalled server is charged for the requests it delayed (no coordinated omission).
//! `--pollers N` adds N dashboards, each polling every session's map at `--poll-hz` with
//! `If-None-Match`.
//!
//! `--rss-every SECS` samples the resident memory of this process (the self-hosted server
//! and the client) or of `--rss-pid PID` (an external `slamd serve`) from `/proc/PID/statm`
//! while the phases run, and reports its start, end and peak: a soak is
//! `slamd load --duration 600 --rss-every 5` (or against a durable server with `--url`).
//!
//! Client and self-hosted server share the machine's cores, and on a busy machine wall-clock
//! throughput moves with everything else that runs. So each phase also records the process's
//! CPU time, and the suite states the ingest/echo ratio both ways: by throughput (the target's
//! terms) and by CPU time per request (the intrinsic cost ratio, which is what the throughput
//! ratio tends to when both phases are CPU-bound). Echo often is not: on a VM whose idle
//! vCPUs wake slowly it is bound by wake-up latency, which flatters the throughput ratio.

mod echo;
mod foxglove;
mod options;
mod phase;
mod report;
mod workload;

use echo::serve_with_echo;
pub use foxglove::foxglove_cost;
pub use options::*;
use phase::*;
pub use report::*;
pub use workload::*;

use tokio::net::TcpListener;
use tokio::sync::watch;

use crate::client::SlamClient;
use crate::server::{ServerConfig, Storage};
use crate::sessions::{Durability, StoreConfig};

/// Path spacing between neighbouring landmarks of the load world [m]; with [`MAX_RANGE`] it
/// sets the sightings per step (about five), whatever the landmark count.
const LANDMARK_SPACING: f64 = 2.6;
/// Sensor range of the load world [m].
const MAX_RANGE: f64 = 6.5;
/// Smallest loop radius, so the landmark band (1–4 m either side) fits inside the loop [m].
const MIN_RADIUS: f64 = 8.0;
/// Laps simulated: the first warms every session up; the rest are replayed, cyclically.
const LAPS: f64 = 4.0;
/// Seed of the load world (fixed, so runs are comparable).
const SEED: u64 = 7;

/// `slamd load`: runs what the arguments ask for and prints the report.
pub async fn cli(args: LoadArgs) -> Result<LoadReport, LoadError> {
    let options = args.options()?;
    let report = match &args.url {
        Some(url) => run(url, &options).await?,
        None if options.mode == Mode::Durability => durability(&options).await?,
        None if options.mode == Mode::Foxglove => foxglove_cost(&options).await?,
        None => self_hosted(&options).await?,
    };
    if args.json {
        let text = serde_json::to_string_pretty(&report).map_err(std::io::Error::other)?;
        println!("{text}");
    } else {
        print!("{}", report.table());
    }
    Ok(report)
}

/// Runs the load against a server this function hosts in-process on 127.0.0.1:0, with the
/// echo baseline route added, and shuts it down afterwards.
pub async fn self_hosted(options: &LoadOptions) -> Result<LoadReport, LoadError> {
    options.validate(true)?;
    let listener = TcpListener::bind("127.0.0.1:0").await?;
    let url = format!("http://{}", listener.local_addr()?);
    let (stop, stopped) = watch::channel(false);
    let server = tokio::spawn(serve_with_echo(listener, options.sessions, async move {
        let mut rx = stopped;
        let _ = rx.wait_for(|s| *s).await;
    }));
    let result = run_validated(&url, options, true).await;
    stop.send_replace(true);
    server
        .await
        .map_err(|e| std::io::Error::other(e.to_string()))??;
    result
}

/// The durability comparison: three servers in this process (in memory, `os`, `fsync`, the
/// last two on temporary data directories removed afterwards), ingest phases round-robin,
/// and the target `os ≥ 75 % of in-memory` on the median of the per-round ratios.
pub async fn durability(options: &LoadOptions) -> Result<LoadReport, LoadError> {
    options.validate(true)?;
    let root = std::env::temp_dir().join(format!("slamd-load-{}", uuid::Uuid::new_v4()));
    let result = durability_in(options, &root).await;
    let _ = std::fs::remove_dir_all(&root);
    result
}

async fn durability_in(
    options: &LoadOptions,
    root: &std::path::Path,
) -> Result<LoadReport, LoadError> {
    let mut kinds: Vec<(&str, Storage)> = [
        ("memory", None),
        ("os", Some(Durability::Os)),
        ("fsync", Some(Durability::Fsync)),
    ]
    .into_iter()
    .map(|(name, durability)| {
        let storage = durability.map_or(Storage::Memory, |durability| {
            Storage::Sqlite(StoreConfig {
                durability,
                ..StoreConfig::new(root.join(name))
            })
        });
        (name, storage)
    })
    .collect();
    if let Some(url) = &options.store {
        kinds.push((
            "postgres",
            Storage::Postgres(crate::sessions::postgres::PgConfig {
                url: url.clone(),
                ca: None,
                node_id: format!("load-{}", std::process::id()),
                advertise: None,
                lease_ttl: crate::sessions::postgres::DEFAULT_LEASE_TTL,
                snapshot_every: crate::sessions::store::DEFAULT_SNAPSHOT_EVERY,
                checkpoint_chunk: crate::sessions::postgres::CHECKPOINT_CHUNK,
            }),
        ));
    }
    let (stop, stopped) = watch::channel(false);
    let mut servers = Vec::new();
    let mut urls = Vec::new();
    for (_, storage) in &kinds {
        let mut config = ServerConfig::default();
        config.limits.max_sessions = config.limits.max_sessions.max(options.sessions);
        config.storage = storage.clone();
        let listener = TcpListener::bind("127.0.0.1:0").await?;
        urls.push(format!("http://{}", listener.local_addr()?));
        let mut rx = stopped.clone();
        servers.push(tokio::spawn(crate::server::serve(
            listener,
            config,
            async move {
                let _ = rx.wait_for(|s| *s).await;
            },
        )));
    }
    let names: Vec<&str> = kinds.iter().map(|k| k.0).collect();
    let result = durability_phases(options, &names, &urls).await;
    stop.send_replace(true);
    for server in servers {
        server
            .await
            .map_err(|e| std::io::Error::other(e.to_string()))??;
    }
    result
}

async fn durability_phases(
    options: &LoadOptions,
    names: &[&str],
    urls: &[String],
) -> Result<LoadReport, LoadError> {
    let (workload, http) = prepare(options).await?;
    let clients: Vec<SlamClient> = urls
        .iter()
        .map(|u| SlamClient::with_client(http.clone(), u))
        .collect();
    for c in &clients {
        c.health().await?;
    }
    let mut report = LoadReport::new(urls.join(" "), true, options, &workload);
    let phase = Phase {
        mode: Mode::Ingest,
        rate: None,
        pollers: 0,
        foxglove: None,
    };
    let (mut os, mut fsync, mut os_cpu) = (Vec::new(), Vec::new(), Vec::new());
    let (mut pg, mut pg_cpu) = (Vec::new(), Vec::new());
    for round in 1..=options.rounds {
        let mut got = Vec::new();
        for (client, name) in clients.iter().zip(names) {
            let before = postgres_cpu_seconds();
            let mut p = run_phase(client, &workload, options, &phase).await?;
            p.name = format!("ingest · {name} · round {round}");
            if *name == "postgres" {
                if let (Some(b), Some(a)) = (before, postgres_cpu_seconds()) {
                    pg_cpu.push(1e6 * (a - b) / p.requests.max(1) as f64);
                }
            }
            got.push(p.clone());
            report.phases.push(p);
        }
        if let Some(p) = got.get(3) {
            pg.push(100.0 * p.steps_per_s / got[2].steps_per_s.max(f64::MIN_POSITIVE));
        }
        let ratio =
            |a: &PhaseReport| 100.0 * a.steps_per_s / got[0].steps_per_s.max(f64::MIN_POSITIVE);
        os.push(ratio(&got[1]));
        fsync.push(ratio(&got[2]));
        if let (Some(m), Some(o)) = (got[0].cpu_us_per_request, got[1].cpu_us_per_request) {
            os_cpu.push(100.0 * m / o);
        }
    }
    let os = median(&mut os);
    report.targets.push(TargetCheck {
        what: format!(
            "os / in-memory throughput, median of {} rounds",
            options.rounds
        ),
        measured: os,
        goal: 75.0,
        unit: "%",
        at_least: true,
        met: os >= 75.0,
    });
    if !os_cpu.is_empty() {
        let cpu = median(&mut os_cpu);
        report.targets.push(TargetCheck {
            what: "os / in-memory, by CPU time per request".into(),
            measured: cpu,
            goal: 75.0,
            unit: "%",
            at_least: true,
            met: cpu >= 75.0,
        });
    }
    let fsync = median(&mut fsync);
    report.targets.push(TargetCheck {
        what: "fsync / in-memory throughput (reported, no goal)".into(),
        measured: fsync,
        goal: 0.0,
        unit: "%",
        at_least: true,
        met: true,
    });
    postgres_targets(&mut report, options.rounds, &mut pg, &mut pg_cpu);
    Ok(report)
}

/// The PostgreSQL store's targets: throughput against the embedded `fsync`, and the
/// database server's own CPU per request.
fn postgres_targets(report: &mut LoadReport, rounds: usize, pg: &mut [f64], pg_cpu: &mut [f64]) {
    if pg.is_empty() {
        return;
    }
    let ratio = median(pg);
    report.targets.push(TargetCheck {
        what: format!("postgres / fsync throughput, median of {rounds} rounds"),
        measured: ratio,
        goal: 50.0,
        unit: "%",
        at_least: true,
        met: ratio >= 50.0,
    });
    if !pg_cpu.is_empty() {
        report.targets.push(TargetCheck {
            what: "PostgreSQL server CPU per request, µs (reported, no goal)".into(),
            measured: median(pg_cpu),
            goal: 0.0,
            unit: "µs",
            at_least: true,
            met: true,
        });
    }
}

/// User plus system CPU time of every `postgres` process on this machine so far [s], from
/// `/proc/*/stat`; `None` without `/proc`.
fn postgres_cpu_seconds() -> Option<f64> {
    let mut ticks = 0u64;
    for entry in std::fs::read_dir("/proc").ok()?.flatten() {
        let Ok(stat) = std::fs::read_to_string(entry.path().join("stat")) else {
            continue;
        };
        let (Some(open), Some(close)) = (stat.find('('), stat.rfind(')')) else {
            continue;
        };
        if !stat[open + 1..close].starts_with("postgres") {
            continue;
        }
        let mut fields = stat[close + 2..].split_whitespace().skip(11);
        let utime: u64 = fields.next().and_then(|v| v.parse().ok()).unwrap_or(0);
        let stime: u64 = fields.next().and_then(|v| v.parse().ok()).unwrap_or(0);
        ticks += utime + stime;
    }
    Some(ticks as f64 / 100.0)
}

/// The median (mean of the middle two for an even count); 0 for none.
fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => 0.0,
        n if n % 2 == 1 => v[n / 2],
        n => 0.5 * (v[n / 2 - 1] + v[n / 2]),
    }
}

/// Runs the load against the server at `url` (ingest only: it has no echo route).
pub async fn run(url: &str, options: &LoadOptions) -> Result<LoadReport, LoadError> {
    options.validate(false)?;
    run_validated(url, options, false).await
}

async fn run_validated(
    url: &str,
    options: &LoadOptions,
    self_hosted: bool,
) -> Result<LoadReport, LoadError> {
    let (workload, http) = prepare(options).await?;
    let client = SlamClient::with_client(http, url);
    let client = match &options.token {
        Some(t) => client.with_token(t),
        None => client,
    };
    client.health().await?;
    let mut report = LoadReport::new(url.to_string(), self_hosted, options, &workload);
    let (stop_rss, rss_stopped) = watch::channel(false);
    let pid = options.rss_pid.unwrap_or_else(std::process::id);
    let sampler = options
        .rss_every
        .map(|every| tokio::spawn(sample_rss(pid, every, rss_stopped)));
    let single = |mode| Phase {
        mode,
        rate: options.rate,
        pollers: options.pollers,
        foxglove: None,
    };
    match options.mode {
        Mode::Ingest | Mode::Echo | Mode::Stack => {
            let p = run_phase(&client, &workload, options, &single(options.mode)).await?;
            report.phases.push(p);
        }
        Mode::Suite => {
            let closed = |mode, pollers| Phase {
                mode,
                rate: None,
                pollers,
                foxglove: None,
            };
            let stack = run_phase(&client, &workload, options, &closed(Mode::Stack, 0)).await?;
            report.phases.push(stack);
            let (mut ratios, mut cpu_ratios) = (Vec::new(), Vec::new());
            let mut ingest = None;
            for round in 1..=options.rounds {
                let mut echo =
                    run_phase(&client, &workload, options, &closed(Mode::Echo, 0)).await?;
                let mut i =
                    run_phase(&client, &workload, options, &closed(Mode::Ingest, 0)).await?;
                ratios.push(100.0 * i.steps_per_s / echo.steps_per_s.max(f64::MIN_POSITIVE));
                if let (Some(e), Some(c)) = (echo.cpu_us_per_request, i.cpu_us_per_request) {
                    cpu_ratios.push(100.0 * e / c);
                }
                if options.rounds > 1 {
                    echo.name = format!("{} · round {round}", echo.name);
                    i.name = format!("{} · round {round}", i.name);
                }
                report.phases.push(echo);
                report.phases.push(i.clone());
                ingest = Some(i);
            }
            let ingest = ingest.expect("at least one round");
            // Right after the phase it is compared with, so the machine has drifted least.
            let polled = closed(Mode::Ingest, options.pollers.max(1));
            let polled = run_phase(&client, &workload, options, &polled).await?;
            let half = Phase {
                mode: Mode::Ingest,
                rate: Some((ingest.requests_per_s / 2.0).max(1.0)),
                pollers: 0,
                foxglove: None,
            };
            let half = run_phase(&client, &workload, options, &half).await?;
            let ratio = median(&mut ratios);
            let cpu_ratio = (!cpu_ratios.is_empty()).then(|| median(&mut cpu_ratios));
            report.targets = targets(options, ratio, cpu_ratio, &ingest, &half, &polled);
            report.phases.push(polled);
            report.phases.push(half);
        }
        Mode::Durability => return invalid("durability runs its own servers: use durability()"),
        Mode::Foxglove => return invalid("foxglove runs its own server: use foxglove_cost()"),
    }
    stop_rss.send_replace(true);
    if let Some(s) = sampler {
        let samples = s.await.map_err(|e| std::io::Error::other(e.to_string()))?;
        report.memory = MemoryReport::new(pid, samples);
    }
    Ok(report)
}

/// The three targets from the suite's phases; `ratio` and `cpu_ratio` are the
/// medians over the rounds of ingest/echo by throughput and by CPU time per request [%].
fn targets(
    options: &LoadOptions,
    ratio: f64,
    cpu_ratio: Option<f64>,
    ingest: &PhaseReport,
    half: &PhaseReport,
    polled: &PhaseReport,
) -> Vec<TargetCheck> {
    let cost = 100.0 * (1.0 - polled.steps_per_s / ingest.steps_per_s.max(f64::MIN_POSITIVE));
    let polls = polled
        .polls
        .as_ref()
        .map_or(String::new(), |p| format!("{}×{} Hz", p.pollers, p.hz));
    let rounds = if options.rounds > 1 {
        format!(", median of {} rounds", options.rounds)
    } else {
        String::new()
    };
    let mut checks = vec![TargetCheck {
        what: format!(
            "ingest / echo throughput, {} sessions{rounds}",
            options.sessions
        ),
        measured: ratio,
        goal: 50.0,
        unit: "%",
        at_least: true,
        met: ratio >= 50.0,
    }];
    if let Some(ratio) = cpu_ratio {
        checks.push(TargetCheck {
            what: "ingest / echo, by CPU time per request".into(),
            measured: ratio,
            goal: 50.0,
            unit: "%",
            at_least: true,
            met: ratio >= 50.0,
        });
    }
    checks.push(TargetCheck {
        what: format!(
            "p99 at half load ({:.0} req/s)",
            half.target_rate.unwrap_or_default()
        ),
        measured: half.latency_ms.p99,
        goal: 10.0,
        unit: "ms",
        at_least: false,
        met: half.latency_ms.p99 < 10.0 && half.errors == 0,
    });
    checks.push(TargetCheck {
        what: format!("throughput cost of {polls} map polls per session"),
        measured: cost,
        goal: 10.0,
        unit: "%",
        at_least: false,
        met: cost < 10.0,
    });
    checks
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::http::dto::StepsRequest;

    /// The default workload is what the targets are stated for: 20 landmarks, about
    /// five sightings per step, every landmark mapped during the warm-up lap.
    #[test]
    fn default_workload_has_twenty_landmarks_and_five_sightings_per_step() {
        let w = Workload::new(20).unwrap();
        assert_eq!(w.landmarks, 20);
        assert!(
            (4.5..=5.5).contains(&w.sightings_per_step),
            "{} sightings per step",
            w.sightings_per_step
        );
        let names: std::collections::HashSet<_> = w
            .warmup
            .iter()
            .flat_map(|s| s.observations.iter().filter_map(|o| o.landmark.clone()))
            .collect();
        assert_eq!(names.len(), 20, "the warm-up lap sees every landmark");
    }

    /// Spliced bodies parse as the API's request type, with seq continuing the warm-up.
    #[test]
    fn bodies_parse_as_steps_requests_with_increasing_seq() {
        let w = Workload::new(20).unwrap();
        let n = w.tails.len() as u64;
        let mut last = w.warmup.len() as u64;
        for k in [0, 1, n / 3, n + 5] {
            let req: StepsRequest = serde_json::from_str(&w.body(k, 3)).unwrap();
            assert_eq!(req.steps.len(), 3);
            for s in &req.steps {
                let seq = s.seq.unwrap();
                assert!(seq > last || k == 0 && seq == last + 1);
                last = seq;
                assert!(s.control.is_some());
            }
        }
        let first: StepsRequest = serde_json::from_str(&w.body(0, 1)).unwrap();
        assert_eq!(first.steps[0].seq, Some(w.warmup.len() as u64 + 1));
    }

    /// Nearest-rank percentiles on a known sample.
    #[test]
    fn percentiles_are_nearest_rank() {
        let mut v: Vec<u32> = (1..=1000).rev().map(|i| i * 1000).collect();
        let l = Latency::of(&mut v);
        assert_eq!((l.p50, l.p90, l.p99, l.max), (500.0, 900.0, 990.0, 1000.0));
        assert_eq!(Latency::of(&mut []), Latency::default());
    }
}
