//! End-to-end tests of the policy crate: learning on synthetic demonstrations, the
//! `ChunkPolicy` contract (hard prefix, W = 1, determinism), checkpoints, thread-count
//! independence of training.

use checkvla_control::{ChunkPolicy, RequestKind, RewriteRule, SampleRequest};
use checkvla_memory::{KeyframeBank, MemoryConfig};
use checkvla_obs::{Entity, Observation, Proprio, Trajectory};
use checkvla_policy::policy::ChunkRequest;
use checkvla_policy::train::{banks_at, trajectory_features};
use checkvla_policy::{
    chunk_target, train_policy, ActionNormalizer, CheckVlaPolicy, LossWeighting, MobilityFrame,
    PolicyCheckpoint, PolicyConfig, PolicyError, PolicyRuntimeConfig, PolicyTrainConfig,
    Prediction,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const M: usize = checkvla_obs::action::DIM;

/// The expert of the synthetic task: the action is a smooth function of the target entity's
/// position in the base frame; the base drives toward it, so the whole future chunk is
/// determined by the current observation.
fn expert_action(p: [f32; 3]) -> Vec<f32> {
    let mut a = vec![
        (2.0 * p[0]).tanh() * 0.8,
        (2.0 * p[1]).tanh() * 0.8,
        0.5 * (p[2] - 0.5).tanh(),
        (p[0] - p[1]).tanh(),
        0.5 * (1.0 + 2.0 * p[0]).sin(),
        0.5 * (2.0 * p[1]).cos(),
        0.3 * (p[0] + p[1]).tanh(),
        if p[0].abs() + p[1].abs() < 0.4 {
            -1.0
        } else {
            1.0
        },
        0.2 * (3.0 * p[2]).sin(),
    ];
    for c in a.len()..M {
        a.push(0.4 * (c as f32 + 1.5 * p[0] - p[1]).sin());
    }
    a.truncate(M);
    a
}

fn entity(category: &str, p: [f32; 3]) -> Entity {
    Entity::head_object(category, p, [0.04, 0.04, 0.05])
}

fn synthetic_demo(seed: u64, t_len: usize) -> Trajectory {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut p = [
        rng.gen_range(-1.2..1.2),
        rng.gen_range(-1.2..1.2),
        rng.gen_range(0.2..1.0),
    ];
    let distractor = [rng.gen_range(-1.5..1.5), rng.gen_range(-1.5..1.5), 0.9];
    let mut observations = Vec::new();
    let mut actions = Vec::new();
    for t in 0..t_len {
        let a = expert_action(p);
        observations.push(Observation {
            tick: t as u64,
            proprio: Proprio {
                // the last joint swings with pauses, so the write filter finds keyframes
                arm_q: vec![
                    p[0],
                    p[1],
                    p[2],
                    0.3 * (t as f32 * std::f32::consts::TAU / 16.0).sin(),
                ],
                ..Default::default()
            },
            entities: vec![entity("apple", p), entity("cup", distractor)],
            instruction: "go to the apple".into(),
            subtask: "approach the apple".into(),
            head_depth: None,
            wrist_depth: None,
            range_scan: None,
        });
        p = [p[0] - 0.04 * a[0], p[1] - 0.04 * a[1], p[2] - 0.02 * a[2]];
        actions.push(a);
    }
    Trajectory::successful("synthetic", seed, seed, observations, actions)
}

/// `d` with a table under the apple at every tick (a fixture part whose front faces the base),
/// so that `mobility_anchor_m` has a stance to anchor to.
fn on_a_table(mut d: Trajectory) -> Trajectory {
    for o in &mut d.observations {
        let p = o.entities[0].p_in_base;
        let mut table = Entity::head_object("table", [p[0] + 0.1, p[1], 0.7], [0.3, 0.6, 0.05]);
        table.kind = checkvla_obs::EntityKind::FixturePart;
        table.yaw_in_base = std::f32::consts::PI;
        o.entities.push(table);
    }
    d
}

fn small_config(proprio_dim: usize) -> PolicyConfig {
    PolicyConfig {
        d_model: 32,
        n_heads: 4,
        d_ff: 64,
        expert_layers: 2,
        text_dim: 16,
        category_dim: 8,
        max_entities: 4,
        proprio_dim,
        ..Default::default()
    }
}

/// AdamW for the short training runs of these tests.
fn test_optimizer() -> checkvla_nn::AdamWConfig {
    checkvla_nn::AdamWConfig {
        lr: 2e-3,
        weight_decay: 1e-4,
        max_grad_norm: Some(1.0),
        ..Default::default()
    }
}

/// A model small enough for training runs of a few steps.
fn tiny_model() -> PolicyConfig {
    PolicyConfig {
        d_model: 16,
        n_heads: 2,
        d_ff: 32,
        expert_layers: 1,
        text_dim: 8,
        category_dim: 4,
        ..small_config(0)
    }
}

fn proprio_dim() -> usize {
    synthetic_demo(0, 1).observations[0].proprio.to_vec().len()
}

fn random_policy(seed: u64) -> CheckVlaPolicy {
    random_policy_with(seed, &[])
}

/// A random policy whose flow model sees `cumulative` channels as running sums.
fn random_policy_with(seed: u64, cumulative: &[usize]) -> CheckVlaPolicy {
    CheckVlaPolicy::new(
        random_policy_ckpt_seeded(seed, cumulative),
        PolicyRuntimeConfig::default(),
    )
    .unwrap()
}

fn random_policy_ckpt(cumulative: &[usize]) -> PolicyCheckpoint {
    random_policy_ckpt_seeded(2, cumulative)
}

fn random_policy_ckpt_seeded(seed: u64, cumulative: &[usize]) -> PolicyCheckpoint {
    random_policy_ckpt_framed(seed, cumulative, MobilityFrame::Base, 0.0)
}

fn random_policy_ckpt_framed(
    seed: u64,
    cumulative: &[usize],
    frame: MobilityFrame,
    anchor_m: f32,
) -> PolicyCheckpoint {
    let cfg = PolicyConfig {
        cumulative_channels: cumulative.to_vec(),
        mobility_frame: frame,
        mobility_anchor_m: anchor_m,
        ..small_config(proprio_dim())
    };
    let mut rng = ChaCha8Rng::seed_from_u64(seed + 1000);
    let chunks: Vec<Vec<f32>> = (0..8)
        .map(|_| (0..50 * M).map(|_| rng.gen_range(-1.0f32..1.0)).collect())
        .collect();
    let normalizer = ActionNormalizer {
        mean: (0..M).map(|c| 0.1 * c as f32 - 0.3).collect(),
        std: (0..M).map(|c| 0.3 + 0.07 * c as f32).collect(),
        ..ActionNormalizer::identity(M)
    }
    .with_chunk_frame(frame.chunk_frame())
    .with_cumulative(cumulative, 50, chunks.iter().map(Vec::as_slice))
    .with_anchor(cfg.anchor());
    PolicyCheckpoint::init(&cfg, normalizer, &mut ChaCha8Rng::seed_from_u64(seed)).unwrap()
}

fn request(
    kind: RequestKind,
    reference: Vec<f32>,
    reference_len: usize,
    prefix_len: usize,
    weights: Vec<f32>,
) -> SampleRequest {
    SampleRequest {
        kind,
        tick: 7,
        call_index: 1,
        horizon: 50,
        action_dim: M,
        reference,
        reference_len,
        prefix_len,
        weights,
        exceedance: 0.0,
        flow_steps: 10,
    }
}

fn empty_bank(policy: &CheckVlaPolicy) -> KeyframeBank {
    let mc = MemoryConfig {
        tokens_per_keyframe: policy.config().pooled_tokens,
        ..Default::default()
    };
    KeyframeBank::new(mc, policy.token_dim()).unwrap()
}

#[test]
fn trained_policy_learns_and_beats_the_mean_action_baseline_on_held_out_demos() {
    // per-tick channels, and rate channels modelled as running sums over the chunk
    train_and_check_against_the_mean_action(
        &[],
        Prediction::Velocity,
        LossWeighting::Uniform,
        MobilityFrame::Base,
        0.0,
    );
    train_and_check_against_the_mean_action(
        &[0, 1, 2],
        Prediction::Velocity,
        LossWeighting::Uniform,
        MobilityFrame::Base,
        0.0,
    );
    // heads that predict the clean chunk, trained on the implied chunk's squared error
    train_and_check_against_the_mean_action(
        &[],
        Prediction::Sample,
        LossWeighting::Sample,
        MobilityFrame::Base,
        0.0,
    );
    // base velocity commands modelled in the chunk-start frame
    train_and_check_against_the_mean_action(
        &[],
        Prediction::Velocity,
        LossWeighting::Uniform,
        MobilityFrame::Chunk,
        0.0,
    );
    // base running sums in the chunk frame, relative to a drive toward a stance before the
    // apple on its table
    train_and_check_against_the_mean_action(
        &[0, 1, 2],
        Prediction::Velocity,
        LossWeighting::Uniform,
        MobilityFrame::Chunk,
        0.3,
    );
}

/// A training run of these tests' size on two threads (the model to be filled in).
fn short_training(
    steps: usize,
    batch_size: usize,
    refresh_every_steps: usize,
    warmup_steps: usize,
) -> PolicyTrainConfig {
    PolicyTrainConfig {
        steps,
        batch_size,
        refresh_every_steps,
        warmup_steps,
        optimizer: test_optimizer(),
        threads: 2,
        ..Default::default()
    }
}

/// The mean training loss of the first and of the last 20 steps.
fn loss_at_both_ends(hist: &[f64]) -> (f64, f64) {
    let mean = |h: &[f64]| h.iter().sum::<f64>() / h.len() as f64;
    (mean(&hist[..20]), mean(&hist[hist.len() - 20..]))
}

/// The per-channel log: each step's loss is the sum over the two experts of the mean of their
/// channels' losses, and every channel's loss falls over the run.
fn per_channel_losses_add_up_and_fall(hist: &checkvla_policy::LossHistory, mobility: usize) {
    assert_eq!(hist.channels, M);
    assert_eq!(hist.channel_loss.len(), hist.len() * M);
    for (i, &loss) in hist.loss.iter().enumerate() {
        let c = hist.step_channels(i);
        let mean = |x: &[f32]| x.iter().map(|&v| v as f64).sum::<f64>() / x.len() as f64;
        let sum = mean(&c[..mobility]) + mean(&c[mobility..]);
        assert!(
            (sum - loss).abs() <= 1e-5 * loss.max(1.0),
            "step {i}: the channels add up to {sum}, the loss is {loss}"
        );
    }
    let windows = hist.channel_window_means(20);
    let (first, last) = (&windows[0].1, &windows[windows.len() - 1].1);
    assert_eq!(windows[0].0, 20);
    assert_eq!(windows[windows.len() - 1].0, hist.len());
    for c in 0..M {
        assert!(
            last[c] < 0.8 * first[c],
            "channel {c}'s loss should fall: {:.3} -> {:.3}",
            first[c],
            last[c]
        );
    }
}

fn train_and_check_against_the_mean_action(
    cumulative: &[usize],
    prediction: Prediction,
    loss_weighting: LossWeighting,
    mobility_frame: MobilityFrame,
    anchor_m: f32,
) {
    let demo = |seed| {
        let d = synthetic_demo(seed, 60);
        if anchor_m > 0.0 {
            on_a_table(d)
        } else {
            d
        }
    };
    let demos: Vec<Trajectory> = (100..124).map(demo).collect();
    let held_out: Vec<Trajectory> = (900..906).map(demo).collect();
    let cfg = PolicyTrainConfig {
        model: PolicyConfig {
            cumulative_channels: cumulative.to_vec(),
            prediction,
            mobility_frame,
            mobility_anchor_m: anchor_m,
            ..small_config(0)
        },
        loss_weighting,
        ..short_training(1000, 16, 250, 30)
    };
    let (ckpt, hist) =
        train_policy(&demos, &cfg, |_| {}, &mut ChaCha8Rng::seed_from_u64(3)).unwrap();
    let (head, tail) = loss_at_both_ends(&hist.loss);
    assert!(
        tail < 0.5 * head,
        "flow loss should fall substantially: {head:.3} -> {tail:.3}"
    );
    per_channel_losses_add_up_and_fall(&hist, cfg.model.mobility_channels);

    // mean-action baseline fitted on the training demos
    let all: Vec<f32> = demos
        .iter()
        .flat_map(|d| d.actions.iter().flatten().copied())
        .collect();
    let mean = ActionNormalizer::fit(&all, M, 1e-3).mean;
    let model_cfg = ckpt.config.clone();
    let model = ckpt.model().unwrap();
    let store = ckpt.store.clone();
    let mu = ckpt.feature_mean.clone();
    assert_eq!(mu.len(), model_cfg.feature_len());
    let mut policy = CheckVlaPolicy::new(ckpt, PolicyRuntimeConfig::default()).unwrap();
    let mut acts = model.acts::<f32>(64);
    let (mut mse_policy, mut mse_mean, mut n) = (0.0f64, 0.0f64, 0usize);
    for (k, d) in held_out.iter().enumerate() {
        let feats =
            trajectory_features(&model, &store, &mut acts, d, d.observations.len(), &mu).unwrap();
        // the loop's features (ChunkPolicy::features) equal the ones training built banks from
        let mut f0 = Vec::new();
        policy.features(&d.observations[30], &mut f0).unwrap();
        let fl = model_cfg.feature_len();
        assert_eq!(&f0[..], &feats[30 * fl..31 * fl]);
        let ticks = [0u64, 20, 40];
        let banks = banks_at(&model_cfg, &MemoryConfig::default(), d, &feats, &ticks).unwrap();
        eprintln!(
            "bank sizes at {ticks:?}: {:?}",
            banks
                .iter()
                .map(|b| b.len() / model_cfg.pooled_tokens)
                .collect::<Vec<_>>()
        );
        for (&t, bank) in ticks.iter().zip(&banks) {
            let target = chunk_target(&d.actions, t as usize, 50, M);
            let mut rng = ChaCha8Rng::seed_from_u64(k as u64 * 100 + t);
            let chunk = policy
                .sample(
                    &d.observations[t as usize],
                    bank,
                    &ChunkRequest::unguided(10),
                    0,
                    &mut rng,
                )
                .unwrap()
                .actions;
            // compared in the representation the policy models: running sums over the chunk
            // for cumulative channels (where the commands take the robot), per tick otherwise
            let running = |x: &[f32]| -> Vec<f32> {
                let mut x = x.to_vec();
                for &c in cumulative {
                    for h in 1..50 {
                        x[h * M + c] += x[(h - 1) * M + c];
                    }
                }
                x
            };
            let mean_chunk: Vec<f32> = (0..target.len()).map(|i| mean[i % M]).collect();
            let (chunk, target, mean_chunk) =
                (running(&chunk), running(&target), running(&mean_chunk));
            for i in 0..target.len() {
                mse_policy += ((chunk[i] - target[i]) as f64).powi(2);
                mse_mean += ((mean_chunk[i] - target[i]) as f64).powi(2);
            }
            n += target.len();
        }
    }
    let (mse_policy, mse_mean) = (mse_policy / n as f64, mse_mean / n as f64);
    // the synthetic expert commands base-frame velocities from the base-frame target, which
    // the chunk frame turns into a function of the chunk's own yaw commands as well: a
    // harder representation of this task, held to beating the baseline by a smaller margin
    let margin = if mobility_frame.is_base() { 0.5 } else { 0.75 };
    assert!(
        mse_policy < margin * mse_mean,
        "policy MSE {mse_policy:.4} should beat the mean-action baseline {mse_mean:.4}"
    );
    eprintln!("cumulative {cumulative:?}, {mobility_frame:?} frame, anchor {anchor_m} m: held-out chunk MSE: policy {mse_policy:.4}, mean-action {mse_mean:.4}; loss {head:.3} -> {tail:.3}");
}

#[test]
fn hard_prefix_is_bit_exact_and_weight_one_reproduces_the_reference() {
    // per-tick channels, and rate channels modelled as running sums over the chunk
    for (cumulative, tol) in [(&[][..], 1e-5f32), (&[0, 1, 2, 3, 4, 5, 6, 7, 9][..], 1e-4)] {
        check_hard_prefix_and_weight_one(random_policy_with(1, cumulative), tol);
        // base velocities modelled in the chunk-start frame, alone and under running sums
        let framed = random_policy_ckpt_framed(1, cumulative, MobilityFrame::Chunk, 0.0);
        check_hard_prefix_and_weight_one(
            CheckVlaPolicy::new(framed, PolicyRuntimeConfig::default()).unwrap(),
            tol,
        );
    }
    // base running sums relative to a path toward the apple (the synthetic observation's
    // anchor stands 0.2 m before it, facing its table)
    let anchored = random_policy_ckpt_framed(1, &[0, 1, 2], MobilityFrame::Chunk, 0.2);
    let obs = on_a_table(synthetic_demo(5, 1)).observations.remove(0);
    let a = checkvla_policy::encode::mobility_anchor(&anchored.config, &obs).unwrap();
    assert!(
        a[0].hypot(a[1]) > 0.1,
        "a stance before the apple is the anchor: {a:?}"
    );
    check_hard_prefix_and_weight_one_at(
        CheckVlaPolicy::new(anchored, PolicyRuntimeConfig::default()).unwrap(),
        1e-4,
        &obs,
    );
    // the hand's steps relative to a reach toward the apple, with the base's running sums
    // anchored too
    let mut reaching = random_policy_ckpt_framed(1, &[0, 1, 2], MobilityFrame::Chunk, 0.2);
    reaching.config.hand_anchor_reach_m = 2.0;
    reaching.normalizer = reaching
        .normalizer
        .clone()
        .with_hand_anchor(reaching.config.hand_anchor());
    let mut still = obs.clone();
    still.proprio.base_vel = [0.0; 3];
    still.entities[0].p_in_base = [0.6, 0.1, 0.9];
    let t = checkvla_policy::encode::hand_anchor(&reaching.config, &still)
        .expect("the apple is within reach");
    assert_eq!(t.object, still.entities[0].p_in_base);
    let mut closing = reaching.clone();
    check_hard_prefix_and_weight_one_at(
        CheckVlaPolicy::new(reaching, PolicyRuntimeConfig::default()).unwrap(),
        1e-4,
        &still,
    );
    // the same with the feedback path
    closing.config.hand_anchor_feedback = true;
    closing.normalizer = closing
        .normalizer
        .clone()
        .with_hand_anchor(closing.config.hand_anchor());
    check_hard_prefix_and_weight_one_at(
        CheckVlaPolicy::new(closing, PolicyRuntimeConfig::default()).unwrap(),
        1e-4,
        &still,
    );
}

fn check_hard_prefix_and_weight_one(policy: CheckVlaPolicy, tol: f32) {
    let obs = synthetic_demo(5, 1).observations.remove(0);
    check_hard_prefix_and_weight_one_at(policy, tol, &obs);
}

fn check_hard_prefix_and_weight_one_at(mut policy: CheckVlaPolicy, tol: f32, obs: &Observation) {
    let bank = empty_bank(&policy);
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let reference: Vec<f32> = (0..40 * M).map(|_| rng.gen_range(-1.0f32..1.0)).collect();
    for kind in [
        RequestKind::Rewrite {
            rule: RewriteRule::HardPrefixFullRewrite,
        },
        RequestKind::Rewrite {
            rule: RewriteRule::GuidedSuffix,
        },
        RequestKind::Rewrite {
            rule: RewriteRule::RtcInpainting,
        },
    ] {
        let w: Vec<f32> = (0..50 * M)
            .map(|i| if i / M < 40 { 0.5 } else { 0.0 })
            .collect();
        let req = request(kind, reference.clone(), 40, 3, w);
        let chunk = policy
            .commit(obs, &bank, &req, &mut ChaCha8Rng::seed_from_u64(4))
            .unwrap();
        for (i, (a, r)) in chunk.as_slice()[..3 * M].iter().zip(&reference).enumerate() {
            assert_eq!(a.to_bits(), r.to_bits(), "{kind:?} entry {i}");
        }
        assert!(chunk.as_slice().iter().all(|a| (-1.0..=1.0).contains(a)));
    }
    let full: Vec<f32> = (0..50 * M).map(|_| rng.gen_range(-1.0f32..1.0)).collect();
    let req = request(
        RequestKind::RegularTransition,
        full.clone(),
        50,
        0,
        vec![1.0; 50 * M],
    );
    let chunk = policy
        .commit(obs, &bank, &req, &mut ChaCha8Rng::seed_from_u64(5))
        .unwrap();
    for (a, r) in chunk.as_slice().iter().zip(&full) {
        assert!(
            (a - r).abs() < tol,
            "W = 1 must reproduce the reference: {a} vs {r}"
        );
    }
}

#[test]
fn same_rng_seed_gives_the_same_chunk_and_scores() {
    let mut policy = random_policy(2);
    let obs = synthetic_demo(6, 1).observations.remove(0);
    let bank = empty_bank(&policy);
    let req = request(RequestKind::Fresh, vec![], 0, 0, vec![0.0; 50 * M]);
    let a = policy
        .commit(&obs, &bank, &req, &mut ChaCha8Rng::seed_from_u64(11))
        .unwrap();
    let sa = policy.last_scores().cloned().unwrap();
    let b = policy
        .commit(&obs, &bank, &req, &mut ChaCha8Rng::seed_from_u64(11))
        .unwrap();
    let sb = policy.last_scores().cloned().unwrap();
    let c = policy
        .commit(&obs, &bank, &req, &mut ChaCha8Rng::seed_from_u64(12))
        .unwrap();
    assert_eq!(a, b);
    assert_eq!(sa, sb);
    assert_ne!(a, c);
    assert!(sa.mc_action_entropy.is_finite() && sa.sampling_disagreement > 0.0);
    assert!(sa.flow_path_variance.is_finite());
    // the detector samples are drawn after the main sample: turning them off keeps the chunk
    let rt = PolicyRuntimeConfig {
        detector_samples: 0,
        ..Default::default()
    };
    let cfg = small_config(proprio_dim());
    let seed = &mut ChaCha8Rng::seed_from_u64(2);
    let ckpt = PolicyCheckpoint::init(&cfg, policy.normalizer().clone(), seed).unwrap();
    let mut quiet = CheckVlaPolicy::new(ckpt, rt).unwrap();
    let d = quiet
        .commit(&obs, &bank, &req, &mut ChaCha8Rng::seed_from_u64(11))
        .unwrap();
    assert_eq!(a, d);
    // features have the bank's shape
    let mut f = Vec::new();
    policy.features(&obs, &mut f).unwrap();
    assert_eq!(f.len(), policy.config().pooled_tokens * policy.token_dim());
}

/// `model` has an anchor whose reach is the key `key` = 0.9 and `with` is a normaliser with that
/// anchor: the model is refused at init with a plain normaliser and accepted with `with`, and
/// its checkpoint loads, but is refused at load once the sidecar's key reads 0, the message
/// naming `noun` and the key. Returns the checkpoint's weights and sidecar.
fn assert_anchor_mismatch_refused(
    model: &PolicyConfig,
    with: ActionNormalizer,
    key: &str,
    noun: &str,
) -> (Vec<u8>, String) {
    let msg = PolicyCheckpoint::init(
        model,
        ActionNormalizer::identity(M),
        &mut ChaCha8Rng::seed_from_u64(3),
    )
    .unwrap_err()
    .to_string();
    assert!(msg.contains(key), "{msg}");
    let anchored = PolicyCheckpoint::init(model, with, &mut ChaCha8Rng::seed_from_u64(3)).unwrap();
    let (w, sidecar) = anchored.to_bytes();
    assert!(PolicyCheckpoint::from_bytes(&w, &sidecar, "test").is_ok());
    let edited = sidecar.replacen(&format!("\"{key}\": 0.9"), &format!("\"{key}\": 0.0"), 1);
    assert_ne!(edited, sidecar);
    let msg = PolicyCheckpoint::from_bytes(&w, &edited, "test")
        .unwrap_err()
        .to_string();
    assert!(msg.contains(noun) && msg.contains(key), "{msg}");
    (w, sidecar)
}

#[test]
fn checkpoint_round_trips_and_wrong_shapes_are_refused_naming_the_tensor() {
    let cfg = small_config(proprio_dim());
    let norm = ActionNormalizer::identity(M);
    let ckpt =
        PolicyCheckpoint::init(&cfg, norm.clone(), &mut ChaCha8Rng::seed_from_u64(3)).unwrap();
    let dir = std::env::temp_dir().join(format!("checkvla-policy-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("policy.safetensors");
    ckpt.save(&path).unwrap();
    let loaded = PolicyCheckpoint::load(&path).unwrap();
    assert_eq!(loaded.config, ckpt.config);
    assert_eq!(loaded.store.values(), ckpt.store.values());
    let obs = synthetic_demo(7, 1).observations.remove(0);
    let mut a = CheckVlaPolicy::new(ckpt.clone(), PolicyRuntimeConfig::default()).unwrap();
    let mut b = CheckVlaPolicy::new(loaded, PolicyRuntimeConfig::default()).unwrap();
    let bank = empty_bank(&a);
    let req = request(RequestKind::Fresh, vec![], 0, 0, vec![0.0; 50 * M]);
    assert_eq!(
        a.commit(&obs, &bank, &req, &mut ChaCha8Rng::seed_from_u64(1))
            .unwrap(),
        b.commit(&obs, &bank, &req, &mut ChaCha8Rng::seed_from_u64(1))
            .unwrap()
    );
    std::fs::remove_dir_all(&dir).ok();

    // weights of another width under this sidecar: refused, naming tensor and both shapes
    let (_, sidecar) = ckpt.to_bytes();
    let other = PolicyCheckpoint::init(
        &PolicyConfig {
            d_ff: 48,
            ..cfg.clone()
        },
        norm.clone(),
        &mut ChaCha8Rng::seed_from_u64(3),
    )
    .unwrap();
    let (w_other, _) = other.to_bytes();
    let err = PolicyCheckpoint::from_bytes(&w_other, &sidecar, "test").unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, PolicyError::Checkpoint(_)), "{msg}");
    assert!(
        msg.contains("fc1.weight") && msg.contains("[48, 32]") && msg.contains("[64, 32]"),
        "{msg}"
    );
    // a missing tensor (one expert layer fewer) is named with its expected shape
    let fewer = PolicyCheckpoint::init(
        &PolicyConfig {
            expert_layers: 1,
            ..cfg.clone()
        },
        norm,
        &mut ChaCha8Rng::seed_from_u64(3),
    )
    .unwrap();
    let msg = PolicyCheckpoint::from_bytes(&fewer.to_bytes().0, &sidecar, "test")
        .unwrap_err()
        .to_string();
    assert!(msg.contains("missing") && msg.contains("[32, 32]"), "{msg}");
    // tampered weights fail the content hash
    let (mut w, _) = ckpt.to_bytes();
    let last = w.len() - 1;
    w[last] ^= 1;
    assert!(PolicyCheckpoint::from_bytes(&w, &sidecar, "test").is_err());
    // a sidecar whose normaliser models other channels as running sums than the model says
    let (w, sidecar) = random_policy_ckpt(&[3, 4, 5]).to_bytes();
    let edited = sidecar.replacen(
        "\"cumulative\": [\n      3,",
        "\"cumulative\": [\n      2,",
        1,
    );
    assert_ne!(edited, sidecar);
    let msg = PolicyCheckpoint::from_bytes(&w, &edited, "test")
        .unwrap_err()
        .to_string();
    assert!(msg.contains("cumulative"), "{msg}");
    assert!(PolicyCheckpoint::from_bytes(&w, &sidecar, "test").is_ok());
    // a model with a hand anchor whose normaliser has none: refused at init and at load
    let reaching = PolicyConfig {
        hand_anchor_reach_m: 0.9,
        ..cfg.clone()
    };
    let (w, sidecar) = assert_anchor_mismatch_refused(
        &reaching,
        ActionNormalizer::identity(M).with_hand_anchor(reaching.hand_anchor()),
        "hand_anchor_reach_m",
        "hand anchor",
    );
    // a plain open-path normaliser under a model that asks for the feedback path, for a path
    // that waits while the base drives, or for one the torso carries: refused at init and at load, naming the key
    let feedback = PolicyConfig {
        hand_anchor_feedback: true,
        ..reaching.clone()
    };
    let waiting = PolicyConfig {
        hand_anchor_wait_drive: true,
        ..reaching.clone()
    };
    let torso = PolicyConfig {
        hand_anchor_torso: true,
        ..reaching.clone()
    };
    for (model, key) in [
        (feedback, "hand_anchor_feedback"),
        (waiting, "hand_anchor_wait_drive"),
        (torso, "hand_anchor_torso"),
    ] {
        let msg = PolicyCheckpoint::init(
            &model,
            ActionNormalizer::identity(M).with_hand_anchor(reaching.hand_anchor()),
            &mut ChaCha8Rng::seed_from_u64(3),
        )
        .unwrap_err()
        .to_string();
        assert!(msg.contains(key), "{msg}");
        let edited = sidecar.replacen(
            "\"hand_anchor_reach_m\": 0.9",
            &format!("\"hand_anchor_reach_m\": 0.9,\n    \"{key}\": true"),
            1,
        );
        assert_ne!(edited, sidecar);
        let msg = PolicyCheckpoint::from_bytes(&w, &edited, "test")
            .unwrap_err()
            .to_string();
        assert!(msg.contains(key), "{msg}");
    }
    // a model with a roll anchor whose normaliser has none, and the other way: refused at
    // init and at load, naming the key
    let rolling = PolicyConfig {
        roll_anchor_reach_m: 0.9,
        ..cfg.clone()
    };
    assert_anchor_mismatch_refused(
        &rolling,
        ActionNormalizer::identity(M).with_roll_anchor(rolling.roll_anchor()),
        "roll_anchor_reach_m",
        "roll anchor",
    );
    // and the key is validated: a negative reach, or the roll summed over the chunk
    for (bad, field) in [
        (
            PolicyConfig {
                roll_anchor_reach_m: -0.5,
                ..cfg.clone()
            },
            "roll_anchor_reach_m",
        ),
        (
            PolicyConfig {
                cumulative_channels: vec![0, 1, 2, 7],
                ..rolling.clone()
            },
            "roll_anchor_reach_m",
        ),
    ] {
        let msg = bad.validate().unwrap_err().to_string();
        assert!(msg.contains(field), "{msg}");
    }
}

#[test]
fn training_is_bit_identical_for_any_thread_count() {
    let demos: Vec<Trajectory> = (0..3).map(|s| synthetic_demo(40 + s, 30)).collect();
    let run = |threads| {
        let cfg = PolicyTrainConfig {
            model: tiny_model(),
            steps: 6,
            batch_size: 7,
            refresh_every_steps: 3,
            threads,
            ..Default::default()
        };
        train_policy(&demos, &cfg, |_| {}, &mut ChaCha8Rng::seed_from_u64(8)).unwrap()
    };
    let (a, ha) = run(1);
    let (b, hb) = run(2);
    assert_eq!(ha, hb);
    assert_eq!(a.store.values(), b.store.values());
}

#[test]
fn a_resumed_training_ends_bit_identical_to_the_uninterrupted_one() {
    use checkvla_policy::{train_policy_resumable, PolicyError, TrainState};
    let demos: Vec<Trajectory> = (0..3).map(|s| synthetic_demo(40 + s, 30)).collect();
    let cfg = PolicyTrainConfig {
        model: tiny_model(),
        steps: 9,
        batch_size: 5,
        refresh_every_steps: 3,
        ema_decay: 0.9,
        threads: 1,
        ..Default::default()
    };
    let (whole, h_whole) =
        train_policy(&demos, &cfg, |_| {}, &mut ChaCha8Rng::seed_from_u64(8)).unwrap();
    // a run that saves its state at every round start (steps 3 and 6) through bytes
    let mut saved: Vec<Vec<u8>> = Vec::new();
    let mut save = |s: &TrainState| -> Result<(), PolicyError> {
        saved.push(s.to_bytes());
        Ok(())
    };
    let (a, _) = train_policy_resumable(
        &demos,
        &cfg,
        None,
        None,
        Some(&mut save),
        |_| {},
        &mut ChaCha8Rng::seed_from_u64(8),
    )
    .unwrap();
    assert_eq!(
        a.store.values(),
        whole.store.values(),
        "saving changes nothing"
    );
    assert_eq!(saved.len(), 2);
    // resume from step 3 on another thread count: the same weights and loss history
    let state = TrainState::from_bytes(&saved[0]).unwrap();
    assert_eq!(state.step(), 3);
    let mut first_step = None;
    let (b, h_b) = train_policy_resumable(
        &demos,
        &PolicyTrainConfig {
            threads: 2,
            ..cfg.clone()
        },
        None,
        Some(state),
        None,
        |p| {
            first_step.get_or_insert(p.step);
        },
        &mut ChaCha8Rng::seed_from_u64(8),
    )
    .unwrap();
    assert_eq!(first_step, Some(4), "the resumed run starts at step 4");
    assert_eq!(h_b, h_whole);
    assert_eq!(b.store.values(), whole.store.values());
    assert_eq!(b.feature_mean, whole.feature_mean);
    // a state of another run (other seed, other step count) is refused by name
    for (seed, steps) in [(9, 9), (8, 12)] {
        let err = train_policy_resumable(
            &demos,
            &PolicyTrainConfig {
                steps,
                ..cfg.clone()
            },
            None,
            Some(TrainState::from_bytes(&saved[1]).unwrap()),
            None,
            |_| {},
            &mut ChaCha8Rng::seed_from_u64(seed),
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("another"), "{err}");
    }
    // truncated or foreign bytes are an error, not a panic
    let s = &saved[1];
    for bad in [
        &s[..s.len() - 4],
        &s[..20],
        b"not a state at all".as_slice(),
    ] {
        assert!(TrainState::from_bytes(bad).is_err());
    }
    // a state in the format before the per-channel log names why it cannot be read
    let mut old = s.clone();
    old[..8].copy_from_slice(b"CVLATRN1");
    let err = TrainState::from_bytes(&old).unwrap_err().to_string();
    assert!(err.contains("per-channel"), "{err}");
    // the restored history carries the per-channel log too
    let h = &h_whole;
    assert_eq!(h.channels, M);
    assert_eq!(h.channel_loss.len(), 9 * M);
}

#[test]
fn bad_requests_and_observations_are_errors_not_panics() {
    let mut policy = random_policy(4);
    let mut obs = synthetic_demo(8, 1).observations.remove(0);
    let bank = empty_bank(&policy);
    let mut req = request(RequestKind::Fresh, vec![], 0, 0, vec![0.0; 50 * M]);
    req.horizon = 40;
    assert!(policy
        .commit(&obs, &bank, &req, &mut ChaCha8Rng::seed_from_u64(1))
        .is_err());
    let req = request(
        RequestKind::RegularTransition,
        vec![0.0; 10 * M],
        10,
        12,
        vec![0.0; 50 * M],
    );
    assert!(policy
        .commit(&obs, &bank, &req, &mut ChaCha8Rng::seed_from_u64(1))
        .is_err());
    obs.proprio.arm_q.push(0.0);
    let req = request(RequestKind::Fresh, vec![], 0, 0, vec![0.0; 50 * M]);
    assert!(policy
        .commit(&obs, &bank, &req, &mut ChaCha8Rng::seed_from_u64(1))
        .is_err());
}

#[test]
fn banks_from_candidate_tick_features_equal_banks_from_every_tick() {
    // training featurises only the ticks the filter can read; the banks must not change
    use checkvla_policy::train::feature_mask;
    let cfg = small_config(proprio_dim());
    let normalizer = ActionNormalizer::identity(M);
    let ckpt = PolicyCheckpoint::init(&cfg, normalizer, &mut ChaCha8Rng::seed_from_u64(5)).unwrap();
    let model = ckpt.model().unwrap();
    let mut acts = model.acts::<f32>(64);
    let mem = MemoryConfig::default();
    let d = synthetic_demo(21, 120);
    let n = d.observations.len();
    let full = trajectory_features(&model, &ckpt.store, &mut acts, &d, n, &[]).unwrap();
    let mask = feature_mask(&mem, &d, n, 8).unwrap();
    let kept = mask.iter().filter(|&&m| m).count();
    assert!(
        kept < n / 2,
        "the mask should skip most ticks: {kept} of {n}"
    );
    let fl = cfg.feature_len();
    let masked: Vec<f32> = full
        .chunks_exact(fl)
        .zip(&mask)
        .flat_map(|(row, &m)| row.iter().map(move |x| if m { *x } else { 0.0 }))
        .collect();
    let ticks: Vec<u64> = (0..n as u64).step_by(7).collect();
    let a = banks_at(&cfg, &mem, &d, &full, &ticks).unwrap();
    let b = banks_at(&cfg, &mem, &d, &masked, &ticks).unwrap();
    assert!(
        a.iter().any(|bank| !bank.is_empty()),
        "keyframes were written"
    );
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x.tokens, y.tokens);
        assert_eq!(x.positions, y.positions);
    }
}

