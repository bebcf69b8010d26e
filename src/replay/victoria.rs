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

use std::fs;
use std::path::{Path, PathBuf};

use nalgebra::{Matrix4, Vector2, Vector4};
use serde::Serialize;

use super::cli::ReplayError;
use super::rows::{self, ms, RowError};
use super::score::Truth;
use super::{replay, LocalServer};
use crate::client::{ClientError, SlamClient};
use crate::http::dto::{
    AssociationConfigDto, AssociationModeDto, ControlDto, LandmarkPolicyDto, LandmarkStatusDto,
    MapResponse, MotionDto, MotionModelName, ObservationDto, PoseDto, PrunePolicyDto, SensorDto,
    SessionSpecDto, SightingCounts, StepDto, UpdateOrderDto,
};
use crate::server::ServerConfig;
use crate::slam::{Control, Pose2};

/// The car and its sensor, from the dataset's own configuration.
pub mod car {
    /// Axle distance `L` [m].
    pub const WHEELBASE: f64 = 2.83;
    /// Lateral offset `H` of the speed encoder from the rear-axle centre, left positive [m].
    pub const ENCODER_OFFSET: f64 = 0.76;
    /// The laser, ahead of the rear-axle centre [m].
    pub const LASER_X: f64 = 3.78;
    /// The laser, left of the rear-axle centre [m].
    pub const LASER_Y: f64 = 0.50;
    /// Heading of the car at the first GPS fix in the GPS file's frame, by the reference
    /// protocol [rad] (2.5°).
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

/// A problem with the dataset folder.
#[derive(Debug, thiserror::Error)]
pub enum VictoriaError {
    /// A file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// A line is not what the format says.
    #[error("{path}:{line}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// A file the replay cannot do without has no rows.
    #[error("{0}: no rows")]
    Empty(PathBuf),
}

/// One row of `inputs.dat`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InputRow {
    /// [s].
    pub t: f64,
    /// Encoder speed [m/s].
    pub speed: f64,
    /// Steering angle [rad].
    pub steer: f64,
}

/// One row of `measurements.dat`: a trunk the extractor found in a scan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    /// Scan time [s].
    pub t: f64,
    /// Range from the laser to the trunk centre [m].
    pub range: f64,
    /// Laser angle in [0, π], π/2 straight ahead [rad] (as recorded).
    pub laser_angle: f64,
    /// Trunk diameter [m].
    pub diameter: f64,
}

impl Detection {
    /// Bearing in the laser (and car) frame, counter-clockwise from straight ahead [rad].
    pub fn bearing(&self) -> f64 {
        self.laser_angle - std::f64::consts::FRAC_PI_2
    }
}

/// One row of `gps.dat`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct GpsFix {
    /// [s].
    pub t: f64,
    /// [m], in the file's frame.
    pub x: f64,
    /// [m], in the file's frame.
    pub y: f64,
}

impl GpsFix {
    /// The position.
    pub fn position(&self) -> Vector2<f64> {
        Vector2::new(self.x, self.y)
    }
}

/// A Victoria Park folder: `inputs.dat`, `measurements.dat`, `gps.dat`.
#[derive(Debug, Clone)]
pub struct Dataset {
    /// The folder.
    pub dir: PathBuf,
    /// Time-ordered (stable).
    pub inputs: Vec<InputRow>,
    /// Time-ordered (stable: a scan's detections keep their file order).
    pub detections: Vec<Detection>,
    /// Time-ordered.
    pub gps: Vec<GpsFix>,
}

/// [`rows::read_rows`], naming the file in the error; an empty table is an error too.
fn read_rows(path: &Path, cols: usize) -> Result<Vec<(usize, Vec<f64>)>, VictoriaError> {
    let rows = rows::read_rows(path, cols).map_err(|e| match e {
        RowError::Io(source) => VictoriaError::Io {
            path: path.to_path_buf(),
            source,
        },
        RowError::Parse { line, message } => VictoriaError::Parse {
            path: path.to_path_buf(),
            line,
            message,
        },
    })?;
    if rows.is_empty() {
        return Err(VictoriaError::Empty(path.to_path_buf()));
    }
    Ok(rows)
}

impl Dataset {
    /// Loads the folder `dir`; all three files are required.
    pub fn load(dir: &Path) -> Result<Self, VictoriaError> {
        let mut inputs: Vec<InputRow> = read_rows(&dir.join("inputs.dat"), 3)?
            .into_iter()
            .map(|(_, r)| InputRow {
                t: r[0],
                speed: r[1],
                steer: r[2],
            })
            .collect();
        inputs.sort_by(|a, b| a.t.total_cmp(&b.t));
        let mpath = dir.join("measurements.dat");
        let mut detections = Vec::new();
        for (line, r) in read_rows(&mpath, 4)? {
            if r[1] <= 0.0 {
                return Err(VictoriaError::Parse {
                    path: mpath,
                    line,
                    message: format!("range must be positive, got {}", r[1]),
                });
            }
            detections.push(Detection {
                t: r[0],
                range: r[1],
                laser_angle: r[2],
                diameter: r[3],
            });
        }
        detections.sort_by(|a, b| a.t.total_cmp(&b.t));
        let mut gps: Vec<GpsFix> = read_rows(&dir.join("gps.dat"), 3)?
            .into_iter()
            .map(|(_, r)| GpsFix {
                t: r[0],
                x: r[1],
                y: r[2],
            })
            .collect();
        gps.sort_by(|a, b| a.t.total_cmp(&b.t));
        Ok(Self {
            dir: dir.to_path_buf(),
            inputs,
            detections,
            gps,
        })
    }

