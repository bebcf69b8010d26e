//! Random worlds nobody designed (issue #16): many seeds of a scattered world, each run with
//! known correspondences and then without names, scored **in the user's frame**.
//!
//! The world ([`WorldSpec`], defaults as the issue measured them): 40 landmarks uniform in a
//! 30 m × 30 m square with no minimum spacing (pairs closer than the sensor can separate
//! happen), a robot once round a 10 m-radius circle in 400 steps at 10 Hz, a velocity model
//! with α = (0.01, 0.002, 0.002, 0.01), σr = 0.1 m, σφ = 0.02 rad, 8 m range over a 180°
//! field of view, clutter Poisson 1 per scan uniform in the field of view, 5 % missed
//! detections, the start pose known to 1 cm and 0.01 rad.
//!
//! Scoring ([`score_map`]), unlike [`super::eval`] (which ties each landmark to the sighting
//! that created it and aligns the map first; both are kept):
//!
//! - each true landmark takes its closest confirmed map landmark within [`MATCH_RADIUS`], one
//!   to one (closest pairs first); confirmed landmarks left over are **spurious**;
//! - **missed**: true landmarks matched in the known run (which gets no clutter) but not in
//!   the unknown one;
//! - **map RMSE raw**: over the matched landmarks, in the frame of the known start pose, with
//!   no alignment (that frame is the user's); the aligned figure is reported beside it;
//! - **in ellipse**: the share of matched landmarks whose true position is inside their 95 %
//!   ellipse (Mahalanobis d² ≤ χ²₂(0.95)), and the mean pose NEES along the path.
//!
//! A world **passes** when, without names: spurious < 2 % of the map, missed < 5 % of the
//! known run's matches, raw map RMSE ≤ 1.25× the known run's, and ≥ 85 % of landmarks inside
//! their ellipse. `slamd eval random-worlds` runs the distribution.
//!
//! Two references say how much of that chance alone decides: [`ellipse_miss_chance`], how often
//! a filter whose covariance is exactly right misses the ellipse target in a world (its
//! landmarks' errors are correlated, so about one world in ten), and the **thinned named run**,
//! the named run with [`THINNED_SHARE`] of its sightings dropped at random, held to the same
//! four targets ([`WorldResult::meets_targets`]).

use std::f64::consts::{PI, TAU};

use nalgebra::{Matrix3, Vector2, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

mod chance;
mod cli;
mod diagnosis;

pub use chance::{ellipse_miss_chance, CHANCE_SAMPLES};
pub use cli::{run_cli, RandomWorldsArgs};
pub use diagnosis::{diagnose, trace, Diagnosis};

use super::eval::{align_se2, rmse};
use super::run::Run;
use super::scenario::Scenario;
use super::world::{Layout, World};
use crate::slam::{
    AssociationMode, Control, EkfSlam, FilterConfig, MotionModel, MotionNoise, SensorModel,
};

/// A true landmark and a map landmark further apart than this are not the same \[m\].
pub const MATCH_RADIUS: f64 = 1.0;

/// The targets a world must meet to pass.
pub const MAX_SPURIOUS: f64 = 0.02;
/// Missed landmarks, as a share of the known run's matches.
pub const MAX_MISSED: f64 = 0.05;
/// Raw map RMSE over the known-correspondence run's.
pub const MAX_RMSE_RATIO: f64 = 1.25;
/// Share of matched landmarks inside their 95 % ellipse.
pub const MIN_IN_ELLIPSE: f64 = 0.85;

/// Share of the named run's sightings the *thinned* named run drops at random: a reference for
/// how far the raw RMSE moves when a filter with the right names misses a few sightings, as
/// any run without names does (ambiguous drops, sightings lost to a neighbour).
pub const THINNED_SHARE: f64 = 0.01;

/// The kind of world to draw seeds of.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WorldSpec {
    /// Landmarks, uniform in the square.
    pub landmarks: usize,
    /// Half the side of the square \[m\].
    pub half_extent: f64,
    /// Radius of the robot's circular path \[m\].
    pub radius: f64,
    /// Steps for one lap.
    pub steps: usize,
    /// Laps of the loop to drive (the world drives one).
    pub laps: f64,
    /// Time per step \[s\].
    pub dt: f64,
    /// Thrun's α1..α4 of the velocity model.
    pub alphas: [f64; 4],
    /// σr \[m\].
    pub range_std: f64,
    /// σφ \[rad\].
    pub bearing_std: f64,
    /// Sensor range \[m\].
    pub max_range: f64,
    /// Full field of view \[rad\].
    pub fov: f64,
    /// Mean false sightings per scan (Poisson, uniform in the field of view).
    pub clutter_rate: f64,
    /// Probability that a visible landmark is not reported.
    pub miss_prob: f64,
    /// Standard deviation of the start pose the filter is given, on x and y \[m\] and θ \[rad\].
    pub start_std: f64,
    /// How true and map landmarks are paired for scoring.
    pub matching: Matching,
    /// A systematic odometry error, as real robots have (MRCLAM's overstate distance by 3-8 %
    /// and turn by 0-9 %): each world reports its translational and rotational velocities
    /// scaled by `1 + ε`, with `ε_v` and `ε_ω` drawn uniformly in ±this (the same odometry for
    /// every run of the world). 0, the world: the odometry is the commanded velocity.
    pub odometry_error: f64,
}

