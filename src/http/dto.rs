//! Wire types of REST API v1 and their translation to and from domain types.
//!
//! Metres, radians, seconds; matrices are row-major nested arrays. Request types refuse
//! unknown fields, so a misspelt setting is an error instead of a silently ignored default.

use nalgebra::Matrix3;
use serde::{Deserialize, Deserializer, Serialize};
use utoipa::ToSchema;

use super::error::ApiError;
use crate::sessions::{BatchResult, Fleet, SessionError, StepInput, StepStatus};
use crate::slam::{
    Control, LandmarkId, MotionModel, Observation, Pose2, RejectReason, RobotSighting,
    SightingOutcome, SightingStatus,
};

/// A row-major matrix.
pub type Matrix = Vec<Vec<f64>>;

pub use super::export::{SessionExport, EXPORT_FORMAT, EXPORT_VERSION};
pub use super::reads_dto::*;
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

/// The wire form of a domain sighting of the stepping robot (what a client posts for it).
impl From<Observation> for ObservationDto {
    fn from(o: Observation) -> Self {
        Self {
            range: o.range,
            bearing: o.bearing,
            landmark: o.landmark,
            signature: o.signature,
            robot: None,
        }
    }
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
    /// Between the match and new-landmark gates, or a loop closure waiting for its second
    /// sighting at the same place; dropped.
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
    #[schema(value_type = Option<String>)]
    pub landmark: Option<LandmarkId>,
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
    #[schema(value_type = Vec<String>)]
    pub pruned: Vec<LandmarkId>,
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
