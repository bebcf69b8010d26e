//! χ² quantiles for the gates.
//!
//! Gates are configured as probabilities (a user thinks "keep 99.99 % of true sightings"), and the
//! filter compares squared Mahalanobis distances against `χ²_k⁻¹(p)`. `k` is 2 for a range-bearing
//! sighting, 3 with a signature state, and `2m` for a joint hypothesis of `m` sightings, so the
//! quantile is needed for any `k`, not only a table's few.

/// `ln Γ(x)` for `x > 0` (Lanczos, g = 7, n = 9; relative error below 1e-15).
fn ln_gamma(x: f64) -> f64 {
    const C: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        let pi = std::f64::consts::PI;
        return (pi / (pi * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let mut a = C[0];
    let t = x + 7.5;
    for (i, c) in C.iter().enumerate().skip(1) {
        a += c / (x + i as f64);
    }
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + a.ln()
}

/// The regularised lower incomplete gamma function `P(a, x)`.
fn gamma_p(a: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    let ln_pre = -x + a * x.ln() - ln_gamma(a);
    if x < a + 1.0 {
        // Series: P = e^{−x} x^a / Γ(a+1) · Σ x^n / ((a+1)…(a+n)).
        let mut sum = 1.0 / a;
        let mut term = sum;
        let mut ap = a;
        for _ in 0..1000 {
            ap += 1.0;
            term *= x / ap;
            sum += term;
            if term.abs() < sum.abs() * 1e-16 {
                break;
            }
        }
        (sum.ln() + ln_pre).exp()
    } else {
        // Continued fraction for Q = 1 − P (modified Lentz).
        let tiny = 1e-300;
        let mut b = x + 1.0 - a;
        let mut c = 1.0 / tiny;
        let mut d = 1.0 / b;
        let mut h = d;
        for i in 1..1000 {
            let an = -(i as f64) * (i as f64 - a);
            b += 2.0;
            d = an * d + b;
            if d.abs() < tiny {
                d = tiny;
            }
            c = b + an / c;
            if c.abs() < tiny {
                c = tiny;
            }
            d = 1.0 / d;
            let delta = d * c;
            h *= delta;
            if (delta - 1.0).abs() < 1e-16 {
                break;
            }
        }
        1.0 - (ln_pre.exp() * h)
    }
}

/// The χ² cumulative distribution with `k` degrees of freedom.
pub fn cdf(x: f64, k: usize) -> f64 {
    gamma_p(k as f64 / 2.0, x / 2.0)
}

/// The χ² quantile `x` with `cdf(x, k) = p`, for `p` in [0, 1); `p ≥ 1` gives +∞ (a gate that
/// lets everything through).
pub fn quantile(p: f64, k: usize) -> f64 {
    if p >= 1.0 {
        return f64::INFINITY;
    }
    if p <= 0.0 || k == 0 {
        return 0.0;
    }
    if k == 2 {
        return -2.0 * (1.0 - p).ln();
    }
    // Bracket, then bisect: the CDF is monotone, and 200 halvings reach full precision.
    let mut lo = 0.0;
    let mut hi = (k as f64).max(1.0);
    while cdf(hi, k) < p {
        hi *= 2.0;
    }
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if cdf(mid, k) < p {
            lo = mid;
        } else {
            hi = mid;
        }
        if hi - lo < 1e-12 * hi {
            break;
        }
    }
    0.5 * (lo + hi)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_published_tables() {
        // Abramowitz & Stegun table 26.8 / any χ² table.
        let cases = [
            (0.95, 1, 3.841_459),
            (0.95, 2, 5.991_465),
            (0.95, 3, 7.814_728),
            (0.99, 4, 13.276_704),
            (0.95, 10, 18.307_038),
            (0.999, 20, 45.314_747),
            (0.05, 5, 1.145_476),
        ];
        for (p, k, x) in cases {
            let q = quantile(p, k);
            assert!((q - x).abs() < 1e-5, "p={p} k={k}: {q} vs {x}");
        }
    }

    #[test]
    fn closed_form_for_two_dof() {
        for x in [0.1, 1.0, 5.0, 20.0] {
            assert!((cdf(x, 2) - (1.0 - (-x / 2.0f64).exp())).abs() < 1e-14);
        }
        assert!((quantile(0.9999, 2) - 18.420_680_743_952_367).abs() < 1e-9);
    }

    #[test]
    fn one_disables_the_gate() {
        assert_eq!(quantile(1.0, 2), f64::INFINITY);
    }
}
