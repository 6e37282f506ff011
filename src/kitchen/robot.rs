//! The mobile manipulator: names, joint ranges, actuator gains and its MJCF fragment.
//! Holonomic base (world-frame slides x, y and a yaw hinge), torso lift, 5-joint arm, two-finger
//! parallel-jaw gripper. Not a controller: the Rust controllers that drive it live elsewhere.
//!
//! Base frame: x forward, y left, z up, origin on the floor under the base centre.
//! Every joint's qpos has its geometric meaning (base_x/base_y/base_yaw are the base pose in
//! the world; arm angles are measured from the straight-forward arm) and `qpos0` is the spawn
//! pose with the arm at `home_q`: MJCF bodies are written in the home configuration and each
//! joint's `ref` equals its home value.

use serde::{Deserialize, Serialize};
use std::fmt::Write;

use super::layout::Pose2;
use super::mjcf::{f, v3};

pub const BASE_BODY: &str = "base";
pub const HAND_BODY: &str = "hand";
pub const FINGER_L_BODY: &str = "finger_l";
pub const FINGER_R_BODY: &str = "finger_r";
/// the finger pad geoms (what touches a grasped object)
pub const FINGER_L_PAD: &str = "finger_l_pad";
pub const FINGER_R_PAD: &str = "finger_r_pad";
/// grasp centre between the pads. Frame: +x approach (palm → fingertips), +y opening direction
/// of the left finger, +z = x × y. With the gripper pointing down, +x is world -z.
pub const EE_SITE: &str = "ee";
/// camera mounts; MuJoCo convention: the camera looks along the site's -z, +y is image up
pub const HEAD_CAM_SITE: &str = "head_cam";
/// The rear-facing twin of the head camera (same mount, turned by 180°): with both, the head
/// sees ~270° around the robot, so a station behind it is in view without a search behaviour.
pub const HEAD_CAM_REAR_SITE: &str = "head_cam_rear";
pub const WRIST_CAM_SITE: &str = "wrist_cam";

/// Base cylinder radius (collision).
pub const BASE_RADIUS_M: f64 = 0.25;
/// Shoulder height above the floor at torso_lift = 0.
pub const SHOULDER_Z0_M: f64 = 0.70;
/// Shoulder x in the base frame.
pub const SHOULDER_X_M: f64 = 0.10;
pub const UPPER_ARM_M: f64 = 0.42;
pub const FOREARM_M: f64 = 0.40;
/// wrist-pitch axis to the ee site, along the approach axis
pub const WRIST_TO_EE_M: f64 = 0.115;
/// each finger's travel; the jaw opening is 2 q
pub const FINGER_MAX_M: f64 = 0.055;
/// the fingers' lowest position target: below the joint limit at 0, so that a closed hand
/// keeps a pinch force on thin objects
pub const FINGER_TARGET_MIN_M: f64 = -0.02;

/// Finger position target (m per finger) of a gripper command `g` in [0, 1] (0 closed).
pub fn finger_target(g: f64) -> f64 {
    FINGER_TARGET_MIN_M + g * (FINGER_MAX_M - FINGER_TARGET_MIN_M)
}

/// The gripper command in [0, 1] whose finger target is `q` (the inverse of
/// [`finger_target`], clamped).
pub fn gripper_for_finger_target(q: f64) -> f64 {
    ((q - FINGER_TARGET_MIN_M) / (FINGER_MAX_M - FINGER_TARGET_MIN_M)).clamp(0.0, 1.0)
}
pub const HEAD_CAM_PITCH_RAD: f64 = 0.6;

