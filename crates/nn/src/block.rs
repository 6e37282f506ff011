//! Pre-LN transformer block as one composite layer:
//! `h = x + g₁ ⊙ Attn(N₁(x))`, `out = h + g₂ ⊙ MLP(N₂(h))`, MLP = Linear-GELU-Linear.
//! N is an affine LayerNorm (g = 1) or, with conditioning, a gated AdaLN whose
//! gates g₁, g₂ come from the conditioning vector (DiT-style). Self-attention only.

use crate::buf::{add_assign, col, col_mut, copy, fill_zero, Buf};
use crate::{
    gelu_backward, gelu_forward, AdaLn, AdaLnActs, Grads, LayerNorm, Linear, LnCache, Mask,
    MhaActs, MultiHeadAttention, ParamStore, Params, Scalar,
};
use faer::prelude::ReborrowMut;
use faer::{MatMut, MatRef};

/// The normalisation in front of each sub-layer.
#[derive(Clone, Debug)]
pub enum BlockNorm {
    Plain(LayerNorm),
    Ada(AdaLn),
}

/// Hyper-parameters of a [`TransformerBlock`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BlockConfig {
    /// C: token width.
    pub d_model: usize,
    pub n_heads: usize,
    /// F: hidden width of the MLP.
    pub d_ff: usize,
    /// Width of the AdaLN conditioning vector; `None` for plain LayerNorm.
    pub cond_dim: Option<usize>,
}

/// A pre-LN transformer block (self-attention + MLP).
#[derive(Clone, Debug)]
pub struct TransformerBlock {
    pub cfg: BlockConfig,
    pub norm1: BlockNorm,
    pub attn: MultiHeadAttention,
    pub norm2: BlockNorm,
    pub fc1: Linear, // (F, C)
    pub fc2: Linear, // (C, F)
}

/// Forward caches and backward scratch of a [`TransformerBlock`].
#[derive(Clone, Debug)]
pub struct BlockActs<T> {
    pub ln1: LnCache<T>,
    pub ln2: LnCache<T>,
    pub ada1: Option<AdaLnActs<T>>,
    pub ada2: Option<AdaLnActs<T>>,
    pub attn: MhaActs<T>,
    pub n1: Buf<T>,     // (C, N) normalised input of attention
    pub a: Buf<T>,      // (C, N) attention output
    pub h: Buf<T>,      // (C, N) residual after attention
    pub n2: Buf<T>,     // (C, N) normalised input of the MLP
    pub f1: Buf<T>,     // (F, N) fc1 output (pre-activation)
    pub f1g: Buf<T>,    // (F, N) GELU(f1)
    pub f2: Buf<T>,     // (C, N) fc2 output
    pub dn1: Buf<T>,    // (C, N) scratch
    pub da: Buf<T>,     // (C, N) scratch
    pub dh: Buf<T>,     // (C, N) scratch
    pub dn2: Buf<T>,    // (C, N) scratch
    pub df1: Buf<T>,    // (F, N) scratch
    pub df1g: Buf<T>,   // (F, N) scratch
    pub df2: Buf<T>,    // (C, N) scratch
    pub dgate1: Buf<T>, // (C, N_c) scratch
    pub dgate2: Buf<T>, // (C, N_c) scratch
}

impl TransformerBlock {
    /// Registers `{name}.norm1.*`, `{name}.attn.*`, `{name}.norm2.*`, `{name}.fc1.*`, `{name}.fc2.*`.
    pub fn new<T: Scalar>(store: &mut ParamStore<T>, name: &str, cfg: BlockConfig) -> Self {
        let c = cfg.d_model;
        let norm = |store: &mut ParamStore<T>, n: &str| match cfg.cond_dim {
            None => BlockNorm::Plain(LayerNorm::new(store, &format!("{name}.{n}"), c)),
            Some(dc) => BlockNorm::Ada(AdaLn::new(store, &format!("{name}.{n}"), c, dc, true)),
        };
        let norm1 = norm(store, "norm1");
        let attn = MultiHeadAttention::new(store, &format!("{name}.attn"), c, c, cfg.n_heads);
        let norm2 = norm(store, "norm2");
        let fc1 = Linear::new(store, &format!("{name}.fc1"), c, cfg.d_ff, true);
        let fc2 = Linear::new(store, &format!("{name}.fc2"), cfg.d_ff, c, true);
        Self {
            cfg,
            norm1,
            attn,
            norm2,
            fc1,
            fc2,
        }
    }

