//! Tests of kitchen generation: determinism and layout invariants (pure), and physical
//! validation of the generated MJCF through the safe MuJoCo wrapper (rest, joints, grasps).

use std::sync::Arc;

use super::layout::{Pose2, DOOR_M, DOOR_WALL_CLEARANCE_M};
use super::robot::{self, FOREARM_M, SHOULDER_X_M, SHOULDER_Z0_M, UPPER_ARM_M, WRIST_TO_EE_M};
use super::*;
use crate::mujoco::{Data, Model};

fn load(spec: &KitchenSpec) -> (Arc<Model>, Data) {
    let xml = kitchen_mjcf(spec);
    let model = Arc::new(
        Model::from_xml_str(&format!("kitchen_{}", spec.seed), &xml).expect("MJCF compiles"),
    );
    let mut data = Data::new(&model).expect("data");
    data.ctrl_mut().copy_from_slice(&spec.robot.home_ctrl());
    data.forward().expect("forward");
    (model, data)
}

fn qadr(model: &Model, joint: &str) -> usize {
    model.jnt_qposadr(model.joint(joint).unwrap())
}
fn dadr(model: &Model, joint: &str) -> usize {
    model.jnt_dofadr(model.joint(joint).unwrap())
}

/// Step `n` times, failing on any warning or instability.
fn step_clean(data: &mut Data, n: usize) {
    let report = data.step_n(n).expect("step");
    assert!(!report.is_unstable(), "unstable: {report:?}");
    assert!(report.warnings.is_empty(), "warnings: {report:?}");
}

#[test]
fn same_seed_gives_byte_identical_mjcf_and_different_seeds_differ() {
    for seed in [0u64, 7, 123_456_789] {
        let (spec_a, xml_a) = generate(seed);
        let (spec_b, xml_b) = generate(seed);
        assert_eq!(xml_a, xml_b);
        assert_eq!(spec_a, spec_b);
    }
    assert_ne!(generate(1).1, generate(2).1);
}

#[test]
fn splits_are_a_fixed_function_of_the_seed_and_cover_all_four() {
    let counts = Split::ALL.map(|s| (0..1000u64).filter(|&k| split_of(k) == s).count());
    for (s, c) in Split::ALL.iter().zip(counts) {
        assert!(c > 50, "split {s:?} has only {c} of 1000 seeds");
    }
    assert!(counts[0] > 600);
    for s in Split::ALL {
        assert!(seeds_in_split(s, 5).iter().all(|&k| split_of(k) == s));
    }
    assert_eq!(generate_spec(42).split, split_of(42));
}

