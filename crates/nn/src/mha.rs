//! Multi-head attention with Q/K/V/output projections, self or cross, masked.
//! Queries come from `x`, keys and values from `y` (`y = x` for self-attention);
//! the attention core itself is in `attention`.

use crate::attention::{attention_backward, attention_forward, AttnDims};
use crate::buf::{fill_zero, Buf};
use crate::{Grads, Linear, Mask, ParamStore, Params, Scalar};
use faer::prelude::ReborrowMut;
use faer::{MatMut, MatRef};

/// `out = W_o Attn(W_q x, W_k y, W_v y) + b_o`.
#[derive(Clone, Debug)]
pub struct MultiHeadAttention {
    /// C: width of queries, of the attention and of the output.
    pub d_model: usize,
    /// Width of the key/value source `y` (`d_model` for self-attention).
    pub d_kv: usize,
    pub n_heads: usize,
    pub wq: Linear, // (C, C)
    pub wk: Linear, // (C, d_kv)
    pub wv: Linear, // (C, d_kv)
    pub wo: Linear, // (C, C)
}

/// Forward cache and backward scratch of a [`MultiHeadAttention`].
#[derive(Clone, Debug)]
pub struct MhaActs<T> {
    pub q: Buf<T>,     // (C, B*Tq)
    pub k: Buf<T>,     // (C, B*Tk)
    pub v: Buf<T>,     // (C, B*Tk)
    pub att: Buf<T>,   // (C, B*Tq) attention output before W_o
    pub probs: Buf<T>, // (B, H, Tk, Tq)
    pub dq: Buf<T>,    // (C, B*Tq) scratch
    pub dk: Buf<T>,    // (C, B*Tk) scratch
    pub dv: Buf<T>,    // (C, B*Tk) scratch
    pub datt: Buf<T>,  // (C, B*Tq) scratch
    pub dprob: Buf<T>, // (Tk, Tq) scratch
    dims: Option<AttnDims>,
}

impl MultiHeadAttention {
    /// Registers `{name}.wq`, `.wk`, `.wv`, `.wo` (each with weight and bias).
    pub fn new<T: Scalar>(
        store: &mut ParamStore<T>,
        name: &str,
        d_model: usize,
        d_kv: usize,
        n_heads: usize,
    ) -> Self {
        assert!(
            n_heads > 0 && d_model % n_heads == 0,
            "attention `{name}`: width {d_model} does not split into {n_heads} heads"
        );
        Self {
            d_model,
            d_kv,
            n_heads,
            wq: Linear::new(store, &format!("{name}.wq"), d_model, d_model, true),
            wk: Linear::new(store, &format!("{name}.wk"), d_kv, d_model, true),
            wv: Linear::new(store, &format!("{name}.wv"), d_kv, d_model, true),
            wo: Linear::new(store, &format!("{name}.wo"), d_model, d_model, true),
        }
    }

    /// Allocates caches for up to `max_seq` sequences of at most `max_tq`
    /// queries and `max_tk` keys each.
    pub fn acts<T: Scalar>(&self, max_seq: usize, max_tq: usize, max_tk: usize) -> MhaActs<T> {
        let c = self.d_model;
        let (nq, nk) = (max_seq * max_tq, max_seq * max_tk);
        MhaActs {
            q: Buf::new(c * nq),
            k: Buf::new(c * nk),
            v: Buf::new(c * nk),
            att: Buf::new(c * nq),
            probs: Buf::new(self.n_heads * nq * max_tk),
            dq: Buf::new(c * nq),
            dk: Buf::new(c * nk),
            dv: Buf::new(c * nk),
            datt: Buf::new(c * nq),
            dprob: Buf::new(max_tq * max_tk),
            dims: None,
        }
    }

    /// Cross-attention: queries from `x`, keys/values from `y`.
    ///
    /// out: (C, B*Tq), x: (C, B*Tq), y: (d_kv, B*Tk); B = `n_seq`
    #[allow(clippy::too_many_arguments)]
    #[track_caller]
    pub fn forward_cross<T: Scalar>(
        &self,
        p: &Params<'_, T>,
        acts: &mut MhaActs<T>,
        out: MatMut<'_, T>,
        x: MatRef<'_, T>,
        y: MatRef<'_, T>,
        mask: &Mask,
        n_seq: usize,
    ) {
        let c = self.d_model;
        assert!(n_seq > 0, "attention needs at least one sequence");
        assert_eq!(
            x.ncols() % n_seq,
            0,
            "query columns do not split into sequences"
        );
        assert_eq!(
            y.ncols() % n_seq,
            0,
            "key columns do not split into sequences"
        );
        let (nq, nk) = (x.ncols(), y.ncols());
        let dims = AttnDims {
            n_heads: self.n_heads,
            n_seq,
            tq: nq / n_seq,
            tk: nk / n_seq,
        };
        acts.dims = Some(dims);
        self.wq.forward(p, acts.q.mat_mut(c, nq), x);
        self.wk.forward(p, acts.k.mat_mut(c, nk), y);
        self.wv.forward(p, acts.v.mat_mut(c, nk), y);
        let plen = dims.probs_len();
        attention_forward(
            acts.att.mat_mut(c, nq),
            acts.probs.slice_mut(plen),
            acts.q.mat(c, nq),
            acts.k.mat(c, nk),
            acts.v.mat(c, nk),
            mask,
            dims,
        );
        self.wo.forward(p, out, acts.att.mat(c, nq));
    }

