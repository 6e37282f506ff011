//! The policy seam: a chunked policy that commits H × M actions under a `SampleRequest`
//! built by the loop (reference, hard-prefix length, guidance weights). It is not the sampler:
//! the flow-matching network and guided integration live in checkvla-policy.

use checkvla_memory::KeyframeBank;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::config::RewriteRule;
use crate::env::BoxError;
use crate::ControlError;

/// A committed action chunk A ∈ R^{H×M}.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Chunk {
    horizon: usize,
    action_dim: usize,
    /// `(H, M)` row-major.
    actions: Vec<f32>,
}

impl Chunk {
    /// Checks shape and finiteness.
    pub fn new(horizon: usize, action_dim: usize, actions: Vec<f32>) -> Result<Self, ControlError> {
        if horizon == 0 || action_dim == 0 || actions.len() != horizon * action_dim {
            return Err(ControlError::ChunkShape {
                horizon,
                action_dim,
                len: actions.len(),
            });
        }
        if actions.iter().any(|a| !a.is_finite()) {
            return Err(ControlError::NonFiniteChunk);
        }
        Ok(Self {
            horizon,
            action_dim,
            actions,
        })
    }

    pub fn horizon(&self) -> usize {
        self.horizon
    }

    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// Action at position `h`; `None` past the end.
    pub fn row(&self, h: usize) -> Option<&[f32]> {
        (h < self.horizon).then(|| &self.actions[h * self.action_dim..(h + 1) * self.action_dim])
    }

    /// `(H, M)` row-major.
    pub fn as_slice(&self) -> &[f32] {
        &self.actions
    }

    /// Positions `from..` as a `(H − from, M)` slice (empty past the end).
    pub fn rows_from(&self, from: usize) -> &[f32] {
        &self.actions[(from.min(self.horizon) * self.action_dim)..]
    }
}

/// Why the policy is being called.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum RequestKind {
    /// First chunk of an episode: no reference.
    Fresh,
    /// Regular chunk boundary: e = 0 transition guidance toward the last executed action held.
    RegularTransition,
    /// Periodic-baseline replan: rewrite mechanics with e = 0 and regular rates.
    PeriodicReplan,
    /// Trigger-time rewrite under `rule`.
    Rewrite { rule: RewriteRule },
    /// Boundary commit that follows a trigger marked in `WaitForBoundary` mode: no reference
    /// (the flagged chunk is not trusted as a reference).
    BoundaryAfterTrigger,
}

/// Everything the sampler needs besides observation, bank and noise.
///
/// Contract for the sampler, per flow step: `v = (1 − W) ⊙ v_θ + W ⊙ v_ref` with
/// `v_ref = (reference − y) / max(1 − u, Δu)` on rows `h < reference_len` (W is zero elsewhere),
/// then rows `h < prefix_len` of the flow state are overwritten with `reference` (hard clamp).
/// For `Rewrite { rule: RtcInpainting }`, `weights` is RTC's soft mask and the policy should
/// inpaint instead of mixing velocities.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SampleRequest {
    pub kind: RequestKind,
    /// Tick of the observation the call conditions on (candidate position 0 executes then).
    pub tick: u64,
    /// Running index of policy calls within the episode (also seeds the call's noise).
    pub call_index: u64,
    /// H.
    pub horizon: usize,
    /// M.
    pub action_dim: usize,
    /// Reference rows, `(reference_len, M)`.
    pub reference: Vec<f32>,
    pub reference_len: usize,
    /// Hard-clamped positions `h < prefix_len` (the scheduled d_lat, or 0).
    pub prefix_len: usize,
    /// Guidance weights W, `(H, M)`.
    pub weights: Vec<f32>,
    /// Standardized exceedance e at the trigger (0 for non-trigger calls).
    pub exceedance: f32,
    /// Flow-integration steps.
    pub flow_steps: usize,
}

/// A chunked policy. `features` and `commit` must be pure functions of their arguments
/// (internal caches may not change results), so paired branches and replays agree.
pub trait ChunkPolicy<O> {
    /// Pooled policy feature F_t, `(tokens_per_keyframe, token_dim)`, written into `out`.
    fn features(&mut self, obs: &O, out: &mut Vec<f32>) -> Result<(), BoxError>;
    /// Width of one pooled token (the bank's `token_dim`).
    fn token_dim(&self) -> usize;
    /// Samples a chunk of `request.horizon × request.action_dim` actions. All randomness must
    /// come from `rng`, which the loop seeds per call (common random numbers across variants).
    fn commit(
        &mut self,
        obs: &O,
        bank: &KeyframeBank,
        request: &SampleRequest,
        rng: &mut ChaCha8Rng,
    ) -> Result<Chunk, BoxError>;
}
