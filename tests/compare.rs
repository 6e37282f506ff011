//! Paired comparisons, first-trigger branches and the report layer: pairing across modes,
//! harm/rescue arithmetic, Continue = open loop, thread-count independence, resumption,
//! invocation matching against the real loop, and PNG/markdown outputs. Fast doubles only
//! (toy env with its noisy policy; the kitchen with `HoldPolicy` and `ScriptedMonitor`).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use checkvla::experiments::compare::{
    match_interval, periodic_calls, run_comparison, run_kitchen_comparison, versus_reference,
    CompareOptions, Comparison, Condition, IntervalRule, PairOutcome, PairedSpec,
};
use checkvla::experiments::episode::EpisodeResult;
use checkvla::experiments::kitchen_env::HoldPolicy;
use checkvla::experiments::paired::{
    branch_all, capture_first_trigger, run_kitchen_branch_study, BranchArm, BranchStudyOptions,
};
use checkvla::report::plot::{
    loss_curves_plot, risk_trace_plot, write_line_plot, CategoryGroup, CategoryPlot, Estimate,
};
use checkvla::settings::Settings;
use checkvla_control::toy::{ScriptedMonitor, ToyEnv, ToyEnvConfig, ToyPerturbation, ToyPolicy};
use checkvla_control::{
    BranchAction, BranchSpec, ControlConfig, EpisodeRecord, ExecutionMode, NullSink, RewriteRule,
    RunOptions, Runner, TriggerAction,
};
use checkvla_memory::MemoryConfig;
use checkvla_stats::BootstrapOptions;

fn tmp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("checkvla-compare-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn toy_units(n: usize) -> Vec<PairedSpec> {
    (0..n as u64)
        .flat_map(|k| {
            let clean = PairedSpec {
                task: if k % 2 == 0 { "toy-a" } else { "toy-b" }.into(),
                kitchen_seed: 0,
                episode_seed: 100 + k,
                perturbation: None,
            };
            let perturbed = PairedSpec {
                perturbation: Some("base_offset@15".into()),
                ..clean.clone()
            };
            [clean, perturbed]
        })
        .collect()
}

fn toy_env(unit: &PairedSpec) -> ToyEnv {
    ToyEnv::new(ToyEnvConfig {
        horizon_ticks: 160,
        perturbation: unit.perturbation.as_ref().map(|_| ToyPerturbation {
            tick: 15,
            base_offset: [0.8, -0.6],
        }),
        ..ToyEnvConfig::default()
    })
}

fn toy_policy() -> ToyPolicy {
    ToyPolicy::new(MemoryConfig::default().tokens_per_keyframe)
}

/// Alarms at tick 16 (just after the perturbation) on perturbed units, tick 25 on clean ones.
fn toy_monitor(unit: &PairedSpec) -> ScriptedMonitor {
    let t = if unit.perturbation.is_some() { 16 } else { 25 };
    ScriptedMonitor::new([t, t + 30], 1.0)
}

fn toy_record(
    unit: &PairedSpec,
    mode: ExecutionMode,
    cfg: &ControlConfig,
    trace: bool,
) -> EpisodeRecord {
    let mut env = toy_env(unit);
    let mut policy = toy_policy();
    let mut monitor = toy_monitor(unit);
    let mut sink = NullSink;
    let mut runner = Runner::new(
        &mut env,
        &mut policy,
        &mut monitor,
        &mut sink,
        cfg.clone(),
        MemoryConfig::default(),
    )
    .unwrap();
    runner
        .run(&RunOptions {
            seed: unit.episode_seed,
            mode,
            max_ticks: 200,
            trace,
            capture_first_trigger: false,
        })
        .unwrap()
        .record
}