#[test]
fn fine_tuning_starts_from_the_initial_weights_and_refuses_another_model() {
    let demos: Vec<Trajectory> = (0..6).map(|s| synthetic_demo(60 + s, 40)).collect();
    let cfg = PolicyTrainConfig {
        model: tiny_model(),
        steps: 150,
        batch_size: 8,
        refresh_every_steps: 50,
        warmup_steps: 10,
        ..Default::default()
    };
    let (first, h0) =
        train_policy(&demos, &cfg, |_| {}, &mut ChaCha8Rng::seed_from_u64(5)).unwrap();
    let short = PolicyTrainConfig {
        steps: 10,
        ..cfg.clone()
    };
    let (tuned, h1) = checkvla_policy::train_policy_from(
        &demos,
        &short,
        Some(&first),
        |_| {},
        &mut ChaCha8Rng::seed_from_u64(6),
    )
    .unwrap();
    let mean = |h: &[f64]| h.iter().sum::<f64>() / h.len() as f64;
    // the fine-tune begins where the first run ended, not at an untrained model's loss
    assert!(
        mean(&h1.loss) < 0.7 * mean(&h0.loss[..10]),
        "fine-tune {:.3} vs fresh start {:.3}",
        mean(&h1.loss),
        mean(&h0.loss[..10])
    );
    assert_eq!(tuned.normalizer, first.normalizer);
    assert_ne!(tuned.store.values(), first.store.values());
    let other = PolicyTrainConfig {
        model: PolicyConfig {
            d_model: 8,
            ..short.model.clone()
        },
        ..short
    };
    let err = checkvla_policy::train_policy_from(
        &demos,
        &other,
        Some(&first),
        |_| {},
        &mut ChaCha8Rng::seed_from_u64(6),
    )
    .unwrap_err();
    assert!(err.to_string().contains("model configuration"), "{err}");
}

