//! Diagnostic: one expert episode, one line per tick: stage, base pose, ee (base frame), torso,
//! hand pitch, cabinet door opening, task object and the robot's contacts. `JOINTS=1` adds arm
//! joints, servo targets and the gripper opening; `PADS=1` lists each pad contact in the ee
//! frame with its normal; `BASE=1` adds the tick's base command (forward, lateral, yaw) and
//! the base velocity measured after it, base frame; `OPEN=1` the gripper opening's heading in the
//! base frame (the ee site's y axis) as measured and as the arm's joints give it, and the
//! wrist roll target. `cargo run --release --example expert_tick_dump -- TASK KITCHEN SEED`
use checkvla::kitchen::env::{EnvConfig, KitchenEnv, Status};
use checkvla::kitchen::expert::{Expert, ExpertConfig};
use checkvla::kitchen::tasks::WorldView;
use std::sync::Arc;

mod common;

fn main() -> anyhow::Result<()> {
    let (task, world, seed) = common::task_kitchen_seed()?;
    let mut env = KitchenEnv::new(Arc::clone(&world), &task, seed, EnvConfig::default())?;
    // SYNC=P: chunk-synchronised stage switches with period P (`collect --sync-subgoals`)
    let sync: u64 = std::env::var("SYNC").map_or(Ok(0), |v| v.parse())?;
    let mut ex = Expert::new(ExpertConfig {
        trace: true,
        subgoal_sync_period: sync,
        ..ExpertConfig::default()
    });
    let mut rng =
        <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(seed ^ 0x6578_7065_7274_2121);
    let arts: Vec<String> = world.spec.articulations().map(|a| a.name.clone()).collect();
    let obj = env.task.object.clone();
    while env.status == Status::Running {
        let (_clean, noisy) = ex.act_noisy(&env, &mut rng, 0.0);
        env.step(&noisy)?;
        let b = env.base_pose();
        let ee = env.ee_in_base();
        let mut s = format!(
            "t {:3} {:?} base {:.3} {:.3} {:.3} ee {:.3} {:.3} {:.3} torso {:.3} pitch {:.2}",
            env.tick,
            ex.stage(),
            b.x_m,
            b.y_m,
            b.yaw_rad,
            ee[0],
            ee[1],
            ee[2],
            env.targets.torso,
            env.hand_pitch()
        );
        for a in &arts {
            if a.contains("cabinet") {
                s += &format!(" {a} {:.3}", env.articulation(a));
            }
        }
        if let Some(o) = &obj {
            if let Some(oo) = world.object(o) {
                let p = env.data.xpos(oo.body);
                s += &format!(
                    " obj {:.3} {:.3} {:.3} grasped {}",
                    p[0],
                    p[1],
                    p[2],
                    env.grasped(o)
                );
            }
        }
        if std::env::var_os("BASE").is_some() {
            let v = env.observe().proprio.base_vel;
            s += &format!(
                " cmd {:+.2} {:+.2} {:+.2} vel {:+.3} {:+.3} {:+.3}",
                noisy[0], noisy[1], noisy[2], v[0], v[1], v[2]
            );
        }
        if std::env::var_os("JOINTS").is_some() {
            let q = env.data.qpos();
            let qa: Vec<String> = world
                .robot
                .arm
                .iter()
                .map(|d| format!("{:.2}", q[d.qadr]))
                .collect();
            let qc: Vec<String> = env
                .targets
                .q_cmd
                .iter()
                .map(|v| format!("{:.2}", v))
                .collect();
            s += &format!(
                " q [{}] cmd [{}] tgt {:.3} {:.3} {:.3} grip {:.2}",
                qa.join(" "),
                qc.join(" "),
                env.targets.ee_in_base[0],
                env.targets.ee_in_base[1],
                env.targets.ee_in_base[2],
                env.gripper_opening()
            );
        }
        if std::env::var_os("OPEN").is_some() {
            // the opening heading (the ee site's y axis) in the base frame, as measured, and as
            // the arm's joints give it (shoulder yaw q0, hand pitch P, wrist roll q4)
            let r = env.data.site_xmat(world.robot.ee_site);
            let measured = r[4].atan2(r[1]) - b.yaw_rad;
            let pr = env.observe().proprio;
            let (q0, q4, p) = (
                pr.arm_q[0] as f64,
                pr.wrist_roll as f64,
                pr.hand_pitch as f64,
            );
            let from_joints = q0 + q4.cos().atan2(-q4.sin() * p.sin());
            let w = |a: f64| {
                (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
            };
            s += &format!(
                " open {:+.3} joints {:+.3} (q0 {q0:+.2} q4 {q4:+.2} roll cmd {:+.2})",
                w(measured),
                w(from_joints),
                env.targets.wrist_roll
            );
        }
        let m = &world.model;
        let mut cs = Vec::new();
        for c in env.data.contacts() {
            let g1 = m.name_of(checkvla::mujoco::ObjKind::Geom, c.geom1.0);
            let g2 = m.name_of(checkvla::mujoco::ObjKind::Geom, c.geom2.0);
            let robot = [
                "base", "mast", "torso", "shoulder", "upper", "forearm", "wrist", "palm", "finger",
            ];
            if std::env::var_os("PADS").is_some() && (g1.contains("pad") || g2.contains("pad")) {
                let ee = env.data.site_xpos(world.robot.ee_site);
                let r = env.data.site_xmat(world.robot.ee_site);
                let d = [
                    c.p_in_world[0] - ee[0],
                    c.p_in_world[1] - ee[1],
                    c.p_in_world[2] - ee[2],
                ];
                let l = [
                    r[0] * d[0] + r[3] * d[1] + r[6] * d[2],
                    r[1] * d[0] + r[4] * d[1] + r[7] * d[2],
                    r[2] * d[0] + r[5] * d[1] + r[8] * d[2],
                ];
                let nn = [c.frame[0], c.frame[1], c.frame[2]];
                let nl = [
                    r[0] * nn[0] + r[3] * nn[1] + r[6] * nn[2],
                    r[1] * nn[0] + r[4] * nn[1] + r[7] * nn[2],
                    r[2] * nn[0] + r[5] * nn[1] + r[8] * nn[2],
                ];
                println!("    pad contact {g1}-{g2} at ee-frame {:.3} {:.3} {:.3} dist {:.4} normal {:.2} {:.2} {:.2}", l[0], l[1], l[2], c.dist_m, nl[0], nl[1], nl[2]);
            }
            if robot.iter().any(|r| g1.starts_with(r) || g2.starts_with(r))
                && !(g1.contains("floor") || g2.contains("floor"))
            {
                cs.push(format!("{g1}-{g2}"));
            }
        }
        cs.sort();
        cs.dedup();
        println!("{s} C[{}]", cs.join(","));
    }
    println!("status {:?} ticks {}", env.status, env.tick);
    Ok(())
}
