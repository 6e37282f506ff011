//! Execution-semantics tests of the loop on the toy env (names read as sentences).
#![allow(clippy::needless_range_loop)] // ticks index two aligned sequences

use checkvla_control::toy::{
    MonitorCall, ResidualMonitor, ScriptedMonitor, ToyEnv, ToyEnvConfig, ToyObs, ToyPerturbation,
    ToyPolicy,
};
use checkvla_control::{
    BranchAction, BranchSpec, Chunk, ControlConfig, EpisodeOutcome, EpisodeRecord, ExecutionMode,
    LatencyModel, LoopEvent, Monitor, RequestKind, RewriteCause, RewriteRule, RunOptions, Runner,
    SuppressionReason, TriggerAction, VecSink,
};
use checkvla_memory::MemoryConfig;

const H: usize = 50;

fn memory() -> MemoryConfig {
    MemoryConfig {
        tokens_per_keyframe: 2,
        ..MemoryConfig::default()
    }
}

fn endless() -> ToyEnvConfig {
    ToyEnvConfig {
        horizon_ticks: 10_000,
        success_enabled: false,
        ..ToyEnvConfig::default()
    }
}

fn perturbed() -> ToyEnvConfig {
    ToyEnvConfig {
        horizon_ticks: 300,
        perturbation: Some(ToyPerturbation {
            tick: 15,
            base_offset: [0.4, -0.2],
        }),
        ..ToyEnvConfig::default()
    }
}

struct Run<M: Monitor<ToyObs>> {
    record: EpisodeRecord,
    policy: ToyPolicy,
    monitor: M,
    events: Vec<LoopEvent>,
}

fn run_with<M: Monitor<ToyObs>>(
    mode: ExecutionMode,
    cfg: ControlConfig,
    env_cfg: ToyEnvConfig,
    monitor: M,
    seed: u64,
    max_ticks: u64,
) -> Run<M> {
    run_overlap(mode, cfg, env_cfg, monitor, seed, max_ticks, true)
}

fn run_overlap<M: Monitor<ToyObs>>(
    mode: ExecutionMode,
    cfg: ControlConfig,
    env_cfg: ToyEnvConfig,
    mut monitor: M,
    seed: u64,
    max_ticks: u64,
    overlap: bool,
) -> Run<M> {
    let mut env = ToyEnv::new(env_cfg);
    let mut policy = ToyPolicy::new(2);
    let mut sink = VecSink::default();
    let opts = RunOptions {
        seed,
        mode,
        max_ticks,
        trace: true,
        capture_first_trigger: false,
    };
    let EpisodeOutcome { record, .. } = {
        let mut runner = Runner::new(
            &mut env,
            &mut policy,
            &mut monitor,
            &mut sink,
            cfg,
            memory(),
        )
        .unwrap();
        runner.set_overlap_monitor(overlap);
        runner.run(&opts).unwrap()
    };
    Run {
        record,
        policy,
        monitor,
        events: sink.0,
    }
}

fn scripted(
    alarms: impl IntoIterator<Item = u64>,
    cfg: ControlConfig,
    ticks: u64,
) -> Run<ScriptedMonitor> {
    run_with(
        ExecutionMode::CheckVla,
        cfg,
        endless(),
        ScriptedMonitor::new(alarms, 5.0),
        7,
        ticks,
    )
}

fn actions(r: &EpisodeRecord) -> Vec<Vec<f32>> {
    r.trace
        .as_ref()
        .unwrap()
        .iter()
        .map(|t| t.action.clone())
        .collect()
}

fn committed(events: &[LoopEvent], at_tick: u64) -> Chunk {
    events
        .iter()
        .find_map(|e| match e {
            LoopEvent::ChunkCommitted { tick, chunk, .. } if *tick == at_tick => {
                Some(chunk.clone())
            }
            _ => None,
        })
        .expect("no commit at that tick")
}

fn deployed(events: &[LoopEvent]) -> Vec<(u64, u64, Chunk)> {
    events
        .iter()
        .filter_map(|e| match e {
            LoopEvent::RewriteDeployed {
                tick,
                trigger_tick,
                chunk,
                ..
            } => Some((*tick, *trigger_tick, chunk.clone())),
            _ => None,
        })
        .collect()
}

