//! The residual analysis the default settings were measured with: odometry error over
//! windows against the truth, sensor residuals by range band, and their serial correlation.

use std::collections::BTreeMap;

use serde::Serialize;

use crate::replay::score::Truth;
use crate::slam::{wrap_angle, Control, MotionModel, SensorModel};

use super::*;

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
    /// Window length Δ \[s\].
    pub seconds: f64,
    /// Forward error in the window's starting frame \[m\].
    pub forward: Moments,
    /// Lateral error \[m\].
    pub lateral: Moments,
    /// Heading error \[rad\].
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
    /// Range residual (measured − predicted) \[m\], all sightings.
    pub range: Moments,
    /// Bearing residual \[rad\], all sightings.
    pub bearing: Moments,
    /// Sightings beyond 5 robust σ in range or bearing.
    pub gross: usize,
    /// Range residual without them \[m\].
    pub range_core: Moments,
    /// Bearing residual without them \[rad\].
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
    /// Forward intercept \[m²\].
    pub forward_intercept: f64,
    /// Heading intercept \[rad²\].
    pub heading_intercept: f64,
}

/// Core (gross outliers removed) residuals of the sightings in one range band.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RangeBand {
    /// Lower edge \[m\].
    pub from: f64,
    /// Upper edge \[m\].
    pub to: f64,
    /// Mean true range of its sightings \[m\].
    pub true_range: f64,
    /// Range residual \[m\].
    pub range: Moments,
    /// Bearing residual \[rad\].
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

/// Edges of the range bands \[m\].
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

/// Window lengths of the odometry analysis \[s\].
pub const WINDOWS: [f64; 5] = [0.25, 0.5, 1.0, 2.0, 4.0];

/// The odometry error of `robots` (pooled) over each of the [`WINDOWS`], and the noise
/// densities fitted to how its variance grows with the window.
fn odometry_windows(robots: &[Dataset]) -> (Vec<OdometryWindow>, DensityFit) {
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
    (odometry, density)
}

/// Measures odometry and sensor residuals of `robots` (pooled) against their ground truth.
/// Robots without ground truth or landmark positions contribute nothing.
pub fn analyze(robots: &[Dataset]) -> Analysis {
    let (odometry, density) = odometry_windows(robots);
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
    /// Upper edge of the lag band \[s\] (the lower is the previous band's).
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
    /// The horizon `H` \[s\].
    pub pass_seconds: f64,
    /// `τ` of the range residuals.
    pub range_iat: f64,
    /// `τ` of the bearing residuals.
    pub bearing_iat: f64,
}

/// A gap between sightings of one landmark that ends a pass \[s\].
pub const PASS_GAP: f64 = 1.0;

/// Upper edges of the lag bands \[s\].
pub const LAGS: [f64; 7] = [0.3, 0.6, 1.0, 2.0, 4.0, 8.0, 20.0];

/// The noise a session should assume, from the measurements: the fitted odometry densities
/// and the sensor's white σ scaled for serial correlation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Suggested {
    /// `pose_noise` x and y [m²/s] (the forward density, applied in every direction).
    pub position_density: f64,
    /// `pose_noise` θ [rad²/s].
    pub heading_density: f64,
    /// σr \[m\].
    pub range_std: f64,
    /// σφ \[rad\].
    pub bearing_std: f64,
    /// The range-dependent alternative to `range_std`.
    pub range_model: RangeModel,
}

/// Range noise growing with range, `σr(r) = range_std + range_std_per_m · r`: a line through
/// the range bands' white σ at their mean true range, scaled by `√τ` of the residuals
/// standardised by that line.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RangeModel {
    /// Intercept of the white σ line \[m\].
    pub white_std: f64,
    /// Slope of the white σ line [m/m].
    pub white_std_per_m: f64,
    /// `τ` of the standardised range residuals.
    pub range_iat: f64,
    /// Session `sensor.range_std` \[m\].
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
    // Ordered, so the sums below run in one order and the analysis repeats bit for bit.
    let mut runs: BTreeMap<(u32, &str), Vec<&Residual>> = BTreeMap::new();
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
