//! Fixed-lag smoothing of MRCLAM runs, in-process: the filtered against the smoothed ATE.
//!
//! `cargo run --release --example mrclam_smoother -- DIR EVERY_S LAG_S[,LAG_S…] [ROBOTS]`
//!
//! Replays each robot with the replay's default settings plus clones every `EVERY_S` seconds
//! over a window of `LAG_S`, and scores the filtered path (each step's pose when it was
//! applied) and the smoothed one (each step carried by its keyframes' final clone estimates,
//! see `slamd::slam::smoother`) against the Vicon truth.

use std::path::{Path, PathBuf};

use slamd::replay::mrclam::{default_config, Dataset};
use slamd::replay::score::path_errors;
use slamd::sessions::Fleet;
use slamd::slam::smoother::{smoothed_between, Keyframe};
use slamd::slam::{EkfSlam, Pose2, SmootherConfig};

fn rms(v: &[(f64, f64, f64)]) -> f64 {
    (v.iter().map(|e| e.1 * e.1).sum::<f64>() / v.len() as f64).sqrt()
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let dir = PathBuf::from(&args[1]);
    let every: f64 = args[2].parse().unwrap();
    let lags: Vec<f64> = args[3].split(',').map(|x| x.parse().unwrap()).collect();
    let robots: Vec<u32> = args
        .get(4)
        .map_or("1,2,3,4,5", String::as_str)
        .split(',')
        .map(|x| x.parse().unwrap())
        .collect();
    println!("robot,lag_s,slots,filtered_ate,smoothed_ate,landmark_rmse,nees_mean,seconds");
    for r in sweep(&dir, every, &lags, &robots) {
        println!(
            "{},{},{},{:.3},{:.3},{:.3},{:.2},{:.2}",
            r.robot, r.lag, r.slots, r.filtered, r.smoothed, r.landmarks, r.nees, r.seconds
        );
    }
}

/// One robot at one lag.
struct Row {
    robot: u32,
    lag: f64,
    slots: usize,
    /// ATE [m] of the filtered path.
    filtered: f64,
    /// ATE [m] of the smoothed path; NaN without a smoother (lag 0).
    smoothed: f64,
    /// Landmark RMSE [m].
    landmarks: f64,
    nees: f64,
    seconds: f64,
}

fn sweep(dir: &Path, every: f64, lags: &[f64], robots: &[u32]) -> Vec<Row> {
    let mut rows = Vec::new();
    for &robot in robots {
        let d = Dataset::load(dir, robot).expect("dataset loads");
        let truth = d.truth.as_ref().expect("ground truth");
        let initial = d.initial_pose().expect("truth at the start");
        let steps = d.steps(None, None);
        for &lag in lags {
            let spec = default_config(initial).to_spec().unwrap();
            let mut cfg = spec.filter.clone();
            let slots = (lag / every).round() as usize;
            // Lag 0 is the filter alone (the replay's defaults have a smoother).
            cfg.smoother = (slots > 0).then_some(SmootherConfig {
                keyframe_every: every,
                slots,
                on_time: true,
            });
            let t0 = std::time::Instant::now();
            let mut f = EkfSlam::new(
                cfg.clone(),
                &[(spec.robot, spec.initial_pose, spec.initial_covariance)],
            );
            let mut path: Vec<(f64, Pose2)> = Vec::with_capacity(steps.steps.len());
            let mut kfs = vec![Keyframe {
                t: steps.start,
                filtered: f.robot_pose(0),
                smoothed: f.robot_pose(0),
            }];
            let mut in_slot: Vec<Option<usize>> = vec![None; slots.max(1)];
            in_slot[0] = Some(0);
            let mut nees = Vec::new();
            for (k, s) in steps.steps.iter().enumerate() {
                let input = s
                    .to_domain(&Fleet::default(), 0, &spec.robot.motion, k)
                    .expect("valid step");
                let rep = f.step_unchecked(0, input.control.as_ref(), &input.observations, &[]);
                let t = s.stamp.unwrap();
                path.push((t, f.robot_pose(0)));
                if let Some(kf) = rep.keyframe {
                    if let (Some(p), Some(i)) = (kf.retired, in_slot[kf.slot]) {
                        kfs[i].smoothed = p;
                    }
                    in_slot[kf.slot] = Some(kfs.len());
                    kfs.push(Keyframe {
                        t,
                        filtered: f.robot_pose(0),
                        smoothed: f.robot_pose(0),
                    });
                }
                if k % 500 == 499 {
                    if let Some(tp) = truth.at(t) {
                        nees.push(f.pose_nees(0, &tp));
                    }
                }
            }
            let secs = t0.elapsed().as_secs_f64();
            for (slot, i) in in_slot.iter().enumerate() {
                if let (Some(i), true) = (i, slots > 0) {
                    kfs[*i].smoothed = f.clone_pose(0, slot);
                }
            }
            let live = *path.last().unwrap();
            kfs.push(Keyframe {
                t: live.0,
                filtered: live.1,
                smoothed: live.1,
            });
            let mut j = 0;
            let smoothed: Vec<(f64, Pose2)> = path
                .iter()
                .map(|(t, p)| {
                    while j + 2 < kfs.len() && kfs[j + 1].t <= *t {
                        j += 1;
                    }
                    (*t, smoothed_between(&kfs[j], kfs.get(j + 1), *t, p))
                })
                .collect();
            let lm: Vec<f64> = f
                .landmarks()
                .iter()
                .enumerate()
                .filter_map(|(slot, l)| {
                    let g = d.landmarks.get(l.id.as_str())?;
                    Some((f.landmark_position(slot) - g).norm_squared())
                })
                .collect();
            rows.push(Row {
                robot,
                lag,
                slots,
                filtered: rms(&path_errors(&path, truth)),
                smoothed: if slots > 0 {
                    rms(&path_errors(&smoothed, truth))
                } else {
                    f64::NAN
                },
                landmarks: (lm.iter().sum::<f64>() / lm.len() as f64).sqrt(),
                nees: nees.iter().sum::<f64>() / nees.len() as f64,
                seconds: secs,
            });
        }
    }
    rows
}

/// `cargo test` runs this (the example is declared with `test = true`): the sweep on the
/// committed slice (the first 120 s of robot 1) gives the figures `docs/mrclam.md` quotes for it.
#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sweep_on_the_test_slice_gives_the_documented_figures() {
        let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/mrclam6-slice");
        let rows = sweep(&dir, 1.0, &[0.0, 5.0, 30.0], &[1]);
        assert_eq!(rows.len(), 3);
        assert!(
            rows[0].slots == 0 && rows[0].smoothed.is_nan(),
            "lag 0 is the filter alone"
        );
        assert_eq!((rows[1].slots, rows[2].slots), (5, 30));
        // The smoother leaves the filter alone: the same filtered path and map at every lag.
        for r in &rows[1..] {
            assert_eq!(r.filtered.to_bits(), rows[0].filtered.to_bits());
            assert_eq!(r.landmarks.to_bits(), rows[0].landmarks.to_bits());
        }
        let near = |got: f64, want: f64| (got - want).abs() < 0.0015;
        assert!(
            near(rows[0].filtered, 0.152),
            "filtered {}",
            rows[0].filtered
        );
        assert!(near(rows[1].smoothed, 0.161), "5 s {}", rows[1].smoothed);
        assert!(near(rows[2].smoothed, 0.190), "30 s {}", rows[2].smoothed);
    }
}
