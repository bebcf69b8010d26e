//! `slamd replay mrclam DIR --robot K [--server URL]`: replay, score, report, plot; or
//! `--analyze`: measure the noise the default settings are built from.

use std::path::{Path, PathBuf};

use serde::Serialize;

use super::mrclam::{self, Analysis, Dataset, MrclamError, SightingTally};
use super::score::{self, SampleError, Score};
use super::{plot, replay, LocalServer, Refused, Replayed};
use crate::client::{ClientError, SlamClient};
use crate::filter_args::{LinearizationArg, UpdateOrderArg};
use crate::http::dto::{SessionSpecDto, SmootherConfigDto};
use crate::server::ServerConfig;
use crate::slam::{Linearization, UpdateOrder};

/// `slamd replay …`.
#[derive(Debug, Clone, clap::Subcommand)]
pub enum ReplayCommand {
    /// Replay robots of a UTIAS MRCLAM dataset folder through the API and score them against
    /// its ground truth (report JSON and PNG plot per robot).
    Mrclam(Box<MrclamArgs>),
    /// Replay the Victoria Park dataset (no landmark ids) through the API and score the laser's
    /// path against GPS (report JSON and PNG plot on request).
    #[command(name = "victoria", alias = "victoria-park")]
    Victoria(super::victoria::VictoriaArgs),
}

/// Arguments of `slamd replay mrclam`.
#[derive(Debug, Clone, clap::Args)]
pub struct MrclamArgs {
    /// The dataset folder (Barcodes.dat, RobotK_Odometry.dat, RobotK_Measurement.dat, and
    /// optionally RobotK_Groundtruth.dat and Landmark_Groundtruth.dat).
    pub dir: PathBuf,
    /// Robots to replay, one after another: `1` or `1,2,3,4,5`.
    #[arg(long, value_delimiter = ',', default_value = "1")]
    pub robot: Vec<u32>,
    /// Base URL of a running server; without it an in-process server on 127.0.0.1:0 is used.
    #[arg(long)]
    pub server: Option<String>,
    /// Steps per POST; the pose covariance (for NEES) is read after each batch.
    #[arg(long, default_value_t = 500)]
    pub batch: usize,
    /// Replay only the first SECONDS after the first odometry row.
    #[arg(long, value_name = "SECONDS")]
    pub duration: Option<f64>,
    /// Folder for `mrclam-robotK.json`, `mrclam-robotK.png` and the TUM files of the path and
    /// the truth at its stamps (`estimate.tum`, `truth.tum`; replaying several robots,
    /// `estimate-robotK.tum`, `truth-robotK.tum`).
    #[arg(long, default_value = "mrclam-out")]
    pub out: PathBuf,
    /// Measure odometry and sensor residuals against the ground truth instead of replaying.
    #[arg(long)]
    pub analyze: bool,
    /// Session settings (the body of POST /v1/sessions) to start from instead of the MRCLAM
    /// default; `initial_pose` is taken from the ground truth unless given.
    #[arg(long, value_name = "FILE.json")]
    pub config: Option<PathBuf>,
    /// Outlier gate (χ² probability; 1 disables it).
    #[arg(long)]
    pub outlier_gate: Option<f64>,
    /// Update order.
    #[arg(long, value_enum)]
    pub update: Option<UpdateOrderArg>,
    /// Range standard deviation \[m\] (at zero range with --range-std-per-m).
    #[arg(long)]
    pub range_std: Option<f64>,
    /// Growth of the range standard deviation with range [m/m]: σr = range_std + this · r.
    #[arg(long)]
    pub range_std_per_m: Option<f64>,
    /// Where landmark Jacobians are evaluated.
    #[arg(long, value_enum)]
    pub linearization: Option<LinearizationArg>,
    /// Bearing standard deviation \[rad\].
    #[arg(long)]
    pub bearing_std: Option<f64>,
    /// Fixed-lag smoother: the lag \[s\] (0 turns it off). Single robots default to the MRCLAM
    /// default's 30 s; `--robots` fleets run without a smoother unless this is given.
    #[arg(long, value_name = "SECONDS")]
    pub smoother_lag: Option<f64>,
    /// Seconds between the smoother's keyframes (default 1).
    #[arg(long, value_name = "SECONDS")]
    pub keyframe_every: Option<f64>,
    /// Pose noise density per second, the diagonal over x, y, θ: `qx,qy,qθ` [m²/s, rad²/s].
    #[arg(long, value_parser = parse_diagonal, value_name = "QX,QY,QTHETA")]
    pub pose_noise: Option<[f64; 3]>,
    /// Turn the online odometry calibration (on in the MRCLAM default) off.
    #[arg(long)]
    pub no_calibration: bool,
    /// Turn the gate consensus (on in the MRCLAM default: a scan's refusals of three
    /// landmarks within a second are applied) off; an `--update` other than `joint` runs
    /// without it too.
    #[arg(long)]
    pub no_gate_consensus: bool,
    /// Odometry calibration prior σ of the linear scale, angular scale and angular bias
    /// [1, 1, rad/s] (turns the calibration on).
    #[arg(long, value_parser = parse_diagonal, value_name = "SV,SW,BW")]
    pub calibration_prior: Option<[f64; 3]>,
    /// Odometry calibration random-walk densities of the same, per second (turns it on).
    #[arg(long, value_parser = parse_diagonal, value_name = "QV,QW,QB")]
    pub calibration_walk: Option<[f64; 3]>,
    /// Leave out sightings beyond this range \[m\] (the camera's range noise grows with range).
    #[arg(long)]
    pub max_range: Option<f64>,
    /// Skip the plot.
    #[arg(long)]
    pub no_plot: bool,
    /// Stress test: multiply every odometry turn rate by this before replaying, an odometry
    /// that over-turns (> 1) or under-turns (< 1) systematically, as a robot the defaults were
    /// not tuned on may (Dataset 6's robots regress at 1.01-1.09; see docs/mrclam.md).
    #[arg(long, default_value_t = 1.0, value_name = "K", value_parser = parse_positive)]
    pub turn_scale: f64,
    /// Replay these robots together in one multi-robot session (`1,2,3,4,5`), their barcodes
    /// as robot-to-robot sightings, next to each one alone; see docs/multi-robot.md.
    #[arg(long, value_delimiter = ',', conflicts_with = "analyze")]
    pub robots: Vec<u32>,
    /// With `--robots`: seconds of data each robot posts per request (and the reorder window).
    #[arg(long, default_value_t = 1.0, value_name = "SECONDS")]
    pub chunk: f64,
    /// With `--robots`: skip the single-robot replays.
    #[arg(long)]
    pub no_single: bool,
    /// With `--robots`: leave out the robot-to-robot sightings (only the map is shared).
    #[arg(long)]
    pub no_robot_sightings: bool,
}