/// How [`score_map`] pairs true landmarks with map landmarks (one to one, within
/// [`MATCH_RADIUS`] either way).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Matching {
    /// Closest pairs first (the wording: each true landmark takes its closest map
    /// landmark). Where two landmarks closer than the map's displacement both have a name,
    /// one truth may take the other's name and leave its own name spurious.
    #[default]
    #[value(help = "closest pairs first (the issue's wording)")]
    Closest,
    /// As many pairs as possible, then the smallest total distance (an optimal assignment): a
    /// map that has every landmark once, displaced, has no spurious landmark.
    #[value(help = "as many pairs as possible, then the smallest total distance")]
    Maximal,
}

impl Default for WorldSpec {
    fn default() -> Self {
        Self {
            landmarks: 40,
            half_extent: 15.0,
            radius: 10.0,
            steps: 400,
            laps: 1.0,
            dt: 0.1,
            alphas: [0.01, 0.002, 0.002, 0.01],
            range_std: 0.1,
            bearing_std: 0.02,
            max_range: 8.0,
            fov: PI,
            clutter_rate: 1.0,
            miss_prob: 0.05,
            start_std: 0.01,
            matching: Matching::Closest,
            odometry_error: 0.0,
        }
    }
}

impl WorldSpec {
    /// The scenario of world `seed`.
    pub fn scenario(&self, seed: u64) -> Scenario {
        Scenario {
            seed,
            world_seed: None,
            layout: Layout::Scattered {
                count: self.landmarks,
                half_extent: self.half_extent,
                radius: self.radius,
            },
            signature_classes: 0,
            motion: MotionModel::Velocity,
            noise: MotionNoise {
                alphas: self.alphas,
                pose_noise: Matrix3::zeros(),
            },
            sensor: SensorModel {
                range_std: self.range_std,
                range_std_per_m: 0.0,
                bearing_std: self.bearing_std,
                offset: crate::slam::Pose2::default(),
            },
            max_range: Some(self.max_range),
            min_range: 0.3,
            fov: self.fov,
            miss_prob: self.miss_prob,
            clutter_rate: self.clutter_rate,
            observe_every: 1,
            dt: self.dt,
            speed: TAU * self.radius / (self.steps as f64 * self.dt),
            laps: self.laps,
            lookahead: 2.0,
            max_steps: Some((self.steps as f64 * self.laps).round() as usize),
        }
    }

    /// World `seed` driven: its scenario's run, with the odometry's systematic error
    /// ([`WorldSpec::odometry_error`]) applied to what the filters are given.
    pub fn run(&self, seed: u64) -> Run {
        let mut run = self.scenario(seed).run();
        let (scale_v, scale_w) = self.odometry_scales(seed);
        if (scale_v, scale_w) != (1.0, 1.0) {
            for st in &mut run.steps {
                if let Control::Velocity { v, w, .. } = &mut st.control {
                    *v *= scale_v;
                    *w *= scale_w;
                }
            }
        }
        run
    }

    /// The factors world `seed`'s odometry reports its velocities with, `(1 + ε_v, 1 + ε_ω)`.
    pub fn odometry_scales(&self, seed: u64) -> (f64, f64) {
        if self.odometry_error == 0.0 {
            return (1.0, 1.0);
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6f64_6f6d);
        let e = self.odometry_error;
        (1.0 + rng.gen_range(-e..=e), 1.0 + rng.gen_range(-e..=e))
    }

    /// The start pose's covariance the filter is given.
    pub fn start_covariance(&self) -> Matrix3<f64> {
        Matrix3::from_diagonal(&Vector3::repeat(self.start_std * self.start_std))
    }
}

/// A run's map and path, scored in the user's frame.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct MapScore {
    /// Confirmed map landmarks at the end.
    pub confirmed: usize,
    /// Of those, matched one to one with a true landmark within [`MATCH_RADIUS`].
    pub matched: usize,
    /// Confirmed landmarks matched to no true landmark.
    pub spurious: usize,
    /// Map RMSE over the matched landmarks, no alignment \[m\].
    pub rmse_raw: f64,
    /// The same after the SE(2) alignment that minimises it \[m\].
    pub rmse_aligned: f64,
    /// Share of matched landmarks whose truth is inside their 95 % ellipse.
    pub in_ellipse: f64,
    /// The probability that this map would be under [`MIN_IN_ELLIPSE`] even if its errors were
    /// distributed as the filter's joint covariance of the matched landmarks says
    /// ([`ellipse_miss_chance`]): the target's chance of failing a consistent filter here.
    pub ellipse_miss_chance: f64,
    /// Mean pose NEES (3 dof) along the path.
    pub pose_nees: f64,
    /// Position RMSE along the path, no alignment \[m\].
    pub pose_rmse_raw: f64,
    /// Landmarks in the filter's state at the end: the confirmed ones and the tentative ones,
    /// dormant anchors included (what the state's size, and each step's cost, grow with); set
    /// by [`run_filter`], 0 from [`score_map`] alone.
    pub state_landmarks: usize,
    /// Of those, dormant anchors.
    pub dormant: usize,
    /// The matches: (index of the true landmark in the world, map landmark's slot).
    #[serde(skip)]
    pub matches: Vec<(usize, usize)>,
}

