//! `checkvla train`: the whole pipeline — collect expert demonstrations → train the policy →
//! roll it out (nominal, natural failures, perturbed) on training kitchens → train the
//! verifier → calibrate on calibration kitchens — into one assets folder with a manifest
//! (command, preset, seeds, hashes). Each stage can also run alone (`train policy`, ...).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result};
use checkvla_control::toy::ScriptedMonitor;
use checkvla_control::ExecutionMode;
use checkvla_obs::{Trajectory, TrajectoryLabel};
use checkvla_policy::{CheckVlaPolicy, PolicyCheckpoint, PolicyTrainConfig};
use checkvla_verifier::monitor::{CheckVlaMonitor, MonitorModels, Trigger};
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

use super::assets::{self, AssetPaths};
use super::batch::{run_jobs, Progress};
use super::calibrate::{calibrate_pools, CalibrationReport, ShadowEpisode};
use super::collect::{collect, training_tasks, CollectConfig};
use super::episode::EpisodeSpec;
use super::handover::{collect_handover, HandoverConfig};
use super::rollouts::rollout;
use super::run::{host_kitchens, WorldCache};
use super::verifier_pipeline::{save_bundle, train_verifier, VerifierTrainConfig};
use crate::kitchen::layout::Split;
use crate::kitchen::perturb::Family;
use crate::settings::Settings;

/// How many rollouts of each class train the verifier.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RolloutConfig {
    /// unperturbed rollouts (they become nominal successes and natural failures)
    pub unperturbed: usize,
    /// perturbed rollouts, families and phases balanced
    pub perturbed: usize,
    /// nominal successes held out for the span statistics
    pub heldout: usize,
    pub kitchens: usize,
}

impl Default for RolloutConfig {
    fn default() -> Self {
        RolloutConfig {
            unperturbed: 240,
            perturbed: 120,
            heldout: 40,
            kitchens: 40,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CalibrateConfig {
    pub alpha: f64,
    pub n_fit: usize,
    pub n_cal: usize,
    pub n_holdout: usize,
    pub kitchens: usize,
}

impl Default for CalibrateConfig {
    fn default() -> Self {
        CalibrateConfig {
            alpha: 0.05,
            n_fit: 200,
            n_cal: 400,
            n_holdout: 200,
            kitchens: 40,
        }
    }
}

/// Mixed into the seed of the second training phase, so it draws other batches than the first.
pub const ANNEAL_SEED_TAG: u64 = 0x616e_6e65_616c;

/// A second, low-learning-rate phase of policy training on the expert demonstrations: the
/// policy of `[policy]` is trained on from its weights for `steps` more steps, with a fresh
/// warm-up and cosine schedule peaking at `lr` (a warm restart). Off with `steps = 0`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AnnealConfig {
    pub steps: usize,
    pub lr: f64,
}

impl Default for AnnealConfig {
    fn default() -> Self {
        AnnealConfig { steps: 0, lr: 3e-4 }
    }
}

/// A training preset (`configs/presets/*.toml`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Preset {
    /// tasks to train on (empty: every atomic and composite-seen task)
    pub tasks: Vec<String>,
    pub collect: CollectConfig,
    pub policy: PolicyTrainConfig,
    /// the second phase of policy training (after `[policy]`, before any handover round)
    pub anneal: AnnealConfig,
    /// DAgger-style rounds: handover demonstrations from the current policy's own states, then
    /// fine-tuning on all demonstrations so far (off with `episodes_per_task = 0`).
    pub handover: HandoverConfig,
    pub rollouts: RolloutConfig,
    pub verifier: VerifierTrainConfig,
    pub calibrate: CalibrateConfig,
}

impl Preset {
    /// `[policy]` with the steps and peak learning rate of a continuation phase.
    fn continued(&self, steps: usize, lr: f64) -> PolicyTrainConfig {
        let mut cfg = self.policy.clone();
        cfg.steps = steps;
        cfg.optimizer.lr = lr;
        cfg
    }

    /// The training configuration of the second phase (`[anneal]`).
    pub fn anneal_policy(&self) -> PolicyTrainConfig {
        self.continued(self.anneal.steps, self.anneal.lr)
    }

    /// The training configuration of a fine-tuning round (`[handover]` steps and lr).
    pub fn handover_policy(&self) -> PolicyTrainConfig {
        self.continued(self.handover.steps, self.handover.lr)
    }

    /// Checks what only the environment can: every `[policy.model] hand_anchor_parts` entry is
    /// a fixture-part category the observation uses, and every `hand_anchor_place` entry a
    /// fixture-region category (a misspelt one would never anchor).
    pub fn check(&self) -> Result<()> {
        use crate::kitchen::env::{part_category, region_category};
        let model = &self.policy.model;
        let lists = [
            (
                "hand_anchor_parts",
                &model.hand_anchor_parts,
                "fixture part",
                "handles, knobs and buttons",
                &part_category::ALL[..],
            ),
            (
                "hand_anchor_place",
                &model.hand_anchor_place,
                "fixture region",
                "regions",
                &region_category::ALL[..],
            ),
        ];
        for (key, list, kind, known_as, known) in lists {
            if let Some(c) = list.iter().find(|c| !known.contains(&c.as_str())) {
                anyhow::bail!(
                    "[policy.model] {key}: no {kind} is called `{c}`; the environment's {known_as} are {known:?}"
                );
            }
        }
        Ok(())
    }

