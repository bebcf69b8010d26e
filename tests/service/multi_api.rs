//! Multi-robot sessions through the API against a real server: the server matches the library
//! bit for bit, the reorder window applies steps in stamp order across robots and refuses what
//! would be out of order, and the log (queued steps included) replays bit for bit after a crash.

use crate::support;

use nalgebra::{Matrix3, Vector2};
use slamd::client::{ClientError, SlamClient};
use slamd::http::dto::*;
use slamd::http::robots::*;
use slamd::server::{ServerConfig, Storage};
use slamd::sessions::{Durability, StoreConfig};
use slamd::slam::*;
use support::{
    assert_same_map, assert_same_state, diag, test_motion, test_sensor, Server, TempDir, TestRng,
};

async fn start(storage: Storage) -> Server {
    Server::start(ServerConfig {
        storage,
        ..ServerConfig::default()
    })
    .await
}

fn sqlite(dir: &TempDir) -> Storage {
    Storage::Sqlite(StoreConfig {
        dir: dir.path().to_path_buf(),
        durability: Durability::Os,
        snapshot_every: 7,
        log_span: slamd::sessions::store::DEFAULT_LOG_SPAN,
    })
}

const NAMES: [&str; 3] = ["r1", "r2", "r3"];

/// Three robots: r1 and r3 share the session's sensor, r2 has its own; r3 its own motion noise.
fn wire_config(window: f64) -> SessionSpecDto {
    SessionSpecDto {
        name: Some("fleet".into()),
        motion: Some(test_motion()),
        sensor: Some(SensorDto {
            range_std: Some(0.05),
            bearing_std: Some(0.01),
            ..Default::default()
        }),
        robots: Some(vec![
            RobotSpecDto {
                name: "r1".into(),
                initial_covariance: Some(diag(1e-4, 1e-4, 1e-5)),
                ..Default::default()
            },
            RobotSpecDto {
                name: "r2".into(),
                initial_pose: Some(PoseDto {
                    x: 0.0,
                    y: 2.0,
                    theta: 0.1,
                }),
                initial_covariance: Some(diag(0.04, 0.04, 0.01)),
                sensor: Some(SensorDto {
                    range_std: Some(0.1),
                    bearing_std: Some(0.02),
                    offset: Some(PoseDto {
                        x: 0.1,
                        y: 0.0,
                        theta: 0.0,
                    }),
                    ..Default::default()
                }),
                marker: Some([0.05, 0.0]),
                ..Default::default()
            },
            RobotSpecDto {
                name: "r3".into(),
                initial_pose: Some(PoseDto {
                    x: 1.0,
                    y: -2.0,
                    theta: -0.2,
                }),
                initial_covariance: Some(diag(0.04, 0.04, 0.01)),
                motion: Some(MotionDto {
                    alphas: Some(vec![0.02, 0.002, 0.002, 0.02]),
                    pose_noise: Some(diag(2e-3, 2e-3, 2e-4)),
                    ..Default::default()
                }),
                ..Default::default()
            },
        ]),
        reorder_window: Some(window),
        // The test's robot sightings are random, not consistent with the poses.
        association: Some(AssociationConfigDto {
            outlier_gate: Some(1.0),
            ..Default::default()
        }),
        ..Default::default()
    }
}

/// The same filter, written out for the library.
fn library() -> EkfSlam {
    let m1 = RobotModel {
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
        ..RobotModel::default()
    };
    let cfg = FilterConfig {
        landmarks: LandmarkPolicy {
            max_landmarks: 2000,
            ..Default::default()
        },
        association: AssociationConfig {
            outlier_gate: 1.0,
            ..Default::default()
        },
        ..Default::default()
    };
    let m2 = RobotModel {
        sensor: SensorModel {
            range_std: 0.1,
            range_std_per_m: 0.0,
            bearing_std: 0.02,
            offset: Pose2::new(0.1, 0.0, 0.0),
        },
        marker: Vector2::new(0.05, 0.0),
        ..m1
    };
    let m3 = RobotModel {
        motion_noise: MotionNoise {
            alphas: [0.02, 0.002, 0.002, 0.02],
            pose_noise: Matrix3::from_diagonal(&nalgebra::Vector3::new(2e-3, 2e-3, 2e-4)),
        },
        ..m1
    };
    let p = |a: f64, b: f64, c: f64| Matrix3::from_diagonal(&nalgebra::Vector3::new(a, b, c));
    EkfSlam::new(
        cfg,
        &[
            (m1, Pose2::new(0.0, 0.0, 0.0), p(1e-4, 1e-4, 1e-5)),
            (m2, Pose2::new(0.0, 2.0, 0.1), p(0.04, 0.04, 0.01)),
            (m3, Pose2::new(1.0, -2.0, -0.2), p(0.04, 0.04, 0.01)),
        ],
    )
}

