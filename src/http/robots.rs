//! Multi-robot sessions on the wire: the robots of `POST /v1/sessions`, and the per-robot
//! routes `POST /v1/sessions/{id}/robots/{robot}/steps`, `GET …/robots/{robot}/pose` and
//! `GET …/robots/{robot}/trajectory`. Single-robot sessions never see any of this.

use super::auth::Caller;
use std::sync::Arc;

use super::finite::FiniteJson;
use axum::extract::{Path, State};
use axum::http::HeaderMap;
use axum::response::Response;
use axum::Extension;
use nalgebra::{Matrix2, Vector2};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

#[allow(unused_imports)] // `Problem` is named by the OpenAPI annotations.
use super::dto::Problem;
use super::dto::{
    matrix3, rows, EllipseDto, Matrix, MotionDto, PoseDto, SensorDto, SightingResultDto, StepDto,
    StepResultDto, StepStatusDto, TrajectoryResponse,
};
use super::error::ApiError;
use super::etag::{cached, tag};
use super::extract::{ApiJson, ApiQuery, NoQuery};
use super::handlers::{TrajectoryQuery, TRAJECTORY_LIMIT_DEFAULT, TRAJECTORY_LIMIT_MAX};
use super::AppState;
use crate::sessions::{
    Admission, BatchResult, Fleet, MapSnapshot, RobotSpec, RobotView, Session, SessionError,
    SessionSpec, StepStatus,
};
use crate::slam::RobotModel;

/// One robot of a multi-robot session. `motion` and `sensor`, when given, replace the
/// session-level ones for this robot (each as a whole); otherwise the robot shares them.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(as = RobotConfig)]
pub struct RobotSpecDto {
    /// Its name in paths and labels: 1–64 of `A-Z a-z 0-9 - _ .`.
    pub name: String,
    /// Default the origin.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub initial_pose: Option<PoseDto>,
    /// 3×3 PSD over x, y, θ; default zero.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub initial_covariance: Option<Matrix>,
    /// Its motion model and noise; default the session's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub motion: Option<MotionDto>,
    /// Its sensor (noise, mounting, range, field of view; the signature mode is the session's);
    /// default the session's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sensor: Option<SensorDto>,
    /// `[x, y]` in its frame of the marker other robots see (a barcode, a beacon) \[m\];
    /// default `[0, 0]`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub marker: Option<[f64; 2]>,
}

impl RobotSpecDto {
    /// The domain robot, `session` giving the shared defaults.
    fn to_domain(&self, session: &SessionSpec) -> Result<RobotSpec, ApiError> {
        let defaults = &session.robot;
        let (motion, motion_noise) = match &self.motion {
            Some(m) if m.calibration.is_some() => {
                return Err(ApiError::invalid_config(
                    "robots.motion.calibration: the calibration setting is the session's (every robot gets its own states)",
                ))
            }
            Some(m) => m.to_domain()?,
            None => (defaults.motion, defaults.motion_noise),
        };
        let (sensor, region) = match self.sensor {
            Some(s) if s.signature.is_some() => {
                return Err(ApiError::invalid_config(
                    "robots.sensor.signature: the signature mode is the session's",
                ))
            }
            Some(s) => {
                let (sensor, region, _) = s.to_domain()?;
                (sensor, region)
            }
            None => (defaults.sensor, defaults.region),
        };
        let [mx, my] = self.marker.unwrap_or([0.0, 0.0]);
        Ok(RobotSpec {
            name: self.name.clone(),
            model: RobotModel {
                motion,
                motion_noise,
                sensor,
                region,
                marker: Vector2::new(mx, my),
            },
            initial_pose: self.initial_pose.unwrap_or_default().into(),
            initial_covariance: match &self.initial_covariance {
                None => nalgebra::Matrix3::zeros(),
                Some(m) => matrix3("robots.initial_covariance", m)?,
            },
        })
    }

    /// The fully resolved wire form of a robot.
    pub fn resolved(r: &RobotSpec) -> Self {
        let spec = SessionSpec {
            name: None,
            filter: crate::slam::FilterConfig::default(),
            robot: r.model,
            initial_pose: r.initial_pose,
            initial_covariance: r.initial_covariance,
        };
        let wire = super::dto::SessionSpecDto::resolved(&spec);
        let mut sensor = wire.sensor.expect("resolved");
        sensor.signature = None;
        Self {
            name: r.name.clone(),
            initial_pose: wire.initial_pose,
            initial_covariance: wire.initial_covariance,
            motion: wire.motion,
            sensor: Some(sensor),
            marker: Some([r.model.marker.x, r.model.marker.y]),
        }
    }
}

