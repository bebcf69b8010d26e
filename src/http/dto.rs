//! Wire types of REST API v1 and their translation to and from domain types.
//!
//! Metres, radians, seconds; matrices are row-major nested arrays. Request types refuse
//! unknown fields, so a misspelt setting is an error instead of a silently ignored default.

use nalgebra::{Matrix2, Matrix3};
use serde::{Deserialize, Deserializer, Serialize};
use utoipa::ToSchema;

use super::error::ApiError;
use crate::sessions::{
    BatchEvent, BatchResult, Checkpoint, Fleet, LandmarkStatus, LandmarkView, MapSnapshot,
    SessionSpec, SessionStats, StateCopy, StepInput, StepStatus,
};
use crate::slam::{
    chi2, AckermannGeometry, AssociationConfig, AssociationMode, Control, FilterConfig,
    LandmarkPolicy, Linearization, MotionModel, MotionNoise, Observation, Pose2, PrunePolicy,
    RejectReason, SensorModel, SensorRegion, SightingOutcome, SightingStatus, SignatureMode,
    SmootherConfig, UpdateOrder, MAX_CLONE_SLOTS,
};

/// A row-major matrix.
pub type Matrix = Vec<Vec<f64>>;

/// Service default for `landmarks.max_landmarks`: P then stays under 8·4003² B ≈ 128 MB.
pub const DEFAULT_MAX_LANDMARKS: usize = 2000;

/// A planar pose.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PoseDto {
    /// [m], default 0.
    #[serde(default)]
    pub x: f64,
    /// [m], default 0.
    #[serde(default)]
    pub y: f64,
    /// Heading [rad], counter-clockwise from world x, default 0.
    #[serde(default)]
    pub theta: f64,
}

impl From<Pose2> for PoseDto {
    fn from(p: Pose2) -> Self {
        Self {
            x: p.x,
            y: p.y,
            theta: p.theta,
        }
    }
}

impl From<PoseDto> for Pose2 {
    fn from(p: PoseDto) -> Self {
        Pose2::new(p.x, p.y, p.theta)
    }
}

/// Kinematic model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum MotionModelName {
    /// Controls `{"v","w","dt"}` (Thrun §5.3).
    Velocity,
    /// Controls `{"rot1","trans","rot2","dt"}` or `{"from","to","dt"}` (Thrun §5.4).
    Odometry,
    /// Controls `{"speed","steer","dt"}`; needs `wheelbase`.
    Ackermann,
}

/// Motion model and noise.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(as = MotionConfig)]
pub struct MotionDto {
    /// Default `velocity`.
    pub model: Option<MotionModelName>,
    /// Thrun's α1..α4 (4 values ≥ 0), default `[0.01, 0.001, 0.001, 0.01]`.
    pub alphas: Option<Vec<f64>>,
    /// Pose-space noise density per second, 3×3 PSD over x, y, θ; default zero.
    pub pose_noise: Option<Matrix>,
    /// Ackermann only, required there: axle distance [m] > 0.
    pub wheelbase: Option<f64>,
    /// Ackermann only: lateral offset of the speed encoder, left positive [m]; default 0.
    pub encoder_offset: Option<f64>,
}

/// What signatures mean.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum SignatureModeName {
    /// Ignored (default).
    Ignore,
    /// A label that must match for association.
    Label,
    /// A third landmark state component observed with noise `std`.
    State,
}

/// Signature handling.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(as = SignatureConfig)]
pub struct SignatureModeDto {
    /// Default `ignore`.
    pub mode: Option<SignatureModeName>,
    /// Standard deviation for `state` mode (required there, > 0).
    pub std: Option<f64>,
}

/// The range-bearing sensor.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(as = SensorConfig)]
pub struct SensorDto {
    /// σr [m] > 0, default 0.1; with `range_std_per_m` the σ at zero range.
    pub range_std: Option<f64>,
    /// Growth of σr with range [m per m] ≥ 0: `σr(r) = range_std + range_std_per_m · r`,
    /// evaluated at the predicted range; default 0 (constant σr).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub range_std_per_m: Option<f64>,
    /// σφ [rad] > 0, default 0.02.
    pub bearing_std: Option<f64>,
    /// Largest range [m] > 0; absent or null means unlimited.
    pub max_range: Option<f64>,
    /// Full field-of-view angle centred on the sensor axis, in (0, 2π]; default 2π.
    pub fov: Option<f64>,
    /// Sensor pose in the robot frame; default the robot origin.
    pub offset: Option<PoseDto>,
    /// Default `{"mode": "ignore"}`.
    pub signature: Option<SignatureModeDto>,
}

/// Association mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
#[schema(as = AssociationModeName)]
pub enum AssociationModeDto {
    /// Each sighting names its landmark; a new name creates it (default).
    Known,
    /// Maximum likelihood with mutual exclusion.
    Nearest,
    /// Joint compatibility branch and bound.
    Jcbb,
}

/// Association and gates; every gate is a χ² probability in (0, 1].
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(as = AssociationSettings)]
pub struct AssociationConfigDto {
    /// Default `known`.
    pub mode: Option<AssociationModeDto>,
    /// Sightings beyond it are `rejected`; default 0.9999, `1` disables the gate.
    pub outlier_gate: Option<f64>,
    /// Unknown modes: a sighting may match inside it; default 0.99.
    pub match_gate: Option<f64>,
    /// Unknown modes: beyond it for every landmark a sighting starts a new one; default
    /// 0.9999; must not be below `match_gate`.
    pub new_landmark_gate: Option<f64>,
}

/// Evidence-counter pruning (Thrun §10.3.3).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(as = PruneConfig)]
pub struct PrunePolicyDto {
    /// Added per sighting, default 1.
    pub hit: Option<f64>,
    /// Subtracted per scan that should have seen it, default 1.
    pub miss: Option<f64>,
    /// Removal threshold, default −4.
    pub threshold: Option<f64>,
    /// Counter cap, default 10.
    pub max: Option<f64>,
}

/// Provisional landmarks, pruning and the map limit. Also accepted as `limits`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(as = LandmarksConfig)]
pub struct LandmarkPolicyDto {
    /// Sightings a new feature needs before it joins the state: default 1 in `known` mode,
    /// 3 in `nearest` and `jcbb`.
    pub confirm_after: Option<u32>,
    /// Steps a provisional feature survives unseen, default 50.
    pub provisional_timeout: Option<u64>,
    /// Scans that should have seen a provisional feature but did not, beyond which it is
    /// forgotten (clutter does not recur); default 2.
    pub provisional_max_misses: Option<u32>,
    /// Most landmarks in the state, default 2000 (bounded by the server's cap).
    pub max_landmarks: Option<usize>,
    /// Pruning; absent or null keeps every landmark.
    pub prune: Option<PrunePolicyDto>,
}

