//! The multi-robot filter against a naive dense reference: full-width `(3R + 2N)` Jacobians
//! multiplied through P and the Joseph form, written from the book's equations and independent
//! of the filter's sparse algebra. Plus a finite-difference check of the robot-to-robot
//! Jacobian and a simulated two-robot run showing what robot-to-robot sightings buy.

use crate::support;

use nalgebra::{DMatrix, DVector, Matrix3, Vector2, Vector3};
use slamd::slam::*;
use support::TestRng;

fn config() -> FilterConfig {
    FilterConfig {
        association: AssociationConfig {
            outlier_gate: 1.0,
            ..Default::default()
        },
        ..Default::default()
    }
}

/// Three different robots: motion models, noise, sensor offsets and markers all differ.
fn models() -> Vec<RobotModel> {
    let noise = |a: f64| MotionNoise {
        alphas: [0.05 * a, 0.01, 0.02, 0.05 * a],
        pose_noise: Matrix3::from_diagonal(&Vector3::new(0.01, 0.02, 0.003)) * a,
    };
    let sensor = |x: f64, y: f64, t: f64, s: f64| SensorModel {
        range_std: 0.2 * s,
        range_std_per_m: 0.0,
        bearing_std: 0.05 * s,
        offset: Pose2::new(x, y, t),
    };
    vec![
        RobotModel {
            motion: MotionModel::Velocity,
            motion_noise: noise(1.0),
            sensor: sensor(0.3, 0.1, 0.05, 1.0),
            region: SensorRegion::default(),
            marker: Vector2::new(0.1, -0.05),
        },
        RobotModel {
            motion: MotionModel::Odometry,
            motion_noise: noise(2.0),
            sensor: sensor(-0.2, 0.15, -0.1, 0.7),
            region: SensorRegion::default(),
            marker: Vector2::new(-0.2, 0.1),
        },
        RobotModel {
            motion: MotionModel::Ackermann(AckermannGeometry {
                wheelbase: 2.83,
                encoder_offset: 0.76,
            }),
            motion_noise: noise(0.5),
            sensor: sensor(0.5, 0.0, 0.2, 1.5),
            region: SensorRegion::default(),
            marker: Vector2::new(0.0, 0.3),
        },
    ]
}

fn control_for(model: &MotionModel, rng: &mut TestRng) -> Control {
    match model {
        MotionModel::Velocity => Control::Velocity {
            v: rng.range(0.2, 1.5),
            w: rng.range(-0.5, 0.5),
            dt: 0.5,
        },
        MotionModel::Odometry => Control::Odometry {
            rot1: rng.range(-0.2, 0.2),
            trans: rng.range(0.1, 0.6),
            rot2: rng.range(-0.2, 0.2),
            dt: 0.3,
        },
        MotionModel::Ackermann(_) => Control::Ackermann {
            speed: rng.range(1.0, 3.0),
            steer: rng.range(-0.3, 0.3),
            dt: 0.2,
        },
    }
}

fn sighting(rng: &mut TestRng, name: &str) -> Observation {
    Observation::known(rng.range(1.0, 8.0), rng.range(-3.0, 3.0), name)
}

/// Three robots sharing `count` landmarks, correlated by a few steps of each and
/// robot-to-robot sightings.
fn seeded(count: usize, seed: u64) -> (EkfSlam, TestRng) {
    let mut rng = TestRng::seeded(seed);
    let ms = models();
    let init: Vec<_> = ms
        .iter()
        .enumerate()
        .map(|(r, m)| {
            (
                *m,
                Pose2::new(r as f64, -0.5 * r as f64, 0.3 * r as f64),
                Matrix3::identity() * 0.01 * (r + 1) as f64,
            )
        })
        .collect();
    let mut f = EkfSlam::new(config(), &init);
    for k in 0..count {
        let r = k % 3;
        let u = control_for(&ms[r].motion, &mut rng);
        let mut obs = vec![sighting(&mut rng, &format!("L{k}"))];
        if k > 0 {
            obs.push(sighting(&mut rng, &format!("L{}", k / 2)));
        }
        let other = RobotSighting {
            robot: (r + 1) % 3,
            range: rng.range(1.0, 4.0),
            bearing: rng.range(-3.0, 3.0),
        };
        f.step(r, Some(&u), &obs, &[other]).unwrap();
    }
    (f, rng)
}

fn mean(f: &EkfSlam) -> DVector<f64> {
    DVector::from_column_slice(f.state().mean())
}

