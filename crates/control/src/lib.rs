//! checkvla-control: the 10 Hz chunked execution loop (paper Algorithm S1), generic over an
//! [`Env`], a [`ChunkPolicy`] and a [`Monitor`]: triggers, simulated latency (d_lat, d_eff),
//! hard prefix, deployment, invalidation, suppression, baselines, records and branch points.
//! It owns no simulator, network or file; `toy` has tiny pure-Rust stand-ins for tests.

pub mod config;
pub mod env;
pub mod guidance;
pub mod monitor;
pub mod policy;
pub mod record;
pub mod runner;
pub mod schedule;
pub mod toy;

pub use config::{ChannelRates, ControlConfig, LatencyModel, RewriteRule};
pub use env::{BoxError, ChannelGroup, Env, EnvEvent, EnvStatus, Observation, StepInfo};
pub use monitor::{ChunkSwitch, Monitor, MonitorContext, MonitorOutput};
pub use policy::{Chunk, ChunkPolicy, RequestKind, SampleRequest};
pub use record::{
    AbandonedRewrite, AnnotatedEvent, EndReason, EpisodeRecord, EventSink, ExecutionMode,
    LoopEvent, NullSink, RewriteCause, RewriteRecord, SuppressedAlarm, SuppressionReason,
    TickTrace, TriggerAction, TriggerRecord, VecSink,
};
pub use runner::{
    BranchAction, BranchPoint, BranchPointOf, BranchSpec, EpisodeOutcome, EpisodeOutcomeOf,
    RunOptions, Runner,
};

/// Everything the loop can fail with. Errors from implementors are wrapped, not flattened.
#[derive(Debug, thiserror::Error)]
pub enum ControlError {
    #[error("invalid control config: {field} {why}")]
    InvalidConfig {
        field: &'static str,
        why: &'static str,
    },
    #[error("environment error")]
    Env(#[source] BoxError),
    #[error("policy error")]
    Policy(#[source] BoxError),
    #[error("monitor error")]
    Monitor(#[source] BoxError),
    #[error("memory error")]
    Memory(#[from] checkvla_memory::MemoryError),
    #[error("chunk of {len} values does not have shape ({horizon}, {action_dim})")]
    ChunkShape {
        horizon: usize,
        action_dim: usize,
        len: usize,
    },
    #[error("chunk contains non-finite actions")]
    NonFiniteChunk,
    #[error(
        "policy returned a ({horizon}, {action_dim}) chunk, expected ({expected_horizon}, {expected_action_dim})"
    )]
    WrongChunkSize {
        expected_horizon: usize,
        expected_action_dim: usize,
        horizon: usize,
        action_dim: usize,
    },
    #[error("internal loop invariant violated: {0}")]
    Internal(&'static str),
}
