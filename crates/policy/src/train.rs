//! Flow-matching training of the policy on recorded demonstrations: (trajectory, tick) samples,
//! chunk targets with tail padding, real keyframe banks rebuilt offline from the current
//! model's own features, AdamW with clipping and warm-up/cosine schedule, per-sample gradients
//! on rayon reduced in a fixed order (bit-identical results for any thread count).
//! It does no IO; the CLI saves the returned checkpoint.

use std::sync::Mutex;

use checkvla_control::Observation as LoopObservation;
use checkvla_memory::{
    reconstruct_at, CapacityPolicy, MemoryConfig, PauseDetector, RecordedTrajectory,
};
use checkvla_nn::{AdamW, ParamStore};
use checkvla_obs::Trajectory;
use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;

use crate::checkpoint::PolicyCheckpoint;
use crate::config::{PolicyConfig, PolicyTrainConfig, TimeSampling};
use crate::encode::{chunk_anchor, encode_observation};
use crate::model::{BankTokens, FlowTarget, ModelActs, PolicyModel};
use crate::normalize::ActionNormalizer;
use crate::resume::TrainState;
use crate::PolicyError;

/// Samples whose gradients one worker accumulates into one slab, in sample order. Fixed (not
/// the thread count), so the summation order, hence the result, is the same on any pool.
/// Every slab is zeroed and summed once per step (2.2 MB each at the full preset's model);
/// 8 samples per slab halved that traffic but was not measurably faster on 2 cores (fewer,
/// larger work items balance worse), so the finer grouping stays.
const GRAD_GROUP: usize = 4;

/// Parameters per task of the parallel slab reduction and EMA update.
const REDUCE_CHUNK: usize = 1 << 15;

/// Reported after every optimiser step.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainProgress {
    pub step: usize,
    pub steps: usize,
    /// Mean flow-matching loss of the step's batch.
    pub loss: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    pub lr: f64,
    /// Wall seconds spent so far preparing rounds: re-computing the demonstrations' features,
    /// drawing the round's samples, rebuilding their keyframe banks (timing only: it never
    /// enters the results).
    pub refresh_s: f64,
}

/// What a policy training run logs per optimiser step: the batch's mean loss and its split
/// over the action channels, so a channel that the network fits poorly shows even where the
/// total, averaged over every channel, has flattened.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LossHistory {
    /// Mean flow-matching loss of each step's batch.
    pub loss: Vec<f64>,
    /// Action channels per step in `channel_loss` (M).
    pub channels: usize,
    /// Each step's per-channel loss, `channels` values per step, step after step: the
    /// channel's weighted squared velocity error averaged over its positions
    /// ([`PolicyModel::flow_loss_by_channel`]) and over the batch's flow draws. An expert's
    /// term of `loss` is the mean of its channels' values.
    pub channel_loss: Vec<f32>,
}

impl LossHistory {
    fn new(channels: usize, steps: usize) -> LossHistory {
        LossHistory {
            loss: Vec::with_capacity(steps),
            channels,
            channel_loss: Vec::with_capacity(steps * channels),
        }
    }

    /// Steps logged.
    pub fn len(&self) -> usize {
        self.loss.len()
    }

    pub fn is_empty(&self) -> bool {
        self.loss.is_empty()
    }

    /// The last step's loss.
    pub fn last(&self) -> Option<f64> {
        self.loss.last().copied()
    }

    /// Step `i`'s per-channel losses.
    pub fn step_channels(&self, i: usize) -> &[f32] {
        &self.channel_loss[i * self.channels..(i + 1) * self.channels]
    }

    /// Each channel's mean loss over consecutive windows of `window` steps (the last one may
    /// be shorter): `(the window's last step, counted from 1, per-channel means)`.
    pub fn channel_window_means(&self, window: usize) -> Vec<(usize, Vec<f64>)> {
        let window = window.max(1);
        (0..self.len())
            .step_by(window)
            .map(|start| {
                let end = (start + window).min(self.len());
                let mut mean = vec![0.0; self.channels];
                for i in start..end {
                    for (m, &x) in mean.iter_mut().zip(self.step_channels(i)) {
                        *m += x as f64;
                    }
                }
                mean.iter_mut().for_each(|m| *m /= (end - start) as f64);
                (end, mean)
            })
            .collect()
    }

    fn push(&mut self, loss: f64, channels: &[f64]) {
        self.loss.push(loss);
        self.channel_loss.extend(channels.iter().map(|&x| x as f32));
    }
}

/// The chunk target A_t = actions[t..t+H], `(H, M)` row-major; positions past the end of the
/// episode repeat the last executed action (the robot holds its final command).
pub fn chunk_target(actions: &[Vec<f32>], t: usize, horizon: usize, action_dim: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(horizon * action_dim);
    let last = actions.len().saturating_sub(1);
    for h in 0..horizon {
        let row = &actions[(t + h).min(last)];
        out.extend((0..action_dim).map(|c| row.get(c).copied().unwrap_or(0.0)));
    }
    out
}