fn cov(f: &EkfSlam) -> DMatrix<f64> {
    f.state().to_matrix()
}

fn assert_close(a: &DMatrix<f64>, b: &DMatrix<f64>, tol: f64, what: &str) {
    assert_eq!(a.shape(), b.shape(), "{what}: shape");
    let err = (a - b).abs().max();
    let scale = b.abs().max().max(1.0);
    assert!(
        err <= tol * scale,
        "{what}: max error {err:e} (scale {scale})"
    );
}

fn assert_vec(a: &DVector<f64>, b: &DVector<f64>, tol: f64, what: &str) {
    let am = DMatrix::from_column_slice(a.len(), 1, a.as_slice());
    let bm = DMatrix::from_column_slice(b.len(), 1, b.as_slice());
    assert_close(&am, &bm, tol, what);
}

fn wrap_headings(f: &EkfSlam, x: &mut DVector<f64>) {
    for r in 0..f.robot_count() {
        x[3 * r + 2] = wrap_angle(x[3 * r + 2]);
    }
}

/// `F_rᵀ G F_r` as an `n × n` matrix and `F_rᵀ R F_r`: the book's full-width prediction.
fn dense_predict(f: &EkfSlam, r: usize, u: &Control) -> (DVector<f64>, DMatrix<f64>) {
    let n = f.state().dim();
    let m = f.robot_model(r);
    let step = m.motion.step(&f.robot_pose(r), u).unwrap();
    let noise = m.motion.noise(&step, u, &m.motion_noise);
    let o = 3 * r;
    let mut g = DMatrix::<f64>::identity(n, n);
    let mut fx = DMatrix::<f64>::zeros(n, 3);
    for i in 0..3 {
        fx[(o + i, i)] = 1.0;
        for j in 0..3 {
            g[(o + i, o + j)] = step.g[(i, j)];
        }
    }
    let rr = DMatrix::from_fn(3, 3, |i, j| noise[(i, j)]);
    let p_new = &g * cov(f) * g.transpose() + &fx * rr * fx.transpose();
    let mut x = mean(f);
    x[o] = step.pose.x;
    x[o + 1] = step.pose.y;
    x[o + 2] = step.pose.theta;
    (x, p_new)
}

/// One dense EKF update with a full-width `2 × n` H and the Joseph form.
fn dense_update(
    f: &EkfSlam,
    h: &DMatrix<f64>,
    nu: Vector2<f64>,
    sensor: &SensorModel,
) -> (DVector<f64>, DMatrix<f64>) {
    let n = f.state().dim();
    let p = cov(f);
    let q = DMatrix::from_diagonal(&DVector::from_vec(vec![
        sensor.range_std.powi(2),
        sensor.bearing_std.powi(2),
    ]));
    let s = h * &p * h.transpose() + &q;
    let k = &p * h.transpose() * s.try_inverse().unwrap();
    let mut x = mean(f) + &k * DVector::from_column_slice(nu.as_slice());
    wrap_headings(f, &mut x);
    let ikh = DMatrix::<f64>::identity(n, n) - &k * h;
    let p_new = &ikh * &p * ikh.transpose() + &k * q * k.transpose();
    (x, p_new)
}

/// Robot `r`'s sighting of a landmark, densely.
fn dense_landmark_update(f: &EkfSlam, r: usize, o: &Observation) -> (DVector<f64>, DMatrix<f64>) {
    let n = f.state().dim();
    let slot = f.slot(o.landmark.as_deref().unwrap()).unwrap();
    let off = f.layout().landmark(slot);
    let sensor = f.robot_model(r).sensor;
    let pred = sensor
        .predict(&f.robot_pose(r), &f.landmark_position(slot))
        .unwrap();
    let mut h = DMatrix::<f64>::zeros(2, n);
    for i in 0..2 {
        for c in 0..3 {
            h[(i, 3 * r + c)] = pred.h_robot[(i, c)];
        }
        for c in 0..2 {
            h[(i, off + c)] = pred.h_landmark[(i, c)];
        }
    }
    let nu = Vector2::new(o.range - pred.z[0], wrap_angle(o.bearing - pred.z[1]));
    dense_update(f, &h, nu, &sensor)
}

/// The marker of robot `b` in the world, written directly from the pose.
fn marker_world(f: &EkfSlam, b: usize, pose: &Pose2) -> Vector2<f64> {
    let mu = f.robot_model(b).marker;
    let (s, c) = pose.theta.sin_cos();
    Vector2::new(pose.x + c * mu.x - s * mu.y, pose.y + s * mu.x + c * mu.y)
}

