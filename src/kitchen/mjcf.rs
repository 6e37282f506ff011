//! MJCF text from a [`KitchenSpec`]: room, stations with their jointed parts, free objects and
//! the robot, in one self-contained document for MuJoCo 2.2.2. Deterministic: the same spec
//! gives byte-identical XML (fixed number formatting, no maps, no clocks). Not a parser.
//!
//! Contact filtering (contype / conaffinity bits; a pair collides when either geom's contype
//! meets the other's conaffinity, and every pair below is symmetric):
//!
//! | class        | contype | conaffinity | collides with                          |
//! |--------------|---------|-------------|----------------------------------------|
//! | `static`     | 1       | 2+4+8       | robot base, arm, objects               |
//! | `robot_base` | 2       | 1+8+16      | static, objects, moving fixture parts  |
//! | `robot_arm`  | 4       | 1+8+16      | static, objects, moving fixture parts  |
//! | `object`     | 8       | 1+2+4+8+16+32 | everything                           |
//! | `moving`     | 16      | 2+4+8       | robot, objects (not static, not moving)|
//! | `floor`      | 32      | 8           | objects only                           |
//! | `visual`     | 0       | 0           | nothing                                |
//!
//! So fixtures never collide with their own parts or each other, the robot never with itself.
//! Geom groups (for ray casting): 0 fixtures, 1 objects, 2 robot, 3 invisible collision
//! helpers (alpha 0; mj_ray skips them), 4 visual-only decorations.

use std::fmt::Write;

use super::layout::{
    Articulation, ArticulationKind, KitchenSpec, ObjectSpec, Shape, Station, StationGeometry,
    DOOR_M, FOOT_DROP_M, FOOT_RADIUS_M, PANEL_M, SLAB_M,
};
use super::robot;

/// Physics timestep. 0.005 s = 20 substeps per 100 ms control tick: friction grasps of 0.2 kg
/// boxes and cylinders hold through a ±0.3 m swing at 0.005 (and 0.002) but cylinders drop at
/// 0.01 (DESIGN.md section 8), and 0.005 halves the cost of 0.0025.
pub const TIMESTEP_S: f64 = 0.005;
/// Constraint-row and contact buffers (MuJoCo 2.2.2 `<size njmax nconmax>`). A resting kitchen
/// has about 15-30 contacts (4 rows each with a pyramidal cone and condim 3) plus ~15 joint
/// friction and limit rows; these bounds leave room for grasps, clutter and pushes.
pub const NJMAX: usize = 1200;
pub const NCONMAX: usize = 300;

/// MuJoCo integrator written into `<option>`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Integrator {
    /// semi-implicit Euler; MuJoCo 2.2.2 integrates joint damping implicitly in it, and all
    /// servo damping of this model is joint damping. Default: in 2.2.2 `implicit` factorises a
    /// dense nv x nv matrix and halves throughput at nv 55 (measured 5.9k vs 10.9k steps/s).
    Euler,
    /// implicit in velocity (also covers velocity-actuator gains); dense in 2.2.2
    Implicit,
}

/// Knobs of the MJCF writer that are not part of a kitchen's identity.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MjcfOptions {
    pub integrator: Integrator,
    pub timestep_s: f64,
    /// MuJoCo's no-slip post-pass. 3 iterations halve the creep of a friction grasp (0.35 kg
    /// can: 2.1 → 1.2 cm over a 4 s lift and swing) for ~10-20 % of step throughput.
    pub noslip_iterations: u32,
}

impl Default for MjcfOptions {
    fn default() -> Self {
        MjcfOptions {
            integrator: Integrator::Euler,
            timestep_s: TIMESTEP_S,
            noslip_iterations: 3,
        }
    }
}

/// Format a number with at most 6 decimals, no trailing zeros, no "-0".
pub(crate) fn f(x: f64) -> String {
    let s = format!("{:.6}", x);
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" || s.is_empty() {
        "0".to_string()
    } else {
        s.to_string()
    }
}

