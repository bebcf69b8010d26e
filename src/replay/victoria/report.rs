//! A replay through the API and its JSON report.

use std::path::PathBuf;

use serde::Serialize;

use super::*;
use crate::client::{ClientError, SlamClient};
use crate::http::dto::{
    LandmarkStatusDto, MapResponse, PoseDto, SessionSpecDto, SightingCounts, StepDto,
};
use crate::replay::replay;
use crate::replay::score::Truth;
use crate::slam::Pose2;

/// The final map by kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct MapCounts {
    /// Landmarks in the state.
    pub confirmed: usize,
    /// Candidates outside the state.
    pub provisional: usize,
    /// Confirmed landmarks seen once in all (the textbook filter's many one-off trees).
    pub singletons: usize,
    /// Confirmed landmarks not seen again after the sighting that confirmed them.
    pub not_seen_after_confirmation: usize,
    /// Median sightings of a confirmed landmark (provisional ones included).
    pub median_sightings: u64,
}

/// Counts the map's landmarks; `confirm_after` is the session's, since a confirmed landmark's
/// `observations` start at its confirming sighting and the `confirm_after − 1` provisional
/// sightings before it are not in that count.
pub fn map_counts(map: &MapResponse, confirm_after: u32) -> MapCounts {
    let before = u64::from(confirm_after.max(1) - 1);
    let mut c = MapCounts::default();
    let mut seen: Vec<u64> = Vec::new();
    for l in &map.landmarks {
        match l.status {
            LandmarkStatusDto::Provisional => c.provisional += 1,
            LandmarkStatusDto::Confirmed => {
                c.confirmed += 1;
                let total = l.observations + before;
                seen.push(total);
                c.singletons += usize::from(total <= 1);
                c.not_seen_after_confirmation += usize::from(l.observations <= 1);
            }
        }
    }
    seen.sort_unstable();
    c.median_sightings = seen.get(seen.len() / 2).copied().unwrap_or(0);
    c
}

/// Time taken.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Timing {
    /// From creating the session to the last batch's response \[s\].
    pub wall_s: f64,
    /// Of that, waiting for step batches \[s\].
    pub posting_s: f64,
    /// Time in the filter, from `/stats` \[ms\].
    pub server_ms: f64,
    /// `server_ms` per scan: all filter time, the ~9 predictions between scans included \[ms\].
    pub server_ms_per_scan: f64,
    /// Mean filter time per step \[µs\].
    pub server_us_per_step: f64,
    /// Longest single step \[µs\].
    pub server_max_step_us: f64,
    /// Seconds of data per second of wall time.
    pub realtime_factor: f64,
}

/// The JSON report of a replay.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// The dataset folder.
    pub dataset: PathBuf,
    /// The server's base URL.
    pub server: String,
    /// The session's id.
    pub session: String,
    /// Time of the initial pose \[s\].
    pub start: f64,
    /// Seconds of data replayed.
    pub data_seconds: f64,
    /// Steps posted.
    pub steps: usize,
    /// Of those, with a scan.
    pub scans: usize,
    /// Batches posted.
    pub batches: usize,
    /// What happened to the detections before the filter saw them.
    pub detections: DetectionTally,
    /// The filter's sighting counters, from `/stats`.
    pub sightings: SightingCounts,
    /// Mean NIS of the applied sightings (2 when consistent).
    pub nis_mean: Option<f64>,
    /// The final map.
    pub map: MapCounts,
    /// Against GPS.
    pub gps: GpsScore,
    /// The same steps without the scans (odometry alone), against GPS.
    pub dead_reckoning: Option<GpsScore>,
    /// The antenna lever arm the estimate implies.
    pub antenna_fit: Option<AntennaFit>,
    /// The final rear-axle pose.
    pub final_pose: PoseDto,
    /// Time taken.
    pub timing: Timing,
    /// The session's settings as the server resolved them.
    pub config: SessionSpecDto,
}

