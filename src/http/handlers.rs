//! Handlers: translate DTOs to domain calls and back. Anything longer belongs in
//! [`crate::sessions`] or [`super::dto`].

use std::sync::Arc;
use std::time::UNIX_EPOCH;

use axum::extract::{Path, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Extension;
use axum::Json;
use serde::Deserialize;
use utoipa::{IntoParams, ToSchema};

use super::auth::Caller;
use super::dto::*;
use super::error::ApiError;
use super::etag::{cached, matches, tag};
use super::extract::{ApiJson, ApiJsonOrDefault, ApiQuery, NoQuery};
use super::finite::FiniteJson;
use super::AppState;
use crate::sessions::{Admission, Entity, MapSnapshot, Session, TrajectoryRange};

/// Default bound on `n` for `GET /state`: one robot without clones and 1000 landmarks of two
/// components (fewer with more robots, clones or signatures as state; see
/// [`crate::slam::StateLayout::dim`]).
pub const STATE_MAX_DEFAULT: usize = 2003;
/// Largest `?max=` accepted by `GET /state` and covariance queries.
pub const STATE_MAX_CAP: usize = 4003;
/// Default page size of `GET /trajectory`.
pub const TRAJECTORY_LIMIT_DEFAULT: usize = 10_000;
/// Largest page size of `GET /trajectory`.
pub const TRAJECTORY_LIMIT_MAX: usize = 100_000;

type Id = Path<String>;

fn created_at(s: &Session) -> f64 {
    s.created_at()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

fn info(app: &AppState, s: &Session, snap: &MapSnapshot) -> SessionInfo {
    SessionInfo {
        id: s.id().to_string(),
        name: s.spec().name.clone(),
        created_at: created_at(s),
        version: snap.version,
        seq: snap.seq,
        config: SessionSpecDto::resolved_with(s.spec(), s.fleet()),
        stats: StatsResponse::from_snapshot(snap),
        node: SessionNode::of(app.registry.durable_store()),
    }
}

/// Tag of views that also change on batches of duplicates (stats count them).
fn stats_tag(snap: &MapSnapshot) -> String {
    tag(format!("{}.{}", snap.version, snap.stats.batches))
}

/// Liveness.
#[utoipa::path(get, path = "/healthz", tag = "ops", responses((status = 200, body = Health)))]
pub async fn healthz(State(app): State<AppState>) -> Json<Health> {
    Json(Health {
        status: "ok".into(),
        sessions: app.registry.len(),
        version: env!("CARGO_PKG_VERSION").into(),
        store: app
            .registry
            .durable_store()
            .filter(|s| s.shared())
            .map(|s| {
                let h = s.health();
                crate::http::sessions_dto::StoreHealthDto {
                    reachable: h.reachable,
                    owned: h.owned,
                    node: h.node,
                    draining: app.registry.is_draining(),
                }
            }),
    })
}

/// Prometheus metrics.
#[utoipa::path(get, path = "/metrics", tag = "ops",
    responses((status = 200, description = "Prometheus text format 0.0.4", body = String, content_type = "text/plain")))]
pub async fn metrics(State(app): State<AppState>) -> Response {
    let body = app.metrics.render(&app.registry);
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], body).into_response()
}

/// Creates a session; every field of the body is optional (an empty body takes all defaults).
#[utoipa::path(post, path = "/v1/sessions", tag = "sessions", request_body = SessionSpecDto,
    responses((status = 201, body = SessionInfo),
              (status = 422, description = "invalid_config, invalid_covariance, invalid_body, non_finite_number", body = Problem, content_type = "application/problem+json"),
              (status = 429, description = "too_many_sessions", body = Problem, content_type = "application/problem+json"),
              (status = 503, description = "storage_unavailable", body = Problem, content_type = "application/problem+json")))]
