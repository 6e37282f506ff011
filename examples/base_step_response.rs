//! Diagnostic: the base's response to a constant velocity command from rest, in a kitchen's
//! start pose with the arm at home. For each command magnitude along forward, lateral and yaw:
//! the displacement after 10 ticks against the command's, and the velocity reached at the end
//! against the commanded one. A drive into a fixture shows as a stall (end velocity 0).
//!
//! `cargo run --release --example base_step_response -- TASK KITCHEN_SEED EPISODE_SEED`
mod common;

use checkvla::kitchen::env::{EnvConfig, KitchenEnv};
use checkvla_obs::action::{BASE_LIN_MPS, BASE_YAW_RADPS, DIM, DT_S};

fn main() -> anyhow::Result<()> {
    let (task, world, seed) = common::task_kitchen_seed()?;
    println!(
        "channel | command | commanded over 10 ticks | measured | ratio | end velocity / commanded"
    );
    for ch in 0..3 {
        for cmd in [0.02f32, 0.05, 0.1, 0.2, 0.4, 1.0] {
            let mut env = KitchenEnv::new(
                std::sync::Arc::clone(&world),
                &task,
                seed,
                EnvConfig::default(),
            )?;
            let o0 = env.observe().proprio.base_odom;
            let mut a = vec![0.0f32; DIM];
            a[checkvla_obs::action::GRIPPER] = 1.0;
            a[ch] = cmd;
            for _ in 0..10 {
                env.step(&a)?;
            }
            let o = env.observe();
            let (o1, v) = (o.proprio.base_odom, o.proprio.base_vel);
            let unit = if ch == 2 {
                BASE_YAW_RADPS
            } else {
                BASE_LIN_MPS
            };
            let want = cmd * unit * DT_S * 10.0;
            let (s, c) = o0[2].sin_cos();
            let (dx, dy) = (o1[0] - o0[0], o1[1] - o0[1]);
            let got = match ch {
                0 => c * dx + s * dy,
                1 => -s * dx + c * dy,
                _ => o1[2] - o0[2],
            };
            println!(
                "{} | {cmd} | {want:.4} | {got:.4} | {:.2} | {:.2}",
                ["forward", "lateral", "yaw"][ch],
                got / want,
                v[ch] / (cmd * unit)
            );
        }
    }
    Ok(())
}
