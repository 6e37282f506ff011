//! `checkvla run --task T`: episodes of one task on held-out (test-split) kitchens under one
//! execution mode, in parallel, with the trained policy and the calibrated verifier. Each
//! episode's row is appended to `--out` as it finishes (resumable); the summary follows.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, Result};
use checkvla_control::toy::ScriptedMonitor;
use checkvla_control::{
    BoxError, Chunk, ChunkPolicy, ChunkSwitch, ExecutionMode, Monitor, MonitorContext,
    MonitorOutput, SampleRequest,
};
use checkvla_memory::KeyframeBank;
use checkvla_policy::{CheckVlaPolicy, PolicyCheckpoint, PolicyRuntimeConfig, PolicyWeights};
use checkvla_stats::binomial::clopper_pearson;
use checkvla_verifier::monitor::{CheckVlaMonitor, MonitorModels, Trigger};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::assets::{self, AssetPaths};
use super::batch::run_jobs;
use super::episode::{run_episode, EpisodeResult, EpisodeSpec};
use crate::kitchen::layout::Split;
use crate::kitchen::world::KitchenWorld;
use crate::settings::Settings;

/// Parse a mode name; the error lists the valid ones.
pub fn parse_mode(s: &str) -> Result<ExecutionMode> {
    Ok(match s {
        "open-loop" | "open_loop" => ExecutionMode::OpenLoop,
        "periodic" => ExecutionMode::Periodic,
        "shadow" => ExecutionMode::Shadow,
        "wait-for-boundary" | "wait_for_boundary" => ExecutionMode::WaitForBoundary,
        "checkvla" => ExecutionMode::CheckVla,
        _ => anyhow::bail!("unknown mode `{s}`; valid modes: open-loop, periodic, shadow, wait-for-boundary, checkvla"),
    })
}

pub fn mode_name(m: ExecutionMode) -> &'static str {
    match m {
        ExecutionMode::OpenLoop => "open-loop",
        ExecutionMode::Periodic => "periodic",
        ExecutionMode::Shadow => "shadow",
        ExecutionMode::WaitForBoundary => "wait-for-boundary",
        ExecutionMode::CheckVla => "checkvla",
    }
}

/// Kitchen worlds compiled once and shared by every episode that uses them.
pub use super::compare::WorldCache;

/// Kitchens of `split` that can host `task` (the task object exists there), in seed order.
pub fn host_kitchens(task: &crate::kitchen::tasks::TaskDef, split: Split, n: usize) -> Vec<u64> {
    let mut out = Vec::new();
    for seed in (0u64..).filter(|&s| crate::kitchen::split_of(s) == split) {
        if out.len() >= n || seed > 100_000 {
            break;
        }
        let spec = crate::kitchen::generate_spec(seed);
        let ok = !task.needs_object()
            || spec
                .objects
                .iter()
                .any(|o| task.objects.is_empty() || task.objects.contains(&o.category));
        if ok {
            out.push(seed);
        }
    }
    out
}

/// The episode specs of a run: episode i uses kitchen i mod (number of host kitchens) and
/// episode seed `seed + i`.
pub fn episode_specs(
    task: &str,
    mode: ExecutionMode,
    episodes: usize,
    seed: u64,
    perturb: Option<&str>,
    split: Split,
) -> Result<Vec<EpisodeSpec>> {
    let def = crate::kitchen::tasks::task(task)?;
    let kitchens = host_kitchens(&def, split, episodes.clamp(1, 50));
    if kitchens.is_empty() {
        anyhow::bail!("no {} kitchen can host task {task}", split.as_str());
    }
    Ok((0..episodes)
        .map(|i| EpisodeSpec {
            task: task.to_string(),
            kitchen_seed: kitchens[i % kitchens.len()],
            episode_seed: seed + i as u64,
            mode,
            perturbation: perturb.map(str::to_string),
        })
        .collect())
}

/// Everything the episodes of a run share.
pub struct Models {
    pub policy: PolicyCheckpoint,
    /// The policy's frozen parts, built once for every episode's instance.
    pub policy_weights: PolicyWeights,
    pub runtime: PolicyRuntimeConfig,
    pub monitor: Option<Arc<MonitorModels>>,
    pub trigger: Trigger,
    /// What results made with these models depend on: the policy's hash, the predicates'
    /// version, and for modes that load them every monitor model's version and the
    /// calibration file's hash (results folders record it; `batch::claim_results`).
    pub provenance: BTreeMap<String, String>,
}

