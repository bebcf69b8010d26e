//! Wire types of REST API v1 and their translation to and from domain types.
//!
//! Metres, radians, seconds; matrices are row-major nested arrays. Request types refuse
//! unknown fields, so a misspelt setting is an error instead of a silently ignored default.

use nalgebra::{Matrix2, Matrix3};
use serde::{Deserialize, Deserializer, Serialize};
use utoipa::ToSchema;

use super::error::ApiError;
use crate::sessions::{
    BatchResult, Fleet, LandmarkStatus, LandmarkView, MapSnapshot, SessionError, SessionStats,
    StateCopy, StepInput, StepStatus,
};
use crate::slam::{
    geometry::Ellipse, Control, MotionModel, Observation, Pose2, RejectReason, RobotSighting,
    SightingOutcome, SightingStatus,
};

/// A row-major matrix.
pub type Matrix = Vec<Vec<f64>>;

pub use super::export::{SessionExport, EXPORT_FORMAT, EXPORT_VERSION};
pub use super::sessions_dto::*;
pub use super::spec::*;

/// A planar pose.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PoseDto {
    /// \[m\], default 0.
    #[serde(default)]
    pub x: f64,
    /// \[m\], default 0.
    #[serde(default)]
    pub y: f64,
    /// Heading \[rad\], counter-clockwise from world x, default 0.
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

/// `v`, or the default `d`.
pub(super) fn or<T>(v: Option<T>, d: T) -> T {
    v.unwrap_or(d)
}

/// A control. Give the fields of the session's model: velocity `v, w, dt`; odometry
/// `rot1, trans, rot2, dt` or `from, to, dt`; ackermann `speed, steer, dt`. `dt` ≥ 0 \[s\].
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ControlDto {
    /// Velocity: translational velocity [m/s].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub v: Option<f64>,
    /// Velocity: rotational velocity [rad/s].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub w: Option<f64>,
    /// Odometry: first rotation \[rad\].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rot1: Option<f64>,
    /// Odometry: translation \[m\].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub trans: Option<f64>,
    /// Odometry: second rotation \[rad\].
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
    /// Ackermann: steering angle \[rad\].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub steer: Option<f64>,
    /// Duration \[s\], required, ≥ 0 (0: sightings at the same instant as the last step).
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
    /// Range \[m\] > 0.
    pub range: f64,
    /// Bearing \[rad\] in the sensor frame, counter-clockwise.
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
    /// Sessions with robots: the name of another robot of the session whose marker was
    /// measured (then `landmark` and `signature` must be absent); updates both robots' poses.
    /// In a single-robot session it is refused (422 `invalid_body`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub robot: Option<String>,
}

/// One step: predict with `control` (if any), then apply `observations`. The one step type
/// of every route: a single-robot session's steps are those of its one robot (a fleet of one).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct StepDto {
    /// Retry key: a step whose seq was applied before is a `duplicate` and is not applied
    /// again; one at or below the last applied seq that was never applied refuses the batch
    /// (409 `seq_out_of_order`), and one more than the server's `--max-seq-gap` above it
    /// (422 `seq_gap_too_large`). Steps without seq always apply. With robots, seqs count per
    /// robot, and a step whose seq is not above its robot's last accepted one is a `duplicate`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seq: Option<u64>,
    /// Client time stamp \[s\], stored with the trajectory. Required for the steps of a
    /// session with robots: they are applied in stamp order.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stamp: Option<f64>,
    /// The motion since the (robot's) previous step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub control: Option<ControlDto>,
    /// Sightings after the motion; landmark ones are applied first, then robot ones.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub observations: Vec<ObservationDto>,
}

/// The landmark and robot sightings of a step.
type Sightings = (Vec<Observation>, Vec<RobotSighting>);

impl StepDto {
    /// The domain step of robot `robot` of `fleet` (robot 0 of an empty fleet: a single-robot
    /// session), which moves by `model`; `index` locates errors. The one conversion of a wire
    /// step: its control is refused before its sightings.
    pub fn to_domain(
        &self,
        fleet: &Fleet,
        robot: usize,
        model: &MotionModel,
        index: usize,
    ) -> Result<StepInput, ApiError> {
        let control = match &self.control {
            None => None,
            Some(c) => Some(c.to_domain(model).map_err(|e| e.at_step(index))?),
        };
        let (observations, robot_sightings) = self.sightings(fleet, robot, index)?;
        Ok(StepInput {
            robot,
            seq: self.seq,
            stamp: self.stamp,
            control,
            observations,
            robot_sightings,
        })
    }

