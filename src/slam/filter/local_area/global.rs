//! The global update in one sweep over P: `x_B += U θ`, `P_BB −= (U ψ) Uᵀ` and `P_A'B = Φ Uᵀ`
//! with `U = P_BA(0)`, where `A(0)` is the area at entry and `A'` its survivors now.
//!
//! Half of `U`'s entries (`P[i, q]`, `i < q`) sit one per column of the lower triangle, and
//! half of the written-back `P_A'B` likewise; gathered or scattered in a pass of their own,
//! each of them is a cache and TLB miss on a buffer of gigabytes. So the sweep visits P's
//! column blocks from the last to the first and, per block, gathers the block's rows of `U`
//! (from the block's own columns, and from the entry columns at those rows), forms their rows
//! of `U ψ`, `U Φᵀ` and `U θ`, runs the block of the rank-`n_A(0)` product, and writes the
//! block's cross-covariances back, while the block's columns are in cache. Going backwards is
//! what makes one sweep enough: block `[j0, j1)` of the product reads rows `j0..n` of `U`,
//! gathered already, and `U` itself is never changed by the product (its entry rows are
//! zero, so columns and rows of `A(0)` are left bit for bit as they were).

use nalgebra::{DMatrix, DVector};

use crate::slam::state::{GaussianState, DOWNDATE_BLOCK};

/// What the sweep needs of the area: its entry rows, and the accumulated terms.
pub(super) struct Accumulated<'a> {
    /// Full indices of `A(0)`, increasing.
    pub(super) entry_rows: &'a [usize],
    /// `is_entry[q]`: `q` is in `A(0)`.
    pub(super) is_entry: &'a [bool],
    /// `(i, q)`: active component `i` was full component `q` at entry.
    pub(super) survivors: &'a [(usize, usize)],
    pub(super) phi: &'a DMatrix<f64>,
    pub(super) psi: &'a DMatrix<f64>,
    pub(super) theta: &'a DVector<f64>,
}

/// Applies the global update to `full` (the state at entry) and returns `(U Φᵀ)`: row `b`
/// is `P[b, A]` now for every passive `b` (`n × n_A`), for the components that joined since.
/// The survivors' rows of `P_AB` are written back; their own block and mean are not (the
/// caller has them from the active state).
pub(super) fn global_update(full: &mut GaussianState, acc: &Accumulated<'_>) -> DMatrix<f64> {
    let n = full.dim();
    let a0 = acc.entry_rows.len();
    debug_assert!(acc.survivors.windows(2).all(|w| w[0].1 < w[1].1));
    let a = acc.phi.nrows();
    let mut u = DMatrix::<f64>::zeros(n, a0);
    let mut v = DMatrix::<f64>::zeros(n, a0);
    let mut cross = DMatrix::<f64>::zeros(n, a);
    let phi_t = acc.phi.transpose();
    let blocks: Vec<usize> = (0..n).step_by(DOWNDATE_BLOCK).collect();
    for &j0 in blocks.iter().rev() {
        let j1 = (j0 + DOWNDATE_BLOCK).min(n);
        let len = j1 - j0;
        gather_rows(full, acc, &mut u, j0, j1);
        let ub = u.rows(j0, len);
        v.rows_mut(j0, len).gemm(1.0, &ub, acc.psi, 0.0);
        cross.rows_mut(j0, len).gemm(1.0, &ub, &phi_t, 0.0);
        let dx = ub * acc.theta;
        for (m, d) in full.mean_mut()[j0..j1].iter_mut().zip(dx.iter()) {
            *m += d;
        }
        full.downdate_block(j0, u.as_slice(), v.as_slice(), a0);
        write_back(full, acc, &cross, j0, j1);
    }
    cross
}

/// Rows `j0..j1` of `U`: `P[i, q]` for passive `i` and `q` in `A(0)`, in memory order. For
/// `q < i` the entries run down column `q` (contiguous in `i`); for `q > i` they sit in
/// column `i` at rows `q`, read column by column in increasing `q`, so that each column's
/// pages are walked once.
fn gather_rows(
    full: &GaussianState,
    acc: &Accumulated<'_>,
    u: &mut DMatrix<f64>,
    j0: usize,
    j1: usize,
) {
    for (c, &q) in acc.entry_rows.iter().enumerate() {
        for i in (j0.max(q + 1)..j1).filter(|&i| !acc.is_entry[i]) {
            u[(i, c)] = full.p(i, q);
        }
    }
    for i in (j0..j1).filter(|&i| !acc.is_entry[i]) {
        let first = acc.entry_rows.partition_point(|&q| q <= i);
        for (c, &q) in acc.entry_rows.iter().enumerate().skip(first) {
            u[(i, c)] = full.p(i, q);
        }
    }
}

/// `P[q, b] = (U Φᵀ)[b, i]` for passive `b` in `j0..j1` and each survivor `(i, q)`, in memory
/// order as [`gather_rows`] reads (survivors are in increasing `q`).
fn write_back(
    full: &mut GaussianState,
    acc: &Accumulated<'_>,
    cross: &DMatrix<f64>,
    j0: usize,
    j1: usize,
) {
    for &(i, q) in acc.survivors {
        for b in (j0.max(q + 1)..j1).filter(|&b| !acc.is_entry[b]) {
            full.set_sym(q, b, cross[(b, i)]);
        }
    }
    for b in (j0..j1).filter(|&b| !acc.is_entry[b]) {
        let first = acc.survivors.partition_point(|&(_, q)| q <= b);
        for &(i, q) in &acc.survivors[first..] {
            full.set_sym(q, b, cross[(b, i)]);
        }
    }
}