impl Models {
    /// Load the policy; for modes that run the verifier, the monitor and a calibration made
    /// for exactly these checkpoints.
    pub fn load(paths: &AssetPaths, mode: ExecutionMode, settings: &Settings) -> Result<Models> {
        let (policy, policy_hash) = assets::load_policy(paths)?;
        let differences = assets::env_differences(paths, &settings.env)?;
        if !differences.is_empty() {
            eprintln!(
                "warning: this run's environment differs from the one {} was trained in ({}); pass the assets' values with --set to evaluate them as trained",
                paths.root.display(),
                differences.join("; ")
            );
        }
        let needs_monitor = !matches!(mode, ExecutionMode::OpenLoop);
        let mut provenance = BTreeMap::from([
            ("policy".to_string(), policy_hash.clone()),
            (
                "predicates".to_string(),
                crate::kitchen::tasks::PREDICATES_VERSION.to_string(),
            ),
        ]);
        let (monitor, trigger) = if needs_monitor {
            let m = assets::load_monitor(paths)?;
            provenance.extend(m.provenance());
            let trigger = match mode {
                ExecutionMode::Periodic => Trigger::Shadow,
                // shadow runs log risk; with a calibration they also log would-be alarms
                ExecutionMode::Shadow if !paths.calibration().exists() => Trigger::Shadow,
                _ => {
                    let expected = assets::provenance(&policy_hash, &m, &settings.hash());
                    let c = assets::load_calibration(paths, &expected)?;
                    provenance.insert(
                        "calibration".to_string(),
                        checkvla_nn::content_hash(&std::fs::read(paths.calibration())?),
                    );
                    Trigger::Conformal(c)
                }
            };
            (Some(m), trigger)
        } else {
            (None, Trigger::Shadow)
        };
        let policy_weights = PolicyWeights::new(policy.clone())?;
        let runtime = settings.policy.runtime();
        policy_weights.check_runtime(&runtime).map_err(|e| {
            anyhow::anyhow!("policy.scene_guidance = {}: {e}", runtime.scene_guidance)
        })?;
        Ok(Models {
            provenance,
            policy_weights,
            policy,
            runtime,
            monitor,
            trigger,
        })
    }

    /// A fresh policy instance (own caches, shared weights).
    pub fn new_policy(&self) -> CheckVlaPolicy {
        CheckVlaPolicy::from_weights(&self.policy_weights, self.runtime.clone())
    }
}

/// Run one spec with fresh policy and monitor instances built from `models`.
pub fn run_spec(
    world: &Arc<KitchenWorld>,
    spec: &EpisodeSpec,
    settings: &Settings,
    models: &Models,
    log: Option<&std::path::Path>,
) -> Result<EpisodeResult> {
    let mut policy = models.new_policy();
    let r = match &models.monitor {
        Some(m) => {
            let mut monitor = CheckVlaMonitor::new(Arc::clone(m), models.trigger.clone())?;
            run_episode(world, spec, settings, &mut policy, &mut monitor, log)?.0
        }
        None => {
            let mut monitor = ScriptedMonitor::new([], 0.0);
            run_episode(world, spec, settings, &mut policy, &mut monitor, log)?.0
        }
    };
    Ok(r)
}

/// [`run_spec`] keeping the initial physics state and every substep's controls (benchmarks).
pub fn run_spec_recording_ctrl(
    world: &Arc<KitchenWorld>,
    spec: &EpisodeSpec,
    settings: &Settings,
    models: &Models,
    sequential: bool,
) -> Result<(
    EpisodeResult,
    super::kitchen_env::KitchenLoopEnv,
    ComponentTimes,
)> {
    use super::episode::{run_in_env, Recording};
    let mut policy = Timed::new(models.new_policy());
    let rec = Recording {
        ctrl: true,
        sequential,
        ..Default::default()
    };
    let (r, env, monitor_s) = match &models.monitor {
        Some(m) => {
            let mut monitor =
                Timed::new(CheckVlaMonitor::new(Arc::clone(m), models.trigger.clone())?);
            let (r, _, env, _) = run_in_env(world, spec, settings, &mut policy, &mut monitor, rec)?;
            (r, env, monitor.secs)
        }
        None => {
            let mut monitor = Timed::new(ScriptedMonitor::new([], 0.0));
            let (r, _, env, _) = run_in_env(world, spec, settings, &mut policy, &mut monitor, rec)?;
            (r, env, monitor.secs)
        }
    };
    Ok((
        r,
        env,
        ComponentTimes {
            policy_s: policy.secs,
            monitor_s,
        },
    ))
}

