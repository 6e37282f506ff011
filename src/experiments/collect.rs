//! `checkvla collect`: scripted-expert demonstrations (the Human300 stand-in) on training-split
//! kitchens, with DART-style noise in the executed actions and the clean expert action
//! recorded. Successful demonstrations are written to the dataset as they finish.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use anyhow::{Context, Result};
use checkvla_obs::{Trajectory, TrajectoryLabel};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::batch::Progress;
use super::run::{host_kitchens, WorldCache};
use crate::kitchen::env::{is_zero_usize, EnvConfig, KitchenEnv, Status};
use crate::kitchen::expert::{Expert, ExpertConfig};
use crate::kitchen::layout::Split;
use crate::kitchen::perturb::{Family, Onset, Perturbation, Severity};
use crate::kitchen::tasks::{TaskDef, TaskKind};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CollectConfig {
    /// demonstrations kept per task
    pub demos_per_task: usize,
    /// std of the noise on executed actions during a noise burst (normalised units; the
    /// gripper channel is never perturbed). Labels stay the expert's clean actions.
    pub noise_std: f64,
    /// Probability per tick that a noise burst starts (1 = noise on every tick, classic DART).
    /// Bursts put the expert into states off its nominal path so the demonstrations show
    /// recoveries; the burst ticks are recorded as off-label and policy training uses only
    /// chunk windows free of them, so every chunk target is what the expert really did.
    pub burst_rate_per_tick: f64,
    /// Ticks per burst.
    pub burst_ticks: usize,
    /// give up on a task after this many attempts per kept demonstration
    pub max_attempts_factor: usize,
    /// distinct training kitchens to draw from per task
    pub kitchens_per_task: usize,
    /// chunk length used to mark chunk starts in the recorded trajectories
    pub chunk_len: usize,
    /// Fraction of demonstrations in which a light base impulse (the `base-impulse` family)
    /// pushes the robot as the task first enters a manipulation phase (tick 0 for tasks that
    /// start at their station), so the demonstrations show the expert recovering from a
    /// misaligned arrival (the policy's typical state after an open-loop navigation chunk).
    /// The impulse's ticks are off-label.
    #[serde(skip_serializing_if = "is_zero")]
    pub recovery_rate: f64,
    /// Ticks recorded after the task succeeds, while the expert finishes its last subgoal
    /// (`Expert::act_past_success`; no noise). With H − 1 of them every chunk window that
    /// starts before the success has real targets; without them targets past the end repeat
    /// the last action (a drive that keeps going past its goal). The trajectory's
    /// `success_tick` marks where they begin.
    #[serde(skip_serializing_if = "is_zero_usize")]
    pub continue_ticks: usize,
    /// The expert's pick and place stances move by up to this much (m) from the planned one
    /// (`ExpertConfig::stance_jitter_m`, seeded by the episode seed), so the demonstrations
    /// show the arm reaching objects the base did not line up exactly. 0 leaves the
    /// demonstrations and the serialised config unchanged.
    #[serde(skip_serializing_if = "is_zero")]
    pub stance_jitter_m: f64,
    /// Chunk-synchronised stances (`ExpertConfig::stance_sync_period` = `chunk_len`): the base
    /// waits at each pick and place stance until the next chunk boundary before the arm
    /// moves. false leaves the demonstrations and the serialised config unchanged.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub sync_stances: bool,
    /// Chunk-synchronised stage switches (`ExpertConfig::subgoal_sync_period` = `chunk_len`):
    /// when a composite's next subgoal begins, the expert frees the hand and holds still until
    /// the next chunk boundary. false leaves the demonstrations and the serialised config
    /// unchanged.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub sync_subgoals: bool,
    /// Of a subgoal's equivalent articulations (any knob of the stove), the expert acts on the
    /// one nearest its base (`ExpertConfig::nearest_articulation`). false leaves the
    /// demonstrations (the stove's first knob) and the serialised config unchanged.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub nearest_knob: bool,
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

impl Default for CollectConfig {
    fn default() -> Self {
        CollectConfig {
            demos_per_task: 20,
            noise_std: 0.4,
            burst_rate_per_tick: 0.0,
            burst_ticks: 5,
            max_attempts_factor: 3,
            kitchens_per_task: 70,
            chunk_len: 50,
            recovery_rate: 0.0,
            continue_ticks: 0,
            stance_jitter_m: 0.0,
            sync_stances: false,
            sync_subgoals: false,
            nearest_knob: false,
        }
    }
}

impl CollectConfig {
    /// `ExpertConfig::stance_sync_period` of these settings: the chunk length with
    /// `sync_stances`, else 0.
    pub fn stance_sync_period(&self) -> u64 {
        self.chunk_period(self.sync_stances)
    }

    /// `ExpertConfig::subgoal_sync_period` of these settings: the chunk length with
    /// `sync_subgoals`, else 0.
    pub fn subgoal_sync_period(&self) -> u64 {
        self.chunk_period(self.sync_subgoals)
    }

    /// The chunk length when `on`, else 0 (a synchronisation period that is off).
    fn chunk_period(&self, on: bool) -> u64 {
        if on {
            self.chunk_len as u64
        } else {
            0
        }
    }
}

/// The tasks policies train on: atomic and composite-seen (composite-unseen are held out).
pub fn training_tasks() -> Vec<TaskDef> {
    crate::kitchen::tasks::registry()
        .into_iter()
        .filter(|t| t.kind != TaskKind::CompositeUnseen)
        .collect()
}

/// Ticks a base impulse acts for (see `PerturbState::at_tick_start`).
const IMPULSE_TICKS: u64 = 3;

/// One expert demonstration with observations, or None when the expert failed.
pub fn demonstrate(
    world: Arc<crate::kitchen::world::KitchenWorld>,
    task: &TaskDef,
    episode_seed: u64,
    cfg: &CollectConfig,
    env_cfg: &EnvConfig,
) -> Result<(Option<Trajectory>, u64)> {
    let kitchen_seed = world.spec.seed;
    let mut env = KitchenEnv::new(world, task, episode_seed, env_cfg.clone())?;
    let mut expert = Expert::new(ExpertConfig {
        stance_jitter_m: cfg.stance_jitter_m,
        stance_seed: episode_seed,
        stance_sync_period: cfg.stance_sync_period(),
        subgoal_sync_period: cfg.subgoal_sync_period(),
        nearest_articulation: cfg.nearest_knob,
        ..ExpertConfig::default()
    });
    let mut rng = ChaCha8Rng::seed_from_u64(episode_seed ^ 0x6465_6d6f_6e73_7472);
    let mut observations = Vec::new();
    let mut actions = Vec::new();
    let mut off_label_ticks = Vec::new();
    let mut burst_left = 0usize;
    if cfg.recovery_rate > 0.0 {
        // its own stream, so the bursts of a demonstration do not depend on the rate
        let mut r = ChaCha8Rng::seed_from_u64(episode_seed ^ 0x7265_636f_7665_7279);
        if r.gen_bool(cfg.recovery_rate.clamp(0.0, 1.0)) {
            env.set_perturbation(Perturbation {
                family: Family::BaseImpulse,
                severity: Severity::Light,
                onset: Onset::Manipulation {
                    delay_ticks: 0,
                    not_before: 0,
                },
                seed: episode_seed,
            });
        }
    }
    while env.status == Status::Running {
        observations.push(env.observe());
        if burst_left == 0
            && cfg.noise_std > 0.0
            && rng.gen_bool(cfg.burst_rate_per_tick.clamp(0.0, 1.0))
        {
            burst_left = cfg.burst_ticks.max(1);
        }
        let std = if burst_left > 0 { cfg.noise_std } else { 0.0 };
        let (clean, noisy) = expert.act_noisy(&env, &mut rng, std);
        if noisy != clean {
            off_label_ticks.push(observations.len() as u64 - 1);
        }
        burst_left = burst_left.saturating_sub(1);
        env.step(&noisy)?;
        actions.push(clean.to_vec());
        // the impulse acts for three ticks from its onset: no chunk window may contain them
        let t = observations.len() as u64 - 1;
        let pushed = env
            .perturb
            .as_ref()
            .and_then(|p| p.onset_tick)
            .is_some_and(|on| t >= on && t < on + IMPULSE_TICKS);
        if pushed && off_label_ticks.last() != Some(&t) {
            off_label_ticks.push(t);
        }
    }
    let ticks = env.tick;
    if env.status != Status::Success {
        return Ok((None, ticks));
    }
    let n = observations.len() as u64;
    // a knob is on at 0.35 rad, partway through the expert's turn: when the task ends on one,
    // record the rest of the turn to the stop, so the demonstration shows a whole turn (as the
    // demonstrations collected while the knob was on only at its stop did) and not a hand that
    // stops at the threshold
    let knob = env.task.subgoals.last().and_then(|sg| {
        matches!(sg.step, crate::kitchen::tasks::Step::TurnOn { .. }).then(|| {
            sg.articulation_candidates()
                .iter()
                .map(|c| c.to_string())
                .collect::<Vec<_>>()
        })
    });
    let mut finishing = 0usize;
    if let Some(knobs) = &knob {
        use crate::kitchen::tasks::WorldView;
        let turned = |env: &KitchenEnv| {
            knobs
                .iter()
                .any(|k| env.articulation(k) >= crate::kitchen::tasks::OPEN_AT_LEAST)
        };
        while !turned(&env)
            && finishing < KNOB_FINISH_MAX_TICKS
            && record_past_success(&mut env, &mut expert, &mut observations, &mut actions)?
        {
            finishing += 1;
        }
    }
    let success_tick = (cfg.continue_ticks > 0 || finishing > 0).then_some(n);
    for _ in 0..cfg.continue_ticks {
        if !record_past_success(&mut env, &mut expert, &mut observations, &mut actions)? {
            break;
        }
    }
    Ok((
        Some(Trajectory {
            task: task.name.to_string(),
            kitchen_seed,
            episode_seed,
            observations,
            actions,
            chunk_starts: (0..n).step_by(cfg.chunk_len.max(1)).collect(),
            success: true,
            label: TrajectoryLabel::Nominal,
            failure_tick: None,
            off_label_ticks,
            success_tick,
        }),
        ticks,
    ))
}

/// One tick past the task's success: the expert finishes its routine and the tick is recorded.
/// False (nothing recorded) when the physics diverged, so what was recorded before is kept.
fn record_past_success(
    env: &mut KitchenEnv,
    expert: &mut Expert,
    observations: &mut Vec<checkvla_obs::Observation>,
    actions: &mut Vec<Vec<f32>>,
) -> Result<bool> {
    let obs = env.observe();
    let a = expert.act_past_success(env);
    if !env.step_past_end(&a)? {
        return Ok(false);
    }
    observations.push(obs);
    actions.push(a.to_vec());
    Ok(true)
}

/// The most ticks a demonstration that ends on a knob records after the success to finish
/// the turn (the expert's turn from on to the stop takes about 25).
pub const KNOB_FINISH_MAX_TICKS: usize = 60;

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct CollectReport {
    pub kept: BTreeMap<String, usize>,
    pub attempts: BTreeMap<String, usize>,
}

/// Collect `cfg.demos_per_task` demonstrations of every task into `dir` (appending; tasks
/// that already have enough are skipped, so an interrupted collection resumes).
pub fn collect(
    dir: &Path,
    tasks: &[TaskDef],
    seed: u64,
    cfg: &CollectConfig,
    env_cfg: &EnvConfig,
) -> Result<CollectReport> {
    for (name, p) in [
        ("burst rate", cfg.burst_rate_per_tick),
        ("recovery rate", cfg.recovery_rate),
    ] {
        if !(0.0..=1.0).contains(&p) {
            anyhow::bail!("the {name} is a probability: {p} lies outside [0, 1]");
        }
    }
    crate::kitchen::expert::check_stance_jitter(cfg.stance_jitter_m)?;
    crate::dataset::claim_for_append(dir, env_cfg, Some(&recipe(cfg, seed)?))?;
    let cache = WorldCache::default();
    let quota = Quota {
        label: "collect",
        per_task: cfg.demos_per_task,
        kitchens_per_task: cfg.kitchens_per_task,
        max_attempts_factor: cfg.max_attempts_factor,
    };
    collect_tasks(
        dir,
        tasks,
        &quota,
        |a| seed.wrapping_mul(1_000_003).wrapping_add(a),
        |task, kitchen, es| Ok(demonstrate(cache.get(kitchen)?, task, es, cfg, env_cfg)?.0),
    )
}

/// What decides which demonstrations a collection makes: `cfg` but the quota
/// (`demos_per_task`, `max_attempts_factor`: a larger one extends the same list), and the
/// seed. Recorded in the dataset's manifest; a collection with another recipe is refused
/// the folder.
pub fn recipe(cfg: &CollectConfig, seed: u64) -> Result<serde_json::Value> {
    let mut v = serde_json::to_value(cfg)?;
    let m = v
        .as_object_mut()
        .context("the [collect] settings serialise to an object")?;
    m.remove("demos_per_task");
    m.remove("max_attempts_factor");
    m.insert("seed".into(), seed.into());
    Ok(v)
}

/// How many trajectories per task a collection keeps, and from how many training kitchens and
/// attempts.
pub struct Quota {
    pub label: &'static str,
    pub per_task: usize,
    pub kitchens_per_task: usize,
    pub max_attempts_factor: usize,
}

/// For every task, attempts episodes `episode(task, kitchen, seed_of(a))` for a = 0, 1, … on
/// its training kitchens until `quota.per_task` trajectories are in `dir` or the attempts run
/// out. Resumes an interrupted collection: trajectories already in `dir` count, and their
/// episode seeds are not run again.
pub fn collect_tasks(
    dir: &Path,
    tasks: &[TaskDef],
    quota: &Quota,
    seed_of: impl Fn(u64) -> u64 + Sync,
    episode: impl Fn(&TaskDef, u64, u64) -> Result<Option<Trajectory>> + Sync,
) -> Result<CollectReport> {
    let mut report = CollectReport::default();
    let mut progress = Progress::new(quota.label, tasks.len() * quota.per_task);
    for task in tasks {
        let existing = crate::dataset::read_task(dir, task.name)?;
        let have = existing.len();
        let done: std::collections::BTreeSet<u64> =
            existing.iter().map(|t| t.episode_seed).collect();
        progress.inc(have.min(quota.per_task));
        let kitchens = host_kitchens(task, Split::Train, quota.kitchens_per_task);
        if kitchens.is_empty() || have >= quota.per_task {
            report.kept.insert(task.name.to_string(), have);
            continue;
        }
        let max_attempts = (quota.per_task * quota.max_attempts_factor + have) as u64;
        let (kept, attempt) = fill_task(
            dir,
            task.name,
            quota.per_task,
            have,
            max_attempts,
            &mut progress,
            |a| {
                let es = seed_of(a);
                if done.contains(&es) {
                    return Ok(None); // kept by an earlier, interrupted run
                }
                episode(task, kitchens[a as usize % kitchens.len()], es)
            },
        )?;
        report.kept.insert(task.name.to_string(), kept);
        report
            .attempts
            .insert(task.name.to_string(), attempt as usize);
    }
    Ok(report)
}

/// Attempts `attempt(0), attempt(1), …` in parallel batches until `want` trajectories of
/// `task` are in `dir` (starting from `have`) or `max_attempts` were made; results are kept in
/// attempt order, so the dataset is the same for any thread count. Returns (kept, attempts).
fn fill_task(
    dir: &Path,
    task: &str,
    want: usize,
    have: usize,
    max_attempts: u64,
    progress: &mut Progress,
    attempt: impl Fn(u64) -> Result<Option<Trajectory>> + Sync,
) -> Result<(usize, u64)> {
    use rayon::prelude::*;
    let mut kept = have;
    let mut next = 0u64;
    while kept < want && next < max_attempts {
        let batch: Vec<u64> = (next..(next + (want - kept) as u64).min(max_attempts)).collect();
        let results: Vec<Result<Option<Trajectory>>> =
            batch.par_iter().map(|&a| attempt(a)).collect();
        next += batch.len() as u64;
        let mut fresh = Vec::new();
        for r in results {
            if let Some(t) = r? {
                if kept + fresh.len() < want {
                    fresh.push(t);
                }
            }
        }
        kept += fresh.len();
        progress.inc(fresh.len());
        crate::dataset::append(dir, task, &fresh)?;
    }
    Ok((kept, next))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_folder_of_demonstrations_is_refused_to_a_collection_with_another_recipe() {
        let dir = std::env::temp_dir().join(format!("checkvla-recipe-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let env = EnvConfig::default();
        let base = CollectConfig::default();
        let a = recipe(&base, 1).unwrap();
        crate::dataset::claim_for_append(&dir, &env, Some(&a)).unwrap();
        assert_eq!(
            crate::dataset::read_manifest(&dir).unwrap().collect,
            Some(a.clone())
        );
        // the quota is not part of the recipe: a larger one extends the same list
        let more = CollectConfig {
            demos_per_task: base.demos_per_task * 2,
            max_attempts_factor: base.max_attempts_factor + 1,
            ..base.clone()
        };
        assert_eq!(recipe(&more, 1).unwrap(), a);
        crate::dataset::claim_for_append(&dir, &env, Some(&a)).unwrap();
        // another seed, or synchronised stage switches, make other demonstrations
        let e = crate::dataset::claim_for_append(&dir, &env, Some(&recipe(&base, 2).unwrap()))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("seed: dataset 1, this run 2") && e.contains("new folder"),
            "{e}"
        );
        let synced = CollectConfig {
            sync_subgoals: true,
            ..base.clone()
        };
        let e = crate::dataset::claim_for_append(&dir, &env, Some(&recipe(&synced, 1).unwrap()))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("sync_subgoals: dataset default, this run true"),
            "{e}"
        );
        // a caller with no recipe (not a demonstration collection) is not held to one
        crate::dataset::claim_for_append(&dir, &env, None).unwrap();
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn recovery_pushes_mark_three_off_label_ticks_and_rate_zero_changes_nothing() {
        let task = crate::kitchen::tasks::task("open-drawer").unwrap();
        let k = host_kitchens(&task, Split::Train, 1)[0];
        let world = Arc::new(crate::kitchen::world::KitchenWorld::build(k).unwrap());
        let env_cfg = EnvConfig::default();
        let plain = CollectConfig::default();
        let pushed = CollectConfig {
            recovery_rate: 1.0,
            ..CollectConfig::default()
        };
        let mut checked = 0;
        for seed in 0..4 {
            let (a, _) = demonstrate(Arc::clone(&world), &task, seed, &plain, &env_cfg).unwrap();
            let (b, _) = demonstrate(Arc::clone(&world), &task, seed, &pushed, &env_cfg).unwrap();
            if let Some(a) = &a {
                assert!(a.off_label_ticks.is_empty(), "no bursts, no pushes");
            }
            let Some(b) = b else { continue };
            let off = &b.off_label_ticks;
            assert_eq!(off.len(), 3, "{off:?}");
            assert!(off[1] == off[0] + 1 && off[2] == off[0] + 2, "{off:?}");
            // before the push both episodes are the same
            if let Some(a) = &a {
                let on = off[0] as usize;
                assert_eq!(a.actions[..on], b.actions[..on]);
                assert_ne!(a.actions, b.actions, "the push changed the episode");
            }
            checked += 1;
        }
        assert!(checked > 0, "the expert recovered from no push");
        // the key the pipeline stores stays what it was when the rate is 0
        let json = serde_json::to_string(&plain).unwrap();
        assert!(!json.contains("recovery_rate"), "{json}");
    }

    #[test]
    fn a_demonstration_that_ends_on_a_knob_records_the_whole_turn() {
        // the knob is on at 0.35 rad, partway through the turn; the demonstration goes on to
        // the stop, and chunk windows start only before the success
        let env_cfg = EnvConfig::default();
        let task = crate::kitchen::tasks::task("turn-on-stove").unwrap();
        for k in host_kitchens(&task, Split::Train, 2) {
            let world = Arc::new(crate::kitchen::world::KitchenWorld::build(k).unwrap());
            let (d, ticks) =
                demonstrate(world, &task, 0, &CollectConfig::default(), &env_cfg).unwrap();
            let d = d.expect("expert succeeds");
            let n = d.success_tick.expect("recorded past the success") as usize;
            assert_eq!(
                n as u64, ticks,
                "kitchen {k}: the success tick ends the episode"
            );
            assert!(
                d.actions.len() > n,
                "kitchen {k}: nothing recorded past the success"
            );
            assert!(d.actions.len() <= n + KNOB_FINISH_MAX_TICKS);
            assert_eq!(d.window_starts(), n);
            let knob = |o: &checkvla_obs::Observation| largest_state(o, "stove knob");
            let last = knob(d.observations.last().unwrap());
            assert!(
                knob(&d.observations[n - 1]) < 0.9,
                "kitchen {k}: turned before the success"
            );
            assert!(last > 0.9, "kitchen {k}: the turn stopped at {last}");
        }
    }

    /// The largest normalised state among the observed entities of `category` (0 if none).
    fn largest_state(o: &checkvla_obs::Observation, category: &str) -> f32 {
        o.entities
            .iter()
            .filter(|e| e.category == category)
            .map(|e| e.state)
            .fold(0.0f32, f32::max)
    }

    #[test]
    fn demonstrations_recorded_past_the_success_show_the_expert_finishing() {
        let env_cfg = EnvConfig::default();
        let plain = CollectConfig::default();
        let longer = CollectConfig {
            continue_ticks: 49,
            ..CollectConfig::default()
        };
        let speed = |o: &checkvla_obs::Observation| {
            let v = o.proprio.base_vel;
            (v[0] * v[0] + v[1] * v[1]).sqrt()
        };
        for name in ["navigate-to-sink", "open-drawer"] {
            let task = crate::kitchen::tasks::task(name).unwrap();
            let k = host_kitchens(&task, Split::Train, 1)[0];
            let world = Arc::new(crate::kitchen::world::KitchenWorld::build(k).unwrap());
            let (a, ta) = demonstrate(Arc::clone(&world), &task, 0, &plain, &env_cfg).unwrap();
            let (b, tb) = demonstrate(Arc::clone(&world), &task, 0, &longer, &env_cfg).unwrap();
            let (a, b) = (a.expect("expert succeeds"), b.expect("expert succeeds"));
            let n = a.actions.len();
            assert_eq!(ta, tb, "{name}: the episode's length is the success tick");
            assert_eq!(a.success_tick, None);
            assert_eq!(b.success_tick, Some(n as u64));
            assert_eq!(a.window_starts(), n);
            assert_eq!(
                b.window_starts(),
                n,
                "{name}: windows start before the success"
            );
            // identical up to the success, then 49 more recorded ticks
            assert_eq!(a.actions[..], b.actions[..n]);
            assert_eq!(a.observations[..], b.observations[..n]);
            assert_eq!((b.actions.len(), b.observations.len()), (n + 49, n + 49));
            let last = b.observations.last().unwrap();
            match name {
                "navigate-to-sink" => {
                    // the drive settles: it was still moving when the predicate first held
                    let at_success = speed(&b.observations[n]);
                    assert!(at_success > 0.05, "{name}: {at_success}");
                    assert!(
                        speed(last) < 0.02,
                        "{name}: still moving at {}",
                        speed(last)
                    );
                }
                _ => {
                    // the drawer goes on to its stop, past the 95 % of the predicate
                    let drawer = |o: &checkvla_obs::Observation| largest_state(o, "drawer handle");
                    let (s0, s1) = (drawer(&b.observations[n]), drawer(last));
                    assert!(s1 > s0 && s1 > 0.97, "{name}: drawer {s0} -> {s1}");
                }
            }
        }
        let json = serde_json::to_string(&plain).unwrap();
        assert!(!json.contains("continue_ticks"), "{json}");
    }
}
