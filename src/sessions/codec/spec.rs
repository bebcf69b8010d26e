//! Spec records: what a session was created from, its fleet and its smoother.

use nalgebra::Vector2;

use super::{matrix3, Dec, DecodeError, Enc, SPEC};
use crate::sessions::spec::{Fleet, RobotSpec, SessionSpec};
use crate::slam::{
    AckermannGeometry, AssociationConfig, AssociationMode, FilterConfig, GateConsensus, Initiation,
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
/// Flag: the outlier gate's refusals weighed together (its landmark count and window follow
/// the local-area fields); clear in records written before the option existed, which have
/// none.
const GATE_CONSENSUS: u8 = 64;

byte_tags!(UpdateOrder, "unknown update order" { Sequential = 0, Joint = 1, Iterated = 2 });
byte_tags!(AssociationMode, "unknown association mode" { Known = 0, Nearest = 1, Jcbb = 2 });
byte_tags!(Linearization, "unknown linearization" {
    Current = 0,
    FirstEstimate = 1,
    ObservabilityConstrained = 2,
});

/// Encodes a session spec. The order of the fields is the record format: the session's own
/// robot, the estimator's settings, a byte of flags, then what each flag says follows.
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
        gate_consensus,
    } = filter;
    let mut e = Enc::with_capacity(512);
    e.u8(SPEC);
    e.opt_str(name.as_deref());
    e.pose(initial_pose);
    e.f64s(initial_covariance.as_slice());
    e.model(robot);
    e.signature(signature);
    e.tag(update);
    e.association(association);
    e.landmark_policy(landmarks);
    // Fields added after the first format come after the ones before them.
    e.f64(robot.sensor.range_std_per_m);
    e.tag(linearization);
    e.u8(flags(filter, fleet));
    if fleet.is_multi() {
        e.fleet(fleet);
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
    if let Some(GateConsensus {
        landmarks,
        window_s,
    }) = gate_consensus
    {
        e.u32(*landmarks);
        e.f64(*window_s);
    }
    e.buf
}

/// The flags byte of a spec record: which optional parts follow it.
fn flags(filter: &FilterConfig, fleet: &Fleet) -> u8 {
    let mut flags = 0;
    if fleet.is_multi() {
        flags |= MULTI;
    }
    if let Some(s) = &filter.smoother {
        flags |= SMOOTHER | if s.on_time { ON_TIME } else { 0 };
    }
    if filter.landmarks.initiation == Initiation::Tentative {
        flags |= TENTATIVE;
    }
    if filter.calibration.is_some() {
        flags |= CALIBRATION;
    }
    if filter.local_area.is_some() {
        flags |= LOCAL_AREA;
    }
    if filter.gate_consensus.is_some() {
        flags |= GATE_CONSENSUS;
    }
    flags
}

impl Enc {
    fn signature(&mut self, signature: &SignatureMode) {
        match signature {
            SignatureMode::Ignore => self.u8(0),
            SignatureMode::Label => self.u8(1),
            SignatureMode::State { std } => {
                self.u8(2);
                self.f64(*std);
            }
        }
    }

    fn association(&mut self, association: &AssociationConfig) {
        let AssociationConfig {
            mode,
            outlier_gate,
            match_gate,
            new_landmark_gate,
        } = association;
        self.tag(mode);
        self.f64(*outlier_gate);
        self.f64(*match_gate);
        self.f64(*new_landmark_gate);
    }

    /// A landmark policy but its initiation (which is in the flags).
    fn landmark_policy(&mut self, landmarks: &LandmarkPolicy) {
        let LandmarkPolicy {
            confirm_after,
            provisional_timeout,
            provisional_max_misses,
            prune,
            initiation: _,
            max_landmarks,
        } = landmarks;
        self.u32(*confirm_after);
        self.u64(*provisional_timeout);
        self.u32(*provisional_max_misses);
        match prune {
            None => self.u8(0),
            Some(PrunePolicy {
                hit,
                miss,
                threshold,
                max,
            }) => {
                self.u8(1);
                for x in [hit, miss, threshold, max] {
                    self.f64(*x);
                }
            }
        }
        self.u64(*max_landmarks as u64);
    }