/// Update order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
#[schema(as = UpdateMode)]
pub enum UpdateOrderDto {
    /// One sighting at a time (Thrun Table 10.1; default).
    Sequential,
    /// All of a step's matched sightings in one stacked update.
    Joint,
    /// One sighting at a time, each an iterated EKF update: relinearised at the updated robot
    /// and landmark estimate (Gauss-Newton, up to 5 iterations); P is downdated once.
    Iterated,
}

/// Where landmark measurement Jacobians are evaluated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
#[schema(as = LinearizationName)]
pub enum LinearizationDto {
    /// At the current estimate (the textbook EKF; default).
    Current,
    /// At each landmark's first estimate (first-estimates Jacobians, Huang et al. 2008).
    FirstEstimate,
}

/// A fixed-lag smoother: the robot's last keyframe poses kept in the state as stochastic
/// clones, so later sightings correct the recent past (`GET …/trajectory?smoothed=true`).
/// Each clone adds 3 components to the state, so updates cost more by the square of the
/// grown state; the filtered pose is the same as without.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(as = SmootherSettings)]
pub struct SmootherConfigDto {
    /// How far back sightings still correct the path [s]: `ceil(lag_s / keyframe_every_s)`
    /// keyframes are kept, at most 256 (the resolved value is that count × `keyframe_every_s`).
    pub lag_s: f64,
    /// Control time between keyframes [s], default 1; between keyframes the path follows
    /// the filter's own relative motion.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub keyframe_every_s: Option<f64>,
}

/// Session settings: the body of `POST /v1/sessions` (every field optional) and, fully
/// resolved with the defaults filled in, the `config` of a session.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(as = SessionConfig)]
pub struct SessionSpecDto {
    /// A label for dashboards; at most 256 characters.
    pub name: Option<String>,
    /// Default the origin.
    pub initial_pose: Option<PoseDto>,
    /// 3×3 PSD over x, y, θ; default zero (the start defines the map frame).
    pub initial_covariance: Option<Matrix>,
    /// Motion model and noise.
    pub motion: Option<MotionDto>,
    /// The sensor.
    pub sensor: Option<SensorDto>,
    /// Association and gates.
    pub association: Option<AssociationConfigDto>,
    /// Landmark management and limits.
    #[serde(alias = "limits")]
    pub landmarks: Option<LandmarkPolicyDto>,
    /// Default `sequential`.
    pub update: Option<UpdateOrderDto>,
    /// Default `current`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub linearization: Option<LinearizationDto>,
    /// Shorthand for `landmarks.max_landmarks` (request only; must agree if both are given).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_landmarks: Option<usize>,
    /// Named robots sharing the map (a multi-robot session): each posts to
    /// `/v1/sessions/{id}/robots/{name}/steps`. Absent: one implicit robot, as always.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub robots: Option<Vec<super::robots::RobotSpecDto>>,
    /// Multi-robot sessions: the reorder window [s], default 0 (see docs/multi-robot.md).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reorder_window: Option<f64>,
    /// A fixed-lag smoother of the path (per robot in a multi-robot session); default off.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub smoother: Option<SmootherConfigDto>,
}

pub(crate) fn matrix3(what: &str, m: &Matrix) -> Result<Matrix3<f64>, ApiError> {
    if m.len() != 3 || m.iter().any(|r| r.len() != 3) {
        return Err(ApiError::invalid_covariance(format!(
            "{what}: must be a 3×3 array of rows"
        )));
    }
    Ok(Matrix3::from_fn(|r, c| m[r][c]))
}

/// A matrix as row-major nested arrays.
pub fn rows<R: nalgebra::Dim, C: nalgebra::Dim, S: nalgebra::RawStorage<f64, R, C>>(
    m: &nalgebra::Matrix<f64, R, C, S>,
) -> Matrix {
    (0..m.nrows())
        .map(|r| (0..m.ncols()).map(|c| m[(r, c)]).collect())
        .collect()
}

fn or<T>(v: Option<T>, d: T) -> T {
    v.unwrap_or(d)
}

impl MotionDto {
    pub(crate) fn to_domain(&self) -> Result<(MotionModel, MotionNoise), ApiError> {
        let d = FilterConfig::default().motion_noise;
        let model = match or(self.model, MotionModelName::Velocity) {
            MotionModelName::Velocity => MotionModel::Velocity,
            MotionModelName::Odometry => MotionModel::Odometry,
            MotionModelName::Ackermann => MotionModel::Ackermann(AckermannGeometry {
                wheelbase: self.wheelbase.ok_or_else(|| {
                    ApiError::invalid_config("motion.wheelbase: required for ackermann")
                })?,
                encoder_offset: or(self.encoder_offset, 0.0),
            }),
        };
        if !matches!(model, MotionModel::Ackermann(_))
            && (self.wheelbase.is_some() || self.encoder_offset.is_some())
        {
            return Err(ApiError::invalid_config(
                "motion.wheelbase and encoder_offset: only for ackermann",
            ));
        }
        let alphas = match &self.alphas {
            None => d.alphas,
            Some(a) => <[f64; 4]>::try_from(a.as_slice())
                .map_err(|_| ApiError::invalid_config("motion.alphas: exactly 4 values"))?,
        };
        let pose_noise = match &self.pose_noise {
            None => d.pose_noise,
            Some(m) => matrix3("motion.pose_noise", m)?,
        };
        Ok((model, MotionNoise { alphas, pose_noise }))
    }
}

impl SensorDto {
    pub(crate) fn to_domain(self) -> Result<(SensorModel, SensorRegion, SignatureMode), ApiError> {
        let d = SensorModel::default();
        let sensor = SensorModel {
            range_std: or(self.range_std, d.range_std),
            range_std_per_m: or(self.range_std_per_m, d.range_std_per_m),
            bearing_std: or(self.bearing_std, d.bearing_std),
            offset: self.offset.map_or(d.offset, Pose2::from),
        };
        let region = SensorRegion {
            max_range: or(self.max_range, f64::INFINITY),
            fov: or(self.fov, std::f64::consts::TAU),
        };
        let sig = self.signature.unwrap_or_default();
        let signature = match or(sig.mode, SignatureModeName::Ignore) {
            SignatureModeName::Ignore => SignatureMode::Ignore,
            SignatureModeName::Label => SignatureMode::Label,
            SignatureModeName::State => SignatureMode::State {
                std: sig.std.ok_or_else(|| {
                    ApiError::invalid_config("sensor.signature.std: required for state mode")
                })?,
            },
        };
        Ok((sensor, region, signature))
    }
}

impl SmootherConfigDto {
    /// Keyframe spacing when not given [s].
    pub const DEFAULT_KEYFRAME_EVERY: f64 = 1.0;

