//! Training entry points for the CLI (`checkvla train encoder|world-model|risk-head`): each
//! takes in-memory trajectories and a serde config (CPU-sized `Default`, `tiny()` for tests),
//! reports progress through a callback and returns the frozen f32 model with its loss history.
//! Plus the held-out span statistics fit and small evaluation helpers. No file IO here: save
//! the returned models with their `to_bytes` (safetensors, content hash = version).

use std::time::Instant;

use checkvla_nn::{AdamW, AdamWConfig, ParamStore, Scalar};
use checkvla_obs::{action, nominal_step, Observation, Trajectory, TrajectoryLabel};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::discrepancy::{DiscrepancySample, Distance, MonitorTuple, SpanStats};
use crate::encoder::{Encoder, EncoderConfig};
use crate::error::{bad_config, VerifierError};
use crate::monitor::{CheckVlaMonitor, MonitorModels, Trigger};
use crate::onset::{EpisodeClass, OnsetRule, SupervisionLabel};
use crate::risk_head::{RiskBatch, RiskHead, RiskHeadConfig};
use crate::util::proprio_features;
use crate::world_model::{WmBatch, WorldModel, WorldModelConfig};

/// One progress report (once per optimiser step).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Progress<'a> {
    /// e.g. "encoder", "teacher_forcing", "self_rollout", "risk_head".
    pub stage: &'a str,
    /// 1-based step within the stage.
    pub step: usize,
    pub total: usize,
    /// Mean loss of this step's batch.
    pub loss: f64,
}

/// What a training run did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainReport {
    /// (stage, steps) in order.
    pub stages: Vec<(String, usize)>,
    /// Loss of every step, all stages concatenated.
    pub losses: Vec<f64>,
    pub n_params: usize,
    pub wall_s: f64,
    /// Content hash of the returned model (its version).
    pub version: String,
}

impl TrainReport {
    /// Mean loss of the first / last `n` steps of a stage.
    pub fn stage_mean(&self, stage: &str, first: bool, n: usize) -> Option<f64> {
        let mut off = 0;
        for (s, len) in &self.stages {
            if s == stage {
                let l = &self.losses[off..off + len];
                let n = n.min(l.len()).max(1);
                let part = if first { &l[..n] } else { &l[l.len() - n..] };
                return Some(part.iter().sum::<f64>() / part.len() as f64);
            }
            off += len;
        }
        None
    }
}

fn scale_grads<T: Scalar>(store: &mut ParamStore<T>, s: f64) {
    let s = T::from_f64(s);
    store.grads_mut().iter_mut().for_each(|g| *g *= s);
}

fn nominal_successes(data: &[Trajectory]) -> impl Iterator<Item = &Trajectory> {
    data.iter()
        .filter(|t| t.success && t.label == TrajectoryLabel::Nominal)
}

// ---------------------------------------------------------------------------------------------
// encoder

/// Training of φ by denoising reconstruction: from observations with N(0, σ²) noise on every
/// continuous input, reconstruct the clean proprio vector and, for each visible entity queried
/// by its identity (kind + category code), its pose, size, articulation and grasp state.
/// Why: the monitor needs features that keep exactly the state that actions change (poses of
/// the body and of every visible entity); reconstruction cannot collapse, needs no EMA target
/// or variance/covariance terms, and trains in seconds on CPU. Denoising makes z insensitive
/// to sensing noise at the scale σ.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EncoderTrainConfig {
    pub model: EncoderConfig,
    pub steps: usize,
    /// Observations per step.
    pub batch: usize,
    pub optimizer: AdamWConfig,
    /// σ of the input noise.
    pub noise_std: f64,
    pub seed: u64,
}

impl Default for EncoderTrainConfig {
    fn default() -> Self {
        EncoderTrainConfig {
            model: EncoderConfig::default(),
            steps: 4000,
            batch: 32,
            optimizer: AdamWConfig {
                lr: 1e-3,
                ..Default::default()
            },
            noise_std: 0.01,
            seed: 0,
        }
    }
}

impl EncoderTrainConfig {
    pub fn tiny() -> Self {
        EncoderTrainConfig {
            model: EncoderConfig::tiny(),
            steps: 400,
            batch: 16,
            optimizer: AdamWConfig {
                lr: 3e-3,
                ..Default::default()
            },
            ..Default::default()
        }
    }
}

