//! The simulated robot: a pure-pursuit driver that turns the path into commanded controls,
//! and the noisy true motion those controls cause.
//!
//! The split mirrors a real robot: the driver decides (and odometry reports) the commanded
//! control `u`, which is all the filter ever sees; the world then moves the robot by a
//! perturbed control and some slip, exactly as the filter's noise model assumes.

use nalgebra::{Matrix3, Vector3};
use rand::Rng;
use rand_distr::StandardNormal;

use super::path::Trajectory;
use crate::slam::{AckermannGeometry, Control, MotionError, MotionModel, MotionNoise, Pose2};

/// Largest steering angle the simulated car commands \[rad\]; pure pursuit asking for more is
/// clamped (the car then cuts wide and catches up with the path later).
pub const MAX_STEER: f64 = 0.5;

/// How far along the path ahead of the robot progress is searched for each step [m]; far more
/// than one step's travel, far less than the gap between neighbouring lanes' path lengths.
const PROGRESS_WINDOW: f64 = 4.0;

/// The control-space variances `M(u)` (the diagonal), exactly as
/// [`MotionModel::noise`] computes them from Thrun's α1..α4.
pub(crate) fn control_variances(control: &Control, alphas: &[f64; 4]) -> Vector3<f64> {
    let a = alphas;
    let u = control.as_vector();
    match control {
        Control::Velocity { .. } | Control::Ackermann { .. } => {
            let (p, q) = (u[0] * u[0], u[1] * u[1]);
            Vector3::new(a[0] * p + a[1] * q, a[2] * p + a[3] * q, 0.0)
        }
        Control::Odometry { .. } => {
            let (r1, t, r2) = (u[0] * u[0], u[1] * u[1], u[2] * u[2]);
            Vector3::new(
                a[0] * r1 + a[1] * t,
                a[2] * t + a[3] * (r1 + r2),
                a[0] * r2 + a[1] * t,
            )
        }
    }
}

/// A lower-triangular `L` with `L Lᵀ = m` for a symmetric positive *semi*definite `m`
/// (a Cholesky factorisation that tolerates zero pivots, so a zero or singular pose-noise
/// density is allowed); `None` when `m` is not symmetric PSD.
pub(crate) fn psd_factor(m: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    if !m.iter().all(|v| v.is_finite()) {
        return None;
    }
    let scale = m.diagonal().iter().fold(0.0_f64, |a, &d| a.max(d.abs()));
    if scale == 0.0 {
        return (m.abs().max() == 0.0).then(Matrix3::zeros);
    }
    let tol = 1e-12 * scale;
    if (m - m.transpose()).abs().max() > tol {
        return None;
    }
    let mut l = Matrix3::zeros();
    for j in 0..3 {
        let d = m[(j, j)] - (0..j).map(|k| l[(j, k)] * l[(j, k)]).sum::<f64>();
        if d < -tol {
            return None;
        }
        if d <= tol {
            // Zero pivot: the rest of the column must vanish too, or m is indefinite.
            for i in j + 1..3 {
                let r = m[(i, j)] - (0..j).map(|k| l[(i, k)] * l[(j, k)]).sum::<f64>();
                if r.abs() > 1e-6 * scale {
                    return None;
                }
            }
            continue;
        }
        let p = d.sqrt();
        l[(j, j)] = p;
        for i in j + 1..3 {
            let r = m[(i, j)] - (0..j).map(|k| l[(i, k)] * l[(j, k)]).sum::<f64>();
            l[(i, j)] = r / p;
        }
    }
    Some(l)
}

fn normal3<R: Rng>(rng: &mut R) -> Vector3<f64> {
    Vector3::new(
        rng.sample(StandardNormal),
        rng.sample(StandardNormal),
        rng.sample(StandardNormal),
    )
}

/// The world's side of motion: moves the true pose by a commanded control plus noise drawn
/// from exactly the distribution the filter assumes.
#[derive(Debug, Clone)]
pub(crate) struct TrueMotion {
    model: MotionModel,
    alphas: [f64; 4],
    /// `L` with `L Lᵀ = Q` (the pose-noise density per second).
    q_factor: Matrix3<f64>,
}

