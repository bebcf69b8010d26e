//! The global update in one sweep over P: `x_B += U θ`, `P_BB −= (U ψ) Uᵀ` and `P_A'B = Φ Uᵀ`
//! with `U = P_BA(0)`, where `A(0)` is the area at entry and `A'` its survivors now.
//!
//! `U` was gathered when the area began (it is constant while the area lasts, and the views
//! readers hold share it: see [`super::view`]), so `U ψ`, `U Φᵀ` and `U θ` are three products
//! of their own (`O(n·n_A²)`), and the sweep is the rank-`n_A(0)` product over P's lower
//! triangle with the cross-covariances written back. Half of the written-back `P_A'B`
//! (`P[q, b]`, `q < b`) sits one entry per column; scattered in a pass of its own, each of
//! them is a cache and TLB miss on a buffer of gigabytes, so each column block's are written
//! right after the block's product, while its columns are in cache. The product never changes
//! the rows and columns of `A(0)` (`U`'s rows there are zero), so the write-back may come in
//! any order. The blocks are [`SWEEP_BLOCK`] columns wide, wider than the dense update's: the
//! product packs the rows of `U` below a block once per block, and at rank ~100 over 20,000
//! rows that packing is a fifth of the sweep's time with 64-column blocks.

use nalgebra::{DMatrix, DVector};

use crate::slam::state::GaussianState;

/// Columns of P per block of the sweep.
const SWEEP_BLOCK: usize = 256;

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

/// Applies the global update to `full` (the state at entry) with `u = U` (`n × n_A(0)`) and
/// returns `(U Φᵀ)`: row `b` is `P[b, A]` now for every passive `b` (`n × n_A`), for the
/// components that joined since. The survivors' rows of `P_AB` are written back; their own
/// block and mean are not (the caller has them from the active state).
pub(super) fn global_update(
    full: &mut GaussianState,
    u: &DMatrix<f64>,
    acc: &Accumulated<'_>,
) -> DMatrix<f64> {
    let n = full.dim();
    let a0 = acc.entry_rows.len();
    debug_assert_eq!(u.shape(), (n, a0));
    debug_assert!(acc.survivors.windows(2).all(|w| w[0].1 < w[1].1));
    let v = u * acc.psi;
    let cross = u * acc.phi.transpose();
    let dx = u * acc.theta;
    for (m, d) in full.mean_mut().iter_mut().zip(dx.iter()) {
        *m += d;
    }
    for j0 in (0..n).step_by(SWEEP_BLOCK) {
        let j1 = (j0 + SWEEP_BLOCK).min(n);
        full.downdate_columns(j0..j1, u.as_slice(), v.as_slice(), a0);
        write_back(full, acc, &cross, j0, j1);
    }
    cross
}

/// `P[q, b] = (U Φᵀ)[b, i]` for passive `b` in `j0..j1` and each survivor `(i, q)`, in memory
/// order: for `q < b` down column `q`, for `q > b` in column `b` at rows `q` (survivors are in
/// increasing `q`).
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
