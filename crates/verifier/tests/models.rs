//! Whole-model gradient checks (f64 central differences) for Ψ, R and φ, the KV-cached
//! rollout against the full forward, and checkpoint round trips.

use checkvla_nn::gradcheck::{check_gradient, Tolerance};
use checkvla_nn::ParamStore;
use checkvla_verifier::encoder::{Encoder, EncoderConfig};
use checkvla_verifier::risk_head::{RiskBatch, RiskHead, RiskHeadConfig};
use checkvla_verifier::synthetic::{generate, SyntheticConfig, SyntheticKind};
use checkvla_verifier::world_model::{Conditioning, WmBatch, WorldModel, WorldModelConfig};
use checkvla_verifier::{risk_episode_loss, MonitorTuple};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn tol() -> Tolerance {
    Tolerance {
        abs: 1e-7,
        rel: 1e-4,
        step: 1e-5,
    }
}

fn small_wm(conditioning: Conditioning) -> WorldModelConfig {
    WorldModelConfig {
        d_model: 8,
        n_heads: 2,
        d_ff: 12,
        n_layers: 2,
        k: 3,
        z_dim: 4,
        action_dim: 3,
        proprio_dim: 5,
        conditioning,
        huber_delta: 1.0,
    }
}

fn random_wm_batch(cfg: &WorldModelConfig, n_seq: usize, rng: &mut ChaCha8Rng) -> WmBatch<f64> {
    let nb = n_seq * cfg.k;
    let mut v = |rows: usize| {
        (0..rows * nb)
            .map(|_| rng.gen_range(-1.0..1.0))
            .collect::<Vec<f64>>()
    };
    WmBatch {
        n_seq,
        z_ctx: v(cfg.z_dim),
        actions: v(cfg.action_dim),
        s_hat: v(cfg.proprio_dim),
        target: v(cfg.z_dim),
    }
}

fn perturb_params(store: &mut ParamStore<f64>, rng: &mut ChaCha8Rng) {
    // zero-initialised heads would hide gradients of everything upstream
    for v in store.values_mut() {
        *v += rng.gen_range(-0.3..0.3);
    }
}

#[test]
fn world_model_gradients_match_finite_differences_for_both_conditionings() {
    for cond in [Conditioning::Actions, Conditioning::ObservationOnly] {
        let cfg = small_wm(cond);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut wm = WorldModel::<f64>::new(cfg.clone()).unwrap();
        wm.init(&mut rng);
        let mut store = std::mem::take(&mut wm.store);
        perturb_params(&mut store, &mut rng);
        let batch = random_wm_batch(&cfg, 2, &mut rng);
        let mut acts = wm.acts(2);
        store.zero_grad();
        {
            let (p, mut g) = store.split();
            wm.forward(&p, &mut acts, &batch).unwrap();
            wm.backward(&p, &mut g, &mut acts, &batch);
        }
        let analytic = store.grads().to_vec();
        let r = check_gradient(
            "world model",
            &mut store,
            |s| s.values_mut(),
            &analytic,
            |s| wm.forward(&s.params(), &mut acts, &batch).unwrap(),
            tol(),
        );
        assert!(r.is_ok(), "{cond:?}: {}", r.unwrap_err());
    }
}

