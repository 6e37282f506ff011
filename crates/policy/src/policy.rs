//! `CheckVlaPolicy`: the trained network behind the loop's `ChunkPolicy` seam. One call encodes
//! the observation, reads the keyframe bank once, computes the prefix K/V once, and integrates
//! the experts' field with the lead's guided sampler; optional Q extra samples give the
//! policy-side detector scores. It does not decide when to call or what W is (the loop does).

use std::sync::Arc;

use checkvla_control::{BoxError, Chunk, ChunkPolicy, RequestKind, RewriteRule, SampleRequest};
use checkvla_memory::KeyframeBank;
use checkvla_nn::{ParamStore, Params};
use checkvla_obs::Observation;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::checkpoint::PolicyCheckpoint;
use crate::detectors::{flow_path_variance, mc_action_entropy, sampling_disagreement};
use crate::encode::{chunk_anchor, encode_observation};
use crate::model::{BankTokens, ExpertActs, ModelActs, PolicyModel, PrefixActs};
use crate::normalize::ActionNormalizer;
use crate::sampler::{
    integrate, integrate_batch, BatchVelocityField, FlowPath, Guidance, GuidanceMode,
    SamplerConfig, VelocityField,
};
use crate::PolicyError;

/// Inference-time settings (not part of the checkpoint).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyRuntimeConfig {
    /// Q extra samples per commit for the detector scores (0 or 1 disables them).
    pub detector_samples: usize,
    /// RTC guidance-weight clip β.
    pub rtc_beta_clip: f32,
    /// Variance floor of the MC action entropy.
    pub entropy_var_floor: f32,
    /// Largest bank read (tokens) the caches are sized for; bigger banks are refused.
    pub max_bank_tokens: usize,
    /// K: chunks drawn per call (each from its own noise, all under the same guidance); the
    /// one executed is their medoid, the candidate whose running sums over the chunk lie
    /// nearest (summed squared distance, normalised units) to all the others'. 1: a single
    /// draw, as in the paper.
    pub consensus_samples: usize,
    /// Scale of the main draws' initial noise (1: the flow model's own distribution; below 1
    /// pulls the draws toward the flow's mean path). The detectors' extra draws always use 1.
    pub noise_scale: f32,
    /// Width (odd, in ticks) of a centred moving average over the executed chunk's mobility
    /// commands ([`smooth_mobility`]); 1: none, as in the paper. It acts after guidance and
    /// the medoid, on the rows from the executing prefix on, so the hard prefix stays bit
    /// for bit; the detectors' extra draws are not smoothed.
    pub mobility_smoothing_ticks: usize,
    /// Mix guidance velocities on the running sums of the rate channels (where the commands
    /// take the robot by each position) instead of on each position's command
    /// ([`crate::sampler::Guidance::summed_channels`]); false: the paper's mix as it is.
    /// Channels the flow model already sees as sums (`cumulative_channels`) and the gripper's
    /// opening target are mixed as they are either way.
    pub guidance_on_positions: bool,
    /// Classifier-free guidance on the scene, w: every velocity the sampler reads is
    /// v_u + w (v_c − v_u), v_c under the observation and v_u under the same observation
    /// without its scene (`ObsInputs::drop_scene`, an empty bank), so w > 1 strengthens what
    /// the scene changes in a chunk: where the handle or the object stands. Needs a checkpoint
    /// trained with `PolicyConfig::scene_dropout` > 0 (others are refused) and costs a second
    /// prefix and a second expert pass per Euler step. 1 (the default): off, the policy's own
    /// field, bit for bit.
    pub scene_guidance: f32,
}

impl Default for PolicyRuntimeConfig {
    fn default() -> Self {
        Self {
            detector_samples: 8,
            rtc_beta_clip: 5.0,
            entropy_var_floor: 1e-6,
            max_bank_tokens: 256,
            consensus_samples: 1,
            noise_scale: 1.0,
            mobility_smoothing_ticks: 1,
            guidance_on_positions: false,
            scene_guidance: 1.0,
        }
    }
}

impl PolicyRuntimeConfig {
    fn scene_guided(&self) -> bool {
        self.scene_guidance != 1.0
    }

