//! Refusals through the API: every error code of the contract, a bad step, invalid session
//! and smoother settings, and the framework's own errors, each a problem+json that leaves the
//! session unchanged.

use super::api::*;
use reqwest::{header, Method, StatusCode};
use serde_json::json;
use slamd::client::ClientError;
use slamd::http::dto::*;
use slamd::server::ServerConfig;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bad_last_step_changes_nothing() {
    let s = default_server().await;
    let c = &s.client;
    let id = c.create_session(&wire_config()).await.unwrap().id;
    let run = scenario(20, 5);
    post_run(c, &id, &run[..10], 10).await;
    let before = observable(c, &id).await;
    let mut steps = to_wire(&run[10..], 11);
    steps.last_mut().unwrap().observations.push(ObservationDto {
        range: -1.0,
        bearing: 0.0,
        landmark: Some("L1".into()),
        signature: None,
        robot: None,
    });
    let e = c.post_steps(&id, &steps).await.unwrap_err();
    assert_eq!(code(&e), ("negative_range", 422));
    let ClientError::Api { problem, .. } = &e else {
        panic!("api error")
    };
    assert_eq!(problem.step, Some(9));
    assert_eq!(observable(c, &id).await, before);
}

/// Every error code of the contract, each leaving the session unchanged.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_error_code_leaves_the_session_unchanged() {
    let s = small_server().await;
    let c = &s.client;
    let cfg = SessionSpecDto {
        landmarks: Some(LandmarkPolicyDto {
            max_landmarks: Some(3),
            ..Default::default()
        }),
        ..wire_config()
    };
    let id = c.create_session(&cfg).await.unwrap().id;
    // Seed 0: exactly three landmarks in range of the first steps, none near the 6 m edge.
    let run = scenario(6, 0);
    post_run(c, &id, &run[..3], 3).await;
    let before = observable(c, &id).await;
    let steps = format!("/v1/sessions/{id}/steps");
    let obs = |r: f64, lm: Option<&str>| json!({"range": r, "bearing": 0.1, "landmark": lm});
    let cases: Vec<(&str, String, &str, u16)> = vec![
        (
            "malformed",
            r#"{"steps": [ {"control": "#.into(),
            "invalid_json",
            400,
        ),
        (
            "overflow",
            r#"{"steps":[{"control":{"v":1e999,"w":0,"dt":0.1}}]}"#.into(),
            "non_finite_number",
            422,
        ),
        (
            "nan token",
            r#"{"steps":[{"control":{"v":NaN,"w":0,"dt":0.1}}]}"#.into(),
            "non_finite_number",
            422,
        ),
        (
            "wrong type",
            r#"{"steps":[{"seq":"one"}]}"#.into(),
            "invalid_body",
            422,
        ),
        (
            "unknown field",
            r#"{"steps":[{"sightings":[]}]}"#.into(),
            "invalid_body",
            422,
        ),
        (
            "negative range",
            json!({"steps":[{"observations":[obs(-2.0, Some("L0"))]}]}).to_string(),
            "negative_range",
            422,
        ),
        (
            "zero range",
            json!({"steps":[{"observations":[obs(0.0, Some("L0"))]}]}).to_string(),
            "negative_range",
            422,
        ),
        (
            "negative dt",
            json!({"steps":[{"control":{"v":1,"w":0,"dt":-0.1}}]}).to_string(),
            "negative_dt",
            422,
        ),
        (
            "wrong control",
            json!({"steps":[{"control":{"speed":1,"steer":0,"dt":0.1}}]}).to_string(),
            "wrong_control",
            422,
        ),
        (
            "missing dt",
            json!({"steps":[{"control":{"v":1,"w":0}}]}).to_string(),
            "wrong_control",
            422,
        ),
        (
            "missing landmark",
            json!({"steps":[{"observations":[obs(2.0, None)]}]}).to_string(),
            "missing_landmark",
            422,
        ),
        (
            "empty name",
            json!({"steps":[{"observations":[obs(2.0, Some(""))]}]}).to_string(),
            "invalid_landmark_name",
            422,
        ),
        (
            "too many landmarks across the batch",
            json!({"steps":[{"observations":[obs(2.0, Some("new1")), obs(3.0, Some("new2"))]},
                            {"observations":[obs(2.0, Some("new3"))]}]})
            .to_string(),
            "too_many_landmarks",
            422,
        ),
        (
            "too many steps",
            json!({"steps": vec![json!({}); 11]}).to_string(),
            "too_many_steps",
            422,
        ),
        (
            "too many sightings",
            json!({"steps":[{"observations": vec![obs(2.0, Some("L0")); 6]}]}).to_string(),
            "too_many_sightings",
            422,
        ),
        (
            "body too large",
            json!({"steps":[{"observations":[obs(2.0, Some(&"x".repeat(70_000)))]}]}).to_string(),
            "body_too_large",
            413,
        ),
    ];
    for (what, body, want, status) in cases {
        let (st, ct, problem) = raw(c, Method::POST, &steps, &body).await;
        let p = problem.unwrap_or_else(|| panic!("{what}: no problem body"));
        assert_eq!(
            (p.code.as_str(), st.as_u16()),
            (want, status),
            "{what}: {}",
            p.detail
        );
        assert_eq!(p.status, status);
        assert!(ct.starts_with("application/problem+json"), "{what}: {ct}");
        assert_eq!(p.kind, format!("urn:slamd:problem:{want}"));
        assert_eq!(
            observable(c, &id).await,
            before,
            "{what} changed the session"
        );
    }
    // Reads: unknown landmark, state too large, bad query, unknown session.
    let e = c.get_covariance(&id, &["robot", "nope"]).await.unwrap_err();
    assert_eq!(code(&e), ("unknown_landmark", 404));
    assert_eq!(
        code(&c.get_state(&id, Some(3)).await.unwrap_err()),
        ("state_too_large", 422)
    );
    let (st, _, p) = raw(
        c,
        Method::GET,
        &format!("/v1/sessions/{id}/covariance?of=robot,,L0"),
        "",
    )
    .await;
    assert_eq!(
        (st.as_u16(), p.unwrap().code.as_str()),
        (400, "invalid_query")
    );
    let (st, _, p) = raw(
        c,
        Method::GET,
        &format!("/v1/sessions/{id}/trajectory?limit=x"),
        "",
    )
    .await;
    assert_eq!(
        (st.as_u16(), p.unwrap().code.as_str()),
        (400, "invalid_query")
    );
    for bad in ["not-a-uuid", "00000000-0000-0000-0000-000000000000"] {
        assert_eq!(
            code(&c.get_pose(bad).await.unwrap_err()),
            ("session_not_found", 404)
        );
        let (st, _, p) = raw(
            c,
            Method::POST,
            &format!("/v1/sessions/{bad}/steps"),
            r#"{"steps":[]}"#,
        )
        .await;
        assert_eq!(
            (st.as_u16(), p.unwrap().code.as_str()),
            (404, "session_not_found")
        );
    }
    assert_eq!(observable(c, &id).await, before);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn invalid_session_configs_are_refused() {
    let s = small_server().await;
    let c = &s.client;
    let cases = [
        (
            json!({"initial_covariance": [[1, 0], [0, 1]]}),
            "invalid_covariance",
        ),
        (
            json!({"initial_covariance": [[1, 0.5, 0], [0, 1, 0], [0, 0, 1]]}),
            "invalid_covariance",
        ),
        (
            json!({"initial_covariance": [[1, 0, 0], [0, -1, 0], [0, 0, 1]]}),
            "invalid_covariance",
        ),
        (
            json!({"motion": {"pose_noise": [[1, 2, 0], [2, 1, 0], [0, 0, 1]]}}),
            "invalid_covariance",
        ),
        (json!({"sensor": {"range_std": -1}}), "invalid_config"),
        (json!({"sensor": {"bearing_std": 0}}), "invalid_config"),
        (json!({"sensor": {"fov": 7}}), "invalid_config"),
        (
            json!({"association": {"outlier_gate": 1.5}}),
            "invalid_config",
        ),
        (json!({"association": {"match_gate": 0}}), "invalid_config"),
        (json!({"motion": {"alphas": [0.1, 0.1]}}), "invalid_config"),
        (json!({"motion": {"model": "ackermann"}}), "invalid_config"),
        (
            json!({"motion": {"model": "ackermann", "wheelbase": -2}}),
            "invalid_config",
        ),
        (
            json!({"landmarks": {"max_landmarks": 1_000_000}}),
            "invalid_config",
        ),
        (json!({"landmarks": {"confirm_after": 0}}), "invalid_config"),
        (
            json!({"max_landmarks": 3, "landmarks": {"max_landmarks": 4}}),
            "invalid_config",
        ),
        (
            json!({"sensor": {"signature": {"mode": "state"}}}),
            "invalid_config",
        ),
        (json!({"gate_consensus": {}}), "invalid_config"),
        (
            json!({"update": "joint", "gate_consensus": {"landmarks": 1}}),
            "invalid_config",
        ),
        (
            json!({"update": "joint", "gate_consensus": {"window_s": 0}}),
            "invalid_config",
        ),
        (
            json!({"update": "joint", "gate_consensus": {"quorum": 3}}),
            "invalid_body",
        ),
        (json!({"motion": {"model": "unicycle"}}), "invalid_body"),
        (json!({"limitz": {}}), "invalid_body"),
    ];
    for (body, want) in cases {
        let (st, _, p) = raw(c, Method::POST, "/v1/sessions", &body.to_string()).await;
        let p = p.expect("problem");
        assert_eq!(
            (p.code.as_str(), st.as_u16()),
            (want, 422),
            "{body}: {}",
            p.detail
        );
    }
    assert_eq!(c.list_sessions().await.unwrap().count, 0);
    // `limits` is accepted as an alias of `landmarks`; ackermann with its geometry works.
    let ok = json!({"limits": {"max_landmarks": 5}, "motion": {"model": "ackermann", "wheelbase": 2.83, "encoder_offset": 0.5}});
    let (st, _, _) = raw(c, Method::POST, "/v1/sessions", &ok.to_string()).await;
    assert_eq!(st, StatusCode::CREATED);
    let ok = json!({"update": "joint", "gate_consensus": {}});
    let (st, _, _) = raw(c, Method::POST, "/v1/sessions", &ok.to_string()).await;
    assert_eq!(st, StatusCode::CREATED);
    c.create_session(&SessionSpecDto::default()).await.unwrap();
    let e = c
        .create_session(&SessionSpecDto::default())
        .await
        .unwrap_err();
    assert_eq!(code(&e), ("too_many_sessions", 429));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn invalid_smoother_settings_are_refused() {
    let s = default_server().await;
    let c = &s.client;
    // Each case: the settings, the code, and what the detail must name (serde names a
    // missing or unknown field, but a value of the wrong type only by its line and column).
    let cases = [
        (json!({"lag_s": 0}), "invalid_config", Some("lag_s")),
        (json!({"lag_s": -5}), "invalid_config", Some("lag_s")),
        (json!({"lag_s": -0.0}), "invalid_config", Some("lag_s")),
        (
            json!({"lag_s": 10, "keyframe_every_s": 0}),
            "invalid_config",
            Some("keyframe_every_s"),
        ),
        (
            json!({"lag_s": 10, "keyframe_every_s": -1}),
            "invalid_config",
            Some("keyframe_every_s"),
        ),
        // More than 256 keyframes: ceil(lag_s / keyframe_every_s) > 256.
        (json!({"lag_s": 257}), "invalid_config", Some("256")),
        (json!({"lag_s": 256.5}), "invalid_config", Some("256")),
        (
            json!({"lag_s": 30, "keyframe_every_s": 0.1}),
            "invalid_config",
            Some("keyframe_every_s"),
        ),
        // lag_s / keyframe_every_s overflows to infinity.
        (
            json!({"lag_s": 1e300, "keyframe_every_s": 1e-300}),
            "invalid_config",
            Some("256"),
        ),
        // JSON has no NaN or infinity; nulls, strings and missing or unknown fields do not
        // parse as settings.
        (json!({"lag_s": null}), "invalid_body", None),
        (json!({"lag_s": "30"}), "invalid_body", None),
        (
            json!({"keyframe_every_s": 1}),
            "invalid_body",
            Some("lag_s"),
        ),
        (
            json!({"lag_s": 30, "keyframes": 30}),
            "invalid_body",
            Some("keyframes"),
        ),
    ];
    for (smoother, want, names) in cases {
        let body = json!({ "smoother": smoother }).to_string();
        let (st, ct, p) = raw(c, Method::POST, "/v1/sessions", &body).await;
        let p = p.expect("problem");
        assert_eq!(
            (p.code.as_str(), st.as_u16()),
            (want, 422),
            "{body}: {}",
            p.detail
        );
        assert!(ct.starts_with("application/problem+json"), "{body}: {ct}");
        if let Some(name) = names {
            assert!(p.detail.contains(name), "{body}: {}", p.detail);
        }
        if want == "invalid_config" {
            assert!(p.detail.starts_with("smoother: "), "{body}: {}", p.detail);
        }
    }
    // What a client's NaN or infinity would have to be written as: refused before the
    // settings are read.
    for lag in ["1e400", "-1e400", "NaN", "Infinity", "-Infinity"] {
        let body = format!(r#"{{"smoother": {{"lag_s": {lag}}}}}"#);
        let (st, _, p) = raw(c, Method::POST, "/v1/sessions", &body).await;
        let p = p.expect("problem");
        assert_eq!(
            (p.code.as_str(), st.as_u16()),
            ("non_finite_number", 422),
            "{body}: {}",
            p.detail
        );
    }
    assert_eq!(
        c.list_sessions().await.unwrap().count,
        0,
        "nothing was created"
    );
    // The edges that are accepted: 256 keyframes exactly, and a spacing above the lag, which
    // keeps one keyframe (the resolved lag is the count × the spacing).
    for (smoother, lag, every) in [
        (json!({"lag_s": 256}), 256.0, 1.0),
        (json!({"lag_s": 0.5, "keyframe_every_s": 2}), 2.0, 2.0),
        (json!({"lag_s": 10, "keyframe_every_s": 3}), 12.0, 3.0),
    ] {
        let cfg: SessionSpecDto = serde_json::from_value(json!({ "smoother": smoother })).unwrap();
        let got = c
            .create_session(&cfg)
            .await
            .expect("accepted")
            .config
            .smoother;
        assert_eq!(
            got,
            Some(SmootherConfigDto {
                lag_s: lag,
                keyframe_every_s: Some(every),
            }),
            "{cfg:?}"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn framework_errors_are_problem_json() {
    let s = small_server().await;
    let c = &s.client;
    let (st, ct, p) = raw(c, Method::GET, "/nope", "").await;
    assert_eq!((st.as_u16(), p.unwrap().code.as_str()), (404, "not_found"));
    assert!(ct.starts_with("application/problem+json"));
    let (st, ct, p) = raw(c, Method::PUT, "/v1/sessions", "{}").await;
    assert_eq!(
        (st.as_u16(), p.unwrap().code.as_str()),
        (405, "method_not_allowed")
    );
    assert!(ct.starts_with("application/problem+json"));
    // The content type is not checked (curl -d sends form-urlencoded): JSON is JSON.
    let res = c
        .request(Method::POST, "/v1/sessions")
        .header(header::CONTENT_TYPE, "application/x-www-form-urlencoded")
        .body("{}")
        .send()
        .await
        .unwrap();
    assert_eq!(res.status().as_u16(), 201);
    let (st, _, p) = raw(c, Method::POST, "/v1/sessions", "{nope").await;
    assert_eq!(
        (st.as_u16(), p.unwrap().code.as_str()),
        (400, "invalid_json")
    );
    // Oversized bodies: with a Content-Length, and streamed without one.
    let big = vec![b' '; 100 * 1024];
    let res = c
        .request(Method::POST, "/v1/sessions")
        .body(big.clone())
        .send()
        .await
        .unwrap();
    assert_eq!(res.status().as_u16(), 413);
    assert!(res.headers()[header::CONTENT_TYPE]
        .to_str()
        .unwrap()
        .starts_with("application/problem+json"));
    // The body was refused unread: the connection must not be pooled for the next request.
    assert_eq!(res.headers()[header::CONNECTION], "close");
    // Streamed (chunked) bodies hit the limit inside the JSON extractor. Over a socket the
    // server may answer before the client has finished sending, so drive the router directly.
    let app = slamd::http::router(
        ServerConfig {
            max_body_bytes: 64 * 1024,
            ..ServerConfig::default()
        }
        .app_state(),
    );
    let chunks: Vec<Result<Vec<u8>, std::io::Error>> =
        big.chunks(8192).map(|b| Ok(b.to_vec())).collect();
    let req = axum::http::Request::post("/v1/sessions")
        .header(header::CONTENT_TYPE, "application/json")
        .body(axum::body::Body::from_stream(futures_util::stream::iter(
            chunks,
        )))
        .unwrap();
    let res = tower::ServiceExt::oneshot(app, req).await.unwrap();
    assert_eq!(res.status().as_u16(), 413);
    assert_eq!(res.headers()[header::CONNECTION], "close");
    let body = axum::body::to_bytes(res.into_body(), 1 << 20)
        .await
        .unwrap();
    let p: Problem = serde_json::from_slice(&body).unwrap();
    assert_eq!(p.code, "body_too_large");
}
