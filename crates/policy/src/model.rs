//! The policy network: a prefix encoder (instruction, proprio, visible entities → one memory-free
//! block → pooled features F_t → gated cross-attention to the keyframe bank → blocks → per-layer
//! prefix K/V) and the decoupled mobility/manipulation experts (see `expert`), with hand-written
//! forward and backward and the conditional flow-matching loss. Not the sampler, not training.
//!
//! Layout: activations are features × tokens (`(C, T)`), one sequence per call (batch 1;
//! training parallelises over samples). Chunks are `(H, M)` row-major in normalised units.
//! Action tokens patch `patch` consecutive positions of one expert's channels:
//! token j of expert e holds `y[j*patch + k, c]` at row `k * ch_e + (c − c0_e)`.
//! The pooled features F_t are read before the memory fusion, so they depend on the
//! observation only (`ChunkPolicy::features` has no bank argument) and the bank never feeds
//! on itself. Gradients flow from the flow loss through the whole prefix (no stop-gradient).

use checkvla_memory::KeyframeBank;
use checkvla_nn::{
    silu_backward, silu_forward, AdaLn, AdaLnActs, BlockActs, BlockConfig, Buf,
    GatedCrossAttention, GatedCrossAttnActs, Grads, Init, LayerNorm, Linear, LnCache, Mask,
    MhaActs, MultiHeadAttention, ParamId, ParamStore, Params, Scalar, TimeEmbedding,
    TransformerBlock,
};
use faer::prelude::{Reborrow, ReborrowMut};

use crate::config::PolicyConfig;
use crate::encode::{entity_dim, ObsInputs};
use crate::expert::{ExpertSplit, JointActs, JointBlock, N_EXPERTS};
use crate::util::{add_assign, col, col_mut, copy, fill_zero};
use crate::PolicyError;

/// Memory tokens the prefix reads: bank entries' pooled tokens, one column per token.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BankTokens {
    /// `(C, S)` column-major (= `(S, C)` row-major, entry after entry).
    pub tokens: Vec<f32>,
    /// Bank position (0 = oldest) of each token, `(S)`.
    pub positions: Vec<usize>,
}

impl BankTokens {
    pub fn empty() -> Self {
        Self::default()
    }
    pub fn len(&self) -> usize {
        self.positions.len()
    }
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }
    /// Reads every entry of `bank` (its `token_dim` must equal the model's `d_model`).
    pub fn from_bank(bank: &KeyframeBank, d_model: usize) -> Result<Self, PolicyError> {
        if !bank.is_empty() && bank.token_dim() != d_model {
            return Err(PolicyError::BankTokenDim {
                expected: d_model,
                got: bank.token_dim(),
            });
        }
        let mut out = Self::empty();
        for e in bank.read() {
            out.push_entry(e.position, e.tokens, d_model)?;
        }
        Ok(out)
    }
    /// Appends one entry's `(tokens, C)` row-major tokens at bank position `position`.
    pub fn push_entry(
        &mut self,
        position: usize,
        tokens: &[f32],
        d_model: usize,
    ) -> Result<(), PolicyError> {
        if d_model == 0 || tokens.len() % d_model != 0 {
            return Err(PolicyError::BankTokenDim {
                expected: d_model,
                got: tokens.len(),
            });
        }
        if tokens.iter().any(|x| !x.is_finite()) {
            return Err(PolicyError::NonFinite { what: "bank token" });
        }
        self.tokens.extend_from_slice(tokens);
        self.positions
            .extend(std::iter::repeat_n(position, tokens.len() / d_model));
        Ok(())
    }
}

/// One expert's input embeddings, flow-time MLP, output norm and denoising head.
#[derive(Clone, Debug)]
pub struct ExpertIo {
    /// First action channel and channel count of this expert.
    pub c0: usize,
    pub channels: usize,
    /// Range of the proprio vector that is this expert's state token.
    pub state_range: std::ops::Range<usize>,
    pub state_in: Linear,  // (C, state_e)
    pub action_in: Linear, // (C, patch * ch_e)
    pub pos: ParamId,      // (C, n_tok) position embedding of the action tokens
    pub time1: Linear,     // (C, time_dim)
    pub time2: Linear,     // (C, C)
    pub norm_out: AdaLn,   // ungated
    pub head: Linear,      // (patch * ch_e, C)
}

/// The whole network; parameters live in a [`ParamStore`] under `policy.*`.
#[derive(Clone, Debug)]
pub struct PolicyModel {
    pub cfg: PolicyConfig,
    pub text_in: Linear,    // (C, 2 text_dim)
    pub proprio_in: Linear, // (C, P)
    pub entity_in: Linear,  // (C, entity_dim)
    pub pre_blocks: Vec<TransformerBlock>,
    pub pool_queries: ParamId, // (C, n_pool)
    pub pool_attn: MultiHeadAttention,
    pub bank_pos: ParamId, // (C, max_bank_entries)
    pub memory: GatedCrossAttention,
    pub post_blocks: Vec<TransformerBlock>,
    pub prefix_norm: LayerNorm,
    pub prefix_k: Vec<Linear>, // per expert layer (C, C)
    pub prefix_v: Vec<Linear>, // per expert layer (C, C)
    pub experts: [ExpertIo; N_EXPERTS],
    pub blocks: Vec<JointBlock>,
    pub time_emb: TimeEmbedding,
}

impl PolicyModel {
    /// Registers every tensor in `store` (values stay zero until `store.init`).
    pub fn new<T: Scalar>(
        store: &mut ParamStore<T>,
        cfg: &PolicyConfig,
    ) -> Result<Self, PolicyError> {
        cfg.validate()?;
        let c = cfg.d_model;
        let bc = BlockConfig {
            d_model: c,
            n_heads: cfg.n_heads,
            d_ff: cfg.d_ff,
            cond_dim: None,
        };
        let text_in = Linear::new(store, "policy.prefix.text_in", 2 * cfg.text_dim, c, true);
        let proprio_in = Linear::new(
            store,
            "policy.prefix.proprio_in",
            cfg.prefix_proprio_dim(),
            c,
            true,
        );
        let entity_in = Linear::new(store, "policy.prefix.entity_in", entity_dim(cfg), c, true);
        let pre_blocks = (0..cfg.prefix_pre_layers)
            .map(|i| TransformerBlock::new(store, &format!("policy.prefix.pre{i}"), bc))
            .collect();
        let pool_queries = store.add(
            "policy.prefix.pool_queries",
            &[c, cfg.pooled_tokens],
            Init::Normal { std: 1.0 },
            false,
        );
        let pool_attn = MultiHeadAttention::new(store, "policy.prefix.pool", c, c, cfg.n_heads);
        let bank_pos = store.add(
            "policy.prefix.bank_pos",
            &[c, cfg.max_bank_entries],
            Init::Normal { std: 0.02 },
            false,
        );
        let memory = GatedCrossAttention::new(store, "policy.prefix.memory", c, c, cfg.n_heads);
        let post_blocks = (0..cfg.prefix_post_layers)
            .map(|i| TransformerBlock::new(store, &format!("policy.prefix.post{i}"), bc))
            .collect();
        let prefix_norm = LayerNorm::new(store, "policy.prefix.norm", c);
        let prefix_k = (0..cfg.expert_layers)
            .map(|l| Linear::new(store, &format!("policy.prefix.k{l}"), c, c, true))
            .collect();
        let prefix_v = (0..cfg.expert_layers)
            .map(|l| Linear::new(store, &format!("policy.prefix.v{l}"), c, c, true))
            .collect();
        let n_tok = cfg.action_tokens();
        let io = |store: &mut ParamStore<T>,
                  name: &str,
                  c0: usize,
                  ch: usize,
                  sr: std::ops::Range<usize>| {
            let n = format!("policy.{name}");
            ExpertIo {
                c0,
                channels: ch,
                state_in: Linear::new(store, &format!("{n}.state_in"), sr.len(), c, true),
                action_in: Linear::new(store, &format!("{n}.action_in"), cfg.patch * ch, c, true),
                pos: store.add(
                    &format!("{n}.pos"),
                    &[c, n_tok],
                    Init::Normal { std: 0.02 },
                    false,
                ),
                time1: Linear::new(store, &format!("{n}.time1"), cfg.time_dim, c, true),
                time2: Linear::new(store, &format!("{n}.time2"), c, c, true),
                norm_out: AdaLn::new(store, &format!("{n}.norm_out"), c, c, false),
                head: Linear::new(store, &format!("{n}.head"), c, cfg.patch * ch, true),
                state_range: sr,
            }
        };
        let mob = io(
            store,
            "mob",
            0,
            cfg.mobility_channels,
            0..cfg.base_state_dim,
        );
        let man = io(
            store,
            "man",
            cfg.mobility_channels,
            cfg.manip_channels(),
            cfg.base_state_dim..cfg.state_dim(),
        );
        let blocks = (0..cfg.expert_layers)
            .map(|l| {
                JointBlock::new(
                    store,
                    &format!("policy.expert{l}"),
                    c,
                    cfg.n_heads,
                    cfg.d_ff,
                )
            })
            .collect();
        Ok(Self {
            cfg: cfg.clone(),
            text_in,
            proprio_in,
            entity_in,
            pre_blocks,
            pool_queries,
            pool_attn,
            bank_pos,
            memory,
            post_blocks,
            prefix_norm,
            prefix_k,
            prefix_v,
            experts: [mob, man],
            blocks,
            time_emb: TimeEmbedding::new(cfg.time_dim),
        })
    }

