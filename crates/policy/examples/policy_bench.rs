//! Benchmark: chunk inference (10 flow steps, batch 1, one thread) p50/p95 with a full bank and
//! training throughput (samples/s). Run: `cargo run --release -p checkvla-policy --example
//! policy_bench [-- D_MODEL D_FF [K]]` (the crate's default sizes without arguments; K consensus
//! draws per chunk, default 1, in two batches on two threads when K > 1; the shipped policy's
//! sizes are in assets/checkpoints/policy.json). `CONFIG_FROM=assets/checkpoints/policy.json`
//! takes the whole model configuration from a checkpoint's sidecar instead (every key, the
//! near-field features and the prediction target included; fresh weights, since the timing does
//! not depend on their values, and the synthetic observation's proprio width).

use std::time::Instant;

use checkvla_obs::{Entity, EntityKind, Observation, Proprio, Seen, Trajectory};
use checkvla_policy::policy::ChunkRequest;
use checkvla_policy::{
    train_policy, BankTokens, CheckVlaPolicy, PolicyCheckpoint, PolicyConfig, PolicyRuntimeConfig,
    PolicyTrainConfig,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn observation(tick: u64, n_entities: usize, rng: &mut ChaCha8Rng) -> Observation {
    Observation {
        tick,
        proprio: Proprio {
            arm_q: vec![0.1, -0.2, 0.3, 0.0],
            ..Default::default()
        },
        entities: (0..n_entities)
            .map(|i| Entity {
                kind: if i % 3 == 0 {
                    EntityKind::FixturePart
                } else {
                    EntityKind::Object
                },
                category: ["apple", "cup", "drawer handle", "bowl"][i % 4].to_string(),
                seen: Seen::Head,
                p_in_base: [rng.gen_range(0.3..1.5), rng.gen_range(-0.8..0.8), 0.9],
                yaw_in_base: 0.2,
                half_size: [0.04, 0.04, 0.05],
                state: 0.0,
                in_gripper: false,
            })
            .collect(),
        instruction: "pick the apple from the counter and place it in the sink".to_string(),
        subtask: "pick the apple".to_string(),
        head_depth: None,
        wrist_depth: None,
        range_scan: None,
    }
}

fn percentile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn main() {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let obs = observation(0, 12, &mut rng);
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse().expect("arguments: D_MODEL D_FF [K]"))
        .collect();
    let cfg = match std::env::var_os("CONFIG_FROM") {
        Some(path) => {
            let text = std::fs::read_to_string(&path).expect("CONFIG_FROM: a readable sidecar");
            let v: serde_json::Value = serde_json::from_str(&text).expect("sidecar JSON");
            let c: PolicyConfig =
                serde_json::from_value(v["config"].clone()).expect("the sidecar's `config`");
            println!("model configuration from {}", path.to_string_lossy());
            PolicyConfig {
                proprio_dim: obs.proprio.to_vec().len(),
                ..c
            }
        }
        None => {
            let base = PolicyConfig::default();
            PolicyConfig {
                proprio_dim: obs.proprio.to_vec().len(),
                d_model: args.first().copied().unwrap_or(base.d_model),
                d_ff: args.get(1).copied().unwrap_or(base.d_ff),
                text_dim: 256,
                ..base
            }
        }
    };
    println!("d_model {} d_ff {}", cfg.d_model, cfg.d_ff);
    // a normaliser of the configuration's form (its running sums and anchors), fitted on
    // synthetic action rows: the timing does not depend on its statistics
    let rows: Vec<Vec<f32>> = (0..4 * cfg.horizon)
        .map(|t| {
            (0..cfg.action_dim)
                .map(|c| ((t * 7 + c * 13) % 17) as f32 / 8.5 - 1.0)
                .collect()
        })
        .collect();
    let normalizer =
        checkvla_policy::train::fit_normalizer(&cfg, 1e-3, &[&rows[..]], &[rows.len()]).0;
    let ckpt = PolicyCheckpoint::init(&cfg, normalizer, &mut rng).unwrap();
    println!("parameters: {}", ckpt.n_params());
    let mut groups = std::collections::BTreeMap::<String, usize>::new();
    for info in ckpt.store.infos() {
        let mut parts = info.name.split('.');
        let (a, b) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""));
        let key = if b.starts_with("expert") {
            format!("{a}.expert*.{}", parts.next().unwrap_or(""))
        } else {
            format!("{a}.{b}")
        };
        *groups.entry(key).or_default() += info.len;
    }
    println!("  by part: {groups:?}");
    let mut policy = CheckVlaPolicy::new(
        ckpt.clone(),
        PolicyRuntimeConfig {
            detector_samples: 0,
            consensus_samples: args.get(2).copied().unwrap_or(1),
            ..Default::default()
        },
    )
    .unwrap();
    let mut bank = BankTokens::empty();
    for e in 0..8 {
        let toks: Vec<f32> = (0..cfg.feature_len())
            .map(|_| rng.gen_range(-1.0..1.0))
            .collect();
        bank.push_entry(e, &toks, cfg.d_model).unwrap();
    }
    let req = ChunkRequest::unguided(10);
    let mut times = Vec::new();
    for i in 0..300 {
        let mut r = ChaCha8Rng::seed_from_u64(i);
        let t0 = Instant::now();
        let _ = policy.sample(&obs, &bank, &req, 0, &mut r).unwrap();
        if i >= 20 {
            times.push(t0.elapsed().as_secs_f64() * 1e3);
        }
    }
    let p50 = percentile(&mut times, 0.5);
    let p95 = percentile(&mut times, 0.95);
    println!("chunk inference (H=50, 10 steps, 12 entities, 8x{} bank tokens): p50 {p50:.2} ms, p95 {p95:.2} ms", cfg.pooled_tokens);

    // pooled features F_t (called every tick by the loop for the bank)
    let mut f = Vec::new();
    let mut ft = Vec::new();
    for i in 0..300 {
        let t0 = Instant::now();
        policy.features_of(&obs, &mut f).unwrap();
        if i >= 20 {
            ft.push(t0.elapsed().as_secs_f64() * 1e3);
        }
    }
    println!(
        "features F_t: p50 {:.3} ms, p95 {:.3} ms",
        percentile(&mut ft, 0.5),
        percentile(&mut ft, 0.95)
    );
    // a commit with the Q = 8 detector samples
    let mut qt = Vec::new();
    for i in 0..60 {
        let mut r = ChaCha8Rng::seed_from_u64(i);
        let t0 = Instant::now();
        let _ = policy.sample(&obs, &bank, &req, 8, &mut r).unwrap();
        if i >= 5 {
            qt.push(t0.elapsed().as_secs_f64() * 1e3);
        }
    }
    println!(
        "chunk + 8 detector samples: p50 {:.2} ms, p95 {:.2} ms",
        percentile(&mut qt, 0.5),
        percentile(&mut qt, 0.95)
    );

    // training throughput on synthetic demonstrations
    let trajs: Vec<Trajectory> = (0..8)
        .map(|k| {
            let t_len = 120;
            let observations: Vec<Observation> = (0..t_len)
                .map(|t| observation(t as u64, 8, &mut rng))
                .collect();
            let actions = (0..t_len)
                .map(|t| {
                    (0..cfg.action_dim)
                        .map(|c| ((t + c + k) as f32 * 0.05).sin() * 0.5)
                        .collect()
                })
                .collect();
            Trajectory::successful("bench", k as u64, k as u64, observations, actions)
        })
        .collect();
    for threads in [1usize, 2] {
        let tc = PolicyTrainConfig {
            steps: 40,
            batch_size: 32,
            refresh_every_steps: 20,
            threads,
            model: PolicyConfig {
                proprio_dim: 0,
                ..cfg.clone()
            },
            ..Default::default()
        };
        let t0 = Instant::now();
        let (_, hist) =
            train_policy(&trajs, &tc, |_| {}, &mut ChaCha8Rng::seed_from_u64(1)).unwrap();
        let dt = t0.elapsed().as_secs_f64();
        println!(
            "training ({threads} thread(s)): {:.0} samples/s including 2 feature refreshes ({} steps x {} in {dt:.2} s, last loss {:.3})",
            (tc.steps * tc.batch_size) as f64 / dt,
            tc.steps,
            tc.batch_size,
            hist.last().unwrap_or(f64::NAN)
        );
    }
}