/// Trains φ on the observations of nominal successes; returns it frozen (version set).
pub fn train_encoder(
    data: &[Trajectory],
    cfg: &EncoderTrainConfig,
    progress: &mut dyn FnMut(&Progress<'_>),
) -> Result<(Encoder<f32>, TrainReport), VerifierError> {
    let t0 = Instant::now();
    if cfg.steps == 0 || cfg.batch == 0 {
        return Err(bad_config(
            "encoder training",
            "steps / batch",
            "must be positive",
        ));
    }
    let obs: Vec<&Observation> = nominal_successes(data)
        .flat_map(|t| t.observations.iter())
        .collect();
    if obs.is_empty() {
        return Err(VerifierError::Dataset(
            "no observations of nominal successes".into(),
        ));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut enc = Encoder::<f32>::new(cfg.model.clone())?;
    enc.init(&mut rng);
    let mut store = std::mem::take(&mut enc.store);
    let mut opt = AdamW::new(cfg.optimizer, &store);
    let mut acts = enc.acts();
    let mut inp = enc.new_input();
    let mut losses = Vec::with_capacity(cfg.steps);
    for step in 0..cfg.steps {
        store.zero_grad();
        let mut loss = 0.0;
        for _ in 0..cfg.batch {
            let o = obs[rng.gen_range(0..obs.len())];
            enc.fill_input(o, &mut inp, Some((&mut rng, cfg.noise_std)));
            let (p, mut g) = store.split();
            enc.forward(&p, &mut acts, &inp);
            loss += enc.backward(&p, &mut g, &mut acts, &inp);
        }
        scale_grads(&mut store, 1.0 / cfg.batch as f64);
        opt.step(&mut store);
        let loss = loss / cfg.batch as f64;
        if !loss.is_finite() {
            return Err(VerifierError::NonFinite("encoder training loss"));
        }
        losses.push(loss);
        progress(&Progress {
            stage: "encoder",
            step: step + 1,
            total: cfg.steps,
            loss,
        });
    }
    enc.store = store;
    let version = enc.freeze();
    Ok((
        enc.clone(),
        TrainReport {
            stages: vec![("encoder".into(), cfg.steps)],
            losses,
            n_params: enc.store.n_params(),
            wall_s: t0.elapsed().as_secs_f64(),
            version,
        },
    ))
}

// ---------------------------------------------------------------------------------------------
// world model

/// Which trajectories Ψ trains on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WorldModelData {
    /// Nominal successes only (Ψ predicts nominal consequences).
    NominalSuccesses,
    /// Every trajectory.
    All,
}

/// Training of Ψ: teacher forcing, then self-rollout (context = Ψ's own detached predictions).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WorldModelTrainConfig {
    pub model: WorldModelConfig,
    pub teacher_forcing_steps: usize,
    pub self_rollout_steps: usize,
    /// Windows of k steps per optimiser step.
    pub batch: usize,
    pub optimizer: AdamWConfig,
    /// The action-shuffled control: each window's action sequence comes from another random
    /// training window (ŝ recomputed from it), keeping action marginals, breaking the pairing.
    pub shuffle_actions: bool,
    pub data: WorldModelData,
    pub seed: u64,
}

impl Default for WorldModelTrainConfig {
    fn default() -> Self {
        WorldModelTrainConfig {
            model: WorldModelConfig::default(),
            teacher_forcing_steps: 3000,
            self_rollout_steps: 1000,
            batch: 32,
            optimizer: AdamWConfig {
                lr: 1e-3,
                ..Default::default()
            },
            shuffle_actions: false,
            data: WorldModelData::NominalSuccesses,
            seed: 0,
        }
    }
}

impl WorldModelTrainConfig {
    pub fn tiny() -> Self {
        WorldModelTrainConfig {
            model: WorldModelConfig::tiny(),
            teacher_forcing_steps: 500,
            self_rollout_steps: 150,
            batch: 16,
            optimizer: AdamWConfig {
                lr: 2e-3,
                ..Default::default()
            },
            ..Default::default()
        }
    }
}

/// Encoded features of every observation of every trajectory. `[traj][t]` → (Z)
pub fn encode_all(enc: &Encoder<f32>, data: &[Trajectory]) -> Vec<Vec<Vec<f32>>> {
    encode_refs(enc, data.iter())
}

