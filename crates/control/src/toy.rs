//! Tiny pure-Rust stand-ins for tests and examples: a point-mass mobile "manipulator"
//! (2 base + 2 arm channels), a proportional chunk policy that honours the sampling contract,
//! and two monitors (scripted alarms; one-step action-conditioned residual). Not a simulator.

use std::collections::{BTreeMap, BTreeSet};

use checkvla_memory::KeyframeBank;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::env::{BoxError, ChannelGroup, Env, EnvEvent, EnvStatus, Observation, StepInfo};
use crate::monitor::{ChunkSwitch, Monitor, MonitorContext, MonitorOutput};
use crate::policy::{Chunk, ChunkPolicy, SampleRequest};

/// Control period of the toy, seconds.
pub const TOY_DT_S: f32 = 0.1;
/// Speed limit per channel, units/s.
pub const TOY_MAX_SPEED: f32 = 1.0;
const GROUPS: [ChannelGroup; 4] = [
    ChannelGroup::Mobility,
    ChannelGroup::Mobility,
    ChannelGroup::Manipulation,
    ChannelGroup::Manipulation,
];

/// A one-off displacement of the base at a tick (annotated onset).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ToyPerturbation {
    pub tick: u64,
    pub base_offset: [f32; 2],
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ToyEnvConfig {
    /// The env's own horizon (status `Timeout`).
    pub horizon_ticks: u64,
    pub goal_tolerance: f32,
    /// When false the episode never succeeds (fixed-length runs).
    pub success_enabled: bool,
    pub perturbation: Option<ToyPerturbation>,
}

impl Default for ToyEnvConfig {
    fn default() -> Self {
        Self {
            horizon_ticks: 400,
            goal_tolerance: 0.1,
            success_enabled: true,
            perturbation: None,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ToyState {
    pub tick: u64,
    pub base: [f32; 2],
    pub arm: [f32; 2],
    pub base_goal: [f32; 2],
    pub arm_goal: [f32; 2],
    pub subgoals_done: [bool; 2],
}

/// Observation: everything is visible in the toy.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ToyObs {
    pub tick: u64,
    pub base: [f32; 2],
    pub arm: [f32; 2],
    pub base_goal: [f32; 2],
    pub arm_goal: [f32; 2],
    /// `[base, arm]`.
    pub q: Vec<f32>,
}

impl Observation for ToyObs {
    fn joint_positions(&self) -> &[f32] {
        &self.q
    }
}

/// Point-mass base and arm driven by velocity commands; subgoals: base at goal, then arm.
#[derive(Clone, Debug)]
pub struct ToyEnv {
    pub cfg: ToyEnvConfig,
    state: ToyState,
}

impl ToyEnv {
    pub fn new(cfg: ToyEnvConfig) -> Self {
        Self {
            cfg,
            state: ToyState {
                tick: 0,
                base: [0.0; 2],
                arm: [0.0; 2],
                base_goal: [0.0; 2],
                arm_goal: [0.0; 2],
                subgoals_done: [false; 2],
            },
        }
    }

    pub fn state(&self) -> &ToyState {
        &self.state
    }

    fn holds(&self) -> [bool; 2] {
        let s = &self.state;
        let tol = self.cfg.goal_tolerance;
        let base_ok = dist(s.base, s.base_goal) < tol;
        [base_ok, base_ok && dist(s.arm, s.arm_goal) < tol]
    }
}

fn dist(a: [f32; 2], b: [f32; 2]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

fn clamp_speed(v: f32) -> f32 {
    v.clamp(-TOY_MAX_SPEED, TOY_MAX_SPEED)
}

impl Env for ToyEnv {
    type Obs = ToyObs;
    type Snapshot = ToyState;

    fn channel_groups(&self) -> &[ChannelGroup] {
        &GROUPS
    }

    fn reset(&mut self, seed: u64) -> Result<(), BoxError> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        self.state = ToyState {
            tick: 0,
            base: [0.0; 2],
            arm: [0.0; 2],
            base_goal: [rng.gen_range(1.5..3.0), rng.gen_range(1.5..3.0)],
            arm_goal: [rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0)],
            subgoals_done: [false; 2],
        };
        Ok(())
    }

    fn observe(&mut self) -> Result<ToyObs, BoxError> {
        let s = &self.state;
        Ok(ToyObs {
            tick: s.tick,
            base: s.base,
            arm: s.arm,
            base_goal: s.base_goal,
            arm_goal: s.arm_goal,
            q: vec![s.base[0], s.base[1], s.arm[0], s.arm[1]],
        })
    }

    fn step(&mut self, action: &[f32]) -> Result<StepInfo, BoxError> {
        if action.len() != 4 || action.iter().any(|a| !a.is_finite()) {
            return Err(format!("toy action must be 4 finite values, got {action:?}").into());
        }
        let mut events = Vec::new();
        let s = &mut self.state;
        for k in 0..2 {
            s.base[k] += clamp_speed(action[k]) * TOY_DT_S;
            s.arm[k] += clamp_speed(action[2 + k]) * TOY_DT_S;
        }
        if let Some(p) = self.cfg.perturbation.filter(|p| p.tick == s.tick) {
            s.base[0] += p.base_offset[0];
            s.base[1] += p.base_offset[1];
            events.push(EnvEvent::PerturbationOnset {
                label: "base_offset".into(),
            });
        }
        s.tick += 1;
        let holds = self.holds();
        let s = &mut self.state;
        for (index, (&now, done)) in holds.iter().zip(s.subgoals_done.iter_mut()).enumerate() {
            if now && !*done {
                events.push(EnvEvent::SubgoalDone { index });
            } else if !now && *done {
                events.push(EnvEvent::SubgoalRegressed { index });
            }
            *done = now;
        }
        Ok(StepInfo {
            status: self.status(),
            events,
        })
    }

    fn status(&self) -> EnvStatus {
        if self.cfg.success_enabled && self.state.subgoals_done[1] {
            EnvStatus::Success
        } else if self.state.tick >= self.cfg.horizon_ticks {
            EnvStatus::Timeout
        } else {
            EnvStatus::Running
        }
    }

    fn snapshot(&self) -> Result<ToyState, BoxError> {
        Ok(self.state.clone())
    }

    fn restore(&mut self, snapshot: &ToyState) -> Result<(), BoxError> {
        self.state = snapshot.clone();
        Ok(())
    }
}

/// Proportional planner: drives the base to its goal, then the arm, with uniform noise
/// `±noise` per action from the injected RNG; applies guidance and the hard clamp exactly as
/// the `SampleRequest` contract says (velocity mixing collapsed to action mixing).
#[derive(Clone, Debug)]
pub struct ToyPolicy {
    pub tokens_per_keyframe: usize,
    pub gain_per_s: f32,
    pub noise: f32,
    /// Every request received, in order (test introspection; does not affect outputs).
    pub requests: Vec<SampleRequest>,
}

impl ToyPolicy {
    pub fn new(tokens_per_keyframe: usize) -> Self {
        Self {
            tokens_per_keyframe,
            gain_per_s: 2.0,
            noise: 0.05,
            requests: Vec::new(),
        }
    }
}

impl ChunkPolicy<ToyObs> for ToyPolicy {
    fn features(&mut self, obs: &ToyObs, out: &mut Vec<f32>) -> Result<(), BoxError> {
        out.clear();
        for k in 0..self.tokens_per_keyframe {
            let s = 1.0 + k as f32;
            out.extend(obs.q.iter().map(|x| x * s));
        }
        Ok(())
    }

