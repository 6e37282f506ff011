//! The kitchen behind the execution loop's `Env` trait: one task in one kitchen, reset per
//! episode seed, with an optional scheduled perturbation. Snapshots are the kitchen's exact
//! episode snapshots, so paired branches restore bit for bit.

use std::sync::Arc;

use checkvla_control::{BoxError, ChannelGroup, Env, EnvEvent, EnvStatus, StepInfo};
use checkvla_obs::{action, Observation};

use crate::kitchen::env::{EnvConfig, EnvSnapshot, KitchenEnv, KitchenEvent, Status};
use crate::kitchen::perturb::Perturbation;
use crate::kitchen::tasks::TaskDef;
use crate::kitchen::world::KitchenWorld;

/// Channel groups of the 10-channel action (mobility 0..3, manipulation 3..10).
pub fn channel_groups() -> Vec<ChannelGroup> {
    (0..action::DIM)
        .map(|c| {
            if action::is_mobility(c) {
                ChannelGroup::Mobility
            } else {
                ChannelGroup::Manipulation
            }
        })
        .collect()
}

/// Exact snapshot of the kitchen episode plus the lengths of the recorded logs.
#[derive(Clone, Debug)]
pub struct LoopEnvSnapshot {
    pub env: EnvSnapshot,
    events: usize,
    poses: usize,
    observations: usize,
    actions: usize,
}

pub struct KitchenLoopEnv {
    pub world: Arc<KitchenWorld>,
    pub task: TaskDef,
    pub cfg: EnvConfig,
    /// perturbation scheduled at every reset (its seed is mixed with the episode seed)
    pub perturbation: Option<Perturbation>,
    pub env: Option<KitchenEnv>,
    /// every kitchen event of the episode with its tick (richer than the loop's events)
    pub events: Vec<(u64, KitchenEvent)>,
    /// record body poses every tick and the scene at reset (for MCAP logs)
    pub record_poses: bool,
    /// world poses of every moving body, per tick (tick 0 = after reset)
    pub poses: Vec<Vec<(String, crate::log::Pose)>>,
    /// scene geometry at reset
    pub scene: Vec<crate::log::GeomPrimitive>,
    /// record every observation and executed action (for training rollouts)
    pub record_trajectory: bool,
    /// record the physics state before the settling second and every substep's controls from
    /// then on (`KitchenEnv::settle_start`, `ctrl_log`; for benchmarks: the raw replay covers
    /// all of the episode's physics)
    pub record_ctrl: bool,
    pub observations: Vec<Observation>,
    pub actions: Vec<Vec<f32>>,
    groups: Vec<ChannelGroup>,
}

impl KitchenLoopEnv {
    pub fn new(
        world: Arc<KitchenWorld>,
        task: TaskDef,
        cfg: EnvConfig,
        perturbation: Option<Perturbation>,
    ) -> Self {
        KitchenLoopEnv {
            world,
            task,
            cfg,
            perturbation,
            env: None,
            events: Vec::new(),
            record_poses: false,
            poses: Vec::new(),
            scene: Vec::new(),
            record_trajectory: false,
            record_ctrl: false,
            observations: Vec::new(),
            actions: Vec::new(),
            groups: channel_groups(),
        }
    }

    fn env(&self) -> Result<&KitchenEnv, BoxError> {
        self.env
            .as_ref()
            .ok_or_else(|| "kitchen env used before reset".into())
    }
}

fn status(s: Status) -> EnvStatus {
    match s {
        Status::Running => EnvStatus::Running,
        Status::Success => EnvStatus::Success,
        Status::Timeout => EnvStatus::Timeout,
        Status::SimUnstable => EnvStatus::SimUnstable,
    }
}

impl Env for KitchenLoopEnv {
    type Obs = Observation;
    type Snapshot = LoopEnvSnapshot;

    fn channel_groups(&self) -> &[ChannelGroup] {
        &self.groups
    }

    fn reset(&mut self, seed: u64) -> Result<(), BoxError> {
        let new = if self.record_ctrl {
            KitchenEnv::new_recording_ctrl
        } else {
            KitchenEnv::new
        };
        let mut env = new(Arc::clone(&self.world), &self.task, seed, self.cfg.clone())
            .map_err(|e| -> BoxError { format!("{e:#}").into() })?;
        if let Some(mut p) = self.perturbation {
            p.seed ^= seed.wrapping_mul(0x9e37_79b9_7f4a_7c15);
            env.set_perturbation(p);
        }
        self.events.clear();
        self.poses.clear();
        self.observations.clear();
        self.actions.clear();
        if self.record_poses {
            self.scene = super::episode::scene_geoms(&self.world, &env.data);
            self.poses
                .push(super::episode::body_poses(&self.world, &env.data));
        }
        self.env = Some(env);
        Ok(())
    }

