//! One kitchen episode through the execution loop, its per-episode result (the row every
//! table and paired comparison is built from) and its MCAP log.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use anyhow::{Context, Result};
use checkvla_control::{
    ChunkPolicy, EndReason, EpisodeRecord, ExecutionMode, Monitor, RunOptions, Runner,
    TriggerAction, VecSink,
};
use checkvla_obs::Observation;
use serde::{Deserialize, Serialize};

use super::kitchen_env::KitchenLoopEnv;
use crate::kitchen::env::KitchenEvent;
use crate::kitchen::perturb::Perturbation;
use crate::kitchen::world::KitchenWorld;
use crate::log::{
    ActionRecord, EpisodeLog, EpisodeMeta, EventKind, EventRecord, FrameTransform, GeomKind,
    GeomPrimitive, MonitorRecord, Pose,
};
use crate::mujoco::{BodyId, GeomId, ObjKind};
use crate::settings::Settings;

/// Which episode to run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSpec {
    pub task: String,
    pub kitchen_seed: u64,
    pub episode_seed: u64,
    pub mode: ExecutionMode,
    /// `FAMILY[:SEVERITY][@TICK|@PHASE]`
    pub perturbation: Option<String>,
}

/// The row of results for one episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeResult {
    pub task: String,
    pub kitchen_seed: u64,
    pub episode_seed: u64,
    pub mode: ExecutionMode,
    pub perturbation: Option<String>,
    pub success: bool,
    pub end_reason: Option<EndReason>,
    pub ticks: u64,
    pub policy_calls: u64,
    /// triggers that started a rewrite
    pub interventions: usize,
    pub deployed_rewrites: usize,
    pub first_alarm_tick: Option<u64>,
    pub onset_tick: Option<u64>,
    pub realarm: bool,
    pub switch_jumps: Vec<f32>,
    pub subgoal_regressions: usize,
    pub grasp_losses: usize,
    pub sim_unstable: bool,
    /// how far the episode got: the most subgoals it ever had done at once, in task order
    /// (composites: stages reached even when the task failed; rows written before this field
    /// existed read 0)
    #[serde(default)]
    pub subgoals_reached: usize,
    /// the task's subgoal count in this kitchen (0 in rows written before this field existed)
    #[serde(default)]
    pub subgoals: usize,
    /// grasps of the task object: each time it came to be held (None for tasks without an
    /// object, and in rows written before this field existed)
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grasps: Option<usize>,
    /// whether the held task object was ever lifted [`crate::kitchen::env::LIFT_M`] above
    /// where its grasp began (None as for `grasps`)
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lifted: Option<bool>,
    /// where the task object was when the episode ended: a region's name (`counter_1_top`,
    /// `sink_basin`, ...), `"held"`, `"floor"` or `"elsewhere"`
    /// ([`crate::kitchen::env::KitchenEnv::object_whereabouts`]; None as for `grasps`)
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub object_at_end: Option<String>,
    /// the normalised state (0 closed or off, 1 open or on) at the end of every articulation
    /// a subgoal of the task names, candidates included (each knob of the stove): how far a
    /// failed door, drawer or knob got. Empty for tasks without one, and in rows written
    /// before this field existed.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub articulations_at_end: BTreeMap<String, f64>,
}

impl EpisodeResult {
    /// `subgoals_reached / subgoals` (None for rows without the counts).
    pub fn subgoal_progress(&self) -> Option<f64> {
        (self.subgoals > 0).then(|| self.subgoals_reached as f64 / self.subgoals as f64)
    }

