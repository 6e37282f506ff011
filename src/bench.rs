//! `checkvla bench`: throughput measurements that later budgets compare against.
//! `physics` measures raw `mj_step` on one core for a model, with no control logic at all.

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result};
use serde::Serialize;

use crate::mujoco::{Data, Model};

/// The built-in probe scene (assets/mjcf/probe.xml), compiled into the binary.
pub const PROBE_MJCF: &str = include_str!("../assets/mjcf/probe.xml");

#[derive(Debug, Serialize)]
pub struct PhysicsBench {
    pub model: String,
    pub nq: usize,
    pub nv: usize,
    pub nu: usize,
    pub timestep_s: f64,
    pub steps: usize,
    pub wall_s: f64,
    pub steps_per_s: f64,
    /// simulated seconds per wall-clock second
    pub realtime_factor: f64,
    pub mean_contacts: f64,
    pub unstable_steps: usize,
}

/// Step `model` `steps` times from its default state with a smooth, deterministic control
/// pattern inside each actuator's range (so contacts and actuators stay active), on this thread.
pub fn physics(model: Arc<Model>, steps: usize) -> Result<PhysicsBench> {
    let mut data = Data::new(&model)?;
    let nu = model.nu();
    let ranges: Vec<(f64, f64)> = (0..nu)
        .map(|a| {
            model
                .actuator_ctrlrange(crate::mujoco::ActuatorId(a))
                .unwrap_or((-1.0, 1.0))
        })
        .collect();
    // settle for one simulated second, not timed
    data.step_n((1.0 / model.timestep_s()) as usize)?;
    let mut contacts = 0usize;
    let mut unstable = 0usize;
    let start = Instant::now();
    for i in 0..steps {
        let phase = i as f64 * model.timestep_s();
        for (a, (lo, hi)) in ranges.iter().enumerate() {
            let mid = 0.5 * (lo + hi);
            let amp = 0.25 * (hi - lo);
            data.ctrl_mut()[a] = mid + amp * (0.7 * phase + a as f64).sin();
        }
        let r = data.step()?;
        if r.is_unstable() {
            unstable += 1;
        }
        contacts += data.ncon();
    }
    let wall_s = start.elapsed().as_secs_f64();
    Ok(PhysicsBench {
        model: model.name().to_string(),
        nq: model.nq(),
        nv: model.nv(),
        nu,
        timestep_s: model.timestep_s(),
        steps,
        wall_s,
        steps_per_s: steps as f64 / wall_s,
        realtime_factor: steps as f64 * model.timestep_s() / wall_s,
        mean_contacts: contacts as f64 / steps.max(1) as f64,
        unstable_steps: unstable,
    })
}

/// Load the model a bench names: an MJCF file, or the built-in probe.
pub fn load_bench_model(mjcf: Option<&Path>) -> Result<Arc<Model>> {
    let model = match mjcf {
        Some(p) => Model::from_file(p).with_context(|| format!("loading {}", p.display()))?,
        None => Model::from_xml_str("probe", PROBE_MJCF)?,
    };
    Ok(Arc::new(model))
}

/// Full-loop throughput against raw physics on the same episodes.
#[derive(Debug, Serialize)]
pub struct LoopBench {
    pub task: String,
    pub mode: String,
    pub episodes: usize,
    pub ticks: u64,
    pub physics_steps: u64,
    /// wall time of the full loop (env + controllers + observations + policy + monitor)
    pub loop_s: f64,
    /// wall time of the same number of raw mj_step calls on the same kitchens
    pub raw_s: f64,
    pub loop_ticks_per_s: f64,
    pub raw_steps_per_s: f64,
    /// of `loop_s`: inside the policy (features and chunk sampling), inside the monitor (when
    /// overlapped, it runs beside the physics step and is not part of the rest), and the rest
    /// (kitchen physics, controllers, observations, loop logic; `raw_s` of it is mj_step)
    pub policy_s: f64,
    pub monitor_s: f64,
    pub env_and_loop_s: f64,
    /// raw_s / loop_s: the fraction of raw physics throughput the loop keeps (budget ≥ 0.85)
    pub throughput_ratio: f64,
    /// the monitor ran overlapped with the physics step (on a second rayon worker)
    pub overlapped: bool,
    /// CPU time of the process during the loop (all threads) and during the raw replay
    pub loop_cpu_s: f64,
    pub raw_cpu_s: f64,
    /// raw_cpu_s / loop_cpu_s: the fraction of raw physics throughput per CPU second, what a
    /// machine whose every core runs episodes (calibrate, studies) gets; unlike the wall-time
    /// ratio it is not skewed by other load on the machine
    pub cpu_throughput_ratio: f64,
}

