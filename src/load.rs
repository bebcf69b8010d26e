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
//!   own extractor into the same [`StepsRequest`] and answers a small JSON without touching a
//!   filter. It exists only on the server this tool hosts in-process, never in the production
//!   router, and it has none of the production middleware (trace, metrics, CORS, compression,
//!   limits), so the ingest/echo ratio charges all of that to slamd.
//! - `stack`: the same bodies to `POST /v1/sessions/{id}/steps` of a session that does not
//!   exist: every production layer and the extractor run, then a 404, no filter.
//! - `suite`: stack, then echo and ingest alternating for `--rounds` rounds, ingest with map
//!   pollers, and ingest at half the measured ingest rate (open loop), on one self-hosted
//!   server, then the targets (ratios: the median over the rounds).
//! - `durability`: ingest into three self-hosted servers, in memory, `os` and `fsync` (on
//!   temporary data directories), alternating for `--rounds` rounds, then the durability
//!   target on the median of the per-round ratios.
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

use std::fmt::Write as _;
use std::future::Future;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use axum::extract::Path;
use axum::routing::post;
use axum::Json;
use reqwest::{header, Method, StatusCode};
use serde::Serialize;
use tokio::net::TcpListener;
use tokio::sync::watch;
use tokio::task::JoinSet;
use tokio::time::Instant;

use crate::client::{problem, ClientError, SlamClient};
use crate::demo::{session_config, step_dto};
use crate::http::dto::{SessionSpecDto, StepDto, StepsRequest};
use crate::http::extract::ApiJson;
use crate::server::{ServerConfig, Storage};
use crate::sessions::{Durability, StoreConfig};
use crate::sim::{Layout, Run, Scenario, SimError};
use crate::slam::AssociationMode;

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

/// What to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// Post steps to real sessions.
    Ingest,
    /// Post the same bodies to the parse-only baseline route (self-hosted only).
    Echo,
    /// Post the same bodies to the steps route of a session that does not exist: the whole
    /// production middleware stack, routing and extractor run, then a 404 (no filter). A
    /// diagnostic between echo and ingest: it splits their gap into HTTP stack and session.
    Stack,
    /// Echo, stack, ingest, ingest with pollers and half-load ingest, with the targets.
    Suite,
    /// Ingest into three servers hosted here, in memory, durable `os` and durable `fsync`
    /// (temporary data directories), round-robin for `--rounds` rounds, with the durability
    /// target (self-hosted only).
    Durability,
}

/// The command line of `slamd load`.
#[derive(Debug, Clone, clap::Args)]
pub struct LoadArgs {
    /// Server to load, e.g. `http://127.0.0.1:8080`. Without it the tool serves in-process on
    /// 127.0.0.1:0 (as `--self-host`).
    #[arg(long, conflicts_with = "self_host")]
    pub url: Option<String>,
    /// Serve in-process on 127.0.0.1:0 (the default when no `--url` is given).
    #[arg(long)]
    pub self_host: bool,
    /// What to run.
    #[arg(long, value_enum, default_value_t = Mode::Ingest)]
    pub mode: Mode,
    /// Concurrent sessions (robots), each with one request in flight.
    #[arg(long, default_value_t = 64)]
    pub sessions: usize,
    /// Landmarks per session's world.
    #[arg(long, default_value_t = 20)]
    pub landmarks: usize,
    /// Steps per request.
    #[arg(long, default_value_t = 1)]
    pub steps_per_batch: usize,
    /// Seconds to run each phase.
    #[arg(long, value_name = "SECS", default_value_t = 10.0)]
    pub duration: f64,
    /// Stop a phase after this many requests in total (whichever of this and `--duration`
    /// comes first).
    #[arg(long)]
    pub requests: Option<u64>,
    /// Open loop: target requests per second over all sessions (default: closed loop).
    #[arg(long, value_name = "R")]
    pub rate: Option<f64>,
    /// Dashboards polling every session's map while ingesting (suite: at least 1).
    #[arg(long, default_value_t = 0)]
    pub pollers: usize,
    /// Polls per second of each session's map, per dashboard.
    #[arg(long, value_name = "HZ", default_value_t = 10.0)]
    pub poll_hz: f64,
    /// Bearer token for a server with a tokens file (a write token).
    #[arg(long, env = "SLAMD_TOKEN", requires = "url", hide_env_values = true)]
    pub token: Option<String>,
    /// Sample resident memory every SECS while the phases run (Linux, /proc).
    #[arg(long, value_name = "SECS")]
    pub rss_every: Option<f64>,
    /// Process whose memory --rss-every samples (default: this one, which hosts the server
    /// unless --url is given).
    #[arg(long, value_name = "PID", requires = "rss_every")]
    pub rss_pid: Option<u32>,
    /// Suite and durability: how many times the compared phases alternate; the targets use
    /// the median of the per-round ratios, so a burst of other work on the machine moves one
    /// round, not the verdict.
    #[arg(long, default_value_t = 3)]
    pub rounds: usize,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Why a load run failed.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// An option is out of its domain.
    #[error("invalid load option: {0}")]
    Invalid(String),
    /// The workload could not be simulated.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// A setup call (create, warm-up, verify) failed (boxed: a problem document is large).
    #[error("setup: {0}")]
    Client(Box<ClientError>),
    /// The self-hosted server failed.
    #[error("server: {0}")]
    Io(#[from] std::io::Error),
}

impl From<ClientError> for LoadError {
    fn from(e: ClientError) -> Self {
        LoadError::Client(Box::new(e))
    }
}

/// A validated load configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct LoadOptions {
    /// What to run.
    pub mode: Mode,
    /// Concurrent sessions.
    pub sessions: usize,
    /// Landmarks per world.
    pub landmarks: usize,
    /// Steps per request.
    pub steps_per_batch: usize,
    /// Length of each phase.
    pub duration: Duration,
    /// Request budget of each phase.
    pub requests: Option<u64>,
    /// Open-loop total rate [requests/s].
    pub rate: Option<f64>,
    /// Dashboards polling.
    pub pollers: usize,
    /// Poll rate per session per dashboard [Hz].
    pub poll_hz: f64,
    /// Sample resident memory this often.
    pub rss_every: Option<Duration>,
    /// Whose memory (`None`: this process).
    pub rss_pid: Option<u32>,
    /// Bearer token sent with every request.
    pub token: Option<String>,
    /// Alternations of the compared phases (suite, durability).
    pub rounds: usize,
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self {
            mode: Mode::Ingest,
            sessions: 64,
            landmarks: 20,
            steps_per_batch: 1,
            duration: Duration::from_secs(10),
            requests: None,
            rate: None,
            pollers: 0,
            poll_hz: 10.0,
            rss_every: None,
            rss_pid: None,
            token: None,
            rounds: 1,
        }
    }
}

