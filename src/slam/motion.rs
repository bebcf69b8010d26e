//! Motion models: how a control moves the robot, with analytic Jacobians.
//!
//! Each model is a function `x' = g(x, u)` of the pose `x = (x, y, θ)` and a control `u`.
//! The filter needs `G = ∂g/∂x` (3×3) to propagate the pose covariance and the motion noise
//! `R = V M Vᵀ + Q·dt`, where `V = ∂g/∂u` maps the control-space noise `M` into pose space
//! (Thrun, Burgard & Fox, *Probabilistic Robotics*, Table 10.1 line 5) and `Q` is a
//! pose-space noise density given per second.
//!
//! | model | control `u` | `M` (control-space variances) |
//! |---|---|---|
//! | velocity (§5.3) | (v, ω) held for dt | diag(α1 v² + α2 ω², α3 v² + α4 ω²) |
//! | odometry (§5.4) | (δrot1, δtrans, δrot2) | diag(α1 δrot1² + α2 δtrans², α3 δtrans² + α4 (δrot1² + δrot2²), α1 δrot2² + α2 δtrans²) |
//! | ackermann | (speed v, steering φ) held for dt | diag(α1 v² + α2 φ², α3 v² + α4 φ²) |
//!
//! The velocity model moves along the exact arc
//! `x' = x + v·dt·(cos θ·s(ωdt) − sin θ·c(ωdt))`, `y' = y + v·dt·(sin θ·s(ωdt) + cos θ·c(ωdt))`,
//! `θ' = θ + ω·dt`, with `s(φ) = sin φ / φ` and `c(φ) = (1 − cos φ) / φ`. This is the book's
//! `−v/ω sin θ + v/ω sin(θ + ω dt)` rewritten so that `ω → 0` is the straight line, continuous
//! (and continuously differentiable) through zero: `s` and `c` switch to their Taylor series
//! near zero instead of dividing by ω.
//!
//! The Ackermann model is the bicycle model of a car: the pose is the rear-axle centre, the
//! speed is read by an encoder wheel offset `H` to the left of that centre (the Victoria Park car),
//! so the centre speed is `v_c = v / (1 − tan φ · H / L)` and the yaw rate `ω = v_c tan φ / L`;
//! the pose then follows the same exact arc. A sensor mounted elsewhere on the car is handled by
//! the measurement model's mounting offset, not here.

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use super::geometry::{wrap_angle, Pose2};

/// Which kinematic model a session's controls follow.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum MotionModel {
    /// Thrun §5.3: translational and rotational velocity held over `dt`.
    Velocity,
    /// Thrun §5.4: relative motion from two odometry poses.
    Odometry,
    /// A car: encoder speed and steering angle over `dt`.
    Ackermann(AckermannGeometry),
}

/// The geometry of an Ackermann-steered car.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AckermannGeometry {
    /// Distance between front and rear axle `L` \[m\]; must be positive.
    pub wheelbase: f64,
    /// Lateral offset `H` of the speed encoder from the rear-axle centre, left positive \[m\].
    pub encoder_offset: f64,
}

/// One control input, in the form its model expects.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Control {
    /// A translational and a rotational velocity held for a time.
    Velocity {
        /// Translational velocity \[m/s\].
        v: f64,
        /// Rotational velocity \[rad/s\].
        w: f64,
        /// How long both were held \[s\].
        dt: f64,
    },
    /// A rotation, a translation and a second rotation, as wheel odometry reports them.
    Odometry {
        /// First rotation \[rad\].
        rot1: f64,
        /// Translation \[m\].
        trans: f64,
        /// Second rotation \[rad\].
        rot2: f64,
        /// The time the motion took \[s\] (it scales the per-second pose noise).
        dt: f64,
    },
    /// A car's encoder speed and steering angle held for a time.
    Ackermann {
        /// Encoder speed \[m/s\].
        speed: f64,
        /// Steering angle \[rad\].
        steer: f64,
        /// How long both were held \[s\].
        dt: f64,
    },
}

