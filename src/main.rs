//! `slamd`: parse the command line, initialise logging, hand over to the library.

use std::num::NonZeroU32;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use clap::{Parser, Subcommand};
use slamd::http::auth::{RateLimit, Tokens};
use slamd::server::{bind, serve, shutdown_signal, ConnectionPolicy, ServerConfig, Storage};
use slamd::sessions::{Durability, Limits, StoreConfig};

#[derive(Parser)]
#[command(name = "slamd", version, about = "A networked EKF-SLAM service")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Serve REST API v1.
    Serve(ServeArgs),
    /// Print the OpenAPI document (regenerate with `slamd openapi > api/openapi.yaml`).
    Openapi,
    /// Run the server with simulated robots posting to it (open the printed URL).
    Demo(slamd::demo::DemoArgs),
    /// Drive many sessions over HTTP and report throughput and latency.
    Load(slamd::load::LoadArgs),
    /// Replay a recorded dataset through the API and score it against ground truth.
    Replay {
        #[command(subcommand)]
        command: slamd::replay::cli::ReplayCommand,
    },
}

#[derive(clap::Args)]
struct ServeArgs {
    /// Address to listen on.
    #[arg(long, env = "SLAMD_ADDR", default_value = "127.0.0.1:8080")]
    addr: String,
    /// Directory of the durable session store (`journal/`, the input log; `slamd.db`, SQLite);
    /// created if missing.
    #[arg(long, env = "SLAMD_DATA_DIR", default_value = "./data")]
    data_dir: PathBuf,
    /// Keep sessions in memory only (a restart loses them); ignores --data-dir.
    #[arg(long, env = "SLAMD_NO_PERSIST")]
    no_persist: bool,
    /// `fsync`: every acknowledged batch survives power loss. `os`: it survives a crash of
    /// the process (the OS writes it out later); faster.
    #[arg(long, env = "SLAMD_DURABILITY", default_value = "fsync")]
    durability: Durability,
    /// Checkpoint each session every N batches, so a restart replays at most about N.
    #[arg(long, env = "SLAMD_SNAPSHOT_EVERY", default_value_t = slamd::sessions::store::DEFAULT_SNAPSHOT_EVERY,
          value_parser = clap::value_parser!(u64).range(1..))]
    snapshot_every: u64,
    /// Log records (batches of all sessions) past a quiet session's oldest needed batch before
    /// it is made to checkpoint: bounds the log when sessions stop posting.
    #[arg(long, env = "SLAMD_LOG_SPAN", default_value_t = slamd::sessions::store::DEFAULT_LOG_SPAN,
          value_parser = clap::value_parser!(u64).range(1..))]
    log_span: u64,
    /// Largest request body in bytes.
    #[arg(long, env = "SLAMD_MAX_BODY_BYTES", default_value_t = 16 * 1024 * 1024)]
    max_body_bytes: usize,
    /// Most steps in one batch.
    #[arg(long, env = "SLAMD_MAX_STEPS_PER_BATCH", default_value_t = 5000)]
    max_steps_per_batch: usize,
    /// Most sightings in one step.
    #[arg(long, env = "SLAMD_MAX_SIGHTINGS_PER_STEP", default_value_t = 2000)]
    max_sightings_per_step: usize,
    /// Most live sessions.
    #[arg(long, env = "SLAMD_MAX_SESSIONS", default_value_t = 1024)]
    max_sessions: usize,
    /// Largest `max_landmarks` a session may ask for.
    #[arg(long, env = "SLAMD_MAX_LANDMARKS", default_value_t = 10_000)]
    max_landmarks: usize,
    /// Poses kept per session trajectory.
    #[arg(long, env = "SLAMD_TRAJECTORY_CAPACITY", default_value_t = 100_000)]
    trajectory_capacity: usize,
    /// Seconds a request may take until its response starts (408); a batch that got its
    /// turn in its session's queue within them is answered when it is done.
    #[arg(long, env = "SLAMD_REQUEST_TIMEOUT", default_value_t = 30.0)]
    request_timeout: f64,
    /// Seconds a request's headers may take to arrive (from the connection's accept, or from
    /// its first byte after an idle pause) before the connection is closed.
    #[arg(long, env = "SLAMD_HEADER_TIMEOUT", default_value_t = 10.0)]
    header_timeout: f64,
    /// Seconds a connection may stay open with no request in flight (keep-alive), or with a
    /// response the client does not read, before it is closed. Event streams send a comment
    /// every 15 s: keep it above that.
    #[arg(long, env = "SLAMD_IDLE_TIMEOUT", default_value_t = 60.0)]
    idle_timeout: f64,
    /// Most connections open at once; further clients wait in the listen backlog. Lowered
    /// to fit the open-files limit (raised to its hard limit at start).
    #[arg(long, env = "SLAMD_MAX_CONNECTIONS", default_value_t = 4096,
          value_parser = clap::value_parser!(u64).range(1..))]
    max_connections: u64,
    /// Seconds in-flight requests get to finish after SIGTERM/Ctrl-C before slamd exits
    /// without them (their batches are in the log and replay at the next start).
    #[arg(long, env = "SLAMD_SHUTDOWN_GRACE", default_value_t = 20.0)]
    shutdown_grace: f64,
    /// Tokens file (JSON; see the README): require a bearer token on every data route. Without
    /// one nothing is checked and only loopback addresses are served.
    #[arg(long, env = "SLAMD_TOKENS")]
    tokens: Option<PathBuf>,
    /// Most live sessions of one owner.
    #[arg(long, env = "SLAMD_MAX_SESSIONS_PER_OWNER", default_value_t = 256)]
    max_sessions_per_owner: usize,
    /// Requests per second per token (anonymous callers: per address); 0 turns it off.
    #[arg(long, env = "SLAMD_RATE_LIMIT", default_value_t = 0)]
    rate_limit: u32,
    /// Requests a token may send at once above its rate (default: one second's worth).
    #[arg(long, env = "SLAMD_RATE_BURST")]
    rate_burst: Option<u32>,
}

