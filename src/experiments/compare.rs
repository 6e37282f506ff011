//! Paired comparison of execution modes (full CheckVLA, invocation-matched periodic
//! replanning, open loop, ...) over identical episode specs — same task, kitchen, episode seed
//! and perturbation, so every mode sees the same initial state and the same per-call policy
//! noise — on clean and perturbed episodes: per-episode rows (resumable JSONL), a summary per
//! mode and condition (success with exact intervals, calls, interventions, harm and rescue vs
//! the open-loop reference, exact McNemar, paired bootstrap), JSON, markdown and PNG outputs.
//! It does not branch from snapshots (that is `paired`) and does not train or calibrate.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use anyhow::{Context, Result};
use checkvla_control::{ChunkPolicy, ControlConfig, ExecutionMode, Monitor};
use checkvla_obs::Observation;
use checkvla_stats::{
    hierarchical_paired_bootstrap, mcnemar_exact_counts, paired_bootstrap, BootstrapInterval,
    BootstrapOptions, McNemar, Paired, Rate, Summary, TaskPairs,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::batch::run_jobs;
use super::episode::{run_episode, EpisodeResult, EpisodeSpec};
use crate::kitchen::world::KitchenWorld;
use crate::report::plot::{
    write_atomic, write_category_plot, CategoryGroup, CategoryPlot, CategoryStyle, Estimate,
};
use crate::report::tables::{fmt_diff_pp, fmt_f, fmt_p, fmt_rate, Table};
use crate::settings::Settings;

/// One paired unit: every mode runs exactly this (task, kitchen, episode seed, perturbation).
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct PairedSpec {
    pub task: String,
    pub kitchen_seed: u64,
    pub episode_seed: u64,
    /// `FAMILY[:SEVERITY][@TICK|@PHASE]`; `None` = clean
    pub perturbation: Option<String>,
}

impl PairedSpec {
    pub fn condition(&self) -> Condition {
        if self.perturbation.is_some() {
            Condition::Perturbed
        } else {
            Condition::Clean
        }
    }

    /// The episode spec of this unit under `mode`.
    pub fn episode(&self, mode: ExecutionMode) -> EpisodeSpec {
        EpisodeSpec {
            task: self.task.clone(),
            kitchen_seed: self.kitchen_seed,
            episode_seed: self.episode_seed,
            mode,
            perturbation: self.perturbation.clone(),
        }
    }

    fn matches(&self, r: &EpisodeResult) -> bool {
        r.task == self.task
            && r.kitchen_seed == self.kitchen_seed
            && r.episode_seed == self.episode_seed
            && r.perturbation == self.perturbation
    }
}

/// Clean or perturbed episodes (summaries never mix them).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Condition {
    Clean,
    Perturbed,
}

impl Condition {
    pub fn as_str(self) -> &'static str {
        match self {
            Condition::Clean => "clean",
            Condition::Perturbed => "perturbed",
        }
    }
}

/// Stable name of a mode (its serde spelling, e.g. `check_vla`).
pub fn mode_name(mode: ExecutionMode) -> String {
    serde_json::to_value(mode)
        .ok()
        .and_then(|v| v.as_str().map(str::to_string))
        .unwrap_or_else(|| format!("{mode:?}"))
}

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Episode seed of the `k`-th episode of (task, kitchen): a hash of
/// (base, task name, kitchen seed, k), so units are independent yet reproducible.
pub fn episode_seed(base: u64, task: &str, kitchen_seed: u64, k: u64) -> u64 {
    let t = task.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
    });
    splitmix(splitmix(splitmix(base ^ t) ^ kitchen_seed) ^ k)
}

