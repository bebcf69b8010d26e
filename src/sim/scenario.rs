//! Scenarios: every knob of a simulation in one plain struct, and the loop that runs it.

use std::f64::consts::TAU;

use nalgebra::{Matrix3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::Poisson;
use serde::{Deserialize, Serialize};

use super::path::Trajectory;
use super::robot::{Driver, TrueMotion, MAX_STEER};
use super::run::{Run, SimStep};
use super::sensing::{ScanRngs, Scanner};
use super::world::{Layout, World};
use crate::slam::{MotionError, MotionModel, MotionNoise, SensorModel};

/// Corner radius of rectangular and lawn-mower paths for robots that turn on the spot \[m\].
pub const CORNER_RADIUS: f64 = 3.0;

/// Random streams of one seed (ChaCha8 stream ids); the world uses stream 0 of `world_seed`.
const STREAM_MOTION: u64 = 1;
const STREAM_SENSOR_NOISE: u64 = 2;
const STREAM_MISS: u64 = 3;
const STREAM_CLUTTER: u64 = 4;
const STREAM_SHUFFLE: u64 = 5;

/// Why a scenario cannot be run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SimError {
    /// A parameter is out of its domain; the message names it.
    #[error("invalid scenario: {0}")]
    Invalid(String),
    /// The motion model refused a noisy true control (e.g. noise so large that a steering
    /// angle left the car's geometry).
    #[error("true motion failed: {0}")]
    Motion(#[from] MotionError),
}

/// Everything that determines a simulated run. Running the same scenario twice gives
/// bit-identical runs; all fields are public so variations are one struct update away:
/// `Scenario { clutter_rate: 2.0, ..Scenario::loop_world(7) }`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scenario {
    /// Seed of the motion, sensor, miss, clutter and shuffle streams (and of the world unless
    /// `world_seed` is set).
    pub seed: u64,
    /// Seed of the world, when it should stay fixed while `seed` varies (Monte-Carlo runs on
    /// one map).
    pub world_seed: Option<u64>,
    /// Landmark arrangement (also picks the path).
    pub layout: Layout,
    /// Landmark `i` has signature `i mod signature_classes` (0 gives every landmark label 0).
    pub signature_classes: u32,
    /// The motion model whose controls are produced (and with which the truth moves).
    pub motion: MotionModel,
    /// Motion noise, with exactly the filter's semantics (see the module docs).
    pub noise: MotionNoise,
    /// Sensor noise and mounting, with exactly the filter's semantics.
    pub sensor: SensorModel,
    /// Largest range at which landmarks are seen \[m\]; `None` for unlimited.
    pub max_range: Option<f64>,
    /// Landmarks closer than this are not seen \[m\] (real sensors have a blind zone; it also
    /// keeps the range noise from ever reaching zero).
    pub min_range: f64,
    /// Full field-of-view angle, centred on the sensor's forward axis \[rad\]; 2π or more sees
    /// all around.
    pub fov: f64,
    /// Probability that a visible landmark is not reported in a scan.
    pub miss_prob: f64,
    /// Mean number of false sightings per scan (Poisson).
    pub clutter_rate: f64,
    /// Scan after every `observe_every`-th step only (1: every step).
    pub observe_every: usize,
    /// Time per step \[s\].
    pub dt: f64,
    /// Commanded forward speed (of the rear-axle centre for a car) [m/s].
    pub speed: f64,
    /// Number of laps of the path to drive; fractions stop part-way.
    pub laps: f64,
    /// Pure-pursuit look-ahead distance along the path \[m\].
    pub lookahead: f64,
    /// Stop after at most this many steps (benchmarks that need a fixed length); `None` stops
    /// only when the laps are done.
    pub max_steps: Option<usize>,
}

impl Default for Scenario {
    /// A 12 m loop with 30 landmarks, driven once at 1 m/s and 10 Hz by a velocity-model robot
    /// whose dead reckoning drifts about a metre per 75 m lap (1–3 %, 3° of heading); a 6 m
    /// all-round sensor with σr = 0.1 m and σφ = 0.02 rad; no clutter, no misses.
    fn default() -> Self {
        Scenario {
            seed: 0,
            world_seed: None,
            layout: Layout::Loop {
                radius: 12.0,
                count: 30,
            },
            signature_classes: 4,
            motion: MotionModel::Velocity,
            noise: MotionNoise {
                alphas: [0.01, 0.001, 0.001, 0.01],
                pose_noise: Matrix3::from_diagonal(&Vector3::new(1e-4, 1e-4, 1e-5)),
            },
            sensor: SensorModel {
                range_std: 0.1,
                range_std_per_m: 0.0,
                bearing_std: 0.02,
                offset: crate::slam::Pose2::default(),
            },
            max_range: Some(6.0),
            min_range: 0.5,
            fov: TAU,
            miss_prob: 0.0,
            clutter_rate: 0.0,
            observe_every: 1,
            dt: 0.1,
            speed: 1.0,
            laps: 1.0,
            lookahead: 2.0,
            max_steps: None,
        }
    }
}

