//! Diagnostic: one expert episode with stage transitions printed, and the fixture state.
//! `cargo run --release --example expert_trace -- TASK KITCHEN EPISODE_SEED`
use checkvla::kitchen::expert::{run_expert_episode, ExpertConfig};

mod common;

fn main() -> anyhow::Result<()> {
    let (task, world, seed) = common::task_kitchen_seed()?;
    let cfg = ExpertConfig {
        trace: true,
        ..ExpertConfig::default()
    };
    let (o, _) = run_expert_episode(world, &task, seed, 0.0, &cfg)?;
    println!("{o:?}");
    Ok(())
}