/// The comparison's units: for every task × kitchen seed × k < `episodes_per_kitchen`, one
/// clean unit and one perturbed unit per entry of `perturbations`, all sharing that episode
/// seed (so clean and perturbed episodes start from the same initial state).
pub fn paired_specs(
    tasks: &[String],
    kitchen_seeds: &[u64],
    episodes_per_kitchen: usize,
    seed_base: u64,
    perturbations: &[String],
) -> Result<Vec<PairedSpec>> {
    for t in tasks {
        crate::kitchen::tasks::task(t)?;
    }
    for p in perturbations {
        crate::kitchen::perturb::Perturbation::parse(p, 0)
            .with_context(|| format!("perturbation `{p}`"))?;
    }
    let mut out = Vec::new();
    for task in tasks {
        for &ks in kitchen_seeds {
            for k in 0..episodes_per_kitchen as u64 {
                let es = episode_seed(seed_base, task, ks, k);
                let base = PairedSpec {
                    task: task.clone(),
                    kitchen_seed: ks,
                    episode_seed: es,
                    perturbation: None,
                };
                out.push(base.clone());
                for p in perturbations {
                    out.push(PairedSpec {
                        perturbation: Some(p.clone()),
                        ..base.clone()
                    });
                }
            }
        }
    }
    Ok(out)
}

// ---- invocation matching -------------------------------------------------------------------

/// How the periodic baseline's replan interval is chosen.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum IntervalRule {
    /// Invocation-matched (default): run CheckVLA first on the same units, then pick
    /// `I* = argmin_{I ∈ [1, H]} | mean_i N_per(T_i; I) − mean_i N_cv,i |` over every unit
    /// (clean and perturbed pooled: one baseline configuration, as deployed), where `T_i` and
    /// `N_cv,i` are CheckVLA's ticks and policy calls on unit i and `N_per(T; I)` is the exact
    /// call count of the periodic schedule over T ticks ([`periodic_calls`]). Ties go to the
    /// larger I (fewer replans). The realised periodic calls are reported beside the target.
    #[default]
    MatchCheckVla,
    /// A fixed interval, e.g. the paper's validation-tuned 39 ticks.
    Fixed { ticks: u32 },
}

/// Policy calls the periodic schedule makes in an episode of `ticks` ticks, mirroring the
/// loop: a commit at tick 0 and whenever the active chunk runs out, and a replan at every tick
/// `t ≡ 0 (mod interval)` with no replan in flight and room for a suffix (`j + d_lat < H`),
/// deployed `d_lat` ticks later with origin at its start tick (scheduled latency).
pub fn periodic_calls(ticks: u64, interval: u32, chunk_len: usize, d_lat: u32) -> u64 {
    let (h, i, d) = (
        chunk_len as u64,
        u64::from(interval.max(1)),
        u64::from(d_lat),
    );
    let mut calls = 0;
    let mut origin: Option<u64> = None;
    let mut in_flight: Option<u64> = None; // start tick of a pending replan
    for t in 0..ticks {
        if let Some(s) = in_flight.filter(|s| s + d == t) {
            origin = Some(s);
            in_flight = None;
        }
        let exhausted = origin.is_none_or(|o| t - o >= h);
        if exhausted {
            in_flight = None;
            calls += 1;
            origin = Some(t);
        } else if in_flight.is_none() && t % i == 0 && (t - origin.unwrap_or(t)) + d < h {
            calls += 1;
            if d == 0 {
                origin = Some(t);
            } else {
                in_flight = Some(t);
            }
        }
    }
    calls
}

/// The interval used for the periodic baseline and how it was chosen.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct IntervalChoice {
    pub rule: IntervalRule,
    pub interval_ticks: u32,
    /// CheckVLA's mean calls per episode (the matching target)
    pub target_calls_per_episode: Option<f64>,
    /// mean of `N_per(T_i; I*)` over CheckVLA's episode lengths
    pub predicted_calls_per_episode: Option<f64>,
    /// the periodic runs' measured mean calls per episode
    pub realised_calls_per_episode: Option<f64>,
}

