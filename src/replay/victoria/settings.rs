//! The default session settings for Victoria Park, with the reasons for each.

use super::*;
use crate::http::dto::{
    AssociationConfigDto, AssociationModeDto, LandmarkPolicyDto, MotionDto, MotionModelName,
    PoseDto, PrunePolicyDto, SensorDto, SessionSpecDto, UpdateOrderDto,
};
use crate::slam::Pose2;

/// The default settings and the reasons for them; docs/victoria-park.md has the measurements
/// and the sensitivity of the result to each.
pub mod defaults {
    /// Detections beyond this are not sent, and the sensor region ends here \[m\]. Half of the
    /// extractor's detections are within 24 m and 95 % within 45 m. Far trunks are the ones
    /// hidden behind near ones, so beyond ~40 m "should have been seen" (pruning, provisional
    /// misses) stops meaning much, and their centres are fitted to a handful of returns. 40 m
    /// keeps 92 % of the detections; 30 m and 50 m both score worse against GPS.
    pub const MAX_RANGE: f64 = 40.0;
    /// The laser sees the half-plane ahead: the extractor reports angles in [0, π].
    pub const FOV: f64 = std::f64::consts::PI;
    /// Range σ of a trunk centre \[m\]. Sightings against the final map have a robust σ of
    /// 0.11 m but an RMS of 0.21 m (heavy tails: the centre of a circle fitted to one side of
    /// a trunk), and a trunk's error repeats from scan to scan; σ must cover the tails, or
    /// good sightings fall outside the match gate and start duplicate trees (with 0.15 m the
    /// RMSE against GPS goes from 1.8 m to 2.7 m).
    pub const RANGE_STD: f64 = 0.3;
    /// Bearing σ \[rad\] (0.57°): robust σ 0.005 rad, RMS 0.015 rad against the final map.
    pub const BEARING_STD: f64 = 0.01;
    /// Period of the input rows \[s\]: per-row control noise averages out over a second at
    /// this rate, so the α below are per-second figures divided by it.
    pub const INPUT_PERIOD: f64 = 0.025;
    /// Speed variance per input row as a share of the speed squared (α1): 0.8 % of the
    /// distance per √s. Over one-second windows GPS and encoder distance agree to a median
    /// ratio of 1.002, so the encoder is not where the error is.
    pub const ALPHA_SPEED: f64 = 0.008 * 0.008 / INPUT_PERIOD;
    /// Steering variance per input row per squared steering angle (α4): 10 % of the angle per
    /// √s. Tyre slip and the linkage make sharp turns the worst-predicted motion: with 1.6 %
    /// and tighter sensor and heading noise the filter loses its trees in the tight turn at
    /// t ≈ 586 s (37 m RMSE), with 10 % the same settings hold (1.9 m).
    pub const ALPHA_STEER: f64 = 0.1 * 0.1 / INPUT_PERIOD;
    /// Position noise density, world frame [m²/s] ((0.17 m)² per second): side slip and the
    /// bumps of a grass park, whatever the steering.
    pub const POSITION_DENSITY: f64 = 0.03;
    /// Heading noise density [rad²/s] ((0.4°)² per second) for heading drift on straight
    /// runs. With the rest of these settings the result is flat from 1e-5 to 3e-4.
    pub const HEADING_DENSITY: f64 = 5e-5;
    /// Sightings a trunk needs before it joins the state: no singletons, and clutter (people,
    /// posts, the car's own returns) rarely repeats three times in one place.
    pub const CONFIRM_AFTER: u32 = 3;
    /// Steps a provisional trunk survives unseen: 225 steps are ~5 s of 40 Hz inputs (the
    /// timeout counts steps, not scans).
    pub const PROVISIONAL_TIMEOUT: u64 = 225;
    /// Scans that should have seen a provisional trunk but did not before it is forgotten.
    pub const PROVISIONAL_MAX_MISSES: u32 = 3;
    /// Evidence lost per scan in which a landmark should have been seen but was not. A
    /// quarter of a hit keeps every tree detected in more than a fifth of the scans that
    /// should see it; trees behind trees are often missed, and the region test knows nothing
    /// of occlusion.
    pub const PRUNE_MISS: f64 = 0.25;
    /// Evidence below which a landmark is removed.
    pub const PRUNE_THRESHOLD: f64 = -3.0;
}

/// The default session for Victoria Park with association `mode`, starting at `initial`.
pub fn default_config(mode: AssociationModeDto, initial: Pose2) -> SessionSpecDto {
    use defaults::*;
    let diag =
        |a: f64, b: f64, c: f64| vec![vec![a, 0.0, 0.0], vec![0.0, b, 0.0], vec![0.0, 0.0, c]];
    SessionSpecDto {
        name: None,
        initial_pose: Some(PoseDto::from(initial)),
        initial_covariance: Some(diag(0.0, 0.0, 0.0)),
        motion: Some(MotionDto {
            model: Some(MotionModelName::Ackermann),
            alphas: Some(vec![ALPHA_SPEED, 0.0, 0.0, ALPHA_STEER]),
            pose_noise: Some(diag(POSITION_DENSITY, POSITION_DENSITY, HEADING_DENSITY)),
            wheelbase: Some(car::WHEELBASE),
            encoder_offset: Some(car::ENCODER_OFFSET),
            calibration: None,
        }),
        sensor: Some(SensorDto {
            range_std: Some(RANGE_STD),
            range_std_per_m: None,
            bearing_std: Some(BEARING_STD),
            max_range: Some(MAX_RANGE),
            fov: Some(FOV),
            offset: Some(PoseDto::from(laser_in_robot())),
            signature: None,
        }),
        association: Some(AssociationConfigDto {
            mode: Some(mode),
            outlier_gate: Some(0.9999),
            match_gate: Some(0.99),
            new_landmark_gate: Some(0.9999),
        }),
        landmarks: Some(LandmarkPolicyDto {
            confirm_after: Some(CONFIRM_AFTER),
            provisional_timeout: Some(PROVISIONAL_TIMEOUT),
            provisional_max_misses: Some(PROVISIONAL_MAX_MISSES),
            max_landmarks: None,
            initiation: None,
            prune: Some(PrunePolicyDto {
                hit: Some(1.0),
                miss: Some(PRUNE_MISS),
                threshold: Some(PRUNE_THRESHOLD),
                max: Some(10.0),
            }),
        }),
        update: Some(UpdateOrderDto::Joint),
        linearization: None,
        max_landmarks: None,
        ..SessionSpecDto::default()
    }
}
