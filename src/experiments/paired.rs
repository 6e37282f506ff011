//! First-trigger branch studies (supplementary "Metric Definitions", Eqs. supp_rescue and
//! supp_harm): run an episode until its first actionable alarm, freeze that snapshot, and
//! replay it under the reference continuation y⁰ (Continue) and under each repair rule — once
//! with later triggers disabled (one-shot rescue, harm, switch jump) and once with them enabled
//! (closed-loop / perturbed success). A list of d_lat values over the same snapshots gives the
//! latency sweep. It does not compare whole-episode modes (that is `compare`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use checkvla_control::{
    BranchAction, BranchPointOf, BranchSpec, ChunkPolicy, ControlConfig, EndReason, Env,
    EpisodeRecord, ExecutionMode, Monitor, NullSink, RewriteCause, RewriteRule, RunOptions, Runner,
    TriggerAction,
};
use checkvla_memory::MemoryConfig;
use checkvla_obs::Observation;
use checkvla_stats::{PairedOutcome, Rate, Summary};
use serde::{Deserialize, Serialize};

use super::batch::run_jobs;
use super::compare::{PairedSpec, WorldCache};
use super::episode::{EpisodeResult, EpisodeSpec};
use super::kitchen_env::KitchenLoopEnv;
use crate::kitchen::perturb::Perturbation;
use crate::report::plot::{
    write_atomic, write_category_plot, write_line_plot, CategoryGroup, CategoryPlot, Estimate,
    LinePlot, Series, SeriesStyle, PALETTE,
};
use crate::report::tables::{fmt_f, fmt_median_iqr, fmt_rate, Table};
use crate::settings::Settings;

/// One repair rule of a study, with a stable label for tables and plots.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BranchArm {
    pub label: String,
    pub action: BranchAction,
}

impl BranchArm {
    pub fn rewrite(label: &str, rule: RewriteRule) -> BranchArm {
        BranchArm {
            label: label.into(),
            action: BranchAction::Rewrite {
                rule,
                exceedance_override: None,
            },
        }
    }
}

/// The paper's fixed-trigger repair rows: guided suffix (full method), hard prefix with a full
/// rewrite, fixed w0 = 0.5, unconstrained, RTC inpainting, wait for the chunk boundary.
pub fn default_arms() -> Vec<BranchArm> {
    vec![
        BranchArm::rewrite("guided_suffix", RewriteRule::GuidedSuffix),
        BranchArm::rewrite(
            "hard_prefix_full_rewrite",
            RewriteRule::HardPrefixFullRewrite,
        ),
        BranchArm::rewrite("fixed_w0_0.5", RewriteRule::FixedW { w0: 0.5 }),
        BranchArm::rewrite("unconstrained", RewriteRule::Unconstrained),
        BranchArm::rewrite("rtc_inpainting", RewriteRule::RtcInpainting),
        BranchArm {
            label: "wait_for_boundary".into(),
            action: BranchAction::WaitForBoundary,
        },
    ]
}

/// What to branch.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BranchStudyOptions {
    pub arms: Vec<BranchArm>,
    /// Deployment delays to replay each arm at; empty = the config's `d_lat_ticks` only. The
    /// snapshot (and so the trigger) is captured once, at the config's d_lat.
    pub d_lats: Vec<u32>,
    /// Also run each arm with later triggers enabled (closed-loop success).
    pub closed_loop: bool,
}

impl Default for BranchStudyOptions {
    fn default() -> Self {
        BranchStudyOptions {
            arms: default_arms(),
            d_lats: Vec::new(),
            closed_loop: true,
        }
    }
}

impl BranchStudyOptions {
    /// The latency sweep: the guided-suffix rule only, at each of `d_lats`.
    pub fn latency_sweep(d_lats: &[u32]) -> BranchStudyOptions {
        BranchStudyOptions {
            arms: vec![BranchArm::rewrite(
                "guided_suffix",
                RewriteRule::GuidedSuffix,
            )],
            d_lats: d_lats.to_vec(),
            closed_loop: true,
        }
    }

    fn d_lats_or(&self, cfg: &ControlConfig) -> Vec<u32> {
        if self.d_lats.is_empty() {
            vec![cfg.d_lat_ticks]
        } else {
            self.d_lats.clone()
        }
    }