fn encode_refs<'a>(
    enc: &Encoder<f32>,
    data: impl Iterator<Item = &'a Trajectory>,
) -> Vec<Vec<Vec<f32>>> {
    let mut runner = crate::EncoderRunner::new(enc);
    data.map(|t| {
        t.observations
            .iter()
            .map(|o| {
                let mut z = Vec::new();
                runner.encode(enc, o, &mut z);
                z
            })
            .collect()
    })
    .collect()
}

struct WindowSource<'a> {
    trajs: Vec<&'a Trajectory>,
    zs: Vec<Vec<Vec<f32>>>,
    /// (trajectory, first step)
    windows: Vec<(usize, usize)>,
}

impl<'a> WindowSource<'a> {
    fn new(enc: &Encoder<f32>, trajs: Vec<&'a Trajectory>, k: usize) -> Self {
        let zs = encode_refs(enc, trajs.iter().copied());
        let mut windows = Vec::new();
        for (i, t) in trajs.iter().enumerate() {
            let len = t.observations.len().min(t.actions.len() + 1);
            for s in 0..len.saturating_sub(k) {
                windows.push((i, s));
            }
        }
        WindowSource { trajs, zs, windows }
    }

    /// Appends window `(ti, s)` to `b`, with the actions of window `(ai, as_)`.
    fn push(
        &self,
        cfg: &WorldModelConfig,
        b: &mut WmBatch<f32>,
        (ti, s): (usize, usize),
        (ai, as_): (usize, usize),
    ) {
        let (k, m, pd) = (cfg.k, cfg.action_dim, cfg.proprio_dim);
        let (mut p0, mut pi) = (Vec::new(), Vec::new());
        let mut sp = self.trajs[ti].observations[s].proprio.clone();
        proprio_features(&sp, pd, &mut p0);
        for i in 0..k {
            b.z_ctx.extend_from_slice(&self.zs[ti][s + i]);
            b.target.extend_from_slice(&self.zs[ti][s + i + 1]);
            let a = &self.trajs[ai].actions[as_ + i];
            for c in 0..m {
                b.actions.push(a.get(c).copied().unwrap_or(0.0));
            }
            proprio_features(&sp, pd, &mut pi);
            b.s_hat.extend(pi.iter().zip(&p0).map(|(x, y)| x - y));
            sp = nominal_step(&sp, a);
        }
        b.n_seq += 1;
    }
}