    fn to_domain(self) -> Result<SmootherConfig, ApiError> {
        let every = or(self.keyframe_every_s, Self::DEFAULT_KEYFRAME_EVERY);
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !positive(self.lag_s) || !positive(every) {
            return Err(ApiError::invalid_config(
                "smoother: lag_s and keyframe_every_s must be positive and finite",
            ));
        }
        let slots = (self.lag_s / every).ceil();
        if slots > MAX_CLONE_SLOTS as f64 {
            return Err(ApiError::invalid_config(format!(
                "smoother: lag_s / keyframe_every_s is at most {MAX_CLONE_SLOTS} keyframes"
            )));
        }
        Ok(SmootherConfig {
            keyframe_every: every,
            slots: slots as usize,
            on_time: true,
        })
    }
}

impl SessionSpecDto {
    /// The domain spec, with every default applied. Shapes are checked here; values by
    /// [`SessionSpec::validate`].
    pub fn to_spec(&self) -> Result<SessionSpec, ApiError> {
        let (motion, motion_noise) = self.motion.clone().unwrap_or_default().to_domain()?;
        let (sensor, region, signature) = self.sensor.unwrap_or_default().to_domain()?;
        let a = self.association.unwrap_or_default();
        let da = AssociationConfig::default();
        let mode = match or(a.mode, AssociationModeDto::Known) {
            AssociationModeDto::Known => AssociationMode::Known,
            AssociationModeDto::Nearest => AssociationMode::Nearest,
            AssociationModeDto::Jcbb => AssociationMode::Jcbb,
        };
        let association = AssociationConfig {
            mode,
            outlier_gate: or(a.outlier_gate, da.outlier_gate),
            match_gate: or(a.match_gate, da.match_gate),
            new_landmark_gate: or(a.new_landmark_gate, da.new_landmark_gate),
        };
        let landmarks = self.landmark_policy(mode)?;
        let update = match or(self.update, UpdateOrderDto::Sequential) {
            UpdateOrderDto::Sequential => UpdateOrder::Sequential,
            UpdateOrderDto::Joint => UpdateOrder::Joint,
            UpdateOrderDto::Iterated => UpdateOrder::Iterated,
        };
        let linearization = match or(self.linearization, LinearizationDto::Current) {
            LinearizationDto::Current => Linearization::Current,
            LinearizationDto::FirstEstimate => Linearization::FirstEstimate,
        };
        let smoother = self
            .smoother
            .map(SmootherConfigDto::to_domain)
            .transpose()?;
        let initial_covariance = match &self.initial_covariance {
            None => Matrix3::zeros(),
            Some(m) => matrix3("initial_covariance", m)?,
        };
        Ok(SessionSpec {
            name: self.name.clone(),
            filter: FilterConfig {
                motion,
                motion_noise,
                sensor,
                region,
                signature,
                update,
                linearization,
                association,
                landmarks,
                smoother,
            },
            initial_pose: self.initial_pose.unwrap_or_default().into(),
            initial_covariance,
        })
    }

    fn landmark_policy(&self, mode: AssociationMode) -> Result<LandmarkPolicy, ApiError> {
        let l = self.landmarks.unwrap_or_default();
        let d = LandmarkPolicy::default();
        let max_landmarks = match (l.max_landmarks, self.max_landmarks) {
            (Some(a), Some(b)) if a != b => {
                return Err(ApiError::invalid_config(
                    "max_landmarks and landmarks.max_landmarks disagree",
                ))
            }
            (a, b) => a.or(b).unwrap_or(DEFAULT_MAX_LANDMARKS),
        };
        let default_confirm = if mode == AssociationMode::Known { 1 } else { 3 };
        let prune = l.prune.map(|p| {
            let dp = PrunePolicy::default();
            PrunePolicy {
                hit: or(p.hit, dp.hit),
                miss: or(p.miss, dp.miss),
                threshold: or(p.threshold, dp.threshold),
                max: or(p.max, dp.max),
            }
        });
        Ok(LandmarkPolicy {
            confirm_after: or(l.confirm_after, default_confirm),
            provisional_timeout: or(l.provisional_timeout, d.provisional_timeout),
            provisional_max_misses: or(l.provisional_max_misses, d.provisional_max_misses),
            prune,
            max_landmarks,
        })
    }

    /// The fully resolved settings of a spec (what `GET /v1/sessions/{id}` reports).
    pub fn resolved(spec: &SessionSpec) -> Self {
        Self::resolved_with(spec, &Fleet::default())
    }

    /// [`SessionSpecDto::resolved`] of a session with these robots.
    pub fn resolved_with(spec: &SessionSpec, fleet: &Fleet) -> Self {
        let f = &spec.filter;
        let (model, wheelbase, encoder_offset) = match f.motion {
            MotionModel::Velocity => (MotionModelName::Velocity, None, None),
            MotionModel::Odometry => (MotionModelName::Odometry, None, None),
            MotionModel::Ackermann(g) => (
                MotionModelName::Ackermann,
                Some(g.wheelbase),
                Some(g.encoder_offset),
            ),
        };
        let (sig_mode, sig_std) = match f.signature {
            SignatureMode::Ignore => (SignatureModeName::Ignore, None),
            SignatureMode::Label => (SignatureModeName::Label, None),
            SignatureMode::State { std } => (SignatureModeName::State, Some(std)),
        };
        let l = &f.landmarks;
        Self {
            name: spec.name.clone(),
            initial_pose: Some(spec.initial_pose.into()),
            initial_covariance: Some(rows(&spec.initial_covariance)),
            motion: Some(MotionDto {
                model: Some(model),
                alphas: Some(f.motion_noise.alphas.to_vec()),
                pose_noise: Some(rows(&f.motion_noise.pose_noise)),
                wheelbase,
                encoder_offset,
            }),
            sensor: Some(SensorDto {
                range_std: Some(f.sensor.range_std),
                range_std_per_m: Some(f.sensor.range_std_per_m),
                bearing_std: Some(f.sensor.bearing_std),
                max_range: Some(f.region.max_range).filter(|r| r.is_finite()),
                fov: Some(f.region.fov),
                offset: Some(f.sensor.offset.into()),
                signature: Some(SignatureModeDto {
                    mode: Some(sig_mode),
                    std: sig_std,
                }),
            }),
            association: Some(AssociationConfigDto {
                mode: Some(match f.association.mode {
                    AssociationMode::Known => AssociationModeDto::Known,
                    AssociationMode::Nearest => AssociationModeDto::Nearest,
                    AssociationMode::Jcbb => AssociationModeDto::Jcbb,
                }),
                outlier_gate: Some(f.association.outlier_gate),
                match_gate: Some(f.association.match_gate),
                new_landmark_gate: Some(f.association.new_landmark_gate),
            }),
            landmarks: Some(LandmarkPolicyDto {
                confirm_after: Some(l.confirm_after),
                provisional_timeout: Some(l.provisional_timeout),
                provisional_max_misses: Some(l.provisional_max_misses),
                max_landmarks: Some(l.max_landmarks),
                prune: l.prune.map(|p| PrunePolicyDto {
                    hit: Some(p.hit),
                    miss: Some(p.miss),
                    threshold: Some(p.threshold),
                    max: Some(p.max),
                }),
            }),
            update: Some(match f.update {
                UpdateOrder::Sequential => UpdateOrderDto::Sequential,
                UpdateOrder::Joint => UpdateOrderDto::Joint,
                UpdateOrder::Iterated => UpdateOrderDto::Iterated,
            }),
            linearization: Some(match f.linearization {
                Linearization::Current => LinearizationDto::Current,
                Linearization::FirstEstimate => LinearizationDto::FirstEstimate,
            }),
            max_landmarks: None,
            robots: fleet.is_multi().then(|| {
                fleet
                    .robots
                    .iter()
                    .map(super::robots::RobotSpecDto::resolved)
                    .collect()
            }),
            reorder_window: fleet.is_multi().then_some(fleet.reorder_window),
            smoother: f.smoother.map(|s| SmootherConfigDto {
                lag_s: s.slots as f64 * s.keyframe_every,
                keyframe_every_s: Some(s.keyframe_every),
            }),
        }
    }
}