/// Wall time spent inside the policy and the monitor during one episode.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize)]
pub struct ComponentTimes {
    pub policy_s: f64,
    pub monitor_s: f64,
}

/// A policy or monitor whose calls are timed (for `checkvla bench loop`); results unchanged.
pub struct Timed<T> {
    pub inner: T,
    pub secs: f64,
}

impl<T> Timed<T> {
    pub fn new(inner: T) -> Self {
        Self { inner, secs: 0.0 }
    }
    fn time<R>(&mut self, f: impl FnOnce(&mut T) -> R) -> R {
        let t0 = std::time::Instant::now();
        let r = f(&mut self.inner);
        self.secs += t0.elapsed().as_secs_f64();
        r
    }
}

impl<O, P: ChunkPolicy<O>> ChunkPolicy<O> for Timed<P> {
    fn features(&mut self, obs: &O, out: &mut Vec<f32>) -> Result<(), BoxError> {
        self.time(|p| p.features(obs, out))
    }
    fn token_dim(&self) -> usize {
        self.inner.token_dim()
    }
    fn commit(
        &mut self,
        obs: &O,
        bank: &KeyframeBank,
        request: &SampleRequest,
        rng: &mut ChaCha8Rng,
    ) -> Result<Chunk, BoxError> {
        self.time(|p| p.commit(obs, bank, request, rng))
    }
}

impl<O, M: Monitor<O>> Monitor<O> for Timed<M> {
    type Snapshot = M::Snapshot;
    fn reset(&mut self, seed: u64) -> Result<(), BoxError> {
        self.time(|m| m.reset(seed))
    }
    fn on_commit(&mut self, switch: &ChunkSwitch<'_>) -> Result<(), BoxError> {
        self.time(|m| m.on_commit(switch))
    }
    fn on_rewrite_deployed(&mut self, switch: &ChunkSwitch<'_>) -> Result<(), BoxError> {
        self.time(|m| m.on_rewrite_deployed(switch))
    }
    fn observe(&mut self, obs: &O, ctx: &MonitorContext<'_>) -> Result<MonitorOutput, BoxError> {
        self.time(|m| m.observe(obs, ctx))
    }
    fn snapshot(&self) -> Self::Snapshot {
        self.inner.snapshot()
    }
    fn restore(&mut self, snapshot: &Self::Snapshot) {
        self.inner.restore(snapshot)
    }
}

/// The summary line(s) of a run.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunSummary {
    pub task: String,
    pub mode: String,
    pub episodes: usize,
    pub successes: usize,
    pub success_rate: f64,
    pub success_interval_95: (f64, f64),
    pub policy_calls_per_episode: f64,
    pub interventions_per_episode: f64,
    pub sim_unstable: usize,
    /// mean over episodes of the fraction of the task's subgoals reached
    /// (`EpisodeResult::subgoal_progress`; None when no row carries the counts)
    #[serde(default)]
    pub subgoal_progress: Option<f64>,
    /// tasks with an object: the fraction of episodes that ever held it, and that lifted it
    /// (None for tasks without one and for rows written before these were recorded)
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grasp_rate: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lift_rate: Option<f64>,
}

/// Over the rows that record grasps (tasks with an object): the fraction of episodes that
/// held the object at least once, and the fraction that lifted it. None without such rows.
pub fn grasp_and_lift_rates<'a>(
    rows: impl IntoIterator<Item = &'a EpisodeResult>,
) -> (Option<f64>, Option<f64>) {
    let (mut n, mut grasped, mut lifted) = (0usize, 0usize, 0usize);
    for r in rows {
        if let Some(g) = r.grasps {
            n += 1;
            grasped += usize::from(g > 0);
            lifted += usize::from(r.lifted == Some(true));
        }
    }
    if n == 0 {
        return (None, None);
    }
    (
        Some(grasped as f64 / n as f64),
        Some(lifted as f64 / n as f64),
    )
}

/// Mean of `subgoal_progress` over the rows that carry it.
pub fn mean_subgoal_progress<'a>(rows: impl IntoIterator<Item = &'a EpisodeResult>) -> Option<f64> {
    let p: Vec<f64> = rows
        .into_iter()
        .filter_map(|r| r.subgoal_progress())
        .collect();
    (!p.is_empty()).then(|| p.iter().sum::<f64>() / p.len() as f64)
}

