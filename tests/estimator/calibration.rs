//! Online odometry calibration: the prediction's Jacobians against finite differences, and
//! the calibration states converging on simulated robots whose odometry has a known scale and
//! bias error.

use nalgebra::{DMatrix, Matrix3, Vector3};
use slamd::sim::{Run, Scenario};
use slamd::slam::*;

/// Every component free, so that each column of the Jacobian is exercised.
const ALL_FREE: OdometryCalibration = OdometryCalibration {
    prior_std: [0.05, 0.05, 0.01],
    random_walk: [0.0; 3],
};

fn calibrated_filter(model: MotionModel, cal: OdometryCalibration) -> EkfSlam {
    let config = FilterConfig {
        calibration: Some(cal),
        ..FilterConfig::default()
    };
    let robot = RobotModel {
        motion: model,
        motion_noise: MotionNoise::default(),
        ..RobotModel::default()
    };
    EkfSlam::new(
        config,
        &[(
            robot,
            Pose2::new(1.0, -2.0, 0.7),
            Matrix3::identity() * 1e-2,
        )],
    )
}

/// `[pose; calibration]` after one control, as a function of `[pose; calibration]` before.
fn propagate(model: &MotionModel, u: &Control, x: &[f64; 6]) -> [f64; 6] {
    let (u2, _) = u.calibrated(&Vector3::new(x[3], x[4], x[5]));
    let p = model.step(&Pose2::new(x[0], x[1], x[2]), &u2).unwrap().pose;
    [p.x, p.y, p.theta, x[3], x[4], x[5]]
}

/// With no motion noise and no walk, the predicted covariance is exactly `F P Fᵀ`: so `F`
/// taken by central differences of the motion model over pose and calibration checks the
/// filter's analytic `[G, V D]`, for every motion model, at a calibration away from zero.
#[test]
fn prediction_jacobians_match_finite_differences() {
    let car = MotionModel::Ackermann(AckermannGeometry {
        wheelbase: 2.8,
        encoder_offset: 0.7,
    });
    let cases = [
        (
            MotionModel::Velocity,
            Control::Velocity {
                v: 0.8,
                w: 0.6,
                dt: 0.3,
            },
        ),
        (
            MotionModel::Odometry,
            Control::Odometry {
                rot1: 0.2,
                trans: 0.5,
                rot2: -0.3,
                dt: 0.2,
            },
        ),
        (
            car,
            Control::Ackermann {
                speed: 3.0,
                steer: 0.2,
                dt: 0.1,
            },
        ),
    ];
    for (model, u) in cases {
        let mut f = calibrated_filter(model, ALL_FREE);
        // A state away from zero calibration, with a full (random SPD) covariance.
        let x0 = [1.0, -2.0, 0.7, 0.04, -0.03, 0.02];
        let a = DMatrix::from_fn(6, 6, |i, j| ((i * 7 + j * 3) % 5) as f64 * 0.1 - 0.2);
        let p0 = &a * a.transpose() + DMatrix::identity(6, 6) * 0.05;
        f.replace_state(GaussianState::new(x0.to_vec(), &p0));
        f.predict(0, &u).unwrap();
        let mut jac = DMatrix::zeros(6, 6);
        let h = 1e-6;
        for j in 0..6 {
            let (mut xp, mut xm) = (x0, x0);
            xp[j] += h;
            xm[j] -= h;
            let (yp, ym) = (propagate(&model, &u, &xp), propagate(&model, &u, &xm));
            for i in 0..6 {
                jac[(i, j)] = (yp[i] - ym[i]) / (2.0 * h);
            }
        }
        let want = &jac * &p0 * jac.transpose();
        let got = f.state().to_matrix();
        let err = (&got - &want).amax();
        assert!(err < 1e-6, "{}: covariance off by {err:e}", model.name());
        let mean = propagate(&model, &u, &x0);
        for (i, m) in mean.iter().enumerate() {
            assert!(
                (f.state().mean()[i] - m).abs() < 1e-12,
                "{}: mean",
                model.name()
            );
        }
    }
}

/// The simulated robots' odometry reports `v / (1 + ε_v)` and `(ω − b) / (1 + ε_ω)` for a true
/// error `[ε_v, ε_ω, b]`, so a filter calibrating it can undo it exactly.
fn distort(u: &Control, error: &[f64; 3]) -> Control {
    match *u {
        Control::Velocity { v, w, dt } => Control::Velocity {
            v: v / (1.0 + error[0]),
            w: (w - error[2]) / (1.0 + error[1]),
            dt,
        },
        other => other,
    }
}

type Calibration = Option<(Vector3<f64>, Matrix3<f64>)>;

/// The filter's pose RMSE against the truth and its final calibration, on `run` with its
/// odometry distorted by `error`.
fn run(
    run: &Run,
    error: &[f64; 3],
    calibration: Option<OdometryCalibration>,
) -> (f64, Calibration) {
    let config = FilterConfig {
        calibration,
        ..run.config.filter_config(AssociationMode::Known)
    };
    let model = run.config.robot_model();
    let mut f = EkfSlam::new(config, &[(model, run.initial, Matrix3::identity() * 1e-10)]);
    let mut sq = 0.0;
    for (st, truth) in run.steps.iter().zip(&run.truth) {
        let u = distort(&st.control, error);
        f.step(0, Some(&u), &st.observations_known(), &[]).unwrap();
        let p = f.robot_pose(0);
        sq += (p.x - truth.x).powi(2) + (p.y - truth.y).powi(2);
    }
    ((sq / run.len() as f64).sqrt(), f.calibration(0))
}