/// One step of robot `r` at `stamp`: a control, two landmark sightings, and every other
/// step a sighting of the next robot.
struct Event {
    robot: usize,
    stamp: f64,
    wire: StepDto,
}

fn events(n: usize) -> Vec<Event> {
    let mut rng = TestRng::seeded(42);
    let mut seqs = [0u64; 3];
    (0..n)
        .map(|k| {
            let robot = k % 3;
            seqs[robot] += 1;
            let stamp = 0.1 * k as f64;
            let mut obs = vec![
                ObservationDto {
                    range: 3.0 + rng.next(),
                    bearing: rng.next() * 3.0,
                    landmark: Some(format!("L{}", k % 5)),
                    ..Default::default()
                },
                ObservationDto {
                    range: 4.0 + rng.next(),
                    bearing: rng.next() * 3.0,
                    landmark: Some(format!("L{}", (k * 7) % 9)),
                    ..Default::default()
                },
            ];
            if k % 2 == 0 {
                // Listed first on the wire, applied after the landmark sightings.
                obs.insert(
                    0,
                    ObservationDto {
                        range: 2.0 + 0.5 * rng.next(),
                        bearing: rng.next() * 3.0,
                        robot: Some(NAMES[(robot + 1) % 3].into()),
                        ..Default::default()
                    },
                );
            }
            Event {
                robot,
                stamp,
                wire: StepDto {
                    seq: Some(seqs[robot]),
                    stamp: Some(stamp),
                    control: Some(ControlDto {
                        v: Some(0.5 + 0.1 * rng.next()),
                        w: Some(0.1 * rng.next()),
                        dt: Some(0.3),
                        ..Default::default()
                    }),
                    observations: obs,
                },
            }
        })
        .collect()
}

/// Applies events to the library filter in stamp order (stable, so ties keep posting order).
fn apply_library(f: &mut EkfSlam, evs: &[&Event]) {
    let mut sorted: Vec<&&Event> = evs.iter().collect();
    sorted.sort_by(|a, b| a.stamp.total_cmp(&b.stamp));
    for e in sorted {
        let c = e.wire.control.as_ref().unwrap();
        let u = Control::Velocity {
            v: c.v.unwrap(),
            w: c.w.unwrap(),
            dt: c.dt.unwrap(),
        };
        let mut obs = Vec::new();
        let mut robots = Vec::new();
        for o in &e.wire.observations {
            match &o.robot {
                Some(n) => robots.push(RobotSighting {
                    robot: NAMES.iter().position(|x| x == n).unwrap(),
                    range: o.range,
                    bearing: o.bearing,
                }),
                None => obs.push(Observation::known(
                    o.range,
                    o.bearing,
                    o.landmark.clone().unwrap(),
                )),
            }
        }
        f.step(e.robot, Some(&u), &obs, &robots).unwrap();
    }
}

async fn post(c: &SlamClient, id: &str, e: &Event, flush: bool) -> RobotStepsResponse {
    c.post_robot_steps(
        id,
        NAMES[e.robot],
        &RobotStepsRequest {
            steps: vec![e.wire.clone()],
            flush,
        },
    )
    .await
    .expect("accepted")
}

fn code(e: &ClientError) -> &str {
    e.code().unwrap_or("")
}