pub async fn create_session(
    State(app): State<AppState>,
    caller: Caller,
    ApiJsonOrDefault(cfg): ApiJsonOrDefault<SessionSpecDto>,
) -> Result<Response, ApiError> {
    let spec = cfg.to_spec()?;
    let fleet = super::robots::fleet(&cfg, &spec)?;
    let s = app
        .registry
        .create_owned(spec, fleet, caller.owner())
        .await?;
    Ok(created(&app, &s))
}

/// 201 with the session's location and info.
fn created(app: &AppState, s: &Session) -> Response {
    let location = format!("/v1/sessions/{}", s.id());
    (
        StatusCode::CREATED,
        [(header::LOCATION, location)],
        FiniteJson(info(app, s, &s.snapshot())),
    )
        .into_response()
}

/// The whole session (settings and full state) as one JSON document for
/// `POST /v1/sessions/import`, here or on another server.
#[utoipa::path(get, path = "/v1/sessions/{id}/export", tag = "sessions", params(("id" = String, Path)),
    responses((status = 400, description = "invalid_query: this route takes no query parameters", body = Problem, content_type = "application/problem+json"),
              (status = 200, body = SessionExport),
              (status = 404, description = "session_not_found", body = Problem, content_type = "application/problem+json"),
              (status = 409, description = "session_failed, state_not_exportable", body = Problem, content_type = "application/problem+json")))]
pub async fn export_session(
    State(app): State<AppState>,
    caller: Caller,
    Path(id): Id,
    ApiQuery(NoQuery {}): ApiQuery<NoQuery>,
) -> Result<Response, ApiError> {
    let s = app.registry.get_in(&id, &caller.scope())?;
    // Copying and printing P is O(n²): off the async workers.
    let body = s
        .read(move |s| -> Result<Vec<u8>, ApiError> {
            let doc = SessionExport {
                format: EXPORT_FORMAT.into(),
                format_version: EXPORT_VERSION,
                exported_by: concat!("slamd ", env!("CARGO_PKG_VERSION")).into(),
                exported_at: created_at_now(),
                source_id: s.id().to_string(),
                owner: s.owner().map(str::to_string),
                created_at: created_at(s),
                config: SessionSpecDto::resolved_with(s.spec(), s.fleet()),
                state: (&s.export()?).into(),
            };
            let internal =
                |e: String| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", e);
            serde_json::to_vec(&doc).map_err(|e| internal(e.to_string()))
        })
        .await??;
    Ok(([(header::CONTENT_TYPE, "application/json")], body).into_response())
}

fn created_at_now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// Creates a new session (new id) from an export document; its state is the exported one.
#[utoipa::path(post, path = "/v1/sessions/import", tag = "sessions", request_body = SessionExport,
    responses((status = 201, body = SessionInfo),
              (status = 413, description = "body_too_large (raise --max-body-bytes for large maps)", body = Problem, content_type = "application/problem+json"),
              (status = 422, description = "invalid_import, unsupported_export_version, invalid_config, invalid_covariance, invalid_body, non_finite_number", body = Problem, content_type = "application/problem+json"),
              (status = 429, description = "too_many_sessions", body = Problem, content_type = "application/problem+json"),
              (status = 503, description = "storage_unavailable", body = Problem, content_type = "application/problem+json")))]
pub async fn import_session(
    State(app): State<AppState>,
    caller: Caller,
    ApiJson(doc): ApiJson<SessionExport>,
) -> Result<Response, ApiError> {
    let spec = doc.to_spec()?;
    let fleet = super::robots::fleet(&doc.config, &spec)?;
    let owner = caller.import_owner(doc.owner);
    let s = app
        .registry
        .import_owned(spec, fleet, doc.state.into(), owner)
        .await?;
    Ok(created(&app, &s))
}

/// Lists sessions with their counts.
#[utoipa::path(get, path = "/v1/sessions", tag = "sessions", responses((status = 400, description = "invalid_query: this route takes no query parameters", body = Problem, content_type = "application/problem+json"),
              (status = 200, body = SessionList)))]