/// The robot-to-robot measurement as a function of both poses.
fn robot_z(f: &EkfSlam, a: usize, b: usize, pa: &Pose2, pb: &Pose2) -> Vector2<f64> {
    let m = marker_world(f, b, pb);
    f.robot_model(a).sensor.predict(pa, &m).unwrap().z
}

/// Robot `a`'s sighting of robot `b`, densely, with the Jacobian by central differences of
/// the model itself (so the reference shares no Jacobian code with the filter).
fn dense_robot_update(f: &EkfSlam, a: usize, s: &RobotSighting) -> (DVector<f64>, DMatrix<f64>) {
    let n = f.state().dim();
    let b = s.robot;
    let (pa, pb) = (f.robot_pose(a), f.robot_pose(b));
    let z = robot_z(f, a, b, &pa, &pb);
    let mut h = DMatrix::<f64>::zeros(2, n);
    let e = 1e-6;
    for (who, base) in [(a, pa), (b, pb)] {
        for c in 0..3 {
            let shift = |d: f64| {
                let mut v = [base.x, base.y, base.theta];
                v[c] += d;
                Pose2::new(v[0], v[1], v[2])
            };
            let (zp, zm) = if who == a {
                (
                    robot_z(f, a, b, &shift(e), &pb),
                    robot_z(f, a, b, &shift(-e), &pb),
                )
            } else {
                (
                    robot_z(f, a, b, &pa, &shift(e)),
                    robot_z(f, a, b, &pa, &shift(-e)),
                )
            };
            h[(0, 3 * who + c)] = (zp[0] - zm[0]) / (2.0 * e);
            h[(1, 3 * who + c)] = wrap_angle(zp[1] - zm[1]) / (2.0 * e);
        }
    }
    let nu = Vector2::new(s.range - z[0], wrap_angle(s.bearing - z[1]));
    dense_update(f, &h, nu, &f.robot_model(a).sensor)
}

/// Augmentation from robot `r`'s sighting: `J [P 0; 0 Q] Jᵀ` with J the full Jacobian of
/// `(x, z) ↦ (x, m(x_r, z))`.
fn dense_augment(f: &EkfSlam, r: usize, o: &Observation) -> (DVector<f64>, DMatrix<f64>) {
    let n = f.state().dim();
    let sensor = f.robot_model(r).sensor;
    let placed = sensor.place(&f.robot_pose(r), o.range, o.bearing);
    let mut j = DMatrix::<f64>::zeros(n + 2, n + 2);
    for i in 0..n {
        j[(i, i)] = 1.0;
    }
    for i in 0..2 {
        for c in 0..3 {
            j[(n + i, 3 * r + c)] = placed.g_robot[(i, c)];
        }
        for c in 0..2 {
            j[(n + i, n + c)] = placed.g_z[(i, c)];
        }
    }
    let mut big = DMatrix::<f64>::zeros(n + 2, n + 2);
    big.view_mut((0, 0), (n, n)).copy_from(&cov(f));
    big[(n, n)] = sensor.range_std.powi(2);
    big[(n + 1, n + 1)] = sensor.bearing_std.powi(2);
    let mut x = mean(f).resize_vertically(n + 2, 0.0);
    x[n] = placed.m.x;
    x[n + 1] = placed.m.y;
    (x, &j * big * j.transpose())
}

#[test]
fn prediction_of_each_robot_matches_dense_reference_and_leaves_the_others() {
    for seed in 0..4 {
        for r in 0..3 {
            let (mut f, mut rng) = seeded(8, seed * 3 + r as u64);
            let u = control_for(&f.robot_model(r).motion, &mut rng);
            let (x_ref, p_ref) = dense_predict(&f, r, &u);
            let before = cov(&f);
            f.predict(r, &u).unwrap();
            assert_vec(&mean(&f), &x_ref, 1e-12, "predict mean");
            assert_close(&cov(&f), &p_ref, 1e-9, "predict covariance");
            // Nothing outside robot r's rows and columns moved, bit for bit.
            let after = cov(&f);
            for i in 0..after.nrows() {
                for j in 0..after.ncols() {
                    let mine = (3 * r..3 * r + 3).contains(&i) || (3 * r..3 * r + 3).contains(&j);
                    if !mine {
                        assert_eq!(after[(i, j)], before[(i, j)]);
                    }
                }
            }
        }
    }
}

