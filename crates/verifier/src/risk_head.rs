//! The risk head R: a small causal transformer over the window x_{t−w+1:t} of monitor tuples
//! (plus a "real tuple" flag for the left padding) with the memory summary m(ρ_t) added to
//! every token; the last token's logit gives r_t = σ(logit) ∈ [0, 1]. Causal by construction:
//! r_t reads only tuples τ ≤ t. Training objective and data live in `train`; thresholds in
//! `conformal`.

use checkvla_nn::{
    content_hash, BlockActs, BlockConfig, Buf, Embedding, Grads, Init, LayerNorm, Linear, LnCache,
    Mask, ParamStore, Params, Scalar, TransformerBlock,
};
use faer::MatRef;
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::discrepancy::{MonitorTuple, TupleWindow};
use crate::error::{bad_config, VerifierError};
use crate::util::{col, col_mut};

/// Features per window token: x_τ (4) and a flag that is 1 on real tuples, 0 on padding.
pub const TOKEN_FEATURES: usize = 5;

/// Architecture of R.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RiskHeadConfig {
    pub d_model: usize,
    pub n_heads: usize,
    pub d_ff: usize,
    pub n_layers: usize,
    /// w: tuples per window (paper: 32; 1 gives the instantaneous-score control).
    pub window: usize,
    /// Length of m(ρ) (`KeyframeBank::summary_len()`, 3 + token_dim); 0 = R ignores memory.
    pub memory_dim: usize,
    /// Initial bias of the output logit (σ(−3) ≈ 0.05: start near "no risk").
    pub init_logit_bias: f64,
}

impl Default for RiskHeadConfig {
    fn default() -> Self {
        RiskHeadConfig {
            d_model: 32,
            n_heads: 2,
            d_ff: 64,
            n_layers: 2,
            window: 32,
            memory_dim: 0,
            init_logit_bias: -3.0,
        }
    }
}

impl RiskHeadConfig {
    pub fn tiny() -> Self {
        RiskHeadConfig {
            d_model: 16,
            n_heads: 2,
            d_ff: 32,
            n_layers: 1,
            ..Default::default()
        }
    }

    pub fn validate(&self) -> Result<(), VerifierError> {
        let bad = |f, p: &str| Err(bad_config("risk head", f, p));
        if self.d_model == 0 || self.n_heads == 0 || self.d_model % self.n_heads != 0 {
            return bad("d_model", "must be a positive multiple of n_heads");
        }
        if self.window == 0 || self.d_ff == 0 || self.n_layers == 0 {
            return bad("window / d_ff / n_layers", "must be positive");
        }
        if !self.init_logit_bias.is_finite() {
            return bad("init_logit_bias", "must be finite");
        }
        Ok(())
    }
}

#[derive(Debug, Clone)]
struct Layers {
    x_in: Linear,           // (C, 5)
    mem_in: Option<Linear>, // (C, memory_dim)
    pos_emb: Embedding,     // (C, w)
    blocks: Vec<TransformerBlock>,
    ln_f: LayerNorm,
    head: Linear, // (1, C)
}

/// R with its parameters.
#[derive(Debug, Clone)]
pub struct RiskHead<T: Scalar = f32> {
    pub cfg: RiskHeadConfig,
    pub store: ParamStore<T>,
    layers: Layers,
    pub version: Option<String>,
}

/// B windows of w tokens (column b*w + j; the last column of each window is τ = t).
#[derive(Debug, Clone, Default)]
pub struct RiskBatch<T> {
    pub n_seq: usize,
    /// (5, B*w)
    pub tokens: Vec<T>,
    /// (memory_dim, B)
    pub memory: Vec<T>,
}

impl<T: Scalar> RiskBatch<T> {
    pub fn clear(&mut self) {
        self.n_seq = 0;
        self.tokens.clear();
        self.memory.clear();
    }