    /// Scene guidance is a finite scale of at least 0, and other than 1 only on a policy
    /// trained with scene dropout.
    fn check_scene_guidance(&self, cfg: &crate::config::PolicyConfig) -> Result<(), PolicyError> {
        let w = self.scene_guidance;
        if !w.is_finite() || w < 0.0 {
            return Err(PolicyError::InvalidConfig {
                field: "scene_guidance",
                why: "must be a finite scale of at least 0 (1: off)",
            });
        }
        if self.scene_guided() && cfg.scene_dropout <= 0.0 {
            return Err(PolicyError::InvalidConfig {
                field: "scene_guidance",
                why: "needs a policy trained with [policy.model] scene_dropout > 0, which this checkpoint was not (it never saw a scene-free input): use 1 or retrain",
            });
        }
        Ok(())
    }
}

/// A centred moving average of width `width` (odd; 1 or 0 leaves the chunk as it is) over the
/// mobility channels of an `(H, M)` chunk in environment units, for rows `from..H`. Each
/// smoothed row averages the original rows within `width / 2` of it that exist (the
/// executing prefix included, so the first free row joins it smoothly; the window is cut at
/// the chunk's end). The other channels and the rows before `from` are untouched.
///
/// Why: with `cumulative_channels` the flow model draws the base's running sums, and each
/// executed command is the difference of two sampled sums. The sums' small errors, largest
/// where one 5-tick action patch meets the next, come out as tick-to-tick command jumps
/// several times the expert's. Smoothing them was measured not to raise success (README
/// "Policy sampling").
pub fn smooth_mobility(chunk: &mut [f32], h: usize, m: usize, width: usize, from: usize) {
    let r = width / 2;
    if r == 0 || m < checkvla_obs::action::MOBILITY.end {
        return;
    }
    let original = chunk.to_vec();
    for row in from.min(h)..h {
        let (lo, hi) = (row.saturating_sub(r), (row + r).min(h - 1));
        for c in checkvla_obs::action::MOBILITY {
            let sum: f32 = (lo..=hi).map(|j| original[j * m + c]).sum();
            chunk[row * m + c] = sum / (hi - lo + 1) as f32;
        }
    }
}

/// Policy-side detector scores of one commit (normalised action units).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicyScores {
    pub tick: u64,
    pub call_index: u64,
    pub mc_action_entropy: f32,
    pub sampling_disagreement: f32,
    pub flow_path_variance: f32,
}

/// Index of the medoid of `(H, M)` chunks: the one whose running sums over the chunk have the
/// smallest summed squared distance to every other's (ties: the earliest). Non-finite
/// candidates sort last.
pub fn medoid(chunks: &[Vec<f32>], h: usize, m: usize) -> usize {
    let sums: Vec<Vec<f64>> = chunks
        .iter()
        .map(|c| {
            let mut acc = vec![0.0f64; m];
            let mut out = Vec::with_capacity(h * m);
            for row in c.chunks_exact(m).take(h) {
                for (a, &x) in acc.iter_mut().zip(row) {
                    *a += x as f64;
                }
                out.extend_from_slice(&acc);
            }
            out
        })
        .collect();
    let finite: Vec<bool> = sums
        .iter()
        .map(|s| s.iter().all(|x| x.is_finite()))
        .collect();
    let cost = |i: usize| -> f64 {
        if !finite[i] {
            return f64::INFINITY;
        }
        sums.iter()
            .zip(&finite)
            .filter(|(_, &f)| f)
            .map(|(o, _)| {
                sums[i]
                    .iter()
                    .zip(o)
                    .map(|(a, b)| (a - b) * (a - b))
                    .sum::<f64>()
            })
            .sum()
    };
    (0..chunks.len())
        .map(|i| (i, cost(i)))
        .fold(
            (0, f64::INFINITY),
            |best, (i, c)| if c < best.1 { (i, c) } else { best },
        )
        .0
}

/// The velocity field of the experts under a fixed, already computed prefix.
struct ExpertField<'a> {
    model: &'a PolicyModel,
    p: &'a Params<'a, f32>,
    prefix: &'a PrefixActs<f32>,
    expert: &'a mut ExpertActs<f32>,
    proprio: &'a [f32],
    /// scene guidance: the scene-free branch the field extrapolates away from
    uncond: Option<Unconditional<'a>>,
}

/// The scene-free branch of a scene-guided field (`PolicyRuntimeConfig::scene_guidance`).
struct Unconditional<'a> {
    prefix: &'a PrefixActs<f32>,
    expert: &'a mut ExpertActs<f32>,
    proprio: &'a [f32],
    w: f32,
    scratch: Vec<Vec<f32>>,
}