pub async fn list_sessions(
    State(app): State<AppState>,
    caller: Caller,
    ApiQuery(NoQuery {}): ApiQuery<NoQuery>,
) -> Json<SessionList> {
    let scope = caller.scope();
    let node = SessionNode::of(app.registry.durable_store());
    let sessions: Vec<SessionSummary> = app
        .registry
        .list_in(&scope)
        .iter()
        .map(|s| {
            let snap = s.snapshot();
            SessionSummary {
                id: s.id().to_string(),
                name: s.spec().name.clone(),
                created_at: created_at(s),
                version: snap.version,
                seq: snap.seq,
                steps: snap.stats.steps_applied,
                landmarks: snap.stats.landmarks,
                provisional: snap.stats.provisional,
                node: node.clone(),
            }
        })
        .collect();
    let failed = app
        .registry
        .failed_in(&scope)
        .into_iter()
        .map(|f| FailedSessionDto {
            id: f.id.to_string(),
            name: f.name,
            created_at: f
                .created_at
                .duration_since(UNIX_EPOCH)
                .map_or(0.0, |d| d.as_secs_f64()),
            reason: f.reason.to_string(),
            codes: f.reason.codes().into_iter().map(str::to_string).collect(),
        })
        .collect();
    let recovered_short = app
        .registry
        .recovery()
        .map(|r| r.short.as_slice())
        .unwrap_or_default()
        .iter()
        .filter(|s| app.registry.get_in(&s.id.to_string(), &scope).is_ok())
        .map(|s| ShortSessionDto {
            id: s.id.to_string(),
            name: s.name.clone(),
            acknowledged: s.acknowledged,
            recovered: s.recovered,
            batches_lost: s.batches_lost(),
        })
        .collect();
    Json(SessionList {
        count: sessions.len(),
        sessions,
        failed,
        recovered_short,
    })
}

/// A session's resolved config and stats.
#[utoipa::path(get, path = "/v1/sessions/{id}", tag = "sessions", params(("id" = String, Path)),
    responses((status = 400, description = "invalid_query: this route takes no query parameters", body = Problem, content_type = "application/problem+json"),
              (status = 200, body = SessionInfo), (status = 304, description = "Not modified"),
              (status = 404, description = "session_not_found", body = Problem, content_type = "application/problem+json")))]
pub async fn get_session(
    State(app): State<AppState>,
    caller: Caller,
    Path(id): Id,
    ApiQuery(NoQuery {}): ApiQuery<NoQuery>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let s = app.registry.get_in(&id, &caller.scope())?;
    let snap = s.snapshot();
    Ok(cached(&headers, stats_tag(&snap), || info(&app, &s, &snap)))
}

/// Deletes a session; its event streams end.
#[utoipa::path(delete, path = "/v1/sessions/{id}", tag = "sessions", params(("id" = String, Path)),
    responses((status = 204, description = "Deleted, with its stored data"),
              (status = 404, description = "session_not_found", body = Problem, content_type = "application/problem+json"),
              (status = 503, description = "storage_unavailable", body = Problem, content_type = "application/problem+json")))]
pub async fn delete_session(
    State(app): State<AppState>,
    caller: Caller,
    Path(id): Id,
) -> Result<StatusCode, ApiError> {
    app.registry.remove_in(&id, &caller.scope()).await?;
    Ok(StatusCode::NO_CONTENT)
}

/// Validates every step, then applies them all (or none) after earlier batches.
async fn apply(
    app: &AppState,
    caller: &Caller,
    admission: &Admission,
    id: &str,
    steps: &[StepDto],
) -> Result<FiniteJson<StepsResponse>, ApiError> {
    let s: Arc<Session> = app.registry.get_in(id, &caller.scope())?;
    if s.fleet().is_multi() {
        return Err(crate::sessions::SessionError::RobotRequired.into());
    }
    let model = s.spec().robot.motion;
    let steps = steps
        .iter()
        .enumerate()
        .map(|(i, st)| st.to_domain(s.fleet(), 0, &model, i))
        .collect::<Result<Vec<_>, _>>()?;
    let r = s.submit_within(steps, false, admission).await?;
    Ok(FiniteJson(StepsResponse::from(&r)))
}