/// Picks the invocation-matched interval from CheckVLA's (ticks, calls) per episode.
pub fn match_interval(checkvla: &[(u64, u64)], cfg: &ControlConfig) -> Result<IntervalChoice> {
    anyhow::ensure!(
        !checkvla.is_empty(),
        "invocation matching needs CheckVLA episodes on the same units"
    );
    let n = checkvla.len() as f64;
    let target = checkvla.iter().map(|&(_, c)| c as f64).sum::<f64>() / n;
    let mut best: Option<(f64, u32, f64)> = None;
    for i in 1..=cfg.chunk_len as u32 {
        let mean = checkvla
            .iter()
            .map(|&(t, _)| periodic_calls(t, i, cfg.chunk_len, cfg.d_lat_ticks) as f64)
            .sum::<f64>()
            / n;
        let gap = (mean - target).abs();
        if best.is_none_or(|(g, _, _)| gap <= g + 1e-12) {
            best = Some((gap, i, mean));
        }
    }
    let (_, interval, predicted) = best.context("no candidate interval")?;
    Ok(IntervalChoice {
        rule: IntervalRule::MatchCheckVla,
        interval_ticks: interval,
        target_calls_per_episode: Some(target),
        predicted_calls_per_episode: Some(predicted),
        realised_calls_per_episode: None,
    })
}

// ---- running -------------------------------------------------------------------------------

/// What to compare.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CompareOptions {
    pub modes: Vec<ExecutionMode>,
    pub interval: IntervalRule,
    /// The mode harm, rescue, McNemar and the success difference are measured against.
    pub reference: ExecutionMode,
    pub bootstrap: BootstrapOptions,
    /// Seed of the bootstrap resampling.
    pub bootstrap_seed: u64,
}

impl Default for CompareOptions {
    fn default() -> Self {
        CompareOptions {
            modes: vec![
                ExecutionMode::CheckVla,
                ExecutionMode::Periodic,
                ExecutionMode::OpenLoop,
            ],
            interval: IntervalRule::MatchCheckVla,
            reference: ExecutionMode::OpenLoop,
            bootstrap: BootstrapOptions {
                n_resamples: 2000,
                ..BootstrapOptions::default()
            },
            bootstrap_seed: 0,
        }
    }
}

/// One per-episode row of the results file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CompareRow {
    pub unit: usize,
    /// set for periodic rows
    pub periodic_interval_ticks: Option<u32>,
    pub result: EpisodeResult,
}

/// Paired statistics of one mode against the reference mode on the same units.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VersusReference {
    pub reference: ExecutionMode,
    pub pairs: usize,
    /// P(fail under mode | reference succeeded on the same unit)
    pub harm: Option<Rate>,
    /// P(success under mode | reference failed on the same unit)
    pub rescue: Option<Rate>,
    /// exact McNemar on the discordant pairs (improved = mode succeeded, reference failed)
    pub mcnemar: McNemar,
    /// success(mode) − success(reference): paired bootstrap (hierarchical over tasks, then
    /// episodes, when more than one task is present; flat over episodes otherwise)
    pub success_difference: Option<BootstrapInterval>,
    pub hierarchical: bool,
}

/// One unit's outcome under the reference and under the compared mode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PairOutcome {
    pub task: String,
    pub reference_success: bool,
    pub method_success: bool,
}

/// Harm, rescue, McNemar and the bootstrap interval of the success difference from pairs.
pub fn versus_reference(
    reference: ExecutionMode,
    pairs: &[PairOutcome],
    bootstrap: &BootstrapOptions,
    rng_seed: u64,
) -> VersusReference {
    let count = |f: &dyn Fn(&PairOutcome) -> bool| pairs.iter().filter(|p| f(p)).count() as u64;
    let ref_ok = count(&|p| p.reference_success);
    let ref_fail = pairs.len() as u64 - ref_ok;
    let harmed = count(&|p| p.reference_success && !p.method_success);
    let rescued = count(&|p| !p.reference_success && p.method_success);
    let mut by_task: BTreeMap<&str, Vec<Paired>> = BTreeMap::new();
    for p in pairs {
        by_task.entry(p.task.as_str()).or_default().push(Paired {
            baseline: p.reference_success as u8 as f64,
            treatment: p.method_success as u8 as f64,
        });
    }
    let hierarchical = by_task.len() > 1;
    let mut rng = ChaCha8Rng::seed_from_u64(rng_seed);
    let success_difference = if pairs.is_empty() {
        None
    } else if hierarchical {
        let tasks: Vec<TaskPairs> = by_task
            .into_iter()
            .map(|(t, pairs)| TaskPairs {
                task: t.to_string(),
                pairs,
            })
            .collect();
        hierarchical_paired_bootstrap(&tasks, bootstrap, &mut rng).ok()
    } else {
        let flat: Vec<Paired> = by_task.into_values().flatten().collect();
        paired_bootstrap(&flat, bootstrap, &mut rng).ok()
    };
    VersusReference {
        reference,
        pairs: pairs.len(),
        harm: Rate::new(harmed, ref_ok),
        rescue: Rate::new(rescued, ref_fail),
        mcnemar: mcnemar_exact_counts(rescued, harmed),
        success_difference,
        hierarchical,
    }
}

