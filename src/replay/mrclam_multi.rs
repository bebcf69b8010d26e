//! `slamd replay mrclam DIR --robots 1,2,3,4,5`: every robot of an MRCLAM dataset in one
//! multi-robot session, the robots' barcodes used as robot-to-robot sightings, scored per robot
//! next to the single-robot replays of the same data.
//!
//! **Steps.** Each robot's steps are the single-robot replay's ([`Dataset::steps`]); a sighting
//! of another robot (a barcode whose subject is 1-5) joins the step at its time, or, when no
//! step has that time, splits the step that follows it: the command in force is the same on both
//! sides, so `dt` is cut in two and nothing else changes.
//!
//! **Posting.** Like robots on a network: each robot posts its own steps, in chunks of `chunk`
//! seconds of data, one robot after another (round-robin), to
//! `/v1/sessions/{id}/robots/rK/steps`. The session's reorder window is the chunk length, so the
//! server holds each chunk until every robot has reported past it and applies all five robots'
//! steps in stamp order: the result is the one global stamp order would give, which is what the
//! ordering design guarantees. After each round the new trajectory points and each robot's pose
//! and covariance (for NEES) are read back.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use nalgebra::Matrix3;
use serde::Serialize;

use super::cli::{self, file_err, write_json, MrclamArgs, ReplayError, Report};
use super::mrclam::{Dataset, SightingTally, ROBOTS};
use super::rows::ms;
use super::score::{self, PoseSample, Score};
use crate::client::SlamClient;
use crate::http::dto::{MapResponse, ObservationDto, SessionSpecDto, StatsResponse, StepDto};
use crate::http::robots::{RobotSpecDto, RobotStepsRequest};
use crate::slam::Pose2;

/// One robot's data as multi-robot steps.
#[derive(Debug, Clone)]
pub struct RobotSteps {
    /// The dataset robot, 1-5.
    pub robot: u32,
    /// Time of its initial pose \[s\].
    pub start: f64,
    /// Its steps, seq 1, 2, …
    pub steps: Vec<StepDto>,
    /// What happened to its landmark sightings (`robot` counts the robot sightings found).
    pub tally: SightingTally,
    /// Robot sightings sent (of robots in the session, inside the span).
    pub robot_sightings: usize,
}

/// The session name of dataset robot `k`.
pub fn robot_name(k: u32) -> String {
    format!("r{k}")
}

/// Robot `d`'s steps with its sightings of the robots in `fleet` (dataset numbers).
pub fn robot_steps(
    d: &Dataset,
    fleet: &[u32],
    until: Option<f64>,
    max_range: Option<f64>,
) -> RobotSteps {
    let base = d.steps(until, max_range);
    // One wire step type: the robot's own steps are the fleet's as they are.
    let mut steps = base.steps;
    let stamp_ms = |s: &StepDto| ms(s.stamp.unwrap_or(f64::NAN));
    let t0 = ms(base.start);
    let mut sent = 0;
    for s in &d.sightings {
        let Some(&subject) = d.barcodes.get(&s.barcode) else {
            continue;
        };
        if !ROBOTS.contains(&subject) || subject == d.robot || !fleet.contains(&subject) {
            continue;
        }
        if max_range.is_some_and(|r| s.range > r) {
            continue;
        }
        let t = ms(s.t);
        let k = steps.partition_point(|x| stamp_ms(x) < t);
        if t < t0 || k == steps.len() {
            continue;
        }
        if stamp_ms(&steps[k]) != t {
            // Split step k at t: the same command, its dt cut in two.
            let prev = if k == 0 { t0 } else { stamp_ms(&steps[k - 1]) };
            let mut first = steps[k].clone();
            first.observations.clear();
            first.stamp = Some(t as f64 / 1000.0);
            if let Some(c) = first.control.as_mut() {
                c.dt = Some((t - prev) as f64 / 1000.0);
            }
            let rest = (stamp_ms(&steps[k]) - t) as f64 / 1000.0;
            if let Some(c) = steps[k].control.as_mut() {
                c.dt = Some(rest);
            }
            steps.insert(k, first);
        }
        steps[k].observations.push(ObservationDto {
            range: s.range,
            bearing: s.bearing,
            robot: Some(robot_name(subject)),
            ..ObservationDto::default()
        });
        sent += 1;
    }
    for (i, s) in steps.iter_mut().enumerate() {
        s.seq = Some(i as u64 + 1);
    }
    RobotSteps {
        robot: d.robot,
        start: base.start,
        steps,
        tally: base.tally,
        robot_sightings: sent,
    }
}