    /// Time of the initial pose: the first GPS fix [s].
    pub fn start(&self) -> f64 {
        self.gps[0].t
    }

    /// The reference protocol's initial pose: the laser on the first fix, heading 2.5°.
    pub fn initial_pose(&self) -> Pose2 {
        robot_for_laser_at(self.gps[0].position(), car::INITIAL_HEADING)
    }

    /// The data from the first GPS fix on as API steps.
    pub fn steps(&self, opts: &StepOptions) -> Steps {
        let t0 = ms(self.start());
        let end = opts.duration.map_or(i64::MAX, |d| t0 + ms(d));
        let mut tally = DetectionTally::default();
        // Scans in span, as (time, sightings).
        let mut scans: Vec<(i64, Vec<ObservationDto>)> = Vec::new();
        for d in &self.detections {
            let t = ms(d.t);
            if t < t0 || t > end {
                tally.out_of_span += 1;
                continue;
            }
            if opts.max_range.is_some_and(|r| d.range > r) {
                tally.beyond_range += 1;
                continue;
            }
            tally.used += 1;
            let o = ObservationDto {
                range: d.range,
                bearing: d.bearing(),
                landmark: None,
                signature: opts.signature.then_some(d.diameter),
            };
            match scans.last_mut() {
                Some((ts, obs)) if *ts == t => obs.push(o),
                _ => scans.push((t, vec![o])),
            }
        }
        let inputs: Vec<(i64, &InputRow)> = self
            .inputs
            .iter()
            .map(|u| (ms(u.t), u))
            .filter(|(t, _)| *t >= t0)
            .take_while(|(t, _)| *t <= end)
            .collect();
        let mut steps = Vec::with_capacity(inputs.len() + scans.len());
        let (mut i, mut j) = (0, 0);
        let (mut speed, mut steer) = (0.0, 0.0);
        let mut prev = t0;
        while i < inputs.len() && inputs[i].0 == t0 {
            (speed, steer) = (inputs[i].1.speed, inputs[i].1.steer);
            i += 1;
        }
        loop {
            let next = match (inputs.get(i), scans.get(j)) {
                (None, None) => break,
                (Some(u), None) => u.0,
                (None, Some(s)) => s.0,
                (Some(u), Some(s)) => u.0.min(s.0),
            };
            let observations = match scans.get_mut(j) {
                Some((t, obs)) if *t == next => {
                    j += 1;
                    std::mem::take(obs)
                }
                _ => Vec::new(),
            };
            steps.push(StepDto {
                seq: Some(steps.len() as u64 + 1),
                stamp: Some(next as f64 / 1000.0),
                control: Some(ControlDto::from(&Control::Ackermann {
                    speed,
                    steer,
                    dt: (next - prev) as f64 / 1000.0,
                })),
                observations,
            });
            while i < inputs.len() && inputs[i].0 == next {
                (speed, steer) = (inputs[i].1.speed, inputs[i].1.steer);
                i += 1;
            }
            prev = next;
        }
        Steps {
            start: t0 as f64 / 1000.0,
            scans: scans.len(),
            steps,
            tally,
        }
    }
}

/// What goes into the steps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOptions {
    /// Only the first `duration` seconds after the first GPS fix.
    pub duration: Option<f64>,
    /// Leave out detections beyond this range [m].
    pub max_range: Option<f64>,
    /// Send the trunk diameter as each sighting's `signature`.
    pub signature: bool,
}

impl Default for StepOptions {
    fn default() -> Self {
        Self {
            duration: None,
            max_range: Some(defaults::MAX_RANGE),
            signature: true,
        }
    }
}

/// How the detections were used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct DetectionTally {
    /// Sent to the filter.
    pub used: usize,
    /// Beyond `max_range`: dropped.
    pub beyond_range: usize,
    /// Before the first GPS fix or after the replayed span: dropped.
    pub out_of_span: usize,
}

/// The dataset as API steps.
#[derive(Debug, Clone)]
pub struct Steps {
    /// Time of the initial pose [s].
    pub start: f64,
    /// Steps, seq 1, 2, …
    pub steps: Vec<StepDto>,
    /// Steps that carry a scan.
    pub scans: usize,
    /// What happened to the detections.
    pub tally: DetectionTally,
}

