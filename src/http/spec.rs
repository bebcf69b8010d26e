//! The wire form of a session's settings ([`SessionSpecDto`], the body of `POST /v1/sessions`
//! and the `config` of a session) and its translation to and from the domain
//! [`SessionSpec`]: each wire type is mapped to its domain twin in exactly one `From`/`TryFrom`
//! (or `to_domain`/`resolved`) site below, which both directions of every request and reply
//! use.
//!
//! Naming: a domain type has the plain name (`UpdateOrder`), its wire twin the same name plus
//! `Dto` (`UpdateOrderDto`); `…Name` is the wire tag of a domain enum whose variants carry data
//! (`MotionModelName` for [`MotionModel`]). The OpenAPI component names predate the rule and
//! are kept with `#[schema(as = …)]`.

use nalgebra::{Matrix3, Vector2};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::dto::{matrix3, or, rows, Matrix, PoseDto};
use super::error::ApiError;
use crate::sessions::{Fleet, SessionSpec};
use crate::slam::{
    AckermannGeometry, AssociationConfig, AssociationMode, FilterConfig, GateConsensus, Initiation,
    LandmarkPolicy, Linearization, LocalAreaConfig, MotionModel, MotionNoise, OdometryCalibration,
    Pose2, PrunePolicy, RobotModel, SensorModel, SensorRegion, SignatureMode, SmootherConfig,
    UpdateOrder, MAX_CLONE_SLOTS,
};

/// Service default for `landmarks.max_landmarks`: P then stays under 8·4003² B ≈ 128 MB.
pub const DEFAULT_MAX_LANDMARKS: usize = 2000;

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
    /// Ackermann only, required there: axle distance \[m\] > 0.
    pub wheelbase: Option<f64>,
    /// Ackermann only: lateral offset of the speed encoder, left positive \[m\]; default 0.
    pub encoder_offset: Option<f64>,
    /// Online odometry calibration: per robot a linear scale, an angular scale and an angular
    /// bias in the state. Default on in `nearest` and `jcbb` sessions, off in `known` ones.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calibration: Option<CalibrationDto>,
}

/// Online odometry calibration settings.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(as = OdometryCalibrationConfig)]
pub struct CalibrationDto {
    /// On or off; default on in `nearest` and `jcbb` sessions, off in `known` ones (which are
    /// then exactly the book's EKF).
    pub enabled: Option<bool>,
    /// Prior σ of the linear scale error, the angular scale error and the angular bias
    /// \[rad/s; rad of steering for `ackermann`\] (3 values ≥ 0; 0 pins one at 0); default
    /// `[0.05, 0, 0.001]`, `[0.05, 0, 0]` for `ackermann`.
    pub prior_std: Option<Vec<f64>>,
    /// Their random-walk variance densities per second (3 values ≥ 0); default
    /// `[1e-6, 0, 1e-9]`, `[1e-6, 0, 0]` for `ackermann`.
    pub random_walk: Option<Vec<f64>>,
}

impl CalibrationDto {
    /// The domain setting of a session associating by `mode`: `None` when off.
    pub(crate) fn to_domain(
        dto: Option<&CalibrationDto>,
        mode: AssociationMode,
        motion: &MotionModel,
        local_area: bool,
    ) -> Result<Option<OdometryCalibration>, ApiError> {
        let default_on = OdometryCalibration::session_default(mode, motion, local_area).is_some();
        let dto = dto.cloned().unwrap_or_default();
        let d = OdometryCalibration::default_for(motion);
        // Shapes are checked whether or not it is on: a malformed body is refused either way.
        let three = |what: &str, v: &Option<Vec<f64>>, default: [f64; 3]| match v {
            None => Ok(default),
            Some(v) => <[f64; 3]>::try_from(v.as_slice()).map_err(|_| {
                ApiError::invalid_config(format!("motion.calibration.{what}: exactly 3 values"))
            }),
        };
        let cal = OdometryCalibration {
            prior_std: three("prior_std", &dto.prior_std, d.prior_std)?,
            random_walk: three("random_walk", &dto.random_walk, d.random_walk)?,
        };
        Ok(dto.enabled.unwrap_or(default_on).then_some(cal))
    }