/// A control. Give the fields of the session's model: velocity `v, w, dt`; odometry
/// `rot1, trans, rot2, dt` or `from, to, dt`; ackermann `speed, steer, dt`. `dt` ≥ 0 [s].
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ControlDto {
    /// Velocity: translational velocity [m/s].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub v: Option<f64>,
    /// Velocity: rotational velocity [rad/s].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub w: Option<f64>,
    /// Odometry: first rotation [rad].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rot1: Option<f64>,
    /// Odometry: translation [m].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub trans: Option<f64>,
    /// Odometry: second rotation [rad].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rot2: Option<f64>,
    /// Odometry: the previous odometry pose (with `to`, instead of rot1/trans/rot2).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub from: Option<PoseDto>,
    /// Odometry: the current odometry pose.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub to: Option<PoseDto>,
    /// Ackermann: encoder speed [m/s].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub speed: Option<f64>,
    /// Ackermann: steering angle [rad].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub steer: Option<f64>,
    /// Duration [s], required, ≥ 0 (0: sightings at the same instant as the last step).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dt: Option<f64>,
}

/// The wire form of a domain control (what a client posts for it).
impl From<&Control> for ControlDto {
    fn from(u: &Control) -> Self {
        match *u {
            Control::Velocity { v, w, dt } => ControlDto {
                v: Some(v),
                w: Some(w),
                dt: Some(dt),
                ..ControlDto::default()
            },
            Control::Odometry {
                rot1,
                trans,
                rot2,
                dt,
            } => ControlDto {
                rot1: Some(rot1),
                trans: Some(trans),
                rot2: Some(rot2),
                dt: Some(dt),
                ..ControlDto::default()
            },
            Control::Ackermann { speed, steer, dt } => ControlDto {
                speed: Some(speed),
                steer: Some(steer),
                dt: Some(dt),
                ..ControlDto::default()
            },
        }
    }
}

impl ControlDto {
    /// Names of the fields present, for error messages.
    fn present(&self) -> Vec<&'static str> {
        let f = [
            ("v", self.v.is_some()),
            ("w", self.w.is_some()),
            ("rot1", self.rot1.is_some()),
            ("trans", self.trans.is_some()),
            ("rot2", self.rot2.is_some()),
            ("from", self.from.is_some()),
            ("to", self.to.is_some()),
            ("speed", self.speed.is_some()),
            ("steer", self.steer.is_some()),
            ("dt", self.dt.is_some()),
        ];
        f.iter().filter(|p| p.1).map(|p| p.0).collect()
    }

    /// The domain control for a session following `model`.
    pub fn to_domain(&self, model: &MotionModel) -> Result<Control, ApiError> {
        let c = *self;
        let got = self.present();
        let u = match (model, got.as_slice()) {
            (MotionModel::Velocity, ["v", "w", "dt"]) => Some(Control::Velocity {
                v: or(c.v, 0.0),
                w: or(c.w, 0.0),
                dt: or(c.dt, 0.0),
            }),
            (MotionModel::Odometry, ["rot1", "trans", "rot2", "dt"]) => Some(Control::Odometry {
                rot1: or(c.rot1, 0.0),
                trans: or(c.trans, 0.0),
                rot2: or(c.rot2, 0.0),
                dt: or(c.dt, 0.0),
            }),
            (MotionModel::Odometry, ["from", "to", "dt"]) => {
                let (from, to) = (c.from.unwrap_or_default(), c.to.unwrap_or_default());
                let finite = [from.x, from.y, from.theta, to.x, to.y, to.theta]
                    .iter()
                    .all(|v| v.is_finite());
                if !finite {
                    return Err(ApiError::non_finite("control: poses must be finite"));
                }
                Some(Control::odometry_from_poses(
                    &from.into(),
                    &to.into(),
                    or(c.dt, 0.0),
                ))
            }
            (MotionModel::Ackermann(_), ["speed", "steer", "dt"]) => Some(Control::Ackermann {
                speed: or(c.speed, 0.0),
                steer: or(c.steer, 0.0),
                dt: or(c.dt, 0.0),
            }),
            _ => None,
        };
        u.ok_or_else(|| {
            let want = match model {
                MotionModel::Velocity => "{v, w, dt}",
                MotionModel::Odometry => "{rot1, trans, rot2, dt} or {from, to, dt}",
                MotionModel::Ackermann(_) => "{speed, steer, dt}",
            };
            ApiError::wrong_control(format!(
                "a {} session takes controls {want}; got {{{}}}",
                model.name(),
                got.join(", ")
            ))
        })
    }
}

fn name_or_number<'de, D: Deserializer<'de>>(d: D) -> Result<Option<String>, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Name {
        Text(String),
        Int(i64),
    }
    Ok(Option::<Name>::deserialize(d)?.map(|n| match n {
        Name::Text(s) => s,
        Name::Int(i) => i.to_string(),
    }))
}

/// One range-bearing sighting.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ObservationDto {
    /// Range [m] > 0.
    pub range: f64,
    /// Bearing [rad] in the sensor frame, counter-clockwise.
    pub bearing: f64,
    /// Known mode: the landmark's name (1–128 characters; an integer is taken as its decimal
    /// text); a new name creates the landmark. Other modes: optional.
    #[serde(
        default,
        deserialize_with = "name_or_number",
        skip_serializing_if = "Option::is_none"
    )]
    #[schema(value_type = Option<String>)]
    pub landmark: Option<String>,
    /// Optional signature (label or observed value, per the session's signature mode).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub signature: Option<f64>,
}