/// `a,b,c` as three finite, non-negative numbers.
fn parse_positive(s: &str) -> Result<f64, String> {
    match s.trim().parse::<f64>() {
        Ok(k) if k.is_finite() && k > 0.0 => Ok(k),
        _ => Err(format!("{s}: a positive number")),
    }
}

fn parse_diagonal(s: &str) -> Result<[f64; 3], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>().map_err(|e| format!("{x:?}: {e}")))
        .collect::<Result<_, _>>()?;
    match <[f64; 3]>::try_from(v) {
        Ok(d) if d.iter().all(|x| x.is_finite() && *x >= 0.0) => Ok(d),
        _ => Err("expected three non-negative numbers: qx,qy,qθ".into()),
    }
}

/// What can stop a replay.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The dataset.
    #[error(transparent)]
    Dataset(#[from] MrclamError),
    /// The server (boxed: a problem document is large and errors travel by value).
    #[error("server: {0}")]
    Client(Box<ClientError>),
    /// Reading settings or writing results.
    #[error("{path}: {message}")]
    File {
        /// Which file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// No initial pose: the ground truth does not cover the start and the settings give none.
    #[error("robot {0}: no ground truth at the first odometry row; give initial_pose in --config")]
    NoInitialPose(u32),
    /// The in-process server.
    #[error("local server: {0}")]
    Server(#[from] std::io::Error),
}

impl From<ClientError> for ReplayError {
    fn from(e: ClientError) -> Self {
        ReplayError::Client(Box::new(e))
    }
}

/// Filter counters of a replay.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FilterSummary {
    /// Sightings that updated a landmark.
    pub updated: u64,
    /// Landmarks created.
    pub created: u64,
    /// Sightings rejected by the outlier gate.
    pub rejected_outlier: u64,
    /// Sightings rejected for any reason.
    pub rejected: u64,
    /// Sightings the outlier gate refused and the gate consensus applied; absent without it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gate_overrides: Option<u64>,
    /// Mean NIS of applied sightings (2 when consistent).
    pub nis_mean: Option<f64>,
}

/// How long the replay took.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Timing {
    /// From creating the session to the last batch's response, pose reads included \[s\].
    pub wall_s: f64,
    /// Of that, waiting for step batches \[s\].
    pub posting_s: f64,
    /// Steps per second of wall time.
    pub steps_per_s: f64,
    /// Time the server spent in the filter \[ms\].
    pub server_apply_ms: f64,
    /// Seconds of data replayed per second of wall time.
    pub realtime_factor: f64,
}