    /// Token layout of the experts: one state token then H / patch action tokens each.
    pub fn split(&self) -> ExpertSplit {
        let t = 1 + self.cfg.action_tokens();
        ExpertSplit { len: [t, t] }
    }

    /// Largest prefix length: instruction, proprio, entities, pooled tokens.
    pub fn max_prefix_tokens(&self) -> usize {
        2 + self.cfg.max_entities + self.cfg.pooled_tokens
    }

    /// Expert caches for `batch` flow states sampled together under one prefix of up to
    /// `tp` tokens (batch 1: the training and single-draw layout).
    pub fn expert_acts<T: Scalar>(&self, tp: usize, batch: usize) -> ExpertActs<T> {
        let cfg = &self.cfg;
        let c = cfg.d_model;
        let one = self.split();
        let split = ExpertSplit {
            len: one.len.map(|l| l * batch),
        };
        let ta = split.total();
        let n_tok = cfg.action_tokens() * batch;
        let pc = |e: usize| cfg.patch * self.experts[e].channels;
        ExpertActs {
            batch,
            time_memo: TimeMemo::default(),
            temb: Buf::new(cfg.time_dim),
            t1: Buf::new(c * N_EXPERTS),
            t1s: Buf::new(c * N_EXPERTS),
            cond: Buf::new(c * N_EXPERTS),
            sin: [0, 1].map(|e| Buf::new(self.experts[e].state_range.len())),
            ain: [0, 1].map(|e| Buf::new(pc(e) * n_tok)),
            zs: (0..=cfg.expert_layers).map(|_| Buf::new(c * ta)).collect(),
            blocks: self
                .blocks
                .iter()
                .map(|b| b.acts_batch(one, tp, batch))
                .collect(),
            ada_out: [0, 1].map(|e| self.experts[e].norm_out.acts(split.len[e], 1)),
            zo: Buf::new(c * ta),
            vout: [0, 1].map(|e| Buf::new(pc(e) * n_tok)),
            dza: Buf::new(c * ta),
            dzb: Buf::new(c * ta),
            dzo: Buf::new(c * ta),
            dcond: Buf::new(c * N_EXPERTS),
            dt1s: Buf::new(c * N_EXPERTS),
            dt1: Buf::new(c * N_EXPERTS),
            dvout: [0, 1].map(|e| Buf::new(pc(e) * n_tok)),
            out_gain: 1.0,
        }
    }

    /// Caches for one call reading up to `max_mem_tokens` bank tokens.
    pub fn acts<T: Scalar>(&self, max_mem_tokens: usize) -> ModelActs<T> {
        let cfg = &self.cfg;
        let c = cfg.d_model;
        let tp0 = 2 + cfg.max_entities;
        let tp = self.max_prefix_tokens();
        let s = max_mem_tokens.max(1);
        let prefix = PrefixActs {
            tp0: 0,
            tp: 0,
            n_mem: 0,
            max_mem: max_mem_tokens,
            text: Buf::new(2 * cfg.text_dim),
            prop: Buf::new(cfg.prefix_proprio_dim()),
            ent: Buf::new(entity_dim(cfg) * cfg.max_entities.max(1)),
            xs: (0..=cfg.prefix_pre_layers)
                .map(|_| Buf::new(c * tp0))
                .collect(),
            pre: self.pre_blocks.iter().map(|b| b.acts(1, tp0, 1)).collect(),
            pool: self.pool_attn.acts(1, cfg.pooled_tokens, tp0),
            xc: Buf::new(c * tp),
            mem: Buf::new(c * s),
            mem_positions: Vec::with_capacity(s),
            gca: self.memory.acts(1, tp, s),
            ys: (0..=cfg.prefix_post_layers)
                .map(|_| Buf::new(c * tp))
                .collect(),
            post: self.post_blocks.iter().map(|b| b.acts(1, tp, 1)).collect(),
            ln: LnCache::new(tp),
            xp: Buf::new(c * tp),
            kp: (0..cfg.expert_layers).map(|_| Buf::new(c * tp)).collect(),
            vp: (0..cfg.expert_layers).map(|_| Buf::new(c * tp)).collect(),
            dkp: (0..cfg.expert_layers).map(|_| Buf::new(c * tp)).collect(),
            dvp: (0..cfg.expert_layers).map(|_| Buf::new(c * tp)).collect(),
            dxp: Buf::new(c * tp),
            da: Buf::new(c * tp),
            db: Buf::new(c * tp),
            dpf: Buf::new(c * cfg.pooled_tokens),
            dpq: Buf::new(c * cfg.pooled_tokens),
            dmem: Buf::new(c * s),
        };
        let expert = self.expert_acts(tp, 1);
        let n = cfg.horizon * cfg.action_dim;
        ModelActs {
            prefix,
            expert,
            y: vec![T::ZERO; n],
            v: vec![T::ZERO; n],
            dv: vec![T::ZERO; n],
        }
    }

    /// Prefix up to the pooled features F_t (no memory): fills `xs`, `xc[:, ..tp0 + n_pool]`.
    pub fn features_forward<T: Scalar>(
        &self,
        p: &Params<'_, T>,
        pa: &mut PrefixActs<T>,
        inputs: &ObsInputs,
    ) -> Result<(), PolicyError> {
        let cfg = &self.cfg;
        let c = cfg.d_model;
        let ed = entity_dim(cfg);
        if inputs.text.len() != 2 * cfg.text_dim
            || inputs.proprio.len() != cfg.prefix_proprio_dim()
            || inputs.n_entities > cfg.max_entities
            || inputs.entities.len() != inputs.n_entities * ed
        {
            return Err(PolicyError::InputShape);
        }
        let ne = inputs.n_entities;
        let tp0 = 2 + ne;
        pa.tp0 = tp0;
        pa.tp = tp0 + cfg.pooled_tokens;
        fill_from(pa.text.slice_mut(inputs.text.len()), &inputs.text);
        fill_from(pa.prop.slice_mut(inputs.proprio.len()), &inputs.proprio);
        fill_from(pa.ent.slice_mut(inputs.entities.len()), &inputs.entities);
        {
            let mut x0 = pa.xs[0].mat_mut(c, tp0);
            self.text_in.forward(
                p,
                x0.rb_mut().subcols_mut(0, 1),
                pa.text.mat(2 * cfg.text_dim, 1),
            );
            self.proprio_in.forward(
                p,
                x0.rb_mut().subcols_mut(1, 1),
                pa.prop.mat(cfg.prefix_proprio_dim(), 1),
            );
            if ne > 0 {
                self.entity_in
                    .forward(p, x0.rb_mut().subcols_mut(2, ne), pa.ent.mat(ed, ne));
            }
        }
        for (i, b) in self.pre_blocks.iter().enumerate() {
            let (lo, hi) = pa.xs.split_at_mut(i + 1);
            b.forward(
                p,
                &mut pa.pre[i],
                hi[0].mat_mut(c, tp0),
                lo[i].mat(c, tp0),
                None,
                &Mask::None,
                1,
            );
        }
        let x1 = pa.xs[cfg.prefix_pre_layers].mat(c, tp0);
        let mut xc = pa.xc.mat_mut(c, pa.tp);
        copy(xc.rb_mut().subcols_mut(0, tp0), x1);
        self.pool_attn.forward_cross(
            p,
            &mut pa.pool,
            xc.rb_mut().subcols_mut(tp0, cfg.pooled_tokens),
            p.mat(self.pool_queries),
            x1,
            &Mask::None,
            1,
        );
        Ok(())
    }

