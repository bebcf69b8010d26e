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
