//! [`CheckVlaMonitor`]: the verifier as a `checkvla_control::Monitor<Observation>`. Per tick:
//! z_t = φ(o_t); retrieve ẑ_{t|t−ℓ} from the latest valid anchor; d_t; d̃_t by span; x_t into
//! the window; r_t = R(window, m(ρ_t)); the decision of the [`Trigger`]; then re-anchor (roll Ψ
//! out over the still-valid committed actions). Chunk switches commit actions to the
//! prediction store, which invalidates superseded predictions. Also offline replay of recorded
//! trajectories (shadow mode) for span statistics, risk-head data and calibration.

use std::collections::VecDeque;
use std::sync::Arc;

use checkvla_control::{BoxError, ChunkSwitch, Monitor, MonitorContext, MonitorOutput};
use checkvla_obs::{nominal_step, Observation, Proprio, Trajectory};
use serde::{Deserialize, Serialize};

use crate::conformal::{Calibration, ConstantThreshold};
use crate::discrepancy::{MonitorTuple, SpanStats, TupleBuilder, TupleWindow};
use crate::encoder::{Encoder, EncoderRunner};
use crate::error::VerifierError;
use crate::risk_head::{RiskHead, RiskHeadConfig, RiskRunner};
use crate::store::PredictionStore;
use crate::util::{f32_below, proprio_features};
use crate::world_model::{Conditioning, RolloutScratch, WorldModel, WorldModelConfig};
use crate::VerifierConfig;

/// The detector variants of the ablation table, all produced by the same code path.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MonitorVariant {
    /// Action-conditioned rolling verifier, windowed risk head, conformal threshold.
    #[default]
    Full,
    /// Ψ without action/ŝ tokens.
    ObservationOnly,
    /// Ψ trained on action sequences shuffled across training windows (ŝ recomputed from the
    /// shuffled actions): action-token marginals kept, pairing broken. Fed true actions at run time.
    ActionShuffled,
    /// One rollout per chunk, anchored at the chunk's first observation (spans up to H).
    NoReanchor,
    /// Risk from the current tuple only (w = 1).
    Instantaneous,
    /// The full monitor with `conformal::tune_constant_threshold` instead of the conformal δ_t.
    ConstantThreshold,
}

/// How the monitor anchors Ψ.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RolloutPolicy {
    /// Every observation re-anchors a k-step rollout.
    Rolling,
    /// One rollout per chunk switch, from the first observation after it, up to the end of
    /// the committed actions (chained k-step segments re-anchored on Ψ's own prediction).
    OncePerChunk,
}

impl MonitorVariant {
    /// Ψ's architecture for this variant.
    pub fn world_model_config(&self, base: &WorldModelConfig) -> WorldModelConfig {
        let mut c = base.clone();
        if *self == MonitorVariant::ObservationOnly {
            c.conditioning = Conditioning::ObservationOnly;
        }
        c
    }

    /// Whether Ψ trains on shuffled action pairings.
    pub fn shuffle_actions(&self) -> bool {
        *self == MonitorVariant::ActionShuffled
    }

    /// R's architecture for this variant.
    pub fn risk_head_config(&self, base: &RiskHeadConfig) -> RiskHeadConfig {
        let mut c = base.clone();
        if *self == MonitorVariant::Instantaneous {
            c.window = 1;
        }
        c
    }

    pub fn rollout_policy(&self) -> RolloutPolicy {
        match self {
            MonitorVariant::NoReanchor => RolloutPolicy::OncePerChunk,
            _ => RolloutPolicy::Rolling,
        }
    }

    /// Span bound of the store and tuples: k, or H without re-anchoring.
    pub fn span_bound(&self, k: usize, chunk_len: usize) -> usize {
        match self.rollout_policy() {
            RolloutPolicy::Rolling => k,
            RolloutPolicy::OncePerChunk => chunk_len.max(k),
        }
    }
}