/// One world: its known and unknown runs and the comparison the targets are stated in.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WorldResult {
    /// The world's seed.
    pub seed: u64,
    /// The closest pair of true landmarks \[m\].
    pub closest_pair: f64,
    /// Known correspondences, no clutter.
    pub known: MapScore,
    /// No names, with clutter.
    pub unknown: MapScore,
    /// True landmarks matched in the known run and not in the unknown one.
    pub missed: usize,
    /// The named run with [`THINNED_SHARE`] of its sightings dropped at random: what the
    /// targets make of a filter with the right names that misses a few sightings (their chance
    /// floor, see the README).
    pub thinned: MapScore,
}

impl WorldResult {
    /// `spurious / confirmed` of the unknown run.
    pub fn spurious_rate(&self) -> f64 {
        ratio(self.unknown.spurious, self.unknown.confirmed)
    }

    /// `missed / known.matched`.
    pub fn missed_rate(&self) -> f64 {
        ratio(self.missed, self.known.matched)
    }

    /// Raw map RMSE of the unknown run over the known run's.
    pub fn rmse_ratio(&self) -> f64 {
        rmse_over(&self.unknown, &self.known)
    }

    /// Raw map RMSE of the thinned named run over the full named run's.
    pub fn thinned_ratio(&self) -> f64 {
        rmse_over(&self.thinned, &self.known)
    }

    /// Whether the unknown run meets every target.
    pub fn passes(&self) -> bool {
        self.meets_targets(&self.unknown)
    }

    /// Whether `run`, held to this world's named run, meets every target.
    pub fn meets_targets(&self, run: &MapScore) -> bool {
        ratio(run.spurious, run.confirmed) < MAX_SPURIOUS
            && ratio(missed_between(&self.known, run), self.known.matched) < MAX_MISSED
            && rmse_over(run, &self.known) <= MAX_RMSE_RATIO
            && run.in_ellipse >= MIN_IN_ELLIPSE
    }
}

/// Raw map RMSE of `run` over `reference`'s.
fn rmse_over(run: &MapScore, reference: &MapScore) -> f64 {
    if reference.rmse_raw > 0.0 {
        run.rmse_raw / reference.rmse_raw
    } else {
        f64::INFINITY
    }
}

/// True landmarks `known` matched and `run` did not.
fn missed_between(known: &MapScore, run: &MapScore) -> usize {
    known
        .matches
        .iter()
        .filter(|(t, _)| !run.matches.iter().any(|(u, _)| u == t))
        .count()
}

fn ratio(a: usize, b: usize) -> f64 {
    if b == 0 {
        0.0
    } else {
        a as f64 / b as f64
    }
}

/// Runs world `seed` of `spec` with known correspondences and with `mode`, under the
/// configuration `configure` makes of the scenario's matched one (for levers; pass
/// `|_, c| c` for the defaults).
pub fn evaluate(
    spec: &WorldSpec,
    seed: u64,
    mode: AssociationMode,
    configure: impl Fn(AssociationMode, FilterConfig) -> FilterConfig,
) -> WorldResult {
    let scenario = spec.scenario(seed);
    let run = spec.run(seed);
    let start_cov = spec.start_covariance();
    let known_config = configure(
        AssociationMode::Known,
        scenario.filter_config(AssociationMode::Known),
    );
    let thinned = run_filter(
        &run,
        known_config.clone(),
        start_cov,
        Sightings::NamedThinned(THINNED_SHARE),
        spec.matching,
    );
    let known = run_filter(
        &run,
        known_config,
        start_cov,
        Sightings::Named,
        spec.matching,
    );
    let unknown = run_filter(
        &run,
        configure(mode, scenario.filter_config(mode)),
        start_cov,
        Sightings::Anonymous,
        spec.matching,
    );
    WorldResult {
        seed,
        closest_pair: closest_pair(&run.world),
        missed: missed_between(&known, &unknown),
        known,
        unknown,
        thinned,
    }
}

/// The filter's map as it is scored: its confirmed landmarks (a tentative one, in the state
/// but not yet confirmed, is not part of the map).
pub(crate) fn confirmed_map(f: &EkfSlam) -> Vec<MapLandmark> {
    let tentative = f.tentative_slots();
    (0..f.landmarks().len())
        .filter(|&slot| !tentative[slot])
        .map(|slot| MapLandmark {
            position: f.landmark_position(slot),
            slot,
        })
        .collect()
}

/// What a run is given of each scan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Sightings {
    /// The true landmarks' sightings, named.
    Named,
    /// The same with this share dropped at random (seeded by the world).
    NamedThinned(f64),
    /// Every sighting, clutter included, without names.
    Anonymous,
}

