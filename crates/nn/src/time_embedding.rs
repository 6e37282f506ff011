//! Sinusoidal embedding of the flow time u ∈ [0, 1] (no parameters): half the
//! features are sin(2π u / P_i), half cos(2π u / P_i), with periods P_i
//! geometric between `min_period` and `max_period`. Usually followed by an MLP.

use crate::buf::{col, col_mut};
use crate::Scalar;
use faer::{MatMut, MatRef};

/// Sinusoidal embedding of a scalar time per column.
#[derive(Clone, Debug)]
pub struct TimeEmbedding {
    /// D: output width (even).
    pub dim: usize,
    pub min_period: f64,
    pub max_period: f64,
}

impl TimeEmbedding {
    /// Periods from 4e-3 to 4.0, which resolve u ∈ [0, 1] from fine to coarse.
    pub fn new(dim: usize) -> Self {
        Self::with_periods(dim, 4e-3, 4.0)
    }

    pub fn with_periods(dim: usize, min_period: f64, max_period: f64) -> Self {
        assert!(
            dim >= 2 && dim % 2 == 0,
            "time embedding width must be even, got {dim}"
        );
        assert!(
            min_period > 0.0 && max_period >= min_period,
            "bad time-embedding periods"
        );
        Self {
            dim,
            min_period,
            max_period,
        }
    }

    /// Angular frequency 2π / P_i of feature pair i.
    fn omega(&self, i: usize) -> f64 {
        let half = self.dim / 2;
        let frac = if half > 1 {
            i as f64 / (half - 1) as f64
        } else {
            0.0
        };
        let period = self.min_period * (self.max_period / self.min_period).powf(frac);
        std::f64::consts::TAU / period
    }

    /// `out[i, j] = sin(ω_i u_j)`, `out[D/2 + i, j] = cos(ω_i u_j)`.
    ///
    /// out: (D, N), u: (N)
    #[track_caller]
    pub fn forward<T: Scalar>(&self, mut out: MatMut<'_, T>, u: &[T]) {
        assert_eq!(
            out.shape(),
            (self.dim, u.len()),
            "time embedding output shape"
        );
        let half = self.dim / 2;
        for (j, &uj) in u.iter().enumerate() {
            let o = col_mut(&mut out, j);
            for i in 0..half {
                let a = T::from_f64(self.omega(i)) * uj;
                o[i] = a.sin();
                o[half + i] = a.cos();
            }
        }
    }

    /// `du[j] += Σ_i dout[i, j] ∂out[i, j]/∂u_j`.
    ///
    /// du: (N), dout: (D, N), u: (N)
    #[track_caller]
    pub fn backward<T: Scalar>(&self, du: &mut [T], dout: MatRef<'_, T>, u: &[T]) {
        assert_eq!(
            dout.shape(),
            (self.dim, u.len()),
            "time embedding dout shape"
        );
        assert_eq!(du.len(), u.len(), "time embedding du length");
        let half = self.dim / 2;
        for (j, &uj) in u.iter().enumerate() {
            let d = col(dout, j);
            let mut acc = T::ZERO;
            for i in 0..half {
                let w = T::from_f64(self.omega(i));
                let a = w * uj;
                acc += d[i] * w * a.cos() - d[half + i] * w * a.sin();
            }
            du[j] += acc;
        }
    }
}