impl Scenario {
    /// The default loop world with `seed`: the baseline for filter tests.
    pub fn loop_world(seed: u64) -> Scenario {
        Scenario {
            seed,
            ..Scenario::default()
        }
    }

    /// The loop world with one clutter sighting per scan on average and 5 % missed
    /// detections: for association and robustness tests. Same world and true path as
    /// [`Scenario::loop_world`] with the same seed.
    pub fn loop_with_clutter(seed: u64) -> Scenario {
        Scenario {
            clutter_rate: 1.0,
            miss_prob: 0.05,
            ..Scenario::loop_world(seed)
        }
    }

    /// Eight clusters of six landmarks each within 1 m, alternately either side of the
    /// path: neighbours can be as close as ~0.3 m (3 σr), for hard data association. Scans
    /// come at 2 Hz and the odometry is twice as noisy (in standard deviation) as the default,
    /// so between scans the robot's own uncertainty is comparable to the landmark spacing:
    /// the setting where joint compatibility (JCBB) matters, not only per-sighting gates.
    pub fn dense_clusters(seed: u64) -> Scenario {
        let base = Scenario::loop_world(seed);
        Scenario {
            layout: Layout::Clusters {
                clusters: 8,
                per_cluster: 6,
                spread: 1.0,
            },
            observe_every: 5,
            noise: MotionNoise {
                alphas: base.noise.alphas.map(|a| 4.0 * a),
                ..base.noise
            },
            ..base
        }
    }

    /// An up-and-back lap of a 30 m corridor 4 m wide, landmarks every 2 m on both walls:
    /// long, repetitive and narrow.
    pub fn corridor(seed: u64) -> Scenario {
        Scenario {
            layout: Layout::Corridor {
                length: 30.0,
                width: 4.0,
                spacing: 2.0,
            },
            lookahead: 1.5,
            ..Scenario::loop_world(seed)
        }
    }

    /// `n_landmarks` landmarks uniform in a square sized for about one landmark per 9 m²,
    /// covered by a lawn-mower loop so that nearly all of them get seen: for benchmarks at
    /// scale (any `n`; cap the run with `max_steps` or `laps` to taste).
    pub fn large(seed: u64, n_landmarks: usize) -> Scenario {
        Scenario {
            layout: Layout::Random {
                count: n_landmarks,
                half_extent: (1.5 * (n_landmarks as f64).sqrt()).max(8.0),
            },
            ..Scenario::loop_world(seed)
        }
    }

    /// The filter configuration that matches this scenario's models and noise exactly, with
    /// the given association mode (known correspondences need no gates to be consistent, so
    /// only the outlier gate is left at its default).
    pub fn filter_config(&self, mode: crate::slam::AssociationMode) -> crate::slam::FilterConfig {
        use crate::slam::{AssociationConfig, FilterConfig, LandmarkPolicy};
        FilterConfig {
            association: AssociationConfig {
                mode,
                ..AssociationConfig::default()
            },
            landmarks: LandmarkPolicy::session_default(mode, false),
            calibration: crate::slam::OdometryCalibration::session_default(
                mode,
                &self.motion,
                false,
            ),
            ..FilterConfig::default()
        }
    }

    /// The robot model that matches this scenario's motion, noise and sensor exactly.
    pub fn robot_model(&self) -> crate::slam::RobotModel {
        crate::slam::RobotModel {
            motion: self.motion,
            motion_noise: self.noise,
            sensor: self.sensor,
            region: crate::slam::SensorRegion {
                max_range: self.max_range.unwrap_or(f64::INFINITY),
                fov: self.fov,
            },
            marker: nalgebra::Vector2::zeros(),
        }
    }

    /// The corner radius of the path: [`CORNER_RADIUS`], widened for a car to what it can
    /// steer at [`MAX_STEER`].
    pub fn corner_radius(&self) -> f64 {
        match self.motion {
            MotionModel::Ackermann(geo) => CORNER_RADIUS.max(1.2 * geo.wheelbase / MAX_STEER.tan()),
            _ => CORNER_RADIUS,
        }
    }

