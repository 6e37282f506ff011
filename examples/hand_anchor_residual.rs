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
//! path and the feedback path (`hand_anchor_feedback`). With `--place CATEGORY,...`
//! (`hand_anchor_place`), windows that start while the gripper holds the object and whose
//! destination is a region of those categories get the place target too and are measured to
//! the first open command instead; they get a row of their own. Rows "base held" repeat the
//! measure over the windows whose base commands, summed per channel up to the event, stay
//! within one tick at full speed: a window that starts with the base still but then drives or
//! turns has the path chase a target that the expert's hand waits for (their "with a target"
//! column counts the windows measured).
//!
//! With `--wait` (`hand_anchor_wait_drive`) the path's hand waits while the window's base
//! commands drive. With `--torso` (`hand_anchor_torso`) the window's torso commands carry the
//! path's hand, so the hand's commanded steps are compared with a path that the torso lowers
//! or raises too.
//!
//! `cargo run --release --example hand_anchor_residual -- DEMOS REACH_M [--wait] [--torso] [--place C,...] [--parts C,...] TASK...`
mod common;

use anyhow::Context;
use checkvla_obs::action::{EE_STEP_M, GRIPPER};
use checkvla_policy::encode::hand_anchor;
use checkvla_policy::normalize::{HandAnchor, HandTarget};
use checkvla_policy::PolicyConfig;

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    let usage = "usage: hand_anchor_residual DEMOS REACH_M [--wait] [--torso] [--place C,...] [--parts C,...] TASK...";
    anyhow::ensure!(a.len() >= 4, "{usage}");
    let reach: f32 = a[2].parse()?;
    let mut rest = &a[3..];
    let (mut place, mut parts, mut wait, mut torso) = (Vec::new(), Vec::new(), false, false);
    let list = |v: &String| -> Vec<String> { v.split(',').map(|c| c.trim().to_string()).collect() };
    while let Some(flag) = rest.first().filter(|f| f.starts_with("--")) {
        match flag.as_str() {
            "--wait" | "--torso" => {
                if flag == "--wait" {
                    wait = true;
                } else {
                    torso = true;
                }
                rest = &rest[1..];
                continue;
            }
            "--place" | "--parts" => {}
            other => anyhow::bail!("unknown flag {other}; {usage}"),
        }
        let v = rest
            .get(1)
            .with_context(|| format!("{flag} takes a comma-separated category list; {usage}"))?;
        if flag == "--place" {
            place = list(v);
        } else {
            parts = list(v);
        }
        rest = &rest[2..];
    }
    let tasks = rest;
    anyhow::ensure!(!tasks.is_empty(), "no tasks; {usage}");
    let cfg = PolicyConfig {
        text_dim: 256,
        hand_anchor_reach_m: reach,
        hand_anchor_parts: parts,
        hand_anchor_place: place,
        hand_anchor_wait_drive: wait,
        hand_anchor_torso: torso,
        proprio_dim: 64,
        ..Default::default()
    };
    cfg.validate()?;
    let h = cfg.horizon;
    let verbose = std::env::var_os("VERBOSE").is_some();
    let anchor = cfg.hand_anchor().context("the reach must be > 0")?;
    let hand_channels = anchor.channels;
    println!(
        "reach {reach} m; the hand's displacement from a boundary window's start to its first close command (place rows: first open command): RMS / sd (m) plain -> anchored"
    );
    println!("task | boundary windows | with a target | closing | x | y | z");
    for task in tasks {
        let demos = checkvla::dataset::read_task(std::path::Path::new(&a[1]), task)?;
        anyhow::ensure!(!demos.is_empty(), "{}: no demonstrations of {task}", a[1]);
        // reach windows, place windows; then the same with the base held
        let mut stats: [Stats; 4] = Default::default();
        let mut windows = 0usize;
        for d in &demos {
            let n = d.observations.len().min(d.actions.len());
            for t in (0..n).step_by(h) {
                windows += 1;
                let obs = &d.observations[t];
                let Some(target) = hand_anchor(&cfg, obs) else {
                    continue;
                };
                let holding = obs.entities.iter().any(|e| e.in_gripper);
                stats[holding as usize].targeted += 1;
                let end = (t + h).min(n);
                // the reach ends at the close, the place at the release; one that began before
                // the window is not this window's
                let Some(event) = (t..end)
                    .find(|&j| (d.actions[j][GRIPPER] < 0.0) != holding)
                    .filter(|&j| j > t)
                else {
                    continue;
                };
                let base: Vec<[f32; 3]> = (t..event)
                    .map(|j| [d.actions[j][0], d.actions[j][1], d.actions[j][2]])
                    .collect();
                let cmds: Vec<[f32; 3]> = (t..event)
                    .map(|j| hand_channels.map(|c| d.actions[j][c]))
                    .collect();
                let lift: Vec<f32> = match anchor.torso {
                    Some(l) => (t..event).map(|j| d.actions[j][l.channel]).collect(),
                    None => Vec::new(),
                };
                let (moved, along) =
                    stats[holding as usize].add(anchor, target, &base, &lift, &cmds);
                let drive: Vec<f32> = (0..3)
                    .map(|i| base.iter().map(|b| b[i]).sum::<f32>())
                    .collect();
                if drive.iter().all(|v| v.abs() <= BASE_HELD) {
                    let held = &mut stats[2 + holding as usize];
                    held.targeted += 1;
                    held.add(anchor, target, &base, &lift, &cmds);
                }
                if verbose {
                    let offset: Vec<f32> =
                        (0..3).map(|i| target.object[i] - target.hand[i]).collect();
                    println!(
                        "  kitchen {} tick {t} {} +{}: target - hand {offset:.3?} moved {moved:.3?} anchor {along:.3?}, base commands summed {drive:.2?}",
                        d.kitchen_seed,
                        if holding { "open" } else { "close" },
                        event - t
                    );
                }
            }
        }
        let labels = ["", " (place)", " (base held)", " (place, base held)"];
        for (k, (st, label)) in stats.iter().zip(labels).enumerate() {
            if k == 0 || st.targeted > 0 {
                st.print(&format!("{task}{label}"), windows);
            }
        }
    }
    Ok(())
}