    /// The step's landmark sightings and its sightings of other robots of `fleet`, in order.
    fn sightings(&self, fleet: &Fleet, robot: usize, index: usize) -> Result<Sightings, ApiError> {
        let mut observations = Vec::new();
        let mut robot_sightings = Vec::new();
        for (k, o) in self.observations.iter().enumerate() {
            let Some(name) = &o.robot else {
                observations.push(Observation {
                    range: o.range,
                    bearing: o.bearing,
                    landmark: o.landmark.clone(),
                    signature: o.signature,
                });
                continue;
            };
            let at = |e: ApiError| e.at_step(index).at_sighting(k);
            if !fleet.is_multi() {
                return Err(at(ApiError::unprocessable(
                    "invalid_body",
                    "robot: only sessions with robots have other robots to sight",
                )));
            }
            if o.landmark.is_some() || o.signature.is_some() {
                return Err(at(ApiError::unprocessable(
                    "invalid_body",
                    "a robot sighting has no landmark or signature",
                )));
            }
            let seen = fleet
                .index(name)
                .ok_or_else(|| at(SessionError::UnknownRobot(name.clone()).into()))?;
            if seen == robot {
                return Err(at(ApiError::unprocessable(
                    "self_sighting",
                    "a robot cannot sight itself",
                )));
            }
            robot_sightings.push(RobotSighting {
                robot: seen,
                range: o.range,
                bearing: o.bearing,
            });
        }
        Ok((observations, robot_sightings))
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
    /// \[m\].
    pub x: f64,
    /// \[m\].
    pub y: f64,
    /// \[rad\].
    pub theta: f64,
    /// 3×3 over x, y, θ.
    pub covariance: Matrix,
}

/// A ROS `geometry_msgs/Point`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RosPoint {
    /// \[m\].
    pub x: f64,
    /// \[m\].
    pub y: f64,
    /// \[m\], always 0.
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
    /// √(χ²₂(0.95) λ_max) \[m\], χ²₂(0.95) ≈ 5.991.
    pub semi_major: f64,
    /// √(χ²₂(0.95) λ_min) \[m\].
    pub semi_minor: f64,
    /// Angle of the major axis from world x \[rad\], in (−π/2, π/2].
    pub angle: f64,
}

impl EllipseDto {
    /// The 95 % ellipse of a 2×2 covariance ([`Ellipse::of`]).
    pub fn of(c: &Matrix2<f64>) -> Self {
        let e = Ellipse::of(c);
        Self {
            confidence: e.confidence,
            semi_major: e.semi_major,
            semi_minor: e.semi_minor,
            angle: e.angle,
        }
    }
}

/// A landmark.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct LandmarkDto {
    /// Its name.
    pub id: String,
    /// \[m\].
    pub x: f64,
    /// \[m\].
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
        Self::with(s, s.landmarks.all().iter().map(LandmarkDto::from).collect())
    }
}

impl MapResponse {
    /// The map with the landmarks whose position `keep` accepts (a window of a big map: only
    /// those are converted, and in the local-area mode only those are computed).
    pub fn of(s: &MapSnapshot, keep: impl Fn(&nalgebra::Vector2<f64>) -> bool) -> Self {
        let kept = s.landmarks.within(keep);
        Self::with(s, kept.iter().map(LandmarkDto::from).collect())
    }

    fn with(s: &MapSnapshot, landmarks: Vec<LandmarkDto>) -> Self {
        Self {
            seq: s.seq,
            version: s.version,
            landmarks,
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
    /// \[m\].
    pub x: f64,
    /// \[m\].
    pub y: f64,
    /// \[rad\].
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
    /// Mean per applied step \[µs\].
    pub apply_mean_us: f64,
    /// Longest single step \[µs\].
    pub apply_max_us: f64,
    /// Total \[ms\].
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sessions::RobotSpec;
    use crate::slam::RobotModel;

    fn robot(name: &str) -> RobotSpec {
        RobotSpec {
            name: name.into(),
            model: RobotModel {
                motion: MotionModel::Velocity,
                motion_noise: RobotModel::default().motion_noise,
                sensor: Default::default(),
                region: Default::default(),
                marker: Default::default(),
            },
            initial_pose: Pose2::default(),
            initial_covariance: Matrix3::zeros(),
        }
    }

    fn step(body: &str) -> StepDto {
        serde_json::from_str(body).expect("a valid step body")
    }

    /// One wire step for every route: a robot sighting becomes a robot sighting of the fleet,
    /// and a single-robot session (an empty fleet) refuses one as a body error.
    #[test]
    fn one_step_type_for_one_robot_or_many() {
        let fleet = Fleet {
            robots: vec![robot("a"), robot("b")],
            reorder_window: 0.0,
        };
        let st = step(
            r#"{"stamp": 1.0, "observations": [
                {"range": 1.0, "bearing": 0.0, "landmark": 7},
                {"range": 2.0, "bearing": 0.5, "robot": "b"}]}"#,
        );
        let input = st.to_domain(&fleet, 0, &MotionModel::Velocity, 0).unwrap();
        assert_eq!(input.observations.len(), 1);
        assert_eq!(input.observations[0].landmark.as_deref(), Some("7"));
        assert_eq!(input.robot_sightings.len(), 1);
        assert_eq!(input.robot_sightings[0].robot, 1);

        let single = st.to_domain(&Fleet::default(), 0, &MotionModel::Velocity, 3);
        let e = single.unwrap_err();
        assert_eq!(
            (e.code, e.step, e.sighting),
            ("invalid_body", Some(3), Some(1))
        );

        let own = st
            .to_domain(&fleet, 1, &MotionModel::Velocity, 0)
            .unwrap_err();
        assert_eq!(own.code, "self_sighting");
    }
}