    fn observe(&mut self) -> Result<Observation, BoxError> {
        let obs = self.env()?.observe();
        if self.record_trajectory && self.observations.last().is_none_or(|o| o.tick != obs.tick) {
            self.observations.push(obs.clone());
        }
        Ok(obs)
    }

    fn step(&mut self, a: &[f32]) -> Result<StepInfo, BoxError> {
        let env = self.env.as_mut().ok_or("kitchen env used before reset")?;
        let tick_before = env.tick;
        if self.record_trajectory {
            self.actions.push(a.to_vec());
        }
        let evs = env
            .step(a)
            .map_err(|e| -> BoxError { format!("{e:#}").into() })?;
        let tick = env.tick;
        let mut events = Vec::new();
        for ev in evs {
            match &ev {
                KitchenEvent::SubgoalDone { index } => {
                    events.push(EnvEvent::SubgoalDone { index: *index })
                }
                KitchenEvent::SubgoalRegressed { index } => {
                    events.push(EnvEvent::SubgoalRegressed { index: *index })
                }
                KitchenEvent::PerturbationOnset {
                    family, severity, ..
                } => events.push(EnvEvent::PerturbationOnset {
                    label: format!("{family}:{severity}"),
                }),
                KitchenEvent::GraspLost { .. }
                | KitchenEvent::Grasped { .. }
                | KitchenEvent::Lifted { .. } => {}
            }
            // an onset happens at the start of the tick it is applied in; predicates are
            // judged on the state after the tick
            let at = if matches!(ev, KitchenEvent::PerturbationOnset { .. }) {
                tick_before
            } else {
                tick
            };
            self.events.push((at, ev));
        }
        Ok(StepInfo {
            status: status(env.status),
            events,
        })
    }

    fn status(&self) -> EnvStatus {
        self.env
            .as_ref()
            .map_or(EnvStatus::Running, |e| status(e.status))
    }

    fn snapshot(&self) -> Result<Self::Snapshot, BoxError> {
        Ok(LoopEnvSnapshot {
            env: self.env()?.snapshot(),
            events: self.events.len(),
            poses: self.poses.len(),
            observations: self.observations.len(),
            actions: self.actions.len(),
        })
    }

    fn restore(&mut self, s: &Self::Snapshot) -> Result<(), BoxError> {
        let env = self.env.as_mut().ok_or("kitchen env used before reset")?;
        env.restore(&s.env)
            .map_err(|e| -> BoxError { format!("{e:#}").into() })?;
        self.events.truncate(s.events);
        self.poses.truncate(s.poses);
        self.observations.truncate(s.observations);
        self.actions.truncate(s.actions);
        Ok(())
    }
}

/// A policy that commits "hold still, gripper open" chunks: a baseline for smoke tests and
/// for measuring loop overhead against raw physics.
pub struct HoldPolicy {
    /// width of one pooled token
    pub token_dim: usize,
    /// tokens per keyframe (must match the memory config)
    pub tokens: usize,
}

impl checkvla_control::ChunkPolicy<Observation> for HoldPolicy {
    fn features(&mut self, obs: &Observation, out: &mut Vec<f32>) -> Result<(), BoxError> {
        out.clear();
        out.extend(
            obs.proprio
                .to_vec()
                .into_iter()
                .chain(std::iter::repeat(0.0))
                .take(self.token_dim * self.tokens),
        );
        Ok(())
    }
    fn token_dim(&self) -> usize {
        self.token_dim
    }
    fn commit(
        &mut self,
        _obs: &Observation,
        _bank: &checkvla_memory::KeyframeBank,
        request: &checkvla_control::SampleRequest,
        _rng: &mut rand_chacha::ChaCha8Rng,
    ) -> Result<checkvla_control::Chunk, BoxError> {
        let mut a = vec![0.0f32; request.horizon * request.action_dim];
        for h in 0..request.horizon {
            a[h * request.action_dim + action::GRIPPER] = 1.0;
        }
        // keep the hard prefix exact
        let p = request.prefix_len.min(request.reference_len) * request.action_dim;
        a[..p].copy_from_slice(&request.reference[..p]);
        Ok(checkvla_control::Chunk::new(
            request.horizon,
            request.action_dim,
            a,
        )?)
    }
}
