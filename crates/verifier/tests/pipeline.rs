//! A tiny end-to-end run on the synthetic point-mass world: train φ, Ψ (and its controls), fit
//! span statistics, train R, then check that learning happened and that the monitor behaves
//! (causality, snapshot/restore, exact alarm semantics, invalidation). Trained once per binary.

use std::sync::{Arc, OnceLock};

use checkvla_control::{Chunk, ChunkSwitch, Monitor, MonitorContext};
use checkvla_obs::{action, Trajectory};
use checkvla_verifier::monitor::{CheckVlaMonitor, MonitorModels, MonitorVariant, Trigger};
use checkvla_verifier::synthetic::{dataset, SyntheticConfig, SyntheticKind};
use checkvla_verifier::*;

struct Fixture {
    enc_report: TrainReport,
    full: Arc<MonitorModels>,
    eval_full: RolloutEval,
    eval_shuffled: RolloutEval,
    eval_obs_only: RolloutEval,
    test_nominal: Vec<Trajectory>,
    test_kick: Vec<Trajectory>,
    calib_pool: Vec<Trajectory>,
    timings: Vec<(String, f64)>,
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(build)
}

fn build() -> Fixture {
    use SyntheticKind::*;
    let cfg = SyntheticConfig::default();
    let train_nominal = dataset(&cfg, &[(Nominal, 100)], 1_000);
    let heldout = dataset(&cfg, &[(Nominal, 40)], 2_000);
    let risk_train = dataset(
        &cfg,
        &[(Nominal, 60), (Slip, 30), (Kick, 30), (Benign, 15)],
        3_000,
    );
    let test_nominal = dataset(&cfg, &[(Nominal, 30)], 4_000);
    let test_kick = dataset(&cfg, &[(Kick, 30)], 5_000);
    let calib_pool = dataset(&cfg, &[(Nominal, 60)], 6_000);
    let mut timings = Vec::new();
    let mut quiet = |_: &Progress<'_>| {};

    let t = std::time::Instant::now();
    let (encoder, enc_report) =
        train_encoder(&train_nominal, &EncoderTrainConfig::tiny(), &mut quiet).unwrap();
    timings.push(("encoder".to_string(), t.elapsed().as_secs_f64()));

    let wm_cfg = WorldModelTrainConfig::tiny();
    let t = std::time::Instant::now();
    let (wm, _) = train_world_model(&train_nominal, &encoder, &wm_cfg, &mut quiet).unwrap();
    timings.push(("world model".to_string(), t.elapsed().as_secs_f64()));
    let shuffled_cfg = WorldModelTrainConfig {
        shuffle_actions: MonitorVariant::ActionShuffled.shuffle_actions(),
        ..wm_cfg.clone()
    };
    let (wm_shuffled, _) =
        train_world_model(&train_nominal, &encoder, &shuffled_cfg, &mut quiet).unwrap();
    let obs_cfg = WorldModelTrainConfig {
        model: MonitorVariant::ObservationOnly.world_model_config(&wm_cfg.model),
        ..wm_cfg.clone()
    };
    let (wm_obs, _) = train_world_model(&train_nominal, &encoder, &obs_cfg, &mut quiet).unwrap();

    let eval_full = evaluate_world_model(&encoder, &wm, &test_nominal).unwrap();
    let eval_shuffled = evaluate_world_model(&encoder, &wm_shuffled, &test_nominal).unwrap();
    let eval_obs_only = evaluate_world_model(&encoder, &wm_obs, &test_nominal).unwrap();

    let mut models = MonitorModels {
        encoder,
        world_model: wm,
        span_stats: None,
        risk_head: None,
        verifier: VerifierConfig::default(),
        chunk_len: cfg.chunk_len,
        variant: MonitorVariant::Full,
    };
    let t = std::time::Instant::now();
    models.span_stats = Some(fit_span_stats(&models, &heldout).unwrap());
    timings.push(("span stats".to_string(), t.elapsed().as_secs_f64()));
    let rcfg = RiskTrainConfig::tiny();
    let t = std::time::Instant::now();
    let episodes = risk_episodes(&models, &risk_train, None, &rcfg.onset).unwrap();
    timings.push(("risk episodes".to_string(), t.elapsed().as_secs_f64()));
    let t = std::time::Instant::now();
    let (head, _) = train_risk_head(&episodes, &rcfg, &mut quiet).unwrap();
    timings.push(("risk head".to_string(), t.elapsed().as_secs_f64()));
    models.risk_head = Some(head);
    Fixture {
        enc_report,
        full: Arc::new(models),
        eval_full,
        eval_shuffled,
        eval_obs_only,
        test_nominal,
        test_kick,
        calib_pool,
        timings,
    }
}