    /// Allocates caches for `max_seq` sequences of up to `max_t` tokens and
    /// `max_cond` conditioning columns.
    pub fn acts<T: Scalar>(&self, max_seq: usize, max_t: usize, max_cond: usize) -> BlockActs<T> {
        let (c, f) = (self.cfg.d_model, self.cfg.d_ff);
        let n = max_seq * max_t;
        let max_cond = max_cond.max(1);
        let ada = |norm: &BlockNorm| match norm {
            BlockNorm::Plain(_) => None,
            BlockNorm::Ada(a) => Some(a.acts(n, max_cond)),
        };
        BlockActs {
            ln1: LnCache::new(n),
            ln2: LnCache::new(n),
            ada1: ada(&self.norm1),
            ada2: ada(&self.norm2),
            attn: self.attn.acts(max_seq, max_t, max_t),
            n1: Buf::new(c * n),
            a: Buf::new(c * n),
            h: Buf::new(c * n),
            n2: Buf::new(c * n),
            f1: Buf::new(f * n),
            f1g: Buf::new(f * n),
            f2: Buf::new(c * n),
            dn1: Buf::new(c * n),
            da: Buf::new(c * n),
            dh: Buf::new(c * n),
            dn2: Buf::new(c * n),
            df1: Buf::new(f * n),
            df1g: Buf::new(f * n),
            df2: Buf::new(c * n),
            dgate1: Buf::new(c * max_cond),
            dgate2: Buf::new(c * max_cond),
        }
    }

    /// out: (C, B*T), x: (C, B*T), cond: (cond_dim, N_c) when the block has AdaLN
    /// (N_c divides B*T; see [`AdaLn`]); `mask` applies within each of the B = `n_seq` sequences.
    #[allow(clippy::too_many_arguments)]
    #[track_caller]
    pub fn forward<T: Scalar>(
        &self,
        p: &Params<'_, T>,
        acts: &mut BlockActs<T>,
        mut out: MatMut<'_, T>,
        x: MatRef<'_, T>,
        cond: Option<MatRef<'_, T>>,
        mask: &Mask,
        n_seq: usize,
    ) {
        let (c, f, n) = (self.cfg.d_model, self.cfg.d_ff, x.ncols());
        assert_eq!(x.nrows(), c, "block input rows");
        assert_eq!(out.shape(), x.shape(), "block output shape");
        assert_eq!(
            cond.is_some(),
            self.cfg.cond_dim.is_some(),
            "block conditioning presence"
        );
        let nc = cond.map_or(1, |c| c.ncols());
        // N₁ and attention
        norm_forward(
            &self.norm1,
            p,
            &mut acts.ln1,
            acts.ada1.as_mut(),
            acts.n1.mat_mut(c, n),
            x,
            cond,
        );
        self.attn.forward_self(
            p,
            &mut acts.attn,
            acts.a.mat_mut(c, n),
            acts.n1.mat(c, n),
            mask,
            n_seq,
        );
        let gate1 = gate_of(&self.norm1, acts.ada1.as_ref(), nc);
        residual_gated(acts.h.mat_mut(c, n), x, acts.a.mat(c, n), gate1);
        // N₂ and MLP
        norm_forward(
            &self.norm2,
            p,
            &mut acts.ln2,
            acts.ada2.as_mut(),
            acts.n2.mat_mut(c, n),
            acts.h.mat(c, n),
            cond,
        );
        self.fc1
            .forward(p, acts.f1.mat_mut(f, n), acts.n2.mat(c, n));
        gelu_forward(acts.f1g.mat_mut(f, n), acts.f1.mat(f, n));
        self.fc2
            .forward(p, acts.f2.mat_mut(c, n), acts.f1g.mat(f, n));
        let gate2 = gate_of(&self.norm2, acts.ada2.as_ref(), nc);
        residual_gated(out.rb_mut(), acts.h.mat(c, n), acts.f2.mat(c, n), gate2);
    }

