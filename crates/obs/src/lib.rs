//! checkvla-obs: the observation the robot's policy and monitor receive. It is plain data built
//! by the kitchen from what the robot can sense (proprioception, objects and fixture parts its
//! cameras can see, the instruction): it has no path to privileged simulator state.
//! Frames: `*_in_base` is the robot base frame (x forward, y left, z up; origin on the floor
//! under the base centre). Units: metres, radians, seconds.

use serde::{Deserialize, Serialize};

/// Which camera saw an entity.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Seen {
    Head,
    Wrist,
    Both,
}

/// What an entity is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EntityKind {
    /// a movable object (fruit, cup, ...)
    Object,
    /// a part of a fixture (drawer handle, door handle, button, knob, region marker)
    FixturePart,
}

/// One visible thing.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Entity {
    pub kind: EntityKind,
    /// category name, e.g. "apple", "cup", "drawer handle", "microwave button"
    pub category: String,
    pub seen: Seen,
    pub p_in_base: [f32; 3],
    /// heading about base z, rad
    pub yaw_in_base: f32,
    /// bounding half-extents, m
    pub half_size: [f32; 3],
    /// normalised articulation state in [0, 1] for fixture parts (0 closed, 1 open), else 0
    pub state: f32,
    /// the entity is held between the gripper fingers (from touch sensing of the fingers)
    pub in_gripper: bool,
}

impl Entity {
    /// An object the head camera sees, axis-aligned with the base, not held.
    pub fn head_object(category: &str, p_in_base: [f32; 3], half_size: [f32; 3]) -> Self {
        Entity {
            kind: EntityKind::Object,
            category: category.into(),
            seen: Seen::Head,
            p_in_base,
            yaw_in_base: 0.0,
            half_size,
            state: 0.0,
            in_gripper: false,
        }
    }
}

/// Proprioception: what the robot knows about its own body.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Proprio {
    /// base velocity in the base frame: vx, vy (m/s), yaw rate (rad/s)
    pub base_vel: [f32; 3],
    /// base pose from odometry in the episode's start frame: x, y (m), yaw (rad)
    pub base_odom: [f32; 3],
    /// torso lift height, m
    pub torso_m: f32,
    /// arm joint positions, rad
    pub arm_q: Vec<f32>,
    /// gripper opening, 0 closed .. 1 open
    pub gripper: f32,
    /// end-effector position in the base frame, m
    pub ee_in_base: [f32; 3],
    /// hand pitch, rad: 0 points the gripper forward (horizontal), −π/2 points it down
    pub hand_pitch: f32,
    /// wrist roll about the gripper's approach axis, rad
    pub wrist_roll: f32,
    /// finger contact force magnitude, N (touch sensing)
    pub grip_force_n: f32,
}

impl Proprio {
    /// Flat vector in a fixed layout: base_vel(3), base_odom(3, yaw as sin, cos: 4), torso(1),
    /// arm_q(n), gripper(1), ee_in_base(3), hand pitch (1), wrist roll as sin, cos (2),
    /// grip force (1).
    pub fn to_vec(&self) -> Vec<f32> {
        let mut v = Vec::with_capacity(16 + self.arm_q.len());
        v.extend_from_slice(&self.base_vel);
        v.extend_from_slice(&[
            self.base_odom[0],
            self.base_odom[1],
            self.base_odom[2].sin(),
            self.base_odom[2].cos(),
        ]);
        v.push(self.torso_m);
        v.extend_from_slice(&self.arm_q);
        v.push(self.gripper);
        v.extend_from_slice(&self.ee_in_base);
        v.push(self.hand_pitch);
        v.extend_from_slice(&[self.wrist_roll.sin(), self.wrist_roll.cos()]);
        v.push(self.grip_force_n / 15.0);
        v
    }
}

/// One observation at a control tick.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    /// control tick (100 ms each) since the episode started
    pub tick: u64,
    pub proprio: Proprio,
    /// everything the head and wrist cameras see, in a deterministic order
    pub entities: Vec<Entity>,
    /// the full task instruction
    pub instruction: String,
    /// the prompt of the current subtask (the policy's language input for composite tasks)
    pub subtask: String,
    /// optional low-resolution z-depth images (row-major), m
    pub head_depth: Option<Vec<f32>>,
    pub wrist_depth: Option<Vec<f32>>,
    /// optional planar range scan around the base (a 2-D lidar on the base, not privileged):
    /// ray i points at base-frame heading 2πi/n from the base centre at [`RANGE_SCAN_HEIGHT_M`],
    /// the distance to the first fixture, object or wall, m, capped at [`RANGE_SCAN_MAX_M`].
    /// Left out of serialised observations when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub range_scan: Option<Vec<f32>>,
}

