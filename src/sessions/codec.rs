//! The binary encoding of what the store keeps: batches (the input log), session specs and
//! checkpoints.
//!
//! Little-endian, length-prefixed, every `f64` as its exact bit pattern (JSON cannot carry the
//! `∞` of an unlimited sensor range, and recovery must be bit-identical). Each record starts
//! with a format byte so that a later format can still read older records. Encoders
//! destructure their types without `..`, so a field added to a domain type fails to compile
//! here instead of being silently dropped from the log.
//!
//! Decoding never panics and never allocates more than the input could hold: a corrupt length
//! is an error, not an out-of-memory abort.

use std::time::Duration;

use nalgebra::{Matrix2, Matrix3, Vector2};

use super::seqs::SeqRuns;
use super::session::{
    Checkpoint, FleetProgress, KeyframeRecord, RobotProgress, StepInput, TrajectoryPoint,
};
use super::spec::{Fleet, RobotSpec, SessionSpec};
use crate::slam::{
    AckermannGeometry, AssociationConfig, AssociationMode, CloneRing, Control, FilterConfig,
    FilterSnapshot, FilterStats, Landmark, LandmarkPolicy, Linearization, MotionModel, MotionNoise,
    Observation, Pose2, Provisional, PrunePolicy, RobotModel, RobotSighting, SensorModel,
    SensorRegion, SignatureMode, SmootherConfig, UpdateOrder,
};

/// Format of batch records.
const BATCH_V1: u8 = 1;
/// Batch records of multi-robot sessions: a flush flag, and per step its robot and its
/// robot-to-robot sightings. Single-robot batches are still written as V1.
const BATCH_V2: u8 = 2;
/// Format of spec records: V1 as first written; V2 appends the range-dependent range noise and
/// the linearisation, and knows the iterated update order; V3 is V2 followed by the fleet
/// (multi-robot sessions only).
const SPEC_V1: u8 = 1;
const SPEC_V2: u8 = 2;
const SPEC_V3: u8 = 3;
/// V2, then a multi-robot flag and (if set) the fleet as in V3, then the smoother; written only
/// for sessions with a smoother, so every other spec is written as before.
const SPEC_V4: u8 = 4;
/// V4's layout; the version itself says the smoother's keyframe clock is on time
/// ([`SmootherConfig::on_time`]). V4 specs decode with the old, strict clock.
const SPEC_V5: u8 = 5;
/// Format of checkpoint records: V2 adds each landmark's first estimate; V3 is V2 followed by
/// the fleet's ordering state (multi-robot sessions only).
const CHECKPOINT_V1: u8 = 1;
const CHECKPOINT_V2: u8 = 2;
const CHECKPOINT_V3: u8 = 3;
/// V2, then a multi-robot flag and (if set) the fleet's state as in V3, then the keyframe rings
/// and records of a smoother; written only for sessions with a smoother.
const CHECKPOINT_V4: u8 = 4;
/// What every checkpoint is written as since seqs are remembered (see
/// [`super::seqs`]): V2, then a flags byte (1: multi-robot, 2: smoother), the fleet's state as
/// in V3 followed by each robot's accepted seq runs, the smoother's part as in V4, and for a
/// single robot its applied seq runs. Older versions decode with every seq up to the last
/// applied one counting as applied.
const CHECKPOINT_V5: u8 = 5;
/// Format of trajectory segments.
const POINTS_V1: u8 = 1;
/// Points with their robot (multi-robot sessions only).
const POINTS_V2: u8 = 2;

/// Why a record could not be decoded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{what} at byte {at}")]
pub struct DecodeError {
    /// What was wrong.
    pub what: &'static str,
    /// Where.
    pub at: usize,
}

/// An append-only byte buffer with typed writers.
#[derive(Debug, Default)]
pub(crate) struct Enc {
    buf: Vec<u8>,
}

