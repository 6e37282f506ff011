//! Diagnostic for `[policy.model] mobility_anchor_m`: how much of the base's motion over a
//! chunk the anchor explains on expert demonstrations, before any training. The normaliser is
//! fitted on the demonstrations by `train policy`'s own `fit_normalizer` (the chunk frame,
//! running sums over the base's channels 0-2, the default std floor). For every window that starts at a chunk
//! boundary (tick 0, H, 2H, ...) and has an anchor, the target the flow model learns at the
//! chunk's last position, plain and anchored, converted to metres (forward, lateral: where the
//! base ends in the chunk-start frame, less the mean command's drift) and radians (heading
//! change): RMS and standard deviation over those windows.
//!
//! With `--place` (`mobility_anchor_place`), only the windows that start with an object in
//! the gripper: the carries, anchored on the place clause's destination.
//!
//! `cargo run --release --example anchor_residual -- DEMOS STANDOFF_M [--place] TASK...`
mod common;

use checkvla_policy::encode::mobility_anchor;
use checkvla_policy::normalize::MobilityAnchor;
use checkvla_policy::{
    chunk_target, fit_normalizer, MobilityFrame, PolicyConfig, PolicyTrainConfig,
};

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    anyhow::ensure!(
        a.len() >= 4,
        "usage: anchor_residual DEMOS STANDOFF_M [--place] TASK..."
    );
    let standoff: f32 = a[2].parse()?;
    let place = a[3] == "--place";
    let tasks = &a[if place { 4 } else { 3 }..];
    let cfg = PolicyConfig {
        text_dim: 256,
        cumulative_channels: vec![0, 1, 2],
        mobility_frame: MobilityFrame::Chunk,
        mobility_anchor_m: standoff,
        mobility_anchor_place: place,
        proprio_dim: 64,
        ..Default::default()
    };
    cfg.validate()?;
    let (h, m) = (cfg.horizon, cfg.action_dim);
    let last = h - 1;
    let spec = MobilityAnchor::base_velocity();
    println!(
        "standoff {standoff} m; at the chunk's last position, boundary windows with an anchor: RMS / sd plain -> anchored"
    );
    println!("task | windows | anchored | forward (m) | lateral (m) | heading (rad)");
    for task in tasks {
        let demos = checkvla::dataset::read_task(std::path::Path::new(&a[1]), task)?;
        anyhow::ensure!(!demos.is_empty(), "{}: no demonstrations of {task}", a[1]);
        let lens: Vec<usize> = demos
            .iter()
            .map(|d| d.observations.len().min(d.actions.len()))
            .collect();
        let rows: Vec<&[Vec<f32>]> = demos.iter().map(|d| d.actions.as_slice()).collect();
        let (norm, norm_actions) = fit_normalizer(
            &cfg,
            PolicyTrainConfig::default().normalizer_min_std,
            &rows,
            &lens,
        );
        let units = [
            spec.m_per_unit_tick,
            spec.m_per_unit_tick,
            spec.rad_per_unit_tick,
        ];
        let to_phys =
            |c: usize, z: f32| (z * norm.cumulative_scale[last] * norm.std[c] * units[c]) as f64;
        let (mut plain, mut anchored) = ([vec![], vec![], vec![]], [vec![], vec![], vec![]]);
        let mut n_windows = 0usize;
        for (d, na) in demos.iter().zip(&norm_actions) {
            for t in (0..na.len()).step_by(h) {
                let obs = &d.observations[t];
                if place && !obs.entities.iter().any(|e| e.in_gripper) {
                    continue;
                }
                n_windows += 1;
                let anchor = mobility_anchor(&cfg, obs);
                if anchor.is_none_or(|a| a == [0.0; 3]) {
                    continue;
                }
                let target = chunk_target(na, t, h, m);
                let (mut p, mut q) = (target.clone(), target);
                norm.to_model(&mut p, None);
                norm.to_model(&mut q, anchor);
                for c in 0..3 {
                    plain[c].push(to_phys(c, p[last * m + c]));
                    anchored[c].push(to_phys(c, q[last * m + c]));
                }
            }
        }
        let f = |c: usize| {
            if plain[c].is_empty() {
                return "-".to_string();
            }
            let (pr, ps) = common::rms_std(&plain[c]);
            let (ar, as_) = common::rms_std(&anchored[c]);
            format!("{pr:.2} / {ps:.2} -> {ar:.2} / {as_:.2}")
        };
        println!(
            "{task} | {n_windows} | {} | {} | {} | {}",
            plain[0].len(),
            f(0),
            f(1),
            f(2)
        );
    }
    Ok(())
}