    /// The whole prefix: features, memory fusion, blocks, per-layer K/V. Zeroes `dkp`/`dvp`.
    pub fn prefix_forward<T: Scalar>(
        &self,
        p: &Params<'_, T>,
        pa: &mut PrefixActs<T>,
        inputs: &ObsInputs,
        bank: &BankTokens,
    ) -> Result<(), PolicyError> {
        let cfg = &self.cfg;
        let c = cfg.d_model;
        let s = bank.len();
        if bank.tokens.len() != s * c {
            return Err(PolicyError::BankTokenDim {
                expected: c,
                got: bank.tokens.len() / s.max(1),
            });
        }
        if s > pa.max_mem {
            return Err(PolicyError::BankTooLarge {
                tokens: s,
                capacity: pa.max_mem,
            });
        }
        self.features_forward(p, pa, inputs)?;
        let tp = pa.tp;
        pa.n_mem = s;
        pa.mem_positions.clear();
        pa.mem_positions.extend(
            bank.positions
                .iter()
                .map(|&q| q.min(cfg.max_bank_entries - 1)),
        );
        {
            let pos = p.mat(self.bank_pos);
            let mut mem = pa.mem.mat_mut(c, s);
            for j in 0..s {
                let pj = col(pos, bank.positions[j].min(cfg.max_bank_entries - 1));
                let m = col_mut(&mut mem, j);
                for i in 0..c {
                    m[i] = T::from_f64(bank.tokens[j * c + i] as f64) + pj[i];
                }
            }
        }
        self.memory.forward(
            p,
            &mut pa.gca,
            pa.ys[0].mat_mut(c, tp),
            pa.xc.mat(c, tp),
            pa.mem.mat(c, s),
            &Mask::None,
            1,
        );
        for (i, b) in self.post_blocks.iter().enumerate() {
            let (lo, hi) = pa.ys.split_at_mut(i + 1);
            b.forward(
                p,
                &mut pa.post[i],
                hi[0].mat_mut(c, tp),
                lo[i].mat(c, tp),
                None,
                &Mask::None,
                1,
            );
        }
        self.prefix_norm.forward(
            p,
            &mut pa.ln,
            pa.xp.mat_mut(c, tp),
            pa.ys[cfg.prefix_post_layers].mat(c, tp),
        );
        for l in 0..cfg.expert_layers {
            self.prefix_k[l].forward(p, pa.kp[l].mat_mut(c, tp), pa.xp.mat(c, tp));
            self.prefix_v[l].forward(p, pa.vp[l].mat_mut(c, tp), pa.xp.mat(c, tp));
            fill_zero(pa.dkp[l].mat_mut(c, tp));
            fill_zero(pa.dvp[l].mat_mut(c, tp));
        }
        Ok(())
    }

    /// Velocity v_θ(y, u) of both experts given a prefix computed by [`Self::prefix_forward`].
    ///
    /// y, v: (H, M) row-major; proprio: (P)
    #[allow(clippy::too_many_arguments)]
    pub fn expert_forward<T: Scalar>(
        &self,
        p: &Params<'_, T>,
        pa: &PrefixActs<T>,
        ea: &mut ExpertActs<T>,
        proprio: &[T],
        y: &[T],
        u: T,
        v: &mut [T],
    ) {
        self.expert_forward_batch(p, pa, ea, proprio, &[y], u, &mut [v]);
    }

    /// [`Self::expert_forward`] of B = `ys.len()` flow states at the same flow time under the
    /// same prefix, in one pass (`ea` from [`Self::expert_acts`] with batch B; B > 1 is
    /// inference only). Each state's velocity is what a forward of that state alone computes:
    /// attention runs per state; every other layer acts column by column.
    #[allow(clippy::too_many_arguments)]
    pub fn expert_forward_batch<T: Scalar>(
        &self,
        p: &Params<'_, T>,
        pa: &PrefixActs<T>,
        ea: &mut ExpertActs<T>,
        proprio: &[T],
        ys: &[&[T]],
        u: T,
        vs: &mut [&mut [T]],
    ) {
        let cfg = &self.cfg;
        let (c, td, n_tok, m) = (
            cfg.d_model,
            cfg.time_dim,
            cfg.action_tokens(),
            cfg.action_dim,
        );
        let batch = ys.len();
        assert_eq!(batch, ea.batch, "expert caches built for another batch");
        assert_eq!(vs.len(), batch, "one velocity buffer per flow state");
        let one = self.split();
        let split = ExpertSplit {
            len: one.len.map(|l| l * batch),
        };
        let ta = split.total();
        let tp = pa.tp;
        let gain = cfg.prediction.sample_gain(u.to_f64()).map(T::from_f64);
        ea.out_gain = gain.map_or(1.0, |s| s.to_f64());
        let key = u.to_f64().to_bits();
        if !self.restore_time(ea, key) {
            self.time_emb.forward(ea.temb.mat_mut(td, 1), &[u]);
            for e in 0..N_EXPERTS {
                let x = &self.experts[e];
                let mut t1 = ea.t1.mat_mut(c, N_EXPERTS);
                x.time1
                    .forward(p, t1.rb_mut().subcols_mut(e, 1), ea.temb.mat(td, 1));
                let mut t1s = ea.t1s.mat_mut(c, N_EXPERTS);
                silu_forward(t1s.rb_mut().subcols_mut(e, 1), t1.rb().subcols(e, 1));
                let mut cond = ea.cond.mat_mut(c, N_EXPERTS);
                x.time2
                    .forward(p, cond.rb_mut().subcols_mut(e, 1), t1s.rb().subcols(e, 1));
            }
            for (l, b) in self.blocks.iter().enumerate() {
                b.modulate(p, &mut ea.blocks[l], ea.cond.mat(c, N_EXPERTS));
            }
            for e in 0..N_EXPERTS {
                let cond = ea.cond.mat(c, N_EXPERTS);
                self.experts[e]
                    .norm_out
                    .modulate(p, &mut ea.ada_out[e], cond.subcols(e, 1));
            }
            self.store_time(ea, key);
        }
        for e in 0..N_EXPERTS {
            let x = &self.experts[e];
            let te = one.len[e];
            let off = split.off(e);
            // inputs: the state token (the same for every flow state) and the action patches
            let sr = x.state_range.clone();
            ea.sin[e]
                .slice_mut(sr.len())
                .copy_from_slice(&proprio[sr.clone()]);
            let pc = cfg.patch * x.channels;
            {
                let a = ea.ain[e].slice_mut(pc * n_tok * batch);
                for (b, y) in ys.iter().enumerate() {
                    let a = &mut a[b * pc * n_tok..(b + 1) * pc * n_tok];
                    for j in 0..n_tok {
                        for k in 0..cfg.patch {
                            let h = j * cfg.patch + k;
                            for ch in 0..x.channels {
                                a[j * pc + k * x.channels + ch] = y[h * m + x.c0 + ch];
                            }
                        }
                    }
                }
            }
            let mut z0 = ea.zs[0].mat_mut(c, ta);
            x.state_in.forward(
                p,
                z0.rb_mut().subcols_mut(off, 1),
                ea.sin[e].mat(sr.len(), 1),
            );
            for b in 1..batch {
                let (first, rest) = z0.rb_mut().split_at_col_mut(off + b * te);
                copy(rest.subcols_mut(0, 1), first.rb().subcols(off, 1));
            }
            let pos = p.mat(x.pos);
            for b in 0..batch {
                let mut zt = z0.rb_mut().subcols_mut(off + b * te + 1, n_tok);
                x.action_in.forward(
                    p,
                    zt.rb_mut(),
                    ea.ain[e].mat(pc, n_tok * batch).subcols(b * n_tok, n_tok),
                );
                add_assign(zt, pos);
            }
        }
        for (l, b) in self.blocks.iter().enumerate() {
            let (lo, hi) = ea.zs.split_at_mut(l + 1);
            b.forward_premodulated(
                p,
                &mut ea.blocks[l],
                hi[0].mat_mut(c, ta),
                lo[l].mat(c, ta),
                pa.kp[l].mat(c, tp),
                pa.vp[l].mat(c, tp),
                split,
                batch,
            );
        }
        let zl = ea.zs[cfg.expert_layers].mat(c, ta);
        for e in 0..N_EXPERTS {
            let x = &self.experts[e];
            let (off, te) = (split.off(e), split.len[e]);
            let te1 = one.len[e];
            let mut zo = ea.zo.mat_mut(c, ta);
            x.norm_out.apply(
                &mut ea.ada_out[e],
                zo.rb_mut().subcols_mut(off, te),
                zl.subcols(off, te),
                1,
            );
            let pc = cfg.patch * x.channels;
            for (b, v) in vs.iter_mut().enumerate() {
                x.head.forward(
                    p,
                    ea.vout[e].mat_mut(pc, n_tok),
                    zo.rb().subcols(off + b * te1 + 1, n_tok),
                );
                let o = ea.vout[e].slice(pc * n_tok);
                let y = ys[b];
                for j in 0..n_tok {
                    for k in 0..cfg.patch {
                        let h = j * cfg.patch + k;
                        for ch in 0..x.channels {
                            let (i, out) = (h * m + x.c0 + ch, o[j * pc + k * x.channels + ch]);
                            v[i] = match gain {
                                Some(s) => (out - y[i]) * s,
                                None => out,
                            };
                        }
                    }
                }
            }
        }
    }

