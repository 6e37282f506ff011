//! Diagnostic for `[policy.model] hand_anchor_reach_m`: how much of the hand's reach the anchor
//! explains on expert demonstrations, before any training. For every window that starts at a
//! chunk boundary (tick 0, H, 2H, ...) with a hand target (`encode::hand_anchor`) and in which
//! the expert commands the gripper closed, it takes the end effector's displacement from the
//! window's start to that first close command (the sum of the commanded steps, metres, base
//! frame), plain and less the anchor path's displacement by then (the path given the window's
//! own base commands): RMS and standard deviation over those windows, per axis. Plain, a
//! reach's end moves with where the object stands relative to the hand; anchored, what is left
//! is the grasp's offset from the object's centre. `VERBOSE=1` prints every window. With
//! `--parts CATEGORY,...` (`hand_anchor_parts`), subtasks without an object anchor on the
//! fixture part of those categories that the prompt names. A second line per task gives the
//! RMS of the per-tick residual (command less the path's step) up to the close, for the open
//! path and the feedback path (`hand_anchor_feedback`).
//!
//! `cargo run --release --example hand_anchor_residual -- DEMOS REACH_M [--parts C,...] TASK...`
mod common;

use checkvla_obs::action::{EE_STEP_M, GRIPPER};
use checkvla_policy::encode::hand_anchor;
use checkvla_policy::normalize::HandAnchor;
use checkvla_policy::PolicyConfig;

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    anyhow::ensure!(
        a.len() >= 4,
        "usage: hand_anchor_residual DEMOS REACH_M [--parts CATEGORY,...] TASK..."
    );
    let reach: f32 = a[2].parse()?;
    let (parts, tasks): (Vec<String>, _) = match a[3].as_str() {
        "--parts" => {
            anyhow::ensure!(
                a.len() >= 6,
                "--parts takes a comma-separated category list"
            );
            (
                a[4].split(',').map(|c| c.trim().to_string()).collect(),
                &a[5..],
            )
        }
        _ => (Vec::new(), &a[3..]),
    };
    let cfg = PolicyConfig {
        text_dim: 256,
        hand_anchor_reach_m: reach,
        hand_anchor_parts: parts,
        proprio_dim: 64,
        ..Default::default()
    };
    cfg.validate()?;
    let h = cfg.horizon;
    let verbose = std::env::var_os("VERBOSE").is_some();
    let spec = HandAnchor::end_effector();
    println!(
        "reach {reach} m; the hand's displacement from a boundary window's start to its first close command: RMS / sd (m) plain -> anchored"
    );
    println!("task | boundary windows | with a target | closing | x | y | z");
    for task in tasks {
        let demos = checkvla::dataset::read_task(std::path::Path::new(&a[1]), task)?;
        anyhow::ensure!(!demos.is_empty(), "{}: no demonstrations of {task}", a[1]);
        let (mut plain, mut anchored) = ([vec![], vec![], vec![]], [vec![], vec![], vec![]]);
        // per-tick residuals up to the close (m per tick), open and feedback path
        let (mut open_res, mut fb_res) = ([vec![], vec![], vec![]], [vec![], vec![], vec![]]);
        let (mut windows, mut targeted) = (0usize, 0usize);
        for d in &demos {
            let n = d.observations.len().min(d.actions.len());
            for t in (0..n).step_by(h) {
                windows += 1;
                let Some(target) = hand_anchor(&cfg, &d.observations[t]) else {
                    continue;
                };
                targeted += 1;
                let end = (t + h).min(n);
                // a close that began before the window is not this window's reach
                let Some(close) = (t..end)
                    .find(|&j| d.actions[j][GRIPPER] < 0.0)
                    .filter(|&j| j > t)
                else {
                    continue;
                };
                let base: Vec<[f32; 3]> = (t..close)
                    .map(|j| [d.actions[j][0], d.actions[j][1], d.actions[j][2]])
                    .collect();
                let path = spec.path_commands(target, &base);
                // the open path's steps are `path`; the feedback path's depend on the commands
                let cmd_at = |k: usize| spec.channels.map(|c| d.actions[t + k][c]);
                for (k, step) in path.iter().enumerate() {
                    let cmd = cmd_at(k);
                    for i in 0..3 {
                        open_res[i].push(((cmd[i] - step[i]) * EE_STEP_M) as f64);
                    }
                }
                HandAnchor::end_effector_with_feedback(true).walk(target, &base, |k, step| {
                    let cmd = cmd_at(k);
                    for i in 0..3 {
                        fb_res[i].push(((cmd[i] - step[i]) * EE_STEP_M) as f64);
                    }
                    cmd
                });
                // the hand's commanded displacement to the close, and the anchor path's
                let moved: Vec<f64> = (0..3)
                    .map(|i| {
                        (t..close)
                            .map(|j| (d.actions[j][3 + i] * EE_STEP_M) as f64)
                            .sum()
                    })
                    .collect();
                let along: Vec<f64> = (0..3)
                    .map(|i| path.iter().map(|c| (c[i] * EE_STEP_M) as f64).sum())
                    .collect();
                if verbose {
                    let offset: Vec<f32> =
                        (0..3).map(|i| target.object[i] - target.hand[i]).collect();
                    let drive: Vec<f32> = (0..3)
                        .map(|i| base.iter().map(|b| b[i]).sum::<f32>())
                        .collect();
                    println!(
                        "  kitchen {} tick {t} close +{}: object - hand {offset:.3?} moved {moved:.3?} anchor {along:.3?}, base commands summed {drive:.2?}",
                        d.kitchen_seed,
                        close - t
                    );
                }
                for i in 0..3 {
                    plain[i].push(moved[i]);
                    anchored[i].push(moved[i] - along[i]);
                }
            }
        }
        let f = |i: usize| {
            if plain[i].is_empty() {
                return "-".to_string();
            }
            let (pr, ps) = common::rms_std(&plain[i]);
            let (ar, as_) = common::rms_std(&anchored[i]);
            format!("{pr:.3} / {ps:.3} -> {ar:.3} / {as_:.3}")
        };
        println!(
            "{task} | {windows} | {targeted} | {} | {} | {} | {}",
            plain[0].len(),
            f(0),
            f(1),
            f(2)
        );
        let g = |i: usize| {
            if open_res[i].is_empty() {
                return "-".to_string();
            }
            let (or, _) = common::rms_std(&open_res[i]);
            let (fr, _) = common::rms_std(&fb_res[i]);
            format!("{or:.4} -> {fr:.4}")
        };
        println!(
            "  per-tick residual RMS to the close (m per tick), open -> feedback path: {} | {} | {}",
            g(0),
            g(1),
            g(2)
        );
    }
    Ok(())
}