#[test]
fn a_boundary_sample_rate_outside_zero_one_is_refused_naming_the_key() {
    let demos: Vec<Trajectory> = (0..2).map(|s| synthetic_demo(80 + s, 40)).collect();
    for bad in [-0.1, 1.5, f64::NAN] {
        let cfg = PolicyTrainConfig {
            model: tiny_model(),
            steps: 5,
            batch_size: 2,
            boundary_sample_prob: bad,
            ..Default::default()
        };
        let err = train_policy(&demos, &cfg, |_| {}, &mut ChaCha8Rng::seed_from_u64(1))
            .unwrap_err()
            .to_string();
        assert!(err.contains("boundary_sample_prob"), "{bad}: {err}");
    }
}

#[test]
fn entity_dropout_trains_the_same_on_any_thread_count_learns_and_is_checked_by_name() {
    use checkvla_policy::text::{dot, embed_cached};
    let demos: Vec<Trajectory> = (0..4).map(|s| synthetic_demo(60 + s, 40)).collect();
    let model = PolicyConfig {
        text_dim: 64,
        proprio_dim: proprio_dim(),
        ..tiny_model()
    };
    // a threshold between the named apple and the distractor cup
    let o = &demos[0].observations[0];
    let rel = |cat: &str| {
        let c = embed_cached(cat, model.text_dim);
        dot(&c, &embed_cached(&o.instruction, model.text_dim))
            .max(dot(&c, &embed_cached(&o.subtask, model.text_dim)))
    };
    let (apple, cup) = (rel("apple"), rel("cup"));
    assert!(apple > cup + 0.05, "apple {apple}, cup {cup}");
    let cfg = |p: f64, threads: usize| PolicyTrainConfig {
        model: model.clone(),
        entity_dropout: p,
        entity_dropout_keep_relevance: 0.5 * (apple + cup),
        threads,
        ..short_training(60, 4, 20, 5)
    };
    let train =
        |c: &PolicyTrainConfig| train_policy(&demos, c, |_| {}, &mut ChaCha8Rng::seed_from_u64(4));
    let (one, h_one) = train(&cfg(0.5, 1)).unwrap();
    let (two, h_two) = train(&cfg(0.5, 2)).unwrap();
    assert_eq!(h_one, h_two, "the drops come from each sample's own seed");
    assert_eq!(one.store.values(), two.store.values());
    let (first, last) = loss_at_both_ends(&h_one.loss);
    assert!(
        last < 0.8 * first,
        "loss falls with the dropout: {first} -> {last}"
    );
    let (off, _) = train(&cfg(0.0, 2)).unwrap();
    assert_ne!(
        off.store.values(),
        one.store.values(),
        "the cup was dropped"
    );
    // a threshold above the apple drops it too: another run again
    let (all, _) = train(&PolicyTrainConfig {
        entity_dropout_keep_relevance: apple + 1.0,
        ..cfg(0.5, 2)
    })
    .unwrap();
    assert_ne!(all.store.values(), one.store.values());
    for (p, keep) in [(-0.1, 0.15), (1.0, 0.15), (f64::NAN, 0.15), (0.5, f32::NAN)] {
        let err = train(&PolicyTrainConfig {
            entity_dropout_keep_relevance: keep,
            ..cfg(p, 2)
        })
        .unwrap_err()
        .to_string();
        let field = if keep.is_nan() {
            "entity_dropout_keep_relevance"
        } else {
            "entity_dropout"
        };
        assert!(err.contains(field), "{p}, {keep}: {err}");
    }
    // off by default, and then absent from the serialised configuration, as is the default
    // threshold; a policy trained with it records both
    let json = serde_json::to_string(&PolicyTrainConfig::default()).unwrap();
    assert!(!json.contains("entity_dropout"), "{json}");
    let on = serde_json::to_string(&cfg(0.5, 2)).unwrap();
    assert!(on.contains("\"entity_dropout\":0.5"), "{on}");
    assert!(on.contains("entity_dropout_keep_relevance"), "{on}");
}