    pub fn task_defs(&self) -> Result<Vec<crate::kitchen::tasks::TaskDef>> {
        if self.tasks.is_empty() {
            Ok(training_tasks())
        } else {
            self.tasks
                .iter()
                .map(|t| crate::kitchen::tasks::task(t))
                .collect()
        }
    }
}

/// Progress bar for a trainer's per-step reports.
fn stage_progress(label: &str, total: usize) -> impl FnMut(usize) {
    let mut p = Progress::new(label, total);
    let mut last = 0;
    move |step| {
        if step > last {
            p.inc(step - last);
            last = step;
        }
    }
}

/// The policy training's state in `OUT/checkpoints/` while it runs (removed once the
/// checkpoint is written): rerunning the same command resumes from the latest round.
pub const TRAIN_STATE_FILE: &str = "policy.resume";

/// Train the policy on the demonstrations of `tasks` in `data` (every folder of it), from
/// `init`'s weights when given; writes the checkpoint and its loss curve into `out`. An
/// interrupted training resumes from the start of its latest round ([`TRAIN_STATE_FILE`]). A task
/// without demonstrations there is an error; demonstrations of other tasks are left out (and
/// counted on stderr), so a preset's task list means the same for `train policy` as for the
/// pipeline.
pub fn train_policy_stage(
    data: &[&Path],
    tasks: &[&str],
    out: &AssetPaths,
    cfg: &PolicyTrainConfig,
    init: Option<&PolicyCheckpoint>,
    seed: u64,
) -> Result<(PolicyCheckpoint, String, Vec<f64>)> {
    let mut demos = Vec::new();
    for d in data {
        demos.extend(crate::dataset::read_all(d)?);
    }
    let folders = || {
        data.iter()
            .map(|d| d.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    };
    if demos.is_empty() {
        anyhow::bail!(
            "no demonstrations in {}: run `checkvla collect` first",
            folders()
        );
    }
    let demos =
        select_tasks(demos, tasks).with_context(|| format!("demonstrations in {}", folders()))?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    // the run's state at the start of every round, so an interrupted training resumes there
    let state_path = out.root.join("checkpoints").join(TRAIN_STATE_FILE);
    let from = match std::fs::read(&state_path) {
        Ok(bytes) => {
            let s = checkvla_policy::TrainState::from_bytes(&bytes).with_context(|| {
                format!(
                    "reading the saved training state {} (delete it to start the training over)",
                    state_path.display()
                )
            })?;
            Some(s)
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
        Err(e) => return Err(e).with_context(|| format!("reading {}", state_path.display())),
    };
    let resumed_at = from.as_ref().map_or(0, |s| s.step());
    let earlier_prep_s = from.as_ref().map_or(0.0, |s| s.refresh_s());
    std::fs::create_dir_all(state_path.parent().unwrap())?;
    let mut save = |s: &checkvla_policy::TrainState| {
        let tmp = state_path.with_extension("resume.tmp");
        let err = |what: &str, e: std::io::Error| {
            checkvla_policy::PolicyError::SaveState(format!("{what}: {e}"))
        };
        std::fs::write(&tmp, s.to_bytes())
            .map_err(|e| err(&format!("writing {}", tmp.display()), e))?;
        std::fs::rename(&tmp, &state_path).map_err(|e| {
            err(
                &format!("renaming {} to {}", tmp.display(), state_path.display()),
                e,
            )
        })
    };
    let mut bar = stage_progress("train policy", cfg.steps);
    let started = std::time::Instant::now();
    let mut round_prep_s = 0.0;
    let (mut ckpt, history) = checkvla_policy::train_policy_resumable(
        &demos,
        cfg,
        init,
        from,
        Some(&mut save),
        |p| {
            if p.step == resumed_at + 1 && resumed_at > 0 {
                // the first report comes after the state was checked against this run
                eprintln!(
                    "resumed policy training at step {resumed_at} of {} from {}",
                    cfg.steps,
                    state_path.display()
                );
            }
            round_prep_s = p.refresh_s;
            bar(p.step)
        },
        &mut rng,
    )
    .map_err(|e| match e {
        checkvla_policy::PolicyError::Resume(_) => anyhow::anyhow!(
            "{e}: delete {} to start the training over",
            state_path.display()
        ),
        e => e.into(),
    })?;
    let wall_s = started.elapsed().as_secs_f64();
    if let Some(i) = init {
        ckpt.info.insert("init_policy".into(), i.to_bytes().1);
    }
    let path = out.policy();
    std::fs::create_dir_all(path.parent().unwrap())?;
    let hash = ckpt.save(&path)?;
    let losses = history.loss.clone();
    std::fs::write(
        out.root.join("checkpoints/policy_loss.json"),
        serde_json::to_string(&losses)?,
    )?;
    write_loss_plot(
        &out.root.join("checkpoints/policy_loss.png"),
        "policy flow-matching loss",
        &losses,
    )?;
    let channels = ChannelLossLog::of(&history, CHANNEL_LOSS_WINDOW);
    channels.write(&out.root.join("checkpoints"), "policy loss per channel")?;
    // where the training time went (wall clock; not part of the checkpoint or its hash); a
    // resumed run times this process only, rather than mix two runs' clocks
    let mut timing = serde_json::json!({
        "steps": cfg.steps,
        "batch_size": cfg.batch_size,
        "threads": cfg.threads,
        "refresh_every_steps": cfg.refresh_every_steps,
        "demonstrations": demos.len(),
        "wall_s": wall_s,
        "round_preparation_s": round_prep_s - earlier_prep_s,
        "ms_per_step": 1e3 * wall_s / (cfg.steps - resumed_at).max(1) as f64,
    });
    if resumed_at > 0 {
        timing["resumed_at_step"] = resumed_at.into();
    }
    std::fs::write(
        out.root.join("checkpoints/policy_timing.json"),
        serde_json::to_string_pretty(&timing)?,
    )?;
    match std::fs::remove_file(&state_path) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
            return Err(e).with_context(|| format!("removing {}", state_path.display()))
        }
        _ => {}
    }
    Ok((ckpt, hash, losses))
}

/// The demonstrations of `tasks` among `demos` (in their order), or an error naming each task
/// that has none; demonstrations of other tasks are dropped and counted on stderr.
pub fn select_tasks(demos: Vec<Trajectory>, tasks: &[&str]) -> Result<Vec<Trajectory>> {
    let missing: Vec<&str> = tasks
        .iter()
        .copied()
        .filter(|t| !demos.iter().any(|d| d.task == *t))
        .collect();
    if !missing.is_empty() {
        anyhow::bail!(
            "no demonstrations of {}: collect them (`checkvla collect --task ...`) or leave the \
             task out of the preset's `tasks`",
            missing.join(", ")
        );
    }
    let mut dropped: BTreeMap<String, usize> = BTreeMap::new();
    let kept: Vec<Trajectory> = demos
        .into_iter()
        .filter(|d| {
            let keep = tasks.contains(&d.task.as_str());
            if !keep {
                *dropped.entry(d.task.clone()).or_default() += 1;
            }
            keep
        })
        .collect();
    if !dropped.is_empty() {
        eprintln!(
            "training on the preset's {} tasks; left out: {}",
            tasks.len(),
            dropped
                .iter()
                .map(|(t, n)| format!("{t} ({n})"))
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    Ok(kept)
}

/// Steps per point of `policy_channel_loss.json`.
pub const CHANNEL_LOSS_WINDOW: usize = 100;

/// `checkpoints/policy_channel_loss.json`: each action channel's training loss (its weighted
/// squared velocity error, averaged over positions and the batch; an expert's term of the
/// total loss is the mean of its channels'), averaged over windows of `window_steps` steps.
/// Plotted beside it as `policy_channel_loss.png`, one line per channel.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChannelLossLog {
    /// The channels' names (crates/obs `action::NAMES` for the kitchen's 10 channels).
    pub channels: Vec<String>,
    pub window_steps: usize,
    /// Each window's last step, counted from 1.
    pub end_steps: Vec<usize>,
    /// Per window, one mean loss per channel.
    pub mean_loss: Vec<Vec<f64>>,
}

impl ChannelLossLog {
    pub fn of(history: &checkvla_policy::LossHistory, window: usize) -> ChannelLossLog {
        let names = checkvla_obs::action::NAMES;
        let (end_steps, mean_loss) = history.channel_window_means(window).into_iter().unzip();
        ChannelLossLog {
            channels: (0..history.channels)
                .map(|c| match names.get(c) {
                    Some(n) if history.channels == names.len() => n.to_string(),
                    _ => format!("channel {c}"),
                })
                .collect(),
            window_steps: window,
            end_steps,
            mean_loss,
        }
    }

    pub fn read(dir: &Path) -> Result<ChannelLossLog> {
        let path = dir.join("policy_channel_loss.json");
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading {}", path.display()))?;
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
    }

    /// Writes the JSON and its plot into `dir`.
    pub fn write(&self, dir: &Path, title: &str) -> Result<()> {
        std::fs::write(
            dir.join("policy_channel_loss.json"),
            serde_json::to_string_pretty(self)?,
        )?;
        self.write_plot(&dir.join("policy_channel_loss.png"), title)
    }

    /// One line per channel, to the PNG `path`.
    pub fn write_plot(&self, path: &Path, title: &str) -> Result<()> {
        let curves: Vec<(String, Vec<[f64; 2]>)> = self
            .channels
            .iter()
            .enumerate()
            .map(|(c, name)| {
                let pts = self
                    .end_steps
                    .iter()
                    .zip(&self.mean_loss)
                    // a hand-edited log with short rows plots gaps, not a panic
                    .map(|(&s, l)| [s as f64, l.get(c).copied().unwrap_or(f64::NAN)])
                    .collect();
                (name.clone(), pts)
            })
            .collect();
        let mut plot = crate::report::plot::loss_curves_plot(title, &curves);
        plot.x_label = format!("step (means of {} steps)", self.window_steps);
        // the mobility expert's channels dashed, so the palette's colours can repeat
        let mobility = checkvla_obs::action::MOBILITY;
        let kitchen = self.channels.len() == checkvla_obs::action::DIM;
        let palette = crate::report::plot::PALETTE;
        for (c, series) in plot.series.iter_mut().enumerate() {
            let dashed = kitchen && mobility.contains(&c);
            let colour = match kitchen && !dashed {
                true => c - mobility.end,
                false => c,
            };
            series.dashed = dashed;
            series.color = Some(palette[colour % palette.len()]);
        }
        crate::report::plot::write_line_plot(path, &plot)
    }

    /// `self` followed by `next` (a second phase), its steps counted on from `offset`.
    fn then(mut self, next: ChannelLossLog, offset: usize) -> Result<ChannelLossLog> {
        if next.channels != self.channels {
            anyhow::bail!(
                "the two phases log different channels: {:?} and {:?}",
                self.channels,
                next.channels
            );
        }
        self.end_steps
            .extend(next.end_steps.iter().map(|s| s + offset));
        self.mean_loss.extend(next.mean_loss);
        Ok(self)
    }
}

/// After a second training phase into `second` from the policy in `first`: `second`'s loss
/// curves and plots show both phases back to back, and its timing file lists both phases.
pub fn join_phase_logs(first: &AssetPaths, second: &AssetPaths) -> Result<()> {
    let read = |dir: &AssetPaths, name: &str| -> Result<serde_json::Value> {
        let path = dir.root.join("checkpoints").join(name);
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading {}", path.display()))?;
        Ok(serde_json::from_str(&text)?)
    };
    let mut losses: Vec<f64> = serde_json::from_value(read(first, "policy_loss.json")?)?;
    let phase1 = losses.len();
    losses.extend(serde_json::from_value::<Vec<f64>>(read(
        second,
        "policy_loss.json",
    )?)?);
    let ck = second.root.join("checkpoints");
    std::fs::write(ck.join("policy_loss.json"), serde_json::to_string(&losses)?)?;
    write_loss_plot(
        &ck.join("policy_loss.png"),
        &format!("policy flow-matching loss (second phase from step {phase1})"),
        &losses,
    )?;
    // a first phase trained before the per-channel log has none: the second's stays alone
    match ChannelLossLog::read(&first.root.join("checkpoints")) {
        Ok(log) => log.then(ChannelLossLog::read(&ck)?, phase1)?.write(
            &ck,
            &format!("policy loss per channel (phase 2 from {phase1})"),
        )?,
        Err(e) => eprintln!("the per-channel loss log covers the second phase only: {e:#}"),
    }
    let (t1, t2) = (
        read(first, "policy_timing.json")?,
        read(second, "policy_timing.json")?,
    );
    let total =
        t1["wall_s"].as_f64().unwrap_or(f64::NAN) + t2["wall_s"].as_f64().unwrap_or(f64::NAN);
    std::fs::write(
        ck.join("policy_timing.json"),
        serde_json::to_string_pretty(&serde_json::json!({
            "wall_s": total,
            "phases": [t1, t2],
        }))?,
    )?;
    Ok(())
}

/// What identifies the policy of one round (0: trained on the expert demonstrations; r ≥ 1:
/// round r−1's policy fine-tuned on them plus the handover demonstrations of rounds 1..=r),
/// so a restarted pipeline reuses a policy kept in `work/policy-round{r}` instead of training
/// it again.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RoundKey {
    pub round: usize,
    pub policy: PolicyTrainConfig,
    pub seed: u64,
    /// expert demonstrations per task
    pub demonstrations: BTreeMap<String, usize>,
    /// handover demonstrations per task of rounds 1..=round
    pub handover: Vec<BTreeMap<String, usize>>,
    /// hash of the policy this round starts from (None in round 0)
    pub init: Option<String>,
    /// the key of round 0's second phase (`[anneal]`), which starts from round 0's policy
    #[serde(default)]
    pub anneal: bool,
    /// the expert demonstrations' recipe (`collect::recipe`): counts alone do not tell two
    /// collections apart (a key written before it was recorded matches no run)
    #[serde(default)]
    pub recipe: Option<serde_json::Value>,
}

/// The policy of `key`'s round: reused from `dir` when the key stored there matches, else
/// trained by `train` into `dir` and the key written beside it.
fn round_policy(
    dir: &AssetPaths,
    key: &RoundKey,
    train: impl FnOnce(&AssetPaths) -> Result<(PolicyCheckpoint, String)>,
) -> Result<(PolicyCheckpoint, String)> {
    let key_path = dir.root.join("round.json");
    if let Ok(text) = std::fs::read_to_string(&key_path) {
        if serde_json::from_str::<RoundKey>(&text).ok().as_ref() == Some(key) {
            if let Ok(r) = assets::load_policy(dir) {
                return Ok(r);
            }
        }
    }
    let r = train(dir)?;
    std::fs::write(&key_path, serde_json::to_string_pretty(key)?)?;
    Ok(r)
}

/// Roll the policy out on training kitchens: unperturbed episodes and perturbed ones with
/// families (disruptive and benign) and onset phases balanced by index.
pub fn rollouts_stage(
    ckpt: &PolicyCheckpoint,
    tasks: &[crate::kitchen::tasks::TaskDef],
    settings: &Settings,
    cfg: &RolloutConfig,
    seed: u64,
) -> Result<Vec<Trajectory>> {
    let cache = WorldCache::default();
    let runtime = settings.policy.runtime();
    let phases = ["navigation", "pre-contact", "transport", "appliance"];
    let total = cfg.unperturbed + cfg.perturbed + cfg.heldout;
    let specs: Vec<EpisodeSpec> = (0..total)
        .map(|i| {
            let task = &tasks[i % tasks.len()];
            let kitchens = host_kitchens(task, Split::Train, cfg.kitchens.max(1));
            let perturbation = (i >= cfg.unperturbed + cfg.heldout).then(|| {
                let j = i - cfg.unperturbed - cfg.heldout;
                // families balanced by index among those that make sense for the task
                let fams: Vec<Family> = Family::ALL
                    .iter()
                    .copied()
                    .filter(|f| task.needs_object() || !f.needs_task_object())
                    .collect();
                let fam = fams[j % fams.len()];
                format!(
                    "{}:medium@{}",
                    fam.as_str(),
                    phases[(j / fams.len()) % phases.len()]
                )
            });
            EpisodeSpec {
                task: task.name.to_string(),
                kitchen_seed: kitchens[(i / tasks.len()) % kitchens.len().max(1)],
                episode_seed: seed.wrapping_mul(7_919).wrapping_add(i as u64),
                mode: ExecutionMode::OpenLoop,
                perturbation,
            }
        })
        .collect();
    let jobs: Vec<u64> = (0..specs.len() as u64).collect();
    let weights = checkvla_policy::PolicyWeights::new(ckpt.clone())?;
    let out = run_jobs("rollouts", &jobs, None, |j| {
        let spec = &specs[j as usize];
        let world = cache.get(spec.kitchen_seed)?;
        let mut policy = CheckVlaPolicy::from_weights(&weights, runtime.clone());
        let mut monitor = ScriptedMonitor::new([], 0.0);
        Ok(rollout(&world, spec, settings, &mut policy, &mut monitor)?.0)
    })?;
    Ok(out.into_values().collect())
}

/// Split rollouts into the verifier's training set and held-out nominal successes.
pub fn split_rollouts(
    all: Vec<Trajectory>,
    cfg: &RolloutConfig,
) -> (Vec<Trajectory>, Vec<Trajectory>) {
    let mut train = Vec::new();
    let mut held = Vec::new();
    for (i, t) in all.into_iter().enumerate() {
        let in_heldout_range = i >= cfg.unperturbed && i < cfg.unperturbed + cfg.heldout;
        if in_heldout_range {
            if t.success && matches!(t.label, TrajectoryLabel::Nominal) {
                held.push(t);
            }
        } else {
            train.push(t);
        }
    }
    (train, held)
}

/// Shadow-mode nominal episodes on calibration-split kitchens and their risk trajectories,
/// for pools given as (first episode seed, episodes); returned pool by pool, in job order.
pub fn shadow_pools(
    ckpt: &PolicyCheckpoint,
    monitor: &Arc<MonitorModels>,
    tasks: &[crate::kitchen::tasks::TaskDef],
    settings: &Settings,
    pools: &[(u64, usize)],
    kitchens: usize,
    label: &str,
) -> Result<Vec<Vec<ShadowEpisode>>> {
    // every pool's episodes in one parallel batch: one tail of idle cores, not one per pool
    const POOL_STRIDE: u64 = 1 << 32;
    let cache = WorldCache::default();
    let weights = checkvla_policy::PolicyWeights::new(ckpt.clone())?;
    let runtime = settings.policy.runtime();
    let mut jobs: Vec<u64> = pools
        .iter()
        .enumerate()
        .flat_map(|(p, &(_, n))| (0..n as u64).map(move |j| p as u64 * POOL_STRIDE + j))
        .collect();
    // longest tasks first (most episodes run to the horizon): the last jobs are short ones
    let horizon = |id: u64| tasks[(id % POOL_STRIDE) as usize % tasks.len()].horizon_ticks();
    jobs.sort_by_key(|&id| (std::cmp::Reverse(horizon(id)), id));
    let out = run_jobs(label, &jobs, None, |id| {
        let (p, j) = ((id / POOL_STRIDE) as usize, id % POOL_STRIDE);
        let task = &tasks[j as usize % tasks.len()];
        let ks = host_kitchens(task, Split::Calib, kitchens.max(1));
        let spec = EpisodeSpec {
            task: task.name.to_string(),
            kitchen_seed: ks[(j as usize / tasks.len()) % ks.len().max(1)],
            episode_seed: pools[p].0 + j,
            mode: ExecutionMode::Shadow,
            perturbation: None,
        };
        let world = cache.get(spec.kitchen_seed)?;
        let mut policy = CheckVlaPolicy::from_weights(&weights, runtime.clone());
        let mut mon = CheckVlaMonitor::new(Arc::clone(monitor), Trigger::Shadow)?;
        let mut risks = Vec::new();
        let (r, rec) = run_episode_traced(&world, &spec, settings, &mut policy, &mut mon)?;
        if let Some(trace) = &rec.trace {
            risks = trace.iter().map(|t| t.risk as f64).collect();
        }
        Ok(ShadowEpisode {
            task: spec.task.clone(),
            kitchen_seed: spec.kitchen_seed,
            episode_seed: spec.episode_seed,
            success: r.success,
            risks,
        })
    })?;
    let mut by_pool: Vec<Vec<ShadowEpisode>> = pools.iter().map(|_| Vec::new()).collect();
    for (id, e) in out {
        by_pool[(id / POOL_STRIDE) as usize].push(e);
    }
    Ok(by_pool)
}

fn run_episode_traced(
    world: &Arc<crate::kitchen::world::KitchenWorld>,
    spec: &EpisodeSpec,
    settings: &Settings,
    policy: &mut CheckVlaPolicy,
    monitor: &mut CheckVlaMonitor,
) -> Result<(
    super::episode::EpisodeResult,
    checkvla_control::EpisodeRecord,
)> {
    super::episode::run_episode_with(world, spec, settings, policy, monitor, None, true)
}

/// Seeds of the three calibration pools: disjoint, documented ranges.
pub fn pool_seeds(cfg: &CalibrateConfig) -> [(u64, usize); 3] {
    let base = 1_000_000u64;
    [
        (base, cfg.n_fit),
        (base + 100_000, cfg.n_cal),
        (base + 200_000, cfg.n_holdout),
    ]
}

/// Calibrate the monitor for the policy; writes `calibration.json` into `out`.
pub fn calibrate_stage(
    out: &AssetPaths,
    ckpt: &PolicyCheckpoint,
    policy_hash: &str,
    monitor: &Arc<MonitorModels>,
    tasks: &[crate::kitchen::tasks::TaskDef],
    settings: &Settings,
    cfg: &CalibrateConfig,
) -> Result<CalibrationReport> {
    let seeds = pool_seeds(cfg);
    let [fit, cal, hold]: [Vec<ShadowEpisode>; 3] = shadow_pools(
        ckpt,
        monitor,
        tasks,
        settings,
        &seeds,
        cfg.kitchens,
        "fit, calibration and held-out pools",
    )?
    .try_into()
    .map_err(|_| anyhow::anyhow!("three pools"))?;
    let mut prov = assets::provenance(policy_hash, monitor, &settings.hash());
    prov.insert(
        "seed_ranges".into(),
        format!(
            "fit {}..{}, calibration {}..{}, held-out {}..{} (calib-split kitchens)",
            seeds[0].0,
            seeds[0].0 + seeds[0].1 as u64,
            seeds[1].0,
            seeds[1].0 + seeds[1].1 as u64,
            seeds[2].0,
            seeds[2].0 + seeds[2].1 as u64
        ),
    );
    prov.insert(
        "tasks".into(),
        tasks.iter().map(|t| t.name).collect::<Vec<_>>().join(","),
    );
    let (calibration, report) = calibrate_pools(
        &fit,
        &cal,
        &hold,
        cfg.alpha,
        settings.verifier.epsilon,
        settings.verifier.fit_min_trajectories,
        prov,
    )?;
    calibration.save(&out.calibration())?;
    std::fs::write(
        out.root.join("calibration_report.json"),
        serde_json::to_string_pretty(&report)?,
    )?;
    Ok(report)
}

/// What the manifest records about a pipeline run.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PipelineManifest {
    pub command: String,
    pub preset: Preset,
    pub settings_hash: String,
    pub seed: u64,
    pub policy_hash: String,
    pub monitor: BTreeMap<String, String>,
    pub demonstrations: BTreeMap<String, usize>,
    /// handover demonstrations per task of each round (empty without handover rounds)
    #[serde(default)]
    pub handover_demonstrations: Vec<BTreeMap<String, usize>>,
    pub rollouts: BTreeMap<String, usize>,
    /// None when no calibration could be made (see `calibration_error`)
    pub calibration: Option<CalibrationReport>,
    pub calibration_error: Option<String>,
}