fn risks(models: &Arc<MonitorModels>, t: &Trajectory) -> Vec<f64> {
    let mut m = CheckVlaMonitor::new(models.clone(), Trigger::Shadow).unwrap();
    m.replay(t, None)
        .unwrap()
        .iter()
        .map(|s| s.risk as f64)
        .collect()
}

#[test]
fn encoder_training_reduces_the_reconstruction_loss() {
    let f = fixture();
    let first = f.enc_report.stage_mean("encoder", true, 20).unwrap();
    let last = f.enc_report.stage_mean("encoder", false, 20).unwrap();
    eprintln!(
        "encoder loss {first:.4} -> {last:.4}; timings {:?}",
        f.timings
    );
    assert!(last < 0.5 * first, "{first} -> {last}");
}

#[test]
fn world_model_beats_the_copy_last_feature_predictor_on_held_out_nominal_rollouts() {
    let f = fixture();
    eprintln!(
        "full {:?}\nshuffled {:?}\nobs-only {:?}",
        f.eval_full, f.eval_shuffled, f.eval_obs_only
    );
    assert!(
        f.eval_full.model_mse < 0.8 * f.eval_full.copy_last_mse,
        "{:?}",
        f.eval_full
    );
    assert!(
        f.eval_full.model_cosine < f.eval_full.copy_last_cosine,
        "{:?}",
        f.eval_full
    );
}

#[test]
fn action_conditioned_world_model_beats_the_action_shuffled_and_observation_only_ones() {
    let f = fixture();
    assert!(
        f.eval_full.model_mse < 0.8 * f.eval_shuffled.model_mse,
        "{:?} vs {:?}",
        f.eval_full,
        f.eval_shuffled
    );
    assert!(
        f.eval_full.model_mse < 0.8 * f.eval_obs_only.model_mse,
        "{:?} vs {:?}",
        f.eval_full,
        f.eval_obs_only
    );
}

#[test]
fn risk_head_separates_perturbed_from_nominal_windows_on_held_out_episodes() {
    let f = fixture();
    let rule = OnsetRule::default();
    let delta = rule.window_ticks as usize;
    let mut pos = Vec::new();
    let mut neg = Vec::new();
    for (kick, nominal) in f.test_kick.iter().zip(&f.test_nominal) {
        let on = rule.label(kick).onset.unwrap();
        let end = (on + delta + 1).min(kick.failure_tick.unwrap() as usize);
        let rk = risks(&f.full, kick);
        let rn = risks(&f.full, nominal);
        pos.push(rk[on..end].iter().copied().fold(0.0, f64::max));
        // the same window of a nominal episode
        neg.push(
            rn[on..end.min(rn.len())]
                .iter()
                .copied()
                .fold(0.0, f64::max),
        );
    }
    let a = auroc(&pos, &neg);
    eprintln!("held-out window AUROC {a:.3}");
    assert!(a > 0.75, "AUROC {a}");
}

fn ctx(tick: u64, h: usize, sw: u64) -> MonitorContext<'static> {
    MonitorContext {
        tick,
        chunk_position: h,
        chunk_len: 16,
        ticks_since_switch: sw,
        memory_summary: &[],
        rewrite_in_flight: false,
    }
}

fn chunk_of(t: &Trajectory, start: usize, h: usize) -> Chunk {
    let mut v = Vec::new();
    for i in 0..h {
        let a = t
            .actions
            .get(start + i)
            .cloned()
            .unwrap_or(vec![0.0; action::DIM]);
        v.extend_from_slice(&a);
    }
    Chunk::new(h, action::DIM, v).unwrap()
}

