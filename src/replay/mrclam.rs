//! The UTIAS Multi-Robot Cooperative Localization and Mapping datasets (K. Y. K. Leung,
//! Y. Halpern, T. D. Barfoot, H. H. T. Liu, IJRR 30(8):969-974, 2011): loading one robot of a
//! dataset folder, turning it into API steps, the default session settings, and the residual
//! analysis those settings were measured with.
//!
//! **Steps.** Odometry (~67 Hz, irregular) and sightings are merged on one clock. Every distinct
//! event time `T` after the first odometry row `t₀` becomes one step: the velocity command last
//! read before `T` held for `dt = T − T_prev`, then every landmark sighting stamped `T` (several
//! share a time; a sighting at the time of an odometry row makes `dt` that row's gap, one taken at
//! `t₀` a `dt = 0` step). Sightings name barcodes: `Barcodes.dat` maps them to subjects, subjects
//! 1-5 are the robots (dropped: they move) and the rest landmarks, named `L<subject>`; barcodes
//! listed nowhere are dropped too. The mapping differs between the nine datasets, so it is always
//! read from the folder.
//!
//! **Analysis.** The odometry is integrated with the session's own velocity model over windows
//! of `Δ` seconds, each started at the true pose, and the end compared with the true pose. The
//! error in the frame of the window's start (forward, lateral, heading) has variance `q·Δ` if the
//! velocity errors are white: `q` is the per-second `pose_noise` density. Several `Δ` are
//! reported so that one can see whether the growth is linear. Sensor residuals are sightings
//! against the range and bearing predicted from the true robot pose and landmark position.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use nalgebra::Vector2;
use serde::Serialize;

use super::rows::{self, ms, RowError};
use super::score::Truth;
use crate::http::dto::{
    AssociationConfigDto, ControlDto, LinearizationDto, MotionDto, MotionModelName, ObservationDto,
    PoseDto, SensorDto, SessionSpecDto, SmootherConfigDto, StepDto, UpdateOrderDto,
};
use crate::slam::{wrap_angle, Control, MotionModel, Pose2, SensorModel};

/// Subjects 1-5 are the five robots in every MRCLAM dataset; the others are landmarks.
pub const ROBOTS: std::ops::RangeInclusive<u32> = 1..=5;

/// A problem with a dataset folder.
#[derive(Debug, thiserror::Error)]
pub enum MrclamError {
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
    /// The robot has no odometry rows.
    #[error("{0}: no odometry rows")]
    NoOdometry(PathBuf),
}

/// One odometry row: the velocity command read at `t`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OdometryRow {
    /// [s], Unix time.
    pub t: f64,
    /// Forward velocity [m/s].
    pub v: f64,
    /// Angular velocity [rad/s].
    pub w: f64,
}

/// One camera sighting as recorded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SightingRow {
    /// [s], Unix time.
    pub t: f64,
    /// The barcode read (not the subject, whatever the file's header says).
    pub barcode: i64,
    /// [m].
    pub range: f64,
    /// [rad], counter-clockwise from the robot's heading.
    pub bearing: f64,
}

/// One robot of an MRCLAM dataset folder.
#[derive(Debug, Clone)]
pub struct Dataset {
    /// The folder.
    pub dir: PathBuf,
    /// The robot, 1-5.
    pub robot: u32,
    /// Barcode → subject, from `Barcodes.dat`.
    pub barcodes: HashMap<i64, u32>,
    /// Landmark name (`L<subject>`) → true position, from `Landmark_Groundtruth.dat` when the
    /// folder has it (empty otherwise).
    pub landmarks: HashMap<String, Vector2<f64>>,
    /// Odometry rows, time-ordered.
    pub odometry: Vec<OdometryRow>,
    /// Sightings, time-ordered (stable: rows sharing a time keep their file order).
    pub sightings: Vec<SightingRow>,
    /// The Vicon path, when the folder has `RobotK_Groundtruth.dat`.
    pub truth: Option<Truth>,
}

/// How a robot's sightings were used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct SightingTally {
    /// Sent to the filter.
    pub landmark: usize,
    /// Of other robots: dropped.
    pub robot: usize,
    /// Of barcodes listed nowhere: dropped.
    pub unknown_barcode: usize,
    /// Before the first odometry row or after `until`: dropped.
    pub out_of_span: usize,
    /// Beyond `max_range`: dropped.
    pub beyond_range: usize,
}

/// A robot's data as API steps.
#[derive(Debug, Clone)]
pub struct Steps {
    /// Time of the initial pose [s]: the first odometry row.
    pub start: f64,
    /// One per distinct event time after `start`, seq 1, 2, …, stamped in Unix seconds.
    pub steps: Vec<StepDto>,
    /// What happened to the sightings.
    pub tally: SightingTally,
}

