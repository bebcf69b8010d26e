//! The joint Gaussian: robot pose followed by every landmark, with the full dense covariance.
//!
//! The covariance is stored column-major with a column stride (`cap`) at least the state size
//! `n`, so that adding a landmark writes its new rows and columns in place (O(n)) instead of
//! copying the whole matrix. Capacity grows in steps of 1/8 of the current size (at least eight
//! landmarks), so the slack is at most ~27 % of `8·n²` bytes and a copy happens once every n/8
//! additions. Nothing else holds a copy of P: every operation works on this one buffer.
//!
//! Only the lower triangle (`i ≥ j`, contiguous down each column) is kept current; the upper
//! triangle is never read. An update then streams half of the matrix instead of all of it,
//! which puts a single-sighting update *below* one full read-write pass over P, and symmetry
//! holds by construction rather than by a separate mirroring pass.

use nalgebra::{DMatrix, DMatrixView};

/// Columns per block of the blocked downdate ([`GaussianState::downdate_product`]).
pub(crate) const DOWNDATE_BLOCK: usize = 64;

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

    /// A state of dimension `mean.len()` from the lower triangle of its covariance, column by
    /// column (`P[0,0], P[1,0], …, P[n-1,0], P[1,1], …`: `n(n+1)/2` values).
    pub fn from_lower(mean: Vec<f64>, lower: &[f64]) -> Self {
        let n = mean.len();
        assert_eq!(
            lower.len(),
            n * (n + 1) / 2,
            "lower triangle of the mean's size"
        );
        let mut cov = vec![0.0; n * n];
        let mut values = lower.iter();
        for j in 0..n {
            for i in j..n {
                cov[j * n + i] = *values.next().expect("length checked");
            }
        }
        Self { mean, cov, cap: n }
    }

    /// The lower triangle of P column by column (what [`GaussianState::from_lower`] reads).
    pub fn lower_triangle(&self) -> Vec<f64> {
        let n = self.dim();
        let mut out = Vec::with_capacity(n * (n + 1) / 2);
        for j in 0..n {
            out.extend_from_slice(&self.cov[j * self.cap + j..j * self.cap + n]);
        }
        out
    }

    /// The state dimension `n`.
    #[inline]
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// The dimension the covariance storage holds before it must grow.
    pub fn capacity(&self) -> usize {
        self.cap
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

    /// Offset of `P[i, j]` in the buffer: the lower-triangle element of the pair.
    #[inline]
    fn at(&self, i: usize, j: usize) -> usize {
        if i >= j {
            j * self.cap + i
        } else {
            i * self.cap + j
        }
    }

    /// `P[i, j]`.
    #[inline]
    pub fn p(&self, i: usize, j: usize) -> f64 {
        self.cov[self.at(i, j)]
    }

    /// Sets `P[i, j]` (and so `P[j, i]`).
    #[inline]
    pub fn set_sym(&mut self, i: usize, j: usize, v: f64) {
        let k = self.at(i, j);
        self.cov[k] = v;
    }

    /// `out += h · P[:, j]` (length `n`): the upper part of the column is read from row `j` of
    /// the lower triangle, the rest contiguously.
    pub fn axpy_col(&self, j: usize, h: f64, out: &mut [f64]) {
        let n = self.dim();
        let cap = self.cap;
        for (i, o) in out[..j].iter_mut().enumerate() {
            *o += h * self.cov[i * cap + j];
        }
        let col = &self.cov[j * cap + j..j * cap + n];
        for (o, p) in out[j..n].iter_mut().zip(col) {
            *o += h * p;
        }
    }

    /// The rows `from..n` of the three columns `first..first + 3` (a robot pose's
    /// cross-covariances with everything after it), writable.
    pub(crate) fn pose_columns_mut(&mut self, first: usize, from: usize) -> [&mut [f64]; 3] {
        let n = self.dim();
        let cap = self.cap;
        let (c0, rest) = self.cov[first * cap..].split_at_mut(cap);
        let (c1, rest) = rest.split_at_mut(cap);
        let c2 = &mut rest[..cap];
        [&mut c0[from..n], &mut c1[from..n], &mut c2[from..n]]
    }

    /// P as a full symmetric matrix (a copy: for export and tests, never on the update path).
    pub fn to_matrix(&self) -> DMatrix<f64> {
        let n = self.dim();
        DMatrix::from_fn(n, n, |i, j| self.p(i, j))
    }

    /// A copy of the block of P over the given state indices, in that order.
    pub fn block(&self, idx: &[usize]) -> DMatrix<f64> {
        DMatrix::from_fn(idx.len(), idx.len(), |r, c| self.p(idx[r], idx[c]))
    }

    /// `P ← P − W Wᵀ` for `W` (`n × k`, column-major slice): the covariance change of an EKF
    /// update, on the lower triangle, in one pass over half of P.
    ///
    /// For `k = 2` (one range-bearing sighting) a hand-written kernel updates four columns per
    /// sweep of `W`, which keeps the loop bound by P's memory traffic alone. Larger `k` (joint
    /// updates) is compute-heavier and goes to blocked `gemm` (matrixmultiply, which picks the
    /// CPU's vector units at run time), again only on and below the diagonal.
    pub fn downdate(&mut self, w: &[f64], k: usize) {
        let n = self.dim();
        assert_eq!(w.len(), n * k);
        if k == 2 {
            self.downdate2(&w[..n], &w[n..]);
        } else {
            self.downdate_gemm(w, k);
        }
    }

    fn downdate2(&mut self, w0: &[f64], w1: &[f64]) {
        let n = self.dim();
        let cap = self.cap;
        let mut j = 0;
        while j + 4 <= n {
            let (a, rest) = self.cov[j * cap..].split_at_mut(cap);
            let (b, rest) = rest.split_at_mut(cap);
            let (c, rest) = rest.split_at_mut(cap);
            let d = &mut rest[..n];
            // The 3×3 corner above row j+3, then four columns in one sweep.
            for (jj, col) in [&mut *a, &mut *b, &mut *c].into_iter().enumerate() {
                let (c0, c1) = (w0[j + jj], w1[j + jj]);
                for i in j + jj..j + 3 {
                    col[i] -= w0[i] * c0 + w1[i] * c1;
                }
            }
            let r = j + 3;
            let (a0, a1) = (w0[j], w1[j]);
            let (b0, b1) = (w0[j + 1], w1[j + 1]);
            let (c0, c1) = (w0[j + 2], w1[j + 2]);
            let (d0, d1) = (w0[j + 3], w1[j + 3]);
            let cols = a[r..n]
                .iter_mut()
                .zip(b[r..n].iter_mut())
                .zip(c[r..n].iter_mut())
                .zip(d[r..n].iter_mut());
            for ((((pa, pb), pc), pd), (x, y)) in cols.zip(w0[r..n].iter().zip(&w1[r..n])) {
                *pa -= x * a0 + y * a1;
                *pb -= x * b0 + y * b1;
                *pc -= x * c0 + y * c1;
                *pd -= x * d0 + y * d1;
            }
            j += 4;
        }
        for jj in j..n {
            let col = &mut self.cov[jj * cap..jj * cap + n];
            let (c0, c1) = (w0[jj], w1[jj]);
            for i in jj..n {
                col[i] -= w0[i] * c0 + w1[i] * c1;
            }
        }
    }

    fn downdate_gemm(&mut self, w: &[f64], k: usize) {
        self.downdate_product(w, w, k);
    }

    /// `P ← P − U Vᵀ` for `U`, `V` (`n × k`, column-major slices) whose product is symmetric
    /// (`U = V M` with `M` symmetric, say), on the lower triangle in one blocked pass. A row of
    /// `U` that is zero leaves its row of P bit for bit as it was.
    pub fn downdate_product(&mut self, u: &[f64], v: &[f64], k: usize) {
        let n = self.dim();
        assert_eq!(u.len(), n * k);
        assert_eq!(v.len(), n * k);
        for j0 in (0..n).step_by(DOWNDATE_BLOCK) {
            self.downdate_block(j0, u, v, k);
        }
    }

    /// One column block of [`GaussianState::downdate_product`]: columns
    /// `j0..j0 + DOWNDATE_BLOCK` (fewer at the end), rows `j0..n`. It reads rows `j0..n` of
    /// `U` and rows `j0..j0 + DOWNDATE_BLOCK` of `V` only, and writes only those columns, so
    /// a caller may sweep the blocks in any order and fill `U`, `V` as it goes.
    pub(crate) fn downdate_block(&mut self, j0: usize, u: &[f64], v: &[f64], k: usize) {
        let j1 = (j0 + DOWNDATE_BLOCK).min(self.dim());
        self.downdate_columns(j0..j1, u, v, k);
    }

    /// [`GaussianState::downdate_block`] over the columns `cols` (rows `cols.start..n`).
    pub(crate) fn downdate_columns(
        &mut self,
        cols: std::ops::Range<usize>,
        u: &[f64],
        v: &[f64],
        k: usize,
    ) {
        let n = self.dim();
        let cap = self.cap;
        let um = DMatrixView::from_slice(u, n, k);
        let wm = DMatrixView::from_slice(v, n, k);
        let (j0, j1) = (cols.start, cols.end);
        let (rows, cols) = (n - j0, j1 - j0);
        let start = j0 * cap + j0;
        let len = (cols - 1) * cap + rows;
        let mut c = nalgebra::DMatrixViewMut::from_slice_with_strides_mut(
            &mut self.cov[start..start + len],
            rows,
            cols,
            1,
            cap,
        );
        // The block's strictly-upper corner is computed too but never read.
        c.gemm(
            -1.0,
            &um.rows(j0, rows),
            &wm.rows(j0, cols).transpose(),
            1.0,
        );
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
            for c in 0..=r {
                self.set_sym(n + r, n + c, own[r * d + c]);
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
        for k in [1, 2, 3, 5, 8, 20] {
            let n = 13 + k * 11;
            let p = random_spd(n, k as u64);
            let w = DMatrix::from_fn(n, k, |i, j| ((i * 7 + j * 3) % 11) as f64 * 0.01);
            let mut s = GaussianState::new(vec![0.0; n], &p);
            s.downdate(w.as_slice(), k);
            let expect = &p - &w * w.transpose();
            let got = s.to_matrix();
            assert!((&got - &expect).abs().max() < 1e-12, "k={k}");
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
        let before = s.to_matrix();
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
