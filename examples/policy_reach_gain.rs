//! Diagnostic: does the policy's reach follow the object? For each demonstration of TASK
//! (pick-and-place, or a fixture task: then the target is the fixture part, a handle or a
//! knob, nearest the hand when it first closes), the observation REACH_LEAD ticks before the expert first commands the
//! hand closed (the tick the reach is planned from) goes to the policy as recorded and with the
//! task object's entity moved by 5 cm forward, sideways and up (base frame). The hand's
//! commanded displacement from that tick to the close tick (end-effector and torso channels
//! integrated, averaged over 8 shared noise draws) is compared with the expert's, and its shift
//! under each move is divided by the 5 cm: a gain of 1 is a reach that goes where the object
//! is, 0 one that ignores it. The same with every entity moved alike (the scene as a base
//! standing 5 cm off would see it) says whether the reach reads the scene at all.
//! REACH_LEAD is a number of ticks or `stance` (the default): from the first tick after which
//! the base stays still until the close, i.e. the reach as planned from where the base stopped
//! (with jittered stances the only tick where the reach can be known from the observation).
//! `cargo run --release --example policy_reach_gain -- ASSETS_DIR DEMOS_DIR TASK [N] [REACH_LEAD]`
mod common;

use checkvla::experiments::assets::AssetPaths;
use checkvla_obs::{action, Observation};
use checkvla_policy::{CheckVlaPolicy, PolicyRuntimeConfig};
use rand::SeedableRng;

const DRAWS: u64 = 8;
const MOVE_M: f32 = 0.05;

/// Commanded hand displacement (base frame, m) over the first `ticks` actions of a chunk.
fn hand_travel(actions: &[f32], m: usize, ticks: usize) -> [f64; 3] {
    let mut s = [0.0f64; 3];
    for h in 0..ticks {
        let a = &actions[h * m..(h + 1) * m];
        for (k, v) in s.iter_mut().enumerate() {
            *v += (a[3 + k] * action::EE_STEP_M) as f64;
        }
        s[2] += (a[9] * action::TORSO_STEP_M) as f64;
    }
    s
}