/// The JSON report of one robot.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// The dataset folder.
    pub dataset: PathBuf,
    /// The robot.
    pub robot: u32,
    /// The server's base URL.
    pub server: String,
    /// The session's id.
    pub session: String,
    /// Time of the initial pose [s, Unix].
    pub start: f64,
    /// Seconds of data replayed.
    pub data_seconds: f64,
    /// Steps posted.
    pub steps: usize,
    /// Batches posted.
    pub batches: usize,
    /// What happened to the recorded sightings before the filter saw them.
    pub sightings: SightingTally,
    /// The filter's counters.
    pub filter: FilterSummary,
    /// The scores.
    pub score: Score,
    /// Time taken.
    pub timing: Timing,
    /// Sightings the filter rejected (the misread barcodes, if the gate caught them).
    pub refused: Vec<Refused>,
    /// Errors and the filter's own uncertainty after each batch.
    pub series: Vec<SampleError>,
    /// The session's settings as the server resolved them.
    pub config: SessionSpecDto,
}

/// The settings a replay of `d` uses: `base` (or the MRCLAM default) with the command line's
/// overrides, started at the true pose unless `base` gives one.
pub fn session_config(
    d: &Dataset,
    base: Option<&SessionSpecDto>,
    args: &MrclamArgs,
) -> Result<SessionSpecDto, ReplayError> {
    let initial = d.initial_pose();
    let mut c = match base {
        Some(b) => b.clone(),
        None => mrclam::default_config(initial.ok_or(ReplayError::NoInitialPose(d.robot))?),
    };
    if c.initial_pose.is_none() {
        c.initial_pose = Some(initial.ok_or(ReplayError::NoInitialPose(d.robot))?.into());
    }
    c.name = Some(format!("mrclam robot {}", d.robot));
    if let Some(g) = args.outlier_gate {
        c.association
            .get_or_insert_with(Default::default)
            .outlier_gate = Some(g);
    }
    if let Some(u) = args.update {
        c.update = Some(UpdateOrder::from(u).into());
    }
    // The rule needs joint updates: an `--update` asking for another order runs without it
    // (a `--config` asking for both is the server's to refuse, with its reason).
    if args.no_gate_consensus || args.update.is_some_and(|u| u != UpdateOrderArg::Joint) {
        c.gate_consensus = None;
    }
    if let Some(l) = args.linearization {
        c.linearization = Some(Linearization::from(l).into());
    }
    let sensor = c.sensor.get_or_insert_with(Default::default);
    sensor.range_std = args.range_std.or(sensor.range_std);
    sensor.range_std_per_m = args.range_std_per_m.or(sensor.range_std_per_m);
    sensor.bearing_std = args.bearing_std.or(sensor.bearing_std);
    match args.smoother_lag {
        Some(lag) if lag <= 0.0 => c.smoother = None,
        Some(lag) => {
            c.smoother = Some(SmootherConfigDto {
                lag_s: lag,
                keyframe_every_s: args.keyframe_every.or(Some(mrclam::KEYFRAME_EVERY)),
            })
        }
        None => {
            if let (Some(s), Some(k)) = (&mut c.smoother, args.keyframe_every) {
                s.keyframe_every_s = Some(k);
            }
        }
    }
    if args.no_calibration || args.calibration_prior.is_some() || args.calibration_walk.is_some() {
        let m = c.motion.get_or_insert_with(Default::default);
        let cal = m.calibration.get_or_insert_with(Default::default);
        cal.enabled = Some(!args.no_calibration);
        if let Some(p) = args.calibration_prior {
            cal.prior_std = Some(p.to_vec());
        }
        if let Some(w) = args.calibration_walk {
            cal.random_walk = Some(w.to_vec());
        }
    }
    if let Some(q) = args.pose_noise {
        let m = c.motion.get_or_insert_with(Default::default);
        m.pose_noise = Some(vec![
            vec![q[0], 0.0, 0.0],
            vec![0.0, q[1], 0.0],
            vec![0.0, 0.0, q[2]],
        ]);
    }
    Ok(c)
}

