//! Budget benchmark (ignored by default): one monitor update — encode, retrieve, discrepancy,
//! risk, threshold and issuing the next k-step rollout — with the CPU-sized default models,
//! on one core. Run: `cargo test --release -p checkvla-verifier --test bench -- --ignored --nocapture`.

use std::sync::Arc;
use std::time::Instant;

use checkvla_control::{Chunk, ChunkSwitch, Monitor, MonitorContext};
use checkvla_obs::action;
use checkvla_verifier::monitor::{CheckVlaMonitor, MonitorModels, MonitorVariant, Trigger};
use checkvla_verifier::synthetic::{self, generate, SyntheticConfig, SyntheticKind};
use checkvla_verifier::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

#[test]
#[ignore]
fn one_monitor_update_with_default_models_is_p95_under_one_millisecond() {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut encoder = Encoder::<f32>::new(EncoderConfig::default()).unwrap();
    encoder.init(&mut rng);
    let mut world_model = WorldModel::<f32>::new(WorldModelConfig::default()).unwrap();
    world_model.init(&mut rng);
    let memory_dim = 3 + 64;
    let mut head = RiskHead::<f32>::new(RiskHeadConfig {
        memory_dim,
        ..Default::default()
    })
    .unwrap();
    head.init(&mut rng);
    let h = 50;
    let samples: Vec<DiscrepancySample> = (0..100)
        .map(|i| DiscrepancySample {
            span: 1 + i % 8,
            d: 0.01 * (i % 7) as f64,
        })
        .collect();
    let stats = SpanStats::fit(&samples, 8, 1e-3, 2, Distance::Cosine).unwrap();
    let (ne, nw, nr) = (
        encoder.n_encoder_params(),
        world_model.n_params(),
        head.n_params(),
    );
    let models = Arc::new(MonitorModels {
        encoder,
        world_model,
        span_stats: Some(stats),
        risk_head: Some(head),
        verifier: VerifierConfig::default(),
        chunk_len: h,
        variant: MonitorVariant::Full,
    });
    let profile = RiskProfile::fit(&vec![vec![0.1, 0.2, 0.15]; 30], 1e-3, 20).unwrap();
    let cal = calibrate(
        profile,
        &vec![vec![0.1, 0.3]; 100],
        0.05,
        Default::default(),
    )
    .unwrap();
    let mut m = CheckVlaMonitor::new(models, Trigger::Conformal(cal)).unwrap();
    let cfg = SyntheticConfig {
        horizon_ticks: 400,
        chunk_len: h,
        ..Default::default()
    };
    let traj = generate(&cfg, SyntheticKind::Nominal, 1);
    let mem = vec![0.1f32; memory_dim];
    let mut times = Vec::new();
    let mut slow = Vec::new();
    for rep in 0..3 {
        m.reset(rep).unwrap();
        for t in 0..traj.observations.len() {
            if t % h == 0 {
                let mut v = Vec::new();
                for i in 0..h {
                    v.extend_from_slice(&traj.actions[(t + i).min(traj.actions.len() - 1)]);
                }
                let c = Chunk::new(h, action::DIM, v).unwrap();
                m.on_commit(&ChunkSwitch {
                    chunk: &c,
                    origin_tick: t as u64,
                    first_position: 0,
                    effective_tick: t as u64,
                })
                .unwrap();
            }
            let ctx = MonitorContext {
                tick: t as u64,
                chunk_position: t % h,
                chunk_len: h,
                ticks_since_switch: (t % h) as u64,
                memory_summary: &mem,
                rewrite_in_flight: false,
            };
            let t0 = Instant::now();
            let o = m.observe(&traj.observations[t], &ctx).unwrap();
            let dt = t0.elapsed().as_secs_f64() * 1e3;
            std::hint::black_box(o);
            if rep > 0 {
                times.push(dt);
                slow.push((dt, t));
            }
        }
    }
    times.sort_by(f64::total_cmp);
    slow.sort_by(|a, b| b.0.total_cmp(&a.0));
    eprintln!("slowest (ms, tick): {:?}", &slow[..8]);
    let q = |p: f64| times[((times.len() - 1) as f64 * p).round() as usize];
    eprintln!(
        "monitor update over {} ticks: p50 {:.3} ms, p95 {:.3} ms, p99 {:.3} ms, max {:.3} ms (params: φ {ne}, Ψ {nw}, R {nr})",
        times.len(),
        q(0.5),
        q(0.95),
        q(0.99),
        q(1.0)
    );
    assert!(q(0.95) <= 1.0, "p95 {:.3} ms", q(0.95));
}

/// Per-step training cost at the CPU-sized default configurations (a few steps each).
#[test]
#[ignore]
fn training_step_times_at_default_sizes() {
    use SyntheticKind::*;
    let cfg = SyntheticConfig {
        horizon_ticks: 120,
        chunk_len: 50,
        ..Default::default()
    };
    let nominal = synthetic::dataset(&cfg, &[(Nominal, 20)], 0);
    let mixed = synthetic::dataset(&cfg, &[(Nominal, 10), (Slip, 5), (Kick, 5)], 100);
    let mut quiet = |_: &Progress<'_>| {};
    let steps = 40;
    let ecfg = EncoderTrainConfig {
        steps,
        ..Default::default()
    };
    let (enc, r) = train_encoder(&nominal, &ecfg, &mut quiet).unwrap();
    eprintln!(
        "encoder: {:.2} ms/step (batch {}), {} params incl. decoder",
        1e3 * r.wall_s / steps as f64,
        ecfg.batch,
        r.n_params
    );
    let wcfg = WorldModelTrainConfig {
        teacher_forcing_steps: steps,
        self_rollout_steps: steps,
        ..Default::default()
    };
    let (wm, r) = train_world_model(&nominal, &enc, &wcfg, &mut quiet).unwrap();
    eprintln!(
        "world model: {:.2} ms/step (batch {}, TF + self-rollout mean), {} params",
        1e3 * r.wall_s / (2 * steps) as f64,
        wcfg.batch,
        r.n_params
    );
    let mut models = MonitorModels {
        encoder: enc,
        world_model: wm,
        span_stats: None,
        risk_head: None,
        verifier: VerifierConfig {
            span_min_samples: 2,
            ..Default::default()
        },
        chunk_len: 50,
        variant: MonitorVariant::Full,
    };
    let t = Instant::now();
    models.span_stats = Some(fit_span_stats(&models, &nominal).unwrap());
    let eps = risk_episodes(&models, &mixed, None, &OnsetRule::default()).unwrap();
    let ticks: usize = nominal
        .iter()
        .chain(&mixed)
        .map(|t| t.observations.len())
        .sum();
    eprintln!(
        "shadow replay: {:.3} ms/tick",
        1e3 * t.elapsed().as_secs_f64() / ticks as f64
    );
    let rcfg = RiskTrainConfig {
        steps,
        ..Default::default()
    };
    let (_, r) = train_risk_head(&eps, &rcfg, &mut quiet).unwrap();
    eprintln!(
        "risk head: {:.2} ms/step (batch {} episodes), {} params",
        1e3 * r.wall_s / steps as f64,
        rcfg.batch,
        r.n_params
    );
}
