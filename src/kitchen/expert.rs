//! The scripted expert: a privileged-state controller that solves every registry task in a
//! [`KitchenEnv`] by emitting the normalised 10-channel action each tick, with per-skill state
//! machines (drive, pick-place, drawer, door, knob, button) that re-grasp and re-plan after
//! their own slips and regressions. DART-style noise is injected by [`Expert::act_noisy`].
//! Not a policy: it reads simulator state the policy never sees.

use std::f64::consts::{FRAC_PI_2, PI};
use std::sync::Arc;

use anyhow::Result;
use checkvla_obs::action;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::env::{EnvConfig, KitchenEnv, Status};
use super::layout::{ArticulationKind, Pose2, RegionKind, Shape, Station, StationKind};
use super::tasks::{Step, TaskDef, WorldView};
use super::world::KitchenWorld;

/// Expert knobs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExpertConfig {
    /// top base speed as a fraction of the action scale (1 = `BASE_LIN_MPS`)
    pub base_speed: f64,
    /// re-grasp / re-plan attempts per subgoal before the expert gives up and idles
    pub max_retries: u32,
    /// print stage transitions to stderr
    pub trace: bool,
    /// Pick and place stances moved by up to this much (m) from the planned one, a fresh draw
    /// at every plan (see [`Expert::jittered_stance`]); 0 (the default) leaves them exact.
    /// Demonstrations with it show the arm reaching an object that is not where a perfect
    /// base approach would put it, so the policy must read the reach from the object's
    /// position instead of a constant.
    pub stance_jitter_m: f64,
    /// Seed of the stance jitter draws (the episode seed, so an episode stays reproducible).
    pub stance_seed: u64,
    /// Chunk-synchronised stances: with a period P > 0, a base that has arrived at a pick or
    /// place stance holds still until the next tick that is a multiple of P before the arm
    /// moves, so the reach always starts at the first tick of an open-loop chunk (P = the
    /// chunk length H), from a fresh observation of where the base actually stands. 0 (the
    /// default) goes on at once.
    pub stance_sync_period: u64,
    /// Chunk-synchronised stage switches: with a period P > 0, when a subgoal after the first
    /// becomes the current one (again, after a regression, too) at a tick that is not a
    /// multiple of P, the new subgoal's routine goes past its first stage (the hand freed:
    /// opened and backed off the fixture it was on) only from the next multiple of P, so in
    /// open-loop execution every stage of a composite starts with a fresh policy call under
    /// its own subtask prompt. Once the hand is free the expert holds still (no base or arm
    /// motion, the gripper kept) up to that tick. 0 (the default) goes on at once.
    pub subgoal_sync_period: u64,
    /// Of the articulations that satisfy a subgoal ("turn on the stove": any of its knobs),
    /// act on the one nearest the base when the routine starts ([`choose_articulation`]).
    /// false (the default) acts on the bound one, the station's first (the stove's +y-most
    /// knob in its own frame), as the shipped demonstrations do.
    pub nearest_articulation: bool,
}

impl Default for ExpertConfig {
    fn default() -> Self {
        ExpertConfig {
            base_speed: 1.0,
            max_retries: 6,
            trace: false,
            stance_jitter_m: 0.0,
            stance_seed: 0,
            nearest_articulation: false,
            stance_sync_period: 0,
            subgoal_sync_period: 0,
        }
    }
}

/// Largest stance jitter the expert accepts (m): beyond it the arm cannot make up the offset.
pub const MAX_STANCE_JITTER_M: f64 = 0.15;

/// An error that names the range unless `j` is a usable stance jitter.
pub fn check_stance_jitter(j: f64) -> Result<()> {
    if !(0.0..=MAX_STANCE_JITTER_M).contains(&j) {
        anyhow::bail!(
            "the stance jitter is {j} m: use a value in [0, {MAX_STANCE_JITTER_M}] (0 = exact stances)"
        );
    }
    Ok(())
}

/// How the hand holds an object: pointing down (open-top regions) or horizontal (enclosed
/// regions: microwave, cabinet).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GraspMode {
    TopDown,
    Side,
}

/// Stage of the current skill (one enum for all skills; each skill uses a subset).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// free the hand (open, back off) before a new skill
    Clear,
    Plan,
    Drive,
    PreGrasp,
    Approach,
    Close,
    Lift,
    PlanPlace,
    DrivePlace,
    PrePlace,
    Insert,
    Lower,
    Release,
    Retreat,
    /// articulated fixtures: the motion that moves the joint
    Actuate,
    /// doors: move the hand around the free edge to the face it will push
    GoAround,
    Push,
    Idle,
}

/// Desired arm state (base frame, absolute).
#[derive(Clone, Copy, Debug, PartialEq)]
struct ArmGoal {
    ee: [f64; 3],
    pitch: f64,
    roll: f64,
    /// −1 close … +1 open
    grip: f64,
    torso: f64,
}

/// The expert's plan memory for the current subgoal.
#[derive(Clone, Debug, Default)]
struct Mem {
    mode: Option<GraspMode>,
    base_goal: Option<Pose2>,
    /// approach heading of the hand in the world (side mode, drawers, doors, knob, button)
    approach_yaw: f64,
    /// desired gripper opening heading in the world (top-down); None: a round object, whose
    /// opening stands across the base's heading of the tick ([`opening_yaw`])
    open_yaw: Option<f64>,
    /// object centre at planning time
    obj_at_plan: [f64; 3],
    /// grasp point of the ee in the world
    grasp_ee: [f64; 3],
    /// placement target of the object centre in the world
    spot: [f64; 3],
    /// ee height above the object centre while held
    ee_above_obj: f64,
    /// height of the object bottom at the pre-place pose above the region floor
    preplace_clear: f64,
    region_floor_z: f64,
    /// fixture: joint value at the start of the actuation, sign of the wrist roll
    q_start: f64,
    roll_sign: f64,
    roll_start: f64,
    /// doors: phase of the multi-step routine (0 pull, 1 push)
    door_step: u8,
    /// doors: the stance beside the swing was clamped by more than 10 cm (a corner)
    door_cornered: bool,
    waypoints: Vec<[f64; 3]>,
    hold_ee: [f64; 3],
    /// doors going round: the hand (base frame) and the stage tick of the last progress check
    /// (cleared on every change of stage)
    round_probe: Option<([f64; 3], u64)>,
    lost_ticks: u32,
    /// side grasps: ee height (base frame) when the carry began
    carry_from_z: f64,
    /// clear: tick (of the stage) at which the fingers let go and the back-off began
    released_at: Option<u64>,
    /// clear: the hand is beside the base with its palm or wrist on something; it backs
    /// off toward the base's centre line
    clear_inward: bool,
    /// thin objects (straws): the grasp point frozen when the fingers start to close (world)
    close_ee: Option<[f64; 3]>,
    /// the articulation this routine acts on, fixed at its first tick: the subgoal's bound
    /// one, or with `ExpertConfig::nearest_articulation` the nearest of those that satisfy it
    /// ([`choose_articulation`])
    target: Option<String>,
}

/// Drive route state.
#[derive(Clone, Debug, Default)]
struct Route {
    goal: Option<Pose2>,
    points: Vec<Pose2>,
    /// the first point is a back-off point where the base turns to the goal heading before
    /// going on
    turn_first: bool,
    /// the last waypoint before the goal starts a straight approach past an open door: the
    /// base slows down and reaches it instead of cutting the corner
    exact_entry: bool,
    /// stall watch: best progress measure so far and ticks since it last improved
    best: f64,
    since_best: u32,
}

/// The scripted expert. Create one per episode; call [`Expert::act`] once per tick.
#[derive(Clone, Debug)]
pub struct Expert {
    pub cfg: ExpertConfig,
    subgoal: Option<usize>,
    stage: Stage,
    stage_ticks: u64,
    retries: u32,
    mem: Mem,
    route: Route,
    /// the stage changed during this tick (its tick counter starts at 0 next tick)
    fresh: bool,
    /// a cabinet door that swung or was swept back toward closed after it was opened, being
    /// opened again before the object bound for that cabinet is picked
    reopen: Option<String>,
    /// the base has arrived at the current pick or place stance and waits for the next
    /// synchronised tick ([`ExpertConfig::stance_sync_period`])
    at_stance: bool,
    /// the base pose at the latest synchronised tick (the latest chunk boundary)
    boundary_pose: Option<Pose2>,
    /// hold still before this tick: a stage switch waiting for the next synchronised tick
    /// ([`ExpertConfig::subgoal_sync_period`])
    hold_until: u64,
    /// before `hold_until`: the new subgoal's routine is still freeing the hand
    clearing: bool,
}

/// A standard normal draw (Box-Muller), from `rng` only.
fn std_normal(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.gen_range(f64::MIN_POSITIVE..1.0);
    let u2: f64 = rng.gen_range(0.0..1.0);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    (a + PI).rem_euclid(t) - PI
}