    pub fn from_record(
        spec: &EpisodeSpec,
        record: &EpisodeRecord,
        env: &KitchenLoopEnv,
        settings: &Settings,
    ) -> Self {
        let has_object = env.env.as_ref().is_some_and(|e| e.task.object.is_some());
        let onset_tick = env
            .events
            .iter()
            .find_map(|(t, e)| matches!(e, KitchenEvent::PerturbationOnset { .. }).then_some(*t));
        EpisodeResult {
            task: spec.task.clone(),
            kitchen_seed: spec.kitchen_seed,
            episode_seed: spec.episode_seed,
            mode: spec.mode,
            perturbation: spec.perturbation.clone(),
            success: record.success,
            end_reason: record.end_reason,
            ticks: record.ticks,
            policy_calls: record.policy_calls,
            interventions: record
                .triggers
                .iter()
                .filter(|t| t.action == TriggerAction::RewriteStarted)
                .count(),
            deployed_rewrites: record.deployed_trigger_rewrites(),
            first_alarm_tick: record.first_alarm_tick,
            onset_tick,
            realarm: record.realarm_within(settings.control.realarm_window_ticks as u64),
            switch_jumps: record
                .rewrites
                .iter()
                .filter_map(|r| r.switch_jump)
                .collect(),
            subgoal_regressions: env
                .events
                .iter()
                .filter(|(_, e)| matches!(e, KitchenEvent::SubgoalRegressed { .. }))
                .count(),
            grasp_losses: env
                .events
                .iter()
                .filter(|(_, e)| matches!(e, KitchenEvent::GraspLost { .. }))
                .count(),
            sim_unstable: record.end_reason == Some(EndReason::SimUnstable),
            subgoals_reached: subgoals_reached(&env.events),
            subgoals: env.env.as_ref().map_or(0, |e| e.task.subgoals.len()),
            grasps: has_object.then(|| {
                env.events
                    .iter()
                    .filter(|(_, e)| matches!(e, KitchenEvent::Grasped { .. }))
                    .count()
            }),
            lifted: has_object.then(|| {
                env.events
                    .iter()
                    .any(|(_, e)| matches!(e, KitchenEvent::Lifted { .. }))
            }),
            object_at_end: env
                .env
                .as_ref()
                .and_then(|e| e.task.object.as_deref().map(|o| e.object_whereabouts(o))),
            articulations_at_end: env
                .env
                .as_ref()
                .map(|e| {
                    use crate::kitchen::tasks::WorldView;
                    e.task
                        .subgoals
                        .iter()
                        .flat_map(|sg| sg.articulation_candidates())
                        .map(|n| (n.to_string(), (1e3 * e.articulation(n)).round() / 1e3))
                        .collect()
                })
                .unwrap_or_default(),
        }
    }
}

/// The most subgoals done at once over an episode's events: subgoals complete in order and a
/// regression un-does one, so this is the peak of (done − regressed) counted as they come.
pub fn subgoals_reached(events: &[(u64, KitchenEvent)]) -> usize {
    let (mut now, mut peak) = (0usize, 0usize);
    for (_, e) in events {
        match e {
            KitchenEvent::SubgoalDone { .. } => now += 1,
            KitchenEvent::SubgoalRegressed { .. } => now = now.saturating_sub(1),
            _ => {}
        }
        peak = peak.max(now);
    }
    peak
}

/// Run one episode of `spec` with `policy` and `monitor`; optionally write an MCAP log.
pub fn run_episode<P, M>(
    world: &Arc<KitchenWorld>,
    spec: &EpisodeSpec,
    settings: &Settings,
    policy: &mut P,
    monitor: &mut M,
    log: Option<&Path>,
) -> Result<(EpisodeResult, EpisodeRecord)>
where
    P: ChunkPolicy<Observation>,
    M: Monitor<Observation>,
{
    run_episode_with(world, spec, settings, policy, monitor, log, false)
}

/// What to keep while an episode runs.
#[derive(Clone, Copy, Debug, Default)]
pub struct Recording {
    /// the per-tick trace in the record (risk, threshold, executed action)
    pub trace: bool,
    /// body poses and the scene (for MCAP logs)
    pub poses: bool,
    /// every observation and executed action (for training rollouts)
    pub trajectory: bool,
    /// the state after reset and every substep's controls (for benchmarks)
    pub ctrl: bool,
    /// run every stage of a tick in sequence (the monitor not overlapped with the physics
    /// step; identical results, for timing comparisons)
    pub sequential: bool,
}