/// What a replay leaves for plotting.
#[derive(Debug, Clone)]
pub struct Run {
    /// The filter's rear-axle path, from `GET /trajectory`.
    pub path: Truth,
    /// The final map.
    pub map: MapResponse,
    /// The dead-reckoning path, when run.
    pub dead_reckoning: Option<Truth>,
}

/// The whole pose history of session `id`, paged, with the initial pose stamped `start`.
pub async fn trajectory(
    client: &SlamClient,
    id: &str,
    start: f64,
) -> Result<Vec<(f64, Pose2)>, ClientError> {
    let mut out = Vec::new();
    let mut since = None;
    loop {
        let page = client.get_trajectory(id, since, Some(50_000)).await?;
        let Some(last) = page.poses.last() else { break };
        since = Some(last.index);
        out.extend(page.poses.iter().map(|p| {
            (
                p.stamp
                    .unwrap_or(if p.index == 0 { start } else { f64::NAN }),
                Pose2::new(p.x, p.y, p.theta),
            )
        }));
    }
    out.retain(|(t, _)| t.is_finite());
    Ok(out)
}

/// Replays `d` with `config` through `client` and scores it; with `dead_reckoning` also the
/// controls alone in a second session.
pub async fn replay_dataset(
    client: &SlamClient,
    d: &Dataset,
    config: &SessionSpecDto,
    opts: &StepOptions,
    batch: usize,
    dead_reckoning: bool,
) -> Result<(Report, Run), ClientError> {
    let steps = d.steps(opts);
    let run = replay(client, config, &steps.steps, batch).await?;
    let path = Truth::new(trajectory(client, &run.session.id, steps.start).await?);
    let faults = gps::faults(&d.gps);
    let score = score(&path, &d.gps, &faults);
    let (dr_score, dr_path) = if dead_reckoning {
        let blind: Vec<StepDto> = steps
            .steps
            .iter()
            .map(|s| StepDto {
                observations: Vec::new(),
                ..s.clone()
            })
            .collect();
        let mut c = config.clone();
        c.name = Some("victoria park dead reckoning".into());
        let dr = replay(client, &c, &blind, batch.max(5000)).await?;
        let p = Truth::new(trajectory(client, &dr.session.id, steps.start).await?);
        client.delete_session(&dr.session.id).await?;
        (Some(self::score(&p, &d.gps, &faults)), Some(p))
    } else {
        (None, None)
    };
    let confirm_after = run
        .session
        .config
        .landmarks
        .and_then(|l| l.confirm_after)
        .unwrap_or(1);
    let s = &run.stats;
    let data_seconds = run.path.last().map_or(0.0, |p| p.0 - steps.start);
    let wall = run.elapsed.as_secs_f64();
    let final_pose = run.path.last().map_or(d.initial_pose(), |p| p.1);
    let report = Report {
        dataset: d.dir.clone(),
        server: client.base_url().to_string(),
        session: run.session.id.clone(),
        start: steps.start,
        data_seconds,
        steps: steps.steps.len(),
        scans: steps.scans,
        batches: run.batches,
        detections: steps.tally,
        sightings: s.sightings,
        nis_mean: s.nis_mean,
        map: map_counts(&run.map, confirm_after),
        antenna_fit: fit_antenna(&path, &d.gps, &faults),
        gps: score,
        dead_reckoning: dr_score,
        final_pose: final_pose.into(),
        timing: Timing {
            wall_s: wall,
            posting_s: run.posting.as_secs_f64(),
            server_ms: s.timings.apply_total_ms,
            server_ms_per_scan: s.timings.apply_total_ms / steps.scans.max(1) as f64,
            server_us_per_step: s.timings.apply_mean_us,
            server_max_step_us: s.timings.apply_max_us,
            realtime_factor: data_seconds / wall.max(1e-9),
        },
        config: run.session.config.clone(),
    };
    Ok((
        report,
        Run {
            path,
            map: run.map,
            dead_reckoning: dr_path,
        },
    ))
}
