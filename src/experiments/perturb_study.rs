//! `checkvla perturb-study`: do the perturbations matter? For each task and kitchen, the
//! scripted expert runs a nominal (noise-free) episode; if it succeeds, its actions are
//! replayed open loop on a fresh copy of the same episode with one perturbation scheduled at
//! its family's default onset. A disruptive family should make most replays fail; a benign
//! shift should leave almost all of them successful. Replays whose perturbation never fired
//! (the onset phase was not reached) are counted separately, not as successes.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Result;
use serde::{Deserialize, Serialize};

use super::batch::run_jobs;
use super::run::{host_kitchens, WorldCache};
use crate::kitchen::env::{EnvConfig, KitchenEnv, KitchenEvent, Status};
use crate::kitchen::expert::{run_expert_episode, ExpertConfig};
use crate::kitchen::layout::Split;
use crate::kitchen::perturb::{Family, Perturbation, Severity};
use crate::kitchen::tasks::TaskDef;

/// One (task, kitchen, family) replay.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReplayRow {
    pub task: String,
    pub kitchen_seed: u64,
    pub episode_seed: u64,
    pub family: String,
    pub severity: String,
    pub benign: bool,
    /// the nominal expert episode succeeded (otherwise there is nothing to replay)
    pub nominal_success: bool,
    /// tick at which the perturbation fired, if it did
    pub onset_tick: Option<u64>,
    pub replay_success: bool,
    pub replay_status: String,
}

/// Per-family totals over the replays whose perturbation fired.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FamilySummary {
    pub family: String,
    pub benign: bool,
    /// replays with a successful nominal episode and a perturbation that fired
    pub replays: usize,
    pub failures: usize,
    pub fail_rate: f64,
    /// replays whose perturbation never fired (excluded from the rate)
    pub not_fired: usize,
    /// the bar: disruptive families fail ≥ 50 %, benign ones succeed ≥ 90 %
    pub meets_target: bool,
}

/// Replays every (task, kitchen, family) combination; `episodes` kitchens per task from
/// `split`. Families that need a task object are skipped for tasks without one. Results are
/// appended to `results` (JSON lines, resumable) when given.
pub fn perturbation_replays(
    tasks: &[TaskDef],
    families: &[Family],
    severity: Severity,
    episodes: usize,
    seed: u64,
    split: Split,
    results: Option<&Path>,
) -> Result<(Vec<ReplayRow>, Vec<FamilySummary>)> {
    let mut specs = Vec::new();
    for task in tasks {
        let kitchens = host_kitchens(task, split, episodes);
        for (i, &k) in kitchens.iter().enumerate().take(episodes) {
            let fams: Vec<Family> = families
                .iter()
                .copied()
                .filter(|f| !f.needs_task_object() || task.needs_object())
                .collect();
            if !fams.is_empty() {
                specs.push((task.clone(), k, seed.wrapping_add(i as u64), fams));
            }
        }
    }
    let cache = WorldCache::default();
    let jobs: Vec<u64> = (0..specs.len() as u64).collect();
    // one job per (task, kitchen): the nominal episode once, then one replay per family
    let rows = run_jobs("replays", &jobs, results, |j| {
        let (task, kitchen, episode_seed, fams) = &specs[j as usize];
        let world = cache.get(*kitchen)?;
        replays_of(&world, task, *episode_seed, fams, severity)
    })?;
    let rows: Vec<ReplayRow> = rows.into_values().flatten().collect();
    let summary = summarize(&rows);
    Ok((rows, summary))
}

fn replays_of(
    world: &std::sync::Arc<crate::kitchen::world::KitchenWorld>,
    task: &TaskDef,
    episode_seed: u64,
    families: &[Family],
    severity: Severity,
) -> Result<Vec<ReplayRow>> {
    let (nominal, actions) = run_expert_episode(
        std::sync::Arc::clone(world),
        task,
        episode_seed,
        0.0,
        &ExpertConfig::default(),
    )?;
    families
        .iter()
        .map(|&f| {
            replay_one(
                world,
                task,
                episode_seed,
                f,
                severity,
                nominal.success,
                &actions,
            )
        })
        .collect()
}

