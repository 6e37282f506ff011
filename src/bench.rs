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