    /// Visits every buffer that depends on the flow time alone (the conditioning and all
    /// AdaLN modulations), in a fixed order.
    fn for_each_time_buffer<T: Scalar>(&self, ea: &mut ExpertActs<T>, mut f: impl FnMut(&mut [T])) {
        let c = self.cfg.d_model;
        f(ea.cond.slice_mut(c * N_EXPERTS));
        for (b, acts) in self.blocks.iter().zip(ea.blocks.iter_mut()) {
            for buf in b.modulations_mut(acts) {
                f(buf);
            }
        }
        for e in 0..N_EXPERTS {
            f(self.experts[e]
                .norm_out
                .modulation_mut(&mut ea.ada_out[e], 1));
        }
    }

    /// Restores the time-dependent buffers of flow time `key` from the memo; false if absent
    /// (or the memo is off).
    fn restore_time<T: Scalar>(&self, ea: &mut ExpertActs<T>, key: u64) -> bool {
        if !ea.time_memo.enabled {
            return false;
        }
        let Some(i) = ea.time_memo.entries.iter().position(|(k, _)| *k == key) else {
            return false;
        };
        let stored = std::mem::take(&mut ea.time_memo.entries[i].1);
        let mut at = 0;
        self.for_each_time_buffer(ea, |buf| {
            buf.copy_from_slice(&stored[at..at + buf.len()]);
            at += buf.len();
        });
        ea.time_memo.entries[i].1 = stored;
        true
    }

    /// Stores the time-dependent buffers under `key` (when the memo is on and not full).
    fn store_time<T: Scalar>(&self, ea: &mut ExpertActs<T>, key: u64) {
        if !ea.time_memo.enabled || ea.time_memo.entries.len() >= TimeMemo::<T>::MAX_ENTRIES {
            return;
        }
        let mut stored = Vec::new();
        self.for_each_time_buffer(ea, |buf| stored.extend_from_slice(buf));
        ea.time_memo.entries.push((key, stored));
    }

    /// Backward of [`Self::expert_forward`] from `dv` (H, M): accumulates parameter gradients
    /// and the prefix K/V gradients `pa.dkp`, `pa.dvp`.
    pub fn expert_backward<T: Scalar>(
        &self,
        p: &Params<'_, T>,
        g: &mut Grads<'_, T>,
        pa: &mut PrefixActs<T>,
        ea: &mut ExpertActs<T>,
        dv: &[T],
    ) {
        let cfg = &self.cfg;
        let (c, td, n_tok, m) = (
            cfg.d_model,
            cfg.time_dim,
            cfg.action_tokens(),
            cfg.action_dim,
        );
        let split = self.split();
        let ta = split.total();
        let tp = pa.tp;
        // dv/d(head) of the last forward: 1 (velocity) or the sample gain
        let gain = T::from_f64(ea.out_gain);
        fill_zero(ea.dzo.mat_mut(c, ta));
        fill_zero(ea.dza.mat_mut(c, ta));
        fill_zero(ea.dcond.mat_mut(c, N_EXPERTS));
        let zl = ea.zs[cfg.expert_layers].mat(c, ta);
        for e in 0..N_EXPERTS {
            let x = &self.experts[e];
            let (off, te) = (split.off(e), split.len[e]);
            let pc = cfg.patch * x.channels;
            {
                let d = ea.dvout[e].slice_mut(pc * n_tok);
                for j in 0..n_tok {
                    for k in 0..cfg.patch {
                        let h = j * cfg.patch + k;
                        for ch in 0..x.channels {
                            d[j * pc + k * x.channels + ch] = dv[h * m + x.c0 + ch] * gain;
                        }
                    }
                }
            }
            let mut dzo = ea.dzo.mat_mut(c, ta);
            x.head.backward(
                p,
                g,
                Some(dzo.rb_mut().subcols_mut(off + 1, n_tok)),
                ea.dvout[e].mat(pc, n_tok),
                ea.zo.mat(c, ta).subcols(off + 1, n_tok),
            );
            let mut dcond = ea.dcond.mat_mut(c, N_EXPERTS);
            x.norm_out.backward(
                p,
                g,
                &mut ea.ada_out[e],
                ea.dza.mat_mut(c, ta).subcols_mut(off, te),
                Some(dcond.rb_mut().subcols_mut(e, 1)),
                dzo.rb().subcols(off, te),
                None,
                zl.subcols(off, te),
                ea.cond.mat(c, N_EXPERTS).subcols(e, 1),
            );
        }
        for l in (0..cfg.expert_layers).rev() {
            fill_zero(ea.dzb.mat_mut(c, ta));
            self.blocks[l].backward(
                p,
                g,
                &mut ea.blocks[l],
                ea.dzb.mat_mut(c, ta),
                ea.dcond.mat_mut(c, N_EXPERTS),
                pa.dkp[l].mat_mut(c, tp),
                pa.dvp[l].mat_mut(c, tp),
                ea.dza.mat(c, ta),
                ea.zs[l].mat(c, ta),
                ea.cond.mat(c, N_EXPERTS),
                split,
            );
            std::mem::swap(&mut ea.dza, &mut ea.dzb);
        }
        let dz0 = ea.dza.mat(c, ta);
        fill_zero(ea.dt1s.mat_mut(c, N_EXPERTS));
        fill_zero(ea.dt1.mat_mut(c, N_EXPERTS));
        for e in 0..N_EXPERTS {
            let x = &self.experts[e];
            let off = split.off(e);
            let pc = cfg.patch * x.channels;
            let sl = x.state_range.len();
            x.state_in
                .backward(p, g, None, dz0.subcols(off, 1), ea.sin[e].mat(sl, 1));
            let dzt = dz0.subcols(off + 1, n_tok);
            x.action_in
                .backward(p, g, None, dzt, ea.ain[e].mat(pc, n_tok));
            add_assign(g.mat_mut(x.pos), dzt);
            let mut dt1s = ea.dt1s.mat_mut(c, N_EXPERTS);
            x.time2.backward(
                p,
                g,
                Some(dt1s.rb_mut().subcols_mut(e, 1)),
                ea.dcond.mat(c, N_EXPERTS).subcols(e, 1),
                ea.t1s.mat(c, N_EXPERTS).subcols(e, 1),
            );
            let mut dt1 = ea.dt1.mat_mut(c, N_EXPERTS);
            silu_backward(
                dt1.rb_mut().subcols_mut(e, 1),
                dt1s.rb().subcols(e, 1),
                ea.t1.mat(c, N_EXPERTS).subcols(e, 1),
            );
            x.time1
                .backward(p, g, None, dt1.rb().subcols(e, 1), ea.temb.mat(td, 1));
        }
    }

