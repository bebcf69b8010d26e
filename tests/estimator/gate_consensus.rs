//! The gate consensus rule (`FilterConfig::gate_consensus`): a filter made confident and wrong
//! about its heading recovers when the landmarks it refuses are many, a misread of one
//! landmark is still refused, and a restored snapshot carries the rule's state exactly.

use nalgebra::{Matrix3, Vector2};
use slamd::slam::*;

/// Eight landmarks on a 5 m circle around the robot's start.
fn landmarks() -> Vec<(String, Vector2<f64>)> {
    (0..8)
        .map(|k| {
            let a = f64::from(k) * std::f64::consts::TAU / 8.0 + 0.2;
            (format!("L{k}"), Vector2::new(5.0 * a.cos(), 5.0 * a.sin()))
        })
        .collect()
}

/// What the robot at `pose` sees of every landmark, exactly (the sensor noise is in the model,
/// not in the data: the test is about the gate, not about noise).
fn scan(pose: &Pose2) -> Vec<Observation> {
    landmarks()
        .into_iter()
        .map(|(name, m)| {
            let d = m - Vector2::new(pose.x, pose.y);
            let bearing = wrap_angle(d.y.atan2(d.x) - pose.theta);
            Observation::known(d.norm(), bearing, name)
        })
        .collect()
}

fn filter(consensus: Option<GateConsensus>) -> EkfSlam {
    let config = FilterConfig {
        update: UpdateOrder::Joint,
        gate_consensus: consensus,
        ..FilterConfig::default()
    };
    let robot = RobotModel {
        motion_noise: MotionNoise {
            alphas: [0.0; 4],
            // The heading walks by 0.05 rad in each 0.1 s step between scans: well-mapped
            // landmarks, not the heading's prior, say where the robot points.
            pose_noise: Matrix3::from_diagonal(&nalgebra::Vector3::new(1e-6, 1e-6, 0.025)),
        },
        ..RobotModel::default()
    };
    EkfSlam::new(
        config,
        &[(robot, Pose2::default(), Matrix3::identity() * 1e-6)],
    )
}

const STILL: Control = Control::Velocity {
    v: 0.0,
    w: 0.0,
    dt: 0.1,
};

/// A robot standing still at the origin maps the ring in 20 scans.
fn mapped(consensus: Option<GateConsensus>) -> EkfSlam {
    let mut f = filter(consensus);
    for _ in 0..20 {
        f.step(0, Some(&STILL), &scan(&Pose2::default()), &[])
            .unwrap();
    }
    f
}

/// [`mapped`], then its odometry reports a 0.5 rad turn that did not happen (a burst far
/// outside its noise model): the filter is now confident and wrong, and every landmark's
/// sighting is far outside the outlier gate.
fn slipped(consensus: Option<GateConsensus>) -> EkfSlam {
    let mut f = mapped(consensus);
    let slip = Control::Velocity {
        v: 0.0,
        w: 5.0,
        dt: 0.1,
    };
    f.step(0, Some(&slip), &[], &[]).unwrap();
    f
}

/// [`slipped`], then `after` scans of the whole ring: the heading error and the refused count.
fn burst(consensus: Option<GateConsensus>, after: usize) -> (f64, u64, EkfSlam) {
    let truth = Pose2::default();
    let mut f = slipped(consensus);
    for _ in 0..after {
        f.step(0, Some(&STILL), &scan(&truth), &[]).unwrap();
    }
    let err = wrap_angle(f.robot_pose(0).theta - truth.theta).abs();
    (err, f.stats().rejected_outlier, f)
}

#[test]
fn a_confident_wrong_heading_stays_wrong_without_the_rule_and_recovers_with_it() {
    let (without, refused, _) = burst(None, 3);
    assert!(without > 0.45, "heading error {without}");
    assert_eq!(refused, 24, "every sighting of every scan refused");
    let (with, refused, f) = burst(Some(GateConsensus::default()), 3);
    assert!(with < 0.01, "heading error {with}");
    assert_eq!(refused, 0, "the refusals were applied");
    let nees = f.pose_nees(0, &Pose2::default());
    assert!(nees < 12.0, "pose NEES {nees}");
}

#[test]
fn a_misread_of_one_landmark_is_still_refused() {
    let truth = Pose2::default();
    let mut f = mapped(Some(GateConsensus::default()));
    let before = f.robot_pose(0);
    // Ten scans running, L0's barcode is read where L4 is: one landmark, however often.
    for _ in 0..10 {
        let mut obs = scan(&truth);
        obs[0].bearing = obs[4].bearing;
        let report = f.step(0, Some(&STILL), &obs, &[]).unwrap();
        assert_eq!(report.outcomes[0].reason, Some(RejectReason::OutlierGate));
        assert!(report.outcomes[1..]
            .iter()
            .all(|o| o.status == SightingStatus::Updated));
    }
    let after = f.robot_pose(0);
    assert!((after.theta - before.theta).abs() < 1e-3);
    assert!((after.x - before.x).hypot(after.y - before.y) < 1e-3);
}

#[test]
fn fewer_landmarks_than_the_rule_asks_are_refused() {
    let truth = Pose2::default();
    let rule = GateConsensus {
        landmarks: 3,
        window_s: 1.0,
    };
    let mut f = slipped(Some(rule));
    // Only two landmarks in view, scan after scan: never three distinct refusals.
    for _ in 0..3 {
        let obs: Vec<Observation> = scan(&truth).into_iter().take(2).collect();
        let report = f.step(0, Some(&STILL), &obs, &[]).unwrap();
        assert!(report
            .outcomes
            .iter()
            .all(|o| o.reason == Some(RejectReason::OutlierGate)));
    }
    // A third landmark in view: the rule fires.
    let obs: Vec<Observation> = scan(&truth).into_iter().take(3).collect();
    let report = f.step(0, Some(&STILL), &obs, &[]).unwrap();
    assert!(report
        .outcomes
        .iter()
        .all(|o| o.status == SightingStatus::Updated));
}

/// A snapshot carries each robot's recent refusals and its clock: the restored filter goes on
/// bit for bit as the original, also in the middle of a run of refusals.
#[test]
fn a_restored_filter_weighs_refusals_as_the_original() {
    let rule = GateConsensus {
        landmarks: 3,
        window_s: 1.0,
    };
    let truth = Pose2::default();
    let mut f = slipped(Some(rule));
    // Two landmarks refused: one more makes three.
    let two: Vec<Observation> = scan(&truth).into_iter().take(2).collect();
    f.step(0, Some(&STILL), &two, &[]).unwrap();
    let snap = f.snapshot();
    assert_eq!(snap.gate_records.len(), 1);
    assert_eq!(snap.gate_records[0].refused.len(), 2);
    let mut g = EkfSlam::restore(f.config().clone(), f.robot_models(), snap).unwrap();
    let third: Vec<Observation> = scan(&truth).into_iter().skip(2).take(1).collect();
    let a = f.step(0, Some(&STILL), &third, &[]).unwrap();
    let b = g.step(0, Some(&STILL), &third, &[]).unwrap();
    assert_eq!(a.outcomes[0].status, SightingStatus::Updated);
    assert_eq!(a.outcomes, b.outcomes);
    let (pa, pb) = (f.robot_pose(0), g.robot_pose(0));
    assert_eq!(
        (pa.x.to_bits(), pa.y.to_bits(), pa.theta.to_bits()),
        (pb.x.to_bits(), pb.y.to_bits(), pb.theta.to_bits())
    );
}