fn invalid<T>(msg: impl Into<String>) -> Result<T, LoadError> {
    Err(LoadError::Invalid(msg.into()))
}

fn positive(what: &str, v: f64) -> Result<f64, LoadError> {
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        invalid(format!("{what} must be positive (got {v})"))
    }
}

impl LoadOptions {
    /// Checks every option against the others, naming the first bad one.
    pub fn validate(&self, self_hosted: bool) -> Result<(), LoadError> {
        if self.sessions == 0 || self.landmarks == 0 || self.steps_per_batch == 0 {
            return invalid("--sessions, --landmarks and --steps-per-batch must be at least 1");
        }
        if self.duration.is_zero() {
            return invalid("--duration must be positive");
        }
        if self.requests == Some(0) {
            return invalid("--requests must be at least 1");
        }
        if let Some(r) = self.rate {
            positive("--rate", r)?;
        }
        positive("--poll-hz", self.poll_hz)?;
        if !self_hosted && matches!(self.mode, Mode::Echo | Mode::Suite | Mode::Durability) {
            return invalid("echo, suite and durability need the self-hosted server (drop --url)");
        }
        if matches!(self.mode, Mode::Echo | Mode::Stack | Mode::Durability) && self.pollers > 0 {
            return invalid("--pollers need sessions to poll: use --mode ingest");
        }
        if matches!(self.mode, Mode::Suite | Mode::Durability) && self.rate.is_some() {
            return invalid("suite and durability pick their own rates; drop --rate");
        }
        if self.rounds == 0 {
            return invalid("--rounds must be at least 1");
        }
        Ok(())
    }
}

impl LoadArgs {
    /// The options these arguments describe.
    pub fn options(&self) -> Result<LoadOptions, LoadError> {
        let duration = Duration::try_from_secs_f64(positive("--duration", self.duration)?)
            .map_err(|e| LoadError::Invalid(format!("--duration: {e}")))?;
        let rss_every = match self.rss_every {
            None => None,
            Some(v) => Some(
                Duration::try_from_secs_f64(positive("--rss-every", v)?)
                    .map_err(|e| LoadError::Invalid(format!("--rss-every: {e}")))?,
            ),
        };
        Ok(LoadOptions {
            rss_every,
            rss_pid: self.rss_pid,
            token: self.token.clone(),
            mode: self.mode,
            sessions: self.sessions,
            landmarks: self.landmarks,
            steps_per_batch: self.steps_per_batch,
            duration,
            requests: self.requests,
            rate: self.rate,
            pollers: self.pollers,
            poll_hz: self.poll_hz,
            rounds: self.rounds,
        })
    }
}