#[test]
fn layouts_have_every_station_kind_and_objects_apart_inside_the_room() {
    for seed in 0..200u64 {
        let spec = generate_spec(seed);
        for kind in [
            StationKind::Counter,
            StationKind::Sink,
            StationKind::DrawerStack,
            StationKind::Cabinet,
            StationKind::Microwave,
            StationKind::Stove,
            StationKind::Dining,
        ] {
            assert!(
                spec.station_of_kind(kind).is_some(),
                "seed {seed}: no {kind:?}"
            );
        }
        let n = spec.objects.len();
        assert!((3..=6).contains(&n), "seed {seed}: {n} objects");
        let drawers = spec
            .articulations()
            .filter(|a| a.kind == ArticulationKind::Drawer)
            .count();
        let knobs = spec
            .articulations()
            .filter(|a| a.kind == ArticulationKind::Knob)
            .count();
        assert!(drawers >= 2 && knobs >= 2);
        let room = spec.room;
        let fa = room.free_area_in_world;
        for st in &spec.stations {
            let nav = st.nav_pose_in_world;
            assert!(
                nav.x_m > fa[0] + 0.3
                    && nav.x_m < fa[2] - 0.3
                    && nav.y_m > fa[1] + 0.3
                    && nav.y_m < fa[3] - 0.3
            );
            for corner in [
                [-st.depth_m, -st.width_m / 2.0, 0.0],
                [0.0, st.width_m / 2.0, 0.0],
            ] {
                let p = st.world_from_station.apply(corner);
                assert!(
                    p[0] >= -1e-9
                        && p[0] <= room.size_x_m + 1e-9
                        && p[1] >= -1e-9
                        && p[1] <= room.size_y_m + 1e-9
                );
            }
        }
        // station footprints do not overlap
        for (i, a) in spec.stations.iter().enumerate() {
            for b in &spec.stations[i + 1..] {
                let fa_ = footprint(a);
                let fb = footprint(b);
                let overlap = fa_[0] < fb[2] - 1e-6
                    && fb[0] < fa_[2] - 1e-6
                    && fa_[1] < fb[3] - 1e-6
                    && fb[1] < fa_[3] - 1e-6;
                assert!(!overlap, "seed {seed}: {} overlaps {}", a.name, b.name);
            }
        }
        for (i, a) in spec.objects.iter().enumerate() {
            for b in &spec.objects[i + 1..] {
                let d =
                    (a.p_in_world[0] - b.p_in_world[0]).hypot(a.p_in_world[1] - b.p_in_world[1]);
                assert!(
                    d >= a.shape.footprint_radius_m() + b.shape.footprint_radius_m(),
                    "seed {seed}: {} and {} overlap",
                    a.name,
                    b.name
                );
            }
            let st = spec.station(&a.station).unwrap();
            let region = spec.region(&a.region).unwrap();
            let p = st.world_from_station.apply_inverse(a.p_in_world);
            assert!(
                region.contains_in_body(p, 0.0),
                "seed {seed}: {} not in {}",
                a.name,
                region.name
            );
        }
    }
}

fn footprint(st: &Station) -> [f64; 4] {
    let a = st
        .world_from_station
        .apply([-st.depth_m, -st.width_m / 2.0, 0.0]);
    let b = st.world_from_station.apply([0.0, st.width_m / 2.0, 0.0]);
    [
        a[0].min(b[0]),
        a[1].min(b[1]),
        a[0].max(b[0]),
        a[1].max(b[1]),
    ]
}

#[test]
fn every_seed_in_0_to_20_compiles_and_rests_for_2_s_without_warnings() {
    for seed in 0..20u64 {
        let spec = generate_spec(seed);
        let (model, mut data) = load(&spec);
        assert_eq!(model.nu(), spec.robot.actuators.len());
        for a in spec.articulations() {
            model.joint(&a.joint).unwrap();
            model.body(&a.body).unwrap();
            model.geom(&a.handle_geom).unwrap();
            model.site(&a.handle_site).unwrap();
        }
        for s in [
            &spec.robot.ee_site,
            &spec.robot.head_cam_site,
            &spec.robot.head_cam_rear_site,
            &spec.robot.wrist_cam_site,
        ] {
            model.site(s).unwrap();
        }
        let q0: Vec<f64> = data.qpos().to_vec();
        step_clean(&mut data, 400);
        assert!(
            data.ncon() < NCONMAX / 4,
            "seed {seed}: {} contacts at rest",
            data.ncon()
        );
        for o in &spec.objects {
            let a = qadr(&model, &o.joint);
            let moved = (0..3)
                .map(|i| (data.qpos()[a + i] - q0[a + i]).powi(2))
                .sum::<f64>()
                .sqrt();
            assert!(
                moved < 0.002,
                "seed {seed}: {} moved {moved} m at rest",
                o.name
            );
            let v = dadr(&model, &o.joint);
            let speed = (0..3)
                .map(|i| data.qvel()[v + i].powi(2))
                .sum::<f64>()
                .sqrt();
            assert!(
                speed < 1e-3,
                "seed {seed}: {} still moving at {speed} m/s",
                o.name
            );
        }
        for j in &spec.robot.joints {
            let a = qadr(&model, &j.name);
            let err = (data.qpos()[a] - j.home_q).abs();
            assert!(
                err < 0.01,
                "seed {seed}: robot joint {} sagged {err}",
                j.name
            );
        }
        for a in spec.articulations() {
            let q = data.qpos()[qadr(&model, &a.joint)];
            assert!(
                a.normalised(q).abs() < 0.01,
                "seed {seed}: {} drifted to {q}",
                a.name
            );
        }
    }
}