fn toy_result(unit: &PairedSpec, mode: ExecutionMode, r: &EpisodeRecord) -> EpisodeResult {
    EpisodeResult {
        task: unit.task.clone(),
        kitchen_seed: unit.kitchen_seed,
        episode_seed: unit.episode_seed,
        mode,
        perturbation: unit.perturbation.clone(),
        success: r.success,
        end_reason: r.end_reason,
        ticks: r.ticks,
        policy_calls: r.policy_calls,
        interventions: r
            .triggers
            .iter()
            .filter(|t| t.action == TriggerAction::RewriteStarted)
            .count(),
        deployed_rewrites: r.deployed_trigger_rewrites(),
        first_alarm_tick: r.first_alarm_tick,
        onset_tick: None,
        realarm: false,
        switch_jumps: r.rewrites.iter().filter_map(|w| w.switch_jump).collect(),
        subgoal_regressions: 0,
        grasp_losses: 0,
        sim_unstable: false,
        subgoals_reached: 0,
        subgoals: 0,
        grasps: None,
        lifted: None,
        object_at_end: None,
        articulations_at_end: Default::default(),
    }
}

fn toy_comparison(units: &[PairedSpec], opts: &CompareOptions) -> Comparison {
    run_comparison(units, opts, &ControlConfig::default(), None, |u, m, cfg| {
        Ok(toy_result(u, m, &toy_record(u, m, cfg, false)))
    })
    .unwrap()
}

fn quick_options() -> CompareOptions {
    CompareOptions {
        bootstrap: BootstrapOptions {
            n_resamples: 300,
            ..BootstrapOptions::default()
        },
        ..CompareOptions::default()
    }
}

#[test]
fn every_mode_runs_the_same_units_and_shares_the_pre_trigger_history() {
    let units = toy_units(3);
    type Actions = Vec<Vec<f32>>;
    let traces: Mutex<BTreeMap<(usize, String), Actions>> = Mutex::default();
    let opts = CompareOptions {
        modes: vec![
            ExecutionMode::CheckVla,
            ExecutionMode::OpenLoop,
            ExecutionMode::Shadow,
        ],
        ..quick_options()
    };
    let cmp = run_comparison(
        &units,
        &opts,
        &ControlConfig::default(),
        None,
        |u, m, cfg| {
            let rec = toy_record(u, m, cfg, true);
            let unit = units.iter().position(|x| x == u).unwrap();
            let actions = rec.trace.as_ref().unwrap().iter().map(|t| t.action.clone());
            traces
                .lock()
                .unwrap()
                .insert((unit, format!("{m:?}")), actions.collect());
            Ok(toy_result(u, m, &rec))
        },
    )
    .unwrap();
    assert_eq!(cmp.rows.len(), units.len() * 3);
    let traces = traces.into_inner().unwrap();
    for (i, unit) in units.iter().enumerate() {
        let rows: Vec<&EpisodeResult> = cmp
            .rows
            .iter()
            .filter(|r| r.unit == i)
            .map(|r| &r.result)
            .collect();
        assert_eq!(rows.len(), 3);
        for r in &rows {
            assert_eq!(
                (&r.task, r.kitchen_seed, r.episode_seed, &r.perturbation),
                (
                    &unit.task,
                    unit.kitchen_seed,
                    unit.episode_seed,
                    &unit.perturbation
                )
            );
        }
        let cv = &traces[&(i, "CheckVla".to_string())];
        let ol = &traces[&(i, "OpenLoop".to_string())];
        let sh = &traces[&(i, "Shadow".to_string())];
        let trigger = rows[0].first_alarm_tick.unwrap() as usize;
        // before the rewrite deploys (t* + d_lat) every mode executed the same actions
        let d = ControlConfig::default().d_lat_ticks as usize;
        assert_eq!(cv[..trigger + d], ol[..trigger + d], "unit {i}");
        assert_eq!(ol, sh, "shadow never intervenes");
        assert_ne!(cv, ol, "the rewrite changes the continuation");
    }
    // different units really are different episodes
    assert_ne!(
        traces[&(0, "OpenLoop".to_string())],
        traces[&(2, "OpenLoop".to_string())]
    );
}

