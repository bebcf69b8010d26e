//! Victoria Park, Sydney (J. Guivant, E. Nebot, "Optimization of the simultaneous localization
//! and map-building algorithm for real-time implementation", IEEE Trans. Robotics and
//! Automation 17(3), 2001), in the ASCII form of the RFS-SLAM project: loading, API steps, the
//! default session settings, scoring against GPS and the plot.
//!
//! **The car.** An Ackermann-steered utility car; the filter's pose is the rear-axle centre. The
//! speed encoder sits `H` = 0.76 m left of that centre (the server turns its reading into the
//! centre speed), the axles are `L` = 2.83 m apart, and the laser looks forward from
//! (3.78 m, 0.50 m) in the car's frame: the session's sensor offset, so every sighting is
//! predicted from where the laser really was.
//!
//! **Steps.** Inputs (40 Hz) and scans (~4.7 Hz) are merged on one clock, from the first GPS
//! fix `t₀` on. Every distinct event time `T` becomes one step: the input row last read before
//! `T` held for `dt = T − T_prev` (so each input row drives the car until the next event), then
//! the scan stamped `T`, if any, as sightings without correspondences. The laser's angle
//! `b ∈ [0, π]` has π/2 straight ahead: the sensor-frame bearing is `b − π/2`. The trunk
//! diameter goes along as the sighting's `signature` (the default settings ignore it). Before the
//! first input row the car is parked (speed and steering 0).
//!
//! **Scoring.** The only reference is GPS, with gaps and a few gross faults, and no heading.
//! Following the reference protocol the *laser* is started on the first fix with heading 2.5°
//! in the GPS file's frame, and the laser's path is compared with the fixes: the GPS antenna is
//! taken to be above the laser (the point the dataset's own model and RFS-SLAM estimate; the
//! lever-arm fit in the report checks it against the data). The filter's pose history
//! (`GET /trajectory`) is interpolated at each fix; nothing is aligned. A fix is a gross fault
//! when reaching it from the last good fix would take more than [`gps::SPEED_LIMIT`] plus
//! [`gps::SLACK`]: RMSE is reported over all fixes and over the good ones.

mod cli;
mod dataset;
mod report;
mod scoring;
mod settings;

pub use super::plot::victoria::{render, PLOT_SIZE};
pub use super::plot::PlotError;
pub use cli::*;
pub use dataset::*;
pub use report::*;
pub use scoring::*;
pub use settings::*;

use nalgebra::Vector2;

use crate::slam::Pose2;

/// The car and its sensor, from the dataset's own configuration.
pub mod car {
    /// Axle distance `L` \[m\].
    pub const WHEELBASE: f64 = 2.83;
    /// Lateral offset `H` of the speed encoder from the rear-axle centre, left positive \[m\].
    pub const ENCODER_OFFSET: f64 = 0.76;
    /// The laser, ahead of the rear-axle centre \[m\].
    pub const LASER_X: f64 = 3.78;
    /// The laser, left of the rear-axle centre \[m\].
    pub const LASER_Y: f64 = 0.50;
    /// Heading of the car at the first GPS fix in the GPS file's frame, by the reference
    /// protocol \[rad\] (2.5°).
    pub const INITIAL_HEADING: f64 = 2.5 * std::f64::consts::PI / 180.0;
}

/// The laser's pose in the car (rear-axle) frame.
pub fn laser_in_robot() -> Pose2 {
    Pose2::new(car::LASER_X, car::LASER_Y, 0.0)
}

/// Where the laser is for a rear-axle pose `world_from_robot`.
pub fn laser_in_world(world_from_robot: &Pose2) -> Vector2<f64> {
    let (x, y) = world_from_robot.transform_point(car::LASER_X, car::LASER_Y);
    Vector2::new(x, y)
}

/// The rear-axle pose that puts the laser on `fix` with heading `heading`.
pub fn robot_for_laser_at(fix: Vector2<f64>, heading: f64) -> Pose2 {
    let (s, c) = heading.sin_cos();
    Pose2::new(
        fix.x - (c * car::LASER_X - s * car::LASER_Y),
        fix.y - (s * car::LASER_X + c * car::LASER_Y),
        heading,
    )
}