    /// The fully resolved wire form.
    pub fn resolved(c: Option<&OdometryCalibration>) -> Self {
        match c {
            None => Self {
                enabled: Some(false),
                ..Self::default()
            },
            Some(c) => Self {
                enabled: Some(true),
                prior_std: Some(c.prior_std.to_vec()),
                random_walk: Some(c.random_walk.to_vec()),
            },
        }
    }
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
    /// σr \[m\] > 0, default 0.1; with `range_std_per_m` the σ at zero range.
    pub range_std: Option<f64>,
    /// Growth of σr with range [m per m] ≥ 0: `σr(r) = range_std + range_std_per_m · r`,
    /// evaluated at the predicted range; default 0 (constant σr).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub range_std_per_m: Option<f64>,
    /// σφ \[rad\] > 0, default 0.02.
    pub bearing_std: Option<f64>,
    /// Largest range \[m\] > 0; absent or null means unlimited.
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
    /// Sightings a new feature needs before it is confirmed: default 1 in `known` mode, 5 in
    /// `nearest` and `jcbb` with `initiation: tentative` (their default), 3 with
    /// `initiation: provisional`.
    pub confirm_after: Option<u32>,
    /// Steps a provisional feature survives unseen, default 10.
    pub provisional_timeout: Option<u64>,
    /// Scans that should have seen a provisional feature but did not, beyond which it is
    /// forgotten (clutter does not recur); default 2.
    pub provisional_max_misses: Option<u32>,
    /// Most landmarks in the state, default 2000 (bounded by the server's cap).
    pub max_landmarks: Option<usize>,
    /// Pruning; absent or null keeps every landmark.
    pub prune: Option<PrunePolicyDto>,
    /// Where a new feature waits for its `confirm_after` sightings: `tentative` (the default
    /// in `nearest` and `jcbb`: in the state from its first sighting, so every sighting of it
    /// counts; marginalised out if it is not seen again, and merged into a landmark it turns
    /// out to be a second name of) or `provisional` (the default in `known` mode and with
    /// `local_area`: outside the state, the chapter's list; only the confirming sighting
    /// initialises it).
    pub initiation: Option<InitiationDto>,
}

/// Where a new feature waits for confirmation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
#[schema(as = Initiation)]
pub enum InitiationDto {
    /// Outside the state, in the provisional list (Thrun §10.3.3).
    Provisional,
    /// In the state from the first sighting, tentatively.
    Tentative,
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
    /// At the current estimate, projected so that no sighting seems to tell the world's
    /// heading (the observability-constrained EKF, Huang et al. 2010).
    ObservabilityConstrained,
}

/// A fixed-lag smoother: the robot's last keyframe poses kept in the state as stochastic
/// clones, so later sightings correct the recent past (`GET …/trajectory?smoothed=true`).
/// Each clone adds 3 components to the state, so updates cost more by the square of the
/// grown state; the filtered pose is the same as without.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(as = SmootherSettings)]
pub struct SmootherConfigDto {
    /// How far back sightings still correct the path \[s\]: `ceil(lag_s / keyframe_every_s)`
    /// keyframes are kept, at most 256 (the resolved value is that count × `keyframe_every_s`).
    pub lag_s: f64,
    /// Control time between keyframes \[s\], default 1; between keyframes the path follows
    /// the filter's own relative motion.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub keyframe_every_s: Option<f64>,
}