#[test]
fn harm_and_rescue_are_computed_from_the_pairs() {
    // (reference, method): 6 reference successes of which 2 are lost, 4 failures of which 3
    // are rescued
    let outcomes = [
        (true, true),
        (true, true),
        (true, true),
        (true, true),
        (true, false),
        (true, false),
        (false, true),
        (false, true),
        (false, true),
        (false, false),
    ];
    let pairs: Vec<PairOutcome> = outcomes
        .iter()
        .enumerate()
        .map(|(i, &(r, m))| PairOutcome {
            task: format!("t{}", i % 2),
            reference_success: r,
            method_success: m,
        })
        .collect();
    let opts = BootstrapOptions {
        n_resamples: 500,
        ..BootstrapOptions::default()
    };
    let v = versus_reference(ExecutionMode::OpenLoop, &pairs, &opts, 7);
    let harm = v.harm.unwrap();
    let rescue = v.rescue.unwrap();
    assert_eq!((harm.count, harm.total), (2, 6));
    assert_eq!((rescue.count, rescue.total), (3, 4));
    assert_eq!((v.mcnemar.improved, v.mcnemar.worsened), (3, 2));
    assert!((v.mcnemar.p_value - 1.0).abs() < 1e-12, "{:?}", v.mcnemar);
    let d = v.success_difference.unwrap();
    assert!(v.hierarchical);
    assert!((d.estimate - 0.1).abs() < 1e-12, "{d:?}");
    assert!(d.lo <= 0.1 && d.hi >= 0.1);
    assert_eq!(
        versus_reference(ExecutionMode::OpenLoop, &pairs, &opts, 7),
        v
    );

    // the same arithmetic through run_comparison's join on units
    let units: Vec<PairedSpec> = (0..outcomes.len() as u64)
        .map(|k| PairedSpec {
            task: "toy".into(),
            kitchen_seed: 0,
            episode_seed: k,
            perturbation: None,
        })
        .collect();
    let opts = CompareOptions {
        modes: vec![ExecutionMode::CheckVla, ExecutionMode::OpenLoop],
        ..quick_options()
    };
    let cmp = run_comparison(
        &units,
        &opts,
        &ControlConfig::default(),
        None,
        |u, m, cfg| {
            let mut r = toy_result(u, m, &toy_record(u, m, cfg, false));
            let (reference, method) = outcomes[u.episode_seed as usize];
            r.success = if m == ExecutionMode::OpenLoop {
                reference
            } else {
                method
            };
            Ok(r)
        },
    )
    .unwrap();
    let cv = &cmp.summaries[0];
    assert_eq!(
        (cv.mode, cv.condition),
        (ExecutionMode::CheckVla, Condition::Clean)
    );
    let v = cv.versus_reference.as_ref().unwrap();
    assert_eq!((v.harm.unwrap().count, v.harm.unwrap().total), (2, 6));
    assert_eq!((v.rescue.unwrap().count, v.rescue.unwrap().total), (3, 4));
    assert_eq!(cv.success.unwrap().count, 7);
    assert!(cmp.summaries[1].versus_reference.is_none());
}

