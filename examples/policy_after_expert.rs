//! Diagnostic: where an open-loop episode goes wrong, and whether the policy can finish a task
//! from a state the expert reached. For each test episode of TASK the policy runs open loop
//! (empty keyframe bank, the default consensus draws), optionally after the scripted expert
//! has driven the episode's first EXPERT_TICKS ticks (the policy's first call then comes at
//! that tick); on a copy of the same episode the expert runs alone. Both report success,
//! whether the task object was ever held, the closest approach of the hand to the target (the
//! task object, or else the handle of the first subgoal's articulation) with the hand's
//! offset from it (base frame) and where the base stood then, the hand's offset at the first
//! tick the gripper was commanded closed, whether the task object was visible at tick 0, and
//! the first subgoal's articulation state at the end. EXPERT_TICKS may also be `subgoal:K`: the
//! expert drives until the task's K-th subgoal (from 0) is the current one, so a composite's
//! later stage starts from the state the expert left.
//! `cargo run --release --example policy_after_expert -- ASSETS_DIR TASK EPISODES [EXPERT_TICKS]`
mod common;

use checkvla::experiments::run::WorldCache;
use checkvla::kitchen::env::{KitchenEnv, Status};
use checkvla::kitchen::expert::{Expert, ExpertConfig};
use checkvla::kitchen::tasks::WorldView;
use rand::SeedableRng;

#[derive(Default, Debug)]
struct Trace {
    min_d: f64,
    min_tick: u64,
    min_off: [f64; 3],
    close_tick: Option<u64>,
    close_off: [f64; 3],
    base_at_min: [f64; 3],
    grasped: bool,
    success: bool,
    /// the task object was visible at tick 0 (None: the task has no object)
    visible0: Option<bool>,
    /// the first subgoal's articulation state at the end (NaN without one)
    art_end: f64,
}

/// The hand's offset from the target (base frame): the task object, or else the handle of
/// the first subgoal's articulation.
fn off(env: &KitchenEnv, obj: &str) -> [f64; 3] {
    let target = match env.task.subgoals[0].articulation.as_deref() {
        Some(a) if obj.is_empty() => env
            .world
            .articulation(a)
            .map(|ids| env.data.site_xpos(ids.handle_site))
            .unwrap_or([f64::NAN; 3]),
        _ => env.object_pos(obj),
    };
    let o = env.to_base(target);
    let e = env.ee_in_base();
    [e[0] - o[0], e[1] - o[1], e[2] - o[2]]
}

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    anyhow::ensure!(
        a.len() >= 4,
        "arguments: ASSETS_DIR TASK EPISODES [EXPERT_TICKS]"
    );
    let task = &a[2];
    let n: usize = a[3].parse()?;
    // the expert drives until this tick, or until this subgoal is the current one
    let (expert_ticks, expert_subgoal): (u64, Option<usize>) = match a.get(4) {
        None => (0, None),
        Some(v) => match v.strip_prefix("subgoal:") {
            Some(k) => (0, Some(k.parse()?)),
            None => (v.parse()?, None),
        },
    };
    let mut pol = common::consensus_policy(&a[1])?;
    let (h, m) = (pol.config().horizon, pol.config().action_dim);
    let def = checkvla::kitchen::tasks::task(task)?;
    let specs = common::test_episodes(task, n)?;
    let cache = WorldCache::default();
    let (mut ok, mut held) = ([0usize; 2], [0usize; 2]);
    let env_cfg = checkvla::settings::Settings::default().env;
    for s in &specs {
        let world = cache.get(s.kitchen_seed)?;
        let mut out = Vec::new();
        for use_policy in [true, false] {
            let mut env = KitchenEnv::new(world.clone(), &def, s.episode_seed, env_cfg.clone())?;
            let obj = env.task.object.clone().unwrap_or_default();
            let mut expert = Expert::new(ExpertConfig::default());
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(s.episode_seed);
            let mut chunk = Vec::new();
            let visible0 = env
                .task
                .object_category
                .clone()
                .map(|cat| env.observe().entities.iter().any(|e| e.category == cat));
            let mut tr = Trace {
                min_d: f64::INFINITY,
                ..Default::default()
            };
            let mut took_over: Option<u64> = None;
            while env.status == Status::Running {
                let ex = expert.act(&env).to_vec();
                if took_over.is_none()
                    && env.tick >= expert_ticks
                    && expert_subgoal
                        .is_none_or(|k| env.task_state.current().is_none_or(|c| c >= k))
                {
                    took_over = Some(env.tick);
                }
                let act: Vec<f32> = if let Some(t0) = took_over.filter(|_| use_policy) {
                    let j = (env.tick - t0) as usize % h;
                    if j == 0 {
                        chunk = common::open_loop_chunk(&mut pol, &env.observe(), &mut rng)?;
                    }
                    chunk[j * m..(j + 1) * m].to_vec()
                } else {
                    ex
                };
                let o = off(&env, &obj);
                let d = (o[0] * o[0] + o[1] * o[1] + o[2] * o[2]).sqrt();
                if d < tr.min_d {
                    tr.min_d = d;
                    tr.min_tick = env.tick;
                    tr.min_off = o;
                    let b = env.base_pose();
                    tr.base_at_min = [b.x_m, b.y_m, b.yaw_rad];
                }
                if act[checkvla_obs::action::GRIPPER] < 0.0 && tr.close_tick.is_none() {
                    tr.close_tick = Some(env.tick);
                    tr.close_off = o;
                }
                env.step(&act)?;
                tr.grasped |= env.grasped(&obj);
            }
            tr.success = env.status == Status::Success;
            tr.visible0 = visible0;
            tr.art_end = env.task.subgoals[0]
                .articulation
                .as_deref()
                .map_or(f64::NAN, |a| env.articulation(a));
            out.push(tr);
        }
        let f = |v: [f64; 3]| format!("({:+.3},{:+.3},{:+.3})", v[0], v[1], v[2]);
        for (i, (who, tr)) in ["policy", "expert"].iter().zip(&out).enumerate() {
            ok[i] += tr.success as usize;
            held[i] += tr.grasped as usize;
            println!(
                "k{:3} e{:2} {who}: vis0 {} ok {} art {:.2} grasp {} min_d {:.3} @{:3} off {} base {} close {:?} off {}",
                s.kitchen_seed,
                s.episode_seed,
                tr.visible0.map_or("-", |v| if v { "1" } else { "0" }),
                tr.success as u8,
                tr.art_end,
                tr.grasped as u8,
                tr.min_d,
                tr.min_tick,
                f(tr.min_off),
                f(tr.base_at_min),
                tr.close_tick,
                f(tr.close_off)
            );
        }
    }
    println!(
        "{task}, {n} test episodes, the expert driving {}: policy {} successes ({} held the object), expert alone {} ({})",
        expert_subgoal.map_or(format!("the first {expert_ticks} ticks"), |k| format!("until subgoal {k}")),
        ok[0], held[0], ok[1], held[1]
    );
    Ok(())
}
