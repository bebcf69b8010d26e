//! Whole-run tests of the simulator: determinism, loop closure and the statistics of what a
//! filter would be fed.

use std::f64::consts::{PI, TAU};

use nalgebra::{Matrix3, Vector3};

use super::*;
use crate::slam::{wrap_angle, AckermannGeometry, Control, MotionModel, Pose2};

fn car() -> MotionModel {
    MotionModel::Ackermann(AckermannGeometry {
        wheelbase: 2.83,
        encoder_offset: 0.76,
    })
}

fn std_dev(xs: &[f64]) -> f64 {
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
}

#[test]
fn same_scenario_same_run_different_seed_different_run() {
    for s in [
        Scenario::loop_with_clutter(3),
        Scenario {
            motion: MotionModel::Odometry,
            laps: 0.3,
            ..Scenario::loop_with_clutter(3)
        },
        Scenario {
            motion: car(),
            laps: 0.3,
            ..Scenario::dense_clusters(3)
        },
    ] {
        let a = s.run();
        let b = s.run();
        assert_eq!(a, b);
        // Bit-identical, not merely equal as floats.
        let bits = |r: &Run| {
            r.truth
                .iter()
                .flat_map(|p| [p.x.to_bits(), p.y.to_bits(), p.theta.to_bits()])
                .collect::<Vec<u64>>()
        };
        assert_eq!(bits(&a), bits(&b));
        let c = Scenario { seed: 4, ..s }.run();
        assert_ne!(a.truth, c.truth);
        assert_ne!(a.world, c.world);
    }
}

#[test]
fn streams_are_independent() {
    // Clutter and misses change neither the world nor the true path, nor the noise of the
    // sightings that are still reported.
    let clean = Scenario::loop_world(11).run();
    let noisy = Scenario::loop_with_clutter(11).run();
    assert_eq!(clean.world, noisy.world);
    assert_eq!(clean.truth, noisy.truth);
    for (a, b) in clean.steps.iter().zip(&noisy.steps) {
        for s in b.sightings.iter().filter(|s| !s.is_clutter()) {
            assert!(a.sightings.contains(s));
        }
    }
    // A fixed world seed keeps the map while the noise varies.
    let a = Scenario {
        world_seed: Some(1),
        ..Scenario::loop_world(5)
    }
    .run();
    let b = Scenario {
        world_seed: Some(1),
        ..Scenario::loop_world(6)
    }
    .run();
    assert_eq!(a.world, b.world);
    assert_ne!(a.truth, b.truth);
}

#[test]
fn every_path_closes_after_a_lap() {
    let scenarios = [
        ("loop velocity", Scenario::loop_world(1)),
        (
            "loop odometry",
            Scenario {
                motion: MotionModel::Odometry,
                ..Scenario::loop_world(1)
            },
        ),
        (
            "loop ackermann",
            Scenario {
                motion: car(),
                lookahead: 4.0,
                ..Scenario::loop_world(1)
            },
        ),
        ("clusters", Scenario::dense_clusters(1)),
        ("corridor", Scenario::corridor(1)),
        ("large", Scenario::large(1, 150)),
        (
            "grid",
            Scenario {
                layout: Layout::Grid {
                    spacing: 4.0,
                    half_extent: 12.0,
                },
                ..Scenario::loop_world(1)
            },
        ),
        (
            "two laps",
            Scenario {
                laps: 2.0,
                ..Scenario::loop_world(1)
            },
        ),
    ];
    for (name, s) in scenarios {
        let run = s.run();
        let end = run.truth.last().unwrap();
        let start = run.initial;
        let gap = (end.x - start.x).hypot(end.y - start.y);
        assert!(gap < 2.0, "{name}: ends {gap} m from the start");
        assert!(
            wrap_angle(end.theta - start.theta).abs() < 0.5,
            "{name}: heading {} vs {}",
            end.theta,
            start.theta
        );
        // The lap took about as long as driving its length at the commanded speed.
        let nominal = s.laps * run.trajectory.length() / (s.speed * s.dt);
        let n = run.len() as f64;
        assert!(
            (n - nominal).abs() < 0.05 * nominal + 20.0,
            "{name}: {n} vs {nominal}"
        );
        // Half-way round a lap, the robot was far from the start: it really drove a loop.
        let mid = run.truth[(run.len() as f64 / (2.0 * s.laps)) as usize];
        assert!((mid.x - start.x).hypot(mid.y - start.y) > 5.0, "{name}");
        // Stamps are (i + 1)·dt.
        for (i, step) in run.steps.iter().enumerate() {
            assert_eq!(step.stamp, (i + 1) as f64 * s.dt);
            assert_eq!(step.control.dt(), s.dt);
        }
    }
}