/// The frozen models and fixed statistics a monitor runs with (shared between monitors).
#[derive(Debug, Clone)]
pub struct MonitorModels {
    pub encoder: Encoder<f32>,
    pub world_model: WorldModel<f32>,
    /// Span statistics; `None` while collecting held-out discrepancies (d̃ = 0).
    pub span_stats: Option<SpanStats>,
    /// `None` while collecting tuples for risk-head training (r = 0).
    pub risk_head: Option<RiskHead<f32>>,
    pub verifier: VerifierConfig,
    /// H.
    pub chunk_len: usize,
    pub variant: MonitorVariant,
}

impl MonitorModels {
    /// Checks that the parts fit together.
    pub fn validate(&self) -> Result<(), VerifierError> {
        self.verifier
            .validate()
            .map_err(|e| VerifierError::Monitor(e.to_string()))?;
        let (e, w) = (&self.encoder.cfg, &self.world_model.cfg);
        if e.z_dim != w.z_dim {
            return Err(VerifierError::Shape {
                what: "world-model z_dim vs encoder z_dim",
                expected: e.z_dim,
                got: w.z_dim,
            });
        }
        if w.k < self.verifier.k {
            return Err(VerifierError::Shape {
                what: "world-model k (≥ verifier k)",
                expected: self.verifier.k,
                got: w.k,
            });
        }
        if self.chunk_len == 0 {
            return Err(VerifierError::Monitor("chunk_len must be positive".into()));
        }
        if let Some(s) = &self.span_stats {
            let want = self.span_bound();
            if s.k != want {
                return Err(VerifierError::Shape {
                    what: "span statistics k",
                    expected: want,
                    got: s.k,
                });
            }
        }
        Ok(())
    }

    /// Span bound of the store for this variant.
    pub fn span_bound(&self) -> usize {
        self.variant.span_bound(self.verifier.k, self.chunk_len)
    }

    /// Provenance entries for a calibration made with these models.
    pub fn provenance(&self) -> Vec<(String, String)> {
        let mut v = vec![("variant".to_string(), format!("{:?}", self.variant))];
        let mut push = |k: &str, h: &Option<String>| {
            if let Some(h) = h {
                v.push((k.to_string(), h.clone()));
            }
        };
        push("encoder", &self.encoder.version);
        push("world_model", &self.world_model.version);
        if let Some(r) = &self.risk_head {
            push("risk_head", &r.version);
        }
        v
    }
}

/// What decides alarms.
#[derive(Debug, Clone)]
pub enum Trigger {
    /// Risk only, never alarms (threshold +∞): shadow runs that collect risks for `calibrate`.
    Shadow,
    Conformal(Calibration),
    Constant(ConstantThreshold),
}

#[derive(Debug, Clone)]
struct Anchor {
    tick: u64,
    z: Vec<f32>,
    proprio: Proprio,
}

/// The monitor's episode state: everything `snapshot`/`restore` must carry.
#[derive(Debug, Clone)]
pub struct MonitorSnapshot {
    store: PredictionStore,
    window: TupleWindow,
    /// Committed actions by tick, ascending and contiguous (front = oldest kept).
    actions: VecDeque<(u64, Vec<f32>)>,
    anchors: VecDeque<Anchor>,
    version: u64,
    first_tick: Option<u64>,
    anchor_pending: bool,
    last_output: MonitorOutput,
    last_alarm: bool,
    last_tuple: Option<MonitorTuple>,
}

/// One tick of an offline replay.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReplayStep {
    pub tick: u64,
    pub span: Option<usize>,
    /// Raw d_t.
    pub d: Option<f64>,
    pub tuple: MonitorTuple,
    pub risk: f32,
    pub alarm: bool,
}

/// The CheckVLA verifier (module docs).
pub struct CheckVlaMonitor {
    models: Arc<MonitorModels>,
    trigger: Trigger,
    state: MonitorSnapshot,
    tuples: TupleBuilder,
    enc: EncoderRunner,
    roll: RolloutScratch<f32>,
    risk: Option<RiskRunner>,
    z: Vec<f32>,
    buf_actions: Vec<f32>,
    buf_shat: Vec<f32>,
    buf_pred: Vec<f32>,
    buf_p0: Vec<f32>,
    buf_p: Vec<f32>,
}