pub fn summarize(task: &str, mode: ExecutionMode, rows: &[EpisodeResult]) -> RunSummary {
    let n = rows.len();
    let s = rows.iter().filter(|r| r.success).count();
    let ci = clopper_pearson(s as u64, n as u64, 0.95)
        .map(|i| (i.lo, i.hi))
        .unwrap_or((0.0, 1.0));
    let mean =
        |f: &dyn Fn(&EpisodeResult) -> f64| rows.iter().map(f).sum::<f64>() / n.max(1) as f64;
    let (grasp_rate, lift_rate) = grasp_and_lift_rates(rows);
    RunSummary {
        task: task.to_string(),
        mode: mode_name(mode).to_string(),
        episodes: n,
        successes: s,
        success_rate: s as f64 / n.max(1) as f64,
        success_interval_95: ci,
        policy_calls_per_episode: mean(&|r| r.policy_calls as f64),
        interventions_per_episode: mean(&|r| r.interventions as f64),
        sim_unstable: rows.iter().filter(|r| r.sim_unstable).count(),
        subgoal_progress: mean_subgoal_progress(rows),
        grasp_rate,
        lift_rate,
    }
}

/// Options of `checkvla run`.
pub struct RunArgs {
    pub task: String,
    pub mode: ExecutionMode,
    pub episodes: usize,
    pub seed: u64,
    pub perturb: Option<String>,
    pub log: Option<PathBuf>,
    pub out: Option<PathBuf>,
    pub assets: AssetPaths,
    /// Kitchens the episodes run on (test by default; train shows how well the policy fits).
    pub split: Split,
}

pub fn run(args: &RunArgs, settings: &Settings) -> Result<(Vec<EpisodeResult>, RunSummary)> {
    if let Some(p) = &args.perturb {
        // validate before loading anything
        let p = crate::kitchen::perturb::Perturbation::parse(p, 0)?;
        p.check_applicable(&crate::kitchen::tasks::task(&args.task)?)?;
    }
    let specs = episode_specs(
        &args.task,
        args.mode,
        args.episodes,
        args.seed,
        args.perturb.as_deref(),
        args.split,
    )?;
    let models = Models::load(&args.assets, args.mode, settings)?;
    if let Trigger::Conformal(c) = &models.trigger {
        if c.quantile.infinite {
            eprintln!(
                "note: the calibration's q̂_α is +∞ (index {} > n = {}): the verifier runs but cannot trigger; recalibrate with a policy that succeeds more often",
                c.quantile.index, c.quantile.n
            );
        }
    }
    let cache = WorldCache::default();
    if let Some(dir) = &args.out {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let config = crate::config::to_toml(settings)?;
        let identity = serde_json::json!({
            "command": "run",
            "task": args.task,
            "mode": mode_name(args.mode),
            "specs": serde_json::to_value(&specs)?,
            "settings": settings.hash(),
            "models": models.provenance,
        });
        super::batch::claim_results(&dir.join("episodes.jsonl"), &identity, &config)?;
        std::fs::write(dir.join("config.toml"), config)?;
    }
    let results_path = args.out.as_ref().map(|d| d.join("episodes.jsonl"));
    let jobs: Vec<u64> = (0..specs.len() as u64).collect();
    let log_path = |i: usize| -> Option<PathBuf> {
        let p = args.log.as_ref()?;
        if specs.len() == 1 {
            Some(p.clone())
        } else {
            let stem = p.file_stem().and_then(|s| s.to_str()).unwrap_or("episode");
            Some(p.with_file_name(format!("{stem}-{i:03}.mcap")))
        }
    };
    let rows = run_jobs("episodes", &jobs, results_path.as_deref(), |j| {
        let spec = &specs[j as usize];
        let world = cache.get(spec.kitchen_seed)?;
        run_spec(
            &world,
            spec,
            settings,
            &models,
            log_path(j as usize).as_deref(),
        )
    })?;
    let rows: Vec<EpisodeResult> = rows.into_values().collect();
    let summary = summarize(&args.task, args.mode, &rows);
    if let Some(dir) = &args.out {
        std::fs::write(
            dir.join("summary.json"),
            serde_json::to_string_pretty(&summary)?,
        )?;
    }
    Ok((rows, summary))
}
