//! Adaptive layer norm: an affine-free LayerNorm modulated as
//! `x̂ ⊙ (1 + scale) + shift`, where (shift, scale[, gate]) come from a Linear
//! of a conditioning vector (e.g. the flow-time embedding of u). The gate is
//! only produced here; the caller applies it (see `block`).

use crate::buf::{col, col_mut, fill_zero, Buf};
use crate::layernorm::layernorm_stats;
use crate::{Grads, Init, LayerNorm, Linear, LnCache, ParamStore, Params, Scalar};
use faer::prelude::{Reborrow, ReborrowMut};
use faer::{MatMut, MatRef};

/// `out = LN(x) ⊙ (1 + scale) + shift` with `[shift; scale; gate] = W cond + b`.
///
/// The conditioning has `N_c` columns for `N` token columns with `N % N_c == 0`:
/// token `j` uses conditioning column `j / (N / N_c)` (one per sequence when
/// tokens are laid out sequence by sequence, or one per token when `N_c = N`).
#[derive(Clone, Debug)]
pub struct AdaLn {
    pub dim: usize,
    pub cond_dim: usize,
    pub gated: bool,
    /// cond (cond_dim) -> [shift; scale; gate?] (k * dim), k = 3 if gated else 2.
    pub modulation: Linear,
    pub norm: LayerNorm,
}

/// Forward cache and backward scratch of an [`AdaLn`].
#[derive(Clone, Debug)]
pub struct AdaLnActs<T> {
    pub ln: LnCache<T>,
    pub modv: Buf<T>,  // (k*C, N_c) modulation output [shift; scale; gate]
    pub dmod: Buf<T>,  // (k*C, N_c) scratch
    pub dxhat: Buf<T>, // (C, N) scratch
}

impl AdaLn {
    /// Registers `{name}.mod.weight` and `{name}.mod.bias`, both zero-initialised
    /// ("adaLN-Zero": the layer starts as a plain LayerNorm and, when gated, the
    /// gated branch starts closed).
    pub fn new<T: Scalar>(
        store: &mut ParamStore<T>,
        name: &str,
        dim: usize,
        cond_dim: usize,
        gated: bool,
    ) -> Self {
        let k = if gated { 3 } else { 2 };
        let modulation = Linear::with_init(
            store,
            &format!("{name}.mod"),
            cond_dim,
            k * dim,
            true,
            Init::Zeros,
            Init::Zeros,
        );
        Self {
            dim,
            cond_dim,
            gated,
            modulation,
            norm: LayerNorm::affine_free(dim),
        }
    }

    fn k(&self) -> usize {
        if self.gated {
            3
        } else {
            2
        }
    }

    /// Allocates caches for up to `max_tokens` token columns and `max_cond` conditioning columns.
    pub fn acts<T: Scalar>(&self, max_tokens: usize, max_cond: usize) -> AdaLnActs<T> {
        AdaLnActs {
            ln: LnCache::new(max_tokens),
            modv: Buf::new(self.k() * self.dim * max_cond),
            dmod: Buf::new(self.k() * self.dim * max_cond),
            dxhat: Buf::new(self.dim * max_tokens),
        }
    }

