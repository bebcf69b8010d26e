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
//!
//! **TUM files.** [`tum`]: the replayed path and the truth at its stamps, for `evo` and the
//! other tools that read TUM trajectories.

mod analysis;
mod calibration;
mod settings;
pub mod tum;

pub use analysis::*;
pub use calibration::*;
pub use settings::*;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use nalgebra::Vector2;
use serde::Serialize;

use super::rows::{self, ms, RowError};
use super::score::Truth;
use super::steps;
use crate::http::dto::{ObservationDto, StepDto};
use crate::slam::{Control, Pose2};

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
    /// \[s\], Unix time.
    pub t: f64,
    /// Forward velocity [m/s].
    pub v: f64,
    /// Angular velocity [rad/s].
    pub w: f64,
}

/// One camera sighting as recorded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SightingRow {
    /// \[s\], Unix time.
    pub t: f64,
    /// The barcode read (not the subject, whatever the file's header says).
    pub barcode: i64,
    /// \[m\].
    pub range: f64,
    /// \[rad\], counter-clockwise from the robot's heading.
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
    /// Time of the initial pose \[s\]: the first odometry row.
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

    /// The same robot with every odometry turn rate multiplied by `k` (a stress test: an
    /// odometry that over- or under-turns systematically); `k = 1` changes nothing.
    pub fn with_turn_scale(mut self, k: f64) -> Self {
        if k != 1.0 {
            for row in &mut self.odometry {
                row.w *= k;
            }
        }
        self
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
                            robot: None,
                        },
                    ));
                }
                None if self.barcodes.contains_key(&s.barcode) => tally.robot += 1,
                None => tally.unknown_barcode += 1,
            }
        }
        let odo: Vec<(i64, (f64, f64))> = self
            .odometry
            .iter()
            .map(|o| (ms(o.t), (o.v, o.w)))
            .take_while(|(t, _)| *t <= end)
            .collect();
        let steps = steps::merge(t0, (0.0, 0.0), &odo, steps::group(seen), |(v, w), dt| {
            Control::Velocity { v, w, dt }
        });
        Steps {
            start: t0 as f64 / 1000.0,
            steps,
            tally,
        }
    }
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
    fn a_turn_scale_multiplies_every_turn_rate_and_nothing_else() {
        let (_dir, d) = tiny();
        let scaled = d.clone().with_turn_scale(1.5);
        assert_eq!(scaled.odometry.len(), d.odometry.len());
        assert!(d.odometry.iter().any(|r| r.w != 0.0));
        for (a, b) in d.odometry.iter().zip(&scaled.odometry) {
            assert_eq!((b.t, b.v, b.w), (a.t, a.v, a.w * 1.5));
        }
        assert_eq!(scaled.sightings, d.sightings);
        assert_eq!(d.clone().with_turn_scale(1.0).odometry, d.odometry);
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