    /// Appends the window ending at `t` of `tuples` (left-padded; `w` tokens) and its memory.
    pub fn push_window(&mut self, tuples: &[MonitorTuple], t: usize, w: usize, memory: &[f32]) {
        let first = (t + 1).saturating_sub(w);
        let pad = w - (t + 1 - first);
        for _ in 0..pad {
            self.tokens
                .extend(std::iter::repeat_n(T::ZERO, TOKEN_FEATURES));
        }
        for x in &tuples[first..=t] {
            for v in x.features() {
                self.tokens.push(T::from_f64(v as f64));
            }
            self.tokens.push(T::ONE);
        }
        self.memory
            .extend(memory.iter().map(|&v| T::from_f64(v as f64)));
        self.n_seq += 1;
    }
}

/// Training caches of [`RiskHead`].
#[derive(Debug, Clone)]
pub struct RiskActs<T> {
    ids: Vec<usize>, // (N)
    x0: Buf<T>,      // (C, N)
    xs: Vec<Buf<T>>, // n_layers of (C, N)
    blocks: Vec<BlockActs<T>>,
    mproj: Buf<T>,  // (C, B)
    read: Buf<T>,   // (C, B)
    ln: LnCache<T>, // (B)
    lnout: Buf<T>,  // (C, B)
    logits: Buf<T>, // (1, B)
    dlnout: Buf<T>, // (C, B)
    dread: Buf<T>,  // (C, B)
    dx_a: Buf<T>,   // (C, N)
    dx_b: Buf<T>,   // (C, N)
    n_seq: usize,
    max_seq: usize,
}

impl<T: Scalar> RiskHead<T> {
    pub fn new(cfg: RiskHeadConfig) -> Result<Self, VerifierError> {
        cfg.validate()?;
        let mut s = ParamStore::<T>::new();
        let c = cfg.d_model;
        let bc = BlockConfig {
            d_model: c,
            n_heads: cfg.n_heads,
            d_ff: cfg.d_ff,
            cond_dim: None,
        };
        let layers = Layers {
            x_in: Linear::new(&mut s, "risk.x_in", TOKEN_FEATURES, c, true),
            mem_in: (cfg.memory_dim > 0)
                .then(|| Linear::new(&mut s, "risk.mem_in", cfg.memory_dim, c, false)),
            pos_emb: Embedding::new(&mut s, "risk.pos_emb", cfg.window, c),
            blocks: (0..cfg.n_layers)
                .map(|l| TransformerBlock::new(&mut s, &format!("risk.block{l}"), bc))
                .collect(),
            ln_f: LayerNorm::new(&mut s, "risk.ln_f", c),
            head: Linear::with_init(
                &mut s,
                "risk.head",
                c,
                1,
                true,
                Init::XavierUniform {
                    fan_in: c,
                    fan_out: 1,
                    gain: 0.1,
                },
                Init::Const(cfg.init_logit_bias),
            ),
        };
        Ok(RiskHead {
            cfg,
            store: s,
            layers,
            version: None,
        })
    }

    pub fn init(&mut self, rng: &mut impl Rng) {
        self.store.init(rng);
    }

    pub fn n_params(&self) -> usize {
        self.store.n_params()
    }

    pub fn acts(&self, max_seq: usize) -> RiskActs<T> {
        let c = &self.cfg;
        let (d, w) = (c.d_model, c.window);
        let n = max_seq * w;
        RiskActs {
            ids: Vec::with_capacity(n),
            x0: Buf::new(d * n),
            xs: (0..c.n_layers).map(|_| Buf::new(d * n)).collect(),
            blocks: self
                .layers
                .blocks
                .iter()
                .map(|b| b.acts(max_seq, w, 1))
                .collect(),
            mproj: Buf::new(d * max_seq),
            read: Buf::new(d * max_seq),
            ln: LnCache::new(max_seq),
            lnout: Buf::new(d * max_seq),
            logits: Buf::new(max_seq),
            dlnout: Buf::new(d * max_seq),
            dread: Buf::new(d * max_seq),
            dx_a: Buf::new(d * n),
            dx_b: Buf::new(d * n),
            n_seq: 0,
            max_seq,
        }
    }

