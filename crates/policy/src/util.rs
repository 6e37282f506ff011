//! Small column helpers on features × tokens views (nn keeps its own private): column slices,
//! copies, accumulation, gated residuals. Not a tensor library: no broadcasting beyond
//! "one gate column for all tokens".

use checkvla_nn::Scalar;
use faer::prelude::ReborrowMut;
use faer::{MatMut, MatRef};

/// Column `j` of a view with row stride 1.
#[inline]
pub(crate) fn col<T>(m: MatRef<'_, T>, j: usize) -> &[T] {
    m.col(j)
        .try_as_col_major()
        .expect("activation views must have row stride 1")
        .as_slice()
}

/// Mutable column `j` of a view with row stride 1.
#[inline]
pub(crate) fn col_mut<'a, T>(m: &'a mut MatMut<'_, T>, j: usize) -> &'a mut [T] {
    m.rb_mut()
        .col_mut(j)
        .try_as_col_major_mut()
        .expect("activation views must have row stride 1")
        .as_slice_mut()
}

/// `dst = src`.
pub(crate) fn copy<T: Scalar>(mut dst: MatMut<'_, T>, src: MatRef<'_, T>) {
    debug_assert_eq!(dst.shape(), src.shape());
    for j in 0..src.ncols() {
        col_mut(&mut dst, j).copy_from_slice(col(src, j));
    }
}

/// `dst += src`.
pub(crate) fn add_assign<T: Scalar>(mut dst: MatMut<'_, T>, src: MatRef<'_, T>) {
    debug_assert_eq!(dst.shape(), src.shape());
    for j in 0..src.ncols() {
        for (d, s) in col_mut(&mut dst, j).iter_mut().zip(col(src, j)) {
            *d += *s;
        }
    }
}

/// Every element to zero.
pub(crate) fn fill_zero<T: Scalar>(mut dst: MatMut<'_, T>) {
    for j in 0..dst.ncols() {
        col_mut(&mut dst, j).fill(T::ZERO);
    }
}

/// `out = base + g ⊙ branch`, one gate column `g: (C, 1)` for every token.
pub(crate) fn gated_residual<T: Scalar>(
    mut out: MatMut<'_, T>,
    base: MatRef<'_, T>,
    branch: MatRef<'_, T>,
    gate: MatRef<'_, T>,
) {
    let g = col(gate, 0);
    for j in 0..base.ncols() {
        let (b, r) = (col(base, j), col(branch, j));
        let o = col_mut(&mut out, j);
        for i in 0..o.len() {
            o[i] = b[i] + g[i] * r[i];
        }
    }
}

/// Backward of [`gated_residual`]'s branch: `dbranch = dout ⊙ g` (overwritten),
/// `dgate = Σ_tokens dout ⊙ branch` (overwritten).
pub(crate) fn gated_branch_backward<T: Scalar>(
    mut dbranch: MatMut<'_, T>,
    mut dgate: MatMut<'_, T>,
    dout: MatRef<'_, T>,
    branch: MatRef<'_, T>,
    gate: MatRef<'_, T>,
) {
    let g = col(gate, 0);
    let dg = col_mut(&mut dgate, 0);
    dg.fill(T::ZERO);
    for j in 0..dout.ncols() {
        let (d, r) = (col(dout, j), col(branch, j));
        let db = col_mut(&mut dbranch, j);
        for i in 0..d.len() {
            db[i] = d[i] * g[i];
            dg[i] += d[i] * r[i];
        }
    }
}