    fn token_dim(&self) -> usize {
        4
    }

    fn commit(
        &mut self,
        obs: &ToyObs,
        _bank: &KeyframeBank,
        req: &SampleRequest,
        rng: &mut ChaCha8Rng,
    ) -> Result<Chunk, BoxError> {
        self.requests.push(req.clone());
        let (h_len, m) = (req.horizon, req.action_dim);
        let (mut base, mut arm) = (obs.base, obs.arm);
        let mut a = vec![0.0f32; h_len * m];
        for h in 0..h_len {
            let at_base = dist(base, obs.base_goal) < 0.05;
            for k in 0..2 {
                let vb = clamp_speed(self.gain_per_s * (obs.base_goal[k] - base[k]));
                let va = if at_base {
                    clamp_speed(self.gain_per_s * (obs.arm_goal[k] - arm[k]))
                } else {
                    0.0
                };
                a[h * m + k] = vb + self.noise * rng.gen_range(-1.0f32..1.0);
                a[h * m + 2 + k] = va + self.noise * rng.gen_range(-1.0f32..1.0);
                base[k] += clamp_speed(a[h * m + k]) * TOY_DT_S;
                arm[k] += clamp_speed(a[h * m + 2 + k]) * TOY_DT_S;
            }
        }
        for h in 0..req.reference_len.min(h_len) {
            for c in 0..m {
                let (w, r) = (req.weights[h * m + c], req.reference[h * m + c]);
                a[h * m + c] = if h < req.prefix_len {
                    r
                } else {
                    (1.0 - w) * a[h * m + c] + w * r
                };
            }
        }
        Ok(Chunk::new(h_len, m, a)?)
    }
}

/// What a monitor was told, in order (test introspection).
#[derive(Clone, Debug, PartialEq)]
pub enum MonitorCall {
    Commit {
        effective_tick: u64,
        origin_tick: u64,
    },
    Deployed {
        effective_tick: u64,
        origin_tick: u64,
        first_position: usize,
    },
    Observe {
        tick: u64,
        chunk_position: usize,
        ticks_since_switch: u64,
        rewrite_in_flight: bool,
    },
}

/// Alarms (r = 1 > δ = 0.5) exactly at the scripted ticks, with a fixed exceedance.
#[derive(Clone, Debug, Default)]
pub struct ScriptedMonitor {
    pub alarm_ticks: BTreeSet<u64>,
    pub exceedance: f32,
    pub calls: Vec<MonitorCall>,
}

impl ScriptedMonitor {
    pub fn new(alarm_ticks: impl IntoIterator<Item = u64>, exceedance: f32) -> Self {
        Self {
            alarm_ticks: alarm_ticks.into_iter().collect(),
            exceedance,
            calls: Vec::new(),
        }
    }
}

impl<O> Monitor<O> for ScriptedMonitor {
    type Snapshot = ScriptedMonitor;