/// Runs the monitor through the `Monitor` trait over ticks `0..n` with chunks every H.
fn run_trait(
    m: &mut CheckVlaMonitor,
    t: &Trajectory,
    n: usize,
) -> Vec<checkvla_control::MonitorOutput> {
    let h = 16;
    m.reset(0).unwrap();
    let mut out = Vec::new();
    for tick in 0..n {
        if tick % h == 0 {
            let c = chunk_of(t, tick, h);
            m.on_commit(&ChunkSwitch {
                chunk: &c,
                origin_tick: tick as u64,
                first_position: 0,
                effective_tick: tick as u64,
            })
            .unwrap();
        }
        out.push(
            m.observe(
                &t.observations[tick],
                &ctx(tick as u64, tick % h, (tick % h) as u64),
            )
            .unwrap(),
        );
    }
    out
}

#[test]
fn monitor_risk_at_t_does_not_change_when_future_observations_change() {
    let f = fixture();
    let a = &f.test_nominal[0];
    let mut b = a.clone();
    let cut = 30;
    for o in &mut b.observations[cut..] {
        for e in &mut o.entities {
            e.p_in_base[0] += 0.5;
        }
    }
    let ra = risks(&f.full, a);
    let rb = risks(&f.full, &b);
    assert_eq!(ra[..cut], rb[..cut]);
    assert!(ra[cut..] != rb[cut..], "the change after the cut is seen");
}

#[test]
fn monitor_snapshot_and_restore_reproduce_the_outputs() {
    let f = fixture();
    let t = &f.test_kick[0];
    let mut m = CheckVlaMonitor::new(f.full.clone(), Trigger::Shadow).unwrap();
    let full = run_trait(&mut m, t, 48);
    // replay to tick 20, snapshot, continue, then restore and continue again
    let mut m2 = CheckVlaMonitor::new(f.full.clone(), Trigger::Shadow).unwrap();
    let head = run_trait(&mut m2, t, 21);
    assert_eq!(head[..], full[..21]);
    let snap = m2.snapshot();
    let cont = |m: &mut CheckVlaMonitor| {
        (21..48)
            .map(|tick| {
                if tick % 16 == 0 {
                    let c = chunk_of(t, tick, 16);
                    m.on_commit(&ChunkSwitch {
                        chunk: &c,
                        origin_tick: tick as u64,
                        first_position: 0,
                        effective_tick: tick as u64,
                    })
                    .unwrap();
                }
                m.observe(
                    &t.observations[tick],
                    &ctx(tick as u64, tick % 16, (tick % 16) as u64),
                )
                .unwrap()
            })
            .collect::<Vec<_>>()
    };
    let first = cont(&mut m2);
    // a different branch from the same snapshot in between
    m2.restore(&snap);
    let other = &f.test_nominal[1];
    for tick in 21..30 {
        m2.observe(
            &other.observations[tick],
            &ctx(tick as u64, tick % 16, (tick % 16) as u64),
        )
        .unwrap();
    }
    m2.restore(&snap);
    let second = cont(&mut m2);
    assert_eq!(first, second);
    assert_eq!(first[..], full[21..]);
}

#[test]
fn trait_driven_monitor_matches_offline_replay_and_retrieves_span_one() {
    let f = fixture();
    let t = &f.test_nominal[2];
    let mut m = CheckVlaMonitor::new(f.full.clone(), Trigger::Shadow).unwrap();
    let online = run_trait(&mut m, t, 64);
    let offline = m.replay(t, None).unwrap();
    for (a, b) in online.iter().zip(&offline) {
        assert_eq!(a.risk, b.risk);
    }
    assert_eq!(online[0].span_ticks, None);
    assert!(online[1..].iter().all(|o| o.span_ticks == Some(1)));
}