impl ServeArgs {
    fn config(&self) -> Result<ServerConfig, String> {
        let secs = |flag: &str, v: f64| {
            Duration::try_from_secs_f64(v).map_err(|e| format!("--{flag}: {e}"))
        };
        let request_timeout = secs("request-timeout", self.request_timeout)?;
        let connections = ConnectionPolicy {
            header_timeout: secs("header-timeout", self.header_timeout)?,
            idle_timeout: secs("idle-timeout", self.idle_timeout)?,
            max_connections: usize::try_from(self.max_connections).unwrap_or(usize::MAX),
            shutdown_grace: secs("shutdown-grace", self.shutdown_grace)?,
        };
        let tokens = match &self.tokens {
            None => None,
            Some(p) => Some(Arc::new(Tokens::load(p).map_err(|e| e.to_string())?)),
        };
        let rate_limit = match NonZeroU32::new(self.rate_limit) {
            None => None,
            Some(per_second) => Some(RateLimit {
                per_second,
                burst: match self.rate_burst {
                    None => per_second,
                    Some(b) => NonZeroU32::new(b).ok_or("--rate-burst must be at least 1")?,
                },
            }),
        };
        Ok(ServerConfig {
            connections,
            tokens,
            rate_limit,
            max_body_bytes: self.max_body_bytes,
            request_timeout,
            storage: if self.no_persist {
                Storage::Memory
            } else {
                Storage::Sqlite(StoreConfig {
                    dir: self.data_dir.clone(),
                    durability: self.durability,
                    snapshot_every: self.snapshot_every,
                    log_span: self.log_span,
                })
            },
            limits: Limits {
                max_sessions: self.max_sessions,
                max_sessions_per_owner: self.max_sessions_per_owner,
                max_steps_per_batch: self.max_steps_per_batch,
                max_sightings_per_step: self.max_sightings_per_step,
                max_landmarks_cap: self.max_landmarks,
                trajectory_capacity: self.trajectory_capacity,
                ..Limits::default()
            },
        })
    }
}

/// File descriptors kept free of connections: the journal, SQLite, the listener, logs.
const RESERVED_FDS: u64 = 64;

/// Raises the open-files soft limit to the hard one and lowers the connection cap to what
/// the limit can hold, so the cap, not `EMFILE`, is what a flood of connections meets.
fn fit_fd_limit(policy: &mut ConnectionPolicy) {
    #[cfg(unix)]
    match slamd::server::raise_fd_limit() {
        Ok(limit) => {
            let fit =
                usize::try_from(limit.saturating_sub(RESERVED_FDS).max(1)).unwrap_or(usize::MAX);
            if policy.max_connections > fit {
                tracing::warn!(
                    limit,
                    max_connections = fit,
                    "the open-files limit is below --max-connections; lowering the cap"
                );
                policy.max_connections = fit;
            }
        }
        Err(e) => tracing::warn!(error = %e, "could not raise the open-files limit"),
    }
    #[cfg(not(unix))]
    let _ = (policy, RESERVED_FDS);
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let runtime = tokio::runtime::Runtime::new()?;
    let result = runtime.block_on(run());
    // A batch still applying on the blocking pool after the shutdown grace does not hold the
    // process: it is in the log, and the next start replays it.
    runtime.shutdown_timeout(Duration::from_millis(100));
    result
}

async fn run() -> Result<(), Box<dyn std::error::Error>> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "slamd=info,tower_http=info".into()),
        )
        .init();
    match Cli::parse().command {
        Command::Serve(args) => {
            let mut config = args.config()?;
            fit_fd_limit(&mut config.connections);
            let listener = bind(&args.addr, config.tokens.is_some()).await?;
            serve(listener, config, shutdown_signal()).await?;
        }
        Command::Openapi => print!("{}", slamd::http::openapi::yaml()),
        Command::Demo(args) => {
            slamd::demo::cli(args).await?;
        }
        Command::Load(args) => {
            slamd::load::cli(args).await?;
        }
        Command::Replay { command } => slamd::replay::cli::run(command).await?,
    }
    Ok(())
}