impl CheckVlaMonitor {
    pub fn new(models: Arc<MonitorModels>, trigger: Trigger) -> Result<Self, VerifierError> {
        models.validate()?;
        let k = models.span_bound();
        let window = models
            .risk_head
            .as_ref()
            .map_or(models.verifier.window, |r| r.cfg.window);
        let tuples = TupleBuilder::new(k, models.chunk_len)?;
        let state = MonitorSnapshot {
            store: PredictionStore::new(k)?,
            window: TupleWindow::new(window),
            actions: VecDeque::new(),
            anchors: VecDeque::new(),
            version: 0,
            first_tick: None,
            anchor_pending: true,
            last_output: MonitorOutput::QUIET,
            last_alarm: false,
            last_tuple: None,
        };
        Ok(CheckVlaMonitor {
            enc: EncoderRunner::new(&models.encoder),
            roll: models.world_model.rollout_scratch(),
            risk: models.risk_head.as_ref().map(RiskRunner::new),
            models,
            trigger,
            state,
            tuples,
            z: Vec::new(),
            buf_actions: Vec::new(),
            buf_shat: Vec::new(),
            buf_pred: Vec::new(),
            buf_p0: Vec::new(),
            buf_p: Vec::new(),
        })
    }

    pub fn models(&self) -> &Arc<MonitorModels> {
        &self.models
    }

    /// Exact decision of the last `observe` (`Calibration::is_alarm` on the f64 risk).
    /// `MonitorOutput::alarm()` agrees with it: the f32 threshold is nudged by ≤ 1 ulp.
    pub fn last_alarm(&self) -> bool {
        self.state.last_alarm
    }

    /// The tuple x_t of the last `observe`.
    pub fn last_tuple(&self) -> Option<MonitorTuple> {
        self.state.last_tuple
    }

    /// Clears the episode state.
    pub fn reset_episode(&mut self) {
        self.state.store.clear();
        self.state.window.clear();
        self.state.actions.clear();
        self.state.anchors.clear();
        self.state.version = 0;
        self.state.first_tick = None;
        self.state.anchor_pending = true;
        self.state.last_output = MonitorOutput::QUIET;
        self.state.last_alarm = false;
        self.state.last_tuple = None;
    }

    /// Commits actions for ticks `start..start + actions.len()` (a new chunk, or a rewrite when
    /// `start` is not after the last committed tick), invalidating superseded predictions.
    pub fn commit_actions(&mut self, start: u64, actions: &[&[f32]]) -> Result<(), VerifierError> {
        if actions.is_empty() {
            return Ok(());
        }
        let m = self.models.world_model.cfg.action_dim;
        self.state.version += 1;
        let end = start + actions.len() as u64 - 1;
        self.state
            .store
            .commit_actions(start, end, self.state.version)?;
        while self.state.actions.back().is_some_and(|(t, _)| *t >= start) {
            self.state.actions.pop_back();
        }
        if self
            .state
            .actions
            .back()
            .is_some_and(|(t, _)| *t + 1 != start)
        {
            self.state.actions.clear();
        }
        for (i, a) in actions.iter().enumerate() {
            let mut v: Vec<f32> = a.iter().take(m).copied().collect();
            v.resize(m, 0.0);
            self.state.actions.push_back((start + i as u64, v));
        }
        self.state.anchor_pending = true;
        if self.models.variant.rollout_policy() == RolloutPolicy::Rolling {
            self.extend_pending()?;
        }
        Ok(())
    }

    fn action_at(&self, tick: u64) -> Option<&[f32]> {
        let (t0, _) = self.state.actions.front()?;
        let i = tick.checked_sub(*t0)? as usize;
        self.state.actions.get(i).map(|(_, a)| a.as_slice())
    }