impl From<&ObservationDto> for Observation {
    fn from(o: &ObservationDto) -> Self {
        Observation {
            range: o.range,
            bearing: o.bearing,
            landmark: o.landmark.clone(),
            signature: o.signature,
        }
    }
}

/// One step: predict with `control` (if any), then apply `observations`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct StepDto {
    /// Retry key: a step whose seq was applied before is a `duplicate` and is not applied
    /// again; one at or below the last applied seq that was never applied refuses the batch
    /// (409 `seq_out_of_order`), and one more than the server's `--max-seq-gap` above it
    /// (422 `seq_gap_too_large`). Steps without seq always apply.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seq: Option<u64>,
    /// Client time stamp [s], stored with the trajectory.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stamp: Option<f64>,
    /// The motion since the previous step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub control: Option<ControlDto>,
    /// Sightings after the motion.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub observations: Vec<ObservationDto>,
}

impl StepDto {
    /// The domain step for a session following `model`; `index` locates errors.
    pub fn to_domain(&self, model: &MotionModel, index: usize) -> Result<StepInput, ApiError> {
        let control = match &self.control {
            None => None,
            Some(c) => Some(c.to_domain(model).map_err(|e| e.at_step(index))?),
        };
        Ok(StepInput {
            robot: 0,
            seq: self.seq,
            stamp: self.stamp,
            control,
            observations: self.observations.iter().map(Observation::from).collect(),
            robot_sightings: Vec::new(),
        })
    }
}

/// Body of `POST /v1/sessions/{id}/steps`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct StepsRequest {
    /// Applied in order, whole or not at all.
    pub steps: Vec<StepDto>,
}

/// Body of `POST /v1/sessions/{id}/controls`: one prediction-only step.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ControlRequest {
    /// As in a step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seq: Option<u64>,
    /// As in a step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stamp: Option<f64>,
    /// The control.
    pub control: ControlDto,
}

/// Body of `POST /v1/sessions/{id}/observations`: one update-only step (no motion).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ObservationsRequest {
    /// As in a step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seq: Option<u64>,
    /// As in a step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stamp: Option<f64>,
    /// The sightings.
    pub observations: Vec<ObservationDto>,
}

/// What happened to a sighting.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum SightingStatusDto {
    /// Updated an existing landmark.
    Updated,
    /// Created a landmark in the state.
    Created,
    /// Held as (or added to) a provisional feature.
    Provisional,
    /// Refused (see `reason`); not applied.
    Rejected,
    /// Between the match and new-landmark gates; dropped.
    Ambiguous,
}

/// Why a sighting was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum RejectReasonDto {
    /// NIS beyond the outlier gate.
    OutlierGate,
    /// Innovation covariance not positive definite.
    NotPositiveDefinite,
    /// Landmark estimate on the sensor.
    Degenerate,
    /// Label differs from the landmark's.
    SignatureMismatch,
    /// The map holds `max_landmarks`.
    MapFull,
    /// With status `ambiguous`: the step's association work budget ran out before this
    /// sighting was decided (a step of very many sightings in each other's gates); it was
    /// dropped, neither updating nor creating a landmark.
    AssociationBudget,
}

/// The result of one sighting.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SightingResultDto {
    /// What happened.
    pub status: SightingStatusDto,
    /// The landmark it was applied to, created or tested against.
    pub landmark: Option<String>,
    /// Normalised innovation squared, when a landmark was tested.
    pub nis: Option<f64>,
    /// For `rejected`; for `ambiguous`, `association_budget` when the step's association work
    /// budget left it undecided.
    pub reason: Option<RejectReasonDto>,
    /// For a robot-to-robot sighting: the robot seen.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub robot: Option<String>,
}

impl From<&SightingOutcome> for SightingResultDto {
    fn from(o: &SightingOutcome) -> Self {
        Self {
            status: match o.status {
                SightingStatus::Updated => SightingStatusDto::Updated,
                SightingStatus::Created => SightingStatusDto::Created,
                SightingStatus::Provisional => SightingStatusDto::Provisional,
                SightingStatus::Rejected => SightingStatusDto::Rejected,
                SightingStatus::Ambiguous => SightingStatusDto::Ambiguous,
            },
            landmark: o.landmark.clone(),
            nis: o.nis,
            reason: o.reason.map(|r| match r {
                RejectReason::OutlierGate => RejectReasonDto::OutlierGate,
                RejectReason::NotPositiveDefinite => RejectReasonDto::NotPositiveDefinite,
                RejectReason::Degenerate => RejectReasonDto::Degenerate,
                RejectReason::SignatureMismatch => RejectReasonDto::SignatureMismatch,
                RejectReason::MapFull => RejectReasonDto::MapFull,
                RejectReason::AssociationBudget => RejectReasonDto::AssociationBudget,
            }),
            robot: None,
        }
    }
}

/// Applied or skipped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum StepStatusDto {
    /// Predicted and updated.
    Applied,
    /// Its seq was applied before (a retry): skipped.
    Duplicate,
    /// Multi-robot sessions: accepted (durable) and held until the reorder window passes it;
    /// its results show later in `/events` and the trajectory.
    Queued,
}

/// The result of one step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct StepResultDto {
    /// The step's seq, echoed.
    pub seq: Option<u64>,
    /// Applied or duplicate.
    pub status: StepStatusDto,
    /// Pose after the step.
    pub pose: PoseDto,
    /// One result per sighting, in input order (empty for a duplicate).
    pub observations: Vec<SightingResultDto>,
    /// Landmarks pruned by this step.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub pruned: Vec<String>,
}

/// The result of a batch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct StepsResponse {
    /// Session version after the batch.
    pub version: u64,
    /// Last applied seq.
    pub seq: Option<u64>,
    /// Pose after the batch (the posting robot's in a multi-robot session).
    pub pose: PoseDto,
    /// Per step, in input order.
    pub steps: Vec<StepResultDto>,
    /// Multi-robot sessions: steps (any robot's) held in the reorder buffer after the batch.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub queued: Option<usize>,
}

impl From<&BatchResult> for StepsResponse {
    fn from(r: &BatchResult) -> Self {
        Self {
            version: r.version,
            seq: r.seq,
            pose: r.pose.into(),
            steps: r
                .steps
                .iter()
                .map(|s| StepResultDto {
                    seq: s.seq,
                    status: match s.status {
                        StepStatus::Applied => StepStatusDto::Applied,
                        StepStatus::Duplicate => StepStatusDto::Duplicate,
                        StepStatus::Queued => StepStatusDto::Queued,
                    },
                    pose: s.pose.into(),
                    observations: s.sightings.iter().map(SightingResultDto::from).collect(),
                    pruned: s.pruned.clone(),
                })
                .collect(),
            queued: None,
        }
    }
}