#[test]
fn ackermann_controls_respect_the_steering_limit() {
    let run = Scenario {
        motion: car(),
        ..Scenario::corridor(2)
    }
    .run();
    let steers: Vec<f64> = run
        .steps
        .iter()
        .map(|s| match s.control {
            Control::Ackermann { steer, .. } => steer,
            other => panic!("{other:?}"),
        })
        .collect();
    assert!(steers.iter().all(|s| s.abs() <= MAX_STEER));
    // The corridor's U-turns are tighter than the car can go: the limit is actually reached.
    assert!(steers.iter().any(|s| s.abs() == MAX_STEER));
}

/// Sightings are within range and field of view of the sensor, and their residuals against
/// the noise-free prediction from the true pose have the configured spread.
#[test]
fn sightings_are_visible_and_have_the_configured_noise() {
    let s = Scenario {
        fov: PI,
        laps: 2.0,
        sensor: crate::slam::SensorModel {
            range_std: 0.1,
            range_std_per_m: 0.0,
            bearing_std: 0.02,
            offset: Pose2::new(0.3, -0.1, 0.4),
        },
        ..Scenario::loop_world(21)
    };
    let run = s.run();
    let max_range = s.max_range.unwrap();
    let (mut dr, mut dphi) = (Vec::new(), Vec::new());
    for (i, step) in run.steps.iter().enumerate() {
        assert!(step.scanned);
        let truth = run.truth[i];
        let sensor = s.sensor.sensor_pose(&truth);
        let mut seen = 0;
        for sighting in &step.sightings {
            assert!(sighting.range > 0.0);
            assert!(sighting.bearing > -PI && sighting.bearing <= PI);
            let lm = run.world.get(sighting.truth.as_deref().unwrap()).unwrap();
            assert_eq!(sighting.signature, lm.signature);
            // Independent of the sensor model: geometry from the sensor pose.
            let (dx, dy) = (lm.x - sensor.x, lm.y - sensor.y);
            let r = dx.hypot(dy);
            let phi = wrap_angle(dy.atan2(dx) - sensor.theta);
            assert!(r <= max_range + 1e-9 && r >= s.min_range, "range {r}");
            assert!(phi.abs() <= s.fov / 2.0 + 1e-9, "bearing {phi}");
            let (er, ephi) = (sighting.range - r, wrap_angle(sighting.bearing - phi));
            assert!(
                er.abs() < 6.0 * 0.1 && ephi.abs() < 6.0 * 0.02,
                "{er}, {ephi}"
            );
            dr.push(er);
            dphi.push(ephi);
            seen += 1;
        }
        // With no misses, everything visible is reported.
        let visible = run
            .world
            .landmarks
            .iter()
            .filter(|lm| {
                let (dx, dy) = (lm.x - sensor.x, lm.y - sensor.y);
                let r = dx.hypot(dy);
                let phi = wrap_angle(dy.atan2(dx) - sensor.theta);
                r <= max_range && r >= s.min_range && phi.abs() <= s.fov / 2.0
            })
            .count();
        assert_eq!(seen, visible, "step {i}");
    }
    assert!(dr.len() > 2000, "only {} sightings", dr.len());
    let (sr, sp) = (std_dev(&dr), std_dev(&dphi));
    assert!((sr / 0.1 - 1.0).abs() < 0.2, "range residual std {sr}");
    assert!((sp / 0.02 - 1.0).abs() < 0.2, "bearing residual std {sp}");
    let mean = |xs: &[f64]| xs.iter().sum::<f64>() / xs.len() as f64;
    assert!(mean(&dr).abs() < 4.0 * 0.1 / (dr.len() as f64).sqrt());
    assert!(mean(&dphi).abs() < 4.0 * 0.02 / (dphi.len() as f64).sqrt());
}

