//! The real server on 127.0.0.1:0, driven through the typed client.

use crate::support;

use std::f64::consts::TAU;
use std::time::Duration;

use futures_util::StreamExt;
use nalgebra::Matrix3;
use reqwest::{header, Method, StatusCode};
use slamd::client::{Cached, ClientError, SlamClient};
use slamd::http::dto::*;
use slamd::server::{serve, ServerConfig};
use slamd::sessions::Limits;
use slamd::slam::*;
use support::{diag, test_motion, test_sensor, TestRng};
use tokio::net::TcpListener;
use tokio::sync::oneshot;
use tokio::task::JoinHandle;

pub(super) struct TestServer {
    pub(super) client: SlamClient,
    stop: Option<oneshot::Sender<()>>,
    handle: JoinHandle<std::io::Result<()>>,
}

async fn start(config: ServerConfig) -> TestServer {
    let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
    let addr = listener.local_addr().expect("addr");
    let (tx, rx) = oneshot::channel::<()>();
    let handle = tokio::spawn(serve(listener, config, async {
        let _ = rx.await;
    }));
    TestServer {
        client: SlamClient::new(format!("http://{addr}")),
        stop: Some(tx),
        handle,
    }
}

pub(super) async fn default_server() -> TestServer {
    start(ServerConfig::default()).await
}

/// Limits small enough to hit in a test.
pub(super) async fn small_server() -> TestServer {
    start(ServerConfig {
        max_body_bytes: 64 * 1024,
        limits: Limits {
            max_sessions: 3,
            max_steps_per_batch: 10,
            max_sightings_per_step: 5,
            ..Limits::default()
        },
        ..ServerConfig::default()
    })
    .await
}

/// A robot circling (radius 5) inside a ring of 12 named landmarks, sensed within 6 m.
pub(super) fn scenario(steps: usize, seed: u64) -> Vec<(Control, Vec<Observation>)> {
    let mut rng = TestRng::seeded(seed);
    let phase = seed as f64 * 0.1;
    let lms: Vec<(f64, f64)> = (0..12)
        .map(|k| {
            let a = k as f64 * TAU / 12.0 + phase;
            let r = 8.0 + 0.5 * rng.next();
            (r * a.cos(), 5.0 + r * a.sin())
        })
        .collect();
    let mut truth = Pose2::default();
    let mut out = Vec::new();
    for _ in 0..steps {
        let (v, w, dt) = (1.0, 0.2, 0.1);
        truth = MotionModel::Velocity
            .step(&truth, &Control::Velocity { v, w, dt })
            .expect("valid")
            .pose;
        let u = Control::Velocity {
            v: v + 0.05 * rng.next(),
            w: w + 0.01 * rng.next(),
            dt,
        };
        let mut obs = Vec::new();
        for (k, (mx, my)) in lms.iter().enumerate() {
            let (dx, dy) = (mx - truth.x, my - truth.y);
            let r = dx.hypot(dy);
            if r < 6.0 {
                let b = wrap_angle(dy.atan2(dx) - truth.theta);
                obs.push(Observation::known(
                    r + 0.05 * rng.next(),
                    wrap_angle(b + 0.01 * rng.next()),
                    format!("L{k}"),
                ));
            }
        }
        out.push((u, obs));
    }
    out
}

/// The session settings used for the exactness tests, on the wire…
pub(super) fn wire_config() -> SessionSpecDto {
    SessionSpecDto {
        name: Some("exact".into()),
        initial_covariance: Some(diag(1e-4, 1e-4, 1e-5)),
        motion: Some(test_motion()),
        sensor: Some(test_sensor()),
        ..Default::default()
    }
}

/// …and the same settings written out for the library, with the documented defaults.
fn library_filter() -> EkfSlam {
    let robot = RobotModel {
        motion: MotionModel::Velocity,
        motion_noise: MotionNoise {
            alphas: [0.01, 0.001, 0.001, 0.01],
            pose_noise: Matrix3::from_diagonal(&nalgebra::Vector3::new(1e-3, 1e-3, 1e-4)),
        },
        sensor: SensorModel {
            range_std: 0.05,
            range_std_per_m: 0.0,
            bearing_std: 0.01,
            offset: Pose2::default(),
        },
        region: SensorRegion {
            max_range: 6.0,
            fov: TAU,
        },
        marker: nalgebra::Vector2::zeros(),
    };
    let cfg = FilterConfig {
        signature: SignatureMode::Ignore,
        update: UpdateOrder::Sequential,
        linearization: Linearization::Current,
        association: AssociationConfig {
            mode: AssociationMode::Known,
            outlier_gate: 0.9999,
            match_gate: 0.99,
            new_landmark_gate: 0.9999,
        },
        landmarks: LandmarkPolicy {
            confirm_after: 1,
            provisional_timeout: 50,
            provisional_max_misses: 2,
            prune: None,
            initiation: slamd::slam::Initiation::Provisional,
            max_landmarks: 2000,
        },
        smoother: None,
        calibration: None,
        local_area: None,
        gate_consensus: None,
    };
    let p0 = Matrix3::from_diagonal(&nalgebra::Vector3::new(1e-4, 1e-4, 1e-5));
    EkfSlam::new(cfg, &[(robot, Pose2::default(), p0)])
}

