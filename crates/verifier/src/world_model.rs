//! The world model Ψ: a block-causal transformer over interleaved per-step tokens
//! (z or ẑ, action ā, nominal-proprio displacement ŝ − s_anchor); block i predicts ẑ_{t'+i+1}
//! as a residual on its own feature token. Training forward/backward for teacher forcing and
//! self-rollout (context detached), and a KV-cached rollout for run time. It does not know
//! about chunks or the prediction store (the monitor decides what to roll out).

use checkvla_nn::{
    attention_forward, content_hash, gelu_forward, huber_loss, AttnDims, BlockActs, BlockConfig,
    BlockNorm, Buf, Embedding, Grads, Init, LayerNorm, Linear, LnCache, Mask, ParamStore, Params,
    Scalar, TransformerBlock,
};
use faer::MatRef;
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::error::{bad_config, VerifierError};
use crate::util::{col, col_mut};

/// What Ψ is conditioned on besides the anchor feature.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Conditioning {
    /// (ẑ, ā, ŝ) tokens per step: the full action-conditioned model.
    #[default]
    Actions,
    /// Only the feature token per step: the observation-only predictor control.
    ObservationOnly,
}

/// Architecture of Ψ.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WorldModelConfig {
    /// C.
    pub d_model: usize,
    pub n_heads: usize,
    /// F.
    pub d_ff: usize,
    pub n_layers: usize,
    /// k: steps per rollout (blocks per sequence).
    pub k: usize,
    /// Z: width of the encoder feature.
    pub z_dim: usize,
    /// M.
    pub action_dim: usize,
    /// P: width of the ŝ displacement token.
    pub proprio_dim: usize,
    pub conditioning: Conditioning,
    /// Huber threshold of the training loss.
    pub huber_delta: f64,
}

impl Default for WorldModelConfig {
    fn default() -> Self {
        WorldModelConfig {
            d_model: 64,
            n_heads: 4,
            d_ff: 128,
            n_layers: 2,
            k: 8,
            z_dim: 32,
            action_dim: checkvla_obs::action::DIM,
            proprio_dim: 24,
            conditioning: Conditioning::Actions,
            huber_delta: 1.0,
        }
    }
}

impl WorldModelConfig {
    /// A small model for tests (z_dim matches [`crate::EncoderConfig::tiny`]).
    pub fn tiny() -> Self {
        WorldModelConfig {
            d_model: 32,
            n_heads: 2,
            d_ff: 64,
            n_layers: 1,
            z_dim: 16,
            ..Default::default()
        }
    }

    pub fn validate(&self) -> Result<(), VerifierError> {
        let bad = |f, p: &str| Err(bad_config("world model", f, p));
        if self.d_model == 0 || self.n_heads == 0 || self.d_model % self.n_heads != 0 {
            return bad("d_model", "must be a positive multiple of n_heads");
        }
        if self.k == 0 || self.z_dim == 0 || self.d_ff == 0 || self.n_layers == 0 {
            return bad("k / z_dim / d_ff / n_layers", "must be positive");
        }
        if self.conditioning == Conditioning::Actions
            && (self.action_dim == 0 || self.proprio_dim == 0)
        {
            return bad(
                "action_dim / proprio_dim",
                "must be positive for action conditioning",
            );
        }
        if self.huber_delta.is_nan() || self.huber_delta <= 0.0 {
            return bad("huber_delta", "must be positive");
        }
        Ok(())
    }

    /// Tokens per step: 3 with actions, 1 without.
    pub fn tokens_per_step(&self) -> usize {
        match self.conditioning {
            Conditioning::Actions => 3,
            Conditioning::ObservationOnly => 1,
        }
    }
}

#[derive(Debug, Clone)]
struct Layers {
    z_in: Linear,        // (C, Z)
    a_in: Linear,        // (C, M)
    s_in: Linear,        // (C, P)
    step_emb: Embedding, // (C, k)
    blocks: Vec<TransformerBlock>,
    ln_f: LayerNorm,
    head: Linear, // (Z, C), zero-initialised: Ψ starts as the copy-last predictor
}