impl<'a> Unconditional<'a> {
    fn new(
        prefix: &'a PrefixActs<f32>,
        expert: &'a mut ExpertActs<f32>,
        proprio: &'a [f32],
        w: f32,
    ) -> Self {
        Self {
            prefix,
            expert,
            proprio,
            w,
            scratch: Vec::new(),
        }
    }

    /// The branch when all its parts are there (scene guidance on), else none.
    fn of(
        expert: Option<&'a mut ExpertActs<f32>>,
        prefix: Option<&'a PrefixActs<f32>>,
        proprio: Option<&'a [f32]>,
        w: f32,
    ) -> Option<Self> {
        match (expert, prefix, proprio) {
            (Some(e), Some(p), Some(q)) => Some(Self::new(p, e, q, w)),
            _ => None,
        }
    }

    /// vs ← v_u + w (vs − v_u), v_u the scene-free velocities of the same states.
    fn guide(
        &mut self,
        model: &PolicyModel,
        p: &Params<'_, f32>,
        ys: &[&[f32]],
        u: f32,
        vs: &mut [&mut [f32]],
    ) {
        self.scratch.resize_with(ys.len(), Vec::new);
        for (sc, v) in self.scratch.iter_mut().zip(vs.iter()) {
            sc.resize(v.len(), 0.0);
        }
        let mut outs: Vec<&mut [f32]> = self.scratch.iter_mut().map(|s| &mut s[..]).collect();
        model.expert_forward_batch(p, self.prefix, self.expert, self.proprio, ys, u, &mut outs);
        let w = self.w;
        for (v, vu) in vs.iter_mut().zip(&self.scratch) {
            for (a, b) in v.iter_mut().zip(vu) {
                *a = b + w * (*a - b);
            }
        }
    }
}

impl<'a> ExpertField<'a> {
    fn new(
        model: &'a PolicyModel,
        p: &'a Params<'a, f32>,
        prefix: &'a PrefixActs<f32>,
        expert: &'a mut ExpertActs<f32>,
        proprio: &'a [f32],
    ) -> Self {
        Self {
            model,
            p,
            prefix,
            expert,
            proprio,
            uncond: None,
        }
    }

    fn with_uncond(mut self, uncond: Option<Unconditional<'a>>) -> Self {
        self.uncond = uncond;
        self
    }
}

impl VelocityField for ExpertField<'_> {
    fn velocity(&mut self, y: &[f32], u: f32, v: &mut [f32]) {
        self.model
            .expert_forward(self.p, self.prefix, self.expert, self.proprio, y, u, v);
        if let Some(un) = &mut self.uncond {
            un.guide(self.model, self.p, &[y], u, &mut [v]);
        }
    }
}

impl BatchVelocityField for ExpertField<'_> {
    fn velocities(&mut self, ys: &[&[f32]], u: f32, vs: &mut [&mut [f32]]) {
        self.model
            .expert_forward_batch(self.p, self.prefix, self.expert, self.proprio, ys, u, vs);
        if let Some(un) = &mut self.uncond {
            un.guide(self.model, self.p, ys, u, vs);
        }
    }
}

/// What to sample: the request's guidance in the environment's action units.
#[derive(Clone, Debug)]
pub struct ChunkRequest<'a> {
    pub reference: &'a [f32],
    pub reference_len: usize,
    pub prefix_len: usize,
    pub weights: &'a [f32],
    pub mode: GuidanceMode,
    pub flow_steps: usize,
}

impl ChunkRequest<'_> {
    /// Unguided sampling with `flow_steps` Euler steps.
    pub fn unguided(flow_steps: usize) -> ChunkRequest<'static> {
        ChunkRequest {
            reference: &[],
            reference_len: 0,
            prefix_len: 0,
            weights: &[],
            mode: GuidanceMode::VelocityMix,
            flow_steps,
        }
    }
}

/// One sampled chunk plus the detectors' extra samples.
#[derive(Clone, Debug, Default)]
pub struct SampledChunk {
    /// `(H, M)` in environment units, clamped to [−1, 1], hard prefix equal to the reference.
    pub actions: Vec<f32>,
    /// The extra samples `(H, M)` each, in normalised units (what the detectors score).
    pub extra_samples: Vec<Vec<f32>>,
    /// Their flow paths.
    pub extra_paths: Vec<FlowPath>,
}