/// Run one episode of `spec` in a fresh kitchen env and hand back the env and the loop's
/// events with the result, for callers that need more than the row.
pub fn run_in_env<P, M>(
    world: &Arc<KitchenWorld>,
    spec: &EpisodeSpec,
    settings: &Settings,
    policy: &mut P,
    monitor: &mut M,
    recording: Recording,
) -> Result<(EpisodeResult, EpisodeRecord, KitchenLoopEnv, VecSink)>
where
    P: ChunkPolicy<Observation>,
    M: Monitor<Observation>,
{
    let task = crate::kitchen::tasks::task(&spec.task)?;
    let perturbation = spec
        .perturbation
        .as_deref()
        .map(|p| Perturbation::parse(p, spec.episode_seed))
        .transpose()?;
    if let Some(p) = &perturbation {
        p.check_applicable(&task)?;
    }
    let mut env = KitchenLoopEnv::new(
        Arc::clone(world),
        task.clone(),
        settings.env.clone(),
        perturbation,
    );
    env.record_poses = recording.poses;
    env.record_trajectory = recording.trajectory;
    env.record_ctrl = recording.ctrl;
    let mut sink = VecSink::default();
    let opts = RunOptions {
        seed: spec.episode_seed,
        mode: spec.mode,
        max_ticks: task.horizon_ticks() + 5,
        trace: recording.trace,
        capture_first_trigger: false,
    };
    let outcome = {
        let mut runner = Runner::new(
            &mut env,
            policy,
            monitor,
            &mut sink,
            settings.control.clone(),
            settings.memory.clone(),
        )?;
        runner.set_overlap_monitor(!recording.sequential);
        runner.run(&opts)?
    };
    let result = EpisodeResult::from_record(spec, &outcome.record, &env, settings);
    Ok((result, outcome.record, env, sink))
}

/// [`run_episode`] that can also keep the per-tick trace (risk, threshold, actions) in the
/// record without writing a log.
pub fn run_episode_with<P, M>(
    world: &Arc<KitchenWorld>,
    spec: &EpisodeSpec,
    settings: &Settings,
    policy: &mut P,
    monitor: &mut M,
    log: Option<&Path>,
    trace: bool,
) -> Result<(EpisodeResult, EpisodeRecord)>
where
    P: ChunkPolicy<Observation>,
    M: Monitor<Observation>,
{
    let (result, record, env, sink) = run_in_env(
        world,
        spec,
        settings,
        policy,
        monitor,
        Recording {
            trace: trace || log.is_some(),
            poses: log.is_some(),
            ..Default::default()
        },
    )?;
    let outcome_record = record;

    if let Some(path) = log {
        write_log(path, spec, settings, &env, &outcome_record, &sink)
            .with_context(|| format!("writing episode log {}", path.display()))?;
    }
    Ok((result, outcome_record))
}

fn quat_from_mat(m: &[f64; 9]) -> [f64; 4] {
    // row-major rotation matrix → (w, x, y, z)
    let tr = m[0] + m[4] + m[8];
    let q = if tr > 0.0 {
        let s = (tr + 1.0).sqrt() * 2.0;
        [
            0.25 * s,
            (m[7] - m[5]) / s,
            (m[2] - m[6]) / s,
            (m[3] - m[1]) / s,
        ]
    } else if m[0] > m[4] && m[0] > m[8] {
        let s = (1.0 + m[0] - m[4] - m[8]).sqrt() * 2.0;
        [
            (m[7] - m[5]) / s,
            0.25 * s,
            (m[1] + m[3]) / s,
            (m[2] + m[6]) / s,
        ]
    } else if m[4] > m[8] {
        let s = (1.0 + m[4] - m[0] - m[8]).sqrt() * 2.0;
        [
            (m[2] - m[6]) / s,
            (m[1] + m[3]) / s,
            0.25 * s,
            (m[5] + m[7]) / s,
        ]
    } else {
        let s = (1.0 + m[8] - m[0] - m[4]).sqrt() * 2.0;
        [
            (m[3] - m[1]) / s,
            (m[2] + m[6]) / s,
            (m[5] + m[7]) / s,
            0.25 * s,
        ]
    };
    let n = q.iter().map(|x| x * x).sum::<f64>().sqrt();
    [q[0] / n, q[1] / n, q[2] / n, q[3] / n]
}

