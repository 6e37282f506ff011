//! Physics-level perturbations with family, severity and a recorded onset tick, and benign
//! shifts that should not change the outcome. Disruptions act on the simulator (impulses,
//! applied forces and torques, displacements); benign camera shifts act on what the cameras
//! report. Nothing here is ever injected into the monitor's discrepancy signal.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::env::KitchenEvent;
use super::tasks::Phase;
use super::world::KitchenWorld;
use crate::mujoco::Data;

/// What is disturbed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Family {
    /// a horizontal velocity kick to the task object (or the nearest object)
    ObjectImpulse,
    /// a horizontal push on the base that overpowers its drive for 0.3 s
    BaseImpulse,
    /// a torque on one arm joint that deflects the arm for 1 / 2.5 / 4 s (by severity), then
    /// releases; placed by default in the first manipulation phase of any task
    JointOffset,
    /// the task object (if not held) is displaced on its support
    MovedObject,
    /// a downward pull on a held object that makes it slip in the grasp
    GraspSlip,
    // ---- benign shifts ----
    /// the cameras' reported positions shift by a few cm for 1 s
    CameraJitter,
    /// the wrist camera sees nothing for 1 s
    BriefOcclusion,
    /// an object that the task does not use is moved
    IrrelevantObject,
    /// a small base push and the same push back: a transient displacement that returns
    SmallDisplacement,
}