/// The default settings and the reasons for them; docs/victoria-park.md has the measurements
/// and the sensitivity of the result to each.
pub mod defaults {
    /// Detections beyond this are not sent, and the sensor region ends here [m]. Half of the
    /// extractor's detections are within 24 m and 95 % within 45 m. Far trunks are the ones
    /// hidden behind near ones, so beyond ~40 m "should have been seen" (pruning, provisional
    /// misses) stops meaning much, and their centres are fitted to a handful of returns. 40 m
    /// keeps 92 % of the detections; 30 m and 50 m both score worse against GPS.
    pub const MAX_RANGE: f64 = 40.0;
    /// The laser sees the half-plane ahead: the extractor reports angles in [0, π].
    pub const FOV: f64 = std::f64::consts::PI;
    /// Range σ of a trunk centre [m]. Sightings against the final map have a robust σ of
    /// 0.11 m but an RMS of 0.21 m (heavy tails: the centre of a circle fitted to one side of
    /// a trunk), and a trunk's error repeats from scan to scan; σ must cover the tails, or
    /// good sightings fall outside the match gate and start duplicate trees (with 0.15 m the
    /// RMSE against GPS goes from 1.8 m to 2.7 m).
    pub const RANGE_STD: f64 = 0.3;
    /// Bearing σ [rad] (0.57°): robust σ 0.005 rad, RMS 0.015 rad against the final map.
    pub const BEARING_STD: f64 = 0.01;
    /// Period of the input rows [s]: per-row control noise averages out over a second at
    /// this rate, so the α below are per-second figures divided by it.
    pub const INPUT_PERIOD: f64 = 0.025;
    /// Speed variance per input row as a share of the speed squared (α1): 0.8 % of the
    /// distance per √s. Over one-second windows GPS and encoder distance agree to a median
    /// ratio of 1.002, so the encoder is not where the error is.
    pub const ALPHA_SPEED: f64 = 0.008 * 0.008 / INPUT_PERIOD;
    /// Steering variance per input row per squared steering angle (α4): 10 % of the angle per
    /// √s. Tyre slip and the linkage make sharp turns the worst-predicted motion: with 1.6 %
    /// and tighter sensor and heading noise the filter loses its trees in the tight turn at
    /// t ≈ 586 s (37 m RMSE), with 10 % the same settings hold (1.9 m).
    pub const ALPHA_STEER: f64 = 0.1 * 0.1 / INPUT_PERIOD;
    /// Position noise density, world frame [m²/s] ((0.17 m)² per second): side slip and the
    /// bumps of a grass park, whatever the steering.
    pub const POSITION_DENSITY: f64 = 0.03;
    /// Heading noise density [rad²/s] ((0.4°)² per second) for heading drift on straight
    /// runs. With the rest of these settings the result is flat from 1e-5 to 3e-4.
    pub const HEADING_DENSITY: f64 = 5e-5;
    /// Sightings a trunk needs before it joins the state: no singletons, and clutter (people,
    /// posts, the car's own returns) rarely repeats three times in one place.
    pub const CONFIRM_AFTER: u32 = 3;
    /// Steps a provisional trunk survives unseen: 225 steps are ~5 s of 40 Hz inputs (the
    /// timeout counts steps, not scans).
    pub const PROVISIONAL_TIMEOUT: u64 = 225;
    /// Scans that should have seen a provisional trunk but did not before it is forgotten.
    pub const PROVISIONAL_MAX_MISSES: u32 = 3;
    /// Evidence lost per scan in which a landmark should have been seen but was not. A
    /// quarter of a hit keeps every tree detected in more than a fifth of the scans that
    /// should see it; trees behind trees are often missed, and the region test knows nothing
    /// of occlusion.
    pub const PRUNE_MISS: f64 = 0.25;
    /// Evidence below which a landmark is removed.
    pub const PRUNE_THRESHOLD: f64 = -3.0;
}

/// The default session for Victoria Park with association `mode`, starting at `initial`.
pub fn default_config(mode: AssociationModeDto, initial: Pose2) -> SessionSpecDto {
    use defaults::*;
    let diag =
        |a: f64, b: f64, c: f64| vec![vec![a, 0.0, 0.0], vec![0.0, b, 0.0], vec![0.0, 0.0, c]];
    SessionSpecDto {
        name: None,
        initial_pose: Some(PoseDto::from(initial)),
        initial_covariance: Some(diag(0.0, 0.0, 0.0)),
        motion: Some(MotionDto {
            model: Some(MotionModelName::Ackermann),
            alphas: Some(vec![ALPHA_SPEED, 0.0, 0.0, ALPHA_STEER]),
            pose_noise: Some(diag(POSITION_DENSITY, POSITION_DENSITY, HEADING_DENSITY)),
            wheelbase: Some(car::WHEELBASE),
            encoder_offset: Some(car::ENCODER_OFFSET),
        }),
        sensor: Some(SensorDto {
            range_std: Some(RANGE_STD),
            range_std_per_m: None,
            bearing_std: Some(BEARING_STD),
            max_range: Some(MAX_RANGE),
            fov: Some(FOV),
            offset: Some(PoseDto::from(laser_in_robot())),
            signature: None,
        }),
        association: Some(AssociationConfigDto {
            mode: Some(mode),
            outlier_gate: Some(0.9999),
            match_gate: Some(0.99),
            new_landmark_gate: Some(0.9999),
        }),
        landmarks: Some(LandmarkPolicyDto {
            confirm_after: Some(CONFIRM_AFTER),
            provisional_timeout: Some(PROVISIONAL_TIMEOUT),
            provisional_max_misses: Some(PROVISIONAL_MAX_MISSES),
            max_landmarks: None,
            prune: Some(PrunePolicyDto {
                hit: Some(1.0),
                miss: Some(PRUNE_MISS),
                threshold: Some(PRUNE_THRESHOLD),
                max: Some(10.0),
            }),
        }),
        update: Some(UpdateOrderDto::Joint),
        linearization: None,
        max_landmarks: None,
        ..SessionSpecDto::default()
    }
}

/// GPS gross-fault detection.
pub mod gps {
    use super::GpsFix;

    /// Faster than the car can go [m/s]: the encoder never reads above 6.7 m/s.
    pub const SPEED_LIMIT: f64 = 10.0;
    /// Allowance for the fixes' own scatter [m]: fix-to-fix jitter is a few decimetres, and
    /// multipath steps of 2-4 m that the receiver then holds are a bias, not a fault.
    pub const SLACK: f64 = 3.0;

    /// Marks the fixes that cannot be reached from the last good fix at [`SPEED_LIMIT`]
    /// (plus [`SLACK`]). The first fix is good by definition (it anchors the run). Testing
    /// against the last *good* fix, not the previous one, catches both edges of a spike, and
    /// a fault cannot be a step the track then holds: the allowance grows with time, so the
    /// track is taken up again.
    pub fn faults(fixes: &[GpsFix]) -> Vec<bool> {
        let mut out = vec![false; fixes.len()];
        let Some(mut last) = fixes.first().copied() else {
            return out;
        };
        for (k, f) in fixes.iter().enumerate().skip(1) {
            let jump = (f.x - last.x).hypot(f.y - last.y);
            if jump > SPEED_LIMIT * (f.t - last.t) + SLACK {
                out[k] = true;
            } else {
                last = *f;
            }
        }
        out
    }
}