/// [`rows::read_rows`], naming the file in the error.
fn read_rows(path: &Path, cols: usize) -> Result<Vec<(usize, Vec<f64>)>, MrclamError> {
    rows::read_rows(path, cols).map_err(|e| match e {
        RowError::Io(source) => MrclamError::Io {
            path: path.to_path_buf(),
            source,
        },
        RowError::Parse { line, message } => MrclamError::Parse {
            path: path.to_path_buf(),
            line,
            message,
        },
    })
}

fn integer(path: &Path, line: usize, v: f64) -> Result<i64, MrclamError> {
    if v.fract() == 0.0 {
        Ok(v as i64)
    } else {
        Err(MrclamError::Parse {
            path: path.to_path_buf(),
            line,
            message: format!("expected an integer id, got {v}"),
        })
    }
}

impl Dataset {
    /// Loads robot `robot` of the folder `dir`. `Barcodes.dat`, `RobotK_Odometry.dat` and
    /// `RobotK_Measurement.dat` are required; the ground-truth files are optional.
    pub fn load(dir: &Path, robot: u32) -> Result<Self, MrclamError> {
        let file = |name: String| dir.join(name);
        let bpath = file("Barcodes.dat".into());
        let mut barcodes = HashMap::new();
        for (line, r) in read_rows(&bpath, 2)? {
            let subject = integer(&bpath, line, r[0])?;
            let barcode = integer(&bpath, line, r[1])?;
            barcodes.insert(barcode, subject as u32);
        }
        let lpath = file("Landmark_Groundtruth.dat".into());
        let mut landmarks = HashMap::new();
        if lpath.exists() {
            for (line, r) in read_rows(&lpath, 3)? {
                let subject = integer(&lpath, line, r[0])?;
                landmarks.insert(format!("L{subject}"), Vector2::new(r[1], r[2]));
            }
        }
        let opath = file(format!("Robot{robot}_Odometry.dat"));
        let mut odometry: Vec<OdometryRow> = read_rows(&opath, 3)?
            .into_iter()
            .map(|(_, r)| OdometryRow {
                t: r[0],
                v: r[1],
                w: r[2],
            })
            .collect();
        if odometry.is_empty() {
            return Err(MrclamError::NoOdometry(opath));
        }
        odometry.sort_by(|a, b| a.t.total_cmp(&b.t));
        let mpath = file(format!("Robot{robot}_Measurement.dat"));
        let mut sightings = Vec::new();
        for (line, r) in read_rows(&mpath, 4)? {
            sightings.push(SightingRow {
                t: r[0],
                barcode: integer(&mpath, line, r[1])?,
                range: r[2],
                bearing: r[3],
            });
        }
        sightings.sort_by(|a, b| a.t.total_cmp(&b.t));
        let gpath = file(format!("Robot{robot}_Groundtruth.dat"));
        let truth = if gpath.exists() {
            let rows = read_rows(&gpath, 4)?;
            Some(Truth::new(
                rows.into_iter()
                    .map(|(_, r)| (r[0], Pose2::new(r[1], r[2], r[3])))
                    .collect(),
            ))
        } else {
            None
        };
        Ok(Self {
            dir: dir.to_path_buf(),
            robot,
            barcodes,
            landmarks,
            odometry,
            sightings,
            truth,
        })
    }

    /// The landmark name of a barcode, `None` for robots and unlisted barcodes.
    pub fn landmark_of(&self, barcode: i64) -> Option<String> {
        self.barcodes
            .get(&barcode)
            .filter(|s| !ROBOTS.contains(s))
            .map(|s| format!("L{s}"))
    }

    /// Time of the initial pose: the first odometry row.
    pub fn start(&self) -> f64 {
        self.odometry[0].t
    }

    /// The true pose at the start, if the ground truth covers it.
    pub fn initial_pose(&self) -> Option<Pose2> {
        self.truth.as_ref()?.at(self.start())
    }

