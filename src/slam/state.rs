//! The joint Gaussian: robot pose followed by every landmark, with the full dense covariance.
//!
//! The covariance is stored column-major with a column stride (`cap`) at least the state size
//! `n`, so that adding a landmark writes its new rows and columns in place (O(n)) instead of
//! copying the whole matrix. Capacity grows in steps of 1/8 of the current size (at least eight
//! landmarks), so the slack is at most ~27 % of `8·n²` bytes and a copy happens once every n/8
//! additions. Nothing else holds a copy of P: every operation works on this one buffer.

use nalgebra::{DMatrix, DMatrixView, Dyn};

/// Mean and covariance of the full state.
#[derive(Debug, Clone, PartialEq)]
pub struct GaussianState {
    /// The mean, length `n`.
    mean: Vec<f64>,
    /// Column-major covariance storage, `cap × cap`; only the leading `n × n` block is live.
    cov: Vec<f64>,
    /// Column stride of `cov`.
    cap: usize,
}

impl GaussianState {
    /// A state of dimension `mean.len()` with the given covariance (column-major, `n × n`).
    pub fn new(mean: Vec<f64>, cov: &DMatrix<f64>) -> Self {
        let n = mean.len();
        assert_eq!(cov.shape(), (n, n), "covariance shape must match the mean");
        Self {
            mean,
            cov: cov.as_slice().to_vec(),
            cap: n,
        }
    }

    /// The state dimension `n`.
    #[inline]
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Bytes held by the covariance buffer (for stats and memory checks).
    pub fn covariance_bytes(&self) -> usize {
        self.cov.len() * std::mem::size_of::<f64>()
    }

    /// The mean.
    #[inline]
    pub fn mean(&self) -> &[f64] {
        &self.mean
    }

    /// The mean, writable.
    #[inline]
    pub fn mean_mut(&mut self) -> &mut [f64] {
        &mut self.mean
    }

    /// `P[i, j]`.
    #[inline]
    pub fn p(&self, i: usize, j: usize) -> f64 {
        self.cov[j * self.cap + i]
    }

    /// Sets `P[i, j]` and `P[j, i]`.
    #[inline]
    pub fn set_sym(&mut self, i: usize, j: usize, v: f64) {
        self.cov[j * self.cap + i] = v;
        self.cov[i * self.cap + j] = v;
    }

    /// Column `j` of P (length `n`).
    #[inline]
    pub fn col(&self, j: usize) -> &[f64] {
        let n = self.dim();
        &self.cov[j * self.cap..j * self.cap + n]
    }

    /// Column `j` of P, writable. Callers keep P symmetric.
    #[inline]
    pub fn col_mut(&mut self, j: usize) -> &mut [f64] {
        let n = self.dim();
        &mut self.cov[j * self.cap..j * self.cap + n]
    }

