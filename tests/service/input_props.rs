//! Property tests of the edge: hostile JSON for session settings and step batches, made by
//! mutating valid documents (any leaf replaced by a wrong type, an extreme or non-finite
//! number, a huge string, deep nesting; keys dropped or invented). Whatever arrives, the
//! JSON → domain conversion never panics and either converts or refuses with one of the
//! API's stable codes; a converted batch applied to a session either is refused whole (state
//! unchanged) or leaves a finite state.

use std::sync::Arc;

use proptest::prelude::*;
use serde_json::{json, Value};
use slamd::http::dto::{SessionSpecDto, StepsRequest};
use slamd::http::extract::parse_json;
use slamd::http::ApiError;
use slamd::sessions::{Limits, Registry};

/// Every code a refused session spec or batch may carry.
const CODES: &[&str] = &[
    "invalid_json",
    "invalid_body",
    "non_finite_number",
    "invalid_config",
    "invalid_covariance",
    "wrong_control",
    "negative_dt",
    "value_out_of_range",
    "steering_out_of_range",
    "negative_range",
    "missing_landmark",
    "invalid_landmark_name",
    "missing_signature",
    "too_many_landmarks",
    "too_many_steps",
    "too_many_sightings",
    "seq_out_of_order",
    "seq_gap_too_large",
    "non_finite_state",
    "memory_budget_exceeded",
    "empty_batch",
];

fn known(e: &ApiError) -> Result<(), TestCaseError> {
    prop_assert!(
        CODES.contains(&e.code),
        "unexpected code {} ({})",
        e.code,
        e.detail
    );
    prop_assert!(e.status.is_client_error(), "{} for {}", e.status, e.code);
    Ok(())
}

/// Values that stand in for a leaf. Markers are replaced by raw tokens serde_json cannot hold.
fn hostile() -> impl Strategy<Value = Value> {
    prop_oneof![
        Just(json!(0)),
        Just(json!(-0.0)),
        Just(json!(-1)),
        Just(json!(1e308)),
        Just(json!(-1e308)),
        Just(json!(5e-324)),
        Just(json!(1e9)),
        Just(json!(18446744073709551615u64)),
        Just(json!(i64::MIN)),
        (-10.0..10.0f64).prop_map(|v| json!(v)),
        (0u64..5000).prop_map(|v| json!(v)),
        Just(json!(null)),
        Just(json!(true)),
        Just(json!("")),
        Just(json!("robot")),
        Just(json!("L1,L2")),
        Just(json!("x".repeat(5000))),
        Just(json!("\u{0}\u{7f}\u{202e}")),
        Just(json!("odometry")),
        Just(json!("ackermann")),
        Just(json!("jcbb")),
        Just(json!("nearest")),
        Just(json!("joint")),
        Just(json!("state")),
        Just(json!([])),
        Just(json!([[1, 0], [0]])),
        Just(json!([[1e308, 0, 0], [0, 1e308, 0], [0, 0, 1e308]])),
        Just(json!([[-1, 0, 0], [0, 1, 0], [0, 0, 1]])),
        Just(json!({})),
        Just(json!({"unknown": 1})),
        Just(json!("__NAN__")),
        Just(json!("__INF__")),
        Just(json!("__OVERFLOW__")),
        Just(json!("__DEEP__")),
    ]
}

/// Paths to every node of `v` (objects and arrays included, the root excluded).
fn paths(v: &Value, at: &mut Vec<Vec<String>>, here: &mut Vec<String>) {
    match v {
        Value::Object(m) => {
            for (k, c) in m {
                here.push(k.clone());
                at.push(here.clone());
                paths(c, at, here);
                here.pop();
            }
        }
        Value::Array(a) => {
            for (i, c) in a.iter().enumerate() {
                here.push(i.to_string());
                at.push(here.clone());
                paths(c, at, here);
                here.pop();
            }
        }
        _ => {}
    }
}

fn node<'a>(v: &'a mut Value, path: &[String]) -> Option<&'a mut Value> {
    path.iter().try_fold(v, |v, k| match v {
        Value::Object(m) => m.get_mut(k),
        Value::Array(a) => a.get_mut(k.parse::<usize>().ok()?),
        _ => None,
    })
}

/// A mutation: replace the node at (index mod paths) by a value, drop it, or add a key.
#[derive(Debug, Clone)]
enum Edit {
    Set(usize, Value),
    Drop(usize),
    Invent(usize, Value),
}

fn edits() -> impl Strategy<Value = Vec<Edit>> {
    proptest::collection::vec(
        prop_oneof![
            6 => (any::<usize>(), hostile()).prop_map(|(i, v)| Edit::Set(i, v)),
            1 => any::<usize>().prop_map(Edit::Drop),
            1 => (any::<usize>(), hostile()).prop_map(|(i, v)| Edit::Invent(i, v)),
        ],
        0..5,
    )
}

