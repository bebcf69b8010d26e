//! The EKF-SLAM estimator (Thrun, Burgard & Fox, *Probabilistic Robotics*, ch. 10).
//!
//! - [`geometry`]: poses and angle wrapping.
//! - [`motion`]: velocity, odometry and Ackermann models with Jacobians `G`, `V`.
//! - [`measurement`]: the range-bearing sensor, its Jacobians and inverse model.
//! - [`smoother`]: the smoothed path between the keyframes a fixed-lag smoother clones.
//! - [`state`]: the joint Gaussian and its in-place O(n²) covariance operations.
//! - [`layout`]: where each pose, clone and landmark sits in the state, and its labels.
//! - [`filter`]: the filter of one or more robots: prediction, measurement Jacobians, updates
//!   (sequential, joint or iterated), augmentation, removal, keyframes, snapshots, NIS/NEES.
//! - [`association`]: maximum likelihood with mutual exclusion, and JCBB.
//! - [`landmarks`]: provisional features and evidence-counter pruning.
//! - [`chi2`]: χ² quantiles for the gates.
//! - [`config`]: everything a session chooses at creation.
pub mod association;
pub mod chi2;
pub mod config;
pub mod filter;
pub mod geometry;
pub mod landmarks;
pub mod layout;
pub mod measurement;
pub mod motion;
pub mod smoother;
pub mod state;

pub use config::{
    AssociationConfig, AssociationMode, FilterConfig, GateConsensus, Initiation, LandmarkPolicy,
    Linearization, LocalAreaConfig, OdometryCalibration, PrunePolicy, RobotModel, SensorRegion,
    SignatureMode, SmootherConfig, UpdateOrder, CALIBRATION_DIM, IEKF_MAX_HALVINGS,
    IEKF_MAX_ITERATIONS, IEKF_TOLERANCE, MAX_CLONE_SLOTS,
};
pub use filter::{
    is_valid_landmark_name, CloneRing, EkfSlam, FilterSnapshot, FilterStats, GateRecord,
    HeldClosure, InputError, KeyframeTaken, Landmark, LandmarkId, RejectReason, RobotSighting,
    SightingOutcome, SightingStatus, SnapshotError, StepReport, UpdateError,
    MAX_LANDMARK_NAME_CHARS, MAX_MEASUREMENT,
};
pub use geometry::{wrap_angle, Pose2};
pub use landmarks::Provisional;
pub use layout::{StateLayout, POSE_DIM};
pub use measurement::{Observation, SensorModel};
pub use motion::{AckermannGeometry, Control, MotionError, MotionModel, MotionNoise, MAX_CONTROL};
pub use state::GaussianState;