impl Enc {
    fn with_capacity(n: usize) -> Self {
        Self {
            buf: Vec::with_capacity(n),
        }
    }
    fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }
    fn u32(&mut self, v: u32) {
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    fn u64(&mut self, v: u64) {
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    fn len(&mut self, n: usize) {
        // Lengths beyond u32 cannot occur: limits bound batches and maps far below.
        self.u32(u32::try_from(n).unwrap_or(u32::MAX));
    }
    fn f64(&mut self, v: f64) {
        self.u64(v.to_bits());
    }
    fn f64s(&mut self, v: &[f64]) {
        self.u64(v.len() as u64);
        self.buf.reserve(v.len() * 8);
        for x in v {
            self.f64(*x);
        }
    }
    fn str(&mut self, s: &str) {
        self.len(s.len());
        self.buf.extend_from_slice(s.as_bytes());
    }
    fn opt_u64(&mut self, v: Option<u64>) {
        match v {
            None => self.u8(0),
            Some(x) => {
                self.u8(1);
                self.u64(x);
            }
        }
    }
    fn opt_f64(&mut self, v: Option<f64>) {
        match v {
            None => self.u8(0),
            Some(x) => {
                self.u8(1);
                self.f64(x);
            }
        }
    }
    fn opt_str(&mut self, v: Option<&str>) {
        match v {
            None => self.u8(0),
            Some(x) => {
                self.u8(1);
                self.str(x);
            }
        }
    }
    fn pose(&mut self, p: &Pose2) {
        let Pose2 { x, y, theta } = *p;
        self.f64(x);
        self.f64(y);
        self.f64(theta);
    }
    fn runs(&mut self, r: &SeqRuns) {
        self.len(r.runs.len());
        for (a, b) in &r.runs {
            self.u64(*a);
            self.u64(*b);
        }
    }
    fn duration(&mut self, d: Duration) {
        self.u64(d.as_secs());
        self.u32(d.subsec_nanos());
    }
}

/// A cursor over a record with typed readers.
pub(crate) struct Dec<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Dec<'a> {
    fn new(buf: &'a [u8]) -> Self {
        Self { buf, pos: 0 }
    }
    fn err<T>(&self, what: &'static str) -> Result<T, DecodeError> {
        Err(DecodeError { what, at: self.pos })
    }
    fn take(&mut self, n: usize) -> Result<&'a [u8], DecodeError> {
        if self.buf.len() - self.pos < n {
            return self.err("truncated record");
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8, DecodeError> {
        Ok(self.take(1)?[0])
    }
    fn u32(&mut self) -> Result<u32, DecodeError> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }
    fn u64(&mut self) -> Result<u64, DecodeError> {
        let b = self.take(8)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(u64::from_le_bytes(a))
    }
    fn f64(&mut self) -> Result<f64, DecodeError> {
        Ok(f64::from_bits(self.u64()?))
    }
    fn bool(&mut self) -> Result<bool, DecodeError> {
        match self.u8()? {
            0 => Ok(false),
            1 => Ok(true),
            _ => self.err("bad flag"),
        }
    }
    /// A count of items at least `min_size` bytes each, checked against what is left.
    fn count(&mut self, min_size: usize) -> Result<usize, DecodeError> {
        let n = self.u32()? as usize;
        if n.saturating_mul(min_size) > self.buf.len() - self.pos {
            return self.err("length beyond the record");
        }
        Ok(n)
    }
    fn f64s(&mut self) -> Result<Vec<f64>, DecodeError> {
        let n = self.u64()?;
        let n = usize::try_from(n).unwrap_or(usize::MAX);
        if n.saturating_mul(8) > self.buf.len() - self.pos {
            return self.err("length beyond the record");
        }
        let bytes = self.take(n * 8)?;
        Ok(bytes
            .chunks_exact(8)
            .map(|c| {
                let mut a = [0u8; 8];
                a.copy_from_slice(c);
                f64::from_bits(u64::from_le_bytes(a))
            })
            .collect())
    }
    fn str(&mut self) -> Result<String, DecodeError> {
        let n = self.count(1)?;
        let at = self.pos;
        let b = self.take(n)?;
        String::from_utf8(b.to_vec()).map_err(|_| DecodeError {
            what: "invalid UTF-8",
            at,
        })
    }
    fn opt_u64(&mut self) -> Result<Option<u64>, DecodeError> {
        Ok(if self.bool()? {
            Some(self.u64()?)
        } else {
            None
        })
    }
    fn opt_f64(&mut self) -> Result<Option<f64>, DecodeError> {
        Ok(if self.bool()? {
            Some(self.f64()?)
        } else {
            None
        })
    }
    fn opt_str(&mut self) -> Result<Option<String>, DecodeError> {
        Ok(if self.bool()? {
            Some(self.str()?)
        } else {
            None
        })
    }
    fn pose(&mut self) -> Result<Pose2, DecodeError> {
        Ok(Pose2 {
            x: self.f64()?,
            y: self.f64()?,
            theta: self.f64()?,
        })
    }
    fn runs(&mut self) -> Result<SeqRuns, DecodeError> {
        let n = self.count(16)?;
        let mut runs = std::collections::VecDeque::with_capacity(n);
        for _ in 0..n {
            runs.push_back((self.u64()?, self.u64()?));
        }
        Ok(SeqRuns { runs })
    }
    fn duration(&mut self) -> Result<Duration, DecodeError> {
        let secs = self.u64()?;
        let nanos = self.u32()?;
        if nanos >= 1_000_000_000 {
            return self.err("bad duration");
        }
        Ok(Duration::new(secs, nanos))
    }
    /// The record's format byte, which must be one of `known`.
    fn version_in(&mut self, known: &[u8]) -> Result<u8, DecodeError> {
        let v = self.u8()?;
        if !known.contains(&v) {
            return self.err("unknown record format");
        }
        Ok(v)
    }
    fn end(&self) -> Result<(), DecodeError> {
        if self.pos != self.buf.len() {
            return self.err("trailing bytes");
        }
        Ok(())
    }
}

