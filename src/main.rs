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
        /// folder with checkpoints and calibration (default: the shipped assets/)
        #[arg(long)]
        assets: Option<PathBuf>,
        #[arg(long)]
        config: Option<PathBuf>,
        /// override one config key, e.g. --set control.s_min_ticks=4 (repeatable)
        #[arg(long = "set")]
        sets: Vec<String>,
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
enum BenchCommand {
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
    let cli = Cli::parse();
    if let Err(e) = run(cli) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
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
            assets,
            config,
            sets,
        } => {
            use checkvla::experiments::{assets::AssetPaths, run};
            let mut settings = checkvla::settings::Settings::load(config.as_deref(), &sets)?;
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
                assets: assets
                    .map(|p| AssetPaths::new(&p))
                    .unwrap_or_else(AssetPaths::shipped),
            };
            let (rows, summary) = run::run(&args, &settings)?;
            for r in &rows {
                if json {
                    println!("{}", serde_json::to_string(r)?);
                } else {
                    println!(
                        "episode seed {:>5} kitchen {:>4}: {:<7} {:>4} ticks, {:>2} policy calls, {} interventions{}",
                        r.episode_seed,
                        r.kitchen_seed,
                        if r.success { "success" } else { "failure" },
                        r.ticks,
                        r.policy_calls,
                        r.interventions,
                        r.onset_tick.map(|t| format!(", perturbation at tick {t}")).unwrap_or_default()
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

/// A seed given on the command line: a non-negative integer.
fn parse_seed(s: &str) -> Result<u64> {
    s.trim().parse::<u64>().map_err(|_| {
        anyhow::anyhow!("malformed seed `{s}`: a seed is a non-negative integer such as 0 or 1234")
    })
}