    fn validate(&self, cfg: &ControlConfig) -> Result<()> {
        let mut labels = std::collections::BTreeSet::new();
        for a in &self.arms {
            anyhow::ensure!(
                labels.insert(a.label.as_str()),
                "branch arm `{}` listed twice",
                a.label
            );
        }
        for &d in &self.d_lats_or(cfg) {
            let mut c = cfg.clone();
            c.d_lat_ticks = d;
            c.validate().with_context(|| format!("d_lat = {d}"))?;
        }
        Ok(())
    }
}

/// The captured first trigger t*.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FirstTrigger {
    pub tick: u64,
    pub risk: f32,
    pub threshold: f32,
    pub exceedance: f32,
}

/// One branch from the snapshot.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BranchOutcome {
    pub arm: String,
    pub d_lat_ticks: u32,
    pub later_triggers: bool,
    pub success: bool,
    pub end_reason: Option<EndReason>,
    pub ticks: u64,
    pub policy_calls: u64,
    /// trigger rewrites (and boundary replacements) deployed in the branch
    pub deployed_rewrites: usize,
    /// the rewrite could not be placed: fewer than d_lat + 1 old actions remained
    pub skipped_empty_suffix: bool,
    /// ‖a_new,d − a_old,j+d‖₂ of the first deployed rewrite (mid-chunk rewrites only)
    pub switch_jump: Option<f32>,
    pub d_eff_ticks: Option<u32>,
}

impl BranchOutcome {
    fn of(arm: &str, d_lat: u32, later: bool, r: &EpisodeRecord, t_star: u64) -> BranchOutcome {
        let first = r
            .rewrites
            .iter()
            .find(|w| w.trigger_tick == t_star && !matches!(w.cause, RewriteCause::Periodic));
        BranchOutcome {
            arm: arm.into(),
            d_lat_ticks: d_lat,
            later_triggers: later,
            success: r.success,
            end_reason: r.end_reason,
            ticks: r.ticks,
            policy_calls: r.policy_calls,
            deployed_rewrites: r.deployed_trigger_rewrites(),
            skipped_empty_suffix: r
                .triggers
                .iter()
                .any(|t| t.tick == t_star && t.action == TriggerAction::SkippedEmptySuffix),
            switch_jump: first.and_then(|w| w.switch_jump),
            d_eff_ticks: first.map(|w| w.d_eff_ticks),
        }
    }
}

/// Runs `env` from reset until the first actionable alarm (capturing a branch point there)
/// and on to the end under `opts.mode`.
#[allow(clippy::type_complexity)]
pub fn capture_first_trigger<E, P, M>(
    env: &mut E,
    policy: &mut P,
    monitor: &mut M,
    control: &ControlConfig,
    memory: &MemoryConfig,
    opts: &RunOptions,
) -> Result<(EpisodeRecord, Option<BranchPointOf<E, M>>)>
where
    E: Env,
    P: ChunkPolicy<E::Obs>,
    M: Monitor<E::Obs>,
{
    let mut sink = NullSink;
    let mut runner = Runner::new(
        env,
        policy,
        monitor,
        &mut sink,
        control.clone(),
        memory.clone(),
    )?;
    let mut o = opts.clone();
    o.capture_first_trigger = true;
    let out = runner.run(&o).context("capture run")?;
    Ok((out.record, out.first_trigger))
}

/// Replays `point` under `spec` with a fresh policy and monitor (the monitor is restored from
/// the snapshot) and `control`.
pub fn run_branch<E, P, M>(
    env: &mut E,
    point: &BranchPointOf<E, M>,
    spec: &BranchSpec,
    policy: &mut P,
    monitor: &mut M,
    control: &ControlConfig,
    memory: &MemoryConfig,
) -> Result<EpisodeRecord>
where
    E: Env,
    P: ChunkPolicy<E::Obs>,
    M: Monitor<E::Obs>,
{
    let mut sink = NullSink;
    let mut runner = Runner::new(
        env,
        policy,
        monitor,
        &mut sink,
        control.clone(),
        memory.clone(),
    )?;
    Ok(runner.run_branch(point, spec)?)
}

