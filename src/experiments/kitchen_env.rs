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

pub struct KitchenLoopEnv {
    pub world: Arc<KitchenWorld>,
    pub task: TaskDef,
    pub cfg: EnvConfig,
    /// perturbation scheduled at every reset (its seed is mixed with the episode seed)
    pub perturbation: Option<Perturbation>,
    pub env: Option<KitchenEnv>,
    /// every kitchen event of the episode with its tick (richer than the loop's events)
    pub events: Vec<(u64, KitchenEvent)>,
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
    type Snapshot = (EnvSnapshot, usize);

    fn channel_groups(&self) -> &[ChannelGroup] {
        &self.groups
    }

    fn reset(&mut self, seed: u64) -> Result<(), BoxError> {
        let mut env = KitchenEnv::new(Arc::clone(&self.world), &self.task, seed, self.cfg.clone())
            .map_err(|e| -> BoxError { format!("{e:#}").into() })?;
        if let Some(mut p) = self.perturbation {
            p.seed ^= seed.wrapping_mul(0x9e37_79b9_7f4a_7c15);
            env.set_perturbation(p);
        }
        self.env = Some(env);
        self.events.clear();
        Ok(())
    }

    fn observe(&mut self) -> Result<Observation, BoxError> {
        Ok(self.env()?.observe())
    }

    fn step(&mut self, a: &[f32]) -> Result<StepInfo, BoxError> {
        let env = self.env.as_mut().ok_or("kitchen env used before reset")?;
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
                KitchenEvent::GraspLost { .. } => {}
            }
            self.events.push((tick, ev));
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
        Ok((self.env()?.snapshot(), self.events.len()))
    }

    fn restore(&mut self, s: &Self::Snapshot) -> Result<(), BoxError> {
        let env = self.env.as_mut().ok_or("kitchen env used before reset")?;
        env.restore(&s.0)
            .map_err(|e| -> BoxError { format!("{e:#}").into() })?;
        self.events.truncate(s.1);
        Ok(())
    }
}