/// Height of the planar range scan above the floor, m: below the counter tops (0.9 m), so a
/// ray meets the counter fronts, cabinets, the dining counter and the walls.
pub const RANGE_SCAN_HEIGHT_M: f32 = 0.35;
/// Range of the planar scan, m (a ray that meets nothing reports this).
pub const RANGE_SCAN_MAX_M: f32 = 4.0;
/// Most rays a planar scan may have.
pub const RANGE_SCAN_MAX_RAYS: usize = 360;

/// The action space: M = 10 channels, each normalised to [−1, 1]. Channels 0..3 form the
/// mobility group, 3..10 the manipulation group (the rewriter's λ_m uses the grouping).
/// The arm is a yaw–pitch–pitch–pitch–roll chain: the hand's heading follows the shoulder yaw,
/// so the end effector is commanded by position, hand pitch and wrist roll.
///
/// | ch | meaning                                  | scale at ±1                   |
/// |----|------------------------------------------|-------------------------------|
/// | 0  | base forward velocity (base x)           | `BASE_LIN_MPS` m/s            |
/// | 1  | base lateral velocity (base y)           | `BASE_LIN_MPS` m/s            |
/// | 2  | base yaw rate                            | `BASE_YAW_RADPS` rad/s        |
/// | 3  | end-effector dx (base frame)             | `EE_STEP_M` m per tick        |
/// | 4  | end-effector dy (base frame)             | `EE_STEP_M` m per tick        |
/// | 5  | end-effector dz (base frame)             | `EE_STEP_M` m per tick        |
/// | 6  | hand pitch change                        | `PITCH_STEP_RAD` rad per tick |
/// | 7  | wrist roll change                        | `ROLL_STEP_RAD` rad per tick  |
/// | 8  | gripper: −1 close, +1 open               | target opening (a + 1) / 2    |
/// | 9  | torso lift dz                            | `TORSO_STEP_M` m per tick     |
pub mod action {
    pub const DIM: usize = 10;
    pub const MOBILITY: std::ops::Range<usize> = 0..3;
    pub const MANIPULATION: std::ops::Range<usize> = 3..10;
    pub const BASE_LIN_MPS: f32 = 0.5;
    pub const BASE_YAW_RADPS: f32 = 1.0;
    pub const EE_STEP_M: f32 = 0.04;
    pub const PITCH_STEP_RAD: f32 = 0.2;
    pub const ROLL_STEP_RAD: f32 = 0.3;
    pub const TORSO_STEP_M: f32 = 0.03;
    pub const GRIPPER: usize = 8;
    /// Short names of the channels, in order (for logs and plots).
    pub const NAMES: [&str; DIM] = [
        "base forward",
        "base lateral",
        "base yaw",
        "hand dx",
        "hand dy",
        "hand dz",
        "hand pitch",
        "wrist roll",
        "gripper",
        "torso",
    ];
    /// control period, s
    pub const DT_S: f32 = 0.1;

    /// Is channel `c` a mobility channel?
    pub fn is_mobility(c: usize) -> bool {
        MOBILITY.contains(&c)
    }
}

/// `a` modulo π, in [−π/4, 3π/4): the turn of a symmetric top-down gripper's opening. Taken
/// in [−π/2, π/2), a quarter turn's sign flipped with a few degrees of the object's yaw (or,
/// when round objects' openings were frozen at the plan, of the base's heading then), and the
/// demonstrations rolled the wrist +π/2 or −π/2 for nearly the same scene: a policy trained on
/// them learnt the mean of the two, no roll at all. Here a quarter turn lies mid-range and
/// always goes one way; the range ends where boxes, loaves and straws of some yaws still fall,
/// which no rule avoids.
pub fn wrap_grasp_turn(a: f64) -> f64 {
    use std::f64::consts::{FRAC_PI_4, PI};
    (a + FRAC_PI_4).rem_euclid(PI) - FRAC_PI_4
}