/// The pose estimate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct PoseResponse {
    /// Last applied seq.
    pub seq: Option<u64>,
    /// Stamp of the last applied step that had one.
    pub stamp: Option<f64>,
    /// Session version.
    pub version: u64,
    /// [m].
    pub x: f64,
    /// [m].
    pub y: f64,
    /// [rad].
    pub theta: f64,
    /// 3×3 over x, y, θ.
    pub covariance: Matrix,
}

/// A ROS `geometry_msgs/Point`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RosPoint {
    /// [m].
    pub x: f64,
    /// [m].
    pub y: f64,
    /// [m], always 0.
    pub z: f64,
}

/// A ROS `geometry_msgs/Quaternion`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RosQuaternion {
    /// 0.
    pub x: f64,
    /// 0.
    pub y: f64,
    /// sin(θ/2).
    pub z: f64,
    /// cos(θ/2).
    pub w: f64,
}

/// A ROS `geometry_msgs/Pose`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RosPose {
    /// Position.
    pub position: RosPoint,
    /// Yaw-only orientation.
    pub orientation: RosQuaternion,
}

/// The pose in ROS `PoseWithCovariance` layout (`?format=ros`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RosPoseResponse {
    /// Last applied seq.
    pub seq: Option<u64>,
    /// Stamp of the last applied step that had one.
    pub stamp: Option<f64>,
    /// Session version.
    pub version: u64,
    /// Always `map`.
    pub frame_id: String,
    /// The pose.
    pub pose: RosPose,
    /// Row-major 6×6 over (x, y, z, roll, pitch, yaw); yaw is index 5. The planar filter does
    /// not estimate z, roll, pitch: their variances are [`ROS_UNESTIMATED_VARIANCE`] (1e6, the
    /// ROS convention for "unknown"), their cross terms 0.
    pub covariance: Vec<f64>,
}

/// Variance reported for z, roll and pitch in the ROS layout.
pub const ROS_UNESTIMATED_VARIANCE: f64 = 1e6;

/// `GET /pose` answers either layout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(untagged)]
pub enum PoseReply {
    /// Default layout.
    Plain(PoseResponse),
    /// `?format=ros`.
    Ros(RosPoseResponse),
}

impl PoseResponse {
    /// From a snapshot.
    pub fn from_snapshot(s: &MapSnapshot) -> Self {
        Self {
            seq: s.seq,
            stamp: s.stamp,
            version: s.version,
            x: s.pose.x,
            y: s.pose.y,
            theta: s.pose.theta,
            covariance: rows(&s.pose_covariance),
        }
    }
}

impl RosPoseResponse {
    /// From a snapshot: (x, y, θ) map to indices (0, 1, 5).
    pub fn from_snapshot(s: &MapSnapshot) -> Self {
        let mut cov = vec![0.0; 36];
        let at = [0usize, 1, 5];
        for (r, &i) in at.iter().enumerate() {
            for (c, &j) in at.iter().enumerate() {
                cov[6 * i + j] = s.pose_covariance[(r, c)];
            }
        }
        for k in 2..5 {
            cov[6 * k + k] = ROS_UNESTIMATED_VARIANCE;
        }
        let (sh, ch) = (s.pose.theta / 2.0).sin_cos();
        Self {
            seq: s.seq,
            stamp: s.stamp,
            version: s.version,
            frame_id: "map".into(),
            pose: RosPose {
                position: RosPoint {
                    x: s.pose.x,
                    y: s.pose.y,
                    z: 0.0,
                },
                orientation: RosQuaternion {
                    x: 0.0,
                    y: 0.0,
                    z: sh,
                    w: ch,
                },
            },
            covariance: cov,
        }
    }
}

/// Confirmed or provisional.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum LandmarkStatusDto {
    /// In the joint state.
    Confirmed,
    /// A candidate outside the state (its covariance ignores correlations).
    Provisional,
}

/// The 95 % confidence ellipse of a landmark position.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct EllipseDto {
    /// 0.95.
    pub confidence: f64,
    /// √(χ²₂(0.95) λ_max) [m], χ²₂(0.95) ≈ 5.991.
    pub semi_major: f64,
    /// √(χ²₂(0.95) λ_min) [m].
    pub semi_minor: f64,
    /// Angle of the major axis from world x [rad], in (−π/2, π/2].
    pub angle: f64,
}

impl EllipseDto {
    /// The ellipse of a 2×2 covariance, from its closed-form eigen decomposition. Finite for
    /// every finite covariance (the filter keeps every covariance finite): no squared
    /// differences that could overflow, square roots of clamped values.
    pub fn of(c: &Matrix2<f64>) -> Self {
        let k = chi2::quantile(0.95, 2);
        let (a, b, d) = (c[(0, 0)], 0.5 * c[(0, 1)] + 0.5 * c[(1, 0)], c[(1, 1)]);
        let mid = 0.5 * a + 0.5 * d;
        let rad = (0.5 * a - 0.5 * d).hypot(b);
        let axis = |l: f64| k.sqrt() * l.max(0.0).sqrt();
        Self {
            confidence: 0.95,
            semi_major: axis(mid + rad),
            semi_minor: axis(mid - rad),
            angle: 0.5 * b.atan2(0.5 * a - 0.5 * d),
        }
    }
}

/// A landmark.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct LandmarkDto {
    /// Its name.
    pub id: String,
    /// [m].
    pub x: f64,
    /// [m].
    pub y: f64,
    /// 2×2 over x, y.
    pub covariance: Matrix,
    /// Confirmed or provisional.
    pub status: LandmarkStatusDto,
    /// Sightings that went into it.
    pub observations: u64,
    /// 95 % ellipse.
    pub ellipse: EllipseDto,
}

impl From<&LandmarkView> for LandmarkDto {
    fn from(l: &LandmarkView) -> Self {
        Self {
            id: l.id.clone(),
            x: l.position.x,
            y: l.position.y,
            covariance: rows(&l.covariance),
            status: match l.status {
                LandmarkStatus::Confirmed => LandmarkStatusDto::Confirmed,
                LandmarkStatus::Provisional => LandmarkStatusDto::Provisional,
            },
            observations: l.observations,
            ellipse: EllipseDto::of(&l.covariance),
        }
    }
}

/// The map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct MapResponse {
    /// Last applied seq.
    pub seq: Option<u64>,
    /// Session version.
    pub version: u64,
    /// Confirmed landmarks in state order, then provisional ones.
    pub landmarks: Vec<LandmarkDto>,
    /// Multi-robot sessions: every robot's pose with its 95 % position ellipse.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub robots: Vec<super::robots::RobotPoseDto>,
}