#[test]
fn clutter_count_and_miss_rate_match_the_configuration() {
    let s = Scenario {
        laps: 2.0,
        ..Scenario::loop_with_clutter(8)
    };
    let run = s.run();
    let clean = Scenario {
        clutter_rate: 0.0,
        miss_prob: 0.0,
        ..s.clone()
    }
    .run();
    let max_range = s.max_range.unwrap();
    let mut clutter_counts = Vec::new();
    let (mut visible, mut reported) = (0usize, 0usize);
    for (step, full) in run.steps.iter().zip(&clean.steps) {
        let clutter: Vec<&SimSighting> = step.sightings.iter().filter(|s| s.is_clutter()).collect();
        for c in &clutter {
            assert!(c.range > 0.0 && c.range <= max_range);
            assert!(c.bearing > -PI && c.bearing <= PI);
            assert_eq!(c.signature.fract(), 0.0);
            assert!((0.0..4.0).contains(&c.signature));
        }
        clutter_counts.push(clutter.len() as f64);
        visible += full.sightings.len();
        reported += step.sightings.len() - clutter.len();
    }
    let n = clutter_counts.len() as f64;
    let mean = clutter_counts.iter().sum::<f64>() / n;
    let var = std_dev(&clutter_counts).powi(2);
    // Poisson(1): mean and variance 1; standard error of the mean ≈ 1/√n ≈ 0.026.
    assert!((mean - 1.0).abs() < 0.1, "clutter mean {mean}");
    assert!((var - 1.0).abs() < 0.2, "clutter variance {var}");
    let miss = 1.0 - reported as f64 / visible as f64;
    let se = (0.05 * 0.95 / visible as f64).sqrt();
    assert!(
        (miss - 0.05).abs() < 4.0 * se,
        "miss rate {miss} over {visible}"
    );
}

#[test]
fn clutter_respects_a_narrow_field_of_view_and_unlimited_range() {
    let s = Scenario {
        fov: 1.0,
        max_range: None,
        clutter_rate: 3.0,
        laps: 0.2,
        ..Scenario::loop_world(2)
    };
    let run = s.run();
    let clutter: Vec<&SimSighting> = run
        .steps
        .iter()
        .flat_map(|s| &s.sightings)
        .filter(|s| s.is_clutter())
        .collect();
    assert!(clutter.len() > 300);
    assert!(clutter
        .iter()
        .all(|c| c.bearing.abs() <= 0.5 && c.range > 0.0 && c.range <= UNLIMITED_CLUTTER_RANGE));
    // Unlimited range: every landmark in the field of view is seen, far ones too.
    let far = run
        .steps
        .iter()
        .flat_map(|s| &s.sightings)
        .filter(|s| !s.is_clutter())
        .map(|s| s.range)
        .fold(0.0, f64::max);
    assert!(far > 10.0, "{far}");
}

#[test]
fn observe_every_skips_scans() {
    let run = Scenario {
        observe_every: 3,
        laps: 0.2,
        ..Scenario::loop_with_clutter(4)
    }
    .run();
    for (i, step) in run.steps.iter().enumerate() {
        assert_eq!(step.scanned, (i + 1) % 3 == 0);
        if !step.scanned {
            assert!(step.sightings.is_empty());
        }
    }
    assert!(run.steps.iter().any(|s| !s.sightings.is_empty()));
}