/// `slamd load`: runs what the arguments ask for and prints the report.
pub async fn cli(args: LoadArgs) -> Result<LoadReport, LoadError> {
    let options = args.options()?;
    let report = match &args.url {
        Some(url) => run(url, &options).await?,
        None if options.mode == Mode::Durability => durability(&options).await?,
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
    let kinds = [
        ("memory", None),
        ("os", Some(Durability::Os)),
        ("fsync", Some(Durability::Fsync)),
    ];
    let (stop, stopped) = watch::channel(false);
    let mut servers = Vec::new();
    let mut urls = Vec::new();
    for (name, durability) in kinds {
        let mut config = ServerConfig::default();
        config.limits.max_sessions = config.limits.max_sessions.max(options.sessions);
        if let Some(durability) = durability {
            config.storage = Storage::Sqlite(StoreConfig {
                durability,
                ..StoreConfig::new(root.join(name))
            });
        }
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
    let result = durability_phases(options, &kinds.map(|k| k.0), &urls).await;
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
    names: &[&str; 3],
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
    };
    let (mut os, mut fsync, mut os_cpu) = (Vec::new(), Vec::new(), Vec::new());
    for round in 1..=options.rounds {
        let mut got = Vec::new();
        for (client, name) in clients.iter().zip(names) {
            let mut p = run_phase(client, &workload, options, &phase).await?;
            p.name = format!("ingest · {name} · round {round}");
            got.push(p.clone());
            report.phases.push(p);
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
    Ok(report)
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

/// The production router plus the echo baseline, with the default server configuration
/// (room for at least `sessions` sessions).
async fn serve_with_echo(
    listener: TcpListener,
    sessions: usize,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let mut config = ServerConfig::default();
    config.limits.max_sessions = config.limits.max_sessions.max(sessions);
    let state = config.app_state();
    let app = crate::http::router(state.clone()).route("/bench/echo/{id}", post(echo));
    let policy = crate::server::ConnectionPolicy::default();
    crate::server::serve_connections(listener, app, policy, async move {
        shutdown.await;
        state.begin_shutdown();
    })
    .await;
    Ok(())
}

/// Reply of the echo route.
#[derive(Debug, Serialize)]
struct EchoReply {
    /// Steps parsed.
    steps: usize,
}

/// The baseline: the steps route's extractors and body type, no filter.
async fn echo(Path(_id): Path<String>, ApiJson(req): ApiJson<StepsRequest>) -> Json<EchoReply> {
    Json(EchoReply {
        steps: req.steps.len(),
    })
}

/// The simulated data every session replays, prepared for cheap request building.
#[derive(Debug)]
pub struct Workload {
    /// The session configuration (the run's exact models, known correspondences).
    pub config: SessionSpecDto,
    /// The first lap, posted in one batch before timing.
    pub warmup: Vec<StepDto>,
    /// Each later step as JSON without `seq` and without its opening brace, so a request body
    /// is built by splicing `{"seq":N,` in front.
    tails: Vec<String>,
    /// Mean sightings per step over the whole run.
    pub sightings_per_step: f64,
    /// Landmarks in the world.
    pub landmarks: usize,
}

impl Workload {
    /// The load world for `landmarks` landmarks: a loop whose radius grows with the count so
    /// the sightings per step stay about five.
    pub fn scenario(landmarks: usize) -> Scenario {
        let radius = (landmarks as f64 * LANDMARK_SPACING / std::f64::consts::TAU).max(MIN_RADIUS);
        Scenario {
            layout: Layout::Loop {
                radius,
                count: landmarks,
            },
            max_range: Some(MAX_RANGE),
            laps: LAPS,
            ..Scenario::loop_world(SEED)
        }
    }

    /// Simulates and prepares the workload.
    pub fn new(landmarks: usize) -> Result<Workload, LoadError> {
        let run = Self::scenario(landmarks).try_run()?;
        Ok(Self::from_run(&run))
    }

    fn from_run(run: &Run) -> Workload {
        let lap = (run.steps.len() as f64 / LAPS).ceil() as usize;
        // Stamps are left out: the replay wraps around, and a repeated stamp would be a lie.
        let dto = |i: usize| StepDto {
            stamp: None,
            ..step_dto(&run.steps[i], None, true)
        };
        let warmup = (0..lap)
            .map(|i| StepDto {
                seq: Some(i as u64 + 1),
                ..dto(i)
            })
            .collect();
        let tails = (lap..run.steps.len())
            .map(|i| {
                let json = serde_json::to_string(&dto(i)).expect("a step serialises");
                json[1..].to_string()
            })
            .collect();
        let sightings: usize = run
            .steps
            .iter()
            .map(|s| s.sightings.iter().filter(|x| !x.is_clutter()).count())
            .sum();
        Workload {
            config: session_config("load", run, AssociationMode::Known),
            warmup,
            tails,
            sightings_per_step: sightings as f64 / run.steps.len().max(1) as f64,
            landmarks: run.world.landmarks.len(),
        }
    }

    /// The body of a session's `k`-th timed request of `per_batch` steps (seq continues after
    /// the warm-up; the data wraps around the replayed laps).
    pub fn body(&self, k: u64, per_batch: usize) -> String {
        let mut body = String::with_capacity(16 + per_batch * (self.tails[0].len() + 24));
        body.push_str("{\"steps\":[");
        for j in 0..per_batch as u64 {
            let g = k * per_batch as u64 + j;
            let seq = self.warmup.len() as u64 + g + 1;
            if j > 0 {
                body.push(',');
            }
            let _ = write!(body, "{{\"seq\":{seq},");
            body.push_str(&self.tails[(g % self.tails.len() as u64) as usize]);
        }
        body.push_str("]}");
        body
    }
}

/// Latency percentiles [ms].
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct Latency {
    /// Median.
    pub p50: f64,
    /// 90th percentile.
    pub p90: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Slowest.
    pub max: f64,
}

impl Latency {
    /// Nearest-rank percentiles of `micros` (sorted in place).
    pub fn of(micros: &mut [u32]) -> Latency {
        micros.sort_unstable();
        let at = |p: f64| -> f64 {
            if micros.is_empty() {
                return 0.0;
            }
            let rank = ((p * micros.len() as f64).ceil() as usize).clamp(1, micros.len());
            f64::from(micros[rank - 1]) / 1000.0
        };
        Latency {
            p50: at(0.50),
            p90: at(0.90),
            p99: at(0.99),
            max: at(1.0),
        }
    }
}

/// What the map pollers saw.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PollReport {
    /// Dashboards.
    pub pollers: usize,
    /// Target polls per second per session per dashboard.
    pub hz: f64,
    /// Polls answered 200 (a new map).
    pub fresh: u64,
    /// Polls answered 304.
    pub not_modified: u64,
    /// Failed polls.
    pub errors: u64,
    /// Achieved polls per second.
    pub per_s: f64,
    /// Poll latency.
    pub latency_ms: Latency,
}

/// One measured phase.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PhaseReport {
    /// e.g. `ingest`, `echo`, `ingest @ 3000/s`.
    pub name: String,
    /// Route family.
    pub mode: Mode,
    /// Open-loop target rate [requests/s]; `None` for closed loop.
    pub target_rate: Option<f64>,
    /// Measured wall time [s].
    pub seconds: f64,
    /// Successful requests.
    pub requests: u64,
    /// Failed requests.
    pub errors: u64,
    /// The first failure, for diagnosis.
    pub first_error: Option<String>,
    /// Successful requests per second.
    pub requests_per_s: f64,
    /// Steps per second in successful requests.
    pub steps_per_s: f64,
    /// Request latency (open loop: from the scheduled send time).
    pub latency_ms: Latency,
    /// Map polling, when dashboards were simulated.
    pub polls: Option<PollReport>,
    /// CPU time this process used during the phase [s] (Linux; client and, when self-hosted,
    /// server together). Unlike wall-clock throughput it does not depend on what else the
    /// machine runs, so comparing phases by it survives a noisy machine.
    pub cpu_seconds: Option<f64>,
    /// `cpu_seconds` per successful request (polls included) [µs].
    pub cpu_us_per_request: Option<f64>,
    /// Ingest only: steps the server reports applied over all sessions, and whether that is
    /// exactly what was sent (warm-up plus timed), so the numbers are known to be real work.
    pub server_steps: Option<u64>,
    /// Ingest only: see `server_steps`.
    pub verified: Option<bool>,
    /// Ingest only: mean confirmed landmarks per session at the end.
    pub landmarks_mean: Option<f64>,
}

/// A check of one of the targets.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TargetCheck {
    /// What is compared.
    pub what: String,
    /// The measured value, in `unit`.
    pub measured: f64,
    /// The goal, in `unit`.
    pub goal: f64,
    /// `%` or `ms`.
    pub unit: &'static str,
    /// The goal is a floor (`≥`), not a ceiling (`<`).
    pub at_least: bool,
    /// Whether it is met.
    pub met: bool,
}

/// Everything a load run measured.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LoadReport {
    /// The server's base URL.
    pub url: String,
    /// Whether this process hosted it.
    pub self_hosted: bool,
    /// CPU cores this process may use (client and a self-hosted server share them).
    pub cores: usize,
    /// Concurrent sessions.
    pub sessions: usize,
    /// Landmarks per session.
    pub landmarks: usize,
    /// Mean sightings per step of the workload.
    pub sightings_per_step: f64,
    /// Steps per request.
    pub steps_per_batch: usize,
    /// The phases, in the order run.
    pub phases: Vec<PhaseReport>,
    /// Suite only: the targets.
    pub targets: Vec<TargetCheck>,
    /// With `--rss-every`: resident memory over the run.
    pub memory: Option<MemoryReport>,
}