/// The frozen parts of a policy (model structure, weights, normalisation), built once and
/// shared by every episode's [`CheckVlaPolicy`] (building the model re-registers every tensor).
#[derive(Clone, Debug)]
pub struct PolicyWeights {
    model: Arc<PolicyModel>,
    store: Arc<ParamStore<f32>>,
    normalizer: Arc<ActionNormalizer>,
    feature_mean: Arc<Vec<f32>>,
}

impl PolicyWeights {
    /// Whether these weights can run under `runtime`: scene guidance needs a checkpoint
    /// trained with scene dropout.
    pub fn check_runtime(&self, runtime: &PolicyRuntimeConfig) -> Result<(), PolicyError> {
        runtime.check_scene_guidance(&self.model.cfg)
    }

    pub fn new(ckpt: PolicyCheckpoint) -> Result<Self, PolicyError> {
        Ok(Self {
            model: Arc::new(ckpt.model()?),
            store: Arc::new(ckpt.store),
            normalizer: Arc::new(ckpt.normalizer),
            feature_mean: Arc::new(ckpt.feature_mean),
        })
    }
}

/// The trained flow-matching policy.
pub struct CheckVlaPolicy {
    model: Arc<PolicyModel>,
    store: Arc<ParamStore<f32>>,
    normalizer: Arc<ActionNormalizer>,
    feature_mean: Arc<Vec<f32>>,
    runtime: PolicyRuntimeConfig,
    acts: ModelActs<f32>,
    /// Expert caches of the consensus draws: two halves, each integrated as one batch, on two
    /// threads (empty when there is a single draw).
    halves: Vec<ExpertActs<f32>>,
    /// Scene guidance's scene-free branch: its prefix and single-draw caches, and its halves
    /// (`None` and empty when the guidance is off).
    uncond_acts: Option<ModelActs<f32>>,
    uncond_halves: Vec<ExpertActs<f32>>,
    last_scores: Option<PolicyScores>,
}

impl CheckVlaPolicy {
    pub fn new(ckpt: PolicyCheckpoint, runtime: PolicyRuntimeConfig) -> Result<Self, PolicyError> {
        let w = PolicyWeights::new(ckpt)?;
        w.check_runtime(&runtime)?;
        Ok(Self::from_weights(&w, runtime))
    }

    /// A policy (with its own caches) on shared weights.
    pub fn from_weights(w: &PolicyWeights, runtime: PolicyRuntimeConfig) -> Self {
        let mut acts = w.model.acts(runtime.max_bank_tokens);
        // the parameters are fixed from here on: the flow-time conditioning can be memoised
        acts.expert.time_memo = crate::model::TimeMemo::on();
        let k = runtime.consensus_samples.max(1);
        let make_halves = || -> Vec<ExpertActs<f32>> {
            if k == 1 {
                Vec::new()
            } else {
                [k.div_ceil(2), k / 2]
                    .into_iter()
                    .map(|b| {
                        let mut ea = w.model.expert_acts(w.model.max_prefix_tokens(), b);
                        ea.time_memo = crate::model::TimeMemo::on();
                        ea
                    })
                    .collect()
            }
        };
        let halves = make_halves();
        let (uncond_acts, uncond_halves) = if runtime.scene_guided() {
            let mut ua = w.model.acts(runtime.max_bank_tokens);
            ua.expert.time_memo = crate::model::TimeMemo::on();
            (Some(ua), make_halves())
        } else {
            (None, Vec::new())
        };
        Self {
            model: Arc::clone(&w.model),
            store: Arc::clone(&w.store),
            normalizer: Arc::clone(&w.normalizer),
            feature_mean: Arc::clone(&w.feature_mean),
            runtime,
            acts,
            halves,
            uncond_acts,
            uncond_halves,
            last_scores: None,
        }
    }

    pub fn config(&self) -> &crate::config::PolicyConfig {
        &self.model.cfg
    }

    pub fn normalizer(&self) -> &ActionNormalizer {
        &self.normalizer
    }

    /// Detector scores of the latest commit that computed them.
    pub fn last_scores(&self) -> Option<&PolicyScores> {
        self.last_scores.as_ref()
    }

