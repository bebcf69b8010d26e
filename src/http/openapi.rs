//! The OpenAPI document, generated from the handlers' annotations. `api/openapi.yaml` is this
//! output, committed; `tests/openapi.rs` fails when they differ.

use utoipa::OpenApi;

use super::{dto, handlers, robots, stream};

/// The REST API v1 document.
#[derive(OpenApi)]
#[openapi(
    info(
        title = "slamd REST API",
        version = "1",
        description = "EKF-SLAM sessions over HTTP/JSON. Metres, radians, seconds; matrices are \
row-major nested arrays. Errors are application/problem+json with a stable snake_case `code`."
    ),
    paths(
        handlers::healthz,
        handlers::metrics,
        handlers::create_session,
        handlers::list_sessions,
        handlers::get_session,
        handlers::delete_session,
        handlers::export_session,
        handlers::import_session,
        handlers::post_steps,
        handlers::post_controls,
        handlers::post_observations,
        handlers::get_pose,
        handlers::get_map,
        handlers::get_covariance,
        handlers::get_state,
        handlers::get_trajectory,
        handlers::get_stats,
        robots::post_robot_steps,
        robots::get_robot_pose,
        robots::get_robot_trajectory,
        stream::events,
    ),
    components(schemas(dto::Problem, dto::BatchEventDto, handlers::PoseFormat)),
    tags(
        (name = "sessions", description = "Session lifecycle"),
        (name = "steps", description = "Feeding a session"),
        (name = "read", description = "Reading estimates (ETag / If-None-Match)"),
        (name = "ops", description = "Health and metrics"),
    )
)]
pub struct ApiDoc;

/// The document as YAML (what `slamd openapi` prints and `api/openapi.yaml` holds).
pub fn yaml() -> String {
    ApiDoc::openapi()
        .to_yaml()
        .unwrap_or_else(|e| format!("# could not render the document: {e}\n"))
}
