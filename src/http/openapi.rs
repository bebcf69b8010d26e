//! The OpenAPI document, generated from the handlers' annotations. `api/openapi.yaml` is this
//! output, committed; `tests/service/openapi.rs` fails when they differ.

use utoipa::openapi::content::ContentBuilder;
use utoipa::openapi::path::Operation;
use utoipa::openapi::response::ResponseBuilder;
use utoipa::openapi::security::{
    ApiKey, ApiKeyValue, Http, HttpAuthScheme, SecurityRequirement, SecurityScheme,
};
use utoipa::openapi::{Ref, RefOr};
use utoipa::{Modify, OpenApi};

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
    modifiers(&Access),
    tags(
        (name = "sessions", description = "Session lifecycle"),
        (name = "steps", description = "Feeding a session"),
        (name = "read", description = "Reading estimates (ETag / If-None-Match)"),
        (name = "ops", description = "Health and metrics"),
    )
)]
pub struct ApiDoc;

/// Security schemes and the responses every data route may give whatever it does: with a
/// tokens file, `bearer` (or `access_token` in the query, on GET); without one, nothing
/// (hence the empty requirement). `/healthz` and the dashboard need no token.
struct Access;

fn problem(description: &str) -> RefOr<utoipa::openapi::Response> {
    ResponseBuilder::new()
        .description(description)
        .content(
            super::error::PROBLEM_JSON,
            ContentBuilder::new()
                .schema(Some(Ref::from_schema_name("Problem")))
                .build(),
        )
        .build()
        .into()
}

impl Modify for Access {
    fn modify(&self, doc: &mut utoipa::openapi::OpenApi) {
        if let Some(c) = doc.components.as_mut() {
            c.add_security_scheme(
                "bearer",
                SecurityScheme::Http(Http::new(HttpAuthScheme::Bearer)),
            );
            c.add_security_scheme(
                "access_token",
                SecurityScheme::ApiKey(ApiKey::Query(ApiKeyValue::with_description(
                    super::auth::QUERY_TOKEN,
                    "The bearer token as a query parameter, GET only (EventSource cannot set headers)",
                ))),
            );
        }
        let none: Vec<String> = Vec::new();
        for (path, item) in doc.paths.paths.iter_mut() {
            let public = path == "/healthz";
            let ops: [(&str, &mut Option<Operation>); 3] = [
                ("get", &mut item.get),
                ("post", &mut item.post),
                ("delete", &mut item.delete),
            ];
            for (method, op) in ops {
                let Some(op) = op.as_mut() else { continue };
                let has_body = op.request_body.is_some();
                let r = &mut op.responses.responses;
                // Refusals any JSON body or any session id may meet, declared once here.
                if has_body {
                    r.entry("400".into())
                        .or_insert_with(|| problem("invalid_json: the body is not JSON"));
                    r.entry("413".into())
                        .or_insert_with(|| problem("body_too_large (see --max-body-bytes)"));
                    r.entry("422".into()).or_insert_with(|| {
                        problem("invalid_body, non_finite_number, or a refused value")
                    });
                }
                if path.contains("{id}") {
                    r.entry("404".into()).or_insert_with(|| {
                        problem("session_not_found (also for another owner's session)")
                    });
                }
                r.entry("429".into()).or_insert_with(|| {
                    problem("rate_limited (see Retry-After), or a quota such as too_many_sessions")
                });
                if public {
                    op.security = Some(vec![SecurityRequirement::default()]);
                    continue;
                }
                let mut any = vec![
                    SecurityRequirement::default(),
                    SecurityRequirement::new("bearer", none.clone()),
                ];
                if method == "get" {
                    any.push(SecurityRequirement::new("access_token", none.clone()));
                }
                op.security = Some(any);
                r.entry("401".into())
                    .or_insert_with(|| problem("unauthorized: no token, or an unknown one"));
                r.entry("403".into()).or_insert_with(|| {
                    problem("forbidden: the token's role does not allow this request")
                });
            }
        }
    }
}

/// The document as YAML (what `slamd openapi` prints and `api/openapi.yaml` holds).
pub fn yaml() -> String {
    ApiDoc::openapi()
        .to_yaml()
        .unwrap_or_else(|e| format!("# could not render the document: {e}\n"))
}