pub(crate) fn v3(v: [f64; 3]) -> String {
    format!("{} {} {}", f(v[0]), f(v[1]), f(v[2]))
}

fn rgba(c: [f32; 4]) -> String {
    let g = |x: f32| f((x as f64 * 1000.0).round() / 1000.0);
    format!("{} {} {} {}", g(c[0]), g(c[1]), g(c[2]), g(c[3]))
}

fn yaw_quat(yaw: f64) -> String {
    let (s, c) = (yaw / 2.0).sin_cos();
    format!("{} 0 0 {}", f(c), f(s))
}

/// A box geom spanning [lo, hi] on each axis.
fn box_span(
    out: &mut String,
    name: Option<&str>,
    class: &str,
    lo: [f64; 3],
    hi: [f64; 3],
    color: [f32; 4],
    extra: &str,
) {
    let c = [
        (lo[0] + hi[0]) / 2.0,
        (lo[1] + hi[1]) / 2.0,
        (lo[2] + hi[2]) / 2.0,
    ];
    let h = [
        (hi[0] - lo[0]) / 2.0,
        (hi[1] - lo[1]) / 2.0,
        (hi[2] - lo[2]) / 2.0,
    ];
    let name = name.map(|n| format!(r#"name="{n}" "#)).unwrap_or_default();
    let _ = writeln!(
        out,
        r#"<geom {name}class="{class}" type="box" pos="{}" size="{}" rgba="{}"{extra}/>"#,
        v3(c),
        v3(h),
        rgba(color)
    );
}

const STEEL: [f32; 4] = [0.7, 0.72, 0.75, 1.0];
const DARK: [f32; 4] = [0.12, 0.12, 0.13, 1.0];
const HANDLE: [f32; 4] = [0.75, 0.75, 0.78, 1.0];
const WALL: [f32; 4] = [0.9, 0.88, 0.84, 1.0];

/// The MJCF document of a kitchen with default options.
pub fn kitchen_mjcf(spec: &KitchenSpec) -> String {
    kitchen_mjcf_with(spec, &MjcfOptions::default())
}

/// The MJCF document of a kitchen.
pub fn kitchen_mjcf_with(spec: &KitchenSpec, opts: &MjcfOptions) -> String {
    let integrator = match opts.integrator {
        Integrator::Euler => "Euler",
        Integrator::Implicit => "implicit",
    };
    let mut out = String::with_capacity(64 * 1024);
    let room = &spec.room;
    let _ = writeln!(
        out,
        r#"<mujoco model="checkvla_kitchen_{}">
<!-- Generated by checkvla (layout version {}) from kitchen seed {} (split {}).
     Regenerate: checkvla kitchen --seed {} --out FILE. Do not edit by hand.
     timestep {} s: 20 substeps per 100 ms control tick; friction grasps (fingers kp 300,
     forcerange 15 N, friction 1.2) hold 0.2 kg boxes and cylinders at 0.005 s but cylinders
     drop at 0.01 s. {integrator} integrator (MuJoCo 2.2.2's Euler integrates joint damping
     implicitly; all servo damping here is joint damping), pyramidal cone, Newton solver,
     condim 3 unless stated. No <exclude> is needed: the bits below already keep fixtures
     from colliding with their own parts and each other, and the robot from itself.
     Contact filtering by contype/conaffinity bits: 1 static fixtures, 2 robot base, 4 robot
     arm, 8 objects, 16 moving fixture parts, 32 floor (see src/kitchen/mjcf.rs).
     Geom groups: 0 fixtures, 1 objects, 2 robot, 3 invisible collision helpers, 4 visual. -->"#,
        spec.seed,
        spec.version,
        spec.seed,
        spec.split.as_str(),
        spec.seed,
        f(opts.timestep_s)
    );
    let _ = writeln!(
        out,
        r#"<compiler autolimits="true" angle="radian" inertiafromgeom="auto"/>
<option timestep="{}" integrator="{integrator}" cone="pyramidal" solver="Newton" iterations="50" tolerance="1e-8" noslip_iterations="{}"/>
<size njmax="{NJMAX}" nconmax="{NCONMAX}"/>
<visual><global offwidth="1280" offheight="960"/></visual>
<default>
<geom condim="3" friction="0.8 0.005 0.0001"/>
<default class="static"><geom contype="1" conaffinity="14" group="0"/></default>
<default class="moving"><geom contype="16" conaffinity="14" group="0"/></default>
<default class="floor"><geom contype="32" conaffinity="8" group="0"/></default>
<default class="robot_base"><geom contype="2" conaffinity="25" group="2"/></default>
<default class="robot_arm"><geom contype="4" conaffinity="25" group="2"/></default>
<default class="object"><geom contype="8" conaffinity="63" group="1"/></default>
<default class="helper"><geom contype="8" conaffinity="63" group="3" rgba="0 0 0 0"/></default>
<default class="visual"><geom contype="0" conaffinity="0" group="4" density="0"/></default>
</default>
<worldbody>"#,
        f(opts.timestep_s),
        opts.noslip_iterations
    );
    let (cx, cy) = (room.size_x_m / 2.0, room.size_y_m / 2.0);
    let _ = writeln!(
        out,
        r#"<light name="sun" directional="true" pos="{} {} 3" dir="0 0 -1" diffuse="0.8 0.8 0.8"/>
<geom name="floor" class="floor" type="plane" pos="{} {} 0" size="{} {} 0.1" rgba="0.55 0.5 0.45 1"/>"#,
        f(cx),
        f(cy),
        f(cx),
        f(cy),
        f(cx),
        f(cy)
    );
    let (sx, sy, wh) = (room.size_x_m, room.size_y_m, room.wall_height_m);
    for (name, lo, hi) in [
        ("wall_west", [-0.1, -0.1, 0.0], [0.0, sy + 0.1, wh]),
        ("wall_east", [sx, -0.1, 0.0], [sx + 0.1, sy + 0.1, wh]),
        ("wall_north", [0.0, sy, 0.0], [sx, sy + 0.1, wh]),
        ("wall_south", [0.0, -0.1, 0.0], [sx, 0.0, wh]),
    ] {
        box_span(&mut out, Some(name), "static", lo, hi, WALL, "");
    }
    for st in &spec.stations {
        write_station(&mut out, st);
    }
    for obj in &spec.objects {
        write_object(&mut out, obj);
    }
    robot::write_body(&mut out, &spec.robot);
    out.push_str("</worldbody>\n<actuator>\n");
    robot::write_actuators(&mut out, &spec.robot);
    out.push_str("</actuator>\n</mujoco>\n");
    out
}

/// Carcass box from the floor to the slab, and the counter-top slab.
fn counter_block(out: &mut String, st: &Station, from_z: f64) {
    let (d, w, h) = (st.depth_m, st.width_m, st.height_m);
    box_span(
        out,
        Some(&format!("{}_carcass", st.name)),
        "static",
        [-d, -w / 2.0, from_z],
        [0.0, w / 2.0, h - SLAB_M],
        st.carcass_rgba,
        "",
    );
    box_span(
        out,
        Some(&format!("{}_slab", st.name)),
        "static",
        [-d, -w / 2.0, h - SLAB_M],
        [0.0, w / 2.0, h],
        st.top_rgba,
        "",
    );
}

fn write_station(out: &mut String, st: &Station) {
    let p = st.world_from_station;
    let _ = writeln!(
        out,
        r#"<body name="{}" pos="{} {} 0" quat="{}">"#,
        st.name,
        f(p.x_m),
        f(p.y_m),
        yaw_quat(p.yaw_rad)
    );
    let (d, w, h) = (st.depth_m, st.width_m, st.height_m);
    match &st.geometry {
        StationGeometry::Counter | StationGeometry::Dining => counter_block(out, st, 0.0),
        StationGeometry::Sink {
            basin_width_m: bw,
            basin_length_m: bl,
            basin_depth_m: bd,
            basin_center_x_m: bx,
        } => {
            let z0 = h - bd;
            let n = &st.name;
            box_span(
                out,
                Some(&format!("{n}_carcass")),
                "static",
                [-d, -w / 2.0, 0.0],
                [0.0, w / 2.0, z0],
                st.carcass_rgba,
                "",
            );
            let (x_front, x_back) = (bx + bl / 2.0, bx - bl / 2.0);
            box_span(
                out,
                Some(&format!("{n}_rim_front")),
                "static",
                [x_front, -w / 2.0, z0],
                [0.0, w / 2.0, h],
                st.top_rgba,
                "",
            );
            box_span(
                out,
                Some(&format!("{n}_rim_back")),
                "static",
                [-d, -w / 2.0, z0],
                [x_back, w / 2.0, h],
                st.top_rgba,
                "",
            );
            box_span(
                out,
                Some(&format!("{n}_rim_left")),
                "static",
                [x_back, bw / 2.0, z0],
                [x_front, w / 2.0, h],
                st.top_rgba,
                "",
            );
            box_span(
                out,
                Some(&format!("{n}_rim_right")),
                "static",
                [x_back, -w / 2.0, z0],
                [x_front, -bw / 2.0, h],
                st.top_rgba,
                "",
            );
            // basin liner and faucet: visual only
            box_span(
                out,
                None,
                "visual",
                [x_back, -bw / 2.0, z0],
                [x_front, bw / 2.0, z0 + 0.002],
                STEEL,
                "",
            );
            let fx = (x_back - d) / 2.0;
            let _ = writeln!(
                out,
                r#"<geom name="{n}_faucet" class="visual" type="capsule" fromto="{} 0 {} {} 0 {}" size="0.015" rgba="{}"/>"#,
                f(fx),
                f(h),
                f(fx),
                f(h + 0.28),
                rgba(STEEL)
            );
            let _ = writeln!(
                out,
                r#"<geom class="visual" type="capsule" fromto="{} 0 {} {} 0 {}" size="0.012" rgba="{}"/>"#,
                f(fx),
                f(h + 0.28),
                f(fx + 0.16),
                f(h + 0.28),
                rgba(STEEL)
            );
        }
        StationGeometry::DrawerStack {
            plinth_height_m, ..
        } => {
            let n = &st.name;
            let top = h - SLAB_M;
            box_span(
                out,
                Some(&format!("{n}_plinth")),
                "static",
                [-d, -w / 2.0, 0.0],
                [0.0, w / 2.0, *plinth_height_m],
                st.carcass_rgba,
                "",
            );
            box_span(
                out,
                Some(&format!("{n}_side_l")),
                "static",
                [-d, w / 2.0 - PANEL_M, *plinth_height_m],
                [0.0, w / 2.0, top],
                st.carcass_rgba,
                "",
            );
            box_span(
                out,
                Some(&format!("{n}_side_r")),
                "static",
                [-d, -w / 2.0, *plinth_height_m],
                [0.0, -w / 2.0 + PANEL_M, top],
                st.carcass_rgba,
                "",
            );
            box_span(
                out,
                Some(&format!("{n}_back")),
                "static",
                [-d, -w / 2.0 + PANEL_M, *plinth_height_m],
                [-d + PANEL_M, w / 2.0 - PANEL_M, top],
                st.carcass_rgba,
                "",
            );
            box_span(
                out,
                Some(&format!("{n}_slab")),
                "static",
                [-d, -w / 2.0, top],
                [0.0, w / 2.0, h],
                st.top_rgba,
                "",
            );
        }
        StationGeometry::Cabinet {
            bottom_z_m: bz,
            height_m: ch,
            depth_m: cd,
            shelf_z_m: sz,
        } => {
            counter_block(out, st, 0.0);
            let n = &st.name;
            let (x0, x1) = (-d, -d + cd);
            let (z0, z1) = (bz - PANEL_M, bz - PANEL_M + ch);
            let c = st.carcass_rgba;
            box_span(
                out,
                Some(&format!("{n}_upper_bottom")),
                "static",
                [x0, -w / 2.0, z0],
                [x1, w / 2.0, *bz],
                c,
                "",
            );
            box_span(
                out,
                Some(&format!("{n}_upper_top")),
                "static",
                [x0, -w / 2.0, z1 - PANEL_M],
                [x1, w / 2.0, z1],
                c,
                "",
            );
            box_span(
                out,
                Some(&format!("{n}_upper_side_l")),
                "static",
                [x0, w / 2.0 - PANEL_M, *bz],
                [x1, w / 2.0, z1 - PANEL_M],
                c,
                "",
            );
            box_span(
                out,
                Some(&format!("{n}_upper_side_r")),
                "static",
                [x0, -w / 2.0, *bz],
                [x1, -w / 2.0 + PANEL_M, z1 - PANEL_M],
                c,
                "",
            );
            box_span(
                out,
                Some(&format!("{n}_upper_back")),
                "static",
                [x0, -w / 2.0 + PANEL_M, *bz],
                [x0 + PANEL_M, w / 2.0 - PANEL_M, z1 - PANEL_M],
                c,
                "",
            );
            box_span(
                out,
                Some(&format!("{n}_shelf")),
                "static",
                [x0 + PANEL_M, -w / 2.0 + PANEL_M, sz - PANEL_M],
                [x1 - 0.01, w / 2.0 - PANEL_M, *sz],
                c,
                "",
            );
        }
        StationGeometry::Microwave {
            box_width_m: bw,
            box_depth_m: bd,
            box_height_m: bh,
            setback_m,
            offset_y_m: oy,
            panel_width_m: pw,
        } => {
            counter_block(out, st, 0.0);
            let n = &st.name;
            let fx = -setback_m;
            let (x0, y0, y1, z0, z1) = (fx - bd, oy - bw / 2.0, oy + bw / 2.0, h, h + bh);
            let wl = PANEL_M;
            let c = [0.2, 0.2, 0.22, 1.0];
            box_span(
                out,
                Some(&format!("{n}_box_bottom")),
                "static",
                [x0, y0, z0],
                [fx, y1, z0 + wl],
                c,
                "",
            );
            box_span(
                out,
                Some(&format!("{n}_box_top")),
                "static",
                [x0, y0, z1 - wl],
                [fx, y1, z1],
                c,
                "",
            );
            box_span(
                out,
                Some(&format!("{n}_box_side")),
                "static",
                [x0, y0, z0 + wl],
                [fx, y0 + wl, z1 - wl],
                c,
                "",
            );
            box_span(
                out,
                Some(&format!("{n}_box_back")),
                "static",
                [x0, y0 + wl, z0 + wl],
                [x0 + wl, y1 - pw, z1 - wl],
                c,
                "",
            );
            box_span(
                out,
                Some(&format!("{n}_panel")),
                "static",
                [x0, y1 - pw, z0 + wl],
                [fx, y1, z1 - wl],
                DARK,
                "",
            );
        }
        StationGeometry::Stove { burner_radius_m } => {
            counter_block(out, st, 0.0);
            for s in [-1.0, 1.0] {
                let _ = writeln!(
                    out,
                    r#"<geom class="visual" type="cylinder" pos="{} {} {}" size="{} 0.002" rgba="0.5 0.1 0.05 1"/>"#,
                    f(-d / 2.0),
                    f(s * w / 4.0),
                    f(h + 0.001),
                    f(*burner_radius_m)
                );
            }
        }
    }
    for a in &st.articulations {
        write_articulation(out, a, st);
    }
    out.push_str("</body>\n");
}

fn write_articulation(out: &mut String, a: &Articulation, st: &Station) {
    let _ = writeln!(
        out,
        r#"<body name="{}" pos="{}">"#,
        a.body,
        v3(a.pos_in_station)
    );
    let hs = a.handle_in_body;
    match a.kind {
        ArticulationKind::Drawer => {
            let [depth, width, fh] = a.size_m;
            let _ = writeln!(
                out,
                r#"<joint name="{}" type="slide" axis="1 0 0" range="{} {}" damping="10" frictionloss="0.5" armature="0.5"/>"#,
                a.joint,
                f(a.range[0]),
                f(a.range[1])
            );
            let (wt, bt) = (0.012, 0.012);
            let (x_b, x_f) = (-0.02 - depth, -0.02);
            let (zb, zt) = (-fh / 2.0, fh / 2.0 - 0.02);
            let m = r#" mass="0.15""#;
            box_span(
                out,
                Some(&format!("{}_front", a.name)),
                "moving",
                [-0.02, -width / 2.0 - 0.004, -fh / 2.0],
                [0.0, width / 2.0 + 0.004, fh / 2.0],
                st.carcass_rgba,
                r#" mass="0.8""#,
            );
            box_span(
                out,
                Some(&format!("{}_bottom", a.name)),
                "moving",
                [x_b, -width / 2.0, zb],
                [x_f, width / 2.0, zb + bt],
                STEEL,
                m,
            );
            box_span(
                out,
                None,
                "moving",
                [x_b, -width / 2.0, zb + bt],
                [x_b + wt, width / 2.0, zt],
                STEEL,
                m,
            );
            box_span(
                out,
                None,
                "moving",
                [x_b + wt, width / 2.0 - wt, zb + bt],
                [x_f, width / 2.0, zt],
                STEEL,
                m,
            );
            box_span(
                out,
                None,
                "moving",
                [x_b + wt, -width / 2.0, zb + bt],
                [x_f, -width / 2.0 + wt, zt],
                STEEL,
                m,
            );
            let half_len = (width * 0.3).min(0.1);
            let _ = writeln!(
                out,
                r#"<geom name="{}" class="moving" type="capsule" fromto="{} {} {} {} {} {}" size="0.01" mass="0.1" rgba="{}"/>"#,
                a.handle_geom,
                f(hs[0]),
                f(-half_len),
                f(hs[2]),
                f(hs[0]),
                f(half_len),
                f(hs[2]),
                rgba(HANDLE)
            );
            for s in [-1.0, 1.0] {
                let _ = writeln!(
                    out,
                    r#"<geom class="visual" type="capsule" fromto="0 {} 0 {} {} 0" size="0.006" rgba="{}"/>"#,
                    f(s * (half_len - 0.01)),
                    f(hs[0]),
                    f(s * (half_len - 0.01)),
                    rgba(HANDLE)
                );
            }
        }
        ArticulationKind::Door => {
            let [t, width, dh] = a.size_m;
            let axis_z = if a.hinge_side > 0.0 { 1.0 } else { -1.0 };
            let _ = writeln!(
                out,
                r#"<joint name="{}" type="hinge" axis="0 0 {}" range="{} {}" damping="0.5" frictionloss="0.05" armature="0.05"/>"#,
                a.joint,
                f(axis_z),
                f(a.range[0]),
                f(a.range[1])
            );
            let s = -a.hinge_side; // the door extends from the hinge toward s*y
            let (ya, yb) = if s > 0.0 { (0.0, width) } else { (-width, 0.0) };
            let is_mw = st.kind == super::layout::StationKind::Microwave;
            let color = if is_mw {
                [0.2, 0.2, 0.22, 1.0]
            } else {
                st.carcass_rgba
            };
            box_span(
                out,
                Some(&format!("{}_panel", a.name)),
                "moving",
                [0.0, ya, -dh / 2.0],
                [t, yb, dh / 2.0],
                color,
                r#" mass="1.2""#,
            );
            if is_mw {
                // window, visual only
                box_span(
                    out,
                    None,
                    "visual",
                    [t, ya + s * 0.03, -dh / 2.0 + 0.04],
                    [t + 0.001, yb - s * 0.08, dh / 2.0 - 0.04],
                    DARK,
                    "",
                );
            }
            let half_len = if is_mw { 0.08 } else { 0.06 };
            let _ = writeln!(
                out,
                r#"<geom name="{}" class="moving" type="capsule" fromto="{} {} {} {} {} {}" size="0.01" mass="0.1" rgba="{}"/>"#,
                a.handle_geom,
                f(hs[0]),
                f(hs[1]),
                f(hs[2] - half_len),
                f(hs[0]),
                f(hs[1]),
                f(hs[2] + half_len),
                rgba(HANDLE)
            );
            for dz in [-1.0, 1.0] {
                let _ = writeln!(
                    out,
                    r#"<geom class="visual" type="capsule" fromto="{} {} {} {} {} {}" size="0.006" rgba="{}"/>"#,
                    f(t),
                    f(hs[1]),
                    f(hs[2] + dz * (half_len - 0.01)),
                    f(hs[0]),
                    f(hs[1]),
                    f(hs[2] + dz * (half_len - 0.01)),
                    rgba(HANDLE)
                );
            }
            let _ = DOOR_M;
        }
        ArticulationKind::Button => {
            let [depth, hw, hh] = a.size_m;
            let _ = writeln!(
                out,
                r#"<joint name="{}" type="slide" axis="-1 0 0" range="{} {}" stiffness="300" springref="0" damping="2" armature="0.01"/>"#,
                a.joint,
                f(a.range[0]),
                f(a.range[1])
            );
            box_span(
                out,
                Some(&a.handle_geom),
                "moving",
                [0.0, -hw, -hh],
                [2.0 * depth, hw, hh],
                [0.85, 0.85, 0.3, 1.0],
                r#" mass="0.02""#,
            );
        }
        ArticulationKind::Knob => {
            let [depth, r, _] = a.size_m;
            let _ = writeln!(
                out,
                r#"<joint name="{}" type="hinge" axis="1 0 0" range="{} {}" damping="0.05" frictionloss="0.02" armature="0.002"/>"#,
                a.joint,
                f(a.range[0]),
                f(a.range[1])
            );
            let _ = writeln!(
                out,
                r#"<geom name="{}" class="moving" type="cylinder" fromto="0 0 0 {} 0 0" size="{}" mass="0.05" rgba="0.15 0.15 0.15 1"/>"#,
                a.handle_geom,
                f(depth),
                f(r)
            );
            // pointer fin, visual only: shows the knob angle to cameras
            box_span(
                out,
                None,
                "visual",
                [depth, -0.003, 0.0],
                [depth + 0.004, 0.003, r * 0.9],
                [0.9, 0.9, 0.9, 1.0],
                "",
            );
        }
    }
    let _ = writeln!(
        out,
        r#"<site name="{}" pos="{}" size="0.008" rgba="0 0 1 1" group="4"/>"#,
        a.handle_site,
        v3(hs)
    );
    out.push_str("</body>\n");
}

/// Floor of a thin capsule object's principal inertia, kg m² (see `write_object`).
const MIN_SPIN_INERTIA: f64 = 2e-6;

fn write_object(out: &mut String, o: &ObjectSpec) {
    let _ = writeln!(
        out,
        r#"<body name="{}" pos="{}" quat="{}">
<freejoint name="{}"/>"#,
        o.name,
        v3(o.p_in_world),
        yaw_quat(o.yaw_rad),
        o.joint
    );
    let physics = format!(
        r#"class="object" mass="{}" friction="{} 0.005 0.0001""#,
        f(o.mass_kg),
        f(o.friction)
    );
    let common = format!(r#"{physics} rgba="{}""#, rgba(o.rgba));
    match o.shape {
        Shape::Sphere { radius_m } => {
            let _ = writeln!(
                out,
                r#"<geom name="{}" type="sphere" size="{}" {common}/>"#,
                o.geom,
                f(radius_m)
            );
        }
        Shape::Box { half_size_m } => {
            let _ = writeln!(
                out,
                r#"<geom name="{}" type="box" size="{}" {common}/>"#,
                o.geom,
                v3(half_size_m)
            );
        }
        Shape::Capsule {
            radius_m,
            half_length_m,
        } => {
            // Thin capsules (straws: 6 g, 5 mm radius) have a spin inertia of ~1e-7 kg m²
            // about their axis, and Euler at 5 ms blows up on it while they rest on a counter
            // (the sim_unstable episodes of the sink tasks). An explicit inertia with the
            // spin term floored at MIN_SPIN_INERTIA keeps them stable; only these bodies carry
            // an <inertial> (inertiafromgeom="auto"), every other body's comes from its geoms.
            let m = o.mass_kg;
            let l = 2.0 * half_length_m;
            let spin = (0.5 * m * radius_m * radius_m).max(MIN_SPIN_INERTIA);
            let perp = (m * (3.0 * radius_m * radius_m + l * l) / 12.0).max(MIN_SPIN_INERTIA);
            let _ = writeln!(
                out,
                r#"<inertial pos="0 0 0" mass="{}" diaginertia="{} {} {}"/>"#,
                f(m),
                spin,
                perp,
                perp
            );
            let _ = writeln!(
                out,
                r#"<geom name="{}" type="capsule" fromto="{} 0 0 {} 0 0" size="{}" {common}/>"#,
                o.geom,
                f(-half_length_m),
                f(half_length_m),
                f(radius_m)
            );
        }
        Shape::Cylinder {
            radius_m,
            half_height_m,
        } => {
            if half_height_m > radius_m {
                // tall cylinders collide as a capsule (analytic two-point contacts with the
                // box finger pads; 2.2.2's cylinder-box contact is a single, wandering MPR
                // point and lets grasped cans twist out) and are seen as a cylinder
                let _ = writeln!(
                    out,
                    r#"<geom name="{}" type="capsule" size="{} {}" {physics} group="3" rgba="0 0 0 0"/>"#,
                    o.geom,
                    f(radius_m),
                    f(half_height_m - radius_m)
                );
                let _ = writeln!(
                    out,
                    r#"<geom name="{}_shell" class="visual" type="cylinder" size="{} {}" group="1" rgba="{}"/>"#,
                    o.name,
                    f(radius_m),
                    f(half_height_m),
                    rgba(o.rgba)
                );
            } else {
                let _ = writeln!(
                    out,
                    r#"<geom name="{}" type="cylinder" size="{} {}" {common}/>"#,
                    o.geom,
                    f(radius_m),
                    f(half_height_m)
                );
            }
            // three support feet (see layout::FOOT_DROP_M)
            let z = -half_height_m - FOOT_DROP_M + FOOT_RADIUS_M;
            for k in 0..3 {
                let a = std::f64::consts::TAU * k as f64 / 3.0;
                let _ = writeln!(
                    out,
                    r#"<geom class="helper" type="sphere" size="{}" pos="{} {} {}" mass="0.001" friction="{} 0.005 0.0001"/>"#,
                    f(FOOT_RADIUS_M),
                    f(0.8 * radius_m * a.cos()),
                    f(0.8 * radius_m * a.sin()),
                    f(z),
                    f(o.friction)
                );
            }
        }
    }
    out.push_str("</body>\n");
}
