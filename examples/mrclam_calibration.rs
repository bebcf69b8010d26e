//! Online odometry calibration on MRCLAM runs, in-process: how the calibration states move
//! and what the filter's pose error does meanwhile.
//!
//! `cargo run --release --example mrclam_calibration -- DIR ROBOT [PRIOR_V,PRIOR_W,PRIOR_B [WALK_V,WALK_W,WALK_B]]`
//!
//! Replays the robot with the replay's default settings (calibration on; a prior of `0,0,0`
//! is the filter without it) and prints every 30 s of the run: the calibration
//! `[ε_v, ε_ω, b_ω]` with its σ, the position and heading error against the truth and the
//! filter's heading σ; then the filtered ATE and the mean pose NEES (every 500 steps, as the
//! replay samples it).

use std::path::PathBuf;

use slamd::replay::mrclam::{default_config, Dataset};
use slamd::replay::score::path_errors;
use slamd::sessions::Fleet;
use slamd::slam::{wrap_angle, EkfSlam, OdometryCalibration, Pose2};

fn triple(s: &str) -> [f64; 3] {
    let v: Vec<f64> = s.split(',').map(|x| x.parse().unwrap()).collect();
    [v[0], v[1], v[2]]
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let dir = PathBuf::from(&args[1]);
    let robot: u32 = args[2].parse().unwrap();
    let d = Dataset::load(&dir, robot).expect("dataset loads");
    let truth = d.truth.as_ref().expect("ground truth");
    let spec = default_config(d.initial_pose().expect("truth at the start"))
        .to_spec()
        .unwrap();
    let mut cfg = spec.filter.clone();
    let mut cal = cfg.calibration.unwrap_or_default();
    if let Some(p) = args.get(3) {
        cal.prior_std = triple(p);
    }
    if let Some(w) = args.get(4) {
        cal.random_walk = triple(w);
    }
    cfg.calibration = Some(OdometryCalibration { ..cal });
    let mut f = EkfSlam::new(
        cfg.clone(),
        &[(spec.robot, spec.initial_pose, spec.initial_covariance)],
    );
    let steps = d.steps(None, None);
    let mut path: Vec<(f64, Pose2)> = Vec::with_capacity(steps.steps.len());
    let mut nees = Vec::new();
    let mut next_print = steps.start;
    println!("t_s,eps_v,eps_w,b_w,sd_v,sd_w,sd_b,pos_err_m,heading_err_rad,sd_theta");
    for (k, s) in steps.steps.iter().enumerate() {
        let input = s
            .to_domain(&Fleet::default(), 0, &spec.robot.motion, k)
            .expect("valid step");
        f.step_unchecked(0, input.control.as_ref(), &input.observations, &[]);
        let t = s.stamp.unwrap();
        let pose = f.robot_pose(0);
        path.push((t, pose));
        let tp = truth.at(t);
        if k % 500 == 499 {
            if let Some(tp) = tp {
                nees.push(f.pose_nees(0, &tp));
            }
        }
        if let (true, Some(tp), Some((c, pc))) = (t >= next_print, tp, f.calibration(0)) {
            next_print += 30.0;
            println!(
                "{:.0},{:+.4},{:+.4},{:+.5},{:.4},{:.4},{:.5},{:.3},{:+.3},{:.3}",
                t - steps.start,
                c[0],
                c[1],
                c[2],
                pc[(0, 0)].sqrt(),
                pc[(1, 1)].sqrt(),
                pc[(2, 2)].sqrt(),
                (pose.x - tp.x).hypot(pose.y - tp.y),
                wrap_angle(pose.theta - tp.theta),
                f.robot_covariance(0)[(2, 2)].sqrt()
            );
        }
    }
    let errs = path_errors(&path, truth);
    let ate = (errs.iter().map(|e| e.1 * e.1).sum::<f64>() / errs.len() as f64).sqrt();
    println!(
        "robot {robot}: filtered ATE {ate:.3} m, mean NEES {:.2}",
        nees.iter().sum::<f64>() / nees.len() as f64
    );
}