#[test]
fn while_a_rewrite_is_in_flight_the_executed_actions_are_the_old_chunks() {
    let run = scripted([20], ControlConfig::default(), 80);
    let old = committed(&run.events, 0);
    let (deploy_tick, trigger_tick, new) = deployed(&run.events).remove(0);
    assert_eq!((trigger_tick, deploy_tick), (20, 23));
    let acts = actions(&run.record);
    for t in 20..23 {
        assert_eq!(
            acts[t],
            old.row(t).unwrap(),
            "tick {t} must execute the old chunk"
        );
    }
    for t in 23..70 {
        assert_eq!(
            acts[t],
            new.row(t - 20).unwrap(),
            "tick {t} must execute the new chunk"
        );
    }
    assert_ne!(
        old.row(23).unwrap(),
        new.row(3).unwrap(),
        "the suffix was rewritten"
    );
    // The hard prefix of the replacement equals the executing prefix.
    for h in 0..3 {
        assert_eq!(new.row(h).unwrap(), old.row(20 + h).unwrap());
    }
}

#[test]
fn deployment_happens_exactly_d_lat_ticks_after_the_trigger() {
    for d_lat in [0u32, 1, 3, 5, 10] {
        let cfg = ControlConfig {
            d_lat_ticks: d_lat,
            ..ControlConfig::default()
        };
        let run = scripted([20], cfg, 80);
        let r = &run.record.rewrites[0];
        assert_eq!(
            (r.trigger_tick, r.deploy_tick, r.d_eff_ticks),
            (20, 20 + u64::from(d_lat), d_lat)
        );
        assert!(run.monitor.calls.contains(&MonitorCall::Deployed {
            effective_tick: 20 + u64::from(d_lat),
            origin_tick: 20,
            first_position: d_lat as usize,
        }));
        let trace = run.record.trace.as_ref().unwrap();
        let switch = trace.iter().position(|t| t.chunk_seq == 2).unwrap();
        assert_eq!(switch as u64, 20 + u64::from(d_lat), "d_lat {d_lat}");
        assert_eq!(trace[switch].chunk_position, d_lat as usize);
    }
}

#[test]
fn an_overrun_deploys_at_d_eff_and_discards_replacement_positions_d_lat_to_d_eff() {
    let cfg = ControlConfig {
        latency: LatencyModel::Overrun {
            probability: 1.0,
            max_extra_ticks: 4,
        },
        ..ControlConfig::default()
    };
    let run = scripted([20], cfg, 80);
    let r = &run.record.rewrites[0];
    assert!(r.d_eff_ticks > 3 && r.d_eff_ticks <= 7);
    let d_eff = r.d_eff_ticks as usize;
    assert_eq!(r.deploy_tick, 20 + d_eff as u64);
    let req = run
        .policy
        .requests
        .iter()
        .find(|q| matches!(q.kind, RequestKind::Rewrite { .. }))
        .unwrap();
    assert_eq!(req.prefix_len, 3, "the clamp uses the scheduled d_lat");
    let old = committed(&run.events, 0);
    let (_, _, new) = deployed(&run.events).remove(0);
    let acts = actions(&run.record);
    for h in 0..d_eff {
        assert_eq!(
            acts[20 + h],
            old.row(20 + h).unwrap(),
            "elapsed tick {h} runs the old chunk"
        );
    }
    for h in 3..d_eff {
        assert_ne!(new.row(h).unwrap(), old.row(20 + h).unwrap());
    }
    assert_eq!(acts[20 + d_eff], new.row(d_eff).unwrap());
    let jump = r.switch_jump.unwrap();
    let expect: f32 = new
        .row(d_eff)
        .unwrap()
        .iter()
        .zip(old.row(20 + d_eff).unwrap())
        .map(|(a, b)| (a - b) * (a - b))
        .sum::<f32>()
        .sqrt();
    assert!((jump - expect).abs() < 1e-6);
}

#[test]
fn no_trigger_fires_while_a_rewrite_is_in_flight_or_within_s_min_ticks_after_deployment() {
    let run = scripted(20..=60, ControlConfig::default(), 100);
    let fired: Vec<u64> = run
        .record
        .triggers
        .iter()
        .filter(|t| t.action == TriggerAction::RewriteStarted)
        .map(|t| t.tick)
        .collect();
    assert_eq!(fired, vec![20, 31, 42, 53]);
    let reasons = |reason| -> Vec<u64> {
        run.record
            .suppressed_alarms
            .iter()
            .filter(|a| a.reason == reason && a.tick < 31)
            .map(|a| a.tick)
            .collect()
    };
    assert_eq!(reasons(SuppressionReason::InFlight), vec![21, 22]);
    assert_eq!(
        reasons(SuppressionReason::Cooldown),
        (23..31).collect::<Vec<_>>()
    );
    for w in run.record.rewrites.windows(2) {
        assert!(w[1].trigger_tick >= w[0].deploy_tick + 8);
    }
    assert!(run.record.realarm_within(20));
}

