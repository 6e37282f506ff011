//! The monitoring encoder φ: an observation (proprio + visible entities) → a feature z_t,
//! LayerNorm-ed so that cosine discrepancies are meaningful. A small set transformer over one
//! proprio token and one token per entity (category by fixed feature hashing), mean-pooled.
//! Trained once by denoising reconstruction (see [`crate::train::train_encoder`]), then frozen;
//! its checkpoint hash is its version. It is not the policy's encoder and shares no weights.

use checkvla_nn::{
    content_hash, gelu_backward, gelu_forward, mse_loss, BlockActs, BlockConfig, Buf, Grads,
    LayerNorm, Linear, LnCache, Mask, ParamStore, Params, Scalar, TransformerBlock,
};
use checkvla_obs::{EntityKind, Observation, Seen};
use faer::prelude::ReborrowMut;
use faer::MatRef;
use rand::Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::error::{bad_config, VerifierError};
use crate::util::{col, col_mut, hash_text, mean_cols, proprio_features};

/// Numeric features of one entity token besides its category code:
/// kind one-hot (2), seen one-hot (3), p_in_base (3), sin/cos yaw (2), 5·half_size (3),
/// state (1), in_gripper (1).
pub const ENTITY_NUMERIC: usize = 15;
/// Reconstruction target of one entity: seen (3), p (3), sin/cos yaw (2), 5·half_size (3),
/// state (1), in_gripper (1).
pub const ENTITY_TARGET: usize = 13;
/// Entity identity given to the decoder's query: kind one-hot (2) + category code.
const QUERY_FIXED: usize = 2;

/// Architecture of φ and its training decoder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EncoderConfig {
    /// C: token width.
    pub d_model: usize,
    pub n_heads: usize,
    /// F: MLP width of the transformer blocks.
    pub d_ff: usize,
    pub n_layers: usize,
    /// Width of z.
    pub z_dim: usize,
    /// P: `Proprio::to_vec` is padded or truncated to this length.
    pub proprio_dim: usize,
    /// Entities beyond this many (in observation order) are ignored.
    pub max_entities: usize,
    /// Width of the fixed hashed category code.
    pub text_dim: usize,
    /// Hidden width of the reconstruction decoder (training only).
    pub decoder_hidden: usize,
}

impl Default for EncoderConfig {
    fn default() -> Self {
        EncoderConfig {
            d_model: 32,
            n_heads: 2,
            d_ff: 64,
            n_layers: 1,
            z_dim: 32,
            proprio_dim: 24,
            max_entities: 24,
            text_dim: 16,
            decoder_hidden: 64,
        }
    }
}

impl EncoderConfig {
    /// A few-thousand-parameter encoder for tests.
    pub fn tiny() -> Self {
        EncoderConfig {
            d_model: 16,
            n_heads: 2,
            d_ff: 32,
            n_layers: 1,
            z_dim: 16,
            proprio_dim: 24,
            max_entities: 8,
            text_dim: 8,
            decoder_hidden: 32,
        }
    }

    pub fn validate(&self) -> Result<(), VerifierError> {
        let bad = |f, p: &str| Err(bad_config("encoder", f, p));
        if self.d_model == 0 || self.n_heads == 0 || self.d_model % self.n_heads != 0 {
            return bad("d_model", "must be a positive multiple of n_heads");
        }
        if self.d_ff == 0 || self.z_dim < 2 || self.proprio_dim == 0 || self.decoder_hidden == 0 {
            return bad(
                "d_ff / z_dim / proprio_dim / decoder_hidden",
                "must be positive (z_dim ≥ 2)",
            );
        }
        Ok(())
    }

    fn entity_in(&self) -> usize {
        ENTITY_NUMERIC + self.text_dim
    }

    fn query_dim(&self) -> usize {
        QUERY_FIXED + self.text_dim
    }
}

/// The layers of φ (ids into the store) plus the training decoder.
#[derive(Debug, Clone)]
struct Layers {
    proprio_in: Linear, // (C, P)
    entity_in: Linear,  // (C, 15 + text)
    blocks: Vec<TransformerBlock>,
    out: Linear, // (Z, C)
    z_norm: LayerNorm,
    dec_p1: Linear, // (Hd, Z)
    dec_p2: Linear, // (P, Hd)
    dec_e1: Linear, // (Hd, Z + 2 + text)
    dec_e2: Linear, // (13, Hd)
}