    /// Pooled prefix features F_t − μ_F `(pooled_tokens, d_model)` of an observation.
    pub fn features_of(
        &mut self,
        obs: &Observation,
        out: &mut Vec<f32>,
    ) -> Result<(), PolicyError> {
        let inputs = encode_observation(&self.model.cfg, obs)?;
        let p = self.store.params();
        self.model
            .features_forward(&p, &mut self.acts.prefix, &inputs)?;
        self.acts
            .prefix
            .features(self.model.cfg.d_model, self.model.cfg.pooled_tokens, out);
        for (x, m) in out.iter_mut().zip(self.feature_mean.iter()) {
            *x -= *m;
        }
        Ok(())
    }

    /// Features F_t of every observation of a recorded episode, `(T, F)` (e.g. for the probe).
    pub fn trajectory_features(
        &mut self,
        traj: &checkvla_obs::Trajectory,
    ) -> Result<Vec<f32>, PolicyError> {
        let mut out = Vec::with_capacity(traj.observations.len() * self.model.cfg.feature_len());
        let mut f = Vec::new();
        for obs in &traj.observations {
            self.features_of(obs, &mut f)?;
            out.extend_from_slice(&f);
        }
        Ok(out)
    }

    /// A labelled probe sequence of a recorded episode under this (frozen) policy.
    pub fn probe_sequence(
        &mut self,
        traj: &checkvla_obs::Trajectory,
        delta_ticks: u64,
    ) -> Result<crate::probe::ProbeSequence, PolicyError> {
        Ok(crate::probe::ProbeSequence {
            features: self.trajectory_features(traj)?,
            labels: crate::probe::probe_labels(traj, delta_ticks),
        })
    }

