//! SiLU (swish) activation `x σ(x)`, elementwise.
//! No parameters and no cache: backward recomputes from the input.

use crate::buf::{col, col_mut, sigmoid};
use crate::simd::dispatch;
use crate::Scalar;
use faer::{MatMut, MatRef};

/// `out = x σ(x)`.
///
/// out: (D, N), inp: (D, N)
#[track_caller]
pub fn silu_forward<T: Scalar>(out: MatMut<'_, T>, inp: MatRef<'_, T>) {
    assert_eq!(out.shape(), inp.shape());
    dispatch(
        #[inline(always)]
        || silu_forward_body(out, inp),
    )
}

#[inline(always)]
pub(crate) fn silu_forward_body<T: Scalar>(mut out: MatMut<'_, T>, inp: MatRef<'_, T>) {
    for j in 0..inp.ncols() {
        for (o, &x) in col_mut(&mut out, j).iter_mut().zip(col(inp, j)) {
            *o = x * sigmoid(x);
        }
    }
}

/// `dinp += σ(x) (1 + x (1 - σ(x))) ⊙ dout`.
///
/// dinp: (D, N), dout: (D, N), inp: (D, N)
#[track_caller]
pub fn silu_backward<T: Scalar>(dinp: MatMut<'_, T>, dout: MatRef<'_, T>, inp: MatRef<'_, T>) {
    assert_eq!(dinp.shape(), inp.shape());
    assert_eq!(dout.shape(), inp.shape());
    dispatch(
        #[inline(always)]
        || silu_backward_body(dinp, dout, inp),
    )
}

#[inline(always)]
pub(crate) fn silu_backward_body<T: Scalar>(
    mut dinp: MatMut<'_, T>,
    dout: MatRef<'_, T>,
    inp: MatRef<'_, T>,
) {
    for j in 0..inp.ncols() {
        let x = col(inp, j);
        let d = col(dout, j);
        for ((di, &x), &d) in col_mut(&mut dinp, j).iter_mut().zip(x).zip(d) {
            let s = sigmoid(x);
            *di += s * (T::ONE + x * (T::ONE - s)) * d;
        }
    }
}