/// The multi-robot session's settings: the single-robot settings of the first robot (the
/// command line's overrides applied) shared by all, each robot starting at its true pose.
pub fn fleet_config(
    datasets: &[Dataset],
    base: Option<&SessionSpecDto>,
    args: &MrclamArgs,
) -> Result<SessionSpecDto, ReplayError> {
    let mut c = cli::session_config(&datasets[0], base, args)?;
    c.name = Some("mrclam fleet".into());
    // Five robots' clones would grow the state by 15 per second of lag; a fleet already has
    // its gaps bridged by the others' sightings, so it smooths only when asked.
    if args.smoother_lag.is_none() {
        c.smoother = None;
    }
    let robots = datasets
        .iter()
        .map(|d| {
            let pose = d
                .initial_pose()
                .ok_or(ReplayError::NoInitialPose(d.robot))?;
            Ok(RobotSpecDto {
                name: robot_name(d.robot),
                initial_pose: Some(pose.into()),
                initial_covariance: c.initial_covariance.clone(),
                ..RobotSpecDto::default()
            })
        })
        .collect::<Result<Vec<_>, ReplayError>>()?;
    c.robots = Some(robots);
    c.reorder_window = Some(args.chunk);
    Ok(c)
}

/// One robot's score in the fleet, next to its single-robot replay.
#[derive(Debug, Clone, Serialize)]
pub struct RobotResult {
    /// The dataset robot.
    pub robot: u32,
    /// Steps posted.
    pub steps: usize,
    /// Landmark sightings used and dropped.
    pub sightings: SightingTally,
    /// Robot-to-robot sightings posted.
    pub robot_sightings: usize,
    /// Path and NEES scores in the fleet (its `landmark_rmse` is the shared map's).
    pub fleet: Score,
    /// The single-robot replay's ATE \[m\], when run.
    pub single_ate: Option<f64>,
    /// The single-robot replay's landmark RMSE \[m\], when run.
    pub single_landmark_rmse: Option<f64>,
}

/// The JSON report of a fleet replay.
#[derive(Debug, Clone, Serialize)]
pub struct MultiReport {
    /// The dataset folder.
    pub dataset: PathBuf,
    /// The server's base URL.
    pub server: String,
    /// The session's id.
    pub session: String,
    /// Seconds of data per robot chunk (and the session's reorder window).
    pub chunk_s: f64,
    /// Per robot.
    pub robots: Vec<RobotResult>,
    /// RMSE of the shared map's landmarks \[m\].
    pub landmark_rmse: Option<f64>,
    /// Mean over robots of their single-robot landmark RMSE \[m\], when run.
    pub single_landmark_rmse_mean: Option<f64>,
    /// Batches posted.
    pub batches: usize,
    /// Wall time from creating the session to the flush \[s\].
    pub wall_s: f64,
    /// Time the server spent in the filter \[ms\].
    pub server_apply_ms: f64,
    /// The session's counters at the end.
    pub stats: StatsResponse,
    /// The session's settings as the server resolved them.
    pub config: SessionSpecDto,
}