    /// ẑ_{anchor+1..anchor+n} into `buf_pred` (Z, n), chaining k-step segments when n > k.
    fn roll_from(
        &mut self,
        z0: &[f32],
        s0: &Proprio,
        anchor: u64,
        n: usize,
    ) -> Result<(), VerifierError> {
        let wm = &self.models.world_model;
        let (k, m, pd, zd) = (
            wm.cfg.k,
            wm.cfg.action_dim,
            wm.cfg.proprio_dim,
            wm.cfg.z_dim,
        );
        let mut all = Vec::with_capacity(zd * n);
        let mut seg_z = z0.to_vec();
        let mut seg_s = s0.clone();
        let mut done = 0;
        while done < n {
            let len = (n - done).min(k);
            self.buf_actions.clear();
            self.buf_shat.clear();
            proprio_features(&seg_s, pd, &mut self.buf_p0);
            let mut s = seg_s.clone();
            for i in 0..len {
                let tick = anchor + (done + i) as u64;
                let a = self
                    .action_at(tick)
                    .ok_or_else(|| {
                        VerifierError::Monitor(format!("no committed action at tick {tick}"))
                    })?
                    .to_vec();
                proprio_features(&s, pd, &mut self.buf_p);
                for (x, x0) in self.buf_p.iter().zip(&self.buf_p0) {
                    self.buf_shat.push(x - x0);
                }
                self.buf_actions.extend_from_slice(&a[..m]);
                s = nominal_step(&s, &a);
            }
            let p = wm.store.params();
            wm.rollout(
                &p,
                &mut self.roll,
                &seg_z,
                &self.buf_actions,
                &self.buf_shat,
                len,
                &mut self.buf_pred,
            )?;
            all.extend_from_slice(&self.buf_pred);
            seg_z.copy_from_slice(&self.buf_pred[(len - 1) * zd..len * zd]);
            seg_s = s;
            done += len;
        }
        self.buf_pred = all;
        Ok(())
    }

    fn preds_vec(&self, from: usize, n: usize) -> Vec<Vec<f32>> {
        let zd = self.models.world_model.cfg.z_dim;
        (from..from + n)
            .map(|i| self.buf_pred[i * zd..(i + 1) * zd].to_vec())
            .collect()
    }

    /// Re-anchors at `tick` with the observed feature in `self.z`.
    fn anchor_now(&mut self, tick: u64, proprio: &Proprio) -> Result<(), VerifierError> {
        let n = match self.state.store.allowed_targets(tick) {
            Some((first, last)) => (last + 1 - first) as usize,
            None => 0,
        };
        let z = self.z.clone();
        if n > 0 {
            self.roll_from(&z, proprio, tick, n)?;
        }
        let preds = if n > 0 {
            self.preds_vec(0, n)
        } else {
            Vec::new()
        };
        self.state.store.insert_rollout(tick, preds)?;
        self.state.anchors.push_back(Anchor {
            tick,
            z,
            proprio: proprio.clone(),
        });
        let keep = self.state.store.span_bound() as u64 + 1;
        while self
            .state
            .anchors
            .front()
            .is_some_and(|a| a.tick + keep < tick)
        {
            self.state.anchors.pop_front();
        }
        Ok(())
    }

    /// Extends rollouts that newly committed actions allow to grow.
    fn extend_pending(&mut self) -> Result<(), VerifierError> {
        for ext in self.state.store.pending_extensions() {
            let Some(a) = self
                .state
                .anchors
                .iter()
                .find(|a| a.tick == ext.anchor)
                .cloned()
            else {
                continue;
            };
            if self.action_at(a.tick).is_none() {
                continue; // its conditioning actions were already pruned
            }
            let n = (ext.last_target - ext.anchor) as usize;
            let from = (ext.first_target - ext.anchor - 1) as usize;
            self.roll_from(&a.z, &a.proprio, a.tick, n)?;
            let preds = self.preds_vec(from, n - from);
            self.state
                .store
                .extend_rollout(ext.anchor, ext.first_target, preds)?;
        }
        Ok(())
    }