/// Largest magnitude of a base channel's commands summed over a window up to its event for the
/// window to count as one with the base held (1: one tick at full speed, 5 cm or 0.1 rad).
const BASE_HELD: f32 = 1.0;

/// Displacements and per-tick residuals of the windows of one kind.
#[derive(Default)]
struct Stats {
    targeted: usize,
    plain: [Vec<f64>; 3],
    anchored: [Vec<f64>; 3],
    // per-tick residuals up to the event (m per tick), open and feedback path
    open_res: [Vec<f64>; 3],
    fb_res: [Vec<f64>; 3],
}

impl Stats {
    /// One window: `anchor`'s path (open; the feedback path for the residuals too) given the
    /// window's base commands (and torso commands `lift`, read with `anchor.torso`), and the
    /// hand's commands `cmds` up to its event; returns the hand's commanded displacement and
    /// the path's (both without the torso's, which they share).
    fn add(
        &mut self,
        anchor: HandAnchor,
        target: HandTarget,
        base: &[[f32; 3]],
        lift: &[f32],
        cmds: &[[f32; 3]],
    ) -> ([f64; 3], [f64; 3]) {
        let spec = HandAnchor {
            feedback: false,
            ..anchor
        };
        let path = spec.path_commands(target, base, lift);
        // the open path's steps are `path`; the feedback path's depend on the commands
        for (cmd, step) in cmds.iter().zip(&path) {
            for i in 0..3 {
                self.open_res[i].push(((cmd[i] - step[i]) * EE_STEP_M) as f64);
            }
        }
        let feedback = HandAnchor {
            feedback: true,
            ..anchor
        };
        feedback.walk(target, base, lift, |k, step| {
            for i in 0..3 {
                self.fb_res[i].push(((cmds[k][i] - step[i]) * EE_STEP_M) as f64);
            }
            cmds[k]
        });
        let sum = |v: &[[f32; 3]], i: usize| v.iter().map(|c| (c[i] * EE_STEP_M) as f64).sum();
        let (moved, along) = (
            [0, 1, 2].map(|i| sum(cmds, i)),
            [0, 1, 2].map(|i| sum(&path, i)),
        );
        for i in 0..3 {
            self.plain[i].push(moved[i]);
            self.anchored[i].push(moved[i] - along[i]);
        }
        (moved, along)
    }

    fn print(&self, label: &str, windows: usize) {
        let f = |i: usize| {
            if self.plain[i].is_empty() {
                return "-".to_string();
            }
            let (pr, ps) = common::rms_std(&self.plain[i]);
            let (ar, as_) = common::rms_std(&self.anchored[i]);
            format!("{pr:.3} / {ps:.3} -> {ar:.3} / {as_:.3}")
        };
        println!(
            "{label} | {windows} | {} | {} | {} | {} | {}",
            self.targeted,
            self.plain[0].len(),
            f(0),
            f(1),
            f(2)
        );
        let g = |i: usize| {
            if self.open_res[i].is_empty() {
                return "-".to_string();
            }
            let (or, _) = common::rms_std(&self.open_res[i]);
            let (fr, _) = common::rms_std(&self.fb_res[i]);
            format!("{or:.4} -> {fr:.4}")
        };
        println!(
            "  per-tick residual RMS to the event (m per tick), open -> feedback path: {} | {} | {}",
            g(0),
            g(1),
            g(2)
        );
    }
}