    /// Logits of every window in `batch`. (B)
    pub fn forward<'a>(
        &self,
        p: &Params<'_, T>,
        acts: &'a mut RiskActs<T>,
        batch: &RiskBatch<T>,
    ) -> Result<&'a [T], VerifierError> {
        let c = &self.cfg;
        let (d, w) = (c.d_model, c.window);
        let b = batch.n_seq;
        if b > acts.max_seq {
            return Err(VerifierError::Shape {
                what: "risk batch",
                expected: acts.max_seq,
                got: b,
            });
        }
        let n = b * w;
        if batch.tokens.len() != TOKEN_FEATURES * n {
            return Err(VerifierError::Shape {
                what: "risk tokens",
                expected: TOKEN_FEATURES * n,
                got: batch.tokens.len(),
            });
        }
        if batch.memory.len() != c.memory_dim * b {
            return Err(VerifierError::Shape {
                what: "memory summaries",
                expected: c.memory_dim * b,
                got: batch.memory.len(),
            });
        }
        acts.n_seq = b;
        acts.ids.clear();
        acts.ids.extend((0..n).map(|j| j % w));
        let ly = &self.layers;
        ly.pos_emb.forward(p, acts.x0.mat_mut(d, n), &acts.ids);
        // x_in accumulates on top of the position embedding
        {
            let tok = MatRef::from_column_major_slice(&batch.tokens, TOKEN_FEATURES, n);
            ly.x_in.forward(p, acts.dx_b.mat_mut(d, n), tok);
            let tmp = acts.dx_b.mat(d, n);
            let mut x0 = acts.x0.mat_mut(d, n);
            for j in 0..n {
                for (o, v) in col_mut(&mut x0, j).iter_mut().zip(col(tmp, j)) {
                    *o += *v;
                }
            }
        }
        if let Some(mem_in) = &ly.mem_in {
            let mm = MatRef::from_column_major_slice(&batch.memory, c.memory_dim, b);
            mem_in.forward(p, acts.mproj.mat_mut(d, b), mm);
            let mp = acts.mproj.mat(d, b);
            let mut x0 = acts.x0.mat_mut(d, n);
            for j in 0..n {
                for (o, v) in col_mut(&mut x0, j).iter_mut().zip(col(mp, j / w)) {
                    *o += *v;
                }
            }
        }
        for l in 0..c.n_layers {
            let (inp, out) = if l == 0 {
                (&acts.x0, &mut acts.xs[0])
            } else {
                let (lo, hi) = acts.xs.split_at_mut(l);
                (&lo[l - 1], &mut hi[0])
            };
            ly.blocks[l].forward(
                p,
                &mut acts.blocks[l],
                out.mat_mut(d, n),
                inp.mat(d, n),
                None,
                &Mask::Causal,
                b,
            );
        }
        {
            let xl = acts.xs[c.n_layers - 1].mat(d, n);
            let mut rd = acts.read.mat_mut(d, b);
            for s in 0..b {
                col_mut(&mut rd, s).copy_from_slice(col(xl, s * w + w - 1));
            }
        }
        ly.ln_f.forward(
            p,
            &mut acts.ln,
            acts.lnout.mat_mut(d, b),
            acts.read.mat(d, b),
        );
        ly.head
            .forward(p, acts.logits.mat_mut(1, b), acts.lnout.mat(d, b));
        Ok(acts.logits.slice(b))
    }

    /// Accumulates parameter gradients for `dlogits` (B) of the last forward.
    pub fn backward(
        &self,
        p: &Params<'_, T>,
        g: &mut Grads<'_, T>,
        acts: &mut RiskActs<T>,
        batch: &RiskBatch<T>,
        dlogits: &[T],
    ) {
        let c = &self.cfg;
        let (d, w) = (c.d_model, c.window);
        let b = acts.n_seq;
        let n = b * w;
        let ly = &self.layers;
        let dl = MatRef::from_column_major_slice(&dlogits[..b], 1, b);
        acts.dlnout.slice_mut(d * b).fill(T::ZERO);
        ly.head.backward(
            p,
            g,
            Some(acts.dlnout.mat_mut(d, b)),
            dl,
            acts.lnout.mat(d, b),
        );
        acts.dread.slice_mut(d * b).fill(T::ZERO);
        ly.ln_f.backward(
            p,
            g,
            &acts.ln,
            acts.dread.mat_mut(d, b),
            acts.dlnout.mat(d, b),
            acts.read.mat(d, b),
        );
        acts.dx_a.slice_mut(d * n).fill(T::ZERO);
        {
            let dr = acts.dread.mat(d, b);
            let mut dx = acts.dx_a.mat_mut(d, n);
            for s in 0..b {
                col_mut(&mut dx, s * w + w - 1).copy_from_slice(col(dr, s));
            }
        }
        for l in (0..c.n_layers).rev() {
            acts.dx_b.slice_mut(d * n).fill(T::ZERO);
            let inp = if l == 0 { &acts.x0 } else { &acts.xs[l - 1] };
            ly.blocks[l].backward(
                p,
                g,
                &mut acts.blocks[l],
                acts.dx_b.mat_mut(d, n),
                None,
                acts.dx_a.mat(d, n),
                inp.mat(d, n),
                None,
            );
            std::mem::swap(&mut acts.dx_a, &mut acts.dx_b);
        }
        let dx0 = acts.dx_a.mat(d, n);
        ly.pos_emb.backward(g, dx0, &acts.ids);
        ly.x_in.backward(
            p,
            g,
            None,
            dx0,
            MatRef::from_column_major_slice(&batch.tokens, TOKEN_FEATURES, n),
        );
        if let Some(mem_in) = &ly.mem_in {
            let mut dm = acts.mproj.mat_mut(d, b);
            for s in 0..b {
                let o = col_mut(&mut dm, s);
                o.fill(T::ZERO);
                for j in 0..w {
                    for (oo, v) in o.iter_mut().zip(col(dx0, s * w + j)) {
                        *oo += *v;
                    }
                }
            }
            let mm = MatRef::from_column_major_slice(&batch.memory, c.memory_dim, b);
            mem_in.backward(p, g, None, acts.mproj.mat(d, b), mm);
        }
    }

    pub fn to_bytes(&self) -> Vec<u8> {
        crate::util::model_to_bytes(&self.store, "risk_head", &self.cfg)
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<Self, VerifierError> {
        let (mut m, hash) =
            crate::util::model_from_bytes(bytes, "risk_head", RiskHead::new, |m: &mut Self| {
                &mut m.store
            })?;
        m.version = Some(hash);
        Ok(m)
    }

    pub fn freeze(&mut self) -> String {
        let h = content_hash(&self.to_bytes());
        self.version = Some(h.clone());
        h
    }
}