#[test]
fn landmark_update_by_robot_1_of_3_matches_dense_reference() {
    for seed in 0..8 {
        let (mut f, mut rng) = seeded(9, 100 + seed);
        let o = sighting(&mut rng, &format!("L{}", seed % 9));
        let (x_ref, p_ref) = dense_landmark_update(&f, 1, &o);
        let rep = f.step(1, None, &[o], &[]).unwrap();
        assert_eq!(rep.outcomes[0].status, SightingStatus::Updated);
        assert_vec(&mean(&f), &x_ref, 1e-9, "update mean");
        assert_close(&cov(&f), &p_ref, 1e-9, "update covariance");
    }
}

#[test]
fn robot_to_robot_update_matches_dense_reference() {
    for seed in 0..8 {
        let (mut f, mut rng) = seeded(7, 200 + seed);
        let (a, b) = [(0, 1), (1, 2), (2, 0), (2, 1)][seed as usize % 4];
        let s = RobotSighting {
            robot: b,
            range: rng.range(1.0, 5.0),
            bearing: rng.range(-3.0, 3.0),
        };
        let (x_ref, p_ref) = dense_robot_update(&f, a, &s);
        let rep = f.step(a, None, &[], &[s]).unwrap();
        assert_eq!(rep.robot_outcomes[0].status, SightingStatus::Updated);
        assert!(rep.robot_outcomes[0].nis.is_some());
        // The reference Jacobian is numerical (central differences, error ~1e-10).
        assert_vec(&mean(&f), &x_ref, 1e-6, "robot update mean");
        assert_close(&cov(&f), &p_ref, 1e-6, "robot update covariance");
    }
}

#[test]
fn augmentation_by_a_non_first_robot_matches_dense_reference() {
    for seed in 0..6 {
        let (mut f, mut rng) = seeded(5, 300 + seed);
        let r = 1 + seed as usize % 2;
        let o = sighting(&mut rng, "new");
        let (x_ref, p_ref) = dense_augment(&f, r, &o);
        let rep = f.step(r, None, std::slice::from_ref(&o), &[]).unwrap();
        assert_eq!(rep.outcomes[0].status, SightingStatus::Created);
        assert_vec(&mean(&f), &x_ref, 1e-12, "augment mean");
        assert_close(&cov(&f), &p_ref, 1e-12, "augment covariance");
    }
}

#[test]
fn robot_to_robot_jacobian_matches_finite_differences() {
    let (f, _) = seeded(3, 7);
    for (a, b) in [(0, 1), (1, 0), (2, 1), (0, 2)] {
        let (z, h_a, h_b) = f.predict_robot_sighting(a, b).unwrap();
        let (pa, pb) = (f.robot_pose(a), f.robot_pose(b));
        let z_direct = robot_z(&f, a, b, &pa, &pb);
        assert!((z - z_direct).norm() < 1e-12);
        let e = 1e-6;
        for c in 0..3 {
            let shift = |p: &Pose2, d: f64| {
                let mut v = [p.x, p.y, p.theta];
                v[c] += d;
                Pose2::new(v[0], v[1], v[2])
            };
            let da =
                robot_z(&f, a, b, &shift(&pa, e), &pb) - robot_z(&f, a, b, &shift(&pa, -e), &pb);
            let db =
                robot_z(&f, a, b, &pa, &shift(&pb, e)) - robot_z(&f, a, b, &pa, &shift(&pb, -e));
            for (h, d) in [(&h_a, da), (&h_b, db)] {
                approx::assert_relative_eq!(h[(0, c)], d[0] / (2.0 * e), epsilon = 1e-7);
                approx::assert_relative_eq!(
                    h[(1, c)],
                    wrap_angle(d[1]) / (2.0 * e),
                    epsilon = 1e-7
                );
            }
        }
        // The marker is off-centre, so the target's heading matters.
        assert!(h_b.column(2).norm() > 1e-3);
    }
}

#[test]
fn robot_sightings_of_itself_or_an_unknown_robot_are_refused_and_change_nothing() {
    let (mut f, _) = seeded(4, 9);
    let before = f.snapshot();
    for robot in [1, 3] {
        let s = RobotSighting {
            robot,
            range: 2.0,
            bearing: 0.1,
        };
        let e = f.step(1, None, &[], &[s]).unwrap_err();
        assert!(matches!(e, InputError::BadRobot { .. }), "{e:?}");
    }
    assert_eq!(f.snapshot(), before);
}

