//! The default session settings for MRCLAM and the noise figures they use.

use crate::http::dto::{
    AssociationConfigDto, CalibrationDto, GateConsensusDto, LinearizationDto, MotionDto,
    MotionModelName, PoseDto, SensorDto, SessionSpecDto, SmootherConfigDto, UpdateOrderDto,
};
use crate::slam::Pose2;

/// Noise figures for MRCLAM, from [`analyze`](super::analyze) over all five robots of
/// Dataset 6 (pooled; `slamd replay mrclam DIR --robot 1,2,3,4,5 --analyze` prints them,
/// docs/mrclam.md explains each). None was tuned on the replay's score.
pub mod noise {
    /// Position noise density along x and y [m²/s]: the fitted forward density (2.0e-4), used
    /// in every direction since `pose_noise` is world-frame.
    pub const POSITION: f64 = 2.0e-4;
    /// Heading noise density [rad²/s]: the fitted heading density.
    pub const HEADING: f64 = 1.1e-3;
    /// Range σ \[m\]: the white residual σ (0.171) × √τ for its serial correlation (τ = 10.6).
    pub const RANGE_STD: f64 = 0.56;
    /// Bearing σ \[rad\]: the white residual σ (0.0114) × √τ (τ = 8.4).
    pub const BEARING_STD: f64 = 0.033;
    /// Initial position σ: Vicon is millimetre-accurate, this leaves room for the interpolation
    /// to the first odometry time \[m\].
    pub const INITIAL_POSITION_STD: f64 = 0.005;
    /// Initial heading σ \[rad\].
    pub const INITIAL_HEADING_STD: f64 = 0.005;
}

/// The fixed-lag smoother's lag \[s\]: the typical dead-reckoning stretch of Dataset 6, the
/// time-weighted median of the gaps longer than 5 s between a robot's landmark sightings,
/// pooled over the five robots (29 s; 27-31 s for thresholds of 1-10 s), so that a keyframe
/// taken as a typical gap opens is still in the window when landmarks come back.
/// docs/mrclam.md shows other lags.
pub const SMOOTHER_LAG: f64 = 30.0;

/// Seconds between the smoother's keyframes: over 1 s the odometry errs by about 1 cm and
/// 0.04 rad (the `--analyze` windows), well below the filter's own error, so the path between
/// two keyframes can follow the filter's relative motion.
pub const KEYFRAME_EVERY: f64 = 1.0;

/// The default session for an MRCLAM robot starting at `initial`: velocity model with
/// per-second pose noise only (per-control alphas at 67 Hz would make the filter over-confident),
/// the measured sensor noise, known correspondences, the 0.9999 outlier gate against misread
/// barcodes, and first-estimates Jacobians for landmarks with a step's sightings in one joint
/// update, so that every Jacobian of a step is taken at the step's predicted pose (the FEJ
/// condition; docs/mrclam.md has the diagnosis behind it and the alternatives measured), and
/// a fixed-lag smoother of [`SMOOTHER_LAG`] for the path (the filtered pose is the same without
/// it; the smoothed path is read back as well and scored beside it), and the gate consensus
/// (refusals of three landmarks within a second mean the pose is lost, not the names: on
/// Dataset 6 it never fires, on an odometry that over-turns it keeps the filter from staying
/// confident and wrong; docs/mrclam.md, *Stress*).
pub fn default_config(initial: Pose2) -> SessionSpecDto {
    let diag =
        |a: f64, b: f64, c: f64| vec![vec![a, 0.0, 0.0], vec![0.0, b, 0.0], vec![0.0, 0.0, c]];
    let p0 = noise::INITIAL_POSITION_STD.powi(2);
    let h0 = noise::INITIAL_HEADING_STD.powi(2);
    SessionSpecDto {
        name: None,
        initial_pose: Some(PoseDto::from(initial)),
        initial_covariance: Some(diag(p0, p0, h0)),
        motion: Some(MotionDto {
            model: Some(MotionModelName::Velocity),
            alphas: Some(vec![0.0; 4]),
            pose_noise: Some(diag(noise::POSITION, noise::POSITION, noise::HEADING)),
            calibration: Some(CalibrationDto {
                enabled: Some(true),
                ..CalibrationDto::default()
            }),
            ..MotionDto::default()
        }),
        sensor: Some(SensorDto {
            range_std: Some(noise::RANGE_STD),
            bearing_std: Some(noise::BEARING_STD),
            ..SensorDto::default()
        }),
        association: Some(AssociationConfigDto {
            outlier_gate: Some(0.9999),
            ..AssociationConfigDto::default()
        }),
        update: Some(UpdateOrderDto::Joint),
        linearization: Some(LinearizationDto::FirstEstimate),
        smoother: Some(SmootherConfigDto {
            lag_s: SMOOTHER_LAG,
            keyframe_every_s: Some(KEYFRAME_EVERY),
        }),
        gate_consensus: Some(GateConsensusDto::default()),
        ..SessionSpecDto::default()
    }
}
