//! Simulated worlds and robots with ground truth, for EKF-SLAM tests, benchmarks and the demo.
//!
//! A [`Scenario`] names everything about a simulation: the landmark [`Layout`], the motion
//! model and its noise, the sensor and its noise, clutter and misses, speed, `dt` and laps.
//! [`Scenario::run`] generates the [`World`], drives the robot once or more around a closed
//! [`Trajectory`] fitted to the layout, and returns a [`Run`]: per step the commanded control
//! and the scan's sightings (what a filter is fed), plus the true poses and landmarks (what it
//! is judged by). Everything is drawn from ChaCha8 streams seeded by the scenario, so a
//! scenario always yields a bit-identical run, and the streams are independent: the world,
//! the motion, the sensor noise, the misses, the clutter and the sighting order each have
//! their own, so e.g. adding clutter leaves the true path and the true sightings unchanged.
//!
//! # Noise semantics
//!
//! The simulator draws its noise from exactly the distributions the filter assumes, so that
//! an EKF fed a run is consistent (its errors match its covariance, up to linearisation):
//!
//! - **Controls.** A pure-pursuit driver steers the *true* pose along the path and issues a
//!   commanded control `u`: `Velocity { v, w, dt }`, `Ackermann { speed, steer, dt }` (steering
//!   clamped to ±[`MAX_STEER`]), or for the odometry model `Odometry` built with
//!   [`Control::odometry_from_poses`](crate::slam::Control::odometry_from_poses) from two
//!   successive odometry readings (the previous reading moved by the commanded arc). `u` is
//!   what the filter receives.
//! - **Motion.** The robot actually executes `u_true = u + ε`, `ε ~ N(0, M(u))`, where `M` is
//!   the diagonal [`MotionModel::noise`](crate::slam::MotionModel::noise) builds from
//!   [`MotionNoise::alphas`](crate::slam::MotionNoise): `diag(α1 u0² + α2 u1², α3 u0² + α4 u1²)`
//!   for velocity and Ackermann controls, and for odometry the three-component form over
//!   `(rot1, trans, rot2)`. The true pose is moved by
//!   [`MotionModel::step`](crate::slam::MotionModel::step) with `u_true`, then world-frame pose
//!   noise `η ~ N(0, Q·dt)` is added (`Q` = `MotionNoise::pose_noise`, any symmetric positive
//!   semidefinite matrix, zero included). To first order the pose error is `V ε + η`, with
//!   covariance `V M Vᵀ + Q·dt`, which is the filter's `R`.
//! - **Sightings.** After each step's motion (every `observe_every`-th step), every landmark
//!   within `[min_range, max_range]` and inside the field of view (`fov`, full angle about the
//!   sensor's forward axis) of the *sensor* pose — the robot composed with
//!   [`SensorModel::offset`](crate::slam::SensorModel) — is reported with range noise
//!   `N(0, σr²)` and bearing noise `N(0, σφ²)` (the bearing then wrapped), unless missed with
//!   probability `miss_prob`. The noise-free range and bearing are
//!   [`SensorModel::predict`](crate::slam::SensorModel::predict)'s, so conventions cannot
//!   drift apart. A range is always positive: a draw at or below zero is redrawn, which only
//!   affects landmarks a few σr from the sensor (the default 0.5 m `min_range` excludes them).
//!   A noisy bearing may fall slightly outside the field of view, as with a real sensor.
//! - **Clutter.** Each scan adds a Poisson(`clutter_rate`) number of false sightings, uniform
//!   in range over `(min_range, max_range]` (or up to [`UNLIMITED_CLUTTER_RANGE`]) and in bearing
//!   over the field of view, with a random signature from the landmarks' label set.
//! - **Order.** The sightings of a scan are shuffled, so association cannot lean on order.

pub mod city;
pub mod eval;
mod path;
pub mod random_worlds;
mod robot;
mod run;
mod scenario;
mod sensing;
mod world;

#[cfg(test)]
mod tests;

pub use path::{Trajectory, PATH_SPACING};
pub use robot::MAX_STEER;
pub use run::{Run, SimSighting, SimStep};
pub use scenario::{Scenario, SimError, CORNER_RADIUS};
pub use sensing::UNLIMITED_CLUTTER_RANGE;
pub use world::{Layout, TrueLandmark, World, LOOP_BAND};
