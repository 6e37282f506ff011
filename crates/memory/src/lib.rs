//! checkvla-memory: the event-driven keyframe bank ρ_t = B_t = {(F_j, t_j)} (paper Sec.
//! "Episodic Context", supplementary "Episodic Context Implementation"), its non-learned
//! two-stage write filter, budget and eviction rules, summary m(ρ) and offline reconstruction.
//! It stores features it is given; it computes no features and does no IO.

pub mod bank;
pub mod config;
pub mod filter;
pub mod reconstruct;

pub use bank::{
    cosine_similarity, pool_tokens, BankEntry, Keyframe, KeyframeBank, MemorySummary, WriteOutcome,
};
pub use config::{CapacityPolicy, MemoryConfig};
pub use filter::PauseDetector;
pub use reconstruct::{reconstruct_all, reconstruct_at, RecordedTrajectory};

/// Everything that can go wrong in this crate; all are caller errors, none panic.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum MemoryError {
    #[error("invalid memory config: {field} {why}")]
    InvalidConfig {
        field: &'static str,
        why: &'static str,
    },
    #[error("feature length {got}, expected tokens_per_keyframe * token_dim = {expected}")]
    FeatureLen { expected: usize, got: usize },
    #[error("joint dimension changed within an episode: expected {expected}, got {got}")]
    JointDim { expected: usize, got: usize },
    #[error("non-finite {what} at tick {tick}")]
    NonFinite { what: &'static str, tick: u64 },
    #[error("the keyframe bank needs the policy feature of tick {tick} (wants_feature said so) but none was given")]
    MissingFeature { tick: u64 },
    #[error("ticks must strictly increase within an episode: last {last}, got {got}")]
    TickOrder { last: u64, got: u64 },
    #[error("recorded trajectory is malformed: {why}")]
    TrajectoryShape { why: &'static str },
    #[error("requested tick {tick} is outside the trajectory of {len} ticks")]
    TickOutOfRange { tick: u64, len: usize },
}
