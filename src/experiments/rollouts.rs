//! Rollouts of a policy in the kitchen recorded as training trajectories for the verifier:
//! nominal, natural failures (onset from task events: the first grasp lost or completed
//! subgoal regressed) and onset-annotated physical perturbations.

use std::sync::Arc;

use anyhow::Result;
use checkvla_control::{ChunkPolicy, LoopEvent, Monitor};
use checkvla_obs::{Observation, Trajectory, TrajectoryLabel};

use super::episode::{run_in_env, EpisodeResult, EpisodeSpec, Recording};
use crate::kitchen::env::KitchenEvent;
use crate::kitchen::perturb::Perturbation;
use crate::kitchen::world::KitchenWorld;
use crate::settings::Settings;

/// The automatic onset of a natural failure: the first tick a held object was lost or a
/// completed subgoal regressed (None when neither happened, e.g. the policy never got there).
pub fn natural_onset(events: &[(u64, KitchenEvent)]) -> Option<u64> {
    events
        .iter()
        .find(|(_, e)| {
            matches!(
                e,
                KitchenEvent::GraspLost { .. } | KitchenEvent::SubgoalRegressed { .. }
            )
        })
        .map(|(t, _)| *t)
}

/// Run one episode and record it as a trajectory.
pub fn rollout<P, M>(
    world: &Arc<KitchenWorld>,
    spec: &EpisodeSpec,
    settings: &Settings,
    policy: &mut P,
    monitor: &mut M,
) -> Result<(Trajectory, EpisodeResult)>
where
    P: ChunkPolicy<Observation>,
    M: Monitor<Observation>,
{
    let (result, _record, env, sink) = run_in_env(
        world,
        spec,
        settings,
        policy,
        monitor,
        Recording {
            trajectory: true,
            ..Default::default()
        },
    )?;
    let perturbation = spec
        .perturbation
        .as_deref()
        .map(|p| Perturbation::parse(p, spec.episode_seed))
        .transpose()?;
    let mut chunk_starts: Vec<u64> = sink
        .0
        .iter()
        .filter_map(|e| match e {
            LoopEvent::ChunkCommitted { origin_tick, .. } => Some(*origin_tick),
            LoopEvent::RewriteDeployed { tick, .. } => Some(*tick),
            _ => None,
        })
        .collect();
    chunk_starts.sort_unstable();
    chunk_starts.dedup();
    let label = match (&perturbation, result.onset_tick) {
        (Some(p), Some(onset)) => TrajectoryLabel::Perturbed {
            family: p.family.as_str().to_string(),
            severity: p.severity.as_str().to_string(),
            onset_tick: onset,
            benign: p.family.is_benign(),
        },
        _ if result.success => TrajectoryLabel::Nominal,
        _ => TrajectoryLabel::NaturalFailure {
            onset_tick: natural_onset(&env.events),
        },
    };
    // observations o_0..o_{T-1} paired with the actions executed after them
    let n = env.observations.len().min(env.actions.len());
    let traj = Trajectory {
        task: spec.task.clone(),
        kitchen_seed: spec.kitchen_seed,
        episode_seed: spec.episode_seed,
        observations: env.observations[..n].to_vec(),
        actions: env.actions[..n].to_vec(),
        chunk_starts,
        success: result.success,
        label,
        failure_tick: (!result.success).then_some(result.ticks),
        off_label_ticks: Vec::new(),
        success_tick: None,
    };
    Ok((traj, result))
}
