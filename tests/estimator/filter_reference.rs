//! The fast filter against a naive dense reference: full-width Jacobians multiplied through P.
//!
//! The reference is written from the book's equations (Table 10.1) with `n × n` products and the
//! Joseph form, independent of the filter's sparse O(n²) algebra. Both use the same model
//! functions, whose Jacobians are themselves checked against finite differences.

use crate::support;

use nalgebra::{DMatrix, DVector, Matrix3};
use slamd::slam::*;
use support::TestRng;

/// A filter's configuration and its robot's model.
pub(crate) fn config(
    model: MotionModel,
    signature: SignatureMode,
    update: UpdateOrder,
) -> (FilterConfig, RobotModel) {
    let robot = RobotModel {
        motion: model,
        motion_noise: MotionNoise {
            alphas: [0.05, 0.01, 0.02, 0.05],
            pose_noise: Matrix3::from_diagonal(&nalgebra::Vector3::new(0.01, 0.02, 0.003)),
        },
        sensor: SensorModel {
            range_std: 0.2,
            range_std_per_m: 0.0,
            bearing_std: 0.05,
            offset: Pose2::new(0.3, 0.1, 0.05),
        },
        ..RobotModel::default()
    };
    let filter = FilterConfig {
        signature,
        update,
        association: AssociationConfig {
            outlier_gate: 1.0,
            ..Default::default()
        },
        ..Default::default()
    };
    (filter, robot)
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

fn sighting(rng: &mut TestRng, name: &str, sig: bool) -> Observation {
    Observation {
        range: rng.range(1.0, 8.0),
        bearing: rng.range(-3.0, 3.0),
        landmark: Some(name.to_string()),
        signature: sig.then(|| rng.range(0.0, 1.0)),
    }
}

/// A filter with `count` correlated landmarks after a few steps of driving.
fn seeded((cfg, robot): (FilterConfig, RobotModel), count: usize, seed: u64) -> (EkfSlam, TestRng) {
    let mut rng = TestRng::seeded(seed);
    let sig = matches!(cfg.signature, SignatureMode::State { .. });
    let model = robot.motion;
    let mut f = EkfSlam::new(
        cfg.clone(),
        &[(
            robot,
            Pose2::new(0.5, -0.2, 0.3),
            Matrix3::identity() * 0.01,
        )],
    );
    for k in 0..count {
        let u = control_for(&model, &mut rng);
        let o = sighting(&mut rng, &format!("L{k}"), sig);
        f.step(0, Some(&u), &[o], &[]).unwrap();
        if k > 0 {
            let o = sighting(&mut rng, &format!("L{}", k / 2), sig);
            f.step(0, None, &[o], &[]).unwrap();
        }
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

fn dense_predict(f: &EkfSlam, u: &Control) -> (DVector<f64>, DMatrix<f64>) {
    let n = f.state().dim();
    let robot = f.robot_model(0);
    let step = robot.motion.step(&f.robot_pose(0), u).unwrap();
    let r = robot.motion.noise(&step, u, &robot.motion_noise);
    let mut g = DMatrix::<f64>::identity(n, n);
    let mut fx = DMatrix::<f64>::zeros(n, 3);
    for i in 0..3 {
        fx[(i, i)] = 1.0;
        for j in 0..3 {
            g[(i, j)] = step.g[(i, j)];
        }
    }
    let rr = DMatrix::from_fn(3, 3, |i, j| r[(i, j)]);
    let p = cov(f);
    let p_new = &g * p * g.transpose() + &fx * rr * fx.transpose();
    let mut x = mean(f);
    x[0] = step.pose.x;
    x[1] = step.pose.y;
    x[2] = step.pose.theta;
    (x, p_new)
}

/// Stacked dense EKF update with full-width H and the Joseph form.
fn dense_update(f: &EkfSlam, obs: &[Observation]) -> (DVector<f64>, DMatrix<f64>) {
    let n = f.state().dim();
    let cfg = f.config();
    let robot = f.robot_model(0);
    let sig_std = match cfg.signature {
        SignatureMode::State { std } => Some(std),
        _ => None,
    };
    let kz = if sig_std.is_some() { 3 } else { 2 };
    let k = kz * obs.len();
    let x = mean(f);
    let p = cov(f);
    let mut h = DMatrix::<f64>::zeros(k, n);
    let mut nu = DVector::<f64>::zeros(k);
    let mut q = DMatrix::<f64>::zeros(k, k);
    for (i, o) in obs.iter().enumerate() {
        let slot = f.slot(o.landmark.as_deref().unwrap()).unwrap();
        let off = f.layout().landmark(slot);
        let pred = robot
            .sensor
            .predict(&f.robot_pose(0), &f.landmark_position(slot))
            .unwrap();
        let b = kz * i;
        nu[b] = o.range - pred.z[0];
        nu[b + 1] = wrap_angle(o.bearing - pred.z[1]);
        q[(b, b)] = (robot.sensor.range_std + robot.sensor.range_std_per_m * pred.z[0]).powi(2);
        q[(b + 1, b + 1)] = robot.sensor.bearing_std.powi(2);
        for r in 0..2 {
            for c in 0..3 {
                h[(b + r, c)] = pred.h_robot[(r, c)];
            }
            for c in 0..2 {
                h[(b + r, off + c)] = pred.h_landmark[(r, c)];
            }
        }
        if let Some(std) = sig_std {
            nu[b + 2] = o.signature.unwrap() - x[off + 2];
            q[(b + 2, b + 2)] = std * std;
            h[(b + 2, off + 2)] = 1.0;
        }
    }
    let s = &h * &p * h.transpose() + &q;
    let k_gain = &p * h.transpose() * s.try_inverse().unwrap();
    let mut x_new = &x + &k_gain * nu;
    x_new[2] = wrap_angle(x_new[2]);
    let ikh = DMatrix::<f64>::identity(n, n) - &k_gain * &h;
    let p_new = &ikh * &p * ikh.transpose() + &k_gain * q * k_gain.transpose();
    (x_new, p_new)
}

fn dense_augment(f: &EkfSlam, o: &Observation) -> (DVector<f64>, DMatrix<f64>) {
    let n = f.state().dim();
    let cfg = f.config();
    let robot = f.robot_model(0);
    let placed = robot.sensor.place(&f.robot_pose(0), o.range, o.bearing);
    let sig_std = match cfg.signature {
        SignatureMode::State { std } => Some(std),
        _ => None,
    };
    let d = if sig_std.is_some() { 3 } else { 2 };
    // J maps (x, z) to (x, m): identity on x, then the inverse model's rows.
    let mut j = DMatrix::<f64>::zeros(n + d, n + d);
    for i in 0..n {
        j[(i, i)] = 1.0;
    }
    for r in 0..2 {
        for c in 0..3 {
            j[(n + r, c)] = placed.g_robot[(r, c)];
        }
        for c in 0..2 {
            j[(n + r, n + c)] = placed.g_z[(r, c)];
        }
    }
    let mut big = DMatrix::<f64>::zeros(n + d, n + d);
    big.view_mut((0, 0), (n, n)).copy_from(&cov(f));
    big[(n, n)] = (robot.sensor.range_std + robot.sensor.range_std_per_m * o.range).powi(2);
    big[(n + 1, n + 1)] = robot.sensor.bearing_std.powi(2);
    if let Some(std) = sig_std {
        j[(n + 2, n + 2)] = 1.0;
        big[(n + 2, n + 2)] = std * std;
    }
    let p_new = &j * big * j.transpose();
    let mut x = mean(f).resize_vertically(n + d, 0.0);
    x[n] = placed.m.x;
    x[n + 1] = placed.m.y;
    if sig_std.is_some() {
        x[n + 2] = o.signature.unwrap();
    }
    (x, p_new)
}

fn models() -> Vec<MotionModel> {
    vec![
        MotionModel::Velocity,
        MotionModel::Odometry,
        MotionModel::Ackermann(AckermannGeometry {
            wheelbase: 2.83,
            encoder_offset: 0.76,
        }),
    ]
}

#[test]
fn prediction_matches_dense_reference() {
    for (mi, model) in models().into_iter().enumerate() {
        for seed in 0..5 {
            let (cfg, robot) = config(model, SignatureMode::Ignore, UpdateOrder::Sequential);
            let (mut f, mut rng) = seeded((cfg, robot), 6, seed * 10 + mi as u64);
            let u = control_for(&model, &mut rng);
            let (x_ref, p_ref) = dense_predict(&f, &u);
            f.predict(0, &u).unwrap();
            assert_vec(&mean(&f), &x_ref, 1e-12, "predict mean");
            assert_close(&cov(&f), &p_ref, 1e-9, "predict covariance");
        }
    }
}

#[test]
fn single_sighting_update_matches_dense_reference() {
    for seed in 0..10 {
        let (cfg, robot) = config(
            MotionModel::Velocity,
            SignatureMode::Ignore,
            UpdateOrder::Sequential,
        );
        let (mut f, mut rng) = seeded((cfg, robot), 7, 100 + seed);
        let o = sighting(&mut rng, &format!("L{}", seed % 7), false);
        let (x_ref, p_ref) = dense_update(&f, std::slice::from_ref(&o));
        let rep = f.step(0, None, &[o], &[]).unwrap();
        assert_eq!(rep.outcomes[0].status, SightingStatus::Updated);
        assert_vec(&mean(&f), &x_ref, 1e-9, "update mean");
        assert_close(&cov(&f), &p_ref, 1e-9, "update covariance");
    }
}

#[test]
fn sequential_step_matches_dense_updates_in_order() {
    let (cfg, robot) = config(
        MotionModel::Odometry,
        SignatureMode::Ignore,
        UpdateOrder::Sequential,
    );
    let (mut f, mut rng) = seeded((cfg, robot), 8, 7);
    let obs: Vec<Observation> = [3, 1, 5, 1]
        .iter()
        .map(|k| sighting(&mut rng, &format!("L{k}"), false))
        .collect();
    let mut reference = f.clone();
    for o in &obs {
        let (x, p) = dense_update(&reference, std::slice::from_ref(o));
        reference = overwrite(reference, &x, &p);
    }
    f.step(0, None, &obs, &[]).unwrap();
    assert_vec(&mean(&f), &mean(&reference), 1e-9, "sequential mean");
    assert_close(&cov(&f), &cov(&reference), 1e-9, "sequential covariance");
}

/// A filter whose state is replaced by a reference result (same landmarks, same order).
fn overwrite(f: EkfSlam, x: &DVector<f64>, p: &DMatrix<f64>) -> EkfSlam {
    let mut g = f;
    g.replace_state(GaussianState::new(x.as_slice().to_vec(), p));
    g
}

#[test]
fn joint_step_matches_dense_stacked_update() {
    for seed in 0..5 {
        let (cfg, robot) = config(
            MotionModel::Velocity,
            SignatureMode::Ignore,
            UpdateOrder::Joint,
        );
        let (mut f, mut rng) = seeded((cfg, robot), 10, 300 + seed);
        let obs: Vec<Observation> = [0, 4, 9, 2, 4]
            .iter()
            .map(|k| sighting(&mut rng, &format!("L{k}"), false))
            .collect();
        let (x_ref, p_ref) = dense_update(&f, &obs);
        let rep = f.step(0, None, &obs, &[]).unwrap();
        assert!(rep
            .outcomes
            .iter()
            .all(|o| o.status == SightingStatus::Updated));
        assert_eq!(rep.joint_nis.unwrap().1, 10);
        assert_vec(&mean(&f), &x_ref, 1e-9, "joint mean");
        assert_close(&cov(&f), &p_ref, 1e-9, "joint covariance");
    }
}

#[test]
fn signature_state_update_and_augment_match_dense_reference() {
    for update in [UpdateOrder::Sequential, UpdateOrder::Joint] {
        let (cfg, robot) = config(
            MotionModel::Velocity,
            SignatureMode::State { std: 0.1 },
            update,
        );
        let (mut f, mut rng) = seeded((cfg, robot), 5, 42);
        assert_eq!(f.state().dim(), 3 + 3 * 5);
        let o = sighting(&mut rng, "L2", true);
        let (x_ref, p_ref) = dense_update(&f, std::slice::from_ref(&o));
        f.step(0, None, &[o], &[]).unwrap();
        assert_vec(&mean(&f), &x_ref, 1e-9, "signature mean");
        assert_close(&cov(&f), &p_ref, 1e-9, "signature covariance");
        let o = sighting(&mut rng, "new", true);
        let (x_ref, p_ref) = dense_augment(&f, &o);
        f.step(0, None, &[o], &[]).unwrap();
        assert_vec(&mean(&f), &x_ref, 1e-12, "signature augment mean");
        assert_close(&cov(&f), &p_ref, 1e-9, "signature augment covariance");
    }
}

#[test]
fn augmentation_matches_dense_reference_and_does_not_double_count() {
    let (cfg, robot) = config(
        MotionModel::Velocity,
        SignatureMode::Ignore,
        UpdateOrder::Sequential,
    );
    let (mut f, mut rng) = seeded((cfg, robot), 6, 5);
    let o = sighting(&mut rng, "fresh", false);
    let (x_ref, p_ref) = dense_augment(&f, &o);
    let rep = f.step(0, None, &[o], &[]).unwrap();
    assert_eq!(rep.outcomes[0].status, SightingStatus::Created);
    assert_eq!(
        rep.outcomes[0].nis, None,
        "the initialising sighting is not an update"
    );
    assert_vec(&mean(&f), &x_ref, 1e-12, "augment mean");
    assert_close(&cov(&f), &p_ref, 1e-12, "augment covariance");
}

#[test]
fn removal_compacts_mean_and_covariance() {
    let (cfg, robot) = config(
        MotionModel::Velocity,
        SignatureMode::Ignore,
        UpdateOrder::Sequential,
    );
    let (mut f, _) = seeded((cfg, robot), 6, 9);
    let x = mean(&f);
    let p = cov(&f);
    let off = f.layout().landmark(f.slot("L2").unwrap());
    assert!(f.remove_landmark("L2"));
    let keep: Vec<usize> = (0..x.len()).filter(|&i| i != off && i != off + 1).collect();
    let x_ref = DVector::from_iterator(keep.len(), keep.iter().map(|&i| x[i]));
    let p_ref = DMatrix::from_fn(keep.len(), keep.len(), |r, c| p[(keep[r], keep[c])]);
    assert_eq!(mean(&f), x_ref);
    assert_eq!(cov(&f), p_ref);
    assert_eq!(f.slot("L3"), Some(2));
    assert_eq!(f.slot("L2"), None);
    assert!(!f.remove_landmark("L2"));
}

#[test]
fn landmark_behind_robot_is_updated_across_the_wrap() {
    let (cfg, robot) = config(
        MotionModel::Velocity,
        SignatureMode::Ignore,
        UpdateOrder::Sequential,
    );
    let mut f = EkfSlam::new(
        cfg.clone(),
        &[(robot, Pose2::default(), Matrix3::identity() * 1e-4)],
    );
    let sensor = f.robot_model(0).sensor;
    // Place a landmark straight behind the sensor, then observe it from just across ±π.
    f.step(
        0,
        None,
        &[Observation::known(4.0, std::f64::consts::PI - 0.01, "B")],
        &[],
    )
    .unwrap();
    let pred = sensor
        .predict(&f.robot_pose(0), &f.landmark_position(0))
        .unwrap();
    assert!(pred.z[1] > 3.0);
    let rep = f
        .step(
            0,
            None,
            &[Observation::known(4.0, -std::f64::consts::PI + 0.01, "B")],
            &[],
        )
        .unwrap();
    let out = &rep.outcomes[0];
    assert_eq!(out.status, SightingStatus::Updated);
    // The innovation is 0.02 rad, not ≈ 2π: NIS of order (0.02/0.05)² ≈ 0.16 at most.
    assert!(out.nis.unwrap() < 1.0, "nis {:?}", out.nis);
    assert!(f.robot_pose(0).theta.abs() < 0.05);
}

#[test]
fn outlier_is_rejected_and_leaves_state_bit_identical() {
    let (mut cfg, robot) = config(
        MotionModel::Velocity,
        SignatureMode::Ignore,
        UpdateOrder::Sequential,
    );
    cfg.association.outlier_gate = 0.9999;
    let f0 = {
        let mut f = EkfSlam::new(
            cfg.clone(),
            &[(robot, Pose2::default(), Matrix3::identity() * 1e-4)],
        );
        f.step(0, None, &[Observation::known(5.0, 0.3, "A")], &[])
            .unwrap();
        f
    };
    for update in [UpdateOrder::Sequential, UpdateOrder::Joint] {
        let mut f = f0.clone();
        f.set_update_order(update);
        let before = (mean(&f), cov(&f));
        // A misread barcode: the bearing is π away from where "A" is.
        let rep = f
            .step(0, None, &[Observation::known(5.0, 0.3 - 3.1, "A")], &[])
            .unwrap();
        assert_eq!(rep.outcomes[0].status, SightingStatus::Rejected);
        assert_eq!(rep.outcomes[0].reason, Some(RejectReason::OutlierGate));
        assert!(rep.outcomes[0].nis.unwrap() > 18.42);
        assert_eq!((mean(&f), cov(&f)), before);
        assert_eq!(f.stats().rejected_outlier, 1);
    }
}

#[test]
fn non_positive_definite_innovation_is_refused_with_state_untouched() {
    let (cfg, mut robot) = config(
        MotionModel::Velocity,
        SignatureMode::Ignore,
        UpdateOrder::Sequential,
    );
    robot.sensor.range_std = 0.0;
    robot.sensor.bearing_std = 0.0;
    robot.motion_noise = MotionNoise::default();
    let mut f = EkfSlam::new(cfg.clone(), &[(robot, Pose2::default(), Matrix3::zeros())]);
    f.step(0, None, &[Observation::known(3.0, 0.2, "A")], &[])
        .unwrap();
    let before = (mean(&f), cov(&f));
    let rep = f
        .step(0, None, &[Observation::known(3.1, 0.2, "A")], &[])
        .unwrap();
    assert_eq!(rep.outcomes[0].status, SightingStatus::Rejected);
    assert_eq!(
        rep.outcomes[0].reason,
        Some(RejectReason::NotPositiveDefinite)
    );
    assert_eq!((mean(&f), cov(&f)), before);
}

#[test]
fn invalid_input_is_a_typed_error_and_changes_nothing() {
    let (cfg, robot) = config(
        MotionModel::Velocity,
        SignatureMode::Ignore,
        UpdateOrder::Sequential,
    );
    let (mut f, _) = seeded((cfg, robot), 3, 1);
    let before = (mean(&f), cov(&f));
    let u = Control::Velocity {
        v: 1.0,
        w: 0.1,
        dt: 0.1,
    };
    let good = Observation::known(2.0, 0.1, "L0");
    let cases: Vec<(Option<Control>, Vec<Observation>)> = vec![
        (
            Some(Control::Velocity {
                v: 1.0,
                w: 0.0,
                dt: -0.1,
            }),
            vec![],
        ),
        (
            Some(u),
            vec![good.clone(), Observation::known(-1.0, 0.0, "L1")],
        ),
        (
            Some(u),
            vec![good.clone(), Observation::known(f64::NAN, 0.0, "L1")],
        ),
        (Some(u), vec![good.clone(), Observation::unknown(1.0, 0.0)]),
        (
            Some(Control::Odometry {
                rot1: 0.0,
                trans: 1.0,
                rot2: 0.0,
                dt: 0.1,
            }),
            vec![good],
        ),
    ];
    for (c, obs) in cases {
        assert!(f.step(0, c.as_ref(), &obs, &[]).is_err());
        assert_eq!((mean(&f), cov(&f)), before);
    }
}

#[test]
fn max_landmarks_is_checked_before_anything_changes() {
    let (mut cfg, robot) = config(
        MotionModel::Velocity,
        SignatureMode::Ignore,
        UpdateOrder::Sequential,
    );
    cfg.landmarks.max_landmarks = 3;
    let (mut f, _) = seeded((cfg, robot), 2, 1);
    let before = (mean(&f), cov(&f));
    let obs = vec![
        Observation::known(2.0, 0.1, "L0"),
        Observation::known(2.0, 0.5, "x"),
        Observation::known(2.0, 0.9, "y"),
    ];
    assert_eq!(
        f.step(0, None, &obs, &[]),
        Err(InputError::TooManyLandmarks { would: 4, limit: 3 })
    );
    assert_eq!((mean(&f), cov(&f)), before);
}

#[test]
fn memory_is_one_covariance_plus_linear_terms() {
    let (mut cfg, robot) = config(
        MotionModel::Velocity,
        SignatureMode::Ignore,
        UpdateOrder::Sequential,
    );
    cfg.landmarks.max_landmarks = usize::MAX;
    let mut f = EkfSlam::new(
        cfg.clone(),
        &[(robot, Pose2::default(), Matrix3::identity() * 0.01)],
    );
    for k in 0..1000 {
        let o = Observation::known(
            3.0 + (k % 7) as f64,
            (k as f64 * 0.7) % 3.0,
            format!("L{k}"),
        );
        f.step(0, None, &[o], &[]).unwrap();
        let n = f.state().dim();
        // One n×n buffer with at most the growth slack (1/8 of the size, 16 columns minimum).
        let cap = ((n as f64) * 1.125).ceil() as usize + 16;
        assert!(f.state().covariance_bytes() <= 8 * cap * cap, "n={n}");
    }
    let n = f.state().dim();
    assert!(f.state().covariance_bytes() as f64 <= 1.3 * 8.0 * (n * n) as f64);
}

#[test]
fn range_dependent_noise_matches_dense_reference() {
    for (seed, update) in [
        (0, UpdateOrder::Sequential),
        (1, UpdateOrder::Joint),
        (2, UpdateOrder::Sequential),
    ] {
        let (cfg, mut robot) = config(MotionModel::Velocity, SignatureMode::Ignore, update);
        robot.sensor.range_std = 0.03;
        robot.sensor.range_std_per_m = 0.08;
        let (mut f, mut rng) = seeded((cfg, robot), 8, 700 + seed);
        // Near and far sightings, so that σr differs by a factor of several between them.
        let mut obs: Vec<Observation> = [1, 6]
            .iter()
            .map(|k| sighting(&mut rng, &format!("L{k}"), false))
            .collect();
        obs[0].range = 0.8;
        obs[1].range = 7.5;
        let (x_ref, p_ref) = if update == UpdateOrder::Joint {
            dense_update(&f, &obs)
        } else {
            let mut r = f.clone();
            for o in &obs {
                let (x, p) = dense_update(&r, std::slice::from_ref(o));
                r = overwrite(r, &x, &p);
            }
            (mean(&r), cov(&r))
        };
        f.step(0, None, &obs, &[]).unwrap();
        assert_vec(&mean(&f), &x_ref, 1e-9, "range-dependent update mean");
        assert_close(&cov(&f), &p_ref, 1e-9, "range-dependent update covariance");
        // A new landmark takes σr at the measured range.
        let o = Observation::known(6.0, 0.4, "new");
        let (x_ref, p_ref) = dense_augment(&f, &o);
        f.step(0, None, &[o], &[]).unwrap();
        assert_vec(&mean(&f), &x_ref, 1e-12, "range-dependent augment mean");
        assert_close(&cov(&f), &p_ref, 1e-9, "range-dependent augment covariance");
    }
}

/// The damped iterated EKF update written out full width: every iteration relinearises the
/// whole state and multiplies through the dense P; a step is the largest of 1, ½, ¼, … of the
/// Gauss-Newton step (Bell & Cathey 1993) that lowers the MAP cost over the whole state (P⁻¹
/// dense). P is updated once in the Joseph form, with `H` at the answer and the innovation
/// whose gain reaches it. `R` is taken at the prior's predicted range, and the iteration stops
/// on the step in the robot and landmark components, as the filter does.
fn dense_iterated_update(f: &EkfSlam, o: &Observation) -> (DVector<f64>, DMatrix<f64>) {
    dense_iteration(f, o, true)
}

/// [`dense_iterated_update`], or with `damped` false the book's iteration, every
/// Gauss-Newton step taken whole.
fn dense_iteration(f: &EkfSlam, o: &Observation, damped: bool) -> (DVector<f64>, DMatrix<f64>) {
    let n = f.state().dim();
    let robot = f.robot_model(0);
    let slot = f.slot(o.landmark.as_deref().unwrap()).unwrap();
    let off = f.layout().landmark(slot);
    let prior = mean(f);
    let p = cov(f);
    let p_inv = p.clone().try_inverse().unwrap();
    let r0 = robot
        .sensor
        .predict(&f.robot_pose(0), &f.landmark_position(slot))
        .unwrap()
        .z[0];
    let q = DMatrix::from_diagonal(&DVector::from_vec(vec![
        (robot.sensor.range_std + robot.sensor.range_std_per_m * r0).powi(2),
        robot.sensor.bearing_std.powi(2),
    ]));
    let q_inv = q.clone().try_inverse().unwrap();
    let wrapped = |mut d: DVector<f64>| {
        d[2] = wrap_angle(d[2]);
        d
    };
    // h(x) and H(x), full width.
    let model = |x: &DVector<f64>| {
        let pose = Pose2::new(x[0], x[1], x[2]);
        let m = nalgebra::Vector2::new(x[off], x[off + 1]);
        let pred = robot.sensor.predict(&pose, &m).unwrap();
        let mut h = DMatrix::<f64>::zeros(2, n);
        for r in 0..2 {
            for c in 0..3 {
                h[(r, c)] = pred.h_robot[(r, c)];
            }
            for c in 0..2 {
                h[(r, off + c)] = pred.h_landmark[(r, c)];
            }
        }
        (pred.z, h)
    };
    let cost = |x: &DVector<f64>| {
        let dx = wrapped(x - &prior);
        let z = model(x).0;
        let dz = DVector::from_vec(vec![o.range - z[0], wrap_angle(o.bearing - z[1])]);
        dx.dot(&(&p_inv * &dx)) + dz.dot(&(&q_inv * &dz))
    };
    let mut x = prior.clone();
    for _ in 0..IEKF_MAX_ITERATIONS {
        let (z, h) = model(&x);
        let hdx = &h * wrapped(&prior - &x);
        let nu = DVector::from_vec(vec![
            o.range - z[0] - hdx[0],
            wrap_angle(o.bearing - z[1] - hdx[1]),
        ]);
        let k = &p * h.transpose() * (&h * &p * h.transpose() + &q).try_inverse().unwrap();
        let step = wrapped(&prior + &k * nu - &x);
        let (j, mut alpha) = (cost(&x), 1.0);
        let mut taken = None;
        for _ in 0..=IEKF_MAX_HALVINGS {
            let next = wrapped(&x + &step * alpha);
            if !damped || cost(&next) < j {
                taken = Some(next);
                break;
            }
            alpha *= 0.5;
        }
        let Some(next) = taken else { break };
        let moved = [0, 1, 2, off, off + 1]
            .iter()
            .map(|&i| (step[i] * alpha).abs())
            .fold(0.0, f64::max);
        x = next;
        if moved < IEKF_TOLERANCE {
            break;
        }
    }
    let h = model(&x).1;
    let hph = &h * &p * h.transpose();
    let s = &hph + &q;
    let nu = &s * hph.try_inverse().unwrap() * (&h * wrapped(&x - &prior));
    let k = &p * h.transpose() * s.try_inverse().unwrap();
    let x_new = wrapped(&prior + &k * nu);
    let ikh = DMatrix::<f64>::identity(n, n) - &k * &h;
    let p_new = &ikh * &p * ikh.transpose() + &k * q * k.transpose();
    (x_new, p_new)
}

#[test]
fn iterated_update_matches_dense_iterated_reference() {
    let mut moved = 0;
    for seed in 0..10 {
        let (cfg, robot) = config(
            MotionModel::Velocity,
            SignatureMode::Ignore,
            UpdateOrder::Iterated,
        );
        let (mut f, mut rng) = seeded((cfg, robot), 7, 800 + seed);
        let o = sighting(&mut rng, &format!("L{}", seed % 7), false);
        let (x_ref, p_ref) = dense_iterated_update(&f, &o);
        let (x_ekf, _) = dense_update(&f, std::slice::from_ref(&o));
        let rep = f.step(0, None, &[o], &[]).unwrap();
        assert_eq!(rep.outcomes[0].status, SightingStatus::Updated);
        assert_vec(&mean(&f), &x_ref, 1e-9, "iterated mean");
        assert_close(&cov(&f), &p_ref, 1e-9, "iterated covariance");
        if (&x_ref - &x_ekf).amax() > 1e-4 {
            moved += 1;
        }
    }
    // The reference cases are nonlinear enough for the iterations to matter.
    assert!(
        moved >= 5,
        "only {moved} of 10 updates moved beyond the EKF's"
    );
}

/// `½|x − x̄|²_P⁻¹ + ½|z − h(x)|²_R⁻¹` over the full state, angles wrapped.
fn map_cost(f0: &EkfSlam, o: &Observation, r: &DMatrix<f64>, x: &DVector<f64>) -> f64 {
    let slot = f0.slot(o.landmark.as_deref().unwrap()).unwrap();
    let off = f0.layout().landmark(slot);
    let mut dx = x - mean(f0);
    dx[2] = wrap_angle(dx[2]);
    let pinv = cov(f0).try_inverse().unwrap();
    let pose = Pose2::new(x[0], x[1], x[2]);
    let z = f0
        .robot_model(0)
        .sensor
        .predict(&pose, &nalgebra::Vector2::new(x[off], x[off + 1]))
        .unwrap()
        .z;
    let nu = DVector::from_vec(vec![o.range - z[0], wrap_angle(o.bearing - z[1])]);
    0.5 * (dx.dot(&(&pinv * &dx)) + nu.dot(&(r.clone().try_inverse().unwrap() * &nu)))
}

fn fd_gradient(cost: impl Fn(&DVector<f64>) -> f64, x: &DVector<f64>) -> DVector<f64> {
    let h = 1e-6;
    DVector::from_fn(x.len(), |i, _| {
        let (mut a, mut b) = (x.clone(), x.clone());
        a[i] += h;
        b[i] -= h;
        (cost(&a) - cost(&b)) / (2.0 * h)
    })
}

/// Independent of any Jacobian in the filter: the iterated update's mean is a stationary point
/// of the MAP cost of prior and sighting (gradient by finite differences), which the EKF's
/// mean is not when the heading is uncertain and the landmark far.
#[test]
fn iterated_update_reaches_the_map_estimate() {
    let (cfg, mut robot) = config(
        MotionModel::Velocity,
        SignatureMode::Ignore,
        UpdateOrder::Iterated,
    );
    robot.sensor.offset = Pose2::default();
    robot.sensor.range_std = 0.1;
    robot.sensor.bearing_std = 0.01;
    let mut f0 = EkfSlam::new(
        cfg.clone(),
        &[(
            robot,
            Pose2::new(0.0, 0.0, 0.0),
            Matrix3::from_diagonal(&nalgebra::Vector3::new(0.04, 0.04, 0.09)),
        )],
    );
    f0.step(0, None, &[Observation::known(6.0, 0.1, "A")], &[])
        .unwrap();
    // Decorrelate robot and landmark as a drive away and back would: a fresh pose prior.
    let mut p = cov(&f0);
    for i in 0..3 {
        for j in 3..5 {
            p[(i, j)] = 0.0;
            p[(j, i)] = 0.0;
        }
    }
    let x0 = mean(&f0);
    let f0 = overwrite(f0, &x0, &p);
    // Seen again from the same spot but 0.4 rad further left: the heading was 0.4 rad off.
    let o = Observation::known(6.2, 0.5, "A");
    let r = DMatrix::from_diagonal(&DVector::from_vec(vec![0.1f64.powi(2), 0.01f64.powi(2)]));
    let cost = |x: &DVector<f64>| map_cost(&f0, &o, &r, x);
    let mut iekf = f0.clone();
    iekf.step(0, None, std::slice::from_ref(&o), &[]).unwrap();
    let mut ekf = f0.clone();
    ekf.set_update_order(UpdateOrder::Sequential);
    ekf.step(0, None, std::slice::from_ref(&o), &[]).unwrap();
    let g_iekf = fd_gradient(cost, &mean(&iekf)).amax();
    let g_ekf = fd_gradient(cost, &mean(&ekf)).amax();
    assert!(
        g_iekf < 1e-3 * g_ekf && g_iekf < 1e-2,
        "gradient {g_iekf:e} at the iterated mean, {g_ekf:e} at the EKF's"
    );
    assert!(cost(&mean(&iekf)) < cost(&mean(&ekf)));
}

/// An iterated update is gated on its own cost at the answer, `min J`: for a sighting where
/// `h` is nearly linear over the prior that is the EKF's NIS, and a misread is refused with
/// nothing changed.
#[test]
fn iterated_update_gates_on_its_cost_and_refuses_misreads() {
    let (mut cfg, robot) = config(
        MotionModel::Velocity,
        SignatureMode::Ignore,
        UpdateOrder::Iterated,
    );
    cfg.association.outlier_gate = 0.9999;
    let mut f = EkfSlam::new(
        cfg.clone(),
        &[(robot, Pose2::default(), Matrix3::identity() * 1e-4)],
    );
    f.step(0, None, &[Observation::known(5.0, 0.3, "A")], &[])
        .unwrap();
    let mut ekf = f.clone();
    ekf.set_update_order(UpdateOrder::Sequential);
    let o = Observation::known(5.1, 0.31, "A");
    let r = DMatrix::from_diagonal(&DVector::from_vec(vec![0.2f64.powi(2), 0.05f64.powi(2)]));
    let f0 = f.clone();
    let a = f.step(0, None, std::slice::from_ref(&o), &[]).unwrap();
    let b = ekf.step(0, None, std::slice::from_ref(&o), &[]).unwrap();
    let (nis_iekf, nis_ekf) = (a.outcomes[0].nis.unwrap(), b.outcomes[0].nis.unwrap());
    assert!(
        (nis_iekf - nis_ekf).abs() < 1e-3 * nis_ekf,
        "iterated NIS {nis_iekf} against the EKF's {nis_ekf}"
    );
    // What is reported is the MAP cost at the answer (the dense reference's, twice its ½).
    let at = 2.0 * map_cost(&f0, &o, &r, &mean(&f));
    assert!(
        (nis_iekf - at).abs() < 1e-6 * at.max(1.0),
        "reported {nis_iekf}, cost at the mean {at}"
    );
    let before = (mean(&f), cov(&f));
    let rep = f
        .step(0, None, &[Observation::known(5.0, 0.3 - 3.1, "A")], &[])
        .unwrap();
    assert_eq!(rep.outcomes[0].reason, Some(RejectReason::OutlierGate));
    assert_eq!((mean(&f), cov(&f)), before);
}

/// A landmark a few decimetres from the robot with its relative position known to a few
/// centimetres: the bearing bends over the prior, and Gauss-Newton undamped overshoots (the
/// state is built from one in a random world, where the undamped iteration threw the robot
/// 5 m). The damped iteration's answer has a lower MAP cost than the prior's, the EKF's and a
/// tenth of the undamped iteration's, and stays within the prior's reach.
#[test]
fn iterated_update_is_damped_where_the_bearing_bends() {
    let (mut cfg, mut robot) = config(
        MotionModel::Velocity,
        SignatureMode::Ignore,
        UpdateOrder::Iterated,
    );
    cfg.association.outlier_gate = 1.0;
    robot.sensor = SensorModel {
        range_std: 0.1,
        bearing_std: 0.02,
        ..SensorModel::default()
    };
    let f0 = EkfSlam::new(cfg, &[(robot, Pose2::default(), Matrix3::identity())]);
    let mut f0 = f0;
    f0.step(0, None, &[Observation::known(1.0, 0.0, "A")], &[])
        .unwrap();
    // Robot and landmark as the random world had them (seed 4, step 166): the robot known to
    // 0.09 m across and 0.3 m along y, the landmark 0.085 m from it, their relative position
    // known to 6-8 cm (P built as the robot's block plus a relative one, so it is positive
    // definite).
    let x = DVector::from_vec(vec![-8.532, 4.955, -2.072, -8.548, 5.039]);
    let pr = Matrix3::new(
        0.0085, 0.0159, -0.0005, //
        0.0159, 0.0884, -0.0048, //
        -0.0005, -0.0048, 0.0004,
    );
    let rel = nalgebra::Matrix2::new(0.004, 0.002, 0.002, 0.0065);
    let mut p = DMatrix::<f64>::zeros(5, 5);
    for i in 0..5 {
        for j in 0..5 {
            let (a, b) = (
                if i >= 3 { i - 3 } else { i },
                if j >= 3 { j - 3 } else { j },
            );
            p[(i, j)] = pr[(a, b)] + if i >= 3 && j >= 3 { rel[(a, b)] } else { 0.0 };
        }
    }
    assert!(p.clone().cholesky().is_some());
    let f0 = overwrite(f0, &x, &p);
    let o = Observation::known(0.309, 0.841, "A");
    let r = DMatrix::from_diagonal(&DVector::from_vec(vec![0.1f64.powi(2), 0.02f64.powi(2)]));
    let cost = |x: &DVector<f64>| map_cost(&f0, &o, &r, x);
    let mut iekf = f0.clone();
    let rep = iekf.step(0, None, std::slice::from_ref(&o), &[]).unwrap();
    assert_eq!(rep.outcomes[0].status, SightingStatus::Updated);
    let mut ekf = f0.clone();
    ekf.set_update_order(UpdateOrder::Sequential);
    ekf.step(0, None, std::slice::from_ref(&o), &[]).unwrap();
    let (j_prior, j_ekf, j_iekf) = (cost(&x), cost(&mean(&ekf)), cost(&mean(&iekf)));
    assert!(
        j_iekf < j_prior && j_iekf < j_ekf,
        "cost: prior {j_prior}, EKF {j_ekf}, iterated {j_iekf}"
    );
    let moved = (mean(&iekf) - &x).rows(0, 2).norm();
    let j_undamped = cost(&dense_iteration(&f0, &o, false).0);
    assert!(
        j_iekf < 0.1 * j_undamped,
        "cost: undamped {j_undamped}, damped {j_iekf}"
    );
    assert!(moved < 0.6, "the robot moved {moved} m (prior σ 0.3 m)");
    let (x_ref, p_ref) = dense_iterated_update(&f0, &o);
    assert_vec(&mean(&iekf), &x_ref, 1e-9, "damped iterated mean");
    assert_close(&cov(&iekf), &p_ref, 1e-9, "damped iterated covariance");
}

/// First-estimates Jacobians: the update of the dense reference with `H` by finite differences
/// of the sensor model at the landmark's first estimate (and the robot's current estimate), the
/// innovation at the current estimate.
fn dense_fej_update(f: &EkfSlam, o: &Observation) -> (DVector<f64>, DMatrix<f64>) {
    let slot = f.slot(o.landmark.as_deref().unwrap()).unwrap();
    let [fx, fy] = f.landmarks()[slot].first_estimate.unwrap();
    dense_update_at(f, o, nalgebra::Vector2::new(fx, fy), |h| h)
}

/// One sighting's dense update (robot 0, a landmark sighting `o`): `H` over the robot's and the
/// landmark's 5 columns by central finite differences of the sensor model with the landmark at
/// `landmark_at` (and the robot at its estimate), passed through `adjust`, then the Joseph form
/// over the full state with the innovation at the current estimate.
pub(crate) fn dense_update_at(
    f: &EkfSlam,
    o: &Observation,
    landmark_at: nalgebra::Vector2<f64>,
    adjust: impl Fn(DMatrix<f64>) -> DMatrix<f64>,
) -> (DVector<f64>, DMatrix<f64>) {
    let n = f.state().dim();
    let robot = f.robot_model(0);
    let slot = f.slot(o.landmark.as_deref().unwrap()).unwrap();
    let off = f.layout().landmark(slot);
    let pose = f.robot_pose(0);
    let z_of = |p: [f64; 5]| {
        robot
            .sensor
            .predict(
                &Pose2::new(p[0], p[1], p[2]),
                &nalgebra::Vector2::new(p[3], p[4]),
            )
            .unwrap()
            .z
    };
    let at = [pose.x, pose.y, pose.theta, landmark_at.x, landmark_at.y];
    let mut hc = DMatrix::<f64>::zeros(2, 5);
    for k in 0..5 {
        let (mut a, mut b) = (at, at);
        a[k] += 1e-6;
        b[k] -= 1e-6;
        let (za, zb) = (z_of(a), z_of(b));
        hc[(0, k)] = (za[0] - zb[0]) / 2e-6;
        hc[(1, k)] = wrap_angle(za[1] - zb[1]) / 2e-6;
    }
    let hc = adjust(hc);
    let mut h = DMatrix::<f64>::zeros(2, n);
    for (k, &c) in [0, 1, 2, off, off + 1].iter().enumerate() {
        h[(0, c)] = hc[(0, k)];
        h[(1, c)] = hc[(1, k)];
    }
    let lm = f.landmark_position(slot);
    let z = z_of([pose.x, pose.y, pose.theta, lm.x, lm.y]);
    let nu = DVector::from_vec(vec![o.range - z[0], wrap_angle(o.bearing - z[1])]);
    let q = DMatrix::from_diagonal(&DVector::from_vec(vec![
        robot.sensor.range_std.powi(2),
        robot.sensor.bearing_std.powi(2),
    ]));
    let p = cov(f);
    let k = &p * h.transpose() * (&h * &p * h.transpose() + &q).try_inverse().unwrap();
    let mut x = mean(f) + &k * nu;
    x[2] = wrap_angle(x[2]);
    let ikh = DMatrix::<f64>::identity(n, n) - &k * &h;
    (x, &ikh * &p * ikh.transpose() + &k * q * k.transpose())
}

#[test]
fn first_estimate_jacobians_match_dense_reference() {
    for seed in 0..10 {
        let (mut cfg, robot) = config(
            MotionModel::Velocity,
            SignatureMode::Ignore,
            UpdateOrder::Sequential,
        );
        cfg.linearization = Linearization::FirstEstimate;
        let (mut f, mut rng) = seeded((cfg, robot), 7, 900 + seed);
        let name = format!("L{}", seed % 7);
        let slot = f.slot(&name).unwrap();
        let [fx, fy] = f.landmarks()[slot].first_estimate.unwrap();
        let moved = (f.landmark_position(slot) - nalgebra::Vector2::new(fx, fy)).norm();
        let o = sighting(&mut rng, &name, false);
        let (x_ref, p_ref) = dense_fej_update(&f, &o);
        f.step(0, None, &[o], &[]).unwrap();
        assert_vec(&mean(&f), &x_ref, 1e-6, "FEJ mean");
        assert_close(&cov(&f), &p_ref, 1e-6, "FEJ covariance");
        // The first estimate stays where the landmark was initialised.
        assert_eq!(f.landmarks()[slot].first_estimate, Some([fx, fy]));
        if seed % 7 < 3 {
            assert!(
                moved > 1e-3,
                "landmark {name} has been updated since its creation"
            );
        }
    }
}

#[test]
fn first_estimate_is_where_the_landmark_was_placed() {
    let (cfg, robot) = config(
        MotionModel::Velocity,
        SignatureMode::Ignore,
        UpdateOrder::Sequential,
    );
    let mut f = EkfSlam::new(
        cfg.clone(),
        &[(robot, Pose2::new(1.0, 2.0, 0.3), Matrix3::identity() * 0.01)],
    );
    f.step(0, None, &[Observation::known(4.0, -0.2, "A")], &[])
        .unwrap();
    let m = f.landmark_position(0);
    assert_eq!(f.landmarks()[0].first_estimate, Some([m.x, m.y]));
}