/// Resident memory sampled over a run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MemoryReport {
    /// The process sampled.
    pub pid: u32,
    /// `(seconds since the first sample, resident MiB)`.
    pub samples: Vec<(f64, f64)>,
    /// First sample [MiB].
    pub start_mib: f64,
    /// Last sample [MiB].
    pub end_mib: f64,
    /// Largest sample [MiB].
    pub max_mib: f64,
}

/// Resident set size of `pid` [bytes], from `/proc/PID/statm` (pages × page size).
fn rss_bytes(pid: u32) -> Option<u64> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/statm")).ok()?;
    let pages: u64 = text.split_whitespace().nth(1)?.parse().ok()?;
    // 4 KiB pages: the Linux default on x86-64 and aarch64.
    Some(pages * 4096)
}

fn mib(bytes: u64) -> f64 {
    bytes as f64 / (1024.0 * 1024.0)
}

/// Samples `pid` every `every` until `stop` is set.
async fn sample_rss(pid: u32, every: Duration, mut stop: watch::Receiver<bool>) -> Vec<(f64, f64)> {
    let t0 = Instant::now();
    let mut out = Vec::new();
    loop {
        if let Some(b) = rss_bytes(pid) {
            out.push((t0.elapsed().as_secs_f64(), mib(b)));
        }
        tokio::select! {
            _ = tokio::time::sleep(every) => {}
            _ = stop.wait_for(|s| *s) => break,
        }
    }
    if let Some(b) = rss_bytes(pid) {
        out.push((t0.elapsed().as_secs_f64(), mib(b)));
    }
    out
}