/// A fix marked as a gross fault.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct GpsFault {
    /// The fix.
    pub fix: GpsFix,
    /// Its distance from the estimated laser position [m], when the path covers it.
    pub error: Option<f64>,
}

/// The estimate against GPS. `None` where nothing could be compared.
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct GpsScore {
    /// Fixes the path covers.
    pub fixes: usize,
    /// Of those, gross faults.
    pub faults: usize,
    /// RMSE of the laser position over every fix [m] (the reference protocol).
    pub rmse_all: Option<f64>,
    /// RMSE of the laser position over the good fixes [m].
    pub rmse: Option<f64>,
    /// Median error over the good fixes [m].
    pub median: Option<f64>,
    /// 95th percentile of the error over the good fixes [m].
    pub p95: Option<f64>,
    /// Largest error at a good fix [m].
    pub max: Option<f64>,
    /// RMSE of the rear-axle centre over the good fixes [m] (if the antenna were there).
    pub rear_axle_rmse: Option<f64>,
    /// Laser position against the last fix the path covers [m].
    pub final_error: Option<f64>,
    /// Time of that fix [s].
    pub final_t: Option<f64>,
    /// The faults.
    pub fault_list: Vec<GpsFault>,
}

/// The lever arm of the GPS antenna as the data sees it: `(a, b)` in the car frame and a
/// translation `(tx, ty)` (the start's own error) fitted by least squares to the good fixes,
/// `p + R(θ)·(a, b) + (tx, ty) ≈ gps`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct AntennaFit {
    /// Ahead of the rear-axle centre [m] (the laser: 3.78).
    pub a: f64,
    /// Left of it [m] (the laser: 0.50).
    pub b: f64,
    /// [m].
    pub tx: f64,
    /// [m].
    pub ty: f64,
    /// RMSE after the fit [m].
    pub rmse: f64,
}

fn rms(xs: impl Iterator<Item = f64>) -> Option<f64> {
    let (mut n, mut s) = (0usize, 0.0);
    for x in xs {
        n += 1;
        s += x * x;
    }
    (n > 0).then(|| (s / n as f64).sqrt())
}

fn quantile(sorted: &[f64], q: f64) -> Option<f64> {
    (!sorted.is_empty()).then(|| sorted[((sorted.len() - 1) as f64 * q).round() as usize])
}

/// Scores the rear-axle path `path` (stamp, pose) against `fixes`, `faults` marking the bad
/// ones.
pub fn score(path: &Truth, fixes: &[GpsFix], faults: &[bool]) -> GpsScore {
    let mut s = GpsScore::default();
    // (error of the laser, error of the rear axle, fault?)
    let mut errs: Vec<(f64, f64, bool)> = Vec::new();
    for (f, &bad) in fixes.iter().zip(faults) {
        let Some(p) = path.at(f.t) else {
            continue;
        };
        let e = (laser_in_world(&p) - f.position()).norm();
        let r = (Vector2::new(p.x, p.y) - f.position()).norm();
        errs.push((e, r, bad));
        if bad {
            s.fault_list.push(GpsFault {
                fix: *f,
                error: Some(e),
            });
        } else {
            s.final_error = Some(e);
            s.final_t = Some(f.t);
        }
    }
    s.fixes = errs.len();
    s.faults = errs.iter().filter(|e| e.2).count();
    s.rmse_all = rms(errs.iter().map(|e| e.0));
    s.rmse = rms(errs.iter().filter(|e| !e.2).map(|e| e.0));
    s.rear_axle_rmse = rms(errs.iter().filter(|e| !e.2).map(|e| e.1));
    let mut good: Vec<f64> = errs.iter().filter(|e| !e.2).map(|e| e.0).collect();
    good.sort_by(f64::total_cmp);
    s.median = quantile(&good, 0.5);
    s.p95 = quantile(&good, 0.95);
    s.max = good.last().copied();
    s
}

/// Fits the antenna's lever arm (see [`AntennaFit`]) to the good fixes.
pub fn fit_antenna(path: &Truth, fixes: &[GpsFix], faults: &[bool]) -> Option<AntennaFit> {
    let mut ata = Matrix4::<f64>::zeros();
    let mut atb = Vector4::<f64>::zeros();
    let mut rows = Vec::new();
    for (f, _) in fixes.iter().zip(faults).filter(|(_, &bad)| !bad) {
        let Some(p) = path.at(f.t) else { continue };
        let (s, c) = p.theta.sin_cos();
        // Unknowns (a, b, tx, ty); one row per coordinate.
        for (row, rhs) in [
            (Vector4::new(c, -s, 1.0, 0.0), f.x - p.x),
            (Vector4::new(s, c, 0.0, 1.0), f.y - p.y),
        ] {
            ata += row * row.transpose();
            atb += row * rhs;
            rows.push((row, rhs));
        }
    }
    // A path that never turns cannot tell the lever arm from a shift.
    let eig = ata.symmetric_eigenvalues();
    if eig.min() <= 1e-9 * eig.max() {
        return None;
    }
    let x = ata.cholesky()?.solve(&atb);
    let rmse = rms(rows
        .chunks(2)
        .map(|r| (r[0].0.dot(&x) - r[0].1).hypot(r[1].0.dot(&x) - r[1].1)))?;
    Some(AntennaFit {
        a: x[0],
        b: x[1],
        tx: x[2],
        ty: x[3],
        rmse,
    })
}