#[test]
fn sightings_come_in_shuffled_order() {
    let run = Scenario::loop_world(9).run();
    let index = |s: &SimSighting| s.truth.as_ref().unwrap()[1..].parse::<usize>().unwrap();
    let (mut multi, mut unsorted) = (0, 0);
    for step in run.steps.iter().filter(|s| s.sightings.len() >= 3) {
        multi += 1;
        let ids: Vec<usize> = step.sightings.iter().map(index).collect();
        if ids.windows(2).any(|w| w[0] > w[1]) {
            unsorted += 1;
        }
    }
    assert!(multi > 100);
    // A sorted order of ≥ 3 items by chance has probability ≤ 1/6.
    assert!(
        unsorted as f64 > 0.6 * multi as f64,
        "{unsorted} of {multi}"
    );
}

#[test]
fn odometry_controls_reproduce_the_measured_odometry() {
    let run = Scenario {
        motion: MotionModel::Odometry,
        ..Scenario::loop_world(5)
    }
    .run();
    let mut prev = run.initial_odometry.unwrap();
    assert_eq!(prev, Pose2::default());
    let mut integrated = prev;
    for step in &run.steps {
        let reading = step.odometry.unwrap();
        assert!(matches!(step.control, Control::Odometry { .. }));
        let moved = MotionModel::Odometry
            .step(&prev, &step.control)
            .unwrap()
            .pose;
        assert!((moved.x - reading.x).abs() < 1e-12 && (moved.y - reading.y).abs() < 1e-12);
        assert!(wrap_angle(moved.theta - reading.theta).abs() < 1e-12);
        integrated = MotionModel::Odometry
            .step(&integrated, &step.control)
            .unwrap()
            .pose;
        prev = reading;
    }
    let last = run.steps.last().unwrap().odometry.unwrap();
    assert!((integrated.x - last.x).abs() < 1e-9 && (integrated.y - last.y).abs() < 1e-9);
    // The odometry frame starts at the origin, not at the world start pose: relative motion
    // agrees, absolute poses do not.
    assert!((run.initial.x - prev.x).hypot(run.initial.y - prev.y) > 5.0);
    // The other models carry no odometry.
    let velocity = Scenario {
        laps: 0.1,
        ..Scenario::loop_world(5)
    }
    .run();
    assert!(velocity.initial_odometry.is_none());
    assert!(velocity.steps.iter().all(|s| s.odometry.is_none()));
}

#[test]
fn observations_convert_for_known_and_unknown_association() {
    let run = Scenario {
        laps: 0.3,
        clutter_rate: 2.0,
        ..Scenario::loop_world(6)
    }
    .run();
    let step = run
        .steps
        .iter()
        .find(|s| s.sightings.iter().filter(|x| !x.is_clutter()).count() >= 2)
        .unwrap();
    let n_true = step.sightings.iter().filter(|s| !s.is_clutter()).count();
    let known = step.observations_known();
    assert_eq!(known.len(), n_true);
    assert!(known
        .iter()
        .all(|o| o.landmark.is_some() && o.signature.is_none()));
    let unknown = step.observations_unknown();
    assert_eq!(unknown.len(), step.sightings.len());
    assert!(unknown
        .iter()
        .all(|o| o.landmark.is_none() && o.signature.is_none()));
    for (o, s) in unknown.iter().zip(&step.sightings) {
        assert_eq!((o.range, o.bearing), (s.range, s.bearing));
    }
    let known_sig = step.observations_known_with_signatures();
    for o in &known_sig {
        let lm = run.world.get(o.landmark.as_deref().unwrap()).unwrap();
        assert_eq!(o.signature, Some(lm.signature));
    }
    let unknown_sig = step.observations_unknown_with_signatures();
    assert!(unknown_sig
        .iter()
        .zip(&step.sightings)
        .all(|(o, s)| o.signature == Some(s.signature) && o.landmark.is_none()));
}

#[test]
fn large_worlds_scale_and_get_covered() {
    let s = Scenario::large(1, 2000);
    let short = Scenario {
        max_steps: Some(50),
        ..s.clone()
    }
    .run();
    assert_eq!(short.world.len(), 2000);
    assert_eq!(short.len(), 50);
    assert_eq!(short.world.landmarks[1999].id, "L1999");

    let run = Scenario::large(2, 200).run();
    let mut seen = vec![false; run.world.len()];
    for s in run.steps.iter().flat_map(|s| &s.sightings) {
        let i: usize = s.truth.as_ref().unwrap()[1..].parse().unwrap();
        seen[i] = true;
    }
    let fraction = seen.iter().filter(|&&b| b).count() as f64 / seen.len() as f64;
    assert!(
        fraction > 0.95,
        "only {fraction} of the landmarks were seen"
    );
}