/// Applies a batch of steps, whole or not at all.
#[utoipa::path(post, path = "/v1/sessions/{id}/steps", tag = "steps", params(("id" = String, Path)),
    request_body = StepsRequest,
    responses((status = 200, body = StepsResponse),
              (status = 408, description = "request_timeout: the body or the batch's turn behind the session's earlier batches took longer than --request-timeout; nothing was applied (a batch that got its turn is answered when done)", body = Problem, content_type = "application/problem+json"),
              (status = 400, description = "invalid_json", body = Problem, content_type = "application/problem+json"),
              (status = 404, description = "session_not_found", body = Problem, content_type = "application/problem+json"),
              (status = 413, description = "body_too_large", body = Problem, content_type = "application/problem+json"),
              (status = 422, description = "empty_batch, invalid_body, invalid_landmark_name, memory_budget_exceeded, missing_landmark, missing_signature, negative_dt, negative_range, non_finite_number, non_finite_state, seq_gap_too_large, steering_out_of_range, too_many_landmarks, too_many_sightings, too_many_steps, value_out_of_range, wrong_control", body = Problem, content_type = "application/problem+json"),
              (status = 503, description = "storage_unavailable: the batch could not be logged (disk full, I/O error) and was not applied; retry", body = Problem, content_type = "application/problem+json"),
              (status = 409, description = "robot_required: a multi-robot session takes steps per robot", body = Problem, content_type = "application/problem+json")))]
pub async fn post_steps(
    State(app): State<AppState>,
    caller: Caller,
    Extension(admission): Extension<Admission>,
    Path(id): Id,
    ApiJson(req): ApiJson<StepsRequest>,
) -> Result<FiniteJson<StepsResponse>, ApiError> {
    apply(&app, &caller, &admission, &id, &req.steps).await
}

/// One prediction-only step.
#[utoipa::path(post, path = "/v1/sessions/{id}/controls", tag = "steps", params(("id" = String, Path)),
    request_body = ControlRequest,
    responses((status = 200, body = StepsResponse),
              (status = 408, description = "request_timeout: the body or the batch's turn behind the session's earlier batches took longer than --request-timeout; nothing was applied (a batch that got its turn is answered when done)", body = Problem, content_type = "application/problem+json"),
              (status = 422, description = "As for /steps", body = Problem, content_type = "application/problem+json"),
              (status = 409, description = "robot_required: a multi-robot session takes steps per robot", body = Problem, content_type = "application/problem+json")))]
pub async fn post_controls(
    State(app): State<AppState>,
    caller: Caller,
    Extension(admission): Extension<Admission>,
    Path(id): Id,
    ApiJson(req): ApiJson<ControlRequest>,
) -> Result<FiniteJson<StepsResponse>, ApiError> {
    let step = StepDto {
        seq: req.seq,
        stamp: req.stamp,
        control: Some(req.control),
        observations: Vec::new(),
    };
    apply(&app, &caller, &admission, &id, &[step]).await
}

/// One update-only step (no motion).
#[utoipa::path(post, path = "/v1/sessions/{id}/observations", tag = "steps", params(("id" = String, Path)),
    request_body = ObservationsRequest,
    responses((status = 200, body = StepsResponse),
              (status = 408, description = "request_timeout: the body or the batch's turn behind the session's earlier batches took longer than --request-timeout; nothing was applied (a batch that got its turn is answered when done)", body = Problem, content_type = "application/problem+json"),
              (status = 422, description = "As for /steps", body = Problem, content_type = "application/problem+json"),
              (status = 409, description = "robot_required: a multi-robot session takes steps per robot", body = Problem, content_type = "application/problem+json")))]
pub async fn post_observations(
    State(app): State<AppState>,
    caller: Caller,
    Extension(admission): Extension<Admission>,
    Path(id): Id,
    ApiJson(req): ApiJson<ObservationsRequest>,
) -> Result<FiniteJson<StepsResponse>, ApiError> {
    let step = StepDto {
        seq: req.seq,
        stamp: req.stamp,
        control: None,
        observations: req.observations,
    };
    apply(&app, &caller, &admission, &id, &[step]).await
}