impl MemoryReport {
    fn new(pid: u32, samples: Vec<(f64, f64)>) -> Option<Self> {
        let start_mib = samples.first()?.1;
        let end_mib = samples.last()?.1;
        let max_mib = samples.iter().map(|s| s.1).fold(f64::MIN, f64::max);
        Some(Self {
            pid,
            samples,
            start_mib,
            end_mib,
            max_mib,
        })
    }
}

/// What one request-issuing task measured.
#[derive(Debug, Default)]
struct Tally {
    /// Per successful request [µs].
    micros: Vec<u32>,
    /// Failed requests.
    errors: u64,
    /// The first failure.
    first_error: Option<String>,
}

impl Tally {
    fn fail(&mut self, e: impl ToString) {
        self.errors += 1;
        self.first_error.get_or_insert_with(|| e.to_string());
    }

    fn merge(&mut self, other: Tally) {
        self.micros.extend(other.micros);
        self.errors += other.errors;
        if self.first_error.is_none() {
            self.first_error = other.first_error;
        }
    }
}

fn micros(d: Duration) -> u32 {
    u32::try_from(d.as_micros()).unwrap_or(u32::MAX)
}

/// One phase to run.
#[derive(Debug, Clone)]
struct Phase {
    /// Route family.
    mode: Mode,
    /// Open-loop total rate.
    rate: Option<f64>,
    /// Dashboards.
    pollers: usize,
}

impl Phase {
    fn name(&self, hz: f64) -> String {
        let mut name = match self.mode {
            Mode::Echo => "echo".to_string(),
            Mode::Stack => "stack (404, no session)".to_string(),
            _ => "ingest".to_string(),
        };
        if let Some(r) = self.rate {
            let _ = write!(name, " @ {r:.0}/s");
        }
        if self.pollers > 0 {
            let _ = write!(name, " + {}×{hz} Hz polls", self.pollers);
        }
        name
    }
}

/// The workload (simulated off the async workers) and the HTTP client every phase shares.
async fn prepare(options: &LoadOptions) -> Result<(Arc<Workload>, reqwest::Client), LoadError> {
    let landmarks = options.landmarks;
    let workload = Arc::new(
        tokio::task::spawn_blocking(move || Workload::new(landmarks))
            .await
            .map_err(|e| std::io::Error::other(e.to_string()))??,
    );
    // Large pools: every session keeps its connection, as a robot would.
    let http = reqwest::Client::builder()
        .pool_max_idle_per_host(options.sessions + 16)
        .timeout(Duration::from_secs(30))
        .build()
        .map_err(ClientError::from)?;
    Ok((workload, http))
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
            };
            let half = run_phase(&client, &workload, options, &half).await?;
            let ratio = median(&mut ratios);
            let cpu_ratio = (!cpu_ratios.is_empty()).then(|| median(&mut cpu_ratios));
            report.targets = targets(options, ratio, cpu_ratio, &ingest, &half, &polled);
            report.phases.push(polled);
            report.phases.push(half);
        }
        Mode::Durability => return invalid("durability runs its own servers: use durability()"),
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