/// Runs a filter over `run`, given `sightings` of each scan, from the true start pose, and
/// scores it under `matching`.
pub fn run_filter(
    run: &Run,
    config: FilterConfig,
    start_cov: Matrix3<f64>,
    sightings: Sightings,
    matching: Matching,
) -> MapScore {
    let robot = run.config.robot_model();
    let mut f = EkfSlam::new(config, &[(robot, run.initial, start_cov)]);
    let (mut nees, mut se) = (0.0, 0.0);
    let mut thinning = ChaCha8Rng::seed_from_u64(run.config.seed ^ 0x7468_696e);
    for (st, truth) in run.steps.iter().zip(&run.truth) {
        let mut obs = st.observations(sightings != Sightings::Anonymous, false);
        if let Sightings::NamedThinned(share) = sightings {
            obs.retain(|_| thinning.gen::<f64>() >= share);
        }
        f.step(0, Some(&st.control), &obs, &[])
            .expect("simulated input is valid");
        nees += f.pose_nees(0, truth);
        let p = f.robot_pose(0);
        se += (p.x - truth.x).powi(2) + (p.y - truth.y).powi(2);
    }
    let n = run.steps.len().max(1) as f64;
    let landmarks = confirmed_map(&f);
    let mut score = score_map(&run.world, &landmarks, matching, |slot, truth| {
        f.landmark_nees(slot, truth)
    });
    score.pose_nees = nees / n;
    score.pose_rmse_raw = (se / n).sqrt();
    score.state_landmarks = f.landmarks().len();
    score.dormant = f.provisional().iter().filter(|p| p.dormant).count();
    let columns: Vec<usize> = score
        .matches
        .iter()
        .flat_map(|&(_, slot)| {
            let o = f.layout().landmark(slot);
            [o, o + 1]
        })
        .collect();
    score.ellipse_miss_chance = ellipse_miss_chance(
        &f.state().block(&columns),
        MIN_IN_ELLIPSE,
        CHANCE_SAMPLES,
        run.config.seed,
    );
    score
}

/// A confirmed landmark of a map, for [`score_map`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MapLandmark {
    /// Its estimated position.
    pub position: Vector2<f64>,
    /// Its index, passed back to the NEES function.
    pub slot: usize,
}

/// Matches `landmarks` one to one with `world`'s (within [`MATCH_RADIUS`], by `matching`)
/// and scores the map; `nees(slot, truth)` is a landmark's Mahalanobis d² of the truth under
/// its marginal.
pub fn score_map(
    world: &World,
    landmarks: &[MapLandmark],
    matching: Matching,
    nees: impl Fn(usize, &Vector2<f64>) -> f64,
) -> MapScore {
    let truths: Vec<Vector2<f64>> = world.landmarks.iter().map(|l| l.position()).collect();
    let mut pairs: Vec<(f64, usize, usize)> = Vec::new();
    for (t, truth) in truths.iter().enumerate() {
        for (m, lm) in landmarks.iter().enumerate() {
            let d = (lm.position - truth).norm();
            if d <= MATCH_RADIUS {
                pairs.push((d, t, m));
            }
        }
    }
    let matched = match matching {
        Matching::Closest => closest_first(truths.len(), landmarks.len(), pairs),
        Matching::Maximal => {
            let triples: Vec<(usize, usize, f64)> =
                pairs.iter().map(|&(d, t, m)| (t, m, d)).collect();
            let (chosen, _) = crate::slam::association::optimal_assignment(
                truths.len(),
                &triples,
                MATCH_RADIUS,
                &mut crate::slam::association::Budget::new(u64::MAX),
            );
            let mut matched: Vec<(usize, usize)> = chosen
                .iter()
                .enumerate()
                .filter_map(|(t, m)| m.map(|m| (t, m)))
                .collect();
            // In the order closest-first lists them (the order of the matches is reported).
            let d = |&(t, m): &(usize, usize)| (landmarks[m].position - truths[t]).norm();
            matched.sort_by(|a, b| d(a).total_cmp(&d(b)));
            matched
        }
    };
    let gate = crate::slam::chi2::quantile(0.95, 2);
    let pairs: Vec<(Vector2<f64>, Vector2<f64>)> = matched
        .iter()
        .map(|&(t, m)| (landmarks[m].position, truths[t]))
        .collect();
    let inside = matched
        .iter()
        .filter(|&&(t, m)| nees(landmarks[m].slot, &truths[t]) <= gate)
        .count();
    let align = align_se2(&pairs);
    MapScore {
        confirmed: landmarks.len(),
        matched: matched.len(),
        spurious: landmarks.len() - matched.len(),
        rmse_raw: rmse(&pairs, &(nalgebra::Matrix2::identity(), Vector2::zeros())),
        rmse_aligned: rmse(&pairs, &align),
        in_ellipse: ratio(inside, matched.len()),
        ellipse_miss_chance: f64::NAN,
        pose_nees: 0.0,
        pose_rmse_raw: 0.0,
        state_landmarks: 0,
        dormant: 0,
        matches: matched
            .iter()
            .map(|&(t, m)| (t, landmarks[m].slot))
            .collect(),
    }
}

/// Closest `(distance, truth, map)` pairs first, each truth and map landmark at most once.
fn closest_first(
    truths: usize,
    landmarks: usize,
    mut pairs: Vec<(f64, usize, usize)>,
) -> Vec<(usize, usize)> {
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (mut truth_taken, mut map_taken) = (vec![false; truths], vec![false; landmarks]);
    let mut matched = Vec::new();
    for (_, t, m) in pairs {
        if !truth_taken[t] && !map_taken[m] {
            truth_taken[t] = true;
            map_taken[m] = true;
            matched.push((t, m));
        }
    }
    matched
}