/// All branches of one snapshot: the reference continuation y⁰ (Continue, later triggers
/// disabled) and, for every d_lat and arm, the one-shot branch and (with `closed_loop`) the
/// branch with re-intervention.
#[allow(clippy::too_many_arguments)]
pub fn branch_all<E, P, M, FP, FM>(
    env: &mut E,
    point: &BranchPointOf<E, M>,
    opts: &BranchStudyOptions,
    control: &ControlConfig,
    memory: &MemoryConfig,
    make_policy: &FP,
    make_monitor: &FM,
) -> Result<(BranchOutcome, Vec<BranchOutcome>)>
where
    E: Env,
    P: ChunkPolicy<E::Obs>,
    M: Monitor<E::Obs>,
    FP: Fn() -> P,
    FM: Fn() -> M,
{
    let t_star = point.tick;
    let mut one = |action: BranchAction, later: bool, cfg: &ControlConfig| {
        let spec = BranchSpec {
            action,
            later_triggers: later,
        };
        run_branch(
            env,
            point,
            &spec,
            &mut make_policy(),
            &mut make_monitor(),
            cfg,
            memory,
        )
    };
    let r0 = one(BranchAction::Continue, false, control).context("reference branch")?;
    let reference = BranchOutcome::of("continue", control.d_lat_ticks, false, &r0, t_star);
    let mut out = Vec::new();
    for d in opts.d_lats_or(control) {
        let mut cfg = control.clone();
        cfg.d_lat_ticks = d;
        for arm in &opts.arms {
            let laters: &[bool] = if opts.closed_loop {
                &[false, true]
            } else {
                &[false]
            };
            for &later in laters {
                let r = one(arm.action, later, &cfg)
                    .with_context(|| format!("branch {} at d_lat {d}", arm.label))?;
                out.push(BranchOutcome::of(&arm.label, d, later, &r, t_star));
            }
        }
    }
    Ok((reference, out))
}

/// One study episode: the capture run and every branch from its first trigger.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BranchEpisode {
    pub unit: usize,
    pub spec: PairedSpec,
    /// the capture run (CheckVLA closed loop with the config's rule), start to end
    pub capture: EpisodeResult,
    /// `None`: no actionable alarm, no branches
    pub first_trigger: Option<FirstTrigger>,
    /// y⁰
    pub reference: Option<BranchOutcome>,
    pub branches: Vec<BranchOutcome>,
}

