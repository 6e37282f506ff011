//! `PolicyConfig`: the network's architecture and I/O sizes (CPU-sized, see DESIGN.md §5), and
//! `PolicyTrainConfig`: the training run. Pure data with validation; no model code here.

use serde::{Deserialize, Serialize};

use crate::PolicyError;

/// Architecture of the flow-matching policy. `Default` is the CPU-sized configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyConfig {
    /// C: token width of prefix and experts; also the pooled feature token width.
    pub d_model: usize,
    pub n_heads: usize,
    /// Hidden width of every MLP.
    pub d_ff: usize,
    /// Prefix blocks before the pooled features F_t are read (memory-free).
    pub prefix_pre_layers: usize,
    /// Prefix blocks after the gated cross-attention to the keyframe bank.
    pub prefix_post_layers: usize,
    /// N: expert blocks (each: per-expert AdaLN/QKV/out/FFN around one joint attention).
    pub expert_layers: usize,
    /// Width of each hashed text embedding (instruction and subtask prompt).
    pub text_dim: usize,
    /// Width of the hashed embedding of an entity's category name.
    pub category_dim: usize,
    /// At most this many visible entities become tokens (the nearest to the base are kept).
    pub max_entities: usize,
    /// Length of `Proprio::to_vec`; 0 = taken from the demonstrations by `train_policy`.
    pub proprio_dim: usize,
    /// Leading proprio entries that are base state (base_vel 3, odom x, y, sin, cos = 7);
    /// the rest is arm/gripper/torso state for the manipulation expert.
    pub base_state_dim: usize,
    /// H.
    pub horizon: usize,
    /// M.
    pub action_dim: usize,
    /// Channels `0..mobility_channels` are the mobility expert's, the rest manipulation's.
    pub mobility_channels: usize,
    /// Consecutive chunk positions per action token (H must be a multiple).
    pub patch: usize,
    /// Pooled feature tokens F_t (= the bank's tokens_per_keyframe).
    pub pooled_tokens: usize,
    /// Bank positions with their own learned embedding (later positions share the last).
    pub max_bank_entries: usize,
    /// Width of the sinusoidal flow-time embedding.
    pub time_dim: usize,
    /// Action channels the flow model sees as scaled running sums over the chunk (where the
    /// rate command has taken the robot by each position) instead of per-tick values; see
    /// `ActionNormalizer`. Ascending, each < action_dim. Empty: every channel per tick.
    pub cumulative_channels: Vec<usize>,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        Self {
            d_model: 64,
            n_heads: 4,
            d_ff: 128,
            prefix_pre_layers: 1,
            prefix_post_layers: 1,
            expert_layers: 3,
            text_dim: 64,
            category_dim: 16,
            max_entities: 24,
            proprio_dim: 0,
            base_state_dim: 7,
            horizon: 50,
            action_dim: checkvla_obs::action::DIM,
            mobility_channels: checkvla_obs::action::MOBILITY.end,
            patch: 5,
            pooled_tokens: 4,
            max_bank_entries: 8,
            time_dim: 32,
            cumulative_channels: Vec::new(),
        }
    }
}

impl PolicyConfig {
    /// Action tokens per expert: H / patch.
    pub fn action_tokens(&self) -> usize {
        self.horizon / self.patch.max(1)
    }
    /// Channels of the manipulation expert.
    pub fn manip_channels(&self) -> usize {
        self.action_dim - self.mobility_channels
    }
    /// Length of the pooled feature F_t: pooled_tokens × d_model.
    pub fn feature_len(&self) -> usize {
        self.pooled_tokens * self.d_model
    }

    /// Checks every field; returns the first problem found.
    pub fn validate(&self) -> Result<(), PolicyError> {
        let bad =
            |field: &'static str, why: &'static str| Err(PolicyError::InvalidConfig { field, why });
        if self.d_model == 0 || self.n_heads == 0 || self.d_model % self.n_heads != 0 {
            return bad("d_model", "must be a positive multiple of n_heads");
        }
        if self.d_ff == 0 || self.time_dim < 2 || self.time_dim % 2 != 0 {
            return bad(
                "d_ff/time_dim",
                "d_ff must be positive, time_dim even and >= 2",
            );
        }
        if self.expert_layers == 0 {
            return bad("expert_layers", "must be at least 1");
        }
        if self.text_dim == 0 || self.category_dim == 0 {
            return bad("text_dim/category_dim", "must be positive");
        }
        if self.proprio_dim == 0 {
            return bad(
                "proprio_dim",
                "must be set (train_policy infers it from the demos)",
            );
        }
        if self.base_state_dim == 0 || self.base_state_dim >= self.proprio_dim {
            return bad("base_state_dim", "must lie in 1..proprio_dim");
        }
        if self.patch == 0 || self.horizon == 0 || self.horizon % self.patch != 0 {
            return bad("patch", "horizon must be a positive multiple of patch");
        }
        if self.mobility_channels == 0 || self.mobility_channels >= self.action_dim {
            return bad("mobility_channels", "must lie in 1..action_dim");
        }
        if self.cumulative_channels.windows(2).any(|w| w[0] >= w[1])
            || self
                .cumulative_channels
                .iter()
                .any(|&c| c >= self.action_dim)
        {
            return bad(
                "cumulative_channels",
                "must be ascending, without repeats, each below action_dim",
            );
        }
        if self.pooled_tokens == 0 || self.max_bank_entries == 0 {
            return bad("pooled_tokens/max_bank_entries", "must be at least 1");
        }
        Ok(())
    }
}

