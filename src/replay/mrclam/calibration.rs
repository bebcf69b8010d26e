//! Systematic odometry error: how the odometry's integrated turn and distance compare with the
//! truth's, per robot, over back-to-back windows. A white-noise model says the ratio is 1 and
//! the excess averages out; a slope away from 1, the same sign window after window, is an error
//! a filter can estimate (an angular and a linear scale, and an angular bias) instead of
//! treating it as noise.

use serde::Serialize;

use crate::replay::score::Truth;
use crate::slam::wrap_angle;

use super::Dataset;

/// Window lengths of the calibration fit \[s\].
pub const CALIBRATION_WINDOWS: [f64; 3] = [5.0, 10.0, 30.0];

/// One robot's odometry against the truth over windows of one length.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CalibrationFit {
    /// The robot.
    pub robot: u32,
    /// Window length \[s\].
    pub seconds: f64,
    /// Windows with truth at both ends.
    pub windows: usize,
    /// Least-squares slope through the origin of the odometry's turn `Σ ω·dt` on the true
    /// heading change: the angular scale the odometry has (over 1: it over-turns).
    pub angular_slope: f64,
    /// The same fitted with a bias: `turn_odo = k·turn_true + b·Δ`, this `k`.
    pub angular_slope_with_bias: f64,
    /// That fit's `b` \[rad/s\]: turning the odometry reports while the robot does not.
    pub angular_bias: f64,
    /// Least-squares slope through the origin of the odometry's distance `Σ v·dt` on the true
    /// distance along the heading.
    pub linear_slope: f64,
    /// Largest |turn_odo − turn_true| over the windows that start in the first minute \[rad\].
    pub first_minute_excess: f64,
    /// Root mean square of `turn_odo − turn_true` \[rad\], and the same after the fitted scale
    /// and bias are taken out: how much of the heading error a calibration explains.
    pub turn_error_rms: f64,
    /// See [`CalibrationFit::turn_error_rms`].
    pub turn_error_rms_calibrated: f64,
}

/// Per window: (odometry turn, true turn, odometry distance, true distance, start time, Δ).
type Window = [f64; 6];

fn windows(d: &Dataset, truth: &Truth, window: f64) -> Vec<Window> {
    let odo = &d.odometry;
    let mut out = Vec::new();
    let mut k = 0;
    while k + 1 < odo.len() {
        let t0 = odo[k].t;
        let Some(mut prev) = truth.at(t0) else {
            k += 1;
            continue;
        };
        let mut w = [0.0, 0.0, 0.0, 0.0, t0, 0.0];
        let mut j = k;
        let mut complete = true;
        while j + 1 < odo.len() && odo[j + 1].t <= t0 + window {
            let dt = odo[j + 1].t - odo[j].t;
            let Some(next) = truth.at(odo[j + 1].t) else {
                complete = false;
                break;
            };
            w[0] += odo[j].w * dt;
            w[1] += wrap_angle(next.theta - prev.theta);
            w[2] += odo[j].v * dt;
            let (s, c) = prev.theta.sin_cos();
            w[3] += c * (next.x - prev.x) + s * (next.y - prev.y);
            w[5] += dt;
            prev = next;
            j += 1;
        }
        if complete && j > k {
            out.push(w);
        }
        k = j.max(k + 1);
    }
    out
}

/// The fit of robot `d` over windows of `window` seconds; `None` without truth or windows.
pub fn calibration_fit(d: &Dataset, window: f64) -> Option<CalibrationFit> {
    let truth = d.truth.as_ref()?;
    let ws = windows(d, truth, window);
    if ws.len() < 3 {
        return None;
    }
    let through_origin = |a: usize, b: usize| {
        let sab: f64 = ws.iter().map(|w| w[a] * w[b]).sum();
        let sbb: f64 = ws.iter().map(|w| w[b] * w[b]).sum();
        sab / sbb
    };
    // turn_odo = k·turn_true + b·Δ: normal equations of the two regressors.
    let (mut s11, mut s12, mut s22, mut s1y, mut s2y) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for w in &ws {
        let (x1, x2, y) = (w[1], w[5], w[0]);
        s11 += x1 * x1;
        s12 += x1 * x2;
        s22 += x2 * x2;
        s1y += x1 * y;
        s2y += x2 * y;
    }
    let det = s11 * s22 - s12 * s12;
    let k = (s1y * s22 - s2y * s12) / det;
    let b = (s11 * s2y - s12 * s1y) / det;
    let rms = |f: &dyn Fn(&Window) -> f64| {
        (ws.iter().map(|w| f(w).powi(2)).sum::<f64>() / ws.len() as f64).sqrt()
    };
    let first = ws[0][4];
    Some(CalibrationFit {
        robot: d.robot,
        seconds: window,
        windows: ws.len(),
        angular_slope: through_origin(0, 1),
        angular_slope_with_bias: k,
        angular_bias: b,
        linear_slope: through_origin(2, 3),
        first_minute_excess: ws
            .iter()
            .filter(|w| w[4] < first + 60.0)
            .map(|w| (w[0] - w[1]).abs())
            .fold(0.0, f64::max),
        turn_error_rms: rms(&|w| w[0] - w[1]),
        turn_error_rms_calibrated: rms(&|w| (w[0] - b * w[5]) / k - w[1]),
    })
}