/// Runs the study in the kitchen: one job per unit (resumable JSONL in `results`), a fresh
/// policy and monitor from the factories for the capture run and for every branch.
pub fn run_kitchen_branch_study<P, M, FP, FM>(
    units: &[PairedSpec],
    opts: &BranchStudyOptions,
    settings: &Settings,
    results: Option<&Path>,
    make_policy: FP,
    make_monitor: FM,
) -> Result<BranchStudy>
where
    P: ChunkPolicy<Observation>,
    M: Monitor<Observation>,
    FP: Fn() -> P + Sync,
    FM: Fn() -> M + Sync,
{
    anyhow::ensure!(
        !units.is_empty(),
        "a branch study needs at least one episode spec"
    );
    settings.control.validate()?;
    opts.validate(&settings.control)?;
    let worlds = WorldCache::default();
    let jobs: Vec<u64> = (0..units.len() as u64).collect();
    let label = if opts.d_lats.len() > 1 {
        "sweep-latency"
    } else {
        "branch study"
    };
    let done = run_jobs(label, &jobs, results, |id| {
        let u = id as usize;
        let unit = &units[u];
        let world = worlds.get(unit.kitchen_seed)?;
        let task = crate::kitchen::tasks::task(&unit.task)?;
        let perturbation = unit
            .perturbation
            .as_deref()
            .map(|p| Perturbation::parse(p, unit.episode_seed))
            .transpose()?;
        let mut env = KitchenLoopEnv::new(world, task.clone(), settings.env.clone(), perturbation);
        let run_opts = RunOptions {
            seed: unit.episode_seed,
            mode: ExecutionMode::CheckVla,
            max_ticks: task.horizon_ticks() + 5,
            trace: false,
            capture_first_trigger: true,
        };
        let (record, point) = capture_first_trigger(
            &mut env,
            &mut make_policy(),
            &mut make_monitor(),
            &settings.control,
            &settings.memory,
            &run_opts,
        )?;
        let spec: EpisodeSpec = unit.episode(ExecutionMode::CheckVla);
        let capture = EpisodeResult::from_record(&spec, &record, &env, settings);
        let Some(point) = point else {
            return Ok(BranchEpisode {
                unit: u,
                spec: unit.clone(),
                capture,
                first_trigger: None,
                reference: None,
                branches: Vec::new(),
            });
        };
        let first_trigger = Some(FirstTrigger {
            tick: point.tick,
            risk: point.output.risk,
            threshold: point.output.threshold,
            exceedance: point.output.exceedance,
        });
        let (reference, branches) = branch_all(
            &mut env,
            &point,
            opts,
            &settings.control,
            &settings.memory,
            &make_policy,
            &make_monitor,
        )?;
        Ok(BranchEpisode {
            unit: u,
            spec: unit.clone(),
            capture,
            first_trigger,
            reference: Some(reference),
            branches,
        })
    })?;
    let expected: Vec<(String, u32, bool)> = expected_branches(opts, &settings.control);
    let mut episodes = Vec::with_capacity(done.len());
    for (id, ep) in done {
        let got: Vec<(String, u32, bool)> = ep
            .branches
            .iter()
            .map(|b| (b.arm.clone(), b.d_lat_ticks, b.later_triggers))
            .collect();
        let same_arms = ep.first_trigger.is_none() || got == expected;
        if ep.unit != id as usize || ep.spec != units[id as usize] || !same_arms {
            anyhow::bail!(
                "{}: job {id} was written by a different study (unit {:?}, branches {:?}); use a fresh results file",
                results.map(|p| p.display().to_string()).unwrap_or_default(),
                ep.spec,
                got
            );
        }
        episodes.push(ep);
    }
    let summary = summarise_branches(&episodes, opts, &settings.control);
    Ok(BranchStudy {
        options: opts.clone(),
        episodes,
        summary,
    })
}

fn expected_branches(opts: &BranchStudyOptions, cfg: &ControlConfig) -> Vec<(String, u32, bool)> {
    let mut v = Vec::new();
    for d in opts.d_lats_or(cfg) {
        for a in &opts.arms {
            v.push((a.label.clone(), d, false));
            if opts.closed_loop {
                v.push((a.label.clone(), d, true));
            }
        }
    }
    v
}

/// One arm at one d_lat, over every episode with a first trigger.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ArmSummary {
    pub arm: String,
    pub d_lat_ticks: u32,
    /// episodes branched (those with a first trigger)
    pub branched: usize,
    /// Eq. supp_rescue: P(yᵐ = 1 | y⁰ = 0), one-shot
    pub rescue: Option<Rate>,
    /// Eq. supp_harm: P(yᵐ = 0 | y⁰ = 1), one-shot
    pub harm: Option<Rate>,
    /// one-shot success over the branched episodes
    pub one_shot_success: Option<Rate>,
    /// re-intervention enabled, over every episode (untriggered ones keep the capture run's
    /// outcome, which no rule can change)
    pub closed_loop_success: Option<Rate>,
    /// the same over perturbed episodes only (the paper's perturbed success)
    pub perturbed_success: Option<Rate>,
    pub switch_jump: Option<Summary>,
    pub skipped_empty_suffix: usize,
    /// mean policy calls per episode of the closed-loop branches
    pub closed_loop_calls_per_episode: Option<f64>,
}

/// The study's summary.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BranchSummary {
    pub episodes: usize,
    pub branched: usize,
    /// y⁰ success over the branched episodes
    pub reference_success: Option<Rate>,
    /// first trigger tick minus perturbation onset, over branched perturbed episodes
    pub trigger_minus_onset_ticks: Option<Summary>,
    pub arms: Vec<ArmSummary>,
}

/// Everything a branch study produced.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BranchStudy {
    pub options: BranchStudyOptions,
    pub episodes: Vec<BranchEpisode>,
    pub summary: BranchSummary,
}