/// The exact local-area mode (Guivant & Nebot's compressed EKF, docs/local-area.md): a step
/// costs what the robot's area costs, not what the map costs, and the rest of the map is
/// brought current exactly when the robot leaves its cell. Every answer is the dense filter's.
/// One robot; not with a smoother or tentative initiation; association and pruning need a
/// finite `sensor.max_range`. Default off.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(as = LocalAreaSettings)]
pub struct LocalAreaDto {
    /// Side of the square cell the robot stays in while an area lasts \[m\], default 20.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cell_m: Option<f64>,
    /// How far beyond the cell the area's landmarks reach \[m\]; default the sensor's
    /// `max_range` plus a quarter of a cell (a cell when the range is unlimited).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub margin_m: Option<f64>,
}

impl From<LocalAreaDto> for LocalAreaConfig {
    fn from(d: LocalAreaDto) -> Self {
        Self {
            cell: or(d.cell_m, LocalAreaConfig::default().cell),
            margin: d.margin_m,
        }
    }
}

impl From<&LocalAreaConfig> for LocalAreaDto {
    fn from(c: &LocalAreaConfig) -> Self {
        Self {
            cell_m: Some(c.cell),
            margin_m: c.margin,
        }
    }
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
    /// Default `current`; `first_estimate` (first-estimates Jacobians for landmarks) or
    /// `observability_constrained` (the OC-EKF: Jacobians at the current estimate,
    /// projected so that no sighting tells the world's heading). See docs/association.md.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub linearization: Option<LinearizationDto>,
    /// Shorthand for `landmarks.max_landmarks` (request only; must agree if both are given).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_landmarks: Option<usize>,
    /// Named robots sharing the map (a multi-robot session): each posts to
    /// `/v1/sessions/{id}/robots/{name}/steps`. Absent: one implicit robot, as always.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub robots: Option<Vec<super::robots::RobotSpecDto>>,
    /// Multi-robot sessions: the reorder window \[s\], default 0 (see docs/multi-robot.md).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reorder_window: Option<f64>,
    /// A fixed-lag smoother of the path (per robot in a multi-robot session); default off.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub smoother: Option<SmootherConfigDto>,
    /// The exact local-area mode for large maps (`{}` takes the defaults); default off.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub local_area: Option<LocalAreaDto>,
    /// The outlier gate's refusals weighed together (`{}` takes the defaults); needs
    /// `update: joint`; default off.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gate_consensus: Option<GateConsensusDto>,
}

/// The outlier gate's refusals weighed together, for sightings the client names. One named
/// sighting past the outlier gate is a misread or a wrong name, and is refused. When sightings
/// of `landmarks` distinct landmarks have been refused within `window_s` seconds of a robot's
/// control time, with no scan in between most of whose sightings passed, the robot's estimate
/// is what is wrong (a filter confident and wrong refuses every landmark it sees): its refused
/// sightings are applied with the rest, scan by scan, until most of a scan passes. One
/// landmark refused again and again counts once; a misread beside its true reading not at all. Needs `update: joint`. Default off; the
/// MRCLAM replay turns it on.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(as = GateConsensusSettings)]
pub struct GateConsensusDto {
    /// Distinct landmarks refused together that mean the pose is lost, at least 2; default 3.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub landmarks: Option<u32>,
    /// Seconds of control time over which refusals count together, default 1.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub window_s: Option<f64>,
}

impl From<GateConsensusDto> for GateConsensus {
    fn from(d: GateConsensusDto) -> Self {
        let default = GateConsensus::default();
        Self {
            landmarks: or(d.landmarks, default.landmarks),
            window_s: or(d.window_s, default.window_s),
        }
    }
}

impl From<&GateConsensus> for GateConsensusDto {
    fn from(c: &GateConsensus) -> Self {
        Self {
            landmarks: Some(c.landmarks),
            window_s: Some(c.window_s),
        }
    }
}