    /// Backward of [`Self::prefix_forward`] from the accumulated `pa.dkp`, `pa.dvp`.
    pub fn prefix_backward<T: Scalar>(
        &self,
        p: &Params<'_, T>,
        g: &mut Grads<'_, T>,
        pa: &mut PrefixActs<T>,
    ) {
        let cfg = &self.cfg;
        let c = cfg.d_model;
        let (tp0, tp, s, np) = (pa.tp0, pa.tp, pa.n_mem, cfg.pooled_tokens);
        fill_zero(pa.dxp.mat_mut(c, tp));
        for l in 0..cfg.expert_layers {
            self.prefix_k[l].backward(
                p,
                g,
                Some(pa.dxp.mat_mut(c, tp)),
                pa.dkp[l].mat(c, tp),
                pa.xp.mat(c, tp),
            );
            self.prefix_v[l].backward(
                p,
                g,
                Some(pa.dxp.mat_mut(c, tp)),
                pa.dvp[l].mat(c, tp),
                pa.xp.mat(c, tp),
            );
        }
        fill_zero(pa.da.mat_mut(c, tp));
        self.prefix_norm.backward(
            p,
            g,
            &pa.ln,
            pa.da.mat_mut(c, tp),
            pa.dxp.mat(c, tp),
            pa.ys[cfg.prefix_post_layers].mat(c, tp),
        );
        for i in (0..cfg.prefix_post_layers).rev() {
            fill_zero(pa.db.mat_mut(c, tp));
            self.post_blocks[i].backward(
                p,
                g,
                &mut pa.post[i],
                pa.db.mat_mut(c, tp),
                None,
                pa.da.mat(c, tp),
                pa.ys[i].mat(c, tp),
                None,
            );
            std::mem::swap(&mut pa.da, &mut pa.db);
        }
        // memory fusion: da = d(GCA output) -> db = d(xc)
        fill_zero(pa.db.mat_mut(c, tp));
        fill_zero(pa.dmem.mat_mut(c, s));
        self.memory.backward(
            p,
            g,
            &mut pa.gca,
            pa.db.mat_mut(c, tp),
            (s > 0).then(|| pa.dmem.mat_mut(c, s)),
            pa.da.mat(c, tp),
            pa.xc.mat(c, tp),
            pa.mem.mat(c, s),
        );
        if s > 0 {
            let positions = &pa.mem_positions;
            let dmem = pa.dmem.mat(c, s);
            let mut dpos = g.mat_mut(self.bank_pos);
            for (j, &pj) in positions.iter().enumerate().take(s) {
                let d = col(dmem, j);
                let dp = col_mut(&mut dpos, pj);
                for i in 0..c {
                    dp[i] += d[i];
                }
            }
        }
        // pooled tokens: F = Attn(queries, X1)
        copy(pa.dpf.mat_mut(c, np), pa.db.mat(c, tp).subcols(tp0, np));
        fill_zero(pa.dpq.mat_mut(c, np));
        {
            let x1 = pa.xs[cfg.prefix_pre_layers].mat(c, tp0);
            let mut db = pa.db.mat_mut(c, tp);
            self.pool_attn.backward_cross(
                p,
                g,
                &mut pa.pool,
                Some(pa.dpq.mat_mut(c, np)),
                Some(db.rb_mut().subcols_mut(0, tp0)),
                pa.dpf.mat(c, np),
                p.mat(self.pool_queries),
                x1,
            );
        }
        add_assign(g.mat_mut(self.pool_queries), pa.dpq.mat(c, np));
        // memory-free blocks: gradient at X1 is db[:, ..tp0]
        copy(pa.da.mat_mut(c, tp0), pa.db.mat(c, tp).subcols(0, tp0));
        for i in (0..cfg.prefix_pre_layers).rev() {
            fill_zero(pa.db.mat_mut(c, tp0));
            self.pre_blocks[i].backward(
                p,
                g,
                &mut pa.pre[i],
                pa.db.mat_mut(c, tp0),
                None,
                pa.da.mat(c, tp0),
                pa.xs[i].mat(c, tp0),
                None,
            );
            std::mem::swap(&mut pa.da, &mut pa.db);
        }
        let dx0 = pa.da.mat(c, tp0);
        let ed = entity_dim(cfg);
        self.text_in.backward(
            p,
            g,
            None,
            dx0.subcols(0, 1),
            pa.text.mat(2 * cfg.text_dim, 1),
        );
        self.proprio_in.backward(
            p,
            g,
            None,
            dx0.subcols(1, 1),
            pa.prop.mat(cfg.prefix_proprio_dim(), 1),
        );
        let ne = tp0 - 2;
        if ne > 0 {
            self.entity_in
                .backward(p, g, None, dx0.subcols(2, ne), pa.ent.mat(ed, ne));
        }
    }

    /// Conditional flow-matching loss of one sample (paper Eqs. S1–S2):
    /// y_u = u A + (1 − u) ε, target A − ε, L = Σ_e mean_{(h,m) ∈ e, h ≥ k} (v_θ − (A − ε))²,
    /// where the first k = `clean_rows` rows of y are the clean actions (as the hard prefix
    /// presents them at inference) and carry no loss. With `g`, runs the backward pass and
    /// accumulates gradients.
    #[allow(clippy::too_many_arguments)]
    pub fn flow_loss<T: Scalar>(
        &self,
        p: &Params<'_, T>,
        g: Option<&mut Grads<'_, T>>,
        acts: &mut ModelActs<T>,
        inputs: &ObsInputs,
        bank: &BankTokens,
        target: &FlowTarget<'_>,
    ) -> Result<f64, PolicyError> {
        self.flow_loss_multi(p, g, acts, inputs, bank, std::slice::from_ref(target))
    }

