//! The `checkvla` command line: a thin layer that parses arguments, calls the library and
//! prints results. Errors are reported once, here, as one readable message.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "checkvla",
    version,
    about = "Execution-time verification and repair of chunked policies in MuJoCo kitchens"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// Checkpoints and configuration, shared by every command that runs the policy.
#[derive(clap::Args)]
struct ModelArgs {
    /// folder with checkpoints and calibration (default: the shipped assets/)
    #[arg(long)]
    assets: Option<PathBuf>,
    /// TOML config file (`checkvla config` prints every key with its default)
    #[arg(long)]
    config: Option<PathBuf>,
    /// override one config key, e.g. --set control.s_min_ticks=4 (repeatable)
    #[arg(long = "set")]
    sets: Vec<String>,
}

impl ModelArgs {
    fn settings(&self) -> Result<checkvla::settings::Settings> {
        checkvla::settings::Settings::load(self.config.as_deref(), &self.sets)
    }
    fn paths(&self) -> checkvla::experiments::assets::AssetPaths {
        checkvla::experiments::assets::AssetPaths::or_shipped(self.assets.clone())
    }
}

#[derive(Subcommand)]
enum Command {
    /// Run episodes of a task on held-out kitchens under one execution mode.
    Run {
        /// task name (see `checkvla tasks`)
        #[arg(long)]
        task: String,
        /// open-loop, periodic, shadow, wait-for-boundary or checkvla
        #[arg(long, default_value = "checkvla")]
        mode: String,
        #[arg(long, default_value_t = 10)]
        episodes: usize,
        /// first episode seed (episode i uses seed + i)
        #[arg(long, default_value = "0")]
        seed: String,
        /// FAMILY[:SEVERITY][@TICK|@PHASE], e.g. grasp-slip:heavy@transport
        #[arg(long)]
        perturb: Option<String>,
        /// scheduled inference latency in control ticks (default: the config's d_lat)
        #[arg(long)]
        d_lat: Option<u32>,
        /// write an MCAP log (one file per episode when several)
        #[arg(long)]
        log: Option<PathBuf>,
        /// folder for per-episode results (JSONL, resumable), summary and resolved config
        #[arg(long)]
        out: Option<PathBuf>,
        /// print JSON lines instead of text
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        model: ModelArgs,
        /// kitchen split the episodes run on: test (held out), train, val or calib
        #[arg(long, default_value = "test")]
        split: String,
    },
    /// Perturbation replay study: nominal expert actions replayed open loop with one
    /// perturbation injected; per-family fail rates (disruptive should fail, benign should not).
    PerturbStudy {
        /// tasks (default: every atomic and composite-seen task)
        #[arg(long)]
        task: Vec<String>,
        /// families (default: all nine)
        #[arg(long)]
        family: Vec<String>,
        #[arg(long, default_value = "medium")]
        severity: String,
        /// kitchens (episodes) per task
        #[arg(long, default_value_t = 20)]
        episodes: usize,
        #[arg(long, default_value = "0")]
        seed: String,
        /// kitchen split: test (default), train, val or calib
        #[arg(long, default_value = "test")]
        split: String,
        /// JSON lines (one per replay, then one per family)
        #[arg(long)]
        json: bool,
        /// folder for per-replay results (JSONL, resumable) and the summary
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Success of the policy over many tasks in one mode (open loop by default) on held-out
    /// kitchens: per task, and averaged over atomic, composite-seen and composite-unseen tasks.
    Evaluate {
        /// tasks (default: every task, unseen composites included)
        #[arg(long)]
        task: Vec<String>,
        /// open-loop, periodic, shadow, wait-for-boundary or checkvla
        #[arg(long, default_value = "open-loop")]
        mode: String,
        /// episodes per task
        #[arg(long, default_value_t = 10)]
        episodes: usize,
        #[arg(long, default_value = "0")]
        seed: String,
        /// kitchen split: test (default), train, val or calib
        #[arg(long, default_value = "test")]
        split: String,
        /// folder for per-episode results (JSONL, resumable), evaluation.json and a plot
        #[arg(long)]
        out: Option<PathBuf>,
        #[command(flatten)]
        model: ModelArgs,
        /// print the report as JSON
        #[arg(long)]
        json: bool,
    },
    /// Run the scripted expert (privileged state) on one split's kitchens (test by default).
    Expert {
        #[arg(long)]
        task: String,
        #[arg(long, default_value_t = 20)]
        episodes: usize,
        /// kitchen split: test (default), train, val or calib. Episode i runs in the split's
        /// i-th kitchen that hosts the task, whatever the seed; no other command uses val
        /// kitchens unless told to, so `--split val` is a held-out check of the expert itself
        #[arg(long, default_value = "test")]
        split: String,
        #[arg(long, default_value = "0")]
        seed: String,
        /// DART noise std on executed actions
        #[arg(long, default_value_t = 0.0)]
        noise: f64,
        /// move pick and place stances by up to this much (m), a fresh draw at every plan
        #[arg(long, default_value_t = 0.0)]
        stance_jitter: f64,
        /// hold at each pick and place stance until the next chunk boundary (tick a multiple
        /// of H = 50) before the arm moves
        #[arg(long)]
        sync_stances: bool,
        /// when a composite's next subgoal begins, free the hand and hold still until the
        /// next chunk boundary
        #[arg(long)]
        sync_subgoals: bool,
        /// of equivalent articulations (any knob of the stove), act on the one nearest the
        /// base (default: the stove's first knob)
        #[arg(long)]
        nearest_knob: bool,
        /// print JSON lines (per episode, then a summary)
        #[arg(long)]
        json: bool,
    },
    /// Collect expert demonstrations on training-split kitchens.
    Collect {
        /// dataset folder
        #[arg(long, default_value = "data/demos")]
        out: PathBuf,
        /// tasks (default: every atomic and composite-seen task)
        #[arg(long)]
        task: Vec<String>,
        #[arg(long, default_value_t = 20)]
        demos: usize,
        #[arg(long, default_value = "0")]
        seed: String,
        /// std of the executed-action noise during a burst (labels stay the expert's clean
        /// actions; training skips chunk windows that contain burst ticks)
        #[arg(long, default_value_t = 0.4)]
        noise: f64,
        /// probability per tick that a noise burst starts (0: noise-free demonstrations)
        #[arg(long, default_value_t = 0.0)]
        burst_rate: f64,
        /// fraction of demonstrations with a light base push as the manipulation phase begins
        /// (the expert's recovery is recorded; the push's ticks are off-label)
        #[arg(long, default_value_t = 0.0)]
        recovery_rate: f64,
        /// ticks recorded after the task succeeds while the expert finishes its last subgoal
        /// (49 = H − 1: every chunk window that starts before the success has real targets)
        #[arg(long, default_value_t = 0)]
        continue_ticks: usize,
        /// move the expert's pick and place stances by up to this much (m), a fresh draw at
        /// every plan, so the arm must reach objects the base did not line up exactly
        #[arg(long, default_value_t = 0.0)]
        stance_jitter: f64,
        /// hold at each pick and place stance until the next chunk boundary before the arm
        /// moves, so every reach starts with a fresh policy call in open-loop execution
        #[arg(long)]
        sync_stances: bool,
        /// when a composite's next subgoal begins, free the hand and hold still until the
        /// next chunk boundary, so every stage starts with a fresh policy call in open-loop
        /// execution
        #[arg(long)]
        sync_subgoals: bool,
        /// of equivalent articulations (any knob of the stove), the expert acts on the one
        /// nearest its base (default: the stove's first knob)
        #[arg(long)]
        nearest_knob: bool,
        /// distinct training kitchens per task
        #[arg(long, default_value_t = 70)]
        kitchens: usize,
        /// TOML config file (its [env] section sets the episodes' initial-state jitter)
        #[arg(long)]
        config: Option<PathBuf>,
        /// override one config key, e.g. --set env.init_base_jitter_m=0.06 (repeatable)
        #[arg(long = "set")]
        sets: Vec<String>,
    },
    /// Train: the whole pipeline (collect, policy, verifier, calibration) with a preset, or
    /// one stage.
    Train {
        #[command(subcommand)]
        stage: Option<TrainStage>,
        /// smoke (minutes) or full, or a path to a preset TOML
        #[arg(long, global = true, default_value = "smoke")]
        preset: String,
        /// output assets folder
        #[arg(long, global = true, default_value = "runs/assets")]
        out: PathBuf,
        /// working folder for datasets
        #[arg(long, global = true, default_value = "runs/work")]
        work: PathBuf,
        #[arg(long, global = true, default_value = "0")]
        seed: String,
        #[arg(long, global = true)]
        config: Option<PathBuf>,
        #[arg(long = "set", global = true)]
        sets: Vec<String>,
    },
    /// Calibrate the verifier's functional conformal threshold for the assets' checkpoints
    /// and report the empirical episode FWER on a held-out nominal pool.
    Calibrate {
        #[arg(long, default_value_t = 0.05)]
        alpha: f64,
        #[arg(long, default_value_t = 200)]
        fit: usize,
        #[arg(long, default_value_t = 400)]
        cal: usize,
        #[arg(long, default_value_t = 200)]
        holdout: usize,
        /// tasks whose nominal episodes form the pools (default: the manifest's tasks)
        #[arg(long)]
        task: Vec<String>,
        #[command(flatten)]
        model: ModelArgs,
    },
    /// Paired comparison of execution modes (CheckVLA vs invocation-matched periodic
    /// replanning vs open loop) on the same clean and perturbed episodes.
    Compare {
        #[arg(long, required = true)]
        task: Vec<String>,
        /// kitchens (test split) and episodes per kitchen
        #[arg(long, default_value_t = 5)]
        kitchens: usize,
        #[arg(long, default_value_t = 2)]
        episodes: usize,
        /// perturbations, each adds a perturbed copy of every clean episode
        #[arg(long)]
        perturb: Vec<String>,
        #[arg(long, default_value = "0")]
        seed: String,
        #[arg(long, default_value = "runs/compare")]
        out: PathBuf,
        #[command(flatten)]
        model: ModelArgs,
    },
    /// Fixed-trigger repair across scheduled latencies d_lat, from identical first-trigger
    /// snapshots.
    SweepLatency {
        #[arg(long, required = true)]
        task: Vec<String>,
        #[arg(long, default_value_t = 5)]
        kitchens: usize,
        #[arg(long, default_value_t = 2)]
        episodes: usize,
        #[arg(long)]
        perturb: Vec<String>,
        /// comma-separated d_lat values
        #[arg(long, default_value = "0,1,2,3,5,8,10")]
        d_lat: String,
        #[arg(long, default_value = "0")]
        seed: String,
        #[arg(long, default_value = "runs/sweep-latency")]
        out: PathBuf,
        #[command(flatten)]
        model: ModelArgs,
    },
    /// Plot a loss curve (a JSON array of per-step losses, as `train` writes) to PNG, or a
    /// per-channel loss log (`policy_channel_loss.json`) with one line per channel.
    PlotLoss {
        #[arg(long)]
        input: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value = "training loss")]
        title: String,
    },
    /// Throughput benchmarks.
    Bench {
        #[command(subcommand)]
        what: BenchCommand,
    },
    /// Write the MJCF of a procedurally generated kitchen (it loads in MuJoCo itself).
    Kitchen {
        /// kitchen seed (non-negative integer)
        #[arg(long)]
        seed: String,
        /// output path of the MJCF file
        #[arg(long)]
        out: PathBuf,
        /// also write the kitchen spec (stations, regions, objects) as JSON here
        #[arg(long)]
        spec: Option<PathBuf>,
    },
    /// List the tasks: kind, instruction, subtask prompts, horizon.
    Tasks {
        /// print JSON instead of a table
        #[arg(long)]
        json: bool,
    },
    /// Print the event timeline of an MCAP episode log.
    Replay {
        /// the .mcap file written by `run --log`
        path: PathBuf,
    },
    /// Print the resolved configuration (defaults, then --config, then --set).
    Config {
        #[arg(long)]
        config: Option<PathBuf>,
        /// override one key, e.g. --set control.d_lat_ticks=5 (repeatable)
        #[arg(long = "set")]
        sets: Vec<String>,
    },
    /// Print versions of checkvla and the MuJoCo library it runs on.
    Version,
}