/// The final map by kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct MapCounts {
    /// Landmarks in the state.
    pub confirmed: usize,
    /// Candidates outside the state.
    pub provisional: usize,
    /// Confirmed landmarks seen once in all (the textbook filter's many one-off trees).
    pub singletons: usize,
    /// Confirmed landmarks not seen again after the sighting that confirmed them.
    pub not_seen_after_confirmation: usize,
    /// Median sightings of a confirmed landmark (provisional ones included).
    pub median_sightings: u64,
}

/// Counts the map's landmarks; `confirm_after` is the session's, since a confirmed landmark's
/// `observations` start at its confirming sighting and the `confirm_after − 1` provisional
/// sightings before it are not in that count.
pub fn map_counts(map: &MapResponse, confirm_after: u32) -> MapCounts {
    let before = u64::from(confirm_after.max(1) - 1);
    let mut c = MapCounts::default();
    let mut seen: Vec<u64> = Vec::new();
    for l in &map.landmarks {
        match l.status {
            LandmarkStatusDto::Provisional => c.provisional += 1,
            LandmarkStatusDto::Confirmed => {
                c.confirmed += 1;
                let total = l.observations + before;
                seen.push(total);
                c.singletons += usize::from(total <= 1);
                c.not_seen_after_confirmation += usize::from(l.observations <= 1);
            }
        }
    }
    seen.sort_unstable();
    c.median_sightings = seen.get(seen.len() / 2).copied().unwrap_or(0);
    c
}

/// Time taken.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Timing {
    /// From creating the session to the last batch's response [s].
    pub wall_s: f64,
    /// Of that, waiting for step batches [s].
    pub posting_s: f64,
    /// Time in the filter, from `/stats` [ms].
    pub server_ms: f64,
    /// `server_ms` per scan: all filter time, the ~9 predictions between scans included [ms].
    pub server_ms_per_scan: f64,
    /// Mean filter time per step [µs].
    pub server_us_per_step: f64,
    /// Longest single step [µs].
    pub server_max_step_us: f64,
    /// Seconds of data per second of wall time.
    pub realtime_factor: f64,
}

/// The JSON report of a replay.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// The dataset folder.
    pub dataset: PathBuf,
    /// The server's base URL.
    pub server: String,
    /// The session's id.
    pub session: String,
    /// Time of the initial pose [s].
    pub start: f64,
    /// Seconds of data replayed.
    pub data_seconds: f64,
    /// Steps posted.
    pub steps: usize,
    /// Of those, with a scan.
    pub scans: usize,
    /// Batches posted.
    pub batches: usize,
    /// What happened to the detections before the filter saw them.
    pub detections: DetectionTally,
    /// The filter's sighting counters, from `/stats`.
    pub sightings: SightingCounts,
    /// Mean NIS of the applied sightings (2 when consistent).
    pub nis_mean: Option<f64>,
    /// The final map.
    pub map: MapCounts,
    /// Against GPS.
    pub gps: GpsScore,
    /// The same steps without the scans (odometry alone), against GPS.
    pub dead_reckoning: Option<GpsScore>,
    /// The antenna lever arm the estimate implies.
    pub antenna_fit: Option<AntennaFit>,
    /// The final rear-axle pose.
    pub final_pose: PoseDto,
    /// Time taken.
    pub timing: Timing,
    /// The session's settings as the server resolved them.
    pub config: SessionSpecDto,
}

/// What a replay leaves for plotting.
#[derive(Debug, Clone)]
pub struct Run {
    /// The filter's rear-axle path, from `GET /trajectory`.
    pub path: Truth,
    /// The final map.
    pub map: MapResponse,
    /// The dead-reckoning path, when run.
    pub dead_reckoning: Option<Truth>,
}

/// The whole pose history of session `id`, paged, with the initial pose stamped `start`.
pub async fn trajectory(
    client: &SlamClient,
    id: &str,
    start: f64,
) -> Result<Vec<(f64, Pose2)>, ClientError> {
    let mut out = Vec::new();
    let mut since = None;
    loop {
        let page = client.get_trajectory(id, since, Some(50_000)).await?;
        let Some(last) = page.poses.last() else { break };
        since = Some(last.index);
        out.extend(page.poses.iter().map(|p| {
            (
                p.stamp
                    .unwrap_or(if p.index == 0 { start } else { f64::NAN }),
                Pose2::new(p.x, p.y, p.theta),
            )
        }));
    }
    out.retain(|(t, _)| t.is_finite());
    Ok(out)
}