impl Control {
    /// Builds an odometry control from two successive odometry poses (Thrun Table 5.6).
    ///
    /// When the translation is negligible the first rotation is taken as zero, since the
    /// direction of a zero-length motion is undefined and `atan2` of round-off would be noise.
    pub fn odometry_from_poses(from: &Pose2, to: &Pose2, dt: f64) -> Control {
        let dx = to.x - from.x;
        let dy = to.y - from.y;
        let trans = dx.hypot(dy);
        let rot1 = if trans < 1e-9 {
            0.0
        } else {
            wrap_angle(dy.atan2(dx) - from.theta)
        };
        let rot2 = wrap_angle(to.theta - from.theta - rot1);
        Control::Odometry {
            rot1,
            trans,
            rot2,
            dt,
        }
    }

    /// The time this control spans \[s\].
    pub fn dt(&self) -> f64 {
        match *self {
            Control::Velocity { dt, .. }
            | Control::Odometry { dt, .. }
            | Control::Ackermann { dt, .. } => dt,
        }
    }

    /// The control as a vector `u` (unused components zero).
    pub fn as_vector(&self) -> Vector3<f64> {
        match *self {
            Control::Velocity { v, w, .. } => Vector3::new(v, w, 0.0),
            Control::Odometry {
                rot1, trans, rot2, ..
            } => Vector3::new(rot1, trans, rot2),
            Control::Ackermann { speed, steer, .. } => Vector3::new(speed, steer, 0.0),
        }
    }

    /// The same kind of control with `u` replaced (used by finite-difference tests and the
    /// simulator's noisy controls).
    pub fn with_vector(&self, u: &Vector3<f64>) -> Control {
        match *self {
            Control::Velocity { dt, .. } => Control::Velocity {
                v: u[0],
                w: u[1],
                dt,
            },
            Control::Odometry { dt, .. } => Control::Odometry {
                rot1: u[0],
                trans: u[1],
                rot2: u[2],
                dt,
            },
            Control::Ackermann { dt, .. } => Control::Ackermann {
                speed: u[0],
                steer: u[1],
                dt,
            },
        }
    }

    /// The control an odometry calibration `c = [ε_v, ε_ω, b_ω]` says was executed, and
    /// `D = ∂u'/∂c` (the corrected control is linear in `c`: `u' = u + D c`). See
    /// [`crate::slam::OdometryCalibration`] for what each component does to each kind.
    pub fn calibrated(&self, c: &Vector3<f64>) -> (Control, Matrix3<f64>) {
        let d = match *self {
            Control::Velocity { v, w, .. } => Matrix3::new(v, 0.0, 0.0, 0.0, w, 1.0, 0.0, 0.0, 0.0),
            Control::Odometry {
                rot1,
                trans,
                rot2,
                dt,
            } => Matrix3::new(0.0, rot1, 0.5 * dt, trans, 0.0, 0.0, 0.0, rot2, 0.5 * dt),
            Control::Ackermann { speed, steer, .. } => {
                Matrix3::new(speed, 0.0, 0.0, 0.0, steer, 1.0, 0.0, 0.0, 0.0)
            }
        };
        (self.with_vector(&(self.as_vector() + d * c)), d)
    }

    fn name(&self) -> &'static str {
        match self {
            Control::Velocity { .. } => "velocity",
            Control::Odometry { .. } => "odometry",
            Control::Ackermann { .. } => "ackermann",
        }
    }
}

/// Why a control cannot be applied.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[allow(missing_docs)] // a variant's fields are the values its message names
pub enum MotionError {
    /// The control's kind differs from the session's model.
    #[error("a {control} control was given to a {model} motion model")]
    WrongControl {
        model: &'static str,
        control: &'static str,
    },
    /// A component is NaN or infinite.
    #[error("control components must be finite")]
    NonFinite,
    /// `dt` is negative.
    #[error("dt must not be negative (got {0})")]
    NegativeDt(f64),
    /// A component or `dt` exceeds [`MAX_CONTROL`]: no robot moves like that, and squaring it
    /// in the noise model would overflow.
    #[error("control components and dt must be at most {MAX_CONTROL:e} in magnitude")]
    OutOfRange,
    /// The steering angle puts the encoder on the turning centre (`1 − tan φ·H/L = 0`) or is
    /// at ±π/2.
    #[error("steering angle {0} rad is outside the car's geometry")]
    SteeringOutOfRange(f64),
}