/// Replays robot `d` with `config` through `client` and scores it.
pub async fn replay_robot(
    client: &SlamClient,
    d: &Dataset,
    config: &SessionSpecDto,
    batch: usize,
    duration: Option<f64>,
    max_range: Option<f64>,
) -> Result<(Report, Replayed), ReplayError> {
    let steps = d.steps(duration, max_range);
    let run = replay(client, config, &steps.steps, batch).await?;
    let mut score = score::score(
        &run.path,
        &run.samples,
        &run.map,
        d.truth.as_ref(),
        &d.landmarks,
    );
    if let (Some(path), Some(truth)) = (&run.smoothed, d.truth.as_ref()) {
        (score.smoothed_ate, score.smoothed_ate_max) = score::ate(path, truth);
    }
    let data_seconds = run.path.last().map_or(0.0, |p| p.0 - steps.start);
    let wall = run.elapsed.as_secs_f64();
    let s = &run.stats;
    let report = Report {
        dataset: d.dir.clone(),
        robot: d.robot,
        server: client.base_url().to_string(),
        session: run.session.id.clone(),
        start: steps.start,
        data_seconds,
        steps: steps.steps.len(),
        batches: run.batches,
        sightings: steps.tally,
        filter: FilterSummary {
            updated: s.sightings.updated,
            created: s.sightings.created,
            rejected_outlier: s.sightings.rejected_outlier,
            rejected: s.sightings.rejected,
            gate_overrides: s.sightings.gate_overrides,
            nis_mean: s.nis_mean,
        },
        score,
        timing: Timing {
            wall_s: wall,
            posting_s: run.posting.as_secs_f64(),
            steps_per_s: steps.steps.len() as f64 / wall.max(1e-9),
            server_apply_ms: s.timings.apply_total_ms,
            realtime_factor: data_seconds / wall.max(1e-9),
        },
        refused: run.refused.clone(),
        series: d
            .truth
            .as_ref()
            .map(|t| score::sample_errors(&run.samples, t, steps.start))
            .unwrap_or_default(),
        config: run.session.config.clone(),
    };
    Ok((report, run))
}