/// The wrist roll target that turns a downward gripper's opening from heading `current` to
/// `wanted` (rad, one frame), from the roll `roll`: the turn is [`wrap_grasp_turn`]'s, and a
/// target beyond ±2.9 rad (the joint's ±3 range) turns the other way by π. A roll of +r turns
/// a downward opening by −r. The scripted expert rolls to it; the policy's roll anchor
/// (`checkvla_policy::encode::roll_anchor`) computes it from the observation.
pub fn grasp_roll_target(current: f64, wanted: f64, roll: f64) -> f64 {
    use std::f64::consts::PI;
    let r = roll - wrap_grasp_turn(wanted - current);
    if r > 2.9 {
        r - PI
    } else if r < -2.9 {
        r + PI
    } else {
        r
    }
}

/// The nominal proprioceptive rollout ŝ_{t+1} = f(ŝ_t, a_t): a deterministic integrator of the
/// commanded action assuming every command is tracked exactly (no contact, no limits except the
/// gripper's [0, 1]). The world model conditions on it; it is not a simulator.
pub fn nominal_step(s: &Proprio, a: &[f32]) -> Proprio {
    use action::*;
    let a = |i: usize| a.get(i).copied().unwrap_or(0.0).clamp(-1.0, 1.0);
    let mut n = s.clone();
    let (vx, vy, wz) = (
        a(0) * BASE_LIN_MPS,
        a(1) * BASE_LIN_MPS,
        a(2) * BASE_YAW_RADPS,
    );
    let yaw = s.base_odom[2];
    n.base_vel = [vx, vy, wz];
    n.base_odom[0] += (yaw.cos() * vx - yaw.sin() * vy) * DT_S;
    n.base_odom[1] += (yaw.sin() * vx + yaw.cos() * vy) * DT_S;
    n.base_odom[2] += wz * DT_S;
    for i in 0..3 {
        n.ee_in_base[i] += a(3 + i) * EE_STEP_M;
    }
    n.hand_pitch += a(6) * PITCH_STEP_RAD;
    n.wrist_roll += a(7) * ROLL_STEP_RAD;
    n.gripper = 0.5 * (a(8) + 1.0);
    n.torso_m += a(9) * TORSO_STEP_M;
    n.ee_in_base[2] += a(9) * TORSO_STEP_M;
    n
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nominal_rollout_integrates_base_and_end_effector_commands() {
        let s = Proprio {
            arm_q: vec![0.0; 5],
            ..Default::default()
        };
        let mut a = vec![0.0; action::DIM];
        a[0] = 1.0;
        a[5] = 0.5;
        a[8] = -1.0;
        let n = nominal_step(&s, &a);
        assert!((n.base_odom[0] - 0.05).abs() < 1e-6);
        assert!((n.ee_in_base[2] - 0.02).abs() < 1e-6);
        assert_eq!(n.gripper, 0.0);
        assert_eq!(n.proprio_dim_check(), n.to_vec().len());
    }

    #[test]
    fn a_window_is_on_label_only_without_off_label_ticks() {
        let t = Trajectory {
            task: "t".into(),
            kitchen_seed: 0,
            episode_seed: 0,
            observations: vec![],
            actions: vec![],
            chunk_starts: vec![0],
            success: true,
            label: TrajectoryLabel::Nominal,
            failure_tick: None,
            off_label_ticks: vec![10, 11, 12],
            success_tick: None,
        };
        assert!(t.window_on_label(0, 10));
        assert!(!t.window_on_label(0, 11));
        assert!(!t.window_on_label(12, 5));
        assert!(t.window_on_label(13, 50));
        // the field is optional on disk: older files without it read as all on-label
        let mut v = serde_json::to_value(&t).unwrap();
        v.as_object_mut().unwrap().remove("off_label_ticks");
        let back: Trajectory = serde_json::from_value(v).unwrap();
        assert!(back.window_on_label(0, 100));
    }

    #[test]
    fn windows_start_before_the_success_of_a_continued_demonstration() {
        let obs = Observation::default();
        let mut t = Trajectory {
            task: "t".into(),
            kitchen_seed: 0,
            episode_seed: 0,
            observations: vec![obs; 30],
            actions: vec![vec![0.0; action::DIM]; 30],
            chunk_starts: vec![0],
            success: true,
            label: TrajectoryLabel::Nominal,
            failure_tick: None,
            off_label_ticks: vec![],
            success_tick: None,
        };
        assert_eq!(t.window_starts(), 30);
        // not written when absent, so older files and readers are unaffected
        assert!(!serde_json::to_string(&t).unwrap().contains("success_tick"));
        t.success_tick = Some(12);
        assert_eq!(t.window_starts(), 12);
        let back: Trajectory = serde_json::from_str(&serde_json::to_string(&t).unwrap()).unwrap();
        assert_eq!(back.success_tick, Some(12));
    }
}