/// Layout of `GET /pose`.
#[derive(Debug, Clone, Copy, Default, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum PoseFormat {
    /// `{seq, x, y, theta, covariance: 3×3}`.
    #[default]
    Plain,
    /// ROS `PoseWithCovariance` (6×6 row-major over x, y, z, roll, pitch, yaw).
    Ros,
}

/// Query of `GET /pose`.
#[derive(Debug, Clone, Copy, Default, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct PoseQuery {
    /// `plain` (default) or `ros`.
    pub format: Option<PoseFormat>,
}

/// The pose and its covariance, from the published snapshot.
#[utoipa::path(get, path = "/v1/sessions/{id}/pose", tag = "read", params(("id" = String, Path), PoseQuery),
    responses((status = 200, body = PoseReply), (status = 304, description = "Not modified"),
              (status = 400, description = "invalid_query: a malformed or unknown query parameter", body = Problem, content_type = "application/problem+json"),
              (status = 404, description = "session_not_found", body = Problem, content_type = "application/problem+json")))]
pub async fn get_pose(
    State(app): State<AppState>,
    caller: Caller,
    Path(id): Id,
    ApiQuery(q): ApiQuery<PoseQuery>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let snap = app.registry.get_in(&id, &caller.scope())?.snapshot();
    Ok(cached(&headers, tag(snap.version), || {
        match q.format.unwrap_or_default() {
            PoseFormat::Plain => PoseReply::Plain(PoseResponse::from_snapshot(&snap)),
            PoseFormat::Ros => PoseReply::Ros(RosPoseResponse::from_snapshot(&snap)),
        }
    }))
}

/// Query of `GET /map`.
#[derive(Debug, Clone, Default, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct MapQuery {
    /// `xmin,ymin,xmax,ymax` \[m\]: only the landmarks whose estimate is inside this window
    /// (edges included), for views of big maps; the robots are listed as without it.
    pub bbox: Option<String>,
}

/// A `bbox` query: four finite numbers, `xmin ≤ xmax` and `ymin ≤ ymax`.
fn bbox(text: &str) -> Result<[f64; 4], ApiError> {
    let bad = || {
        ApiError::unprocessable(
            "invalid_bbox",
            format!("bbox: four finite numbers xmin,ymin,xmax,ymax with xmin ≤ xmax and ymin ≤ ymax (got {text:?})"),
        )
    };
    let v: Vec<f64> = text
        .split(',')
        .map(|p| p.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| bad())?;
    match v[..] {
        [x0, y0, x1, y1] if v.iter().all(|x| x.is_finite()) && x0 <= x1 && y0 <= y1 => {
            Ok([x0, y0, x1, y1])
        }
        _ => Err(bad()),
    }
}

/// Landmarks, confirmed and provisional, with 95 % ellipses; with `bbox`, those in a window.
#[utoipa::path(get, path = "/v1/sessions/{id}/map", tag = "read", params(("id" = String, Path), MapQuery),
    responses((status = 400, description = "invalid_query: an unknown query parameter", body = Problem, content_type = "application/problem+json"),
              (status = 200, body = MapResponse), (status = 304, description = "Not modified"),
              (status = 404, description = "session_not_found", body = Problem, content_type = "application/problem+json"),
              (status = 422, description = "invalid_bbox: not four finite numbers xmin,ymin,xmax,ymax in order", body = Problem, content_type = "application/problem+json")))]
