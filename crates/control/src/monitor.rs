//! The monitor seam: per-tick risk r_t against the calibrated threshold δ_t, plus the chunk
//! lifecycle hooks that keep its prediction store consistent. Implementations (world-model
//! verifier, policy-side commit-time scores, toys) live elsewhere.

use serde::{Deserialize, Serialize};

use crate::env::BoxError;
use crate::policy::Chunk;

/// Loop state the monitor sees at tick t (the tuple inputs of paper Eq. tuples, plus m(ρ)).
#[derive(Clone, Copy, Debug)]
pub struct MonitorContext<'a> {
    pub tick: u64,
    /// h_t: position, in the active chunk, of the action executed at this tick.
    pub chunk_position: usize,
    /// H.
    pub chunk_len: usize,
    /// Δ_sw: ticks since the most recent chunk switch (commit or deployment).
    pub ticks_since_switch: u64,
    /// m(ρ_t) in the layout of `checkvla_memory::MemorySummary::write_vec`.
    pub memory_summary: &'a [f32],
    pub rewrite_in_flight: bool,
}

/// One tick of monitor output.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MonitorOutput {
    /// r_t ∈ [0, 1].
    pub risk: f32,
    /// δ_t = μ_{r,t} + q̂_α σ̃_{r,t}.
    pub threshold: f32,
    /// e_t = ((r_t − μ_{r,t}) / σ̃_{r,t} − q̂_α)_+.
    pub exceedance: f32,
    /// Span ℓ(t) of the retrieved prediction, if any.
    pub span_ticks: Option<u32>,
    /// Raw discrepancy d_t, if a prediction was available.
    pub discrepancy: Option<f32>,
}

impl MonitorOutput {
    /// Output of a monitor that never alarms.
    pub const QUIET: Self = Self {
        risk: 0.0,
        threshold: f32::INFINITY,
        exceedance: 0.0,
        span_ticks: None,
        discrepancy: None,
    };

    /// r_t > δ_t.
    pub fn alarm(&self) -> bool {
        self.risk > self.threshold
    }
}

/// A chunk as it becomes active: position p executes at tick `origin_tick + p`, starting
/// with `first_position` at tick `effective_tick`.
#[derive(Clone, Copy, Debug)]
pub struct ChunkSwitch<'a> {
    pub chunk: &'a Chunk,
    pub origin_tick: u64,
    pub first_position: usize,
    pub effective_tick: u64,
}

/// A per-tick monitor. Commit-time (policy-side) detectors fit too: compute the score in
/// `on_commit`/`on_rewrite_deployed` and return it from `observe` until the next switch.
///
/// `Send`: it scores an observation while the environment steps on another worker.
pub trait Monitor<O>: Send {
    type Snapshot: Clone;

    fn reset(&mut self, seed: u64) -> Result<(), BoxError>;
    /// A regular chunk (episode start or boundary) became active; called before `observe`
    /// at `effective_tick`.
    fn on_commit(&mut self, switch: &ChunkSwitch<'_>) -> Result<(), BoxError>;
    /// A replacement was deployed: predictions conditioned on actions at ticks
    /// `≥ switch.effective_tick` of the old chunk are superseded; re-anchor at the next
    /// observation handed to `observe`.
    fn on_rewrite_deployed(&mut self, switch: &ChunkSwitch<'_>) -> Result<(), BoxError>;
    /// Observation o_t at tick `ctx.tick`.
    fn observe(&mut self, obs: &O, ctx: &MonitorContext<'_>) -> Result<MonitorOutput, BoxError>;
    fn snapshot(&self) -> Self::Snapshot;
    fn restore(&mut self, snapshot: &Self::Snapshot);
}