fn find_branch<'a>(
    e: &'a BranchEpisode,
    arm: &str,
    d_lat: u32,
    later: bool,
) -> Option<&'a BranchOutcome> {
    e.branches
        .iter()
        .find(|b| b.arm == arm && b.d_lat_ticks == d_lat && b.later_triggers == later)
}

fn mean(v: impl Iterator<Item = f64>) -> Option<f64> {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    (n > 0).then(|| s / n as f64)
}

/// Rescue, harm, switch jump and success per (arm, d_lat) from the episodes.
pub fn summarise_branches(
    episodes: &[BranchEpisode],
    opts: &BranchStudyOptions,
    cfg: &ControlConfig,
) -> BranchSummary {
    let branched: Vec<&BranchEpisode> = episodes.iter().filter(|e| e.reference.is_some()).collect();
    let y0 = |e: &BranchEpisode| e.reference.as_ref().is_some_and(|r| r.success);
    let mut arms = Vec::new();
    for d in opts.d_lats_or(cfg) {
        for a in &opts.arms {
            let pairs: Vec<PairedOutcome> = branched
                .iter()
                .filter_map(|e| {
                    find_branch(e, &a.label, d, false).map(|b| PairedOutcome {
                        id: e.unit.to_string(),
                        reference_success: y0(e),
                        method_success: b.success,
                    })
                })
                .collect();
            let one_shot: Vec<&BranchOutcome> = branched
                .iter()
                .filter_map(|e| find_branch(e, &a.label, d, false))
                .collect();
            let closed = |perturbed_only: bool| -> Option<Rate> {
                if !opts.closed_loop {
                    return None;
                }
                let sel: Vec<bool> = episodes
                    .iter()
                    .filter(|e| !perturbed_only || e.spec.perturbation.is_some())
                    .filter_map(|e| match &e.reference {
                        None => Some(e.capture.success),
                        Some(_) => find_branch(e, &a.label, d, true).map(|b| b.success),
                    })
                    .collect();
                Rate::new(sel.iter().filter(|s| **s).count() as u64, sel.len() as u64)
            };
            let jumps: Vec<f64> = one_shot
                .iter()
                .filter_map(|b| b.switch_jump.map(f64::from))
                .collect();
            arms.push(ArmSummary {
                arm: a.label.clone(),
                d_lat_ticks: d,
                branched: one_shot.len(),
                rescue: checkvla_stats::rescue(&pairs),
                harm: checkvla_stats::harm(&pairs),
                one_shot_success: Rate::new(
                    one_shot.iter().filter(|b| b.success).count() as u64,
                    one_shot.len() as u64,
                ),
                closed_loop_success: closed(false),
                perturbed_success: closed(true),
                switch_jump: Summary::of(&jumps),
                skipped_empty_suffix: one_shot.iter().filter(|b| b.skipped_empty_suffix).count(),
                closed_loop_calls_per_episode: mean(
                    branched
                        .iter()
                        .filter_map(|e| find_branch(e, &a.label, d, true))
                        .map(|b| b.policy_calls as f64),
                ),
            });
        }
    }
    let lags: Vec<f64> = branched
        .iter()
        .filter_map(|e| {
            let t = e.first_trigger.as_ref()?.tick as f64;
            e.capture.onset_tick.map(|o| t - o as f64)
        })
        .collect();
    BranchSummary {
        episodes: episodes.len(),
        branched: branched.len(),
        reference_success: Rate::new(
            branched.iter().filter(|e| y0(e)).count() as u64,
            branched.len() as u64,
        ),
        trigger_minus_onset_ticks: Summary::of(&lags),
        arms,
    }
}

