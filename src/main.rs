//! `slamd`: parse the command line, initialise logging, hand over to the library.

use std::path::PathBuf;
use std::time::Duration;

use clap::{Parser, Subcommand};
use slamd::server::{serve, shutdown_signal, ServerConfig};
use slamd::sessions::Limits;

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
}

#[derive(clap::Args)]
struct ServeArgs {
    /// Address to listen on.
    #[arg(long, env = "SLAMD_ADDR", default_value = "127.0.0.1:8080")]
    addr: String,
    /// Directory for durable state (accepted; not used yet).
    #[arg(long, env = "SLAMD_DATA_DIR", default_value = "./data")]
    data_dir: PathBuf,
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
}

impl ServeArgs {
    fn config(&self) -> Result<ServerConfig, String> {
        let request_timeout = Duration::try_from_secs_f64(self.request_timeout)
            .map_err(|e| format!("--request-timeout: {e}"))?;
        Ok(ServerConfig {
            max_body_bytes: self.max_body_bytes,
            request_timeout,
            data_dir: self.data_dir.clone(),
            limits: Limits {
                max_sessions: self.max_sessions,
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
            let listener = tokio::net::TcpListener::bind(&args.addr).await?;
            serve(listener, config, shutdown_signal()).await?;
        }
        Command::Openapi => print!("{}", slamd::http::openapi::yaml()),
    }
    Ok(())
}
