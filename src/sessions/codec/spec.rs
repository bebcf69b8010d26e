//! Spec records: what a session was created from, its fleet and its smoother.

use nalgebra::Vector2;

use super::{matrix3, Dec, DecodeError, Enc, SPEC};
use crate::sessions::spec::{Fleet, RobotSpec, SessionSpec};
use crate::slam::{
    AckermannGeometry, AssociationConfig, AssociationMode, FilterConfig, Initiation,
    LandmarkPolicy, Linearization, LocalAreaConfig, MotionModel, MotionNoise, OdometryCalibration,
    PrunePolicy, RobotModel, SensorModel, SensorRegion, SignatureMode, SmootherConfig, UpdateOrder,
};

/// Flag: a multi-robot session (its fleet follows).
const MULTI: u8 = 1;
/// Flag: a smoother (its keyframe spacing and slots follow).
const SMOOTHER: u8 = 2;
/// Flag: the smoother's keyframe clock is on time ([`SmootherConfig::on_time`]).
const ON_TIME: u8 = 4;
/// Flag: new features wait in the state ([`Initiation::Tentative`]); clear in records written
/// before the option existed, which are [`Initiation::Provisional`].
const TENTATIVE: u8 = 8;
/// Flag: odometry calibration states (their prior σ and random walk follow, after the
/// smoother's); clear in records written before the option existed, which have none.
const CALIBRATION: u8 = 32;
/// Flag: the exact local-area mode (its cell and margin follow the smoother's fields); clear
/// in records written before the option existed, which are dense.
const LOCAL_AREA: u8 = 16;

byte_tags!(UpdateOrder, "unknown update order" { Sequential = 0, Joint = 1, Iterated = 2 });
byte_tags!(AssociationMode, "unknown association mode" { Known = 0, Nearest = 1, Jcbb = 2 });
byte_tags!(Linearization, "unknown linearization" { Current = 0, FirstEstimate = 1 });

/// Encodes a session spec.
pub(crate) fn encode_spec(spec: &SessionSpec, fleet: &Fleet) -> Vec<u8> {
    let SessionSpec {
        name,
        filter,
        robot,
        initial_pose,
        initial_covariance,
    } = spec;
    let FilterConfig {
        signature,
        update,
        linearization,
        association,
        landmarks,
        smoother,
        calibration,
        local_area,
    } = filter;
    let mut e = Enc::with_capacity(512);
    e.u8(SPEC);
    e.opt_str(name.as_deref());
    e.pose(initial_pose);
    e.f64s(initial_covariance.as_slice());
    e.model(robot);
    match signature {
        SignatureMode::Ignore => e.u8(0),
        SignatureMode::Label => e.u8(1),
        SignatureMode::State { std } => {
            e.u8(2);
            e.f64(*std);
        }
    }
    e.tag(update);
    let AssociationConfig {
        mode,
        outlier_gate,
        match_gate,
        new_landmark_gate,
    } = association;
    e.tag(mode);
    e.f64(*outlier_gate);
    e.f64(*match_gate);
    e.f64(*new_landmark_gate);
    let LandmarkPolicy {
        confirm_after,
        provisional_timeout,
        provisional_max_misses,
        prune,
        initiation,
        max_landmarks,
    } = landmarks;
    e.u32(*confirm_after);
    e.u64(*provisional_timeout);
    e.u32(*provisional_max_misses);
    match prune {
        None => e.u8(0),
        Some(PrunePolicy {
            hit,
            miss,
            threshold,
            max,
        }) => {
            e.u8(1);
            for x in [hit, miss, threshold, max] {
                e.f64(*x);
            }
        }
    }
    e.u64(*max_landmarks as u64);
    e.f64(robot.sensor.range_std_per_m);
    e.tag(linearization);
    let mut flags = 0;
    if fleet.is_multi() {
        flags |= MULTI;
    }
    if let Some(s) = smoother {
        flags |= SMOOTHER | if s.on_time { ON_TIME } else { 0 };
    }
    if *initiation == Initiation::Tentative {
        flags |= TENTATIVE;
    }
    if calibration.is_some() {
        flags |= CALIBRATION;
    }
    if local_area.is_some() {
        flags |= LOCAL_AREA;
    }
    e.u8(flags);
    if fleet.is_multi() {
        let Fleet {
            robots,
            reorder_window,
        } = fleet;
        e.f64(*reorder_window);
        e.len(robots.len());
        for r in robots {
            let RobotSpec {
                name,
                model,
                initial_pose,
                initial_covariance,
            } = r;
            e.str(name);
            e.pose(initial_pose);
            e.f64s(initial_covariance.as_slice());
            e.model(model);
            e.f64(model.sensor.range_std_per_m);
            e.f64(model.marker.x);
            e.f64(model.marker.y);
        }
    }
    // `on_time` is in the flags.
    if let Some(SmootherConfig {
        keyframe_every,
        slots,
        on_time: _,
    }) = smoother
    {
        e.f64(*keyframe_every);
        e.u64(*slots as u64);
    }
    if let Some(OdometryCalibration {
        prior_std,
        random_walk,
    }) = calibration
    {
        e.f64s(prior_std);
        e.f64s(random_walk);
    }
    if let Some(LocalAreaConfig { cell, margin }) = local_area {
        e.f64(*cell);
        e.opt_f64(*margin);
    }
    e.buf
}