    /// The data up to `until` seconds after the start (all of it for `None`) as steps, leaving
    /// out sightings beyond `max_range` metres.
    pub fn steps(&self, until: Option<f64>, max_range: Option<f64>) -> Steps {
        let t0 = ms(self.start());
        let end = until.map_or(i64::MAX, |d| t0 + ms(d));
        let mut tally = SightingTally::default();
        // Landmark sightings in span, grouped by time below.
        let mut seen: Vec<(i64, ObservationDto)> = Vec::new();
        for s in &self.sightings {
            let t = ms(s.t);
            match self.landmark_of(s.barcode) {
                _ if t < t0 || t > end => tally.out_of_span += 1,
                Some(_) if max_range.is_some_and(|r| s.range > r) => tally.beyond_range += 1,
                Some(name) => {
                    tally.landmark += 1;
                    seen.push((
                        t,
                        ObservationDto {
                            range: s.range,
                            bearing: s.bearing,
                            landmark: Some(name),
                            signature: None,
                        },
                    ));
                }
                None if self.barcodes.contains_key(&s.barcode) => tally.robot += 1,
                None => tally.unknown_barcode += 1,
            }
        }
        let odo: Vec<(i64, &OdometryRow)> = self
            .odometry
            .iter()
            .map(|o| (ms(o.t), o))
            .take_while(|(t, _)| *t <= end)
            .collect();
        let mut steps = Vec::with_capacity(odo.len() + seen.len());
        let (mut i, mut j) = (0, 0);
        let (mut v, mut w) = (0.0, 0.0);
        let mut prev = t0;
        // Commands read at t0 itself are in force from the start.
        while i < odo.len() && odo[i].0 == t0 {
            (v, w) = (odo[i].1.v, odo[i].1.w);
            i += 1;
        }
        loop {
            let next = match (odo.get(i), seen.get(j)) {
                (None, None) => break,
                (Some(o), None) => o.0,
                (None, Some(s)) => s.0,
                (Some(o), Some(s)) => o.0.min(s.0),
            };
            let mut observations = Vec::new();
            while j < seen.len() && seen[j].0 == next {
                observations.push(seen[j].1.clone());
                j += 1;
            }
            steps.push(StepDto {
                seq: Some(steps.len() as u64 + 1),
                stamp: Some(next as f64 / 1000.0),
                control: Some(ControlDto::from(&Control::Velocity {
                    v,
                    w,
                    dt: (next - prev) as f64 / 1000.0,
                })),
                observations,
            });
            while i < odo.len() && odo[i].0 == next {
                (v, w) = (odo[i].1.v, odo[i].1.w);
                i += 1;
            }
            prev = next;
        }
        Steps {
            start: t0 as f64 / 1000.0,
            steps,
            tally,
        }
    }
}

/// Noise figures for MRCLAM, from [`analyze`] over all five robots of Dataset 6 (pooled;
/// `slamd replay mrclam DIR --robot 1,2,3,4,5 --analyze` prints them, docs/mrclam.md explains
/// each). None was tuned on the replay's score.
pub mod noise {
    /// Position noise density along x and y [m²/s]: the fitted forward density (2.0e-4), used
    /// in every direction since `pose_noise` is world-frame.
    pub const POSITION: f64 = 2.0e-4;
    /// Heading noise density [rad²/s]: the fitted heading density.
    pub const HEADING: f64 = 1.1e-3;
    /// Range σ [m]: the white residual σ (0.171) × √τ for its serial correlation (τ = 10.6).
    pub const RANGE_STD: f64 = 0.56;
    /// Bearing σ [rad]: the white residual σ (0.0114) × √τ (τ = 8.4).
    pub const BEARING_STD: f64 = 0.033;
    /// Initial position σ: Vicon is millimetre-accurate, this leaves room for the interpolation
    /// to the first odometry time [m].
    pub const INITIAL_POSITION_STD: f64 = 0.005;
    /// Initial heading σ [rad].
    pub const INITIAL_HEADING_STD: f64 = 0.005;
}

/// The fixed-lag smoother's lag [s]: the typical dead-reckoning stretch of Dataset 6, the
/// time-weighted median of the gaps longer than 5 s between a robot's landmark sightings,
/// pooled over the five robots (29 s; 27-31 s for thresholds of 1-10 s), so that a keyframe
/// taken as a typical gap opens is still in the window when landmarks come back.
/// docs/mrclam.md shows other lags.
pub const SMOOTHER_LAG: f64 = 30.0;

/// Seconds between the smoother's keyframes: over 1 s the odometry errs by about 1 cm and
/// 0.04 rad (the `--analyze` windows), well below the filter's own error, so the path between
/// two keyframes can follow the filter's relative motion.
pub const KEYFRAME_EVERY: f64 = 1.0;