#[test]
fn risk_head_and_onset_window_loss_gradients_match_finite_differences() {
    for memory_dim in [0, 3] {
        let cfg = RiskHeadConfig {
            d_model: 8,
            n_heads: 2,
            d_ff: 12,
            n_layers: 2,
            window: 5,
            memory_dim,
            init_logit_bias: -1.0,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut head = RiskHead::<f64>::new(cfg.clone()).unwrap();
        head.init(&mut rng);
        let mut store = std::mem::take(&mut head.store);
        perturb_params(&mut store, &mut rng);
        let tuples: Vec<MonitorTuple> = (0..9)
            .map(|i| MonitorTuple {
                d_tilde: rng.gen_range(-2.0..2.0),
                span_frac: 0.125,
                chunk_frac: i as f32 / 50.0,
                switch_frac: i as f32 / 50.0,
                steps_since_switch: i,
            })
            .collect();
        let mem: Vec<f32> = (0..memory_dim).map(|_| rng.gen_range(-1.0..1.0)).collect();
        let mut batch = RiskBatch::<f64>::default();
        for t in [1usize, 4, 6, 8, 2] {
            batch.push_window(&tuples, t, cfg.window, &mem);
        }
        let n_pos = 3;
        let mut acts = head.acts(5);
        let mut dl = Vec::new();
        store.zero_grad();
        {
            let (p, mut g) = store.split();
            let logits = head.forward(&p, &mut acts, &batch).unwrap().to_vec();
            risk_episode_loss(&logits, n_pos, 0.7, &mut dl);
            head.backward(&p, &mut g, &mut acts, &batch, &dl);
        }
        let analytic = store.grads().to_vec();
        let mut scratch = Vec::new();
        let r = check_gradient(
            "risk head + loss",
            &mut store,
            |s| s.values_mut(),
            &analytic,
            |s| {
                let logits = head
                    .forward(&s.params(), &mut acts, &batch)
                    .unwrap()
                    .to_vec();
                risk_episode_loss(&logits, n_pos, 0.7, &mut scratch)
            },
            tol(),
        );
        assert!(r.is_ok(), "memory_dim {memory_dim}: {}", r.unwrap_err());
    }
}

#[test]
fn encoder_reconstruction_gradients_match_finite_differences() {
    let cfg = EncoderConfig {
        d_model: 8,
        n_heads: 2,
        d_ff: 12,
        n_layers: 2,
        z_dim: 6,
        proprio_dim: 24,
        max_entities: 4,
        text_dim: 4,
        decoder_hidden: 10,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut enc = Encoder::<f64>::new(cfg).unwrap();
    enc.init(&mut rng);
    let mut store = std::mem::take(&mut enc.store);
    perturb_params(&mut store, &mut rng);
    let traj = generate(&SyntheticConfig::default(), SyntheticKind::Nominal, 5);
    let mut inp = enc.new_input();
    enc.fill_input(&traj.observations[3], &mut inp, Some((&mut rng, 0.05)));
    let mut acts = enc.acts();
    store.zero_grad();
    {
        let (p, mut g) = store.split();
        enc.forward(&p, &mut acts, &inp);
        enc.backward(&p, &mut g, &mut acts, &inp);
    }
    let analytic = store.grads().to_vec();
    let r = check_gradient(
        "encoder + decoder",
        &mut store,
        |s| s.values_mut(),
        &analytic,
        |s| {
            let p = s.params();
            enc.forward(&p, &mut acts, &inp);
            enc.decoder_loss(&p, &mut acts, &inp)
        },
        tol(),
    );
    assert!(r.is_ok(), "{}", r.unwrap_err());
}

#[test]
fn cached_rollout_equals_the_full_forward_on_its_own_predictions() {
    for cond in [Conditioning::Actions, Conditioning::ObservationOnly] {
        let cfg = small_wm(cond);
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let mut wm = WorldModel::<f64>::new(cfg.clone()).unwrap();
        wm.init(&mut rng);
        let mut store = std::mem::take(&mut wm.store);
        perturb_params(&mut store, &mut rng);
        let mut batch = random_wm_batch(&cfg, 1, &mut rng);
        let (k, zd) = (cfg.k, cfg.z_dim);
        let mut sc = wm.rollout_scratch();
        let mut preds = Vec::new();
        let z0 = batch.z_ctx[..zd].to_vec();
        wm.rollout(
            &store.params(),
            &mut sc,
            &z0,
            &batch.actions,
            &batch.s_hat,
            k,
            &mut preds,
        )
        .unwrap();
        for i in 1..k {
            batch.z_ctx[i * zd..(i + 1) * zd].copy_from_slice(&preds[(i - 1) * zd..i * zd]);
        }
        let mut acts = wm.acts(1);
        wm.forward(&store.params(), &mut acts, &batch).unwrap();
        let full = wm.predictions(&acts);
        for i in 0..k {
            for r in 0..zd {
                let (a, b) = (preds[i * zd + r], full[(r, i)]);
                assert!(
                    (a - b).abs() < 1e-10,
                    "{cond:?} step {i} row {r}: {a} vs {b}"
                );
            }
        }
        // shorter rollouts are prefixes
        let mut short = Vec::new();
        wm.rollout(
            &store.params(),
            &mut sc,
            &z0,
            &batch.actions,
            &batch.s_hat,
            2,
            &mut short,
        )
        .unwrap();
        assert_eq!(&short[..], &preds[..2 * zd]);
    }
}

#[test]
fn checkpoints_round_trip_and_their_hash_is_the_version() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut wm = WorldModel::<f32>::new(WorldModelConfig::tiny()).unwrap();
    wm.init(&mut rng);
    let v = wm.freeze();
    let back = WorldModel::<f32>::from_bytes(&wm.to_bytes()).unwrap();
    assert_eq!(back.version.as_deref(), Some(v.as_str()));
    assert_eq!(back.store.values(), wm.store.values());
    assert_eq!(back.cfg, wm.cfg);
    let mut enc = Encoder::<f32>::new(EncoderConfig::tiny()).unwrap();
    enc.init(&mut rng);
    let ve = enc.freeze();
    assert_eq!(
        Encoder::<f32>::from_bytes(&enc.to_bytes()).unwrap().version,
        Some(ve)
    );
    let mut head = RiskHead::<f32>::new(RiskHeadConfig::tiny()).unwrap();
    head.init(&mut rng);
    let vh = head.freeze();
    assert_eq!(
        RiskHead::<f32>::from_bytes(&head.to_bytes())
            .unwrap()
            .version,
        Some(vh)
    );
    // a checkpoint of another model kind is refused, not misread
    assert!(RiskHead::<f32>::from_bytes(&wm.to_bytes()).is_err());
    assert!(Encoder::<f32>::from_bytes(b"garbage").is_err());
}