impl Enc {
    /// A robot's motion model, its noise, its sensor and the sensor's region. The sensor's
    /// range-dependent noise, added later, is written after (by the callers), and a fleet
    /// robot's marker after that.
    fn model(&mut self, model: &RobotModel) {
        let RobotModel {
            motion,
            motion_noise,
            sensor,
            region,
            marker: _,
        } = model;
        let e = self;
        match motion {
            MotionModel::Velocity => e.u8(0),
            MotionModel::Odometry => e.u8(1),
            MotionModel::Ackermann(AckermannGeometry {
                wheelbase,
                encoder_offset,
            }) => {
                e.u8(2);
                e.f64(*wheelbase);
                e.f64(*encoder_offset);
            }
        }
        let MotionNoise { alphas, pose_noise } = motion_noise;
        e.f64s(alphas);
        e.f64s(pose_noise.as_slice());
        let SensorModel {
            range_std,
            range_std_per_m: _,
            bearing_std,
            offset,
        } = sensor;
        e.f64(*range_std);
        e.f64(*bearing_std);
        e.pose(offset);
        let SensorRegion { max_range, fov } = region;
        e.f64(*max_range);
        e.f64(*fov);
    }
}

impl Dec<'_> {
    /// [`Enc::model`]'s output: the range-dependent sensor noise 0 and the marker at the
    /// robot's origin until the callers read them.
    fn model(&mut self) -> Result<RobotModel, DecodeError> {
        let d = self;
        let motion = match d.u8()? {
            0 => MotionModel::Velocity,
            1 => MotionModel::Odometry,
            2 => MotionModel::Ackermann(AckermannGeometry {
                wheelbase: d.f64()?,
                encoder_offset: d.f64()?,
            }),
            _ => return d.err("unknown motion model"),
        };
        let alphas = d.f64s()?;
        let alphas: [f64; 4] = match alphas.try_into() {
            Ok(a) => a,
            Err(_) => return d.err("alphas: 4 values expected"),
        };
        let pose_noise = matrix3(d)?;
        let sensor = SensorModel {
            range_std: d.f64()?,
            range_std_per_m: 0.0,
            bearing_std: d.f64()?,
            offset: d.pose()?,
        };
        let region = SensorRegion {
            max_range: d.f64()?,
            fov: d.f64()?,
        };
        Ok(RobotModel {
            motion,
            motion_noise: MotionNoise { alphas, pose_noise },
            sensor,
            region,
            marker: Vector2::zeros(),
        })
    }
}

