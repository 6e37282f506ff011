//! Diagnostic: how often the current subgoal's target is among the policy's entity tokens at
//! the ticks where an open-loop policy is called (every 50th), over clean expert episodes.
//! The target is the task object before the grasp, the destination region while it is held,
//! the handle / knob / button of an articulation step, a region of the station to drive to.
//! `[PANELS=0] cargo run --release --example visibility_stats -- [EPISODES_PER_TASK] [MAX_ENTITIES]`
use checkvla::kitchen::env::{EnvConfig, KitchenEnv, Status};
use checkvla::kitchen::expert::{Expert, ExpertConfig};
use checkvla::kitchen::tasks::Step;
use std::sync::Arc;

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    let n: u64 = a.get(1).map_or(Ok(6), |s| s.parse())?;
    let max_entities: usize = a.get(2).map_or(Ok(16), |s| s.parse())?;
    let (mut all_hit, mut all_n) = (0usize, 0usize);
    for task in checkvla::kitchen::tasks::registry() {
        let (mut hit, mut tot, mut seen_any, mut n_ent) = (0usize, 0usize, 0usize, 0usize);
        for ep in 0..n {
            let world = Arc::new(checkvla::kitchen::world::KitchenWorld::build(
                9000 + ep * 7 + task.name.len() as u64,
            )?);
            // PANELS=0: `[env] articulation_panel_probes = false`
            let cfg = EnvConfig {
                articulation_panel_probes: std::env::var("PANELS").map_or(true, |v| v != "0"),
                ..EnvConfig::default()
            };
            let Ok(mut env) = KitchenEnv::new(Arc::clone(&world), &task, ep, cfg) else {
                continue;
            };
            let mut ex = Expert::new(ExpertConfig::default());
            while env.status == Status::Running {
                if env.tick % 50 == 0 {
                    if let Some(i) = env.task_state.current() {
                        let obs = env.observe();
                        let sg = &env.task.subgoals[i];
                        let held = obs.entities.iter().any(|e| e.in_gripper);
                        let target: Option<[f64; 3]> = match sg.step {
                            Step::PickPlace { .. } if !held => env
                                .task
                                .object
                                .as_deref()
                                .and_then(|o| world.object(o))
                                .map(|o| env.data.xpos(o.body)),
                            Step::PickPlace { .. } => sg
                                .region
                                .as_deref()
                                .and_then(|r| world.region(r))
                                .map(|r| region_centre(&env, r)),
                            Step::Navigate { .. } => world
                                .spec
                                .stations
                                .iter()
                                .find(|s| s.name == sg.station)
                                .and_then(|s| s.regions.first())
                                .and_then(|r| world.region(&r.name))
                                .map(|r| region_centre(&env, r)),
                            _ => sg
                                .articulation
                                .as_deref()
                                .and_then(|x| world.articulation(x))
                                .map(|x| env.data.site_xpos(x.handle_site)),
                        };
                        if let Some(p) = target {
                            let pb = env.base_pose().apply_inverse(p);
                            let mut idx: Vec<usize> = (0..obs.entities.len()).collect();
                            let d2 = |i: usize| {
                                let q = obs.entities[i].p_in_base;
                                q[0] * q[0] + q[1] * q[1] + q[2] * q[2]
                            };
                            idx.sort_by(|&x, &y| d2(x).total_cmp(&d2(y)));
                            let near = |i: usize| {
                                let q = obs.entities[i].p_in_base;
                                (0..3).all(|k| (q[k] as f64 - pb[k]).abs() < 0.03)
                            };
                            let any = idx.iter().any(|&i| near(i));
                            idx.truncate(max_entities);
                            tot += 1;
                            n_ent += obs.entities.len();
                            seen_any += any as usize;
                            hit += idx.iter().any(|&i| near(i)) as usize;
                        }
                    }
                }
                let act = ex.act(&env);
                env.step(&act)?;
            }
        }
        println!(
            "{:<34} calls {:>4}  target kept {:>5.1}%  visible {:>5.1}%  entities/obs {:>5.1}",
            task.name,
            tot,
            100.0 * hit as f64 / tot.max(1) as f64,
            100.0 * seen_any as f64 / tot.max(1) as f64,
            n_ent as f64 / tot.max(1) as f64
        );
        all_hit += hit;
        all_n += tot;
    }
    println!(
        "all: target kept at {:.1}% of calls",
        100.0 * all_hit as f64 / all_n.max(1) as f64
    );
    Ok(())
}

fn region_centre(env: &KitchenEnv, r: &checkvla::kitchen::world::RegionIds) -> [f64; 3] {
    let bp = env.data.xpos(r.body);
    let m = env.data.xmat(r.body);
    let c = r.center_in_body;
    [
        bp[0] + m[0] * c[0] + m[1] * c[1] + m[2] * c[2],
        bp[1] + m[3] * c[0] + m[4] * c[1] + m[5] * c[2],
        bp[2] + m[6] * c[0] + m[7] * c[1] + m[8] * c[2],
    ]
}
