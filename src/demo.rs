//! `slamd demo`: the real server plus a few simulated robots that drive and post through the
//! public HTTP API, so a newcomer sees the service work (and the dashboard fill) with one
//! command and no external service.
//!
//! Each robot runs a [`Scenario`] in real time (scaled by `speed`): every
//! [`TICK`] it posts, as one batch, the steps whose stamps have come due. The session is
//! configured with exactly the scenario's models and noise ([`Scenario::filter_config`],
//! translated by [`SessionSpecDto::resolved`]), so what the server estimates is what the library
//! would. When a run ends the robot creates a fresh session for the next seed under the same
//! name and deletes the old one, so the demo loops forever in bounded memory.

use std::future::Future;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use nalgebra::Matrix3;
use tokio::sync::watch;
use tokio::time::{Instant, MissedTickBehavior};

use crate::cli::ServeArgs;
use crate::client::SlamClient;
use crate::http::auth::{clear_token, Role};
use crate::http::dto::{ObservationDto, SessionSpecDto, SessionSummary, StepDto};
use crate::server::{bind, serve, shutdown_signal, BindError, Listeners, ServerConfig};
use crate::sessions::SessionSpec;
use crate::sim::{Run, Scenario, SimStep};
use crate::slam::AssociationMode;

/// How often a robot posts the steps that have come due: often enough to look live on the
/// dashboard, seldom enough that each request carries a real batch at higher speeds.
pub const TICK: Duration = Duration::from_millis(100);

/// Laps of its path a robot drives in one session before starting over with a new seed: two,
/// so every session shows a loop closure.
const LAPS_PER_SESSION: f64 = 2.0;

/// Prefix of every demo session's name, so the demo's sessions are recognisable in listings.
const ROBOT_NAME_PREFIX: &str = "demo-";

/// One kind of simulated robot: the scenario family it drives and the association mode its
/// session runs with (the fleet shows every mode at work).
#[derive(Debug, Clone, Copy)]
struct RobotKind {
    /// Session name suffix.
    kind: &'static str,
    /// The scenario for a seed.
    scenario: fn(u64) -> Scenario,
    /// Association mode of the session.
    mode: AssociationMode,
}

/// The fleet, cycled through when more robots are asked for.
const FLEET: [RobotKind; 4] = [
    RobotKind {
        kind: "loop",
        scenario: Scenario::loop_world,
        mode: AssociationMode::Known,
    },
    RobotKind {
        kind: "clutter",
        scenario: Scenario::loop_with_clutter,
        mode: AssociationMode::Nearest,
    },
    RobotKind {
        kind: "clusters",
        scenario: Scenario::dense_clusters,
        mode: AssociationMode::Jcbb,
    },
    RobotKind {
        kind: "corridor",
        scenario: Scenario::corridor,
        mode: AssociationMode::Jcbb,
    },
];

/// What the demo does (everything but where it listens).
#[derive(Debug, Clone, PartialEq)]
pub struct DemoOptions {
    /// Number of simulated robots (sessions).
    pub robots: usize,
    /// Simulated seconds per wall-clock second (1 is real time).
    pub speed: f64,
    /// Stop after this long; `None` runs until the shutdown future completes.
    pub duration: Option<Duration>,
    /// Interval of the status line.
    pub status_every: Duration,
    /// The server's configuration (the default: in memory, no tokens).
    pub server: ServerConfig,
    /// The token the robots post with (a `write` token of the tokens file), if it has one.
    pub robot_token: Option<String>,
    /// The token the printed dashboard link carries (a `read` token, else the robots').
    pub dashboard_token: Option<String>,
}

impl Default for DemoOptions {
    fn default() -> Self {
        Self {
            robots: 3,
            speed: 1.0,
            duration: None,
            status_every: Duration::from_secs(5),
            server: ServerConfig::default(),
            robot_token: None,
            dashboard_token: None,
        }
    }
}

/// Why the demo cannot run.
#[derive(Debug, thiserror::Error)]
pub enum DemoError {
    /// An option is out of its domain.
    #[error("invalid demo option: {0}")]
    Invalid(String),
    /// The server failed (binding, accepting).
    #[error("server: {0}")]
    Io(#[from] std::io::Error),
}

/// What the demo did, for the caller (and tests) to check.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DemoSummary {
    /// Where the server listened.
    pub addr: SocketAddr,
    /// Sessions the robots created.
    pub sessions_created: u64,
    /// Batches the server accepted.
    pub batches: u64,
    /// Steps in those batches.
    pub steps: u64,
    /// Calls that failed (logged as they happened).
    pub errors: u64,
}