/// A training run of [`crate::train::train_policy`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyTrainConfig {
    pub model: PolicyConfig,
    /// Keyframe-bank rules used to rebuild real banks offline (tokens_per_keyframe is
    /// overridden by `model.pooled_tokens`).
    pub memory: checkvla_memory::MemoryConfig,
    pub optimizer: checkvla_nn::AdamWConfig,
    /// Optimiser steps.
    pub steps: usize,
    /// Samples (trajectory, tick, u, ε) per step; gradients are averaged.
    pub batch_size: usize,
    /// Features F are recomputed with the current model, and banks rebuilt from them, every
    /// this many steps (a "round").
    pub refresh_every_steps: usize,
    /// Linear warm-up steps, then cosine decay to `min_lr_frac` × lr.
    pub warmup_steps: usize,
    pub min_lr_frac: f64,
    /// Std floor of the action normaliser.
    pub normalizer_min_std: f32,
    /// Probability that a sample presents its first k ~ U{1..=clean_prefix_max_rows} rows as
    /// clean actions without loss, as the hard prefix does at inference (0 disables).
    pub clean_prefix_prob: f64,
    pub clean_prefix_max_rows: usize,
    /// Draw each sample's task uniformly first (then a chunk window of it uniformly); off:
    /// windows uniformly over all demonstrations, which favours long tasks.
    pub task_balanced: bool,
    /// Exponential moving average of the weights, the checkpoint's weights: per step
    /// `θ̄ ← d θ̄ + (1 − d) θ` with `d = min(ema_decay, (1 + step) / (10 + step))`; 0 keeps the
    /// last iterate.
    pub ema_decay: f64,
    /// Flow samples (u, ε, clean rows) per sampled observation: they share one prefix
    /// forward and backward, so K > 1 gives K loss terms for much less than K times the cost.
    /// The batch holds `batch_size` observations, `batch_size × flow_samples` loss terms.
    pub flow_samples: usize,
    /// How the flow time u of a sample is drawn.
    pub time_sampling: TimeSampling,
    /// Worker threads for the per-sample forward/backward (results do not depend on it).
    pub threads: usize,
}

/// The distribution of the flow time u in training (u = 0 is pure noise, u = 1 the clean
/// chunk).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TimeSampling {
    /// u ~ U(0, 1).
    Uniform,
    /// π0's schedule: u = s (1 − x), x ~ Beta(1.5, 1), s = 0.999. It puts more samples at the
    /// noisy end, where the velocity field must commit to the observation's chunk, and none
    /// in the last 0.1 % before the data, where the target is dominated by the noise.
    Beta,
}

impl TimeSampling {
    /// One u from a uniform draw `r` in [0, 1).
    pub fn u_from_uniform(self, r: f64) -> f64 {
        match self {
            Self::Uniform => r,
            // Beta(1.5, 1) has CDF x^1.5: x = r^(2/3)
            Self::Beta => 0.999 * (1.0 - r.powf(2.0 / 3.0)),
        }
    }
}

impl Default for PolicyTrainConfig {
    fn default() -> Self {
        let model = PolicyConfig::default();
        let memory = checkvla_memory::MemoryConfig {
            tokens_per_keyframe: model.pooled_tokens,
            ..Default::default()
        };
        Self {
            model,
            memory,
            optimizer: checkvla_nn::AdamWConfig {
                lr: 1e-3,
                weight_decay: 1e-4,
                max_grad_norm: Some(1.0),
                ..Default::default()
            },
            steps: 20_000,
            batch_size: 32,
            refresh_every_steps: 500,
            warmup_steps: 200,
            min_lr_frac: 0.05,
            normalizer_min_std: 1e-2,
            clean_prefix_prob: 0.3,
            clean_prefix_max_rows: 8,
            task_balanced: true,
            ema_decay: 0.999,
            flow_samples: 1,
            time_sampling: TimeSampling::Uniform,
            threads: 2,
        }
    }
}
