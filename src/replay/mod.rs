//! Replaying recorded datasets through the public API and scoring the result.
//!
//! - [`mrclam`]: the UTIAS MRCLAM datasets: loading and steps (`mod.rs`), default settings
//!   (`settings.rs`), the noise analysis (`analysis.rs`).
//! - [`mrclam_multi`]: all robots of an MRCLAM dataset in one multi-robot session.
//! - [`score`]: ATE, landmark RMSE and pose NEES against ground truth.
//! - [`plot`]: the PNGs: the shared map panel and legend, the MRCLAM figure (`mod.rs`), the
//!   Victoria Park one (`victoria.rs`).
//! - [`victoria`]: Victoria Park: the dataset and its steps without correspondences
//!   (`dataset.rs`), default settings (`settings.rs`), scoring against GPS (`scoring.rs`), the
//!   replay and its report (`report.rs`), the command (`cli.rs`).
//! - [`cli`]: `slamd replay …`: the command line, reports and tables.
//! - `steps` (private): the one step merging of both datasets (commands and sightings on one
//!   clock); `rows`: their numeric tables.
//!
//! This module is a client: it creates a session with [`SlamClient`], posts batches of steps and
//! reads the results back, exactly as any other user of the API would. With no server given it
//! starts one in-process on 127.0.0.1:0 ([`LocalServer`]).

pub mod cli;
pub mod mrclam;
pub mod mrclam_multi;
pub mod plot;
mod rows;
pub mod score;
mod steps;
pub mod victoria;

use std::time::{Duration, Instant};

use tokio::net::TcpListener;
use tokio::sync::oneshot;
use tokio::task::JoinHandle;

use crate::client::{ClientError, SlamClient};
use crate::http::dto::{
    MapResponse, SessionInfo, SessionSpecDto, SightingStatusDto, StatsResponse, StepDto,
};
use crate::server::{serve, ServerConfig};
use crate::slam::Pose2;
use score::PoseSample;

/// A server running inside this process, on an ephemeral loopback port.
#[derive(Debug)]
pub struct LocalServer {
    /// A client for it.
    client: SlamClient,
    /// Dropping or sending stops the server.
    stop: Option<oneshot::Sender<()>>,
    /// The server task.
    handle: JoinHandle<std::io::Result<()>>,
}

impl LocalServer {
    /// Starts a server with `config` on 127.0.0.1:0.
    pub async fn start(config: ServerConfig) -> std::io::Result<Self> {
        let listener = TcpListener::bind("127.0.0.1:0").await?;
        let addr = listener.local_addr()?;
        let (tx, rx) = oneshot::channel::<()>();
        let handle = tokio::spawn(serve(listener, config, async {
            let _ = rx.await;
        }));
        Ok(Self {
            client: SlamClient::new(format!("http://{addr}")),
            stop: Some(tx),
            handle,
        })
    }

    /// A client for it.
    pub fn client(&self) -> &SlamClient {
        &self.client
    }

    /// Stops it and waits for it to finish.
    pub async fn stop(mut self) -> std::io::Result<()> {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
        match (&mut self.handle).await {
            Ok(r) => r,
            Err(e) => Err(std::io::Error::other(e)),
        }
    }
}

/// A sighting the filter refused, as reported in a step's result.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Refused {
    /// The step's stamp \[s\].
    pub stamp: f64,
    /// The landmark named.
    pub landmark: Option<String>,
    /// Its NIS, when tested.
    pub nis: Option<f64>,
    /// Why, as the API's snake_case reason.
    pub reason: Option<String>,
}

/// What a replay produced.
#[derive(Debug, Clone)]
pub struct Replayed {
    /// The session it ran in.
    pub session: SessionInfo,
    /// The pose after every applied step, with the step's stamp.
    pub path: Vec<(f64, Pose2)>,
    /// With a smoother: the smoothed pose of every step, read after the last batch.
    pub smoothed: Option<Vec<(f64, Pose2)>>,
    /// Pose and covariance read after every batch.
    pub samples: Vec<PoseSample>,
    /// Sightings the filter rejected.
    pub refused: Vec<Refused>,
    /// The final map.
    pub map: MapResponse,
    /// The session's counters at the end.
    pub stats: StatsResponse,
    /// Batches posted.
    pub batches: usize,
    /// Time from creating the session to the last batch's response, pose reads included.
    pub elapsed: Duration,
    /// Of that, waiting for `POST …/steps` responses.
    pub posting: Duration,
}