/// φ with its parameters. `T` is f32 at run time, f64 in gradient checks.
#[derive(Debug, Clone)]
pub struct Encoder<T: Scalar = f32> {
    pub cfg: EncoderConfig,
    pub store: ParamStore<T>,
    layers: Layers,
    /// `sha256:` hash of the checkpoint bytes this encoder was saved as or loaded from.
    pub version: Option<String>,
}

/// One observation tokenised for φ (and its reconstruction targets).
#[derive(Debug, Clone)]
pub struct EncoderInput<T> {
    pub n_entities: usize,
    pub proprio: Vec<T>,        // (P)
    pub entity: Vec<T>,         // (15 + text, E) column-major
    pub query: Vec<T>,          // (2 + text, E)
    pub target_proprio: Vec<T>, // (P)
    pub target_entity: Vec<T>,  // (13, E)
    scratch_text: Vec<f32>,     // (text)
    scratch_proprio: Vec<f32>,  // (P)
}

/// Forward caches and backward scratch of [`Encoder`] for one observation.
#[derive(Debug, Clone)]
pub struct EncoderActs<T> {
    xs: Vec<Buf<T>>, // n_layers + 1 of (C, T)
    blocks: Vec<BlockActs<T>>,
    pool: Buf<T>,   // (C)
    zr: Buf<T>,     // (Z)
    z: Buf<T>,      // (Z)
    ln: LnCache<T>, // (1)
    hp: Buf<T>,     // (Hd)
    hpg: Buf<T>,    // (Hd)
    pred_p: Buf<T>, // (P)
    qin: Buf<T>,    // (Z + Q, E)
    he: Buf<T>,     // (Hd, E)
    heg: Buf<T>,    // (Hd, E)
    pred_e: Buf<T>, // (13, E)
    // backward scratch
    dx_a: Buf<T>,    // (C, T)
    dx_b: Buf<T>,    // (C, T)
    dpool: Buf<T>,   // (C)
    dzr: Buf<T>,     // (Z)
    dz: Buf<T>,      // (Z)
    dh: Buf<T>,      // (Hd, E)
    dhg: Buf<T>,     // (Hd, E)
    dqin: Buf<T>,    // (Z + Q, E)
    dpred_p: Buf<T>, // (P)
    dpred_e: Buf<T>, // (13, E)
    n_tokens: usize,
}

