//! Scalar losses with their gradients: mean squared error, Huber, and binary
//! cross-entropy on logits. Each returns the mean loss and writes (not adds)
//! `d<pred>` already divided by the element count.

use crate::buf::{col, col_mut};
use crate::Scalar;
use faer::{MatMut, MatRef};

/// `mean((pred - target)²)`; `dpred = 2 (pred - target) / len`.
///
/// dpred, pred, target: (D, N)
#[track_caller]
pub fn mse_loss<T: Scalar>(
    dpred: Option<MatMut<'_, T>>,
    pred: MatRef<'_, T>,
    target: MatRef<'_, T>,
) -> f64 {
    elementwise_loss(dpred, pred, target, |d| (d * d, 2.0 * d))
}

/// Huber loss with threshold `delta`, averaged.
///
/// dpred, pred, target: (D, N)
#[track_caller]
pub fn huber_loss<T: Scalar>(
    dpred: Option<MatMut<'_, T>>,
    pred: MatRef<'_, T>,
    target: MatRef<'_, T>,
    delta: f64,
) -> f64 {
    elementwise_loss(dpred, pred, target, |d| {
        if d.abs() <= delta {
            (0.5 * d * d, d)
        } else {
            (delta * (d.abs() - 0.5 * delta), delta * d.signum())
        }
    })
}

/// Binary cross-entropy of `σ(logit)` against `target ∈ [0, 1]`, averaged,
/// in the stable form `max(x, 0) - x t + ln(1 + e^{-|x|})`.
///
/// dlogit, logit, target: (D, N)
#[track_caller]
pub fn bce_with_logits_loss<T: Scalar>(
    dlogit: Option<MatMut<'_, T>>,
    logit: MatRef<'_, T>,
    target: MatRef<'_, T>,
) -> f64 {
    assert_eq!(logit.shape(), target.shape(), "loss shapes");
    let len = (logit.nrows() * logit.ncols()).max(1) as f64;
    let mut total = 0.0;
    let mut dlogit = dlogit;
    for j in 0..logit.ncols() {
        let (x, t) = (col(logit, j), col(target, j));
        for i in 0..x.len() {
            let (xi, ti) = (x[i].to_f64(), t[i].to_f64());
            total += xi.max(0.0) - xi * ti + (-xi.abs()).exp().ln_1p();
            if let Some(d) = dlogit.as_mut() {
                let s = 1.0 / (1.0 + (-xi).exp());
                col_mut(d, j)[i] = T::from_f64((s - ti) / len);
            }
        }
    }
    total / len
}

fn elementwise_loss<T: Scalar>(
    mut dpred: Option<MatMut<'_, T>>,
    pred: MatRef<'_, T>,
    target: MatRef<'_, T>,
    f: impl Fn(f64) -> (f64, f64),
) -> f64 {
    assert_eq!(pred.shape(), target.shape(), "loss shapes");
    if let Some(d) = dpred.as_ref() {
        assert_eq!(d.shape(), pred.shape(), "loss gradient shape");
    }
    let len = (pred.nrows() * pred.ncols()).max(1) as f64;
    let mut total = 0.0;
    for j in 0..pred.ncols() {
        let (p, t) = (col(pred, j), col(target, j));
        for i in 0..p.len() {
            let (l, dl) = f(p[i].to_f64() - t[i].to_f64());
            total += l;
            if let Some(d) = dpred.as_mut() {
                col_mut(d, j)[i] = T::from_f64(dl / len);
            }
        }
    }
    total / len
}