#[test]
fn held_base_relabelling_trains_on_the_bases_own_motion_and_refuses_a_bad_force() {
    // the fingers press on something (5 N, nothing held) at every tick and the odometry never
    // moves: relabelled, every base command but each demonstration's last is 0
    let demos: Vec<Trajectory> = (0..4)
        .map(|s| {
            let mut d = synthetic_demo(60 + s, 40);
            for o in &mut d.observations {
                o.proprio.grip_force_n = 5.0;
            }
            d
        })
        .collect();
    let cfg = |force: f32| PolicyTrainConfig {
        model: tiny_model(),
        steps: 3,
        batch_size: 2,
        warmup_steps: 1,
        relabel_held_base_force_n: force,
        ..Default::default()
    };
    let train = |force: f32| {
        train_policy(
            &demos,
            &cfg(force),
            |_| {},
            &mut ChaCha8Rng::seed_from_u64(1),
        )
        .map(|(c, _)| c)
    };
    let (plain, relabelled) = (train(0.0).unwrap(), train(1.0).unwrap());
    let recorded: f32 = demos.iter().map(|d| d.actions[0][0].abs()).sum::<f32>() / 4.0;
    assert!(recorded > 0.1, "the synthetic expert drives: {recorded}");
    for c in 0..3 {
        let last = demos.iter().map(|d| d.actions[39][c]).sum::<f32>() / (4.0 * 40.0);
        assert!(
            (relabelled.normalizer.mean[c] - last).abs() < 1e-4,
            "channel {c}: the mean is the last rows' share only, {} vs {last}",
            relabelled.normalizer.mean[c]
        );
    }
    assert!(plain.normalizer.mean[0].abs() > 5.0 * relabelled.normalizer.mean[0].abs());
    let note = &relabelled.info["relabel_held_base"];
    assert!(note.starts_with("156 of 156 ticks relabelled"), "{note}");
    assert!(!plain.info.contains_key("relabel_held_base"));
    assert_eq!(plain.normalizer.mean[3..], relabelled.normalizer.mean[3..]);
    // a force no fixture contact exceeds changes nothing
    let untouched = train(10.0).unwrap();
    assert_eq!(untouched.normalizer.mean, plain.normalizer.mean);
    for bad in [-1.0, f32::NAN, f32::INFINITY] {
        let err = train(bad).unwrap_err().to_string();
        assert!(err.contains("relabel_held_base_force_n"), "{bad}: {err}");
    }
    // off by default, and then absent from the serialised configuration
    let json = serde_json::to_string(&PolicyTrainConfig::default()).unwrap();
    assert!(!json.contains("relabel_held_base_force_n"), "{json}");
    assert!(serde_json::to_string(&cfg(1.0))
        .unwrap()
        .contains("\"relabel_held_base_force_n\":1.0"));
}