    /// Samples one chunk `(H, M)` in environment units, clamped to [−1, 1], with rows
    /// `h < prefix_len` equal to the reference bit for bit. The noise of the
    /// `consensus_samples` main draws is drawn first from `rng` (the chunk returned is their
    /// [`medoid`] in normalised units), then `extra` further samples' (for the detectors), which are returned
    /// in normalised action units with their flow paths (in the flow model's space, see
    /// `ActionNormalizer::to_model`).
    pub fn sample(
        &mut self,
        obs: &Observation,
        bank: &BankTokens,
        req: &ChunkRequest<'_>,
        extra: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<SampledChunk, PolicyError> {
        let cfg = &self.model.cfg;
        let (h, m) = (cfg.horizon, cfg.action_dim);
        let inputs = encode_observation(cfg, obs)?;
        let anchor = chunk_anchor(cfg, obs);
        // a policy built by `from_weights` has not been checked yet
        self.runtime.check_scene_guidance(cfg)?;
        let p = self.store.params();
        self.model
            .prefix_forward(&p, &mut self.acts.prefix, &inputs, bank)?;
        // scene guidance: the same observation without its scene, and no bank
        let uncond_inputs = match &mut self.uncond_acts {
            Some(ua) => {
                let mut ui = inputs.clone();
                ui.drop_scene(cfg);
                self.model
                    .prefix_forward(&p, &mut ua.prefix, &ui, &BankTokens::empty())?;
                Some(ui)
            }
            None => None,
        };
        let w_scene = self.runtime.scene_guidance;
        let mut reference = req.reference.to_vec();
        if reference.iter().any(|x| !x.is_finite()) || req.weights.iter().any(|x| !x.is_finite()) {
            return Err(PolicyError::NonFinite {
                what: "reference or weights",
            });
        }
        self.normalizer.normalize(&mut reference);
        // the remaining reference's rows: running sums from the chunk's first position
        self.normalizer.to_model(&mut reference, anchor);
        // the rate channels the flow model does not already see as running sums (every channel
        // but the gripper's opening target)
        let summed: Vec<usize> = if self.runtime.guidance_on_positions {
            (0..m)
                .filter(|c| *c != checkvla_obs::action::GRIPPER)
                .filter(|c| !self.normalizer.cumulative.contains(c))
                .collect()
        } else {
            Vec::new()
        };
        let guidance = Guidance {
            reference: &reference,
            reference_len: req.reference_len,
            prefix_len: req.prefix_len,
            weights: req.weights,
            mode: req.mode,
            summed_channels: &summed,
        };
        let sampler = SamplerConfig {
            flow_steps: req.flow_steps,
        };
        let mut draw = || -> Vec<f32> { (0..h * m).map(|_| StandardNormal.sample(rng)).collect() };
        let k = self.runtime.consensus_samples.max(1);
        let tau = self.runtime.noise_scale;
        let main_noise: Vec<Vec<f32>> = (0..k)
            .map(|_| {
                let mut z = draw();
                if tau != 1.0 {
                    z.iter_mut().for_each(|x| *x *= tau);
                }
                z
            })
            .collect();
        let extra_noise: Vec<Vec<f32>> = (0..extra).map(|_| draw()).collect();
        let ModelActs { prefix, expert, .. } = &mut self.acts;
        let (model, prefix, proprio) = (&self.model, &*prefix, &inputs.proprio[..]);
        let (guidance, sampler) = (&guidance, &sampler);
        let (mut uncond_single, uncond_prefix) = match &mut self.uncond_acts {
            Some(ModelActs { prefix, expert, .. }) => (Some(expert), Some(&*prefix)),
            None => (None, None),
        };
        let uncond_proprio = uncond_inputs.as_ref().map(|i| &i.proprio[..]);
        let mut candidates = if k == 1 {
            let mut field = ExpertField::new(model, &p, prefix, expert, proprio).with_uncond(
                Unconditional::of(
                    uncond_single.as_deref_mut(),
                    uncond_prefix,
                    uncond_proprio,
                    w_scene,
                ),
            );
            vec![integrate(
                &mut field,
                &main_noise[0],
                h,
                m,
                guidance,
                sampler,
                None,
            )?]
        } else {
            // the consensus draws in two batches on two threads (each draw depends only on
            // its own noise, so the result is the same on any thread count)
            let run = |ea: &mut ExpertActs<f32>,
                       eu: Option<&mut ExpertActs<f32>>,
                       noises: &[Vec<f32>]| {
                let mut field = ExpertField::new(model, &p, prefix, ea, proprio).with_uncond(
                    Unconditional::of(eu, uncond_prefix, uncond_proprio, w_scene),
                );
                let noises: Vec<&[f32]> = noises.iter().map(|z| &z[..]).collect();
                integrate_batch(&mut field, &noises, h, m, guidance, sampler, None)
            };
            let (first, second) = main_noise.split_at(k.div_ceil(2));
            let [ea, eb] = &mut self.halves[..] else {
                unreachable!("two halves for several draws")
            };
            let (ua, ub) = match &mut self.uncond_halves[..] {
                [ua, ub] => (Some(ua), Some(ub)),
                _ => (None, None),
            };
            let (a, b) = rayon::join(|| run(ea, ua, first), || run(eb, ub, second));
            let mut candidates = a?;
            candidates.extend(b?);
            candidates
        };
        let mut field = ExpertField::new(model, &p, prefix, expert, proprio).with_uncond(
            Unconditional::of(uncond_single, uncond_prefix, uncond_proprio, w_scene),
        );
        let mut samples = Vec::with_capacity(extra);
        let mut paths = Vec::with_capacity(extra);
        for n in &extra_noise {
            let mut path = FlowPath::default();
            let mut s = integrate(&mut field, n, h, m, guidance, sampler, Some(&mut path))?;
            self.normalizer.from_model(&mut s, anchor);
            samples.push(s);
            paths.push(path);
        }
        // each candidate in environment units: clamped, the executing prefix restored
        let prefix = req.prefix_len.min(req.reference_len).min(h) * m;
        for y in candidates
            .iter_mut()
            .filter(|y| y.iter().all(|x| x.is_finite()))
        {
            self.normalizer.from_model(y, anchor);
            self.normalizer.denormalize(y);
            for a in y.iter_mut() {
                *a = a.clamp(-1.0, 1.0);
            }
            y[..prefix].copy_from_slice(&req.reference[..prefix]);
        }
        let mut y = if k == 1 {
            candidates.pop().expect("one candidate")
        } else {
            let normalised: Vec<Vec<f32>> = candidates
                .iter()
                .map(|c| {
                    let mut c = c.clone();
                    self.normalizer.normalize(&mut c);
                    c
                })
                .collect();
            let best = medoid(&normalised, h, m);
            candidates.swap_remove(best)
        };
        smooth_mobility(
            &mut y,
            h,
            m,
            self.runtime.mobility_smoothing_ticks,
            prefix / m.max(1),
        );
        if y.iter().any(|x| !x.is_finite()) {
            return Err(PolicyError::NonFiniteOutput);
        }
        Ok(SampledChunk {
            actions: y,
            extra_samples: samples,
            extra_paths: paths,
        })
    }

    fn commit_inner(
        &mut self,
        obs: &Observation,
        bank: &KeyframeBank,
        request: &SampleRequest,
        rng: &mut ChaCha8Rng,
    ) -> Result<Chunk, BoxError> {
        let cfg = &self.model.cfg;
        if request.horizon != cfg.horizon || request.action_dim != cfg.action_dim {
            return Err(Box::new(PolicyError::RequestShape {
                horizon: request.horizon,
                action_dim: request.action_dim,
                model_horizon: cfg.horizon,
                model_action_dim: cfg.action_dim,
            }));
        }
        let bank_tokens = BankTokens::from_bank(bank, cfg.d_model)?;
        let unconstrained = matches!(
            request.kind,
            RequestKind::Rewrite {
                rule: RewriteRule::Unconstrained
            }
        );
        let mode = match request.kind {
            RequestKind::Rewrite {
                rule: RewriteRule::RtcInpainting,
            } => GuidanceMode::RtcInpainting {
                beta_clip: self.runtime.rtc_beta_clip,
            },
            _ => GuidanceMode::VelocityMix,
        };
        let req = if unconstrained || request.reference_len == 0 {
            ChunkRequest::unguided(request.flow_steps)
        } else {
            ChunkRequest {
                reference: &request.reference,
                reference_len: request.reference_len,
                prefix_len: request.prefix_len,
                weights: &request.weights,
                mode,
                flow_steps: request.flow_steps,
            }
        };
        let q = self.runtime.detector_samples;
        let extra = if q >= 2 { q } else { 0 };
        let SampledChunk {
            actions: chunk,
            extra_samples: samples,
            extra_paths: paths,
        } = self.sample(obs, &bank_tokens, &req, extra, rng)?;
        if extra > 0 {
            self.last_scores = Some(PolicyScores {
                tick: request.tick,
                call_index: request.call_index,
                mc_action_entropy: mc_action_entropy(&samples, self.runtime.entropy_var_floor),
                sampling_disagreement: sampling_disagreement(&samples),
                flow_path_variance: flow_path_variance(&paths),
            });
        }
        Ok(Chunk::new(request.horizon, request.action_dim, chunk)?)
    }
}

impl ChunkPolicy<Observation> for CheckVlaPolicy {
    fn features(&mut self, obs: &Observation, out: &mut Vec<f32>) -> Result<(), BoxError> {
        Ok(self.features_of(obs, out)?)
    }

