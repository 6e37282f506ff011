//! What the diagnostic examples share: the `TASK KITCHEN SEED` arguments and the open-loop
//! policy call, and a summary statistic. Each example uses only some of it.
#![allow(dead_code)]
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

/// Index of the task object in `obs`: among the entities whose category the instruction names
/// ("... the {category} ..."), the one nearest `point` (base frame); None when none is visible.
pub fn instruction_object_near(obs: &checkvla_obs::Observation, point: [f32; 3]) -> Option<usize> {
    let d2 = |e: &checkvla_obs::Entity| -> f32 {
        (0..3).map(|k| (e.p_in_base[k] - point[k]).powi(2)).sum()
    };
    obs.entities
        .iter()
        .enumerate()
        .filter(|(_, e)| {
            !e.category.is_empty() && obs.instruction.contains(&format!("the {} ", e.category))
        })
        .min_by(|(_, a), (_, b)| d2(a).total_cmp(&d2(b)))
        .map(|(i, _)| i)
}

/// The policy of the assets folder `dir` as the diagnostics run it: no detector draws, the
/// default consensus draws.
pub fn consensus_policy(dir: &str) -> anyhow::Result<checkvla_policy::CheckVlaPolicy> {
    let paths = checkvla::experiments::assets::AssetPaths::new(std::path::Path::new(dir));
    let (ckpt, _) = checkvla::experiments::assets::load_policy(&paths)?;
    let runtime = checkvla_policy::PolicyRuntimeConfig {
        detector_samples: 0,
        consensus_samples: checkvla::settings::Settings::default()
            .policy
            .consensus_samples,
        ..Default::default()
    };
    Ok(checkvla_policy::CheckVlaPolicy::new(ckpt, runtime)?)
}

/// The first `n` open-loop test-split episodes of `task`, as `evaluate` runs them.
pub fn test_episodes(
    task: &str,
    n: usize,
) -> anyhow::Result<Vec<checkvla::experiments::episode::EpisodeSpec>> {
    checkvla::experiments::run::episode_specs(
        task,
        checkvla_control::ExecutionMode::OpenLoop,
        n,
        0,
        None,
        checkvla::kitchen::Split::Test,
    )
}

/// One unguided open-loop chunk of `pol` for `obs` (10 Euler steps, empty keyframe bank), as
/// the diagnostics call the policy.
pub fn open_loop_chunk(
    pol: &mut checkvla_policy::CheckVlaPolicy,
    obs: &checkvla_obs::Observation,
    rng: &mut rand_chacha::ChaCha8Rng,
) -> anyhow::Result<Vec<f32>> {
    Ok(pol
        .sample(
            obs,
            &checkvla_policy::BankTokens::empty(),
            &checkvla_policy::ChunkRequest::unguided(10),
            0,
            rng,
        )?
        .actions)
}

/// RMS and standard deviation of `xs`.
pub fn rms_std(xs: &[f64]) -> (f64, f64) {
    let n = xs.len().max(1) as f64;
    let mean = xs.iter().sum::<f64>() / n;
    let rms = (xs.iter().map(|x| x * x).sum::<f64>() / n).sqrt();
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
    (rms, var.sqrt())
}