#[cfg(test)]
mod tests {
    use std::fs;
    use std::path::PathBuf;

    use super::*;
    use crate::replay::score::Truth;

    /// A throwaway directory under the system temp dir.
    struct Dir(PathBuf);
    impl Dir {
        fn new(files: &[(&str, &str)]) -> Self {
            let p = std::env::temp_dir().join(format!("slamd-vp-{}", uuid::Uuid::new_v4()));
            fs::create_dir_all(&p).unwrap();
            for (name, text) in files {
                fs::write(p.join(name), text).unwrap();
            }
            Self(p)
        }
    }
    impl Drop for Dir {
        fn drop(&mut self) {
            let _ = fs::remove_dir_all(&self.0);
        }
    }

    fn tiny() -> (Dir, Dataset) {
        let dir = Dir::new(&[
            ("inputs.dat", "0.010 0.0 0.0\n0.035 2.0 0.1\n0.060 2.5 0.1\n0.085 2.5 0.0\n"),
            (
                "measurements.dat",
                "0.035 10.0 1.5707963 0.3\n0.035 12.0 0.5 0.4\n0.070 50.0 2.0 0.5\n0.070 8.0 3.0 0.2\n",
            ),
            ("gps.dat", "0.000 1.0 2.0\n0.200 1.4 2.0\n"),
        ]);
        let d = Dataset::load(&dir.0).unwrap();
        (dir, d)
    }

    #[test]
    fn steps_merge_inputs_and_scans() {
        let (_dir, d) = tiny();
        let s = d.steps(&StepOptions {
            max_range: Some(40.0),
            ..StepOptions::default()
        });
        assert_eq!(s.start, 0.0);
        assert_eq!(s.scans, 2);
        assert_eq!(
            s.tally,
            DetectionTally {
                used: 3,
                beyond_range: 1,
                out_of_span: 0
            }
        );
        let view: Vec<(f64, f64, f64, f64, usize)> = s
            .steps
            .iter()
            .map(|st| {
                let c = st.control.unwrap();
                (
                    st.stamp.unwrap(),
                    c.dt.unwrap(),
                    c.speed.unwrap(),
                    c.steer.unwrap(),
                    st.observations.len(),
                )
            })
            .collect();
        // Parked until the first row; each row drives the car until the next event; the scan
        // at 0.035 shares the time of a row and sees the motion under the previous row.
        let want = [
            (0.010, 0.010, 0.0, 0.0, 0),
            (0.035, 0.025, 0.0, 0.0, 2),
            (0.060, 0.025, 2.0, 0.1, 0),
            (0.070, 0.010, 2.5, 0.1, 1),
            (0.085, 0.015, 2.5, 0.1, 0),
        ];
        assert_eq!(view.len(), want.len());
        for (got, want) in view.iter().zip(want) {
            let close = |a: f64, b: f64| (a - b).abs() < 1e-9;
            assert!(
                close(got.0, want.0)
                    && close(got.1, want.1)
                    && close(got.2, want.2)
                    && close(got.3, want.3)
                    && got.4 == want.4,
                "{got:?} vs {want:?}"
            );
        }
        let ahead = &s.steps[1].observations[0];
        assert!(ahead.bearing.abs() < 1e-6, "π/2 is straight ahead");
        assert_eq!(ahead.signature, Some(0.3));
        assert!(s
            .steps
            .iter()
            .enumerate()
            .all(|(k, st)| st.seq == Some(k as u64 + 1)));
        assert_eq!(
            d.steps(&StepOptions {
                duration: Some(0.05),
                ..Default::default()
            })
            .steps
            .len(),
            2
        );
    }

    #[test]
    fn the_laser_starts_on_the_first_fix() {
        let (_dir, d) = tiny();
        let p = d.initial_pose();
        let l = laser_in_world(&p);
        assert!((l - Vector2::new(1.0, 2.0)).norm() < 1e-12);
        assert!((p.theta - car::INITIAL_HEADING).abs() < 1e-15);
        // The rear axle is 3.8 m behind and a little to the right of the laser.
        assert!((Vector2::new(p.x, p.y) - l).norm() - car::LASER_X.hypot(car::LASER_Y) < 1e-12);
        assert!(p.x < l.x - 3.7);
    }