#[test]
fn conformal_alarms_in_the_monitor_are_exactly_the_calibration_decisions() {
    let f = fixture();
    let (fit, cal) = f.calib_pool.split_at(30);
    let fit_r: Vec<Vec<f64>> = fit.iter().map(|t| risks(&f.full, t)).collect();
    let cal_r: Vec<Vec<f64>> = cal.iter().map(|t| risks(&f.full, t)).collect();
    let profile = RiskProfile::fit(&fit_r, 1e-3, 20).unwrap();
    let prov = f.full.provenance().into_iter().collect();
    let calib = calibrate(profile, &cal_r, 0.1, prov).unwrap();
    assert!(!calib.quantile.infinite);
    let mut alarms = 0;
    for t in f.test_kick.iter().chain(&f.test_nominal) {
        let r = risks(&f.full, t);
        let mut m =
            CheckVlaMonitor::new(f.full.clone(), Trigger::Conformal(calib.clone())).unwrap();
        let steps = m.replay(t, None).unwrap();
        for (i, s) in steps.iter().enumerate() {
            assert_eq!(s.risk as f64, r[i]);
            assert_eq!(s.alarm, calib.is_alarm(i, r[i]));
        }
        alarms += steps.iter().any(|s| s.alarm) as usize;
        // the f32 output agrees with the exact decision at every step
        let mut m =
            CheckVlaMonitor::new(f.full.clone(), Trigger::Conformal(calib.clone())).unwrap();
        for o in run_trait(&mut m, t, 64).iter().enumerate() {
            assert_eq!(o.1.alarm(), calib.is_alarm(o.0, r[o.0]));
        }
    }
    assert!(alarms > 0, "kicks trigger some alarms");
}

#[test]
fn a_deployed_rewrite_invalidates_superseded_predictions_and_the_next_observation_re_anchors() {
    let f = fixture();
    let t = &f.test_nominal[3];
    let mut m = CheckVlaMonitor::new(f.full.clone(), Trigger::Shadow).unwrap();
    run_trait(&mut m, t, 10);
    // trigger at 7, d_eff = 3: the replacement deploys at tick 10 with positions 3.. of a
    // chunk whose origin is 7; predictions for targets > 10 from anchors ≤ 9 are superseded
    let c = chunk_of(&f.test_nominal[4], 7, 16);
    m.on_rewrite_deployed(&ChunkSwitch {
        chunk: &c,
        origin_tick: 7,
        first_position: 3,
        effective_tick: 10,
    })
    .unwrap();
    let o10 = m.observe(&t.observations[10], &ctx(10, 3, 0)).unwrap();
    assert_eq!(
        o10.span_ticks,
        Some(1),
        "target 10 used only executed actions and stays valid"
    );
    let o11 = m.observe(&t.observations[11], &ctx(11, 4, 1)).unwrap();
    assert_eq!(
        o11.span_ticks,
        Some(1),
        "re-anchored at 10 on the new actions"
    );
    // skipping an observation: the span grows
    let o13 = m.observe(&t.observations[13], &ctx(13, 6, 3)).unwrap();
    assert_eq!(o13.span_ticks, Some(2));
    // a chunk switch whose ticks do not add up is an error, not a panic
    assert!(m
        .on_rewrite_deployed(&ChunkSwitch {
            chunk: &c,
            origin_tick: 7,
            first_position: 3,
            effective_tick: 12
        })
        .is_err());
}

#[test]
fn control_variants_run_through_the_same_monitor_code_path() {
    let f = fixture();
    let t = &f.test_kick[1];
    // no rolling re-anchor: one rollout per chunk, spans grow within the chunk
    let mut base = (*f.full).clone();
    base.variant = MonitorVariant::NoReanchor;
    base.span_stats = None;
    base.risk_head = None;
    let stats = fit_span_stats(&base, &f.test_nominal[..10]).unwrap();
    assert_eq!(stats.k, 16);
    base.span_stats = Some(stats);
    let mut m = CheckVlaMonitor::new(Arc::new(base), Trigger::Shadow).unwrap();
    let steps = m.replay(t, None).unwrap();
    assert_eq!(steps[5].span, Some(5));
    assert_eq!(steps[17].span, Some(1));
    // instantaneous score: w = 1
    let rc = MonitorVariant::Instantaneous.risk_head_config(&RiskHeadConfig::tiny());
    assert_eq!(rc.window, 1);
    // constant threshold baseline
    let val: Vec<Vec<f64>> = f.test_nominal.iter().map(|t| risks(&f.full, t)).collect();
    let ct = tune_constant_threshold(&val, 0.1).unwrap();
    let mut m = CheckVlaMonitor::new(f.full.clone(), Trigger::Constant(ct.clone())).unwrap();
    for (s, r) in m.replay(t, None).unwrap().iter().zip(risks(&f.full, t)) {
        assert_eq!(s.alarm, ct.is_alarm(r));
    }
}