/// A guided-suffix rewrite request: 40 random reference rows with W = 0.5, a hard prefix of 3.
fn guided_rewrite_request() -> (Vec<f32>, SampleRequest) {
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let reference: Vec<f32> = (0..40 * M).map(|_| rng.gen_range(-1.0f32..1.0)).collect();
    let w: Vec<f32> = (0..50 * M)
        .map(|i| if i / M < 40 { 0.5 } else { 0.0 })
        .collect();
    let req = request(
        RequestKind::Rewrite {
            rule: RewriteRule::GuidedSuffix,
        },
        reference.clone(),
        40,
        3,
        w,
    );
    (reference, req)
}

#[test]
fn consensus_executes_the_medoid_of_its_draws_and_keeps_the_hard_prefix() {
    let cfg = small_config(proprio_dim());
    let ckpt = random_policy_ckpt(&[]);
    let obs = synthetic_demo(6, 1).observations.remove(0);
    let k = 4;
    let rt = |consensus_samples: usize| PolicyRuntimeConfig {
        detector_samples: 0,
        consensus_samples,
        ..Default::default()
    };
    let mut single = CheckVlaPolicy::new(ckpt.clone(), rt(1)).unwrap();
    let mut consensus = CheckVlaPolicy::new(ckpt, rt(k)).unwrap();
    let bank = empty_bank(&single);
    let req = request(RequestKind::Fresh, vec![], 0, 0, vec![0.0; 50 * M]);
    // candidate i is what a single draw gives from the stream after i earlier draws
    let candidates: Vec<Vec<f32>> = (0..k)
        .map(|i| {
            let mut rng = ChaCha8Rng::seed_from_u64(21);
            for _ in 0..i * 50 * M {
                let _: f32 =
                    rand_distr::Distribution::sample(&rand_distr::StandardNormal, &mut rng);
            }
            single
                .commit(&obs, &bank, &req, &mut rng)
                .unwrap()
                .as_slice()
                .to_vec()
        })
        .collect();
    let chosen = consensus
        .commit(&obs, &bank, &req, &mut ChaCha8Rng::seed_from_u64(21))
        .unwrap();
    // the medoid is taken in normalised units: compare against the normalised candidates
    let normalised: Vec<Vec<f32>> = candidates
        .iter()
        .map(|c| {
            let mut c = c.clone();
            consensus.normalizer().normalize(&mut c);
            c
        })
        .collect();
    let best = checkvla_policy::medoid(&normalised, cfg.horizon, M);
    assert_eq!(chosen.as_slice(), &candidates[best][..]);
    assert!(
        candidates.iter().any(|c| c != &candidates[best]),
        "draws differ"
    );
    // one draw: the consensus policy equals the single-draw policy
    let mut one = CheckVlaPolicy::new(random_policy_ckpt(&[]), rt(1)).unwrap();
    let a = one
        .commit(&obs, &bank, &req, &mut ChaCha8Rng::seed_from_u64(3))
        .unwrap();
    let b = single
        .commit(&obs, &bank, &req, &mut ChaCha8Rng::seed_from_u64(3))
        .unwrap();
    assert_eq!(a, b);
    // guided consensus keeps the executing prefix bit for bit
    let (reference, req) = guided_rewrite_request();
    let chunk = consensus
        .commit(&obs, &bank, &req, &mut ChaCha8Rng::seed_from_u64(4))
        .unwrap();
    for (a, r) in chunk.as_slice()[..3 * M].iter().zip(&reference) {
        assert_eq!(a.to_bits(), r.to_bits());
    }
}

