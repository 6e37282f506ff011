//! The `checkvla` command line: a thin layer that parses arguments, calls the library and
//! prints results. Errors are reported once, here, as one readable message.

use std::path::PathBuf;

use anyhow::Result;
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
    /// Throughput benchmarks.
    Bench {
        #[command(subcommand)]
        what: BenchCommand,
    },
    /// Print the event timeline of an MCAP episode log.
    Replay {
        /// the .mcap file written by `run --log`
        path: PathBuf,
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
        Command::Replay { path } => {
            for line in checkvla::log::replay_timeline(&path)? {
                println!("{line}");
            }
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