    /// The sum of [`Self::flow_loss`] over several flow samples (u, ε, clean rows) of the same
    /// observation and bank: the prefix is encoded once, each sample runs the experts forward
    /// and backward, and the prefix backward runs once on the accumulated K/V gradients. Equal
    /// (up to summation order) to calling `flow_loss` per target, at a fraction of the cost.
    #[allow(clippy::too_many_arguments)]
    pub fn flow_loss_multi<T: Scalar>(
        &self,
        p: &Params<'_, T>,
        g: Option<&mut Grads<'_, T>>,
        acts: &mut ModelActs<T>,
        inputs: &ObsInputs,
        bank: &BankTokens,
        targets: &[FlowTarget<'_>],
    ) -> Result<f64, PolicyError> {
        self.flow_loss_by_channel(p, g, acts, inputs, bank, targets, None)
    }

    /// [`Self::flow_loss_multi`], which also adds each action channel's share to `channels`
    /// (length M) when given: per target, the channel's weighted squared velocity error
    /// averaged over its loss-bearing positions. An expert's term of the loss is the mean of
    /// its channels' values, so the returned loss equals Σ_e mean_{m ∈ e} channels[m] (up to
    /// rounding) when `channels` starts at zero.
    #[allow(clippy::too_many_arguments)]
    pub fn flow_loss_by_channel<T: Scalar>(
        &self,
        p: &Params<'_, T>,
        mut g: Option<&mut Grads<'_, T>>,
        acts: &mut ModelActs<T>,
        inputs: &ObsInputs,
        bank: &BankTokens,
        targets: &[FlowTarget<'_>],
        mut channels: Option<&mut [f64]>,
    ) -> Result<f64, PolicyError> {
        let cfg = &self.cfg;
        if channels.as_ref().is_some_and(|c| c.len() != cfg.action_dim) {
            return Err(PolicyError::InputShape);
        }
        let (h, m) = (cfg.horizon, cfg.action_dim);
        if targets.is_empty()
            || targets
                .iter()
                .any(|t| t.actions.len() != h * m || t.noise.len() != h * m || t.clean_rows >= h)
        {
            return Err(PolicyError::InputShape);
        }
        self.prefix_forward(p, &mut acts.prefix, inputs, bank)?;
        let proprio: Vec<T> = inputs
            .proprio
            .iter()
            .map(|&x| T::from_f64(x as f64))
            .collect();
        let mut loss = 0.0;
        for target in targets {
            let FlowTarget {
                actions,
                noise,
                u,
                clean_rows,
                weight,
            } = *target;
            let weight = weight as f64;
            let ut = T::from_f64(u as f64);
            for i in 0..h * m {
                let (a, e) = (T::from_f64(actions[i] as f64), T::from_f64(noise[i] as f64));
                acts.y[i] = if i < clean_rows * m {
                    a
                } else {
                    ut * a + (T::ONE - ut) * e
                };
            }
            let ModelActs {
                prefix,
                expert,
                y,
                v,
                dv,
            } = acts;
            self.expert_forward(p, prefix, expert, &proprio, y, ut, v);
            dv[..clean_rows * m].fill(T::ZERO);
            for x in &self.experts {
                let n = ((h - clean_rows) * x.channels) as f64;
                for hh in clean_rows..h {
                    for ch in x.c0..x.c0 + x.channels {
                        let i = hh * m + ch;
                        let target = actions[i] as f64 - noise[i] as f64;
                        let d = v[i].to_f64() - target;
                        loss += weight * d * d / n;
                        dv[i] = T::from_f64(2.0 * weight * d / n);
                        if let Some(c) = channels.as_deref_mut() {
                            c[ch] += weight * d * d / (h - clean_rows) as f64;
                        }
                    }
                }
            }
            if let Some(g) = g.as_deref_mut() {
                self.expert_backward(p, g, prefix, expert, dv);
            }
        }
        if let Some(g) = g {
            self.prefix_backward(p, g, &mut acts.prefix);
        }
        Ok(loss)
    }
}

/// What one flow-matching sample regresses: `(H, M)` normalised actions A and noise ε,
/// flow time u, and the number of leading rows presented clean (hard-prefix training).
#[derive(Clone, Copy, Debug)]
pub struct FlowTarget<'a> {
    pub actions: &'a [f32],
    pub noise: &'a [f32],
    pub u: f32,
    pub clean_rows: usize,
    /// Factor on this sample's loss (1: the plain velocity loss; see `LossWeighting`).
    pub weight: f32,
}

/// Prefix caches of one call (see [`PolicyModel::prefix_forward`]).
#[derive(Clone, Debug)]
pub struct PrefixActs<T> {
    /// Tokens before pooling (2 + entities) and after (+ pooled).
    pub tp0: usize,
    pub tp: usize,
    pub n_mem: usize,
    pub max_mem: usize,
    pub text: Buf<T>,    // (2 text_dim, 1)
    pub prop: Buf<T>,    // (P, 1)
    pub ent: Buf<T>,     // (entity_dim, E)
    pub xs: Vec<Buf<T>>, // pre_layers + 1 of (C, Tp0): embeddings, then block outputs
    pub pre: Vec<BlockActs<T>>,
    pub pool: MhaActs<T>,
    pub xc: Buf<T>,                // (C, Tp) [X1, F]
    pub mem: Buf<T>,               // (C, S) bank tokens + position embedding
    pub mem_positions: Vec<usize>, // (S) clamped positions, for backward
    pub gca: GatedCrossAttnActs<T>,
    pub ys: Vec<Buf<T>>, // post_layers + 1 of (C, Tp): fused, then block outputs
    pub post: Vec<BlockActs<T>>,
    pub ln: LnCache<T>,
    pub xp: Buf<T>,       // (C, Tp) normalised prefix
    pub kp: Vec<Buf<T>>,  // per expert layer (C, Tp)
    pub vp: Vec<Buf<T>>,  // per expert layer (C, Tp)
    pub dkp: Vec<Buf<T>>, // per expert layer (C, Tp), accumulated by expert_backward
    pub dvp: Vec<Buf<T>>, // per expert layer (C, Tp)
    pub dxp: Buf<T>,      // (C, Tp) scratch
    pub da: Buf<T>,       // (C, Tp) scratch
    pub db: Buf<T>,       // (C, Tp) scratch
    pub dpf: Buf<T>,      // (C, n_pool) scratch
    pub dpq: Buf<T>,      // (C, n_pool) scratch
    pub dmem: Buf<T>,     // (C, S) scratch
}

impl<T: Scalar> PrefixActs<T> {
    /// The pooled features F of the last forward, `(n_pool, C)` row-major, as f32.
    pub fn features(&self, d_model: usize, n_pool: usize, out: &mut Vec<f32>) {
        out.clear();
        let f = self.xc.mat(d_model, self.tp).subcols(self.tp0, n_pool);
        for j in 0..n_pool {
            out.extend(col(f, j).iter().map(|x| x.to_f64() as f32));
        }
    }
}

/// Expert caches of one velocity evaluation (see [`PolicyModel::expert_forward`]).
#[derive(Clone, Debug)]
pub struct ExpertActs<T> {
    /// Flow states one forward takes (see [`PolicyModel::expert_forward_batch`]).
    pub batch: usize,
    /// Inference only: the time-dependent buffers of each flow time seen (the Euler grid
    /// repeats every call). Off by default; training needs `temb`, `t1`, `t1s` of every
    /// forward, which a memo hit does not recompute.
    pub time_memo: TimeMemo<T>,
    pub temb: Buf<T>,             // (time_dim, 1)
    pub t1: Buf<T>,               // (C, 2) time MLP hidden per expert
    pub t1s: Buf<T>,              // (C, 2) SiLU(t1)
    pub cond: Buf<T>,             // (C, 2) AdaLN conditioning per expert
    pub sin: [Buf<T>; N_EXPERTS], // (state_e, 1)
    pub ain: [Buf<T>; N_EXPERTS], // (patch ch_e, n_tok)
    pub zs: Vec<Buf<T>>,          // layers + 1 of (C, Ta)
    pub blocks: Vec<JointActs<T>>,
    pub ada_out: [AdaLnActs<T>; N_EXPERTS],
    pub zo: Buf<T>,                 // (C, Ta) output norms
    pub vout: [Buf<T>; N_EXPERTS],  // (patch ch_e, n_tok) head outputs
    pub dza: Buf<T>,                // (C, Ta) scratch
    pub dzb: Buf<T>,                // (C, Ta) scratch
    pub dzo: Buf<T>,                // (C, Ta) scratch
    pub dcond: Buf<T>,              // (C, 2) scratch
    pub dt1s: Buf<T>,               // (C, 2) scratch
    pub dt1: Buf<T>,                // (C, 2) scratch
    pub dvout: [Buf<T>; N_EXPERTS], // (patch ch_e, n_tok) scratch
    /// dv/d(head output) of the last forward: 1, or the sample gain (`Prediction::Sample`).
    pub out_gain: f64,
}

/// The memo of [`ExpertActs::time_memo`]: flow time (f64 bits) → the conditioning and every
/// AdaLN modulation at that time. Bit for bit what a forward computes (same parameters, same
/// input), so it is only for fixed parameters (inference).
#[derive(Clone, Debug, Default)]
pub struct TimeMemo<T> {
    pub enabled: bool,
    entries: Vec<(u64, Vec<T>)>,
}

impl<T> TimeMemo<T> {
    /// At most this many flow times are stored (the sampler uses `flow_steps` of them).
    pub const MAX_ENTRIES: usize = 128;

    /// An enabled, empty memo.
    pub fn on() -> Self {
        Self {
            enabled: true,
            entries: Vec::new(),
        }
    }

