//! Diagnostic: how fast does the training recipe learn a command that depends on the
//! observation when most of a demonstration's chunks share one label? Each synthetic
//! demonstration has an "apple" entity at a random place (sideways ±0.5 m) and a "cup"
//! distractor; the hand (the proprio vector's end-effector position) moves sideways to the
//! apple over the first APPROACH ticks, and the label is the sideways step
//! clamp(10 · (apple y − hand y), −1, 1): ±1 until the hand is within 10 cm, then 0 for the rest of
//! the demonstration. Set APPROACH very large for a label that is constant per demonstration.
//! The policy is scored on its own training demonstrations (RMS of the first-tick step against
//! the label's spread, ticks 0-60): this measures fitting, not generalisation.
//!
//! `cargo run --release -p checkvla-policy --example approach_toy -- [STEPS] [FLAGS...]`
//! with flags `len=300 approach=40 demos=48 beta xloss samplepred lr=3e-3 flows=4 clean=0.3`
//! (defaults: 3000 steps, 300 ticks, approach 40, 48 demonstrations; the model and optimiser
//! are `PolicyTrainConfig::default()` with the full preset's `text_dim = 256` and
//! `boundary_sample_prob = 0.5`).

use checkvla_obs::{Entity, Observation, Proprio, Trajectory};
use checkvla_policy::config::TimeSampling;
use checkvla_policy::policy::ChunkRequest;
use checkvla_policy::{
    train_policy, BankTokens, CheckVlaPolicy, LossWeighting, PolicyRuntimeConfig,
    PolicyTrainConfig, Prediction,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const M: usize = checkvla_obs::action::DIM;
const CH: usize = 4;

fn entity(category: &str, p: [f32; 3]) -> Entity {
    Entity::head_object(category, p, [0.04, 0.04, 0.05])
}

fn demo(seed: u64, len: usize, approach: f32) -> Trajectory {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let p: [f32; 3] = [
        rng.gen_range(0.3..1.0),
        rng.gen_range(-0.5..0.5),
        rng.gen_range(0.6..1.0),
    ];
    let cup = [rng.gen_range(0.3..1.0), rng.gen_range(-0.5..0.5), 0.9];
    let mut observations = Vec::with_capacity(len);
    let mut actions = Vec::with_capacity(len);
    for t in 0..len {
        let hand_y = p[1] * (t as f32 / approach).min(1.0);
        let mut a = vec![0.0f32; M];
        a[CH] = (10.0 * (p[1] - hand_y)).clamp(-1.0, 1.0);
        observations.push(Observation {
            tick: t as u64,
            proprio: Proprio {
                arm_q: vec![0.0; 7],
                ee_in_base: [0.3, hand_y, 0.8],
                ..Default::default()
            },
            entities: vec![entity("apple", p), entity("cup", cup)],
            instruction: "pick the apple".into(),
            subtask: "pick up the apple".into(),
            head_depth: None,
            wrist_depth: None,
            range_scan: None,
        });
        actions.push(a);
    }
    Trajectory::successful("approach-toy", seed, seed, observations, actions)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut cfg = PolicyTrainConfig::default();
    cfg.model.text_dim = 256;
    cfg.boundary_sample_prob = 0.5;
    cfg.steps = 3000;
    let (mut len, mut approach, mut n_demos) = (300usize, 40.0f32, 48u64);
    for a in &args {
        let (k, v) = a.split_once('=').unwrap_or((a.as_str(), ""));
        match k {
            _ if k.parse::<usize>().is_ok() => cfg.steps = k.parse()?,
            "len" => len = v.parse()?,
            "approach" => approach = v.parse()?,
            "demos" => n_demos = v.parse()?,
            "beta" => cfg.time_sampling = TimeSampling::Beta,
            "xloss" => cfg.loss_weighting = LossWeighting::Sample,
            "samplepred" => cfg.model.prediction = Prediction::Sample,
            "lr" => cfg.optimizer.lr = v.parse()?,
            "flows" => cfg.flow_samples = v.parse()?,
            "clean" => cfg.clean_prefix_prob = v.parse()?,
            _ => return Err(format!("unknown flag {a:?}; see the example's header").into()),
        }
    }
    let demos: Vec<Trajectory> = (0..n_demos).map(|s| demo(300 + s, len, approach)).collect();
    let t0 = std::time::Instant::now();
    let (ckpt, hist) = train_policy(&demos, &cfg, |_| {}, &mut ChaCha8Rng::seed_from_u64(5))?;
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let mut policy = CheckVlaPolicy::new(ckpt, PolicyRuntimeConfig::default())?;
    let bank = BankTokens::empty();
    let (mut err, mut spread, mut n) = (0.0, 0.0, 0.0);
    for d in &demos[..16.min(demos.len())] {
        for t in [0usize, 5, 10, 20, 30, 35, 40, 60] {
            if t >= len {
                continue;
            }
            let o = &d.observations[t];
            let mut rng = ChaCha8Rng::seed_from_u64(o.tick);
            let a = policy
                .sample(o, &bank, &ChunkRequest::unguided(10), 0, &mut rng)?
                .actions;
            let want = d.actions[t][CH] as f64;
            err += (a[CH] as f64 - want).powi(2);
            spread += want.powi(2);
            n += 1.0;
        }
    }
    println!(
        "{} steps in {:.0} s: flow loss {:.3} (first 20) -> {:.3} (last 20); first-tick RMS error on training demonstrations {:.3} against the label's spread {:.3}",
        cfg.steps,
        t0.elapsed().as_secs_f64(),
        mean(&hist.loss[..20.min(hist.len())]),
        mean(&hist.loss[hist.len().saturating_sub(20)..]),
        (err / n).sqrt(),
        (spread / n).sqrt()
    );
    Ok(())
}
