//! The estimate against GPS: gross faults, errors at each fix, the antenna lever-arm fit.

use nalgebra::{Matrix4, Vector2, Vector4};
use serde::Serialize;

use super::*;
use crate::replay::score::Truth;

/// GPS gross-fault detection.
pub mod gps {
    use super::GpsFix;

    /// Faster than the car can go [m/s]: the encoder never reads above 6.7 m/s.
    pub const SPEED_LIMIT: f64 = 10.0;
    /// Allowance for the fixes' own scatter \[m\]: fix-to-fix jitter is a few decimetres, and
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
    /// Its distance from the estimated laser position \[m\], when the path covers it.
    pub error: Option<f64>,
}

/// The estimate against GPS. `None` where nothing could be compared.
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct GpsScore {
    /// Fixes the path covers.
    pub fixes: usize,
    /// Of those, gross faults.
    pub faults: usize,
    /// RMSE of the laser position over every fix \[m\] (the reference protocol).
    pub rmse_all: Option<f64>,
    /// RMSE of the laser position over the good fixes \[m\].
    pub rmse: Option<f64>,
    /// Median error over the good fixes \[m\].
    pub median: Option<f64>,
    /// 95th percentile of the error over the good fixes \[m\].
    pub p95: Option<f64>,
    /// Largest error at a good fix \[m\].
    pub max: Option<f64>,
    /// RMSE of the rear-axle centre over the good fixes \[m\] (if the antenna were there).
    pub rear_axle_rmse: Option<f64>,
    /// Laser position against the last fix the path covers \[m\].
    pub final_error: Option<f64>,
    /// Time of that fix \[s\].
    pub final_t: Option<f64>,
    /// The faults.
    pub fault_list: Vec<GpsFault>,
}

/// The lever arm of the GPS antenna as the data sees it: `(a, b)` in the car frame and a
/// translation `(tx, ty)` (the start's own error) fitted by least squares to the good fixes,
/// `p + R(θ)·(a, b) + (tx, ty) ≈ gps`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct AntennaFit {
    /// Ahead of the rear-axle centre \[m\] (the laser: 3.78).
    pub a: f64,
    /// Left of it \[m\] (the laser: 0.50).
    pub b: f64,
    /// \[m\].
    pub tx: f64,
    /// \[m\].
    pub ty: f64,
    /// RMSE after the fit \[m\].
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