/// Encodes a batch of validated steps, exactly as accepted; `flush` is the batch's request to
/// apply everything queued (multi-robot sessions).
pub(crate) fn encode_batch(steps: &[StepInput], flush: bool) -> Vec<u8> {
    let multi = flush
        || steps
            .iter()
            .any(|s| s.robot != 0 || !s.robot_sightings.is_empty());
    let mut e = Enc::with_capacity(16 + steps.len() * 64);
    if multi {
        e.u8(BATCH_V2);
        e.u8(u8::from(flush));
    } else {
        e.u8(BATCH_V1);
    }
    e.steps(steps, multi);
    e.buf
}

/// Decodes [`encode_batch`]'s output: the steps and the flush flag.
pub(crate) fn decode_batch(buf: &[u8]) -> Result<(Vec<StepInput>, bool), DecodeError> {
    let mut d = Dec::new(buf);
    let multi = d.version_in(&[BATCH_V1, BATCH_V2])? == BATCH_V2;
    let flush = multi && d.bool()?;
    let steps = d.steps(multi)?;
    d.end()?;
    Ok((steps, flush))
}

impl Enc {
    /// Steps; `multi` adds each one's robot and robot sightings.
    fn steps(&mut self, steps: &[StepInput], multi: bool) {
        let e = self;
        e.len(steps.len());
        for s in steps {
            let StepInput {
                robot,
                seq,
                stamp,
                control,
                observations,
                robot_sightings,
            } = s;
            if multi {
                e.len(*robot);
            }
            e.opt_u64(*seq);
            e.opt_f64(*stamp);
            match control {
                None => e.u8(0),
                Some(Control::Velocity { v, w, dt }) => {
                    e.u8(1);
                    for x in [v, w, dt] {
                        e.f64(*x);
                    }
                }
                Some(Control::Odometry {
                    rot1,
                    trans,
                    rot2,
                    dt,
                }) => {
                    e.u8(2);
                    for x in [rot1, trans, rot2, dt] {
                        e.f64(*x);
                    }
                }
                Some(Control::Ackermann { speed, steer, dt }) => {
                    e.u8(3);
                    for x in [speed, steer, dt] {
                        e.f64(*x);
                    }
                }
            }
            e.len(observations.len());
            for o in observations {
                let Observation {
                    range,
                    bearing,
                    landmark,
                    signature,
                } = o;
                e.f64(*range);
                e.f64(*bearing);
                e.opt_str(landmark.as_deref());
                e.opt_f64(*signature);
            }
            if multi {
                e.len(robot_sightings.len());
                for r in robot_sightings {
                    let RobotSighting {
                        robot,
                        range,
                        bearing,
                    } = r;
                    e.len(*robot);
                    e.f64(*range);
                    e.f64(*bearing);
                }
            }
        }
    }
}

impl Dec<'_> {
    /// [`Enc::steps`]'s output.
    fn steps(&mut self, multi: bool) -> Result<Vec<StepInput>, DecodeError> {
        let d = self;
        let n = d.count(4)?;
        let mut steps = Vec::with_capacity(n);
        for _ in 0..n {
            let robot = if multi { d.u32()? as usize } else { 0 };
            let seq = d.opt_u64()?;
            let stamp = d.opt_f64()?;
            let control = match d.u8()? {
                0 => None,
                1 => Some(Control::Velocity {
                    v: d.f64()?,
                    w: d.f64()?,
                    dt: d.f64()?,
                }),
                2 => Some(Control::Odometry {
                    rot1: d.f64()?,
                    trans: d.f64()?,
                    rot2: d.f64()?,
                    dt: d.f64()?,
                }),
                3 => Some(Control::Ackermann {
                    speed: d.f64()?,
                    steer: d.f64()?,
                    dt: d.f64()?,
                }),
                _ => return d.err("unknown control kind"),
            };
            let k = d.count(18)?;
            let mut observations = Vec::with_capacity(k);
            for _ in 0..k {
                observations.push(Observation {
                    range: d.f64()?,
                    bearing: d.f64()?,
                    landmark: d.opt_str()?,
                    signature: d.opt_f64()?,
                });
            }
            let mut robot_sightings = Vec::new();
            if multi {
                let k = d.count(20)?;
                for _ in 0..k {
                    robot_sightings.push(RobotSighting {
                        robot: d.u32()? as usize,
                        range: d.f64()?,
                        bearing: d.f64()?,
                    });
                }
            }
            steps.push(StepInput {
                robot,
                seq,
                stamp,
                control,
                observations,
                robot_sightings,
            });
        }
        Ok(steps)
    }
}