impl Proprio {
    /// Length of [`Proprio::to_vec`] for this arm.
    pub fn proprio_dim_check(&self) -> usize {
        16 + self.arm_q.len()
    }
}

/// What kind of trajectory a recorded episode is (the risk head's training classes).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "class", rename_all = "snake_case")]
pub enum TrajectoryLabel {
    /// unperturbed execution that succeeded
    Nominal,
    /// unperturbed execution that failed; `onset_tick` from the automatic onset rule
    NaturalFailure { onset_tick: Option<u64> },
    /// a physics-level perturbation with annotated onset; `benign` shifts should not matter
    Perturbed {
        family: String,
        severity: String,
        onset_tick: u64,
        benign: bool,
    },
}

/// A recorded episode: what the policy, encoder, world model and risk head train on.
/// `observations[t]` is seen at tick t; `actions[t]` is executed from tick t to t + 1.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Trajectory {
    pub task: String,
    pub kitchen_seed: u64,
    pub episode_seed: u64,
    pub observations: Vec<Observation>,
    /// executed actions, `(T, action::DIM)`
    pub actions: Vec<Vec<f32>>,
    /// ticks at which a new chunk started executing (0 first)
    pub chunk_starts: Vec<u64>,
    pub success: bool,
    pub label: TrajectoryLabel,
    /// tick at which the task became unrecoverable or the episode ended in failure, if it failed
    pub failure_tick: Option<u64>,
    /// Ticks whose executed action differed from `actions[t]` (demonstrations record the
    /// expert's clean action while a noise burst executes a perturbed one). A chunk target
    /// `actions[t..t + H]` reproduces the recorded states only if it contains none of them,
    /// so policy training samples only such windows. Sorted; empty for most trajectories.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub off_label_ticks: Vec<u64>,
    /// Demonstrations recorded past their success: the tick the task succeeded at. From it on
    /// the expert goes on finishing its last subgoal (a drive settles on its goal pose, a
    /// drawer is pulled to its stop, the hand retreats), so a chunk target that runs past the
    /// success holds what the expert did instead of its last action repeated. Policy training
    /// starts windows before this tick only. None: the trajectory ends where its episode did.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub success_tick: Option<u64>,
}

impl Trajectory {
    /// A successful nominal trajectory whose one chunk starts at tick 0, with no failure,
    /// off-label ticks or recorded success tick (synthetic demonstrations, fixtures).
    pub fn successful(
        task: &str,
        kitchen_seed: u64,
        episode_seed: u64,
        observations: Vec<Observation>,
        actions: Vec<Vec<f32>>,
    ) -> Self {
        Trajectory {
            task: task.into(),
            kitchen_seed,
            episode_seed,
            observations,
            actions,
            chunk_starts: vec![0],
            success: true,
            label: TrajectoryLabel::Nominal,
            failure_tick: None,
            off_label_ticks: Vec::new(),
            success_tick: None,
        }
    }

    /// Ticks at which a training chunk window may start: every recorded tick, or those before
    /// `success_tick`.
    pub fn window_starts(&self) -> usize {
        let n = self.observations.len().min(self.actions.len());
        self.success_tick.map_or(n, |s| n.min(s as usize))
    }

    /// Whether `actions[t..t + len]` contains no off-label tick.
    pub fn window_on_label(&self, t: u64, len: u64) -> bool {
        let i = self.off_label_ticks.partition_point(|&x| x < t);
        self.off_label_ticks.get(i).is_none_or(|&x| x >= t + len)
    }
}