/// Both directions of a fieldless wire enum and its domain twin, from one table.
macro_rules! twin_enum {
    ($wire:ident <=> $domain:ident { $($variant:ident),+ $(,)? }) => {
        impl From<$wire> for $domain {
            fn from(v: $wire) -> Self {
                match v {
                    $($wire::$variant => $domain::$variant,)+
                }
            }
        }
        impl From<$domain> for $wire {
            fn from(v: $domain) -> Self {
                match v {
                    $($domain::$variant => $wire::$variant,)+
                }
            }
        }
    };
}

twin_enum!(AssociationModeDto <=> AssociationMode { Known, Nearest, Jcbb });
twin_enum!(UpdateOrderDto <=> UpdateOrder { Sequential, Joint, Iterated });
twin_enum!(LinearizationDto <=> Linearization { Current, FirstEstimate, ObservabilityConstrained });
twin_enum!(InitiationDto <=> Initiation { Provisional, Tentative });

impl From<&MotionModel> for MotionModelName {
    fn from(m: &MotionModel) -> Self {
        match m {
            MotionModel::Velocity => Self::Velocity,
            MotionModel::Odometry => Self::Odometry,
            MotionModel::Ackermann(_) => Self::Ackermann,
        }
    }
}

impl MotionDto {
    /// The domain motion model and noise, defaults filled in.
    pub(crate) fn to_domain(&self) -> Result<(MotionModel, MotionNoise), ApiError> {
        let d = RobotModel::default().motion_noise;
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

    /// The fully resolved wire form of a motion model and its noise.
    pub fn resolved(motion: &MotionModel, noise: &MotionNoise) -> Self {
        let (wheelbase, encoder_offset) = match motion {
            MotionModel::Ackermann(g) => (Some(g.wheelbase), Some(g.encoder_offset)),
            MotionModel::Velocity | MotionModel::Odometry => (None, None),
        };
        Self {
            model: Some(motion.into()),
            alphas: Some(noise.alphas.to_vec()),
            pose_noise: Some(rows(&noise.pose_noise)),
            wheelbase,
            encoder_offset,
            calibration: None,
        }
    }
}

impl TryFrom<SignatureModeDto> for SignatureMode {
    type Error = ApiError;

    fn try_from(s: SignatureModeDto) -> Result<Self, ApiError> {
        Ok(match or(s.mode, SignatureModeName::Ignore) {
            SignatureModeName::Ignore => SignatureMode::Ignore,
            SignatureModeName::Label => SignatureMode::Label,
            SignatureModeName::State => SignatureMode::State {
                std: s.std.ok_or_else(|| {
                    ApiError::invalid_config("sensor.signature.std: required for state mode")
                })?,
            },
        })
    }
}

impl From<SignatureMode> for SignatureModeDto {
    fn from(s: SignatureMode) -> Self {
        let (mode, std) = match s {
            SignatureMode::Ignore => (SignatureModeName::Ignore, None),
            SignatureMode::Label => (SignatureModeName::Label, None),
            SignatureMode::State { std } => (SignatureModeName::State, Some(std)),
        };
        Self {
            mode: Some(mode),
            std,
        }
    }
}

impl SensorDto {
    /// The domain sensor, its region and the signature mode, defaults filled in.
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
        let signature = self.signature.unwrap_or_default().try_into()?;
        Ok((sensor, region, signature))
    }

    /// The fully resolved wire form of a sensor (`signature` absent where the signature mode
    /// is not the sensor's own, as for a robot of a fleet).
    pub fn resolved(
        sensor: &SensorModel,
        region: &SensorRegion,
        signature: Option<SignatureMode>,
    ) -> Self {
        Self {
            range_std: Some(sensor.range_std),
            range_std_per_m: Some(sensor.range_std_per_m),
            bearing_std: Some(sensor.bearing_std),
            max_range: Some(region.max_range).filter(|r| r.is_finite()),
            fov: Some(region.fov),
            offset: Some(sensor.offset.into()),
            signature: signature.map(SignatureModeDto::from),
        }
    }
}