/// Summary of one mode on one condition.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModeSummary {
    pub mode: ExecutionMode,
    pub condition: Condition,
    pub periodic_interval_ticks: Option<u32>,
    pub episodes: usize,
    pub success: Option<Rate>,
    /// mean over tasks of each task's success rate
    pub task_weighted_success: Option<f64>,
    pub calls_per_episode: Option<Summary>,
    pub interventions_per_episode: f64,
    pub deployed_rewrites_per_episode: f64,
    pub switch_jump: Option<Summary>,
    pub sim_unstable: usize,
    /// `None` for the reference mode itself or when the reference was not run
    pub versus_reference: Option<VersusReference>,
}

/// Everything a comparison produced.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Comparison {
    pub options: CompareOptions,
    pub units: Vec<PairedSpec>,
    pub interval: Option<IntervalChoice>,
    pub rows: Vec<CompareRow>,
    pub summaries: Vec<ModeSummary>,
}

const MODE_STRIDE: u64 = 64;

/// Runs every unit under every mode through `run` (one call per episode, any thread) and
/// summarises. `run(unit, mode, control)` must be deterministic in its arguments; `control` is
/// `base` with the periodic interval set. With `results`, rows go to that JSONL file as they
/// finish and a rerun skips the episodes already there (the file must come from the same
/// units and modes).
pub fn run_comparison<R>(
    units: &[PairedSpec],
    opts: &CompareOptions,
    base: &ControlConfig,
    results: Option<&Path>,
    run: R,
) -> Result<Comparison>
where
    R: Fn(&PairedSpec, ExecutionMode, &ControlConfig) -> Result<EpisodeResult> + Sync,
{
    anyhow::ensure!(
        !units.is_empty(),
        "a comparison needs at least one episode spec"
    );
    anyhow::ensure!(
        !opts.modes.is_empty(),
        "a comparison needs at least one mode"
    );
    anyhow::ensure!(
        opts.modes.len() as u64 <= MODE_STRIDE,
        "at most {MODE_STRIDE} modes"
    );
    let mut seen = std::collections::BTreeSet::new();
    for m in &opts.modes {
        anyhow::ensure!(
            seen.insert(mode_name(*m)),
            "mode {} listed twice",
            mode_name(*m)
        );
    }
    base.validate()?;
    let periodic = opts
        .modes
        .iter()
        .position(|m| *m == ExecutionMode::Periodic);
    let matched = matches!(opts.interval, IntervalRule::MatchCheckVla) && periodic.is_some();
    if matched {
        anyhow::ensure!(
            opts.modes.contains(&ExecutionMode::CheckVla),
            "invocation-matched periodic replanning needs check_vla among the modes (or use a fixed interval)"
        );
    }
    if let IntervalRule::Fixed { ticks } = opts.interval {
        anyhow::ensure!(ticks >= 1, "the periodic interval must be at least 1 tick");
    }
    let job = |u: usize, m: usize| u as u64 * MODE_STRIDE + m as u64;
    let run_phase = |modes: &[usize], interval: Option<u32>| -> Result<Vec<CompareRow>> {
        let jobs: Vec<u64> = (0..units.len())
            .flat_map(|u| modes.iter().map(move |&m| job(u, m)))
            .collect();
        let label = if modes.len() == 1 {
            format!("compare {}", mode_name(opts.modes[modes[0]]))
        } else {
            "compare".to_string()
        };
        let done = run_jobs(&label, &jobs, results, |id| {
            let (u, m) = ((id / MODE_STRIDE) as usize, (id % MODE_STRIDE) as usize);
            let mode = opts.modes[m];
            let mut cfg = base.clone();
            let periodic_interval_ticks = (mode == ExecutionMode::Periodic)
                .then(|| interval.unwrap_or(cfg.periodic_interval_ticks));
            if let Some(i) = periodic_interval_ticks {
                cfg.periodic_interval_ticks = i;
            }
            let result = run(&units[u], mode, &cfg)?;
            Ok(CompareRow {
                unit: u,
                periodic_interval_ticks,
                result,
            })
        })?;
        let mut rows = Vec::with_capacity(done.len());
        for (id, row) in done {
            let (u, m) = ((id / MODE_STRIDE) as usize, (id % MODE_STRIDE) as usize);
            let want_interval = (opts.modes[m] == ExecutionMode::Periodic)
                .then(|| interval.unwrap_or(base.periodic_interval_ticks));
            if row.unit != u
                || !units[u].matches(&row.result)
                || row.result.mode != opts.modes[m]
                || row.periodic_interval_ticks != want_interval
            {
                anyhow::bail!(
                    "{}: job {id} holds a different episode ({} kitchen {} seed {} {}, interval {:?}) than this comparison expects; use a fresh results file",
                    results.map(|p| p.display().to_string()).unwrap_or_default(),
                    row.result.task,
                    row.result.kitchen_seed,
                    row.result.episode_seed,
                    mode_name(row.result.mode),
                    row.periodic_interval_ticks
                );
            }
            rows.push(row);
        }
        Ok(rows)
    };
    let all: Vec<usize> = (0..opts.modes.len()).collect();
    let (mut rows, interval) = if matched {
        let p = periodic.unwrap_or(0);
        let first: Vec<usize> = all.iter().copied().filter(|&m| m != p).collect();
        let rows = run_phase(&first, None)?;
        let cv: Vec<(u64, u64)> = rows
            .iter()
            .filter(|r| r.result.mode == ExecutionMode::CheckVla)
            .map(|r| (r.result.ticks, r.result.policy_calls))
            .collect();
        let mut choice = match_interval(&cv, base)?;
        let mut rows = rows;
        let prows = run_phase(&[p], Some(choice.interval_ticks))?;
        choice.realised_calls_per_episode =
            mean(prows.iter().map(|r| r.result.policy_calls as f64));
        rows.extend(prows);
        (rows, Some(choice))
    } else {
        let fixed = match opts.interval {
            IntervalRule::Fixed { ticks } => ticks,
            IntervalRule::MatchCheckVla => base.periodic_interval_ticks,
        };
        let rows = run_phase(&all, Some(fixed))?;
        let choice = periodic.map(|_| IntervalChoice {
            rule: opts.interval,
            interval_ticks: fixed,
            target_calls_per_episode: None,
            predicted_calls_per_episode: None,
            realised_calls_per_episode: mean(
                rows.iter()
                    .filter(|r| r.result.mode == ExecutionMode::Periodic)
                    .map(|r| r.result.policy_calls as f64),
            ),
        });
        (rows, choice)
    };
    rows.sort_by_key(|r| {
        (
            r.unit,
            opts.modes
                .iter()
                .position(|m| *m == r.result.mode)
                .unwrap_or(0),
        )
    });
    let summaries = summarise(units, opts, &rows)?;
    Ok(Comparison {
        options: opts.clone(),
        units: units.to_vec(),
        interval,
        rows,
        summaries,
    })
}

