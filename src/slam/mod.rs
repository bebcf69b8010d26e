//! The EKF-SLAM estimator (Thrun, Burgard & Fox, *Probabilistic Robotics*, ch. 10).
pub mod geometry;
pub mod measurement;
pub mod motion;

pub use geometry::{wrap_angle, Pose2};
pub use measurement::{Observation, SensorModel};
pub use motion::{AckermannGeometry, Control, MotionError, MotionModel, MotionNoise};