fn assert_state_is_library(st: &StateResponse, f: &EkfSlam) {
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&st.mean), bits(f.state().mean()), "mean");
    let p = f.state().to_matrix();
    for (r, row) in st.covariance.iter().enumerate() {
        let want: Vec<f64> = (0..p.ncols()).map(|c| p[(r, c)]).collect();
        assert_eq!(bits(row), bits(&want), "covariance row {r}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fleet_session_matches_the_library_bit_for_bit() {
    let s = start(Storage::Memory).await;
    let c = &s.client;
    let info = c.create_session(&wire_config(0.0)).await.expect("create");
    let id = info.id;
    assert_eq!(info.config, {
        // The resolved form round-trips: creating from it gives the same settings.
        let again = c.create_session(&info.config).await.expect("create again");
        again.config
    });
    let evs = events(30);
    for e in &evs {
        let r = post(c, &id, e, false).await;
        // Window 0: each step applies on arrival, its results in posting order.
        assert_eq!(r.steps[0].status, StepStatusDto::Applied);
        assert_eq!(r.queued, 0);
        let wire_robots: Vec<Option<String>> = e
            .wire
            .observations
            .iter()
            .map(|o| o.robot.clone())
            .collect();
        let got: Vec<Option<String>> = r.steps[0]
            .observations
            .iter()
            .map(|o| o.robot.clone())
            .collect();
        assert_eq!(got, wire_robots);
        if wire_robots[0].is_some() {
            assert_eq!(
                r.steps[0].observations[0].status,
                SightingStatusDto::Updated
            );
        }
    }
    let mut f = library();
    apply_library(&mut f, &evs.iter().collect::<Vec<_>>());
    let st = c.get_state(&id, None).await.expect("state");
    assert_eq!(
        &st.labels[..4],
        ["robot:r1.x", "robot:r1.y", "robot:r1.theta", "robot:r2.x"]
    );
    assert_state_is_library(&st, &f);

    // Per-robot reads.
    for (r, name) in NAMES.iter().enumerate() {
        let pose = c.get_robot_pose(&id, name).await.expect("pose");
        let want = f.robot_pose(r);
        assert_eq!((pose.x, pose.y, pose.theta), (want.x, want.y, want.theta));
        assert_eq!(pose.seq, Some(10));
        let traj = c.get_robot_trajectory(&id, name).await.expect("trajectory");
        assert_eq!(traj.poses.len(), 11, "initial pose + 10 steps");
        // Points are the pose right after the robot's own step (later sightings by the
        // others move it again); r3 stepped last.
        if *name == "r3" {
            assert_eq!(traj.poses.last().unwrap().x, want.x);
        }
    }
    let map = c.get_map(&id).await.expect("map");
    assert_eq!(map.robots.len(), 3);
    assert_eq!(map.robots[1].robot, "r2");
    let cov = c
        .get_covariance(&id, &["robot:r2", "robot:r3", "L1"])
        .await
        .expect("covariance");
    assert_eq!(cov.labels[0], "robot:r2.x");
    assert_eq!(cov.labels[5], "robot:r3.theta");
    // Robot-to-robot sightings correlate the poses.
    assert!(cov.matrix[0][3].abs() > 0.0);

    // Refusals, each with its stable code and no change.
    let before = c.get_state(&id, None).await.expect("state");
    let e = c.post_steps(&id, &[StepDto::default()]).await.unwrap_err();
    assert_eq!(code(&e), "robot_required");
    let mut old = evs[3].wire.clone();
    old.seq = Some(99);
    old.stamp = Some(0.05);
    let e = c
        .post_robot_steps(
            &id,
            "r1",
            &RobotStepsRequest {
                steps: vec![old],
                flush: false,
            },
        )
        .await
        .unwrap_err();
    assert_eq!((code(&e), e.status()), ("stamp_too_old", Some(409)));
    let mut nostamp = evs[3].wire.clone();
    nostamp.seq = Some(100);
    nostamp.stamp = None;
    let e = c
        .post_robot_steps(
            &id,
            "r1",
            &RobotStepsRequest {
                steps: vec![nostamp],
                flush: false,
            },
        )
        .await
        .unwrap_err();
    assert_eq!(code(&e), "missing_stamp");
    let mut selfie = evs[3].wire.clone();
    selfie.seq = Some(101);
    selfie.stamp = Some(10.0);
    selfie.observations[0].robot = Some("r1".into());
    selfie.observations[0].landmark = None;
    let e = c
        .post_robot_steps(
            &id,
            "r1",
            &RobotStepsRequest {
                steps: vec![selfie],
                flush: false,
            },
        )
        .await
        .unwrap_err();
    assert_eq!(code(&e), "self_sighting");
    let e = c
        .post_robot_steps(&id, "r9", &RobotStepsRequest::default())
        .await
        .unwrap_err();
    assert_eq!((code(&e), e.status()), ("unknown_robot", Some(404)));
    assert_same_state(
        &before,
        &c.get_state(&id, None).await.expect("state"),
        "refusals",
    );

    // A single-robot session has no robot routes, and works as it always did.
    let single = c
        .create_session(&SessionSpecDto::default())
        .await
        .expect("create")
        .id;
    let e = c
        .post_robot_steps(&single, "r1", &RobotStepsRequest::default())
        .await
        .unwrap_err();
    assert_eq!(code(&e), "not_multi_robot");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_reorder_window_applies_steps_in_stamp_order_across_robots() {
    let s = start(Storage::Memory).await;
    let c = &s.client;
    let id = c
        .create_session(&wire_config(0.25))
        .await
        .expect("create")
        .id;
    let evs = events(24);
    // Robots post out of order: r3's events first in each group of three.
    let mut order: Vec<&Event> = Vec::new();
    for g in evs.chunks(3) {
        order.extend(g.iter().rev());
    }
    let mut queued = 0;
    for e in &order {
        let r = post(c, &id, e, false).await;
        // A step applies once the window has passed it or every robot has reported past it.
        match r.steps[0].status {
            StepStatusDto::Queued => {
                queued += 1;
                assert!(r.steps[0].observations.is_empty());
            }
            StepStatusDto::Applied => assert!(!r.steps[0].observations.is_empty()),
            StepStatusDto::Duplicate => panic!("no duplicates posted"),
        }
    }
    // r3 and r2 post first in each group, ahead of the others: held; r1 last: applied.
    assert_eq!(queued, 16);
    let pose = c.get_robot_pose(&id, "r3").await.expect("pose");
    assert!(
        pose.accepted_seq > pose.seq,
        "r3's newest step is still queued"
    );
    // A duplicate of a queued step is recognised as such.
    let dup = post(c, &id, order.last().unwrap(), false).await;
    assert_eq!(dup.steps[0].status, StepStatusDto::Duplicate);
    // Flush: everything applies, in stamp order.
    let last = events(25).pop().unwrap();
    let r = post(c, &id, &last, true).await;
    assert_eq!(r.queued, 0);
    assert_eq!(r.steps[0].status, StepStatusDto::Applied);
    let mut f = library();
    let mut all: Vec<&Event> = evs.iter().collect();
    all.push(&last);
    apply_library(&mut f, &all);
    assert_state_is_library(&c.get_state(&id, None).await.expect("state"), &f);
    // After the flush an event older than the newest applied one is refused, whole.
    let mut late = evs[10].wire.clone();
    late.seq = Some(50);
    let e = c
        .post_robot_steps(
            &id,
            NAMES[evs[10].robot],
            &RobotStepsRequest {
                steps: vec![late],
                flush: false,
            },
        )
        .await
        .unwrap_err();
    assert_eq!(code(&e), "stamp_too_old");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn queued_and_applied_steps_survive_a_crash_bit_for_bit() {
    let dir = TempDir::new("multi-crash");
    let evs = events(40);
    let mut order: Vec<&Event> = Vec::new();
    for g in evs.chunks(3) {
        order.extend(g.iter().rev());
    }
    let (first, rest) = order.split_at(25);
    let s = start(sqlite(&dir)).await;
    let id = s
        .client
        .create_session(&wire_config(0.35))
        .await
        .expect("create")
        .id;
    for e in first {
        post(&s.client, &id, e, false).await;
    }
    let before = (
        s.client.get_state(&id, None).await.expect("state"),
        s.client.get_map(&id).await.expect("map"),
        s.client.get_robot_pose(&id, "r2").await.expect("pose"),
        s.client
            .get_robot_trajectory(&id, "r3")
            .await
            .expect("traj"),
    );
    let r3 = s.client.get_robot_pose(&id, "r3").await.expect("pose");
    assert!(
        r3.accepted_seq > r3.seq,
        "some steps are queued at the crash"
    );
    s.crash().await;

    let s = start(sqlite(&dir)).await;
    let after = (
        s.client.get_state(&id, None).await.expect("state"),
        s.client.get_map(&id).await.expect("map"),
        s.client.get_robot_pose(&id, "r2").await.expect("pose"),
        s.client
            .get_robot_trajectory(&id, "r3")
            .await
            .expect("traj"),
    );
    assert_same_state(&before.0, &after.0, "state after the crash");
    assert_same_map(&before.1, &after.1, "map after the crash");
    assert_eq!(before.2, after.2, "robot pose and progress after the crash");
    assert_eq!(before.3, after.3, "trajectory after the crash");
    // The queued steps were durable: continuing gives the uninterrupted result.
    for e in rest {
        post(&s.client, &id, e, false).await;
    }
    let last = events(41).pop().unwrap();
    post(&s.client, &id, &last, true).await;
    let mut f = library();
    let mut all: Vec<&Event> = evs.iter().collect();
    all.push(&last);
    apply_library(&mut f, &all);
    assert_state_is_library(&s.client.get_state(&id, None).await.expect("state"), &f);
    // And once more through a graceful restart (checkpoint with an empty queue).
    let st = s.client.get_state(&id, None).await.expect("state");
    s.stop().await;
    let s = start(sqlite(&dir)).await;
    assert_same_state(
        &st,
        &s.client.get_state(&id, None).await.expect("state"),
        "restart",
    );
    let info = s.client.get_session(&id).await.expect("info");
    assert_eq!(info.config.robots.as_ref().map(Vec::len), Some(3));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn export_and_import_carry_the_robots_and_the_queue() {
    let s = start(Storage::Memory).await;
    let c = &s.client;
    let id = c
        .create_session(&wire_config(0.25))
        .await
        .expect("create")
        .id;
    let evs = events(20);
    let mut order: Vec<&Event> = Vec::new();
    for g in evs.chunks(3) {
        order.extend(g.iter().rev());
    }
    let (first, rest) = order.split_at(14);
    for e in first {
        post(c, &id, e, false).await;
    }
    let res = c
        .request(reqwest::Method::GET, &format!("/v1/sessions/{id}/export"))
        .send()
        .await
        .expect("send");
    assert_eq!(res.status(), 200);
    let doc: serde_json::Value = res.json().await.expect("json");
    assert!(!doc["state"]["fleet"]["pending"]
        .as_array()
        .unwrap()
        .is_empty());
    let res = c
        .request(reqwest::Method::POST, "/v1/sessions/import")
        .json(&doc)
        .send()
        .await
        .expect("send");
    assert_eq!(res.status(), 201);
    let copy: SessionInfo = res.json().await.expect("json");
    assert_same_state(
        &c.get_state(&id, None).await.unwrap(),
        &c.get_state(&copy.id, None).await.unwrap(),
        "imported",
    );
    // Both evolve the same way from here, queued steps included.
    for e in rest {
        post(c, &id, e, false).await;
        post(c, &copy.id, e, false).await;
    }
    post(c, &id, &events(21).pop().unwrap(), true).await;
    post(c, &copy.id, &events(21).pop().unwrap(), true).await;
    let (a, b) = (
        c.get_state(&id, None).await.unwrap(),
        c.get_state(&copy.id, None).await.unwrap(),
    );
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&a.mean), bits(&b.mean));
    assert_eq!(a.labels, b.labels);
}

/// Two robots on one circle (centre (0, 5), radius 5, v = 1, w = 0.2), r2 a quarter turn
/// ahead of r1, inside a ring of 12 named landmarks sensed within 6 m; every fifth step a
/// robot also sights the other. Consistent with the truth (small uniform noise), so the
/// smoother has real corrections to make. Returns each robot's steps and its true pose after
/// each; steps last dt = 1/8 s (so 8 of them are one keyframe spacing of 1 s exactly) and robot
/// r's step k is stamped (k + r/2) dt, so the two interleave.
fn circling_pair(steps: usize, seed: u64) -> Vec<(Vec<StepDto>, Vec<Pose2>)> {
    let mut rng = TestRng::seeded(seed);
    let lms: Vec<(f64, f64)> = (0..12)
        .map(|k| {
            let a = k as f64 * std::f64::consts::TAU / 12.0;
            let r = 8.0 + 0.5 * rng.next();
            (r * a.cos(), 5.0 + r * a.sin())
        })
        .collect();
    let mut truth = pair_starts();
    let mut out: Vec<(Vec<StepDto>, Vec<Pose2>)> = vec![Default::default(); 2];
    let (v, w, dt) = (1.0, 0.2, 0.125);
    for k in 0..steps {
        for r in 0..2 {
            truth[r] = MotionModel::Velocity
                .step(&truth[r], &Control::Velocity { v, w, dt })
                .expect("valid")
                .pose;
            let me = truth[r];
            let sight = |rng: &mut TestRng, x: f64, y: f64| {
                let (dx, dy) = (x - me.x, y - me.y);
                let b = wrap_angle(dy.atan2(dx) - me.theta);
                (
                    dx.hypot(dy) + 0.05 * rng.next(),
                    wrap_angle(b + 0.01 * rng.next()),
                )
            };
            let mut obs = Vec::new();
            for (i, &(mx, my)) in lms.iter().enumerate() {
                if (mx - me.x).hypot(my - me.y) < 6.0 {
                    let (range, bearing) = sight(&mut rng, mx, my);
                    obs.push(ObservationDto {
                        range,
                        bearing,
                        landmark: Some(format!("L{i}")),
                        ..Default::default()
                    });
                }
            }
            if k % 5 == 4 {
                let other = truth[1 - r];
                let (range, bearing) = sight(&mut rng, other.x, other.y);
                obs.push(ObservationDto {
                    range,
                    bearing,
                    robot: Some(NAMES[1 - r].into()),
                    ..Default::default()
                });
            }
            out[r].0.push(StepDto {
                seq: Some(k as u64 + 1),
                stamp: Some(dt * k as f64 + 0.5 * dt * r as f64),
                control: Some(ControlDto {
                    v: Some(v + 0.05 * rng.next()),
                    w: Some(w + 0.01 * rng.next()),
                    dt: Some(dt),
                    ..Default::default()
                }),
                observations: obs,
            });
            out[r].1.push(me);
        }
    }
    out
}

/// Where [`circling_pair`]'s robots start: r1 at the bottom of the circle, r2 a quarter turn
/// ahead.
fn pair_starts() -> [Pose2; 2] {
    [
        Pose2::new(0.0, 0.0, 0.0),
        Pose2::new(5.0, 5.0, std::f64::consts::FRAC_PI_2),
    ]
}

/// A two-robot session for [`circling_pair`], with a fixed-lag smoother of `lag_s`
/// (keyframes every second).
fn pair_config(lag_s: f64) -> SessionSpecDto {
    let robots = NAMES[..2]
        .iter()
        .zip(pair_starts())
        .map(|(name, p)| RobotSpecDto {
            name: (*name).into(),
            initial_pose: Some(PoseDto {
                x: p.x,
                y: p.y,
                theta: p.theta,
            }),
            initial_covariance: Some(diag(1e-4, 1e-4, 1e-5)),
            ..Default::default()
        })
        .collect();
    SessionSpecDto {
        name: Some("smoothed pair".into()),
        motion: Some(test_motion()),
        sensor: Some(test_sensor()),
        robots: Some(robots),
        reorder_window: Some(1.0),
        smoother: Some(SmootherConfigDto {
            lag_s,
            keyframe_every_s: Some(1.0),
        }),
        ..Default::default()
    }
}

/// `GET …/robots/{robot}/trajectory?smoothed=true`, every point.
async fn smoothed_robot_trajectory(
    c: &SlamClient,
    id: &str,
    robot: &str,
) -> Result<TrajectoryResponse, ClientError> {
    let res = c
        .request(
            reqwest::Method::GET,
            &format!("/v1/sessions/{id}/robots/{robot}/trajectory?smoothed=true&limit=100000"),
        )
        .send()
        .await
        .expect("send");
    if res.status().is_success() {
        Ok(res.json().await.expect("json"))
    } else {
        Err(slamd::client::problem(res).await)
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_smoothing_fleet_serves_each_robots_smoothed_path() {
    let s = start(Storage::Memory).await;
    let c = &s.client;
    // A fleet without a smoother refuses the smoothed path on each robot's route too.
    let plain = c
        .create_session(&wire_config(0.0))
        .await
        .expect("create")
        .id;
    let e = smoothed_robot_trajectory(c, &plain, "r1")
        .await
        .unwrap_err();
    assert_eq!((code(&e), e.status()), ("no_smoother", Some(409)));

    // 35.5 s: past one lap (31.4 s), so the first landmarks come back into range.
    const STEPS: usize = 284;
    // Keyframes every 8 steps (1 s of control time); the lag keeps the newest 5 per robot.
    const EVERY: usize = 8;
    const SLOTS: usize = 5;
    let id = c
        .create_session(&pair_config(SLOTS as f64)) // a 5 s lag
        .await
        .expect("create")
        .id;
    let run = circling_pair(STEPS, 9);
    // Round-robin in half-second chunks, inside the 1 s reorder window; the last one flushes.
    for k in (0..STEPS).step_by(4) {
        for (r, (steps, _)) in run.iter().enumerate() {
            let r = c
                .post_robot_steps(
                    &id,
                    NAMES[r],
                    &RobotStepsRequest {
                        steps: steps[k..k + 4].to_vec(),
                        flush: k + 4 == STEPS && r == 1,
                    },
                )
                .await
                .expect("accepted");
            assert!(r.steps.iter().all(|s| s.status != StepStatusDto::Duplicate));
        }
    }

    // /state: the robots, then each robot's ring of clones under its own name, then the map.
    let st = c.get_state(&id, None).await.expect("state");
    let mut want: Vec<String> = Vec::new();
    for name in &NAMES[..2] {
        want.extend(["x", "y", "theta"].map(|a| format!("robot:{name}.{a}")));
    }
    for name in &NAMES[..2] {
        for k in 0..SLOTS {
            want.extend(["x", "y", "theta"].map(|a| format!("robot:{name}.clone{k}.{a}")));
        }
    }
    assert_eq!(st.labels[..want.len()], want[..]);
    assert_eq!(st.labels.len(), want.len() + 2 * 12, "and the 12 landmarks");
    assert!(st.labels[want.len()..].iter().all(|l| l.starts_with('L')));
    assert_eq!(st.mean.len(), st.labels.len());

    let everyone = c.get_smoothed_trajectory(&id).await.expect("smoothed");
    assert_eq!(everyone.poses.len(), 2 * (STEPS + 1));
    for (r, (_, truth)) in run.iter().enumerate() {
        let name = NAMES[r];
        let filtered = c.get_robot_trajectory(&id, name).await.expect("filtered");
        let smoothed = smoothed_robot_trajectory(c, &id, name)
            .await
            .expect("smoothed");
        let (filtered, smoothed) = (filtered.poses, smoothed.poses);
        // Point s is the robot's pose after its step s (point 0 its initial pose).
        assert_eq!(
            filtered.len(),
            STEPS + 1,
            "{name}: its initial pose and steps"
        );
        assert_eq!(smoothed.len(), filtered.len(), "{name}");
        for (s, f) in smoothed.iter().zip(&filtered) {
            assert_eq!(
                (s.index, s.seq, s.stamp),
                (f.index, f.seq, f.stamp),
                "{name}"
            );
            // The session's smoothed route smooths each robot's points the same way.
            let same = everyone.poses.iter().find(|p| p.index == s.index);
            assert_eq!(same, Some(s), "{name}: point {}", s.index);
        }
        // The newest point is carried to the live pose, which the other robot's later steps
        // (its sightings of this one, the shared landmarks) may have moved since.
        let pose = c.get_robot_pose(&id, name).await.expect("pose");
        let last = smoothed.last().unwrap();
        assert!(
            (last.x - pose.x).abs() < 1e-9
                && (last.y - pose.y).abs() < 1e-9
                && wrap_angle(last.theta - pose.theta).abs() < 1e-9,
            "{name}: {last:?} vs {pose:?}"
        );
        // Keyframe j (at step 8 j) went to slot j mod 5 (slot 0 held the initial pose): the
        // 5 newest, 31 to 35, are this robot's clones in /state, and each is exactly the
        // smoothed point of its step.
        let newest = STEPS / EVERY;
        for j in newest + 1 - SLOTS..=newest {
            let o = 3 * 2 + 3 * (r * SLOTS + j % SLOTS);
            let p = &smoothed[j * EVERY];
            let clone = (st.mean[o], st.mean[o + 1], st.mean[o + 2]);
            assert!(
                (p.x - clone.0).abs() < 1e-12
                    && (p.y - clone.1).abs() < 1e-12
                    && wrap_angle(p.theta - clone.2).abs() < 1e-12,
                "{name}: keyframe {j} in {}: {clone:?}, smoothed {p:?}",
                st.labels[o]
            );
        }
        // The smoother moved the path by more than rounding, and by no more than a few of the
        // filter's own errors: both estimates are near the truth, so near each other
        // (|S − F| ≤ |S − T| + |F − T|; measured 0.9 ATEs for r1, 2.1 for r2).
        let err = |p: &TrajectoryPointDto, t: &Pose2| (p.x - t.x).hypot(p.y - t.y);
        let rmse = |e: &[f64]| (e.iter().map(|e| e * e).sum::<f64>() / e.len() as f64).sqrt();
        let errors = |path: &[TrajectoryPointDto]| -> Vec<f64> {
            path[1..]
                .iter()
                .zip(truth)
                .map(|(p, t)| err(p, t))
                .collect()
        };
        let (err_f, err_s) = (errors(&filtered), errors(&smoothed));
        let ate_f = rmse(&err_f);
        let most = smoothed
            .iter()
            .zip(&filtered)
            .map(|(s, f)| (s.x - f.x).hypot(s.y - f.y))
            .fold(0.0, f64::max);
        assert!(
            most > 1e-3,
            "{name}: the smoother moved nothing ({most:e} m)"
        );
        assert!(
            most < 5.0 * ate_f,
            "{name}: the smoother moved a pose by {most} m; the filter's ATE is {ate_f} m"
        );
        // At the keyframes the smoothed pose is the clone's estimate given every later
        // sighting: closer to the truth than the filter was then (measured: r1 1.57 → 1.45 cm,
        // r2 1.98 → 1.30 cm). Between keyframes the path follows the filter's relative motion,
        // which, with sightings at every step, carries corrections the keyframes already hold,
        // so the whole path need not improve (here r1's does not: 1.61 → 1.74 cm).
        let at_keyframes = |e: &[f64]| {
            let kf: Vec<f64> = (1..=newest).map(|j| e[j * EVERY - 1]).collect();
            rmse(&kf)
        };
        let (kf_f, kf_s) = (at_keyframes(&err_f), at_keyframes(&err_s));
        assert!(
            kf_s < kf_f,
            "{name}: smoothed keyframes {kf_s} m from the truth, filtered {kf_f} m"
        );
    }
}

/// The state's size is bounded as a whole, not only by `max_landmarks`: robots and their
/// keyframe clones count too, so one request cannot ask for a covariance of gigabytes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_state_too_large_for_the_server_is_refused() {
    let s = start(Storage::Memory).await;
    let mut cfg = pair_config(256.0);
    let first = cfg.robots.as_ref().expect("robots")[0].clone();
    // 64 robots keeping 256 keyframes: 64 · (3 + 768) + 2 · 2000 = 53,344 components (23 GB).
    cfg.robots = Some(
        (0..64)
            .map(|k| RobotSpecDto {
                name: format!("r{k}"),
                ..first.clone()
            })
            .collect(),
    );
    let e = s.client.create_session(&cfg).await.expect_err("refused");
    assert_eq!((e.status(), code(&e)), (Some(422), "invalid_config"));
    assert!(e.to_string().contains("53344 components"), "{e}");
    assert!(e.to_string().contains("at most 20003"), "{e}");
    assert_eq!(s.client.list_sessions().await.expect("list").count, 0);
    // Two of them are well within it.
    let ok = pair_config(256.0);
    s.client.create_session(&ok).await.expect("two robots");
    s.stop().await;
}
