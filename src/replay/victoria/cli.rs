//! `slamd replay victoria`: arguments, the markdown table, the run.

use std::fs;
use std::path::{Path, PathBuf};

use super::*;
use crate::client::SlamClient;
use crate::http::dto::{AssociationModeDto, SessionSpecDto};
use crate::replay::cli::ReplayError;
use crate::replay::LocalServer;
use crate::server::ServerConfig;

/// Association mode, for the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ModeArg {
    /// Maximum likelihood with mutual exclusion.
    Nearest,
    /// Joint compatibility branch and bound.
    Jcbb,
}

impl From<ModeArg> for AssociationModeDto {
    fn from(m: ModeArg) -> Self {
        match m {
            ModeArg::Nearest => AssociationModeDto::Nearest,
            ModeArg::Jcbb => AssociationModeDto::Jcbb,
        }
    }
}

/// Arguments of `slamd replay victoria`.
#[derive(Debug, Clone, clap::Args)]
pub struct VictoriaArgs {
    /// The dataset folder (inputs.dat, measurements.dat, gps.dat).
    pub dir: PathBuf,
    /// Base URL of a running server; without it an in-process server on 127.0.0.1:0 is used.
    #[arg(long)]
    pub server: Option<String>,
    /// Data association.
    #[arg(long, value_enum, default_value = "nearest")]
    pub mode: ModeArg,
    /// Write the JSON report here.
    #[arg(long, value_name = "FILE.json")]
    pub out: Option<PathBuf>,
    /// Write the PNG plot (map, path, GPS track, error) here.
    #[arg(long, value_name = "FILE.png")]
    pub plot: Option<PathBuf>,
    /// Session settings (the body of POST /v1/sessions) instead of the Victoria Park default;
    /// `initial_pose` is the reference protocol's unless given. `--mode` is ignored then.
    #[arg(long, value_name = "FILE.json")]
    pub config: Option<PathBuf>,
    /// Replay only the first SECONDS after the first GPS fix.
    #[arg(long, value_name = "SECONDS")]
    pub duration: Option<f64>,
    /// Leave out detections beyond this range \[m\] (the session's max_range is not changed).
    #[arg(long, default_value_t = defaults::MAX_RANGE)]
    pub max_range: f64,
    /// Steps per POST.
    #[arg(long, default_value_t = 1000)]
    pub batch: usize,
    /// Skip the odometry-only comparison run.
    #[arg(long)]
    pub no_dead_reckoning: bool,
}

fn file_err(path: &Path, e: impl std::fmt::Display) -> ReplayError {
    ReplayError::File {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

pub(crate) fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("–".into(), |x| format!("{x:.digits$}"))
}

/// The markdown table header matching [`table_row`].
pub const TABLE_HEADER: &str = "| mode | RMSE all fixes [m] | RMSE good fixes [m] | final [m] | confirmed | provisional | singletons | server per scan [ms] | wall [s] |\n|---|---|---|---|---|---|---|---|---|";

/// The markdown table row of a report.
pub fn table_row(r: &Report) -> String {
    let mode = r
        .config
        .association
        .and_then(|a| a.mode)
        .and_then(|m| serde_json::to_value(m).ok())
        .and_then(|v| v.as_str().map(str::to_string))
        .unwrap_or_default();
    format!(
        "| {mode} | {} | {} | {} | {} | {} | {} | {:.3} | {:.1} |",
        opt(r.gps.rmse_all, 2),
        opt(r.gps.rmse, 2),
        opt(r.gps.final_error, 2),
        r.map.confirmed,
        r.map.provisional,
        r.map.singletons,
        r.timing.server_ms_per_scan,
        r.timing.wall_s,
    )
}

/// Runs `slamd replay victoria`.
pub async fn run(args: &VictoriaArgs) -> Result<(), ReplayError> {
    let d = Dataset::load(&args.dir).map_err(|e| file_err(&args.dir, e))?;
    let mut config = match &args.config {
        None => default_config(args.mode.into(), d.initial_pose()),
        Some(p) => {
            let text = fs::read_to_string(p).map_err(|e| file_err(p, e))?;
            serde_json::from_str::<SessionSpecDto>(&text).map_err(|e| file_err(p, e))?
        }
    };
    if config.initial_pose.is_none() {
        config.initial_pose = Some(d.initial_pose().into());
    }
    config.name = Some("victoria park".into());
    let local = match &args.server {
        Some(_) => None,
        None => Some(LocalServer::start(ServerConfig::default()).await?),
    };
    let client = match (&args.server, &local) {
        (Some(url), _) => SlamClient::new(url.clone()),
        (None, Some(l)) => l.client().clone(),
        (None, None) => unreachable!("a local server is started when no URL is given"),
    };
    let opts = StepOptions {
        duration: args.duration,
        max_range: Some(args.max_range),
        signature: true,
    };
    let (report, run) = replay_dataset(
        &client,
        &d,
        &config,
        &opts,
        args.batch,
        !args.no_dead_reckoning,
    )
    .await?;
    let mut wrote = Vec::new();
    if let Some(p) = &args.out {
        let text = serde_json::to_string_pretty(&report).map_err(|e| file_err(p, e))?;
        fs::write(p, text + "\n").map_err(|e| file_err(p, e))?;
        wrote.push(p.display().to_string());
    }
    if let Some(p) = &args.plot {
        render(p, &d, &report, &run).map_err(|e| file_err(p, e))?;
        wrote.push(p.display().to_string());
    }
    let g = &report.gps;
    println!(
        "victoria park: {} steps ({} scans, {:.0} s of data) in {:.1} s; laser vs GPS RMSE {} m \
         over {} fixes, {} m without {} faults; final {} m; {} landmarks ({} provisional, {} \
         singletons); {:.3} ms per scan in the server",
        report.steps,
        report.scans,
        report.data_seconds,
        report.timing.wall_s,
        opt(g.rmse_all, 2),
        g.fixes,
        opt(g.rmse, 2),
        g.faults,
        opt(g.final_error, 2),
        report.map.confirmed,
        report.map.provisional,
        report.map.singletons,
        report.timing.server_ms_per_scan,
    );
    if let Some(dr) = &report.dead_reckoning {
        println!(
            "dead reckoning: RMSE {} m over all fixes, {} m over good ones, final {} m",
            opt(dr.rmse_all, 1),
            opt(dr.rmse, 1),
            opt(dr.final_error, 1)
        );
    }
    if let Some(a) = &report.antenna_fit {
        println!(
            "antenna lever arm fitted to GPS: a {:.2} m, b {:.2} m (laser 3.78, 0.50), shift ({:.2}, {:.2}) m, RMSE {:.2} m",
            a.a, a.b, a.tx, a.ty, a.rmse
        );
    }
    if !wrote.is_empty() {
        println!("wrote {}", wrote.join(", "));
    }
    println!("\n{TABLE_HEADER}\n{}", table_row(&report));
    if let Some(l) = local {
        l.stop().await?;
    }
    Ok(())
}