impl BranchStudy {
    /// Markdown: one row per (arm, d_lat).
    pub fn to_markdown(&self) -> String {
        let s = &self.summary;
        let mut md = String::from("# First-trigger branch study\n\n");
        md.push_str(&format!(
            "{} episodes, {} with a first trigger; reference continuation y⁰ succeeds on {}. One-shot branches run the rule once with later triggers disabled; closed-loop branches re-intervene.\n\n",
            s.episodes,
            s.branched,
            fmt_rate(s.reference_success.as_ref())
        ));
        let mut t = Table::new(&[
            "rule",
            "d_lat",
            "branched",
            "rescue [95% CI]",
            "harm [95% CI]",
            "switch jump median [IQR]",
            "one-shot success",
            "closed-loop success",
            "perturbed success",
            "skipped (empty suffix)",
        ]);
        for a in &s.arms {
            t.push(&[
                a.arm.clone(),
                a.d_lat_ticks.to_string(),
                a.branched.to_string(),
                fmt_rate(a.rescue.as_ref()),
                fmt_rate(a.harm.as_ref()),
                fmt_median_iqr(a.switch_jump.as_ref()),
                fmt_rate(a.one_shot_success.as_ref()),
                fmt_rate(a.closed_loop_success.as_ref()),
                fmt_rate(a.perturbed_success.as_ref()),
                a.skipped_empty_suffix.to_string(),
            ]);
        }
        md.push_str(&t.to_markdown());
        if let Some(l) = &s.trigger_minus_onset_ticks {
            md.push_str(&format!(
                "\nFirst trigger − onset (ticks): median {} [IQR {}, {}], n = {}.\n",
                fmt_f(Some(l.median), 1),
                fmt_f(Some(l.q1), 1),
                fmt_f(Some(l.q3), 1),
                l.n
            ));
        }
        md
    }

    fn d_lats(&self) -> Vec<u32> {
        let mut d: Vec<u32> = self.summary.arms.iter().map(|a| a.d_lat_ticks).collect();
        d.sort_unstable();
        d.dedup();
        d
    }

    /// Rescue and harm against d_lat (one line per arm and metric) with exact intervals.
    pub fn rates_vs_latency_plot(&self) -> LinePlot {
        let mut p = LinePlot::new(
            "Rescue and harm vs deployment delay",
            "d_lat (control ticks)",
            "rate",
        );
        p.y_range = Some((0.0, 1.05));
        let mut k = 0;
        for arm in self.arm_labels() {
            for (metric, dashed) in [("rescue", false), ("harm", true)] {
                let pts: Vec<(f64, f64, f64, f64)> = self
                    .summary
                    .arms
                    .iter()
                    .filter(|a| a.arm == arm)
                    .filter_map(|a| {
                        let r = if metric == "rescue" { a.rescue } else { a.harm }?;
                        Some((a.d_lat_ticks as f64, r.rate, r.interval.lo, r.interval.hi))
                    })
                    .collect();
                let mut s = Series::line(
                    &format!("{metric} ({arm})"),
                    pts.iter().map(|q| [q.0, q.1]).collect(),
                );
                s.errors = Some(pts.iter().map(|q| [q.2, q.3]).collect());
                s.style = SeriesStyle::LinePoints;
                s.dashed = dashed;
                s.color = Some(PALETTE[k % PALETTE.len()]);
                p.series.push(s);
                k += 1;
            }
        }
        p
    }

    /// One-shot and closed-loop success against d_lat.
    pub fn success_vs_latency_plot(&self) -> LinePlot {
        let mut p = LinePlot::new(
            "Success vs deployment delay",
            "d_lat (control ticks)",
            "success rate",
        );
        p.y_range = Some((0.0, 1.05));
        let mut k = 0;
        for arm in self.arm_labels() {
            for (name, pick) in [("one-shot", 0usize), ("closed loop", 1usize)] {
                let pts: Vec<(f64, Rate)> = self
                    .summary
                    .arms
                    .iter()
                    .filter(|a| a.arm == arm)
                    .filter_map(|a| {
                        let r = if pick == 0 {
                            a.one_shot_success
                        } else {
                            a.closed_loop_success
                        }?;
                        Some((a.d_lat_ticks as f64, r))
                    })
                    .collect();
                if pts.is_empty() {
                    continue;
                }
                let mut s = Series::line(
                    &format!("{name} ({arm})"),
                    pts.iter().map(|(d, r)| [*d, r.rate]).collect(),
                );
                s.errors = Some(
                    pts.iter()
                        .map(|(_, r)| [r.interval.lo, r.interval.hi])
                        .collect(),
                );
                s.style = SeriesStyle::LinePoints;
                s.dashed = pick == 1;
                s.color = Some(PALETTE[k % PALETTE.len()]);
                p.series.push(s);
                k += 1;
            }
        }
        if let Some(r) = self.summary.reference_success {
            let d = self.d_lats();
            let (lo, hi) = (
                d.first().copied().unwrap_or(0) as f64,
                d.last().copied().unwrap_or(0) as f64,
            );
            let mut s = Series::line(
                "reference y0 (continue)",
                vec![[lo, r.rate], [hi.max(lo + 1.0), r.rate]],
            );
            s.color = Some(PALETTE[6]);
            s.dashed = true;
            p.series.push(s);
        }
        p
    }