/// What the fleet replay read back.
#[derive(Debug, Clone)]
pub struct FleetRun {
    /// Per robot: the pose after each applied step, with its stamp.
    pub paths: Vec<Vec<(f64, Pose2)>>,
    /// Per robot: pose and covariance after each round.
    pub samples: Vec<Vec<PoseSample>>,
    /// The final map.
    pub map: MapResponse,
    /// Batches posted.
    pub batches: usize,
    /// Wall time.
    pub elapsed: Duration,
    /// The session.
    pub session: String,
}

/// Posts every robot's steps round-robin in chunks of `chunk` seconds, then flushes.
pub async fn replay_fleet(
    client: &SlamClient,
    config: &SessionSpecDto,
    robots: &[RobotSteps],
    chunk: f64,
) -> Result<FleetRun, ReplayError> {
    let begin = Instant::now();
    let id = client.create_session(config).await?.id;
    let names: Vec<String> = robots.iter().map(|r| robot_name(r.robot)).collect();
    let t0 = robots.iter().map(|r| r.start).fold(f64::INFINITY, f64::min);
    let end = robots
        .iter()
        .filter_map(|r| r.steps.last().and_then(|s| s.stamp))
        .fold(f64::NEG_INFINITY, f64::max);
    let mut next = vec![0usize; robots.len()];
    let mut since: Vec<Option<u64>> = vec![None; robots.len()];
    let mut paths = vec![Vec::new(); robots.len()];
    let mut samples = vec![Vec::new(); robots.len()];
    let mut batches = 0;
    let rounds = ((end - t0) / chunk).ceil().max(0.0) as usize + 1;
    let total = robots.iter().map(|r| r.steps.len()).sum();
    let mut progress = super::Progress::new("fleet replay", total);
    for round in 0..=rounds {
        progress.update(next.iter().sum());
        let flush = round == rounds;
        let upto = t0 + (round + 1) as f64 * chunk;
        for (r, rs) in robots.iter().enumerate() {
            let from = next[r];
            while next[r] < rs.steps.len() && rs.steps[next[r]].stamp.unwrap_or(0.0) < upto {
                next[r] += 1;
            }
            if from == next[r] && !(flush && r == 0) {
                continue;
            }
            let req = RobotStepsRequest {
                steps: rs.steps[from..next[r]].to_vec(),
                flush,
            };
            client.post_robot_steps(&id, &names[r], &req).await?;
            batches += 1;
        }
        for (r, name) in names.iter().enumerate() {
            let traj = client.get_robot_trajectory(&id, name).await?;
            for p in &traj.poses {
                if since[r].is_some_and(|s| p.index <= s) {
                    continue;
                }
                since[r] = Some(p.index);
                if let Some(t) = p.stamp {
                    paths[r].push((t, Pose2::new(p.x, p.y, p.theta)));
                }
            }
            let pose = client.get_robot_pose(&id, name).await?;
            if let Some(t) = pose.stamp {
                if samples[r].last().is_none_or(|s: &PoseSample| s.stamp < t) {
                    samples[r].push(PoseSample {
                        stamp: t,
                        pose: Pose2::new(pose.x, pose.y, pose.theta),
                        covariance: Matrix3::from_fn(|i, j| pose.covariance[i][j]),
                    });
                }
            }
        }
    }
    let elapsed = begin.elapsed();
    let map = client.get_map(&id).await?;
    Ok(FleetRun {
        paths,
        samples,
        map,
        batches,
        elapsed,
        session: id,
    })
}

fn opt(v: Option<f64>) -> String {
    v.map_or("–".into(), |x| format!("{x:.3}"))
}

