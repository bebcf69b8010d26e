//! `slamd`: parse the command line, initialise logging, hand over to the library.

use std::num::NonZeroU32;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use clap::{Parser, Subcommand};
use slamd::http::auth::{RateLimit, Tokens};
use slamd::http::policy::CorsOrigins;
use slamd::server::{bind, serve, shutdown_signal, ServerConfig, Storage};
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
    /// Seconds a request may take until its response starts.
    #[arg(long, env = "SLAMD_REQUEST_TIMEOUT", default_value_t = 30.0)]
    request_timeout: f64,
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
    /// Origin (`https://host[:port]`) of a dashboard served elsewhere that may call the API
    /// from its pages (CORS); repeat for more. Default: none, same-origin pages only.
    #[arg(
        long = "cors-origin",
        env = "SLAMD_CORS_ORIGINS",
        value_delimiter = ','
    )]
    cors_origins: Vec<String>,
}

impl ServeArgs {
    fn config(&self) -> Result<ServerConfig, String> {
        let request_timeout = Duration::try_from_secs_f64(self.request_timeout)
            .map_err(|e| format!("--request-timeout: {e}"))?;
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
            cors_origins: CorsOrigins::parse(&self.cors_origins)?,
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

#[tokio::main]
async fn main() -> Result<(), Box<dyn std::error::Error>> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "slamd=info,tower_http=info".into()),
        )
        .init();
    match Cli::parse().command {
        Command::Serve(args) => {
            let config = args.config()?;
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