/// Run the whole pipeline into `out`, using `work` for the datasets.
pub fn pipeline(
    out: &AssetPaths,
    work: &Path,
    preset: &Preset,
    settings: &Settings,
    seed: u64,
    command: &str,
) -> Result<PipelineManifest> {
    let tasks = preset.task_defs()?;
    let names: Vec<&str> = tasks.iter().map(|t| t.name).collect();
    let demos_dir: PathBuf = work.join("demos");
    let recipe = super::collect::recipe(&preset.collect, seed)?;
    let creport = collect(&demos_dir, &tasks, seed, &preset.collect, &settings.env)
        .context("collecting demonstrations")?;
    // collect left a provisional manifest in a folder it started: say what the folder holds
    // and under which [env], so a later run that would add to it under another one is refused
    if crate::dataset::read_manifest(&demos_dir)?.is_provisional() {
        crate::dataset::write_manifest(
            &demos_dir,
            &crate::dataset::Manifest {
                version: crate::dataset::DATASET_VERSION,
                command: command.to_string(),
                kind: format!(
                    "scripted-expert demonstrations, DART noise {}",
                    preset.collect.noise_std
                ),
                counts: creport.kept.clone(),
                kitchen_seeds: Vec::new(),
                settings_hash: settings.hash(),
                env: Some(serde_json::to_value(&settings.env)?),
                policy: None,
                collect: Some(recipe.clone()),
            },
        )?;
    }
    let rounds = if preset.handover.episodes_per_task == 0 {
        0
    } else {
        preset.handover.rounds
    };
    let mut key = RoundKey {
        round: 0,
        policy: preset.policy.clone(),
        seed,
        demonstrations: creport.kept.clone(),
        handover: Vec::new(),
        init: None,
        anneal: false,
        recipe: Some(recipe),
    };
    let annealing = preset.anneal.steps > 0;
    let round_dir = |r: usize| {
        if r == rounds && !(r == 0 && annealing) {
            out.clone()
        } else {
            AssetPaths::new(&work.join(format!("policy-round{r}")))
        }
    };
    let (mut ckpt, mut policy_hash) = round_policy(&round_dir(0), &key, |dir| {
        let (c, h, _) = train_policy_stage(&[&demos_dir], &names, dir, &preset.policy, None, seed)
            .context("training the policy")?;
        Ok((c, h))
    })?;
    if annealing {
        let cfg = preset.anneal_policy();
        key.policy = cfg.clone();
        key.init = Some(policy_hash.clone());
        key.anneal = true;
        let dir = if rounds == 0 {
            out.clone()
        } else {
            AssetPaths::new(&work.join("policy-anneal"))
        };
        let init = ckpt;
        (ckpt, policy_hash) = round_policy(&dir, &key, |dir| {
            let (c, h, _) = train_policy_stage(
                &[&demos_dir],
                &names,
                dir,
                &cfg,
                Some(&init),
                seed ^ ANNEAL_SEED_TAG,
            )
            .context("training the policy (second phase, [anneal])")?;
            join_phase_logs(&round_dir(0), dir)?;
            Ok((c, h))
        })?;
        key.anneal = false;
    }
    let mut data: Vec<PathBuf> = vec![demos_dir.clone()];
    let ft = preset.handover_policy();
    for r in 1..=rounds {
        let dir = work.join(format!("handover-r{r}"));
        let rep = collect_handover(
            &dir,
            &tasks,
            &ckpt,
            seed.wrapping_add(r as u64 - 1),
            &preset.handover,
            settings,
        )
        .with_context(|| format!("collecting handover demonstrations (round {r})"))?;
        data.push(dir);
        key.round = r;
        key.policy = ft.clone();
        key.handover.push(rep.kept);
        key.init = Some(policy_hash.clone());
        let init = ckpt;
        let dirs: Vec<&Path> = data.iter().map(|d| d.as_path()).collect();
        (ckpt, policy_hash) = round_policy(&round_dir(r), &key, |dir| {
            let (c, h, _) = train_policy_stage(
                &dirs,
                &names,
                dir,
                &ft,
                Some(&init),
                seed ^ 0x726f_756e_6431 ^ (r as u64 - 1),
            )
            .with_context(|| format!("fine-tuning the policy (round {r})"))?;
            Ok((c, h))
        })?;
    }
    let handover_kept = key.handover.clone();
    let all = rollouts_stage(&ckpt, &tasks, settings, &preset.rollouts, seed)
        .context("rolling the policy out")?;
    let mut counts = BTreeMap::new();
    for t in &all {
        let k = match &t.label {
            TrajectoryLabel::Nominal => "nominal",
            TrajectoryLabel::NaturalFailure { .. } => "natural_failure",
            TrajectoryLabel::Perturbed { benign: true, .. } => "perturbed_benign",
            TrajectoryLabel::Perturbed { .. } => "perturbed",
        };
        *counts.entry(k.to_string()).or_insert(0) += 1;
    }
    let (train, held) = split_rollouts(all, &preset.rollouts);
    let total = preset.verifier.encoder.steps
        + preset.verifier.world_model.teacher_forcing_steps
        + preset.verifier.world_model.self_rollout_steps
        + preset.verifier.risk_head.steps;
    let mut bar = Progress::new("train verifier", total);
    // The policy's nominal successes are few at CPU scale, so the expert demonstrations (also
    // nominal successes in training kitchens) join them as nominal data for φ, Ψ and as
    // negatives for R. Span statistics and calibration still use policy episodes only.
    let mut train = train;
    train.extend(crate::dataset::read_all(&demos_dir)?);
    let memory = memory_summaries(&ckpt, settings, &train).context("rebuilding keyframe banks")?;
    let (models, _vrep) = train_verifier(
        &train,
        &held,
        Some(&memory),
        &settings.verifier,
        settings.control.chunk_len,
        &preset.verifier,
        &mut |_| {
            bar.inc(1);
        },
    )
    .context("training the verifier")?;
    save_bundle(&models, &out.monitor())?;
    let models = Arc::new(models);
    // a policy that never succeeds leaves nothing to calibrate on: the assets are still
    // written, the manifest says why there is no calibration, and `run` refuses checkvla mode
    let (report, calibration_error) = match calibrate_stage(
        out,
        &ckpt,
        &policy_hash,
        &models,
        &tasks,
        settings,
        &preset.calibrate,
    ) {
        Ok(r) => (Some(r), None),
        Err(e) => (None, Some(format!("{e:#}"))),
    };
    let manifest = PipelineManifest {
        command: command.to_string(),
        preset: preset.clone(),
        settings_hash: settings.hash(),
        seed,
        policy_hash,
        monitor: models.provenance().into_iter().collect(),
        demonstrations: creport.kept,
        handover_demonstrations: handover_kept,
        rollouts: counts,
        calibration: report,
        calibration_error,
    };
    std::fs::write(out.manifest(), serde_json::to_string_pretty(&manifest)?)?;
    std::fs::write(
        out.root.join("config.toml"),
        crate::config::to_toml(settings)?,
    )?;
    Ok(manifest)
}