impl From<&MapSnapshot> for MapResponse {
    fn from(s: &MapSnapshot) -> Self {
        Self {
            seq: s.seq,
            version: s.version,
            landmarks: s.landmarks.iter().map(LandmarkDto::from).collect(),
            robots: s
                .robots
                .iter()
                .map(|r| super::robots::RobotPoseDto::of(r, s))
                .collect(),
        }
    }
}

/// A joint covariance block.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CovarianceResponse {
    /// Session version.
    pub version: u64,
    /// The entities asked for, in order.
    pub of: Vec<String>,
    /// Row (and column) labels: `robot.x`, `robot.y`, `robot.theta`, `<id>.x`, `<id>.y`.
    pub labels: Vec<String>,
    /// The block, row-major.
    pub matrix: Matrix,
}

/// The full state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct StateResponse {
    /// Session version.
    pub version: u64,
    /// Last applied seq.
    pub seq: Option<u64>,
    /// Component labels (`<id>.s` for estimated signatures).
    pub labels: Vec<String>,
    /// The mean.
    pub mean: Vec<f64>,
    /// The covariance, row-major.
    pub covariance: Matrix,
}

impl StateResponse {
    /// The JSON of the [`StateResponse`] of `st`, byte for byte, in chunks of about
    /// `chunk` bytes: the head, then the covariance a few rows at a time, written as they are
    /// asked for. A reader of a large state thus holds its copy of P and one chunk, not P
    /// again as rows plus its whole text (9× the copy at 1000 landmarks).
    pub fn json_chunks(st: StateCopy, chunk: usize) -> impl Iterator<Item = Vec<u8>> + Send {
        #[derive(Serialize)]
        struct Head<'a> {
            version: u64,
            seq: Option<u64>,
            labels: &'a [String],
            mean: &'a [f64],
        }
        let mut head = serde_json::to_vec(&Head {
            version: st.version,
            seq: st.seq,
            labels: &st.labels,
            mean: &st.mean,
        })
        .expect("numbers and strings serialise");
        head.pop(); // the closing brace
        head.extend_from_slice(b",\"covariance\":[");
        let p = st.covariance;
        let n = p.nrows();
        let mut row = 0;
        let mut first = Some(head);
        std::iter::from_fn(move || {
            if row > n {
                return None;
            }
            let mut out = first.take().unwrap_or_default();
            let mut values = Vec::with_capacity(p.ncols());
            while row < n && out.len() < chunk {
                if row > 0 {
                    out.push(b',');
                }
                values.clear();
                values.extend(p.row(row).iter().copied());
                serde_json::to_writer(&mut out, &values).expect("numbers serialise");
                row += 1;
            }
            if row == n {
                out.extend_from_slice(b"]}");
                row += 1;
            }
            Some(out)
        })
    }
}

/// One pose of the trajectory.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct TrajectoryPointDto {
    /// 0 for the initial pose, then one per applied step; pass as `since` to page.
    pub index: u64,
    /// The step's seq.
    pub seq: Option<u64>,
    /// The step's stamp.
    pub stamp: Option<f64>,
    /// [m].
    pub x: f64,
    /// [m].
    pub y: f64,
    /// [rad].
    pub theta: f64,
}

impl From<&crate::sessions::TrajectoryPoint> for TrajectoryPointDto {
    fn from(p: &crate::sessions::TrajectoryPoint) -> Self {
        Self {
            index: p.index,
            seq: p.seq,
            stamp: p.stamp,
            x: p.pose.x,
            y: p.pose.y,
            theta: p.pose.theta,
        }
    }
}

/// The pose history (filtered estimates, as they were after each step).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct TrajectoryResponse {
    /// Session version.
    pub version: u64,
    /// Oldest first.
    pub poses: Vec<TrajectoryPointDto>,
}

/// Sightings by outcome.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SightingCounts {
    /// Updated a landmark.
    pub updated: u64,
    /// Created one.
    pub created: u64,
    /// Held provisional.
    pub provisional: u64,
    /// Rejected, any reason.
    pub rejected: u64,
    /// Of those, by the outlier gate.
    pub rejected_outlier: u64,
    /// Dropped as ambiguous.
    pub ambiguous: u64,
    /// Landmarks pruned.
    pub pruned: u64,
}

/// Time spent in the filter.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Timings {
    /// Mean per applied step [µs].
    pub apply_mean_us: f64,
    /// Longest single step [µs].
    pub apply_max_us: f64,
    /// Total [ms].
    pub apply_total_ms: f64,
}

/// Memory held by the state.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct MemoryDto {
    /// State dimension n.
    pub state_dim: usize,
    /// Bytes of the covariance buffer.
    pub covariance_bytes: usize,
}

/// Counters, NIS and timings of a session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct StatsResponse {
    /// Session version.
    pub version: u64,
    /// Last applied seq.
    pub seq: Option<u64>,
    /// Batches accepted.
    pub batches: u64,
    /// Steps applied.
    pub steps_applied: u64,
    /// Steps skipped as duplicates.
    pub steps_duplicate: u64,
    /// Sightings by outcome.
    pub sightings: SightingCounts,
    /// Mean NIS of applied sightings (≈ 2 for a consistent filter); null before any.
    pub nis_mean: Option<f64>,
    /// NIS values averaged.
    pub nis_count: u64,
    /// Filter time.
    pub timings: Timings,
    /// State size.
    pub memory: MemoryDto,
    /// Confirmed landmarks.
    pub landmarks: usize,
    /// Provisional features.
    pub provisional: usize,
}

impl StatsResponse {
    /// From a snapshot.
    pub fn from_snapshot(s: &MapSnapshot) -> Self {
        let st: &SessionStats = &s.stats;
        let f = &st.filter;
        let us = |d: std::time::Duration| d.as_secs_f64() * 1e6;
        Self {
            version: s.version,
            seq: s.seq,
            batches: st.batches,
            steps_applied: st.steps_applied,
            steps_duplicate: st.steps_duplicate,
            sightings: SightingCounts {
                updated: f.updates,
                created: f.created,
                provisional: f.provisional,
                rejected: f.rejected,
                rejected_outlier: f.rejected_outlier,
                ambiguous: f.ambiguous,
                pruned: f.pruned,
            },
            nis_mean: (f.nis_count > 0).then(|| f.nis_sum / f.nis_count as f64),
            nis_count: f.nis_count,
            timings: Timings {
                apply_mean_us: if st.steps_applied > 0 {
                    us(st.apply_time_total) / st.steps_applied as f64
                } else {
                    0.0
                },
                apply_max_us: us(st.apply_time_max_step),
                apply_total_ms: st.apply_time_total.as_secs_f64() * 1e3,
            },
            memory: MemoryDto {
                state_dim: st.state_dim,
                covariance_bytes: st.covariance_bytes,
            },
            landmarks: st.landmarks,
            provisional: st.provisional,
        }
    }
}