#[test]
fn the_periodic_call_rule_matches_the_loop_and_matching_predicts_checkvlas_calls() {
    let unit = &toy_units(1)[0];
    for (interval, d_lat) in [(39, 3), (10, 3), (25, 0), (50, 3), (7, 8)] {
        let cfg = ControlConfig {
            periodic_interval_ticks: interval,
            d_lat_ticks: d_lat,
            ..ControlConfig::default()
        };
        let mut env = ToyEnv::new(ToyEnvConfig {
            horizon_ticks: 173,
            success_enabled: false,
            ..ToyEnvConfig::default()
        });
        let (mut p, mut m, mut s) = (toy_policy(), ScriptedMonitor::new([], 0.0), NullSink);
        let mut runner = Runner::new(
            &mut env,
            &mut p,
            &mut m,
            &mut s,
            cfg.clone(),
            MemoryConfig::default(),
        )
        .unwrap();
        let rec = runner
            .run(&RunOptions {
                seed: unit.episode_seed,
                mode: ExecutionMode::Periodic,
                max_ticks: 500,
                trace: false,
                capture_first_trigger: false,
            })
            .unwrap()
            .record;
        assert_eq!(
            rec.policy_calls,
            periodic_calls(rec.ticks, interval, cfg.chunk_len, d_lat),
            "interval {interval} d_lat {d_lat}"
        );
    }
    // end to end: the matched periodic baseline's calls land near CheckVLA's
    let units = toy_units(4);
    let cmp = toy_comparison(&units, &quick_options());
    let c = cmp.interval.clone().unwrap();
    assert_eq!(c.rule, IntervalRule::MatchCheckVla);
    let cv: Vec<(u64, u64)> = cmp
        .rows
        .iter()
        .filter(|r| r.result.mode == ExecutionMode::CheckVla)
        .map(|r| (r.result.ticks, r.result.policy_calls))
        .collect();
    assert_eq!(
        match_interval(&cv, &ControlConfig::default())
            .unwrap()
            .interval_ticks,
        c.interval_ticks
    );
    // the rule matches the calls predicted on CheckVLA's episode lengths; what the periodic
    // episodes realise is reported as measured (they run longer when they fail where CheckVLA
    // succeeds, as the perturbed toy units do here)
    let (target, predicted, realised) = (
        c.target_calls_per_episode.unwrap(),
        c.predicted_calls_per_episode.unwrap(),
        c.realised_calls_per_episode.unwrap(),
    );
    assert!(
        (target - predicted).abs() <= 1.0,
        "target {target} predicted {predicted} interval {}",
        c.interval_ticks
    );
    let periodic: Vec<f64> = cmp
        .rows
        .iter()
        .filter(|r| r.result.mode == ExecutionMode::Periodic)
        .map(|r| r.result.policy_calls as f64)
        .collect();
    assert_eq!(periodic.len(), cv.len());
    assert!(
        (realised - periodic.iter().sum::<f64>() / periodic.len() as f64).abs() < 1e-9,
        "realised {realised}"
    );
    assert!(cmp
        .rows
        .iter()
        .filter(|r| r.result.mode == ExecutionMode::Periodic)
        .all(|r| r.periodic_interval_ticks == Some(c.interval_ticks)));
    // a fixed interval is used as given
    let fixed = toy_comparison(
        &units,
        &CompareOptions {
            interval: IntervalRule::Fixed { ticks: 39 },
            ..quick_options()
        },
    );
    assert_eq!(fixed.interval.unwrap().interval_ticks, 39);
}

#[test]
fn results_do_not_depend_on_the_thread_count() {
    let units = toy_units(4);
    let run = |threads| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| toy_comparison(&units, &quick_options()))
    };
    let (one, two) = (run(1), run(2));
    assert_eq!(
        serde_json::to_string(&one).unwrap(),
        serde_json::to_string(&two).unwrap()
    );
}

#[test]
fn the_continue_branch_reproduces_the_open_loop_continuation() {
    let cfg = ControlConfig::default();
    for unit in toy_units(2) {
        let open = toy_record(&unit, ExecutionMode::OpenLoop, &cfg, true);
        let mut env = toy_env(&unit);
        let (record, point) = capture_first_trigger(
            &mut env,
            &mut toy_policy(),
            &mut toy_monitor(&unit),
            &cfg,
            &MemoryConfig::default(),
            &RunOptions {
                seed: unit.episode_seed,
                mode: ExecutionMode::CheckVla,
                max_ticks: 200,
                trace: true,
                capture_first_trigger: true,
            },
        )
        .unwrap();
        let point = point.expect("the scripted alarm is actionable");
        assert_eq!(record.first_alarm_tick, Some(point.tick));
        let mut branch = |action, later| {
            checkvla::experiments::paired::run_branch(
                &mut env,
                &point,
                &BranchSpec {
                    action,
                    later_triggers: later,
                },
                &mut toy_policy(),
                &mut toy_monitor(&unit),
                &cfg,
                &MemoryConfig::default(),
            )
            .unwrap()
        };
        let y0 = branch(BranchAction::Continue, false);
        let actions = |r: &EpisodeRecord| -> Vec<Vec<f32>> {
            r.trace
                .as_ref()
                .unwrap()
                .iter()
                .map(|t| t.action.clone())
                .collect()
        };
        assert_eq!(actions(&y0), actions(&open));
        assert_eq!(
            (y0.success, y0.ticks, y0.end_reason, y0.policy_calls),
            (open.success, open.ticks, open.end_reason, open.policy_calls)
        );
        // the guided rewrite with re-intervention is the capture run itself
        let closed = branch(
            BranchAction::Rewrite {
                rule: RewriteRule::GuidedSuffix,
                exceedance_override: None,
            },
            true,
        );
        assert_eq!(actions(&closed), actions(&record));
        // and replaying a branch twice from the same snapshot is exact
        let again = branch(BranchAction::Continue, false);
        assert_eq!(actions(&again), actions(&y0));
    }
}