/// Two robots on parallel tracks; only robot 0 sees the landmarks near the start, robot 1
/// none at all. With robot-to-robot sightings robot 1 is localised through robot 0 and the
/// map; without them it dead-reckons.
fn two_robot_run(seed: u64, robot_sightings: bool) -> (f64, f64) {
    let mut rng = TestRng::seeded(seed);
    let model = RobotModel {
        motion: MotionModel::Velocity,
        motion_noise: MotionNoise {
            alphas: [0.02, 0.002, 0.002, 0.02],
            pose_noise: Matrix3::zeros(),
        },
        sensor: SensorModel {
            range_std: 0.05,
            range_std_per_m: 0.0,
            bearing_std: 0.01,
            offset: Pose2::default(),
        },
        region: SensorRegion::default(),
        marker: Vector2::zeros(),
    };
    let start = [Pose2::new(0.0, 0.0, 0.0), Pose2::new(0.0, 2.0, 0.0)];
    let init: Vec<_> = start
        .iter()
        .map(|p| (model, *p, Matrix3::identity() * 1e-6))
        .collect();
    let mut f = EkfSlam::new(config(), &init);
    let landmarks: Vec<Vector2<f64>> = (0..8)
        .map(|k| Vector2::new(2.0 * k as f64, -3.0 + (k % 2) as f64))
        .collect();
    let mut truth = start;
    let (v, dt) = (0.5, 0.5);
    let mut err2 = 0.0;
    let mut var = 0.0;
    let steps = 60;
    for k in 0..steps {
        for r in 0..2 {
            let w = 0.02 * ((k as f64) * 0.2 + r as f64).sin();
            let t = truth[r];
            truth[r] = Pose2::new(
                t.x + v * dt * t.theta.cos(),
                t.y + v * dt * t.theta.sin(),
                wrap_angle(t.theta + w * dt),
            );
            // The control as measured: true motion plus noise.
            let u = Control::Velocity {
                v: v + 0.05 * rng.normal(),
                w: w + 0.02 * rng.normal(),
                dt,
            };
            let mut obs = Vec::new();
            if r == 0 {
                for (j, m) in landmarks.iter().enumerate() {
                    let z = model.sensor.predict(&truth[0], m).unwrap().z;
                    if z[0] < 4.0 {
                        obs.push(Observation::known(
                            z[0] + 0.05 * rng.normal(),
                            wrap_angle(z[1] + 0.01 * rng.normal()),
                            format!("m{j}"),
                        ));
                    }
                }
            }
            let mut seen = Vec::new();
            if robot_sightings {
                let other = 1 - r;
                let m = Vector2::new(truth[other].x, truth[other].y);
                let z = model.sensor.predict(&truth[r], &m).unwrap().z;
                seen.push(RobotSighting {
                    robot: other,
                    range: z[0] + 0.05 * rng.normal(),
                    bearing: wrap_angle(z[1] + 0.01 * rng.normal()),
                });
            } else {
                // Same random stream either way.
                rng.normal();
                rng.normal();
            }
            f.step(r, Some(&u), &obs, &seen).unwrap();
        }
        let p = f.robot_pose(1);
        err2 += (p.x - truth[1].x).powi(2) + (p.y - truth[1].y).powi(2);
        let c = f.robot_covariance(1);
        var += c[(0, 0)] + c[(1, 1)];
    }
    ((err2 / steps as f64).sqrt(), var / steps as f64)
}

#[test]
fn robot_to_robot_sightings_reduce_the_unseeing_robots_error_and_covariance() {
    let (mut with_e, mut without_e, mut with_v, mut without_v) = (0.0, 0.0, 0.0, 0.0);
    let seeds = 20;
    for seed in 0..seeds {
        let (e1, v1) = two_robot_run(seed, true);
        let (e0, v0) = two_robot_run(seed, false);
        with_e += e1 / seeds as f64;
        without_e += e0 / seeds as f64;
        with_v += v1 / seeds as f64;
        without_v += v0 / seeds as f64;
    }
    eprintln!(
        "robot 1: RMSE {with_e:.3} m with robot sightings, {without_e:.3} m without; \
         position variance {with_v:.5} m² vs {without_v:.5} m²"
    );
    assert!(
        with_e < 0.6 * without_e,
        "robot 1 RMSE with {with_e:.3} m, without {without_e:.3} m"
    );
    assert!(
        with_v < 0.3 * without_v,
        "robot 1 position variance with {with_v:.4} m², without {without_v:.4} m²"
    );
}