/// Trains Ψ on frozen-encoder targets; returns it frozen.
pub fn train_world_model(
    data: &[Trajectory],
    encoder: &Encoder<f32>,
    cfg: &WorldModelTrainConfig,
    progress: &mut dyn FnMut(&Progress<'_>),
) -> Result<(WorldModel<f32>, TrainReport), VerifierError> {
    let t0 = Instant::now();
    let mc = &cfg.model;
    if mc.z_dim != encoder.cfg.z_dim {
        return Err(VerifierError::Shape {
            what: "world-model z_dim vs encoder",
            expected: encoder.cfg.z_dim,
            got: mc.z_dim,
        });
    }
    if cfg.batch == 0 || cfg.teacher_forcing_steps + cfg.self_rollout_steps == 0 {
        return Err(bad_config(
            "world-model training",
            "batch / steps",
            "must be positive",
        ));
    }
    let trajs: Vec<&Trajectory> = match cfg.data {
        WorldModelData::NominalSuccesses => nominal_successes(data).collect(),
        WorldModelData::All => data.iter().collect(),
    };
    let src = WindowSource::new(encoder, trajs, mc.k);
    if src.windows.is_empty() {
        return Err(VerifierError::Dataset(format!(
            "no trajectory has more than k = {} steps",
            mc.k
        )));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut wm = WorldModel::<f32>::new(mc.clone())?;
    wm.init(&mut rng);
    let mut store = std::mem::take(&mut wm.store);
    let mut opt = AdamW::new(cfg.optimizer, &store);
    let mut acts = wm.acts(cfg.batch);
    let mut sc = wm.rollout_scratch();
    let mut batch = WmBatch::<f32>::default();
    let mut preds = Vec::new();
    let mut losses = Vec::new();
    let stages = [
        ("teacher_forcing", cfg.teacher_forcing_steps),
        ("self_rollout", cfg.self_rollout_steps),
    ];
    let (zd, m, pd, k) = (mc.z_dim, mc.action_dim, mc.proprio_dim, mc.k);
    for (stage, steps) in stages {
        for step in 0..steps {
            batch = WmBatch {
                n_seq: 0,
                z_ctx: std::mem::take(&mut batch.z_ctx),
                actions: std::mem::take(&mut batch.actions),
                s_hat: std::mem::take(&mut batch.s_hat),
                target: std::mem::take(&mut batch.target),
            };
            batch.z_ctx.clear();
            batch.actions.clear();
            batch.s_hat.clear();
            batch.target.clear();
            for _ in 0..cfg.batch {
                let w = src.windows[rng.gen_range(0..src.windows.len())];
                let a = if cfg.shuffle_actions {
                    src.windows[rng.gen_range(0..src.windows.len())]
                } else {
                    w
                };
                src.push(mc, &mut batch, w, a);
            }
            if stage == "self_rollout" {
                let p = store.params();
                for b in 0..batch.n_seq {
                    let z0 = batch.z_ctx[b * k * zd..(b * k + 1) * zd].to_vec();
                    wm.rollout(
                        &p,
                        &mut sc,
                        &z0,
                        &batch.actions[b * k * m..(b + 1) * k * m],
                        &batch.s_hat[b * k * pd..(b + 1) * k * pd],
                        k,
                        &mut preds,
                    )?;
                    for i in 1..k {
                        let dst = (b * k + i) * zd;
                        batch.z_ctx[dst..dst + zd].copy_from_slice(&preds[(i - 1) * zd..i * zd]);
                    }
                }
            }
            store.zero_grad();
            let (p, mut g) = store.split();
            let loss = wm.forward(&p, &mut acts, &batch)?;
            wm.backward(&p, &mut g, &mut acts, &batch);
            opt.step(&mut store);
            if !loss.is_finite() {
                return Err(VerifierError::NonFinite("world-model training loss"));
            }
            losses.push(loss);
            progress(&Progress {
                stage,
                step: step + 1,
                total: steps,
                loss,
            });
        }
    }
    wm.store = store;
    let version = wm.freeze();
    let n_params = wm.n_params();
    Ok((
        wm,
        TrainReport {
            stages: stages.iter().map(|(s, n)| (s.to_string(), *n)).collect(),
            losses,
            n_params,
            wall_s: t0.elapsed().as_secs_f64(),
            version,
        },
    ))
}

/// Held-out rollout quality of Ψ against the copy-last-feature predictor ẑ_{t'+i} = z_{t'}.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RolloutEval {
    pub n_windows: usize,
    /// Mean squared feature error over all spans 1..=k.
    pub model_mse: f64,
    pub copy_last_mse: f64,
    /// Mean cosine distance over all spans.
    pub model_cosine: f64,
    pub copy_last_cosine: f64,
}

/// Evaluates k-step autoregressive rollouts (true actions) on every window of `data`.
pub fn evaluate_world_model(
    encoder: &Encoder<f32>,
    wm: &WorldModel<f32>,
    data: &[Trajectory],
) -> Result<RolloutEval, VerifierError> {
    let mc = &wm.cfg;
    let src = WindowSource::new(encoder, data.iter().collect(), mc.k);
    let (zd, m, pd, k) = (mc.z_dim, mc.action_dim, mc.proprio_dim, mc.k);
    let mut sc = wm.rollout_scratch();
    let p = wm.store.params();
    let mut preds = Vec::new();
    let (mut mse, mut cmse, mut cos, mut ccos, mut n) = (0.0, 0.0, 0.0, 0.0, 0usize);
    for &w in &src.windows {
        let mut b = WmBatch::default();
        src.push(mc, &mut b, w, w);
        wm.rollout(
            &p,
            &mut sc,
            &b.z_ctx[..zd],
            &b.actions[..k * m],
            &b.s_hat[..k * pd],
            k,
            &mut preds,
        )?;
        for i in 0..k {
            let tgt = &b.target[i * zd..(i + 1) * zd];
            let pr = &preds[i * zd..(i + 1) * zd];
            let z0 = &b.z_ctx[..zd];
            mse += pr
                .iter()
                .zip(tgt)
                .map(|(a, b)| ((a - b) as f64).powi(2))
                .sum::<f64>()
                / zd as f64;
            cmse += z0
                .iter()
                .zip(tgt)
                .map(|(a, b)| ((a - b) as f64).powi(2))
                .sum::<f64>()
                / zd as f64;
            cos += Distance::Cosine.eval(pr, tgt)?;
            ccos += Distance::Cosine.eval(z0, tgt)?;
            n += 1;
        }
    }
    let nf = n.max(1) as f64;
    Ok(RolloutEval {
        n_windows: src.windows.len(),
        model_mse: mse / nf,
        copy_last_mse: cmse / nf,
        model_cosine: cos / nf,
        copy_last_cosine: ccos / nf,
    })
}

// ---------------------------------------------------------------------------------------------
// span statistics

/// Fits (μ_d^(ℓ), σ̃_d^(ℓ)) from shadow replays of held-out successes through the monitor
/// pipeline of `models` (its own span statistics and risk head are ignored).
pub fn fit_span_stats(
    models: &MonitorModels,
    heldout_successes: &[Trajectory],
) -> Result<SpanStats, VerifierError> {
    let mut m = models.clone();
    m.span_stats = None;
    m.risk_head = None;
    let mut mon = CheckVlaMonitor::new(std::sync::Arc::new(m), Trigger::Shadow)?;
    let mut samples = Vec::new();
    for t in heldout_successes.iter().filter(|t| t.success) {
        for s in mon.replay(t, None)? {
            if let (Some(span), Some(d)) = (s.span, s.d) {
                samples.push(DiscrepancySample { span, d });
            }
        }
    }
    let v = &models.verifier;
    Ok(SpanStats::fit(
        &samples,
        models.span_bound(),
        v.epsilon,
        v.span_min_samples,
        v.distance,
    )?)
}

// ---------------------------------------------------------------------------------------------
// risk head

/// One trajectory as the risk head trains on it: its tuples, memory summaries and label.
#[derive(Debug, Clone, PartialEq)]
pub struct RiskEpisode {
    /// x_τ for every step.
    pub tuples: Vec<MonitorTuple>,
    /// m(ρ_τ) for every step (each `memory_dim` long), or empty when R ignores memory.
    pub memory: Vec<Vec<f32>>,
    pub label: SupervisionLabel,
}

/// Replays every trajectory through the fixed monitor pipeline (with span statistics) to get
/// its tuples, and labels it with `rule`. `memory[i][t]` is m(ρ_t) of trajectory i, if R reads it.
pub fn risk_episodes(
    models: &MonitorModels,
    data: &[Trajectory],
    memory: Option<&[Vec<Vec<f32>>]>,
    rule: &OnsetRule,
) -> Result<Vec<RiskEpisode>, VerifierError> {
    if models.span_stats.is_none() {
        return Err(VerifierError::Monitor(
            "risk-head data needs fitted span statistics".into(),
        ));
    }
    let mut m = models.clone();
    m.risk_head = None;
    let mut mon = CheckVlaMonitor::new(std::sync::Arc::new(m), Trigger::Shadow)?;
    data.iter()
        .enumerate()
        .map(|(i, t)| {
            let mem = memory.and_then(|m| m.get(i));
            let steps = mon.replay(t, None)?;
            Ok(RiskEpisode {
                tuples: steps.iter().map(|s| s.tuple).collect(),
                memory: mem.cloned().unwrap_or_default(),
                label: rule.label(t),
            })
        })
        .collect()
}

/// Training of R (supplementary "Verifier Training"): per sampled episode, binary
/// cross-entropy on the softmax-pooled risk over the positive window [τ_on, τ_on + Δ]
/// (pooled in logit space: ℓ̄ = Σ_τ π_τ ℓ_τ, π = softmax(ℓ), r̄ = σ(ℓ̄)), plus BCE toward 0 on
/// randomly drawn pre-onset steps (every supervised step of a negative episode is eligible);
/// steps at or after the failure tick are never drawn (masked). Episodes are drawn from the
/// nominal : natural : perturbed pools in the ratio `mix`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RiskTrainConfig {
    pub model: RiskHeadConfig,
    pub steps: usize,
    /// Episodes per step.
    pub batch: usize,
    pub optimizer: AdamWConfig,
    /// Negative steps drawn per episode.
    pub negatives_per_episode: usize,
    /// Weight of the negative term.
    pub negative_weight: f64,
    /// Sampling weights of the nominal, natural-failure and perturbed pools (paper: 2 : 1 : 1).
    pub mix: [f64; 3],
    pub onset: OnsetRule,
    pub seed: u64,
}