/// Rollouts of the policy in `out`, generated once and kept in `work/rollouts` (training set)
/// and `work/rollouts-heldout` (nominal successes for the span statistics). Kept rollouts are
/// reused only if they are of the same policy checkpoint and `[env]`; a run interrupted while
/// writing them starts them again.
pub fn cached_rollouts(
    out: &AssetPaths,
    work: &Path,
    preset: &Preset,
    settings: &Settings,
    seed: u64,
) -> Result<(Vec<Trajectory>, Vec<Trajectory>)> {
    let train_dir = work.join("rollouts");
    let held_dir = work.join("rollouts-heldout");
    let (ckpt, hash) = assets::load_policy(out)?;
    let command = format!("rollouts of policy {hash}");
    if train_dir.join("manifest.json").exists() {
        let m = crate::dataset::read_manifest(&train_dir)?;
        // manifests written before the `policy` field name the policy in the command only
        let of = m.policy.clone().or_else(|| {
            m.command
                .strip_prefix("rollouts of policy ")
                .map(str::to_string)
        });
        let fix = format!(
            "delete {} and {} to roll the policy out again",
            train_dir.display(),
            held_dir.display()
        );
        if of.as_deref() != Some(hash.as_str()) {
            anyhow::bail!(
                "{} holds rollouts of policy {}, not of the policy in {} ({hash}): {fix}",
                train_dir.display(),
                of.as_deref().unwrap_or("(not recorded)"),
                out.root.display()
            );
        }
        let d = m.env_differences(&settings.env)?;
        if !d.is_empty() {
            anyhow::bail!(
                "{} was rolled out under another environment ({}): {fix}",
                train_dir.display(),
                d.join("; ")
            );
        }
        return Ok((
            crate::dataset::read_all(&train_dir)?,
            crate::dataset::read_all(&held_dir).unwrap_or_default(),
        ));
    }
    // no manifest: nothing, or what an interrupted run appended; start both sets afresh
    for dir in [&train_dir, &held_dir] {
        match std::fs::remove_dir_all(dir) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                return Err(e).with_context(|| format!("clearing {}", dir.display()))
            }
            _ => {}
        }
    }
    let tasks = preset.task_defs()?;
    let all = rollouts_stage(&ckpt, &tasks, settings, &preset.rollouts, seed)?;
    let (train, held) = split_rollouts(all, &preset.rollouts);
    // the training set's manifest last: its presence says both sets are complete
    for (dir, set) in [(&held_dir, &held), (&train_dir, &train)] {
        let mut by_task: BTreeMap<String, Vec<Trajectory>> = BTreeMap::new();
        for t in set.iter() {
            by_task.entry(t.task.clone()).or_default().push(t.clone());
        }
        for (task, ts) in &by_task {
            crate::dataset::append(dir, task, ts)?;
        }
        crate::dataset::write_manifest(
            dir,
            &crate::dataset::Manifest {
                version: crate::dataset::DATASET_VERSION,
                command: command.clone(),
                kind: "policy rollouts (nominal, natural failures, perturbed)".into(),
                counts: by_task.iter().map(|(k, v)| (k.clone(), v.len())).collect(),
                kitchen_seeds: Vec::new(),
                settings_hash: settings.hash(),
                env: Some(serde_json::to_value(&settings.env)?),
                policy: Some(hash.clone()),
                collect: None,
            },
        )?;
    }
    Ok((train, held))
}