#[test]
fn a_trigger_too_close_to_the_chunk_end_is_skipped_by_the_empty_suffix_rule() {
    let run = scripted([47], ControlConfig::default(), 80);
    assert_eq!(
        run.record.triggers[0].action,
        TriggerAction::SkippedEmptySuffix
    );
    assert!(run.record.rewrites.is_empty());
    let run = scripted([46], ControlConfig::default(), 80);
    assert_eq!(run.record.rewrites[0].deploy_tick, 49);
}

#[test]
fn an_overrun_past_the_chunk_end_abandons_the_rewrite_for_the_regular_boundary() {
    let cfg = ControlConfig {
        latency: LatencyModel::Overrun {
            probability: 1.0,
            max_extra_ticks: 3,
        },
        ..ControlConfig::default()
    };
    // Trigger at j = 46: d_eff = 4 deploys exactly at the chunk end (tick 50); 5 or 6 abandon.
    let (mut deployed_at_end, mut abandoned) = (0, 0);
    for seed in 0..16 {
        let run = run_with(
            ExecutionMode::CheckVla,
            cfg.clone(),
            endless(),
            ScriptedMonitor::new([46], 5.0),
            seed,
            80,
        );
        if let Some(r) = run.record.rewrites.first() {
            assert_eq!((r.d_eff_ticks, r.deploy_tick, r.switch_jump), (4, 50, None));
            assert_eq!(
                run.record.policy_calls, 2,
                "initial and rewrite (its chunk runs to tick 95)"
            );
            deployed_at_end += 1;
        } else {
            let a = &run.record.abandoned_rewrites[0];
            assert_eq!(a.boundary_tick, 50);
            assert!(a.would_deploy_tick > 50);
            assert_eq!(
                run.record.policy_calls, 3,
                "initial, abandoned rewrite, boundary"
            );
            let acts = actions(&run.record);
            assert_eq!(acts[50], committed(&run.events, 50).row(0).unwrap());
            abandoned += 1;
        }
    }
    assert!(deployed_at_end > 0 && abandoned > 0);
}

#[test]
fn open_loop_makes_exactly_ceil_t_over_h_policy_calls() {
    for ticks in [1u64, 49, 50, 51, 137, 200] {
        let run = run_with(
            ExecutionMode::OpenLoop,
            ControlConfig::default(),
            endless(),
            ScriptedMonitor::new([10, 60], 1.0),
            3,
            ticks,
        );
        assert_eq!(run.record.ticks, ticks);
        assert_eq!(
            run.record.policy_calls,
            ticks.div_ceil(H as u64),
            "T = {ticks}"
        );
        assert_eq!(run.policy.requests[0].kind, RequestKind::Fresh);
        assert!(run.policy.requests[1..]
            .iter()
            .all(|r| r.kind == RequestKind::RegularTransition && r.prefix_len == 0));
        assert!(run.monitor.calls.is_empty(), "open loop runs no monitor");
    }
}

#[test]
fn regular_transitions_hold_the_last_action_unless_their_guidance_is_off() {
    let run = |guided: bool| {
        run_with(
            ExecutionMode::OpenLoop,
            ControlConfig {
                regular_transition_guidance: guided,
                ..ControlConfig::default()
            },
            endless(),
            ScriptedMonitor::new([10, 60], 1.0),
            3,
            137,
        )
    };
    let on = run(true);
    for (i, r) in on.policy.requests.iter().enumerate().skip(1) {
        assert_eq!(r.kind, RequestKind::RegularTransition);
        assert_eq!(r.reference_len, H);
        // the reference is the last executed action, held over the chunk, with w0 = 1
        let last = &actions(&on.record)[i * H - 1];
        for h in [0, H / 2, H - 1] {
            assert_eq!(
                &r.reference[h * last.len()..(h + 1) * last.len()],
                &last[..]
            );
        }
        assert!(r.weights[..last.len()].iter().all(|&w| w == 1.0));
    }
    let off = run(false);
    assert_eq!(off.record.policy_calls, on.record.policy_calls);
    for r in &off.policy.requests[1..] {
        assert_eq!(r.kind, RequestKind::RegularTransition);
        assert_eq!((r.reference_len, r.prefix_len), (0, 0));
        assert!(r.weights.iter().all(|&w| w == 0.0));
    }
}

