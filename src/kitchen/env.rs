//! The kitchen environment: one episode of one task in one kitchen. It maps normalised actions
//! to MuJoCo controls (base velocity, end-effector position by damped least squares on
//! `mj_jacSite`, hand pitch, wrist roll, gripper, torso), steps physics 20 times per 100 ms
//! tick, tracks the task, applies scheduled perturbations and builds observations.
//! Privileged state is reachable only through [`WorldView`], which the expert uses.

use std::sync::Arc;

use anyhow::{bail, Result};
use checkvla_obs::{action, Entity, EntityKind, Observation, Proprio, Seen};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::ik::dls_step;
use super::layout::{ArticulationKind, Pose2, RegionKind};
use super::perturb::{PerturbState, Perturbation};
use super::tasks::{BoundTask, InitOp, Phase, Place, Step, TaskDef, TaskState, WorldView};
use super::world::KitchenWorld;
use crate::mujoco::{BodyId, Data, Intrinsics, RayCamera, Snapshot};

/// Why an episode ended (or that it has not).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Status {
    Running,
    Success,
    Timeout,
    SimUnstable,
}

/// Something worth logging that happened during a tick.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum KitchenEvent {
    SubgoalDone {
        index: usize,
    },
    SubgoalRegressed {
        index: usize,
    },
    PerturbationOnset {
        family: String,
        severity: String,
        benign: bool,
    },
    GraspLost {
        object: String,
    },
    /// the task object came to be held between the finger pads (each new grasp)
    Grasped {
        object: String,
    },
    /// the held task object rose [`LIFT_M`] above where it was when this grasp began (once
    /// per grasp)
    Lifted {
        object: String,
    },
}

/// Height gain over the grasp point that counts a held object as lifted, m.
pub const LIFT_M: f64 = 0.05;

/// The categories the observation gives the articulated fixtures' handles, knobs and buttons
/// (`Entity::category` of a `FixturePart` that is not a region).
pub mod part_category {
    pub const DRAWER_HANDLE: &str = "drawer handle";
    pub const MICROWAVE_DOOR_HANDLE: &str = "microwave door handle";
    pub const CABINET_DOOR_HANDLE: &str = "cabinet door handle";
    pub const MICROWAVE_BUTTON: &str = "microwave button";
    pub const STOVE_KNOB: &str = "stove knob";
    /// Every one of them.
    pub const ALL: [&str; 5] = [
        DRAWER_HANDLE,
        MICROWAVE_DOOR_HANDLE,
        CABINET_DOOR_HANDLE,
        MICROWAVE_BUTTON,
        STOVE_KNOB,
    ];
}

/// The categories of the fixture regions the observation reports (`Entity::category` of a
/// `FixturePart` that holds objects: a counter top, a drawer's interior, ...).
pub mod region_category {
    pub const COUNTER: &str = "counter";
    pub const SINK: &str = "sink";
    pub const DRAWER: &str = "drawer";
    pub const CABINET: &str = "cabinet";
    pub const MICROWAVE: &str = "microwave";
    pub const STOVE: &str = "stove";
    pub const DINING_COUNTER: &str = "dining counter";
    /// Every one of them.
    pub const ALL: [&str; 7] = [
        COUNTER,
        SINK,
        DRAWER,
        CABINET,
        MICROWAVE,
        STOVE,
        DINING_COUNTER,
    ];
}

/// Controller gains and limits (documented defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvConfig {
    /// IK updates per tick (the arm's resolved-rate loop runs every `substeps / ik_updates`)
    pub ik_updates_per_tick: usize,
    /// fraction of the end-effector error corrected per IK update
    pub ik_gain: f64,
    /// DLS damping λ
    pub ik_damping: f64,
    /// how far the commanded joint targets may lead the measured joints, rad
    pub max_joint_lead_rad: f64,
    /// how far the end-effector target may lead the measured end effector, m
    pub max_target_lead_m: f64,
    /// jitter of the initial object and base placement per episode seed, m
    pub init_jitter_m: f64,
    /// jitter of the initial base position alone (each of x, y uniform in ±this, yaw in
    /// ±2 rad/m × this), m; unset: `init_jitter_m`. A wider start makes demonstrations differ
    /// in where the robot begins, not only in the kitchen.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub init_base_jitter_m: Option<f64>,
    /// initial torso lift uniform in [lo, hi], m (clamped to the joint's range); unset: the
    /// home lift (0.40 m)
    #[serde(skip_serializing_if = "Option::is_none")]
    pub init_torso_range_m: Option<[f64; 2]>,
    /// render depth images into observations (64x48 head, 32x24 wrist)
    pub depth_images: bool,
    /// feed the current subtask prompt (from the task's own sequencing) to the policy
    pub subtask_prompts: bool,
    /// rays of the planar range scan in observations (`Observation::range_scan`; 0: none).
    /// Left out of the resolved config when 0.
    #[serde(skip_serializing_if = "is_zero_usize")]
    pub range_scan_rays: usize,
    /// An articulation is seen when its handle or a point of its panel's face is (the panel's
    /// centre and four points towards its corners, as regions are probed); it is reported at
    /// its handle either way. Off, only the handle is probed: an open cabinet door stands
    /// beside the robot that starts at the cabinet, its handle 90° off the head camera's axis,
    /// out of view until the robot turns. A configuration written before this key existed
    /// ran with it off (`assets::env_differences` reads it so).
    pub articulation_panel_probes: bool,
}

/// `skip_serializing_if` for optional counts that are off at 0.
pub(crate) fn is_zero_usize(n: &usize) -> bool {
    *n == 0
}

/// Probe points of a box panel: its centre and four points at 0.6 of the way to the corners
/// of its mid-plane across its two longest half-axes (a thin door's face).
fn panel_probes(centre: [f64; 3], xmat: &[f64; 9], half: [f64; 3]) -> [[f64; 3]; 5] {
    let thin = (0..3)
        .min_by(|&i, &j| half[i].total_cmp(&half[j]))
        .unwrap_or(2);
    let (a, b) = match thin {
        0 => (1, 2),
        1 => (0, 2),
        _ => (0, 1),
    };
    let point = |sa: f64, sb: f64| {
        let mut local = [0.0; 3];
        local[a] = sa * 0.6 * half[a];
        local[b] = sb * 0.6 * half[b];
        let w = mat_vec(xmat, local);
        [centre[0] + w[0], centre[1] + w[1], centre[2] + w[2]]
    };
    [
        centre,
        point(1.0, 1.0),
        point(1.0, -1.0),
        point(-1.0, 1.0),
        point(-1.0, -1.0),
    ]
}

/// Geom groups that rays see: all but group 2, the robot's own links.
const NO_ROBOT_GEOMGROUP: Option<[u8; 6]> = Some([1, 1, 0, 1, 1, 1]);