/// Ψ with its parameters.
#[derive(Debug, Clone)]
pub struct WorldModel<T: Scalar = f32> {
    pub cfg: WorldModelConfig,
    pub store: ParamStore<T>,
    layers: Layers,
    mask: Mask,
    /// Hash of the checkpoint bytes.
    pub version: Option<String>,
}

/// B training sequences of k steps each, column = b*k + i.
#[derive(Debug, Clone, Default)]
pub struct WmBatch<T> {
    pub n_seq: usize,
    /// Context feature of block i: z_{t'} for i = 0, then z_{t'+i} (teacher forcing) or
    /// the model's own ẑ_{t'+i} (self-rollout). (Z, B*k)
    pub z_ctx: Vec<T>,
    /// ā_{t'+i}. (M, B*k)
    pub actions: Vec<T>,
    /// ŝ_{t'+i} − s_{t'} in `Proprio::to_vec` layout. (P, B*k)
    pub s_hat: Vec<T>,
    /// z_{t'+i+1}. (Z, B*k)
    pub target: Vec<T>,
}

/// Training caches of [`WorldModel`].
#[derive(Debug, Clone)]
pub struct WmActs<T> {
    ids: Vec<usize>, // (N) step index of every token
    x0: Buf<T>,      // (C, N)
    xs: Vec<Buf<T>>, // n_layers of (C, N)
    blocks: Vec<BlockActs<T>>,
    proj: Buf<T>,   // (C, B*k) scratch of one token type
    read: Buf<T>,   // (C, B*k) last token of every block
    ln: LnCache<T>, // (B*k)
    lnout: Buf<T>,  // (C, B*k)
    pred: Buf<T>,   // (Z, B*k)
    dpred: Buf<T>,  // (Z, B*k)
    dlnout: Buf<T>, // (C, B*k)
    dread: Buf<T>,  // (C, B*k)
    dx_a: Buf<T>,   // (C, N)
    dx_b: Buf<T>,   // (C, N)
    n_seq: usize,
}

/// Scratch and KV cache of one run-time rollout.
#[derive(Debug, Clone)]
pub struct RolloutScratch<T> {
    kc: Vec<Buf<T>>, // n_layers of (C, k*tps)
    vc: Vec<Buf<T>>, // n_layers of (C, k*tps)
    x: Buf<T>,       // (C, tps)
    n1: Buf<T>,      // (C, tps)
    q: Buf<T>,       // (C, tps)
    att: Buf<T>,     // (C, tps)
    a: Buf<T>,       // (C, tps)
    h: Buf<T>,       // (C, tps)
    n2: Buf<T>,      // (C, tps)
    f1: Buf<T>,      // (F, tps)
    f1g: Buf<T>,     // (F, tps)
    f2: Buf<T>,      // (C, tps)
    probs: Buf<T>,   // (H, k*tps, tps)
    ln: LnCache<T>,  // (tps)
    tok: Buf<T>,     // (C, 1)
    lnf: Buf<T>,     // (C, 1)
    zctx: Vec<T>,    // (Z)
    dz: Buf<T>,      // (Z, 1)
}

impl<T: Scalar> WorldModel<T> {
    pub fn new(cfg: WorldModelConfig) -> Result<Self, VerifierError> {
        cfg.validate()?;
        let mut s = ParamStore::<T>::new();
        let c = cfg.d_model;
        let bc = BlockConfig {
            d_model: c,
            n_heads: cfg.n_heads,
            d_ff: cfg.d_ff,
            cond_dim: None,
        };
        let (m, p) = (cfg.action_dim.max(1), cfg.proprio_dim.max(1));
        let layers = Layers {
            z_in: Linear::new(&mut s, "wm.z_in", cfg.z_dim, c, true),
            a_in: Linear::new(&mut s, "wm.a_in", m, c, true),
            s_in: Linear::new(&mut s, "wm.s_in", p, c, true),
            step_emb: Embedding::new(&mut s, "wm.step_emb", cfg.k, c),
            blocks: (0..cfg.n_layers)
                .map(|l| TransformerBlock::new(&mut s, &format!("wm.block{l}"), bc))
                .collect(),
            ln_f: LayerNorm::new(&mut s, "wm.ln_f", c),
            head: Linear::with_init(
                &mut s,
                "wm.head",
                c,
                cfg.z_dim,
                true,
                Init::Zeros,
                Init::Zeros,
            ),
        };
        let tps = cfg.tokens_per_step();
        let mask = Mask::block_causal((0..cfg.k * tps).map(|j| j / tps).collect());
        Ok(WorldModel {
            cfg,
            store: s,
            layers,
            mask,
            version: None,
        })
    }