/// The fleet a session body asks for (none without `robots`).
pub fn fleet(cfg: &super::dto::SessionSpecDto, spec: &SessionSpec) -> Result<Fleet, ApiError> {
    let Some(robots) = &cfg.robots else {
        if cfg.reorder_window.is_some() {
            return Err(ApiError::invalid_config(
                "reorder_window: only for sessions with robots",
            ));
        }
        return Ok(Fleet::default());
    };
    if robots.is_empty() {
        return Err(ApiError::invalid_config(
            "robots: at least one (leave it out for a single-robot session)",
        ));
    }
    Ok(Fleet {
        robots: robots
            .iter()
            .map(|r| r.to_domain(spec))
            .collect::<Result<_, _>>()?,
        reorder_window: cfg.reorder_window.unwrap_or(0.0),
    })
}

/// Body of `POST /v1/sessions/{id}/robots/{robot}/steps`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RobotStepsRequest {
    /// Accepted whole or not at all, then queued and applied in stamp order (each needs its
    /// `stamp`).
    pub steps: Vec<StepDto>,
    /// Apply every queued step (any robot's) now, whatever the window. Steps older than the
    /// newest applied one are refused afterwards (`stamp_too_old`).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub flush: bool,
}

/// The result of a robot's batch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RobotStepsResponse {
    /// Session version after the batch.
    pub version: u64,
    /// The robot's pose after the batch (steps still queued are not in it).
    pub pose: PoseDto,
    /// Per step, in input order: `applied` (with results), `queued` or `duplicate`.
    pub steps: Vec<StepResultDto>,
    /// Steps of any robot held in the reorder buffer after the batch.
    pub queued: usize,
}

impl RobotStepsResponse {
    /// The response, each step's sighting results in the order they were posted.
    fn of(r: &BatchResult, req: &RobotStepsRequest) -> Self {
        let steps = r
            .steps
            .iter()
            .zip(&req.steps)
            .map(|(s, wire)| {
                let mut landmarks = s.sightings.iter();
                let mut robots = s.robot_sightings.iter();
                let observations = if s.status == StepStatus::Applied {
                    wire.observations
                        .iter()
                        .filter_map(|o| match &o.robot {
                            None => landmarks.next().map(SightingResultDto::from),
                            Some(name) => robots.next().map(|x| SightingResultDto {
                                robot: Some(name.clone()),
                                ..SightingResultDto::from(x)
                            }),
                        })
                        .collect()
                } else {
                    Vec::new()
                };
                StepResultDto {
                    seq: s.seq,
                    status: match s.status {
                        StepStatus::Applied => StepStatusDto::Applied,
                        StepStatus::Duplicate => StepStatusDto::Duplicate,
                        StepStatus::Queued => StepStatusDto::Queued,
                    },
                    pose: s.pose.into(),
                    observations,
                    pruned: s.pruned.clone(),
                }
            })
            .collect();
        Self {
            version: r.version,
            pose: r.pose.into(),
            steps,
            queued: r.queued,
        }
    }
}

/// A robot's pose as the map and the pose route report it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RobotPoseDto {
    /// Its name.
    pub robot: String,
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
    /// 95 % ellipse of the position.
    pub ellipse: EllipseDto,
    /// Highest seq applied.
    pub seq: Option<u64>,
    /// Stamp of its last applied step.
    pub stamp: Option<f64>,
    /// Highest seq accepted (applied or queued).
    pub accepted_seq: Option<u64>,
    /// Newest stamp accepted.
    pub accepted_stamp: Option<f64>,
}

impl RobotPoseDto {
    /// From a robot of a snapshot.
    pub fn of(r: &RobotView, s: &MapSnapshot) -> Self {
        let c = r.covariance;
        Self {
            robot: r.name.clone(),
            version: s.version,
            x: r.pose.x,
            y: r.pose.y,
            theta: r.pose.theta,
            covariance: rows(&c),
            ellipse: EllipseDto::of(&Matrix2::new(c[(0, 0)], c[(0, 1)], c[(1, 0)], c[(1, 1)])),
            seq: r.progress.applied_seq,
            stamp: r.progress.applied_stamp,
            accepted_seq: r.progress.seq,
            accepted_stamp: r.progress.stamp,
        }
    }
}

/// The session and the index of its robot `name`.
fn robot_of(
    app: &AppState,
    caller: &Caller,
    id: &str,
    name: &str,
) -> Result<(Arc<Session>, usize), ApiError> {
    let s = app.registry.get_in(id, &caller.scope())?;
    if !s.fleet().is_multi() {
        return Err(SessionError::NotMultiRobot.into());
    }
    let r = s
        .fleet()
        .index(name)
        .ok_or_else(|| SessionError::UnknownRobot(name.to_string()))?;
    Ok((s, r))
}