/// Encodes a session spec.
pub(crate) fn encode_spec(spec: &SessionSpec, fleet: &Fleet) -> Vec<u8> {
    let SessionSpec {
        name,
        filter,
        initial_pose,
        initial_covariance,
    } = spec;
    let FilterConfig {
        motion,
        motion_noise,
        sensor,
        region,
        signature,
        update,
        linearization,
        association,
        landmarks,
        smoother,
    } = filter;
    let mut e = Enc::with_capacity(512);
    e.u8(match (smoother, fleet.is_multi()) {
        (Some(s), _) if s.on_time => SPEC_V5,
        (Some(_), _) => SPEC_V4,
        (None, true) => SPEC_V3,
        (None, false) => SPEC_V2,
    });
    e.opt_str(name.as_deref());
    e.pose(initial_pose);
    e.f64s(initial_covariance.as_slice());
    e.models(motion, motion_noise, sensor, region);
    match signature {
        SignatureMode::Ignore => e.u8(0),
        SignatureMode::Label => e.u8(1),
        SignatureMode::State { std } => {
            e.u8(2);
            e.f64(*std);
        }
    }
    e.u8(match update {
        UpdateOrder::Sequential => 0,
        UpdateOrder::Joint => 1,
        UpdateOrder::Iterated => 2,
    });
    let AssociationConfig {
        mode,
        outlier_gate,
        match_gate,
        new_landmark_gate,
    } = association;
    e.u8(match mode {
        AssociationMode::Known => 0,
        AssociationMode::Nearest => 1,
        AssociationMode::Jcbb => 2,
    });
    e.f64(*outlier_gate);
    e.f64(*match_gate);
    e.f64(*new_landmark_gate);
    let LandmarkPolicy {
        confirm_after,
        provisional_timeout,
        provisional_max_misses,
        prune,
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
    e.f64(sensor.range_std_per_m);
    e.u8(match linearization {
        Linearization::Current => 0,
        Linearization::FirstEstimate => 1,
    });
    if smoother.is_some() {
        e.u8(u8::from(fleet.is_multi()));
    }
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
            let RobotModel {
                motion,
                motion_noise,
                sensor,
                region,
                marker,
            } = model;
            e.str(name);
            e.pose(initial_pose);
            e.f64s(initial_covariance.as_slice());
            e.models(motion, motion_noise, sensor, region);
            e.f64(sensor.range_std_per_m);
            e.f64(marker.x);
            e.f64(marker.y);
        }
    }
    if let Some(SmootherConfig {
        keyframe_every,
        slots,
        on_time: _,
    }) = smoother
    {
        e.f64(*keyframe_every);
        e.u64(*slots as u64);
    }
    e.buf
}

