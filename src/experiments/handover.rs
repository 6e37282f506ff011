//! Handover demonstrations (DAgger-style data aggregation): the trained policy drives an
//! episode open loop for a random number of ticks, then the scripted expert takes over from
//! whatever state the policy reached and finishes the task. The policy's ticks are recorded
//! as off-label, so chunk targets start at the handover or later and always show what the
//! expert really did from a state the policy itself produces. Open-loop chunked execution
//! drifts (the base ends up beside the station, the hand beside the handle), and expert-only
//! demonstrations never show how to come back from there; these do.
//!
//! The expert runs alongside from tick 0 (it sees every state, so its stage machine follows
//! the episode) and only its actions after the handover are executed. The policy reads an
//! empty keyframe bank here: the subtask prompt in the observation carries the task progress,
//! and the banks the policy trains with are rebuilt offline from the recorded trajectory.

use std::path::Path;
use std::sync::Arc;

use anyhow::Result;
use checkvla_obs::{Trajectory, TrajectoryLabel};
use checkvla_policy::{BankTokens, CheckVlaPolicy, ChunkRequest, PolicyCheckpoint};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::collect::{collect_tasks, CollectReport, Quota};
use super::run::WorldCache;
use crate::kitchen::env::{EnvConfig, KitchenEnv, Status};
use crate::kitchen::expert::{Expert, ExpertConfig};
use crate::kitchen::tasks::TaskDef;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HandoverConfig {
    /// handover demonstrations kept per task and round (0: no handover rounds)
    pub episodes_per_task: usize,
    /// DAgger rounds: round r collects with round r−1's policy and fine-tunes it on the
    /// expert demonstrations plus the handover demonstrations of rounds 1..=r
    pub rounds: usize,
    /// the policy drives for k ~ U{min_policy_ticks..=max_policy_ticks} ticks
    pub min_policy_ticks: usize,
    pub max_policy_ticks: usize,
    /// an episode is kept only if the expert then succeeds within the horizon, with at least
    /// this many ticks after the handover
    pub min_expert_ticks: usize,
    pub max_attempts_factor: usize,
    pub kitchens_per_task: usize,
    /// Euler steps of the policy's sampler
    pub flow_steps: usize,
    /// Fine-tuning per round on demonstrations plus handover demonstrations: steps (warm-up
    /// and cosine schedule as in `[policy]`) and peak learning rate.
    pub steps: usize,
    pub lr: f64,
}

impl Default for HandoverConfig {
    fn default() -> Self {
        HandoverConfig {
            episodes_per_task: 0,
            rounds: 1,
            min_policy_ticks: 10,
            max_policy_ticks: 150,
            min_expert_ticks: 10,
            max_attempts_factor: 3,
            kitchens_per_task: 70,
            flow_steps: 10,
            steps: 20_000,
            lr: 3e-4,
        }
    }
}

/// One handover episode; None when the expert could not finish after the handover (or the
/// policy finished alone, leaving nothing to learn from).
pub fn handover_episode(
    world: Arc<crate::kitchen::world::KitchenWorld>,
    task: &TaskDef,
    episode_seed: u64,
    policy: &mut CheckVlaPolicy,
    cfg: &HandoverConfig,
    env_cfg: &EnvConfig,
) -> Result<Option<Trajectory>> {
    let kitchen_seed = world.spec.seed;
    let mut env = KitchenEnv::new(world, task, episode_seed, env_cfg.clone())?;
    let mut expert = Expert::new(ExpertConfig::default());
    let mut rng = ChaCha8Rng::seed_from_u64(episode_seed ^ 0x6861_6e64_6f76_6572);
    let lo = cfg.min_policy_ticks.min(cfg.max_policy_ticks);
    let handover = rng.gen_range(lo..=cfg.max_policy_ticks) as u64;
    let (h, m) = (policy.config().horizon, policy.config().action_dim);
    let mut chunk: Vec<f32> = Vec::new();
    let mut observations = Vec::new();
    let mut actions = Vec::new();
    while env.status == Status::Running {
        let obs = env.observe();
        let expert_action = expert.act(&env);
        let a: Vec<f32> = if env.tick < handover {
            let j = env.tick as usize % h;
            if j == 0 {
                chunk = policy
                    .sample(
                        &obs,
                        &BankTokens::empty(),
                        &ChunkRequest::unguided(cfg.flow_steps),
                        0,
                        &mut rng,
                    )?
                    .actions;
            }
            chunk[j * m..(j + 1) * m].to_vec()
        } else {
            expert_action.to_vec()
        };
        observations.push(obs);
        env.step(&a)?;
        actions.push(a);
    }
    let n = observations.len() as u64;
    if env.status != Status::Success || n < handover + cfg.min_expert_ticks as u64 {
        return Ok(None);
    }
    Ok(Some(Trajectory {
        task: task.name.to_string(),
        kitchen_seed,
        episode_seed,
        observations,
        actions,
        chunk_starts: (0..n).step_by(h.max(1)).collect(),
        success: true,
        label: TrajectoryLabel::Nominal,
        failure_tick: None,
        off_label_ticks: (0..handover).collect(),
        success_tick: None,
    }))
}

/// Collect `cfg.episodes_per_task` handover demonstrations of every task with `ckpt` into
/// `dir` on training kitchens (appending; tasks that already have enough are skipped, so an
/// interrupted collection resumes). Deterministic for any thread count.
pub fn collect_handover(
    dir: &Path,
    tasks: &[TaskDef],
    ckpt: &PolicyCheckpoint,
    seed: u64,
    cfg: &HandoverConfig,
    settings: &crate::settings::Settings,
) -> Result<CollectReport> {
    let cache = WorldCache::default();
    let runtime = settings.policy.runtime();
    let weights = checkvla_policy::PolicyWeights::new(ckpt.clone())?;
    let env_cfg = &settings.env;
    let quota = Quota {
        label: "handover",
        per_task: cfg.episodes_per_task,
        kitchens_per_task: cfg.kitchens_per_task,
        max_attempts_factor: cfg.max_attempts_factor,
    };
    collect_tasks(
        dir,
        tasks,
        &quota,
        |a| (seed ^ 0x6861_6e64).wrapping_mul(1_000_003).wrapping_add(a),
        |task, kitchen, es| {
            let mut policy = CheckVlaPolicy::from_weights(&weights, runtime.clone());
            handover_episode(cache.get(kitchen)?, task, es, &mut policy, cfg, env_cfg)
        },
    )
}