/// Creates the phase's sessions (ingest) and warms them up, runs the request tasks and the
/// pollers until the duration or the request budget is spent, then verifies and cleans up.
async fn run_phase(
    client: &SlamClient,
    workload: &Arc<Workload>,
    options: &LoadOptions,
    phase: &Phase,
) -> Result<PhaseReport, LoadError> {
    let ingest = phase.mode == Mode::Ingest;
    let ids = if ingest {
        open_sessions(client, workload, options.sessions).await?
    } else {
        // Nil UUIDs: never a live session's id, so the stack phase always ends in a 404.
        vec![uuid::Uuid::nil().to_string(); options.sessions]
    };

    let (stop_polls, polls_stopped) = watch::channel(false);
    let mut pollers = JoinSet::new();
    let poll_client = SlamClient::new(client.base_url());
    for p in 0..phase.pollers {
        for (i, id) in ids.iter().enumerate() {
            // Spread the polls over the period instead of firing them all at once.
            let phase_offset = (p * ids.len() + i) as f64 / (phase.pollers * ids.len()) as f64;
            pollers.spawn(poll(
                poll_client.clone(),
                format!("/v1/sessions/{id}/map"),
                options.poll_hz,
                phase_offset,
                polls_stopped.clone(),
            ));
        }
    }

    let budget = Arc::new(AtomicU64::new(options.requests.unwrap_or(u64::MAX)));
    let cpu_before = process_cpu_seconds();
    let start = Instant::now();
    let deadline = start + options.duration;
    let mut workers = JoinSet::new();
    for (i, id) in ids.iter().enumerate() {
        let (path, expect) = match phase.mode {
            Mode::Echo => (format!("/bench/echo/{id}"), StatusCode::OK),
            Mode::Stack => (format!("/v1/sessions/{id}/steps"), StatusCode::NOT_FOUND),
            _ => (format!("/v1/sessions/{id}/steps"), StatusCode::OK),
        };
        // Open loop: each session's share of the rate, sessions staggered over one interval.
        let schedule = phase.rate.map(|r| {
            let interval = Duration::from_secs_f64(options.sessions as f64 / r);
            (
                start + interval.mul_f64(i as f64 / options.sessions as f64),
                interval,
            )
        });
        workers.spawn(post_loop(Poster {
            client: client.clone(),
            path,
            expect,
            workload: workload.clone(),
            per_batch: options.steps_per_batch,
            deadline,
            schedule,
            budget: budget.clone(),
        }));
    }
    let mut tally = Tally::default();
    while let Some(done) = workers.join_next().await {
        tally.merge(done.map_err(|e| std::io::Error::other(e.to_string()))?);
    }
    let seconds = start.elapsed().as_secs_f64();
    let cpu_seconds = process_cpu_seconds()
        .zip(cpu_before)
        .map(|(after, before)| after - before);
    stop_polls.send_replace(true);
    let mut polls = Tally::default();
    let (mut fresh, mut not_modified) = (0, 0);
    while let Some(done) = pollers.join_next().await {
        let (t, f, n) = done.map_err(|e| std::io::Error::other(e.to_string()))?;
        polls.merge(t);
        fresh += f;
        not_modified += n;
    }

    let ok = tally.micros.len() as u64;
    let mut report = PhaseReport {
        name: phase.name(options.poll_hz),
        mode: phase.mode,
        target_rate: phase.rate,
        seconds,
        requests: ok,
        errors: tally.errors,
        first_error: tally.first_error.take(),
        requests_per_s: ok as f64 / seconds,
        steps_per_s: (ok * options.steps_per_batch as u64) as f64 / seconds,
        latency_ms: Latency::of(&mut tally.micros),
        polls: (phase.pollers > 0).then(|| PollReport {
            pollers: phase.pollers,
            hz: options.poll_hz,
            fresh,
            not_modified,
            errors: polls.errors,
            per_s: (fresh + not_modified) as f64 / seconds,
            latency_ms: Latency::of(&mut polls.micros),
        }),
        cpu_seconds,
        cpu_us_per_request: cpu_seconds
            .map(|c| 1e6 * c / (ok + fresh + not_modified).max(1) as f64),
        server_steps: None,
        verified: None,
        landmarks_mean: None,
    };
    if ingest {
        // Every failed request may or may not have been applied (a timeout after the
        // server took it), so only an error-free phase can be checked exactly.
        let mut applied = 0;
        let mut landmarks = 0;
        for id in &ids {
            let stats = client.get_stats(id).await?;
            applied += stats.steps_applied;
            landmarks += stats.landmarks;
        }
        let expected =
            workload.warmup.len() as u64 * ids.len() as u64 + ok * options.steps_per_batch as u64;
        report.server_steps = Some(applied);
        report.verified = Some(tally.errors == 0 && applied == expected);
        report.landmarks_mean = Some(landmarks as f64 / ids.len() as f64);
        for id in &ids {
            client.delete_session(id).await?;
        }
    }
    Ok(report)
}