    /// Rescue and harm per rule at one d_lat (bars with exact intervals).
    pub fn rates_by_rule_plot(&self, d_lat: u32) -> CategoryPlot {
        let arms: Vec<&ArmSummary> = self
            .summary
            .arms
            .iter()
            .filter(|a| a.d_lat_ticks == d_lat)
            .collect();
        let mut p = CategoryPlot::new(
            &format!("One-shot rescue and harm by rule (d_lat = {d_lat})"),
            "rewrite rule",
            "rate",
        )
        .with_range((0.0, 1.05));
        p.categories = arms.iter().map(|a| a.arm.clone()).collect();
        let est = |r: Option<Rate>| {
            r.map(|r| Estimate::with_interval(r.rate, r.interval.lo, r.interval.hi))
        };
        p.groups = vec![
            CategoryGroup {
                label: "rescue".into(),
                values: arms.iter().map(|a| est(a.rescue)).collect(),
                color: Some(PALETTE[2]),
            },
            CategoryGroup {
                label: "harm".into(),
                values: arms.iter().map(|a| est(a.harm)).collect(),
                color: Some(PALETTE[1]),
            },
        ];
        p
    }

    fn arm_labels(&self) -> Vec<String> {
        self.options.arms.iter().map(|a| a.label.clone()).collect()
    }

    /// Writes `summary.json`, `summary.md` and the plots (rates and success vs d_lat when more
    /// than one d_lat was run; rescue/harm by rule otherwise) into `dir`.
    pub fn write(&self, dir: &Path) -> Result<Vec<PathBuf>> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let mut paths = vec![dir.join("summary.json"), dir.join("summary.md")];
        let json = serde_json::json!({ "options": self.options, "summary": self.summary });
        write_atomic(&paths[0], serde_json::to_string_pretty(&json)?.as_bytes())?;
        write_atomic(&paths[1], self.to_markdown().as_bytes())?;
        let d = self.d_lats();
        if d.len() > 1 {
            let a = dir.join("rescue_harm_vs_d_lat.png");
            write_line_plot(&a, &self.rates_vs_latency_plot())?;
            let b = dir.join("success_vs_d_lat.png");
            write_line_plot(&b, &self.success_vs_latency_plot())?;
            paths.extend([a, b]);
        }
        for &dl in &d {
            if self.options.arms.len() > 1 {
                let a = dir.join(format!("rescue_harm_by_rule_d{dl}.png"));
                write_category_plot(&a, &self.rates_by_rule_plot(dl))?;
                paths.push(a);
            }
        }
        Ok(paths)
    }
}

/// Groups episodes' one-shot outcomes per arm as `PairedOutcome`s (for external analyses).
pub fn paired_outcomes(episodes: &[BranchEpisode], arm: &str, d_lat: u32) -> Vec<PairedOutcome> {
    episodes
        .iter()
        .filter_map(|e| {
            let y0 = e.reference.as_ref()?.success;
            let b = e
                .branches
                .iter()
                .find(|b| b.arm == arm && b.d_lat_ticks == d_lat && !b.later_triggers)?;
            Some(PairedOutcome {
                id: e.unit.to_string(),
                reference_success: y0,
                method_success: b.success,
            })
        })
        .collect()
}

/// Count of branched episodes per perturbation label (for reports).
pub fn branched_by_perturbation(episodes: &[BranchEpisode]) -> BTreeMap<String, usize> {
    let mut m = BTreeMap::new();
    for e in episodes.iter().filter(|e| e.reference.is_some()) {
        *m.entry(
            e.spec
                .perturbation
                .clone()
                .unwrap_or_else(|| "clean".into()),
        )
        .or_insert(0) += 1;
    }
    m
}