impl Default for EnvConfig {
    fn default() -> Self {
        EnvConfig {
            ik_updates_per_tick: 4,
            ik_gain: 0.6,
            ik_damping: 0.05,
            max_joint_lead_rad: 0.35,
            max_target_lead_m: 0.12,
            init_jitter_m: 0.02,
            init_base_jitter_m: None,
            init_torso_range_m: None,
            depth_images: false,
            subtask_prompts: true,
            range_scan_rays: 0,
            articulation_panel_probes: true,
        }
    }
}

impl EnvConfig {
    /// The configuration a recorded `[env]` (a resolved config's section, a dataset
    /// manifest's record) stands for: its keys over the defaults, except that a record without
    /// `articulation_panel_probes` predates that key and ran with it off.
    pub fn from_recorded(mut v: serde_json::Value) -> Result<EnvConfig> {
        if let Some(m) = v.as_object_mut() {
            m.entry("articulation_panel_probes")
                .or_insert(serde_json::Value::Bool(false));
        }
        Ok(serde_json::from_value(v)?)
    }

    /// One line `env.key: {label} A, this run B` for each key on which `recorded` and this
    /// run's configuration differ ("unset" for an optional key left out).
    pub fn differences(&self, recorded: &EnvConfig, label: &str) -> Result<Vec<String>> {
        Ok(crate::config::key_differences(
            &serde_json::to_value(recorded)?,
            &serde_json::to_value(self)?,
            "env.",
            label,
            "unset",
        ))
    }

    /// Checks the fields a bad value of would panic or silently misbehave.
    pub fn validate(&self) -> Result<()> {
        let check = |name: &str, v: f64| -> Result<()> {
            if !(v.is_finite() && v >= 0.0) {
                bail!("env.{name} = {v}: must be a finite length >= 0 (m)");
            }
            Ok(())
        };
        check("init_jitter_m", self.init_jitter_m)?;
        if let Some(b) = self.init_base_jitter_m {
            check("init_base_jitter_m", b)?;
        }
        if let Some([lo, hi]) = self.init_torso_range_m {
            check("init_torso_range_m", lo)?;
            check("init_torso_range_m", hi)?;
            if lo > hi {
                bail!("env.init_torso_range_m = [{lo}, {hi}]: the lower end must not exceed the upper");
            }
        }
        use checkvla_obs::RANGE_SCAN_MAX_RAYS;
        if self.range_scan_rays > RANGE_SCAN_MAX_RAYS {
            bail!(
                "env.range_scan_rays = {}: at most {RANGE_SCAN_MAX_RAYS} rays (0 turns the scan off)",
                self.range_scan_rays
            );
        }
        Ok(())
    }
}

/// Commanded targets of the arm controller (the controller's own state).
#[derive(Clone, Debug, PartialEq)]
pub struct ArmTargets {
    pub ee_in_base: [f64; 3],
    pub hand_pitch: f64,
    pub wrist_roll: f64,
    pub gripper: f64,
    pub torso: f64,
    /// joint targets sent to the arm servos (shoulder_yaw, shoulder_pitch, elbow, wrist_pitch, wrist_roll)
    pub q_cmd: [f64; 5],
}

/// The current grasp of the task object: its height when the grasp began and whether it has
/// been lifted since.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GraspLift {
    pub start_z: f64,
    pub lifted: bool,
}

/// Exact episode snapshot: physics state plus everything the env keeps between ticks.
#[derive(Clone, Debug)]
pub struct EnvSnapshot {
    pub physics: Snapshot,
    pub tick: u64,
    pub targets: ArmTargets,
    pub task_state: TaskState,
    pub status: Status,
    pub perturb: Option<PerturbState>,
    /// the task object's grasp at the end of the last tick (None: not held)
    pub grasp: Option<GraspLift>,
    /// the pad-contact cache (contacts of the last step, which a restore cannot recompute)
    pub pad_touch: Vec<(BodyId, [f64; 2])>,
}

/// One episode.
pub struct KitchenEnv {
    pub world: Arc<KitchenWorld>,
    pub data: Data,
    pub task: BoundTask,
    pub task_state: TaskState,
    pub cfg: EnvConfig,
    pub tick: u64,
    pub status: Status,
    pub targets: ArmTargets,
    pub start_pose: Pose2,
    pub perturb: Option<PerturbState>,
    /// when set, the controls of every physics substep are appended here (benchmarks replay
    /// them through raw mj_step); not part of snapshots
    pub ctrl_log: Option<Vec<Vec<f64>>>,
    /// with `ctrl_log`: the physics state before the settling second (the replay's start)
    pub settle_start: Option<Snapshot>,
    head_cam: RayCamera,
    head_cam_rear: RayCamera,
    wrist_cam: RayCamera,
    jacp: Vec<f64>,
    jacr: Vec<f64>,
    /// the task object's grasp at the end of the last tick (None: not held)
    grasp: Option<GraspLift>,
    /// normal force of each finger pad on every non-robot body it touches, N (computed once
    /// per tick from the contacts of the last physics step; see [`KitchenEnv::pad_forces`])
    pad_touch: Vec<(BodyId, [f64; 2])>,
    warmstart_scratch: Vec<f64>,
}

fn rot2(yaw: f64, v: [f64; 2]) -> [f64; 2] {
    let (s, c) = yaw.sin_cos();
    [c * v[0] - s * v[1], s * v[0] + c * v[1]]
}