/// One verifier stage: `encoder`, `world-model` or `risk-head` (each loads the earlier ones
/// from the bundle folder and writes its own checkpoint; `risk-head` completes the bundle).
pub fn verifier_stage(
    stage: &str,
    out: &AssetPaths,
    work: &Path,
    preset: &Preset,
    settings: &Settings,
    seed: u64,
) -> Result<String> {
    use checkvla_verifier::encoder::Encoder;
    use checkvla_verifier::world_model::WorldModel;
    let (mut train, held) = cached_rollouts(out, work, preset, settings, seed)?;
    // as in the pipeline, the expert demonstrations join the rollouts as nominal successes
    let demos_dir = work.join("demos");
    if crate::dataset::holds_trajectories(&demos_dir) {
        train.extend(crate::dataset::read_all(&demos_dir)?);
    } else {
        eprintln!(
            "note: no demonstrations in {}: the verifier trains on the rollouts alone (the pipeline adds the expert demonstrations)",
            demos_dir.display()
        );
    }
    let nominal = super::verifier_pipeline::nominal_successes(&train)?;
    let dir = out.monitor();
    std::fs::create_dir_all(&dir)?;
    let cfg = &preset.verifier;
    let read = |name: &str| -> Result<Vec<u8>> {
        let p = dir.join(name);
        std::fs::read(&p).with_context(|| {
            format!(
                "reading {} (train the earlier verifier stage first)",
                p.display()
            )
        })
    };
    let msg = match stage {
        "encoder" => {
            let mut bar = Progress::new("train encoder", cfg.encoder.steps);
            let (enc, rep) =
                checkvla_verifier::train::train_encoder(&nominal, &cfg.encoder, &mut |_| {
                    bar.inc(1)
                })?;
            std::fs::write(dir.join("encoder.safetensors"), enc.to_bytes())?;
            format!(
                "encoder {}: loss {:.4} -> {:.4}",
                rep.version,
                rep.losses.first().unwrap_or(&f64::NAN),
                rep.losses.last().unwrap_or(&f64::NAN)
            )
        }
        "world-model" => {
            let enc = Encoder::from_bytes(&read("encoder.safetensors")?)?;
            let wm_cfg = super::verifier_pipeline::world_model_config(cfg);
            let mut bar = Progress::new(
                "train world model",
                wm_cfg.teacher_forcing_steps + wm_cfg.self_rollout_steps,
            );
            let (wm, rep) =
                checkvla_verifier::train::train_world_model(&nominal, &enc, &wm_cfg, &mut |_| {
                    bar.inc(1)
                })?;
            std::fs::write(dir.join("world_model.safetensors"), wm.to_bytes())?;
            format!(
                "world model {}: loss {:.4} -> {:.4}",
                rep.version,
                rep.losses.first().unwrap_or(&f64::NAN),
                rep.losses.last().unwrap_or(&f64::NAN)
            )
        }
        "risk-head" => {
            let encoder = Encoder::from_bytes(&read("encoder.safetensors")?)?;
            let world_model = WorldModel::from_bytes(&read("world_model.safetensors")?)?;
            let (ckpt, _) = assets::load_policy(out)?;
            let memory = memory_summaries(&ckpt, settings, &train)?;
            let mut bar = Progress::new("train risk head", cfg.risk_head.steps);
            let (models, rep, _) = super::verifier_pipeline::complete_monitor(
                encoder,
                world_model,
                &train,
                &held,
                Some(&memory),
                &settings.verifier,
                settings.control.chunk_len,
                cfg,
                &mut |_| bar.inc(1),
            )?;
            save_bundle(&models, &dir)?;
            format!(
                "risk head {}: loss {:.4} -> {:.4}; monitor bundle complete in {}",
                rep.version,
                rep.losses.first().unwrap_or(&f64::NAN),
                rep.losses.last().unwrap_or(&f64::NAN),
                dir.display()
            )
        }
        other => anyhow::bail!(
            "unknown verifier stage `{other}`; valid: encoder, world-model, risk-head"
        ),
    };
    Ok(msg)
}