fn mean(v: impl Iterator<Item = f64>) -> Option<f64> {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    (n > 0).then(|| s / n as f64)
}

/// Per (mode, condition) summaries from rows (sorted by mode order, then clean, perturbed).
pub fn summarise(
    units: &[PairedSpec],
    opts: &CompareOptions,
    rows: &[CompareRow],
) -> Result<Vec<ModeSummary>> {
    let mut by: BTreeMap<(usize, String), &CompareRow> = BTreeMap::new();
    for r in rows {
        anyhow::ensure!(r.unit < units.len(), "row for unknown unit {}", r.unit);
        by.insert((r.unit, mode_name(r.result.mode)), r);
    }
    let mut out = Vec::new();
    for (mi, &mode) in opts.modes.iter().enumerate() {
        for cond in [Condition::Clean, Condition::Perturbed] {
            let sel: Vec<&CompareRow> = (0..units.len())
                .filter(|&u| units[u].condition() == cond)
                .filter_map(|u| by.get(&(u, mode_name(mode))).copied())
                .collect();
            if sel.is_empty() {
                continue;
            }
            let n = sel.len();
            let succ = sel.iter().filter(|r| r.result.success).count();
            let mut per_task: BTreeMap<&str, (usize, usize)> = BTreeMap::new();
            for r in &sel {
                let e = per_task.entry(r.result.task.as_str()).or_default();
                e.0 += r.result.success as usize;
                e.1 += 1;
            }
            let tws = mean(per_task.values().map(|(s, n)| *s as f64 / *n as f64));
            let calls: Vec<f64> = sel.iter().map(|r| r.result.policy_calls as f64).collect();
            let jumps: Vec<f64> = sel
                .iter()
                .flat_map(|r| r.result.switch_jumps.iter().map(|&j| j as f64))
                .collect();
            let versus_reference = (mode != opts.reference && opts.modes.contains(&opts.reference))
                .then(|| {
                    let pairs: Vec<PairOutcome> = sel
                        .iter()
                        .filter_map(|r| {
                            by.get(&(r.unit, mode_name(opts.reference)))
                                .map(|base| PairOutcome {
                                    task: r.result.task.clone(),
                                    reference_success: base.result.success,
                                    method_success: r.result.success,
                                })
                        })
                        .collect();
                    let seed =
                        splitmix(opts.bootstrap_seed ^ splitmix(mi as u64 * 2 + cond as u64));
                    versus_reference(opts.reference, &pairs, &opts.bootstrap, seed)
                });
            out.push(ModeSummary {
                mode,
                condition: cond,
                periodic_interval_ticks: sel.iter().find_map(|r| r.periodic_interval_ticks),
                episodes: n,
                success: Rate::new(succ as u64, n as u64),
                task_weighted_success: tws,
                calls_per_episode: Summary::of(&calls),
                interventions_per_episode: mean(sel.iter().map(|r| r.result.interventions as f64))
                    .unwrap_or(0.0),
                deployed_rewrites_per_episode: mean(
                    sel.iter().map(|r| r.result.deployed_rewrites as f64),
                )
                .unwrap_or(0.0),
                switch_jump: Summary::of(&jumps),
                sim_unstable: sel.iter().filter(|r| r.result.sim_unstable).count(),
                versus_reference,
            });
        }
    }
    Ok(out)
}