/// The distance between the two closest true landmarks [m].
fn closest_pair(world: &World) -> f64 {
    let p: Vec<Vector2<f64>> = world.landmarks.iter().map(|l| l.position()).collect();
    let mut best = f64::INFINITY;
    for i in 0..p.len() {
        for j in i + 1..p.len() {
            best = best.min((p[i] - p[j]).norm());
        }
    }
    best
}

/// The `q`-quantile of `values` (nearest rank; NaN for none).
fn quantile(values: &mut [f64], q: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    values.sort_by(f64::total_cmp);
    let k = ((q * values.len() as f64).ceil() as usize).clamp(1, values.len());
    values[k - 1]
}

/// [`evaluate`] with the default configuration over `seeds`, on every core.
pub fn evaluate_all(spec: &WorldSpec, seeds: &[u64], mode: AssociationMode) -> Vec<WorldResult> {
    evaluate_all_with(spec, seeds, mode, &|_, c| c)
}

/// [`evaluate`] over `seeds` under `configure`, on every core.
pub fn evaluate_all_with(
    spec: &WorldSpec,
    seeds: &[u64],
    mode: AssociationMode,
    configure: &(dyn Fn(AssociationMode, FilterConfig) -> FilterConfig + Sync),
) -> Vec<WorldResult> {
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let chunk = seeds.len().div_ceil(threads).max(1);
    std::thread::scope(|scope| {
        let handles: Vec<_> = seeds
            .chunks(chunk)
            .map(|part| {
                scope.spawn(move || {
                    part.iter()
                        .map(|&seed| evaluate(spec, seed, mode, configure))
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().expect("a world panicked"))
            .collect()
    })
}

/// One line: worlds passing, and the median and 90th percentile of each figure.
pub fn summary(results: &[WorldResult]) -> String {
    let figure = |f: &dyn Fn(&WorldResult) -> f64| {
        let mut v: Vec<f64> = results.iter().map(f).collect();
        (quantile(&mut v, 0.5), quantile(&mut v, 0.9))
    };
    let low = |f: &dyn Fn(&WorldResult) -> f64| {
        let mut v: Vec<f64> = results.iter().map(f).collect();
        (quantile(&mut v, 0.5), quantile(&mut v, 0.1))
    };
    let passed = results.iter().filter(|r| r.passes()).count();
    let meet = |f: &dyn Fn(&WorldResult) -> bool| results.iter().filter(|r| f(r)).count();
    let criteria = format!(
        "spurious {}, missed {}, RMSE ratio {}, in ellipse {}",
        meet(&|r| r.spurious_rate() < MAX_SPURIOUS),
        meet(&|r| r.missed_rate() < MAX_MISSED),
        meet(&|r| r.rmse_ratio() <= MAX_RMSE_RATIO),
        meet(&|r| r.unknown.in_ellipse >= MIN_IN_ELLIPSE),
    );
    let ratio = figure(&|r| r.rmse_ratio());
    let spurious = figure(&|r| r.spurious_rate());
    let missed = figure(&|r| r.missed_rate());
    let inside = low(&|r| r.unknown.in_ellipse);
    let inside_known = low(&|r| r.known.in_ellipse);
    let nees = figure(&|r| r.unknown.pose_nees);
    let most = |f: &dyn Fn(&WorldResult) -> usize| results.iter().map(f).max().unwrap_or(0);
    let chance = |f: &dyn Fn(&WorldResult) -> f64| {
        results
            .iter()
            .map(f)
            .filter(|p| p.is_finite())
            .fold(0.0, |a, p| a + p)
    };
    format!(
        "{passed}/{} worlds pass ({criteria} meet that target); raw RMSE ratio median {:.2} p90 {:.2}; spurious median {:.1} % \
         p90 {:.1} %; missed median {:.1} % p90 {:.1} %; in 95 % ellipse median {:.0} % p10 {:.0} % \
         (known run: {:.0} %, p10 {:.0} %); a filter whose covariance is exactly right misses the ellipse target by \
         chance in {:.1} of these worlds ({:.1} with the known run's), and the known run with {:.0} % of its sightings \
         dropped at random is over {MAX_RMSE_RATIO}× its own raw RMSE in {} and meets all four targets in {}; \
         pose NEES median {:.1} p90 {:.1}; at most {} landmarks in the state at the end, {} of them dormant",
        results.len(),
        ratio.0,
        ratio.1,
        100.0 * spurious.0,
        100.0 * spurious.1,
        100.0 * missed.0,
        100.0 * missed.1,
        100.0 * inside.0,
        100.0 * inside.1,
        100.0 * inside_known.0,
        100.0 * inside_known.1,
        chance(&|r| r.unknown.ellipse_miss_chance),
        chance(&|r| r.known.ellipse_miss_chance),
        100.0 * THINNED_SHARE,
        meet(&|r| r.thinned_ratio() > MAX_RMSE_RATIO),
        meet(&|r| r.meets_targets(&r.thinned)),
        nees.0,
        nees.1,
        most(&|r| r.unknown.state_landmarks),
        most(&|r| r.unknown.dormant),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::slam::{Initiation, LandmarkPolicy};

    fn lm(x: f64, y: f64, slot: usize) -> MapLandmark {
        MapLandmark {
            position: Vector2::new(x, y),
            slot,
        }
    }

    /// A world's odometry error is drawn once for it, within its bound, and scales what every
    /// step reports; the true motion and the sightings are the world's without it.
    #[test]
    fn a_systematic_odometry_error_scales_every_control_of_a_world_alike() {
        let clean = WorldSpec::default();
        let biased = WorldSpec {
            odometry_error: 0.05,
            ..WorldSpec::default()
        };
        assert_eq!(clean.odometry_scales(7), (1.0, 1.0));
        let (a, b) = (clean.run(7), biased.run(7));
        let (sv, sw) = biased.odometry_scales(7);
        assert!((0.95..=1.05).contains(&sv) && (0.95..=1.05).contains(&sw));
        assert!(sv != 1.0 && sw != 1.0 && sv != sw);
        assert_eq!(
            biased.odometry_scales(7),
            (sv, sw),
            "a world's error is its own"
        );
        assert_ne!(
            biased.odometry_scales(8),
            (sv, sw),
            "and another world's another"
        );
        // The world and the robot's true motion are the same; only what it reports differs.
        assert_eq!(a.truth, b.truth);
        assert_eq!(a.steps.len(), b.steps.len());
        for (x, y) in a.steps.iter().zip(&b.steps) {
            let (
                Control::Velocity { v, w, dt },
                Control::Velocity {
                    v: bv,
                    w: bw,
                    dt: bdt,
                },
            ) = (x.control, y.control)
            else {
                panic!("the random worlds drive the velocity model");
            };
            assert_eq!((bv, bw, bdt), (v * sv, w * sw, dt));
            assert_eq!(x.sightings.len(), y.sightings.len());
        }
    }

    /// The online calibration against the odometry error the world drew (an independent
    /// reference: the filter is never told it). With the right names, each world's estimated
    /// linear scale ends within 3σ of `1/s_v − 1` (what corrects a reported `v·s_v`), its σ a
    /// fraction of the prior's, and the sign right wherever the error is over 2σ.
    #[test]
    fn online_calibration_finds_each_worlds_odometry_scale() {
        let spec = WorldSpec {
            odometry_error: 0.05,
            clutter_rate: 0.0,
            ..WorldSpec::default()
        };
        let mut signed = 0;
        for seed in 1..=8 {
            let scenario = spec.scenario(seed);
            let run = spec.run(seed);
            let mut config = scenario.filter_config(AssociationMode::Known);
            let calibration = crate::slam::OdometryCalibration::default_for(&MotionModel::Velocity);
            config.calibration = Some(calibration);
            let robot = scenario.robot_model();
            let mut f = EkfSlam::new(config, &[(robot, run.initial, spec.start_covariance())]);
            for st in &run.steps {
                f.step(0, Some(&st.control), &st.observations_known(), &[])
                    .unwrap();
            }
            let (c, p) = f.calibration(0).expect("calibration on");
            let (sv, _) = spec.odometry_scales(seed);
            let truth = 1.0 / sv - 1.0;
            let sigma = p[(0, 0)].sqrt();
            assert!(
                (c[0] - truth).abs() < 3.0 * sigma,
                "seed {seed}: ε_v {:.4} ± {sigma:.4}, truth {truth:.4}",
                c[0]
            );
            assert!(
                sigma < 0.25 * calibration.prior_std[0],
                "seed {seed}: σ {sigma}"
            );
            if truth.abs() > 2.0 * sigma {
                assert_eq!(c[0].signum(), truth.signum(), "seed {seed}");
                signed += 1;
            }
        }
        assert!(
            signed >= 4,
            "only {signed} of 8 worlds had an error the filter could resolve"
        );
    }

    /// Closest pairs first, one to one: L0 takes m1 (0.05 m), L1 then m3 (0.3 m) before m0
    /// (0.4 m); m0, between the two, and m2, beyond the radius, are spurious.
    #[test]
    fn matching_is_one_to_one_closest_first_within_the_radius() {
        let world = World::from_points(&[(0.0, 0.0), (1.0, 0.0), (10.0, 10.0)], 0);
        let map = [
            lm(0.6, 0.0, 0),
            lm(0.05, 0.0, 1),
            lm(10.0, 11.5, 2),
            lm(1.3, 0.0, 3),
        ];
        let s = score_map(&world, &map, Matching::Closest, |slot, _| {
            if slot == 1 {
                1.0
            } else {
                9.0
            }
        });
        assert_eq!(s.matched, 2);
        assert_eq!(s.spurious, 2);
        assert_eq!(s.matches, vec![(0, 1), (1, 3)]);
        let rmse = ((0.05f64.powi(2) + 0.3f64.powi(2)) / 2.0).sqrt();
        assert!((s.rmse_raw - rmse).abs() < 1e-12, "{}", s.rmse_raw);
        assert!((s.in_ellipse - 0.5).abs() < 1e-12);
    }

    /// Two neighbours 0.8 m apart, both mapped 0.6 m off in the same direction: closest pairs
    /// first give the left truth the right one's name (0.2 m) and leave the left name
    /// spurious; the maximal matching pairs each with its own name.
    #[test]
    fn maximal_matching_pairs_a_displaced_pair_with_its_own_names() {
        let world = World::from_points(&[(0.0, 0.0), (0.8, 0.0)], 0);
        let map = [lm(-0.6, 0.0, 0), lm(0.2, 0.0, 1)];
        let closest = score_map(&world, &map, Matching::Closest, |_, _| 0.0);
        assert_eq!((closest.matched, closest.spurious), (1, 1));
        assert_eq!(closest.matches, vec![(0, 1)]);
        let maximal = score_map(&world, &map, Matching::Maximal, |_, _| 0.0);
        assert_eq!((maximal.matched, maximal.spurious), (2, 0));
        assert_eq!(maximal.matches, vec![(0, 0), (1, 1)]);
        assert!(
            (maximal.rmse_raw - 0.6).abs() < 1e-12,
            "{}",
            maximal.rmse_raw
        );
    }

    /// The raw RMSE sees a rotated map; the aligned one does not.
    #[test]
    fn raw_rmse_is_in_the_users_frame_and_aligned_forgives_the_gauge() {
        let pts = [(3.0, 0.0), (0.0, 4.0), (-5.0, 1.0), (2.0, -6.0)];
        let world = World::from_points(&pts, 0);
        let th: f64 = 0.05;
        let map: Vec<MapLandmark> = pts
            .iter()
            .enumerate()
            .map(|(i, &(x, y))| lm(th.cos() * x - th.sin() * y, th.sin() * x + th.cos() * y, i))
            .collect();
        let s = score_map(&world, &map, Matching::Closest, |_, _| 0.0);
        assert_eq!(s.matched, 4);
        assert!(s.rmse_raw > 0.1, "{}", s.rmse_raw);
        assert!(s.rmse_aligned < 1e-9, "{}", s.rmse_aligned);
    }

    /// Tentative initiation (the session default: every sighting of a new feature used,
    /// duplicates merged, a clutter estimate in the gate) maps these worlds closer to the
    /// known-correspondence run than the chapter's provisional list, in the user's frame, on the
    /// same seeds: measured 1.03 against 1.20 for the median raw RMSE ratio over seeds 1–8, 6
    /// worlds passing against 3.
    #[test]
    fn tentative_initiation_maps_closer_to_the_known_run_than_the_provisional_list() {
        let spec = WorldSpec::default();
        let seeds: Vec<u64> = (1..=8).collect();
        let provisional = |m: AssociationMode, mut c: FilterConfig| {
            c.landmarks.initiation = Initiation::Provisional;
            c.landmarks.confirm_after =
                LandmarkPolicy::default_confirm_after(m, Initiation::Provisional);
            c
        };
        let base = evaluate_all_with(&spec, &seeds, AssociationMode::Nearest, &provisional);
        let new = evaluate_all(&spec, &seeds, AssociationMode::Nearest);
        let median = |r: &[WorldResult]| {
            let mut v: Vec<f64> = r.iter().map(WorldResult::rmse_ratio).collect();
            quantile(&mut v, 0.5)
        };
        let passed = |r: &[WorldResult]| r.iter().filter(|w| w.passes()).count();
        assert!(
            median(&new) <= 1.05 && median(&new) + 0.1 < median(&base),
            "median raw RMSE ratio: tentative {:.3}, provisional {:.3}",
            median(&new),
            median(&base)
        );
        assert!(
            passed(&new) >= 6 && passed(&new) >= passed(&base) + 3,
            "{}\n{}",
            summary(&new),
            summary(&base)
        );
        // The known runs are the same filter either way (initiation only acts without names).
        for (a, b) in base.iter().zip(&new) {
            assert_eq!(a.known, b.known, "seed {}", a.seed);
        }
    }

    /// JCBB with the session defaults passes as many of seeds 1–8 as its joint gate allows:
    /// measured 5 (seeds 3, 7 and 8 fail), against 4 when the joint gate did not carry the
    /// clutter-aware widening of its pairings' individual gates (a pairing accepted
    /// individually past the fixed gate was then dropped as ambiguous when it was the scan's
    /// only one).
    #[test]
    fn jcbb_passes_five_of_the_first_eight_worlds() {
        let seeds: Vec<u64> = (1..=8).collect();
        let results = evaluate_all(&WorldSpec::default(), &seeds, AssociationMode::Jcbb);
        let passed = results.iter().filter(|w| w.passes()).count();
        assert!(passed >= 5, "{}", summary(&results));
    }

    /// The iterated update without names, on the worlds where undamped Gauss-Newton lost the
    /// robot (pose NEES 401, 469, 142 and 1114; seed 4: a sighting 0.31 m from the robot threw
    /// it 5.9 m; seed 5, damped but gated on the prior's NIS: a clutter return taken by a
    /// feature dragged it 8 m): damped and gated on its cost at the answer, it keeps each one
    /// consistent and maps no spurious landmark.
    #[test]
    fn the_iterated_update_keeps_the_robot_where_gauss_newton_lost_it() {
        let iterated = |m: AssociationMode, mut c: FilterConfig| {
            if m != AssociationMode::Known {
                c.update = crate::slam::UpdateOrder::Iterated;
            }
            c
        };
        for seed in [4, 5, 16, 23] {
            let w = evaluate(
                &WorldSpec::default(),
                seed,
                AssociationMode::Nearest,
                iterated,
            );
            let u = &w.unknown;
            assert!(
                u.pose_nees < 6.0 && u.spurious == 0,
                "seed {seed}: pose NEES {:.1}, {} spurious",
                u.pose_nees,
                u.spurious
            );
        }
    }

    /// A long session in heavy clutter (seed 48, clutter 3, five laps): a clutter return inside
    /// the uncertain robot's wide gate, matched to a landmark mapped at the lap's start, closed
    /// the loop at the wrong place at step 349, and the filter diverged (pose NEES 3784 and 132
    /// spurious landmarks in nearest, 3977 and 89 in jcbb). Held until a second sighting
    /// confirms it, the closure waits for the landmark itself; and the dormant anchors the
    /// clutter leaves stay within their limit.
    #[test]
    fn a_long_session_in_heavy_clutter_closes_no_loop_on_clutter() {
        let spec = WorldSpec {
            clutter_rate: 3.0,
            laps: 5.0,
            ..WorldSpec::default()
        };
        for mode in [AssociationMode::Nearest, AssociationMode::Jcbb] {
            let w = evaluate(&spec, 48, mode, |_, c| c);
            let u = &w.unknown;
            assert!(
                u.pose_nees < 6.0 && u.spurious == 0 && w.missed == 0,
                "{mode:?}: {u:?}"
            );
            assert!(
                u.dormant <= crate::slam::landmarks::dormant_limit(u.confirmed),
                "{mode:?}: {} dormant beside {} confirmed",
                u.dormant,
                u.confirmed
            );
        }
    }

    /// The diagnosis reads the answer key: without clutter it counts no clutter anywhere, and
    /// seed 41 (nearest, the session defaults) no longer closes its loop wrongly
    /// (docs/association.md, class 2): the landmark first seen where the path has drifted,
    /// dropped as ambiguous next to a mapped one 1.7 m away, gets a name of its own after three
    /// drops, so the path stays within 0.5 m (it ended 1.6 m off, pose NEES 165, with 17
    /// spurious landmarks, when the drops started nothing); a wrong update left is between
    /// the world's closest pair (0.35 m), late.
    #[test]
    fn diagnosis_sees_seed_41_close_its_loop_and_no_clutter_where_there_is_none() {
        let defaults = |_: AssociationMode, c: FilterConfig| c;
        let d = diagnose(
            &WorldSpec::default(),
            41,
            AssociationMode::Nearest,
            defaults,
        );
        assert!(d.worst_pose.0 < 0.5, "{d:?}");
        assert!(
            d.first_wrong
                .is_none_or(|(step, _, apart)| step > 350 && apart < 0.5),
            "{d:?}"
        );
        assert_eq!(
            d.spurious_displaced + d.spurious_double + d.spurious_swapped,
            0,
            "{d:?}"
        );
        let tentative = defaults;
        let clean = WorldSpec {
            clutter_rate: 0.0,
            ..WorldSpec::default()
        };
        for seed in [1, 41] {
            let d = diagnose(&clean, seed, AssociationMode::Nearest, tentative);
            assert_eq!(
                (d.clutter_updates, d.to_clutter_names, d.spurious_clutter),
                (0, 0, 0),
                "{d:?}"
            );
        }
    }

    /// The in-ellipse target is near its chance floor: a map's landmarks share the path's
    /// errors, so even a filter whose covariance is exactly right misses "≥ 85 % inside" in
    /// about one world of ten (over seeds 1–50: 4.9 of 50), where independent landmarks would
    /// miss it in about 1 % (38 landmarks, Binomial(38, 0.95) under 32.3: 1.1 %).
    #[test]
    fn a_consistent_filter_misses_the_ellipse_target_in_about_one_world_of_ten() {
        let results = evaluate_all(
            &WorldSpec::default(),
            &[1, 2, 3, 4],
            AssociationMode::Nearest,
        );
        for r in &results {
            for (run, score) in [("known", &r.known), ("unknown", &r.unknown)] {
                let p = score.ellipse_miss_chance;
                assert!(
                    (0.04..0.25).contains(&p),
                    "seed {} {run}: chance {p} over {} landmarks",
                    r.seed,
                    score.matched
                );
            }
            // The thinned named run is the same filter on 99 % of the sightings: near the
            // named run, but not equal to it.
            assert!(
                (0.5..2.0).contains(&r.thinned_ratio()) && r.thinned_ratio() != 1.0,
                "seed {}: thinned ratio {}",
                r.seed,
                r.thinned_ratio()
            );
        }
    }

    /// With known correspondences the filter is consistent on these worlds (the reference the
    /// unknown runs are held to), and an unknown run maps most of what the known run maps.
    #[test]
    fn known_runs_are_consistent_and_unknown_runs_map_the_world() {
        let spec = WorldSpec::default();
        let results = evaluate_all(&spec, &[1, 2, 3], AssociationMode::Nearest);
        for r in &results {
            assert!(
                r.known.matched >= 25,
                "seed {}: known run matched {}",
                r.seed,
                r.known.matched
            );
            assert!(
                r.known.in_ellipse >= 0.8,
                "seed {}: known run {:?}",
                r.seed,
                r.known
            );
            assert!(
                r.known.pose_nees < 6.0,
                "seed {}: known run {:?}",
                r.seed,
                r.known
            );
            assert!(
                r.unknown.matched + 5 >= r.known.matched,
                "seed {}: {r:?}",
                r.seed
            );
        }
    }
}