/// The document with the edits applied, as the bytes a client would send.
fn mutate(mut doc: Value, edits: &[Edit]) -> Vec<u8> {
    for e in edits {
        let mut all = Vec::new();
        paths(&doc, &mut all, &mut Vec::new());
        if all.is_empty() {
            break;
        }
        match e {
            Edit::Set(i, v) => {
                if let Some(n) = node(&mut doc, &all[i % all.len()]) {
                    *n = v.clone();
                }
            }
            Edit::Drop(i) => {
                let p = &all[i % all.len()];
                let (last, parent) = p.split_last().expect("non-empty path");
                match node(&mut doc, parent) {
                    Some(Value::Object(m)) => {
                        m.remove(last);
                    }
                    Some(Value::Array(a)) => {
                        let k: usize = last.parse().expect("index");
                        if k < a.len() {
                            a.remove(k);
                        }
                    }
                    _ => {}
                }
            }
            Edit::Invent(i, v) => {
                if let Some(Value::Object(m)) = node(&mut doc, &all[i % all.len()]) {
                    m.insert("surprise".into(), v.clone());
                }
            }
        }
    }
    let deep = format!("{}1{}", "[".repeat(200), "]".repeat(200));
    serde_json::to_string(&doc)
        .expect("serialise")
        .replace("\"__NAN__\"", "NaN")
        .replace("\"__INF__\"", "-Infinity")
        .replace("\"__OVERFLOW__\"", "1e999")
        .replace("\"__DEEP__\"", &deep)
        .into_bytes()
}

/// Valid settings: every field written out for each motion model and association mode.
fn base_configs() -> Vec<Value> {
    let full = SessionSpecDto::resolved(
        &SessionSpecDto::default()
            .to_spec()
            .expect("the defaults are valid"),
    );
    let full = serde_json::to_value(full).expect("serialise");
    let mut out = vec![json!({}), full.clone()];
    for (model, mode) in [
        ("odometry", "nearest"),
        ("ackermann", "jcbb"),
        ("velocity", "known"),
    ] {
        let mut c = full.clone();
        c["motion"]["model"] = json!(model);
        c["association"]["mode"] = json!(mode);
        if model == "ackermann" {
            c["motion"]["wheelbase"] = json!(2.5);
        }
        out.push(c);
    }
    out
}

fn config_doc() -> impl Strategy<Value = Vec<u8>> {
    (proptest::sample::select(base_configs()), edits()).prop_map(|(d, e)| mutate(d, &e))
}

/// A valid batch for `model`: three steps, sightings of named landmarks.
fn base_batch(model: &str) -> Value {
    let control = match model {
        "odometry" => json!({"rot1": 0.1, "trans": 0.5, "rot2": -0.05, "dt": 0.5}),
        "ackermann" => json!({"speed": 1.0, "steer": 0.1, "dt": 0.5}),
        _ => json!({"v": 1.0, "w": 0.1, "dt": 0.5}),
    };
    let step = |seq: u64| {
        json!({"seq": seq, "stamp": seq as f64 * 0.5, "control": control,
               "observations": [{"range": 4.0, "bearing": 0.3, "landmark": "tree-1"},
                                {"range": 6.0, "bearing": -1.1, "landmark": "tree-2", "signature": 1.0}]})
    };
    json!({"steps": [step(1), step(2), step(3)]})
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(400))]

    #[test]
    fn hostile_session_settings_convert_or_are_refused_with_a_code(body in config_doc()) {
        match parse_json::<SessionSpecDto>(&body) {
            Err(e) => known(&e)?,
            Ok(cfg) => match cfg.to_spec() {
                Err(e) => known(&e)?,
                Ok(spec) => {
                    if let Err(e) = spec.validate(Limits::default().max_landmarks_cap) {
                        known(&ApiError::from(slamd::sessions::SessionError::from(e)))?;
                    }
                }
            },
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(500))]

    #[test]
    fn hostile_batches_are_refused_whole_or_leave_a_finite_state(
        model in proptest::sample::select(vec!["velocity", "odometry", "ackermann"]),
        mode in proptest::sample::select(vec!["known", "nearest", "jcbb"]),
        edits in edits(),
    ) {
        let body = mutate(base_batch(model), &edits);
        let mut cfg = json!({"motion": {"model": model}, "association": {"mode": mode}});
        if model == "ackermann" {
            cfg["motion"]["wheelbase"] = json!(2.5);
        }
        let cfg: SessionSpecDto = serde_json::from_value(cfg).expect("valid settings");
        let spec = cfg.to_spec().expect("valid spec");
        let rt = tokio::runtime::Builder::new_current_thread().build().expect("runtime");
        let registry = Arc::new(Registry::new(Limits { max_steps_per_batch: 10, max_sightings_per_step: 10, ..Limits::default() }));
        let session = rt.block_on(registry.create(spec)).expect("session");
        let req = match parse_json::<StepsRequest>(&body) {
            Err(e) => return known(&e),
            Ok(r) => r,
        };
        let motion = session.spec().robot.motion;
        let steps = match req.steps.iter().enumerate().map(|(i, s)| s.to_domain(&slamd::sessions::Fleet::default(), 0, &motion, i)).collect::<Result<Vec<_>, _>>() {
            Err(e) => return known(&e),
            Ok(s) => s,
        };
        let before = session.snapshot();
        match session.apply_blocking(&steps) {
            Err(e) => {
                known(&ApiError::from(e))?;
                prop_assert_eq!(session.snapshot().version, before.version, "a refused batch changed the state");
            }
            Ok(_) => {
                let finite = session.with_filter(|f| {
                    f.state().mean().iter().all(|v| v.is_finite())
                        && f.state().to_matrix().iter().all(|v| v.is_finite())
                }).expect("filter");
                prop_assert!(finite, "a non-finite state after {}", String::from_utf8_lossy(&body));
                let pose = session.snapshot().pose;
                prop_assert!(pose.x.is_finite() && pose.y.is_finite() && pose.theta.is_finite());
            }
        }
    }
}