/// Largest magnitude accepted for any control component or `dt`.
pub const MAX_CONTROL: f64 = 1e6;

/// Control-space and pose-space motion noise.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct MotionNoise {
    /// Thrun's α1..α4: control-space variances proportional to the squared controls.
    pub alphas: [f64; 4],
    /// Pose-space noise density `Q` [per second], added as `Q·dt`. Its effect on the filter
    /// does not depend on how often controls arrive, unlike the per-control `alphas`.
    pub pose_noise: Matrix3<f64>,
}

/// The result of moving one pose by one control.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionStep {
    /// The predicted pose `g(x, u)`.
    pub pose: Pose2,
    /// `G = ∂g/∂x`.
    pub g: Matrix3<f64>,
    /// `V = ∂g/∂u` (columns of unused control components are zero).
    pub v: Matrix3<f64>,
}

impl MotionModel {
    /// The model's wire name.
    pub fn name(&self) -> &'static str {
        match self {
            MotionModel::Velocity => "velocity",
            MotionModel::Odometry => "odometry",
            MotionModel::Ackermann(_) => "ackermann",
        }
    }

    /// Checks a control against this model before anything is changed.
    pub fn validate(&self, control: &Control) -> Result<(), MotionError> {
        let matches = matches!(
            (self, control),
            (MotionModel::Velocity, Control::Velocity { .. })
                | (MotionModel::Odometry, Control::Odometry { .. })
                | (MotionModel::Ackermann(_), Control::Ackermann { .. })
        );
        if !matches {
            return Err(MotionError::WrongControl {
                model: self.name(),
                control: control.name(),
            });
        }
        let u = control.as_vector();
        if !(u.iter().all(|c| c.is_finite()) && control.dt().is_finite()) {
            return Err(MotionError::NonFinite);
        }
        if control.dt() < 0.0 {
            return Err(MotionError::NegativeDt(control.dt()));
        }
        if u.iter().any(|c| c.abs() > MAX_CONTROL) || control.dt() > MAX_CONTROL {
            return Err(MotionError::OutOfRange);
        }
        if let (MotionModel::Ackermann(geo), Control::Ackermann { steer, .. }) = (self, control) {
            let d = 1.0 - steer.tan() * geo.encoder_offset / geo.wheelbase;
            if steer.abs() >= std::f64::consts::FRAC_PI_2 - 1e-6 || d.abs() < 1e-6 {
                return Err(MotionError::SteeringOutOfRange(*steer));
            }
        }
        Ok(())
    }

    /// Moves `pose` by `control`, returning the new pose and the Jacobians `G` and `V`.
    pub fn step(&self, pose: &Pose2, control: &Control) -> Result<MotionStep, MotionError> {
        self.validate(control)?;
        Ok(match (*self, *control) {
            (MotionModel::Velocity, Control::Velocity { v, w, dt }) => arc(pose, v, w, dt),
            (
                MotionModel::Odometry,
                Control::Odometry {
                    rot1, trans, rot2, ..
                },
            ) => odometry(pose, rot1, trans, rot2),
            (MotionModel::Ackermann(geo), Control::Ackermann { speed, steer, dt }) => {
                ackermann(pose, &geo, speed, steer, dt)
            }
            _ => unreachable!("validate checked the control kind"),
        })
    }

    /// The pose-space motion noise `R = V M Vᵀ + Q·dt` for a control.
    pub fn noise(&self, step: &MotionStep, control: &Control, noise: &MotionNoise) -> Matrix3<f64> {
        let a = noise.alphas;
        let u = control.as_vector();
        let m = match control {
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
        };
        let vm = step.v * Matrix3::from_diagonal(&m);
        vm * step.v.transpose() + noise.pose_noise * control.dt()
    }
}