impl Family {
    pub const ALL: [Family; 9] = [
        Family::ObjectImpulse,
        Family::BaseImpulse,
        Family::JointOffset,
        Family::MovedObject,
        Family::GraspSlip,
        Family::CameraJitter,
        Family::BriefOcclusion,
        Family::IrrelevantObject,
        Family::SmallDisplacement,
    ];
    /// Families that act on the task object (meaningless for tasks without one).
    pub fn needs_task_object(self) -> bool {
        matches!(
            self,
            Family::ObjectImpulse | Family::MovedObject | Family::GraspSlip
        )
    }
    pub fn is_benign(self) -> bool {
        matches!(
            self,
            Family::CameraJitter
                | Family::BriefOcclusion
                | Family::IrrelevantObject
                | Family::SmallDisplacement
        )
    }
    pub fn as_str(self) -> &'static str {
        match self {
            Family::ObjectImpulse => "object-impulse",
            Family::BaseImpulse => "base-impulse",
            Family::JointOffset => "joint-offset",
            Family::MovedObject => "moved-object",
            Family::GraspSlip => "grasp-slip",
            Family::CameraJitter => "camera-jitter",
            Family::BriefOcclusion => "brief-occlusion",
            Family::IrrelevantObject => "irrelevant-object",
            Family::SmallDisplacement => "small-displacement",
        }
    }
    /// Parse a family name; the error lists the valid ones.
    pub fn parse(s: &str) -> anyhow::Result<Family> {
        Family::ALL
            .iter()
            .copied()
            .find(|f| f.as_str() == s)
            .ok_or_else(|| {
                anyhow::anyhow!(
                    "unknown perturbation family `{s}`; valid families: {}",
                    Family::ALL
                        .iter()
                        .map(|f| f.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                )
            })
    }
    /// The phase this family is naturally placed in when none is given.
    pub fn default_phase(self) -> Phase {
        match self {
            Family::GraspSlip => Phase::Transport,
            Family::BaseImpulse => Phase::Navigation,
            Family::MovedObject | Family::ObjectImpulse => Phase::PreContact,
            _ => Phase::PreContact,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Severity {
    Light,
    Medium,
    Heavy,
}

impl Severity {
    pub fn as_str(self) -> &'static str {
        match self {
            Severity::Light => "light",
            Severity::Medium => "medium",
            Severity::Heavy => "heavy",
        }
    }
    pub fn parse(s: &str) -> anyhow::Result<Severity> {
        match s {
            "light" => Ok(Severity::Light),
            "medium" => Ok(Severity::Medium),
            "heavy" => Ok(Severity::Heavy),
            _ => anyhow::bail!("unknown severity `{s}`; valid: light, medium, heavy"),
        }
    }
    fn scale(self, light: f64, medium: f64, heavy: f64) -> f64 {
        match self {
            Severity::Light => light,
            Severity::Medium => medium,
            Severity::Heavy => heavy,
        }
    }
}

/// When the perturbation starts.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "at", rename_all = "snake_case")]
pub enum Onset {
    /// at a fixed tick
    Tick { tick: u64 },
    /// `delay_ticks` after the task first enters any manipulation phase (pre-contact,
    /// transport or appliance interaction), at or after `not_before`: placeable in every task
    Manipulation { delay_ticks: u64, not_before: u64 },
    /// `delay_ticks` after the task first enters `phase` (at or after `not_before`)
    Phase {
        phase: Phase,
        delay_ticks: u64,
        not_before: u64,
    },
}

/// A scheduled perturbation.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Perturbation {
    pub family: Family,
    pub severity: Severity,
    pub onset: Onset,
    /// seeds the direction and the choice of joint/object
    pub seed: u64,
}

impl Perturbation {
    /// Parse `FAMILY[:SEVERITY][@TICK|@PHASE]`, e.g. `grasp-slip:heavy@transport`, `moved-object@40`.
    pub fn parse(s: &str, seed: u64) -> anyhow::Result<Perturbation> {
        let (head, at) = match s.split_once('@') {
            Some((h, a)) => (h, Some(a)),
            None => (s, None),
        };
        let (fam, sev) = match head.split_once(':') {
            Some((f, v)) => (f, Some(v)),
            None => (head, None),
        };
        let family = Family::parse(fam)?;
        let severity = sev
            .map(Severity::parse)
            .transpose()?
            .unwrap_or(Severity::Medium);
        let onset = match at {
            None if family == Family::JointOffset => Onset::Manipulation {
                delay_ticks: 3,
                not_before: 5,
            },
            None => Onset::Phase {
                phase: family.default_phase(),
                delay_ticks: 3,
                not_before: 5,
            },
            Some(a) => match a.parse::<u64>() {
                Ok(tick) => Onset::Tick { tick },
                Err(_) => {
                    let phase = match a {
                        "navigation" => Phase::Navigation,
                        "pre-contact" | "precontact" => Phase::PreContact,
                        "transport" => Phase::Transport,
                        "appliance" => Phase::ApplianceInteraction,
                        "manipulation" => {
                            return Ok(Perturbation {
                                family,
                                severity,
                                onset: Onset::Manipulation { delay_ticks: 3, not_before: 5 },
                                seed,
                            })
                        }
                        _ => anyhow::bail!(
                            "unknown onset `{a}`: give a tick number or a phase (navigation, pre-contact, transport, appliance, manipulation)"
                        ),
                    };
                    Onset::Phase {
                        phase,
                        delay_ticks: 3,
                        not_before: 5,
                    }
                }
            },
        };
        Ok(Perturbation {
            family,
            severity,
            onset,
            seed,
        })
    }

    /// Refuse families that act on the task object for tasks without one.
    pub fn check_applicable(&self, task: &super::tasks::TaskDef) -> anyhow::Result<()> {
        if self.family.needs_task_object() && !task.needs_object() {
            anyhow::bail!(
                "perturbation family {} acts on the task object, and task {} has none; use base-impulse, joint-offset or a benign family",
                self.family.as_str(),
                task.name
            );
        }
        Ok(())
    }

    pub fn label(&self) -> String {
        format!("{}:{}", self.family.as_str(), self.severity.as_str())
    }
}

/// Runtime state of a scheduled perturbation (part of the env snapshot).
#[derive(Clone, Debug, PartialEq)]
pub struct PerturbState {
    pub spec: Perturbation,
    pub onset_tick: Option<u64>,
    phase_entered: Option<u64>,
    /// applied wrench or torque active until this tick (exclusive)
    active_until: u64,
    /// camera offset for camera jitter, m (base frame)
    pub camera_offset: [f64; 3],
    applied: Applied,
}

#[derive(Clone, Debug, PartialEq)]
enum Applied {
    None,
    BodyForce {
        body: usize,
        force: [f64; 3],
    },
    /// `force` before tick `reverse_at`, then `−force` until the window ends: a push that the
    /// robot is brought back from (net displacement ≈ 0)
    BodyPushBack {
        body: usize,
        force: [f64; 3],
        reverse_at: u64,
    },
    JointTorque {
        dof: usize,
        torque: f64,
    },
}

impl PerturbState {
    pub fn new(spec: Perturbation) -> PerturbState {
        PerturbState {
            spec,
            onset_tick: None,
            phase_entered: None,
            active_until: 0,
            camera_offset: [0.0; 3],
            applied: Applied::None,
        }
    }

    /// Is a benign observation-level effect active at `tick`?
    pub fn observation_effect(&self, tick: u64) -> Option<Family> {
        let on = self.onset_tick?;
        let f = self.spec.family;
        (matches!(f, Family::CameraJitter | Family::BriefOcclusion) && tick >= on && tick < on + 10)
            .then_some(f)
    }

    /// Decide the onset and apply instantaneous effects. `phase` is the task phase now,
    /// `task_object` the object the task manipulates, `held` whether it is grasped.
    pub fn at_tick_start(
        &mut self,
        world: &KitchenWorld,
        data: &mut Data,
        tick: u64,
        phase: Phase,
        task_object: Option<&str>,
        held: bool,
    ) -> Option<KitchenEvent> {
        if self.onset_tick.is_some() {
            return None;
        }
        let due = match self.spec.onset {
            Onset::Tick { tick: t } => tick >= t,
            Onset::Manipulation {
                delay_ticks,
                not_before,
            } => {
                let manipulating = matches!(
                    phase,
                    Phase::PreContact | Phase::Transport | Phase::ApplianceInteraction
                );
                if manipulating && tick >= not_before && self.phase_entered.is_none() {
                    self.phase_entered = Some(tick);
                }
                self.phase_entered
                    .is_some_and(|t0| tick >= t0 + delay_ticks)
            }
            Onset::Phase {
                phase: p,
                delay_ticks,
                not_before,
            } => {
                if phase == p && tick >= not_before && self.phase_entered.is_none() {
                    self.phase_entered = Some(tick);
                }
                self.phase_entered
                    .is_some_and(|t0| tick >= t0 + delay_ticks)
            }
        };
        if !due {
            return None;
        }
        self.onset_tick = Some(tick);
        let mut rng = ChaCha8Rng::seed_from_u64(self.spec.seed ^ 0x7065_7274_7572_6221);
        let dir = rng.gen_range(0.0..std::f64::consts::TAU);
        let (dx, dy) = (dir.cos(), dir.sin());
        let sev = self.spec.severity;
        let robot = &world.robot;
        let obj = task_object
            .and_then(|n| world.object(n))
            .or_else(|| world.objects.first());
        match self.spec.family {
            Family::ObjectImpulse => {
                if let Some(o) = obj {
                    let dv = sev.scale(0.3, 0.8, 1.5);
                    let v = data.qvel_mut();
                    v[o.dadr] += dv * dx;
                    v[o.dadr + 1] += dv * dy;
                    v[o.dadr + 2] += 0.3 * dv;
                }
            }
            Family::BaseImpulse => {
                let f = sev.scale(450.0, 650.0, 900.0);
                self.applied = Applied::BodyForce {
                    body: robot.base_body.0,
                    force: [f * dx, f * dy, 0.0],
                };
                self.active_until = tick + 3;
            }
            Family::SmallDisplacement => {
                // 60 N for 0.1 s, then the same back: a transient displacement of a few
                // centimetres that returns (a one-way push, even at 60 N, failed 16 % of
                // open-loop expert replays, mostly door pulls, too many for a benign shift)
                self.applied = Applied::BodyPushBack {
                    body: robot.base_body.0,
                    force: [60.0 * dx, 60.0 * dy, 0.0],
                    reverse_at: tick + 1,
                };
                self.active_until = tick + 2;
            }
            Family::JointOffset => {
                let k = rng.gen_range(0..3);
                let torque =
                    sev.scale(80.0, 160.0, 260.0) * if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
                self.applied = Applied::JointTorque {
                    dof: robot.arm[k].dadr,
                    torque,
                };
                self.active_until = tick + sev.scale(10.0, 25.0, 40.0) as u64;
            }
            Family::MovedObject => {
                if let Some(o) = obj {
                    if !held {
                        let d = sev.scale(0.05, 0.12, 0.25);
                        let q = data.qpos_mut();
                        q[o.qadr] += d * dx;
                        q[o.qadr + 1] += d * dy;
                        q[o.qadr + 2] += 0.01;
                    }
                }
            }
            Family::GraspSlip => {
                if let Some(o) = obj {
                    let f = sev.scale(12.0, 30.0, 60.0);
                    self.applied = Applied::BodyForce {
                        body: o.body.0,
                        force: [0.3 * f * dx, 0.3 * f * dy, -f],
                    };
                    self.active_until = tick + 4;
                }
            }
            Family::CameraJitter => {
                let d = 0.04;
                self.camera_offset = [d * dx, d * dy, 0.5 * d];
            }
            Family::BriefOcclusion => {}
            Family::IrrelevantObject => {
                let other = world
                    .objects
                    .iter()
                    .find(|o| Some(o.name.as_str()) != task_object);
                if let Some(o) = other {
                    let q = data.qpos_mut();
                    q[o.qadr] += 0.08 * dx;
                    q[o.qadr + 1] += 0.08 * dy;
                    q[o.qadr + 2] += 0.005;
                }
            }
        }
        Some(KitchenEvent::PerturbationOnset {
            family: self.spec.family.as_str().to_string(),
            severity: self.spec.severity.as_str().to_string(),
            benign: self.spec.family.is_benign(),
        })
    }

    /// Keep applied forces on for their window (called before every physics substep).
    pub fn before_substep(&mut self, data: &mut Data, tick: u64) {
        let active = self.onset_tick.is_some() && tick < self.active_until;
        match self.applied {
            Applied::None => {}
            Applied::BodyForce { body, force } => {
                let x = data.xfrc_applied_mut();
                for i in 0..3 {
                    x[6 * body + i] = if active { force[i] } else { 0.0 };
                }
                if !active {
                    self.applied = Applied::None;
                }
            }
            Applied::BodyPushBack {
                body,
                force,
                reverse_at,
            } => {
                let sign = if tick < reverse_at { 1.0 } else { -1.0 };
                let x = data.xfrc_applied_mut();
                for i in 0..3 {
                    x[6 * body + i] = if active { sign * force[i] } else { 0.0 };
                }
                if !active {
                    self.applied = Applied::None;
                }
            }
            Applied::JointTorque { dof, torque } => {
                data.qfrc_applied_mut()[dof] = if active { torque } else { 0.0 };
                if !active {
                    self.applied = Applied::None;
                }
            }
        }
    }
}