/// The default session for an MRCLAM robot starting at `initial`: velocity model with
/// per-second pose noise only (per-control alphas at 67 Hz would make the filter over-confident),
/// the measured sensor noise, known correspondences, the 0.9999 outlier gate against misread
/// barcodes, and first-estimates Jacobians for landmarks with a step's sightings in one joint
/// update, so that every Jacobian of a step is taken at the step's predicted pose (the FEJ
/// condition; docs/mrclam.md has the diagnosis behind it and the alternatives measured), and
/// a fixed-lag smoother of [`SMOOTHER_LAG`] for the path (the filtered pose is the same without
/// it; the smoothed path is read back as well and scored beside it).
pub fn default_config(initial: Pose2) -> SessionSpecDto {
    let diag =
        |a: f64, b: f64, c: f64| vec![vec![a, 0.0, 0.0], vec![0.0, b, 0.0], vec![0.0, 0.0, c]];
    let p0 = noise::INITIAL_POSITION_STD.powi(2);
    let h0 = noise::INITIAL_HEADING_STD.powi(2);
    SessionSpecDto {
        name: None,
        initial_pose: Some(PoseDto::from(initial)),
        initial_covariance: Some(diag(p0, p0, h0)),
        motion: Some(MotionDto {
            model: Some(MotionModelName::Velocity),
            alphas: Some(vec![0.0; 4]),
            pose_noise: Some(diag(noise::POSITION, noise::POSITION, noise::HEADING)),
            ..MotionDto::default()
        }),
        sensor: Some(SensorDto {
            range_std: Some(noise::RANGE_STD),
            bearing_std: Some(noise::BEARING_STD),
            ..SensorDto::default()
        }),
        association: Some(AssociationConfigDto {
            outlier_gate: Some(0.9999),
            ..AssociationConfigDto::default()
        }),
        update: Some(UpdateOrderDto::Joint),
        linearization: Some(LinearizationDto::FirstEstimate),
        smoother: Some(SmootherConfigDto {
            lag_s: SMOOTHER_LAG,
            keyframe_every_s: Some(KEYFRAME_EVERY),
        }),
        ..SessionSpecDto::default()
    }
}

/// Mean, standard deviation and a robust one of a sample.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct Moments {
    /// Sample size.
    pub n: usize,
    /// Mean.
    pub mean: f64,
    /// Standard deviation.
    pub std: f64,
    /// 1.4826 × median absolute deviation from the median: the standard deviation of the
    /// Gaussian core, unmoved by a few gross outliers.
    pub robust_std: f64,
}

impl Moments {
    /// Of `xs`.
    pub fn of(xs: &[f64]) -> Self {
        let n = xs.len();
        if n == 0 {
            return Self::default();
        }
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n.max(2) - 1) as f64;
        let med = median(xs.to_vec());
        let mad = median(xs.iter().map(|x| (x - med).abs()).collect());
        Self {
            n,
            mean,
            std: var.sqrt(),
            robust_std: 1.4826 * mad,
        }
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Odometry error over windows of one length.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct OdometryWindow {
    /// Window length Δ [s].
    pub seconds: f64,
    /// Forward error in the window's starting frame [m].
    pub forward: Moments,
    /// Lateral error [m].
    pub lateral: Moments,
    /// Heading error [rad].
    pub heading: Moments,
    /// `forward.std² / Δ` [m²/s].
    pub forward_density: f64,
    /// `lateral.std² / Δ` [m²/s].
    pub lateral_density: f64,
    /// `heading.std² / Δ` [rad²/s].
    pub heading_density: f64,
}

/// Sensor residuals against the truth, with the gross outliers (misread barcodes) counted
/// apart: beyond 5 robust standard deviations in either component.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SensorResiduals {
    /// Range residual (measured − predicted) [m], all sightings.
    pub range: Moments,
    /// Bearing residual [rad], all sightings.
    pub bearing: Moments,
    /// Sightings beyond 5 robust σ in range or bearing.
    pub gross: usize,
    /// Range residual without them [m].
    pub range_core: Moments,
    /// Bearing residual without them [rad].
    pub bearing_core: Moments,
}

/// A straight line `var(Δ) = a + q·Δ` fitted (least squares) to the window variances: `q` is
/// the white-noise density, `a` what does not grow with the window (truth jitter, a clock offset
/// between odometry and Vicon).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DensityFit {
    /// Forward density [m²/s].
    pub forward: f64,
    /// Lateral density [m²/s] (mostly heading error turned sideways: the filter's Jacobian
    /// already propagates that).
    pub lateral: f64,
    /// Heading density [rad²/s].
    pub heading: f64,
    /// Forward intercept [m²].
    pub forward_intercept: f64,
    /// Heading intercept [rad²].
    pub heading_intercept: f64,
}

/// Core (gross outliers removed) residuals of the sightings in one range band.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RangeBand {
    /// Lower edge [m].
    pub from: f64,
    /// Upper edge [m].
    pub to: f64,
    /// Mean true range of its sightings [m].
    pub true_range: f64,
    /// Range residual [m].
    pub range: Moments,
    /// Bearing residual [rad].
    pub bearing: Moments,
}

