//! Central finite-difference gradient checks in f64, for this crate's tests and
//! for downstream crates that compose layers into models. Not used at run time.

use std::fmt::Write as _;

/// Pass criterion `|analytic - numeric| <= abs + rel * max(|analytic|, |numeric|)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tolerance {
    /// Absolute floor.
    pub abs: f64,
    pub rel: f64,
    /// Finite-difference step.
    pub step: f64,
}

impl Default for Tolerance {
    fn default() -> Self {
        Self {
            abs: 1e-6,
            rel: 1e-4,
            step: 1e-5,
        }
    }
}

/// Compares `analytic` with central differences of `loss` with respect to the
/// slice that `select` picks out of `state`, one element at a time.
///
/// Returns the maximum absolute difference, or a message naming the tensor,
/// the first values of both gradients, the worst element and the max difference.
pub fn check_gradient<S>(
    name: &str,
    state: &mut S,
    select: impl Fn(&mut S) -> &mut [f64],
    analytic: &[f64],
    mut loss: impl FnMut(&mut S) -> f64,
    tol: Tolerance,
) -> Result<f64, String> {
    let n = select(state).len();
    assert_eq!(
        n,
        analytic.len(),
        "`{name}`: analytic gradient has the wrong length"
    );
    let mut numeric = vec![0.0; n];
    for (k, num) in numeric.iter_mut().enumerate() {
        let x0 = select(state)[k];
        select(state)[k] = x0 + tol.step;
        let lp = loss(state);
        select(state)[k] = x0 - tol.step;
        let lm = loss(state);
        select(state)[k] = x0;
        *num = (lp - lm) / (2.0 * tol.step);
    }
    let mut max_diff = 0.0f64;
    let mut worst = None;
    for k in 0..n {
        let (a, b) = (analytic[k], numeric[k]);
        let d = (a - b).abs();
        max_diff = max_diff.max(d);
        let ok = d <= tol.abs + tol.rel * a.abs().max(b.abs());
        if !ok && worst.is_none_or(|(_, wd)| d > wd) {
            worst = Some((k, d));
        }
    }
    match worst {
        None => Ok(max_diff),
        Some((k, _)) => {
            let mut msg = format!(
                "gradient of `{name}` ({n} values) disagrees with finite differences: \
                 max |diff| = {max_diff:.3e}, worst at [{k}]: analytic {:.6e} vs numeric {:.6e}\n",
                analytic[k], numeric[k]
            );
            let m = n.min(8);
            let _ = writeln!(msg, "  first analytic: {:?}", &analytic[..m]);
            let _ = writeln!(msg, "  first numeric:  {:?}", &numeric[..m]);
            Err(msg)
        }
    }
}