pub(super) fn to_wire(run: &[(Control, Vec<Observation>)], first_seq: u64) -> Vec<StepDto> {
    run.iter()
        .enumerate()
        .map(|(i, (u, obs))| {
            let Control::Velocity { v, w, dt } = *u else {
                unreachable!("velocity scenario")
            };
            StepDto {
                seq: Some(first_seq + i as u64),
                stamp: Some(0.1 * (first_seq + i as u64) as f64),
                control: Some(ControlDto {
                    v: Some(v),
                    w: Some(w),
                    dt: Some(dt),
                    ..Default::default()
                }),
                observations: obs.iter().cloned().map(ObservationDto::from).collect(),
            }
        })
        .collect()
}

fn run_library(run: &[(Control, Vec<Observation>)]) -> EkfSlam {
    let mut f = library_filter();
    for (u, obs) in run {
        f.step(0, Some(u), obs, &[]).expect("valid input");
    }
    f
}

/// Posts `run` in batches of `batch` steps, seq from 1.
pub(super) async fn post_run(
    c: &SlamClient,
    id: &str,
    run: &[(Control, Vec<Observation>)],
    batch: usize,
) {
    let steps = to_wire(run, 1);
    for chunk in steps.chunks(batch) {
        let r = c.post_steps(id, chunk).await.expect("batch accepted");
        assert!(r.steps.iter().all(|s| s.status == StepStatusDto::Applied));
    }
}

/// Asserts the server's pose, map and full state equal the library filter's, bit for bit.
async fn assert_matches_library(c: &SlamClient, id: &str, f: &EkfSlam) {
    let pose = c.get_pose(id).await.expect("pose");
    let p = f.robot_pose(0);
    assert_eq!((pose.x, pose.y, pose.theta), (p.x, p.y, p.theta));
    assert_eq!(pose.covariance, rows(&f.robot_covariance(0)));
    let map = c.get_map(id).await.expect("map");
    assert_eq!(map.landmarks.len(), f.landmarks().len());
    for (slot, (got, lm)) in map.landmarks.iter().zip(f.landmarks()).enumerate() {
        assert_eq!(got.id, lm.id);
        let m = f.landmark_position(slot);
        assert_eq!((got.x, got.y), (m.x, m.y), "landmark {}", lm.id);
        assert_eq!(got.covariance, rows(&f.landmark_covariance(slot)));
        assert_eq!(got.observations, lm.observations);
        assert_eq!(got.status, LandmarkStatusDto::Confirmed);
    }
    let st = c.get_state(id, None).await.expect("state");
    assert_eq!(st.mean, f.state().mean());
    assert_eq!(st.covariance, rows(&f.state().to_matrix()));
}

/// Pose, map and stats: what "unchanged" is checked against.
pub(super) async fn observable(
    c: &SlamClient,
    id: &str,
) -> (PoseResponse, MapResponse, StatsResponse, TrajectoryResponse) {
    (
        c.get_pose(id).await.expect("pose"),
        c.get_map(id).await.expect("map"),
        c.get_stats(id).await.expect("stats"),
        c.get_trajectory(id, None, None).await.expect("trajectory"),
    )
}

pub(super) fn code(e: &ClientError) -> (&str, u16) {
    (e.code().unwrap_or("<none>"), e.status().unwrap_or(0))
}