/// What [`analyze`] measured.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Analysis {
    /// Robots pooled.
    pub robots: Vec<u32>,
    /// Odometry error per window length.
    pub odometry: Vec<OdometryWindow>,
    /// Densities fitted over all window lengths.
    pub density: DensityFit,
    /// Landmark sighting residuals.
    pub sensor: SensorResiduals,
    /// The same by true range.
    pub bands: Vec<RangeBand>,
    /// Serial correlation of the sensor residuals.
    pub correlation: Correlation,
    /// The noise figures these measurements suggest.
    pub suggested: Suggested,
}

/// Edges of the range bands [m].
pub const BANDS: [f64; 6] = [0.0, 2.0, 3.0, 4.0, 5.0, 20.0];

/// `(a, q)` of the least-squares line through `(x, y)` points.
fn line_fit(pts: &[(f64, f64)]) -> (f64, f64) {
    let n = pts.len() as f64;
    let mx = pts.iter().map(|p| p.0).sum::<f64>() / n;
    let my = pts.iter().map(|p| p.1).sum::<f64>() / n;
    let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let q = sxy / sxx;
    (my - q * mx, q)
}

/// Window lengths of the odometry analysis [s].
pub const WINDOWS: [f64; 5] = [0.25, 0.5, 1.0, 2.0, 4.0];

/// Measures odometry and sensor residuals of `robots` (pooled) against their ground truth.
/// Robots without ground truth or landmark positions contribute nothing.
pub fn analyze(robots: &[Dataset]) -> Analysis {
    let mut odometry = Vec::new();
    for &dt in &WINDOWS {
        let (mut f, mut l, mut h) = (Vec::new(), Vec::new(), Vec::new());
        for d in robots {
            if let Some(truth) = &d.truth {
                for e in odometry_errors(d, truth, dt) {
                    f.push(e[0]);
                    l.push(e[1]);
                    h.push(e[2]);
                }
            }
        }
        let (forward, lateral, heading) = (Moments::of(&f), Moments::of(&l), Moments::of(&h));
        odometry.push(OdometryWindow {
            seconds: dt,
            forward,
            lateral,
            heading,
            forward_density: forward.std.powi(2) / dt,
            lateral_density: lateral.std.powi(2) / dt,
            heading_density: heading.std.powi(2) / dt,
        });
    }
    let fit = |f: fn(&OdometryWindow) -> f64| {
        line_fit(
            &odometry
                .iter()
                .map(|w| (w.seconds, f(w)))
                .collect::<Vec<_>>(),
        )
    };
    let (fa, fq) = fit(|w| w.forward.std.powi(2));
    let (_, lq) = fit(|w| w.lateral.std.powi(2));
    let (ha, hq) = fit(|w| w.heading.std.powi(2));
    let density = DensityFit {
        forward: fq,
        lateral: lq,
        heading: hq,
        forward_intercept: fa,
        heading_intercept: ha,
    };
    let res: Vec<Residual> = robots.iter().flat_map(sensor_residuals).collect();
    let dr: Vec<f64> = res.iter().map(|r| r.range).collect();
    let db: Vec<f64> = res.iter().map(|r| r.bearing).collect();
    let (range, bearing) = (Moments::of(&dr), Moments::of(&db));
    let core: Vec<&Residual> = res
        .iter()
        .filter(|r| {
            (r.range - range.mean).abs() <= 5.0 * range.robust_std
                && (r.bearing - bearing.mean).abs() <= 5.0 * bearing.robust_std
        })
        .collect();
    let moments = |rs: &[&Residual], f: fn(&Residual) -> f64| {
        Moments::of(&rs.iter().map(|r| f(r)).collect::<Vec<_>>())
    };
    let bands: Vec<RangeBand> = BANDS
        .windows(2)
        .map(|e| {
            let inside: Vec<&Residual> = core
                .iter()
                .copied()
                .filter(|r| r.true_range >= e[0] && r.true_range < e[1])
                .collect();
            RangeBand {
                from: e[0],
                to: e[1],
                true_range: moments(&inside, |r| r.true_range).mean,
                range: moments(&inside, |r| r.range),
                bearing: moments(&inside, |r| r.bearing),
            }
        })
        .collect();
    let (range_core, bearing_core) = (moments(&core, |r| r.range), moments(&core, |r| r.bearing));
    // σr(r) = a + b·r through the bands' σ at their mean true range; then τ of the range
    // residuals standardised by that σ, so that correlation is measured on what the
    // range-dependent model calls white.
    let (a, b) = line_fit(
        &bands
            .iter()
            .filter(|b| b.range.n > 1)
            .map(|b| (b.true_range, b.range.std))
            .collect::<Vec<_>>(),
    );
    let standardised: Vec<Residual> = core
        .iter()
        .map(|r| Residual {
            range: (r.range - range_core.mean) / (a + b * r.true_range).max(1e-3),
            ..(*r).clone()
        })
        .collect();
    let standardised: Vec<&Residual> = standardised.iter().collect();
    let range_iat_scaled = correlation(
        &standardised,
        &moments(&standardised, |r| r.range),
        &bearing_core,
    )
    .range_iat;
    let range_model = RangeModel {
        white_std: a,
        white_std_per_m: b,
        range_iat: range_iat_scaled,
        range_std: a * range_iat_scaled.sqrt(),
        range_std_per_m: b * range_iat_scaled.sqrt(),
    };
    let correlation = correlation(&core, &range_core, &bearing_core);
    let suggested = Suggested {
        position_density: density.forward,
        heading_density: density.heading,
        range_std: range_core.std * correlation.range_iat.sqrt(),
        bearing_std: bearing_core.std * correlation.bearing_iat.sqrt(),
        range_model,
    };
    Analysis {
        robots: robots.iter().map(|d| d.robot).collect(),
        odometry,
        density,
        bands,
        sensor: SensorResiduals {
            range,
            bearing,
            gross: res.len() - core.len(),
            range_core,
            bearing_core,
        },
        correlation,
        suggested,
    }
}