/// Push a fixture joint with a constant generalized force for `secs`, return its final q.
fn push_joint(model: &Model, data: &mut Data, joint: &str, force: f64, secs: f64) -> f64 {
    let v = dadr(model, joint);
    data.qfrc_applied_mut()[v] = force;
    step_clean(data, (secs / TIMESTEP_S) as usize);
    data.qfrc_applied_mut()[v] = 0.0;
    data.qpos()[qadr(model, joint)]
}

#[test]
fn drawers_slide_open_stop_at_their_limit_and_close_again() {
    for seed in [0u64, 3, 11] {
        let spec = generate_spec(seed);
        let (model, mut data) = load(&spec);
        for a in spec
            .articulations()
            .filter(|a| a.kind == ArticulationKind::Drawer)
        {
            let q = push_joint(&model, &mut data, &a.joint, 40.0, 1.5);
            assert!(
                (q - a.range[1]).abs() < 0.005,
                "seed {seed}: {} at {q}, limit {}",
                a.name,
                a.range[1]
            );
            let q = push_joint(&model, &mut data, &a.joint, 0.0, 0.5);
            assert!(
                (q - a.range[1]).abs() < 0.01,
                "seed {seed}: open {} did not stay ({q})",
                a.name
            );
            let q = push_joint(&model, &mut data, &a.joint, -40.0, 1.5);
            assert!(
                q.abs() < 0.005,
                "seed {seed}: {} did not close ({q})",
                a.name
            );
        }
    }
}

#[test]
fn cabinet_and_microwave_doors_swing_open_outward_on_their_hinges() {
    for seed in [0u64, 5, 8] {
        let spec = generate_spec(seed);
        let (model, mut data) = load(&spec);
        for a in spec
            .articulations()
            .filter(|a| a.kind == ArticulationKind::Door)
        {
            let st = spec.station(&a.station).unwrap();
            let site = model.site(&a.handle_site).unwrap();
            let before = st.world_from_station.apply_inverse(data.site_xpos(site));
            let q = push_joint(&model, &mut data, &a.joint, 3.0, 1.5);
            assert!(
                (q - a.range[1]).abs() < 0.03,
                "seed {seed}: {} at {q}",
                a.name
            );
            let after = st.world_from_station.apply_inverse(data.site_xpos(site));
            assert!(
                after[0] > before[0] + 0.2,
                "seed {seed}: {} handle did not swing outward",
                a.name
            );
            let q = push_joint(&model, &mut data, &a.joint, -3.0, 1.5);
            assert!(
                q.abs() < 0.03,
                "seed {seed}: {} did not close ({q})",
                a.name
            );
        }
    }
}

#[test]
fn doors_hinged_beside_a_wall_stop_short_of_it() {
    // kitchens 5, 14 (cabinet) and 26, 34 (microwave) have a door hinged near the south wall
    for seed in [5u64, 14, 26, 34] {
        let spec = generate_spec(seed);
        let (model, mut data) = load(&spec);
        let room = &spec.room;
        let limited: Vec<_> = spec
            .articulations()
            .filter(|a| a.kind == ArticulationKind::Door && a.range[1] < 1.7)
            .collect();
        assert!(
            !limited.is_empty(),
            "seed {seed}: no door limited by a wall"
        );
        for a in limited {
            let q = push_joint(&model, &mut data, &a.joint, 3.0, 1.5);
            assert!(
                (q - a.range[1]).abs() < 0.03,
                "seed {seed}: {} at {q}",
                a.name
            );
            let body = model.body(&a.body).unwrap();
            let (o, m) = (data.xpos(body), data.xmat(body));
            let s = -a.hinge_side;
            let edge = [DOOR_M, s * a.size_m[1], 0.0];
            let edge_w = [
                o[0] + m[0] * edge[0] + m[1] * edge[1],
                o[1] + m[3] * edge[0] + m[4] * edge[1],
            ];
            let h = data.site_xpos(model.site(&a.handle_site).unwrap());
            for p in [edge_w, [h[0], h[1]]] {
                let gap = p[0]
                    .min(room.size_x_m - p[0])
                    .min(p[1])
                    .min(room.size_y_m - p[1]);
                assert!(
                    gap > DOOR_WALL_CLEARANCE_M - 0.02,
                    "seed {seed}: {} open at {q:.3} comes {gap:.3} m from a wall",
                    a.name
                );
            }
            push_joint(&model, &mut data, &a.joint, -3.0, 1.5);
        }
    }
}