pub(super) fn file_err(path: &Path, e: impl std::fmt::Display) -> ReplayError {
    ReplayError::File {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

pub(super) fn write_json(path: &Path, value: &impl Serialize) -> Result<(), ReplayError> {
    let text = serde_json::to_string_pretty(value).map_err(|e| file_err(path, e))?;
    std::fs::write(path, text + "\n").map_err(|e| file_err(path, e))
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("–".into(), |x| format!("{x:.digits$}"))
}

/// The markdown table row of a report.
pub fn table_row(r: &Report) -> String {
    format!(
        "| {} | {} | {} | {} | {} | {} | {} | {:.1} | {:.0} |",
        r.robot,
        opt(r.score.ate, 3),
        opt(r.score.smoothed_ate, 3),
        opt(r.score.landmark_rmse, 3),
        opt(r.score.nees_mean, 2),
        opt(r.score.nees_within_95.map(|x| 100.0 * x), 0),
        r.filter.rejected_outlier,
        r.timing.wall_s,
        r.timing.steps_per_s,
    )
}

/// The markdown table header matching [`table_row`].
pub const TABLE_HEADER: &str = "| robot | ATE [m] | smoothed ATE [m] | landmark RMSE [m] | mean NEES | NEES in 95 % [%] | gated | time [s] | steps/s |\n|---|---|---|---|---|---|---|---|---|";

/// Runs `slamd replay …`.
pub async fn run(cmd: ReplayCommand) -> Result<(), ReplayError> {
    match cmd {
        ReplayCommand::Mrclam(args) => run_mrclam(&args).await,
        ReplayCommand::Victoria(args) => super::victoria::run(&args).await,
    }
}

async fn run_mrclam(args: &MrclamArgs) -> Result<(), ReplayError> {
    std::fs::create_dir_all(&args.out).map_err(|e| file_err(&args.out, e))?;
    let datasets = if args.robots.is_empty() {
        args.robot
            .iter()
            .map(|&k| Dataset::load(&args.dir, k).map(|d| d.with_turn_scale(args.turn_scale)))
            .collect::<Result<Vec<_>, _>>()?
    } else {
        Vec::new()
    };
    if args.analyze {
        return analyze(args, &datasets);
    }
    let base = match &args.config {
        None => None,
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|e| file_err(p, e))?;
            Some(serde_json::from_str::<SessionSpecDto>(&text).map_err(|e| file_err(p, e))?)
        }
    };
    let local = match &args.server {
        Some(_) => None,
        None => Some(LocalServer::start(ServerConfig::default()).await?),
    };
    let client = match (&args.server, &local) {
        (Some(url), _) => SlamClient::new(url.clone()),
        (None, Some(l)) => l.client().clone(),
        (None, None) => unreachable!("a local server is started when no URL is given"),
    };
    if !args.robots.is_empty() {
        super::mrclam_multi::run(args, &client, base.as_ref()).await?;
    }
    let mut rows = Vec::new();
    for d in &datasets {
        let config = session_config(d, base.as_ref(), args)?;
        let (report, run) = replay_robot(
            &client,
            d,
            &config,
            args.batch,
            args.duration,
            args.max_range,
        )
        .await?;
        let json = args.out.join(format!("mrclam-robot{}.json", d.robot));
        write_json(&json, &report)?;
        let mut wrote = json.display().to_string();
        if let Some(truth) = &d.truth {
            let (est, tru) = mrclam::tum::estimate_and_truth(&run.path, truth);
            let (e, t) = mrclam::tum::file_names(d.robot, datasets.len() == 1);
            for (name, text) in [(e, est), (t, tru)] {
                let p = args.out.join(name);
                std::fs::write(&p, text).map_err(|e| file_err(&p, e))?;
                wrote = format!("{wrote}, {}", p.display());
            }
        }
        if !args.no_plot {
            let png = args.out.join(format!("mrclam-robot{}.png", d.robot));
            plot::render(&png, d, &report, &run).map_err(|e| file_err(&png, e))?;
            wrote = format!("{wrote}, {}", png.display());
        }
        println!(
            "robot {}: {} steps in {:.1} s ({:.0} steps/s); ATE {} m (smoothed {} m), landmark RMSE {} m, mean NEES {}; {} gated{}; wrote {wrote}",
            d.robot,
            report.steps,
            report.timing.wall_s,
            report.timing.steps_per_s,
            opt(report.score.ate, 3),
            opt(report.score.smoothed_ate, 3),
            opt(report.score.landmark_rmse, 3),
            opt(report.score.nees_mean, 2),
            report.filter.rejected_outlier,
            report
                .filter
                .gate_overrides
                .map_or(String::new(), |n| format!(", {n} applied past the gate")),
        );
        rows.push(table_row(&report));
    }
    if !rows.is_empty() {
        println!("\n{TABLE_HEADER}");
        for r in rows {
            println!("{r}");
        }
    }
    if let Some(l) = local {
        l.stop().await?;
    }
    Ok(())
}

/// Prints and returns each robot's systematic odometry error ([`mrclam::calibration_fit`]).
fn print_calibration(datasets: &[Dataset]) -> Vec<mrclam::CalibrationFit> {
    println!("odometry against the truth over back-to-back windows: slope of the integrated turn on the true one");
    println!("| robot | Δ [s] | windows | angular slope | with bias: slope, bias [rad/s] | linear slope | first-minute excess [rad] | turn error rms, calibrated [rad] |");
    println!("|---|---|---|---|---|---|---|---|");
    let mut fits = Vec::new();
    for d in datasets {
        for &w in &mrclam::CALIBRATION_WINDOWS {
            let Some(f) = mrclam::calibration_fit(d, w) else {
                continue;
            };
            println!(
                "| {} | {} | {} | {:.3} | {:.3}, {:+.4} | {:.3} | {:.2} | {:.3}, {:.3} |",
                f.robot,
                f.seconds,
                f.windows,
                f.angular_slope,
                f.angular_slope_with_bias,
                f.angular_bias,
                f.linear_slope,
                f.first_minute_excess,
                f.turn_error_rms,
                f.turn_error_rms_calibrated
            );
            fits.push(f);
        }
    }
    println!();
    fits
}