impl<T: Scalar> Encoder<T> {
    /// Registers every tensor (uninitialised until [`Encoder::init`]).
    pub fn new(cfg: EncoderConfig) -> Result<Self, VerifierError> {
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
            proprio_in: Linear::new(&mut s, "encoder.proprio_in", cfg.proprio_dim, c, true),
            entity_in: Linear::new(&mut s, "encoder.entity_in", cfg.entity_in(), c, true),
            blocks: (0..cfg.n_layers)
                .map(|l| TransformerBlock::new(&mut s, &format!("encoder.block{l}"), bc))
                .collect(),
            out: Linear::new(&mut s, "encoder.out", c, cfg.z_dim, true),
            z_norm: LayerNorm::affine_free(cfg.z_dim),
            dec_p1: Linear::new(&mut s, "decoder.p1", cfg.z_dim, cfg.decoder_hidden, true),
            dec_p2: Linear::new(
                &mut s,
                "decoder.p2",
                cfg.decoder_hidden,
                cfg.proprio_dim,
                true,
            ),
            dec_e1: Linear::new(
                &mut s,
                "decoder.e1",
                cfg.z_dim + cfg.query_dim(),
                cfg.decoder_hidden,
                true,
            ),
            dec_e2: Linear::new(
                &mut s,
                "decoder.e2",
                cfg.decoder_hidden,
                ENTITY_TARGET,
                true,
            ),
        };
        Ok(Encoder {
            cfg,
            store: s,
            layers,
            version: None,
        })
    }

    /// Seeded initialisation of every tensor.
    pub fn init(&mut self, rng: &mut impl Rng) {
        self.store.init(rng);
    }

    /// Number of parameters of φ itself (without the training decoder).
    pub fn n_encoder_params(&self) -> usize {
        self.store
            .infos()
            .iter()
            .filter(|i| i.name.starts_with("encoder."))
            .map(|i| i.len)
            .sum()
    }

    /// Caches for one observation.
    pub fn acts(&self) -> EncoderActs<T> {
        let c = &self.cfg;
        let t = 1 + c.max_entities;
        let (d, z, hd, e) = (c.d_model, c.z_dim, c.decoder_hidden, c.max_entities.max(1));
        let q = z + c.query_dim();
        EncoderActs {
            xs: (0..=c.n_layers).map(|_| Buf::new(d * t)).collect(),
            blocks: self.layers.blocks.iter().map(|b| b.acts(1, t, 1)).collect(),
            pool: Buf::new(d),
            zr: Buf::new(z),
            z: Buf::new(z),
            ln: LnCache::new(1),
            hp: Buf::new(hd),
            hpg: Buf::new(hd),
            pred_p: Buf::new(c.proprio_dim),
            qin: Buf::new(q * e),
            he: Buf::new(hd * e),
            heg: Buf::new(hd * e),
            pred_e: Buf::new(ENTITY_TARGET * e),
            dx_a: Buf::new(d * t),
            dx_b: Buf::new(d * t),
            dpool: Buf::new(d),
            dzr: Buf::new(z),
            dz: Buf::new(z),
            dh: Buf::new(hd * e),
            dhg: Buf::new(hd * e),
            dqin: Buf::new(q * e),
            dpred_p: Buf::new(c.proprio_dim),
            dpred_e: Buf::new(ENTITY_TARGET * e),
            n_tokens: 0,
        }
    }

    /// An empty reusable input.
    pub fn new_input(&self) -> EncoderInput<T> {
        EncoderInput {
            n_entities: 0,
            proprio: Vec::new(),
            entity: Vec::new(),
            query: Vec::new(),
            target_proprio: Vec::new(),
            target_entity: Vec::new(),
            scratch_text: vec![0.0; self.cfg.text_dim],
            scratch_proprio: Vec::new(),
        }
    }

    /// Tokenises `obs` into `inp`; with `noise = Some((rng, σ))` the continuous inputs (not the
    /// targets) get N(0, σ²) noise (denoising training).
    pub fn fill_input<R: Rng>(
        &self,
        obs: &Observation,
        inp: &mut EncoderInput<T>,
        mut noise: Option<(&mut R, f64)>,
    ) {
        let c = &self.cfg;
        let td = c.text_dim;
        let mut eps = |noisy: bool| -> f64 {
            match (&mut noise, noisy) {
                (Some((rng, s)), true) if *s > 0.0 => {
                    Normal::new(0.0, *s).map_or(0.0, |n| n.sample(*rng))
                }
                _ => 0.0,
            }
        };
        proprio_features(&obs.proprio, c.proprio_dim, &mut inp.scratch_proprio);
        inp.target_proprio.clear();
        inp.proprio.clear();
        for &v in &inp.scratch_proprio {
            inp.target_proprio.push(T::from_f64(v as f64));
            inp.proprio.push(T::from_f64(v as f64 + eps(true)));
        }
        let n = obs.entities.len().min(c.max_entities);
        inp.n_entities = n;
        inp.entity.clear();
        inp.query.clear();
        inp.target_entity.clear();
        for e in &obs.entities[..n] {
            hash_text(&e.category, td, &mut inp.scratch_text);
            let kind = match e.kind {
                EntityKind::Object => [1.0, 0.0],
                EntityKind::FixturePart => [0.0, 1.0],
            };
            let seen = match e.seen {
                Seen::Head => [1.0, 0.0, 0.0],
                Seen::Wrist => [0.0, 1.0, 0.0],
                Seen::Both => [0.0, 0.0, 1.0],
            };
            let cont = [
                e.p_in_base[0] as f64,
                e.p_in_base[1] as f64,
                e.p_in_base[2] as f64,
                (e.yaw_in_base as f64).sin(),
                (e.yaw_in_base as f64).cos(),
                5.0 * e.half_size[0] as f64,
                5.0 * e.half_size[1] as f64,
                5.0 * e.half_size[2] as f64,
                e.state as f64,
            ];
            let grip = if e.in_gripper { 1.0 } else { 0.0 };
            for v in kind.iter().chain(&seen) {
                inp.entity.push(T::from_f64(*v));
            }
            for v in &cont {
                inp.entity.push(T::from_f64(v + eps(true)));
            }
            inp.entity.push(T::from_f64(grip));
            for v in &inp.scratch_text {
                inp.entity.push(T::from_f64(*v as f64));
            }
            for v in &kind {
                inp.query.push(T::from_f64(*v));
            }
            for v in &inp.scratch_text {
                inp.query.push(T::from_f64(*v as f64));
            }
            for v in seen.iter().chain(&cont) {
                inp.target_entity.push(T::from_f64(*v));
            }
            inp.target_entity.push(T::from_f64(grip));
        }
    }

    /// Forward of φ: writes z (Z) into `acts` and returns it.
    pub fn forward<'a>(
        &self,
        p: &Params<'_, T>,
        acts: &'a mut EncoderActs<T>,
        inp: &EncoderInput<T>,
    ) -> &'a [T] {
        let c = &self.cfg;
        let (d, zd) = (c.d_model, c.z_dim);
        let n_e = inp.n_entities;
        let t = 1 + n_e;
        acts.n_tokens = t;
        {
            let mut x0 = acts.xs[0].mat_mut(d, t);
            let pm = MatRef::from_column_major_slice(&inp.proprio, c.proprio_dim, 1);
            self.layers
                .proprio_in
                .forward(p, x0.rb_mut().subcols_mut(0, 1), pm);
            if n_e > 0 {
                let em = MatRef::from_column_major_slice(&inp.entity, c.entity_in(), n_e);
                self.layers
                    .entity_in
                    .forward(p, x0.rb_mut().subcols_mut(1, n_e), em);
            }
        }
        for (l, block) in self.layers.blocks.iter().enumerate() {
            let (lo, hi) = acts.xs.split_at_mut(l + 1);
            block.forward(
                p,
                &mut acts.blocks[l],
                hi[0].mat_mut(d, t),
                lo[l].mat(d, t),
                None,
                &Mask::None,
                1,
            );
        }
        mean_cols(acts.xs[c.n_layers].mat(d, t), acts.pool.slice_mut(d));
        self.layers
            .out
            .forward(p, acts.zr.mat_mut(zd, 1), acts.pool.mat(d, 1));
        self.layers
            .z_norm
            .forward(p, &mut acts.ln, acts.z.mat_mut(zd, 1), acts.zr.mat(zd, 1));
        acts.z.slice(zd)
    }

    /// Reconstruction loss of the decoder from the z in `acts` (after [`Encoder::forward`]):
    /// mean squared error on the proprio vector plus that on the entity targets.
    pub fn decoder_loss(
        &self,
        p: &Params<'_, T>,
        acts: &mut EncoderActs<T>,
        inp: &EncoderInput<T>,
    ) -> f64 {
        self.decoder_pass(p, None, acts, inp)
    }

    /// Forward + backward of the reconstruction loss; accumulates every gradient. Call after
    /// [`Encoder::forward`] on the same input. Returns the loss.
    pub fn backward(
        &self,
        p: &Params<'_, T>,
        g: &mut Grads<'_, T>,
        acts: &mut EncoderActs<T>,
        inp: &EncoderInput<T>,
    ) -> f64 {
        let loss = self.decoder_pass(p, Some(&mut *g), acts, inp);
        let c = &self.cfg;
        let (d, zd, t) = (c.d_model, c.z_dim, acts.n_tokens);
        // z = LN(zr)
        acts.dzr.slice_mut(zd).fill(T::ZERO);
        self.layers.z_norm.backward(
            p,
            g,
            &acts.ln,
            acts.dzr.mat_mut(zd, 1),
            acts.dz.mat(zd, 1),
            acts.zr.mat(zd, 1),
        );
        acts.dpool.slice_mut(d).fill(T::ZERO);
        self.layers.out.backward(
            p,
            g,
            Some(acts.dpool.mat_mut(d, 1)),
            acts.dzr.mat(zd, 1),
            acts.pool.mat(d, 1),
        );
        // pool = mean over tokens
        let inv_t = T::from_f64(1.0 / t as f64);
        {
            let mut dx = acts.dx_a.mat_mut(d, t);
            let dp = acts.dpool.slice(d);
            for j in 0..t {
                for (o, v) in col_mut(&mut dx, j).iter_mut().zip(dp) {
                    *o = *v * inv_t;
                }
            }
        }
        for l in (0..c.n_layers).rev() {
            acts.dx_b.slice_mut(d * t).fill(T::ZERO);
            let (lo, _) = acts.xs.split_at(l + 1);
            self.layers.blocks[l].backward(
                p,
                g,
                &mut acts.blocks[l],
                acts.dx_b.mat_mut(d, t),
                None,
                acts.dx_a.mat(d, t),
                lo[l].mat(d, t),
                None,
            );
            std::mem::swap(&mut acts.dx_a, &mut acts.dx_b);
        }
        let dx0 = acts.dx_a.mat(d, t);
        let pm = MatRef::from_column_major_slice(&inp.proprio, c.proprio_dim, 1);
        self.layers
            .proprio_in
            .backward(p, g, None, dx0.subcols(0, 1), pm);
        if inp.n_entities > 0 {
            let em = MatRef::from_column_major_slice(&inp.entity, c.entity_in(), inp.n_entities);
            self.layers
                .entity_in
                .backward(p, g, None, dx0.subcols(1, inp.n_entities), em);
        }
        loss
    }

    /// Decoder forward (+ backward into `acts.dz` and the decoder's gradients when `g` is given).
    fn decoder_pass(
        &self,
        p: &Params<'_, T>,
        g: Option<&mut Grads<'_, T>>,
        acts: &mut EncoderActs<T>,
        inp: &EncoderInput<T>,
    ) -> f64 {
        let c = &self.cfg;
        let (zd, hd, pd, qd) = (c.z_dim, c.decoder_hidden, c.proprio_dim, c.query_dim());
        let n_e = inp.n_entities;
        let ly = &self.layers;
        ly.dec_p1
            .forward(p, acts.hp.mat_mut(hd, 1), acts.z.mat(zd, 1));
        gelu_forward(acts.hpg.mat_mut(hd, 1), acts.hp.mat(hd, 1));
        ly.dec_p2
            .forward(p, acts.pred_p.mat_mut(pd, 1), acts.hpg.mat(hd, 1));
        let tp = MatRef::from_column_major_slice(&inp.target_proprio, pd, 1);
        let train = g.is_some();
        let mut loss = mse_loss(
            train.then(|| acts.dpred_p.mat_mut(pd, 1)),
            acts.pred_p.mat(pd, 1),
            tp,
        );
        if n_e > 0 {
            let qn = zd + qd;
            {
                let mut qin = acts.qin.mat_mut(qn, n_e);
                let z = acts.z.slice(zd);
                for j in 0..n_e {
                    let cj = col_mut(&mut qin, j);
                    cj[..zd].copy_from_slice(z);
                    cj[zd..].copy_from_slice(&inp.query[j * qd..(j + 1) * qd]);
                }
            }
            ly.dec_e1
                .forward(p, acts.he.mat_mut(hd, n_e), acts.qin.mat(qn, n_e));
            gelu_forward(acts.heg.mat_mut(hd, n_e), acts.he.mat(hd, n_e));
            ly.dec_e2.forward(
                p,
                acts.pred_e.mat_mut(ENTITY_TARGET, n_e),
                acts.heg.mat(hd, n_e),
            );
            let te = MatRef::from_column_major_slice(&inp.target_entity, ENTITY_TARGET, n_e);
            loss += mse_loss(
                train.then(|| acts.dpred_e.mat_mut(ENTITY_TARGET, n_e)),
                acts.pred_e.mat(ENTITY_TARGET, n_e),
                te,
            );
        }
        let Some(g) = g else { return loss };
        acts.dz.slice_mut(zd).fill(T::ZERO);
        acts.dhg.slice_mut(hd).fill(T::ZERO);
        ly.dec_p2.backward(
            p,
            g,
            Some(acts.dhg.mat_mut(hd, 1)),
            acts.dpred_p.mat(pd, 1),
            acts.hpg.mat(hd, 1),
        );
        acts.dh.slice_mut(hd).fill(T::ZERO);
        gelu_backward(
            acts.dh.mat_mut(hd, 1),
            acts.dhg.mat(hd, 1),
            acts.hp.mat(hd, 1),
        );
        ly.dec_p1.backward(
            p,
            g,
            Some(acts.dz.mat_mut(zd, 1)),
            acts.dh.mat(hd, 1),
            acts.z.mat(zd, 1),
        );
        if n_e > 0 {
            let qn = zd + qd;
            acts.dhg.slice_mut(hd * n_e).fill(T::ZERO);
            ly.dec_e2.backward(
                p,
                g,
                Some(acts.dhg.mat_mut(hd, n_e)),
                acts.dpred_e.mat(ENTITY_TARGET, n_e),
                acts.heg.mat(hd, n_e),
            );
            acts.dh.slice_mut(hd * n_e).fill(T::ZERO);
            gelu_backward(
                acts.dh.mat_mut(hd, n_e),
                acts.dhg.mat(hd, n_e),
                acts.he.mat(hd, n_e),
            );
            acts.dqin.slice_mut(qn * n_e).fill(T::ZERO);
            ly.dec_e1.backward(
                p,
                g,
                Some(acts.dqin.mat_mut(qn, n_e)),
                acts.dh.mat(hd, n_e),
                acts.qin.mat(qn, n_e),
            );
            let dq = acts.dqin.mat(qn, n_e);
            let dz = acts.dz.slice_mut(zd);
            for j in 0..n_e {
                for (o, v) in dz.iter_mut().zip(&col(dq, j)[..zd]) {
                    *o += *v;
                }
            }
        }
        loss
    }

    /// Serialises the parameters with the config as metadata (`model` = "encoder").
    pub fn to_bytes(&self) -> Vec<u8> {
        crate::util::model_to_bytes(&self.store, "encoder", &self.cfg)
    }

    /// Rebuilds an encoder from [`Encoder::to_bytes`] output; `version` is its content hash.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, VerifierError> {
        let (mut m, hash) =
            crate::util::model_from_bytes(bytes, "encoder", Encoder::new, |m: &mut Self| {
                &mut m.store
            })?;
        m.version = Some(hash);
        Ok(m)
    }

    /// Writes the checkpoint; sets and returns the version hash.
    pub fn save(&mut self, path: &std::path::Path) -> Result<String, VerifierError> {
        let bytes = self.to_bytes();
        std::fs::write(path, &bytes).map_err(|source| {
            VerifierError::Checkpoint(checkvla_nn::CheckpointError::Io {
                path: path.to_path_buf(),
                source,
            })
        })?;
        let h = content_hash(&bytes);
        self.version = Some(h.clone());
        Ok(h)
    }

    /// Reads a checkpoint written by [`Encoder::save`].
    pub fn load(path: &std::path::Path) -> Result<Self, VerifierError> {
        let bytes = std::fs::read(path).map_err(|source| {
            VerifierError::Checkpoint(checkvla_nn::CheckpointError::Io {
                path: path.to_path_buf(),
                source,
            })
        })?;
        Self::from_bytes(&bytes)
    }

    /// Freezes: the version is the hash of the current parameters.
    pub fn freeze(&mut self) -> String {
        let h = content_hash(&self.to_bytes());
        self.version = Some(h.clone());
        h
    }
}

/// Run-time φ: the frozen f32 encoder with its own scratch (one per monitor).
#[derive(Debug, Clone)]
pub struct EncoderRunner {
    acts: EncoderActs<f32>,
    inp: EncoderInput<f32>,
}

impl EncoderRunner {
    pub fn new(enc: &Encoder<f32>) -> Self {
        EncoderRunner {
            acts: enc.acts(),
            inp: enc.new_input(),
        }
    }

    /// z_t = φ(o_t) into `out` (length Z).
    pub fn encode(&mut self, enc: &Encoder<f32>, obs: &Observation, out: &mut Vec<f32>) {
        enc.fill_input::<rand_chacha::ChaCha8Rng>(obs, &mut self.inp, None);
        let z = enc.forward(&enc.store.params(), &mut self.acts, &self.inp);
        out.clear();
        out.extend_from_slice(z);
    }
}
