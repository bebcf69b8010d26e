//! Scoring a replayed run against ground truth.
//!
//! - **ATE**: RMSE of the position error `|p̂(tᵢ) − p(tᵢ)|` over the filter's steps `tᵢ` at
//!   which the truth exists, the truth interpolated linearly at `tᵢ` (a replay's steps come at
//!   the odometry rate, so this is a time-uniform average). No alignment: the filter starts at
//!   the true pose, so its frame is the truth's.
//! - **Landmark RMSE**: over the final map's landmarks that have a true position.
//! - **NEES** of the pose: `eᵀ P⁻¹ e` with `e = (Δx, Δy, wrap(Δθ))` and `P` the filter's 3×3
//!   pose covariance, averaged over the samples at which the covariance was read. A consistent
//!   filter averages 3 (the state's dimension); far above 3 it is over-confident.

use std::collections::HashMap;

use nalgebra::{Matrix3, Vector2, Vector3};
use serde::Serialize;

use crate::http::dto::MapResponse;
use crate::slam::{chi2, wrap_angle, Pose2};

/// A true path, time-ordered, interpolated between samples.
#[derive(Debug, Clone, PartialEq)]
pub struct Truth {
    /// Sample times [s], ascending.
    t: Vec<f64>,
    /// Poses at `t`.
    poses: Vec<Pose2>,
}

/// Samples further apart than this are a dropout, not a path to interpolate \[s\].
pub const MAX_TRUTH_GAP: f64 = 0.5;

impl Truth {
    /// From `(t, pose)` samples in any order.
    pub fn new(mut samples: Vec<(f64, Pose2)>) -> Self {
        samples.sort_by(|a, b| a.0.total_cmp(&b.0));
        let (t, poses) = samples.into_iter().unzip();
        Self { t, poses }
    }

    /// First and last sample times, if any.
    pub fn span(&self) -> Option<(f64, f64)> {
        Some((*self.t.first()?, *self.t.last()?))
    }

    /// The samples, for plotting.
    pub fn samples(&self) -> impl Iterator<Item = (f64, Pose2)> + '_ {
        self.t.iter().copied().zip(self.poses.iter().copied())
    }

    /// The pose at `t`, interpolated (heading along the short way round); `None` outside the
    /// samples or inside a dropout.
    pub fn at(&self, t: f64) -> Option<Pose2> {
        let k = self.t.partition_point(|&s| s < t);
        if k < self.t.len() && self.t[k] == t {
            return Some(self.poses[k]);
        }
        if k == 0 || k == self.t.len() {
            return None;
        }
        let (t0, t1) = (self.t[k - 1], self.t[k]);
        if t1 - t0 > MAX_TRUTH_GAP {
            return None;
        }
        let a = (t - t0) / (t1 - t0);
        let (p, q) = (self.poses[k - 1], self.poses[k]);
        Some(Pose2::new(
            p.x + a * (q.x - p.x),
            p.y + a * (q.y - p.y),
            p.theta + a * wrap_angle(q.theta - p.theta),
        ))
    }
}

/// A pose estimate with its covariance, as read after a batch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseSample {
    /// Stamp of the last step applied \[s\].
    pub stamp: f64,
    /// The estimate.
    pub pose: Pose2,
    /// 3×3 over x, y, θ.
    pub covariance: Matrix3<f64>,
}

/// One landmark of the final map against its true position.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LandmarkScore {
    /// Its name.
    pub id: String,
    /// Estimate \[m\].
    pub x: f64,
    /// Estimate \[m\].
    pub y: f64,
    /// True position \[m\].
    pub truth: [f64; 2],
    /// Distance between the two \[m\].
    pub error: f64,
    /// Sightings that went into it.
    pub observations: u64,
}