/// Replays `d` with `config` through `client` and scores it; with `dead_reckoning` also the
/// controls alone in a second session.
pub async fn replay_dataset(
    client: &SlamClient,
    d: &Dataset,
    config: &SessionSpecDto,
    opts: &StepOptions,
    batch: usize,
    dead_reckoning: bool,
) -> Result<(Report, Run), ClientError> {
    let steps = d.steps(opts);
    let run = replay(client, config, &steps.steps, batch).await?;
    let path = Truth::new(trajectory(client, &run.session.id, steps.start).await?);
    let faults = gps::faults(&d.gps);
    let score = score(&path, &d.gps, &faults);
    let (dr_score, dr_path) = if dead_reckoning {
        let blind: Vec<StepDto> = steps
            .steps
            .iter()
            .map(|s| StepDto {
                observations: Vec::new(),
                ..s.clone()
            })
            .collect();
        let mut c = config.clone();
        c.name = Some("victoria park dead reckoning".into());
        let dr = replay(client, &c, &blind, batch.max(5000)).await?;
        let p = Truth::new(trajectory(client, &dr.session.id, steps.start).await?);
        client.delete_session(&dr.session.id).await?;
        (Some(self::score(&p, &d.gps, &faults)), Some(p))
    } else {
        (None, None)
    };
    let confirm_after = run
        .session
        .config
        .landmarks
        .and_then(|l| l.confirm_after)
        .unwrap_or(1);
    let s = &run.stats;
    let data_seconds = run.path.last().map_or(0.0, |p| p.0 - steps.start);
    let wall = run.elapsed.as_secs_f64();
    let final_pose = run.path.last().map_or(d.initial_pose(), |p| p.1);
    let report = Report {
        dataset: d.dir.clone(),
        server: client.base_url().to_string(),
        session: run.session.id.clone(),
        start: steps.start,
        data_seconds,
        steps: steps.steps.len(),
        scans: steps.scans,
        batches: run.batches,
        detections: steps.tally,
        sightings: s.sightings,
        nis_mean: s.nis_mean,
        map: map_counts(&run.map, confirm_after),
        antenna_fit: fit_antenna(&path, &d.gps, &faults),
        gps: score,
        dead_reckoning: dr_score,
        final_pose: final_pose.into(),
        timing: Timing {
            wall_s: wall,
            posting_s: run.posting.as_secs_f64(),
            server_ms: s.timings.apply_total_ms,
            server_ms_per_scan: s.timings.apply_total_ms / steps.scans.max(1) as f64,
            server_us_per_step: s.timings.apply_mean_us,
            server_max_step_us: s.timings.apply_max_us,
            realtime_factor: data_seconds / wall.max(1e-9),
        },
        config: run.session.config.clone(),
    };
    Ok((
        report,
        Run {
            path,
            map: run.map,
            dead_reckoning: dr_path,
        },
    ))
}

/// Association mode, for the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ModeArg {
    /// Maximum likelihood with mutual exclusion.
    Nearest,
    /// Joint compatibility branch and bound.
    Jcbb,
}

impl From<ModeArg> for AssociationModeDto {
    fn from(m: ModeArg) -> Self {
        match m {
            ModeArg::Nearest => AssociationModeDto::Nearest,
            ModeArg::Jcbb => AssociationModeDto::Jcbb,
        }
    }
}

/// Arguments of `slamd replay victoria`.
#[derive(Debug, Clone, clap::Args)]
pub struct VictoriaArgs {
    /// The dataset folder (inputs.dat, measurements.dat, gps.dat).
    pub dir: PathBuf,
    /// Base URL of a running server; without it an in-process server on 127.0.0.1:0 is used.
    #[arg(long)]
    pub server: Option<String>,
    /// Data association.
    #[arg(long, value_enum, default_value = "nearest")]
    pub mode: ModeArg,
    /// Write the JSON report here.
    #[arg(long, value_name = "FILE.json")]
    pub out: Option<PathBuf>,
    /// Write the PNG plot (map, path, GPS track, error) here.
    #[arg(long, value_name = "FILE.png")]
    pub plot: Option<PathBuf>,
    /// Session settings (the body of POST /v1/sessions) instead of the Victoria Park default;
    /// `initial_pose` is the reference protocol's unless given. `--mode` is ignored then.
    #[arg(long, value_name = "FILE.json")]
    pub config: Option<PathBuf>,
    /// Replay only the first SECONDS after the first GPS fix.
    #[arg(long, value_name = "SECONDS")]
    pub duration: Option<f64>,
    /// Leave out detections beyond this range [m] (the session's max_range is not changed).
    #[arg(long, default_value_t = defaults::MAX_RANGE)]
    pub max_range: f64,
    /// Steps per POST.
    #[arg(long, default_value_t = 1000)]
    pub batch: usize,
    /// Skip the odometry-only comparison run.
    #[arg(long)]
    pub no_dead_reckoning: bool,
}

