//! What to run: the command line, its validation into [`LoadOptions`], and the errors.

use std::time::Duration;

use serde::Serialize;

use crate::client::ClientError;
use crate::sim::SimError;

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
    /// Ingest on a server hosted here with the live Foxglove endpoint, alternating without
    /// and with one Foxglove subscriber per session, for `--rounds` rounds, with the target
    /// (self-hosted only).
    Foxglove,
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
    /// Durability: also ingest into a self-hosted node on this PostgreSQL database
    /// (`postgres://…`, a scratch one: the tables are created in it), compared with the
    /// embedded store's `fsync`, with the PostgreSQL server's CPU per request.
    #[arg(long, value_name = "URL")]
    pub store: Option<String>,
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
    /// Poll rate per session per dashboard \[Hz\].
    pub poll_hz: f64,
    /// Sample resident memory this often.
    pub rss_every: Option<Duration>,
    /// Whose memory (`None`: this process).
    pub rss_pid: Option<u32>,
    /// Bearer token sent with every request.
    pub token: Option<String>,
    /// Alternations of the compared phases (suite, durability).
    pub rounds: usize,
    /// Durability: a PostgreSQL store to compare too.
    pub store: Option<String>,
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
            store: None,
        }
    }
}

pub(super) fn invalid<T>(msg: impl Into<String>) -> Result<T, LoadError> {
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
        let own_servers = [Mode::Echo, Mode::Suite, Mode::Durability, Mode::Foxglove];
        if !self_hosted && own_servers.contains(&self.mode) {
            return invalid(
                "echo, suite, durability and foxglove need the self-hosted server (drop --url)",
            );
        }
        let no_polls = [Mode::Echo, Mode::Stack, Mode::Durability, Mode::Foxglove];
        if no_polls.contains(&self.mode) && self.pollers > 0 {
            return invalid("--pollers need sessions to poll: use --mode ingest");
        }
        if matches!(self.mode, Mode::Suite | Mode::Durability | Mode::Foxglove)
            && self.rate.is_some()
        {
            return invalid("suite, durability and foxglove pick their own rates; drop --rate");
        }
        if self.store.is_some() && self.mode != Mode::Durability {
            return invalid("--store compares stores: use --mode durability");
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
            store: self.store.clone(),
        })
    }
}