impl From<AssociationConfigDto> for AssociationConfig {
    fn from(a: AssociationConfigDto) -> Self {
        let d = AssociationConfig::default();
        Self {
            mode: or(a.mode, AssociationModeDto::Known).into(),
            outlier_gate: or(a.outlier_gate, d.outlier_gate),
            match_gate: or(a.match_gate, d.match_gate),
            new_landmark_gate: or(a.new_landmark_gate, d.new_landmark_gate),
        }
    }
}

impl From<&AssociationConfig> for AssociationConfigDto {
    fn from(a: &AssociationConfig) -> Self {
        Self {
            mode: Some(a.mode.into()),
            outlier_gate: Some(a.outlier_gate),
            match_gate: Some(a.match_gate),
            new_landmark_gate: Some(a.new_landmark_gate),
        }
    }
}

impl From<PrunePolicyDto> for PrunePolicy {
    fn from(p: PrunePolicyDto) -> Self {
        let d = PrunePolicy::default();
        Self {
            hit: or(p.hit, d.hit),
            miss: or(p.miss, d.miss),
            threshold: or(p.threshold, d.threshold),
            max: or(p.max, d.max),
        }
    }
}

impl From<&PrunePolicy> for PrunePolicyDto {
    fn from(p: &PrunePolicy) -> Self {
        Self {
            hit: Some(p.hit),
            miss: Some(p.miss),
            threshold: Some(p.threshold),
            max: Some(p.max),
        }
    }
}

impl LandmarkPolicyDto {
    /// The domain policy: `mode` decides the default `confirm_after`, `shorthand` is the
    /// top-level `max_landmarks` (which must agree with this one's if both are given).
    fn to_domain(
        self,
        mode: AssociationMode,
        shorthand: Option<usize>,
        local_area: bool,
    ) -> Result<LandmarkPolicy, ApiError> {
        let d = LandmarkPolicy::default();
        let max_landmarks = match (self.max_landmarks, shorthand) {
            (Some(a), Some(b)) if a != b => {
                return Err(ApiError::invalid_config(
                    "max_landmarks and landmarks.max_landmarks disagree",
                ))
            }
            (a, b) => a.or(b).unwrap_or(DEFAULT_MAX_LANDMARKS),
        };
        let initiation = self.initiation.map_or(
            LandmarkPolicy::default_initiation(mode, local_area),
            Initiation::from,
        );
        let default_confirm = LandmarkPolicy::default_confirm_after(mode, initiation);
        Ok(LandmarkPolicy {
            confirm_after: or(self.confirm_after, default_confirm),
            provisional_timeout: or(self.provisional_timeout, d.provisional_timeout),
            provisional_max_misses: or(self.provisional_max_misses, d.provisional_max_misses),
            prune: self.prune.map(PrunePolicy::from),
            initiation,
            max_landmarks,
        })
    }
}

impl From<&LandmarkPolicy> for LandmarkPolicyDto {
    fn from(l: &LandmarkPolicy) -> Self {
        Self {
            confirm_after: Some(l.confirm_after),
            provisional_timeout: Some(l.provisional_timeout),
            provisional_max_misses: Some(l.provisional_max_misses),
            max_landmarks: Some(l.max_landmarks),
            prune: l.prune.as_ref().map(PrunePolicyDto::from),
            initiation: Some(l.initiation.into()),
        }
    }
}

impl SmootherConfigDto {
    /// Keyframe spacing when not given \[s\].
    pub const DEFAULT_KEYFRAME_EVERY: f64 = 1.0;
}

impl TryFrom<SmootherConfigDto> for SmootherConfig {
    type Error = ApiError;

