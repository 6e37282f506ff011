//! Diagnostic: a policy open loop from the exact start states of expert demonstrations (the
//! training episodes' own kitchens and episode seeds, or fresh expert episodes on test-split
//! kitchens), several sampler seeds each. Separates "cannot reproduce what it was trained on"
//! from "does not generalise to new kitchens", and says where a failure starts:
//! - per sampler seed: success and end tick;
//! - where the hand is, relative to the nearest visible object and in the base frame, the tick
//!   the gripper is first commanded closed (expert and policy);
//! - the base at tick 49 (end of the first chunk) minus where the expert's episode ended, and
//!   minus where the expert's base was at tick 49 (in the expert's heading frame);
//! - the first chunk's vertical hand travel over 25 ticks (ee dz + torso), minus the
//!   expert's, and how it moves when every observed entity is raised or lowered by 10 cm
//!   (a policy that reads the scene moves it by the same 10 cm).
//!
//! `cargo run --release --example policy_on_demos -- ASSETS DEMOS|test TASK [N] [SEEDS] [K]`
//! (K: `consensus_samples`, default 1).
mod common;

use std::sync::Arc;

use checkvla::experiments::assets::AssetPaths;
use checkvla::kitchen::env::{EnvConfig, KitchenEnv, Status};
use checkvla::kitchen::world::KitchenWorld;
use checkvla_obs::{action, EntityKind, Observation, Trajectory};
use checkvla_policy::{BankTokens, CheckVlaPolicy, ChunkRequest, PolicyRuntimeConfig};
use rand::SeedableRng;

const VERTICAL_TICKS: usize = 25;
/// A gripper command below this counts as a close. The expert's first action is all zeros
/// (the gripper's half-open target) and a policy reproduces it to within noise, so the sign
/// alone would read a tick-0 row of −0.01 as a close.
const CLOSE_BELOW: f32 = -0.5;

fn vertical_travel(chunk: &[f32], m: usize, ticks: usize) -> f32 {
    chunk
        .chunks_exact(m)
        .take(ticks)
        .map(|r| r[5] * action::EE_STEP_M + r[9] * action::TORSO_STEP_M)
        .sum()
}

/// Tick, nearest visible object minus end effector (base frame, cm), and the end effector
/// (base frame, m).
fn grasp_offset(env: &KitchenEnv) -> String {
    let o = env.observe();
    let ee = o.proprio.ee_in_base;
    let near = o
        .entities
        .iter()
        .filter(|e| e.kind == EntityKind::Object)
        .map(|e| [0, 1, 2].map(|k| e.p_in_base[k] - ee[k]))
        .min_by(|a, b| {
            let n = |v: &[f32; 3]| v.iter().map(|x| x * x).sum::<f32>();
            n(a).total_cmp(&n(b))
        });
    match near {
        Some(v) => format!(
            "t{} ({:+.0},{:+.0},{:+.0}) cm, hand at ({:.2},{:+.2},{:.2}) m",
            env.tick,
            v[0] * 100.0,
            v[1] * 100.0,
            v[2] * 100.0,
            ee[0],
            ee[1],
            ee[2]
        ),
        None => format!("t{} no object seen", env.tick),
    }
}

fn sample(pol: &mut CheckVlaPolicy, obs: &Observation, seed: u64) -> anyhow::Result<Vec<f32>> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    Ok(pol
        .sample(
            obs,
            &BankTokens::empty(),
            &ChunkRequest::unguided(10),
            0,
            &mut rng,
        )?
        .actions)
}

