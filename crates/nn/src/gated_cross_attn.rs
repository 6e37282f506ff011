//! Gated cross-attention memory fusion:
//! `X' = CrossAttn(X, M)`, `X̂ = X + σ(g([X; X'])) ⊙ X'`, with the gate Linear's
//! bias initialised at -4 (the fusion starts nearly closed). An empty memory
//! bank gives `X̂ = X` exactly. It does not build or filter the bank.

use crate::buf::{col, col_mut, copy, sigmoid, Buf};
use crate::{Grads, Init, Linear, Mask, MhaActs, MultiHeadAttention, ParamStore, Params, Scalar};
use faer::prelude::{Reborrow, ReborrowMut};
use faer::{MatMut, MatRef};

/// Gate bias initialisation (paper: "Gate bias initialization −4").
pub const GATE_BIAS_INIT: f64 = -4.0;

/// `X̂ = X + σ(W_g [X; X'] + b_g) ⊙ X'` with `X' = CrossAttn(X, M)`.
#[derive(Clone, Debug)]
pub struct GatedCrossAttention {
    pub d_model: usize,
    pub d_mem: usize,
    pub attn: MultiHeadAttention,
    /// g: (C, 2C), bias initialised at [`GATE_BIAS_INIT`].
    pub gate: Linear,
}

/// Forward cache and backward scratch of a [`GatedCrossAttention`].
#[derive(Clone, Debug)]
pub struct GatedCrossAttnActs<T> {
    pub attn: MhaActs<T>,
    pub cat: Buf<T>,   // (2C, N) [X; X']
    pub sig: Buf<T>,   // (C, N) σ(g([X; X']))
    pub dcat: Buf<T>,  // (2C, N) scratch
    pub dlog: Buf<T>,  // (C, N) scratch: gradient at the gate logits
    pub dattn: Buf<T>, // (C, N) scratch: gradient at X'
    empty: bool,
}

impl GatedCrossAttention {
    /// Registers `{name}.attn.*` (cross-attention from width `d_mem` memory
    /// tokens) and `{name}.gate.*` (Xavier weight, bias -4).
    pub fn new<T: Scalar>(
        store: &mut ParamStore<T>,
        name: &str,
        d_model: usize,
        d_mem: usize,
        n_heads: usize,
    ) -> Self {
        let attn = MultiHeadAttention::new(store, &format!("{name}.attn"), d_model, d_mem, n_heads);
        let gate = Linear::with_init(
            store,
            &format!("{name}.gate"),
            2 * d_model,
            d_model,
            true,
            Init::XavierUniform {
                fan_in: 2 * d_model,
                fan_out: d_model,
                gain: 1.0,
            },
            Init::Const(GATE_BIAS_INIT),
        );
        Self {
            d_model,
            d_mem,
            attn,
            gate,
        }
    }

    /// Allocates caches for `max_seq` sequences of `max_t` tokens reading up to
    /// `max_mem` memory tokens each.
    pub fn acts<T: Scalar>(
        &self,
        max_seq: usize,
        max_t: usize,
        max_mem: usize,
    ) -> GatedCrossAttnActs<T> {
        let c = self.d_model;
        let n = max_seq * max_t;
        GatedCrossAttnActs {
            attn: self.attn.acts(max_seq, max_t, max_mem),
            cat: Buf::new(2 * c * n),
            sig: Buf::new(c * n),
            dcat: Buf::new(2 * c * n),
            dlog: Buf::new(c * n),
            dattn: Buf::new(c * n),
            empty: false,
        }
    }

    /// out: (C, B*T), x: (C, B*T), mem: (d_mem, B*S) with S ≥ 0 memory tokens per sequence
    #[allow(clippy::too_many_arguments)]
    #[track_caller]
    pub fn forward<T: Scalar>(
        &self,
        p: &Params<'_, T>,
        acts: &mut GatedCrossAttnActs<T>,
        mut out: MatMut<'_, T>,
        x: MatRef<'_, T>,
        mem: MatRef<'_, T>,
        mask: &Mask,
        n_seq: usize,
    ) {
        let (c, n) = (self.d_model, x.ncols());
        assert_eq!(x.nrows(), c, "gated cross-attention input rows");
        assert_eq!(mem.nrows(), self.d_mem, "gated cross-attention memory rows");
        assert_eq!(out.shape(), x.shape(), "gated cross-attention output shape");
        acts.empty = mem.ncols() == 0;
        if acts.empty {
            copy(out, x);
            return;
        }
        {
            let mut cat = acts.cat.mat_mut(2 * c, n);
            copy(cat.rb_mut().subrows_mut(0, c), x);
            let xp = cat.rb_mut().subrows_mut(c, c);
            self.attn
                .forward_cross(p, &mut acts.attn, xp, x, mem, mask, n_seq);
        }
        let cat = acts.cat.mat(2 * c, n);
        let mut sig = acts.sig.mat_mut(c, n);
        self.gate.forward(p, sig.rb_mut(), cat);
        for j in 0..n {
            let s = col_mut(&mut sig, j);
            let (xj, xpj) = (col(x, j), &col(cat, j)[c..]);
            let o = col_mut(&mut out, j);
            for i in 0..c {
                s[i] = sigmoid(s[i]);
                o[i] = xj[i] + s[i] * xpj[i];
            }
        }
    }

    /// Accumulates parameter gradients, `dx` and `dmem` (if given).
    ///
    /// dx: (C, B*T), dmem: (d_mem, B*S), dout: (C, B*T), x and mem as in forward
    #[allow(clippy::too_many_arguments)]
    #[track_caller]
    pub fn backward<T: Scalar>(
        &self,
        p: &Params<'_, T>,
        g: &mut Grads<'_, T>,
        acts: &mut GatedCrossAttnActs<T>,
        mut dx: MatMut<'_, T>,
        dmem: Option<MatMut<'_, T>>,
        dout: MatRef<'_, T>,
        x: MatRef<'_, T>,
        mem: MatRef<'_, T>,
    ) {
        let (c, n) = (self.d_model, x.ncols());
        assert_eq!(dout.shape(), x.shape(), "gated cross-attention dout shape");
        // X̂ = X + ...: the residual path.
        crate::buf::add_assign(dx.rb_mut(), dout);
        if acts.empty {
            return;
        }
        let cat = acts.cat.mat(2 * c, n);
        let sig = acts.sig.mat(c, n);
        {
            let mut dlog = acts.dlog.mat_mut(c, n);
            let mut dattn = acts.dattn.mat_mut(c, n);
            for j in 0..n {
                let (s, xp, d) = (col(sig, j), &col(cat, j)[c..], col(dout, j));
                let dl = col_mut(&mut dlog, j);
                for i in 0..c {
                    dl[i] = d[i] * xp[i] * s[i] * (T::ONE - s[i]);
                }
                let da = col_mut(&mut dattn, j);
                for i in 0..c {
                    da[i] = d[i] * s[i];
                }
            }
        }
        let mut dcat = acts.dcat.mat_mut(2 * c, n);
        crate::buf::fill_zero(dcat.rb_mut());
        self.gate
            .backward(p, g, Some(dcat.rb_mut()), acts.dlog.mat(c, n), cat);
        crate::buf::add_assign(dx.rb_mut(), dcat.rb().subrows(0, c));
        crate::buf::add_assign(acts.dattn.mat_mut(c, n), dcat.rb().subrows(c, c));
        self.attn.backward_cross(
            p,
            g,
            &mut acts.attn,
            Some(dx),
            dmem,
            acts.dattn.mat(c, n),
            x,
            mem,
        );
    }
}
