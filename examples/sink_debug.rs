//! Diagnostic: rerun one expert episode and print the tick where physics went unstable, with
//! the contacts of that moment. `cargo run --release --example sink_debug -- TASK KITCHEN SEED`
use checkvla::kitchen::env::{EnvConfig, KitchenEnv, Status};
use checkvla::kitchen::expert::{Expert, ExpertConfig};
use std::sync::Arc;

mod common;

fn main() -> anyhow::Result<()> {
    let (task, world, seed) = common::task_kitchen_seed()?;
    let mut env = KitchenEnv::new(Arc::clone(&world), &task, seed, EnvConfig::default())?;
    let mut ex = Expert::new(ExpertConfig::default());
    let mut rng =
        <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(seed ^ 0x6578_7065_7274_2121);
    for o in &world.objects {
        println!(
            "object {} {} dadr {} half {:?} mass {:.4}",
            o.name,
            o.category,
            o.dadr,
            o.half_size,
            world.model.body_mass(o.body)
        );
    }
    while env.status == Status::Running {
        let (clean, noisy) = ex.act_noisy(&env, &mut rng, 0.0);
        let _ = clean;
        let prev = env.data.snapshot();
        env.step(&noisy)?;
        if env.status == Status::SimUnstable {
            println!("unstable at tick {} phase {:?}", env.tick, env.phase());
            env.data.restore(&prev)?;
            for k in 0..20 {
                let r = env.data.step()?;
                let nc = env.data.contacts().len();
                let maxv = env.data.qvel().iter().fold(0.0f64, |m, v| m.max(v.abs()));
                let arg = env
                    .data
                    .qvel()
                    .iter()
                    .enumerate()
                    .fold(
                        (0, 0.0f64),
                        |m, (i, v)| if v.abs() > m.1 { (i, v.abs()) } else { m },
                    )
                    .0;
                println!(
                    "  substep {k}: warnings {:?} contacts {nc} max|qvel| {maxv:.2} at dof {arg}",
                    r.warnings
                );
                if k == 0 {
                    for c in env.data.contacts() {
                        let m = &world.model;
                        println!(
                            "    {} - {} dist {:.4}",
                            m.name_of(checkvla::mujoco::ObjKind::Geom, c.geom1.0),
                            m.name_of(checkvla::mujoco::ObjKind::Geom, c.geom2.0),
                            c.dist_m
                        );
                    }
                }
                if r.is_unstable() {
                    for c in env.data.contacts() {
                        println!("    {:?}", c);
                    }
                    break;
                }
            }
        }
    }
    println!("status {:?} ticks {}", env.status, env.tick);
    Ok(())
}