#[derive(Subcommand)]
enum TrainStage {
    /// Train only the policy on a demonstration dataset.
    Policy {
        /// demonstration folders (repeat the flag to train on several)
        #[arg(long, default_value = "data/demos")]
        data: Vec<PathBuf>,
        /// fine-tune the policy of this assets folder instead of starting from scratch (with
        /// the preset's [handover] steps and learning rate); without it, a preset with an
        /// [anneal] phase trains [policy] into WORK/policy-round0 and then [anneal] into --out
        #[arg(long)]
        init: Option<PathBuf>,
    },
    /// Collect handover demonstrations (the policy in --out drives, then the expert takes
    /// over) into WORK/handover, with the preset's [handover] settings.
    Handover,
    /// Train the monitor's encoder on nominal rollouts of the trained policy (generated once
    /// into the work folder).
    Encoder,
    /// Train the world model (needs the encoder).
    WorldModel,
    /// Fit span statistics and train the risk head (needs encoder and world model).
    RiskHead,
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Full-loop throughput (policy, monitor, controllers, observations, physics) against raw
    /// mj_step on the same episodes: one episode at a time (the monitor overlapped with the
    /// physics step on the second core unless --sequential), wall and CPU time.
    Loop {
        #[arg(long, default_value = "open-drawer")]
        task: String,
        #[arg(long, default_value = "checkvla")]
        mode: String,
        #[arg(long, default_value_t = 4)]
        episodes: usize,
        #[command(flatten)]
        model: ModelArgs,
        /// do not overlap the monitor with the physics step (same results, for comparison)
        #[arg(long)]
        sequential: bool,
        #[arg(long)]
        json: bool,
    },
    /// Raw mj_step throughput of a model on one core (the reference for loop overhead).
    Physics {
        /// MJCF file to measure (default: the built-in probe scene)
        #[arg(long)]
        mjcf: Option<PathBuf>,
        /// number of physics steps to time
        #[arg(long, default_value_t = 20_000)]
        steps: usize,
        /// print one JSON object instead of text
        #[arg(long)]
        json: bool,
    },
}