/// Counters the robots share.
#[derive(Debug, Default)]
struct Tally {
    /// Sessions created.
    sessions: AtomicU64,
    /// Batches accepted.
    batches: AtomicU64,
    /// Steps accepted.
    steps: AtomicU64,
    /// Failed calls.
    errors: AtomicU64,
}

/// The command line of `slamd demo`: the demo's own options and every serving option of
/// `slamd serve` (`--addr`, `--tokens`, `--config`, …; sessions stay in memory unless
/// `--data-dir` is given).
#[derive(Debug, Clone, clap::Args)]
pub struct DemoArgs {
    /// The serving options, as for `slamd serve`.
    #[command(flatten)]
    pub serve: ServeArgs,
    /// Number of simulated robots.
    #[arg(long, default_value_t = 3)]
    pub robots: usize,
    /// Simulated seconds per second (1 is real time).
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
    /// Exit cleanly after this many seconds (default: run until Ctrl-C).
    #[arg(long, value_name = "SECS")]
    pub duration: Option<f64>,
    /// Seconds between status lines.
    #[arg(long, value_name = "SECS", default_value_t = 5.0)]
    pub status_every: f64,
}

/// A positive, finite number of seconds as a duration.
fn seconds(what: &str, s: f64) -> Result<Duration, DemoError> {
    if !(s.is_finite() && s > 0.0) {
        return Err(DemoError::Invalid(format!(
            "{what} must be a positive number of seconds (got {s})"
        )));
    }
    Duration::try_from_secs_f64(s).map_err(|e| DemoError::Invalid(format!("{what}: {e}")))
}

impl DemoArgs {
    /// The options these arguments describe.
    pub fn options(&self) -> Result<DemoOptions, DemoError> {
        let server = self.serve.server_config(None).map_err(DemoError::Invalid)?;
        let (robot_token, dashboard_token) = match &self.serve.tokens {
            None => (None, None),
            Some(path) => {
                let text = std::fs::read_to_string(path)
                    .map_err(|e| DemoError::Invalid(format!("--tokens {}: {e}", path.display())))?;
                let robot = clear_token(&text, Role::Write).ok_or_else(|| {
                    DemoError::Invalid(format!(
                        "--tokens {}: the demo's robots post with the file's first `write` token, \
                         and it has none given in clear",
                        path.display()
                    ))
                })?;
                let dashboard = clear_token(&text, Role::Read).unwrap_or_else(|| robot.clone());
                (Some(robot), Some(dashboard))
            }
        };
        Ok(DemoOptions {
            server,
            robot_token,
            dashboard_token,
            robots: self.robots,
            speed: self.speed,
            duration: self
                .duration
                .map(|d| seconds("--duration", d))
                .transpose()?,
            status_every: seconds("--status-every", self.status_every)?,
        })
    }
}

/// `slamd demo`: binds `--addr`, runs until Ctrl-C / SIGTERM or `--duration`.
pub async fn cli(args: DemoArgs) -> Result<DemoSummary, DemoError> {
    let mut options = args.options()?;
    crate::cli::fit_fd_limit(&mut options.server.connections);
    let authenticated = options.server.tokens.is_some();
    let bind_one = |addr: String| async move {
        bind(&addr, authenticated).await.map_err(|e| match e {
            BindError::Io(e) => DemoError::Io(e),
            refused => DemoError::Invalid(refused.to_string()),
        })
    };
    let api = bind_one(args.serve.addr.clone()).await?;
    let foxglove = match args.serve.foxglove_addr.clone() {
        Some(addr) => Some(bind_one(addr).await?),
        None => None,
    };
    run(Listeners { api, foxglove }, options, shutdown_signal()).await
}