/// Posts one robot's steps to a multi-robot session.
#[utoipa::path(post, path = "/v1/sessions/{id}/robots/{robot}/steps", tag = "steps",
    params(("id" = String, Path), ("robot" = String, Path)),
    request_body = RobotStepsRequest,
    responses((status = 200, body = RobotStepsResponse),
              (status = 408, description = "request_timeout: the body or the batch's turn behind the session's earlier batches took longer than --request-timeout; nothing was applied (a batch that got its turn is answered when done)", body = Problem, content_type = "application/problem+json"),
              (status = 404, description = "session_not_found, unknown_robot", body = Problem, content_type = "application/problem+json"),
              (status = 409, description = "stamp_too_old: a step is older than the last applied one (or than its robot's last accepted one); nothing was accepted. not_multi_robot", body = Problem, content_type = "application/problem+json"),
              (status = 422, description = "missing_stamp, self_sighting, unknown_robot, and everything /steps refuses: empty_batch, invalid_body, invalid_landmark_name, memory_budget_exceeded, missing_landmark, missing_signature, negative_dt, negative_range, non_finite_number, non_finite_state, seq_gap_too_large, steering_out_of_range, too_many_landmarks, too_many_sightings, too_many_steps, value_out_of_range, wrong_control", body = Problem, content_type = "application/problem+json"),
              (status = 503, description = "storage_unavailable", body = Problem, content_type = "application/problem+json")))]
pub async fn post_robot_steps(
    State(app): State<AppState>,
    caller: Caller,
    Extension(admission): Extension<Admission>,
    Path((id, robot)): Path<(String, String)>,
    ApiJson(req): ApiJson<RobotStepsRequest>,
) -> Result<FiniteJson<RobotStepsResponse>, ApiError> {
    let (s, r) = robot_of(&app, &caller, &id, &robot)?;
    let steps = req
        .steps
        .iter()
        .enumerate()
        .map(|(i, st)| st.to_domain(s.fleet(), r, &s.fleet().robots[r].model.motion, i))
        .collect::<Result<Vec<_>, _>>()?;
    let result = s.submit_within(steps, req.flush, &admission).await?;
    Ok(FiniteJson(RobotStepsResponse::of(&result, &req)))
}

/// One robot's pose and covariance, from the published snapshot.
#[utoipa::path(get, path = "/v1/sessions/{id}/robots/{robot}/pose", tag = "read",
    params(("id" = String, Path), ("robot" = String, Path)),
    responses((status = 400, description = "invalid_query: this route takes no query parameters", body = Problem, content_type = "application/problem+json"),
              (status = 200, body = RobotPoseDto), (status = 304, description = "Not modified"),
              (status = 404, description = "session_not_found, unknown_robot", body = Problem, content_type = "application/problem+json"),
              (status = 409, description = "not_multi_robot: the session has a single robot", body = Problem, content_type = "application/problem+json")))]
pub async fn get_robot_pose(
    State(app): State<AppState>,
    caller: Caller,
    Path((id, robot)): Path<(String, String)>,
    ApiQuery(NoQuery {}): ApiQuery<NoQuery>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let (s, r) = robot_of(&app, &caller, &id, &robot)?;
    let snap = s.snapshot();
    Ok(cached(&headers, tag(snap.version), || {
        RobotPoseDto::of(&snap.robots[r], &snap)
    }))
}

/// One robot's pose history, oldest first (indices count every robot's steps).
#[utoipa::path(get, path = "/v1/sessions/{id}/robots/{robot}/trajectory", tag = "read",
    params(("id" = String, Path), ("robot" = String, Path), TrajectoryQuery),
    responses((status = 200, description = "JSON pages, or with `format=tum` a TUM file", content((TrajectoryResponse = "application/json"), (String = "text/plain"))), (status = 304, description = "Not modified"),
              (status = 400, description = "invalid_query: a malformed or unknown query parameter", body = Problem, content_type = "application/problem+json"),
              (status = 404, description = "session_not_found, unknown_robot", body = Problem, content_type = "application/problem+json"),
              (status = 409, description = "not_multi_robot: the session has a single robot; no_smoother: `smoothed=true` of a session without a smoother", body = Problem, content_type = "application/problem+json")))]
pub async fn get_robot_trajectory(
    State(app): State<AppState>,
    caller: Caller,
    Path((id, robot)): Path<(String, String)>,
    ApiQuery(q): ApiQuery<TrajectoryQuery>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let (s, r) = robot_of(&app, &caller, &id, &robot)?;
    let limit = q.limit.unwrap_or(TRAJECTORY_LIMIT_DEFAULT);
    if limit > TRAJECTORY_LIMIT_MAX {
        return Err(ApiError::invalid_query(format!(
            "limit: at most {TRAJECTORY_LIMIT_MAX}"
        )));
    }
    super::handlers::trajectory_page(s, headers, Some(r), q, limit).await
}