#[test]
fn microwave_button_presses_in_and_returns_by_its_spring() {
    let spec = generate_spec(2);
    let (model, mut data) = load(&spec);
    let a = spec.articulation("microwave_button").unwrap();
    let q = push_joint(&model, &mut data, &a.joint, 5.0, 0.5);
    assert!(a.normalised(q) > 0.95, "pressed to {q}");
    let q = push_joint(&model, &mut data, &a.joint, 0.0, 0.5);
    assert!(a.normalised(q) < 0.05, "did not return: {q}");
}

#[test]
fn stove_knobs_turn_and_hold_their_angle() {
    let spec = generate_spec(4);
    let (model, mut data) = load(&spec);
    for a in spec
        .articulations()
        .filter(|a| a.kind == ArticulationKind::Knob)
    {
        let q = push_joint(&model, &mut data, &a.joint, 0.2, 1.0);
        assert!(a.normalised(q) > 0.95, "{} turned to {q}", a.name);
        let q2 = push_joint(&model, &mut data, &a.joint, 0.0, 1.0);
        assert!(
            (q2 - q).abs() < 0.05,
            "{} did not hold ({q} -> {q2})",
            a.name
        );
    }
}

/// Joint targets (shoulder_pitch, elbow, wrist_pitch) that put the ee at (x, z) of the base
/// frame (shoulder yaw 0) with the gripper pointing straight down, elbow up.
fn top_down_ik(x_m: f64, z_m: f64, lift_m: f64) -> [f64; 3] {
    let (wx, wz) = (
        x_m - SHOULDER_X_M,
        z_m + WRIST_TO_EE_M - (SHOULDER_Z0_M + lift_m),
    );
    let d2 = wx * wx + wz * wz;
    let c2 = ((d2 - UPPER_ARM_M.powi(2) - FOREARM_M.powi(2)) / (2.0 * UPPER_ARM_M * FOREARM_M))
        .clamp(-1.0, 1.0);
    let t2 = -c2.acos();
    let t1 = wz.atan2(wx) - (FOREARM_M * t2.sin()).atan2(UPPER_ARM_M + FOREARM_M * t2.cos());
    [t1, t2, -std::f64::consts::FRAC_PI_2 - t1 - t2]
}

/// Where the grasp scene's robot stands (the room's middle, clear of walls).
const GRASP_BASE: [f64; 2] = [2.0, 2.0];

/// A one-counter scene: robot facing +x, counter front 0.40 m ahead, one object 0.62 m ahead.
fn grasp_scene(shape: Shape, mass_kg: f64, category: ObjectCategory) -> KitchenSpec {
    let mut spec = generate_spec(0);
    let [bx, by] = GRASP_BASE;
    let mut st = spec.station_of_kind(StationKind::Counter).unwrap().clone();
    st.world_from_station = Pose2 {
        x_m: bx + 0.40,
        y_m: by,
        yaw_rad: std::f64::consts::PI,
    };
    st.articulations.clear();
    let h = st.height_m;
    let mut obj = spec.objects[0].clone();
    obj.shape = shape;
    obj.category = category;
    obj.mass_kg = mass_kg;
    obj.friction = 0.6;
    obj.p_in_world = [bx + 0.62, by, h + shape.half_height_m() + 0.0005];
    obj.yaw_rad = 0.0;
    obj.station = st.name.clone();
    spec.stations = vec![st];
    spec.objects = vec![obj];
    spec.robot = robot::robot_spec(Pose2 {
        x_m: bx,
        y_m: by,
        yaw_rad: 0.0,
    });
    spec
}

