//! Diagnostic: the shipped policy open loop and the expert side by side on one kitchen and
//! episode seed. Every 5 ticks: base pose, end effector in the base frame, gripper opening,
//! the current subtask, and for the policy the action the expert would take in its state.
//! `cargo run --release --example policy_trace -- TASK KITCHEN EPISODE_SEED [ASSETS]`
use std::sync::Arc;

use checkvla::experiments::assets::AssetPaths;
use checkvla::kitchen::env::{EnvConfig, KitchenEnv, Status};
use checkvla::kitchen::expert::{Expert, ExpertConfig};
use checkvla_policy::{BankTokens, CheckVlaPolicy, ChunkRequest, PolicyRuntimeConfig};
use rand::SeedableRng;

mod common;

fn fmt(v: &[f32]) -> String {
    v.iter()
        .map(|x| format!("{x:+.2}"))
        .collect::<Vec<_>>()
        .join(" ")
}

fn line(who: &str, env: &KitchenEnv, a: &[f32], b: Option<&[f32; 10]>) {
    let bp = env.base_pose();
    let ee = env.ee_in_base();
    let obs = env.observe();
    println!(
        "{who} t{:>4} base ({:+.2},{:+.2},{:+.2}) ee ({:+.2},{:+.2},{:+.2}) grip {:.3} [{}] a [{}]{}",
        env.tick,
        bp.x_m,
        bp.y_m,
        bp.yaw_rad,
        ee[0],
        ee[1],
        ee[2],
        env.gripper_opening(),
        obs.subtask,
        fmt(a),
        b.map(|b| format!(" expert [{}]", fmt(b))).unwrap_or_default()
    );
}

fn main() -> anyhow::Result<()> {
    let (task, world, seed) = common::task_kitchen_seed()?;
    let assets = std::env::args().nth(4).unwrap_or_else(|| "assets".into());
    let (ckpt, _) = checkvla::experiments::assets::load_policy(&AssetPaths::new(assets.as_ref()))?;
    let mut pol = CheckVlaPolicy::new(ckpt, PolicyRuntimeConfig::default())?;
    let (h, m) = (pol.config().horizon, pol.config().action_dim);
    // expert
    let mut env = KitchenEnv::new(Arc::clone(&world), &task, seed, EnvConfig::default())?;
    let mut ex = Expert::new(ExpertConfig::default());
    while env.status == Status::Running {
        let a = ex.act(&env);
        if env.tick % 5 == 0 {
            line("E", &env, &a, None);
        }
        env.step(&a)?;
    }
    println!("expert: {:?} at tick {}", env.status, env.tick);
    // policy, open loop
    let mut env = KitchenEnv::new(Arc::clone(&world), &task, seed, EnvConfig::default())?;
    let mut shadow = Expert::new(ExpertConfig::default());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut chunk = Vec::new();
    while env.status == Status::Running {
        let j = (env.tick as usize) % h;
        if j == 0 {
            let obs = env.observe();
            chunk = pol
                .sample(
                    &obs,
                    &BankTokens::empty(),
                    &ChunkRequest::unguided(10),
                    0,
                    &mut rng,
                )?
                .actions;
        }
        let a = &chunk[j * m..(j + 1) * m];
        let e = shadow.act(&env);
        if env.tick % 5 == 0 {
            line("P", &env, a, Some(&e));
        }
        env.step(a)?;
    }
    println!("policy: {:?} at tick {}", env.status, env.tick);
    Ok(())
}