/// Frame name of a moving body in the log.
pub fn body_frame(world: &KitchenWorld, b: BodyId) -> String {
    format!("body/{}", world.model.name_of(ObjKind::Body, b.0))
}

/// The world poses of every moving body (bodies not welded to the world).
pub fn body_poses(world: &KitchenWorld, data: &crate::mujoco::Data) -> Vec<(String, Pose)> {
    let m = world.model.as_ref();
    (1..m.nbody())
        .map(BodyId)
        .filter(|&b| m.body_weld(b).0 != 0)
        .map(|b| {
            (
                body_frame(world, b),
                Pose::new(data.xpos(b), quat_from_mat(&data.xmat(b))),
            )
        })
        .collect()
}

/// Every visible geom as a scene primitive: static ones in the world frame, moving ones in
/// their body's frame.
pub fn scene_geoms(world: &KitchenWorld, data: &crate::mujoco::Data) -> Vec<GeomPrimitive> {
    let m = world.model.as_ref();
    let mut out = Vec::new();
    for g in (0..m.ngeom()).map(GeomId) {
        let rgba = m.geom_rgba(g);
        if rgba[3] <= 0.0 || m.geom_group(g) > 2 {
            continue;
        }
        let kind = match m.geom_type(g) {
            2 => GeomKind::Sphere,
            3 => GeomKind::Capsule,
            5 => GeomKind::Cylinder,
            6 => GeomKind::Box,
            _ => continue, // planes and meshes are not drawn
        };
        let b = m.geom_body(g);
        let static_body = m.body_weld(b).0 == 0;
        let (frame, pos, quat) = if static_body {
            (
                "world".to_string(),
                data.geom_xpos(g),
                quat_from_mat(&data.geom_xmat(g)),
            )
        } else {
            (body_frame(world, b), m.geom_pos(g), m.geom_quat(g))
        };
        let root = m.name_of(ObjKind::Body, m.body_root(b).0).to_string();
        out.push(GeomPrimitive {
            entity: root,
            kind,
            size: m.geom_size(g),
            pos,
            quat_wxyz: quat,
            rgba,
            frame,
        });
    }
    out
}