    /// The per-tick pipeline (module docs). `ctx.tick` must not go back in time within an
    /// episode. After an error the episode state is unspecified: `restore` or `reset` it.
    pub fn step(
        &mut self,
        obs: &Observation,
        ctx: &MonitorContext<'_>,
    ) -> Result<MonitorOutput, VerifierError> {
        let tick = ctx.tick;
        let first = *self.state.first_tick.get_or_insert(tick);
        let step_index = tick.saturating_sub(first) as usize;
        let models = Arc::clone(&self.models);
        // encode
        self.enc.encode(&models.encoder, obs, &mut self.z);
        // retrieve + discrepancy
        self.state.store.advance_to(tick);
        let (span, d) = match self.state.store.retrieve(tick) {
            Some(r) => (
                Some(r.span),
                Some(models.verifier.distance.eval(r.z_hat, &self.z)?),
            ),
            None => (None, None),
        };
        let h = ctx.chunk_position.min(models.chunk_len - 1);
        let tuple = match (span, d) {
            (Some(span), Some(d)) => {
                let d_tilde = match &models.span_stats {
                    Some(s) => s.standardize(d, span)?,
                    None => 0.0,
                };
                self.tuples
                    .build(d_tilde, span, h, ctx.ticks_since_switch)?
            }
            _ => {
                // no prediction available (episode start, or all invalidated): d̃ = 0, ℓ/k = 0
                let mut t = self.tuples.build(0.0, 1, h, ctx.ticks_since_switch)?;
                t.span_frac = 0.0;
                t
            }
        };
        self.state.window.push(tuple);
        self.state.last_tuple = Some(tuple);
        // risk
        let risk = match (&models.risk_head, self.risk.as_mut()) {
            (Some(head), Some(runner)) => {
                if head.cfg.memory_dim > 0 && ctx.memory_summary.len() != head.cfg.memory_dim {
                    return Err(VerifierError::Shape {
                        what: "memory summary m(ρ)",
                        expected: head.cfg.memory_dim,
                        got: ctx.memory_summary.len(),
                    });
                }
                runner.risk(head, &self.state.window, ctx.memory_summary)?
            }
            _ => 0.0,
        };
        // threshold
        let r64 = risk as f64;
        let (alarm, threshold, exceedance) = match &self.trigger {
            Trigger::Shadow => (false, f64::INFINITY, 0.0),
            Trigger::Conformal(c) => (
                c.is_alarm(step_index, r64),
                c.threshold(step_index),
                c.exceedance(step_index, r64),
            ),
            Trigger::Constant(c) => (
                c.is_alarm(r64),
                c.threshold,
                if c.is_alarm(r64) {
                    r64 - c.threshold
                } else {
                    0.0
                },
            ),
        };
        let mut thr32 = threshold as f32;
        if alarm && (risk <= thr32 || thr32.is_nan()) {
            thr32 = f32_below(risk);
        } else if !alarm && risk > thr32 {
            thr32 = risk;
        }
        // re-anchor
        match models.variant.rollout_policy() {
            RolloutPolicy::Rolling => self.anchor_now(tick, &obs.proprio)?,
            RolloutPolicy::OncePerChunk => {
                if self.state.anchor_pending && self.state.store.allowed_targets(tick).is_some() {
                    self.anchor_now(tick, &obs.proprio)?;
                    self.state.anchor_pending = false;
                }
            }
        }
        while self.state.actions.len() > 1
            && self
                .state
                .actions
                .front()
                .is_some_and(|(t, _)| *t + (models.span_bound() as u64) < tick)
        {
            self.state.actions.pop_front();
        }
        let out = MonitorOutput {
            risk,
            threshold: thr32,
            exceedance: exceedance as f32,
            span_ticks: span.map(|s| s as u32),
            discrepancy: d.map(|d| d as f32),
        };
        self.state.last_output = out;
        self.state.last_alarm = alarm;
        Ok(out)
    }