    fn reset(&mut self, _seed: u64) -> Result<(), BoxError> {
        self.calls.clear();
        Ok(())
    }

    fn on_commit(&mut self, s: &ChunkSwitch<'_>) -> Result<(), BoxError> {
        self.calls.push(MonitorCall::Commit {
            effective_tick: s.effective_tick,
            origin_tick: s.origin_tick,
        });
        Ok(())
    }

    fn on_rewrite_deployed(&mut self, s: &ChunkSwitch<'_>) -> Result<(), BoxError> {
        self.calls.push(MonitorCall::Deployed {
            effective_tick: s.effective_tick,
            origin_tick: s.origin_tick,
            first_position: s.first_position,
        });
        Ok(())
    }

    fn observe(&mut self, _obs: &O, ctx: &MonitorContext<'_>) -> Result<MonitorOutput, BoxError> {
        self.calls.push(MonitorCall::Observe {
            tick: ctx.tick,
            chunk_position: ctx.chunk_position,
            ticks_since_switch: ctx.ticks_since_switch,
            rewrite_in_flight: ctx.rewrite_in_flight,
        });
        let alarm = self.alarm_ticks.contains(&ctx.tick);
        Ok(MonitorOutput {
            risk: if alarm { 1.0 } else { 0.0 },
            threshold: 0.5,
            exceedance: if alarm { self.exceedance } else { 0.0 },
            span_ticks: Some(1),
            discrepancy: Some(if alarm { 1.0 } else { 0.0 }),
        })
    }

    fn snapshot(&self) -> ScriptedMonitor {
        self.clone()
    }

    fn restore(&mut self, s: &ScriptedMonitor) {
        *self = s.clone();
    }
}

/// One-step action-conditioned residual on the base: predicts `base_t` from `base_{t−1}` and
/// the committed action for `t − 1`; r = min(1, d / scale). Superseded actions are dropped on
/// deployment, so the next observation re-anchors on the executed stream.
#[derive(Clone, Debug)]
pub struct ResidualMonitor {
    pub scale: f32,
    pub threshold: f32,
    /// Committed action per tick (latest valid commitment).
    planned: BTreeMap<u64, [f32; 2]>,
    last: Option<(u64, [f32; 2])>,
}

impl ResidualMonitor {
    pub fn new(scale: f32, threshold: f32) -> Self {
        Self {
            scale,
            threshold,
            planned: BTreeMap::new(),
            last: None,
        }
    }

    fn register(&mut self, s: &ChunkSwitch<'_>) {
        let _superseded = self.planned.split_off(&s.effective_tick);
        for p in s.first_position..s.chunk.horizon() {
            if let Some(row) = s.chunk.row(p) {
                self.planned
                    .insert(s.origin_tick + p as u64, [row[0], row[1]]);
            }
        }
    }
}

impl Monitor<ToyObs> for ResidualMonitor {
    type Snapshot = ResidualMonitor;

    fn reset(&mut self, _seed: u64) -> Result<(), BoxError> {
        self.planned.clear();
        self.last = None;
        Ok(())
    }

    fn on_commit(&mut self, s: &ChunkSwitch<'_>) -> Result<(), BoxError> {
        self.register(s);
        Ok(())
    }

    fn on_rewrite_deployed(&mut self, s: &ChunkSwitch<'_>) -> Result<(), BoxError> {
        self.register(s);
        Ok(())
    }

    fn observe(
        &mut self,
        obs: &ToyObs,
        ctx: &MonitorContext<'_>,
    ) -> Result<MonitorOutput, BoxError> {
        let t = ctx.tick;
        let prediction = match (self.last, t.checked_sub(1)) {
            (Some((lt, base)), Some(prev)) if lt == prev => self.planned.get(&prev).map(|a| {
                [
                    base[0] + clamp_speed(a[0]) * TOY_DT_S,
                    base[1] + clamp_speed(a[1]) * TOY_DT_S,
                ]
            }),
            _ => None,
        };
        self.last = Some((t, obs.base));
        // Drop actions older than the anchor; they can no longer be retrieved.
        self.planned = self.planned.split_off(&t);
        let d = prediction.map(|p| dist(p, obs.base));
        let risk = d.map_or(0.0, |d| (d / self.scale).min(1.0));
        Ok(MonitorOutput {
            risk,
            threshold: self.threshold,
            exceedance: ((risk - self.threshold) / 0.1).max(0.0),
            span_ticks: d.map(|_| 1),
            discrepancy: d,
        })
    }

    fn snapshot(&self) -> ResidualMonitor {
        self.clone()
    }

    fn restore(&mut self, s: &ResidualMonitor) {
        *self = s.clone();
    }
}
