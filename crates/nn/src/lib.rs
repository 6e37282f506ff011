//! checkvla-nn: a small neural-network library on faer with hand-written
//! forward and backward passes (no autodiff), AdamW, seeded initialisation and
//! safetensors checkpoints. It is not a tensor framework: models are written as
//! explicit sequences of layer calls, forward then backward in reverse order.
//!
//! # Conventions
//! - **Layout**: activations are features × tokens, one column per token
//!   (`(C, B*T)`), sequence `b` owning columns `[b*T, (b+1)*T)`. Faer is always
//!   called with `Par::Seq`; parallelism is the caller's (e.g. episodes on rayon,
//!   each with its own activations and gradient slab from [`ParamStore::split_with`]).
//! - **Backward accumulates**: every `backward` adds (`+=`) into parameter
//!   gradients ([`Grads`]) and into `d<input>` buffers; callers zero them
//!   ([`ParamStore::zero_grad`]) once per step.
//! - **Precision**: every layer is generic over [`Scalar`], a small trait on top of
//!   faer's `RealField` implemented for `f32` (deployment) and `f64` (gradient
//!   checks). [`ParamStore::cast`] converts a model's parameters between the two.
//! - **Parameters**: one [`ParamStore`] holds a value slab and a gradient slab;
//!   layers hold [`ParamId`]s into it. Initialisation is explicit and seeded:
//!   [`ParamStore::init`] takes the RNG (e.g. `rand_chacha::ChaCha8Rng`).
//! - **Allocation** happens only in constructors: [`ParamStore::add`], the layers'
//!   `acts(..)` (forward caches and backward scratch sized for a maximum batch;
//!   smaller batches reuse a prefix), [`AdamW::new`], and checkpoint IO.
//!   `forward`, `backward` and [`AdamW::step`] do not allocate.
//!
//! # Building a model
//! ```
//! use checkvla_nn::*;
//! use faer::Mat;
//! use rand::SeedableRng;
//!
//! let mut store = ParamStore::<f32>::new();
//! let cfg = BlockConfig { d_model: 16, n_heads: 2, d_ff: 32, cond_dim: Some(8) };
//! let block = TransformerBlock::new(&mut store, "policy.block0", cfg);
//! store.init(&mut rand_chacha::ChaCha8Rng::seed_from_u64(0));
//!
//! let (n_seq, t) = (2, 5);
//! let mut acts = block.acts::<f32>(n_seq, t, n_seq);
//! let x = Mat::<f32>::from_fn(16, n_seq * t, |i, j| ((i + j) as f32).sin());
//! let u = Mat::<f32>::from_fn(8, n_seq, |i, j| (i * j) as f32 * 0.1);
//! let mut y = Mat::<f32>::zeros(16, n_seq * t);
//! block.forward(&store.params(), &mut acts, y.as_mut(), x.as_ref(), Some(u.as_ref()), &Mask::Causal, n_seq);
//!
//! let dy = Mat::<f32>::from_fn(16, n_seq * t, |_, _| 1.0);
//! let mut dx = Mat::<f32>::zeros(16, n_seq * t);
//! store.zero_grad();
//! let (p, mut g) = store.split();
//! block.backward(&p, &mut g, &mut acts, dx.as_mut(), None, dy.as_ref(), x.as_ref(), Some(u.as_ref()));
//! let mut opt = AdamW::new(AdamWConfig::default(), &store);
//! opt.step(&mut store);
//! let bytes = to_safetensors_bytes(&store, &Default::default());
//! load_safetensors_bytes(&mut store, &bytes).unwrap();
//! ```

pub mod adaln;
pub mod adamw;
pub mod attention;
pub mod block;
pub mod buf;
pub mod checkpoint;
pub mod embedding;
pub mod gated_cross_attn;
pub mod gelu;
pub mod gradcheck;
pub mod layernorm;
pub mod linear;
pub mod loss;
pub mod mask;
pub mod mha;
pub mod params;
pub mod scalar;
pub mod silu;
pub mod simd;
pub mod time_embedding;

pub use adaln::{AdaLn, AdaLnActs};
pub use adamw::{AdamW, AdamWConfig, StepStats};
pub use attention::{attention_backward, attention_forward, AttnDims};
pub use block::{BlockActs, BlockConfig, BlockNorm, TransformerBlock};
pub use buf::{clear_upper_simd_state, gemm, Buf};
pub use checkpoint::{
    content_hash, load_safetensors, load_safetensors_bytes, save_safetensors, to_safetensors_bytes,
    CheckpointError, LoadedCheckpoint,
};
pub use embedding::Embedding;
pub use gated_cross_attn::{GatedCrossAttention, GatedCrossAttnActs, GATE_BIAS_INIT};
pub use gelu::{gelu_backward, gelu_forward};
pub use layernorm::{LayerNorm, LnCache, LN_EPS};
pub use linear::Linear;
pub use loss::{bce_with_logits_loss, huber_loss, mse_loss};
pub use mask::Mask;
pub use mha::{MhaActs, MultiHeadAttention};
pub use params::{Grads, Init, ParamId, ParamStore, Params, TensorInfo};
pub use scalar::{exp_f32, tanh_f32, Scalar};
pub use silu::{silu_backward, silu_forward};
pub use time_embedding::TimeEmbedding;