    /// Replays a recorded trajectory in shadow fashion (no rewrites): chunks are committed at
    /// `chunk_starts` with the executed actions up to the next chunk start, h and Δ_sw count
    /// from the chunk start. `memory[t]` is m(ρ_t) when the risk head reads memory.
    pub fn replay(
        &mut self,
        traj: &Trajectory,
        memory: Option<&[Vec<f32>]>,
    ) -> Result<Vec<ReplayStep>, VerifierError> {
        self.reset_episode();
        let t_len = traj.observations.len().min(traj.actions.len());
        let mut starts: Vec<u64> = traj
            .chunk_starts
            .iter()
            .copied()
            .filter(|&s| (s as usize) < t_len)
            .collect();
        if starts.first() != Some(&0) {
            starts.insert(0, 0);
        }
        let mut out = Vec::with_capacity(t_len);
        let mut chunk = 0usize;
        let empty: Vec<f32> = Vec::new();
        for t in 0..t_len {
            if chunk < starts.len() && starts[chunk] as usize == t {
                let end = starts.get(chunk + 1).map_or(t_len, |&s| s as usize);
                let acts: Vec<&[f32]> = traj.actions[t..end].iter().map(|a| a.as_slice()).collect();
                self.commit_actions(t as u64, &acts)?;
                chunk += 1;
            }
            let cs = starts[chunk - 1];
            let mem: &[f32] = memory.and_then(|m| m.get(t)).unwrap_or(&empty);
            let ctx = MonitorContext {
                tick: t as u64,
                chunk_position: t - cs as usize,
                chunk_len: self.models.chunk_len,
                ticks_since_switch: t as u64 - cs,
                memory_summary: mem,
                rewrite_in_flight: false,
            };
            let o = self.step(&traj.observations[t], &ctx)?;
            out.push(ReplayStep {
                tick: t as u64,
                span: o.span_ticks.map(|s| s as usize),
                d: o.discrepancy.map(|d| d as f64),
                tuple: self
                    .state
                    .last_tuple
                    .ok_or_else(|| VerifierError::Monitor("step produced no tuple".into()))?,
                risk: o.risk,
                alarm: self.state.last_alarm,
            });
        }
        Ok(out)
    }
}

impl Monitor<Observation> for CheckVlaMonitor {
    type Snapshot = MonitorSnapshot;

    fn reset(&mut self, _seed: u64) -> Result<(), BoxError> {
        self.reset_episode();
        Ok(())
    }

    fn on_commit(&mut self, s: &ChunkSwitch<'_>) -> Result<(), BoxError> {
        switch(self, s)
    }

    fn on_rewrite_deployed(&mut self, s: &ChunkSwitch<'_>) -> Result<(), BoxError> {
        switch(self, s)
    }

    fn observe(
        &mut self,
        obs: &Observation,
        ctx: &MonitorContext<'_>,
    ) -> Result<MonitorOutput, BoxError> {
        Ok(self.step(obs, ctx)?)
    }

    fn snapshot(&self) -> MonitorSnapshot {
        self.state.clone()
    }

    fn restore(&mut self, snapshot: &MonitorSnapshot) {
        self.state = snapshot.clone();
    }
}

/// Position p of the chunk executes at tick origin + p; positions ≥ first_position are
/// committed from `effective_tick` on (a rewrite supersedes the old actions from there).
fn switch(m: &mut CheckVlaMonitor, s: &ChunkSwitch<'_>) -> Result<(), BoxError> {
    let h = s.chunk.horizon();
    let first = s.first_position.min(h);
    let start = s.origin_tick + first as u64;
    if start != s.effective_tick {
        return Err(Box::new(VerifierError::Monitor(format!(
            "chunk switch: origin {} + first position {} ≠ effective tick {}",
            s.origin_tick, first, s.effective_tick
        ))));
    }
    let rows: Vec<&[f32]> = (first..h).filter_map(|p| s.chunk.row(p)).collect();
    m.commit_actions(start, &rows)?;
    Ok(())
}