fn main() {
    // `checkvla config | head` and the like: a closed stdout ends the process quietly, as it
    // does other command-line tools, instead of a panic in `println!`
    #[cfg(unix)]
    // SAFETY: restores the default disposition of SIGPIPE before any other thread exists
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    let cli = Cli::parse();
    if let Err(e) = run(cli) {
        eprintln!("error: {}", error_chain(&e));
        std::process::exit(1);
    }
}

/// The error and its causes joined by ": ", skipping a cause whose text the message before it
/// already ends with (error types that print their source inline).
fn error_chain(e: &anyhow::Error) -> String {
    let mut out = String::new();
    let mut prev = String::new();
    for cause in e.chain() {
        let msg = cause.to_string();
        if !prev.is_empty() && prev.ends_with(&msg) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&msg);
        prev = msg;
    }
    out
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Run {
            task,
            mode,
            episodes,
            seed,
            perturb,
            d_lat,
            log,
            out,
            json,
            model,
            split,
        } => {
            use checkvla::experiments::run;
            let split =
                checkvla::kitchen::layout::Split::parse(&split).map_err(anyhow::Error::msg)?;
            let mut settings = model.settings()?;
            if let Some(d) = d_lat {
                settings.control.d_lat_ticks = d;
            }
            checkvla::kitchen::tasks::task(&task)?;
            let mode = run::parse_mode(&mode)?;
            let args = run::RunArgs {
                task,
                mode,
                episodes,
                seed: parse_seed(&seed)?,
                perturb,
                log,
                out,
                assets: model.paths(),
                split,
            };
            let (rows, summary) = run::run(&args, &settings)?;
            for r in &rows {
                if json {
                    println!("{}", serde_json::to_string(r)?);
                } else {
                    println!(
                        "episode seed {:>5} kitchen {:>4}: {:<7} {:>4} ticks, {:>2} policy calls, {} interventions{}{}",
                        r.episode_seed,
                        r.kitchen_seed,
                        if r.success { "success" } else { "failure" },
                        r.ticks,
                        r.policy_calls,
                        r.interventions,
                        r.onset_tick.map(|t| format!(", perturbation at tick {t}")).unwrap_or_default(),
                        r.grasps
                            .map(|g| format!(
                                ", object grasped {g}x{}",
                                if r.lifted == Some(true) { " and lifted" } else { "" }
                            ))
                            .unwrap_or_default()
                    );
                }
            }
            if json {
                println!("{}", serde_json::to_string(&summary)?);
            } else {
                println!(
                    "{} [{}]: success {}/{} = {:.1}% (95% CI {:.1}-{:.1}%), {:.2} policy calls/episode, {:.2} interventions/episode, {} sim_unstable",
                    summary.task,
                    summary.mode,
                    summary.successes,
                    summary.episodes,
                    100.0 * summary.success_rate,
                    100.0 * summary.success_interval_95.0,
                    100.0 * summary.success_interval_95.1,
                    summary.policy_calls_per_episode,
                    summary.interventions_per_episode,
                    summary.sim_unstable
                );
            }
        }
        Command::Evaluate {
            task,
            mode,
            episodes,
            seed,
            split,
            out,
            model,
            json,
        } => {
            use checkvla::experiments::{evaluate, run};
            let split =
                checkvla::kitchen::layout::Split::parse(&split).map_err(anyhow::Error::msg)?;
            let settings = model.settings()?;
            let args = evaluate::EvalArgs {
                tasks: tasks_or(&task, checkvla::kitchen::tasks::registry)?,
                mode: run::parse_mode(&mode)?,
                episodes,
                seed: parse_seed(&seed)?,
                split,
                out: out.clone(),
                assets: model.paths(),
            };
            let report = evaluate::evaluate(&args, &settings)?;
            if json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                for l in report.lines() {
                    println!("{l}");
                }
                if let Some(dir) = &out {
                    println!(
                        "wrote {} and evaluation.png",
                        dir.join("evaluation.json").display()
                    );
                }
            }
        }
        Command::Expert {
            task,
            episodes,
            split,
            seed,
            noise,
            stance_jitter,
            sync_stances,
            sync_subgoals,
            nearest_knob,
            json,
        } => {
            use checkvla::kitchen::expert::{run_expert_episodes, ExpertConfig};
            let def = checkvla::kitchen::tasks::task(&task)?;
            let split =
                checkvla::kitchen::layout::Split::parse(&split).map_err(anyhow::Error::msg)?;
            let kitchens = checkvla::experiments::run::host_kitchens(&def, split, episodes);
            let seeds: Vec<u64> = (0..episodes)
                .map(|i| kitchens[i % kitchens.len()])
                .collect();
            let (rows, summary) = run_expert_episodes(
                &task,
                &seeds,
                parse_seed(&seed)?,
                noise,
                &ExpertConfig {
                    stance_jitter_m: stance_jitter,
                    stance_sync_period: checkvla::experiments::collect::CollectConfig {
                        sync_stances,
                        ..Default::default()
                    }
                    .stance_sync_period(),
                    subgoal_sync_period: checkvla::experiments::collect::CollectConfig {
                        sync_subgoals,
                        ..Default::default()
                    }
                    .subgoal_sync_period(),
                    nearest_articulation: nearest_knob,
                    ..ExpertConfig::default()
                },
            )?;
            for r in &rows {
                if json {
                    println!("{}", serde_json::to_string(r)?);
                } else {
                    println!(
                        "kitchen {:>4} episode seed {:>20}: {:?} in {} ticks{}",
                        r.kitchen_seed,
                        r.episode_seed,
                        r.status,
                        r.ticks,
                        r.skipped
                            .as_ref()
                            .map(|s| format!(" (skipped: {s})"))
                            .unwrap_or_default()
                    );
                }
            }
            if json {
                println!("{}", serde_json::to_string(&summary)?);
            } else {
                println!(
                    "{}: success {}/{} ({:.1}%), mean length {:.0} ticks, {} sim_unstable, {} skipped, {:.0} ticks/s",
                    summary.task,
                    summary.successes,
                    summary.episodes,
                    100.0 * summary.success_rate,
                    summary.mean_ticks,
                    summary.sim_unstable,
                    summary.skipped,
                    summary.ticks_per_s
                );
            }
        }
        Command::PerturbStudy {
            task,
            family,
            severity,
            episodes,
            seed,
            split,
            json,
            out,
        } => {
            use checkvla::experiments::perturb_study::perturbation_replays;
            use checkvla::kitchen::perturb::{Family, Severity};
            let tasks = tasks_or_training(&task)?;
            let families = if family.is_empty() {
                Family::ALL.to_vec()
            } else {
                family
                    .iter()
                    .map(|f| Family::parse(f))
                    .collect::<Result<Vec<_>>>()?
            };
            let severity = Severity::parse(&severity)?;
            let split =
                checkvla::kitchen::layout::Split::parse(&split).map_err(anyhow::Error::msg)?;
            if let Some(d) = &out {
                std::fs::create_dir_all(d)?;
            }
            let results = out.as_ref().map(|d| d.join("replays.jsonl"));
            let seed = parse_seed(&seed)?;
            if let Some(r) = &results {
                // the replays' job ids are positions in the (task, kitchen) list, so every
                // option that shapes it is part of what the rows depend on; the replays run
                // the expert alone, with no checkpoint and no settings
                let identity = serde_json::json!({
                    "command": "perturb-study",
                    "tasks": tasks.iter().map(|t| t.name).collect::<Vec<_>>(),
                    "families": families.iter().map(|f| f.as_str()).collect::<Vec<_>>(),
                    "severity": severity.as_str(),
                    "episodes": episodes,
                    "seed": seed,
                    "split": format!("{split:?}"),
                    "predicates": checkvla::kitchen::tasks::PREDICATES_VERSION,
                });
                // no configuration file is written, so a folder without the record (made
                // before it existed) is refused rather than resumed
                checkvla::experiments::batch::claim_results(r, &identity, &identity.to_string())?;
            }
            let (rows, summary) = perturbation_replays(
                &tasks,
                &families,
                severity,
                episodes,
                seed,
                split,
                results.as_deref(),
            )?;
            if let Some(d) = &out {
                std::fs::write(
                    d.join("summary.json"),
                    serde_json::to_string_pretty(&summary)?,
                )?;
            }
            for r in &rows {
                if json {
                    println!("{}", serde_json::to_string(r)?);
                }
            }
            for s in &summary {
                if json {
                    println!("{}", serde_json::to_string(s)?);
                } else {
                    println!(
                        "{:<18} {:<9} fail {:>3}/{:<3} = {:>5.1}%  ({} not fired)  {}",
                        s.family,
                        if s.benign { "benign" } else { "disrupt" },
                        s.failures,
                        s.replays,
                        100.0 * s.fail_rate,
                        s.not_fired,
                        if s.meets_target {
                            "meets target"
                        } else {
                            "below target"
                        }
                    );
                }
            }
        }
        Command::Collect {
            out,
            task,
            demos,
            seed,
            noise,
            burst_rate,
            recovery_rate,
            continue_ticks,
            stance_jitter,
            sync_stances,
            sync_subgoals,
            nearest_knob,
            kitchens,
            config,
            sets,
        } => {
            use checkvla::experiments::collect::{collect, CollectConfig};
            let tasks = tasks_or_training(&task)?;
            let cfg = CollectConfig {
                demos_per_task: demos,
                noise_std: noise,
                burst_rate_per_tick: burst_rate,
                kitchens_per_task: kitchens,
                recovery_rate,
                continue_ticks,
                stance_jitter_m: stance_jitter,
                sync_stances,
                sync_subgoals,
                nearest_knob,
                ..Default::default()
            };
            let settings = checkvla::settings::Settings::load(config.as_deref(), &sets)?;
            let seed = parse_seed(&seed)?;
            let report = collect(&out, &tasks, seed, &cfg, &settings.env)?;
            let manifest = checkvla::dataset::Manifest {
                version: checkvla::dataset::DATASET_VERSION,
                command: std::env::args().collect::<Vec<_>>().join(" "),
                kind: format!("scripted-expert demonstrations, DART noise {noise}"),
                counts: report.kept.clone(),
                kitchen_seeds: Vec::new(),
                settings_hash: settings.hash(),
                env: Some(serde_json::to_value(&settings.env)?),
                policy: None,
                collect: Some(checkvla::experiments::collect::recipe(&cfg, seed)?),
            };
            checkvla::dataset::write_manifest(&out, &manifest)?;
            for (t, n) in &report.kept {
                println!(
                    "{t}: {n} demonstrations ({} attempts)",
                    report.attempts.get(t).copied().unwrap_or(*n)
                );
            }
        }
        Command::Train {
            stage,
            preset,
            out,
            work,
            seed,
            config,
            sets,
        } => {
            use checkvla::experiments::{assets::AssetPaths, pipeline};
            let preset_path = match preset.as_str() {
                "smoke" | "full" => std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                    .join(format!("configs/presets/{preset}.toml")),
                p => PathBuf::from(p),
            };
            if !preset_path.exists() {
                anyhow::bail!(
                    "unknown preset `{preset}`: use smoke, full, or a path to a preset TOML"
                );
            }
            let p: pipeline::Preset = checkvla::config::resolve(Some(&preset_path), &[])?;
            p.check()
                .with_context(|| format!("preset {}", preset_path.display()))?;
            let settings = checkvla::settings::Settings::load(config.as_deref(), &sets)?;
            let out = AssetPaths::new(&out);
            let seed = parse_seed(&seed)?;
            match stage {
                Some(TrainStage::Policy { data, init }) => {
                    let dirs: Vec<&std::path::Path> = data.iter().map(|d| d.as_path()).collect();
                    for d in &dirs {
                        checkvla::dataset::warn_env_differences(d, &settings.env)?;
                    }
                    let defs = p.task_defs()?;
                    let names: Vec<&str> = defs.iter().map(|t| t.name).collect();
                    let init = match init {
                        Some(dir) => Some(
                            checkvla::experiments::assets::load_policy(&AssetPaths::new(&dir))?.0,
                        ),
                        None => None,
                    };
                    let (_, hash, losses) = if init.is_some() {
                        let cfg = p.handover_policy();
                        pipeline::train_policy_stage(
                            &dirs,
                            &names,
                            &out,
                            &cfg,
                            init.as_ref(),
                            seed,
                        )?
                    } else if p.anneal.steps > 0 {
                        // two phases, as the pipeline trains them: [policy] into
                        // WORK/policy-round0, then [anneal] from it into --out
                        let first = AssetPaths::new(&work.join("policy-round0"));
                        let (c, h, _) = pipeline::train_policy_stage(
                            &dirs, &names, &first, &p.policy, None, seed,
                        )?;
                        println!("first phase: policy {h} in {}", first.policy().display());
                        let r = pipeline::train_policy_stage(
                            &dirs,
                            &names,
                            &out,
                            &p.anneal_policy(),
                            Some(&c),
                            seed ^ pipeline::ANNEAL_SEED_TAG,
                        )?;
                        pipeline::join_phase_logs(&first, &out)?;
                        r
                    } else {
                        pipeline::train_policy_stage(&dirs, &names, &out, &p.policy, None, seed)?
                    };
                    println!(
                        "policy {} written to {}: loss {:.4} -> {:.4}",
                        hash,
                        out.policy().display(),
                        losses.first().copied().unwrap_or(f64::NAN),
                        losses.last().copied().unwrap_or(f64::NAN)
                    );
                }
                Some(TrainStage::Handover) => {
                    let (ckpt, hash) = checkvla::experiments::assets::load_policy(&out)?;
                    let dir = work.join("handover");
                    let r = checkvla::experiments::handover::collect_handover(
                        &dir,
                        &p.task_defs()?,
                        &ckpt,
                        seed,
                        &p.handover,
                        &settings,
                    )?;
                    println!(
                        "handover demonstrations of policy {hash} in {}: {:?} (attempts {:?})",
                        dir.display(),
                        r.kept,
                        r.attempts
                    );
                }
                Some(TrainStage::Encoder) => println!(
                    "{}",
                    pipeline::verifier_stage("encoder", &out, &work, &p, &settings, seed)?
                ),
                Some(TrainStage::WorldModel) => println!(
                    "{}",
                    pipeline::verifier_stage("world-model", &out, &work, &p, &settings, seed)?
                ),
                Some(TrainStage::RiskHead) => println!(
                    "{}",
                    pipeline::verifier_stage("risk-head", &out, &work, &p, &settings, seed)?
                ),
                None => {
                    let cmd = std::env::args().collect::<Vec<_>>().join(" ");
                    let m = pipeline::pipeline(&out, &work, &p, &settings, seed, &cmd)?;
                    match (&m.calibration, &m.calibration_error) {
                        (Some(c), _) => {
                            for l in c.lines() {
                                println!("{l}");
                            }
                        }
                        (None, Some(e)) => eprintln!(
                            "warning: no calibration was made ({e}); open-loop, periodic and shadow runs work, checkvla mode needs `checkvla calibrate` with a policy that succeeds"
                        ),
                        (None, None) => {}
                    }
                    println!(
                        "assets written to {} (manifest {})",
                        out.root.display(),
                        out.manifest().display()
                    );
                }
            }
        }
        Command::Calibrate {
            alpha,
            fit,
            cal,
            holdout,
            task,
            model,
        } => {
            use checkvla::experiments::{assets as a, pipeline};
            let settings = model.settings()?;
            let paths = model.paths();
            let (ckpt, hash) = a::load_policy(&paths)?;
            let monitor = a::load_monitor(&paths)?;
            let tasks = if task.is_empty() {
                let m: serde_json::Value = std::fs::read_to_string(paths.manifest())
                    .ok()
                    .and_then(|t| serde_json::from_str(&t).ok())
                    .unwrap_or_default();
                let names: Vec<String> = m["preset"]["tasks"]
                    .as_array()
                    .map(|v| {
                        v.iter()
                            .filter_map(|x| x.as_str().map(String::from))
                            .collect()
                    })
                    .unwrap_or_default();
                if names.is_empty() {
                    checkvla::experiments::collect::training_tasks()
                } else {
                    names
                        .iter()
                        .map(|t| checkvla::kitchen::tasks::task(t))
                        .collect::<Result<Vec<_>>>()?
                }
            } else {
                task.iter()
                    .map(|t| checkvla::kitchen::tasks::task(t))
                    .collect::<Result<Vec<_>>>()?
            };
            let cfg = pipeline::CalibrateConfig {
                alpha,
                n_fit: fit,
                n_cal: cal,
                n_holdout: holdout,
                ..Default::default()
            };
            let report =
                pipeline::calibrate_stage(&paths, &ckpt, &hash, &monitor, &tasks, &settings, &cfg)?;
            for l in report.lines() {
                println!("{l}");
            }
            println!("calibration written to {}", paths.calibration().display());
        }
        Command::Compare {
            task,
            kitchens,
            episodes,
            perturb,
            seed,
            out,
            model,
        } => {
            use checkvla::experiments::compare;
            let settings = model.settings()?;
            let (models, units) = paired_units(
                &model, &settings, &task, kitchens, episodes, &seed, &perturb,
            )?;
            let (make_policy, make_monitor) = factories(&models)?;
            std::fs::create_dir_all(&out)?;
            claim_paired_results(
                &out.join("episodes.jsonl"),
                "compare",
                &units,
                serde_json::to_value(compare::CompareOptions::default())?,
                &settings,
                &models,
            )?;
            let c = compare::run_kitchen_comparison(
                &units,
                &compare::CompareOptions::default(),
                &settings,
                Some(&out.join("episodes.jsonl")),
                make_policy,
                make_monitor,
            )?;
            for p in c.write(&out)? {
                println!("wrote {}", p.display());
            }
        }
        Command::SweepLatency {
            task,
            kitchens,
            episodes,
            perturb,
            d_lat,
            seed,
            out,
            model,
        } => {
            use checkvla::experiments::paired;
            let settings = model.settings()?;
            let d_lats: Vec<u32> = d_lat
                .split(',')
                .map(|x| {
                    x.trim().parse::<u32>().map_err(|_| {
                        anyhow::anyhow!("--d-lat expects comma-separated integers, got `{x}`")
                    })
                })
                .collect::<Result<_>>()?;
            let (models, units) = paired_units(
                &model, &settings, &task, kitchens, episodes, &seed, &perturb,
            )?;
            let (make_policy, make_monitor) = factories(&models)?;
            std::fs::create_dir_all(&out)?;
            claim_paired_results(
                &out.join("branches.jsonl"),
                "sweep-latency",
                &units,
                serde_json::to_value(paired::BranchStudyOptions::latency_sweep(&d_lats))?,
                &settings,
                &models,
            )?;
            let study = paired::run_kitchen_branch_study(
                &units,
                &paired::BranchStudyOptions::latency_sweep(&d_lats),
                &settings,
                Some(&out.join("branches.jsonl")),
                make_policy,
                make_monitor,
            )?;
            for p in study.write(&out)? {
                println!("wrote {}", p.display());
            }
        }
        Command::PlotLoss { input, out, title } => {
            let text = std::fs::read_to_string(&input)
                .with_context(|| format!("reading {}", input.display()))?;
            use checkvla::experiments::pipeline::{write_loss_plot, ChannelLossLog};
            if let Ok(log) = serde_json::from_str::<ChannelLossLog>(&text) {
                log.write_plot(&out, &title)?;
            } else {
                let losses: Vec<f64> = serde_json::from_str(&text).with_context(|| {
                    format!(
                        "{} is neither a JSON array of losses (policy_loss.json) nor a \
                         per-channel loss log (policy_channel_loss.json)",
                        input.display()
                    )
                })?;
                write_loss_plot(&out, &title, &losses)?;
            }
            println!("wrote {}", out.display());
        }
        Command::Kitchen { seed, out, spec } => {
            let seed = parse_seed(&seed)?;
            let (kspec, xml) = checkvla::kitchen::generate(seed);
            // compile it before writing, so a written file is known to load
            checkvla::mujoco::Model::from_xml_str(&format!("kitchen-{seed}"), &xml)?;
            std::fs::write(&out, &xml).with_context(|| format!("writing {}", out.display()))?;
            if let Some(p) = spec {
                std::fs::write(&p, serde_json::to_string_pretty(&kspec)?)
                    .with_context(|| format!("writing {}", p.display()))?;
            }
            println!(
                "kitchen {seed} ({} split): {} stations, {} objects -> {}",
                kspec.split.as_str(),
                kspec.stations.len(),
                kspec.objects.len(),
                out.display()
            );
        }
        Command::Tasks { json } => {
            let all = checkvla::kitchen::tasks::registry();
            if json {
                let rows: Vec<serde_json::Value> = all
                    .iter()
                    .map(|t| {
                        serde_json::json!({
                            "name": t.name,
                            "kind": t.kind.as_str(),
                            "instruction": t.instruction,
                            "subtasks": t.steps.iter().map(|s| s.prompt("{object}")).collect::<Vec<_>>(),
                            "horizon_ticks": t.horizon_ticks(),
                            "base_motion": t.needs_base_motion(),
                        })
                    })
                    .collect();
                println!("{}", serde_json::to_string_pretty(&rows)?);
            } else {
                println!(
                    "{:<26} {:<17} {:>7}  instruction / subtasks",
                    "task", "kind", "horizon"
                );
                for t in &all {
                    println!(
                        "{:<26} {:<17} {:>7}  {}",
                        t.name,
                        t.kind.as_str(),
                        t.horizon_ticks(),
                        t.instruction
                    );
                    if t.steps.len() > 1 {
                        for s in &t.steps {
                            println!("{:<52}  - {}", "", s.prompt("{object}"));
                        }
                    }
                }
            }
        }
        Command::Replay { path } => {
            for line in checkvla::log::replay_timeline(&path)? {
                println!("{line}");
            }
        }
        Command::Config { config, sets } => {
            let s = checkvla::settings::Settings::load(config.as_deref(), &sets)?;
            print!("{}", checkvla::config::to_toml(&s)?);
        }
        Command::Version => {
            println!(
                "checkvla {} (MuJoCo library {}, header {})",
                env!("CARGO_PKG_VERSION"),
                checkvla::mujoco::library_version(),
                checkvla::mujoco::HEADER_VERSION
            );
        }
        Command::Bench {
            what:
                BenchCommand::Loop {
                    task,
                    mode,
                    episodes,
                    model,
                    sequential,
                    json,
                },
        } => {
            use checkvla::experiments::run;
            let settings = model.settings()?;
            let mode = run::parse_mode(&mode)?;
            let specs = run::episode_specs(
                &task,
                mode,
                episodes,
                0,
                None,
                checkvla::kitchen::Split::Test,
            )?;
            let models = run::Models::load(&model.paths(), mode, &settings)?;
            let r = checkvla::bench::loop_vs_physics(&specs, &settings, &models, sequential)?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!(
                    "{} [{}], {} episodes, {} ticks: loop {:.2} s ({:.0} ticks/s), raw mj_step {:.2} s ({:.0} steps/s): the loop keeps {:.2} of raw physics throughput",
                    r.task, r.mode, r.episodes, r.ticks, r.loop_s, r.loop_ticks_per_s, r.raw_s, r.raw_steps_per_s, r.throughput_ratio
                );
                println!(
                    "where the loop's time goes: mj_step {:.2} s, rest of the kitchen and loop {:.2} s, policy {:.2} s, monitor {:.2} s ({})",
                    r.raw_s,
                    (r.env_and_loop_s - r.raw_s).max(0.0),
                    r.policy_s,
                    r.monitor_s,
                    if r.overlapped { "overlapped with the physics step" } else { "in sequence" }
                );
                println!(
                    "CPU: the loop used {:.2} CPU s: {:.2} of raw physics throughput per CPU second",
                    r.loop_cpu_s, r.cpu_throughput_ratio
                );
            }
        }
        Command::Bench {
            what: BenchCommand::Physics { mjcf, steps, json },
        } => {
            let model = checkvla::bench::load_bench_model(mjcf.as_deref())?;
            let r = checkvla::bench::physics(model, steps)?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!(
                    "model {}: nq {} nv {} nu {}, timestep {} s, {} steps in {:.3} s: {:.0} steps/s ({:.1}x real time), {:.1} contacts/step, {} unstable steps",
                    r.model, r.nq, r.nv, r.nu, r.timestep_s, r.steps, r.wall_s, r.steps_per_s, r.realtime_factor, r.mean_contacts, r.unstable_steps
                );
            }
        }
    }
    Ok(())
}