#[test]
fn noise_scale_zero_gives_one_deterministic_chunk_and_one_is_the_default() {
    let ckpt = random_policy_ckpt(&[]);
    let obs = synthetic_demo(6, 1).observations.remove(0);
    let rt = |noise_scale: f32| PolicyRuntimeConfig {
        detector_samples: 0,
        consensus_samples: 2,
        noise_scale,
        ..Default::default()
    };
    let mut zero = CheckVlaPolicy::new(ckpt.clone(), rt(0.0)).unwrap();
    let bank = empty_bank(&zero);
    let req = request(RequestKind::Fresh, vec![], 0, 0, vec![0.0; 50 * M]);
    let chunk = |p: &mut CheckVlaPolicy, seed: u64| {
        p.commit(&obs, &bank, &req, &mut ChaCha8Rng::seed_from_u64(seed))
            .unwrap()
            .as_slice()
            .to_vec()
    };
    // zero noise: every draw integrates the flow from the origin, whatever the stream
    assert_eq!(chunk(&mut zero, 1), chunk(&mut zero, 2));
    let mut unit = CheckVlaPolicy::new(ckpt.clone(), rt(1.0)).unwrap();
    let mut default = CheckVlaPolicy::new(
        ckpt.clone(),
        PolicyRuntimeConfig {
            noise_scale: PolicyRuntimeConfig::default().noise_scale,
            ..rt(1.0)
        },
    )
    .unwrap();
    assert_eq!(chunk(&mut unit, 4), chunk(&mut default, 4));
    assert_ne!(chunk(&mut unit, 1), chunk(&mut unit, 2));
    // a half-scale draw differs from both
    let mut half = CheckVlaPolicy::new(ckpt, rt(0.5)).unwrap();
    let h = chunk(&mut half, 4);
    assert_ne!(h, chunk(&mut unit, 4));
    assert_ne!(h, chunk(&mut zero, 4));
}

