//! checkvla-policy: the chunked flow-matching policy and everything that samples from it.
//! The guided Euler sampler and the repair rules are generic over a velocity field, so they are
//! tested exactly here; the network that provides the field lives in `model` (prefix encoder,
//! losses) and `expert` (decoupled experts), training in `train`, checkpoints in `checkpoint`,
//! the loop's `ChunkPolicy` seam in `policy`, the frozen-policy feature probe in `probe`.
//!
//! # Architecture (defaults; `PolicyConfig`)
//! - Prefix ("VLM" stand-in), width C = 64, 4 heads: tokens for [instruction; subtask] (hashed
//!   text, `text`), proprio, and up to 16 visible entities (nearest kept, observation order) →
//!   1 transformer block → 4 learned-query attention-pooled tokens F_t (the keyframe features,
//!   `(4, 64)`) appended → gated cross-attention to the bank tokens (+ bank-position
//!   embedding; empty bank = identity) → 1 block → LayerNorm → per-expert-layer K/V
//!   projections, computed once per call and reused by all 10 flow steps.
//! - Experts: mobility (channels 0..3, base-state token) and manipulation (3..M, arm/gripper/
//!   torso-state token); 50 positions patched 5 per token → 1 + 10 tokens each; 3 layers with
//!   per-expert gated AdaLN on u, Q/K/V/out, FFN, time MLP and denoising head; one joint
//!   attention per layer over [prefix; mobility; manipulation] (prefix never queries).
//! - Loss: conditional flow matching, y_u = u A + (1 − u) ε, u ~ U(0, 1), target A − ε,
//!   L = Σ_e mean over expert e's entries, on actions standardised by `ActionNormalizer`.
//!
//! # Deviations from the paper, on purpose
//! - No stop-gradient between prefix and experts: the paper's VLM is pretrained, ours starts
//!   from scratch, so the flow loss trains the prefix jointly. The bank tokens, however, are
//!   constants during training (features recomputed each round, see `train`).
//! - Hard-prefix training: with probability 0.3 a sample shows its first k ≤ 8 rows as clean
//!   actions (no loss there), as the clamped prefix appears at inference; the paper does not
//!   say it trains this way (it calls the clamp an empirical projection).
//! - Exported features are centred by the training-set mean μ_F (stored in the checkpoint):
//!   raw pooled features share a large common component (cosine > 0.95 between frames tens
//!   of ticks apart), which would make the bank's 0.95 similarity filter reject every write.

pub mod checkpoint;
pub mod config;
pub mod detectors;
pub mod encode;
pub mod expert;
pub mod model;
pub mod normalize;
pub mod policy;
pub mod probe;
pub mod relabel;
pub mod resume;
pub mod sampler;
pub mod text;
pub mod train;
mod util;

pub use checkpoint::PolicyCheckpoint;
pub use config::{
    LossWeighting, MobilityFrame, PolicyConfig, PolicyTrainConfig, Prediction, TimeSampling,
};
pub use encode::{encode_observation, ObsInputs};
pub use model::{BankTokens, FlowTarget, ModelActs, PolicyModel};
pub use normalize::ActionNormalizer;
pub use policy::{
    medoid, smooth_mobility, CheckVlaPolicy, ChunkRequest, PolicyRuntimeConfig, PolicyScores,
    PolicyWeights, SampledChunk,
};
pub use probe::{probe_labels, FeatureProbe, ProbeConfig, ProbeSequence};
pub use resume::TrainState;
pub use sampler::{
    integrate, FlowPath, Guidance, GuidanceMode, SamplerConfig, SamplerError, VelocityField,
};
pub use train::{
    chunk_target, fit_normalizer, normalized_actions, train_policy, train_policy_from,
    train_policy_resumable, training_actions, LossHistory, SaveState, TrainProgress,
};

/// Everything this crate can fail with; none of it panics on bad input.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error("invalid policy config: {field} {why}")]
    InvalidConfig {
        field: &'static str,
        why: &'static str,
    },
    #[error("proprio vector has {got} entries, the model expects {expected}")]
    ProprioDim { expected: usize, got: usize },
    #[error(
        "the policy reads a {expected}-ray range scan, the observation has {got}: record \
         observations with `[env] range_scan_rays = {expected}`"
    )]
    RangeScan { expected: usize, got: usize },
    #[error("non-finite {what} in the policy input")]
    NonFinite { what: &'static str },
    #[error("encoded observation does not match the model's input sizes")]
    InputShape,
    #[error("bank tokens have width {got}, the model's d_model is {expected}")]
    BankTokenDim { expected: usize, got: usize },
    #[error("bank has {tokens} tokens, the policy was built for at most {capacity}")]
    BankTooLarge { tokens: usize, capacity: usize },
    #[error("request is ({horizon}, {action_dim}), the model produces ({model_horizon}, {model_action_dim})")]
    RequestShape {
        horizon: usize,
        action_dim: usize,
        model_horizon: usize,
        model_action_dim: usize,
    },
    #[error("sampler error: {0}")]
    Sampler(#[from] SamplerError),
    #[error("memory error: {0}")]
    Memory(#[from] checkvla_memory::MemoryError),
    #[error("checkpoint error: {0}")]
    Checkpoint(#[from] checkvla_nn::CheckpointError),
    #[error("checkpoint sidecar `{path}`: {why}")]
    Sidecar { path: String, why: String },
    #[error("training data: {0}")]
    Data(String),
    #[error("network produced non-finite values")]
    NonFiniteOutput,
    #[error("resuming policy training: {0}")]
    Resume(String),
    #[error("saving the policy training's state: {0}")]
    SaveState(String),
}