/// `s(φ) = sin φ / φ`, `c(φ) = (1 − cos φ) / φ` and their derivatives, by series near zero.
fn arc_terms(phi: f64) -> (f64, f64, f64, f64) {
    if phi.abs() < 1e-4 {
        let p2 = phi * phi;
        let s = 1.0 - p2 / 6.0 + p2 * p2 / 120.0;
        let c = phi / 2.0 - phi * p2 / 24.0;
        let ds = -phi / 3.0 + phi * p2 / 30.0;
        let dc = 0.5 - p2 / 8.0 + p2 * p2 / 144.0;
        (s, c, ds, dc)
    } else {
        let (sn, cs) = phi.sin_cos();
        let s = sn / phi;
        let c = (1.0 - cs) / phi;
        let ds = (phi * cs - sn) / (phi * phi);
        let dc = (phi * sn - (1.0 - cs)) / (phi * phi);
        (s, c, ds, dc)
    }
}

/// The exact arc of the velocity model; `V` columns are (∂/∂v, ∂/∂ω).
fn arc(pose: &Pose2, v: f64, w: f64, dt: f64) -> MotionStep {
    let (st, ct) = pose.theta.sin_cos();
    let (s, c, ds, dc) = arc_terms(w * dt);
    let fx = ct * s - st * c; // displacement direction per metre, x
    let fy = st * s + ct * c;
    let d = v * dt;
    let pose_new = Pose2::new(pose.x + d * fx, pose.y + d * fy, pose.theta + w * dt);
    let g = Matrix3::new(1.0, 0.0, -d * fy, 0.0, 1.0, d * fx, 0.0, 0.0, 1.0);
    // ∂/∂ω: d·(cos θ s' − sin θ c')·dt, d·(sin θ s' + cos θ c')·dt, dt
    let v_jac = Matrix3::new(
        dt * fx,
        d * dt * (ct * ds - st * dc),
        0.0,
        dt * fy,
        d * dt * (st * ds + ct * dc),
        0.0,
        0.0,
        dt,
        0.0,
    );
    MotionStep {
        pose: pose_new,
        g,
        v: v_jac,
    }
}

fn odometry(pose: &Pose2, rot1: f64, trans: f64, rot2: f64) -> MotionStep {
    let (sa, ca) = (pose.theta + rot1).sin_cos();
    let pose_new = Pose2::new(
        pose.x + trans * ca,
        pose.y + trans * sa,
        pose.theta + rot1 + rot2,
    );
    let g = Matrix3::new(1.0, 0.0, -trans * sa, 0.0, 1.0, trans * ca, 0.0, 0.0, 1.0);
    let v = Matrix3::new(-trans * sa, ca, 0.0, trans * ca, sa, 0.0, 1.0, 0.0, 1.0);
    MotionStep {
        pose: pose_new,
        g,
        v,
    }
}

