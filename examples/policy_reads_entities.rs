//! Diagnostic: can the policy learn an action that depends only on where an entity is? The
//! observations of real demonstrations of TASK (the full entity lists and proprio of the
//! kitchen episodes, each cut where the task object leaves the view) get synthetic actions: every channel 0 except the end effector's
//! sideways step, which is `clamp(10 · y, −1, 1)` for y the task object's sideways offset from
//! the hand (base frame). Nothing but the object's entity token carries y (the proprio
//! vector holds the hand, not the object). A policy is trained on the first demonstrations
//! with the given preset's model and optimiser (STEPS steps), then, on held-out
//! demonstrations, the first-tick sideways step of its chunk is compared with the synthetic
//! target (correlation, RMS error against the target's own spread) and with the object
//! moved 2 cm sideways (gain 1: the policy follows the entity).
//! Environment switches: `STRIP=proprio` keeps only the end effector's position in the proprio
//! vector, `STRIP=entities` only the task object's entity (both: `STRIP=proprio,entities`);
//! `ON_TRAIN=1` scores the first 20 training demonstrations instead of the held-out ones;
//! `BANK=1` reads each observation with the keyframe bank training built for its tick (empty
//! otherwise); `VERBOSE=1` prints every scored observation; `FLOW_STEPS=10,1` scores the same
//! policy with each listed number of Euler steps (default 10; 1 step is the denoiser's clean
//! estimate from pure noise, E[chunk | observation] as the network has learnt it); `SEED`
//! seeds training (default 1).
//! `cargo run --release --example policy_reads_entities -- PRESET DEMOS_DIR TASK [STEPS] [TRAIN_N]`
mod common;

use checkvla_obs::{action, Observation, Trajectory};
use checkvla_policy::{CheckVlaPolicy, PolicyRuntimeConfig};
use rand::SeedableRng;

const CH: usize = 4;
const MOVE_M: f32 = 0.02;

/// Index of the task object's entity: the instruction's category nearest the hand.
fn target(obs: &Observation) -> Option<usize> {
    common::instruction_object_near(obs, obs.proprio.ee_in_base)
}

fn synthetic_step(obs: &Observation) -> Option<f32> {
    let i = target(obs)?;
    Some((10.0 * (obs.entities[i].p_in_base[1] - obs.proprio.ee_in_base[1])).clamp(-1.0, 1.0))
}