#[test]
fn shadow_mode_never_changes_executed_actions_compared_with_open_loop() {
    for seed in [1u64, 2, 3] {
        let open = run_with(
            ExecutionMode::OpenLoop,
            ControlConfig::default(),
            perturbed(),
            ResidualMonitor::new(0.1, 0.5),
            seed,
            300,
        );
        let shadow = run_with(
            ExecutionMode::Shadow,
            ControlConfig::default(),
            perturbed(),
            ResidualMonitor::new(0.1, 0.5),
            seed,
            300,
        );
        assert_eq!(actions(&open.record), actions(&shadow.record));
        assert_eq!(open.record.policy_calls, shadow.record.policy_calls);
        assert_eq!(shadow.record.first_alarm_tick, Some(16));
        assert!(shadow.record.rewrites.is_empty());
        assert!(shadow
            .record
            .triggers
            .iter()
            .all(|t| t.action == TriggerAction::Logged));
    }
}

#[test]
fn a_physical_perturbation_is_caught_by_the_residual_monitor_and_repaired() {
    let run = run_with(
        ExecutionMode::CheckVla,
        ControlConfig::default(),
        perturbed(),
        ResidualMonitor::new(0.1, 0.5),
        1,
        300,
    );
    assert_eq!(
        run.record.triggers[0].tick, 16,
        "onset at 15 is seen at the next observation"
    );
    assert_eq!(
        run.record.rewrites.len(),
        1,
        "no re-alarm after re-anchoring"
    );
    assert!(run.record.success);
}

#[test]
fn identical_seeds_give_identical_records() {
    let cfg = ControlConfig {
        latency: LatencyModel::Overrun {
            probability: 0.5,
            max_extra_ticks: 3,
        },
        ..ControlConfig::default()
    };
    let go = |seed| {
        let run = run_with(
            ExecutionMode::CheckVla,
            cfg.clone(),
            perturbed(),
            ResidualMonitor::new(0.1, 0.5),
            seed,
            300,
        );
        serde_json::to_string(&run.record).unwrap()
    };
    assert_eq!(go(11), go(11));
    assert_ne!(go(11), go(12));
}

#[test]
fn periodic_replanning_calls_the_policy_ceil_t_over_interval_times() {
    for ticks in [39u64, 40, 200, 390] {
        let run = run_with(
            ExecutionMode::Periodic,
            ControlConfig::default(),
            endless(),
            ScriptedMonitor::new([], 0.0),
            5,
            ticks,
        );
        assert_eq!(run.record.policy_calls, ticks.div_ceil(39), "T = {ticks}");
        for (k, r) in run.record.rewrites.iter().enumerate() {
            assert_eq!(r.cause, RewriteCause::Periodic);
            assert_eq!(r.trigger_tick, 39 * (k as u64 + 1));
            assert_eq!(r.deploy_tick, r.trigger_tick + 3);
        }
        assert!(run.policy.requests[1..]
            .iter()
            .all(|r| r.kind == RequestKind::PeriodicReplan && r.prefix_len == 3));
    }
}

#[test]
fn wait_for_boundary_replaces_the_chunk_only_at_the_next_boundary() {
    let run = run_with(
        ExecutionMode::WaitForBoundary,
        ControlConfig::default(),
        endless(),
        ScriptedMonitor::new([20], 1.0),
        7,
        80,
    );
    let r = &run.record.rewrites[0];
    assert_eq!(r.cause, RewriteCause::Boundary);
    assert_eq!((r.trigger_tick, r.deploy_tick, r.d_eff_ticks), (20, 50, 30));
    assert_eq!(
        run.policy.requests[1].kind,
        RequestKind::BoundaryAfterTrigger
    );
    let old = committed(&run.events, 0);
    let acts = actions(&run.record);
    for t in 20..50 {
        assert_eq!(acts[t], old.row(t).unwrap());
    }
}

fn branch_setup() -> (ToyEnv, ToyPolicy, ResidualMonitor) {
    (
        ToyEnv::new(perturbed()),
        ToyPolicy::new(2),
        ResidualMonitor::new(0.1, 0.5),
    )
}