/// How close a run came to the truth. `None` where the truth does not cover it.
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct Score {
    /// RMSE of the position along the path \[m\].
    pub ate: Option<f64>,
    /// Largest position error along the path \[m\].
    pub ate_max: Option<f64>,
    /// RMSE of the heading along the path \[rad\].
    pub heading_rmse: Option<f64>,
    /// With a smoother: the ATE of the smoothed path (each step as the fixed-lag smoother had
    /// it at the end) \[m\].
    pub smoothed_ate: Option<f64>,
    /// Largest position error along the smoothed path \[m\].
    pub smoothed_ate_max: Option<f64>,
    /// Steps scored (those with truth).
    pub ate_steps: usize,
    /// Time from the first to the last scored step \[s\].
    pub ate_seconds: f64,
    /// RMSE of the landmarks that have a true position \[m\].
    pub landmark_rmse: Option<f64>,
    /// Per landmark.
    pub landmarks: Vec<LandmarkScore>,
    /// True landmarks the map does not hold (never seen, or every sighting rejected).
    pub unmapped: Vec<String>,
    /// Mean NEES of the pose (3 when consistent).
    pub nees_mean: Option<f64>,
    /// Median NEES (less swayed by a few bad moments).
    pub nees_median: Option<f64>,
    /// Share of NEES samples inside the 95 % χ²₃ bound (0.95 when consistent).
    pub nees_within_95: Option<f64>,
    /// NEES samples.
    pub nees_samples: usize,
}

/// The error at one pose sample.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SampleError {
    /// Seconds since the first sample's stamp's run start (as given to [`sample_errors`]).
    pub t: f64,
    /// Position error \[m\].
    pub position: f64,
    /// Heading error, estimate − truth \[rad\].
    pub heading: f64,
    /// The filter's 1σ along its largest position axis \[m\].
    pub position_std: f64,
    /// The filter's heading 1σ \[rad\].
    pub heading_std: f64,
    /// NEES of the pose.
    pub nees: f64,
}

/// Errors at the pose samples the truth covers, time measured from `start`.
pub fn sample_errors(samples: &[PoseSample], truth: &Truth, start: f64) -> Vec<SampleError> {
    let n = nees(samples, truth);
    samples
        .iter()
        .filter_map(|s| {
            let g = truth.at(s.stamp)?;
            let nees = n.iter().find(|x| x.0 == s.stamp)?.1;
            let c = s.covariance;
            let (a, b, d) = (c[(0, 0)], c[(0, 1)], c[(1, 1)]);
            let lmax = 0.5 * (a + d) + (0.25 * (a - d).powi(2) + b * b).sqrt();
            Some(SampleError {
                t: s.stamp - start,
                position: (s.pose.x - g.x).hypot(s.pose.y - g.y),
                heading: wrap_angle(s.pose.theta - g.theta),
                position_std: lmax.max(0.0).sqrt(),
                heading_std: c[(2, 2)].max(0.0).sqrt(),
                nees,
            })
        })
        .collect()
}

/// Per-step position errors where the truth exists: `(stamp, |error|, heading error)`.
pub fn path_errors(path: &[(f64, Pose2)], truth: &Truth) -> Vec<(f64, f64, f64)> {
    path.iter()
        .filter_map(|(t, p)| {
            let g = truth.at(*t)?;
            Some((
                *t,
                (p.x - g.x).hypot(p.y - g.y),
                wrap_angle(p.theta - g.theta),
            ))
        })
        .collect()
}

/// NEES of each pose sample the truth covers: `(stamp, nees)`.
pub fn nees(samples: &[PoseSample], truth: &Truth) -> Vec<(f64, f64)> {
    samples
        .iter()
        .filter_map(|s| {
            let g = truth.at(s.stamp)?;
            let e = Vector3::new(
                s.pose.x - g.x,
                s.pose.y - g.y,
                wrap_angle(s.pose.theta - g.theta),
            );
            let inv = s.covariance.try_inverse()?;
            Some((s.stamp, (e.transpose() * inv * e)[0]))
        })
        .collect()
}

/// The ATE and largest error of a path: `(rmse, max)`, `None` where the truth covers none.
pub fn ate(path: &[(f64, Pose2)], truth: &Truth) -> (Option<f64>, Option<f64>) {
    let errs = path_errors(path, truth);
    (
        rms(errs.iter().map(|e| e.1)),
        errs.iter().map(|e| e.1).reduce(f64::max),
    )
}

fn rms(xs: impl Iterator<Item = f64>) -> Option<f64> {
    let (mut n, mut s) = (0usize, 0.0);
    for x in xs {
        n += 1;
        s += x * x;
    }
    (n > 0).then(|| (s / n as f64).sqrt())
}

