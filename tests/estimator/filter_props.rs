//! Property tests: whatever a client sends, the filter either refuses it with a typed error and
//! no change, or applies it and stays finite, symmetric and positive semi-definite.

use nalgebra::Matrix3;
use proptest::prelude::*;
use slamd::slam::*;

fn any_f64() -> impl Strategy<Value = f64> {
    prop_oneof![
        8 => -50.0..50.0f64,
        1 => Just(0.0),
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(-1e300),
        1 => Just(1e-300),
    ]
}

fn observation(mode: AssociationMode) -> impl Strategy<Value = Observation> {
    (
        any_f64(),
        any_f64(),
        0..6u8,
        proptest::option::of(0.0..3.0f64),
    )
        .prop_map(move |(r, b, name, sig)| Observation {
            range: r,
            bearing: b,
            landmark: match (mode, name) {
                (AssociationMode::Known, _) | (_, 0..=2) => Some(format!("L{name}")),
                _ => None,
            },
            signature: sig,
        })
}

fn control() -> impl Strategy<Value = Option<Control>> {
    proptest::option::of(
        (any_f64(), any_f64(), any_f64()).prop_map(|(v, w, dt)| Control::Velocity { v, w, dt }),
    )
}

fn mode() -> impl Strategy<Value = (AssociationMode, UpdateOrder, bool)> {
    (
        prop_oneof![
            Just(AssociationMode::Known),
            Just(AssociationMode::Nearest),
            Just(AssociationMode::Jcbb)
        ],
        prop_oneof![Just(UpdateOrder::Sequential), Just(UpdateOrder::Joint)],
        any::<bool>(),
    )
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    #[test]
    fn any_input_is_refused_cleanly_or_applied_soundly(
        (mode, update, prune) in mode(),
        steps in proptest::collection::vec((control(), proptest::collection::vec(observation(AssociationMode::Nearest), 0..6)), 1..25),
    ) {
        let cfg = FilterConfig {
            update,
            association: AssociationConfig { mode, ..Default::default() },
            landmarks: LandmarkPolicy {
                confirm_after: if mode == AssociationMode::Known { 1 } else { 2 },
                prune: prune.then(PrunePolicy::default),
                max_landmarks: 8,
                ..Default::default()
            },
            ..Default::default()
        };
        let robot = RobotModel {
            region: SensorRegion { max_range: 30.0, fov: std::f64::consts::PI },
            ..RobotModel::default()
        };
        let mut f = EkfSlam::new(cfg.clone(), &[(robot, Pose2::default(), Matrix3::identity() * 1e-3)]);
        for (u, obs) in steps {
            let obs: Vec<Observation> = obs
                .into_iter()
                .map(|mut o| {
                    if mode == AssociationMode::Known && o.landmark.is_none() {
                        o.landmark = Some("L0".into());
                    }
                    o
                })
                .collect();
            let before = (f.state().mean().to_vec(), f.state().to_matrix());
            match f.step(0, u.as_ref(), &obs, &[]) {
                Err(_) => {
                    prop_assert_eq!(f.state().mean(), &before.0[..]);
                    prop_assert_eq!(f.state().to_matrix(), before.1);
                }
                Ok(rep) => {
                    prop_assert_eq!(rep.outcomes.len(), obs.len());
                    prop_assert!(f.state().mean().iter().all(|v| v.is_finite()), "non-finite mean");
                    let p = f.state().to_matrix();
                    prop_assert!(p.iter().all(|v| v.is_finite()), "non-finite covariance");
                    let min_eig = p.clone().symmetric_eigen().eigenvalues.min();
                    prop_assert!(min_eig > -1e-6 * p.abs().max().max(1.0), "P not PSD: {}", min_eig);
                    prop_assert!(f.landmarks().len() <= 8);
                    prop_assert!(f.robot_pose(0).theta > -std::f64::consts::PI && f.robot_pose(0).theta <= std::f64::consts::PI);
                }
            }
        }
    }
}
