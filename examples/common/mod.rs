//! What the diagnostic examples share: the `TASK KITCHEN SEED` arguments.
use std::sync::Arc;

use anyhow::Context;
use checkvla::kitchen::tasks::TaskDef;
use checkvla::kitchen::world::KitchenWorld;

/// Task, built kitchen and episode seed from the command line `TASK KITCHEN SEED`.
pub fn task_kitchen_seed() -> anyhow::Result<(TaskDef, Arc<KitchenWorld>, u64)> {
    let a: Vec<String> = std::env::args().collect();
    let usage = "arguments: TASK KITCHEN_SEED EPISODE_SEED";
    let arg = |i: usize| a.get(i).map(String::as_str).context(usage);
    let task = checkvla::kitchen::tasks::task(arg(1)?)?;
    let world = Arc::new(KitchenWorld::build(arg(2)?.parse().context(usage)?)?);
    let seed = arg(3)?.parse().context(usage)?;
    Ok((task, world, seed))
}