fn replay_one(
    world: &std::sync::Arc<crate::kitchen::world::KitchenWorld>,
    task: &TaskDef,
    episode_seed: u64,
    family: Family,
    severity: Severity,
    nominal_success: bool,
    actions: &[[f32; checkvla_obs::action::DIM]],
) -> Result<ReplayRow> {
    let mut row = ReplayRow {
        task: task.name.to_string(),
        kitchen_seed: world.spec.seed,
        episode_seed,
        family: family.as_str().to_string(),
        severity: severity.as_str().to_string(),
        benign: family.is_benign(),
        nominal_success,
        onset_tick: None,
        replay_success: false,
        replay_status: String::new(),
    };
    if !nominal_success {
        return Ok(row);
    }
    // the family's default onset phase; when the task never enters it (e.g. no navigation
    // before an appliance task), the first manipulation phase instead
    let base = format!("{}:{}", family.as_str(), severity.as_str());
    for label in [base.clone(), format!("{base}@manipulation")] {
        let p = Perturbation::parse(&label, episode_seed ^ 0x7265_706c_6179)?;
        let mut env = KitchenEnv::new(
            std::sync::Arc::clone(world),
            task,
            episode_seed,
            EnvConfig::default(),
        )?;
        env.set_perturbation(p);
        // the nominal actions, then the last one held, for the task's full horizon
        let last = actions
            .last()
            .copied()
            .unwrap_or([0.0; checkvla_obs::action::DIM]);
        let mut t = 0usize;
        row.onset_tick = None;
        while env.status == Status::Running {
            let a = actions.get(t).copied().unwrap_or(last);
            for ev in env.step(&a)? {
                if matches!(ev, KitchenEvent::PerturbationOnset { .. }) {
                    row.onset_tick = Some(env.tick.saturating_sub(1));
                }
            }
            t += 1;
        }
        row.replay_success = env.status == Status::Success;
        row.replay_status = format!("{:?}", env.status);
        if row.onset_tick.is_some() {
            break;
        }
    }
    Ok(row)
}

/// Per-family fail rates over fired replays, in `Family::ALL` order.
pub fn summarize(rows: &[ReplayRow]) -> Vec<FamilySummary> {
    let mut by: BTreeMap<usize, FamilySummary> = BTreeMap::new();
    for r in rows.iter().filter(|r| r.nominal_success) {
        let Some(idx) = Family::ALL.iter().position(|f| f.as_str() == r.family) else {
            continue;
        };
        let s = by.entry(idx).or_insert_with(|| FamilySummary {
            family: r.family.clone(),
            benign: r.benign,
            ..Default::default()
        });
        if r.onset_tick.is_none() {
            s.not_fired += 1;
            continue;
        }
        s.replays += 1;
        if !r.replay_success {
            s.failures += 1;
        }
    }
    by.into_values()
        .map(|mut s| {
            s.fail_rate = s.failures as f64 / s.replays.max(1) as f64;
            s.meets_target = s.replays > 0
                && if s.benign {
                    s.fail_rate <= 0.10
                } else {
                    s.fail_rate >= 0.50
                };
            s
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An observation-only shift cannot change an open-loop replay; a heavy joint offset fires
    /// in the manipulation phase and is counted.
    #[test]
    fn replays_of_observation_shifts_match_the_nominal_episode() {
        let task = crate::kitchen::tasks::task("open-drawer").unwrap();
        let (rows, summary) = perturbation_replays(
            &[task],
            &[Family::CameraJitter, Family::JointOffset],
            Severity::Heavy,
            1,
            0,
            Split::Test,
            None,
        )
        .unwrap();
        assert_eq!(rows.len(), 2);
        assert!(
            rows.iter().all(|r| r.nominal_success),
            "expert solves open-drawer"
        );
        assert!(rows.iter().all(|r| r.onset_tick.is_some()), "{rows:?}");
        let jitter = rows.iter().find(|r| r.family == "camera-jitter").unwrap();
        assert!(jitter.replay_success);
        assert_eq!(summary.len(), 2);
        assert_eq!(summary.iter().map(|s| s.replays).sum::<usize>(), 2);
    }
}