#[test]
fn a_branch_from_the_first_trigger_snapshot_reproduces_the_original_continuation() {
    let (mut env, mut policy, mut monitor) = branch_setup();
    let mut sink = VecSink::default();
    let mut runner = Runner::new(
        &mut env,
        &mut policy,
        &mut monitor,
        &mut sink,
        ControlConfig::default(),
        memory(),
    )
    .unwrap();
    let opts = RunOptions {
        seed: 4,
        mode: ExecutionMode::CheckVla,
        max_ticks: 300,
        trace: true,
        capture_first_trigger: true,
    };
    let outcome = runner.run(&opts).unwrap();
    let point = outcome.first_trigger.expect("the perturbation triggers");
    assert_eq!(point.tick, 16);
    let same = BranchSpec {
        action: BranchAction::Rewrite {
            rule: RewriteRule::GuidedSuffix,
            exceedance_override: None,
        },
        later_triggers: true,
    };
    let replay = runner.run_branch(&point, &same).unwrap();
    assert_eq!(replay, outcome.record);
    // Branching twice from one point gives the same answer (the point is not consumed).
    assert_eq!(runner.run_branch(&point, &same).unwrap(), outcome.record);

    // The reference continuation with later triggers disabled is the open-loop episode.
    let reference = runner
        .run_branch(
            &point,
            &BranchSpec {
                action: BranchAction::Continue,
                later_triggers: false,
            },
        )
        .unwrap();
    assert!(reference.rewrites.is_empty());
    let open = runner_open_loop(4);
    assert_eq!(actions(&reference), actions(&open.record));
    assert_eq!(reference.success, open.record.success);
}

fn runner_open_loop(seed: u64) -> Run<ResidualMonitor> {
    run_with(
        ExecutionMode::OpenLoop,
        ControlConfig::default(),
        perturbed(),
        ResidualMonitor::new(0.1, 0.5),
        seed,
        300,
    )
}

#[test]
fn branches_from_one_snapshot_share_pre_trigger_history_and_policy_noise() {
    let (mut env, mut policy, mut monitor) = branch_setup();
    let mut sink = VecSink::default();
    let mut runner = Runner::new(
        &mut env,
        &mut policy,
        &mut monitor,
        &mut sink,
        ControlConfig::default(),
        memory(),
    )
    .unwrap();
    let opts = RunOptions {
        seed: 9,
        mode: ExecutionMode::Shadow,
        max_ticks: 300,
        trace: true,
        capture_first_trigger: true,
    };
    let point = runner.run(&opts).unwrap().first_trigger.unwrap();
    let branch = |runner: &mut Runner<_, _, _, _>, rule| {
        runner
            .run_branch(
                &point,
                &BranchSpec {
                    action: BranchAction::Rewrite {
                        rule,
                        exceedance_override: None,
                    },
                    later_triggers: false,
                },
            )
            .unwrap()
    };
    let a = branch(&mut runner, RewriteRule::GuidedSuffix);
    let b = branch(&mut runner, RewriteRule::HardPrefixFullRewrite);
    let (ta, tb) = (actions(&a), actions(&b));
    assert_eq!(ta[..19], tb[..19], "history and hard prefix agree");
    assert_eq!(a.rewrites[0].call_index, b.rewrites[0].call_index);
    assert_eq!(a.rewrites[0].deploy_tick, 19);
    // A d_lat sweep from the same point moves only the deployment tick.
    runner
        .set_config(ControlConfig {
            d_lat_ticks: 10,
            ..ControlConfig::default()
        })
        .unwrap();
    let late = branch(&mut runner, RewriteRule::GuidedSuffix);
    assert_eq!(late.rewrites[0].deploy_tick, 26);
    let reference = runner
        .run_branch(
            &point,
            &BranchSpec {
                action: BranchAction::Continue,
                later_triggers: false,
            },
        )
        .unwrap();
    assert_eq!(actions(&late)[..26], actions(&reference)[..26]);
    assert_ne!(actions(&late)[26], actions(&reference)[26]);
}

#[test]
fn overlapping_the_monitor_with_the_step_changes_nothing() {
    for mode in [
        ExecutionMode::CheckVla,
        ExecutionMode::Shadow,
        ExecutionMode::Periodic,
        ExecutionMode::WaitForBoundary,
    ] {
        for d_lat in [0u32, 3] {
            let cfg = ControlConfig {
                d_lat_ticks: d_lat,
                ..ControlConfig::default()
            };
            let run = |overlap| {
                run_overlap(
                    mode,
                    cfg.clone(),
                    endless(),
                    ScriptedMonitor::new([12, 30, 31, 77, 140], 5.0),
                    7,
                    200,
                    overlap,
                )
            };
            let (a, b) = (run(true), run(false));
            assert!(!a.record.triggers.is_empty(), "{mode:?}: no trigger");
            assert_eq!(a.record, b.record, "{mode:?} d_lat {d_lat}");
            assert_eq!(a.events, b.events, "{mode:?} d_lat {d_lat}");
            assert_eq!(a.monitor.calls, b.monitor.calls, "{mode:?} d_lat {d_lat}");
        }
    }
}
