//! How often the in-ellipse target is missed **by chance**: by a filter whose covariance is
//! exactly right.
//!
//! The landmarks of one map are not scored independently: their errors share the robot's
//! heading and position errors at the time each was mapped, so in one world most of them are
//! inside their ellipses or most are outside together. A filter whose joint covariance `P` is
//! the true one puts each landmark inside its 95 % ellipse with probability 0.95, yet the share
//! inside in *one* map falls under [`super::MIN_IN_ELLIPSE`] with a probability that depends on
//! how correlated the map is. [`ellipse_miss_chance`] draws map errors from `P` itself and
//! counts how often; summed over worlds it is the number of worlds a perfectly consistent
//! filter with these covariances would fail on that target alone.

use nalgebra::{DMatrix, DVector, Matrix2, Vector2};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// Error draws per map.
pub const CHANCE_SAMPLES: usize = 2000;

/// The probability that fewer than `min_inside` of the landmarks of a map whose errors are
/// distributed `N(0, cov)` are inside their own 95 % ellipses. `cov` is the joint `2k × 2k`
/// covariance of `k` landmarks (x, y of each in turn). Estimated from `samples` draws of a
/// generator seeded with `seed`, so a world gives the same figure every time. NaN when there
/// is no landmark or `cov` is not positive definite.
pub fn ellipse_miss_chance(cov: &DMatrix<f64>, min_inside: f64, samples: usize, seed: u64) -> f64 {
    let k = cov.nrows() / 2;
    if k == 0 || cov.nrows() != 2 * k || cov.ncols() != 2 * k || samples == 0 {
        return f64::NAN;
    }
    let Some(chol) = cov.clone().cholesky() else {
        return f64::NAN;
    };
    let l = chol.l();
    let Some(info): Option<Vec<Matrix2<f64>>> = (0..k)
        .map(|i| {
            cov.fixed_view::<2, 2>(2 * i, 2 * i)
                .into_owned()
                .try_inverse()
        })
        .collect()
    else {
        return f64::NAN;
    };
    let gate = crate::slam::chi2::quantile(0.95, 2);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut missed = 0usize;
    for _ in 0..samples {
        let z = DVector::from_fn(2 * k, |_, _| StandardNormal.sample(&mut rng));
        let e = &l * z;
        let inside = (0..k)
            .filter(|&i| {
                let v = Vector2::new(e[2 * i], e[2 * i + 1]);
                v.dot(&(info[i] * v)) <= gate
            })
            .count();
        if (inside as f64) < min_inside * k as f64 {
            missed += 1;
        }
    }
    missed as f64 / samples as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `P(X < m)` for `X ~ Binomial(k, p)`, summed exactly.
    fn binomial_below(k: usize, p: f64, m: usize) -> f64 {
        let mut total = 0.0;
        for x in 0..m {
            let mut c = 1.0;
            for i in 0..x {
                c *= (k - i) as f64 / (i + 1) as f64;
            }
            total += c * p.powi(x as i32) * (1.0 - p).powi((k - x) as i32);
        }
        total
    }

    #[test]
    fn independent_landmarks_miss_as_often_as_the_binomial_says() {
        // Ten landmarks, errors independent: the count inside is Binomial(10, 0.95), and under
        // 85 % means at most 8 inside.
        let k = 10;
        let mut cov = DMatrix::zeros(2 * k, 2 * k);
        for i in 0..k {
            // Different shapes per landmark: each is judged under its own ellipse.
            let s = 0.05 * (i + 1) as f64;
            cov[(2 * i, 2 * i)] = s * s;
            cov[(2 * i + 1, 2 * i + 1)] = 0.25 * s * s;
            cov[(2 * i, 2 * i + 1)] = 0.3 * s * s * 0.5;
            cov[(2 * i + 1, 2 * i)] = 0.3 * s * s * 0.5;
        }
        let want = binomial_below(k, 0.95, 9);
        let got = ellipse_miss_chance(&cov, 0.85, 40_000, 1);
        // want ≈ 0.086; 40 000 draws give a standard error of 0.0014.
        assert!((got - want).abs() < 0.006, "got {got}, binomial {want}");
        // Forty independent landmarks almost never miss it.
        let k = 40;
        let cov = DMatrix::identity(2 * k, 2 * k);
        let want = binomial_below(k, 0.95, 34);
        assert!(want < 0.02);
        let got = ellipse_miss_chance(&cov, 0.85, 20_000, 2);
        assert!((got - want).abs() < 0.005, "got {got}, binomial {want}");
    }

    #[test]
    fn a_map_moving_as_one_misses_whenever_its_common_error_is_outside() {
        // Every landmark carries the same error (a shared offset, plus 1e-6 of its own so the
        // matrix is definite): all are inside or all are outside, so the map misses with the
        // probability that one 2-D Gaussian falls outside its 95 % ellipse.
        let k = 20;
        let mut cov =
            DMatrix::from_fn(2 * k, 2 * k, |i, j| if i % 2 == j % 2 { 0.04 } else { 0.0 });
        for i in 0..2 * k {
            cov[(i, i)] += 1e-6;
        }
        let got = ellipse_miss_chance(&cov, 0.85, 40_000, 3);
        assert!((got - 0.05).abs() < 0.005, "got {got}");
    }

    #[test]
    fn degenerate_input_is_nan_not_a_panic() {
        assert!(ellipse_miss_chance(&DMatrix::zeros(0, 0), 0.85, 10, 1).is_nan());
        assert!(ellipse_miss_chance(&DMatrix::zeros(4, 4), 0.85, 10, 1).is_nan());
        assert!(ellipse_miss_chance(&DMatrix::identity(3, 3), 0.85, 10, 1).is_nan());
        let same = ellipse_miss_chance(&DMatrix::identity(8, 8), 0.85, 500, 9);
        assert_eq!(
            same,
            ellipse_miss_chance(&DMatrix::identity(8, 8), 0.85, 500, 9)
        );
    }
}
