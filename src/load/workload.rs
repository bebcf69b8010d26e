//! The simulated run every session replays, with its requests prepared before timing.

use std::fmt::Write as _;

use crate::demo::{session_config, step_dto};
use crate::http::dto::{SessionSpecDto, StepDto};
use crate::sim::{Layout, Run, Scenario};
use crate::slam::AssociationMode;

use super::*;

/// The simulated data every session replays, prepared for cheap request building.
#[derive(Debug)]
pub struct Workload {
    /// The session configuration (the run's exact models, known correspondences).
    pub config: SessionSpecDto,
    /// The first lap, posted in one batch before timing.
    pub warmup: Vec<StepDto>,
    /// Each later step as JSON without `seq` and without its opening brace, so a request body
    /// is built by splicing `{"seq":N,` in front.
    pub(super) tails: Vec<String>,
    /// Mean sightings per step over the whole run.
    pub sightings_per_step: f64,
    /// Landmarks in the world.
    pub landmarks: usize,
}

impl Workload {
    /// The load world for `landmarks` landmarks: a loop whose radius grows with the count so
    /// the sightings per step stay about five.
    pub fn scenario(landmarks: usize) -> Scenario {
        let radius = (landmarks as f64 * LANDMARK_SPACING / std::f64::consts::TAU).max(MIN_RADIUS);
        Scenario {
            layout: Layout::Loop {
                radius,
                count: landmarks,
            },
            max_range: Some(MAX_RANGE),
            laps: LAPS,
            ..Scenario::loop_world(SEED)
        }
    }

    /// Simulates and prepares the workload.
    pub fn new(landmarks: usize) -> Result<Workload, LoadError> {
        let run = Self::scenario(landmarks).try_run()?;
        Ok(Self::from_run(&run))
    }

    fn from_run(run: &Run) -> Workload {
        let lap = (run.steps.len() as f64 / LAPS).ceil() as usize;
        // Stamps are left out: the replay wraps around, and a repeated stamp would be a lie.
        let dto = |i: usize| StepDto {
            stamp: None,
            ..step_dto(&run.steps[i], None, true)
        };
        let warmup = (0..lap)
            .map(|i| StepDto {
                seq: Some(i as u64 + 1),
                ..dto(i)
            })
            .collect();
        let tails = (lap..run.steps.len())
            .map(|i| {
                let json = serde_json::to_string(&dto(i)).expect("a step serialises");
                json[1..].to_string()
            })
            .collect();
        let sightings: usize = run
            .steps
            .iter()
            .map(|s| s.sightings.iter().filter(|x| !x.is_clutter()).count())
            .sum();
        Workload {
            config: session_config("load", run, AssociationMode::Known),
            warmup,
            tails,
            sightings_per_step: sightings as f64 / run.steps.len().max(1) as f64,
            landmarks: run.world.landmarks.len(),
        }
    }

    /// The body of a session's `k`-th timed request of `per_batch` steps (seq continues after
    /// the warm-up; the data wraps around the replayed laps).
    pub fn body(&self, k: u64, per_batch: usize) -> String {
        let mut body = String::with_capacity(16 + per_batch * (self.tails[0].len() + 24));
        body.push_str("{\"steps\":[");
        for j in 0..per_batch as u64 {
            let g = k * per_batch as u64 + j;
            let seq = self.warmup.len() as u64 + g + 1;
            if j > 0 {
                body.push(',');
            }
            let _ = write!(body, "{{\"seq\":{seq},");
            body.push_str(&self.tails[(g % self.tails.len() as u64) as usize]);
        }
        body.push_str("]}");
        body
    }
}