fn demos(
    task: &checkvla::kitchen::tasks::TaskDef,
    source: &str,
) -> anyhow::Result<Vec<Trajectory>> {
    if source != "test" {
        let all = checkvla::dataset::read_task(std::path::Path::new(source), task.name)?;
        return Ok(all
            .into_iter()
            .filter(|d| d.off_label_ticks.is_empty())
            .collect());
    }
    let kitchens =
        checkvla::experiments::run::host_kitchens(task, checkvla::kitchen::layout::Split::Test, 40);
    let mut out = Vec::new();
    for (i, k) in kitchens.into_iter().enumerate() {
        let (t, _) = checkvla::experiments::collect::demonstrate(
            Arc::new(KitchenWorld::build(k)?),
            task,
            7_000_000 + i as u64,
            &checkvla::experiments::collect::CollectConfig::default(),
            &EnvConfig::default(),
        )?;
        out.extend(t);
    }
    Ok(out)
}

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    anyhow::ensure!(
        a.len() >= 4,
        "arguments: ASSETS DEMOS|test TASK [N] [SEEDS] [K]"
    );
    let (ckpt, _) = checkvla::experiments::assets::load_policy(&AssetPaths::new(a[1].as_ref()))?;
    let task = checkvla::kitchen::tasks::task(&a[3])?;
    let arg = |i: usize, d: usize| a.get(i).map_or(Ok(d), |s| s.parse::<usize>());
    let (n, seeds, k) = (arg(4, 10)?, arg(5, 3)? as u64, arg(6, 1)?);
    let runtime = PolicyRuntimeConfig {
        detector_samples: 0,
        consensus_samples: k,
        ..Default::default()
    };
    let mut pol = CheckVlaPolicy::new(ckpt, runtime)?;
    let (h, m) = (pol.config().horizon, pol.config().action_dim);
    let (mut replay_ok, mut pol_ok, mut pol_n, mut shown) = (0usize, 0usize, 0usize, 0usize);
    for d in demos(&task, &a[2])?.iter().take(n) {
        shown += 1;
        let world = Arc::new(KitchenWorld::build(d.kitchen_seed)?);
        let new_env = || {
            KitchenEnv::new(
                Arc::clone(&world),
                &task,
                d.episode_seed,
                EnvConfig::default(),
            )
        };
        // the recorded actions, replayed
        let mut env = new_env()?;
        let mut expert_close = String::from("never");
        let mut expert49 = None;
        for act in &d.actions {
            if env.status != Status::Running {
                break;
            }
            if env.tick == 49 {
                expert49 = Some(env.base_pose());
            }
            if expert_close == "never" && act[action::GRIPPER] < CLOSE_BELOW {
                expert_close = grasp_offset(&env);
            }
            env.step(act)?;
        }
        let replay = env.status == Status::Success;
        replay_ok += replay as usize;
        let goal = env.base_pose();
        let obs0 = new_env()?.observe();
        let expert_dz = vertical_travel(&d.actions.concat(), m, VERTICAL_TICKS);
        let (mut outcomes, mut closes, mut bases, mut dzs) = (vec![], vec![], vec![], vec![]);
        let mut bases49 = Vec::new();
        for s in 0..seeds {
            let mut env = new_env()?;
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(s);
            let mut chunk = Vec::new();
            let mut close = String::from("never");
            while env.status == Status::Running {
                let j = (env.tick as usize) % h;
                if j == 0 {
                    chunk = common::open_loop_chunk(&mut pol, &env.observe(), &mut rng)?;
                    if env.tick == 0 {
                        dzs.push(format!(
                            "{:+.3}",
                            vertical_travel(&chunk, m, VERTICAL_TICKS) - expert_dz
                        ));
                    }
                }
                if env.tick == 49 {
                    let b = env.base_pose();
                    let dyaw = (b.yaw_rad - goal.yaw_rad + std::f64::consts::PI)
                        .rem_euclid(2.0 * std::f64::consts::PI)
                        - std::f64::consts::PI;
                    bases.push(format!(
                        "({:+.0},{:+.0}) cm {dyaw:+.2} rad",
                        (b.x_m - goal.x_m) * 100.0,
                        (b.y_m - goal.y_m) * 100.0
                    ));
                    if let Some(e) = expert49 {
                        // in the expert's base frame at that tick: along its heading, to its left
                        let (dx, dy) = (b.x_m - e.x_m, b.y_m - e.y_m);
                        let (s, c) = e.yaw_rad.sin_cos();
                        bases49.push(format!(
                            "({:+.0} along, {:+.0} left) cm",
                            (c * dx + s * dy) * 100.0,
                            (-s * dx + c * dy) * 100.0
                        ));
                    }
                }
                let act = &chunk[j * m..(j + 1) * m];
                if close == "never" && act[action::GRIPPER] < CLOSE_BELOW {
                    close = grasp_offset(&env);
                }
                env.step(act)?;
            }
            let ok = env.status == Status::Success;
            pol_ok += ok as usize;
            pol_n += 1;
            outcomes.push(if ok {
                format!("ok@{}", env.tick)
            } else {
                "fail".into()
            });
            closes.push(close);
        }
        println!(
            "kitchen {:>4} episode {:>8} expert {} ticks, replay {}; policy [{}]",
            d.kitchen_seed,
            d.episode_seed,
            d.actions.len(),
            if replay { "ok" } else { "FAIL" },
            outcomes.join(" ")
        );
        println!(
            "  first close, object − hand: expert {expert_close} | policy {}",
            closes.join(" | ")
        );
        println!(
            "  base at tick 49 − expert's final base: {}",
            bases.join(" | ")
        );
        println!(
            "  base at tick 49 − expert's base at tick 49: {}",
            bases49.join(" | ")
        );
        println!(
            "  vertical travel over {VERTICAL_TICKS} ticks − expert's: {} m",
            dzs.join(" ")
        );
        let mut shifted = Vec::new();
        let base = vertical_travel(&sample(&mut pol, &obs0, 0)?, m, VERTICAL_TICKS);
        for shift in [-0.1f32, 0.1] {
            let mut o = obs0.clone();
            o.entities.iter_mut().for_each(|e| e.p_in_base[2] += shift);
            let moved = vertical_travel(&sample(&mut pol, &o, 0)?, m, VERTICAL_TICKS);
            shifted.push(format!("{shift:+.1} m → {:+.3} m", moved - base));
        }
        println!("  entities raised: {}", shifted.join(", "));
    }
    println!("recorded-action replay {replay_ok}/{shown}; policy {pol_ok}/{pol_n} (K = {k})");
    Ok(())
}