/// User plus system CPU time of this process so far [s], from `/proc/self/stat` (fields 14
/// and 15, in USER_HZ = 100 ticks per second on every Linux ABI); `None` elsewhere.
fn process_cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // The command name (field 2) may contain spaces; fields after it are space-separated.
    let rest = &stat[stat.rfind(')')? + 2..];
    let mut fields = rest.split_whitespace().skip(11);
    let utime: u64 = fields.next()?.parse().ok()?;
    let stime: u64 = fields.next()?.parse().ok()?;
    Some((utime + stime) as f64 / 100.0)
}

/// Creates `n` sessions for the workload and posts each its warm-up lap.
async fn open_sessions(
    client: &SlamClient,
    workload: &Arc<Workload>,
    n: usize,
) -> Result<Vec<String>, LoadError> {
    let mut tasks = JoinSet::new();
    for _ in 0..n {
        let (client, workload) = (client.clone(), workload.clone());
        tasks.spawn(async move {
            let id = client.create_session(&workload.config).await?.id;
            client.post_steps(&id, &workload.warmup).await?;
            Ok::<_, LoadError>(id)
        });
    }
    let mut ids = Vec::with_capacity(n);
    while let Some(done) = tasks.join_next().await {
        ids.push(done.map_err(|e| std::io::Error::other(e.to_string()))??);
    }
    Ok(ids)
}

/// What one session's request task needs.
struct Poster {
    /// Pooled connections.
    client: SlamClient,
    /// The route.
    path: String,
    /// The status a request should get (404 for the stack phase).
    expect: StatusCode,
    /// The bodies.
    workload: Arc<Workload>,
    /// Steps per request.
    per_batch: usize,
    /// No request is sent at or after it.
    deadline: Instant,
    /// Open loop: first send and interval.
    schedule: Option<(Instant, Duration)>,
    /// Requests left for the whole phase.
    budget: Arc<AtomicU64>,
}

/// One session's requests, one at a time: back to back (closed loop), or at the times of
/// `schedule` (first send, interval).
async fn post_loop(p: Poster) -> Tally {
    let Poster {
        client,
        path,
        expect,
        workload,
        per_batch,
        deadline,
        schedule,
        budget,
    } = p;
    let mut tally = Tally::default();
    let mut next = schedule.map(|s| s.0);
    let mut k = 0u64;
    loop {
        let due = match (next, schedule) {
            (Some(t), Some((_, interval))) => {
                next = Some(t + interval);
                t
            }
            _ => Instant::now(),
        };
        if due >= deadline || Instant::now() >= deadline {
            break;
        }
        let take = budget.fetch_update(Ordering::Relaxed, Ordering::Relaxed, |b| b.checked_sub(1));
        if take.is_err() {
            break;
        }
        // Behind schedule (the previous request overran its slot): charge the wait from the
        // scheduled time, as the server caused it. Ahead: charge from the actual send, since
        // the timer's own lateness (tokio's wheel ticks in milliseconds) is the client's.
        let behind = Instant::now() >= due;
        tokio::time::sleep_until(due).await;
        let since = if behind { due } else { Instant::now() };
        let body = workload.body(k, per_batch);
        k += 1;
        let sent = client
            .request(Method::POST, &path)
            .header(header::CONTENT_TYPE, "application/json")
            .body(body)
            .send()
            .await;
        match sent {
            Ok(res) if res.status() == expect => match res.bytes().await {
                Ok(_) => tally.micros.push(micros(since.elapsed())),
                Err(e) => tally.fail(e),
            },
            Ok(res) => tally.fail(problem(res).await),
            Err(e) => tally.fail(e),
        }
    }
    tally
}

/// One dashboard's polling of one map at `hz` with `If-None-Match`, starting `offset` of a
/// period late, until `stop`. Returns latencies and the counts of 200s and 304s.
async fn poll(
    client: SlamClient,
    path: String,
    hz: f64,
    offset: f64,
    mut stop: watch::Receiver<bool>,
) -> (Tally, u64, u64) {
    let period = Duration::from_secs_f64(1.0 / hz);
    let mut ticker = tokio::time::interval_at(Instant::now() + period.mul_f64(offset), period);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let (mut tally, mut fresh, mut not_modified) = (Tally::default(), 0, 0);
    let mut etag: Option<String> = None;
    loop {
        tokio::select! {
            _ = stop.changed() => break,
            _ = ticker.tick() => {},
        }
        let t0 = Instant::now();
        let mut rb = client.request(Method::GET, &path);
        if let Some(t) = &etag {
            rb = rb.header(header::IF_NONE_MATCH, t);
        }
        match rb.send().await {
            Ok(res) if res.status() == StatusCode::NOT_MODIFIED => {
                not_modified += 1;
                tally.micros.push(micros(t0.elapsed()));
            }
            Ok(res) if res.status() == StatusCode::OK => {
                etag = res
                    .headers()
                    .get(header::ETAG)
                    .and_then(|v| v.to_str().ok())
                    .map(str::to_string);
                match res.bytes().await {
                    Ok(_) => {
                        fresh += 1;
                        tally.micros.push(micros(t0.elapsed()));
                    }
                    Err(e) => tally.fail(e),
                }
            }
            Ok(res) => tally.fail(problem(res).await),
            Err(e) => tally.fail(e),
        }
    }
    (tally, fresh, not_modified)
}