    fn token_dim(&self) -> usize {
        self.model.cfg.d_model
    }

    fn commit(
        &mut self,
        obs: &Observation,
        bank: &KeyframeBank,
        request: &SampleRequest,
        rng: &mut ChaCha8Rng,
    ) -> Result<Chunk, BoxError> {
        self.commit_inner(obs, bank, request, rng)
    }
}

#[cfg(test)]
mod tests {
    use super::medoid;

    #[test]
    fn the_medoid_is_the_draw_nearest_the_others_and_never_a_non_finite_one() {
        // (H, M) = (3, 1): running sums 0.1,0.2,0.3 | 0.2,0.4,0.6 | 0.9,1.8,2.7
        let a = vec![0.1, 0.1, 0.1];
        let b = vec![0.2, 0.2, 0.2];
        let c = vec![0.9, 0.9, 0.9];
        assert_eq!(medoid(&[a.clone(), b.clone(), c.clone()], 3, 1), 1);
        assert_eq!(medoid(&[c.clone(), a.clone(), b.clone()], 3, 1), 2);
        // the sums matter, not the per-tick values: a late pulse equals an early one per tick
        // but not in where it leaves the robot along the way
        let early = vec![1.0, 0.0, 0.0];
        let late = vec![0.0, 0.0, 1.0];
        let mid = vec![0.0, 1.0, 0.0];
        assert_eq!(medoid(&[early, late, mid], 3, 1), 2);
        let nan = vec![f32::NAN, 0.2, 0.2];
        assert_eq!(medoid(&[nan.clone(), b.clone(), a.clone()], 3, 1), 1);
        // ties: the earliest
        assert_eq!(medoid(&[a.clone(), a], 3, 1), 0);
        assert_eq!(medoid(&[nan, b], 3, 1), 1);
    }
}