    /// The gate computed by the last forward: (C, N_c). Panics if not gated.
    pub fn gate<'a, T: Scalar>(&self, acts: &'a AdaLnActs<T>, n_cond: usize) -> MatRef<'a, T> {
        assert!(self.gated, "AdaLn was built without a gate");
        acts.modv
            .mat(3 * self.dim, n_cond)
            .subrows(2 * self.dim, self.dim)
    }

    /// out: (C, N), x: (C, N), cond: (cond_dim, N_c)
    #[track_caller]
    pub fn forward<T: Scalar>(
        &self,
        p: &Params<'_, T>,
        acts: &mut AdaLnActs<T>,
        out: MatMut<'_, T>,
        x: MatRef<'_, T>,
        cond: MatRef<'_, T>,
    ) {
        // `apply` checks the shapes
        self.modulate(p, acts, cond);
        self.apply(acts, out, x, cond.ncols());
    }

    /// The modulation `[shift; scale; gate] = W cond + b` into `acts.modv` (the first half of
    /// [`Self::forward`]; a caller whose conditioning repeats may store and restore `modv`).
    ///
    /// cond: (cond_dim, N_c)
    #[track_caller]
    pub fn modulate<T: Scalar>(
        &self,
        p: &Params<'_, T>,
        acts: &mut AdaLnActs<T>,
        cond: MatRef<'_, T>,
    ) {
        let (c, nc) = (self.dim, cond.ncols());
        self.modulation
            .forward(p, acts.modv.mat_mut(self.k() * c, nc), cond);
    }

    /// The modulation buffer `(k*C, N_c)` that [`Self::modulate`] fills.
    pub fn modulation_mut<'a, T: Scalar>(
        &self,
        acts: &'a mut AdaLnActs<T>,
        n_cond: usize,
    ) -> &'a mut [T] {
        acts.modv.slice_mut(self.k() * self.dim * n_cond)
    }

    /// The second half of [`Self::forward`]: normalise `x` and modulate it with the `N_c`
    /// columns already in `acts.modv`.
    ///
    /// out: (C, N), x: (C, N)
    #[track_caller]
    pub fn apply<T: Scalar>(
        &self,
        acts: &mut AdaLnActs<T>,
        mut out: MatMut<'_, T>,
        x: MatRef<'_, T>,
        nc: usize,
    ) {
        let (c, n) = (self.dim, x.ncols());
        assert_eq!(x.nrows(), c, "adaln input rows");
        assert_eq!(out.shape(), x.shape(), "adaln output shape");
        assert!(
            nc > 0 && n % nc == 0,
            "adaln: {n} tokens do not split into {nc} conditions"
        );
        let group = n / nc;
        let k = self.k();
        layernorm_stats(&mut acts.ln, x, self.norm.eps);
        let modv = acts.modv.mat(k * c, nc);
        let mean = acts.ln.mean.slice(n);
        let rstd = acts.ln.rstd.slice(n);
        for j in 0..n {
            let mj = col(modv, j / group);
            let (shift, scale) = (&mj[..c], &mj[c..2 * c]);
            let xj = col(x, j);
            let o = col_mut(&mut out, j);
            for i in 0..c {
                let xhat = (xj[i] - mean[j]) * rstd[j];
                o[i] = xhat * (T::ONE + scale[i]) + shift[i];
            }
        }
    }

    /// Accumulates `dx`, `dcond` (if given) and the modulation gradients.
    /// `dgate` is the gradient reaching the gate output (C, N_c), if the caller used it.
    ///
    /// dx: (C, N), dcond: (cond_dim, N_c), dout: (C, N), x: (C, N), cond: (cond_dim, N_c)
    #[allow(clippy::too_many_arguments)]
    #[track_caller]
    pub fn backward<T: Scalar>(
        &self,
        p: &Params<'_, T>,
        g: &mut Grads<'_, T>,
        acts: &mut AdaLnActs<T>,
        dx: MatMut<'_, T>,
        dcond: Option<MatMut<'_, T>>,
        dout: MatRef<'_, T>,
        dgate: Option<MatRef<'_, T>>,
        x: MatRef<'_, T>,
        cond: MatRef<'_, T>,
    ) {
        let (c, n, nc) = (self.dim, x.ncols(), cond.ncols());
        assert_eq!(dout.shape(), x.shape(), "adaln dout shape");
        let group = n / nc;
        let k = self.k();
        let AdaLnActs {
            ln,
            modv,
            dmod,
            dxhat,
        } = acts;
        let modv = modv.mat(k * c, nc);
        let mut dmod = dmod.mat_mut(k * c, nc);
        fill_zero(dmod.rb_mut());
        let mut dxhat = dxhat.mat_mut(c, n);
        let mean = ln.mean.slice(n);
        let rstd = ln.rstd.slice(n);
        for j in 0..n {
            let scale = &col(modv, j / group)[c..2 * c];
            let (xj, dj) = (col(x, j), col(dout, j));
            let dxh = col_mut(&mut dxhat, j);
            for i in 0..c {
                dxh[i] = dj[i] * (T::ONE + scale[i]);
            }
            let dm = col_mut(&mut dmod, j / group);
            for i in 0..c {
                let xhat = (xj[i] - mean[j]) * rstd[j];
                dm[i] += dj[i];
                dm[c + i] += dj[i] * xhat;
            }
        }
        if let Some(dgate) = dgate {
            assert!(self.gated, "dgate given to an ungated AdaLn");
            assert_eq!(dgate.shape(), (c, nc), "adaln dgate shape");
            for jc in 0..nc {
                let dm = col_mut(&mut dmod, jc);
                for (d, s) in dm[2 * c..].iter_mut().zip(col(dgate, jc)) {
                    *d += *s;
                }
            }
        }
        self.norm.backward(p, g, ln, dx, dxhat.rb(), x);
        self.modulation.backward(p, g, dcond, dmod.rb(), cond);
    }
}