/// The first `lens[i]` actions of each demonstration, normalised (mean and std only, so they
/// stay valid once running-sum scales are fitted).
pub fn normalized_actions(
    normalizer: &ActionNormalizer,
    actions: &[&[Vec<f32>]],
    lens: &[usize],
) -> Vec<Vec<Vec<f32>>> {
    actions
        .iter()
        .zip(lens)
        .map(|(d, &n)| {
            d[..n]
                .iter()
                .map(|a| {
                    let mut a = a.clone();
                    normalizer.normalize(&mut a);
                    a
                })
                .collect()
        })
        .collect()
}

/// The action normaliser a fresh training run fits on the first `lens[i]` actions of each
/// demonstration's action rows (`actions[i]`, the demonstrations' own or relabelled ones, see
/// [`training_actions`]): per-channel mean and std (floored at `min_std`), the model's chunk
/// frame, running-sum scales from every 8th chunk window and the model's anchors; with the
/// normalised actions.
pub fn fit_normalizer(
    mc: &PolicyConfig,
    min_std: f32,
    actions: &[&[Vec<f32>]],
    lens: &[usize],
) -> (ActionNormalizer, Vec<Vec<Vec<f32>>>) {
    let (h, m) = (mc.horizon, mc.action_dim);
    let all: Vec<f32> = actions
        .iter()
        .zip(lens)
        .flat_map(|(d, &n)| d[..n].iter().flatten().copied())
        .collect();
    let mut normalizer =
        ActionNormalizer::fit(&all, m, min_std).with_chunk_frame(mc.mobility_frame.chunk_frame());
    let norm_actions = normalized_actions(&normalizer, actions, lens);
    if !mc.cumulative_channels.is_empty() {
        let windows = norm_actions.iter().flat_map(|na| {
            (0..na.len())
                .step_by(8)
                .map(move |t| chunk_target(na, t, h, m))
        });
        normalizer = normalizer
            .with_cumulative(&mc.cumulative_channels, h, windows)
            .with_anchor(mc.anchor());
    }
    let normalizer = normalizer
        .with_hand_anchor(mc.hand_anchor())
        .with_roll_anchor(mc.roll_anchor());
    (normalizer, norm_actions)
}

/// The action rows a training run of `cfg` learns from, one per demonstration: with
/// `relabel_held_base_force_n` above 0 the rows of [`crate::relabel::held_base_labels`]
/// (returned owned, with the summed statistics), else none (the demonstrations' own rows are
/// used as they are).
pub fn training_actions(
    demos: &[Trajectory],
    cfg: &PolicyTrainConfig,
) -> Option<(Vec<Vec<Vec<f32>>>, crate::relabel::RelabelStats)> {
    (cfg.relabel_held_base_force_n > 0.0).then(|| {
        let mut total = crate::relabel::RelabelStats::default();
        let rows = demos
            .iter()
            .map(|d| {
                let (a, st) = crate::relabel::held_base_labels(d, cfg.relabel_held_base_force_n);
                total.add(&st);
                a
            })
            .collect();
        (rows, total)
    })
}

/// The memory rules with `tokens_per_keyframe` set to the model's pooled tokens.
pub fn bank_config(memory: &MemoryConfig, model: &PolicyConfig) -> MemoryConfig {
    MemoryConfig {
        tokens_per_keyframe: model.pooled_tokens,
        ..memory.clone()
    }
}

/// Pooled features F_t − μ_F of the first `ticks` observations of `traj` under the given
/// weights, `(T, F)`; `feature_mean` μ_F may be empty (no centring).
pub fn trajectory_features(
    model: &PolicyModel,
    store: &ParamStore<f32>,
    acts: &mut ModelActs<f32>,
    traj: &Trajectory,
    ticks: usize,
    feature_mean: &[f32],
) -> Result<Vec<f32>, PolicyError> {
    masked_features(model, store, acts, traj, ticks, None, feature_mean)
}

/// As [`trajectory_features`], but only at the ticks where `mask` is true; the rows of the
/// other ticks are zero (and not centred). `None` computes every tick.
fn masked_features(
    model: &PolicyModel,
    store: &ParamStore<f32>,
    acts: &mut ModelActs<f32>,
    traj: &Trajectory,
    ticks: usize,
    mask: Option<&[bool]>,
    feature_mean: &[f32],
) -> Result<Vec<f32>, PolicyError> {
    let cfg = &model.cfg;
    let p = store.params();
    let fl = cfg.feature_len();
    let mut out = vec![0.0f32; ticks.min(traj.observations.len()) * fl];
    let mut f = Vec::new();
    for (t, obs) in traj.observations.iter().take(ticks).enumerate() {
        if mask.is_some_and(|m| !m.get(t).copied().unwrap_or(false)) {
            continue;
        }
        let inputs = encode_observation(cfg, obs)?;
        model.features_forward(&p, &mut acts.prefix, &inputs)?;
        acts.prefix.features(cfg.d_model, cfg.pooled_tokens, &mut f);
        for (x, m) in f.iter_mut().zip(feature_mean) {
            *x -= *m;
        }
        out[t * fl..(t + 1) * fl].copy_from_slice(&f);
    }
    Ok(out)
}

/// Every this many ticks of every demonstration enter the estimate of the checkpoint's μ_F
/// (tick 0 included): an unbiased subsample of all ticks at a fraction of the cost of
/// featurising every tick.
pub const FEATURE_MEAN_STRIDE: usize = 8;