/// Runs the comparison in the kitchen: a fresh policy and monitor from the factories for
/// every episode (a real checkpoint or a test double), kitchens built once per seed.
pub fn run_kitchen_comparison<P, M, FP, FM>(
    units: &[PairedSpec],
    opts: &CompareOptions,
    settings: &Settings,
    results: Option<&Path>,
    make_policy: FP,
    make_monitor: FM,
) -> Result<Comparison>
where
    P: ChunkPolicy<Observation>,
    M: Monitor<Observation>,
    FP: Fn() -> P + Sync,
    FM: Fn() -> M + Sync,
{
    let worlds = WorldCache::default();
    run_comparison(
        units,
        opts,
        &settings.control,
        results,
        |unit, mode, control| {
            let world = worlds.get(unit.kitchen_seed)?;
            let mut s = settings.clone();
            s.control = control.clone();
            let mut policy = make_policy();
            let mut monitor = make_monitor();
            let (r, _) = run_episode(
                &world,
                &unit.episode(mode),
                &s,
                &mut policy,
                &mut monitor,
                None,
            )?;
            Ok(r)
        },
    )
}

/// Kitchens built on first use and shared across threads.
#[derive(Default)]
pub struct WorldCache(Mutex<BTreeMap<u64, WorldSlot>>);