    /// Self-attention: `forward_cross(x, x)`.
    ///
    /// out: (C, B*T), x: (C, B*T)
    #[track_caller]
    pub fn forward_self<T: Scalar>(
        &self,
        p: &Params<'_, T>,
        acts: &mut MhaActs<T>,
        out: MatMut<'_, T>,
        x: MatRef<'_, T>,
        mask: &Mask,
        n_seq: usize,
    ) {
        assert_eq!(
            self.d_kv, self.d_model,
            "self-attention needs d_kv == d_model"
        );
        self.forward_cross(p, acts, out, x, x, mask, n_seq);
    }

    /// Runs the attention and output-projection backward into `acts.dq/dk/dv`.
    fn backward_core<T: Scalar>(
        &self,
        p: &Params<'_, T>,
        g: &mut Grads<'_, T>,
        acts: &mut MhaActs<T>,
        dout: MatRef<'_, T>,
    ) -> AttnDims {
        let dims = acts.dims.expect("attention backward called before forward");
        let c = self.d_model;
        let nq = dims.n_seq * dims.tq;
        let nk = dims.n_seq * dims.tk;
        fill_zero(acts.datt.mat_mut(c, nq));
        self.wo.backward(
            p,
            g,
            Some(acts.datt.mat_mut(c, nq)),
            dout,
            acts.att.mat(c, nq),
        );
        fill_zero(acts.dq.mat_mut(c, nq));
        fill_zero(acts.dk.mat_mut(c, nk));
        fill_zero(acts.dv.mat_mut(c, nk));
        let MhaActs {
            q,
            k,
            v,
            probs,
            dq,
            dk,
            dv,
            datt,
            dprob,
            ..
        } = acts;
        attention_backward(
            dq.mat_mut(c, nq),
            dk.mat_mut(c, nk),
            dv.mat_mut(c, nk),
            dprob.slice_mut(dims.tk * dims.tq),
            datt.mat(c, nq),
            probs.slice(dims.probs_len()),
            q.mat(c, nq),
            k.mat(c, nk),
            v.mat(c, nk),
            dims,
        );
        dims
    }

    /// Accumulates parameter gradients and `dx`, `dy` (each if given).
    ///
    /// dx: (C, B*Tq), dy: (d_kv, B*Tk), dout: (C, B*Tq), x and y as in forward
    #[allow(clippy::too_many_arguments)]
    #[track_caller]
    pub fn backward_cross<T: Scalar>(
        &self,
        p: &Params<'_, T>,
        g: &mut Grads<'_, T>,
        acts: &mut MhaActs<T>,
        dx: Option<MatMut<'_, T>>,
        mut dy: Option<MatMut<'_, T>>,
        dout: MatRef<'_, T>,
        x: MatRef<'_, T>,
        y: MatRef<'_, T>,
    ) {
        let dims = self.backward_core(p, g, acts, dout);
        let c = self.d_model;
        let (nq, nk) = (dims.n_seq * dims.tq, dims.n_seq * dims.tk);
        self.wq.backward(p, g, dx, acts.dq.mat(c, nq), x);
        self.wk
            .backward(p, g, dy.as_mut().map(|d| d.rb_mut()), acts.dk.mat(c, nk), y);
        self.wv.backward(p, g, dy, acts.dv.mat(c, nk), y);
    }

    /// Self-attention backward: accumulates parameter gradients and `dx`.
    ///
    /// dx: (C, B*T), dout: (C, B*T), x: (C, B*T)
    #[track_caller]
    pub fn backward_self<T: Scalar>(
        &self,
        p: &Params<'_, T>,
        g: &mut Grads<'_, T>,
        acts: &mut MhaActs<T>,
        mut dx: MatMut<'_, T>,
        dout: MatRef<'_, T>,
        x: MatRef<'_, T>,
    ) {
        let dims = self.backward_core(p, g, acts, dout);
        let c = self.d_model;
        let n = dims.n_seq * dims.tq;
        self.wq
            .backward(p, g, Some(dx.rb_mut()), acts.dq.mat(c, n), x);
        self.wk
            .backward(p, g, Some(dx.rb_mut()), acts.dk.mat(c, n), x);
        self.wv.backward(p, g, Some(dx), acts.dv.mat(c, n), x);
    }
}
