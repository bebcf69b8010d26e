//! The committed contract must be what the code generates.

#[test]
fn committed_openapi_matches_the_code() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/api/openapi.yaml");
    let generated = slamd::http::openapi::yaml();
    if std::env::var_os("SLAMD_UPDATE_OPENAPI").is_some() {
        std::fs::write(path, &generated).expect("write api/openapi.yaml");
        return;
    }
    let committed = std::fs::read_to_string(path).unwrap_or_default();
    assert!(
        committed == generated,
        "api/openapi.yaml is out of date with the code. Regenerate it with\n\
         \n    cargo run -- openapi > api/openapi.yaml\n\
         \n(or SLAMD_UPDATE_OPENAPI=1 cargo test --test service openapi::) and commit the result."
    );
}

#[test]
fn contract_paths_are_present() {
    let doc = slamd::http::openapi::yaml();
    for p in [
        "/v1/sessions:",
        "/v1/sessions/{id}:",
        "/v1/sessions/{id}/steps:",
        "/v1/sessions/{id}/controls:",
        "/v1/sessions/{id}/observations:",
        "/v1/sessions/{id}/pose:",
        "/v1/sessions/{id}/map:",
        "/v1/sessions/{id}/covariance:",
        "/v1/sessions/{id}/state:",
        "/v1/sessions/{id}/trajectory:",
        "/v1/sessions/{id}/stats:",
        "/v1/sessions/{id}/events:",
        "/healthz:",
        "/metrics:",
    ] {
        assert!(doc.contains(&format!("  {p}\n")), "missing path {p}");
    }
}

#[test]
fn only_ids_and_robot_names_are_path_parameters() {
    // Query structs derive `IntoParams`, which places them in the path unless told otherwise.
    let doc = slamd::http::openapi::yaml();
    let lines: Vec<&str> = doc.lines().collect();
    let mut query = Vec::new();
    for w in lines.windows(2) {
        let (Some(name), Some(place)) = (
            w[0].trim().strip_prefix("- name: "),
            w[1].trim().strip_prefix("in: "),
        ) else {
            continue;
        };
        match place {
            "path" => assert!(
                ["id", "robot"].contains(&name),
                "{name} is documented as a path parameter"
            ),
            "query" => query.push(name),
            _ => {}
        }
    }
    for q in ["of", "format", "max", "since", "limit", "smoothed"] {
        assert!(query.contains(&q), "{q} is not documented in the query");
    }
}

/// The contract states each session setting's default as a `default` keyword (issue #18:
/// the prose once said 50 where sessions reported 10). Every keyword must be what a session
/// created with an empty body reports in its `config`, and a description that names a
/// default in words must name the same number.
#[tokio::test]
async fn every_stated_default_is_what_a_new_session_reports() {
    use serde_json::Value;
    let server = crate::support::Server::start(slamd::server::ServerConfig::default()).await;
    let base = server.client.base_url().to_string();
    let created: Value = reqwest::Client::new()
        .post(format!("{base}/v1/sessions"))
        .body("{}")
        .send()
        .await
        .expect("create")
        .json()
        .await
        .expect("json");
    let config = &created["config"];
    let doc = serde_json::to_value(slamd::http::openapi::document()).unwrap();
    let schemas = &doc["components"]["schemas"];

    fn walk(schemas: &Value, name: &str, reported: &Value, path: &str, checked: &mut Vec<String>) {
        let Some(props) = schemas[name]["properties"].as_object() else {
            return;
        };
        for (key, prop) in props {
            let here = format!("{path}.{key}");
            if let Some(default) = prop.get("default") {
                assert_eq!(
                    Some(default),
                    reported.get(key),
                    "{here}: the contract's default is not what a new session reports"
                );
                checked.push(here.clone());
            }
            let description = prop["description"].as_str().unwrap_or_default();
            if let (Some(stated), Some(default)) =
                (stated_default(description), prop.get("default"))
            {
                assert_eq!(
                    Some(stated),
                    default.as_f64(),
                    "{here}: the description says default {stated}, the keyword {default}"
                );
            }
            let target = prop["$ref"].as_str().or_else(|| {
                prop["oneOf"]
                    .as_array()?
                    .iter()
                    .find_map(|a| a["$ref"].as_str())
            });
            if let (Some(target), Some(value)) = (target, reported.get(key)) {
                let target = target.trim_start_matches("#/components/schemas/");
                if schemas[target].get("required").is_none() {
                    walk(schemas, target, value, &here, checked);
                }
            }
        }
    }
    /// The number in "default 10" / "default −4" of a description, if it names a plain one
    /// ("default 2π" is not).
    fn stated_default(description: &str) -> Option<f64> {
        let rest = description.split("default ").nth(1)?;
        let word: String = rest
            .chars()
            .take_while(|c| c.is_ascii_digit() || matches!(c, '.' | '-' | '−'))
            .collect();
        let next = rest[word.len()..].chars().next();
        if !matches!(next, None | Some(' ' | ',' | ';' | ')' | '\n')) {
            return None;
        }
        word.trim_end_matches('.').replace('−', "-").parse().ok()
    }

    let mut checked = Vec::new();
    walk(schemas, "SessionConfig", config, "config", &mut checked);
    for expected in [
        "config.landmarks.provisional_timeout",
        "config.landmarks.confirm_after",
        "config.sensor.range_std",
        "config.association.match_gate",
        "config.motion.alphas",
        "config.update",
    ] {
        assert!(
            checked.contains(&expected.to_string()),
            "no default stated for {expected}: {checked:?}"
        );
    }
    assert!(
        checked.len() >= 20,
        "only {} defaults stated: {checked:?}",
        checked.len()
    );
    server.stop().await;
}