/// Which policy action group an actuator belongs to (the rewriter's λ_m uses it).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActionGroup {
    Mobility,
    Manipulation,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JointType {
    Slide,
    Hinge,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RobotJoint {
    pub name: String,
    pub body: String,
    pub kind: JointType,
    /// limits; None = unlimited (base slides and yaw)
    pub range: Option<[f64; 2]>,
    /// value at spawn (qpos0)
    pub home_q: f64,
    pub armature: f64,
    pub damping: f64,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActuatorKind {
    /// force = kv (ctrl - qvel); ctrl is a joint velocity (m/s or rad/s)
    Velocity { kv: f64 },
    /// force = kp (ctrl - q) + bias_n; ctrl is a joint position target. The servo's velocity
    /// damping is the joint's `damping` (integrated implicitly by MuJoCo's Euler integrator).
    Position { kp: f64, bias_n: f64 },
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RobotActuator {
    pub name: String,
    pub joint: String,
    pub kind: ActuatorKind,
    pub ctrl_range: [f64; 2],
    pub force_range: [f64; 2],
    pub group: ActionGroup,
}

/// The robot as placed in one kitchen. Actuators are listed in MuJoCo ctrl order and are the
/// model's first actuators (ctrl indices 0..actuators.len()).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RobotSpec {
    pub base_pose_in_world: Pose2,
    pub joints: Vec<RobotJoint>,
    pub actuators: Vec<RobotActuator>,
    pub base_body: String,
    pub hand_body: String,
    pub finger_bodies: [String; 2],
    pub finger_pads: [String; 2],
    pub ee_site: String,
    pub head_cam_site: String,
    pub head_cam_rear_site: String,
    pub wrist_cam_site: String,
}

impl RobotSpec {
    pub fn joint(&self, name: &str) -> Option<&RobotJoint> {
        self.joints.iter().find(|j| j.name == name)
    }
    /// Controls that hold the spawn pose: zero base velocity, position targets at home.
    pub fn home_ctrl(&self) -> Vec<f64> {
        self.actuators
            .iter()
            .map(|a| match a.kind {
                ActuatorKind::Velocity { .. } => 0.0,
                ActuatorKind::Position { .. } => {
                    self.joint(&a.joint).map(|j| j.home_q).unwrap_or(0.0)
                }
            })
            .collect()
    }
}

// Link masses (kg); the lift's gravity bias is their sum times g.
const M_BASE: f64 = 30.0;
const M_MAST: f64 = 5.0;
const M_TORSO: f64 = 3.0;
const M_SHOULDER: f64 = 1.0;
const M_UPPER: f64 = 0.8;
const M_FORE: f64 = 0.6;
const M_WRIST: f64 = 0.2;
const M_HAND: f64 = 0.3;
const M_FINGER: f64 = 0.05;
const GRAVITY: f64 = 9.81;

/// Mass carried by the torso lift.
pub fn lifted_mass_kg() -> f64 {
    M_TORSO + M_SHOULDER + M_UPPER + M_FORE + M_WRIST + M_HAND + 2.0 * M_FINGER
}

fn joint(
    name: &str,
    body: &str,
    kind: JointType,
    range: Option<[f64; 2]>,
    home_q: f64,
    armature: f64,
    damping: f64,
) -> RobotJoint {
    RobotJoint {
        name: name.into(),
        body: body.into(),
        kind,
        range,
        home_q,
        armature,
        damping,
    }
}

fn servo(
    name: &str,
    kp: f64,
    bias_n: f64,
    ctrl: [f64; 2],
    force: f64,
    group: ActionGroup,
) -> RobotActuator {
    RobotActuator {
        name: name.into(),
        joint: name.into(),
        kind: ActuatorKind::Position { kp, bias_n },
        ctrl_range: ctrl,
        force_range: [-force, force],
        group,
    }
}

/// Joints, actuators and names of the robot spawned at `base_pose_in_world`.
pub fn robot_spec(base_pose_in_world: Pose2) -> RobotSpec {
    use ActionGroup::*;
    use JointType::*;
    let p = base_pose_in_world;
    let joints = vec![
        joint("base_x", BASE_BODY, Slide, None, p.x_m, 0.0, 0.0),
        joint("base_y", BASE_BODY, Slide, None, p.y_m, 0.0, 0.0),
        joint("base_yaw", BASE_BODY, Hinge, None, p.yaw_rad, 0.0, 0.0),
        // damping = the servo's kv (N s/m or N m s/rad)
        joint(
            "torso_lift",
            "torso",
            Slide,
            Some([0.0, 0.6]),
            0.40,
            1.0,
            400.0,
        ),
        joint(
            "shoulder_yaw",
            "shoulder",
            Hinge,
            Some([-2.0, 2.0]),
            0.0,
            0.2,
            40.0,
        ),
        joint(
            "shoulder_pitch",
            "upper_arm",
            Hinge,
            Some([-1.3, 1.6]),
            1.3,
            0.2,
            60.0,
        ),
        joint(
            "elbow",
            "forearm",
            Hinge,
            Some([-2.6, 2.6]),
            -2.5,
            0.1,
            40.0,
        ),
        joint(
            "wrist_pitch",
            "wrist",
            Hinge,
            Some([-2.0, 2.0]),
            -0.37,
            0.05,
            10.0,
        ),
        joint(
            "wrist_roll",
            HAND_BODY,
            Hinge,
            Some([-3.0, 3.0]),
            0.0,
            0.02,
            5.0,
        ),
        joint(
            "finger_l",
            FINGER_L_BODY,
            Slide,
            Some([0.0, FINGER_MAX_M]),
            FINGER_MAX_M,
            0.005,
            5.0,
        ),
        joint(
            "finger_r",
            FINGER_R_BODY,
            Slide,
            Some([0.0, FINGER_MAX_M]),
            FINGER_MAX_M,
            0.005,
            5.0,
        ),
    ];
    let vel = |name: &str, kv: f64, ctrl: f64, force: f64| RobotActuator {
        name: format!("{name}_vel"),
        joint: name.into(),
        kind: ActuatorKind::Velocity { kv },
        ctrl_range: [-ctrl, ctrl],
        force_range: [-force, force],
        group: Mobility,
    };
    let actuators = vec![
        vel("base_x", 800.0, 1.0, 400.0),
        vel("base_y", 800.0, 1.0, 400.0),
        vel("base_yaw", 60.0, 1.5, 60.0),
        servo(
            "torso_lift",
            4000.0,
            lifted_mass_kg() * GRAVITY,
            [0.0, 0.6],
            300.0,
            Manipulation,
        ),
        servo("shoulder_yaw", 400.0, 0.0, [-2.0, 2.0], 150.0, Manipulation),
        servo(
            "shoulder_pitch",
            800.0,
            0.0,
            [-1.3, 1.6],
            200.0,
            Manipulation,
        ),
        servo("elbow", 500.0, 0.0, [-2.6, 2.6], 120.0, Manipulation),
        servo("wrist_pitch", 150.0, 0.0, [-2.0, 2.0], 40.0, Manipulation),
        servo("wrist_roll", 60.0, 0.0, [-3.0, 3.0], 20.0, Manipulation),
        // closing targets below 0 keep a pinch force on thin objects (joint limit at 0)
        servo(
            "finger_l",
            300.0,
            0.0,
            [FINGER_TARGET_MIN_M, FINGER_MAX_M],
            15.0,
            Manipulation,
        ),
        servo(
            "finger_r",
            300.0,
            0.0,
            [FINGER_TARGET_MIN_M, FINGER_MAX_M],
            15.0,
            Manipulation,
        ),
    ];
    RobotSpec {
        base_pose_in_world,
        joints,
        actuators,
        base_body: BASE_BODY.into(),
        hand_body: HAND_BODY.into(),
        finger_bodies: [FINGER_L_BODY.into(), FINGER_R_BODY.into()],
        finger_pads: [FINGER_L_PAD.into(), FINGER_R_PAD.into()],
        ee_site: EE_SITE.into(),
        head_cam_site: HEAD_CAM_SITE.into(),
        head_cam_rear_site: HEAD_CAM_REAR_SITE.into(),
        wrist_cam_site: WRIST_CAM_SITE.into(),
    }
}

/// Quaternion (w x y z) of a rotation by `angle` about a unit `axis`.
fn axis_angle_quat(axis: [f64; 3], angle: f64) -> [f64; 4] {
    let (s, c) = (angle / 2.0).sin_cos();
    [c, axis[0] * s, axis[1] * s, axis[2] * s]
}

fn quat_str(q: [f64; 4]) -> String {
    format!("{} {} {} {}", f(q[0]), f(q[1]), f(q[2]), f(q[3]))
}

fn joint_xml(out: &mut String, j: &RobotJoint, axis: [f64; 3]) {
    let kind = match j.kind {
        JointType::Slide => "slide",
        JointType::Hinge => "hinge",
    };
    let _ = write!(
        out,
        r#"<joint name="{}" type="{kind}" axis="{}" ref="{}""#,
        j.name,
        v3(axis),
        f(j.home_q)
    );
    if let Some(r) = j.range {
        let _ = write!(out, r#" range="{} {}""#, f(r[0]), f(r[1]));
    }
    if j.armature > 0.0 {
        let _ = write!(out, r#" armature="{}""#, f(j.armature));
    }
    if j.damping > 0.0 {
        let _ = write!(out, r#" damping="{}""#, f(j.damping));
    }
    out.push_str("/>\n");
}

/// The robot's `<body>` tree (classes `robot_base`, `robot_arm`, `visual` must exist).
pub fn write_body(out: &mut String, spec: &RobotSpec) {
    let j = |name: &str| spec.joint(name).expect("robot joint");
    let p = spec.base_pose_in_world;
    let yaw = p.yaw_rad;
    // The base body carries the spawn heading; slide axes are world x and y expressed in it.
    let (s, c) = yaw.sin_cos();
    let _ = writeln!(
        out,
        r#"<body name="{BASE_BODY}" pos="{} {} 0" quat="{}">"#,
        f(p.x_m),
        f(p.y_m),
        quat_str(axis_angle_quat([0.0, 0.0, 1.0], yaw))
    );
    joint_xml(out, j("base_x"), [c, -s, 0.0]);
    joint_xml(out, j("base_y"), [s, c, 0.0]);
    joint_xml(out, j("base_yaw"), [0.0, 0.0, 1.0]);
    let _ = writeln!(
        out,
        r#"<geom name="base_shell" class="robot_base" type="cylinder" size="{} 0.125" pos="0 0 0.155" mass="{}" rgba="0.25 0.27 0.3 1"/>"#,
        f(BASE_RADIUS_M),
        f(M_BASE)
    );
    let _ = writeln!(
        out,
        r#"<geom name="mast" class="robot_base" type="box" size="0.04 0.06 0.6" pos="-0.06 0 0.88" mass="{}" rgba="0.6 0.6 0.62 1"/>"#,
        f(M_MAST)
    );
    let th = HEAD_CAM_PITCH_RAD;
    let _ = writeln!(
        out,
        r#"<site name="{HEAD_CAM_SITE}" pos="-0.01 0 1.5" xyaxes="0 -1 0 {} 0 {}" size="0.02" rgba="0 0.8 0 1" group="4"/>"#,
        f(th.sin()),
        f(th.cos())
    );
    let _ = writeln!(
        out,
        r#"<site name="{HEAD_CAM_REAR_SITE}" pos="-0.01 0 1.5" xyaxes="0 1 0 {} 0 {}" size="0.02" rgba="0 0.8 0 1" group="4"/>"#,
        f(-th.sin()),
        f(th.cos())
    );
    // torso: slides on the mast; the shoulder sits at SHOULDER_X_M, SHOULDER_Z0_M + lift
    let lift = j("torso_lift").home_q;
    let _ = writeln!(
        out,
        r#"<body name="torso" pos="-0.06 0 {}">"#,
        f(SHOULDER_Z0_M - 0.08 + lift)
    );
    joint_xml(out, j("torso_lift"), [0.0, 0.0, 1.0]);
    let _ = writeln!(
        out,
        r#"<geom name="torso_collar" class="robot_arm" type="box" size="0.07 0.08 0.06" pos="0.03 0 0" mass="{}" rgba="0.3 0.32 0.36 1"/>"#,
        f(M_TORSO)
    );
    let sh_x = SHOULDER_X_M + 0.06;
    let _ = writeln!(out, r#"<body name="shoulder" pos="{} 0 0.08">"#, f(sh_x));
    joint_xml(out, j("shoulder_yaw"), [0.0, 0.0, 1.0]);
    let _ = writeln!(
        out,
        r#"<geom name="shoulder_link" class="robot_arm" type="cylinder" size="0.05 0.04" mass="{}" rgba="0.3 0.32 0.36 1"/>"#,
        f(M_SHOULDER)
    );
    // pitch axes are -y so that positive angles lift the arm
    let pitch_axis = [0.0, -1.0, 0.0];
    let hq = |name: &str| quat_str(axis_angle_quat(pitch_axis, j(name).home_q));
    let _ = writeln!(
        out,
        r#"<body name="upper_arm" quat="{}">"#,
        hq("shoulder_pitch")
    );
    joint_xml(out, j("shoulder_pitch"), pitch_axis);
    let _ = writeln!(
        out,
        r#"<geom name="upper_arm_link" class="robot_arm" type="capsule" fromto="0.04 0 0 {} 0 0" size="0.04" mass="{}" rgba="0.85 0.85 0.88 1"/>"#,
        f(UPPER_ARM_M - 0.04),
        f(M_UPPER)
    );
    let _ = writeln!(
        out,
        r#"<body name="forearm" pos="{} 0 0" quat="{}">"#,
        f(UPPER_ARM_M),
        hq("elbow")
    );
    joint_xml(out, j("elbow"), pitch_axis);
    let _ = writeln!(
        out,
        r#"<geom name="forearm_link" class="robot_arm" type="capsule" fromto="0 0 0 {} 0 0" size="0.033" mass="{}" rgba="0.85 0.85 0.88 1"/>"#,
        f(FOREARM_M - 0.04),
        f(M_FORE)
    );
    let _ = writeln!(
        out,
        r#"<body name="wrist" pos="{} 0 0" quat="{}">"#,
        f(FOREARM_M),
        hq("wrist_pitch")
    );
    joint_xml(out, j("wrist_pitch"), pitch_axis);
    let _ = writeln!(
        out,
        r#"<geom name="wrist_link" class="robot_arm" type="capsule" fromto="-0.01 0 0 0.02 0 0" size="0.03" mass="{}" rgba="0.3 0.32 0.36 1"/>"#,
        f(M_WRIST)
    );
    let _ = writeln!(out, r#"<body name="{HAND_BODY}" pos="0.04 0 0">"#);
    joint_xml(out, j("wrist_roll"), [1.0, 0.0, 0.0]);
    let _ = writeln!(
        out,
        r#"<geom name="palm" class="robot_arm" type="box" size="0.02 0.075 0.03" pos="0.02 0 0" mass="{}" rgba="0.2 0.2 0.22 1"/>"#,
        f(M_HAND)
    );
    let _ = writeln!(
        out,
        r#"<site name="{WRIST_CAM_SITE}" pos="0.03 0 0.04" xyaxes="0 -1 0 0 0 1" size="0.01" rgba="0 0.8 0 1" group="4"/>"#
    );
    let _ = writeln!(
        out,
        r#"<site name="{EE_SITE}" pos="{} 0 0" size="0.01" rgba="1 0 0 1" group="4"/>"#,
        f(WRIST_TO_EE_M - 0.04)
    );
    for (body, pad, sign) in [
        (FINGER_L_BODY, FINGER_L_PAD, 1.0),
        (FINGER_R_BODY, FINGER_R_PAD, -1.0),
    ] {
        let q = j(body).home_q;
        let _ = writeln!(out, r#"<body name="{body}" pos="0.04 {} 0">"#, f(sign * q));
        let mut jj = j(body).clone();
        jj.home_q = q;
        joint_xml(out, &jj, [0.0, sign, 0.0]);
        let _ = writeln!(
            out,
            r#"<geom name="{pad}" class="robot_arm" type="box" size="0.03 0.006 0.015" pos="0.035 {} 0" mass="{}" friction="1.2 0.005 0.0001" solimp="0.95 0.99 0.001" solref="0.01 1" rgba="0.1 0.1 0.1 1"/>"#,
            f(sign * 0.006),
            f(M_FINGER)
        );
        out.push_str("</body>\n");
    }
    // hand, wrist, forearm, upper_arm, shoulder, torso, base
    out.push_str("</body>\n</body>\n</body>\n</body>\n</body>\n</body>\n</body>\n");
}

/// The robot's `<actuator>` entries, in `spec.actuators` order.
pub fn write_actuators(out: &mut String, spec: &RobotSpec) {
    for a in &spec.actuators {
        let range = format!(
            r#"ctrlrange="{} {}" forcelimited="true" forcerange="{} {}""#,
            f(a.ctrl_range[0]),
            f(a.ctrl_range[1]),
            f(a.force_range[0]),
            f(a.force_range[1])
        );
        match a.kind {
            ActuatorKind::Velocity { kv } => {
                let _ = writeln!(
                    out,
                    r#"<velocity name="{}" joint="{}" kv="{}" {range}/>"#,
                    a.name,
                    a.joint,
                    f(kv)
                );
            }
            ActuatorKind::Position { kp, bias_n } => {
                let _ = writeln!(
                    out,
                    r#"<general name="{}" joint="{}" gaintype="fixed" biastype="affine" gainprm="{}" biasprm="{} {} 0" {range}/>"#,
                    a.name,
                    a.joint,
                    f(kp),
                    f(bias_n),
                    f(-kp)
                );
            }
        }
    }
}