type WorldSlot = Arc<Mutex<Option<Arc<KitchenWorld>>>>;

impl WorldCache {
    /// The kitchen of `seed` (built once; concurrent callers of other seeds do not wait).
    pub fn get(&self, seed: u64) -> Result<Arc<KitchenWorld>> {
        let slot = {
            let mut map = self
                .0
                .lock()
                .map_err(|_| anyhow::anyhow!("world cache poisoned"))?;
            Arc::clone(map.entry(seed).or_default())
        };
        let mut slot = slot
            .lock()
            .map_err(|_| anyhow::anyhow!("world cache poisoned"))?;
        if let Some(w) = slot.as_ref() {
            return Ok(Arc::clone(w));
        }
        let w = Arc::new(
            KitchenWorld::build(seed).with_context(|| format!("building kitchen {seed}"))?,
        );
        *slot = Some(Arc::clone(&w));
        Ok(w)
    }
}

// ---- outputs -------------------------------------------------------------------------------

impl Comparison {
    /// The summary as a markdown document (interval choice, then one table row per mode and
    /// condition).
    pub fn to_markdown(&self) -> String {
        let mut md = String::from("# Paired comparison\n\n");
        let n_clean = self
            .units
            .iter()
            .filter(|u| u.perturbation.is_none())
            .count();
        md.push_str(&format!(
            "{} units ({} clean, {} perturbed); every mode runs the same task, kitchen, episode seed and perturbation.\n\n",
            self.units.len(),
            n_clean,
            self.units.len() - n_clean
        ));
        if let Some(c) = &self.interval {
            match c.rule {
                IntervalRule::MatchCheckVla => md.push_str(&format!(
                    "Periodic replanning every {} ticks, invocation-matched to CheckVLA: target {} calls/episode, predicted {}, realised {}.\n\n",
                    c.interval_ticks,
                    fmt_f(c.target_calls_per_episode, 2),
                    fmt_f(c.predicted_calls_per_episode, 2),
                    fmt_f(c.realised_calls_per_episode, 2)
                )),
                IntervalRule::Fixed { ticks } => md.push_str(&format!(
                    "Periodic replanning every {ticks} ticks (fixed), {} calls/episode.\n\n",
                    fmt_f(c.realised_calls_per_episode, 2)
                )),
            }
        }
        let r = mode_name(self.options.reference);
        let mut t = Table::new(&[
            "mode".to_string(),
            "condition".into(),
            "n".into(),
            "success [95% CI]".into(),
            "calls/ep".into(),
            "interventions/ep".into(),
            format!("harm vs {r}"),
            format!("rescue vs {r}"),
            format!("Δ success vs {r} [95% CI]"),
            "McNemar p".into(),
        ]);
        for s in &self.summaries {
            let v = s.versus_reference.as_ref();
            let mut name = mode_name(s.mode);
            if let Some(i) = s.periodic_interval_ticks {
                name.push_str(&format!(" ({i})"));
            }
            t.push(&[
                name,
                s.condition.as_str().to_string(),
                s.episodes.to_string(),
                fmt_rate(s.success.as_ref()),
                fmt_f(s.calls_per_episode.as_ref().map(|c| c.mean), 2),
                format!("{:.2}", s.interventions_per_episode),
                fmt_rate(v.and_then(|v| v.harm.as_ref())),
                fmt_rate(v.and_then(|v| v.rescue.as_ref())),
                fmt_diff_pp(v.and_then(|v| v.success_difference.as_ref())),
                fmt_p(v.map(|v| v.mcnemar.p_value)),
            ]);
        }
        md.push_str(&t.to_markdown());
        md
    }