/// Serves the API on `listener` with `options.robots` simulated robots posting to it, until
/// `shutdown` completes or `options.duration` passes; then stops the robots, shuts the server
/// down gracefully and returns what was done.
pub async fn run(
    listeners: impl Into<Listeners>,
    options: DemoOptions,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<DemoSummary, DemoError> {
    if options.robots == 0 {
        return Err(DemoError::Invalid("--robots must be at least 1".into()));
    }
    if !(options.speed.is_finite() && options.speed > 0.0) {
        return Err(DemoError::Invalid(format!(
            "--speed must be positive (got {})",
            options.speed
        )));
    }
    let listeners = listeners.into();
    let addr = listeners.api.local_addr()?;
    let (stop_server, server_stopped) = watch::channel(false);
    let server = tokio::spawn(serve(listeners, options.server.clone(), async move {
        stopped(server_stopped).await
    }));

    let client = announce_and_connect(addr, &options)?;
    let tally = Arc::new(Tally::default());
    let (stop_robots, robots_stopped) = watch::channel(false);
    let mut tasks = tokio::task::JoinSet::new();
    for i in 0..options.robots {
        tasks.spawn(robot(
            i,
            client.clone(),
            options.speed,
            tally.clone(),
            robots_stopped.clone(),
        ));
    }
    tasks.spawn(status(
        client.clone(),
        options.status_every,
        tally.clone(),
        robots_stopped,
    ));

    let limit = async {
        match options.duration {
            Some(d) => tokio::time::sleep(d).await,
            None => std::future::pending().await,
        }
    };
    tokio::select! {
        _ = shutdown => {},
        _ = limit => {},
    }
    stop_robots.send_replace(true);
    while tasks.join_next().await.is_some() {}
    stop_server.send_replace(true);
    server
        .await
        .map_err(|e| std::io::Error::other(e.to_string()))??;

    let summary = DemoSummary {
        addr,
        sessions_created: tally.sessions.load(Ordering::Relaxed),
        batches: tally.batches.load(Ordering::Relaxed),
        steps: tally.steps.load(Ordering::Relaxed),
        errors: tally.errors.load(Ordering::Relaxed),
    };
    println!(
        "slamd demo: stopped after {} steps in {} batches over {} session(s), {} error(s)",
        summary.steps, summary.batches, summary.sessions_created, summary.errors
    );
    Ok(summary)
}

/// Prints where the dashboard is and returns the client the robots post with: over loopback,
/// whatever address the server listens on, with the robots' token if there is one.
fn announce_and_connect(addr: SocketAddr, options: &DemoOptions) -> Result<SlamClient, DemoError> {
    let scheme = if options.server.tls.is_some() {
        "https"
    } else {
        "http"
    };
    // The robots post over loopback, whatever address the server listens on; a browser opens
    // a wildcard address as localhost.
    let local = crate::server::loopback_for(addr);
    let base = if addr.ip().is_unspecified() {
        format!("{scheme}://localhost:{}", addr.port())
    } else {
        format!("{scheme}://{addr}")
    };
    match &options.dashboard_token {
        None => println!("slamd demo: dashboard at {base}/ (API at {base}/v1/sessions)"),
        Some(t) => println!(
            "slamd demo: dashboard at {base}/#token={t} (API at {base}/v1/sessions, bearer tokens required)"
        ),
    }
    println!(
        "{} simulated robot(s) at {}x real time; Ctrl-C to stop",
        options.robots, options.speed
    );

    let http = match &options.server.tls {
        None => reqwest::Client::new(),
        Some(identity) => reqwest::Client::builder()
            .use_preconfigured_tls(identity.pinned_client_config())
            .build()
            .map_err(std::io::Error::other)?,
    };
    let client = SlamClient::with_client(http, format!("{scheme}://{local}"));
    let client = match &options.robot_token {
        None => client,
        Some(t) => client.with_token(t.clone()),
    };
    Ok(client)
}

/// Completes once `rx` reads `true` (or its sender is gone).
async fn stopped(mut rx: watch::Receiver<bool>) {
    let _ = rx.wait_for(|s| *s).await;
}

/// The session name of robot `i`: `demo-loop`, `demo-clutter`, …, then `demo-loop-2`, ….
pub fn robot_name(i: usize) -> String {
    let kind = FLEET[i % FLEET.len()].kind;
    match i / FLEET.len() {
        0 => format!("{ROBOT_NAME_PREFIX}{kind}"),
        round => format!("{ROBOT_NAME_PREFIX}{kind}-{}", round + 1),
    }
}

/// The wire form of a simulated step: its control and sightings, named by their true
/// landmark when `known` (a known-mode session needs names; the others must associate).
pub fn step_dto(step: &SimStep, seq: Option<u64>, known: bool) -> StepDto {
    StepDto {
        seq,
        stamp: Some(step.stamp),
        control: Some((&step.control).into()),
        observations: step
            .observations(known, false)
            .into_iter()
            .map(ObservationDto::from)
            .collect(),
    }
}

/// The session a run should be posted to: its scenario's exact models and noise, started at
/// the run's true start (so zero initial covariance is right).
pub fn session_config(name: &str, run: &Run, mode: AssociationMode) -> SessionSpecDto {
    SessionSpecDto::resolved(&SessionSpec {
        name: Some(name.to_string()),
        filter: run.config.filter_config(mode),
        robot: run.config.robot_model(),
        initial_pose: run.initial,
        initial_covariance: Matrix3::zeros(),
    })
}

/// One robot: for seed after seed, simulate a run, open a session for it and post its steps
/// as they come due; ends when `stop` turns true.
async fn robot(
    index: usize,
    client: SlamClient,
    speed: f64,
    tally: Arc<Tally>,
    mut stop: watch::Receiver<bool>,
) {
    let kind = FLEET[index % FLEET.len()];
    let name = robot_name(index);
    let mut previous: Option<String> = None;
    for lap in 0u64.. {
        let scenario = Scenario {
            laps: LAPS_PER_SESSION,
            ..(kind.scenario)(1000 * index as u64 + lap)
        };
        // Simulating is CPU work (milliseconds); keep it off the async workers.
        let run = match tokio::task::spawn_blocking(move || scenario.try_run()).await {
            Ok(Ok(run)) => run,
            other => {
                tracing::error!(robot = %name, ?other, "cannot simulate; robot stops");
                tally.errors.fetch_add(1, Ordering::Relaxed);
                return;
            }
        };
        let config = session_config(&name, &run, kind.mode);
        let id = tokio::select! {
            _ = stopped(stop.clone()) => return,
            id = create(&client, &config, &tally) => id,
        };
        // Replace, don't accumulate: the new session exists before the old one goes, so a
        // dashboard never sees the robot missing.
        if let Some(old) = previous.replace(id.clone()) {
            if let Err(e) = client.delete_session(&old).await {
                tracing::warn!(robot = %name, error = %e, "cannot delete the previous session");
                tally.errors.fetch_add(1, Ordering::Relaxed);
            }
        }
        let known = kind.mode == AssociationMode::Known;
        let start = Instant::now();
        let mut ticker = tokio::time::interval(TICK);
        ticker.set_missed_tick_behavior(MissedTickBehavior::Delay);
        let mut posted = 0;
        while posted < run.steps.len() {
            tokio::select! {
                _ = stop.changed() => return,
                _ = ticker.tick() => {},
            }
            let sim_time = start.elapsed().as_secs_f64() * speed;
            let due = run.steps.partition_point(|s| s.stamp <= sim_time);
            if due == posted {
                continue;
            }
            let batch: Vec<StepDto> = (posted..due)
                .map(|i| step_dto(&run.steps[i], Some(i as u64 + 1), known))
                .collect();
            match client.post_steps(&id, &batch).await {
                Ok(_) => {
                    tally.batches.fetch_add(1, Ordering::Relaxed);
                    tally.steps.fetch_add(batch.len() as u64, Ordering::Relaxed);
                    posted = due;
                }
                Err(e) => {
                    // The seq numbers make a retry on the next tick safe.
                    tracing::warn!(robot = %name, error = %e, "posting steps failed");
                    tally.errors.fetch_add(1, Ordering::Relaxed);
                    if e.code() == Some("session_not_found") {
                        break;
                    }
                }
            }
        }
    }
}

/// Creates a session, retrying once a second (the server may be briefly saturated).
async fn create(client: &SlamClient, config: &SessionSpecDto, tally: &Tally) -> String {
    loop {
        match client.create_session(config).await {
            Ok(info) => {
                tally.sessions.fetch_add(1, Ordering::Relaxed);
                return info.id;
            }
            Err(e) => {
                tracing::warn!(error = %e, "creating a session failed; retrying");
                tally.errors.fetch_add(1, Ordering::Relaxed);
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
        }
    }
}

/// Prints a one-line status every `every`, read back from the server's listing.
async fn status(
    client: SlamClient,
    every: Duration,
    tally: Arc<Tally>,
    mut stop: watch::Receiver<bool>,
) {
    let start = Instant::now();
    let mut ticker = tokio::time::interval_at(start + every, every);
    loop {
        tokio::select! {
            _ = stop.changed() => return,
            _ = ticker.tick() => {},
        }
        let sessions = match client.list_sessions().await {
            Ok(list) => list.sessions,
            Err(e) => {
                tracing::warn!(error = %e, "listing sessions failed");
                continue;
            }
        };
        println!("{}", status_line(start.elapsed(), &sessions, &tally.errors));
    }
}

/// `[  15s] demo-loop 150 steps 24 lm │ … │ 0 errors`.
fn status_line(elapsed: Duration, sessions: &[SessionSummary], errors: &AtomicU64) -> String {
    let mut line = format!("[{:>5.0}s]", elapsed.as_secs_f64());
    for s in sessions {
        let name = s.name.as_deref().unwrap_or("?");
        line.push_str(&format!(" {name} {} steps {} lm", s.steps, s.landmarks));
        if s.provisional > 0 {
            line.push_str(&format!(" (+{} prov)", s.provisional));
        }
        line.push_str(" │");
    }
    line.push_str(&format!(" {} errors", errors.load(Ordering::Relaxed)));
    line
}