/// Decodes [`encode_spec`]'s output.
pub(crate) fn decode_spec(buf: &[u8]) -> Result<(SessionSpec, Fleet), DecodeError> {
    let mut d = Dec::new(buf);
    d.format(SPEC)?;
    let name = d.opt_str()?;
    let initial_pose = d.pose()?;
    let initial_covariance = matrix3(&mut d)?;
    let mut robot = d.model()?;
    let signature = match d.u8()? {
        0 => SignatureMode::Ignore,
        1 => SignatureMode::Label,
        2 => SignatureMode::State { std: d.f64()? },
        _ => return d.err("unknown signature mode"),
    };
    let update = d.tag()?;
    let association = AssociationConfig {
        mode: d.tag()?,
        outlier_gate: d.f64()?,
        match_gate: d.f64()?,
        new_landmark_gate: d.f64()?,
    };
    let confirm_after = d.u32()?;
    let provisional_timeout = d.u64()?;
    let provisional_max_misses = d.u32()?;
    let prune = if d.bool()? {
        Some(PrunePolicy {
            hit: d.f64()?,
            miss: d.f64()?,
            threshold: d.f64()?,
            max: d.f64()?,
        })
    } else {
        None
    };
    let max_landmarks = usize::try_from(d.u64()?).unwrap_or(usize::MAX);
    robot.sensor.range_std_per_m = d.f64()?;
    let linearization = d.tag()?;
    let flags = d.flags(MULTI | SMOOTHER | ON_TIME | TENTATIVE | CALIBRATION | LOCAL_AREA)?;
    let mut fleet = Fleet::default();
    if flags & MULTI != 0 {
        fleet.reorder_window = d.f64()?;
        let n = d.count(100)?;
        for _ in 0..n {
            let name = d.str()?;
            let initial_pose = d.pose()?;
            let initial_covariance = matrix3(&mut d)?;
            let mut model = d.model()?;
            model.sensor.range_std_per_m = d.f64()?;
            model.marker = Vector2::new(d.f64()?, d.f64()?);
            fleet.robots.push(RobotSpec {
                name,
                model,
                initial_pose,
                initial_covariance,
            });
        }
    }
    let smoother = if flags & SMOOTHER != 0 {
        let keyframe_every = d.f64()?;
        let slots = usize::try_from(d.u64()?).unwrap_or(usize::MAX);
        Some(SmootherConfig {
            keyframe_every,
            slots,
            on_time: flags & ON_TIME != 0,
        })
    } else {
        None
    };
    let calibration = if flags & CALIBRATION != 0 {
        let three = |d: &mut Dec, what: &'static str| -> Result<[f64; 3], DecodeError> {
            let v = d.f64s()?;
            match v.try_into() {
                Ok(a) => Ok(a),
                Err(_) => d.err(what),
            }
        };
        Some(OdometryCalibration {
            prior_std: three(&mut d, "calibration prior: 3 values expected")?,
            random_walk: three(&mut d, "calibration walk: 3 values expected")?,
        })
    } else {
        None
    };
    let local_area = if flags & LOCAL_AREA != 0 {
        Some(LocalAreaConfig {
            cell: d.f64()?,
            margin: d.opt_f64()?,
        })
    } else {
        None
    };
    d.end()?;
    let spec = SessionSpec {
        name,
        filter: FilterConfig {
            signature,
            update,
            linearization,
            association,
            landmarks: LandmarkPolicy {
                confirm_after,
                provisional_timeout,
                provisional_max_misses,
                prune,
                initiation: if flags & TENTATIVE != 0 {
                    Initiation::Tentative
                } else {
                    Initiation::Provisional
                },
                max_landmarks,
            },
            smoother,
            calibration,
            local_area,
        },
        robot,
        initial_pose,
        initial_covariance,
    };
    Ok((spec, fleet))
}

#[cfg(test)]
mod tests {
    use nalgebra::Matrix3;

    use super::super::ByteTag;
    use super::*;
    use crate::slam::Pose2;