    /// Success per mode (bars with exact 95% intervals), clean and perturbed side by side.
    pub fn success_plot(&self) -> CategoryPlot {
        self.per_mode_plot("Task success by execution mode", "success rate", |s| {
            s.success
                .map(|r| Estimate::with_interval(r.rate, r.interval.lo, r.interval.hi))
        })
        .with_range((0.0, 1.05))
    }

    /// Mean policy calls per episode per mode, with the interquartile range.
    pub fn calls_plot(&self) -> CategoryPlot {
        self.per_mode_plot("Policy calls per episode", "calls per episode", |s| {
            s.calls_per_episode
                .map(|c| Estimate::with_interval(c.mean, c.q1, c.q3))
        })
    }

    fn per_mode_plot(
        &self,
        title: &str,
        y_label: &str,
        value: impl Fn(&ModeSummary) -> Option<Estimate>,
    ) -> CategoryPlot {
        let mut p = CategoryPlot::new(title, "execution mode", y_label);
        p.categories = self
            .options
            .modes
            .iter()
            .map(|&m| {
                let i = self
                    .summaries
                    .iter()
                    .find(|s| s.mode == m)
                    .and_then(|s| s.periodic_interval_ticks);
                match i {
                    Some(i) => format!("{} every {i}", mode_name(m)),
                    None => mode_name(m),
                }
            })
            .collect();
        for cond in [Condition::Clean, Condition::Perturbed] {
            if !self.summaries.iter().any(|s| s.condition == cond) {
                continue;
            }
            p.groups.push(CategoryGroup {
                label: cond.as_str().into(),
                values: self
                    .options
                    .modes
                    .iter()
                    .map(|&m| {
                        self.summaries
                            .iter()
                            .find(|s| s.mode == m && s.condition == cond)
                            .and_then(&value)
                    })
                    .collect(),
                color: None,
            });
        }
        p.style = CategoryStyle::Bars;
        p
    }

    /// Writes `summary.json`, `summary.md`, `success.png` and `calls.png` into `dir`.
    pub fn write(&self, dir: &Path) -> Result<Vec<PathBuf>> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let summary = serde_json::json!({
            "options": self.options,
            "interval": self.interval,
            "units": self.units.len(),
            "summaries": self.summaries,
        });
        let paths = [
            dir.join("summary.json"),
            dir.join("summary.md"),
            dir.join("success.png"),
            dir.join("calls.png"),
        ];
        write_atomic(
            &paths[0],
            serde_json::to_string_pretty(&summary)?.as_bytes(),
        )?;
        write_atomic(&paths[1], self.to_markdown().as_bytes())?;
        write_category_plot(&paths[2], &self.success_plot())?;
        write_category_plot(&paths[3], &self.calls_plot())?;
        Ok(paths.to_vec())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn open_loop_call_count_is_one_per_chunk_and_intervals_below_h_replan_every_interval() {
        // I = H never replans mid-chunk: ⌈T/H⌉
        assert_eq!(periodic_calls(180, 50, 50, 3), 4);
        // I = 39 < H − d_lat: commit at 0, replans at 39, 78, ...
        assert_eq!(periodic_calls(180, 39, 50, 3), 1 + 179 / 39);
        assert_eq!(periodic_calls(0, 10, 50, 3), 0);
    }

    #[test]
    fn matching_picks_the_interval_whose_calls_are_closest() {
        let cfg = ControlConfig::default();
        // CheckVLA made ⌈T/H⌉ + 2 calls on 200-tick episodes
        let cv = vec![(200, 6); 5];
        let c = match_interval(&cv, &cfg).unwrap();
        let got = periodic_calls(200, c.interval_ticks, 50, 3) as f64;
        assert!((got - 6.0).abs() <= 0.5, "{c:?}");
        assert!(match_interval(&[], &cfg).is_err());
    }
}
