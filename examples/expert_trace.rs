//! Diagnostic: one expert episode with stage transitions printed, and the fixture state.
//! `cargo run --release --example expert_trace -- TASK KITCHEN EPISODE_SEED`
use checkvla::kitchen::expert::{run_expert_episode, ExpertConfig};
use std::sync::Arc;

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    let task = checkvla::kitchen::tasks::task(&a[1])?;
    let world = Arc::new(checkvla::kitchen::world::KitchenWorld::build(
        a[2].parse()?,
    )?);
    let cfg = ExpertConfig {
        trace: true,
        ..ExpertConfig::default()
    };
    let (o, _) = run_expert_episode(world, &task, a[3].parse()?, 0.0, &cfg)?;
    println!("{o:?}");
    Ok(())
}