/// Run-time R: one window at a time, with its own scratch.
#[derive(Debug, Clone)]
pub struct RiskRunner {
    acts: RiskActs<f32>,
    batch: RiskBatch<f32>,
    tuples: Vec<MonitorTuple>,
}

impl RiskRunner {
    pub fn new(head: &RiskHead<f32>) -> Self {
        RiskRunner {
            acts: head.acts(1),
            batch: RiskBatch::default(),
            tuples: Vec::new(),
        }
    }

    /// r_t = R(x_{t−w+1:t}, m(ρ_t)) for the window's tuples (oldest first; at most w used).
    pub fn risk(
        &mut self,
        head: &RiskHead<f32>,
        window: &TupleWindow,
        memory: &[f32],
    ) -> Result<f32, VerifierError> {
        let w = head.cfg.window;
        self.tuples.clear();
        let skip = window.len().saturating_sub(w);
        self.tuples.extend(window.iter().skip(skip).copied());
        self.batch.clear();
        if self.tuples.is_empty() {
            return Err(VerifierError::Monitor("risk of an empty window".into()));
        }
        let mem: &[f32] = if head.cfg.memory_dim == 0 {
            &[]
        } else {
            memory
        };
        self.batch
            .push_window(&self.tuples, self.tuples.len() - 1, w, mem);
        let logit = head.forward(&head.store.params(), &mut self.acts, &self.batch)?[0];
        Ok(sigmoid(logit))
    }
}

/// σ(x) in f32.
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}