#[test]
fn a_latency_sweep_replays_the_same_snapshot_at_every_d_lat() {
    let cfg = ControlConfig::default();
    let unit = &toy_units(1)[1];
    let mut env = toy_env(unit);
    let (_, point) = capture_first_trigger(
        &mut env,
        &mut toy_policy(),
        &mut toy_monitor(unit),
        &cfg,
        &MemoryConfig::default(),
        &RunOptions {
            seed: unit.episode_seed,
            mode: ExecutionMode::CheckVla,
            max_ticks: 200,
            trace: false,
            capture_first_trigger: true,
        },
    )
    .unwrap();
    let point = point.unwrap();
    let d_lats = [0, 1, 2, 3, 5, 8, 10];
    let opts = BranchStudyOptions::latency_sweep(&d_lats);
    let (reference, branches) = branch_all(
        &mut env,
        &point,
        &opts,
        &cfg,
        &MemoryConfig::default(),
        &toy_policy,
        &|| toy_monitor(unit),
    )
    .unwrap();
    assert_eq!(reference.arm, "continue");
    assert_eq!(branches.len(), d_lats.len() * 2);
    for d in d_lats {
        let one = branches
            .iter()
            .find(|b| b.d_lat_ticks == d && !b.later_triggers)
            .unwrap();
        assert_eq!(one.d_eff_ticks, Some(d), "{one:?}");
        assert_eq!(one.deployed_rewrites, 1, "one-shot means one repair");
        assert!(one.switch_jump.is_some_and(|j| j.is_finite()));
    }
    let closed = branches.iter().filter(|b| b.later_triggers);
    assert!(closed.clone().all(|b| b.deployed_rewrites >= 1));
}

fn hold() -> HoldPolicy {
    HoldPolicy {
        token_dim: 8,
        tokens: MemoryConfig::default().tokens_per_keyframe,
    }
}

fn kitchen_settings() -> Settings {
    let mut s = Settings::default();
    s.control.chunk_len = 20;
    s
}

fn kitchen_units() -> Vec<PairedSpec> {
    checkvla::experiments::compare::paired_specs(
        &["navigate-to-sink".to_string()],
        &[2],
        2,
        5,
        &["base-impulse:medium@20".to_string()],
    )
    .unwrap()
}