pub async fn get_map(
    State(app): State<AppState>,
    caller: Caller,
    Path(id): Id,
    ApiQuery(q): ApiQuery<MapQuery>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let window = q.bbox.as_deref().map(bbox).transpose()?;
    let snap = app.registry.get_in(&id, &caller.scope())?.snapshot();
    let etag = tag(snap.version);
    let at_once = snap.landmarks.is_listed() || matches(&headers, &etag);
    let respond = move || {
        cached(&headers, etag, || match window {
            None => MapResponse::from(&*snap),
            Some([x0, y0, x1, y1]) => MapResponse::of(&snap, |p| {
                (x0..=x1).contains(&p.x) && (y0..=y1).contains(&p.y)
            }),
        })
    };
    if at_once {
        return Ok(respond());
    }
    // In the local-area mode the map is computed from the area's view when first read (see
    // `MapLandmarks`: 40 ms for all of 10,000 landmarks): on the blocking pool. It takes no
    // lock, so it answers while a batch runs.
    tokio::task::spawn_blocking(respond)
        .await
        .map_err(|e| crate::sessions::SessionError::Internal(e.to_string()).into())
}

/// Query of `GET /covariance`.
#[derive(Debug, Clone, Default, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct CovarianceQuery {
    /// Comma-separated entities: `robot` (x, y, θ; the first robot of a multi-robot session),
    /// `robot:<name>` (a named robot's x, y, θ) or a landmark id (x, y). Repeats are
    /// allowed and repeat rows. A landmark literally named `robot`, or with a comma in its
    /// name, cannot be addressed here (use `/state`).
    pub of: String,
}

fn entities(of: &str) -> Result<Vec<Entity>, ApiError> {
    let names: Vec<&str> = of.split(',').map(str::trim).collect();
    if names.iter().any(|n| n.is_empty()) {
        return Err(ApiError::invalid_query(
            "of: a comma-separated list of robot and landmark ids",
        ));
    }
    Ok(names
        .into_iter()
        .map(|n| {
            if n == "robot" {
                Entity::Robot
            } else if let Some(name) = n.strip_prefix("robot:") {
                Entity::NamedRobot(name.to_string())
            } else {
                Entity::Landmark(n.to_string())
            }
        })
        .collect())
}

/// The joint covariance block of the named entities, read under the short filter lock.
#[utoipa::path(get, path = "/v1/sessions/{id}/covariance", tag = "read", params(("id" = String, Path), CovarianceQuery),
    responses((status = 200, body = CovarianceResponse), (status = 304, description = "Not modified"),
              (status = 400, description = "invalid_query", body = Problem, content_type = "application/problem+json"),
              (status = 404, description = "session_not_found, unknown_landmark", body = Problem, content_type = "application/problem+json"),
              (status = 422, description = "state_too_large", body = Problem, content_type = "application/problem+json")))]
pub async fn get_covariance(
    State(app): State<AppState>,
    caller: Caller,
    Path(id): Id,
    ApiQuery(q): ApiQuery<CovarianceQuery>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let s = app.registry.get_in(&id, &caller.scope())?;
    let of = entities(&q.of)?;
    let names = q.of.split(',').map(|n| n.trim().to_string()).collect();
    locked_read(s, headers, move |s| {
        let block = s.covariance(&of, STATE_MAX_CAP)?;
        Ok((
            block.version,
            CovarianceResponse {
                version: block.version,
                of: names,
                labels: block.labels,
                matrix: rows(&block.matrix),
            },
        ))
    })
    .await
}

/// A read that takes the session's filter lock, kept off the async workers: a client that has
/// the published version gets its 304 from the snapshot without the lock; otherwise `read`
/// (the copy, returning the version it was taken at and the body) and the body's
/// serialisation run on the blocking pool through [`Session::read`], so a batch holding the
/// lock, or a large body, delays only this request.
pub(super) async fn locked_read<T: serde::Serialize + 'static>(
    s: Arc<Session>,
    headers: HeaderMap,
    read: impl FnOnce(&Session) -> Result<(u64, T), ApiError> + Send + 'static,
) -> Result<Response, ApiError> {
    let etag = tag(s.snapshot().version);
    if super::etag::matches(&headers, &etag) {
        return Ok(cached(&headers, etag, || ()));
    }
    s.read(move |s| {
        let (version, body) = read(s)?;
        Ok(cached(&headers, tag(version), || body))
    })
    .await?
}