    /// Flow times stored.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }
}

/// All caches of one policy call.
#[derive(Clone, Debug)]
pub struct ModelActs<T> {
    pub prefix: PrefixActs<T>,
    pub expert: ExpertActs<T>,
    pub y: Vec<T>,  // (H, M) flow state
    pub v: Vec<T>,  // (H, M) velocity
    pub dv: Vec<T>, // (H, M) scratch
}

fn fill_from<T: Scalar>(dst: &mut [T], src: &[f32]) {
    for (d, s) in dst.iter_mut().zip(src) {
        *d = T::from_f64(*s as f64);
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::config::Prediction;
    use checkvla_nn::gradcheck::{check_gradient, Tolerance};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    pub(crate) fn tiny_config() -> PolicyConfig {
        PolicyConfig {
            d_model: 8,
            n_heads: 2,
            d_ff: 12,
            prefix_pre_layers: 1,
            prefix_post_layers: 1,
            expert_layers: 2,
            text_dim: 4,
            category_dim: 3,
            max_entities: 3,
            proprio_dim: 5,
            base_state_dim: 2,
            horizon: 4,
            action_dim: 3,
            mobility_channels: 1,
            patch: 2,
            pooled_tokens: 2,
            max_bank_entries: 2,
            time_dim: 4,
            cumulative_channels: Vec::new(),
            prediction: Prediction::Velocity,
            range_scan_rays: 0,
            mobility_frame: Default::default(),
            mobility_anchor_m: 0.0,
            mobility_anchor_place: false,
            hand_anchor_reach_m: 0.0,
            hand_anchor_parts: Vec::new(),
            hand_anchor_feedback: false,
            hand_anchor_wait_drive: false,
            hand_anchor_torso: false,
            hand_anchor_place: Vec::new(),
            roll_anchor_reach_m: 0.0,
            position_frequencies: 0,
            hide_odometry: false,
            target_slots: 0,
            near_field_scales_m: Vec::new(),
            host_frame: false,
            scene_dropout: 0.0,
        }
    }

    fn random_inputs(cfg: &PolicyConfig, n_ent: usize, rng: &mut ChaCha8Rng) -> ObsInputs {
        let mut r = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.gen_range(-1.0..1.0)).collect() };
        ObsInputs {
            text: r(2 * cfg.text_dim),
            proprio: r(cfg.prefix_proprio_dim()),
            entities: r(n_ent * entity_dim(cfg)),
            n_entities: n_ent,
        }
    }

    fn check_whole_model(bank_entries: usize, clean_rows: usize) {
        check_whole_model_with(bank_entries, clean_rows, Prediction::Velocity, 0.37, 1.0);
    }

    fn check_whole_model_with(
        bank_entries: usize,
        clean_rows: usize,
        prediction: Prediction,
        u: f32,
        weight: f32,
    ) {
        check_whole_model_of(
            PolicyConfig {
                prediction,
                ..tiny_config()
            },
            bank_entries,
            clean_rows,
            u,
            weight,
        );
    }

    fn check_whole_model_of(
        cfg: PolicyConfig,
        bank_entries: usize,
        clean_rows: usize,
        u: f32,
        weight: f32,
    ) {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut store = ParamStore::<f64>::new();
        let model = PolicyModel::new(&mut store, &cfg).unwrap();
        store.init(&mut rng);
        for v in store.values_mut() {
            *v += rng.gen_range(-0.25..0.25);
        }
        let inputs = random_inputs(&cfg, 2, &mut rng);
        let mut bank = BankTokens::empty();
        for e in 0..bank_entries {
            let toks: Vec<f32> = (0..2 * cfg.d_model)
                .map(|_| rng.gen_range(-1.0..1.0))
                .collect();
            bank.push_entry(e, &toks, cfg.d_model).unwrap();
        }
        let n = cfg.horizon * cfg.action_dim;
        let actions: Vec<f32> = (0..n).map(|_| rng.gen_range(-1.0..1.0)).collect();
        let noise: Vec<f32> = (0..n).map(|_| rng.gen_range(-1.0..1.0)).collect();
        let target = FlowTarget {
            actions: &actions,
            noise: &noise,
            u,
            clean_rows,
            weight,
        };
        let mut acts = model.acts::<f64>(8);
        store.zero_grad();
        {
            let (p, mut g) = store.split();
            model
                .flow_loss(&p, Some(&mut g), &mut acts, &inputs, &bank, &target)
                .unwrap();
        }
        let analytic = store.grads().to_vec();
        assert!(analytic.iter().any(|g| g.abs() > 1e-6));
        let tol = Tolerance::default();
        let res = check_gradient(
            "policy parameters",
            &mut store,
            |s| s.values_mut(),
            &analytic,
            |s| {
                model
                    .flow_loss(&s.params(), None, &mut acts, &inputs, &bank, &target)
                    .unwrap()
            },
            tol,
        );
        if let Err(msg) = res {
            // name the first failing tensor
            let mut store2 = store.clone();
            let mut worst = String::new();
            for info in store.infos() {
                let r = info.offset..info.offset + info.len;
                let a = &analytic[r.clone()];
                let mut acts2 = model.acts::<f64>(8);
                let rr = r.clone();
                if let Err(m) = check_gradient(
                    &info.name,
                    &mut store2,
                    move |s| &mut s.values_mut()[rr.clone()],
                    a,
                    |s| {
                        model
                            .flow_loss(&s.params(), None, &mut acts2, &inputs, &bank, &target)
                            .unwrap()
                    },
                    tol,
                ) {
                    worst = m;
                    break;
                }
            }
            panic!("{msg}\nfirst failing tensor: {worst}");
        }
    }

    #[test]
    fn whole_policy_backward_matches_finite_differences_with_a_bank() {
        check_whole_model(3, 0); // 3 entries > max_bank_entries = 2: positions are clamped
        check_whole_model(1, 1); // one clean hard-prefix row
    }

    #[test]
    fn a_prefix_that_reads_a_range_scan_passes_the_gradient_check() {
        // the scan widens the prefix's proprio token input; the experts' state tokens still
        // read the proprio vector alone
        let cfg = PolicyConfig {
            range_scan_rays: 3,
            ..tiny_config()
        };
        check_whole_model_of(cfg, 1, 0, 0.37, 1.0);
    }

    #[test]
    fn sample_prediction_backward_matches_finite_differences() {
        // unclamped and clamped (1 - u < SAMPLE_MIN_GAP) sample gain, a weighted loss
        check_whole_model_with(1, 0, Prediction::Sample, 0.37, 0.4);
        check_whole_model_with(2, 1, Prediction::Sample, 0.98, 1.0);
    }