/// Scores a run: its per-step path, its pose samples and its final map.
pub fn score(
    path: &[(f64, Pose2)],
    samples: &[PoseSample],
    map: &MapResponse,
    truth: Option<&Truth>,
    landmarks: &HashMap<String, Vector2<f64>>,
) -> Score {
    let mut s = Score::default();
    if let Some(truth) = truth {
        let errs = path_errors(path, truth);
        s.ate = rms(errs.iter().map(|e| e.1));
        s.ate_max = errs.iter().map(|e| e.1).reduce(f64::max);
        s.heading_rmse = rms(errs.iter().map(|e| e.2));
        s.ate_steps = errs.len();
        s.ate_seconds = match (errs.first(), errs.last()) {
            (Some(a), Some(b)) => b.0 - a.0,
            _ => 0.0,
        };
        let mut ns: Vec<f64> = nees(samples, truth).into_iter().map(|x| x.1).collect();
        s.nees_samples = ns.len();
        if !ns.is_empty() {
            let bound = chi2::quantile(0.95, 3);
            s.nees_mean = Some(ns.iter().sum::<f64>() / ns.len() as f64);
            s.nees_within_95 =
                Some(ns.iter().filter(|&&x| x <= bound).count() as f64 / ns.len() as f64);
            ns.sort_by(f64::total_cmp);
            s.nees_median = Some(ns[ns.len() / 2]);
        }
    }
    for l in &map.landmarks {
        if let Some(g) = landmarks.get(l.id.as_str()) {
            s.landmarks.push(LandmarkScore {
                id: l.id.to_string(),
                x: l.x,
                y: l.y,
                truth: [g.x, g.y],
                error: (l.x - g.x).hypot(l.y - g.y),
                observations: l.observations,
            });
        }
    }
    s.landmark_rmse = rms(s.landmarks.iter().map(|l| l.error));
    let mut unmapped: Vec<String> = landmarks
        .keys()
        .filter(|k| !map.landmarks.iter().any(|l| &l.id == *k))
        .cloned()
        .collect();
    unmapped.sort_by_key(|k| k.trim_start_matches('L').parse::<u32>().unwrap_or(u32::MAX));
    s.unmapped = unmapped;
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn truth() -> Truth {
        Truth::new(vec![
            (0.4, Pose2::new(1.0, 0.0, 3.0)),
            (0.0, Pose2::new(0.0, 0.0, 3.0)),
            (0.8, Pose2::new(2.0, 0.0, -3.0)),
            (5.0, Pose2::new(5.0, 0.0, 0.0)),
        ])
    }

    #[test]
    fn truth_interpolates_the_short_way_and_refuses_gaps() {
        let t = truth();
        let p = t.at(0.2).unwrap();
        assert!((p.x - 0.5).abs() < 1e-12);
        // 3.0 → −3.0 goes through π, not through 0: half way is π itself.
        let q = t.at(0.6).unwrap();
        assert!((q.theta.abs() - std::f64::consts::PI).abs() < 1e-9);
        assert!(t.at(3.0).is_none(), "0.8 → 5 s is a dropout");
        assert!(t.at(-0.1).is_none() && t.at(5.1).is_none());
        assert_eq!(t.at(5.0).unwrap().x, 5.0);
    }

    #[test]
    fn nees_of_a_one_sigma_error_is_its_dimension_share() {
        let t = truth();
        let cov = Matrix3::from_diagonal(&Vector3::new(0.04, 0.04, 0.01));
        let s = PoseSample {
            stamp: 0.4,
            pose: Pose2::new(1.2, 0.0, 3.0),
            covariance: cov,
        };
        let n = nees(&[s], &t);
        assert_eq!(n.len(), 1);
        assert!((n[0].1 - 1.0).abs() < 1e-12);
    }

    #[test]
    fn ate_counts_only_steps_with_truth() {
        let t = truth();
        let path = vec![
            (0.0, Pose2::new(0.0, 0.3, 3.0)),
            (0.4, Pose2::new(1.0, -0.4, 3.0)),
            (3.0, Pose2::new(9.0, 9.0, 0.0)),
        ];
        let map = MapResponse {
            seq: None,
            version: 0,
            landmarks: vec![],
            robots: vec![],
        };
        let s = score(&path, &[], &map, Some(&t), &HashMap::new());
        assert_eq!(s.ate_steps, 2);
        assert!((s.ate.unwrap() - (0.125f64).sqrt()).abs() < 1e-12);
        assert!((s.ate_max.unwrap() - 0.4).abs() < 1e-12);
        assert!(s.landmark_rmse.is_none());
    }
}
