//! The environment seam: what the loop needs from a simulator (kitchen or toy). One `step` is
//! one 100 ms control tick; physics substeps, controllers and success predicates are the env's.

use serde::{Deserialize, Serialize};

/// Boxed error returned by implementors of this crate's traits.
pub type BoxError = Box<dyn std::error::Error + Send + Sync + 'static>;

/// Which action expert owns a channel; selects λ_m.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ChannelGroup {
    Mobility,
    Manipulation,
}

/// Episode status as judged by the environment.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EnvStatus {
    Running,
    Success,
    Failure,
    SimUnstable,
    Timeout,
}

/// Annotated things that happened during one tick.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum EnvEvent {
    /// A physics-level perturbation started this tick (annotated onset τ_on).
    PerturbationOnset { label: String },
    /// Subgoal `index` became satisfied.
    SubgoalDone { index: usize },
    /// Previously satisfied subgoal `index` stopped holding.
    SubgoalRegressed { index: usize },
}

/// Result of one control tick.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StepInfo {
    pub status: EnvStatus,
    pub events: Vec<EnvEvent>,
}

/// What the loop reads from every observation itself (the rest goes to policy and monitor).
pub trait Observation: Clone {
    /// Joint-space configuration q_t used by the memory write filter.
    fn joint_positions(&self) -> &[f32];
}

/// The kitchen's observation: the write filter watches the arm joints.
impl Observation for checkvla_obs::Observation {
    fn joint_positions(&self) -> &[f32] {
        &self.proprio.arm_q
    }
}

/// A simulated environment driven at the control rate.
///
/// `snapshot`/`restore` must be exact: restoring and replaying the same actions reproduces
/// the same observations bit for bit (paired branches depend on it).
///
/// `Send` (and observations `Sync`): the loop steps the environment on one worker while the
/// monitor reads the tick's observation on another.
pub trait Env: Send {
    type Obs: Observation + Sync;
    type Snapshot: Clone;

    /// Group of every action channel; its length is the action dimension M.
    fn channel_groups(&self) -> &[ChannelGroup];
    fn action_dim(&self) -> usize {
        self.channel_groups().len()
    }
    fn reset(&mut self, seed: u64) -> Result<(), BoxError>;
    /// Observation o_t at the current tick; must not change the simulation state.
    fn observe(&mut self) -> Result<Self::Obs, BoxError>;
    /// Applies one action of length M for one control tick.
    fn step(&mut self, action: &[f32]) -> Result<StepInfo, BoxError>;
    fn status(&self) -> EnvStatus;
    fn snapshot(&self) -> Result<Self::Snapshot, BoxError>;
    fn restore(&mut self, snapshot: &Self::Snapshot) -> Result<(), BoxError>;
}