    pub fn init(&mut self, rng: &mut impl Rng) {
        self.store.init(rng);
    }

    /// Training caches for up to `max_seq` sequences.
    pub fn acts(&self, max_seq: usize) -> WmActs<T> {
        let c = &self.cfg;
        let (d, tps, k) = (c.d_model, c.tokens_per_step(), c.k);
        let n = max_seq * k * tps;
        let nb = max_seq * k;
        WmActs {
            ids: Vec::with_capacity(n),
            x0: Buf::new(d * n),
            xs: (0..c.n_layers).map(|_| Buf::new(d * n)).collect(),
            blocks: self
                .layers
                .blocks
                .iter()
                .map(|b| b.acts(max_seq, k * tps, 1))
                .collect(),
            proj: Buf::new(d * nb),
            read: Buf::new(d * nb),
            ln: LnCache::new(nb),
            lnout: Buf::new(d * nb),
            pred: Buf::new(c.z_dim * nb),
            dpred: Buf::new(c.z_dim * nb),
            dlnout: Buf::new(d * nb),
            dread: Buf::new(d * nb),
            dx_a: Buf::new(d * n),
            dx_b: Buf::new(d * n),
            n_seq: 0,
        }
    }

    fn check_batch(&self, b: &WmBatch<T>, acts: &WmActs<T>) -> Result<(), VerifierError> {
        let c = &self.cfg;
        let nb = b.n_seq * c.k;
        let cap = acts.pred.capacity() / c.z_dim;
        if nb > cap {
            return Err(VerifierError::Shape {
                what: "world-model batch (sequences × k)",
                expected: cap,
                got: nb,
            });
        }
        let chk = |what, v: &Vec<T>, rows: usize| {
            if v.len() != rows * nb {
                Err(VerifierError::Shape {
                    what,
                    expected: rows * nb,
                    got: v.len(),
                })
            } else {
                Ok(())
            }
        };
        chk("z_ctx", &b.z_ctx, c.z_dim)?;
        chk("target", &b.target, c.z_dim)?;
        if c.conditioning == Conditioning::Actions {
            chk("actions", &b.actions, c.action_dim)?;
            chk("s_hat", &b.s_hat, c.proprio_dim)?;
        }
        Ok(())
    }