fn dist3(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

fn heading(yaw: f64) -> [f64; 3] {
    [yaw.cos(), yaw.sin(), 0.0]
}

fn scale(a: [f64; 3], k: f64) -> [f64; 3] {
    [a[0] * k, a[1] * k, a[2] * k]
}

fn mat_vec(m: &[f64; 9], v: [f64; 3]) -> [f64; 3] {
    [
        m[0] * v[0] + m[1] * v[1] + m[2] * v[2],
        m[3] * v[0] + m[4] * v[1] + m[5] * v[2],
        m[6] * v[0] + m[7] * v[1] + m[8] * v[2],
    ]
}

fn mat_t_vec(m: &[f64; 9], v: [f64; 3]) -> [f64; 3] {
    [
        m[0] * v[0] + m[3] * v[1] + m[6] * v[2],
        m[1] * v[0] + m[4] * v[1] + m[7] * v[2],
        m[2] * v[0] + m[5] * v[1] + m[8] * v[2],
    ]
}

/// Torso lift for an ee height: top-down keeps the shoulder ~0.25 m above the wrist; side
/// grasps keep it ~2 cm below the hand, so the forearm enters enclosures at a shallow slope.
fn torso_for(mode: GraspMode, ee_z: f64) -> f64 {
    match mode {
        GraspMode::TopDown => (ee_z - 0.335).clamp(0.0, 0.6),
        GraspMode::Side => (ee_z - 0.72).clamp(0.0, 0.6),
    }
}

/// Torso lift for a horizontal hand at a fixture (handles, knob, button): shoulder ~0.14 m
/// above the hand.
fn torso_fixture(ee_z: f64) -> f64 {
    (ee_z - 0.58).clamp(0.0, 0.6)
}

fn torso_for_push(mode: GraspMode, ee_z: f64) -> f64 {
    match mode {
        GraspMode::TopDown => torso_for(mode, ee_z),
        GraspMode::Side => torso_fixture(ee_z),
    }
}

/// Side grasps: horizontal distance from the shoulder axis to the grasp point (a fairly
/// extended arm keeps the forearm shallow).
const SIDE_REACH_M: f64 = 0.74;

/// Height of the object's centre above its support when resting upright.
fn rest_half_height(shape: &Shape) -> f64 {
    shape.half_height_m()
}

impl Expert {
    pub fn new(cfg: ExpertConfig) -> Expert {
        Expert {
            cfg,
            subgoal: None,
            stage: Stage::Clear,
            stage_ticks: 0,
            retries: 0,
            mem: Mem::default(),
            route: Route::default(),
            fresh: false,
            reopen: None,
            at_stance: false,
            boundary_pose: None,
            hold_until: 0,
            clearing: false,
        }
    }

    /// `b` moved by a draw of the stance jitter (unchanged when `stance_jitter_m` is 0):
    /// top-down grasps and releases up to the full jitter sideways and 0.6 of it along the
    /// heading; side grasps and releases, which enter enclosures along the approach line,
    /// 0.4 of it either way. The draw depends on the seed, the subgoal, the retry count and
    /// `salt` (pick or place), so a retry stands somewhere else.
    fn jittered_stance(&self, env: &KitchenEnv, b: Pose2, mode: GraspMode, salt: u64) -> Pose2 {
        let j = self.cfg.stance_jitter_m;
        if j <= 0.0 {
            return b;
        }
        let key = self
            .cfg
            .stance_seed
            .wrapping_mul(0x9e37_79b9_7f4a_7c15)
            .wrapping_add(self.subgoal.map_or(0, |s| s as u64 + 1) << 16)
            .wrapping_add((self.retries as u64) << 4)
            .wrapping_add(salt);
        let mut rng = ChaCha8Rng::seed_from_u64(key ^ 0x7374_616e_6365_6a74);
        let (along, side) = match mode {
            GraspMode::TopDown => (0.6 * j, j),
            GraspMode::Side => (0.4 * j, 0.4 * j),
        };
        let da = rng.gen_range(-along..=along);
        let ds = rng.gen_range(-side..=side);
        let h = heading(b.yaw_rad);
        let s = heading(b.yaw_rad + FRAC_PI_2);
        clamp_to_free(
            env,
            Pose2 {
                x_m: b.x_m + da * h[0] + ds * s[0],
                y_m: b.y_m + da * h[1] + ds * s[1],
                yaw_rad: b.yaw_rad,
            },
        )
    }

    /// The stage of the current skill (for logs and tests).
    pub fn stage(&self) -> Stage {
        self.stage
    }

    fn goto(&mut self, s: Stage) {
        if self.cfg.trace {
            eprintln!(
                "  [expert] subgoal {:?}: {:?} -> {:?} after {} ticks",
                self.subgoal, self.stage, s, self.stage_ticks
            );
        }
        self.stage = s;
        self.stage_ticks = 0;
        self.fresh = true;
        self.mem.round_probe = None;
        self.at_stance = false;
    }

    /// A drive to a pick or place stance has arrived (or timed out) this tick: true when the
    /// next stage may begin at the next tick. With [`ExpertConfig::stance_sync_period`] P > 0
    /// the base holds at the stance (the caller keeps driving to it) until the next tick is a
    /// multiple of P, unless it already stood there (within 2 cm and 0.03 rad) at the latest
    /// multiple of P: then the chunk that began there saw the stance, and the arm goes on.
    fn stance_reached(&mut self, env: &KitchenEnv, arrived: bool) -> bool {
        let p = self.cfg.stance_sync_period;
        if p == 0 {
            return arrived;
        }
        if arrived && !self.at_stance {
            let now = env.base_pose();
            let unmoved = self.boundary_pose.is_some_and(|b| {
                (b.x_m - now.x_m).hypot(b.y_m - now.y_m) < 0.02
                    && wrap(b.yaw_rad - now.yaw_rad).abs() < 0.03
            });
            if unmoved {
                return true;
            }
        }
        self.at_stance |= arrived;
        self.at_stance && (env.tick + 1) % p == 0
    }

    fn retry(&mut self, s: Stage) {
        self.retries += 1;
        if self.retries > self.cfg.max_retries {
            self.goto(Stage::Idle);
        } else {
            self.goto(s);
        }
    }

    /// Clean expert action and a noisy executed action: Gaussian noise of standard deviation
    /// `noise_std` (in normalised action units) on every channel but the gripper, clamped to
    /// [−1, 1]. Demonstrations record the clean action and execute the noisy one (DART).
    pub fn act_noisy(
        &mut self,
        env: &KitchenEnv,
        rng: &mut ChaCha8Rng,
        noise_std: f64,
    ) -> ([f32; action::DIM], [f32; action::DIM]) {
        let clean = self.act(env);
        let mut noisy = clean;
        if noise_std > 0.0 && noise_std.is_finite() {
            for (c, v) in noisy.iter_mut().enumerate() {
                if c == action::GRIPPER {
                    continue;
                }
                *v = (*v as f64 + noise_std * std_normal(rng)).clamp(-1.0, 1.0) as f32;
            }
        }
        (clean, noisy)
    }

    /// The expert action for the current tick.
    pub fn act(&mut self, env: &KitchenEnv) -> [f32; action::DIM] {
        let p = self.cfg.stance_sync_period;
        if p > 0 && env.tick % p == 0 {
            self.boundary_pose = Some(env.base_pose());
        }
        let cur = env.task_state.current();
        let prev = self.subgoal;
        if cur != prev {
            let q = self.cfg.subgoal_sync_period;
            self.subgoal = cur;
            self.begin_subgoal();
            self.clearing = false;
            self.hold_until = 0;
            if q > 0 && prev.is_some_and(|i| Some(i) < cur) {
                // a later stage begins at the next chunk boundary; until then only its
                // routine's first stage runs (the hand freed), then the expert holds
                self.hold_until = env.tick.div_ceil(q) * q;
                self.clearing = env.tick < self.hold_until;
            }
            if self.cfg.trace {
                eprintln!("[expert] tick {} subgoal {:?}", env.tick, cur);
            }
        }
        let Some(i) = cur else {
            return self.hold(env);
        };
        if env.tick < self.hold_until {
            if self.clearing {
                let a = self.act_subgoal(env, i);
                if self.stage == Stage::Clear {
                    return a;
                }
                // the hand is free: the routine starts over at the boundary, from what the
                // robot then observes
                self.clearing = false;
                self.begin_subgoal();
            }
            return self.hold(env);
        }
        self.act_subgoal(env, i)
    }

    /// A new current subgoal's routine, from its first stage.
    fn begin_subgoal(&mut self) {
        self.reopen = None;
        self.retries = 0;
        self.restart();
    }

    /// After the task has succeeded: what the last subgoal's controller does next. The
    /// success predicates hold before the expert's own targets are reached (a base within
    /// 15 cm of its goal, a drawer 95 % open), and the controller goes on to finish: the base
    /// settles on its goal pose, the drawer reaches its stop, the hand lets go and retreats.
    /// Demonstrations record this, so chunk targets that run past the success are real
    /// actions. Before any subgoal was acted on, the expert holds.
    pub fn act_past_success(&mut self, env: &KitchenEnv) -> [f32; action::DIM] {
        match self.subgoal {
            Some(i) => self.act_subgoal(env, i),
            None => self.hold(env),
        }
    }

    /// Start the current routine over from its first stage, with a fresh plan.
    fn restart(&mut self) {
        self.stage = Stage::Clear;
        self.stage_ticks = 0;
        self.mem = Mem::default();
        self.route = Route::default();
    }

    /// Before picking an object bound for a cabinet: the door of that cabinet if it has come
    /// back below [`REOPEN_BELOW`] of its range since it was opened (brushed by the hand or
    /// swept by the arm), so it is opened again first.
    fn door_to_reopen(&self, env: &KitchenEnv, i: usize) -> Option<String> {
        let sg = &env.task.subgoals[i];
        let Step::PickPlace { to, .. } = sg.step else {
            return None;
        };
        if to != super::tasks::Place::Cabinet
            || !matches!(self.stage, Stage::Clear | Stage::Plan | Stage::Drive)
            || env.task.object.as_deref().is_none_or(|o| env.grasped(o))
        {
            return None;
        }
        // only a door an earlier subgoal of this task opened
        let opened_earlier = |name: &str| {
            env.task.subgoals[..i].iter().any(|s| {
                matches!(s.step, Step::Articulate { open: true, .. })
                    && s.articulation.as_deref() == Some(name)
            })
        };
        let st = env.world.spec.station_of_region(sg.region.as_deref()?)?;
        st.articulations
            .iter()
            .find(|a| {
                a.kind == ArticulationKind::Door
                    && env.articulation(&a.name) < REOPEN_BELOW
                    && opened_earlier(&a.name)
            })
            .map(|a| a.name.clone())
    }

    /// One tick of subgoal `i`'s controller.
    fn act_subgoal(&mut self, env: &KitchenEnv, i: usize) -> [f32; action::DIM] {
        if self.reopen.is_none() {
            if let Some(name) = self.door_to_reopen(env, i) {
                if self.cfg.trace {
                    eprintln!(
                        "[expert] tick {}: {name} came back shut; opening it again",
                        env.tick
                    );
                }
                self.reopen = Some(name);
                self.restart();
                self.fresh = true;
            }
        }
        if let Some(name) = &self.reopen {
            if env.articulation(name) >= 0.95 {
                self.reopen = None;
                self.restart();
                self.fresh = true;
            }
        }
        let step = env.task.subgoals[i].step;
        let a = match (self.reopen.clone(), step) {
            (Some(door), _) => self.door_to(env, true, &door),
            (None, Step::Navigate { .. }) => self.navigate(env, i),
            (None, Step::PickPlace { .. }) => self.pick_place(env, i),
            (None, Step::Articulate { .. } | Step::Press { .. } | Step::TurnOn { .. }) => {
                let name = match &self.mem.target {
                    Some(n) => n.clone(),
                    None => {
                        let n = if self.cfg.nearest_articulation {
                            choose_articulation(env, i)
                        } else {
                            env.task.subgoals[i]
                                .articulation
                                .clone()
                                .unwrap_or_default()
                        };
                        self.mem.target = Some(n.clone());
                        n
                    }
                };
                match env.world.spec.articulation(&name).map(|a| a.kind) {
                    Some(ArticulationKind::Drawer) => self.drawer(env, i, &name),
                    Some(ArticulationKind::Door) => self.door(env, i, &name),
                    Some(ArticulationKind::Knob) => self.knob(env, &name),
                    Some(ArticulationKind::Button) => self.button(env, &name),
                    None => self.hold(env),
                }
            }
        };
        if self.fresh {
            self.fresh = false;
        } else {
            self.stage_ticks += 1;
        }
        a
    }

    // ---- low-level commands ------------------------------------------------------------------

    fn hold(&self, env: &KitchenEnv) -> [f32; action::DIM] {
        let mut a = [0.0f32; action::DIM];
        a[action::GRIPPER] = if env.targets.gripper > 0.5 { 1.0 } else { -1.0 };
        a
    }

    /// Arm channels toward `g` (absolute base-frame goal) at `speed` ∈ (0, 1] of the step limits.
    fn arm(&self, env: &KitchenEnv, g: &ArmGoal, speed: f64, a: &mut [f32; action::DIM]) {
        use action::*;
        let t = &env.targets;
        let ts = TORSO_STEP_M as f64;
        let a9 = ((g.torso - t.torso) / ts).clamp(-1.0, 1.0);
        let new_torso = (t.torso + a9 * ts).clamp(0.0, 0.6);
        let dz_torso = new_torso - t.torso;
        let mut d = [
            g.ee[0] - t.ee_in_base[0],
            g.ee[1] - t.ee_in_base[1],
            g.ee[2] - t.ee_in_base[2] - dz_torso,
        ];
        let step = EE_STEP_M as f64 * speed;
        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        if n > step {
            d = scale(d, step / n);
        }
        for i in 0..3 {
            a[3 + i] = (d[i] / EE_STEP_M as f64).clamp(-1.0, 1.0) as f32;
        }
        a[6] = ((g.pitch - t.hand_pitch) / PITCH_STEP_RAD as f64).clamp(-1.0, 1.0) as f32;
        a[7] = ((g.roll - t.wrist_roll) / ROLL_STEP_RAD as f64).clamp(-1.0, 1.0) as f32;
        a[8] = g.grip.clamp(-1.0, 1.0) as f32;
        a[9] = a9 as f32;
    }

    /// Base channels toward `goal` (P control, straight line); true when there.
    fn base_to(
        &self,
        env: &KitchenEnv,
        goal: Pose2,
        vmax: f64,
        a: &mut [f32; action::DIM],
    ) -> bool {
        use action::*;
        let p = env.base_pose();
        let e = [goal.x_m - p.x_m, goal.y_m - p.y_m];
        let dist = e[0].hypot(e[1]);
        let vmax = vmax * BASE_LIN_MPS as f64 * self.cfg.base_speed;
        let v = (2.0 * dist).min(vmax);
        let vw = if dist > 1e-9 {
            [e[0] / dist * v, e[1] / dist * v]
        } else {
            [0.0, 0.0]
        };
        let (s, c) = p.yaw_rad.sin_cos();
        let vb = [c * vw[0] + s * vw[1], -s * vw[0] + c * vw[1]];
        let eyaw = wrap(goal.yaw_rad - p.yaw_rad);
        let w = (2.5 * eyaw).clamp(-1.0, 1.0) * BASE_YAW_RADPS as f64;
        a[0] = (vb[0] / BASE_LIN_MPS as f64).clamp(-1.0, 1.0) as f32;
        a[1] = (vb[1] / BASE_LIN_MPS as f64).clamp(-1.0, 1.0) as f32;
        a[2] = (w / BASE_YAW_RADPS as f64).clamp(-1.0, 1.0) as f32;
        dist < 0.015 && eyaw.abs() < 0.03
    }

    /// Drive to `goal` through waypoints that keep clear of the stations (back off from the
    /// wall, cross the room, approach straight); true on arrival.
    fn drive(&mut self, env: &KitchenEnv, goal: Pose2, a: &mut [f32; action::DIM]) -> bool {
        if self.route.goal != Some(goal) {
            let (points, turn_first, exact_entry) = plan_route(env, goal);
            if self.cfg.trace {
                eprintln!("    route to {goal:?}: {points:?}");
            }
            self.route = Route {
                goal: Some(goal),
                points,
                turn_first,
                exact_entry,
                best: f64::INFINITY,
                since_best: 0,
            };
        }
        while self.route.points.len() > 1 {
            let p = env.base_pose();
            let w = self.route.points[0];
            let d = (w.x_m - p.x_m).hypot(w.y_m - p.y_m);
            let turned = wrap(goal.yaw_rad - p.yaw_rad).abs() < 0.1;
            let pass = if self.on_exact_entry() { 0.04 } else { 0.12 };
            if (!self.route.turn_first && d < pass) || (self.route.turn_first && d < 0.05 && turned)
            {
                self.route.points.remove(0);
                self.route.turn_first = false;
                // progress is measured to the next point from here on
                self.route.best = f64::INFINITY;
                self.route.since_best = 0;
            } else {
                break;
            }
        }
        let settled = self.watch_stall(env, goal);
        let w = self.route.points.first().copied().unwrap_or(goal);
        if self.route.points.len() > 1 {
            // through a waypoint at full speed, already turning toward the final heading
            let wp = Pose2 {
                yaw_rad: goal.yaw_rad,
                ..w
            };
            self.base_to(env, wp, 1.0, a);
            if self.on_exact_entry() {
                return false;
            }
            let p = env.base_pose();
            let e = [w.x_m - p.x_m, w.y_m - p.y_m];
            let d = e[0].hypot(e[1]).max(1e-9);
            // keep the speed up when passing the waypoint
            let vmax = self.cfg.base_speed;
            let (s, c) = p.yaw_rad.sin_cos();
            let vb = [c * e[0] / d + s * e[1] / d, -s * e[0] / d + c * e[1] / d];
            a[0] = (vb[0] * vmax).clamp(-1.0, 1.0) as f32;
            a[1] = (vb[1] * vmax).clamp(-1.0, 1.0) as f32;
            false
        } else {
            self.base_to(env, goal, 1.0, a) || settled
        }
    }

    /// The next waypoint starts an exact straight approach ([`Route::exact_entry`]).
    fn on_exact_entry(&self) -> bool {
        self.route.exact_entry && self.route.points.len() == 2
    }

    /// Stall recovery for [`Expert::drive`]: when neither the distance to the next point nor
    /// the heading error has improved for [`DRIVE_STALL_TICKS`] (the arm caught on a fixture
    /// while the base turns beside it), back off 0.35 m toward the middle of the room, turn to
    /// the goal heading there, and go on. A base that stalls within a few centimetres of the
    /// goal (a finger resting on a counter's edge) counts as arrived: returns true.
    fn watch_stall(&mut self, env: &KitchenEnv, goal: Pose2) -> bool {
        let p = env.base_pose();
        let w = self.route.points.first().copied().unwrap_or(goal);
        let m = (w.x_m - p.x_m).hypot(w.y_m - p.y_m) + 0.3 * wrap(goal.yaw_rad - p.yaw_rad).abs();
        if m < self.route.best - 0.01 {
            self.route.best = m;
            self.route.since_best = 0;
            return false;
        }
        self.route.since_best += 1;
        if self.route.since_best < DRIVE_STALL_TICKS {
            return false;
        }
        if m < 0.05 {
            return self.route.points.len() <= 1;
        }
        let back = back_off_point(env, goal.yaw_rad);
        if self.cfg.trace {
            eprintln!("    drive stalled at {p:?}: backing off to {back:?}");
        }
        self.route.points.insert(0, back);
        self.route.turn_first = true;
        self.route.best = f64::INFINITY;
        self.route.since_best = 0;
        false
    }

    /// Arm pose for driving. The folded arm's elbow rides about 0.4 m above the shoulder; with
    /// an upper-cabinet door open the torso goes down so the elbow passes under the door panel
    /// (bottom edge about 1.37 m) when the base crosses the door's swing.
    fn tuck(&self, env: &KitchenEnv, mode: GraspMode) -> ArmGoal {
        ArmGoal {
            ee: [0.36, 0.0, 1.02],
            pitch: match mode {
                GraspMode::TopDown => -FRAC_PI_2,
                GraspMode::Side => 0.0,
            },
            roll: 0.0,
            grip: if env.targets.gripper > 0.5 { 1.0 } else { -1.0 },
            torso: if upper_door_open(env) {
                TUCK_TORSO_UNDER_DOOR
            } else {
                0.4
            },
        }
    }

    /// ee within `tol_m` of `goal` (base frame), measured.
    fn ee_at(env: &KitchenEnv, goal: [f64; 3], tol_m: f64) -> bool {
        dist3(env.ee_in_base(), goal) < tol_m
    }

    /// Free the hand before a new skill: open (unless the task object is held and wanted),
    /// back off 10 cm; true when done.
    fn clear(&mut self, env: &KitchenEnv, keep_object: bool, a: &mut [f32; action::DIM]) -> bool {
        let held = env.task.object.as_deref().is_some_and(|o| env.grasped(o));
        if keep_object && held {
            return true;
        }
        let ee = env.ee_in_base();
        let touching = env.pad_forces(None).iter().any(|f| *f >= 0.1);
        if self.stage_ticks == 0 {
            self.mem.hold_ee = ee;
            self.mem.released_at = None;
            // a hand drawn in beside the base but still pressing on something with its palm
            // or wrist (the inside of a door it pushed open) is not clear of it: it backs off
            // toward the base's centre line, away from what it pressed on sideways
            self.mem.clear_inward = ee[0] < 0.45 && !touching && env.hand_in_contact();
        }
        let far = ee[0] < 0.45 && !touching && !self.mem.clear_inward;
        if far && self.stage_ticks == 0 {
            return true;
        }
        // open in place first: backing off with the fingers still closed on a handle drags
        // the fixture along (a just-closed drawer or door would open again)
        if self.mem.released_at.is_none() && (!touching || self.stage_ticks >= 8) {
            self.mem.released_at = Some(self.stage_ticks);
        }
        let h = self.mem.hold_ee;
        let goal = match self.mem.released_at {
            Some(_) if self.mem.clear_inward => {
                let n = h[0].hypot(h[1]).max(1e-9);
                [h[0] - 0.10 * h[0] / n, h[1] - 0.10 * h[1] / n, h[2] + 0.03]
            }
            Some(_) => [h[0] - 0.10, h[1], h[2] + 0.03],
            None => h,
        };
        let g = ArmGoal {
            ee: goal,
            pitch: env.targets.hand_pitch,
            roll: env.targets.wrist_roll,
            grip: 1.0,
            torso: env.targets.torso,
        };
        self.arm(env, &g, 0.6, a);
        let backing = self.stage_ticks - self.mem.released_at.unwrap_or(self.stage_ticks);
        self.mem.released_at.is_some()
            && self.stage_ticks >= 4
            && (Self::ee_at(env, g.ee, 0.03) || backing > 12)
    }

    // ---- navigation ----------------------------------------------------------------------------

    fn navigate(&mut self, env: &KitchenEnv, i: usize) -> [f32; action::DIM] {
        let mut a = [0.0f32; action::DIM];
        let Step::Navigate { to } = env.task.subgoals[i].step else {
            return a;
        };
        if self.stage == Stage::Clear {
            if self.clear(env, true, &mut a) {
                self.goto(Stage::Drive);
            }
            return a;
        }
        let Ok(st) = super::tasks::station_for(&env.world.spec, to) else {
            return self.hold(env);
        };
        let goal = st.nav_pose_in_world;
        let mode = GraspMode::TopDown;
        let g = self.tuck(env, mode);
        self.arm(env, &g, 1.0, &mut a);
        self.drive(env, goal, &mut a);
        a
    }

    // ---- pick and place --------------------------------------------------------------------------

    fn pick_place(&mut self, env: &KitchenEnv, i: usize) -> [f32; action::DIM] {
        let mut a = [0.0f32; action::DIM];
        let sg = &env.task.subgoals[i];
        let Step::PickPlace { from, to } = sg.step else {
            return a;
        };
        let Some(obj) = env.task.object.clone() else {
            return a;
        };
        let Some(region) = sg.region.clone() else {
            return a;
        };
        let w = Arc::clone(&env.world);
        let Some(oid) = w.object(&obj) else {
            return a;
        };
        let Some(ospec) = w.spec.object(&obj) else {
            return a;
        };
        let held = env.grasped(&obj);
        let o = env.object_pos(&obj);
        let enclosed = |p: super::tasks::Place| {
            matches!(
                p,
                super::tasks::Place::Microwave | super::tasks::Place::Cabinet
            )
        };
        let mode = if enclosed(from) || enclosed(to) {
            GraspMode::Side
        } else {
            GraspMode::TopDown
        };
        self.mem.mode = Some(mode);
        // straws: a top-down pinch across a 1 cm capsule lying on a slab
        let thin = mode == GraspMode::TopDown && matches!(ospec.shape, Shape::Capsule { .. });
        // the closed-hand command while the object is held
        let shut = if thin {
            finger_action(thin_radius(&ospec.shape) - THIN_PINCH_M)
        } else {
            -1.0
        };
        let pitch = match mode {
            GraspMode::TopDown => -FRAC_PI_2,
            GraspMode::Side => 0.0,
        };
        // lost the object while it should be held: re-plan the pick
        if matches!(
            self.stage,
            Stage::Lift
                | Stage::PlanPlace
                | Stage::DrivePlace
                | Stage::PrePlace
                | Stage::Insert
                | Stage::Lower
        ) {
            if held {
                self.mem.lost_ticks = 0;
            } else {
                self.mem.lost_ticks += 1;
                if self.mem.lost_ticks >= 3 {
                    self.mem.lost_ticks = 0;
                    self.retry(Stage::Clear);
                }
            }
        }
        match self.stage {
            Stage::Clear => {
                if self.clear(env, true, &mut a) {
                    self.goto(if held { Stage::PlanPlace } else { Stage::Plan });
                }
            }
            Stage::Plan => {
                let (base, approach) =
                    pick_pose(env, o, &ospec.shape, ospec.yaw_rad_now(env, oid.body), mode);
                let base = self.jittered_stance(env, base, mode, 1);
                self.mem.base_goal = Some(base);
                self.mem.approach_yaw = approach;
                self.mem.obj_at_plan = o;
                self.mem.open_yaw = opening_yaw(env, oid.body, &ospec.shape);
                let support = support_floor_z(env, o, &ospec.shape);
                let hh = rest_half_height(&ospec.shape);
                let gz = if thin {
                    thin_grasp_height(env, o, oid.body, support)
                } else {
                    grasp_height(mode, o[2], hh, support, &ospec.shape)
                };
                self.mem.grasp_ee = [o[0], o[1], gz];
                if self.cfg.trace {
                    eprintln!(
                        "    pick plan: {obj} {:?} at {:?} (base frame {:?}) mode {mode:?} base {base:?}",
                        ospec.shape,
                        o,
                        env.to_base(o)
                    );
                }
                self.goto(Stage::Drive);
            }
            Stage::Drive => {
                let base = self.mem.base_goal.expect("planned");
                let mut g = self.tuck(env, mode);
                g.grip = 1.0;
                let near = {
                    let p = env.base_pose();
                    (p.x_m - base.x_m).hypot(p.y_m - base.y_m) < 0.3
                };
                if near {
                    g.torso = torso_for(mode, self.mem.grasp_ee[2] + 0.1);
                }
                self.arm(env, &g, 1.0, &mut a);
                let arrived = self.drive(env, base, &mut a) || self.stage_ticks > 300;
                if self.stance_reached(env, arrived) {
                    self.goto(Stage::PreGrasp);
                }
            }
            Stage::PreGrasp | Stage::Approach | Stage::Close => {
                let base = self.mem.base_goal.expect("planned");
                self.base_to(env, base, 0.3, &mut a);
                // follow the object if it moved a little; re-plan if it moved a lot
                if dist3(o, self.mem.obj_at_plan) > 0.06 && !held {
                    self.retry(Stage::Plan);
                    return a;
                }
                let gp = {
                    let dz = self.mem.grasp_ee[2] - self.mem.obj_at_plan[2];
                    [o[0], o[1], o[2] + dz]
                };
                // side grasps of deep objects stop with the palm short of the near face: the
                // goal follows the object, so a palm touching it would chase it along the slab
                let gp = match mode {
                    GraspMode::Side => {
                        let depth = depth_along(
                            &ospec.shape,
                            ospec.yaw_rad_now(env, oid.body),
                            self.mem.approach_yaw,
                        );
                        let short = (depth + PALM_CLEARANCE_M - PALM_TO_EE_M).max(0.0);
                        add(gp, scale(heading(self.mem.approach_yaw), -short))
                    }
                    GraspMode::TopDown => gp,
                };
                // thin objects: never below the planned height (the pad tips would press the
                // straw into the slab), and frozen once the fingers close (a straw nudged by
                // the first pad must not drag the hand after it)
                let gp = if thin {
                    if self.stage == Stage::Close {
                        if self.stage_ticks == 0 || self.mem.close_ee.is_none() {
                            self.mem.close_ee = Some([gp[0], gp[1], self.mem.grasp_ee[2]]);
                        }
                        self.mem.close_ee.expect("set")
                    } else {
                        [gp[0], gp[1], self.mem.grasp_ee[2]]
                    }
                } else {
                    gp
                };
                let pre = match mode {
                    GraspMode::TopDown => add(gp, [0.0, 0.0, 0.12]),
                    GraspMode::Side => add(gp, scale(heading(self.mem.approach_yaw), -0.13)),
                };
                let roll = match mode {
                    GraspMode::TopDown => self.topdown_roll(
                        env,
                        self.mem
                            .open_yaw
                            .unwrap_or(env.base_pose().yaw_rad + FRAC_PI_2),
                    ),
                    GraspMode::Side => 0.0,
                };
                let torso = torso_for(mode, gp[2] + 0.1);
                let target = if self.stage == Stage::PreGrasp {
                    pre
                } else {
                    gp
                };
                let g = ArmGoal {
                    ee: env.to_base(target),
                    pitch,
                    roll,
                    grip: match self.stage {
                        Stage::Close if thin => thin_close_grip(&ospec.shape, self.stage_ticks),
                        Stage::Close => -1.0,
                        _ => 1.0,
                    },
                    torso,
                };
                let speed = match self.stage {
                    Stage::PreGrasp => 1.0,
                    // the last centimetres slowly: an overshoot of a few mm puts the pad tips
                    // on the slab
                    _ if thin && dist3(env.ee_in_base(), g.ee) < 0.03 => 0.15,
                    _ => 0.45,
                };
                self.arm(env, &g, speed, &mut a);
                match self.stage {
                    Stage::PreGrasp => {
                        let ok = Self::ee_at(env, g.ee, 0.02)
                            && (env.hand_pitch() - pitch).abs() < 0.08
                            && (env.targets.wrist_roll - roll).abs() < 0.05
                            && (env.targets.torso - torso).abs() < 0.01;
                        if ok || self.stage_ticks > 60 {
                            self.goto(Stage::Approach);
                        }
                    }
                    Stage::Approach => {
                        if self.cfg.trace && self.stage_ticks % 5 == 0 {
                            eprintln!(
                                "    approach: yaxis {:?} grip {:.3} ee {:?} goal {:?} obj {:?} pads {:?}",
                                {
                                    let m = env.data.site_xmat(env.world.robot.ee_site);
                                    [m[1], m[4], m[7]]
                                },
                                env.gripper_opening(),
                                env.ee_in_base(),
                                g.ee,
                                env.to_base(o),
                                env.pad_forces(None)
                            );
                        }
                        if Self::ee_at(env, g.ee, 0.008) || self.stage_ticks > 30 {
                            self.goto(Stage::Close);
                        }
                    }
                    _ => {
                        let settle = if thin { THIN_CLOSE_TICKS + 2 } else { 4 };
                        if held && self.stage_ticks >= settle {
                            let ee = env.ee_world();
                            self.mem.ee_above_obj = ee[2] - o[2];
                            self.mem.hold_ee = env.ee_in_base();
                            self.goto(Stage::Lift);
                        } else if self.stage_ticks > 14 {
                            self.retry(Stage::Plan);
                        }
                    }
                }
            }
            Stage::Lift => {
                let base = self.mem.base_goal.expect("planned");
                self.base_to(env, base, 0.3, &mut a);
                let lift = match mode {
                    GraspMode::TopDown => [0.0, 0.0, 0.15],
                    GraspMode::Side => {
                        let up = if from == super::tasks::Place::Microwave {
                            0.015
                        } else {
                            0.04
                        };
                        [-0.24, 0.0, up]
                    }
                };
                let goal = add(self.mem.hold_ee, lift);
                let g = ArmGoal {
                    ee: goal,
                    pitch,
                    roll: env.targets.wrist_roll,
                    grip: shut,
                    torso: env.targets.torso,
                };
                self.arm(env, &g, 0.6, &mut a);
                if Self::ee_at(env, goal, 0.02) || self.stage_ticks > 35 {
                    self.goto(Stage::PlanPlace);
                }
            }
            Stage::PlanPlace => {
                let Some((spot, floor_z, clear)) =
                    choose_spot(env, &region, &obj, &ospec.shape, mode)
                else {
                    self.goto(Stage::Idle);
                    return a;
                };
                self.mem.spot = spot;
                self.mem.region_floor_z = floor_z;
                self.mem.preplace_clear = clear;
                let (base, approach) = place_pose(env, &region, spot, mode);
                let base = self.jittered_stance(env, base, mode, 2);
                self.mem.base_goal = Some(base);
                self.mem.approach_yaw = approach;
                self.goto(Stage::DrivePlace);
                a[action::GRIPPER] = shut as f32;
            }
            Stage::DrivePlace => {
                let base = self.mem.base_goal.expect("planned");
                let hh = rest_half_height(&ospec.shape);
                let release_z = self.mem.region_floor_z + hh + 0.012 + self.ee_above(env, &obj);
                // side grasps carry at the height the hand has when the drive starts (fixed: a
                // height that followed the measured ee would ratchet up with the torso)
                if self.stage_ticks == 0 {
                    self.mem.carry_from_z = env.ee_in_base()[2].min(1.3);
                }
                let carry_z = match mode {
                    GraspMode::TopDown => (release_z + self.mem.preplace_clear).max(1.12),
                    GraspMode::Side => (release_z + 0.02).max(self.mem.carry_from_z),
                };
                // an open upper-cabinet door stands out into the room at the height of its
                // shelf: carry below its bottom edge until the base is nearly there
                let carry_z = {
                    let p = env.base_pose();
                    let far = (p.x_m - base.x_m).hypot(p.y_m - base.y_m) > 0.30;
                    if far && upper_door_open(env) {
                        carry_z.min(CARRY_UNDER_DOOR_M)
                    } else {
                        carry_z
                    }
                };
                // side grasps come out of enclosures: draw the hand in at a steady height
                // first (moving the torso meanwhile dips the hand onto the enclosure's floor)
                let drawn_in = mode == GraspMode::TopDown || env.ee_in_base()[0] < 0.5;
                let g = ArmGoal {
                    ee: [0.40, 0.0, carry_z],
                    pitch,
                    roll: env.targets.wrist_roll,
                    grip: shut,
                    torso: if drawn_in {
                        torso_for(mode, carry_z)
                    } else {
                        env.targets.torso
                    },
                };
                self.arm(env, &g, 0.8, &mut a);
                let arm_ok = Self::ee_at(env, g.ee, 0.08);
                if !arm_ok {
                    // lift the object before moving far
                    let p = env.base_pose();
                    let d = (p.x_m - base.x_m).hypot(p.y_m - base.y_m);
                    if d > 0.25 && self.stage_ticks < 25 {
                        self.base_to(env, p, 0.2, &mut a);
                        return a;
                    }
                }
                let arrived = self.drive(env, base, &mut a) || self.stage_ticks > 300;
                if self.stance_reached(env, arrived) {
                    self.goto(Stage::PrePlace);
                }
            }
            Stage::PrePlace | Stage::Insert | Stage::Lower => {
                let base = self.mem.base_goal.expect("planned");
                self.base_to(env, base, 0.3, &mut a);
                // thin objects: the depth of the lowest point below the centre (a straw tilts
                // about the pinch axis in the hand), and set down almost touching: a straw
                // dropped from 1 cm sinks through the 3 cm slab (soft contact against a 1 cm
                // capsule) and is lost inside it
                let (hh, gap) = if thin {
                    (thin_low_depth(env, oid.body, &ospec.shape), 0.0015)
                } else {
                    (rest_half_height(&ospec.shape), 0.012)
                };
                let above = self.ee_above(env, &obj);
                let ee_w = env.ee_world();
                // ee horizontal offset from the object centre (in-hand offset)
                let off = [ee_w[0] - o[0], ee_w[1] - o[1], 0.0];
                let release = {
                    let s = self.mem.spot;
                    [
                        s[0] + off[0],
                        s[1] + off[1],
                        self.mem.region_floor_z + hh + gap + above,
                    ]
                };
                let target = match (mode, self.stage) {
                    (GraspMode::TopDown, Stage::PrePlace) => {
                        add(release, [0.0, 0.0, self.mem.preplace_clear])
                    }
                    (GraspMode::TopDown, _) => release,
                    (GraspMode::Side, Stage::PrePlace) => add(
                        add(release, scale(heading(self.mem.approach_yaw), -0.2)),
                        [0.0, 0.0, 0.02],
                    ),
                    (GraspMode::Side, Stage::Insert) => add(release, [0.0, 0.0, 0.02]),
                    (GraspMode::Side, _) => release,
                };
                let g = ArmGoal {
                    ee: env.to_base(target),
                    pitch,
                    roll: env.targets.wrist_roll,
                    grip: shut,
                    torso: torso_for(mode, target[2]),
                };
                let speed = match self.stage {
                    Stage::PrePlace => 0.8,
                    _ if thin && dist3(env.ee_in_base(), g.ee) < 0.03 => 0.15,
                    _ => 0.4,
                };
                self.arm(env, &g, speed, &mut a);
                let tol = match self.stage {
                    Stage::Lower if thin => 0.003,
                    Stage::Lower => 0.01,
                    _ => 0.02,
                };
                let reached = Self::ee_at(env, g.ee, tol);
                let touch_gap = if thin { 0.003 } else { 0.006 };
                let touching =
                    self.stage == Stage::Lower && o[2] - hh - self.mem.region_floor_z < touch_gap;
                if reached || touching || self.stage_ticks > 50 {
                    let next = match (mode, self.stage) {
                        (GraspMode::Side, Stage::PrePlace) => Stage::Insert,
                        (_, Stage::PrePlace) | (_, Stage::Insert) => Stage::Lower,
                        _ => Stage::Release,
                    };
                    self.goto(next);
                }
            }
            Stage::Release => {
                let base = self.mem.base_goal.expect("planned");
                self.base_to(env, base, 0.3, &mut a);
                if self.stage_ticks == 0 {
                    self.mem.hold_ee = env.ee_in_base();
                }
                // hold still for a moment before letting go: an object released while the hand
                // still moves keeps the motion (balls roll on, out of the region)
                const SETTLE_TICKS: u64 = 3;
                let g = ArmGoal {
                    ee: self.mem.hold_ee,
                    pitch,
                    roll: env.targets.wrist_roll,
                    grip: if self.stage_ticks < SETTLE_TICKS {
                        shut
                    } else {
                        1.0
                    },
                    torso: env.targets.torso,
                };
                self.arm(env, &g, 0.5, &mut a);
                if self.stage_ticks >= SETTLE_TICKS + 5 && !held {
                    self.goto(Stage::Retreat);
                }
            }
            Stage::Retreat => {
                let base = self.mem.base_goal.expect("planned");
                self.base_to(env, base, 0.3, &mut a);
                let back = match mode {
                    GraspMode::TopDown => [0.0, 0.0, 0.16],
                    GraspMode::Side => [-0.22, 0.0, 0.01],
                };
                let goal = add(self.mem.hold_ee, back);
                let g = ArmGoal {
                    ee: goal,
                    pitch,
                    roll: env.targets.wrist_roll,
                    grip: 1.0,
                    torso: env.targets.torso,
                };
                self.arm(env, &g, 0.7, &mut a);
                if Self::ee_at(env, goal, 0.02) || self.stage_ticks > 30 {
                    // not in the region (dropped short, rolled away): pick it up again
                    let inside = env.in_region(&region, o, 0.0);
                    if !inside && !held {
                        self.retry(Stage::Plan);
                    } else {
                        self.goto(Stage::Idle);
                    }
                }
            }
            _ => {
                // idle: hold the arm away from the object; re-plan if the subgoal is not done
                let g = ArmGoal {
                    ee: env.targets.ee_in_base,
                    pitch: env.targets.hand_pitch,
                    roll: env.targets.wrist_roll,
                    grip: 1.0,
                    torso: env.targets.torso,
                };
                self.arm(env, &g, 0.5, &mut a);
                if self.stage_ticks > 20
                    && !env.in_region(&region, o, 0.005)
                    && self.retries < self.cfg.max_retries
                {
                    self.retry(Stage::Clear);
                }
            }
        }
        a
    }

    /// ee height above the held object's centre (measured now when held, else at grasp).
    fn ee_above(&self, env: &KitchenEnv, obj: &str) -> f64 {
        if env.grasped(obj) {
            env.ee_world()[2] - env.object_pos(obj)[2]
        } else {
            self.mem.ee_above_obj
        }
    }

    /// Wrist roll target that turns the (downward) gripper's opening to heading `open_yaw`.
    /// The opening is symmetric, so two rolls π apart serve; the turn is taken in
    /// [`checkvla_obs::wrap_grasp_turn`]'s range, which puts a quarter turn, the usual one, on one side.
    fn topdown_roll(&self, env: &KitchenEnv, open_yaw: f64) -> f64 {
        let m = env.data.site_xmat(env.world.robot.ee_site);
        let cur = m[4].atan2(m[1]);
        let q = env.data.qpos()[env.world.robot.arm[4].qadr];
        checkvla_obs::grasp_roll_target(cur, open_yaw, q)
    }

    // ---- drawers ---------------------------------------------------------------------------------

    fn drawer(&mut self, env: &KitchenEnv, i: usize, name: &str) -> [f32; action::DIM] {
        let mut a = [0.0f32; action::DIM];
        let Step::Articulate { open, .. } = env.task.subgoals[i].step else {
            return a;
        };
        let w = Arc::clone(&env.world);
        let (Some(ids), Some(spec_a)) = (w.articulation(name), w.spec.articulation(name)) else {
            return a;
        };
        let Some(st) = w.spec.station(&spec_a.station) else {
            return a;
        };
        let handle = env.data.site_xpos(ids.handle_site);
        let qn = env.articulation(name);
        let travel = ids.range.1 - ids.range.0;
        let face = st.nav_pose_in_world.yaw_rad;
        let out = heading(face + PI); // from the station toward the robot (drawer pull axis)
                                      // closing pushes the handle with the closed fist (fingertips ~3 cm ahead of the ee):
                                      // fingers closed around the handle jam against the closed stop and drag the drawer
                                      // open again when the hand lets go and backs off
        let grip_goal = |stage: Stage, handle: [f64; 3]| -> [f64; 3] {
            match stage {
                Stage::PreGrasp => add(handle, scale(out, 0.11)),
                _ if !open => add(handle, scale(out, 0.045)),
                _ => add(handle, scale(out, 0.004)),
            }
        };
        match self.stage {
            Stage::Clear => {
                if self.clear(env, false, &mut a) {
                    self.goto(Stage::Plan);
                }
            }
            Stage::Plan => {
                // base so that the handle is 0.62 m straight ahead
                let b = add(handle, scale(out, 0.62 + 0.0));
                let base = clamp_to_free(
                    env,
                    Pose2 {
                        x_m: b[0],
                        y_m: b[1],
                        yaw_rad: face,
                    },
                );
                self.mem.base_goal = Some(base);
                self.goto(Stage::Drive);
            }
            Stage::Drive => {
                let base = self.mem.base_goal.expect("planned");
                let mut g = self.tuck(env, GraspMode::Side);
                g.grip = 1.0;
                self.arm(env, &g, 1.0, &mut a);
                let arrived = self.drive(env, base, &mut a) || self.stage_ticks > 300;
                if self.stance_reached(env, arrived) {
                    self.goto(Stage::PreGrasp);
                }
            }
            Stage::PreGrasp | Stage::Approach | Stage::Close => {
                let base = self.mem.base_goal.expect("planned");
                self.base_to(env, base, 0.3, &mut a);
                let target = grip_goal(self.stage, handle);
                let g = ArmGoal {
                    ee: env.to_base(target),
                    pitch: 0.0,
                    roll: FRAC_PI_2,
                    grip: if self.stage == Stage::Close || !open {
                        -1.0
                    } else {
                        1.0
                    },
                    torso: torso_fixture(target[2]),
                };
                self.arm(
                    env,
                    &g,
                    if self.stage == Stage::PreGrasp {
                        1.0
                    } else {
                        0.4
                    },
                    &mut a,
                );
                match self.stage {
                    Stage::PreGrasp => {
                        if (Self::ee_at(env, g.ee, 0.015)
                            && (env.targets.wrist_roll - FRAC_PI_2).abs() < 0.05)
                            || self.stage_ticks > 60
                        {
                            self.goto(Stage::Approach);
                        }
                    }
                    Stage::Approach => {
                        if Self::ee_at(env, g.ee, 0.008) || self.stage_ticks > 30 {
                            if open {
                                self.goto(Stage::Close);
                            } else {
                                self.mem.q_start = qn;
                                self.mem.hold_ee = g.ee;
                                self.goto(Stage::Actuate);
                            }
                        }
                    }
                    _ => {
                        let f = env.pad_forces(Some(ids.body));
                        if f[0] > 0.5 && f[1] > 0.5 && self.stage_ticks >= 4 {
                            self.mem.q_start = qn;
                            self.mem.hold_ee = env.ee_in_base();
                            self.goto(Stage::Actuate);
                        } else if self.stage_ticks > 12 {
                            self.retry(Stage::Plan);
                        }
                    }
                }
            }
            Stage::Actuate => {
                // hold the arm, drive the base along the slide axis (closing: the fist pushes
                // the handle)
                let g = ArmGoal {
                    ee: self.mem.hold_ee,
                    pitch: 0.0,
                    roll: FRAC_PI_2,
                    grip: -1.0,
                    torso: env.targets.torso,
                };
                self.arm(env, &g, 0.5, &mut a);
                let want = if open { 1.0 } else { 0.0 };
                let remaining = (want - qn) * travel; // + opens (toward the robot)
                let p = env.base_pose();
                let target = add(
                    [p.x_m, p.y_m, 0.0],
                    scale(out, remaining + remaining.signum() * 0.02),
                );
                self.base_to(
                    env,
                    Pose2 {
                        x_m: target[0],
                        y_m: target[1],
                        yaw_rad: face,
                    },
                    0.35,
                    &mut a,
                );
                let f = env.pad_forces(Some(ids.body));
                let slipped = open && f[0] < 0.05 && f[1] < 0.05;
                let done = if open { qn >= 0.985 } else { qn <= 0.01 };
                if done || self.stage_ticks > 80 {
                    self.goto(Stage::Release);
                } else if slipped && self.stage_ticks > 3 {
                    self.retry(Stage::Plan);
                }
            }
            Stage::Release | Stage::Retreat => {
                if self.stage_ticks == 0 && self.stage == Stage::Release {
                    self.mem.hold_ee = env.ee_in_base();
                    let p = env.base_pose();
                    self.mem.base_goal = Some(p);
                }
                let base = self.mem.base_goal.expect("set");
                self.base_to(env, base, 0.3, &mut a);
                let goal = if self.stage == Stage::Release {
                    self.mem.hold_ee
                } else {
                    add(self.mem.hold_ee, [-0.12, 0.0, 0.0])
                };
                let g = ArmGoal {
                    ee: goal,
                    pitch: 0.0,
                    roll: FRAC_PI_2,
                    grip: 1.0,
                    torso: env.targets.torso,
                };
                self.arm(env, &g, 0.6, &mut a);
                if self.stage == Stage::Release && self.stage_ticks >= 4 {
                    self.goto(Stage::Retreat);
                } else if self.stage == Stage::Retreat
                    && (Self::ee_at(env, goal, 0.02) || self.stage_ticks > 20)
                {
                    self.goto(Stage::Idle);
                }
            }
            _ => {
                let done = if open { qn >= 0.95 } else { qn <= 0.05 };
                a = self.hold(env);
                if !done && self.stage_ticks > 5 {
                    self.retry(Stage::Plan);
                }
            }
        }
        a
    }

    // ---- hinged doors -------------------------------------------------------------------------

    /// World point of door-body coordinates `p_body` at hinge angle `q`.
    fn door_point(
        st: &Station,
        a: &super::layout::Articulation,
        q: f64,
        p_body: [f64; 3],
    ) -> [f64; 3] {
        st.world_from_station
            .apply(a.door_point_in_station(q, p_body))
    }

    fn door(&mut self, env: &KitchenEnv, i: usize, name: &str) -> [f32; action::DIM] {
        let Step::Articulate { open, .. } = env.task.subgoals[i].step else {
            return [0.0f32; action::DIM];
        };
        self.door_to(env, open, name)
    }

    /// The door routine toward open (`open`) or closed.
    fn door_to(&mut self, env: &KitchenEnv, open: bool, name: &str) -> [f32; action::DIM] {
        let mut a = [0.0f32; action::DIM];
        let w = Arc::clone(&env.world);
        let (Some(ids), Some(sa)) = (w.articulation(name), w.spec.articulation(name)) else {
            return a;
        };
        let Some(st) = w.spec.station(&sa.station) else {
            return a;
        };
        let q = env.data.qpos()[ids.dof.qadr];
        let qn = env.articulation(name);
        let (lo, hi) = ids.range;
        let s = -sa.hinge_side; // the door extends from the hinge toward s * y (body)
        let door_w = sa.size_m[1];
        let t = sa.size_m[0];
        let hz = sa.handle_in_body[2];
        let face = st.nav_pose_in_world.yaw_rad;
        // door-local working points
        let handle_b = [sa.handle_in_body[0] + 0.008, sa.handle_in_body[1], hz];
        let push_r = door_w - 0.07;
        let back_b = [-0.045, s * push_r, hz];
        // closing pushes nearer the hinge: the contact stays within reach of a base beside it
        let front_b = [t + 0.045, s * (0.5 * door_w).max(0.2), hz];
        let pull_to = 0.75;
        // low doors (the microwave) are closed reaching over their top edge with the hand
        // pointing down, from the free side (the hinge side may be a corner)
        let top = 0.5 * sa.size_m[2];
        let over = !open && door_top_z(st, sa) < LOW_DOOR_TOP_M;
        let over_b = [t + 0.045, s * push_r, top - 0.06];
        // cornered closing (the hinge side is blocked): the hand reaches round the free edge
        // and pushes near it, and the base follows that contact point at a fixed offset
        let tip_push_b = [t + 0.045, s * (door_w - 0.10), hz];
        let cornered_close = !open && !over && self.mem.door_cornered;
        let follow_base = |qq: f64| -> Pose2 {
            let c = st
                .world_from_station
                .apply_inverse(Self::door_point(st, sa, qq, tip_push_b));
            let bx = (c[0] + CORNER_PUSH_FORWARD_M).max(0.55);
            let by = c[1] + s * CORNER_PUSH_LATERAL_M;
            let bw = st.world_from_station.apply([bx, by, 0.0]);
            clamp_to_free(
                env,
                Pose2 {
                    x_m: bw[0],
                    y_m: bw[1],
                    yaw_rad: face,
                },
            )
        };
        let tangent_yaw = {
            let p0 = Self::door_point(st, sa, q, [0.0, 0.0, 0.0]);
            let p1 = Self::door_point(st, sa, q, [0.0, 1.0, 0.0]);
            (p1[1] - p0[1]).atan2(p1[0] - p0[0])
        };
        let (push_pitch, push_roll, push_mode) = if over {
            (
                -FRAC_PI_2,
                self.topdown_roll(env, tangent_yaw),
                GraspMode::TopDown,
            )
        } else {
            (0.0, 0.0, GraspMode::Side)
        };
        match self.stage {
            Stage::Clear => {
                if self.clear(env, false, &mut a) {
                    self.goto(Stage::Plan);
                }
            }
            Stage::Plan => {
                // stand beside the swing: toward the free edge to open, toward the hinge to close
                let hinge_y = sa.pos_in_station[1];
                let free_y = hinge_y + s * door_w;
                let (bx, by) = if open || over {
                    (0.55, hinge_y + s * (door_w + 0.12))
                } else {
                    (0.72, hinge_y - s * 0.24)
                };
                let _ = free_y;
                let bw = st.world_from_station.apply([bx - 0.0, by, 0.0]);
                let base = clamp_to_free(
                    env,
                    Pose2 {
                        x_m: bw[0],
                        y_m: bw[1],
                        yaw_rad: face,
                    },
                );
                if self.cfg.trace {
                    eprintln!(
                        "    door plan: station {:?} hinge {:?} base {:?} (wanted {:?}) front point {:?}",
                        st.world_from_station,
                        sa.pos_in_station,
                        base,
                        bw,
                        Self::door_point(st, sa, q, front_b)
                    );
                }
                self.mem.door_cornered = (base.x_m - bw[0]).hypot(base.y_m - bw[1]) > 0.10;
                let base = if !open && !over && self.mem.door_cornered {
                    follow_base(q)
                } else {
                    base
                };
                self.mem.base_goal = Some(base);
                self.mem.door_step = if open && qn < 0.35 { 0 } else { 1 };
                self.goto(Stage::Drive);
            }
            Stage::Drive => {
                let base = self.mem.base_goal.expect("planned");
                let mut g = self.tuck(env, GraspMode::Side);
                g.grip = 1.0;
                self.arm(env, &g, 1.0, &mut a);
                if self.drive(env, base, &mut a) || self.stage_ticks > 300 {
                    self.goto(if self.mem.door_step == 0 {
                        Stage::PreGrasp
                    } else {
                        Stage::GoAround
                    });
                }
            }
            Stage::PreGrasp | Stage::Approach | Stage::Close => {
                let base = self.mem.base_goal.expect("planned");
                self.base_to(env, base, 0.3, &mut a);
                let hp = Self::door_point(st, sa, q, handle_b);
                let n = {
                    let p0 = Self::door_point(st, sa, q, [0.0, 0.0, hz]);
                    let p1 = Self::door_point(st, sa, q, [1.0, 0.0, hz]);
                    [p1[0] - p0[0], p1[1] - p0[1], 0.0]
                };
                let target = if self.stage == Stage::PreGrasp {
                    add(hp, scale(n, 0.11))
                } else {
                    hp
                };
                let g = ArmGoal {
                    ee: env.to_base(target),
                    pitch: 0.0,
                    roll: 0.0,
                    grip: if self.stage == Stage::Close {
                        -1.0
                    } else {
                        1.0
                    },
                    torso: torso_fixture(target[2]),
                };
                self.arm(
                    env,
                    &g,
                    if self.stage == Stage::PreGrasp {
                        1.0
                    } else {
                        0.4
                    },
                    &mut a,
                );
                match self.stage {
                    Stage::PreGrasp => {
                        if Self::ee_at(env, g.ee, 0.015) || self.stage_ticks > 60 {
                            self.goto(Stage::Approach);
                        }
                    }
                    Stage::Approach => {
                        if Self::ee_at(env, g.ee, 0.008) || self.stage_ticks > 30 {
                            self.goto(Stage::Close);
                        }
                    }
                    _ => {
                        let f = env.pad_forces(Some(ids.body));
                        if self.cfg.trace && self.stage_ticks == 10 {
                            eprintln!(
                                "    door grasp: ee {:?} goal {:?} pads {:?} all {:?} q {q:.3}",
                                env.ee_in_base(),
                                g.ee,
                                f,
                                env.pad_forces(None)
                            );
                        }
                        if f[0] > 0.3 && f[1] > 0.3 && self.stage_ticks >= 4 {
                            self.goto(Stage::Actuate);
                        } else if self.stage_ticks > 12 {
                            self.retry(Stage::Plan);
                        }
                    }
                }
            }
            Stage::Actuate => {
                // pull the handle along its arc to `pull_to`
                let mut base = self.mem.base_goal.expect("planned");
                if self.stage_ticks == 0 {
                    self.mem.q_start = q;
                }
                if self.mem.door_cornered {
                    // cornered: the base stands in front of the swing and backs away with the
                    // handle, so the arm keeps its reach while the door comes toward it
                    let h0 = Self::door_point(st, sa, self.mem.q_start, handle_b);
                    let h = Self::door_point(st, sa, q, handle_b);
                    base.x_m += h[0] - h0[0];
                    base.y_m += h[1] - h0[1];
                    base = clamp_to_free(env, base);
                }
                self.base_to(env, base, 0.3, &mut a);
                let qc = (q + 0.12).min(pull_to + 0.05);
                let target = Self::door_point(st, sa, qc, handle_b);
                let g = ArmGoal {
                    ee: env.to_base(target),
                    pitch: 0.0,
                    roll: 0.0,
                    grip: -1.0,
                    torso: torso_fixture(target[2]),
                };
                self.arm(env, &g, 0.5, &mut a);
                let f = env.pad_forces(Some(ids.body));
                // pulled far enough, too long, or the handle slipped out of the fingers
                let lost = f[0] < 0.05 && f[1] < 0.05 && self.stage_ticks > 3;
                if q >= pull_to || self.stage_ticks > 60 || lost {
                    // a cornered base goes round and pushes from where the pull left it, but
                    // no more than CORNER_PULL_KEEP_M from its stance (farther back, the points
                    // behind the free edge are out of reach)
                    let b0 = self.mem.base_goal.expect("planned");
                    let (dx, dy) = (base.x_m - b0.x_m, base.y_m - b0.y_m);
                    let k = (CORNER_PULL_KEEP_M / dx.hypot(dy).max(1e-9)).min(1.0);
                    self.mem.base_goal = Some(Pose2 {
                        x_m: b0.x_m + k * dx,
                        y_m: b0.y_m + k * dy,
                        ..base
                    });
                    self.mem.door_step = 1;
                    self.mem.hold_ee = env.ee_in_base();
                    self.goto(Stage::Release);
                }
            }
            Stage::Release => {
                let base = self.mem.base_goal.expect("planned");
                self.base_to(env, base, 0.3, &mut a);
                let g = ArmGoal {
                    ee: self.mem.hold_ee,
                    pitch: 0.0,
                    roll: 0.0,
                    grip: 1.0,
                    torso: env.targets.torso,
                };
                self.arm(env, &g, 0.5, &mut a);
                if self.stage_ticks >= 4 {
                    self.mem.waypoints.clear();
                    if open && !door_gap(sa, q) {
                        // the handle slipped early and the door swung back: pull again
                        self.mem.door_step = 0;
                        self.retry(Stage::PreGrasp);
                    } else {
                        self.goto(Stage::GoAround);
                    }
                }
            }
            Stage::GoAround => {
                // waypoints (door-local, at the current angle): out in front of the door, past
                // its free edge, to the face to push
                let mut base = self.mem.base_goal.expect("planned");
                if cornered_close && self.mem.door_step <= 2 {
                    // stand back while the hand crosses beyond the free edge, which at full
                    // opening sticks out to the base's front
                    base.x_m -= CORNER_CROSS_BACK_M * face.cos();
                    base.y_m -= CORNER_CROSS_BACK_M * face.sin();
                    base = clamp_to_free(env, base);
                }
                self.base_to(env, base, 0.3, &mut a);
                let pts_b: Vec<[f64; 3]> = if open {
                    vec![
                        [t + 0.14, s * (push_r - 0.05), hz],
                        [t + 0.14, s * (door_w + 0.10), hz],
                        [-0.10, s * (door_w + 0.10), hz],
                        [back_b[0] - 0.04, back_b[1], hz],
                    ]
                } else if cornered_close {
                    // cross the door's plane well beyond its free edge, then slide in along
                    // the front face
                    vec![
                        [-0.08, s * (door_w + 0.15), hz],
                        [t + 0.10, s * (door_w + 0.10), hz],
                        [t + 0.10, s * (door_w - 0.08), hz],
                        [tip_push_b[0] - 0.015, tip_push_b[1], hz],
                    ]
                } else if over {
                    vec![
                        [-0.12, over_b[1], top + 0.10],
                        [over_b[0], over_b[1], top + 0.10],
                        over_b,
                    ]
                } else {
                    vec![
                        [front_b[0] + 0.12, front_b[1], hz],
                        [front_b[0] + 0.02, front_b[1], hz],
                    ]
                };
                let k = (self.mem.door_step as usize).saturating_sub(1);
                let k = k.min(pts_b.len() - 1);
                if open && k < 2 && !door_gap(sa, q) {
                    // knocked shut on the way round the free edge: pull it open again
                    self.mem.door_step = 0;
                    self.retry(Stage::PreGrasp);
                    return self.hold(env);
                }
                let target = Self::door_point(st, sa, q, pts_b[k]);
                let g = ArmGoal {
                    ee: env.to_base(target),
                    pitch: push_pitch,
                    roll: push_roll,
                    grip: -1.0,
                    torso: torso_for_push(push_mode, target[2]),
                };
                self.arm(env, &g, 0.8, &mut a);
                // a hand that has stopped short of its waypoint (out of reach) or that drives
                // the door on ahead of it while the arm turns the base (wedged against the
                // panel) moves on to the next waypoint instead of pressing on
                let ee = env.ee_in_base();
                let probe = *self.mem.round_probe.get_or_insert((ee, self.stage_ticks));
                let mut stuck = false;
                if self.stage_ticks >= probe.1 + ROUND_PROBE_TICKS {
                    let turned =
                        wrap(env.base_pose().yaw_rad - base.yaw_rad).abs() > ROUND_TURN_RAD;
                    stuck = turned || dist3(ee, probe.0) < ROUND_STALL_M;
                    self.mem.round_probe = Some((ee, self.stage_ticks));
                }
                if Self::ee_at(env, g.ee, 0.03) || self.stage_ticks > 40 || stuck {
                    self.mem.round_probe = None;
                    if k + 1 >= pts_b.len() {
                        self.mem.door_step = 1;
                        self.goto(Stage::Push);
                    } else {
                        self.mem.door_step += 1;
                        self.stage_ticks = 0;
                    }
                }
            }
            Stage::Push => {
                let mut base = self.mem.base_goal.expect("planned");
                if cornered_close {
                    base = follow_base(q);
                } else if !open && !over {
                    // step in as the door closes (the contact point recedes toward the front)
                    let k = 0.28 * (1.0 - (q - lo) / (hi - lo)).clamp(0.0, 1.0);
                    base.x_m += k * face.cos();
                    base.y_m += k * face.sin();
                    base = clamp_to_free(env, base);
                }
                self.base_to(env, base, 0.3, &mut a);
                let (qc, pb) = if open {
                    ((q + 0.15).min(hi + 0.1), back_b)
                } else if cornered_close {
                    ((q - 0.15).max(lo - 0.1), tip_push_b)
                } else if over {
                    ((q - 0.15).max(lo - 0.1), over_b)
                } else {
                    ((q - 0.15).max(lo - 0.1), front_b)
                };
                let target = Self::door_point(st, sa, qc, pb);
                let g = ArmGoal {
                    ee: env.to_base(target),
                    pitch: push_pitch,
                    roll: push_roll,
                    grip: -1.0,
                    torso: torso_for_push(push_mode, target[2]),
                };
                self.arm(env, &g, 0.5, &mut a);
                let done = if open { qn >= 0.975 } else { qn <= 0.01 };
                if self.cfg.trace && self.stage_ticks % 10 == 0 {
                    eprintln!(
                        "    door push: q {q:.3} ee {:?} goal {:?} pads {:?}",
                        env.ee_in_base(),
                        g.ee,
                        env.pad_forces(None)
                    );
                }
                if self.stage_ticks == 0 {
                    self.mem.q_start = q;
                }
                if done || self.stage_ticks > 90 {
                    self.mem.hold_ee = env.ee_in_base();
                    self.goto(Stage::Retreat);
                } else if open && self.stage_ticks % PUSH_STALL_TICKS == 0 && self.stage_ticks > 0 {
                    // an opening push that has not moved the door in 2 s is wedged (the door
                    // swung shut under the hand on the way round): pull it open again
                    if q - self.mem.q_start < 0.05 && qn >= PUSH_STEP_IN_FROM {
                        // nearly open and out of reach: the base steps toward the push point
                        // (a re-pull of a door this far open cannot help)
                        let ee = env.ee_world();
                        let (dx, dy) = (target[0] - ee[0], target[1] - ee[1]);
                        let k = (PUSH_STEP_IN_M / dx.hypot(dy).max(1e-9)).min(1.0);
                        let b = self.mem.base_goal.expect("planned");
                        self.mem.base_goal = Some(clamp_to_free(
                            env,
                            Pose2 {
                                x_m: b.x_m + k * dx,
                                y_m: b.y_m + k * dy,
                                ..b
                            },
                        ));
                        self.mem.q_start = q;
                    } else if q - self.mem.q_start < 0.05 {
                        self.mem.door_step = 0;
                        self.retry(Stage::PreGrasp);
                    } else {
                        self.mem.q_start = q;
                    }
                }
            }
            Stage::Retreat => {
                let base = self.mem.base_goal.expect("planned");
                self.base_to(env, base, 0.3, &mut a);
                let n = {
                    let p0 = Self::door_point(st, sa, q, [0.0, 0.0, hz]);
                    let p1 = Self::door_point(st, sa, q, [1.0, 0.0, hz]);
                    env.to_base(add(env.ee_world(), [p1[0] - p0[0], p1[1] - p0[1], 0.0]))
                };
                let _ = n;
                let back = if over {
                    [0.0, 0.0, 0.12]
                } else {
                    [-0.10, 0.0, 0.0]
                };
                let goal = add(self.mem.hold_ee, back);
                let g = ArmGoal {
                    ee: goal,
                    pitch: env.targets.hand_pitch,
                    roll: env.targets.wrist_roll,
                    grip: 1.0,
                    torso: env.targets.torso,
                };
                self.arm(env, &g, 0.5, &mut a);
                if Self::ee_at(env, goal, 0.02) || self.stage_ticks > 20 {
                    self.goto(Stage::Idle);
                }
            }
            _ => {
                let done = if open { qn >= 0.95 } else { qn <= 0.05 };
                a = self.hold(env);
                if !done && self.stage_ticks > 5 {
                    self.retry(Stage::Plan);
                }
            }
        }
        a
    }

    // ---- knob and button ---------------------------------------------------------------------------

    fn knob(&mut self, env: &KitchenEnv, name: &str) -> [f32; action::DIM] {
        let mut a = [0.0f32; action::DIM];
        let w = Arc::clone(&env.world);
        let (Some(ids), Some(sa)) = (w.articulation(name), w.spec.articulation(name)) else {
            return a;
        };
        let Some(st) = w.spec.station(&sa.station) else {
            return a;
        };
        let qn = env.articulation(name);
        let face = st.nav_pose_in_world.yaw_rad;
        let out = heading(face + PI);
        // grasp point: 3.5 cm in front of the stove front, at the knob's axis
        let knob_w = {
            let p = sa.pos_in_station;
            st.world_from_station.apply([p[0] + 0.035, p[1], p[2]])
        };
        match self.stage {
            Stage::Clear => {
                if self.clear(env, false, &mut a) {
                    self.goto(Stage::Plan);
                }
            }
            Stage::Plan => {
                let b = add(knob_w, scale(out, 0.56));
                self.mem.base_goal = Some(clamp_to_free(
                    env,
                    Pose2 {
                        x_m: b[0],
                        y_m: b[1],
                        yaw_rad: face,
                    },
                ));
                self.goto(Stage::Drive);
            }
            Stage::Drive => {
                let base = self.mem.base_goal.expect("planned");
                let mut g = self.tuck(env, GraspMode::Side);
                g.grip = 1.0;
                self.arm(env, &g, 1.0, &mut a);
                let arrived = self.drive(env, base, &mut a) || self.stage_ticks > 300;
                if self.stance_reached(env, arrived) {
                    self.goto(Stage::PreGrasp);
                }
            }
            Stage::PreGrasp | Stage::Approach | Stage::Close => {
                let base = self.mem.base_goal.expect("planned");
                self.base_to(env, base, 0.3, &mut a);
                let target = if self.stage == Stage::PreGrasp {
                    add(knob_w, scale(out, 0.10))
                } else {
                    knob_w
                };
                let g = ArmGoal {
                    ee: env.to_base(target),
                    pitch: 0.0,
                    roll: 0.0,
                    grip: if self.stage == Stage::Close {
                        -1.0
                    } else {
                        1.0
                    },
                    torso: torso_fixture(target[2]),
                };
                self.arm(
                    env,
                    &g,
                    if self.stage == Stage::PreGrasp {
                        1.0
                    } else {
                        0.4
                    },
                    &mut a,
                );
                match self.stage {
                    Stage::PreGrasp => {
                        if (Self::ee_at(env, g.ee, 0.012) && env.targets.wrist_roll.abs() < 0.05)
                            || self.stage_ticks > 60
                        {
                            self.goto(Stage::Approach);
                        }
                    }
                    Stage::Approach => {
                        if Self::ee_at(env, g.ee, 0.006) || self.stage_ticks > 30 {
                            self.goto(Stage::Close);
                        }
                    }
                    _ => {
                        let f = env.pad_forces(Some(ids.body));
                        if f[0] > 0.5 && f[1] > 0.5 && self.stage_ticks >= 4 {
                            self.mem.q_start = qn;
                            self.mem.roll_start = env.targets.wrist_roll;
                            if self.mem.roll_sign == 0.0 {
                                self.mem.roll_sign = -1.0;
                            }
                            self.mem.hold_ee = env.ee_in_base();
                            self.goto(Stage::Actuate);
                        } else if self.stage_ticks > 12 {
                            self.retry(Stage::Plan);
                        }
                    }
                }
            }
            Stage::Actuate => {
                let base = self.mem.base_goal.expect("planned");
                self.base_to(env, base, 0.3, &mut a);
                let roll = self.mem.roll_start + self.mem.roll_sign * 1.75;
                let g = ArmGoal {
                    ee: self.mem.hold_ee,
                    pitch: 0.0,
                    roll,
                    grip: -1.0,
                    torso: env.targets.torso,
                };
                self.arm(env, &g, 0.5, &mut a);
                // wrong way round: turn back and the other way
                if self.stage_ticks == 6 && qn < self.mem.q_start - 0.02 {
                    self.mem.roll_sign = -self.mem.roll_sign;
                }
                if qn >= 0.985 || self.stage_ticks > 40 {
                    self.mem.hold_ee = env.ee_in_base();
                    self.goto(Stage::Release);
                }
            }
            Stage::Release | Stage::Retreat => {
                let base = self.mem.base_goal.expect("planned");
                self.base_to(env, base, 0.3, &mut a);
                let goal = if self.stage == Stage::Release {
                    self.mem.hold_ee
                } else {
                    add(self.mem.hold_ee, [-0.12, 0.0, 0.0])
                };
                let g = ArmGoal {
                    ee: goal,
                    pitch: 0.0,
                    roll: env.targets.wrist_roll,
                    grip: 1.0,
                    torso: env.targets.torso,
                };
                self.arm(env, &g, 0.5, &mut a);
                if self.stage == Stage::Release && self.stage_ticks >= 4 {
                    self.goto(Stage::Retreat);
                } else if self.stage == Stage::Retreat
                    && (Self::ee_at(env, goal, 0.02) || self.stage_ticks > 20)
                {
                    self.goto(Stage::Idle);
                }
            }
            _ => {
                a = self.hold(env);
                if qn < 0.95 && self.stage_ticks > 5 {
                    self.retry(Stage::Plan);
                }
            }
        }
        a
    }

    fn button(&mut self, env: &KitchenEnv, name: &str) -> [f32; action::DIM] {
        let mut a = [0.0f32; action::DIM];
        let w = Arc::clone(&env.world);
        let Some(sa) = w.spec.articulation(name) else {
            return a;
        };
        let Some(st) = w.spec.station(&sa.station) else {
            return a;
        };
        let face = st.nav_pose_in_world.yaw_rad;
        let out = heading(face + PI);
        // the cap's front face is 2 * depth in front of the panel; fingertips are 3 cm ahead
        // of the ee
        let cap = {
            let p = sa.pos_in_station;
            st.world_from_station
                .apply([p[0] + 2.0 * sa.size_m[0], p[1], p[2]])
        };
        match self.stage {
            Stage::Clear => {
                if self.clear(env, false, &mut a) {
                    self.goto(Stage::Plan);
                }
            }
            Stage::Plan => {
                let b = add(cap, scale(out, 0.60));
                self.mem.base_goal = Some(clamp_to_free(
                    env,
                    Pose2 {
                        x_m: b[0],
                        y_m: b[1],
                        yaw_rad: face,
                    },
                ));
                self.goto(Stage::Drive);
            }
            Stage::Drive => {
                let base = self.mem.base_goal.expect("planned");
                let mut g = self.tuck(env, GraspMode::Side);
                g.grip = -1.0;
                self.arm(env, &g, 1.0, &mut a);
                let arrived = self.drive(env, base, &mut a) || self.stage_ticks > 300;
                if self.stance_reached(env, arrived) {
                    self.goto(Stage::PreGrasp);
                }
            }
            Stage::PreGrasp | Stage::Push => {
                let base = self.mem.base_goal.expect("planned");
                self.base_to(env, base, 0.3, &mut a);
                let target = if self.stage == Stage::PreGrasp {
                    add(cap, scale(out, 0.03 + 0.08))
                } else {
                    add(cap, scale(out, 0.03 - 0.016))
                };
                let g = ArmGoal {
                    ee: env.to_base(target),
                    pitch: 0.0,
                    roll: FRAC_PI_2,
                    grip: -1.0,
                    torso: torso_fixture(target[2]),
                };
                self.arm(
                    env,
                    &g,
                    if self.stage == Stage::PreGrasp {
                        1.0
                    } else {
                        0.3
                    },
                    &mut a,
                );
                if self.stage == Stage::PreGrasp {
                    if Self::ee_at(env, g.ee, 0.012) || self.stage_ticks > 60 {
                        self.goto(Stage::Push);
                    }
                } else if self.stage_ticks > 40 {
                    self.retry(Stage::PreGrasp);
                }
            }
            _ => {
                a = self.hold(env);
            }
        }
        a
    }
}

// ---- planning helpers ----------------------------------------------------------------------------

trait YawNow {
    fn yaw_rad_now(&self, env: &KitchenEnv, body: crate::mujoco::BodyId) -> f64;
}

impl YawNow for super::layout::ObjectSpec {
    fn yaw_rad_now(&self, env: &KitchenEnv, body: crate::mujoco::BodyId) -> f64 {
        let m = env.data.xmat(body);
        m[3].atan2(m[0])
    }
}

/// Distance from the palm's front face back from the ee site (between the pads).
const PALM_TO_EE_M: f64 = super::robot::WRIST_TO_EE_M - 0.08;
/// Gap kept between the palm and a side-grasped object's near face.
const PALM_CLEARANCE_M: f64 = 0.008;

/// Half extent of an object along the horizontal heading `yaw` (its footprint's support).
fn depth_along(shape: &Shape, obj_yaw: f64, yaw: f64) -> f64 {
    match shape {
        Shape::Box { half_size_m } => {
            let d = yaw - obj_yaw;
            d.cos().abs() * half_size_m[0] + d.sin().abs() * half_size_m[1]
        }
        // straws: only the radius is known to face the palm (the axis may lie either way)
        Shape::Capsule { radius_m, .. } => *radius_m,
        other => other.footprint_radius_m(),
    }
}

/// Cornered door closing: where the base stands relative to the contact near the free edge
/// (station frame: out from the front, and toward the free side).
const CORNER_PUSH_FORWARD_M: f64 = 0.62;
const CORNER_PUSH_LATERAL_M: f64 = 0.33;
/// Ticks an opening push may go without moving the door 0.05 rad.
const PUSH_STALL_TICKS: u64 = 20;
/// A stalled opening push of a door at least this far open (normalised) moves the base up to
/// PUSH_STEP_IN_M toward the push point instead of pulling again.
const PUSH_STEP_IN_FROM: f64 = 0.8;
const PUSH_STEP_IN_M: f64 = 0.12;
/// Doors going round: every this many ticks the hand must have moved ROUND_STALL_M, and the
/// base may turn ROUND_TURN_RAD off its stance before the hand moves on to its next waypoint.
const ROUND_PROBE_TICKS: u64 = 8;
const ROUND_STALL_M: f64 = 0.01;
const ROUND_TURN_RAD: f64 = 0.3;
/// Cornered opening: how far from its stance the base stays after backing away with the handle.
const CORNER_PULL_KEEP_M: f64 = 0.28;
/// Cornered closing: how much farther out the base stands while the hand crosses the door's
/// plane beyond its free edge.
const CORNER_CROSS_BACK_M: f64 = 0.15;

/// Heading change above which a short drive first backs off and turns in the open.
const TURN_IN_OPEN_RAD: f64 = 0.8;

/// Drive ticks without progress before the base backs off and turns in the open.
const DRIVE_STALL_TICKS: u32 = 15;

/// Highest carry of the ee while an upper-cabinet door stands open and the base is still on
/// its way (the door panels' bottom edges are at about 1.37 m).
const CARRY_UNDER_DOOR_M: f64 = 1.2;

/// Torso lift of the driving pose while an upper-cabinet door stands open.
const TUCK_TORSO_UNDER_DOOR: f64 = 0.1;

/// Doors whose top edge is below this height are reached over the top (the microwave); the
/// others are upper-cabinet doors that hang above the arm.
const LOW_DOOR_TOP_M: f64 = 1.35;

/// Whether a door at joint value `q` leaves the hand room to pass behind its free edge
/// (about 10 cm between the edge and the carcass).
fn door_gap(sa: &super::layout::Articulation, q: f64) -> bool {
    sa.size_m[1] * (q - sa.range[0]).abs().sin() >= 0.10
}

/// Height of a door's top edge in the world.
fn door_top_z(st: &Station, a: &super::layout::Articulation) -> f64 {
    st.world_from_station.apply(a.pos_in_station)[2] + 0.5 * a.size_m[2]
}

/// Whether any upper-cabinet door is open beyond 5 % of its range.
fn upper_door_open(env: &KitchenEnv) -> bool {
    env.world.spec.stations.iter().any(|st| {
        st.articulations.iter().any(|a| {
            a.kind == super::layout::ArticulationKind::Door
                && door_top_z(st, a) >= LOW_DOOR_TOP_M
                && env.articulation(&a.name) > 0.05
        })
    })
}

/// A door opened earlier in a task that has come back below this fraction of its range is
/// opened again before an object is carried into its cabinet.
const REOPEN_BELOW: f64 = 0.85;

/// Keep a base pose inside the free floor area (shrunk by the base radius and a margin).
fn clamp_to_free(env: &KitchenEnv, p: Pose2) -> Pose2 {
    let fa = env.world.spec.room.free_area_in_world;
    let m = super::robot::BASE_RADIUS_M + 0.04;
    Pose2 {
        x_m: p.x_m.clamp(fa[0] + m, fa[2] - m),
        y_m: p.y_m.clamp(fa[1] + m, fa[3] - m),
        yaw_rad: p.yaw_rad,
    }
}

/// Waypoints from the current base pose to `goal`: straight when both are close, otherwise back
/// off from the current wall, cross at ≥ 0.95 m from the walls, approach the goal straight.
/// A short move with a large turn first backs off toward the middle of the room and turns
/// there (the arm, and whatever it holds, sweeps a 0.5 m circle that catches fixtures in a
/// corner); the first flag says so. Near an open microwave door the first and last legs may
/// get detours ([`detour_open_doors`]); the second flag says the last waypoint must be reached.
fn plan_route(env: &KitchenEnv, goal: Pose2) -> (Vec<Pose2>, bool, bool) {
    let p = env.base_pose();
    let d = (goal.x_m - p.x_m).hypot(goal.y_m - p.y_m);
    if d < 0.5 {
        if wrap(goal.yaw_rad - p.yaw_rad).abs() > TURN_IN_OPEN_RAD {
            return (vec![back_off_point(env, goal.yaw_rad), goal], true, false);
        }
        let mut pts = vec![goal];
        let exact = detour_open_doors(env, &mut pts, p);
        return (pts, false, exact);
    }
    let fa = env.world.spec.room.free_area_in_world;
    let inner = |x: f64, y: f64| -> Pose2 {
        let (x0, x1) = (fa[0] + 0.95, fa[2] - 0.95);
        let (y0, y1) = (fa[1] + 0.6, fa[3] - 0.95);
        let cx = 0.5 * (fa[0] + fa[2]);
        let cy = 0.5 * (fa[1] + fa[3]);
        Pose2 {
            x_m: if x0 < x1 { x.clamp(x0, x1) } else { cx },
            y_m: if y0 < y1 { y.clamp(y0, y1) } else { cy },
            yaw_rad: goal.yaw_rad,
        }
    };
    let a = inner(p.x_m, p.y_m);
    let b = inner(goal.x_m, goal.y_m);
    let mut pts = Vec::new();
    if (a.x_m - p.x_m).hypot(a.y_m - p.y_m) > 0.1 {
        pts.push(a);
    }
    if (b.x_m - a.x_m).hypot(b.y_m - a.y_m) > 0.1 {
        pts.push(b);
    }
    pts.push(goal);
    let exact = detour_open_doors(env, &mut pts, p);
    (pts, false, exact)
}

/// Keep the tucked hand clear of open low doors (the microwave's, whose open door stands out
/// into the room at the height the hand rides) on the first and last legs of a route: a base
/// that would sweep the hand across a door panel while setting off sideways from a stance
/// beside it first backs straight out, and one that would come in diagonally to such a stance
/// ends with a straight approach. Each extra waypoint is the nearest (along the heading) from
/// which both of its legs keep the hand as clear as the stance itself is, or a hand's width;
/// the route is unchanged where no such point exists. True when the hand passes within
/// [`DOOR_NEAR_M`] of a door on the last leg: the base must reach the waypoint that starts it
/// rather than cut the corner.
fn detour_open_doors(env: &KitchenEnv, pts: &mut Vec<Pose2>, start: Pose2) -> bool {
    let doors = open_low_door_panels(env);
    let Some(&goal) = pts.last() else {
        return false;
    };
    if doors.is_empty() {
        return false;
    }
    const BACKS: [f64; 5] = [0.25, 0.35, 0.45, 0.6, 0.75];
    // `back` metres behind `p` along its heading, facing the goal heading (as every waypoint)
    let behind = |p: Pose2, back: f64| {
        let h = heading(p.yaw_rad);
        clamp_to_free(
            env,
            Pose2 {
                x_m: p.x_m - back * h[0],
                y_m: p.y_m - back * h[1],
                yaw_rad: goal.yaw_rad,
            },
        )
    };
    // setting off
    let need = HAND_HALF_WIDTH_M.min(tuck_clearance(&doors, start, start) - 0.01);
    if tuck_clearance(&doors, start, pts[0]) < need {
        let exit = BACKS.iter().map(|&b| behind(start, b)).find(|&e| {
            tuck_clearance(&doors, start, e) >= need && tuck_clearance(&doors, e, pts[0]) >= need
        });
        if let Some(e) = exit {
            pts.insert(0, e);
        }
    }
    // coming in
    let from = if pts.len() >= 2 {
        pts[pts.len() - 2]
    } else {
        start
    };
    let need = HAND_HALF_WIDTH_M.min(tuck_clearance(&doors, goal, goal) - 0.01);
    if tuck_clearance(&doors, from, goal) < need {
        let entry = BACKS.iter().map(|&b| behind(goal, b)).find(|&c| {
            tuck_clearance(&doors, from, c) >= need && tuck_clearance(&doors, c, goal) >= need
        });
        if let Some(c) = entry {
            let at = pts.len() - 1;
            pts.insert(at, c);
        }
    }
    pts.len() >= 2 && tuck_clearance(&doors, pts[pts.len() - 2], goal) < DOOR_NEAR_M
}

/// Clearance between the tucked hand and an open door below which the approach is driven
/// exactly.
const DOOR_NEAR_M: f64 = 0.15;

/// An obstacle for the hand in the horizontal plane: a segment grown by a radius.
#[derive(Clone, Copy, Debug)]
struct Capsule2 {
    a: [f64; 2],
    b: [f64; 2],
    r: f64,
}

/// The panels (and handles) of open low doors, the microwave's, whose height spans the height
/// the hand rides at.
fn open_low_door_panels(env: &KitchenEnv) -> Vec<Capsule2> {
    let mut out = Vec::new();
    for st in &env.world.spec.stations {
        for sa in &st.articulations {
            if sa.kind != ArticulationKind::Door || door_top_z(st, sa) >= LOW_DOOR_TOP_M {
                continue;
            }
            let n = env.articulation(&sa.name);
            if n.is_nan() || n <= 0.05 {
                continue;
            }
            let q = sa.range[0] + n * (sa.range[1] - sa.range[0]);
            let s = -sa.hinge_side;
            let t = sa.size_m[0];
            let p0 = Expert::door_point(st, sa, q, [0.5 * t, 0.0, 0.0]);
            let p1 = Expert::door_point(st, sa, q, [0.5 * t, s * sa.size_m[1], 0.0]);
            let hd = Expert::door_point(st, sa, q, sa.handle_in_body);
            out.push(Capsule2 {
                a: [p0[0], p0[1]],
                b: [p1[0], p1[1]],
                r: 0.5 * t + 0.02,
            });
            out.push(Capsule2 {
                a: [hd[0], hd[1]],
                b: [hd[0], hd[1]],
                r: 0.03,
            });
        }
    }
    out
}

/// How far ahead of the base centre the tucked wrist rides (the hand spans from here to
/// [`TUCK_REACH_M`]).
const TUCK_WRIST_M: f64 = 0.30;

/// Half width of the open hand seen from above (palm 15 cm wide).
const HAND_HALF_WIDTH_M: f64 = 0.075;

/// Least clearance between the tucked hand (wrist to fingertips, 0.30-0.50 m ahead of the base
/// centre, as a segment) and `obstacles` while the base moves in a straight line from `from`
/// to `to`, turning on the way.
fn tuck_clearance(obstacles: &[Capsule2], from: Pose2, to: Pose2) -> f64 {
    let d = (to.x_m - from.x_m).hypot(to.y_m - from.y_m);
    let turn = wrap(to.yaw_rad - from.yaw_rad);
    let n = ((d / 0.02).max(turn.abs() / 0.05)).ceil().max(1.0) as usize;
    (0..=n)
        .map(|k| {
            let f = k as f64 / n as f64;
            let x = from.x_m + f * (to.x_m - from.x_m);
            let y = from.y_m + f * (to.y_m - from.y_m);
            let h = heading(from.yaw_rad + f * turn);
            let wrist = [x + TUCK_WRIST_M * h[0], y + TUCK_WRIST_M * h[1]];
            let tip = [x + TUCK_REACH_M * h[0], y + TUCK_REACH_M * h[1]];
            obstacles
                .iter()
                .map(|o| seg_seg_dist(wrist, tip, o.a, o.b) - o.r)
                .fold(f64::INFINITY, f64::min)
        })
        .fold(f64::INFINITY, f64::min)
}

/// Distance between the segments a0-a1 and b0-b1 in the plane.
fn seg_seg_dist(a0: [f64; 2], a1: [f64; 2], b0: [f64; 2], b1: [f64; 2]) -> f64 {
    let cross = |o: [f64; 2], p: [f64; 2], q: [f64; 2]| {
        (p[0] - o[0]) * (q[1] - o[1]) - (p[1] - o[1]) * (q[0] - o[0])
    };
    let (d1, d2) = (cross(b0, b1, a0), cross(b0, b1, a1));
    let (d3, d4) = (cross(a0, a1, b0), cross(a0, a1, b1));
    if d1 * d2 < 0.0 && d3 * d4 < 0.0 {
        return 0.0;
    }
    point_seg_dist(a0, b0, b1)
        .min(point_seg_dist(a1, b0, b1))
        .min(point_seg_dist(b0, a0, a1))
        .min(point_seg_dist(b1, a0, a1))
}

fn point_seg_dist(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let ab = [b[0] - a[0], b[1] - a[1]];
    let l2 = ab[0] * ab[0] + ab[1] * ab[1];
    let t = if l2 > 1e-12 {
        (((p[0] - a[0]) * ab[0] + (p[1] - a[1]) * ab[1]) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (p[0] - a[0] - t * ab[0]).hypot(p[1] - a[1] - t * ab[1])
}

/// A point 0.35 m from the base toward the middle of the free floor, with heading `yaw`.
fn back_off_point(env: &KitchenEnv, yaw: f64) -> Pose2 {
    let p = env.base_pose();
    let fa = env.world.spec.room.free_area_in_world;
    let c = [0.5 * (fa[0] + fa[2]), 0.5 * (fa[1] + fa[3])];
    let (dx, dy) = (c[0] - p.x_m, c[1] - p.y_m);
    let n = dx.hypot(dy).max(1e-9);
    clamp_to_free(
        env,
        Pose2 {
            x_m: p.x_m + 0.35 * dx / n,
            y_m: p.y_m + 0.35 * dy / n,
            yaw_rad: yaw,
        },
    )
}

/// The station whose regions hold point `p` (grown by 5 cm), else the one whose front centre is
/// nearest.
fn station_at(env: &KitchenEnv, p: [f64; 3]) -> &Station {
    let spec = &env.world.spec;
    spec.stations
        .iter()
        .find(|s| s.regions.iter().any(|r| env.in_region(&r.name, p, -0.05)))
        .unwrap_or_else(|| {
            spec.stations
                .iter()
                .min_by(|a, b| {
                    let da = dist_xy(a.world_from_station, p);
                    let db = dist_xy(b.world_from_station, p);
                    da.total_cmp(&db)
                })
                .expect("kitchens have stations")
        })
}

fn dist_xy(s: Pose2, p: [f64; 3]) -> f64 {
    (s.x_m - p[0]).hypot(s.y_m - p[1])
}

/// Base pose facing `st` that puts the world point `target` at `reach_m` straight ahead of the
/// base centre (farther if the base would come closer than `min_standoff_m` to the front).
fn facing_pose(
    env: &KitchenEnv,
    st: &Station,
    target: [f64; 3],
    reach_m: f64,
    min_standoff_m: f64,
) -> Pose2 {
    let yaw = st.nav_pose_in_world.yaw_rad;
    let local = st.world_from_station.apply_inverse(target);
    // station frame: +x out of the front; the base stands at x = local.x + reach
    let bx = (local[0] + reach_m).max(min_standoff_m);
    let bw = st.world_from_station.apply([bx, local[1], 0.0]);
    clamp_to_free(
        env,
        Pose2 {
            x_m: bw[0],
            y_m: bw[1],
            yaw_rad: yaw,
        },
    )
}

/// Minimum distance of the base centre from a station front: open drawers stick out.
fn min_standoff(env: &KitchenEnv, st: &Station) -> f64 {
    let mut m: f64 = 0.32;
    if st.kind == StationKind::DrawerStack {
        for a in &st.articulations {
            let q = env.articulation(&a.name) * (a.range[1] - a.range[0]);
            m = m.max(0.30 + q + 0.03);
        }
    }
    m
}

/// Base pose and hand approach heading for picking the object at `o`.
fn pick_pose(
    env: &KitchenEnv,
    o: [f64; 3],
    shape: &Shape,
    yaw: f64,
    mode: GraspMode,
) -> (Pose2, f64) {
    let st = station_at(env, o);
    let face = st.nav_pose_in_world.yaw_rad;
    let ms = min_standoff(env, st);
    match mode {
        GraspMode::TopDown => (facing_pose(env, st, o, 0.60, ms), face),
        GraspMode::Side => {
            // shoulder on the approach line through the object, SIDE_REACH_M from it
            let local = st.world_from_station.apply_inverse(o);
            let stance = |approach: f64| {
                let delta = wrap(approach - face);
                // base standoff = local.x + r cos δ + 0.1 ≥ ms
                let need = (ms - 0.10 - local[0]) / delta.cos().max(0.5);
                let r = SIDE_REACH_M.max(need);
                let sh = add(o, scale(heading(approach), -r));
                let b = add(sh, scale(heading(face), -super::robot::SHOULDER_X_M));
                sidestep_open_doors(
                    env,
                    clamp_to_free(
                        env,
                        Pose2 {
                            x_m: b[0],
                            y_m: b[1],
                            yaw_rad: face,
                        },
                    ),
                )
            };
            match shape {
                // boxes: approach along the box axis nearest the station normal, or the next
                // one (within 60 degrees) when the nearest would park the hand in front of
                // the microwave beside the box
                Shape::Box { .. } => {
                    let mut axes: Vec<(f64, f64)> = (0..4)
                        .map(|k| {
                            let c = wrap(yaw + k as f64 * FRAC_PI_2);
                            (wrap(c - face).abs(), c)
                        })
                        .collect();
                    axes.sort_by(|a, b| a.0.total_cmp(&b.0));
                    let nearest = (stance(axes[0].1), axes[0].1);
                    if tuck_clear_of_microwave(env, st, nearest.0) {
                        return nearest;
                    }
                    axes.iter()
                        .skip(1)
                        .filter(|(e, _)| *e <= BOX_AXIS_MAX_OFF_RAD)
                        .map(|&(_, c)| (stance(c), c))
                        .find(|(b, _)| tuck_clear_of_microwave(env, st, *b))
                        .unwrap_or(nearest)
                }
                // round objects: any heading grips; prefer facing the station, but turn up to
                // 35 degrees to keep a neighbour off the hand's path
                _ => {
                    let approach = clear_approach(env, o, face);
                    (stance(approach), approach)
                }
            }
        }
    }
}

/// A stance whose tucked hand would stand within a hand's width of an open microwave door
/// (its handle sticks out toward a stance beside it) moved sideways, by the least of 1-8 cm
/// that clears it; unchanged if none does. The arm takes up a few centimetres off its
/// approach line.
fn sidestep_open_doors(env: &KitchenEnv, b: Pose2) -> Pose2 {
    let doors = open_low_door_panels(env);
    let want = HAND_HALF_WIDTH_M + 0.01;
    if doors.is_empty() || tuck_clearance(&doors, b, b) >= want {
        return b;
    }
    let side = heading(b.yaw_rad + FRAC_PI_2);
    (1..=8)
        .flat_map(|k| [k as f64 * 0.01, -(k as f64) * 0.01])
        .map(|d| {
            clamp_to_free(
                env,
                Pose2 {
                    x_m: b.x_m + d * side[0],
                    y_m: b.y_m + d * side[1],
                    yaw_rad: b.yaw_rad,
                },
            )
        })
        .find(|&c| tuck_clearance(&doors, c, c) >= want)
        .unwrap_or(b)
}

/// How far the second-nearest box axis may be off the station normal (the nearest is at most
/// 45 degrees off).
const BOX_AXIS_MAX_OFF_RAD: f64 = 1.05;

/// How far ahead of the base centre the tucked hand reaches: the end effector rides 0.36-0.43 m
/// ahead while driving and setting off, the fingertips a few centimetres beyond.
const TUCK_REACH_M: f64 = 0.50;

/// Whether the tucked hand of a base standing at `b` keeps out of the microwave's footprint
/// (unless the microwave is the station `own` being worked at). The microwave's box and control
/// panel rise above the counter line right at the height the hand rides (about 1 m), so a
/// stance in front of it, for an object on the counter beside it, sweeps the hand across the
/// panel and the button.
fn tuck_clear_of_microwave(env: &KitchenEnv, own: &Station, b: Pose2) -> bool {
    // the footprint test is horizontal: the panel spans the whole height the hand rides at
    let h = heading(b.yaw_rad);
    let p = [
        b.x_m + TUCK_REACH_M * h[0],
        b.y_m + TUCK_REACH_M * h[1],
        0.0,
    ];
    env.world
        .spec
        .stations
        .iter()
        .filter(|s| s.kind == StationKind::Microwave && s.name != own.name)
        .all(|s| {
            let l = s.world_from_station.apply_inverse(p);
            !(l[0] > -s.depth_m && l[0] < 0.05 && l[1].abs() < s.width_m / 2.0 + 0.05)
        })
}

/// Half width of the corridor a side-grasping hand sweeps (palm 15 cm wide, and a margin).
const HAND_CORRIDOR_M: f64 = 0.09;

/// Clearance of the straight path by which a side-grasping hand comes in at heading `yaw` to
/// the object at `o`: the least distance from another object on the same surface to the last
/// 0.35 m of the path, less that object's footprint radius.
fn approach_clearance(env: &KitchenEnv, o: [f64; 3], yaw: f64) -> f64 {
    let h = heading(yaw);
    env.world
        .spec
        .objects
        .iter()
        .filter_map(|other| {
            let p = env.object_pos(&other.name);
            let rel = [p[0] - o[0], p[1] - o[1]];
            if (p[2] - o[2]).abs() > 0.15 || rel[0].hypot(rel[1]) < 1e-6 {
                return None; // another surface, or the object itself
            }
            // distance to the segment from o back to o - 0.35 h
            let t = (-(rel[0] * h[0] + rel[1] * h[1])).clamp(0.0, 0.35);
            let c = [-h[0] * t, -h[1] * t];
            let d = (rel[0] - c[0]).hypot(rel[1] - c[1]);
            Some(d - other.shape.footprint_radius_m())
        })
        .fold(f64::INFINITY, f64::min)
}

/// Approach heading for a round object: `face` when its path is clear, else the heading
/// within ±35° (5° steps, nearest first) with a clear path, else the clearest one.
fn clear_approach(env: &KitchenEnv, o: [f64; 3], face: f64) -> f64 {
    let mut best = (face, approach_clearance(env, o, face));
    if best.1 >= HAND_CORRIDOR_M {
        return face;
    }
    for k in 1..=7 {
        for sign in [1.0, -1.0] {
            let yaw = wrap(face + sign * k as f64 * 5f64.to_radians());
            let c = approach_clearance(env, o, yaw);
            if c >= HAND_CORRIDOR_M {
                return yaw;
            }
            if c > best.1 {
                best = (yaw, c);
            }
        }
    }
    best.0
}

/// Base pose and approach heading for placing at `spot` (object centre) in `region`.
fn place_pose(env: &KitchenEnv, region: &str, spot: [f64; 3], mode: GraspMode) -> (Pose2, f64) {
    let st = env
        .world
        .spec
        .station_of_region(region)
        .unwrap_or_else(|| station_at(env, spot));
    let face = st.nav_pose_in_world.yaw_rad;
    let ms = min_standoff(env, st);
    let reach = match mode {
        GraspMode::TopDown => 0.55,
        GraspMode::Side => super::robot::SHOULDER_X_M + SIDE_REACH_M,
    };
    (facing_pose(env, st, spot, reach, ms), face)
}

/// Opening heading (world) for a top-down grasp: across the narrow horizontal side of boxes,
/// across the straw; None for round objects (across the base's heading of the tick).
fn opening_yaw(env: &KitchenEnv, body: crate::mujoco::BodyId, shape: &Shape) -> Option<f64> {
    let m = env.data.xmat(body);
    let x_yaw = m[3].atan2(m[0]);
    match shape {
        Shape::Box { half_size_m } => Some(if half_size_m[0] < half_size_m[1] {
            x_yaw
        } else {
            x_yaw + FRAC_PI_2
        }),
        Shape::Capsule { .. } => Some(x_yaw + FRAC_PI_2),
        // a sphere or an upright cylinder: any opening serves, so the one across the base's
        // heading of each tick (a wrist not rolled when the hand points ahead). Frozen at the
        // plan, as it once was, it stood across the heading the base had before its drive to
        // the stance, and the wrist rolled by however far that drive had turned the base
        // (0 or a quarter turn in the demonstrations): a roll no observation at the grasp
        // tells
        _ => None,
    }
}

/// Height of the surface under the object (its resting support).
fn support_floor_z(env: &KitchenEnv, o: [f64; 3], shape: &Shape) -> f64 {
    let _ = env;
    o[2] - rest_half_height(shape)
}

/// ee height for grasping an object centred at `z` with resting half height `hh`.
fn grasp_height(mode: GraspMode, z: f64, hh: f64, floor: f64, shape: &Shape) -> f64 {
    match mode {
        GraspMode::TopDown => {
            let g = match shape {
                Shape::Sphere { .. } => z,
                Shape::Capsule { .. } => z,
                _ => z + (hh - 0.03).max(0.0),
            };
            g.max(floor + 0.033)
        }
        GraspMode::Side => {
            let g = match shape {
                Shape::Sphere { .. } => z,
                _ => z + (hh - 0.035).clamp(0.0, 0.02),
            };
            g.max(floor + 0.042)
        }
    }
}

/// Close stage ticks of a thin object's staged close (fingers brought in, then the pinch).
const THIN_CLOSE_TICKS: u64 = 4;

/// Gripper command of a thin object's close at `tick` of the stage: the fingers come in to
/// just outside the capsule in steps, then pinch with a finger target THIN_PINCH_M inside the
/// capsule's surface. A full close (target −2 cm, fingers at ~1.5 m/s, 7.5 mm per 5 ms
/// physics step) tunnels the pads through a 1 cm straw: the jaw shuts on the straw's axis and
/// holds it only by a degenerate contact that lets go at the first jolt of the base.
fn thin_close_grip(shape: &Shape, tick: u64) -> f64 {
    let r = thin_radius(shape);
    let q = match tick {
        0 => 0.03,
        1 => r + 0.012,
        2 => r + 0.004,
        3 => r + 0.001,
        _ => r - THIN_PINCH_M,
    };
    finger_action(q)
}

/// Finger target inside a thin capsule's surface while it is held: the pinch force is the
/// finger servo's kp (300 N/m) times this, 1.5 N a pad (the grasp test wants 0.5 N).
const THIN_PINCH_M: f64 = 0.005;

/// Depth of a thin capsule's lowest point below its centre, at its current tilt.
fn thin_low_depth(env: &KitchenEnv, body: crate::mujoco::BodyId, shape: &Shape) -> f64 {
    match *shape {
        Shape::Capsule {
            radius_m,
            half_length_m,
        } => env.data.xmat(body)[6].abs() * half_length_m + radius_m,
        _ => shape.half_height_m(),
    }
}

fn thin_radius(shape: &Shape) -> f64 {
    match *shape {
        Shape::Capsule { radius_m, .. } => radius_m,
        _ => 0.0,
    }
}

/// The gripper action in [−1, 1] whose finger position target is `q` (m per finger).
fn finger_action(q: f64) -> f64 {
    2.0 * super::robot::gripper_for_finger_target(q) - 1.0
}

/// ee height for a top-down pinch of a thin capsule centred at `o`: the pad tips (3 cm past the
/// ee) 1.5 mm above the surface under the capsule (found by a ray rather than assumed one
/// radius below the centre, which is wrong for a straw that is tilted or lies on something),
/// and at most 2.4 cm above the centre, so the pads meet the capsule on their faces.
fn thin_grasp_height(env: &KitchenEnv, o: [f64; 3], body: crate::mujoco::BodyId, rest: f64) -> f64 {
    // the surface under the centre: static and fixture geoms (group 0) only
    let surface = env
        .data
        .ray(
            [o[0], o[1], o[2] + 0.05],
            [0.0, 0.0, -1.0],
            Some(body),
            Some([1, 0, 0, 0, 0, 0]),
            true,
        )
        .map(|(d, _)| o[2] + 0.05 - d)
        .filter(|z| *z <= o[2] + 0.001)
        .unwrap_or(rest);
    (o[2] + 0.024).max(surface + 0.0315)
}

/// A free spot for the object centre in `region`: (spot, floor z, pre-place clearance).
fn choose_spot(
    env: &KitchenEnv,
    region: &str,
    obj: &str,
    shape: &Shape,
    mode: GraspMode,
) -> Option<([f64; 3], f64, f64)> {
    let w = &env.world;
    let r = w.region(region)?;
    let kind = w.spec.region(region).map(|r| r.kind)?;
    let bp = env.data.xpos(r.body);
    let bm = env.data.xmat(r.body);
    let c = r.center_in_body;
    let h = r.half_size_m;
    let rad = shape.footprint_radius_m();
    let floor_local = c[2] - h[2];
    let hh = rest_half_height(shape);
    // x range (body frame) by region kind
    let (x_lo, x_hi) = match kind {
        RegionKind::CounterTop | RegionKind::DiningTop | RegionKind::StoveTop => {
            (-(0.26_f64).min(2.0 * h[0] - 0.05), -(0.10 + rad))
        }
        RegionKind::DrawerInterior => {
            // the part outside the carcass: the drawer body origin is at the station front
            // plus the drawer's travel out
            let q = env
                .world
                .articulations
                .iter()
                .find(|a| a.body == r.body)
                .map(|a| env.data.qpos()[a.dof.qadr])
                .unwrap_or(0.0);
            (-(q - rad - 0.02).max(0.0), c[0] + h[0] - rad - 0.012)
        }
        RegionKind::MicrowaveInterior | RegionKind::CabinetInterior => {
            let front = c[0] + h[0];
            (front - 0.16, front - (0.09_f64).max(rad + 0.05))
        }
        RegionKind::SinkBasin => (c[0] - h[0] + rad + 0.03, c[0] + h[0] - rad - 0.03),
    };
    let (x_lo, x_hi) = (
        x_lo.max(c[0] - h[0] + rad + 0.01),
        x_hi.min(c[0] + h[0] - rad - 0.01),
    );
    let y_half = h[1] - rad - 0.03;
    if y_half < 0.0 {
        return None;
    }
    let x_hi = x_hi.max(x_lo);
    let others: Vec<([f64; 3], f64)> = w
        .objects
        .iter()
        .filter(|o| o.name != obj)
        .filter_map(|o| {
            let s = w.spec.object(&o.name)?;
            Some((env.data.xpos(o.body), s.shape.footprint_radius_m()))
        })
        .collect();
    // prefer the point straight ahead of the robot, then nearer the middle
    let base = env.base_pose();
    let base_local = mat_t_vec(&bm, [base.x_m - bp[0], base.y_m - bp[1], 0.0]);
    let y_pref = match kind {
        RegionKind::MicrowaveInterior
        | RegionKind::CabinetInterior
        | RegionKind::SinkBasin
        | RegionKind::DrawerInterior => c[1],
        _ => base_local[1].clamp(c[1] - y_half, c[1] + y_half),
    };
    let x_pref = match kind {
        RegionKind::SinkBasin => c[0] + 0.3 * (x_hi - c[0]).max(0.0),
        _ => 0.5 * (x_lo + x_hi),
    };
    let mut best: Option<([f64; 3], f64)> = None;
    for iy in -12i32..=12 {
        for ix in 0..=6 {
            let y = c[1] + y_half * iy as f64 / 12.0;
            let x = x_lo + (x_hi - x_lo) * ix as f64 / 6.0;
            let local = [x, y, floor_local + hh];
            let p = add(bp, mat_vec(&bm, local));
            let free = others
                .iter()
                .all(|(q, r2)| (q[0] - p[0]).hypot(q[1] - p[1]) > rad + r2 + 0.04);
            if !free {
                continue;
            }
            let cost = (y - y_pref).abs() + 0.5 * (x - x_pref).abs();
            if best.is_none_or(|(_, c0)| cost < c0) {
                best = Some((p, cost));
            }
        }
    }
    let (spot, _) = best?;
    let floor_z = add(bp, mat_vec(&bm, [0.0, 0.0, floor_local]))[2];
    let clear = match (kind, mode) {
        (RegionKind::SinkBasin, _) => (c[2] + h[2]) - floor_local + 0.04,
        (RegionKind::DrawerInterior, _) => (c[2] + h[2]) - floor_local + 0.06,
        (_, GraspMode::Side) => 0.02,
        _ => 0.08,
    };
    Some((spot, floor_z, clear))
}

// ---- running episodes ------------------------------------------------------------------------------

/// Outcome of one expert episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeOutcome {
    pub task: String,
    pub kitchen_seed: u64,
    pub episode_seed: u64,
    pub status: Status,
    pub success: bool,
    pub ticks: u64,
    pub regressions: u32,
    /// the kitchen could not host the task (KitchenEnv::new failed); not counted as a failure
    pub skipped: Option<String>,
    pub wall_s: f64,
}

/// Summary over episodes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ExpertSummary {
    pub task: String,
    pub episodes: usize,
    pub skipped: usize,
    pub successes: usize,
    pub success_rate: f64,
    pub mean_ticks: f64,
    pub sim_unstable: usize,
    pub ticks_per_s: f64,
}

/// One expert episode of `task` in `world`, optionally with DART noise; returns the outcome
/// and the (clean) action sequence. The stance jitter (if any) is seeded by `episode_seed`.
pub fn run_expert_episode(
    world: Arc<KitchenWorld>,
    task: &TaskDef,
    episode_seed: u64,
    noise_std: f64,
    cfg: &ExpertConfig,
) -> Result<(EpisodeOutcome, Vec<[f32; action::DIM]>)> {
    let t0 = std::time::Instant::now();
    let kitchen_seed = world.spec.seed;
    let mut env = KitchenEnv::new(world, task, episode_seed, EnvConfig::default())?;
    let mut ex = Expert::new(ExpertConfig {
        stance_seed: episode_seed,
        ..cfg.clone()
    });
    let mut rng = ChaCha8Rng::seed_from_u64(episode_seed ^ 0x6578_7065_7274_2121);
    let mut actions = Vec::new();
    while env.status == Status::Running {
        let (clean, noisy) = ex.act_noisy(&env, &mut rng, noise_std);
        env.step(&noisy)?;
        actions.push(clean);
    }
    Ok((
        EpisodeOutcome {
            task: task.name.to_string(),
            kitchen_seed,
            episode_seed,
            status: env.status,
            success: env.status == Status::Success,
            ticks: env.tick,
            regressions: env.task_state.regressions,
            skipped: None,
            wall_s: t0.elapsed().as_secs_f64(),
        },
        actions,
    ))
}

/// Expert episodes of `task_name` on the given kitchen seeds (episode seed = `seed` mixed with
/// the episode index). Kitchens that cannot host the task are reported as skipped.
pub fn run_expert_episodes(
    task_name: &str,
    kitchen_seeds: &[u64],
    seed: u64,
    noise_std: f64,
    cfg: &ExpertConfig,
) -> Result<(Vec<EpisodeOutcome>, ExpertSummary)> {
    let task = super::tasks::task(task_name)?;
    check_stance_jitter(cfg.stance_jitter_m)?;
    let mut out = Vec::new();
    let mut total_ticks = 0u64;
    let mut total_s = 0.0;
    for (k, &ks) in kitchen_seeds.iter().enumerate() {
        let world = Arc::new(KitchenWorld::build(ks)?);
        let es = seed
            .wrapping_mul(0x9e37_79b9_7f4a_7c15)
            .wrapping_add(k as u64);
        match run_expert_episode(world, &task, es, noise_std, cfg) {
            Ok((o, _)) => {
                total_ticks += o.ticks;
                total_s += o.wall_s;
                out.push(o);
            }
            Err(e) => out.push(EpisodeOutcome {
                task: task.name.to_string(),
                kitchen_seed: ks,
                episode_seed: es,
                status: Status::Running,
                success: false,
                ticks: 0,
                regressions: 0,
                skipped: Some(format!("{e:#}")),
                wall_s: 0.0,
            }),
        }
    }
    let ran: Vec<&EpisodeOutcome> = out.iter().filter(|o| o.skipped.is_none()).collect();
    let successes = ran.iter().filter(|o| o.success).count();
    let summary = ExpertSummary {
        task: task.name.to_string(),
        episodes: ran.len(),
        skipped: out.len() - ran.len(),
        successes,
        success_rate: if ran.is_empty() {
            0.0
        } else {
            successes as f64 / ran.len() as f64
        },
        mean_ticks: if ran.is_empty() {
            0.0
        } else {
            ran.iter().map(|o| o.ticks as f64).sum::<f64>() / ran.len() as f64
        },
        sim_unstable: ran
            .iter()
            .filter(|o| o.status == Status::SimUnstable)
            .count(),
        ticks_per_s: if total_s > 0.0 {
            total_ticks as f64 / total_s
        } else {
            0.0
        },
    };
    Ok((out, summary))
}

/// The articulation subgoal `i` acts on: of those that satisfy it
/// ([`Subgoal::articulation_candidates`]), the one whose handle, knob or button is nearest the
/// base centre now (ties to the first). "Turn on the stove" is then the burner the robot comes
/// up to, not a fixed one of two to four identical knobs.
///
/// [`Subgoal::articulation_candidates`]: super::tasks::Subgoal::articulation_candidates
fn choose_articulation(env: &KitchenEnv, i: usize) -> String {
    let cands = env.task.subgoals[i].articulation_candidates();
    let b = env.base_pose();
    let dist = |name: &str| {
        let spec = &env.world.spec;
        spec.articulation(name)
            .and_then(|a| Some((a, spec.station(&a.station)?)))
            .map(|(a, st)| {
                let p = st.world_from_station.apply(a.pos_in_station);
                (p[0] - b.x_m).hypot(p[1] - b.y_m)
            })
            .unwrap_or(f64::INFINITY)
    };
    let mut best: Option<(&str, f64)> = None;
    for c in cands {
        let d = dist(c);
        if best.is_none_or(|(_, bd)| d < bd) {
            best = Some((c, d));
        }
    }
    best.map(|(c, _)| c.to_string()).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kitchen::perturb::{Family, Onset, Perturbation, Severity};
    use crate::kitchen::tasks::{self, Predicate};
    use checkvla_obs::wrap_grasp_turn;
    use std::f64::consts::FRAC_PI_4;

    fn world(seed: u64) -> Arc<KitchenWorld> {
        Arc::new(KitchenWorld::build(seed).expect("kitchen builds"))
    }

    #[test]
    fn a_quarter_turn_goes_the_same_way_from_either_side() {
        // an opening a quarter turn, give or take, from a hand pointing ahead
        let turns: Vec<f64> = (-14..=14)
            .map(|i| wrap_grasp_turn(FRAC_PI_2 - 0.05 * i as f64))
            .collect();
        assert!(turns.iter().all(|&t| t > 0.8 && t < 2.4), "{turns:?}");
        // continuous across the bearing 0, where the range [−π/2, π/2) flips the sign
        for w in turns.windows(2) {
            assert!((w[0] - w[1]).abs() < 0.051, "{w:?}");
        }
        let half = |a: f64| (a + FRAC_PI_2).rem_euclid(PI) - FRAC_PI_2;
        assert!(half(FRAC_PI_2 + 0.05) < 0.0 && half(FRAC_PI_2 - 0.05) > 0.0);
        // the same opening modulo π, in [−π/4, 3π/4)
        for i in -40..40 {
            let a = 0.1 * i as f64;
            let t = wrap_grasp_turn(a);
            assert!((-FRAC_PI_4..3.0 * FRAC_PI_4).contains(&t), "{a} -> {t}");
            let k = (a - t) / PI;
            assert!((k - k.round()).abs() < 1e-9, "{a} -> {t}");
        }
    }

    #[test]
    fn the_expert_solves_a_few_tasks() {
        let w = world(3);
        for name in [
            "navigate-to-sink",
            "pick-counter-to-sink",
            "open-drawer",
            "turn-on-stove",
            "press-microwave-button",
        ] {
            let t = tasks::task(name).unwrap();
            let (o, _) =
                run_expert_episode(Arc::clone(&w), &t, 1, 0.0, &ExpertConfig::default()).unwrap();
            assert!(o.success, "{name} in kitchen 3: {o:?}");
        }
    }

    /// "Turn on the stove" names no burner: with `nearest_articulation` the expert turns the
    /// knob nearest its base when the routine starts, and the task succeeds on it, also when
    /// it is not the stove's first; by default it turns the first, and succeeds too.
    #[test]
    fn the_expert_turns_the_knob_nearest_its_base() {
        let t = tasks::task("turn-on-stove").unwrap();
        let mut not_first = 0;
        for seed in 0..6u64 {
            let w = world(seed);
            let env = KitchenEnv::new(Arc::clone(&w), &t, 1, EnvConfig::default()).unwrap();
            let cands: Vec<String> = env.task.subgoals[0]
                .articulation_candidates()
                .iter()
                .map(|c| c.to_string())
                .collect();
            let chosen = choose_articulation(&env, 0);
            let b = env.base_pose();
            let d = |n: &str| {
                let a = w.spec.articulation(n).unwrap();
                let st = w.spec.station(&a.station).unwrap();
                let p = st.world_from_station.apply(a.pos_in_station);
                (p[0] - b.x_m).hypot(p[1] - b.y_m)
            };
            assert!(cands.iter().all(|c| d(&chosen) <= d(c)), "kitchen {seed}");
            for (nearest, want) in [(true, &chosen), (false, &cands[0])] {
                let mut env = KitchenEnv::new(Arc::clone(&w), &t, 1, EnvConfig::default()).unwrap();
                let mut ex = Expert::new(ExpertConfig {
                    nearest_articulation: nearest,
                    ..ExpertConfig::default()
                });
                while env.status == Status::Running {
                    let a = ex.act(&env);
                    env.step(&a).unwrap();
                }
                assert_eq!(env.status, Status::Success, "kitchen {seed}");
                for c in &cands {
                    let on = env.articulation(c)
                        >= tasks::knob_on_at_least(w.spec.articulation(c).unwrap());
                    assert_eq!(on, c == want, "kitchen {seed}: {c} (wanted {want})");
                }
            }
            not_first += usize::from(chosen != cands[0]);
        }
        assert!(
            not_first > 0,
            "some kitchen's nearest knob is not its first"
        );
    }

    #[test]
    fn a_pick_and_place_episode_records_the_grasp_and_the_lift_before_the_place() {
        use crate::kitchen::env::{KitchenEvent, LIFT_M};
        let w = world(3);
        let t = tasks::task("pick-counter-to-sink").unwrap();
        let mut env = KitchenEnv::new(Arc::clone(&w), &t, 0, EnvConfig::default()).unwrap();
        let mut ex = Expert::new(ExpertConfig::default());
        let obj = env.task.object.clone().unwrap();
        let start_z = env.object_pos(&obj)[2];
        // the object starts on a counter and ends in the task's region; in between it is held
        let start = env.object_whereabouts(&obj);
        assert!(start.starts_with("counter"), "{start}");
        let mut events = Vec::new();
        let mut z_at_lift = None;
        let mut while_lifted = None;
        while env.status == Status::Running {
            let a = ex.act(&env);
            for e in env.step(&a).unwrap() {
                if matches!(e, KitchenEvent::Lifted { .. }) {
                    z_at_lift = Some(env.object_pos(&obj)[2]);
                    while_lifted = Some(env.object_whereabouts(&obj));
                }
                events.push((env.tick, e));
            }
        }
        assert_eq!(env.status, Status::Success);
        assert_eq!(while_lifted.as_deref(), Some("held"));
        let region = env.task.subgoals[0].region.clone().unwrap();
        assert_eq!(env.object_whereabouts(&obj), region);
        let first =
            |f: &dyn Fn(&KitchenEvent) -> bool| events.iter().find(|(_, e)| f(e)).map(|(t, _)| *t);
        let grasped = first(&|e| matches!(e, KitchenEvent::Grasped { object } if *object == obj));
        let lifted = first(&|e| matches!(e, KitchenEvent::Lifted { object } if *object == obj));
        let placed = first(&|e| matches!(e, KitchenEvent::SubgoalDone { .. }));
        let (g, l, p) = (grasped.unwrap(), lifted.unwrap(), placed.unwrap());
        assert!(g < l && l < p, "grasp {g}, lift {l}, place {p}: {events:?}");
        // lifted means at least LIFT_M above where the grasp began (the object rests on the
        // counter until then)
        assert!(
            z_at_lift.unwrap() >= start_z + LIFT_M - 0.01,
            "{z_at_lift:?} vs {start_z}"
        );
        // one lift per grasp at most
        let count = |f: &dyn Fn(&KitchenEvent) -> bool| events.iter().filter(|(_, e)| f(e)).count();
        let n_grasps = count(&|e| matches!(e, KitchenEvent::Grasped { .. }));
        let n_lifts = count(&|e| matches!(e, KitchenEvent::Lifted { .. }));
        assert!(
            n_lifts >= 1 && n_lifts <= n_grasps,
            "{n_lifts} lifts, {n_grasps} grasps"
        );
    }

    #[test]
    fn a_round_objects_grasp_does_not_roll_the_wrist_however_far_the_drive_turned_the_base() {
        // kitchen 3, episode 1: an apple, the base turns about 0.8 rad on its way to the stance;
        // with the opening frozen across the heading of the plan the wrist rolled −1.54 rad
        let w = world(3);
        let t = tasks::task("pick-counter-to-sink").unwrap();
        let mut env = KitchenEnv::new(Arc::clone(&w), &t, 1, EnvConfig::default()).unwrap();
        let obj = env.task.object.clone().unwrap();
        let spec = w.spec.objects.iter().find(|o| o.name == obj).unwrap();
        assert!(
            matches!(spec.shape, Shape::Sphere { .. }),
            "{:?}",
            spec.shape
        );
        let mut ex = Expert::new(ExpertConfig::default());
        let yaw0 = env.base_pose().yaw_rad;
        let mut at_grasp = None;
        while env.status == Status::Running {
            let a = ex.act(&env);
            env.step(&a).unwrap();
            if at_grasp.is_none() && env.grasped(&obj) {
                at_grasp = Some((env.base_pose().yaw_rad, env.targets.wrist_roll));
            }
        }
        assert_eq!(env.status, Status::Success);
        let (yaw, roll) = at_grasp.expect("grasped");
        assert!(
            wrap(yaw - yaw0).abs() > 0.5,
            "the drive turned {}",
            wrap(yaw - yaw0)
        );
        assert!(roll.abs() < 0.15, "wrist roll {roll} at the grasp");
    }

    #[test]
    fn the_policys_roll_anchor_reads_the_experts_grasp_roll_off_the_observation() {
        // `encode::roll_anchor` gives the turn from the observation alone (the arm's joints,
        // the object's yaw and extents); at the first tick of the reach its roll target is
        // the one the expert grasps with, boxes and loaves turned, round objects not
        let cfg = checkvla_policy::PolicyConfig {
            roll_anchor_reach_m: 0.9,
            ..Default::default()
        };
        let t = tasks::task("pick-counter-to-sink").unwrap();
        let mut shapes = Vec::new();
        for kitchen in 1..=8 {
            let w = world(kitchen);
            let mut env = KitchenEnv::new(Arc::clone(&w), &t, 1, EnvConfig::default()).unwrap();
            let obj = env.task.object.clone().unwrap();
            let spec = w.spec.objects.iter().find(|o| o.name == obj).unwrap();
            let mut ex = Expert::new(ExpertConfig::default());
            let mut predicted = None;
            let mut at_grasp = None;
            while env.status == Status::Running && at_grasp.is_none() {
                let obs = env.observe();
                if predicted.is_none() && ex.stage() == Stage::PreGrasp {
                    let turn =
                        checkvla_policy::encode::roll_anchor(&cfg, &obs).unwrap_or_else(|| {
                            panic!("kitchen {kitchen}: no roll anchor at the stance")
                        });
                    predicted = Some(obs.proprio.wrist_roll as f64 + turn as f64);
                }
                let a = ex.act(&env);
                env.step(&a).unwrap();
                if env.grasped(&obj) {
                    at_grasp = Some(env.targets.wrist_roll);
                }
            }
            let (p, g) = (predicted.expect("a reach"), at_grasp.expect("a grasp"));
            assert!(
                (p - g).abs() < 0.1,
                "kitchen {kitchen} {:?}: anchor {p:+.3}, grasp {g:+.3}",
                spec.shape
            );
            shapes.push((spec.shape, g));
        }
        let turned = shapes.iter().filter(|(_, g)| g.abs() > 0.3).count();
        assert!(turned >= 1, "no grasp turned the wrist: {shapes:?}");
    }

    #[test]
    fn a_stance_jitter_moves_the_grasp_across_the_hands_reach_and_the_expert_still_grasps() {
        // where the object stands in the base frame (x, y) as the hand starts to close: exact
        // stances put it at nearly the same spot every time, jittered ones spread it over
        // centimetres, and the expert still solves the task
        let w = world(3);
        let t = tasks::task("pick-counter-to-sink").unwrap();
        let grasp_at = |jitter: f64, seed: u64| {
            let mut env = KitchenEnv::new(Arc::clone(&w), &t, seed, EnvConfig::default()).unwrap();
            let mut ex = Expert::new(ExpertConfig {
                stance_jitter_m: jitter,
                stance_seed: seed,
                ..ExpertConfig::default()
            });
            let mut at = None;
            while env.status == Status::Running {
                let a = ex.act(&env);
                if at.is_none() && ex.stage == Stage::Close {
                    let obj = env.task.object.clone().unwrap();
                    let p = env.to_base(env.object_pos(&obj));
                    at = Some([p[0], p[1]]);
                }
                env.step(&a).unwrap();
            }
            (env.status, at.expect("the expert closed the hand"))
        };
        let (mut exact, mut jittered) = (Vec::new(), Vec::new());
        for seed in 0..4 {
            let (s0, b0) = grasp_at(0.0, seed);
            let (s1, b1) = grasp_at(0.10, seed);
            assert_eq!(s0, Status::Success);
            assert_eq!(s1, Status::Success, "seed {seed}: the jittered stance");
            exact.push(b0);
            jittered.push(b1);
        }
        let spread = |v: &[[f64; 2]]| {
            let mx = v.iter().map(|p| p[0]).sum::<f64>() / v.len() as f64;
            let my = v.iter().map(|p| p[1]).sum::<f64>() / v.len() as f64;
            v.iter()
                .map(|p| (p[0] - mx).hypot(p[1] - my))
                .fold(0.0, f64::max)
        };
        assert!(spread(&exact) < 0.02, "exact stances: {exact:?}");
        assert!(spread(&jittered) > 0.02, "jittered stances: {jittered:?}");
        assert!(
            spread(&jittered) < 0.10 * 2f64.sqrt() + 0.03,
            "{jittered:?}"
        );
        assert!(check_stance_jitter(0.2).is_err() && check_stance_jitter(-0.01).is_err());
    }

    #[test]
    fn synchronised_stage_switches_start_each_stage_at_a_chunk_boundary_and_the_expert_still_finishes(
    ) {
        // with subgoal_sync_period = 50, from the tick a later subgoal becomes the current one
        // up to the next multiple of 50 (or an earlier change of subgoal) its routine stays in
        // its first stage (the hand freed) and ends the window standing still; without it the
        // routine goes past its first stage at once
        let w = world(3);
        let run = |task: &str, period: u64, seed: u64| {
            let t = tasks::task(task).unwrap();
            let mut env = KitchenEnv::new(Arc::clone(&w), &t, seed, EnvConfig::default()).unwrap();
            let mut ex = Expert::new(ExpertConfig {
                subgoal_sync_period: period,
                ..ExpertConfig::default()
            });
            let mut cur = env.task_state.current();
            // per forward switch off a boundary: (switch tick, window end, left the first
            // stage in the window?, moved at the window's last tick?)
            let mut windows: Vec<(u64, u64, bool, bool)> = Vec::new();
            while env.status == Status::Running {
                let now = env.task_state.current();
                if now != cur {
                    if let Some(w) = windows.last_mut() {
                        w.1 = w.1.min(env.tick);
                    }
                    if now > cur && now.is_some() && env.tick % 50 != 0 {
                        windows.push((env.tick, env.tick.div_ceil(50) * 50, false, false));
                    }
                }
                cur = now;
                let a = ex.act(&env);
                if let Some(w) = windows.last_mut().filter(|w| env.tick < w.1) {
                    w.2 |= ex.stage() != Stage::Clear;
                    w.3 = a
                        .iter()
                        .enumerate()
                        .any(|(c, v)| c != action::GRIPPER && *v != 0.0);
                }
                env.step(&a).unwrap();
            }
            (env.status, windows)
        };
        let mut long = 0;
        for task in ["close-drawer-and-cabinet", "start-cooking", "heat-object"] {
            let (s0, w0) = run(task, 0, 0);
            let (s1, w1) = run(task, 50, 0);
            assert_eq!(s0, Status::Success, "{task}");
            assert_eq!(s1, Status::Success, "{task}: synchronised stage switches");
            assert!(!w1.is_empty(), "{task}: no stage switch off a boundary");
            for &(t0, t1, left, moved) in &w1 {
                assert!(!left, "{task}: {w1:?}");
                if t1 - t0 >= 25 && t1 % 50 == 0 {
                    long += 1;
                    assert!(!moved, "{task}: {w1:?}");
                }
            }
            assert!(w0.iter().any(|&(_, _, left, _)| left), "{task}: {w0:?}");
        }
        assert!(long > 0, "no stage switch left a long wait");
    }

    #[test]
    fn synchronised_stances_start_every_reach_at_a_chunk_boundary_and_the_expert_still_places() {
        // with stance_sync_period = 50 the pre-grasp and the pre-place stages (the arm leaving
        // its driving pose at a stance) begin at ticks that are multiples of 50, with the base
        // still in between; without it they begin wherever the drive ends
        let w = world(3);
        let run = |task: &str, period: u64, seed: u64| {
            let t = tasks::task(task).unwrap();
            let mut env = KitchenEnv::new(Arc::clone(&w), &t, seed, EnvConfig::default()).unwrap();
            let mut ex = Expert::new(ExpertConfig {
                stance_sync_period: period,
                stance_seed: seed,
                ..ExpertConfig::default()
            });
            let mut starts = Vec::new();
            let mut last = ex.stage();
            // base speed (m/s) over the ticks just before each start
            let mut speed_before = Vec::new();
            let mut speeds = std::collections::VecDeque::new();
            while env.status == Status::Running {
                let a = ex.act(&env);
                if ex.stage() != last && matches!(ex.stage(), Stage::PreGrasp | Stage::PrePlace) {
                    // the new stage's first action is the next tick's
                    starts.push(env.tick + 1);
                    speed_before.push(speeds.iter().copied().fold(0.0, f64::max));
                }
                last = ex.stage();
                let p0 = env.base_pose();
                env.step(&a).unwrap();
                let p1 = env.base_pose();
                speeds.push_back((p1.x_m - p0.x_m).hypot(p1.y_m - p0.y_m) * 10.0);
                if speeds.len() > 3 {
                    speeds.pop_front();
                }
            }
            (env.status, starts, speed_before, env.tick)
        };
        let (mut longer, mut off_boundary) = (0, 0);
        for seed in 0..3 {
            let (s0, starts0, _, ticks0) = run("pick-counter-to-sink", 0, seed);
            let (s1, starts1, speed1, ticks1) = run("pick-counter-to-sink", 50, seed);
            assert_eq!(s0, Status::Success);
            assert_eq!(s1, Status::Success, "seed {seed}: synchronised stances");
            assert_eq!(
                starts1.len(),
                2,
                "one pick and one place stance: {starts1:?}"
            );
            assert!(starts1.iter().all(|t| t % 50 == 0), "{starts1:?}");
            assert!(
                speed1.iter().all(|&v| v < 0.05),
                "base moving at the start: {speed1:?}"
            );
            assert_eq!(starts0.len(), 2);
            off_boundary += starts0.iter().filter(|&&t| t % 50 != 0).count();
            longer += usize::from(ticks1 > ticks0);
        }
        // unsynchronised reaches start anywhere; waiting costs time in most episodes
        assert!(
            off_boundary >= 5,
            "{off_boundary} of 6 unsynchronised starts off a boundary"
        );
        assert!(longer >= 2, "{longer}");
    }

    #[test]
    fn segment_distances_and_the_tucked_hand_sweep() {
        // crossing, parallel, touching at an end, and a point
        assert_eq!(
            seg_seg_dist([0.0, -1.0], [0.0, 1.0], [-1.0, 0.0], [1.0, 0.0]),
            0.0
        );
        assert!((seg_seg_dist([0.0, 0.0], [1.0, 0.0], [0.0, 0.3], [1.0, 0.3]) - 0.3).abs() < 1e-12);
        assert!((seg_seg_dist([0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]) - 1.0).abs() < 1e-12);
        assert!((seg_seg_dist([0.0, 0.0], [1.0, 0.0], [0.5, 0.2], [0.5, 0.2]) - 0.2).abs() < 1e-12);
        // a post 0.4 m ahead and 0.2 m left of the path: the hand (0.30-0.50 m ahead) passes it
        // at 0.2 m going straight, and meets it when the base turns toward it on the spot
        let post = [Capsule2 {
            a: [1.4, 0.2],
            b: [1.4, 0.2],
            r: 0.03,
        }];
        let at = |x: f64, yaw: f64| Pose2 {
            x_m: x,
            y_m: 0.0,
            yaw_rad: yaw,
        };
        let straight = tuck_clearance(&post, at(0.0, 0.0), at(2.0, 0.0));
        assert!((straight - 0.17).abs() < 1e-9, "{straight}");
        let turning = tuck_clearance(&post, at(1.0, 0.0), at(1.0, 0.6));
        assert!(turning < 0.0, "{turning}");
    }

    #[test]
    fn the_expert_recovers_in_cornered_and_cramped_kitchens() {
        // close-cabinet 299: the door stands open by the south wall and the stance on its
        // hinge side is 43 cm out of reach; open-cabinet 497: the pull backs the base away;
        // pick-counter-to-microwave 152: the first turn catches a finger on the microwave and
        // the drive stalls; going round the pulled door, open-cabinet 37: the palm drives the
        // door on and the arm turns the base, 448: the hand stops out of reach (both: the hand
        // moves on to its next waypoint); open-cabinet 252: with that rule alone the door
        // stopped at 0.946 open, beyond the reach of the push (the base steps in);
        // store-in-cabinet 232 and 234: the opened door is brushed or swept back toward closed
        // before the box is carried in (it is opened again), and in 232 on another seed the
        // palm, drawn in beside the base, still pressed on the door's inside and the next drive
        // dragged it back (the clear backs off inward); pick-counter-to-microwave 116 and 7
        // (validation kitchens): the microwave door stands open beside the object, and a
        // diagonal approach (116 also leaving the stance with the cup) swept the tucked hand
        // into its panel or handle, and in 7 the handle stood in front of the stance itself
        // (straight approach and exit, a 6 cm sidestep)
        for (name, kitchen, seed) in [
            ("pick-counter-to-microwave", 116, 4147413543978495114),
            ("pick-counter-to-microwave", 7, 8502099108915340456),
            ("store-in-cabinet", 232, 7774064181650846807),
            ("store-in-cabinet", 234, 7774064181650846808),
            ("store-in-cabinet", 232, 17511437125486707715),
            ("open-cabinet", 37, 13942075065423867995),
            ("open-cabinet", 448, 13942075065423868025),
            ("open-cabinet", 252, 13942075065423868011),
            ("close-cabinet", 299, 3962023812499842551),
            ("open-cabinet", 497, 3962023812499842565),
            ("pick-counter-to-microwave", 152, 3962023812499842538),
        ] {
            let t = tasks::task(name).unwrap();
            let (o, _) =
                run_expert_episode(world(kitchen), &t, seed, 0.0, &ExpertConfig::default())
                    .unwrap();
            assert!(o.success, "{name} in kitchen {kitchen}: {o:?}");
        }
    }

    #[test]
    fn a_wider_start_varies_base_and_torso_and_the_expert_still_solves_the_task() {
        let w = world(3);
        let t = tasks::task("open-drawer").unwrap();
        let wide = EnvConfig {
            init_base_jitter_m: Some(0.06),
            init_torso_range_m: Some([0.0, 0.3]),
            ..EnvConfig::default()
        };
        let start = |cfg: &EnvConfig, seed: u64| {
            let env = KitchenEnv::new(Arc::clone(&w), &t, seed, cfg.clone()).unwrap();
            (env.base_pose(), env.observe().proprio.torso_m)
        };
        let narrow: Vec<_> = (0..8).map(|s| start(&EnvConfig::default(), s)).collect();
        let wider: Vec<_> = (0..8).map(|s| start(&wide, s)).collect();
        let spread = |v: &[(crate::kitchen::layout::Pose2, f32)]| {
            let xs: Vec<f64> = v.iter().map(|(p, _)| p.x_m).collect();
            let max = xs.iter().cloned().fold(f64::MIN, f64::max);
            let min = xs.iter().cloned().fold(f64::MAX, f64::min);
            max - min
        };
        assert!(
            narrow.iter().all(|(_, z)| (z - 0.40).abs() < 0.01),
            "default: the home lift, {narrow:?}"
        );
        assert!(spread(&narrow) <= 0.04 + 1e-9);
        assert!(spread(&wider) > 0.05, "base x spread {}", spread(&wider));
        assert!(wider.iter().all(|(_, z)| (-0.01..=0.31).contains(z)));
        assert!(
            wider.iter().any(|(_, z)| *z > 0.1),
            "some torso starts raised"
        );
        // the same seed gives the same start
        assert_eq!(start(&wide, 5), start(&wide, 5));
        let mut env = KitchenEnv::new(Arc::clone(&w), &t, 2, wide.clone()).unwrap();
        let mut ex = Expert::new(ExpertConfig::default());
        while env.status == Status::Running {
            let a = ex.act(&env);
            env.step(&a).unwrap();
        }
        assert_eq!(env.status, Status::Success);
        // an inverted range or a negative jitter is refused by name, not a panic in the sampler
        for (bad, key) in [
            (
                EnvConfig {
                    init_torso_range_m: Some([0.3, 0.1]),
                    ..EnvConfig::default()
                },
                "init_torso_range_m",
            ),
            (
                EnvConfig {
                    init_base_jitter_m: Some(-0.1),
                    ..EnvConfig::default()
                },
                "init_base_jitter_m",
            ),
        ] {
            let e = KitchenEnv::new(Arc::clone(&w), &t, 0, bad)
                .err()
                .unwrap()
                .to_string();
            assert!(e.contains(key), "{e}");
        }
    }

    #[test]
    fn the_head_sees_behind_the_robot_and_through_its_own_arm() {
        // the rear head camera: entities behind the base (x < 0) are observed; the front
        // camera alone (~134° wide) could never see them
        let mut behind = 0;
        // the arm is masked out of the view: at a sink pick-place start the robot stands at
        // the sink with its arm stowed between the head camera and the basin
        let mut sink_seen = 0;
        let n = 6;
        for seed in 0..n {
            let w = world(40 + seed);
            let t = tasks::task("navigate-to-stove").unwrap();
            let env = KitchenEnv::new(Arc::clone(&w), &t, seed, EnvConfig::default()).unwrap();
            behind += env
                .observe()
                .entities
                .iter()
                .filter(|e| e.p_in_base[0] < -0.2)
                .count();
            let t = tasks::task("pick-sink-to-counter").unwrap();
            let env = KitchenEnv::new(Arc::clone(&w), &t, seed, EnvConfig::default()).unwrap();
            sink_seen += env.observe().entities.iter().any(|e| e.category == "sink") as usize;
        }
        assert!(behind > 0, "nothing behind the robot seen in {n} kitchens");
        assert!(sink_seen >= 5, "sink seen at {sink_seen} of {n} starts");
    }

    #[test]
    fn an_expert_episode_is_bit_identical_for_the_same_seed() {
        let w = world(3);
        let t = tasks::task("pick-counter-to-sink").unwrap();
        let run = || {
            let mut env = KitchenEnv::new(Arc::clone(&w), &t, 5, EnvConfig::default()).unwrap();
            let mut ex = Expert::new(ExpertConfig::default());
            let mut rng = ChaCha8Rng::seed_from_u64(9);
            let mut trace = Vec::new();
            for _ in 0..80 {
                let (clean, noisy) = ex.act_noisy(&env, &mut rng, 0.1);
                env.step(&noisy).unwrap();
                trace.push((clean, noisy, env.data.qpos().to_vec()));
            }
            trace
        };
        let (a, b) = (run(), run());
        for (k, (x, y)) in a.iter().zip(&b).enumerate() {
            assert_eq!(x.0, y.0, "clean action at tick {k}");
            assert_eq!(x.1, y.1, "executed action at tick {k}");
            let same =
                x.2.iter()
                    .zip(&y.2)
                    .all(|(p, q)| p.to_bits() == q.to_bits());
            assert!(same, "state differs at tick {k}");
        }
        assert!(a.iter().any(|x| x.0 != x.1), "noise was injected");
    }

    /// A restored episode replays bit for bit (restore → run → diverge → restore → replay).
    /// Against the never-restored continuation it agrees only to ~1 ulp per tick: MuJoCo 2.2.2
    /// keeps derived data that a state snapshot does not carry.
    #[test]
    fn snapshot_diverge_restore_replays_bit_identically() {
        let w = world(3);
        let t = tasks::task("pick-counter-to-sink").unwrap();
        let mut env = KitchenEnv::new(Arc::clone(&w), &t, 2, EnvConfig::default()).unwrap();
        let mut ex = Expert::new(ExpertConfig::default());
        for _ in 0..40 {
            let a = ex.act(&env);
            env.step(&a).unwrap();
        }
        let snap = env.snapshot();
        env.restore(&snap).unwrap();
        let mut actions = Vec::new();
        let mut states = Vec::new();
        let mut grasps = Vec::new();
        for _ in 0..25 {
            let a = ex.act(&env);
            env.step(&a).unwrap();
            actions.push(a);
            states.push(env.data.qpos().to_vec());
            grasps.push(env.pad_forces(None));
        }
        // diverge
        env.restore(&snap).unwrap();
        for k in 0..10 {
            let mut a = [0.0f32; action::DIM];
            a[k % action::DIM] = 1.0;
            env.step(&a).unwrap();
        }
        env.restore(&snap).unwrap();
        for (k, a) in actions.iter().enumerate() {
            env.step(a).unwrap();
            let same = env
                .data
                .qpos()
                .iter()
                .zip(&states[k])
                .all(|(p, q)| p.to_bits() == q.to_bits());
            assert!(same, "replay differs at tick {k}");
            assert_eq!(env.pad_forces(None), grasps[k]);
        }
    }

    #[test]
    fn every_perturbation_family_acts_at_its_onset_and_records_it() {
        let w = world(3);
        let t = tasks::task("pick-counter-to-sink").unwrap();
        let onset = 6u64;
        let hold = [0.0f32; action::DIM];
        let mut nominal = KitchenEnv::new(Arc::clone(&w), &t, 4, EnvConfig::default()).unwrap();
        let mut nom_states = Vec::new();
        let mut nom_obs = Vec::new();
        for _ in 0..onset + 2 {
            nominal.step(&hold).unwrap();
            nom_states.push((nominal.data.qpos().to_vec(), nominal.data.qvel().to_vec()));
            nom_obs.push(nominal.observe());
        }
        for f in Family::ALL {
            let mut env = KitchenEnv::new(Arc::clone(&w), &t, 4, EnvConfig::default()).unwrap();
            env.set_perturbation(Perturbation {
                family: f,
                severity: Severity::Medium,
                onset: Onset::Tick { tick: onset },
                seed: 3,
            });
            let mut onset_event = None;
            let mut changed = false;
            for k in 0..onset + 2 {
                let ev = env.step(&hold).unwrap();
                if ev.iter().any(|e| {
                    matches!(
                        e,
                        crate::kitchen::env::KitchenEvent::PerturbationOnset { .. }
                    )
                }) {
                    onset_event = Some(env.tick - 1);
                }
                let (q, v) = &nom_states[k as usize];
                let differs = env.data.qpos() != q.as_slice() || env.data.qvel() != v.as_slice();
                if k < onset {
                    assert!(!differs, "{f:?} changed the state before its onset");
                }
                if matches!(f, Family::CameraJitter | Family::BriefOcclusion) {
                    // observation-level shifts: active in the observations from the onset on
                    let _ = &nom_obs;
                    changed |= env
                        .perturb
                        .as_ref()
                        .and_then(|p| p.observation_effect(env.tick))
                        == Some(f);
                } else {
                    changed |= differs;
                }
            }
            let rec = env.perturb.as_ref().and_then(|p| p.onset_tick);
            assert_eq!(rec, Some(onset), "{f:?} onset tick recorded");
            assert_eq!(onset_event, Some(onset), "{f:?} onset event");
            assert!(changed, "{f:?} had no effect");
        }
    }

    #[test]
    fn predicates_hold_on_a_real_scene() {
        let w = world(3);
        let t = tasks::task("pick-counter-to-sink").unwrap();
        let mut env = KitchenEnv::new(Arc::clone(&w), &t, 1, EnvConfig::default()).unwrap();
        let sg = env.task.subgoals[0].clone();
        let obj = env.task.object.clone().unwrap();
        assert!(!sg.predicate.holds(&env), "starts outside the sink");
        // put the object in the middle of the basin, resting
        let region = sg.region.clone().unwrap();
        let r = w.region(&region).unwrap().clone();
        let bp = env.data.xpos(r.body);
        let bm = env.data.xmat(r.body);
        let c = mat_vec(&bm, r.center_in_body);
        let floor = bp[2] + c[2] - r.half_size_m[2];
        let o = w.object(&obj).unwrap().clone();
        let hh = w.spec.object(&obj).unwrap().shape.half_height_m();
        {
            let q = env.data.qpos_mut();
            q[o.qadr] = bp[0] + c[0];
            q[o.qadr + 1] = bp[1] + c[1];
            q[o.qadr + 2] = floor + hh + 0.003;
        }
        env.data.forward().unwrap();
        for _ in 0..5 {
            env.step(&[0.0f32; action::DIM]).unwrap();
        }
        assert!(env.in_region(&region, env.object_pos(&obj), 0.005));
        assert!(sg.predicate.holds(&env), "object in the sink, gripper far");
        assert_eq!(env.status, Status::Success);
        // articulation predicate on a real drawer
        let d = w
            .articulations
            .iter()
            .find(|a| a.kind == ArticulationKind::Drawer)
            .unwrap()
            .clone();
        let open = Predicate::Articulation {
            name: d.name.clone(),
            at_least: Some(tasks::OPEN_AT_LEAST),
            at_most: None,
            also: Vec::new(),
        };
        assert!(!open.holds(&env));
        env.data.qpos_mut()[d.dof.qadr] = d.range.1;
        env.data.forward().unwrap();
        assert!(open.holds(&env));
        // base-at predicate
        let nav = w
            .spec
            .station_of_kind(StationKind::Sink)
            .unwrap()
            .nav_pose_in_world;
        let at = Predicate::BaseAt {
            pose: nav,
            tol_m: 0.15,
            tol_yaw_rad: 0.3,
        };
        assert!(at.holds(&env), "the sink task starts at the sink");
    }
}