impl TrueMotion {
    /// Fails when the noise has a negative or non-finite α, or `Q` is not symmetric PSD.
    pub(crate) fn new(model: MotionModel, noise: &MotionNoise) -> Result<TrueMotion, String> {
        if !noise.alphas.iter().all(|a| a.is_finite() && *a >= 0.0) {
            return Err(format!(
                "motion noise alphas must be non-negative and finite (got {:?})",
                noise.alphas
            ));
        }
        let q_factor = psd_factor(&noise.pose_noise).ok_or_else(|| {
            "motion pose_noise must be symmetric positive semidefinite".to_string()
        })?;
        Ok(TrueMotion {
            model,
            alphas: noise.alphas,
            q_factor,
        })
    }

    /// One true step: `u_true = u + ε`, `ε ~ N(0, M(u))`; `x' = g(x, u_true) + η`,
    /// `η ~ N(0, Q·dt)`. Always draws six normals, so the random stream does not depend on
    /// which components are noisy.
    pub(crate) fn step<R: Rng>(
        &self,
        pose: &Pose2,
        u: &Control,
        rng: &mut R,
    ) -> Result<Pose2, MotionError> {
        let m = control_variances(u, &self.alphas);
        let eps = normal3(rng).component_mul(&m.map(f64::sqrt));
        let eta = self.q_factor * normal3(rng) * u.dt().max(0.0).sqrt();
        let u_true = u.with_vector(&(u.as_vector() + eps));
        let moved = self.model.step(pose, &u_true)?.pose;
        Ok(Pose2::new(
            moved.x + eta[0],
            moved.y + eta[1],
            moved.theta + eta[2],
        ))
    }
}

/// A pure-pursuit driver following the closed path with the TRUE pose (as a robot with a
/// perfect external guide would), producing the commanded controls for its motion model.
#[derive(Debug, Clone)]
pub(crate) struct Driver<'a> {
    path: &'a Trajectory,
    model: MotionModel,
    speed: f64,
    lookahead: f64,
    /// Unrolled arc length reached so far [m]; one lap is `path.length()`.
    progress: f64,
    /// The robot's odometry reading, in its own frame (starts at the origin).
    odometry: Pose2,
}

impl<'a> Driver<'a> {
    pub(crate) fn new(
        path: &'a Trajectory,
        model: MotionModel,
        speed: f64,
        lookahead: f64,
    ) -> Driver<'a> {
        Driver {
            path,
            model,
            speed,
            lookahead,
            progress: 0.0,
            odometry: Pose2::default(),
        }
    }

    /// The odometry reading, in the robot's odometry frame.
    pub(crate) fn odometry(&self) -> Pose2 {
        self.odometry
    }

    /// Advances and returns the progress along the path for the robot at `truth`.
    pub(crate) fn track(&mut self, truth: &Pose2) -> f64 {
        self.progress = self
            .path
            .project(truth.x, truth.y, self.progress, PROGRESS_WINDOW);
        self.progress
    }

    /// The commanded control for the next `dt` from the robot at `truth`, and for the odometry
    /// model the new odometry reading (the old one moved by the commanded, noise-free motion;
    /// the control is rebuilt from the two readings as a robot's driver would).
    pub(crate) fn command(&mut self, truth: &Pose2, dt: f64) -> (Control, Option<Pose2>) {
        let target = self.path.point_at(self.progress + self.lookahead);
        let (dx, dy) = (target[0] - truth.x, target[1] - truth.y);
        let (s, c) = truth.theta.sin_cos();
        let (lx, ly) = (c * dx + s * dy, -s * dx + c * dy);
        let dist = lx.hypot(ly);
        // Pure pursuit: the arc through the target point, tangent to the heading.
        let curvature = if dist > 1e-9 {
            2.0 * ly / (dist * dist)
        } else {
            0.0
        };
        let v = self.speed;
        match self.model {
            MotionModel::Velocity => (
                Control::Velocity {
                    v,
                    w: v * curvature,
                    dt,
                },
                None,
            ),
            MotionModel::Odometry => {
                let arc = Control::Velocity {
                    v,
                    w: v * curvature,
                    dt,
                };
                let next = MotionModel::Velocity
                    .step(&self.odometry, &arc)
                    .expect("finite velocity control")
                    .pose;
                let u = Control::odometry_from_poses(&self.odometry, &next, dt);
                self.odometry = next;
                (u, Some(next))
            }
            MotionModel::Ackermann(geo) => (ackermann_command(&geo, v, curvature, dt), None),
        }
    }
}