fn policy_travel(
    pol: &mut CheckVlaPolicy,
    obs: &Observation,
    ticks: usize,
) -> anyhow::Result<[f64; 3]> {
    let m = pol.config().action_dim;
    let mut s = [0.0f64; 3];
    for k in 0..DRAWS {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(k);
        let c = common::open_loop_chunk(pol, obs, &mut rng)?;
        let t = hand_travel(&c, m, ticks);
        for i in 0..3 {
            s[i] += t[i] / DRAWS as f64;
        }
    }
    Ok(s)
}

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    anyhow::ensure!(
        a.len() >= 4,
        "arguments: ASSETS_DIR DEMOS_DIR TASK [N] [REACH_LEAD]"
    );
    let (ckpt, _) = checkvla::experiments::assets::load_policy(&AssetPaths::new(a[1].as_ref()))?;
    let demos = checkvla::dataset::read_task(std::path::Path::new(&a[2]), &a[3])?;
    let n: usize = a.get(4).map_or(Ok(12), |s| s.parse())?;
    // a number of ticks, or "stance": from the first tick after which the base stays still
    // until the close (the reach planned from where the base actually stopped)
    let lead_arg = a.get(5).map_or("stance", String::as_str);
    let lead: usize = if lead_arg == "stance" {
        0
    } else {
        lead_arg.parse()?
    };
    let mut pol = CheckVlaPolicy::new(ckpt, PolicyRuntimeConfig::default())?;
    let horizon = pol.config().horizon;
    anyhow::ensure!(
        lead_arg == "stance" || (lead >= 1 && lead < horizon),
        "REACH_LEAD must be `stance` or in 1..{horizon}"
    );
    let cm = |v: [f64; 3]| {
        format!(
            "({:+5.1},{:+5.1},{:+5.1})",
            100.0 * v[0],
            100.0 * v[1],
            100.0 * v[2]
        )
    };
    let mut gains: [Vec<f64>; 3] = Default::default();
    let mut gains_all: [Vec<f64>; 3] = Default::default();
    let mut errs = Vec::new();
    let mut used = 0;
    for d in demos.iter().filter(|d| d.off_label_ticks.is_empty()) {
        if used == n {
            break;
        }
        let Some(close) = d.actions.iter().position(|x| x[action::GRIPPER] < 0.0) else {
            continue;
        };
        let lead = if lead_arg == "stance" {
            let moving = |t: usize| {
                let v = d.observations[t].proprio.base_vel;
                v[0].hypot(v[1]) > 0.02 || v[2].abs() > 0.05
            };
            let still_from = (0..close).rev().find(|&t| moving(t)).map_or(0, |t| t + 1);
            close - still_from
        } else {
            lead
        };
        if lead == 0 || close < lead || lead >= horizon {
            continue;
        }
        let t0 = close - lead;
        let obs = &d.observations[t0];
        // the task object: the entity of the instruction's category nearest the hand at close;
        // for a task without one (a door, a knob), the fixture part nearest the hand then
        let hand = d.observations[close].proprio.ee_in_base;
        let object = common::instruction_object_near(obs, hand)
            .filter(|&i| obs.entities[i].kind == checkvla_obs::EntityKind::Object);
        let Some(target) = object.or_else(|| {
            let d2 = |e: &checkvla_obs::Entity| -> f32 {
                (0..3).map(|k| (e.p_in_base[k] - hand[k]).powi(2)).sum()
            };
            obs.entities
                .iter()
                .enumerate()
                .filter(|(_, e)| e.kind == checkvla_obs::EntityKind::FixturePart)
                .min_by(|(_, a), (_, b)| d2(a).total_cmp(&d2(b)))
                .map(|(i, _)| i)
        }) else {
            continue;
        };
        used += 1;
        let expert = hand_travel(
            &d.actions[t0..]
                .iter()
                .flatten()
                .copied()
                .collect::<Vec<_>>(),
            action::DIM,
            lead,
        );
        let p = policy_travel(&mut pol, obs, lead)?;
        errs.push(
            (0..3)
                .map(|i| (p[i] - expert[i]).powi(2))
                .sum::<f64>()
                .sqrt(),
        );
        let mut row = format!(
            "kitchen {:4} t0 {:3} lead {:2} target {} ({:?}): expert {} policy {} |",
            d.kitchen_seed,
            t0,
            lead,
            obs.entities[target].category,
            obs.entities[target].seen,
            cm(expert),
            cm(p)
        );
        for (axis, g) in gains.iter_mut().enumerate() {
            let mut moved = obs.clone();
            moved.entities[target].p_in_base[axis] += MOVE_M;
            let q = policy_travel(&mut pol, &moved, lead)?;
            let gain = (q[axis] - p[axis]) / MOVE_M as f64;
            g.push(gain);
            // every entity moved alike (what a base standing 5 cm off looks like)
            let mut all = obs.clone();
            for e in &mut all.entities {
                e.p_in_base[axis] += MOVE_M;
            }
            let q = policy_travel(&mut pol, &all, lead)?;
            let gain_all = (q[axis] - p[axis]) / MOVE_M as f64;
            gains_all[axis].push(gain_all);
            row.push_str(&format!(
                " gain {} {:+.2} (all {:+.2})",
                ["x", "y", "z"][axis],
                gain,
                gain_all
            ));
        }
        println!("{row}");
    }
    anyhow::ensure!(
        used > 0,
        "no demonstration of {} closes the hand after tick {lead}",
        a[3]
    );
    let med = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    println!(
        "{} demonstrations, reach planned {lead_arg} ticks before the close: |policy − expert| median {:.1} cm; median gain x {:+.2} y {:+.2} z {:+.2} (1 = follows the object); every entity moved: x {:+.2} y {:+.2} z {:+.2}",
        used,
        100.0 * med(&mut errs),
        med(&mut gains[0]),
        med(&mut gains[1]),
        med(&mut gains[2]),
        med(&mut gains_all[0]),
        med(&mut gains_all[1]),
        med(&mut gains_all[2])
    );
    Ok(())
}