    /// Checks every parameter, naming the first bad one.
    pub fn validate(&self) -> Result<(), SimError> {
        let bad = |msg: String| Err(SimError::Invalid(msg));
        let positive = |name: &str, v: f64| -> Result<(), SimError> {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                bad(format!("{name} must be positive and finite (got {v})"))
            }
        };
        let non_negative = |name: &str, v: f64| -> Result<(), SimError> {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                bad(format!("{name} must be non-negative and finite (got {v})"))
            }
        };
        self.layout.validate().map_err(SimError::Invalid)?;
        positive("dt", self.dt)?;
        positive("speed", self.speed)?;
        positive("laps", self.laps)?;
        positive("lookahead", self.lookahead)?;
        positive("fov", self.fov)?;
        non_negative("min_range", self.min_range)?;
        non_negative("clutter_rate", self.clutter_rate)?;
        non_negative("sensor.range_std", self.sensor.range_std)?;
        non_negative("sensor.bearing_std", self.sensor.bearing_std)?;
        if !self.sensor.offset.is_finite() {
            return bad("sensor.offset must be finite".into());
        }
        if let Some(r) = self.max_range {
            positive("max_range", r)?;
            if self.min_range >= r {
                return bad(format!(
                    "min_range {} must be below max_range {r}",
                    self.min_range
                ));
            }
        }
        if !(0.0..=1.0).contains(&self.miss_prob) {
            return bad(format!(
                "miss_prob must be in [0, 1] (got {})",
                self.miss_prob
            ));
        }
        if self.observe_every == 0 {
            return bad("observe_every must be at least 1".into());
        }
        if let MotionModel::Ackermann(geo) = self.motion {
            positive("wheelbase", geo.wheelbase)?;
            if !geo.encoder_offset.is_finite()
                || MAX_STEER.tan() * geo.encoder_offset.abs() / geo.wheelbase >= 0.9
            {
                return bad(format!(
                    "encoder_offset {} is too large for the wheelbase at full steering",
                    geo.encoder_offset
                ));
            }
        }
        TrueMotion::new(self.motion, &self.noise).map_err(SimError::Invalid)?;
        Ok(())
    }

    /// Runs the scenario.
    ///
    /// # Panics
    /// If the scenario is invalid (see [`Scenario::try_run`] for the fallible form).
    pub fn run(&self) -> Run {
        self.try_run()
            .unwrap_or_else(|e| panic!("cannot simulate: {e}"))
    }

    /// Runs the scenario: generates the world, then steps the robot around the path until
    /// the laps are done, scanning as configured.
    pub fn try_run(&self) -> Result<Run, SimError> {
        self.validate()?;
        let world = World::generate(
            &self.layout,
            self.signature_classes,
            self.world_seed.unwrap_or(self.seed),
        );
        let trajectory = Trajectory::for_layout(&self.layout, self.max_range, self.corner_radius());
        let motion = TrueMotion::new(self.motion, &self.noise).map_err(SimError::Invalid)?;
        let scanner = Scanner {
            sensor: self.sensor,
            max_range: self.max_range,
            min_range: self.min_range,
            fov: self.fov,
            miss_prob: self.miss_prob,
            clutter: if self.clutter_rate > 0.0 {
                Some(Poisson::new(self.clutter_rate).map_err(|e| {
                    SimError::Invalid(format!("clutter_rate {}: {e}", self.clutter_rate))
                })?)
            } else {
                None
            },
            signature_classes: self.signature_classes,
        };
        let stream = |id: u64| {
            let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
            rng.set_stream(id);
            rng
        };
        let mut motion_rng = stream(STREAM_MOTION);
        let mut rngs = ScanRngs {
            noise: stream(STREAM_SENSOR_NOISE),
            miss: stream(STREAM_MISS),
            clutter: stream(STREAM_CLUTTER),
            shuffle: stream(STREAM_SHUFFLE),
        };

        let mut driver = Driver::new(&trajectory, self.motion, self.speed, self.lookahead);
        let initial = trajectory.start_pose();
        let initial_odometry =
            matches!(self.motion, MotionModel::Odometry).then(|| driver.odometry());
        let end = self.laps * trajectory.length();
        // A safety net: twice the nominal number of steps.
        let nominal = (end / (self.speed * self.dt)).ceil();
        let cap = self
            .max_steps
            .unwrap_or((2.0 * nominal).min(1e9) as usize + 100);

        let mut steps = Vec::with_capacity(cap.min(nominal as usize + 100));
        let mut truth = Vec::with_capacity(steps.capacity());
        let mut pose = initial;
        for i in 0..cap {
            if driver.track(&pose) >= end {
                break;
            }
            let (control, odometry) = driver.command(&pose, self.dt);
            pose = motion.step(&pose, &control, &mut motion_rng)?;
            let scanned = (i + 1) % self.observe_every == 0;
            let sightings = if scanned {
                scanner.scan(&world, &pose, &mut rngs)
            } else {
                Vec::new()
            };
            steps.push(SimStep {
                stamp: (i + 1) as f64 * self.dt,
                control,
                scanned,
                sightings,
                odometry,
            });
            truth.push(pose);
        }
        Ok(Run {
            config: self.clone(),
            world,
            trajectory,
            initial,
            initial_odometry,
            steps,
            truth,
        })
    }
}