/// Query of `GET /state`.
#[derive(Debug, Clone, Copy, Default, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct StateQuery {
    /// Largest state dimension the caller accepts; default 2003, at most 4003.
    pub max: Option<usize>,
}

/// The full mean and covariance, refused beyond `max` (`state_too_large`).
#[utoipa::path(get, path = "/v1/sessions/{id}/state", tag = "read", params(("id" = String, Path), StateQuery),
    responses((status = 200, body = StateResponse), (status = 304, description = "Not modified"),
              (status = 400, description = "invalid_query: a malformed or unknown query parameter", body = Problem, content_type = "application/problem+json"),
              (status = 404, description = "session_not_found", body = Problem, content_type = "application/problem+json"),
              (status = 422, description = "state_too_large", body = Problem, content_type = "application/problem+json"),
              (status = 503, description = "memory_budget_exceeded: the server's memory budget has no room for the copy now", body = Problem, content_type = "application/problem+json")))]
pub async fn get_state(
    State(app): State<AppState>,
    caller: Caller,
    Path(id): Id,
    ApiQuery(q): ApiQuery<StateQuery>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let s = app.registry.get_in(&id, &caller.scope())?;
    let max = q.max.unwrap_or(STATE_MAX_DEFAULT);
    if max > STATE_MAX_CAP {
        return Err(ApiError::invalid_query(format!(
            "max: at most {STATE_MAX_CAP}"
        )));
    }
    let snap = s.snapshot();
    if matches(&headers, &tag(snap.version)) {
        return Ok(cached(&headers, tag(snap.version), || ()));
    }
    // The copy of P counts against the memory budget until its last byte is sent.
    let dim = snap.stats.state_dim as u64;
    let held = app
        .registry
        .counters()
        .memory
        .hold(8 * dim * dim + STATE_CHUNK as u64)
        .ok_or_else(|| {
            ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "memory_budget_exceeded",
                "the server's memory budget has no room for this state copy now; retry later",
            )
        })?;
    // The copy takes the filter's lock: on the blocking pool, as every locked read.
    let st = s
        .read(move |s| -> Result<_, ApiError> {
            let st = s.state_copy(max)?;
            // Streamed, so checked here rather than by `FiniteJson`.
            crate::http::finite::check(&st.mean)
                .and_then(|()| crate::http::finite::check(st.covariance.as_slice()))
                .map_err(|e| {
                    ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", e.to_string())
                })?;
            Ok(st)
        })
        .await??;
    let etag = tag(st.version);
    let chunks = StateResponse::json_chunks(st, STATE_CHUNK).map(move |c| {
        let _held = &held;
        Ok::<_, std::convert::Infallible>(axum::body::Bytes::from(c))
    });
    let mut res = Response::new(axum::body::Body::from_stream(futures_util::stream::iter(
        chunks,
    )));
    let h = res.headers_mut();
    h.insert(
        header::CONTENT_TYPE,
        header::HeaderValue::from_static("application/json"),
    );
    if let Ok(v) = header::HeaderValue::from_str(&etag) {
        h.insert(header::ETAG, v);
    }
    h.insert(
        header::CACHE_CONTROL,
        header::HeaderValue::from_static("no-cache"),
    );
    Ok(res)
}

/// Bytes per chunk of a streamed `/state` body.
const STATE_CHUNK: usize = 64 * 1024;

/// Query of `GET /trajectory`.
#[derive(Debug, Clone, Copy, Default, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct TrajectoryQuery {
    /// Only poses with `index` above this.
    pub since: Option<u64>,
    /// Most poses returned; default 10000, at most 100000.
    pub limit: Option<usize>,
    /// Each pose as the session's fixed-lag smoother has it now (final once the smoother's
    /// lag has passed it) instead of as it was filtered; 409 `no_smoother` for a session
    /// created without `smoother`. Default false.
    pub smoothed: Option<bool>,
    /// `json` (default) or `tum`: the whole kept trajectory (not paged: no `since` or
    /// `limit`) of one robot as a TUM file, `text/plain` lines `t x y z qx qy qz qw` (z = 0,
    /// yaw-only quaternion; t the step's stamp, or the sum of `dt` from the start for a step
    /// without one). A multi-robot session's TUM trajectory is per robot
    /// (`/robots/{robot}/trajectory?format=tum`).
    pub format: Option<TrajectoryFormat>,
}