    #[test]
    fn sample_prediction_maps_the_head_output_to_the_velocity_toward_it() {
        // v = (Â − y) / (1 − u): one Euler step of length 1 − u from y lands on the head's
        // output, whatever y is.
        let cfg = PolicyConfig {
            prediction: Prediction::Sample,
            ..tiny_config()
        };
        let vel = PolicyConfig {
            prediction: Prediction::Velocity,
            ..tiny_config()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut store = ParamStore::<f64>::new();
        let model = PolicyModel::new(&mut store, &cfg).unwrap();
        store.init(&mut rng);
        let mut store_v = ParamStore::<f64>::new();
        let model_v = PolicyModel::new(&mut store_v, &vel).unwrap();
        store_v.values_mut().copy_from_slice(store.values());
        let inputs = random_inputs(&cfg, 2, &mut rng);
        let bank = BankTokens::empty();
        let n = cfg.horizon * cfg.action_dim;
        let proprio: Vec<f64> = inputs.proprio.iter().map(|&x| x as f64).collect();
        let u = 0.3;
        let mut heads = Vec::new();
        for trial in 0..2 {
            let y: Vec<f64> = (0..n).map(|_| rng.gen_range(-1.0..1.0)).collect();
            let (mut v, mut o) = (vec![0.0; n], vec![0.0; n]);
            let mut acts = model.acts::<f64>(2);
            model
                .prefix_forward(&store.params(), &mut acts.prefix, &inputs, &bank)
                .unwrap();
            model.expert_forward(
                &store.params(),
                &acts.prefix,
                &mut acts.expert,
                &proprio,
                &y,
                u,
                &mut v,
            );
            let mut acts_v = model_v.acts::<f64>(2);
            let pv = store_v.params();
            model_v
                .prefix_forward(&pv, &mut acts_v.prefix, &inputs, &bank)
                .unwrap();
            model_v.expert_forward(
                &pv,
                &acts_v.prefix,
                &mut acts_v.expert,
                &proprio,
                &y,
                u,
                &mut o,
            );
            let landed: Vec<f64> = (0..n).map(|i| y[i] + (1.0 - u) * v[i]).collect();
            for i in 0..n {
                assert!((landed[i] - o[i]).abs() < 1e-12, "trial {trial} entry {i}");
            }
            heads.push(o);
        }
        // the head output depends on y (it is a denoiser), but v is not the head output
        assert!(heads[0]
            .iter()
            .zip(&heads[1])
            .any(|(a, b)| (a - b).abs() > 1e-6));
    }

    #[test]
    fn shared_prefix_flow_samples_equal_the_sum_of_single_ones() {
        let cfg = tiny_config();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut store = ParamStore::<f64>::new();
        let model = PolicyModel::new(&mut store, &cfg).unwrap();
        store.init(&mut rng);
        let inputs = random_inputs(&cfg, 2, &mut rng);
        let mut bank = BankTokens::empty();
        let toks: Vec<f32> = (0..2 * cfg.d_model)
            .map(|_| rng.gen_range(-1.0..1.0))
            .collect();
        bank.push_entry(0, &toks, cfg.d_model).unwrap();
        let n = cfg.horizon * cfg.action_dim;
        let actions: Vec<f32> = (0..n).map(|_| rng.gen_range(-1.0..1.0)).collect();
        let noises: Vec<Vec<f32>> = (0..3)
            .map(|_| (0..n).map(|_| rng.gen_range(-1.0..1.0)).collect())
            .collect();
        let targets: Vec<FlowTarget> = noises
            .iter()
            .zip([(0.1, 0), (0.6, 1), (0.95, 0)])
            .map(|(noise, (u, clean_rows))| FlowTarget {
                actions: &actions,
                noise,
                u,
                clean_rows,
                weight: 1.0,
            })
            .collect();
        let mut acts = model.acts::<f64>(8);
        store.zero_grad();
        let mut single = 0.0;
        for t in &targets {
            let (p, mut g) = store.split();
            single += model
                .flow_loss(&p, Some(&mut g), &mut acts, &inputs, &bank, t)
                .unwrap();
        }
        let g_single = store.grads().to_vec();
        store.zero_grad();
        let multi = {
            let (p, mut g) = store.split();
            model
                .flow_loss_multi(&p, Some(&mut g), &mut acts, &inputs, &bank, &targets)
                .unwrap()
        };
        assert!((single - multi).abs() < 1e-12, "{single} vs {multi}");
        let g_multi = store.grads();
        let scale = g_single.iter().fold(0.0f64, |a, g| a.max(g.abs()));
        assert!(scale > 1e-6);
        for (a, b) in g_single.iter().zip(g_multi) {
            assert!((a - b).abs() <= 1e-10 * scale, "{a} vs {b}");
        }
        assert!(model
            .flow_loss_multi(&store.params(), None, &mut acts, &inputs, &bank, &[])
            .is_err());
    }

    #[test]
    fn whole_policy_backward_matches_finite_differences_with_an_empty_bank() {
        check_whole_model(0, 0);
    }

    #[test]
    fn empty_bank_leaves_the_prefix_unfused_and_a_bank_changes_it() {
        let cfg = tiny_config();
        let mut store = ParamStore::<f64>::new();
        let model = PolicyModel::new(&mut store, &cfg).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        store.init(&mut rng);
        let inputs = random_inputs(&cfg, 1, &mut rng);
        let mut acts = model.acts::<f64>(4);
        let p = store.params();
        let pa = &mut acts.prefix;
        model
            .prefix_forward(&p, pa, &inputs, &BankTokens::empty())
            .unwrap();
        let n = cfg.d_model * pa.tp;
        assert_eq!(pa.ys[0].slice(n), pa.xc.slice(n));
        let unfused = pa.xp.slice(n).to_vec();
        let mut bank = BankTokens::empty();
        bank.push_entry(0, &[0.5; 16], cfg.d_model).unwrap();
        model.prefix_forward(&p, pa, &inputs, &bank).unwrap();
        assert_ne!(pa.xp.slice(n), &unfused[..]);
        let too_big = BankTokens {
            tokens: vec![0.0; 5 * cfg.d_model],
            positions: vec![0; 5],
        };
        assert!(model.prefix_forward(&p, pa, &inputs, &too_big).is_err());
    }

    #[test]
    fn prefix_tokens_do_not_depend_on_the_flow_state() {
        let cfg = tiny_config();
        let mut store = ParamStore::<f32>::new();
        let model = PolicyModel::new(&mut store, &cfg).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        store.init(&mut rng);
        let inputs = random_inputs(&cfg, 3, &mut rng);
        let mut acts = model.acts::<f32>(4);
        let p = store.params();
        model
            .prefix_forward(&p, &mut acts.prefix, &inputs, &BankTokens::empty())
            .unwrap();
        let kp0 = acts.prefix.kp[0]
            .slice(cfg.d_model * acts.prefix.tp)
            .to_vec();
        let y = vec![0.5f32; 12];
        let mut v = vec![0.0f32; 12];
        let ModelActs { prefix, expert, .. } = &mut acts;
        model.expert_forward(&p, prefix, expert, &inputs.proprio, &y, 0.3, &mut v);
        assert_eq!(kp0, prefix.kp[0].slice(cfg.d_model * prefix.tp));
        assert!(v.iter().all(|x| x.is_finite()));
    }

    /// A batched expert pass gives each flow state the velocity of its own single pass, and
    /// the flow-time memo gives what recomputing the conditioning gives.
    #[test]
    fn batched_and_memoised_expert_passes_equal_single_passes() {
        let cfg = tiny_config();
        let mut store = ParamStore::<f32>::new();
        let model = PolicyModel::new(&mut store, &cfg).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        store.init(&mut rng);
        for v in store.values_mut() {
            *v += rng.gen_range(-0.3..0.3);
        }
        let inputs = random_inputs(&cfg, 2, &mut rng);
        let mut acts = model.acts::<f32>(4);
        let p = store.params();
        let mut bank = BankTokens::empty();
        let toks: Vec<f32> = (0..2 * cfg.d_model)
            .map(|_| rng.gen_range(-1.0..1.0))
            .collect();
        bank.push_entry(0, &toks, cfg.d_model).unwrap();
        model
            .prefix_forward(&p, &mut acts.prefix, &inputs, &bank)
            .unwrap();
        let n = cfg.horizon * cfg.action_dim;
        let ys: Vec<Vec<f32>> = (0..3)
            .map(|_| (0..n).map(|_| rng.gen_range(-2.0..2.0)).collect())
            .collect();
        let ModelActs { prefix, expert, .. } = &mut acts;
        for u in [0.0f32, 0.4, 0.9] {
            let singles: Vec<Vec<f32>> = ys
                .iter()
                .map(|y| {
                    let mut v = vec![0.0f32; n];
                    model.expert_forward(&p, prefix, expert, &inputs.proprio, y, u, &mut v);
                    v
                })
                .collect();
            // a different state in between: the batch must not see it
            let mut scratch = vec![0.0f32; n];
            model.expert_forward(
                &p,
                prefix,
                expert,
                &inputs.proprio,
                &ys[0],
                0.77,
                &mut scratch,
            );
            let mut batched = model.expert_acts::<f32>(model.max_prefix_tokens(), ys.len());
            batched.time_memo = TimeMemo::on();
            for _repeat in 0..2 {
                let y_refs: Vec<&[f32]> = ys.iter().map(|y| &y[..]).collect();
                let mut out = vec![vec![0.0f32; n]; ys.len()];
                let mut v_refs: Vec<&mut [f32]> = out.iter_mut().map(|v| &mut v[..]).collect();
                model.expert_forward_batch(
                    &p,
                    prefix,
                    &mut batched,
                    &inputs.proprio,
                    &y_refs,
                    u,
                    &mut v_refs,
                );
                for (b, (got, want)) in out.iter().zip(&singles).enumerate() {
                    for (g, w) in got.iter().zip(want) {
                        assert!(
                            (g - w).abs() <= 1e-5 * (1.0 + w.abs()),
                            "state {b} at u {u}: batched {g} against single {w}"
                        );
                    }
                }
            }
            // the second repeat above restored the conditioning from the memo
            assert!(batched.time_memo.len() == 1);
        }
    }
}
