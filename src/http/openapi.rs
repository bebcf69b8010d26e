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

use super::{dto, handlers, interop, robots, stream};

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
        crate::cluster::drain,
        handlers::create_session,
        handlers::list_sessions,
        handlers::get_session,
        handlers::delete_session,
        handlers::export_session,
        interop::export_mcap,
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
    components(schemas(
        dto::Problem,
        dto::BatchEventDto,
        handlers::PoseFormat,
        handlers::TrajectoryFormat
    )),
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
        list_problem_codes(doc);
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

/// The `Problem` schema's `code` as the closed list [`super::error::CODES`].
fn list_problem_codes(doc: &mut utoipa::openapi::OpenApi) {
    use utoipa::openapi::schema::Schema;
    let Some(c) = doc.components.as_mut() else {
        return;
    };
    if let Some(RefOr::T(Schema::Object(problem))) = c.schemas.get_mut("Problem") {
        if let Some(RefOr::T(Schema::Object(code))) = problem.properties.get_mut("code") {
            code.enum_values = Some(super::error::CODES.iter().map(|c| (*c).into()).collect());
        }
    }
}

/// The document: the annotations, with every session setting's default stated as its
/// schema's `default` keyword (see `state_defaults`).
pub fn document() -> utoipa::openapi::OpenApi {
    let mut doc = serde_json::to_value(ApiDoc::openapi()).expect("the document serializes");
    unescape_units(&mut doc);
    state_defaults(&mut doc);
    serde_json::from_value(doc).expect("the document reads back")
}

/// The document as YAML (what `slamd openapi` prints and `api/openapi.yaml` holds).
pub fn yaml() -> String {
    document()
        .to_yaml()
        .unwrap_or_else(|e| format!("# could not render the document: {e}\n"))
}

/// Doc comments write units as `\[m\]` so rustdoc does not take them for links; the
/// descriptions the comments become say `[m]`.
fn unescape_units(v: &mut serde_json::Value) {
    match v {
        serde_json::Value::String(s) if s.contains("\\[") || s.contains("\\]") => {
            *s = s.replace("\\[", "[").replace("\\]", "]");
        }
        serde_json::Value::Array(a) => a.iter_mut().for_each(unescape_units),
        serde_json::Value::Object(m) => m.values_mut().for_each(unescape_units),
        _ => {}
    }
}

/// Writes what a session created with an empty body reports as its `config` into the
/// `SessionConfig` schema as `default` keywords: the defaults are read off the code that
/// resolves them, never typed twice. A property gets the default when the resolved value is
/// not null; settings objects whose fields are all optional (`MotionConfig`, `SensorConfig`,
/// …) are descended into, others (a pose, a matrix) get their whole value.
fn state_defaults(doc: &mut serde_json::Value) {
    let cfg = super::dto::SessionSpecDto::default();
    let spec = cfg.to_spec().expect("the empty body is valid");
    let fleet = super::robots::fleet(&cfg, &spec).expect("the empty body is valid");
    let resolved = serde_json::to_value(super::dto::SessionSpecDto::resolved_with(&spec, &fleet))
        .expect("the resolved settings serialize");
    let schemas = doc["components"]["schemas"].take();
    let mut schemas = match schemas {
        serde_json::Value::Object(m) => m,
        _ => return,
    };
    descend(&mut schemas, "SessionConfig", &resolved);
    doc["components"]["schemas"] = serde_json::Value::Object(schemas);
}

fn descend(
    schemas: &mut serde_json::Map<String, serde_json::Value>,
    name: &str,
    resolved: &serde_json::Value,
) {
    let Some(values) = resolved.as_object() else {
        return;
    };
    let mut nested = Vec::new();
    if let Some(props) = schemas
        .get_mut(name)
        .and_then(|s| s.get_mut("properties"))
        .and_then(|p| p.as_object_mut())
    {
        for (key, value) in values {
            let Some(prop) = props.get_mut(key).and_then(|p| p.as_object_mut()) else {
                continue;
            };
            if value.is_null() {
                continue;
            }
            prop.insert("default".into(), value.clone());
            if let Some(target) = referenced(prop) {
                nested.push((target, value.clone()));
            }
        }
    }
    for (target, value) in nested {
        let all_optional = schemas
            .get(&target)
            .is_some_and(|s| s.get("properties").is_some() && s.get("required").is_none());
        if all_optional {
            descend(schemas, &target, &value);
        }
    }
}

/// The component a property refers to (`$ref`, or the non-null arm of a `oneOf`).
fn referenced(prop: &serde_json::Map<String, serde_json::Value>) -> Option<String> {
    let direct = prop.get("$ref").and_then(|r| r.as_str());
    let arm = prop
        .get("oneOf")
        .and_then(|o| o.as_array())
        .and_then(|arms| arms.iter().find_map(|a| a.get("$ref")?.as_str()));
    direct
        .or(arm)
        .and_then(|r| r.strip_prefix("#/components/schemas/"))
        .map(str::to_string)
}

#[cfg(test)]
mod tests {
    use super::super::error::CODES;
    use super::*;

    fn doc() -> serde_json::Value {
        serde_json::to_value(ApiDoc::openapi()).expect("the document as JSON")
    }

    #[test]
    fn the_problem_code_is_the_closed_list() {
        let d = doc();
        let listed: Vec<&str> = d["components"]["schemas"]["Problem"]["properties"]["code"]["enum"]
            .as_array()
            .expect("an enum")
            .iter()
            .map(|v| v.as_str().expect("a string"))
            .collect();
        assert_eq!(listed, CODES);
    }

    /// Every snake_case word a response description starts its list with is a listed code, and
    /// no description trails off ("…", "etc.") instead of listing them.
    #[test]
    fn response_descriptions_name_only_listed_codes() {
        let d = doc();
        for (path, item) in d["paths"].as_object().expect("paths") {
            for (method, op) in item.as_object().expect("operations") {
                let Some(responses) = op["responses"].as_object() else {
                    continue;
                };
                for (status, r) in responses {
                    let text = r["description"].as_str().unwrap_or_default();
                    let at = format!("{method} {path} {status}: {text}");
                    assert!(!text.contains('…') && !text.contains("etc."), "{at}");
                    if !status.starts_with('4') && !status.starts_with('5') {
                        continue;
                    }
                    let words = text
                        .split(|c: char| !(c.is_ascii_lowercase() || c == '_'))
                        .filter(|w| w.contains('_') && !w.starts_with('_'));
                    for w in words {
                        let known = CODES.contains(&w)
                            || ["max_body_bytes", "access_token", "reorder_window"].contains(&w);
                        assert!(known, "{at}: {w:?} is not a listed code");
                    }
                }
            }
        }
    }

    #[test]
    fn a_failed_session_lists_every_damage_code() {
        let d = doc();
        let text = d["components"]["schemas"]["FailedSessionDto"]["properties"]["codes"]
            ["description"]
            .as_str()
            .expect("documented");
        for c in crate::sessions::damage::Damage::CODES {
            assert!(text.contains(&format!("`{c}`")), "{c}");
        }
    }
}