#[test]
fn a_kitchen_comparison_resumes_from_its_results_file_and_writes_its_report() {
    let units = kitchen_units();
    assert_eq!(units.len(), 4);
    assert!(units
        .chunks(2)
        .all(|p| p[0].episode_seed == p[1].episode_seed));
    let settings = kitchen_settings();
    let dir = tmp_dir("kitchen");
    let results = dir.join("episodes.jsonl");
    let opts = CompareOptions {
        modes: vec![
            ExecutionMode::CheckVla,
            ExecutionMode::Periodic,
            ExecutionMode::OpenLoop,
        ],
        ..quick_options()
    };
    let episodes = AtomicUsize::new(0);
    let run = || {
        run_kitchen_comparison(
            &units,
            &opts,
            &settings,
            Some(&results),
            || {
                episodes.fetch_add(1, Ordering::SeqCst);
                hold()
            },
            || ScriptedMonitor::new([12], 1.0),
        )
        .unwrap()
    };
    let first = run();
    assert_eq!(episodes.load(Ordering::SeqCst), units.len() * 3);
    let again = run();
    assert_eq!(
        episodes.load(Ordering::SeqCst),
        units.len() * 3,
        "nothing reruns"
    );
    assert_eq!(first, again);
    let cv = &first.summaries[0];
    assert_eq!(cv.mode, ExecutionMode::CheckVla);
    assert!(cv.interventions_per_episode >= 1.0);
    let ol = first
        .summaries
        .iter()
        .find(|s| s.mode == ExecutionMode::OpenLoop)
        .unwrap();
    assert!(cv.calls_per_episode.unwrap().mean > ol.calls_per_episode.unwrap().mean);
    // holding still never reaches the sink: nothing to harm, nothing rescued
    let v = cv.versus_reference.as_ref().unwrap();
    assert!(v.harm.is_none() && v.rescue.unwrap().count == 0);
    let paths = first.write(&dir).unwrap();
    let md = std::fs::read_to_string(&paths[1]).unwrap();
    assert!(
        md.contains("| check_vla") && md.contains("invocation-matched"),
        "{md}"
    );
    for p in paths.iter().filter(|p| p.extension().unwrap() == "png") {
        assert_png(p);
    }
    // a results file from another comparison is refused
    let other = CompareOptions {
        modes: vec![ExecutionMode::OpenLoop, ExecutionMode::CheckVla],
        ..quick_options()
    };
    let e = run_kitchen_comparison(&units, &other, &settings, Some(&results), hold, || {
        ScriptedMonitor::new([12], 1.0)
    })
    .unwrap_err();
    assert!(format!("{e:#}").contains("different"), "{e:#}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_kitchen_branch_study_pairs_each_rule_with_the_continue_reference() {
    let units = kitchen_units();
    let settings = kitchen_settings();
    let opts = BranchStudyOptions {
        arms: vec![
            BranchArm {
                label: "guided".into(),
                action: BranchAction::Rewrite {
                    rule: RewriteRule::GuidedSuffix,
                    exceedance_override: None,
                },
            },
            BranchArm {
                label: "boundary".into(),
                action: BranchAction::WaitForBoundary,
            },
        ],
        d_lats: vec![1, 3],
        closed_loop: true,
    };
    let study = run_kitchen_branch_study(&units, &opts, &settings, None, hold, || {
        ScriptedMonitor::new([12, 40], 1.0)
    })
    .unwrap();
    assert_eq!(study.summary.episodes, units.len());
    assert_eq!(study.summary.branched, units.len());
    // y⁰ is the open-loop continuation
    let world = std::sync::Arc::new(checkvla::kitchen::world::KitchenWorld::build(2).unwrap());
    for e in &study.episodes {
        let y0 = e.reference.as_ref().unwrap();
        let (open, _) = checkvla::experiments::episode::run_episode(
            &world,
            &e.spec.episode(ExecutionMode::OpenLoop),
            &settings,
            &mut hold(),
            &mut ScriptedMonitor::new([], 0.0),
            None,
        )
        .unwrap();
        assert_eq!(
            (y0.success, y0.ticks, y0.end_reason, y0.policy_calls),
            (open.success, open.ticks, open.end_reason, open.policy_calls)
        );
        assert_eq!(e.first_trigger.as_ref().unwrap().tick, 12);
    }
    assert_eq!(study.summary.arms.len(), 4);
    for a in &study.summary.arms {
        assert_eq!(a.branched, units.len());
        assert_eq!(a.rescue.unwrap().count, 0);
        assert!(a.harm.is_none());
    }
    let dir = tmp_dir("branch");
    let paths = study.write(&dir).unwrap();
    assert!(paths
        .iter()
        .any(|p| p.ends_with("rescue_harm_vs_d_lat.png")));
    for p in paths.iter().filter(|p| p.extension().unwrap() == "png") {
        assert_png(p);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

fn assert_png(path: &std::path::Path) {
    let bytes = std::fs::read(path).unwrap();
    assert!(bytes.len() > 1000, "{}", path.display());
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{}", path.display());
    let decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert!(info.width >= 200 && info.height >= 150);
    // not blank: some non-white pixels
    assert!(buf[..info.buffer_size()].iter().any(|&b| b < 128));
}

#[test]
fn plots_are_written_and_decodable() {
    // CHECKVLA_PLOT_DIR keeps the plots for a look; otherwise they go to a folder removed at
    // the end
    let keep = std::env::var("CHECKVLA_PLOT_DIR").ok().map(PathBuf::from);
    let dir = keep.clone().unwrap_or_else(|| tmp_dir("plots"));
    std::fs::create_dir_all(&dir).unwrap();
    let curves: Vec<(String, Vec<[f64; 2]>)> = ["policy", "world model"]
        .iter()
        .enumerate()
        .map(|(k, name)| {
            let pts = (0..=200)
                .map(|i| {
                    let s = i as f64 * 50.0;
                    [
                        s,
                        (2.0 + k as f64) * (-(s) / 3000.0).exp() + 0.02 + 0.01 * (i as f64).sin(),
                    ]
                })
                .collect();
            (name.to_string(), pts)
        })
        .collect();
    let loss = dir.join("loss.png");
    write_line_plot(&loss, &loss_curves_plot("Training loss", &curves)).unwrap();

    let unit = &toy_units(1)[1];
    let rec = toy_record(
        unit,
        ExecutionMode::CheckVla,
        &ControlConfig::default(),
        true,
    );
    let mut trace = rec.trace.clone().unwrap();
    for t in trace.iter_mut() {
        // a smooth synthetic risk with a bump after the onset, threshold from tick 5
        let x = t.tick as f32;
        t.risk = 0.2 + 0.05 * (x / 7.0).sin() + if (15.0..30.0).contains(&x) { 0.5 } else { 0.0 };
        t.threshold = if t.tick < 5 {
            f32::INFINITY
        } else {
            0.55 + 0.001 * x
        };
    }
    let triggers: Vec<u64> = rec.triggers.iter().map(|t| t.tick).collect();
    let risk = dir.join("risk.png");
    write_line_plot(
        &risk,
        &risk_trace_plot(
            "Risk and threshold, toy episode",
            &trace,
            Some(15),
            &triggers,
        ),
    )
    .unwrap();

    let mut bars = CategoryPlot::new(
        "Task success by execution mode",
        "execution mode",
        "success rate",
    )
    .with_range((0.0, 1.05));
    bars.categories = vec![
        "check_vla".into(),
        "periodic every 17".into(),
        "wait_for_boundary".into(),
        "open_loop".into(),
    ];
    bars.groups = vec![
        CategoryGroup {
            label: "clean".into(),
            values: vec![
                Some(Estimate::with_interval(0.62, 0.48, 0.74)),
                Some(Estimate::with_interval(0.58, 0.44, 0.71)),
                None,
                Some(Estimate::with_interval(0.60, 0.46, 0.73)),
            ],
            color: None,
        },
        CategoryGroup {
            label: "perturbed".into(),
            values: vec![
                Some(Estimate::with_interval(0.47, 0.33, 0.61)),
                Some(Estimate::with_interval(0.31, 0.19, 0.45)),
                Some(Estimate::with_interval(0.35, 0.22, 0.49)),
                Some(Estimate::with_interval(0.22, 0.12, 0.36)),
            ],
            color: None,
        },
    ];
    let success = dir.join("success.png");
    checkvla::report::plot::write_category_plot(&success, &bars).unwrap();
    for p in [&loss, &risk, &success] {
        assert_png(p);
    }
    // deterministic bytes
    let again = dir.join("loss2.png");
    write_line_plot(&again, &loss_curves_plot("Training loss", &curves)).unwrap();
    assert_eq!(
        std::fs::read(&loss).unwrap(),
        std::fs::read(&again).unwrap()
    );
    if keep.is_none() {
        let _ = std::fs::remove_dir_all(&dir);
    }
}
