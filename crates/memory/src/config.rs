//! `MemoryConfig`: the keyframe bank's hyperparameters (paper Table "Complete configuration").
//! Pure data with validation; no bank logic lives here.

use serde::{Deserialize, Serialize};

use crate::MemoryError;

/// Which rule decides what the bank keeps.
///
/// * `EventDriven` (paper): two-stage pause/diversity write filter; when full, evict the
///   interior entry whose removal leaves the smallest merged temporal gap (see `bank`).
/// * `RecentFifo` (capacity control): same write filter, but when full drop the oldest entry.
/// * `UniformSpaced` (capacity control): ignores the write filter; keeps frames at ticks that are
///   multiples of a stride (initially `min_write_gap_ticks`), doubling the stride and dropping
///   off-stride frames whenever the budget would be exceeded, so the kept frames stay uniformly
///   spaced over `[0, t]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum CapacityPolicy {
    #[default]
    EventDriven,
    RecentFifo,
    UniformSpaced,
}

/// Keyframe-bank configuration. `Default` is the paper's configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MemoryConfig {
    /// Budget K: maximum number of keyframes held.
    pub budget: usize,
    /// Pooled policy tokens stored per keyframe (paper: 16; here 4, the CPU-sized policy pools
    /// its prefix into 4 tokens of width 64).
    pub tokens_per_keyframe: usize,
    /// Pause window w_s: number of per-tick displacements averaged into Δq̄_t.
    pub pause_window_ticks: usize,
    /// Confirmation delay D: a local minimum at c is confirmed at c + D.
    pub confirm_delay_ticks: usize,
    /// Minimum tick gap between a candidate and the latest stored entry.
    pub min_write_gap_ticks: u64,
    /// Candidates whose pooled feature has cosine ≥ this with the latest entry are rejected.
    pub similarity_threshold: f32,
    /// Which keep/evict rule is used.
    pub capacity_policy: CapacityPolicy,
    /// Divisor for the "ticks since last keyframe" slot of the summary vector (100 ticks = 10 s).
    pub summary_gap_scale_ticks: f32,
}

impl Default for MemoryConfig {
    fn default() -> Self {
        Self {
            budget: 8,
            tokens_per_keyframe: 4,
            pause_window_ticks: 5,
            confirm_delay_ticks: 3,
            min_write_gap_ticks: 10,
            similarity_threshold: 0.95,
            capacity_policy: CapacityPolicy::EventDriven,
            summary_gap_scale_ticks: 100.0,
        }
    }
}

impl MemoryConfig {
    /// Checks every field; returns the first problem found.
    pub fn validate(&self) -> Result<(), MemoryError> {
        let bad =
            |field: &'static str, why: &'static str| Err(MemoryError::InvalidConfig { field, why });
        if self.budget == 0 {
            return bad("budget", "must be at least 1");
        }
        if self.tokens_per_keyframe == 0 {
            return bad("tokens_per_keyframe", "must be at least 1");
        }
        if self.pause_window_ticks == 0 {
            return bad("pause_window_ticks", "must be at least 1");
        }
        if self.confirm_delay_ticks == 0 {
            return bad("confirm_delay_ticks", "must be at least 1");
        }
        if !self.similarity_threshold.is_finite() || self.similarity_threshold > 1.0 {
            return bad("similarity_threshold", "must be finite and at most 1");
        }
        if self.capacity_policy == CapacityPolicy::UniformSpaced && self.min_write_gap_ticks == 0 {
            return bad(
                "min_write_gap_ticks",
                "uniform spacing needs a stride of at least 1",
            );
        }
        if !(self.summary_gap_scale_ticks.is_finite() && self.summary_gap_scale_ticks > 0.0) {
            return bad("summary_gap_scale_ticks", "must be finite and positive");
        }
        Ok(())
    }
}