    /// Accumulates parameter gradients, `dx` and `dcond` (if given).
    ///
    /// dx: (C, B*T), dcond: (cond_dim, N_c), dout: (C, B*T), x and cond as in forward
    #[allow(clippy::too_many_arguments)]
    #[track_caller]
    pub fn backward<T: Scalar>(
        &self,
        p: &Params<'_, T>,
        g: &mut Grads<'_, T>,
        acts: &mut BlockActs<T>,
        mut dx: MatMut<'_, T>,
        mut dcond: Option<MatMut<'_, T>>,
        dout: MatRef<'_, T>,
        x: MatRef<'_, T>,
        cond: Option<MatRef<'_, T>>,
    ) {
        let (c, f, n) = (self.cfg.d_model, self.cfg.d_ff, x.ncols());
        assert_eq!(dout.shape(), x.shape(), "block dout shape");
        let nc = cond.map_or(1, |c| c.ncols());
        // out = h + g₂ ⊙ f2
        copy(acts.dh.mat_mut(c, n), dout);
        gated_branch_backward(
            acts.df2.mat_mut(c, n),
            acts.dgate2.mat_mut(c, nc),
            dout,
            acts.f2.mat(c, n),
            gate_of(&self.norm2, acts.ada2.as_ref(), nc),
        );
        fill_zero(acts.df1g.mat_mut(f, n));
        self.fc2.backward(
            p,
            g,
            Some(acts.df1g.mat_mut(f, n)),
            acts.df2.mat(c, n),
            acts.f1g.mat(f, n),
        );
        fill_zero(acts.df1.mat_mut(f, n));
        gelu_backward(
            acts.df1.mat_mut(f, n),
            acts.df1g.mat(f, n),
            acts.f1.mat(f, n),
        );
        fill_zero(acts.dn2.mat_mut(c, n));
        self.fc1.backward(
            p,
            g,
            Some(acts.dn2.mat_mut(c, n)),
            acts.df1.mat(f, n),
            acts.n2.mat(c, n),
        );
        norm_backward(
            &self.norm2,
            p,
            g,
            &mut acts.ln2,
            acts.ada2.as_mut(),
            acts.dh.mat_mut(c, n),
            dcond.as_mut().map(|d| d.rb_mut()),
            acts.dn2.mat(c, n),
            acts.dgate2.mat(c, nc),
            acts.h.mat(c, n),
            cond,
        );
        // h = x + g₁ ⊙ a
        add_assign(dx.rb_mut(), acts.dh.mat(c, n));
        gated_branch_backward(
            acts.da.mat_mut(c, n),
            acts.dgate1.mat_mut(c, nc),
            acts.dh.mat(c, n),
            acts.a.mat(c, n),
            gate_of(&self.norm1, acts.ada1.as_ref(), nc),
        );
        fill_zero(acts.dn1.mat_mut(c, n));
        self.attn.backward_self(
            p,
            g,
            &mut acts.attn,
            acts.dn1.mat_mut(c, n),
            acts.da.mat(c, n),
            acts.n1.mat(c, n),
        );
        norm_backward(
            &self.norm1,
            p,
            g,
            &mut acts.ln1,
            acts.ada1.as_mut(),
            dx,
            dcond,
            acts.dn1.mat(c, n),
            acts.dgate1.mat(c, nc),
            x,
            cond,
        );
    }
}