#[test]
fn mobility_smoothing_averages_the_free_base_rows_and_leaves_the_rest_alone() {
    // the function itself: a one-tick spike on a base channel is spread over the window, the
    // arm channels and the rows before `from` are untouched, width 1 is the identity
    let (h, m) = (12, M);
    let mut chunk = vec![0.0f32; h * m];
    chunk[6 * m] = 1.0; // forward command spike at row 6
    chunk[6 * m + 3] = 1.0; // arm channel spike at the same row
    chunk[m + 1] = 0.5; // lateral command in the prefix rows
    let mut same = chunk.clone();
    checkvla_policy::smooth_mobility(&mut same, h, m, 1, 0);
    assert_eq!(same, chunk);
    let mut s = chunk.clone();
    checkvla_policy::smooth_mobility(&mut s, h, m, 5, 3);
    for row in 4..=8 {
        assert!((s[row * m] - 0.2).abs() < 1e-6, "row {row}: {}", s[row * m]);
    }
    assert_eq!(s[3 * m], 0.0);
    assert_eq!(s[9 * m], 0.0);
    assert_eq!(s[6 * m + 3], 1.0, "arm channels are not smoothed");
    assert_eq!(&s[..3 * m], &chunk[..3 * m], "rows before `from` stay");
    // the first free row averages over the prefix rows too: row 3 sees row 1's 0.5
    assert!((s[3 * m + 1] - 0.1).abs() < 1e-6, "{}", s[3 * m + 1]);
    // the total displacement over rows the window does not reach past is kept
    let total = |c: &[f32]| (0..h).map(|r| c[r * m]).sum::<f32>();
    assert!((total(&s) - total(&chunk)).abs() < 1e-6);

    // in the policy: the executing prefix stays bit for bit, the base commands change less
    // from tick to tick than without smoothing, the other channels are the same chunk
    let ckpt = random_policy_ckpt(&[]);
    let obs = synthetic_demo(6, 1).observations.remove(0);
    let rt = |w: usize| PolicyRuntimeConfig {
        detector_samples: 0,
        consensus_samples: 2,
        mobility_smoothing_ticks: w,
        ..Default::default()
    };
    let mut plain = CheckVlaPolicy::new(ckpt.clone(), rt(1)).unwrap();
    let mut smooth = CheckVlaPolicy::new(ckpt, rt(7)).unwrap();
    let bank = empty_bank(&plain);
    let (reference, req) = guided_rewrite_request();
    let a = plain
        .commit(&obs, &bank, &req, &mut ChaCha8Rng::seed_from_u64(4))
        .unwrap();
    let b = smooth
        .commit(&obs, &bank, &req, &mut ChaCha8Rng::seed_from_u64(4))
        .unwrap();
    let (a, b) = (a.as_slice(), b.as_slice());
    for (x, r) in b[..3 * M].iter().zip(&reference) {
        assert_eq!(x.to_bits(), r.to_bits());
    }
    let jitter = |c: &[f32]| -> f32 {
        (4..50)
            .map(|row| {
                (0..3)
                    .map(|ch| (c[row * M + ch] - c[(row - 1) * M + ch]).abs())
                    .sum::<f32>()
            })
            .sum()
    };
    assert!(
        jitter(b) < 0.5 * jitter(a),
        "{} vs {}",
        jitter(b),
        jitter(a)
    );
    for row in 0..50 {
        assert_eq!(
            &a[row * M + 3..(row + 1) * M],
            &b[row * M + 3..(row + 1) * M]
        );
    }
}

/// Sideways spread of the apple in [`entity_only_demo`], m: ±5 cm, the scale a reach must
/// resolve.
const APPLE_Y_SPREAD_M: f32 = 0.1;
/// Sideways end-effector command per metre of the apple's sideways position.
const APPLE_Y_GAIN: f32 = 16.0;

/// A demonstration whose action depends only on where the "apple" entity is: the proprio
/// vector carries nothing about it (one swinging joint), a "cup" distractor sits elsewhere,
/// and the apple's place in the entity list is random. The apple stays put in the base
/// frame, so the whole chunk is the same function of its position: the sideways command is
/// `APPLE_Y_GAIN` times the apple's sideways position (centimetres matter).
fn entity_only_demo(seed: u64, t_len: usize) -> Trajectory {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let p: [f32; 3] = [
        rng.gen_range(0.3..1.0),
        APPLE_Y_SPREAD_M * rng.gen_range(-0.5..0.5),
        rng.gen_range(0.6..1.0),
    ];
    let cup = [rng.gen_range(0.3..1.0), rng.gen_range(-0.5..0.5), 0.9];
    let apple_first = rng.gen_bool(0.5);
    let mut observations = Vec::new();
    let mut actions = Vec::new();
    for t in 0..t_len {
        let mut a = vec![0.0f32; M];
        a[4] = (APPLE_Y_GAIN * p[1]).clamp(-1.0, 1.0);
        a[3] = (2.0 * (p[0] - 0.65)).clamp(-1.0, 1.0);
        let entities = if apple_first {
            vec![entity("apple", p), entity("cup", cup)]
        } else {
            vec![entity("cup", cup), entity("apple", p)]
        };
        observations.push(Observation {
            tick: t as u64,
            proprio: Proprio {
                arm_q: vec![0.3 * (t as f32 * std::f32::consts::TAU / 16.0).sin()],
                ..Default::default()
            },
            entities,
            instruction: "pick the apple".into(),
            subtask: "pick up the apple".into(),
            head_depth: None,
            wrist_depth: None,
            range_scan: None,
        });
        actions.push(a);
    }
    Trajectory::successful("synthetic-entity", seed, seed, observations, actions)
}