/// How alike the residuals of one robot's sightings of one landmark are, by time apart.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LagCorrelation {
    /// Upper edge of the lag band [s] (the lower is the previous band's).
    pub upto: f64,
    /// Pairs of sightings in the band.
    pub pairs: usize,
    /// Correlation of their range residuals.
    pub range: f64,
    /// Correlation of their bearing residuals.
    pub bearing: f64,
}

/// Serial correlation of the sensor residuals and what it does to their information.
///
/// A sighting is followed by others of the same landmark a fraction of a second later whose
/// errors are nearly the same (the camera's range comes from the barcode's apparent size, so a
/// viewpoint's error persists). The filter takes every sighting as independent, so it would
/// count the same error many times. The integrated autocorrelation
/// `τ = 1 + (2/N) Σ_{i<j, same landmark, tⱼ−tᵢ ≤ H} ρᵢⱼ` over a horizon `H` is the number of
/// sightings worth one independent one; the white σ scaled by `√τ` gives the sightings the
/// weight their information has. `H` is the typical length of a pass: the sighting-weighted
/// median duration of runs of sightings of one landmark with gaps under [`PASS_GAP`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Correlation {
    /// By lag band.
    pub lags: Vec<LagCorrelation>,
    /// The horizon `H` [s].
    pub pass_seconds: f64,
    /// `τ` of the range residuals.
    pub range_iat: f64,
    /// `τ` of the bearing residuals.
    pub bearing_iat: f64,
}

/// A gap between sightings of one landmark that ends a pass [s].
pub const PASS_GAP: f64 = 1.0;

/// Upper edges of the lag bands [s].
pub const LAGS: [f64; 7] = [0.3, 0.6, 1.0, 2.0, 4.0, 8.0, 20.0];

/// The noise a session should assume, from the measurements: the fitted odometry densities
/// and the sensor's white σ scaled for serial correlation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Suggested {
    /// `pose_noise` x and y [m²/s] (the forward density, applied in every direction).
    pub position_density: f64,
    /// `pose_noise` θ [rad²/s].
    pub heading_density: f64,
    /// σr [m].
    pub range_std: f64,
    /// σφ [rad].
    pub bearing_std: f64,
    /// The range-dependent alternative to `range_std`.
    pub range_model: RangeModel,
}

/// Range noise growing with range, `σr(r) = range_std + range_std_per_m · r`: a line through
/// the range bands' white σ at their mean true range, scaled by `√τ` of the residuals
/// standardised by that line.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RangeModel {
    /// Intercept of the white σ line [m].
    pub white_std: f64,
    /// Slope of the white σ line [m/m].
    pub white_std_per_m: f64,
    /// `τ` of the standardised range residuals.
    pub range_iat: f64,
    /// Session `sensor.range_std` [m].
    pub range_std: f64,
    /// Session `sensor.range_std_per_m` [m/m].
    pub range_std_per_m: f64,
}

/// One landmark sighting against the truth.
#[derive(Debug, Clone, PartialEq)]
struct Residual {
    /// Which robot saw it.
    robot: u32,
    /// Which landmark.
    landmark: String,
    /// When [s].
    t: f64,
    /// Measured − predicted range [m].
    range: f64,
    /// Measured − predicted bearing [rad].
    bearing: f64,
    /// The true range [m].
    true_range: f64,
}