/// The layout of `GET /trajectory`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum TrajectoryFormat {
    /// Pages of JSON points.
    #[default]
    Json,
    /// A TUM file.
    Tum,
}

/// The pose history, oldest first (the server keeps the newest 100000 by default).
#[utoipa::path(get, path = "/v1/sessions/{id}/trajectory", tag = "read", params(("id" = String, Path), TrajectoryQuery),
    responses((status = 200, description = "JSON pages, or with `format=tum` a TUM file", content((TrajectoryResponse = "application/json"), (String = "text/plain"))), (status = 304, description = "Not modified"),
              (status = 400, description = "invalid_query: a malformed or unknown query parameter", body = Problem, content_type = "application/problem+json"),
              (status = 404, description = "session_not_found", body = Problem, content_type = "application/problem+json"),
              (status = 409, description = "no_smoother: `smoothed=true` of a session without a smoother", body = Problem, content_type = "application/problem+json")))]
pub async fn get_trajectory(
    State(app): State<AppState>,
    caller: Caller,
    Path(id): Id,
    ApiQuery(q): ApiQuery<TrajectoryQuery>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let s = app.registry.get_in(&id, &caller.scope())?;
    let limit = q.limit.unwrap_or(TRAJECTORY_LIMIT_DEFAULT);
    if limit > TRAJECTORY_LIMIT_MAX {
        return Err(ApiError::invalid_query(format!(
            "limit: at most {TRAJECTORY_LIMIT_MAX}"
        )));
    }
    trajectory_page(s, headers, None, q, limit).await
}

/// `GET /trajectory` of one robot (`None`: every robot) through [`locked_read`].
pub(super) async fn trajectory_page(
    s: Arc<Session>,
    headers: HeaderMap,
    robot: Option<usize>,
    q: TrajectoryQuery,
    limit: usize,
) -> Result<Response, ApiError> {
    if q.format == Some(TrajectoryFormat::Tum) {
        return super::interop::trajectory_tum(s, headers, robot, q).await;
    }
    locked_read(s, headers, move |s| {
        let (version, pts) = s.trajectory(TrajectoryRange {
            robot,
            since: q.since,
            limit,
            smoothed: q.smoothed.unwrap_or(false),
        })?;
        Ok((
            version,
            TrajectoryResponse {
                version,
                poses: pts.iter().map(TrajectoryPointDto::from).collect(),
            },
        ))
    })
    .await
}

/// Counters, NIS average and timings.
#[utoipa::path(get, path = "/v1/sessions/{id}/stats", tag = "read", params(("id" = String, Path)),
    responses((status = 400, description = "invalid_query: this route takes no query parameters", body = Problem, content_type = "application/problem+json"),
              (status = 200, body = StatsResponse), (status = 304, description = "Not modified"),
              (status = 404, description = "session_not_found", body = Problem, content_type = "application/problem+json")))]
pub async fn get_stats(
    State(app): State<AppState>,
    caller: Caller,
    Path(id): Id,
    ApiQuery(NoQuery {}): ApiQuery<NoQuery>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let s = app.registry.get_in(&id, &caller.scope())?;
    let snap = s.snapshot();
    Ok(cached(&headers, stats_tag(&snap), || {
        StatsResponse::from_snapshot(&snap)
    }))
}

/// Unknown routes.
pub async fn not_found() -> ApiError {
    ApiError::from_status(StatusCode::NOT_FOUND)
}

/// Known routes, wrong method.
pub async fn method_not_allowed() -> ApiError {
    ApiError::from_status(StatusCode::METHOD_NOT_ALLOWED)
}
