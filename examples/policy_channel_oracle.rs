//! Diagnostic: which of the policy's action channels cost it the task. Runs the policy open
//! loop on TASK's test episodes (empty keyframe bank, unguided chunks, the default consensus
//! draws) with the channels listed in CHANNELS taken from the scripted expert instead, which
//! runs beside it every tick on the privileged state: the expert's command for those channels,
//! the policy's for the rest. `none` replaces nothing; `expert` runs the expert alone. Each
//! variant runs the same episodes with the same noise. Success and grasps are split by the task
//! object's category, since a top-down grasp turns the wrist to a box's, a loaf's or a straw's
//! axis and to nothing for round objects; each episode's line also says where the object
//! ended, the wrist roll (rad) when it was first held, and how far the wrist rolled (summed
//! over ticks) while it was held.
//! `cargo run --release --example policy_channel_oracle -- ASSETS_DIR TASK EPISODES VARIANT...`
//! with each VARIANT `none`, `expert` or a comma list of channel indices (`7`, `3,4,5`).
mod common;

use std::collections::BTreeMap;

use checkvla::experiments::run::WorldCache;
use checkvla::kitchen::env::{KitchenEnv, Status};
use checkvla::kitchen::expert::{Expert, ExpertConfig};
use checkvla::kitchen::tasks::WorldView;
use rand::SeedableRng;

enum Variant {
    Policy(Vec<usize>),
    Expert,
}

fn parse(v: &str, m: usize) -> anyhow::Result<Variant> {
    Ok(match v {
        "none" => Variant::Policy(Vec::new()),
        "expert" => Variant::Expert,
        list => {
            let ch: Vec<usize> = list
                .split(',')
                .map(|c| c.trim().parse::<usize>())
                .collect::<Result<_, _>>()
                .map_err(|_| anyhow::anyhow!("variant `{list}`: none, expert or channels"))?;
            anyhow::ensure!(
                ch.iter().all(|&c| c < m),
                "variant `{list}`: channels are 0..{m}"
            );
            Variant::Policy(ch)
        }
    })
}

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    anyhow::ensure!(
        a.len() >= 5,
        "arguments: ASSETS_DIR TASK EPISODES VARIANT... (none, expert, or channels: 7, 3,4,5)"
    );
    let task = &a[2];
    let n: usize = a[3].parse()?;
    let mut pol = common::consensus_policy(&a[1])?;
    let (h, m) = (pol.config().horizon, pol.config().action_dim);
    let variants: Vec<(String, Variant)> = a[4..]
        .iter()
        .map(|v| Ok((v.clone(), parse(v, m)?)))
        .collect::<anyhow::Result<_>>()?;
    let def = checkvla::kitchen::tasks::task(task)?;
    let specs = common::test_episodes(task, n)?;
    let cache = WorldCache::default();
    let env_cfg = checkvla::settings::Settings::default().env;
    // variant -> category -> (episodes, successes, grasped)
    let mut table: Vec<BTreeMap<String, [usize; 3]>> = vec![BTreeMap::new(); variants.len()];
    for s in &specs {
        let world = cache.get(s.kitchen_seed)?;
        let mut line = format!("k{:3} e{:2}", s.kitchen_seed, s.episode_seed);
        for (vi, (name, variant)) in variants.iter().enumerate() {
            let mut env = KitchenEnv::new(world.clone(), &def, s.episode_seed, env_cfg.clone())?;
            let obj = env.task.object.clone().unwrap_or_default();
            let cat = env.task.object_category.clone().unwrap_or("-".into());
            let mut expert = Expert::new(ExpertConfig::default());
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(s.episode_seed);
            let mut chunk = Vec::new();
            let mut grasped = false;
            // how far the wrist rolled while the object was held, rad
            let mut held_roll = 0.0f64;
            // the wrist roll target when the object was first held, rad
            let mut roll_at_grasp = f64::NAN;
            while env.status == Status::Running {
                let ex = expert.act(&env).to_vec();
                let act: Vec<f32> = match variant {
                    Variant::Expert => ex,
                    Variant::Policy(from_expert) => {
                        let j = env.tick as usize % h;
                        if j == 0 {
                            chunk = common::open_loop_chunk(&mut pol, &env.observe(), &mut rng)?;
                        }
                        let mut act = chunk[j * m..(j + 1) * m].to_vec();
                        for &c in from_expert {
                            act[c] = ex[c];
                        }
                        act
                    }
                };
                let roll = env.targets.wrist_roll;
                env.step(&act)?;
                let held = !obj.is_empty() && env.grasped(&obj);
                if held {
                    if roll_at_grasp.is_nan() {
                        roll_at_grasp = env.targets.wrist_roll;
                    }
                    held_roll += (env.targets.wrist_roll - roll).abs();
                }
                grasped |= held;
            }
            let ok = env.status == Status::Success;
            let at_end = if obj.is_empty() {
                "-".to_string()
            } else {
                env.object_whereabouts(&obj)
            };
            let e = table[vi].entry(cat.clone()).or_default();
            e[0] += 1;
            e[1] += ok as usize;
            e[2] += grasped as usize;
            line += &format!(
                "  {name}: {}{} ({cat}, {at_end}, roll {roll_at_grasp:+.2} at grasp, {held_roll:.2} held)",
                ok as u8,
                if grasped { "g" } else { " " }
            );
        }
        println!("{line}");
    }
    println!("{task}, {n} test episodes: successes / grasped / episodes, by the object's category");
    for ((name, _), t) in variants.iter().zip(&table) {
        let (mut ep, mut ok, mut g) = (0, 0, 0);
        let cats: Vec<String> = t
            .iter()
            .map(|(c, v)| {
                ep += v[0];
                ok += v[1];
                g += v[2];
                format!("{c} {}/{}/{}", v[1], v[2], v[0])
            })
            .collect();
        println!("  {name:<10} {ok}/{g}/{ep}   {}", cats.join(", "));
    }
    Ok(())
}