fn write_log(
    path: &Path,
    spec: &EpisodeSpec,
    settings: &Settings,
    env: &KitchenLoopEnv,
    record: &EpisodeRecord,
    sink: &VecSink,
) -> Result<()> {
    let mut extra = BTreeMap::new();
    extra.insert("kitchen_seed".to_string(), spec.kitchen_seed.to_string());
    extra.insert("settings_hash".to_string(), settings.hash());
    if let Some(p) = &spec.perturbation {
        extra.insert("perturbation".to_string(), p.clone());
    }
    let mode = serde_json::to_value(spec.mode)?
        .as_str()
        .unwrap_or("")
        .to_string();
    let meta = EpisodeMeta {
        task: spec.task.clone(),
        seed: spec.episode_seed,
        mode: mode.clone(),
        extra,
    };
    let mut log = EpisodeLog::create(path, &meta)?;
    log.write_scene(0, &env.scene)?;
    for (tick, poses) in env.poses.iter().enumerate() {
        let tf: Vec<FrameTransform> = poses
            .iter()
            .map(|(name, p)| FrameTransform::new("world", name, *p))
            .collect();
        log.write_tf(tick as u64, &tf)?;
    }
    let rows = |c: &checkvla_control::Chunk| -> Vec<Vec<f64>> {
        (0..c.horizon())
            .filter_map(|h| c.row(h))
            .map(|r| r.iter().map(|&a| a as f64).collect())
            .collect()
    };
    let mut commits = BTreeMap::new();
    let mut deploys = BTreeMap::new();
    for ev in &sink.0 {
        match ev {
            checkvla_control::LoopEvent::ChunkCommitted { tick, chunk, .. } => {
                commits.insert(*tick, rows(chunk));
            }
            checkvla_control::LoopEvent::RewriteDeployed { tick, chunk, .. } => {
                deploys.insert(*tick, rows(chunk));
            }
            _ => {}
        }
    }
    if let Some(trace) = &record.trace {
        for t in trace {
            log.write_monitor(&MonitorRecord {
                tick: t.tick,
                r: t.risk.is_finite().then_some(t.risk as f64),
                delta: t.threshold.is_finite().then_some(t.threshold as f64),
                discrepancy: t.discrepancy.map(|d| d as f64),
                span: t.span_ticks.unwrap_or(0),
                chunk_index: t.chunk_seq as u32,
                h: t.chunk_position as u32,
                exceedance: None,
                mode: mode.clone(),
            })?;
            let committed = commits.get(&t.tick).cloned();
            let rewritten = deploys.get(&t.tick).cloned();
            log.write_actions(&ActionRecord {
                tick: t.tick,
                executed: t.action.iter().map(|&a| a as f64).collect(),
                committed,
                rewritten,
            })?;
        }
    }
    for ev in &sink.0 {
        use checkvla_control::LoopEvent as L;
        let rec = match ev {
            L::ChunkCommitted {
                tick, call_index, ..
            } => EventRecord::chunk_commit(*tick, *call_index as u32),
            L::Trigger {
                tick,
                risk,
                threshold,
                exceedance,
                ..
            } => EventRecord::trigger(*tick, *risk as f64, *threshold as f64, *exceedance as f64),
            L::RewriteStarted {
                tick, d_lat_ticks, ..
            } => EventRecord::rewrite_start(*tick, *d_lat_ticks),
            L::RewriteDeployed {
                tick,
                d_eff_ticks,
                trigger_tick,
                ..
            } => {
                let jump = record
                    .rewrites
                    .iter()
                    .find(|r| r.trigger_tick == *trigger_tick)
                    .and_then(|r| r.switch_jump)
                    .map_or(f64::NAN, |j| j as f64);
                EventRecord::deploy(*tick, *d_eff_ticks, jump)
            }
            L::PerturbationOnset { tick, label } => {
                let (f, s) = label.split_once(':').unwrap_or((label.as_str(), ""));
                EventRecord::new(
                    *tick,
                    EventKind::PerturbationOnset,
                    serde_json::json!({ "family": f, "severity": s }),
                )
            }
            L::SubgoalDone { tick, index } => {
                EventRecord::subgoal_done(*tick, &subgoal_name(env, *index))
            }
            L::SubgoalRegressed { tick, index } => {
                EventRecord::subgoal_regressed(*tick, &subgoal_name(env, *index))
            }
            L::EpisodeEnd {
                tick,
                reason,
                success,
            } => EventRecord::episode_end(
                *tick,
                serde_json::to_value(reason)?.as_str().unwrap_or(""),
                *success,
            ),
            L::RewriteAbandoned { .. } => continue,
        };
        log.write_event(&rec)?;
    }
    log.finish()?;
    Ok(())
}

fn subgoal_name(env: &KitchenLoopEnv, index: usize) -> String {
    env.env
        .as_ref()
        .and_then(|e| e.task.subgoals.get(index))
        .map_or_else(
            || format!("subgoal {index}"),
            |s| format!("{index}: {}", s.prompt),
        )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn subgoals_reached_is_the_peak_of_done_minus_regressed() {
        let done = |i| KitchenEvent::SubgoalDone { index: i };
        let lost = |i| KitchenEvent::SubgoalRegressed { index: i };
        let grasp = KitchenEvent::GraspLost {
            object: "cup".into(),
        };
        assert_eq!(subgoals_reached(&[]), 0);
        // stage 0 done, stage 1 done, stage 0 regresses and is done again: two at most
        let ev = [
            (3, done(0)),
            (9, done(1)),
            (12, lost(0)),
            (13, grasp),
            (20, done(0)),
        ];
        assert_eq!(subgoals_reached(&ev), 2);
        // a regression that leaves the count lower never lowers the peak
        let ev = [(1, done(0)), (2, done(1)), (3, lost(1)), (4, lost(0))];
        assert_eq!(subgoals_reached(&ev), 2);
    }
}