impl LoadReport {
    /// An empty report of a run against `url`.
    fn new(url: String, self_hosted: bool, options: &LoadOptions, workload: &Workload) -> Self {
        LoadReport {
            url,
            self_hosted,
            cores: std::thread::available_parallelism().map_or(1, |n| n.get()),
            sessions: options.sessions,
            landmarks: workload.landmarks,
            sightings_per_step: workload.sightings_per_step,
            steps_per_batch: options.steps_per_batch,
            phases: Vec::new(),
            targets: Vec::new(),
            memory: None,
        }
    }

    /// The report as a plain-text table.
    pub fn table(&self) -> String {
        let mut out = String::new();
        let server = if self.self_hosted {
            "self-hosted, same process"
        } else {
            "external"
        };
        let _ = writeln!(
            out,
            "slamd load · {} sessions × {} landmarks · {:.1} sightings/step · {} step(s)/request · {} ({server}) · {} core(s)",
            self.sessions, self.landmarks, self.sightings_per_step, self.steps_per_batch, self.url, self.cores
        );
        let _ = writeln!(
            out,
            "{:<34} {:>6} {:>9} {:>6} {:>9} {:>9} {:>7} {:>7} {:>7} {:>7}",
            "phase",
            "secs",
            "requests",
            "errors",
            "req/s",
            "steps/s",
            "p50 ms",
            "p90 ms",
            "p99 ms",
            "max ms"
        );
        for p in &self.phases {
            let l = p.latency_ms;
            let _ = writeln!(
                out,
                "{:<34} {:>6.1} {:>9} {:>6} {:>9.0} {:>9.0} {:>7.2} {:>7.2} {:>7.2} {:>7.2}",
                p.name,
                p.seconds,
                p.requests,
                p.errors,
                p.requests_per_s,
                p.steps_per_s,
                l.p50,
                l.p90,
                l.p99,
                l.max
            );
            if let Some(q) = &p.polls {
                let l = q.latency_ms;
                let _ = writeln!(
                    out,
                    "{:<34} {:>6} {:>9} {:>6} {:>9.0} {:>9} {:>7.2} {:>7.2} {:>7.2} {:>7.2}",
                    format!("  map polls ({} fresh, {} 304)", q.fresh, q.not_modified),
                    "",
                    q.fresh + q.not_modified,
                    q.errors,
                    q.per_s,
                    "",
                    l.p50,
                    l.p90,
                    l.p99,
                    l.max
                );
            }
            if let (Some(cpu), Some(per)) = (p.cpu_seconds, p.cpu_us_per_request) {
                let who = if self.self_hosted {
                    "client + server"
                } else {
                    "client only"
                };
                let _ = writeln!(
                    out,
                    "  cpu {cpu:.1} s of {:.1} s × {} cores, {per:.0} µs per request ({who})",
                    p.seconds, self.cores
                );
            }
            if let (Some(applied), Some(ok)) = (p.server_steps, p.verified) {
                let _ = writeln!(
                    out,
                    "  server applied {applied} steps ({}), {:.1} landmarks per session",
                    if ok {
                        "all sent, verified"
                    } else {
                        "NOT what was sent"
                    },
                    p.landmarks_mean.unwrap_or_default()
                );
            }
            if let Some(e) = &p.first_error {
                let _ = writeln!(out, "  first error: {e}");
            }
        }
        if !self.targets.is_empty() {
            let _ = writeln!(
                out,
                "\n{:<58} {:>10} {:>9} {:>5}",
                "target", "measured", "goal", "met"
            );
            for t in &self.targets {
                let op = if t.at_least { "≥" } else { "<" };
                let _ = writeln!(
                    out,
                    "{:<58} {:>8.1} {:<2} {op} {:>4} {:<2} {:>5}",
                    t.what,
                    t.measured,
                    t.unit,
                    t.goal,
                    t.unit,
                    if t.met { "yes" } else { "NO" }
                );
            }
        }
        if let Some(m) = &self.memory {
            let _ = writeln!(
                out,
                "memory (pid {}): start {:.1} MiB, end {:.1} MiB, max {:.1} MiB over {} samples",
                m.pid,
                m.start_mib,
                m.end_mib,
                m.max_mib,
                m.samples.len()
            );
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