    fn try_from(s: SmootherConfigDto) -> Result<Self, ApiError> {
        let every = or(
            s.keyframe_every_s,
            SmootherConfigDto::DEFAULT_KEYFRAME_EVERY,
        );
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !positive(s.lag_s) || !positive(every) {
            return Err(ApiError::invalid_config(
                "smoother: lag_s and keyframe_every_s must be positive and finite",
            ));
        }
        let slots = (s.lag_s / every).ceil();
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

impl From<&SmootherConfig> for SmootherConfigDto {
    fn from(s: &SmootherConfig) -> Self {
        Self {
            lag_s: s.slots as f64 * s.keyframe_every,
            keyframe_every_s: Some(s.keyframe_every),
        }
    }
}

impl SessionSpecDto {
    /// The domain spec, with every default applied. Shapes are checked here; values by
    /// [`SessionSpec::validate`].
    pub fn to_spec(&self) -> Result<SessionSpec, ApiError> {
        let (motion, motion_noise) = self.motion.clone().unwrap_or_default().to_domain()?;
        let (sensor, region, signature) = self.sensor.unwrap_or_default().to_domain()?;
        let association = AssociationConfig::from(self.association.unwrap_or_default());
        let landmarks = self.landmarks.unwrap_or_default().to_domain(
            association.mode,
            self.max_landmarks,
            self.local_area.is_some(),
        )?;
        let smoother = self.smoother.map(SmootherConfig::try_from).transpose()?;
        let calibration = CalibrationDto::to_domain(
            self.motion.as_ref().and_then(|m| m.calibration.as_ref()),
            association.mode,
            &motion,
            self.local_area.is_some(),
        )?;
        let initial_covariance = match &self.initial_covariance {
            None => Matrix3::zeros(),
            Some(m) => matrix3("initial_covariance", m)?,
        };
        Ok(SessionSpec {
            name: self.name.clone(),
            filter: FilterConfig {
                signature,
                update: or(self.update, UpdateOrderDto::Sequential).into(),
                linearization: or(self.linearization, LinearizationDto::Current).into(),
                association,
                landmarks,
                smoother,
                calibration,
                local_area: self.local_area.map(LocalAreaConfig::from),
                gate_consensus: self.gate_consensus.map(GateConsensus::from),
            },
            robot: RobotModel {
                motion,
                motion_noise,
                sensor,
                region,
                marker: Vector2::zeros(),
            },
            initial_pose: self.initial_pose.unwrap_or_default().into(),
            initial_covariance,
        })
    }

    /// The fully resolved settings of a spec (what `GET /v1/sessions/{id}` reports).
    pub fn resolved(spec: &SessionSpec) -> Self {
        Self::resolved_with(spec, &Fleet::default())
    }

    /// [`SessionSpecDto::resolved`] of a session with these robots.
    pub fn resolved_with(spec: &SessionSpec, fleet: &Fleet) -> Self {
        let (f, r) = (&spec.filter, &spec.robot);
        Self {
            name: spec.name.clone(),
            initial_pose: Some(spec.initial_pose.into()),
            initial_covariance: Some(rows(&spec.initial_covariance)),
            motion: Some(MotionDto {
                // Absent where it is the default's "off" (a `known` session without it), so
                // those sessions read back as they did before the option existed.
                calibration: (f.calibration.is_some()
                    || f.association.mode != AssociationMode::Known)
                    .then(|| CalibrationDto::resolved(f.calibration.as_ref())),
                ..MotionDto::resolved(&r.motion, &r.motion_noise)
            }),
            sensor: Some(SensorDto::resolved(&r.sensor, &r.region, Some(f.signature))),
            association: Some((&f.association).into()),
            landmarks: Some((&f.landmarks).into()),
            update: Some(f.update.into()),
            linearization: Some(f.linearization.into()),
            max_landmarks: None,
            robots: fleet.is_multi().then(|| {
                fleet
                    .robots
                    .iter()
                    .map(super::robots::RobotSpecDto::resolved)
                    .collect()
            }),
            reorder_window: fleet.is_multi().then_some(fleet.reorder_window),
            smoother: f.smoother.as_ref().map(SmootherConfigDto::from),
            local_area: f.local_area.as_ref().map(LocalAreaDto::from),
            gate_consensus: f.gate_consensus.as_ref().map(GateConsensusDto::from),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every spec the wire can express comes back from its resolved form unchanged, so the
    /// two directions of each conversion agree.
    #[test]
    fn resolved_settings_read_back_as_the_same_spec() {
        let mut spec = SessionSpecDto::default().to_spec().unwrap();
        spec.robot.motion = MotionModel::Ackermann(AckermannGeometry {
            wheelbase: 2.5,
            encoder_offset: -0.3,
        });
        spec.robot.region.max_range = 30.0;
        let f = &mut spec.filter;
        f.signature = SignatureMode::State { std: 0.5 };
        f.update = UpdateOrder::Iterated;
        f.linearization = Linearization::Current;
        f.association.mode = AssociationMode::Jcbb;
        f.landmarks.prune = Some(PrunePolicy::default());
        f.smoother = Some(SmootherConfig {
            keyframe_every: 0.5,
            slots: 4,
            on_time: true,
        });
        f.local_area = Some(LocalAreaConfig {
            cell: 12.0,
            margin: Some(40.0),
        });
        let wire = SessionSpecDto::resolved(&spec);
        assert_eq!(wire.update, Some(UpdateOrderDto::Iterated));
        assert_eq!(wire.to_spec().unwrap(), spec);
    }

    /// `observability_constrained` reads back as itself; with `update: iterated` it is a
    /// refused spec, not a session.
    #[test]
    fn observability_constrained_reads_back_and_refuses_iterated() {
        let spec_of = |body: serde_json::Value| {
            let dto = serde_json::from_value::<SessionSpecDto>(body).unwrap();
            let spec = dto.to_spec().unwrap();
            spec.validate(usize::MAX).map(|()| spec)
        };
        let spec = spec_of(serde_json::json!({
            "linearization": "observability_constrained",
            "association": {"mode": "nearest"},
        }))
        .unwrap();
        assert_eq!(
            spec.filter.linearization,
            Linearization::ObservabilityConstrained
        );
        assert_eq!(SessionSpecDto::resolved(&spec).to_spec().unwrap(), spec);
        let refused = spec_of(serde_json::json!({
            "linearization": "observability_constrained",
            "update": "iterated",
        }))
        .unwrap_err();
        assert!(
            refused.to_string().contains("observability_constrained"),
            "{refused}"
        );
    }

    /// Calibration is on by default where the correspondences are unknown and off in `known`
    /// sessions (which stay the book's EKF); either can be switched, and each setting reads
    /// back as itself.
    #[test]
    fn calibration_defaults_by_association_mode() {
        let spec_of = |body: serde_json::Value| {
            serde_json::from_value::<SessionSpecDto>(body)
                .unwrap()
                .to_spec()
        };
        let known = spec_of(serde_json::json!({})).unwrap();
        assert_eq!(known.filter.calibration, None);
        assert_eq!(
            SessionSpecDto::resolved(&known).motion.unwrap().calibration,
            None,
            "a known session reads back as before the option"
        );
        for mode in ["nearest", "jcbb"] {
            let on = spec_of(serde_json::json!({"association": {"mode": mode}})).unwrap();
            assert_eq!(on.filter.calibration, Some(OdometryCalibration::default()));
            let off = spec_of(serde_json::json!({"association": {"mode": mode},
                "motion": {"calibration": {"enabled": false}}}))
            .unwrap();
            assert_eq!(off.filter.calibration, None);
            for s in [on, off] {
                assert_eq!(SessionSpecDto::resolved(&s).to_spec().unwrap(), s);
            }
        }
        let car = spec_of(serde_json::json!({"association": {"mode": "nearest"},
            "motion": {"model": "ackermann", "wheelbase": 2.8}}))
        .unwrap();
        assert_eq!(car.filter.calibration.unwrap().prior_std[2], 0.0);
        let explicit = spec_of(serde_json::json!({"motion": {"calibration": {
            "enabled": true, "prior_std": [0.1, 0.02, 0.0], "random_walk": [0, 0, 0]}}}))
        .unwrap();
        assert_eq!(
            explicit.filter.calibration.unwrap().prior_std,
            [0.1, 0.02, 0.0]
        );
        assert_eq!(
            SessionSpecDto::resolved(&explicit).to_spec().unwrap(),
            explicit
        );
        assert!(
            spec_of(serde_json::json!({"motion": {"calibration": {"prior_std": [0.1]}}})).is_err()
        );
        // The local-area mode does not carry the calibration block: off by default there, and
        // asking for both is refused when the session is validated.
        let area = spec_of(serde_json::json!({"association": {"mode": "nearest"},
            "sensor": {"max_range": 8.0}, "local_area": {}}))
        .unwrap();
        assert_eq!(area.filter.calibration, None);
        assert_eq!(SessionSpecDto::resolved(&area).to_spec().unwrap(), area);
        let both = spec_of(serde_json::json!({"association": {"mode": "nearest"},
            "sensor": {"max_range": 8.0}, "local_area": {},
            "motion": {"calibration": {"enabled": true}}}))
        .unwrap();
        assert_eq!(
            crate::slam::LocalAreaConfig::refusal(&both.filter, &[both.robot]).map(|r| r.0),
            Some("local_area_calibration")
        );
    }

    /// New features wait tentatively in the state by default where correspondences are
    /// unknown (confirmed at 5 sightings), on the provisional list in `known` sessions and with
    /// `local_area` (which refuses tentative features); a body that names its initiation gets
    /// it, and every setting reads back as itself.
    #[test]
    fn initiation_defaults_by_association_mode() {
        let spec_of = |body: serde_json::Value| {
            serde_json::from_value::<SessionSpecDto>(body)
                .unwrap()
                .to_spec()
                .unwrap()
        };
        let policy = |body| spec_of(body).filter.landmarks;
        let known = policy(serde_json::json!({}));
        assert_eq!(
            (known.initiation, known.confirm_after),
            (Initiation::Provisional, 1)
        );
        for mode in ["nearest", "jcbb"] {
            let on = policy(serde_json::json!({"association": {"mode": mode}}));
            assert_eq!(
                (on.initiation, on.confirm_after),
                (Initiation::Tentative, 5)
            );
            let off = policy(serde_json::json!({"association": {"mode": mode},
                "landmarks": {"initiation": "provisional"}}));
            assert_eq!(
                (off.initiation, off.confirm_after),
                (Initiation::Provisional, 3)
            );
            let area = spec_of(serde_json::json!({"association": {"mode": mode},
                "sensor": {"max_range": 8.0}, "local_area": {}}));
            assert_eq!(area.filter.landmarks.initiation, Initiation::Provisional);
            assert_eq!(
                crate::slam::LocalAreaConfig::refusal(&area.filter, &[area.robot]),
                None
            );
            for body in [
                serde_json::json!({"association": {"mode": mode}}),
                serde_json::json!({"association": {"mode": mode},
                    "landmarks": {"initiation": "provisional"}}),
            ] {
                let s = spec_of(body);
                assert_eq!(SessionSpecDto::resolved(&s).to_spec().unwrap(), s);
            }
        }
    }

    #[test]
    fn an_unlimited_range_is_absent_on_the_wire() {
        let spec = SessionSpecDto::default().to_spec().unwrap();
        assert_eq!(spec.robot.region.max_range, f64::INFINITY);
        let wire = SessionSpecDto::resolved(&spec);
        assert_eq!(wire.sensor.unwrap().max_range, None);
        assert_eq!(wire.to_spec().unwrap(), spec);
    }

    #[test]
    fn a_state_signature_needs_its_std() {
        let s = SignatureModeDto {
            mode: Some(SignatureModeName::State),
            std: None,
        };
        assert_eq!(
            SignatureMode::try_from(s).unwrap_err().code,
            "invalid_config"
        );
    }
}