    #[test]
    fn specs_keep_an_infinite_range() {
        let spec = SessionSpec {
            name: Some("r1".into()),
            filter: FilterConfig {
                signature: SignatureMode::State { std: 0.2 },
                landmarks: LandmarkPolicy {
                    prune: Some(PrunePolicy::default()),
                    ..LandmarkPolicy::default()
                },
                ..FilterConfig::default()
            },
            robot: RobotModel {
                motion: MotionModel::Ackermann(AckermannGeometry {
                    wheelbase: 2.5,
                    encoder_offset: 0.1,
                }),
                ..RobotModel::default()
            },
            initial_pose: Pose2::new(1.0, 2.0, 0.5),
            initial_covariance: Matrix3::identity() * 0.01,
        };
        assert!(spec.robot.region.max_range.is_infinite());
        let b = encode_spec(&spec, &Fleet::default());
        assert_eq!(b[0], SPEC);
        let (back, fleet) = decode_spec(&b).expect("decodes");
        assert_eq!(back, spec);
        assert!(!fleet.is_multi());
        let fleet = Fleet {
            robots: vec![RobotSpec {
                name: "r2".into(),
                model: RobotModel {
                    marker: Vector2::new(0.1, -0.2),
                    ..spec.robot
                },
                initial_pose: Pose2::new(3.0, -1.0, 0.2),
                initial_covariance: Matrix3::identity() * 0.5,
            }],
            reorder_window: 0.25,
        };
        let (back, fleet_back) = decode_spec(&encode_spec(&spec, &fleet)).expect("decodes");
        assert_eq!((back, fleet_back), (spec, fleet));
    }

    #[test]
    fn specs_keep_the_filter_options() {
        let mut spec = SessionSpec {
            name: None,
            filter: FilterConfig::default(),
            robot: RobotModel::default(),
            initial_pose: Pose2::new(1.0, 2.0, 0.5),
            initial_covariance: Matrix3::identity() * 0.01,
        };
        spec.robot.sensor.range_std_per_m = 0.139;
        spec.filter.linearization = Linearization::FirstEstimate;
        assert_eq!(
            decode_spec(&encode_spec(&spec, &Fleet::default()))
                .expect("decodes")
                .0,
            spec
        );
        spec.filter.linearization = Linearization::Current;
        spec.filter.update = UpdateOrder::Iterated;
        assert_eq!(
            decode_spec(&encode_spec(&spec, &Fleet::default()))
                .expect("decodes")
                .0,
            spec
        );
        // Odometry calibration: its flag and values; a record without the flag (every record
        // written before the option) decodes as none.
        let plain = encode_spec(&spec, &Fleet::default());
        spec.filter.calibration = Some(OdometryCalibration {
            prior_std: [0.05, 0.01, 0.001],
            random_walk: [1e-6, 2e-6, 1e-9],
        });
        let with = encode_spec(&spec, &Fleet::default());
        assert_eq!(with.len(), plain.len() + 2 * (8 + 3 * 8));
        assert_eq!(decode_spec(&with).expect("decodes").0, spec);
        assert_eq!(
            decode_spec(&plain).expect("decodes").0.filter.calibration,
            None
        );
        // A byte that is no update order is an error, not a default.
        assert_eq!(
            Dec::new(&[9]).tag::<UpdateOrder>().unwrap_err().what,
            "unknown update order"
        );
    }

    /// A smoother's keyframe clock (on time, or the strict one of sessions made before) is
    /// kept in the flags.
    #[test]
    fn smoother_specs_keep_their_keyframe_clock() {
        for on_time in [true, false] {
            let spec = SessionSpec {
                name: Some("s".into()),
                filter: FilterConfig {
                    smoother: Some(SmootherConfig {
                        keyframe_every: 0.5,
                        slots: 12,
                        on_time,
                    }),
                    ..FilterConfig::default()
                },
                robot: RobotModel::default(),
                initial_pose: Pose2::new(0.0, 1.0, 0.5),
                initial_covariance: Matrix3::identity() * 0.01,
            };
            let b = encode_spec(&spec, &Fleet::default());
            assert_eq!(decode_spec(&b).expect("decodes").0, spec);
        }
    }

    #[test]
    fn byte_tags_round_trip_and_refuse_unknown_bytes() {
        for u in [
            UpdateOrder::Sequential,
            UpdateOrder::Joint,
            UpdateOrder::Iterated,
        ] {
            assert_eq!(UpdateOrder::from_tag(u.tag()), Some(u));
        }
        for m in [
            AssociationMode::Known,
            AssociationMode::Nearest,
            AssociationMode::Jcbb,
        ] {
            assert_eq!(AssociationMode::from_tag(m.tag()), Some(m));
        }
        for l in [Linearization::Current, Linearization::FirstEstimate] {
            assert_eq!(Linearization::from_tag(l.tag()), Some(l));
        }
        assert_eq!(UpdateOrder::from_tag(3), None);
        assert_eq!(Linearization::from_tag(2), None);
    }
}