/// The stride of the per-round estimate of μ_F, which only centres the round's bank tokens.
/// Coarser than [`FEATURE_MEAN_STRIDE`]: on the full preset's 3,000 demonstrations it still
/// averages about 8,000 ticks, and the μ_F ticks no longer dominate the round's featurising
/// (at stride 8 they were 64k of the 92k ticks featurised, the pause candidates 28k).
pub const ROUND_FEATURE_MEAN_STRIDE: usize = 64;

/// Mean feature μ_F over the ticks `0, stride, 2·stride, …` of every sequence `(T_i, F)`,
/// accumulated in f64 in order (`stride` 1: every tick).
pub fn feature_mean(features: &[Vec<f32>], feature_len: usize, stride: usize) -> Vec<f32> {
    let mut sum = vec![0.0f64; feature_len];
    let mut n = 0usize;
    for f in features {
        for row in f.chunks_exact(feature_len).step_by(stride.max(1)) {
            for (s, x) in sum.iter_mut().zip(row) {
                *s += *x as f64;
            }
            n += 1;
        }
    }
    sum.iter().map(|s| (s / n.max(1) as f64) as f32).collect()
}

/// The ticks of `traj` (first `ticks`) whose features anything reads during training: the
/// pause candidates of the keyframe filter (its only feature reads, for the event-driven and
/// recent-K banks; the candidates depend on joint positions alone, so they are fixed across
/// training), every tick for the uniformly spaced bank, and the μ_F subsample (every
/// `mean_stride`-th tick).
pub fn feature_mask(
    memory: &MemoryConfig,
    traj: &Trajectory,
    ticks: usize,
    mean_stride: usize,
) -> Result<Vec<bool>, PolicyError> {
    let n = ticks.min(traj.observations.len());
    if memory.capacity_policy == CapacityPolicy::UniformSpaced {
        return Ok(vec![true; n]);
    }
    let mut mask = stride_mask(n, mean_stride);
    let mut det = PauseDetector::new(memory.pause_window_ticks, memory.confirm_delay_ticks);
    for (t, o) in traj.observations.iter().take(n).enumerate() {
        if let Some(c) = det.push(t as u64, LoopObservation::joint_positions(o))? {
            if let Some(m) = mask.get_mut(c as usize) {
                *m = true;
            }
        }
    }
    Ok(mask)
}

/// Ticks `0, stride, 2·stride, …` of `n`.
fn stride_mask(n: usize, stride: usize) -> Vec<bool> {
    (0..n).map(|t| t % stride.max(1) == 0).collect()
}

/// Raw features of all demos under the current weights at their masked ticks, parallel over
/// demos.
fn all_features(
    pool: &rayon::ThreadPool,
    model: &PolicyModel,
    store: &ParamStore<f32>,
    acts: &[Mutex<ModelActs<f32>>],
    demos: &[Trajectory],
    lens: &[usize],
    masks: &[Vec<bool>],
) -> Result<Vec<Vec<f32>>, PolicyError> {
    let threads = acts.len();
    let features: Vec<Result<Vec<f32>, PolicyError>> = pool.install(|| {
        demos
            .par_iter()
            .zip(lens.par_iter())
            .zip(masks.par_iter())
            .map(|((d, &n), mask)| {
                let i = rayon::current_thread_index().unwrap_or(0) % threads;
                let mut a = acts[i].lock().expect("acts lock");
                masked_features(model, store, &mut a, d, n, Some(mask), &[])
            })
            .collect()
    });
    features.into_iter().collect()
}

/// The banks the policy sees at `ticks` of `traj` when its features are `features` `(T, F)`:
/// the online write filter run offline (checkvla_memory::reconstruct_at) on the same joint
/// signal the loop feeds it (`checkvla_control::Observation::joint_positions`).
pub fn banks_at(
    cfg: &PolicyConfig,
    memory: &MemoryConfig,
    traj: &Trajectory,
    features: &[f32],
    ticks: &[u64],
) -> Result<Vec<BankTokens>, PolicyError> {
    let t_len = features.len() / cfg.feature_len();
    let q: Vec<Vec<f32>> = traj
        .observations
        .iter()
        .take(t_len)
        .map(|o| LoopObservation::joint_positions(o).to_vec())
        .collect();
    let joint_dim = q.first().map_or(0, |r| r.len());
    if q.iter().any(|r| r.len() != joint_dim) {
        return Err(PolicyError::Data(format!(
            "joint dimension changes within trajectory {} / {}",
            traj.task, traj.episode_seed
        )));
    }
    let flat: Vec<f32> = q.concat();
    let rec = RecordedTrajectory {
        joint_dim,
        joint_positions: &flat,
        features,
    };
    let banks = reconstruct_at(&bank_config(memory, cfg), cfg.d_model, rec, ticks)?;
    banks
        .iter()
        .map(|b| BankTokens::from_bank(b, cfg.d_model))
        .collect()
}