/// On several seeds each free component ends within 3σ of the true error and within 0.015 of
/// it, its σ shrunk well below the prior, and the calibrated filter tracks the robot better
/// than the same filter taking the error as noise. Two cases: the default's free components
/// (linear scale and bias; the angular scale pinned), and the angular scale with the linear one
/// and no bias. (All three free on one loop at a nearly constant turn rate cannot tell an
/// angular scale from a bias: `ε_ω ω + b` is all that is seen.)
#[test]
fn calibration_converges_to_the_true_odometry_error() {
    let cases = [
        (
            [0.05, 0.0, 0.01],
            OdometryCalibration {
                prior_std: [0.05, 0.0, 0.01],
                random_walk: [0.0; 3],
            },
        ),
        (
            [0.05, -0.04, 0.0],
            OdometryCalibration {
                prior_std: [0.05, 0.05, 0.0],
                random_walk: [0.0; 3],
            },
        ),
    ];
    for (error, cal) in cases {
        let mut rmse = Vec::new();
        for seed in [1, 2, 3, 4] {
            let scenario = Scenario {
                laps: 2.0,
                ..Scenario::loop_world(seed)
            };
            let r = scenario.run();
            let (plain, none) = run(&r, &error, None);
            assert!(none.is_none());
            let (calibrated, est) = run(&r, &error, Some(cal));
            let (c, pc) = est.expect("calibration states");
            for k in (0..3).filter(|k| cal.prior_std[*k] > 0.0) {
                let sd = pc[(k, k)].sqrt();
                let err = (c[k] - error[k]).abs();
                assert!(
                    err < 3.0 * sd && err < 0.015 && sd < cal.prior_std[k] / 3.0,
                    "error {error:?}, seed {seed}, component {k}: {:.4} ± {sd:.4}",
                    c[k],
                );
            }
            eprintln!("error {error:?}, seed {seed}: RMSE {calibrated:.3} m calibrated, {plain:.3} m plain");
            rmse.push((calibrated, plain));
        }
        let n = rmse.len() as f64;
        let (calibrated, plain) = rmse
            .iter()
            .fold((0.0, 0.0), |a, r| (a.0 + r.0 / n, a.1 + r.1 / n));
        assert!(
            calibrated < 0.9 * plain,
            "error {error:?}: mean RMSE {calibrated:.3} m calibrated, {plain:.3} m plain"
        );
    }
}

/// Without the option the filter's state has no calibration block and predicts exactly as
/// the book's; with every prior at 0 the block is there but the filter is the same.
#[test]
fn a_pinned_calibration_is_the_plain_filter() {
    let r = Scenario::loop_world(5).run();
    let (plain, _) = run(&r, &[0.0; 3], None);
    let pinned = OdometryCalibration {
        prior_std: [0.0; 3],
        random_walk: [0.0; 3],
    };
    let (same, cal) = run(&r, &[0.0; 3], Some(pinned));
    assert!((plain - same).abs() < 1e-9, "{plain} vs {same}");
    assert_eq!(cal.unwrap().0, Vector3::zeros());
}

/// The failure the issue describes on a run we do not have: odometry that over-turns by 10 %
/// with a bias (0.4-0.5 rad per 30 s of that robot's turning). The default (linear scale and a
/// small bias free, the angular scale pinned) must not make it worse than no calibration; with
/// the angular scale freed, the filter learns it and tracks the robot better than either
/// (measured: mean RMSE over the seeds 0.106 m plain, 0.101 m default, 0.093 m freed; the loop
/// world is rich in landmarks, so every filter corrects most of the error).
#[test]
fn an_over_turning_robot_is_helped_where_its_error_is_a_scale() {
    let error = [0.0, -0.09, 0.005];
    let freed = OdometryCalibration {
        prior_std: [0.05, 0.05, 0.01],
        ..OdometryCalibration::default()
    };
    let (mut plain, mut default, mut angular) = (0.0, 0.0, 0.0);
    for seed in [1, 2, 3, 4] {
        let r = Scenario {
            laps: 2.0,
            ..Scenario::loop_world(seed)
        }
        .run();
        let p = run(&r, &error, None).0;
        let d = run(&r, &error, Some(OdometryCalibration::default())).0;
        let a = run(&r, &error, Some(freed)).0;
        eprintln!("seed {seed}: RMSE plain {p:.3} m, default {d:.3} m, angular freed {a:.3} m");
        plain += p / 4.0;
        default += d / 4.0;
        angular += a / 4.0;
    }
    eprintln!("mean: plain {plain:.3} m, default {default:.3} m, angular freed {angular:.3} m");
    assert!(
        default < 1.05 * plain,
        "default {default:.3} m vs plain {plain:.3} m"
    );
    assert!(angular < 0.95 * plain.min(default), "freed {angular:.3} m");
}
