//! The simulated range-bearing sensor: which landmarks a scan sees, with what noise, plus
//! missed detections and clutter.

use std::f64::consts::{PI, TAU};

use rand::seq::SliceRandom;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Poisson, StandardNormal};

use super::run::SimSighting;
use super::world::{signature_of, TrueLandmark, World};
use crate::slam::{wrap_angle, Pose2, SensorModel};

/// Clutter range limit when the sensor range is unlimited \[m\].
pub const UNLIMITED_CLUTTER_RANGE: f64 = 10.0;

/// The independent random streams of one scan, so that e.g. raising the miss probability does
/// not change the noise of the sightings that remain.
pub(crate) struct ScanRngs {
    pub(crate) noise: ChaCha8Rng,
    pub(crate) miss: ChaCha8Rng,
    pub(crate) clutter: ChaCha8Rng,
    pub(crate) shuffle: ChaCha8Rng,
}

/// What the sensor can see and how it errs.
#[derive(Debug, Clone)]
pub(crate) struct Scanner {
    pub(crate) sensor: SensorModel,
    pub(crate) max_range: Option<f64>,
    pub(crate) min_range: f64,
    pub(crate) fov: f64,
    pub(crate) miss_prob: f64,
    pub(crate) clutter: Option<Poisson<f64>>,
    pub(crate) signature_classes: u32,
}

impl Scanner {
    /// The noise-free `(range, bearing)` of `landmark` from the robot at `robot`, when it is
    /// within range and field of view of the sensor.
    pub(crate) fn visible(&self, robot: &Pose2, landmark: &TrueLandmark) -> Option<(f64, f64)> {
        if let Some(r) = self.max_range {
            // Cheap rejection before the exact prediction.
            let s = self.sensor.sensor_pose(robot);
            let (dx, dy) = (landmark.x - s.x, landmark.y - s.y);
            if dx * dx + dy * dy > r * r * (1.0 + 1e-9) {
                return None;
            }
        }
        let z = self.sensor.predict(robot, &landmark.position())?.z;
        let (range, bearing) = (z[0], z[1]);
        let below_max = match self.max_range {
            Some(r) => range <= r,
            None => true,
        };
        let in_range = range >= self.min_range && below_max;
        let in_fov = self.fov >= TAU || bearing.abs() <= self.fov / 2.0;
        (in_range && in_fov).then_some((range, bearing))
    }

    /// One scan from the robot at `robot`: every visible landmark, noisy, unless missed; plus
    /// clutter; in shuffled order.
    pub(crate) fn scan(
        &self,
        world: &World,
        robot: &Pose2,
        rngs: &mut ScanRngs,
    ) -> Vec<SimSighting> {
        let mut out = Vec::new();
        for lm in &world.landmarks {
            let Some((range, bearing)) = self.visible(robot, lm) else {
                continue;
            };
            // Draw noise and the miss decision for every visible landmark, so each stream's
            // use depends only on visibility.
            let range = self.noisy_range(range, &mut rngs.noise);
            let bearing = wrap_angle(
                bearing + self.sensor.bearing_std * rngs.noise.sample::<f64, _>(StandardNormal),
            );
            let missed = rngs.miss.gen::<f64>() < self.miss_prob;
            if !missed {
                out.push(SimSighting {
                    range,
                    bearing,
                    truth: Some(lm.id.clone()),
                    signature: lm.signature,
                });
            }
        }
        if let Some(poisson) = &self.clutter {
            let count = poisson.sample(&mut rngs.clutter) as usize;
            let far = self.max_range.unwrap_or(UNLIMITED_CLUTTER_RANGE);
            let near = self.min_range.min(far);
            let fov = self.fov.min(TAU);
            for _ in 0..count {
                // 1 − U[0, 1) is in (0, 1]: the range is never zero.
                let range = near + (far - near) * (1.0 - rngs.clutter.gen::<f64>());
                let bearing = if fov >= TAU {
                    wrap_angle(-PI + TAU * rngs.clutter.gen::<f64>())
                } else {
                    -fov / 2.0 + fov * rngs.clutter.gen::<f64>()
                };
                let class = if self.signature_classes == 0 {
                    0
                } else {
                    rngs.clutter.gen_range(0..self.signature_classes as usize)
                };
                out.push(SimSighting {
                    range,
                    bearing,
                    truth: None,
                    signature: signature_of(class, self.signature_classes),
                });
            }
        }
        out.shuffle(&mut rngs.shuffle);
        out
    }

    /// `range + N(0, σr²)`, redrawn until positive (which only matters for landmarks within a
    /// few σr of the sensor, and the default minimum range keeps them out).
    fn noisy_range(&self, range: f64, rng: &mut ChaCha8Rng) -> f64 {
        loop {
            let r = range + self.sensor.range_std * rng.sample::<f64, _>(StandardNormal);
            if r > 0.0 {
                return r;
            }
        }
    }
}