impl Default for RiskTrainConfig {
    fn default() -> Self {
        RiskTrainConfig {
            model: RiskHeadConfig::default(),
            steps: 3000,
            batch: 16,
            optimizer: AdamWConfig {
                lr: 1e-3,
                ..Default::default()
            },
            negatives_per_episode: 12,
            negative_weight: 1.0,
            mix: [2.0, 1.0, 1.0],
            onset: OnsetRule::default(),
            seed: 0,
        }
    }
}

impl RiskTrainConfig {
    pub fn tiny() -> Self {
        RiskTrainConfig {
            model: RiskHeadConfig::tiny(),
            steps: 250,
            batch: 8,
            optimizer: AdamWConfig {
                lr: 3e-3,
                ..Default::default()
            },
            negatives_per_episode: 8,
            ..Default::default()
        }
    }
}

/// Loss of one episode from the logits of its selected windows: the first `n_pos` logits are
/// the positive window (pooled), the rest negatives. Returns (loss, dloss/dlogit).
pub fn risk_episode_loss<T: Scalar>(
    logits: &[T],
    n_pos: usize,
    negative_weight: f64,
    dlogits: &mut Vec<T>,
) -> f64 {
    let l: Vec<f64> = logits.iter().map(|x| x.to_f64()).collect();
    let mut d = vec![0.0; l.len()];
    let mut loss = 0.0;
    let softplus = |x: f64| x.max(0.0) + (-x.abs()).exp().ln_1p();
    let sig = |x: f64| 1.0 / (1.0 + (-x).exp());
    if n_pos > 0 {
        let lw = &l[..n_pos];
        let mx = lw.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let e: Vec<f64> = lw.iter().map(|x| (x - mx).exp()).collect();
        let s: f64 = e.iter().sum();
        let pi: Vec<f64> = e.iter().map(|x| x / s).collect();
        let pooled: f64 = pi.iter().zip(lw).map(|(p, x)| p * x).sum();
        loss += softplus(-pooled);
        let dp = sig(pooled) - 1.0;
        for i in 0..n_pos {
            d[i] = dp * pi[i] * (1.0 + lw[i] - pooled);
        }
    }
    let n_neg = l.len() - n_pos;
    if n_neg > 0 {
        let w = negative_weight / n_neg as f64;
        for i in n_pos..l.len() {
            loss += w * softplus(l[i]);
            d[i] = w * sig(l[i]);
        }
    }
    dlogits.clear();
    dlogits.extend(d.into_iter().map(T::from_f64));
    loss
}