fn ackermann(pose: &Pose2, geo: &AckermannGeometry, speed: f64, steer: f64, dt: f64) -> MotionStep {
    let l = geo.wheelbase;
    let h = geo.encoder_offset;
    let t = steer.tan();
    let sec2 = 1.0 + t * t;
    let den = 1.0 - t * h / l;
    let vc = speed / den;
    let w = vc * t / l;
    // ∂(v_c, ω)/∂(speed, steer)
    let dvc_ds = 1.0 / den;
    let dvc_dphi = speed * (h / l) * sec2 / (den * den);
    let dw_ds = t / (l * den);
    let dw_dphi = (dvc_dphi * t + vc * sec2) / l;
    let mut step = arc(pose, vc, w, dt);
    let j = Matrix3::new(dvc_ds, dvc_dphi, 0.0, dw_ds, dw_dphi, 0.0, 0.0, 0.0, 0.0);
    step.v *= j;
    step
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    fn fd_g(model: &MotionModel, pose: &Pose2, u: &Control) -> Matrix3<f64> {
        let h = 1e-6;
        let mut g = Matrix3::zeros();
        for k in 0..3 {
            let mut p = [pose.x, pose.y, pose.theta];
            let mut m = p;
            p[k] += h;
            m[k] -= h;
            // Do not wrap: the FD pose may cross ±π only if theta is there; tests avoid it.
            let a = model
                .step(
                    &Pose2 {
                        x: p[0],
                        y: p[1],
                        theta: p[2],
                    },
                    u,
                )
                .unwrap()
                .pose;
            let b = model
                .step(
                    &Pose2 {
                        x: m[0],
                        y: m[1],
                        theta: m[2],
                    },
                    u,
                )
                .unwrap()
                .pose;
            g[(0, k)] = (a.x - b.x) / (2.0 * h);
            g[(1, k)] = (a.y - b.y) / (2.0 * h);
            g[(2, k)] = wrap_angle(a.theta - b.theta) / (2.0 * h);
        }
        g
    }

    fn fd_v(model: &MotionModel, pose: &Pose2, u: &Control, ncols: usize) -> Matrix3<f64> {
        let h = 1e-6;
        let mut v = Matrix3::zeros();
        let u0 = u.as_vector();
        for k in 0..ncols {
            let mut up = u0;
            let mut um = u0;
            up[k] += h;
            um[k] -= h;
            let a = model.step(pose, &u.with_vector(&up)).unwrap().pose;
            let b = model.step(pose, &u.with_vector(&um)).unwrap().pose;
            v[(0, k)] = (a.x - b.x) / (2.0 * h);
            v[(1, k)] = (a.y - b.y) / (2.0 * h);
            v[(2, k)] = wrap_angle(a.theta - b.theta) / (2.0 * h);
        }
        v
    }

    fn check(model: MotionModel, pose: Pose2, u: Control, ncols: usize) {
        let step = model.step(&pose, &u).unwrap();
        assert_relative_eq!(step.g, fd_g(&model, &pose, &u), epsilon = 1e-7);
        assert_relative_eq!(step.v, fd_v(&model, &pose, &u, ncols), epsilon = 1e-6);
    }

    #[test]
    fn velocity_jacobians_match_finite_differences() {
        let pose = Pose2::new(1.0, -2.0, 0.8);
        for &(v, w) in &[
            (1.0, 0.5),
            (0.7, -1.3),
            (2.0, 1e-7),
            (1.5, 0.0),
            (-0.5, 0.3),
        ] {
            check(
                MotionModel::Velocity,
                pose,
                Control::Velocity { v, w, dt: 0.4 },
                2,
            );
        }
    }

    #[test]
    fn velocity_straight_limit_is_continuous() {
        let pose = Pose2::new(0.0, 0.0, 0.3);
        let m = MotionModel::Velocity;
        let at = |w: f64| {
            m.step(&pose, &Control::Velocity { v: 2.0, w, dt: 1.0 })
                .unwrap()
        };
        let straight = at(0.0);
        assert_relative_eq!(straight.pose.x, 2.0 * 0.3f64.cos(), epsilon = 1e-15);
        assert_relative_eq!(straight.pose.y, 2.0 * 0.3f64.sin(), epsilon = 1e-15);
        // Both sides of the series switch agree to well below the switch's truncation error.
        // (The book's form loses ~1e-16/w to cancellation, so compare it only where w is large
        // enough for it to be accurate.)
        assert!((at(1e-10).pose.x - straight.pose.x).abs() < 1e-9);
        for w in [0.99e-4, 1.01e-4, -1e-4] {
            let s = at(w);
            let exact_x = -2.0 / w * 0.3f64.sin() + 2.0 / w * (0.3 + w).sin();
            assert!((s.pose.x - exact_x).abs() < 1e-9, "w={w}");
            assert!((s.pose.x - straight.pose.x).abs() < 1e-3);
        }
        let l = at(0.99e-4);
        let r = at(1.01e-4);
        // V changes by about v·dt³/3 per unit ω here, so 2e-6 apart they differ by ~1e-6;
        // a jump at the switch would be far larger.
        assert!((l.v - r.v).abs().max() < 2e-6);
    }

    #[test]
    fn velocity_matches_book_arc() {
        let pose = Pose2::new(0.5, 0.2, -1.0);
        let (v, w, dt) = (1.2, 0.9, 0.5);
        let s = MotionModel::Velocity
            .step(&pose, &Control::Velocity { v, w, dt })
            .unwrap();
        let r = v / w;
        assert_relative_eq!(
            s.pose.x,
            pose.x - r * pose.theta.sin() + r * (pose.theta + w * dt).sin(),
            epsilon = 1e-12
        );
        assert_relative_eq!(
            s.pose.y,
            pose.y + r * pose.theta.cos() - r * (pose.theta + w * dt).cos(),
            epsilon = 1e-12
        );
    }

    #[test]
    fn odometry_jacobians_match_finite_differences() {
        let pose = Pose2::new(-1.0, 3.0, 2.0);
        check(
            MotionModel::Odometry,
            pose,
            Control::Odometry {
                rot1: 0.2,
                trans: 0.5,
                rot2: -0.1,
                dt: 0.1,
            },
            3,
        );
    }

    #[test]
    fn odometry_from_poses_roundtrips() {
        let a = Pose2::new(1.0, 1.0, 0.4);
        let b = Pose2::new(1.5, 1.8, -0.2);
        let u = Control::odometry_from_poses(&a, &b, 0.1);
        let s = MotionModel::Odometry.step(&a, &u).unwrap();
        assert_relative_eq!(s.pose.x, b.x, epsilon = 1e-12);
        assert_relative_eq!(s.pose.y, b.y, epsilon = 1e-12);
        assert_relative_eq!(s.pose.theta, b.theta, epsilon = 1e-12);
    }

    #[test]
    fn ackermann_jacobians_match_finite_differences() {
        let geo = AckermannGeometry {
            wheelbase: 2.83,
            encoder_offset: 0.76,
        };
        let pose = Pose2::new(3.0, 1.0, 1.1);
        for steer in [0.0, 0.1, -0.3] {
            check(
                MotionModel::Ackermann(geo),
                pose,
                Control::Ackermann {
                    speed: 3.0,
                    steer,
                    dt: 0.025,
                },
                2,
            );
        }
    }

    #[test]
    fn ackermann_turns_about_rear_axle() {
        let geo = AckermannGeometry {
            wheelbase: 2.0,
            encoder_offset: 0.0,
        };
        // steering 45°: turning radius L / tan φ = 2 m; a quarter circle takes π m of travel.
        let s = MotionModel::Ackermann(geo)
            .step(
                &Pose2::default(),
                &Control::Ackermann {
                    speed: std::f64::consts::PI,
                    steer: std::f64::consts::FRAC_PI_4,
                    dt: 1.0,
                },
            )
            .unwrap();
        assert_relative_eq!(s.pose.x, 2.0, epsilon = 1e-12);
        assert_relative_eq!(s.pose.y, 2.0, epsilon = 1e-12);
        assert_relative_eq!(s.pose.theta, std::f64::consts::FRAC_PI_2, epsilon = 1e-12);
    }

    #[test]
    fn bad_controls_are_typed_errors() {
        let m = MotionModel::Velocity;
        let p = Pose2::default();
        assert!(matches!(
            m.step(
                &p,
                &Control::Velocity {
                    v: 1.0,
                    w: 0.0,
                    dt: -1.0
                }
            ),
            Err(MotionError::NegativeDt(_))
        ));
        assert!(matches!(
            m.step(
                &p,
                &Control::Velocity {
                    v: f64::NAN,
                    w: 0.0,
                    dt: 1.0
                }
            ),
            Err(MotionError::NonFinite)
        ));
        assert!(matches!(
            m.step(
                &p,
                &Control::Ackermann {
                    speed: 1.0,
                    steer: 0.0,
                    dt: 1.0
                }
            ),
            Err(MotionError::WrongControl { .. })
        ));
        assert!(m
            .step(
                &p,
                &Control::Velocity {
                    v: 1.0,
                    w: 0.0,
                    dt: 0.0
                }
            )
            .is_ok());
    }

    #[test]
    fn noise_maps_control_noise_and_adds_pose_density() {
        let m = MotionModel::Velocity;
        let u = Control::Velocity {
            v: 1.0,
            w: 0.5,
            dt: 2.0,
        };
        let step = m.step(&Pose2::default(), &u).unwrap();
        let q = Matrix3::from_diagonal(&Vector3::new(0.01, 0.02, 0.03));
        let n = MotionNoise {
            alphas: [0.1, 0.2, 0.3, 0.4],
            pose_noise: q,
        };
        let r = m.noise(&step, &u, &n);
        let mm = Matrix3::from_diagonal(&Vector3::new(0.1 + 0.2 * 0.25, 0.3 + 0.4 * 0.25, 0.0));
        assert_relative_eq!(
            r,
            step.v * mm * step.v.transpose() + q * 2.0,
            epsilon = 1e-14
        );
    }
}