/// CPU time consumed by this process so far (every thread), s.
pub fn process_cpu_s() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec through a valid pointer
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return f64::NAN;
    }
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

/// Run `specs` one after another with the full loop, recording every physics
/// substep's controls; then restore each episode's initial state and replay exactly those
/// controls through raw mj_step (the same trajectory, the same contacts), and compare.
pub fn loop_vs_physics(
    specs: &[crate::experiments::episode::EpisodeSpec],
    settings: &crate::settings::Settings,
    models: &crate::experiments::run::Models,
    sequential: bool,
) -> Result<LoopBench> {
    // Episodes run on a rayon worker, as `run` runs them: the loop's join then keeps the
    // physics step on this worker (its MuJoCo data stays in this core's cache) and the other
    // worker takes the monitor. From a thread outside the pool both halves would be handed to
    // the pool and the step would hop between cores.
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .context("building the benchmark's thread pool")?;
    pool.install(|| loop_vs_physics_here(specs, settings, models, sequential))
}

fn loop_vs_physics_here(
    specs: &[crate::experiments::episode::EpisodeSpec],
    settings: &crate::settings::Settings,
    models: &crate::experiments::run::Models,
    sequential: bool,
) -> Result<LoopBench> {
    let cache = crate::experiments::run::WorldCache::default();
    let mut ticks = 0u64;
    let mut steps = 0u64;
    let mut loop_s = 0.0;
    let mut loop_cpu_s = 0.0;
    let mut raw_s = 0.0;
    let mut raw_cpu_s = 0.0;
    let (mut policy_s, mut monitor_s) = (0.0, 0.0);
    for spec in specs {
        let world = cache.get(spec.kitchen_seed)?;
        let t0 = Instant::now();
        let c0 = process_cpu_s();
        let (r, env, times) = crate::experiments::run::run_spec_recording_ctrl(
            &world, spec, settings, models, sequential,
        )?;
        loop_s += t0.elapsed().as_secs_f64();
        loop_cpu_s += process_cpu_s() - c0;
        policy_s += times.policy_s;
        monitor_s += times.monitor_s;
        ticks += r.ticks;
        let kitchen = env.env.as_ref().context("episode env")?;
        let ctrls = kitchen.ctrl_log.as_ref().context("control log")?;
        let initial = kitchen.settle_start.as_ref().context("initial state")?;
        steps += ctrls.len() as u64;
        let mut data = Data::new(&world.model)?;
        data.restore(initial)?;
        let t1 = Instant::now();
        let c1 = process_cpu_s();
        for c in ctrls {
            data.ctrl_mut().copy_from_slice(c);
            data.step()?;
        }
        raw_s += t1.elapsed().as_secs_f64();
        raw_cpu_s += process_cpu_s() - c1;
    }
    Ok(LoopBench {
        task: specs.first().map(|s| s.task.clone()).unwrap_or_default(),
        mode: specs
            .first()
            .map(|s| crate::experiments::run::mode_name(s.mode).to_string())
            .unwrap_or_default(),
        episodes: specs.len(),
        ticks,
        physics_steps: steps,
        loop_s,
        raw_s,
        loop_ticks_per_s: ticks as f64 / loop_s,
        raw_steps_per_s: steps as f64 / raw_s,
        policy_s,
        monitor_s,
        env_and_loop_s: loop_s - policy_s - if sequential { monitor_s } else { 0.0 },
        throughput_ratio: raw_s / loop_s,
        overlapped: !sequential,
        loop_cpu_s,
        raw_cpu_s,
        cpu_throughput_ratio: raw_cpu_s / loop_cpu_s,
    })
}