fn norm_forward<T: Scalar>(
    norm: &BlockNorm,
    p: &Params<'_, T>,
    ln: &mut LnCache<T>,
    ada: Option<&mut AdaLnActs<T>>,
    out: MatMut<'_, T>,
    x: MatRef<'_, T>,
    cond: Option<MatRef<'_, T>>,
) {
    match norm {
        BlockNorm::Plain(l) => l.forward(p, ln, out, x),
        BlockNorm::Ada(a) => a.forward(
            p,
            ada.expect("AdaLN acts"),
            out,
            x,
            cond.expect("AdaLN block needs conditioning"),
        ),
    }
}

#[allow(clippy::too_many_arguments)]
fn norm_backward<T: Scalar>(
    norm: &BlockNorm,
    p: &Params<'_, T>,
    g: &mut Grads<'_, T>,
    ln: &mut LnCache<T>,
    ada: Option<&mut AdaLnActs<T>>,
    dx: MatMut<'_, T>,
    dcond: Option<MatMut<'_, T>>,
    dout: MatRef<'_, T>,
    dgate: MatRef<'_, T>,
    x: MatRef<'_, T>,
    cond: Option<MatRef<'_, T>>,
) {
    match norm {
        BlockNorm::Plain(l) => l.backward(p, g, ln, dx, dout, x),
        BlockNorm::Ada(a) => a.backward(
            p,
            g,
            ada.expect("AdaLN acts"),
            dx,
            dcond,
            dout,
            Some(dgate),
            x,
            cond.expect("AdaLN block needs conditioning"),
        ),
    }
}

fn gate_of<'a, T: Scalar>(
    norm: &BlockNorm,
    ada: Option<&'a AdaLnActs<T>>,
    nc: usize,
) -> Option<MatRef<'a, T>> {
    match norm {
        BlockNorm::Plain(_) => None,
        BlockNorm::Ada(a) => Some(a.gate(ada.expect("AdaLN acts"), nc)),
    }
}

/// out = base + gate ⊙ branch (gate broadcast over token groups; None means 1).
fn residual_gated<T: Scalar>(
    mut out: MatMut<'_, T>,
    base: MatRef<'_, T>,
    branch: MatRef<'_, T>,
    gate: Option<MatRef<'_, T>>,
) {
    let n = base.ncols();
    for j in 0..n {
        let (b, r) = (col(base, j), col(branch, j));
        let o = col_mut(&mut out, j);
        match gate {
            None => {
                for i in 0..o.len() {
                    o[i] = b[i] + r[i];
                }
            }
            Some(gm) => {
                let gj = col(gm, j / (n / gm.ncols()));
                for i in 0..o.len() {
                    o[i] = b[i] + gj[i] * r[i];
                }
            }
        }
    }
}

/// dbranch = dout ⊙ gate (or dout), dgate = Σ_group dout ⊙ branch (overwritten).
fn gated_branch_backward<T: Scalar>(
    mut dbranch: MatMut<'_, T>,
    mut dgate: MatMut<'_, T>,
    dout: MatRef<'_, T>,
    branch: MatRef<'_, T>,
    gate: Option<MatRef<'_, T>>,
) {
    let n = dout.ncols();
    match gate {
        None => copy(dbranch, dout),
        Some(gm) => {
            fill_zero(dgate.rb_mut());
            let group = n / gm.ncols();
            for j in 0..n {
                let (d, r, gj) = (col(dout, j), col(branch, j), col(gm, j / group));
                let db = col_mut(&mut dbranch, j);
                for i in 0..d.len() {
                    db[i] = d[i] * gj[i];
                }
                let dg = col_mut(&mut dgate, j / group);
                for i in 0..d.len() {
                    dg[i] += d[i] * r[i];
                }
            }
        }
    }
}