/// Steering for `curvature` at the rear axle (clamped to ±[`MAX_STEER`]), and the encoder
/// speed that gives the rear-axle centre speed `v` at that steering angle.
fn ackermann_command(geo: &AckermannGeometry, v: f64, curvature: f64, dt: f64) -> Control {
    let steer = (curvature * geo.wheelbase)
        .atan()
        .clamp(-MAX_STEER, MAX_STEER);
    let speed = v * (1.0 - steer.tan() * geo.encoder_offset / geo.wheelbase);
    Control::Ackermann { speed, steer, dt }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn car() -> AckermannGeometry {
        AckermannGeometry {
            wheelbase: 2.83,
            encoder_offset: 0.76,
        }
    }

    #[test]
    fn control_variances_are_the_filters_m() {
        let noise = MotionNoise {
            alphas: [0.1, 0.02, 0.03, 0.4],
            pose_noise: Matrix3::from_diagonal(&Vector3::new(0.01, 0.02, 0.005)),
        };
        let pose = Pose2::new(1.0, -2.0, 0.7);
        let cases = [
            (
                MotionModel::Velocity,
                Control::Velocity {
                    v: 1.2,
                    w: -0.4,
                    dt: 0.3,
                },
            ),
            (
                MotionModel::Odometry,
                Control::Odometry {
                    rot1: 0.1,
                    trans: 0.5,
                    rot2: -0.3,
                    dt: 0.2,
                },
            ),
            (
                MotionModel::Ackermann(car()),
                Control::Ackermann {
                    speed: 3.0,
                    steer: 0.2,
                    dt: 0.1,
                },
            ),
        ];
        for (model, u) in cases {
            let step = model.step(&pose, &u).unwrap();
            let m = Matrix3::from_diagonal(&control_variances(&u, &noise.alphas));
            let ours = step.v * m * step.v.transpose() + noise.pose_noise * u.dt();
            let theirs = model.noise(&step, &u, &noise);
            assert!((ours - theirs).abs().max() < 1e-15, "{}", model.name());
        }
    }

    #[test]
    fn psd_factor_handles_definite_singular_zero_and_indefinite() {
        let pd = Matrix3::new(4.0, 1.0, 0.5, 1.0, 3.0, 0.2, 0.5, 0.2, 2.0);
        let l = psd_factor(&pd).unwrap();
        assert!((l * l.transpose() - pd).abs().max() < 1e-12);
        assert_eq!(l[(0, 1)], 0.0);

        let v = Vector3::new(1.0, 2.0, -1.0);
        let singular = v * v.transpose() + Matrix3::from_diagonal(&Vector3::new(0.0, 0.0, 0.0));
        let l = psd_factor(&singular).unwrap();
        assert!((l * l.transpose() - singular).abs().max() < 1e-12);

        let diag = Matrix3::from_diagonal(&Vector3::new(0.01, 0.0, 0.002));
        let l = psd_factor(&diag).unwrap();
        assert!((l * l.transpose() - diag).abs().max() < 1e-15);

        assert_eq!(psd_factor(&Matrix3::zeros()), Some(Matrix3::zeros()));
        assert!(psd_factor(&Matrix3::new(1.0, 2.0, 0.0, 2.0, 1.0, 0.0, 0.0, 0.0, 1.0)).is_none());
        assert!(psd_factor(&Matrix3::new(1.0, 0.5, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)).is_none());
        assert!(psd_factor(&Matrix3::from_diagonal(&Vector3::new(1.0, -1e-3, 1.0))).is_none());
    }

    /// The true motion of one step, repeated many times, has the covariance `V M Vᵀ + Q·dt`
    /// the filter predicts (to within sampling error and the model's slight nonlinearity).
    #[test]
    fn sampled_motion_matches_the_filters_covariance() {
        let noise = MotionNoise {
            // Small enough that the models are nearly linear over the noise (the car's steering
            // noise is α3·speed², so larger values reach the nonlinear part of tan φ).
            alphas: [0.01, 0.001, 0.001, 0.01],
            pose_noise: Matrix3::new(
                2e-3, 5e-4, 0.0, //
                5e-4, 1e-3, 0.0, //
                0.0, 0.0, 4e-4,
            ),
        };
        let pose = Pose2::new(2.0, 1.0, 0.6);
        let cases = [
            (
                MotionModel::Velocity,
                Control::Velocity {
                    v: 1.0,
                    w: 0.4,
                    dt: 0.5,
                },
            ),
            (
                MotionModel::Odometry,
                Control::Odometry {
                    rot1: 0.3,
                    trans: 0.6,
                    rot2: -0.2,
                    dt: 0.5,
                },
            ),
            (
                MotionModel::Ackermann(car()),
                Control::Ackermann {
                    speed: 2.0,
                    steer: 0.25,
                    dt: 0.5,
                },
            ),
        ];
        let n = 40_000;
        for (k, (model, u)) in cases.into_iter().enumerate() {
            for q_scale in [0.0, 1.0] {
                let noise = MotionNoise {
                    pose_noise: noise.pose_noise * q_scale,
                    ..noise
                };
                let motion = TrueMotion::new(model, &noise).unwrap();
                let step = model.step(&pose, &u).unwrap();
                let expected = model.noise(&step, &u, &noise);
                let mut rng = ChaCha8Rng::seed_from_u64(100 + k as u64);
                let samples: Vec<Vector3<f64>> = (0..n)
                    .map(|_| {
                        let p = motion.step(&pose, &u, &mut rng).unwrap();
                        Vector3::new(
                            p.x - step.pose.x,
                            p.y - step.pose.y,
                            crate::slam::wrap_angle(p.theta - step.pose.theta),
                        )
                    })
                    .collect();
                let mean = samples.iter().sum::<Vector3<f64>>() / n as f64;
                let cov = samples
                    .iter()
                    .map(|d| (d - mean) * (d - mean).transpose())
                    .sum::<Matrix3<f64>>()
                    / (n - 1) as f64;
                for i in 0..3 {
                    for j in 0..3 {
                        let scale = (expected[(i, i)] * expected[(j, j)]).sqrt();
                        let err = (cov[(i, j)] - expected[(i, j)]).abs();
                        assert!(
                            err <= 0.1 * scale + 1e-15,
                            "{} q={q_scale} ({i},{j}): sample {} vs model {}",
                            model.name(),
                            cov[(i, j)],
                            expected[(i, j)]
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn zero_noise_moves_exactly_by_the_command() {
        let motion = TrueMotion::new(MotionModel::Velocity, &MotionNoise::default()).unwrap();
        let u = Control::Velocity {
            v: 1.0,
            w: 0.3,
            dt: 0.1,
        };
        let pose = Pose2::new(0.0, 1.0, 2.0);
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let moved = motion.step(&pose, &u, &mut rng).unwrap();
        assert_eq!(moved, MotionModel::Velocity.step(&pose, &u).unwrap().pose);
    }

    #[test]
    fn bad_noise_is_refused() {
        let bad_alpha = MotionNoise {
            alphas: [0.1, -0.1, 0.0, 0.0],
            ..MotionNoise::default()
        };
        assert!(TrueMotion::new(MotionModel::Velocity, &bad_alpha).is_err());
        let bad_q = MotionNoise {
            pose_noise: Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, 1.0)),
            ..MotionNoise::default()
        };
        assert!(TrueMotion::new(MotionModel::Velocity, &bad_q).is_err());
    }

    #[test]
    fn pure_pursuit_tracks_a_circle_without_noise() {
        let path = Trajectory::circle(10.0);
        for model in [
            MotionModel::Velocity,
            MotionModel::Odometry,
            MotionModel::Ackermann(car()),
        ] {
            let mut driver = Driver::new(&path, model, 1.0, 2.0);
            let mut pose = path.start_pose();
            let mut worst: f64 = 0.0;
            for _ in 0..500 {
                driver.track(&pose);
                let (u, _) = driver.command(&pose, 0.1);
                if let Control::Ackermann { steer, .. } = u {
                    assert!(steer.abs() <= MAX_STEER);
                }
                pose = model.step(&pose, &u).unwrap().pose;
                worst = worst.max((pose.x.hypot(pose.y) - 10.0).abs());
            }
            assert!(worst < 0.1, "{}: strays {worst} m", model.name());
            assert!(driver.progress > 45.0 && driver.progress < 55.0);
        }
    }
}