/// A progress line on stderr for long replays, at most every [`Progress::EVERY`]: a run of a
/// minute is not a minute of silence.
pub struct Progress {
    label: String,
    total: usize,
    begin: Instant,
    last: Instant,
}

impl Progress {
    /// How often a line is printed.
    pub const EVERY: Duration = Duration::from_secs(2);

    /// Progress of `total` steps, printed under `label`.
    pub fn new(label: impl Into<String>, total: usize) -> Self {
        let now = Instant::now();
        Self {
            label: label.into(),
            total,
            begin: now,
            last: now,
        }
    }

    /// `done` steps are posted: prints a line if the last one is old enough.
    pub fn update(&mut self, done: usize) {
        if self.last.elapsed() < Self::EVERY {
            return;
        }
        self.last = Instant::now();
        let pct = 100.0 * done as f64 / self.total.max(1) as f64;
        eprintln!(
            "{}: {done} of {} steps ({pct:.0} %), {:.0} s",
            self.label,
            self.total,
            self.begin.elapsed().as_secs_f64()
        );
    }
}

/// Creates a session with `config`, posts `steps` in batches of `batch`, reading the pose and
/// covariance after each, then reads the map and stats. The session is left on the server.
pub async fn replay(
    client: &SlamClient,
    config: &SessionSpecDto,
    steps: &[StepDto],
    batch: usize,
) -> Result<Replayed, ClientError> {
    let begin = Instant::now();
    let created = client.create_session(config).await?;
    let id = created.id.clone();
    let mut path = Vec::with_capacity(steps.len());
    let mut samples = Vec::new();
    let mut refused = Vec::new();
    let mut posting = Duration::ZERO;
    let mut batches = 0;
    let mut progress = Progress::new(
        format!("replay {}", config.name.as_deref().unwrap_or("session")),
        steps.len(),
    );
    for chunk in steps.chunks(batch.max(1)) {
        let t = Instant::now();
        let res = client.post_steps(&id, chunk).await?;
        posting += t.elapsed();
        batches += 1;
        progress.update(path.len() + chunk.len());
        for (sent, got) in chunk.iter().zip(&res.steps) {
            let stamp = sent.stamp.unwrap_or(f64::NAN);
            path.push((stamp, Pose2::from(got.pose)));
            for o in &got.observations {
                if o.status == SightingStatusDto::Rejected {
                    refused.push(Refused {
                        stamp,
                        landmark: o.landmark.as_deref().map(String::from),
                        nis: o.nis,
                        reason: o.reason.and_then(|r| {
                            serde_json::to_value(r)
                                .ok()
                                .and_then(|v| v.as_str().map(str::to_string))
                        }),
                    });
                }
            }
        }
        let pose = client.get_pose(&id).await?;
        samples.push(PoseSample {
            stamp: pose.stamp.unwrap_or(f64::NAN),
            pose: Pose2::new(pose.x, pose.y, pose.theta),
            covariance: nalgebra::Matrix3::from_fn(|r, c| pose.covariance[r][c]),
        });
    }
    let elapsed = begin.elapsed();
    let smoothed = match config.smoother {
        None => None,
        Some(_) => {
            let t = client.get_smoothed_trajectory(&id).await?;
            let pts = t.poses.iter().filter_map(|p| {
                let stamp = p.stamp?;
                Some((stamp, Pose2::new(p.x, p.y, p.theta)))
            });
            Some(pts.collect())
        }
    };
    let map = client.get_map(&id).await?;
    let stats = client.get_stats(&id).await?;
    let session = client.get_session(&id).await?;
    Ok(Replayed {
        session,
        path,
        smoothed,
        samples,
        refused,
        map,
        stats,
        batches,
        elapsed,
        posting,
    })
}