/// The named tasks, or every atomic and composite-seen task when none is named.
fn tasks_or_training(names: &[String]) -> Result<Vec<checkvla::kitchen::tasks::TaskDef>> {
    tasks_or(names, checkvla::experiments::collect::training_tasks)
}

/// The named tasks (each checked), or `default()` when none is named.
fn tasks_or(
    names: &[String],
    default: impl FnOnce() -> Vec<checkvla::kitchen::tasks::TaskDef>,
) -> Result<Vec<checkvla::kitchen::tasks::TaskDef>> {
    if names.is_empty() {
        return Ok(default());
    }
    names
        .iter()
        .map(|t| checkvla::kitchen::tasks::task(t))
        .collect()
}

/// A seed given on the command line: a non-negative integer.
fn parse_seed(s: &str) -> Result<u64> {
    s.trim().parse::<u64>().map_err(|_| {
        anyhow::anyhow!("malformed seed `{s}`: a seed is a non-negative integer such as 0 or 1234")
    })
}

/// Per-episode policy and monitor factories over loaded models (validated once here, so the
/// factories cannot fail later).
#[allow(clippy::type_complexity)]
fn factories(
    models: &checkvla::experiments::run::Models,
) -> Result<(
    impl Fn() -> checkvla_policy::CheckVlaPolicy + Sync + '_,
    impl Fn() -> checkvla_verifier::monitor::CheckVlaMonitor + Sync + '_,
)> {
    use checkvla_verifier::monitor::CheckVlaMonitor;
    let monitor = models
        .monitor
        .clone()
        .context("these modes need the verifier's monitor bundle")?;
    CheckVlaMonitor::new(std::sync::Arc::clone(&monitor), models.trigger.clone())?;
    let make_policy = move || models.new_policy();
    let make_monitor = move || {
        CheckVlaMonitor::new(std::sync::Arc::clone(&monitor), models.trigger.clone())
            .expect("validated above")
    };
    Ok((make_policy, make_monitor))
}