    /// A fleet's reorder window and robots.
    fn fleet(&mut self, fleet: &Fleet) {
        let Fleet {
            robots,
            reorder_window,
        } = fleet;
        self.f64(*reorder_window);
        self.len(robots.len());
        for r in robots {
            let RobotSpec {
                name,
                model,
                initial_pose,
                initial_covariance,
            } = r;
            self.str(name);
            self.pose(initial_pose);
            self.f64s(initial_covariance.as_slice());
            self.model(model);
            self.f64(model.sensor.range_std_per_m);
            self.f64(model.marker.x);
            self.f64(model.marker.y);
        }
    }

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
    let signature = d.signature()?;
    let update = d.tag()?;
    let association = d.association()?;
    let mut landmarks = d.landmark_policy()?;
    robot.sensor.range_std_per_m = d.f64()?;
    let linearization = d.tag()?;
    let flags = d.flags(
        MULTI | SMOOTHER | ON_TIME | TENTATIVE | CALIBRATION | LOCAL_AREA | GATE_CONSENSUS,
    )?;
    if flags & TENTATIVE != 0 {
        landmarks.initiation = Initiation::Tentative;
    }
    let fleet = if flags & MULTI != 0 {
        d.fleet()?
    } else {
        Fleet::default()
    };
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
        Some(OdometryCalibration {
            prior_std: d.three("calibration prior: 3 values expected")?,
            random_walk: d.three("calibration walk: 3 values expected")?,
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
    let gate_consensus = if flags & GATE_CONSENSUS != 0 {
        Some(GateConsensus {
            landmarks: d.u32()?,
            window_s: d.f64()?,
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
            landmarks,
            smoother,
            calibration,
            local_area,
            gate_consensus,
        },
        robot,
        initial_pose,
        initial_covariance,
    };
    Ok((spec, fleet))
}

impl Dec<'_> {
    /// [`Enc::signature`]'s output.
    fn signature(&mut self) -> Result<SignatureMode, DecodeError> {
        Ok(match self.u8()? {
            0 => SignatureMode::Ignore,
            1 => SignatureMode::Label,
            2 => SignatureMode::State { std: self.f64()? },
            _ => return self.err("unknown signature mode"),
        })
    }

    /// [`Enc::association`]'s output.
    fn association(&mut self) -> Result<AssociationConfig, DecodeError> {
        Ok(AssociationConfig {
            mode: self.tag()?,
            outlier_gate: self.f64()?,
            match_gate: self.f64()?,
            new_landmark_gate: self.f64()?,
        })
    }

    /// [`Enc::landmark_policy`]'s output, its initiation provisional until the flags say.
    fn landmark_policy(&mut self) -> Result<LandmarkPolicy, DecodeError> {
        let confirm_after = self.u32()?;
        let provisional_timeout = self.u64()?;
        let provisional_max_misses = self.u32()?;
        let prune = if self.bool()? {
            Some(PrunePolicy {
                hit: self.f64()?,
                miss: self.f64()?,
                threshold: self.f64()?,
                max: self.f64()?,
            })
        } else {
            None
        };
        let max_landmarks = usize::try_from(self.u64()?).unwrap_or(usize::MAX);
        Ok(LandmarkPolicy {
            confirm_after,
            provisional_timeout,
            provisional_max_misses,
            prune,
            initiation: Initiation::Provisional,
            max_landmarks,
        })
    }

    /// [`Enc::fleet`]'s output.
    fn fleet(&mut self) -> Result<Fleet, DecodeError> {
        let mut fleet = Fleet {
            reorder_window: self.f64()?,
            ..Fleet::default()
        };
        let n = self.count(100)?;
        for _ in 0..n {
            let name = self.str()?;
            let initial_pose = self.pose()?;
            let initial_covariance = matrix3(self)?;
            let mut model = self.model()?;
            model.sensor.range_std_per_m = self.f64()?;
            model.marker = Vector2::new(self.f64()?, self.f64()?);
            fleet.robots.push(RobotSpec {
                name,
                model,
                initial_pose,
                initial_covariance,
            });
        }
        Ok(fleet)
    }

    /// Three `f64`s written by [`Enc::f64s`].
    fn three(&mut self, what: &'static str) -> Result<[f64; 3], DecodeError> {
        let v = self.f64s()?;
        match v.try_into() {
            Ok(a) => Ok(a),
            Err(_) => self.err(what),
        }
    }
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

    /// The gate consensus rule is its own flag and fields, after every part before it.
    #[test]
    fn gate_consensus_specs_round_trip() {
        let filter = FilterConfig {
            update: UpdateOrder::Joint,
            calibration: Some(OdometryCalibration::default()),
            ..FilterConfig::default()
        };
        let spec = |gate_consensus| SessionSpec {
            name: None,
            filter: FilterConfig {
                gate_consensus,
                ..filter
            },
            robot: RobotModel::default(),
            initial_pose: Pose2::new(0.0, 1.0, 0.5),
            initial_covariance: Matrix3::identity() * 0.01,
        };
        let with = spec(Some(GateConsensus {
            landmarks: 4,
            window_s: 2.5,
        }));
        let b = encode_spec(&with, &Fleet::default());
        assert_eq!(decode_spec(&b).expect("decodes").0, with);
        let plain = encode_spec(&spec(None), &Fleet::default());
        assert_eq!(b.len(), plain.len() + 12, "a u32 and an f64 more");
    }

    /// A spec with every optional part, encoded to the exact bytes it had before the encoder
    /// was split into parts: the record format is what stores hold, so a refactor must not
    /// move a byte (a change of format is a new flag or version, never a silent shift).
    #[test]
    fn a_full_spec_keeps_its_exact_bytes() {
        let mut robot = RobotModel {
            motion: MotionModel::Ackermann(AckermannGeometry {
                wheelbase: 2.5,
                encoder_offset: 0.1,
            }),
            ..RobotModel::default()
        };
        robot.sensor.range_std_per_m = 0.02;
        robot.region.max_range = 30.0;
        let spec = SessionSpec {
            name: Some("full".into()),
            filter: FilterConfig {
                signature: SignatureMode::State { std: 0.2 },
                update: UpdateOrder::Joint,
                linearization: Linearization::FirstEstimate,
                association: AssociationConfig {
                    mode: AssociationMode::Jcbb,
                    ..AssociationConfig::default()
                },
                landmarks: LandmarkPolicy {
                    prune: Some(PrunePolicy::default()),
                    initiation: Initiation::Tentative,
                    confirm_after: 5,
                    ..LandmarkPolicy::default()
                },
                smoother: Some(SmootherConfig {
                    keyframe_every: 0.5,
                    slots: 3,
                    on_time: true,
                }),
                calibration: Some(OdometryCalibration::default()),
                local_area: Some(LocalAreaConfig {
                    cell: 12.0,
                    margin: Some(40.0),
                }),
                // Added after these bytes were pinned: its own test below.
                gate_consensus: None,
            },
            robot,
            initial_pose: Pose2::new(1.0, 2.0, 0.5),
            initial_covariance: Matrix3::identity() * 0.01,
        };
        let fleet = Fleet {
            robots: vec![RobotSpec {
                name: "r2".into(),
                model: RobotModel {
                    marker: Vector2::new(0.1, -0.2),
                    ..robot
                },
                initial_pose: Pose2::new(3.0, -1.0, 0.2),
                initial_covariance: Matrix3::identity() * 0.5,
            }],
            reorder_window: 0.25,
        };
        let bytes = encode_spec(&spec, &fleet);
        assert_eq!(
            (bytes.len(), crate::sessions::journal::crc(&[&bytes])),
            (845, 770_227_571),
            "the record format moved"
        );
        assert_eq!(decode_spec(&bytes).expect("decodes"), (spec, fleet));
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
        for l in [
            Linearization::Current,
            Linearization::FirstEstimate,
            Linearization::ObservabilityConstrained,
        ] {
            assert_eq!(Linearization::from_tag(l.tag()), Some(l));
        }
        assert_eq!(UpdateOrder::from_tag(3), None);
        assert_eq!(Linearization::from_tag(3), None);
    }
}