/// The demonstration with synthetic actions, cut where the object first leaves the view; None
/// when that leaves fewer than 60 ticks.
fn relabel(d: &Trajectory) -> Option<Trajectory> {
    let n = d
        .observations
        .iter()
        .position(|o| synthetic_step(o).is_none())
        .unwrap_or(d.observations.len());
    if n < 60 {
        return None;
    }
    let mut out = d.clone();
    out.observations.truncate(n);
    out.actions.truncate(n);
    out.success_tick = None;
    let strip = std::env::var("STRIP").unwrap_or_default();
    for o in out.observations.iter_mut() {
        if strip.contains("proprio") {
            let p = &mut o.proprio;
            *p = checkvla_obs::Proprio {
                arm_q: vec![0.0; p.arm_q.len()],
                ee_in_base: p.ee_in_base,
                ..Default::default()
            };
        }
        if strip.contains("entities") {
            let i = target(o).expect("in view");
            o.entities = vec![o.entities[i].clone()];
        }
    }
    for (t, o) in out.observations.iter().enumerate() {
        let mut a = [0.0f32; action::DIM];
        a[action::GRIPPER] = 1.0;
        a[CH] = synthetic_step(o).expect("in view");
        out.actions[t] = a.to_vec();
    }
    Some(out)
}

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    anyhow::ensure!(
        a.len() >= 4,
        "arguments: PRESET DEMOS_DIR TASK [STEPS] [TRAIN_N]"
    );
    let preset: checkvla::experiments::pipeline::Preset =
        checkvla::config::resolve(Some(std::path::Path::new(&a[1])), &[])?;
    let demos = checkvla::dataset::read_task(std::path::Path::new(&a[2]), &a[3])?;
    let steps: usize = a.get(4).map_or(Ok(3000), |s| s.parse())?;
    let train_n: usize = a.get(5).map_or(Ok(80), |s| s.parse())?;
    let relabelled: Vec<Trajectory> = demos.iter().filter_map(relabel).collect();
    anyhow::ensure!(
        relabelled.len() > train_n + 5,
        "{} usable demonstrations, need more than {train_n} + 5",
        relabelled.len()
    );
    let (train, held) = relabelled.split_at(train_n);
    let mut cfg = preset.policy.clone();
    cfg.steps = steps;
    let seed: u64 = std::env::var("SEED").map_or(Ok(1), |s| s.parse())?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let t0 = std::time::Instant::now();
    let (ckpt, history) = checkvla_policy::train_policy(train, &cfg, |_| {}, &mut rng)?;
    let losses = &history.loss;
    let tail = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    println!(
        "trained {steps} steps on {} demonstrations in {:.0} s: loss {:.3} (first 100) -> {:.3} (last 100)",
        train.len(),
        t0.elapsed().as_secs_f64(),
        tail(&losses[..100.min(losses.len())]),
        tail(&losses[losses.len().saturating_sub(100)..])
    );
    // with BANK set, each observation is read with the bank training built for its tick
    let with_bank = std::env::var("BANK").is_ok();
    let model = ckpt.model()?;
    let (store, mu, mcfg) = (
        ckpt.store.clone(),
        ckpt.feature_mean.clone(),
        ckpt.config.clone(),
    );
    let mem = checkvla_policy::train::bank_config(&cfg.memory, &mcfg);
    let mut facts = model.acts::<f32>(mem.budget * mcfg.pooled_tokens);
    let mut bank_of = |d: &Trajectory, t: usize| -> anyhow::Result<checkvla_policy::BankTokens> {
        if !with_bank {
            return Ok(checkvla_policy::BankTokens::empty());
        }
        let f =
            checkvla_policy::train::trajectory_features(&model, &store, &mut facts, d, t + 1, &mu)?;
        Ok(checkvla_policy::train::banks_at(&mcfg, &mem, d, &f, &[t as u64])?.remove(0))
    };
    let mut pol = CheckVlaPolicy::new(ckpt, PolicyRuntimeConfig::default())?;
    let first = |pol: &mut CheckVlaPolicy,
                 fs: usize,
                 o: &Observation,
                 bank: &checkvla_policy::BankTokens|
     -> anyhow::Result<f64> {
        let mut s = 0.0;
        for k in 0..4u64 {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(k);
            s += pol
                .sample(
                    o,
                    bank,
                    &checkvla_policy::ChunkRequest::unguided(fs),
                    0,
                    &mut rng,
                )?
                .actions[CH] as f64
                / 4.0;
        }
        Ok(s)
    };
    let flow_steps: Vec<usize> = std::env::var("FLOW_STEPS")
        .unwrap_or_else(|_| "10".into())
        .split(',')
        .map(|s| s.trim().parse())
        .collect::<Result<_, _>>()?;
    let on_train = std::env::var("ON_TRAIN").is_ok();
    // the scored ticks and their banks, built once for every flow-step count
    let mut scored = Vec::new();
    for d in if on_train { &train[..20] } else { held } {
        for t in (0..d.observations.len()).step_by(25) {
            scored.push((d, t, bank_of(d, t)?));
        }
    }
    for fs in flow_steps {
        let (mut xs, mut ys, mut gains) = (Vec::new(), Vec::new(), Vec::new());
        for &(d, t, ref bank) in &scored {
            let o = &d.observations[t];
            let want = synthetic_step(o).expect("relabelled") as f64;
            let got = first(&mut pol, fs, o, bank)?;
            let mut moved = o.clone();
            let i = target(o).expect("relabelled");
            moved.entities[i].p_in_base[1] += MOVE_M;
            let got_moved = first(&mut pol, fs, &moved, bank)?;
            if std::env::var("VERBOSE").is_ok() {
                println!(
                    "seed {} t {t}: want {want:+.3} got {got:+.3} moved {got_moved:+.3}",
                    d.episode_seed
                );
            }
            xs.push(want);
            ys.push(got);
            // the target moves by 10 · 2 cm = 0.2 unless clamped; a held object moves with the
            // hand, so nothing should follow it there
            if want.abs() < 0.75 && !o.entities[i].in_gripper {
                gains.push((got_moved - got) / (10.0 * MOVE_M as f64));
            }
        }
        let n = xs.len() as f64;
        let (mx, my) = (xs.iter().sum::<f64>() / n, ys.iter().sum::<f64>() / n);
        let cov: f64 = xs
            .iter()
            .zip(&ys)
            .map(|(x, y)| (x - mx) * (y - my))
            .sum::<f64>()
            / n;
        let sx = (xs.iter().map(|x| (x - mx).powi(2)).sum::<f64>() / n).sqrt();
        let sy = (ys.iter().map(|y| (y - my).powi(2)).sum::<f64>() / n).sqrt();
        let rmse = (xs
            .iter()
            .zip(&ys)
            .map(|(x, y)| (x - y).powi(2))
            .sum::<f64>()
            / n)
            .sqrt();
        gains.sort_by(f64::total_cmp);
        println!(
        "{fs} flow steps, {}: {} observations of {} demonstrations: correlation {:.2}, RMS error {:.3} against the target's spread {:.3}; median gain {:+.2} over {} unclamped ticks with the object not in the hand (1 = follows the entity)",
        if on_train { "training" } else { "held out" },
        xs.len(),
        if on_train { 20 } else { held.len() },
        cov / (sx * sy).max(1e-12),
        rmse,
        sx,
        gains.get(gains.len() / 2).copied().unwrap_or(f64::NAN),
        gains.len()
    );
    }
    Ok(())
}