/// Scripted pick and swing; returns how far the object slipped in the hand while carried (the
/// worst change of its ee-frame-free offset from the ee since the fingers closed).
fn scripted_grasp_and_swing(spec: &KitchenSpec) -> f64 {
    let (model, mut data) = load(spec);
    let obj = &spec.objects[0];
    let h = spec.stations[0].height_m;
    let lift = 0.35;
    let centre_z = obj.p_in_world[2];
    let grasp_z = centre_z + (obj.shape.half_height_m() - 0.03).max(0.0);
    let act = |name: &str| {
        spec.robot
            .actuators
            .iter()
            .position(|a| a.name == name)
            .unwrap()
    };
    let (i_lift, i_yaw, i_sp, i_el, i_wp) = (
        act("torso_lift"),
        act("shoulder_yaw"),
        act("shoulder_pitch"),
        act("elbow"),
        act("wrist_pitch"),
    );
    let (i_fl, i_fr) = (act("finger_l"), act("finger_r"));
    let ee = model.site(&spec.robot.ee_site).unwrap();
    let obj_body = model.body(&obj.name).unwrap();
    // (duration s, x, z, shoulder yaw, finger target)
    let open = robot::FINGER_MAX_M;
    let close = -0.02;
    let x = obj.p_in_world[0] - GRASP_BASE[0];
    let plan: Vec<(f64, f64, f64, f64, f64)> = vec![
        (1.5, x, grasp_z + 0.15, 0.0, open),
        (1.0, x, grasp_z, 0.0, open),
        (0.6, x, grasp_z, 0.0, close),
        (1.0, x, grasp_z + 0.15, 0.0, close),
        (0.8, x, grasp_z + 0.15, 0.55, close),
        (1.2, x, grasp_z + 0.15, -0.55, close),
        (0.8, x, grasp_z + 0.15, 0.0, close),
        (0.5, x, grasp_z + 0.15, 0.0, close),
    ];
    let mut prev = {
        let c = data.ctrl();
        (c[i_sp], c[i_el], c[i_wp], c[i_yaw], c[i_fl])
    };
    let mut worst_carry = 0.0f64;
    let mut grasp_offset: Option<[f64; 3]> = None;
    let mut checked_ik = false;
    for (k, &(dur, px, pz, yaw, fing)) in plan.iter().enumerate() {
        let [t1, t2, t3] = top_down_ik(px, pz, lift);
        let n = (dur / TIMESTEP_S) as usize;
        for i in 0..n {
            let s = ((i + 1) as f64 / n as f64).min(1.0);
            let c = data.ctrl_mut();
            c[i_lift] = lift;
            c[i_sp] = prev.0 + s * (t1 - prev.0);
            c[i_el] = prev.1 + s * (t2 - prev.1);
            c[i_wp] = prev.2 + s * (t3 - prev.2);
            c[i_yaw] = prev.3 + s * (yaw - prev.3);
            c[i_fl] = if fing < 0.0 {
                fing
            } else {
                prev.4 + s * (fing - prev.4)
            };
            c[i_fr] = c[i_fl];
            step_clean(&mut data, 1);
            if std::env::var_os("KITCHEN_TRACE").is_some() && i % 20 == 0 {
                let p = data.site_xpos(ee);
                let o = data.xpos(obj_body);
                eprintln!(
                    "phase {k} t {:.2} ee {:.3} {:.3} {:.3} obj {:.3} {:.3} {:.3}",
                    data.time_s(),
                    p[0],
                    p[1],
                    p[2],
                    o[0],
                    o[1],
                    o[2]
                );
            }
            if k >= 3 {
                let (p, o) = (data.site_xpos(ee), data.xpos(obj_body));
                let off = [o[0] - p[0], o[1] - p[1], o[2] - p[2]];
                let g = *grasp_offset.get_or_insert(off);
                worst_carry = worst_carry.max(dist(off, g));
            }
        }
        if k == 1 && !checked_ik {
            // the analytic IK and the MJCF kinematics agree (within servo sag)
            let p = data.site_xpos(ee);
            let want = [GRASP_BASE[0] + px, GRASP_BASE[1], pz];
            assert!(dist(p, want) < 0.02, "ee at {p:?}, wanted {want:?}");
            checked_ik = true;
        }
        prev = (t1, t2, t3, yaw, fing);
    }
    let z = data.xpos(obj_body)[2];
    assert!(z > h + 0.1, "object dropped: z {z}");
    worst_carry
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

#[test]
fn friction_grasp_lifts_and_carries_a_box_and_a_can_through_a_swing() {
    let cases = [
        (
            "box",
            Shape::Box {
                half_size_m: [0.03, 0.03, 0.04],
            },
            0.2,
            ObjectCategory::Box,
        ),
        (
            "can",
            Shape::Cylinder {
                radius_m: 0.033,
                half_height_m: 0.06,
            },
            0.35,
            ObjectCategory::Can,
        ),
        (
            "bottle",
            Shape::Cylinder {
                radius_m: 0.031,
                half_height_m: 0.11,
            },
            0.45,
            ObjectCategory::Bottle,
        ),
    ];
    for (label, shape, mass, cat) in cases {
        let spec = grasp_scene(shape, mass, cat);
        let slip = scripted_grasp_and_swing(&spec);
        eprintln!("{label} ({mass} kg): slipped {slip:.4} m in the hand while lifted and swung");
        // the object stays in the hand (the offset is measured in the world frame, so the
        // swing's rotation of the hand about the object also counts, a few mm)
        assert!(slip < 0.03, "{label}: object slipped {slip} m in the hand");
    }
}

/// Raw mj_step throughput of generated kitchens, one core. Run with
/// `cargo test --release kitchen::tests::step_throughput -- --ignored --nocapture`.
#[test]
#[ignore]
fn step_throughput_of_generated_kitchens() {
    for seed in 0..10u64 {
        let spec = generate_spec(seed);
        let (model, mut data) = load(&spec);
        let n = 4000;
        let t0 = std::time::Instant::now();
        let mut ncon = 0usize;
        for _ in 0..n {
            data.step().unwrap();
            ncon += data.ncon();
        }
        let dt = t0.elapsed().as_secs_f64();
        println!(
            "seed {seed}: nv {} objects {} steps/s {:.0} mean ncon {:.1}",
            model.nv(),
            spec.objects.len(),
            n as f64 / dt,
            ncon as f64 / n as f64
        );
    }
}

#[test]
#[ignore]
fn dump_kitchens_for_inspection() {
    for seed in 0..20u64 {
        let (_, xml) = generate(seed);
        std::fs::write(format!("/tmp/kh/kitchen_{seed}.xml"), xml).unwrap();
    }
}

#[test]
fn a_full_counter_gives_way_to_the_next_nearest_one() {
    // kitchen 117's drawer-stack counter, the one nearest the sink, is too crowded for some
    // episode seeds: those starts used to fail with "no free spot"
    let world = Arc::new(crate::kitchen::world::KitchenWorld::build(117).unwrap());
    let task = crate::kitchen::tasks::task("pick-counter-to-sink").unwrap();
    for seed in 0..20 {
        if let Err(e) = crate::kitchen::env::KitchenEnv::new(
            Arc::clone(&world),
            &task,
            seed,
            crate::kitchen::env::EnvConfig::default(),
        ) {
            panic!("episode seed {seed}: {e:#}");
        }
    }
}

#[test]
fn the_range_scan_sees_fixtures_in_front_of_the_walls_and_never_the_robot() {
    use crate::kitchen::env::{EnvConfig, KitchenEnv};
    let too_many = EnvConfig {
        range_scan_rays: 361,
        ..EnvConfig::default()
    };
    let e = too_many.validate().unwrap_err().to_string();
    assert!(
        e.contains("range_scan_rays = 361") && e.contains("at most 360"),
        "{e}"
    );
    let task = crate::kitchen::tasks::task("navigate-to-sink").unwrap();
    for seed in [3u64, 11] {
        let world = Arc::new(crate::kitchen::world::KitchenWorld::build(seed).unwrap());
        let plain = KitchenEnv::new(Arc::clone(&world), &task, 0, EnvConfig::default()).unwrap();
        assert_eq!(plain.observe().range_scan, None, "off by default");
        let n = 72;
        let cfg = EnvConfig {
            range_scan_rays: n,
            ..EnvConfig::default()
        };
        let env = KitchenEnv::new(Arc::clone(&world), &task, 0, cfg).unwrap();
        let scan = env.observe().range_scan.expect("scan requested");
        assert_eq!(scan.len(), n);
        let room = world.spec.room;
        let pose = env.base_pose();
        let mut nearer_than_the_wall = 0;
        for (i, &r) in scan.iter().enumerate() {
            let a = pose.yaw_rad + std::f64::consts::TAU * i as f64 / n as f64;
            let (c, s) = (a.cos(), a.sin());
            // distance along the ray to the room's rectangle [0, size_x] x [0, size_y]
            let exit = |p: f64, d: f64, size: f64| {
                if d > 1e-9 {
                    (size - p) / d
                } else if d < -1e-9 {
                    -p / d
                } else {
                    f64::INFINITY
                }
            };
            let wall = exit(pose.x_m, c, room.size_x_m).min(exit(pose.y_m, s, room.size_y_m));
            let r = r as f64;
            assert!(
                r > robot::BASE_RADIUS_M
                    && r <= wall.min(checkvla_obs::RANGE_SCAN_MAX_M as f64) + 0.02,
                "kitchen {seed} ray {i}: {r:.3} m, wall at {wall:.3} m"
            );
            if r < wall - 0.2 {
                nearer_than_the_wall += 1;
            }
        }
        // counters, cabinets and appliances stand in front of the walls
        assert!(
            nearer_than_the_wall >= n / 8,
            "kitchen {seed}: {nearer_than_the_wall} of {n}"
        );
    }
}

#[test]
fn an_open_cabinet_doors_handle_is_turned_by_its_hinge_side_in_its_cabinets_frame() {
    // what `[policy.model] host_frame` gives the policy for close-cabinet: the handle's heading
    // relative to its host (the cabinet) has the sign of the door's hinge side. The handle is
    // out of view at the start, so the expert drives until the head camera sees it.
    use crate::kitchen::env::{part_category, region_category, EnvConfig, KitchenEnv, Status};
    use crate::kitchen::expert::{Expert, ExpertConfig};
    let task = tasks::task("close-cabinet").unwrap();
    let (mut checked, mut sides) = (0, std::collections::BTreeSet::new());
    for seed in 0..12u64 {
        let world = Arc::new(world::KitchenWorld::build(seed).unwrap());
        let doors: Vec<_> = world
            .spec
            .articulations()
            .filter(|a| a.kind == ArticulationKind::Door && !a.name.starts_with("microwave"))
            .collect();
        if doors.len() != 1 {
            continue;
        }
        let Ok(mut env) = KitchenEnv::new(Arc::clone(&world), &task, seed, EnvConfig::default())
        else {
            continue;
        };
        let mut ex = Expert::new(ExpertConfig::default());
        let mut seen = None;
        for _ in 0..30 {
            let obs = env.observe();
            if let Some(i) = obs
                .entities
                .iter()
                .position(|e| e.category == part_category::CABINET_DOOR_HANDLE)
            {
                seen = Some((obs, i));
                break;
            }
            if env.status != Status::Running {
                break;
            }
            let a = ex.act(&env);
            env.step(&a).unwrap();
        }
        let Some((obs, i)) = seen else {
            continue;
        };
        let j = checkvla_policy::encode::host_of(&obs, i)
            .unwrap_or_else(|| panic!("kitchen {seed}: the open door's handle has no host"));
        assert_eq!(
            obs.entities[j].category,
            region_category::CABINET,
            "kitchen {seed}"
        );
        let rel = tasks::wrap((obs.entities[i].yaw_in_base - obs.entities[j].yaw_in_base) as f64);
        assert!(
            rel.abs() > 0.3 && rel.signum() == doors[0].hinge_side.signum(),
            "kitchen {seed}: relative heading {rel:.3}, hinge side {}",
            doors[0].hinge_side
        );
        checked += 1;
        sides.insert(doors[0].hinge_side > 0.0);
    }
    assert!(
        checked >= 5 && sides.len() == 2,
        "{checked} kitchens, sides {sides:?}"
    );
}

#[test]
fn panel_probes_see_the_open_cabinet_door_beside_the_robot_at_the_start() {
    // `[env] articulation_panel_probes`: at the start of close-cabinet the open door's handle
    // stands beside the robot, 90° off the head camera's axis, so the handle alone is out of
    // view; the door's panel reaches into view and, probed, reports the handle at once. The
    // key changes which entities are seen, never where they are reported.
    use crate::kitchen::env::{part_category, EnvConfig, KitchenEnv};
    let task = tasks::task("close-cabinet").unwrap();
    let on = EnvConfig::default();
    assert!(on.articulation_panel_probes, "the probes are on by default");
    let off = EnvConfig {
        articulation_panel_probes: false,
        ..EnvConfig::default()
    };
    let (mut episodes, mut seen_off, mut seen_on) = (0, 0, 0);
    for seed in 0..10u64 {
        let world = Arc::new(world::KitchenWorld::build(seed).unwrap());
        let door = world
            .articulations
            .iter()
            .find(|a| a.kind == ArticulationKind::Door && !a.name.starts_with("microwave"));
        let Some(door) = door else { continue };
        assert!(
            door.panel_geom.is_some(),
            "kitchen {seed}: the door has no panel geom"
        );
        let handle = |cfg: &EnvConfig| {
            let env = KitchenEnv::new(Arc::clone(&world), &task, seed, cfg.clone()).ok()?;
            let obs = env.observe();
            let all: Vec<_> = obs
                .entities
                .iter()
                .map(|e| (e.category.clone(), e.p_in_base))
                .collect();
            Some((
                obs.entities
                    .iter()
                    .find(|e| e.category == part_category::CABINET_DOOR_HANDLE)
                    .map(|e| e.p_in_base),
                all,
            ))
        };
        let (Some((off, all_off)), Some((on_h, all_on))) = (handle(&off), handle(&on)) else {
            continue;
        };
        episodes += 1;
        seen_off += off.is_some() as usize;
        seen_on += on_h.is_some() as usize;
        if let (Some(a), Some(b)) = (off, on_h) {
            assert_eq!(a, b, "kitchen {seed}: the probes moved the reported handle");
        }
        // everything seen without the probes is seen with them, at the same place
        for e in &all_off {
            assert!(
                all_on.contains(e),
                "kitchen {seed}: {e:?} lost with the probes"
            );
        }
    }
    assert!(
        episodes >= 5,
        "only {episodes} close-cabinet episodes built"
    );
    assert!(
        seen_on >= episodes - 1 && seen_on >= seen_off + episodes / 2,
        "handle seen at the start in {seen_on} of {episodes} with the probes, {seen_off} without"
    );
}