/// A session: settings, position in its stream and stats.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SessionInfo {
    /// Session id (a UUID).
    pub id: String,
    /// Its label.
    pub name: Option<String>,
    /// Creation time [s since the Unix epoch].
    pub created_at: f64,
    /// Session version.
    pub version: u64,
    /// Last applied seq.
    pub seq: Option<u64>,
    /// The resolved settings.
    pub config: SessionSpecDto,
    /// Counters.
    pub stats: StatsResponse,
}

/// A session in a listing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SessionSummary {
    /// Session id.
    pub id: String,
    /// Its label.
    pub name: Option<String>,
    /// Creation time [s since the Unix epoch].
    pub created_at: f64,
    /// Session version.
    pub version: u64,
    /// Last applied seq.
    pub seq: Option<u64>,
    /// Steps applied.
    pub steps: u64,
    /// Confirmed landmarks.
    pub landmarks: usize,
    /// Provisional features.
    pub provisional: usize,
}

/// All sessions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SessionList {
    /// Number of sessions.
    pub count: usize,
    /// Oldest first.
    pub sessions: Vec<SessionSummary>,
    /// Stored sessions whose data could not be recovered at start (checksum mismatch,
    /// missing log records, …). They are not served; `DELETE` removes their data. Omitted
    /// when there are none.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub failed: Vec<FailedSessionDto>,
    /// Sessions that came back at the last start with fewer batches than had been
    /// acknowledged (`os` durability: a power loss, or damage to the journal). They are
    /// served from where they came back. Omitted when there are none.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub recovered_short: Vec<ShortSessionDto>,
}

/// A session that came back short of what was acknowledged.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ShortSessionDto {
    /// Session id.
    pub id: String,
    /// Its label.
    pub name: Option<String>,
    /// The last batch acknowledged before the restart (batches are numbered from 1).
    pub acknowledged: u64,
    /// The last batch it came back with.
    pub recovered: u64,
    /// Acknowledged batches lost.
    pub batches_lost: u64,
}

/// A stored session that could not be recovered.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct FailedSessionDto {
    /// Session id.
    pub id: String,
    /// Its label, if its settings were readable.
    pub name: Option<String>,
    /// Creation time [s since the Unix epoch].
    pub created_at: f64,
    /// What is wrong with its data.
    pub reason: String,
}

/// `format` of an export document.
pub const EXPORT_FORMAT: &str = "slamd-session";
/// `format_version` this server writes and reads.
pub const EXPORT_VERSION: u32 = 1;

/// A whole session as one self-contained document: `GET /v1/sessions/{id}/export` writes it,
/// `POST /v1/sessions/import` creates a new session from it whose state is bit for bit the
/// exported one (numbers are written with round-trip precision).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SessionExport {
    /// Always `slamd-session`.
    pub format: String,
    /// Layout version, 1; import refuses versions it does not know.
    pub format_version: u32,
    /// The server that wrote it, e.g. `slamd 0.1.0`.
    pub exported_by: String,
    /// Export time [s since the Unix epoch].
    pub exported_at: f64,
    /// Id of the exported session (informational: import assigns a new id).
    pub source_id: String,
    /// Owner of the exported session. An import by an admin (or into a server without
    /// tokens) keeps it; anyone else's import belongs to the importer.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub owner: Option<String>,
    /// Creation time of the exported session [s since the Unix epoch].
    pub created_at: f64,
    /// The resolved settings, exactly as `POST /v1/sessions` takes them.
    pub config: SessionSpecDto,
    /// The state after the session's last batch: `filter` (`mean`; `covariance_lower`, the
    /// lower triangle of P column by column, n(n+1)/2 values; `landmarks` in state order;
    /// `provisional`; `next_auto_id`; `stats`), `last_seq`, `last_stamp`, `version`,
    /// `batches`, step counters and timings, `next_index` and the kept `trajectory`.
    #[schema(value_type = Object)]
    pub state: Checkpoint,
}

impl SessionExport {
    /// The spec to import, after checking the document's format and version.
    pub fn to_spec(&self) -> Result<SessionSpec, ApiError> {
        if self.format != EXPORT_FORMAT {
            return Err(ApiError::new(
                axum::http::StatusCode::UNPROCESSABLE_ENTITY,
                "invalid_import",
                format!("format: expected {EXPORT_FORMAT:?}"),
            ));
        }
        if self.format_version != EXPORT_VERSION {
            return Err(ApiError::new(
                axum::http::StatusCode::UNPROCESSABLE_ENTITY,
                "unsupported_export_version",
                format!(
                    "format_version {}: this server reads version {EXPORT_VERSION}",
                    self.format_version
                ),
            ));
        }
        self.config.to_spec()
    }
}

/// Liveness.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Health {
    /// `ok`.
    pub status: String,
    /// Live sessions.
    pub sessions: usize,
    /// Server version.
    pub version: String,
}

/// The `data` of an SSE `batch` event (its `id` is `version`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct BatchEventDto {
    /// Session version after the batch.
    pub version: u64,
    /// Last applied seq.
    pub seq: Option<u64>,
    /// Stamp of the last applied step that had one.
    pub stamp: Option<f64>,
    /// Pose after the batch.
    pub pose: PoseDto,
    /// Steps applied.
    pub steps_applied: usize,
    /// Landmarks a sighting of the batch touched, as they are now (the rest moved only
    /// through correlations; read the map for them).
    pub changed: Vec<LandmarkDto>,
    /// Landmarks pruned.
    pub removed: Vec<String>,
}

impl From<&BatchEvent> for BatchEventDto {
    fn from(e: &BatchEvent) -> Self {
        Self {
            version: e.version,
            seq: e.seq,
            stamp: e.stamp,
            pose: e.pose.into(),
            steps_applied: e.steps_applied,
            changed: e.changed.iter().map(LandmarkDto::from).collect(),
            removed: e.removed.clone(),
        }
    }
}

/// An RFC 9457 problem (`application/problem+json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Problem {
    /// `urn:slamd:problem:<code>`.
    #[serde(rename = "type")]
    pub kind: String,
    /// Short summary of the problem type.
    pub title: String,
    /// HTTP status.
    pub status: u16,
    /// What went wrong in this request.
    pub detail: String,
    /// Stable snake_case code to match on.
    pub code: String,
    /// Index of the offending step in the batch.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub step: Option<usize>,
    /// Index of the offending sighting in that step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sighting: Option<usize>,
}