/// One training sample, fully determined before the parallel section.
struct Sample {
    traj: usize,
    tick: usize,
    bank: usize,
    flows: Vec<Flow>,
    /// shown without its scene (`PolicyConfig::scene_dropout`)
    drop_scene: bool,
    /// the seed of its entity dropout (`PolicyTrainConfig::entity_dropout`), when on
    drop_entities: Option<u64>,
}

/// One flow-matching draw of a sample.
struct Flow {
    u: f32,
    noise: Vec<f32>, // (H, M)
    clean_rows: usize,
}

fn lr_at(cfg: &PolicyTrainConfig, step: usize) -> f64 {
    let base = cfg.optimizer.lr;
    if step < cfg.warmup_steps {
        return base * (step + 1) as f64 / cfg.warmup_steps as f64;
    }
    let span = cfg.steps.saturating_sub(cfg.warmup_steps).max(1);
    let x = (step - cfg.warmup_steps) as f64 / span as f64;
    let cos = 0.5 * (1.0 + (std::f64::consts::PI * x.min(1.0)).cos());
    base * (cfg.min_lr_frac + (1.0 - cfg.min_lr_frac) * cos)
}

/// One chunk window (demonstration, start tick): a group (task) uniformly, then, with
/// probability `boundary_prob` and if the group has any, one of its chunk-boundary windows
/// uniformly, otherwise one of all its windows. At probability 0 no draw is spent on the
/// choice, so the random stream is that of the plain task-balanced draw.
fn draw_window<R: Rng + ?Sized>(
    groups: &[Vec<(usize, usize)>],
    at_boundary: &[Vec<(usize, usize)>],
    boundary_prob: f64,
    rng: &mut R,
) -> (usize, usize) {
    let g = rng.gen_range(0..groups.len());
    let group = if boundary_prob > 0.0 && !at_boundary[g].is_empty() && rng.gen_bool(boundary_prob)
    {
        &at_boundary[g]
    } else {
        &groups[g]
    };
    group[rng.gen_range(0..group.len())]
}

/// Trains a policy on `demos` by conditional flow matching. Returns the checkpoint and the
/// per-step loss, in total and per action channel. Deterministic given `rng` (independent of
/// `cfg.threads`).
///
/// Per round of `refresh_every_steps` steps: features F_t are recomputed with the current
/// weights at every demo tick the banks can read (the filter's pause candidates, see
/// [`feature_mask`]) and centred by their mean μ_F (estimated on every
/// [`ROUND_FEATURE_MEAN_STRIDE`]-th tick), the round's samples are drawn, and
/// their banks are rebuilt from those features by the online filter, so the policy trains on
/// real banks of its own (slightly stale: up to one round old) features. The bank tokens are
/// inputs, not differentiated through. The final μ_F (every [`FEATURE_MEAN_STRIDE`]-th tick)
/// is stored in the checkpoint.
pub fn train_policy(
    demos: &[Trajectory],
    cfg: &PolicyTrainConfig,
    progress: impl FnMut(&TrainProgress),
    rng: &mut ChaCha8Rng,
) -> Result<(PolicyCheckpoint, LossHistory), PolicyError> {
    train_policy_from(demos, cfg, None, progress, rng)
}

/// As [`train_policy`], but starting from the weights and action normaliser of `init` when
/// given (fine-tuning, e.g. on demonstrations aggregated from the policy's own states). The
/// model configuration of `init` must equal `cfg.model` (with the proprio width resolved).
pub fn train_policy_from(
    demos: &[Trajectory],
    cfg: &PolicyTrainConfig,
    init: Option<&PolicyCheckpoint>,
    progress: impl FnMut(&TrainProgress),
    rng: &mut ChaCha8Rng,
) -> Result<(PolicyCheckpoint, LossHistory), PolicyError> {
    train_policy_resumable(demos, cfg, init, None, None, progress, rng)
}

/// The caller's store for [`TrainState`]s: called at the start of every round after the
/// first; an error (say [`PolicyError::SaveState`]) ends the training with it.
pub type SaveState<'a> = &'a mut dyn FnMut(&TrainState) -> Result<(), PolicyError>;

