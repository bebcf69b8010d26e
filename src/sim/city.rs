//! A simulated city for the local-area mode: landmarks along both sides of a grid of streets,
//! a robot driving a random route through it (so it revisits areas), seeing the landmarks
//! within its sensor's range, 10–20 a scan with the defaults.
//!
//! Everything comes from one ChaCha8 stream seeded by [`CitySpec::seed`], so a spec always
//! yields a bit-identical run. The robot executes the commanded velocity control plus noise
//! drawn from the filter's own motion model (`diag(α1 v² + α2 w², α3 v² + α4 w²)`), and each
//! sighting carries the sensor's noise, so a filter fed the run is consistent.

use nalgebra::{Matrix3, Vector2};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::slam::{
    AssociationConfig, AssociationMode, Control, FilterConfig, LandmarkPolicy, MotionNoise,
    Observation, Pose2, RobotModel, SensorModel, SensorRegion,
};

/// The city and the drive.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CitySpec {
    /// Intersections per side of the square street grid.
    pub intersections: usize,
    /// Street length between intersections \[m\].
    pub block: f64,
    /// Spacing of landmarks along a street side \[m\].
    pub spacing: f64,
    /// Distance of a landmark from the street's centre line \[m\].
    pub setback: f64,
    /// The sensor's range \[m\].
    pub max_range: f64,
    /// Speed \[m/s\].
    pub speed: f64,
    /// Time step \[s\].
    pub dt: f64,
    /// Steps driven.
    pub steps: usize,
    /// Seed of every random draw.
    pub seed: u64,
}

impl Default for CitySpec {
    /// 9,984 landmarks (13 × 13 intersections, 60 m blocks, one every 3.75 m each side).
    fn default() -> Self {
        Self {
            intersections: 13,
            block: 60.0,
            spacing: 3.75,
            setback: 6.0,
            max_range: 15.0,
            speed: 5.0,
            dt: 0.2,
            steps: 5_000,
            seed: 1,
        }
    }
}

/// One step of the drive: the commanded control, the true pose after it and the scan.
#[derive(Debug, Clone, PartialEq)]
pub struct CityStep {
    /// The commanded control (the robot moved by a noisy version of it).
    pub control: Control,
    /// The true pose after the control.
    pub truth: Pose2,
    /// `(landmark index, range, bearing)` of every landmark in range, nearest first.
    pub sightings: Vec<(usize, f64, f64)>,
}

impl CityStep {
    /// The scan with names (`c<index>`).
    pub fn observations_known(&self) -> Vec<Observation> {
        self.sightings
            .iter()
            .map(|&(i, r, b)| Observation::known(r, b, format!("c{i}")))
            .collect()
    }

    /// The scan without names.
    pub fn observations_unknown(&self) -> Vec<Observation> {
        self.sightings
            .iter()
            .map(|&(_, r, b)| Observation::unknown(r, b))
            .collect()
    }
}

/// A generated city and drive.
#[derive(Debug, Clone, PartialEq)]
pub struct City {
    /// Every landmark's true position, in index order.
    pub landmarks: Vec<Vector2<f64>>,
    /// The true (and known) start pose.
    pub start: Pose2,
    /// The drive, step by step.
    pub steps: Vec<CityStep>,
}

impl CitySpec {
    /// A filter configuration matching the simulation (its noise, its range).
    pub fn filter_config(&self, mode: AssociationMode) -> FilterConfig {
        FilterConfig {
            association: AssociationConfig {
                mode,
                ..AssociationConfig::default()
            },
            landmarks: LandmarkPolicy {
                max_landmarks: usize::MAX,
                ..LandmarkPolicy::default()
            },
            ..FilterConfig::default()
        }
    }

    /// The robot model matching the simulation (its noise, its range).
    pub fn robot_model(&self) -> RobotModel {
        RobotModel {
            motion_noise: MotionNoise {
                alphas: [0.002, 0.0005, 0.0005, 0.002],
                pose_noise: Matrix3::zeros(),
            },
            sensor: SensorModel {
                range_std: 0.05,
                bearing_std: 0.005,
                ..SensorModel::default()
            },
            region: SensorRegion {
                max_range: self.max_range,
                fov: std::f64::consts::TAU,
            },
            ..RobotModel::default()
        }
    }