fn correlation(core: &[&Residual], rm: &Moments, bm: &Moments) -> Correlation {
    let mut runs: HashMap<(u32, &str), Vec<&Residual>> = HashMap::new();
    for r in core {
        runs.entry((r.robot, r.landmark.as_str()))
            .or_default()
            .push(r);
    }
    // Pass lengths, weighted by the sightings in them.
    let mut passes: Vec<(f64, usize)> = Vec::new();
    for rs in runs.values_mut() {
        rs.sort_by(|a, b| a.t.total_cmp(&b.t));
        let mut start = 0;
        for k in 1..=rs.len() {
            if k == rs.len() || rs[k].t - rs[k - 1].t > PASS_GAP {
                passes.push((rs[k - 1].t - rs[start].t, k - start));
                start = k;
            }
        }
    }
    passes.sort_by(|a, b| a.0.total_cmp(&b.0));
    let total: usize = passes.iter().map(|p| p.1).sum();
    let mut acc = 0;
    let mut pass_seconds = 0.0;
    for &(d, n) in &passes {
        acc += n;
        if 2 * acc >= total {
            pass_seconds = d;
            break;
        }
    }
    let (vr, vb) = (rm.std.powi(2), bm.std.powi(2));
    let mut bands = vec![(0usize, 0.0, 0.0); LAGS.len()];
    let (mut sum_r, mut sum_b) = (0.0, 0.0);
    for rs in runs.values() {
        for i in 0..rs.len() {
            for j in i + 1..rs.len() {
                let lag = rs[j].t - rs[i].t;
                if lag > LAGS[LAGS.len() - 1] {
                    break;
                }
                let pr = (rs[i].range - rm.mean) * (rs[j].range - rm.mean) / vr;
                let pb = (rs[i].bearing - bm.mean) * (rs[j].bearing - bm.mean) / vb;
                let k = LAGS.partition_point(|&u| u < lag);
                bands[k].0 += 1;
                bands[k].1 += pr;
                bands[k].2 += pb;
                if lag <= pass_seconds {
                    sum_r += pr;
                    sum_b += pb;
                }
            }
        }
    }
    let n = core.len().max(1) as f64;
    Correlation {
        lags: LAGS
            .iter()
            .zip(bands)
            .map(|(&upto, (pairs, r, b))| LagCorrelation {
                upto,
                pairs,
                range: r / pairs.max(1) as f64,
                bearing: b / pairs.max(1) as f64,
            })
            .collect(),
        pass_seconds,
        range_iat: (1.0 + 2.0 * sum_r / n).max(1.0),
        bearing_iat: (1.0 + 2.0 * sum_b / n).max(1.0),
    }
}

/// Back-to-back windows of `window` seconds: odometry integrated from the true pose at the
/// start, error against the true pose at the end in the starting frame (forward, lateral,
/// heading).
fn odometry_errors(d: &Dataset, truth: &Truth, window: f64) -> Vec<[f64; 3]> {
    let model = MotionModel::Velocity;
    let odo = &d.odometry;
    let mut out = Vec::new();
    let mut k = 0;
    while k + 1 < odo.len() {
        let t_start = odo[k].t;
        let Some(start) = truth.at(t_start) else {
            k += 1;
            continue;
        };
        let mut pose = start;
        let mut j = k;
        while j + 1 < odo.len() && odo[j + 1].t <= t_start + window {
            let u = Control::Velocity {
                v: odo[j].v,
                w: odo[j].w,
                dt: odo[j + 1].t - odo[j].t,
            };
            pose = model.step(&pose, &u).expect("finite control").pose;
            j += 1;
        }
        if j == k {
            k += 1;
            continue;
        }
        if let Some(end) = truth.at(odo[j].t) {
            let (s, c) = start.theta.sin_cos();
            let (ex, ey) = (pose.x - end.x, pose.y - end.y);
            out.push([
                c * ex + s * ey,
                -s * ex + c * ey,
                wrap_angle(pose.theta - end.theta),
            ]);
        }
        k = j;
    }
    out
}

