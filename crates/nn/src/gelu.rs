//! GELU activation, tanh approximation (as in GPT-2), elementwise.
//! No parameters and no cache: backward recomputes from the input.

use crate::buf::{col, col_mut};
use crate::simd::dispatch;
use crate::Scalar;
use faer::{MatMut, MatRef};

const SQRT_2_OVER_PI: f64 = 0.797_884_560_802_865_4;
const COEF: f64 = 0.044_715;

/// `out = 0.5 x (1 + tanh(√(2/π) (x + 0.044715 x³)))`.
///
/// out: (D, N), inp: (D, N)
#[track_caller]
pub fn gelu_forward<T: Scalar>(out: MatMut<'_, T>, inp: MatRef<'_, T>) {
    assert_eq!(out.shape(), inp.shape());
    dispatch(
        #[inline(always)]
        || gelu_forward_body(out, inp),
    )
}

#[inline(always)]
pub(crate) fn gelu_forward_body<T: Scalar>(mut out: MatMut<'_, T>, inp: MatRef<'_, T>) {
    let s = T::from_f64(SQRT_2_OVER_PI);
    let c = T::from_f64(COEF);
    let half = T::from_f64(0.5);
    for j in 0..inp.ncols() {
        for (o, &x) in col_mut(&mut out, j).iter_mut().zip(col(inp, j)) {
            let t = (s * (x + c * x * x * x)).tanh();
            *o = half * x * (T::ONE + t);
        }
    }
}

/// `dinp += gelu'(inp) ⊙ dout`.
///
/// dinp: (D, N), dout: (D, N), inp: (D, N)
#[track_caller]
pub fn gelu_backward<T: Scalar>(dinp: MatMut<'_, T>, dout: MatRef<'_, T>, inp: MatRef<'_, T>) {
    assert_eq!(dinp.shape(), inp.shape());
    assert_eq!(dout.shape(), inp.shape());
    dispatch(
        #[inline(always)]
        || gelu_backward_body(dinp, dout, inp),
    )
}

#[inline(always)]
pub(crate) fn gelu_backward_body<T: Scalar>(
    mut dinp: MatMut<'_, T>,
    dout: MatRef<'_, T>,
    inp: MatRef<'_, T>,
) {
    let s = T::from_f64(SQRT_2_OVER_PI);
    let c = T::from_f64(COEF);
    let c3 = T::from_f64(3.0 * COEF);
    let half = T::from_f64(0.5);
    for j in 0..inp.ncols() {
        let x = col(inp, j);
        let d = col(dout, j);
        for ((di, &x), &d) in col_mut(&mut dinp, j).iter_mut().zip(x).zip(d) {
            let t = (s * (x + c * x * x * x)).tanh();
            let sech2 = T::ONE - t * t;
            let grad = half * (T::ONE + t) + half * x * sech2 * s * (T::ONE + c3 * x * x);
            *di += grad * d;
        }
    }
}