impl Enc {
    /// A motion model, its noise, a sensor and its region.
    fn models(
        &mut self,
        motion: &MotionModel,
        motion_noise: &MotionNoise,
        sensor: &SensorModel,
        region: &SensorRegion,
    ) {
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
        // The range-dependent part, added later, is written after (by the callers).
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
    /// [`Enc::models`]'s output.
    #[allow(clippy::type_complexity)]
    fn models(
        &mut self,
    ) -> Result<(MotionModel, MotionNoise, SensorModel, SensorRegion), DecodeError> {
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
        Ok((motion, MotionNoise { alphas, pose_noise }, sensor, region))
    }
}

/// Decodes [`encode_spec`]'s output.
pub(crate) fn decode_spec(buf: &[u8]) -> Result<(SessionSpec, Fleet), DecodeError> {
    let mut d = Dec::new(buf);
    let version = d.version_in(&[SPEC_V1, SPEC_V2, SPEC_V3, SPEC_V4, SPEC_V5])?;
    let name = d.opt_str()?;
    let initial_pose = d.pose()?;
    let initial_covariance = matrix3(&mut d)?;
    let (motion, motion_noise, mut sensor, region) = d.models()?;
    let signature = match d.u8()? {
        0 => SignatureMode::Ignore,
        1 => SignatureMode::Label,
        2 => SignatureMode::State { std: d.f64()? },
        _ => return d.err("unknown signature mode"),
    };
    let update = match d.u8()? {
        0 => UpdateOrder::Sequential,
        1 => UpdateOrder::Joint,
        2 if version >= SPEC_V2 => UpdateOrder::Iterated,
        _ => return d.err("unknown update order"),
    };
    let mode = match d.u8()? {
        0 => AssociationMode::Known,
        1 => AssociationMode::Nearest,
        2 => AssociationMode::Jcbb,
        _ => return d.err("unknown association mode"),
    };
    let association = AssociationConfig {
        mode,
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
    let mut linearization = Linearization::Current;
    if version >= SPEC_V2 {
        sensor.range_std_per_m = d.f64()?;
        linearization = match d.u8()? {
            0 => Linearization::Current,
            1 => Linearization::FirstEstimate,
            _ => return d.err("unknown linearization"),
        };
    }
    let mut fleet = Fleet::default();
    let multi = version == SPEC_V3 || (version >= SPEC_V4 && d.bool()?);
    if multi {
        fleet.reorder_window = d.f64()?;
        let n = d.count(100)?;
        for _ in 0..n {
            let name = d.str()?;
            let initial_pose = d.pose()?;
            let initial_covariance = matrix3(&mut d)?;
            let (motion, motion_noise, mut sensor, region) = d.models()?;
            sensor.range_std_per_m = d.f64()?;
            let marker = Vector2::new(d.f64()?, d.f64()?);
            fleet.robots.push(RobotSpec {
                name,
                model: RobotModel {
                    motion,
                    motion_noise,
                    sensor,
                    region,
                    marker,
                },
                initial_pose,
                initial_covariance,
            });
        }
    }
    let smoother = if version >= SPEC_V4 {
        let keyframe_every = d.f64()?;
        let slots = usize::try_from(d.u64()?).unwrap_or(usize::MAX);
        Some(SmootherConfig {
            keyframe_every,
            slots,
            on_time: version == SPEC_V5,
        })
    } else {
        None
    };
    d.end()?;
    let spec = SessionSpec {
        name,
        filter: FilterConfig {
            motion,
            motion_noise,
            sensor,
            region,
            signature,
            update,
            linearization,
            association,
            landmarks: LandmarkPolicy {
                confirm_after,
                provisional_timeout,
                provisional_max_misses,
                prune,
                max_landmarks,
            },
            smoother,
        },
        initial_pose,
        initial_covariance,
    };
    Ok((spec, fleet))
}

fn matrix3(d: &mut Dec<'_>) -> Result<Matrix3<f64>, DecodeError> {
    let v = d.f64s()?;
    if v.len() != 9 {
        return d.err("3×3 matrix expected");
    }
    Ok(Matrix3::from_column_slice(&v))
}

/// Encodes a checkpoint without its trajectory: the store keeps trajectory points in segments
/// written once each (see [`encode_points`]), so a checkpoint's size does not grow with the
/// length of the robot's history.
pub(crate) fn encode_checkpoint(c: &Checkpoint) -> Vec<u8> {
    let Checkpoint {
        filter,
        last_seq,
        applied_seqs,
        last_stamp,
        version,
        batches,
        steps_applied,
        steps_duplicate,
        apply_time_total,
        apply_time_max_step,
        next_index,
        trajectory: _,
        fleet,
        keyframes,
    } = c;
    let FilterSnapshot {
        mean,
        covariance_lower,
        landmarks,
        next_auto_id,
        provisional,
        stats,
        clones,
    } = filter;
    let smoothed = !clones.is_empty();
    let mut e = Enc::with_capacity(256 + 8 * (mean.len() + covariance_lower.len()));
    e.u8(CHECKPOINT_V5);
    e.f64s(mean);
    e.f64s(covariance_lower);
    e.len(landmarks.len());
    for l in landmarks {
        let Landmark {
            id,
            observations,
            evidence,
            label,
            first_estimate,
        } = l;
        e.str(id);
        e.u64(*observations);
        e.f64(*evidence);
        e.opt_f64(*label);
        match first_estimate {
            None => e.u8(0),
            Some([x, y]) => {
                e.u8(1);
                e.f64(*x);
                e.f64(*y);
            }
        }
    }
    e.u64(*next_auto_id);
    e.len(provisional.len());
    for p in provisional {
        let Provisional {
            id,
            position,
            covariance,
            sightings,
            last_seen,
            misses,
            label,
        } = p;
        e.str(id);
        e.f64(position.x);
        e.f64(position.y);
        for x in covariance.as_slice() {
            e.f64(*x);
        }
        e.u32(*sightings);
        e.u64(*last_seen);
        e.u32(*misses);
        e.opt_f64(*label);
    }
    let FilterStats {
        steps,
        updates,
        created,
        provisional,
        rejected,
        rejected_outlier,
        ambiguous,
        pruned,
        refused_controls,
        nis_sum,
        nis_count,
    } = stats;
    for x in [
        steps,
        updates,
        created,
        provisional,
        rejected,
        rejected_outlier,
        ambiguous,
        pruned,
        refused_controls,
    ] {
        e.u64(*x);
    }
    e.f64(*nis_sum);
    e.u64(*nis_count);
    e.opt_u64(*last_seq);
    e.opt_f64(*last_stamp);
    e.u64(*version);
    e.u64(*batches);
    e.u64(*steps_applied);
    e.u64(*steps_duplicate);
    e.duration(*apply_time_total);
    e.duration(*apply_time_max_step);
    e.u64(*next_index);
    e.u8(u8::from(fleet.is_some()) | (u8::from(smoothed) << 1));
    if let Some(FleetProgress {
        robots,
        watermark,
        pending,
        accepted,
    }) = fleet
    {
        e.len(robots.len());
        for r in robots {
            let RobotProgress {
                seq,
                stamp,
                applied_seq,
                applied_stamp,
            } = r;
            e.opt_u64(*seq);
            e.opt_f64(*stamp);
            e.opt_u64(*applied_seq);
            e.opt_f64(*applied_stamp);
        }
        e.opt_f64(*watermark);
        e.steps(pending, true);
        for (k, r) in robots.iter().enumerate() {
            match accepted.get(k) {
                Some(runs) => e.runs(runs),
                None => e.runs(&SeqRuns::upto(r.seq)),
            }
        }
    }
    if smoothed {
        e.len(clones.len());
        for r in clones {
            let CloneRing {
                clock,
                last,
                next,
                filled,
            } = r;
            e.f64(*clock);
            e.f64(*last);
            e.u64(*next as u64);
            e.u64(*filled as u64);
        }
        e.len(keyframes.len());
        for k in keyframes {
            let KeyframeRecord {
                robot,
                index,
                stamp,
                slot,
                filtered,
                retired,
            } = k;
            e.len(*robot);
            e.u64(*index);
            e.opt_f64(*stamp);
            e.len(*slot);
            e.pose(filtered);
            match retired {
                None => e.u8(0),
                Some(p) => {
                    e.u8(1);
                    e.pose(p);
                }
            }
        }
    }
    if fleet.is_none() {
        match applied_seqs {
            Some(runs) => e.runs(runs),
            None => e.runs(&SeqRuns::upto(*last_seq)),
        }
    }
    e.buf
}

/// Encodes trajectory points.
pub(crate) fn encode_points<'a>(
    points: impl ExactSizeIterator<Item = &'a TrajectoryPoint> + Clone,
) -> Vec<u8> {
    let multi = points.clone().any(|p| p.robot != 0);
    let mut e = Enc::with_capacity(8 + 42 * points.len());
    e.u8(if multi { POINTS_V2 } else { POINTS_V1 });
    e.len(points.len());
    for p in points {
        let TrajectoryPoint {
            index,
            robot,
            seq,
            stamp,
            pose,
        } = p;
        e.u64(*index);
        if multi {
            e.len(*robot);
        }
        e.opt_u64(*seq);
        e.opt_f64(*stamp);
        e.pose(pose);
    }
    e.buf
}

/// Decodes [`encode_points`]'s output.
pub(crate) fn decode_points(buf: &[u8]) -> Result<Vec<TrajectoryPoint>, DecodeError> {
    let mut d = Dec::new(buf);
    let multi = d.version_in(&[POINTS_V1, POINTS_V2])? == POINTS_V2;
    let n = d.count(34)?;
    let mut points = Vec::with_capacity(n);
    for _ in 0..n {
        points.push(TrajectoryPoint {
            index: d.u64()?,
            robot: if multi { d.u32()? as usize } else { 0 },
            seq: d.opt_u64()?,
            stamp: d.opt_f64()?,
            pose: d.pose()?,
        });
    }
    d.end()?;
    Ok(points)
}

/// Decodes [`encode_checkpoint`]'s output (with an empty trajectory).
pub(crate) fn decode_checkpoint(buf: &[u8]) -> Result<Checkpoint, DecodeError> {
    let mut d = Dec::new(buf);
    let format = d.version_in(&[
        CHECKPOINT_V1,
        CHECKPOINT_V2,
        CHECKPOINT_V3,
        CHECKPOINT_V4,
        CHECKPOINT_V5,
    ])?;
    let v5 = format == CHECKPOINT_V5;
    let mut smoothed = format == CHECKPOINT_V4;
    let v3 = format == CHECKPOINT_V3;
    let mean = d.f64s()?;
    let covariance_lower = d.f64s()?;
    let n = d.count(21)?;
    let mut landmarks = Vec::with_capacity(n);
    for _ in 0..n {
        landmarks.push(Landmark {
            id: d.str()?,
            observations: d.u64()?,
            evidence: d.f64()?,
            label: d.opt_f64()?,
            first_estimate: if format != CHECKPOINT_V1 && d.bool()? {
                Some([d.f64()?, d.f64()?])
            } else {
                None
            },
        });
    }
    let next_auto_id = d.u64()?;
    let n = d.count(69)?;
    let mut provisional = Vec::with_capacity(n);
    for _ in 0..n {
        let id = d.str()?;
        let position = Vector2::new(d.f64()?, d.f64()?);
        let mut c = [0.0; 4];
        for x in &mut c {
            *x = d.f64()?;
        }
        provisional.push(Provisional {
            id,
            position,
            covariance: Matrix2::from_column_slice(&c),
            sightings: d.u32()?,
            last_seen: d.u64()?,
            misses: d.u32()?,
            label: d.opt_f64()?,
        });
    }
    let stats = FilterStats {
        steps: d.u64()?,
        updates: d.u64()?,
        created: d.u64()?,
        provisional: d.u64()?,
        rejected: d.u64()?,
        rejected_outlier: d.u64()?,
        ambiguous: d.u64()?,
        pruned: d.u64()?,
        refused_controls: d.u64()?,
        nis_sum: d.f64()?,
        nis_count: d.u64()?,
    };
    let last_seq = d.opt_u64()?;
    let last_stamp = d.opt_f64()?;
    let version = d.u64()?;
    let batches = d.u64()?;
    let steps_applied = d.u64()?;
    let steps_duplicate = d.u64()?;
    let apply_time_total = d.duration()?;
    let apply_time_max_step = d.duration()?;
    let next_index = d.u64()?;
    let multi = if v5 {
        let flags = d.u8()?;
        if flags > 3 {
            return d.err("unknown checkpoint flags");
        }
        smoothed = flags & 2 != 0;
        flags & 1 != 0
    } else {
        v3 || (smoothed && d.bool()?)
    };
    let fleet = if multi {
        let n = d.count(4)?;
        let mut robots = Vec::with_capacity(n);
        for _ in 0..n {
            robots.push(RobotProgress {
                seq: d.opt_u64()?,
                stamp: d.opt_f64()?,
                applied_seq: d.opt_u64()?,
                applied_stamp: d.opt_f64()?,
            });
        }
        let watermark = d.opt_f64()?;
        let pending = d.steps(true)?;
        let accepted = if v5 {
            robots.iter().map(|_| d.runs()).collect::<Result<_, _>>()?
        } else {
            Vec::new()
        };
        Some(FleetProgress {
            robots,
            watermark,
            pending,
            accepted,
        })
    } else {
        None
    };
    let (mut clones, mut keyframes) = (Vec::new(), Vec::new());
    if smoothed {
        let n = d.count(32)?;
        for _ in 0..n {
            clones.push(CloneRing {
                clock: d.f64()?,
                last: d.f64()?,
                next: usize::try_from(d.u64()?).unwrap_or(usize::MAX),
                filled: usize::try_from(d.u64()?).unwrap_or(usize::MAX),
            });
        }
        let n = d.count(38)?;
        for _ in 0..n {
            keyframes.push(KeyframeRecord {
                robot: d.u32()? as usize,
                index: d.u64()?,
                stamp: d.opt_f64()?,
                slot: d.u32()? as usize,
                filtered: d.pose()?,
                retired: if d.bool()? { Some(d.pose()?) } else { None },
            });
        }
    }
    let applied_seqs = if v5 && fleet.is_none() {
        Some(d.runs()?)
    } else {
        None
    };
    d.end()?;
    Ok(Checkpoint {
        filter: FilterSnapshot {
            mean,
            covariance_lower,
            landmarks,
            next_auto_id,
            provisional,
            stats,
            clones,
        },
        last_seq,
        applied_seqs,
        last_stamp,
        version,
        batches,
        steps_applied,
        steps_duplicate,
        apply_time_total,
        apply_time_max_step,
        next_index,
        trajectory: Vec::new(),
        fleet,
        keyframes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn steps() -> Vec<StepInput> {
        vec![
            StepInput {
                robot: 0,
                seq: Some(7),
                stamp: Some(1.25),
                control: Some(Control::Odometry {
                    rot1: 0.1,
                    trans: -0.0,
                    rot2: f64::MIN_POSITIVE,
                    dt: 0.1,
                }),
                observations: vec![
                    Observation::known(2.0, -0.3, "tree ñ"),
                    Observation {
                        range: 1.0,
                        bearing: 0.0,
                        landmark: None,
                        signature: Some(3.5),
                    },
                ],
                robot_sightings: vec![],
            },
            StepInput {
                robot: 0,
                seq: None,
                stamp: None,
                control: None,
                observations: vec![],
                robot_sightings: vec![],
            },
        ]
    }

    #[test]
    fn batches_round_trip_bit_for_bit() {
        let s = steps();
        let b = encode_batch(&s, false);
        assert_eq!(b[0], BATCH_V1, "single-robot batches keep the old format");
        let (back, flush) = decode_batch(&b).expect("decodes");
        assert_eq!(back, s);
        assert!(!flush);
        // -0.0 == 0.0, so compare the bits too.
        let Some(Control::Odometry { trans, .. }) = back[0].control else {
            panic!("odometry expected")
        };
        assert_eq!(trans.to_bits(), (-0.0f64).to_bits());
    }

    #[test]
    fn specs_keep_an_infinite_range() {
        let spec = SessionSpec {
            name: Some("r1".into()),
            filter: FilterConfig {
                motion: MotionModel::Ackermann(AckermannGeometry {
                    wheelbase: 2.5,
                    encoder_offset: 0.1,
                }),
                signature: SignatureMode::State { std: 0.2 },
                landmarks: LandmarkPolicy {
                    prune: Some(PrunePolicy::default()),
                    ..LandmarkPolicy::default()
                },
                ..FilterConfig::default()
            },
            initial_pose: Pose2::new(1.0, 2.0, 0.5),
            initial_covariance: Matrix3::identity() * 0.01,
        };
        assert!(spec.filter.region.max_range.is_infinite());
        let b = encode_spec(&spec, &Fleet::default());
        assert_eq!(
            b[0], SPEC_V2,
            "single-robot specs keep the single-robot format"
        );
        let (back, fleet) = decode_spec(&b).expect("decodes");
        assert_eq!(back, spec);
        assert!(!fleet.is_multi());
        let fleet = Fleet {
            robots: vec![RobotSpec {
                name: "r2".into(),
                model: RobotModel {
                    marker: Vector2::new(0.1, -0.2),
                    ..spec.filter.robot_model()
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
    fn multi_robot_batches_round_trip_with_robots_and_flush() {
        let mut s = steps();
        s[1].robot = 3;
        s[1].robot_sightings = vec![RobotSighting {
            robot: 1,
            range: 2.5,
            bearing: -0.0,
        }];
        let b = encode_batch(&s, true);
        assert_eq!(b[0], BATCH_V2);
        assert_eq!(decode_batch(&b).expect("decodes"), (s, true));
        for cut in 0..b.len() {
            assert!(decode_batch(&b[..cut]).is_err(), "cut at {cut}");
        }
    }

    #[test]
    fn specs_keep_the_filter_options_and_read_v1_records() {
        let mut spec = SessionSpec {
            name: None,
            filter: FilterConfig::default(),
            initial_pose: Pose2::new(1.0, 2.0, 0.5),
            initial_covariance: Matrix3::identity() * 0.01,
        };
        spec.filter.sensor.range_std_per_m = 0.139;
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
        // A V1 record is a V2 one without the appended fields (9 bytes) and with the old
        // format byte; it reads back with the options at their defaults.
        spec.filter.update = UpdateOrder::Joint;
        let mut v1 = encode_spec(&spec, &Fleet::default());
        v1.truncate(v1.len() - 9);
        v1[0] = SPEC_V1;
        let (back, _) = decode_spec(&v1).expect("a V1 record decodes");
        spec.filter.sensor.range_std_per_m = 0.0;
        assert_eq!(back, spec);
        // V1 knew no iterated order.
        // The update byte, followed by the association mode, three gates, the landmark policy
        // (u32, u64, u32, no prune) and max_landmarks.
        let at = v1.len() - 1 - (1 + 3 * 8 + 4 + 8 + 4 + 1 + 8);
        assert_eq!(v1[at], 1, "the joint update order's byte");
        v1[at] = 2;
        assert!(decode_spec(&v1).is_err());
    }

    /// New sessions' smoothers are written as V5 (keyframes on time); a V4 record, as every
    /// smoother session stored before, reads back with the strict clock it ran with.
    #[test]
    fn smoother_specs_keep_their_keyframe_clock() {
        let mut spec = SessionSpec {
            name: Some("s".into()),
            filter: FilterConfig {
                smoother: Some(SmootherConfig {
                    keyframe_every: 0.5,
                    slots: 12,
                    on_time: true,
                }),
                ..FilterConfig::default()
            },
            initial_pose: Pose2::new(0.0, 1.0, 0.5),
            initial_covariance: Matrix3::identity() * 0.01,
        };
        let fleet = Fleet::default();
        let v5 = encode_spec(&spec, &fleet);
        assert_eq!(v5[0], SPEC_V5);
        assert_eq!(decode_spec(&v5).expect("decodes").0, spec);
        let mut v4 = v5.clone();
        v4[0] = SPEC_V4;
        let (old, _) = decode_spec(&v4).expect("a V4 record decodes");
        spec.filter.smoother = spec.filter.smoother.map(|s| SmootherConfig {
            on_time: false,
            ..s
        });
        assert_eq!(old, spec);
        assert_eq!(encode_spec(&spec, &fleet), v4, "and is written back as V4");
    }

    #[test]
    fn every_truncation_and_a_bad_length_are_errors_not_panics() {
        let b = encode_batch(&steps(), false);
        for cut in 0..b.len() {
            assert!(decode_batch(&b[..cut]).is_err(), "cut at {cut}");
        }
        let mut long = b.clone();
        long.push(0);
        assert_eq!(decode_batch(&long).unwrap_err().what, "trailing bytes");
        let mut huge = b;
        huge[1..5].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(decode_batch(&huge).is_err());
    }
}
