//! Layer normalisation over the feature axis of each token column, with an
//! optional affine (gain, bias). The affine-free form is what AdaLN modulates;
//! the per-token statistics are cached for backward in an [`LnCache`].

use crate::buf::{col, col_mut, Buf};
use crate::{Grads, Init, ParamId, ParamStore, Params, Scalar};
use faer::{MatMut, MatRef};

/// Default epsilon added to the variance.
pub const LN_EPS: f64 = 1e-5;

/// `out = (x - mean) / sqrt(var + eps) * gamma + beta`, per token column.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    pub dim: usize,
    pub gamma: Option<ParamId>, // (dim)
    pub beta: Option<ParamId>,  // (dim)
    pub eps: f64,
}

/// Per-token statistics saved by forward for backward.
#[derive(Clone, Debug)]
pub struct LnCache<T> {
    pub mean: Buf<T>, // (N)
    pub rstd: Buf<T>, // (N)
}

impl<T: Scalar> LnCache<T> {
    /// Allocates statistics for up to `max_tokens` columns.
    pub fn new(max_tokens: usize) -> Self {
        Self {
            mean: Buf::new(max_tokens),
            rstd: Buf::new(max_tokens),
        }
    }
}

impl LayerNorm {
    /// Affine LayerNorm: registers `{name}.weight` (ones) and `{name}.bias`
    /// (zeros), both excluded from weight decay.
    pub fn new<T: Scalar>(store: &mut ParamStore<T>, name: &str, dim: usize) -> Self {
        let gamma = store.add(&format!("{name}.weight"), &[dim], Init::Ones, false);
        let beta = store.add(&format!("{name}.bias"), &[dim], Init::Zeros, false);
        Self {
            dim,
            gamma: Some(gamma),
            beta: Some(beta),
            eps: LN_EPS,
        }
    }

    /// LayerNorm without parameters (`out = x̂`).
    pub fn affine_free(dim: usize) -> Self {
        Self {
            dim,
            gamma: None,
            beta: None,
            eps: LN_EPS,
        }
    }

    /// out: (C, N), inp: (C, N); writes `cache.mean`, `cache.rstd`: (N)
    #[track_caller]
    pub fn forward<T: Scalar>(
        &self,
        p: &Params<'_, T>,
        cache: &mut LnCache<T>,
        mut out: MatMut<'_, T>,
        inp: MatRef<'_, T>,
    ) {
        assert_eq!(inp.nrows(), self.dim, "layernorm input rows");
        assert_eq!(out.shape(), inp.shape(), "layernorm output shape");
        let n = inp.ncols();
        layernorm_stats(cache, inp, self.eps);
        let gamma = self.gamma.map(|g| p.slice(g));
        let beta = self.beta.map(|b| p.slice(b));
        let mean = cache.mean.slice(n);
        let rstd = cache.rstd.slice(n);
        for j in 0..n {
            let x = col(inp, j);
            let o = col_mut(&mut out, j);
            let (m, r) = (mean[j], rstd[j]);
            for i in 0..self.dim {
                let mut y = (x[i] - m) * r;
                if let Some(g) = gamma {
                    y *= g[i];
                }
                if let Some(b) = beta {
                    y += b[i];
                }
                o[i] = y;
            }
        }
    }

    /// Accumulates `dinp`, `dgamma`, `dbeta`.
    ///
    /// dinp: (C, N), dout: (C, N), inp: (C, N), cache from the matching forward
    #[track_caller]
    pub fn backward<T: Scalar>(
        &self,
        p: &Params<'_, T>,
        g: &mut Grads<'_, T>,
        cache: &LnCache<T>,
        mut dinp: MatMut<'_, T>,
        dout: MatRef<'_, T>,
        inp: MatRef<'_, T>,
    ) {
        assert_eq!(inp.nrows(), self.dim, "layernorm input rows");
        assert_eq!(dout.shape(), inp.shape(), "layernorm dout shape");
        assert_eq!(dinp.shape(), inp.shape(), "layernorm dinp shape");
        let n = inp.ncols();
        let c = self.dim;
        let mean = cache.mean.slice(n);
        let rstd = cache.rstd.slice(n);
        let gamma = self.gamma.map(|id| p.slice(id));
        if let Some(id) = self.gamma {
            let dgamma = g.slice_mut(id);
            for j in 0..n {
                let (x, d) = (col(inp, j), col(dout, j));
                for i in 0..c {
                    dgamma[i] += d[i] * (x[i] - mean[j]) * rstd[j];
                }
            }
        }
        if let Some(id) = self.beta {
            let dbeta = g.slice_mut(id);
            for j in 0..n {
                for (db, d) in dbeta.iter_mut().zip(col(dout, j)) {
                    *db += *d;
                }
            }
        }
        let inv_c = T::from_f64(1.0 / c as f64);
        for j in 0..n {
            let (x, d) = (col(inp, j), col(dout, j));
            let (m, r) = (mean[j], rstd[j]);
            // dnorm = dout ⊙ gamma; dx = r (dnorm - mean(dnorm) - x̂ mean(dnorm ⊙ x̂))
            let mut sum_d = T::ZERO;
            let mut sum_dx = T::ZERO;
            for i in 0..c {
                let dn = match gamma {
                    Some(gm) => d[i] * gm[i],
                    None => d[i],
                };
                sum_d += dn;
                sum_dx += dn * (x[i] - m) * r;
            }
            let mean_d = sum_d * inv_c;
            let mean_dx = sum_dx * inv_c;
            let di = col_mut(&mut dinp, j);
            for i in 0..c {
                let dn = match gamma {
                    Some(gm) => d[i] * gm[i],
                    None => d[i],
                };
                let xhat = (x[i] - m) * r;
                di[i] += r * (dn - mean_d - xhat * mean_dx);
            }
        }
    }
}