#[test]
fn invalid_scenarios_are_refused() {
    let base = Scenario::loop_world(0);
    let bad = [
        Scenario {
            dt: 0.0,
            ..base.clone()
        },
        Scenario {
            miss_prob: 1.5,
            ..base.clone()
        },
        Scenario {
            observe_every: 0,
            ..base.clone()
        },
        Scenario {
            max_range: Some(0.2),
            ..base.clone()
        },
        Scenario {
            clutter_rate: f64::NAN,
            ..base.clone()
        },
        Scenario {
            layout: Layout::Loop {
                radius: -1.0,
                count: 3,
            },
            ..base.clone()
        },
        Scenario {
            noise: crate::slam::MotionNoise {
                alphas: [0.0; 4],
                pose_noise: Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, 0.0)),
            },
            ..base.clone()
        },
    ];
    for s in bad {
        assert!(matches!(s.try_run(), Err(SimError::Invalid(_))), "{s:?}");
    }
    // A zero (noise-free) configuration is fine and reproduces dead reckoning exactly.
    let exact = Scenario {
        noise: crate::slam::MotionNoise::default(),
        laps: 0.2,
        ..base
    }
    .run();
    assert_eq!(exact.dead_reckoning(), exact.truth);
}

/// The point of matching the filter's noise model: propagating the pose covariance
/// `P ← G P Gᵀ + V M Vᵀ + Q·dt` along the commanded controls (an EKF prediction with no
/// updates) is consistent with the actual dead-reckoning error over many runs, i.e. the mean
/// NEES is about 3. Also checks that the default noise gives a realistic drift.
#[test]
fn dead_reckoning_error_matches_the_propagated_covariance() {
    let runs = 120;
    for motion in [MotionModel::Velocity, MotionModel::Odometry, car()] {
        let mut nees = 0.0;
        let mut drift = 0.0;
        for seed in 0..runs {
            let s = Scenario {
                motion,
                laps: 0.25,
                max_range: Some(1.0),
                world_seed: Some(0),
                ..Scenario::loop_world(seed)
            };
            let run = s.run();
            let mut pose = run.initial;
            let mut p = Matrix3::<f64>::zeros();
            for step in &run.steps {
                let m = motion.step(&pose, &step.control).unwrap();
                p = m.g * p * m.g.transpose() + motion.noise(&m, &step.control, &s.noise);
                pose = m.pose;
            }
            let t = run.truth.last().unwrap();
            let e = Vector3::new(t.x - pose.x, t.y - pose.y, wrap_angle(t.theta - pose.theta));
            nees += (e.transpose() * p.try_inverse().unwrap() * e)[0];
            drift += e.xy().norm();
        }
        let mean = nees / runs as f64;
        // NEES of a 3-vector has variance 6; over 120 runs the mean's standard error is 0.22.
        assert!(
            (mean - 3.0).abs() < 0.75,
            "{}: mean NEES {mean}",
            motion.name()
        );
        let drift = drift / runs as f64;
        // A quarter lap is ~19 m: drift of a few tens of centimetres, not millimetres or metres.
        assert!(
            drift > 0.05 && drift < 2.0,
            "{}: drift {drift} m",
            motion.name()
        );
    }
}

#[test]
fn default_is_a_sensible_loop() {
    let s = Scenario::default();
    assert_eq!(s.motion, MotionModel::Velocity);
    assert_eq!(s.fov, TAU);
    let run = s.run();
    assert_eq!(run.world.len(), 30);
    let per_scan =
        run.steps.iter().map(|s| s.sightings.len()).sum::<usize>() as f64 / run.len() as f64;
    assert!(
        per_scan > 2.0 && per_scan < 15.0,
        "{per_scan} sightings per scan"
    );
}