    #[test]
    fn a_spike_is_a_fault_a_held_step_is_not() {
        let fix = |t: f64, x: f64| GpsFix { t, x, y: 0.0 };
        let fixes = vec![
            fix(0.0, 0.0),
            fix(0.2, 1.0),
            fix(0.4, 140.0), // spike
            fix(4.4, 20.0),  // 19 m in 4.2 s after the last good fix: fine
            fix(4.6, 24.5),  // a 4.5 m step: within 10 m/s · 0.2 s + 3 m
            fix(4.8, 25.0),
            fix(5.0, 31.0), // 6 m in 0.2 s: a fault
        ];
        assert_eq!(
            gps::faults(&fixes),
            vec![false, false, true, false, false, false, true]
        );
    }

    #[test]
    fn score_interpolates_the_path_and_separates_faults() {
        // Rear axle along x at 1 m/s, heading 0, sampled at 10 Hz: the laser is (3.78, 0.5)
        // ahead of it.
        let path = Truth::new(
            (0..=100)
                .map(|k| (0.1 * k as f64, Pose2::new(0.1 * k as f64, 0.0, 0.0)))
                .collect(),
        );
        let fix = |t: f64, dx: f64| GpsFix {
            t,
            x: t + car::LASER_X + dx,
            y: car::LASER_Y,
        };
        let fixes = vec![
            fix(0.5, 0.0),
            fix(2.5, 0.3),
            fix(4.0, -0.4),
            fix(6.0, 100.0),
            fix(11.0, 0.0),
        ];
        let faults = vec![false, false, false, true, false];
        let s = score(&path, &fixes, &faults);
        assert_eq!(s.fixes, 4, "the fix at 11 s is after the path");
        assert_eq!(s.faults, 1);
        assert!((s.rmse.unwrap() - (0.25f64 / 3.0).sqrt()).abs() < 1e-9);
        assert!((s.rmse_all.unwrap() - ((0.25 + 10_000.0) / 4.0f64).sqrt()).abs() < 1e-9);
        assert!((s.final_error.unwrap() - 0.4).abs() < 1e-9);
        assert_eq!(s.final_t, Some(4.0));
        let fit = fit_antenna(&path, &fixes, &faults);
        assert!(fit.is_none(), "a straight path cannot tell a from a shift");
    }

    #[test]
    fn the_antenna_fit_finds_the_lever_arm_on_a_turning_path() {
        let path: Vec<(f64, Pose2)> = (0..200)
            .map(|k| {
                let t = k as f64 * 0.1;
                (
                    t,
                    Pose2::new(
                        10.0 * (0.1 * t).sin(),
                        10.0 * (1.0 - (0.1 * t).cos()),
                        0.1 * t,
                    ),
                )
            })
            .collect();
        let truth = Truth::new(path.clone());
        let fixes: Vec<GpsFix> = path
            .iter()
            .map(|(t, p)| {
                let (x, y) = p.transform_point(2.0, -0.3);
                GpsFix {
                    t: *t,
                    x: x + 0.7,
                    y: y - 0.2,
                }
            })
            .collect();
        let faults = vec![false; fixes.len()];
        let f = fit_antenna(&truth, &fixes, &faults).unwrap();
        assert!((f.a - 2.0).abs() < 1e-6 && (f.b + 0.3).abs() < 1e-6);
        assert!((f.tx - 0.7).abs() < 1e-6 && (f.ty + 0.2).abs() < 1e-6 && f.rmse < 1e-6);
    }

    #[test]
    fn bad_rows_are_located() {
        let dir = Dir::new(&[
            ("inputs.dat", "0.0 0.0 0.0\n"),
            ("measurements.dat", "0.1 5.0 1.0 0.2\n0.2 -1.0 1.0 0.2\n"),
            ("gps.dat", "0.0 0.0 0.0\n"),
        ]);
        match Dataset::load(&dir.0) {
            Err(VictoriaError::Parse { line: 2, .. }) => {}
            other => panic!("expected a parse error at line 2, got {other:?}"),
        }
    }
}
