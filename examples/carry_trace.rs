//! Diagnostic: how a pick-and-place episode of the policy goes once the object is held, under
//! the same loop, config and episodes as `checkvla evaluate` (open loop). For every grasp of
//! the task object: the tick it began, whether and when it lifted, the tick it ended and how
//! (let go while the gripper was commanded open, or slipped while it was commanded closed),
//! the object's height, the hand's height and the base's speed then, and where the object
//! was at the end of the episode.
//!
//! `cargo run --release --example carry_trace -- TASK EPISODES [ASSETS] [KEY=VALUE...]`
//! (episode i of `evaluate --episodes N` is i here; the config keys as `--set` takes them).
use std::sync::Arc;

use anyhow::Context;
use checkvla::experiments::assets::AssetPaths;
use checkvla::experiments::episode::{run_in_env, EpisodeSpec, Recording};
use checkvla::experiments::run::Models;
use checkvla::kitchen::env::KitchenEvent;
use checkvla::kitchen::layout::Split;
use checkvla::kitchen::world::KitchenWorld;
use checkvla_control::toy::ScriptedMonitor;
use checkvla_control::ExecutionMode;
use checkvla_obs::action;

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    let usage = "arguments: TASK EPISODES [ASSETS] [KEY=VALUE...]";
    let task = a.get(1).context(usage)?.clone();
    let n: usize = a.get(2).context(usage)?.parse().context(usage)?;
    let assets = a
        .get(3)
        .filter(|s| !s.contains('='))
        .cloned()
        .unwrap_or_else(|| "assets".into());
    let sets: Vec<String> = a
        .iter()
        .skip(3)
        .filter(|s| s.contains('='))
        .cloned()
        .collect();
    let settings = checkvla::settings::Settings::load(None, &sets)?;
    let models = Models::load(
        &AssetPaths::new(assets.as_ref()),
        ExecutionMode::OpenLoop,
        &settings,
    )?;
    let specs: Vec<EpisodeSpec> = checkvla::experiments::run::episode_specs(
        &task,
        ExecutionMode::OpenLoop,
        n,
        0,
        None,
        Split::Test,
    )?;
    for spec in &specs {
        let world = Arc::new(KitchenWorld::build(spec.kitchen_seed)?);
        let mut policy = models.new_policy();
        let mut monitor = ScriptedMonitor::new([], 0.0);
        let rec = Recording {
            trajectory: true,
            ..Default::default()
        };
        let (r, _, env, _) = run_in_env(&world, spec, &settings, &mut policy, &mut monitor, rec)?;
        println!(
            "episode {} kitchen {}: {} at tick {}, object at the end: {}",
            spec.episode_seed,
            spec.kitchen_seed,
            if r.success { "success" } else { "failure" },
            r.ticks,
            r.object_at_end.as_deref().unwrap_or("-")
        );
        // how the base's command changes from one tick to the next: inside a 5-tick action
        // patch, across a patch boundary inside a chunk, across a chunk boundary
        let patch = models.policy.config.patch.max(1);
        let horizon = models.policy.config.horizon;
        for (group, channels) in [("base", 0..3), ("arm", 3..8)] {
            let mut jumps = [(0.0f64, 0usize); 3];
            for t in 1..env.actions.len() {
                let (p, q) = (&env.actions[t - 1], &env.actions[t]);
                let d: f64 = channels
                    .clone()
                    .map(|c| (q[c] - p[c]).abs() as f64)
                    .sum::<f64>()
                    / channels.len() as f64;
                let k = if t % horizon == 0 {
                    2
                } else if t % patch == 0 {
                    1
                } else {
                    0
                };
                jumps[k].0 += d;
                jumps[k].1 += 1;
            }
            let mean = |(s, n): (f64, usize)| s / n.max(1) as f64;
            println!(
                "  {group} command change per tick (mean |Δa| per channel): inside patches {:.3}, across patches {:.3}, across chunks {:.3}",
                mean(jumps[0]),
                mean(jumps[1]),
                mean(jumps[2])
            );
        }
        // per tick: the executed action and the observation before it
        let obs_at = |t: u64| env.observations.iter().find(|o| o.tick == t);
        let act_at = |t: u64| env.actions.get(t as usize);
        let mut start: Option<u64> = None;
        let mut lift: Option<u64> = None;
        for (t, e) in &env.events {
            match e {
                KitchenEvent::Grasped { .. } => {
                    start = Some(*t);
                    lift = None;
                }
                KitchenEvent::Lifted { .. } => lift = Some(*t),
                KitchenEvent::GraspLost { .. } => {
                    // the command that ended it: the last few ticks' gripper channel
                    let grip: Vec<String> = (t.saturating_sub(3)..*t)
                        .filter_map(|k| act_at(k).map(|a| format!("{:+.2}", a[action::GRIPPER])))
                        .collect();
                    let commanded_open = (t.saturating_sub(3)..*t)
                        .filter_map(act_at)
                        .any(|a| a[action::GRIPPER] > 0.0);
                    let o = obs_at(t.saturating_sub(1));
                    let base = act_at(t.saturating_sub(1)).map_or(String::new(), |a| {
                        format!("base cmd ({:+.2},{:+.2},{:+.2})", a[0], a[1], a[2])
                    });
                    let subtask = o.map_or("", |o| o.subtask.as_str());
                    let ee_z = o.map_or(f32::NAN, |o| o.proprio.ee_in_base[2]);
                    println!(
                        "  grasp {}..{} ({} ticks){}: {} [{}], hand z {:+.2} in base, {base}, subtask \"{subtask}\"",
                        start.unwrap_or(0),
                        t,
                        t - start.unwrap_or(0),
                        lift.map_or(" not lifted".into(), |l| format!(" lifted at {l}")),
                        if commanded_open { "let go" } else { "slipped" },
                        grip.join(" "),
                        ee_z,
                    );
                    if std::env::var_os("VERBOSE").is_some() {
                        for k in t.saturating_sub(8)..=*t {
                            if let (Some(a), Some(o)) = (act_at(k), obs_at(k)) {
                                let f = |v: &[f32]| {
                                    v.iter()
                                        .map(|x| format!("{x:+.2}"))
                                        .collect::<Vec<_>>()
                                        .join(" ")
                                };
                                println!(
                                    "    t{k} a [{}] grip {:.3} ee ({})",
                                    f(a),
                                    o.proprio.gripper,
                                    f(&o.proprio.ee_in_base)
                                );
                            }
                        }
                    }
                    start = None;
                }
                _ => {}
            }
        }
        if let Some(s) = start {
            println!(
                "  grasp {s}.. still held at the end{}",
                lift.map_or(" not lifted".into(), |l| format!(", lifted at {l}"))
            );
        }
    }
    Ok(())
}