    /// A view of P (no copy).
    pub fn cov(&self) -> DMatrixView<'_, f64, nalgebra::U1, Dyn> {
        let n = self.dim();
        let len = if n == 0 { 0 } else { (n - 1) * self.cap + n };
        DMatrixView::from_slice_with_strides_generic(
            &self.cov[..len],
            Dyn(n),
            Dyn(n),
            nalgebra::U1,
            Dyn(self.cap),
        )
    }

    /// A copy of the block of P over the given state indices, in that order.
    pub fn block(&self, idx: &[usize]) -> DMatrix<f64> {
        DMatrix::from_fn(idx.len(), idx.len(), |r, c| self.p(idx[r], idx[c]))
    }

    /// `P ← P − W Wᵀ` for `W` (`n × k`, column-major slice): the covariance change of an EKF
    /// update, in one pass over P.
    ///
    /// Element (i, j) subtracts `Σ_q W[i,q]·W[j,q]` with the terms grouped and ordered the same
    /// way for (j, i), and floating-point products commute, so a symmetric P stays exactly
    /// symmetric without a separate symmetrisation pass.
    pub fn downdate(&mut self, w: &[f64], k: usize) {
        let n = self.dim();
        assert_eq!(w.len(), n * k);
        for j in 0..n {
            let col = &mut self.cov[j * self.cap..j * self.cap + n];
            let mut q = 0;
            while q + 4 <= k {
                let (w0, w1, w2, w3) = (
                    &w[q * n..(q + 1) * n],
                    &w[(q + 1) * n..(q + 2) * n],
                    &w[(q + 2) * n..(q + 3) * n],
                    &w[(q + 3) * n..(q + 4) * n],
                );
                let (c0, c1, c2, c3) = (w0[j], w1[j], w2[j], w3[j]);
                for i in 0..n {
                    col[i] -= w0[i] * c0 + w1[i] * c1 + w2[i] * c2 + w3[i] * c3;
                }
                q += 4;
            }
            while q + 2 <= k {
                let (w0, w1) = (&w[q * n..(q + 1) * n], &w[(q + 1) * n..(q + 2) * n]);
                let (c0, c1) = (w0[j], w1[j]);
                for i in 0..n {
                    col[i] -= w0[i] * c0 + w1[i] * c1;
                }
                q += 2;
            }
            if q < k {
                let w0 = &w[q * n..(q + 1) * n];
                let c0 = w0[j];
                for i in 0..n {
                    col[i] -= w0[i] * c0;
                }
            }
        }
    }

    /// Appends `d` state components with the given mean, cross-covariance `cross` (`d × n`,
    /// row-major: `cross[r*n + c] = P[n + r, c]`) and own block `own` (`d × d`, row-major).
    pub fn push(&mut self, mean: &[f64], cross: &[f64], own: &[f64]) {
        let n = self.dim();
        let d = mean.len();
        assert_eq!(cross.len(), d * n);
        assert_eq!(own.len(), d * d);
        self.reserve(n + d);
        self.mean.extend_from_slice(mean);
        for r in 0..d {
            for c in 0..n {
                self.set_sym(n + r, c, cross[r * n + c]);
            }
            for c in 0..d {
                self.cov[(n + c) * self.cap + n + r] = own[r * d + c];
            }
        }
    }

    /// Ensures room for a state of dimension `need` without reallocation.
    fn reserve(&mut self, need: usize) {
        if need <= self.cap {
            return;
        }
        let n = self.dim();
        let new_cap = need.max(self.cap + (self.cap / 8).max(16));
        let mut cov = vec![0.0; new_cap * new_cap];
        for j in 0..n {
            cov[j * new_cap..j * new_cap + n]
                .copy_from_slice(&self.cov[j * self.cap..j * self.cap + n]);
        }
        self.cov = cov;
        self.cap = new_cap;
    }

    /// Removes components `start..start + d` from the mean and P, compacting in place.
    pub fn remove(&mut self, start: usize, d: usize) {
        let n = self.dim();
        assert!(start + d <= n);
        let cap = self.cap;
        let keep = |c: usize| if c < start { c } else { c + d };
        for c in 0..n - d {
            let src = keep(c) * cap;
            let dst = c * cap;
            // Rows before the removed block, then rows after it moved up by d. Sources are never
            // behind destinations, so forward copies are safe in place.
            self.cov.copy_within(src..src + start, dst);
            self.cov.copy_within(src + start + d..src + n, dst + start);
        }
        self.mean.drain(start..start + d);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn random_spd(n: usize, seed: u64) -> DMatrix<f64> {
        let mut s = seed;
        let mut next = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64) - 0.5
        };
        let a = DMatrix::from_fn(n, n, |_, _| next());
        &a * a.transpose() + DMatrix::identity(n, n) * 0.1
    }

    #[test]
    fn downdate_matches_dense_product_and_stays_symmetric() {
        for k in [1, 2, 3, 5, 8] {
            let n = 13;
            let p = random_spd(n, k as u64);
            let w = DMatrix::from_fn(n, k, |i, j| ((i * 7 + j * 3) % 11) as f64 * 0.01);
            let mut s = GaussianState::new(vec![0.0; n], &p);
            s.downdate(w.as_slice(), k);
            let expect = &p - &w * w.transpose();
            let got = s.cov().into_owned();
            assert!((&got - &expect).abs().max() < 1e-12);
            assert_eq!(got, got.transpose(), "exactly symmetric for k={k}");
        }
    }

    #[test]
    fn push_grows_in_place_and_remove_compacts() {
        let p = random_spd(5, 3);
        let mut s = GaussianState::new((0..5).map(|i| i as f64).collect(), &p);
        let cross: Vec<f64> = (0..10).map(|i| i as f64 * 0.001).collect();
        s.push(&[10.0, 11.0], &cross, &[2.0, 0.1, 0.1, 3.0]);
        assert_eq!(s.dim(), 7);
        assert_eq!(s.p(5, 2), 0.002);
        assert_eq!(s.p(2, 5), 0.002);
        assert_eq!(s.p(6, 5), 0.1);
        assert_eq!(s.p(6, 6), 3.0);
        let before = s.cov().into_owned();
        s.remove(1, 2);
        assert_eq!(s.mean(), &[0.0, 3.0, 4.0, 10.0, 11.0]);
        let keep = [0, 3, 4, 5, 6];
        for (r, &kr) in keep.iter().enumerate() {
            for (c, &kc) in keep.iter().enumerate() {
                assert_eq!(s.p(r, c), before[(kr, kc)]);
            }
        }
        // Many pushes: capacity grows, values survive.
        for i in 0..40 {
            let n = s.dim();
            s.push(&[i as f64, 0.0], &vec![0.0; 2 * n], &[1.0, 0.0, 0.0, 1.0]);
        }
        assert_eq!(s.p(0, 0), before[(0, 0)]);
        assert_eq!(s.dim(), 85);
        assert!(s.covariance_bytes() <= 8 * 110 * 110);
    }
}