/// As [`train_policy_from`], resumable: `save` receives the run's state at the start of every
/// round after the first, and a run given such a state (`from`) continues from its step with
/// the same result, bit for bit, as the run that saved it would have reached (the thread
/// count may differ). A state saved by a run started with another configuration, other
/// demonstrations, another initial checkpoint or another generator state is refused.
pub fn train_policy_resumable(
    demos: &[Trajectory],
    cfg: &PolicyTrainConfig,
    init: Option<&PolicyCheckpoint>,
    from: Option<TrainState>,
    mut save: Option<SaveState<'_>>,
    mut progress: impl FnMut(&TrainProgress),
    rng: &mut ChaCha8Rng,
) -> Result<(PolicyCheckpoint, LossHistory), PolicyError> {
    let fingerprint = (from.is_some() || save.is_some())
        .then(|| crate::resume::fingerprint(demos, cfg, init, rng));
    if let (Some(f), Some(s)) = (&fingerprint, &from) {
        if s.fingerprint() != f {
            return Err(PolicyError::Resume(format!(
                "the saved training state (step {}) belongs to a run started with another \
                 configuration, other demonstrations, another initial checkpoint or another \
                 seed",
                s.step()
            )));
        }
        if s.step() >= cfg.steps {
            return Err(PolicyError::Resume(format!(
                "the saved training state is at step {}, the run has {} steps",
                s.step(),
                cfg.steps
            )));
        }
    }
    let mut mc = cfg.model.clone();
    if mc.proprio_dim == 0 {
        mc.proprio_dim = demos
            .iter()
            .find_map(|d| d.observations.first())
            .map_or(0, |o| o.proprio.to_vec().len());
    }
    let mc = &mc;
    mc.validate()?;
    cfg.memory.validate()?;
    if !(0.0..=1.0).contains(&cfg.boundary_sample_prob) {
        return Err(PolicyError::InvalidConfig {
            field: "boundary_sample_prob",
            why: "must lie in [0, 1]",
        });
    }
    if !(0.0..=1.0).contains(&cfg.clean_prefix_prob) {
        return Err(PolicyError::InvalidConfig {
            field: "clean_prefix_prob",
            why: "must lie in [0, 1]",
        });
    }
    if cfg.batch_size == 0
        || cfg.steps == 0
        || cfg.refresh_every_steps == 0
        || cfg.flow_samples == 0
    {
        return Err(PolicyError::InvalidConfig {
            field: "steps/batch_size/refresh_every_steps/flow_samples",
            why: "must be at least 1",
        });
    }
    let (h, m) = (mc.horizon, mc.action_dim);
    // usable ticks per demo: an observation with an executed action
    let lens: Vec<usize> = demos
        .iter()
        .map(|d| d.observations.len().min(d.actions.len()))
        .collect();
    let total: usize = lens.iter().sum();
    if total == 0 {
        return Err(PolicyError::Data(
            "no (observation, action) pairs in the demos".into(),
        ));
    }
    for d in demos {
        if let Some(a) = d.actions.iter().find(|a| a.len() != m) {
            return Err(PolicyError::Data(format!(
                "action of {} channels in {} (seed {}), the model has M = {m}",
                a.len(),
                d.task,
                d.episode_seed
            )));
        }
        if let Some(o) = d.observations.first() {
            let got = o.proprio.to_vec().len();
            if got != mc.proprio_dim {
                return Err(PolicyError::ProprioDim {
                    expected: mc.proprio_dim,
                    got,
                });
            }
            let scan = o.range_scan.as_ref().map_or(0, Vec::len);
            if mc.range_scan_rays > 0 && scan != mc.range_scan_rays {
                return Err(PolicyError::RangeScan {
                    expected: mc.range_scan_rays,
                    got: scan,
                });
            }
        }
    }
    if !cfg.relabel_held_base_force_n.is_finite() || cfg.relabel_held_base_force_n < 0.0 {
        return Err(PolicyError::InvalidConfig {
            field: "relabel_held_base_force_n",
            why: "must be a finite force of at least 0 N (0: off)",
        });
    }
    if !(0.0..1.0).contains(&cfg.entity_dropout) {
        return Err(PolicyError::InvalidConfig {
            field: "entity_dropout",
            why: "must lie in [0, 1): the chance that a sample loses each unnamed entity token (e.g. 0.5; 0: off)",
        });
    }
    if !cfg.entity_dropout_keep_relevance.is_finite() {
        return Err(PolicyError::InvalidConfig {
            field: "entity_dropout_keep_relevance",
            why: "must be a finite relevance (a cosine, e.g. 0.15)",
        });
    }
    let relabeled = training_actions(demos, cfg);
    let rows: Vec<&[Vec<f32>]> = match &relabeled {
        Some((r, _)) => r.iter().map(Vec::as_slice).collect(),
        None => demos.iter().map(|d| d.actions.as_slice()).collect(),
    };
    let (normalizer, norm_actions) = match init {
        Some(i) => {
            // scene dropout changes what is trained, not the network: a checkpoint may be
            // fine-tuned with or without it
            let same_network = crate::config::PolicyConfig {
                scene_dropout: mc.scene_dropout,
                ..i.config.clone()
            } == *mc;
            if !same_network {
                return Err(PolicyError::Data(format!(
                    "the initial checkpoint's model configuration differs from the training configuration: {:?} vs {:?}",
                    i.config, mc
                )));
            }
            let na = normalized_actions(&i.normalizer, &rows, &lens);
            (i.normalizer.clone(), na)
        }
        None => fit_normalizer(mc, cfg.normalizer_min_std, &rows, &lens),
    };
    drop(rows);
    let relabel_note = relabeled.map(|(_, st)| {
        let per = |k: usize| st.abs_change[k] / st.relabeled.max(1) as f64;
        format!(
            "{} of {} ticks relabelled; mean |change| forward {:.3}, lateral {:.3}, yaw {:.3}",
            st.relabeled,
            st.ticks,
            per(0),
            per(1),
            per(2)
        )
    });

    let mut ckpt = match init {
        Some(i) => {
            let mut c = i.clone();
            c.normalizer = normalizer.clone();
            c.config = mc.clone();
            c
        }
        None => PolicyCheckpoint::init(mc, normalizer.clone(), rng)?,
    };
    if let Some(n) = relabel_note {
        ckpt.info.insert("relabel_held_base".into(), n);
    }
    let model = ckpt.model()?;
    let mut opt = AdamW::new(cfg.optimizer, &ckpt.store);
    let threads = cfg.threads.max(1);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| PolicyError::Data(format!("thread pool: {e}")))?;
    let max_mem = cfg.memory.budget * mc.pooled_tokens;
    let acts: Vec<Mutex<ModelActs<f32>>> = (0..threads)
        .map(|_| Mutex::new(model.acts(max_mem)))
        .collect();
    let mut slabs: Vec<Vec<f32>> = (0..cfg.batch_size.div_ceil(GRAD_GROUP))
        .map(|_| ckpt.store.new_grad_slab())
        .collect();
    let mut history = LossHistory::new(m, cfg.steps);
    // (trajectory, tick) pairs whose chunk window holds only on-label actions
    let windows: Vec<(usize, usize)> = demos
        .iter()
        .enumerate()
        .flat_map(|(i, d)| {
            (0..d.window_starts())
                .filter(move |&t| d.window_on_label(t as u64, h as u64))
                .map(move |t| (i, t))
        })
        .collect();
    if windows.is_empty() {
        return Err(PolicyError::Data(
            "every chunk window of the demos contains off-label (noise-burst) ticks; collect with a lower burst rate".into(),
        ));
    }
    // Task-balanced sampling: a task uniformly, then one of its windows uniformly, so long
    // composite demonstrations do not crowd out short atomic ones. Tasks in name order.
    let by_task: Vec<Vec<(usize, usize)>> = if cfg.task_balanced {
        let mut m: std::collections::BTreeMap<&str, Vec<(usize, usize)>> = Default::default();
        for &(i, t) in &windows {
            m.entry(demos[i].task.as_str()).or_default().push((i, t));
        }
        m.into_values().collect()
    } else {
        vec![windows]
    };
    // the same groups' windows that start at a chunk boundary (tick % H == 0)
    let at_boundary: Vec<Vec<(usize, usize)>> = by_task
        .iter()
        .map(|g| g.iter().copied().filter(|&(_, t)| t % h == 0).collect())
        .collect();

    // ticks whose features the banks and μ_F read (fixed: the candidates follow the joints)
    let masks: Vec<Vec<bool>> = demos
        .iter()
        .zip(&lens)
        .map(|(d, &n)| feature_mask(&cfg.memory, d, n, ROUND_FEATURE_MEAN_STRIDE))
        .collect::<Result<_, _>>()?;

    if !(0.0..1.0).contains(&cfg.ema_decay) {
        return Err(PolicyError::InvalidConfig {
            field: "ema_decay",
            why: "must lie in [0, 1)",
        });
    }
    let mut ema: Option<Vec<f32>> = (cfg.ema_decay > 0.0).then(|| ckpt.store.values().to_vec());

    let mut step = 0;
    let mut refresh_s = 0.0;
    if let Some(s) = from {
        let n = ckpt.store.n_params();
        if s.values.len() != n || s.ema.is_some() != ema.is_some() {
            return Err(PolicyError::Resume(format!(
                "the saved training state holds {} parameters{}, the model has {n}{}",
                s.values.len(),
                if s.ema.is_some() { " and an EMA" } else { "" },
                if ema.is_some() { " and an EMA" } else { "" },
            )));
        }
        ckpt.store.values_mut().copy_from_slice(&s.values);
        opt.restore(s.header.adam_t, &s.m, &s.v)
            .map_err(PolicyError::Resume)?;
        ema = s.ema;
        if s.history.channels != m {
            return Err(PolicyError::Resume(format!(
                "the saved training state logs {} action channels, the model has {m}",
                s.history.channels
            )));
        }
        history = s.history;
        step = s.header.step;
        refresh_s = s.header.refresh_s;
        *rng = s.header.rng.restore()?;
    }
    let resumed_at = step;
    while step < cfg.steps {
        if let (Some(save), Some(f)) = (save.as_mut(), &fingerprint) {
            if step > resumed_at {
                let (m, v) = opt.moments();
                save(&TrainState {
                    header: crate::resume::Header {
                        fingerprint: f.clone(),
                        step,
                        refresh_s,
                        adam_t: opt.t,
                        rng: crate::resume::RngState::of(rng),
                        n_params: ckpt.store.n_params(),
                        ema: ema.is_some(),
                        history_len: history.len(),
                        channels: history.channels,
                    },
                    values: ckpt.store.values().to_vec(),
                    m: m.to_vec(),
                    v: v.to_vec(),
                    ema: ema.clone(),
                    history: history.clone(),
                })?;
            }
        }
        let round_steps = cfg.refresh_every_steps.min(cfg.steps - step);
        let refresh_started = std::time::Instant::now();
        // 1. features of every demo tick under the current weights, centred by their mean
        let mut features = all_features(&pool, &model, &ckpt.store, &acts, demos, &lens, &masks)?;
        let mu = feature_mean(&features, mc.feature_len(), ROUND_FEATURE_MEAN_STRIDE);
        for (f, mask) in features.iter_mut().zip(&masks) {
            for (row, _) in f
                .chunks_exact_mut(mu.len())
                .zip(mask)
                .filter(|(_, &keep)| keep)
            {
                row.iter_mut().zip(&mu).for_each(|(x, m)| *x -= m);
            }
        }
        // 2. the round's samples, drawn sequentially from rng
        let mut samples = Vec::with_capacity(round_steps * cfg.batch_size);
        let mut wanted: Vec<Vec<u64>> = vec![Vec::new(); demos.len()];
        for _ in 0..round_steps * cfg.batch_size {
            let (traj, tick) = draw_window(&by_task, &at_boundary, cfg.boundary_sample_prob, rng);
            let flows = (0..cfg.flow_samples)
                .map(|_| {
                    // uniform: f32 → f64 → f32 returns the draw itself, bit for bit
                    let r: f32 = rng.gen_range(0.0..1.0);
                    let u = cfg.time_sampling.u_from_uniform(r as f64) as f32;
                    let noise: Vec<f32> = (0..h * m)
                        .map(|_| StandardNormal.sample(&mut *rng))
                        .collect();
                    let clean_rows =
                        if cfg.clean_prefix_max_rows > 0 && rng.gen_bool(cfg.clean_prefix_prob) {
                            rng.gen_range(1..=cfg.clean_prefix_max_rows.min(h - 1))
                        } else {
                            0
                        };
                    Flow {
                        u,
                        noise,
                        clean_rows,
                    }
                })
                .collect();
            // drawn only when on, so that without it the stream is the same as before
            let drop_scene = mc.scene_dropout > 0.0 && rng.gen_bool(mc.scene_dropout as f64);
            let drop_entities = (cfg.entity_dropout > 0.0).then(|| rng.gen::<u64>());
            samples.push(Sample {
                traj,
                tick,
                bank: wanted[traj].len(),
                flows,
                drop_scene,
                drop_entities,
            });
            wanted[traj].push(tick as u64);
        }
        // 3. real banks at the sampled ticks (parallel over demos)
        let banks: Vec<Result<Vec<BankTokens>, PolicyError>> = pool.install(|| {
            (0..demos.len())
                .into_par_iter()
                .map(|i| {
                    if wanted[i].is_empty() {
                        return Ok(Vec::new());
                    }
                    banks_at(mc, &cfg.memory, &demos[i], &features[i], &wanted[i])
                })
                .collect()
        });
        let banks: Vec<Vec<BankTokens>> = banks.into_iter().collect::<Result<_, _>>()?;
        drop(features);
        refresh_s += refresh_started.elapsed().as_secs_f64();
        // 4. optimiser steps
        for batch in samples.chunks(cfg.batch_size) {
            let store = &ckpt.store;
            let groups = batch.chunks(GRAD_GROUP);
            let n_groups = groups.len();
            let losses: Vec<Result<(f64, Vec<f64>), PolicyError>> = pool.install(|| {
                slabs[..n_groups]
                    .par_iter_mut()
                    .zip(groups.collect::<Vec<_>>().into_par_iter())
                    .map(|(slab, group)| {
                        let i = rayon::current_thread_index().unwrap_or(0) % threads;
                        let mut a = acts[i].lock().expect("acts lock");
                        slab.fill(0.0);
                        let (p, mut g) = store.split_with(slab);
                        let (mut loss, mut channels) = (0.0, vec![0.0; m]);
                        for s in group {
                            let d = &demos[s.traj];
                            let obs = &d.observations[s.tick];
                            let mut inputs = encode_observation(mc, obs)?;
                            if let Some(seed) = s.drop_entities {
                                inputs.drop_entities(
                                    mc,
                                    cfg.entity_dropout,
                                    cfg.entity_dropout_keep_relevance,
                                    &mut ChaCha8Rng::seed_from_u64(seed),
                                );
                            }
                            let empty = BankTokens::empty();
                            let bank = if s.drop_scene {
                                inputs.drop_scene(mc);
                                &empty
                            } else {
                                &banks[s.traj][s.bank]
                            };
                            let mut target = chunk_target(&norm_actions[s.traj], s.tick, h, m);
                            normalizer.to_model(&mut target, chunk_anchor(mc, obs));
                            let fts: Vec<FlowTarget> = s
                                .flows
                                .iter()
                                .map(|f| FlowTarget {
                                    actions: &target,
                                    noise: &f.noise,
                                    u: f.u,
                                    clean_rows: f.clean_rows,
                                    weight: cfg.loss_weighting.weight(f.u as f64) as f32,
                                })
                                .collect();
                            loss += model.flow_loss_by_channel(
                                &p,
                                Some(&mut g),
                                &mut a,
                                &inputs,
                                bank,
                                &fts,
                                Some(&mut channels),
                            )?;
                        }
                        Ok((loss, channels))
                    })
                    .collect()
            });
            // summed in group order: the same result on any pool
            let (mut loss, mut channels) = (0.0, vec![0.0; m]);
            for l in losses {
                let (l, c) = l?;
                loss += l;
                channels.iter_mut().zip(c).for_each(|(a, b)| *a += b);
            }
            let terms = batch.len() * cfg.flow_samples;
            loss /= terms as f64;
            channels.iter_mut().for_each(|c| *c /= terms as f64);
            if !loss.is_finite() {
                return Err(PolicyError::NonFiniteOutput);
            }
            let scale = 1.0 / terms as f32;
            {
                // every element sums the slabs in slab order: the same result on any pool,
                // split over parameter ranges so both cores share the memory traffic
                let grad = ckpt.store.grads_mut();
                let used = &slabs[..n_groups];
                pool.install(|| {
                    grad.par_chunks_mut(REDUCE_CHUNK)
                        .enumerate()
                        .for_each(|(ci, gc)| {
                            let (o, n) = (ci * REDUCE_CHUNK, gc.len());
                            gc.fill(0.0);
                            for slab in used {
                                for (g, s) in gc.iter_mut().zip(&slab[o..o + n]) {
                                    *g += *s * scale;
                                }
                            }
                        })
                });
            }
            let lr = lr_at(cfg, step);
            opt.cfg.lr = lr;
            let stats = opt.step(&mut ckpt.store);
            if let Some(e) = ema.as_mut() {
                let d = cfg.ema_decay.min((1 + step) as f64 / (10 + step) as f64) as f32;
                let values = ckpt.store.values();
                pool.install(|| {
                    e.par_chunks_mut(REDUCE_CHUNK)
                        .zip(values.par_chunks(REDUCE_CHUNK))
                        .for_each(|(mc, xc)| {
                            for (m, &x) in mc.iter_mut().zip(xc) {
                                *m = d * *m + (1.0 - d) * x;
                            }
                        })
                });
            }
            history.push(loss, &channels);
            step += 1;
            progress(&TrainProgress {
                step,
                steps: cfg.steps,
                loss,
                grad_norm: stats.grad_norm,
                lr,
                refresh_s,
            });
        }
    }
    if let Some(e) = ema {
        ckpt.store.values_mut().copy_from_slice(&e);
        ckpt.info
            .insert("ema_decay".into(), cfg.ema_decay.to_string());
    }
    // μ_F of the final weights: exported features are centred by it (see `PolicyCheckpoint`)
    let mean_masks: Vec<Vec<bool>> = lens
        .iter()
        .map(|&n| stride_mask(n, FEATURE_MEAN_STRIDE))
        .collect();
    let features = all_features(&pool, &model, &ckpt.store, &acts, demos, &lens, &mean_masks)?;
    ckpt.feature_mean = feature_mean(&features, mc.feature_len(), FEATURE_MEAN_STRIDE);
    ckpt.info.insert("steps".into(), cfg.steps.to_string());
    ckpt.info
        .insert("batch_size".into(), cfg.batch_size.to_string());
    if cfg.flow_samples > 1 || cfg.time_sampling != TimeSampling::Uniform {
        ckpt.info
            .insert("flow_samples".into(), cfg.flow_samples.to_string());
        ckpt.info
            .insert("time_sampling".into(), format!("{:?}", cfg.time_sampling));
    }
    if cfg.boundary_sample_prob > 0.0 {
        ckpt.info.insert(
            "boundary_sample_prob".into(),
            cfg.boundary_sample_prob.to_string(),
        );
    }
    ckpt.info.insert("demos".into(), demos.len().to_string());
    if let Some(l) = history.last() {
        ckpt.info.insert("final_loss".into(), format!("{l:.5}"));
    }
    Ok((ckpt, history))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn boundary_windows_are_drawn_at_their_rate_and_probability_zero_keeps_the_stream() {
        let h = 5;
        // two tasks: windows at every tick of two demonstrations each
        let groups: Vec<Vec<(usize, usize)>> = vec![
            (0..2).flat_map(|d| (0..23).map(move |t| (d, t))).collect(),
            (2..4).flat_map(|d| (0..41).map(move |t| (d, t))).collect(),
        ];
        let at_boundary: Vec<Vec<(usize, usize)>> = groups
            .iter()
            .map(|g| g.iter().copied().filter(|&(_, t)| t % h == 0).collect())
            .collect();
        let draws = |p: f64| {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
            (0..4000)
                .map(|_| draw_window(&groups, &at_boundary, p, &mut rng))
                .collect::<Vec<_>>()
        };
        let share = |d: &[(usize, usize)]| {
            d.iter().filter(|&&(_, t)| t % h == 0).count() as f64 / d.len() as f64
        };
        // uniform windows start at a boundary about 1/h of the time
        let d0 = draws(0.0);
        assert!((share(&d0) - 0.2).abs() < 0.04, "{}", share(&d0));
        assert!(draws(1.0).iter().all(|&(_, t)| t % h == 0));
        // half the draws at a boundary, the other half uniform: 0.5 + 0.5/h
        let d5 = draws(0.5);
        assert!((share(&d5) - 0.6).abs() < 0.04, "{}", share(&d5));
        // both tasks still drawn about equally often
        let first = d5.iter().filter(|&&(d, _)| d < 2).count() as f64 / d5.len() as f64;
        assert!((first - 0.5).abs() < 0.04, "{first}");
        // probability 0 spends no draw: the plain task-balanced stream
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let plain: Vec<(usize, usize)> = (0..4000)
            .map(|_| {
                let g = &groups[rng.gen_range(0..groups.len())];
                g[rng.gen_range(0..g.len())]
            })
            .collect();
        assert_eq!(d0, plain);
    }
}