/// A loss curve as PNG: the raw per-step loss and a 100-step running mean.
pub fn write_loss_plot(path: &Path, title: &str, losses: &[f64]) -> Result<()> {
    let raw: Vec<[f64; 2]> = losses
        .iter()
        .enumerate()
        .map(|(i, &l)| [i as f64 + 1.0, l])
        .collect();
    let w = 100usize.min(losses.len().max(1));
    let smooth: Vec<[f64; 2]> = (w..=losses.len())
        .map(|i| [i as f64, losses[i - w..i].iter().sum::<f64>() / w as f64])
        .collect();
    let plot = crate::report::plot::loss_curves_plot(
        title,
        &[
            ("per step".to_string(), raw),
            (format!("mean of {w}"), smooth),
        ],
    );
    crate::report::plot::write_line_plot(path, &plot)
}

/// m(ρ_t) for every tick of every trajectory: the policy's pooled features F_t written into a
/// keyframe bank by the same filter the loop runs online, summarised per tick.
pub fn memory_summaries(
    ckpt: &PolicyCheckpoint,
    settings: &Settings,
    trajs: &[Trajectory],
) -> Result<Vec<Vec<Vec<f32>>>> {
    use checkvla_control::ChunkPolicy;
    use rayon::prelude::*;
    let runtime = settings.policy.runtime();
    let weights = checkvla_policy::PolicyWeights::new(ckpt.clone())?;
    trajs
        .par_iter()
        .map(|t| -> Result<Vec<Vec<f32>>> {
            let mut policy = CheckVlaPolicy::from_weights(&weights, runtime.clone());
            let mut bank =
                checkvla_memory::KeyframeBank::new(settings.memory.clone(), policy.token_dim())?;
            let mut feature = Vec::new();
            let mut out = Vec::with_capacity(t.observations.len());
            for obs in &t.observations {
                policy
                    .features(obs, &mut feature)
                    .map_err(|e| anyhow::anyhow!("policy features: {e}"))?;
                let q =
                    <checkvla_obs::Observation as checkvla_control::Observation>::joint_positions(
                        obs,
                    );
                bank.observe(obs.tick, q, &feature)?;
                let mut m = Vec::new();
                bank.summary_vec(obs.tick, &mut m);
                out.push(m);
            }
            Ok(out)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn demo(task: &str, episode_seed: u64) -> Trajectory {
        Trajectory {
            task: task.into(),
            kitchen_seed: 0,
            episode_seed,
            observations: vec![],
            actions: vec![],
            chunk_starts: vec![0],
            success: true,
            label: TrajectoryLabel::Nominal,
            failure_tick: None,
            off_label_ticks: vec![],
            success_tick: None,
        }
    }

    #[test]
    fn training_keeps_the_preset_tasks_and_names_a_task_without_demonstrations() {
        let demos = vec![
            demo("open-drawer", 0),
            demo("navigate-to-sink", 1),
            demo("open-drawer", 2),
        ];
        let kept = select_tasks(demos.clone(), &["open-drawer"]).unwrap();
        assert_eq!(
            kept.iter().map(|d| d.episode_seed).collect::<Vec<_>>(),
            vec![0, 2]
        );
        let all = select_tasks(demos.clone(), &["navigate-to-sink", "open-drawer"]).unwrap();
        assert_eq!(all.len(), 3);
        let err = select_tasks(demos, &["open-drawer", "turn-on-stove"])
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("turn-on-stove") && !err.contains("open-drawer"),
            "{err}"
        );
        assert!(err.contains("checkvla collect"), "{err}");
    }
}