pub(super) async fn raw(
    c: &SlamClient,
    method: Method,
    path: &str,
    body: &str,
) -> (StatusCode, String, Option<Problem>) {
    let res = c
        .request(method, path)
        .header(header::CONTENT_TYPE, "application/json")
        .body(body.to_string())
        .send()
        .await
        .expect("send");
    let status = res.status();
    let ct = res
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_string();
    let text = res.text().await.expect("body");
    (status, ct, serde_json::from_str(&text).ok())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn session_lifecycle() {
    let s = default_server().await;
    let c = &s.client;
    assert_eq!(c.health().await.unwrap().status, "ok");
    let a = c.create_session(&wire_config()).await.unwrap();
    let b = c.create_session(&SessionSpecDto::default()).await.unwrap();
    assert_ne!(a.id, b.id);
    // Defaults are resolved and reported.
    let m = b.config.motion.as_ref().unwrap();
    assert_eq!(m.model, Some(MotionModelName::Velocity));
    assert_eq!(m.alphas.as_deref(), Some(&[0.01, 0.001, 0.001, 0.01][..]));
    let assoc = b.config.association.unwrap();
    assert_eq!(
        (assoc.mode, assoc.outlier_gate),
        (Some(AssociationModeDto::Known), Some(0.9999))
    );
    assert_eq!(b.config.landmarks.unwrap().confirm_after, Some(1));
    assert_eq!(b.config.sensor.unwrap().max_range, None);
    let list = c.list_sessions().await.unwrap();
    assert_eq!(list.count, 2);
    assert_eq!(list.sessions[0].id, a.id);
    assert_eq!(list.sessions[0].name.as_deref(), Some("exact"));
    let got = c.get_session(&a.id).await.unwrap();
    assert_eq!(got.config, a.config);
    // One node: no `node` to name (it is there with several nodes over PostgreSQL).
    assert_eq!((got.node, list.sessions[0].node.clone()), (None, None));
    c.delete_session(&a.id).await.unwrap();
    assert_eq!(
        code(&c.get_session(&a.id).await.unwrap_err()),
        ("session_not_found", 404)
    );
    assert_eq!(
        code(&c.delete_session(&a.id).await.unwrap_err()),
        ("session_not_found", 404)
    );
    assert_eq!(c.list_sessions().await.unwrap().count, 1);
    // Empty body: every default. Nearest mode defaults to tentative initiation, confirmed
    // after 5 sightings.
    let (st, _, _) = raw(c, Method::POST, "/v1/sessions", "").await;
    assert_eq!(st, StatusCode::CREATED);
    let n = c
        .create_session(&SessionSpecDto {
            association: Some(AssociationConfigDto {
                mode: Some(AssociationModeDto::Nearest),
                ..Default::default()
            }),
            ..Default::default()
        })
        .await
        .unwrap();
    let landmarks = n.config.landmarks.unwrap();
    assert_eq!(landmarks.confirm_after, Some(5));
    assert_eq!(landmarks.initiation, Some(InitiationDto::Tentative));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn batched_run_matches_the_library_exactly() {
    let s = default_server().await;
    let c = &s.client;
    let id = c.create_session(&wire_config()).await.unwrap().id;
    let run = scenario(300, 7);
    post_run(c, &id, &run, 23).await;
    let f = run_library(&run);
    assert!(
        f.landmarks().len() >= 8,
        "scenario should map most landmarks"
    );
    assert_matches_library(c, &id, &f).await;
    let stats = c.get_stats(&id).await.unwrap();
    assert_eq!(stats.steps_applied, 300);
    assert_eq!(stats.batches, 300u64.div_ceil(23));
    assert_eq!(stats.sightings.updated, f.stats().updates);
    assert_eq!(stats.sightings.created, f.stats().created);
    assert_eq!(stats.nis_count, f.stats().nis_count);
    assert!(stats.timings.apply_max_us > 0.0 && stats.timings.apply_mean_us > 0.0);
    assert_eq!(stats.memory.state_dim, f.state().dim());
    // Trajectory: initial pose plus one per step, paged with since/limit.
    let t = c.get_trajectory(&id, None, None).await.unwrap();
    assert_eq!(t.poses.len(), 301);
    assert_eq!(t.poses[300].x, f.robot_pose(0).x);
    let page = c.get_trajectory(&id, Some(295), Some(3)).await.unwrap();
    let idx: Vec<u64> = page.poses.iter().map(|p| p.index).collect();
    assert_eq!(idx, vec![296, 297, 298]);
    assert_eq!(page.poses[0].seq, Some(296));
    // A covariance block, with labels, equals the library's.
    let lm = f.landmarks()[2].id.to_string();
    let cov = c.get_covariance(&id, &["robot", &lm]).await.unwrap();
    assert_eq!(cov.of, vec!["robot".to_string(), lm.clone()]);
    assert_eq!(
        cov.labels,
        vec![
            "robot.x",
            "robot.y",
            "robot.theta",
            &format!("{lm}.x"),
            &format!("{lm}.y")
        ]
    );
    let o = f.layout().landmark(2);
    assert_eq!(cov.matrix, rows(&f.state().block(&[0, 1, 2, o, o + 1])));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn controls_and_observations_conveniences_match_steps() {
    let s = default_server().await;
    let c = &s.client;
    let id = c.create_session(&wire_config()).await.unwrap().id;
    let run = scenario(40, 3);
    let mut f = library_filter();
    for (i, (u, obs)) in run.iter().enumerate() {
        let step = &to_wire(std::slice::from_ref(&run[i]), 1)[0];
        let ctl = ControlRequest {
            seq: Some(2 * i as u64 + 1),
            stamp: None,
            control: step.control.unwrap(),
        };
        c.post_control(&id, &ctl).await.unwrap();
        let r = c
            .post_observations(
                &id,
                &ObservationsRequest {
                    seq: Some(2 * i as u64 + 2),
                    stamp: None,
                    observations: step.observations.clone(),
                },
            )
            .await
            .unwrap();
        f.step(0, Some(u), &[], &[]).unwrap();
        let report = f.step(0, None, obs, &[]).unwrap();
        let statuses: Vec<_> = r.steps[0].observations.iter().map(|o| o.status).collect();
        let want: Vec<_> = report
            .outcomes
            .iter()
            .map(|o| SightingResultDto::from(o).status)
            .collect();
        assert_eq!(statuses, want);
    }
    assert_matches_library(c, &id, &f).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn seq_makes_retries_idempotent() {
    let s = default_server().await;
    let c = &s.client;
    let id = c.create_session(&wire_config()).await.unwrap().id;
    let run = scenario(12, 11);
    let steps = to_wire(&run, 1);
    let first = c.post_steps(&id, &steps[..8]).await.unwrap();
    let before = observable(c, &id).await;
    // The same batch again: every step a duplicate, nothing changes (not even the version).
    let again = c.post_steps(&id, &steps[..8]).await.unwrap();
    assert!(again
        .steps
        .iter()
        .all(|s| s.status == StepStatusDto::Duplicate));
    assert!(again.steps.iter().all(|s| s.observations.is_empty()));
    assert_eq!(again.version, first.version);
    let after = observable(c, &id).await;
    assert_eq!(
        (&before.0, &before.1, &before.3),
        (&after.0, &after.1, &after.3)
    );
    assert_eq!(after.2.steps_duplicate, 8);
    // Overlap: 6, 7, 8 are duplicates, 9..12 apply.
    let r = c.post_steps(&id, &steps[5..]).await.unwrap();
    let st: Vec<_> = r.steps.iter().map(|s| s.status).collect();
    assert_eq!(&st[..3], &[StepStatusDto::Duplicate; 3]);
    assert_eq!(&st[3..], &[StepStatusDto::Applied; 4]);
    assert_eq!(r.seq, Some(12));
    assert_matches_library(c, &id, &run_library(&run)).await;
    // Steps without seq always apply.
    let mut noseq = to_wire(&run[..1], 1);
    noseq[0].seq = None;
    let r = c.post_steps(&id, &noseq).await.unwrap();
    assert_eq!(r.steps[0].status, StepStatusDto::Applied);
    assert_eq!(r.seq, Some(12));
}

/// The truth of [`scenario`]: the noise-free circle (v = 1, w = 0.2, dt = 0.1) from the
/// origin, one pose per step.
fn scenario_truth(steps: usize) -> Vec<Pose2> {
    let mut truth = Pose2::default();
    (0..steps)
        .map(|_| {
            truth = MotionModel::Velocity
                .step(
                    &truth,
                    &Control::Velocity {
                        v: 1.0,
                        w: 0.2,
                        dt: 0.1,
                    },
                )
                .expect("valid")
                .pose;
            truth
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_smoothed_trajectory_needs_a_smoother_and_corrects_the_path() {
    let s = default_server().await;
    let c = &s.client;
    // 400 steps: the circle (31.4 s) once and a quarter, so the second pass re-sights the
    // landmarks mapped at the start (a loop closure) while the lag's keyframes are open.
    let run = scenario(400, 7);
    let plain = c.create_session(&wire_config()).await.unwrap().id;
    post_run(c, &plain, &run, 50).await;
    let (st, ct, p) = raw(
        c,
        Method::GET,
        &format!("/v1/sessions/{plain}/trajectory?smoothed=true"),
        "",
    )
    .await;
    let p = p.expect("problem");
    assert_eq!((st.as_u16(), p.code.as_str()), (409, "no_smoother"));
    assert!(ct.starts_with("application/problem+json"), "{ct}");
    assert!(p.detail.contains("smoother"), "{}", p.detail);
    let e = c.get_smoothed_trajectory(&plain).await.unwrap_err();
    assert_eq!(code(&e), ("no_smoother", 409));
    // `smoothed=false` is the filtered path.
    let (st, _, _) = raw(
        c,
        Method::GET,
        &format!("/v1/sessions/{plain}/trajectory?smoothed=false"),
        "",
    )
    .await;
    assert_eq!(st, StatusCode::OK);

    let cfg = SessionSpecDto {
        smoother: Some(SmootherConfigDto {
            lag_s: 5.0,
            keyframe_every_s: Some(1.0),
        }),
        ..wire_config()
    };
    let id = c.create_session(&cfg).await.unwrap().id;
    post_run(c, &id, &run, 50).await;
    let filtered = c.get_trajectory(&id, None, None).await.unwrap().poses;
    let smoothed = c.get_smoothed_trajectory(&id).await.unwrap().poses;
    assert_eq!(filtered.len(), 401, "the initial pose and one per step");
    assert_eq!(smoothed.len(), filtered.len());
    for (s, f) in smoothed.iter().zip(&filtered) {
        assert_eq!((s.index, s.seq, s.stamp), (f.index, f.seq, f.stamp));
    }
    // The clones leave the filter alone: the filtered path is exactly the one without a
    // smoother.
    let without = c.get_trajectory(&plain, None, None).await.unwrap().poses;
    assert_eq!(filtered, without);
    // The newest point is carried to the live pose (no step since: the same pose).
    let pose = c.get_pose(&id).await.unwrap();
    let last = smoothed.last().unwrap();
    assert!(
        (last.x - pose.x).abs() < 1e-9
            && (last.y - pose.y).abs() < 1e-9
            && wrap_angle(last.theta - pose.theta).abs() < 1e-9,
        "{last:?} vs {pose:?}"
    );
    // The smoother moved the path: by more than rounding (measured: up to 2.9 cm, 24 s in, as
    // the landmarks of the start come back into range) …
    let moved: Vec<f64> = smoothed
        .iter()
        .zip(&filtered)
        .map(|(s, f)| (s.x - f.x).hypot(s.y - f.y))
        .collect();
    let most = moved.iter().copied().fold(0.0, f64::max);
    assert!(
        most > 1e-3,
        "the smoothed path is the filtered one ({most:e} m)"
    );
    // … and towards the truth: later sightings make the past better (measured: ATE 1.64 cm
    // smoothed, 1.89 cm filtered). Not guaranteed for every path (true for 11 of seeds 1 to
    // 12 here): between keyframes the smoothed path follows the filter's relative motion,
    // which already holds some of the corrections (see the fleet test in tests/service/multi_api.rs).
    let truth = scenario_truth(run.len());
    let rmse = |path: &[TrajectoryPointDto]| {
        let se: f64 = path[1..]
            .iter()
            .zip(&truth)
            .map(|(p, t)| (p.x - t.x).powi(2) + (p.y - t.y).powi(2))
            .sum();
        (se / truth.len() as f64).sqrt()
    };
    let (ate_f, ate_s) = (rmse(&filtered), rmse(&smoothed));
    assert!(ate_s < ate_f, "smoothed ATE {ate_s} m, filtered {ate_f} m");
    // No pose moves by more than a few of the filter's own errors: both estimates are near the
    // truth, so near each other (|S − F| ≤ |S − T| + |F − T|; measured 1.5 ATEs here, at most
    // 3.0 over seeds 1 to 12 at lags of 5 and 20 s).
    assert!(
        most < 5.0 * ate_f,
        "the smoother moved a pose by {most} m; the filter's ATE is {ate_f} m"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn etags_and_304() {
    let s = default_server().await;
    let c = &s.client;
    let id = c.create_session(&wire_config()).await.unwrap().id;
    let run = scenario(10, 9);
    post_run(c, &id, &run[..5], 5).await;
    let paths = [
        format!("/v1/sessions/{id}/pose"),
        format!("/v1/sessions/{id}/pose?format=ros"),
        format!("/v1/sessions/{id}/map"),
        format!("/v1/sessions/{id}/stats"),
        format!("/v1/sessions/{id}"),
        format!("/v1/sessions/{id}/trajectory"),
        format!("/v1/sessions/{id}/state"),
        format!("/v1/sessions/{id}/covariance?of=robot"),
    ];
    let mut tags = Vec::new();
    for p in &paths {
        let Cached::Fresh {
            etag: Some(tag), ..
        } = c.get_cached::<serde_json::Value>(p, None).await.unwrap()
        else {
            panic!("{p}: no etag")
        };
        assert!(tag.starts_with("W/\""), "{p}: {tag}");
        let again = c
            .get_cached::<serde_json::Value>(p, Some(&tag))
            .await
            .unwrap();
        assert_eq!(again, Cached::NotModified { etag: tag.clone() }, "{p}");
        tags.push(tag);
    }
    let dups = c.post_steps(&id, &to_wire(&run[5..], 1)).await.unwrap(); // seq 1..5 again
    assert!(dups
        .steps
        .iter()
        .all(|s| s.status == StepStatusDto::Duplicate));
    let dup_only = c
        .get_cached::<serde_json::Value>(&paths[2], Some(&tags[2]))
        .await
        .unwrap();
    assert!(
        matches!(dup_only, Cached::NotModified { .. }),
        "duplicates do not change the map"
    );
    let steps = to_wire(&run[5..], 6);
    c.post_steps(&id, &steps).await.unwrap();
    for (p, tag) in paths.iter().zip(&tags) {
        let r = c
            .get_cached::<serde_json::Value>(p, Some(tag))
            .await
            .unwrap();
        assert!(matches!(r, Cached::Fresh { .. }), "{p} should have changed");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pose_in_ros_layout() {
    let s = default_server().await;
    let c = &s.client;
    let id = c.create_session(&wire_config()).await.unwrap().id;
    post_run(c, &id, &scenario(30, 1), 30).await;
    let p = c.get_pose(&id).await.unwrap();
    let r = c.get_pose_ros(&id).await.unwrap();
    assert_eq!(r.covariance.len(), 36);
    let at = [0usize, 1, 5];
    for (i, &a) in at.iter().enumerate() {
        for (j, &b) in at.iter().enumerate() {
            assert_eq!(r.covariance[6 * a + b], p.covariance[i][j]);
        }
    }
    for k in 2..5 {
        assert_eq!(r.covariance[6 * k + k], ROS_UNESTIMATED_VARIANCE);
    }
    let yaw = 2.0 * r.pose.orientation.z.atan2(r.pose.orientation.w);
    assert!((wrap_angle(yaw - p.theta)).abs() < 1e-12);
    assert_eq!((r.pose.position.x, r.pose.position.y), (p.x, p.y));
    // Map ellipses: semi-axes² / 5.991 are the eigenvalues of the covariance.
    let map = c.get_map(&id).await.unwrap();
    let l = &map.landmarks[0];
    let m = nalgebra::Matrix2::new(
        l.covariance[0][0],
        l.covariance[0][1],
        l.covariance[1][0],
        l.covariance[1][1],
    );
    let ev = m.symmetric_eigenvalues();
    let k = 5.991_464_547_107_979;
    assert!((l.ellipse.semi_major.powi(2) / k - ev.max()).abs() < 1e-12);
    assert!((l.ellipse.semi_minor.powi(2) / k - ev.min()).abs() < 1e-12);
}

async fn next_event(s: &mut slamd::client::EventStream) -> slamd::client::SseEvent {
    tokio::time::timeout(Duration::from_secs(10), s.next())
        .await
        .expect("event in time")
        .expect("stream open")
        .expect("event ok")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sse_events_and_resume() {
    let s = default_server().await;
    let c = &s.client;
    let id = c.create_session(&wire_config()).await.unwrap().id;
    let mut events = c.events(&id, None).await.unwrap();
    let run = scenario(9, 4);
    let steps = to_wire(&run, 1);
    let r1 = c.post_steps(&id, &steps[..3]).await.unwrap();
    let ev = next_event(&mut events).await;
    assert_eq!(ev.event, "batch");
    assert_eq!(ev.id, Some(r1.version.to_string()));
    let b = ev.batch().unwrap();
    assert_eq!(
        (b.version, b.seq, b.steps_applied),
        (r1.version, Some(3), 3)
    );
    assert_eq!(b.pose, r1.pose);
    assert!(!b.changed.is_empty());
    let r2 = c.post_steps(&id, &steps[3..6]).await.unwrap();
    let r3 = c.post_steps(&id, &steps[6..]).await.unwrap();
    c.post_steps(&id, &steps[6..]).await.unwrap(); // duplicates only: no event
    for want in [r2.version, r3.version] {
        assert_eq!(next_event(&mut events).await.id, Some(want.to_string()));
    }
    // Resume after the first event: the two later ones are replayed, in order.
    let mut resumed = c.events(&id, Some(r1.version)).await.unwrap();
    let a = next_event(&mut resumed).await.batch().unwrap();
    let b = next_event(&mut resumed).await.batch().unwrap();
    assert_eq!((a.version, b.version), (r2.version, r3.version));
    assert_eq!(b.pose, r3.pose);
    // Deleting the session ends its streams.
    c.delete_session(&id).await.unwrap();
    assert_eq!(next_event(&mut resumed).await.event, "deleted");
    let end = tokio::time::timeout(Duration::from_secs(10), resumed.next())
        .await
        .unwrap();
    assert!(end.is_none());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_ends_event_streams() {
    let mut s = default_server().await;
    let c = s.client.clone();
    let id = c
        .create_session(&SessionSpecDto::default())
        .await
        .unwrap()
        .id;
    let mut events = c.events(&id, None).await.unwrap();
    s.stop.take().unwrap().send(()).unwrap();
    let end = tokio::time::timeout(Duration::from_secs(10), events.next())
        .await
        .unwrap();
    assert!(matches!(end, None | Some(Err(_))), "stream ended");
    tokio::time::timeout(Duration::from_secs(10), &mut s.handle)
        .await
        .expect("server stopped in time")
        .unwrap()
        .unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn many_sessions_from_concurrent_clients() {
    let s = default_server().await;
    let base = s.client.base_url().to_string();
    let tasks: Vec<_> = (0..16u64)
        .map(|k| {
            let base = base.clone();
            tokio::spawn(async move {
                let c = SlamClient::new(base);
                let id = c.create_session(&wire_config()).await.unwrap().id;
                let run = scenario(60 + k as usize, 100 + k);
                post_run(&c, &id, &run, 7).await;
                assert_matches_library(&c, &id, &run_library(&run)).await;
                id
            })
        })
        .collect();
    let mut ids = Vec::new();
    for t in tasks {
        ids.push(t.await.unwrap());
    }
    let list = s.client.list_sessions().await.unwrap();
    assert_eq!(list.count, 16);
    ids.sort();
    ids.dedup();
    assert_eq!(ids.len(), 16);
    let m = s.client.metrics().await.unwrap();
    assert!(m.contains("slamd_sessions 16"));
    let applied: u64 = (0..16).map(|k| 60 + k).sum();
    assert!(
        m.contains(&format!("slamd_steps_applied_total {applied}")),
        "{m}"
    );
    assert!(m.contains("slamd_http_request_duration_seconds_bucket{method=\"POST\",route=\"/v1/sessions/{id}/steps\",le=\"+Inf\"}"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn responses_are_gzip_compressed_on_request() {
    let s = default_server().await;
    let c = &s.client;
    let id = c.create_session(&wire_config()).await.unwrap().id;
    post_run(c, &id, &scenario(50, 8), 50).await;
    let res = c
        .request(Method::GET, &format!("/v1/sessions/{id}/state"))
        .header(header::ACCEPT_ENCODING, "gzip")
        .send()
        .await
        .unwrap();
    assert_eq!(res.headers()[header::CONTENT_ENCODING], "gzip");
}

/// The simulator's cluttered loop in nearest-neighbour mode: association, provisional
/// features and outlier rejection all run server-side, and still match the library exactly.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn simulated_nearest_mode_run_matches_the_library_exactly() {
    use slamd::sessions::SessionSpec;
    use slamd::sim::Scenario;
    let run = Scenario::loop_with_clutter(3).run();
    let spec = SessionSpec {
        name: Some("sim".into()),
        filter: run.config.filter_config(AssociationMode::Nearest),
        robot: run.config.robot_model(),
        initial_pose: run.initial,
        initial_covariance: Matrix3::zeros(),
    };
    let s = default_server().await;
    let c = &s.client;
    // The resolved wire form of the library's config round-trips to the same filter.
    let wire = SessionSpecDto::resolved(&spec);
    assert_eq!(wire.to_spec().unwrap(), spec);
    let id = c.create_session(&wire).await.unwrap().id;
    let steps: Vec<_> = run.steps.iter().take(400).collect();
    let start = (spec.robot, spec.initial_pose, spec.initial_covariance);
    let mut f = EkfSlam::new(spec.filter.clone(), &[start]);
    let mut wire_steps = Vec::new();
    for (i, st) in steps.iter().enumerate() {
        let obs = st.observations_unknown();
        f.step(0, Some(&st.control), &obs, &[]).unwrap();
        wire_steps.push(StepDto {
            seq: Some(i as u64 + 1),
            stamp: Some(st.stamp),
            control: Some((&st.control).into()),
            observations: obs
                .iter()
                .map(|o| ObservationDto {
                    range: o.range,
                    bearing: o.bearing,
                    landmark: None,
                    signature: None,
                    robot: None,
                })
                .collect(),
        });
    }
    for chunk in wire_steps.chunks(50) {
        c.post_steps(&id, chunk).await.unwrap();
    }
    assert!(
        f.stats().provisional > 0,
        "the run should exercise provisional features"
    );
    let map = c.get_map(&id).await.unwrap();
    let provisional = map
        .landmarks
        .iter()
        .filter(|l| l.status == LandmarkStatusDto::Provisional)
        .count();
    assert_eq!(provisional, f.provisional().len());
    let stats = c.get_stats(&id).await.unwrap();
    assert_eq!(stats.sightings.provisional, f.stats().provisional);
    assert_eq!(stats.sightings.rejected, f.stats().rejected);
    let confirmed: Vec<_> = map
        .landmarks
        .into_iter()
        .filter(|l| l.status == LandmarkStatusDto::Confirmed)
        .collect();
    // With tentative initiation (the nearest default) the unconfirmed landmarks are in the
    // state and listed as provisional.
    let tentative = f.tentative_slots().iter().filter(|&&t| t).count();
    assert_eq!(confirmed.len(), f.landmarks().len() - tentative);
    let st = c.get_state(&id, Some(4003)).await.unwrap();
    assert_eq!(st.mean, f.state().mean());
    assert_eq!(st.covariance, rows(&f.state().to_matrix()));
}

/// A session with tentative initiation (`support::config(2)`) lists each landmark of its map
/// once: an unconfirmed one, which is in the state, as provisional, never also as confirmed;
/// `initiation` is reported back as given.
#[tokio::test]
async fn a_tentative_session_lists_each_landmark_once() {
    let srv = support::Server::start(slamd::server::ServerConfig::default()).await;
    let c = &srv.client;
    let id = c
        .create_session(&support::config(2))
        .await
        .expect("create")
        .id;
    let info = c.get_session(&id).await.expect("info");
    let landmarks = info.config.landmarks.expect("resolved landmarks");
    assert_eq!(
        landmarks.initiation,
        Some(slamd::http::spec::InitiationDto::Tentative)
    );
    assert_eq!(landmarks.confirm_after, Some(5), "the tentative default");
    let mut provisional_seen = false;
    for batch in support::batches(2, 5, 6, 2) {
        c.post_steps(&id, &batch).await.expect("steps");
        let map = c.get_map(&id).await.expect("map");
        let mut ids: Vec<&str> = map.landmarks.iter().map(|l| l.id.as_str()).collect();
        let n = ids.len();
        ids.sort_unstable();
        ids.dedup();
        assert_eq!(ids.len(), n, "a landmark listed twice: {:?}", map.landmarks);
        provisional_seen |= map
            .landmarks
            .iter()
            .any(|l| l.status == slamd::http::dto::LandmarkStatusDto::Provisional);
    }
    assert!(
        provisional_seen,
        "tentative landmarks are shown as provisional"
    );
    srv.stop().await;
}

/// `/stats` counts what the gate consensus applied, and says nothing of it in a session without
/// the rule: a robot standing among eight mapped landmarks whose odometry then reports a 0.5 rad
/// turn that did not happen (its heading noise is small), seen through the API.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stats_count_the_sightings_the_gate_consensus_applied() {
    let s = default_server().await;
    let c = &s.client;
    let ring: Vec<(String, f64, f64)> = (0..8)
        .map(|k| {
            let a = f64::from(k) * TAU / 8.0 + 0.2;
            (format!("L{k}"), 5.0 * a.cos(), 5.0 * a.sin())
        })
        .collect();
    let scan: Vec<Observation> = ring
        .iter()
        .map(|(name, x, y)| Observation::known(x.hypot(*y), y.atan2(*x), name.clone()))
        .collect();
    let still = Control::Velocity {
        v: 0.0,
        w: 0.0,
        dt: 0.1,
    };
    let slip = Control::Velocity {
        v: 0.0,
        w: 5.0,
        dt: 0.1,
    };
    let mut run: Vec<(Control, Vec<Observation>)> = vec![(still, scan.clone()); 20];
    run.push((slip, Vec::new()));
    run.extend(vec![(still, scan.clone()); 3]);
    let body = |consensus: Option<GateConsensusDto>| SessionSpecDto {
        initial_covariance: Some(diag(1e-6, 1e-6, 1e-6)),
        motion: Some(MotionDto {
            alphas: Some(vec![0.0; 4]),
            pose_noise: Some(diag(1e-6, 1e-6, 0.025)),
            ..MotionDto::default()
        }),
        update: Some(UpdateOrderDto::Joint),
        gate_consensus: consensus,
        ..SessionSpecDto::default()
    };
    let with = c
        .create_session(&body(Some(GateConsensusDto::default())))
        .await
        .unwrap()
        .id;
    let without = c.create_session(&body(None)).await.unwrap().id;
    for id in [&with, &without] {
        post_run(c, id, &run, 8).await;
    }
    let a = c.get_stats(&with).await.unwrap().sightings;
    let b = c.get_stats(&without).await.unwrap().sightings;
    assert_eq!((a.gate_overrides, a.rejected_outlier), (Some(8), 0));
    assert_eq!((b.gate_overrides, b.rejected_outlier), (None, 24));
    let heading = |p: PoseResponse| p.theta.abs();
    assert!(heading(c.get_pose(&with).await.unwrap()) < 0.01);
    assert!(heading(c.get_pose(&without).await.unwrap()) > 0.45);
}