/// Runs the fleet replay (and, unless `--no-single`, each robot alone) and writes
/// `mrclam-multi.json` and `mrclam-multi.png`.
pub async fn run(
    args: &MrclamArgs,
    client: &SlamClient,
    base: Option<&SessionSpecDto>,
) -> Result<(), ReplayError> {
    let datasets = args
        .robots
        .iter()
        .map(|&k| Dataset::load(&args.dir, k).map(|d| d.with_turn_scale(args.turn_scale)))
        .collect::<Result<Vec<_>, _>>()?;
    let steps: Vec<RobotSteps> = datasets
        .iter()
        .map(|d| {
            let seen: &[u32] = if args.no_robot_sightings {
                &[]
            } else {
                &args.robots
            };
            robot_steps(d, seen, args.duration, args.max_range)
        })
        .collect();
    let config = fleet_config(&datasets, base, args)?;
    let run = replay_fleet(client, &config, &steps, args.chunk).await?;
    let stats = client.get_stats(&run.session).await?;
    let info = client.get_session(&run.session).await?;
    let mut singles: Vec<Option<Report>> = vec![None; datasets.len()];
    if !args.no_single {
        for (d, slot) in datasets.iter().zip(&mut singles) {
            let c = cli::session_config(d, base, args)?;
            let (report, _) =
                cli::replay_robot(client, d, &c, args.batch, args.duration, args.max_range).await?;
            *slot = Some(report);
        }
    }
    let results: Vec<RobotResult> = datasets
        .iter()
        .zip(&steps)
        .enumerate()
        .map(|(r, (d, s))| RobotResult {
            robot: d.robot,
            steps: s.steps.len(),
            sightings: s.tally,
            robot_sightings: s.robot_sightings,
            fleet: score::score(
                &run.paths[r],
                &run.samples[r],
                &run.map,
                d.truth.as_ref(),
                &d.landmarks,
            ),
            single_ate: singles[r].as_ref().and_then(|x| x.score.ate),
            single_landmark_rmse: singles[r].as_ref().and_then(|x| x.score.landmark_rmse),
        })
        .collect();
    let single_lm: Vec<f64> = results
        .iter()
        .filter_map(|r| r.single_landmark_rmse)
        .collect();
    let report = MultiReport {
        dataset: args.dir.clone(),
        server: client.base_url().to_string(),
        session: run.session.clone(),
        chunk_s: args.chunk,
        landmark_rmse: results.first().and_then(|r| r.fleet.landmark_rmse),
        single_landmark_rmse_mean: (!single_lm.is_empty())
            .then(|| single_lm.iter().sum::<f64>() / single_lm.len() as f64),
        robots: results,
        batches: run.batches,
        wall_s: run.elapsed.as_secs_f64(),
        server_apply_ms: stats.timings.apply_total_ms,
        stats,
        config: info.config,
    };
    let json = args.out.join("mrclam-multi.json");
    write_json(&json, &report)?;
    let mut wrote = json.display().to_string();
    if !args.no_plot {
        let png = args.out.join("mrclam-multi.png");
        super::plot::fleet::render(&png, &datasets, &report, &run)
            .map_err(|e| file_err(&png, e))?;
        wrote = format!("{wrote}, {}", png.display());
    }
    print_summary(&report, &wrote);
    Ok(())
}

/// The fleet replay's summary and its per-robot table, as the README shows them.
fn print_summary(report: &MultiReport, wrote: &str) {
    println!(
        "fleet of {} robots: {} batches in {:.1} s (server {:.0} ms in the filter); landmark RMSE {} m; wrote {wrote}\n",
        report.robots.len(),
        report.batches,
        report.wall_s,
        report.server_apply_ms,
        opt(report.landmark_rmse),
    );
    println!("| robot | robot sightings | ATE alone [m] | ATE in the fleet [m] | landmark RMSE alone [m] | mean NEES in the fleet |\n|---|---|---|---|---|---|");
    for r in &report.robots {
        println!(
            "| {} | {} | {} | {} | {} | {} |",
            r.robot,
            r.robot_sightings,
            opt(r.single_ate),
            opt(r.fleet.ate),
            opt(r.single_landmark_rmse),
            r.fleet.nees_mean.map_or("–".into(), |x| format!("{x:.1}")),
        );
    }
    println!(
        "shared map: landmark RMSE {} m (single-robot maps: mean {} m)",
        opt(report.landmark_rmse),
        opt(report.single_landmark_rmse_mean)
    );
}