    /// The landmarks along every street side, jittered a little.
    fn landmarks(&self, rng: &mut ChaCha8Rng) -> Vec<Vector2<f64>> {
        let g = self.intersections;
        let mut out = Vec::new();
        let per = (self.block / self.spacing).floor() as usize;
        for line in 0..g {
            for seg in 0..g.saturating_sub(1) {
                for side in [-1.0, 1.0] {
                    for k in 0..per {
                        let along = seg as f64 * self.block + (k as f64 + 0.5) * self.spacing;
                        let across = line as f64 * self.block + side * self.setback;
                        let j = (rng.gen_range(-0.3..0.3), rng.gen_range(-0.3..0.3));
                        // Streets along x, then streets along y.
                        out.push(Vector2::new(along + j.0, across + j.1));
                        out.push(Vector2::new(across + j.1, along + j.0));
                    }
                }
            }
        }
        out
    }

    /// Generates the city and drives through it.
    pub fn run(&self) -> City {
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        let landmarks = self.landmarks(&mut rng);
        let model = self.robot_model();
        let (sensor, alphas) = (model.sensor, model.motion_noise.alphas);
        let g = self.intersections as i64;
        let mut dir = (1i64, 0i64);
        let mut target = (1i64, 0i64);
        let start = Pose2::new(0.0, 0.0, 0.0);
        let mut pose = start;
        let mut steps = Vec::with_capacity(self.steps);
        let unit = Normal::new(0.0, 1.0).expect("unit normal");
        let at = |n: (i64, i64)| Vector2::new(n.0 as f64 * self.block, n.1 as f64 * self.block);
        for _ in 0..self.steps {
            if (at(target) - Vector2::new(pose.x, pose.y)).norm() < self.speed * self.dt * 2.0 {
                // At an intersection: any street on from it but the one back.
                let node = target;
                let options: Vec<(i64, i64)> = [(1, 0), (-1, 0), (0, 1), (0, -1)]
                    .into_iter()
                    .filter(|d| *d != (-dir.0, -dir.1))
                    .filter(|d| {
                        (0..g).contains(&(node.0 + d.0)) && (0..g).contains(&(node.1 + d.1))
                    })
                    .collect();
                dir = options[rng.gen_range(0..options.len())];
                target = (node.0 + dir.0, node.1 + dir.1);
            }
            // Pure pursuit to the target intersection.
            let to = at(target) - Vector2::new(pose.x, pose.y);
            let err = crate::slam::wrap_angle(to.y.atan2(to.x) - pose.theta);
            let (v, w) = (self.speed, (2.0 * err).clamp(-1.5, 1.5));
            let control = Control::Velocity { v, w, dt: self.dt };
            let sd = |a: f64, b: f64| (a * v * v + b * w * w).sqrt();
            let true_u = Control::Velocity {
                v: v + sd(alphas[0], alphas[1]) * unit.sample(&mut rng),
                w: w + sd(alphas[2], alphas[3]) * unit.sample(&mut rng),
                dt: self.dt,
            };
            pose = model
                .motion
                .step(&pose, &true_u)
                .expect("a sane control")
                .pose;
            let mut sightings: Vec<(usize, f64, f64)> = landmarks
                .iter()
                .enumerate()
                .filter_map(|(i, m)| {
                    let z = sensor.predict(&pose, m)?.z;
                    (z[0] <= self.max_range).then_some((i, z[0], z[1]))
                })
                .map(|(i, r, b)| {
                    let r = (r + sensor.range_std * unit.sample(&mut rng)).max(1e-3);
                    let b = crate::slam::wrap_angle(b + sensor.bearing_std * unit.sample(&mut rng));
                    (i, r, b)
                })
                .collect();
            sightings.sort_by(|a, b| a.1.total_cmp(&b.1));
            steps.push(CityStep {
                control,
                truth: pose,
                sightings,
            });
        }
        City {
            landmarks,
            start,
            steps,
        }
    }
}