fn analyze(args: &MrclamArgs, datasets: &[Dataset]) -> Result<(), ReplayError> {
    let mut all: Vec<Analysis> = datasets
        .iter()
        .map(|d| mrclam::analyze(std::slice::from_ref(d)))
        .collect();
    if datasets.len() > 1 {
        all.push(mrclam::analyze(datasets));
    }
    for a in &all {
        let who = a
            .robots
            .iter()
            .map(u32::to_string)
            .collect::<Vec<_>>()
            .join(",");
        println!("robots {who}: odometry error over windows of Δ s, started at the true pose");
        println!("| Δ [s] | windows | forward mean, std [m] | lateral mean, std [m] | heading mean, std [rad] | q_fwd, q_lat [m²/s] | q_θ [rad²/s] |");
        println!("|---|---|---|---|---|---|---|");
        for w in &a.odometry {
            println!(
                "| {} | {} | {:+.4}, {:.4} | {:+.4}, {:.4} | {:+.4}, {:.4} | {:.5}, {:.5} | {:.5} |",
                w.seconds,
                w.forward.n,
                w.forward.mean,
                w.forward.std,
                w.lateral.mean,
                w.lateral.std,
                w.heading.mean,
                w.heading.std,
                w.forward_density,
                w.lateral_density,
                w.heading_density
            );
        }
        let f = &a.density;
        println!(
            "fitted var(Δ) = a + q·Δ: q_fwd {:.2e} m²/s (a {:.1e}), q_lat {:.2e} m²/s, q_θ {:.2e} rad²/s (a {:.1e})",
            f.forward, f.forward_intercept, f.lateral, f.heading, f.heading_intercept
        );
        let s = &a.sensor;
        println!(
            "sightings: {} of landmarks with truth; range residual mean {:+.4} std {:.4} robust {:.4} m; bearing mean {:+.4} std {:.4} robust {:.4} rad",
            s.range.n, s.range.mean, s.range.std, s.range.robust_std, s.bearing.mean, s.bearing.std, s.bearing.robust_std
        );
        println!(
            "  without {} gross outliers (beyond 5 robust σ): range mean {:+.4} std {:.4} m; bearing mean {:+.4} std {:.4} rad\n",
            s.gross, s.range_core.mean, s.range_core.std, s.bearing_core.mean, s.bearing_core.std
        );
        println!("| true range [m] | mean [m] | sightings | range mean, std [m] | bearing mean, std [rad] |\n|---|---|---|---|---|");
        for b in &a.bands {
            println!(
                "| {}–{} | {:.2} | {} | {:+.3}, {:.3} | {:+.4}, {:.4} |",
                b.from,
                b.to,
                b.true_range,
                b.range.n,
                b.range.mean,
                b.range.std,
                b.bearing.mean,
                b.bearing.std
            );
        }
        let c = &a.correlation;
        println!("\n| lag ≤ [s] | pairs | range ρ | bearing ρ |\n|---|---|---|---|");
        for l in &c.lags {
            println!(
                "| {} | {} | {:.2} | {:.2} |",
                l.upto, l.pairs, l.range, l.bearing
            );
        }
        let g = &a.suggested;
        println!(
            "pass length H {:.1} s; integrated autocorrelation τ: range {:.1}, bearing {:.1}",
            c.pass_seconds, c.range_iat, c.bearing_iat
        );
        println!(
            "suggested: pose_noise diag({:.2e}, {:.2e}, {:.2e}), range_std {:.3} m, bearing_std {:.4} rad\n",
            g.position_density, g.position_density, g.heading_density, g.range_std, g.bearing_std
        );
        let m = &g.range_model;
        println!(
            "range-dependent: white σr = {:.4} + {:.4}·r m; τ of the standardised residuals {:.1}; suggested range_std {:.3} m, range_std_per_m {:.4}\n",
            m.white_std, m.white_std_per_m, m.range_iat, m.range_std, m.range_std_per_m
        );
    }
    let calibration = print_calibration(datasets);
    let path = args.out.join("mrclam-analysis.json");
    write_json(&path, &all)?;
    println!("wrote {}", path.display());
    let path = args.out.join("mrclam-calibration.json");
    write_json(&path, &calibration)?;
    println!("wrote {}", path.display());
    Ok(())
}