/// Mean and reciprocal standard deviation of each column of `inp`.
pub(crate) fn layernorm_stats<T: Scalar>(cache: &mut LnCache<T>, inp: MatRef<'_, T>, eps: f64) {
    crate::simd::dispatch(
        #[inline(always)]
        || layernorm_stats_body(cache, inp, eps),
    )
}

/// Per column: the mean, then the variance about it, each a plain left-to-right sum over
/// the rows. Blocks of 16, 8 and 4 columns are summed side by side (lane l holds column l's
/// running sum, so every column's additions happen in the same order as alone), the rest one
/// by one. Both give the same bits.
#[inline(always)]
pub(crate) fn layernorm_stats_body<T: Scalar>(
    cache: &mut LnCache<T>,
    inp: MatRef<'_, T>,
    eps: f64,
) {
    let n = inp.ncols();
    let c = inp.nrows();
    let mut j = 0;
    if c > 0 {
        j = stats_blocks::<T, 16>(cache, inp, eps, j);
        j = stats_blocks::<T, 8>(cache, inp, eps, j);
        j = stats_blocks::<T, 4>(cache, inp, eps, j);
    }
    let inv_c = T::from_f64(1.0 / c as f64);
    let eps = T::from_f64(eps);
    for j in j..n {
        let x = col(inp, j);
        let mut m = T::ZERO;
        for &v in x {
            m += v;
        }
        m *= inv_c;
        let mut var = T::ZERO;
        for &v in x {
            let d = v - m;
            var += d * d;
        }
        var *= inv_c;
        cache.mean.slice_mut(n)[j] = m;
        cache.rstd.slice_mut(n)[j] = T::ONE / (var + eps).sqrt();
    }
}

/// Statistics of the columns from `j0` on, `L` side by side, while a whole block is left;
/// returns the first column not done.
#[inline(always)]
#[allow(clippy::needless_range_loop)] // row i of L columns at once
fn stats_blocks<T: Scalar, const L: usize>(
    cache: &mut LnCache<T>,
    inp: MatRef<'_, T>,
    eps: f64,
    mut j0: usize,
) -> usize {
    let (c, n) = (inp.nrows(), inp.ncols());
    let inv_c = T::from_f64(1.0 / c as f64);
    let eps = T::from_f64(eps);
    while j0 + L <= n {
        let cols: [&[T]; L] = std::array::from_fn(|l| col(inp, j0 + l));
        let mut m = [T::ZERO; L];
        for i in 0..c {
            let row: [T; L] = std::array::from_fn(|l| cols[l][i]);
            for l in 0..L {
                m[l] += row[l];
            }
        }
        for v in m.iter_mut() {
            *v *= inv_c;
        }
        let mut var = [T::ZERO; L];
        for i in 0..c {
            let row: [T; L] = std::array::from_fn(|l| cols[l][i]);
            for l in 0..L {
                let d = row[l] - m[l];
                var[l] += d * d;
            }
        }
        cache.mean.slice_mut(n)[j0..j0 + L].copy_from_slice(&m);
        let rstd = cache.rstd.slice_mut(n);
        for l in 0..L {
            rstd[j0 + l] = T::ONE / (var[l] * inv_c + eps).sqrt();
        }
        j0 += L;
    }
    j0
}