fn pool_index(c: EpisodeClass) -> usize {
    match c {
        EpisodeClass::Nominal => 0,
        EpisodeClass::NaturalFailure => 1,
        EpisodeClass::Perturbed => 2,
    }
}

/// Trains R on labelled episodes; returns it frozen.
pub fn train_risk_head(
    episodes: &[RiskEpisode],
    cfg: &RiskTrainConfig,
    progress: &mut dyn FnMut(&Progress<'_>),
) -> Result<(RiskHead<f32>, TrainReport), VerifierError> {
    let t0 = Instant::now();
    let mc = &cfg.model;
    if cfg.steps == 0 || cfg.batch == 0 {
        return Err(bad_config(
            "risk-head training",
            "steps / batch",
            "must be positive",
        ));
    }
    if cfg.mix.iter().any(|w| !(*w >= 0.0 && w.is_finite())) {
        return Err(bad_config(
            "risk-head training",
            "mix",
            "weights must be finite and ≥ 0",
        ));
    }
    let mut pools: [Vec<usize>; 3] = Default::default();
    for (i, e) in episodes.iter().enumerate() {
        if e.tuples.is_empty() {
            continue;
        }
        if mc.memory_dim > 0
            && (e.memory.len() < e.tuples.len()
                || e.memory.iter().any(|m| m.len() != mc.memory_dim))
        {
            return Err(VerifierError::Shape {
                what: "risk episode memory summaries",
                expected: mc.memory_dim,
                got: e.memory.first().map_or(0, |m| m.len()),
            });
        }
        pools[pool_index(e.label.class)].push(i);
    }
    let weights: Vec<f64> = (0..3)
        .map(|i| if pools[i].is_empty() { 0.0 } else { cfg.mix[i] })
        .collect();
    let wsum: f64 = weights.iter().sum();
    if wsum <= 0.0 {
        return Err(VerifierError::Dataset(
            "no usable risk episodes in pools with positive weight".into(),
        ));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut head = RiskHead::<f32>::new(mc.clone())?;
    head.init(&mut rng);
    let mut store = std::mem::take(&mut head.store);
    let mut opt = AdamW::new(cfg.optimizer, &store);
    let max_seq = cfg.onset.window_ticks as usize + 1 + cfg.negatives_per_episode;
    let mut acts = head.acts(max_seq);
    let mut batch = RiskBatch::<f32>::default();
    let mut dl = Vec::new();
    let mut losses = Vec::with_capacity(cfg.steps);
    let no_mem: Vec<f32> = Vec::new();
    for step in 0..cfg.steps {
        store.zero_grad();
        let mut loss = 0.0;
        for _ in 0..cfg.batch {
            let mut u = rng.gen::<f64>() * wsum;
            let mut pool = 0;
            while pool < 2 && (u >= weights[pool] || weights[pool] == 0.0) {
                u -= weights[pool];
                pool += 1;
            }
            if pools[pool].is_empty() {
                // float rounding at the end of the cumulative weights
                pool = (0..3).rev().find(|&i| weights[i] > 0.0).unwrap_or(0);
            }
            let ep = &episodes[pools[pool][rng.gen_range(0..pools[pool].len())]];
            let t_len = ep.tuples.len();
            batch.clear();
            let mem = |t: usize| -> &[f32] {
                if mc.memory_dim > 0 {
                    &ep.memory[t]
                } else {
                    &no_mem
                }
            };
            let mut n_pos = 0;
            if let Some(win) = ep.label.positive_window(&cfg.onset) {
                for t in win.start..win.end.min(t_len) {
                    batch.push_window(&ep.tuples, t, mc.window, mem(t));
                    n_pos += 1;
                }
            }
            let neg = ep.label.negative_steps();
            let neg_end = neg.end.min(t_len);
            if neg_end > neg.start {
                for _ in 0..cfg.negatives_per_episode {
                    let t = rng.gen_range(neg.start..neg_end);
                    batch.push_window(&ep.tuples, t, mc.window, mem(t));
                }
            }
            if batch.n_seq == 0 {
                continue;
            }
            let (p, mut g) = store.split();
            let logits = head.forward(&p, &mut acts, &batch)?;
            loss += risk_episode_loss(logits, n_pos, cfg.negative_weight, &mut dl);
            head.backward(&p, &mut g, &mut acts, &batch, &dl);
        }
        scale_grads(&mut store, 1.0 / cfg.batch as f64);
        opt.step(&mut store);
        let loss = loss / cfg.batch as f64;
        if !loss.is_finite() {
            return Err(VerifierError::NonFinite("risk-head training loss"));
        }
        losses.push(loss);
        progress(&Progress {
            stage: "risk_head",
            step: step + 1,
            total: cfg.steps,
            loss,
        });
    }
    head.store = store;
    let version = head.freeze();
    let n_params = head.n_params();
    Ok((
        head,
        TrainReport {
            stages: vec![("risk_head".into(), cfg.steps)],
            losses,
            n_params,
            wall_s: t0.elapsed().as_secs_f64(),
            version,
        },
    ))
}

/// Area under the ROC curve of scores of positives vs negatives (ties count ½).
pub fn auroc(positives: &[f64], negatives: &[f64]) -> f64 {
    if positives.is_empty() || negatives.is_empty() {
        return f64::NAN;
    }
    let mut s = 0.0;
    for &p in positives {
        for &n in negatives {
            s += if p > n {
                1.0
            } else if p == n {
                0.5
            } else {
                0.0
            };
        }
    }
    s / (positives.len() * negatives.len()) as f64
}

/// Action layout width the trainers assume by default (re-exported for the CLI).
pub const ACTION_DIM: usize = action::DIM;