/// Residuals of the robot's landmark sightings against the truth.
fn sensor_residuals(d: &Dataset) -> Vec<Residual> {
    let Some(truth) = &d.truth else {
        return Vec::new();
    };
    let sensor = SensorModel::default();
    d.sightings
        .iter()
        .filter_map(|s| {
            let landmark = d.landmark_of(s.barcode)?;
            let m = d.landmarks.get(&landmark)?;
            let z = sensor.predict(&truth.at(s.t)?, m)?.z;
            Some(Residual {
                robot: d.robot,
                landmark,
                t: s.t,
                range: s.range - z[0],
                bearing: wrap_angle(s.bearing - z[1]),
                true_range: z[0],
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, name: &str, text: &str) {
        std::fs::write(dir.join(name), text).unwrap();
    }

    fn tiny() -> (tempdir::Dir, Dataset) {
        let dir = tempdir::Dir::new();
        write(
            dir.path(),
            "Barcodes.dat",
            "# header\n1 5\n2 14\n6 63\n7 81\n",
        );
        write(
            dir.path(),
            "Landmark_Groundtruth.dat",
            "6 1.0 2.0 0 0\n7 3.0 4.0 0 0\n",
        );
        write(
            dir.path(),
            "Robot1_Odometry.dat",
            "# t v w\n10.000 0.5 0.0\n10.020 0.5 0.1\n10.050 0.0 0.0\n",
        );
        write(
            dir.path(),
            "Robot1_Measurement.dat",
            "9.990 63 1.0 0.1\n10.000 63 2.0 0.2\n10.020 81 3.0 0.3\n10.030 63 4.0 0.4\n\
             10.030 81 5.0 0.5\n10.030 14 6.0 0.6\n10.040 99 7.0 0.7\n",
        );
        let d = Dataset::load(dir.path(), 1).unwrap();
        (dir, d)
    }

    /// A throwaway directory under the system temp dir.
    mod tempdir {
        pub struct Dir(std::path::PathBuf);
        impl Dir {
            pub fn new() -> Self {
                let p = std::env::temp_dir().join(format!("slamd-mrclam-{}", uuid::Uuid::new_v4()));
                std::fs::create_dir_all(&p).unwrap();
                Self(p)
            }
            pub fn path(&self) -> &std::path::Path {
                &self.0
            }
        }
        impl Drop for Dir {
            fn drop(&mut self) {
                let _ = std::fs::remove_dir_all(&self.0);
            }
        }
    }

    #[test]
    fn steps_merge_streams_and_map_barcodes() {
        let (_dir, d) = tiny();
        let s = d.steps(None, None);
        assert_eq!(s.start, 10.0);
        assert_eq!(
            s.tally,
            SightingTally {
                landmark: 4,
                robot: 1,
                unknown_barcode: 1,
                out_of_span: 1,
                beyond_range: 0,
            }
        );
        let view: Vec<(f64, f64, f64, Vec<&str>)> = s
            .steps
            .iter()
            .map(|st| {
                let c = st.control.unwrap();
                let names = st
                    .observations
                    .iter()
                    .map(|o| o.landmark.as_deref().unwrap())
                    .collect();
                (st.stamp.unwrap(), c.dt.unwrap(), c.w.unwrap(), names)
            })
            .collect();
        let close = |a: f64, b: f64| (a - b).abs() < 1e-9;
        // 10.04 carries only an unknown barcode, so it is no event.
        let want: [(f64, f64, f64, &[&str]); 4] = [
            (10.0, 0.0, 0.0, &["L6"]),
            (10.02, 0.02, 0.0, &["L7"]),
            (10.03, 0.01, 0.1, &["L6", "L7"]),
            (10.05, 0.02, 0.1, &[]),
        ];
        assert_eq!(view.len(), want.len());
        for (got, want) in view.iter().zip(want.iter()) {
            assert!(close(got.0, want.0) && close(got.1, want.1) && close(got.2, want.2));
            assert_eq!(got.3, want.3);
        }
        assert!(s
            .steps
            .iter()
            .enumerate()
            .all(|(k, st)| st.seq == Some(k as u64 + 1)));
        assert_eq!(d.steps(Some(0.025), None).steps.len(), 2);
        assert_eq!(d.steps(None, Some(2.5)).tally.beyond_range, 3);
    }

    #[test]
    fn bad_rows_are_located() {
        let (dir, _) = tiny();
        write(
            dir.path(),
            "Robot1_Odometry.dat",
            "10.0 0.5 0.0\n10.1 oops 0.0\n",
        );
        match Dataset::load(dir.path(), 1) {
            Err(MrclamError::Parse { line: 2, .. }) => {}
            other => panic!("expected a parse error at line 2, got {other:?}"),
        }
    }

    #[test]
    fn moments_resist_outliers() {
        let mut xs: Vec<f64> = (0..1000)
            .map(|k| ((k * 7919) % 1000) as f64 / 1000.0 - 0.5)
            .collect();
        let clean = Moments::of(&xs);
        xs.extend([100.0, -100.0, 50.0]);
        let dirty = Moments::of(&xs);
        assert!(dirty.std > 10.0 * clean.std);
        assert!((dirty.robust_std - clean.robust_std).abs() < 0.01 * clean.robust_std);
    }
}