    /// Teacher-forced (or detached self-rollout) forward: predictions (Z, B*k) and the mean
    /// Huber loss against `batch.target`.
    pub fn forward(
        &self,
        p: &Params<'_, T>,
        acts: &mut WmActs<T>,
        batch: &WmBatch<T>,
    ) -> Result<f64, VerifierError> {
        self.check_batch(batch, acts)?;
        let c = &self.cfg;
        let (d, tps, k, zd) = (c.d_model, c.tokens_per_step(), c.k, c.z_dim);
        let bsz = batch.n_seq;
        let nb = bsz * k;
        let n = nb * tps;
        acts.n_seq = bsz;
        acts.ids.clear();
        acts.ids.extend((0..n).map(|j| (j / tps) % k));
        self.layers
            .step_emb
            .forward(p, acts.x0.mat_mut(d, n), &acts.ids);
        let ly = &self.layers;
        let add_type = |lin: &Linear, inp: &[T], rows: usize, j0: usize, acts: &mut WmActs<T>| {
            lin.forward(
                p,
                acts.proj.mat_mut(d, nb),
                MatRef::from_column_major_slice(inp, rows, nb),
            );
            let pr = acts.proj.mat(d, nb);
            let mut x0 = acts.x0.mat_mut(d, n);
            for q in 0..nb {
                for (o, v) in col_mut(&mut x0, q * tps + j0).iter_mut().zip(col(pr, q)) {
                    *o += *v;
                }
            }
        };
        add_type(&ly.z_in, &batch.z_ctx, zd, 0, acts);
        if tps == 3 {
            add_type(&ly.a_in, &batch.actions, c.action_dim, 1, acts);
            add_type(&ly.s_in, &batch.s_hat, c.proprio_dim, 2, acts);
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
                &self.mask,
                bsz,
            );
        }
        {
            let xl = acts.xs[c.n_layers - 1].mat(d, n);
            let mut rd = acts.read.mat_mut(d, nb);
            for q in 0..nb {
                col_mut(&mut rd, q).copy_from_slice(col(xl, q * tps + tps - 1));
            }
        }
        ly.ln_f.forward(
            p,
            &mut acts.ln,
            acts.lnout.mat_mut(d, nb),
            acts.read.mat(d, nb),
        );
        ly.head
            .forward(p, acts.pred.mat_mut(zd, nb), acts.lnout.mat(d, nb));
        {
            let mut pr = acts.pred.mat_mut(zd, nb);
            let zc = MatRef::from_column_major_slice(&batch.z_ctx, zd, nb);
            for q in 0..nb {
                for (o, v) in col_mut(&mut pr, q).iter_mut().zip(col(zc, q)) {
                    *o += *v;
                }
            }
        }
        let tgt = MatRef::from_column_major_slice(&batch.target, zd, nb);
        Ok(huber_loss(
            Some(acts.dpred.mat_mut(zd, nb)),
            acts.pred.mat(zd, nb),
            tgt,
            c.huber_delta,
        ))
    }

    /// Predictions of the last [`WorldModel::forward`]. (Z, B*k)
    pub fn predictions<'a>(&self, acts: &'a WmActs<T>) -> MatRef<'a, T> {
        acts.pred.mat(self.cfg.z_dim, acts.n_seq * self.cfg.k)
    }

    /// Accumulates parameter gradients of the loss of the last forward. The context is
    /// treated as a constant (stop-gradient through z_ctx, as for detached self-rollouts).
    pub fn backward(
        &self,
        p: &Params<'_, T>,
        g: &mut Grads<'_, T>,
        acts: &mut WmActs<T>,
        batch: &WmBatch<T>,
    ) {
        let c = &self.cfg;
        let (d, tps, k, zd) = (c.d_model, c.tokens_per_step(), c.k, c.z_dim);
        let bsz = acts.n_seq;
        let nb = bsz * k;
        let n = nb * tps;
        let ly = &self.layers;
        acts.dlnout.slice_mut(d * nb).fill(T::ZERO);
        ly.head.backward(
            p,
            g,
            Some(acts.dlnout.mat_mut(d, nb)),
            acts.dpred.mat(zd, nb),
            acts.lnout.mat(d, nb),
        );
        acts.dread.slice_mut(d * nb).fill(T::ZERO);
        ly.ln_f.backward(
            p,
            g,
            &acts.ln,
            acts.dread.mat_mut(d, nb),
            acts.dlnout.mat(d, nb),
            acts.read.mat(d, nb),
        );
        acts.dx_a.slice_mut(d * n).fill(T::ZERO);
        {
            let dr = acts.dread.mat(d, nb);
            let mut dx = acts.dx_a.mat_mut(d, n);
            for q in 0..nb {
                col_mut(&mut dx, q * tps + tps - 1).copy_from_slice(col(dr, q));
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
        ly.step_emb.backward(g, acts.dx_a.mat(d, n), &acts.ids);
        let mut type_back =
            |lin: &Linear, inp: &[T], rows: usize, j0: usize, acts: &mut WmActs<T>| {
                {
                    let dx = acts.dx_a.mat(d, n);
                    let mut pr = acts.proj.mat_mut(d, nb);
                    for q in 0..nb {
                        col_mut(&mut pr, q).copy_from_slice(col(dx, q * tps + j0));
                    }
                }
                lin.backward(
                    p,
                    g,
                    None,
                    acts.proj.mat(d, nb),
                    MatRef::from_column_major_slice(inp, rows, nb),
                );
            };
        type_back(&ly.z_in, &batch.z_ctx, zd, 0, acts);
        if tps == 3 {
            type_back(&ly.a_in, &batch.actions, c.action_dim, 1, acts);
            type_back(&ly.s_in, &batch.s_hat, c.proprio_dim, 2, acts);
        }
    }

    /// Scratch for [`WorldModel::rollout`].
    pub fn rollout_scratch(&self) -> RolloutScratch<T> {
        let c = &self.cfg;
        let (d, tps, k) = (c.d_model, c.tokens_per_step(), c.k);
        RolloutScratch {
            kc: (0..c.n_layers).map(|_| Buf::new(d * k * tps)).collect(),
            vc: (0..c.n_layers).map(|_| Buf::new(d * k * tps)).collect(),
            x: Buf::new(d * tps),
            n1: Buf::new(d * tps),
            q: Buf::new(d * tps),
            att: Buf::new(d * tps),
            a: Buf::new(d * tps),
            h: Buf::new(d * tps),
            n2: Buf::new(d * tps),
            f1: Buf::new(c.d_ff * tps),
            f1g: Buf::new(c.d_ff * tps),
            f2: Buf::new(d * tps),
            probs: Buf::new(c.n_heads * k * tps * tps),
            ln: LnCache::new(tps),
            tok: Buf::new(d),
            lnf: Buf::new(d),
            zctx: vec![T::ZERO; c.z_dim],
            dz: Buf::new(c.z_dim),
        }
    }

    /// Autoregressive rollout (main Eq. rollout) with a KV cache: from the anchor feature
    /// `z0` (Z), `n ≤ k` steps of actions (M, n) and ŝ displacements (P, n) (ignored by the
    /// observation-only model), writes ẑ_{t'+1..t'+n} into `out` (Z, n). Equal to
    /// [`WorldModel::forward`] with the context set to its own predictions.
    #[allow(clippy::too_many_arguments)]
    pub fn rollout(
        &self,
        p: &Params<'_, T>,
        sc: &mut RolloutScratch<T>,
        z0: &[T],
        actions: &[T],
        s_hat: &[T],
        n: usize,
        out: &mut Vec<T>,
    ) -> Result<(), VerifierError> {
        let c = &self.cfg;
        let (d, tps, zd) = (c.d_model, c.tokens_per_step(), c.z_dim);
        if n > c.k {
            return Err(VerifierError::Shape {
                what: "rollout length (≤ k)",
                expected: c.k,
                got: n,
            });
        }
        if z0.len() != zd {
            return Err(VerifierError::Shape {
                what: "anchor feature",
                expected: zd,
                got: z0.len(),
            });
        }
        if tps == 3 {
            if actions.len() < c.action_dim * n {
                return Err(VerifierError::Shape {
                    what: "rollout actions",
                    expected: c.action_dim * n,
                    got: actions.len(),
                });
            }
            if s_hat.len() < c.proprio_dim * n {
                return Err(VerifierError::Shape {
                    what: "rollout s_hat",
                    expected: c.proprio_dim * n,
                    got: s_hat.len(),
                });
            }
        }
        out.clear();
        sc.zctx.copy_from_slice(z0);
        let ly = &self.layers;
        let emb = p.mat(ly.step_emb.table);
        for i in 0..n {
            // tokens of block i
            {
                let mut x = sc.x.mat_mut(d, tps);
                for j in 0..tps {
                    col_mut(&mut x, j).copy_from_slice(col(emb, i));
                }
            }
            let add_tok = |lin: &Linear, inp: &[T], j: usize, sc: &mut RolloutScratch<T>| {
                lin.forward(
                    p,
                    sc.tok.mat_mut(d, 1),
                    MatRef::from_column_major_slice(inp, inp.len(), 1),
                );
                let t = sc.tok.slice(d).to_vec();
                let mut x = sc.x.mat_mut(d, tps);
                for (o, v) in col_mut(&mut x, j).iter_mut().zip(&t) {
                    *o += *v;
                }
            };
            let zc = sc.zctx.clone();
            add_tok(&ly.z_in, &zc, 0, sc);
            if tps == 3 {
                let (m, pd) = (c.action_dim, c.proprio_dim);
                add_tok(&ly.a_in, &actions[i * m..(i + 1) * m], 1, sc);
                add_tok(&ly.s_in, &s_hat[i * pd..(i + 1) * pd], 2, sc);
            }
            let off = i * tps;
            for (l, block) in ly.blocks.iter().enumerate() {
                let BlockNorm::Plain(norm1) = &block.norm1 else {
                    return Err(VerifierError::Monitor(
                        "world-model blocks have no AdaLN".into(),
                    ));
                };
                let BlockNorm::Plain(norm2) = &block.norm2 else {
                    return Err(VerifierError::Monitor(
                        "world-model blocks have no AdaLN".into(),
                    ));
                };
                norm1.forward(p, &mut sc.ln, sc.n1.mat_mut(d, tps), sc.x.mat(d, tps));
                block
                    .attn
                    .wq
                    .forward(p, sc.q.mat_mut(d, tps), sc.n1.mat(d, tps));
                let cap = sc.kc[l].capacity() / d;
                block.attn.wk.forward(
                    p,
                    sc.kc[l].mat_mut(d, cap).subcols_mut(off, tps),
                    sc.n1.mat(d, tps),
                );
                block.attn.wv.forward(
                    p,
                    sc.vc[l].mat_mut(d, cap).subcols_mut(off, tps),
                    sc.n1.mat(d, tps),
                );
                let tk = off + tps;
                let dims = AttnDims {
                    n_heads: c.n_heads,
                    n_seq: 1,
                    tq: tps,
                    tk,
                };
                attention_forward(
                    sc.att.mat_mut(d, tps),
                    sc.probs.slice_mut(dims.probs_len()),
                    sc.q.mat(d, tps),
                    sc.kc[l].mat(d, tk),
                    sc.vc[l].mat(d, tk),
                    &Mask::None,
                    dims,
                );
                block
                    .attn
                    .wo
                    .forward(p, sc.a.mat_mut(d, tps), sc.att.mat(d, tps));
                {
                    let (x, a) = (sc.x.slice(d * tps), sc.a.slice(d * tps));
                    let h = sc.h.slice_mut(d * tps);
                    for q in 0..d * tps {
                        h[q] = x[q] + a[q];
                    }
                }
                norm2.forward(p, &mut sc.ln, sc.n2.mat_mut(d, tps), sc.h.mat(d, tps));
                block
                    .fc1
                    .forward(p, sc.f1.mat_mut(c.d_ff, tps), sc.n2.mat(d, tps));
                gelu_forward(sc.f1g.mat_mut(c.d_ff, tps), sc.f1.mat(c.d_ff, tps));
                block
                    .fc2
                    .forward(p, sc.f2.mat_mut(d, tps), sc.f1g.mat(c.d_ff, tps));
                {
                    let (h, f) = (sc.h.slice(d * tps), sc.f2.slice(d * tps));
                    let x = sc.x.slice_mut(d * tps);
                    for q in 0..d * tps {
                        x[q] = h[q] + f[q];
                    }
                }
            }
            let last = sc.x.mat(d, tps).subcols(tps - 1, 1);
            ly.ln_f.forward(p, &mut sc.ln, sc.lnf.mat_mut(d, 1), last);
            ly.head.forward(p, sc.dz.mat_mut(zd, 1), sc.lnf.mat(d, 1));
            for (zc, dz) in sc.zctx.iter_mut().zip(sc.dz.slice(zd)) {
                *zc += *dz;
            }
            out.extend_from_slice(&sc.zctx);
        }
        Ok(())
    }

    /// Parameter count.
    pub fn n_params(&self) -> usize {
        self.store.n_params()
    }

    /// Checkpoint bytes with the config as metadata (`model` = "world_model").
    pub fn to_bytes(&self) -> Vec<u8> {
        crate::util::model_to_bytes(&self.store, "world_model", &self.cfg)
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<Self, VerifierError> {
        let (mut m, hash) = crate::util::model_from_bytes(
            bytes,
            "world_model",
            WorldModel::new,
            |m: &mut Self| &mut m.store,
        )?;
        m.version = Some(hash);
        Ok(m)
    }

    /// Sets the version to the hash of the current parameters.
    pub fn freeze(&mut self) -> String {
        let h = content_hash(&self.to_bytes());
        self.version = Some(h.clone());
        h
    }
}