/// The checkpoints and the paired units (test-split kitchens that host the first task) of a
/// `compare` or `sweep-latency` run.
/// Record what a paired study's rows depend on beside its results file and refuse to resume
/// one made under another (`batch::claim_results`): the units, the study's options, the
/// settings and the checkpoints.
fn claim_paired_results(
    results: &std::path::Path,
    command: &str,
    units: &[checkvla::experiments::compare::PairedSpec],
    options: serde_json::Value,
    settings: &checkvla::settings::Settings,
    models: &checkvla::experiments::run::Models,
) -> Result<()> {
    let identity = serde_json::json!({
        "command": command,
        "units": units,
        "options": options,
        "settings": settings.hash(),
        "models": models.provenance,
    });
    checkvla::experiments::batch::claim_results(
        results,
        &identity,
        &checkvla::config::to_toml(settings)?,
    )
}

fn paired_units(
    model: &ModelArgs,
    settings: &checkvla::settings::Settings,
    tasks: &[String],
    kitchens: usize,
    episodes: usize,
    seed: &str,
    perturb: &[String],
) -> Result<(
    checkvla::experiments::run::Models,
    Vec<checkvla::experiments::compare::PairedSpec>,
)> {
    use checkvla::experiments::{compare, run};
    let models = run::Models::load(
        &model.paths(),
        checkvla_control::ExecutionMode::CheckVla,
        settings,
    )?;
    let def = checkvla::kitchen::tasks::task(&tasks[0])?;
    let ks = run::host_kitchens(&def, checkvla::kitchen::Split::Test, kitchens);
    let units = compare::paired_specs(tasks, &ks, episodes, parse_seed(seed)?, perturb)?;
    Ok((models, units))
}