/// The entity path works end to end: a policy learns a command that only an entity token's
/// position carries, on held-out scenes, and moving the entity by 1 cm moves the command by
/// what the label's gain says (a policy that memorised its demonstrations would not follow).
#[test]
fn the_policy_reads_an_entity_position_that_only_the_entity_tokens_carry() {
    let demos: Vec<Trajectory> = (0..48).map(|s| entity_only_demo(300 + s, 20)).collect();
    let held_out: Vec<Trajectory> = (0..16).map(|s| entity_only_demo(700 + s, 20)).collect();
    let cfg = PolicyTrainConfig {
        model: small_config(0),
        steps: 800,
        batch_size: 16,
        refresh_every_steps: 400,
        warmup_steps: 30,
        optimizer: test_optimizer(),
        threads: 2,
        ..Default::default()
    };
    let (ckpt, hist) =
        train_policy(&demos, &cfg, |_| {}, &mut ChaCha8Rng::seed_from_u64(5)).unwrap();
    let mut policy = CheckVlaPolicy::new(ckpt, PolicyRuntimeConfig::default()).unwrap();
    let bank = checkvla_policy::BankTokens::empty();
    let mut first = |o: &Observation| -> f64 {
        let mut rng = ChaCha8Rng::seed_from_u64(o.tick);
        let a = policy
            .sample(o, &bank, &ChunkRequest::unguided(10), 0, &mut rng)
            .unwrap()
            .actions;
        (0..10).map(|h| a[h * M + 4] as f64).sum::<f64>() / 10.0
    };
    let (mut err, mut spread, mut gains) = (0.0, 0.0, Vec::new());
    for d in &held_out {
        let o = &d.observations[5];
        let want = d.actions[5][4] as f64;
        let got = first(o);
        err += (got - want).powi(2);
        spread += want.powi(2);
        let i = o
            .entities
            .iter()
            .position(|e| e.category == "apple")
            .unwrap();
        let mut moved = o.clone();
        const MOVE_M: f32 = 0.01;
        moved.entities[i].p_in_base[1] += MOVE_M;
        if want.abs() < 0.6 {
            gains.push((first(&moved) - got) / (APPLE_Y_GAIN * MOVE_M) as f64);
        }
    }
    gains.sort_by(f64::total_cmp);
    let gain = gains[gains.len() / 2];
    eprintln!(
        "loss {:.3} -> {:.3}; held-out RMS {:.3} against the target's spread {:.3}; median gain {gain:+.2} over {}",
        hist.loss[..20].iter().sum::<f64>() / 20.0,
        hist.loss[hist.len() - 20..].iter().sum::<f64>() / 20.0,
        (err / held_out.len() as f64).sqrt(),
        (spread / held_out.len() as f64).sqrt(),
        gains.len()
    );
    assert!(
        err < 0.25 * spread,
        "held-out error {err:.3} against spread {spread:.3}"
    );
    assert!(
        gain > 0.5,
        "moving the apple should move the action: gain {gain:.2}"
    );
}

#[test]
fn scene_guidance_needs_a_checkpoint_trained_with_scene_dropout() {
    let rt = |w: f32| PolicyRuntimeConfig {
        detector_samples: 0,
        scene_guidance: w,
        ..Default::default()
    };
    let plain = random_policy_ckpt(&[]);
    let msg = CheckVlaPolicy::new(plain.clone(), rt(2.0))
        .err()
        .expect("a scene guidance other than 1 on a checkpoint without scene dropout")
        .to_string();
    assert!(
        msg.contains("scene_guidance") && msg.contains("scene_dropout"),
        "{msg}"
    );
    for bad in [f32::NAN, -1.0] {
        let mut c = plain.clone();
        c.config.scene_dropout = 0.2;
        assert!(CheckVlaPolicy::new(c, rt(bad)).is_err(), "scale {bad}");
    }
    // 1 is off, whatever the checkpoint
    assert!(CheckVlaPolicy::new(plain, rt(1.0)).is_ok());
}

#[test]
fn scene_guidance_zero_samples_the_scene_free_flow_and_one_is_the_plain_policy() {
    // any weights: at w = 0 the field is the scene-free branch alone, so moving the entities
    // leaves the chunk bit for bit; at w = 1 it is the policy's own field, bit for bit, and
    // the entities matter; w = 2 extrapolates beyond it
    let mut ckpt = random_policy_ckpt(&[]);
    ckpt.config.scene_dropout = 0.2;
    // the initialisation zeroes the blocks' residual gates, so the prefix would not reach the
    // velocity at all: perturb every weight so that it does
    let mut noise = ChaCha8Rng::seed_from_u64(77);
    for v in ckpt.store.values_mut() {
        *v += noise.gen_range(-0.05f32..0.05);
    }
    let rt = |w: f32, k: usize| PolicyRuntimeConfig {
        detector_samples: 0,
        consensus_samples: k,
        scene_guidance: w,
        ..Default::default()
    };
    let obs = synthetic_demo(6, 1).observations.remove(0);
    let mut moved = obs.clone();
    for e in &mut moved.entities {
        e.p_in_base[0] += 0.3;
        e.p_in_base[1] -= 0.2;
    }
    for k in [1, 3] {
        let mut zero = CheckVlaPolicy::new(ckpt.clone(), rt(0.0, k)).unwrap();
        let mut one = CheckVlaPolicy::new(ckpt.clone(), rt(1.0, k)).unwrap();
        let mut two = CheckVlaPolicy::new(ckpt.clone(), rt(2.0, k)).unwrap();
        let mut plain = CheckVlaPolicy::new(
            PolicyCheckpoint {
                config: PolicyConfig {
                    scene_dropout: 0.0,
                    ..ckpt.config.clone()
                },
                ..ckpt.clone()
            },
            rt(1.0, k),
        )
        .unwrap();
        let bank = empty_bank(&zero);
        let req = request(RequestKind::Fresh, vec![], 0, 0, vec![0.0; 50 * M]);
        let chunk = |p: &mut CheckVlaPolicy, o: &Observation| {
            p.commit(o, &bank, &req, &mut ChaCha8Rng::seed_from_u64(5))
                .unwrap()
                .as_slice()
                .to_vec()
        };
        assert_eq!(chunk(&mut zero, &obs), chunk(&mut zero, &moved), "K = {k}");
        let c1 = chunk(&mut one, &obs);
        assert_eq!(c1, chunk(&mut plain, &obs), "K = {k}");
        assert_ne!(c1, chunk(&mut one, &moved), "K = {k}");
        assert_ne!(c1, chunk(&mut zero, &obs), "K = {k}");
        assert_ne!(c1, chunk(&mut two, &obs), "K = {k}");
    }
}

#[test]
fn a_policy_trained_with_scene_dropout_learns_and_its_scene_matters_more_under_guidance() {
    // the apple's position decides the expert's action; the proprio copy of it is removed,
    // so only the entity carries it
    let demo = |seed| {
        let mut d = synthetic_demo(seed, 40);
        for o in &mut d.observations {
            o.proprio.arm_q[..3].fill(0.0);
        }
        d
    };
    let demos: Vec<Trajectory> = (200..216).map(demo).collect();
    let cfg = PolicyTrainConfig {
        model: PolicyConfig {
            scene_dropout: 0.3,
            ..tiny_model()
        },
        ..short_training(400, 12, 200, 20)
    };
    let (ckpt, hist) =
        train_policy(&demos, &cfg, |_| {}, &mut ChaCha8Rng::seed_from_u64(3)).unwrap();
    let (head, tail) = loss_at_both_ends(&hist.loss);
    assert!(
        tail < 0.7 * head,
        "flow loss should fall: {head:.3} -> {tail:.3}"
    );
    assert_eq!(ckpt.config.scene_dropout, 0.3, "the checkpoint records it");
    // how far the first action moves when the apple moves, with and without guidance
    let rt = |w: f32| PolicyRuntimeConfig {
        detector_samples: 0,
        noise_scale: 0.0,
        scene_guidance: w,
        ..Default::default()
    };
    let spread = |w: f32| -> f64 {
        let mut p = CheckVlaPolicy::new(ckpt.clone(), rt(w)).unwrap();
        let bank = empty_bank(&p);
        let req = request(RequestKind::Fresh, vec![], 0, 0, vec![0.0; 50 * M]);
        let firsts: Vec<Vec<f32>> = (300..308)
            .map(|s| {
                let o = demo(s).observations.remove(0);
                p.commit(&o, &bank, &req, &mut ChaCha8Rng::seed_from_u64(1))
                    .unwrap()
                    .as_slice()[..M]
                    .to_vec()
            })
            .collect();
        let mean: Vec<f64> = (0..M)
            .map(|c| firsts.iter().map(|f| f[c] as f64).sum::<f64>() / firsts.len() as f64)
            .collect();
        firsts
            .iter()
            .map(|f| (0..M).map(|c| (f[c] as f64 - mean[c]).powi(2)).sum::<f64>())
            .sum::<f64>()
    };
    let (s0, s1, s2) = (spread(0.0), spread(1.0), spread(2.0));
    eprintln!("spread of the first action over 8 scenes: w=0 {s0:.4}, w=1 {s1:.4}, w=2 {s2:.4}");
    assert!(
        s0 < 1e-9,
        "without the scene the chunk cannot follow it: {s0}"
    );
    assert!(
        s1 > s0 && s2 > s1,
        "guidance strengthens the scene's effect: {s1} -> {s2}"
    );
}