/// MuJoCo quaternion (w, x, y, z) for a rotation about z.
fn yaw_quat(yaw: f64) -> [f64; 4] {
    [(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()]
}

fn mat_t_vec(m: &[f64; 9], v: [f64; 3]) -> [f64; 3] {
    [
        m[0] * v[0] + m[3] * v[1] + m[6] * v[2],
        m[1] * v[0] + m[4] * v[1] + m[7] * v[2],
        m[2] * v[0] + m[5] * v[1] + m[8] * v[2],
    ]
}

fn mat_vec(m: &[f64; 9], v: [f64; 3]) -> [f64; 3] {
    [
        m[0] * v[0] + m[1] * v[1] + m[2] * v[2],
        m[3] * v[0] + m[4] * v[1] + m[5] * v[2],
        m[6] * v[0] + m[7] * v[1] + m[8] * v[2],
    ]
}

impl KitchenEnv {
    /// Start an episode of `task` in `world`; `episode_seed` fixes the initialisation jitter
    /// and the task object choice. Fails when the kitchen cannot host the task.
    pub fn new(
        world: Arc<KitchenWorld>,
        task: &TaskDef,
        episode_seed: u64,
        cfg: EnvConfig,
    ) -> Result<KitchenEnv> {
        Self::build(world, task, episode_seed, cfg, false)
    }

    /// [`KitchenEnv::new`] that also records every physics substep's controls from the start
    /// of the settling second on (`ctrl_log`) and the state the settling started from
    /// (`settle_start`): a benchmark replays exactly the episode's physics through raw mj_step.
    pub fn new_recording_ctrl(
        world: Arc<KitchenWorld>,
        task: &TaskDef,
        episode_seed: u64,
        cfg: EnvConfig,
    ) -> Result<KitchenEnv> {
        Self::build(world, task, episode_seed, cfg, true)
    }

    fn build(
        world: Arc<KitchenWorld>,
        task: &TaskDef,
        episode_seed: u64,
        cfg: EnvConfig,
        record_ctrl: bool,
    ) -> Result<KitchenEnv> {
        cfg.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(episode_seed ^ 0x656e_765f_696e_6974);
        let object = if task.needs_object() {
            let candidates: Vec<&super::layout::ObjectSpec> = world
                .spec
                .objects
                .iter()
                .filter(|o| task.objects.is_empty() || task.objects.contains(&o.category))
                .collect();
            if candidates.is_empty() {
                bail!(
                    "kitchen {} has no object that task {} can use (needs one of {:?})",
                    world.spec.seed,
                    task.name,
                    task.objects.iter().map(|c| c.as_str()).collect::<Vec<_>>()
                );
            }
            let o = candidates[rng.gen_range(0..candidates.len())];
            Some((o.name.clone(), o.category))
        } else {
            None
        };
        let bound = task.bind(&world.spec, object.as_ref().map(|(n, c)| (n.as_str(), *c)))?;
        let data = Data::new(&world.model)?;
        let nv = world.model.nv();
        let cam = |site| {
            RayCamera::new(
                site,
                // wide head camera (2:1, 100° vertical, ~134° horizontal): a station beside
                // the robot is in view without a search behaviour the expert does not have
                Intrinsics {
                    width_px: 96,
                    height_px: 48,
                    fovy_rad: 100f64.to_radians(),
                    max_range_m: 6.0,
                },
            )
        };
        // The visibility rays do not stop at the robot's own links (geom group 2): an arm in
        // front of the head camera would otherwise hide the counter or sink it works on (the
        // robot is masked out of the view, as a segmentation of the robot's own pixels does).
        let mut head_cam = cam(world.robot.head_cam);
        head_cam.exclude_body = Some(world.robot.base_body);
        head_cam.geomgroup = NO_ROBOT_GEOMGROUP;
        let mut head_cam_rear = head_cam.clone();
        head_cam_rear.site = world.robot.head_cam_rear;
        let mut wrist_cam = cam(world.robot.wrist_cam);
        wrist_cam.intrinsics = Intrinsics {
            width_px: 32,
            height_px: 24,
            fovy_rad: 80f64.to_radians(),
            max_range_m: 2.0,
        };
        wrist_cam.exclude_body = Some(world.robot.hand_body);
        wrist_cam.geomgroup = NO_ROBOT_GEOMGROUP;
        let mut env = KitchenEnv {
            task_state: TaskState::new(&bound),
            task: bound,
            data,
            cfg,
            tick: 0,
            status: Status::Running,
            targets: ArmTargets {
                ee_in_base: [0.0; 3],
                hand_pitch: 0.0,
                wrist_roll: 0.0,
                gripper: 1.0,
                torso: 0.0,
                q_cmd: [0.0; 5],
            },
            start_pose: Pose2 {
                x_m: 0.0,
                y_m: 0.0,
                yaw_rad: 0.0,
            },
            perturb: None,
            ctrl_log: record_ctrl.then(Vec::new),
            settle_start: None,
            head_cam,
            head_cam_rear,
            wrist_cam,
            jacp: vec![0.0; 3 * nv],
            jacr: vec![0.0; 3 * nv],
            grasp: None,
            pad_touch: Vec::new(),
            warmstart_scratch: Vec::new(),
            world,
        };
        env.initialise(task, &mut rng)?;
        Ok(env)
    }

    /// Schedule a perturbation for this episode (before or during it).
    pub fn set_perturbation(&mut self, p: Perturbation) {
        self.perturb = Some(PerturbState::new(p));
    }

    fn initialise(&mut self, task: &TaskDef, rng: &mut ChaCha8Rng) -> Result<()> {
        let w = Arc::clone(&self.world);
        let jitter = self.cfg.init_jitter_m;
        self.data.reset()?;
        // robot start pose
        let mut start = w.spec.robot.base_pose_in_world;
        for op in &task.init {
            if let InitOp::RobotAt(place) = op {
                start = super::tasks::station_for(&w.spec, *place)?.nav_pose_in_world;
            }
        }
        let bj = self.cfg.init_base_jitter_m.unwrap_or(jitter);
        start.x_m += rng.gen_range(-bj..=bj);
        start.y_m += rng.gen_range(-bj..=bj);
        start.yaw_rad += rng.gen_range(-2.0 * bj..=2.0 * bj);
        {
            let q = self.data.qpos_mut();
            q[w.robot.base_x.qadr] = start.x_m;
            q[w.robot.base_y.qadr] = start.y_m;
            q[w.robot.base_yaw.qadr] = start.yaw_rad;
        }
        if let Some([a, b]) = self.cfg.init_torso_range_m {
            let (lo, hi) = w.robot.torso.range.unwrap_or((0.0, 0.6));
            let z = rng.gen_range(a..=b).clamp(lo, hi);
            self.data.qpos_mut()[w.robot.torso.qadr] = z;
        }
        // fixtures
        for op in &task.init {
            if let InitOp::Open(fixture) = op {
                let st = w
                    .spec
                    .station_of_kind(fixture.station_kind())
                    .expect("bound");
                let a = st
                    .articulations
                    .iter()
                    .find(|a| a.kind == fixture.articulation_kind())
                    .expect("bound");
                let ids = w.articulation(&a.name).expect("resolved");
                self.data.qpos_mut()[ids.dof.qadr] = ids.range.1;
            }
        }
        // object placement: the task object moves to its start place; jitter for all objects
        for o in &w.objects {
            let q = self.data.qpos_mut();
            q[o.qadr] += rng.gen_range(-jitter..=jitter);
            q[o.qadr + 1] += rng.gen_range(-jitter..=jitter);
        }
        self.data.forward()?;
        if let Some(obj) = self.task.object.clone() {
            let from = task.steps.iter().find_map(|s| match s {
                Step::PickPlace { from, .. } => Some(*from),
                _ => None,
            });
            let at = task.init.iter().find_map(|i| match i {
                InitOp::ObjectAt(p) => Some(*p),
                _ => None,
            });
            let place = at.or(from).unwrap_or(Place::Counter);
            let first_dest = task.steps.iter().find_map(|s| match s {
                Step::PickPlace { to, .. } => Some(*to),
                _ => None,
            });
            self.place_object(&obj, place, first_dest, rng)?;
        }
        self.data.forward()?;
        self.start_pose = start;
        self.reset_targets();
        if self.ctrl_log.is_some() {
            self.settle_start = Some(self.data.snapshot());
        }
        // settle one simulated second with the controller holding the home posture
        for _ in 0..10 {
            self.apply_controls(&[0.0; action::DIM]);
            let r = self.run_substeps()?;
            if r {
                bail!(
                    "kitchen {} task {}: physics unstable while settling",
                    w.spec.seed,
                    self.task.name
                );
            }
        }
        self.reset_targets();
        self.tick = 0;
        self.task_state = TaskState::new(&self.task);
        self.refresh_pad_touch();
        Ok(())
    }

    /// Put `object` in a free spot of `place`: for counters, the counter nearest the first
    /// destination (so atomic tasks start within reach of their target), or when that one has
    /// no free spot, the next nearest.
    fn place_object(
        &mut self,
        object: &str,
        place: Place,
        dest: Option<Place>,
        rng: &mut ChaCha8Rng,
    ) -> Result<()> {
        let w = Arc::clone(&self.world);
        let oid = w.object(object).expect("task object").clone();
        let regions: Vec<String> = if place == Place::Counter {
            let anchor = dest
                .and_then(|d| super::tasks::station_for(&w.spec, d).ok())
                .map(|s| s.nav_pose_in_world)
                .unwrap_or(self.start_pose);
            let mut counters: Vec<(f64, String)> = w
                .spec
                .stations
                .iter()
                .flat_map(|s| s.regions.iter().map(move |r| (s, r)))
                .filter(|(_, r)| r.kind == RegionKind::CounterTop)
                .filter(|(s, _)| s.kind != super::layout::StationKind::Cabinet)
                .map(|(s, r)| {
                    let d = (s.nav_pose_in_world.x_m - anchor.x_m)
                        .hypot(s.nav_pose_in_world.y_m - anchor.y_m);
                    (d, r.name.clone())
                })
                .collect();
            // stable: equally distant counters keep their layout order
            counters.sort_by(|a, b| a.0.total_cmp(&b.0));
            if counters.is_empty() {
                bail!("kitchen {} has no counter", w.spec.seed);
            }
            counters.into_iter().map(|(_, n)| n).collect()
        } else {
            vec![super::tasks::region_for(&w.spec, place)?]
        };
        let mut found = None;
        for region_name in &regions {
            if let Some(p) = self.free_spot(object, region_name, place, dest, rng) {
                found = Some((region_name.clone(), p));
                break;
            }
        }
        let Some((region_name, p)) = found else {
            bail!(
                "no free spot for {object} in {} of kitchen {}",
                regions.join(" or "),
                w.spec.seed
            );
        };
        let spec_o = w.spec.object(object).expect("object");
        let z = p[2] + spec_o.shape.half_height_m() + 0.002;
        let q = self.data.qpos_mut();
        q[oid.qadr] = p[0];
        q[oid.qadr + 1] = p[1];
        q[oid.qadr + 2] = z;
        // objects stored inside a fixture start squared up with it (their station's heading
        // plus a little jitter); on open surfaces they keep their random heading
        let yaw = if matches!(place, Place::Microwave | Place::Cabinet | Place::Drawers) {
            w.spec
                .stations
                .iter()
                .find(|s| s.regions.iter().any(|rr| rr.name == region_name))
                .map_or(spec_o.yaw_rad, |s| {
                    s.world_from_station.yaw_rad + rng.gen_range(-0.15..=0.15)
                })
        } else {
            spec_o.yaw_rad
        };
        let yq = yaw_quat(yaw);
        q[oid.qadr + 3..oid.qadr + 7].copy_from_slice(&yq);
        let v = self.data.qvel_mut();
        v[oid.dadr..oid.dadr + 6].fill(0.0);
        Ok(())
    }

    /// A spot for `object` in `region_name` clear of the other objects (60 tries), or None.
    fn free_spot(
        &self,
        object: &str,
        region_name: &str,
        place: Place,
        dest: Option<Place>,
        rng: &mut ChaCha8Rng,
    ) -> Option<[f64; 3]> {
        let w = &self.world;
        let oid = w.object(object).expect("task object");
        let r = w.region(region_name).expect("resolved");
        let pos = self.data.xpos(r.body);
        let mat = self.data.xmat(r.body);
        let half = oid.half_size;
        // floor of the region in its body frame, objects stand upright
        let floor_z = r.center_in_body[2] - r.half_size_m[2];
        let z_in_body = if matches!(place, Place::Counter | Place::Dining | Place::Stove) {
            floor_z + 0.0
        } else {
            floor_z + 0.005
        };
        // candidate spots: front half of the region (reachable), away from other objects
        let others: Vec<[f64; 3]> = w
            .objects
            .iter()
            .filter(|o| o.name != object)
            .map(|o| self.data.xpos(o.body))
            .collect();
        // counter starts: the point of the counter nearest the destination (first candidates
        // step away from it), so the object and the destination fit in one head-camera view
        let fy_toward_dest = match (place, dest) {
            (Place::Counter, Some(d)) => super::tasks::station_for(&w.spec, d).ok().map(|st| {
                let a = st.world_from_station.apply([0.0; 3]);
                let local = mat_t_vec(&mat, [a[0] - pos[0], a[1] - pos[1], 0.0]);
                let span = (r.half_size_m[1] - half[1] - 0.03).max(1e-6);
                ((local[1] - r.center_in_body[1]) / span).clamp(-0.8, 0.8)
            }),
            _ => None,
        };
        let mut best = None;
        for attempt in 0..60 {
            let fx = if attempt == 0 {
                0.0
            } else {
                rng.gen_range(-0.6..=0.6)
            };
            let fy = match fy_toward_dest {
                Some(f) if attempt < 8 => f - f.signum() * 0.1 * attempt as f64,
                _ if attempt == 0 => 0.0,
                _ => rng.gen_range(-0.8..=0.8),
            };
            let mut local = [
                r.center_in_body[0] + fx * (r.half_size_m[0] - half[0] - 0.03).max(0.0),
                r.center_in_body[1] + fy * (r.half_size_m[1] - half[1] - 0.03).max(0.0),
                z_in_body,
            ];
            if matches!(place, Place::Counter | Place::Dining) {
                // keep counter objects within the front 30 cm
                local[0] = local[0].max(-0.30 + half[0]).min(-0.08 - half[0]);
            }
            let p = {
                let v = mat_vec(&mat, local);
                [pos[0] + v[0], pos[1] + v[1], pos[2] + v[2]]
            };
            let clear = others
                .iter()
                .all(|q| (q[0] - p[0]).hypot(q[1] - p[1]) > 0.12);
            if clear {
                best = Some(p);
                break;
            }
        }
        best
    }

    /// Targets equal to the measured state (no motion commanded).
    fn reset_targets(&mut self) {
        let w = &self.world;
        let q = self.data.qpos();
        let arm: Vec<f64> = w.robot.arm.iter().map(|d| q[d.qadr]).collect();
        let ee = self.ee_in_base();
        self.targets = ArmTargets {
            ee_in_base: ee,
            hand_pitch: arm[1] + arm[2] + arm[3],
            wrist_roll: arm[4],
            gripper: self.gripper_opening(),
            torso: q[w.robot.torso.qadr],
            q_cmd: [arm[0], arm[1], arm[2], arm[3], arm[4]],
        };
    }

    // ---- state in the robot's own frames ------------------------------------------------------

    pub fn base_pose(&self) -> Pose2 {
        let q = self.data.qpos();
        let r = &self.world.robot;
        Pose2 {
            x_m: q[r.base_x.qadr],
            y_m: q[r.base_y.qadr],
            yaw_rad: q[r.base_yaw.qadr],
        }
    }

    /// world point → base frame
    pub fn to_base(&self, p: [f64; 3]) -> [f64; 3] {
        self.base_pose().apply_inverse(p)
    }

    pub fn ee_world(&self) -> [f64; 3] {
        self.data.site_xpos(self.world.robot.ee_site)
    }

    pub fn ee_in_base(&self) -> [f64; 3] {
        self.to_base(self.ee_world())
    }

    /// finger opening in [0, 1]
    pub fn gripper_opening(&self) -> f64 {
        let q = self.data.qpos();
        let f = &self.world.robot.fingers;
        let max = super::robot::FINGER_MAX_M;
        (0.5 * (q[f[0].qadr] + q[f[1].qadr]) / max).clamp(0.0, 1.0)
    }

    pub fn hand_pitch(&self) -> f64 {
        let q = self.data.qpos();
        let a = &self.world.robot.arm;
        q[a[1].qadr] + q[a[2].qadr] + q[a[3].qadr]
    }

    /// Recompute the pad-contact cache from the current contacts (one pass, one
    /// `mj_contactForce` per pad contact).
    fn refresh_pad_touch(&mut self) {
        self.pad_touch.clear();
        let pads = self.world.robot.finger_pads;
        let m = Arc::clone(&self.world.model);
        let ncon = self.data.ncon();
        if ncon == 0 {
            return;
        }
        for (i, c) in self.data.contacts().iter().enumerate() {
            for (k, pad) in pads.iter().enumerate() {
                let other = if c.geom1 == *pad {
                    c.geom2
                } else if c.geom2 == *pad {
                    c.geom1
                } else {
                    continue;
                };
                let ob = m.geom_body(other);
                if self.world.robot.bodies.contains(&ob) {
                    continue;
                }
                let fz = self.data.contact_force(i).map_or(0.0, |w| w[0].abs());
                match self.pad_touch.iter_mut().find(|(b, _)| *b == ob) {
                    Some((_, f)) => f[k] += fz,
                    None => {
                        let mut f = [0.0; 2];
                        f[k] = fz;
                        self.pad_touch.push((ob, f));
                    }
                }
            }
        }
    }

    /// Whether the hand (palm, fingers or wrist) touches anything that is not the robot.
    pub fn hand_in_contact(&self) -> bool {
        let m = &self.world.model;
        let r = &self.world.robot;
        let fingers = [m.geom_body(r.finger_pads[0]), m.geom_body(r.finger_pads[1])];
        let hand = |b: BodyId| b == r.hand_body || b == r.wrist_body || fingers.contains(&b);
        self.data.contacts().iter().any(|c| {
            let (b1, b2) = (m.geom_body(c.geom1), m.geom_body(c.geom2));
            (hand(b1) && !r.bodies.contains(&b2)) || (hand(b2) && !r.bodies.contains(&b1))
        })
    }

    /// Normal force between each finger pad and `body`'s geoms (all non-robot bodies when
    /// None), N, at the last physics step.
    pub fn pad_forces(&self, body: Option<BodyId>) -> [f64; 2] {
        let mut f = [0.0; 2];
        for (b, g) in &self.pad_touch {
            if body.is_none_or(|want| want == *b) {
                f[0] += g[0];
                f[1] += g[1];
            }
        }
        f
    }

    fn object_grasped(&self, name: &str) -> bool {
        let Some(o) = self.world.object(name) else {
            return false;
        };
        let f = self.pad_forces(Some(o.body));
        f[0] > 0.5 && f[1] > 0.5
    }

    // ---- control --------------------------------------------------------------------------------

    /// Turn a normalised action into controller targets (held for the whole tick).
    fn apply_controls(&mut self, a: &[f32]) {
        use action::*;
        let a = |i: usize| a.get(i).copied().unwrap_or(0.0).clamp(-1.0, 1.0) as f64;
        let w = Arc::clone(&self.world);
        let pose = self.base_pose();
        let v = rot2(
            pose.yaw_rad,
            [a(0) * BASE_LIN_MPS as f64, a(1) * BASE_LIN_MPS as f64],
        );
        {
            let ctrl = self.data.ctrl_mut();
            ctrl[w.robot.act_base[0].0] = v[0];
            ctrl[w.robot.act_base[1].0] = v[1];
            ctrl[w.robot.act_base[2].0] = a(2) * BASE_YAW_RADPS as f64;
        }
        let t = &mut self.targets;
        let torso_range = w.robot.torso.range.unwrap_or((0.0, 0.6));
        let old_torso = t.torso;
        t.torso = (t.torso + a(9) * TORSO_STEP_M as f64).clamp(torso_range.0, torso_range.1);
        for i in 0..3 {
            t.ee_in_base[i] += a(3 + i) * EE_STEP_M as f64;
        }
        t.ee_in_base[2] += t.torso - old_torso;
        t.hand_pitch = (t.hand_pitch + a(6) * PITCH_STEP_RAD as f64).clamp(-1.65, 0.5);
        let roll_range = w.robot.arm[4].range.unwrap_or((-3.0, 3.0));
        t.wrist_roll =
            (t.wrist_roll + a(7) * ROLL_STEP_RAD as f64).clamp(roll_range.0, roll_range.1);
        t.gripper = 0.5 * (a(8) + 1.0);
        // anti-windup: the target may not run away from the measured end effector
        let ee = self.ee_in_base();
        let t = &mut self.targets;
        let d: Vec<f64> = (0..3).map(|i| t.ee_in_base[i] - ee[i]).collect();
        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        if n > self.cfg.max_target_lead_m {
            for i in 0..3 {
                t.ee_in_base[i] = ee[i] + d[i] * self.cfg.max_target_lead_m / n;
            }
        }
    }

    /// One resolved-rate IK update toward the end-effector target; writes servo targets.
    fn ik_update(&mut self) -> Result<()> {
        let w = Arc::clone(&self.world);
        let r = &w.robot;
        let nv = w.model.nv();
        self.data
            .jac_site_into(r.ee_site, &mut self.jacp, &mut self.jacr)?;
        let pose = self.base_pose();
        let tgt = pose.apply(self.targets.ee_in_base);
        let ee = self.ee_world();
        let g = self.cfg.ik_gain;
        let e = [
            (tgt[0] - ee[0]) * g,
            (tgt[1] - ee[1]) * g,
            (tgt[2] - ee[2]) * g,
        ];
        // columns: shoulder yaw, shoulder pitch and elbow with the wrist pitch slaved to keep the
        // hand pitch (a change δ of either pitch joint is compensated by −δ at the wrist)
        let wp = r.arm[3].dadr;
        let mut jp = vec![0.0; 3 * 3];
        for row in 0..3 {
            jp[row * 3] = self.jacp[row * nv + r.arm[0].dadr];
            jp[row * 3 + 1] = self.jacp[row * nv + r.arm[1].dadr] - self.jacp[row * nv + wp];
            jp[row * 3 + 2] = self.jacp[row * nv + r.arm[2].dadr] - self.jacp[row * nv + wp];
        }
        let jr = vec![0.0; 9];
        let dq = dls_step(
            &jp,
            &jr,
            3,
            &[0, 1, 2],
            [e[0], e[1], e[2], 0.0],
            [1.0, 1.0, 1.0, 0.0],
            self.cfg.ik_damping,
        );
        let q = self.data.qpos();
        let meas: Vec<f64> = r.arm.iter().map(|d| q[d.qadr]).collect();
        let lead = self.cfg.max_joint_lead_rad;
        let t = &mut self.targets;
        for k in 0..3 {
            let (lo, hi) = r.arm[k].range.unwrap_or((-3.0, 3.0));
            t.q_cmd[k] = (t.q_cmd[k] + dq[k])
                .clamp(meas[k] - lead, meas[k] + lead)
                .clamp(lo, hi);
        }
        let (lo, hi) = r.arm[3].range.unwrap_or((-2.0, 2.0));
        t.q_cmd[3] = (t.hand_pitch - t.q_cmd[1] - t.q_cmd[2]).clamp(lo, hi);
        t.q_cmd[4] = t.wrist_roll;
        let finger = super::robot::finger_target(t.gripper);
        let (q_cmd, torso) = (t.q_cmd, t.torso);
        let ctrl = self.data.ctrl_mut();
        for k in 0..5 {
            ctrl[r.act_arm[k].0] = q_cmd[k];
        }
        ctrl[r.act_torso.0] = torso;
        ctrl[r.act_fingers[0].0] = finger;
        ctrl[r.act_fingers[1].0] = finger;
        Ok(())
    }

    /// The physics of one tick; true if it became unstable.
    fn run_substeps(&mut self) -> Result<bool> {
        let n = self.world.substeps;
        let every = (n / self.cfg.ik_updates_per_tick.max(1)).max(1);
        for s in 0..n {
            if s % every == 0 {
                self.ik_update()?;
            }
            if let Some(p) = self.perturb.as_mut() {
                p.before_substep(&mut self.data, self.tick);
            }
            if let Some(log) = self.ctrl_log.as_mut() {
                log.push(self.data.ctrl().to_vec());
            }
            let r = self.data.step()?;
            if r.is_unstable() {
                return Ok(true);
            }
        }
        Ok(false)
    }

    /// mj_forward without disturbing the solver warm start (mj_forward overwrites it; the
    /// stepped one is what the next mj_step must start from).
    fn forward_keeping_warmstart(&mut self) -> Result<()> {
        self.warmstart_scratch.clear();
        self.warmstart_scratch
            .extend_from_slice(self.data.qacc_warmstart());
        self.data.forward()?;
        self.data
            .qacc_warmstart_mut()
            .copy_from_slice(&self.warmstart_scratch);
        Ok(())
    }

    /// Execute one 100 ms tick with `action` (normalised, M = 10).
    pub fn step(&mut self, a: &[f32]) -> Result<Vec<KitchenEvent>> {
        let mut events = Vec::new();
        if self.status != Status::Running {
            return Ok(events);
        }
        // Fresh kinematics for the controllers: after mj_step, positions-derived quantities
        // (site poses, Jacobians) lag one substep behind qpos, while after a restore they are
        // current. Recomputing them at every tick makes a restored episode replay
        // bit-identically. The controllers read poses and Jacobians only, and the next mj_step
        // recomputes everything else from the state, so kinematics suffice; a perturbation
        // still waiting for its onset reads contacts (grasp, phase), so it gets a full forward.
        let onset_pending = self
            .perturb
            .as_ref()
            .is_some_and(|p| p.onset_tick.is_none());
        if onset_pending {
            self.forward_keeping_warmstart()?;
        } else {
            self.data.kinematics()?;
        }
        if onset_pending {
            let phase = self.phase();
            let held = self
                .task
                .object
                .as_deref()
                .is_some_and(|o| self.object_grasped(o));
            let obj = self.task.object.clone();
            let world = Arc::clone(&self.world);
            let p = self.perturb.as_mut().expect("checked");
            if let Some(ev) = p.at_tick_start(
                &world,
                &mut self.data,
                self.tick,
                phase,
                obj.as_deref(),
                held,
            ) {
                // re-derive after a state change; an observation-only shift then leaves the
                // physics bit-identical
                self.forward_keeping_warmstart()?;
                events.push(ev);
            }
        }
        self.apply_controls(a);
        let unstable = self.run_substeps()?;
        self.refresh_pad_touch();
        self.tick += 1;
        if unstable {
            self.status = Status::SimUnstable;
            return Ok(events);
        }
        let task = self.task.clone();
        let mut ts = self.task_state.clone();
        let up = ts.update(&task, &*self, self.tick);
        self.task_state = ts;
        events.extend(
            up.done
                .iter()
                .map(|&i| KitchenEvent::SubgoalDone { index: i }),
        );
        events.extend(
            up.regressed
                .iter()
                .map(|&i| KitchenEvent::SubgoalRegressed { index: i }),
        );
        if let Some(obj) = &task.object {
            self.grasp = if self.object_grasped(obj) {
                let z = self.object_pos(obj)[2];
                let mut grasp = self.grasp.unwrap_or_else(|| {
                    events.push(KitchenEvent::Grasped {
                        object: obj.clone(),
                    });
                    GraspLift {
                        start_z: z,
                        lifted: false,
                    }
                });
                if !grasp.lifted && z >= grasp.start_z + LIFT_M {
                    grasp.lifted = true;
                    events.push(KitchenEvent::Lifted {
                        object: obj.clone(),
                    });
                }
                Some(grasp)
            } else {
                if self.grasp.is_some() {
                    events.push(KitchenEvent::GraspLost {
                        object: obj.clone(),
                    });
                }
                None
            };
        }
        if self.task_state.success(&task, &*self) {
            self.status = Status::Success;
        } else if self.tick >= task.horizon_ticks {
            self.status = Status::Timeout;
        }
        Ok(events)
    }

    /// One more tick after the episode ended (demonstrations record the expert finishing its
    /// last subgoal past the success): the physics, the tick and the task state advance as in
    /// [`Self::step`], and the status stays what it was. Returns false, with the status set to
    /// `SimUnstable`, when the physics diverged.
    pub fn step_past_end(&mut self, a: &[f32]) -> Result<bool> {
        let ended = self.status;
        self.status = Status::Running;
        let r = self.step(a);
        if self.status == Status::SimUnstable {
            return r.map(|_| false);
        }
        self.status = ended;
        r.map(|_| true)
    }

    /// The head camera (visibility of entities is decided by its rays).
    pub fn head_camera(&self) -> &RayCamera {
        &self.head_cam
    }

    pub fn phase(&self) -> Phase {
        self.task_state.phase(&self.task, &self.world.spec, self)
    }

    // ---- snapshots --------------------------------------------------------------------------------

    pub fn snapshot(&self) -> EnvSnapshot {
        EnvSnapshot {
            physics: self.data.snapshot(),
            tick: self.tick,
            targets: self.targets.clone(),
            task_state: self.task_state.clone(),
            status: self.status,
            perturb: self.perturb.clone(),
            grasp: self.grasp,
            pad_touch: self.pad_touch.clone(),
        }
    }

    pub fn restore(&mut self, s: &EnvSnapshot) -> Result<()> {
        self.data.restore(&s.physics)?;
        self.tick = s.tick;
        self.targets = s.targets.clone();
        self.task_state = s.task_state.clone();
        self.status = s.status;
        self.perturb = s.perturb.clone();
        self.grasp = s.grasp;
        self.pad_touch = s.pad_touch.clone();
        Ok(())
    }

    // ---- observation --------------------------------------------------------------------------------

    /// What the robot senses now. Built from cameras and proprioception only.
    pub fn observe(&self) -> Observation {
        let w = &self.world;
        let r = &w.robot;
        let q = self.data.qpos();
        let v = self.data.qvel();
        let pose = self.base_pose();
        let vb = rot2(-pose.yaw_rad, [v[r.base_x.dadr], v[r.base_y.dadr]]);
        let odom = {
            let p = self.start_pose.apply_inverse([pose.x_m, pose.y_m, 0.0]);
            [
                p[0] as f32,
                p[1] as f32,
                super::tasks::wrap(pose.yaw_rad - self.start_pose.yaw_rad) as f32,
            ]
        };
        let ee = self.ee_in_base();
        let grip = self.pad_forces(None);
        let proprio = Proprio {
            base_vel: [vb[0] as f32, vb[1] as f32, v[r.base_yaw.dadr] as f32],
            base_odom: odom,
            torso_m: q[r.torso.qadr] as f32,
            arm_q: r.arm.iter().map(|d| q[d.qadr] as f32).collect(),
            gripper: self.gripper_opening() as f32,
            ee_in_base: [ee[0] as f32, ee[1] as f32, ee[2] as f32],
            hand_pitch: self.hand_pitch() as f32,
            wrist_roll: q[r.arm[4].qadr] as f32,
            grip_force_n: (grip[0].min(grip[1])) as f32,
        };
        let mut entities = Vec::new();
        let effect = self
            .perturb
            .as_ref()
            .and_then(|p| p.observation_effect(self.tick));
        let occluded = effect == Some(super::perturb::Family::BriefOcclusion);
        let cam_offset = match effect {
            Some(super::perturb::Family::CameraJitter) => {
                self.perturb.as_ref().map_or([0.0; 3], |p| p.camera_offset)
            }
            _ => [0.0; 3],
        };
        // An entity is seen by a camera when any of its probe points is (the centre first;
        // regions add the corners of their top face, objects their top, so a basin below a rim
        // or a box half behind a door still counts when part of it is in view).
        let seen = |pts: &[[f64; 3]], body: Option<BodyId>| -> Option<Seen> {
            let head = |p: [f64; 3]| {
                self.head_cam.visible(&self.data, p, body, 0.02)
                    || self.head_cam_rear.visible(&self.data, p, body, 0.02)
            };
            let h = pts.iter().any(|&p| head(p));
            let wr = !occluded
                && pts
                    .iter()
                    .any(|&p| self.wrist_cam.visible(&self.data, p, body, 0.02));
            match (h, wr) {
                (true, true) => Some(Seen::Both),
                (true, false) => Some(Seen::Head),
                (false, true) => Some(Seen::Wrist),
                _ => None,
            }
        };
        let to_base_f = |p: [f64; 3]| {
            let b = pose.apply_inverse(p);
            [
                (b[0] + cam_offset[0]) as f32,
                (b[1] + cam_offset[1]) as f32,
                (b[2] + cam_offset[2]) as f32,
            ]
        };
        let forces_by_object: Vec<bool> = w
            .objects
            .iter()
            .map(|o| self.object_grasped(&o.name))
            .collect();
        for (o, &held) in w.objects.iter().zip(&forces_by_object) {
            let p = self.data.xpos(o.body);
            let top = [p[0], p[1], p[2] + 0.8 * o.half_size[2]];
            if let Some(s) = seen(&[p, top], Some(o.body)) {
                let m = self.data.xmat(o.body);
                let yaw = m[3].atan2(m[0]) - pose.yaw_rad;
                entities.push(Entity {
                    kind: EntityKind::Object,
                    category: o.category.clone(),
                    seen: s,
                    p_in_base: to_base_f(p),
                    yaw_in_base: super::tasks::wrap(yaw) as f32,
                    half_size: [
                        o.half_size[0] as f32,
                        o.half_size[1] as f32,
                        o.half_size[2] as f32,
                    ],
                    state: 0.0,
                    in_gripper: held,
                });
            }
        }
        for a in &w.articulations {
            let p = self.data.site_xpos(a.handle_site);
            let mut probes = vec![p];
            if self.cfg.articulation_panel_probes {
                if let Some(g) = a.panel_geom {
                    probes.extend(panel_probes(
                        self.data.geom_xpos(g),
                        &self.data.geom_xmat(g),
                        w.model.geom_size(g),
                    ));
                }
            }
            if let Some(s) = seen(&probes, Some(a.body)) {
                let qn = ((q[a.dof.qadr] - a.range.0) / (a.range.1 - a.range.0)).clamp(0.0, 1.0);
                let category = match a.kind {
                    ArticulationKind::Drawer => part_category::DRAWER_HANDLE,
                    ArticulationKind::Door if a.name.starts_with("microwave") => {
                        part_category::MICROWAVE_DOOR_HANDLE
                    }
                    ArticulationKind::Door => part_category::CABINET_DOOR_HANDLE,
                    ArticulationKind::Button => part_category::MICROWAVE_BUTTON,
                    ArticulationKind::Knob => part_category::STOVE_KNOB,
                };
                let m = self.data.xmat(a.body);
                entities.push(Entity {
                    kind: EntityKind::FixturePart,
                    category: category.to_string(),
                    seen: s,
                    p_in_base: to_base_f(p),
                    yaw_in_base: super::tasks::wrap(m[3].atan2(m[0]) - pose.yaw_rad) as f32,
                    half_size: [0.02, 0.06, 0.02],
                    state: qn as f32,
                    in_gripper: false,
                });
            }
        }
        for reg in &w.regions {
            let bp = self.data.xpos(reg.body);
            let bm = self.data.xmat(reg.body);
            let in_world = |q: [f64; 3]| {
                let c = mat_vec(&bm, q);
                [bp[0] + c[0], bp[1] + c[1], bp[2] + c[2]]
            };
            let (c, h) = (reg.center_in_body, reg.half_size_m);
            let p = in_world(c);
            let corner = |sx: f64, sy: f64| {
                in_world([
                    c[0] + sx * 0.6 * h[0],
                    c[1] + sy * 0.6 * h[1],
                    c[2] + 0.8 * h[2],
                ])
            };
            let probes = [
                p,
                corner(1.0, 1.0),
                corner(1.0, -1.0),
                corner(-1.0, 1.0),
                corner(-1.0, -1.0),
            ];
            if let Some(s) = seen(&probes, Some(reg.body)) {
                let kind = w.spec.region(&reg.name).map(|r| r.kind);
                let category = match kind {
                    Some(RegionKind::CounterTop) => region_category::COUNTER,
                    Some(RegionKind::SinkBasin) => region_category::SINK,
                    Some(RegionKind::DrawerInterior) => region_category::DRAWER,
                    Some(RegionKind::CabinetInterior) => region_category::CABINET,
                    Some(RegionKind::MicrowaveInterior) => region_category::MICROWAVE,
                    Some(RegionKind::StoveTop) => region_category::STOVE,
                    Some(RegionKind::DiningTop) => region_category::DINING_COUNTER,
                    None => "region",
                };
                entities.push(Entity {
                    kind: EntityKind::FixturePart,
                    category: category.to_string(),
                    seen: s,
                    p_in_base: to_base_f(p),
                    yaw_in_base: super::tasks::wrap(bm[3].atan2(bm[0]) - pose.yaw_rad) as f32,
                    half_size: [
                        reg.half_size_m[0] as f32,
                        reg.half_size_m[1] as f32,
                        reg.half_size_m[2] as f32,
                    ],
                    state: 0.0,
                    in_gripper: false,
                });
            }
        }
        let subtask = if self.cfg.subtask_prompts {
            self.task_state
                .current()
                .map(|i| self.task.subgoals[i].prompt.clone())
                .unwrap_or_default()
        } else {
            String::new()
        };
        let (head_depth, wrist_depth) = if self.cfg.depth_images {
            (
                Some(self.head_cam.depth_image(&self.data)),
                Some(self.wrist_cam.depth_image(&self.data)),
            )
        } else {
            (None, None)
        };
        let range_scan = (self.cfg.range_scan_rays > 0).then(|| self.range_scan());
        Observation {
            tick: self.tick,
            proprio,
            entities,
            instruction: self.task.instruction.clone(),
            subtask,
            head_depth,
            wrist_depth,
            range_scan,
        }
    }

    /// The planar range scan: `range_scan_rays` horizontal rays from the base centre at
    /// `RANGE_SCAN_HEIGHT_M`, ray i at base-frame heading 2πi/n, against everything but the
    /// robot's own links (geom group 2), capped at `RANGE_SCAN_MAX_M`.
    fn range_scan(&self) -> Vec<f32> {
        use checkvla_obs::{RANGE_SCAN_HEIGHT_M, RANGE_SCAN_MAX_M};
        let n = self.cfg.range_scan_rays;
        let pose = self.base_pose();
        let origin = [pose.x_m, pose.y_m, RANGE_SCAN_HEIGHT_M as f64];
        (0..n)
            .map(|i| {
                let a = pose.yaw_rad + std::f64::consts::TAU * i as f64 / n as f64;
                let dir = [a.cos(), a.sin(), 0.0];
                let hit = self.data.ray(
                    origin,
                    dir,
                    Some(self.world.robot.base_body),
                    NO_ROBOT_GEOMGROUP,
                    true,
                );
                hit.map_or(RANGE_SCAN_MAX_M, |(d, _)| (d as f32).min(RANGE_SCAN_MAX_M))
            })
            .collect()
    }
}

/// An object whose centre is below this height (metres) and in no region lies on the floor:
/// every fixture surface stands higher (the lowest, the bottom drawer's floor, above a plinth
/// of at least 0.34 m).
pub const FLOOR_WHEREABOUTS_M: f64 = 0.25;

impl KitchenEnv {
    /// Where `object` is now: `"held"` while the gripper holds it, else the first region of
    /// the kitchen (in the spec's order) that contains it with the task predicates' margin,
    /// else `"floor"` (its centre below [`FLOOR_WHEREABOUTS_M`]) or `"elsewhere"` (on a
    /// surface that is no region, outside a region's walls, in mid-air).
    pub fn object_whereabouts(&self, object: &str) -> String {
        if self.object_grasped(object) {
            return "held".into();
        }
        let p = self.object_pos(object);
        self.world
            .spec
            .regions()
            .find(|r| self.in_region(&r.name, p, super::tasks::REGION_MARGIN_M))
            .map_or_else(
                || {
                    if p[2] < FLOOR_WHEREABOUTS_M {
                        "floor".into()
                    } else {
                        "elsewhere".into()
                    }
                },
                |r| r.name.clone(),
            )
    }
}

impl WorldView for KitchenEnv {
    fn object_pos(&self, object: &str) -> [f64; 3] {
        self.world
            .object(object)
            .map(|o| self.data.xpos(o.body))
            .unwrap_or([f64::NAN; 3])
    }
    fn in_region(&self, region: &str, p: [f64; 3], margin_m: f64) -> bool {
        let Some(r) = self.world.region(region) else {
            return false;
        };
        let bp = self.data.xpos(r.body);
        let bm = self.data.xmat(r.body);
        let local = mat_t_vec(&bm, [p[0] - bp[0], p[1] - bp[1], p[2] - bp[2]]);
        super::layout::box_contains(r.center_in_body, r.half_size_m, local, margin_m)
    }
    fn articulation(&self, name: &str) -> f64 {
        let Some(a) = self.world.articulation(name) else {
            return f64::NAN;
        };
        ((self.data.qpos()[a.dof.qadr] - a.range.0) / (a.range.1 - a.range.0)).clamp(0.0, 1.0)
    }
    fn ee_pos(&self) -> [f64; 3] {
        self.ee_world()
    }
    fn grasped(&self, object: &str) -> bool {
        self.object_grasped(object)
    }
    fn base_pose(&self) -> Pose2 {
        KitchenEnv::base_pose(self)
    }
}