fn file_err(path: &Path, e: impl std::fmt::Display) -> ReplayError {
    ReplayError::File {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("–".into(), |x| format!("{x:.digits$}"))
}

/// The markdown table header matching [`table_row`].
pub const TABLE_HEADER: &str = "| mode | RMSE all fixes [m] | RMSE good fixes [m] | final [m] | confirmed | provisional | singletons | server per scan [ms] | wall [s] |\n|---|---|---|---|---|---|---|---|---|";

/// The markdown table row of a report.
pub fn table_row(r: &Report) -> String {
    let mode = r
        .config
        .association
        .and_then(|a| a.mode)
        .and_then(|m| serde_json::to_value(m).ok())
        .and_then(|v| v.as_str().map(str::to_string))
        .unwrap_or_default();
    format!(
        "| {mode} | {} | {} | {} | {} | {} | {} | {:.3} | {:.1} |",
        opt(r.gps.rmse_all, 2),
        opt(r.gps.rmse, 2),
        opt(r.gps.final_error, 2),
        r.map.confirmed,
        r.map.provisional,
        r.map.singletons,
        r.timing.server_ms_per_scan,
        r.timing.wall_s,
    )
}

/// Runs `slamd replay victoria`.
pub async fn run(args: &VictoriaArgs) -> Result<(), ReplayError> {
    let d = Dataset::load(&args.dir).map_err(|e| file_err(&args.dir, e))?;
    let mut config = match &args.config {
        None => default_config(args.mode.into(), d.initial_pose()),
        Some(p) => {
            let text = fs::read_to_string(p).map_err(|e| file_err(p, e))?;
            serde_json::from_str::<SessionSpecDto>(&text).map_err(|e| file_err(p, e))?
        }
    };
    if config.initial_pose.is_none() {
        config.initial_pose = Some(d.initial_pose().into());
    }
    config.name = Some("victoria park".into());
    let local = match &args.server {
        Some(_) => None,
        None => Some(LocalServer::start(ServerConfig::default()).await?),
    };
    let client = match (&args.server, &local) {
        (Some(url), _) => SlamClient::new(url.clone()),
        (None, Some(l)) => l.client().clone(),
        (None, None) => unreachable!("a local server is started when no URL is given"),
    };
    let opts = StepOptions {
        duration: args.duration,
        max_range: Some(args.max_range),
        signature: true,
    };
    let (report, run) = replay_dataset(
        &client,
        &d,
        &config,
        &opts,
        args.batch,
        !args.no_dead_reckoning,
    )
    .await?;
    let mut wrote = Vec::new();
    if let Some(p) = &args.out {
        let text = serde_json::to_string_pretty(&report).map_err(|e| file_err(p, e))?;
        fs::write(p, text + "\n").map_err(|e| file_err(p, e))?;
        wrote.push(p.display().to_string());
    }
    if let Some(p) = &args.plot {
        render(p, &d, &report, &run).map_err(|e| file_err(p, e))?;
        wrote.push(p.display().to_string());
    }
    let g = &report.gps;
    println!(
        "victoria park: {} steps ({} scans, {:.0} s of data) in {:.1} s; laser vs GPS RMSE {} m \
         over {} fixes, {} m without {} faults; final {} m; {} landmarks ({} provisional, {} \
         singletons); {:.3} ms per scan in the server",
        report.steps,
        report.scans,
        report.data_seconds,
        report.timing.wall_s,
        opt(g.rmse_all, 2),
        g.fixes,
        opt(g.rmse, 2),
        g.faults,
        opt(g.final_error, 2),
        report.map.confirmed,
        report.map.provisional,
        report.map.singletons,
        report.timing.server_ms_per_scan,
    );
    if let Some(dr) = &report.dead_reckoning {
        println!(
            "dead reckoning: RMSE {} m over all fixes, {} m over good ones, final {} m",
            opt(dr.rmse_all, 1),
            opt(dr.rmse, 1),
            opt(dr.final_error, 1)
        );
    }
    if let Some(a) = &report.antenna_fit {
        println!(
            "antenna lever arm fitted to GPS: a {:.2} m, b {:.2} m (laser 3.78, 0.50), shift ({:.2}, {:.2}) m, RMSE {:.2} m",
            a.a, a.b, a.tx, a.ty, a.rmse
        );
    }
    if !wrote.is_empty() {
        println!("wrote {}", wrote.join(", "));
    }
    println!("\n{TABLE_HEADER}\n{}", table_row(&report));
    if let Some(l) = local {
        l.stop().await?;
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Plot

use plotters::prelude::*;

pub use super::plot::PlotError;
use super::plot::{map_chart, pe};

/// Width and height of the PNG [px].
pub const PLOT_SIZE: (u32, u32) = (1800, 860);

const EST: RGBColor = RGBColor(31, 119, 180);
const LM: RGBColor = RGBColor(214, 39, 40);
const DR: RGBColor = RGBColor(255, 127, 14);
const PROV: RGBColor = RGBColor(148, 103, 189);

/// Writes the plot of a replay to `path`: on the left the map, the laser's path and the GPS
/// track (faults as crosses), on the right the error at each fix.
pub fn render(path: &Path, d: &Dataset, report: &Report, run: &Run) -> Result<(), PlotError> {
    let text = super::plot::has_font();
    let root = BitMapBackend::new(path, PLOT_SIZE).into_drawing_area();
    root.fill(&WHITE).map_err(pe)?;
    let (left, right) = root.split_horizontally(PLOT_SIZE.1 + 60);
    let span = run.path.span().unwrap_or((report.start, report.start));
    let faults = gps::faults(&d.gps);
    let in_span = |t: f64| t >= span.0 && t <= span.1;
    let good: Vec<(f64, f64)> = d
        .gps
        .iter()
        .zip(&faults)
        .filter(|(f, &bad)| !bad && in_span(f.t))
        .map(|(f, _)| (f.x, f.y))
        .collect();
    let bad: Vec<(f64, f64)> = d
        .gps
        .iter()
        .zip(&faults)
        .filter(|(f, &bad)| bad && in_span(f.t))
        .map(|(f, _)| (f.x, f.y))
        .collect();
    let laser: Vec<(f64, f64)> = run
        .path
        .samples()
        .map(|(_, p)| {
            let l = laser_in_world(&p);
            (l.x, l.y)
        })
        .collect();
    let dr: Vec<(f64, f64)> = run
        .dead_reckoning
        .as_ref()
        .map(|p| {
            p.samples()
                .map(|(_, q)| {
                    let l = laser_in_world(&q);
                    (l.x, l.y)
                })
                .collect()
        })
        .unwrap_or_default();
    let confirmed: Vec<(f64, f64)> = run
        .map
        .landmarks
        .iter()
        .filter(|l| l.status == LandmarkStatusDto::Confirmed)
        .map(|l| (l.x, l.y))
        .collect();
    let provisional: Vec<(f64, f64)> = run
        .map
        .landmarks
        .iter()
        .filter(|l| l.status == LandmarkStatusDto::Provisional)
        .map(|l| (l.x, l.y))
        .collect();
    // Bounds from the path, the good fixes and the map (a dead-reckoning path that wanders off
    // is clipped rather than shrinking everything else).
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in laser.iter().chain(&good).chain(&confirmed) {
        (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
    }
    if x0 > x1 {
        (x0, x1, y0, y1) = (-1.0, 1.0, -1.0, 1.0);
    }
    let half = 0.5 * (x1 - x0).max(y1 - y0) * 1.04 + 1.0;
    let (cx, cy) = (0.5 * (x0 + x1), 0.5 * (y0 + y1));
    let g = &report.gps;
    let title = format!(
        "Victoria Park: laser vs GPS RMSE {} m ({} m without {} faults), {} landmarks",
        opt(g.rmse_all, 2),
        opt(g.rmse, 2),
        g.faults,
        report.map.confirmed
    );
    let mut chart = map_chart(
        &left,
        &title,
        text,
        (cx, cy),
        half,
        ("x [m] (GPS frame)", 55),
    )?;
    if !dr.is_empty() {
        let style = DR.mix(0.7).stroke_width(1);
        chart
            .draw_series(LineSeries::new(dr.iter().copied(), style))
            .map_err(pe)?
            .label("odometry alone")
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
    }
    chart
        .draw_series(
            good.iter()
                .map(|&p| Circle::new(p, 2, BLACK.mix(0.5).filled())),
        )
        .map_err(pe)?
        .label("GPS fix")
        .legend(|(x, y)| Circle::new((x + 10, y), 2, BLACK.mix(0.5).filled()));
    chart
        .draw_series(LineSeries::new(laser.iter().copied(), EST.stroke_width(2)))
        .map_err(pe)?
        .label("estimated laser path")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], EST.stroke_width(2)));
    chart
        .draw_series(confirmed.iter().map(|&p| Circle::new(p, 2, LM.filled())))
        .map_err(pe)?
        .label("landmark (trunk)")
        .legend(|(x, y)| Circle::new((x + 10, y), 3, LM.filled()));
    if !provisional.is_empty() {
        chart
            .draw_series(
                provisional
                    .iter()
                    .map(|&p| Circle::new(p, 3, PROV.stroke_width(1))),
            )
            .map_err(pe)?
            .label("provisional")
            .legend(|(x, y)| Circle::new((x + 10, y), 3, PROV.stroke_width(1)));
    }
    let inside = |&(x, y): &(f64, f64)| (x - cx).abs() < half && (y - cy).abs() < half;
    if !bad.is_empty() {
        chart
            .draw_series(
                bad.iter()
                    .filter(|p| inside(p))
                    .map(|&p| Cross::new(p, 6, BLACK.stroke_width(2))),
            )
            .map_err(pe)?
            .label("GPS fault (excluded)")
            .legend(|(x, y)| Cross::new((x + 10, y), 5, BLACK.stroke_width(2)));
    }
    if let Some(f) = d.gps.first() {
        chart
            .draw_series(std::iter::once(Circle::new(
                (f.x, f.y),
                7,
                BLACK.stroke_width(2),
            )))
            .map_err(pe)?;
    }
    if text {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK.mix(0.3))
            .label_font(("sans-serif", 14))
            .draw()
            .map_err(pe)?;
    }

    // Error at each fix.
    let errs: Vec<(f64, f64, bool)> = d
        .gps
        .iter()
        .zip(&faults)
        .filter_map(|(f, &bad)| {
            let p = run.path.at(f.t)?;
            Some((
                f.t - report.start,
                (laser_in_world(&p) - f.position()).norm(),
                bad,
            ))
        })
        .collect();
    let t_end = (span.1 - report.start).max(1.0);
    let e_top = errs
        .iter()
        .filter(|e| !e.2)
        .map(|e| e.1)
        .fold(1.0, f64::max)
        * 1.3; // headroom for the legend
    let mut b = ChartBuilder::on(&right);
    b.margin(15)
        .x_label_area_size(if text { 40 } else { 10 })
        .y_label_area_size(if text { 50 } else { 10 });
    if text {
        b.caption("laser position − GPS fix", ("sans-serif", 20));
    }
    let mut chart = b.build_cartesian_2d(0.0..t_end, 0.0..e_top).map_err(pe)?;
    let mut mesh = chart.configure_mesh();
    mesh.light_line_style(WHITE.mix(0.0));
    if text {
        mesh.x_desc("time since the first fix [s]")
            .y_desc("error [m]");
    } else {
        mesh.x_labels(0).y_labels(0);
    }
    mesh.draw().map_err(pe)?;
    chart
        .draw_series(
            errs.iter()
                .filter(|e| !e.2)
                .map(|e| Circle::new((e.0, e.1), 1, EST.filled())),
        )
        .map_err(pe)?
        .label("good fix")
        .legend(|(x, y)| Circle::new((x + 10, y), 2, EST.filled()));
    let faulty: Vec<(f64, f64)> = errs.iter().filter(|e| e.2).map(|e| (e.0, e.1)).collect();
    if !faulty.is_empty() {
        let top = e_top * 0.97;
        chart
            .draw_series(
                faulty
                    .iter()
                    .map(|&(t, e)| Cross::new((t, e.min(top)), 5, BLACK.stroke_width(2))),
            )
            .map_err(pe)?
            .label("fault (excluded from the RMSE)")
            .legend(|(x, y)| Cross::new((x + 10, y), 4, BLACK.stroke_width(2)));
        if text {
            // Faults off the scale carry their value.
            chart
                .draw_series(faulty.iter().filter(|f| f.1 > top).map(|&(t, e)| {
                    Text::new(
                        format!("{e:.0} m"),
                        (t + 0.01 * t_end, top),
                        ("sans-serif", 14),
                    )
                }))
                .map_err(pe)?;
        }
    }
    if let Some(r) = g.rmse {
        chart
            .draw_series(LineSeries::new([(0.0, r), (t_end, r)], LM.stroke_width(1)))
            .map_err(pe)?
            .label(format!("RMSE {r:.2} m"))
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], LM.stroke_width(1)));
    }
    if text {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK.mix(0.3))
            .label_font(("sans-serif", 14))
            .draw()
            .map_err(pe)?;
    }
    root.present().map_err(pe)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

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
